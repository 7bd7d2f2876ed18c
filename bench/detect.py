"""Benchmark: pipeline.detect.detect_stars against sep on one simulated scan.

    python bench/detect.py                      # 4000^2, ~2000 stars
    python bench/detect.py --size 7200 --stars 3000 --negative

The scan: pixel-integrated Gaussian stars (FWHM ``--fwhm`` px) at random
sub-pixel positions, fluxes log-uniform in matched-filter S/N from 5 to
``--snr-max``, a fog gradient, background-limited Gaussian noise, 16-bit,
clipped at ``--saturation``; optionally a negative (dark stars on bright,
a linear inversion of the counts, so measured with ``scale="linear"``).
sep (``pip install sep==1.4.1``, the ``bench`` extra) runs Background +
extract (matched Gaussian filter of the true FWHM, the same threshold) +
winpos; it is given the bright-on-dark float32 image (the flip is not timed
for it). Both are matched to the truth within 1.5 px.

The Cramer-Rao bound of a coordinate for a Gaussian star (std s px, flux F)
on background-limited white noise sigma per pixel is
``sqrt(8 pi) s^2 sigma / F = sqrt(2) s / SNR`` with ``SNR = F / (sqrt(4 pi) s sigma)``
the matched-filter signal-to-noise ratio; pixel integration is allowed for
by ``s^2 -> s^2 + 1/12``.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree
from scipy.special import erf

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import pipeline  # noqa: E402,F401  (IERS settings first)
from pipeline.detect import detect_stars  # noqa: E402

SNR_BINS = ((10, 20), (40, 80), (200, 400))


def simulate_scan(size, n_stars, fwhm_px, noise, sky, snr_max, saturation, seed, negative):
    """A 16-bit scan with known star positions; returns (image, x, y, flux, snr, s_px)."""
    rng = np.random.default_rng(seed)
    s = fwhm_px / 2.3548
    margin = 12
    x = rng.uniform(margin, size - 1 - margin, n_stars)
    y = rng.uniform(margin, size - 1 - margin, n_stars)
    snr = 10 ** rng.uniform(np.log10(5.0), np.log10(snr_max), n_stars)
    flux = snr * noise * np.sqrt(4 * np.pi) * s
    img = rng.normal(0.0, noise, (size, size)).astype(np.float32)
    # Fog: a gentle tilt and a broad bump, a few hundred counts over the scan.
    ramp = np.linspace(-1.0, 1.0, size, dtype=np.float32)
    img += np.float32(sky) + np.float32(8 * noise) * ramp[None, :] + np.float32(4 * noise) * ramp[:, None] ** 2
    h = int(np.ceil(5 * s)) + 1
    off = np.arange(-h, h + 1)
    c0 = np.rint(x).astype(int)
    r0 = np.rint(y).astype(int)
    cc = c0[:, None] + off[None, :]
    rr = r0[:, None] + off[None, :]
    s2 = np.sqrt(2.0) * s
    gx = 0.5 * (erf((cc + 0.5 - x[:, None]) / s2) - erf((cc - 0.5 - x[:, None]) / s2))
    gy = 0.5 * (erf((rr + 0.5 - y[:, None]) / s2) - erf((rr - 0.5 - y[:, None]) / s2))
    stamps = (flux[:, None, None] * gy[:, :, None] * gx[:, None, :]).astype(np.float32)
    np.add.at(img, (np.broadcast_to(rr[:, :, None], stamps.shape), np.broadcast_to(cc[:, None, :], stamps.shape)),
              stamps)
    np.minimum(img, saturation, out=img)
    if negative:
        # Transmission: the sky bright, clipped cores flat at the darkest level.
        img = np.float32(saturation + 0.1 * sky) - img
    img = np.clip(np.rint(img), 0, 65535).astype(np.uint16)
    return img, x, y, flux, snr, s


def run_sep(img_bright, fwhm_px, thresh):
    """sep.Background + extract + winpos; returns (seconds, x, y, winpos flags).

    The Gaussian filter kernel has the true FWHM; sep's 'conv' threshold is
    in units of the unfiltered pixel noise, so it is scaled by the kernel's
    noise gain sqrt(sum k^2) / sum k to mean the same matched-filter S/N as
    ours. (sep's 'matched' mode needs a full noise map and is ~10x slower.)
    """
    import sep

    s = fwhm_px / 2.3548
    r = int(np.ceil(3.0 * s))
    k1 = np.exp(-0.5 * (np.arange(-r, r + 1) / s) ** 2)
    kernel = np.outer(k1, k1).astype(np.float32)
    gain = float(np.sqrt((kernel ** 2).sum()) / kernel.sum())
    t0 = time.perf_counter()
    data = np.ascontiguousarray(img_bright, dtype=np.float32)
    bkg = sep.Background(data, bw=64, bh=64, fw=3, fh=3)
    bkg.subfrom(data)
    for pixstack in (300000, 3000000, 30000000):
        sep.set_extract_pixstack(pixstack)
        try:
            objs = sep.extract(data, thresh * gain, err=bkg.globalrms, minarea=5,
                               filter_kernel=kernel, filter_type="conv")
            break
        except Exception:  # noqa: BLE001 - sep signals a full pixel stack this way
            if pixstack == 30000000:
                raise
    xw, yw, flag = sep.winpos(data, objs["x"], objs["y"], np.full(len(objs), s))
    dt = time.perf_counter() - t0
    return dt, np.asarray(xw), np.asarray(yw), flag


def score(col, row, x, y, snr, crb, isolated, valid=None):
    """Completeness, spurious fraction and per-bin RMS and RMS/CRB (per coordinate).

    Completeness counts every star; the RMS only the ``isolated`` ones (no
    other star within 4 FWHM), since neither code deblends unresolved pairs.
    """
    if valid is None:
        valid = np.ones(col.size, dtype=bool)
    col, row = col[valid], row[valid]
    d, j = cKDTree(np.column_stack([col, row])).query(np.column_stack([x, y]))
    found = d < 1.5
    matched = np.zeros(col.size, dtype=bool)
    matched[j[found]] = True
    res = {"complete_snr10": float(found[snr > 10].mean()),
           "spurious": float((~matched).sum() / max(col.size, 1))}
    ex = col[j] - x
    ey = row[j] - y
    for lo, hi in SNR_BINS:
        m = found & isolated & (snr >= lo) & (snr < hi)
        if m.sum() < 5:
            res[f"{lo}-{hi}"] = (int(m.sum()), np.nan, np.nan)
            continue
        e = np.concatenate([ex[m], ey[m]])
        c = np.concatenate([crb[m], crb[m]])
        res[f"{lo}-{hi}"] = (int(m.sum()), float(np.sqrt(np.mean(e ** 2))), float(np.sqrt(np.mean((e / c) ** 2))))
    return res


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=4000, help="scan side, pixels (default 4000)")
    ap.add_argument("--stars", type=int, default=2000)
    ap.add_argument("--fwhm", type=float, default=3.0, help="stellar FWHM, px")
    ap.add_argument("--noise", type=float, default=20.0, help="sky noise per pixel, counts")
    ap.add_argument("--sky", type=float, default=3000.0)
    ap.add_argument("--snr-max", type=float, default=1000.0)
    ap.add_argument("--saturation", type=float, default=60000.0)
    ap.add_argument("--negative", action="store_true", help="dark stars on a bright sky")
    ap.add_argument("--threshold", type=float, default=5.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--no-sep", action="store_true", help="time the pipeline only")
    args = ap.parse_args(argv)

    t0 = time.perf_counter()
    img, x, y, flux, snr, s = simulate_scan(args.size, args.stars, args.fwhm, args.noise, args.sky,
                                            args.snr_max, args.saturation, args.seed, args.negative)
    print(f"simulated {args.size}x{args.size} uint16 scan, {args.stars} stars, FWHM {args.fwhm} px "
          f"({'negative' if args.negative else 'positive'}) in {time.perf_counter() - t0:.1f} s")
    s_eff = np.sqrt(s ** 2 + 1.0 / 12.0)
    crb = np.sqrt(8 * np.pi) * s_eff ** 2 * args.noise / flux
    mpix = args.size ** 2 / 1e6
    dnn = cKDTree(np.column_stack([x, y])).query(np.column_stack([x, y]), k=2)[0][:, 1]
    isolated = dnn > 4.0 * args.fwhm

    t0 = time.perf_counter()
    # The simulated negative is a linear inversion of the counts (not a
    # transmission scan), so both codes measure on the linear scale.
    tab = detect_stars(img, pixsize_um=25.0, threshold_sigma=args.threshold, scale="linear")
    t_ours = time.perf_counter() - t0
    good = ~np.asarray(tab["artefact"])
    ours = score(np.asarray(tab["col"]), np.asarray(tab["row"]), x, y, snr, crb, isolated, good)
    print(f"pipeline: {t_ours:.2f} s, {mpix / t_ours:.1f} Mpix/s, {len(tab)} sources "
          f"(polarity {tab.meta['polarity']}, kernel FWHM {tab.meta['fwhm_kernel_px']:.2f} px)")
    rows = [("pipeline", ours)]
    if not args.no_sep:
        try:
            import sep  # noqa: F401
        except ImportError:
            print("sep not installed (pip install sep==1.4.1); pipeline only")
        else:
            bright = img.astype(np.float32)
            if args.negative:
                bright = np.float32(args.saturation + 0.1 * args.sky) - bright
            t_sep, xs, ys, flag = run_sep(bright, args.fwhm, args.threshold)
            sepr = score(xs, ys, x, y, snr, crb, isolated)
            print(f"sep:      {t_sep:.2f} s, {mpix / t_sep:.1f} Mpix/s, {xs.size} sources")
            print(f"time ratio pipeline / sep = {t_ours / t_sep:.2f}")
            rows.append(("sep", sepr))
    print(f"{'':10s} {'complete':>9s} {'spurious':>9s} " + " ".join(
        f"{f'S/N {lo}-{hi}: n rms_px rms/CRB':>34s}" for lo, hi in SNR_BINS))
    for name, r in rows:
        cells = " ".join(f"{r[f'{lo}-{hi}'][0]:>14d} {r[f'{lo}-{hi}'][1]:9.4f} {r[f'{lo}-{hi}'][2]:9.3f}"
                         for lo, hi in SNR_BINS)
        print(f"{name:10s} {r['complete_snr10']:9.4f} {r['spurious']:9.4f} {cells}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
