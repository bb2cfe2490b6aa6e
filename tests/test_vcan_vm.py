"""Tests of the vcan VM harness (hil/vcan_vm.py).

The pure parts (module ordering, generated scripts, cpio writer, kernel
extraction, console demultiplexing, package checks) run everywhere without a
VM.  ``test_socketcan_stack_in_vm`` boots the VM once and exercises the real
kernel CAN stack through python-can; it is skipped with the reason when the
host lacks qemu / the Debian kernel / busybox-static.
"""

from __future__ import annotations

import json
import lzma
import os
import random
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from hil import vcan_vm

REPO_ROOT = Path(__file__).resolve().parents[1]


# --------------------------------------------------------------------------
# Pure parts
# --------------------------------------------------------------------------

SAMPLE_MODULES_DEP = """\
kernel/drivers/virtio/virtio_ring.ko:
kernel/drivers/virtio/virtio.ko: kernel/drivers/virtio/virtio_ring.ko
kernel/drivers/virtio/virtio_pci_modern_dev.ko:
kernel/drivers/virtio/virtio_pci.ko: kernel/drivers/virtio/virtio_pci_modern_dev.ko kernel/drivers/virtio/virtio.ko kernel/drivers/virtio/virtio_ring.ko
kernel/net/9p/9pnet.ko:
kernel/net/9p/9pnet_virtio.ko: kernel/net/9p/9pnet.ko kernel/drivers/virtio/virtio.ko kernel/drivers/virtio/virtio_ring.ko
kernel/fs/netfs/netfs.ko:
kernel/fs/fscache/fscache.ko: kernel/fs/netfs/netfs.ko
kernel/fs/9p/9p.ko: kernel/net/9p/9pnet.ko kernel/fs/fscache/fscache.ko kernel/fs/netfs/netfs.ko
kernel/fs/overlayfs/overlay.ko:
kernel/net/can/can.ko:
kernel/net/can/can-raw.ko: kernel/net/can/can.ko
kernel/net/can/can-bcm.ko: kernel/net/can/can.ko
kernel/drivers/net/can/dev/can-dev.ko:
kernel/drivers/net/can/vcan.ko: kernel/drivers/net/can/dev/can-dev.ko
kernel/drivers/net/can/slcan/slcan.ko: kernel/drivers/net/can/dev/can-dev.ko
"""


def _dependency_map(modules_dep: str) -> dict[str, list[str]]:
    mapping = {}
    for line in modules_dep.splitlines():
        module, _, deps = line.partition(":")
        mapping[module.strip()] = deps.split()
    return mapping


def test_module_order_puts_every_dependency_first_and_loads_nothing_extra():
    order = vcan_vm.resolve_module_order(SAMPLE_MODULES_DEP, vcan_vm.GUEST_MODULES)
    deps = _dependency_map(SAMPLE_MODULES_DEP)
    assert len(order) == len(set(order))
    for position, module in enumerate(order):
        for dep in deps[module]:
            assert order.index(dep) < position, (dep, module)
    wanted_closure = set()
    for module in deps:
        if vcan_vm._module_name(module) in {name.replace("-", "_") for name in vcan_vm.GUEST_MODULES}:
            wanted_closure |= {module, *deps[module]}
    assert set(order) == wanted_closure
    assert not any("slcan" in module for module in order)


def test_module_order_rejects_a_module_the_kernel_lacks():
    without_vcan = "\n".join(line for line in SAMPLE_MODULES_DEP.splitlines() if "/vcan.ko" not in line)
    with pytest.raises(KeyError):
        vcan_vm.resolve_module_order(without_vcan, vcan_vm.GUEST_MODULES)


