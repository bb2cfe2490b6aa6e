"""Run commands against a real Linux SocketCAN stack inside a throw-away QEMU VM.

Why
---
Some hosts (containers, Firecracker sandboxes, CI runners) run a kernel
without ``AF_CAN``: ``socket(AF_CAN, ...)`` fails with ``EAFNOSUPPORT``
(errno 97), ``vcan`` cannot be created and modules cannot be loaded.  This
harness boots Debian's stock kernel under QEMU, loads ``can``, ``can-raw``,
``can-bcm`` and ``vcan``, creates ``vcan0`` and runs a command there, so the
real kernel CAN code (raw sockets, broadcast manager, receive queues) is what
the tests talk to.

Usage
-----
``python -m hil vcan-vm [--timeout S] [--memory MiB] [--smp N] [--kvm]
[--workdir DIR] [--verbose] -- CMD ...`` (also ``python -m hil.vcan_vm``).
From Python: ``run_in_vm(cmd, timeout_s, workdir, memory_mib, env=None)``
returns a :class:`VmResult`; ``vm_available()`` returns ``(ok, reason)`` for
``pytest.skip``.  A whole pytest subset runs in one boot, e.g.
``run_in_vm(["python", "-m", "pytest", "-m", "socketcan"], ...)``.

How it works
------------
* The guest is Debian's ``linux-image-amd64`` kernel.  The uncompressed
  ``vmlinux`` is extracted once from ``/boot/vmlinuz-*`` (the logic of the
  kernel's ``scripts/extract-vmlinux``) because QEMU boots it (PVH entry)
  about twice as fast as the bzImage under software emulation.
* The initramfs (a newc cpio written by this module) holds ``busybox-static``,
  the kernel modules for virtio-pci, 9p, overlayfs and CAN (with their
  dependencies from ``modules.dep``) and a generated ``/init`` script.
* ``/init`` mounts the host's root filesystem over virtio-9p read-only with a
  tmpfs overlay on top (so the guest runs the host's own Python and venv
  unchanged, and writes outside the workdir are discarded), mounts the working
  tree read-write at the same path, fresh ``/proc``, ``/sys``, ``/dev``,
  ``/tmp`` and ``/run``, brings up ``lo`` and ``vcan0``, then runs CMD as root
  with the host's environment (PATH, VIRTUAL_ENV, ...), ``cwd`` = workdir,
  stdin = ``/dev/null`` and ``SUSP_IN_VCAN_VM=1`` set.
* CMD's stdout and stderr go to the serial console, which is streamed to the
  host's stdout.  A per-run control directory (9p, mounted at
  ``/run/susp-vcan-vm`` in the guest) carries the run script in and CMD's exit
  status out; a marker line with a random nonce on the console is the
  fallback channel.  The guest then powers off.
* Software emulation (TCG, 2 vCPUs) is the default because ``/dev/kvm`` on
  the sandboxes this was written for cannot run a stock kernel.  ``--kvm`` or
  ``SUSP_VCAN_VM_KVM=1`` selects KVM where it works.
* Under TCG, Python in the guest is slow: give receiving sockets a large
  buffer (``SO_RCVBUFFORCE``, 4 MB) or bursts overflow the default queue.
  Interpreter starts dominate a run (measured on an idle 2-core host:
  ``python -c pass`` ~3 s, the controller's imports ~11 s, pytest with its
  plugins tens of seconds; two to three times that while the host is busy),
  so run one pytest process, set ``PYTEST_DISABLE_PLUGIN_AUTOLOAD=1``, blank
  ``COVERAGE_PROCESS_START``/``COVERAGE_PROCESS_CONFIG`` (the host's coverage
  hook would otherwise follow CMD's subprocesses), and fork helpers from an
  initialised process rather than starting fresh interpreters.
* Numba: the guest CPU (``-cpu max``) is not the host's, so a kernel cache
  compiled on the host only matches when both sides use
  ``NUMBA_CPU_NAME=generic`` (numba then also drops the host's feature flags);
  ``NUMBA_DEBUG_CACHE=1`` shows the hits (``data loaded from``).

Cache
-----
Built artifacts live in ``$SUSP_VCAN_VM_CACHE`` or
``${XDG_CACHE_HOME:-~/.cache}/susp-vcan-vm/<kernel-version>-<hash>/``
(``vmlinux``, ``initramfs.cpio``); the hash covers the init script, the module
list, the kernel image and busybox, so any change rebuilds.  Delete the
directory to force a rebuild.

Exit statuses
-------------
CMD's own exit status is returned unchanged, except:

* ``124``: the timeout expired (boot + CMD); the VM is killed.
* ``125``: the VM could not be built or started, or the guest setup failed
  (missing packages, mount failure, no exit status came back).

``VmResult.status`` (``"ok"``, ``"timeout"``, ``"vm-error"``) tells these
apart from a CMD that itself exits 124/125.

Requirements (Debian)
---------------------
``apt-get update && apt-get install -y qemu-system-x86 linux-image-amd64
busybox-static`` (``can-utils`` optional, for ``candump``/``cansend``).
``linux-image-amd64`` only provides the guest kernel; the host keeps running
its own.

Hosts with a real vcan
----------------------
Where the host kernel has CAN, no VM is needed::

    sudo modprobe vcan
    sudo ip link add dev vcan0 type vcan
    sudo ip link set up vcan0

and ``native_vcan_available()`` is true; the same tests then run directly.
"""

