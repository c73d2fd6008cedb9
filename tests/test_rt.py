"""ehservo-rt, the real-time executable: software-in-the-loop and its command line."""

from __future__ import annotations

import csv
import importlib.metadata
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

import ehservo
from ehservo.scenarios import config_root

# pip install . puts ehservo-rt next to the environment's python.
RT = Path(sys.executable).with_name("ehservo-rt")
RIG = config_root() / "rig" / "rig.toml"


def rt(*args, **kwargs):
    assert RT.exists(), f"{RT} is missing: pip install . must install ehservo-rt beside {sys.executable}"
    return subprocess.run([str(RT), *map(str, args)], capture_output=True, text=True, timeout=120, **kwargs)


def test_sim_loop_tracks_and_reports_its_timing(tmp_path):
    log = tmp_path / "telemetry.csv"
    run = rt("--config", RIG, "--sim", "--duration", 1.0, "--log", log)
    assert run.returncode == 0, run.stderr
    assert "wake-up latency p50" in run.stdout and "overruns" in run.stdout
    with log.open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 1000
    assert [r["t_s"] for r in rows[:2]] == ["0.000000", "0.001000"]
    # The last half second: tracking inside the funnel's start width, the valve command in range.
    tail = rows[500:]
    assert max(abs(float(r["e_m"])) for r in tail) < 1e-3
    assert max(abs(float(r["u"])) for r in rows) <= 10.0
    assert not log.with_name(log.name + ".partial").exists()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        ([], "--config is required"),
        (["--config", RIG, "--sim", "--can", "vcan0"], "give at most one of --can IFACE and --sim"),
        (["--config", RIG, "--sim", "--duration", "-1"], "--duration must lie in"),
        (["--config", RIG, "--sim", "--duration", "1e6"], "--duration must lie in (0, 86400] s, or be inf"),
        (["--check-config", RIG, "--sim"], "--check-config takes no other option"),
        (["--config", RIG, "--sim", "--duration", "abc"], "--duration expects a number"),
        (["--config", RIG, "--sim", "--bogus"], "unknown argument '--bogus'"),
        (["--config", RIG, "--can", "vcan0", "--wait-for-link", "-1"], "--wait-for-link must lie in [0, 3600] s"),
        (["--config", RIG, "--sim", "--wait-for-link", "1"], "--wait-for-link is for the bus"),
        (["--config", RIG, "--sim", "--priority", "120"], "--priority must lie in [1, 99]"),
    ],
)
def test_bad_arguments_exit_2_with_the_reason(args, message):
    run = rt(*args)
    assert run.returncode == 2
    assert message in run.stderr


def test_help_describes_every_option_the_parser_knows_and_the_exit_codes():
    source = (Path(__file__).resolve().parents[1] / "apps" / "ehservo_rt.cpp").read_text(encoding="utf-8")
    known = set(re.findall(r'a == "(--[a-z-]+)"', source))
    assert {"--config", "--can", "--sim", "--excite", "--check-config", "--help"} <= known
    run = rt("--help")
    assert run.returncode == 0 and run.stderr == ""
    described = {m for m in re.findall(r"(?m)^  (?:-h, )?(--[a-z-]+) ", run.stdout)}
    assert described == known, (known - described, described - known)
    for code in range(6):
        assert re.search(rf"(?m)^\s+(before the loop: )?{code}\s", run.stdout), code
    page = (Path(__file__).resolve().parents[1] / "packaging" / "ehservo-rt.1").read_text(encoding="utf-8")
    for flag in known - {"--help"}:
        assert flag.replace("-", r"\-") in page, flag  # the man page has it too


