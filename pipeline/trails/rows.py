"""Rows of overlapping dashes: a chopped trail whose dashes lie closer than a star image's width.

With short openings close together (0.5 s every 5 s on a 100 mm camera: a
dash 4 um long, the next one 36 um on, a star image of 12 to 25 um sigma)
the dashes of one trail merge into a single connected image, a row of dashes,
which the moments of ``dashes.py`` would take for one dash as long as the
whole trail. The Earth turns at most ``OMEGA_RAD_S``, so one dash can be no
longer than ``c * OMEGA * open`` (times the projection's scale ``1 + r^2/c^2``
at the format's corner) and a trail no longer than the same over the whole
exposure: an image longer than the first is a row (:func:`limits_px`).

A row is split in two steps.

1. Its light along its axis: every run of consecutive openings, in either
   sense, set on the row so that the dashes' mean and spread are the light's
   (``s_k = m + S (tau_k - mean tau)``, ``S`` from the second moment: a row of
   points of spacing ``S`` blurred by the image has variance
   ``S^2 var(tau) + s^2`` along and ``s^2`` across); the run whose equal dashes
   fit the profile best (least squares) gives the number of dashes and where a
   skipped opening's gap falls. Runs alike in their gaps give the same places:
   which openings they are is for ``assign.py`` to tell, from the whole trail.
2. All the row's dashes fitted jointly to its pixels: circular Gaussians of a
   common width, each with its own position and amplitude (Gauss-Newton). A
   dash's covariance is the fit's (the pixel noise over the Fisher matrix), so
   the blending of its neighbours is in its errors.
"""
from __future__ import annotations

import numpy as np

OMEGA_RAD_S = 7.2921150e-5   # the Earth's rotation rate (sidereal), rad/s
BIN_PX = 0.25                # the along-axis profile's bins, px


def limits_px(c_mm, half_format_mm, open_s, span_s, pixel_um):
    """(longest dash, longest trail, largest spacing per second) a star can leave on the plate, px.

    ``open_s`` the longest opening, ``span_s`` first opening to last closing. The scale of the gnomonic
    projection grows to ``c (1 + r^2/c^2)`` per radian at radius ``r`` (the format's corner).
    """
    r2 = float(np.sum(np.square(half_format_mm)))
    rate_px_s = c_mm * (1.0 + r2 / c_mm**2) * OMEGA_RAD_S * 1000.0 / float(pixel_um)
    return rate_px_s * open_s, rate_px_s * span_s, rate_px_s


def _runs(t_mid, var_light, rate_max_px_s):
    """Every run of >= 2 consecutive openings in either sense whose speed a star can have: the dashes' places
    (R, K) px from the light's mean (nan past the run's end) and the speeds (R,) px/s."""
    K = len(t_mid)
    pos, speeds = [], []
    for sign in (1.0, -1.0):
        for ka in range(K):
            for kb in range(ka + 1, K):
                tau = sign * t_mid[ka:kb + 1]
                speed = np.sqrt(var_light / np.var(tau))
                if speed <= 1.05 * rate_max_px_s:
                    pos.append(np.r_[speed * (tau - tau.mean()), np.full(K - len(tau), np.nan)])
                    speeds.append(speed)
    return np.array(pos).reshape(-1, K), np.array(speeds)


def run_fits(s_px, w, width_px, t_mid, rate_max_px_s):
    """Every run of openings set on a row (step 1 of the module docstring): (places (R, K) px along the axis,
    nan past a run's end; speeds (R,) px/s; residual sums of squares (R,), inf where the light does not fit),
    or None when the row's light is no wider along than across.

    ``s_px, w`` the pixels' positions along the axis and their light; ``width_px`` the image's sigma across.
    """
    f = w.sum()
    m = (w * s_px).sum() / f
    var = (w * (s_px - m) ** 2).sum() / f - width_px**2
    if not var > 0:
        return None
    pos, speeds = _runs(np.asarray(t_mid, float), var, rate_max_px_s)
    if len(pos) == 0:
        return None
    lo, hi = s_px.min() - m - 1.0, s_px.max() - m + 1.0
    centres = np.arange(lo, hi + BIN_PX, BIN_PX)
    prof = np.bincount(np.clip(np.rint((s_px - m - lo) / BIN_PX).astype(int), 0, len(centres) - 1), w,
                       len(centres))
    # each run's template: equal dashes blurred by the image (the same sigma along as across)
    tpl = np.nansum(np.exp(-0.5 * ((centres[None, :, None] - pos[:, None, :]) / width_px) ** 2), axis=2)
    # the profile = F * template + b (b: the wings' clipped noise), least squares in closed form
    nb = len(centres)
    st, stt, sp, stp = tpl.sum(1), (tpl * tpl).sum(1), prof.sum(), tpl @ prof
    F = (nb * stp - st * sp) / (nb * stt - st**2)
    b = (sp - F * st) / nb
    rss = np.sum((prof[None, :] - F[:, None] * tpl - b[:, None]) ** 2, axis=1)
    rss[~(F > 0)] = np.inf
    return pos + m, speeds, rss


