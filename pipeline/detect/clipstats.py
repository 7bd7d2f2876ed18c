"""Sigma-clipped sky mode and noise of the boxes of a background mesh (:func:`clipped_stats`)."""
from __future__ import annotations

import numpy as np

# Ratio of the 15.87..84.13 % half-width of a unit Gaussian truncated at
# +-3 sigma to sigma: clipping at 3 sigma narrows the quantile width slightly.
_CLIP_K = 3.0
_TRUNC_QWIDTH = 0.99600
# Std of a unit Gaussian truncated at +-3 sigma.
_TRUNC_STD = 0.98654
# One side of the clipped distribution is this much wider than the std: the
# noise of the sky is skewed (clipped on the other side), the wide side counts.
SIDE_RATIO = 1.1


def clipped_stats(samples, n_iter=5, presorted=False):
    """Sigma-clipped sky mode and noise of each row of ``samples``.

    Parameters
    ----------
    samples : ndarray, shape (n_boxes, n)
        Pixel values of each box (any order).
    n_iter : int
        Clipping iterations (+-3 sigma about the median).
    presorted : bool
        Rows are already sorted (ascending).

    Returns
    -------
    mode, sigma, kept_fraction, skew : ndarray, shape (n_boxes,)
        The sky: the clipped mean where the clipped values are symmetric
        (``|skew| <= 0.1``), SExtractor's mode estimate ``2.5 median - 1.5 mean``
        where sources skew them, the median where they are too skewed for it;
        the std of the clipped values
        (clipping iterates on the 15.87/84.13 % quantile width), the
        fraction of pixels kept by the clipping, and ``(mean - median) / sigma``
        of the clipped values (sources make it large; fog does not).
    """
    s = np.asarray(samples, dtype=np.float32)
    if not presorted:
        s = np.sort(s, axis=1)
    nb, n = s.shape
    rows = np.arange(nb)
    # One global searchsorted serves every box: each sorted row is lifted by
    # its own offset so that the flattened array stays sorted.
    gmin, gmax = float(s[:, 0].min()), float(s[:, -1].max())
    span = 2.0 * (gmax - gmin) + 1.0
    lift = rows * span
    flat = (s.astype(np.float64) + lift[:, None]).ravel()

    def rank(thr, side):
        thr = np.clip(thr, gmin - 0.25 * span, gmax + 0.25 * span)
        return np.searchsorted(flat, thr + lift, side=side) - rows * n

    def quantiles(lo, m):
        med = 0.5 * (s[rows, lo + (m - 1) // 2] + s[rows, lo + m // 2])
        qa = s[rows, lo + np.minimum((0.1587 * m).astype(np.intp), m - 1)]
        qb = s[rows, lo + np.minimum((0.8413 * m).astype(np.intp), m - 1)]
        # The wider half-width: a sky clipped on one side (a spike at the
        # clip) must not narrow the clipping of the other, where the noise peaks lie.
        half = np.maximum(qb - med, med - qa).astype(np.float64)
        return med.astype(np.float64), np.maximum(half, 1e-12) / _TRUNC_QWIDTH

    lo = np.zeros(nb, dtype=np.intp)
    hi = np.full(nb, n, dtype=np.intp)
    for _ in range(n_iter):
        med, sig = quantiles(lo, hi - lo)
        new_lo = rank(med - _CLIP_K * sig, "left")
        new_hi = np.maximum(rank(med + _CLIP_K * sig, "right"), new_lo + 1)
        if np.array_equal(new_lo, lo) and np.array_equal(new_hi, hi):
            break
        lo, hi = new_lo, new_hi
    m = hi - lo
    med, _ = quantiles(lo, m)
    idx = np.arange(n)[None, :]
    keep = (idx >= lo[:, None]) & (idx < hi[:, None])
    d = s - med.astype(np.float32)[:, None]
    mean_d = d.sum(axis=1, where=keep, dtype=np.float64) / m
    mean = med + mean_d
    # The final noise is the std of the clipped values (smooth even for
    # integer data, where quantiles step by half a count), unbiased for the
    # truncation at +-3 sigma.
    pos = d > 0
    np.square(d, out=d)
    msq = d.sum(axis=1, where=keep, dtype=np.float64) / m - mean_d ** 2
    sig = np.sqrt(np.maximum(msq, 1e-24)) / _TRUNC_STD
    skew = (mean - med) / sig
    # Each side's RMS about the median: equal for Gaussian noise, but where
    # the sky is clipped on one side (a thin vignetted corner at the base
    # density or the scanner's full scale) the other side, where sources
    # lie, is wider, and a 5-sigma threshold on the symmetric std finds noise
    # peaks there. The wider side serves when it is beyond the sampling
    # noise of the two (~3 sigma at 484 samples).
    hi_side = keep & pos
    lo_side = keep & ~pos
    with np.errstate(all="ignore"):
        s_hi = np.sqrt(d.sum(axis=1, where=hi_side, dtype=np.float64) / hi_side.sum(axis=1)) / _TRUNC_STD
        s_lo = np.sqrt(d.sum(axis=1, where=lo_side, dtype=np.float64) / lo_side.sum(axis=1)) / _TRUNC_STD
    wide = np.fmax(s_hi, s_lo)
    sig = np.where(wide > SIDE_RATIO * sig, wide, sig)
    # A clean box (no skew beyond ~3x its sampling noise) takes the clipped
    # mean, half as noisy as the mode estimate, which only pays where faint
    # sources skew the pixels.
    mode = np.where(np.abs(skew) > 0.3, med, np.where(np.abs(skew) > 0.1, 2.5 * med - 1.5 * mean, mean))
    return mode, sig, m / n, skew
