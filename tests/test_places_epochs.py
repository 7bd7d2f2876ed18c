"""Observed places at per-image epochs: the vectorised call against a per-epoch loop and astropy."""
import numpy as np
import pytest
from astropy.time import Time, TimeDelta

from catalogs.build import build_hipparcos
from pipeline.places import Site, Weather, observed_places, observed_places_at, enu_vectors

SITE = Site(45.815, 15.982, 120.0)
WEATHER = Weather(1005.0, 14.0, 70.0, 0.45)


@pytest.fixture(scope="module")
def stars():
    hip = build_hipparcos()
    rng = np.random.default_rng(3)
    return hip.subset(np.sort(rng.choice(len(hip), 60, replace=False)))


def _sep_mas(e1, e2):
    return np.degrees(2 * np.arcsin(np.linalg.norm(e1 - e2, axis=-1) / 2)) * 3.6e6


def test_each_row_at_its_own_epoch_equals_one_call_per_epoch(stars):
    rng = np.random.default_rng(0)
    t0 = Time("1975-06-01T21:30:00", scale="utc")
    offsets = np.array([-30.0, -20.0, -10.0, 0.0, 10.0, 20.5])
    idx = rng.integers(0, len(stars), 300)
    dt = rng.choice(offsets, 300)
    op = observed_places_at(stars, idx, t0 + TimeDelta(dt, format="sec"), SITE, WEATHER)
    assert len(op) == 300 and np.array_equal(op.id, stars.id[idx])
    worst = 0.0
    for d in offsets:
        ref = observed_places(stars, t0 + TimeDelta(d, format="sec"), SITE, WEATHER)
        sel = dt == d
        worst = max(worst, _sep_mas(op.enu[sel], ref.enu[idx[sel]]).max())
        assert np.allclose(op.alt_deg[sel], ref.alt_deg[idx[sel]], rtol=0, atol=1e-12)
    assert worst < 1e-6                       # the same chain: identical to rounding
    # the Earth turns: 30 s apart a star has moved by about 15"/s * 30 s * cos(dec)
    e_a = observed_places_at(stars, [0], t0 - TimeDelta(15, format="sec"), SITE, WEATHER).enu
    e_b = observed_places_at(stars, [0], t0 + TimeDelta(15, format="sec"), SITE, WEATHER).enu
    cosd = np.cos(np.radians(stars.dec_deg[0]))
    assert _sep_mas(e_a, e_b)[0] / 1000 == pytest.approx(15.041 * 30 * cosd, rel=0.02)


def test_agrees_with_astropy_at_several_epochs(stars):
    import astropy.units as u
    from astropy.coordinates import AltAz, Distance, EarthLocation, SkyCoord

    cat = stars.subset(stars.plx_mas > 0)
    t0 = Time("2024-03-01T03:00:00", scale="utc")
    loc = EarthLocation.from_geodetic(SITE.lon_deg * u.deg, SITE.lat_deg * u.deg, SITE.height_m * u.m)
    idx_all, t_all, ref = [], [], []
    for d in (-45.0, 0.0, 61.0):
        t = t0 + TimeDelta(d, format="sec")
        sc = SkyCoord(ra=cat.ra_deg * u.deg, dec=cat.dec_deg * u.deg, distance=Distance(parallax=cat.plx_mas * u.mas),
                      pm_ra_cosdec=cat.pmra_masyr * u.mas / u.yr, pm_dec=cat.pmdec_masyr * u.mas / u.yr,
                      radial_velocity=cat.rv_kms * u.km / u.s,
                      obstime=Time(cat.epoch_jyear, format="jyear", scale="tt")).apply_space_motion(new_obstime=t)
        sc = SkyCoord(sc.data.without_differentials(), frame="icrs")
        aa = sc.transform_to(AltAz(obstime=t, location=loc, pressure=WEATHER.pressure_hpa * u.hPa,
                                   temperature=WEATHER.temperature_c * u.deg_C,
                                   relative_humidity=WEATHER.humidity_pct / 100, obswl=WEATHER.wavelength_um * u.um))
        idx_all.append(np.arange(len(cat)))
        t_all.append(np.full(len(cat), d))
        ref.append(enu_vectors(aa.az.deg, aa.alt.deg))
    idx, dt, ref = np.concatenate(idx_all), np.concatenate(t_all), np.concatenate(ref)
    op = observed_places_at(cat, idx, t0 + TimeDelta(dt, format="sec"), SITE, WEATHER)
    up = op.alt_deg > 20
    assert up.sum() > 20
    assert _sep_mas(op.enu, ref)[up].max() < 1.0


def test_scalar_epoch_and_shape_check(stars):
    t0 = Time("1975-06-01T21:30:00", scale="utc")
    a = observed_places_at(stars, [1, 2, 2], t0, SITE, WEATHER)
    b = observed_places(stars, t0, SITE, WEATHER)
    assert np.allclose(a.enu, b.enu[[1, 2, 2]], atol=1e-15)
    with pytest.raises(ValueError, match="3 star indices"):
        observed_places_at(stars, [1, 2, 3], t0 + TimeDelta([0, 1], format="sec"), SITE, WEATHER)
