"""One plate from file to solution (the glue), in named steps over a small state (``_Run``):

* ``_read``: the plate, its camera, the options, the measured stars, how their epochs go (the
  identification's strategy, pipeline/reduce/identification.py, chosen here once);
* the catalogue (``open_catalog``: Hipparcos-2 by default, or a deep one read by cones);
* ``_identify``: the approximate axis (or a blind solution's), the identified stars;
* ``_adjust``: the adjustment (a scan's with its error model; a fixed camera's scan again on every dash
  the first adjustment places);
* ``_assemble``: the star table, solution.json (built here alone), the directions and the WCS files.

The mathematics lives in the stage modules; this module only strings them together.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from astropy.table import Table

from pipeline import adjust, directions, identify, places, star_columns, wcs
from pipeline.catalog import catalogue_covariance_um2, field_stars, open_catalog, with_catalogue_errors
from pipeline.config import Camera
from pipeline.errors import PipelineError, PlateError
from pipeline.io import Plate, read_plate
from pipeline.progress import bar, step
from pipeline.reduce.discs import confusion
from pipeline.reduce.identification import Images, OneEpoch, approximate_axis, epochs_of, identify_blind
from pipeline.reduce.inputs import (certificate_of, load_distortion, resolve_camera, star_table, usable_stars,
                                    weather_for)
from pipeline.reduce.solution import (adjust_as_asked, provenance_block, provisional_degree, result_table, solution_of)
from pipeline.status import global_test_warning, solution_status


@dataclass
class Reduction:
    plate: Plate
    camera: Camera
    stars: Table                     # every detection with match, residuals, flags
    fit: adjust.Fit
    trials: list
    ident: identify.Identification
    obs: adjust.Observations
    solution: dict
    fixed_distortion: dict | None = None
    files: dict = field(default_factory=dict)  # more outputs {name: bytes | text}: plate.wcs, stars.reg


@dataclass
class _Run:
    """What the steps of one reduction pass on: the inputs ``_read`` finds, then what the steps add."""

    path: str | Path
    plate: Plate
    cam: Camera
    degree: int | None               # --degree, or None: Palman's selection
    fixed: dict | None               # a fixed distortion (--distortion; a certificate used as fixed)
    stars: Table                     # the measured stars, as read or detected
    epochs: OneEpoch                 # how the images' epochs go: the identification's strategy
    site: places.Site
    weather: places.Weather
    t0: float                        # perf_counter at the start, for the progress lines and ``seconds``
    notes: list                      # warnings of the glue, for solution.json, in the order found
    cert: dict | None = None         # the camera's certificate (``certificate_of``)
    cat: object = None               # the catalogue and its cone index (``open_catalog``)
    index: object = None
    field_cat: object = None         # the catalogue stars about the approximate axis (None: blind)
    axis_from_blind: dict | None = None

    @property
    def meta(self):
        return self.plate.meta

    @property
    def half_mm(self) -> np.ndarray:
        return np.asarray(self.cam.plate_size_mm) / 2


@dataclass
class _Matched:
    """The identified stars: rows ``det`` of the star table ``stars``, their catalogue stars ``sub`` and
    observed places, and the identification."""

    stars: Table
    det: np.ndarray
    sub: object
    places: object
    ident: identify.Identification


@dataclass
class _Adjusted:
    """The adjustment: the fit, its trial records and ``distortion.selection``, the observations with the
    errors it weighed by, and the error model's block."""

    fit: adjust.Fit
    trials: list
    selection: dict
    obs: adjust.Observations
    emodel: dict


def reduce_plate(path, *, camera=None, degree=None, distortion=None, catalog_path=None, wcs_kind="tpv",
                 wcs_header=False) -> Reduction:
    """Reduce one plate file; raises PlateError (or PipelineError) naming the file on any failure."""
    run = _read(path, camera, degree, distortion)
    run.cat, run.index = open_catalog(catalog_path)
    matched = _identify(run)
    matched, adjusted = _adjust(run, matched)
    # saturated discs: the catalogue's stars inside them, placed by this adjustment, raise their errors;
    # the plate is adjusted again with them (pipeline/reduce/discs.py)
    block = confusion(run, matched, lambda: _oriented(run, matched, adjusted))
    if block and block["applied"] and block["errors_raised"]:
        step("pipeline.reduce", f"{run.meta.source}: discs' confusion errors ({block['errors_raised']} of "
                                f"{block['discs']} raised): adjusted again", run.t0)
        matched, adjusted = _adjust(run, matched)
    reduction = _assemble(run, matched, adjusted, catalog_path, wcs_kind, wcs_header)
    if block:
        reduction.solution["disc_confusion"] = block
    return reduction


