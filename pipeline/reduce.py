"""One plate from file to solution: read, detect, identify, observed places, adjust, write.

The mathematics lives in the stage modules; this module only strings them
together; the layout of a reduction folder is ``pipeline.paths.ReductionDir``
(also importable here as ``PlateDir``).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from astropy.table import Table

from pipeline import adjust, certificate, classical, directions, identify, model, places, provenance, wcs
from pipeline.catalog import field_stars, open_catalog
from pipeline.config import CAMERA_DIR, Camera, load_camera, load_yaml
from pipeline.errors import ConfigError, PipelineError, PlateError
from pipeline.files import dump_json
from pipeline.io import Plate, plate_stem, read_plate
from pipeline.status import solution_status
from pipeline.paths import PlateDir, ReductionDir  # noqa: F401  (PlateDir: the earlier name, still imported)

MIN_ALTITUDE_DEG = 5.0  # below it the refraction model is not trusted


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


def resolve_camera(meta, camera=None) -> Camera:
    """The camera of a plate: ``--camera`` (name or path) or its TELESCOP keyword."""
    if isinstance(camera, Camera):
        return camera
    if camera is not None:
        return load_camera(camera)
    if meta.telescop:
        path = CAMERA_DIR / f"{meta.telescop}.yaml"
        if path.is_file():
            return load_camera(path)
        raise PlateError(meta.source, f"TELESCOP '{meta.telescop}' names no camera config ({path} missing); "
                                      f"give --camera")
    raise PlateError(meta.source, "no camera: the plate has no TELESCOP keyword and no --camera was given")


def load_distortion(path, camera: Camera) -> dict:
    """A pooled distortion (``distortion.yaml`` of the series stage) to apply as a fixed correction."""
    path = Path(path)
    d = load_yaml(path, what="distortion file")
    if "A" not in d or "R_cm" not in d:
        raise ConfigError(path, "a distortion file needs keys R_cm and A")
    if abs(float(d["R_cm"]) - camera.R_cm) > 1e-9:
        raise ConfigError(path, f"R_cm {d['R_cm']} differs from the camera's {camera.R_cm}: not comparable")
    A_cov = d.get("A_cov")
    if A_cov is not None:
        A_cov = np.asarray(A_cov, float)
        if A_cov.shape != (len(d["A"]), len(d["A"])) or not np.all(np.isfinite(A_cov)):
            raise ConfigError(path, f"A_cov must be a {len(d['A'])} x {len(d['A'])} matrix of numbers")
        A_cov = A_cov.tolist()
    out = {"source": str(path), "R_cm": float(d["R_cm"]), "A": [float(a) for a in d["A"]], "A_cov": A_cov,
           "degree": int(d.get("degree", 2 * len(d["A"]) + 1)), "camera": d.get("camera")}
    if d.get("scanner_pattern") is not None:       # issue 15: the scanner's pattern, a fixed correction
        from pipeline.scanner import check_pattern
        out["scanner_pattern"] = check_pattern(d["scanner_pattern"], path)
    return out


def _certificate(cam: Camera) -> dict | None:
    """The camera's laboratory certificate in the decorrelated form of its R, or None."""
    c = cam.certificate
    if not c:
        return None
    conv = certificate.to_constrained(c["r_mm"], c["dr_um"], R_cm=cam.R_cm, degree=c["degree"],
                                      sigma_um=c["sigma_um"], c_mm=cam.c_mm)
    return {"use": c["use"], **conv}


def weather_for(meta, camera: Camera) -> places.Weather:
    p = meta.pressure_hpa if meta.pressure_hpa is not None else places.standard_pressure_hpa(meta.height_m)
    return places.Weather(pressure_hpa=p, temperature_c=meta.temperature_c, humidity_pct=meta.humidity_pct,
                          wavelength_um=camera.wavelength_um)


