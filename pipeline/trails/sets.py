"""Several orientation sets on one plate: the camera possibly disturbed between star exposures.

A ballistic camera's plate often holds star exposures before and after the
satellite's pass; the camera may have been touched between them. The user
says so in the plate's sidecar::

    orientation_sets: [[-300, -60], [60, 300]]    # t_s intervals, s after DATE-OBS

Every image then belongs to the set whose interval holds its ``t_s``; each set
has its own orientation (azimuth, altitude, swing) while the camera constant,
the principal point, the distortion and the plate terms stay common (the
lens and the plate did not change).

The adjustment is Gauss-Newton on the partial derivatives of
:func:`pipeline.model.jacobian`, its orientation columns routed to each
set's own three unknowns, the images' correlated errors (``corr_xy``)
decorrelated as in :mod:`pipeline.adjust`; it starts from, and keeps the images and the degree
of, the single-orientation reduction (its data snooping and degree choice).
The difference of each set's orientation from the first one's is tested
jointly (chi-square, 3 dof): a significant one says the camera moved.
"""
from __future__ import annotations

import numpy as np
from scipy import stats

from pipeline import model

N_ORIENT = 3


def set_index(t_s, intervals) -> np.ndarray:
    """The set (0-based) of each image from its epoch; -1 for an image in no interval."""
    t = np.asarray(t_s, float)
    out = np.full(len(t), -1)
    for k, (a, b) in enumerate(np.asarray(intervals, float)):
        out[(t >= a) & (t <= b) & (out < 0)] = k
    return out


def fit_orientation_sets(obs, sets, params0, parity, R_cm, *, used=None, A_fixed=None, terms=(), n_iter=20,
                         tol=1e-10, residuals=False):
    """Adjust separate orientations per set with common interior orientation and distortion.

    Parameters
    ----------
    obs : adjust.Observations;  sets : (N,) set of each observation (0..K-1)
    params0 : the single-orientation solution (model.Layout vector, internal units): the start of every set
    used : (N,) bool, the observations to use (the single reduction's snooping)

    Returns
    -------
    dict: ``n_sets``, ``sets`` (per set: n_images, azimuth/altitude/swing deg and their std, rms_um), the common
    unknowns by name with std, ``variance_factor``, ``rms_um``, ``dof``, and ``difference_test`` per set
    after the first (its orientation minus the first one's, arcsec, chi2 and p). With ``residuals``,
    (that dict, (vx_um, vy_um)): every observation's residual, observed - computed, um, with its own set's
    orientation (the unused ones too).
    """
    sets = np.asarray(sets)
    K = int(sets.max()) + 1
    used = np.ones(len(obs), bool) if used is None else np.asarray(used, bool)
    p0 = np.asarray(params0, float)
    P = len(p0)
    n_common = P - N_ORIENT
    x = np.r_[np.tile(p0[:N_ORIENT], K), p0[N_ORIENT:]]
    names = model.Layout.for_vector(P, model.normalise_terms(terms)).names
    sx, sy = obs.sigma_x_um / 1000.0, obs.sigma_y_um / 1000.0

    def params_of(k):
        return np.r_[x[N_ORIENT * k:N_ORIENT * (k + 1)], x[N_ORIENT * K:]]

    def residuals_and_design():
        """Rows of every set: residuals (mm, decorrelated like adjust's), design, weights, plain residuals."""
        rows_v, rows_A, rows_w, rows_raw = [], [], [], []
        for k in range(K):
            sel = used & (sets == k)
            if not sel.any():
                continue
            p = params_of(k)
            sub = obs.subset(sel)
            xc, yc = model.project(p, sub.e, parity, R_cm, A_fixed, terms)
            jx, jy = model.jacobian(p, sub.e, parity, R_cm, A_fixed, terms)
            raw = (sub.x_mm - xc, sub.y_mm - yc)
            for v, J, s in zip(sub.decorrelate(*raw), sub.decorrelate(jx, jy), (sx[sel], sy[sel])):
                A = np.zeros((len(v), N_ORIENT * K + n_common))
                A[:, N_ORIENT * k:N_ORIENT * (k + 1)] = J[:, :N_ORIENT]
                A[:, N_ORIENT * K:] = J[:, N_ORIENT:]
                rows_v.append(v)
                rows_A.append(A)
                rows_w.append(1.0 / s**2)
            rows_raw.extend(raw)
        return np.concatenate(rows_v), np.vstack(rows_A), np.concatenate(rows_w), np.concatenate(rows_raw)

    for _ in range(n_iter):
        v, A, w, _ = residuals_and_design()
        N = A.T @ (A * w[:, None])
        dx = np.linalg.solve(N, A.T @ (w * v))
        x = x + dx
        if np.max(np.abs(dx)) < tol:
            break
    v, A, w, raw = residuals_and_design()
    N = A.T @ (A * w[:, None])
    dof = len(v) - len(x)
    vf = float(np.sum(w * v * v) / dof)
    cov = vf * np.linalg.inv(N)
    std = np.sqrt(np.diag(cov))
    out_sets = []
    for k in range(K):
        o = slice(N_ORIENT * k, N_ORIENT * (k + 1))
        out_sets.append({"set": k, "n_images": int((used & (sets == k)).sum()),
                         "azimuth_deg": float(np.degrees(x[o][0]) % 360.0), "altitude_deg": float(np.degrees(x[o][1])),
                         "swing_deg": float(np.degrees(x[o][2]) % 360.0),
                         "std_azimuth_deg": float(np.degrees(std[o][0])), "std_altitude_deg": float(np.degrees(std[o][1])),
                         "std_swing_deg": float(np.degrees(std[o][2]))})
    tests = []
    for k in range(1, K):
        D = np.zeros((N_ORIENT, len(x)))
        D[:, N_ORIENT * k:N_ORIENT * (k + 1)] = np.eye(N_ORIENT)
        D[:, :N_ORIENT] -= np.eye(N_ORIENT)
        d = D @ x
        d[[0, 2]] = (d[[0, 2]] + np.pi) % (2 * np.pi) - np.pi
        Cd = D @ cov @ D.T
        chi2 = float(d @ np.linalg.solve(Cd, d))
        tests.append({"set": k, "d_azimuth_arcsec": float(np.degrees(d[0]) * 3600),
                      "d_altitude_arcsec": float(np.degrees(d[1]) * 3600),
                      "d_swing_arcsec": float(np.degrees(d[2]) * 3600), "chi2": chi2, "dof": N_ORIENT,
                      "p": float(stats.chi2.sf(chi2, N_ORIENT))})
    common = {}
    for i, name in enumerate(names[N_ORIENT:]):
        j = N_ORIENT * K + i
        common[name] = {"value": float(x[j]), "std": float(std[j]), "unit": model.parameter_unit(name)}
    vv = raw * 1000.0
    vx, vy = np.full(len(obs), np.nan), np.full(len(obs), np.nan)
    for k in range(K):
        sel = sets == k
        if sel.any():
            xc, yc = model.project(params_of(k), obs.e[sel], parity, R_cm, A_fixed, terms)
            vx[sel], vy[sel] = (obs.x_mm[sel] - xc) * 1000.0, (obs.y_mm[sel] - yc) * 1000.0
        u = sel & used
        out_sets[k]["rms_um"] = float(np.sqrt(np.mean(np.r_[vx[u], vy[u]] ** 2))) if u.any() else None
    out = {"n_sets": K, "sets": out_sets, "common": common, "variance_factor": vf, "dof": int(dof),
           "rms_um": float(np.sqrt(np.mean(vv**2))), "difference_test": tests}
    return (out, (vx, vy)) if residuals else out
