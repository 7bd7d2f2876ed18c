"""The exposed area of a scan: the format, apart from an unexposed margin, the plate's edge or its holder.

A scan often shows more than the exposed format: a margin of unexposed
emulsion around it (clear base + fog on a negative), the plate's own edge,
the holder, or a strip the scanner filled. None of it holds stars, yet its
step against the sky misleads the sky mesh (boxes that straddle it) and the
matched filter (a step is a half-plane of signal), and its different noise
makes peaks of its own: on a 2 mm margin these were most of a plate's
spurious detections.

The boundary is found from the data, not assumed: the scan is cut into
blocks of :func:`block_px` pixels, each summarised by the quartiles of a
sub-lattice of its pixels (every other row and column). Two neighbouring
blocks, or two blocks one apart, are split by an *edge* when their medians
differ by more than :data:`STEP_SIGMA` standard errors of the difference
(each median's error ``1.25 sigma / sqrt(n)``, ``sigma`` from the block's
interquartile range; the block between two blocks one apart is part of the
edge: one that straddles it has a wide spread, which hides its own steps). A
smooth sky, a vignetted corner or a fog gradient changes by far less from
one block to the next; a star, a hair or dust shifts a block's median little
(they cover few of its pixels), and a saturated disc large enough to do so
is enclosed by the sky and filled back in. The exposed area is the
scan less the regions that reach the scan's border and are cut off from
the rest by edges, with a step in level against the exposed blocks next
to them (:func:`outside_blocks`).
The blocks of a step are left out on both sides of it, so the boundary found
lies within about a block inside the true edge.

Without a margin every block is edge-free or enclosed, and the whole scan
is the exposed area (the border margin of :mod:`.table` still applies).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

STEP_SIGMA = 8.0       # a block-to-block step beyond this many sigma of the medians' difference is an edge
MIN_OUTSIDE_FRACTION = 0.002   # smaller non-exposed areas (a few blocks at a corner) are kept exposed


def block_px(shape):
    """Side of the footprint's blocks: 8 px up to 12,000 px, 16 px up to 24,000 px, then 32 (map <= ~1500^2).

    The boundary is found to about a block; 8 px are 16 samples per block,
    ample for a margin's step of many grain sigma.
    """
    return 8 if max(shape) <= 12000 else (16 if max(shape) <= 24000 else 32)


@dataclass
class Footprint:
    """The exposed area on a grid of ``block`` x ``block`` pixel blocks.

    Attributes
    ----------
    exposed : ndarray of bool, shape (ceil(NAXIS2 / block), ceil(NAXIS1 / block))
        True for blocks of the exposed format.
    block : int
        Block side, pixels.
    distance_px : ndarray of float32
        Distance of each block centre from the nearest non-exposed block, pixels (inf without one).
    """

    exposed: np.ndarray
    block: int
    distance_px: np.ndarray

    @property
    def whole(self):
        """True when the whole scan is exposed (no margin, edge or holder found)."""
        return bool(self.exposed.all())

    def outside_fraction(self):
        """Fraction of the scan's blocks outside the exposed area."""
        return float(1.0 - self.exposed.mean())

    def distance_at(self, row, col):
        """Distance (pixels) of pixel positions from the non-exposed area; <= 0 outside it."""
        i = np.clip((np.asarray(row, float) // self.block).astype(int), 0, self.exposed.shape[0] - 1)
        j = np.clip((np.asarray(col, float) // self.block).astype(int), 0, self.exposed.shape[1] - 1)
        d = self.distance_px[i, j].astype(np.float64)
        return np.where(self.exposed[i, j], d, 0.0)

    def box_outside_fraction(self, row_starts, box_rows, col_starts, box_cols):
        """Fraction of each background box (of the mesh geometry) that lies outside the exposed area."""
        out = np.zeros((len(row_starts), len(col_starts)))
        if self.whole:
            return out
        outside = ~self.exposed
        b = self.block
        for a, (r0, nr) in enumerate(zip(row_starts, np.broadcast_to(box_rows, len(row_starts)))):
            i0, i1 = int(r0) // b, max(int(r0) // b + 1, -(-(int(r0) + int(nr)) // b))
            for c, (c0, nc) in enumerate(zip(col_starts, np.broadcast_to(box_cols, len(col_starts)))):
                j0, j1 = int(c0) // b, max(int(c0) // b + 1, -(-(int(c0) + int(nc)) // b))
                out[a, c] = outside[i0:i1, j0:j1].mean()
        return out


def block_quartiles(raw, block, map_fn=map):
    """Quartiles (q25, q50, q75) of every block of a scan, from every other row and column of it.

    Read strip by strip (``block`` rows), so a memory map is never copied
    whole; the strips may run on a thread pool through ``map_fn``.
    """
    n_rows, n_cols = raw.shape
    nb_r, nb_c = -(-n_rows // block), -(-n_cols // block)
    step = 2 if block >= 8 else 1

    def strip(i):
        r0 = i * block
        a = np.asarray(raw[r0:min(r0 + block, n_rows):step, ::step], dtype=np.float32)
        nr, nc = a.shape
        per = -(-block // step)
        pad_c = nb_c * per - nc
        if pad_c:
            a = np.concatenate([a, np.repeat(a[:, -1:], pad_c, axis=1)], axis=1)
        a = a.reshape(nr, nb_c, per).transpose(1, 0, 2).reshape(nb_c, -1)
        return np.percentile(a, (25, 50, 75), axis=1)

    q = np.stack(list(map_fn(strip, range(nb_r))), axis=1)      # (3, nb_r, nb_c)
    return q, (-(-block // step)) ** 2 if block >= 8 else block * block


def outside_blocks(q50, err2, edge, step_sigma=STEP_SIGMA):
    """Blocks beyond the exposed area: regions reaching the scan's border, cut off from the rest by an edge.

    The flood runs from the border, not from the centre: a plate crowded
    with large images has steps around every one of them, which split the
    sky into pockets, but none of them opens a way into a margin. The edge
    is thickened by a block first (a star on it widens its blocks' spread
    and can hide the step over a block or two). A region so found is an
    outside only if its level differs from the exposed blocks next to it by
    a step (``step_sigma`` errors of the difference): a border pocket of
    sky between bright stars, or the whole sky of a scan without a margin,
    does not. The edge's own blocks (which straddle the step) and the first
    block inside go with the outside.
    """
    thick = ndimage.binary_dilation(edge, structure=np.ones((3, 3), dtype=bool))
    lab, n = ndimage.label(~thick)
    out = np.zeros(q50.shape, dtype=bool)
    if n == 0:
        return out
    border = np.unique(np.concatenate([lab[0], lab[-1], lab[:, 0], lab[:, -1]]))
    border = border[border > 0]
    ci, cj = q50.shape[0] // 2, q50.shape[1] // 2
    centre = lab[ci, cj]
    # The sky's blocks: every edge-free block (crowded plates split it into pockets).
    inner = ~thick
    for k in border:
        if k == centre:
            continue
        reg = lab == k
        near_in = ndimage.binary_dilation(reg, iterations=8) & inner & ~reg
        near_reg = ndimage.binary_dilation(near_in, iterations=8) & reg
        if not near_in.any() or not near_reg.any():
            continue
        diff = abs(float(np.median(q50[near_reg])) - float(np.median(q50[near_in])))
        err = np.sqrt(float(np.median(err2[near_reg])) + float(np.median(err2[near_in])))
        if diff > step_sigma * err:
            out |= reg
    if out.any():
        # The thickened band between an outside and the exposed area: its
        # edge blocks and one block beyond them.
        band = ndimage.binary_dilation(out, iterations=3) & ~out
        out |= band & (edge | ndimage.binary_dilation(edge & band))
        out |= ndimage.binary_dilation(out) & thick & ~inner
    return out


def find_footprint(raw, map_fn=map, step_sigma=STEP_SIGMA):
    """The exposed area of a scan (:class:`Footprint`), from the steps between its blocks' medians."""
    block = block_px(raw.shape)
    (q25, q50, q75), n_per = block_quartiles(raw, block, map_fn)
    sig = np.maximum((q75 - q25) / 1.349, 0.0)
    # A block of identical values (a filled strip, an 8-bit margin) has no
    # measured noise; the quantisation step (1/sqrt(12)) bounds it from below.
    sig = np.maximum(sig, 0.29 if np.dtype(raw.dtype).kind in "ui" else 1e-12 * np.abs(q50).max())
    err2 = (1.25 * sig) ** 2 / n_per
    edge = np.zeros(q50.shape, dtype=bool)
    # Steps between neighbours and between blocks two apart: a block that
    # straddles the edge has a wide spread and so a large error, which would
    # hide both of its steps; the blocks either side of it show the step.
    for axis in (0, 1):
        m = q50.shape[axis]
        for lag in (1, 2):
            if m <= lag:
                continue
            a, b = np.take(q50, range(0, m - lag), axis=axis), np.take(q50, range(lag, m), axis=axis)
            ea, eb = np.take(err2, range(0, m - lag), axis=axis), np.take(err2, range(lag, m), axis=axis)
            step = np.abs(b - a) > step_sigma * np.sqrt(ea + eb)
            for k in range(lag + 1):
                sl = [slice(None)] * 2
                sl[axis] = slice(k, m - lag + k)
                edge[tuple(sl)] |= step
    exposed = ~outside_blocks(q50, err2, edge, step_sigma)
    if (~exposed).mean() < MIN_OUTSIDE_FRACTION:
        exposed[:] = True
    if exposed.all():
        dist = np.full(q50.shape, np.inf, dtype=np.float32)
    else:
        dist = (ndimage.distance_transform_edt(exposed) * block).astype(np.float32)
    return Footprint(exposed=exposed, block=block, distance_px=dist)
