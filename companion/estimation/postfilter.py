"""Second-order Butterworth low-pass of a wind estimate (paper Section III, paper-notes item 7).

The paper post-filters its wind estimate but gives no cut-off. Two forms are offered:
- causal (``CausalButterworth``, ``causal_lowpass``): usable live; it lags;
- zero-phase (``zero_phase_lowpass``, forward-backward): offline only, no lag, as for the paper's
  "filtered estimate".
"""

from __future__ import annotations

import math

import numpy as np

DEFAULT_CUTOFF_HZ = 1.0


def butterworth_sos(cutoff_hz: float, sample_rate_hz: float) -> np.ndarray:
    """The second-order Butterworth low-pass as one biquad section [b0, b1, b2, 1, a1, a2], by the bilinear
    transform with the cut-off prewarped, K = tan(pi f_c / f_s):

        b0 = K^2 / D, b1 = 2 b0, b2 = b0, a1 = 2 (K^2 - 1) / D, a2 = (1 - sqrt(2) K + K^2) / D,
        D = 1 + sqrt(2) K + K^2

    (what scipy.signal.butter(2, f_c, fs=f_s, output="sos") gives, without importing scipy.signal into the
    service, issue 16)."""
    if not 0.0 < cutoff_hz < 0.5 * sample_rate_hz:
        raise ValueError(f"cut-off {cutoff_hz} Hz must lie in (0, {0.5 * sample_rate_hz}) Hz")
    k = math.tan(math.pi * cutoff_hz / sample_rate_hz)
    d = 1.0 + math.sqrt(2.0) * k + k * k
    b0 = k * k / d
    return np.array([[b0, 2.0 * b0, b0, 1.0, 2.0 * (k * k - 1.0) / d, (1.0 - math.sqrt(2.0) * k + k * k) / d]])


def causal_lowpass(x: np.ndarray, cutoff_hz: float, sample_rate_hz: float) -> np.ndarray:
    """Causal filter along axis 0, started in steady state on the first sample."""
    from scipy import signal

    sos = butterworth_sos(cutoff_hz, sample_rate_hz)
    zi = signal.sosfilt_zi(sos)[:, :, None] * np.atleast_2d(x[0])[None, :, :]
    y, _ = signal.sosfilt(sos, np.atleast_2d(x.T).T if x.ndim == 1 else x, axis=0, zi=zi)
    return y


def zero_phase_lowpass(x: np.ndarray, cutoff_hz: float, sample_rate_hz: float) -> np.ndarray:
    """Forward-backward filter along axis 0 (squared magnitude response, zero phase)."""
    from scipy import signal

    return signal.sosfiltfilt(butterworth_sos(cutoff_hz, sample_rate_hz), x, axis=0)


class CausalButterworth:
    """The causal filter one sample at a time, for a live stream of 3-vectors: the biquad in transposed
    direct form II,

        y = b0 x + z1,  z1 <- b1 x - a1 y + z2,  z2 <- b2 x - a2 y,

    started in steady state on the first sample (z1 = (b1 + b2 - a1 - a2) x, z2 = (b2 - a2) x: y = x for a
    constant x, the filter's gain at 0 Hz being 1), as scipy's sosfilt with sosfilt_zi."""

    def __init__(self, cutoff_hz: float, sample_rate_hz: float):
        self.sos = butterworth_sos(cutoff_hz, sample_rate_hz)
        self._b0, self._b1, self._b2, _, self._a1, self._a2 = (float(v) for v in self.sos[0])
        self._z1: np.ndarray | None = None
        self._z2: np.ndarray | None = None

    def step(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        if self._z1 is None:
            self._z1 = (self._b1 + self._b2 - self._a1 - self._a2) * x
            self._z2 = (self._b2 - self._a2) * x
        y = self._b0 * x + self._z1
        self._z1 = self._b1 * x - self._a1 * y + self._z2
        self._z2 = self._b2 * x - self._a2 * y
        return y
