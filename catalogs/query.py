"""Cone queries on a catalogue: a k-d tree on unit vectors of the catalogue positions.

Positions are those *at the catalogue epoch* (J1991.25 for HIP2). A star
moves by at most ``max|pm| * |dt|`` between that epoch and a plate's; pass
``epoch_jyear`` to :meth:`ConeIndex.cone` to widen the cone by exactly that
excursion (for HIP2: 10.36 arcsec/yr, Barnard's star, i.e. 0.1 deg over
35 years), so that no star inside the cone at the plate epoch is missed. The
caller then trims with the observed places.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from catalogs.catalog import Catalog


def unit_vectors(ra_deg, dec_deg) -> np.ndarray:
    """Unit vectors (N, 3) of equatorial directions given in degrees."""
    ra = np.radians(np.asarray(ra_deg, dtype=np.float64))
    dec = np.radians(np.asarray(dec_deg, dtype=np.float64))
    cd = np.cos(dec)
    return np.stack([cd * np.cos(ra), cd * np.sin(ra), np.sin(dec)], axis=-1)


def angular_separation_deg(ra1_deg, dec1_deg, ra2_deg, dec2_deg) -> np.ndarray:
    """Great-circle separation in degrees (Vincenty's formula, exact at all angles)."""
    ra1, dec1, ra2, dec2 = (np.radians(np.asarray(a, dtype=np.float64))
                            for a in (ra1_deg, dec1_deg, ra2_deg, dec2_deg))
    dra = ra2 - ra1
    num = np.hypot(np.cos(dec2) * np.sin(dra),
                   np.cos(dec1) * np.sin(dec2) - np.sin(dec1) * np.cos(dec2) * np.cos(dra))
    den = np.sin(dec1) * np.sin(dec2) + np.cos(dec1) * np.cos(dec2) * np.cos(dra)
    return np.degrees(np.arctan2(num, den))


class ConeIndex:
    """Spatial index of a catalogue for cone searches.

    Parameters
    ----------
    cat : Catalog
        The catalogue; the index keeps a reference to it (do not mutate it).
    """

    def __init__(self, cat: Catalog):
        self.cat = cat
        self._xyz = unit_vectors(cat.ra_deg, cat.dec_deg)
        self._tree = cKDTree(self._xyz)
        pm = np.hypot(cat.pmra_masyr, cat.pmdec_masyr)
        # largest proper motion (deg/yr), for padding a cone to another epoch
        self.max_pm_degyr = float(np.nanmax(pm)) / 3.6e6 if len(cat) else 0.0

    def __len__(self) -> int:
        return len(self.cat)

    def indices(self, ra_deg, dec_deg, radius_deg, mag_max=None, epoch_jyear=None) -> np.ndarray:
        """Row numbers of the cone's stars, sorted by magnitude (brightest first).

        Parameters and padding as for :meth:`cone`.
        """
        radius = float(radius_deg)
        if epoch_jyear is not None and len(self.cat):
            dt = np.nanmax(np.abs(float(epoch_jyear) - self.cat.epoch_jyear))
            radius += self.max_pm_degyr * float(dt)
        if radius < 0:
            raise ValueError("radius_deg must be >= 0")
        # chord length of the cone's half-angle; beyond 180 deg the whole sphere
        chord = 2.0 * np.sin(np.radians(min(radius, 180.0)) / 2.0)
        centre = unit_vectors(ra_deg, dec_deg)
        # a hair of extra chord so that a star exactly on the rim is not lost to rounding
        idx = np.asarray(self._tree.query_ball_point(centre, chord * (1 + 1e-12) + 1e-15),
                         dtype=np.int64)
        if mag_max is not None:
            idx = idx[self.cat.mag[idx] <= float(mag_max)]
        order = np.lexsort((self.cat.id[idx], self.cat.mag[idx]))
        return idx[order]

    def cone(self, ra_deg, dec_deg, radius_deg, mag_max=None, epoch_jyear=None) -> Catalog:
        """The catalogue rows within a cone, brighter than a limit, sorted by magnitude.

        Parameters
        ----------
        ra_deg, dec_deg : float
            Centre of the cone, ICRS, degrees.
        radius_deg : float
            Half-angle of the cone, degrees (>= 180 selects the whole sky).
        mag_max : float, optional
            Keep rows with ``mag <= mag_max`` (rows with nan magnitude are
            then dropped).
        epoch_jyear : float, optional
            Epoch at which the stars should lie in the cone: the radius is
            widened by the largest proper-motion excursion between the
            catalogue epoch(s) and this one. Without it the cone applies to
            the positions at the catalogue epoch.

        Returns
        -------
        Catalog
            The selected rows, ascending magnitude (ties by id).
        """
        return self.cat.subset(self.indices(ra_deg, dec_deg, radius_deg, mag_max, epoch_jyear))
