"""The classical alternatives, for comparison: the odd polynomial a1 rho + a3 rho^3 + ... with c.

A change of the camera constant is exactly a linear radial distortion
(dr = (dc/c) r), so with ``a1`` free the normal equations of ``c`` and ``a1``
are (all but) singular. This module does not solve that *free* form: it
builds its design matrix at the plate's solution (the same orientation and
the same curve), and reports its rank, its condition and the correlation of
``c`` with the distortion unknowns.

The *fair* form is the practice Palman describes: ``a1`` taken from the
certificate (or, without one, from the plate's decorrelated solution) and
held, corrections to ``a3, a5, ...`` solved with ``c``. It has as many
unknowns as the decorrelated form and spans the same model (``c`` takes the
linear part), so its adjusted coordinates are the same; it is adjusted here
for real (``fit_fair``) and set beside the decorrelated and the free form:
sigma(c), the largest |corr(c, .)| and the condition number.
"""
from __future__ import annotations

import numpy as np

from pipeline import adjust, model

RANK_RTOL = 1e-10          # singular value below this times the largest: rank deficient
CORRELATION_BOUND = 0.999  # |corr(c, a1)| above this: not determinable in practice


def _scaled_normal(J, p):
    scale = np.sqrt((J**2 * p[:, None]).sum(axis=0))
    Js = J / scale
    return Js.T @ (Js * p[:, None]), scale


def classical_design(obs: adjust.Observations, fit: adjust.Fit, n_coeff: int):
    """Design matrix (2N, 6 + n_coeff) of the base unknowns and a1, a3, ... of the free polynomial, at the solution."""
    u = fit.used
    e = obs.e[u]
    Jx, Jy = model.jacobian(fit.params, e, fit.parity, fit.R_cm, fit.A_fixed, fit.terms)
    xi, eta = model.ideal_coordinates(e, *fit.params[:4])
    rho2 = (xi**2 + eta**2) / 100.0
    # x = x0 + xi (1 + (a1 + a3 rho^2 + ...)/1e4): d/da_k = xi rho^(2k) / 1e4
    cols_x = [xi * rho2**k / 1e4 for k in range(n_coeff)]
    cols_y = [fit.parity * eta * rho2**k / 1e4 for k in range(n_coeff)]
    J = np.vstack(obs.subset(u).decorrelate(np.c_[Jx[:, :6], np.array(cols_x).T],
                                            np.c_[Jy[:, :6], np.array(cols_y).T]))
    p = np.r_[1 / (obs.sigma_x_um[u] / 1000) ** 2, 1 / (obs.sigma_y_um[u] / 1000) ** 2]
    return J, p


def _summary(N, names):
    sv = np.linalg.svd(N, compute_uv=False)
    rank = int(np.sum(sv > RANK_RTOL * sv[0]))
    out = {"names": names, "rank": rank, "n_unknowns": len(names), "condition": float(sv[0] / sv[-1])}
    # cosines between the c column and the others in the metric of the weights: defined even when singular
    ic = names.index("c")
    out["column_cosine_c"] = {n: float(N[ic, i]) for i, n in enumerate(names) if n != "c"}
    if rank == len(names):
        Q = np.linalg.inv(N)
        s = np.sqrt(np.diag(Q))
        corr = Q / np.outer(s, s)
        out["correlation_c"] = {n: float(corr[names.index("c"), i]) for i, n in enumerate(names) if n != "c"}
    else:
        out["correlation_c"] = None
    return out


def fair_model(params, e, parity: int, a1_um_per_cm: float):
    """The fair classical form: (x, y) mm and their Jacobians (N, P) by ``params``.

    ``params`` = azimuth, altitude, swing (rad), c, x0, y0 (mm), a3, a5, ... (um per cm^k);
    ``dr = a1 rho + a3 rho^3 + ...`` (rho in cm, dr in um) with ``a1`` held, so that
    ``x = x0 + xi s``, ``y = y0 + p eta s``, ``s = 1 + (a1 + a3 rho^2 + ...) / 1e4``.
    """
    base = np.asarray(params[:6], float)
    a = np.r_[a1_um_per_cm, np.asarray(params[6:], float)]
    xi, eta = model.ideal_coordinates(e, *base[:4])
    rho2 = (xi**2 + eta**2) / 100.0
    s = 1.0 + np.polyval(a[::-1], rho2) / 1e4
    ds = np.polyval((a[1:] * np.arange(1, len(a)))[::-1], rho2) / 1e4 if len(a) > 1 else 0.0 * rho2
    x, y = base[4] + xi * s, base[5] + parity * eta * s
    # d(xi, eta)/d(angles, c) from the model without distortion: x = x0 + xi, y = y0 + p eta
    Bx, By = model.jacobian(base, e, parity, 1.0)
    dxi, deta = Bx[:, :4], parity * By[:, :4]
    g = ds / 50.0  # d s / d xi = g xi
    x_xi, x_eta = s + g * xi * xi, g * xi * eta
    y_xi, y_eta = parity * g * eta * xi, parity * (s + g * eta * eta)
    n, P = len(e), len(params)
    Jx, Jy = np.zeros((n, P)), np.zeros((n, P))
    Jx[:, :4] = x_xi[:, None] * dxi + x_eta[:, None] * deta
    Jy[:, :4] = y_xi[:, None] * dxi + y_eta[:, None] * deta
    Jx[:, 4], Jy[:, 5] = 1.0, 1.0
    for k in range(1, len(a)):
        Jx[:, 5 + k] = xi * rho2**k / 1e4
        Jy[:, 5 + k] = parity * eta * rho2**k / 1e4
    return x, y, Jx, Jy


