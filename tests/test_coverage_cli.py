"""The command-line layer in-process: ``__main__`` dispatch, ``config``, ``service``, start-up
report and the configuration's refusal paths (exit codes, one-line errors, what is written)."""
from __future__ import annotations

import json
import os
import sys

import pytest

from firmware_py import __main__ as cli
from firmware_py import config_cli, service, startup
from firmware_py.canlog import meta_path
from firmware_py.config import ConfigError, load_config


# ------------------------------------------------------------------------------------------
# python -m firmware_py
# ------------------------------------------------------------------------------------------
def test_no_verb_prints_usage_and_exits_2(capsys):
    assert cli.main([]) == 2
    out = capsys.readouterr().out
    assert out.startswith("usage: python -m firmware_py VERB")
    for verb in cli.VERBS:
        assert f"  {verb}" in out


@pytest.mark.parametrize("flag", ["-h", "--help"])
def test_help_prints_usage_and_exits_0(capsys, flag):
    assert cli.main([flag]) == 0
    assert "verbs:" in capsys.readouterr().out


def test_unknown_verb_exits_2_and_names_it(capsys):
    assert cli.main(["frobnicate"]) == 2
    err = capsys.readouterr().err
    assert "unknown verb 'frobnicate'" in err and "usage:" in err


def test_config_error_of_a_verb_is_one_line_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[runtime]\nperiod_s = -1.0\n")
    assert cli.main(["config", "--config", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: configuration error: runtime.period_s")


def test_keyboard_interrupt_in_a_verb_exits_130(monkeypatch):
    def interrupted(argv):
        raise KeyboardInterrupt

    monkeypatch.setattr(config_cli, "main", interrupted)
    assert cli.main(["config"]) == 130


def test_config_verb_prints_the_effective_configuration_as_json(tmp_path, capsys):
    user = tmp_path / "user.toml"
    user.write_text("[controller]\nzeta_roll = 0.7\n")
    assert cli.main(["config", "--config", str(user), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["controller"]["zeta_roll"] == 0.7
    # the derived damper range is the ends of the shipped characteristic
    coefficients = data["damper"]["coefficient_wheel_Ns_per_m"]
    assert data["damper"]["coefficient_min_wheel_Ns_per_m"] == min(coefficients)
    assert data["damper"]["coefficient_max_wheel_Ns_per_m"] == max(coefficients)
    assert data == json.loads(load_config(user).to_json())


# ------------------------------------------------------------------------------------------
# configuration refusals (each names key, value and what is allowed)
# ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("text, key, allowed", [
    ("[runtime]\nperiod_s = \"fast\"\n", "runtime.period_s", "must be a number"),
    ("[runtime]\nperiod_s = true\n", "runtime.period_s", "must be a number"),
    ("[runtime]\nrealtime_priority = 1.5\n", "runtime.realtime_priority", "must be an integer"),
    ("[runtime]\ncpu_affinity = 3\n", "runtime.cpu_affinity", "must be an array"),
    ("[vehicle]\nimu_position_m = [0.0, 0.0]\n", "vehicle.imu_position_m", "exactly 3 elements"),
    ("[runtime]\ngc_freeze = 1\n", "runtime.gc_freeze", "must be true or false"),
    ("[bus]\ninterface = 5\n", "bus.interface", "must be a string"),
    ("[controller]\ndefault_mode = \"sport\"\n", "controller.default_mode", "must be one of"),
    ("[controller]\nno_such_key = 1\n", "controller.no_such_key", "unknown key"),
    ("[no_such_section]\nx = 1\n", "no_such_section", "unknown key"),
    ("runtime = 3\n", "runtime", "must be a table"),
    ("[damper]\ncurrent_A = [0.0, 0.4, 0.8, 1.2, 1.6]\n", "damper.coefficient_wheel_Ns_per_m",
     "as many as damper.current_A"),
    ("[damper]\ncurrent_A = [0.0, 0.4, 0.4, 1.2, 1.6, 2.0]\n", "damper.current_A", "strictly increasing"),
    ("[damper]\ncoefficient_wheel_Ns_per_m = [6268.0, 11312.9, 11312.9, 16621.5, 17951.3, 18804.0]\n",
     "damper.coefficient_wheel_Ns_per_m", "strictly increasing with current"),
    ("[damper]\nfail_safe_current_A = 2.5\n", "damper.fail_safe_current_A", "allowed range"),
    ("[vehicle]\ncg_to_front_axle_m = 1.6\n", "geometry.front.TC", "TC x must equal"),
    ("[vehicle]\ncg_height_m = 1.2\n", "geometry.front.TC", "TC z must equal"),
])
def test_invalid_user_values_are_refused_with_key_and_reason(tmp_path, text, key, allowed):
    path = tmp_path / "user.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert info.value.key == key
    assert allowed in str(info.value)


def test_non_finite_values_are_refused():
    with pytest.raises(ConfigError, match="must be finite"):
        load_config(overrides={"runtime": {"period_s": float("nan")}})


def test_a_section_that_is_not_a_table_is_refused_from_overrides():
    with pytest.raises(ConfigError) as info:
        load_config(overrides={"controller": {"zeta_roll": {"nested": 1.0}}})
    assert info.value.key == "controller.zeta_roll"


def test_unreadable_non_utf8_and_invalid_toml_files_are_refused(tmp_path):
    missing = tmp_path / "missing.toml"
    with pytest.raises(ConfigError, match="cannot be read"):
        load_config(missing)
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(ConfigError, match="must be UTF-8 text"):
        load_config(binary)
    broken = tmp_path / "broken.toml"
    broken.write_text("[runtime\nperiod_s = 0.01\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(broken)


def test_the_effective_hash_follows_the_merged_values_not_the_file_text(tmp_path):
    a = tmp_path / "a.toml"
    b = tmp_path / "b.toml"
    a.write_text("[controller]\nzeta_roll = 0.7\n")
    b.write_text("# the same value, other text\n[controller]\nzeta_roll = 0.7\n")
    assert load_config(a).sha256 == load_config(b).sha256
    assert load_config(a).sha256 != load_config().sha256
    assert load_config(a).source == str(a)


# ------------------------------------------------------------------------------------------
# service print|install
# ------------------------------------------------------------------------------------------
def _config_file(tmp_path, text=""):
    path = tmp_path / "config.toml"
    path.write_text(text)
    return path


def test_service_print_without_a_config_file_renders_the_defaults_with_a_note(tmp_path, capsys, monkeypatch):
    import can
    monkeypatch.setattr(can, "rc", {})                 # no python-can configuration either
    for name in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.chdir(tmp_path)
    missing = tmp_path / "absent.toml"
    assert service.main(["print", "--config", str(missing)]) == 0
    captured = capsys.readouterr()
    assert f"# note: {missing} does not exist" in captured.err
    unit = captured.out
    assert "@" not in unit.replace("multi-user.target", "")  # every placeholder filled
    assert f"--config {missing.absolute()}" in unit
    assert f"ExecStart={sys.executable} -m firmware_py run" in unit
    assert "# warning: [bus] names no CAN interface" in captured.err   # the defaults drive no vehicle
    assert "WatchdogSec=1s" in unit and f"LimitRTPRIO={service.SERVICE_REALTIME_PRIORITY}" in unit
    assert "DynamicUser=yes" in unit and "\nCPUAffinity=" in unit
    assert "# bus (none): has no device unit" in unit
    monkeypatch.setenv("CAN_INTERFACE", "virtual")       # python-can's configuration names the bus
    assert service.main(["print", "--config", str(missing)]) == 0
    captured = capsys.readouterr()
    assert "# warning: [bus] interface = 'virtual'" in captured.err and "python-can configuration" in captured.err


def test_a_unit_rendered_from_python_cans_configuration_names_that_bus(tmp_path, capsys, monkeypatch):
    # the service account may not read the can.rc of whoever rendered the unit: the unit carries
    # the interface and channel it was checked against
    import can
    monkeypatch.setattr(can, "rc", {})
    for name in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.chdir(tmp_path)
    (tmp_path / ".canrc").write_text("[default]\ninterface = socketcan\nchannel = can1\n")
    config = _config_file(tmp_path)
    assert service.main(["print", "--config", str(config)]) == 0
    captured = capsys.readouterr()
    assert "warning" not in captured.err
    assert " run --config " in captured.out and " --interface socketcan --channel can1 " in captured.out
    named = _config_file(tmp_path, '[bus]\ninterface = "socketcan"\nchannel = "can0"\n')
    assert service.main(["print", "--config", str(named)]) == 0
    assert "--interface" not in capsys.readouterr().out    # the configuration file names it itself


def test_service_install_refuses_a_missing_configuration(tmp_path):
    with pytest.raises(ConfigError, match="install refuses a unit that points to no configuration"):
        service.main(["install", "--config", str(tmp_path / "absent.toml"),
                      "--unit-dir", str(tmp_path / "units")])
    assert not (tmp_path / "units").exists()


def test_service_install_writes_the_unit_and_keeps_a_different_previous_one(tmp_path, capsys):
    cfg = _config_file(tmp_path, "[bus]\ninterface = \"socketcan\"\nchannel = \"can-0\"\n"
                                 "[runtime]\nrealtime_priority = 50\ncpu_affinity = [1, 3]\n")
    units = tmp_path / "units"
    argv = ["install", "--config", str(cfg), "--unit-dir", str(units), "--user", "susp",
            "--python", "/opt/py 3/bin/python", "--log", str(tmp_path / "50%$log.log"),
            "--watchdog-sec", "2.5", "--listen-only"]
    assert service.main(argv) == 0
    out = capsys.readouterr().out
    target = units / service.UNIT_NAME
    assert f"installed {target}" in out and "previous unit kept" not in out
    assert "systemctl daemon-reload" in out
    unit = target.read_text()
    assert oct(target.stat().st_mode & 0o777) == "0o644"
    device = "sys-subsystem-net-devices-can\\x2d0.device"
    assert f"After={device}" in unit and f"BindsTo={device}" in unit
    assert "CPUAffinity=1 3" in unit and "LimitRTPRIO=50" in unit
    assert "User=susp" in unit and "DynamicUser" not in unit
    assert "WatchdogSec=2.5s" in unit
    assert "ExecStart='/opt/py 3/bin/python'" in unit
    assert "50%%$$log.log" in unit and unit.rstrip().splitlines()  # systemd specifiers escaped
    assert " --listen-only" in unit
    assert not (units / (service.UNIT_NAME + ".part")).exists()

    # the same unit again: nothing to keep; a different one: the old text is kept
    assert service.main(argv) == 0
    assert "previous unit kept" not in capsys.readouterr().out
    assert service.main([a for a in argv if a != "--listen-only"]) == 0
    out = capsys.readouterr().out
    previous = units / (service.UNIT_NAME + ".previous")
    assert f"previous unit kept as {previous}" in out
    assert previous.read_text() == unit
    assert "--listen-only" not in target.read_text()


def test_service_refuses_a_watchdog_shorter_than_twenty_periods(tmp_path):
    cfg = _config_file(tmp_path)
    with pytest.raises(ConfigError) as info:
        service.main(["print", "--config", str(cfg), "--watchdog-sec", "0.1"])
    assert info.value.key == "--watchdog-sec" and "20 control periods (0.2 s)" in info.value.allowed


def test_service_bad_action_is_an_argparse_error(capsys):
    with pytest.raises(SystemExit) as info:
        service.main(["start"])
    assert info.value.code == 2
    assert "invalid choice: 'start'" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------
# start-up report
# ------------------------------------------------------------------------------------------
def test_startup_report_hashes_the_config_file_and_the_data_files(tmp_path):
    cfg_path = _config_file(tmp_path, '[controller]\nzeta_roll = 0.8\n[bus]\ninterface = "virtual"\nchannel = "vcan0"\n')
    cfg = load_config(cfg_path)
    rt = startup.current_realtime_info(7, (0,))
    report = startup.startup_report(cfg, startup.bus_info_from(None, cfg.bus), rt)
    assert report["config"]["file"] == str(cfg_path)
    assert report["config"]["file_sha256"] == startup.sha256_file(cfg_path)
    assert report["config"]["effective_sha256"] == cfg.sha256
    assert report["config"]["mode"] == cfg.controller.default_mode
    assert report["rcmap"]["sha256"] == startup.sha256_file(startup.rcmap_path())
    assert report["bus"] == {"interface": "virtual", "channel": "vcan0", "bitrate": 500000,
                             "channel_info": None, "state": None}
    assert report["realtime"]["requested_priority"] == 7
    assert report["realtime"]["requested_cpus"] == [0]
    assert report["realtime"]["policy"].startswith("SCHED_")
    assert report["realtime"]["cpus"] == sorted(os.sched_getaffinity(0))
    assert report["version"]["python_can"] is not None
    line = startup.report_line(report)
    assert "\n" not in line and json.loads(line) == json.loads(json.dumps(report, default=str))


def test_startup_report_of_the_defaults_has_no_config_file():
    report = startup.startup_report(load_config(), {}, {})
    assert report["config"]["file"] is None and report["config"]["file_sha256"] is None


def test_bus_info_reads_the_open_bus():
    class OpenBus:
        channel_info = "virtual channel 'x'"
        state = "ACTIVE"

    info = startup.bus_info_from(OpenBus(), load_config().bus)
    assert info["channel_info"] == "virtual channel 'x'" and info["state"] == "ACTIVE"


def test_realtime_info_reports_what_the_os_cannot_tell(monkeypatch):
    def unavailable(*_args):
        raise OSError("not supported")

    monkeypatch.setattr(os, "sched_getscheduler", unavailable)
    monkeypatch.setattr(os, "sched_getaffinity", unavailable)
    import resource

    monkeypatch.setattr(resource, "getrlimit", lambda _which: (resource.RLIM_INFINITY, 0))
    info = startup.current_realtime_info()
    assert info["policy"] == "unknown (not supported)"
    assert info["cpus"] is None
    assert info["rlimit_rtprio"] == "infinity"

    monkeypatch.setattr(resource, "getrlimit", unavailable)
    assert startup.current_realtime_info()["rlimit_rtprio"] is None


def test_package_version_of_an_absent_package_is_none():
    assert startup._package_version("no-such-package-for-susp-tests") is None


def test_sidecar_is_written_next_to_the_log_and_logged_as_one_line(tmp_path, caplog):
    report = {"event": "startup", "b": 2, "a": 1}
    log_path = tmp_path / "sub" / "drive.log"
    target = startup.write_sidecar(report, log_path)
    assert target == meta_path(log_path) == tmp_path / "sub" / "drive.log.meta.json"
    assert json.loads(target.read_text()) == report
    assert not target.with_name(target.name + ".part").exists()
    with caplog.at_level("INFO", logger="firmware_py.startup"):
        line = startup.log_startup(report)
    assert line == '{"a":1,"b":2,"event":"startup"}'
    assert line in caplog.text