def test_one_version_everywhere():
    # CMakeLists.txt's project(VERSION) is the one place it is written; pyproject reads it from there.
    cmake = (Path(__file__).resolve().parents[1] / "CMakeLists.txt").read_text()
    version = re.search(r"project\(ehservo VERSION ([0-9.]+)", cmake)[1]
    assert importlib.metadata.version("ehservo") == version
    assert ehservo.__version__ == version
    run = rt("--version")
    assert run.returncode == 0
    assert run.stdout == f"ehservo-rt {version}\n"
    cli = subprocess.run([str(RT.with_name("ehservo")), "--version"], capture_output=True, text=True, timeout=60)
    assert cli.stdout == f"ehservo {version}\n"


def test_check_config_validates_without_touching_the_bus(tmp_path):
    # An interface that exists nowhere: opening it would fail (no such interface, or no CAN at all).
    rig = tmp_path / "rig.toml"
    rig.write_text(RIG.read_text().replace('can_interface = "can0"', 'can_interface = "nosuch0"')
                   .replace('scenario = "scenario.toml"', f'scenario = "{RIG.parent / "scenario.toml"}"'))
    run = rt("--check-config", rig)
    assert run.returncode == 0, run.stderr
    assert f"{rig} is valid: rig rig, controller C1 (PPNARC) at 1000 us, CAN interface nosuch0" in run.stdout
    assert run.stderr == ""


def test_check_config_lists_every_problem(tmp_path):
    bad = tmp_path / "rig.toml"
    bad.write_text(RIG.read_text().replace('can_interface = "can0"', 'can_interface = "can/0"')
                   .replace('scenario = "scenario.toml"', 'scenario = "missing.toml"'))
    run = rt("--check-config", bad)
    assert run.returncode == 2
    assert "2 problems in the configuration" in run.stderr
    assert '"can/0" is not a network interface name' in run.stderr
    assert "missing.toml: (file): cannot be opened" in run.stderr


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (('scenario = "ABSOLUTE"', 'scenario = ""'), "scenario: must name the scenario file"),
        (("schema_version = 3", "schema_version = 2"), "schema_version: 2 is not supported; this build reads 3"),
        (("safe_state_periods = 10", "safe_state_periods = 1"), "supervision.safe_state_periods: 1 must be >= 2"),
        (('communication_error_behaviour = "no-change"', 'communication_error_behaviour = "reset"'),
         'valve.communication_error_behaviour: "reset" is not one of "pre-operational", "no-change", "stopped"'),
        (("object_index = 0x2100", "object_index = 0x1029"),
         "valve.consumer_timeout_reaction.object_index: 4137 must be 0 (the valve has none) or a "
         "manufacturer-specific object in [0x2000, 0x5FFF]"),
        (("value = 1                     # 1: FAULT_HOLD", "value = 256                   # 1: FAULT_HOLD"),
         "valve.consumer_timeout_reaction.value: 256 does not fit its 1 byte"),
        (("boot_time_s = 1.0", "shutdown_timeout_s = 0.2\nboot_time_s = 1.0"), "bus.shutdown_timeout_s: unknown key"),
        (('can_interface = "can0"', ""), "can_interface: missing key"),
        (("boot_time_s = 1.0", ""), "bus.boot_time_s: missing key"),
        (("device_type = 0x00000198", "device_type = 0x00000194"),
         "valve.device_type: 404 is not a CiA 408 valve: the low 16 bits of 0x1000 must be 408 (0x0198), they are 404"),
    ],
)
def test_check_config_refuses_an_incomplete_rig(tmp_path, edit, message):
    bad = tmp_path / "rig.toml"
    text = RIG.read_text().replace('scenario = "scenario.toml"', 'scenario = "ABSOLUTE"')
    bad.write_text(text.replace(*edit, 1).replace("ABSOLUTE", str(RIG.parent / "scenario.toml")))
    run = rt("--check-config", bad)
    assert run.returncode == 2, run.stdout + run.stderr
    assert "1 problem in the configuration" in run.stderr and message in run.stderr


