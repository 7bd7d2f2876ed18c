"""Large images (saturated discs of bright stars on old plates) as one source each, centred on their edge.

The brightest stars of a photographic plate are flat-topped discs tens of
pixels across, their size growing with brightness (the halo of the
emulsion), their top clipped or at the scanner's floor, where the only
noise is the scanner's, as large in density as the bumps it makes. A peak
finder splits such a top into bumps and a Gaussian fit pulls towards one of
them; the kernel FWHM measured on those bumps is then that of the noise.

Here a component whose filtered image is above half its maximum over a
radius of more than :data:`DISC_RADIUS_FWHM` kernel FWHM is a *disc*:

* **one source**: in its component a peak is a source of its own only when
  the filtered image dips, towards the nearest higher peak, by
  :data:`DISC_DIP_FRACTION` of the peak (not 5 %): the bumps of a flat top
  and the fragments of its rim do not dip so (SExtractor's contrast rule
  merges them alike: a bump carries no measurable part of the disc's
  flux), a second disc or a star on the wings does;
* **centre from the edge**: the half-maximum contour, where the profile is
  steepest and the clipped top does not matter, is found along
  :data:`N_RAYS` rays (bilinear samples every 0.25 px, the last crossing of
  the half level going outward from the centre, interpolated) and
  ``r(theta) = R + a cos + b sin + c cos 2 theta + d sin 2 theta`` is
  fitted (elliptical discs allowed), rays beyond 3 robust sigma (a
  neighbour, a hair across the edge) left out; the centre moves by
  ``(a, b)`` and the rays are cast again (five passes);
* **error from the scatter**: the residuals' standard deviation ``s_r``
  gives ``sigma = s_r sqrt(2 / n_eff)`` per coordinate, ``n_eff`` the rays
  that are independent (at most one per :data:`RAY_SPACING_PX` of the
  contour): a measured scatter, which holds whatever the edge's
  irregularity, where the formal error of a Gaussian fit to a clipped disc
  was 10x too small on a real plate; to it is added (in quadrature,
  ``/ sqrt 2`` per coordinate) the shift of the centre of the contour at
  :data:`LEVEL_2` of the top, which shows what moves all rays alike (a
  neighbour's wing, an asymmetric halo) and leaves no scatter.
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage

DISC_RADIUS_FWHM = 1.5   # half-maximum radius of the filtered image beyond this many kernel FWHM: a disc
MIN_DISC_AREA = 20       # and at least this many pixels above half maximum
RIM_FRACTION = 0.25      # sources of a disc's component above this fraction of its maximum are discs
DISC_DIP_FRACTION = 0.5  # in a disc's component a peak is its own source only where the image dips by half
N_RAYS = 72
RAY_SPACING_PX = 2.0     # independent edge samples at most one per this length of the contour
N_PASS = 5
LEVEL_2 = 0.25           # a second contour, at this fraction of the top: its centre's shift joins the error


def disc_components(lab, n, weight, fwhm_px):
    """Which components are discs, and each component's maximum (``weight``: filtered signal above the sky).

    Returns ``(is_disc, vmax)`` indexed by label (0 unused).
    """
    vmax = np.zeros(n + 1)
    np.maximum.at(vmax, lab, weight)
    above = weight > 0.5 * vmax[lab]
    a_half = np.bincount(lab[above], minlength=n + 1).astype(float)
    is_disc = (a_half >= MIN_DISC_AREA) & (np.sqrt(a_half / np.pi) > DISC_RADIUS_FWHM * fwhm_px)
    is_disc[0] = False
    return is_disc, vmax


def _crossings(img, r0, c0, level, r_max, step=0.25):
    """Radius where each ray from (r0, c0) last falls below ``level`` going outward (NaN if none), rays' angles."""
    th = np.linspace(0.0, 2.0 * np.pi, N_RAYS, endpoint=False)
    rad = np.arange(0.0, r_max, step)
    rr = r0 + np.sin(th)[:, None] * rad[None, :]
    cc = c0 + np.cos(th)[:, None] * rad[None, :]
    v = ndimage.map_coordinates(img, [rr.ravel(), cc.ravel()], order=1, mode="nearest").reshape(rr.shape)
    above = v >= level
    # The outermost sample above the level whose next sample is below: the disc's edge (noise inside
    # the disc and bumps beyond it do not matter, a neighbour's light reaching the edge does).
    inside = np.flip(np.maximum.accumulate(np.flip(above, axis=1), axis=1), axis=1)
    k = inside.sum(axis=1) - 1                      # last index still inside
    ok = (k >= 0) & (k < rad.size - 1)
    k = np.clip(k, 0, rad.size - 2)
    i = np.arange(N_RAYS)
    v0, v1 = v[i, k], v[i, k + 1]
    with np.errstate(invalid="ignore", divide="ignore"):
        f = np.clip((v0 - level) / (v0 - v1), 0.0, 1.0)
    r = np.where(ok, rad[k] + f * step, np.nan)
    return r, th


