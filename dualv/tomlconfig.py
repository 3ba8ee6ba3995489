"""Validated TOML configuration values, shared by the robot description and the controller
configuration.

A value in a file may be plain (``mass = 1.2``) or an inline table
``{ value = ..., unit = "...", source = "...", note = "..." }``. :func:`unwrap` returns the
value and its source; :func:`check` validates it against a kind and returns an error text that
names the expectation; problems are collected and reported together by :func:`format_problems`.
"""

from __future__ import annotations

import difflib
import math
import tomllib
from pathlib import Path
from typing import Any

from user_errors import ConfigError

#: Where a value comes from.
SOURCES = ("paper", "assumed", "derived", "tuned", "user")


def get_table(data: dict[str, Any], dotted: str):
    node: Any = data
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            return None
        node = node[part]
    return node


def unwrap(entry: Any) -> tuple[Any, str, str | None]:
    """(value, source, error) from a plain value or a {value, unit, source, note} table."""
    if isinstance(entry, dict):
        extra = set(entry) - {"value", "unit", "source", "note"}
        if "value" not in entry:
            return None, "", "an inline table needs a 'value' key"
        if extra:
            return None, "", f"unknown keys {sorted(extra)} (allowed: value, unit, source, note)"
        src = entry.get("source", "user")
        if src not in SOURCES:
            return None, "", f"source = {src!r}: must be one of {', '.join(SOURCES)}"
        return entry["value"], src, None
    return entry, "user", None


def is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def check(kind: str, raw: Any, unit: str) -> tuple[Any, str | None]:
    u = unit_text(unit)
    if kind in ("pos", "nonneg", "frac"):
        if not is_number(raw):
            return None, f"must be a finite number{u}"
        x = float(raw)
        if kind == "pos" and not x > 0:
            return None, f"must be positive{u}"
        if kind == "nonneg" and x < 0:
            return None, f"must not be negative{u}"
        if kind == "frac" and not 0.0 <= x <= 1.0:
            return None, "must be between 0 and 1"
        return x, None
    if kind == "int_pos":
        if not isinstance(raw, int) or isinstance(raw, bool) or raw <= 0:
            return None, "must be a positive integer"
        return int(raw), None
    if kind == "str":
        if not isinstance(raw, str):
            return None, "must be a string"
        return raw, None
    if kind in ("vec2", "vec3", "range2"):
        n = {"vec2": 2, "vec3": 3, "range2": 2}[kind]
        if not isinstance(raw, list) or len(raw) != n or not all(is_number(x) for x in raw):
            return None, f"must be a list of {n} finite numbers{u}"
        vals = [float(x) for x in raw]
        if kind == "range2" and not vals[0] < vals[1]:
            return None, "must be [low, high] with low < high"
        return vals, None
    if kind == "base4x2":
        if (
            not isinstance(raw, list)
            or len(raw) != 4
            or not all(isinstance(r, list) and len(r) == 2 and all(is_number(x) for x in r) for r in raw)
        ):
            return None, "must be four [x, y] pairs of finite numbers (m), one per leg"
        return [[float(x) for x in r] for r in raw], None
    if kind == "sign4":
        if not isinstance(raw, list) or len(raw) != 4 or not all(x in (-1, 1) and not isinstance(x, bool) for x in raw):
            return None, "must be four values, each -1 or +1 (one per leg)"
        return [int(x) for x in raw], None
    if kind == "posint4":
        if not isinstance(raw, list) or len(raw) != 4 or not all(isinstance(x, int) and not isinstance(x, bool) and x > 0 for x in raw):
            return None, "must be four positive integers (one per joint)"
        return [int(x) for x in raw], None
    if kind == "int4":
        if not isinstance(raw, list) or len(raw) != 4 or not all(isinstance(x, int) and not isinstance(x, bool) for x in raw):
            return None, "must be four integers (one per joint)"
        return [int(x) for x in raw], None
    raise AssertionError(kind)


def kind_text(kind: str) -> str:
    return {
        "pos": "a positive number",
        "nonneg": "a non-negative number",
        "frac": "a number in [0, 1]",
        "int_pos": "a positive integer",
        "str": "a string",
        "vec2": "two numbers",
        "vec3": "three numbers",
        "range2": "[low, high]",
        "base4x2": "four [x, y] pairs",
        "sign4": "four signs (-1 or +1)",
        "int4": "four integers",
        "posint4": "four positive integers",
    }[kind]


def unit_text(unit: str) -> str:
    return f" ({unit})" if unit else ""


def suggest(key: str, candidates) -> str:
    close = difflib.get_close_matches(key, list(candidates), n=1)
    return f"; did you mean {close[0]!r}?" if close else ""


def format_problems(what: str, problems: list[str]) -> str:
    if len(problems) == 1:
        return f"{what}: {problems[0]}"
    lines = "\n".join(f"  - {p}" for p in problems)
    return f"{what}: {len(problems)} problems:\n{lines}"


def load_toml(path, what: str, hint: str) -> dict[str, Any]:
    """Parse a TOML file, with errors that name the file and say what to do (``hint``)."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{what} {p}: no such file ({hint})")
    try:
        return tomllib.loads(p.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{what} {p}: not valid TOML: {exc}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{what} {p}: not a text (UTF-8) file") from None
