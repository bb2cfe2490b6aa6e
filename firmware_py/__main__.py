"""``python -m firmware_py VERB ...``: each verb is a thin layer over a library call."""
from __future__ import annotations

import importlib
import os
import sys

from firmware_py.config import ConfigError
from firmware_py.extras import report_missing_extra, version_line

VERBS = {
    "run": ("firmware_py.runner", "run the controller on a CAN bus (100 Hz)"),
    "config": ("firmware_py.config_cli", "print the effective, validated configuration"),
    "rcmap": ("firmware_py.kinematics.cli", "build, check or plot the roll-centre map"),
    "replay": ("firmware_py.replay", "replay a recorded CAN log through the controller"),
    "replay-batch": ("firmware_py.fleet", "replay many logs on a process pool or Dask cluster"),
    "monitor": ("firmware_py.monitor", "live terminal view of the controller on a bus"),
    "service": ("firmware_py.service", "print or install the systemd unit"),
    "calibrate-damper": ("firmware_py.damper_calibration", "fit the damper map to a damper dyno CSV"),
}


def usage() -> str:
    lines = ["usage: python -m firmware_py VERB [options]", "", "verbs:"]
    lines += [f"  {verb:<16} {text}" for verb, (_, text) in VERBS.items()]
    lines += ["", f"  {'--version':<16} print the version and exit"]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(usage())
        return 0 if argv else 2
    if argv[0] == "--version":
        print(version_line("susp-controller"))
        return 0
    verb, rest = argv[0], argv[1:]
    if verb not in VERBS:
        print(f"error: unknown verb {verb!r}\n{usage()}", file=sys.stderr)
        return 2
    try:
        module = importlib.import_module(VERBS[verb][0])
        return int(module.main(rest) or 0)
    except ImportError as exc:
        return report_missing_extra(f"'{verb}'", exc)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        # the reader went away (`... | head`): not an error of ours; keep the exit-time flush quiet
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    sys.exit(main())
