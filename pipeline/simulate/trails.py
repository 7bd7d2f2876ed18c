"""Fixed-camera (ballistic) plates: chopped star trails, every image at its own epoch.

The camera stands fixed to the ground for the whole exposure (its axis,
swing, c, principal point and distortion are those of the plate's truth); a
chopping shutter opens ``n_openings`` times, ``period_s`` apart, each time for
``open_s``, except the openings listed in ``skip`` (a time mark: the gap tells
the direction of time along a trail). Each star leaves one image per opening,
at its observed place at the middle of that opening (astropy, like every
other truth of the simulator, never ``pipeline.places``).

The series config's section ``trails`` (defaults in :data:`DEFAULTS`)::

    trails:
      n_openings: 25       # openings of the regular sequence, skipped ones included
      period_s: 2.0        # from one opening's start to the next
      open_s: 0.2          # each opening's length
      skip: [7]            # indices (0-based) of the regular sequence left closed
      give_trail: true     # the star list carries the measurer's ``trail`` column
      pass_images: 0       # > 0: a satellite crosses the field, this many images over the exposure
      pass_sigma_um: 2.0   # their measuring error per coordinate

The pass goes to ``DIR/targets/<plate>.csv`` (a ``measure`` targets file:
``x_mm, y_mm, t_s, sigma_x_um, sigma_y_um, id``) and its truth to
``DIR/truth/<plate>_pass.ecsv`` (true observed ``az_deg, alt_deg`` and the
ICRS ``ra_deg, dec_deg`` a star seen there would have, from astropy).

``DATE-OBS`` is the middle of the sequence (the reference epoch); ``t_s`` is
seconds after it.
"""
from __future__ import annotations

import math

import numpy as np
from astropy.time import Time, TimeDelta

from pipeline.simulate import geometry, sky

DEFAULTS = {"n_openings": 25, "period_s": 2.0, "open_s": 0.2, "skip": [7], "give_trail": True,
            "pass_images": 0, "pass_sigma_um": 2.0}


def shutter_openings(cfg: dict) -> tuple[np.ndarray, np.ndarray]:
    """The openings of the chopping shutter: ``(openings (K, 2) s after DATE-OBS, regular index (K,))``.

    The regular sequence is centred on ``DATE-OBS``; skipped openings are
    left out of both arrays (the index keeps the gap).
    """
    n, period, length = int(cfg["n_openings"]), float(cfg["period_s"]), float(cfg["open_s"])
    k = np.setdiff1d(np.arange(n), np.asarray(cfg["skip"], int))
    start = (k - (n - 1) / 2.0) * period - length / 2.0
    return np.c_[start, start + length], k


def field_positions(truth: dict, catalog_spec: str, camera, t_s, turn_s=None):
    """True plate positions of the field's stars at each epoch ``t_s`` (s after the truth's epoch).

    Returns ``(cat, pos)`` with ``pos`` a dict of (K, N) arrays ``az_deg, alt_deg, tau_deg, x_mm, y_mm``
    for the K epochs and the N stars of the field (not cut to the plate).
    """
    site, wx = truth["site"], truth["weather"]
    t0 = Time(truth["epoch_utc"], scale="utc")
    ra, dec = sky.axis_radec(truth["axis_az_deg"], truth["axis_alt_deg"], truth["epoch_utc"], site, wx,
                             camera.wavelength_um)
    half_diag = 0.5 * math.hypot(*camera.plate_size_mm)
    # the sky turns under the fixed camera: widen the cone by the turn over the exposure
    turn_deg = 15.05 / 3600.0 * float(np.max(np.abs(t_s)) if turn_s is None else turn_s)
    radius = min(math.degrees(math.atan2(half_diag, truth["c_mm"])) + 1.5 + turn_deg, 180.0)
    cat = sky.field_catalog(catalog_spec, ra, dec, radius, camera, t0.jyear)
    pos = {k: [] for k in ("az_deg", "alt_deg", "tau_deg", "x_mm", "y_mm")}
    for dt in np.asarray(t_s, float):
        az, alt = sky.observed_az_alt(cat, t0 + TimeDelta(dt, format="sec"), site, wx, camera.wavelength_um)
        e = geometry.enu_vectors(az, alt)
        x, y, tau = geometry.project(
            e, az0_deg=truth["axis_az_deg"], alt0_deg=truth["axis_alt_deg"], swing_deg=truth["swing_deg"],
            c_mm=truth["c_mm"], x0_mm=truth["x0_mm"], y0_mm=truth["y0_mm"], parity=truth["parity"],
            R_cm=truth["R_cm"], A=truth["A"], terms=truth.get("plate_terms"))
        for k, v in (("az_deg", az), ("alt_deg", alt), ("tau_deg", tau), ("x_mm", x), ("y_mm", y)):
            pos[k].append(v)
    return cat, {k: np.array(v).reshape(len(np.atleast_1d(t_s)), len(cat)) for k, v in pos.items()}


