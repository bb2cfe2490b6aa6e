"""Every bad input a user can give, through the real command line (a subprocess): one clear line
that names the fix, the documented exit status (0 ok, 1 differences found, 2 usage or
configuration, 3 bus or I/O) and no traceback unless -v is given."""
from __future__ import annotations

import gzip
import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXIT_DIFFERENT, EXIT_USAGE, EXIT_IO = 1, 2, 3
# An interface name that cannot be a real device: socketcan refuses it on every machine
# (no such device, or no AF_CAN at all).
BAD_CHANNEL = "nosuchcan9"


def cli(*argv: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, *argv], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=timeout)


def error_line(proc: subprocess.CompletedProcess) -> str:
    """The one line the command printed for the error (argparse's usage lines aside)."""
    assert "Traceback" not in proc.stderr, proc.stderr
    errors = [line for line in proc.stderr.splitlines() if "error:" in line]
    assert len(errors) == 1, proc.stderr
    return errors[0]


@pytest.fixture(scope="module")
def candump_log(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("logs") / "in.log"
    path.write_text("".join(f"({1.0 + 0.01 * k:.6f}) vcan0 110#0011223344556677\n" for k in range(20)))
    return path


@pytest.fixture(scope="module")
def bad_config(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("config") / "bad.toml"
    path.write_text("[controler]\ndefault_mode = 'sky-cg'\n")
    return path


# -- unknown names -------------------------------------------------------------------------------
@pytest.mark.parametrize("argv", [
    ("-m", "hil", "run", "--track", "no-such-track", "--controller", "passive", "--out", "OUT"),
    ("-m", "plant_sim", "run", "--track", "no-such-track", "--interface", "virtual", "--channel", "x"),
])
def test_unknown_track_names_the_known_tracks(argv, tmp_path):
    proc = cli(*(str(tmp_path) if a == "OUT" else a for a in argv))
    assert proc.returncode == EXIT_USAGE
    line = error_line(proc)
    assert "no-such-track" in line and "iso-smooth" in line


@pytest.mark.parametrize("verb", [("run", "--duration", "0.1"), ("monitor", "--once")])
def test_unknown_interface_is_a_usage_error(verb):
    proc = cli("-m", "firmware_py", verb[0], "--interface", "no-such-adapter", "--channel", "x", *verb[1:])
    assert proc.returncode == EXIT_USAGE
    line = error_line(proc)
    assert "no-such-adapter" in line and "socketcan" in line   # names what is accepted


# -- an unusable bus -----------------------------------------------------------------------------
@pytest.mark.parametrize("argv", [
    ("-m", "firmware_py", "run", "--interface", "socketcan", "--channel", BAD_CHANNEL, "--duration", "0.1"),
    ("-m", "firmware_py", "monitor", "--interface", "socketcan", "--channel", BAD_CHANNEL, "--once"),
    ("-m", "plant_sim", "run", "--track", "iso-smooth", "--interface", "socketcan", "--channel", BAD_CHANNEL),
])
def test_unusable_channel_is_a_bus_error(argv):
    proc = cli(*argv)
    assert proc.returncode == EXIT_IO
    line = error_line(proc)
    assert BAD_CHANNEL in line and "cannot open CAN bus" in line


def test_verbose_shows_the_traceback_of_a_bus_error():
    proc = cli("-m", "firmware_py", "monitor", "--interface", "socketcan", "--channel", BAD_CHANNEL,
               "--once", "-v")
    assert proc.returncode != 0 and "Traceback" in proc.stderr


def test_no_interface_anywhere_is_a_usage_error_naming_the_ways_to_give_one(tmp_path):
    env = {k: v for k, v in os.environ.items() if not k.startswith("CAN_")}
    env.update(PYTHONPATH=str(ROOT), HOME=str(tmp_path))        # no ~/.canrc either
    for verb in (("run", "--duration", "0.1"), ("monitor", "--once")):
        proc = subprocess.run([sys.executable, "-m", "firmware_py", *verb], cwd=tmp_path, env=env,
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == EXIT_USAGE, proc.stderr
        line = error_line(proc)
        assert "no CAN interface" in line and "--interface" in line and "[bus] interface" in line


@pytest.mark.parametrize("argv", [
    ("-m", "firmware_py", "run", "-i", "virtual", "--bus-kwargs", "no_equals_sign", "--duration", "0.1"),
    ("-m", "firmware_py", "monitor", "-i", "virtual", "--bus-kwargs", "=1", "--once"),
    ("-m", "hil", "run", "-i", "udp_multicast", "--bus-kwargs", "x", "--controller", "passive", "--track",
     "iso-smooth", "--out", "OUT"),
    ("-m", "plant_sim", "run", "--track", "iso-smooth", "-i", "virtual", "--bus-kwargs", "port"),
])
def test_bad_bus_kwargs_syntax_is_a_usage_error(argv, tmp_path):
    proc = cli(*(str(tmp_path) if a == "OUT" else a for a in argv))
    assert proc.returncode == EXIT_USAGE
    line = error_line(proc)
    assert "--bus-kwargs" in line
    if argv[1] != "plant_sim":            # the plant has python-can's own message only
        assert "NAME=VALUE" in line


@pytest.mark.parametrize("argv", [
    ("-m", "hil", "run", "-i", "no-such-adapter", "--controller", "passive", "--track", "iso-smooth", "--out", "OUT"),
    ("-m", "plant_sim", "run", "--track", "iso-smooth", "-i", "no-such-adapter"),
])
def test_unknown_interface_of_hil_and_plant_is_a_usage_error(argv, tmp_path):
    proc = cli(*(str(tmp_path) if a == "OUT" else a for a in argv))
    assert proc.returncode == EXIT_USAGE
    line = error_line(proc)
    assert "no-such-adapter" in line and "pcan" in line and "socketcan" in line


def test_unknown_interface_in_the_configuration_is_a_usage_error(tmp_path):
    config = tmp_path / "bus.toml"
    config.write_text('[bus]\ninterface = "no-such-adapter"\n')
    proc = cli("-m", "firmware_py", "run", "--config", str(config), "--duration", "0.1")
    assert proc.returncode == EXIT_USAGE
    line = error_line(proc)
    assert "bus.interface" in line and "no-such-adapter" in line and "pcan" in line


# -- log files -----------------------------------------------------------------------------------
def test_run_with_an_unknown_log_suffix_is_a_usage_error_naming_the_suffixes(tmp_path):
    out = tmp_path / "out.xyz"
    proc = cli("-m", "firmware_py", "run", "-i", "virtual", "--log", str(out), "--duration", "0.1")
    assert proc.returncode == EXIT_USAGE
    line = error_line(proc)
    assert line.startswith(f"error: {out}:") and ".asc" in line and ".blf" in line and ".log" in line
    assert not out.exists()


def test_unknown_output_suffix_is_reported_against_the_output(candump_log, tmp_path):
    out = tmp_path / "out.xyz"
    proc = cli("-m", "firmware_py", "replay", str(candump_log), "-o", str(out))
    assert proc.returncode == EXIT_USAGE
    line = error_line(proc)
    assert line.startswith(f"error: {out}:") and ".asc" in line and ".blf" in line
    assert not out.exists()


def test_unknown_input_suffix_is_reported_against_the_input(candump_log, tmp_path):
    src = tmp_path / "in.xyz"
    src.write_bytes(candump_log.read_bytes())
    proc = cli("-m", "firmware_py", "replay", str(src), "-o", str(tmp_path / "out.log"))
    assert proc.returncode == EXIT_USAGE
    assert error_line(proc).startswith(f"error: {src}:")


@pytest.mark.skipif(importlib.util.find_spec("asammdf") is not None, reason="asammdf is installed")
@pytest.mark.parametrize("side", ["input", "output"])
def test_mf4_without_asammdf_names_the_package_to_install(candump_log, tmp_path, side):
    mf4 = tmp_path / "log.mf4"
    if side == "input":
        mf4.write_bytes(b"MDF     4.10    ")
        argv = (str(mf4), "-o", str(tmp_path / "out.log"))
    else:
        argv = (str(candump_log), "-o", str(mf4))
    proc = cli("-m", "firmware_py", "replay", *argv)
    assert proc.returncode == EXIT_USAGE
    line = error_line(proc)
    assert line.startswith(f"error: {mf4}:") and "pip install" in line and "asammdf" in line


def test_missing_input_is_a_usage_error(tmp_path):
    proc = cli("-m", "firmware_py", "replay", str(tmp_path / "nope.log"), "-o", str(tmp_path / "o.log"))
    assert proc.returncode == EXIT_USAGE
    assert "no such file" in error_line(proc)


def test_unreadable_input_is_an_io_error(tmp_path):
    src = tmp_path / "in.log.gz"
    src.write_bytes(b"this is not gzip data\n" * 10)
    proc = cli("-m", "firmware_py", "replay", str(src), "-o", str(tmp_path / "out.log"))
    assert proc.returncode == EXIT_IO
    assert error_line(proc).startswith(f"error: {src}:")


def test_unwritable_output_is_an_io_error_against_the_output(candump_log, tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    out = blocker / "out.log"          # its "directory" is a file
    proc = cli("-m", "firmware_py", "replay", str(candump_log), "-o", str(out))
    assert proc.returncode == EXIT_IO
    assert str(blocker) in error_line(proc)


def test_damaged_blf_is_one_line(tmp_path):
    src = tmp_path / "in.blf"
    src.write_bytes(b"LOGG\x90")
    proc = cli("-m", "firmware_py", "replay", str(src), "-o", str(tmp_path / "out.log"))
    assert proc.returncode == EXIT_USAGE
    assert "not a BLF file" in error_line(proc)


def test_compare_with_a_different_reference_is_exit_1(candump_log, tmp_path):
    ref = tmp_path / "ref.log"
    assert cli("-m", "firmware_py", "replay", str(candump_log), "-o", str(ref)).returncode == 0
    with gzip.open(tmp_path / "empty.log.gz", "wt") as f:
        f.write("")
    proc = cli("-m", "firmware_py", "replay", str(candump_log), "-o", str(tmp_path / "out.log"),
               "--compare", str(tmp_path / "empty.log.gz"))
    assert proc.returncode == EXIT_DIFFERENT and "DIFFERENT" in proc.stdout
    assert cli("-m", "firmware_py", "replay", str(candump_log), "-o", str(tmp_path / "out2.log"),
               "--compare", str(ref)).returncode == 0


# -- configuration -------------------------------------------------------------------------------
@pytest.mark.parametrize("argv", [
    ("-m", "firmware_py", "run", "--interface", "virtual", "--duration", "0.1"),
    ("-m", "firmware_py", "replay", "IN", "-o", "OUT"),
    ("-m", "firmware_py", "monitor", "--interface", "virtual", "--once"),
    ("-m", "hil", "run", "--track", "iso-smooth", "--controller", "passive", "--out", "OUTDIR"),
])
def test_bad_configuration_key_names_the_key(argv, bad_config, candump_log, tmp_path):
    subst = {"IN": str(candump_log), "OUT": str(tmp_path / "o.log"), "OUTDIR": str(tmp_path)}
    proc = cli(*(subst.get(a, a) for a in argv), "--config", str(bad_config))
    assert proc.returncode == EXIT_USAGE
    assert "controler" in error_line(proc)


def test_unknown_interface_from_python_cans_configuration_is_a_usage_error(tmp_path):
    # the shipped [bus] names no interface: python-can's configuration (here CAN_INTERFACE) does
    env = dict(os.environ, PYTHONPATH=str(ROOT), CAN_INTERFACE="no-such-adapter", CAN_CHANNEL="x",
               HOME=str(tmp_path))
    proc = subprocess.run([sys.executable, "-m", "firmware_py", "run",
                           "--duration", "0.1", "-q"], cwd=tmp_path, env=env, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == EXIT_USAGE
    line = error_line(proc)
    assert "no-such-adapter" in line and "python-can configuration" in line and "--interface" in line


def test_an_interface_python_can_does_not_know_is_a_configuration_error():
    from firmware_py.bus import resolve_bus_spec
    from firmware_py.config import ConfigError, load_config

    with pytest.raises(ConfigError, match="no-such-adapter.*unknown CAN interface.*socketcan"):
        resolve_bus_spec(load_config(), "no-such-adapter", "x")
    assert resolve_bus_spec(load_config(), "virtual", "x").interface == "virtual"


def test_hil_with_an_unusable_channel_is_a_bus_error(tmp_path):
    proc = cli("-m", "hil", "run", "--track", "iso-smooth", "--controller", "passive", "--duration", "0.5",
               "--interface", "socketcan", "--channel", BAD_CHANNEL, "--out", str(tmp_path / "run"))
    assert proc.returncode == EXIT_IO
    line = error_line(proc)
    assert BAD_CHANNEL in line and "cannot open CAN bus" in line


def test_hil_with_an_unwritable_output_is_an_io_error(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    proc = cli("-m", "hil", "run", "--track", "iso-smooth", "--controller", "passive", "--duration", "0.5",
               "--out", str(blocker / "run"))
    assert proc.returncode == EXIT_IO
    assert "give --out a writable directory" in error_line(proc)


# -- the same paths in-process (the library's own error handling, counted by coverage) ----------
def test_in_process_replay_errors(candump_log, tmp_path, capsys):
    from firmware_py import replay

    assert replay.main([str(candump_log), "-o", str(tmp_path / "o.xyz")]) == EXIT_USAGE
    bad_gz = tmp_path / "bad.log.gz"
    bad_gz.write_bytes(b"not gzip\n")
    assert replay.main([str(bad_gz), "-o", str(tmp_path / "o.log")]) == EXIT_IO
    assert replay.main([str(candump_log), "-o", str(tmp_path / "o.log"),
                        "--compare", str(tmp_path / "nope.log")]) == EXIT_USAGE
    errors = [line for line in capsys.readouterr().err.splitlines() if line.startswith("error:")]
    assert len(errors) == 3
    with pytest.raises(replay.ReplayUsageError):
        replay.main([str(candump_log), "-o", str(tmp_path / "o.xyz"), "-v"])
    with pytest.raises(OSError):
        replay.main([str(bad_gz), "-o", str(tmp_path / "o.log"), "-v"])


def test_in_process_monitor_errors(capsys):
    from firmware_py import monitor

    with pytest.raises(SystemExit) as info:          # python-can's --interface choices
        monitor.main(["--interface", "no-such-adapter", "--once"])
    assert info.value.code == EXIT_USAGE
    assert monitor.main(["--interface", "socketcan", "--channel", BAD_CHANNEL, "--once"]) == EXIT_IO
    errors = [line for line in capsys.readouterr().err.splitlines() if "error:" in line]
    assert len(errors) == 2 and "no-such-adapter" in errors[0] and BAD_CHANNEL in errors[1]
