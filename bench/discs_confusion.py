"""A confusion term for saturated discs from the catalogue's neighbours: the predicted shift's square added.

    .venv/bin/python bench/discs_confusion.py 3 4 5 6             # the grid of variants (--mc: with the term
                                                                  # for the prediction's own noise too)
    .venv/bin/python bench/discs_confusion.py --only num-in3-10.5:isomax:1 7 8 9 10

A prototype outside the package (docs/detect.md, "Large discs: errors that mean something"): a star inside
a disc moves the disc's contour by a shift that no contour reveals. A reduction that knows the catalogue's
stars about each disc (after identification, a deep catalogue) can predict that shift; here it is not
subtracted, its square is added to the disc's variance (per coordinate):

    sub:     the shift subtracted, ``x - k p_x``, the detector's sigma kept (with the median offsets before
             and after: how much of the offset the prediction explains)
    comp:    sigma_x^2 = sigma_det^2 + (k p_x)^2 + var_mc(p_x)
    iso:     sigma_x^2 = sigma_det^2 + (k^2 |p|^2 + var_mc(p_x) + var_mc(p_y)) / 2
    compmax, isomax: the same with max(sigma_det^2, ...) in place of the sum

``p`` the predicted shift (col, row), ``var_mc`` its variance over N_MC redraws of the catalogue's
magnitudes with their 0.2 mag of noise (the variants marked ``mc``; 0 otherwise).

The catalogue: the rendered stars of ``tests/detect/test_saturated.old_plate(seed)`` (col, row; magnitudes
with N(0, 0.2 mag) of noise, rng 1000 + seed). The detection: ``detect_stars`` on the plate, matched to the
catalogue discs as ``bench/discs_large.py`` does (kept detections within 3 px; cached per seed under
``--cache``). What the model takes from the detection table: each disc's ``fwhm_px`` (for discs: the
diameter at half the top) and ``sigma_x_um``, the meta's ``fwhm_kernel_px``, and, over all matched discs, the
line ``R = a + b mag`` of half-top radius against catalogue magnitude (3-sigma clipped), whose slope gives
the halo scale ``h = -b / (0.4 ln 10)`` and whose value ``R(m_j)`` at a neighbour's magnitude its wing at the
disc's half-top level (``exp((R(m_j) - r) / h)`` in units of the level). No simulator setting is used.

Predictors ``PRED-MARGIN[-MAGCUT]`` of the shift ``p`` of disc i (companions j at offsets ``s_j`` taken from
the catalogue positions; MAGCUT: only companions brighter than that catalogue magnitude):

* ``lin``: the small-eps first harmonic ``sum_j 2 h eps_j I1(s_j / h)`` along ``s_j``, ``eps_j`` the
  wing ratio ``10^(-0.4 (m_j - m_i))``;
* ``num``: the contour of ``exp((R_i - |x|) / h) + sum_j exp((R(m_j) - |x - s_j|) / h) = 1`` cast along 72
  rays within +-(3 + kernel FWHM) of the radius, as the detector does (the outermost crossing; a ray still
  above the level at the window's end, a merged neighbour's disc, left out), the detector's model
  ``R + a cos + b sin + c cos 2 + d sin 2`` fitted with its 3-sigma clipping (the plate's contour noise per
  ray, the lower quartile of ``sigma_det sqrt(n_eff / 2)``, in quadrature with the model's robust sigma),
  the centre moved by ``(a, b)`` over five passes; ``R_i`` set so that the model's radius is the measured
  one.

Margins: ``in3`` companions more than 3 px inside the measured half-top contour (``s_j < R - 3``), ``inh``
more than ``INSIDE_H`` halo scales inside (``s_j < R - INSIDE_H h``), ``rim3``
within ``R + 3``, ``wide`` all whose wing at the nearest point of the rim moves the contour by more than
0.005 px (``s_j < R + R(m_j) + h ln(h / 0.005)``).

Fixed on seeds 3-6 first: ``num-in3-10.5:isomax:1``, i.e.
``sigma_x^2 = sigma_y^2 = max(sigma_det^2, |p|^2 / 2)`` with ``p`` from the numerical contour of the
catalogue's stars brighter than 10.5 more than 3 px inside the disc's half-top contour. The pipeline's
(FIXED, pipeline/disc_halos.py) has no magnitude cut and the margin ``inh``: companions more than
``INSIDE_H`` halo scales inside; the contour model is the pipeline's ``contour_shift_px``.
"""
import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT), str(ROOT / "tests"), str(ROOT / "bench")]

