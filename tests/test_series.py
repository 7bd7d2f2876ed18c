"""Series pooling: closed-form weighted mean, homogeneity test calibration, plate-to-plate variance."""
import numpy as np
import pytest

from pipeline import series


def _sol(name, A, cov, degree=None, camera="cam", R=7.0):
    degree = degree or 2 * len(A) + 1
    return {"plate": name, "camera": camera, "epoch_utc": f"1975-01-{len(name):02d}T00:00:00",
            "distortion": {"R_cm": R, "degree": degree, "fixed": False, "rho_max_cm": 12.0,
                           "trials": [{"degree": degree, "A": list(A), "A_cov": np.asarray(cov).tolist(),
                                       "A_std": np.sqrt(np.diag(cov)).tolist()}]}}


def test_pool_is_the_inverse_covariance_weighted_mean():
    C1, C2 = np.diag([1.0, 4.0]), np.array([[2.0, 0.5], [0.5, 1.0]])
    a1, a2 = np.array([1.0, 2.0]), np.array([3.0, -1.0])
    mean, cov = series.pool([a1, a2], [C1, C2])
    W = np.linalg.inv(C1) + np.linalg.inv(C2)
    assert np.allclose(cov, np.linalg.inv(W))
    assert np.allclose(mean, np.linalg.solve(W, np.linalg.inv(C1) @ a1 + np.linalg.inv(C2) @ a2))


def _series(rng, n, tau, sig=(1e-3, 1e-5)):
    truth = np.array([1e-2, -2e-5])
    sols = []
    for i in range(n):
        s = np.array(sig) * rng.uniform(0.5, 2.0)
        rho = 0.6
        C = np.array([[s[0] ** 2, rho * s[0] * s[1]], [rho * s[0] * s[1], s[1] ** 2]])
        a = truth + np.array(tau) * rng.normal(size=2) + rng.multivariate_normal([0, 0], C)
        sols.append(_sol(f"p{i:03d}", a, C))
    return sols


def test_homogeneity_test_accepts_at_its_level_without_variation():
    rng = np.random.default_rng(3)
    accepted = [series.pool_series(_series(rng, 12, (0.0, 0.0)))["homogeneity"]["homogeneous"] for _ in range(300)]
    rate = np.mean(accepted)
    assert abs(rate - 0.95) < 0.04, rate   # 300 series: binomial std 1.3%


def test_variation_is_detected_and_estimated():
    rng = np.random.default_rng(4)
    tau = (2e-3, 0.0)
    rejected, tau1 = [], []
    for _ in range(20):
        r = series.pool_series(_series(rng, 20, tau))
        rejected.append(not r["homogeneity"]["homogeneous"])
        tau1.append(np.sqrt(r["homogeneity"]["tau2"][0]))
    assert np.mean(rejected) > 0.95
    assert np.median(tau1) == pytest.approx(2e-3, rel=0.25)


def test_an_inconsistent_plate_is_flagged_with_its_reason():
    rng = np.random.default_rng(5)
    sols = _series(rng, 10, (0.0, 0.0))
    sols[3]["distortion"]["trials"][0]["A"] = [1e-2 + 0.02, -2e-5]      # 20 sigma off
    r = series.pool_series(sols)
    bad = next(p for p in r["plates"] if p["plate"] == "p003")
    assert not bad["used"] and "Mahalanobis" in bad["reason"]
    assert r["n_used"] == 9


def test_mixed_R_is_refused():
    rng = np.random.default_rng(6)
    sols = _series(rng, 3, (0, 0))
    sols[0]["distortion"]["R_cm"] = 6.0
    with pytest.raises(series.PipelineError, match="R_cm"):
        series.pool_series(sols)
