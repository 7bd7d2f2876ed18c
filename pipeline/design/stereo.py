"""The terrestrial normal-case stereo model of Efendić (Geodetski list): error equations and weights.

Frame: camera 1 at the origin, camera 2 at ``(b, 0, 0)``; ``x`` along the
base, ``y`` the depth (along the camera axes), ``z`` up. All lengths in
metres (``b_m``, ``c_m`` and the coordinates), rotations in radians; the
unknowns are then ``db`` [m], ``dck`` (= dc_k2, camera 2) [m], ``dphi1``,
``dphi2``, ``domega``, ``dchi`` [rad]. The error equations are the model
deformations (1a)-(1c) of the paper, and for a distance the difference of its
two end points' equations, in closed form (derivation in docs/design-stereo.md).

Weights (5,t)-(7,t) are the inverse variances from the point precisions (8)
without the common factor ``(m_px / (b c_k))^2`` (m^-2), multiplied by the
paper's ``k = 10^6 / 1.23``; with coordinates in metres distance no. 3 gets
``p = 1.12``.
"""
from __future__ import annotations

import numpy as np

#: all model unknowns, column order of every coefficient array here
ALL_UNKNOWNS = ("db", "dck", "dphi1", "dphi2", "domega", "dchi")

#: the paper's k (weights are multiplied by it to compare with Efendić 1976)
K_PAPER = 1.0e6 / 1.23


def _stack(*cols, shape):
    return np.stack([np.broadcast_to(np.asarray(c, dtype=float), shape) for c in cols], axis=-1)


def point_coefficients(x_m, y_m, z_m, b_m: float, c_m: float) -> np.ndarray:
    """Coefficients of (1a)-(1c): ``v_x, v_y, v_z`` of model points.

    Parameters
    ----------
    x_m, y_m, z_m : array_like
        Model coordinates, m (``y`` the depth, non-zero).
    b_m, c_m : float
        Base and camera constant, m.

    Returns
    -------
    ndarray (..., 3, 6)
        Rows ``v_x, v_y, v_z``; columns :data:`ALL_UNKNOWNS`.
    """
    x, y, z = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (x_m, y_m, z_m)))
    b, c = float(b_m), float(c_m)
    sh = x.shape
    r1 = y ** 2 + x ** 2               # camera 1: y^2 + x^2
    r2 = y ** 2 + (x - b) ** 2         # camera 2: y^2 + (x - b)^2
    vx = _stack(x / b, -x * (x - b) / (b * c), r1 * (x - b) / (y * b), -x * r2 / (y * b), 0.0, z, shape=sh)
    vy = _stack(y / b, -y * (x - b) / (b * c), r1 / b, -r2 / b, -z, 0.0, shape=sh)
    vz = _stack(z / b, -z * (x - b) / (b * c), z * (r1 - x * b) / (y * b), -z * r2 / (y * b), y, -x, shape=sh)
    return np.stack([vx, vy, vz], axis=-2)


# ---- distances: closed forms of v(end 2) - v(end 1), derived from (1a)-(1c) ----

def distance_x_coefficients(s_m, x_mid_m, y_m, z_m, b_m, c_m, *, printed: bool = False) -> np.ndarray:
    """Equation (5): a distance parallel to x, ends at ``x_M -/+ s/2``, depth ``y``, height ``z``.

    ``printed=True`` reproduces the paper's printed (5) (``-s^2/4`` in the
    dphi1 and ``-b^2`` in the dphi2 coefficient), for comparison only.

    Returns
    -------
    ndarray (..., 6)
        Columns :data:`ALL_UNKNOWNS`; ``v`` in m per unit of each unknown.
    """
    s, xm, y, z = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (s_m, x_mid_m, y_m, z_m)))
    b, c = float(b_m), float(c_m)
    q = -s ** 2 / 4 if printed else s ** 2 / 4
    bb = -b ** 2 if printed else b ** 2
    return _stack(
        s / b,
        -s * (2 * xm - b) / (b * c),
        s * (y ** 2 - 2 * b * xm + 3 * xm ** 2 + q) / (y * b),
        -s * (y ** 2 - 4 * b * xm + bb + 3 * xm ** 2 + s ** 2 / 4) / (y * b),
        0.0, 0.0, shape=s.shape)


