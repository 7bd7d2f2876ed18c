"""Plate pre-analysis: predicted standard errors of a plate's unknowns from its design alone.

A plate design names a camera, an axis (azimuth, altitude, swing, parity), an
epoch and site (for the catalogue cut) or a star list, the distortion degree,
the measuring precision and the star selection (magnitude limit, usable
radius, completeness). The stars predicted on the plate are projected with
:func:`pipeline.model.project` at the design's nominal parameters; the error
equations are the very Jacobian of the adjustment
(:func:`pipeline.model.jacobian`) with the adjustment's weights
``p = 1/sigma^2``; the generic engine :func:`pipeline.design.core.cofactors`
gives the cofactor matrix, its rank and the unknowns the design cannot fix.
The predicted covariance ``Q = (J'PJ)^-1`` is what :func:`pipeline.adjust.fit_plate`
reports divided by its variance factor (docs/design-plate.md).

Units of the results: orientation angles in the design's ``angle_unit``
(default arcsec; azimuth as an angle of azimuth, not on the sky), ``c``,
``x0``, ``y0`` in ``length_unit`` (default um), ``A1, A3, ...`` in their own
units (um/cm^3, um/cm^5, ...).
"""
from __future__ import annotations

import csv
import datetime
import io
import math
import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline import model
from pipeline.config import REPO, load_camera
from pipeline.design import core
from pipeline.design.schema import REQUIRED, check_keys as _keys, fill_keys, number as _num, undetermined_markdown
from pipeline.errors import ConfigError

#: The adjustment refuses normal equations (column-scaled) whose condition exceeds 1e14
#: (adjust._normal_solve); the rank test on the scaled design's singular values at
#: sqrt(1e-14) = 1e-7 declares exactly those designs deficient.
PLATE_RANK_RTOL = 1.0e-7
#: Cone beyond the plate corner, degrees: refraction and distortion move stars by far less.
CONE_MARGIN_DEG = 1.0
SWEEP_KEYS = ("mag_limit", "usable_radius_mm", "sigma_um")
VARIANT_KEYS = {"name", "description", "mag_limit", "usable_radius_mm", "sigma_um", "completeness"}
SIGMA_LAW_KEYS = {"ref_um", "ref_mag", "slope_um_per_mag", "min_um"}
LENGTH_UNITS = {"mm": 1.0, "um": 1.0e3}

# key: (accepted types, default or REQUIRED, meaning)
PLATE_DESIGN_KEYS = {
    "kind": ((str,), REQUIRED, "'plate'"),
    "name": ((str,), REQUIRED, "design identifier"),
    "description": ((str,), "", "free text"),
    "camera": ((str,), REQUIRED, "camera config: name in configs/cameras/ or a path"),
    "catalog": ((str,), None, "catalogue .npz (default catalogs/data/hip2.npz)"),
    "stars": ((str,), None, "star list (CSV/ECSV, x_mm, y_mm [, mag, sigma_x_um, sigma_y_um]) "
                            "instead of the catalogue cut"),
    "epoch": ((str, datetime.date), None, "mid-exposure, ISO 8601 UTC (catalogue cut)"),
    "site": ((dict,), None, "{lat_deg, lon_deg, height_m} (catalogue cut)"),
    "weather": ((dict,), {}, "{pressure_hpa, temperature_c, humidity_pct}; plate-io.md defaults"),
    "axis": ((dict,), REQUIRED, "{azimuth_deg, altitude_deg, swing_deg}"),
    "parity": ((int,), 1, "+1 or -1"),
    "degree": ((int,), REQUIRED, "odd distortion degree of the adjustment"),
    "nominal": ((dict,), {}, "{c_mm, x0_mm, y0_mm, A}: the point of linearisation (camera c, 0, 0, no A)"),
    "sigma_um": ((float, dict), None, "std of a measured coordinate, um, or {ref_um, ref_mag, "
                                      "slope_um_per_mag, min_um}; default the star list's columns or "
                                      "the camera's position_sigma_um"),
    "mag_limit": ((float,), None, "faintest stars used (default the camera's)"),
    "usable_radius_mm": ((float,), None, "stars farther than this from the plate centre are not used"),
    "completeness": ((float,), 1.0, "fraction of the predicted stars measured (expected normal matrix)"),
    "angle_unit": ((str,), "arcsec", "unit of the orientation angles: rad, mrad, arcsec, cc"),
    "length_unit": ((str,), "um", "unit of c, x0, y0: mm or um"),
    "rank_rtol": ((float,), PLATE_RANK_RTOL, "relative singular-value threshold of the rank test"),
    "variants": ((list,), [], "named designs differing in mag_limit, usable_radius_mm, sigma_um, completeness"),
    "sweeps": ((dict,), {}, "{mag_limit: [...], usable_radius_mm: [...], sigma_um: [...]}"),
}


# --------------------------------------------------------------------------------------------
# Mathematics: pure functions
# --------------------------------------------------------------------------------------------

