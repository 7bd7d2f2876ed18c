"""The classical alternative, for comparison: the free odd polynomial a1 r + a3 r^3 + ... with c.

A change of the camera constant is exactly a linear radial distortion
(dr = (dc/c) r), so with ``a1`` free the normal equations of ``c`` and ``a1``
are (all but) singular. This module does not solve that form: it builds its
design matrix at the plate's solution (the same orientation and the same
curve), and reports its rank, its condition and the correlation of ``c``
with the distortion unknowns beside those of the decorrelated form.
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
    J = np.vstack([np.c_[Jx[:, :6], np.array(cols_x).T], np.c_[Jy[:, :6], np.array(cols_y).T]])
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


def compare_forms(obs: adjust.Observations, fit: adjust.Fit) -> dict:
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
    N_dec, _ = _scaled_normal(np.vstack([Jx, Jy]), p)
    dec = _summary(N_dec, list(fit.names))
    n_a = fit.layout.n_distortion + 1
    J, p = classical_design(obs, fit, n_a)
    N_cl, _ = _scaled_normal(J, p)
    cl = _summary(N_cl, list(model.BASE_NAMES) + [f"a{2 * k + 1}" for k in range(n_a)])
    corr_c_a1 = None if cl["correlation_c"] is None else cl["correlation_c"]["a1"]
    deficient = cl["rank"] < cl["n_unknowns"] or (corr_c_a1 is not None and abs(corr_c_a1) > CORRELATION_BOUND)
    verdict = ("rank deficient: c and a1 cannot be separated (a change of c is a linear distortion); "
               "not solved" if deficient else "determinable")
    return {"available": True, "decorrelated": dec, "classical": cl, "classical_deficient": bool(deficient),
            "verdict": verdict, "rank_rtol": RANK_RTOL, "correlation_bound": CORRELATION_BOUND}
