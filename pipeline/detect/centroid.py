"""Sub-pixel positions: batched Gaussian fits on stacked stamps, windowed centroids as fallback.

All stars of one stamp size are fitted at once: the Levenberg-Marquardt
normal equations of every star are stacked into arrays of shape
``(n_stars, 7, 7)`` and solved together, so the cost is a few numpy calls per
iteration whatever the number of stars.

The model on a stamp (pixel offsets ``dx`` along columns, ``dy`` along rows
from the stamp centre) is

    m = B + A exp(-Q / 2),   Q = a (dx - x0)^2 + 2 b (dx - x0)(dy - y0) + c (dy - y0)^2

with parameters ``p = (x0, y0, A, B, a, b, c)``; ``[[a, b], [b, c]]`` is the
inverse covariance of the Gaussian, so ``flux = 2 pi A / sqrt(a c - b^2)``.
"""
from __future__ import annotations

import numpy as np

N_PAR = 7
FWHM_PER_SIGMA = 2.0 * np.sqrt(2.0 * np.log(2.0))


def _model_and_jacobian(p, dx1, dy1, w=None, dtype=np.float64):
    """Model (n, s*s) and transposed Jacobian (n, 7, s*s) of the Gaussian + constant at p (n, 7).

    With ``w`` (n, s*s, 0/1) the Jacobian rows of unused pixels are zeroed,
    so that ``Jt @ Jt.T`` is the normal matrix. The parameter-major layout
    keeps every write and the normal-matrix product contiguous.
    """
    n = p.shape[0]
    p = p.astype(dtype, copy=False)
    dx1, dy1 = dx1.astype(dtype, copy=False), dy1.astype(dtype, copy=False)
    x0, y0, A, B, a, b, c = (p[:, i, None, None] for i in range(N_PAR))
    ux = dx1[None, None, :] - x0
    uy = dy1[None, :, None] - y0
    uxx, uxy, uyy = ux * ux, ux * uy, uy * uy
    q = a * uxx + 2.0 * b * uxy + c * uyy
    e = np.exp(np.minimum(q, 80.0) * dtype(-0.5))
    ae = A * e
    Jt = np.empty((n, N_PAR) + e.shape[1:], dtype=dtype)
    np.multiply(ae, a * ux + b * uy, out=Jt[:, 0])
    np.multiply(ae, b * ux + c * uy, out=Jt[:, 1])
    Jt[:, 2] = e
    Jt[:, 3] = 1.0
    np.multiply(ae, -0.5 * uxx, out=Jt[:, 4])
    np.multiply(ae, -uxy, out=Jt[:, 5])
    np.multiply(ae, -0.5 * uyy, out=Jt[:, 6])
    Jt = Jt.reshape(n, N_PAR, -1)
    if w is not None:
        Jt *= w[:, None, :].astype(dtype, copy=False)
    return (B + ae).reshape(n, -1), Jt


def _valid(p, half, min_sigma_px):
    det = p[:, 4] * p[:, 6] - p[:, 5] ** 2
    amax = 1.0 / min_sigma_px ** 2
    return ((p[:, 2] > 0) & (p[:, 4] > 0) & (p[:, 6] > 0) & (det > 0)
            & (p[:, 4] < amax) & (p[:, 6] < amax)
            & (np.abs(p[:, 0]) < half) & (np.abs(p[:, 1]) < half))


def fit_gaussians(stamps, weight, p0, n_iter=10, min_sigma_px=0.15, tol_sigma=0.03, chunk=512, free=None):
    """Batched Levenberg-Marquardt fit of an elliptical Gaussian plus constant.

    Parameters
    ----------
    stamps : ndarray, shape (n, s, s)
        Pixel values (stars positive).
    weight : ndarray, shape (n, s, s)
        0/1 mask of the pixels that enter the fit (off the image, saturated
        or belonging to a neighbour: 0). Noise is taken as uniform over a
        stamp, so the fit is the maximum-likelihood one for background-limited
        stars.
    p0 : ndarray, shape (n, 7)
        Starting parameters ``(x0, y0, A, B, a, b, c)``.
    n_iter : int
        Maximum iterations.
    min_sigma_px : float
        Narrowest Gaussian allowed (keeps a single hot pixel from driving the
        width to zero).
    tol_sigma : float
        A star is converged when its proposed position step is below this
        fraction of its position error (or 1e-4 px) and the last step gained
        under 0.01 in chi-square (in units of the residual variance): further
        steps would move nothing by more than the noise swamps.
    chunk : int
        Stars fitted together (their arrays stay in cache).
    free : ndarray of bool, shape (7,) or (n, 7), optional
        Which parameters are fitted (default all); the others keep their
        start values, e.g. the shape ``(a, b, c)`` of the plate's PSF for
        faint stars, whose own widths the noise cannot fix.

    Returns
    -------
    p : ndarray (n, 7)
        Fitted parameters.
    cov : ndarray (n, 7, 7)
        Their covariance, scaled by the residual variance of each stamp
        (zero rows and columns for fixed parameters).
    rchi2 : ndarray (n,)
        Residual variance per pixel (image units squared).
    ok : ndarray of bool (n,)
        Converged to valid parameters with enough pixels.
    """
    n = stamps.shape[0]
    p = np.array(p0, dtype=float)
    cov = np.full((n, N_PAR, N_PAR), np.nan)
    rvar = np.full(n, np.nan)
    ok = np.zeros(n, dtype=bool)
    fr = np.broadcast_to(np.ones(N_PAR, dtype=bool) if free is None else np.asarray(free, dtype=bool),
                         (n, N_PAR))
    for a in range(0, n, chunk):
        sl = slice(a, min(a + chunk, n))
        p[sl], cov[sl], rvar[sl], ok[sl] = _fit_chunk(stamps[sl], weight[sl], p[sl], n_iter,
                                                      min_sigma_px, tol_sigma, fr[sl])
    return p, cov, rvar, ok