def sigma_law_um(mag, law: dict) -> np.ndarray:
    """Std of a measured coordinate by magnitude, um: ``max(ref_um + slope (mag - ref_mag), min_um)``.

    Parameters
    ----------
    mag : array_like
        Magnitudes.
    law : dict
        ``ref_um`` (um at ``ref_mag``), ``ref_mag``, ``slope_um_per_mag``, ``min_um``
        (the same form as the simulator's star-list noise; its floor is ``ref_um / 4``).
    """
    mag = np.asarray(mag, dtype=float)
    return np.maximum(law["ref_um"] + law["slope_um_per_mag"] * (mag - law["ref_mag"]), law["min_um"])


def directions_from_plate(x_mm, y_mm, params, parity: int, R_cm: float) -> np.ndarray:
    """Observed directions (N, 3, east-north-up) whose images fall at measured (x, y) mm.

    The inverse of :func:`pipeline.model.project` at ``params``: undo the
    principal point, parity and distortion, then ``e ~ xi u' + eta v' + c w``.
    """
    xi, eta = model.invert_to_ideal(np.asarray(x_mm, float), np.asarray(y_mm, float), params, parity, R_cm)
    up, vp, w = model.camera_frame(*params[:3])
    e = xi[:, None] * up + eta[:, None] * vp + params[3] * w
    return e / np.linalg.norm(e, axis=1, keepdims=True)


def on_plate(x_mm, y_mm, plate_size_mm, usable_radius_mm=None) -> np.ndarray:
    """Images inside the plate (strictly, as the simulator keeps them) and inside the usable radius."""
    x, y = np.asarray(x_mm, float), np.asarray(y_mm, float)
    hx, hy = 0.5 * plate_size_mm[0], 0.5 * plate_size_mm[1]
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(x) & np.isfinite(y) & (np.abs(x) < hx) & (np.abs(y) < hy)
        if usable_radius_mm is not None:
            ok &= np.hypot(x, y) <= usable_radius_mm
    return ok


def design_matrix(e, sigma_x_um, sigma_y_um, params, parity: int, R_cm: float):
    """Error equations and weights of a plate: the adjustment's Jacobian and ``p = 1/sigma^2``.

    Returns
    -------
    J : ndarray (2N, P)
        ``[dx/dparams; dy/dparams]``, mm per internal unit (``model.jacobian``).
    p : ndarray (2N,)
        Weights, 1/mm^2.
    """
    Jx, Jy = model.jacobian(np.asarray(params, float), np.asarray(e, float), parity, R_cm)
    sx, sy = np.asarray(sigma_x_um, float) / 1e3, np.asarray(sigma_y_um, float) / 1e3
    return np.vstack([Jx, Jy]), np.r_[1.0 / sx**2, 1.0 / sy**2]


def square_root_design(J, p) -> np.ndarray:
    """A square root ``R`` of ``N = J' P J`` (``R'R = N``), at most P x P, by a column-scaled QR.

    The engine's rank test uses the singular values and right singular vectors
    of the weighted, column-scaled design; those of ``R`` are the same (``P^(1/2) J
    = Q R`` with orthonormal ``Q``), at the cost of P x P instead of 2N x 2N.
    """
    Jw = np.sqrt(np.asarray(p, float))[:, None] * np.asarray(J, float)
    m, n = Jw.shape
    if m <= n:
        return Jw
    d = np.linalg.norm(Jw, axis=0)
    d[d == 0] = 1.0
    return np.linalg.qr(Jw / d, mode="r") * d


def predict(e, sigma_x_um, sigma_y_um, params, parity: int, R_cm: float, *, weight_factor: float = 1.0,
            rtol: float = PLATE_RANK_RTOL):
    """Cofactors of a plate's unknowns from its design: ``Q = (J'PJ)^-1`` in internal units.

    Parameters
    ----------
    e : array (N, 3)
        Observed directions of the stars (east-north-up).
    sigma_x_um, sigma_y_um : array (N,)
        A-priori std of each measured coordinate, um.
    params : array
        Nominal parameter vector of ``model.Layout`` (internal units; its length fixes the degree).
    parity : int
    R_cm : float
        Distortion zero radius of the camera, cm.
    weight_factor : float
        Multiplies every weight (the completeness: the expected normal matrix of
        a random fraction of the stars).
    rtol : float
        Rank threshold (default: the adjustment's own singularity limit).

    Returns
    -------
    core.Cofactors
        With ``m0 = 1``: ``sqrt(Q_nn)`` is the predicted std in internal units
        (rad, mm, A units); ``n_equations`` is that of the square root, see
        :func:`square_root_design`.
    """
    names = model.Layout(degree=2 * (len(params) - 6) + 1).names
    J, p = design_matrix(e, sigma_x_um, sigma_y_um, params, parity, R_cm)
    Rf = square_root_design(J, p * float(weight_factor))
    return core.cofactors(Rf, np.ones(Rf.shape[0]), names, rtol=rtol)


