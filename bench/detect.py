"""Benchmark: pipeline.detect against sep on simulated 16-bit scans (speed, memory, precision).

    python bench/detect.py                      # 4000^2 speed scan + 4000^2 precision scan (~1 min)
    python bench/detect.py --size 12000         # a 12,000^2 speed scan as well
    python bench/detect.py --size 20000         # 20,000^2: peak RSS of the memory-mapped run
    python bench/detect.py --size 4000 --no-precision --no-sep
    python bench/detect.py --opencv-only        # our filter and labels against OpenCV's, one tile
    python bench/detect.py --margin 9200        # a 9,200^2 negative with a 2 mm unexposed margin:
                                                # kept detections that are no star (docs/detect.md)
    python bench/detect.py --margin 9200 --pipeline DIR   # the same with the pipeline package of DIR

Scans are written once as FITS (16-bit, BZERO = 32768, as scanners write
them) under ``bench/out/`` (gitignored) and reused; each is generated strip
by strip, so even the 20,000^2 one needs little memory. The pipeline runs in
a fresh process on the memory-mapped file (:func:`pipeline.detect.open_fits_memmap`,
scaled tile by tile), so its peak resident memory is its own; sep runs in
another process on the image loaded as float32 (loading not timed), with
``sep.Background`` + ``sep.extract`` (matched Gaussian of the true FWHM, the
same threshold) + ``sep.winpos``.

Speed scans: pixel-integrated Gaussian stars (FWHM 3 px) at random positions,
125 per megapixel, matched-filter S/N log-uniform 5..1000, a fog gradient,
Gaussian sky noise, clipped at 60,000. Precision scan: 9,000 stars on a
jittered grid (isolated by construction), 3,000 in each S/N bin 10-20, 40-80,
200-400, so that RMS/CRB per bin is known to ~1 %.

The Cramer-Rao bound of a coordinate for a Gaussian star (std s px, flux F)
on background-limited white noise sigma per pixel is
``sqrt(8 pi) s^2 sigma / F = sqrt(2) s / SNR`` with ``SNR = F / (sqrt(4 pi) s sigma)``
the matched-filter signal-to-noise ratio; pixel integration is allowed for
by ``s^2 -> s^2 + 1/12`` (docs/detect.md).
"""
from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import resource
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree
from scipy.special import erf

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
OUT = ROOT / "bench" / "out"
SNR_BINS = ((10, 20), (40, 80), (200, 400))
FWHM, NOISE, SKY, SAT = 3.0, 20.0, 3000.0, 60000.0
DENSITY_PER_MPX = 125


def _truth_speed(size, n_stars, seed):
    rng = np.random.default_rng(seed)
    x = rng.uniform(12, size - 13, n_stars)
    y = rng.uniform(12, size - 13, n_stars)
    snr = 10 ** rng.uniform(np.log10(5.0), np.log10(1000.0), n_stars)
    return x, y, snr


def _truth_precision(size, n_per_bin, seed):
    rng = np.random.default_rng(seed)
    n = 3 * n_per_bin
    side = int(np.ceil(np.sqrt(n)))
    g = np.linspace(20, size - 21, side)
    X, Y = np.meshgrid(g, g)
    x = X.ravel()[:n] + rng.uniform(-4, 4, n)
    y = Y.ravel()[:n] + rng.uniform(-4, 4, n)
    snr = np.concatenate([10 ** rng.uniform(np.log10(lo), np.log10(hi), n_per_bin) for lo, hi in SNR_BINS])
    rng.shuffle(snr)
    return x, y, snr