def star_table(plate: Plate, camera: Camera, log=None) -> Table:
    """The measured stars of a plate: its star list, or the detections on its scan."""
    if plate.kind == "starlist":
        t = plate.stars.copy()
    elif plate.meta.tracking == "fixed":  # a ballistic camera's scan: dashes, trails, openings (issue 12)
        from pipeline.trails import scan_dashes
        t = scan_dashes(plate, camera)
    else:
        from pipeline.detect import detect_stars
        from pipeline.guards import check_scan_values
        from pipeline.progress import callback
        check_scan_values(plate.image, plate.meta.source)
        t = detect_stars(plate.image, pixsize_um=plate.meta.pixsize_um, polarity=camera.polarity,
                         progress=callback("detect: tiles", "tile"))
        if len(t) == 0:
            raise PlateError(plate.meta.source, "no star images detected on the scan")
    if "id" not in t.colnames:
        t["id"] = np.arange(1, len(t) + 1)
    for col in ("sigma_x_um", "sigma_y_um"):
        if col not in t.colnames:
            t[col] = np.full(len(t), camera.position_sigma_um)
    return t


def _approximate_axis(meta, site, weather):
    """(az, alt, ra, dec) degrees of the approximate axis from OBJCTAZ/OBJCTALT or RA/DEC, or None."""
    if meta.axis_az_deg is not None:
        az0, alt0 = meta.axis_az_deg, meta.axis_alt_deg
        ra0, dec0 = places.observed_to_icrs(az0, alt0, meta.epoch, site, weather)
    elif meta.ra_deg is not None:
        ra0, dec0 = meta.ra_deg, meta.dec_deg
        az0, alt0 = places.icrs_to_observed(ra0, dec0, meta.epoch, site, weather)
    else:
        return None
    return tuple(float(np.squeeze(v)) for v in (az0, alt0, ra0, dec0))


def _identify_blind(meta, cam, cat, index, xy, flux, site, weather):
    """No axis: the asterism index over the whole sky (pipeline/blind.py); (catalogue, places, identification)."""
    from pipeline import blind

    try:
        ident = blind.identify_blind(xy, flux, catalog=cat, cone_index=index, epoch_utc=meta.epoch, site=site,
                                     weather=weather, camera=cam, emulsion=cam.emulsion_model)
    except identify.IdentificationError as exc:
        raise PlateError(meta.source, f"blind identification failed: {exc}") from None
    return ident.catalog, ident.places, ident


def _usable(t: Table) -> np.ndarray:
    """Detections that may be stars (artefacts and edge images left out of the identification)."""
    ok = np.ones(len(t), bool)
    for col in ("artefact", "edge", "left_out"):  # left_out: a dash without a confident opening
        if col in t.colnames:
            ok &= ~np.asarray(t[col], bool)
    if "fwhm_px" in t.colnames:  # single bright pixels of a digital sensor (issue 16)
        from pipeline.detect.hotpixels import single_pixel_sources
        ok &= ~single_pixel_sources(t["fwhm_px"])
    return ok


