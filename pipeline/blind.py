"""Blind identification: a plate matched to the catalogue without any pointing.

The method (docs/identify.md has the reasoning and the figures):

1. **Index, once per catalogue.** Catalogue stars are ranked by the magnitude
   a blue-sensitive emulsion sees (:func:`emulsion_magnitude`). For each of a
   few angular *levels* (quad sizes from ~1/3 of the smallest to ~4/5 of the
   largest field) the brightest stars are thinned to an even spread (no two
   closer than ~0.25 of the level size); every such star, with three of its
   ``n_neighbours`` brightest neighbours within the level size, forms a
   *quad*. Its code is the five smaller of its six angular edges divided by
   the largest (invariant under rotation, scale and mirroring), plus the log
   of the largest edge, weighted so that a relative scale error of
   ``scale_tolerance`` counts as much as the code tolerance. Codes sit in a
   k-d tree (as in astrometry.net); the arrays are cached in ``catalogs/data/``.
2. **Hypotheses.** Detections are turned into unit vectors of the camera
   frame with the nominal camera constant (gnomonic inverse). Quads of the
   brightest detections, brightest first, are looked up in the tree; each
   near code gives a star correspondence (the permutation that best matches
   the edge matrices), a camera constant from the scale ratio, and a rotation
   plate -> ICRS by the orthogonal Procrustes (Kabsch) solution; a negative
   determinant means an image mirrored against the (left-handed) camera frame
   of plate-model.md, i.e. parity +1; a proper rotation means parity -1.
3. **Verification of the whole field.** The catalogue stars inside the
   hypothesised field are projected; the brightest detections (the quad's
   own four left out) are counted against them at a wide tolerance, a plate
   affinity is fitted to those pairs (it absorbs refraction, aberration and
   scale), and they are counted again at a tolerance set by the fit. Under
   the null hypothesis (the field is not where the quad says) a detection
   falls near one of the ``M`` predicted stars by chance with probability at
   most ``p = M pi r^2 / A``; the count ``k`` (less 3 for the three pairs the
   six-parameter affinity could force) is binomial. The false-alarm
   probability of the ``t``-th hypothesis tested is bounded by
   ``t (t + 1) P(K >= k)``: accepting only below ``alpha`` keeps the chance
   of accepting *any* wrong hypothesis of a plate below
   ``sum alpha / (t (t + 1)) = alpha``. The log-odds reported is
   ``-ln`` of that bound.
4. **Hand-over.** The accepted rotation gives the axis in ICRS; with the
   plate's epoch and site it becomes observed azimuth, altitude and swing
   (:func:`pipeline.places.icrs_to_observed`). The catalogue stars of the
   field are carried to observed places and matched in plate millimetres by
   the camera model (a few rounds of mutual nearest neighbours and fits of
   orientation, camera constant and a cubic distortion), exactly as the
   approximate-axis mode ends.
"""
from __future__ import annotations

import hashlib
import json
import math
import time
from dataclasses import dataclass, field
from itertools import combinations, permutations
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree
from scipy.stats import binom

from catalogs.query import unit_vectors
from pipeline import adjust, identify, model, places
from pipeline.emulsion import BLUE, Emulsion, emulsion_magnitude  # noqa: F401  (re-exported)
from pipeline.identify import Identification, IdentificationError, mutual_matches

INDEX_VERSION = 1
CACHE_DIR = Path(__file__).resolve().parent.parent / "catalogs" / "data"
_PAIRS = np.array(list(combinations(range(4), 2)))          # the 6 edges of a quad
_PERMS = np.array(list(permutations(range(4))))             # 24 star orders
MIN_ALTITUDE_DEG = 5.0                                      # as in pipeline.reduce: refraction untrusted below


# --------------------------------------------------------------------------------------------
# Quad codes
# --------------------------------------------------------------------------------------------

def edge_angles(v: np.ndarray) -> np.ndarray:
    """The six angular edges (rad) of quads of unit vectors ``v`` (Q, 4, 3): (Q, 6) in ``_PAIRS`` order."""
    chord = np.linalg.norm(v[:, _PAIRS[:, 0]] - v[:, _PAIRS[:, 1]], axis=-1)
    return 2.0 * np.arcsin(np.clip(chord / 2.0, 0.0, 1.0))


def quad_codes(edges_rad: np.ndarray, scale_weight: float) -> np.ndarray:
    """Codes (Q, 6): the five smaller edges over the largest, ascending, and ``scale_weight ln(largest)``."""
    e = np.sort(edges_rad, axis=1)
    return np.c_[e[:, :5] / e[:, 5:6], scale_weight * np.log(e[:, 5])]


def _edge_matrix(edges):
    """(Q, 4, 4) symmetric matrices of the six edges."""
    m = np.zeros((len(edges), 4, 4))
    m[:, _PAIRS[:, 0], _PAIRS[:, 1]] = edges
    m[:, _PAIRS[:, 1], _PAIRS[:, 0]] = edges
    return m


