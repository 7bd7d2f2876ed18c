"""The plate model of plate-model.md, written out independently for the simulator.

Deliberately not shared with ``pipeline.model``: the simulator is the truth the
other stages are tested against, so a mistake common to both would cancel out.

Conventions (plate-model.md): observed directions are east-north-up unit
vectors ``e = (cos h sin A, cos h cos A, sin h)``; the axis points to azimuth
``A0``, altitude ``h0``; ``u = (cos A0, -sin A0, 0)``, ``v = u x w``; the swing
``k`` turns ``(u, v)`` into ``(u', v')``; ``xi = c (e.u')/(e.w)``,
``eta = c (e.v')/(e.w)``; radial distortion ``dr(rho) = rho (rho^2 - R^2)
(A1 + A3 rho^2 + ...)`` in um of ``rho = r / 10`` in cm;
``x = x0 + xi (1 + dr/(1000 r))``, ``y = y0 + p eta (1 + dr/(1000 r))``.
"""
from __future__ import annotations

import numpy as np


def enu_vectors(az_deg, alt_deg) -> np.ndarray:
    """East-north-up unit vectors of directions given by azimuth and altitude.

    Parameters
    ----------
    az_deg, alt_deg : array_like
        Azimuth from north through east and altitude, degrees.

    Returns
    -------
    ndarray, shape (..., 3)
        ``(cos h sin A, cos h cos A, sin h)``.
    """
    a = np.radians(np.asarray(az_deg, dtype=float))
    h = np.radians(np.asarray(alt_deg, dtype=float))
    return np.stack([np.cos(h) * np.sin(a), np.cos(h) * np.cos(a), np.sin(h)], axis=-1)


def az_alt_of(e) -> tuple[np.ndarray, np.ndarray]:
    """Azimuth (0..360) and altitude in degrees of east-north-up vectors (any length)."""
    e = np.asarray(e, dtype=float)
    n = np.linalg.norm(e, axis=-1)
    az = np.degrees(np.arctan2(e[..., 0], e[..., 1])) % 360.0
    alt = np.degrees(np.arcsin(np.clip(e[..., 2] / n, -1.0, 1.0)))
    return az, alt


def camera_frame(az0_deg: float, alt0_deg: float, swing_deg: float = 0.0):
    """The camera frame ``(w, u', v')`` of an axis and swing.

    Parameters
    ----------
    az0_deg, alt0_deg : float
        Axis azimuth ``A0`` (from north through east) and altitude ``h0``, degrees.
    swing_deg : float
        Swing ``k``, degrees.

    Returns
    -------
    w, u_s, v_s : ndarray, shape (3,)
        The axis (towards the sky) and the swung image-plane pair,
        ``u' = cos k u + sin k v``, ``v' = -sin k u + cos k v``.
    """
    a0 = np.radians(az0_deg)
    h0 = np.radians(alt0_deg)
    k = np.radians(swing_deg)
    w = np.array([np.cos(h0) * np.sin(a0), np.cos(h0) * np.cos(a0), np.sin(h0)])
    # u is horizontal for every A0, so the zenith needs no special case
    u = np.array([np.cos(a0), -np.sin(a0), 0.0])
    v = np.cross(u, w)
    u_s = np.cos(k) * u + np.sin(k) * v
    v_s = -np.sin(k) * u + np.cos(k) * v
    return w, u_s, v_s


def ideal_coordinates(e, az0_deg, alt0_deg, swing_deg, c_mm):
    """Ideal image coordinates and axis angles of observed directions.

    Parameters
    ----------
    e : array_like, shape (n, 3)
        Observed east-north-up unit vectors.
    az0_deg, alt0_deg, swing_deg : float
        Axis and swing, degrees.
    c_mm : float
        Camera constant, mm.

    Returns
    -------
    xi_mm, eta_mm : ndarray
        ``c (e.u')/(e.w)``, ``c (e.v')/(e.w)``; nan where ``e.w <= 0``
        (behind the lens).
    tau_deg : ndarray
        Axis angle ``arccos(e.w)``, degrees.
    """
    e = np.atleast_2d(np.asarray(e, dtype=float))
    w, u_s, v_s = camera_frame(az0_deg, alt0_deg, swing_deg)
    ew = e @ w
    tau = np.degrees(np.arccos(np.clip(ew, -1.0, 1.0)))
    with np.errstate(divide="ignore", invalid="ignore"):
        front = ew > 0
        xi = np.where(front, c_mm * (e @ u_s) / ew, np.nan)
        eta = np.where(front, c_mm * (e @ v_s) / ew, np.nan)
    return xi, eta, tau


def _inner_polynomial(rho2_cm2, A):
    """``A1 + A3 rho^2 + A5 rho^4 + ...`` (Horner in ``rho^2``)."""
    p = np.zeros_like(np.asarray(rho2_cm2, dtype=float))
    for coeff in reversed(list(A)):
        p = p * rho2_cm2 + float(coeff)
    return p


