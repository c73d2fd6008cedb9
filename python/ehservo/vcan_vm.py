#!/usr/bin/env python3
"""Run a command inside a small QEMU VM whose kernel has SocketCAN, with ``vcan0`` up.

    python -m ehservo.vcan_vm [--cache DIR] [--results DIR] [--timeout S] [--cwd DIR]
                     [--env K=V ...] [-v] -- COMMAND ARGS...
    python -m ehservo.vcan_vm --prepare [--cache DIR]

Why: the host kernel of the CI machine refuses AF_CAN; Debian's own kernel has CAN as
modules and boots under QEMU/TCG (software emulation) in about 4-5 s with this setup.

How:
  * The kernel is Debian's ``linux-image-<version>-amd64`` (the version the
    ``linux-image-amd64`` metapackage depends on, or $VCAN_VM_KERNEL_PACKAGE), fetched
    with ``apt-get download`` and unpacked with ``dpkg-deb -x``.  Next to it the tool
    builds an initramfs (newc cpio, written here in Python): the host's static busybox,
    an /init script and the modules for virtio-pci, 9p, overlayfs, CAN raw and vcan with
    every dependency resolved from the modules' own ``depends=`` field, decompressed on
    the host (.ko, .ko.xz, .ko.gz; .ko.zst needs the zstd command).  Both land in
    ``<cache>/<kernel version>-<build id>/``; default cache ``~/.cache/ehservo-vcan-vm``
    (or $VCAN_VM_CACHE).  The kernel kept is the uncompressed vmlinux taken out of
    the bzImage, which QEMU boots through its PVH entry: no firmware boot path and no
    decompression in the emulated CPU (4-5 s to the command instead of 9-10 s).
    ``--prepare`` does all this (about 10 s) and moves to the newest kernel; a run
    uses whatever complete build is in the cache (resolving the version costs 1.5 s)
    and prepares only when there is none.
  * The guest sees the host's whole filesystem: ``/`` is exported read-only over 9p
    (virtfs, tag host0) and the guest puts an overlayfs on it whose upper layer is a
    tmpfs in guest RAM.  So every path is where it is on the host (the venv, the repo,
    a CI clone under /tmp) and every path is writable, but writes outside the results
    directory stay in the VM and vanish with it.  The 9p mounts do not cache, so the
    guest sees host files as they are at each access.  No tmpfs is mounted over any host
    directory, so nothing of the host is hidden wherever the project lives.  On top:
    the guest's own /proc, /sys, /dev (devtmpfs, devpts, a tmpfs /dev/shm).
  * ``--results DIR`` (a host directory) is exported WRITABLE and mounted at the same
    absolute path inside the VM; files the command writes there appear on the host.
    Its path is also in $VCAN_VM_RESULTS.  A second private writable export (a temp
    dir on the host, mounted at /run/vcan-vm in the VM) carries the command in
    (run.sh) and its stdout, stderr and exit status out; the host tails stdout/stderr
    while the command runs.
  * QEMU: ``-accel tcg,thread=multi -cpu max -m 1024 -smp <host cores, ≤ 4> -nodefaults``, console on a file.
    ``-cpu max`` because the default CPU model lacks SSE4.2/AVX and numpy dies of
    SIGILL on it; TCG because KVM hung on this kind of machine.
  * The guest loads the modules, brings up ``lo`` and ``vcan0`` (``ip link add dev
    vcan0 type vcan``), chroots into the overlay, runs the command with stdin from
    /dev/null as root, records its exit status and powers off (``poweroff -f``), which
    ends QEMU.

Environment of the command (nothing else of the host's is passed): PATH and HOME as
on the host, PWD (the working directory), VCAN_VM=1, VCAN_VM_RESULTS (when --results
is given) and every --env K=V (these override the others).

Timeouts: --boot-timeout (default 120 s) from starting QEMU until the command starts,
then --timeout (default 600 s) for the command itself; at either the VM is killed.

Exit status: the command's own (128+N when it died of signal N); 124 when it was still
running at --timeout; 125 when the VM itself failed (no qemu, kernel
download failed, no boot within --boot-timeout, the guest crashed), with a message and
the tail of the guest's console on stderr.

As a module: ``run_in_vm(argv, cwd=..., env=..., timeout=...)`` returns a
``subprocess.CompletedProcess`` (text stdout/stderr, plus ``boot_seconds`` and
``console``), raises ``subprocess.TimeoutExpired`` on timeout and ``VMError`` when the VM
failed.  ``host_has_vcan()`` tells whether this host can use a vcan interface itself;
``run_with_vcan()`` runs on the host when it can and in the VM otherwise.

Packages: run as root, the tool installs what is missing with apt-get
(qemu-system-x86, busybox-static) and says so.  Python 3.11 standard library only.
"""