def _restrict(N, fixed):
    """Normal matrices with the fixed parameters' rows and columns replaced by the identity."""
    if not fixed.any():
        return N
    keep = ~fixed
    N = N * (keep[:, :, None] & keep[:, None, :])
    k = np.arange(N_PAR)
    N[:, k, k] += fixed
    return N


def _take(x, ia, whole):
    return x if whole else x[ia]


def damped_solve(N, g, lam):
    """Levenberg-Marquardt steps ``(N + lam diag(N)) step = g`` of a stack of normal equations.

    ``N`` (n, k, k), ``g`` (n, k), ``lam`` (n,). One batched solve; if any
    matrix is singular, each star is solved alone and a singular one gets a
    zero step (and ``False`` in the returned mask), so one degenerate stamp
    never zeroes the steps of the others.
    """
    k = N.shape[-1]
    eye = np.eye(k)
    diag = np.einsum("nkk->nk", N)
    Nd = N + lam[:, None, None] * diag[:, :, None] * eye[None] + 1e-12 * eye[None]
    solvable = np.ones(N.shape[0], dtype=bool)
    try:
        step = np.linalg.solve(Nd, g[:, :, None])[:, :, 0]
    except np.linalg.LinAlgError:
        step = np.zeros_like(g)
        for i in range(N.shape[0]):
            try:
                step[i] = np.linalg.solve(Nd[i], g[i])
            except np.linalg.LinAlgError:
                solvable[i] = False
    bad = ~np.all(np.isfinite(step), axis=1)
    step[bad] = 0.0
    return step, solvable & ~bad


def levenberg_marquardt(evaluate, p, valid, dof, *, n_iter, fixed=None, pos_idx=(0, 1), tol_sigma=0.03,
                        gain_tol=0.03, lam_stop=1e8):
    """One batched damped least-squares solver for every stamp fit (single Gaussians and PSF pairs).

    Parameters
    ----------
    evaluate : callable
        ``evaluate(q, ia) -> (Jt, r, chi)`` for parameters ``q`` (m, k) of the
        stars ``ia``: transposed Jacobian (m, k, n_pix) and residuals
        (m, n_pix), both times the pixel mask, and the chi-square (m,).
    p : ndarray (n, k)
        Start; updated in place and returned.
    valid : callable
        ``valid(q) -> bool (m,)``: the parameters are admissible.
    dof : ndarray (n,)
        Degrees of freedom of each fit (for the residual variance).
    n_iter : int
        Iterations at most.
    fixed : ndarray of bool (n, k), optional
        Parameters held at their start.
    pos_idx : tuple of int
        The position parameters; a star is converged when their proposed
        steps are below ``tol_sigma`` of their errors (or 1e-4 px) and the
        chi-square gain (measured, or predicted by the Gauss-Newton model
        ``2 s.g - s.N.s``) is below ``gain_tol`` residual variances.
    lam_stop : float
        A star whose damping exceeds this has no step left that gains: done.

    Each star has its own damping, its own convergence and its own
    (possibly singular) matrix: a singular star gets a zero step (and thus
    stops), the others are not touched.

    Returns
    -------
    p, Jt, chi
        Final parameters, the Jacobian at them (from the last accepted
        evaluation) and their chi-square.
    """
    # A degenerate stamp (no pixel, non-finite values) must stay silent: its
    # NaNs fail the tests below and stop it alone.
    with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
        return _lm_loop(evaluate, p, valid, dof, n_iter, fixed, pos_idx, tol_sigma, gain_tol, lam_stop)


