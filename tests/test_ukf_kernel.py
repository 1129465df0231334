"""The compiled IMU interval (companion/estimation/ukf_kernel.py) against the numpy steps it replaces.

Two filters, one compiled and one on the numpy reference (``UkfConfig(compiled=False)``), are fed the
same recorded flight; after every IMU sample their means and covariances agree to 1e-9, and at the end
they have counted the same events. The flight is varied so that every outcome of the interval happens:
held thrust reports of every age (the thrust-hold error), lost samples that a GPS fix splits (an interval
propagated only), an accelerometer spike (gated), a covariance that is not positive definite (repaired),
the adapted noise, and each optional state. The service's output on the recorded replay fixture agrees
to 1e-9 too (``tests/data/replay-case3.mcap``, every value of every record).
"""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from companion.estimation.nav_models import NavNoise
from companion.estimation.ukf import UkfConfig, WindUKF
from companion.model import so3
from companion.model.measurements import GpsMeasurement, ImuMeasurement
from companion.model.state import RigidBodyState

TOL = 1e-9


@pytest.fixture(scope="module")
def flight():
    from sitl_stub.scenario import load_scenario
    from sitl_stub.simulation import fly

    sc = load_scenario("case3").copy(duration_s=6.0)
    return sc, fly(sc, 3)


def _pair(sc, rec, **config):
    x0 = RigidBodyState.from_array(rec.state[0])
    filters = []
    for compiled in (True, False):
        cfg = UkfConfig(compiled=compiled, **config)
        filters.append(WindUKF(sc.airframe, x0, cfg, force_dist_ned_n=sc.force_dist_ned_n,
                               accel_noise_var0=[0.3, 0.3, 0.5]))
    assert filters[0].kernel == "compiled" and filters[1].kernel == "numpy"
    return filters


def _agree(a: WindUKF, b: WindUKF, where: str) -> None:
    assert a.t_s == b.t_s, where
    d_vec = np.abs(a._vec - b._vec).max()
    d_rot = np.abs(a._rot - b._rot).max()
    d_cov = (np.abs(a._P - b._P) / np.maximum(1.0, np.abs(b._P))).max()
    assert max(d_vec, d_rot, d_cov) <= TOL, f"{where}: mean {d_vec:.2e}, rotation {d_rot:.2e}, covariance {d_cov:.2e}"


def _fly_both(filters, rec, *, drop=(), spike_at=None, break_cov_at=None, fortran_rot_at=None):
    """Feed the flight to both filters (10 Hz GPS fixes, motor reports at 50 Hz held in between),
    checking them against each other after every IMU sample."""
    gps_every = 20
    fixes = {int(round(t / rec.dt_s)): i for i, t in enumerate(rec.gps_t_arrival_s) if i % gps_every == 0}
    worst = 0.0
    for k in range(len(rec.imu_accel)):
        report = k - k % 4  # the newest motor report: every fourth sample
        age = (k - report) * rec.dt_s
        accel = rec.imu_accel[k].copy()
        if k == spike_at:
            accel[0] += 500.0
        for f in filters:
            if k == break_cov_at:
                f._P = f._P.copy()
                f._P[3, 3] = -1e-3  # not positive definite: the next interval repairs its factor
                f._factor_of = None
            if k == fortran_rot_at:  # a small attitude error, not symmetric: read transposed, it would show
                f._rot = np.asfortranarray(f._rot @ so3.exp(np.array([0.02, -0.01, 0.03])))
            f.hold_thrust(rec.thrust_n[report], age)
            if k not in drop:
                f.update(ImuMeasurement(rec.t_s[k + 1], accel, rec.imu_gyro[k]))
        if k + 1 in fixes:
            i = fixes[k + 1]
            for f in filters:
                f.update(GpsMeasurement(rec.gps_t_sample_s[i], rec.gps_pos_ned[i], rec.gps_vel_ned[i]))
        _agree(*filters, f"sample {k}")
        a, b = filters
        worst = max(worst, np.abs(a._vec - b._vec).max())
    for f in filters:
        f.flush()
    _agree(*filters, "end")
    assert filters[0].counters == filters[1].counters
    assert filters[0].last_nis == pytest.approx(filters[1].last_nis, rel=1e-9)
    assert filters[0].accel_noise_sigma() == pytest.approx(filters[1].accel_noise_sigma(), rel=1e-9)
    return filters[0].counters, worst


