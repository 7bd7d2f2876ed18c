"""Large images (saturated discs of bright stars on old plates) as one source each, centred on their edge.

The brightest stars of a photographic plate are flat-topped discs tens of
pixels across, their size growing with brightness (the halo of the
emulsion), their top clipped or at the scanner's floor, where the only
noise is the scanner's, as large in density as the bumps it makes. A peak
finder splits such a top into bumps and a Gaussian fit pulls towards one of
them; the kernel FWHM measured on those bumps is then that of the noise.

Here a component whose filtered image is above half its maximum over a
region of radius more than :data:`DISC_RADIUS_FWHM` kernel FWHM (of its
area) is a *disc*; a source of it is measured as one where the fit finds
a contour of that radius (a hair's pieces, the fragments of its long
component, mostly do not):

* **one source**: in its component a peak is a source of its own only when
  the filtered image dips, towards the nearest higher peak, by
  :data:`DISC_DIP_FRACTION` of the peak (not 5 %): the bumps of a flat top
  and the fragments of its rim do not dip so (SExtractor's contrast rule
  merges them alike: a bump carries no measurable part of the disc's
  flux), a second disc or a star on the wings does;
* **centre from the edge**: the half-maximum contour, where the profile is
  steepest and the clipped top does not matter, is found along
  :data:`N_RAYS` rays (bilinear samples every 0.25 px; the first pass the
  first crossing of the half level going outward from the centre, the later
  ones, near the radius found, the last; interpolated) and
  ``r(theta) = R + a cos + b sin + c cos 2 theta + d sin 2 theta`` is
  fitted (elliptical discs allowed), rays beyond 3 robust sigma (a
  neighbour, a hair across the edge) left out; the centre moves by
  ``(a, b)`` and the rays are cast again (five passes); a contour within
  which less than :data:`MIN_FILL` of the pixels lie above the half level
  is no star's disc (crossing hairs, a chain of fragments), nor one
  without a flat top (:data:`MIN_FLAT`: a wide unsaturated image): the
  source keeps its Gaussian fit;
* **error from the contour's harmonics**: the centre moves with the first
  harmonic of the contour's departures; the same noise puts, on average,
  as much into each coefficient of harmonics 3-8 (:data:`HARMONICS_TOP`),
  whose mean square is the centre's variance per coordinate. The total
  scatter ``s_r sqrt(2 / n_eff)`` (kept where too few rays allow the
  harmonics) also counts the high harmonics of a pixel grid's stair, which
  move no centre. Added in quadrature, the larger of two traces of a
  disturbance, each *beyond what that noise makes of it*: the shift between
  the contours at 1/2 and :data:`LEVEL_2` of the top (a neighbour's wing or
  the sky's slope moves a contour in inverse proportion to its level, so the
  half-level centre is off by about that shift), and half the 2 theta term
  (two merged discs, a star on the rim).
  A star inside the disc itself moves the centre by a pure shift of the
  contour, which no shape reveals: such blends keep too small an error.
* **stamps about the disc**: the first fit starts at the source's peak,
  which on a flat top lies anywhere within it; the disc is fitted again in
  a stamp about the first fit's centre, so that the far rim is inside.

**Why a star inside the disc cannot be seen** (the limit, not a gap in the
method). Halos of one emulsion share their scale ``h``: beyond the clipped
core the blend is ``A exp(-r / h) (1 + eps exp(s cos(theta - phi) / h))``
for a companion of wing ratio ``eps`` at ``s`` px, so every contour, at any
level, is the same curve ``h ln(...)`` about a moved centre: the contours at
1/2, 1/4 and 1/10 of the top share their centre to 0.002 px (noise-free,
``tests/detect/test_disc_blends.py``), and the moved centre is the flux
centroid of the pair, ``eps s / (1 + eps)``. The companion's core, the only
part of another shape, lies in the clipped top. What remains is the 2 theta
term, ``h eps I_2(s / h)``, about ``s / (4 h)`` of the shift: for the worst
disc of ``old_plate(3)`` (mag 6.7, a mag-9.3 star 3.2 px from its centre,
moved 0.27 px) 0.049 px noise-free, measured 0.036 px against a contour noise
of 0.019 px, under 2 sigma (and the shift/2 theta ratio needs ``s``, which
only the 3 theta term, 20x smaller, would give). A term for the expected
blend shift from the plate's density of stars (the only measure left) is the
same for every disc of a size: the constant 0.039 px per coordinate that
brings all discs of ``old_plate(3)`` to a variance factor of 1 leaves the
isolated ones at 0.64, because one disc (chi2/2 = 76 of 181) carries the
excess: the blends are outliers of the adjustment's data snooping, not a
variance of every disc.
"""
from __future__ import annotations

