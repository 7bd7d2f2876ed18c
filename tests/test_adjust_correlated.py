"""The adjustment with correlated x, y errors (elongated images: a fixed camera's dashes, ``corr_xy``):
no correlation is the uncorrelated adjustment to the bit; with one, the figures are those of the full
2x2 covariance computed by hand, invariant under a rotation of the plate frame; a Monte Carlo of dashes
along the diurnal motion checks the reported errors against the scatter."""
import numpy as np
import pytest

from pipeline import adjust, model
from pipeline.trails import sets

R_CM = 7.0
C_MM = 304.5
LAT = np.radians(50.0)


def _truth(swing_deg=-20.0, A=(1.0e-2,)):
    return model.pack(np.radians(140.0), np.radians(45.0), np.radians(swing_deg), C_MM + 0.031, 0.021, -0.013, A)


def _directions(n, truth, rng, half_plate_mm=88.0):
    """Directions whose images fill a square plate of +-half_plate_mm (uniform on the plate)."""
    up, vp, w = model.camera_frame(*truth[:3])
    xi = rng.uniform(-half_plate_mm, half_plate_mm, n)
    eta = rng.uniform(-half_plate_mm, half_plate_mm, n)
    e = w * C_MM + xi[:, None] * up + eta[:, None] * vp
    return e / np.linalg.norm(e, axis=1, keepdims=True)


def _diurnal_angle(truth, e, parity):
    """Direction (rad, plate frame) in which each star's image moves with the sky's turning (latitude 50 deg)."""
    pole = np.array([0.0, np.cos(LAT), np.sin(LAT)])
    x0, y0 = model.project(truth, e, parity, R_CM)
    x1, y1 = model.project(truth, e + 1e-4 * np.cross(pole, e), parity, R_CM)
    return np.arctan2(y1 - y0, x1 - x0)


def _ellipses(theta, s_along_um, s_across_um):
    """(sigma_x, sigma_y, corr) of error ellipses with these axes (um), the long one at angle theta."""
    c, s = np.cos(theta), np.sin(theta)
    vxx = s_along_um**2 * c * c + s_across_um**2 * s * s
    vyy = s_along_um**2 * s * s + s_across_um**2 * c * c
    vxy = (s_along_um**2 - s_across_um**2) * c * s
    sx, sy = np.sqrt(vxx), np.sqrt(vyy)
    return sx, sy, vxy / (sx * sy)


def _noise_um(sx, sy, r, rng):
    """Correlated errors (N, 2), um, of covariance [[sx^2, r sx sy], [r sx sy, sy^2]]."""
    z1, z2 = rng.standard_normal((2, len(sx)))
    return np.c_[sx * z1, sy * (r * z1 + np.sqrt(1 - r * r) * z2)]


def _observe(truth, e, parity, sx, sy, r, rng):
    x, y = model.project(truth, e, parity, R_CM)
    n = _noise_um(sx, sy, r, rng) / 1000.0
    return adjust.Observations(x + n[:, 0], y + n[:, 1], sx, sy, e, r)


def _start(truth):
    p0 = truth.copy()
    p0[:3] += np.radians([0.3, -0.2, 0.5])
    p0[3], p0[4:6], p0[6:] = C_MM, 0.0, 0.0
    return p0


def _dense_covariance_mm2(obs):
    """The full (2N, 2N) covariance of the stacked (x..., y...) coordinates, mm^2."""
    n = len(obs)
    sx, sy = obs.sigma_x_um / 1000, obs.sigma_y_um / 1000
    C = np.diag(np.r_[sx**2, sy**2])
    i = np.arange(n)
    C[i, n + i] = C[n + i, i] = obs.corr_xy * sx * sy
    return C


