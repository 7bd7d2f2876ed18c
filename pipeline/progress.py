"""Progress bars of the long steps (tqdm), for the drivers; the algorithms only call back.

An algorithm that takes long accepts ``progress=None``, a callable
``progress(done, total)`` it calls after each unit of work, and prints
nothing itself. A driver (a command, the report) passes :func:`callback`,
which draws a tqdm bar on stderr when stderr is a terminal and stays quiet
otherwise (tqdm's ``disable=None``: logs of ``make -j``, batch workers and
tests get no bar).
"""
from __future__ import annotations

import sys
from typing import Callable, Iterable

from tqdm import tqdm


def bar(total: int | None = None, desc: str = "", unit: str = "it", *, enabled: bool | None = None,
        file=None) -> tqdm:
    """A tqdm bar on stderr; ``enabled=None``: shown only when the stream is a terminal."""
    return tqdm(total=total, desc=desc, unit=unit, file=file or sys.stderr, leave=False, dynamic_ncols=True,
                disable=None if enabled is None else not enabled, mininterval=0.2)


def callback(desc: str, unit: str = "it", *, enabled: bool | None = None, file=None) -> Callable[[int, int], None]:
    """A ``progress(done, total)`` callable drawing one bar, opened at the first call, closed at done == total."""
    state: dict = {}

    def progress(done: int, total: int) -> None:
        b = state.get("bar")
        if b is None or b.total != total:
            if b is not None:
                b.close()
            b = state["bar"] = bar(total, desc, unit, enabled=enabled, file=file)
        b.update(done - b.n)
        if done >= total:
            b.close()
            state.pop("bar", None)

    return progress


def iterate(items: Iterable, desc: str, unit: str = "it", *, total: int | None = None,
            enabled: bool | None = None, file=None):
    """``items`` with a bar (for a driver's own loop)."""
    if total is None and hasattr(items, "__len__"):
        total = len(items)
    with bar(total, desc, unit, enabled=enabled, file=file) as b:
        for x in items:
            yield x
            b.update(1)