def on_plate(pos: dict, camera, margin_mm: float = 0.0) -> np.ndarray:
    """(K, N) bool: the image is on the plate (in front of the lens, above the horizon)."""
    hx, hy = 0.5 * camera.plate_size_mm[0] - margin_mm, 0.5 * camera.plate_size_mm[1] - margin_mm
    x, y = pos["x_mm"], pos["y_mm"]
    with np.errstate(invalid="ignore"):
        return (np.isfinite(x) & np.isfinite(y) & (pos["tau_deg"] < 90.0) & (pos["alt_deg"] > 0.0)
                & (np.abs(x) < hx) & (np.abs(y) < hy))


def trail_stars(truth: dict, catalog_spec: str, camera, t_s) -> dict:
    """True images of the field's stars at each epoch ``t_s`` (s after the truth's epoch), on the plate.

    Returns
    -------
    dict of ndarray, one entry per image on the plate
        ``star`` (index of the star in this field), ``catalog_id``, ``mag``,
        ``opening`` (index into ``t_s``), ``t_s``, ``az_deg``, ``alt_deg``,
        ``tau_deg``, ``x_mm``, ``y_mm`` (noise-free, per the plate model).
    """
    cat, pos = field_positions(truth, catalog_spec, camera, t_s)
    k, i = np.nonzero(on_plate(pos, camera))
    res = {name: pos[name][k, i] for name in pos}
    res.update({"star": i, "opening": k, "t_s": np.asarray(t_s, float)[k],
                "catalog_id": np.asarray(cat.id)[i], "mag": np.asarray(cat.mag)[i]})
    return res


def trail_starlist(images: dict, size_mm, mag_limit, sl_cfg: dict, n_openings: int, rng, *, make_starlist):
    """The measured list of a fixed-camera plate from its true images.

    Missing images, noise, outliers and spurious entries as for an ordinary
    star list (``make_starlist`` over the images); the trails are numbered at
    random (a measurer's numbering tells nothing of the catalogue), each
    spurious entry is a trail of its own at a random opening.

    Returns
    -------
    dict of ndarray
        ``make_starlist``'s rows plus ``image`` (index into ``images``, -1
        spurious), ``opening``, ``trail``.
    """
    rows = make_starlist(images["x_mm"], images["y_mm"], images["mag"], size_mm, mag_limit, sl_cfg, rng)
    img = rows["star"]
    real = img >= 0
    stars = np.unique(images["star"])
    number = dict(zip(stars.tolist(), (rng.permutation(len(stars)) + 1).tolist()))
    n_sp = int((~real).sum())
    opening = np.where(real, images["opening"][np.where(real, img, 0)], 0)
    opening[~real] = rng.integers(0, n_openings, n_sp)
    trail = np.zeros(len(img), np.int64)
    trail[real] = [number[s] for s in images["star"][img[real]]]
    trail[~real] = len(stars) + 1 + np.arange(n_sp)
    rows.update({"image": img, "opening": opening, "trail": trail})
    return rows


def dash_samples(p_open, p_mid, p_close, step_px: float = 0.25):
    """Points along each dash: the quadratic through its positions at opening, middle and closing.

    Parameters
    ----------
    p_open, p_mid, p_close : (N, 2) positions in pixels (col, row)

    Returns
    -------
    index : (M,) int  the dash of each sample;  pts : (M, 2) px;  weight : (M,) each sample's share (sums to 1
    per dash: the star spends equal time at each sample, the shutter being open at full aperture)
    """
    p0, p1, p2 = (np.asarray(p, float) for p in (p_open, p_mid, p_close))
    length = np.hypot(*(p2 - p0).T)
    n = np.maximum(np.ceil(length / step_px).astype(int) + 1, 2)
    index = np.repeat(np.arange(len(p0)), n)
    start = np.cumsum(n) - n
    u = (np.arange(index.size) - start[index]) / (n[index] - 1.0)   # 0..1 in time over the opening
    u = u[:, None]
    # Lagrange quadratic through u = 0, 1/2, 1
    pts = (2 * (u - 0.5) * (u - 1)) * p0[index] + (-4 * u * (u - 1)) * p1[index] + (2 * u * (u - 0.5)) * p2[index]
    # trapezoid weights in time: the end samples half
    w = np.ones(index.size)
    w[start] = w[start + n - 1] = 0.5
    w /= (n - 1.0)[index]
    return index, pts, w