import numpy as np  # noqa: E402
from scipy.special import i1  # noqa: E402

from discs_large import blended, match  # noqa: E402
from pipeline.detect.disc import edge_window_px  # noqa: E402
from pipeline.disc_halos import INSIDE_H, contour_noise_px, contour_shift_px, halo_line  # noqa: E402
from detect.test_saturated import N_CAT, PIX_UM, _isolated, old_plate  # noqa: E402

MAG_NOISE = 0.2
N_MC = 20
WIDE_PX = 0.005
FIXED = ("num-inh", "isomax", 1.0, False)     # the pipeline's (pipeline/disc_halos.py)
PREDICTORS = ("lin-rim3", "lin-in3", "num-in3", "num-inh", "num-rim3", "num-wide",
              "lin-in3-10.5", "num-in3-10.5", "num-rim3-10.5", "num-wide-10.5")


def plate(seed, cache):
    """The plate's truth and the detection's disc columns, detected once per seed (``cache``: a directory)."""
    f = Path(cache) / f"seed{seed}.npz"
    if f.exists():
        z = np.load(f)
        return {k: z[k] for k in z.files}
    from pipeline.detect import detect_stars
    counts, col, row, mag, info = old_plate(seed)
    tab = detect_stars(counts, pixsize_um=PIX_UM, polarity="auto")
    out = {"col": col, "row": row, "mag": mag, "disc_px": info["disc_px"],
           "fwhm_kernel_px": np.array(float(tab.meta["fwhm_kernel_px"]))}
    for c in ("col", "row", "sigma_x_um", "sigma_y_um", "fwhm_px", "peak", "saturated", "artefact", "edge"):
        out["t_" + c] = np.asarray(tab[c])
    Path(cache).mkdir(parents=True, exist_ok=True)
    np.savez(f, **out)
    return out


class Tab(dict):
    """The cached columns as a table ``match`` can read."""


def table(z):
    return Tab({c[2:]: z[c] for c in z if c.startswith("t_")})


def lin_shift(h, eps, sj):
    s = np.hypot(sj[:, 0], sj[:, 1])
    if s.size == 0:
        return np.zeros(2)
    amp = 2.0 * h * eps * i1(s / h)
    with np.errstate(invalid="ignore", divide="ignore"):
        u = np.where(s[:, None] > 0, sj / np.maximum(s, 1e-9)[:, None], 0.0)
    return (amp[:, None] * u).sum(axis=0)


def predict(z, m, jj, mag_cat, predictor, margin, mag_cut=np.inf, rng=None, n_mc=0):
    """Predicted shifts (n_matched, 2) and, with ``n_mc``, their variance per coordinate over magnitude redraws."""
    col, row = z["col"], z["row"]
    R_meas = np.where(z["t_saturated"][jj], z["t_fwhm_px"][jj] / 2.0, np.nan)   # a Gaussian fit's is no disc's
    line = halo_line(R_meas, mag_cat[:N_CAT][m])
    a, b, h = line.a_px, line.b_px_per_mag, line.h_px
    sig = z["t_sigma_x_um"][jj] / PIX_UM
    w = edge_window_px(float(z["fwhm_kernel_px"]))
    s_noise = contour_noise_px(sig, R_meas)
    idx = np.flatnonzero(m)
    p = np.zeros((idx.size, 2))
    var = np.zeros((idx.size, 2))
    n_fail = 0
    draws = [mag_cat] + [mag_cat + rng.normal(0.0, MAG_NOISE, mag_cat.size) for _ in range(n_mc)]
    for n, i in enumerate(idx):
        if not np.isfinite(R_meas[n]):
            continue                      # matched to a detection not measured as a disc: no prediction
        d = np.hypot(col - col[i], row - row[i])
        others = np.flatnonzero(d > 0)
        est = []
        for mg in draws:
            rj = a + b * mg[others]
            if margin == "rim3":
                near = d[others] < R_meas[n] + 3.0
            elif margin == "in3":
                near = d[others] < R_meas[n] - 3.0
            elif margin == "inh":     # the pipeline's (pipeline/disc_halos.py): INSIDE_H halo scales inside
                near = d[others] < R_meas[n] - INSIDE_H * h
            else:
                near = d[others] < R_meas[n] + rj + h * np.log(h / WIDE_PX)
            near &= mg[others] < mag_cut
            o = others[near]
            sj = np.column_stack([col[o] - col[i], row[o] - row[i]])
            if predictor == "lin":
                est.append(lin_shift(h, 10.0 ** (-0.4 * (mg[o] - mg[i])), sj))
            else:
                est.append(contour_shift_px(R_meas[n], h, rj[near], sj, s_noise, w))
        est = np.array(est)
        if not np.all(np.isfinite(est[0])):
            n_fail += 1
            est[0] = 0.0
        p[n] = est[0]
        if n_mc:
            var[n] = np.nanvar(est[1:], axis=0)
    return p, var, h, n_fail


