"""Saturated discs of bright stars on an old plate: one image each, centred on the disc, with an honest error.

The plate is the project's simulator with ``configs/series/old-plate-1975.yaml``
(like the 1975 plate of docs/detect.md: 8-bit, 3000^2 px of 20 um, the
catalogue's stars clipped discs 25-70 px across with scanner noise on their
tops, a 1 mm unexposed margin, dust and a hair): 120 "catalogue" stars of
mag 2.7-7.5 and 1,500 field stars of mag 7.5-12.
"""
import numpy as np
import pytest
from scipy.spatial import cKDTree

from pipeline.detect import detect_stars
from pipeline.detect.disc import fit_discs
from pipeline.simulate import image
from pipeline.simulate.config import load_series

N_CAT = 120
PIX_UM = 20.0


def old_plate(seed=3, n_field=1500):
    cfg = load_series("configs/series/old-plate-1975.yaml")["image"]
    rng = np.random.default_rng(seed)
    size = 58.0                       # + 1 mm of margin on each side: 3000 px
    x = rng.uniform(-size / 2 + 1.5, size / 2 - 1.5, N_CAT + n_field)
    y = rng.uniform(-size / 2 + 1.5, size / 2 - 1.5, N_CAT + n_field)
    mag = np.r_[rng.uniform(2.7, 7.5, N_CAT), rng.uniform(7.5, 12.0, n_field)]
    counts, info = image.render_plate(x, y, mag, (size, size), 7.5, cfg, rng)
    col, row = image.mm_to_pixel(x, y, counts.shape, PIX_UM)
    return counts, col, row, mag, info


@pytest.fixture(scope="module")
def plate():
    counts, col, row, mag, info = old_plate()
    tab = detect_stars(counts, pixsize_um=PIX_UM, polarity="auto")
    return counts, col, row, mag, info, tab


def _isolated(col, row, mag, disc):
    """Catalogue discs with no star brighter than mag 10 whose disc (or 10 px) reaches within 10 px of theirs."""
    iso = np.ones(N_CAT, bool)
    for i in range(N_CAT):
        d = np.hypot(col - col[i], row - row[i])
        iso[i] = not np.any((d > 0) & (mag < 10.0) & (d < disc[i] / 2 + np.maximum(disc, 10) / 2 + 10))
    return iso


def test_the_simulated_plate_is_like_the_1975_one(plate):
    counts, col, row, mag, info, tab = plate
    assert counts.dtype == np.uint8 and counts.shape == (3000, 3000)
    disc = info["disc_px"][:N_CAT]
    assert 20 < disc.min() and np.percentile(disc, 10) > 30 and 60 < disc.max() < 75
    # The clipped tops are at 2-3 counts with scanner noise: bumps of +-1 count.
    i = int(np.argmax(disc))
    top = counts[int(round(row[i])) - 5:int(round(row[i])) + 6, int(round(col[i])) - 5:int(round(col[i])) + 6]
    assert top.max() <= 8 and top.std() > 0.5
    assert tab.meta["polarity"] == "negative"


def test_each_disc_is_one_image(plate):
    counts, col, row, mag, info, tab = plate
    disc = info["disc_px"][:N_CAT]
    kept = ~np.asarray(tab["artefact"]) & ~np.asarray(tab["edge"])
    tree = cKDTree(np.column_stack([np.asarray(tab["col"])[kept], np.asarray(tab["row"])[kept]]))
    n_in = np.array([len(tree.query_ball_point([col[i], row[i]], r=disc[i] / 2 + 3)) for i in range(N_CAT)])
    # Before: 43 discs with no detection within them, and detections on their bumps and rims 7-16 px
    # from the centre (on the real plate); here 111 of 120 have one, none more than two.
    assert (n_in == 1).mean() >= 0.9
    assert n_in.max() <= 2
    iso = _isolated(col, row, mag, info["disc_px"])
    assert np.all(n_in[iso] == 1)