def write_scan(path, size, x, y, snr, seed, strip=1024):
    """A 16-bit FITS scan (BZERO 32768) with the given stars, written strip by strip."""
    from astropy.io import fits

    rng = np.random.default_rng(seed + 1000)
    s = FWHM / 2.3548
    flux = snr * NOISE * np.sqrt(4 * np.pi) * s
    h = int(np.ceil(5 * s)) + 1
    off = np.arange(-h, h + 1)
    hdr = fits.Header()
    hdr["SIMPLE"], hdr["BITPIX"], hdr["NAXIS"] = True, 16, 2
    hdr["NAXIS1"], hdr["NAXIS2"] = size, size
    hdr["BZERO"], hdr["BSCALE"] = 32768, 1
    hdr["PIXSIZE1"], hdr["PIXSIZE2"] = 25.0, 25.0
    tmp = path.with_suffix(".part")
    ramp_c = np.linspace(-1.0, 1.0, size, dtype=np.float32)
    order = np.argsort(y)
    ys = y[order]
    with open(tmp, "wb") as fh:
        fh.write(hdr.tostring().encode("ascii"))
        for r0 in range(0, size, strip):
            r1 = min(r0 + strip, size)
            img = rng.standard_normal((r1 - r0, size), dtype=np.float32)
            img *= np.float32(NOISE)
            ramp_r = np.linspace(-1.0, 1.0, size, dtype=np.float32)[r0:r1]
            img += np.float32(SKY) + np.float32(8 * NOISE) * ramp_c[None, :]
            img += (np.float32(4 * NOISE) * ramp_r ** 2)[:, None]
            a, b = np.searchsorted(ys, [r0 - h - 1, r1 + h + 1])
            k = order[a:b]
            if k.size:
                c0, rr0 = np.rint(x[k]).astype(int), np.rint(y[k]).astype(int)
                cc, rr = c0[:, None] + off, rr0[:, None] + off
                q = np.sqrt(2.0) * s
                gx = 0.5 * (erf((cc + 0.5 - x[k, None]) / q) - erf((cc - 0.5 - x[k, None]) / q))
                gy = 0.5 * (erf((rr + 0.5 - y[k, None]) / q) - erf((rr - 0.5 - y[k, None]) / q))
                st = (flux[k, None, None] * gy[:, :, None] * gx[:, None, :]).astype(np.float32)
                R = np.broadcast_to(rr[:, :, None], st.shape) - r0
                C = np.broadcast_to(cc[:, None, :], st.shape)
                inside = (R >= 0) & (R < r1 - r0)
                np.add.at(img, (R[inside], C[inside]), st[inside])
            np.minimum(img, np.float32(SAT), out=img)
            np.rint(img, out=img)
            np.clip(img, 0, 65535, out=img)
            fh.write((img.astype(np.int32) - 32768).astype(">i2").tobytes())
        pad = (-fh.tell()) % 2880
        fh.write(b"\0" * pad)
    os.replace(tmp, path)


def get_scan(kind, size, seed):
    """Path and truth (x, y, snr) of a cached scan, generated if absent."""
    OUT.mkdir(parents=True, exist_ok=True)
    if kind == "speed":
        n = int(DENSITY_PER_MPX * size * size / 1e6)
        x, y, snr = _truth_speed(size, n, seed)
    else:
        x, y, snr = _truth_precision(size, 3000, seed)
    path = OUT / f"detect_{kind}_{size}_s{seed}.fits"
    if not path.exists():
        t0 = time.perf_counter()
        write_scan(path, size, x, y, snr, seed)
        print(f"wrote {path.name} ({size}x{size}, {x.size} stars) in {time.perf_counter() - t0:.1f} s")
    return path, x, y, snr


def _peak_rss_mb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def job_pipeline(path, workers):
    """In a fresh process: bare pass, then detect_stars on the memory-mapped scan."""
    import pipeline  # noqa: F401  (IERS settings)
    from pipeline.detect import detect_stars, open_fits_memmap

    img, _ = open_fits_memmap(path)
    rss0 = _peak_rss_mb()
    # One bare pass: read and convert every pixel once (the floor of any reader of this file).
    t0 = time.perf_counter()
    for r0 in range(0, img.shape[0], 512):
        img[r0:r0 + 512].max()
    t_bare = time.perf_counter() - t0
    t0, c0 = time.perf_counter(), time.process_time()
    tab = detect_stars(img, pixsize_um=25.0, scale="linear", workers=workers)
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    good = ~np.asarray(tab["artefact"])
    return dict(seconds=dt, cpu=cpu, bare=t_bare, rss_mb=_peak_rss_mb(), rss_start_mb=rss0,
                col=np.asarray(tab["col"])[good], row=np.asarray(tab["row"])[good], n=len(tab),
                tiles=tab.meta["tiles"], workers=tab.meta["workers"])


