"""Generic pre-analysis: a design matrix and weights in, cofactors and mean errors out.

Nothing here knows about stereo pairs or plates: the stereo model
(:mod:`pipeline.design.stereo`) and, later, the plate model hand over their
Jacobian ``A`` (equations x unknowns), the weights ``p`` and the unknowns'
names, and get back the cofactor matrix ``Q = N^-1`` of the unknowns that the
design can determine, the names of those it cannot, and the mean errors
``m_n = m0 sqrt(Q_nn)`` in the units asked.

Rank deficiency is decided on the weighted, column-scaled design matrix
``P^(1/2) A D^-1`` (every column of unit length), so the decision does not
depend on the units of the unknowns. An unknown is *undetermined* when its
column is zero (no equation contains it) or when it has a component in the
null space (only a combination with other unknowns is fixed by the data).
Undetermined unknowns are never solved; they are reported as ``None``.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: centesimal seconds per radian: 400 gon = 2 pi rad, 1 gon = 10^4 cc.
RHO_CC = 2.0e6 / np.pi
#: arcseconds per radian.
RHO_ARCSEC = 180.0 * 3600.0 / np.pi

#: output unit -> (kind, factor from the SI unit of that kind: m or rad)
UNITS = {
    "m": ("length", 1.0),
    "mm": ("length", 1.0e3),
    "um": ("length", 1.0e6),
    "rad": ("angle", 1.0),
    "mrad": ("angle", 1.0e3),
    "arcsec": ("angle", RHO_ARCSEC),
    "cc": ("angle", RHO_CC),
}

#: default relative threshold on the singular values of the scaled design matrix
RANK_RTOL = 1.0e-10
#: a scaled null-space row longer than this makes an unknown undetermined
NULL_TOL = 1.0e-6
#: a column shorter than this, relative to the longest, counts as zero
ZERO_COLUMN_RTOL = 1.0e-12


def unit_factor(unit: str, kind: str | None = None) -> float:
    """Factor from SI (m, rad) to ``unit``; ``kind`` ('length'/'angle') is checked if given.

    Raises
    ------
    ValueError
        For an unknown unit or one of the wrong kind.
    """
    if unit not in UNITS:
        raise ValueError(f"unknown unit {unit!r}; known: {', '.join(UNITS)}")
    k, f = UNITS[unit]
    if kind is not None and k != kind:
        raise ValueError(f"unit {unit!r} is a {k} unit, a {kind} unit is needed")
    return f


@dataclass(frozen=True)
class Cofactors:
    """Result of :func:`cofactors`.

    Attributes
    ----------
    names : tuple of str
        All unknowns, in column order.
    N : ndarray (n, n)
        Normal matrix ``A^T P A`` in the units of the design matrix.
    Q : ndarray (n, n)
        Cofactor matrix; rows and columns of undetermined unknowns are NaN.
    rank : int
        Numerical rank of the design.
    determined, undetermined : tuple of str
        The unknowns the design fixes / does not fix.
    reasons : dict
        For each undetermined unknown, one sentence why.
    null_space : ndarray (n, k)
        Basis of the null space in the unknowns' own units, each vector scaled
        so its largest component is +1 (empty (n, 0) for a full-rank design).
    condition : float
        Condition number of the scaled normal matrix of the determined part.
    n_equations : int
        Number of equations (rows of ``A``).
    """

    names: tuple
    N: np.ndarray
    Q: np.ndarray
    rank: int
    determined: tuple
    undetermined: tuple
    reasons: dict = field(default_factory=dict)
    null_space: np.ndarray = None
    condition: float = float("nan")
    n_equations: int = 0

    def q(self, name: str) -> float | None:
        """Cofactor ``Q_nn`` of one unknown, None if undetermined."""
        if name in self.undetermined:
            return None
        i = self.names.index(name)
        return float(self.Q[i, i])


def _weighted(A: np.ndarray, p) -> np.ndarray:
    """``P^(1/2) A``: ``p`` is a weight vector or a full (symmetric positive) weight matrix."""
    p = np.asarray(p, dtype=float)
    if p.ndim == 1:
        if p.shape[0] != A.shape[0]:
            raise ValueError(f"{p.shape[0]} weights for {A.shape[0]} equations")
        if np.any(p < 0) or not np.all(np.isfinite(p)):
            raise ValueError("weights must be finite and non-negative")
        return np.sqrt(p)[:, None] * A
    if p.shape != (A.shape[0], A.shape[0]):
        raise ValueError(f"weight matrix of shape {p.shape} for {A.shape[0]} equations")
    # P = L L^T, so A^T P A = (L^T A)^T (L^T A)
    return np.linalg.cholesky(p).T @ A


def normal_matrix(A, p) -> np.ndarray:
    """Normal matrix ``N = A^T P A``.

    Parameters
    ----------
    A : array (m, n)
        Design matrix, equations x unknowns.
    p : array (m,) or (m, m)
        Weights (diagonal) or weight matrix.
    """
    A = np.asarray(A, dtype=float)
    Aw = _weighted(A, p)
    return Aw.T @ Aw


def _scaled_svd(As: np.ndarray):
    """Singular values (padded to the column count) and right singular vectors."""
    m, n = As.shape
    if m == 0:
        return np.zeros(n), np.eye(n)
    _, s, vt = np.linalg.svd(As, full_matrices=True)
    s = np.concatenate([s, np.zeros(n - s.size)])
    return s, vt.T


def _format_combination(names, vec) -> str:
    terms = [f"{c:+.4g} {nm}" for nm, c in zip(names, vec) if abs(c) > 1e-9]
    return " ".join(terms)


def cofactors(A, p, names, *, policy: str = "free", rtol: float = RANK_RTOL,
              null_tol: float = NULL_TOL) -> Cofactors:
    """Cofactor matrix of the determinable unknowns of a design.

    Parameters
    ----------
    A : array (m, n)
        Design matrix (equations x unknowns), any consistent units.
    p : array (m,) or (m, m)
        Weights.
    names : sequence of str
        The n unknowns' names.
    policy : {'free', 'fixed'}
        How the determined unknowns are solved when some are undetermined.
        'free' (default): the null-space combinations stay free, so each
        determined unknown gets its estimable variance (the same for every
        generalised inverse; equal to N^-1 of the system with a minimal set of
        undetermined columns removed). 'fixed': every undetermined unknown is
        held at zero (removed) and the rest is ``N^-1`` of what remains.
    rtol : float
        Singular values of the scaled design below ``rtol * s_max`` count as zero.
    null_tol : float
        Scaled null-space components above this make an unknown undetermined.

    Returns
    -------
    Cofactors
    """
    A = np.atleast_2d(np.asarray(A, dtype=float))
    names = tuple(names)
    m, n = A.shape
    if len(names) != n:
        raise ValueError(f"{len(names)} names for {n} unknowns")
    if len(set(names)) != n:
        raise ValueError("unknown names must be unique")
    if policy not in ("free", "fixed"):
        raise ValueError(f"policy must be 'free' or 'fixed', got {policy!r}")
    Aw = _weighted(A, p)
    N = Aw.T @ Aw
    norms = np.linalg.norm(Aw, axis=0)
    big = norms.max() if n and m else 0.0
    zero = norms <= ZERO_COLUMN_RTOL * big if big > 0 else np.ones(n, bool)
    reasons = {names[j]: "no equation contains it (zero column)" for j in np.flatnonzero(zero)}
    live = np.flatnonzero(~zero)

    s, V = _scaled_svd(Aw[:, live] / norms[live]) if live.size else (np.zeros(0), np.zeros((0, 0)))
    rank = int(np.sum(s > rtol * s[0])) if s.size and s[0] > 0 else 0
    v_null = V[:, rank:]
    null_full = np.zeros((n, v_null.shape[1]))
    undet = set(np.flatnonzero(zero).tolist())
    if v_null.shape[1]:
        in_null = np.linalg.norm(v_null, axis=1) > null_tol
        # back to the unknowns' own units: x = D^-1 x_scaled
        raw = v_null / norms[live][:, None]
        for k in range(raw.shape[1]):
            vec = raw[:, k]
            vec = vec / vec[np.argmax(np.abs(vec))]
            vec[np.abs(vec) < 1e-12] = 0.0
            null_full[live, k] = vec
        # one readable sentence per undetermined unknown, from the null vectors touching it
        for jj in np.flatnonzero(in_null):
            j = live[jj]
            undet.add(j)
            partners = [names[live[i]] for i in np.flatnonzero(in_null)
                        if i != jj and np.any(np.abs(v_null[i]) * np.abs(v_null[jj]) > null_tol ** 2)]
            k = int(np.argmax(np.abs(v_null[jj])))
            reasons[names[j]] = (
                f"not separable from {', '.join(partners) or 'the others'}: the data do not "
                f"change along {_format_combination(names, null_full[:, k])}"
            )

    det = np.array([j for j in range(n) if j not in undet], dtype=int)
    Q = np.full((n, n), np.nan)
    cond = float("nan")
    if det.size:
        if policy == "free":
            # generalised inverse in scaled coordinates; its determined block is unique
            sr, Vr = s[:rank], V[:, :rank]
            Qs = (Vr / sr ** 2) @ Vr.T
            Ql = Qs / np.outer(norms[live], norms[live])
            pos = np.searchsorted(live, det)
            Q[np.ix_(det, det)] = Ql[np.ix_(pos, pos)]
            cond = float((sr[0] / sr[-1]) ** 2)
        else:
            sd, Vd = _scaled_svd(Aw[:, det] / norms[det])
            Qs = (Vd / sd ** 2) @ Vd.T
            Q[np.ix_(det, det)] = Qs / np.outer(norms[det], norms[det])
            cond = float((sd[0] / sd[-1]) ** 2)
    order = sorted(undet)
    return Cofactors(
        names=names, N=N, Q=Q, rank=rank,
        determined=tuple(names[j] for j in det),
        undetermined=tuple(names[j] for j in order),
        reasons={names[j]: reasons[names[j]] for j in order},
        null_space=null_full, condition=cond, n_equations=m,
    )


def mean_errors(cof: Cofactors, m0: float, factors: dict | None = None) -> dict:
    """Mean errors ``m_n = m0 sqrt(Q_nn) * factor_n``; None for undetermined unknowns.

    Parameters
    ----------
    cof : Cofactors
    m0 : float
        Mean error of unit weight, in the unit of the equations' absolute terms.
    factors : dict, optional
        Per-unknown output factor (e.g. 1e3 for m -> mm, ``RHO_CC`` for rad -> cc); 1 if absent.
    """
    factors = factors or {}
    out = {}
    for nm in cof.names:
        q = cof.q(nm)
        out[nm] = None if q is None else float(m0 * np.sqrt(q) * factors.get(nm, 1.0))
    return out


def ratios(values: dict, reference: dict) -> dict:
    """``values[n] / reference[n]`` per unknown; None where either is missing."""
    out = {}
    for nm, v in values.items():
        r = reference.get(nm)
        out[nm] = None if (v is None or r is None or r == 0) else float(v / r)
    return out
