"""``ehservo commission --sim --tune`` from a cylinder that is not the paper's: its bulk modulus 25 % below
Table 1 (θ2 below Table 2's box) and its valve 20 % weaker (θ4 = 0.12, the box's edge). The rehearsal excites the rig scenario's plant
with ehservo-rt, identifies it, tunes the rig's controller (PPNARC) on the identified box and deploys; the
deployed gains must do better on that very plant than the ones the rig ships with."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

import ehservo
from ehservo import _core
from ehservo.scenarios import config_root, loop_overrides, simulate

EHSERVO = Path(sys.executable).with_name("ehservo")
PLAN = config_root() / "rig" / "excitation.toml"
OFF_NOMINAL = {"bulk_modulus_pa = 2e8": "bulk_modulus_pa = 1.5e8", "valve_gain_kq = 1e-7": "valve_gain_kq = 0.8e-7"}


@pytest.fixture(scope="module")
def commissioned(tmp_path_factory):
    d = tmp_path_factory.mktemp("machine")
    scenario = (config_root() / "rig" / "scenario.toml").read_text()
    for a, b in OFF_NOMINAL.items():
        assert a in scenario
        scenario = scenario.replace(a, b)
    (d / "scenario.toml").write_text(scenario)
    (d / "rig.toml").write_text((config_root() / "rig" / "rig.toml").read_text())
    out = d / "out"
    run = subprocess.run([EHSERVO, "commission", d / "rig.toml", "--plan", PLAN, "--sim", "--tune", "--trials", "8",
                          "--plants", "8", "--check-plants", "16", "--workers", "1", "--out", out],
                         capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stdout + run.stderr
    return d, out, run.stdout


def test_commission_writes_every_step_and_a_rig_file_the_node_loads(commissioned):
    d, out, stdout = commissioned
    for f in ("excite/excite.csv", "identification/identified.toml", "identification/identification.json",
              "identification/report.md", "tuning/tuned.toml", "tuning/summary.md", "check/summary.md",
              "deploy/rig.toml", "deploy/scenario.toml", "report.md"):
        assert (out / f).is_file(), f
    rig = _core.load_rig(str(out / "deploy" / "rig.toml"))
    truth = _core.AsymmetricCylinder(ehservo.load_case(d / "scenario.toml")).theta
    assert all(lo <= t <= hi for lo, t, hi in zip(rig.scenario.theta_min, truth, rig.scenario.theta_max))
    assert "1/4 excite" in stdout and "4/4 deploy" in stdout and "/etc/ehservo/" in stdout


def test_the_deployed_gains_do_better_on_that_plant_than_the_shipped_ones(commissioned):
    d, out, _ = commissioned
    machine = ehservo.load_case(d / "scenario.toml")
    truth = {f"plant.{k}": v for k, v in machine.to_dict()["plant"].items() if not isinstance(v, dict)}
    truth.update({f"plant.unmodelled.{k}": v for k, v in machine.to_dict()["plant"]["unmodelled"].items()})
    deployed = ehservo.load_case(out / "deploy" / "scenario.toml", truth)  # its gains, on the machine's plant
    assert _core.AsymmetricCylinder(deployed).theta == pytest.approx(_core.AsymmetricCylinder(machine).theta)

    def max_error(config):
        config = ehservo.load_case(config.source, {**loop_overrides(config, 1e-3, 1),
                                                   **(truth if config is deployed else {})})
        result = simulate(config, "C1", trace=False)
        return float("inf") if result.diverged else result.metrics["max_abs_e"]

    shipped, commissioned_ = max_error(machine), max_error(deployed)
    assert commissioned_ < shipped, (commissioned_, shipped)
