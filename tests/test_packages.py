"""The Debian packages of ehservo-rt (``make deb``): one per architecture, each with the executable of its
architecture, the rig files, the example rig as conffiles, the systemd unit; lintian without errors; the
packaged executable runs (arm64 under qemu-aarch64) and validates the example rig it ships."""

from __future__ import annotations

import importlib.metadata
import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DEB_DIR = ROOT / "build" / "deb"
VERSION = importlib.metadata.version("ehservo")
ELF_MACHINE = {"amd64": 0x3E, "arm64": 0xB7}  # e_machine: EM_X86_64, EM_AARCH64
RUN = {"amd64": [], "arm64": ["qemu-aarch64", "-L", "/usr/aarch64-linux-gnu"]}


@pytest.fixture(scope="module")
def packages() -> dict[str, Path]:
    """make deb (incremental), then the packages it wrote, by architecture."""
    build = subprocess.run(["make", "-C", str(ROOT), "deb"], capture_output=True, text=True, timeout=1200)
    assert build.returncode == 0, build.stdout[-3000:] + build.stderr[-3000:]
    debs = {p.name.rsplit("_", 1)[1].removesuffix(".deb"): p for p in DEB_DIR.glob("ehservo-rt_*.deb")}
    assert set(debs) == {"amd64", "arm64"}, sorted(DEB_DIR.iterdir())
    return debs


@pytest.fixture(scope="module")
def unpacked(packages, tmp_path_factory) -> dict[str, Path]:
    out = {}
    for arch, deb in packages.items():
        root = tmp_path_factory.mktemp(arch)
        subprocess.run(["dpkg-deb", "-x", str(deb), str(root)], check=True)
        out[arch] = root
    return out


def _field(deb: Path, name: str) -> str:
    return subprocess.run(["dpkg-deb", "-f", str(deb), name], capture_output=True, text=True, check=True).stdout.strip()


@pytest.mark.parametrize("arch", ["amd64", "arm64"])
def test_each_package_holds_the_executable_of_its_architecture(packages, unpacked, arch):
    deb = packages[arch]
    assert deb.name == f"ehservo-rt_{VERSION}_{arch}.deb"
    assert _field(deb, "Package") == "ehservo-rt"
    assert _field(deb, "Architecture") == arch
    assert _field(deb, "Version") == VERSION
    exe = unpacked[arch] / "usr" / "bin" / "ehservo-rt"
    header = exe.read_bytes()[:20]
    assert header[:4] == b"\x7fELF"
    assert int.from_bytes(header[18:20], "little") == ELF_MACHINE[arch]


@pytest.mark.parametrize("arch", ["amd64", "arm64"])
def test_each_package_ships_the_rig_files_the_example_and_the_unit(packages, unpacked, arch):
    root = unpacked[arch]
    shipped = {p.name for p in (root / "usr/share/ehservo/rig").iterdir()}
    source = {p.name for p in (ROOT / "firmware_config/rig").iterdir() if p.suffix in (".toml", ".eds")}
    assert shipped == source
    assert (root / "etc/ehservo/rig.toml").read_text() == (ROOT / "firmware_config/rig/rig.toml").read_text()
    assert (root / "etc/ehservo/scenario.toml").is_file()
    assert (root / "lib/systemd/system/ehservo-rt@.service").read_text() == \
        (ROOT / "packaging/ehservo-rt@.service").read_text()
    assert (root / "lib/udev/rules.d/60-ehservo-rt.rules").read_text() == \
        (ROOT / "packaging/60-ehservo-rt.rules").read_text()
    assert (root / "usr/share/doc/ehservo-rt/copyright").is_file()
    assert (root / "usr/share/man/man1/ehservo-rt.1.gz").is_file()
    conffiles = subprocess.run(["dpkg-deb", "--info", str(packages[arch]), "conffiles"], capture_output=True,
                               text=True, check=True).stdout.split()
    assert conffiles == ["/etc/ehservo/rig.toml", "/etc/ehservo/scenario.toml"]


@pytest.mark.parametrize("arch", ["amd64", "arm64"])
def test_lintian_reports_no_errors(packages, arch):
    run = subprocess.run(["lintian", "--fail-on", "error", str(packages[arch])], capture_output=True, text=True)
    assert run.returncode == 0, run.stdout + run.stderr


