"""Benchmark: observed places of Hipparcos stars, this pipeline's ERFA chain vs astropy's SkyCoord path.

    .venv/bin/python bench/places.py [--n 100000] [--n-astropy 20000] [--repeat 3]

Prints the time of ``pipeline.places.observed_places`` for ``--n`` stars
(best of ``--repeat``), the time of astropy's ``SkyCoord(...)
.apply_space_motion(...).transform_to(AltAz(...))`` on ``--n-astropy`` of
the same stars scaled to ``--n``, their ratio, and the largest difference
between the two directions above 20 deg altitude.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import pipeline  # noqa: E402,F401  (IERS settings)
import astropy.units as u  # noqa: E402
from astropy.coordinates import AltAz, Distance, EarthLocation, SkyCoord  # noqa: E402
from astropy.time import Time  # noqa: E402

from catalogs.build import build_hipparcos  # noqa: E402
from pipeline.places import Site, Weather, enu_vectors, observed_places  # noqa: E402


def astropy_altaz(cat, t, site, weather):
    """Observed az, alt (deg) by astropy's own path; stars without positive parallax at infinity."""
    plx = np.where(cat.plx_mas > 0, cat.plx_mas, np.nan)
    near = np.isfinite(plx)
    az = np.empty(len(cat))
    alt = np.empty(len(cat))
    loc = EarthLocation.from_geodetic(site.lon_deg * u.deg, site.lat_deg * u.deg, site.height_m * u.m)
    frame = AltAz(obstime=t, location=loc, pressure=weather.pressure_hpa * u.hPa,
                  temperature=weather.temperature_c * u.deg_C,
                  relative_humidity=weather.humidity_pct / 100.0, obswl=weather.wavelength_um * u.um)
    for mask, with_distance in ((near, True), (~near, False)):
        if not mask.any():
            continue
        c = cat.subset(mask)
        kw = dict(distance=Distance(parallax=c.plx_mas * u.mas)) if with_distance else {}
        sc = SkyCoord(ra=c.ra_deg * u.deg, dec=c.dec_deg * u.deg,
                      pm_ra_cosdec=c.pmra_masyr * u.mas / u.yr, pm_dec=c.pmdec_masyr * u.mas / u.yr,
                      radial_velocity=c.rv_kms * u.km / u.s,
                      obstime=Time(c.epoch_jyear, format="jyear", scale="tt"), **kw)
        moved = sc.apply_space_motion(new_obstime=t)
        moved = SkyCoord(moved.data.without_differentials(), frame="icrs")
        aa = moved.transform_to(frame)
        az[mask], alt[mask] = aa.az.deg, aa.alt.deg
    return az, alt


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100_000, help="stars for the pipeline")
    ap.add_argument("--n-astropy", type=int, default=20_000, help="stars for astropy (time scaled)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--epoch", default="1975-06-01T21:30:00")
    args = ap.parse_args(argv)

    import warnings

    warnings.filterwarnings("ignore", message=".*distance overridden.*")
    hip = build_hipparcos()
    rng = np.random.default_rng(0)
    cat = hip.subset(np.sort(rng.choice(len(hip), min(args.n, len(hip)), replace=False)))
    t = Time(args.epoch, scale="utc")
    site = Site(45.815, 15.982, 120.0)
    weather = Weather(1005.0, 14.0, 70.0, 0.45)

    observed_places(cat, t, site, weather)  # warm-up (IERS table load)
    best = np.inf
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        op = observed_places(cat, t, site, weather)
        best = min(best, time.perf_counter() - t0)

    na = min(args.n_astropy, len(cat))
    sub = cat.subset(slice(0, na))
    astropy_altaz(sub.subset(slice(0, 10)), t, site, weather)  # warm-up
    t0 = time.perf_counter()
    az, alt = astropy_altaz(sub, t, site, weather)
    t_astropy = (time.perf_counter() - t0) * len(cat) / na

    d_mas = np.degrees(2 * np.arcsin(np.linalg.norm(op.enu[:na] - enu_vectors(az, alt), axis=1) / 2)) * 3.6e6
    up = alt > 20
    print(f"pipeline.places.observed_places: {len(cat)} stars in {best:.3f} s")
    print(f"astropy SkyCoord path:           {na} stars in {t_astropy * na / len(cat):.3f} s "
          f"(scaled to {len(cat)}: {t_astropy:.3f} s)")
    print(f"ratio astropy / pipeline:        {t_astropy / best:.1f}")
    print(f"max difference above 20 deg:     {d_mas[up].max():.2e} mas ({up.sum()} stars); "
          f"above 0 deg: {d_mas[alt > 0].max():.2e} mas")
    return 0


if __name__ == "__main__":
    sys.exit(main())