def true_distortion_um(rho_cm, R_cm, A) -> np.ndarray:
    """The decorrelated radial distortion ``dr(rho)`` of plate-model.md.

    Parameters
    ----------
    rho_cm : array_like
        Radial distance from the principal point, cm.
    R_cm : float
        Zero radius of the polynomial, cm.
    A : sequence of float
        ``A1, A3, ..., A(2m-1)`` in um/cm^3, um/cm^5, ...; an empty sequence
        means no distortion.

    Returns
    -------
    ndarray
        ``rho (rho^2 - R^2)(A1 + A3 rho^2 + ...)``, um.
    """
    rho = np.asarray(rho_cm, dtype=float)
    rho2 = rho * rho
    return rho * (rho2 - R_cm * R_cm) * _inner_polynomial(rho2, A)


def expanded_coefficients(R_cm: float, A) -> np.ndarray:
    """Coefficients ``a1, a3, ..., a(2m+1)`` of ``dr = a1 rho + a3 rho^3 + ...`` (um/cm^k).

    From ``(rho^3 - R^2 rho)(A1 + A3 rho^2 + ...)``: ``a1 = -R^2 A1``,
    ``a(2j+1) = A(2j-1) - R^2 A(2j+1)``, ``a(2m+1) = A(2m-1)``.
    """
    A = np.asarray(list(A), dtype=float)
    a = np.zeros(A.size + 1)
    a[1:] += A
    a[:-1] -= R_cm * R_cm * A
    return a


def plate_coordinates(xi_mm, eta_mm, *, x0_mm, y0_mm, parity, R_cm, A, terms=None):
    """Measured plate coordinates from ideal ones (plate-model.md).

    ``x = x0 + xi s``, ``y = y0 + p eta s`` with
    ``s = 1 + dr/(1000 r) = 1 + (rho^2 - R^2) P(rho^2) / 1e4`` (``r = 10 rho``
    mm, ``dr`` um), written through ``rho^2`` so that the axis needs no limit.

    ``terms`` (all zero by default, then the model is exactly the spec's): the
    radial distortion about a symmetry point ``xs_mm, ys_mm`` of the ideal
    plane, Brown's decentering ``P1, P2`` (um/cm^2) of the same offsets, and a
    scanner affinity ``b1`` (x scale) and ``b2`` (x shear on the measured y), um/cm.

    Returns
    -------
    x_mm, y_mm : ndarray
    """
    t = {"P1": 0.0, "P2": 0.0, "b1": 0.0, "b2": 0.0, "xs_mm": 0.0, "ys_mm": 0.0, **(terms or {})}
    xi = np.asarray(xi_mm, dtype=float)
    eta = np.asarray(eta_mm, dtype=float)
    du, dv = xi - t["xs_mm"], eta - t["ys_mm"]
    rho2 = (du * du + dv * dv) / 100.0
    s = 1.0 + (rho2 - R_cm * R_cm) * _inner_polynomial(rho2, A) / 1.0e4
    X, Y = du / 10.0, dv / 10.0
    # decentering in um: P1 (r^2 + 2X^2) + 2 P2 X Y and 2 P1 X Y + P2 (r^2 + 2Y^2), r in cm
    ddx_um = t["P1"] * (rho2 + 2.0 * X * X) + 2.0 * t["P2"] * X * Y
    ddy_um = 2.0 * t["P1"] * X * Y + t["P2"] * (rho2 + 2.0 * Y * Y)
    xp = t["xs_mm"] + du * s + ddx_um / 1000.0
    yp = parity * (t["ys_mm"] + dv * s + ddy_um / 1000.0)   # the measured frame's y
    xm = xp + (t["b1"] * xp + t["b2"] * yp) / 1.0e4         # b in um/cm of x or y: 1e-4 per unit
    return x0_mm + xm, y0_mm + yp


def project(e, *, az0_deg, alt0_deg, swing_deg, c_mm, x0_mm, y0_mm, parity, R_cm, A, terms=None):
    """Observed directions to measured plate coordinates (the whole plate model).

    Returns
    -------
    x_mm, y_mm, tau_deg : ndarray
    """
    xi, eta, tau = ideal_coordinates(e, az0_deg, alt0_deg, swing_deg, c_mm)
    x, y = plate_coordinates(xi, eta, x0_mm=x0_mm, y0_mm=y0_mm, parity=parity, R_cm=R_cm, A=A, terms=terms)
    return x, y, tau


def offset_direction(az_deg, alt_deg, offset_deg, position_angle_deg):
    """A direction ``offset_deg`` away from (az, alt), towards a position angle.

    The position angle is measured in the tangent plane from the upward
    vertical circle (``v`` of the camera frame without swing) towards ``u``.
    Used for the approximate axis of the plate keywords.

    Returns
    -------
    az_deg, alt_deg : float
    """
    w, u, v = camera_frame(az_deg, alt_deg, 0.0)
    d = np.radians(offset_deg)
    q = np.radians(position_angle_deg)
    e = np.cos(d) * w + np.sin(d) * (np.cos(q) * v + np.sin(q) * u)
    az, alt = az_alt_of(e)
    return float(az), float(alt)
