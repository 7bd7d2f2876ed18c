"""Star images on a scan -> star table: the detection stage, array in, table out.

Stages (each a function that a later tiled driver can call per tile):

1. background and noise mesh on the raw scan (:mod:`.background`);
2. polarity from the tails of the background-subtracted pixels, then the
   image is turned bright-on-dark: a negative (scanned in transmission) by
   default into photographic density ``-log10(counts)``, a positive as it is;
3. matched filter, threshold in units of the filtered noise, 8-connected
   components, peaks split where the filtered image dips (:mod:`.segment`);
4. per source a batched Gaussian fit with local background on a stamp,
   saturated pixels masked (:mod:`.centroid`);
5. shape flags (:mod:`.artefacts`) and the table.

The table is a valid star list of plate-io.md (``x_mm, y_mm, flux,
sigma_x_um, sigma_y_um``) in the plate frame of plate-model.md:
``x_mm = (col - (NAXIS1 - 1) / 2) PIXSIZE1 / 1000``, likewise ``y_mm`` from
``row``.
"""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass

import numpy as np
from astropy import units as u
from astropy.table import Table
from scipy.spatial import cKDTree

from pipeline.detect import artefacts as af
from pipeline.detect.background import BackgroundMesh, estimate_background, subtract_background
from pipeline.detect.centroid import (
    border_stats, extract_stamps, fit_gaussians, gaussian_shape, shape_errors, windowed_centroid)
from pipeline.detect.segment import (
    FWHM_PER_SIGMA, filtered_noise_gain, find_peaks, label_components, matched_filter,
    split_peaks, threshold_mask)

POLARITIES = ("auto", "negative", "positive")
SCALES = ("auto", "linear", "density")
DEFAULT_FWHM_PX = 3.0
STRIP_ROWS = 512


@dataclass
class _Segmentation:
    filtered: np.ndarray
    gain: float
    comps: object
    sources: object
    fwhm_px: float


def decide_polarity(image, mesh, k_sigma=5.0, step=2):
    """Whether stars are bright (``"positive"``) or dark (``"negative"``) on the sky.

    Counts the background-subtracted pixels beyond ``+k_sigma`` and beyond
    ``-k_sigma`` noise: star images fill one tail, noise fills both equally.

    Parameters
    ----------
    image : ndarray
        The scan (raw polarity).
    mesh : BackgroundMesh
        Its background mesh.
    k_sigma : float
    step : int
        Sub-lattice step (every ``step``-th row and column are counted).

    Returns
    -------
    polarity : str
    n_bright, n_dark : int
        Pixel counts in the two tails.
    """
    n_hi = n_lo = 0
    for r0 in range(0, image.shape[0], STRIP_ROWS):
        sl = slice(r0, min(r0 + STRIP_ROWS, image.shape[0]), step)
        cs = slice(None, None, step)
        thr = mesh.evaluate(rows=sl, cols=cs, which="rms") * np.float32(k_sigma)
        block = image[sl, cs] - mesh.evaluate(rows=sl, cols=cs)
        n_hi += int(np.count_nonzero(block > thr))
        n_lo += int(np.count_nonzero(block < -thr))
    return ("positive" if n_hi >= n_lo else "negative"), n_hi, n_lo


def find_saturation(raw, sign, mesh, min_pixels=4, min_sigma=20.0):
    """The clip level of a scan, if its star cores are clipped flat, else None.

    The extreme value (the maximum for bright stars, the minimum for dark
    ones) is a clip level when at least ``min_pixels`` pixels share it and it
    lies far from the sky.
    """
    ext = raw.max() if sign > 0 else raw.min()
    if not np.isfinite(ext):
        return None
    n_ext = np.count_nonzero(raw == ext)
    far = sign * (float(ext) - float(np.median(mesh.level))) > min_sigma * mesh.global_rms
    return float(ext) if (n_ext >= min_pixels and far) else None


