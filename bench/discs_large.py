"""Variance factor of saturated discs' centroid errors on the 1975-like plate, per seed.

    .venv/bin/python bench/discs_large.py 3 4 5 6

For each seed, ``tests/detect/test_saturated.old_plate(seed)`` is detected; the catalogue discs with a kept
detection within 3 px are compared with their rendered positions. Printed: the variance factor (mean
squared pull per coordinate) of all of them, of the isolated ones (the test's rule), of the unblended
(no other star brighter than 10.5 inside the disc or 3 px beyond its rim) and of those 30-70 px across,
and of the blended ones.
"""
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

import numpy as np  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402

from pipeline.detect import detect_stars  # noqa: E402
from detect.test_saturated import N_CAT, PIX_UM, _isolated, old_plate  # noqa: E402


def blended(col, row, mag, disc):
    """Catalogue discs with another star brighter than mag 10.5 inside the disc or 3 px beyond its rim."""
    return np.array([np.any((np.hypot(col - col[i], row - row[i]) < disc[i] / 2 + 3) & (mag < 10.5)
                            & (np.arange(len(col)) != i)) for i in range(N_CAT)])


def match(tab, col, row):
    """Kept detections within 3 px of the catalogue discs: ``(m, jj)``, ``m`` over the N_CAT, ``jj`` table rows."""
    k = np.flatnonzero(~np.asarray(tab["artefact"]) & ~np.asarray(tab["edge"]))
    d, j = cKDTree(np.column_stack([np.asarray(tab["col"])[k], np.asarray(tab["row"])[k]])).query(
        np.column_stack([col[:N_CAT], row[:N_CAT]]))
    m = d < 3.0
    return m, k[j[m]]


def main(seeds):
    for seed in seeds:
        t0 = time.perf_counter()
        counts, col, row, mag, info = old_plate(seed)
        tab = detect_stars(counts, pixsize_um=PIX_UM, polarity="auto")
        m, jj = match(tab, col, row)
        dx, dy = np.asarray(tab["col"])[jj] - col[:N_CAT][m], np.asarray(tab["row"])[jj] - row[:N_CAT][m]
        sx, sy = (np.asarray(tab[c])[jj] / PIX_UM for c in ("sigma_x_um", "sigma_y_um"))
        p = np.r_[dx / sx, dy / sy]
        disc = info["disc_px"]
        two = lambda a: np.r_[a[:N_CAT][m], a[:N_CAT][m]]  # noqa: E731
        iso, ub = two(_isolated(col, row, mag, disc)), two(~blended(col, row, mag, disc))
        big = two((disc >= 30) & (disc <= 70))
        vf = lambda s: f"{int(s.sum()) // 2} discs, {np.mean(p[s] ** 2):.3f}"  # noqa: E731
        print(f"seed {seed}: all {vf(np.ones_like(p, bool))}; isolated {vf(iso)}; unblended {vf(ub)}; "
              f"unblended 30-70 px {vf(ub & big)}; blended {vf(~ub)}; |pull| > 4: {np.mean(np.abs(p) > 4):.3f} "
              f"({time.perf_counter() - t0:.0f} s)", flush=True)


if __name__ == "__main__":
    main([int(a) for a in sys.argv[1:]] or [3, 4, 5, 6])
