"""Property tests of the camera model (hypothesis): identities that hold for every parameter value."""
import numpy as np
from hypothesis import given, settings, strategies as st

from pipeline import model

angles = st.floats(0.0, 2 * np.pi)
altitudes = st.floats(np.radians(10.0), np.radians(89.0))
c_mm = st.floats(50.0, 600.0)
R_cm = st.floats(0.5, 10.0)
coeffs = st.lists(st.floats(-1e-2, 1e-2), min_size=1, max_size=4)
small = settings(max_examples=60, deadline=None)


def directions(az, alt, swing, seed, half_field=0.15, n=40):
    """Unit vectors (N,3) within ``half_field`` (tangent) of the axis."""
    up, vp, w = model.camera_frame(az, alt, swing)
    t = np.random.default_rng(seed).uniform(-half_field, half_field, (n, 2))
    e = w + t[:, :1] * up + t[:, 1:] * vp
    return e / np.linalg.norm(e, axis=1, keepdims=True)


@small
@given(st.floats(0.0, 12.0), R_cm, coeffs)
def test_distortion_is_odd_and_zero_at_R(rho, R, A):
    assert np.isclose(model.radial_distortion_um(-rho, R, A), -model.radial_distortion_um(rho, R, A), atol=1e-12)
    assert abs(model.radial_distortion_um(R, R, A)) < 1e-9 * (1 + R ** (2 * len(A) + 1))
    assert model.radial_distortion_um(0.0, R, A) == 0.0


@small
@given(st.floats(0.0, 12.0), R_cm, coeffs)
def test_expanded_coefficients_give_the_same_curve(rho, R, A):
    a = model.expanded_coefficients(R, A)  # a1, a3, ...: dr = sum a_j rho^(2j+1)
    direct = sum(aj * rho ** (2 * j + 1) for j, aj in enumerate(a))
    assert np.isclose(direct, model.radial_distortion_um(rho, R, A), rtol=1e-9, atol=1e-9)


@small
@given(angles, altitudes, angles, c_mm, st.floats(-2, 2), st.floats(-2, 2), R_cm, coeffs, st.sampled_from([1, -1]),
       st.integers(0, 2**31))
def test_project_then_invert_is_the_ideal_image(az, alt, k, c, x0, y0, R, A, parity, seed):
    e = directions(az, alt, k, seed)
    # the inverse's regime (plate-model.md cameras): |dr| / r below 1e-4 over the field
    rho_max = c * 0.15 * np.sqrt(2) / 10
    rho = np.linspace(1e-3, rho_max, 50)
    rel = np.max(np.abs(model.radial_distortion_um(rho, R, A)) / (rho * 1e4))
    A = np.asarray(A) * (1e-4 / rel if rel > 1e-4 else 1.0)
    p = model.pack(az, alt, k, c, x0, y0, A)
    x, y = model.project(p, e, parity, R)
    xi, eta = model.invert_to_ideal(x, y, p, parity, R)
    xi0, eta0 = model.ideal_coordinates(e, az, alt, k, c)
    assert np.allclose(xi, xi0, atol=1e-9) and np.allclose(eta, eta0, atol=1e-9)


@small
@given(angles, altitudes, angles, st.floats(-np.pi, np.pi), c_mm, R_cm, coeffs, st.integers(0, 2**31))
def test_swing_rotates_the_image_rigidly(az, alt, k, dk, c, R, A, seed):
    """A change of swing is a rotation of the plate about the principal point: radii (and so dr) unchanged."""
    e = directions(az, alt, k, seed)
    p1, p2 = model.pack(az, alt, k, c, 0, 0, A), model.pack(az, alt, k + dk, c, 0, 0, A)
    x1, y1 = model.project(p1, e, 1, R)
    x2, y2 = model.project(p2, e, 1, R)
    cs, sn = np.cos(dk), np.sin(dk)
    assert np.allclose(x2, cs * x1 + sn * y1, atol=1e-9) and np.allclose(y2, -sn * x1 + cs * y1, atol=1e-9)
    assert np.allclose(np.hypot(x1, y1), np.hypot(x2, y2), atol=1e-9)


@small
@given(angles, altitudes, angles, c_mm, st.floats(-2, 2), st.floats(-2, 2), R_cm, coeffs, st.integers(0, 2**31))
def test_parity_mirrors_y_about_the_principal_point(az, alt, k, c, x0, y0, R, A, seed):
    e = directions(az, alt, k, seed)
    p = model.pack(az, alt, k, c, x0, y0, A)
    xp, yp = model.project(p, e, 1, R)
    xm, ym = model.project(p, e, -1, R)
    assert np.allclose(xp, xm, atol=1e-12) and np.allclose(yp - y0, -(ym - y0), atol=1e-9)


@small
@given(angles, altitudes, angles, c_mm, R_cm, coeffs, st.integers(0, 2**31))
def test_principal_point_translates(az, alt, k, c, R, A, seed):
    e = directions(az, alt, k, seed)
    x1, y1 = model.project(model.pack(az, alt, k, c, 0, 0, A), e, 1, R)
    x2, y2 = model.project(model.pack(az, alt, k, c, 1.5, -0.5, A), e, 1, R)
    assert np.allclose(x2 - x1, 1.5, atol=1e-12) and np.allclose(y2 - y1, -0.5, atol=1e-12)
