"""Variance components of the centroid errors: Monte Carlo against the truth and the reported errors; pooling;
a small-camera frame through the whole reduction."""
import numpy as np
import pytest

from pipeline import errormodel


def _problem(rng, n=300, u=8):
    A = rng.normal(0, 1, (n, u))
    s_formal = rng.uniform(0.1, 1.5, n)          # faint and bright stars: the two components separate
    return A, s_formal


def _monte_carlo(A, s, noise, rng, n, floor, k, rel, corr=None):
    """Estimates of n problems y = A x + noise(), fitted with the formal errors s: unbiased within the Monte
    Carlo's own error, and the reported standard errors match the scatter within ``rel``."""
    est = []
    for _ in range(n):
        y = A @ rng.normal(0, 1, A.shape[1]) + noise()
        x, *_ = np.linalg.lstsq(A / s[:, None], y / s, rcond=None)
        em = errormodel.estimate_components(y - A @ x, s, A, corr)
        assert em.converged
        est.append((em.s_floor_um, em.k, em.s_floor_std_um, em.k_std))
    est = np.array(est)
    assert abs(est[:, 0].mean() - floor) < 3 * est[:, 0].std() / np.sqrt(n) + 0.01
    assert abs(est[:, 1].mean() - k) < 3 * est[:, 1].std() / np.sqrt(n) + 0.005
    assert np.median(est[:, 2]) == pytest.approx(est[:, 0].std(), rel=rel)
    assert np.median(est[:, 3]) == pytest.approx(est[:, 1].std(), rel=rel)
    return y, em


def test_components_recovered_and_their_errors_honest():
    rng = np.random.default_rng(5)
    A, s = _problem(rng)
    floor, k = 0.4, 1.6
    sig = np.sqrt(floor**2 + k**2 * s**2)
    _monte_carlo(A, s, lambda: rng.normal(0, sig), rng, 150, floor, k, rel=0.25)


def _weighted_fit(A, y, var):
    """Residuals and redundancy numbers of the least-squares fit with variances ``var``."""
    w = 1.0 / var
    N = A.T @ (A * w[:, None])
    v = y - A @ np.linalg.solve(N, A.T @ (w * y))
    return v, 1.0 - np.einsum("ij,jk,ik->i", A, np.linalg.inv(N), A) * w


def test_the_components_converge_fast_to_the_fixed_point_and_to_its_boundary():
    """A floor small beside k's part (the multiplicative step took thousands of iterations): interior, each
    quadratic form equals its expectation; at the boundary (floor 0) k^2 is the one-component estimate."""
    rng = np.random.default_rng(3)
    n, u = 6000, 12
    A = rng.normal(0, 1, (n, u))
    s = rng.uniform(0.5, 2.0, n)
    # a "negative floor" (the scatter below k's part for the precise stars) puts the estimate at the boundary
    for floor2, boundary in ((0.3**2, False), (-0.3**2, True)):
        y = A @ rng.normal(0, 1, u) + rng.normal(0, np.sqrt(floor2 + s**2))
        x, *_ = np.linalg.lstsq(A / s[:, None], y / s, rcond=None)
        em = errormodel.estimate_components(y - A @ x, s, A)
        assert em.converged and em.iterations <= 25
        T = np.c_[np.ones(n), s**2]
        if boundary:
            assert em.s_floor_um < 1e-5
            v, r = _weighted_fit(A, y, s**2)
            assert em.k**2 == pytest.approx(np.sum(v**2 / s**2) / (n - u), rel=1e-8)
        else:
            assert em.s_floor_um > 0.05
            var = em.s_floor_um**2 + em.k**2 * s**2
            v, r = _weighted_fit(A, y, var)
            np.testing.assert_allclose((v**2 / var**2) @ T, (r / var) @ T, rtol=1e-7)


def test_equal_formal_errors_give_k_alone():
    rng = np.random.default_rng(1)
    A = rng.normal(0, 1, (200, 6))
    s = np.full(200, 0.5)
    y = rng.normal(0, 1.5, 200)
    x, *_ = np.linalg.lstsq(A, y, rcond=None)
    em = errormodel.estimate_components(y - A @ x, s, A)
    assert em.s_floor_um == 0.0 and em.notes
    # one component: k^2 is the variance factor v'Pv / (n - u) exactly
    v = y - A @ x
    assert em.k**2 == pytest.approx(np.sum((v / s) ** 2) / (200 - 6), rel=1e-6)


