"""ehservo.vcan_vm: commands run in a QEMU VM with vcan0 up, their results come back.

Not skipped anywhere: qemu and the kernel are installed/fetched by the tool itself
(apt-get as root), so these run in CI even though the host kernel refuses AF_CAN.
"""

import contextlib
import json
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from ehservo import vcan_vm

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.vm


@pytest.fixture(scope="module", autouse=True)
def prepared_vm(request):
    """Packages, kernel and initramfs once, before the first test, saying what it does
    (apt-get install, the kernel download: about 10 s) on the terminal, uncaptured."""
    capture = request.config.pluginmanager.getplugin("capturemanager")
    with capture.global_and_fixture_disabled() if capture else contextlib.nullcontext():
        return vcan_vm.prepare()


# A CANopen SDO upload request to node 1 (COB-ID 0x601) for the device type 0x1000:00,
# sent as a struct can_frame on one raw socket and received on a second one: vcan
# echoes every frame to the other sockets bound to the interface.
CAN_ROUNDTRIP = textwrap.dedent(r"""
    import os, socket, struct
    FMT = "=IB3x8s"  # struct can_frame: can_id, len, pad, res0, res1, data[8]
    rx = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    tx = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    rx.settimeout(10)
    rx.bind(("vcan0",))
    tx.bind(("vcan0",))
    tx.send(struct.pack(FMT, 0x601, 8, bytes.fromhex("4000100000000000")))
    can_id, dlc, data = struct.unpack(FMT, rx.recv(16))
    line = f"vcan0 {can_id:03X}#{data[:dlc].hex().upper()}"
    print(line)
    with open(os.path.join(os.environ["VCAN_VM_RESULTS"], "bus.log"), "w") as log:
        log.write(line + "\n")
""")


def test_can_frame_sent_on_vcan0_is_received_by_a_second_socket(tmp_path):
    results = tmp_path / "results"
    results.mkdir()
    r = vcan_vm.run_in_vm([sys.executable, "-c", CAN_ROUNDTRIP], cwd=ROOT, results=results,
                          timeout=180)
    assert r.returncode == 0, r.stderr + r.console
    assert r.stdout == "vcan0 601#4000100000000000\n"
    assert (results / "bus.log").read_text() == "vcan0 601#4000100000000000\n"


def test_cli_propagates_exit_code_stdout_and_stderr():
    r = subprocess.run([sys.executable, "-m", "ehservo.vcan_vm", "--timeout", "180", "--",
                        "sh", "-c", "echo hi; echo oops >&2; exit 3"],
                       capture_output=True, text=True, timeout=240)
    assert r.returncode == 3, r.stderr
    assert r.stdout == "hi\n"
    assert "oops\n" in r.stderr


def test_cwd_environment_and_results_export(tmp_path):
    results = tmp_path / "out"
    results.mkdir()
    work = tmp_path / "work"
    work.mkdir()
    script = textwrap.dedent(f"""
        import json, os, sys
        from ehservo import vcan_vm
        env = {{k: v for k, v in os.environ.items() if k != "LC_CTYPE"}}  # LC_CTYPE: PEP 538
        report = {{"cwd": os.getcwd(), "env": env, "host_has_vcan": vcan_vm.host_has_vcan(),
                   "kernel": os.uname().release, "uid": os.getuid()}}
        with open(os.path.join(os.environ["VCAN_VM_RESULTS"], "report.json"), "w") as f:
            json.dump(report, f)
        open("scratch.txt", "w").write("stays in the VM")  # the overlay makes cwd writable
    """)
    r = vcan_vm.run_in_vm([sys.executable, "-c", script], cwd=work, results=results,
                          env={"EHSERVO_TEST": "42"}, timeout=180)
    assert r.returncode == 0, r.stderr + r.console
    report = json.loads((results / "report.json").read_text())
    assert report["cwd"] == str(work)
    assert report["env"] == {"PATH": os.environ["PATH"], "HOME": os.environ["HOME"],
                             "PWD": str(work), "VCAN_VM": "1",
                             "VCAN_VM_RESULTS": str(results), "EHSERVO_TEST": "42"}
    assert report["host_has_vcan"] is True  # the function sees the VM's vcan0
    assert report["kernel"] != os.uname().release
    assert report["uid"] == 0
    assert not (work / "scratch.txt").exists()  # host writes only through the results export


def test_cli_kills_a_command_still_running_at_the_timeout():
    # --timeout counts from the command's start, so a slow boot does not eat into it.
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-m", "ehservo.vcan_vm", "--timeout", "2", "--",
                        "sh", "-c", "echo before; sleep 600"],
                       capture_output=True, text=True, timeout=240)
    assert r.returncode == vcan_vm.EXIT_TIMEOUT, r.stderr
    assert "still running after 2 s" in r.stderr
    assert r.stdout == "before\n"  # what it printed before it was killed still arrives
    assert time.monotonic() - t0 < 200


def test_a_vm_that_does_not_boot_in_time_is_a_vm_failure():
    with pytest.raises(vcan_vm.VMError, match="did not boot within 0.5 s"):
        vcan_vm.run_in_vm(["true"], boot_timeout=0.5)


def test_host_has_vcan_answers_on_the_host():
    assert isinstance(vcan_vm.host_has_vcan(create=False), bool)