def test_init_script_loads_modules_in_order_and_parses():
    module_files = ["virtio_ring.ko", "virtio.ko", "can.ko", "can-raw.ko", "vcan.ko"]
    script = vcan_vm.render_init_script(module_files)
    positions = [script.index(f"insmod /lib/modules/{name} ") for name in module_files]
    assert positions == sorted(positions)
    assert script.startswith("#!/bin/busybox sh\n")
    # Everything that must exist before CMD runs is set up before the begin marker.
    begin = script.index("SUSP_VCAN_VM_BEGIN")
    for step in ("mount9p hostroot", "mount -t overlay", 'mount9p work "$R$VM_WORKDIR"', "type vcan", "set up dev vcan0"):
        assert script.index(step) < begin, step
    assert script.index('echo "$rc" > "$CTL/status"') < script.index("SUSP_VCAN_VM_EXIT") < script.rindex("poweroff -f")
    busybox = vcan_vm.find_static_busybox()
    shell = [str(busybox), "sh"] if busybox else ["/bin/sh"]
    with tempfile.NamedTemporaryFile("w", suffix=".sh") as handle:
        handle.write(script)
        handle.flush()
        parsed = subprocess.run([*shell, "-n", handle.name], capture_output=True, text=True)
    assert parsed.returncode == 0, parsed.stderr


def test_run_script_reproduces_argv_environment_and_cwd_exactly(tmp_path):
    argv = ["a b", "$HOME", "it's", "*", "", "tab\there", "new\nline"]
    env = {"PLAIN": "x", "SPACES": "x y $z `q`", "QUOTE": "'\"", vcan_vm.IN_VM_ENV: "1", "PATH": os.environ["PATH"]}
    probe = "import json, os, sys; print(json.dumps([sys.argv[1:], os.getcwd(), dict(os.environ)]))"
    script = vcan_vm.render_run_script([sys.executable, "-c", probe, *argv], env, str(tmp_path))
    script_file = tmp_path / "cmd.sh"
    script_file.write_text(script)
    completed = subprocess.run(
        ["env", "-i", "HOST_ONLY=leak", "/bin/sh", str(script_file)], capture_output=True, text=True, check=True
    )
    seen_argv, seen_cwd, seen_env = json.loads(completed.stdout)
    assert seen_argv == argv
    assert Path(seen_cwd) == tmp_path
    for name, value in env.items():
        assert seen_env[name] == value
    # /init starts the script with an empty environment; what the host shell
    # had beyond ``env`` must not be invented by the script itself.
    assert set(seen_env) - set(env) <= {"HOST_ONLY", "PWD", "SHLVL", "_", "OLDPWD", "LC_CTYPE"}


def test_run_script_rejects_empty_command_and_bad_names():
    with pytest.raises(ValueError):
        vcan_vm.render_run_script([], {}, "/")
    with pytest.raises(ValueError):
        vcan_vm.render_run_script(["true"], {"BAD-NAME": "x"}, "/")


def test_guest_environment_keeps_host_values_applies_overrides_and_marks_the_guest():
    host = {"PATH": "/venv/bin:/usr/bin", "VIRTUAL_ENV": "/venv", "PWD": "/elsewhere", "PYTEST_CURRENT_TEST": "t", "A": "1"}
    env = vcan_vm.guest_environment(host, {"A": "2", "EXTRA": "y"})
    assert env == {"PATH": "/venv/bin:/usr/bin", "VIRTUAL_ENV": "/venv", "A": "2", "EXTRA": "y", vcan_vm.IN_VM_ENV: "1"}


def _read_cpio(archive: bytes) -> dict[str, tuple[int, bytes, tuple[int, int]]]:
    entries, offset = {}, 0
    while True:
        header = archive[offset : offset + 110]
        assert header[:6] == b"070701"
        fields = [int(header[6 + 8 * index : 14 + 8 * index], 16) for index in range(13)]
        mode, size, rdev, namesize = fields[1], fields[6], (fields[9], fields[10]), fields[11]
        name_start = offset + 110
        name = archive[name_start : name_start + namesize - 1].decode()
        data_start = name_start + namesize + (-(110 + namesize) % 4)
        data = archive[data_start : data_start + size]
        offset = data_start + size + (-size % 4)
        if name == "TRAILER!!!":
            assert offset == len(archive)
            return entries
        entries[name] = (mode, data, rdev)


