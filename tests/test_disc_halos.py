"""The confusion error of saturated discs from the catalogue's stars inside them (pipeline/disc_halos.py)."""
import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.special import i1

from pipeline.detect import detect_stars
from pipeline.detect.disc import edge_window_px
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


def _pair(mag_disc, companion=None):
    """A noise-free 24 mm 16-bit scan of the 1975-like emulsion with one disc (and a companion: magnitude and
    offset, px): the disc's measured centre minus its star's (col, row px), its half-top radius, and the
    detection's kernel FWHM."""
    from detect.test_saturated import PIX_UM
    from pipeline.simulate import image
    from pipeline.simulate.config import load_series
    # 16 bits: noise-free, the 8-bit scan's steps of one count (0.15 px of radius at the edge) are not
    # dithered by noise and bias a contour by up to 0.15 px, by direction
    cfg = dict(load_series("configs/series/old-plate-1975.yaml")["image"], dust=0, hairs=0, grain_density=0.0,
               read_noise_counts=0.0, margin_mm=0.0, bits=16, max_counts=60000)
    x, y, mag = [0.0037], [-0.0051], [mag_disc]            # off the pixel grid
    if companion is not None:
        x.append(x[0] + companion[1] * PIX_UM / 1000.0)
        y.append(y[0] + companion[2] * PIX_UM / 1000.0)
        mag.append(companion[0])
    counts, _ = image.render_plate(np.array(x), np.array(y), np.array(mag), (24.0, 24.0), 7.5, cfg,
                                   np.random.default_rng(0))
    col, row = image.mm_to_pixel(np.array(x), np.array(y), counts.shape, PIX_UM)
    t = detect_stars(counts, pixsize_um=PIX_UM, polarity="negative")
    k = int(np.argmin(np.hypot(t["col"] - col[0], t["row"] - row[0])))
    assert t["saturated"][k]
    return (np.array([t["col"][k] - col[0], t["row"][k] - row[0]]), float(t["fwhm_px"][k]) / 2.0,
            float(t.meta["fwhm_kernel_px"]))


def test_the_model_contour_moves_as_the_detectors_does():
    """A mag-4 disc (32 px in radius) and one companion 6-8 px inside its rim, at six angles, noise-free:
    the detector's move of the centre against the model's (measured: within 0.8 % at every angle). The
    detector once cut its stamp about the source's peak, which on a flat top lies wherever its first
    pixel is (here 25 px towards -row), so the far rim and the band searched beyond it were cut: a mag-9
    star 26 px from the centre moved the disc 0.38 px towards +row, 0.81 towards -row, 0.67 along the
    columns, for the model's 0.65-0.67. A brighter companion whose own disc reaches beyond the band
    (m 8 at 27 px) merges with it: the detector's move is then where its passes walk along the pair
    (2.6 px here, the model's 0.74), no single contour's."""
    alone, R0, fwhm_k = _pair(4.0)
    for mag, s in ((9.0, 26.0), (8.5, 24.0)):
        R_comp = R0 + LN10_04 * H * (4.0 - mag)              # the simulator's halo: 5 px, as the line gives
        for phi in 0.3 + np.arange(6) * np.pi / 3:
            sxy = [s * np.cos(phi), s * np.sin(phi)]
            off, R, _ = _pair(4.0, (mag, *sxy))
            moved = off - alone
            p = contour_shift_px(R, H, [R_comp], [sxy], 0.01, edge_window_px(fwhm_k))
            assert np.hypot(*(p - moved)) < 0.02 * np.hypot(*moved)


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
    p, n = confusion_shifts_px(disc, [20.0], cat, mag, [0], line, 0.02, 3.0)
    assert n[0] == 1 and p[0, 0] > 0.01 and abs(p[0, 1]) < 1e-3
    p, n = confusion_shifts_px(disc, [20.0], cat[[0, 2]], mag[[0, 2]], [0], line, 0.02, 3.0)
    assert n[0] == 0 and np.all(p == 0)
    assert np.allclose(confusion_sigma([0.03], [[0.3, 0.4]]), 0.5 / np.sqrt(2))
    assert np.allclose(confusion_sigma([0.03], [[0.0, 0.01]]), 0.03)


def test_the_catalogues_companions_make_the_blends_errors_honest():
    """Seed 8 of the 1975-like plate: its blended discs have a variance factor of 135 (one disc's companion,
    2.6 mag fainter, 3 px from its centre: pull 61), all its discs 31. With the rendered stars as the
    catalogue (0.2 mag of noise) all its discs are within 0.8-1.25; the unblended ones keep the detector's
    errors."""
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
                                    mag_cat, own, line, contour_noise_px(sig, R),
                                    float(tab.meta["fwhm_kernel_px"]))
    dxy = np.column_stack([np.asarray(tab["col"])[jj] - col[own], np.asarray(tab["row"])[jj] - row[own]])
    vf = lambda s: np.mean((dxy / s[:, None]) ** 2)  # noqa: E731
    assert vf(sig) > 4.0                                         # the detector alone: 30.8
    assert 0.8 <= vf(confusion_sigma(sig, p)) <= 1.25            # 0.84
