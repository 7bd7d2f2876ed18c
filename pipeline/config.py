"""Camera configs (configs/cameras/NAME.yaml): loaded, validated, defaults documented.

An unknown key is an error, never silently ignored (plate-io.md).
"""
from __future__ import annotations

from dataclasses import dataclass, field, asdict
from pathlib import Path

import yaml

from pipeline import schema
from pipeline.errors import ConfigError

REPO = Path(__file__).resolve().parent.parent
CAMERA_DIR = REPO / "configs" / "cameras"
# built by ``catalog build``; here, not in pipeline.catalog, so that naming it (provenance, batch) loads no catalogue code
DEFAULT_CATALOG = REPO / "catalogs" / "data" / "hip2.npz"

# key: (type, default or REQUIRED, meaning), checked by pipeline/schema.py
REQUIRED = schema.REQUIRED
CAMERA_KEYS = {
    "name": (str, REQUIRED, "camera identifier, matches the plate's TELESCOP"),
    "c_mm": (float, REQUIRED, "nominal camera constant, mm"),
    "plate_size_mm": (list, REQUIRED, "plate size [x, y], mm"),
    "R_cm": (float, REQUIRED, "zero radius of the decorrelated distortion, cm (fixed for the camera)"),
    "max_degree": (int, 9, "highest odd degree of the distortion polynomial tried"),
    "wavelength_um": (float, 0.45, "effective wavelength for refraction, um (blue emulsion)"),
    "mag_limit": (float, None, "faintest catalogue stars used, in the emulsion's magnitude (see emulsion), mag; "
                               "optional: without it blind identification finds the depth (docs/identify.md), "
                               "and with it the value is a hint tried first"),
    "emulsion": (dict, None, "colour transformation m = Hp + colour_coeff (B-V) + zero_mag; stars without B-V "
                             "get bv_default; default a blue emulsion (0.8, -0.11, 0.6)"),
    "polarity": (str, "auto", "star images dark on bright ('negative'), bright on dark ('positive') or 'auto'"),
    "position_sigma_um": (float, None, "a-priori std of a measured coordinate when the star list gives none, um; "
                                       "without it such a list carries no a-priori error: its unit-weight error "
                                       "is estimated, not tested (plate-io.md)"),
    "axis_uncertainty_deg": (float, 3.0, "how far the approximate axis may be off, degrees"),
    "terms": (dict, None, "extra plate terms, off unless switched on"),
    "certificate": (dict, None, "laboratory certificate: r_mm, dr_um lists, use start|prior|fixed, sigma_um, degree"),
    "error_model": (dict, None, "centroid error model of a scan, pooled over a series: {s_floor_um, k} in "
                                "sigma^2 = s_floor^2 + k^2 sigma_formal^2; default estimated per plate "
                                "(docs/errormodel.md)"),
}
# The weight unit of a star list that carries no a-priori error (no sigma columns, no position_sigma_um): any
# value gives the same solution, the variance factor takes it up; 2 um keeps sigma0 readable against it.
NOMINAL_SIGMA_UM = 2.0
EMULSION_KEYS = {"colour_coeff": 0.8, "zero_mag": -0.11, "bv_default": 0.6}
TERM_KEYS = {
    "decentering": False,
    "affinity": False,
    "symmetry_point": False,
}


@dataclass(frozen=True)
class Camera:
    name: str
    c_mm: float | None             # None only where loaded with c_mm_optional, until a plate supplies it
    plate_size_mm: tuple
    R_cm: float
    max_degree: int = 9
    wavelength_um: float = 0.45
    mag_limit: float | None = None   # a hint; None: found by the blind identification
    polarity: str = "auto"
    position_sigma_um: float | None = None   # None: the camera states no measuring precision
    axis_uncertainty_deg: float = 3.0
    terms: dict = field(default_factory=lambda: dict(TERM_KEYS))
    certificate: dict | None = None
    emulsion: dict = field(default_factory=lambda: dict(EMULSION_KEYS))
    error_model: dict | None = None
    source: str = ""

    @property
    def nominal_sigma_um(self) -> float:
        """A coordinate's a-priori std where nothing gives one, um: the config's, else the weight unit of a list
        without errors (``NOMINAL_SIGMA_UM``), which the unit-weight error then scales."""
        return NOMINAL_SIGMA_UM if self.position_sigma_um is None else float(self.position_sigma_um)

    @property
    def emulsion_model(self):
        from pipeline.emulsion import Emulsion
        return Emulsion(**self.emulsion)

    def to_dict(self) -> dict:
        d = asdict(self)
        d.pop("source")
        d["plate_size_mm"] = list(self.plate_size_mm)
        return d


