"""Artefact flags by shape: dust specks (too sharp), hairs and scratches (too long), and the bits.

Flags are kept in one integer column; a source with ``ARTEFACT`` set is kept in
the star table but ignored by the reduction.
"""
from __future__ import annotations

import numpy as np

SATURATED = 1     # flat core at the clip level; position from the wings
BLENDED = 2       # shares its component with another source
EDGE = 4          # within the border margin of the scan (plate edge)
ARTEFACT = 8      # not a star image (set with SHARP or LINEAR)
NOFIT = 16        # Gaussian fit failed; windowed centroid instead
SHARP = 32        # far sharper than stars of its flux: dust, a hot pixel
LINEAR = 64       # elongated: hair, scratch, fibre
NOISE = 128       # fitted S/N below half the detection threshold: a noise peak where the
                  # noise map fell short of the local noise (e.g. skewed grain at a clipped sky)
OUTSIDE = 256     # beyond the exposed format or near its boundary (margin, plate edge, holder); set with EDGE
DUPLICATE = 512   # a second source that converged on a disc already measured; set with ARTEFACT

FLAG_BITS = {
    "saturated": SATURATED, "blended": BLENDED, "edge": EDGE, "artefact": ARTEFACT,
    "nofit": NOFIT, "sharp": SHARP, "linear": LINEAR, "noise": NOISE, "outside": OUTSIDE,
    "duplicate": DUPLICATE,
}


def stellar_locus(log_flux, fwhm_px, n_per_bin=40, min_stars=8):
    """The typical FWHM of stars as a function of log flux (running median).

    Parameters
    ----------
    log_flux, fwhm_px : ndarray
        Of the stars trusted to define the locus (unsaturated, good fits).

    Returns
    -------
    callable
        ``locus(log_flux) -> fwhm_px``, flat beyond the ends; ``None`` when
        fewer than ``min_stars`` stars are given.
    """
    ok = np.isfinite(log_flux) & np.isfinite(fwhm_px)
    lf, fw = log_flux[ok], fwhm_px[ok]
    if lf.size < min_stars:
        return None
    order = np.argsort(lf)
    lf, fw = lf[order], fw[order]
    nbin = max(1, lf.size // n_per_bin)
    edges = np.linspace(0, lf.size, nbin + 1).astype(int)
    xs = np.array([np.median(lf[i:j]) for i, j in zip(edges[:-1], edges[1:])])
    ys = np.array([np.median(fw[i:j]) for i, j in zip(edges[:-1], edges[1:])])
    # Star images only grow with brightness on a plate: enforce it, which
    # also keeps a bin of bright dust from dragging the locus down.
    ys = np.maximum.accumulate(ys)

    def locus(x):
        return np.interp(x, xs, ys)

    return locus


def sharp_flags(log_flux, fwhm_px, fwhm_err, locus, ratio=0.6, n_sigma=4.0):
    """Sources whose FWHM is below ``ratio`` times the stellar locus at their flux, significantly.

    ``fwhm_err`` is the standard error of each FWHM; a faint star whose
    width is merely noisy is not dust unless it lies ``n_sigma`` below the locus.
    The test is of the hypothesis "a star of the locus width", so the error is
    the one such a star would have: at a given S/N a width's error scales with
    the width, and a fit that fell narrow by chance reports too small an error.
    """
    if locus is None:
        return np.zeros(np.shape(fwhm_px), dtype=bool)
    loc = locus(log_flux)
    with np.errstate(invalid="ignore", divide="ignore"):
        err_null = np.nan_to_num(fwhm_err, nan=np.inf) * np.maximum(loc / fwhm_px, 1.0)
        return (np.isfinite(fwhm_px) & (fwhm_px < ratio * loc)
                & (loc - fwhm_px > n_sigma * err_null))


def linear_flags(fit_ellipticity, ellipticity_err, comp_elongation, comp_major_sigma_px, comp_n_sources,
                 fit_ok, fwhm_px, max_ellipticity=0.5, max_elongation=4.0, n_sigma=3.0):
    """Hairs and scratches: an elongated fit, or an elongated component that no star pair explains.

    Parameters
    ----------
    fit_ellipticity, ellipticity_err : ndarray
        ``1 - b/a`` of the Gaussian fit of each source and its standard error
        (NaN if none); a fit counts as elongated when it exceeds
        ``max_ellipticity`` and lies ``n_sigma`` errors above half of it, so
        the noisy shapes of faint stars do not qualify.
    comp_elongation : ndarray
        sqrt of the ratio of the second-moment eigenvalues of the source's component.
    comp_major_sigma_px : ndarray
        sqrt of the major eigenvalue, pixels.
    comp_n_sources : ndarray
        Sources sharing the component.
    fit_ok : ndarray of bool
    fwhm_px : float
        Typical stellar FWHM.
    """
    with np.errstate(invalid="ignore"):
        elongated_fit = fit_ok & (fit_ellipticity > max_ellipticity) & (
            fit_ellipticity - n_sigma * np.nan_to_num(ellipticity_err, nan=np.inf) > 0.5 * max_ellipticity)
        # One star never makes an elongated component; several do only if far apart.
        single_long = (comp_n_sources <= 1) & (comp_elongation > max_elongation)
        very_long = (comp_elongation > max_elongation) & (comp_major_sigma_px > 4.0 * fwhm_px)
        unfit_long = ~fit_ok & (comp_elongation > 0.75 * max_elongation)
    return elongated_fit | single_long | very_long | unfit_long
