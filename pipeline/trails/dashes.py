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


def exposed_window(a, min_step_sigma=20.0, guard_px=4):
    """The exposed format inside an unexposed margin: ((row0, row1), (col0, col1)), the whole scan without one.

    The scan's median profiles along rows and columns (over its central half) are flat over the format; a
    margin is a plateau at an end that differs from the centre's level by more than ``min_step_sigma``
    times the profile's scatter. Its border is where the profile crosses half the step, moved ``guard_px``
    inwards past the blurred edge.
    """
    nr, nc = a.shape
    out = []
    for axis, n in ((1, nr), (0, nc)):   # the row profile (a median over columns), then the column profile
        if n < 32:
            out.append((0, n))
            continue
        other = a.shape[1 - axis]
        mid = slice(other // 4, max(3 * other // 4, other // 4 + 1), max(other // 512, 1))
        band = a[:, mid] if axis == 1 else a[mid, :]
        prof = np.nanmedian(band, axis=axis)
        centre = prof[n // 4: 3 * n // 4]
        level = np.nanmedian(centre)
        spread = 1.4826 * np.nanmedian(np.abs(centre - level)) + 1e-12 * max(abs(level), 1.0)
        lo, hi = 0, n
        for end in (0, 1):
            p = prof if end == 0 else prof[::-1]
            step = np.nanmedian(p[:5]) - level
            if not abs(step) > min_step_sigma * spread:
                continue
            inside = np.flatnonzero(np.abs(p[: n // 4] - level) < abs(step) / 2)
            if len(inside) == 0:
                continue
            cut = min(int(inside[0]) + guard_px, n // 4)
            lo, hi = (cut, hi) if end == 0 else (lo, n - cut)
        out.append((lo, hi))
    return tuple(out)


def fill_non_finite(a):
    """(``a`` with its non-finite pixels set to the median of the others, their mask or None)."""
    bad = ~np.isfinite(a)
    if not bad.any():
        return a, None
    a = a.copy()
    a[bad] = np.median(a[~bad]) if (~bad).any() else 0.0
    return a, bad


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
                  sigma_floor_um=0.3, min_width_px=0.7, max_length_px=60.0, rows=None) -> Table:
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
    rows : dict, optional
        ``t_mid_s`` (the openings' middles), ``dash_max_px``, ``trail_max_px``, ``rate_max_px_s``
        (:func:`pipeline.trails.rows.limits_px`), ``open_s``, ``period_s``: an image longer than a dash
        can be and no longer than a trail is a row of overlapping dashes, split into its dashes
        (``pipeline/trails/rows.py``; their rows carry ``row_id``, the image they came from, else -1)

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
    full_shape = a.shape
    # the exposed format only: an unexposed margin's level would pull the background near its border, and
    # decide the polarity by its brightness
    (r0, r1), (c0, c1) = exposed_window(a)
    a = a[r0:r1, c0:c1]
    # a non-finite pixel (a scanner's dropout) would spread through every median and filter: the median
    # level there, and the images it touches are artefacts
    a, bad = fill_non_finite(a)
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
    slices = ndimage.find_objects(lab)
    # one image at a time over its bounding box: memory of the scan's size only for the label image
    for k, sl in enumerate(slices):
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
    nonfinite = (ndimage.maximum(bad, lab, np.arange(1, m + 1)).astype(bool) if bad is not None
                 else np.zeros(m, bool))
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
    t["artefact"] = (width_px < min_width_px) | (length_px > max_length_px) | nonfinite
    t["row_id"] = np.full(len(t), -1)
    if rows is not None:
        t = _split_rows(t, ok, ~nonfinite, sig, lab, slices, noise, rows, px, py, sigma_floor_um, min_width_px,
                        max_length_px, (nr, nc))
    else:
        t = t[ok]
    # back to the whole scan's pixels and plate frame
    t["col"] += c0
    t["row"] += r0
    t["x_mm"] = (t["col"] - (full_shape[1] - 1) / 2.0) * px / 1000.0
    t["y_mm"] = (t["row"] - (full_shape[0] - 1) / 2.0) * py / 1000.0
    for col, unit in (("x_mm", "mm"), ("y_mm", "mm"), ("sigma_x_um", "um"), ("sigma_y_um", "um"),
                      ("length_um", "um"), ("width_px", "pix"), ("angle_deg", "deg")):
        t[col].unit = unit
    t.meta["polarity"] = polarity
    t.meta["noise_per_pixel"] = float(noise)
    return t


def _split_rows(t, ok, may, sig, lab, slices, noise, rows, px, py, floor_um, min_width_px, max_length_px, shape):
    """The table with every row of overlapping dashes replaced by its dashes (``rows.py``)."""
    from pipeline.trails import rows as R

    length_px = np.asarray(t["length_um"]) / np.hypot(px * np.cos(np.radians(t["angle_deg"])),
                                                      py * np.sin(np.radians(t["angle_deg"])))
    # longer than one dash can be (with the noise of its moments), no longer than a whole trail (nor than
    # any image kept: a hair's piece is not split into dashes)
    longest = min(1.1 * rows["trail_max_px"] + 3.0, max_length_px)
    is_row = (ok & may & (length_px > 1.5 * rows["dash_max_px"] + 1.0) & (length_px <= longest)
              & (np.asarray(t["width_px"]) >= min_width_px))
    t["artefact"] |= length_px > longest   # longer than any trail: a hair, a scratch
    # a plate whose images are mostly single dashes is not one of rows: its few long images are blends of
    # two dashes (assign's blend rule takes them out), which a row of many close dashes would also fit
    if is_row.sum() < 0.5 * np.sum(ok & ~np.asarray(t["artefact"])):
        is_row[:] = False
    out = [t[ok & ~is_row]]
    nr, nc = shape
    dash_len_um = lambda speed_px_s, th: (speed_px_s * rows["open_s"]  # noqa: E731
                                          * np.hypot(px * np.cos(th), py * np.sin(th)))
    geom, fits = [], []
    for k in np.flatnonzero(is_row):   # step 1 for every row: the runs of openings that fit its light
        sl = slices[k]
        box = tuple(slice(max(s.start - 1, 0), min(s.stop + 1, n)) for s, n in zip(sl, (nr, nc)))
        own = lab[box] == k + 1
        r, c = np.nonzero(own)
        th = np.radians(float(t["angle_deg"][k]))
        x0, y0 = float(t["col"][k]) - box[1].start, float(t["row"][k]) - box[0].start
        s_px = (c - x0) * np.cos(th) + (r - y0) * np.sin(th)
        geom.append((k, box, own, th, x0, y0))
        # dashes merge into one image only when they lie within a few image widths (at most 8 sigma + 2 px
        # apart, the brightest's): a faster run would have left separate dashes
        w_px = float(t["width_px"][k])
        rate = min(rows["rate_max_px_s"], (8.0 * w_px + 2.0) / rows["period_s"])
        fits.append(R.run_fits(s_px, np.clip(sig[box], 0.0, None)[r, c], w_px, rows["t_mid_s"], rate))
    pick = R.choose_runs(fits, np.c_[np.asarray(t["col"])[is_row], np.asarray(t["row"])[is_row]])
    for (k, box, own, th, x0, y0), f, j in zip(geom, fits, pick):
        fit = None
        if j >= 0:
            places = f[0][j][np.isfinite(f[0][j])]
            fit = R.fit_row(sig[box], own, np.c_[x0 + places * np.cos(th), y0 + places * np.sin(th)],
                            float(t["width_px"][k]), noise)
        # no run of dashes fits, or its dashes are narrower than a star's image (dust, a scratch): one
        # image, left out as an artefact
        if fit is None or fit[2] < min_width_px:
            one = t[k:k + 1]
            one["artefact"] = True
            out.append(one)
            continue
        p, amp, wd, C = fit
        n = len(p)
        d = Table()
        d["col"], d["row"] = p[:, 0] + box[1].start, p[:, 1] + box[0].start
        d["x_mm"] = (d["col"] - (nc - 1) / 2.0) * px / 1000.0
        d["y_mm"] = (d["row"] - (nr - 1) / 2.0) * py / 1000.0
        d["flux"] = amp * 2 * np.pi * wd**2
        vx, vy = C[:, 0, 0] * px**2 + floor_um**2, C[:, 1, 1] * py**2 + floor_um**2
        d["sigma_x_um"], d["sigma_y_um"] = np.sqrt(vx), np.sqrt(vy)
        with np.errstate(over="ignore", invalid="ignore"):   # an undetermined dash's (an artefact below)
            corr = C[:, 0, 1] * px * py / np.sqrt(vx * vy)
        d["corr_xy"] = np.where(np.isfinite(corr), corr, 0.0)
        # a dash's length: the motion over one opening at the row's speed (from the spacing of its dashes)
        sp = np.median(np.hypot(*np.diff(p, axis=0).T)) if n > 1 else 0.0
        d["length_um"] = np.full(n, float(dash_len_um(sp / rows["period_s"], th)))
        d["width_px"] = np.full(n, wd)
        d["angle_deg"] = np.full(n, float(t["angle_deg"][k]))
        d["npix"] = np.full(n, int(own.sum() // n), np.int64)
        d["edge"] = np.full(n, bool(t["edge"][k]))
        # a dash the fit leaves undetermined (a pixel's error or more: two dashes on one place) is no measurement
        d["artefact"] = (C[:, 0, 0] > 1.0) | (C[:, 1, 1] > 1.0)
        d["row_id"] = np.full(n, int(k))
        out.append(d)
    from astropy.table import vstack
    return vstack(out, metadata_conflicts="silent")


def _empty() -> Table:
    names = ("x_mm", "y_mm", "col", "row", "flux", "sigma_x_um", "sigma_y_um", "corr_xy", "length_um", "width_px",
             "angle_deg")
    t = Table({n: np.zeros(0) for n in names})
    t["npix"] = np.zeros(0, np.int64)
    t["edge"] = np.zeros(0, bool)
    t["artefact"] = np.zeros(0, bool)
    t["row_id"] = np.zeros(0, np.int64)
    return t