def _read(path, camera, degree, distortion) -> _Run:
    """The plate, its camera and options checked, its measured stars (a scan's detected, a scanner pattern
    applied), and the strategy of their epochs with its notes."""
    t0 = time.perf_counter()
    plate = read_plate(path)
    meta = plate.meta
    cam = resolve_camera(meta, camera)
    if degree is not None and (degree < 1 or degree % 2 == 0):
        raise PipelineError(f"--degree must be odd and >= 1, got {degree}")
    fixed = load_distortion(distortion, cam) if distortion else None
    stars = star_table(plate, cam)
    step("pipeline.reduce", f"{meta.source}: identification of {len(stars):,} detections", t0)
    if fixed and fixed.get("scanner_pattern"):
        from pipeline.scanner import correct_positions
        xc, yc = correct_positions(np.asarray(stars["x_mm"]), np.asarray(stars["y_mm"]), fixed["scanner_pattern"])
        stars["x_mm"][:], stars["y_mm"][:] = xc, yc
    epochs = epochs_of(stars)   # every image at its own epoch (a fixed camera) or all at one: chosen once
    return _Run(path, plate, cam, degree, fixed, stars, epochs, places.Site(meta.lat_deg, meta.lon_deg, meta.height_m),
                weather_for(meta, cam), t0, notes=epochs.notes(plate, stars))


def _identify(run: _Run) -> _Matched:
    """The usable detections identified: about the approximate axis (the header's, or a blind solution's at
    one epoch), else blind over the whole sky."""
    meta = run.meta
    images = Images.of(run.stars, np.flatnonzero(usable_stars(run.stars)))
    axis = approximate_axis(meta, run.site, run.weather)
    if axis is None and run.cat is None:   # a deep catalogue is read by cones; the blind index needs the whole sky
        raise PlateError(meta.source, "no approximate axis (RA/DEC or OBJCTAZ/OBJCTALT) for a deep catalogue: "
                                      "blind identification needs one held in memory: Hipparcos-2, or the extract "
                                      "built with 'catalog build --user'")
    if axis is None:
        axis, run.axis_from_blind = run.epochs.axis_without_one(run, images)
    if axis is None:
        sub, obs_places, ident = identify_blind(run, images)
    else:
        # no mag_limit: a depth that puts 1.5 catalogue stars on the plate per detection (docs/identify.md)
        run.field_cat = field_stars(run.index, axis[2], axis[3], run.epochs.field_radius_deg(run.cam, run.stars),
                                run.cam, epoch_jyear=meta.epoch.jyear, n_detections=len(images.xy_mm))
        sub, obs_places, ident = run.epochs.identify(run, images, run.field_cat, axis)
    return _Matched(run.stars, images.rows[ident.det_index], sub, obs_places, ident)


def _adjust(run: _Run, matched: _Matched) -> tuple[_Matched, _Adjusted]:
    """The adjustment of the identified stars; a fixed camera's scan adjusted again on every dash the first
    adjustment places (its degree selected then): (the stars adjusted, the adjustment)."""
    meta = run.meta
    obs = _observations(matched.stars, matched.det, matched.places.enu[matched.ident.cat_index], meta.source)
    cat_cov = catalogue_covariance_um2(matched.sub.subset(matched.ident.cat_index), obs.x_mm, obs.y_mm,
                                       meta.epoch.jyear)
    run.cert = certificate_of(run.cam)
    if run.fixed is None and run.cert is not None and run.cert["use"] == "fixed":
        run.fixed = {"source": f"certificate of {run.cam.source}", "R_cm": run.cam.R_cm, "A": run.cert["A"],
                     "degree": run.cert["degree"], "camera": run.cam.name}
    step("pipeline.reduce", f"{meta.source}: adjustment of {len(matched.det):,} identified stars", run.t0)
    dashes = run.epochs.places_dashes and run.field_cat is not None
    # a count, not a fraction: how many adjustments a plate takes depends on its degree trials and rounds
    with bar(None, f"{meta.source}: adjustment", "fit") as fits:
        adjusted = _adjusted(run, matched, obs, cat_cov, select=not dashes, fits=fits)
        if dashes:
            # the adjusted plate tells each dash's star and opening (pipeline/trails/confirm.py), and the plate is
            # adjusted again on every dash so placed
            placed = run.epochs.place_dashes(run, matched, adjusted.fit)
            if placed is None:
                run.notes.append(f"the adjusted plate (RMS {adjusted.fit.rms_um:.2f} um) placed too few dashes: "
                                 f"every opening is the trails' geometry's alone")
                adjusted = _adjusted(run, matched, obs, cat_cov, select=True, fits=fits)   # the trails' images
            else:
                matched = _Matched(*placed)
                # a fixed camera's dashes: Hipparcos, whose errors do not weigh
                adjusted = _adjusted(run, matched, _observations(matched.stars, matched.det, matched.places.enu,
                                                                 meta.source), None, select=True, fits=fits)
    em = adjusted.emodel
    if em.get("converged") is False:   # its components, and so every weight, are not the estimate's
        run.notes.append(f"error model: the variance components did not converge in {em['iterations']} "
                         f"iterations")
    return matched, adjusted