def test_pool_weights_by_standard_error():
    m = [{"source": "plate", "s_floor_um": 0.3, "s_floor_std_um": 0.1, "k": 1.0, "k_std": 0.1},
         {"source": "plate", "s_floor_um": 0.6, "s_floor_std_um": 0.2, "k": 2.0, "k_std": 0.2},
         {"source": "none"}]
    p = errormodel.pool(m)
    assert p["n_plates"] == 2
    assert p["s_floor_um"] == pytest.approx((0.3 / 0.01 + 0.6 / 0.04) / (1 / 0.01 + 1 / 0.04))
    assert p["k_std"] == pytest.approx(1 / np.sqrt(1 / 0.01 + 1 / 0.04))
    assert p["k_spread"] == pytest.approx(np.std([1.0, 2.0], ddof=1))
    em = errormodel.from_config({"s_floor_um": 0.3, "k": 2.0})
    assert em.sigma_um([0.4]) == pytest.approx([np.hypot(0.3, 0.8)])


def _frame(tmp_path, seed, jitter_px=0.06):
    from pipeline.config import load_camera
    from pipeline.simulate import smallcam

    cam = load_camera("cmos-35mm")
    rng = np.random.default_rng(seed)
    fr = {"depth_mag": 8.5, "fwhm_px": 1.4, "beta": 3.0, "coma_corner": 0.2, "sky_e": 30.0, "read_e": 3.0,
          "jitter_px": jitter_px}
    t = smallcam.draw_field(rng, cam, depth_mag=8.5, parity=1, A=[150.0])
    counts, _ = smallcam.render_frame(t["x_mm"], t["y_mm"], t["mag"], cam.plate_size_mm, rng, **fr)
    path = tmp_path / f"frame{seed}.fits"
    smallcam.write_fits(path, counts, t, 6.9, plate=f"frame{seed}")
    return path, cam


@pytest.mark.skipif(not __import__("pipeline.catalog", fromlist=["x"]).default_catalog_path().is_file(),
                    reason="catalogue not built")
def test_undersampled_moffat_frames_floor_found_and_model_holds_on_another_frame(tmp_path):
    """Frames with FWHM 1.4 px Moffat images and 0.06 px image motion: the formal errors fail the global test,
    the estimated floor is the image motion, and that model applied to another frame gives standardised
    residuals of RMS 0.9-1.1."""
    import dataclasses

    from pipeline.reduce import reduce_plate

    path, cam = _frame(tmp_path, 0)
    red = reduce_plate(path, camera=cam)
    em = red.solution["error_model"]
    assert em["source"] == "plate" and em["formal"]["variance_factor"] > 1.5 and em["formal"]["global_test"]["p"] < 1e-3
    assert abs(em["s_floor_um"] - 0.06 * 6.9) < 3 * em["s_floor_std_um"]
    assert em["converged"] and not any("error model" in w for w in red.solution["warnings"])
    assert 0.9 < em["modelled"]["rms_standardised"] < 1.1
    assert "sigma_model_x_um" in red.stars.colnames
    path2, _ = _frame(tmp_path, 1)
    cam2 = dataclasses.replace(cam, error_model={"s_floor_um": em["s_floor_um"], "k": em["k"]})
    em2 = reduce_plate(path2, camera=cam2).solution["error_model"]
    assert em2["source"] == "camera" and em2["formal"]["variance_factor"] > 1.5
    assert 0.9 < em2["modelled"]["rms_standardised"] < 1.1 and em2["modelled"]["global_test"]["p"] > 0.01


def test_pixel_phase_amplitude_and_its_error():
    rng = np.random.default_rng(8)
    est = []
    for _ in range(200):
        ph = rng.uniform(-0.5, 0.5, 300)
        s = rng.uniform(0.2, 0.6, 300)
        v = 0.1 * np.sin(2 * np.pi * ph) + rng.normal(0, s)
        est.append(errormodel.phase_bias(v, s, ph))
    a, std, t = np.array(est).T
    assert a.mean() == pytest.approx(0.1, abs=3 * a.std() / np.sqrt(len(a)))
    assert np.median(std) == pytest.approx(a.std(), rel=0.15)
    a0, _, t0 = errormodel.phase_bias(np.zeros(10) + 1e-9, np.ones(10), np.zeros(10))
    assert a0 == 0.0 and t0 == 0.0


