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

``DATE-OBS`` is the middle of the sequence (the reference epoch); ``t_s`` is
seconds after it.
"""
from __future__ import annotations

import math

import numpy as np
from astropy.time import Time, TimeDelta

from pipeline.simulate import geometry, sky

DEFAULTS = {"n_openings": 25, "period_s": 2.0, "open_s": 0.2, "skip": [7], "give_trail": True}


def shutter_openings(cfg: dict) -> tuple[np.ndarray, np.ndarray]:
    """The openings of the chopping shutter: ``(openings (K, 2) s after DATE-OBS, regular index (K,))``.

    The regular sequence is centred on ``DATE-OBS``; skipped openings are
    left out of both arrays (the index keeps the gap).
    """
    n, period, length = int(cfg["n_openings"]), float(cfg["period_s"]), float(cfg["open_s"])
    k = np.setdiff1d(np.arange(n), np.asarray(cfg["skip"], int))
    start = (k - (n - 1) / 2.0) * period - length / 2.0
    return np.c_[start, start + length], k


def trail_stars(truth: dict, catalog_spec: str, camera, t_s) -> dict:
    """True images of the field's stars at each epoch ``t_s`` (s after the truth's epoch).

    Returns
    -------
    dict of ndarray, one entry per image on the plate
        ``star`` (index of the star in this field), ``catalog_id``, ``mag``,
        ``opening`` (index into ``t_s``), ``t_s``, ``az_deg``, ``alt_deg``,
        ``tau_deg``, ``x_mm``, ``y_mm`` (noise-free, per the plate model).
    """
    site, wx = truth["site"], truth["weather"]
    t0 = Time(truth["epoch_utc"], scale="utc")
    ra, dec = sky.axis_radec(truth["axis_az_deg"], truth["axis_alt_deg"], truth["epoch_utc"], site, wx,
                             camera.wavelength_um)
    half_diag = 0.5 * math.hypot(*camera.plate_size_mm)
    # the sky turns under the fixed camera: widen the cone by the turn over the exposure
    turn_deg = 15.05 / 3600.0 * float(np.max(np.abs(t_s)))
    radius = min(math.degrees(math.atan2(half_diag, truth["c_mm"])) + 1.5 + turn_deg, 180.0)
    cat = sky.field_catalog(catalog_spec, ra, dec, radius, camera, t0.jyear)
    hx, hy = 0.5 * camera.plate_size_mm[0], 0.5 * camera.plate_size_mm[1]
    out = {k: [] for k in ("star", "opening", "t_s", "az_deg", "alt_deg", "tau_deg", "x_mm", "y_mm")}
    for k, dt in enumerate(np.asarray(t_s, float)):
        az, alt = sky.observed_az_alt(cat, t0 + TimeDelta(dt, format="sec"), site, wx, camera.wavelength_um)
        e = geometry.enu_vectors(az, alt)
        x, y, tau = geometry.project(
            e, az0_deg=truth["axis_az_deg"], alt0_deg=truth["axis_alt_deg"], swing_deg=truth["swing_deg"],
            c_mm=truth["c_mm"], x0_mm=truth["x0_mm"], y0_mm=truth["y0_mm"], parity=truth["parity"],
            R_cm=truth["R_cm"], A=truth["A"], terms=truth.get("plate_terms"))
        with np.errstate(invalid="ignore"):
            on = np.isfinite(x) & np.isfinite(y) & (tau < 90.0) & (alt > 0.0) & (np.abs(x) < hx) & (np.abs(y) < hy)
        i = np.flatnonzero(on)
        for name, v in (("star", i), ("opening", np.full(i.size, k)), ("t_s", np.full(i.size, dt)),
                        ("az_deg", az[i]), ("alt_deg", alt[i]), ("tau_deg", tau[i]), ("x_mm", x[i]),
                        ("y_mm", y[i])):
            out[name].append(v)
    res = {k: np.concatenate(v) for k, v in out.items()}
    res["catalog_id"] = np.asarray(cat.id)[res["star"]]
    res["mag"] = np.asarray(cat.mag)[res["star"]]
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
