"""Error propagation of the camera model's derived curves (pure functions of the covariance)."""
from __future__ import annotations

import numpy as np


def distortion_gradient(rho_cm, R_cm, n_coefficients: int) -> np.ndarray:
    """d dr / d A_j at each radius: ``rho (rho^2 - R^2) rho^(2j)``, shape (len(rho), n), um per unit of A_j."""
    rho = np.asarray(rho_cm, float)
    return np.stack([rho * (rho**2 - R_cm**2) * rho ** (2 * j) for j in range(n_coefficients)], axis=-1)


def distortion_band_um(rho_cm, R_cm, A_cov):
    """1-sigma band of dr(rho) from the covariance of A (plate-model.md's A1, A3, ...), um.

    ``sqrt(g' C g)`` with ``g`` the gradient of dr with respect to A at each
    radius: the band is zero at rho = 0 and at rho = R, where the decorrelated
    form pins dr to zero whatever the coefficients.
    """
    rho = np.asarray(rho_cm, float)
    C = np.atleast_2d(np.asarray(A_cov, float)) if np.size(A_cov) else np.zeros((0, 0))
    n = len(C)
    if n == 0:
        return np.zeros_like(rho)
    G = distortion_gradient(rho, R_cm, n)
    return np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", G, C, G), 0.0))
