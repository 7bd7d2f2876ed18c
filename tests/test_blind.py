"""Blind identification: invariant codes, the index cache, both parities, the refusal of noise, the axis mode."""
import math

import numpy as np
import pytest
from astropy.time import Time

from catalogs.query import unit_vectors
from pipeline import blind, identify, model, places
from pipeline.catalog import default_catalog_path, open_catalog
from pipeline.config import camera_from_dict

pytestmark = pytest.mark.skipif(not default_catalog_path().is_file(), reason="catalogue not built")

MAG = 6.0
FOV = (30.0, 60.0)
CAM = camera_from_dict({"name": "blind-test", "c_mm": 60 / math.tan(math.radians(20)), "plate_size_mm": [120, 120],
                        "R_cm": 5.0, "mag_limit": MAG})
SITE = places.Site(-30.0, 20.0, 1500.0)
WEATHER = places.Weather(pressure_hpa=850.0)
EPOCH = Time("1978-05-02T22:30:00", scale="utc")


@pytest.fixture(scope="module")
def sky():
    cat, cone = open_catalog()
    index = blind.build_index(cat, mag_limit=MAG, fov_min_deg=FOV[0], fov_max_deg=FOV[1])
    return cat, cone, index


def _plate(cat, cone, az_deg, alt_deg, swing_deg, parity, rng, missing=0.3, spurious=0.3):
    """A star list of the test camera: the emulsion's stars, 30% of them lost, 30% of the entries spurious."""
    ra, dec = places.observed_to_icrs(az_deg, alt_deg, EPOCH, SITE, WEATHER)
    sub = cone.cone(float(ra), float(dec), 32.0, mag_max=MAG + 0.5)
    sub = sub.subset(blind.emulsion_magnitude(sub.mag, sub.bv) <= MAG)
    obs = places.observed_places(sub, EPOCH, SITE, WEATHER)
    truth = model.pack(math.radians(az_deg), math.radians(alt_deg), math.radians(swing_deg), CAM.c_mm * 1.002,
                       0.02, -0.01, [0.05, 0.0005])
    x, y = model.project(truth, obs.enu, parity, CAM.R_cm)
    on = np.flatnonzero((np.abs(x) < 60) & (np.abs(y) < 60) & (obs.enu @ model.camera_frame(*truth[:3])[2] > 0.5))
    seen = on[rng.uniform(size=len(on)) > missing]
    mag = blind.emulsion_magnitude(sub.mag, sub.bv)[seen]
    xy = np.c_[x[seen], y[seen]] + rng.normal(0, 0.002, (len(seen), 2))
    flux = 10 ** (-0.4 * mag) * np.exp(rng.normal(0, 0.1, len(seen)))
    n_sp = int(round(spurious / (1 - spurious) * len(seen)))
    xy = np.r_[xy, rng.uniform(-60, 60, (n_sp, 2))]
    flux = np.r_[flux, rng.choice(flux, n_sp)]                   # spurious images as bright as stars
    ids = np.r_[sub.id[seen], np.full(n_sp, -1)]
    return xy, flux, ids, truth


def test_emulsion_magnitude_closed_form():
    m = blind.emulsion_magnitude(np.array([5.0, 5.0, 7.0]), np.array([0.0, 1.0, np.nan]))
    assert np.allclose(m, [5.0 - 0.11, 5.0 + 0.8 - 0.11, 7.0 + 0.8 * 0.6 - 0.11])
    hp = blind.emulsion_magnitude(np.array([5.0]), np.array([1.5]), blind.Emulsion(0.0, 0.0))
    assert hp[0] == 5.0


def test_codes_invariant_under_rotation_scale_and_mirror():
    rng = np.random.default_rng(3)
    v = unit_vectors(rng.uniform(10, 14, 4), rng.uniform(-3, 1, 4))[None]
    c = blind.quad_codes(blind.edge_angles(v), 0.1)[0]
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))                 # any orthogonal matrix, proper or not
    for m in (q, q @ np.diag([1, -1, 1])):
        c2 = blind.quad_codes(blind.edge_angles((v[0] @ m.T)[None]), 0.1)[0]
        assert np.allclose(c2, c, atol=1e-12)
    e = blind.edge_angles(v)[0]
    assert c[:5].max() <= 1 and np.all(np.diff(c[:5]) >= 0) and np.isclose(c[5], 0.1 * np.log(e.max()))


def test_kabsch_recovers_rotation_and_mirror():
    rng = np.random.default_rng(5)
    p = rng.normal(size=(1, 6, 3))
    r, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    r *= np.sign(np.linalg.det(r))
    rot, d = blind.kabsch(p, p @ r.T)
    assert np.allclose(rot[0], r, atol=1e-12) and d[0] == 1
    _, d = blind.kabsch(p, (p * [1, -1, 1]) @ r.T)
    assert d[0] == -1