def job_sep(path):
    """In a fresh process: sep.Background + extract + winpos on the scan as float32 (loading not timed)."""
    import sep
    from astropy.io import fits

    data = np.ascontiguousarray(fits.getdata(path), dtype=np.float32)
    s = FWHM / 2.3548
    r = int(np.ceil(3.0 * s))
    k1 = np.exp(-0.5 * (np.arange(-r, r + 1) / s) ** 2)
    kernel = np.outer(k1, k1).astype(np.float32)
    # sep's 'conv' threshold is in unfiltered-noise units: scale by the kernel's noise gain.
    gain = float(np.sqrt((kernel ** 2).sum()) / kernel.sum())
    t0, c0 = time.perf_counter(), time.process_time()
    bkg = sep.Background(data, bw=64, bh=64, fw=3, fh=3)
    bkg.subfrom(data)
    for pixstack in (300000, 3000000, 30000000, 300000000):
        sep.set_extract_pixstack(pixstack)
        try:
            objs = sep.extract(data, 5.0 * gain, err=bkg.globalrms, minarea=5,
                               filter_kernel=kernel, filter_type="conv")
            break
        except Exception:  # noqa: BLE001 - sep signals a full pixel stack this way
            if pixstack == 300000000:
                raise
    xw, yw, _ = sep.winpos(data, objs["x"], objs["y"], np.full(len(objs), s))
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    return dict(seconds=dt, cpu=cpu, col=np.asarray(xw), row=np.asarray(yw), n=len(objs))


def _run_child(fn, *args):
    ctx = mp.get_context("spawn")
    with ctx.Pool(1) as pool:
        return pool.apply(fn, args)


def score(col, row, x, y, snr, isolated):
    """Completeness at S/N > 10, spurious fraction, and per S/N bin (n, RMS px, RMS/CRB) per coordinate."""
    s_eff = np.sqrt((FWHM / 2.3548) ** 2 + 1.0 / 12.0)
    flux = snr * NOISE * np.sqrt(4 * np.pi) * (FWHM / 2.3548)
    crb = np.sqrt(8 * np.pi) * s_eff ** 2 * NOISE / flux
    d, j = cKDTree(np.column_stack([col, row])).query(np.column_stack([x, y]))
    found = d < 1.5
    matched = np.zeros(col.size, dtype=bool)
    matched[j[found]] = True
    res = {"complete_snr10": float(found[snr > 10].mean()),
           "complete_10_20": float(found[(snr > 10) & (snr < 20)].mean()),
           "spurious": float((~matched).sum() / max(col.size, 1))}
    ex, ey = col[j] - x, row[j] - y
    for lo, hi in SNR_BINS:
        m = found & isolated & (snr >= lo) & (snr < hi)
        if m.sum() < 5:
            res[f"{lo}-{hi}"] = (int(m.sum()), np.nan, np.nan, np.nan)
            continue
        e = np.concatenate([ex[m], ey[m]])
        c = np.concatenate([crb[m], crb[m]])
        ratio = float(np.sqrt(np.mean((e / c) ** 2)))
        # Relative standard error of an RMS from 2m roughly Gaussian values: 1 / sqrt(4 m).
        res[f"{lo}-{hi}"] = (int(m.sum()), float(np.sqrt(np.mean(e ** 2))), ratio, ratio / np.sqrt(4 * m.sum()))
    return res