def _sim_running_until_a_signal(log: Path, logged_bytes: int) -> subprocess.Popen:
    """ehservo-rt --sim --duration inf, once its loop has logged `logged_bytes` of telemetry."""
    proc = subprocess.Popen([str(RT), "--config", RIG, "--sim", "--duration", "inf", "--log", log],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stdout.readline().startswith("ehservo-rt: rig, controller C1")  # the loop is about to start
    partial = log.with_name(log.name + ".partial")
    while not partial.exists() or partial.stat().st_size < logged_bytes:
        assert proc.poll() is None, proc.stderr.read()
    return proc


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT, signal.SIGHUP, signal.SIGQUIT])
def test_duration_inf_runs_until_a_signal_and_logs_every_period_through_the_ring(tmp_path, signum):
    log = tmp_path / "telemetry.csv"
    proc = _sim_running_until_a_signal(log, 20000)
    try:
        proc.send_signal(signum)
        out, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    assert "stopped by signal" in out
    periods = int(re.search(r"stopped by signal after (\d+) periods", out)[1])
    written, dropped = map(int, re.search(r"telemetry: (\d+) rows written to .*, (\d+) dropped", out).groups())
    with log.open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == written == periods and dropped == 0
    # One row a period, each at a whole period: an overrun on a loaded machine skips periods (counted in the
    # time, the first one too: one CI run's first row was at 1 ms), it never moves a row off the grid.
    skipped = int(re.search(r"skipped periods (\d+)", out)[1])
    t = np.array([float(r["t_s"]) for r in rows])
    np.testing.assert_allclose(t / 1e-3, np.round(t / 1e-3), atol=1e-3)
    k = np.round(t / 1e-3).astype(int)
    assert (np.diff(k) >= 1).all() and k[-1] == periods + skipped - 1 and k[0] <= skipped, (k[:3], periods, skipped)
    assert not log.with_name(log.name + ".partial").exists()


def _blocked_signals(pid: int, tid: int) -> set[int]:
    """The signals thread `tid` of process `pid` blocks (its SigBlk in /proc)."""
    status = Path(f"/proc/{pid}/task/{tid}/status").read_text()
    mask = int(re.search(r"^SigBlk:\s*([0-9a-f]+)$", status, re.MULTILINE)[1], 16)
    return {signo for signo in range(1, 65) if mask >> (signo - 1) & 1}


def test_only_the_loops_thread_takes_the_stop_signals(tmp_path):
    # The issue as measured: the telemetry thread started before the handlers were installed and blocked no
    # signal, so a stop signal could land on it.
    stops = {signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT}
    proc = _sim_running_until_a_signal(tmp_path / "telemetry.csv", 2000)
    try:
        threads = sorted(int(t) for t in os.listdir(f"/proc/{proc.pid}/task"))
        blocked = {tid: _blocked_signals(proc.pid, tid) for tid in threads}
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    assert len(threads) == 2  # the loop (the main thread) and the telemetry writer
    assert not stops & blocked[proc.pid]
    [writer] = [tid for tid in threads if tid != proc.pid]
    assert stops <= blocked[writer]


def test_bad_config_lists_every_problem(tmp_path):
    text = RIG.read_text().replace("node_id = 33", "node_id = 32").replace("stale_sync_periods = 3", "stale_sync_periods = 0")
    bad = tmp_path / "rig.toml"
    bad.write_text(text.replace('scenario = "scenario.toml"', f'scenario = "{RIG.parent / "scenario.toml"}"'))
    run = rt("--config", bad, "--sim")
    assert run.returncode == 2
    assert "pressure_p1.node_id: node id 32 already used by position_sensor.node_id" in run.stderr
    assert "bus.stale_sync_periods: 0 must be >= 1" in run.stderr


def _host_has_can() -> bool:
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
        return True
    except OSError:
        return False


@pytest.mark.skipif(_host_has_can(), reason="this host has CAN; the VM tests cover the bus")
def test_can_mode_without_kernel_support_says_why():
    run = rt("--config", RIG, "--can", "vcan0", "--duration", 0.1)
    assert run.returncode == 1
    assert "does this kernel have CAN support?" in run.stderr