def test_zero_correlation_is_the_uncorrelated_adjustment_to_the_bit():
    """corr_xy all zero (and None) give the same numbers bit for bit, snooping included."""
    rng = np.random.default_rng(3)
    truth = _truth(A=(1.0e-2, -2.0e-5))
    e = _directions(300, truth, rng)
    sx, sy = rng.uniform(1.0, 3.0, 300), rng.uniform(1.0, 3.0, 300)
    obs = _observe(truth, e, -1, sx, sy, np.zeros(300), rng)
    obs.x_mm[:6] += 0.02                                  # outliers: the snooping runs a few rounds
    plain = adjust.Observations(obs.x_mm, obs.y_mm, sx, sy, e)
    a = adjust.fit_plate(plain, _start(truth), -1, R_CM)
    b = adjust.fit_plate(obs, _start(truth), -1, R_CM)
    assert a.snooping_rounds >= 1 and not a.used[:6].any()
    for name in ("params", "cov", "used", "vx_um", "vy_um", "wx", "wy", "rx", "ry"):
        assert np.array_equal(getattr(a, name), getattr(b, name), equal_nan=True), name
    assert (a.variance_factor, a.dof, a.n_iter) == (b.variance_factor, b.dof, b.n_iter)
    k = np.arange(300) % 2
    ra = sets.fit_orientation_sets(plain, k, a.params, -1, R_CM, used=a.used)
    rb = sets.fit_orientation_sets(obs, k, a.params, -1, R_CM, used=a.used)
    assert ra == rb


def test_figures_are_those_of_the_full_covariance():
    """Solution, variance factor, covariance, redundancy and standardised residuals against the
    generalised least squares written out with the dense 2N x 2N covariance."""
    rng = np.random.default_rng(8)
    truth = _truth()
    n = 150
    e = _directions(n, truth, rng)
    sx, sy, r = _ellipses(rng.uniform(0, np.pi, n), rng.uniform(2.0, 5.0, n), rng.uniform(0.5, 1.0, n))
    obs = _observe(truth, e, 1, sx, sy, r, rng)
    assert np.median(np.abs(r)) > 0.5
    fit = adjust.fit_plate(obs, _start(truth), 1, R_CM, robust=False)
    Jx, Jy = model.jacobian(fit.params, e, 1, R_CM)
    J = np.r_[Jx, Jy]
    W = np.linalg.inv(_dense_covariance_mm2(obs))
    v = np.r_[fit.vx_um, fit.vy_um] / 1000.0
    N = J.T @ W @ J
    # the solution is the minimum of v' C^-1 v: the normal equations hold there
    step = np.linalg.solve(N, J.T @ W @ v)
    assert np.all(np.abs(step) < 1e-6 * fit.std)
    dof = 2 * n - len(truth)
    vf = float(v @ W @ v) / dof
    assert fit.dof == dof and fit.variance_factor == pytest.approx(vf, rel=1e-10)
    assert np.allclose(fit.cov, vf * np.linalg.inv(N), rtol=1e-7, atol=0)
    # each star's redundancy: the trace of its 2x2 block of R = I - J N^-1 J' W
    R = np.eye(2 * n) - J @ np.linalg.solve(N, J.T @ W)
    i = np.arange(n)
    assert np.allclose(fit.rx + fit.ry, R[i, i] + R[n + i, n + i], rtol=1e-8, atol=0)
    # and the standardised residuals decompose its v' C_i^-1 v
    Ci = _dense_covariance_mm2(obs)[np.ix_(np.r_[0, n], np.r_[0, n])]
    qi = v[[0, n]] @ np.linalg.solve(Ci, v[[0, n]])
    assert (fit.wx[0] ** 2 * fit.rx[0] + fit.wy[0] ** 2 * fit.ry[0]) * fit.variance_factor == pytest.approx(qi, rel=1e-9)
    # the same data with the correlation thrown away is another adjustment
    plain = adjust.fit_plate(adjust.Observations(obs.x_mm, obs.y_mm, sx, sy, e), _start(truth), 1, R_CM,
                             robust=False)
    assert abs(plain.value("c") - fit.value("c")) > 0.1 * fit.stddev("c")


