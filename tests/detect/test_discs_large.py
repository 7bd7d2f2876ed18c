"""Saturated discs 30-70 px across with photographic halos: the centre of the disc and errors that mean it.

The plate is ``tests/detect/test_saturated.old_plate`` (the project's simulator, the 1975-like config) at a
seed not used to shape the error model (3 and 4 were; 5 was checked). The truth is the star's rendered
position; the variance factor is the mean of the squared pulls per coordinate.
"""
import numpy as np
import pytest
from scipy.spatial import cKDTree

from pipeline.detect import detect_stars
from detect.test_saturated import N_CAT, PIX_UM, _isolated, old_plate

SEED = 6


@pytest.fixture(scope="module")
def measured():
    counts, col, row, mag, info = old_plate(SEED)
    tab = detect_stars(counts, pixsize_um=PIX_UM, polarity="auto")
    kept = np.flatnonzero(~np.asarray(tab["artefact"]) & ~np.asarray(tab["edge"]))
    d, j = cKDTree(np.column_stack([np.asarray(tab["col"])[kept], np.asarray(tab["row"])[kept]])).query(
        np.column_stack([col[:N_CAT], row[:N_CAT]]))
    disc = info["disc_px"]
    # a star brighter than 10.5 inside the disc (or 3 px beyond its rim) makes one image with it: its light
    # moves the centre along the line between them, which no shape of the contour reveals (the shifted
    # exponential wing is to first order a pure shift); such blends are counted apart
    others = np.arange(len(col))
    blended = np.array([np.any((np.hypot(col - col[i], row - row[i]) < disc[i] / 2 + 3) & (mag < 10.5)
                               & (others != i)) for i in range(N_CAT)])
    jj = kept[j]
    return {"d": d, "dx": np.asarray(tab["col"])[jj] - col[:N_CAT], "dy": np.asarray(tab["row"])[jj] - row[:N_CAT],
            "sx": np.asarray(tab["sigma_x_um"])[jj] / PIX_UM, "sy": np.asarray(tab["sigma_y_um"])[jj] / PIX_UM,
            "sat": np.asarray(tab["saturated"])[jj], "disc": disc[:N_CAT], "blended": blended,
            "isolated": _isolated(col, row, mag, disc)}


def test_large_discs_are_found_at_their_centre(measured):
    m = measured
    big = (m["disc"] >= 30) & (m["disc"] <= 70)
    iso = big & m["isolated"]
    assert iso.sum() >= 30
    # the disc's centre, not a bump on it (bumps of a flat top lay 7-16 px from it on the real plate); discs
    # whose wings join a neighbour's 10-15 px beyond the rim are measured as one image with it
    # (seed 6: 56 of the 58 isolated ones within 1 px, median 0.09 px; one 58 px disc without a detection)
    assert np.mean(m["d"][iso] < 1.0) >= 0.95 and np.median(m["d"][iso]) < 0.15
    assert np.all(m["sat"][big & (m["d"] < 3)])


def test_large_disc_errors_have_a_variance_factor_of_one(measured):
    m = measured
    sel = (m["disc"] >= 30) & (m["disc"] <= 70) & ~m["blended"] & (m["d"] < 3)
    pull = np.r_[m["dx"][sel] / m["sx"][sel], m["dy"][sel] / m["sy"][sel]]
    vf = float(np.mean(pull ** 2))
    # measured: 1.00, 0.93, 1.01, 1.05 at seeds 3-6 (64, 59, 68, 70 discs); before, with the 2 theta and
    # two-contour terms added whole: 0.52 for the isolated discs of seed 3
    assert 0.8 <= vf <= 1.25, vf
    assert abs(np.mean(pull)) < 0.25
