"""The mast flight (issue 24): a DJI Phantom 4 RTK hovering beside a sonic-anemometer mast, through the
pipeline a user runs (bench/mast.py: import, calibrate against the mast on the first 200 s, replay and
the live service), scored on the remaining 247 s. Read from ../shared/data/real-flights/; skipped where
the folder is absent."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
import mast  # noqa: E402

pytestmark = pytest.mark.skipif(not mast.TLOG.is_file(), reason=f"the mast flight is not here ({mast.FLIGHT})")


@pytest.fixture(scope="module", params=["with EXTENDED_SYS_STATE", "without EXTENDED_SYS_STATE"])
def report(request, tmp_path_factory):
    ess = request.param.startswith("with ")
    return mast.mast_run(tmp_path_factory.mktemp("mast"), ess=ess, with_live=ess, speed=40.0)


def test_the_service_estimates_from_the_first_frame_and_keeps_every_esc_report(report):
    assert report["frames"]["ESC_STATUS"] == 4471
    assert any("joined in flight at t=100.00 s" in e for e in report["events"]), report["events"][:5]
    assert report["resets"] == 0
    s = report["score"]
    assert s.valid_share >= 0.90, s.valid_share
    assert s.horizontal[10].scored == s.horizontal[10].blocks == 25


def test_the_wind_is_inside_its_own_two_sigma_widened_by_the_masts(report):
    assert report["score"].horizontal[10].coverage >= 0.85


def test_the_vertical_is_not_claimed_where_the_thrust_does_not_separate_it(report):
    s = report["score"]
    assert s.valid_vertical_share == 0.0 or s.vertical[10].rmse_mps <= 0.3
    assert "the vertical drag is not identified" in report["calibration"]


def test_the_wind_is_nearer_the_mast_than_the_masts_own_sonics_are_to_each_other(report):
    """Not the issue's target (below): that the estimate beats no wind by far and sits within the mast's
    own spread (its 21.3 m sonic against its 14.7 m one: 0.71 m/s on 10 s blocks)."""
    h = report["score"].horizontal
    spread = report["peers"]["the mast's 21.3 m sonic against its 14.7 m"].horizontal
    no_wind = report["peers"]["no wind"].horizontal
    assert h[10].rmse_mps <= spread[10].rmse_mps
    assert h[60].rmse_mps <= 0.5 * no_wind[60].rmse_mps


def test_live_over_udp_gives_the_replays_wind(report):
    if "live_identical" not in report:
        pytest.skip("the live run is made with EXTENDED_SYS_STATE only")
    assert report["live_identical"], (report["live_records"], report["replay_records"])


def test_calibrate_reads_the_esc_speeds_alone_and_a_hover_is_said_not_to_separate_drag_from_wind(report):
    """Without the reference, the ESC speeds are enough to calibrate from (it refused: "0 motor outputs"); on a
    hover the drag and the offset are reported as not separated from the wind, not printed. (The whole fit
    in wind takes minutes on this flight: `companion calibrate REPLAYED --config ...` shows it.)"""
    import numpy as np

    from companion.analysis.calibrate import flight_data_from_log, hover_cannot_separate
    from companion.estimation.identification_wind import WindFitResult
    from companion.service.config import load_config

    cfg = load_config(mast.CONFIG)
    data, _ = flight_data_from_log([str(report["replayed"])], cfg.airframe, cfg.link)
    assert data.rpm_k0_n_s2 == cfg.airframe.motors.thrust_coeff_n_s2 and len(data.t_s) > 4000
    names = {"drag_quadratic_m2": 3, "drag_linear_kgps": 3, "accel_offset_body_mps2": 2, "thrust_tilt_rad": 2,
             "thrust_scale": 1}
    result = WindFitResult({k: np.full(n, 9.0) for k, n in names.items()}, {k: np.zeros(n) for k, n in names.items()},
                           {k: np.ones(n, bool) for k, n in names.items()}, np.zeros(1), np.zeros((1, 2)),
                           np.zeros((1, 2)), np.zeros(3), np.zeros(3), 1)
    hover_cannot_separate(result, np.full(len(data.t_s), 0.1), cfg.airframe)  # ground speed, m/s
    assert not result.identified["drag_linear_kgps"].any() and result.identified["thrust_scale"].all()
    assert "the flight hovered" in result.messages[0]
    assert np.array_equal(result.values["drag_linear_kgps"], cfg.airframe.drag_linear_kgps)


@pytest.mark.xfail(strict=True, reason="issue 24's target, not reached: measured 10 s 0.61, 60 s 0.47 m/s "
                                       "(DJI 0.43 / 0.20); docs/estimator.md 'The mast flight' says what limits it")
def test_issue_24_accuracy_target(report):
    h = report["score"].horizontal
    assert h[10].rmse_mps <= 0.40 and h[60].rmse_mps <= 0.20
