#!/usr/bin/env python3
"""A real SocketCAN ``vcan0`` for hosts whose kernel has no CAN support: a small Linux VM under qemu.

    scripts/vcan-vm check                          # can a vcan0 be had here (host or VM)? prints why not
    scripts/vcan-vm run [--timeout S] -- CMD ...   # run CMD (sh -c, words joined as ssh does) with vcan0 up

Why: the project's SocketCAN path (``-i socketcan -c vcan0``) must be tested on a real kernel CAN stack,
never a mock, and CI hosts and containers often run kernels without the ``vcan`` module.  A Debian
kernel booted under qemu (software emulation, TCG: no KVM needed) has it.

How: the guest kernel is the distribution's ``linux-image-*-amd64`` package, fetched with ``apt-get
download`` and unpacked with ``dpkg-deb -x`` (never installed as the host kernel); its uncompressed
``vmlinux`` (PVH boot), the modules the guest needs (virtio, 9p, can, can-raw, can-dev, vcan; load order
from each module's ``depends=``) and a static busybox make a small initramfs.  Both are cached under
``~/.cache/hrg-hil/vcan-vm/<kernel version>/`` (``$XDG_CACHE_HOME`` respected) and rebuilt when missing.
The guest mounts the host's ``/`` read-only over 9p and ``chroot``\\ s into it, so the host's programs,
python and virtualenv run there unchanged, with a tmpfs on ``/tmp`` and ``/run``; the caller's working
directory (and any ``--rw DIR``) is mounted writable at the same path, so results land on the host.
The command starts from a clean environment (``PATH``, ``HOME=/tmp/home``, ``TMPDIR=/tmp``, ``LANG``,
``MPLBACKEND=Agg``, ``VCAN_VM=1``, and ``--env``): the caller's python-can configuration is not read.
``vcan0`` is created with iproute2's ``ip`` (``type vcan``, ``mtu 72``: CAN FD).  The command runs with
cwd = the caller's cwd and the caller's python first on ``PATH``; its stdout and stderr are streamed
back and its exit code returned; then the guest powers off.  A hard timeout kills qemu.

Where the host kernel already has vcan (``/sys/class/net/vcan0`` exists, or ``ip link add ... type
vcan`` works), the command runs directly on the host instead: no VM.

On a fresh Debian/Ubuntu machine the tools are installed from the distribution (``apt-get install``,
as root); where that is not possible the error says what is missing.

Exit codes: the command's own; 2 when the machinery cannot be set up (missing tools that cannot be
installed, no kernel package, bad options); 124 when the timeout killed the guest; 125 when the guest
did not boot or could not bring up vcan0.  Every such failure is one ``vcan-vm: error: ...`` line.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import lzma
import os
import re
import shlex
import shutil
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

PROG = "vcan-vm"
EXIT_SETUP, EXIT_TIMEOUT, EXIT_BOOT = 2, 124, 125

# Programs the VM path needs, and the Debian package of each.  iproute2's ``ip`` creates vcan0 (busybox
# ``ip`` cannot create links of type vcan); can-utils is what the tests and users log and inject with.
HOST_TOOLS = {"qemu-system-x86_64": "qemu-system-x86", "dpkg-deb": "dpkg", "apt-get": "apt",
              "ip": "iproute2", "candump": "can-utils"}
STATIC_BUSYBOX = ("/bin/busybox", "/usr/bin/busybox")
KERNEL_META = "linux-image-amd64"
# Modules the guest loads, in dependency order once resolved (each module's modinfo depends= is read).
GUEST_MODULES = ("virtio_pci", "9pnet_virtio", "9p", "can", "can-raw", "vcan")
GUEST_MEMORY_MB = 1024   # an upper limit: qemu only backs what the guest touches (~300-450 MB measured)
BOOT_TIMEOUT_S = 60.0    # from qemu start to the guest's "booted" mark (measured 3-5 s under TCG)
DEFAULT_TIMEOUT_S = 600.0
# One guest CPU by default.  Measured on the 2-core host shared with other jobs, same guest script: -smp 1
# 92 s, bare socketcan round trip 2.3 ms, a 0.5 s hrg-run loop 73 s; -smp 2 208 s, 8.0 ms, 171 s (and twice
# the host CPU time).  Lock-step nodes take turns, so a second vCPU adds nothing but cross-vCPU wake-ups,
# each of which waits for the host to schedule another qemu thread.
DEFAULT_SMP = 1
MSIZE = 512000           # 9p message size: the default (8 KiB) makes python start-up over 9p far slower
LAYOUT_VERSION = "1"     # bump when the initramfs layout changes: cached images are then rebuilt


class VmError(Exception):
    """The machinery failed (not the command): a one-line message and the exit code to use."""

    def __init__(self, message: str, code: int = EXIT_SETUP):
        super().__init__(message)
        self.code = code


@dataclasses.dataclass
class Result:
    """What one ``run`` gave: the command's exit code and output, where it ran, and how long it took."""
    returncode: int
    stdout: str
    stderr: str
    where: str                 # "vm" or "host"
    boot_s: float | None       # qemu start to the guest's command start (vm only)
    wall_s: float


def cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "hrg-hil" / "vcan-vm"


def _say(msg: str) -> None:
    print(f"{PROG}: {msg}", file=sys.stderr, flush=True)


# -- host vcan -------------------------------------------------------------------------------------------
def host_vcan() -> tuple[bool, str]:
    """Whether ``vcan0`` (CAN FD, mtu 72) is, or can be made, available on the host itself; and why not."""
    dev = Path("/sys/class/net/vcan0")
    ip = shutil.which("ip")
    if dev.exists():
        try:
            mtu = int((dev / "mtu").read_text())
        except (OSError, ValueError):
            mtu = 0
        up = _is_up(dev)
        if mtu == 72 and up:
            return True, "host vcan0 is up with mtu 72"
        if ip and _run_quiet([ip, "link", "set", "vcan0", "mtu", "72", "up"]):
            return True, "host vcan0 set to mtu 72 and up"
        return False, f"host vcan0 exists but is not up with mtu 72 (mtu {mtu}) and cannot be set (needs root)"
    if not ip:
        return False, "host has no vcan0 and no iproute2 ip to create one"
    if _run_quiet([ip, "link", "add", "dev", "vcan0", "type", "vcan"]):
        if _run_quiet([ip, "link", "set", "vcan0", "mtu", "72", "up"]):
            return True, "created host vcan0 (mtu 72)"
        return False, "created host vcan0 but could not set mtu 72 / up"
    return False, "host kernel has no vcan (ip link add type vcan fails)"


def _is_up(dev: Path) -> bool:
    try:
        return bool(int((dev / "flags").read_text(), 16) & 0x1)
    except (OSError, ValueError):
        return False


def _run_quiet(cmd: list[str], timeout: float = 20) -> bool:
    try:
        return subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              timeout=timeout).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


# -- host packages ---------------------------------------------------------------------------------------
def _static_busybox() -> str | None:
    for path in STATIC_BUSYBOX:
        if os.path.exists(path) and _elf_is_static(path):
            return path
    return None


def _elf_is_static(path: str) -> bool:
    """An x86-64 ELF executable without a PT_INTERP program header (no dynamic loader)."""
    try:
        with open(path, "rb") as f:
            head = f.read(64)
            if head[:4] != b"\x7fELF" or head[4] != 2:
                return False
            phoff, = struct.unpack_from("<Q", head, 0x20)
            phentsize, phnum = struct.unpack_from("<HH", head, 0x36)
            f.seek(phoff)
            table = f.read(phentsize * phnum)
        return all(struct.unpack_from("<I", table, i * phentsize)[0] != 3 for i in range(phnum))
    except (OSError, struct.error):
        return False


def missing_packages() -> list[str]:
    pkgs = [pkg for tool, pkg in HOST_TOOLS.items() if shutil.which(tool) is None]
    if _static_busybox() is None:
        pkgs.append("busybox-static")
    return sorted(set(pkgs))


def _apt(args: list[str], what: str, cwd: str | None = None) -> subprocess.CompletedProcess:
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    try:
        return subprocess.run(["apt-get", "-q", *args], capture_output=True, text=True, env=env, cwd=cwd,
                              timeout=900)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise VmError(f"{what}: apt-get failed: {exc}") from None


def _apt_retry_after_update(args: list[str], what: str, cwd: str | None = None) -> subprocess.CompletedProcess:
    p = _apt(args, what, cwd)
    if p.returncode != 0:
        _apt(["update"], what)
        p = _apt(args, what, cwd)
    return p