def vf(p, s):
    return np.mean(p[s] ** 2) if s.any() else np.nan


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("seeds", type=int, nargs="*", default=[3, 4, 5, 6])
    ap.add_argument("--cache", default="/tmp/discs_confusion")
    ap.add_argument("--only", help="one variant, predictor-margin:form:k[:mc], e.g. num-wide:comp:1.0:mc")
    ap.add_argument("--detect-only", action="store_true")
    ap.add_argument("--discs-only", action="store_true",
                    help="leave out matches to detections not measured as discs (not saturated: a Gaussian fit)")
    ap.add_argument("--mc", action="store_true", help="the grid with and without the magnitude-redraw term")
    args = ap.parse_args()
    if args.only:
        pm, form, k, *mc = args.only.split(":")
        variants = [(pm, form, float(k), bool(mc))]
    else:
        variants = [(pm, form, k, mc) for pm in PREDICTORS for form in ("comp", "iso", "compmax", "isomax")
                    for k in (1.0, 1.5, 2.0) for mc in ((False, True) if args.mc else (False,))]
    rows = {}
    for seed in args.seeds:
        t0 = time.perf_counter()
        z = plate(seed, args.cache)
        if args.detect_only:
            print(f"seed {seed}: detected ({time.perf_counter() - t0:.0f} s)", flush=True)
            continue
        col, row, mag, disc = z["col"], z["row"], z["mag"], z["disc_px"]
        tab = table(z)
        m, jj = match(tab, col, row)
        if args.discs_only:
            keep = tab["saturated"][jj] & np.isfinite(tab["fwhm_px"][jj])
            m[np.flatnonzero(m)[~keep]] = False
            jj = jj[keep]
        dxy = np.column_stack([tab["col"][jj] - col[:N_CAT][m], tab["row"][jj] - row[:N_CAT][m]])
        sdet = np.column_stack([tab["sigma_x_um"][jj], tab["sigma_y_um"][jj]]) / PIX_UM
        mag_cat = mag + np.random.default_rng(1000 + seed).normal(0.0, MAG_NOISE, mag.size)
        groups = {"all": np.ones(m.sum(), bool), "iso": _isolated(col, row, mag, disc)[m],
                  "unbl": ~blended(col, row, mag, disc)[m]}
        groups["blend"] = ~groups["unbl"]

        def line(p):
            g = {k: vf(p, np.r_[v, v]) for k, v in groups.items()}
            return g, np.max(np.abs(p))

        before = line(np.r_[dxy[:, 0] / sdet[:, 0], dxy[:, 1] / sdet[:, 1]])
        rows[("before", seed)] = before
        print(f"seed {seed}: {m.sum()} discs (isolated {groups['iso'].sum()}, unblended {groups['unbl'].sum()}, "
              f"blended {groups['blend'].sum()})", flush=True)
        for n in np.flatnonzero(~tab["saturated"][jj]):
            print(f"  catalogue star #{np.flatnonzero(m)[n]} (mag {mag[np.flatnonzero(m)[n]]:.2f}) matched to a detection "
                  f"not measured as a disc: offset {np.hypot(*dxy[n]):.2f} px, sigma {sdet[n, 0]:.3f} px, "
                  f"pull {np.max(np.abs(dxy[n] / sdet[n])):.0f}; without it, all before: "
                  f"{np.mean(np.r_[np.delete(dxy[:, 0] / sdet[:, 0], n), np.delete(dxy[:, 1] / sdet[:, 1], n)] ** 2):.2f}",
                  flush=True)
        preds = {}
        for pm in sorted({v[0] for v in variants}):
            for mc in sorted({v[3] for v in variants}):
                pred, margin, *cut = pm.split("-")
                preds[pm, mc] = predict(z, m, jj, mag_cat, pred, margin, float(cut[0]) if cut else np.inf,
                                        np.random.default_rng(2000 + seed), N_MC if mc else 0)
        for pm, form, k, mc in variants:
            p, var, h, n_fail = preds[pm, mc]
            if form == "sub":
                # the predicted shift taken out, the detector's errors kept: what the prediction explains
                res = dxy - k * p
                pull = np.r_[res[:, 0] / sdet[:, 0], res[:, 1] / sdet[:, 1]]
                rows[(pm, form, k, mc), seed] = line(pull) + (h, n_fail)
                med = lambda d, g: np.median(np.hypot(d[g, 0], d[g, 1]))  # noqa: E731
                print(f"  {pm}:sub:{k:g} median offset (px), before -> after: " + ", ".join(
                    f"{g} {med(dxy, groups[g]):.3f} -> {med(res, groups[g]):.3f}" for g in ("all", "unbl", "blend")),
                    flush=True)
                continue
            if form.startswith("comp"):
                c2 = (k * p) ** 2 + var
            else:
                c2 = np.repeat((k ** 2 * (p ** 2).sum(axis=1, keepdims=True) + var.sum(axis=1, keepdims=True)) / 2,
                               2, axis=1)
            s2 = np.maximum(sdet ** 2, c2) if form.endswith("max") else sdet ** 2 + c2
            pull = np.r_[dxy[:, 0] / np.sqrt(s2[:, 0]), dxy[:, 1] / np.sqrt(s2[:, 1])]
            rows[(pm, form, k, mc), seed] = line(pull) + (h, n_fail)
        print(f"  ({time.perf_counter() - t0:.0f} s)", flush=True)
    if args.detect_only:
        return
    seeds = args.seeds
    hdr = "variant".ljust(28) + "".join(f"| s{s}: all  iso  unbl blend max " for s in seeds)
    print(hdr)
    fmt = lambda r: f"| {r[0]['all']:5.2f} {r[0]['iso']:4.2f} {r[0]['unbl']:4.2f} {r[0]['blend']:5.2f} {r[1]:4.1f} "  # noqa: E731
    print("before".ljust(28) + "".join(fmt(rows["before", s]) for s in seeds))
    for v in variants:
        name = f"{v[0]}:{v[1]}:{v[2]:g}" + (":mc" if v[3] else "")
        print(name.ljust(28) + "".join(fmt(rows[v, s]) for s in seeds))
    print("h fitted (px): " + ", ".join(f"s{s} {rows[variants[0], s][2]:.2f}" for s in seeds))
    for pm in sorted({v[0] for v in variants}):
        v = next(v for v in variants if v[0] == pm)
        print(f"model failures (shift taken as 0), {pm}: " + ", ".join(f"s{s} {rows[v, s][3]}" for s in seeds))
    for v in [v for v in variants if v == FIXED] or variants[:1]:
        print(f"\n{v[0]}:{v[1]}:{v[2]:g}" + (":mc" if v[3] else "") + (" (FIXED)" if v == FIXED else ""))
        print("seed | all before -> after | isolated | unblended | blended | max |pull|")
        for s in seeds:
            b, a = rows["before", s], rows[v, s]
            print(f"{s:4d} | " + " | ".join(f"{b[0][g]:.2f} -> {a[0][g]:.2f}" for g in ("all", "iso", "unbl", "blend"))
                  + f" | {b[1]:.1f} -> {a[1]:.1f}")


if __name__ == "__main__":
    main()