from __future__ import annotations

import argparse
import fcntl
import gzip
import hashlib
import json
import lzma
import os
import re
import shlex
import shutil
import socket
import struct
import subprocess
import sys
import tempfile
import time
import zlib
from pathlib import Path

EXIT_TIMEOUT = 124
EXIT_VM_FAILURE = 125

DEFAULT_TIMEOUT_S = 600.0
DEFAULT_BOOT_TIMEOUT_S = 120.0
DEFAULT_MEMORY_MB = 1024
KERNEL_METAPACKAGE = "linux-image-amd64"
INTERFACE = "vcan0"
GUEST_CTL = "/run/vcan-vm"  # where the private control export is mounted in the VM

# Modules the guest loads; their dependencies are resolved from each module's
# modinfo and loaded first.  virtio_pci finds the 9p devices, 9pnet_virtio and 9p
# mount them, overlay makes the read-only root writable in RAM, can_raw gives
# AF_CAN/CAN_RAW sockets, vcan the virtual interface.
ROOT_MODULES = ("virtio_pci", "9pnet_virtio", "9p", "overlay", "can_raw", "vcan")

APT_PACKAGES = {"qemu": "qemu-system-x86", "busybox": "busybox-static"}

# The guest's /init.  Generic: everything about one run comes from the control
# export (config.sh: RESULTS; run.sh: the command).
INIT_SCRIPT = r"""#!/bin/busybox sh
/bin/busybox mkdir -p /bin /proc /sys /dev
/bin/busybox --install -s /bin
export PATH=/bin
say() { echo "vcan-vm guest: $*" >/dev/console; [ -d /ctl ] && echo "$*" >>/ctl/guest.log; }
fail() { say "FAILED: $*"; sync; poweroff -f; sleep 10; }
mount -t proc proc /proc
mount -t sysfs sysfs /sys
mount -t devtmpfs devtmpfs /dev
for m in $(cat /modules.list); do
  insmod "/lib/modules/$m.ko" || fail "insmod $m"
done
mkdir -p /ctl /lower /rw /newroot
mount_9p() {  # tag dir options: the virtio devices may take a moment to appear
  for i in 1 2 3 4 5 6 7 8 9 10; do
    mount -t 9p -o "trans=virtio,version=9p2000.L,msize=262144$3" "$1" "$2" 2>/dev/null && return 0
    sleep 0.2
  done
  mount -t 9p -o "trans=virtio,version=9p2000.L,msize=262144$3" "$1" "$2"
}
mount_9p ctl /ctl "" || fail "mount the control export"
. /ctl/config.sh || fail "read config.sh"
mount_9p host0 /lower ",ro" || fail "mount the host root"
mount -t tmpfs -o mode=0755 rw /rw || fail "tmpfs"
mkdir -p /rw/upper /rw/work
mount -t overlay -o lowerdir=/lower,upperdir=/rw/upper,workdir=/rw/work overlay /newroot \
  || fail "overlayfs over the host root"
mount -t proc proc /newroot/proc || fail "proc"
mount -t sysfs sysfs /newroot/sys || fail "sysfs"
mount -t devtmpfs devtmpfs /newroot/dev || fail "devtmpfs"
mkdir -p /newroot/dev/pts /newroot/dev/shm
mount -t devpts -o newinstance,ptmxmode=0666 devpts /newroot/dev/pts
mount -t tmpfs -o mode=1777 shm /newroot/dev/shm
mkdir -p "/newroot$GUEST_CTL" && mount --bind /ctl "/newroot$GUEST_CTL" || fail "bind the control export"
if [ -n "$RESULTS" ]; then
  mkdir -p "/newroot$RESULTS"
  mount_9p results "/newroot$RESULTS" "" || fail "mount the results export at $RESULTS"
fi
ip link set lo up
if ! ip link add dev vcan0 type vcan 2>/dev/null; then
  chroot /newroot ip link add dev vcan0 type vcan || fail "ip link add dev vcan0 type vcan"
fi
ip link set vcan0 up || fail "ip link set vcan0 up"
echo started >/ctl/started
chroot /newroot /bin/sh "$GUEST_CTL/run.sh" </dev/null >/ctl/stdout 2>/ctl/stderr
echo $? >/ctl/rc.tmp && mv /ctl/rc.tmp /ctl/rc
sync
poweroff -f
sleep 10
"""

BUILD_ID = hashlib.sha256(
    (INIT_SCRIPT + "|" + ",".join(ROOT_MODULES) + "|cpio-v1|pvh-v1").encode()
).hexdigest()[:10]