from __future__ import annotations

import argparse
import bz2
import dataclasses
import hashlib
import lzma
import os
import re
import secrets
import selectors
import shlex
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import zlib
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

EXIT_TIMEOUT = 124
EXIT_VM_ERROR = 125

IN_VM_ENV = "SUSP_IN_VCAN_VM"
CACHE_ENV = "SUSP_VCAN_VM_CACHE"
KVM_ENV = "SUSP_VCAN_VM_KVM"
GUEST_CTL_DIR = "/run/susp-vcan-vm"
QEMU_BINARY = "qemu-system-x86_64"

DEFAULT_MEMORY_MIB = 512
DEFAULT_SMP = 2
DEFAULT_TIMEOUT_S = 300.0

# Module names as in modules.dep (dependencies are added automatically).
GUEST_MODULES = ("virtio_pci", "9pnet_virtio", "9p", "overlay", "can", "can-raw", "can-bcm", "vcan")

# Bump when the layout of the generated initramfs changes in a way the hashed
# inputs do not capture.
_ARTIFACT_FORMAT = "3"

_BEGIN_TAG = b"@@SUSP_VCAN_VM_BEGIN "
_EXIT_TAG = b"@@SUSP_VCAN_VM_EXIT "
_MARKER_RE = re.compile(rb"@@SUSP_VCAN_VM_EXIT ([0-9a-f]+) (\d+)@@")

# Host variables that describe the host process, not the environment CMD needs.
_ENV_DROP = frozenset({"PWD", "OLDPWD", "SHLVL", "_", "PYTEST_CURRENT_TEST", "TERM_SESSION_ID"})
_ENV_NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")

# Kernel command line: quiet console, no reboot loop, skip probes that only
# cost time under emulation.
_KERNEL_CMDLINE = (
    "console=ttyS0 quiet loglevel=1 panic=-1 rdinit=/init "
    "mitigations=off i8042.noaux i8042.nokbd i8042.nopnp 8250.nr_uarts=1 "
    "random.trust_cpu=on"
)

# Debian package -> what it provides here.
PACKAGE_HINTS = {
    "qemu-system-x86": f"{QEMU_BINARY} (the emulator)",
    "linux-image-amd64": "a guest kernel with can/can-raw/can-bcm/vcan modules",
    "busybox-static": "a statically linked /bin/busybox for the initramfs",
    "can-utils": "candump/cansend inside the guest (optional)",
}
REQUIRED_PACKAGES = ("qemu-system-x86", "linux-image-amd64", "busybox-static")
OPTIONAL_PACKAGES = ("can-utils",)


# --------------------------------------------------------------------------
# Host requirements
# --------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class GuestKernel:
    version: str
    image: Path
    modules_dir: Path


def elf_is_static(header: bytes) -> bool:
    """True when ``header`` (the start of an ELF64 LE file) has no PT_INTERP.

    A dynamically linked busybox would need the host's libc inside the
    initramfs, before the host root is mounted.
    """
    if len(header) < 64 or header[:4] != b"\x7fELF" or header[4] != 2 or header[5] != 1:
        return False
    phoff = int.from_bytes(header[0x20:0x28], "little")
    phentsize = int.from_bytes(header[0x36:0x38], "little")
    phnum = int.from_bytes(header[0x38:0x3A], "little")
    pt_interp = 3
    for index in range(phnum):
        start = phoff + index * phentsize
        if start + 4 > len(header):
            return False
        if int.from_bytes(header[start : start + 4], "little") == pt_interp:
            return False
    return True


def find_static_busybox(candidates: Iterable[str] = ("/bin/busybox", "/usr/bin/busybox")) -> Path | None:
    for candidate in candidates:
        path = Path(candidate)
        try:
            with path.open("rb") as handle:
                header = handle.read(4096)
        except OSError:
            continue
        if elf_is_static(header):
            return path
    return None


def _version_key(version: str) -> list[tuple[int, str]]:
    return [(int(part), "") if part.isdigit() else (-1, part) for part in re.split(r"[.\-+~]", version)]