def correlations_with(cof, name: str, others) -> dict:
    """Correlation coefficients of ``name`` with each of ``others``; None where undetermined."""
    out = {}
    for o in others:
        if name in cof.undetermined or o in cof.undetermined:
            out[o] = None
            continue
        i, j = cof.names.index(name), cof.names.index(o)
        out[o] = float(cof.Q[i, j] / math.sqrt(cof.Q[i, i] * cof.Q[j, j]))
    return out


# --------------------------------------------------------------------------------------------
# The stars of a design
# --------------------------------------------------------------------------------------------

@dataclass
class DesignStars:
    """The stars predicted on a plate (before the magnitude / radius selection of a variant).

    Attributes
    ----------
    e : ndarray (N, 3)
        Observed directions, east-north-up.
    x_mm, y_mm : ndarray
        Plate coordinates at the nominal parameters (catalogue) or as listed (star list).
    mag : ndarray
        Magnitudes (NaN where the star list gives none).
    sigma_x_um, sigma_y_um : ndarray or None
        Per-star sigmas of a star list, if it has them.
    id : ndarray
        Catalogue ids or list ids.
    source : str
        'catalogue PATH' or 'star list PATH'.
    """

    e: np.ndarray
    x_mm: np.ndarray
    y_mm: np.ndarray
    mag: np.ndarray
    sigma_x_um: np.ndarray | None
    sigma_y_um: np.ndarray | None
    id: np.ndarray
    source: str

    def __len__(self):
        return len(self.x_mm)


def catalogue_stars(cfg: dict, camera, params, mag_max: float) -> DesignStars:
    """Catalogue stars to ``mag_max`` on the plate: cone, observed places, projection at ``params``."""
    from astropy.time import Time

    from pipeline import places
    from pipeline.catalog import default_catalog_path, field_stars, open_catalog
    from pipeline.reduce import MIN_ALTITUDE_DEG

    site, weather, epoch = cfg["_site"], cfg["_weather"], Time(cfg["epoch"], scale="utc")
    ax = cfg["axis"]
    ra0, dec0 = places.observed_to_icrs(ax["azimuth_deg"], ax["altitude_deg"], epoch, site, weather)
    half_diag = 0.5 * math.hypot(*camera.plate_size_mm)
    radius = math.degrees(math.atan2(half_diag, params[3])) + CONE_MARGIN_DEG
    path = cfg["catalog"] or default_catalog_path()
    _, index = open_catalog(path)
    sub = field_stars(index, float(np.squeeze(ra0)), float(np.squeeze(dec0)), radius,
                      dataclasses.replace(camera, mag_limit=mag_max), epoch_jyear=epoch.jyear)
    obs = places.observed_places(sub, epoch, site, weather)
    front = obs.enu @ model.camera_frame(*params[:3])[2] > 0
    x, y = model.project(params, obs.enu, cfg["parity"], camera.R_cm)
    # stars below MIN_ALTITUDE_DEG are not used by the reduction
    keep = front & (obs.alt_deg >= MIN_ALTITUDE_DEG) & on_plate(x, y, camera.plate_size_mm)
    idx = np.flatnonzero(keep)
    idx = idx[np.argsort(obs.mag[idx], kind="stable")]
    return DesignStars(e=obs.enu[idx], x_mm=x[idx], y_mm=y[idx], mag=np.asarray(obs.mag, float)[idx],
                       sigma_x_um=None, sigma_y_um=None, id=np.asarray(obs.id)[idx],
                       source=f"catalogue {path}")


def starlist_stars(cfg: dict, camera, params) -> DesignStars:
    """The stars of a star list (plate frame, mm), their directions by inverting the model at ``params``."""
    from astropy.table import Table

    from pipeline.io import validate_star_list

    path = Path(cfg["stars"])
    if not path.is_file():
        raise ConfigError(cfg["source"], f"star list {path} not found")
    try:
        t = Table.read(path, format="ascii.ecsv" if path.suffix.lower() == ".ecsv" else "ascii.csv")
    except Exception as exc:
        raise ConfigError(path, f"cannot read star list ({str(exc).splitlines()[0]})") from None
    t = validate_star_list(t, path)
    x, y = np.asarray(t["x_mm"], float), np.asarray(t["y_mm"], float)
    inside = on_plate(x, y, camera.plate_size_mm)
    mag = np.asarray(t["mag"], float) if "mag" in t.colnames else np.full(len(t), np.nan)
    has_sigma = "sigma_x_um" in t.colnames and "sigma_y_um" in t.colnames
    ids = np.asarray(t["id"]) if "id" in t.colnames else np.arange(1, len(t) + 1)
    e = directions_from_plate(x[inside], y[inside], params, cfg["parity"], camera.R_cm)
    return DesignStars(e=e, x_mm=x[inside], y_mm=y[inside], mag=mag[inside],
                       sigma_x_um=np.asarray(t["sigma_x_um"], float)[inside] if has_sigma else None,
                       sigma_y_um=np.asarray(t["sigma_y_um"], float)[inside] if has_sigma else None,
                       id=ids[inside], source=f"star list {path}")


