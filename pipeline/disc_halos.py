"""Saturated discs and the catalogue's stars inside them: the shift no contour reveals, as a confusion error.

A star inside a bright star's disc moves the disc's edge by a pure shift:
halos of one emulsion share their scale ``h``, so beyond the clipped core
the pair's image is ``A exp(-r / h) (1 + eps exp(s cos(theta - phi) / h))``,
one contour about a moved centre at every level (docs/detect.md, "Large
discs"). The detector cannot see it; a reduction that knows the catalogue's
stars about each disc can predict it. The prediction is not subtracted (it is
good where large, 0.8 of the measured offset, and poor where small): its
square is the disc's confusion variance, ``sigma_x^2 = sigma_y^2 =
max(sigma_det^2, |p|^2 / 2)``, so a disc whose companions move it keeps an
error as large as the move, and every other disc keeps the detector's.

The halo comes from the plate itself, no emulsion setting: over the plate's
identified discs, the half-top radius against catalogue magnitude is a line
``R = a + b m`` (:func:`halo_line`); its slope gives ``h = -b / (0.4 ln 10)``
px and its value ``R(m_j)`` a companion's wing at the disc's half-top level
(``exp((R(m_j) - r) / h)`` in units of the level). The predicted shift of a
disc (:func:`contour_shift_px`) is that of the numerical contour of
``exp((R_i - |x|) / h) + sum_j exp((R(m_j) - |x - s_j|) / h) = 1``, traced and
fitted the way the detector traces a disc (its rays, the harmonic fit with 3
sigma clipping, five passes). Companions count when more than
:data:`INSIDE_H` halo scales inside the disc's half-top contour: nearer the
rim a companion also bends the contour, and the detector's two-level and 2
theta terms hold it already.

Measured on the 1975-like plate (``bench/discs_confusion.py --only
num-inh:isomax:1``, the rendered stars as the catalogue with 0.2 mag of
noise), all discs of seeds 3-18: variance factors 0.79-1.25 against 0.91-30.8
from the detector alone, 14 of the 16 plates within 0.8-1.25 against 5 (docs/detect.md).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree


INSIDE_H = 0.6          # companions more than this many halo scales inside the half-top contour
MIN_DISCS = 8           # identified discs for the halo's line
CORE_FRACTION = 1 / 3   # discs below this fraction of the large ones' radius: clipped cores, no halo
MIN_HALO_PX = 1.0       # a halo's scale at least this, px
STEP_PX = 0.1           # samples along a ray of the model contour
N_PASS = 5
LN10_04 = 0.4 * np.log(10.0)


@dataclass(frozen=True)
class HaloLine:
    """Half-top radius of a plate's discs against catalogue magnitude, ``R = a_px + b_px_per_mag m``."""

    a_px: float
    b_px_per_mag: float
    n_discs: int

    @property
    def h_px(self) -> float:
        """The halo's exponential scale, px (a wing 2.5x fainter per magnitude lies ``h ln 2.512`` nearer)."""
        return -self.b_px_per_mag / LN10_04

    def radius_px(self, mag):
        """A star's radius at a disc's half-top level (negative: its wing stays below it), px."""
        return self.a_px + self.b_px_per_mag * np.asarray(mag, float)


def halo_line(radius_px, mag, k_sigma: float = 3.0) -> HaloLine | None:
    """``R = a + b m`` over discs (half-top radius px, catalogue magnitude), clipped at ``k_sigma``; None
    with fewer than :data:`MIN_DISCS` discs or a radius that does not grow with brightness as a halo's
    would (a scale under :data:`MIN_HALO_PX`: the saturated Gaussian cores of a modern scan, 1.4-1.8 px
    in radius, grow by 0.18 px per magnitude).

    Discs smaller than :data:`CORE_FRACTION` of the plate's large ones (the 90th percentile of the radii)
    are left out: the faintest saturated images of a plate are clipped cores a few px across, whose radius
    is the core's, not the halo's (the 1910 Praesepe scan: 2.7-4 px at mag 10-11 against 8-14 px at
    8-9.6; with them the line's scale was 2.7 px for the simulator's 5)."""
    R, m = np.asarray(radius_px, float), np.asarray(mag, float)
    use = np.isfinite(R) & np.isfinite(m)
    if use.sum() < MIN_DISCS:
        return None
    use &= R >= CORE_FRACTION * np.percentile(R[use], 90)
    large = np.flatnonzero(use)
    if use.sum() < MIN_DISCS or np.ptp(m[use]) < 0.5:
        return None
    for _ in range(5):
        b, a = np.polyfit(m[use], R[use], 1)
        e = R - (a + b * m)
        s = 1.4826 * np.median(np.abs(e[use]))
        new = np.zeros(R.size, bool)
        new[large] = np.abs(e[large]) <= k_sigma * max(s, 1e-6)
        if new.sum() < MIN_DISCS or (new == use).all():
            break
        use = new
    if not -b / LN10_04 >= MIN_HALO_PX:
        return None
    return HaloLine(float(a), float(b), int(use.sum()))


