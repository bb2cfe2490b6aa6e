"""Which optional extra provides which module, and the one-line error when a verb needs one.

The base install (``pip install susp-controller``) carries only the controller's own
dependencies; the plant, the HIL harness, plots, the terminal monitor and some bus backends
need an extra. A verb that reaches for a missing one ends with exit 2 and a line naming the
``pip install`` that fixes it, never an ImportError traceback."""
from __future__ import annotations

import importlib
import sys

import firmware_py

PACKAGE = "susp-controller"
EXIT_USAGE = 2

# top-level module -> the extra that installs it
EXTRA_OF_MODULE = {
    "numba": "sim", "llvmlite": "sim", "scipy": "sim", "matplotlib": "sim", "tqdm": "sim",
    "casadi": "sim",
    "rich": "monitor",
    "msgpack": "udp",
    "asammdf": "mf4",
    "dask": "fleet", "distributed": "fleet",
}


def extra_for(exc: ImportError) -> str | None:
    """The extra that provides the module ``exc`` failed to import, or None if none does."""
    name = (getattr(exc, "name", None) or "").split(".")[0]
    return EXTRA_OF_MODULE.get(name)


def needs_extra(what: str, extra: str) -> str:
    return f"{what} needs the [{extra}] extra: pip install '{PACKAGE}[{extra}]'"


def missing_extra_line(what: str, extra: str) -> str:
    return f"error: {needs_extra(what, extra)}"


def report_missing_extra(what: str, exc: ImportError) -> int:
    """Print the fix for a missing optional module and return the usage exit code;
    re-raise an ImportError that no extra provides (a real bug, not a missing extra)."""
    extra = extra_for(exc)
    if extra is None:
        raise exc
    print(missing_extra_line(what, extra), file=sys.stderr)
    return EXIT_USAGE


def version_line(prog: str) -> str:
    return f"{prog} {firmware_py.__version__}"


def plant_main() -> int:
    """``susp-plant``: ``python -m plant_sim``, whose package needs the [sim] extra on import;
    ``--version`` and the missing-extra line work without it."""
    argv = sys.argv[1:]
    if argv[:1] == ["--version"]:
        print(version_line("susp-plant"))
        return 0
    try:
        module = importlib.import_module("plant_sim.__main__")
    except ImportError as exc:
        return report_missing_extra("'susp-plant'", exc)
    return int(module.main(argv) or 0)
