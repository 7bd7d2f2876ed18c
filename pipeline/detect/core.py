"""Star images on a scan -> star table: the detection stage, array in, table out, in tiles.

1. One sampled pass over the scan (:func:`.background.survey`): sky and
   noise of every box of the mesh, the clip level from the extremes, and the sky
   on the working scale (photographic density ``-log10(counts)`` for a
   negative scanned in transmission, else the counts, turned bright-on-dark).
   The automatic polarity: star-like peaks on both signs of a few windows
   (:mod:`.polarity`), one vote per image, not tail pixels.
2. The scan is cut into overlapping tiles (cores on a grid, a halo of
   :data:`HALO_PX` around each) processed by a thread pool; per tile:
   conversion to float32 on the working scale, matched filter, threshold
   against the sky + k sigma maps (constant per 8 x 8 block), 8-connected
   components on the sparse above-threshold pixels, peaks split where the
   filtered image dips (:mod:`.segment`), and for every source whose peak
   lies in the core a batched Gaussian fit with a local sky on a stamp
   (:mod:`.centroid`); bright sources wider or more elongated than the
   tile's PSF, and dip-split pairs closer than 2 FWHM, get a joint two-PSF
   fit (:func:`_deblend`). Peak memory is a few tiles, whatever the scan size;
   the scan itself may be a memory map.
3. Shape flags over the whole plate (the stellar locus) and the table
   (:mod:`.artefacts`).

The table is a valid star list of plate-io.md (``x_mm, y_mm, flux,
sigma_x_um, sigma_y_um``) in the plate frame of plate-model.md:
``x_mm = (col - (NAXIS1 - 1) / 2) PIXSIZE1 / 1000``, likewise ``y_mm`` from
``row``.
"""
from __future__ import annotations

import os
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
from astropy import units as u
from astropy.table import Table
from scipy.spatial import cKDTree

from pipeline.detect import artefacts as af
from pipeline.detect.background import BackgroundMesh, mesh_from_stats, survey
from pipeline.detect.polarity import decide as decide_from_votes
from pipeline.detect.polarity import vote as vote_polarity
from pipeline.detect.centroid import (
    border_stats, extract_stamps, fit_gaussians, fit_psf_pairs, gaussian_shape, shape_errors,
    windowed_centroid)
from pipeline.detect.segment import (
    FWHM_PER_SIGMA, component_moments, filtered_noise_gain, find_peaks, kernel_noise_gain,
    label_sparse, matched_filter_cv, split_peaks, threshold_indices)

POLARITIES = ("auto", "negative", "positive")
# The matched filter of the tiles: OpenCV's sepFilter2D, 3.1x faster than our
# numpy one on a 2,176^2 tile and equal to float32 rounding (bench/detect.py);
# the labelling stays ours (label_sparse, 20x faster than OpenCV's on a full mask).
FILTER = matched_filter_cv
SCALES = ("auto", "linear", "density")
DEFAULT_FWHM_PX = 3.0
BLOCK = 8            # threshold maps are constant over BLOCK x BLOCK pixels
HALO_PX = 64         # tile overlap: > the largest stamp half-size (40) + filter radius
DEFAULT_TILE_PX = 2048
N_PILOT = 4          # tiles that fix the kernel FWHM on a large scan
FAINT_SNR = 25.0     # below this matched-filter S/N the shape is fixed to the tile's PSF
SHAPE_SNR = 8.0      # from this S/N on, a free fit measures the source's own shape (for flags)
NOISE_SNR_FRACTION = 0.5  # fitted S/N below this fraction of the threshold: NOISE | ARTEFACT
FREE_POSITION = np.array([True, True, True, True, False, False, False])   # x0, y0, A, B
# Deblending of close pairs (merged into one component, no dip between them):
DEBLEND_SNR = 30.0   # only sources at least this bright are tried
DEBLEND_NSIG = 3.0   # ... whose ellipticity or FWHM exceeds the tile PSF's by this many standard errors
DEBLEND_MAX_ELL = 0.7  # more elongated fits are hairs and scratches, not pairs
DEBLEND_DCHI2 = 25.0   # a pair is accepted when its chi-square beats the free single fit's by this
                       # (in units of the residual variance): both models have 7 parameters, and
                       # for a single star the pair (which nests the PSF-shaped single) gains
                       # about chi2(3) over it, which the free single fit matches or beats


def decide_polarity(n_bright, n_dark):
    """``"positive"`` (stars bright on the sky) when the bright tail holds more pixels, else ``"negative"``.

    ``n_bright, n_dark``: pixels beyond +-5 noise sigma of their sky; star
    images fill one tail, noise fills both equally. Only the fallback of the
    automatic choice now (no star-like image on either side): bright
    artefacts of a negative fill the bright tail (:mod:`.polarity` decides).
    """
    return "positive" if n_bright >= n_dark else "negative"


def find_saturation(extreme, n_extreme, sky, rms, sign, min_pixels=4, min_sigma=20.0):
    """The clip level of a scan, if its star cores are clipped flat, else None.

    The extreme sampled value (the maximum for bright stars, the minimum for
    dark ones) is a clip level when at least ``min_pixels`` samples share it
    and it lies far from the sky.
    """
    if not np.isfinite(extreme):
        return None
    far = sign * (float(extreme) - sky) > min_sigma * rms
    return float(extreme) if (n_extreme >= min_pixels and far) else None


@dataclass
class _Context:
    """What every tile needs: the scan, its scale, the sky mesh (working units), the settings."""

    raw: object
    sign: float
    density: bool
    floor: float
    lut: np.ndarray | None
    mesh: BackgroundMesh
    sat_level: float | None
    threshold_sigma: float
    min_area: int
    dip_sigma: float
    fill: float

    def work(self, win, out=None):
        """Raw values on the working scale (float32 unless ``out`` says otherwise), stars positive."""
        win = np.asarray(win)
        if out is None:
            out = np.empty(win.shape, dtype=np.float32)
        if self.lut is not None and win.dtype.kind in "ui":
            np.take(self.lut, win, out=out)
        elif self.density:
            np.maximum(win, self.floor, out=out, casting="unsafe")
            np.log10(out, out=out)
            np.negative(out, out=out)
        else:
            np.multiply(win, self.sign, out=out, casting="unsafe")
        if win.dtype.kind == "f":
            bad = ~np.isfinite(out)
            if bad.any():
                out[bad] = self.fill
        return out


def tile_grid(shape, tile_px, halo=HALO_PX):
    """Tile cores covering an image, on the BLOCK grid, and their windows (core + halo).

    Returns
    -------
    list of ((r0, r1, c0, c1), (R0, R1, C0, C1))
        Core and window bounds, pixels.
    """
    def cuts(n):
        k = max(1, int(np.ceil(n / tile_px)))
        e = (np.round(np.linspace(0, n, k + 1) / BLOCK) * BLOCK).astype(int)
        e[-1] = n
        return np.unique(e)

    er, ec = cuts(shape[0]), cuts(shape[1])
    out = []
    for r0, r1 in zip(er[:-1], er[1:]):
        for c0, c1 in zip(ec[:-1], ec[1:]):
            win = (max(r0 - halo, 0), min(r1 + halo, shape[0]), max(c0 - halo, 0), min(c1 + halo, shape[1]))
            out.append(((int(r0), int(r1), int(c0), int(c1)), tuple(int(v) for v in win)))
    return out