class VMError(RuntimeError):
    """The VM could not be set up or did not run the command to its end."""

    def __init__(self, message: str, console: str = ""):
        super().__init__(message)
        self.console = console


def _log(message: str) -> None:
    print(f"vcan_vm: {message}", file=sys.stderr, flush=True)


def default_cache_dir() -> Path:
    env = os.environ.get("VCAN_VM_CACHE")
    if env:
        return Path(env)
    return Path.home() / ".cache" / "ehservo-vcan-vm"


# ---------------------------------------------------------------- host packages

def _is_static_elf(path: str) -> bool:
    """True when the ELF file has no PT_INTERP program header (statically linked)."""
    try:
        with open(path, "rb") as f:
            head = f.read(64)
            if head[:4] != b"\x7fELF" or head[4] != 2:  # 64-bit only
                return False
            endian = "<" if head[5] == 1 else ">"
            phoff, = struct.unpack_from(endian + "Q", head, 32)
            phentsize, phnum = struct.unpack_from(endian + "HH", head, 54)
            f.seek(phoff)
            table = f.read(phentsize * phnum)
    except OSError:
        return False
    for i in range(phnum):
        p_type, = struct.unpack_from(endian + "I", table, i * phentsize)
        if p_type == 3:  # PT_INTERP
            return False
    return True


def _static_busybox() -> str | None:
    for candidate in ("/bin/busybox", "/usr/bin/busybox", shutil.which("busybox")):
        if candidate and os.path.isfile(candidate) and _is_static_elf(candidate):
            return candidate
    return None


_apt_updated = False


def _apt_update() -> None:
    global _apt_updated
    if not _apt_updated:
        _log("apt-get update")
        subprocess.run(["apt-get", "update", "-qq"], check=True,
                       stdout=subprocess.DEVNULL)
        _apt_updated = True


def ensure_host_tools() -> tuple[str, str]:
    """Return (qemu, busybox) paths, installing the apt packages when root."""
    missing = []
    if not shutil.which("qemu-system-x86_64"):
        missing.append(APT_PACKAGES["qemu"])
    if not _static_busybox():
        missing.append(APT_PACKAGES["busybox"])
    if missing:
        if os.geteuid() != 0:
            raise VMError("missing " + ", ".join(missing)
                          + f": run as root or `sudo apt-get install {' '.join(missing)}`")
        _log("installing " + " ".join(missing) + " (apt-get)")
        try:
            _apt_update()
            subprocess.run(
                ["apt-get", "install", "-y", "-qq", "--no-install-recommends", *missing],
                check=True, stdout=subprocess.DEVNULL,
                env={**os.environ, "DEBIAN_FRONTEND": "noninteractive"})
        except (OSError, subprocess.CalledProcessError) as e:
            raise VMError(f"apt-get install {' '.join(missing)} failed: {e}") from e
    qemu = shutil.which("qemu-system-x86_64")
    busybox = _static_busybox()
    if not qemu or not busybox:
        raise VMError("qemu-system-x86_64 or a static busybox is still missing after apt-get")
    return qemu, busybox


# ----------------------------------------------------------------------- kernel

def _resolve_kernel_package() -> str | None:
    pinned = os.environ.get("VCAN_VM_KERNEL_PACKAGE")
    if pinned:
        return pinned
    for attempt in (0, 1):
        try:
            out = subprocess.run(["apt-cache", "depends", KERNEL_METAPACKAGE],
                                 capture_output=True, text=True).stdout
        except OSError:
            return None
        m = re.search(r"^\s*\|?Depends:\s*(linux-image-\S+-amd64)\s*$", out, re.M)
        if m:
            return m.group(1)
        if attempt == 0 and os.geteuid() == 0:
            try:
                _apt_update()
            except (OSError, subprocess.CalledProcessError):
                return None
    return None


def _complete_entries(cache: Path) -> list[Path]:
    if not cache.is_dir():
        return []
    entries = [p for p in cache.iterdir()
               if p.name.endswith("-" + BUILD_ID) and (p / "manifest.json").is_file()]
    return sorted(entries, key=lambda p: p.stat().st_mtime, reverse=True)


def _module_bytes(path: Path) -> bytes:
    name = path.name
    data = path.read_bytes()
    if name.endswith(".ko"):
        return data
    if name.endswith(".ko.xz"):
        return lzma.decompress(data)
    if name.endswith(".ko.gz"):
        return gzip.decompress(data)
    if name.endswith(".ko.zst"):
        if not shutil.which("zstd"):
            raise VMError(f"{name} is zstd-compressed: install zstd")
        return subprocess.run(["zstd", "-dc", str(path)], check=True,
                              capture_output=True).stdout
    raise VMError(f"unknown module format {name}")


