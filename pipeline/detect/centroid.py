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


def extract_stamps(image, row, col, half):
    """Square stamps of side ``2 half + 1`` centred on integer pixels.

    Parameters
    ----------
    image : ndarray, shape (n_rows, n_cols)
    row, col : ndarray of int
        Stamp centres.
    half : int

    Returns
    -------
    stamps : ndarray, float64, shape (n, 2 half + 1, 2 half + 1)
        Pixels outside the image read as 0.
    inside : ndarray of bool, same shape
        Which stamp pixels lie on the image.
    """
    off = np.arange(-half, half + 1)
    rr = np.asarray(row)[:, None] + off[None, :]
    cc = np.asarray(col)[:, None] + off[None, :]
    in_r = (rr >= 0) & (rr < image.shape[0])
    in_c = (cc >= 0) & (cc < image.shape[1])
    rr = np.clip(rr, 0, image.shape[0] - 1)
    cc = np.clip(cc, 0, image.shape[1] - 1)
    stamps = image[rr[:, :, None], cc[:, None, :]].astype(np.float64)
    inside = in_r[:, :, None] & in_c[:, None, :]
    stamps[~inside] = 0.0
    return stamps, inside


def border_stats(stamps, weight):
    """Median and robust std (from the 15.87/84.13 % quantiles) of the usable border pixels of each stamp."""
    n, s, _ = stamps.shape
    border = np.zeros((s, s), dtype=bool)
    border[[0, -1], :] = True
    border[:, [0, -1]] = True
    vals = np.where((weight > 0) & border[None], stamps, np.inf)[:, border]
    vals.sort(axis=1)
    m = np.isfinite(vals).sum(axis=1)
    rows = np.arange(n)
    mm = np.maximum(m, 1)

    def q(f):
        return vals[rows, np.minimum((f * (mm - 1)).astype(int), mm - 1)]

    med = np.where(m > 0, 0.5 * (q(0.5) + vals[rows, np.minimum(mm // 2, mm - 1)]), np.nan)
    sig = np.where(m > 4, 0.5 * (q(0.8413) - q(0.1587)), np.nan)
    return med, sig


def windowed_centroid(stamps, weight, sigma_px, x0=None, y0=None, n_iter=10, noise=None):
    """SExtractor-style windowed centroids (XWIN/YWIN) on stamps.

    Iterates ``x <- x + 2 sum(w I dx) / sum(w I)`` with a circular Gaussian
    window ``w`` of std ``sigma_px`` centred on the current estimate.

    Parameters
    ----------
    stamps : ndarray, shape (n, s, s)
        Background-subtracted pixel values, stars positive.
    weight : ndarray, shape (n, s, s)
        0/1 usable pixels.
    sigma_px : float or ndarray (n,)
        Window std, pixels (the stellar sigma is the usual choice).
    x0, y0 : ndarray (n,), optional
        Starting offsets (default: the stamp centres).
    n_iter : int
    noise : float or ndarray (n,), optional
        Pixel noise std for the errors (default: from the stamp borders).

    Returns
    -------
    x, y : ndarray (n,)
        Offsets from the stamp centre (x along columns, y along rows), pixels.
    sx, sy : ndarray (n,)
        Their standard errors from the pixel noise, pixels.
    ok : ndarray of bool
    """
    n, s, _ = stamps.shape
    h = (s - 1) // 2
    d = np.arange(-h, h + 1, dtype=float)
    sig = np.broadcast_to(np.asarray(sigma_px, dtype=float), (n,))[:, None, None]
    x = np.zeros(n) if x0 is None else np.array(x0, dtype=float)
    y = np.zeros(n) if y0 is None else np.array(y0, dtype=float)
    dx = dy = w = None
    for _ in range(n_iter):
        dx = d[None, None, :] - x[:, None, None]
        dy = d[None, :, None] - y[:, None, None]
        r2 = dx * dx + dy * dy
        w = np.exp(-0.5 * r2 / sig ** 2) * weight * (r2 < 16.0 * sig ** 2)
        wi = w * stamps
        norm = wi.sum(axis=(1, 2))
        good = norm > 0
        safe = np.where(good, norm, 1.0)
        step_x = 2.0 * (wi * dx).sum(axis=(1, 2)) / safe
        step_y = 2.0 * (wi * dy).sum(axis=(1, 2)) / safe
        x = np.where(good, np.clip(x + step_x, -h, h), x)
        y = np.where(good, np.clip(y + step_y, -h, h), y)
    if noise is None:
        noise = border_stats(stamps, weight)[1]
    noise = np.broadcast_to(np.asarray(noise, dtype=float), (n,))
    norm = (w * stamps).sum(axis=(1, 2))
    with np.errstate(all="ignore"):
        sx = 2.0 * noise * np.sqrt((w * w * dx * dx).sum(axis=(1, 2))) / np.abs(norm)
        sy = 2.0 * noise * np.sqrt((w * w * dy * dy).sum(axis=(1, 2))) / np.abs(norm)
    ok = (norm > 0) & (np.abs(x) < h) & (np.abs(y) < h) & np.isfinite(sx) & np.isfinite(sy)
    return x, y, sx, sy, ok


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