def base_sigmas_um(stars: DesignStars, cfg: dict) -> tuple[np.ndarray, np.ndarray, float, str]:
    """Per-star sigmas of the design and its reference sigma (that a sigma sweep value replaces).

    Returns
    -------
    sigma_x_um, sigma_y_um : ndarray
    sigma_ref_um : float
        The constant sigma, the law's ``ref_um`` or the median of the list's sigmas.
    how : str
    """
    s = cfg["sigma_um"]
    n = len(stars)
    if isinstance(s, dict):
        sig = sigma_law_um(stars.mag, s)
        return sig, sig.copy(), float(s["ref_um"]), (
            f"max({s['ref_um']:g} + {s['slope_um_per_mag']:g} (mag - {s['ref_mag']:g}), {s['min_um']:g}) um")
    if s is not None:
        return np.full(n, s), np.full(n, s), float(s), f"{s:g} um per coordinate"
    if stars.sigma_x_um is not None:
        ref = float(np.median(np.r_[stars.sigma_x_um, stars.sigma_y_um])) if n else 1.0
        return stars.sigma_x_um, stars.sigma_y_um, ref, "the star list's sigma_x_um, sigma_y_um"
    v = cfg["_camera"].position_sigma_um
    return np.full(n, v), np.full(n, v), float(v), f"{v:g} um per coordinate (camera position_sigma_um)"


# --------------------------------------------------------------------------------------------
# Config
# --------------------------------------------------------------------------------------------

def _resolve(base: Path | None, spec: str) -> str:
    """A relative path against the config's folder, then the repository."""
    p = Path(spec)
    if p.is_absolute():
        return str(p)
    for b in ([base] if base else []) + [REPO]:
        if (b / p).exists():
            return str((b / p).resolve())
    return str(p)


def _sigma(src, where, v):
    if isinstance(v, dict):
        _keys(src, where, v, SIGMA_LAW_KEYS, required=("ref_um",))
        law = {"ref_um": _num(src, f"{where}.ref_um", v["ref_um"], 0.0, open_lo=True),
               "ref_mag": _num(src, f"{where}.ref_mag", v.get("ref_mag", 6.0)),
               "slope_um_per_mag": _num(src, f"{where}.slope_um_per_mag", v.get("slope_um_per_mag", 0.0))}
        law["min_um"] = _num(src, f"{where}.min_um", v.get("min_um", law["ref_um"] / 4.0), 0.0, open_lo=True)
        return law
    return _num(src, where, v, 0.0, open_lo=True)