def reduce_plate(path, *, camera=None, degree=None, distortion=None, catalog_path=None, wcs_kind="tpv",
                 wcs_header=False) -> Reduction:
    """Reduce one plate file; raises PlateError (or PipelineError) naming the file on any failure."""
    t0 = time.perf_counter()
    plate = read_plate(path)
    meta = plate.meta
    cam = resolve_camera(meta, camera)
    if degree is not None and (degree < 1 or degree % 2 == 0):
        raise PipelineError(f"--degree must be odd and >= 1, got {degree}")
    fixed = load_distortion(distortion, cam) if distortion else None
    stars = star_table(plate, cam)
    if fixed and fixed.get("scanner_pattern"):
        from pipeline.scanner import correct_positions
        xc, yc = correct_positions(np.asarray(stars["x_mm"]), np.asarray(stars["y_mm"]), fixed["scanner_pattern"])
        stars["x_mm"][:], stars["y_mm"][:] = xc, yc
    site = places.Site(meta.lat_deg, meta.lon_deg, meta.height_m)
    weather = weather_for(meta, cam)

    usable = np.flatnonzero(_usable(stars))
    xy = np.c_[np.asarray(stars["x_mm"])[usable], np.asarray(stars["y_mm"])[usable]]
    flux = np.asarray(stars["flux"])[usable] if "flux" in stars.colnames else None
    cat, index = open_catalog(catalog_path)
    half = np.asarray(cam.plate_size_mm) / 2
    axis = _approximate_axis(meta, site, weather)
    if axis is None:
        if "t_s" in stars.colnames:
            raise PlateError(meta.source, "per-image epochs (t_s) need an approximate axis: OBJCTAZ/OBJCTALT or "
                                          "RA/DEC")
        sub, obs_places, ident = _identify_blind(meta, cam, cat, index, xy, flux, site, weather)
    else:
        az0, alt0, ra0, dec0 = axis
        radius = np.degrees(np.arctan(np.hypot(*half) / cam.c_mm)) + cam.axis_uncertainty_deg + 1.0
        if "t_s" in stars.colnames:  # a fixed camera: the sky turns under it during the exposure
            radius += 15.05 / 3600.0 * float(np.nanmax(np.abs(np.asarray(stars["t_s"], float))))
        sub = field_stars(index, ra0, dec0, radius, cam, epoch_jyear=meta.epoch.jyear)
        if cam.mag_limit is None:  # no depth given: the brightest stars, three per detection (docs/identify.md)
            sub = sub.subset(np.arange(min(len(sub), 3 * len(xy))))
    if axis is not None and "t_s" in stars.colnames:
        sub, obs_places, ident = _identify_epochs(meta, cam, stars, usable, sub, site, weather, half, axis)
    elif axis is not None:
        obs_places = places.observed_places(sub, meta.epoch, site, weather)
        keep = obs_places.alt_deg >= MIN_ALTITUDE_DEG
        sub, obs_places = sub.subset(keep), obs_places.subset(keep)
        if len(sub) < 6:
            raise PlateError(meta.source, f"only {len(sub)} catalogue stars above {MIN_ALTITUDE_DEG} deg in the "
                                          f"field")
        try:
            ident = identify.identify(xy, obs_places.enu, obs_places.mag, c_mm=cam.c_mm, half_plate_mm=half,
                                      axis_az_deg=az0, axis_alt_deg=alt0, det_flux=flux,
                                      axis_uncertainty_deg=cam.axis_uncertainty_deg, R_cm=cam.R_cm)
        except (identify.IdentificationError, np.linalg.LinAlgError) as exc:
            # a singular trial adjustment: the stars matched do not fix the orientation (wrong epoch, field)
            raise PlateError(meta.source, f"identification failed: {exc}") from None
    det = usable[ident.det_index]
    obs = adjust.Observations(np.asarray(stars["x_mm"], float)[det], np.asarray(stars["y_mm"], float)[det],
                              np.asarray(stars["sigma_x_um"], float)[det],
                              np.asarray(stars["sigma_y_um"], float)[det], obs_places.enu[ident.cat_index])
    cert = _certificate(cam)
    if fixed is None and cert is not None and cert["use"] == "fixed":
        fixed = {"source": f"certificate of {cam.source}", "R_cm": cam.R_cm, "A": cert["A"],
                 "degree": cert["degree"], "camera": cam.name}
    try:
        fit, trials, selection = _adjust(obs, ident, cam, degree=degree, fixed=fixed, cert=cert)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise PlateError(meta.source, f"adjustment failed: {exc}") from None

    emodel = {"source": "none", "model": None}
    if meta.pixsize_um:  # centroids of a scan: their formal errors -> the error model (pipeline/errormodel.py)
        from pipeline import errormodel
        try:
            (fit, trials, selection), obs, emodel = errormodel.refit_with_model(
                obs, (fit, trials, selection),
                lambda o: _adjust(o, ident, cam, degree=degree, fixed=fixed, cert=cert),
                camera_model=errormodel.from_config(cam.error_model), pixel_um=float(meta.pixsize_um[0]),
                phase=[np.asarray(stars[c], float)[det] - np.rint(np.asarray(stars[c], float)[det])
                       for c in ("col", "row")] if "col" in stars.colnames else None)
        except (np.linalg.LinAlgError, ValueError) as exc:
            emodel = {"source": "none", "model": None, "notes": [f"not estimated: {exc}"]}
    table = _result_table(stars, det, ident, sub, obs_places, fit, obs)
    for col, s in (("sigma_model_x_um", obs.sigma_x_um), ("sigma_model_y_um", obs.sigma_y_um)):
        table[col] = np.full(len(table), np.nan)   # the errors the adjustment used (sigma_x_um: formal)
        table[col][det] = s
        table[col].unit = "um"
    solution = _solution(meta, cam, stars, ident, fit, trials, fixed, obs, time.perf_counter() - t0)
    solution["distortion"]["selection"] = selection
    if fixed is not None and fixed.get("A_cov") is not None:
        _systematic_part(solution, obs, fit, fixed["A_cov"])
    if "t_s" in stars.colnames:
        _epoch_columns(table, meta, solution)
    if meta.orientation_sets:
        solution["orientation_sets"] = _orientation_sets(meta, stars, det, obs, fit)
    solution["certificate"] = cert
    solution["error_model"] = emodel
    if fixed and fixed.get("scanner_pattern"):
        solution["scanner_pattern"] = {"applied": True, "source": fixed["source"]}
    if cert is not None and fit.A_fixed is None and fit.layout.n_distortion:
        # Palman's practice holds a1 at the certificate's value: the fair classical form
        a1 = float(model.expanded_coefficients(cam.R_cm, cert["A"])[0])
        solution["classical_comparison"] = classical.compare_forms(obs, fit, a1_held=a1,
                                                                   a1_source=f"certificate of {cam.source}")
    solution.update(directions.solution_blocks(fit, obs, fixed, plate))
    directions.add_star_directions(table, directions.from_solution(solution), sub, meta.epoch)
    files = wcs.reduction_files(solution, table, kind=wcs_kind, scan_header_too=wcs_header)
    solution["provenance"] = _provenance(path, cam, fixed, catalog_path, meta.epoch)
    solution["input_sha256"] = solution["provenance"]["inputs"][Path(path).name]
    solution.setdefault("warnings", [])
    solution["status"] = solution_status(solution)
    return Reduction(plate, cam, table, fit, trials, ident, obs, solution, fixed, files)


