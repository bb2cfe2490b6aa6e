"""The start-up report: what exactly is running, so a CAN log can be traced to its software.

``startup_report(config, bus_info, rt_info)`` gathers the versions, the configuration (file and
effective-configuration hashes), the DBC hash, the roll-centre map hash, the bus and the
real-time settings actually obtained. The runner logs it as one JSON line and writes the same
object next to the CAN log as ``<log>.meta.json`` (``write_sidecar``).
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import platform
import socket
import sys
import time
from importlib import metadata, resources
from pathlib import Path
from typing import Any, Mapping

import firmware_py
from dbc import dbc_path
from firmware_py.canlog import LOG_QUEUE_FRAMES, meta_path

REPORT_SCHEMA = 1
RCMAP_RESOURCE = "rcmap.npz"


def sha256_file(path: str | os.PathLike) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def rcmap_path() -> Path:
    return Path(str(resources.files("firmware_py.data").joinpath(RCMAP_RESOURCE)))


def _package_version(name: str) -> str | None:
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return None


def current_realtime_info(requested_priority: int = 0, requested_cpus: tuple[int, ...] = ()) -> dict:
    """The scheduling this process actually has (not what was asked for), for ``rt_info``."""
    info: dict[str, Any] = {"requested_priority": requested_priority,
                            "requested_cpus": list(requested_cpus)}
    try:
        policy = os.sched_getscheduler(0)
        names = {getattr(os, n): n for n in ("SCHED_OTHER", "SCHED_FIFO", "SCHED_RR",
                                              "SCHED_BATCH", "SCHED_IDLE") if hasattr(os, n)}
        info["policy"] = names.get(policy, str(policy))
        info["priority"] = os.sched_getparam(0).sched_priority
    except (AttributeError, OSError) as exc:
        info["policy"] = f"unknown ({exc})"
    try:
        info["cpus"] = sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        info["cpus"] = None
    try:
        import resource  # noqa: PLC0415 (POSIX only)
        soft, _hard = resource.getrlimit(resource.RLIMIT_RTPRIO)
        info["rlimit_rtprio"] = soft if soft != resource.RLIM_INFINITY else "infinity"
    except (ImportError, AttributeError, OSError, ValueError):
        info["rlimit_rtprio"] = None
    return info


def bus_info_from(bus: Any, bus_config: Any) -> dict:
    """Interface/channel/bitrate of an open python-can bus (``bus.channel_info`` is the driver's
    own description) completed from the ``[bus]`` configuration."""
    return {"interface": bus_config.interface, "channel": bus_config.channel,
            "bitrate": bus_config.bitrate,
            "channel_info": getattr(bus, "channel_info", None) if bus is not None else None,
            "state": str(getattr(bus, "state", "")) if bus is not None else None}


def startup_report(config: Any, bus_info: Mapping[str, Any], rt_info: Mapping[str, Any]) -> dict:
    """One structured record of the software, configuration, data files, bus and scheduling."""
    source = getattr(config, "source", "<defaults>")
    config_file = Path(source) if source and not source.startswith("<") else None
    dbc_file = dbc_path()
    rcmap_file = rcmap_path()
    report = {
        "event": "startup",
        "schema": REPORT_SCHEMA,
        "unix_time_s": round(time.time(), 3),
        "host": socket.gethostname(),
        "pid": os.getpid(),
        "version": {
            "firmware_py": firmware_py.__version__,
            "python": platform.python_version(),
            "python_can": _package_version("python-can"),
            "cantools": _package_version("cantools"),
            "autosar_e2e": _package_version("autosar-e2e"),
        },
        "config": {
            "file": str(config_file) if config_file else None,
            "file_sha256": sha256_file(config_file) if config_file and config_file.is_file() else None,
            # the merged, validated configuration (defaults + file + overrides)
            "effective_sha256": getattr(config, "sha256", None),
            "mode": config.controller.default_mode,
            "period_s": config.runtime.period_s,
        },
        "dbc": {"file": str(dbc_file), "sha256": sha256_file(dbc_file)},
        "rcmap": {"file": str(rcmap_file) if rcmap_file.is_file() else None,
                  "sha256": sha256_file(rcmap_file) if rcmap_file.is_file() else None},
        "bus": dict(bus_info),
        "realtime": dict(rt_info),
        "argv": list(sys.argv),
    }
    return report


def report_line(report: Mapping[str, Any]) -> str:
    """The report as one JSON line (stable key order), for journald / a text log."""
    return json.dumps(report, sort_keys=True, separators=(",", ":"), default=str)


def log_startup(report: Mapping[str, Any], logger: logging.Logger | None = None) -> str:
    line = report_line(report)
    (logger or logging.getLogger("firmware_py.startup")).info("%s", line)
    return line


def write_sidecar(report: Mapping[str, Any], log_path: str | os.PathLike) -> Path:
    """Write the report as ``<log>.meta.json`` next to the CAN log (atomically)."""
    target = meta_path(log_path)
    target.parent.mkdir(parents=True, exist_ok=True)
    partial = target.with_name(target.name + ".part")
    partial.write_text(json.dumps(report, indent=2, sort_keys=True, default=str) + "\n", "utf-8")
    os.replace(partial, target)
    return target


def logging_info(log_path: str | os.PathLike | None, logging_config: Any) -> dict:
    """How the frame log is written: path, rotation and the writer queue's bound (a full queue
    drops frames, counted; a failing write is counted; neither ever stops the controller)."""
    return {"path": str(log_path) if log_path else None,
            "rotate_max_bytes": logging_config.rotate_max_bytes,
            "rotate_count": logging_config.rotate_count,
            "compress_rotated": logging_config.compress_rotated,
            "queue_frames": LOG_QUEUE_FRAMES}
