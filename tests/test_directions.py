"""Directions on an oriented plate: inverse model round trips, inverse chain vs astropy, derivatives vs differences."""
import warnings

import numpy as np
import pytest
from astropy import units as u
from astropy.coordinates import ICRS, AltAz, EarthLocation, SkyCoord
from astropy.time import Time
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline import directions, model, places

TERMS = ("decentering", "affinity", "symmetry_point")
SITE = places.Site(46.8772, 7.4652, 951.3)
WEATHER = places.Weather(905.0, 7.0, 70.0, 0.45)
EPOCH = Time("1976-03-05T21:30:00", scale="utc")


def _params(parity=-1):
    """All plate terms on, sizeable: decentering 0.4 um/cm^2, affinity 3e-4, symmetry point 80 um off."""
    return np.r_[np.radians([123.0, 62.0, 37.0]), 100.02, 0.021, -0.013, 0.15, -2e-3, 0.4, -0.3, 3.0, -2.0,
                 0.08, -0.05]


def _plate(params=None, parity=-1, cov=None):
    p = _params() if params is None else params
    return directions.OrientedPlate(params=p, cov=np.eye(len(p)) * 1e-10 if cov is None else cov,
                                    names=model.Layout(5, TERMS).names, terms=TERMS, parity=parity, R_cm=2.5,
                                    epoch=EPOCH, site=SITE, weather=WEATHER, half_format_mm=(30.0, 30.0),
                                    rho_max_cm=4.0)


def _grid(n=15, half=30.0):
    g = np.linspace(-half, half, n)
    x, y = np.meshgrid(g, g)
    return x.ravel(), y.ravel()


@pytest.mark.parametrize("parity", [1, -1])
def test_round_trip_plate_to_direction_and_back_every_term(parity):
    p = _params()
    x, y = _grid()
    e = directions.plate_to_enu(x, y, p, parity, 2.5, TERMS)
    xb, yb = model.project(p, e, parity, 2.5, None, TERMS)
    assert np.abs(xb - x).max() < 1e-6 and np.abs(yb - y).max() < 1e-6
    assert np.abs(xb - x).max() < 1e-9          # in fact to rounding
    # and the other way: directions -> plate -> directions
    xi, eta = model.invert_to_ideal(x, y, p, parity, 2.5, terms=TERMS)
    xf, yf = model.ideal_to_plate(xi, eta, p, parity, 2.5, None, TERMS)
    assert np.abs(xf - x).max() < 1e-10


def test_inverse_jacobians_against_finite_differences():
    p = _params()
    x, y = _grid(7, 28.0)
    e = directions.plate_to_enu(x, y, p, -1, 2.5, TERMS)
    Minv, G = directions.inverse_jacobians(e, p, -1, 2.5, TERMS)
    az, alt = places.enu_to_azalt(e)
    t_az, t_alt = directions.tangent_basis(az, alt)

    def theta_change(e2):
        d = e2 - e
        return np.stack([(d * t_az).sum(-1), (d * t_alt).sum(-1)], -1)

    h = 1e-4  # mm
    for j, (dx, dy) in enumerate(((h, 0), (0, h))):
        num = (theta_change(directions.plate_to_enu(x + dx, y + dy, p, -1, 2.5, TERMS))
               - theta_change(directions.plate_to_enu(x - dx, y - dy, p, -1, 2.5, TERMS))) / (2 * h)
        assert np.abs(Minv[:, :, j] - num).max() < 1e-6 * np.abs(Minv).max()
    for k, name in enumerate(model.Layout(5, TERMS).names):
        hk = 1e-7 if name in model.ANGLE_NAMES else 1e-5 * max(1.0, abs(p[k]))
        pp, pm = p.copy(), p.copy()
        pp[k] += hk
        pm[k] -= hk
        num = (theta_change(directions.plate_to_enu(x, y, pp, -1, 2.5, TERMS))
               - theta_change(directions.plate_to_enu(x, y, pm, -1, 2.5, TERMS))) / (2 * hk)
        scale = max(np.abs(num).max(), 1e-12)
        assert np.abs(G[:, :, k] - num).max() < 1e-5 * scale, name


def _altaz(t):
    loc = EarthLocation.from_geodetic(SITE.lon_deg * u.deg, SITE.lat_deg * u.deg, SITE.height_m * u.m)
    return AltAz(obstime=t, location=loc, pressure=WEATHER.pressure_hpa * u.hPa,
                 temperature=WEATHER.temperature_c * u.deg_C, relative_humidity=WEATHER.humidity_pct / 100,
                 obswl=WEATHER.wavelength_um * u.um)


def _astropy_icrs(az_deg, alt_deg, t):
    c = SkyCoord(az=az_deg * u.deg, alt=alt_deg * u.deg, frame=_altaz(t)).transform_to(ICRS())
    return c.ra.deg, c.dec.deg


