"""Sensor models: IMU (specific force and rate), GPS (position and velocity, latency, bias), motors.

Noise figures default to the paper's Table I (per sample at 200 Hz): GPS position 0.1 m, gyro
0.009 rad/s, accelerometer 0.097 m/s^2.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class ImuSpec:
    """IMU at the simulation rate: white noise plus an optional constant bias, body FRD."""

    accel_noise_mps2: float = 0.097
    gyro_noise_rps: float = 0.009
    accel_bias_mps2: np.ndarray = field(default_factory=lambda: np.zeros(3))
    gyro_bias_rps: np.ndarray = field(default_factory=lambda: np.zeros(3))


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