def render_trail_scan(cols_rows, mag, size_mm, mag_limit, cfg: dict, rng, chunk: int = 20000):
    """The scan of a fixed-camera plate: fog, grain, each dash a moving Gaussian, dust, clipped density.

    ``cols_rows`` is ``(p_open, p_mid, p_close)`` of every dash in pixels; the
    dash's line density equals the peak density a point image of its star
    would have (``image.star_peak_density``), its width that star's FWHM.
    Returns ``(counts uint16, info)``.
    """
    from pipeline.simulate import image

    pixel_um = cfg["pixel_size_um"]
    shape = image.image_shape(size_mm, pixel_um)
    density, fog = image.fog_and_grain(shape, cfg, rng)
    sigma = image.star_fwhm_px(mag, mag_limit, cfg) / image.FWHM_PER_SIGMA
    peak = image.star_peak_density(mag, mag_limit, cfg)
    idx, pts, w = dash_samples(*cols_rows)
    length = np.hypot(*(np.asarray(cols_rows[2]) - np.asarray(cols_rows[0])).T)
    half = int(np.ceil(5.0 * (max(cfg["fwhm_px"]) / image.FWHM_PER_SIGMA)))
    # a sample carries its time share of the dash: the sum along the dash is a line of the star's peak density
    amp = peak[idx] * w * np.maximum(length[idx], 1e-9) / (np.sqrt(2 * np.pi) * sigma[idx])
    amp = np.where(length[idx] > 2 * sigma[idx], amp, peak[idx] * w)   # short dashes: the point image's peak
    for s in range(0, idx.size, chunk):
        sl = slice(s, s + chunk)
        image.add_gaussians(density, pts[sl, 0], pts[sl, 1], sigma[idx[sl]], amp[sl], half)
    dc, dr, ds, dp, specks = image._dust(shape, pixel_um, cfg["dust"], rng)
    image.add_gaussians(density, dc, dr, ds, dp, 3)
    counts = np.empty(shape, np.uint16)
    top = np.float32(cfg["max_counts"])
    for r0 in range(0, shape[0], 512):
        block = np.clip(density[r0:r0 + 512], 0.0, cfg["density_limit"])
        trans = np.power(np.float32(10.0), -block)
        value = top * trans if cfg["polarity"] == "negative" else top * (1.0 - trans)
        counts[r0:r0 + 512] = np.clip(np.rint(value), 0, 65535).astype(np.uint16)
    return counts, {"shape": shape, "fog": fog, "dust": specks, "length_px": length, "sigma_px": sigma}


def satellite_pass(truth: dict, camera, t_s, rng, *, sigma_um: float):
    """A satellite crossing the fixed camera's field: its images at epochs ``t_s`` with true directions.

    The path runs from one side of the format to the other along a great circle of the horizon
    frame with a gentle curvature (the satellite's apparent path), drawn at random from ``rng``.

    Returns
    -------
    dict of (M,) arrays
        ``t_s``, ``az_deg``, ``alt_deg`` (true observed directions, as a star would be seen there),
        ``x_true_mm, y_true_mm`` (per the plate model), ``x_mm, y_mm`` (measured, ``sigma_um`` per
        coordinate), ``sigma_um``; only the images on the format.
    """
    w, u, v = geometry.camera_frame(truth["axis_az_deg"], truth["axis_alt_deg"], truth["swing_deg"])
    hx, hy = 0.5 * camera.plate_size_mm[0], 0.5 * camera.plate_size_mm[1]
    c = truth["c_mm"]
    y0, y1 = rng.uniform(-0.6, 0.6, 2) * hy
    bow = rng.uniform(-0.15, 0.15) * hy
    t = np.asarray(t_s, float)
    tau = (t - t.min()) / max(t.max() - t.min(), 1e-9)          # 0..1 over the pass
    xi = (-0.85 + 1.7 * tau) * hx
    # a smooth, slightly accelerating path (not exactly any polynomial of the fit)
    xi = xi + 0.05 * hx * np.sin(np.pi * tau)
    eta = y0 + (y1 - y0) * tau + 4 * bow * tau * (1 - tau)
    e = c * w[None, :] + xi[:, None] * u[None, :] + truth["parity"] * eta[:, None] * v[None, :]
    e /= np.linalg.norm(e, axis=1, keepdims=True)
    az, alt = geometry.az_alt_of(e)
    x, y, _ = geometry.project(
        e, az0_deg=truth["axis_az_deg"], alt0_deg=truth["axis_alt_deg"], swing_deg=truth["swing_deg"],
        c_mm=c, x0_mm=truth["x0_mm"], y0_mm=truth["y0_mm"], parity=truth["parity"], R_cm=truth["R_cm"],
        A=truth["A"], terms=truth.get("plate_terms"))
    on = (np.abs(x) < hx) & (np.abs(y) < hy)
    n = int(on.sum())
    xm = x[on] + rng.standard_normal(n) * sigma_um / 1000.0
    ym = y[on] + rng.standard_normal(n) * sigma_um / 1000.0
    return {"t_s": t[on], "az_deg": az[on], "alt_deg": alt[on], "x_true_mm": x[on], "y_true_mm": y[on],
            "x_mm": np.round(xm, 5), "y_mm": np.round(ym, 5), "sigma_um": np.full(n, float(sigma_um))}