def test_every_interval_agrees_with_the_numpy_steps(flight):
    sc, rec = flight
    noise = NavNoise(accel_noise_max_mps2=6.0)
    counters, worst = _fly_both(_pair(sc, rec, noise=noise), rec, drop=range(300, 330), spike_at=500,
                                break_cov_at=700)
    print(f"default layout: largest mean difference {worst:.1e}; counters {dict(counters)}")
    assert counters["imu_interval_split"] >= 1  # a fix inside the long interval: a point propagated only
    assert counters["accel_gate"] >= 1
    assert counters["covariance_repair"] >= 1


@pytest.mark.parametrize("blocks", [
    dict(estimate_force_disturbance=True),
    dict(estimate_accel_bias=True, estimate_thrust_scale=True, fusion_horizon_s=0.1),
])
def test_the_optional_states_agree_with_the_numpy_steps(flight, blocks):
    sc, rec = flight
    counters, worst = _fly_both(_pair(sc, rec, **blocks), rec)
    print(f"{blocks}: largest mean difference {worst:.1e}")
    assert counters["accel_gate"] == 0 and counters["reset"] == 0


def test_a_fixed_noise_and_no_thrust_error_agree(flight):
    sc, rec = flight
    noise = NavNoise(thrust_hold_q_n2ps=0.0, thrust_hold_rate_nps=0.0)  # the paper's setting
    _fly_both(_pair(sc, rec, noise=noise), rec)


def test_the_kinematic_model_and_its_smoother_agree_with_the_numpy_steps(flight, monkeypatch):
    """The identification's INS (``UkfConfig(kinematic=True)``, record_history) compiled against the numpy
    steps: after every sample, and the smoothed states and covariances at the end. The flight has a lost
    stretch that a fix splits, a covariance that is not positive definite at an interval's start (its
    factor repaired) and a prediction that is not (its gain solved by the caller, then repaired)."""
    sc, rec = flight
    x0 = RigidBodyState.from_array(rec.state[0])
    filters = [WindUKF(sc.airframe, x0, UkfConfig(compiled=compiled, kinematic=True), record_history=True)
               for compiled in (True, False)]
    assert [f.kernel for f in filters] == ["compiled", "numpy"]
    indefinite_at = 900  # this interval's process noise takes a velocity variance below zero
    for f in filters:
        noise_of = f._process_noise

        def bent(dt, f=f, noise_of=noise_of):
            Q = noise_of(dt)
            if f._bend:
                Q = Q.copy()
                Q[6, 6] -= 1.0
            return Q

        f._bend = False
        monkeypatch.setattr(f, "_process_noise", bent)
    gps = {int(round(t / rec.dt_s)): i for i, t in enumerate(rec.gps_t_arrival_s) if i % 20 == 0}
    for k in range(len(rec.imu_accel)):
        for f in filters:
            if k == 700:
                f._P = f._P.copy()
                f._P[3, 3] = -1e-3
                f._factor_of = None
            f._bend = k == indefinite_at
            f.hold_thrust(rec.thrust_n[k - k % 4])
            if not 300 <= k < 330:
                f.update(ImuMeasurement(rec.t_s[k + 1], rec.imu_accel[k], rec.imu_gyro[k]))
        if k + 1 in gps:
            i = gps[k + 1]
            for f in filters:
                f.update(GpsMeasurement(rec.gps_t_sample_s[i], rec.gps_pos_ned[i], rec.gps_vel_ned[i]))
        _agree(*filters, f"sample {k}")
    for f in filters:
        f.flush()
    assert filters[0].counters == filters[1].counters
    assert filters[0].counters["covariance_repair"] >= 2 and filters[0].counters["imu_interval_split"] >= 1
    smoothed = [f.smooth() for f in filters]
    assert len(smoothed[0]) == len(smoothed[1]) > 1000
    for (t_a, x_a, P_a), (t_b, x_b, P_b) in zip(*smoothed, strict=True):
        assert t_a == t_b
        d = x_a.minus(x_b)
        assert np.abs(d).max() <= TOL and (np.abs(P_a - P_b) / np.maximum(1.0, np.abs(P_b))).max() <= TOL, t_a
    # the means alone (the identification's): the same recursion without the covariances
    times, vecs, rots = filters[0].smoothed_means()
    assert np.array_equal(times, [t for t, _, _ in smoothed[0]])
    assert np.array_equal(vecs, [x.vector() for _, x, _ in smoothed[0]])
    assert np.array_equal(rots, [x.rot_body_to_ned for _, x, _ in smoothed[0]])