def camera_from_dict(data: dict, source: str = "<dict>", *, c_mm_optional: bool = False) -> Camera:
    """Validate a camera mapping and fill in the documented defaults.

    ``c_mm_optional``: a config without ``c_mm`` gives ``c_mm = None``, for a plate's FOCLEN or
    PLTSCALE to supply (``pipeline.reduce.inputs.resolve_camera``; plate-io.md).
    """
    if not isinstance(data, dict):
        raise ConfigError(source, "a camera config must be a mapping of keys")
    schema.check_keys(source, "camera config", data, CAMERA_KEYS)
    keys = {**CAMERA_KEYS, "c_mm": (float, None, CAMERA_KEYS["c_mm"][2])} if c_mm_optional else CAMERA_KEYS
    values = {k: v for k, v in schema.fill_keys(source, data, keys).items() if v is not None}
    values.setdefault("c_mm", None)
    size = values["plate_size_mm"]
    if len(size) != 2:
        raise ConfigError(source, "plate_size_mm must be two positive numbers [x, y]")
    values["plate_size_mm"] = tuple(schema.number(source, "plate_size_mm", s, 0.0, open_lo=True) for s in size)
    if (values["c_mm"] is not None and values["c_mm"] <= 0) or values["R_cm"] <= 0:
        raise ConfigError(source, "c_mm and R_cm must be positive")
    deg = values.get("max_degree", 9)
    if deg < 1 or deg % 2 == 0:
        raise ConfigError(source, f"max_degree must be an odd number >= 1, got {deg}")
    if values.get("position_sigma_um") is not None and not values["position_sigma_um"] > 0:
        raise ConfigError(source, f"position_sigma_um must be a positive number of um, got {values['position_sigma_um']}")
    if values.get("polarity", "auto") not in ("auto", "negative", "positive"):
        raise ConfigError(source, "polarity must be one of auto, negative, positive")
    terms = dict(TERM_KEYS)
    for k, v in (values.pop("terms", None) or {}).items():
        if k not in TERM_KEYS:
            raise ConfigError(source, f"unknown plate term '{k}'; known: {', '.join(TERM_KEYS)}")
        if not isinstance(v, bool):
            raise ConfigError(source, f"plate term '{k}' must be true or false")
        terms[k] = v
    emulsion = dict(EMULSION_KEYS)
    for k, v in (values.pop("emulsion", None) or {}).items():
        if k not in EMULSION_KEYS:
            raise ConfigError(source, f"unknown emulsion key '{k}'; known: {', '.join(EMULSION_KEYS)}")
        emulsion[k] = schema.number(source, f"emulsion key '{k}'", v)
    values["emulsion"] = emulsion
    em = values.get("error_model")
    if em is not None:
        bad = sorted(set(em) - {"s_floor_um", "k", "source"})
        if bad or not all(isinstance(em.get(k), (int, float)) and not isinstance(em.get(k), bool)
                          and em.get(k) >= 0 for k in ("s_floor_um", "k")):
            raise ConfigError(source, "error_model needs numbers s_floor_um >= 0 and k >= 0 (and optionally "
                                      "a source string)")
    if values.get("certificate") is not None:
        from pipeline.certificate import validate_certificate
        values["certificate"] = validate_certificate(values["certificate"], str(source), values.get("max_degree", 9))
    return Camera(terms=terms, source=str(source), **values)


def load_camera(path_or_name, *, c_mm_optional: bool = False) -> Camera:
    """Load a camera config by path, or by name from configs/cameras/ (``c_mm_optional``: see camera_from_dict)."""
    path = Path(path_or_name)
    if not path.suffix and not path.exists():
        path = CAMERA_DIR / f"{path_or_name}.yaml"
    return camera_from_dict(load_yaml(path, what="camera config"), source=str(path), c_mm_optional=c_mm_optional)


class YamlLoader(yaml.SafeLoader):
    """Safe YAML whose unquoted dates and times stay ISO 8601 text (UTC), as every reader here expects."""


def _iso_timestamp(loader, node):
    import datetime

    value = yaml.SafeLoader.construct_yaml_timestamp(loader, node)
    if isinstance(value, datetime.datetime) and value.tzinfo is not None:
        # 1976-06-05T00:12:09Z or +02:00: the same instant in UTC, without the zone astropy's isot refuses
        value = value.astimezone(datetime.timezone.utc).replace(tzinfo=None)
    return value.isoformat()


YamlLoader.add_constructor("tag:yaml.org,2002:timestamp", _iso_timestamp)


def parse_yaml(text: str):
    """``yaml.safe_load`` with timestamps kept as ISO text (``YamlLoader``); raises yaml.YAMLError."""
    return yaml.load(text, Loader=YamlLoader)  # noqa: S506 - YamlLoader is a SafeLoader


def load_yaml(path, what: str = "file") -> dict:
    """Read a YAML mapping, with a one-line error naming the file."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(path, f"{what} not found")
    try:
        data = parse_yaml(path.read_text())
    except UnicodeDecodeError as exc:
        raise ConfigError(path, f"not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    except yaml.YAMLError as exc:
        raise ConfigError(path, f"not valid YAML ({str(exc).splitlines()[0]})") from None
    if not isinstance(data, dict):
        raise ConfigError(path, f"a {what} must be a YAML mapping of keys" if what != "file" else
                          "expected a YAML mapping of keys")
    return data