def test_inverse_chain_against_astropy_below_1_mas():
    """astropy's AltAz -> ICRS takes erfa.atoiq's approximate inverse refraction (2 mas at 15 deg, 0.6 mas
    at 20 deg); ours iterates it to exactness, so against astropy's inverse < 1 mas above 20 deg, and
    astropy's forward transform of our ICRS places returns the observed direction to 1e-3 mas everywhere."""
    rng = np.random.default_rng(5)
    az, alt = rng.uniform(0, 360, 300), rng.uniform(15, 89, 300)
    t = Time("2024-03-01T03:00:00", scale="utc")   # inside astropy's IERS table
    ra, dec = places.observed_to_icrs(az, alt, t, SITE, WEATHER)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ra_a, dec_a = _astropy_icrs(az, alt, t)
        frame = _altaz(t)
        back = SkyCoord(ra * u.deg, dec * u.deg).transform_to(frame)
        sep_fwd = back.separation(SkyCoord(az * u.deg, alt * u.deg, frame=frame)).to_value(u.mas)
    sep_mas = SkyCoord(ra * u.deg, dec * u.deg).separation(SkyCoord(ra_a * u.deg, dec_a * u.deg)).to_value(u.mas)
    assert sep_mas[alt > 20].max() < 1.0
    assert sep_fwd.max() < 1e-3


def test_per_direction_epochs_equal_one_epoch_each():
    az, alt = np.array([10.0, 200.0, 300.0]), np.array([40.0, 60.0, 80.0])
    t_s = np.array([0.0, 30.0, 120.5])
    epochs = EPOCH + t_s * u.s
    ra, dec = places.observed_to_icrs(az, alt, epochs, SITE, WEATHER)
    for i in range(3):
        r1, d1 = places.observed_to_icrs(az[i], alt[i], epochs[i], SITE, WEATHER)
        assert abs(ra[i] - r1) * 3.6e6 < 1e-3 and abs(dec[i] - d1) * 3.6e6 < 1e-3
    # the Earth turns 15.04 arcsec of apparent RA per second under a fixed direction (ICRS RA differs by
    # the precession since J2000, a rotation about a tilted pole: a few arcsec of 1812 at this declination)
    ra0, _ = places.observed_to_icrs(az, alt, EPOCH, SITE, WEATHER)
    assert abs((ra[2] - ra0[2]) * 3600 - 120.5 * 15.041) < 5.0
    assert abs(ra[0] - ra0[0]) * 3.6e6 < 1e-3


def test_sky_jacobian_against_differences_and_measured_directions():
    plate = _plate()
    x, y = _grid(5, 25.0)
    d = directions.measure(plate, x, y, 2.0, 2.0)
    # d(ra cos dec, dec)/d(x, y) by differences of the whole chain
    h = 1e-3
    dxp = directions.measure(plate, x + h, y, 2.0, 2.0)
    dxm = directions.measure(plate, x - h, y, 2.0, 2.0)
    num_ra = (np.remainder(dxp.ra_deg - dxm.ra_deg + 180, 360) - 180) * np.cos(np.radians(d.dec_deg)) / (2 * h)
    num_dec = (dxp.dec_deg - dxm.dec_deg) / (2 * h)
    # measurement block with sigma_y -> 0 is J[:,0] J[:,0]' sigma_x^2
    d1 = directions.measure(plate, x, y, 2.0, 1e-9)
    jx = np.sqrt(d1.cov_meas_radec[:, 0, 0]) / 2e-3          # |d(ra cos dec)/dx| rad/mm
    jy = np.sqrt(d1.cov_meas_radec[:, 1, 1]) / 2e-3
    assert np.allclose(jx, np.abs(np.radians(num_ra)), rtol=1e-5)
    assert np.allclose(jy, np.abs(np.radians(num_dec)), rtol=1e-5)
    # round trip: the ICRS place back through the forward chain lands on the image
    az2, alt2 = places.icrs_to_observed(d.ra_deg, d.dec_deg, EPOCH, SITE, WEATHER)
    xb, yb = plate.project(places.enu_vectors(az2, alt2))
    assert np.abs(xb - x).max() < 1e-6 and np.abs(yb - y).max() < 1e-6


def test_flags_outside_format_and_extrapolated():
    plate = _plate()
    d = directions.measure(plate, [0.0, 29.0, 31.0, 29.9], [0.0, 29.0, 0.0, -29.9])
    assert list(d.outside_format) == [False, False, True, False]
    assert list(d.extrapolated) == [False, True, False, True]   # rho 4.1 cm, 4.2 cm > 4.0 cm


@settings(max_examples=60, deadline=None)
@given(az=st.floats(0, 360), alt=st.floats(5, 90), swing=st.floats(0, 360), parity=st.sampled_from([1, -1]),
       A1=st.floats(-0.3, 0.3), A3=st.floats(-5e-3, 5e-3), P=st.floats(-1, 1), b=st.floats(-5, 5),
       s=st.floats(-0.2, 0.2))
def test_round_trip_any_orientation_and_terms(az, alt, swing, parity, A1, A3, P, b, s):
    p = np.r_[np.radians([az, alt, swing]), 100.0, 0.02, -0.01, A1, A3, P, -P / 2, b, -b / 3, s, -s]
    x, y = _grid(9, 30.0)
    e = directions.plate_to_enu(x, y, p, parity, 2.5, TERMS)
    xb, yb = model.project(p, e, parity, 2.5, None, TERMS)
    assert np.abs(xb - x).max() < 1e-9 and np.abs(yb - y).max() < 1e-9
