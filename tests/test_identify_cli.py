"""The commissioning path end to end as a user runs it: ``ehservo-rt --excite`` on the rig's simulated plant
(--sim: the plan and its envelope against the plant in process, without the bus), then ``ehservo identify`` on
its log. The --sim plant keeps the rig scenario's d1 (0.5·sin(πt) m/s²), which the mechanics equation does not
model: θ1 must come out not identified (its residual is not white) with the prior box; tests/test_identification.py
holds it to 10 % on plants without it."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import ehservo
from ehservo import _core
from ehservo.scenarios import config_root

RT = Path(sys.executable).with_name("ehservo-rt")
EHSERVO = Path(sys.executable).with_name("ehservo")
RIG = config_root() / "rig" / "rig.toml"
PLAN = config_root() / "rig" / "excitation.toml"


@pytest.fixture(scope="module")
def identified(tmp_path_factory):
    d = tmp_path_factory.mktemp("commission")
    log = d / "excite.csv"
    run = subprocess.run([RT, "--config", RIG, "--excite", PLAN, "--sim", "--log", log], capture_output=True,
                         text=True, timeout=300)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "excitation plan done" in run.stdout
    ident = subprocess.run([EHSERVO, "identify", log, "--rig", RIG, "--out", d / "out"], capture_output=True,
                           text=True, timeout=300)
    assert ident.returncode == 0, ident.stdout + ident.stderr
    return d / "out", ident.stdout


def test_ehservo_rt_excite_then_identify_gives_theta_and_a_box_that_holds_it(identified):
    out, stdout = identified
    truth = np.array(_core.AsymmetricCylinder(_core.load_rig(str(RIG)).scenario).theta)
    result = json.loads((out / "identification.json").read_text())
    theta = np.array([np.nan if v is None else v for v in result["theta"]])
    for i in (1, 3):  # θ2, θ4
        assert abs(theta[i] / truth[i] - 1) < 0.10, (i, theta[i], truth[i])
    assert result["identified"] == [False, True, True, True]
    scenario = ehservo.load_case(out / "identified.toml")
    assert (np.array(scenario.theta_min) <= truth).all() and (truth <= np.array(scenario.theta_max)).all()
    assert "θ2 = βe/m" in stdout and "wrote" in stdout
    for name in ("report.md", "replay.png", "residuals.png", "spectrum.png", "prefixes.png"):
        assert (out / name).is_file()


def test_identify_refuses_a_missing_log_naming_it(tmp_path):
    run = subprocess.run([EHSERVO, "identify", tmp_path / "none.csv", "--rig", RIG, "--out", tmp_path / "out"],
                         capture_output=True, text=True)
    assert run.returncode == 2 and "none.csv: no such log file" in run.stderr
    assert not (tmp_path / "out").exists()