def test_disc_centres_and_errors_are_honest(plate):
    counts, col, row, mag, info, tab = plate
    kept = ~np.asarray(tab["artefact"]) & ~np.asarray(tab["edge"])
    k = np.flatnonzero(kept)
    d, j = cKDTree(np.column_stack([np.asarray(tab["col"])[k], np.asarray(tab["row"])[k]])).query(
        np.column_stack([col[:N_CAT], row[:N_CAT]]))
    iso = _isolated(col, row, mag, info["disc_px"])
    # Isolated discs: the centre of the disc (before: 15.8 px median to the nearest detection).
    assert np.median(d[iso]) < 0.15 and d[iso].max() < 1.0
    m = d < 3.0
    jj = k[j[m]]
    dx = np.asarray(tab["col"])[jj] - col[:N_CAT][m]
    dy = np.asarray(tab["row"])[jj] - row[:N_CAT][m]
    sx = np.asarray(tab["sigma_x_um"])[jj] / PIX_UM
    sy = np.asarray(tab["sigma_y_um"])[jj] / PIX_UM
    assert np.all(np.asarray(tab["saturated"])[jj])
    pull = np.r_[dx / sx, dy / sy]
    # Errors from the contour's harmonics, a second contour and the departure from a circle beyond their
    # noise: pulls of unit size (the formal Gaussian errors were 10x too small on the real plate). A star
    # brighter than 10.5 inside a disc (or 3 px beyond its rim) is a blend no contour reveals: of the 101
    # discs 28 are, with a variance factor of 4.2 (one, a mag-9.3 star 3.2 px from a 33 px disc's centre,
    # gives pulls of 10 and 7); the other 73: 0.94, the 56 isolated ones 1.11 (before: 0.52).
    disc = info["disc_px"]
    blended = np.array([np.any((np.hypot(col - col[i], row - row[i]) < disc[i] / 2 + 3) & (mag < 10.5)
                               & (np.arange(len(col)) != i)) for i in range(N_CAT)])[m]
    clean = np.r_[~blended, ~blended]
    assert 0.8 <= np.mean(pull[clean] ** 2) <= 1.25
    assert np.mean(np.abs(pull) > 4.0) < 0.01
    isolated_pull = pull[np.r_[iso[m], iso[m]]]
    assert 0.8 <= np.mean(isolated_pull ** 2) <= 1.25


@pytest.mark.xfail(strict=True, reason="a star inside a saturated disc moves every contour alike (halos of one "
                   "scale: tests/detect/test_disc_blends.py), so 28 of the 101 discs keep errors too small "
                   "(variance factor 4.2; all discs 1.85, of which one disc, a mag-9.3 star 3.2 px from the "
                   "centre of a mag-6.7 one, carries chi2/2 = 76 of 187: 1.11 without it): docs/detect.md")
def test_every_disc_blends_included_has_honest_errors(plate):
    """The check before the error model was refitted: all discs, blends included (it passed then at 0.99 rms
    because the isolated discs' errors were twice too large, 0.52, and hid the blends)."""
    counts, col, row, mag, info, tab = plate
    kept = ~np.asarray(tab["artefact"]) & ~np.asarray(tab["edge"])
    k = np.flatnonzero(kept)
    d, j = cKDTree(np.column_stack([np.asarray(tab["col"])[k], np.asarray(tab["row"])[k]])).query(
        np.column_stack([col[:N_CAT], row[:N_CAT]]))
    m = d < 3.0
    jj = k[j[m]]
    pull = np.r_[(np.asarray(tab["col"])[jj] - col[:N_CAT][m]) / (np.asarray(tab["sigma_x_um"])[jj] / PIX_UM),
                 (np.asarray(tab["row"])[jj] - row[:N_CAT][m]) / (np.asarray(tab["sigma_y_um"])[jj] / PIX_UM)]
    assert 0.8 <= np.mean(pull ** 2) <= 1.25


def test_a_bright_star_the_disc_fit_cannot_take_keeps_no_formal_error():
    """Seed 11's star #86 (mag 7.4, a 26 px disc) merges at half its top with the disc of a mag-7.9 star 30 px
    away: one contour round both (fill 0.79, flatness 0.73: no disc's), and its Gaussian fit fails. It was
    left on the windowed centroid, which on a clipped top stops wherever the window lies: 3.1 px off with
    an error of 0.006 px, a pull of 500 (all discs of that plate: variance factor 414). Now such a source is
    SATURATED and its error no smaller than its failed contour's."""
    counts, col, row, mag, info = old_plate(11)
    r0, c0 = int(row[86]) - 250, int(col[86]) - 250
    tab = detect_stars(counts[r0:r0 + 500, c0:c0 + 500], pixsize_um=PIX_UM, polarity="negative")
    dc, dr = np.asarray(tab["col"]) + c0 - col[86], np.asarray(tab["row"]) + r0 - row[86]
    j = int(np.argmin(np.hypot(dc, dr)))
    assert np.hypot(dc[j], dr[j]) < 5.0 and tab["saturated"][j]
    pull = np.array([dc[j] / tab["sigma_x_um"][j], dr[j] / tab["sigma_y_um"][j]]) * PIX_UM
    assert np.all(np.abs(pull) < 3.0), pull


