"""Plates in: a scanned image (FITS, or TIFF with a YAML sidecar) or a measured star list (CSV/ECSV).

``read_plate(path)`` returns a ``Plate`` with its keywords (plate-io.md) parsed
into ``PlateMeta``. Every problem raises ``PlateError("<file>: <problem>")``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml
from astropy.io import fits
from astropy.table import Table
from astropy.time import Time

from pipeline.errors import PlateError

IMAGE_SUFFIXES = (".fits", ".fit", ".fts", ".tif", ".tiff")
LIST_SUFFIXES = (".csv", ".ecsv")
PLATE_SUFFIXES = IMAGE_SUFFIXES + LIST_SUFFIXES
KEYWORDS = ("DATE-OBS", "SITELAT", "SITELONG", "SITEELEV", "PIXSIZE1", "PIXSIZE2", "SCANRES1", "SCANRES2",
            "PLATENUM", "TELESCOP", "OBJCTAZ", "OBJCTALT", "RA", "DEC", "PRESSURE", "TEMPERAT", "HUMIDITY",
            "EXPTIME", "TRACKING")
TRACKING_MODES = ("sidereal", "fixed")
DEFAULT_TEMPERATURE_C = 10.0
DEFAULT_HUMIDITY_PCT = 50.0


@dataclass
class PlateMeta:
    """Keywords of one plate, in the units of plate-io.md."""

    plate: str
    source: str
    epoch: Time                    # mid-exposure, UTC
    lat_deg: float
    lon_deg: float                 # east positive
    height_m: float
    telescop: str | None = None
    pixsize_um: tuple | None = None  # (PIXSIZE1, PIXSIZE2) for images
    axis_az_deg: float | None = None
    axis_alt_deg: float | None = None
    ra_deg: float | None = None
    dec_deg: float | None = None
    pressure_hpa: float | None = None  # None: standard atmosphere at height_m
    temperature_c: float = DEFAULT_TEMPERATURE_C
    humidity_pct: float = DEFAULT_HUMIDITY_PCT
    exptime_s: float | None = None
    tracking: str = "sidereal"     # "fixed": a ballistic camera, stars trail (plate-io.md)
    shutter_s: np.ndarray | None = None  # (K, 2) openings [open, close], s after DATE-OBS
    orientation_sets: list | None = None  # [[t0_s, t1_s], ...]: a separate orientation per interval

    def to_dict(self) -> dict:
        return {
            "plate": self.plate, "source": self.source, "epoch_utc": self.epoch.utc.isot,
            "site": {"lat_deg": self.lat_deg, "lon_deg": self.lon_deg, "height_m": self.height_m},
            "telescop": self.telescop, "pixsize_um": list(self.pixsize_um) if self.pixsize_um else None,
            "approx_axis": {"azimuth_deg": self.axis_az_deg, "altitude_deg": self.axis_alt_deg,
                            "ra_deg": self.ra_deg, "dec_deg": self.dec_deg},
            "weather": {"pressure_hpa": self.pressure_hpa, "temperature_c": self.temperature_c,
                        "humidity_pct": self.humidity_pct},
            "exptime_s": self.exptime_s, "tracking": self.tracking,
            "shutter_s": self.shutter_s.tolist() if self.shutter_s is not None else None,
        }


@dataclass
class Plate:
    """A plate: its keywords and either an image (img[row, col]) or a star table (x_mm, y_mm, ...)."""

    meta: PlateMeta
    kind: str                      # "image" or "starlist"
    image: "np.ndarray | ScaledImage | None" = None  # img[row, col]; FITS scans memory-mapped
    stars: Table | None = None


def plate_stem(path) -> str:
    return Path(path).name.rsplit(".", 1)[0]


def _number(src, kw, value, lo=-math.inf, hi=math.inf):
    from pipeline.schema import number  # the one validator
    return number(src, f"keyword {kw}", value, lo, hi, error=PlateError, text=True)


def parse_keywords(keys: dict, source, *, image: bool) -> PlateMeta:
    """Validate a mapping of plate keywords (any case) into ``PlateMeta``."""
    k = {str(key).upper(): v for key, v in keys.items() if v is not None and v != ""}
    src = str(source)
    for need in ("DATE-OBS", "SITELAT", "SITELONG", "SITEELEV"):
        if need not in k:
            raise PlateError(src, f"missing keyword {need}")
    try:
        epoch = Time(str(k["DATE-OBS"]).strip(), format="isot", scale="utc")
    except ValueError:
        try:
            epoch = Time(str(k["DATE-OBS"]).strip(), scale="utc")
        except ValueError:
            raise PlateError(src, f"DATE-OBS is not an ISO 8601 date: {k['DATE-OBS']!r}") from None
    meta = PlateMeta(
        plate=str(k.get("PLATENUM", plate_stem(source))),
        source=src,
        epoch=epoch,
        lat_deg=_number(src, "SITELAT", k["SITELAT"], -90, 90),
        lon_deg=_number(src, "SITELONG", k["SITELONG"], -360, 360),
        height_m=_number(src, "SITEELEV", k["SITEELEV"], -500, 9000),
        telescop=str(k["TELESCOP"]).strip() if "TELESCOP" in k else None,
    )
    if image:
        if "PIXSIZE1" in k:
            p1 = _number(src, "PIXSIZE1", k["PIXSIZE1"], 0.01, 1000)
            p2 = _number(src, "PIXSIZE2", k.get("PIXSIZE2", p1), 0.01, 1000)
        elif "SCANRES1" in k:
            r1 = _number(src, "SCANRES1", k["SCANRES1"], 10, 1e6)
            r2 = _number(src, "SCANRES2", k.get("SCANRES2", r1), 10, 1e6)
            p1, p2 = 25400.0 / r1, 25400.0 / r2
        else:
            raise PlateError(src, "missing keyword PIXSIZE1 (or SCANRES1): the scan's pixel size is needed")
        meta.pixsize_um = (p1, p2)
    if "OBJCTAZ" in k or "OBJCTALT" in k:
        if not ("OBJCTAZ" in k and "OBJCTALT" in k):
            raise PlateError(src, "OBJCTAZ and OBJCTALT must be given together")
        meta.axis_az_deg = _number(src, "OBJCTAZ", k["OBJCTAZ"], -360, 360) % 360.0
        meta.axis_alt_deg = _number(src, "OBJCTALT", k["OBJCTALT"], -90, 90)
    if "RA" in k and "DEC" in k:
        meta.ra_deg = _number(src, "RA", k["RA"], -360, 360) % 360.0
        meta.dec_deg = _number(src, "DEC", k["DEC"], -90, 90)
    if "PRESSURE" in k:
        meta.pressure_hpa = _number(src, "PRESSURE", k["PRESSURE"], 0, 1200)
    if "TEMPERAT" in k:
        meta.temperature_c = _number(src, "TEMPERAT", k["TEMPERAT"], -90, 60)
    if "HUMIDITY" in k:
        meta.humidity_pct = _number(src, "HUMIDITY", k["HUMIDITY"], 0, 100)
    if "EXPTIME" in k:
        meta.exptime_s = _number(src, "EXPTIME", k["EXPTIME"], 0)
    if "TRACKING" in k:
        mode = str(k["TRACKING"]).strip().lower()
        if mode not in TRACKING_MODES:
            raise PlateError(src, f"keyword TRACKING must be one of {', '.join(TRACKING_MODES)}, got "
                                  f"{k['TRACKING']!r}")
        meta.tracking = mode
    if "SHUTTER" in k:
        meta.shutter_s = parse_shutter(k["SHUTTER"], src)
    if "ORIENTATION_SETS" in k:
        sets = k["ORIENTATION_SETS"]
        try:
            a = np.asarray(sets, dtype=float)
        except (TypeError, ValueError):
            a = np.zeros((0, 3))
        if a.ndim != 2 or a.shape[1] != 2 or len(a) < 2 or not np.all(np.isfinite(a)) or np.any(a[:, 1] < a[:, 0]):
            raise PlateError(src, "orientation_sets must be two or more [from_s, to_s] intervals of t_s")
        meta.orientation_sets = a.tolist()
    return meta


def parse_shutter(openings, source) -> np.ndarray:
    """Validate shutter openings ``[[open_s, close_s], ...]`` (s after DATE-OBS) into a (K, 2) array.

    Each opening must close after it opens, and the openings must follow one
    another without overlap (the order is the order of time).
    """
    src = str(source)
    try:
        a = np.asarray(openings, dtype=float)
    except (TypeError, ValueError):
        raise PlateError(src, "shutter must be a list of [open_s, close_s] pairs of numbers") from None
    if a.ndim != 2 or a.shape[1] != 2 or len(a) == 0:
        raise PlateError(src, f"shutter must be a non-empty list of [open_s, close_s] pairs, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise PlateError(src, "shutter has non-finite times")
    bad = np.flatnonzero(~(a[:, 1] > a[:, 0]))
    if bad.size:
        raise PlateError(src, f"shutter opening {bad[0] + 1} closes before it opens: {a[bad[0]].tolist()}")
    bad = np.flatnonzero(a[1:, 0] < a[:-1, 1])
    if bad.size:
        raise PlateError(src, f"shutter openings {bad[0] + 1} and {bad[0] + 2} overlap or are out of order")
    return a


def _fits_shutter(hdul, path):
    """The openings of a FITS binary-table HDU ``SHUTTER`` (columns OPEN, CLOSE), or None."""
    try:
        hdu = hdul["SHUTTER"]
    except KeyError:
        return None
    names = [n.upper() for n in (hdu.columns.names if hasattr(hdu, "columns") else [])]
    if "OPEN" not in names or "CLOSE" not in names:
        raise PlateError(path, "HDU SHUTTER needs columns OPEN and CLOSE")
    return np.c_[np.asarray(hdu.data["OPEN"], float), np.asarray(hdu.data["CLOSE"], float)]


def _sidecar(path: Path, required: bool) -> dict:
    side = path.with_name(plate_stem(path) + ".yaml")
    if not side.is_file():
        if required:
            raise PlateError(path, f"the keywords' sidecar {side.name} is missing")
        return {}
    try:
        from pipeline.config import parse_yaml
        data = parse_yaml(side.read_text()) or {}
    except UnicodeDecodeError as exc:
        raise PlateError(side, f"not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    except yaml.YAMLError as exc:
        raise PlateError(side, f"not valid YAML ({str(exc).splitlines()[0]})") from None
    if not isinstance(data, dict):
        raise PlateError(side, "the sidecar must be a mapping of keywords")
    return data


class ScaledImage:
    """A read-only 2-D array view of raw FITS data with BZERO/BSCALE applied per slice.

    Parameters
    ----------
    raw : ndarray or numpy.memmap
        The stored integers (any byte order).
    bzero, bscale : float
        FITS scaling: ``physical = bzero + bscale * raw``.

    Attributes
    ----------
    shape : tuple of int
    dtype : numpy.dtype
        Of the scaled values: uint16 (or uint8 / int16 unscaled) when the
        scaling is the unsigned-16-bit convention or absent, else float32.
    """

    def __init__(self, raw, bzero=0.0, bscale=1.0):
        self.raw = raw
        self.bzero, self.bscale = float(bzero), float(bscale)
        kind, size = raw.dtype.kind, raw.dtype.itemsize
        self._u16 = kind == "i" and size == 2 and self.bscale == 1.0 and self.bzero == 32768.0
        self._plain = self.bscale == 1.0 and self.bzero == 0.0
        if self._u16:
            self.dtype = np.dtype(np.uint16)
        elif self._plain:
            self.dtype = raw.dtype.newbyteorder("=")
        else:
            self.dtype = np.dtype(np.float32)
        self.shape = tuple(raw.shape)
        self.ndim = len(self.shape)

    def __len__(self):
        return self.shape[0]

    def __getitem__(self, key):
        a = np.asarray(self.raw[key])
        if self._u16:
            # int16 + 32768 is the uint16 with the sign bit flipped.
            return np.bitwise_xor(a.view(a.dtype.str.replace("i", "u")), np.uint16(0x8000), dtype=np.uint16)
        if self._plain:
            return a.astype(self.dtype, copy=False)
        out = a.astype(np.float32)
        out *= np.float32(self.bscale)
        out += np.float32(self.bzero)
        return out

    def __array__(self, dtype=None, copy=None):
        out = self[...]
        return out if dtype is None else out.astype(dtype)


def open_fits_memmap(path):
    """The first 2-D image of a FITS file, memory-mapped and scaled per slice, and its keywords.

    The keywords of an image extension are merged over the primary header's.
    The FITS file stays open as long as the returned image is referenced.

    Returns
    -------
    image : ScaledImage
    header : dict
    """
    path = Path(path)
    try:
        hdul = fits.open(path, memmap=True, do_not_scale_image_data=True)
        hdu = next((h for h in hdul if h.is_image and h.header.get("NAXIS", 0) == 2 and h.data is not None
                    and h.data.ndim == 2), None)
        if hdu is None:
            hdul.close()
            raise PlateError(path, "no 2-D image in the primary or any image HDU")
        header = dict(hdu.header)  # a damaged card raises here (VerifyError), not at open
        if hdu is not hdul[0]:
            header = {**dict(hdul[0].header), **header}
        img = ScaledImage(hdu.data, hdu.header.get("BZERO", 0.0), hdu.header.get("BSCALE", 1.0))
    except (OSError, ValueError, TypeError, fits.VerifyError) as exc:
        why = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise PlateError(path, f"cannot read FITS ({why})") from None
    img._hdul = hdul
    return img, header


def read_plate(path) -> Plate:
    """Read a plate file of any supported kind with its keywords."""
    path = Path(path)
    if not path.is_file():
        raise PlateError(path, "file not found")
    suffix = path.suffix.lower()
    if suffix in (".fits", ".fit", ".fts"):
        data, header = open_fits_memmap(path)  # memory-mapped: detection reads it tile by tile
        keys = {**{k: header[k] for k in KEYWORDS if k in header}, **_sidecar(path, required=False)}
        shutter = _fits_shutter(data._hdul, path)
        if shutter is not None and not any(str(k).upper() == "SHUTTER" for k in keys):
            keys["SHUTTER"] = shutter.tolist()
        return Plate(meta=parse_keywords(keys, path, image=True), kind="image", image=data)
    if suffix in (".tif", ".tiff"):
        import tifffile
        try:
            data = tifffile.imread(path)
        except Exception as exc:  # tifffile raises many kinds
            raise PlateError(path, f"cannot read TIFF ({exc})") from None
        if data.ndim != 2:
            raise PlateError(path, f"expected a 2-D grey-scale scan, got shape {data.shape}")
        return Plate(meta=parse_keywords(_sidecar(path, required=True), path, image=True), kind="image",
                     image=data)
    if suffix in LIST_SUFFIXES:
        try:
            table = Table.read(path, format="ascii.ecsv" if suffix == ".ecsv" else "ascii.csv")
        except Exception as exc:
            raise PlateError(path, f"cannot read star list ({str(exc).splitlines()[0]})") from None
        meta = parse_keywords({**dict(table.meta), **_sidecar(path, required=False)}, path, image=False)
        stars = validate_star_list(table, path)
        if meta.tracking == "fixed" and "t_s" not in stars.colnames:
            raise PlateError(path, "TRACKING is fixed but the star list has no column t_s (each image's epoch)")
        return Plate(meta=meta, kind="starlist", stars=stars)
    raise PlateError(path, f"unknown plate format '{suffix}' (expected one of {', '.join(PLATE_SUFFIXES)})")


def validate_star_list(table: Table, source) -> Table:
    """Check the contract's columns of a star list; returns it with float columns."""
    for col in ("x_mm", "y_mm"):
        if col not in table.colnames:
            raise PlateError(source, f"star list has no column {col}")
    if len(table) == 0:
        raise PlateError(source, "star list is empty")
    for col in ("x_mm", "y_mm", "flux", "sigma_x_um", "sigma_y_um"):
        if col in table.colnames:
            try:
                values = np.asarray(table[col], dtype=float)
            except (TypeError, ValueError):
                raise PlateError(source, f"column {col} is not numeric") from None
            if col in ("x_mm", "y_mm") and not np.all(np.isfinite(values)):
                raise PlateError(source, f"column {col} has missing or non-finite values")
            if col.startswith("sigma") and np.any(~(values > 0)):
                raise PlateError(source, f"column {col} must be positive")
            table[col] = values
    if "t_s" in table.colnames:
        try:
            t_s = np.asarray(table["t_s"], dtype=float)
        except (TypeError, ValueError):
            raise PlateError(source, "column t_s is not numeric") from None
        if not np.all(np.isfinite(t_s)) or np.any(np.ma.getmaskarray(table["t_s"])):
            raise PlateError(source, "column t_s has missing or non-finite values")
        if np.any(np.abs(t_s) > 86400.0):
            raise PlateError(source, "column t_s has epochs more than a day from DATE-OBS (seconds expected)")
        table["t_s"] = t_s
    if "trail" in table.colnames:
        if "t_s" not in table.colnames:
            raise PlateError(source, "column trail needs column t_s (the epoch of each image)")
        try:
            raw = np.asarray(table["trail"], dtype=float)
        except (TypeError, ValueError):
            raise PlateError(source, "column trail is not an integer") from None
        if (not np.all(np.isfinite(raw)) or np.any(raw != np.round(raw))
                or np.any(np.ma.getmaskarray(table["trail"]))):
            raise PlateError(source, "column trail must be an integer on every row")
        table["trail"] = raw.astype(np.int64)
        for tr in np.unique(table["trail"]):
            ts = t_s[np.asarray(table["trail"]) == tr]
            if len(np.unique(ts)) != len(ts):
                raise PlateError(source, f"trail {tr} has two images at the same t_s")
    return table
