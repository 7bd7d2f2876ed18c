"""The sky index of the sources: HEALPix cells (nested) as an indexed integer column.

At ``ORDER`` = 10 a cell is 3.4 arcmin across (astropy-healpix ``pixel_resolution``),
so an arcminute cone touches a few cells. A cone of any radius is searched at a
coarser order where it covers some fifty cells; in the nested scheme a cell of
order k is the contiguous range of ``4**(ORDER - k)`` cells of order ``ORDER``,
so the query is a handful of ``hpx BETWEEN a AND b`` ranges on the index, and the
exact angular distance then filters the candidates.
"""
from __future__ import annotations

from functools import lru_cache

import astropy.units as u
import numpy as np
from astropy_healpix import HEALPix

ORDER = 10
_CELL0_DEG = 58.63   # pixel size at order 0 (sqrt of 4 pi / 12 sr): halves with each order


@lru_cache(maxsize=None)
def _grid(order: int) -> HEALPix:
    return HEALPix(nside=2 ** order, order="nested")


def cells(ra_deg, dec_deg) -> np.ndarray:
    """HEALPix cells at ``ORDER`` of directions (degrees); -1 where ra or dec is not finite."""
    ra, dec = np.asarray(ra_deg, float), np.asarray(dec_deg, float)
    ok = np.isfinite(ra) & np.isfinite(dec)
    out = np.full(ra.shape, -1, np.int64)
    if ok.any():
        out[ok] = _grid(ORDER).lonlat_to_healpix(ra[ok] * u.deg, dec[ok] * u.deg)
    return out


def search_order(radius_deg: float) -> int:
    """The order whose cells are a quarter to a half of the radius: some fifty cells, under ten ranges, per cone.

    Coarser cells fetch more candidates outside the cone; finer ones give more ranges to look up.
    """
    k = int(np.floor(np.log2(_CELL0_DEG / max(radius_deg, 1e-6)))) + 2
    return int(np.clip(k, 0, ORDER))


def cone_ranges(ra_deg: float, dec_deg: float, radius_deg: float) -> list[tuple[int, int]]:
    """Inclusive ranges of ``ORDER`` cells covering the cone (a superset: filter by distance after)."""
    k = search_order(radius_deg)
    hit = np.sort(_grid(k).cone_search_lonlat(ra_deg * u.deg, dec_deg * u.deg, radius_deg * u.deg))
    scale = 4 ** (ORDER - k)
    ranges = []
    for c in hit.tolist():
        lo, hi = c * scale, (c + 1) * scale - 1
        if ranges and ranges[-1][1] + 1 == lo:
            ranges[-1] = (ranges[-1][0], hi)
        else:
            ranges.append((lo, hi))
    return ranges


def separation_deg(ra1_deg, dec1_deg, ra2_deg, dec2_deg) -> np.ndarray:
    """Angular distance (Vincenty's formula: exact at every distance), degrees."""
    l1, b1, l2, b2 = (np.radians(np.asarray(a, float)) for a in (ra1_deg, dec1_deg, ra2_deg, dec2_deg))
    dl = l2 - l1
    num = np.hypot(np.cos(b2) * np.sin(dl), np.cos(b1) * np.sin(b2) - np.sin(b1) * np.cos(b2) * np.cos(dl))
    den = np.sin(b1) * np.sin(b2) + np.cos(b1) * np.cos(b2) * np.cos(dl)
    return np.degrees(np.arctan2(num, den))
