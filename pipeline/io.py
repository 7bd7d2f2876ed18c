"""Plates in: a scanned image (FITS, tile-compressed .fits.fz, or TIFF with a YAML sidecar) or a measured star
list (CSV/ECSV), with the contract's keywords or their plate-archive equivalents (WFPDB/APPLAUSE).

``read_plate(path)`` returns a ``Plate`` with its keywords (plate-io.md) parsed
into ``PlateMeta``. Every problem raises ``PlateError("<file>: <problem>")``.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml
from astropy.io import fits
from astropy.table import Table
from astropy.time import Time

from pipeline.config import YamlLoader as _ProjectLoader
from pipeline.errors import PlateError
from pipeline.plate_names import FITS_SUFFIXES, LIST_SUFFIXES, PLATE_SUFFIXES, plate_stem, plate_suffix

MAX_T_S = 86400.0   # an image or target more than a day from DATE-OBS is no second of this plate

KEYWORDS = ("DATE-OBS", "SITELAT", "SITELONG", "SITEELEV", "PIXSIZE1", "PIXSIZE2", "SCANRES1", "SCANRES2",
            "PLATENUM", "TELESCOP", "OBJCTAZ", "OBJCTALT", "RA", "DEC", "PRESSURE", "TEMPERAT", "HUMIDITY",
            "EXPTIME", "TRACKING")
# The plate-archive names of the same facts (WFPDB/APPLAUSE convention, plate-io.md): read where the
# keyword of the contract is missing.
ARCHIVE_KEYWORDS = ("DATE-AVG", "DATEORIG", "TMS-ORIG", "TME-ORIG", "TZ-ORIG", "RA-ORIG", "DEC-ORIG", "RA_DEG",
                    "DEC_DEG", "EQUINOX", "FOCLEN", "PLTSCALE", "WFPDB-ID")
TRACKING_MODES = ("sidereal", "fixed")
DEFAULT_TEMPERATURE_C = 10.0
DEFAULT_HUMIDITY_PCT = 50.0


@dataclass
class PlateMeta:
    """Keywords of one plate, in the units of plate-io.md.

    ``keyword_sources`` says which keyword gave each fact (``{"DATE-OBS": "DATE-AVG", ...}``): the
    contract's own, or its plate-archive equivalent where the contract's was missing.
    """

    plate: str
    source: str
    epoch: Time | None             # mid-exposure, UTC (None only for a scan read for detection alone)
    lat_deg: float | None
    lon_deg: float | None          # east positive
    height_m: float | None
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
    c_mm_approx: float | None = None   # camera constant from FOCLEN or PLTSCALE, mm (where a camera has none)
    keyword_sources: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {
            "plate": self.plate, "source": self.source,
            "epoch_utc": self.epoch.utc.isot if self.epoch is not None else None,
            "site": {"lat_deg": self.lat_deg, "lon_deg": self.lon_deg, "height_m": self.height_m},
            "telescop": self.telescop, "pixsize_um": list(self.pixsize_um) if self.pixsize_um else None,
            "approx_axis": {"azimuth_deg": self.axis_az_deg, "altitude_deg": self.axis_alt_deg,
                            "ra_deg": self.ra_deg, "dec_deg": self.dec_deg},
            "weather": {"pressure_hpa": self.pressure_hpa, "temperature_c": self.temperature_c,
                        "humidity_pct": self.humidity_pct},
            "exptime_s": self.exptime_s, "tracking": self.tracking,
            "shutter_s": self.shutter_s.tolist() if self.shutter_s is not None else None,
            "c_mm_approx": self.c_mm_approx,
            "keyword_sources": dict(self.keyword_sources),
        }


@dataclass
class Plate:
    """A plate: its keywords and either an image (img[row, col]) or a star table (x_mm, y_mm, ...)."""

    meta: PlateMeta
    kind: str                      # "image" or "starlist"
    image: "np.ndarray | ScaledImage | None" = None  # img[row, col]; FITS scans memory-mapped
    stars: Table | None = None


def _number(src, kw, value, lo=-math.inf, hi=math.inf):
    from pipeline.schema import number  # the one validator
    return number(src, f"keyword {kw}", value, lo, hi, error=PlateError, text=True)


# ------------------------------------------------------------------ archive keywords: angles, dates, zones
ARCSEC_PER_RAD = 180.0 / math.pi * 3600.0
_HEMISPHERE = {"N": 1.0, "E": 1.0, "S": -1.0, "W": -1.0}


def _is_sexagesimal(value) -> bool:
    """A string that is no plain number: to be read as sexagesimal (``'13:03:51'``, ``'-22 57 09'``, ``'13d03m51s'``)."""
    if not isinstance(value, str):
        return False
    try:
        float(value)
    except ValueError:
        return True
    return False


def _angle_deg(src, kw, value, lo, hi, *, hours=False):
    """A number of degrees, or a sexagesimal string (hours where ``hours``), checked to lie in [lo, hi] deg.

    A sexagesimal string may end (or start) with a hemisphere letter N, E, S, W; S and W are negative.
    """
    if not _is_sexagesimal(value):
        return _number(src, kw, value, lo, hi)
    from astropy import units as u
    from astropy.coordinates import Angle

    text, sign = value.strip(), 1.0
    if not hours and text[-1:] in _HEMISPHERE:  # upper case only: Angle's own units are d, m, s, h
        text, sign = text[:-1].strip(), _HEMISPHERE[text[-1]]
    elif not hours and text[:1] in _HEMISPHERE:
        text, sign = text[1:].strip(), _HEMISPHERE[text[0]]
    try:
        deg = sign * float(Angle(text, unit=u.hourangle if hours else u.deg).deg)
    except (ValueError, TypeError, u.UnitsError):
        raise PlateError(src, f"keyword {kw} is neither a number nor a sexagesimal angle: {value!r}") from None
    if text.startswith("-") and sign < 0:
        raise PlateError(src, f"keyword {kw} has both a minus sign and a hemisphere: {value!r}")
    return _number(src, kw, deg, lo, hi)


def _iso_epoch(src, kw, value) -> Time:
    """An ISO 8601 date and time (UTC) of keyword ``kw``."""
    text = str(value).strip()
    for fmt in ("isot", None):
        try:
            return Time(text, format=fmt, scale="utc")
        except ValueError:
            pass
    raise PlateError(src, f"keyword {kw} is not an ISO 8601 date: {value!r}")


_CLOCK = re.compile(r"^(\d{1,2})(?::(\d{1,2})(?::(\d{1,2}(?:\.\d*)?))?)?$")
_OFFSET = re.compile(r"^(?:UTC?|GMT)?\s*([+-])(\d{1,2})(?::?(\d{2}))?$", re.IGNORECASE)
UT_NAMES = ("UT", "UTC", "GMT", "Z", "UT1")
SIDEREAL_PER_SOLAR = 1.002737909350795  # sidereal seconds per second of UT


def _recorded_time(src, kw, value, zone):
    """(seconds after 0 h, zone) of a recorded time ``'hh:mm[:ss]'``, optionally prefixed ``UT `` or ``ST ``.

    Several comma-separated times (the convention's recorded time beside its UT or sidereal
    equivalent) give the UT one first, then the plain one (in ``zone``), then the sidereal one.
    """
    items = {}
    for item in str(value).split(","):
        item = item.strip()
        prefix = item[:2].upper()
        if prefix in ("UT", "ST") and item[2:3] in (" ", ":") and _CLOCK.match(item[3:].strip()):
            items.setdefault(prefix, item[3:].strip())
        elif item:
            items.setdefault("", item)
    for which in ("UT", "", "ST"):
        if which in items:
            text, zone = items[which], (which or zone)
            break
    else:
        raise PlateError(src, f"keyword {kw} holds no time: {value!r}")
    m = _CLOCK.match(text)
    if not m:
        raise PlateError(src, f"keyword {kw} is not a time hh:mm:ss: {value!r}")
    h, mi, s = int(m.group(1)), int(m.group(2) or 0), float(m.group(3) or 0.0)
    if h >= 48 or mi >= 60 or s >= 60.0:
        raise PlateError(src, f"keyword {kw} is not a time hh:mm:ss: {value!r}")
    if zone is None:
        raise PlateError(src, f"keyword {kw} is a recorded time of no known zone: give TZ-ORIG (UT, ST, an offset "
                              f"such as +01:00, LMT or a time-zone name) or prefix it with UT")
    return 3600.0 * h + 60.0 * mi + s, str(zone).strip()


def _zone_to_utc(src, date: str, seconds: float, zone: str, lon_deg: float | None) -> Time:
    """The UTC instant of ``seconds`` after 0 h of ``date`` (YYYY-MM-DD) on the clock of ``zone``.

    ``zone``: UT (UTC, GMT); ST, the local sidereal time of the night that begins at local mean noon of
    ``date``; LMT, the local mean time of the site; a fixed offset (``+01:00``, ``UT-5``); or an IANA
    time-zone name (``Europe/Berlin``, ``CET``), with the offset of that date from the system's tz database.
    """
    import datetime

    from astropy.time import TimeDelta

    day = Time(date, format="iso", scale="utc")

    def at(utc_s):  # seconds of UTC after 0 h of the date
        return day + TimeDelta(utc_s, format="sec")

    z = zone.upper()
    if z in UT_NAMES:
        return at(seconds)
    if z in ("ST", "LST", "LMT"):
        if lon_deg is None:
            raise PlateError(src, f"TZ-ORIG {zone}: the site's longitude (SITELONG) is needed")
        if z == "LMT":
            return at(seconds - lon_deg * 240.0)
        return _sidereal_to_utc(day, seconds, lon_deg)
    m = _OFFSET.match(zone)
    if m:
        offset_s = (1 if m.group(1) == "+" else -1) * (3600.0 * int(m.group(2)) + 60.0 * int(m.group(3) or 0))
        if abs(offset_s) > 14 * 3600.0:
            raise PlateError(src, f"keyword TZ-ORIG {zone!r}: an offset beyond 14 h")
        return at(seconds - offset_s)
    try:
        from zoneinfo import ZoneInfo, ZoneInfoNotFoundError
        tz = ZoneInfo(zone)
    except (ZoneInfoNotFoundError, ValueError, OSError):
        raise PlateError(src, f"keyword TZ-ORIG {zone!r} is no time zone known here (UT, ST, LMT, an offset "
                              f"such as +01:00, or a tz database name such as Europe/Berlin)") from None
    local = datetime.datetime.fromisoformat(date) + datetime.timedelta(seconds=seconds)
    offset_s = tz.utcoffset(local).total_seconds()
    return at(seconds - offset_s)


def _sidereal_to_utc(day: Time, lst_s: float, lon_deg: float) -> Time:
    """The first UTC instant after local mean noon of ``day`` whose local mean sidereal time is ``lst_s``.

    UT1 is taken as UTC (under a second apart since 1972; recorded sidereal times are of whole seconds).
    """
    import warnings

    import erfa
    from astropy.time import TimeDelta

    def lst_at(t):  # local mean sidereal time, s
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", erfa.ErfaWarning)  # "dubious year": UTC - TAI of old plates
            tt = t.tt
            gmst = erfa.gmst06(t.jd1, t.jd2, tt.jd1, tt.jd2)
        return float((gmst + math.radians(lon_deg)) % (2.0 * math.pi)) * 86400.0 / (2.0 * math.pi)

    t = day + TimeDelta(43200.0 - 240.0 * lon_deg, format="sec")  # local mean noon
    t = t + TimeDelta(((lst_s - lst_at(t)) % 86400.0) / SIDEREAL_PER_SOLAR, format="sec")
    r = (lst_s - lst_at(t) + 43200.0) % 86400.0 - 43200.0  # what the linear step left, s
    return t + TimeDelta(r / SIDEREAL_PER_SOLAR, format="sec")


_DATE = re.compile(r"^\d{4}-\d{2}-\d{2}$")


def _recorded_epoch(k: dict, src: str, lon_deg) -> tuple:
    """Mid-exposure from DATEORIG + TMS-ORIG and TME-ORIG (or EXPTIME), on the clock TZ-ORIG names."""
    date = str(k["DATEORIG"]).strip()
    try:
        if not _DATE.match(date):
            raise ValueError
        Time(date, format="iso", scale="utc")
    except ValueError:
        raise PlateError(src, f"keyword DATEORIG is not a date YYYY-MM-DD: {k['DATEORIG']!r}") from None
    if "TMS-ORIG" not in k:
        raise PlateError(src, "keyword DATEORIG without TMS-ORIG (the recorded start) gives no DATE-OBS")
    tz = k.get("TZ-ORIG")
    s0, zone0 = _recorded_time(src, "TMS-ORIG", k["TMS-ORIG"], tz)
    start = _zone_to_utc(src, date, s0, zone0, lon_deg)
    used = ["DATEORIG", "TMS-ORIG"]
    if "TME-ORIG" in k:
        s1, zone1 = _recorded_time(src, "TME-ORIG", k["TME-ORIG"], tz if tz is not None else zone0)
        end = _zone_to_utc(src, date, s1, zone1, lon_deg)
        if end < start and zone1.upper() != "ST":  # ended after midnight (a sidereal clock's night has none)
            end = _zone_to_utc(src, date, s1 + 86400.0, zone1, lon_deg)
        if not (0.0 <= (end - start).sec < 86400.0):
            raise PlateError(src, f"TME-ORIG {k['TME-ORIG']!r} is not within a day after TMS-ORIG {k['TMS-ORIG']!r}")
        mid = start + (end - start) / 2
        used.append("TME-ORIG")
    elif "EXPTIME" in k:
        from astropy.time import TimeDelta
        mid = start + TimeDelta(_number(src, "EXPTIME", k["EXPTIME"], 0) / 2.0, format="sec")
        used.append("EXPTIME")
    else:
        raise PlateError(src, "keyword TMS-ORIG without TME-ORIG or EXPTIME gives no mid-exposure")
    if tz is not None:
        used.append("TZ-ORIG")
    return mid, "+".join(used)


def _epoch(k: dict, src: str, lon_deg) -> tuple:
    """(mid-exposure UTC, the keywords it came from): DATE-OBS, else DATE-AVG, else DATEORIG + TMS/TME-ORIG."""
    for kw in ("DATE-OBS", "DATE-AVG"):
        if kw in k:
            return _iso_epoch(src, kw, k[kw]), kw
    if "DATEORIG" in k:
        return _recorded_epoch(k, src, lon_deg)
    return None, None


def _equinox_frame(src, k: dict, epoch):
    """The frame of log-book coordinates: EQUINOX (B... or before 1984 FK4, else FK5), else the mean equator
    and equinox of the date of observation (assumed: the setting circles' or the log book's own)."""
    from astropy.coordinates import FK4, FK5

    if "EQUINOX" not in k:
        return FK5(equinox=epoch), "equinox of date assumed"
    value = k["EQUINOX"]
    text = str(value).strip().upper()
    besselian = text.startswith("B")
    year = _number(src, "EQUINOX", text[1:] if text[:1] in ("B", "J") else value, 1700, 2200)
    if besselian or (text[:1] != "J" and year < 1984.0):  # FITS: FK4 (Besselian) below 1984
        return FK4(equinox=Time(year, format="byear")), "EQUINOX"
    return FK5(equinox=Time(year, format="jyear")), "EQUINOX"


def _centre(k: dict, src: str, epoch):
    """(ra_deg, dec_deg ICRS, (ra source, dec source)) of the approximate plate centre: RA/DEC, else
    RA_DEG/DEC_DEG, else RA-ORIG/DEC-ORIG; (None, None, None) without any."""
    for ra_kw, dec_kw in (("RA", "DEC"), ("RA_DEG", "DEC_DEG")):
        if ra_kw in k and dec_kw in k:
            ra = _angle_deg(src, ra_kw, k[ra_kw], -360, 360, hours=ra_kw == "RA") % 360.0
            return ra, _angle_deg(src, dec_kw, k[dec_kw], -90, 90), (ra_kw, dec_kw)
    if not ("RA-ORIG" in k and "DEC-ORIG" in k):
        return None, None, None
    from astropy import units as u
    from astropy.coordinates import SkyCoord

    ra = _angle_deg(src, "RA-ORIG", k["RA-ORIG"], -360, 360, hours=True) % 360.0
    dec = _angle_deg(src, "DEC-ORIG", k["DEC-ORIG"], -90, 90)
    if epoch is None:  # a scan read for detection alone: no date to precess from
        return ra, dec, ("RA-ORIG (not precessed)", "DEC-ORIG (not precessed)")
    frame, how = _equinox_frame(src, k, epoch)
    icrs = SkyCoord(ra * u.deg, dec * u.deg, frame=frame).icrs
    return float(icrs.ra.deg) % 360.0, float(icrs.dec.deg), (f"RA-ORIG ({how})", f"DEC-ORIG ({how})")


def _pixel_size(k: dict, src: str):
    """((PIXSIZE1, PIXSIZE2) um, source) from PIXSIZE1/2 or SCANRES1/2 (dpi), or (None, None)."""
    if "PIXSIZE1" in k:
        p1 = _number(src, "PIXSIZE1", k["PIXSIZE1"], 0.01, 1000)
        return (p1, _number(src, "PIXSIZE2", k.get("PIXSIZE2", p1), 0.01, 1000)), "PIXSIZE1/2"
    if "SCANRES1" in k:
        r1 = _number(src, "SCANRES1", k["SCANRES1"], 10, 1e6)
        r2 = _number(src, "SCANRES2", k.get("SCANRES2", r1), 10, 1e6)
        return (25400.0 / r1, 25400.0 / r2), "SCANRES1/2" if "SCANRES2" in k else "SCANRES1"
    return None, None


def _camera_constant(k: dict, src: str):
    """(c_mm, source) from FOCLEN (m) or PLTSCALE (arcsec/mm), or (None, None)."""
    if "FOCLEN" in k:
        return 1000.0 * _number(src, "FOCLEN", k["FOCLEN"], 1e-3, 100.0), "FOCLEN"
    if "PLTSCALE" in k:
        return ARCSEC_PER_RAD / _number(src, "PLTSCALE", k["PLTSCALE"], 0.01, 1e6), "PLTSCALE"
    return None, None


def _clean(keys: dict) -> dict:
    """Upper-case names; empty and undefined values left out, strings stripped."""
    out = {}
    for key, v in keys.items():
        if isinstance(v, str):
            v = v.strip()
        if v is None or isinstance(v, fits.card.Undefined) or (isinstance(v, str) and not v):
            continue
        out[str(key).upper()] = v
    return out


def parse_keywords(keys: dict, source, *, image: bool, scan_only: bool = False) -> PlateMeta:
    """Validate a mapping of plate keywords (any case) into ``PlateMeta``.

    Where a keyword of the contract is missing its plate-archive equivalent serves (plate-io.md);
    ``keyword_sources`` records which was read. With ``scan_only`` (a scan read for detection alone)
    nothing is required, but what is given is checked.
    """
    k = _clean(keys)
    src = str(source)
    used = {}
    site = {}
    for kw, lo, hi in (("SITELAT", -90, 90), ("SITELONG", -360, 360)):
        if kw in k:
            site[kw] = _angle_deg(src, kw, k[kw], lo, hi)
            used[kw] = kw + (" (sexagesimal)" if _is_sexagesimal(k[kw]) else "")
    epoch, used["DATE-OBS"] = _epoch(k, src, site.get("SITELONG"))
    if not scan_only:
        if epoch is None:
            raise PlateError(src, "missing keyword DATE-OBS (nor DATE-AVG, nor DATEORIG with TMS-ORIG)")
        for need in ("SITELAT", "SITELONG", "SITEELEV"):
            if need not in k:
                raise PlateError(src, f"missing keyword {need}")
    if "SITEELEV" in k:
        used["SITEELEV"] = "SITEELEV"
    plate_kw = next((kw for kw in ("PLATENUM", "WFPDB-ID") if kw in k), None)
    used["PLATENUM"] = plate_kw or "file name"
    meta = PlateMeta(
        plate=str(k[plate_kw]).strip() if plate_kw else plate_stem(source),
        source=src,
        epoch=epoch,
        lat_deg=site.get("SITELAT"),
        lon_deg=site.get("SITELONG"),
        height_m=_number(src, "SITEELEV", k["SITEELEV"], -500, 9000) if "SITEELEV" in k else None,
        telescop=str(k["TELESCOP"]).strip() if "TELESCOP" in k else None,
    )
    if image:
        meta.pixsize_um, how = _pixel_size(k, src)
        if meta.pixsize_um is None and not scan_only:
            raise PlateError(src, "missing keyword PIXSIZE1 (or SCANRES1): the scan's pixel size is needed")
        if how:
            used["PIXSIZE1"] = used["PIXSIZE2"] = how
    if "OBJCTAZ" in k or "OBJCTALT" in k:
        if not ("OBJCTAZ" in k and "OBJCTALT" in k):
            raise PlateError(src, "OBJCTAZ and OBJCTALT must be given together")
        meta.axis_az_deg = _number(src, "OBJCTAZ", k["OBJCTAZ"], -360, 360) % 360.0
        meta.axis_alt_deg = _number(src, "OBJCTALT", k["OBJCTALT"], -90, 90)
        used["OBJCTAZ"] = used["OBJCTALT"] = "OBJCTAZ/OBJCTALT"
    meta.ra_deg, meta.dec_deg, how = _centre(k, src, epoch)
    if how:
        used["RA"], used["DEC"] = how
    meta.c_mm_approx, how = _camera_constant(k, src)
    if how:
        used["c_mm"] = how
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
    meta.keyword_sources = {kw: how for kw, how in used.items() if how}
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


_SEXAGESIMAL = re.compile(r"^[-+]?[0-9]+(?::[0-9]+)+(?:\.[0-9]*)?$")


class _SidecarLoader(_ProjectLoader):
    """The project's YAML loader (``pipeline.config``) that keeps ``13:03:51`` as text: YAML 1.1 would read
    it as the base-60 integer 47031, and an archive's sexagesimal angles and recorded times are written so."""