import numpy as np

DISC_RADIUS_FWHM = 1.5   # half-maximum radius of the filtered image beyond this many kernel FWHM: a disc
MIN_DISC_AREA = 20       # and at least this many pixels above half maximum
RIM_FRACTION = 0.25      # sources of a disc's component above this fraction of its maximum are discs
DISC_DIP_FRACTION = 0.2  # in a disc's component a peak is its own source only where the image dips by a fifth
N_RAYS = 72
RAY_SPACING_PX = 2.0     # independent edge samples at most one per this length of the contour
N_PASS = 5
LEVEL_2 = 0.25           # a second contour, at this fraction of the top: its centre's shift joins the error


def edge_window_px(fwhm_px):
    """Half-width (px) of the band about a disc's radius in which its later passes look for the edge: 3 px
    plus the kernel FWHM ``fwhm_px``. A model of the detector's contour (:mod:`pipeline.disc_halos`) must
    look in the same band: a neighbour whose light lifts the rays beyond it is left out, not followed."""
    return 3.0 + float(fwhm_px)


def disc_components(lab, n, weight, fwhm_px):
    """Which components are discs, and each component's maximum (``weight``: filtered signal above the sky).

    Returns ``(is_disc, vmax, r_half)`` indexed by label (0 unused); ``r_half``
    is the radius of a disc of the component's area above half maximum, px.
    """
    vmax = np.zeros(n + 1)
    np.maximum.at(vmax, lab, weight)
    above = weight > 0.5 * vmax[lab]
    a_half = np.bincount(lab[above], minlength=n + 1).astype(float)
    is_disc = (a_half >= MIN_DISC_AREA) & (np.sqrt(a_half / np.pi) > DISC_RADIUS_FWHM * fwhm_px)
    is_disc[0] = False
    return is_disc, vmax, np.sqrt(a_half / np.pi)


THETA = np.linspace(0.0, 2.0 * np.pi, N_RAYS, endpoint=False)
X_RAYS = np.column_stack([np.ones(N_RAYS), np.cos(THETA), np.sin(THETA), np.cos(2 * THETA), np.sin(2 * THETA)])
HARMONICS_TOP = 8       # the contour's harmonics 3..8 measure the noise at the centre's harmonic (1)
X_HARM = np.column_stack([f(k * THETA) for k in range(3, HARMONICS_TOP + 1) for f in (np.cos, np.sin)])
N_SAMPLES = 160          # samples along each ray (<= 0.5 px apart for a reach of 80 px)
MIN_FILL = 0.8           # of the pixels within a disc's contour at least this fraction above its half level
MIN_FLAT = 0.85          # of the pixels within 0.7 of its radius at least this fraction above 0.8 of its top
N_NEAR = 40              # samples along each ray near a known radius (0.3 px apart over +-6 px)


def _bilinear(stack, rr, cc):
    """Bilinear samples of each stamp of ``stack`` (n, s, s) at ``rr, cc`` (n, ...), edges continued."""
    n, s, _ = stack.shape
    rr = np.clip(rr, 0.0, s - 1.000001)
    cc = np.clip(cc, 0.0, s - 1.000001)
    i, j = rr.astype(np.intp), cc.astype(np.intp)
    fr, fc = rr - i, cc - j
    flat = stack.reshape(-1)
    base = (np.arange(n, dtype=np.intp) * s * s).reshape((n,) + (1,) * (rr.ndim - 1)) + i * s + j
    return ((flat[base] * (1 - fc) + flat[base + 1] * fc) * (1 - fr)
            + (flat[base + s] * (1 - fc) + flat[base + s + 1] * fc) * fr)


