"""Dashes into trails, and the shutter opening of every dash.

Grouping. A dash is elongated along the diurnal motion; its length is the
motion during one opening, so the distance to the next dash of its trail is
about ``length * period / open`` (the *spacing*, one regular step of the
shutter). A link between two dashes is admissible when their separation lies
along both their local axes (within ``max_angle_deg``) and spans one or two
steps (two: a skipped opening or a dash lost in detection). Links are taken
shortest first, each side of a dash once: a neighbouring trail's dash that
lies nearer along the axis than the trail's own next one across its skipped
opening is by then held by its own trail's shorter link. The chains are the
trails. (``flux_outliers`` then takes out dashes with far more or less light
than their trail's others: blends and foreign dashes.)

Openings. The dashes of a trail, in order along it, lie at ``s = a + b t_k``
(``t_k`` the middle of opening ``k``, ``b`` the trail's speed on the plate,
signed). Every alignment of the first two dashes with two openings one or
two list entries apart, in both directions, fixes ``a, b``; it is admissible
when every dash then falls within ``time_tolerance`` (a fraction of the
shortest interval between openings) of a distinct opening and the speed
agrees with the dashes' length (``|b| open_s`` within ``length_tolerance`` of
their median length), every dash lies on the fitted motion (a quadratic in
time from four dashes on: the projection's scale changes along a long trail)
to its measuring precision, and the speed from one dash to the next changes
smoothly (within ``speed_tolerance``: two collinear trails joined, or a blend,
break it). Each admissible alignment predicts where the trail's other
openings would have left dashes (along and across the trail: its arc); one
that falls inside the format where the scan has no image counts against it.
An image there (the trail's other part, cut off by a lost dash; or a blend or
artefact that may hide the dash) does not. The alignment with the fewest
missing dashes wins when the next best has at least ``margin`` more; the
skipped opening, a trail entering or leaving the format and the order along
the trail make that so for most trails. A trail left ambiguous in its
direction alone takes the direction of motion of its nearest resolved
neighbours (the diurnal motion varies smoothly over the plate). Any other
trail is flagged and left out, never guessed.

Once the plate is adjusted, ``confirm.py`` checks and completes this for the
dashes of identified stars.
"""
from __future__ import annotations

import bisect
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree


@dataclass
class Assignment:
    """Per dash: ``trail`` (-1 none), ``opening`` (-1 left out), ``t_s`` (nan left out), ``status``."""

    trail: np.ndarray
    opening: np.ndarray
    t_s: np.ndarray
    status: np.ndarray      # "assigned", "no trail", "ambiguous", "inconsistent"
    velocity_mm_s: np.ndarray  # (n_trails, 2) motion of each trail on the plate (nan unresolved)

    def counts(self) -> dict:
        s, c = np.unique(self.status, return_counts=True)
        return {str(k): int(v) for k, v in zip(s, c)}


def local_length(x_mm, y_mm, length_mm, k=25) -> np.ndarray:
    """Each dash's length as the median of its ``k`` nearest dashes' (the speed on the plate varies
    slowly; a saturated or blended dash alone would mislead the spacing)."""
    p = np.c_[x_mm, y_mm].astype(float)
    L = np.asarray(length_mm, float)
    if len(p) == 0:
        return L.copy()
    _, nb = cKDTree(p).query(p, k=min(k, len(p)))
    return np.median(L[np.atleast_2d(nb.T).T], axis=1) if len(p) > 1 else L.copy()