def best_permutation(edges_a, edges_b) -> np.ndarray:
    """For each pair of quads, the order ``perm`` (H, 4) of b's stars that matches a's edges best (scale-free)."""
    a = _edge_matrix(edges_a / edges_a.max(axis=1, keepdims=True))
    b = _edge_matrix(edges_b / edges_b.max(axis=1, keepdims=True))
    bp = b[:, _PERMS[:, :, None], _PERMS[:, None, :]]          # (H, 24, 4, 4)
    cost = np.abs(bp - a[:, None]).sum(axis=(2, 3))
    return _PERMS[np.argmin(cost, axis=1)]


def kabsch(p: np.ndarray, q: np.ndarray):
    """Rotations R (H, 3, 3), det +1, minimising sum |q_i - R p_i|^2 for point sets (H, n, 3); and the sign
    of the determinant of the best orthogonal matrix (-1: q is a mirror image of p)."""
    m = np.einsum("hni,hnj->hij", q, p)
    u, _, vt = np.linalg.svd(m)
    d = np.sign(np.linalg.det(u @ vt))
    d = np.where(d == 0, 1.0, d)
    fix = np.ones((len(p), 3))
    fix[:, 2] = d
    return u @ (fix[:, :, None] * vt), d


# --------------------------------------------------------------------------------------------
# The index
# --------------------------------------------------------------------------------------------

@dataclass
class AsterismIndex:
    """Quads of catalogue stars and their codes, plus the verification stars.

    Attributes
    ----------
    codes : (Q, 6) float32 quad codes (:func:`quad_codes`).
    quads : (Q, 4) int32 rows into ``star_xyz``.
    star_xyz : (S, 3) ICRS unit vectors (catalogue epoch) of the stars in quads.
    ver_row : (V,) catalogue rows of every star to the magnitude limit, brightest first.
    ver_mag : (V,) their emulsion magnitudes.
    meta : dict; ``catalog``, ``mag_limit``, ``fov_min_deg``, ``fov_max_deg``, ``levels_deg``,
        ``build_seconds``, ...
    """

    codes: np.ndarray
    quads: np.ndarray
    star_xyz: np.ndarray
    ver_row: np.ndarray
    ver_mag: np.ndarray
    meta: dict
    ver_xyz: np.ndarray = None
    tree: cKDTree = None
    ver_tree: cKDTree = None

    def __post_init__(self):
        self.tree = cKDTree(self.codes.astype(np.float64))

    def attach(self, catalog) -> "AsterismIndex":
        """Bind the catalogue the index was built from (for the verification stars)."""
        self.ver_xyz = unit_vectors(catalog.ra_deg[self.ver_row], catalog.dec_deg[self.ver_row])
        self.ver_tree = cKDTree(self.ver_xyz)
        return self

    @property
    def nbytes(self) -> int:
        return int(sum(a.nbytes for a in (self.codes, self.quads, self.star_xyz, self.ver_row, self.ver_mag)))

    def save(self, path) -> Path:
        from pipeline.files import write_file

        return write_file(path, lambda tmp: np.savez(
            tmp, codes=self.codes, quads=self.quads, star_xyz=self.star_xyz, ver_row=self.ver_row,
            ver_mag=self.ver_mag, meta=np.array(json.dumps(self.meta))))

    @classmethod
    def load(cls, path) -> "AsterismIndex":
        with np.load(path, allow_pickle=False) as z:
            return cls(z["codes"], z["quads"], z["star_xyz"], z["ver_row"], z["ver_mag"],
                       json.loads(str(z["meta"])))


def level_sizes_deg(fov_min_deg: float, fov_max_deg: float, ratio: float = 1.6) -> list[float]:
    """Neighbourhood radii of the index levels, degrees: from 0.35 of the smallest field to 0.8 of the largest."""
    sizes, s = [], 0.35 * fov_min_deg
    while s <= 0.8 * fov_max_deg * ratio ** 0.5:
        sizes.append(round(s, 4))
        s *= ratio
    return sizes


def spread_brightest(xyz: np.ndarray, min_sep_deg: float) -> np.ndarray:
    """Greedy thinning of stars given brightest first: keep a star unless a kept one lies within the separation."""
    tree = cKDTree(xyz)
    chord = 2.0 * math.sin(math.radians(min_sep_deg) / 2.0)
    blocked = np.zeros(len(xyz), bool)
    keep = []
    for i in range(len(xyz)):
        if not blocked[i]:
            keep.append(i)
            blocked[tree.query_ball_point(xyz[i], chord)] = True
    return np.asarray(keep, dtype=np.int64)