def test_cpio_writer_round_trips_files_directories_and_device_nodes():
    generator = random.Random(20240607)
    files = {f"dir/file{n}": bytes(generator.randrange(256) for _ in range(generator.randrange(0, 300))) for n in range(12)}
    entries = [("dir", 0o040755, b"", (0, 0)), ("dev/console", 0o020600, b"", (5, 1))]
    entries += [(name, 0o100644, data, (0, 0)) for name, data in files.items()]
    archive = vcan_vm.cpio_newc(entries)
    assert len(archive) % 4 == 0
    parsed = _read_cpio(archive)
    assert parsed["dev/console"] == (0o020600, b"", (5, 1))
    assert parsed["dir"][0] == 0o040755
    for name, data in files.items():
        assert parsed[name] == (0o100644, data, (0, 0))


def test_extract_vmlinux_finds_the_elf_payload_past_false_magics():
    generator = random.Random(7)
    elf = b"\x7fELF" + bytes(generator.randrange(256) for _ in range(5000))
    not_elf = lzma.compress(b"not a kernel", format=lzma.FORMAT_XZ)
    image = b"MZ" + bytes(600) + b"\xfd7zXZ\x00garbage" + not_elf + lzma.compress(elf, format=lzma.FORMAT_XZ) + b"trailer"
    assert vcan_vm.extract_vmlinux(image) == elf
    with pytest.raises(ValueError):
        vcan_vm.extract_vmlinux(b"MZ" + bytes(100) + not_elf)


def _elf_header(program_header_types: list[int]) -> bytes:
    header = bytearray(64)
    header[:6] = b"\x7fELF\x02\x01"
    header[0x20:0x28] = (64).to_bytes(8, "little")
    header[0x36:0x38] = (56).to_bytes(2, "little")
    header[0x38:0x3A] = len(program_header_types).to_bytes(2, "little")
    for kind in program_header_types:
        entry = bytearray(56)
        entry[:4] = kind.to_bytes(4, "little")
        header += entry
    return bytes(header)


def test_static_elf_detection():
    pt_load, pt_interp, pt_dynamic = 1, 3, 2
    assert vcan_vm.elf_is_static(_elf_header([pt_load, pt_load]))
    assert not vcan_vm.elf_is_static(_elf_header([pt_load, pt_interp, pt_dynamic]))
    assert not vcan_vm.elf_is_static(b"#!/bin/sh\n" + bytes(100))


def test_missing_packages_and_install_hint():
    kernel = vcan_vm.GuestKernel("6.1.0-1-amd64", Path("/boot/vmlinuz"), Path("/lib/modules/6.1.0-1-amd64"))
    assert vcan_vm.missing_packages(None, None, None, None) == (
        ["qemu-system-x86", "linux-image-amd64", "busybox-static"],
        ["can-utils"],
    )
    assert vcan_vm.missing_packages("/usr/bin/qemu", kernel, Path("/bin/busybox"), "/usr/bin/candump") == ([], [])
    assert vcan_vm.missing_packages("/usr/bin/qemu", None, Path("/bin/busybox"), None) == (["linux-image-amd64"], ["can-utils"])
    packages = ["qemu-system-x86", "busybox-static"]
    assert vcan_vm.install_hint(packages, as_root=True) == "apt-get update && apt-get install -y qemu-system-x86 busybox-static"
    assert vcan_vm.install_hint(packages, as_root=False) == (
        "sudo apt-get update && sudo apt-get install -y qemu-system-x86 busybox-static"
    )


def test_guest_kernel_lookup_requires_the_can_modules(tmp_path):
    boot, modules = tmp_path / "boot", tmp_path / "modules"
    boot.mkdir()
    for version, dep_text in (("6.1.0-9-amd64", SAMPLE_MODULES_DEP), ("6.5.0-1-amd64", "kernel/net/can/can.ko:\n")):
        (boot / f"vmlinuz-{version}").write_bytes(b"")
        (modules / version).mkdir(parents=True)
        (modules / version / "modules.dep").write_text(dep_text)
    (boot / "vmlinuz-6.9.0-1-amd64").write_bytes(b"")  # no module tree at all
    found = vcan_vm.find_guest_kernel(str(boot), str(modules))
    assert found is not None and found.version == "6.1.0-9-amd64"
    assert vcan_vm.find_guest_kernel(str(tmp_path / "none"), str(modules)) is None


