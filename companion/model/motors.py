"""Motor model and mixer of the vehicle interface (spec/vehicle-interface.md, "Motor model").

By default the quad X in PX4 order: 1 front-right (CCW), 2 rear-left (CCW), 3 front-left (CW), 4 rear-right
(CW), rotors at 45 degrees and distance d from the centre of mass, body FRD. Any other layout (a hexa-, an
octo-, a coaxial or an uneven frame) is given rotor by rotor as PX4 gives it (CA_ROTORn_PX, _PY, _KM):
position in body FRD, and the yaw moment per thrust, positive for a CCW rotor.

- normalised command ``u = clamp((pwm - pwm_min) / (pwm_max - pwm_min), 0, 1)``
- rotor thrust ``T = T_max (a u^2 + (1 - a) u)``, ``a`` the thrust curve factor: 1 (the default) is
  the contract's ``T_max u^2``; PX4's THR_MDL_FAC has this form (0: thrust linear in the command, as
  its ESC calibration and THR_MDL_FAC = 0 assume)
- or, from ESC telemetry (issue 15, part 5), ``T = k w |w|`` with ``w`` the rotor's speed (rad/s, negative
  in reverse) and ``k`` (N s^2) from ``companion calibrate``: the thrust the rotor makes, whatever the
  battery's voltage or the ESC's response did to the command
- total thrust ``f = sum T_i``; torque ``M = sum r_i x (-T_i e3) + sum s_i c_tau T_i e3`` with
  s_i = +1 for CCW rotors and -1 for CW (the reaction torque of a CCW rotor yaws the body CW seen
  from above, which is +z in FRD).

Both directions are provided: (f, M) -> rotor thrust -> PWM (with clamping and 1 us quantisation),
and PWM -> rotor thrust -> (f, M). All functions accept a trailing axis of the rotors and any
leading batch shape. One vehicle's values (a 1-D array) go through the mixer and the thrust curve in
floats, the same equations: a dozen numpy calls on four numbers cost more than the arithmetic. The SITL
vehicle and the service's motor messages take that path (tests/test_motors.py holds it to the batch
form); the forward allocation's product (rotor_thrust_to_wrench) stays numpy's, as cheap, and so the
service's bits are unchanged. With more than four rotors, A^-1 is the pseudo-inverse (PX4's allocation:
the least-squares rotor thrusts that give the wrench).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

ROTOR_COUNT = 4
RPM_TO_RADPS = 2.0 * np.pi / 60.0
# Rotor azimuths from the body x axis, towards +y (right), in PX4 quad-X order.
_ROTOR_AZIMUTH_RAD = np.deg2rad([45.0, 225.0, 315.0, 135.0])
# +1: rotor spins CCW seen from above; -1: CW.
ROTOR_SPIN = np.array([1.0, 1.0, -1.0, -1.0])


def _clamp(x, lo: float, hi: float) -> np.ndarray:
    """``np.clip(x, lo, hi)`` (NaN kept), at half its cost on a few rotors."""
    return np.minimum(np.maximum(x, lo), hi)


def _command(t, a: float, sqrt):
    """The root u in [0, 1] of ``a u^2 + (1 - a) u = t``, a thrust fraction's normalised command: ``sqrt(t)``
    for a = 1, ``t`` for a = 0, else ``(sqrt(b^2 + 4 a t) - b) / (2 a)`` with b = 1 - a. ``sqrt``: numpy's for
    arrays, math's for a float (the same arithmetic)."""
    if a == 1.0:
        return sqrt(t)
    if a == 0.0:
        return t
    b = 1.0 - a
    return (sqrt(b * b + 4.0 * a * t) - b) / (2.0 * a)