def ensure_packages() -> None:
    """Install what the VM path needs from the distribution's packages (apt-get, as root), or raise."""
    pkgs = missing_packages()
    if not pkgs:
        return
    if shutil.which("apt-get") is None or os.geteuid() != 0:
        raise VmError(f"missing {', '.join(pkgs)}; install them (Debian/Ubuntu: apt-get install "
                      f"{' '.join(pkgs)}) or run as root on a Debian-like system", EXIT_SETUP)
    _say(f"installing {' '.join(pkgs)} (apt-get) ...")
    p = _apt_retry_after_update(["install", "-y", "--no-install-recommends", *pkgs], "installing packages")
    if p.returncode != 0:
        last = (p.stderr.strip().splitlines() or ["?"])[-1]
        raise VmError(f"apt-get install {' '.join(pkgs)} failed: {last}", EXIT_SETUP)
    still = [t for t, pkg in HOST_TOOLS.items() if shutil.which(t) is None]
    if _static_busybox() is None:
        still.append("a static busybox")
    if still:
        raise VmError(f"apt-get install {' '.join(pkgs)} succeeded, but {', '.join(still)} still not found "
                      "(not on PATH?)", EXIT_SETUP)


# -- kernel and initramfs --------------------------------------------------------------------------------
def _kernel_package() -> str:
    """The distribution's current amd64 kernel image package (what ``linux-image-amd64`` depends on)."""
    for attempt in range(2):
        try:
            out = subprocess.run(["apt-cache", "depends", KERNEL_META], capture_output=True, text=True,
                                 timeout=120).stdout
        except (OSError, subprocess.TimeoutExpired) as exc:
            raise VmError(f"apt-cache failed: {exc}") from None
        m = re.search(r"Depends:\s*(linux-image-[0-9][^\s]*-amd64)\b", out)
        if m:
            return m.group(1)
        if attempt == 0:
            _apt(["update"], "finding the kernel package")
    raise VmError(f"no kernel package: apt-cache depends {KERNEL_META} names no linux-image-*-amd64 "
                  "(not a Debian-like amd64 system?)")


def _cached_kernels() -> list[Path]:
    root = cache_dir()
    if not root.is_dir():
        return []
    return sorted((d for d in root.iterdir() if (d / "vmlinux").is_file() and (d / "modules").is_dir()),
                  key=lambda d: d.stat().st_mtime, reverse=True)


def ensure_kernel() -> Path:
    """A cached kernel directory (``vmlinux``, ``modules/``), fetched and unpacked if none is cached."""
    cached = _cached_kernels()
    if cached:
        return cached[0]
    for tool in ("apt-get", "apt-cache", "dpkg-deb"):
        if shutil.which(tool) is None:
            raise VmError(f"no cached guest kernel in {cache_dir()} and no {tool} to fetch one")
    pkg = _kernel_package()
    version = pkg[len("linux-image-"):]
    dest = cache_dir() / version
    _say(f"fetching guest kernel {pkg} (apt-get download) into {dest} ...")
    with tempfile.TemporaryDirectory(prefix="vcan-vm-kernel-") as tmp:
        os.chmod(tmp, 0o755)  # apt-get download runs as _apt where it can
        p = _apt_retry_after_update(["download", pkg], "fetching the kernel", cwd=tmp)
        debs = list(Path(tmp).glob("*.deb"))
        if p.returncode != 0 or not debs:
            last = (p.stderr.strip().splitlines() or ["?"])[-1]
            raise VmError(f"apt-get download {pkg} failed: {last}")
        x = Path(tmp) / "x"
        p = subprocess.run(["dpkg-deb", "-x", str(debs[0]), str(x)], capture_output=True, text=True)
        if p.returncode != 0:
            raise VmError(f"dpkg-deb -x {debs[0].name} failed: {(p.stderr.strip().splitlines() or ['?'])[-1]}")
        vmlinuz = next(iter((x / "boot").glob("vmlinuz-*")), None)
        moddir = next(iter((x / "lib" / "modules").glob("*")), None) if (x / "lib" / "modules").is_dir() else None
        if vmlinuz is None or moddir is None:
            raise VmError(f"{pkg}: no /boot/vmlinuz-* or /lib/modules/* in the package")
        staging = Path(tempfile.mkdtemp(prefix=f".{version}-", dir=_mkdirs(cache_dir())))
        try:
            (staging / "vmlinux").write_bytes(extract_vmlinux(vmlinuz.read_bytes()))
            mods = _mkdirs(staging / "modules")
            for ko in _module_closure(moddir):  # cached uncompressed: busybox insmod loads plain .ko
                (mods / (ko.name.split(".ko")[0] + ".ko")).write_bytes(_module_bytes(ko))
            (staging / "kernel-version").write_text(moddir.name + "\n")
            if dest.exists():
                shutil.rmtree(dest)
            staging.rename(dest)
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise
    return dest


