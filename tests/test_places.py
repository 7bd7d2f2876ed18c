"""Observed places: agreement with astropy, closed-form geometry, the inverse, refraction."""
import erfa
import numpy as np
import pytest

import pipeline  # noqa: F401  (IERS: no downloads)
import astropy.units as u
from astropy.coordinates import AltAz, Distance, EarthLocation, SkyCoord
from astropy.time import Time

from catalogs.build import build_hipparcos
from catalogs.query import angular_separation_deg
from pipeline.places import (
    Site, Weather, astrometry_context, enu_to_azalt, enu_vectors, icrs_to_observed,
    observed_places, observed_to_icrs, plate_weather, standard_pressure_hpa,
)

ZAGREB = Site(45.815, 15.982, 120.0)
LA_SILLA = Site(-29.2567, -70.7346, 2347.0)
GREENWICH = Site(51.4769, -0.0005, 46.0)

CASES = [  # (site, epoch, weather)
    (ZAGREB, "1975-06-01T21:30:00", Weather(1005.0, 14.0, 70.0, 0.45)),
    (LA_SILLA, "2024-03-01T03:00:00", Weather(standard_pressure_hpa(2347.0), 8.0, 20.0, 0.55)),
    (GREENWICH, "1999-12-31T23:00:00", Weather(1020.0, -2.0, 90.0, 0.45)),
]


@pytest.fixture(scope="module")
def stars():
    """~420 real Hipparcos stars: a random draw plus the 20 largest proper motions."""
    hip = build_hipparcos()
    rng = np.random.default_rng(1)
    pm = np.hypot(hip.pmra_masyr, hip.pmdec_masyr)
    sel = np.unique(np.r_[rng.choice(len(hip), 400, replace=False), np.argsort(-pm)[:20]])
    return hip.subset(sel)


def _astropy_altaz(cat, t, site, weather, with_distance=True):
    """astropy's reference path: SkyCoord space motion, then ICRS -> AltAz."""
    kw = dict(distance=Distance(parallax=cat.plx_mas * u.mas)) if with_distance else {}
    sc = SkyCoord(ra=cat.ra_deg * u.deg, dec=cat.dec_deg * u.deg,
                  pm_ra_cosdec=cat.pmra_masyr * u.mas / u.yr, pm_dec=cat.pmdec_masyr * u.mas / u.yr,
                  radial_velocity=cat.rv_kms * u.km / u.s,
                  obstime=Time(cat.epoch_jyear, format="jyear", scale="tt"), **kw)
    moved = sc.apply_space_motion(new_obstime=t)
    # positions only: transforming the velocities too changes nothing in az/alt
    moved = SkyCoord(moved.data.without_differentials(), frame="icrs")
    loc = EarthLocation.from_geodetic(site.lon_deg * u.deg, site.lat_deg * u.deg, site.height_m * u.m)
    frame = AltAz(obstime=t, location=loc, pressure=weather.pressure_hpa * u.hPa,
                  temperature=weather.temperature_c * u.deg_C,
                  relative_humidity=weather.humidity_pct / 100.0, obswl=weather.wavelength_um * u.um)
    aa = moved.transform_to(frame)
    return aa.az.deg, aa.alt.deg


def _sep_mas(e1, e2):
    return np.degrees(2 * np.arcsin(np.linalg.norm(e1 - e2, axis=-1) / 2)) * 3.6e6


@pytest.mark.parametrize("site,epoch,weather", CASES)
def test_agrees_with_astropy(stars, site, epoch, weather):
    cat = stars.subset(stars.plx_mas > 0)
    t = Time(epoch, scale="utc")
    op = observed_places(cat, t, site, weather)
    az, alt = _astropy_altaz(cat, t, site, weather)
    np.testing.assert_array_equal(op.id, cat.id)
    d = _sep_mas(op.enu, enu_vectors(az, alt))
    up = alt > 20
    assert up.sum() > 80
    assert d[up].max() < 1.0            # measured: < 3e-5 mas
    assert d[alt > 0].max() < 1.0