def edge_sample(above, innermost=False):
    """Per ray (the last axis: samples going outward), the sample at the edge: the outermost above the
    level whose next one is below, or with ``innermost`` the first such. Returns ``(k, ok)``: ``k``
    clipped to a sample with a next one, ``ok`` where the ray does cross (it starts above the level and
    ends below). The detector's rays (:func:`_crossings`) and its model's (:mod:`pipeline.disc_halos`)
    take their edge alike."""
    if innermost:
        inside = np.minimum.accumulate(above, axis=-1)
    else:
        inside = np.flip(np.maximum.accumulate(np.flip(above, axis=-1), axis=-1), axis=-1)
    k = inside.sum(axis=-1) - 1                                                   # last sample inside
    n_samples = above.shape[-1]
    return np.clip(k, 0, n_samples - 2), (k >= 0) & (k < n_samples - 1)


def _crossings(stack, r0, c0, level, r_lo, r_hi, n_samples=N_SAMPLES, innermost=False):
    """Radius where each ray from ``(r0, c0)`` of each stamp last falls below ``level`` going outward.

    ``stack`` (n, s, s): sky-subtracted stamps; all other arguments per stamp.
    Returns ``(n, N_RAYS)`` radii, NaN where a ray never crosses. The
    outermost sample above the level whose next one is below is the edge
    (noise inside the disc and bumps beyond it do not matter); with
    ``innermost``, the first sample whose next one is below (a ray that runs
    on into a neighbour's disc stops at this disc's edge, not at the far
    edge of the other); the crossing is interpolated linearly between samples.
    """
    t = np.linspace(0.0, 1.0, n_samples)
    rad = r_lo[:, None] + (r_hi - r_lo)[:, None] * t[None, :]                     # (n, m)
    rr = r0[:, None, None] + np.sin(THETA)[None, :, None] * rad[:, None, :]        # (n, rays, m)
    cc = c0[:, None, None] + np.cos(THETA)[None, :, None] * rad[:, None, :]
    v = _bilinear(stack, rr, cc)
    k, ok = edge_sample(v >= level[:, None, None], innermost)
    v0 = np.take_along_axis(v, k[:, :, None], axis=2)[:, :, 0]
    v1 = np.take_along_axis(v, k[:, :, None] + 1, axis=2)[:, :, 0]
    with np.errstate(invalid="ignore", divide="ignore"):
        f = np.clip((v0 - level[:, None]) / (v0 - v1), 0.0, 1.0)
    step = (r_hi - r_lo) / (n_samples - 1)
    rk = np.take_along_axis(rad, k, axis=1)
    return np.where(ok, rk + f * step[:, None], np.nan)


def fit_rays(r, noise_px=0.0):
    """``r(theta) = R + a cos + b sin + c cos 2 + d sin 2`` per stamp, rays beyond 3 robust sigma left out.

    ``noise_px`` joins the robust sigma in quadrature: a noise-free model contour
    (:mod:`pipeline.disc_halos`) would otherwise clip its own shape.
    Returns ``(coef (n, 5), s_r (n,), n_used (n,), s_h (n,))``.
    """
    n = r.shape[0]
    use = np.isfinite(r)
    rz = np.where(use, r, 0.0)
    coef = np.full((n, 5), np.nan)
    for _ in range(4):
        w = use.astype(float)
        A = np.einsum("nk,ki,kj->nij", w, X_RAYS, X_RAYS)
        b = np.einsum("nk,ki,nk->ni", w, X_RAYS, rz)
        good = use.sum(axis=1) >= 12
        A[~good] = np.eye(5)
        coef = np.linalg.solve(A, b[:, :, None])[:, :, 0]
        coef[~good] = np.nan
        e = rz - coef @ X_RAYS.T
        # Rows of stamps without a usable ray, or without a fit, take zeros (their fit is NaN already).
        em = np.where(use, e, np.nan)
        em[~use.any(axis=1) | ~good] = 0.0
        med = np.nanmedian(em, axis=1)
        mad = np.hypot(1.4826 * np.nanmedian(np.abs(em - med[:, None]), axis=1), noise_px)
        new = np.isfinite(r) & (np.abs(e) <= np.maximum(3.0 * mad, 0.05)[:, None])
        new &= (new.sum(axis=1) >= 12)[:, None] | ~good[:, None]
        if (new == use).all():
            break
        use = new
    e = np.where(use, rz - coef @ X_RAYS.T, 0.0)
    n_used = use.sum(axis=1)
    s_r = np.sqrt((e ** 2).sum(axis=1) / np.maximum(n_used - 5, 1))
    # The residuals' power at the harmonics next to the centre's (3..HARMONICS_TOP): what the same noise
    # puts into the cos/sin coefficients that move the centre, whatever its spectrum beyond (a stair
    # of pixel edges is of high harmonics: scatter, no shift).
    w = use.astype(float)
    A = np.einsum("nk,ki,kj->nij", w, X_HARM, X_HARM)
    A[n_used < 2 * X_HARM.shape[1]] = np.eye(X_HARM.shape[1])
    h = np.linalg.solve(A, np.einsum("nk,ki,nk->ni", w, X_HARM, e)[:, :, None])[:, :, 0]
    s_h = np.sqrt(np.mean(h ** 2, axis=1))
    s_h[n_used < 2 * X_HARM.shape[1]] = np.nan
    return coef, s_r, n_used, s_h


