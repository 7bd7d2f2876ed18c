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
   fit (:func:`.deblend.deblend_close_pairs`). Peak memory is a few tiles, whatever the
   scan size; the scan itself may be a memory map.
3. Shape flags over the whole plate (the stellar locus) and the table
   (:mod:`.artefacts`, :func:`.table.build_table`).

This module is the driver (survey, polarity, tiling, threads, kernel FWHM);
the jobs are :mod:`.scan` (working scale, block maps), :mod:`.measure`
(per-source fits), :mod:`.deblend` (close pairs) and :mod:`.table`.

The table is a valid star list of plate-io.md (``x_mm, y_mm, flux,
sigma_x_um, sigma_y_um``) in the plate frame of plate-model.md:
``x_mm = (col - (NAXIS1 - 1) / 2) PIXSIZE1 / 1000``, likewise ``y_mm`` from
``row``.
"""
from __future__ import annotations

import logging
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from scipy.spatial import cKDTree

from pipeline.detect import artefacts as af
from pipeline.detect.background import mesh_from_stats, survey
from pipeline.detect.deblend import deblend_close_pairs
from pipeline.detect.disc import DISC_DIP_FRACTION, RIM_FRACTION, disc_components, measure_discs
from pipeline.detect.footprint import find_footprint
from pipeline.detect.measure import measure_tile
from pipeline.detect.polarity import decide as decide_from_votes
from pipeline.detect.polarity import vote as vote_polarity
from pipeline.detect.scan import BLOCK, block_maps, TileContext
from pipeline.detect.segment import (
    component_moments, filtered_noise_gain, find_peaks, kernel_noise_gain, label_sparse,
    matched_filter_cv, split_peaks, threshold_indices)
from pipeline.detect.table import build_table

POLARITIES = ("auto", "negative", "positive")
# The matched filter of the tiles: OpenCV's sepFilter2D, 3.1x faster than our
# numpy one on a 2,176^2 tile and equal to float32 rounding (bench/detect.py);
# the labelling stays ours (label_sparse, 20x faster than OpenCV's on a full mask).
FILTER = matched_filter_cv
SCALES = ("auto", "linear", "density")
DEFAULT_FWHM_PX = 3.0
HALO_PX = 64         # tile overlap: > the largest stamp half-size (40) + filter radius
DEFAULT_TILE_PX = 2048
N_PILOT = 4          # tiles that fix the kernel FWHM on a large scan
THREADS_ENV = "PIPELINE_DETECT_THREADS"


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


def default_threads() -> int:
    """Threads over tiles when not given: ``PIPELINE_DETECT_THREADS`` (batch's workers: 1, the processes
    share the cores), else 2, or 1 on a single core."""
    try:
        n = int(os.environ.get(THREADS_ENV, ""))
    except ValueError:
        n = 0
    return n if n >= 1 else min(2, os.cpu_count() or 1)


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
    level_b, rms_b = block_maps(ctx.mesh, R0, R1, C0, C1)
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
    # Discs (saturated bright stars, tens of px): one source each, not the bumps of their tops.
    is_disc, vmax, r_half = disc_components(lab, n, np.maximum(filtered.ravel()[idx] - sky_pix, 0.0), fwhm_px)
    dip_fraction = np.where(is_disc[plab], DISC_DIP_FRACTION, 0.05)
    src = split_peaks(filtered, prow, pcol, pval, plab, noise_f, base=base, dip_sigma=ctx.dip_sigma,
                      dip_fraction=dip_fraction)
    del filtered
    gr, gc = src.row + R0, src.col + C0
    own = (gr >= r0) & (gr < r1) & (gc >= c0) & (gc < c1)
    meas = measure_tile(ctx, src, comps, own, raw_win, R0, C0, fwhm_px, gain, level_b, rms_b)
    li = src.label[own] - 1
    n_src_comp = np.bincount(src.label, minlength=comps.n + 1)[src.label]
    meas["blended"] = src.blended[own]
    meas["n_src_comp"] = n_src_comp[own]
    meas["var_major"] = comps.var_major[li]
    meas["var_minor"] = comps.var_minor[li]
    meas["comp_area"] = comps.area[li]
    meas["gain"] = np.full(meas["row"].size, gain)
    _measure_discs(ctx, src, own, (is_disc, vmax, r_half), meas, raw_win, R0, C0, level_b, rms_b, fwhm_px)
    meas = deblend_close_pairs(ctx, src, own, meas, raw_win, R0, C0, gain, level_b, rms_b, fwhm_px)
    meas["tile_gain"] = np.array([gain])
    return meas


def _measure_discs(ctx, src, own, discs, meas, raw_win, R0, C0, level_b, rms_b, fwhm_px):
    """Discs' main sources: the centre from the disc's edge, the error from its scatter (:mod:`.disc`), in place."""
    is_disc, vmax, r_half = discs
    ids = np.flatnonzero(own)
    # Sources of a disc's component above its rim: discs themselves (a
    # bright star's disc and a fainter one merged into its wings); a source
    # whose own half-maximum region is small keeps its Gaussian fit.
    k = np.flatnonzero(is_disc[src.label[ids]] & (src.value[ids] > RIM_FRACTION * vmax[src.label[ids]]))
    if k.size == 0:
        return
    d = measure_discs(ctx, raw_win, src.row[ids[k]], src.col[ids[k]], level_b, rms_b, fwhm_px, HALO_PX - 4,
                      r_half[src.label[ids[k]]])
    # A source of a disc whose Gaussian fit failed is left on the windowed centroid, which on a clipped top
    # is not determined (the window lies on flat pixels wherever it sits: it stopped 0.2-3 px from the star,
    # its error from the scanner's noise 0.003-0.02 px, pulls of 10-590 on the 1975-like plate). Such a
    # source takes the edge fit whenever its contour is a clipped disc's (filled and flat), if smaller than
    # the disc rule's radius too; where it is not (a pair of discs merged at half the top, a hair), the
    # source is SATURATED and its error no smaller than the contour's (its 2 theta term: 2-17 px) or, with
    # no contour fitted, than half the half-maximum radius of its component.
    nofit = ~meas["fit_ok"][k]
    ok = d["ok"] | (d["shape_ok"] & nofit)
    lost = nofit & ~ok
    if lost.any():
        kl = k[lost]
        floor = np.where(d["fitted"][lost], d["s_col"][lost], 0.5 * r_half[src.label[ids[kl]]])
        meas["sx"][kl] = np.hypot(meas["sx"][kl], floor)
        meas["sy"][kl] = np.hypot(meas["sy"][kl], floor)
        meas["saturated"][kl] = True
    k = k[ok]
    meas["row"][k] = d["row"][ok] + R0
    meas["col"][k] = d["col"][ok] + C0
    meas["sx"][k], meas["sy"][k] = d["s_col"][ok], d["s_row"][ok]
    meas["flux"][k], meas["flux_err"][k] = d["flux"][ok], d["flux_err"][ok]
    meas["fwhm"][k] = 2.0 * d["radius"][ok]      # the disc's diameter at half its top
    meas["ell"][k] = d["ell"][ok]
    meas["fwhm_err"][k] = np.nan
    meas["ell_err"][k] = np.nan
    meas["peak"][k] = d["top"][ok]
    meas["saturated"][k] = True
    meas["fit_ok"][k] = True
    meas["disc"][k] = True
    # Two sources of one component may converge on the same disc (a second
    # disc merged into the first's wing, or a bump that passed the dip test):
    # the later ones are duplicates.
    if k.size > 1:
        pos = np.column_stack([meas["row"][k], meas["col"][k]])
        rad = np.maximum(0.25 * d["radius"][ok], 2.0)
        order = np.argsort(-meas["flux"][k])
        taken = np.zeros(k.size, dtype=bool)
        tree = cKDTree(pos)
        for a in order:
            if taken[a]:
                continue
            near = [b for b in tree.query_ball_point(pos[a], rad[a]) if b != a and not taken[b]]
            taken[near] = True
            meas["duplicate"][k[near]] = True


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
                 exposed_area=True, verbose=False, progress=None):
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
        Threads over tiles (default: the environment's ``PIPELINE_DETECT_THREADS``,
        which ``batch`` sets to 1 in its worker processes, else 2, or 1 on a
        single core).
    exposed_area : bool
        Find the exposed format (:mod:`.footprint`: an unexposed margin, the
        plate's edge or holder are left out): the sky mesh and the polarity
        vote use only the exposed area, and sources outside it or within a
        block + 3 FWHM of its boundary are flagged ``OUTSIDE | EDGE``.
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
    # through logging (pipeline/progress.py writes it above the tiles' bar, -q silences it)
    say = (lambda msg: logging.getLogger("pipeline.detect").info(
        "%s [%.2f s]", msg, time.perf_counter() - t_start)) if verbose else None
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
        if dtype.kind in "ui":
            # A count of 0 on an integer scan is "below half a count", not a
            # density of -log10(1e-4 sky): on the clipped discs of an 8-bit
            # scan (2-3 counts) zeros were spikes of 2 in density.
            floor = max(floor, 0.5)
        if dtype.kind in "ui" and dtype.itemsize <= 2:
            lo = int(np.iinfo(dtype).min)
            if lo == 0:
                values = np.arange(0, int(np.iinfo(dtype).max) + 1, dtype=np.float64)
                lut = (-np.log10(np.maximum(values, floor))).astype(np.float32)

        def transform(sorted_samples):
            # Density falls as counts rise: reversed rows stay sorted.
            if lut is not None:
                # the table holds these very values (float64 log10, then float32) for every count: a look-up
                # instead of a log10 of 10^7 samples on an 85 Mpix scan
                return lut[sorted_samples[:, ::-1].astype(np.intp)]
            return (-np.log10(np.maximum(sorted_samples[:, ::-1].astype(np.float64), floor))).astype(np.float32)

    n_workers = int(workers) if workers else default_threads()
    if n_workers > 1:
        with ThreadPoolExecutor(n_workers) as sp:
            sv = survey(raw, box_px=box_px, max_samples=512, transform=transform, map_fn=sp.map)
            fp = find_footprint(raw, map_fn=sp.map) if exposed_area else None
    else:
        sv = survey(raw, box_px=box_px, max_samples=512, transform=transform)
        fp = find_footprint(raw) if exposed_area else None
    if fp is not None and fp.whole:
        fp = None
    excl = fp.box_outside_fraction(*sv.geometry) > 0 if fp is not None else None
    if say and fp is not None:
        say(f"exposed area: {100 * (1 - fp.outside_fraction()):.1f} % of the scan "
            f"(blocks of {fp.block} px); the rest is left out")
    mode_raw, sig_raw = sv.raw[0], sv.raw[1]
    votes, confidence = None, None
    n_hi, n_lo = sv.n_bright, sv.n_dark
    if polarity == "auto":
        # Star-like images vote (one each), not tail pixels: a negative's
        # clear scratches and pinholes fill the bright tail.
        mesh_raw = mesh_from_stats(sv.raw, sv.geometry, (n_rows, n_cols), exclude=excl)
        votes = vote_polarity(raw, mesh_raw, fwhm_px=float(fwhm_px) if fwhm_px else DEFAULT_FWHM_PX,
                              k_sigma=float(threshold_sigma), footprint=fp)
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
        mesh = mesh_from_stats(sv.transformed, sv.geometry, (n_rows, n_cols), exclude=excl)
    else:
        mode, sig, kept, skew = sv.raw
        mesh = mesh_from_stats((sign * mode, sig, kept, sign * skew), sv.geometry, (n_rows, n_cols),
                               exclude=excl)
        lut = None
    del sv
    ctx = TileContext(raw=raw, sign=sign, density=density, floor=floor, lut=lut, mesh=mesh,
                   sat_level=sat_level, threshold_sigma=float(threshold_sigma), min_area=int(min_area),
                   dip_sigma=float(dip_sigma), fill=float(np.median(mesh.level)), footprint=fp)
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
    tab = build_table(meas, fwhm_k, ctx, px_um, (n_rows, n_cols), edge_margin_px, sharp_ratio,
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
        "exposed_fraction": 1.0 if fp is None else round(1.0 - fp.outside_fraction(), 4),
        "tiles": len(tiles), "tile_px": int(tile_px), "workers": n_workers,
        "flag_bits": dict(af.FLAG_BITS),
        "frame": "x_mm = (col - (NAXIS1-1)/2) * PIXSIZE1/1000; y_mm = (row - (NAXIS2-1)/2) * PIXSIZE2/1000",
        "detect_seconds": round(time.perf_counter() - t_start, 3),
    })
    if say:
        say(f"{len(tab)} sources, {int(tab['artefact'].sum())} artefacts, "
            f"{int(tab['saturated'].sum())} saturated")
    return tab
