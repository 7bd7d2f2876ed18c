"""Every dash's star and opening told by the adjusted plate (a fixed camera's scan, second pass).

The geometric assignment (``assign.py``) sees only a trail's own dashes: the
order along it, its speed, the skipped opening and the format's edges. Once
the plate is adjusted, the model places every catalogue star of the field at
the middle of every opening to a few micrometres, while one star's dashes of
consecutive openings lie a whole spacing apart (0.1 to 1 mm): a dash that sits
on one such prediction, and on no other, is that star's at that opening beyond
doubt. This pass

* confirms the geometric opening of the dashes of identified stars, or
  corrects it (a trail cut in two at a lost dash, read in the wrong direction);
* gives their opening to dashes the geometry left out (ambiguous trails,
  pieces of trail, dashes on no trail);
* leaves the opening of an unidentified star's trail (no catalogue star: the
  model cannot tell) as the geometry gave it.

A dash is matched when its nearest prediction lies within ``k_sigma`` of its
error (the dash's centroid error and the plate's residual scatter in
quadrature) and the second nearest is more than ``separation`` times that
tolerance away (1.5: 7.5 sigma, a distance no dash strays from its own
prediction; openings closer than a few tolerances, 36 um apart on a 100 mm
camera's plate chopped every 5 s, must still be told apart); one dash per
prediction (mutual nearest). Two stars whose
predictions coincide leave their dash out: it is a blend.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from astropy.time import TimeDelta
from scipy.spatial import cKDTree

from pipeline import model, places


@dataclass
class Predicted:
    """Every catalogue star of the field at every opening, on the plate."""

    star: np.ndarray      # (M,) index into the field catalogue
    opening: np.ndarray   # (M,) index into the shutter list
    xy_mm: np.ndarray     # (M, 2)


def predict_dashes(fit, field, epoch, t_mid_s, site, weather, half_mm, min_alt_deg=5.0) -> Predicted:
    """The plate position of every field star at the middle of every opening, inside the format.

    Parameters
    ----------
    fit : adjust.Fit (its parameters, parity, R_cm, fixed distortion and plate terms)
    field : Catalog, the field's stars;  epoch : astropy Time, DATE-OBS
    t_mid_s : (K,) openings' middles, s after DATE-OBS;  half_mm : (2,) half the format, mm
    """
    star, opening, xy = [], [], []
    for k, t in enumerate(np.asarray(t_mid_s, float)):
        pl = places.observed_places(field, epoch + TimeDelta(float(t), format="sec"), site, weather)
        up = np.flatnonzero(pl.alt_deg >= min_alt_deg)
        x, y = model.project(fit.params, pl.enu[up], fit.parity, fit.R_cm, fit.A_fixed, fit.terms)
        ok = np.isfinite(x) & np.isfinite(y) & (np.abs(x) <= half_mm[0]) & (np.abs(y) <= half_mm[1])
        star.append(up[ok])
        opening.append(np.full(ok.sum(), k))
        xy.append(np.c_[x[ok], y[ok]])
    return Predicted(np.concatenate(star), np.concatenate(opening), np.concatenate(xy))


DISPUTED = -2   # match_dashes' star of a dash the model does not place though it lies among its predictions


def match_dashes(xy_mm, tol_mm, pred: Predicted, *, separation=1.5, dispute=3.0):
    """Each dash's (star, opening) from the predictions, or (-1, -1); (``DISPUTED``, the nearest prediction's
    opening) for a dash within ``dispute`` tolerances of a prediction that is matched to none: it lies on an
    identified star's trail where the model does not place it for sure (a misplaced dash of a blended row,
    a dust speck on the trail, a wide error), so a geometric opening other than that one is not to be
    trusted.

    Parameters
    ----------
    xy_mm : (N, 2) dashes;  tol_mm : (N,) or scalar, the largest distance to a prediction, mm
    pred : the predictions;  separation : the second nearest prediction must lie this many tolerances away
    dispute : nearer than this many tolerances to a prediction and not matched: disputed

    Returns
    -------
    star, opening : (N,) int;  dist_mm : (N,) distance to the nearest prediction (inf: none near)
    """
    xy = np.asarray(xy_mm, float)
    n = len(xy)
    star, opening = np.full(n, -1), np.full(n, -1)
    dist = np.full(n, np.inf)
    if n == 0 or len(pred.star) == 0:
        return star, opening, dist
    tol = np.broadcast_to(np.asarray(tol_mm, float), (n,))
    d, j = cKDTree(pred.xy_mm).query(xy, k=2)
    d = np.atleast_2d(d)
    j = np.atleast_2d(j)
    dist = d[:, 0]
    ok = (d[:, 0] <= tol) & (d[:, 1] > separation * tol)
    # one dash per prediction: the nearest of those that claim it
    back = cKDTree(xy).query(pred.xy_mm[j[ok, 0]])[1]
    mine = back == np.flatnonzero(ok)
    sel = np.flatnonzero(ok)[mine]
    star[sel] = pred.star[j[sel, 0]]
    opening[sel] = pred.opening[j[sel, 0]]
    near = (star < 0) & (dist <= dispute * tol)
    star[near] = DISPUTED
    opening[near] = pred.opening[j[near, 0]]
    return star, opening, dist


def reconcile(geo_opening, geo_status, star, opening):
    """The final opening and status of every dash, and the counts of what the model changed.

    A model match decides (its opening replaces the geometry's); a dash the model disputes (``DISPUTED``:
    near a prediction, matched to none) keeps a geometric opening that is the nearest prediction's, and is
    left out otherwise (status "disputed", opening -1); elsewhere (no prediction near: a star the catalogue
    lacks) the geometric assignment stands. Returns opening (N,), status (N,) and counts {"confirmed",
    "corrected", "recovered", "disputed"} (disputed: of the geometry's assigned dashes).
    """
    geo = np.asarray(geo_opening)
    star = np.asarray(star)
    status = np.array(geo_status, dtype=object)
    out = geo.copy()
    m = star >= 0
    confirmed = m & (geo >= 0) & (geo == opening)
    corrected = m & (geo >= 0) & (geo != opening)
    recovered = m & (geo < 0)
    disputed = (star == DISPUTED) & (geo != opening)
    out[m] = opening[m]
    status[m] = "assigned"
    out[disputed] = -1
    status[disputed] = "disputed"
    return out, status.astype(str), {"confirmed": int(confirmed.sum()), "corrected": int(corrected.sum()),
                                     "recovered": int(recovered.sum()),
                                     "disputed": int((disputed & (geo >= 0)).sum())}


def trails_by_star(trail, star):
    """Trail numbers with the model's stars, one star per trail: every dash placed on star ``s`` joins the trail
    most of that star's dashes were grouped into, unless a star with more dashes there has it already (two
    stars' trails chained into one by the geometry); else a new number. The others keep theirs."""
    trail = np.asarray(trail).copy()
    star = np.asarray(star)
    placed = np.unique(star[star >= 0], return_counts=True)
    nxt = int(trail.max()) + 1 if len(trail) else 0
    owner = {}
    for s in placed[0][np.argsort(-placed[1], kind="stable")]:   # the star with most dashes first
        mine = star == s
        vals, cnt = np.unique(trail[mine & (trail >= 0)], return_counts=True)
        free = [(c, v) for v, c in zip(vals.tolist(), cnt.tolist()) if v not in owner]
        if free:
            k = max(free)[1]
        else:
            k, nxt = nxt, nxt + 1
        owner[k] = s
        trail[mine] = k
    return trail