def test_a_disc_whose_rays_run_into_a_neighbour_keeps_its_own_edge():
    """Seed 15's star #40 (mag 6.8, a 32 px disc; a mag-8.3 disc 45 px away, a mag-11.8 star 14 px from its
    centre). The first pass took each ray's outermost crossing over the whole reach: the rays towards the
    neighbour ended on its far edge, the contour was the pair's (radius 26.6 px for 16, 2 theta 11 px,
    fill 0.51), failed the disc tests, and the source kept a Gaussian fit of its clipped top: 1.31 px off
    with errors of 0.09 and 0.11 px, a pull of 12 (that plate's isolated discs: variance factor 2.26). The first
    radius now comes from the innermost crossings."""
    counts, col, row, mag, info = old_plate(15)
    r0, c0 = max(int(row[40]) - 250, 0), int(col[40]) - 250      # 280 px from the plate's edge
    tab = detect_stars(counts[r0:r0 + 500, c0:c0 + 500], pixsize_um=PIX_UM, polarity="negative")
    dc, dr = np.asarray(tab["col"]) + c0 - col[40], np.asarray(tab["row"]) + r0 - row[40]
    j = int(np.argmin(np.hypot(dc, dr)))
    assert tab["saturated"][j]
    assert np.hypot(dc[j], dr[j]) < 0.3            # 0.23 px (the Gaussian fit: 1.31)
    pull = np.array([dc[j] / tab["sigma_x_um"][j], dr[j] / tab["sigma_y_um"][j]]) * PIX_UM
    assert np.all(np.abs(pull) < 3.0), pull


def test_the_kernel_is_the_stars_not_the_bumps(plate):
    counts, col, row, mag, info, tab = plate
    # The field stars (exponential wings of 5 px) are 7-12 px wide; bumps on the discs ~3 px.
    assert 7.0 < tab.meta["fwhm_kernel_px"] < 14.0
    # At the 3 px kernel the real plate got, the discs are still one image each and centred.
    t3 = detect_stars(counts[:1500, :1500], pixsize_um=PIX_UM, polarity="negative", fwhm_px=3.0)
    sel = (col[:N_CAT] < 1400) & (row[:N_CAT] < 1400) & (col[:N_CAT] > 100) & (row[:N_CAT] > 100)
    sel &= _isolated(col, row, mag, info["disc_px"])
    kept = ~np.asarray(t3["artefact"]) & ~np.asarray(t3["edge"])
    tree = cKDTree(np.column_stack([np.asarray(t3["col"])[kept], np.asarray(t3["row"])[kept]]))
    disc = info["disc_px"][:N_CAT]
    n_near = np.array([len(tree.query_ball_point([col[i], row[i]], r=disc[i] / 2 + 3)) for i in np.flatnonzero(sel)])
    d = tree.query(np.column_stack([col[:N_CAT][sel], row[:N_CAT][sel]]))[0]
    # No fragments (before, at 3 px: bumps 7-16 px from the centre on the real plate); found and
    # centred within 1 px: 16 of 17 (the smallest disc, 27 px, merges at this kernel into a
    # neighbour's wings 10-15 px beyond its rim).
    assert n_near.max() <= 1
    assert np.mean(d < 1.0) >= 0.9


def test_edge_fit_of_a_clipped_disc_is_unbiased():
    # A disc of radius 20 px, clipped, with noise on its top, off-centre in its stamp: the
    # fitted centre within its error and the error from the scatter of the contour.
    rng = np.random.default_rng(2)
    h = 40
    yy, xx = np.mgrid[-h:h + 1, -h:h + 1].astype(float)
    pulls = []
    for _ in range(40):
        x0, y0 = rng.uniform(-3, 3, 2)
        r = np.hypot(xx - x0, yy - y0)
        prof = np.minimum(30.0 * np.exp(-r / 5.0), 1.6) + rng.normal(0, 0.02, r.shape)
        f = fit_discs(prof[None].astype(np.float32), np.array([float(h)]), np.array([float(h)]),
                      np.array([1.6]), np.array([float(h - 2)]))
        assert f["ok"][0]
        assert abs(f["radius"][0] - 5.0 * np.log(30.0 / 0.8)) < 0.3
        pulls += [(f["col"][0] - h - x0) / f["sigma"][0], (f["row"][0] - h - y0) / f["sigma"][0]]
    pulls = np.array(pulls)
    # Measured: pull RMS 1.10, mean -0.04 (80 coordinates), errors ~0.015 px.
    assert 0.7 < np.sqrt(np.mean(pulls ** 2)) < 1.4
    assert abs(np.mean(pulls)) < 0.4