def _block_centres(a0, a1):
    return np.minimum(np.arange(a0 + BLOCK // 2, a1 + BLOCK - 1, BLOCK), a1 - 1)[: -(-(a1 - a0) // BLOCK)]


def _block_maps(mesh, R0, R1, C0, C1):
    rows, cols = _block_centres(R0, R1), _block_centres(C0, C1)
    return mesh.evaluate(rows=rows, cols=cols), mesh.evaluate(rows=rows, cols=cols, which="rms")


def _ladder(h0, h_max):
    steps = [h0]
    for f in (1.5, 2, 3, 4, 6, 8, 12, 16):
        h = int(np.ceil(h0 * f))
        if h > h_max:
            break
        steps.append(h)
    if steps[-1] < h_max:
        steps.append(h_max)
    return np.array(sorted(set(steps)))


def _neighbour_masks(src_r, src_c, reach, half, members, all_r, all_c, all_val, noise, s0, partners=None):
    """Stamp pixels that belong to a neighbouring source (closer to it than to the star, and lit by it).

    ``partners`` (optional, one per stamp, -1 for none): a second source that is fitted jointly, not masked.
    """
    s = 2 * half + 1
    bad = np.zeros((members.size, s, s), dtype=bool)
    tree = cKDTree(np.column_stack([all_r, all_c]))
    lists = tree.query_ball_point(np.column_stack([src_r, src_c]), r=reach)
    ii = np.repeat(np.arange(members.size), [len(x) for x in lists])
    jj = np.fromiter((j for x in lists for j in x), dtype=np.intp, count=ii.size)
    sel = jj != members[ii]
    if partners is not None:
        sel &= jj != partners[ii]
    ii, jj = ii[sel], jj[sel]
    if ii.size == 0:
        return bad
    d = np.arange(-half, half + 1, dtype=float)
    # Neighbour position relative to the stamp centre.
    nr = (all_r[jj] - src_r[ii])[:, None, None]
    nc = (all_c[jj] - src_c[ii])[:, None, None]
    py = d[None, :, None]
    px = d[None, None, :]
    closer = (py - nr) ** 2 + (px - nc) ** 2 < py ** 2 + px ** 2
    # Radius where the neighbour's light falls to about the noise.
    snr = np.maximum(all_val[jj] / noise[jj], 2.0)
    rad = (s0 * np.sqrt(2.0 * np.log(snr)) + 1.0)[:, None, None]
    lit = (py - nr) ** 2 + (px - nc) ** 2 < rad ** 2
    np.logical_or.at(bad, ii, closer & lit)
    return bad


def _sky_plane(level_b, row, col):
    """Sky level and its gradient per pixel (along rows, columns) at window pixels, from the block map.

    The gradient is a central difference over two blocks (16 px), one-sided
    at the window's border.
    """
    nbr, nbc = level_b.shape
    i, j = row // BLOCK, col // BLOCK
    lv = level_b[i, j].astype(np.float64)
    i0, i1 = np.maximum(i - 1, 0), np.minimum(i + 1, nbr - 1)
    j0, j1 = np.maximum(j - 1, 0), np.minimum(j + 1, nbc - 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        g_r = np.where(i1 > i0, (level_b[i1, j].astype(np.float64) - level_b[i0, j]) / ((i1 - i0) * BLOCK), 0.0)
        g_c = np.where(j1 > j0, (level_b[i, j1].astype(np.float64) - level_b[i, j0]) / ((j1 - j0) * BLOCK), 0.0)
    # The level at the pixel itself, not at its block centre.
    lv += g_r * (row - (i * BLOCK + BLOCK // 2)) + g_c * (col - (j * BLOCK + BLOCK // 2))
    return lv, g_r, g_c


def _measure(ctx, src, comps, own, raw_win, R0, C0, fwhm_px, gain, level_b, rms_b, h_max=40):
    """Fit the sources ``own`` of a tile's segmentation; a dict of per-source arrays (global pixels).

    Stamps are cut from the tile's raw window, put on the working scale, and
    the mesh sky (a plane per stamp) is subtracted; the fit adds its own constant. Neighbours among
    all sources of the window (``src``) are masked out of each stamp.
    """
    ids = np.flatnonzero(own)
    n = ids.size
    mesh = ctx.mesh
    s0 = fwhm_px / FWHM_PER_SIGMA
    h0 = max(3, int(np.ceil(1.25 * fwhm_px)))
    li = src.label[ids] - 1
    n_sat = comps.n_sat[li]
    r_sat = np.sqrt(n_sat / np.pi)
    # Stamp size from the minor axis of a round component (a wide star); a
    # blended pair or a hair makes a long component, but each star in it is
    # no wider than usual.
    with np.errstate(invalid="ignore", divide="ignore"):
        round_comp = comps.var_major[li] < 4.0 * comps.var_minor[li]
    msig = np.where(round_comp, np.sqrt(comps.var_minor[li]), 0.0)
    saturated = n_sat > 0
    h_need = np.maximum.reduce([np.full(n, h0), np.ceil(2.5 * msig / np.sqrt(2.0)),
                                np.where(saturated, np.ceil(r_sat + 4.0 * s0), 0)]).astype(int)
    ladder = _ladder(h0, h_max)
    grp = np.minimum(np.searchsorted(ladder, h_need), ladder.size - 1)
    out = {k: np.full(n, np.nan) for k in (
        "dx", "dy", "sx", "sy", "flux", "flux_err", "peak", "fwhm", "ell", "theta", "bkg",
        "fwhm_err", "ell_err")}
    out["fit_ok"] = np.zeros(n, dtype=bool)
    out["edge_stamp"] = np.zeros(n, dtype=bool)
    out["saturated"] = saturated
    g_row, g_col = src.row[ids] + R0, src.col[ids] + C0
    noise_all = rms_b[src.row // BLOCK, src.col // BLOCK].astype(np.float64)
    noise = noise_all[ids]
    level, g_r, g_c = _sky_plane(level_b, src.row[ids], src.col[ids])
    all_r, all_c = src.row.astype(float), src.col.astype(float)
    # Faint sources are fitted with the shape of the tile's brighter stars
    # (their own widths are noise), after those.
    faint = (src.value[ids] / (gain * noise) < FAINT_SNR) & ~saturated
    abc = np.full((n, 3), np.nan)
    shape0 = np.array([1.0 / s0 ** 2, 0.0, 1.0 / s0 ** 2])
    passes = [(f, g, half) for f in (False, True) for g, half in enumerate(ladder)]
    for faint_pass, g, half in passes:
        sel = np.flatnonzero((grp == g) & (faint == faint_pass))
        if sel.size == 0:
            continue
        if faint_pass:
            # The PSF shape of this tile: median of its good, unsaturated, single bright fits.
            ref = out["fit_ok"] & ~saturated & ~faint & (out["flux"] / out["flux_err"] > 20) & (out["ell"] < 0.3)
            ref &= ~src.blended[ids]
            if ref.sum() >= 5:
                shape0 = np.median(abc[ref], axis=0)
        members = ids[sel]
        r, c = src.row[members], src.col[members]
        st, inside = extract_stamps(raw_win, r, c, half)
        st = ctx.work(st, out=st)
        d = np.arange(-half, half + 1, dtype=float)
        st -= (level[sel, None, None] + g_r[sel, None, None] * d[None, :, None]
               + g_c[sel, None, None] * d[None, None, :])
        st[~inside] = 0.0
        usable = inside.copy()
        if ctx.sat_level is not None and saturated[sel].any():
            rst, _ = extract_stamps(raw_win, r, c, half)
            usable &= ~(ctx.sign * (rst - ctx.sat_level) >= 0)
            del rst
        reach = half * np.sqrt(2.0) + 3.0 * fwhm_px
        nb = _neighbour_masks(r.astype(float), c.astype(float), reach, half, members,
                              all_r, all_c, src.value, gain * noise_all, s0)
        usable &= ~nb
        win_w = inside & ~nb
        win_sig = np.where(saturated[sel], np.maximum(s0, r_sat[sel]), s0)
        # Start: the 3 x 3 centroid of the core (within half a pixel of the
        # truth, ample for the fit); saturated images (a flat top) start from
        # the windowed centroid with a window as wide as the clipped disc.
        c3 = st[:, half - 1:half + 2, half - 1:half + 2]
        c3w = np.maximum(c3 - np.median(st[:, [0, -1], :].reshape(sel.size, -1), axis=1)[:, None, None], 0.0)
        norm3 = np.maximum(c3w.sum(axis=(1, 2)), 1e-300)
        d3 = np.array([-1.0, 0.0, 1.0])
        wx = (c3w * d3[None, None, :]).sum(axis=(1, 2)) / norm3
        wy = (c3w * d3[None, :, None]).sum(axis=(1, 2)) / norm3
        wsx = wsy = np.full(sel.size, np.nan)
        wok = np.ones(sel.size, dtype=bool)
        if saturated[sel].any():
            k = np.flatnonzero(saturated[sel])
            wx[k], wy[k], wsx[k], wsy[k], wok[k] = windowed_centroid(st[k], win_w[k], win_sig[k],
                                                                     noise=noise[sel][k])
        # Sky from the stamp border, amplitude from the centre.
        b0 = border_stats(st, usable)[0]
        b0 = np.where(np.isfinite(b0), b0, 0.0)
        core = c3.reshape(sel.size, -1).max(axis=1)
        sgs = np.where(saturated[sel], np.maximum(s0, 0.5 * r_sat[sel]), s0)
        a_sat = (core - b0) * np.exp(np.minimum(r_sat[sel] ** 2 / (2.0 * sgs ** 2), 30.0))
        a0 = np.where(saturated[sel], a_sat, core - b0)
        p0 = np.column_stack([np.where(wok, wx, 0.0), np.where(wok, wy, 0.0), np.maximum(a0, 1e-6),
                              b0, 1.0 / sgs ** 2, np.zeros(sel.size), 1.0 / sgs ** 2])
        if faint_pass:
            p0[:, 4:7] = shape0
        p, cov, rvar, ok = fit_gaussians(st, usable, p0, free=FREE_POSITION if faint_pass else None)
        abc[sel] = p[:, 4:7]
        # A fit that wandered from its start by more than a sigma or two is suspect.
        ok &= np.hypot(p[:, 0] - wx, p[:, 1] - wy) < np.maximum(2.0 * s0, 0.5 * r_sat[sel] + s0)
        # Where the fit failed: SExtractor's windowed centroid.
        k = np.flatnonzero(~ok & ~saturated[sel])
        if k.size:
            wx[k], wy[k], wsx[k], wsy[k], _ = windowed_centroid(st[k], win_w[k], win_sig[k],
                                                                noise=noise[sel][k])
        flux, flux_err, fwhm, ell, theta = gaussian_shape(p, cov)
        s_fwhm, s_ell = shape_errors(p, cov)
        ok &= np.isfinite(flux) & np.isfinite(flux_err) & (flux > 0)
        m = sel
        out["dx"][m] = np.where(ok, p[:, 0], wx)
        out["dy"][m] = np.where(ok, p[:, 1], wy)
        # failed fits may carry negative variances: take the root only where the fit is used
        out["sx"][m] = np.where(ok, np.sqrt(np.where(ok, cov[:, 0, 0], 1.0)), wsx)
        out["sy"][m] = np.where(ok, np.sqrt(np.where(ok, cov[:, 1, 1], 1.0)), wsy)
        ap = np.where(inside, st - b0[:, None, None], 0.0).sum(axis=(1, 2))
        out["flux"][m] = np.where(ok, flux, ap)
        out["flux_err"][m] = np.where(ok, flux_err, np.sqrt(inside.sum(axis=(1, 2))) * noise[m])
        out["peak"][m] = np.where(ok, p[:, 2], core - b0)
        shaped = ok & (not faint_pass)
        if faint_pass:
            # The position is the fixed-shape fit's (the ML one for a known
            # PSF); the shape flags at S/N >= 10 need the source's own shape:
            # a free fit started from the fixed solution gives it.
            k = np.flatnonzero(ok & (src.value[members] / (gain * noise[sel]) >= SHAPE_SNR))
            if k.size:
                p2, cov2, _, ok2 = fit_gaussians(st[k], usable[k], p[k], n_iter=8)
                _, _, fwhm[k], ell[k], theta[k] = gaussian_shape(p2, cov2)
                s_fwhm[k], s_ell[k] = shape_errors(p2, cov2)
                shaped[k] = ok2 & np.isfinite(fwhm[k])
        out["fwhm"][m] = np.where(shaped, fwhm, np.nan)
        out["ell"][m] = np.where(shaped, ell, np.nan)
        out["theta"][m] = np.where(shaped, theta, np.nan)
        out["fwhm_err"][m] = np.where(shaped, s_fwhm, np.nan)
        out["ell_err"][m] = np.where(shaped, s_ell, np.nan)
        out["bkg"][m] = np.where(ok, p[:, 3], b0)
        out["fit_ok"][m] = ok
        out["edge_stamp"][m] = ~inside.all(axis=(1, 2))
    out["bkg_level"] = level
    out["noise"] = noise
    out["row"] = g_row + out["dy"]
    out["col"] = g_col + out["dx"]
    return out


def _tile_gain(ctx, raw_win, filtered, level_b, rms_b, fwhm_px):
    """Filtered/raw noise ratio on the lattice of block centres of one tile (the kernel's if too few)."""
    # Every other block centre: ~17,000 samples per 2k tile fix the ratio to ~1 %.
    sl = (slice(BLOCK // 2, None, 2 * BLOCK),) * 2
    a, b = ctx.work(raw_win[sl]), filtered[sl]
    lv, rm = level_b[::2, ::2], rms_b[::2, ::2]
    k0, k1 = min(a.shape[0], lv.shape[0]), min(a.shape[1], lv.shape[1])
    args = [v[:k0, :k1].astype(np.float64) for v in (a, b, lv, rm)]
    g = filtered_noise_gain(*args) if k0 * k1 >= 16 else float("nan")
    return g if np.isfinite(g) and g > 0 else kernel_noise_gain(fwhm_px)


def _process_tile(ctx, tile, fwhm_px):
    """Detect and measure the sources whose peaks lie in one tile's core; a dict of arrays.

    The filtered-noise gain (which sets the threshold) is measured on the
    tile itself: grain correlation and the mesh's own error vary over a plate.
    """
    (r0, r1, c0, c1), (R0, R1, C0, C1) = tile
    raw_win = ctx.raw[R0:R1, C0:C1]
    # The working scale exists only block by block inside the filter; stamps
    # are converted from the raw window.
    filtered = FILTER(raw_win, fwhm_px, convert=ctx.work)
    level_b, rms_b = _block_maps(ctx.mesh, R0, R1, C0, C1)
    gain = _tile_gain(ctx, raw_win, filtered, level_b, rms_b, fwhm_px)
    n_cols = C1 - C0
    idx = threshold_indices(filtered, level_b, np.float32(ctx.threshold_sigma * gain) * rms_b, BLOCK)
    lab, n = label_sparse(idx, n_cols)
    pr, pc = idx // n_cols, idx % n_cols
    sky_pix = level_b[pr // BLOCK, pc // BLOCK]
    sat = None
    if ctx.sat_level is not None:
        sat = ctx.sign * (np.asarray(raw_win)[pr, pc] - ctx.sat_level) >= 0
    comps = component_moments(idx, lab, n, n_cols, filtered.ravel()[idx] - sky_pix, sat, ctx.min_area)
    prow, pcol, pval, plab = find_peaks(filtered, idx, lab, comps.keep)
    base = level_b[prow // BLOCK, pcol // BLOCK].astype(np.float64)
    noise_f = gain * rms_b[prow // BLOCK, pcol // BLOCK].astype(np.float64)
    src = split_peaks(filtered, prow, pcol, pval, plab, noise_f, base=base, dip_sigma=ctx.dip_sigma)
    del filtered
    gr, gc = src.row + R0, src.col + C0
    own = (gr >= r0) & (gr < r1) & (gc >= c0) & (gc < c1)
    meas = _measure(ctx, src, comps, own, raw_win, R0, C0, fwhm_px, gain, level_b, rms_b)
    li = src.label[own] - 1
    n_src_comp = np.bincount(src.label, minlength=comps.n + 1)[src.label]
    meas["blended"] = src.blended[own]
    meas["n_src_comp"] = n_src_comp[own]
    meas["var_major"] = comps.var_major[li]
    meas["var_minor"] = comps.var_minor[li]
    meas["gain"] = np.full(meas["row"].size, gain)
    meas = _deblend(ctx, src, own, meas, raw_win, R0, C0, gain, level_b, rms_b, fwhm_px)
    meas["tile_gain"] = np.array([gain])
    return meas


def _abc_from_shape(fwhm, ell, theta_deg):
    """Inverse covariance ``(a, b, c)`` (px^-2) of a Gaussian from its FWHM (px, equal-area circle),
    ellipticity and major-axis angle (deg, from +col towards +row); the inverse of :func:`gaussian_shape`."""
    s2 = (np.asarray(fwhm, dtype=float) / FWHM_PER_SIGMA) ** 2
    q = 1.0 - np.asarray(ell, dtype=float)
    l_major, l_minor = 1.0 / (s2 / q), 1.0 / (s2 * q)     # eigenvalues of the inverse covariance
    th = np.radians(theta_deg)
    co, si = np.cos(th), np.sin(th)
    a = co ** 2 * l_major + si ** 2 * l_minor
    c = si ** 2 * l_major + co ** 2 * l_minor
    b = co * si * (l_major - l_minor)
    return np.stack([a, b, c], axis=-1)


def deblend_candidates(meas, snr, fwhm_psf, ell_psf):
    """Sources that may be unresolved pairs: bright, single, unsaturated, and wider or more elongated than the PSF.

    ``meas``: the per-source arrays of a tile (``fit_ok, saturated, blended,
    edge_stamp, ell, ell_err, fwhm, fwhm_err``); ``snr``: detection S/N;
    ``fwhm_psf`` (px), ``ell_psf``: the tile's PSF. Returns a boolean mask.

    A close pair (below ~1.5 FWHM, where no dip separates the peaks) is one
    component whose free Gaussian fit is stretched along the pair axis; a
    single star's fit differs from the PSF only by its noise.
    """
    with np.errstate(invalid="ignore"):
        d_ell = meas["ell"] - ell_psf
        d_fwhm = meas["fwhm"] - fwhm_psf
        wide = ((d_ell > DEBLEND_NSIG * meas["ell_err"]) & (d_ell > 0.05)) | (
            (d_fwhm > DEBLEND_NSIG * meas["fwhm_err"]) & (d_fwhm > 0.1 * fwhm_psf))
        return (meas["fit_ok"] & ~meas["saturated"] & ~meas["blended"] & ~meas["edge_stamp"]
                & (snr >= DEBLEND_SNR) & (meas["ell"] < DEBLEND_MAX_ELL) & wide)


def _pair_stamps(ctx, src, raw_win, level_b, rms_b, gain, r, c, half, members, partners, s0, fwhm_px):
    """Stamps (working scale, mesh sky plane removed), their usable-pixel masks and sky levels for joint fits.

    Sources other than ``members`` and ``partners`` (indices into ``src``) are masked.
    """
    st, inside = extract_stamps(raw_win, r, c, half)
    st = ctx.work(st, out=st)
    level, g_r, g_c = _sky_plane(level_b, r, c)
    d = np.arange(-half, half + 1, dtype=float)
    st -= level[:, None, None] + g_r[:, None, None] * d[None, :, None] + g_c[:, None, None] * d[None, None, :]
    st[~inside] = 0.0
    noise_all = gain * rms_b[src.row // BLOCK, src.col // BLOCK].astype(np.float64)
    nb = _neighbour_masks(r.astype(float), c.astype(float), half * np.sqrt(2.0) + 3.0 * fwhm_px, half, members,
                          src.row.astype(float), src.col.astype(float), src.value, noise_all, s0, partners)
    return st, inside & ~nb, level


def _refit_close_pairs(ctx, src, own, meas, raw_win, R0, C0, gain, level_b, rms_b, fwhm_px, abc_psf):
    """Refit the owned members of two-source components closer than 2 FWHM jointly with their partner (in place).

    The dip test splits such pairs, but fitting each star with its
    neighbour's pixels masked leaves the neighbour's wing in the stamp and
    pulls the two together by several sigma; the joint two-PSF fit does not.
    The stamp is centred midway between the two peaks, so both tiles that
    may own a member fit the same pixels.
    """
    ids = np.flatnonzero(own)
    order = np.argsort(src.label, kind="stable")
    lab_sorted = src.label[order]
    first = np.searchsorted(lab_sorted, src.label[ids])
    two = meas["blended"] & (meas["n_src_comp"] == 2) & meas["fit_ok"] & ~meas["saturated"]
    k = np.flatnonzero(two)
    if k.size == 0:
        return
    a, b = order[first[k]], order[np.minimum(first[k] + 1, order.size - 1)]
    partner = np.where(a == ids[k], b, a)
    fwhm_psf = FWHM_PER_SIGMA / (abc_psf[0] * abc_psf[2] - abc_psf[1] ** 2) ** 0.25
    i = ids[k]
    sep = np.hypot(src.row[i] - src.row[partner], src.col[i] - src.col[partner])
    close = (sep < 2.0 * fwhm_psf) & (src.label[partner] == src.label[i]) & (partner != i)
    k, i, partner, sep = k[close], i[close], partner[close], sep[close]
    if k.size == 0:
        return
    rc = (src.row[i] + src.row[partner]) // 2
    cc = (src.col[i] + src.col[partner]) // 2
    half = int(max(3, np.ceil(2.0 * fwhm_psf) + 2 + np.ceil(0.5 * sep.max())))
    st, usable, level = _pair_stamps(ctx, src, raw_win, level_b, rms_b, gain, rc, cc, half, i, partner,
                                     fwhm_psf / FWHM_PER_SIGMA, fwhm_px)
    a_own = meas["peak"][k]
    p0 = np.column_stack([meas["col"][k] - (cc + C0), meas["row"][k] - (rc + R0), a_own,
                          src.col[partner] - cc, src.row[partner] - rc,
                          a_own * src.value[partner] / src.value[i], np.zeros(k.size)])
    pp, cv, _, ok = fit_psf_pairs(st, usable, p0, np.tile(abc_psf, (k.size, 1)))
    area = 2.0 * np.pi / np.sqrt(abc_psf[0] * abc_psf[2] - abc_psf[1] ** 2)
    with np.errstate(all="ignore"):
        snr2 = pp[:, [2, 5]] / np.sqrt(np.stack([cv[:, 2, 2], cv[:, 5, 5]], axis=1))
    ok &= np.all(snr2 >= 5.0, axis=1)
    # The owned star is the component nearer its own start.
    d_own = np.hypot(pp[:, 0] - p0[:, 0], pp[:, 1] - p0[:, 1])
    d_oth = np.hypot(pp[:, 3] - p0[:, 0], pp[:, 4] - p0[:, 1])
    j = np.where(d_own <= d_oth, 0, 3)
    g = np.flatnonzero(ok)
    if g.size == 0:
        return
    jj, rows = j[g], k[g]
    q, cg = pp[g], cv[g]
    t = np.arange(g.size)
    meas["col"][rows] = cc[g] + C0 + q[t, jj]
    meas["row"][rows] = rc[g] + R0 + q[t, jj + 1]
    meas["dx"][rows] = meas["col"][rows] - (src.col[i[g]] + C0)
    meas["dy"][rows] = meas["row"][rows] - (src.row[i[g]] + R0)
    meas["sx"][rows] = np.sqrt(cg[t, jj, jj])
    meas["sy"][rows] = np.sqrt(cg[t, jj + 1, jj + 1])
    meas["flux"][rows] = area * q[t, jj + 2]
    meas["flux_err"][rows] = area * np.sqrt(cg[t, jj + 2, jj + 2])
    meas["peak"][rows] = q[t, jj + 2]
    # The sky offset of the joint fit is relative to the mesh at the stamp centre.
    meas["bkg"][rows] = q[:, 6] + level[g] - meas["bkg_level"][rows]


def _deblend(ctx, src, own, meas, raw_win, R0, C0, gain, level_b, rms_b, fwhm_px):
    """Split unresolved close pairs of one tile by a two-PSF fit; ``meas`` with the pairs' second stars appended.

    Candidates (:func:`deblend_candidates`) are refitted on one stamp by a
    free single Gaussian and by two Gaussians of the tile's PSF shape with
    a common sky (:func:`.centroid.fit_psf_pairs`, three starts along the
    fitted major axis). The pair is kept when its chi-square is lower by
    :data:`DEBLEND_DCHI2` residual variances and both stars have S/N >= 5;
    both are then ``blended``, with positions, fluxes and errors from the
    joint fit and the PSF's shape. Needs three good single stars in the tile
    for the PSF shape; with fewer, nothing is split.
    """
    with np.errstate(all="ignore"):
        snr = meas["flux"] / meas["flux_err"]
    ref = (meas["fit_ok"] & ~meas["saturated"] & ~meas["blended"] & (snr > 20) & (meas["ell"] < 0.3)
           & np.isfinite(meas["fwhm"]))
    if ref.sum() < 3:
        return meas
    abc_ref = _abc_from_shape(meas["fwhm"][ref], meas["ell"][ref], meas["theta"][ref])
    abc_psf = np.median(abc_ref, axis=0)
    _refit_close_pairs(ctx, src, own, meas, raw_win, R0, C0, gain, level_b, rms_b, fwhm_px, abc_psf)
    p_psf = np.array([[0.0, 0.0, 1.0, 0.0, *abc_psf]])
    _, _, fwhm_psf, ell_psf, _ = gaussian_shape(p_psf)
    fwhm_psf, ell_psf = float(fwhm_psf[0]), float(ell_psf[0])
    # The detection S/N (matched filter), not the fit's: a poor single fit of a pair inflates its errors.
    det_snr = src.value[own] / (gain * meas["noise"])
    cand = np.flatnonzero(deblend_candidates(meas, det_snr, fwhm_psf, ell_psf))
    if cand.size == 0 or not np.isfinite(fwhm_psf):
        return meas
    ids = np.flatnonzero(own)[cand]
    n = cand.size
    s0 = fwhm_psf / FWHM_PER_SIGMA
    half = int(max(3, np.ceil(2.0 * fwhm_psf) + 2))
    r, c = src.row[ids], src.col[ids]
    st, usable, level = _pair_stamps(ctx, src, raw_win, level_b, rms_b, gain, r, c, half, ids, None, s0, fwhm_px)
    # The single star, refitted on this stamp and mask (free shape).
    x0 = meas["col"][cand] - (c + C0)
    y0 = meas["row"][cand] - (r + R0)
    abc1 = _abc_from_shape(meas["fwhm"][cand], meas["ell"][cand], meas["theta"][cand])
    p1 = np.column_stack([x0, y0, meas["peak"][cand], meas["bkg"][cand], abc1])
    p1, _, rv1, ok1 = fit_gaussians(st, usable, p1, n_iter=15)
    npix = usable.reshape(n, -1).sum(axis=1)
    chi1 = rv1 * np.maximum(npix - 7, 1)
    # Starts: the fitted centroid split along the major axis, so that the
    # pair's second moment equals the fit's: f1 f2 sep^2 = excess variance.
    flux1, _, _, _, theta1 = gaussian_shape(p1)
    u = np.column_stack([np.cos(np.radians(theta1)), np.sin(np.radians(theta1))])
    cov1 = np.linalg.inv(np.stack([[p1[:, 4], p1[:, 5]], [p1[:, 5], p1[:, 6]]]).transpose(2, 0, 1))
    cov_psf = np.linalg.inv(np.array([[abc_psf[0], abc_psf[1]], [abc_psf[1], abc_psf[2]]]))
    excess = np.einsum("ni,nij,nj->n", u, cov1, u) - np.einsum("ni,ij,nj->n", u, cov_psf, u)
    excess = np.maximum(np.nan_to_num(excess, nan=0.0), 0.25 * s0 ** 2)
    a_tot = np.nan_to_num(flux1, nan=0.0) * np.sqrt(np.linalg.det(np.linalg.inv(cov_psf))) / (2.0 * np.pi)
    starts = []
    for f2, sgn in ((0.5, 1.0), (0.25, 1.0), (0.25, -1.0)):
        f1 = 1.0 - f2
        sep = np.sqrt(excess / (f1 * f2))
        uu = sgn * u
        starts.append(np.column_stack([
            p1[:, 0] - f2 * sep * uu[:, 0], p1[:, 1] - f2 * sep * uu[:, 1], np.maximum(f1 * a_tot, 1e-6),
            p1[:, 0] + f1 * sep * uu[:, 0], p1[:, 1] + f1 * sep * uu[:, 1], np.maximum(f2 * a_tot, 1e-6),
            p1[:, 3]]))
    k3 = len(starts)
    pp, cv, chi2, ok2 = fit_psf_pairs(np.tile(st, (k3, 1, 1)), np.tile(usable, (k3, 1, 1)),
                                      np.concatenate(starts), np.tile(abc_psf, (k3 * n, 1)))
    chi2 = np.where(ok2, chi2, np.inf).reshape(k3, n)
    best = np.argmin(chi2, axis=0)
    pick = best * n + np.arange(n)
    pp, cv, chi2, ok2 = pp[pick], cv[pick], chi2[best, np.arange(n)], ok2[pick]
    rv2 = chi2 / np.maximum(npix - 7, 1)
    area = 2.0 * np.pi / np.sqrt(abc_psf[0] * abc_psf[2] - abc_psf[1] ** 2)
    with np.errstate(all="ignore"):
        fl = area * pp[:, [2, 5]]
        fl_err = area * np.sqrt(np.stack([cv[:, 2, 2], cv[:, 5, 5]], axis=1))
        sep = np.hypot(pp[:, 3] - pp[:, 0], pp[:, 4] - pp[:, 1])
        split = (ok1 & ok2 & ((chi1 - chi2) > DEBLEND_DCHI2 * rv2) & np.all(fl / fl_err >= 5.0, axis=1)
                 & (sep > 0.25 * fwhm_psf) & (sep < 2.5 * fwhm_psf))
    k = np.flatnonzero(split)
    if k.size == 0:
        return meas
    parent = cand[k]
    out = {key: np.concatenate([v, v[parent]]) for key, v in meas.items()}
    n0 = meas["row"].size
    for j, rows in ((0, parent), (1, n0 + np.arange(k.size))):
        q = pp[k]
        dx, dy = q[:, 3 * j], q[:, 3 * j + 1]
        out["dx"][rows], out["dy"][rows] = dx, dy
        out["col"][rows] = c[k] + C0 + dx
        out["row"][rows] = r[k] + R0 + dy
        out["sx"][rows] = np.sqrt(cv[k, 3 * j, 3 * j])
        out["sy"][rows] = np.sqrt(cv[k, 3 * j + 1, 3 * j + 1])
        out["flux"][rows], out["flux_err"][rows] = fl[k, j], fl_err[k, j]
        out["peak"][rows] = q[:, 3 * j + 2]
        out["bkg"][rows] = q[:, 6]
        out["bkg_level"][rows] = level[k]
        out["fwhm"][rows], out["ell"][rows] = fwhm_psf, ell_psf
        out["theta"][rows] = float(gaussian_shape(p_psf)[4][0])
        out["fwhm_err"][rows] = np.nan
        out["ell_err"][rows] = np.nan
        out["fit_ok"][rows] = True
        out["blended"][rows] = True
        out["n_src_comp"][rows] = meas["n_src_comp"][parent] + 1
    return out


def _concat(parts):
    keys = parts[0].keys()
    return {k: np.concatenate([p[k] for p in parts]) for k in keys}


def _estimate_fwhm(meas):
    """Median FWHM of the well-measured, unsaturated single sources, or None."""
    snr = meas["flux"] / meas["flux_err"]
    good = meas["fit_ok"] & ~meas["saturated"] & (snr > 20) & (meas["ell"] < 0.3)
    if good.sum() < 10:
        return None
    return float(np.median(meas["fwhm"][good]))


def _pilot_tiles(tiles, shape, n_pilot=N_PILOT):
    """Indices of the tiles nearest the centres of the four quadrants (all, when few)."""
    if len(tiles) <= n_pilot:
        return list(range(len(tiles)))
    centres = np.array([[(t[0][0] + t[0][1]) / 2, (t[0][2] + t[0][3]) / 2] for t in tiles])
    q = np.array([[f * shape[0], g * shape[1]] for f in (0.25, 0.75) for g in (0.25, 0.75)])
    pick = cKDTree(centres).query(q)[1]
    return sorted(set(int(i) for i in pick))


def detect_stars(image, *, pixsize_um, polarity="auto", saturation=None, threshold_sigma=5.0, scale="auto",
                 fwhm_px=None, box_px=64, min_area=2, edge_margin_px=None, dip_sigma=4.0,
                 sharp_ratio=0.75, max_ellipticity=0.5, tile_px=DEFAULT_TILE_PX, workers=None,
                 verbose=False, progress=None):
    """Detect and measure the star images of a scanned plate.

    Parameters
    ----------
    image : array-like, shape (NAXIS2, NAXIS1)
        The scan ``img[row, col]``; uint8, uint16 or float; an ndarray, a
        memory map, or any object with ``shape``, ``dtype`` and numpy-style
        slicing (:class:`pipeline.io.ScaledImage`). It is read
        tile by tile, never copied whole.
    pixsize_um : float or (float, float)
        Pixel size ``(PIXSIZE1, PIXSIZE2)`` along columns and rows, um.
    polarity : {"auto", "negative", "positive"}
        ``"negative"``: stars dark on a bright sky (a negative in
        transmission); ``"positive"``: bright on dark; ``"auto"``: decided
        from the data.
    saturation : float, optional
        Clip level in image units (the extreme value star cores reach: high
        for positive, low for negative scans). Default: found from the data,
        if the cores are clipped flat.
    threshold_sigma : float
        Detection threshold in units of the matched-filtered noise.
    scale : {"auto", "linear", "density"}
        Pixel scale the stars are measured on. ``"density"``: photographic
        density ``-log10(counts)`` of a negative scanned in transmission, in
        which fog adds, grain is uniform and star images keep their shape
        (flux, peak and noise are then in density units); ``"linear"``: the
        counts as they are (bright-on-dark after the flip); ``"auto"``:
        density for negatives, linear for positives.
    fwhm_px : float, optional
        Stellar FWHM for the matched filter, pixels. Default: 3 px, then
        the median FWHM of the fitted stars (of up to four pilot tiles) if
        that differs by over 30 %.
    box_px : int
        Background mesh box, pixels.
    min_area : int
        Smallest component above the threshold, pixels.
    edge_margin_px : float, optional
        Sources closer than this to the scan border are flagged ``EDGE``
        (default ``max(10, 3 FWHM)``).
    dip_sigma : float
        A secondary peak is a separate source when the filtered image dips
        below it by this many filtered-noise sigma towards the higher peak.
    sharp_ratio : float
        Sources with FWHM below this fraction of the stellar locus at their
        flux (and 4 standard errors below the locus, at S/N >= 10) are dust
        (``SHARP | ARTEFACT``).
    max_ellipticity : float
        Fits more elongated than this are hairs/scratches (``LINEAR | ARTEFACT``).
    tile_px : int
        Side of the tile cores, pixels (a halo of 64 px is added).
    workers : int, optional
        Threads over tiles (default: 2, or 1 on a single core).
    verbose : bool
        Progress on stderr.
    progress : callable, optional
        ``progress(done, total)`` after each tile.

    Returns
    -------
    astropy.table.Table
        One row per source, sorted by flux (descending): ``x_mm, y_mm``
        (plate frame), ``flux`` (background-subtracted, bright-on-dark, in
        working units x pixels: counts, or density when ``meta["scale"]`` is
        ``"density"``), ``sigma_x_um, sigma_y_um`` (standard errors
        of the position), ``col, row`` (pixels), ``peak`` (working units),
        ``fwhm_px``, ``ellipticity`` (1 - b/a), ``theta_deg`` (major axis
        from +col towards +row), ``background`` (local sky, raw image units),
        ``snr`` (flux / its error), ``flags`` (bits of
        :data:`pipeline.detect.artefacts.FLAG_BITS`) and boolean columns
        ``saturated, blended, edge, artefact``. ``meta`` holds the polarity,
        pixel size, scan size, kernel FWHM, noise and the flag bits.
    """
    from pipeline.errors import PlateError

    t_start = time.perf_counter()
    say = (lambda msg: print(f"detect: {msg} [{time.perf_counter() - t_start:.2f} s]",
                             file=sys.stderr, flush=True)) if verbose else None
    raw = image if (hasattr(image, "shape") and hasattr(image, "dtype")) else np.asarray(image)
    if len(raw.shape) != 2 or min(raw.shape) < 16:
        raise PlateError("<image>", f"detection needs a 2-D image of at least 16 x 16 pixels, got shape {raw.shape}")
    if scale not in SCALES:
        raise PlateError("<image>", f"scale must be one of {', '.join(SCALES)}, got {scale!r}")
    if polarity not in POLARITIES:
        raise PlateError("<image>", f"polarity must be one of {', '.join(POLARITIES)}, got {polarity!r}")
    px_um = np.broadcast_to(np.asarray(pixsize_um, dtype=float), (2,))
    if not np.all(np.isfinite(px_um) & (px_um > 0)):
        raise PlateError("<image>", f"pixel size must be positive, got {pixsize_um!r}")
    dtype = np.dtype(raw.dtype)
    if dtype.kind not in "uif":
        raise PlateError("<image>", f"the scan must hold integers or floats, got {dtype}")
    if isinstance(raw, np.ndarray) and not raw.flags.c_contiguous:
        raw = np.ascontiguousarray(raw)
    n_rows, n_cols = raw.shape
    if scale == "density" and polarity == "positive":
        raise PlateError("<image>", "the density scale is for negatives (stars dark in transmission)")

    # 1. One sampled pass: raw sky, tails, extremes, and the sky in density if it may serve.
    maybe_density = scale == "density" or (scale == "auto" and polarity != "positive")
    lut = None
    floor = 1e-30
    transform = None
    if maybe_density:
        coarse = np.asarray(raw[::max(1, n_rows // 64), ::max(1, n_cols // 64)], dtype=np.float64)
        floor = max(1e-4 * float(np.nanmedian(coarse)), 1e-30)
        if dtype.kind in "ui" and dtype.itemsize <= 2:
            lo = int(np.iinfo(dtype).min)
            if lo == 0:
                values = np.arange(0, int(np.iinfo(dtype).max) + 1, dtype=np.float64)
                lut = (-np.log10(np.maximum(values, floor))).astype(np.float32)

        def transform(sorted_samples):
            # Density falls as counts rise: reversed rows stay sorted.
            return (-np.log10(np.maximum(sorted_samples[:, ::-1].astype(np.float64), floor))).astype(np.float32)

    n_workers = int(workers) if workers else min(2, os.cpu_count() or 1)
    if n_workers > 1:
        with ThreadPoolExecutor(n_workers) as sp:
            sv = survey(raw, box_px=box_px, max_samples=512, transform=transform, map_fn=sp.map)
    else:
        sv = survey(raw, box_px=box_px, max_samples=512, transform=transform)
    mode_raw, sig_raw = sv.raw[0], sv.raw[1]
    votes, confidence = None, None
    n_hi, n_lo = sv.n_bright, sv.n_dark
    if polarity == "auto":
        # Star-like images vote (one each), not tail pixels: a negative's
        # clear scratches and pinholes fill the bright tail (issue 15).
        mesh_raw = mesh_from_stats(sv.raw, sv.geometry, (n_rows, n_cols))
        votes = vote_polarity(raw, mesh_raw, fwhm_px=float(fwhm_px) if fwhm_px else DEFAULT_FWHM_PX,
                              k_sigma=float(threshold_sigma))
        del mesh_raw
        if votes["n_bright"] + votes["n_dark"] > 0:
            pol, confidence = decide_from_votes(votes["n_bright"], votes["n_dark"])
        else:
            pol, confidence = decide_polarity(sv.n_bright, sv.n_dark), 0.5
    else:
        pol = polarity
    sign = 1.0 if pol == "positive" else -1.0
    if scale == "density" and sign > 0:
        raise PlateError("<image>", "the density scale is for negatives (stars dark in transmission)")
    if say:
        how = ("given" if votes is None else
               f"star-like images {votes['n_bright']} bright, {votes['n_dark']} dark, confidence {confidence:.2f}")
        say(f"polarity {pol} ({how}; tails: {n_hi} bright, {n_lo} dark of {sv.n_samples} sampled pixels)")
    sky_raw, rms_raw = float(np.median(mode_raw)), float(np.median(sig_raw))
    if saturation is not None:
        sat_level = float(saturation)
    elif sign > 0:
        sat_level = find_saturation(sv.vmax, sv.n_max, sky_raw, rms_raw, sign)
    else:
        sat_level = find_saturation(sv.vmin, sv.n_min, sky_raw, rms_raw, sign)
    density = scale == "density" or (scale == "auto" and sign < 0)
    if density:
        # Transmission -> photographic density, where fog is additive, grain
        # has one level and star images keep their shape: D = -log10(counts)
        # (the scanner's unknown full scale is a constant the sky absorbs).
        mesh = mesh_from_stats(sv.transformed, sv.geometry, (n_rows, n_cols))
    else:
        mode, sig, kept, skew = sv.raw
        mesh = mesh_from_stats((sign * mode, sig, kept, sign * skew), sv.geometry, (n_rows, n_cols))
        lut = None
    del sv
    ctx = _Context(raw=raw, sign=sign, density=density, floor=floor, lut=lut, mesh=mesh,
                   sat_level=sat_level, threshold_sigma=float(threshold_sigma), min_area=int(min_area),
                   dip_sigma=float(dip_sigma), fill=float(np.median(mesh.level)))
    if say:
        say(f"background mesh {mesh.level.shape[0]}x{mesh.level.shape[1]} boxes of {box_px} px "
            f"({'density' if density else 'linear'} scale), sky {np.median(mesh.level):.4g}, "
            f"noise {mesh.global_rms:.4g}")

    # 2. Tiles: pilot tiles fix the kernel FWHM, then the rest.
    tiles = tile_grid((n_rows, n_cols), int(tile_px))
    pilots = _pilot_tiles(tiles, (n_rows, n_cols))
    results = [None] * len(tiles)
    done = [0]
    lock = threading.Lock()

    def run(indices, fwhm_k, pool):
        def one(i):
            res = _process_tile(ctx, tiles[i], fwhm_k)
            with lock:
                done[0] += 1
                if progress is not None:
                    progress(done[0], len(tiles))
            return res
        return list(pool.map(one, indices)) if pool is not None else [one(i) for i in indices]

    pool = ThreadPoolExecutor(n_workers) if n_workers > 1 and len(tiles) > 1 else None
    try:
        fwhm_k = float(fwhm_px) if fwhm_px is not None else DEFAULT_FWHM_PX
        for attempt in range(3):
            done[0] = 0          # a rerun of the pilots starts the count again
            pilot_res = run(pilots, fwhm_k, pool)
            est = _estimate_fwhm(_concat(pilot_res)) if fwhm_px is None else None
            if say:
                n_src = sum(r["row"].size for r in pilot_res)
                say(f"kernel FWHM {fwhm_k:.2f} px on {len(pilots)} pilot tile(s): {n_src} sources "
                    f"(stars' FWHM {est if est is None else round(est, 2)})")
            if est is None or abs(est / fwhm_k - 1.0) < 0.3 or attempt == 2:
                break
            fwhm_k = float(np.clip(est, 1.0, 30.0))
        for i, r in zip(pilots, pilot_res):
            results[i] = r
        rest = [i for i in range(len(tiles)) if results[i] is None]
        for i, r in zip(rest, run(rest, fwhm_k, pool)):
            results[i] = r
    finally:
        if pool is not None:
            pool.shutdown()
    tile_gains = np.concatenate([r.pop("tile_gain") for r in results])
    meas = _concat(results)
    gain = float(np.median(tile_gains))
    if say:
        say(f"{len(tiles)} tile(s) of up to {tile_px} px: {meas['row'].size} sources measured")

    # 3. Flags over the plate and the table.
    tab = _build_table(meas, fwhm_k, ctx, px_um, (n_rows, n_cols), edge_margin_px, sharp_ratio,
                       max_ellipticity)
    tab.meta.update({
        "polarity": pol, "polarity_tail_pixels": [int(n_hi), int(n_lo)],
        "polarity_source": "given" if votes is None else "star-like images",
        "polarity_star_images": None if votes is None else [int(votes["n_bright"]), int(votes["n_dark"])],
        "polarity_confidence": confidence,
        "scale": "density" if density else "linear",
        "pixsize_um": [float(px_um[0]), float(px_um[1])],
        "naxis1": int(n_cols), "naxis2": int(n_rows),
        "fwhm_kernel_px": fwhm_k, "threshold_sigma": float(threshold_sigma),
        "filtered_noise_gain": gain,
        "sky_level": float(np.median(mesh.level)), "sky_noise": mesh.global_rms,
        "saturation": sat_level, "background_box_px": int(box_px),
        "tiles": len(tiles), "tile_px": int(tile_px), "workers": n_workers,
        "flag_bits": dict(af.FLAG_BITS),
        "frame": "x_mm = (col - (NAXIS1-1)/2) * PIXSIZE1/1000; y_mm = (row - (NAXIS2-1)/2) * PIXSIZE2/1000",
        "detect_seconds": round(time.perf_counter() - t_start, 3),
    })
    if say:
        say(f"{len(tab)} sources, {int(tab['artefact'].sum())} artefacts, "
            f"{int(tab['saturated'].sum())} saturated")
    return tab


def _bkg_to_raw(ctx, level, b):
    """Mesh level plus fitted local sky (working units) -> raw image units."""
    if ctx.density:
        return 10.0 ** (-(level + b))
    return ctx.sign * (level + b)


def _build_table(meas, fwhm_k, ctx, px_um, shape, edge_margin_px, sharp_ratio, max_ellipticity):
    n_rows, n_cols = shape
    n = meas["row"].size
    flags = np.zeros(n, dtype=np.int32)
    flags[meas["saturated"]] |= af.SATURATED
    flags[meas["blended"]] |= af.BLENDED
    margin = edge_margin_px if edge_margin_px is not None else max(10.0, 3.0 * fwhm_k)
    row, col = meas["row"], meas["col"]
    near = (row < margin) | (col < margin) | (row > n_rows - 1 - margin) | (col > n_cols - 1 - margin)
    flags[near | meas["edge_stamp"]] |= af.EDGE
    flags[~meas["fit_ok"]] |= af.NOFIT
    with np.errstate(all="ignore"):
        logf = np.log10(np.maximum(meas["flux"], 1e-30))
        snr = meas["flux"] / meas["flux_err"]
    trusted = meas["fit_ok"] & ~meas["saturated"] & ~meas["blended"] & (snr > 15) & (meas["ell"] < 0.3)
    locus = af.stellar_locus(logf[trusted], meas["fwhm"][trusted])
    # Below S/N 10 a fitted width is too unstable to call a source dust.
    sharp = (af.sharp_flags(logf, meas["fwhm"], meas["fwhm_err"], locus, sharp_ratio)
             & ~meas["saturated"] & (snr >= 10))
    with np.errstate(all="ignore"):
        elong = np.sqrt(meas["var_major"] / np.maximum(meas["var_minor"], 1e-12))
    major = np.sqrt(meas["var_major"])
    linear = af.linear_flags(meas["ell"], meas["ell_err"], elong, major, meas["n_src_comp"],
                             meas["fit_ok"], fwhm_k, max_ellipticity)
    # A faint star's component above the threshold can be a sliver; only a
    # component longer than any star pair is a hair at any S/N.
    very_long = (elong > 4.0) & (major > 4.0 * fwhm_k)
    linear &= (snr >= 10) | very_long
    flags[sharp] |= af.SHARP | af.ARTEFACT
    flags[linear] |= af.LINEAR | af.ARTEFACT
    # The fit's S/N uses the stamp's own residuals, the detection the noise
    # map: a source found at k sigma whose fit says below k/2 is a noise
    # peak where the map under-states the local noise (a real star at the
    # threshold measures k +- 1). Saturated images are fitted to their wings.
    noise_peak = (snr < NOISE_SNR_FRACTION * ctx.threshold_sigma) & ~meas["saturated"]
    flags[noise_peak] |= af.NOISE | af.ARTEFACT

    x_mm = (col - (n_cols - 1) / 2.0) * px_um[0] / 1000.0
    y_mm = (row - (n_rows - 1) / 2.0) * px_um[1] / 1000.0
    order = np.lexsort((col, row, -np.nan_to_num(meas["flux"], nan=-np.inf)))
    t = Table()
    t["x_mm"] = x_mm[order] * u.mm
    t["y_mm"] = y_mm[order] * u.mm
    t["flux"] = meas["flux"][order]
    t["sigma_x_um"] = (meas["sx"] * px_um[0])[order] * u.um
    t["sigma_y_um"] = (meas["sy"] * px_um[1])[order] * u.um
    t["col"] = col[order] * u.pix
    t["row"] = row[order] * u.pix
    t["peak"] = meas["peak"][order]
    t["fwhm_px"] = meas["fwhm"][order] * u.pix
    t["ellipticity"] = meas["ell"][order]
    t["theta_deg"] = meas["theta"][order] * u.deg
    t["background"] = _bkg_to_raw(ctx, meas["bkg_level"], meas["bkg"])[order]
    t["snr"] = snr[order]
    t["flags"] = flags[order]
    for name in ("saturated", "blended", "edge", "artefact"):
        t[name] = (flags[order] & af.FLAG_BITS[name]) != 0
    t["flux"].description = ("background-subtracted flux (stars positive), working units x pixels "
                             "(counts, or density for meta scale = density)")
    t["peak"].description = "fitted peak above the local sky (extrapolated for saturated images), working units"
    t["background"].description = "local sky at the star, raw image units"
    t["sigma_x_um"].description = "standard error of x from the fit covariance"
    t["sigma_y_um"].description = "standard error of y from the fit covariance"
    t["flags"].description = "bits: " + ", ".join(f"{k}={v}" for k, v in af.FLAG_BITS.items())
    return t