_SidecarLoader.yaml_implicit_resolvers = {
    ch: ([("tag:yaml.org,2002:str", _SEXAGESIMAL)] if ch in "+-0123456789" else []) + list(resolvers)
    for ch, resolvers in _ProjectLoader.yaml_implicit_resolvers.items()}


def _sidecar(path: Path, required: bool) -> dict:
    side = path.with_name(plate_stem(path) + ".yaml")
    if not side.is_file():
        if required:
            raise PlateError(path, f"the keywords' sidecar {side.name} is missing")
        return {}
    try:
        data = yaml.load(side.read_text(), Loader=_SidecarLoader) or {}  # noqa: S506 - a SafeLoader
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


BITPIX_DTYPES = {8: np.uint8, 16: np.int16, 32: np.int32, 64: np.int64, -32: np.float32, -64: np.float64}


class _Decompressed:
    """The stored pixels of a tile-compressed image HDU (``.fits.fz``), decompressed whole at the first read.

    A compressed HDU cannot be memory-mapped; astropy decompresses all its tiles at once (faster
    than section by section for detection's overlapping windows) and keeps the array, so the
    scan is decompressed once, and only when a pixel is read. Shape and dtype come from the header.
    """

    def __init__(self, hdu, path):
        self._hdu, self._path, self._data = hdu, path, None
        h = hdu.header
        self.shape = (int(h["NAXIS2"]), int(h["NAXIS1"]))
        self.dtype = np.dtype(BITPIX_DTYPES[int(h["BITPIX"])])

    def __getitem__(self, key):
        if self._data is None:
            try:
                data = np.asarray(self._hdu.data)
            except (OSError, ValueError, TypeError, KeyError, fits.VerifyError) as exc:
                why = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
                raise PlateError(self._path, f"cannot decompress the tile-compressed image ({why})") from None
            if data.shape != self.shape:
                raise PlateError(self._path, f"the compressed image is {data.shape}, its header says {self.shape}")
            self._data = data if data.dtype == self.dtype else data.astype(self.dtype)
        return self._data[key]


