"""The VM rehearsal's slow cylinder (tests/slow_cylinder.py) runs its excitation plan to its end whatever the
start-up's length, which the VM's timing decides (2 s usually, 3.7 s on a loaded CI host): in process, lock-step,
with the position sensor switched on up to 8 s late (the rig's boot_time_s is 10 s). With the rig's own leakage
the chambers emptied at null during a long start-up and the direction check's pulse cavitated (envelope_p1):
this test failed then for the two longer start-ups."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import slow_cylinder
from ehservo import _core
from ehservo.can_loop import run_in_process


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    return slow_cylinder.write(tmp_path_factory.mktemp("slow"))


@pytest.mark.parametrize("late_s", [0.0, 4.0, 8.0])
def test_the_plan_runs_to_its_end_after_a_start_up_of_any_length(written, late_s):
    rig, plan = written
    excitation = _core.load_excitation(str(plan), _core.load_rig(str(rig)))
    faults = (f"power-on:position_sensor@{late_s}",) if late_s else ()
    r = run_in_process(rig, late_s + 3.0 + excitation.duration_s, excitation=plan, faults=faults)
    running = r["phase"] == "running"
    assert r["faults"] == [], (late_s, r["faults"])
    if late_s:
        assert r["t"][running][0] > late_s  # the start-up waited for the sensor
    assert r["node"].excitation_finished, (late_s, r["t"][running][0], sorted(set(r["step"][running])))
    # a margin to the envelope's floor
    assert min(np.min(r["p1"][running]), np.min(r["p2"][running])) > 2 * excitation.envelope["pressure_min_pa"]