def _replay_records(tmp_path, kernel: str, **estimator):
    from mcap.reader import make_reader

    from companion.analysis.replay import replay
    from companion.service.config import ServiceConfig

    out = tmp_path / f"{kernel}.mcap"
    cfg = ServiceConfig()
    cfg = replace(cfg, estimator=replace(cfg.estimator, kernel=kernel, **estimator))
    replay("tests/data/replay-case3.mcap", str(out), cfg, progress=False)
    records = []
    with out.open("rb") as fh:
        for _, channel, msg in make_reader(fh).iter_messages(log_time_order=False):
            if channel.message_encoding == "json":
                records.append((channel.topic, msg.log_time, json.loads(msg.data)))
            else:
                records.append((channel.topic, msg.log_time, msg.data))
    return records


def _values_agree(a, b, path=""):
    """Every number within 1e-9 (relative above 1), everything else equal; returns the largest difference."""
    if isinstance(a, dict):
        assert a.keys() == b.keys(), path
        return max([_values_agree(a[k], b[k], f"{path}.{k}") for k in a if k != "step_us"], default=0.0)
    if isinstance(a, list):
        assert len(a) == len(b), path
        pairs = enumerate(zip(a, b, strict=True))
        return max([_values_agree(x, y, f"{path}[{i}]") for i, (x, y) in pairs], default=0.0)
    if isinstance(a, float) and not isinstance(b, bool):
        if np.isnan(a):
            assert np.isnan(b), path
            return 0.0
        d = abs(a - b) / max(1.0, abs(a))
        assert d <= TOL, f"{path}: {a!r} against {b!r}"
        return d
    assert a == b, f"{path}: {a!r} against {b!r}"
    return 0.0


@pytest.mark.parametrize("estimator", [{}, dict(estimate_accel_bias=True, estimate_thrust_scale=True)])
def test_the_replayed_flight_agrees_with_the_numpy_steps(tmp_path, estimator):
    compiled = _replay_records(tmp_path, "compiled", **estimator)
    reference = _replay_records(tmp_path, "numpy", **estimator)
    assert [(t, lt) for t, lt, _ in compiled] == [(t, lt) for t, lt, _ in reference]
    worst = max(_values_agree(a, b, f"{t}@{lt}") for (t, lt, a), (_, _, b) in zip(compiled, reference, strict=True))
    print(f"{len(compiled)} records, {estimator or 'default'}: largest difference {worst:.1e}")
    assert sum(t == "/wind" for t, _, _ in compiled) > 2000


_UNDER_WX = """
import ctypes, sys
libc = ctypes.CDLL(None, use_errno=True)
if libc.prctl(65, 1, 0, 0, 0) != 0:  # PR_SET_MDWE, PR_MDWE_REFUSE_EXEC_GAIN (Linux 6.3)
    print("no PR_SET_MDWE"); sys.exit(3)
import numpy as np
from companion.estimation.ukf import WindUKF
from companion.estimation.ukf_kernel_api import KERNEL
from companion.model.airframe import Airframe
from companion.model.state import RigidBodyState
f = WindUKF(Airframe(), RigidBodyState(np.zeros(3), np.zeros(3), np.eye(3), np.zeros(3)))
print(f.kernel, KERNEL.how, KERNEL.error)
"""


@pytest.mark.parametrize("cache", ["warm", "empty"])
def test_where_wx_is_denied_the_cached_kernel_loads_and_a_build_falls_back(tmp_path, cache):
    """With W^X enforced on the process (systemd's MemoryDenyWriteExecute), the ahead-of-time module in the
    cache still loads (it is an ordinary shared library), while building it, or numba's JIT, cannot: the
    filter then runs the numpy steps and keeps the reason, without a crash."""
    import os
    import subprocess
    import sys

    from companion.estimation.ukf_kernel_api import KERNEL

    env = dict(os.environ)
    if cache == "warm":
        assert KERNEL.load() is not None, KERNEL.describe()
        if KERNEL.how == "jit":
            pytest.skip(f"no ahead-of-time module on this machine: {KERNEL.error}")
    else:
        env["XDG_CACHE_HOME"] = str(tmp_path)
        env.pop("CACHE_DIRECTORY", None)
    out = subprocess.run([sys.executable, "-c", _UNDER_WX], capture_output=True, text=True, timeout=600, env=env)
    if out.returncode == 3:
        pytest.skip("this kernel cannot deny W^X to a process (PR_SET_MDWE)")
    assert out.returncode == 0, out.stderr
    kernel, how, reason = out.stdout.strip().split(" ", 2)
    if cache == "warm":
        assert (kernel, how) == ("compiled", "loaded"), out.stdout
    else:
        assert kernel == "numpy" and "executable memory" in reason, out.stdout
        # the failed build is remembered: the next process does not compile again, and says why
        assert list((tmp_path / "companion-wind").glob("*.failed"))
        again = subprocess.run([sys.executable, "-c", _UNDER_WX], capture_output=True, text=True, timeout=600,
                               env=env)
        assert again.returncode == 0 and "failed before" in again.stdout, again.stdout + again.stderr