def fit_disc(img, r0, c0, top, r_max, fraction=0.5):
    """Centre (row, col), its errors, mean radius and ellipticity of a disc in a sky-subtracted stamp.

    ``top``: the disc's level above the sky (the half level is ``top / 2``).
    Returns ``(row, col, s_row, s_col, radius, ell, ok)``.
    """
    level = fraction * top
    res = (r0, c0, np.nan, np.nan, np.nan, np.nan, False)
    for _ in range(N_PASS):
        r, th = _crossings(img, r0, c0, level, r_max)
        use = np.isfinite(r)
        if use.sum() < 12:
            return res
        X = np.column_stack([np.ones(N_RAYS), np.cos(th), np.sin(th), np.cos(2 * th), np.sin(2 * th)])
        for _clip in range(3):
            coef, *_ = np.linalg.lstsq(X[use], r[use], rcond=None)
            e = r - X @ coef
            s = 1.4826 * np.median(np.abs(e[use] - np.median(e[use])))
            new = np.isfinite(r) & (np.abs(e) <= max(3.0 * s, 0.05))
            if new.sum() < 12 or (new == use).all():
                use = new if new.sum() >= 12 else use
                break
            use = new
        coef, *_ = np.linalg.lstsq(X[use], r[use], rcond=None)
        c0, r0 = c0 + coef[1], r0 + coef[2]
        radius = coef[0]
        e = (r - X @ coef)[use]
        dof = max(use.sum() - 5, 1)
        s_r = np.sqrt(np.sum(e ** 2) / dof)
        n_eff = min(float(use.sum()), 2.0 * np.pi * max(radius, 1.0) / RAY_SPACING_PX)
        # sigma of the cos/sin coefficient with n_eff independent rays: s_r sqrt(2 / n_eff);
        # an exact circle on a grid still has sub-pixel sampling error, kept as a floor.
        sig = np.sqrt(s_r ** 2 + 0.02 ** 2) * np.sqrt(2.0 / n_eff)
        amp2 = np.hypot(coef[3], coef[4])
        ell = float(np.clip(2.0 * amp2 / max(radius + amp2, 1e-6), 0.0, 1.0))
        res = (r0, c0, sig, sig, radius, ell, np.isfinite(radius) and radius > 0)
    return res


def measure_discs(ctx, raw_win, rows, cols, level_b, rms_b, fwhm_px, r_max_px):
    """Edge fits of discs at window pixels ``rows, cols``; a dict of arrays (window coordinates)."""
    from pipeline.detect.scan import BLOCK, _sky_plane
    n = rows.size
    out = {k: np.full(n, np.nan) for k in ("row", "col", "s_row", "s_col", "radius", "ell", "top", "flux",
                                           "flux_err", "bkg")}
    out["ok"] = np.zeros(n, dtype=bool)
    nr, nc = raw_win.shape
    for i in range(n):
        r, c = int(rows[i]), int(cols[i])
        h = int(r_max_px)
        a0, a1, b0, b1 = max(r - h, 0), min(r + h + 1, nr), max(c - h, 0), min(c + h + 1, nc)
        st = ctx.work(raw_win[a0:a1, b0:b1]).astype(np.float64)
        lv, g_r, g_c = _sky_plane(level_b, np.array([r]), np.array([c]))
        yy = np.arange(a0, a1)[:, None] - r
        xx = np.arange(b0, b1)[None, :] - c
        st -= lv[0] + g_r[0] * yy + g_c[0] * xx
        # The top: the median of the pixels near the peak (a clipped top's
        # scanner noise is symmetric there; a maximum would be its highest bump).
        core = st[max(r - a0 - 2, 0):r - a0 + 3, max(c - b0 - 2, 0):c - b0 + 3]
        top = float(np.median(core))
        if not top > 0:
            continue
        mask = st > 0.5 * top
        lab, _ = ndimage.label(mask)
        own = lab == lab[r - a0, c - b0] if mask[r - a0, c - b0] else mask
        if np.sqrt(own.sum() / np.pi) <= DISC_RADIUS_FWHM * fwhm_px:
            continue
        yc, xc = ndimage.center_of_mass(own)
        reach = min(h, 2.0 * np.sqrt(own.sum() / np.pi) + 3 * fwhm_px)
        rr, cc, sr, sc, radius, ell, ok = fit_disc(st, yc, xc, top, r_max=reach)
        if not ok:
            continue
        # The contour at another level: what moves the centre coherently (a
        # neighbour's wing, an asymmetric halo, the sky's slope) leaves no
        # scatter about one contour but shifts the contours apart.
        r2, c2, _, _, _, _, ok2 = fit_disc(st, rr, cc, top, r_max=reach, fraction=LEVEL_2)
        if ok2:
            sr, sc = np.hypot(sr, (r2 - rr) / np.sqrt(2.0)), np.hypot(sc, (c2 - cc) / np.sqrt(2.0))
        # Flux: the sky-subtracted sum within the disc's radius plus 3 kernel FWHM.
        d2 = (np.arange(a0, a1)[:, None] - (rr + a0)) ** 2 + (np.arange(b0, b1)[None, :] - (cc + b0)) ** 2
        ap = d2 <= (radius + 3.0 * fwhm_px) ** 2
        noise = float(rms_b[r // BLOCK, c // BLOCK])
        out["row"][i], out["col"][i] = rr + a0, cc + b0
        out["s_row"][i], out["s_col"][i] = sr, sc
        out["radius"][i], out["ell"][i], out["top"][i] = radius, ell, top
        out["flux"][i] = float(st[ap].sum())
        out["flux_err"][i] = noise * np.sqrt(ap.sum())
        out["bkg"][i] = 0.0
        out["ok"][i] = True
    return out