def fit_discs(stack, r0, c0, top, r_max, fraction=0.5, radius0=None, n_pass=N_PASS, width_px=6.0):
    """Centres (row, col in stamp pixels), errors, radii, ellipticities of discs in sky-subtracted stamps.

    ``top``: each disc's level above the sky (the contour is at ``fraction`` of it).
    Once a radius is known (``radius0`` or a first pass from 0 to ``r_max``)
    the rays are sampled only within ``width_px`` of it (N_NEAR samples).
    Returns a dict of arrays: ``row, col, sigma, radius, ell, ok``.
    """
    n = r0.size
    r0, c0 = np.array(r0, float), np.array(c0, float)
    level = fraction * np.asarray(top, float)
    r_top = np.broadcast_to(np.asarray(r_max, float), (n,))
    radius = None if radius0 is None else np.asarray(radius0, float)
    ok = np.ones(n, dtype=bool)
    sig = sig_h = ell = amp2 = np.full(n, np.nan)
    for _ in range(n_pass):
        if radius is None:
            # The first radius from the innermost crossings: the outermost, over the whole reach, put the rays
            # that run into a neighbour's disc on its far edge, and with enough of them the fit took the pair's
            # contour (amp2 of 10 px) and failed its tests, the source left on a Gaussian fit of the clipped top
            # (1.3 px off, pull 12). The passes after it, within ``width_px`` of that radius, take the outermost.
            r = _crossings(stack, r0, c0, level, np.zeros(n), r_top, innermost=True)
        else:
            rad = np.where(np.isfinite(radius), radius, 0.5 * r_top)
            r = _crossings(stack, r0, c0, level, np.maximum(rad - width_px, 0.0),
                           np.minimum(rad + width_px, r_top), N_NEAR)
        coef, s_r, n_used, s_h = fit_rays(r)
        fine = np.isfinite(coef).all(axis=1)
        ok &= fine
        coef = np.where(fine[:, None], coef, 0.0)
        c0, r0 = c0 + coef[:, 1], r0 + coef[:, 2]
        radius = coef[:, 0]
        n_eff = np.minimum(n_used, 2.0 * np.pi * np.maximum(radius, 1.0) / RAY_SPACING_PX)
        # sigma of the cos/sin coefficient with n_eff independent rays: s_r sqrt(2 / n_eff);
        # an exact circle on a grid still has sub-pixel sampling error, kept as a floor.
        sig = np.sqrt(s_r ** 2 + 0.02 ** 2) * np.sqrt(2.0 / np.maximum(n_eff, 1.0))
        sig_h = np.sqrt(s_h ** 2 + 0.02 ** 2 * 2.0 / np.maximum(n_eff, 1.0))
        amp2 = np.hypot(coef[:, 3], coef[:, 4])
        ell = np.clip(2.0 * amp2 / np.maximum(radius + amp2, 1e-6), 0.0, 1.0)
        if np.all(np.hypot(coef[:, 1], coef[:, 2])[ok] < 0.003):
            break
    ok &= np.isfinite(radius) & (radius > 0)
    return {"row": r0, "col": c0, "sigma": sig, "sigma_h": sig_h, "radius": radius, "ell": ell, "amp2": amp2,
            "ok": ok}


