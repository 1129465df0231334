"""Second-order Butterworth low-pass of a wind estimate (paper Section III, paper-notes item 7).

The paper post-filters its wind estimate but gives no cut-off. Two forms are offered:
- causal (``CausalButterworth``, ``causal_lowpass``): usable live; it lags;
- zero-phase (``zero_phase_lowpass``, forward-backward): offline only, no lag, as for the paper's
  "filtered estimate".
"""

from __future__ import annotations

import numpy as np
from scipy import signal

DEFAULT_CUTOFF_HZ = 1.0


def butterworth_sos(cutoff_hz: float, sample_rate_hz: float) -> np.ndarray:
    if not 0.0 < cutoff_hz < 0.5 * sample_rate_hz:
        raise ValueError(f"cut-off {cutoff_hz} Hz must lie in (0, {0.5 * sample_rate_hz}) Hz")
    return signal.butter(2, cutoff_hz, btype="low", fs=sample_rate_hz, output="sos")


def causal_lowpass(x: np.ndarray, cutoff_hz: float, sample_rate_hz: float) -> np.ndarray:
    """Causal filter along axis 0, started in steady state on the first sample."""
    sos = butterworth_sos(cutoff_hz, sample_rate_hz)
    zi = signal.sosfilt_zi(sos)[:, :, None] * np.atleast_2d(x[0])[None, :, :]
    y, _ = signal.sosfilt(sos, np.atleast_2d(x.T).T if x.ndim == 1 else x, axis=0, zi=zi)
    return y


def zero_phase_lowpass(x: np.ndarray, cutoff_hz: float, sample_rate_hz: float) -> np.ndarray:
    """Forward-backward filter along axis 0 (squared magnitude response, zero phase)."""
    return signal.sosfiltfilt(butterworth_sos(cutoff_hz, sample_rate_hz), x, axis=0)


class CausalButterworth:
    """The causal filter one sample at a time, for a live stream of 3-vectors."""

    def __init__(self, cutoff_hz: float, sample_rate_hz: float):
        self.sos = butterworth_sos(cutoff_hz, sample_rate_hz)
        self.zi: np.ndarray | None = None

    def step(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        if self.zi is None:
            self.zi = signal.sosfilt_zi(self.sos)[:, :, None] * x[None, None, :]
        y, self.zi = signal.sosfilt(self.sos, x[None, :], axis=0, zi=self.zi)
        return y[0]