def print_table(rows):
    print(f"{'':9s} {'complete':>8s} {'(10-20)':>8s} {'spurious':>8s} " + " ".join(
        f"{f'S/N {lo}-{hi}: n rms_px rms/CRB':>38s}" for lo, hi in SNR_BINS))
    for name, r in rows:
        cells = " ".join(f"{r[f'{lo}-{hi}'][0]:>11d} {r[f'{lo}-{hi}'][1]:8.4f} "
                         f"{r[f'{lo}-{hi}'][2]:7.3f}+-{r[f'{lo}-{hi}'][3]:.3f}" for lo, hi in SNR_BINS)
        print(f"{name:9s} {r['complete_snr10']:8.4f} {r['complete_10_20']:8.4f} {r['spurious']:8.4f} {cells}")


def run_one(kind, size, seed, use_sep, workers):
    path, x, y, snr = get_scan(kind, size, seed)
    dnn = cKDTree(np.column_stack([x, y])).query(np.column_stack([x, y]), k=2)[0][:, 1]
    isolated = dnn > 4.0 * FWHM
    mpix = size * size / 1e6
    load = os.getloadavg()
    ours = _run_child(job_pipeline, str(path), workers)
    print(f"\n{kind} scan {size}x{size} ({x.size} stars, {mpix:.0f} Mpx), load average {load[0]:.2f}:")
    print(f"  bare pass over the memory-mapped scan: {ours['bare']:.2f} s ({mpix / ours['bare']:.0f} Mpx/s)")
    print(f"  pipeline: {ours['seconds']:.2f} s wall, {ours['cpu']:.2f} s CPU, {mpix / ours['seconds']:.1f} Mpx/s, "
          f"{ours['n']} sources, {ours['tiles']} tiles on {ours['workers']} threads, "
          f"peak RSS {ours['rss_mb']:.0f} MB (after imports {ours['rss_start_mb']:.0f} MB)")
    rows = [("pipeline", score(ours["col"], ours["row"], x, y, snr, isolated))]
    if use_sep:
        sp = _run_child(job_sep, str(path))
        print(f"  sep:      {sp['seconds']:.2f} s wall, {sp['cpu']:.2f} s CPU, {mpix / sp['seconds']:.1f} Mpx/s, "
              f"{sp['n']} sources")
        print(f"  time ratio pipeline / sep = {ours['seconds'] / sp['seconds']:.2f} "
              f"(CPU {ours['cpu'] / sp['cpu']:.2f})")
        rows.append(("sep", score(sp["col"], sp["row"], x, y, snr, isolated)))
    print_table(rows)


def _best_of(fn, repeat):
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        res = fn()
        best = min(best, time.perf_counter() - t0)
    return best, res