def measure_discs(ctx, raw_win, rows, cols, level_b, rms_b, fwhm_px, r_max_px, r_est):
    """Edge fits of discs at window pixels ``rows, cols`` (``r_est``: a radius each reaches at most, px).

    Returns a dict of arrays in window coordinates.
    """
    from pipeline.detect.scan import BLOCK, sky_plane
    from pipeline.detect.stamps import extract_stamps
    n = rows.size
    h = int(r_max_px)
    rows, cols = np.asarray(rows, int), np.asarray(cols, int)
    d = np.arange(-h, h + 1, dtype=float)

    def stamps(r, c):
        """Sky-subtracted stamps about window pixels ``r, c``, zero outside the window."""
        st, inside = extract_stamps(raw_win, r, c, h)
        st = ctx.work(st)
        lv, g_r, g_c = sky_plane(level_b, r, c)
        st -= lv[:, None, None] + g_r[:, None, None] * d[None, :, None] + g_c[:, None, None] * d[None, None, :]
        st[~inside] = 0.0
        return st, inside

    st, inside = stamps(rows, cols)
    # The top: the median of the 5 x 5 pixels at the peak (a clipped top's
    # scanner noise is symmetric there; a maximum would be its highest bump).
    top = np.median(st[:, h - 2:h + 3, h - 2:h + 3].reshape(n, -1), axis=1)
    reach = np.minimum(float(h), 1.6 * np.asarray(r_est, float) + 3.0 * fwhm_px)
    centre, band = np.full(n, float(h)), edge_window_px(fwhm_px)
    f = fit_discs(st, centre, centre, top, reach, width_px=band)
    # A clipped top's peak is wherever its highest bump (or, noise-free, its first pixel) lies, up to a radius
    # from the centre; a stamp about it cuts the far rim and the band searched beyond it, and what lifts the
    # contour there is lost (a mag-9 star 26 px from a 32 px disc's centre, noise-free: the disc moved 0.38 px
    # towards +row, 0.81 towards -row, 0.67 along the columns, for the model's 0.65-0.67). The disc is fitted
    # again in a stamp about the first fit's centre.
    step_r = np.rint(np.where(f["ok"], f["row"] - h, 0.0)).astype(int)
    step_c = np.rint(np.where(f["ok"], f["col"] - h, 0.0)).astype(int)
    again = np.flatnonzero((step_r != 0) | (step_c != 0))
    if again.size:
        rows = np.clip(rows + step_r, 0, raw_win.shape[0] - 1)
        cols = np.clip(cols + step_c, 0, raw_win.shape[1] - 1)
        st[again], inside[again] = stamps(rows[again], cols[again])
        f2 = fit_discs(st[again], centre[again], centre[again], top[again], reach[again], width_px=band)
        for key, v in f2.items():
            f[key][again] = v
    ok = f["ok"] & (top > 0) & (f["radius"] > DISC_RADIUS_FWHM * fwhm_px)
    # The contour at another level: what moves the centre coherently (a
    # neighbour's wing, an asymmetric halo, the sky's slope) leaves no
    # scatter about one contour but shifts the contours apart.
    g = fit_discs(st, f["row"], f["col"], top, np.minimum(float(h), reach + 2.0 * fwhm_px), fraction=LEVEL_2,
                  radius0=f["radius"], n_pass=2, width_px=3.0 + 2.0 * fwhm_px)
    shift = np.where(g["ok"], np.hypot(g["row"] - f["row"], g["col"] - f["col"]) / 2.0, 0.0)
    # A star's disc is round: a contour far from a circle (two discs merged,
    # a star on the rim) has no one centre, its position is uncertain by
    # about the departure (the 2 theta amplitude, px).
    # Both terms are counted beyond what the contours' own noise makes of them (``sf``: the centre's error
    # from the contour's harmonics, :func:`fit_rays`). Contours at two levels differ by ``d = g - f``:
    # a neighbour's wing or the sky's slope shifts a contour in inverse proportion to its level
    # (``dr = wing / |dI/dr|`` on an exponential profile), so the half-level centre is off by about
    # ``d`` itself, half of ``|d|^2`` in each coordinate, less the noise's ``E|d|^2 = 2 (sf^2 + sg^2)``. The 2 theta
    # amplitude stands for what the same disturbance puts into the centre's harmonic (its share per
    # coordinate, half), less its noise ``E amp2^2 = 2 sf^2``. Added whole, these terms doubled the
    # variance of an isolated disc (variance factor 0.52 on the 1975-like plate). They are two traces
    # of one disturbance (a neighbour's wing both parts the contours and bends them), so the larger
    # counts, not their sum: summed, the discs of 16 such plates, with the reduction's confusion term,
    # had variance factors of 0.73-1.15 (10 of 16 within 0.8-1.25), the larger alone 0.79-1.25 (14).
    sf = np.where(np.isfinite(f["sigma_h"]), f["sigma_h"], f["sigma"])
    sg = np.where(g["ok"] & np.isfinite(g["sigma_h"]), g["sigma_h"], 0.0)
    shift2 = 0.5 * np.maximum(4.0 * shift ** 2 - 2.0 * (sf ** 2 + sg ** 2), 0.0)
    amp2 = 0.5 * np.maximum(f["amp2"] ** 2 - 2.0 * sf ** 2, 0.0)
    sigma = np.sqrt(sf ** 2 + np.maximum(shift2, amp2))
    # Flux: the sky-subtracted sum within the disc's radius plus 3 kernel FWHM.
    d2 = (d[None, :, None] - f["row"][:, None, None] + h) ** 2 + (d[None, None, :] - f["col"][:, None, None] + h) ** 2
    ap = inside & (d2 <= (f["radius"] + 3.0 * fwhm_px)[:, None, None] ** 2)
    # A star's disc is filled above the half level within its contour; the
    # contour fitted to crossing hairs or a chain of fragments is not.
    within = inside & (d2 <= np.maximum(f["radius"] - 1.0, 0.5)[:, None, None] ** 2)
    with np.errstate(invalid="ignore", divide="ignore"):
        fill = (within & (st > 0.5 * top[:, None, None])).sum(axis=(1, 2)) / np.maximum(within.sum(axis=(1, 2)), 1)
    ok &= fill >= MIN_FILL
    # And flat-topped: saturated, not a wide unsaturated image (a Gaussian
    # has 66 % of the pixels within 0.7 of its half-maximum radius above 0.8
    # of its peak, a clipped disc nearly all); those keep their Gaussian fit,
    # and their widths set the kernel.
    core_px = inside & (d2 <= (0.7 * f["radius"])[:, None, None] ** 2)
    with np.errstate(invalid="ignore", divide="ignore"):
        flat = (core_px & (st > 0.8 * top[:, None, None])).sum(axis=(1, 2)) / np.maximum(core_px.sum(axis=(1, 2)), 1)
    ok &= flat >= MIN_FLAT
    # The same contour tests without the radius one (a clipped disc smaller than DISC_RADIUS_FWHM kernel FWHM,
    # which keeps its Gaussian fit where that fit succeeds), and whether the contour was fitted at all.
    shape_ok = f["ok"] & (top > 0) & (f["radius"] > 0) & (fill >= MIN_FILL) & (flat >= MIN_FLAT)
    noise = rms_b[rows // BLOCK, cols // BLOCK].astype(np.float64)
    return {"row": f["row"] - h + rows, "col": f["col"] - h + cols, "s_row": sigma, "s_col": sigma,
            "radius": f["radius"], "ell": f["ell"], "top": top, "flux": np.where(ap, st, 0.0).sum(axis=(1, 2)),
            "flux_err": noise * np.sqrt(ap.sum(axis=(1, 2))), "ok": ok,
            "shape_ok": shape_ok, "fitted": f["ok"] & np.isfinite(sigma) & (f["radius"] > 0)}