def test_a_rotated_plate_frame_gives_the_same_adjustment():
    """The plate frame turned by 35 deg (the swing), every error ellipse turned with it: the same
    variance factor and camera constant; without the correlation the variance factor changes."""
    rng = np.random.default_rng(21)
    phi = np.radians(35.0)
    t1 = _truth(swing_deg=10.0)
    n = 200
    e = _directions(n, t1, rng)
    theta, s_along, s_across = rng.uniform(0, np.pi, n), np.full(n, 4.0), np.full(n, 1.0)
    # a larger swing turns the frame by -phi (parity +1): x' = R x with R = R(-phi), principal point too
    Rm = np.array([[np.cos(phi), np.sin(phi)], [-np.sin(phi), np.cos(phi)]])
    t2 = t1.copy()
    t2[2] += phi
    t2[4:6] = Rm @ t1[4:6]
    xy1 = np.c_[model.project(t1, e, 1, R_CM)]
    xy2 = np.c_[model.project(t2, e, 1, R_CM)]
    assert np.allclose(xy2, xy1 @ Rm.T, rtol=0, atol=1e-12)
    noise = _noise_um(*_ellipses(theta, s_along, s_across), rng) / 1000.0
    fits, plain = [], []
    for t, xy, ang, n_mm in ((t1, xy1, theta, noise), (t2, xy2, theta - phi, noise @ Rm.T)):
        sx, sy, r = _ellipses(ang, s_along, s_across)
        obs = adjust.Observations(xy[:, 0] + n_mm[:, 0], xy[:, 1] + n_mm[:, 1], sx, sy, e, r)
        fits.append(adjust.fit_plate(obs, _start(t), 1, R_CM, robust=False))
        plain.append(adjust.fit_plate(adjust.Observations(obs.x_mm, obs.y_mm, sx, sy, e), _start(t), 1, R_CM,
                                      robust=False))
    a, b = fits
    assert b.variance_factor == pytest.approx(a.variance_factor, rel=1e-9)
    assert b.value("c") == pytest.approx(a.value("c"), rel=0, abs=1e-10)
    assert np.degrees(b.params[2] - a.params[2]) == pytest.approx(35.0, abs=1e-9)
    assert np.allclose(b.params[4:6], Rm @ a.params[4:6], rtol=0, atol=1e-10)
    assert b.stddev("c") == pytest.approx(a.stddev("c"), rel=1e-8)
    assert abs(plain[1].variance_factor / plain[0].variance_factor - 1) > 0.02


def test_snooping_judges_a_star_by_its_error_ellipse():
    """Dashes along the diurnal motion (4:1, corr ~0.88): a star 6 sigma off across its dash is
    rejected, one 2.5 sigma off along it is kept; ignoring the correlation gets the first one wrong."""
    rng = np.random.default_rng(17)
    truth = _truth()
    e = _directions(300, truth, rng)
    theta = _diurnal_angle(truth, e, 1)
    sx, sy, r = _ellipses(theta, 4.0, 1.0)
    obs = _observe(truth, e, 1, sx, sy, r, rng)
    x, y = model.project(truth, e, 1, R_CM)
    across, along = 0, 1                  # placed off their true places by these errors alone
    for i, d_um in ((across, 6.0 * np.r_[-np.sin(theta[0]), np.cos(theta[0])]),
                    (along, 2.5 * 4.0 * np.r_[np.cos(theta[1]), np.sin(theta[1])])):
        obs.x_mm[i] = x[i] + d_um[0] / 1000
        obs.y_mm[i] = y[i] + d_um[1] / 1000
    fit = adjust.fit_plate(obs, _start(truth), 1, R_CM)
    assert not fit.used[across] and fit.used[along]
    assert np.sum(~fit.used) <= 3
    plain = adjust.fit_plate(adjust.Observations(obs.x_mm, obs.y_mm, sx, sy, e), _start(truth), 1, R_CM)
    assert plain.used[across]


