"""``python -m firmware_py config [--config FILE] --json`` | ``config --schema``."""
from __future__ import annotations

import argparse
import json

from firmware_py.config import json_schema, load_config


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="python -m firmware_py config",
                                     description="Print the effective, validated configuration.")
    parser.add_argument("--config", help="TOML file merged over the shipped defaults")
    parser.add_argument("--json", action="store_true", help="print JSON (the only format)")
    parser.add_argument("--schema", action="store_true",
                        help="print the JSON Schema of a configuration file (for editors' TOML validation)")
    args = parser.parse_args(argv)
    if args.schema:
        print(json.dumps(json_schema(), indent=2))
        return 0
    cfg = load_config(args.config)
    print(cfg.to_json())
    return 0