@pytest.mark.filterwarnings("ignore:.*distance overridden:erfa.ErfaWarning")  # astropy's pmsafe call
def test_nonpositive_parallax_is_at_infinity(stars):
    site, epoch, weather = CASES[0]
    t = Time(epoch, scale="utc")
    cat = stars.subset(slice(0, 60))
    cat.plx_mas = np.where(np.arange(len(cat)) % 2 == 0, -3.0, 0.0)
    op = observed_places(cat, t, site, weather)
    az, alt = _astropy_altaz(cat, t, site, weather, with_distance=False)
    assert np.all(np.isfinite(op.alt_deg))
    up = alt > 20
    assert _sep_mas(op.enu, enu_vectors(az, alt))[up].max() < 1.0


def test_proper_motion_and_parallax_matter(stars):
    """Barnard's star moves 10.36"/yr; Proxima's (HIP 70890) parallax is 0.77": both must show."""
    site, epoch, _ = CASES[0]
    t = Time(epoch, scale="utc")
    dry = Weather(0.0)   # no refraction, so that the shifts are not rescaled
    cat = stars.subset(np.isin(stars.id, [87937, 70890]))
    assert list(cat.id) == [70890, 87937]
    still = cat.subset(slice(None))
    still.pmra_masyr = np.zeros(2)
    still.pmdec_masyr = np.zeros(2)
    shift_mas = _sep_mas(observed_places(cat, t, site, dry).enu, observed_places(still, t, site, dry).enu)
    dt_yr = 1991.25 - t.tt.jyear
    pm_masyr = np.hypot(cat.pmra_masyr, cat.pmdec_masyr)
    np.testing.assert_allclose(shift_mas, pm_masyr * dt_yr, rtol=1e-3)
    # parallax: the star at infinity differs by up to plx * sin(angle to the Sun)
    far = cat.subset(slice(None))
    far.plx_mas = np.zeros(2)
    plx_shift_mas = _sep_mas(observed_places(cat, t, site, dry).enu, observed_places(far, t, site, dry).enu)
    assert np.all(plx_shift_mas <= cat.plx_mas * 1.02)
    assert plx_shift_mas[0] > 0.3 * cat.plx_mas[0]


def test_pole_and_east_point_closed_form():
    """No refraction: the CIP is at altitude = latitude, azimuth 0; hour angle -6 h on the
    celestial equator is the east point (az 90, alt 0). The remaining differences are
    polar motion and diurnal aberration (< 0.5")."""
    t = Time("1975-06-01T21:30:00", scale="utc")
    dry = Weather(0.0)
    for site in (ZAGREB, LA_SILLA):
        tdb = t.tdb
        astrom, _ = astrometry_context(t, site, dry)
        pole_ra, pole_dec, _ = erfa.atic13(0.0, np.pi / 2 * np.sign(site.lat_deg), tdb.jd1, tdb.jd2)
        az, alt = icrs_to_observed(np.degrees(pole_ra), np.degrees(pole_dec), t, site, dry)
        assert abs(alt - abs(site.lat_deg)) * 3600 < 0.5
        expected_az = 0.0 if site.lat_deg > 0 else 180.0
        assert abs((az - expected_az + 180) % 360 - 180) * 3600 * np.cos(np.radians(alt)) < 0.5
        # CIRS right ascension = local Earth rotation angle + 90 deg: hour angle -6 h
        east_ra, east_dec, _ = erfa.atic13(astrom["eral"] + np.pi / 2, 0.0, tdb.jd1, tdb.jd2)
        az, alt = icrs_to_observed(np.degrees(east_ra), np.degrees(east_dec), t, site, dry)
        assert abs(az - 90.0) * 3600 < 0.5 and abs(alt) * 3600 < 0.5


def test_enu_convention():
    e = enu_vectors([90.0, 0.0, 123.0, 180.0], [0.0, 0.0, 90.0, 30.0])
    np.testing.assert_allclose(e[0], [1, 0, 0], atol=1e-15)          # east
    np.testing.assert_allclose(e[1], [0, 1, 0], atol=1e-15)          # north
    np.testing.assert_allclose(e[2], [0, 0, 1], atol=1e-15)          # zenith
    np.testing.assert_allclose(e[3], [0, -np.sqrt(3) / 2, 0.5], atol=1e-15)  # south, 30 up
    az, alt = enu_to_azalt(enu_vectors([10.0, 350.0, 200.0], [-5.0, 45.0, 89.0]))
    np.testing.assert_allclose(az, [10.0, 350.0, 200.0], atol=1e-9)
    np.testing.assert_allclose(alt, [-5.0, 45.0, 89.0], atol=1e-12)


