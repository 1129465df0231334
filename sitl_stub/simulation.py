"""The closed-loop simulation: plant (companion.model), motors, wind, disturbances and sensors.

One step of ``dt``:
  0. the vehicle starts in the flat state of the reference at t = 0 (or at rest where [initial]
     says);
  1. the caller's controller turns a state (truth, or an estimate) and ``reference()`` into (f, M);
  2. ``step(f, M)`` realises them through the motor model (or ideally), integrates the plant by RK4
     with wind, Delta1 and Delta2 held over the step, and projects R back onto SO(3)
     (dynamics.rigid_body_step);
  3. the sensors sample the new state: the IMU every step (specific force with the thrust that
     acted over the step), GPS and motor outputs on their own schedules.

A scenario with [ground] starts on the ground and ends there: the motors are off until it arms, idle
until the mission's take-off, driven by the controller in flight, idle again after touchdown and off
once it disarms. The ground holds the vehicle (zero velocity, level, the heading kept) while the
thrust cannot lift it, and the accelerometer then reads the ground's reaction, ``R^T (-g e3)``. With
[battery] the thrust a PWM gives falls with the time since arming.

``fly()`` runs it with the controller on truth. Same scenario and seed give the same run.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import numpy as np

from companion.control.geometric import GeometricController, flat_state
from companion.control.reference import FlatReference
from companion.model import so3
from companion.model.dynamics import RATE, ROT, RigidBodyModel, rigid_body_step
from companion.model.state import RigidBodyState
from sitl_stub.scenario import Scenario
from sitl_stub.sensors import GpsReceiver, NormalDraws, Vibration

MAV_LANDED_STATE_ON_GROUND, MAV_LANDED_STATE_IN_AIR = 1, 2  # MAVLink MAV_LANDED_STATE
LANDED_AFTER_S = 0.5  # on the ground this long after the descent began: landed (the land detector)


@dataclass
class StepSamples:
    """What the sensors produced during one step (GPS fixes and motor output may be absent)."""

    t_s: float
    accel_body_mps2: np.ndarray
    gyro_body_rps: np.ndarray
    gps: list  # (t_sample_s, t_arrival_s, pos_ned, vel_ned)
    pwm_us: np.ndarray | None


@dataclass
class FlightRecord:
    """Truth and sensor data of one run, as arrays. Truth is on the step grid t_s (K+1 points);
    commands and IMU samples belong to steps 1..K (the IMU sample at t_s[k+1])."""

    scenario: str
    seed: int
    dt_s: float
    t_s: np.ndarray
    state: np.ndarray  # (K+1, 18), companion.model.dynamics layout
    wind_ned: np.ndarray  # (K+1, 3)
    ref_pos_ned: np.ndarray  # (K+1, 3)
    thrust_cmd_n: np.ndarray  # (K,)
    moment_cmd_nm: np.ndarray  # (K, 3)
    thrust_n: np.ndarray  # (K,) realised
    moment_nm: np.ndarray  # (K, 3) realised
    rotor_thrust_n: np.ndarray  # (K, rotors) realised
    specific_force_true: np.ndarray  # (K, 3) at t_s[1:]
    imu_accel: np.ndarray  # (K, 3)
    imu_gyro: np.ndarray  # (K, 3)
    gps_t_sample_s: np.ndarray
    gps_t_arrival_s: np.ndarray
    gps_pos_ned: np.ndarray
    gps_vel_ned: np.ndarray
    motor_t_s: np.ndarray
    motor_pwm_us: np.ndarray
    force_dist_ned: np.ndarray
    torque_dist_body: np.ndarray
    on_ground: np.ndarray | None = None  # (K+1,) bool: the ground holds the vehicle
    armed: np.ndarray | None = None  # (K+1,) bool

    @property
    def pos_ned(self) -> np.ndarray:
        return self.state[:, 0:3]

    @property
    def vel_ned(self) -> np.ndarray:
        return self.state[:, 3:6]

    @property
    def rot_body_to_ned(self) -> np.ndarray:
        return self.state[:, ROT].reshape(-1, 3, 3)

    @property
    def rate_body(self) -> np.ndarray:
        return self.state[:, RATE]


class Simulation:
    """A scenario being flown; see the module docstring for the step contract."""

    def __init__(self, scenario: Scenario, seed: int = 0, record: bool = True):
        """``record=False`` keeps no history (a SITL that runs for hours); the duration may then be inf."""
        self.scenario = scenario
        self.recording = record
        self.seed = seed
        self.airframe = scenario.airframe
        self.model = RigidBodyModel(scenario.airframe)
        self.motors = scenario.airframe.motors
        self.dt = scenario.dt_s
        self.n_steps = int(round(scenario.duration_s / scenario.dt_s)) if math.isfinite(scenario.duration_s) \
            else math.inf
        if record and not math.isfinite(self.n_steps):
            raise ValueError("a recorded simulation needs a finite duration")
        rng_wind, rng_imu, rng_gps = np.random.default_rng(seed).spawn(3)
        self._imu_draws = NormalDraws(rng_imu, 6)  # accelerometer, then gyro noise, each step
        imu = scenario.imu
        self._imu_floats = (np.asarray(imu.accel_bias_mps2, float).tolist(),
                            np.asarray(imu.gyro_bias_rps, float).tolist(), float(imu.accel_noise_mps2),
                            float(imu.gyro_noise_rps))
        self.wind = copy.deepcopy(scenario.wind)  # it holds run state (turbulence)
        self.wind.reset(rng_wind, self.dt)
        self.gps = GpsReceiver(scenario.gps, rng_gps)
        self.delta1 = np.asarray(scenario.force_dist_ned_n, dtype=float)
        self.delta2 = np.asarray(scenario.torque_dist_body_nm, dtype=float)
        self._field_constants = self.model.field_constants
        self._specific_force = self.model.scalar_specific_force()
        self._d1, self._d2 = self.delta1.tolist(), self.delta2.tolist()
        self.k = 0
        self.ground = scenario.ground
        self.on_ground = self.ground is not None
        self._landed_at_s: float | None = None
        self._touchdown_s = -math.inf
        self._lifted_off = False
        self.vibration = (Vibration(scenario.imu, self.dt, np.random.default_rng([seed, 0x71B]))
                          if scenario.imu.vibrates else None)
        if self.ground is not None:
            traj = scenario.trajectory
            self._ground_ned = np.asarray(traj.ground_ned_m, float)
            level = so3.exp(np.array([0.0, 0.0, traj(0.0).yaw_rad]))
            start = RigidBodyState(self._ground_ned.copy(), np.zeros(3), level, np.zeros(3))
        elif scenario.initial_pos_ned_m is None:
            # start in the state that flies the reference exactly (differential flatness)
            start = flat_state(scenario.trajectory(0.0), self.airframe)
        else:
            start = RigidBodyState.at_rest(scenario.initial_pos_ned_m)
        self._state = start.to_array()[None, :]
        self._next_motor_s = 1.0 / scenario.motors.rate_hz
        if record:
            self._alloc_record()
        self._record_truth(0)

    # ------------------------------------------------------------------ interface
    @property
    def t_s(self) -> float:
        return self.k * self.dt

    @property
    def done(self) -> bool:
        return self.k >= self.n_steps

    def truth(self) -> RigidBodyState:
        return RigidBodyState.from_array(self._state[0])

    def reference(self) -> FlatReference:
        return self.scenario.trajectory(self.t_s)

    def make_controller(self) -> GeometricController:
        """The scenario's controller (gains from its [controller] table)."""
        return GeometricController(self.airframe, self.scenario.controller_gains)

    def step(self, thrust_cmd_n: float, moment_cmd_nm: np.ndarray) -> StepSamples:
        """Advance the plant one step under the commanded (f, M); return the new sensor samples."""
        k, dt = self.k, self.dt
        wind_now = self.wind_ned
        physical = self.scenario.motors.realisation == "pwm"
        mode = self.motor_mode
        if mode == "fly":
            # a physical vehicle's mixer desaturates; the paper's ideal plant realises (f, M) as given
            rotor_cmd = (self.motors.mix if physical else self.motors.wrench_to_rotor_thrust)(thrust_cmd_n,
                                                                                            moment_cmd_nm)
        else:  # on the ground: the rotors off, or idling
            idle = self.ground.idle_thrust_fraction if mode == "idle" else 0.0
            rotor_cmd = np.full(self.motors.rotor_count, idle * self.motors.thrust_max_n)
        pwm = self.motors.thrust_to_pwm(rotor_cmd, quantize=True)
        if physical or mode != "fly":
            rotor = self.motors.pwm_to_rotor_thrust(pwm) * self._battery_factor()
            thrust, moment = self.motors.rotor_thrust_to_wrench(rotor)
            thrust = float(thrust)
        else:
            rotor = rotor_cmd
            thrust, moment = float(thrust_cmd_n), np.asarray(moment_cmd_nm, dtype=float)

        new = np.array(rigid_body_step(self._state[0].tolist(), dt, thrust, np.asarray(moment).tolist(),
                                       wind_now.tolist(), self._d1, self._d2, self._field_constants))[None, :]
        if self.ground is not None:
            self._ground_contact(new)
        self._state = new
        self.k = k + 1
        t = self.k * dt
        self._record_truth(self.k)

        x = new[0].tolist()
        if self.on_ground:  # the ground's reaction balances gravity: R^T [0, 0, -g], R's third row times -g
            g, rot = -self.airframe.gravity_mps2, x[ROT]
            sf_list = [rot[6] * g, rot[7] * g, rot[8] * g]
        else:
            sf_list = list(self._specific_force(x, thrust, self.wind_ned.tolist(), self._d1))
        sf = np.array(sf_list)
        # the IMU: specific force and rate, plus bias, white noise and the rotors' vibration, in floats
        accel_bias, gyro_bias, accel_std, gyro_std = self._imu_floats
        noise = self._imu_draws.next()
        accel_list = [sf_list[i] + accel_bias[i] + accel_std * noise[i] for i in range(3)]
        if self.vibration is not None:
            shake = self.vibration.sample(thrust / self.airframe.hover_thrust_n)
            accel_list = [accel_list[i] + shake[i] for i in range(3)]
        accel = np.array(accel_list)
        rate = x[RATE]
        gyro = np.array([rate[i] + gyro_bias[i] + gyro_std * noise[3 + i] for i in range(3)])

        tol = 0.5 * dt
        self.gps.maybe_sample(t, new[0, 0:3], new[0, 3:6], tol)
        fixes = self.gps.release(t, tol)
        pwm_out = None
        if t + tol >= self._next_motor_s:
            pwm_out = pwm
            self._next_motor_s += 1.0 / self.scenario.motors.rate_hz
            if self.recording:
                self._motor_t.append(t)
                self._motor_pwm.append(pwm)
        self.rotor_thrust_n, self.thrust_n, self.moment_nm = rotor, thrust, moment
        self.pwm_us = pwm  # what the motors are driven with now (reported at the motor rate)
        self.specific_force = sf
        if not self.recording:
            return StepSamples(t, accel, gyro, fixes, pwm_out)

        i = k
        self._thrust_cmd[i] = thrust_cmd_n
        self._moment_cmd[i] = moment_cmd_nm
        self._thrust[i] = thrust
        self._moment[i] = moment
        self._rotor[i] = rotor
        self._sf[i] = sf
        self._accel[i] = accel
        self._gyro[i] = gyro
        self._gps.extend(fixes)
        return StepSamples(t, accel, gyro, fixes, pwm_out)

    # ------------------------------------------------------------------ the ground phase
    @property
    def motor_mode(self) -> str:
        """"fly" (the controller drives the motors), "idle" (armed on the ground) or "off" (disarmed)."""
        g = self.ground
        if g is None:
            return "fly"
        t = self.t_s
        if self._landed_at_s is not None:
            return "idle" if t < self._landed_at_s + g.disarm_after_landing_s else "off"
        if t < g.arm_s:
            return "off"
        return "idle" if t < self.scenario.trajectory.takeoff_s else "fly"

    @property
    def armed(self) -> bool:
        return self.motor_mode != "off"

    @property
    def landed_state(self) -> int:
        """MAV_LANDED_STATE, as a land detector says it: IN_AIR from the first lift-off (the hops of a
        take-off do not count) until landed (on the ground LANDED_AFTER_S into the descent), ON_GROUND
        before and after."""
        if self.ground is None:
            return MAV_LANDED_STATE_IN_AIR
        flying = self._lifted_off and self._landed_at_s is None
        return MAV_LANDED_STATE_IN_AIR if flying else MAV_LANDED_STATE_ON_GROUND

    def _battery_factor(self) -> float:
        """The thrust a PWM gives now over what it gave when the vehicle armed (battery sag, [battery])."""
        loss = self.scenario.thrust_loss_per_s
        if loss <= 0.0:
            return 1.0
        armed_at = self.ground.arm_s if self.ground is not None else 0.0
        return max(0.5, 1.0 - loss * max(self.t_s - armed_at, 0.0))

    def _ground_contact(self, new: np.ndarray) -> None:
        """The ground at the mission's ground point holds the vehicle while the thrust cannot lift it: it
        leaves when the free dynamics move it up, and a descent that reaches the ground stops there (a
        hard, level touchdown, the heading kept). Landed once on the ground LANDED_AFTER_S into the
        descent."""
        x = new[0]
        z_ground = self._ground_ned[2]
        if self.on_ground and x[5] < 0.0:  # climbing: lift-off
            self.on_ground = False
            self._lifted_off = True
        elif not self.on_ground and x[2] >= z_ground and x[5] >= 0.0:
            self.on_ground = True
            self._touchdown_s = self.t_s + self.dt
        if not self.on_ground:
            return
        R = x[ROT].reshape(3, 3)
        x[ROT] = so3.exp(np.array([0.0, 0.0, math.atan2(R[1, 0], R[0, 0])])).reshape(9)
        x[2] = z_ground
        x[3:6] = 0.0
        x[RATE] = 0.0
        traj = self.scenario.trajectory
        t = self.t_s + self.dt
        if self._landed_at_s is None and t >= traj.land_s and t - self._touchdown_s >= LANDED_AFTER_S:
            self._landed_at_s = t

    def record_thrust_n(self, k: int) -> float:
        """The thrust realised over step k (0-based), as the plant flew it."""
        return float(self._thrust[k])

    @property
    def state(self) -> np.ndarray:
        """The current true state, (18,) in the companion.model.dynamics layout (a copy)."""
        return self._state[0].copy()

    def state_list(self) -> list[float]:
        """The current true state as 18 floats, in the companion.model.dynamics layout."""
        return self._state[0].tolist()

    def record(self) -> FlightRecord:
        """The run so far as arrays (call once done)."""
        k = self.k
        gps = self._gps
        return FlightRecord(
            scenario=self.scenario.name, seed=self.seed, dt_s=self.dt,
            t_s=np.arange(k + 1) * self.dt, state=self._truth[: k + 1].copy(),
            wind_ned=self._wind[: k + 1].copy(), ref_pos_ned=self._ref[: k + 1].copy(),
            thrust_cmd_n=self._thrust_cmd[:k].copy(), moment_cmd_nm=self._moment_cmd[:k].copy(),
            thrust_n=self._thrust[:k].copy(), moment_nm=self._moment[:k].copy(),
            rotor_thrust_n=self._rotor[:k].copy(), specific_force_true=self._sf[:k].copy(),
            imu_accel=self._accel[:k].copy(), imu_gyro=self._gyro[:k].copy(),
            gps_t_sample_s=np.array([g[0] for g in gps]), gps_t_arrival_s=np.array([g[1] for g in gps]),
            gps_pos_ned=np.array([g[2] for g in gps]).reshape(-1, 3),
            gps_vel_ned=np.array([g[3] for g in gps]).reshape(-1, 3),
            motor_t_s=np.array(self._motor_t),
            motor_pwm_us=np.array(self._motor_pwm).reshape(-1, self.motors.rotor_count),
            force_dist_ned=self.delta1.copy(), torque_dist_body=self.delta2.copy(),
            on_ground=self._on_ground[: k + 1].copy(), armed=self._armed[: k + 1].copy(),
        )

    # ------------------------------------------------------------------ internals
    def _alloc_record(self) -> None:
        K = self.n_steps
        self._truth = np.empty((K + 1, 18))
        self._on_ground = np.zeros(K + 1, bool)
        self._armed = np.zeros(K + 1, bool)
        self._wind = np.empty((K + 1, 3))
        self._ref = np.empty((K + 1, 3))
        self._thrust_cmd = np.empty(K)
        self._moment_cmd = np.empty((K, 3))
        self._thrust = np.empty(K)
        self._moment = np.empty((K, 3))
        self._rotor = np.empty((K, self.motors.rotor_count))
        self._sf = np.empty((K, 3))
        self._accel = np.empty((K, 3))
        self._gyro = np.empty((K, 3))
        self._gps: list = []
        self._motor_t: list = []
        self._motor_pwm: list = []

    def _record_truth(self, k: int) -> None:
        t = k * self.dt
        self.wind_ned = self.wind.sample(t)
        if self.recording:
            self._truth[k] = self._state[0]
            self._on_ground[k] = self.on_ground
            self._armed[k] = self.armed
            self._wind[k] = self.wind_ned
            self._ref[k] = self.scenario.trajectory(t).pos_ned


def fly(scenario: Scenario, seed: int = 0) -> FlightRecord:
    """Fly ``scenario`` with its geometric controller on the true state; return the record."""
    sim = Simulation(scenario, seed)
    controller = sim.make_controller()
    while not sim.done:
        out = controller.update(sim.truth(), sim.reference(), sim.dt)
        sim.step(out.thrust_n, out.moment_body_nm)
    return sim.record()