def _mkdirs(p: Path) -> Path:
    p.mkdir(parents=True, exist_ok=True)
    return p


def extract_vmlinux(bzimage: bytes) -> bytes:
    """The uncompressed ELF kernel inside a bzImage, as the kernel's scripts/extract-vmlinux finds it:
    the first compressed stream (xz, zstd or gzip here) that decompresses to an ELF file."""
    import gzip
    import zlib
    for magic, kind in ((b"\xfd7zXZ\x00", "xz"), (b"\x28\xb5\x2f\xfd", "zstd"), (b"\x1f\x8b\x08", "gzip")):
        start = 0
        while (i := bzimage.find(magic, start)) >= 0:
            start = i + 1
            try:
                if kind == "xz":
                    out = lzma.LZMADecompressor().decompress(bzimage[i:])
                elif kind == "gzip":
                    out = zlib.decompressobj(16 + zlib.MAX_WBITS).decompress(bzimage[i:])
                else:
                    continue  # no zstd in the standard library; Debian's amd64 kernels are xz
            except (lzma.LZMAError, zlib.error, gzip.BadGzipFile, EOFError):
                continue
            if out[:4] == b"\x7fELF":
                return out
    raise VmError("cannot extract vmlinux from the kernel image (no xz/gzip stream holding an ELF file)")


def modinfo_depends(ko: Path) -> list[str]:
    """The ``depends=`` entry of a module's .modinfo (what ``modinfo -F depends`` prints)."""
    m = re.search(rb"(?:^|\x00)depends=([^\x00]*)\x00", _module_bytes(ko))
    return [d for d in (m.group(1).decode().split(",") if m else []) if d]


def _module_bytes(ko: Path) -> bytes:
    """A module's ELF image: ``.ko`` as is, ``.ko.xz`` and ``.ko.gz`` (newer Debian kernels) decompressed."""
    data = ko.read_bytes()
    if ko.name.endswith(".ko.xz"):
        return lzma.decompress(data)
    if ko.name.endswith(".ko.gz"):
        import gzip
        return gzip.decompress(data)
    return data


_MODULE_SUFFIXES = (".ko", ".ko.xz", ".ko.gz")


def _norm(name: str) -> str:
    return name.replace("-", "_")


def _module_closure(moddir: Path) -> list[Path]:
    """The guest's modules and everything they depend on, dependencies first."""
    index = {}
    for ko in moddir.rglob("*.ko*"):
        for suffix in _MODULE_SUFFIXES:
            if ko.name.endswith(suffix):
                index[_norm(ko.name[:-len(suffix)])] = ko
    order: list[Path] = []
    seen: set[str] = set()

    def visit(name: str, chain: tuple[str, ...]) -> None:
        n = _norm(name)
        if n in seen:
            return
        if n not in index:
            raise VmError(f"kernel module {name} not found in {moddir} (needed by {' <- '.join(chain) or 'the guest'}; "
                          f"looked for {', '.join(_MODULE_SUFFIXES)})")
        seen.add(n)
        for dep in modinfo_depends(index[n]):
            visit(dep, (name, *chain))
        order.append(index[n])

    for name in GUEST_MODULES:
        visit(name, ())
    return order


def module_order(mods: Path) -> list[str]:
    """Load order of the cached modules (dependencies first), from their ``depends=``."""
    index = {_norm(ko.name[:-3]): ko for ko in mods.glob("*.ko")}
    order: list[str] = []

    def visit(n: str) -> None:
        if n in order or n not in index:
            return
        for dep in modinfo_depends(index[n]):
            visit(_norm(dep))
        order.append(n)

    for n in sorted(index):
        visit(n)
    return [index[n].name for n in order]


# The guest's /init (busybox sh).  Fixed; everything per run is in /ctl/job.sh, written by the host.
INIT = r"""#!/bin/busybox sh
/bin/busybox --install -s /bin
export PATH=/bin
fail() { echo "vcan-vm-error: $*" > /dev/console; echo "$*" > /ctl/error 2>/dev/null; sync; reboot -f; }
mount -t proc proc /proc
mount -t sysfs sys /sys
mount -t devtmpfs dev /dev
for m in $(cat /modules.order); do insmod /modules/$m || fail "insmod $m failed"; done
O=trans=virtio,version=9p2000.L,msize=@MSIZE@
mount -t 9p -o $O,cache=none ctl /ctl || fail "cannot mount the control share"
mount -t 9p -o $O,ro,cache=loose host /host || fail "cannot mount the host / over 9p"
mount -t proc proc /host/proc && mount -t sysfs sys /host/sys && mount -t devtmpfs dev /host/dev \
  && mount -t tmpfs -o mode=1777 tmp /host/tmp && mount -t tmpfs run /host/run \
  || fail "cannot mount proc/sys/dev/tmpfs in the host tree"
mkdir -p /host/dev/pts /host/dev/shm && mount -t devpts pts /host/dev/pts; mount -t tmpfs shm /host/dev/shm
echo "$(cut -d' ' -f1 /proc/uptime)" > /ctl/booted
. /ctl/job.sh
sync
reboot -f
""".replace("@MSIZE@", str(MSIZE))


