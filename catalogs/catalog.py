"""The in-memory star catalogue and its numpy (.npz) storage.

Columns (all numpy arrays of one length, sorted by ``id`` on build):

=============  ==========================================================
id             int64 catalogue number (HIP for Hipparcos-2)
ra_deg         ICRS right ascension at ``epoch_jyear``, degrees
dec_deg        ICRS declination at ``epoch_jyear``, degrees
epoch_jyear    epoch of the positions, Julian years (1991.25 for HIP2)
plx_mas        parallax, mas
pmra_masyr     proper motion in RA times cos(dec), mas/yr
pmdec_masyr    proper motion in Dec, mas/yr
rv_kms         radial velocity, km/s (0 where unknown)
mag            magnitude (Hp for HIP2), mag
bv             B-V colour index, mag (nan where unknown)
e_ra_mas ...   standard errors: e_ra_mas (times cos dec), e_dec_mas,
               e_plx_mas, e_pmra_masyr, e_pmdec_masyr
=============  ==========================================================
"""
from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

COLUMNS = (
    "id", "ra_deg", "dec_deg", "epoch_jyear", "plx_mas", "pmra_masyr", "pmdec_masyr",
    "rv_kms", "mag", "bv", "e_ra_mas", "e_dec_mas", "e_plx_mas", "e_pmra_masyr",
    "e_pmdec_masyr",
)


@dataclass
class Catalog:
    id: np.ndarray
    ra_deg: np.ndarray
    dec_deg: np.ndarray
    epoch_jyear: np.ndarray
    plx_mas: np.ndarray
    pmra_masyr: np.ndarray
    pmdec_masyr: np.ndarray
    rv_kms: np.ndarray
    mag: np.ndarray
    bv: np.ndarray
    e_ra_mas: np.ndarray
    e_dec_mas: np.ndarray
    e_plx_mas: np.ndarray
    e_pmra_masyr: np.ndarray
    e_pmdec_masyr: np.ndarray
    name: str = "catalog"

    def __len__(self) -> int:
        return len(self.id)

    def subset(self, index) -> "Catalog":
        """A new catalogue of the rows selected by a boolean mask or an index array."""
        cols = {c: getattr(self, c)[index] for c in COLUMNS}
        return Catalog(name=self.name, **cols)

    def save(self, path) -> Path:
        """Write the catalogue as an uncompressed .npz (memory-friendly, fast to load)."""
        from pipeline.files import write_file

        return write_file(path, lambda tmp: np.savez(tmp, name=np.array(self.name),
                                                     **{c: getattr(self, c) for c in COLUMNS}))

    @classmethod
    def load(cls, path) -> "Catalog":
        with np.load(path, allow_pickle=False) as z:
            cols = {c: z[c] for c in COLUMNS}
            name = str(z["name"]) if "name" in z else Path(path).stem
        return cls(name=name, **cols)


assert tuple(f.name for f in fields(Catalog) if f.name != "name") == COLUMNS