def _identify_epochs(meta, cam, stars, usable, field, site, weather, half, axis):
    """Per-image epochs (a fixed camera): identification on the trails, each image at its own t_s."""
    from pipeline.trails import epochs

    t = stars[usable]
    trail = np.asarray(t["trail"]) if "trail" in t.colnames else None
    try:
        m = epochs.identify_images(np.c_[np.asarray(t["x_mm"], float), np.asarray(t["y_mm"], float)],
                                   np.asarray(t["t_s"], float), trail,
                                   np.asarray(t["flux"]) if "flux" in t.colnames else None, field=field,
                                   epoch=meta.epoch, site=site, weather=weather, camera=cam, half_mm=half,
                                   axis=axis[:2], min_alt_deg=MIN_ALTITUDE_DEG)
    except identify.IdentificationError as exc:
        raise PlateError(meta.source, f"identification failed: {exc}") from None
    return m.catalog, m.places, m.ident


def _orientation_sets(meta, stars, det, obs, fit):
    """Separate orientations per set of exposures (sidecar ``orientation_sets``), common c, x0, y0, A."""
    from pipeline.trails import sets

    if "t_s" not in stars.colnames:
        raise PlateError(meta.source, "orientation_sets need the images' epochs (column t_s)")
    k = sets.set_index(np.asarray(stars["t_s"], float)[det], meta.orientation_sets)
    if np.any(k < 0):
        t_bad = float(np.asarray(stars["t_s"], float)[det][np.flatnonzero(k < 0)[0]])
        raise PlateError(meta.source, f"an image at t_s = {t_bad} s lies in none of the orientation_sets")
    if len(np.unique(k[fit.used])) != len(meta.orientation_sets):
        raise PlateError(meta.source, "an orientation set holds no used image")
    res = sets.fit_orientation_sets(obs, k, fit.params, fit.parity, fit.R_cm, used=fit.used, A_fixed=fit.A_fixed,
                                    terms=fit.terms)
    res["intervals_s"] = meta.orientation_sets
    return res