def _level_quads(xyz: np.ndarray, size_deg: float, n_neighbours: int) -> np.ndarray:
    """Quads (anchor + 3 of its ``n_neighbours`` brightest neighbours within ``size_deg``); rows of ``xyz``."""
    tree = cKDTree(xyz)
    chord = 2.0 * math.sin(math.radians(size_deg) / 2.0)
    nb = tree.query_ball_point(xyz, chord)
    pad = np.full((len(xyz), n_neighbours), -1, dtype=np.int64)
    for a, lst in enumerate(nb):
        lst = sorted(j for j in lst if j != a)[:n_neighbours]   # rows are brightest first
        pad[a, :len(lst)] = lst
    trip = np.array(list(combinations(range(n_neighbours), 3)))
    q = pad[:, trip]                                              # (N, C, 3)
    q = np.concatenate([np.broadcast_to(np.arange(len(xyz))[:, None, None], q.shape[:2] + (1,)), q], axis=2)
    q = q.reshape(-1, 4)
    q = q[np.all(q >= 0, axis=1)]
    return np.unique(np.sort(q, axis=1), axis=0)


def build_index(catalog, *, mag_limit: float, fov_min_deg: float = 5.0, fov_max_deg: float = 60.0,
                emulsion: Emulsion = BLUE, n_neighbours: int = 8, code_tolerance: float = 0.008,
                scale_tolerance: float = 0.08, spread: float = 0.25, progress=None) -> AsterismIndex:
    """Build the asterism index of a catalogue for fields of ``fov_min_deg`` to ``fov_max_deg`` (plate side).

    Parameters
    ----------
    catalog : catalogs.catalog.Catalog
    mag_limit : faintest emulsion magnitude of stars indexed and verified, mag.
    fov_min_deg, fov_max_deg : range of the field sizes (the plate's side), degrees.
    emulsion : the colour transformation (:class:`Emulsion`).
    n_neighbours : brightest neighbours of an anchor star that form quads with it.
    code_tolerance : radius of the code look-up (ratio units).
    scale_tolerance : relative uncertainty of the nominal camera constant (sets the code's scale weight).
    spread : minimum separation of the stars of a level as a fraction of its size.
    progress : optional ``progress(done, total)`` after each level.
    """
    t0 = time.perf_counter()
    m = emulsion_magnitude(catalog.mag, catalog.bv, emulsion)
    ok = np.flatnonzero(np.isfinite(m) & (m <= mag_limit) & np.isfinite(catalog.ra_deg))
    rows = ok[np.lexsort((catalog.id[ok], m[ok]))]               # brightest first
    xyz = unit_vectors(catalog.ra_deg[rows], catalog.dec_deg[rows])
    levels = level_sizes_deg(fov_min_deg, fov_max_deg)
    all_quads, used = [], np.zeros(len(rows), bool)
    for size in levels:
        keep = spread_brightest(xyz, spread * size)
        q = keep[_level_quads(xyz[keep], size, n_neighbours)]     # rows of xyz
        all_quads.append(q)
        used[keep] = True
        if progress is not None:
            progress(len(all_quads), len(levels))
    quads = np.unique(np.concatenate(all_quads), axis=0)
    star = np.flatnonzero(used)
    remap = np.full(len(rows), -1, np.int64)
    remap[star] = np.arange(len(star))
    quads = remap[quads].astype(np.int32)
    star_xyz = xyz[star]
    scale_weight = code_tolerance / scale_tolerance
    codes = quad_codes(edge_angles(star_xyz[quads]), scale_weight).astype(np.float32)
    meta = {"version": INDEX_VERSION, "catalog": catalog.name, "n_catalog": int(len(catalog)),
            "mag_limit": float(mag_limit), "fov_min_deg": float(fov_min_deg), "fov_max_deg": float(fov_max_deg),
            "emulsion": emulsion.key(), "n_neighbours": n_neighbours, "levels_deg": levels,
            "code_tolerance": code_tolerance, "scale_tolerance": scale_tolerance, "scale_weight": scale_weight,
            "spread": spread, "n_quads": int(len(quads)), "n_stars": int(len(star)),
            "n_verify": int(len(rows)), "build_seconds": round(time.perf_counter() - t0, 2)}
    index = AsterismIndex(codes, quads, star_xyz, rows.astype(np.int64), m[rows].astype(np.float32), meta)
    return index.attach(catalog)


def index_path(catalog, *, mag_limit, fov_min_deg, fov_max_deg, emulsion: Emulsion = BLUE, **kw) -> Path:
    """The cache file of an index: named by catalogue, limit and field range, hashed on everything else
    (the build parameters, defaults included, so that a changed default never reads a stale cache)."""
    import inspect

    defaults = {k: p.default for k, p in inspect.signature(build_index).parameters.items()
                if p.kind is p.KEYWORD_ONLY
                and k not in ("mag_limit", "fov_min_deg", "fov_max_deg", "emulsion", "progress")}
    kw = {**defaults, **kw}
    ident = json.dumps({"v": INDEX_VERSION, "name": catalog.name, "n": int(len(catalog)),
                        "ids": hashlib.sha1(np.ascontiguousarray(catalog.id).tobytes()).hexdigest()[:12],
                        "em": emulsion.key(), **{k: kw[k] for k in sorted(kw)}}, sort_keys=True)
    h = hashlib.sha1(ident.encode()).hexdigest()[:10]
    return CACHE_DIR / f"blind-{catalog.name}-m{mag_limit:g}-f{fov_min_deg:g}-{fov_max_deg:g}-{h}.npz"