def _adjusted(run: _Run, matched: _Matched, obs, cat_cov, select=True, fits=None) -> _Adjusted:
    """The adjustment of ``obs`` (formal errors; ``cat_cov`` the catalogue's covariance, um^2, or None), then
    (a scan's centroids) again with the error model: the one adjustment driver.

    A scan's degree is selected once, at the modelled errors (``select``; else the provisional degree
    stays): the formal adjustment, the pixel-phase refit and the error model's rounds before it hold the
    provisional degree (:func:`pipeline.reduce.solution.provisional_degree`: the camera's highest).
    ``fits``: a progress bar counting the adjustments made (each with its degree trials)."""
    meta, cam, stars, det = run.meta, run.cam, matched.stars, matched.det

    def at(o, at_degree):
        try:
            return adjust_as_asked(with_catalogue_errors(o, cat_cov), matched.ident, cam, degree=at_degree,
                                   fixed=run.fixed, cert=run.cert)
        except (np.linalg.LinAlgError, ValueError) as exc:
            raise PlateError(meta.source, f"adjustment failed: {exc}") from None
        finally:
            if fits is not None:
                fits.update(1)

    if not meta.pixsize_um:
        return _Adjusted(*at(obs, run.degree), obs, {"source": "none", "model": None})
    # centroids of a scan: their formal errors -> the error model (pipeline/errormodel.py)
    from pipeline import errormodel
    held = provisional_degree(cam, run.degree, run.fixed, run.cert)
    formal = at(obs, held)
    final = run.degree if select else held
    try:
        result, obs_m, emodel = errormodel.refit_with_model(
            obs, formal, lambda o: at(o, final), reweight_fn=lambda o: at(o, held),
            camera_model=errormodel.from_config(cam.error_model), pixel_um=float(meta.pixsize_um[0]),
            phase=[np.asarray(stars[c], float)[det] - np.rint(np.asarray(stars[c], float)[det])
                   for c in ("col", "row")] if "col" in stars.colnames else None)
    except (np.linalg.LinAlgError, ValueError) as exc:
        result = formal if final == held else at(obs, final)
        return _Adjusted(*result, obs, {"source": "none", "model": None, "notes": [f"not estimated: {exc}"]})
    return _Adjusted(*result, obs_m, emodel)


def _oriented(run: _Run, matched: _Matched, adjusted: _Adjusted) -> directions.OrientedPlate:
    """The adjusted plate to measure on, from the parts of solution.json that make it (not the star table,
    the directions and the WCS of :func:`_assemble`)."""
    fit, obs = adjusted.fit, adjusted.obs
    return directions.from_solution({
        **solution_of(run.meta, run.cam, matched.stars, matched.ident, fit, adjusted.trials, run.fixed, obs, 0.0,
                      cert=run.cert, selection=adjusted.selection, emodel=adjusted.emodel,
                      axis_from_blind=run.axis_from_blind),
        **directions.solution_blocks(fit, obs, run.fixed, run.plate)})


