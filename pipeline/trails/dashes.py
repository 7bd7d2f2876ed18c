"""Dashes on the scan of a fixed-camera plate: elongated images, their mid-opening centroids and errors.

A dash is a star's image smeared along the diurnal motion while the shutter
was open. Moving uniformly over the opening, its light is symmetric about the
position at mid-opening, so the first moment of the dash is that position
(the second-order curvature of the diurnal arc over one opening is far below
a micrometre). The second moments give the dash's direction and length:
a segment of length ``L`` blurred by a Gaussian of ``s`` has variances
``s^2 + L^2/12`` along and ``s^2`` across.

Error model of an elongated image: the centroid is a linear function of the
pixel values over the image's footprint, so with background (grain and scan)
noise ``sigma_b`` per pixel its covariance is, exactly,

    C = sigma_b^2 / F^2  sum over the footprint of v_p (r - c)(r - c)^T

(``F`` the image's signal, ``c`` its centroid; ``v_p = 1`` where the image
stands above the detection threshold, ``1/2 - 1/(2 pi)`` in the wings, where
the moments clip negative noise at zero, which lets through only that share of
the noise variance): along a dash it grows with the
length, across it stays that of a point image. A floor ``sigma_floor_um``
(emulsion, scanner) is added in quadrature. The table carries
``sigma_x_um, sigma_y_um`` and their correlation ``corr_xy``.

Detection: background by block medians, a Gaussian-smoothed threshold at
``threshold_sigma`` times the smoothed noise, connected components
(``scipy.ndimage.label``), each footprint grown by ``grow_px`` pixels
(a maximum filter of the labels) for the moments.
"""
from __future__ import annotations

import numpy as np
from astropy.table import Table
from scipy import ndimage


