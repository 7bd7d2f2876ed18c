"""Config checking shared by the design kinds: numbers, known keys, defaults filled in."""
from __future__ import annotations

import math

from pipeline.errors import ConfigError

REQUIRED = object()


def number(src, where, value, lo=-math.inf, hi=math.inf, open_lo=False) -> float:
    """A finite number in [lo, hi] (or (lo, hi]), else a ConfigError naming the key."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(src, f"{where} must be a number, got {value!r}")
    value = float(value)
    if value < lo or value > hi or (open_lo and value == lo):
        rng = f"{'(' if open_lo else '['}{lo:g}, {hi:g}]"
        raise ConfigError(src, f"{where} must be in {rng}, got {value:g}")
    return value


def check_keys(src, where, data, allowed, required=()) -> None:
    """``data`` is a mapping with only ``allowed`` keys and every ``required`` one."""
    if not isinstance(data, dict):
        raise ConfigError(src, f"{where} must be a mapping, got {data!r}")
    unknown = sorted(set(map(str, data)) - set(allowed))
    if unknown:
        raise ConfigError(src, f"{where}: unknown key(s) {', '.join(unknown)}; known: {', '.join(sorted(allowed))}")
    for k in required:
        if data.get(k) is None:
            raise ConfigError(src, f"{where}: missing key '{k}'")


def fill_keys(src, data: dict, keys: dict) -> dict:
    """Values of ``keys`` ({key: (types, default or REQUIRED, meaning)}) from ``data``, type-checked.

    A key that accepts float and also a mapping (a law) keeps its mapping.
    """
    cfg = {}
    for key, (types, default, _) in keys.items():
        v = data.get(key)
        if v is None:
            if default is REQUIRED:
                raise ConfigError(src, f"missing required key '{key}'")
            cfg[key] = default
        elif float in types and not isinstance(v, dict):
            cfg[key] = number(src, key, v)
        elif int in types:
            if isinstance(v, bool) or not isinstance(v, int):
                raise ConfigError(src, f"key '{key}' must be an integer, got {v!r}")
            cfg[key] = v
        elif not isinstance(v, types):
            raise ConfigError(src, f"key '{key}' must be {' or '.join(t.__name__ for t in types)}, got {v!r}")
        else:
            cfg[key] = v
    return cfg


def undetermined_markdown(result: dict) -> list:
    """Markdown lines listing, per variant, the unknowns shown as "-" and why (empty when none)."""
    und = [(v["variant"], n, v["reasons"][n]) for v in result["variants"] for n in v["undetermined"]]
    if not und:
        return []
    return ["", "## Undetermined (\"-\")", ""] + [f"- {var}: {n}: {why}" for var, n, why in und]