def _lm_loop(evaluate, p, valid, dof, n_iter, fixed, pos_idx, tol_sigma, gain_tol, lam_stop):
    n, k = p.shape
    fixed = np.zeros((n, k), dtype=bool) if fixed is None else fixed
    pos = np.asarray(pos_idx)
    J, r, chi = evaluate(p, np.arange(n))
    lam = np.full(n, 1e-3)
    active = np.ones(n, dtype=bool)
    for _ in range(n_iter):
        ia = np.flatnonzero(active)
        if ia.size == 0:
            break
        whole = ia.size == n
        Ja, ra, fx = _take(J, ia, whole), _take(r, ia, whole), _take(fixed, ia, whole)
        N = _restrict(np.matmul(Ja, Ja.transpose(0, 2, 1)).astype(np.float64), fx)
        g = np.where(fx, 0.0, np.matmul(Ja, ra[:, :, None])[:, :, 0].astype(np.float64))
        step, _ = damped_solve(N, g, lam[ia])
        trial = p[ia] + step
        ok_t = valid(trial) & np.all(np.isfinite(trial), axis=1)
        # Converged when the proposed position step is negligible against the
        # position error and the chi-square gain is small (every parameter
        # within ~0.2 sigma of the minimum); the error from the diagonal
        # understates it, which only tightens the test.
        rv = np.maximum(chi[ia] / dof[ia], 1e-300)
        diag = np.einsum("nkk->nk", N)
        with np.errstate(all="ignore"):
            err = np.sqrt(rv / np.maximum(diag[:, pos].min(axis=1), 1e-300))
        tol = np.maximum(1e-4, tol_sigma * np.nan_to_num(err, nan=0.0))
        small = np.all(np.abs(step[:, pos]) < tol[:, None], axis=1)
        # A Gauss-Newton step predicts its own gain: a negligible one is
        # taken without evaluating the model there.
        pred = (2.0 * np.einsum("nk,nk->n", step, g) - np.einsum("nk,nkl,nl->n", step, N, step)) / rv
        early = small & ok_t & (pred < gain_tol)
        p[ia[early]] = trial[early]
        active[ia[early]] = False
        keep = ~early
        ia, trial, ok_t, small = ia[keep], trial[keep], ok_t[keep], small[keep]
        if ia.size == 0:
            break
        J_t, r_t, chi_t = evaluate(np.where(ok_t[:, None], trial, p[ia]), ia)
        chi_t = np.where(ok_t, chi_t, np.inf)
        better = chi_t < chi[ia]
        gain = np.where(better, (chi[ia] - chi_t) / np.maximum(chi[ia] / dof[ia], 1e-300), 0.0)
        ib = ia[better]
        p[ib] = trial[better]
        J[ib] = J_t[better]
        r[ib] = r_t[better]
        chi[ib] = chi_t[better]
        lam[ia] = np.where(better, np.maximum(lam[ia] / 5.0, 1e-7), np.minimum(lam[ia] * 8.0, 1e10))
        # (accepted or not: at the minimum, round-off makes tiny steps fail)
        done = (small & (gain < gain_tol)) | (lam[ia] > lam_stop)
        active[ia[done]] = False
    return p, J, chi


def covariance(N, rvar, good):
    """Covariances ``rvar N^-1`` of the stars ``good`` (others NaN), equilibrated; singular ones fail alone.

    Returns ``(cov, fine)``: a badly conditioned matrix (its inverse large,
    or not finite) is no fit (``fine`` False).
    """
    n, k, _ = N.shape
    cov = np.full((n, k, k), np.nan)
    fine = np.zeros(n, dtype=bool)
    gi = np.flatnonzero(good)
    if gi.size == 0:
        return cov, fine
    dg = np.sqrt(np.maximum(np.einsum("nkk->nk", N[gi]), 1e-300))
    Ns = N[gi] / (dg[:, :, None] * dg[:, None, :])
    try:
        inv = np.linalg.inv(Ns)
        ok = np.ones(gi.size, dtype=bool)
    except np.linalg.LinAlgError:
        inv = np.full_like(Ns, np.nan)
        ok = np.zeros(gi.size, dtype=bool)
        for i in range(gi.size):
            try:
                inv[i] = np.linalg.inv(Ns[i])
                ok[i] = True
            except np.linalg.LinAlgError:
                pass
    ok &= np.all(np.isfinite(inv), axis=(1, 2)) & (np.abs(inv).max(axis=(1, 2)) < 1e10)
    cov[gi] = inv / (dg[:, :, None] * dg[:, None, :]) * rvar[gi, None, None]
    fine[gi] = ok
    return cov, fine


