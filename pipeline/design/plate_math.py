"""Plate pre-analysis, the mathematics: pure functions from design stars to predicted cofactors.

:mod:`pipeline.design.plate` runs a design with them (docs/design-plate.md).
"""
from __future__ import annotations

import math

import numpy as np

from pipeline import model
from pipeline.design import core

#: The adjustment refuses normal equations (column-scaled) whose condition exceeds 1e14
#: (adjust._normal_solve); the rank test on the scaled design's singular values at
#: sqrt(1e-14) = 1e-7 declares exactly those designs deficient.
PLATE_RANK_RTOL = 1.0e-7


# --------------------------------------------------------------------------------------------
# Mathematics: pure functions
# --------------------------------------------------------------------------------------------

def sigma_law_um(mag, law: dict) -> np.ndarray:
    """Std of a measured coordinate by magnitude, um: ``max(ref_um + slope (mag - ref_mag), min_um)``.

    Parameters
    ----------
    mag : array_like
        Magnitudes.
    law : dict
        ``ref_um`` (um at ``ref_mag``), ``ref_mag``, ``slope_um_per_mag``, ``min_um``
        (the same form as the simulator's star-list noise; its floor is ``ref_um / 4``).
    """
    mag = np.asarray(mag, dtype=float)
    return np.maximum(law["ref_um"] + law["slope_um_per_mag"] * (mag - law["ref_mag"]), law["min_um"])


def directions_from_plate(x_mm, y_mm, params, parity: int, R_cm: float) -> np.ndarray:
    """Observed directions (N, 3, east-north-up) whose images fall at measured (x, y) mm.

    The inverse of :func:`pipeline.model.project` at ``params``: undo the
    principal point, parity and distortion, then ``e ~ xi u' + eta v' + c w``.
    """
    xi, eta = model.invert_to_ideal(np.asarray(x_mm, float), np.asarray(y_mm, float), params, parity, R_cm)
    up, vp, w = model.camera_frame(*params[:3])
    e = xi[:, None] * up + eta[:, None] * vp + params[3] * w
    return e / np.linalg.norm(e, axis=1, keepdims=True)


def on_plate(x_mm, y_mm, plate_size_mm, usable_radius_mm=None) -> np.ndarray:
    """Images inside the plate (strictly, as the simulator keeps them) and inside the usable radius."""
    x, y = np.asarray(x_mm, float), np.asarray(y_mm, float)
    hx, hy = 0.5 * plate_size_mm[0], 0.5 * plate_size_mm[1]
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(x) & np.isfinite(y) & (np.abs(x) < hx) & (np.abs(y) < hy)
        if usable_radius_mm is not None:
            ok &= np.hypot(x, y) <= usable_radius_mm
    return ok


def design_matrix(e, sigma_x_um, sigma_y_um, params, parity: int, R_cm: float):
    """Error equations and weights of a plate: the adjustment's Jacobian and ``p = 1/sigma^2``.

    Returns
    -------
    J : ndarray (2N, P)
        ``[dx/dparams; dy/dparams]``, mm per internal unit (``model.jacobian``).
    p : ndarray (2N,)
        Weights, 1/mm^2.
    """
    Jx, Jy = model.jacobian(np.asarray(params, float), np.asarray(e, float), parity, R_cm)
    sx, sy = np.asarray(sigma_x_um, float) / 1e3, np.asarray(sigma_y_um, float) / 1e3
    return np.vstack([Jx, Jy]), np.r_[1.0 / sx**2, 1.0 / sy**2]


def square_root_design(J, p) -> np.ndarray:
    """A square root ``R`` of ``N = J' P J`` (``R'R = N``), at most P x P, by a column-scaled QR.

    The engine's rank test uses the singular values and right singular vectors
    of the weighted, column-scaled design; those of ``R`` are the same (``P^(1/2) J
    = Q R`` with orthonormal ``Q``), at the cost of P x P instead of 2N x 2N.
    """
    Jw = np.sqrt(np.asarray(p, float))[:, None] * np.asarray(J, float)
    m, n = Jw.shape
    if m <= n:
        return Jw
    d = np.linalg.norm(Jw, axis=0)
    d[d == 0] = 1.0
    return np.linalg.qr(Jw / d, mode="r") * d


def predict(e, sigma_x_um, sigma_y_um, params, parity: int, R_cm: float, *, weight_factor: float = 1.0,
            rtol: float = PLATE_RANK_RTOL):
    """Cofactors of a plate's unknowns from its design: ``Q = (J'PJ)^-1`` in internal units.

    Parameters
    ----------
    e : array (N, 3)
        Observed directions of the stars (east-north-up).
    sigma_x_um, sigma_y_um : array (N,)
        A-priori std of each measured coordinate, um.
    params : array
        Nominal parameter vector of ``model.Layout`` (internal units; its length fixes the degree).
    parity : int
    R_cm : float
        Distortion zero radius of the camera, cm.
    weight_factor : float
        Multiplies every weight (the completeness: the expected normal matrix of
        a random fraction of the stars).
    rtol : float
        Rank threshold (default: the adjustment's own singularity limit).

    Returns
    -------
    core.Cofactors
        With ``m0 = 1``: ``sqrt(Q_nn)`` is the predicted std in internal units
        (rad, mm, A units); ``n_equations`` is that of the square root, see
        :func:`square_root_design`.
    """
    names = model.Layout(degree=2 * (len(params) - 6) + 1).names
    J, p = design_matrix(e, sigma_x_um, sigma_y_um, params, parity, R_cm)
    Rf = square_root_design(J, p * float(weight_factor))
    return core.cofactors(Rf, np.ones(Rf.shape[0]), names, rtol=rtol)


def correlations_with(cof, name: str, others) -> dict:
    """Correlation coefficients of ``name`` with each of ``others``; None where undetermined."""
    out = {}
    for o in others:
        if name in cof.undetermined or o in cof.undetermined:
            out[o] = None
            continue
        i, j = cof.names.index(name), cof.names.index(o)
        out[o] = float(cof.Q[i, j] / math.sqrt(cof.Q[i, i] * cof.Q[j, j]))
    return out
