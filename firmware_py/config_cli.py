"""``python -m firmware_py config [--config FILE] --json``."""
from __future__ import annotations

import argparse

from firmware_py.config import load_config


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="python -m firmware_py config",
                                     description="Print the effective, validated configuration.")
    parser.add_argument("--config", help="TOML file merged over the shipped defaults")
    parser.add_argument("--json", action="store_true", help="print JSON (the only format)")
    args = parser.parse_args(argv)
    cfg = load_config(args.config)
    print(cfg.to_json())
    return 0