def _cpio_newc(entries: list[tuple[str, int, bytes]]) -> bytes:
    """An uncompressed cpio archive (newc), the initramfs format, of (path, mode, data) entries."""
    out = bytearray()

    def add(name: str, mode: int, data: bytes, ino: int) -> None:
        nm = name.encode() + b"\x00"
        hdr = b"070701" + b"".join(b"%08X" % v for v in (ino, mode, 0, 0, 1, 0, len(data), 0, 0, 0, 0, len(nm), 0))
        out.extend(hdr + nm)
        out.extend(b"\x00" * (-len(out) % 4))
        out.extend(data)
        out.extend(b"\x00" * (-len(out) % 4))

    for i, (name, mode, data) in enumerate(entries, start=1):
        add(name, mode, data, i)
    add("TRAILER!!!", 0, b"", 0)
    return bytes(out)


def ensure_image() -> tuple[Path, Path]:
    """(vmlinux, initramfs): cached, built if missing.  Installs host packages first if needed."""
    ensure_packages()
    kdir = ensure_kernel()
    busybox = _static_busybox()
    if busybox is None:
        raise VmError("no static busybox (install busybox-static)")
    bb = Path(busybox).read_bytes()
    mods = sorted((kdir / "modules").glob("*.ko"))
    key = hashlib.sha256(LAYOUT_VERSION.encode() + INIT.encode() + hashlib.sha256(bb).digest()
                         + b"".join(m.name.encode() for m in mods)).hexdigest()[:16]
    initrd = kdir / f"initramfs-{key}.cpio"
    if not initrd.is_file():
        order = module_order(kdir / "modules")
        entries: list[tuple[str, int, bytes]] = [(d, 0o40755, b"") for d in
                                                 ("bin", "dev", "proc", "sys", "ctl", "host", "modules")]
        entries += [("bin/busybox", 0o100755, bb), ("init", 0o100755, INIT.encode()),
                    ("modules.order", 0o100644, ("\n".join(order) + "\n").encode())]
        entries += [(f"modules/{m.name}", 0o100644, m.read_bytes()) for m in mods]
        tmp = initrd.with_suffix(".tmp")
        tmp.write_bytes(_cpio_newc(entries))
        tmp.rename(initrd)
        for old in kdir.glob("initramfs-*.cpio"):
            if old != initrd:
                old.unlink(missing_ok=True)
    return kdir / "vmlinux", initrd


# -- running ---------------------------------------------------------------------------------------------
def _job_script(command: str, cwd: str, python_dir: str, rw: list[str], env: dict[str, str]) -> str:
    """The per-run part of the guest's init: writable shares, vcan0, the command in the host tree."""
    q = shlex.quote
    lines = ["set -u"]
    for i, d in enumerate(rw):
        lines.append(f"mkdir -p /host{q(d)} && mount -t 9p -o $O,cache=none rw{i} /host{q(d)} "
                     f"|| fail {q('cannot mount ' + d + ' writable')}")
    path = ":".join([python_dir, "/usr/local/sbin", "/usr/local/bin", "/usr/sbin", "/usr/bin", "/sbin", "/bin"])
    envs = {"PATH": path, "HOME": "/tmp/home", "TMPDIR": "/tmp", "LANG": "C.UTF-8", "MPLBACKEND": "Agg",
            "VCAN_VM": "1", **env}
    envargs = " ".join(q(f"{k}={v}") for k, v in envs.items())
    lines.append(f"chroot /host /usr/bin/env -i {envargs} /bin/sh -c "
                 "'ip link set lo up && ip link add dev vcan0 type vcan && ip link set vcan0 mtu 72 up' "
                 "> /ctl/vcan.err 2>&1 || fail \"cannot create vcan0: $(tail -n1 /ctl/vcan.err)\"")
    lines.append("mkdir -p /host/tmp/home/.cache")
    # matplotlib's font cache: building it takes many seconds under emulation; the caller's is reused
    mpl = Path.home() / ".cache" / "matplotlib"
    if mpl.is_dir():
        lines.append(f"cp -r /host{q(str(mpl))} /host/tmp/home/.cache/ 2>/dev/null")
    lines.append("echo \"$(cut -d' ' -f1 /proc/uptime)\" > /ctl/started")
    inner = f"cd {q(cwd)} || exit 125; {command}"
    lines.append(f"chroot /host /usr/bin/env -i {envargs} /bin/sh -c {q(inner)} "
                 "< /dev/null > /ctl/stdout 2> /ctl/stderr")
    lines.append("echo $? > /ctl/rc.tmp && mv /ctl/rc.tmp /ctl/rc")
    return "\n".join(lines) + "\n"


