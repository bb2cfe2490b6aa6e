"""The vocabulary of the configuration schema: the error a bad value raises and the field helper
that carries a value's limits.

A leaf module (standard library only), so that every module contributing a configuration section
(``firmware_py.config``, ``firmware_py.kinematics.geometry``) can import it without importing
each other.
"""
from __future__ import annotations

from dataclasses import field
from typing import Any


class ConfigError(ValueError):
    """A configuration value is missing, of the wrong type or out of its allowed range."""

    def __init__(self, key: str, value: Any, allowed: str):
        self.key, self.value, self.allowed = key, value, allowed
        super().__init__(f"configuration error: {key} = {value!r}: {allowed}")


def spec(lo: float | None = None, hi: float | None = None, *, choices: tuple | None = None,
         length: int | None = None, doc: str = "") -> Any:
    """A required field with limits (no default: the shipped TOML is the single place of defaults)."""
    return field(metadata={"lo": lo, "hi": hi, "choices": choices, "length": length, "doc": doc})