NONCE = "0123456789abcdef"


def _console(body: bytes, status: int) -> bytes:
    return (
        b"[    0.000] boot noise\r\n"
        + b"\n@@SUSP_VCAN_VM_BEGIN " + NONCE.encode() + b"@@\n"
        + body
        + b"\n@@SUSP_VCAN_VM_EXIT " + NONCE.encode() + b" %d@@\n" % status
        + b"[    9.999] reboot: Power down\r\n"
    )


def test_console_demux_is_independent_of_chunking():
    body = (
        b"line one\nno newline at end then \x00 binary \xff and a fake marker:\n"
        b"@@SUSP_VCAN_VM_EXIT ffffffffffffffff 0@@\n\n@@SUSP_VCAN_VM_EXIT " + NONCE.encode() + b" x@@\nlast"
    )
    console = _console(body, 37)
    generator = random.Random(11)
    for _ in range(200):
        demux = vcan_vm.ConsoleDemux(NONCE)
        shown, position = bytearray(), 0
        while position < len(console):
            step = generator.randint(1, 40)
            shown += demux.feed(console[position : position + step])
            position += step
        shown += demux.flush()
        assert bytes(shown) == body == bytes(demux.output)
        assert demux.exit_status == 37
        assert demux.boot_log.startswith(b"[    0.000] boot noise")


def test_console_demux_without_exit_marker_keeps_all_output():
    console = b"boot\n@@SUSP_VCAN_VM_BEGIN " + NONCE.encode() + b"@@\npartial output, then the VM died"
    demux = vcan_vm.ConsoleDemux(NONCE)
    shown = demux.feed(console) + demux.flush()
    assert shown == b"partial output, then the VM died"
    assert demux.started and demux.exit_status is None


def test_exit_marker_parsing_uses_the_last_marker_with_our_nonce():
    console = _console(b"@@SUSP_VCAN_VM_EXIT " + NONCE.encode() + b" 3@@\n", 9)
    assert vcan_vm.parse_exit_marker(console, NONCE) == 9
    assert vcan_vm.parse_exit_marker(console, "ffffffffffffffff") is None
    assert vcan_vm.parse_exit_marker(b"no markers", NONCE) is None


def test_vm_is_not_offered_inside_the_vm(monkeypatch):
    monkeypatch.setenv(vcan_vm.IN_VM_ENV, "1")
    available, reason = vcan_vm.vm_available()
    assert not available and "inside" in reason


def test_cli_without_command_is_a_usage_error(capsys):
    assert vcan_vm.main(["--"]) == 2
    assert "no command" in capsys.readouterr().err


def test_qemu_command_shares_root_read_only_and_workdir_read_write():
    artifacts = vcan_vm.VmArtifacts(Path("/cache/vmlinux"), Path("/cache/initramfs.cpio"), 0.0)
    argv = vcan_vm.qemu_command("qemu", artifacts, "/work/tree", "/tmp/ctl", 512, 2, kvm=False)
    fsdevs = [argv[index + 1] for index, arg in enumerate(argv) if arg == "-fsdev"]
    by_tag = {option.split("id=")[1].split(",")[0]: option for option in fsdevs}
    assert "path=/," in by_tag["hostroot"] and "readonly=on" in by_tag["hostroot"]
    assert "path=/work/tree," in by_tag["work"] and "readonly" not in by_tag["work"]
    assert "readonly" not in by_tag["ctl"]
    assert "tcg" in argv[argv.index("-accel") + 1]
    kvm_argv = vcan_vm.qemu_command("qemu", artifacts, "/work/tree", "/tmp/ctl", 512, 2, kvm=True)
    assert kvm_argv[kvm_argv.index("-accel") + 1] == "kvm"