def find_guest_kernel(boot_dir: str = "/boot", modules_root: str = "/lib/modules") -> GuestKernel | None:
    """Newest installed kernel image whose module tree has everything the guest loads."""
    found = []
    for image in Path(boot_dir).glob("vmlinuz-*"):
        version = image.name[len("vmlinuz-") :]
        modules_dir = Path(modules_root) / version
        dep_file = modules_dir / "modules.dep"
        if not dep_file.is_file():
            continue
        try:
            resolve_module_order(dep_file.read_text(), GUEST_MODULES)
        except KeyError:
            continue
        found.append(GuestKernel(version, image, modules_dir))
    if not found:
        return None
    return max(found, key=lambda kernel: _version_key(kernel.version))


def missing_packages(
    qemu: str | None, kernel: GuestKernel | None, busybox: Path | None, candump: str | None
) -> tuple[list[str], list[str]]:
    """(missing required, missing optional) Debian package names from probe results."""
    required = []
    if qemu is None:
        required.append("qemu-system-x86")
    if kernel is None:
        required.append("linux-image-amd64")
    if busybox is None:
        required.append("busybox-static")
    optional = [] if candump is not None else ["can-utils"]
    return required, optional


def install_hint(packages: Sequence[str], as_root: bool) -> str:
    prefix = "" if as_root else "sudo "
    names = " ".join(packages)
    return f"{prefix}apt-get update && {prefix}apt-get install -y {names}"


def _probe_host() -> tuple[str | None, GuestKernel | None, Path | None, str | None]:
    return (
        shutil.which(QEMU_BINARY),
        find_guest_kernel(),
        find_static_busybox(),
        shutil.which("candump"),
    )


def vm_available() -> tuple[bool, str]:
    """Whether ``run_in_vm`` can work on this host, and if not why (for pytest skips)."""
    if os.environ.get(IN_VM_ENV) == "1":
        return False, "already inside the vcan VM (nested emulation would be far too slow)"
    if sys.platform != "linux":
        return False, f"the vcan VM harness needs a Linux host (this is {sys.platform})"
    qemu, kernel, busybox, candump = _probe_host()
    required, _ = missing_packages(qemu, kernel, busybox, candump)
    if required:
        what = "; ".join(f"{name}: {PACKAGE_HINTS[name]}" for name in required)
        return False, f"missing {what}. Install: {install_hint(required, os.geteuid() == 0)}"
    return True, f"kernel {kernel.version}, {qemu}, {busybox}"


def native_vcan_available(channel: str = "vcan0") -> bool:
    """True when this host's own kernel offers a CAN raw socket bound to ``channel``."""
    if not hasattr(socket, "AF_CAN"):
        return False
    try:
        with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as probe:
            probe.bind((channel,))
    except OSError:
        return False
    return True


# --------------------------------------------------------------------------
# Kernel modules and initramfs
# --------------------------------------------------------------------------


def _module_name(relative_path: str) -> str:
    return Path(relative_path).name.split(".ko")[0].replace("-", "_")


def resolve_module_order(modules_dep: str, wanted: Iterable[str]) -> list[str]:
    """Paths (relative to the module tree) of ``wanted`` and their dependencies,
    in an order where every module comes after all modules it depends on.

    Raises KeyError for a module the tree does not have.
    """
    dependencies: dict[str, list[str]] = {}
    path_of: dict[str, str] = {}
    for line in modules_dep.splitlines():
        if ":" not in line:
            continue
        module, _, deps = line.partition(":")
        name = _module_name(module.strip())
        path_of[name] = module.strip()
        dependencies[name] = [_module_name(dep) for dep in deps.split()]

    ordered: list[str] = []
    visiting: set[str] = set()

    def visit(name: str) -> None:
        if path_of[name] in ordered:
            return
        if name in visiting:
            raise ValueError(f"dependency cycle through {name}")
        visiting.add(name)
        for dep in dependencies[name]:
            visit(dep)
        visiting.discard(name)
        ordered.append(path_of[name])

    for module in wanted:
        visit(module.replace("-", "_"))
    return ordered


