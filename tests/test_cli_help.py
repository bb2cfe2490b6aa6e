"""Every option of every command has help text: read from each verb's real ``-h`` output."""
from __future__ import annotations

import contextlib
import io
import re

import pytest

import firmware_py.__main__ as controller_cli
import hil.__main__ as hil_cli
import plant_sim.__main__ as plant_cli

VERBS = ([(controller_cli.main, verb) for verb in controller_cli.VERBS]
         + [(hil_cli.main, verb) for verb in ("run", "compare", "demo", "bound", "join", "bench", "vcan-vm")]
         + [(plant_cli.main, verb) for verb in ("tracks", "modes", "calibrate", "run", "damper-dyno")])
# argparse's help layout: a section heading ("options:"), then entries indented by 2 (4 for
# sub-commands); an entry's help follows after two or more spaces or on the next, deeper line.
HEADING = re.compile(r"^\S.*:$")
ENTRY = re.compile(r"^( {2,6})(-\S.*?|[a-z][\w-]*)(\s{2,}\S.*)?$")


def help_text(main, verb: str) -> str:
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit) as info:
        main([verb, "-h"])
    assert info.value.code in (0, None)
    return out.getvalue()


def entries_without_help(text: str) -> list[str]:
    lines = text.splitlines()
    missing, in_section = [], False
    for i, line in enumerate(lines):
        if HEADING.match(line) and not line.startswith("usage"):
            in_section = True
            continue
        if not line.strip():
            in_section = False
            continue
        match = ENTRY.match(line) if in_section else None
        if match is None or match.group(3):
            continue
        following = lines[i + 1] if i + 1 < len(lines) else ""
        if following.strip() and len(following) - len(following.lstrip()) > len(match.group(1)):
            continue
        missing.append(line.strip())
    return missing


def test_the_checker_finds_an_option_without_help():
    assert entries_without_help("options:\n  -h, --help  show this\n  --seed SEED\n  --out OUT   where\n") == ["--seed SEED"]
    assert entries_without_help("options:\n  --status-file STATUS_FILE\n                        the file\n") == []


@pytest.mark.parametrize("main, verb", VERBS, ids=[f"{m.__module__.split('.')[0]}-{v}" for m, v in VERBS])
def test_every_option_has_help_text(main, verb):
    assert entries_without_help(help_text(main, verb)) == []