_LOADED: dict = {}


def open_index(catalog, *, mag_limit: float, fov_min_deg: float = 5.0, fov_max_deg: float = 60.0,
               emulsion: Emulsion = BLUE, cache_dir=None, **kw) -> AsterismIndex:
    """The index of a catalogue: from memory, from the cache file, or built (and cached) now."""
    path = index_path(catalog, mag_limit=mag_limit, fov_min_deg=fov_min_deg, fov_max_deg=fov_max_deg,
                      emulsion=emulsion, **kw)
    if cache_dir is not None:
        path = Path(cache_dir) / path.name
    key = (str(path), id(catalog))
    if key in _LOADED:
        return _LOADED[key]
    index = None
    if path.is_file():
        try:
            index = AsterismIndex.load(path).attach(catalog)
        except Exception as exc:  # a damaged cache (zip, key, shape or JSON error): named, then rebuilt
            import warnings
            warnings.warn(f"{path}: corrupt blind-index cache ({type(exc).__name__}: {exc}); rebuilding it",
                          stacklevel=2)
    if index is None:
        from pipeline.progress import callback
        index = build_index(catalog, mag_limit=mag_limit, fov_min_deg=fov_min_deg, fov_max_deg=fov_max_deg,
                            emulsion=emulsion, progress=callback("blind: index levels", "level"), **kw)
        index.save(path)
    index.meta["path"] = str(path)
    while len(_LOADED) >= MAX_LOADED:          # a few depths of the ladder stay in memory
        _LOADED.pop(next(iter(_LOADED)))
    _LOADED[key] = index
    return index


MAX_LOADED = 4
LADDER_COUNTS = (20, 50, 125)   # catalogue stars expected in the field at each rung of the depth ladder
LADDER_STEP_MAG = 0.5           # rungs rounded to this (shared caches for neighbouring fields)
LADDER_RANGE_MAG = (4.0, 9.5)   # Hipparcos is complete to ~8-9 mag


def depth_for_count(catalog, emulsion: Emulsion, field_deg2: float, count: float) -> float:
    """The emulsion magnitude at which a field of ``field_deg2`` holds ``count`` catalogue stars on average
    (all-sky mean density: the Milky Way holds more, the poles of the Galaxy fewer), mag."""
    m = np.sort(emulsion_magnitude(catalog.mag, catalog.bv, emulsion)[np.isfinite(catalog.mag)])
    n_sky = int(round(count * 41253.0 / field_deg2))
    return float(m[min(max(n_sky, 1), len(m)) - 1])


def depth_ladder(catalog, emulsion: Emulsion, field_deg2: float, hint=None, counts=LADDER_COUNTS) -> list[float]:
    """The index depths (emulsion magnitude) tried by :func:`identify_blind`, in order.

    Rungs are the depths at which the field holds ``counts`` stars on average,
    rounded to ``LADDER_STEP_MAG`` and kept in ``LADDER_RANGE_MAG``. A hint
    (the camera's ``mag_limit``) is tried first, then the rungs nearest it.
    """
    lo, hi = LADDER_RANGE_MAG
    rungs = sorted({float(np.clip(round(depth_for_count(catalog, emulsion, field_deg2, c) / LADDER_STEP_MAG)
                                  * LADDER_STEP_MAG, lo, hi)) for c in counts})
    if hint is None:
        return rungs
    h = float(np.clip(round(hint / LADDER_STEP_MAG) * LADDER_STEP_MAG, lo, hi))
    return [h] + sorted((r for r in rungs if r != h), key=lambda r: (abs(r - h), r))


# --------------------------------------------------------------------------------------------
# Solving in ICRS
# --------------------------------------------------------------------------------------------

@dataclass
class Hypothesis:
    """An accepted plate -> ICRS solution: ``e_icrs = R (x, -p y, c) / |..|`` for plate (x, y) mm.

    ``R`` is ``(u', -v', w)`` of plate-model.md in ICRS (the model's camera frame is left-handed), and
    ``p`` the plate's parity.
    """

    rotation: np.ndarray          # (3, 3), det +1
    parity: int
    c_mm: float
    det_index: np.ndarray         # detections matched in the verification
    ver_index: np.ndarray         # their stars: rows of index.ver_row
    n_verified: int               # detections tested
    n_predicted: int              # catalogue stars predicted on the plate and tested against
    k: int                        # matches counted
    chance_p: float               # probability of a chance match per detection
    tolerance_mm: float
    log_tail: float               # ln P(K >= k | null)
    false_alarm: float            # bound on the chance of a wrong solution this good
    log_odds: float               # -ln(false_alarm)
    tested: int                   # hypotheses verified before this one was accepted (inclusive)
    quad_det: np.ndarray