def _image_hdu(hdul):
    """The first HDU holding a 2-D image (primary, image extension or compressed image), by its header alone."""
    for h in hdul:
        hd = h.header
        if h.is_image and hd.get("NAXIS", 0) == 2 and hd.get("NAXIS1", 0) > 0 and hd.get("NAXIS2", 0) > 0:
            return h
    return None


def open_fits_memmap(path):
    """The first 2-D image of a FITS file, scaled per slice, and its keywords.

    Plain FITS is memory-mapped; a tile-compressed image (``.fits.fz``, fpack's Rice or any
    compression astropy reads) is decompressed once, at the first pixel read (:class:`_Decompressed`).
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
        hdu = _image_hdu(hdul)
        if hdu is None:
            hdul.close()
            raise PlateError(path, "no 2-D image in the primary or any image HDU")
        header = dict(hdu.header)  # a damaged card raises here (VerifyError), not at open
        if hdu is not hdul[0]:
            header = {**dict(hdul[0].header), **header}
        raw = _Decompressed(hdu, path) if isinstance(hdu, fits.CompImageHDU) else hdu.data
        img = ScaledImage(raw, hdu.header.get("BZERO", 0.0), hdu.header.get("BSCALE", 1.0))
    except (OSError, ValueError, TypeError, KeyError, fits.VerifyError) as exc:
        why = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise PlateError(path, f"cannot read FITS ({why})") from None
    img._hdul = hdul
    return img, header


def read_plate(path, *, scan_only: bool = False) -> Plate:
    """Read a plate file of any supported kind with its keywords.

    ``scan_only``: a scan read for detection alone; no keyword is required (see
    :func:`parse_keywords`), a star list is refused.
    """
    path = Path(path)
    if not path.is_file():
        raise PlateError(path, "file not found")
    suffix = plate_suffix(path)
    if suffix in FITS_SUFFIXES:
        data, header = open_fits_memmap(path)  # memory-mapped: detection reads it tile by tile
        keys = {**{k: header[k] for k in KEYWORDS + ARCHIVE_KEYWORDS if k in header},
                **_sidecar(path, required=False)}
        shutter = _fits_shutter(data._hdul, path)
        if shutter is not None and not any(str(k).upper() == "SHUTTER" for k in keys):
            keys["SHUTTER"] = shutter.tolist()
        return Plate(meta=parse_keywords(keys, path, image=True, scan_only=scan_only), kind="image", image=data)
    if suffix in (".tif", ".tiff"):
        import tifffile
        try:
            data = tifffile.imread(path)
        except Exception as exc:  # tifffile raises many kinds
            raise PlateError(path, f"cannot read TIFF ({exc})") from None
        if data.ndim != 2:
            raise PlateError(path, f"expected a 2-D grey-scale scan, got shape {data.shape}")
        return Plate(meta=parse_keywords(_sidecar(path, required=True), path, image=True, scan_only=scan_only),
                     kind="image", image=data)
    if suffix in LIST_SUFFIXES:
        if scan_only:
            raise PlateError(path, "not a scanned image (a star list needs no detection)")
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
        if np.any(np.abs(t_s) > MAX_T_S):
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
