"""Config checking of the design kinds: the shared validator (pipeline/schema.py) and the design's own lists."""
from __future__ import annotations

from pipeline.schema import REQUIRED, check_keys, fill_keys, number  # noqa: F401  (the one validator)


def undetermined_markdown(result: dict) -> list:
    """Markdown lines listing, per variant, the unknowns shown as "-" and why (empty when none)."""
    und = [(v["variant"], n, v["reasons"][n]) for v in result["variants"] for n in v["undetermined"]]
    if not und:
        return []
    return ["", "## Undetermined (\"-\")", ""] + [f"- {var}: {n}: {why}" for var, n, why in und]
