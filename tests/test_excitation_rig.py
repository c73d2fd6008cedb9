"""An excitation plan run by the C++ node against the simulated rig on a virtual bus (ehservo.can_loop),
as ``ehservo-rt --excite`` runs it: the SDO start-up, the direction check, the excitation, and each limit of
the safety envelope breached on purpose, latching in the exact tick whose samples breach it, with nothing but
the safe state on the bus after it. The plan is firmware_config/rig/excitation.toml on rig.toml (1 kHz).
"""

from __future__ import annotations

import numpy as np
import pytest

from ehservo import _core
from ehservo.can_loop import run_in_process
from ehservo.scenarios import config_root

RIG = config_root() / "rig" / "rig.toml"
PLAN = config_root() / "rig" / "excitation.toml"
SAFE, ACTIVE = 0x0001, 0x0007
DURATION_S = 2.5  # start-up, the direction check (0.8 s) and the multisine's first second and a half


@pytest.fixture(scope="module")
def clean():
    return run_in_process(RIG, DURATION_S, excitation=PLAN)


def test_the_plan_runs_on_the_rig_direction_check_first_then_the_excitation(clean):
    assert clean["faults"] == []
    running = clean["phase"] == "running"
    first = int(np.argmax(running))
    assert running[first:].all()
    step = clean["step"]
    assert step[first] == 0 and set(step[running]) == {0.0, 1.0}
    assert (np.diff(step[running]) >= 0).all()  # in order, each once
    # Nothing ACTIVE before running; the valve applied what the node commanded: the spool it reports
    # answering SYNC k is the setpoint of tick k (the node's sample of tick k + 1).
    assert (clean["control_word"][:first] != ACTIVE).all()
    plan = _core.load_excitation(str(PLAN), _core.load_rig(str(RIG)))
    full_scale = _core.load_rig(str(RIG)).can_map()["valve"]["full_scale_command"]
    commanded = np.array([_core.spool_counts(u, full_scale) for u in clean["u"][first:-1]]) / 16384 * full_scale
    np.testing.assert_allclose(clean["spool"][first + 1:], commanded, atol=1e-12)
    assert np.abs(clean["u"]).max() <= plan.envelope["command_max"]
    assert np.abs(clean["u"][running]).max() > 0.4  # it moved: the pulses (0.5) and the multisine


def _first(mask):
    hits = np.flatnonzero(mask)
    return int(hits[0]) if hits.size else None


# (limit, its key in [envelope], the signal, which side of it the clean run goes to). The floor and the
# ceiling are the same for both chambers and p2 > p1 throughout here: the ceiling is met by p2 first, the
# floor by p1 (each chamber at each limit: cpp/tests/test_controller_node.cpp).
LIMITS = [("envelope_p1", "pressure_min_pa", "p1", min),
          ("envelope_p2", "pressure_max_pa", "p2", max),
          ("envelope_velocity", "velocity_max_m_s", "x2", max),
          ("envelope_position", "end_stop_max_m", "x1", max)]


@pytest.mark.parametrize("fault,key,signal,side", LIMITS, ids=[f"{k}:{s}:{f.__name__}" for _, k, s, f in LIMITS])
def test_each_envelope_limit_latches_in_the_tick_that_acts_on_the_breaching_sample(clean, fault, key, signal, side):
    # The limit halfway across the range the clean run's signal covered while running (p2 is highest when
    # running begins: its ceiling is breached by the first running tick's samples).
    running = clean["phase"] == "running"
    first = int(np.argmax(running))
    values = np.abs(clean[signal]) if key == "velocity_max_m_s" else clean[signal]
    if key == "end_stop_max_m":
        # In the direction check (open loop: the same whatever the hold's gains): the window's upper edge
        # (the margin is 20 mm) at the +pulse's halfway, with a stiffer hold and a velocity cap above the
        # check's, so that the plan still fits its narrower window.
        running = running & (clean["step"] == 0)
    threshold = 0.5 * (values[running].min() + values[running].max())
    overrides = {key: threshold}
    if key == "end_stop_max_m":
        overrides = {key: threshold + 0.02, "velocity_max_m_s": 1.05 * np.abs(clean["x2"][running]).max()}
    breach = values > threshold if side is max else values < threshold
    k = _first(breach & running)
    assert k is not None and k >= first
    excitation_overrides = [(f"envelope.{name}", repr(float(v))) for name, v in overrides.items()]
    if key == "end_stop_max_m":
        excitation_overrides.append(("hold.kp_per_m", "5000.0"))
    faulted = run_in_process(RIG, DURATION_S, excitation=PLAN, excitation_overrides=excitation_overrides)
    # Identical up to the breach (deterministic), latched in tick k, whose RPDO is the safe state.
    np.testing.assert_array_equal(faulted["control_word"][:k], clean["control_word"][:k])
    assert faulted["faults_trace"][k - 1] == [] and faulted["faults_trace"][k] == [fault]
    assert faulted["control_word"][k] == SAFE and faulted["setpoint_counts"][k] == 0
    assert (faulted["control_word"][k:] == SAFE).all() and (faulted["setpoint_counts"][k:] == 0).all()
    codes = {"envelope_position": 0xFF08, "envelope_velocity": 0xFF09, "envelope_p1": 0xFF0A, "envelope_p2": 0xFF0B}
    assert [(e[0], e[2]) for e in faulted["emcy"]] == [(k, codes[fault])]
    assert faulted["safe_confirmed"][-1]


def test_a_plan_that_does_not_fit_the_rig_is_refused_naming_file_and_key(tmp_path):
    plan = tmp_path / "plan.toml"
    plan.write_text(PLAN.read_text().replace("band_hz = [0.5, 40.0]", "band_hz = [0.5, 400.0]"))
    with pytest.raises(_core.ConfigError) as err:
        run_in_process(RIG, 0.1, excitation=plan)
    assert str(plan) in str(err.value) and "steps[1].band_hz[1]" in str(err.value)
