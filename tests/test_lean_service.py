"""What the service's start leaves out (issue 16): scipy.stats, scipy.signal and scipy.optimize are not
imported by `companion run` (0.4 s of its start), and what replaced them computes the same: the gates'
chi-square quantiles and the output's Butterworth low-pass."""

import os
import subprocess
import sys

import numpy as np
import pytest
from scipy import signal
from scipy.stats import chi2

from companion.estimation.chi2 import chi2_quantile, chi2_survival
from companion.estimation.postfilter import CausalButterworth, butterworth_sos

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_the_service_does_not_import_the_heavy_scipy_parts():
    code = ("import sys, companion.service.run, companion.service.app; "
            "print(sorted(m for m in ('scipy.stats', 'scipy.signal', 'scipy.optimize') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], env={**os.environ, "PYTHONPATH": ROOT}, capture_output=True,
                         text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout


@pytest.mark.parametrize("dof", [1, 2, 3])
def test_chi2_quantiles_equal_scipys(dof):
    for p in (0.01, 0.1, 0.5, 0.9, 0.99, 0.9999, 0.99999, 1 - 1e-9):
        assert chi2_quantile(p, dof) == pytest.approx(chi2.ppf(p, dof), rel=1e-13)
    for x in (0.0, 0.1, 1.0, 7.8, 25.9, 60.0):
        assert chi2_survival(x, dof) == pytest.approx(chi2.sf(x, dof), rel=1e-12, abs=1e-300)
    with pytest.raises(ValueError):
        chi2_quantile(1.0, dof)


def test_the_butterworth_equals_scipys_design_and_filter():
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