def test_monte_carlo_of_dashes_along_the_diurnal_motion():
    """250 dashes 4:1 along the diurnal motion (corr 0.88, the dashes at ~45 deg to the axes), 200
    plates: (estimate - truth) / reported std of the orientation, c and the principal point has unit
    scatter, the variance factor ~1 with the spread of chi^2; the same data adjusted without the
    correlation scatter 1.7 - 2.2 times as much."""
    rng = np.random.default_rng(1)
    truth = _truth()
    e = _directions(250, truth, rng)
    sx, sy, r = _ellipses(_diurnal_angle(truth, e, 1), 4.0, 1.0)
    assert np.all(r > 0.85)
    idx = np.arange(6)                       # azimuth, altitude, swing, c, x0, y0
    z, est, est_plain, vf = [], [], [], []
    for _ in range(200):
        obs = _observe(truth, e, 1, sx, sy, r, rng)
        fit = adjust.fit_plate(obs, truth, 1, R_CM, robust=False)
        plain = adjust.fit_plate(adjust.Observations(obs.x_mm, obs.y_mm, sx, sy, e), truth, 1, R_CM, robust=False)
        z.append((fit.params[idx] - truth[idx]) / fit.std[idx])
        est.append(fit.params[idx])
        est_plain.append(plain.params[idx])
        vf.append(fit.variance_factor)
    z, vf = np.array(z), np.array(vf)
    ratio = np.std(est_plain, axis=0) / np.std(est, axis=0)
    print(f"pull std {np.round(z.std(axis=0), 3)}, variance factor {vf.mean():.4f} +- {vf.std():.4f}, "
          f"scatter without the correlation / with it {np.round(ratio, 2)}")
    assert np.all(np.abs(z.mean(axis=0)) < 3.5 / np.sqrt(200)), z.mean(axis=0)
    # the std of 200 standard-normal draws is known to 1/sqrt(400) = 5 %: allow 3 of that
    assert np.all(np.abs(z.std(axis=0) - 1) < 0.15), z.std(axis=0)
    dof = fit.dof
    assert abs(vf.mean() - 1) < 3.5 * np.sqrt(2 / dof / 200)
    assert vf.std() == pytest.approx(np.sqrt(2 / dof), rel=0.15)
    assert np.all(ratio > 1.4), ratio


@pytest.fixture(scope="module")
def dashes():
    """A plate of 300 dashes 4:1 along the diurnal motion, degree 5, and its adjustment."""
    rng = np.random.default_rng(30)
    truth = _truth(A=(1.0e-2, -2.0e-5))
    e = _directions(300, truth, rng)
    sx, sy, r = _ellipses(_diurnal_angle(truth, e, 1), 4.0, 1.0)
    obs = _observe(truth, e, 1, sx, sy, r, rng)
    return obs, adjust.fit_plate(obs, _start(truth), 1, R_CM, robust=False)


def test_the_other_adjustments_of_a_plate_weight_as_it_does(dashes):
    """One orientation set, a one-plate joint adjustment and the classical fair form re-adjust the same
    plate: each reproduces its solution, which holds only with the same (correlated) weights."""
    from pipeline import classical, joint

    obs, fit = dashes
    one = sets.fit_orientation_sets(obs, np.zeros(len(obs), int), fit.params, 1, R_CM)
    assert one["variance_factor"] == pytest.approx(fit.variance_factor, rel=1e-9)
    assert one["common"]["c"]["value"] == pytest.approx(fit.value("c"), abs=1e-10)
    assert one["common"]["c"]["std"] == pytest.approx(fit.stddev("c"), rel=1e-7)
    assert one["rms_um"] == pytest.approx(fit.rms_um, rel=1e-9)
    j = joint.joint_adjustment([joint.PlateData("p", obs, 1, fit.params[:6])], R_CM, 5, A0=fit.A)
    assert j.variance_factor == pytest.approx(fit.variance_factor, rel=1e-9)
    assert np.allclose(j.A, fit.A, rtol=1e-7, atol=0)
    assert np.allclose(j.A_cov, fit.A_cov, rtol=1e-6, atol=0)
    cmp = classical.compare_forms(obs, fit)
    assert cmp["fair"]["max_coordinate_difference_um"] < 1e-6