def _epoch_columns(table, meta, solution):
    """t_s, trail, opening in stars.ecsv and the per-trail summary in the solution (issue 12)."""
    from pipeline.trails import epochs

    if "trail" not in table.colnames:  # one trail per catalogue star, -1 unmatched
        table["trail"] = np.where(np.asarray(table["catalog_id"]) >= 0, table["catalog_id"], -1)
    if "opening" not in table.colnames:
        table["opening"] = epochs.opening_index(table["t_s"], meta.shutter_s)
    table["t_s"].unit = "s"
    solution["trails"] = epochs.trail_summary(table)
    if "assignment" in table.colnames:  # a scan: how many dashes got their opening
        st, n = np.unique(np.asarray(table["assignment"]), return_counts=True)
        solution["trails"]["dashes"] = {str(k): int(v) for k, v in zip(st, n)}
    solution["epochs"] = {"tracking": meta.tracking, "reference": "DATE-OBS", "t_s_min": float(np.nanmin(table["t_s"])),
                          "t_s_max": float(np.nanmax(table["t_s"])),
                          "n_openings": int(len(np.unique(np.asarray(table["t_s"])[np.isfinite(table["t_s"])]))),
                          "shutter_s": meta.shutter_s.tolist() if meta.shutter_s is not None else None}


def _provenance(path, cam: Camera, fixed, catalog_path, epoch) -> dict:
    """What the solution was made from (pipeline/provenance.py): versions, checksums, Earth-orientation coverage."""
    from pipeline.catalog import default_catalog_path

    cat = Path(catalog_path) if catalog_path is not None else default_catalog_path()
    return {**provenance.versions(),
            "input_path": str(Path(path).resolve()),
            "inputs": provenance.input_checksums(path),
            "camera_config_sha256": provenance.sha256_json(cam.to_dict()),
            "distortion_sha256": provenance.sha256_json(fixed["A"]) if fixed else None,
            "catalog": cat.name, "catalog_sha256": provenance.sha256_cached(cat),
            "earth_orientation": places.eop_coverage(epoch)}


TIMING_KEYS = ("seconds", "build_seconds")


def split_timings(solution: dict) -> tuple[dict, dict]:
    """(solution without timing fields, {dotted key: seconds}): the run-dependent part goes to run.json."""
    timings = {}

    def strip(d, prefix):
        out = {}
        for k, v in d.items():
            if k in TIMING_KEYS or k.endswith("_seconds"):
                timings[prefix + k] = v
            elif isinstance(v, dict):
                out[k] = strip(v, f"{prefix}{k}.")
            else:
                out[k] = v
        return out

    return strip(solution, ""), timings


def _adjust(obs, ident, cam: Camera, *, degree, fixed, cert):
    """The adjustment the options ask for: (Fit, trial records, the contract's ``selection``).

    A fixed distortion (``--distortion`` or a certificate used as fixed), a
    certificate as a weighted prior (at its own degree), a fixed ``--degree``,
    or Palman's degree selection; a certificate is the starting value otherwise.
    """
    terms = model.normalise_terms(cam.terms)
    start = np.r_[ident.params[:6], np.zeros(2 * len(terms))]
    base = model.Layout(1, terms)
    if fixed is not None:
        fit = adjust.fit_plate(obs, start, ident.parity, cam.R_cm, A_fixed=fixed["A"], terms=terms)
        return fit, [], _fixed_selection("fixed_distortion")
    if cert is not None and cert["use"] == "prior":
        # the prior speaks of the coefficients of its own degree: that degree is fitted
        if degree is not None and degree != cert["degree"]:
            raise PipelineError(f"--degree {degree} differs from the certificate's degree {cert['degree']} "
                                f"used as a prior")
        layout = model.Layout(cert["degree"], terms)
        p0 = adjust.with_degree(start, base, cert["degree"])
        p0[layout.a_slice] = cert["A"]
        prior = (np.arange(layout.a_slice.start, layout.a_slice.stop), cert["A"],
                 np.linalg.inv(np.asarray(cert["A_cov"])))
        fit = adjust.fit_plate(obs, p0, ident.parity, cam.R_cm, terms=terms, prior=prior)
        return fit, [adjust.trial_record(obs, fit)], _fixed_selection("prior")
    if degree is not None:
        layout = model.Layout(degree, terms)
        p0 = adjust.with_degree(start, base, degree)
        if cert is not None:
            p0[layout.a_slice] = adjust.with_degree(np.r_[start[:6], cert["A"]], model.Layout(cert["degree"]),
                                                    degree)[6:]
        fit = adjust.fit_plate(obs, p0, ident.parity, cam.R_cm, terms=terms)
        return fit, [adjust.trial_record(obs, fit)], _fixed_selection("fixed_degree")
    fit, trials, _ = adjust.select_degree(obs, start, ident.parity, cam.R_cm, max_degree=cam.max_degree,
                                          terms=terms, A0=cert["A"] if cert else None)
    return fit, trials, adjust.selection_of(trials, cam.max_degree)