# --------------------------------------------------------------------------
# The real stack, one VM boot
# --------------------------------------------------------------------------

GUEST_SCRIPT = r'''
"""Runs inside the vcan VM: checks raw sockets, the broadcast manager and candump on vcan0."""
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time

import can

CHANNEL = "vcan0"
FRAMES = 1000
BURST_ID = 0x123
PERIODIC_ID = 0x321
PROBE_ID = 0x7FF
PERIOD_S = 0.02
PERIODIC_SAMPLES = 20
RCVBUF_BYTES = 4 * 1024 * 1024
SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)
COMPLETED = 42


def open_bus():
    bus = can.Bus(interface="socketcan", channel=CHANNEL)
    # Python under emulation drains slowly; the default queue overflows on bursts.
    bus.socket.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, RCVBUF_BYTES)
    return bus


def send_burst():
    with can.Bus(interface="socketcan", channel=CHANNEL) as bus:
        # Start-up under emulation can take tens of seconds: say when the bus is open.
        sys.stdout.write("ready\n")
        sys.stdout.flush()
        for sequence in range(FRAMES):
            bus.send(can.Message(arbitration_id=BURST_ID, is_extended_id=False,
                                 data=sequence.to_bytes(4, "little")), timeout=5.0)


def start_candump(log_path):
    if shutil.which("candump") is None:
        return None, None
    log = open(log_path, "w")
    process = subprocess.Popen(["candump", "-r", str(RCVBUF_BYTES), "-L", CHANNEL], stdout=log)
    return process, log


def wait_until_candump_listens(bus, log_path, deadline_s=30.0):
    end = time.monotonic() + deadline_s
    while time.monotonic() < end:
        bus.send(can.Message(arbitration_id=PROBE_ID, is_extended_id=False, data=b"\x01"))
        time.sleep(0.1)
        with open(log_path) as handle:
            if f"{PROBE_ID:03X}#" in handle.read():
                return True
    return False


def main(out_path):
    results = {}
    receiver = open_bus()
    results["rcvbuf"] = receiver.socket.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
    candump_log = os.path.join(os.path.dirname(out_path), "candump.log")
    candump, candump_file = start_candump(candump_log)
    results["candump_installed"] = candump is not None
    if candump is not None:
        results["candump_listening"] = wait_until_candump_listens(receiver, candump_log)

    sender = subprocess.Popen([sys.executable, __file__, "send"], stdout=subprocess.PIPE, text=True)
    results["sender_ready"] = sender.stdout.readline().strip() == "ready"
    started = time.monotonic()
    sequences = []
    while len(sequences) < FRAMES:
        message = receiver.recv(timeout=30.0)
        if message is None:
            break
        if message.arbitration_id == BURST_ID:
            sequences.append(int.from_bytes(message.data, "little"))
    results["sender_returncode"] = sender.wait(timeout=60)
    results["burst_s"] = time.monotonic() - started
    results["burst_in_order"] = sequences == list(range(FRAMES))
    results["burst_received"] = len(sequences)

    while receiver.recv(timeout=0.0) is not None:  # leftovers if the burst check failed
        pass
    periodic_bus = can.Bus(interface="socketcan", channel=CHANNEL)
    task = periodic_bus.send_periodic(
        can.Message(arbitration_id=PERIODIC_ID, is_extended_id=False, data=b"\xaa\x55"), period=PERIOD_S
    )
    results["periodic_task_type"] = f"{type(task).__module__}.{type(task).__qualname__}"
    stamps, payloads = [], set()
    give_up = time.monotonic() + 60.0
    while len(stamps) < PERIODIC_SAMPLES and time.monotonic() < give_up:
        message = receiver.recv(timeout=1.0)
        if message is not None and message.arbitration_id == PERIODIC_ID:
            stamps.append(message.timestamp)
            payloads.add(bytes(message.data))
    task.stop()
    time.sleep(5 * PERIOD_S)
    while receiver.recv(timeout=0.0) is not None:  # drain what was queued before stop
        pass
    after_stop = 0
    quiet_end = time.monotonic() + 10 * PERIOD_S
    while time.monotonic() < quiet_end:
        message = receiver.recv(timeout=0.05)
        if message is not None and message.arbitration_id == PERIODIC_ID:
            after_stop += 1
    intervals = sorted(b - a for a, b in zip(stamps, stamps[1:]))
    results["periodic_count"] = len(stamps)
    results["periodic_payloads"] = sorted(payload.hex() for payload in payloads)
    results["periodic_median_interval_s"] = intervals[len(intervals) // 2] if intervals else None
    results["periodic_after_stop"] = after_stop
    periodic_bus.shutdown()

    if candump is not None:
        candump.send_signal(signal.SIGINT)
        candump.wait(timeout=10)
        candump_file.close()
        burst_lines = [line for line in open(candump_log) if f" {CHANNEL} {BURST_ID:03X}#" in line]
        results["candump_burst_frames"] = len(burst_lines)
        results["candump_first_last"] = [burst_lines[0].split("#")[1].strip(), burst_lines[-1].split("#")[1].strip()] if burst_lines else []
    receiver.shutdown()
    results["in_vm_flag"] = os.environ.get("SUSP_IN_VCAN_VM")
    with open(out_path, "w") as handle:
        json.dump(results, handle)
    return COMPLETED


if __name__ == "__main__":
    if sys.argv[1] == "send":
        send_burst()
    else:
        sys.exit(main(sys.argv[1]))
'''