def _segment(work, mesh, fwhm_px, threshold_sigma, min_area, saturated_at, dip_sigma):
    filtered = matched_filter(work, fwhm_px)
    gain = filtered_noise_gain(work, filtered, mesh)
    mask = threshold_mask(filtered, mesh, threshold_sigma * gain, STRIP_ROWS)
    labels, idx, comps = label_components(mask, filtered, saturated_at, min_area)
    del mask
    prow, pcol, pval, plab = find_peaks(filtered, idx, labels, comps.keep)
    del labels, idx
    noise_f = gain * mesh.value_at(prow, pcol, which="rms")
    sources = split_peaks(filtered, prow, pcol, pval, plab, noise_f, dip_sigma=dip_sigma)
    return _Segmentation(filtered, gain, comps, sources, fwhm_px)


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


def _neighbour_masks(src_r, src_c, reach, half, members, all_r, all_c, all_val, noise, s0):
    """Stamp pixels that belong to a neighbouring source (closer to it than to the star, and lit by it)."""
    s = 2 * half + 1
    bad = np.zeros((members.size, s, s), dtype=bool)
    tree = cKDTree(np.column_stack([all_r, all_c]))
    lists = tree.query_ball_point(np.column_stack([src_r, src_c]), r=reach)
    ii = np.repeat(np.arange(members.size), [len(x) for x in lists])
    jj = np.fromiter((j for x in lists for j in x), dtype=np.intp, count=ii.size)
    sel = jj != members[ii]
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


def _measure(seg, work, raw, sign, sat_level, mesh, bkg_to_raw, h_max=40, say=None):
    """Fit every source of a segmentation; returns a dict of per-source arrays (pixel units).

    ``sign`` is the raw polarity (+1 bright stars), for the saturation test on
    ``raw``; ``bkg_to_raw(level, b)`` turns the mesh level plus the fitted
    local sky (working units) into raw image units.
    """
    src = seg.sources
    comps = seg.comps
    n = src.row.size
    s0 = seg.fwhm_px / FWHM_PER_SIGMA
    h0 = max(3, int(np.ceil(1.5 * seg.fwhm_px)))
    li = src.label - 1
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
    out["half"] = ladder[grp]
    noise = mesh.value_at(src.row, src.col, which="rms")
    level_raw = mesh.value_at(src.row, src.col, which="level")
    for g, half in enumerate(ladder):
        members = np.flatnonzero(grp == g)
        if members.size == 0:
            continue
        r, c = src.row[members], src.col[members]
        st, inside = extract_stamps(work, r, c, half)
        usable = inside.copy()
        if sat_level is not None and saturated[members].any():
            rst, _ = extract_stamps(raw, r, c, half)
            usable &= ~(sign * (rst - sat_level) >= 0)
        reach = half * np.sqrt(2.0) + 3.0 * seg.fwhm_px
        nb = _neighbour_masks(r.astype(float), c.astype(float), reach, half, members,
                              src.row.astype(float), src.col.astype(float), src.value,
                              seg.gain * noise, s0)
        usable &= ~nb
        win_w = inside & ~nb
        win_sig = np.where(saturated[members], np.maximum(s0, r_sat[members]), s0)
        wx, wy, wsx, wsy, wok = windowed_centroid(st, win_w, win_sig, noise=noise[members])
        # Sky from the stamp border, amplitude from the centre.
        b0 = border_stats(st, usable)[0]
        b0 = np.where(np.isfinite(b0), b0, 0.0)
        core = st[:, half - 1:half + 2, half - 1:half + 2].reshape(members.size, -1).max(axis=1)
        sgs = np.where(saturated[members], np.maximum(s0, 0.5 * r_sat[members]), s0)
        a_sat = (core - b0) * np.exp(np.minimum(r_sat[members] ** 2 / (2.0 * sgs ** 2), 30.0))
        a0 = np.where(saturated[members], a_sat, core - b0)
        p0 = np.column_stack([np.where(wok, wx, 0.0), np.where(wok, wy, 0.0), np.maximum(a0, 1e-6),
                              b0, 1.0 / sgs ** 2, np.zeros(members.size), 1.0 / sgs ** 2])
        p, cov, rvar, ok = fit_gaussians(st, usable, p0)
        # A fit that wandered from the windowed centroid by more than a sigma is suspect.
        ok &= np.hypot(p[:, 0] - wx, p[:, 1] - wy) < np.maximum(2.0 * s0, 0.5 * r_sat[members] + s0)
        flux, flux_err, fwhm, ell, theta = gaussian_shape(p, cov)
        s_fwhm, s_ell = shape_errors(p, cov)
        ok &= np.isfinite(flux) & np.isfinite(flux_err) & (flux > 0)
        m = members
        out["dx"][m] = np.where(ok, p[:, 0], wx)
        out["dy"][m] = np.where(ok, p[:, 1], wy)
        out["sx"][m] = np.where(ok, np.sqrt(cov[:, 0, 0]), wsx)
        out["sy"][m] = np.where(ok, np.sqrt(cov[:, 1, 1]), wsy)
        ap = np.where(inside, st - b0[:, None, None], 0.0).sum(axis=(1, 2))
        out["flux"][m] = np.where(ok, flux, ap)
        out["flux_err"][m] = np.where(ok, flux_err, np.sqrt(inside.sum(axis=(1, 2))) * noise[m])
        out["peak"][m] = np.where(ok, p[:, 2], core - b0)
        out["fwhm"][m] = np.where(ok, fwhm, np.nan)
        out["ell"][m] = np.where(ok, ell, np.nan)
        out["theta"][m] = np.where(ok, theta, np.nan)
        out["fwhm_err"][m] = np.where(ok, s_fwhm, np.nan)
        out["ell_err"][m] = np.where(ok, s_ell, np.nan)
        out["bkg"][m] = bkg_to_raw(level_raw[m], np.where(ok, p[:, 3], b0))
        out["fit_ok"][m] = ok
        out["edge_stamp"][m] = ~inside.all(axis=(1, 2))
        if say:
            say(f"fitted {members.size} sources on {2 * half + 1}^2 stamps "
                f"({int(ok.sum())} converged)")
    out["noise"] = noise
    out["row"] = src.row + out["dy"]
    out["col"] = src.col + out["dx"]
    return out