def render_init_script(module_files: Sequence[str]) -> str:
    """The initramfs ``/init`` (busybox sh). ``module_files`` are basenames under /lib/modules, in load order."""
    insmods = "\n".join(f"insmod /lib/modules/{name} || fail 'insmod {name}'" for name in module_files)
    return f"""#!/bin/busybox sh
# Generated by hil/vcan_vm.py: boot-time setup of the SocketCAN test VM.
/bin/busybox --install -s /bin
export PATH=/bin
CTL=/ctl

fail() {{
    echo "vcan-vm: guest setup failed: $*"
    [ -w "$CTL" ] && echo {EXIT_VM_ERROR} > "$CTL/status"
    sync
    poweroff -f
}}

mount -t proc proc /proc
mount -t sysfs sysfs /sys
mount -t devtmpfs devtmpfs /dev
{insmods}

mount9p() {{
    # The virtio transport appears once the PCI probe has finished.
    tries=0
    until mount -t 9p -o "trans=virtio,version=9p2000.L,msize=512000,$3" "$1" "$2" 2>/dev/null; do
        tries=$((tries + 1))
        [ $tries -ge 50 ] && return 1
        sleep 0.1
    done
}}

mkdir -p /ctl /lower /rw /newroot
mount9p ctl /ctl "cache=none" || fail "mount control share"
. /ctl/config.sh

mount9p hostroot /lower "ro,cache=loose" || fail "mount host root"
mount -t tmpfs -o mode=0755 tmpfs /rw || fail "mount overlay tmpfs"
mkdir -p /rw/upper /rw/work
mount -t overlay overlay -o lowerdir=/lower,upperdir=/rw/upper,workdir=/rw/work /newroot || fail "mount overlay"

R=/newroot
for dir in proc sys dev tmp run; do mkdir -p "$R/$dir"; done
mount -t proc proc "$R/proc"
mount -t sysfs sysfs "$R/sys"
mount -t devtmpfs devtmpfs "$R/dev"
mkdir -p "$R/dev/pts" "$R/dev/shm"
mount -t devpts devpts "$R/dev/pts"
mount -t tmpfs -o mode=1777 tmpfs "$R/dev/shm"
mount -t tmpfs -o mode=1777 tmpfs "$R/tmp"
mount -t tmpfs -o mode=0755 tmpfs "$R/run"
mkdir -p "$R{GUEST_CTL_DIR}"
mount -o bind /ctl "$R{GUEST_CTL_DIR}" || fail "bind control share"
mkdir -p "$R$VM_WORKDIR"
mount9p work "$R$VM_WORKDIR" "cache=none" || fail "mount workdir $VM_WORKDIR"

ip link set up dev lo
# busybox ip does not know the vcan link type; the host's iproute2 does.
ip link add dev vcan0 type vcan 2>/dev/null || chroot "$R" /bin/sh -c 'PATH=/usr/sbin:/usr/bin:/sbin:/bin; ip link add dev vcan0 type vcan' || fail "create vcan0"
ip link set up dev vcan0 || fail "set vcan0 up"

# Raw console: CMD's bytes reach the host unchanged (no CR insertion, no echo).
stty -opost -echo 2>/dev/null
printf '\\n@@SUSP_VCAN_VM_BEGIN %s@@\\n' "$VM_NONCE"
if [ "$VM_TTY" = 1 ]; then
    env -i /bin/chroot "$R" /bin/sh {GUEST_CTL_DIR}/cmd.sh </dev/null 2>&1
    rc=$?
else
    # Not a tty on the host side either: give CMD a pipe so it behaves as it would there.
    set -o pipefail
    env -i /bin/chroot "$R" /bin/sh {GUEST_CTL_DIR}/cmd.sh </dev/null 2>&1 | cat
    rc=$?
fi
echo "$rc" > "$CTL/status"
sync
printf '\\n@@SUSP_VCAN_VM_EXIT %s %s@@\\n' "$VM_NONCE" "$rc"
poweroff -f
"""


def render_config_script(workdir: str, nonce: str, tty: bool) -> str:
    """Per-run values for ``/init`` (sourced by busybox sh)."""
    return (
        f"VM_WORKDIR={shlex.quote(workdir)}\n"
        f"VM_NONCE={shlex.quote(nonce)}\n"
        f"VM_TTY={1 if tty else 0}\n"
    )


def guest_environment(host_env: Mapping[str, str], extra: Mapping[str, str] | None) -> dict[str, str]:
    """Environment for CMD: the host's (minus per-process noise), ``extra`` on top, marker set."""
    env = {name: value for name, value in host_env.items() if name not in _ENV_DROP and _ENV_NAME_RE.match(name)}
    if extra:
        env.update(extra)
    env[IN_VM_ENV] = "1"
    return env


def render_run_script(cmd: Sequence[str], env: Mapping[str, str], workdir: str) -> str:
    """Shell script that runs ``cmd`` in ``workdir`` with exactly ``env`` (executed by the host's /bin/sh)."""
    if not cmd:
        raise ValueError("empty command")
    lines = ["# Generated by hil/vcan_vm.py; /init starts it with an empty environment."]
    for name, value in sorted(env.items()):
        if not _ENV_NAME_RE.match(name):
            raise ValueError(f"invalid environment variable name {name!r}")
        lines.append(f"export {name}={shlex.quote(value)}")
    lines.append(f"cd {shlex.quote(workdir)} || exit {EXIT_VM_ERROR}")
    lines.append("exec " + " ".join(shlex.quote(arg) for arg in cmd))
    return "\n".join(lines) + "\n"


