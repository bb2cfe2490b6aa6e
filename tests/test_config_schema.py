"""``config --schema``: the JSON Schema is the loader's own spec, so both accept the same files."""
from __future__ import annotations

import json
import math

import pytest

from firmware_py.__main__ import main
from firmware_py.config import ConfigError, _default_tables, json_schema, load_config


def _violations(schema: dict, value, where: str = "") -> list[str]:
    """The subset of JSON Schema the generator emits, checked by hand (no validator dependency)."""
    kind = schema.get("type")
    if kind == "object" and "properties" not in schema:    # a free table: [bus.kwargs]
        if not isinstance(value, dict):
            return [f"{where}: not a table"]
        kinds = schema["additionalProperties"]["type"]
        return [f"{where}.{k}: not a scalar" for k, x in value.items()
                if all(_violations({"type": t}, x) for t in kinds)]
    if kind == "object":
        if not isinstance(value, dict):
            return [f"{where}: not a table"]
        out = [f"{where}.{k}: unknown" for k in value if k not in schema["properties"]]
        for k, v in value.items():
            if k in schema["properties"]:
                out += _violations(schema["properties"][k], v, f"{where}.{k}")
        return out
    if kind == "array":
        if not isinstance(value, list):
            return [f"{where}: not an array"]
        out = [] if schema.get("minItems", 0) <= len(value) <= schema.get("maxItems", math.inf) else [f"{where}: length"]
        for i, v in enumerate(value):
            out += _violations(schema["items"], v, f"{where}[{i}]")
        return out
    checks = {"boolean": lambda v: isinstance(v, bool), "string": lambda v: isinstance(v, str),
              "integer": lambda v: isinstance(v, int) and not isinstance(v, bool),
              "number": lambda v: isinstance(v, (int, float)) and not isinstance(v, bool)}
    if not checks[kind](value):
        return [f"{where}: not {kind}"]
    if "enum" in schema and value not in schema["enum"]:
        return [f"{where}: not in enum"]
    if kind in ("integer", "number") and not (schema.get("minimum", -math.inf) <= value <= schema.get("maximum", math.inf)):
        return [f"{where}: out of range"]
    return []


def _leaves(schema: dict, path=()):
    for name, sub in schema["properties"].items():
        if sub["type"] == "object" and "properties" in sub:
            yield from _leaves(sub, path + (name,))
        else:
            yield path + (name,), sub


def _nested(path, value) -> dict:
    out = value
    for name in reversed(path):
        out = {name: out}
    return out


def test_schema_covers_exactly_the_shipped_keys_and_accepts_the_defaults():
    schema = json_schema()
    defaults = _default_tables()
    assert _violations(schema, defaults) == []
    assert set(schema["properties"]) == set(defaults)
    for path, leaf in _leaves(schema):
        value = defaults
        for name in path:
            value = value[name]
        assert leaf["default"] == value, path


def test_a_value_the_schema_refuses_the_loader_refuses():
    schema = json_schema()
    checked = 0
    for path, leaf in _leaves(schema):
        bad = []
        if "maximum" in leaf:
            bad.append(leaf["maximum"] * 2 + 1)
        if "minimum" in leaf:
            bad.append(leaf["minimum"] * 2 - 1 if leaf["minimum"] <= 0 else leaf["minimum"] / 2 - 1)
        if "enum" in leaf:
            bad.append("no-such-choice")
        if leaf["type"] == "boolean":
            bad.append("yes")
        for value in bad:
            if leaf["type"] == "integer":
                value = int(value) if not isinstance(value, str) else value
            assert _violations(leaf, value), (path, value)
            with pytest.raises(ConfigError):
                load_config(None, overrides=_nested(path, value))
            checked += 1
    assert checked > 50


def test_unknown_key_is_refused_by_both():
    overrides = {"bus": {"no_such_key": 1}}
    assert _violations(json_schema(), overrides)
    with pytest.raises(ConfigError):
        load_config(None, overrides=overrides)


def test_config_schema_verb_prints_the_schema(capsys):
    assert main(["config", "--schema"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed == json_schema()
    assert printed["$schema"].startswith("https://json-schema.org/")


def test_the_bus_table_takes_any_python_can_interface_and_free_keyword_arguments():
    import can
    schema = json_schema()["properties"]["bus"]["properties"]
    assert set(schema["interface"]["enum"]) == {""} | set(can.VALID_INTERFACES)
    assert {"channel", "bitrate", "fd", "data_bitrate", "kwargs"} <= set(schema)
    good = {"bus": {"interface": "pcan", "channel": "PCAN_USBBUS1", "fd": True, "data_bitrate": 2_000_000,
                    "kwargs": {"auto_reset": True, "app_name": "x", "serial": 12, "t": 0.5}}}
    assert _violations(json_schema(), good) == []
    bus = load_config(None, overrides=good).bus
    assert (bus.interface, bus.fd, bus.data_bitrate) == ("pcan", True, 2_000_000)
    assert bus.kwargs == good["bus"]["kwargs"]
    for bad in ({"interface": "no-such-adapter"}, {"kwargs": {"serial": [1, 2]}}, {"kwargs": 3}):
        assert _violations(json_schema(), {"bus": bad}), bad
        with pytest.raises(ConfigError):
            load_config(None, overrides={"bus": bad})