def _modname(filename: str) -> str:
    return re.sub(r"\.ko(\.\w+)?$", "", filename).replace("-", "_")


def _resolve_modules(moddir: Path) -> list[tuple[str, bytes]]:
    """The ROOT_MODULES and their dependencies, dependencies first, decompressed."""
    files = {}
    builtin = set()
    for p in moddir.rglob("*.ko*"):
        files.setdefault(_modname(p.name), p)
    if (moddir / "modules.builtin").is_file():
        builtin = {_modname(Path(line).name)
                   for line in (moddir / "modules.builtin").read_text().split()}
    order: list[tuple[str, bytes]] = []
    done: set[str] = set()

    def visit(name: str, chain: tuple[str, ...]) -> None:
        if name in done or name in builtin:
            return
        if name in chain:
            raise VMError(f"module dependency cycle: {' -> '.join(chain + (name,))}")
        if name not in files:
            raise VMError(f"module {name} is not in the kernel package")
        data = _module_bytes(files[name])
        m = re.search(rb"(?:^|\x00)depends=([^\x00]*)\x00", data)
        deps = [d.replace("-", "_") for d in m.group(1).decode().split(",") if d] if m else []
        for dep in deps:
            visit(dep, chain + (name,))
        done.add(name)
        order.append((name, data))

    for root in ROOT_MODULES:
        visit(root, ())
    return order


def _pvh_vmlinux(bzimage: bytes) -> bytes | None:
    """The uncompressed ELF kernel inside a bzImage, when QEMU can boot it directly.

    QEMU starts an ELF vmlinux through its PVH entry point (the XEN_ELFNOTE_PHYS32_ENTRY
    note, CONFIG_PVH): no firmware boot path, no in-guest decompression under TCG, which
    halves the boot (about 4 s instead of 9 s here).  None when not possible.
    """
    for magic, decompress in ((b"\xfd7zXZ\x00", lambda b: lzma.LZMADecompressor().decompress(b)),
                              (b"\x1f\x8b\x08", lambda b: zlib.decompressobj(31).decompress(b))):
        start = bzimage.find(magic)
        if start < 0:
            continue
        try:
            elf = decompress(bzimage[start:])
        except (lzma.LZMAError, zlib.error):
            continue
        if elf[:4] == b"\x7fELF" and _has_pvh_note(elf):
            return elf
    return None


def _has_pvh_note(elf: bytes) -> bool:
    if elf[4] != 2 or elf[5] != 1:  # 64-bit little-endian only
        return False
    phoff, = struct.unpack_from("<Q", elf, 32)
    phentsize, phnum = struct.unpack_from("<HH", elf, 54)
    for i in range(phnum):
        p_type, _, p_offset, _, _, p_filesz = struct.unpack_from("<IIQQQQ", elf, phoff + i * phentsize)
        if p_type != 4:  # PT_NOTE
            continue
        pos, end = p_offset, p_offset + p_filesz
        while pos + 12 <= end:
            namesz, descsz, ntype = struct.unpack_from("<III", elf, pos)
            name = elf[pos + 12:pos + 12 + namesz]
            if name.rstrip(b"\0") == b"Xen" and ntype == 18:  # XEN_ELFNOTE_PHYS32_ENTRY
                return True
            pos += 12 + (namesz + 3) // 4 * 4 + (descsz + 3) // 4 * 4
    return False


class _Cpio:
    """A newc ("070701") archive, as the kernel unpacks an initramfs."""

    def __init__(self) -> None:
        self.parts: list[bytes] = []
        self.ino = 1

    def _entry(self, name: str, mode: int, data: bytes = b"", rdev: tuple[int, int] = (0, 0)) -> None:
        fields = [self.ino, mode, 0, 0, 2 if mode & 0o40000 else 1, 0, len(data),
                  0, 0, rdev[0], rdev[1], len(name) + 1, 0]
        self.ino += 1
        head = b"070701" + b"".join(b"%08X" % f for f in fields) + name.encode() + b"\0"
        self.parts.append(head + b"\0" * (-len(head) % 4))
        self.parts.append(data + b"\0" * (-len(data) % 4))

    def dir(self, name: str) -> None:
        self._entry(name, 0o40755)

    def file(self, name: str, data: bytes, mode: int = 0o644) -> None:
        self._entry(name, 0o100000 | mode, data)

    def chardev(self, name: str, major: int, minor: int) -> None:
        self._entry(name, 0o20600, rdev=(major, minor))

    def bytes(self) -> bytes:
        self._entry("TRAILER!!!", 0)
        return b"".join(self.parts)