def cpio_newc(entries: Iterable[tuple[str, int, bytes, tuple[int, int]]]) -> bytes:
    """A newc ("070701") cpio archive of ``(name, mode, data, (rdev_major, rdev_minor))`` entries."""
    out = bytearray()

    def add(name: str, mode: int, data: bytes, rdev: tuple[int, int], inode: int) -> None:
        encoded = name.encode() + b"\0"
        fields = (inode, mode, 0, 0, 1, 0, len(data), 0, 0, rdev[0], rdev[1], len(encoded), 0)
        out.extend(b"070701" + b"".join(b"%08X" % value for value in fields))
        out.extend(encoded)
        out.extend(b"\0" * (-len(out) % 4))
        out.extend(data)
        out.extend(b"\0" * (-len(out) % 4))

    inode = 1
    for name, mode, data, rdev in entries:
        add(name, mode, data, rdev, inode)
        inode += 1
    add("TRAILER!!!", 0, b"", (0, 0), 0)
    return bytes(out)


def build_initramfs(kernel: GuestKernel, busybox: Path) -> bytes:
    dep_text = (kernel.modules_dir / "modules.dep").read_text()
    module_paths = resolve_module_order(dep_text, GUEST_MODULES)
    module_files = [Path(path).name for path in module_paths]
    directory, regular, char_device = 0o040755, 0o100755, 0o020600
    entries: list[tuple[str, int, bytes, tuple[int, int]]] = [
        (name, directory, b"", (0, 0)) for name in ("bin", "dev", "proc", "sys", "lib", "lib/modules")
    ]
    # The kernel opens /dev/console for init before devtmpfs is mounted.
    entries.append(("dev/console", char_device, b"", (5, 1)))
    entries.append(("bin/busybox", regular, busybox.read_bytes(), (0, 0)))
    entries.append(("init", regular, render_init_script(module_files).encode(), (0, 0)))
    for path, name in zip(module_paths, module_files):
        entries.append((f"lib/modules/{name}", 0o100644, (kernel.modules_dir / path).read_bytes(), (0, 0)))
    return cpio_newc(entries)


def _decompress_xz(data: bytes) -> bytes:
    return lzma.LZMADecompressor(format=lzma.FORMAT_XZ).decompress(data)


def _decompress_lzma(data: bytes) -> bytes:
    return lzma.LZMADecompressor(format=lzma.FORMAT_ALONE).decompress(data)


def _decompress_gzip(data: bytes) -> bytes:
    return zlib.decompressobj(wbits=31).decompress(data)


def _decompress_bzip2(data: bytes) -> bytes:
    return bz2.BZ2Decompressor().decompress(data)


def extract_vmlinux(bzimage: bytes) -> bytes:
    """The uncompressed ELF kernel inside a bzImage (like ``scripts/extract-vmlinux``).

    Tries every occurrence of each known compression magic and keeps the first
    that decompresses to an ELF file; trailing data after the stream is ignored.
    """
    decoders = (
        (b"\xfd7zXZ\x00", _decompress_xz),
        (b"\x1f\x8b\x08", _decompress_gzip),
        (b"BZh", _decompress_bzip2),
        (b"\x5d\x00\x00\x00", _decompress_lzma),
    )
    for magic, decode in decoders:
        start = bzimage.find(magic)
        while start != -1:
            try:
                payload = decode(bzimage[start:])
            except (lzma.LZMAError, zlib.error, OSError, EOFError, ValueError):  # not a stream start
                payload = b""
            if payload[:4] == b"\x7fELF":
                return payload
            start = bzimage.find(magic, start + 1)
    raise ValueError("no supported compressed ELF payload found in kernel image (zstd/lz4/lzo images are not handled)")


def cache_root() -> Path:
    explicit = os.environ.get(CACHE_ENV)
    if explicit:
        return Path(explicit)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "susp-vcan-vm"


@dataclasses.dataclass(frozen=True)
class VmArtifacts:
    kernel: Path
    initramfs: Path
    build_s: float  # 0.0 when both came from the cache


def artifact_key(kernel: GuestKernel, busybox: Path) -> str:
    digest = hashlib.sha256()
    digest.update(_ARTIFACT_FORMAT.encode())
    digest.update(render_init_script(list(GUEST_MODULES)).encode())
    for path in (kernel.image, kernel.modules_dir / "modules.dep", busybox):
        stat = path.stat()
        digest.update(f"{path}:{stat.st_size}:{stat.st_mtime_ns}".encode())
    return f"{kernel.version}-{digest.hexdigest()[:16]}"