@pytest.mark.parametrize("arch", ["amd64", "arm64"])
def test_the_packaged_executable_runs_and_validates_the_example_rig(unpacked, arch):
    exe = unpacked[arch] / "usr/bin/ehservo-rt"
    version = subprocess.run([*RUN[arch], str(exe), "--version"], capture_output=True, text=True, timeout=60)
    assert version.stdout == f"ehservo-rt {VERSION}\n"
    rig = unpacked[arch] / "etc/ehservo/rig.toml"
    check = subprocess.run([*RUN[arch], str(exe), "--check-config", str(rig)], capture_output=True, text=True,
                           timeout=60)
    assert check.returncode == 0, check.stderr
    assert "is valid: rig rig, controller C1 (PPNARC) at 1000 us, CAN interface can0" in check.stdout


def _declared_minimums(deb: Path) -> dict[str, str]:
    """{package: minimum version} of the Depends line (adduser, for postinst, has none)."""
    return dict(re.findall(r"([a-z0-9+.-]+) \(>= ([^)]+)\)", _field(deb, "Depends")))


def test_the_amd64_dependencies_are_what_dpkg_shlibdeps_finds(packages, unpacked, tmp_path):
    (tmp_path / "debian").mkdir()
    (tmp_path / "debian" / "control").write_text("Source: ehservo\n\nPackage: ehservo-rt\nArchitecture: any\n")
    run = subprocess.run(["dpkg-shlibdeps", "-O", "-e", str(unpacked["amd64"] / "usr/bin/ehservo-rt")],
                         capture_output=True, text=True, cwd=tmp_path, check=True)
    found = run.stdout.strip().removeprefix("shlibs:Depends=")
    assert _field(packages["amd64"], "Depends") == f"{found}, adduser"


# The newest symbol version each Debian 12 library package provides, by the minimum the Depends line
# names: libstdc++6 11 is GCC 11 (GLIBCXX_3.4.29, CXXABI_1.3.13), 12 is GCC 12.
LIBSTDCXX_PROVIDES = {"11": {"GLIBCXX": (3, 4, 29), "CXXABI": (1, 3, 13)},
                      "12": {"GLIBCXX": (3, 4, 30), "CXXABI": (1, 3, 13)}}


def test_the_arm64_dependencies_cover_the_symbol_versions_its_binary_needs(packages, unpacked):
    # dpkg-shlibdeps cannot read the cross-built binary; its version needs (readelf -V) must lie within
    # what the declared minimum of each library provides.
    out = subprocess.run(["readelf", "-V", "--wide", str(unpacked["arm64"] / "usr/bin/ehservo-rt")],
                         capture_output=True, text=True, check=True).stdout
    needs: dict[str, tuple] = {}
    for name, version in re.findall(r"Name: ([A-Z]+)_([0-9.]+)", out):
        v = tuple(int(x) for x in version.split("."))
        needs[name] = max(needs.get(name, v), v)
    assert {"GLIBC", "GLIBCXX", "GCC"} <= set(needs), out
    declared = _declared_minimums(packages["arm64"])
    assert needs["GLIBC"] <= tuple(int(x) for x in declared["libc6"].split("."))
    assert needs["GCC"] <= tuple(int(x) for x in declared["libgcc-s1"].split("."))
    provides = LIBSTDCXX_PROVIDES[declared["libstdc++6"]]
    assert needs["GLIBCXX"] <= provides["GLIBCXX"] and needs.get("CXXABI", (0,)) <= provides["CXXABI"]
    assert _field(packages["arm64"], "Depends") == _field(packages["amd64"], "Depends")


