"""A comparator star list from true plate positions: noise, missing stars, spurious entries, outliers."""
from __future__ import annotations

import numpy as np


def flux_of_mag(mag, mag_limit: float) -> np.ndarray:
    """Arbitrary flux units: 1000 at the camera's magnitude limit, 2.5 mag per decade."""
    return 1000.0 * 10.0 ** (-0.4 * (np.asarray(mag, dtype=float) - mag_limit))


def noise_sigma_um(mag, cfg: dict) -> np.ndarray:
    """Std of a measured coordinate, um: ``noise_um + slope (mag - ref)``, kept >= noise_um / 4."""
    mag = np.asarray(mag, dtype=float)
    sigma = cfg["noise_um"] + cfg["noise_slope_um_per_mag"] * (mag - cfg["noise_ref_mag"])
    return np.maximum(sigma, 0.25 * cfg["noise_um"])


def make_starlist(x_true_mm, y_true_mm, mag, size_mm, mag_limit, cfg: dict, rng):
    """Draw the measured list of one plate.

    Parameters
    ----------
    x_true_mm, y_true_mm : ndarray
        Noise-free plate coordinates of the catalogue stars on the plate, mm.
    mag : ndarray
        Their magnitudes.
    size_mm : (float, float)
        Plate size; spurious entries fall anywhere within it.
    mag_limit : float
        Camera's magnitude limit (flux zero point).
    cfg : dict
        The series' ``starlist`` section.
    rng : numpy.random.Generator

    Returns
    -------
    dict of ndarray
        One row per list entry, in list order: ``id`` (1..N running, opaque),
        ``star`` (index into the input arrays, -1 for spurious), ``x_mm``,
        ``y_mm`` (measured), ``x_true_mm``, ``y_true_mm``, ``sigma_um``,
        ``flux``, ``mag`` (nan for spurious), ``spurious``, ``outlier``
        (bool), ``displacement_um`` (outliers' extra offset, 0 otherwise);
        and ``missing``: indices of the input stars left out.
    """
    n = len(x_true_mm)
    n_missing = int(round(cfg["missing_fraction"] * n))
    missing = np.sort(rng.choice(n, size=n_missing, replace=False)) if n_missing else np.zeros(0, int)
    kept = np.setdiff1d(np.arange(n), missing)
    nk = kept.size

    sigma = noise_sigma_um(mag[kept], cfg)
    dx_um = rng.standard_normal(nk) * sigma
    dy_um = rng.standard_normal(nk) * sigma
    n_out = int(round(cfg["outlier_fraction"] * nk))
    outlier = np.zeros(nk, bool)
    disp = np.zeros(nk)
    if n_out:
        pick = rng.choice(nk, size=n_out, replace=False)
        outlier[pick] = True
        lo, hi = cfg["outlier_um"]
        disp[pick] = rng.uniform(lo, hi, n_out)
        ang = rng.uniform(0.0, 2.0 * np.pi, n_out)
        dx_um[pick] += disp[pick] * np.cos(ang)
        dy_um[pick] += disp[pick] * np.sin(ang)
    flux = flux_of_mag(mag[kept], mag_limit) * np.exp(0.1 * rng.standard_normal(nk))

    n_sp = int(round(cfg["spurious_fraction"] * nk))
    hx, hy = 0.49 * size_mm[0], 0.49 * size_mm[1]
    sp_x = rng.uniform(-hx, hx, n_sp)
    sp_y = rng.uniform(-hy, hy, n_sp)
    sp_sigma = np.full(n_sp, float(noise_sigma_um(cfg["noise_ref_mag"], cfg)))
    # spurious fluxes look like those of faint stars
    sp_flux = flux_of_mag(rng.uniform(mag_limit - 1.5, mag_limit + 0.5, n_sp), mag_limit)

    rows = {
        "star": np.concatenate([kept, np.full(n_sp, -1)]),
        "x_true_mm": np.concatenate([x_true_mm[kept], sp_x]),
        "y_true_mm": np.concatenate([y_true_mm[kept], sp_y]),
        # rounded as written (0.01 um) so that truth and list agree to the digit
        "x_mm": np.round(np.concatenate([x_true_mm[kept] + dx_um / 1000.0, sp_x]), 5),
        "y_mm": np.round(np.concatenate([y_true_mm[kept] + dy_um / 1000.0, sp_y]), 5),
        "sigma_um": np.concatenate([sigma, sp_sigma]),
        "flux": np.concatenate([flux, sp_flux]),
        "mag": np.concatenate([mag[kept], np.full(n_sp, np.nan)]),
        "spurious": np.concatenate([np.zeros(nk, bool), np.ones(n_sp, bool)]),
        "outlier": np.concatenate([outlier, np.zeros(n_sp, bool)]),
        "displacement_um": np.concatenate([disp, np.zeros(n_sp)]),
    }
    # a comparator list has no order that betrays the catalogue: shuffle, then number
    order = rng.permutation(nk + n_sp)
    rows = {k: v[order] for k, v in rows.items()}
    rows["id"] = np.arange(1, nk + n_sp + 1)
    rows["missing"] = missing
    return rows
