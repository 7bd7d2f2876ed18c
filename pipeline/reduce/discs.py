"""Saturated discs of a reduced scan: the confusion error of the catalogue's stars inside them.

After a first adjustment the plate model places every catalogue star about
each identified disc; :mod:`pipeline.disc_halos` predicts the shift those
inside the disc give its edge, and a disc's errors become ``max(sigma_det,
|p| / sqrt 2)`` per coordinate (star table ``sigma_x_um``, ``sigma_y_um``;
the term itself in ``disc_confusion_um``). The plate is then adjusted again
(:func:`pipeline.reduce.plate.reduce_plate`).
"""
from __future__ import annotations

import numpy as np

from pipeline import disc_halos, places

CONE_PAD = 1.5          # catalogue cones about a disc: this many of its radii


def confusion(run, matched, orient) -> dict | None:
    """Raise the errors of the identified discs of ``matched.stars`` (in place) by their catalogue
    companions' confusion term; the ``disc_confusion`` block of solution.json, or None where it does not
    apply (a star list, or a table without the detector's kernel FWHM, fewer than ``disc_halos.MIN_DISCS``
    identified discs, no halo line).

    ``orient``: a callable giving the adjusted plate (:class:`pipeline.directions.OrientedPlate`), made
    only for a plate with a halo."""
    stars, det = matched.stars, matched.det
    fwhm_kernel = stars.meta.get("fwhm_kernel_px")    # the detector's: a star list read in has none
    if (not run.meta.pixsize_um or run.meta.tracking == "fixed" or run.index is None or fwhm_kernel is None
            or not {"saturated", "fwhm_px"} <= set(stars.colnames)):
        return None
    pix_um = float(np.mean(run.meta.pixsize_um))
    disc = np.asarray(stars["saturated"], bool)[det] & np.isfinite(np.asarray(stars["fwhm_px"], float)[det])
    if disc.sum() < disc_halos.MIN_DISCS:
        return None
    rows = det[disc]
    own_cat = matched.sub.subset(matched.ident.cat_index[disc])
    R = np.asarray(stars["fwhm_px"], float)[rows] / 2.0
    line = disc_halos.halo_line(R, own_cat.mag)
    if line is None:
        return {"applied": False, "saturated_images": int(disc.sum()),
                "why": f"their radii do not grow with brightness as a halo of >= {disc_halos.MIN_HALO_PX} px "
                       f"would: saturated cores, no discs"}
    oriented = orient()
    from pipeline.catalog import field_stars
    # each disc's companions, from the whole catalogue (no depth cut) about its star's place
    p, n_comp = np.zeros((rows.size, 2)), np.zeros(rows.size, int)
    sx = np.asarray(stars["sigma_x_um"], float)[rows]
    sy = np.asarray(stars["sigma_y_um"], float)[rows]
    s_noise = disc_halos.contour_noise_px(np.hypot(sx, sy) / np.sqrt(2) / pix_um, R)
    radius_deg = np.degrees(R * pix_um / 1000.0 / run.cam.c_mm) * CONE_PAD
    epoch = run.meta.epoch
    for i in range(rows.size):
        cone = field_stars(run.index, float(own_cat.ra_deg[i]), float(own_cat.dec_deg[i]), float(radius_deg[i]),
                           _no_limit(run.cam), epoch_jyear=epoch.jyear)
        if len(cone) < 2:
            continue
        enu = places.observed_places(cone, epoch, run.site, run.weather).enu
        col, row = oriented.mm_to_pixel(*oriented.project(enu))
        xy = np.column_stack([col, row])
        own = np.flatnonzero(cone.id == own_cat.id[i])
        if own.size != 1:
            continue
        p[i], n_comp[i] = (a[0] for a in disc_halos.confusion_shifts_px(xy[own], R[i:i + 1], xy, cone.mag, own,
                                                                          line, s_noise, float(fwhm_kernel)))
    term_um = disc_halos.confusion_sigma(0.0, p * pix_um)
    raised = term_um > np.minimum(sx, sy)
    if raised.any():      # the star table changes only where an error does (and the plate is adjusted again)
        stars["sigma_x_um"][rows] = disc_halos.confusion_sigma(sx, p * pix_um)
        stars["sigma_y_um"][rows] = disc_halos.confusion_sigma(sy, p * pix_um)
        if "disc_confusion_um" not in stars.colnames:
            stars["disc_confusion_um"] = np.full(len(stars), np.nan)
            stars["disc_confusion_um"].unit = "um"
        stars["disc_confusion_um"][rows] = term_um
    return {"applied": True, "discs": int(disc.sum()), "halo_scale_px": float(line.h_px),
            "halo_line_discs": line.n_discs, "with_companions": int((n_comp > 0).sum()),
            "errors_raised": int(raised.sum()), "largest_term_um": float(term_um.max())}


def _no_limit(cam):
    """The camera with no magnitude limit: every catalogue star of the cone (its companions' depth is the
    catalogue's)."""
    import dataclasses
    return dataclasses.replace(cam, mag_limit=None)