@dataclass(frozen=True)
class MotorModel:
    """Quadratic-thrust motor model with PWM endpoints (vehicle-interface.md defaults)."""

    arm_length_m: float = 0.169
    thrust_max_n: float = 12.0
    yaw_moment_coeff_m: float = 0.0135
    pwm_min_us: float = 1000.0
    pwm_max_us: float = 2000.0
    thrust_curve_fac: float = 1.0
    # a layout other than the quad X, rotor by rotor (PX4's CA_ROTORn_PX, _PY, _KM); empty: the quad X
    rotor_px_m: tuple[float, ...] = ()
    rotor_py_m: tuple[float, ...] = ()
    rotor_km_m: tuple[float, ...] = ()
    # T = k w^2 from the rotor speed (ESC telemetry), N s^2 per rad^2; 0: not known
    thrust_coeff_n_s2: float = 0.0
    allocation: np.ndarray = field(init=False, repr=False, compare=False)
    allocation_inv: np.ndarray = field(init=False, repr=False, compare=False)
    _allocation_inv_rows: tuple = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.rotor_px_m:
            r = self.rotor_positions_body_m
            A = np.vstack([np.ones(len(r)), -r[:, 1], r[:, 0], np.asarray(self.rotor_km_m, dtype=float)])
        else:
            A = allocation_matrix(self.arm_length_m, self.yaw_moment_coeff_m)
        A_inv = np.linalg.inv(A) if A.shape[1] == 4 else np.linalg.pinv(A)
        object.__setattr__(self, "allocation", A)
        object.__setattr__(self, "allocation_inv", A_inv)
        object.__setattr__(self, "_allocation_inv_rows", tuple(tuple(row) for row in A_inv.tolist()))

    @property
    def rotor_count(self) -> int:
        return len(self.rotor_px_m) or ROTOR_COUNT

    @property
    def rotor_positions_body_m(self) -> np.ndarray:
        """Rotor positions r_i in body FRD, metres, shape (rotors, 3)."""
        if self.rotor_px_m:
            return np.column_stack([self.rotor_px_m, self.rotor_py_m, np.zeros(len(self.rotor_px_m))])
        return rotor_positions(self.arm_length_m)

    @property
    def rotor_km_signed_m(self) -> np.ndarray:
        """Each rotor's yaw moment per thrust (m), positive for a CCW rotor (PX4's CA_ROTORn_KM)."""
        if self.rotor_km_m:
            return np.asarray(self.rotor_km_m, dtype=float)
        return ROTOR_SPIN * self.yaw_moment_coeff_m

    # -- (f, M) -> PWM -----------------------------------------------------------------------
    def wrench_to_rotor_thrust(self, thrust_n, moment_body_nm) -> np.ndarray:
        """Rotor thrusts T = A^-1 [f, M] (unclamped; may be negative or above T_max)."""
        moment = np.asarray(moment_body_nm, dtype=float)
        if moment.ndim == 1:  # one (f, M): the same product, summed in floats (BLAS may round the last bit apart)
            f = float(thrust_n)
            mx, my, mz = moment.tolist()
            return np.array([a * f + b * mx + c * my + d * mz for a, b, c, d in self._allocation_inv_rows])
        thrust = np.broadcast_to(np.asarray(thrust_n, dtype=float), moment.shape[:-1])
        wrench = np.concatenate([thrust[..., None], moment], axis=-1)
        return wrench @ self.allocation_inv.T

    def mix(self, thrust_n: float, moment_body_nm) -> np.ndarray:
        """Rotor thrusts for (f, M) within [0, T_max], giving up yaw, then collective thrust, before roll
        and pitch, as an autopilot's mixer does when a demand saturates (PX4's desaturation; project
        model, docs/sitl.md). With ``T = A^-1 [f, M]``: within range, T itself. Otherwise the roll and
        pitch part ``T_rp`` (yaw zero) is scaled about its mean only if its spread exceeds T_max, then
        shifted as a whole into [0, T_max]; of the yaw part ``T_y``, the largest share ``s`` in [0, 1]
        that keeps ``T_rp + s T_y`` in range is added.
        """
        t_max = self.thrust_max_n
        full = self.wrench_to_rotor_thrust(thrust_n, moment_body_nm)
        rotors = full.tolist()
        if math.isfinite(sum(rotors)) and min(rotors) >= 0.0 and max(rotors) <= t_max:
            return full
        m = np.asarray(moment_body_nm, dtype=float)
        rp = self.wrench_to_rotor_thrust(thrust_n, np.array([m[0], m[1], 0.0]))
        yaw = full - rp
        spread = rp.max() - rp.min()
        if spread > t_max:
            mean = rp.mean()
            rp = mean + (rp - mean) * (t_max / spread)
        rp = rp + max(0.0, -rp.min()) - max(0.0, rp.max() - t_max)
        share = 1.0
        for r, y in zip(rp.tolist(), yaw.tolist(), strict=True):
            if y > 0.0:
                share = min(share, (t_max - r) / y)
            elif y < 0.0:
                share = min(share, -r / y)
        return rp + max(share, 0.0) * yaw

    def clamp_thrust(self, rotor_thrust_n: np.ndarray) -> np.ndarray:
        """What the rotors can realise: each T_i clamped to [0, T_max]."""
        return _clamp(rotor_thrust_n, 0.0, self.thrust_max_n)

    def thrust_to_pwm(self, rotor_thrust_n: np.ndarray, quantize: bool = True) -> np.ndarray:
        """PWM for each rotor thrust, inverting the thrust curve (command_of); clamped to the PWM range.

        With ``quantize`` the result is rounded to whole microseconds, as an ESC receives it.
        """
        t_max, lo, span = self.thrust_max_n, self.pwm_min_us, self.pwm_max_us - self.pwm_min_us
        if isinstance(rotor_thrust_n, np.ndarray) and rotor_thrust_n.ndim == 1:
            thrusts = rotor_thrust_n.tolist()
            if math.isfinite(sum(thrusts)):  # one vehicle: in floats (round as np.rint: half to even)
                a = self.thrust_curve_fac
                pwm = [lo + span * _command(min(max(t, 0.0), t_max) / t_max, a, math.sqrt) for t in thrusts]
                return np.array([round(p) for p in pwm] if quantize else pwm, dtype=float)
        u = self.command_of(_clamp(rotor_thrust_n, 0.0, t_max) / t_max)
        pwm = lo + span * u
        return np.rint(pwm) if quantize else pwm

    # -- PWM -> (f, M) -----------------------------------------------------------------------
    def pwm_to_rotor_thrust(self, pwm_us: np.ndarray) -> np.ndarray:
        """T = T_max (a u^2 + (1 - a) u) with u = clamp((pwm - pwm_min) / (pwm_max - pwm_min), 0, 1)."""
        a = self.thrust_curve_fac
        if isinstance(pwm_us, np.ndarray) and pwm_us.ndim == 1:  # one vehicle: in floats (NaN kept)
            lo, span, t_max, b = self.pwm_min_us, self.pwm_max_us - self.pwm_min_us, self.thrust_max_n, 1.0 - a
            u = [min(max((p - lo) / span, 0.0), 1.0) for p in pwm_us.tolist()]
            if a == 1.0:
                return np.array([t_max * v * v for v in u], dtype=float)
            return np.array([t_max * (a * v * v + b * v) for v in u], dtype=float)
        u = _clamp((np.asarray(pwm_us, dtype=float) - self.pwm_min_us) / (self.pwm_max_us - self.pwm_min_us), 0.0, 1.0)
        if a == 1.0:
            return self.thrust_max_n * u * u
        return self.thrust_max_n * (a * u * u + (1.0 - a) * u)

    def rpm_to_rotor_thrust(self, rpm) -> np.ndarray:
        """T = k w |w|, w = 2 pi rpm / 60 (rad/s; ESC telemetry's rpm, negative in reverse): a rotor's thrust
        from its speed, quadratic as momentum theory gives it at a fixed inflow (issue 15, part 5)."""
        return self.thrust_coeff_n_s2 * signed_speed_squared(rpm)

    def command_of(self, thrust_fraction) -> np.ndarray:
        """The normalised command u of a thrust fraction t = T / T_max (``_command``)."""
        return _command(np.asarray(thrust_fraction, dtype=float), self.thrust_curve_fac, np.sqrt)

    def rotor_thrust_to_wrench(self, rotor_thrust_n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(f, M) = A T: total thrust (N) and body torque (N m)."""
        wrench = np.asarray(rotor_thrust_n) @ self.allocation.T
        return wrench[..., 0], wrench[..., 1:]

    def pwm_to_wrench(self, pwm_us: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(f, M) from motor PWM, as the companion computes it from SERVO_OUTPUT_RAW."""
        return self.rotor_thrust_to_wrench(self.pwm_to_rotor_thrust(pwm_us))

    def pwm_step_thrust_n(self, rotor_thrust_n: np.ndarray) -> np.ndarray:
        """Thrust change of half a PWM microsecond at the given thrust: the quantisation error.

        ``dT = T_max (a ((u + h)^2 - u^2) + (1 - a) h)`` with ``h = 0.5 / (pwm_max - pwm_min)``.
        """
        u = self.command_of(_clamp(rotor_thrust_n, 0.0, self.thrust_max_n) / self.thrust_max_n)
        h = 0.5 / (self.pwm_max_us - self.pwm_min_us)
        a = self.thrust_curve_fac
        return self.thrust_max_n * (a * ((u + h) ** 2 - u * u) + (1.0 - a) * h)


def signed_speed_squared(rpm) -> np.ndarray:
    """w |w| (rad^2/s^2) of a rotor turning at ``rpm`` (negative in reverse), w = 2 pi rpm / 60."""
    w = np.asarray(rpm, dtype=float) * RPM_TO_RADPS
    return w * np.abs(w)


def rotor_positions(arm_length_m: float) -> np.ndarray:
    """r_i = d [cos a_i, sin a_i, 0] in body FRD for the PX4 quad-X azimuths, shape (4, 3)."""
    return arm_length_m * np.stack(
        [np.cos(_ROTOR_AZIMUTH_RAD), np.sin(_ROTOR_AZIMUTH_RAD), np.zeros(ROTOR_COUNT)], axis=-1
    )


def allocation_matrix(arm_length_m: float, yaw_moment_coeff_m: float) -> np.ndarray:
    """A with [f, Mx, My, Mz] = A T.

    ``r x (-T e3) = T (-r_y, r_x, 0)`` gives the roll and pitch rows; the yaw row is s_i c_tau.
    """
    r = rotor_positions(arm_length_m)
    return np.vstack([np.ones(ROTOR_COUNT), -r[:, 1], r[:, 0], ROTOR_SPIN * yaw_moment_coeff_m])


def symmetric_frame(rotors: int, arm_length_m: float, yaw_moment_coeff_m: float,
                    first_azimuth_deg: float) -> dict[str, tuple[float, ...]]:
    """A flat frame of ``rotors`` evenly spaced at ``arm_length_m``, the first at ``first_azimuth_deg`` from
    the nose towards the right, spins alternating CCW, CW around the frame: the ``rotor_px_m``,
    ``rotor_py_m`` and ``rotor_km_m`` of a MotorModel (a hexa X: 6 rotors from 30 degrees; an octo X: 8
    from 22.5)."""
    az = np.deg2rad(first_azimuth_deg + 360.0 / rotors * np.arange(rotors))
    spin = np.where(np.arange(rotors) % 2 == 0, 1.0, -1.0)
    return {"rotor_px_m": tuple((arm_length_m * np.cos(az)).tolist()),
            "rotor_py_m": tuple((arm_length_m * np.sin(az)).tolist()),
            "rotor_km_m": tuple((spin * yaw_moment_coeff_m).tolist())}


# ArduPilot's frames (AP_MotorsMatrix.cpp, setup_*_matrix): per (FRAME_CLASS, FRAME_TYPE), each motor in motor-
# number order as (angle from the nose towards the right, degrees; +1 CCW / -1 CW). Classes: 1 quad, 2 hexa,
# 3 octa, 4 octaquad (coaxial); types: 0 plus, 1 X, 13 DJI X, 14 clockwise X (AP_Motors_Class.h).
_CW, _CCW = -1.0, 1.0
ARDUPILOT_FRAMES: dict[tuple[int, int], tuple[tuple[float, float], ...]] = {
    (1, 0): ((90, _CCW), (-90, _CCW), (0, _CW), (180, _CW)),
    (1, 1): ((45, _CCW), (-135, _CCW), (-45, _CW), (135, _CW)),
    (2, 0): ((0, _CW), (180, _CCW), (-120, _CW), (60, _CCW), (-60, _CCW), (120, _CW)),
    (2, 1): ((90, _CW), (-90, _CCW), (-30, _CW), (150, _CCW), (30, _CCW), (-150, _CW)),
    (2, 13): ((30, _CCW), (-30, _CW), (-90, _CCW), (-150, _CW), (150, _CCW), (90, _CW)),
    (2, 14): ((30, _CCW), (90, _CW), (150, _CCW), (-150, _CW), (-90, _CCW), (-30, _CW)),
    (3, 0): ((0, _CW), (180, _CW), (45, _CCW), (135, _CCW), (-45, _CCW), (-135, _CCW), (-90, _CW), (90, _CW)),
    (3, 1): ((22.5, _CW), (-157.5, _CW), (67.5, _CCW), (157.5, _CCW), (-22.5, _CCW), (-112.5, _CCW), (-67.5, _CW),
             (112.5, _CW)),
    (3, 13): ((22.5, _CCW), (-22.5, _CW), (-67.5, _CCW), (-112.5, _CW), (-157.5, _CCW), (157.5, _CW), (112.5, _CCW),
              (67.5, _CW)),
    (3, 14): ((22.5, _CCW), (67.5, _CW), (112.5, _CCW), (157.5, _CW), (-157.5, _CCW), (-112.5, _CW), (-67.5, _CCW),
              (-22.5, _CW)),
    (4, 0): ((0, _CCW), (-90, _CW), (180, _CCW), (90, _CW), (-90, _CCW), (0, _CW), (90, _CCW), (180, _CW)),
    (4, 1): ((45, _CCW), (-45, _CW), (-135, _CCW), (135, _CW), (-45, _CCW), (45, _CW), (135, _CCW), (-135, _CW)),
    (4, 14): ((45, _CCW), (45, _CW), (135, _CW), (135, _CCW), (-135, _CCW), (-135, _CW), (-45, _CW), (-45, _CCW)),
}


def ardupilot_frame(frame_class: int, frame_type: int, arm_length_m: float, yaw_moment_coeff_m: float
                    ) -> dict[str, tuple[float, ...]] | None:
    """The ``rotor_px_m``, ``rotor_py_m`` and ``rotor_km_m`` of an ArduPilot frame in its motor order, rotor i
    at ``arm_length_m`` (d [cos a_i, sin a_i] in body FRD: AP_MotorsMatrix's roll factor cos(a + 90) and
    pitch factor cos(a) are -y and x of the unit arm) spinning s_i (km = s_i c_tau); None for a frame not in
    ARDUPILOT_FRAMES."""
    motors = ARDUPILOT_FRAMES.get((frame_class, frame_type))
    if motors is None:
        return None
    az = np.deg2rad([a for a, _ in motors])
    return {"rotor_px_m": tuple((arm_length_m * np.cos(az)).tolist()),
            "rotor_py_m": tuple((arm_length_m * np.sin(az)).tolist()),
            "rotor_km_m": tuple(s * yaw_moment_coeff_m for _, s in motors)}


def ardupilot_motor_order(model: MotorModel) -> tuple[tuple[int, int], tuple[int, ...]] | None:
    """An ArduPilot (FRAME_CLASS, FRAME_TYPE) this layout is, and for each of its rotors the ArduPilot motor
    number (1-based) at its place and spin; None when it is none of ARDUPILOT_FRAMES."""
    pos = model.rotor_positions_body_m[:, :2]
    arm = float(np.mean(np.hypot(pos[:, 0], pos[:, 1])))
    spin = np.sign(model.rotor_km_signed_m)
    for key, motors in ARDUPILOT_FRAMES.items():
        if len(motors) != model.rotor_count:
            continue
        ref = ardupilot_frame(*key, arm, 1.0)
        ref_pos = np.column_stack([ref["rotor_px_m"], ref["rotor_py_m"]])
        order = []
        for p, s in zip(pos, spin, strict=True):
            match = [m for m in range(len(motors)) if np.allclose(ref_pos[m], p, atol=1e-3 * arm)
                     and ref["rotor_km_m"][m] == s and m + 1 not in order]
            if not match:
                break
            order.append(match[0] + 1)
        else:
            return key, tuple(order)
    return None