def compare_opencv(side=2176, seed=1, repeat=5):
    """Our matched filter and sparse labelling against OpenCV's on one tile (2048 + 2 x 64 halo), one thread.

    The filter: :func:`pipeline.detect.segment.matched_filter` (blocks of 64
    rows converted to float32 inside the filter) against ``cv2.sepFilter2D``
    after converting the whole tile; the labels: ``label_sparse`` on the
    above-threshold pixels against ``cv2.connectedComponents`` (and
    ``connectedComponentsWithStats``) on a full-size mask. Prints the times,
    the ratios and the largest differences (the labels must be identical).
    """
    import cv2

    from pipeline.detect.segment import label_cv, label_sparse, matched_filter, matched_filter_cv

    cv2.setNumThreads(1)
    rng = np.random.default_rng(seed)
    n = int(DENSITY_PER_MPX * side * side / 1e6)
    img = SKY + NOISE * rng.standard_normal((side, side))
    s = FWHM / 2.3548
    x, y = rng.uniform(10, side - 10, n), rng.uniform(10, side - 10, n)
    flux = 10 ** rng.uniform(np.log10(5.0), np.log10(1000.0), n) * NOISE * np.sqrt(4 * np.pi) * s
    h = int(np.ceil(5 * s)) + 1
    off = np.arange(-h, h + 1)
    for xi, yi, fi in zip(x, y, flux):
        cs, rs = int(xi) + off, int(yi) + off
        q = np.sqrt(2.0) * s
        gx = 0.5 * (erf((cs + 0.5 - xi) / q) - erf((cs - 0.5 - xi) / q))
        gy = 0.5 * (erf((rs + 0.5 - yi) / q) - erf((rs - 0.5 - yi) / q))
        img[rs[:, None], cs[None, :]] += fi * gy[:, None] * gx[None, :]
    raw = np.clip(np.rint(img), 0, 65535).astype(np.uint16)

    def convert(win, out):
        np.multiply(win, np.float32(1.0), out=out, casting="unsafe")
        return out

    t_own, f_own = _best_of(lambda: matched_filter(raw, FWHM, convert=convert), repeat)
    t_cv, f_cv = _best_of(lambda: matched_filter_cv(raw, FWHM, convert=convert), repeat)
    rel = float(np.max(np.abs(f_cv - f_own)) / np.max(np.abs(f_own)))
    print(f"\nOpenCV on one {side}^2 tile (one thread, best of {repeat}), load average {os.getloadavg()[0]:.2f}:")
    print(f"  matched filter: ours {1e3 * t_own:.1f} ms, cv2.sepFilter2D {1e3 * t_cv:.1f} ms, "
          f"ratio ours/cv2 = {t_own / t_cv:.2f}; largest difference {rel:.1e} of the peak")
    gain = 0.25
    idx = np.flatnonzero(f_own > SKY + 5.0 * gain * NOISE)
    t_lab, (lab, n_lab) = _best_of(lambda: label_sparse(idx, side), repeat)
    t_lcv, (lab_cv, n_cv) = _best_of(lambda: label_cv(idx, (side, side)), repeat)

    def with_stats():
        mask = np.zeros((side, side), np.uint8)
        mask.reshape(-1)[idx] = 1
        return cv2.connectedComponentsWithStats(mask, connectivity=8, ltype=cv2.CV_32S)
    t_st, _ = _best_of(with_stats, repeat)
    same = n_lab == n_cv and np.array_equal(lab, lab_cv)
    print(f"  labels of {idx.size} pixels ({n_lab} components): ours {1e3 * t_lab:.2f} ms, "
          f"cv2.connectedComponents {1e3 * t_lcv:.2f} ms (ratio ours/cv2 = {t_lab / t_lcv:.2f}), "
          f"...WithStats {1e3 * t_st:.2f} ms; identical labels: {same}")
    return {"filter": (t_own, t_cv, rel), "label": (t_lab, t_lcv, t_st, same)}


def margin_scan(size, seed=11):
    """A ``size``^2 negative of 20 um with a 2 mm unexposed margin, vignetted (f = 77 mm at 9,200 px),
    1,486 stars per 85 Mpx of mag 7-13.5 (limit 12), 12 dust specks and a hair; cached in bench/out/."""
    path = OUT / f"margin_{size}_{seed}.npz"
    if path.exists():
        return path
    import copy
    from pipeline.simulate import image
    from pipeline.simulate.config import DEFAULTS
    cfg = copy.deepcopy(DEFAULTS["image"])
    cfg.update(pixel_size_um=20.0, fog_density=[0.7, 0.05], vignetting_focal_mm=76.7 * size / 9200,
               grain_exponent=-1.0, dust=12, hairs=1, margin_mm=2.0)
    rng = np.random.default_rng(seed)
    side_mm = size * 0.02 - 4.0
    n = int(round(1486 * (size / 9200) ** 2))
    x = rng.uniform(-side_mm / 2, side_mm / 2, n)
    y = rng.uniform(-side_mm / 2, side_mm / 2, n)
    mag = rng.uniform(7.0, 13.5, n)
    t0 = time.perf_counter()
    counts, info = image.render_plate(x, y, mag, (side_mm, side_mm), 12.0, cfg, rng)
    col, row = image.mm_to_pixel(x, y, counts.shape, 20.0)
    OUT.mkdir(parents=True, exist_ok=True)
    np.savez(path, counts=counts, col=col, row=row, mag=mag)
    print(f"rendered {counts.shape[0]}^2 with a 2 mm margin in {time.perf_counter() - t0:.1f} s")
    return path