def _write_atomically(path: Path, data: bytes) -> None:
    handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".")
    try:
        with os.fdopen(handle, "wb") as stream:
            stream.write(data)
        os.chmod(temporary, 0o644)
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def ensure_artifacts(kernel: GuestKernel, busybox: Path, root: Path | None = None) -> VmArtifacts:
    """Build (once) and return the cached uncompressed kernel and initramfs."""
    directory = (root or cache_root()) / artifact_key(kernel, busybox)
    directory.mkdir(parents=True, exist_ok=True)
    vmlinux, initramfs = directory / "vmlinux", directory / "initramfs.cpio"
    started = time.monotonic()
    built = False
    if not vmlinux.is_file():
        _write_atomically(vmlinux, extract_vmlinux(kernel.image.read_bytes()))
        built = True
    if not initramfs.is_file():
        _write_atomically(initramfs, build_initramfs(kernel, busybox))
        built = True
    return VmArtifacts(vmlinux, initramfs, time.monotonic() - started if built else 0.0)


# --------------------------------------------------------------------------
# Console demultiplexing
# --------------------------------------------------------------------------


class ConsoleDemux:
    """Splits the serial console into boot log, CMD output and exit marker.

    Fed arbitrary chunks; ``feed`` returns the CMD output bytes that are safe
    to show now (a possible partial marker at the end is held back).  The
    newline the guest prints before the exit marker is not part of the output.
    """

    def __init__(self, nonce: str) -> None:
        self._begin = _BEGIN_TAG + nonce.encode() + b"@@\n"
        self._end = b"\n" + _EXIT_TAG + nonce.encode() + b" "
        self.boot_log = bytearray()
        self.output = bytearray()
        self.started = False
        self.finished = False
        self.exit_status: int | None = None
        self._pending = bytearray()

    def feed(self, chunk: bytes) -> bytes:
        if self.finished:
            return b""
        self._pending.extend(chunk)
        if not self.started:
            index = self._pending.find(self._begin)
            if index < 0:
                keep = len(self._begin) - 1
                self.boot_log.extend(self._pending[: max(0, len(self._pending) - keep)])
                del self._pending[: max(0, len(self._pending) - keep)]
                return b""
            self.boot_log.extend(self._pending[:index])
            del self._pending[: index + len(self._begin)]
            self.started = True
        search_from = 0
        while True:
            index = self._pending.find(self._end, search_from)
            if index < 0:
                break
            tail = bytes(self._pending[index + len(self._end) :])
            match = re.match(rb"(\d+)@@", tail)
            if match is not None:
                self.exit_status = int(match.group(1))
                emit = bytes(self._pending[:index])
                self.output.extend(emit)
                self._pending.clear()
                self.finished = True
                return emit
            if re.fullmatch(rb"\d*@?", tail):  # may still become the marker: hold it back
                emit = bytes(self._pending[:index])
                del self._pending[:index]
                self.output.extend(emit)
                return emit
            search_from = index + 1  # same prefix but malformed: it is CMD output
        safe = max(0, len(self._pending) - (len(self._end) - 1))
        emit = bytes(self._pending[:safe])
        del self._pending[:safe]
        self.output.extend(emit)
        return emit

    def flush(self) -> bytes:
        """End of console: whatever is still held back belongs to the output (or boot log)."""
        rest = bytes(self._pending)
        self._pending.clear()
        if not self.started:
            self.boot_log.extend(rest)
            return b""
        if not self.finished:
            self.output.extend(rest)
            return rest
        return b""


def parse_exit_marker(console: bytes, nonce: str) -> int | None:
    """Exit status from the last marker carrying ``nonce`` (markers with other nonces are CMD output)."""
    status = None
    for match in _MARKER_RE.finditer(console):
        if match.group(1).decode() == nonce:
            status = int(match.group(2))
    return status


def read_status_file(path: Path) -> int | None:
    try:
        text = path.read_text().strip()
    except OSError:
        return None
    return int(text) if text.isdigit() else None


# --------------------------------------------------------------------------
# Running the VM
# --------------------------------------------------------------------------


@dataclasses.dataclass
class VmResult:
    returncode: int
    output: str  # CMD's stdout+stderr as seen on the console
    boot_s: float | None  # start of QEMU until CMD started; None if it never did
    total_s: float  # start of QEMU until QEMU exited (excludes artifact build)
    build_s: float  # kernel/initramfs build time, 0.0 when cached
    status: str  # "ok", "timeout" or "vm-error"
    console: str  # full serial console, boot messages included
    detail: str = ""  # why the run failed, for status != "ok"