class _DownloadFailed(VMError):
    pass


def not_ready(cache: Path | None = None) -> str | None:
    """None if a VM can boot now with nothing installed or fetched (qemu, a static busybox and a prepared
    kernel in the cache), else what is missing and the command that prepares it."""
    missing = [what for what, ok in (("qemu-system-x86_64", shutil.which("qemu-system-x86_64")),
                                     ("a static busybox", _static_busybox()),
                                     ("a prepared kernel", _complete_entries(Path(cache) if cache
                                                                             else default_cache_dir())))
               if not ok]
    if not missing:
        return None
    return (f"the vcan VM is not prepared (missing: {', '.join(missing)}): `python -m ehservo.vcan_vm --prepare` "
            "installs qemu and busybox with apt-get and fetches Debian's kernel, once")


def prepare(cache: Path | None = None, *, quiet: bool = False) -> Path:
    """Install the host tools, fetch the kernel and build the initramfs; return the entry.

    Resolves the current kernel package with apt-cache; when its download fails (stale
    package lists) and we are root, runs apt-get update once and tries again.
    """
    try:
        return _prepare(cache, quiet)
    except _DownloadFailed as e:
        if os.geteuid() != 0 or _apt_updated:
            raise
        if not quiet:
            _log(f"{e}; updating the package lists")
        try:
            _apt_update()
        except (OSError, subprocess.CalledProcessError) as e2:
            raise VMError(f"apt-get update failed: {e2}") from e2
        return _prepare(cache, quiet)