def _fit_chunk(stamps, weight, p, n_iter, min_sigma_px, tol_sigma, free):
    n, s, _ = stamps.shape
    half = (s - 1) // 2
    d1 = np.arange(-half, half + 1, dtype=float)
    wf = weight.reshape(n, -1).astype(np.float64)
    npix = wf.sum(axis=1)
    fixed = ~free
    dof = np.maximum(npix - free.sum(axis=1), 1.0)
    # Iterations in float32 (the steps need no more; the pixel values are
    # integers or density to 1e-4), the final covariance in float64.
    f32 = np.float32
    data32, wf32 = stamps.reshape(n, -1).astype(f32), wf.astype(f32)

    def evaluate(q, ia):
        whole = ia.size == n
        wa = _take(wf32, ia, whole)
        m, J = _model_and_jacobian(q, d1, d1, wa, f32)
        r = (_take(data32, ia, whole) - m) * wa
        return J, r, np.einsum("np,np->n", r, r, dtype=np.float64)

    p, J, chi = levenberg_marquardt(evaluate, p, lambda q: _valid(q, half, min_sigma_px), dof, n_iter=n_iter,
                                    fixed=fixed, pos_idx=(0, 1), tol_sigma=tol_sigma, gain_tol=0.03,
                                    lam_stop=1e8)
    # The covariance from the last accepted Jacobian (float32 is ample for
    # an error); early-stopped stars moved by a negligible step since.
    rvar = chi / dof
    N = _restrict(np.matmul(J, J.transpose(0, 2, 1)).astype(np.float64), fixed)
    good = _valid(p, half, min_sigma_px) & (npix > 2 * N_PAR) & np.isfinite(chi)
    cov, good = covariance(N, rvar, good)
    # Fixed parameters have no variance.
    cov *= free[:, :, None] & free[:, None, :]
    good &= np.isfinite(cov[:, 0, 0]) & (cov[:, 0, 0] > 0) & (cov[:, 1, 1] > 0)
    return p, cov, rvar, good


def gaussian_shape(p, cov=None):
    """Flux, FWHM, ellipticity and orientation from fitted parameters.

    Returns
    -------
    flux : ndarray
        ``2 pi A / sqrt(a c - b^2)``, image units x pixels.
    flux_err : ndarray
        Its standard error (NaN without ``cov``).
    fwhm_px : ndarray
        FWHM of the circle of equal area, ``2.3548 det(Sigma)^(1/4)``.
    ellipticity : ndarray
        ``1 - minor / major`` axis.
    theta_deg : ndarray
        Major axis from +col towards +row, degrees in (-90, 90].
    """
    A, a, b, c = p[:, 2], p[:, 4], p[:, 5], p[:, 6]
    det = a * c - b * b
    with np.errstate(all="ignore"):
        flux = 2.0 * np.pi * A / np.sqrt(det)
        # Eigenvalues of the inverse covariance: small one is the major axis.
        tr2 = 0.5 * (a + c)
        disc = np.sqrt(0.25 * (a - c) ** 2 + b * b)
        l_small, l_big = tr2 - disc, tr2 + disc
        ell = 1.0 - np.sqrt(l_small / l_big)
        fwhm = FWHM_PER_SIGMA * det ** -0.25
        theta = 0.5 * np.degrees(np.arctan2(-2.0 * b, c - a))
        flux_err = np.full(p.shape[0], np.nan)
        if cov is not None:
            g = np.zeros((p.shape[0], N_PAR))
            g[:, 2] = flux / A
            g[:, 4] = -0.5 * flux * c / det
            g[:, 5] = flux * b / det
            g[:, 6] = -0.5 * flux * a / det
            flux_err = np.sqrt(np.einsum("ni,nij,nj->n", g, cov, g))
    theta = np.where(theta <= -90.0, theta + 180.0, theta)
    return flux, flux_err, fwhm, ell, theta


def shape_errors(p, cov, rel_step=1e-6):
    """Standard errors of ``fwhm_px`` and ``ellipticity`` (see :func:`gaussian_shape`) from the fit covariance.

    Numerical gradients in ``(a, b, c)``; NaN where the covariance is missing.
    """
    _, _, fwhm, ell, _ = gaussian_shape(p)
    g_f = np.zeros((p.shape[0], N_PAR))
    g_e = np.zeros((p.shape[0], N_PAR))
    scale = np.sqrt(np.abs(p[:, 4] * p[:, 6])) + 1e-30
    for k in (4, 5, 6):
        h = rel_step * scale
        q = p.copy()
        q[:, k] += h
        _, _, f2, e2, _ = gaussian_shape(q)
        g_f[:, k] = (f2 - fwhm) / h
        g_e[:, k] = (e2 - ell) / h
    with np.errstate(invalid="ignore"):
        s_f = np.sqrt(np.einsum("ni,nij,nj->n", g_f, cov, g_f))
        s_e = np.sqrt(np.einsum("ni,nij,nj->n", g_e, cov, g_e))
    return s_f, s_e