def test_a_fixed_distortion_moves_the_unknowns_as_the_covariance_says(dashes):
    """systematic_covariance's regression G = dp/dA of the correlated normal equations, against refits with
    the distortion held off by dA; solution_blocks' joint covariance adds the same part."""
    from pipeline import directions

    obs, free = dashes
    A = free.A
    held = adjust.fit_plate(obs, free.params[:6], 1, R_CM, A_fixed=A, robust=False)
    dA = np.array([0.0, 1.0e-6])
    moved = adjust.fit_plate(obs, held.params, 1, R_CM, A_fixed=A + dA, robust=False)
    G = adjust.systematic_covariance(obs, held, np.outer(dA, dA))
    dp = moved.params - held.params
    # to 0.5 %: G is of the Gauss-Newton normal matrix, without the residuals' second-order terms (without
    # the correlation it is off by up to a factor 6 here)
    assert np.allclose(np.outer(dp, dp), G, rtol=0.02, atol=0)
    C_A = np.diag([1e-10, 1e-12])
    block = directions.joint_covariance(held, obs, {"A": A.tolist(), "A_cov": C_A.tolist()})
    p = np.r_[0:6]
    assert np.allclose(np.asarray(block["matrix"])[np.ix_(p, p)] - held.cov,
                       adjust.systematic_covariance(obs, held, C_A), rtol=1e-9, atol=0)


def test_the_error_model_keeps_the_formal_correlation():
    """s_floor^2 I + k^2 C: the modelled sigmas of each coordinate and the correlation of the sum."""
    from pipeline import errormodel

    em = errormodel.ErrorModel(s_floor_um=0.8, k=1.3)
    sx, sy, r = np.array([4.0, 1.0]), np.array([1.0, 2.0]), np.array([0.9, -0.5])
    obs = adjust.Observations(np.zeros(2), np.zeros(2), sx, sy, np.zeros((2, 3)), r)
    m = errormodel.modelled(obs, em)
    assert np.allclose(m.sigma_x_um**2, 0.64 + 1.69 * sx**2) and np.allclose(m.sigma_y_um**2, 0.64 + 1.69 * sy**2)
    assert np.allclose(m.corr_xy * m.sigma_x_um * m.sigma_y_um, 1.69 * r * sx * sy)
    assert errormodel.modelled(adjust.Observations(*(obs.x_mm, obs.y_mm, sx, sy, obs.e)), em).corr_xy is None


def test_a_correlation_out_of_range_is_refused():
    with pytest.raises(ValueError, match="corr_xy must lie strictly between -1 and 1"):
        adjust.Observations(np.zeros(2), np.zeros(2), np.ones(2), np.ones(2), np.zeros((2, 3)), np.array([0.2, 1.0]))


def test_the_reduction_takes_corr_xy_from_the_star_table():
    from astropy.table import Table

    from pipeline.errors import PlateError
    from pipeline.reduce.plate import _correlation

    t = Table({"x_mm": [0.0, 1.0, 2.0], "corr_xy": [0.3, -0.8, 1.5]})
    assert np.array_equal(_correlation(t, np.array([1, 0]), "p.fits"), [-0.8, 0.3])
    assert _correlation(Table({"x_mm": [0.0]}), np.array([0]), "p.fits") is None
    with pytest.raises(PlateError, match="p.fits.*corr_xy must lie strictly between -1 and 1"):
        _correlation(t, np.array([2]), "p.fits")