def test_components_of_correlated_errors_recovered_and_honest():
    """Elongated images (formal ellipses up to 4:1 at any angle, corr_xy): the block estimator recovers the
    floor and k with honest errors, and at its fixed point the model's covariance gives v'Wv = n - u."""
    rng = np.random.default_rng(11)
    m, u = 250, 8
    A = rng.normal(0, 1, (2 * m, u))
    th, along = rng.uniform(0, np.pi, m), rng.uniform(0.2, 2.0, m)
    across = along * rng.uniform(0.25, 1.0, m)
    c, s_ = np.cos(th), np.sin(th)
    C = np.empty((m, 2, 2))
    C[:, 0, 0], C[:, 1, 1] = (along * c) ** 2 + (across * s_) ** 2, (along * s_) ** 2 + (across * c) ** 2
    C[:, 0, 1] = C[:, 1, 0] = (along**2 - across**2) * c * s_
    sx, sy = np.sqrt(C[:, 0, 0]), np.sqrt(C[:, 1, 1])
    r = C[:, 0, 1] / (sx * sy)
    floor, k = 0.4, 1.6
    L = np.linalg.cholesky(floor**2 * np.eye(2) + k**2 * C)
    s = np.r_[sx, sy]

    def noise():
        n = np.einsum("iab,ib->ia", L, rng.standard_normal((m, 2)))
        return np.r_[n[:, 0], n[:, 1]]

    y, em = _monte_carlo(A, s, noise, rng, 50, floor, k, rel=0.35, corr=r)
    # the fixed point: the last sample's model makes the variance factor of the correlated adjustment 1
    Sig = em.s_floor_um**2 * np.eye(2) + em.k**2 * C
    W = np.zeros((2 * m, 2 * m))
    i = np.arange(m)
    Wi = np.linalg.inv(Sig)
    W[i, i], W[m + i, m + i], W[i, m + i], W[m + i, i] = Wi[:, 0, 0], Wi[:, 1, 1], Wi[:, 0, 1], Wi[:, 1, 0]
    v = y - A @ np.linalg.solve(A.T @ W @ A, A.T @ W @ y)
    assert v @ W @ v == pytest.approx(2 * m - u, rel=1e-6)
    assert em.redundancy == pytest.approx(2 * m - u, rel=1e-9)


@pytest.mark.skipif(not __import__("pipeline.catalog", fromlist=["x"]).default_catalog_path().is_file(),
                    reason="catalogue not built")
def test_an_error_model_that_did_not_converge_makes_the_plate_suspect(tmp_path, monkeypatch):
    from functools import partial

    from pipeline.reduce import reduce_plate

    path, cam = _frame(tmp_path, 2)
    monkeypatch.setattr(errormodel, "estimate_components", partial(errormodel.estimate_components, max_iter=1))
    red = reduce_plate(path, camera=cam)
    assert red.solution["error_model"]["converged"] is False
    assert any("error model: the variance components did not converge" in w for w in red.solution["warnings"])
    assert red.solution["status"]["value"] == "suspect"


def test_pool_honest_by_monte_carlo():
    """300 series of 5 plates whose components scatter by their own standard errors about the camera's: the
    pooled components off the truth in their pooled standard errors, RMS within 0.8-1.25."""
    rng = np.random.default_rng(12)
    z = []
    for _ in range(300):
        sf_std, k_std = rng.uniform(0.02, 0.2, 5), rng.uniform(0.02, 0.2, 5)
        m = [{"source": "plate", "s_floor_um": 0.3 + rng.normal(0, a), "s_floor_std_um": a,
              "k": 1.4 + rng.normal(0, b), "k_std": b} for a, b in zip(sf_std, k_std)]
        p = errormodel.pool(m)
        z += [(p["s_floor_um"] - 0.3) / p["s_floor_std_um"], (p["k"] - 1.4) / p["k_std"]]
    rms = float(np.sqrt(np.mean(np.square(z))))
    assert 0.8 <= rms <= 1.25, rms


def test_pool_uses_the_components_correlation():
    """Plates whose floor and k errors are correlated (-0.8, as a floor and a scale traded against each other):
    the pooled pair off the truth, whitened by its reported covariance, RMS within 0.8-1.25 over 300 series."""
    rng = np.random.default_rng(5)
    z = []
    for _ in range(300):
        m = []
        for _ in range(5):
            a, b = rng.uniform(0.02, 0.2, 2)
            C = np.array([[a * a, -0.8 * a * b], [-0.8 * a * b, b * b]])
            sf, k = np.array([0.3, 1.4]) + rng.multivariate_normal([0, 0], C)
            m.append({"source": "plate", "s_floor_um": sf, "s_floor_std_um": a, "k": k, "k_std": b,
                      "corr_floor_k": -0.8})
        p = errormodel.pool(m)
        sa, sb, r = p["s_floor_std_um"], p["k_std"], p["corr_floor_k"]
        L = np.linalg.cholesky(np.array([[sa * sa, r * sa * sb], [r * sa * sb, sb * sb]]))
        z.append(np.linalg.solve(L, [p["s_floor_um"] - 0.3, p["k"] - 1.4]))
    rms = float(np.sqrt(np.mean(np.square(z))))
    assert 0.8 <= rms <= 1.25, rms