def _background(a: np.ndarray, box: int) -> np.ndarray:
    """Smooth background: medians of ``box`` x ``box`` blocks, interpolated bilinearly to every pixel."""
    nr, nc = a.shape
    br, bc = max(nr // box, 1), max(nc // box, 1)
    crop = a[: br * box, : bc * box] if br * box <= nr and bc * box <= nc else a
    med = np.median(crop.reshape(br, crop.shape[0] // br, bc, crop.shape[1] // bc).swapaxes(1, 2)
                    .reshape(br, bc, -1), axis=2)
    # block centres -> pixel grid: bilinear is separable, so along the rows of the block grid, then along the
    # columns (a full grid of coordinates for map_coordinates took 16 bytes a pixel)
    (r0, wr), (c0, wc) = (_linear_weights((np.arange(n) + 0.5) / (size / nb) - 0.5, nb)
                          for n, size, nb in ((nr, crop.shape[0], br), (nc, crop.shape[1], bc)))
    rows = med[r0] * (1.0 - wr)[:, None] + med[np.minimum(r0 + 1, br - 1)] * wr[:, None]    # (nr, bc)
    out = np.empty((nr, nc), np.float32)
    c1 = np.minimum(c0 + 1, bc - 1)
    for i in range(0, nr, 512):   # strips: the float64 temporaries of a strip only
        blk = rows[i:i + 512]
        out[i:i + 512] = blk[:, c0] * (1.0 - wc) + blk[:, c1] * wc
    return out


def _linear_weights(u, n):
    """Linear interpolation at coordinates ``u`` in a grid of ``n`` nodes, clamped to the end nodes (scipy's
    mode 'nearest'): the lower node (int) and the upper node's weight."""
    u = np.clip(u, 0.0, n - 1)
    i = np.minimum(np.floor(u).astype(np.int64), max(n - 2, 0))
    return i, u - i


def _polarity(a: np.ndarray) -> str:
    """'negative' when the images are darker than the background (their tail is below the median)."""
    lo, med, hi = np.percentile(a[:: max(a.shape[0] // 512, 1), :: max(a.shape[1] // 512, 1)], [0.05, 50, 99.95])
    return "negative" if med - lo > hi - med else "positive"


def detect_dashes(image, *, pixsize_um, polarity="auto", threshold_sigma=5.0, min_pixels=5, box=64, grow_px=2,
                  sigma_floor_um=0.3, min_width_px=0.7, max_length_px=60.0) -> Table:
    """Dashes (elongated star images) on a fixed camera's scan.

    Parameters
    ----------
    image : 2-D array-like, ``img[row, col]`` (a memory-mapped scan is read once)
    pixsize_um : (float, float) pixel size along x (columns) and y (rows), um
    polarity : "negative" (dark images), "positive" or "auto"
    threshold_sigma : detection threshold in standard deviations of the smoothed background noise
    min_pixels : smallest footprint kept, pixels
    box : background block size, pixels
    grow_px : the footprint grown by this many pixels for the moments (the wings of the image)
    sigma_floor_um : added in quadrature to the centroid errors, um
    min_width_px : narrower images (sigma across, px) are dust: flagged ``artefact``
    max_length_px : longer ones are hairs or scratches: flagged ``artefact``

    Returns
    -------
    astropy Table
        ``x_mm, y_mm`` (plate frame of plate-model.md: origin at the scan centre), ``col, row``,
        ``flux`` (background-subtracted sum, scan units), ``sigma_x_um, sigma_y_um, corr_xy``,
        ``length_um`` (the motion during the opening), ``width_px`` (sigma across), ``angle_deg``
        (the long axis, from +x towards +y, in [0, 180)), ``edge``, ``artefact``.
    """
    a = np.asarray(image, dtype=np.float32)
    if a.ndim != 2:
        raise ValueError(f"expected a 2-D scan, got shape {a.shape}")
    if polarity == "auto":
        polarity = _polarity(a)
    if polarity not in ("negative", "positive"):
        raise ValueError(f"polarity must be negative, positive or auto, got {polarity!r}")
    sig = _background(a, box) - a if polarity == "negative" else a - _background(a, box)
    sm = ndimage.gaussian_filter(sig, 1.0, output=np.float32)
    mad = lambda v: 1.4826 * np.median(np.abs(v - np.median(v)))  # noqa: E731
    sample = (slice(None, None, 3), slice(None, None, 3))
    noise_sm = mad(sm[sample])
    noise = mad(sig[sample])
    lab, n = ndimage.label(sm > threshold_sigma * noise_sm)
    if n == 0:
        return _empty()
    size = np.bincount(lab.ravel(), minlength=n + 1)[1:]
    keep = np.flatnonzero(size >= min_pixels) + 1
    remap = np.zeros(n + 1, np.int64)
    remap[keep] = np.arange(1, len(keep) + 1)
    lab = remap[lab].astype(np.int32)
    # grow each footprint into the background by grow_px (a maximum filter: light on memory; where two
    # images' wings meet, the higher label takes the pixel)
    grown = ndimage.maximum_filter(lab, size=2 * grow_px + 1)
    lab = np.where(lab > 0, lab, grown)
    del grown
    m = len(keep)
    if m == 0:
        return _empty()
    nr, nc = a.shape
    thr = threshold_sigma * noise_sm
    cx, cy, F, mxx, myy, mxy, gxx, gyy, gxy, npix = (np.zeros(m) for _ in range(10))
    edge = np.zeros(m, bool)
    # one image at a time over its bounding box: memory of the scan's size only for the label image
    for k, sl in enumerate(ndimage.find_objects(lab)):
        if sl is None:
            continue
        own = lab[sl] == k + 1
        w = np.where(own, np.clip(sig[sl], 0.0, None), 0.0).astype(np.float64)
        r, c = np.mgrid[sl[0], sl[1]]
        f = w.sum()
        if not f > 0:
            continue
        x0, y0 = (w * c).sum() / f, (w * r).sum() / f
        dx, dy = c - x0, r - y0
        # the error model: each pixel's noise variance in units of sigma_b^2: 1 where the image stands
        # clear of the noise, 1/2 - 1/(2 pi) in the wings, where the clip at zero lets only that through
        vp = np.where(sm[sl] > thr, 1.0, 0.5 - 0.5 / np.pi) * own
        cx[k], cy[k], F[k] = x0, y0, f
        mxx[k], myy[k], mxy[k] = (w * dx * dx).sum() / f, (w * dy * dy).sum() / f, (w * dx * dy).sum() / f
        gxx[k], gyy[k], gxy[k] = (vp * dx * dx).sum(), (vp * dy * dy).sum(), (vp * dx * dy).sum()
        npix[k] = own.sum()
        edge[k] = sl[0].start == 0 or sl[1].start == 0 or sl[0].stop == nr or sl[1].stop == nc
    ok = F > 0
    # principal axes
    tr, dt = mxx + myy, np.sqrt(np.maximum((mxx - myy) ** 2 / 4 + mxy**2, 0.0))
    l1, l2 = tr / 2 + dt, np.maximum(tr / 2 - dt, 0.0)
    angle = np.degrees(0.5 * np.arctan2(2 * mxy, mxx - myy)) % 180.0
    length_px = np.sqrt(12.0 * np.maximum(l1 - l2, 0.0))
    width_px = np.sqrt(l2)
    px, py = float(pixsize_um[0]), float(pixsize_um[1])
    with np.errstate(invalid="ignore", divide="ignore"):
        var_x = noise**2 * gxx / F**2 * px**2 + sigma_floor_um**2
        var_y = noise**2 * gyy / F**2 * py**2 + sigma_floor_um**2
        cov = noise**2 * gxy / F**2 * px * py
    t = Table()
    t["x_mm"] = (cx - (nc - 1) / 2.0) * px / 1000.0
    t["y_mm"] = (cy - (nr - 1) / 2.0) * py / 1000.0
    t["col"], t["row"] = cx, cy
    t["flux"] = F
    t["sigma_x_um"], t["sigma_y_um"] = np.sqrt(var_x), np.sqrt(var_y)
    t["corr_xy"] = cov / np.sqrt(var_x * var_y)
    # the length in um along the dash's direction (pixels may be rectangular)
    th = np.radians(angle)
    t["length_um"] = length_px * np.hypot(px * np.cos(th), py * np.sin(th))
    t["width_px"], t["angle_deg"] = width_px, angle
    t["npix"] = npix.astype(np.int64)
    t["edge"] = edge
    t["artefact"] = (width_px < min_width_px) | (length_px > max_length_px)
    t = t[ok]
    for col, unit in (("x_mm", "mm"), ("y_mm", "mm"), ("sigma_x_um", "um"), ("sigma_y_um", "um"),
                      ("length_um", "um"), ("width_px", "pix"), ("angle_deg", "deg")):
        t[col].unit = unit
    t.meta["polarity"] = polarity
    t.meta["noise_per_pixel"] = float(noise)
    return t


def _empty() -> Table:
    names = ("x_mm", "y_mm", "col", "row", "flux", "sigma_x_um", "sigma_y_um", "corr_xy", "length_um", "width_px",
             "angle_deg")
    t = Table({n: np.zeros(0) for n in names})
    t["npix"] = np.zeros(0, np.int64)
    t["edge"] = np.zeros(0, bool)
    t["artefact"] = np.zeros(0, bool)
    return t