def _systematic_part(solution, obs, fit, A_cov):
    """A fixed distortion is not free of error: its covariance enters the unknowns as a systematic part.

    ``parameters.std`` stays the plate's own (random) part; ``std_systematic``
    is what the error of the applied distortion adds (``adjust.systematic_covariance``),
    ``std_total`` both together; the camera constant and principal point get ``std_total`` too.
    """
    C = adjust.systematic_covariance(obs, fit, A_cov)
    conv = np.array([np.degrees(1.0) if n in model.ANGLE_NAMES else 1.0 for n in fit.names])
    sys_std = np.sqrt(np.diag(C)) * conv
    par = solution["parameters"]
    par["std_systematic"] = sys_std.tolist()
    par["std_total"] = np.hypot(np.asarray(par["std"], float), sys_std).tolist()
    tot = dict(zip(fit.names, par["std_total"]))
    solution["camera_constant_mm"]["std_total"] = tot["c"]
    solution["principal_point_mm"]["std_total_x"], solution["principal_point_mm"]["std_total_y"] = tot["x0"], tot["y0"]
    solution["distortion"]["A_cov"] = [list(map(float, r)) for r in A_cov]
    solution["distortion"]["A_std"] = np.sqrt(np.diag(np.asarray(A_cov, float))).tolist()


def _fixed_selection(how: str) -> dict:
    """``distortion.selection`` where no search ran (the degree or the distortion was given)."""
    return {"stopped_by": how, "negligible_degree": None, "max_degree_reached": False}


def _result_table(stars, det, ident, sub, obs_places, fit, obs) -> Table:
    """Every detection with its identification, axis angle, residuals and flags."""
    n = len(stars)
    t = stars.copy()
    j = ident.cat_index

    def full(values, fill=np.nan, dtype=float):
        a = np.full(n, fill, dtype=dtype)
        a[det] = values
        return a

    t["matched"] = full(True, False, bool)
    t["catalog_id"] = full(sub.id[j], -1, np.int64)
    t["mag"] = full(sub.mag[j])
    t["az_deg"] = full(obs_places.az_deg[j])
    t["alt_deg"] = full(obs_places.alt_deg[j])
    t["tau_deg"] = full(model.axis_angle_deg(obs.e, *fit.params[:2]))
    xc, yc = model.project(fit.params, obs.e, fit.parity, fit.R_cm, fit.A_fixed, fit.terms)
    t["x_calc_mm"], t["y_calc_mm"] = full(xc), full(yc)
    t["vx_um"], t["vy_um"] = full(fit.vx_um), full(fit.vy_um)
    t["wx"], t["wy"] = full(fit.wx), full(fit.wy)
    t["redundancy_x"], t["redundancy_y"] = full(fit.rx), full(fit.ry)
    t["weight_x"] = full(1.0 / obs.sigma_x_um**2)
    t["weight_y"] = full(1.0 / obs.sigma_y_um**2)
    t["used"] = full(fit.used, False, bool)
    t["rejected"] = full(~fit.used, False, bool)
    units = {"x_mm": "mm", "y_mm": "mm", "sigma_x_um": "um", "sigma_y_um": "um", "mag": "mag", "az_deg": "deg",
             "alt_deg": "deg", "tau_deg": "deg", "x_calc_mm": "mm", "y_calc_mm": "mm", "vx_um": "um",
             "vy_um": "um", "weight_x": "1/um2", "weight_y": "1/um2"}
    for col, unit in units.items():
        t[col].unit = unit
    t.meta["description"] = ("every measured star: matched to the catalogue (catalog_id >= 0) or not; "
                             "residuals observed - computed; wx, wy standardised residuals; "
                             "rejected: removed by data snooping")
    return t