def plate_vectors(xy_mm: np.ndarray, c_mm: float, parity: int = 1) -> np.ndarray:
    """Unit vectors of the camera frame (x, p y, c)/|.| of plate points (N, 2), mm."""
    v = np.c_[xy_mm[:, 0], parity * xy_mm[:, 1], np.full(len(xy_mm), c_mm)]
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _log_binom_tail(k, n, p) -> float:
    """ln P(K >= k) for K ~ Binomial(n, p); the Chernoff bound where the exact value underflows."""
    if k <= 0:
        return 0.0
    if k > n:
        return -np.inf
    v = float(binom.logsf(k - 1, n, p))
    if np.isfinite(v):
        return v
    f = k / n
    kl = f * math.log(f / p) + (1 - f) * math.log((1 - f) / (1 - p)) if f < 1 else -math.log(p)
    return -n * kl


def _affine_fit(src, dst):
    """Least-squares affine map dst ~ [src 1] B: B (3, 2)."""
    a = np.c_[src, np.ones(len(src))]
    b, *_ = np.linalg.lstsq(a, dst, rcond=None)
    return b


class _Verifier:
    """The whole-field test of hypotheses for one plate (state shared across hypotheses)."""

    def __init__(self, index, det_xy, order, half_mm, *, n_verify, alpha, quad_tol_mm_frac):
        self.index = index
        self.det_xy = det_xy
        self.order = order
        self.half = half_mm
        self.top = order[:n_verify]
        self.alpha = alpha
        self.area = 4.0 * half_mm[0] * half_mm[1]
        self.r_wide = max(quad_tol_mm_frac * float(np.hypot(*half_mm)), 0.2)
        self.tested = 0

    def predict(self, rot, flip, c_mm, max_stars):
        """Plate positions (mm) and ver rows of the brightest catalogue stars in the hypothesised field."""
        diag = math.atan(float(np.hypot(*self.half)) / c_mm)
        w = rot[:, 2]
        idx = np.sort(self.index.ver_tree.query_ball_point(w, 2.0 * math.sin(diag / 2.0) * 1.0001))
        if len(idx) == 0:
            return np.zeros((0, 2)), idx
        q = self.index.ver_xyz[idx] @ rot                        # camera-frame components
        front = q[:, 2] > 1e-6
        idx, q = idx[front], q[front]
        x = c_mm * q[:, 0] / q[:, 2]
        y = flip * c_mm * q[:, 1] / q[:, 2]
        on = (np.abs(x) < self.half[0]) & (np.abs(y) < self.half[1])
        return np.c_[x[on], y[on]][:max_stars], idx[on][:max_stars]

    def test(self, rot, flip, c_mm, quad_det) -> Hypothesis | None:
        self.tested += 1
        t = self.tested
        det = self.top[~np.isin(self.top, quad_det)]
        pred, rows = self.predict(rot, flip, c_mm, max_stars=int(1.5 * len(det)) + 10)
        m = len(pred)
        # an index shallower than the image predicts fewer stars than there are detections: only the
        # brightest 2 m + 10 detections can be expected to match (the choice depends on m, not on positions,
        # so the binomial null below still holds)
        det = det[:2 * m + 10]
        n = len(det)
        if m < 5 or n < 5:
            return None
        tree = cKDTree(pred)
        d, j = tree.query(self.det_xy[det], distance_upper_bound=self.r_wide)
        hit = np.isfinite(d)
        p_wide = min(1.0, m * math.pi * self.r_wide**2 / self.area)
        k = int(hit.sum())
        if k < max(6, 2.0 * n * p_wide):       # quick exit: not even twice the chance rate
            return None
        # an affinity in the plate absorbs refraction, aberration and the scale error of the quad
        b = _affine_fit(pred[j[hit]], self.det_xy[det[hit]])
        moved = np.c_[pred, np.ones(m)] @ b
        resid = np.linalg.norm(moved[j[hit]] - self.det_xy[det[hit]], axis=1)
        r = float(np.clip(5.0 * 1.4826 * np.median(resid), 0.02, self.r_wide))
        d2, j2 = cKDTree(moved).query(self.det_xy[det], distance_upper_bound=r)
        hit2 = np.isfinite(d2)
        k2 = int(hit2.sum())
        p = min(1.0, m * math.pi * r**2 / self.area)
        # the affinity's 6 parameters can force 3 chance pairs to coincide
        log_tail = _log_binom_tail(k2 - 3, n, p)
        log_fap = min(0.0, log_tail + math.log(t * (t + 1.0)))
        if log_fap > math.log(self.alpha):
            return None
        # the camera frame (u', v', w) is left-handed: a proper rotation means a mirrored plate
        return Hypothesis(rot, -flip, c_mm, det[hit2], rows[j2[hit2]], n, m, k2, p, r, log_tail,
                          math.exp(log_fap), -log_fap, t, np.asarray(quad_det))