@pytest.mark.parametrize("parity,az,alt,swing", [(1, 120.0, 65.0, 10.0), (-1, 250.0, 55.0, 200.0),
                                                  (-1, 10.0, 80.0, 300.0)])
def test_blind_identifies_plate_without_axis(sky, parity, az, alt, swing):
    cat, cone, index = sky
    rng = np.random.default_rng(int(az))
    xy, flux, ids, truth = _plate(cat, cone, az, alt, swing, parity, rng)
    res = blind.identify_blind(xy, flux, catalog=cat, cone_index=cone, epoch_utc=EPOCH, site=SITE,
                               weather=WEATHER, camera=CAM, index=index)
    assert res.method == "blind" and res.parity == parity
    assert np.all(res.catalog.id[res.cat_index] == ids[res.det_index])      # never a wrong pair
    n_real = int((ids >= 0).sum())
    assert len(res.det_index) >= 0.95 * n_real
    assert res.log_odds > -math.log(1e-9) and res.false_alarm < 1e-9
    w_true = model.camera_frame(*truth[:3])[2]
    w_got = model.camera_frame(*res.params[:3])[2]
    assert math.degrees(math.acos(min(1.0, w_true @ w_got))) < 0.01
    assert abs((math.degrees(res.params[2] - truth[2]) + 180) % 360 - 180) < 0.02
    assert abs(res.params[3] - truth[3]) < 0.1
    d = res.to_dict()
    assert d["n_detections"] == len(xy) and d["n_unmatched"] == len(xy) - len(res.det_index)
    # the observed places handed over are those of the matched catalogue stars
    assert np.allclose(res.places.enu[res.cat_index], places.observed_places(
        res.catalog.subset(res.cat_index), EPOCH, SITE, WEATHER).enu)


def test_blind_agrees_with_axis_mode(sky):
    cat, cone, index = sky
    rng = np.random.default_rng(9)
    xy, flux, ids, truth = _plate(cat, cone, 200.0, 60.0, 77.0, 1, rng, missing=0.1, spurious=0.1)
    res = blind.identify_blind(xy, flux, catalog=cat, cone_index=cone, epoch_utc=EPOCH, site=SITE,
                               weather=WEATHER, camera=CAM, index=index)
    axis = identify.identify(xy, res.places.enu, res.places.mag, c_mm=CAM.c_mm, half_plate_mm=(60, 60),
                             axis_az_deg=202.0, axis_alt_deg=59.0, det_flux=flux, R_cm=CAM.R_cm)
    pairs_b = set(zip(res.det_index.tolist(), res.catalog.id[res.cat_index].tolist()))
    pairs_a = set(zip(axis.det_index.tolist(), res.catalog.id[axis.cat_index].tolist()))
    assert axis.parity == res.parity == 1
    assert len(pairs_a ^ pairs_b) <= 0.02 * len(pairs_a)


@pytest.mark.parametrize("kind", ["noise", "foreign"])
def test_noise_and_foreign_fields_are_refused(sky, kind):
    cat, cone, index = sky
    rng = np.random.default_rng(17)
    if kind == "noise":
        xy = rng.uniform(-60, 60, (150, 2))
        flux = rng.uniform(size=150)
    else:  # a real field squeezed 1.6 times along x: real density and brightness, patterns not in the sky
        xy, flux, _, _ = _plate(cat, cone, 40.0, 70.0, 0.0, 1, rng)
        xy = xy * [1 / 1.6, 1.0]
    with pytest.raises(identify.IdentificationError):
        blind.identify_blind(xy, flux, catalog=cat, cone_index=cone, epoch_utc=EPOCH, site=SITE,
                             weather=WEATHER, camera=CAM, index=index)


def test_index_cache_round_trip(sky, tmp_path):
    cat, _, index = sky
    path = index.save(tmp_path / "i.npz")
    again = blind.AsterismIndex.load(path).attach(cat)
    assert np.array_equal(again.codes, index.codes) and np.array_equal(again.quads, index.quads)
    assert again.meta["mag_limit"] == MAG and again.meta["levels_deg"] == index.meta["levels_deg"]
    assert np.allclose(again.ver_xyz, index.ver_xyz)
    p1 = blind.index_path(cat, mag_limit=MAG, fov_min_deg=30, fov_max_deg=60)
    p2 = blind.index_path(cat, mag_limit=MAG, fov_min_deg=30, fov_max_deg=60, emulsion=blind.Emulsion(0.0, 0.0))
    assert p1 != p2 and p1.parent.name == "data"