def _param_block(fit):
    return {"names": list(fit.names), "values": [fit.value(n) for n in fit.names],
            "std": [fit.stddev(n) for n in fit.names], "units": [model.parameter_unit(n) for n in fit.names]}


def _solution(meta, cam, stars, ident, fit, trials, fixed, obs, seconds) -> dict:
    chi2, dof, p_global = fit.global_test()
    rho = adjust.star_radii_cm(obs, fit)
    t_top, p_top = fit.top_significance()
    corr = fit.correlation()
    if fixed is not None:
        degree, A, A_std = fixed["degree"], list(fixed["A"]), [0.0] * len(fixed["A"])
    else:
        degree, A = fit.layout.degree, [float(a) for a in fit.A]
        A_std = [fit.stddev(n) for n in model.distortion_names(degree)]
    return {
        "plate": meta.plate,
        "camera": cam.name,
        "epoch_utc": meta.epoch.utc.isot,
        "source": meta.source,
        "kind": "image" if meta.pixsize_um else "starlist",
        "n_detected": int(len(stars)),
        "n_matched": int(len(ident.det_index)),
        "n_used": fit.n_used,
        "n_rejected": int((~fit.used).sum()),
        "rms_um": fit.rms_um,
        "sigma0_um": fit.sigma0_um,
        "variance_factor": fit.variance_factor,
        "global_test": {"chi2": chi2, "dof": dof, "p": p_global},
        "camera_constant_mm": {"value": fit.value("c"), "std": fit.stddev("c")},
        "principal_point_mm": {"x": fit.value("x0"), "y": fit.value("y0"),
                               "std_x": fit.stddev("x0"), "std_y": fit.stddev("y0")},
        "axis": {"azimuth_deg": fit.value("azimuth") % 360.0, "altitude_deg": fit.value("altitude"),
                 "swing_deg": fit.value("swing") % 360.0, "parity": int(fit.parity),
                 "std_azimuth_deg": fit.stddev("azimuth"), "std_altitude_deg": fit.stddev("altitude"),
                 "std_swing_deg": fit.stddev("swing")},
        "distortion": {
            "R_cm": cam.R_cm, "degree": degree, "A": A, "A_std": A_std,
            "a": [float(a) for a in model.expanded_coefficients(cam.R_cm, A)],
            "fixed": fixed is not None, "fixed_source": fixed["source"] if fixed else None,
            "top_t": t_top, "top_p": p_top,
            "degree_significant": adjust.significant_degree(trials),
            "rho_max_cm": float(rho.max()),
            "rho_min_cm": float(rho.min()),
            "trials": trials,
        },
        "parameters": _param_block(fit),
        "plate_terms": list(fit.terms),
        "correlation": {"names": list(fit.names), "matrix": np.nan_to_num(corr).tolist()},
        "weakest": fit.weakest(),
        "classical_comparison": classical.compare_forms(obs, fit),
        "identification": ident.to_dict(),
        "adjustment": {"iterations": fit.n_iter, "converged": fit.converged, "k_crit": adjust.K_CRIT,
                       "snooping_rounds": fit.snooping_rounds, "linearisation_um": fit.linearisation_um,
                       "sigma_ref_um": fit.sigma_ref_um},
        "metadata": meta.to_dict(),
        "camera_config": cam.to_dict(),
        "seconds": round(seconds, 3),
    }


def reduction_dir(out_dir, source) -> ReductionDir:
    """The reduction folder of a plate file in ``out_dir``."""
    return ReductionDir(out_dir, plate_stem(source))