_MARGIN_JOB = """
import sys, time
import numpy as np
from scipy.spatial import cKDTree
sys.path.insert(0, sys.argv[1])
from pipeline.detect import detect_stars
import pipeline.detect
d = np.load(sys.argv[2])
counts, col, row, mag = d["counts"], d["col"], d["row"], d["mag"]
t0 = time.perf_counter()
tab = detect_stars(counts, pixsize_um=20.0, polarity="auto")
dt = time.perf_counter() - t0
kept = ~np.asarray(tab["artefact"]) & ~np.asarray(tab["edge"])
dist, _ = cKDTree(np.column_stack([col, row])).query(np.column_stack([tab["col"], tab["row"]]))
bad = kept & (dist >= 3.0)
n = counts.shape[0]
c, r = np.asarray(tab["col"]), np.asarray(tab["row"])
e_mm = np.minimum.reduce([c, r, n - 1 - c, n - 1 - r]) * 0.02
dd, _ = cKDTree(np.column_stack([c[kept], r[kept]])).query(np.column_stack([col, row]))
ec = np.minimum.reduce([col, row, n - 1 - col, n - 1 - row]) * 0.02
inner = (ec > 3.0) & (mag < 11.0)
print(f"pipeline {pipeline.detect.__file__}: polarity {tab.meta['polarity']}, {dt:.1f} s; kept {kept.sum()}, "
      f"no star {bad.sum()} ({100 * bad.sum() / max(kept.sum(), 1):.1f} %), of them within 2.5 mm of the scan's "
      f"edge {(bad & (e_mm < 2.5)).sum()} (median snr {np.median(np.asarray(tab['snr'])[bad]) if bad.any() else float('nan'):.1f}); "
      f"found of mag < 11 at least 1 mm inside the format {np.mean(dd[inner] < 3):.4f}")
"""


def run_margin(size, pipeline_dir=None):
    """Detect on the margin scan in a fresh process with the pipeline package of ``pipeline_dir``."""
    import subprocess
    path = margin_scan(size)
    subprocess.run([sys.executable, "-c", _MARGIN_JOB, str(pipeline_dir or ROOT), str(path)], check=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, nargs="+", default=[4000],
                    help="speed-scan sides, pixels (default 4000; 12000 and 20000 for the big ones)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--workers", type=int, default=None, help="pipeline threads (default 2)")
    ap.add_argument("--no-sep", action="store_true", help="time the pipeline only")
    ap.add_argument("--no-precision", action="store_true", help="skip the 4000^2 precision scan")
    ap.add_argument("--opencv-only", action="store_true",
                    help="only the comparison of our filter and labelling with OpenCV's")
    ap.add_argument("--margin", type=int, default=None, metavar="SIZE",
                    help="only the margin scan of SIZE^2 pixels (spurious detections)")
    ap.add_argument("--pipeline", default=None, help="with --margin: the folder whose pipeline package to run")
    args = ap.parse_args(argv)
    if args.margin:
        run_margin(args.margin, args.pipeline)
        return 0
    compare_opencv()
    if args.opencv_only:
        return 0
    use_sep = not args.no_sep
    if use_sep:
        try:
            import sep  # noqa: F401
        except ImportError:
            print("sep not installed (pip install sep==1.4.1); pipeline only")
            use_sep = False
    for size in args.size:
        run_one("speed", size, args.seed, use_sep, args.workers)
    if not args.no_precision:
        run_one("precision", 4000, args.seed, use_sep, args.workers)
    return 0


if __name__ == "__main__":
    sys.exit(main())
