"""Airframe parameters: Table I defaults, TOML loading, rejection of unknown keys and bad values."""

import numpy as np
import pytest

from companion.config_tables import ConfigError, parse_toml
from companion.model.airframe import Airframe, airframe_from_table, load_airframe


def test_defaults_are_the_papers_table_one():
    a = Airframe()
    assert a.mass_kg == 2.0
    np.testing.assert_array_equal(np.diag(a.inertia_kgm2), [0.02, 0.02, 0.04])
    np.testing.assert_allclose(a.drag_quadratic_m2, [0.03265, 0.03265, 0.01633])
    assert a.gravity_mps2 == 9.81
    assert a.air_density_kgm3 == 1.225
    assert a.motors.arm_length_m == 0.169
    assert a.motors.thrust_max_n == 12.0


def test_load_from_file(tmp_path):
    path = tmp_path / "af.toml"
    path.write_text(
        "mass_kg = 1.5\ninertia_kgm2 = [[0.01, 0.001, 0.0], [0.001, 0.012, 0.0], [0.0, 0.0, 0.02]]\n"
        "[drag]\nlinear_kgps = [0.1, 0.1, 0.05]\n[motors]\nthrust_max_n = 8.0\n"
        "[disturbance]\nforce_ned_n = [0.5, 0.8, -1.0]\n"
    )
    a = load_airframe(path)
    assert a.mass_kg == 1.5
    assert a.inertia_kgm2[0, 1] == 0.001
    np.testing.assert_array_equal(a.drag_linear_kgps, [0.1, 0.1, 0.05])
    np.testing.assert_array_equal(a.drag_quadratic_m2, Airframe().drag_quadratic_m2)
    assert a.motors.thrust_max_n == 8.0
    np.testing.assert_array_equal(a.disturbance_force_ned_n, [0.5, 0.8, -1.0])


def test_load_accepts_an_airframe_table(tmp_path):
    path = tmp_path / "af.toml"
    path.write_text("[airframe]\nmass_kg = 3.0\n")
    assert load_airframe(path).mass_kg == 3.0


@pytest.mark.parametrize(
    "text, key",
    [
        ("mass_kg = -1.0", "airframe.mass_kg"),
        ("mass_kg = 0.0", "airframe.mass_kg"),
        ("mass_kg = 'heavy'", "airframe.mass_kg"),
        ("mass_kg = nan", "airframe.mass_kg"),
        ("masss_kg = 2.0", "airframe.masss_kg"),
        ("inertia_kgm2 = [0.02, -0.02, 0.04]", "airframe.inertia_kgm2"),
        ("inertia_kgm2 = [[0.02, 0.1, 0], [0.1, 0.02, 0], [0, 0, 0.04]]", "airframe.inertia_kgm2"),
        ("inertia_kgm2 = [[0.02, 0.001, 0], [0, 0.02, 0], [0, 0, 0.04]]", "airframe.inertia_kgm2"),
        ("inertia_kgm2 = [0.02, 0.02]", "airframe.inertia_kgm2"),
        ("[drag]\nquadratic_m2 = [0.03, -0.03, 0.01]", "airframe.drag.quadratic_m2[1]"),
        ("[drag]\ncd = 1", "airframe.drag.cd"),
        ("[motors]\npwm_min_us = 2000\npwm_max_us = 1000", "airframe.motors.pwm_max_us"),
        ("[motors]\nthrust_max_n = 4.0", "airframe.motors.thrust_max_n"),
        ("[motors]\nkv = 900", "airframe.motors.kv"),
        ("drag = 3", "airframe.drag"),
        ("air_density_kgm3 = 0", "airframe.air_density_kgm3"),
    ],
)
def test_bad_values_are_rejected_naming_the_key(text, key):
    with pytest.raises(ConfigError) as info:
        airframe_from_table(parse_toml(text))
    assert str(info.value).startswith(key + ":"), str(info.value)


def test_file_errors_name_the_file(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("mass_kg = [")
    with pytest.raises(ConfigError, match="bad.toml: not valid TOML"):
        load_airframe(path)
    with pytest.raises(ConfigError, match="cannot read"):
        load_airframe(tmp_path / "missing.toml")