def write_reduction(red: Reduction, out_dir) -> Path:
    """Write the reduction folder OUT/<plate>/ (pipeline/paths.py), all or nothing.

    Refuses (PipelineError) a folder the pipeline did not make and one that
    holds the input; solution.json is a function of the inputs alone, the
    run's timings and host go to run.json.
    """
    import platform
    import socket

    from pipeline.report import plate_report

    d = reduction_dir(out_dir, red.solution["source"])
    red.solution["status"] = solution_status(red.solution)  # again: a later stage may have added warnings
    solution, timings = split_timings(red.solution)
    run = {"host": socket.gethostname(), "python": platform.python_version(),
           "written_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "timings_s": timings}
    with d.writing(run, inputs=[red.solution["source"]]) as tmp:
        (tmp / d.solution.name).write_text(dump_json(solution))
        red.stars.write(tmp / d.stars.name, format="ascii.ecsv", overwrite=True)
        (tmp / d.report.name).write_text(plate_report(red))
        for name, data in red.files.items():
            (tmp / name).write_bytes(data if isinstance(data, bytes) else data.encode())
    return d.root


# --------------------------------------------------------------------------------------------
# the command
# --------------------------------------------------------------------------------------------

def summary_line(folder, solution: dict) -> str:
    """The one line ``reduce`` prints per plate; a suspect solution says so, with its reasons."""
    s = solution
    top = " (max_degree reached)" if (s["distortion"].get("selection") or {}).get("max_degree_reached") else ""
    line = (f"{folder}: {s['n_used']} stars, rms {s['rms_um']:.2f} um, degree {s['distortion']['degree']}{top}, "
            f"c = {s['camera_constant_mm']['value']:.4f} +- {s['camera_constant_mm']['std']:.4f} mm")
    st = s.get("status") or {}
    if st.get("value") == "suspect":
        line += " -- SUSPECT: " + "; ".join(st.get("reasons", []))
    return line


def add_parser(subparsers):
    r = subparsers.add_parser("reduce", help="reduce plates: identification, orientation, distortion")
    r.add_argument("plates", nargs="+", metavar="PLATE", help="FITS/TIFF scans or CSV/ECSV star lists")
    r.add_argument("--camera", help="camera config (name in configs/cameras/ or path); default: TELESCOP")
    r.add_argument("--degree", type=int, help="fix the odd distortion degree instead of selecting it")
    r.add_argument("--distortion", help="distortion.yaml of a series: applied as a fixed correction")
    r.add_argument("--catalog", help="catalogue .npz (default catalogs/data/hip2.npz)")
    r.add_argument("--out", required=True, help="output folder: one sub-folder per plate")
    wcs.add_reduce_options(r)
    from pipeline.batch import add_db_option
    add_db_option(r)
    r.set_defaults(func=run)
    return r


def run(args) -> int:
    """``reduce PLATE... --out DIR``: every plate reduced on its own; 1 if any failed, each failure one line."""
    import sys
    import traceback

    failed = 0
    seen = {}
    for plate in args.plates:
        stem = plate_stem(plate)
        try:
            if stem in seen:
                raise PlateError(plate, f"same name as {seen[stem]}: both would be reduced into "
                                        f"{reduction_dir(args.out, plate).root}; rename one or reduce them "
                                        f"into different --out folders")
            seen[stem] = plate
            reduction_dir(args.out, plate).check_replaceable([plate])  # before the work, not after it
            red = reduce_plate(plate, camera=args.camera, degree=args.degree, distortion=args.distortion,
                               catalog_path=args.catalog, **wcs.reduce_options(args))
            folder = write_reduction(red, args.out)
            if getattr(args, "db", None) is not None:  # results database (pipeline/db)
                from pipeline.db import ingest_reduction, resolve_url
                ingest_reduction(resolve_url(args.db, default_dir=args.out), folder)
            print(summary_line(folder, red.solution))
        except PipelineError as exc:
            failed += 1
            msg = str(exc)
            print(msg if msg.startswith(str(plate)) else f"{plate}: {msg}", file=sys.stderr)
        except Exception as exc:  # one bad plate never stops the batch
            failed += 1
            print(f"{plate}: internal error: {type(exc).__name__}: {exc}", file=sys.stderr)
            if getattr(args, "debug", False):
                traceback.print_exc()
    return 1 if failed else 0