def test_the_jit_fallback_agrees_too(flight, monkeypatch):
    """Where the ahead-of-time module cannot be built, numba's JIT in the process runs the same kernel."""
    import companion.estimation.ukf as ukf
    from companion.estimation.ukf_kernel_api import KernelLoader

    jit = KernelLoader(aot=False)
    monkeypatch.setattr(ukf, "KERNEL", jit)
    sc, rec = flight
    _fly_both(_pair(sc, rec, noise=NavNoise(accel_noise_max_mps2=6.0)), rec, spike_at=100)
    assert jit.how == "jit", jit.describe()


def test_a_rotation_that_is_not_c_ordered_is_read_right(flight):
    """The ahead-of-time module reads arrays as C-ordered without checking; the filter hands it such."""
    sc, rec = flight
    _fly_both(_pair(sc, rec), rec, fortran_rot_at=50)


def test_the_compiled_modules_name_covers_the_constants_it_compiles_in(tmp_path, monkeypatch):
    """The slot constants (ukf_kernel_slots) are compiled into the module: a change to that file must name a
    new module (issue 25, point 14), as a change to the kernel or to so3 does."""
    from pathlib import Path

    from companion.estimation import ukf_kernel_api as kapi
    from companion.estimation import ukf_kernel_slots

    before = kapi.module_name()
    copy = tmp_path / "ukf_kernel_slots.py"
    copy.write_bytes(Path(ukf_kernel_slots.__file__).read_bytes() + b"\n# a slot moved\n")
    swapped = tuple(copy if Path(p).name == "ukf_kernel_slots.py" else p for p in kapi.SOURCES)
    assert swapped != kapi.SOURCES  # the file is among the sources
    monkeypatch.setattr(kapi, "SOURCES", swapped)
    assert kapi.module_name() != before



def test_a_build_that_times_out_is_remembered_and_a_failure_is_tried_again_a_day_later(tmp_path, monkeypatch):
    """Issue 25, point 14: a build's TimeoutExpired was not remembered (a Pi would start a 15-minute build at every
    start) while any failure was remembered for good. Both are remembered now, and tried again after a day."""
    import os
    import subprocess
    import time

    from companion.estimation import ukf_kernel_api as kapi

    calls = []

    def slow(*args, **kwargs):
        calls.append(args)
        raise subprocess.TimeoutExpired(args[0], kwargs.get("timeout"))

    monkeypatch.setattr(kapi.subprocess, "run", slow)
    first = kapi.KernelLoader(directory=tmp_path)
    first.load()
    assert "timed out" in first.error and len(calls) == 1
    failed = next(tmp_path.glob("*.failed"))
    second = kapi.KernelLoader(directory=tmp_path)
    second.load()
    assert "failed before" in second.error and len(calls) == 1  # not built again at the next start
    old = time.time() - kapi.RETRY_FAILED_BUILD_S - 60.0
    os.utime(failed, (old, old))
    third = kapi.KernelLoader(directory=tmp_path)
    third.load()
    assert len(calls) == 2 and "timed out" in third.error  # a day on: tried again


def test_the_kernel_and_its_loader_do_not_import_each_other():
    """ukf_kernel takes its slots from ukf_kernel_slots, not from ukf_kernel_api (which imports ukf_kernel for the
    JIT fallback): the two no longer import each other (issue 25, point 14)."""
    import ast
    from pathlib import Path

    from companion.estimation import ukf_kernel_api as kapi

    tree = ast.parse(Path(kapi.__file__).with_name("ukf_kernel.py").read_text())
    imported = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    imported |= {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    assert "companion.estimation.ukf_kernel_api" not in imported
    assert "companion.estimation.ukf_kernel_slots" in imported