def solve_icrs(det_xy_mm, det_flux, index: AsterismIndex, *, c_mm: float, half_plate_mm,
               n_quad_stars: int = 25, n_verify: int = 150, alpha: float = 1e-9,
               max_tests: int = 4000) -> tuple[Hypothesis | None, dict]:
    """Find the rotation plate -> ICRS of a plate with no pointing.

    Parameters
    ----------
    det_xy_mm : (N, 2) measured plate coordinates, mm.
    det_flux : (N,) brightness (larger brighter), or None (list order taken as brightness order).
    index : the asterism index (with its catalogue attached).
    c_mm : nominal camera constant, mm.
    half_plate_mm : (2,) half the plate size, mm.
    n_quad_stars : brightest detections whose quads are looked up.
    n_verify : brightest detections counted in the verification.
    alpha : accepted bound on the probability of a wrong solution.
    max_tests : hypotheses verified at most.

    Returns
    -------
    (Hypothesis or None, stats dict)
    """
    xy = np.asarray(det_xy_mm, float)
    half = np.asarray(half_plate_mm, float)
    order = np.argsort(-np.asarray(det_flux, float), kind="stable") if det_flux is not None else np.arange(len(xy))
    meta = index.meta
    weight = meta["scale_weight"]
    tol = meta["code_tolerance"]
    ver = _Verifier(index, xy, order, half, n_verify=n_verify, alpha=alpha, quad_tol_mm_frac=0.02)
    stats = {"quads_looked_up": 0, "code_hits": 0, "hypotheses_tested": 0}
    top = order[:n_quad_stars]
    v_top = plate_vectors(xy[top], c_mm)
    for n in range(4, len(top) + 1):
        # the quads that bring in the n-th brightest detection
        trip = np.array(list(combinations(range(n - 1), 3)))
        iq = np.c_[trip, np.full(len(trip), n - 1)]
        e_img = edge_angles(v_top[iq])
        codes = quad_codes(e_img, weight)
        stats["quads_looked_up"] += len(iq)
        hits = index.tree.query_ball_point(codes, tol)
        hq = np.repeat(np.arange(len(iq)), [len(h) for h in hits])
        if len(hq) == 0:
            continue
        hc = np.concatenate([np.asarray(h, np.int64) for h in hits])
        stats["code_hits"] += len(hc)
        cat_q = index.quads[hc]
        e_cat = edge_angles(index.star_xyz[cat_q])
        perm = best_permutation(e_img[hq], e_cat)
        cat_q = np.take_along_axis(cat_q, perm, axis=1)
        e_cat = edge_angles(index.star_xyz[cat_q])
        # the camera constant from the scale ratio (gnomonic: tan of the angle scales as 1/c)
        c_est = c_mm * np.tan(e_img[hq].max(axis=1)) / np.tan(e_cat.max(axis=1))
        p_img = np.stack([plate_vectors(xy[top[iq[q]]], c) for q, c in zip(hq, c_est)])
        p_cat = index.star_xyz[cat_q]
        rot, det_sign = kabsch(p_img, p_cat)
        mirrored = det_sign < 0
        if mirrored.any():
            flip = p_img[mirrored].copy()
            flip[:, :, 1] *= -1
            rot[mirrored], _ = kabsch(flip, p_cat[mirrored])
            p_img[mirrored] = flip
        resid = np.linalg.norm(np.einsum("hij,hnj->hni", rot, p_img) - p_cat, axis=2).max(axis=1)
        good = resid < 2.0 * tol * e_cat.max(axis=1)
        for h in np.flatnonzero(good)[np.argsort(resid[good])]:
            sol = ver.test(rot[h], -1 if mirrored[h] else 1, float(c_est[h]), top[iq[hq[h]]])
            stats["hypotheses_tested"] = ver.tested
            if sol is not None:
                stats["quad_stars"] = n
                return sol, stats
            if ver.tested >= max_tests:
                return None, stats
    return None, stats


# --------------------------------------------------------------------------------------------
# The pipeline's entry point
# --------------------------------------------------------------------------------------------

@dataclass
class BlindIdentification(Identification):
    """An :class:`~pipeline.identify.Identification` from the blind mode.

    ``cat_index`` indexes ``catalog`` (the field's catalogue subset, brightest
    first) and ``places`` (its observed places at the plate epoch).
    """

    catalog: object = None
    places: object = None
    log_odds: float = 0.0
    false_alarm: float = 1.0
    n_detections: int = 0
    axis_ra_deg: float = float("nan")
    axis_dec_deg: float = float("nan")
    search: dict = field(default_factory=dict)
    seconds: float = 0.0

    def to_dict(self) -> dict:
        d = super().to_dict()
        d.update({"log_odds": self.log_odds, "false_alarm_probability": self.false_alarm,
                  "n_detections": self.n_detections,
                  "n_unmatched": int(self.n_detections - len(self.det_index)),
                  "axis_icrs_deg": {"ra": self.axis_ra_deg, "dec": self.axis_dec_deg},
                  "search": self.search, "seconds": round(self.seconds, 4)})
        return d


