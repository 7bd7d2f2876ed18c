"""Joint fits of two Gaussians of a known shape plus a common sky: the model of a close pair.

The solver is the batched Levenberg-Marquardt of :mod:`.centroid`.
"""
from __future__ import annotations

import numpy as np

from pipeline.detect.centroid import covariance, levenberg_marquardt

N_PAIR = 7   # x1, y1, A1, x2, y2, A2, B


def _pair_model(p, abc, d1):
    """Model (n, s*s) and transposed Jacobian (n, 7, s*s) of two Gaussians of shape ``abc`` plus a constant."""
    n = p.shape[0]
    a, b, c = (abc[:, i, None, None] for i in range(3))
    m = np.broadcast_to(p[:, 6, None, None], (n, d1.size, d1.size)).copy()
    Jt = np.empty((n, N_PAIR, d1.size, d1.size))
    for k in (0, 3):
        ux = d1[None, None, :] - p[:, k, None, None]
        uy = d1[None, :, None] - p[:, k + 1, None, None]
        e = np.exp(-0.5 * np.minimum(a * ux * ux + 2.0 * b * ux * uy + c * uy * uy, 160.0))
        ae = p[:, k + 2, None, None] * e
        m += ae
        Jt[:, k] = ae * (a * ux + b * uy)
        Jt[:, k + 1] = ae * (b * ux + c * uy)
        Jt[:, k + 2] = e
    Jt[:, 6] = 1.0
    return m.reshape(n, -1), Jt.reshape(n, N_PAIR, -1)


def fit_psf_pairs(stamps, weight, p0, abc, n_iter=12):
    """Batched Levenberg-Marquardt fit of two Gaussians of a known shape plus a common constant.

    The deblending model of a close pair: both images have the PSF shape
    ``abc = (a, b, c)`` (inverse covariance, as in :func:`fit_gaussians`);
    positions, amplitudes and the sky are free.

    Parameters
    ----------
    stamps, weight : ndarray, shape (n, s, s)
        Pixel values (stars positive) and the 0/1 mask of the pixels used.
    p0 : ndarray, shape (n, 7)
        Start ``(x1, y1, A1, x2, y2, A2, B)``, offsets from the stamp centre in pixels.
    abc : ndarray, shape (n, 3)
        The fixed shape, px^-2.
    n_iter : int

    Returns
    -------
    p : ndarray (n, 7)
    cov : ndarray (n, 7, 7)
        Covariance scaled by the residual variance of each stamp.
    chi2 : ndarray (n,)
        Sum of squared residuals over the used pixels (image units squared).
    ok : ndarray of bool (n,)
        Positive amplitudes, both images on the stamp, invertible normal matrix.
    """
    n, s, _ = stamps.shape
    half = (s - 1) // 2
    d1 = np.arange(-half, half + 1, dtype=float)
    w = weight.reshape(n, -1).astype(float)
    data = stamps.reshape(n, -1).astype(float)
    abc = np.asarray(abc, dtype=float)
    p = np.array(p0, dtype=float)

    def evaluate(q, ia):
        m, J = _pair_model(q, abc[ia], d1)
        J *= w[ia, None, :]
        r = (data[ia] - m) * w[ia]
        return J, r, np.einsum("np,np->n", r, r)

    def valid(q):
        return ((q[:, 2] > 0) & (q[:, 5] > 0) & np.all(np.abs(q[:, [0, 1, 3, 4]]) < half, axis=1)
                & np.all(np.isfinite(q), axis=1))

    npix = w.sum(axis=1)
    dof = np.maximum(npix - N_PAIR, 1.0)
    p, J, chi = levenberg_marquardt(evaluate, p, valid, dof, n_iter=n_iter, pos_idx=(0, 1, 3, 4),
                                    tol_sigma=0.03, gain_tol=0.01, lam_stop=1e3)
    rvar = chi / dof
    N = np.matmul(J, J.transpose(0, 2, 1))
    cov, ok = covariance(N, rvar, valid(p) & (npix > 3 * N_PAIR))
    ok &= np.isfinite(cov[:, 0, 0]) & (cov[:, 0, 0] > 0) & (cov[:, 4, 4] > 0) & (cov[:, 3, 3] > 0) & (cov[:, 1, 1] > 0)
    return p, cov, chi, ok