def height_x_coefficients(s_m, x_mid_m, y_m, z_m, b_m, c_m, *, full: bool = True) -> np.ndarray:
    """Equation (5a): levelled height difference along a distance parallel to x.

    ``full=True``: ``v_z(end 2) - v_z(end 1)`` from (1c),
    ``-z s/(b c) dck + z s (2x_M - b)/(y b) dphi1 - 2 z s (x_M - b)/(y b) dphi2 - s dchi``;
    ``full=False``: the paper's tilt-only ``-s dchi``.
    """
    s, xm, y, z = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (s_m, x_mid_m, y_m, z_m)))
    b, c = float(b_m), float(c_m)
    if not full:
        return _stack(0.0, 0.0, 0.0, 0.0, 0.0, -s, shape=s.shape)
    return _stack(
        0.0,
        -z * s / (b * c),
        z * s * (2 * xm - b) / (y * b),
        -2 * z * s * (xm - b) / (y * b),
        0.0, -s, shape=s.shape)


def distance_y_coefficients(s_m, y_mid_m, x_m, z_m, b_m, c_m) -> np.ndarray:
    """Equation (6): a distance parallel to y, ends at ``y_M -/+ s/2``, at ``x``, ``z``."""
    s, ym, x, z = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (s_m, y_mid_m, x_m, z_m)))
    b, c = float(b_m), float(c_m)
    return _stack(
        s / b,
        -s * (x - b) / (b * c),
        2 * ym * s / b,
        -2 * ym * s / b,
        0.0, 0.0, shape=s.shape)


def height_y_coefficients(s_m, y_mid_m, x_m, z_m, b_m, c_m, *, full: bool = True) -> np.ndarray:
    """Equation (6a): levelled height difference along a distance parallel to y.

    ``full=True``: from (1c), with ``y1 y2 = y_M^2 - s^2/4``,
    ``z s/b [1 - x(x-b)/(y1 y2)] dphi1 - z s/b [1 - (x-b)^2/(y1 y2)] dphi2 + s domega``;
    ``full=False``: the paper's tilt-only ``s domega``.
    """
    s, ym, x, z = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (s_m, y_mid_m, x_m, z_m)))
    b = float(b_m)
    if not full:
        return _stack(0.0, 0.0, 0.0, 0.0, s, 0.0, shape=s.shape)
    y1y2 = ym ** 2 - s ** 2 / 4
    return _stack(
        0.0, 0.0,
        z * s / b * (1 - x * (x - b) / y1y2),
        -z * s / b * (1 - (x - b) ** 2 / y1y2),
        s, 0.0, shape=s.shape)


def distance_z_coefficients(s_m, z_mid_m, x_m, y_m, b_m, c_m, *, printed: bool = False) -> np.ndarray:
    """Equation (7): a distance parallel to z, ends at ``z_M -/+ s/2``, at ``x``, ``y``.

    ``printed=True`` uses the paper's printed dphi1 term ``-s (y^2 - x b)/(y b)``
    instead of the ``+s (y^2 + x^2 - x b)/(y b)`` that (1c) gives.
    """
    s, zm, x, y = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (s_m, z_mid_m, x_m, y_m)))
    b, c = float(b_m), float(c_m)
    phi1 = -s * (y ** 2 - x * b) / (y * b) if printed else s * (y ** 2 + x ** 2 - x * b) / (y * b)
    return _stack(
        s / b,
        -s * (x - b) / (b * c),
        phi1,
        -s * (y ** 2 + (x - b) ** 2) / (y * b),
        0.0, 0.0, shape=s.shape)


# ---- weights: (5,t)-(7,t), inverse variances from (8) without (m_px/(b c_k))^2 ----

def point_variance_factors(x_m, y_m, z_m) -> np.ndarray:
    """(8) squared, without ``(m_px/(b c_k))^2``: ``(x^2 y^2, y^4, z^2 y^2)``, m^4.

    Returns
    -------
    ndarray (..., 3)
    """
    x, y, z = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (x_m, y_m, z_m)))
    return np.stack([(x * y) ** 2, y ** 4, (z * y) ** 2], axis=-1)


