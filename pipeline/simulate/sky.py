"""The simulator's sky: the catalogue of a field and observed places straight from astropy.

Observed directions come from astropy (``SkyCoord.apply_space_motion`` then
``transform_to(AltAz(...))`` with refraction), not from ``pipeline.places``,
which is tested against the same reference and must not share code with the
truth.
"""
from __future__ import annotations

import warnings
from functools import lru_cache
from pathlib import Path

import numpy as np
from erfa import ErfaWarning

import pipeline  # noqa: F401  (turns off IERS downloads before astropy.coordinates is used)
from pipeline.config import REPO
from pipeline.errors import ConfigError

DEFAULT_NPZ = REPO / "catalogs" / "data" / "hip2.npz"
MIN_PARALLAX_MAS = 1.0e-3  # non-positive parallaxes: put the star far away (effect < 1 uas)


@lru_cache(maxsize=4)
def _load_catalog(spec: str):
    """The catalogue and its cone index: 'hipparcos' (the built .npz if present) or a .npz path."""
    from catalogs.catalog import Catalog
    from catalogs.query import ConeIndex

    if spec == "hipparcos":
        if DEFAULT_NPZ.is_file():
            cat = Catalog.load(DEFAULT_NPZ)
        else:
            from catalogs.build import build_hipparcos
            cat = build_hipparcos()
    else:
        path = Path(spec)
        if not path.is_file():
            raise ConfigError(path, "catalogue file not found")
        cat = Catalog.load(path)
    return cat, ConeIndex(cat)


def resolve_catalog_spec(spec: str, base_dir: str | None = None) -> str:
    """'hipparcos' unchanged; a relative path taken against the config's folder, then the repo."""
    if spec == "hipparcos":
        return spec
    path = Path(spec)
    if not path.is_absolute():
        for base in ([Path(base_dir)] if base_dir else []) + [REPO]:
            if (base / path).is_file():
                return str((base / path).resolve())
    return str(path)


def _location(site: dict):
    import astropy.units as u
    from astropy.coordinates import EarthLocation

    return EarthLocation.from_geodetic(site["lon_deg"] * u.deg, site["lat_deg"] * u.deg,
                                       site["elevation_m"] * u.m)


def _altaz_frame(epoch, site: dict, weather: dict, wavelength_um: float):
    import astropy.units as u
    from astropy.coordinates import AltAz
    from astropy.time import Time

    return AltAz(obstime=Time(epoch, scale="utc"), location=_location(site),
                 pressure=weather["pressure_hpa"] * u.hPa,
                 temperature=weather["temperature_c"] * u.deg_C,
                 relative_humidity=weather["humidity_pct"] / 100.0,
                 obswl=wavelength_um * u.um)


def axis_radec(az_deg, alt_deg, epoch, site, weather, wavelength_um) -> tuple[float, float]:
    """ICRS (ra, dec) in degrees of an observed (refracted) direction, for the field's cone."""
    import astropy.units as u
    from astropy.coordinates import ICRS, SkyCoord

    frame = _altaz_frame(epoch, site, weather, wavelength_um)
    icrs = SkyCoord(az=az_deg * u.deg, alt=alt_deg * u.deg, frame=frame).transform_to(ICRS())
    return float(icrs.ra.deg), float(icrs.dec.deg)


def observed_az_alt(cat, epoch, site, weather, wavelength_um):
    """Observed (topocentric, apparent, refracted) azimuth and altitude of catalogue stars.

    Parameters
    ----------
    cat : catalogs.catalog.Catalog
    epoch : str
        ISO 8601 UTC.
    site : dict
        ``lat_deg``, ``lon_deg`` (east positive), ``elevation_m``.
    weather : dict
        ``pressure_hpa``, ``temperature_c``, ``humidity_pct``.
    wavelength_um : float

    Returns
    -------
    az_deg, alt_deg : ndarray
    """
    import astropy.units as u
    from astropy.coordinates import Distance, SkyCoord
    from astropy.time import Time
    from astropy.utils import iers

    from pipeline.places import eop_table_for

    if len(cat) == 0:
        return np.zeros(0), np.zeros(0)
    plx = np.where(np.isfinite(cat.plx_mas) & (cat.plx_mas > MIN_PARALLAX_MAS), cat.plx_mas, MIN_PARALLAX_MAS)
    rv = np.where(np.isfinite(cat.rv_kms), cat.rv_kms, 0.0)
    # one epoch per call: astropy wants a scalar obstime for the whole SkyCoord
    epochs = np.unique(cat.epoch_jyear)
    az = np.empty(len(cat))
    alt = np.empty(len(cat))
    frame = _altaz_frame(epoch, site, weather, wavelength_um)
    new_time = Time(epoch, scale="utc")
    for ep in epochs:
        sel = cat.epoch_jyear == ep
        coord = SkyCoord(ra=cat.ra_deg[sel] * u.deg, dec=cat.dec_deg[sel] * u.deg,
                         distance=Distance(parallax=plx[sel] * u.mas),
                         pm_ra_cosdec=np.nan_to_num(cat.pmra_masyr[sel]) * u.mas / u.yr,
                         pm_dec=np.nan_to_num(cat.pmdec_masyr[sel]) * u.mas / u.yr,
                         radial_velocity=rv[sel] * u.km / u.s,
                         obstime=Time(ep, format="jyear", scale="tt"))
        with warnings.catch_warnings(), iers.earth_orientation_table.set(eop_table_for(new_time)):
            # ERFA caps the space velocity of the far-away stand-ins for parallax <= 0 (its Note 6);
            # their directions are unaffected. Earth orientation: IERS-B before 1973, where astropy's
            # default table has none (pipeline.places.eop_table_for).
            warnings.simplefilter("ignore", ErfaWarning)
            aa = coord.apply_space_motion(new_obstime=new_time).transform_to(frame)
        az[sel] = aa.az.deg
        alt[sel] = aa.alt.deg
    return az, alt


def field_catalog(catalog_spec: str, ra_deg: float, dec_deg: float, radius_deg: float,
                  camera, epoch_jyear: float):
    """Catalogue stars in a cone (widened for proper motion to the plate epoch) that the camera's emulsion shows.

    ``mag`` is the emulsion magnitude and the cut the camera's ``mag_limit``
    (pipeline.catalog.field_stars: the reduction chooses its stars the same way).
    """
    from pipeline.catalog import field_stars

    _, index = _load_catalog(catalog_spec)
    return field_stars(index, ra_deg, dec_deg, radius_deg, camera, epoch_jyear=epoch_jyear)