def _prepare(cache: Path | None, quiet: bool) -> Path:
    cache = Path(cache) if cache else default_cache_dir()
    say = (lambda m: None) if quiet else _log
    _, busybox = ensure_host_tools()
    package = _resolve_kernel_package()
    if package is None:
        entries = _complete_entries(cache)
        if entries:
            return entries[0]
        raise VMError(f"cannot resolve the kernel package ({KERNEL_METAPACKAGE}'s dependency)"
                      " with apt-cache; set VCAN_VM_KERNEL_PACKAGE=linux-image-...-amd64")
    entry = cache / f"{package.removeprefix('linux-image-')}-{BUILD_ID}"
    if (entry / "manifest.json").is_file():
        return entry
    cache.mkdir(parents=True, exist_ok=True)
    with open(cache / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if (entry / "manifest.json").is_file():  # built meanwhile by another process
            return entry
        work = Path(tempfile.mkdtemp(prefix=".build-", dir=cache))
        try:
            say(f"downloading {package} (apt-get download) into {cache}")
            apt_opts = ["-o", "APT::Sandbox::User=root"] if os.geteuid() == 0 else []
            r = subprocess.run(["apt-get", "download", "-qq", *apt_opts, package],
                               cwd=work, capture_output=True, text=True)
            debs = list(work.glob("*.deb"))
            if r.returncode != 0 or not debs:
                raise _DownloadFailed(f"apt-get download {package} failed: {r.stderr.strip()}")
            say(f"unpacking {debs[0].name}")
            tree = work / "tree"
            r = subprocess.run(["dpkg-deb", "-x", str(debs[0]), str(tree)],
                               capture_output=True, text=True)
            if r.returncode != 0:
                raise VMError(f"dpkg-deb -x {debs[0].name} failed: {r.stderr.strip()}")
            kernels = sorted((tree / "boot").glob("vmlinuz-*"))
            moddirs = sorted(d for base in ("lib/modules", "usr/lib/modules")
                             if (tree / base).is_dir() for d in (tree / base).iterdir())
            if not kernels or not moddirs:
                raise VMError(f"{debs[0].name} holds no /boot/vmlinuz-* or modules")
            kversion = moddirs[0].name
            say(f"building the initramfs for kernel {kversion}")
            modules = _resolve_modules(moddirs[0])
            cpio = _Cpio()
            for d in ("bin", "dev", "lib", "lib/modules", "proc", "sys", "ctl", "lower", "rw", "newroot"):
                cpio.dir(d)
            cpio.chardev("dev/console", 5, 1)
            cpio.chardev("dev/null", 1, 3)
            cpio.file("bin/busybox", Path(busybox).read_bytes(), 0o755)
            cpio.file("init", INIT_SCRIPT.replace("$GUEST_CTL", GUEST_CTL).encode(), 0o755)
            cpio.file("modules.list", "".join(n + "\n" for n, _ in modules).encode())
            for name, data in modules:
                cpio.file(f"lib/modules/{name}.ko", data)
            staging = work / "entry"
            staging.mkdir()
            vmlinux = _pvh_vmlinux(kernels[0].read_bytes())
            if vmlinux is not None:
                (staging / "kernel").write_bytes(vmlinux)
            else:
                say("no PVH-bootable vmlinux inside; booting the bzImage (slower)")
                shutil.copyfile(kernels[0], staging / "kernel")
            (staging / "initramfs.cpio").write_bytes(cpio.bytes())
            (staging / "manifest.json").write_text(json.dumps({
                "package": package, "kernel": kversion, "build_id": BUILD_ID,
                "busybox": busybox, "pvh": vmlinux is not None, "modules": [n for n, _ in modules]}, indent=1) + "\n")
            staging.rename(entry)
            say(f"ready: {entry} (modules: {' '.join(n for n, _ in modules)})")
        finally:
            shutil.rmtree(work, ignore_errors=True)
        for old in cache.iterdir():  # older kernels and builds of this tool, nothing else
            if (old != entry and re.fullmatch(r"\S+-[0-9a-f]{10}", old.name)
                    and (old / "manifest.json").is_file()):
                shutil.rmtree(old, ignore_errors=True)
    return entry


# -------------------------------------------------------------------------- run

def _virtfs(path: str, tag: str, *, readonly: bool) -> list[str]:
    spec = (f"local,path={path.replace(',', ',,')},mount_tag={tag},"
            "security_model=none,multidevs=remap")
    return ["-virtfs", spec + (",readonly=on" if readonly else "")]


def _tail(path: Path, limit: int = 60) -> str:
    try:
        lines = path.read_text(errors="replace").splitlines()
    except OSError:
        return ""
    return "\n".join(lines[-limit:])


def _write(sink, chunk: bytes) -> None:
    sink.flush()
    binary = getattr(sink, "buffer", None)
    if binary is not None:
        binary.write(chunk)
        binary.flush()
    else:
        sink.write(chunk.decode(errors="replace"))
        sink.flush()


def run_in_vm(argv, *, cwd=None, env=None, timeout: float = DEFAULT_TIMEOUT_S,
              results=None, cache=None, boot_timeout: float = DEFAULT_BOOT_TIMEOUT_S,
              stream: bool = False, memory_mb: int = DEFAULT_MEMORY_MB,
              verbose: bool = False) -> subprocess.CompletedProcess:
    """Run argv in the VM with vcan0 up; see the module docstring.

    cwd: working directory (a host path; default os.getcwd()).  env: extra variables on
    top of PATH, HOME, PWD, VCAN_VM, VCAN_VM_RESULTS.  timeout: seconds the command may
    run, counted from its start in the booted VM; boot_timeout: seconds from starting
    QEMU until the command starts.  results: host directory exported writable at the same path.
    stream: copy the command's stdout/stderr to ours as they come (they are returned
    too).  Returns CompletedProcess(args, returncode, stdout, stderr) with
    .boot_seconds and .console; raises subprocess.TimeoutExpired or VMError.
    """
    argv = [os.fspath(a) for a in argv]
    if not argv:
        raise ValueError("no command")
    cwd = os.path.abspath(os.fspath(cwd) if cwd is not None else os.getcwd())
    if not os.path.isdir(cwd):
        raise VMError(f"working directory {cwd} does not exist")
    if results is not None:
        results = os.path.abspath(os.fspath(results))
        if not os.path.isdir(results):
            raise VMError(f"results directory {results} does not exist")
        if results == "/" or "\n" in results:
            raise VMError(f"unusable results directory {results!r}")
    if "=" in argv[0]:
        raise ValueError("the command's name must not contain '='")
    qemu, _ = ensure_host_tools()
    # A kernel already in the cache is used as it is (resolving the newest one with
    # apt-cache costs 1.5 s a run); --prepare / prepare() moves to a newer one.
    entries = _complete_entries(Path(cache) if cache else default_cache_dir())
    entry = entries[0] if entries else prepare(cache)

    variables = {"PATH": os.environ.get("PATH", "/usr/local/bin:/usr/bin:/bin"),
                 "HOME": os.environ.get("HOME", "/root"), "PWD": cwd, "VCAN_VM": "1"}
    if results is not None:
        variables["VCAN_VM_RESULTS"] = results
    variables.update({str(k): str(v) for k, v in (env or {}).items()})
    for key in variables:
        if not key or "=" in key:
            raise ValueError(f"bad environment variable name {key!r}")

    with tempfile.TemporaryDirectory(prefix="vcan-vm-") as ctl_name:
        ctl = Path(ctl_name)
        os.chmod(ctl, 0o755)
        (ctl / "config.sh").write_text(f"RESULTS={shlex.quote(results or '')}\n")
        (ctl / "run.sh").write_text(
            f"cd {shlex.quote(cwd)} || exit {EXIT_VM_FAILURE}\n"
            "exec env -i " + " ".join(shlex.quote(f"{k}={v}") for k, v in variables.items())
            + " " + " ".join(shlex.quote(a) for a in argv) + "\n")
        for name in ("stdout", "stderr"):
            (ctl / name).write_bytes(b"")
        console = ctl / "console.log"
        # -cpu max: the default qemu64 model lacks SSE4.2/AVX, and numpy's wheels die
        # of SIGILL on it.  TCG only: /dev/kvm may exist here, but KVM hung.  As many
        # vCPUs as host cores (multi-threaded TCG), so processes on the bus (a
        # controller and a rig) do not take turns on one emulated CPU.
        cpus = str(max(1, min(os.cpu_count() or 1, 4)))
        cmd = [qemu, "-accel", "tcg,thread=multi", "-cpu", "max", "-m", str(memory_mb), "-smp", cpus,
               "-nodefaults", "-no-user-config", "-display", "none", "-no-reboot",
               "-monitor", "none", "-serial", f"file:{console}",
               "-kernel", str(entry / "kernel"), "-initrd", str(entry / "initramfs.cpio"),
               "-append", "console=ttyS0 quiet panic=-1 8250.nr_uarts=1",
               *_virtfs("/", "host0", readonly=True),
               *_virtfs(str(ctl), "ctl", readonly=False)]
        if results is not None:
            cmd += _virtfs(results, "results", readonly=False)
        if verbose:
            _log("running " + shlex.join(cmd))
        out = {"stdout": bytearray(), "stderr": bytearray()}
        sinks = {"stdout": sys.stdout, "stderr": sys.stderr}
        t0 = time.monotonic()
        boot_seconds = None
        timed_out = False
        with open(ctl / "qemu.log", "wb") as qlog, \
                open(ctl / "stdout", "rb") as fout, open(ctl / "stderr", "rb") as ferr:
            readers = {"stdout": fout, "stderr": ferr}

            def pump() -> None:
                for name, f in readers.items():
                    chunk = f.read()
                    if chunk:
                        out[name] += chunk
                        if stream:
                            _write(sinks[name], chunk)

            try:
                proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=qlog,
                                        stderr=subprocess.STDOUT)
            except OSError as e:
                raise VMError(f"cannot start {qemu}: {e}") from e
            try:
                while True:
                    try:
                        proc.wait(timeout=0.1)
                        break
                    except subprocess.TimeoutExpired:
                        pass
                    if boot_seconds is None and (ctl / "started").exists():
                        boot_seconds = time.monotonic() - t0
                        if verbose:
                            _log(f"guest booted in {boot_seconds:.1f} s")
                    pump()
                    elapsed = time.monotonic() - t0
                    if (elapsed > boot_timeout if boot_seconds is None
                            else elapsed - boot_seconds > timeout):
                        timed_out = True
                        break
            finally:
                if proc.poll() is None:
                    proc.kill()
                    proc.wait()
            pump()
        if boot_seconds is None and (ctl / "started").exists():
            boot_seconds = time.monotonic() - t0
        console_text = ((_tail(console) + "\n" + _tail(ctl / "guest.log", 20)).strip()
                        or "(no output: the kernel is started with 'quiet')")
        qemu_text = _tail(ctl / "qemu.log", 20)
        stdout = out["stdout"].decode(errors="replace")
        stderr = out["stderr"].decode(errors="replace")
        if timed_out:
            if boot_seconds is None:
                raise VMError(f"the VM did not boot within {boot_timeout:g} s (killed)\n"
                              f"--- guest console ---\n{console_text}", console_text)
            raise subprocess.TimeoutExpired(argv, timeout, output=stdout, stderr=stderr)
        rc_file = ctl / "rc"
        if not rc_file.exists():
            what = ("the guest stopped before running the command" if boot_seconds is None
                    else "the guest stopped before the command finished")
            raise VMError(f"{what} (qemu exit status {proc.returncode})\n"
                          f"--- guest console ---\n{console_text}\n--- qemu ---\n{qemu_text}",
                          console_text)
        returncode = int(rc_file.read_text().strip())
    result = subprocess.CompletedProcess(argv, returncode, stdout, stderr)
    result.boot_seconds = boot_seconds
    result.console = console_text
    return result