def weight_distance_x(s_m, x_mid_m, y_m):
    """(5,t) ``1 / (y^2 (2 x_M^2 + s^2/2))``, m^-4."""
    s, xm, y = (np.asarray(a, dtype=float) for a in (s_m, x_mid_m, y_m))
    return 1.0 / (y ** 2 * (2 * xm ** 2 + s ** 2 / 2))


def weight_height_x(y_m, z_m):
    """(5a,t) ``1 / (2 z^2 y^2)``, m^-4."""
    y, z = (np.asarray(a, dtype=float) for a in (y_m, z_m))
    return 1.0 / (2 * z ** 2 * y ** 2)


def weight_distance_y(s_m, y_mid_m):
    """(6,t) ``1 / (2 y_M^4 + 3 y_M^2 s^2 + s^4/8)``, m^-4."""
    s, ym = (np.asarray(a, dtype=float) for a in (s_m, y_mid_m))
    return 1.0 / (2 * ym ** 4 + 3 * ym ** 2 * s ** 2 + s ** 4 / 8)


def weight_height_y(s_m, y_mid_m, z_m):
    """(6a,t) ``1 / (z^2 (2 y_M^2 + s^2/2))``, m^-4."""
    s, ym, z = (np.asarray(a, dtype=float) for a in (s_m, y_mid_m, z_m))
    return 1.0 / (z ** 2 * (2 * ym ** 2 + s ** 2 / 2))


def weight_distance_z(s_m, z_mid_m, y_m):
    """(7,t) ``1 / (y^2 (2 z_M^2 + s^2/2))``, m^-4."""
    s, zm, y = (np.asarray(a, dtype=float) for a in (s_m, z_mid_m, y_m))
    return 1.0 / (y ** 2 * (2 * zm ** 2 + s ** 2 / 2))


def mean_error_unit_weight_m(m_px_m: float, b_m: float, c_m: float, k: float = K_PAPER) -> float:
    """Mean error of unit weight ``m0 = sqrt(k) m_px / (b c_k)``, m (weights ``p = k / (m^2/const)``)."""
    return float(np.sqrt(k) * m_px_m / (b_m * c_m))


# ---- assembly of a set of distances and control points ----

def equations(distances, points, b_m: float, c_m: float, *, k: float = K_PAPER,
              height_full: bool = True, printed: bool = False):
    """Error equations and weights of a set of distances and control points.

    Parameters
    ----------
    distances : sequence of dict
        Each with ``id`` (its number), ``axis`` ('x', 'y', 'z'), ``s_m``, ``mid_m`` and the
        two fixed coordinates (``y_m, z_m`` for x; ``x_m, z_m`` for y;
        ``x_m, y_m`` for z), and ``height_difference`` (bool, x and y only).
    points : sequence of dict
        Each with ``name``, ``x_m, y_m, z_m`` and ``control`` (subset of 'xyz').
    b_m, c_m : float
        Base and camera constant, m.
    k : float
        Weight multiplier.
    height_full, printed : bool
        Full or tilt-only (5a)/(6a); the paper's printed (5), (7) instead of the derived.

    Returns
    -------
    A : ndarray (m, 6)
        Columns :data:`ALL_UNKNOWNS`.
    p : ndarray (m,)
    labels : list of str
        One per equation, e.g. ``'3 (5)'``, ``'3 (5a)'``, ``'P1 x'``.
    """
    rows, weights, labels = [], [], []
    for d in distances:
        ax, s, mid, no = d["axis"], d["s_m"], d["mid_m"], d["id"]
        if ax == "x":
            y, z = d["y_m"], d["z_m"]
            rows.append(distance_x_coefficients(s, mid, y, z, b_m, c_m, printed=printed))
            weights.append(k * weight_distance_x(s, mid, y))
            labels.append(f"{no} (5)")
            if d.get("height_difference", True):
                rows.append(height_x_coefficients(s, mid, y, z, b_m, c_m, full=height_full))
                weights.append(k * weight_height_x(y, z))
                labels.append(f"{no} (5a)")
        elif ax == "y":
            x, z = d["x_m"], d["z_m"]
            rows.append(distance_y_coefficients(s, mid, x, z, b_m, c_m))
            weights.append(k * weight_distance_y(s, mid))
            labels.append(f"{no} (6)")
            if d.get("height_difference", True):
                rows.append(height_y_coefficients(s, mid, x, z, b_m, c_m, full=height_full))
                weights.append(k * weight_height_y(s, mid, z))
                labels.append(f"{no} (6a)")
        elif ax == "z":
            x, y = d["x_m"], d["y_m"]
            rows.append(distance_z_coefficients(s, mid, x, y, b_m, c_m, printed=printed))
            weights.append(k * weight_distance_z(s, mid, y))
            labels.append(f"{no} (7)")
        else:
            raise ValueError(f"distance {no}: axis must be x, y or z, got {ax!r}")
    for pt in points:
        coef = point_coefficients(pt["x_m"], pt["y_m"], pt["z_m"], b_m, c_m)
        var = point_variance_factors(pt["x_m"], pt["y_m"], pt["z_m"])
        for i, axis in enumerate("xyz"):
            if axis in pt["control"]:
                if var[i] <= 0:
                    raise ValueError(f"point {pt['name']}: (8) gives a zero mean error for {axis}")
                rows.append(coef[i])
                weights.append(k / var[i])
                labels.append(f"{pt['name']} {axis}")
    A = np.array(rows, dtype=float).reshape(-1, len(ALL_UNKNOWNS))
    return A, np.array(weights, dtype=float), labels