def camera_fov_range_deg(camera) -> tuple[float, float]:
    """Field sizes an index for a camera should cover: its plate side's angle / 1.5 to * 1.5, whole degrees
    (a camera constant or plate size known to 10% stays inside)."""
    side = 2.0 * math.degrees(math.atan(max(camera.plate_size_mm) / 2.0 / camera.c_mm))
    return float(max(1, math.floor(side / 1.5))), float(math.ceil(side * 1.5))


def _observed_axis(rot, parity, epoch_utc, site, weather):
    """Observed azimuth, altitude and swing (rad) of the camera frame of an ICRS rotation."""
    w = rot[:, 2]
    # a point towards +x of the plate (u' direction), 1 degree off the axis
    off = w + 0.0175 * rot[:, 0]
    ra, dec = np.degrees(np.arctan2([w[1], off[1]], [w[0], off[0]])) % 360, \
        np.degrees(np.arcsin(np.clip([w[2], off[2] / np.linalg.norm(off)], -1, 1)))
    az, alt = places.icrs_to_observed(ra, dec, epoch_utc, site, weather)
    e = places.enu_vectors(az, alt)
    az0, alt0 = math.radians(az[0]), math.radians(alt[0])
    xi, eta = model.ideal_coordinates(e[1:], az0, alt0, 0.0, 1.0)
    return az0, alt0, math.atan2(eta[0], xi[0]) % (2 * math.pi), float(ra[0]), float(dec[0])


