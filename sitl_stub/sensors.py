"""Sensor models: IMU (specific force and rate), GPS (position and velocity, latency, bias), motors.

Noise figures default to the paper's Table I (per sample at 200 Hz): GPS position 0.1 m, gyro
0.009 rad/s, accelerometer 0.097 m/s^2.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


class NormalDraws:
    """``rng.standard_normal(width)`` once a step, as a list of floats, drawn ``block`` steps at a time: the same
    numbers in the same order (numpy's generator fills an array value by value), for a step that does the rest
    of its arithmetic in floats. The generator must have no other user."""

    __slots__ = ("_rng", "_shape", "_left")

    def __init__(self, rng: np.random.Generator, width: int, block: int = 200):
        self._rng = rng
        self._shape = (block, width)
        self._left: list[list[float]] = []

    def next(self) -> list[float]:
        if not self._left:
            self._left = self._rng.standard_normal(self._shape).tolist()[::-1]
        return self._left.pop()


@dataclass(frozen=True)
class ImuSpec:
    """IMU at the simulation rate: white noise plus an optional constant bias, body FRD, and the
    accelerometer vibration of spinning rotors (``Vibration``; zero by default, the paper's IMU)."""

    accel_noise_mps2: float = 0.097
    gyro_noise_rps: float = 0.009
    accel_bias_mps2: np.ndarray = field(default_factory=lambda: np.zeros(3))
    gyro_bias_rps: np.ndarray = field(default_factory=lambda: np.zeros(3))
    # the rotors' vibration as sampled: a narrow band near the sample rate's Nyquist frequency (the rotor
    # frequency aliased), and a low band (thrust ripple, airframe modes); 1-sigma per body axis at hover
    vibration_mps2: np.ndarray = field(default_factory=lambda: np.zeros(3))
    vibration_hz: float = 95.0
    vibration_bandwidth_hz: float = 10.0
    vibration_low_mps2: np.ndarray = field(default_factory=lambda: np.zeros(3))
    vibration_low_hz: float = 8.0

    @property
    def vibrates(self) -> bool:
        return bool(np.any(self.vibration_mps2 > 0.0) or np.any(self.vibration_low_mps2 > 0.0))


class Vibration:
    """Accelerometer vibration, body FRD, shaped like the real PX4 logs' (``../shared/data/real-flights``:
    at 222 Hz, a peak at 94-99 Hz of 0.9-1.5 m/s^2 per axis, and 0.7-1.2 m/s^2 below 20 Hz on z).

    Per axis, a resonance (an AR(2) process with poles ``r e^(+-i w)``, ``w = 2 pi f0 dt``,
    ``r = exp(-pi B dt)``) plus a first-order low-pass process (corner f_l), each scaled to its 1-sigma
    by its stationary variance:

        y_k = 2 r cos(w) y_k-1 - r^2 y_k-2 + e_k,
        var(y) = sigma_e^2 (1 + r^2) / ((1 - r^2) ((1 + r^2)^2 - 4 r^2 cos^2 w))
        l_k = phi l_k-1 + sqrt(1 - phi^2) sigma_l n_k,  phi = exp(-2 pi f_l dt)

    and the sum multiplied by the rotors' effort (their thrust over the hover thrust): nothing while
    the motors are off, a little at idle.
    """

    def __init__(self, spec: ImuSpec, dt_s: float, rng: np.random.Generator):
        if not 0.0 < spec.vibration_hz < 0.5 / dt_s:
            raise ValueError(f"vibration_hz must be inside (0, {0.5 / dt_s:g}) Hz at this sample rate")
        w = 2.0 * math.pi * spec.vibration_hz * dt_s
        r = math.exp(-math.pi * spec.vibration_bandwidth_hz * dt_s)
        self.a1, self.a2 = 2.0 * r * math.cos(w), -r * r
        var_unit = (1.0 + r * r) / ((1.0 - r * r) * ((1.0 + r * r) ** 2 - 4.0 * r * r * math.cos(w) ** 2))
        e_sigma = np.asarray(spec.vibration_mps2, float) / math.sqrt(var_unit)
        self.phi = math.exp(-2.0 * math.pi * spec.vibration_low_hz * dt_s)
        l_sigma = np.asarray(spec.vibration_low_mps2, float) * math.sqrt(1.0 - self.phi ** 2)
        self.e_sigma, self.l_sigma = e_sigma.tolist(), l_sigma.tolist()
        # start in the stationary state, so that the first seconds are as loud as the rest
        y1 = e_sigma * math.sqrt(var_unit) * rng.standard_normal(3)
        self.y1, self.y2 = y1.tolist(), (y1 * r).tolist()
        self.low = (np.asarray(spec.vibration_low_mps2, float) * rng.standard_normal(3)).tolist()
        self._draws = NormalDraws(rng, 6)

    def sample(self, effort: float) -> list[float]:
        """The three axes' vibration at the rotors' ``effort`` (the equations above, in floats)."""
        n = self._draws.next()
        a1, a2, phi = self.a1, self.a2, self.phi
        e_sigma, l_sigma = self.e_sigma, self.l_sigma
        y = [a1 * y1 + a2 * y2 + e_sigma[i] * n[i] for i, (y1, y2) in enumerate(zip(self.y1, self.y2, strict=True))]
        self.y2, self.y1 = self.y1, y
        low = self.low = [phi * lo + l_sigma[i] * n[3 + i] for i, lo in enumerate(self.low)]
        return [effort * (y[i] + low[i]) for i in range(3)]


@dataclass(frozen=True)
class GpsSpec:
    """GPS fixes at ``rate_hz``, delivered ``latency_s`` after the instant they describe.

    Position error = white noise (``pos_noise_m`` per horizontal axis, ``alt_noise_m`` down) plus a
    first-order Gauss-Markov bias with stationary sigma ``bias_sigma_m`` and time constant
    ``bias_tau_s``: ``b+ = e^(-dt/tau) b + sigma sqrt(1 - e^(-2 dt/tau)) n``.
    """

    rate_hz: float = 200.0
    pos_noise_m: float = 0.1
    alt_noise_m: float = 0.1
    vel_noise_mps: float = 0.05
    latency_s: float = 0.0
    bias_sigma_m: float = 0.0
    bias_tau_s: float = 60.0


@dataclass(frozen=True)
class MotorSpec:
    """Motor-output reporting rate, and how the plant realises the controller's (f, M).

    ``realisation = "pwm"``: the command goes through the mixer, is clamped per rotor, quantised to
    1 us PWM, and the plant flies the thrust that PWM gives (what a real airframe does, and what
    the SITL reports). ``"ideal"``: the plant flies the commanded (f, M) exactly, as the paper
    assumes (paper-notes item 10); the PWM is still reported.
    """

    rate_hz: float = 200.0
    realisation: str = "ideal"


class GpsReceiver:
    """Generates fixes on its own schedule and releases them after the latency."""

    def __init__(self, spec: GpsSpec, rng: np.random.Generator):
        self.spec = spec
        self.rng = rng
        self.bias_ned = rng.standard_normal(3) * spec.bias_sigma_m
        self.next_sample_s = 1.0 / spec.rate_hz  # first fix one period after start
        self.last_sample_s: float | None = None
        self.pending: list[tuple[float, float, np.ndarray, np.ndarray]] = []

    def maybe_sample(self, t_s: float, pos_ned: np.ndarray, vel_ned: np.ndarray, tol_s: float) -> None:
        """Take a fix if one is due at ``t_s`` (within half a simulation step)."""
        if t_s + tol_s < self.next_sample_s:
            return
        s = self.spec
        if s.bias_sigma_m > 0.0 and self.last_sample_s is not None:
            phi = math.exp(-(t_s - self.last_sample_s) / s.bias_tau_s)
            self.bias_ned = phi * self.bias_ned + s.bias_sigma_m * math.sqrt(1.0 - phi * phi) * \
                self.rng.standard_normal(3)
        noise = self.rng.standard_normal(6)
        sigma_pos = np.array([s.pos_noise_m, s.pos_noise_m, s.alt_noise_m])
        pos = pos_ned + self.bias_ned + sigma_pos * noise[:3]
        vel = vel_ned + s.vel_noise_mps * noise[3:]
        self.pending.append((t_s, t_s + s.latency_s, pos, vel))
        self.last_sample_s = t_s
        self.next_sample_s += 1.0 / s.rate_hz

    def release(self, t_s: float, tol_s: float) -> list[tuple[float, float, np.ndarray, np.ndarray]]:
        """Fixes whose arrival time has come: (t_sample, t_arrival, pos_ned, vel_ned)."""
        ready = [p for p in self.pending if p[1] <= t_s + tol_s]
        if ready:
            self.pending = [p for p in self.pending if p[1] > t_s + tol_s]
        return ready


class LowPass2:
    """A second-order Butterworth low-pass, sample by sample on a vector (transposed direct form II), as
    ArduPilot filters its IMU (LowPassFilter2p at INS_ACCEL_FILTER / INS_GYRO_FILTER, default 20 Hz).
    Started at the first sample's value (no start-up transient)."""

    def __init__(self, cutoff_hz: float, rate_hz: float, channels: int):
        # the coefficients as the firmware computes them (LowPassFilter2p, ohm = tan(pi f_c / f_s)): the bilinear
        # transform's Butterworth, scipy.signal.butter(2, ...)'s, without that module's 1.2 s import
        ohm = math.tan(math.pi * cutoff_hz / rate_hz)
        c = 1.0 + math.sqrt(2.0) * ohm + ohm * ohm
        b0 = ohm * ohm / c
        self.b = np.array([b0, 2.0 * b0, b0])
        self.a = np.array([1.0, 2.0 * (ohm * ohm - 1.0) / c, (1.0 - math.sqrt(2.0) * ohm + ohm * ohm) / c])
        self._z: np.ndarray | None = None
        self._channels = channels

    def step(self, x: np.ndarray) -> np.ndarray:
        b, a = self.b, self.a
        if self._z is None:  # steady state at x: z1 = (b1 - a1 b0 ... ) x, from the transposed form
            self._z = np.stack([(b[1] + b[2] - a[1] - a[2]) * x, (b[2] - a[2]) * x])
        y = b[0] * x + self._z[0]
        self._z = np.stack([b[1] * x - a[1] * y + self._z[1], b[2] * x - a[2] * y])
        return y