# ---- weights: the full covariance from the end points' errors, model (8) ----

def _point_error_vectors(x_m, y_m, z_m) -> np.ndarray:
    """Model (8) per point: the x, y, z errors are one parallax error times ``(x y, y^2, z y)``
    (without the common ``m_px/(b c_k)``), so one point's three errors are fully correlated."""
    return np.array([x_m * y_m, y_m * y_m, z_m * y_m], dtype=float)


def equation_covariance(distances, points) -> np.ndarray:
    """Covariance of the equations of :func:`equations` (same order) from the end points' errors, m^4.

    Without the common factor ``(m_px / (b c_k))^2``, like the weights, so that
    ``k C^-1`` is their full-matrix counterpart: the paper's diagonal weights
    are ``k / diag(C)``. A distance's two ends have independent parallax errors;
    its length (5)/(6)/(7) and its height-difference (5a)/(6a) equation share
    them, hence correlate (strongly for a distance parallel to y:
    ``corr = z (y1^3 + y2^3) / sqrt((y1^4 + y2^4) z^2 (y1^2 + y2^2))``).
    A control point's controlled coordinates share one parallax error: by
    (8) alone they are fully correlated, so points keep the paper's diagonal
    weights (their block would be singular).
    """
    blocks = []
    for d in distances:
        ax, s, mid = d["axis"], d["s_m"], d["mid_m"]
        if ax == "x":
            ends = [(mid - s / 2, d["y_m"], d["z_m"]), (mid + s / 2, d["y_m"], d["z_m"])]
            comps = [0, 2] if d.get("height_difference", True) else [0]
        elif ax == "y":
            ends = [(d["x_m"], mid - s / 2, d["z_m"]), (d["x_m"], mid + s / 2, d["z_m"])]
            comps = [1, 2] if d.get("height_difference", True) else [1]
        elif ax == "z":
            ends = [(d["x_m"], d["y_m"], mid - s / 2), (d["x_m"], d["y_m"], mid + s / 2)]
            comps = [2]
        else:
            raise ValueError(f"distance {d['id']}: axis must be x, y or z, got {ax!r}")
        # equation = coordinate(end 2) - coordinate(end 1): each end's parallax error enters with its sign
        G = np.array([_point_error_vectors(*e)[comps] for e in ends])    # (2 ends, equations)
        blocks.append(G.T @ G)
    for pt in points:
        var = point_variance_factors(pt["x_m"], pt["y_m"], pt["z_m"])
        blocks.append(np.diag([var[i] for i, a in enumerate("xyz") if a in pt["control"]]))
    n = sum(len(b) for b in blocks)
    C = np.zeros((n, n))
    i = 0
    for b in blocks:
        C[i:i + len(b), i:i + len(b)] = b
        i += len(b)
    return C