# ------------------------------------------------------------------- on the host

def host_has_vcan(interface: str = INTERFACE, *, create: bool = True) -> bool:
    """True when this host can open a CAN_RAW socket on an up `interface`.

    With create (and root), a missing vcan0 is created and a down one brought up
    (`ip link add dev vcan0 type vcan && ip link set up vcan0`).
    """
    if not all(hasattr(socket, n) for n in ("AF_CAN", "CAN_RAW")):
        return False
    try:
        sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError:
        return False
    with sock:
        flags = Path(f"/sys/class/net/{interface}/flags")
        if create and os.geteuid() == 0 and shutil.which("ip"):
            if not flags.exists():
                subprocess.run(["ip", "link", "add", "dev", interface, "type", "vcan"],
                               capture_output=True)
            if flags.exists() and not int(flags.read_text(), 16) & 1:
                subprocess.run(["ip", "link", "set", "up", interface], capture_output=True)
        try:
            if not int(flags.read_text(), 16) & 1:  # IFF_UP
                return False
            sock.bind((interface,))
        except (OSError, ValueError):
            return False
    return True


def run_with_vcan(argv, *, cwd=None, env=None, timeout: float = DEFAULT_TIMEOUT_S,
                  results=None, **vm_options) -> subprocess.CompletedProcess:
    """Run argv where vcan0 works: on this host if host_has_vcan(), else in the VM.

    The environment is the same in both cases (PATH, HOME, PWD, VCAN_VM_RESULTS, env);
    VCAN_VM=1 only in the VM.
    """
    if not host_has_vcan():
        return run_in_vm(argv, cwd=cwd, env=env, timeout=timeout, results=results,
                         **vm_options)
    cwd = os.path.abspath(os.fspath(cwd) if cwd is not None else os.getcwd())
    variables = {"PATH": os.environ.get("PATH", "/usr/bin:/bin"),
                 "HOME": os.environ.get("HOME", "/root"), "PWD": cwd}
    if results is not None:
        variables["VCAN_VM_RESULTS"] = os.path.abspath(os.fspath(results))
    variables.update({str(k): str(v) for k, v in (env or {}).items()})
    return subprocess.run([os.fspath(a) for a in argv], cwd=cwd, env=variables,
                          stdin=subprocess.DEVNULL, capture_output=True, text=True,
                          errors="replace", timeout=timeout)


