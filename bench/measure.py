"""Benchmark and Monte Carlo of directions measured on a reduced plate.

    .venv/bin/python bench/measure.py [--n 100000] [--repeat 3] [--folds 5] [--resim 200] [--work DIR]

1. Speed: ``pipeline.directions.measure`` (the rigorous inverse, ERFA's
   inverse chain and both parts of the covariance) for ``--n`` images on a
   simulated scan, against astropy.wcs ``all_pix2world`` on the exported
   ``plate.wcs`` (positions only) in the same run: both times, their ratio,
   and the largest difference between the two places (arcsec, and pixels).
2. Monte Carlo of the errors on the simulated test series (three star lists):
   every identified star held out in turn (``--folds`` folds per plate, each
   adjusted without its fold) and measured as a target against its true
   direction; the RMS of the whitened errors (total covariance) over all
   targets, and of the measurement and orientation parts by re-simulated
   plates (``--resim`` re-draws of the stars' noise about the fitted model,
   re-adjusted; fixed targets; their spread against the reported part).
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import pipeline  # noqa: E402,F401  (IERS settings)
from astropy.io import fits  # noqa: E402
from astropy.wcs import WCS  # noqa: E402

from pipeline import adjust, directions, places  # noqa: E402
from pipeline.reduce import reduce_plate, write_reduction  # noqa: E402
from pipeline.simulate import simulate_series  # noqa: E402


def whitened(d, blocks):
    L = np.linalg.cholesky(blocks)
    return np.linalg.solve(L, d[..., None])[..., 0]


def speed(folder, n, repeat, rng):
    sol = json.loads((folder / "solution.json").read_text())
    plate = directions.from_solution(sol)
    n1, n2 = plate.frame["naxis"]
    col, row = rng.uniform(0, n1 - 1, n), rng.uniform(0, n2 - 1, n)
    x, y = plate.pixel_to_mm(col, row)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        w = WCS(fits.getheader(folder / "plate.wcs"))
    t_pipe, t_wcs = [], []
    for _ in range(repeat):
        t0 = time.perf_counter()
        d = directions.measure(plate, x, y, 1.5, 1.5)
        directions.sigmas_arcsec(d.cov_meas_radec + d.orientation_blocks("radec"))
        t_pipe.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        ra_w, dec_w = w.all_pix2world(col, row, 0)
        t_wcs.append(time.perf_counter() - t0)
    diff = np.hypot((np.remainder(ra_w - d.ra_deg + 180, 360) - 180) * np.cos(np.radians(d.dec_deg)),
                    dec_w - d.dec_deg) * 3600
    px_arcsec = plate.frame["pixsize_um"][0] / 1000.0 / plate.params[3] * directions.RAD2AS
    tp, tw = min(t_pipe), min(t_wcs)
    print(f"speed: {n} images on {folder.name} ({n1} x {n2} px)")
    print(f"  pipeline directions.measure with errors: {tp:.3f} s ({tp / n * 1e6:.1f} us per image)")
    print(f"  astropy.wcs all_pix2world on plate.wcs:  {tw:.3f} s ({tw / n * 1e6:.2f} us per image)")
    print(f"  ratio pipeline / astropy.wcs: {tp / tw:.1f}")
    print(f"  largest difference: {diff.max() * 1000:.3f} mas = {diff.max() / px_arcsec:.2e} px "
          f"(WCSDEV {sol['wcs']['max_deviation_px']:.2e} px)")


def folds(data, plate_names, n_folds, rng):
    zs, meas, orient = [], [], []
    for name in plate_names:
        red = reduce_plate(data / "plates" / f"{name}.csv")
        fit, obs = red.fit, red.obs
        p0 = directions.from_solution(red.solution)
        fold = rng.integers(0, n_folds, len(obs))
        fold[~fit.used] = -1
        for k in range(n_folds):
            drop = fold == k
            f = adjust.fit_plate(obs, fit.params, fit.parity, fit.R_cm, terms=fit.terms, used=fit.used & ~drop,
                                 robust=False)
            p = directions.OrientedPlate(**{**p0.__dict__, "params": f.params, "cov": f.cov,
                                            "variance_factor": f.variance_factor, "sigma0_um": f.sigma0_um})
            d = directions.measure(p, obs.x_mm[drop], obs.y_mm[drop], obs.sigma_x_um[drop], obs.sigma_y_um[drop])
            az, alt = places.enu_to_azalt(obs.e[drop])
            dz = (np.remainder(d.az_deg - az + 180, 360) - 180) * np.cos(np.radians(alt))
            total = d.cov_meas_azalt + d.orientation_blocks("azalt")
            zs.append(whitened(np.radians(np.c_[dz, d.alt_deg - alt]), total))
            meas.append(np.sqrt(d.cov_meas_azalt[:, 1, 1]) * directions.RAD2AS)
            orient.append(np.sqrt(d.orientation_blocks("azalt")[:, 1, 1]) * directions.RAD2AS)
    z = np.concatenate(zs)
    print(f"held-out folds: {len(z)} targets on {len(plate_names)} plates, whitened RMS {np.sqrt(np.mean(z**2)):.3f} "
          f"(az cos alt {np.sqrt(np.mean(z[:, 0]**2)):.3f}, alt {np.sqrt(np.mean(z[:, 1]**2)):.3f}); "
          f"median sigma_alt: measurement {np.median(np.concatenate(meas)):.3f}\", "
          f"orientation {np.median(np.concatenate(orient)):.3f}\"")


def resimulated(data, name, n_runs, rng):
    red = reduce_plate(data / "plates" / f"{name}.csv")
    fit, obs = red.fit, red.obs
    p0 = directions.from_solution(red.solution)
    xt, yt = rng.uniform(-28, 28, 20), rng.uniform(-28, 28, 20)
    ref = directions.measure(p0, xt, yt)
    x0, y0 = p0.project(obs.e)
    errs = []
    for _ in range(n_runs):
        o = adjust.Observations(x0 + rng.standard_normal(len(x0)) * obs.sigma_x_um / 1000,
                                y0 + rng.standard_normal(len(x0)) * obs.sigma_y_um / 1000,
                                obs.sigma_x_um, obs.sigma_y_um, obs.e)
        f = adjust.fit_plate(o, fit.params, fit.parity, fit.R_cm, terms=fit.terms, used=fit.used, robust=False)
        d = directions.measure(directions.OrientedPlate(**{**p0.__dict__, "params": f.params}), xt, yt)
        dz = (np.remainder(d.ra_deg - ref.ra_deg + 180, 360) - 180) * np.cos(np.radians(ref.dec_deg))
        errs.append(np.radians(np.c_[dz, d.dec_deg - ref.dec_deg]))
    errs = np.array(errs)
    reported = ref.orientation_blocks("radec") / fit.variance_factor
    z = np.array([whitened(e, reported) for e in errs])
    emp = errs.std(axis=0) * directions.RAD2AS
    rep = np.sqrt(np.c_[reported[:, 0, 0], reported[:, 1, 1]]) * directions.RAD2AS
    print(f"re-simulated plates ({name}, {n_runs} runs, 20 fixed targets): orientation part whitened RMS "
          f"{np.sqrt(np.mean(z**2)):.3f}; spread / reported per target {np.min(emp / rep):.2f} .. "
          f"{np.max(emp / rep):.2f}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100_000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--folds", type=int, default=5)
    ap.add_argument("--resim", type=int, default=200)
    ap.add_argument("--work", help="working folder (default: a temporary one)")
    args = ap.parse_args()
    rng = np.random.default_rng(1)
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(args.work or tmp)
        simulate_series("configs/series/test-small.yaml", work / "data")
        red = reduce_plate(work / "data" / "plates" / "ts-004.fits")
        folder = write_reduction(red, work / "out")
        speed(folder, args.n, args.repeat, rng)
        folds(work / "data", ["ts-001", "ts-002", "ts-003"], args.folds, rng)
        resimulated(work / "data", "ts-001", args.resim, rng)


if __name__ == "__main__":
    main()