@pytest.mark.skipif(_host_has_can(), reason="this host has CAN; the VM tests cover the bus")
def test_without_can_or_sim_the_rig_files_interface_is_used():
    run = rt("--config", RIG, "--duration", 0.1)
    assert run.returncode == 1
    assert "can0" in run.stderr and "does this kernel have CAN support?" in run.stderr


@pytest.mark.skipif(not _host_has_can(), reason="a kernel without CAN refuses an absent interface at once (below)")
def test_an_absent_can_interface_is_waited_for_then_named():
    run = rt("--config", RIG, "--can", "nosuch0", "--wait-for-link", 0.3, "--duration", 0.1)
    assert run.returncode == 1
    assert run.stdout == "ehservo-rt: CAN interface nosuch0 is absent: waiting up to 0.3 s for it to be up\n"
    assert run.stderr == "ehservo-rt: error: CAN interface nosuch0: absent (waited 0.3 s)\n"


@pytest.mark.skipif(_host_has_can(), reason="this host has CAN: an absent interface is waited for (above)")
def test_on_a_kernel_without_can_an_absent_interface_is_refused_at_once_saying_why():
    run = rt("--config", RIG, "--can", "nosuch0", "--wait-for-link", 3600, "--duration", 0.1)
    assert run.returncode == 1 and run.stdout == ""  # no wait: no interface can come
    assert run.stderr.startswith("ehservo-rt: error: CAN interface nosuch0: absent; socket(PF_CAN, SOCK_RAW, CAN_RAW)")
    assert "does this kernel have CAN support?" in run.stderr


def test_a_name_that_cannot_be_an_interface_is_refused_at_once():
    run = rt("--config", RIG, "--can", "x" * 16, "--wait-for-link", 3600, "--duration", 0.1)
    assert run.returncode == 1 and run.stdout == ""
    assert run.stderr == f"ehservo-rt: error: CAN interface {'x' * 16}: not a valid interface name\n"


def test_an_interface_that_is_not_can_is_refused_at_once_whatever_the_wait():
    # an hour's wait: were it waited for, the run would time out
    run = rt("--config", RIG, "--can", "lo", "--wait-for-link", 3600, "--duration", 0.1)
    assert run.returncode == 1 and run.stdout == ""
    assert run.stderr == "ehservo-rt: error: CAN interface lo: not a CAN interface (hardware type 772)\n"


@pytest.mark.skipif(os.geteuid() != 0 or shutil.which("setpriv") is None, reason="needs root to drop to nobody")
def test_require_rt_without_the_privileges_exits_3_and_leaves_no_file():
    # The review's case: the telemetry thread, started before the check, aborted the process (SIGABRT, 134).
    # pytest's tmp_path, and the checkout itself on CI, are root's alone: nobody gets a copy of the binary and
    # the rig files in a directory it may use.
    with tempfile.TemporaryDirectory(dir="/tmp") as where:
        home = Path(where)
        home.chmod(0o755)
        shutil.copytree(RIG.parent, home / "rig")
        shutil.copy2(RT, home / "ehservo-rt")
        out = home / "out"
        out.mkdir(mode=0o777)
        out.chmod(0o777)
        for p in [home / "rig", *(home / "rig").iterdir()]:
            p.chmod(0o755 if p.is_dir() else 0o644)
        run = subprocess.run(["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups", home / "ehservo-rt",
                              "--config", home / "rig" / "rig.toml", "--sim", "--duration", "0.1",
                              "--log", out / "telemetry.csv", "--require-rt"],
                             capture_output=True, text=True, timeout=60)  # a guard against a hang, not a measurement
        assert run.returncode == 3, run.stdout + run.stderr
        assert "ehservo-rt: error: " in run.stderr
        assert list(out.iterdir()) == []
