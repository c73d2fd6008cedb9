"""Scenario validation through the bindings: every bad input names what is wrong."""

from __future__ import annotations

import pytest

import ehservo

CASE1 = ehservo.case_path(1).read_text()


def issues_of(text, overrides=None):
    with pytest.raises(ehservo.ConfigError) as info:
        ehservo.load_case_text(text, "bad.toml", overrides)
    return info.value.issues


def replaced(old, new, text=CASE1):
    assert old in text, old
    return text.replace(old, new, 1)


def keys(issues):
    return [key for _, key, _ in issues]


@pytest.mark.parametrize("case", [1, 2, 3])
def test_shipped_cases_load(case):
    config = ehservo.load_case(case)
    assert config.name == f"case{case}"
    assert "C1" in config.controller_keys


@pytest.mark.parametrize(
    ("old", "new", "key", "words"),
    [
        ("mass_kg = 100.0\nbulk", "mass_kg = -100.0\nbulk", "plant.mass_kg", "must be > 0"),
        ("area_a1_m2 = 3e-3\narea_a2_m2 = 1.6e-3\nvolume_v01_m3 = 0.8e-3\nvolume_v02_m3 = 1.9e-3\ninternal",
         "area_a1_m2 = -3e-3\narea_a2_m2 = 1.6e-3\nvolume_v01_m3 = 0.8e-3\nvolume_v02_m3 = 1.9e-3\ninternal",
         "plant.area_a1_m2", "must be > 0"),
        ("bulk_modulus_pa = 2e8", "bulk_modulus_pa = nan", "plant.bulk_modulus_pa", "finite"),
        ("bulk_modulus_pa = 2e8", "bulk_modulus_pa = inf", "plant.bulk_modulus_pa", "finite"),
        ("bulk_modulus_pa = 2e8", 'bulk_modulus_pa = "2e8"', "plant.bulk_modulus_pa", "expected a number"),
        ("rho0_m = 0.01", "rho0_m = 0.0001", "controllers.C1.performance.rho0_m", "must be > rho_inf_m"),
        ("position_m = 0.015", "position_m = 0.009", "controllers.C1.performance.rho0_m", "Remark 1"),
        ("theta_min = [1.3,", "theta_min = [1.8,", "parameter_box.theta_min[0]", "must be <= theta_max[0]"),
        ("kind = \"cosine\"", "kind = \"square\"", "trajectory.kind", "is not one of"),
        ("rate_theta = [4.5e3, 4e9, 9e-10, 1e-4]", "rate_theta = [4.5e3, 4e9]", "controllers.C1.rate_theta",
         "array of 4"),
        ("seed = 1", "seed = -1", "plant.position_noise.seed", "non-negative integer"),
        ("sample_time_s = 1e-4", "sample_time_s = 1e-12", "plant.position_noise.sample_time_s", "must be >= 1e-7"),
        ("plant_substeps = 1 ", "plant_substeps = 4294967298 ", "simulation.plant_substeps", "does not fit an int"),
        ("plant_substeps = 1 ", "plant_substeps = 2000000 ", "simulation.plant_substeps", "must lie in [1, 100000]"),
        ("amplitude_m = 0.02", "amplitude_m = 1.5", "trajectory.amplitude_m", "outside the stroke"),
        ("position_m = 0.015", "position_m = 2.0", "initial_state.position_m", "strictly inside the stroke"),
        ("window_s = 5.0", "window_s = 1e-6", "metrics.window_s", "must be >= simulation.controller_period_s"),
    ],
)
def test_bad_value_is_named(old, new, key, words):
    issues = issues_of(replaced(old, new))
    assert any(k == key and words in message for _, k, message in issues), issues
    assert all(file == "bad.toml" for file, _, _ in issues)


def test_observer_bandwidth_must_suit_the_sampling():
    with pytest.raises(ehservo.ConfigError) as info:
        ehservo.load_case(2, {"controllers.C2.observer_bandwidth_rad_s": 3e4})
    assert keys(info.value.issues) == ["controllers.C2.observer_bandwidth_rad_s"]


