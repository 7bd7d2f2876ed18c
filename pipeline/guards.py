"""Checks of a scan before any stage works on it: one clear line instead of an error deep inside."""
from __future__ import annotations

import numpy as np

from pipeline.errors import PlateError

MIN_FINITE_FRACTION = 0.10  # below it a scan is mostly blank (NaN/inf): nothing sound can be measured
_ROWS = 512  # rows read at a time: a memory-mapped scan is never copied whole


def check_scan_values(image, source) -> float:
    """Raise PlateError when fewer than ``MIN_FINITE_FRACTION`` of the pixels are finite; the finite fraction.

    ``image`` is a 2-D array or any object with ``shape``, ``dtype`` and row
    slicing (``pipeline.io.ScaledImage``). Integer scans are finite by kind.
    """
    shape = tuple(getattr(image, "shape", ()))
    if len(shape) != 2 or min(shape) == 0:
        raise PlateError(source, f"the scan is not a 2-D image (shape {shape})")
    if np.dtype(image.dtype).kind in "iub":
        return 1.0
    finite = sum(int(np.isfinite(np.asarray(image[r:r + _ROWS])).sum()) for r in range(0, shape[0], _ROWS))
    frac = finite / float(shape[0] * shape[1])
    if frac < MIN_FINITE_FRACTION:
        raise PlateError(source, f"only {frac:.1%} of the scan's pixels are finite numbers (the rest NaN or "
                                 f"infinite): nothing to measure")
    return frac