def _skip_without_vm():
    available, reason = vcan_vm.vm_available()
    if not available:
        pytest.skip(reason)


def test_socketcan_stack_in_vm():
    _skip_without_vm()
    scratch = Path(tempfile.mkdtemp(prefix=".vcan-vm-test-", dir=REPO_ROOT))
    try:
        script, results_file = scratch / "guest_check.py", scratch / "results.json"
        script.write_text(GUEST_SCRIPT)
        result = vcan_vm.run_in_vm(
            [sys.executable, str(script), str(results_file)], timeout_s=240, workdir=REPO_ROOT, memory_mib=512
        )
        report = f"status={result.status} rc={result.returncode} {result.detail}\n--- output ---\n{result.output}"
        # The guest script exits 42 only after it wrote all its results: this
        # checks exit-status propagation and the read-write workdir share at once.
        assert result.status == "ok" and result.returncode == 42, report
        assert result.boot_s is not None and 0 < result.boot_s <= result.total_s
        results = json.loads(results_file.read_text())
        assert results["in_vm_flag"] == "1"
        assert results["rcvbuf"] >= 4 * 1024 * 1024
        assert results["sender_ready"] and results["sender_returncode"] == 0, results
        assert results["burst_received"] == 1000 and results["burst_in_order"], results
        assert results["periodic_task_type"].startswith("can.interfaces.socketcan"), results
        assert results["periodic_count"] == 20, results
        assert results["periodic_payloads"] == ["aa55"]
        # The kernel timer may fire late under emulation, never early.
        assert results["periodic_median_interval_s"] >= 0.5 * 0.02, results
        assert results["periodic_after_stop"] == 0, results
        if results["candump_installed"]:
            assert results["candump_listening"], results
            assert results["candump_burst_frames"] == 1000, results
            assert results["candump_first_last"] == ["00000000", "E7030000"], results
        print(
            f"vcan VM: build {result.build_s:.2f} s, boot {result.boot_s:.2f} s, total {result.total_s:.2f} s, "
            f"1000-frame burst {results['burst_s']:.2f} s"
        )
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def test_vm_timeout_is_reported_as_124():
    _skip_without_vm()
    # Far shorter than any boot: checks the kill path without a full boot.
    result = vcan_vm.run_in_vm(["true"], timeout_s=1.5, workdir=REPO_ROOT, memory_mib=256)
    assert (result.returncode, result.status) == (vcan_vm.EXIT_TIMEOUT, "timeout"), result.detail
    assert result.boot_s is None