def test_unknown_key_is_an_error_with_its_line():
    issues = issues_of(replaced("mass_kg = 100.0\nbulk", "mass_kg = 100.0\nmass_lb = 220.0\nbulk"))
    (issue,) = [i for i in issues if i[1] == "plant.mass_lb"]
    assert "unknown key" in issue[2] and "line" in issue[2]


def test_missing_key_is_an_error():
    issues = issues_of(replaced("viscous_friction_n_s_per_m = 150.0\n", ""))
    assert ("bad.toml", "plant.viscous_friction_n_s_per_m", "missing key") in issues


def test_every_violation_is_reported_at_once():
    text = replaced("mass_kg = 100.0\nbulk", "mass_kg = -100.0\nbulk")
    text = replaced("rho0_m = 0.01", "rho0_m = 0.0001", text)
    text = replaced("theta_min = [1.3,", "theta_min = [1.8,", text)
    text = replaced("bulk_modulus_pa = 2e8", "bulk_modulus_pa = nan", text)
    found = set(keys(issues_of(text)))
    assert {
        "plant.mass_kg",
        "controllers.C1.performance.rho0_m",
        "parameter_box.theta_min[0]",
        "plant.bulk_modulus_pa",
    } <= found


def test_syntax_error_names_the_line():
    issues = issues_of(replaced("mass_kg = 100.0", "mass_kg = = 100.0"))
    assert len(issues) == 1 and "syntax" in issues[0][2] and issues[0][1].startswith("line ")


def test_base_inheritance_and_overrides():
    config = ehservo.load_case(1)
    d = config.to_dict()["controllers"]
    assert d["C2"]["k1"] == d["C1"]["k1"] and d["C2"]["networks"] is False and d["C2"]["label"] == "PPARC"
    tuned = ehservo.load_case(1, {"controllers.C1.k1": 20.0})
    assert tuned.to_dict()["controllers"]["C1"]["k1"] == 20.0


def test_override_of_unknown_key_and_bad_override_value_are_errors():
    with pytest.raises(ehservo.ConfigError) as info:
        ehservo.load_case(1, {"plant.mass_lb": 1.0})
    assert keys(info.value.issues) == ["plant.mass_lb"]
    assert "no 'mass_lb' in [plant]; did you mean 'mass_kg'?" in str(info.value)
    with pytest.raises(ehservo.ConfigError) as info:
        ehservo.load_case(1, {"simulation.controller_period_s": -1e-4})
    assert "simulation.controller_period_s" in keys(info.value.issues)
    assert "(the value of the override simulation.controller_period_s = -0.0001, not the file's)" in str(info.value)


def test_missing_file_is_a_config_error(tmp_path):
    with pytest.raises(ehservo.ConfigError) as info:
        ehservo.load_case(tmp_path / "nope.toml")
    assert "cannot be opened" in str(info.value)


def test_unknown_controller_is_a_key_error():
    with pytest.raises(KeyError, match="no controller 'C9'"):
        ehservo.simulate(ehservo.load_case(1), "C9")


def test_a_bound_in_a_rig_file_is_named_with_its_line(tmp_path):
    from ehservo import _core
    from ehservo.scenarios import config_root

    shipped = config_root() / "rig"
    text = (shipped / "rig.toml").read_text()
    bad = text.replace("heartbeat_period_s = 0.05", "heartbeat_period_s = -0.05", 1)
    line = bad[:bad.index("heartbeat_period_s = -0.05")].count("\n") + 1
    (tmp_path / "rig.toml").write_text(bad)
    (tmp_path / "scenario.toml").write_text((shipped / "scenario.toml").read_text())
    with pytest.raises(ehservo.ConfigError) as info:
        _core.load_rig(str(tmp_path / "rig.toml"))
    [(file, key, message)] = [i for i in info.value.issues if i[1] == "bus.heartbeat_period_s"]
    assert message.endswith(f" (line {line})"), message
