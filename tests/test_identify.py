"""Identification with an approximate axis: unknown swing and parity, spurious and missing stars."""
import numpy as np
import pytest

from pipeline import identify, model


def _sky(n, az, alt, rng, half_field_deg=24):
    up, vp, w = model.camera_frame(az, alt, 0.0)
    t = np.radians(half_field_deg) * np.sqrt(rng.uniform(0, 1, n))
    phi = rng.uniform(0, 2 * np.pi, n)
    e = np.cos(t)[:, None] * w + np.sin(t)[:, None] * (np.cos(phi)[:, None] * up + np.sin(phi)[:, None] * vp)
    return e / np.linalg.norm(e, axis=1, keepdims=True)


@pytest.mark.parametrize("parity,swing_deg", [(1, 0.0), (-1, 137.0), (1, 251.5)])
def test_identify_with_axis_two_degrees_off(parity, swing_deg):
    rng = np.random.default_rng(int(swing_deg) + 3)
    az, alt = np.radians(75.0), np.radians(58.0)
    e = _sky(1500, az, alt, rng)
    mag = rng.uniform(3, 9, len(e))
    truth = model.pack(az, alt, np.radians(swing_deg), 304.52, 0.02, -0.01, [1e-2, -2e-5, 2e-8])
    x, y = model.project(truth, e, parity, 7.0)
    on = (np.abs(x) < 90) & (np.abs(y) < 90)
    seen = on & (rng.uniform(size=len(e)) > 0.2)            # 20% of the catalogue stars not on the plate
    idx = np.flatnonzero(seen)
    xy = np.c_[x[idx], y[idx]] + rng.normal(0, 0.0015, (len(idx), 2))
    n_spur = len(idx) // 5                                     # 20% spurious images
    xy = np.r_[xy, rng.uniform(-90, 90, (n_spur, 2))]
    flux = np.r_[10 ** (-0.4 * mag[idx]), rng.uniform(0, 1, n_spur) * 10 ** (-0.4 * 8)]
    true_cat = np.r_[idx, np.full(n_spur, -1)]
    res = identify.identify(xy, e, mag, c_mm=304.5, half_plate_mm=(90, 90),
                            axis_az_deg=75.0 + 1.6, axis_alt_deg=58.0 - 1.2, det_flux=flux)
    assert res.parity == parity
    assert np.all(true_cat[res.det_index] == res.cat_index)    # never wrong
    assert len(res.det_index) >= 0.97 * len(idx)               # nearly all real stars found
    assert abs(np.degrees(res.params[2]) - swing_deg) % 360 < 0.05


def test_noise_field_is_refused():
    rng = np.random.default_rng(1)
    az, alt = np.radians(10.0), np.radians(70.0)
    e = _sky(800, az, alt, rng)
    mag = rng.uniform(3, 9, len(e))
    xy = rng.uniform(-90, 90, (600, 2))
    with pytest.raises(identify.IdentificationError):
        identify.identify(xy, e, mag, c_mm=304.5, half_plate_mm=(90, 90), axis_az_deg=10, axis_alt_deg=70,
                          det_flux=rng.uniform(size=600))