def test_observed_to_icrs_inverts_icrs_to_observed():
    rng = np.random.default_rng(3)
    ra = rng.uniform(0, 360, 3000)
    dec = np.degrees(np.arcsin(rng.uniform(-1, 1, 3000)))
    for site, epoch, weather in CASES:
        t = Time(epoch, scale="utc")
        az, alt = icrs_to_observed(ra, dec, t, site, weather)
        ra2, dec2 = observed_to_icrs(az, alt, t, site, weather)
        sep_mas = angular_separation_deg(ra, dec, ra2, dec2) * 3.6e6
        assert sep_mas[alt > 5].max() < 0.01
        assert sep_mas[alt > 20].max() < 0.01


@pytest.mark.parametrize("zd_deg,raytrace_arcsec,tol_arcsec", [
    (20.0, 21.19, 0.02), (45.0, 58.16, 0.03), (60.0, 100.51, 0.05), (70.0, 158.63, 0.07),
])
def test_refraction_against_raytrace(zd_deg, raytrace_arcsec, tol_arcsec):
    """Ray tracing through a model atmosphere (Hohenkerk & Sinclair 1985, as tabulated in
    the SOFA/ERFA refco notes): sea level, 1005 hPa, 7 C, 80 %, 0.574 um."""
    t = Time("2024-03-01T03:00:00", scale="utc")
    site = Site(50.0, 10.0, 0.0)
    alt = 90.0 - zd_deg
    ra, dec = observed_to_icrs(123.0, alt, t, site, Weather(1005.0, 7.0, 80.0, 0.574))
    _, alt_vacuum = icrs_to_observed(ra, dec, t, site, Weather(0.0))
    refraction_arcsec = (alt - alt_vacuum) * 3600
    assert refraction_arcsec == pytest.approx(raytrace_arcsec, abs=tol_arcsec)


def test_standard_pressure():
    assert standard_pressure_hpa(0.0) == pytest.approx(1013.25)
    # ICAO standard atmosphere tables: 898.76 hPa at 1000 m, 540.48 hPa at 5000 m
    assert standard_pressure_hpa(1000.0) == pytest.approx(898.76, abs=0.05)
    assert standard_pressure_hpa(5000.0) == pytest.approx(540.48, abs=0.1)


def test_plate_weather_defaults():
    w = plate_weather(Site(45.0, 16.0, 1000.0))
    assert (w.temperature_c, w.humidity_pct, w.wavelength_um) == (10.0, 50.0, 0.45)
    assert w.pressure_hpa == pytest.approx(898.76, abs=0.05)
    assert plate_weather(Site(45.0, 16.0, 1000.0), 950.0, -5.0, 20.0, 0.6) == Weather(950.0, -5.0, 20.0, 0.6)


def test_weather_validation():
    with pytest.raises(ValueError):
        Weather(-1.0)
    with pytest.raises(ValueError):
        Weather(1000.0, 10.0, 150.0)
    with pytest.raises(ValueError):
        Site(95.0, 0.0, 0.0)


def test_plates_before_1973_take_earth_orientation_from_iers_b(stars):
    """astropy's default table starts 1973-01-02 and holds UT1-UTC at its edge before that (0.8 s in 1966);
    the chain takes IERS-B there, and agrees with astropy's own path given the same table."""
    import warnings

    from astropy.utils import iers

    from pipeline import places

    t = Time("1966-10-19T23:19:21", scale="utc")
    b = iers.IERS_B.open()
    dut1, xp, yp = places.earth_orientation(t)
    assert dut1 == pytest.approx(b.ut1_utc(t).to_value("s"), abs=1e-9)
    assert abs(dut1 - 0.0115) < 1e-3                           # the IERS-B value, not the 1973 edge's 0.81 s
    assert xp == pytest.approx(b.pm_xy(t)[0].to_value("rad"))
    weather = Weather(1005.0, 5.0, 60.0, 0.45)
    cat = stars.subset(stars.plx_mas > 0)
    obs = observed_places(cat, t, ZAGREB, weather)
    with warnings.catch_warnings(), iers.earth_orientation_table.set(b):
        warnings.simplefilter("ignore")
        az, alt = _astropy_altaz(cat, t, ZAGREB, weather)
    up = obs.alt_deg > 20
    sep = angular_separation_deg(obs.az_deg, obs.alt_deg, az, alt)
    assert up.sum() > 20 and np.max(sep[up]) * 3.6e6 < 1.0   # mas