def flux_outliers(trail, flux, ratio=1.6, min_dashes=2) -> np.ndarray:
    """Dashes (bool (N,)) whose flux differs from the median of their trail's dashes by more than a factor
    ``ratio``.

    A star's dashes hold the same light to a few per cent (the openings are equal; only the extinction
    changes over a trail): one with half as much again is a blend with another star's dash, one with far
    less a fainter star's dash linked to the trail.
    """
    trail = np.asarray(trail)
    flux = np.asarray(flux, float)
    out = np.zeros(len(trail), bool)
    on = np.flatnonzero(trail >= 0)
    if len(on) == 0:
        return out
    ids, inv, n = np.unique(trail[on], return_inverse=True, return_counts=True)
    order = np.argsort(inv, kind="stable")
    med = np.array([np.median(g) for g in np.split(flux[on][order], np.cumsum(n)[:-1])])
    out[on] = (n[inv] >= min_dashes) & ((flux[on] > ratio * med[inv]) | (flux[on] < med[inv] / ratio))
    return out


def renumber_trails(trail) -> np.ndarray:
    """Trails numbered 0, 1, ... again, a trail left with a single dash dissolved (-1)."""
    trail = np.asarray(trail)
    out = np.full(len(trail), -1)
    on = trail >= 0
    ids, inv, n = np.unique(trail[on], return_inverse=True, return_counts=True)
    keep = n >= 2
    new = np.where(keep, np.cumsum(keep) - 1, -1)
    out[on] = new[inv]
    return out


