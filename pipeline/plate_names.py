"""A plate file's name: its format suffix and its stem (the name of its reduction folder).

Apart from ``io`` (which reads the plates) so that naming a plate loads no
reader: ``batch`` checks a whole archive's folders by name before it starts
its workers, and astropy with the FITS and table readers is half a second.
"""
from __future__ import annotations

from pathlib import Path

FITS_SUFFIXES = (".fits", ".fit", ".fts", ".fits.fz", ".fit.fz", ".fts.fz")  # .fz: fpack's tile compression
IMAGE_SUFFIXES = FITS_SUFFIXES + (".tif", ".tiff")
LIST_SUFFIXES = (".csv", ".ecsv")
PLATE_SUFFIXES = IMAGE_SUFFIXES + LIST_SUFFIXES


def plate_suffix(path) -> str:
    """The plate-format suffix of a file name, lower case: ``.fits.fz`` for ``P001.fits.fz``, else the last."""
    name = Path(path).name.lower()
    known = [s for s in PLATE_SUFFIXES if name.endswith(s) and len(name) > len(s)]
    return max(known, key=len) if known else Path(name).suffix


def plate_stem(path) -> str:
    """The plate's name: the file name without its plate suffix (``P001`` of ``P001.fits.fz``)."""
    name = Path(path).name
    suffix = plate_suffix(name)
    return name[: len(name) - len(suffix)] if suffix else name