def validate_plate_design(data: dict, source: str = "<dict>") -> dict:
    """Check a plate design mapping, fill in the defaults, load the camera; returns a new dict.

    Raises
    ------
    ConfigError
        Unknown or ill-typed keys, an even degree, a missing epoch/site for a
        catalogue cut, a sweep over an unknown quantity, ...
    """
    src = str(source)
    base = Path(src).resolve().parent if Path(src).is_file() else None
    _keys(src, "plate design", data, PLATE_DESIGN_KEYS)
    cfg = fill_keys(src, data, PLATE_DESIGN_KEYS)
    if cfg["kind"] != "plate":
        raise ConfigError(src, f"kind must be 'plate' here, got {cfg['kind']!r}")
    try:
        camera = load_camera(_resolve(base, cfg["camera"]) if Path(cfg["camera"]).suffix else cfg["camera"])
    except ConfigError as exc:
        raise ConfigError(src, f"camera: {exc}") from None
    cfg["_camera"] = camera
    if cfg["degree"] < 1 or cfg["degree"] % 2 == 0:
        raise ConfigError(src, f"degree must be odd and >= 1, got {cfg['degree']}")
    if cfg["parity"] not in (1, -1):
        raise ConfigError(src, f"parity must be 1 or -1, got {cfg['parity']}")

    _keys(src, "axis", cfg["axis"], {"azimuth_deg", "altitude_deg", "swing_deg"},
          required=("azimuth_deg", "altitude_deg"))
    cfg["axis"] = {"azimuth_deg": _num(src, "axis.azimuth_deg", cfg["axis"]["azimuth_deg"]),
                   "altitude_deg": _num(src, "axis.altitude_deg", cfg["axis"]["altitude_deg"], 0.0, 90.0,
                                        open_lo=True),
                   "swing_deg": _num(src, "axis.swing_deg", cfg["axis"].get("swing_deg", 0.0))}
    _keys(src, "nominal", cfg["nominal"], {"c_mm", "x0_mm", "y0_mm", "A"})
    nom = cfg["nominal"]
    A = nom.get("A") or []
    if not isinstance(A, list) or len(A) > (cfg["degree"] - 1) // 2:
        raise ConfigError(src, f"nominal.A must be a list of at most {(cfg['degree'] - 1) // 2} numbers")
    A = [_num(src, "nominal.A", a) for a in A]
    cfg["nominal"] = {"c_mm": _num(src, "nominal.c_mm", nom.get("c_mm", camera.c_mm), 0.0, open_lo=True),
                      "x0_mm": _num(src, "nominal.x0_mm", nom.get("x0_mm", 0.0)),
                      "y0_mm": _num(src, "nominal.y0_mm", nom.get("y0_mm", 0.0)),
                      "A": A + [0.0] * ((cfg["degree"] - 1) // 2 - len(A))}

    if cfg["sigma_um"] is not None:
        cfg["sigma_um"] = _sigma(src, "sigma_um", cfg["sigma_um"])
    if cfg["mag_limit"] is None and cfg["stars"] is None:
        cfg["mag_limit"] = camera.mag_limit  # a star list is taken whole unless a limit is given
    if cfg["usable_radius_mm"] is not None:
        _num(src, "usable_radius_mm", cfg["usable_radius_mm"], 0.0, open_lo=True)
    _num(src, "completeness", cfg["completeness"], 0.0, 1.0, open_lo=True)
    if not 0 < cfg["rank_rtol"] < 1:
        raise ConfigError(src, "rank_rtol must be in (0, 1)")
    try:
        core.unit_factor(cfg["angle_unit"], "angle")
    except ValueError as exc:
        raise ConfigError(src, f"angle_unit: {exc}") from None
    if cfg["length_unit"] not in LENGTH_UNITS:
        raise ConfigError(src, f"length_unit must be one of {', '.join(LENGTH_UNITS)}, got {cfg['length_unit']!r}")

    if cfg["stars"] is not None:
        if cfg["catalog"] is not None:
            raise ConfigError(src, "give either 'stars' (a star list) or 'catalog', not both")
        cfg["stars"] = _resolve(base, cfg["stars"])
    else:
        from pipeline import places

        if cfg["epoch"] is None or cfg["site"] is None:
            raise ConfigError(src, "a catalogue cut needs 'epoch' and 'site' (or give a star list as 'stars')")
        ep = cfg["epoch"]
        cfg["epoch"] = ep.isoformat() if isinstance(ep, (datetime.date, datetime.datetime)) else str(ep)
        try:
            from astropy.time import Time
            Time(cfg["epoch"], scale="utc")
        except ValueError:
            raise ConfigError(src, f"epoch {cfg['epoch']!r} is not an ISO 8601 time") from None
        _keys(src, "site", cfg["site"], {"lat_deg", "lon_deg", "height_m"}, required=("lat_deg", "lon_deg"))
        site = {"lat_deg": _num(src, "site.lat_deg", cfg["site"]["lat_deg"], -90.0, 90.0),
                "lon_deg": _num(src, "site.lon_deg", cfg["site"]["lon_deg"]),
                "height_m": _num(src, "site.height_m", cfg["site"].get("height_m", 0.0))}
        cfg["site"] = site
        _keys(src, "weather", cfg["weather"], {"pressure_hpa", "temperature_c", "humidity_pct"})
        w = {k: _num(src, f"weather.{k}", v) for k, v in cfg["weather"].items() if v is not None}
        cfg["_site"] = places.Site(site["lat_deg"], site["lon_deg"], site["height_m"])
        try:
            cfg["_weather"] = places.plate_weather(cfg["_site"], w.get("pressure_hpa"), w.get("temperature_c"),
                                                   w.get("humidity_pct"), camera.wavelength_um)
        except ValueError as exc:
            raise ConfigError(src, f"weather: {exc}") from None
        cfg["weather"] = {"pressure_hpa": cfg["_weather"].pressure_hpa,
                          "temperature_c": cfg["_weather"].temperature_c,
                          "humidity_pct": cfg["_weather"].humidity_pct,
                          "wavelength_um": cfg["_weather"].wavelength_um}
        if cfg["catalog"] is not None:
            cfg["catalog"] = _resolve(base, cfg["catalog"])

    variants = []
    for i, v in enumerate(cfg["variants"]):
        where = f"variants[{i}]"
        _keys(src, where, v, VARIANT_KEYS, required=("name",))
        out = {"name": str(v["name"]), "description": str(v.get("description", ""))}
        if v.get("mag_limit") is not None:
            out["mag_limit"] = _num(src, f"{where}.mag_limit", v["mag_limit"])
        if v.get("usable_radius_mm") is not None:
            out["usable_radius_mm"] = _num(src, f"{where}.usable_radius_mm", v["usable_radius_mm"], 0.0,
                                           open_lo=True)
        if v.get("sigma_um") is not None:
            out["sigma_um"] = _num(src, f"{where}.sigma_um", v["sigma_um"], 0.0, open_lo=True)
        if v.get("completeness") is not None:
            out["completeness"] = _num(src, f"{where}.completeness", v["completeness"], 0.0, 1.0, open_lo=True)
        variants.append(out)
    names = ["base"] + [v["name"] for v in variants]
    if len(set(names)) != len(names):
        raise ConfigError(src, "variant names must be unique and not 'base'")
    cfg["variants"] = variants
    _keys(src, "sweeps", cfg["sweeps"], SWEEP_KEYS)
    sweeps = {}
    for key, values in cfg["sweeps"].items():
        if not isinstance(values, list) or not values:
            raise ConfigError(src, f"sweeps.{key} must be a non-empty list of numbers")
        positive = key != "mag_limit"
        sweeps[key] = [_num(src, f"sweeps.{key}", x, 0.0 if positive else -math.inf, open_lo=positive)
                       for x in values]
    cfg["sweeps"] = sweeps
    cfg["source"] = src
    return cfg


def load_plate_design(path) -> dict:
    """Read and validate a plate design file."""
    from pipeline.config import load_yaml

    return validate_plate_design(load_yaml(path), source=str(path))


# --------------------------------------------------------------------------------------------
# Running a design
# --------------------------------------------------------------------------------------------

def nominal_params(cfg: dict) -> np.ndarray:
    """The design's parameter vector (internal units): axis, swing, nominal c, x0, y0, A."""
    ax, nom = cfg["axis"], cfg["nominal"]
    return model.pack(math.radians(ax["azimuth_deg"]), math.radians(ax["altitude_deg"]),
                      math.radians(ax["swing_deg"]), nom["c_mm"], nom["x0_mm"], nom["y0_mm"], nom["A"])


def design_points(cfg: dict) -> list:
    """The base design, the variants and every sweep point, each a complete set of selection settings."""
    base = {"variant": "base", "sweep": None, "value": None, "mag_limit": cfg["mag_limit"],
            "usable_radius_mm": cfg["usable_radius_mm"], "sigma_um": None, "completeness": cfg["completeness"],
            "description": "the design as configured"}
    pts = [base]
    for v in cfg["variants"]:
        pts.append({**base, "variant": v["name"], "description": v["description"],
                    **{k: v[k] for k in ("mag_limit", "usable_radius_mm", "sigma_um", "completeness") if k in v}})
    for key, values in cfg["sweeps"].items():
        for x in values:
            pts.append({**base, "variant": f"{key}={x:g}", "sweep": key, "value": x, key: x,
                        "description": f"base with {key} = {x:g}"})
    return pts


def _factors(names, angle_unit, length_unit):
    af = core.unit_factor(angle_unit, "angle")
    lf = LENGTH_UNITS[length_unit]
    units, factors = {}, {}
    for nm in names:
        if nm in model.ANGLE_NAMES:
            units[nm], factors[nm] = angle_unit, af
        elif nm in ("c", "x0", "y0"):
            units[nm], factors[nm] = length_unit, lf
        else:
            units[nm], factors[nm] = model.parameter_unit(nm), 1.0
    return units, factors


def evaluate_point(stars: DesignStars, sx_um, sy_um, sigma_ref_um: float, point: dict, cfg: dict,
                   params, factors: dict) -> dict:
    """The predicted standard errors of one variant / sweep point (a record of design.json)."""
    camera = cfg["_camera"]
    sel = on_plate(stars.x_mm, stars.y_mm, camera.plate_size_mm, point["usable_radius_mm"])
    if point["mag_limit"] is not None:
        with np.errstate(invalid="ignore"):
            sel &= stars.mag <= point["mag_limit"]
    ref = sigma_ref_um if point["sigma_um"] is None else point["sigma_um"]
    scale = ref / sigma_ref_um
    cof = predict(stars.e[sel], sx_um[sel] * scale, sy_um[sel] * scale, params, cfg["parity"], camera.R_cm,
                  weight_factor=point["completeness"], rtol=cfg["rank_rtol"])
    std = core.mean_errors(cof, 1.0, factors)
    dnames = model.distortion_names(cfg["degree"])
    n = int(sel.sum())
    xi, eta = model.ideal_coordinates(stars.e[sel], *params[:4])
    rho = np.hypot(xi, eta) / 10.0
    return {
        "variant": point["variant"], "sweep": point["sweep"], "value": point["value"],
        "description": point["description"],
        "mag_limit": point["mag_limit"], "usable_radius_mm": point["usable_radius_mm"],
        "sigma_um": ref, "completeness": point["completeness"],
        "n_stars": n, "n_expected": n * point["completeness"], "equations": 2 * n,
        "rank": cof.rank, "condition": cof.condition if np.isfinite(cof.condition) else None,
        "rho_min_cm": float(rho.min()) if n else None, "rho_max_cm": float(rho.max()) if n else None,
        "std": std,
        "corr_c_A": correlations_with(cof, "c", dnames),
        "undetermined": list(cof.undetermined),
        "reasons": dict(cof.reasons),
    }


def run_plate_design(config) -> dict:
    """Pre-analysis of a plate design: the base, its variants and its sweeps.

    Parameters
    ----------
    config : dict or path
        A validated or raw plate design mapping, or its YAML file.

    Returns
    -------
    dict
        ``kind: 'plate'``, the design's settings, ``unknowns``, ``units`` (per
        unknown), ``reference`` ('base'), ``sweeps`` (quantity -> variant names)
        and ``variants``: one record per point (see :func:`evaluate_point`) with
        ``std`` (None where undetermined) and ``ratio_to_reference``.
    """
    if isinstance(config, dict):
        cfg = config if "_camera" in config else validate_plate_design(config)
    else:
        cfg = load_plate_design(config)
    camera = cfg["_camera"]
    params = nominal_params(cfg)
    names = list(model.Layout(cfg["degree"]).names)
    units, factors = _factors(names, cfg["angle_unit"], cfg["length_unit"])
    points = design_points(cfg)
    if cfg["stars"] is None:
        stars = catalogue_stars(cfg, camera, params, max(p["mag_limit"] for p in points))
    else:
        stars = starlist_stars(cfg, camera, params)
        needs_mag = isinstance(cfg["sigma_um"], dict) or any(p["mag_limit"] is not None for p in points)
        if needs_mag and not np.all(np.isfinite(stars.mag)):
            raise ConfigError(cfg["source"], f"the star list {cfg['stars']} needs a 'mag' column for a "
                                             f"magnitude limit or a magnitude law of sigma")
    sx, sy, sref, how = base_sigmas_um(stars, cfg)
    records = [evaluate_point(stars, sx, sy, sref, p, cfg, params, factors) for p in points]
    ref = records[0]
    for r in records:
        r["ratio_to_reference"] = core.ratios(r["std"], ref["std"])
    ax = cfg["axis"]
    return {
        "kind": "plate",
        "design": cfg["name"],
        "description": cfg["description"],
        "camera": camera.name,
        "plate_size_mm": list(camera.plate_size_mm),
        "R_cm": camera.R_cm,
        "stars_from": stars.source,
        "epoch_utc": cfg["epoch"] if cfg["stars"] is None else None,
        "site": cfg["site"] if cfg["stars"] is None else None,
        "weather": cfg["weather"] if cfg["stars"] is None else None,
        "axis": {"azimuth_deg": ax["azimuth_deg"], "altitude_deg": ax["altitude_deg"],
                 "swing_deg": ax["swing_deg"], "parity": cfg["parity"]},
        "degree": cfg["degree"],
        "nominal": cfg["nominal"],
        "sigma": how,
        "sigma_ref_um": sref,
        "rank_rtol": cfg["rank_rtol"],
        "unknowns": names,
        "units": units,
        "reference": "base",
        "sweeps": {k: [f"{k}={x:g}" for x in v] for k, v in cfg["sweeps"].items()},
        "variants": records,
    }


# --------------------------------------------------------------------------------------------
# Output
# --------------------------------------------------------------------------------------------

def _fmt(v, digits=4) -> str:
    return "-" if v is None else f"{v:.{digits}g}"


def _opt(v) -> str:
    return "" if v is None else f"{v:g}"


def plate_csv(result: dict) -> str:
    """One row per variant / sweep point; '-' for undetermined unknowns."""
    names, units = result["unknowns"], result["units"]
    dnames = [n for n in names if n.startswith("A")]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["variant", "sweep", "value", "mag_limit", "usable_radius_mm", "sigma_um", "completeness",
                "n_stars", "equations", "rank"] + [f"std_{n}_{units[n].replace('/', '_per_')}" for n in names]
               + [f"corr_c_{a}" for a in dnames] + ["undetermined"])
    for v in result["variants"]:
        w.writerow([v["variant"], v["sweep"] or "", _opt(v["value"]), _opt(v["mag_limit"]),
                    _opt(v["usable_radius_mm"]), repr(v["sigma_um"]), repr(v["completeness"]),
                    v["n_stars"], v["equations"], v["rank"]]
                   + ["-" if v["std"][n] is None else repr(v["std"][n]) for n in names]
                   + ["-" if v["corr_c_A"][a] is None else repr(v["corr_c_A"][a]) for a in dnames]
                   + [";".join(v["undetermined"])])
    return buf.getvalue()


def plate_markdown(result: dict) -> str:
    """Markdown tables: predicted std per variant / sweep point, correlations of c with the A's."""
    names, units = result["unknowns"], result["units"]
    dnames = [n for n in names if n.startswith("A")]
    ax = result["axis"]
    lines = [f"# Plate pre-analysis: {result['design']}", ""]
    if result.get("description"):
        lines += [result["description"], ""]
    where = (f"epoch {result['epoch_utc']} UTC, site {result['site']['lat_deg']:g}, "
             f"{result['site']['lon_deg']:g}, {result['site']['height_m']:g} m; "
             if result.get("epoch_utc") else "")
    lines += [f"Camera {result['camera']} (plate {result['plate_size_mm'][0]:g} x {result['plate_size_mm'][1]:g} mm, "
              f"R = {result['R_cm']:g} cm), degree {result['degree']}; axis A0 = {ax['azimuth_deg']:g} deg, "
              f"h0 = {ax['altitude_deg']:g} deg, swing {ax['swing_deg']:g} deg, parity {ax['parity']:+d}; "
              f"{where}stars from the {result['stars_from']}; sigma: {result['sigma']}.", "",
              "Predicted standard errors (a priori, from the design alone); azimuth as an angle of "
              "azimuth (on the sky times cos h0). '-': not determined by the design.", "",
              "## Standard errors", ""]
    head = ["variant", "mag lim", "r use [mm]", "sigma [um]", "stars"] + [f"{n} [{units[n]}]" for n in names]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for v in result["variants"]:
        lines.append("| " + " | ".join([v["variant"], _opt(v["mag_limit"]) or "none",
                                        _opt(v["usable_radius_mm"]) or "all",
                                        f"{v['sigma_um']:g}", f"{v['n_stars']}"]
                                       + [_fmt(v["std"][n], 3) for n in names]) + " |")
    if dnames:
        lines += ["", "## Correlation of c with the distortion coefficients", "",
                  "| variant | " + " | ".join(f"c-{a}" for a in dnames) + " |", "|" + "---|" * (1 + len(dnames))]
        for v in result["variants"]:
            lines.append(f"| {v['variant']} | " + " | ".join(_fmt(v["corr_c_A"][a], 3) for a in dnames) + " |")
    lines += undetermined_markdown(result)
    lines.append("")
    return "\n".join(lines)


def _groups(result: dict) -> list:
    """(title, x label, x values or None for categorical, records) per sweep; variants if no sweeps."""
    by_name = {v["variant"]: v for v in result["variants"]}
    groups = []
    labels = {"mag_limit": "magnitude limit", "usable_radius_mm": "usable radius [mm]",
              "sigma_um": "sigma [um]"}
    for key, vnames in result["sweeps"].items():
        recs = sorted((by_name[n] for n in vnames), key=lambda r: r["value"])
        groups.append((f"sweep: {key}", labels[key], [r["value"] for r in recs], recs))
    if not groups:
        recs = [v for v in result["variants"] if v["sweep"] is None]
        groups.append(("variants", "variant", None, recs))
    return groups


def plate_plot(result: dict, path) -> Path:
    """design.png: per sweep, the predicted std of the angles, of c/x0/y0 and (relative) of the A's."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import LogFormatter

    names, units = result["unknowns"], result["units"]
    angles = [n for n in names if n in model.ANGLE_NAMES]
    lengths = [n for n in names if n in ("c", "x0", "y0")]
    dnames = [n for n in names if n.startswith("A")]
    rows = [("angles", angles, lambda n: f"std [{units[n]}]"),
            ("c, x0, y0", lengths, lambda n: f"std [{units[n]}]")]
    if dnames:
        rows.append(("A (std / base std)", dnames, None))
    groups = _groups(result)
    fig, axes = plt.subplots(len(rows) + 1, len(groups), figsize=(4.2 * len(groups), 2.6 * (len(rows) + 1)),
                             squeeze=False, sharex="col")
    base = result["variants"][0]
    for j, (title, xlabel, xs, recs) in enumerate(groups):
        x = np.arange(len(recs)) if xs is None else np.asarray(xs, float)
        for i, (rtitle, nms, ylab) in enumerate(rows):
            ax = axes[i, j]
            for n in nms:
                y = np.array([np.nan if r["std"][n] is None else r["std"][n] for r in recs], float)
                if ylab is None:
                    b = base["std"][n]
                    y = y / b if b else np.full_like(y, np.nan)
                ax.plot(x, y, "o-", ms=3, label=n)
            ax.set_yscale("log")
            # plain labels: mathtext powers of ten cost seconds per figure
            ax.yaxis.set_major_formatter(LogFormatter())
            ax.yaxis.set_minor_formatter(LogFormatter(labelOnlyBase=False, minor_thresholds=(1.5, 0.5)))
            ax.tick_params(axis="y", which="minor", labelsize=7)
            ax.set_ylabel(f"std [{units[nms[0]]}]" if ylab else "std / base")
            ax.set_title(f"{title}: {rtitle}", fontsize=9)
            ax.legend(fontsize=7)
            ax.grid(alpha=0.3, which="both")
        ax = axes[-1, j]
        ax.plot(x, [r["n_stars"] for r in recs], "ks-", ms=3)
        ax.set_ylabel("stars")
        ax.set_xlabel(xlabel)
        ax.grid(alpha=0.3)
        if xs is None:
            ax.set_xticks(x, [r["variant"] for r in recs], rotation=30, fontsize=7)
    fig.suptitle(f"plate pre-analysis {result['design']}: degree {result['degree']}", fontsize=10)
    fig.subplots_adjust(left=0.9 / fig.get_figwidth(), right=0.98, bottom=0.08, top=0.93,
                        wspace=0.35, hspace=0.35)
    path = Path(path)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def write_plate_design(result: dict, out_dir) -> list:
    """Write design.json, design.csv, design.md and design.png into ``out_dir``.

    Returns
    -------
    list of Path
    """
    from pipeline.files import dump_json, write_atomic, write_file

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = [write_atomic(out / "design.json", dump_json(result)),
             write_atomic(out / "design.csv", plate_csv(result)),
             write_atomic(out / "design.md", plate_markdown(result))]
    paths.append(write_file(out / "design.png", lambda tmp: plate_plot(result, tmp)))
    return paths


__all__ = ["sigma_law_um", "directions_from_plate", "on_plate", "design_matrix", "square_root_design",
           "predict", "correlations_with", "DesignStars", "catalogue_stars", "starlist_stars",
           "validate_plate_design", "load_plate_design", "run_plate_design", "plate_csv", "plate_markdown",
           "plate_plot", "write_plate_design"]