def refine_observed(det_xy, e_obs, params, parity, R_cm, *, tol_mm, n_rounds=4):
    """Match in plate mm with the camera model, fitting orientation, c and a cubic distortion, shrinking the
    tolerance: (det_index, cat_index, params, tolerance_mm, history)."""
    history = []
    tol = tol_mm
    i = j = np.zeros(0, int)
    for it in range(n_rounds):
        xs, ys = model.project(params, e_obs, parity, R_cm)
        i, j = mutual_matches(det_xy, np.c_[xs, ys], tol)
        if len(i) < 8:
            raise IdentificationError(f"only {len(i)} stars matched at {tol:.3f} mm after the blind solution")
        obs = adjust.Observations(det_xy[i, 0], det_xy[i, 1], np.ones(len(i)), np.ones(len(i)), e_obs[j])
        degree = 1 if it == 0 else 3
        p0 = np.r_[params[:6], params[6:7] if degree == 3 and len(params) > 6 else np.zeros((degree - 1) // 2)]
        fit = adjust.fit_plate(obs, p0, parity, R_cm, robust=False)
        params = fit.params
        v = np.hypot(fit.vx_um, fit.vy_um) / 1000.0
        rms = float(1.4826 * np.median(v)) if len(v) else 0.0
        history.append({"iteration": it, "tolerance_mm": round(tol, 4), "n_pairs": int(len(i)),
                        "rms_um": round(rms * 1000.0, 3)})
        tol = float(np.clip(6.0 * rms, 0.03, tol))
    xs, ys = model.project(params, e_obs, parity, R_cm)
    i, j = mutual_matches(det_xy, np.c_[xs, ys], tol)
    return i, j, params, tol, history


def identify_blind(det_xy_mm, det_flux, *, catalog, cone_index, epoch_utc, site, weather, camera,
                   index: AsterismIndex | None = None, emulsion: Emulsion = BLUE, mag_limit=None,
                   alpha: float = 1e-9, fov_range_deg=None, depths=None) -> BlindIdentification:
    """Identify a plate with no approximate axis.

    Parameters
    ----------
    det_xy_mm : (N, 2) measured plate coordinates, mm (artefacts removed).
    det_flux : (N,) brightness, larger brighter; None: the list order is the brightness order.
    catalog : catalogs.catalog.Catalog (the whole catalogue).
    cone_index : catalogs.query.ConeIndex of ``catalog``.
    epoch_utc : astropy Time of the plate.
    site : pipeline.places.Site;  weather : pipeline.places.Weather.
    camera : pipeline.config.Camera (``c_mm``, ``plate_size_mm``, ``R_cm``; ``mag_limit``, if set, is the
        depth tried first).
    index : one asterism index to use; default the ladder of :func:`depth_ladder`: an index per depth
        (:func:`open_index`, built and cached on first use), tried until one passes the whole-field test.
    fov_range_deg : (min, max) field sizes (plate side, degrees) of that index; default
        :func:`camera_fov_range_deg` of the camera.
    emulsion : colour transformation for the magnitude cut.
    mag_limit : emulsion magnitude tried first (a hint); default ``camera.mag_limit``; None: the ladder alone.
    alpha : accepted bound on the probability that the solution is wrong.
    depths : the index depths (emulsion magnitude) to try, in order, instead of :func:`depth_ladder`.

    Returns
    -------
    BlindIdentification
        ``det_index`` into the detections, ``cat_index`` into ``.catalog`` (the field's stars, also
        ``.places``, their observed places), ``params`` (azimuth, altitude, swing rad, c, x0, y0 mm),
        ``parity``, ``log_odds``, ``false_alarm``.

    Raises
    ------
    IdentificationError
        No hypothesis passed the test (noise, a field absent from the catalogue, too few stars).
    """
    t0 = time.perf_counter()
    xy = np.asarray(det_xy_mm, float)
    if len(xy) < 8:
        raise IdentificationError(f"only {len(xy)} star images: too few to identify blind")
    half = np.asarray(camera.plate_size_mm, float) / 2.0
    hint = camera.mag_limit if mag_limit is None else mag_limit
    field_deg2 = 4.0 * math.degrees(math.atan(half[0] / camera.c_mm)) * math.degrees(math.atan(half[1] / camera.c_mm))
    if index is not None:
        depths = [float(index.meta["mag_limit"])]
    else:
        fov_range_deg = fov_range_deg or camera_fov_range_deg(camera)
        depths = [float(d) for d in depths] if depths else depth_ladder(catalog, emulsion, field_deg2, hint)
    tried = []
    # each rung's false-alarm bound is alpha / (number of rungs): alpha holds for the whole ladder
    for depth in depths:
        if len(depths) > 1 or index is None:
            index = open_index(catalog, mag_limit=depth, fov_min_deg=fov_range_deg[0],
                               fov_max_deg=fov_range_deg[1], emulsion=emulsion)
        sol, stats = solve_icrs(xy, det_flux, index, c_mm=camera.c_mm, half_plate_mm=half,
                                alpha=alpha / len(depths))
        tried.append({"depth_mag": depth, "hypotheses_tested": stats["hypotheses_tested"],
                      "quads_looked_up": stats["quads_looked_up"], "passed": sol is not None})
        if sol is not None:
            break
    if sol is None:
        raise IdentificationError(f"no blind solution passed the test at index depths "
                                  f"{', '.join(f'{d:g}' for d in depths)} mag "
                                  f"({sum(t['hypotheses_tested'] for t in tried)} hypotheses)")
    stats["depth_mag"] = depth
    stats["depths_tried"] = tried
    # the hand-over matches the field to the depth that holds ~1.5 stars per detection (never shallower
    # than the depth that matched): as many pairs as the image can give
    mag_limit = max(depth, min(LADDER_RANGE_MAG[1], depth_for_count(catalog, emulsion, field_deg2, 1.5 * len(xy))))
    stats["handover_depth_mag"] = round(mag_limit, 2)
    az0, alt0, swing, ra0, dec0 = _observed_axis(sol.rotation, sol.parity, epoch_utc, site, weather)
    radius = math.degrees(math.atan(float(np.hypot(*half)) / sol.c_mm)) + 1.0
    bright = float(np.nanmin(emulsion.colour_coeff * np.nan_to_num(catalog.bv, nan=emulsion.bv_default))) \
        + emulsion.zero_mag
    rows = cone_index.indices(ra0, dec0, radius, mag_max=mag_limit - min(bright, 0.0) + 1e-9)
    m = emulsion_magnitude(catalog.mag[rows], catalog.bv[rows], emulsion)
    rows = rows[m <= mag_limit]
    rows = rows[np.argsort(emulsion_magnitude(catalog.mag[rows], catalog.bv[rows], emulsion), kind="stable")]
    sub = catalog.subset(rows)
    obs_places = places.observed_places(sub, epoch_utc, site, weather)
    keep = obs_places.alt_deg >= MIN_ALTITUDE_DEG
    sub, obs_places = sub.subset(keep), obs_places.subset(keep)
    if len(sub) < 8:
        raise IdentificationError(f"blind solution at RA {ra0:.2f}, Dec {dec0:.2f} deg has only {len(sub)} "
                                  f"catalogue stars above {MIN_ALTITUDE_DEG} deg altitude")
    params = model.pack(az0, alt0, swing, sol.c_mm, 0.0, 0.0)
    i, j, params, tol, history = refine_observed(xy, obs_places.enu, params, sol.parity, camera.R_cm,
                                                 tol_mm=max(sol.tolerance_mm, 0.05))
    xs, ys = model.project(params, obs_places.enu, sol.parity, camera.R_cm)
    n_cand = int(((np.abs(xs) < half[0]) & (np.abs(ys) < half[1])).sum())
    chance = len(xy) * n_cand * math.pi * tol**2 / (4 * half[0] * half[1])
    stats.update({"verified_detections": sol.n_verified, "verified_predicted": sol.n_predicted,
                  "verified_matches": sol.k, "verify_tolerance_mm": sol.tolerance_mm,
                  "chance_match_probability": sol.chance_p, "index": index.meta.get("path", "")})
    return BlindIdentification(
        det_index=i, cat_index=j, parity=sol.parity, params=params[:6].copy(), method="blind",
        n_candidates=n_cand, votes=sol.k, votes_second=0, tolerance_mm=tol, history=history,
        chance_pairs=float(chance), catalog=sub, places=obs_places, log_odds=sol.log_odds,
        false_alarm=sol.false_alarm, n_detections=int(len(xy)), axis_ra_deg=ra0, axis_dec_deg=dec0,
        search=stats, seconds=time.perf_counter() - t0)
