"""Stamps around sources, their border statistics, and the windowed centroid (SExtractor's).

The fallback of the Gaussian fits of :mod:`.centroid` and the cutting of
the stacked stamps every fit works on.
"""
from __future__ import annotations

import numpy as np


def extract_stamps(image, row, col, half):
    """Square stamps of side ``2 half + 1`` centred on integer pixels.

    Parameters
    ----------
    image : ndarray, shape (n_rows, n_cols)
    row, col : ndarray of int
        Stamp centres.
    half : int

    Returns
    -------
    stamps : ndarray, float64, shape (n, 2 half + 1, 2 half + 1)
        Pixels outside the image read as 0.
    inside : ndarray of bool, same shape
        Which stamp pixels lie on the image.
    """
    off = np.arange(-half, half + 1)
    rr = np.asarray(row)[:, None] + off[None, :]
    cc = np.asarray(col)[:, None] + off[None, :]
    in_r = (rr >= 0) & (rr < image.shape[0])
    in_c = (cc >= 0) & (cc < image.shape[1])
    rr = np.clip(rr, 0, image.shape[0] - 1)
    cc = np.clip(cc, 0, image.shape[1] - 1)
    stamps = image[rr[:, :, None], cc[:, None, :]].astype(np.float64)
    inside = in_r[:, :, None] & in_c[:, None, :]
    stamps[~inside] = 0.0
    return stamps, inside


def border_stats(stamps, weight):
    """Median and robust std (from the 15.87/84.13 % quantiles) of the usable border pixels of each stamp."""
    n, s, _ = stamps.shape
    border = np.zeros((s, s), dtype=bool)
    border[[0, -1], :] = True
    border[:, [0, -1]] = True
    vals = np.where((weight > 0) & border[None], stamps, np.inf)[:, border]
    vals.sort(axis=1)
    m = np.isfinite(vals).sum(axis=1)
    rows = np.arange(n)
    mm = np.maximum(m, 1)

    def q(f):
        return vals[rows, np.minimum((f * (mm - 1)).astype(int), mm - 1)]

    med = np.where(m > 0, 0.5 * (q(0.5) + vals[rows, np.minimum(mm // 2, mm - 1)]), np.nan)
    sig = np.where(m > 4, 0.5 * (q(0.8413) - q(0.1587)), np.nan)
    return med, sig


def windowed_centroid(stamps, weight, sigma_px, x0=None, y0=None, n_iter=10, noise=None):
    """SExtractor-style windowed centroids (XWIN/YWIN) on stamps.

    Iterates ``x <- x + 2 sum(w I dx) / sum(w I)`` with a circular Gaussian
    window ``w`` of std ``sigma_px`` centred on the current estimate.

    Parameters
    ----------
    stamps : ndarray, shape (n, s, s)
        Background-subtracted pixel values, stars positive.
    weight : ndarray, shape (n, s, s)
        0/1 usable pixels.
    sigma_px : float or ndarray (n,)
        Window std, pixels (the stellar sigma is the usual choice).
    x0, y0 : ndarray (n,), optional
        Starting offsets (default: the stamp centres).
    n_iter : int
    noise : float or ndarray (n,), optional
        Pixel noise std for the errors (default: from the stamp borders).

    Returns
    -------
    x, y : ndarray (n,)
        Offsets from the stamp centre (x along columns, y along rows), pixels.
    sx, sy : ndarray (n,)
        Their standard errors from the pixel noise, pixels.
    ok : ndarray of bool
    """
    n, s, _ = stamps.shape
    h = (s - 1) // 2
    d = np.arange(-h, h + 1, dtype=float)
    sig = np.broadcast_to(np.asarray(sigma_px, dtype=float), (n,))[:, None, None]
    x = np.zeros(n) if x0 is None else np.array(x0, dtype=float)
    y = np.zeros(n) if y0 is None else np.array(y0, dtype=float)
    dx = dy = w = None
    for _ in range(n_iter):
        dx = d[None, None, :] - x[:, None, None]
        dy = d[None, :, None] - y[:, None, None]
        r2 = dx * dx + dy * dy
        w = np.exp(-0.5 * r2 / sig ** 2) * weight * (r2 < 16.0 * sig ** 2)
        wi = w * stamps
        norm = wi.sum(axis=(1, 2))
        good = norm > 0
        safe = np.where(good, norm, 1.0)
        step_x = 2.0 * (wi * dx).sum(axis=(1, 2)) / safe
        step_y = 2.0 * (wi * dy).sum(axis=(1, 2)) / safe
        x = np.where(good, np.clip(x + step_x, -h, h), x)
        y = np.where(good, np.clip(y + step_y, -h, h), y)
    if noise is None:
        noise = border_stats(stamps, weight)[1]
    noise = np.broadcast_to(np.asarray(noise, dtype=float), (n,))
    norm = (w * stamps).sum(axis=(1, 2))
    with np.errstate(all="ignore"):
        sx = 2.0 * noise * np.sqrt((w * w * dx * dx).sum(axis=(1, 2))) / np.abs(norm)
        sy = 2.0 * noise * np.sqrt((w * w * dy * dy).sum(axis=(1, 2))) / np.abs(norm)
    ok = (norm > 0) & (np.abs(x) < h) & (np.abs(y) < h) & np.isfinite(sx) & np.isfinite(sy)
    return x, y, sx, sy, ok