def test_the_unit_runs_the_instance_rig_file_unprivileged_and_never_restarts(unpacked, tmp_path):
    unit = (unpacked["amd64"] / "lib/systemd/system/ehservo-rt@.service").read_text()
    settings = dict(re.findall(r"^(\w+)=(.*)$", unit, re.MULTILINE))
    assert settings["ExecStartPre"] == "/usr/bin/ehservo-rt --check-config /etc/ehservo/%i.toml"
    assert settings["ExecStart"].startswith("/usr/bin/ehservo-rt --config /etc/ehservo/%i.toml --duration inf")
    assert settings["Restart"] == "no"
    assert settings["KillSignal"] == "SIGTERM"
    assert settings["LimitMEMLOCK"] == "infinity"
    assert settings["LimitRTPRIO"] == re.search(r"--priority (\d+)", settings["ExecStart"])[1]
    assert (settings["User"], settings["Group"]) == ("ehservo", "ehservo")
    assert settings["CapabilityBoundingSet"] == "" and settings["AmbientCapabilities"] == ""
    # the user the unit names is the one postinst makes, and the group the udev rule grants
    postinst = (ROOT / "packaging/postinst").read_text()
    assert "adduser --quiet --system --group --no-create-home --home /nonexistent ehservo" in postinst
    assert 'GROUP="ehservo"' in (ROOT / "packaging/60-ehservo-rt.rules").read_text()
    # systemd itself reads it, with the packaged executable in place of /usr/bin/ehservo-rt.
    exe = unpacked["amd64"] / "usr/bin/ehservo-rt"
    (tmp_path / "ehservo-rt@.service").write_text(unit.replace("/usr/bin/ehservo-rt", str(exe)))
    verify = subprocess.run([shutil.which("systemd-analyze") or "systemd-analyze", "verify", "--man=no",
                             str(tmp_path / "ehservo-rt@rig.service")], capture_output=True, text=True)
    assert verify.returncode == 0 and not verify.stderr.strip(), verify.stderr


def test_the_units_exposure_is_the_one_the_readme_and_the_unit_state(unpacked, tmp_path):
    unit = tmp_path / "ehservo-rt@.service"
    unit.write_text((unpacked["amd64"] / "lib/systemd/system/ehservo-rt@.service").read_text())
    run = subprocess.run(["systemd-analyze", "security", "--offline=true", "--no-pager", str(unit)],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    level, rating = re.search(r"Overall exposure level for \S+: ([0-9.]+) (\w+)", run.stdout).groups()
    assert f"rates it {level} ({rating};" in unit.read_text()
    readme = " ".join((ROOT / "README.md").read_text().split())
    assert f"`systemd-analyze security` rates the unit {level} ({rating})" in readme


def _system_calls(filters: list[str]) -> set[str]:
    """The system calls a unit's SystemCallFilter= lines allow: each adds its groups and calls, or with ~ takes them
    away, in order; groups expanded by systemd-analyze itself."""
    def expand(name: str, seen: set[str]) -> set[str]:
        if not name.startswith("@"):
            return {name}
        if name in seen:
            return set()
        seen.add(name)
        listed = subprocess.run(["systemd-analyze", "syscall-filter", "--no-pager", name], capture_output=True,
                                text=True, check=True).stdout.splitlines()[1:]
        return set().union(*(expand(n, seen) for n in (line.strip() for line in listed) if n and not n.startswith("#")))

    allowed: set[str] = set()
    for line in filters:
        names = set().union(*(expand(n, set()) for n in line.lstrip("~").split()))
        allowed = allowed - names if line.startswith("~") else allowed | names
    return allowed


def test_every_system_call_ehservo_rt_makes_is_one_the_unit_allows(tmp_path):
    unit = (ROOT / "packaging/ehservo-rt@.service").read_text()
    allowed = _system_calls(re.findall(r"^SystemCallFilter=(.*)$", unit, re.MULTILINE))
    assert {"sched_setscheduler", "mlockall", "clock_nanosleep"} <= allowed
    exe = shutil.which("ehservo-rt", path=str(Path(__import__("sys").executable).parent))
    rig = ROOT / "firmware_config/rig/rig.toml"
    used: set[str] = set()
    # The loop with its telemetry thread, its real-time set-up and its end (software in the loop), then the link
    # check on the bus's path (lo is refused: not CAN); -f: every thread.
    for args in (["--sim", "--duration", "0.5", "--priority", "80", "--log", str(tmp_path / "t.csv")],
                 ["--can", "lo", "--wait-for-link", "1"]):
        trace = tmp_path / "strace.txt"
        subprocess.run(["strace", "-f", "-qq", "-o", str(trace), exe, "--config", str(rig), *args],
                       capture_output=True, text=True, timeout=120)
        used |= set(re.findall(r"^(?:\d+ +)?(\w+)\(", trace.read_text(), re.MULTILINE))
    assert {"clock_nanosleep", "ioctl", "socket", "rename"} <= used, sorted(used)
    # What the CAN socket adds, which this kernel cannot make (SocketCanTransport: recv, send, poll)
    used |= {"socket", "setsockopt", "bind", "fcntl", "recvfrom", "sendto", "poll", "ppoll"}
    assert used - allowed == set(), sorted(used - allowed)