def _qemu_cmd(vmlinux: Path, initrd: Path, ctl: Path, rw: list[str], smp: int) -> list[str]:
    cmd = ["qemu-system-x86_64", "-M", "pc", "-accel", "tcg,thread=multi", "-cpu", "max", "-smp", str(smp),
           "-m", str(GUEST_MEMORY_MB), "-nodefaults", "-no-user-config", "-display", "none", "-no-reboot",
           "-serial", f"file:{ctl / 'console.log'}", "-monitor", "none", "-nic", "none",
           "-kernel", str(vmlinux), "-initrd", str(initrd),
           "-append", "console=ttyS0 quiet loglevel=3 panic=-1 rdinit=/init tsc=reliable",
           "-virtfs", "local,path=/,mount_tag=host,security_model=none,readonly=on,multidevs=remap",
           "-virtfs", f"local,path={ctl},mount_tag=ctl,security_model=none,multidevs=remap"]
    for i, d in enumerate(rw):
        cmd += ["-virtfs", f"local,path={d},mount_tag=rw{i},security_model=none,multidevs=remap"]
    return cmd


class _Tail:
    """Streams what the guest appends to a file on a share to one of our streams."""

    def __init__(self, path: Path, sink):
        self.path, self.sink, self.pos, self.chunks = path, sink, 0, []

    def poll(self) -> None:
        try:
            with open(self.path, "rb") as f:
                f.seek(self.pos)
                data = f.read()
        except OSError:
            return
        if data:
            self.pos += len(data)
            self.chunks.append(data)
            if self.sink is not None:
                self.sink.write(data)
                self.sink.flush()

    def text(self) -> str:
        return b"".join(self.chunks).decode(errors="replace")


def run_vm(command: str, *, timeout: float = DEFAULT_TIMEOUT_S, cwd: str | None = None,
           python: str | None = None, rw: list[str] | None = None, env: dict[str, str] | None = None,
           stream: bool = True, smp: int = DEFAULT_SMP) -> Result:
    """Boot the VM, run ``command`` (``sh -c``) in it with vcan0 up; the result.  Raises :class:`VmError`
    when the VM itself fails (no qemu, boot, vcan0, timeout)."""
    vmlinux, initrd = ensure_image()
    cwd = os.path.realpath(cwd or os.getcwd())
    python = python or sys.executable
    python_dir = os.path.dirname(os.path.abspath(python))  # not resolved: a venv's bin/ is the point
    shares = _rw_shares([cwd, *(rw or []), *_under_guest_tmpfs([str(REPO_ROOT), sys.prefix, python_dir])])
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="vcan-vm-") as tmp:
        ctl = Path(tmp)
        (ctl / "job.sh").write_text(_job_script(command, cwd, python_dir, shares, env or {}))
        tails = [_Tail(ctl / "stdout", sys.stdout.buffer if stream else None),
                 _Tail(ctl / "stderr", sys.stderr.buffer if stream else None)]
        try:
            with open(ctl / "qemu.log", "wb") as qlog:  # qemu's own messages (a file: a pipe could fill up)
                proc = subprocess.Popen(_qemu_cmd(vmlinux, initrd, ctl, shares, smp), stdin=subprocess.DEVNULL,
                                        stdout=qlog, stderr=subprocess.STDOUT, preexec_fn=_die_with_parent)
        except OSError as exc:
            raise VmError(f"cannot start qemu-system-x86_64: {exc}") from None
        boot_s = None
        try:
            while True:
                done = proc.poll() is not None
                for t in tails:
                    t.poll()
                now = time.monotonic() - t0
                if boot_s is None and (ctl / "started").exists():
                    boot_s = now
                if done:
                    break
                if boot_s is None and now > BOOT_TIMEOUT_S and not (ctl / "booted").exists():
                    raise VmError(f"the guest did not boot within {BOOT_TIMEOUT_S:g} s"
                                  f"{_console_hint(ctl)}", EXIT_BOOT)
                if now > timeout:
                    raise VmError(f"timeout: the guest command did not finish within {timeout:g} s "
                                  "(qemu killed)", EXIT_TIMEOUT)
                time.sleep(0.05)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        for t in tails:
            t.poll()
        wall = time.monotonic() - t0
        rc_file = ctl / "rc"
        if rc_file.exists():
            return Result(int(rc_file.read_text().strip() or 125), tails[0].text(), tails[1].text(), "vm",
                          boot_s, wall)
        err = (ctl / "error").read_text().strip() if (ctl / "error").exists() else None
        qout = ((ctl / "qemu.log").read_text(errors="replace").strip().splitlines() or [""])[-1]
        if err:
            raise VmError(f"guest: {err}", EXIT_BOOT)
        if not (ctl / "booted").exists():
            raise VmError(f"the guest did not boot (qemu exit {proc.returncode}{': ' + qout if qout else ''})"
                          f"{_console_hint(ctl)}", EXIT_BOOT)
        raise VmError(f"the guest stopped before the command finished (qemu exit {proc.returncode})"
                      f"{_console_hint(ctl)}", EXIT_BOOT)