def fit_fair(obs: adjust.Observations, fit: adjust.Fit, a1_um_per_cm: float, max_iter: int = 20):
    """Adjust the fair form on ``fit``'s used stars, starting from the decorrelated solution.

    Returns (params, covariance a-posteriori, computed x, y of the used stars in mm, normal matrix).
    """
    u = fit.used
    e = obs.e[u]
    a = model.expanded_coefficients(fit.R_cm, fit.A)
    params = np.r_[fit.params[:6], a[1:]]
    params[3] *= (1 + a[0] / 1e4) / (1 + a1_um_per_cm / 1e4)  # c takes the linear part the held a1 leaves
    p = np.r_[1 / (obs.sigma_x_um[u] / 1000) ** 2, 1 / (obs.sigma_y_um[u] / 1000) ** 2]
    sub = obs.subset(u)  # the decorrelated rows of the plate's own adjustment (correlated images)

    def rows(params):
        x, y, Jx, Jy = fair_model(params, e, fit.parity, a1_um_per_cm)
        return x, y, np.vstack(sub.decorrelate(Jx, Jy)), np.r_[sub.decorrelate(sub.x_mm - x, sub.y_mm - y)]

    for _ in range(max_iter):
        x, y, J, v = rows(params)
        dx, Ninv = adjust._normal_solve(J, p, v)
        params = params + dx
        if np.all(np.abs(dx) <= 1e-12 * np.maximum(1.0, np.abs(params))):
            break
    x, y, J, v = rows(params)
    _, Ninv = adjust._normal_solve(J, p, np.zeros(len(p)))
    vf = float(v @ (p * v)) / (len(p) - len(params))
    return params, vf * Ninv, x, y, J, p


def _side_by_side(name, N_scaled, names, sigma_c_um):
    """One row of the three-form table: sigma(c), largest |corr(c, .)| and with what, condition, rank."""
    summ = _summary(N_scaled, names)
    corr = summ["correlation_c"]
    top = max(corr, key=lambda k: abs(corr[k])) if corr else None
    return {"form": name, "n_unknowns": summ["n_unknowns"], "rank": summ["rank"], "condition": summ["condition"],
            "sigma_c_um": sigma_c_um if corr else None,
            "max_abs_corr_c": abs(corr[top]) if corr else None, "max_corr_c_with": top}


def compare_forms(obs: adjust.Observations, fit: adjust.Fit, a1_held=None, a1_source=None) -> dict:
    """Rank, condition and correlations of c in the decorrelated and in the classical free form.

    The classical form gets as many coefficients as the decorrelated one plus
    one (a1 .. a(n)): the decorrelated degree-n polynomial has (n-1)/2
    unknowns, the free odd one (n+1)/2.
    """
    if fit.A_fixed is not None or fit.layout.n_distortion == 0:
        return {"available": False, "reason": "no free distortion in this solution"}
    u = fit.used
    Jx, Jy = model.jacobian(fit.params, obs.e[u], fit.parity, fit.R_cm, None, fit.terms)
    p = np.r_[1 / (obs.sigma_x_um[u] / 1000) ** 2, 1 / (obs.sigma_y_um[u] / 1000) ** 2]
    N_dec, _ = _scaled_normal(np.vstack(obs.subset(u).decorrelate(Jx, Jy)), p)
    dec = _summary(N_dec, list(fit.names))
    n_a = fit.layout.n_distortion + 1
    J, p = classical_design(obs, fit, n_a)
    N_cl, _ = _scaled_normal(J, p)
    cl = _summary(N_cl, list(model.BASE_NAMES) + [f"a{2 * k + 1}" for k in range(n_a)])
    corr_c_a1 = None if cl["correlation_c"] is None else cl["correlation_c"]["a1"]
    deficient = cl["rank"] < cl["n_unknowns"] or (corr_c_a1 is not None and abs(corr_c_a1) > CORRELATION_BOUND)
    verdict = ("rank deficient: c and a1 cannot be separated (a change of c is a linear distortion); "
               "not solved" if deficient else "determinable")
    out = {"available": True, "decorrelated": dec, "classical": cl, "classical_deficient": bool(deficient),
           "verdict": verdict, "rank_rtol": RANK_RTOL, "correlation_bound": CORRELATION_BOUND}
    rows = [_side_by_side("decorrelated (A1, A3, ... with zero at R)", N_dec, list(fit.names),
                          fit.stddev("c") * 1000.0)]
    if not fit.terms:
        if a1_held is None:
            a1_held = float(model.expanded_coefficients(fit.R_cm, fit.A)[0])
            a1_source = "the plate's decorrelated solution"
        params, cov, x, y, J, p = fit_fair(obs, fit, a1_held)
        names = list(model.BASE_NAMES) + [f"a{2 * k + 3}" for k in range(len(params) - 6)]
        N_fair, _ = _scaled_normal(J, p)
        rows.append(_side_by_side("fair: a1 held, c with a3, a5, ...", N_fair, names,
                                  float(np.sqrt(cov[3, 3])) * 1000.0))
        xd, yd = model.project(fit.params, obs.e[u], fit.parity, fit.R_cm, None, fit.terms)
        out["fair"] = {"a1_held_um_per_cm": a1_held, "a1_source": a1_source, "names": names,
                       "values": params.tolist(), "std": np.sqrt(np.diag(cov)).tolist(),
                       "max_coordinate_difference_um": float(1000.0 * np.max(np.hypot(x - xd, y - yd)))}
    else:
        out["fair"] = {"available": False, "reason": "the fair form is built without plate terms"}
    rows.append(_side_by_side("free: a1 free with c (singular)", N_cl, cl["names"], None))
    out["forms"] = rows
    return out