def kvm_requested(flag: bool | None) -> bool:
    if flag is not None:
        return flag
    return os.environ.get(KVM_ENV, "").lower() in {"1", "true", "yes", "on"}


def qemu_command(
    qemu: str,
    artifacts: VmArtifacts,
    workdir: str,
    control_dir: str,
    memory_mib: int,
    smp: int,
    kvm: bool,
) -> list[str]:
    def share(tag: str, path: str, readonly: bool) -> list[str]:
        options = f"local,id={tag},path={path},security_model=none,multidevs=remap"
        if readonly:
            options += ",readonly=on"
        return ["-fsdev", options, "-device", f"virtio-9p-pci,fsdev={tag},mount_tag={tag}"]

    accel = ["-accel", "kvm", "-cpu", "host"] if kvm else ["-accel", "tcg,thread=multi", "-cpu", "max"]
    return [
        qemu,
        "-nodefaults",
        "-no-user-config",
        "-no-reboot",
        "-display",
        "none",
        "-serial",
        "stdio",
        "-m",
        str(memory_mib),
        "-smp",
        str(smp),
        *accel,
        "-kernel",
        str(artifacts.kernel),
        "-initrd",
        str(artifacts.initramfs),
        "-append",
        _KERNEL_CMDLINE,
        *share("ctl", control_dir, readonly=False),
        *share("hostroot", "/", readonly=True),
        *share("work", workdir, readonly=False),
    ]


def _vm_error(detail: str, build_s: float = 0.0, console: str = "") -> VmResult:
    return VmResult(EXIT_VM_ERROR, "", None, 0.0, build_s, "vm-error", console, detail)


def run_in_vm(
    cmd: Sequence[str],
    timeout_s: float = DEFAULT_TIMEOUT_S,
    workdir: str | os.PathLike[str] | None = None,
    memory_mib: int = DEFAULT_MEMORY_MIB,
    env: Mapping[str, str] | None = None,
    *,
    smp: int = DEFAULT_SMP,
    kvm: bool | None = None,
    stream: bool = False,
    tty: bool | None = None,
) -> VmResult:
    """Boot the VM, run ``cmd`` in ``workdir`` (default: cwd) and power off.

    ``env`` adds to / overrides the host environment passed to ``cmd``.
    ``stream=True`` copies CMD's output to this process's stdout as it
    arrives.  ``tty`` says whether CMD's output is a terminal in the guest
    (default: whether ``stream`` is on and our stdout is one).  ``timeout_s``
    covers boot and ``cmd``.
    """
    available, reason = vm_available()
    if not available:
        return _vm_error(reason)
    qemu, kernel, busybox, _ = _probe_host()
    assert qemu is not None and kernel is not None and busybox is not None
    workdir_path = Path(workdir if workdir is not None else os.getcwd()).resolve()
    if not workdir_path.is_dir():
        return _vm_error(f"workdir {workdir_path} is not a directory")
    try:
        artifacts = ensure_artifacts(kernel, busybox)
    except (OSError, ValueError, KeyError) as error:
        return _vm_error(f"could not build the VM kernel/initramfs: {error}")
    if tty is None:
        tty = stream and sys.stdout.isatty()

    nonce = secrets.token_hex(8)
    with tempfile.TemporaryDirectory(prefix="susp-vcan-vm-") as control_dir:
        control = Path(control_dir)
        (control / "config.sh").write_text(render_config_script(str(workdir_path), nonce, tty))
        (control / "cmd.sh").write_text(
            render_run_script(cmd, guest_environment(os.environ, env), str(workdir_path))
        )
        argv = qemu_command(qemu, artifacts, str(workdir_path), control_dir, memory_mib, smp, kvm_requested(kvm))
        return _supervise(argv, control, nonce, timeout_s, stream, artifacts.build_s)