def _die_with_parent() -> None:
    """In the qemu child before exec: SIGKILL it when we die, however we die (Linux PR_SET_PDEATHSIG), so
    that no guest outlives its hard timeout."""
    try:
        import ctypes
        import signal
        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL), 0, 0, 0)
    except (OSError, AttributeError):
        pass


# This checkout: where the project's packages are imported from (an editable install points here).
REPO_ROOT = Path(__file__).resolve().parents[1]


def _under_guest_tmpfs(dirs: list[str]) -> list[str]:
    """The directories the guest would not see through its ``/`` share (they lie under the tmpfs it mounts
    on ``/tmp`` and ``/run``): a checkout or a virtualenv in a temporary folder, as a CI run may have."""
    out = []
    for d in dirs:
        real = os.path.realpath(d)
        if os.path.isdir(real) and any(real == t or real.startswith(t + "/") for t in ("/tmp", "/run")):
            out.append(real)
    return out


def _rw_shares(dirs: list[str]) -> list[str]:
    """Writable directories, real paths, each once, none inside another (the outer one covers it)."""
    out: list[str] = []
    for d in sorted({os.path.realpath(x) for x in dirs}, key=len):
        if not os.path.isdir(d):
            raise VmError(f"--rw {d}: not a directory")
        if d == "/":
            raise VmError("the root directory cannot be shared writable; run from a project directory")
        if not any(d == o or d.startswith(o.rstrip("/") + "/") for o in out):
            out.append(d)
    return out