def choose_runs(fits, xy, speed_tolerance=0.03, k=15):
    """The run of each row (index into its fits, -1 none): the best fitting among those whose speed is within
    ``speed_tolerance`` of the median of the ``k`` nearest rows' best runs.

    A bright row's light cannot tell ``n`` dashes from ``n + 1`` a little closer (the ripple of blended dashes
    is lost in the image's width), but the speed on the plate varies slowly (the declination, the projection's
    scale): the neighbours' speeds tell it, to a per cent where ``n`` and ``n + 1`` differ by ``1/n``.
    """
    from scipy.spatial import cKDTree

    have = [i for i, f in enumerate(fits) if f is not None and np.isfinite(f[2]).any()]
    out = np.full(len(fits), -1)
    if not have:
        return out
    best = np.array([fits[i][1][np.argmin(fits[i][2])] for i in have])
    pts = np.asarray(xy, float)[have]
    _, nb = cKDTree(pts).query(pts, k=min(k, len(have)))
    local = np.median(best[np.atleast_2d(nb.T).T], axis=1) if len(have) > 1 else best
    for i, v in zip(have, local):
        speeds, rss = fits[i][1], fits[i][2]
        near = np.abs(speeds / v - 1.0) <= speed_tolerance
        r = np.where(near, rss, np.inf)
        out[i] = int(np.argmin(r)) if np.isfinite(r).any() else int(np.argmin(rss))
    return out


def fit_row(sig, own, xy0_px, width_px, noise, n_iter=30):
    """Joint fit of a row's dashes to its pixels: positions (n, 2) px, their common amplitude, width px, and the
    positions' covariances (n, 2, 2) px^2; None when the fit fails (singular, a dash run away).

    One star's dashes hold the same light (equal openings), so they share one amplitude: with an amplitude
    each, two blended neighbours trade light for place and the fit does not settle. Levenberg-Marquardt.
    ``sig`` the background-subtracted light of the row's bounding box, ``own`` its footprint (bool),
    ``xy0_px`` the starting places (col, row) in the box, ``noise`` the pixel noise.
    """
    rr, cc = np.nonzero(own)
    z = sig[rr, cc].astype(float)
    X, Y = cc.astype(float), rr.astype(float)
    n = len(xy0_px)
    # unknowns: x (n), y (n), amplitude, width
    q = np.r_[np.asarray(xy0_px, float)[:, 0], np.asarray(xy0_px, float)[:, 1], max(z.max(), 1e-9),
              max(width_px, 0.4)]

    def model_and_jacobian(q):
        x, y, amp, w = q[:n], q[n:2 * n], q[-2], q[-1]
        dx, dy = X[:, None] - x[None, :], Y[:, None] - y[None, :]
        g = np.exp(-0.5 * (dx**2 + dy**2) / w**2)
        J = np.empty((len(z), 2 * n + 2))
        J[:, :n] = amp * g * dx / w**2
        J[:, n:2 * n] = amp * g * dy / w**2
        J[:, -2] = g.sum(axis=1)
        J[:, -1] = amp * (g * (dx**2 + dy**2)).sum(axis=1) / w**3
        return amp * J[:, -2], J

    m, J = model_and_jacobian(q)
    rss = float(np.sum((z - m) ** 2))
    lam = 1e-3
    for _ in range(n_iter):
        # einsum, not BLAS: a small product's threads cost more than it does on a busy machine
        N = np.einsum("ij,ik->jk", J, J)
        b = np.einsum("ij,i->j", J, z - m)
        step = np.linalg.solve(N + lam * np.diag(np.diag(N) + 1e-12), b)
        q_new = q + step
        q_new[-1] = np.clip(q_new[-1], 0.3, 10.0)
        m_new, J_new = model_and_jacobian(q_new)
        rss_new = float(np.sum((z - m_new) ** 2))
        if rss_new < rss:
            done = rss - rss_new < 1e-9 * rss
            q, m, J, rss, lam = q_new, m_new, J_new, rss_new, lam / 10
            if done:
                break
        else:
            lam *= 10
    try:
        cov = noise**2 * np.linalg.inv(np.einsum("ij,ik->jk", J, J))
    except np.linalg.LinAlgError:
        return None
    C = np.empty((n, 2, 2))
    d = np.diag(cov)
    C[:, 0, 0], C[:, 1, 1] = d[:n], d[n:2 * n]
    C[:, 0, 1] = C[:, 1, 0] = cov[np.arange(n), np.arange(n, 2 * n)]
    p = np.c_[q[:n], q[n:2 * n]]
    if not (np.all(np.isfinite(C)) and q[-2] > 0 and np.all(np.diagonal(C, axis1=1, axis2=2) > 0)):
        return None
    return p, np.full(n, q[-2]), float(q[-1]), C
