"""A plant step outside RK4's stability region for the plant's fastest mode is refused before the run, naming
simulation.plant_substeps and the substeps that would do (config/scenario_file.hpp, sim/rk4_stability.hpp):
the refusal matches what the integrator does, no shipped scenario is refused, a Monte Carlo set whose plants
would need it is refused before any run, and ehservo-rt --check-config refuses a rig whose --sim would."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import ehservo
from ehservo.robustness import plants as mc
from ehservo.robustness.plants import MonteCarloError, PlantSet, check_plant_set
from ehservo.scenarios import config_root, loop_overrides
from ehservo.theta import of_plant

TUNED = config_root() / "cases" / "tuned" / "case2_C1_1khz_delay1.toml"
FAST_SPOOL = {"plant.valve.spool_dynamics": True,  # 960 Hz: the top of the study's spools
              "plant.valve.spool_natural_frequency_rad_s": 6031.9}
EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "acceptance" / "scenarios" / "press_axis.toml"


def _needed(exc: ehservo.ConfigError) -> int:
    (issue,) = [i for i in exc.issues if i[1] == "simulation.plant_substeps"]
    found = re.search(r"plant_substeps = (\d+) or more would do", issue[2])
    assert found, issue[2]
    return int(found.group(1))


def test_the_refusal_names_the_key_the_mode_and_the_substeps_that_would_do():
    with pytest.raises(ehservo.ConfigError) as refused:
        ehservo.load_case(TUNED, {**FAST_SPOOL, "simulation.plant_substeps": 2})
    (issue,) = refused.value.issues
    assert issue[0] == str(TUNED) and issue[1] == "simulation.plant_substeps"
    assert "2 gives a plant step of 0.0005 s, outside RK4's stability region for the spool (6031.9 rad/s" in issue[2]
    assert "the integrator would diverge, not the controller" in issue[2]
    needed = _needed(refused.value)
    ehservo.load_case(TUNED, {**FAST_SPOOL, "simulation.plant_substeps": needed})
    with pytest.raises(ehservo.ConfigError):
        ehservo.load_case(TUNED, {**FAST_SPOOL, "simulation.plant_substeps": needed - 1})


def test_the_refusal_is_what_the_integrator_does():
    # One substep short of the refusal's count the plant's own RK4 grows without bound from a step of the
    # command; at the count it settles. The check predicts the integrator, not a rule of thumb.
    with pytest.raises(ehservo.ConfigError) as refused:
        ehservo.load_case(TUNED, {**FAST_SPOOL, "simulation.plant_substeps": 1})
    needed = _needed(refused.value)
    config = ehservo.load_case(TUNED, {**FAST_SPOOL, "simulation.plant_substeps": needed})
    plant = ehservo.AsymmetricCylinder(config)
    init = config.to_dict()["initial_state"]
    start = np.array([init["position_m"], init["velocity_m_s"], init["p1_pa"], init["p2_pa"], 0.0, 0.0])

    def largest_spool_after(substeps: int) -> float:
        state, largest = start.copy(), 0.0
        with np.errstate(over="ignore", invalid="ignore"):
            for k in range(2000):  # 2 s of the 1 kHz loop, the command held at 1 % of full opening
                state = plant.step(state, 0.01, k * 1e-3, 1e-3, substeps)
                largest = max(largest, abs(state[4])) if np.isfinite(state[4]) else np.inf
        return largest

    assert largest_spool_after(needed) < 0.02
    assert largest_spool_after(needed - 1) > 1e3


def _shipped_scenarios() -> list[Path]:
    files = sorted(config_root().rglob("*.toml")) + [EXAMPLE]
    return [f for f in files if re.search(r"(?m)^\[simulation\]", f.read_text(encoding="utf-8"))]


@pytest.mark.parametrize("path", _shipped_scenarios(), ids=lambda p: p.name)
def test_no_shipped_scenario_is_refused(path):
    ehservo.load_case(path)


def test_a_monte_carlo_set_whose_fast_spools_the_step_cannot_hold_is_refused_before_any_run():
    plants = PlantSet.of_scenario(TUNED, {"simulation.plant_substeps": 2}, vary=("spool",), margin=0.0, seed=1)
    with pytest.raises(MonteCarloError, match=r"simulation\.plant_substeps: .*or more would do"):
        check_plant_set(plants)


def test_a_monte_carlo_set_whose_plants_fail_only_together_is_refused_before_any_run():
    # A stiff oil on a light mass: at this 13.7 ms plant step each end of βe and of m alone keeps the oil spring
    # inside RK4's region, their corner does not, and the set draws plants near that corner.
    overrides = {"simulation.controller_period_s": 0.0137, "simulation.plant_substeps": 1,
                 "plant.valve.spool_dynamics": False, "metrics.window_s": 1.0, "simulation.duration_s": 2.0}
    plants = PlantSet.of_scenario(ehservo.case_path(2), overrides, vary=("bulk_modulus", "mass"), margin=0.1, seed=1)
    d = plants.base().to_dict()
    for u in (u for u in mc.UNCERTAINTIES if u.name in plants.vary):
        for iv in u.intervals(d):
            for end in iv.widened(0.1):
                ehservo.load_case(2, {**overrides, iv.key: end})  # each end alone loads
    refused = []
    for i in range(200):
        try:
            plants.sample(i)
        except ehservo.ConfigError as exc:
            refused.append(str(exc))
    assert refused and "oil spring" in refused[0]
    with pytest.raises(MonteCarloError, match=r"--margin 0\.1: the plants at a corner of the drawn intervals "
                       r"\(.*\) are refused: simulation\.plant_substeps: 1 .*oil spring.*2 or more would do") as refusal:
        check_plant_set(plants)
    # the corner named is the stiff oil on the light mass: βe at its largest, m at its smallest
    named = dict(re.findall(r"(plant\.[a-z_]+) = ([0-9.e+-]+)", str(refusal.value)))
    (bulk,), (mass,) = (u.intervals(d) for u in mc.UNCERTAINTIES if u.name in ("bulk_modulus", "mass"))
    assert float(named["plant.bulk_modulus_pa"]) == pytest.approx(bulk.widened(0.1)[1], rel=1e-3)
    assert float(named["plant.mass_kg"]) == pytest.approx(mass.widened(0.1)[0], rel=1e-3)


def test_a_drawn_period_is_checked_where_its_plant_step_is_longest():
    # The plant step of a drawn period P is P / ceil(P / s), s the scenario's own: largest (s itself) at a
    # multiple of s inside the interval, not at its ends. Here both ends give shorter steps and the stiff oil on
    # the light mass holds there; at P = s it does not, and 3 of 20,000 plants of this set were refused at load
    # before the check looked there.
    overrides = {"simulation.controller_period_s": 0.0137, "simulation.plant_substeps": 1,
                 "plant.valve.spool_dynamics": False, "metrics.window_s": 1.0, "simulation.duration_s": 2.0}
    plants = PlantSet.of_scenario(ehservo.case_path(2), overrides, vary=("bulk_modulus", "mass", "period"),
                                  margin=0.1, seed=1)
    with pytest.raises(MonteCarloError, match=r"the plants at a corner .*oil spring") as refusal:
        check_plant_set(plants)
    period = float(re.search(r"simulation\.controller_period_s = ([0-9.e+-]+)", str(refusal.value))[1])
    assert period == pytest.approx(0.0137, rel=1e-3)  # the one multiple of the 13.7 ms step inside [5.5, 22] ms
    d = plants.base().to_dict()
    ends = [c for c in mc.corners(plants, d) if c["simulation.controller_period_s"] != pytest.approx(0.0137)]
    for corner in ends:  # at the interval's own ends every corner loads
        ehservo.load_case(2, {**overrides, **corner,
                              **loop_overrides(plants.base(), corner["simulation.controller_period_s"])})


def test_the_corners_are_the_plants_the_set_draws_at_its_extremes():
    # Ci and kq at each corner's own βe, as the draw converts them: every corner's θ at an end of the widened box
    plants = PlantSet.of_scenario(TUNED, {}, vary=mc.DEFAULT_VARY, margin=0.1, seed=1)
    d = plants.base().to_dict()
    lo, hi = (np.array(d["parameter_box"][k]) for k in ("theta_min", "theta_max"))
    lo, hi = lo - 0.1 * (hi - lo), hi + 0.1 * (hi - lo)
    found = set()
    for corner in mc.corners(plants, d):
        theta = of_plant(mc.plant_table(d, corner))
        at_lo, at_hi = np.isclose(theta, lo, rtol=1e-9), np.isclose(theta, hi, rtol=1e-9)
        assert (at_lo | at_hi).all(), (corner, theta)
        found.add(tuple(at_hi))
    assert len(found) == 16  # every combination of θ's ends


def test_ehservo_rt_check_config_refuses_a_rig_whose_sim_step_is_unstable(tmp_path):
    for f in (config_root() / "rig").iterdir():
        shutil.copy(f, tmp_path / f.name)
    scenario = tmp_path / "scenario.toml"
    text = scenario.read_text(encoding="utf-8")
    text = re.sub(r"(?m)^plant_substeps = 20\b", "plant_substeps = 1", text, count=1)
    text = re.sub(r"(?m)^spool_dynamics = false", "spool_dynamics = true", text, count=1)
    text = re.sub(r"(?m)^spool_natural_frequency_rad_s = [0-9.e]+", "spool_natural_frequency_rad_s = 3769.9", text,
                  count=1)
    scenario.write_text(text, encoding="utf-8")
    rt = Path(sys.executable).with_name("ehservo-rt")
    run = subprocess.run([str(rt), "--check-config", str(tmp_path / "rig.toml")], capture_output=True, text=True,
                         timeout=60)
    assert run.returncode == 2, run.stdout
    assert f"{scenario}: simulation.plant_substeps: 1 gives a plant step of 0.001 s" in run.stderr
    assert "or more would do" in run.stderr