def _estimate_fwhm(meas):
    """Median FWHM of the well-measured, unsaturated single sources, or None."""
    snr = meas["flux"] / meas["flux_err"]
    good = meas["fit_ok"] & ~meas["saturated"] & (snr > 20) & (meas["ell"] < 0.3)
    if good.sum() < 10:
        return None
    return float(np.median(meas["fwhm"][good]))


def detect_stars(image, *, pixsize_um, polarity="auto", saturation=None, threshold_sigma=5.0, scale="auto",
                 fwhm_px=None, box_px=64, min_area=2, edge_margin_px=None, dip_sigma=4.0,
                 sharp_ratio=0.75, max_ellipticity=0.5, verbose=False):
    """Detect and measure the star images of a scanned plate.

    Parameters
    ----------
    image : ndarray, shape (NAXIS2, NAXIS1)
        The scan ``img[row, col]``; uint8, uint16 or float.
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
        the median FWHM of the fitted stars if that differs by over 30 %.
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
    verbose : bool
        Progress on stderr.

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
    raw = np.asarray(image)
    if raw.ndim != 2 or min(raw.shape) < 16:
        raise PlateError("<image>", f"detection needs a 2-D image of at least 16 x 16 pixels, got shape {raw.shape}")
    if scale not in SCALES:
        raise PlateError("<image>", f"scale must be one of {', '.join(SCALES)}, got {scale!r}")
    if polarity not in POLARITIES:
        raise PlateError("<image>", f"polarity must be one of {', '.join(POLARITIES)}, got {polarity!r}")
    px_um = np.broadcast_to(np.asarray(pixsize_um, dtype=float), (2,))
    if not np.all(np.isfinite(px_um) & (px_um > 0)):
        raise PlateError("<image>", f"pixel size must be positive, got {pixsize_um!r}")
    if not raw.flags.c_contiguous:
        raw = np.ascontiguousarray(raw)
    n_rows, n_cols = raw.shape

    if raw.dtype.kind == "f":
        bad = ~np.isfinite(raw)
        if bad.any():
            raw = raw.copy()
            raw[bad] = np.median(raw[~bad]) if (~bad).any() else 0.0
    elif raw.dtype.kind not in "ui":
        raise PlateError("<image>", f"the scan must hold integers or floats, got {raw.dtype}")
    # Polarity and clip level need only a coarse mesh of the raw pixels; the
    # full one is made on the scale the stars are measured on.
    mesh = estimate_background(raw, box_px=box_px, max_samples=256)
    if polarity == "auto":
        pol, n_hi, n_lo = decide_polarity(raw, mesh)
    else:
        pol, n_hi, n_lo = polarity, -1, -1
    sign = 1.0 if pol == "positive" else -1.0
    if say:
        say(f"polarity {pol} (tails: {n_hi} bright, {n_lo} dark pixels)")
    sat_level = float(saturation) if saturation is not None else find_saturation(raw, sign, mesh)
    if scale == "density" and sign > 0:
        raise PlateError("<image>", "the density scale is for negatives (stars dark in transmission)")
    density = scale == "density" or (scale == "auto" and sign < 0)
    if density:
        # Transmission -> photographic density, where fog is additive, grain
        # has one level and star images keep their shape: D = -log10(counts)
        # (the scanner's unknown full scale is a constant the sky absorbs).
        floor = max(1e-4 * float(np.median(mesh.level)), 1e-30)
        work = _density(raw, floor)           # the one full-size working copy
        mesh = estimate_background(work, box_px=box_px)
        subtract_background(work, mesh, out=work, strip_rows=STRIP_ROWS)

        def bkg_to_raw(level, b):
            return 10.0 ** (-(level + b))
    else:
        mesh = estimate_background(raw, box_px=box_px)
        # The one full-size working copy, converted and sky-subtracted in one pass.
        work = subtract_background(raw, mesh, strip_rows=STRIP_ROWS)
        if sign < 0:
            np.negative(work, out=work)

        def bkg_to_raw(level, b):
            return level + sign * b
    if say:
        say(f"background mesh {mesh.level.shape[0]}x{mesh.level.shape[1]} boxes of {box_px} px "
            f"({'density' if density else 'linear'} scale), sky {np.median(mesh.level):.4g}, "
            f"noise {mesh.global_rms:.4g}")

    def sat_test(raw_window):
        if sat_level is None:
            return None
        flat = raw_window.ravel()
        return lambda idx: sign * (flat[idx] - sat_level) >= 0

    # Kernel FWHM: when not given, measure it on the detections of a first
    # pass and filter again if the guess was far off (a mismatch of 30 %
    # costs under 4 % of the matched filter's S/N).
    fwhm_k = float(fwhm_px) if fwhm_px is not None else DEFAULT_FWHM_PX
    for attempt in range(3):
        seg = _segment(work, mesh, fwhm_k, threshold_sigma, min_area, sat_test(raw), dip_sigma)
        del seg.filtered
        if say:
            say(f"kernel FWHM {fwhm_k:.2f} px: {seg.comps.n} components, {seg.sources.row.size} sources "
                f"(filtered noise gain {seg.gain:.3f})")
        meas = _measure(seg, work, raw, sign, sat_level, mesh, bkg_to_raw, say=say)
        est = _estimate_fwhm(meas) if fwhm_px is None else None
        if est is None or abs(est / fwhm_k - 1.0) < 0.3 or attempt == 2:
            break
        fwhm_k = float(np.clip(est, 1.0, 30.0))
    tab = _build_table(seg, meas, px_um, (n_rows, n_cols), sign, sat_level, edge_margin_px,
                       sharp_ratio, max_ellipticity)
    tab.meta.update({
        "polarity": pol, "polarity_tail_pixels": [n_hi, n_lo],
        "scale": "density" if density else "linear",
        "pixsize_um": [float(px_um[0]), float(px_um[1])],
        "naxis1": int(n_cols), "naxis2": int(n_rows),
        "fwhm_kernel_px": fwhm_k, "threshold_sigma": float(threshold_sigma),
        "filtered_noise_gain": float(seg.gain),
        "sky_level": float(np.median(mesh.level)), "sky_noise": mesh.global_rms,
        "saturation": sat_level, "background_box_px": int(box_px),
        "flag_bits": dict(af.FLAG_BITS),
        "frame": "x_mm = (col - (NAXIS1-1)/2) * PIXSIZE1/1000; y_mm = (row - (NAXIS2-1)/2) * PIXSIZE2/1000",
        "detect_seconds": round(time.perf_counter() - t_start, 3),
    })
    if say:
        say(f"{len(tab)} sources, {int(tab['artefact'].sum())} artefacts, "
            f"{int(tab['saturated'].sum())} saturated")
    return tab


def _density(raw, floor, strip_rows=256):
    """``-log10(max(raw, floor))`` as float32, strip by strip; 8/16-bit scans through a look-up table."""
    out = np.empty(raw.shape, dtype=np.float32)
    lut = lo = None
    if raw.dtype.kind in "ui" and raw.dtype.itemsize <= 2:
        lo = int(np.iinfo(raw.dtype).min)
        values = np.arange(lo, int(np.iinfo(raw.dtype).max) + 1, dtype=np.float64)
        lut = (-np.log10(np.maximum(values, floor))).astype(np.float32)
    for r0 in range(0, raw.shape[0], strip_rows):
        sl = slice(r0, min(r0 + strip_rows, raw.shape[0]))
        blk = out[sl]
        if lut is not None:
            # Strip-wise take keeps the index conversion to intp small.
            np.take(lut, raw[sl].astype(np.intp) - lo if lo else raw[sl], out=blk)
        else:
            blk[...] = raw[sl]
            np.maximum(blk, np.float32(floor), out=blk)
            np.log10(blk, out=blk)
            np.negative(blk, out=blk)
    return out


def _window_mesh(mesh, r0, c0, nr, nc):
    """The same background mesh seen from a window of the image (shifted knots)."""
    return BackgroundMesh(row_centres=mesh.row_centres - r0, col_centres=mesh.col_centres - c0,
                          level=mesh.level, rms=mesh.rms, shape=(nr, nc), n_bad=mesh.n_bad)


def _build_table(seg, meas, px_um, shape, sign, sat_level, edge_margin_px, sharp_ratio,
                 max_ellipticity):
    n_rows, n_cols = shape
    src, comps = seg.sources, seg.comps
    li = src.label - 1
    n = src.row.size
    flags = np.zeros(n, dtype=np.int32)
    flags[meas["saturated"]] |= af.SATURATED
    flags[src.blended] |= af.BLENDED
    margin = edge_margin_px if edge_margin_px is not None else max(10.0, 3.0 * seg.fwhm_px)
    row, col = meas["row"], meas["col"]
    near = (row < margin) | (col < margin) | (row > n_rows - 1 - margin) | (col > n_cols - 1 - margin)
    flags[near | meas["edge_stamp"]] |= af.EDGE
    flags[~meas["fit_ok"]] |= af.NOFIT
    logf = np.log10(np.maximum(meas["flux"], 1e-30))
    snr = meas["flux"] / meas["flux_err"]
    trusted = meas["fit_ok"] & ~meas["saturated"] & ~src.blended & (snr > 15) & (meas["ell"] < 0.3)
    locus = af.stellar_locus(logf[trusted], meas["fwhm"][trusted])
    # Below S/N 10 a fitted width is too unstable to call a source dust.
    sharp = (af.sharp_flags(logf, meas["fwhm"], meas["fwhm_err"], locus, sharp_ratio)
             & ~meas["saturated"] & (snr >= 10))
    n_src_comp = np.bincount(src.label, minlength=comps.n + 1)[src.label]
    with np.errstate(all="ignore"):
        elong = np.sqrt(comps.var_major[li] / np.maximum(comps.var_minor[li], 1e-12))
    linear = af.linear_flags(meas["ell"], meas["ell_err"], elong, np.sqrt(comps.var_major[li]),
                             n_src_comp, meas["fit_ok"], seg.fwhm_px, max_ellipticity)
    # A faint star's component above the threshold can be a sliver; only a
    # component longer than any star pair is a hair at any S/N.
    very_long = (elong > 4.0) & (np.sqrt(comps.var_major[li]) > 4.0 * seg.fwhm_px)
    linear &= (snr >= 10) | very_long
    flags[sharp] |= af.SHARP | af.ARTEFACT
    flags[linear] |= af.LINEAR | af.ARTEFACT

    x_mm = (col - (n_cols - 1) / 2.0) * px_um[0] / 1000.0
    y_mm = (row - (n_rows - 1) / 2.0) * px_um[1] / 1000.0
    order = np.argsort(-np.nan_to_num(meas["flux"], nan=-np.inf), kind="stable")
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
    t["background"] = meas["bkg"][order]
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