def _console_hint(ctl: Path) -> str:
    """The guest console's last meaningful line, for an error message."""
    try:
        lines = [ln.strip() for ln in (ctl / "console.log").read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return ""
    lines = [ln for ln in lines if "SeaBIOS" not in ln and not ln.startswith("Booting")] or lines
    return f"; console: {lines[-1][:200]}" if lines else ""


def run_host(command: str, *, timeout: float = DEFAULT_TIMEOUT_S, cwd: str | None = None,
             python: str | None = None, env: dict[str, str] | None = None, stream: bool = True) -> Result:
    """Run ``command`` on the host (its vcan0 is up), with the same environment conventions as the VM."""
    python = python or sys.executable
    e = {**os.environ, "PATH": os.path.dirname(os.path.abspath(python)) + os.pathsep + os.environ.get("PATH", ""),
         "MPLBACKEND": "Agg", **(env or {})}
    t0 = time.monotonic()
    try:
        p = subprocess.Popen(["/bin/sh", "-c", command], cwd=cwd, env=e, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, stdin=subprocess.DEVNULL)
    except OSError as exc:
        raise VmError(f"cannot run /bin/sh: {exc}") from None
    try:
        out, err = p.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        p.kill()
        p.communicate()
        raise VmError(f"timeout: the command did not finish within {timeout:g} s (killed)", EXIT_TIMEOUT) from None
    if stream:
        sys.stdout.buffer.write(out)
        sys.stdout.flush()
        sys.stderr.buffer.write(err)
        sys.stderr.flush()
    return Result(p.returncode, out.decode(errors="replace"), err.decode(errors="replace"), "host", None,
                  time.monotonic() - t0)


def run(command: str, *, where: str = "auto", **kw) -> Result:
    """Run ``command`` with a real vcan0: on the host if its kernel has vcan, else in the VM."""
    if where not in ("auto", "host", "vm"):
        raise VmError(f"where: expected auto, host or vm, got {where!r}")
    if where in ("auto", "host"):
        ok, why = host_vcan()
        if ok:
            kw.pop("rw", None)
            kw.pop("smp", None)
            return run_host(command, **kw)
        if where == "host":
            raise VmError(why)
    return run_vm(command, **kw)


def check(where: str = "auto") -> tuple[bool, str]:
    """Whether a real vcan0 can be had here, and how (or why not).  Boots the VM once to be sure."""
    if where in ("auto", "host"):
        ok, why = host_vcan()
        if ok or where == "host":
            return ok, why
        host_why = why
    else:
        host_why = "VM forced"
    try:
        with tempfile.TemporaryDirectory(prefix="vcan-vm-check-") as cwd:
            r = run_vm("ip -d link show vcan0", timeout=120, stream=False, cwd=cwd)
    except VmError as exc:
        return False, f"{host_why}; no VM either: {exc}"
    m = re.search(r"mtu (\d+)", r.stdout)
    if r.returncode != 0 or " vcan " not in r.stdout or not m or m.group(1) != "72":
        return False, f"{host_why}; the VM booted but vcan0 is not a vcan with mtu 72: {r.stdout.strip()[:200]}"
    return True, f"{host_why}; VM boots ({r.boot_s:.1f} s to the command, {r.wall_s:.1f} s in all), vcan0 up with mtu 72"


class _Parser(argparse.ArgumentParser):
    """Usage errors as one ``vcan-vm: error: ...`` line (exit 2), like every other failure."""

    def error(self, message: str):
        self.exit(EXIT_SETUP, f"{PROG}: error: {message}\n")


def main(argv: list[str] | None = None) -> int:
    p = _Parser(prog=PROG, description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True, metavar="COMMAND", parser_class=_Parser)
    c = sub.add_parser("check", help="can a vcan0 be had here (host or VM)? prints how, or why not")
    r = sub.add_parser("run", help="run a command with vcan0 up (host if it has vcan, else in the VM)")
    for s in (c, r):
        s.add_argument("--where", choices=("auto", "host", "vm"), default="auto",
                       help="host: only the host's vcan; vm: always boot the VM; auto (default): host if possible")
    r.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT_S, metavar="S",
                   help=f"hard limit for the whole run, boot included (default {DEFAULT_TIMEOUT_S:g} s)")
    r.add_argument("--rw", action="append", default=[], metavar="DIR",
                   help="also make DIR writable in the guest (the working directory always is; / is read-only)")
    r.add_argument("--python", default=None, metavar="PATH", help="python whose bin/ goes first on PATH "
                   "(default: the python running this script)")
    r.add_argument("--smp", type=int, default=DEFAULT_SMP, help=f"guest CPUs (default {DEFAULT_SMP})")
    r.add_argument("--env", action="append", default=[], metavar="NAME=VALUE",
                   help="set an environment variable for the command (repeatable; the guest starts from a clean "
                   "environment: PATH, HOME=/tmp/home, TMPDIR=/tmp, LANG, MPLBACKEND=Agg, VCAN_VM=1)")
    r.add_argument("command", nargs=argparse.REMAINDER, metavar="-- CMD ...")
    a = p.parse_args(argv)
    try:
        if a.cmd == "check":
            ok, why = check(a.where)
            print(f"{PROG}: {'ok' if ok else 'no'}: {why}")
            return 0 if ok else 1
        words = a.command[1:] if a.command[:1] == ["--"] else a.command
        if not words:
            p.error("run: no command given (vcan-vm run -- CMD ...)")
        bad = [e for e in a.env if "=" not in e or not e.split("=", 1)[0]]
        if bad:
            p.error(f"--env {bad[0]}: expected NAME=VALUE")
        kw = {"timeout": a.timeout, "python": a.python, "env": dict(e.split("=", 1) for e in a.env)}
        if a.where != "host":
            kw.update(rw=a.rw, smp=a.smp)
        res = run(" ".join(words), where=a.where, **kw)
        return res.returncode
    except VmError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return exc.code
    except KeyboardInterrupt:
        print(f"{PROG}: error: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