def _assemble(run: _Run, matched: _Matched, adjusted: _Adjusted, catalog_path, wcs_kind, wcs_header) -> Reduction:
    """The star table, solution.json (made here alone; the WCS adds its block, the status is computed last
    from everything), the directions and the WCS files."""
    meta, fixed, cert, fit, obs, det = run.meta, run.fixed, run.cert, adjusted.fit, adjusted.obs, matched.det
    table = result_table(matched.stars, det, matched.ident, matched.sub, matched.places, fit, obs)
    for col, s in (("sigma_model_x_um", obs.sigma_x_um), ("sigma_model_y_um", obs.sigma_y_um)):
        table[col] = np.full(len(table), np.nan)   # the errors the adjustment used (sigma_x_um: formal)
        table[col][det] = s
        table[col].unit = "um"
    if obs.corr_xy is not None:                    # and their correlation (corr_xy: formal)
        table["corr_model_xy"] = np.full(len(table), np.nan)
        table["corr_model_xy"][det] = obs.corr_xy
    epoch_blocks = run.epochs.blocks(table, meta)
    sets = _orientation_sets(run, matched, adjusted, table) if meta.orientation_sets else {}
    solution = {
        **solution_of(meta, run.cam, matched.stars, matched.ident, fit, adjusted.trials, fixed, obs,
                      time.perf_counter() - run.t0, cert=cert, selection=adjusted.selection,
                      emodel=adjusted.emodel, axis_from_blind=run.axis_from_blind),
        **epoch_blocks,
        **sets,
        "certificate": cert,
        "error_model": adjusted.emodel,
        # the pattern itself: measure corrects the targets of this scan with it, and carries its error
        **({"scanner_pattern": {"applied": True, "source": fixed["source"], **fixed["scanner_pattern"]}}
           if fixed and fixed.get("scanner_pattern") else {}),
        **directions.solution_blocks(fit, obs, fixed, run.plate),
    }
    directions.add_star_directions(table, directions.from_solution(solution), matched.sub, meta.epoch,
                                   error_model=_error_model(adjusted.emodel))
    step("pipeline.reduce", f"{meta.source}: directions and the WCS", run.t0)
    files, solution["wcs"], wcs_warnings = wcs.reduction_files(solution, table, kind=wcs_kind,
                                                               scan_header_too=wcs_header)
    provenance = provenance_block(run.path, run.cam, fixed, catalog_path, meta.epoch)
    solution.update(provenance=provenance, input_sha256=provenance["inputs"][Path(run.path).name],
                    warnings=wcs_warnings + run.notes + _last_warnings(solution, matched.stars))
    solution["status"] = solution_status(solution)
    star_columns.describe(table, solution)
    return Reduction(run.plate, run.cam, table, fit, adjusted.trials, matched.ident, obs, solution, fixed, files)


def _last_warnings(solution, stars) -> list:
    """The warnings read off the assembled solution: a chi-square far too small; an automatic polarity (a
    scan, or its list) in doubt."""
    low = global_test_warning(solution)
    out = [low] if low else []
    if stars.meta.get("polarity_source") == "star-like images":
        from pipeline.detect.polarity import doubt
        why = doubt(stars.meta["polarity"], *stars.meta["polarity_star_images"])
        out += [why] if why else []
    return out


def _error_model(block: dict):
    """The centroid error model the adjustment applied (solution.json ``error_model``), or None."""
    from pipeline.errormodel import from_config

    return from_config(block) if block and "k" in block else None


def _observations(stars, det, enu, source) -> adjust.Observations:
    """The adjustment's observations: the rows ``det`` of the star table and their directions (N, 3 ENU)."""
    col = lambda name: np.asarray(stars[name], float)[det]  # noqa: E731
    return adjust.Observations(col("x_mm"), col("y_mm"), col("sigma_x_um"), col("sigma_y_um"), enu,
                               _correlation(stars, det, source))


def _correlation(stars, det, source):
    """``corr_xy`` of the identified stars (elongated images: a fixed camera's dashes), or None."""
    if "corr_xy" not in stars.colnames:
        return None
    r = np.asarray(stars["corr_xy"], float)[det]
    if not np.all(np.abs(r) < 1):
        raise PlateError(source, "column corr_xy must lie strictly between -1 and 1 for every identified star")
    return r


def _orientation_sets(run: _Run, matched: _Matched, adjusted: _Adjusted, table) -> dict:
    """Separate orientations per set of exposures (sidecar ``orientation_sets``), common c, x0, y0, A: the
    solution's block; each image's set and its residual with its set's own orientation into the star table,
    beside the single orientation's."""
    from pipeline.trails import sets

    meta, stars, det, fit = run.meta, matched.stars, matched.det, adjusted.fit
    if not run.epochs.per_image:
        raise PlateError(meta.source, "orientation_sets need the images' epochs (column t_s)")
    t_s = np.asarray(stars["t_s"], float)[det]
    k = sets.set_index(t_s, meta.orientation_sets)
    if np.any(k < 0):
        raise PlateError(meta.source, f"an image at t_s = {float(t_s[np.flatnonzero(k < 0)[0]])} s lies in none "
                                      f"of the orientation_sets")
    if len(np.unique(k[fit.used])) != len(meta.orientation_sets):
        raise PlateError(meta.source, "an orientation set holds no used image")
    res, (vx, vy) = sets.fit_orientation_sets(adjusted.obs, k, fit.params, fit.parity, fit.R_cm, used=fit.used,
                                              A_fixed=fit.A_fixed, terms=fit.terms, residuals=True)
    res["intervals_s"] = meta.orientation_sets
    for col, values, fill, unit in (("orientation_set", k, -1, None), ("vx_set_um", vx, np.nan, "um"),
                                    ("vy_set_um", vy, np.nan, "um")):
        table[col] = np.full(len(table), fill, dtype=np.asarray(values).dtype)
        table[col][det] = values
        table[col].unit = unit
    return {"orientation_sets": res}
