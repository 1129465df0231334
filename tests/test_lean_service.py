"""What the service's start leaves out (issue 16): scipy is not imported by `companion run` at all (scipy.stats,
scipy.signal and scipy.optimize were 0.4 s of its start, scipy.linalg for one LAPACK call 0.3 s), nor by a SITL
vehicle flying Dryden turbulence over a link (scipy.linalg, 0.3 s of every SITL process), nor scipy.stats and
scipy.signal by the review; and what replaced them computes the same: the gates' chi-square quantiles, the
Butterworth low-pass, the covariance's Cholesky factor (tests/test_unscented.py) and the turbulence's
discretisation (tests/test_wind.py)."""

import os
import subprocess
import sys

import numpy as np
import pytest

from companion.estimation.chi2 import chi2_quantile, chi2_survival
from companion.estimation.postfilter import CausalButterworth, butterworth_sos

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _printed(code: str) -> str:
    """What a fresh interpreter running ``code`` with the project on its path prints."""
    out = subprocess.run([sys.executable, "-c", code], env={**os.environ, "PYTHONPATH": ROOT}, capture_output=True,
                         text=True, check=True, timeout=60)
    return out.stdout.strip()


def test_the_service_does_not_import_scipy():
    code = ("import sys, companion.service.run, companion.service.app; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] == 'scipy'))")
    assert _printed(code) == "[]"


def test_a_sitl_vehicle_flying_turbulence_over_a_link_does_not_import_scipy():
    """`sitl-stub --connect` on the real-vehicle scenario (Dryden turbulence, ArduPilot's IMU low-pass), 0.5 s at
    4x towards a port nobody reads; the modules it loaded are printed as it exits."""
    code = ("import atexit, runpy, sys; "
            "atexit.register(lambda: print(sorted(m for m in sys.modules if m.split('.')[0] == 'scipy'))); "
            "sys.argv = ['sitl-stub', '--scenario', 'real-vehicle', '--duration', '0.5', '--speed', '4', "
            "'--connect', 'udpout:127.0.0.1:9', '--autopilot', 'ardupilot', '--firmware', '4.6']; "
            "runpy.run_module('sitl_stub', run_name='__main__')")
    assert _printed(code).splitlines()[-1] == "[]"  # after what the SITL prints of its flight


def test_the_review_and_the_sitl_vehicle_leave_out_scipy_stats_and_signal():
    """Every fleet row, review and ArduPilot-profile SITL paid their 1.2 s imports each (session 15's profile of
    the test suite: imports were a seventh of its CPU): the same chi-square quantiles and Butterworth now."""
    code = ("import sys, companion.analysis.review, sitl_stub.mavlink_vehicle; from sitl_stub.sensors import LowPass2; "
            "LowPass2(20.0, 400.0, 6); "
            "print(sorted(m for m in ('scipy.stats', 'scipy.signal') if m in sys.modules))")
    assert _printed(code) == "[]"
    from scipy import signal  # here, not at the module's top: every test worker would import it to collect

    from sitl_stub.sensors import LowPass2

    for fc, fs in ((20.0, 400.0), (80.0, 1000.0)):
        lp = LowPass2(fc, fs, 3)
        b, a = signal.butter(2, fc / (0.5 * fs))
        np.testing.assert_allclose(lp.b, b, rtol=0, atol=1e-15)
        np.testing.assert_allclose(lp.a, a, rtol=0, atol=1e-15)


@pytest.mark.parametrize("dof", [1, 2, 3])
def test_chi2_quantiles_equal_scipys(dof):
    from scipy.stats import chi2

    for p in (0.01, 0.1, 0.5, 0.9, 0.99, 0.9999, 0.99999, 1 - 1e-9):
        assert chi2_quantile(p, dof) == pytest.approx(chi2.ppf(p, dof), rel=1e-13)
    for x in (0.0, 0.1, 1.0, 7.8, 25.9, 60.0):
        assert chi2_survival(x, dof) == pytest.approx(chi2.sf(x, dof), rel=1e-12, abs=1e-300)
    with pytest.raises(ValueError):
        chi2_quantile(1.0, dof)


def test_the_butterworth_equals_scipys_design_and_filter():
    from scipy import signal

    for fc, fs in ((1.0, 200.0), (1.0, 50.0), (5.0, 20.0), (0.3, 10.0)):
        np.testing.assert_allclose(butterworth_sos(fc, fs), signal.butter(2, fc, btype="low", fs=fs, output="sos"),
                                   rtol=0, atol=1e-15)
    x = np.random.default_rng(1).normal(size=(500, 3)).cumsum(axis=0)
    sos = butterworth_sos(1.0, 50.0)
    ref, _ = signal.sosfilt(sos, x, axis=0, zi=signal.sosfilt_zi(sos)[:, :, None] * x[0][None, None, :])
    stream = CausalButterworth(1.0, 50.0)
    np.testing.assert_allclose(np.array([stream.step(v) for v in x]), ref, rtol=0, atol=1e-12)
    with pytest.raises(ValueError):
        butterworth_sos(30.0, 50.0)