def contour_noise_px(sigma_px, radius_px) -> float:
    """The plate's contour noise per ray, px: the lower quartile over its discs of ``sigma sqrt(n_eff / 2)``
    (``sigma_px`` their errors per coordinate, px; ``n_eff`` the detector's independent rays). A disc's own
    error also holds its 2 theta and two-level terms, large where discs merge: hence the quartile."""
    from pipeline.detect.disc import N_RAYS, RAY_SPACING_PX
    n_eff = np.minimum(N_RAYS, 2.0 * np.pi * np.asarray(radius_px, float) / RAY_SPACING_PX)
    return float(np.nanpercentile(np.asarray(sigma_px, float) * np.sqrt(n_eff / 2.0), 25))


def contour_shift_px(R_px: float, h_px: float, comp_R_px, comp_dxy_px, s_noise_px: float,
                     width_px: float) -> np.ndarray:
    """Predicted centre shift (x, y px) of a disc of measured half-top radius ``R_px`` with companions.

    ``comp_R_px`` (n,): each companion's radius at the disc's level (:meth:`HaloLine.radius_px`);
    ``comp_dxy_px`` (n, 2): its offset from the disc's star. Rays are sampled within ``width_px`` of the
    radius (the detector's band: :func:`pipeline.detect.disc.edge_window_px`). NaN where the model's contour
    cannot be fitted.
    """
    # the detector's rays and fit, imported here: its package loads OpenCV, which a star list does without
    from pipeline.detect.disc import THETA, edge_sample, fit_rays
    comp_R = np.asarray(comp_R_px, float)
    sx, sy = np.asarray(comp_dxy_px, float).reshape(-1, 2).T
    t = np.arange(-width_px, width_px + STEP_PX / 2, STEP_PX)
    Ri, c, R = float(R_px), np.zeros(2), float(R_px)
    cos, sin = np.cos(THETA)[:, None], np.sin(THETA)[:, None]
    for it in range(N_PASS + 2):
        rad = np.maximum(R + t, 0.0)
        px, py = c[0] + cos * rad, c[1] + sin * rad                             # (rays, samples)
        g = np.exp((Ri - np.hypot(px, py)) / h_px)
        for x, y, rj in zip(sx, sy, comp_R):
            g += np.exp((rj - np.hypot(px - x, py - y)) / h_px)
        k, ok = edge_sample(g >= 1.0)
        g0, g1 = np.take_along_axis(g, k[:, None], 1)[:, 0], np.take_along_axis(g, k[:, None] + 1, 1)[:, 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            f = np.clip(np.log(g0) / (np.log(g0) - np.log(g1)), 0.0, 1.0)     # exact for one exponential
        coef = fit_rays(np.where(ok, rad[k] + f * STEP_PX, np.nan)[None], noise_px=s_noise_px)[0][0]
        if not np.isfinite(coef).all():
            return np.full(2, np.nan)
        c, R = c + coef[1:3], coef[0]
        if it < 2:
            # the level set so that the model's radius is the measured one (the first two passes)
            Ri += R_px - R
            c, R = np.zeros(2), float(R_px)
    return c


def confusion_shifts_px(disc_xy_px, disc_R_px, cat_xy_px, cat_mag, own, line: HaloLine,
                        s_noise_px: float, fwhm_kernel_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Predicted shifts (n, 2) px of discs from the catalogue's stars inside them, and their counts (n,).

    ``disc_xy_px`` (n, 2): each disc's place (its catalogue star's, projected); ``disc_R_px`` its measured
    half-top radius; ``cat_xy_px`` (m, 2), ``cat_mag`` (m,): the catalogue's stars about the plate,
    projected, emulsion magnitudes; ``own`` (n,): the row of each disc's own star in them (left out);
    ``fwhm_kernel_px``: the detection's kernel FWHM, which sets the band its rays search
    (:func:`pipeline.detect.disc.edge_window_px`).
    Companions: more than :data:`INSIDE_H` halo scales inside the contour. Zero where there are none.
    """
    from pipeline.detect.disc import edge_window_px
    width = edge_window_px(fwhm_kernel_px)
    disc_xy, cat_xy = np.asarray(disc_xy_px, float), np.asarray(cat_xy_px, float)
    R = np.asarray(disc_R_px, float)
    h = line.h_px
    rj_all = line.radius_px(cat_mag)
    p, n_comp = np.zeros((len(R), 2)), np.zeros(len(R), int)
    tree = cKDTree(cat_xy)
    for i in np.flatnonzero(np.isfinite(R) & (R > INSIDE_H * h)):
        near = np.array([j for j in tree.query_ball_point(disc_xy[i], R[i] - INSIDE_H * h) if j != own[i]], int)
        if near.size == 0:
            continue
        n_comp[i] = near.size
        p[i] = contour_shift_px(R[i], h, rj_all[near], cat_xy[near] - disc_xy[i], s_noise_px, width)
    return np.nan_to_num(p), n_comp


def confusion_sigma(sigma_det, shift_px) -> np.ndarray:
    """A disc's error per coordinate with its confusion term: ``max(sigma_det, |p| / sqrt 2)`` (same unit
    as ``shift_px``, ``shift_px`` (n, 2))."""
    return np.maximum(np.asarray(sigma_det, float), np.hypot(*np.asarray(shift_px, float).T) / np.sqrt(2.0))