def _union_find(n, pairs):
    parent = np.arange(n)

    def find(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i, j in pairs:
        ri, rj = find(i), find(j)
        if ri != rj:
            parent[max(ri, rj)] = min(ri, rj)
    return np.array([find(i) for i in range(n)])


def group_dashes(x_mm, y_mm, angle_deg, length_mm, *, period_s, open_s, max_angle_deg=12.0,
                 max_steps=2.5, max_offset_mm=0.03) -> np.ndarray:
    """Trail number of each dash (0, 1, ...; -1 for a dash with no partner).

    Parameters
    ----------
    x_mm, y_mm, angle_deg, length_mm : (N,) dash centroids, long-axis angle (from +x to +y) and length
    period_s, open_s : the shutter's regular step and opening length, s (the spacing is
        ``length * period_s / open_s``)
    max_angle_deg : the separation must lie along both dashes' axes within this angle
    max_steps : largest separation, in spacings (2 steps: one opening skipped or lost)
    max_offset_mm : largest offset across the axis, beyond the angle allowance
    """
    p = np.c_[x_mm, y_mm].astype(float)
    n = len(p)
    if n < 2:
        return np.full(n, -1)
    # the local direction of motion: the axial mean (doubled angles) of the nearest dashes' axes, so that a
    # round (saturated, or slow near the pole) dash takes its neighbours' direction
    th2 = 2 * np.radians(np.asarray(angle_deg, float))
    _, nb = cKDTree(p).query(p, k=min(15, n))
    th = 0.5 * np.arctan2(np.median(np.sin(th2)[nb], axis=1), np.median(np.cos(th2)[nb], axis=1))
    ax = np.c_[np.cos(th), np.sin(th)]
    spacing = np.asarray(length_mm, float) * period_s / open_s
    tree = cKDTree(p)
    sin_max = np.sin(np.radians(max_angle_deg))
    # every admissible link, with the side of each end it occupies (0: ahead along that dash's axis)
    cand = tree.query_ball_point(p, r=max_steps * spacing * 1.3)
    ei, ej, ed = [], [], []
    for i, js in enumerate(cand):
        js = np.asarray(js, dtype=np.int64)
        js = js[js > i]
        if len(js) == 0:
            continue
        d = p[js] - p[i]
        dist = np.hypot(d[:, 0], d[:, 1])
        sp = 0.5 * (spacing[i] + spacing[js])
        cross_i = np.abs(d[:, 0] * ax[i, 1] - d[:, 1] * ax[i, 0])
        cross_j = np.abs(d[:, 0] * ax[js, 1] - d[:, 1] * ax[js, 0])
        ok = ((dist > 0.75 * sp) & (dist < max_steps * sp) & (cross_i < sin_max * dist + max_offset_mm)
              & (cross_j < sin_max * dist + max_offset_mm))
        ei.append(np.full(ok.sum(), i))
        ej.append(js[ok])
        ed.append(dist[ok])
    if not ei:
        return np.full(n, -1)
    ei, ej, ed = np.concatenate(ei), np.concatenate(ej), np.concatenate(ed)
    dvec = p[ej] - p[ei]
    side_i = np.where(np.einsum("ij,ij->i", dvec, ax[ei]) > 0, 0, 1)
    side_j = np.where(np.einsum("ij,ij->i", -dvec, ax[ej]) > 0, 0, 1)
    # shortest links first, each side of a dash taken once: a dash of a neighbouring trail that lies
    # nearer along the axis than the next dash of one's own trail is already taken by its own trail's
    # link, which is shorter (where a plain nearest-neighbour rule would cut the trail there)
    slot = np.zeros((n, 2), bool)
    pairs = []
    for k in np.argsort(ed, kind="stable"):
        i, j, si, sj = ei[k], ej[k], side_i[k], side_j[k]
        if slot[i, si] or slot[j, sj]:
            continue
        slot[i, si] = slot[j, sj] = True
        pairs.append((i, j))
    root = _union_find(n, pairs)
    linked = np.zeros(n, bool)
    for i, j in pairs:
        linked[i] = linked[j] = True
    out = np.full(n, -1)
    roots = np.unique(root[linked])
    out[linked] = np.searchsorted(roots, root[linked])
    return out


def _nearest(t_sorted, t):
    """Index of the nearest of ascending floats ``t_sorted`` to ``t`` (the first of two equally near)."""
    j = bisect.bisect_left(t_sorted, t)
    if j == 0:
        return 0
    if j == len(t_sorted):
        return j - 1
    return j - 1 if t - t_sorted[j - 1] <= t_sorted[j] - t else j


def _alignments(s, t_mid, length, open_s, *, time_tolerance, length_tolerance, speed_tolerance=0.04,
                sigma_mm=0.002):
    """Admissible alignments of dashes at sorted positions ``s`` (mm) along a trail: (openings (n,), coef),
    ``coef`` the motion ``s(t) = coef[0] + coef[1] t (+ coef[2] t^2)``, mm and s."""
    K = len(t_mid)
    dt_min = np.min(np.diff(t_mid)) if K > 1 else 1.0
    out, seen = [], set()
    tm, sl, tol_s = [float(v) for v in t_mid], [float(v) for v in s], time_tolerance * dt_min
    for sign in (1, -1):
        order = np.arange(len(s)) if sign > 0 else np.arange(len(s))[::-1]
        s0, s1 = s[order[0]], s[order[1]]
        for k0 in range(K):
            for k1 in (k0 + 1, k0 + 2):
                if k1 >= K:
                    continue
                b = (s1 - s0) / (t_mid[k1] - t_mid[k0])
                if b == 0 or abs(abs(b) * open_s - length) > length_tolerance * length:
                    continue
                a = s0 - b * t_mid[k0]
                # grow the alignment dash by dash along the motion, refitting a, b as it goes (one pair's
                # speed alone is too rough for the far end of a long trail): the least-squares line from its
                # sums about the first epoch, in plain floats (this loop is most of a scan's time)
                ks = [k0, k1]
                n_, st, ss, stt, sts = 2, tm[k1] - tm[k0], s0 + s1, (tm[k1] - tm[k0]) ** 2, (tm[k1] - tm[k0]) * s1
                good = True
                for m in range(2, len(s)):
                    si = sl[order[m]]
                    t_pred = (si - a) / b
                    kn = _nearest(tm, t_pred)
                    # the tolerance widened by the prediction's own error (the dash's and the line's so far,
                    # 4 sigma, in time): dashes a few per cent of a step apart in precision (closely spaced
                    # openings) would otherwise fail on the first pair's rough speed
                    tp = t_pred - tm[k0]
                    sxx = stt - st * st / n_
                    grow = 4.0 * sigma_mm * np.sqrt(1.0 + 1.0 / n_ + (tp - st / n_) ** 2 / sxx) / abs(b)
                    if abs(t_pred - tm[kn]) > tol_s + grow or kn in ks:
                        good = False
                        break
                    ks.append(kn)
                    ti = tm[kn] - tm[k0]
                    n_, st, ss, stt, sts = n_ + 1, st + ti, ss + si, stt + ti * ti, sts + ti * si
                    b = (n_ * sts - st * ss) / (n_ * stt - st * st)
                    a = (ss - b * st) / n_ - b * tm[k0]
                if not good:
                    continue
                k = np.empty(len(s), int)
                k[order] = ks
                # refit a, b to all dashes; every dash must then sit on its opening (the speed along a
                # trail is constant to a part in a thousand: two collinear trails joined would not)
                tk = t_mid[k]
                A = np.c_[np.ones(len(s)), tk] if len(s) < 4 else np.c_[np.ones(len(s)), tk, tk**2]
                coef = np.linalg.lstsq(A, s, rcond=None)[0]
                a, b = coef[0], coef[1]
                # each dash on the motion to its measuring precision (8 sigma; at least 2 % of a step, the
                # residual curvature of the fit): a foreign dash where the trail's own was lost is not
                if np.any(np.abs(s - A @ coef) > max(8.0 * sigma_mm, 0.02 * abs(b) * dt_min)):
                    continue
                # the speed between consecutive dashes changes smoothly (the scale of the projection
                # across the trail): a step out of line is two trails joined, or a blend
                order_t = np.argsort(tk)
                r = np.diff(s[order_t]) / np.diff(tk[order_t])
                if len(r) >= 2:
                    tc = 0.5 * (tk[order_t][1:] + tk[order_t][:-1])
                    fit = np.polyval(np.polyfit(tc, r, 1 if len(r) >= 3 else 0), tc)
                    # allowance: the trend's tolerance plus 4 sigma of a step's measured length
                    allow = speed_tolerance * abs(np.median(r)) + 4 * np.sqrt(2) * sigma_mm / np.diff(tk[order_t])
                    if np.any(np.abs(r - fit) > allow):
                        continue
                key = tuple(k.tolist())
                if key not in seen:
                    seen.add(key)
                    out.append((k, coef))
    return out


def assign_openings(x_mm, y_mm, length_mm, trail, shutter_s, *, half_plate_mm, time_tolerance=0.2,
                    length_tolerance=0.35, margin=2, edge_margin_mm=0.2, sigma_mm=0.002,
                    covering=None) -> Assignment:
    """The opening of every dash of every trail (see the module docstring), or the reason it is left out.

    Parameters
    ----------
    x_mm, y_mm, length_mm : (N,) the dashes
    trail : (N,) trail of each dash (``group_dashes``), -1 none
    shutter_s : (K, 2) openings [open, close], s after DATE-OBS
    half_plate_mm : (2,) half the format: predicted dashes outside it (within ``edge_margin_mm``) are not missed
    sigma_mm : a dash position's standard error, mm (the allowance of the speed check)
    covering : (N,) bool, images that may hide a dash within half a spacing (blends, artefacts, edge
        images): a predicted dash there is not counted missing
    """
    x, y = np.asarray(x_mm, float), np.asarray(y_mm, float)
    L = np.asarray(length_mm, float)
    trail = np.array(trail)
    sh = np.asarray(shutter_s, float)
    t_mid = sh.mean(axis=1)
    open_s = float(np.median(sh[:, 1] - sh[:, 0]))
    half = np.asarray(half_plate_mm, float) - edge_margin_mm
    n = len(x)
    opening = np.full(n, -1)
    status = np.where(trail < 0, "no trail", "ambiguous").astype(object)
    ids = np.unique(trail[trail >= 0])
    vel = np.full((len(ids), 2), np.nan)
    centre = np.zeros((len(ids), 2))
    pending = {}
    finite = np.isfinite(x) & np.isfinite(y)
    every = cKDTree(np.c_[x[finite], y[finite]])
    hide = finite & (np.zeros(n, bool) if covering is None else np.asarray(covering, bool))
    hiding = cKDTree(np.c_[x[hide], y[hide]]) if hide.any() else None
    dt_min = float(np.min(np.diff(t_mid)))
    for ti in ids:
        sel = np.flatnonzero(trail == ti)
        p = np.c_[x[sel], y[sel]]
        c = p.mean(axis=0)
        centre[ti] = c
        u, sv, vt = np.linalg.svd(p - c, full_matrices=False)
        axis = vt[0]
        s = (p - c) @ axis
        order = np.argsort(s)
        sel, s = sel[order], s[order]
        cands = _alignments(s, t_mid, float(np.median(L[sel])), open_s, time_tolerance=time_tolerance,
                            length_tolerance=length_tolerance, sigma_mm=sigma_mm)
        if not cands:
            status[sel] = "inconsistent"
            continue
        scored = []
        perp = np.array([-axis[1], axis[0]])
        q = (p[order] - c) @ perp                  # across the axis: the diurnal arc's curvature
        for k, coef in cands:
            b = coef[1]
            others = np.setdiff1d(np.arange(len(t_mid)), k)
            deg = len(coef) - 1
            qc = np.polyfit(t_mid[k], q, deg)
            t_o = t_mid[others]
            along = np.polyval(coef[::-1], t_o)
            pos = c + np.outer(along, axis) + np.outer(np.polyval(qc, t_o), perp)
            inside = (np.abs(pos[:, 0]) < half[0]) & (np.abs(pos[:, 1]) < half[1])
            # a predicted dash counts as missing only where the scan has no dash at all: the trail's other
            # part, cut off by a lost dash or a foreign link, is found there and does not count against it
            found = np.isfinite(every.query(pos, distance_upper_bound=0.1 * abs(b) * dt_min + 0.02)[0])
            # nor where a blend, an artefact or an edge image covers the place: the dash may be inside it
            if hiding is not None:
                found |= np.isfinite(hiding.query(pos, distance_upper_bound=0.5 * abs(b) * dt_min)[0])
            missing = int(np.sum(inside & ~found))
            scored.append((missing, k, b * axis))
        scored.sort(key=lambda r: r[0])
        pending[ti] = (sel, scored)
    # pass 1: trails whose best alignment is clear; pass 2: direction from the resolved neighbours
    resolved = {}
    for ti, (sel, scored) in pending.items():
        if len(scored) == 1 or scored[1][0] >= scored[0][0] + margin:
            resolved[ti] = scored[0]
    if resolved:
        keys = np.array(list(resolved))
        tree = cKDTree(centre[keys])
        vref = np.array([resolved[k][2] for k in keys])
        for ti, (sel, scored) in pending.items():
            if ti in resolved:
                continue
            _, nb = tree.query(centre[ti], k=min(3, len(keys)))
            v = np.mean(vref[np.atleast_1d(nb)], axis=0)
            same = [r for r in scored if r[2] @ v > 0 and 0.75 < np.linalg.norm(r[2]) / np.linalg.norm(v) < 1.33]
            if same and (len(same) == 1 or same[1][0] >= same[0][0] + margin):
                resolved[ti] = same[0]
    for ti, (missing, k, v) in resolved.items():
        sel = pending[ti][0]
        opening[sel] = k
        status[sel] = "assigned"
        vel[ti] = v
    t_s = np.where(opening >= 0, t_mid[np.maximum(opening, 0)], np.nan)
    return Assignment(trail=trail, opening=opening, t_s=t_s, status=status.astype(str), velocity_mm_s=vel)