def _supervise(argv: list[str], control: Path, nonce: str, timeout_s: float, stream: bool, build_s: float) -> VmResult:
    demux = ConsoleDemux(nonce)
    console = bytearray()
    stderr_path = control / "qemu.stderr"
    started = time.monotonic()
    deadline = started + timeout_s
    boot_s: float | None = None
    timed_out = False
    out = sys.stdout.buffer if stream else None
    try:
        with stderr_path.open("wb") as stderr_file:
            process = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=stderr_file)
    except OSError as error:
        return _vm_error(f"could not start {argv[0]}: {error}", build_s)
    assert process.stdout is not None
    os.set_blocking(process.stdout.fileno(), False)
    selector = selectors.DefaultSelector()
    selector.register(process.stdout, selectors.EVENT_READ)
    try:
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                timed_out = True
                break
            if not selector.select(timeout=min(remaining, 1.0)):
                continue
            chunk = process.stdout.read(65536)
            if not chunk:
                break
            console.extend(chunk)
            shown = demux.feed(chunk)
            if demux.started and boot_s is None:
                boot_s = time.monotonic() - started
            if out is not None and shown:
                out.write(shown)
                out.flush()
        if out is not None:
            rest = demux.flush()
            if rest:
                out.write(rest)
                out.flush()
        else:
            demux.flush()
    finally:
        selector.close()
        if timed_out or process.poll() is None:
            _stop(process, grace_s=0.0 if timed_out else 5.0)
        process.stdout.close()
    total_s = time.monotonic() - started
    console_text = console.decode(errors="replace")
    output = bytes(demux.output).decode(errors="replace")
    if timed_out:
        return VmResult(EXIT_TIMEOUT, output, boot_s, total_s, build_s, "timeout", console_text,
                        f"timed out after {timeout_s:g} s ({'in CMD' if demux.started else 'during boot'})")
    status = read_status_file(control / "status")
    if status is None:
        status = demux.exit_status if demux.exit_status is not None else parse_exit_marker(bytes(console), nonce)
    if status is None or not demux.started:
        stderr_text = stderr_path.read_text(errors="replace").strip()
        detail = "the VM exited without reporting an exit status"
        if stderr_text:
            detail += f"; qemu: {stderr_text}"
        tail = console_text[-2000:].strip()
        if tail:
            detail += f"\n--- console tail ---\n{tail}"
        return VmResult(EXIT_VM_ERROR, output, boot_s, total_s, build_s, "vm-error", console_text, detail)
    return VmResult(status, output, boot_s, total_s, build_s, "ok", console_text)


def _stop(process: subprocess.Popen[bytes], grace_s: float) -> None:
    if grace_s > 0:
        try:
            process.wait(timeout=grace_s)
            return
        except subprocess.TimeoutExpired:
            pass
    process.kill()
    process.wait()


# --------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m hil vcan-vm",
        description="Run CMD inside a QEMU VM with a real Linux SocketCAN stack and vcan0 up. "
        f"Exit status: CMD's, {EXIT_TIMEOUT} on timeout, {EXIT_VM_ERROR} if the VM could not run.",
    )
    parser.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT_S, help="seconds for boot + CMD (default %(default)s)")
    parser.add_argument("--memory", type=int, default=DEFAULT_MEMORY_MIB, help="guest RAM in MiB (default %(default)s, minimum 128)")
    parser.add_argument("--smp", type=int, default=DEFAULT_SMP, help="guest vCPUs (default %(default)s)")
    parser.add_argument("--kvm", action="store_true", default=None, help=f"use KVM instead of TCG (or set {KVM_ENV}=1)")
    parser.add_argument("--workdir", default=None, help="directory shared read-write at the same path and used as cwd (default: current directory)")
    parser.add_argument("--verbose", action="store_true", help="print the boot console and timings to stderr")
    parser.add_argument("--check", action="store_true", help="only report whether the VM can run here")
    parser.add_argument("cmd", nargs=argparse.REMAINDER, help="-- CMD [ARGS...]")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(list(sys.argv[1:] if argv is None else argv))
    available, reason = vm_available()
    if args.check:
        print(("available: " if available else "unavailable: ") + reason)
        _, _, _, candump = _probe_host()
        if candump is None:
            print(f"optional: can-utils not installed ({install_hint(['can-utils'], os.geteuid() == 0)})")
        return 0 if available else EXIT_VM_ERROR
    command = args.cmd[1:] if args.cmd[:1] == ["--"] else args.cmd
    if not command:
        print("vcan-vm: no command given (usage: python -m hil vcan-vm [options] -- CMD ...)", file=sys.stderr)
        return 2
    if args.memory < 128:
        print("vcan-vm: --memory below 128 MiB does not boot", file=sys.stderr)
        return 2
    if not available:
        print(f"vcan-vm: {reason}", file=sys.stderr)
        return EXIT_VM_ERROR
    result = run_in_vm(command, args.timeout, args.workdir, args.memory, smp=args.smp, kvm=args.kvm, stream=True)
    if args.verbose:
        sys.stderr.write(result.console if result.status != "ok" else "")
        boot = f"{result.boot_s:.2f} s" if result.boot_s is not None else "n/a"
        print(f"vcan-vm: build {result.build_s:.2f} s, boot {boot}, total {result.total_s:.2f} s, "
              f"status {result.status}, exit {result.returncode}", file=sys.stderr)
    if result.status != "ok":
        print(f"vcan-vm: {result.detail}", file=sys.stderr)
    return result.returncode


if __name__ == "__main__":
    sys.exit(main())
