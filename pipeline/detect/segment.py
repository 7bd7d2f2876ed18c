"""Matched filtering, thresholding, connected components and peak splitting, per tile.

Only the filter and the threshold touch every pixel (both in float32 numpy
passes over blocks of rows that stay in cache, so they release the GIL and a
thread pool over tiles uses both cores). Everything after the threshold works
on the (few) pixels above it as flat index arrays: the 8-connected components
are found on that sparse pixel list by a graph search, with no full-size label
image, so its cost scales with the number of star pixels and not with the scan.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

FWHM_PER_SIGMA = 2.0 * np.sqrt(2.0 * np.log(2.0))


def gaussian_kernel_1d(fwhm_px, truncate=2.5):
    """Unit-sum sampled 1-D Gaussian of the given FWHM, float32, radius ``round(truncate sigma)``.

    At 2.5 sigma the truncation keeps over 99.9 % of the matched filter's S/N.
    """
    sigma = fwhm_px / FWHM_PER_SIGMA
    r = max(1, int(round(truncate * sigma)))
    x = np.arange(-r, r + 1)
    k = np.exp(-0.5 * (x / sigma) ** 2)
    return (k / k.sum()).astype(np.float32)


def matched_filter(image, fwhm_px, out=None, block_rows=64, convert=None):
    """Correlate with a unit-sum Gaussian of the stellar FWHM (float32, separable).

    Works in blocks of ``block_rows`` rows with a halo of the kernel radius,
    edges continued ('nearest'); every operation is a numpy pass over a
    cache-sized block (symmetric taps added in pairs first).

    Parameters
    ----------
    image : ndarray, float32, shape (n_rows, n_cols)
        Stars positive (a smooth sky may remain: the kernel has unit sum).
    fwhm_px : float
        FWHM of the kernel, pixels.
    out : ndarray, optional
        float32 array for the result.
    convert : callable, optional
        ``convert(raw_rows, out)`` writes raw rows onto the working scale
        (float32) into ``out``; applied block by block, so the converted
        image never exists whole.
    """
    k = gaussian_kernel_1d(fwhm_px)
    r = k.size // 2
    n, m = image.shape
    if out is None:
        out = np.empty(image.shape, dtype=np.float32)
    pad = np.empty((block_rows + 2 * r, m + 2 * r), dtype=np.float32)
    rowp = np.empty((block_rows + 2 * r, m), dtype=np.float32)
    tmp = np.empty((block_rows + 2 * r, m), dtype=np.float32)
    kk = [np.float32(v) for v in k[r:]]
    for r0 in range(0, n, block_rows):
        r1 = min(r0 + block_rows, n)
        nb = r1 - r0 + 2 * r
        src = np.clip(np.arange(r0 - r, r1 + r), 0, n - 1)
        p = pad[:nb]
        lo, hi = r0 - r, r1 + r
        blk = image[lo:hi] if (lo >= 0 and hi <= n) else image[src]
        if convert is not None:
            convert(blk, p[:, r:r + m])
        else:
            p[:, r:r + m] = blk
        p[:, :r] = p[:, r:r + 1]
        p[:, r + m:] = p[:, r + m - 1:r + m]
        # Row pass (along columns).
        rp, t = rowp[:nb], tmp[:nb]
        np.multiply(p[:, r:r + m], kk[0], out=rp)
        for i in range(1, r + 1):
            np.add(p[:, r - i:r - i + m], p[:, r + i:r + i + m], out=t)
            t *= kk[i]
            rp += t
        # Column pass (along rows), into the output block.
        o = out[r0:r1]
        h = r1 - r0
        np.multiply(rp[r:r + h], kk[0], out=o)
        tt = t[:h]
        for i in range(1, r + 1):
            np.add(rp[r - i:r - i + h], rp[r + i:r + i + h], out=tt)
            tt *= kk[i]
            o += tt
    return out


def matched_filter_cv(image, fwhm_px, out=None, convert=None):
    """:func:`matched_filter` by OpenCV's ``sepFilter2D`` (same kernel, edges replicated = 'nearest').

    The whole window is put on the working scale first (one float32 copy of
    the tile), then filtered; the sums run in another order, so the result
    equals :func:`matched_filter`'s to float32 rounding (~1e-7 relative).
    """
    import cv2

    k = gaussian_kernel_1d(fwhm_px)
    if convert is not None:
        work = np.empty(image.shape, dtype=np.float32)
        convert(image, work)
    else:
        work = np.ascontiguousarray(image, dtype=np.float32)
    res = cv2.sepFilter2D(work, cv2.CV_32F, k, k, borderType=cv2.BORDER_REPLICATE)
    if out is not None:
        out[...] = res
        return out
    return res


def label_cv(idx, shape):
    """:func:`label_sparse` by OpenCV's ``connectedComponentsWithStats`` on a full-size mask (same labels).

    OpenCV labels the whole mask (a uint8 and an int32 image of the tile);
    the labels are renumbered in raster order of the components' first pixels,
    as :func:`label_sparse` numbers them.
    """
    import cv2

    m = idx.size
    if m == 0:
        return np.zeros(0, dtype=np.intp), 0
    mask = np.zeros(shape, dtype=np.uint8)
    mask.reshape(-1)[idx] = 1
    n, lab_img = cv2.connectedComponents(mask, connectivity=8, ltype=cv2.CV_32S)
    lab = lab_img.reshape(-1)[idx]
    # idx is sorted (raster order): the first occurrence of each label is its first pixel.
    _, first = np.unique(lab, return_index=True)
    rank = np.zeros(n, dtype=np.intp)
    rank[lab[np.sort(first)]] = np.arange(1, first.size + 1)
    return rank[lab], int(first.size)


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
    if x.size == 0:
        return float("nan")
    return 1.4826 * float(np.median(np.abs(x - np.median(x))))


def filtered_noise_gain(image, filtered, level, rms):
    """Ratio of the noise of the filtered image to that of the image, measured on a lattice.

    Grain noise on a scan is not white, and the background map has its own
    error that the filter does not average down, so the ratio is measured
    (both normalised by the noise map) rather than taken from the kernel; the
    MAD ignores the star pixels.

    Parameters
    ----------
    image, filtered : ndarray
        Lattice samples of the working image and of its filtered version.
    level, rms : ndarray
        Background level and noise at the same samples.
    """
    si = robust_std((image - level) / rms)
    sf = robust_std((filtered - level) / rms)
    return float(sf / si) if si > 0 else float("nan")


def threshold_indices(filtered, level_b, thr_b, block):
    """Flat indices of the pixels with ``filtered > level + thr``, the maps constant per block.

    ``level_b`` and ``thr_b`` (shape ``(ceil(n_rows / block), ceil(n_cols / block))``)
    are the sky and the threshold above it at block centres; they change by far
    less than the filtered noise over a block, and comparing block-rows against
    a row of block values avoids any full-size threshold image.
    """
    n_rows, n_cols = filtered.shape
    lim = np.repeat((level_b + thr_b).astype(np.float32), block, axis=1)[:, :n_cols]
    mask = np.empty(filtered.shape, dtype=bool)
    for i, r0 in enumerate(range(0, n_rows, block)):
        np.greater(filtered[r0:r0 + block], lim[i], out=mask[r0:r0 + block])
    return np.flatnonzero(mask)


def label_sparse(idx, n_cols):
    """8-connected components of a sparse set of pixels.

    The pixels are grouped into runs along rows; a run touches the runs of
    the next row whose column span overlaps its own widened by one pixel
    (found by binary search, as each row's runs are sorted and disjoint);
    the graph of runs is then split into connected components.

    Parameters
    ----------
    idx : ndarray of intp, sorted
        Flat indices (``row * n_cols + col``) of the set pixels.
    n_cols : int

    Returns
    -------
    lab : ndarray of intp
        Component label (1..n) of each pixel, numbered in raster order of
        the components' first pixels.
    n : int
    """
    m = idx.size
    if m == 0:
        return np.zeros(0, dtype=np.intp), 0
    row = idx // n_cols
    brk = np.flatnonzero((np.diff(idx) != 1) | (np.diff(row) != 0)) + 1
    start = np.r_[0, brk]
    end = np.r_[brk, m] - 1
    k0, k1 = idx[start], idx[end]                     # first and last key of each run
    r_run = row[start]
    c0 = k0 - r_run * n_cols
    c1 = k1 - r_run * n_cols
    nxt = (r_run + 1) * n_cols
    lo_key = nxt + np.maximum(c0 - 1, 0)
    hi_key = nxt + np.minimum(c1 + 1, n_cols - 1)
    first = np.searchsorted(k1, lo_key, side="left")
    last = np.searchsorted(k0, hi_key, side="right")
    cnt = np.maximum(last - first, 0)
    src = np.repeat(np.arange(start.size), cnt)
    dst = first[src] + (np.arange(src.size) - np.repeat(np.cumsum(cnt) - cnt, cnt))
    g = coo_matrix((np.ones(src.size, dtype=np.int8), (src, dst)), shape=(start.size,) * 2).tocsr()
    n, comp = connected_components(g, directed=True, connection="weak")
    # Renumber in order of first appearance (runs are in raster order), 1-based.
    _, first_run = np.unique(comp, return_index=True)
    rank = np.empty(n, dtype=np.intp)
    rank[np.argsort(first_run, kind="stable")] = np.arange(1, n + 1)
    return np.repeat(rank[comp], end - start + 1), int(n)


@dataclass
class Components:
    """Connected components above threshold and their shape moments.

    Arrays are indexed by component label - 1. Positions in pixels (row, col),
    second moments weighted by the filtered signal above the sky.
    """

    n: int
    area: np.ndarray
    row: np.ndarray
    col: np.ndarray
    var_major: np.ndarray
    var_minor: np.ndarray
    n_sat: np.ndarray
    keep: np.ndarray


@dataclass
class Sources:
    """Peaks kept as sources: integer peak pixel, filtered peak above the sky, component label."""

    row: np.ndarray
    col: np.ndarray
    value: np.ndarray
    label: np.ndarray
    blended: np.ndarray


def component_moments(idx, lab, n, n_cols, weight, saturated=None, min_area=5):
    """Area, weighted centroid and second-moment eigenvalues of each component.

    Parameters
    ----------
    idx, lab : ndarray
        Flat indices of the set pixels and their labels (1..n).
    weight : ndarray
        Moment weight of each pixel (filtered signal above the sky, >= 0).
    saturated : ndarray of bool, optional
        Which pixels are saturated (counted per component).
    min_area : int
        Components smaller than this (pixels) are marked not kept.

    Returns
    -------
    Components
    """
    w = np.maximum(np.asarray(weight, dtype=np.float64), 0.0)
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
    n_sat = (np.bincount(lab, saturated.astype(np.float64), nb)[1:] if saturated is not None
             else np.zeros(n))
    return Components(n=n, area=area[1:], row=mr[1:], col=mc[1:],
                      var_major=(half_tr + disc)[1:], var_minor=np.maximum(half_tr - disc, 0.0)[1:],
                      n_sat=n_sat.astype(np.intp), keep=area[1:] >= min_area)


def find_peaks(filtered, idx, lab, keep):
    """Local maxima of the filtered image among the set pixels of kept components.

    Ties on a flat top are broken by raster order, so a plateau gives one peak.
    Pixels on the border of the array are never peaks.

    Returns
    -------
    row, col : ndarray of intp
    value : ndarray, float64
        Filtered value at the peak.
    label : ndarray
    """
    n_rows, n_cols = filtered.shape
    f = filtered.ravel()
    r = idx // n_cols
    c = idx % n_cols
    inner = (r > 0) & (r < n_rows - 1) & (c > 0) & (c < n_cols - 1)
    if lab.size:
        inner &= keep[lab - 1]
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
    return pk // n_cols, pk % n_cols, f[pk].astype(np.float64), lab[inner][is_max]


def split_peaks(filtered, prow, pcol, pval, plab, noise_f, base=None, dip_sigma=4.0, dip_fraction=0.05,
                n_line=16):
    """Keep the peaks that are separate stars; merge the others into a higher peak.

    A peak is its own source when the filtered image dips, on the straight
    line to the nearest higher peak of the same component, by more than
    ``max(dip_sigma * noise, dip_fraction * (peak - base))`` below it. Noise
    bumps on the wings of a bright star and on a flat saturated top do not dip.

    Parameters
    ----------
    noise_f : ndarray
        Filtered-image noise at each peak.
    base : ndarray, optional
        Sky under each peak in the filtered image (default 0).
    dip_fraction : float or ndarray
        The dip's least fraction of the peak, per peak if an array (discs, :mod:`.disc`).

    Returns
    -------
    Sources
        ``value`` is the filtered peak above ``base``.
    """
    n = prow.size
    base = np.zeros(n) if base is None else np.asarray(base, dtype=float)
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
        frac = np.broadcast_to(np.asarray(dip_fraction, dtype=float), (n,))[sec]
        keep[sec] = dip > np.maximum(dip_sigma * noise_f[sec], frac * (pval[sec] - base[sec]))
    kr, kc, kv, kl = prow[keep], pcol[keep], (pval - base)[keep], plab[keep]
    counts = np.bincount(kl, minlength=plab.max() + 1)
    return Sources(kr, kc, kv, kl, counts[kl] > 1)
