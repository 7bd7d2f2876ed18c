"""Background and noise maps of a scan: a mesh of boxes, clipped statistics, smooth interpolation.

The method is the one of SExtractor/sep: the image is cut into boxes of
``box_px`` pixels, each box gets a sigma-clipped mode estimate of the sky and a
robust standard deviation, the mesh is cleaned of boxes swamped by bright
stars or halos (those are replaced by their neighbours and a median filter
over the mesh), and the full-resolution map is a separable cubic
interpolation of the mesh. The map is evaluated strip by strip
(:meth:`BackgroundMesh.evaluate`) so that later tiled processing can ask for
any window without ever holding a full float64 copy.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from pipeline.detect.clipstats import clipped_stats


@dataclass
class BackgroundMesh:
    """Sky level and noise on a coarse mesh, with interpolation to pixels.

    Attributes
    ----------
    row_centres, col_centres : ndarray
        Pixel coordinates of the box centres (float, zero-based).
    level, rms : ndarray, shape (n_rows, n_cols)
        Sky level and per-pixel noise std of each box, in image units.
    shape : tuple of int
        Shape of the image the mesh describes.
    n_bad : int
        Boxes rejected (swamped by sources) and filled from their neighbours.
    """

    row_centres: np.ndarray
    col_centres: np.ndarray
    level: np.ndarray
    rms: np.ndarray
    shape: tuple
    n_bad: int = 0

    def evaluate(self, rows=None, cols=None, which="level"):
        """The interpolated map on a window of the image, float32.

        Parameters
        ----------
        rows, cols : slice, optional
            Window of the image (default: all of it). Steps must be 1.
        which : {"level", "rms"}
            Which map.

        Returns
        -------
        ndarray, float32, shape (len(rows), len(cols))
        """
        rows = slice(None) if rows is None else rows
        cols = slice(None) if cols is None else cols
        r = np.arange(self.shape[0])[rows]
        c = np.arange(self.shape[1])[cols]
        mesh = self._padded(which)
        wr, ir = _cubic_weights(self.row_centres, r)
        wc, ic = _cubic_weights(self.col_centres, c)
        if r.size == 0 or c.size == 0:
            return np.zeros((r.size, c.size), dtype=np.float32)
        # Only the mesh rows this window touches: columns first on them, then
        # rows segment by segment (rows between the same two knots share
        # their 4 source rows), with no gather and no BLAS threads.
        k0, k1 = int(ir.min()), int(ir.max()) + 1
        tmp = np.einsum("ck,rck->rc", wc, mesh[k0:k1][:, ic]).astype(np.float32)   # (k1-k0, len(c))
        wr = wr.astype(np.float32)
        out = np.empty((r.size, c.size), dtype=np.float32)
        base = ir[:, 0]
        cuts = np.flatnonzero(np.diff(base)) + 1
        for a, b in zip(np.r_[0, cuts], np.r_[cuts, r.size]):
            blk = out[a:b]
            j = int(base[a]) - k0
            np.multiply(wr[a:b, 0:1], tmp[j], out=blk)
            for k in range(1, 4):
                blk += wr[a:b, k:k + 1] * tmp[j + k]
        return out

    def value_at(self, row, col, which="level"):
        """Interpolated map at scattered (fractional) pixel positions, float64."""
        row = np.asarray(row, dtype=float)
        col = np.asarray(col, dtype=float)
        mesh = self._padded(which)
        wr, ir = _cubic_weights(self.row_centres, row.ravel())
        wc, ic = _cubic_weights(self.col_centres, col.ravel())
        vals = mesh[ir[:, :, None], ic[:, None, :]]                 # (n, 4, 4)
        out = np.einsum("nk,nl,nkl->n", wr, wc, vals)
        return out.reshape(row.shape)

    def _padded(self, which):
        m = self.level if which == "level" else self.rms
        p = _pad_linear(m)
        if which == "rms":
            # Noise extrapolates to no less than half its edge value.
            p = np.maximum(p, 0.5 * np.min(m))
        return p

    @property
    def global_rms(self):
        """Median of the noise mesh, image units."""
        return float(np.median(self.rms))


def _cubic_weights(knots, x):
    """Catmull-Rom (Keys, a = -1/2) weights of 4 neighbouring knots at points x.

    Knots are the (increasing, roughly evenly spaced) box centres. Indices
    run from -1 to n: the caller's mesh is padded with one linearly
    extrapolated ghost knot at each end (:func:`_pad_linear`), so a fog
    gradient continues to the scan border instead of flattening over the last
    half box. Returns weights (n_x, 4) and indices into the padded mesh (n_x, 4).
    """
    knots = np.asarray(knots, dtype=float)
    n = knots.size
    x = np.asarray(x, dtype=float)
    if n == 1:
        # One knot: a constant (the padded mesh holds it 4 times).
        w = np.zeros((x.size, 4))
        w[:, 1] = 1.0
        return w, np.broadcast_to(np.arange(4), (x.size, 4)).copy()
    # Fractional knot index, extended linearly by the end spacings.
    t = np.interp(x, knots, np.arange(n, dtype=float))
    lo, hi = x < knots[0], x > knots[-1]
    t[lo] = (x[lo] - knots[0]) / (knots[1] - knots[0])
    t[hi] = n - 1 + (x[hi] - knots[-1]) / (knots[-1] - knots[-2])
    t = np.clip(t, -1.0, float(n))
    # Beyond the end knots the end segment's cubic is continued (u < 0 or
    # u > 1); it reproduces a linear trend exactly.
    i1 = np.clip(np.floor(t).astype(np.intp), 0, n - 2)
    u = t - i1
    u2, u3 = u * u, u * u * u
    w = np.stack([
        -0.5 * u3 + u2 - 0.5 * u,
        1.5 * u3 - 2.5 * u2 + 1.0,
        -1.5 * u3 + 2.0 * u2 + 0.5 * u,
        0.5 * u3 - 0.5 * u2,
    ], axis=1)
    # Indices into the padded mesh (ghost knot at 0 and n + 1).
    idx = i1[:, None] + np.arange(0, 4)[None, :]
    return w, idx


def _pad_linear(mesh):
    """Pad a 2-D mesh by one linearly extrapolated knot on every side (a single knot: 4 copies)."""
    m = np.asarray(mesh, dtype=np.float64)
    if m.shape[0] > 1:
        m = np.concatenate([2 * m[:1] - m[1:2], m, 2 * m[-1:] - m[-2:-1]], axis=0)
    else:
        m = np.concatenate([m, m, m, m], axis=0)
    if m.shape[1] > 1:
        m = np.concatenate([2 * m[:, :1] - m[:, 1:2], m, 2 * m[:, -1:] - m[:, -2:-1]], axis=1)
    else:
        m = np.concatenate([m, m, m, m], axis=1)
    return m


def _median_filter_mesh(mesh, size):
    """Median filter of a mesh whose border is continued linearly.

    Padding by repetition would bias a gradient at the border by a box;
    the odd (linear) continuation keeps a plane exactly.
    """
    pad = size // 2
    m = np.asarray(mesh, dtype=np.float64)
    for _ in range(pad):
        m = _pad_linear(m)
    return ndimage.median_filter(m, size=size, mode="nearest")[pad:m.shape[0] - pad, pad:m.shape[1] - pad]


def _box_starts(length, box):
    """Start indices of boxes of size ``box`` covering ``length`` evenly (slight overlaps)."""
    if length <= box:
        return np.array([0]), length
    n = int(np.ceil(length / box))
    return np.round(np.linspace(0, length - box, n)).astype(np.intp), box


@dataclass
class Survey:
    """What one sampled pass over a scan tells: box statistics, tails and extremes.

    Attributes
    ----------
    geometry : tuple
        ``(row_starts, box_rows, col_starts, box_cols)`` of the boxes.
    raw : tuple of ndarray
        ``(mode, sigma, kept, skew)`` per box (shape (n_box_rows, n_box_cols))
        of the raw pixels (:func:`clipped_stats`).
    transformed : tuple of ndarray or None
        The same of the transformed pixels, when a transform was given.
    n_bright, n_dark : int
        Sampled pixels beyond +-``k_sigma`` box noise from their box's sky.
    vmax, n_max, vmin, n_min : float, int, float, int
        Extreme sampled values and how many samples share them.
    n_samples : int
    """

    geometry: tuple
    raw: tuple
    transformed: tuple | None
    n_bright: int
    n_dark: int
    vmax: float
    n_max: int
    vmin: float
    n_min: int
    n_samples: int


def survey(image, box_px=64, max_samples=1024, transform=None, k_sigma=5.0, chunk_samples=1 << 20,
           map_fn=None):
    """Sample every box of a scan once (a regular sub-lattice), box row by box row.

    One pass gives the sky statistics of the raw pixels, the polarity tails,
    the extremes (a clip level) and, through ``transform`` (a monotonic map
    of sorted samples to sorted working values, e.g. to density), the sky
    statistics on the working scale, without a second read of the image and
    with memory bounded by ``chunk_samples``.

    Parameters
    ----------
    image : array-like, shape (n_rows, n_cols)
        The scan (an ndarray or memory map; only the sampled pixels are read).
    box_px : int
        Box size, pixels.
    max_samples : int
        Pixels sampled per box.
    transform : callable, optional
        ``transform(sorted_samples) -> sorted float32 samples`` on the
        working scale (rows sorted ascending on output).
    k_sigma : float
        Tail limit for the polarity counts, box-noise sigma.
    chunk_samples : int
        Samples gathered at once.
    map_fn : callable, optional
        ``map``-like function over the chunks (e.g. a thread pool's ``map``;
        sorting and the clipping passes release the GIL).

    Returns
    -------
    Survey
    """
    n_rows, n_cols = image.shape
    rs, bh = _box_starts(n_rows, box_px)
    cs, bw = _box_starts(n_cols, box_px)
    step = max(1, int(np.ceil(np.sqrt(bh * bw / max_samples))))
    dr = np.arange(0, bh, step)
    dc = np.arange(0, bw, step)
    ci = (cs[:, None] + dc[None, :]).ravel()                        # (nbx * nc,)
    per_row = cs.size * dr.size * dc.size
    rows_per_chunk = max(1, int(chunk_samples // per_row))

    def one(i0):
        i1 = min(i0 + rows_per_chunk, rs.size)
        # Strided row slices of each box row (contiguous reads), then the
        # sampled columns: far cheaper than one 2-D fancy gather.
        sub = np.empty((i1 - i0, dr.size, ci.size), dtype=np.float32)
        for k, i in enumerate(range(i0, i1)):
            rows = np.asarray(image[rs[i]:rs[i] + dr[-1] + 1:step])
            sub[k] = rows[:, ci]
        # (nby, nr, nbx, nc) -> one row per box.
        sub = sub.reshape(i1 - i0, dr.size, cs.size, dc.size).transpose(0, 2, 1, 3)
        sub = sub.reshape((i1 - i0) * cs.size, dr.size * dc.size)
        if not np.isfinite(sub).all():
            med = np.nanmedian(np.where(np.isfinite(sub), sub, np.nan), axis=1)
            sub = np.where(np.isfinite(sub), sub, np.nan_to_num(med, nan=0.0)[:, None])
        sub.sort(axis=1)
        st = clipped_stats(sub, presorted=True)
        mode, sig = st[0][:, None], st[1][:, None]
        n_hi = int(np.count_nonzero(sub > mode + k_sigma * sig))
        n_lo = int(np.count_nonzero(sub < mode - k_sigma * sig))
        hi, lo = float(sub[:, -1].max()), float(sub[:, 0].min())
        ext = (hi, int(np.count_nonzero(sub == hi)), lo, int(np.count_nonzero(sub == lo)))
        tr = clipped_stats(transform(sub), presorted=True) if transform is not None else None
        return st, tr, n_hi, n_lo, ext

    parts = list((map_fn or map)(one, range(0, rs.size, rows_per_chunk)))
    raw_stats = [q[0] for q in parts]
    tr_stats = [q[1] for q in parts]
    n_hi = sum(q[2] for q in parts)
    n_lo = sum(q[3] for q in parts)
    vmax = max(q[4][0] for q in parts)
    n_max = sum(q[4][1] for q in parts if q[4][0] == vmax)
    vmin = min(q[4][2] for q in parts)
    n_min = sum(q[4][3] for q in parts if q[4][2] == vmin)

    def stack(parts):
        return tuple(np.concatenate([p[k] for p in parts]).reshape(rs.size, cs.size) for k in range(4))

    return Survey(geometry=(rs, bh, cs, bw), raw=stack(raw_stats),
                  transformed=stack(tr_stats) if transform is not None else None,
                  n_bright=n_hi, n_dark=n_lo, vmax=vmax, n_max=n_max, vmin=vmin, n_min=n_min,
                  n_samples=rs.size * per_row)


TREND_BOXES = 7      # the noise trend is a median over this many boxes square


def local_noise_trend(sig, kept=None, size=TREND_BOXES):
    """The typical noise around each box: a median over ``size`` x ``size`` boxes of the good ones.

    Boxes mostly clipped away (``kept < 0.5``) and non-finite values are
    left out of the medians; where a window holds no good box, the plate
    median of the good boxes. A halo (a few boxes) does not move this median;
    a smooth trend (vignetting, fog) over more than ``size / 2`` boxes is
    followed. For a mesh smaller than the window, the plate median.
    """
    sig = np.asarray(sig, dtype=np.float64)
    good = np.isfinite(sig) & (sig > 0)
    if kept is not None:
        good &= np.asarray(kept) >= 0.5
    if not good.any():
        return np.full(sig.shape, np.nan)
    glob = float(np.median(sig[good]))
    if min(sig.shape) < size:
        return np.full(sig.shape, glob)
    # nan-aware median filter: bad boxes as NaN, windows of NaN only -> global.
    pad = size // 2
    m = np.pad(np.where(good, sig, np.nan), pad, mode="edge")
    win = np.lib.stride_tricks.sliding_window_view(m, (size, size))
    with np.errstate(all="ignore"):
        import warnings
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            out = np.nanmedian(win.reshape(*sig.shape, -1), axis=-1)
    return np.where(np.isfinite(out), out, glob)


MAX_NOISE_RATIO = 20.0   # a box noisier than this times the plate's median noise is no sky


def mesh_from_stats(stats, geometry, shape, filter_boxes=3, exclude=None):
    """Clean the box statistics into a :class:`BackgroundMesh`.

    A box is swamped when the clipping threw out much of it or its noise is
    far above the typical one (a halo, a saturated core, the plate edge), or
    blank when its noise is far below (an unscanned strip); it takes its
    nearest good neighbour's values. Boxes that sources contaminate
    (many pixels clipped, or a skewed remainder) take the median of their
    neighbours (the mesh continued linearly at its border); clean boxes keep
    their own values so that a curved fog is not flattened.

    Parameters
    ----------
    stats : tuple of ndarray
        ``(mode, sigma, kept, skew)`` per box.
    geometry : tuple
        ``(row_starts, box_rows, col_starts, box_cols)``.
    shape : tuple of int
        Image shape.
    filter_boxes : int
        Median filter size over the mesh; 1 for none.
    exclude : ndarray of bool, optional
        Boxes that reach beyond the exposed area (:mod:`.footprint`): their
        statistics mix the sky with a margin or the plate's edge, so they take
        their nearest exposed neighbour's values.
    """
    mode, sig, kept, skew = (np.array(v, dtype=np.float64) for v in stats)
    rs, bh, cs, bw = geometry
    # The typical noise around each box, not over the plate: grain noise
    # follows the density, so a vignetted corner (thinner sky) or a fog
    # gradient changes it smoothly by several times, while a halo or a
    # saturated core raises it in a few boxes only. Against the plate median,
    # a corner whose noise is 3x the centre's took its neighbours' lower
    # noise (spurious detections there).
    use = exclude is not None and not exclude.all()
    typ_sig = local_noise_trend(sig, np.where(exclude, 0.0, kept) if use else kept)
    # Far below the typical noise: a blank (unscanned, filled) region.
    bad = (kept < 0.5) | (sig > 3.0 * typ_sig) | (sig < 0.2 * typ_sig) | ~np.isfinite(mode)
    # Where large saturated discs crowd (an old plate's bright stars, their
    # tops at a few counts of an 8-bit scan: a density noise of ~1), the
    # local trend is itself theirs; no sky is noisier than MAX_NOISE_RATIO
    # times the plate's typical noise (vignetted corners reach ~9).
    good_sig = sig[np.isfinite(sig) & (kept >= 0.5)]
    if good_sig.size:
        bad |= sig > MAX_NOISE_RATIO * float(np.median(good_sig))
    if use:
        bad |= exclude
    n_bad = int(bad.sum())
    if bad.any() and not bad.all():
        _, (ii, jj) = ndimage.distance_transform_edt(bad, return_indices=True)
        mode = mode[ii, jj]
        sig = sig[ii, jj]
    if filter_boxes > 1 and min(mode.shape) > 1:
        med_mode = _median_filter_mesh(mode, filter_boxes)
        med_sig = _median_filter_mesh(sig, filter_boxes)
        dirty = (kept < 0.9) | (np.abs(skew) > 0.3)
        mode = np.where(dirty, med_mode, mode)
        sig = np.where(dirty, med_sig, sig)
        n_bad += int((dirty & ~bad).sum())
    return BackgroundMesh(row_centres=rs + (bh - 1) / 2.0, col_centres=cs + (bw - 1) / 2.0,
                          level=mode, rms=sig, shape=tuple(shape), n_bad=n_bad)


def estimate_background(image, box_px=64, filter_boxes=3, max_samples=1024):
    """Background and noise mesh of a 2-D image.

    Parameters
    ----------
    image : ndarray, shape (n_rows, n_cols)
        The scan (any real dtype); only a sample of pixels is read.
    box_px : int
        Box size in pixels; larger than a star image, smaller than the scale
        of fog and vignetting.
    filter_boxes : int
        Size of the median filter over the mesh (boxes) that replaces boxes
        standing out from their neighbours; 1 for none.
    max_samples : int
        Pixels sampled per box (on a regular sub-lattice); the statistics of
        ~1000 sky pixels are ample and keep the cost independent of box size.

    Returns
    -------
    BackgroundMesh
    """
    sv = survey(image, box_px=box_px, max_samples=max_samples)
    return mesh_from_stats(sv.raw, sv.geometry, image.shape, filter_boxes)


def subtract_background(image, mesh, out=None, strip_rows=512):
    """``image - level`` as float32, strip by strip (``out`` may be ``image`` itself)."""
    n_rows = image.shape[0]
    if out is None:
        out = np.empty(image.shape, dtype=np.float32)
    for r0 in range(0, n_rows, strip_rows):
        sl = slice(r0, min(r0 + strip_rows, n_rows))
        np.subtract(image[sl], mesh.evaluate(rows=sl), out=out[sl], dtype=np.float32,
                    casting="unsafe")
    return out
