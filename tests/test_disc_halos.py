"""The confusion error of saturated discs from the catalogue's stars inside them (pipeline/disc_halos.py)."""
import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.special import i1

from pipeline.detect import detect_stars
from pipeline.disc_halos import (INSIDE_H, LN10_04, HaloLine, confusion_shifts_px, confusion_sigma,
                                 contour_noise_px, contour_shift_px, halo_line)

H = 5.0
MIN_KEEP = 5            # discs: too few for a line


def test_a_faint_companion_moves_the_contour_by_the_closed_form():
    # eps = 0.01 (5 mag fainter) 4 px from the centre of a 40 px disc: the first harmonic of
    # h ln(1 + eps exp(s cos / h)) is 2 h eps I1(s / h) = 0.0433 px, along the companion.
    eps, s, R = 0.01, 4.0, 40.0
    p = contour_shift_px(R, H, [R + H * np.log(eps)], [[s * 0.6, s * 0.8]], 0.02, 3.0 + 2 * H)
    want = 2 * H * eps * i1(s / H)
    assert np.hypot(*p) == pytest.approx(want, rel=0.05)
    assert np.arctan2(p[1], p[0]) == pytest.approx(np.arctan2(0.8, 0.6), abs=0.02)


def test_a_symmetric_pair_of_companions_moves_nothing():
    p = contour_shift_px(30.0, H, [10.0, 10.0], [[8.0, -3.0], [-8.0, 3.0]], 0.02, 3.0 + 2 * H)
    assert np.hypot(*p) < 2e-3


def test_the_halo_line_is_the_plates_own():
    rng = np.random.default_rng(1)
    m = np.r_[rng.uniform(3.0, 7.5, 40), rng.uniform(7.5, 9.0, 20)]
    R = 45.0 - LN10_04 * 4.9 * m + rng.normal(0.0, 0.3, m.size)
    R[[0, 1, 2]] += 12.0                            # merged discs: far too large, clipped
    R[40:] = 3.0 + 0.2 * (9.0 - m[40:])              # the faint end: clipped cores, not halos
    line = halo_line(R, m)
    # the halo discs, the merged ones among them clipped, the cores left out: the line of the others, exactly
    kept = np.arange(3, 40)
    assert line.n_discs == kept.size
    assert line.h_px == pytest.approx(-np.polyfit(m[kept], R[kept], 1)[0] / LN10_04, rel=1e-9)
    assert line.h_px == pytest.approx(4.9, abs=0.1)
    with_cores = -np.polyfit(m[3:], R[3:], 1)[0] / LN10_04
    assert abs(with_cores - 4.9) > 0.5                # what the cores would have made of it (5.7)
    assert halo_line(R[:MIN_KEEP], m[:MIN_KEEP]) is None
    assert halo_line(20.0 + m, m) is None           # a radius growing with magnitude: no halo
    assert halo_line(1.4 + 0.18 * (9.0 - m), m) is None     # saturated cores of a modern scan: 0.19 px


def test_only_companions_inside_the_disc_count_and_never_its_own_star():
    line = HaloLine(a_px=40.0, b_px_per_mag=-LN10_04 * H, n_discs=20)
    disc = np.array([[100.0, 100.0]])
    cat = np.array([[100.0, 100.0], [104.0, 100.0], [100.0, 100.0 + 20.0 - INSIDE_H * H + 0.5]])
    mag = np.array([4.0, 9.0, 9.0])
    p, n = confusion_shifts_px(disc, [20.0], cat, mag, [0], line, 0.02)
    assert n[0] == 1 and p[0, 0] > 0.01 and abs(p[0, 1]) < 1e-3
    p, n = confusion_shifts_px(disc, [20.0], cat[[0, 2]], mag[[0, 2]], [0], line, 0.02)
    assert n[0] == 0 and np.all(p == 0)
    assert np.allclose(confusion_sigma([0.03], [[0.3, 0.4]]), 0.5 / np.sqrt(2))
    assert np.allclose(confusion_sigma([0.03], [[0.0, 0.01]]), 0.03)


def test_the_catalogues_companions_make_the_blends_errors_honest():
    """Seed 8 of the 1975-like plate: its blended discs had a variance factor of 21 (one disc's companion,
    2.6 mag fainter, 3 px from its centre: pull 24). With the rendered stars as the catalogue (0.2 mag of
    noise) all its discs are within 0.8-1.25; the unblended ones keep the detector's errors."""
    from detect.test_saturated import N_CAT, PIX_UM, old_plate
    counts, col, row, mag, info = old_plate(8)
    tab = detect_stars(counts, pixsize_um=PIX_UM, polarity="auto")
    k = np.flatnonzero(~np.asarray(tab["artefact"]) & ~np.asarray(tab["edge"]))
    d, j = cKDTree(np.column_stack([np.asarray(tab["col"])[k], np.asarray(tab["row"])[k]])).query(
        np.column_stack([col[:N_CAT], row[:N_CAT]]))
    m = d < 3.0
    jj = k[j[m]]
    disc = np.asarray(tab["saturated"])[jj]
    R = np.where(disc, np.asarray(tab["fwhm_px"])[jj] / 2.0, np.nan)
    mag_cat = mag + np.random.default_rng(1008).normal(0.0, 0.2, mag.size)
    line = halo_line(R, mag_cat[:N_CAT][m])
    assert line.h_px == pytest.approx(5.0, abs=0.3)             # the simulator's halo_scale_px
    sig = np.asarray(tab["sigma_x_um"])[jj] / PIX_UM
    own = np.flatnonzero(m)
    p, n_comp = confusion_shifts_px(np.column_stack([col[own], row[own]]), R, np.column_stack([col, row]),
                                    mag_cat, own, line, contour_noise_px(sig, R))
    dxy = np.column_stack([np.asarray(tab["col"])[jj] - col[own], np.asarray(tab["row"])[jj] - row[own]])
    vf = lambda s: np.mean((dxy / s[:, None]) ** 2)  # noqa: E731
    assert vf(sig) > 4.0                                         # the detector alone: 5.4
    assert 0.8 <= vf(confusion_sigma(sig, p)) <= 1.25            # 0.83
