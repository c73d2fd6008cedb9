"""ehservo-rt and `ehservo rig` as separate processes on a real SocketCAN bus (vcan0).

This host's kernel has no CAN, so the rehearsal (tests/hil_rehearsal.py) runs in the
VM of ehservo.vcan_vm; where the host has vcan it runs here directly. Under the
VM's emulated CPU the Python rig cannot answer 1000 SYNCs a second, so there it uses
firmware_config/rig/rig_vm.toml: the same network at 25 Hz with the PID. On a host with vcan
it uses the real firmware_config/rig/rig.toml at 1 kHz with PPNARC.

The bus logs (ASC) and the controller's telemetry are kept in build/test-artifacts/hil/.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import ehservo
from ehservo import vcan_vm
from ehservo.can_loop import run_in_process

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.vm
ARTIFACTS = ROOT / "build" / "test-artifacts" / "hil"


@pytest.fixture(scope="module")
def rehearsal(tmp_path_factory):
    results = tmp_path_factory.mktemp("hil")
    native = vcan_vm.host_has_vcan()
    rig = ROOT / "firmware_config" / "rig" / "rig.toml" if native else ROOT / "firmware_config" / "rig" / "rig_vm.toml"
    try:
        run = vcan_vm.run_with_vcan(
            [sys.executable, str(ROOT / "tests" / "hil_rehearsal.py"), "--rig", str(rig), "--results", str(results)],
            cwd=ROOT, timeout=600, results=results)
    except subprocess.TimeoutExpired as timeout:  # hil.json holds the scenarios done: name them
        done = json.loads((results / "hil.json").read_text()) if (results / "hil.json").is_file() else {}
        said = "".join(x.decode(errors="replace") if isinstance(x, bytes) else x
                       for x in (timeout.output, timeout.stderr) if x)  # bytes from subprocess.run natively
        pytest.fail(f"the rehearsal timed out after {timeout.timeout:g} s; done (wall s): "
                    f"{done.get('scenario_wall_s', {})}\n{said}")
    finally:
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        for f in results.iterdir():
            if f.is_file():  # log_is_a_directory is one on purpose
                shutil.copy(f, ARTIFACTS / f.name)
    assert run.returncode == 0, run.stdout + run.stderr
    data = json.loads((results / "hil.json").read_text())
    data["rig"] = ehservo._core.load_rig(str(rig))
    data["rig_path"] = str(rig)
    data["period_s"] = data["rig"].can_map()["bus"]["sync_period_s"]
    return data


def test_controller_and_rig_track_case_2_over_the_bus(rehearsal):
    r = rehearsal["track_then_kill_rig"]
    assert r["rig_ready"] and r["controller_reached_running"], r["controller_output"]
    assert r["running_rows"] > 50
    assert r["faults_while_tracking"] == [0]
    # The same rig and node in one process, lock-step (ehservo.can_loop), give the reference
    # error. Over a real bus the processes' scheduling jitter (on the VM's emulated CPUs: the
    # rig answers p50 6 ms, p99 21 ms after SYNC, wake-ups late by up to 150 ms) adds delay
    # and the error grows with the machine's load (max 14.6-17.9 mm against 5.8 mm lock-step,
    # RMS 4.2 mm against 3.0 mm, at 25 Hz). The RMS over the whole run is the steady figure;
    # the loop must keep it within 4 times lock-step. An unstable loop (the 10 kHz PID gains
    # at this rate) grows to 70 mm, latches implausible_position and fails both asserts.
    reference = run_in_process(rehearsal["rig_path"], duration_s=r["running_rows"] * rehearsal["period_s"] + 1.0)
    keep = np.asarray(reference["phase"]) == "running"
    lock_step_rms = float(np.sqrt(np.mean(np.asarray(reference["e"])[keep] ** 2)))
    assert r["rms_e_running_m"] < 4 * lock_step_rms, (r["rms_e_running_m"], lock_step_rms)
    assert (ARTIFACTS / "bus_track_then_kill.asc").stat().st_size > 0


def test_killing_the_rig_drives_the_controller_to_safe_state_within_the_configured_periods(rehearsal):
    r = rehearsal["track_then_kill_rig"]
    can_map = rehearsal["rig"].can_map()
    bus = can_map["bus"]
    # The sensors stop with the rig: stale data trips after stale_sync_periods SYNCs, one
    # more to send the reaction; the heartbeat timeout would come later.
    bound = bus["stale_sync_periods"] + 2
    assert r["syncs_from_last_rig_frame_to_safe_rpdo"] is not None, r["controller_output"]
    assert r["syncs_from_last_rig_frame_to_safe_rpdo"] <= bound
    assert r["all_rpdo_after_safe_are_safe"]
    # safe, or escalated if the run lasted past safe_state_periods after the fault (nothing answers)
    assert r["final_phase"] in ("safe", "escalated") and r["final_faults"] != 0
    assert "fault latched: stale_" in r["controller_output"]
    # with the rig gone nothing reports the valve safe: the node escalates, ehservo-rt says so, exit 4
    assert r["controller_exit"] == 4 and "did not report its safe state" in r["controller_output"]
    assert "fault latched: safe_state_not_confirmed" in r["controller_output"]


def test_a_killed_controller_leaves_the_valve_failing_safe_on_its_own_heartbeat_consumer(rehearsal):
    r = rehearsal["kill_controller"]
    assert r["rig_ready"] and r["controller_reached_running"], r["rig_output"]
    assert r["valve_emcy_8130"], r["rig_output"]  # the valve's heartbeat error, on the bus
    assert r["emcy_error_register"] == 0x11
    # within its consumer time (0x1016): at the first of the valve's checks (every 5 ms of its own clock)
    # after the controller's silence passed it, never at a later one, never before; and on the bus
    # not before either, from the controller's last heartbeat (build/test-artifacts/hil/hil.json)
    consumer = rehearsal["rig"].can_map()["valve"]["consumer_heartbeat_time_s"]
    [(silent, before, limit)] = re.findall(r"valve's heartbeat consumer tripped: the controller silent ([0-9.]+) s "
                                           r"at this check, ([0-9.]+) s at the one before; consumer time ([0-9.]+) s",
                                           r["rig_output"])
    # (printed to 1 µs: a check a fraction of a µs past the consumer time prints equal to it)
    assert float(limit) == consumer and float(before) <= consumer <= float(silent)
    assert r["silent_s_before_emcy"] > consumer
    assert "valve FAULT_HOLD" in r["rig_output"]  # its fail-safe state: the spool centred


@pytest.mark.parametrize("signame", ["SIGTERM", "SIGHUP"])
def test_a_stopped_controller_exits_once_the_valve_reports_disabled(rehearsal, signame):
    r = rehearsal["stop_controller"][signame]
    assert r["rig_ready"] and r["controller_reached_running"], r["controller_output"]
    out = r["controller_output"]
    assert "stopped by signal" in out and "the valve reports its safe state (DISABLED)" in out, out
    assert r["controller_exit"] == 0
    assert r["last_rpdo_control_word"] == 0x0001 and r["last_rpdo_setpoint"] == 0
    assert r["last_valve_status"] == 0x9  # DISABLED, as the rig's valve reports it


def test_a_restarted_controller_takes_the_valve_out_of_active_with_its_first_sync(rehearsal):
    # The issue as measured here: killed and started again 57 ms (and 100 ms) later, the new instance sent no
    # RPDO for 39 SYNCs while the valve reported ACTIVE at the dead one's last setpoint; its first RPDO was ACTIVE.
    r = rehearsal["restart_controller"]
    assert r["rig_ready"] and r["controller_reached_running"], r["rig_output"]
    assert r["valve_active_when_killed"]  # the dead instance left the valve ACTIVE
    consumer = rehearsal["rig"].can_map()["valve"]["consumer_heartbeat_time_s"]
    assert r["silence_before_restart_s"] < consumer and not r["valve_consumer_tripped"]  # inside the consumer time
    assert r["first_rpdo"] == [0x0001, 0] and r["first_rpdo_before_first_sync"]  # DISABLED with its first SYNC
    assert r["rpdo_every_period"]
    # from the TPDO answering B's second SYNC on, until B's first ACTIVE RPDO: never ACTIVE, the spool at 0
    # (PRE-OPERATIONAL while it is reset and configured, it sends none: those of the confirmation and the walk)
    assert r["valve_tpdos_until_active"] >= 3
    assert set(r["valve_states_until_active"]) <= {0x8, 0x9, 0xB}  # INIT, DISABLED, HOLD
    assert r["valve_spool_until_active"] == [0]
    assert r["disabled_then_hold_before_active"] and set(r["words_before_active"]) <= {0x0001, 0x0003, 0x0009}
    resets = sorted(node for _, command, node in r["nmt_commands"] if command == 0x82)
    can_map = rehearsal["rig"].can_map()
    assert resets == sorted(can_map[d]["node_id"] for d in ("valve", "position_sensor", "pressure_p1", "pressure_p2"))
    assert r["resets_after_a_sync"]
    starts = [i for i, command, _ in r["nmt_commands"] if command == 0x01]
    assert starts and min(starts) > max(i for i, command, _ in r["nmt_commands"] if command == 0x82)
    assert r["restarted_reached_running"] and r["restarted_exit"] == 0, r["restarted_output"]
    assert "the valve reports its safe state (DISABLED)" in r["restarted_output"]


def test_an_unconfirmed_valve_outranks_a_telemetry_error_in_the_exit_status(rehearsal):
    # The issue as measured: exit 4 (the valve not confirmed safe) was masked by exit 1 when the telemetry
    # file failed at the end.
    r = rehearsal["unconfirmed_with_a_failing_log"]
    assert r["rig_ready"] and r["controller_reached_running"], r["controller_output"]
    out = r["controller_output"]
    assert "cannot write telemetry" in out and "rename failed" in out, out
    assert "did not report its safe state" in out and "Escalated" in out, out
    assert r["controller_exit"] == 4, out


def test_a_fault_with_the_valve_confirmed_safe_exits_5(rehearsal):
    r = rehearsal["fault_then_stop"]
    assert r["rig_ready"] and r["controller_reached_running"] and r["safe_rpdo_seen"], r["controller_output"]
    out = r["controller_output"]
    assert "fault latched: implausible_p1" in out and "the valve reports its safe state" in out, out
    assert r["controller_exit"] == 5, out


def test_an_excitation_run_over_socketcan_identifies_the_cylinder(rehearsal, tmp_path):
    # ehservo-rt --excite against the simulated rig over vcan0, the plan run to its end, then ehservo identify
    # on its log: the least-squares θ1, θ2, θ4 within 10 % of the slow cylinder's (as in process,
    # test_identification.py), every component in the written box. θ1 once failed here and the VM's timing was
    # blamed; the cause was the slide's friction, then 150 N·s/m on 28 t: θ1 = b/m = 0.005 /s moved nothing the
    # acceleration could show. With b/m as the rig's (tests/slow_cylinder.py), two VM runs estimated every θ
    # within 2 %. What is written also passes the trust gates (a whitened residual's lag 1 at most 0.5), which
    # the rig's noise-free data pass or fail by chance: one CI run's chamber equation had lag 1 = 0.83 with θ2,
    # θ4 estimated within 0.4 %, and its θ2 … θ4 were written at the prior, as the gate says. The gates are
    # tested on noisy logs in process; here the estimate is what shows that the log over the bus is right.
    from ehservo import identification

    r = rehearsal["excite_slow_cylinder"]
    assert r["rig_ready"] and r["controller_exit"] == 0, r["controller_output"]
    assert "excitation plan done" in r["controller_output"]
    rig = Path(r["rig"])
    result = identification.identify([Path(r["log"])], rig, tmp_path / "identified")
    truth = np.array(ehservo._core.AsymmetricCylinder(ehservo._core.load_rig(str(rig)).scenario).theta)
    for i in (0, 1, 3):  # θ1, θ2, θ4
        estimate = result.theta_estimate[i]
        assert abs(estimate / truth[i] - 1) < 0.10, (i, estimate, truth[i], result.identified)
        assert result.theta[i] == (estimate if result.identified[i] else result.theta_prior[i])
    assert (result.theta_min <= truth).all() and (truth <= result.theta_max).all()
    assert (tmp_path / "identified" / "identified.toml").is_file()



def test_the_controller_waits_for_its_can_link_saying_each_state_then_runs_on_it(rehearsal):
    r = rehearsal["wait_for_link"]
    if r["link_not_made"]:
        pytest.skip(f"vcan1 could not be made here: {r['link_not_made']}")
    out = r["controller_output"]
    assert r["saw_absent"] and r["saw_down"], out
    lines = [line for line in out.splitlines() if "CAN interface vcan1" in line]
    assert lines[0] == "ehservo-rt: CAN interface vcan1 is absent: waiting up to 60 s for it to be up"
    assert re.fullmatch(r"ehservo-rt: CAN interface vcan1 is down after [0-9.]+ s", lines[1])
    assert re.fullmatch(r"ehservo-rt: CAN interface vcan1 is up after [0-9.]+ s", lines[2])
    # then the bus opened and the start-up began on it (nothing answers there: no device ever boots up)
    assert "SocketCAN vcan1" in out.split(lines[2], 1)[1], out
    assert "error: CAN interface" not in out, out
