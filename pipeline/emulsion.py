"""What the plate's emulsion shows: catalogue Hp and B-V to the plate's magnitude.

The camera config's ``mag_limit`` is in this magnitude, so that the catalogue
stars chosen for a plate are those a blue-sensitive (or other) emulsion
recorded, the B-V colour entering the cut.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Emulsion:
    """Linear colour transformation from catalogue Hp and B-V to the plate's magnitude.

    ``m = Hp + colour_coeff (B - V) + zero_mag``; stars without B-V get ``bv_default``.

    The default is a blue (unfiltered, "photographic") emulsion:
    ``Hp - V ~= 0.2 (B - V)`` over ``0 < B-V < 1.2`` (Bessell 2000, PASP 112,
    961, Table 2, within 0.03 mag) and the international photographic
    magnitude ``m_pg ~= B - 0.11``, hence ``m_pg ~= Hp + 0.8 (B - V) - 0.11``.
    ``colour_coeff=0, zero_mag=0`` selects on Hp itself; ``colour_coeff=-0.2``
    gives ~V (a yellow-filtered, orthochromatic plate).
    """

    colour_coeff: float = 0.8
    zero_mag: float = -0.11
    bv_default: float = 0.6

    def key(self) -> str:
        return f"k{self.colour_coeff:g}z{self.zero_mag:g}b{self.bv_default:g}"


BLUE = Emulsion()


def emulsion_magnitude(hp_mag, bv_mag, emulsion: Emulsion = BLUE) -> np.ndarray:
    """Magnitude on the plate's emulsion of catalogue stars, mag (see :class:`Emulsion`)."""
    bv = np.where(np.isfinite(bv_mag), bv_mag, emulsion.bv_default)
    return np.asarray(hp_mag, float) + emulsion.colour_coeff * bv + emulsion.zero_mag