# -------------------------------------------------------------------------- CLI

def main(args: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m ehservo.vcan_vm", description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        usage="%(prog)s [options] -- COMMAND ARGS...  |  %(prog)s --prepare")
    parser.add_argument("--prepare", action="store_true",
                        help="only install packages, fetch the kernel and build the initramfs")
    parser.add_argument("--cache", type=Path, default=None, metavar="DIR",
                        help=f"cache directory (default {default_cache_dir()})")
    parser.add_argument("--results", type=Path, default=None, metavar="DIR",
                        help="host directory exported writable at the same path in the VM")
    parser.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT_S, metavar="S",
                        help="seconds the command may run once the VM has booted (default %(default)g)")
    parser.add_argument("--boot-timeout", type=float, default=DEFAULT_BOOT_TIMEOUT_S, metavar="S",
                        help="seconds from starting QEMU until the command starts (default %(default)g)")
    parser.add_argument("--cwd", default=None, metavar="DIR", help="working directory (default: current)")
    parser.add_argument("--env", action="append", default=[], metavar="K=V",
                        help="an environment variable for the command (repeatable)")
    parser.add_argument("--memory", type=int, default=DEFAULT_MEMORY_MB, metavar="MB",
                        help="guest memory (default %(default)d)")
    parser.add_argument("-v", "--verbose", action="store_true")
    parser.add_argument("command", nargs=argparse.REMAINDER)
    ns = parser.parse_args(args)
    command = ns.command[1:] if ns.command[:1] == ["--"] else ns.command
    env = {}
    for item in ns.env:
        key, sep, value = item.partition("=")
        if not sep or not key:
            parser.error(f"--env wants K=V, got {item!r}")
        env[key] = value
    try:
        if ns.prepare:
            if command:
                parser.error("--prepare takes no command")
            entry = prepare(ns.cache)
            print(entry)
            return 0
        if not command:
            parser.error("no command given (put it after --)")
        result = run_in_vm(command, cwd=ns.cwd, env=env, timeout=ns.timeout,
                           results=ns.results, cache=ns.cache, boot_timeout=ns.boot_timeout,
                           stream=True, memory_mb=ns.memory, verbose=ns.verbose)
    except subprocess.TimeoutExpired as e:
        _log(f"the command was still running after {e.timeout:g} s: VM killed")
        return EXIT_TIMEOUT
    except VMError as e:
        _log(f"VM failure: {e}")
        return EXIT_VM_FAILURE
    except KeyboardInterrupt:
        _log("interrupted: VM killed")
        return 130
    if ns.verbose:
        _log(f"exit status {result.returncode}, boot {result.boot_seconds:.1f} s")
    return result.returncode


if __name__ == "__main__":
    sys.exit(main())
