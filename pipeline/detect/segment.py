"""Matched filtering, thresholding, connected components and peak splitting.

Everything after the threshold works on the (few) pixels above it, as flat
index arrays, so its cost scales with the number of star pixels and not with
the scan; only the filter, the threshold and the labelling touch every pixel.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

FWHM_PER_SIGMA = 2.0 * np.sqrt(2.0 * np.log(2.0))


def gaussian_kernel_1d(fwhm_px, truncate=3.0):
    """Unit-sum sampled 1-D Gaussian of the given FWHM, float32, radius ``truncate`` sigma."""
    sigma = fwhm_px / FWHM_PER_SIGMA
    r = max(1, int(truncate * sigma + 0.5))
    x = np.arange(-r, r + 1)
    k = np.exp(-0.5 * (x / sigma) ** 2)
    return (k / k.sum()).astype(np.float32)


def _rows(a, idx):
    """``a[idx]`` for a run of row indices, as a slice (a view) when they are consecutive."""
    if idx[-1] - idx[0] == idx.size - 1:
        return a[idx[0]:idx[-1] + 1]
    return a[idx]


def _correlate_rows_symmetric(a, k, out, t0=0, t1=None):
    """Rows ``t0:t1`` of ``a`` correlated along axis 0 with a symmetric kernel, into ``out``.

    Rows beyond the ends of ``a`` repeat its first/last row ('nearest').
    Whole-row slices keep every operation a contiguous stream; scipy's
    axis-0 pass walks the memory across rows and is ~3x slower.
    """
    n = a.shape[0]
    t1 = n if t1 is None else t1
    r = k.size // 2
    t = np.arange(t0, t1)
    np.multiply(a[t0:t1], k[r], out=out)
    for i in range(1, r + 1):
        pair = _rows(a, np.clip(t - i, 0, n - 1)) + _rows(a, np.clip(t + i, 0, n - 1))
        pair *= k[r + i]
        out += pair
    return out


def matched_filter(image, fwhm_px, out=None, block_rows=64):
    """Correlate with a unit-sum Gaussian of the stellar FWHM (float32, separable, 3 sigma).

    Works in blocks of ``block_rows`` rows (with a halo of the kernel
    radius), so the temporaries stay in cache and a tiled driver can call it
    per tile; edges are continued ('nearest').

    Parameters
    ----------
    image : ndarray, float32
        Background-subtracted image, stars positive.
    fwhm_px : float
        FWHM of the kernel, pixels.
    out : ndarray, optional
        float32 array for the result.
    """
    k = gaussian_kernel_1d(fwhm_px)
    r = k.size // 2
    n = image.shape[0]
    if out is None:
        out = np.empty(image.shape, dtype=np.float32)
    for r0 in range(0, n, block_rows):
        r1 = min(r0 + block_rows, n)
        lo, hi = max(r0 - r, 0), min(r1 + r, n)
        rows = ndimage.correlate1d(image[lo:hi], k, axis=1, output=np.float32, mode="nearest")
        # The halo rows stand in for the neighbours; only a true image border is clamped.
        _correlate_rows_symmetric(rows, k, out[r0:r1], r0 - lo, r1 - lo)
    return out


def kernel_noise_gain(fwhm_px):
    """sqrt(sum k^2) of the matched-filter kernel: the filtered/raw noise ratio for white noise.

    The 2-D kernel is k1 x k1, so sqrt(sum k^2) = sum k1^2.
    """
    k = gaussian_kernel_1d(fwhm_px).astype(np.float64)
    return float(np.sum(k ** 2))


def robust_std(x):
    """1.4826 x the median absolute deviation (the std of a Gaussian); NaN-free input.

    The MAD ignores up to half the pixels being stars; wider quantiles let the
    wings of filtered star images inflate the estimate.
    """
    x = np.asarray(x, dtype=np.float64)
    return 1.4826 * float(np.median(np.abs(x - np.median(x))))


def filtered_noise_gain(image, filtered, mesh, step=8):
    """Ratio of the noise of the filtered image to that of the image, measured.

    Grain noise on a scan is not white, and the background map has its own
    error that the filter does not average down, so the ratio is measured on
    a lattice of pixels (both normalised by the noise map) rather than taken
    from the kernel; the MAD ignores the star pixels.
    """
    rows = slice(step // 2, None, step)
    cols = slice(step // 2, None, step)
    rms = mesh.evaluate(rows=rows, cols=cols, which="rms")
    si = robust_std(image[rows, cols] / rms)
    sf = robust_std(filtered[rows, cols] / rms)
    return float(sf / si) if si > 0 else float("nan")


def threshold_mask(filtered, mesh, level, strip_rows=512, block=8):
    """Boolean map ``filtered > level * rms_map``, strip by strip.

    The noise map varies over tens of boxes, so it is evaluated once per
    ``block`` x ``block`` pixels and repeated (an error far below 0.1 %).
    """
    n_rows, n_cols = filtered.shape
    mask = np.empty(filtered.shape, dtype=bool)
    cols = np.minimum(np.arange(block // 2, n_cols + block - 1, block), n_cols - 1)[: -(-n_cols // block)]
    for r0 in range(0, n_rows, strip_rows):
        r1 = min(r0 + strip_rows, n_rows)
        rows = np.minimum(np.arange(r0 + block // 2, r1 + block - 1, block), n_rows - 1)[: -(-(r1 - r0) // block)]
        thr = mesh.evaluate(rows=rows, cols=cols, which="rms")
        thr *= np.float32(level)
        thr = np.repeat(np.repeat(thr, block, axis=0), block, axis=1)[: r1 - r0, :n_cols]
        np.greater(filtered[r0:r1], thr, out=mask[r0:r1])
    return mask


@dataclass
class Components:
    """Connected components above threshold and their shape moments.

    Arrays are indexed by component label - 1. Positions in pixels (row, col),
    second moments weighted by the filtered signal.
    """

    n: int
    area: np.ndarray
    row: np.ndarray
    col: np.ndarray
    var_major: np.ndarray
    var_minor: np.ndarray
    row_min: np.ndarray
    row_max: np.ndarray
    col_min: np.ndarray
    col_max: np.ndarray
    n_sat: np.ndarray
    keep: np.ndarray


@dataclass
class Sources:
    """Peaks kept as sources: integer peak pixel, filtered peak value, component label."""

    row: np.ndarray
    col: np.ndarray
    value: np.ndarray
    label: np.ndarray
    blended: np.ndarray


def label_components(mask, filtered, saturated_at=None, min_area=5):
    """Label 8-connected components of ``mask`` and measure them.

    Parameters
    ----------
    mask : ndarray of bool
    filtered : ndarray
        Matched-filtered image (moment weights, peak values).
    saturated_at : callable, optional
        ``saturated_at(flat_idx) -> bool array``: which of the given pixels are
        saturated (counted per component).
    min_area : int
        Components smaller than this (pixels) are marked not kept.

    Returns
    -------
    labels : ndarray of int32
    idx : ndarray of intp
        Flat indices of the mask pixels.
    comps : Components
    """
    labels, n = ndimage.label(mask, structure=np.ones((3, 3), dtype=bool), output=np.int32)
    n_cols = mask.shape[1]
    idx = np.flatnonzero(mask)
    lab = labels.ravel()[idx]
    w = np.maximum(filtered.ravel()[idx].astype(np.float64), 0.0)
    r = (idx // n_cols).astype(np.float64)
    c = (idx % n_cols).astype(np.float64)
    nb = n + 1
    area = np.bincount(lab, minlength=nb)
    sw = np.bincount(lab, w, nb) + 1e-300
    mr = np.bincount(lab, w * r, nb) / sw
    mc = np.bincount(lab, w * c, nb) / sw
    dr = r - mr[lab]
    dc = c - mc[lab]
    vrr = np.bincount(lab, w * dr * dr, nb) / sw
    vcc = np.bincount(lab, w * dc * dc, nb) / sw
    vrc = np.bincount(lab, w * dr * dc, nb) / sw
    half_tr = 0.5 * (vrr + vcc)
    disc = np.sqrt(np.maximum(0.25 * (vrr - vcc) ** 2 + vrc ** 2, 0.0))
    order = np.argsort(lab, kind="stable")
    ls = lab[order]
    starts = np.flatnonzero(np.r_[True, ls[1:] != ls[:-1]]) if ls.size else np.array([], int)
    present = ls[starts] if ls.size else np.array([], int)
    ext = {}
    for name, v, fn in (("row_min", r, np.minimum), ("row_max", r, np.maximum),
                        ("col_min", c, np.minimum), ("col_max", c, np.maximum)):
        out = np.zeros(nb)
        if ls.size:
            out[present] = fn.reduceat(v[order], starts)
        ext[name] = out[1:]
    if saturated_at is not None:
        n_sat = np.bincount(lab, saturated_at(idx).astype(np.float64), nb)[1:]
    else:
        n_sat = np.zeros(n)
    comps = Components(
        n=n, area=area[1:], row=mr[1:], col=mc[1:],
        var_major=(half_tr + disc)[1:], var_minor=np.maximum(half_tr - disc, 0.0)[1:],
        n_sat=n_sat.astype(np.intp), keep=area[1:] >= min_area, **ext,
    )
    return labels, idx, comps


def find_peaks(filtered, idx, labels, keep):
    """Local maxima of the filtered image among the mask pixels of kept components.

    Ties on a flat top are broken by raster order, so a plateau gives one peak.
    Pixels on the image border are never peaks.
    """
    n_rows, n_cols = filtered.shape
    f = filtered.ravel()
    lab = labels.ravel()[idx]
    r = idx // n_cols
    c = idx % n_cols
    inner = (r > 0) & (r < n_rows - 1) & (c > 0) & (c < n_cols - 1) & keep[lab - 1]
    cand = idx[inner]
    v = f[cand]
    is_max = np.ones(cand.size, dtype=bool)
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            off = dr * n_cols + dc
            if off == 0:
                continue
            nv = f[cand + off]
            # Earlier neighbours must be strictly lower, later ones not higher.
            is_max &= (v > nv) if off < 0 else (v >= nv)
    pk = cand[is_max]
    return pk // n_cols, pk % n_cols, f[pk].astype(np.float64), labels.ravel()[pk]


def split_peaks(filtered, prow, pcol, pval, plab, noise_f, dip_sigma=4.0, dip_fraction=0.05,
                n_line=16):
    """Keep the peaks that are separate stars; merge the others into a higher peak.

    A peak is its own source when the filtered image dips, on the straight
    line to the nearest higher peak of the same component, by more than
    ``max(dip_sigma * noise, dip_fraction * peak)`` below it. Noise bumps on
    the wings of a bright star and on a flat saturated top do not dip.

    Parameters
    ----------
    noise_f : ndarray
        Filtered-image noise at each peak.

    Returns
    -------
    Sources
    """
    n = prow.size
    if n == 0:
        e = np.array([], dtype=np.intp)
        return Sources(e, e, np.array([]), e, np.array([], dtype=bool))
    # The highest peak of each component is always a source.
    order = np.lexsort((-pval, plab))
    first = np.r_[True, plab[order][1:] != plab[order][:-1]]
    main = np.zeros(n, dtype=bool)
    main[order[first]] = True
    main_idx = order[first]
    lab_to_main = np.full(plab.max() + 1, -1, dtype=np.intp)
    lab_to_main[plab[main_idx]] = main_idx
    sec = np.flatnonzero(~main)
    keep = main.copy()
    if sec.size:
        pts = np.column_stack([prow, pcol]).astype(float)
        tree = cKDTree(pts)
        k = min(16, n)
        _, nn = tree.query(pts[sec], k=k)
        nn = np.atleast_2d(nn)
        # Nearest neighbour that is higher and in the same component; else the main peak.
        higher = (plab[nn] == plab[sec][:, None]) & (
            (pval[nn] > pval[sec][:, None]) | ((pval[nn] == pval[sec][:, None]) & (nn < sec[:, None])))
        has = higher.any(axis=1)
        target = np.where(has, nn[np.arange(sec.size), np.argmax(higher, axis=1)],
                          lab_to_main[plab[sec]])
        t = np.linspace(0.0, 1.0, n_line)[1:-1]
        rr = np.rint(prow[sec][:, None] + t[None, :] * (prow[target] - prow[sec])[:, None]).astype(np.intp)
        cc = np.rint(pcol[sec][:, None] + t[None, :] * (pcol[target] - pcol[sec])[:, None]).astype(np.intp)
        low = filtered[rr, cc].min(axis=1)
        dip = pval[sec] - low
        keep[sec] = dip > np.maximum(dip_sigma * noise_f[sec], dip_fraction * pval[sec])
    kr, kc, kv, kl = prow[keep], pcol[keep], pval[keep], plab[keep]
    counts = np.bincount(kl, minlength=plab.max() + 1)
    return Sources(kr, kc, kv, kl, counts[kl] > 1)
