"""A plate series: the lens's systematic distortion pooled from the solutions of one camera.

Pooling (docs/series.md):

* a common degree D: the degree selected most often (ties: the higher);
  each plate contributes its degree-D trial (coefficients and covariance), so
  all plates estimate the same quantities;
* per coefficient: weighted mean, standard deviation over the plates, standard
  error, and a chi-square test of homogeneity (is the spread explained by the
  formal errors?); the same test for the whole vector (sum of the plates'
  Mahalanobis distances, m (n - 1) degrees of freedom);
* where the vector test rejects (p < 0.05), a plate-to-plate covariance
  ``T = diag(tau^2)`` is estimated by restricted maximum likelihood and added
  to every plate's covariance: the pooled uncertainty then carries the
  plate-to-plate changes, and precise plates are not mistaken for outliers;
* pooled vector: the full-covariance weighted mean ``(sum W_i)^-1 sum W_i A_i``,
  ``W_i = (C_i + T)^-1``, with covariance ``(sum W_i)^-1``;
* the plate farthest from the pooled vector is judged against the others
  alone (their pooled vector, covariance and T, so that it cannot widen T to
  excuse itself): beyond the 99.9% point of chi-square with m degrees of
  freedom it is flagged and left out, and the next one is judged.
"""
from __future__ import annotations

import csv
import io
import json
from collections import Counter
from pathlib import Path

import numpy as np
import yaml
from scipy import stats

from pipeline import model
from pipeline.errors import PipelineError
from pipeline.files import atomic_folder, dump_json

P_HOMOGENEITY = 0.05
OUTLIER_QUANTILE = 0.999


def load_solutions(red_dir) -> list[dict]:
    """All ``<plate>/solution.json`` under a reduction folder, sorted by epoch."""
    red_dir = Path(red_dir)
    if not red_dir.is_dir():
        raise PipelineError(f"{red_dir}: not a folder of reductions")
    sols = []
    for f in sorted(red_dir.glob("*/solution.json")):
        if f.parent.name.startswith("."):
            continue
        try:
            sols.append(json.loads(f.read_text()))
        except (OSError, json.JSONDecodeError) as exc:
            raise PipelineError(f"{f}: unreadable solution ({exc})") from None
    if not sols:
        raise PipelineError(f"{red_dir}: no */solution.json found")
    return sorted(sols, key=lambda s: s["epoch_utc"])


def common_degree(solutions) -> int:
    degrees = [s["distortion"]["degree"] for s in solutions if not s["distortion"]["fixed"]]
    if not degrees:
        raise PipelineError("no plate of the series has a free distortion to pool")
    counts = Counter(degrees)
    top = max(counts.values())
    return max(d for d, c in counts.items() if c == top)


def _trial(sol, degree):
    return next((t for t in sol["distortion"]["trials"] if t["degree"] == degree), None)


def pool(A_list, cov_list, T=None):
    """Full-covariance weighted mean of coefficient vectors with extra covariance T: (mean, covariance)."""
    A, C = np.asarray(A_list, float), np.asarray(cov_list, float)
    if T is not None:
        C = C + np.asarray(T)
    W = np.linalg.inv(C)
    cov = np.linalg.inv(W.sum(axis=0))
    mean = cov @ np.einsum("nij,nj->i", W, A)
    return mean, cov


def _reml_m2logl(A, C, T):
    """-2 log of the restricted likelihood of plate vectors A (n, m) with covariances C (n, m, m) + T."""
    S = C + T
    W = np.linalg.inv(S)
    Wsum = W.sum(axis=0)
    mean = np.linalg.solve(Wsum, np.einsum("nij,nj->i", W, A))
    r = A - mean
    return float(np.linalg.slogdet(Wsum)[1] + np.linalg.slogdet(S)[1].sum() + np.einsum("ni,nij,nj->", r, W, r))


def plate_to_plate_variance(A, C):
    """REML estimate of diag(tau^2) (m,) and the likelihood-ratio p-value of tau = 0."""
    from scipy.optimize import minimize

    A, C = np.asarray(A, float), np.asarray(C, float)
    n, m = A.shape
    # tau_j = scale_j exp(s_j): the search runs over log-amplitudes of a natural size
    scale = np.maximum(np.std(A, axis=0, ddof=1), np.sqrt(np.median(C[:, range(m), range(m)], axis=0)))

    def f(s):
        return _reml_m2logl(A, C, np.diag((scale * np.exp(s)) ** 2))

    best = min((minimize(f, np.full(m, s0), method="L-BFGS-B", bounds=[(-15.0, 5.0)] * m)
                for s0 in (-4.0, 0.0)), key=lambda r: r.fun)
    tau2 = (scale * np.exp(best.x)) ** 2
    tau2[best.x < -12] = 0.0  # at the lower bound: numerically zero
    lr = max(0.0, _reml_m2logl(A, C, np.zeros((m, m))) - best.fun)
    return tau2, float(stats.chi2.sf(lr, m))


def _vector_test(A, C):
    """Chi-square homogeneity test of plate vectors without extra variance: (q, dof, p)."""
    mean, _ = pool(A, C)
    r = A - mean
    q = float(np.einsum("ni,nij,nj->", r, np.linalg.inv(C), r))
    dof = A.shape[1] * (len(A) - 1)
    return q, dof, float(stats.chi2.sf(q, dof))


def _extra_variance(A, C):
    """diag(tau^2) where the vector test rejects homogeneity, else zeros; with the test's figures."""
    q, dof, p = _vector_test(A, C)
    if p < P_HOMOGENEITY:
        tau2, p_tau = plate_to_plate_variance(A, C)
    else:
        tau2, p_tau = np.zeros(A.shape[1]), None
    return tau2, {"chi2": q, "dof": dof, "p_homogeneous": p, "homogeneous": p >= P_HOMOGENEITY,
                  "tau2": tau2.tolist(), "p_tau_zero": p_tau}


def _distance2(a, c, mean, T):
    return float((a - mean) @ np.linalg.solve(c + T, a - mean))


def coefficient_statistics(A, var):
    """Per-coefficient weighted mean, std, sem, chi2, dof and p of homogeneity; A (n, m), var (n, m)."""
    out = []
    n, m = A.shape
    for j in range(m):
        w = 1.0 / var[:, j]
        mean = float(np.sum(w * A[:, j]) / np.sum(w))
        chi2 = float(np.sum(w * (A[:, j] - mean) ** 2))
        dof = n - 1
        p = float(stats.chi2.sf(chi2, dof)) if dof > 0 else None
        std = float(np.std(A[:, j], ddof=1)) if n > 1 else None
        out.append({"name": f"A{2 * j + 1}", "mean": mean, "std": std,
                    "sem": std / np.sqrt(n) if std is not None else None, "weighted_sem": float(np.sqrt(1 / w.sum())),
                    "chi2": chi2, "dof": dof, "p_homogeneous": p,
                    "homogeneous": p is None or p >= P_HOMOGENEITY})
    return out


def pool_series(solutions, camera=None, degree=None) -> dict:
    """Pool the distortion of a series of plate solutions (see the module docstring)."""
    cams = {s["camera"] for s in solutions}
    if camera is None:
        if len(cams) > 1:
            raise PipelineError(f"solutions of several cameras ({', '.join(sorted(cams))}): give --camera")
        camera = cams.pop()
    Rs = {s["distortion"]["R_cm"] for s in solutions if s["camera"] == camera}
    if len(Rs) != 1:
        raise PipelineError(f"camera {camera}: solutions with different R_cm {sorted(Rs)} cannot be pooled")
    R = Rs.pop()
    D = degree or common_degree([s for s in solutions if s["camera"] == camera])
    if D < 3:
        raise PipelineError(f"the series' common degree is {D}: no distortion to pool")
    plates, A, C = [], [], []
    for s in solutions:
        rec = {"plate": s["plate"], "epoch_utc": s["epoch_utc"], "used": False, "reason": None,
               "degree_selected": s["distortion"]["degree"]}
        t = _trial(s, D)
        if s["camera"] != camera:
            rec["reason"] = f"camera {s['camera']}"
        elif s["distortion"]["fixed"]:
            rec["reason"] = "distortion was held fixed"
        elif t is None:
            rec["reason"] = f"no trial at degree {D}"
        else:
            rec.update(used=True, A=t["A"], A_std=t["A_std"], idx=len(A))
            A.append(t["A"])
            C.append(t["A_cov"])
        plates.append(rec)
    if len(A) < 2:
        raise PipelineError(f"only {len(A)} plate(s) usable at degree {D}: a series needs two or more")
    A, C = np.asarray(A), np.asarray(C)
    active = np.ones(len(A), bool)
    m = A.shape[1]
    bound = stats.chi2.ppf(OUTLIER_QUANTILE, m)
    while True:
        tau2, homog = _extra_variance(A[active], C[active])
        T = np.diag(tau2)
        mean, cov = pool(A[active], C[active], T)
        d2 = np.array([_distance2(a, c, mean, T) for a, c in zip(A, C)])
        if active.sum() <= 2:
            break
        # the worst plate is judged against the others alone, so that it cannot widen T to excuse itself
        worst = int(np.argmax(np.where(active, d2, -1)))
        others = active.copy()
        others[worst] = False
        tau2_o, _ = _extra_variance(A[others], C[others])
        mean_o, cov_o = pool(A[others], C[others], np.diag(tau2_o))
        d2_loo = _distance2(A[worst], C[worst] + cov_o, mean_o, np.diag(tau2_o))
        if d2_loo <= bound:
            break
        active[worst] = False
        d2[worst] = d2_loo
    coeffs = coefficient_statistics(A[active], np.array([np.diag(c) for c in C[active]]))
    for c, t2 in zip(coeffs, tau2):
        c["tau2"] = float(t2)
    for rec in plates:
        if rec.get("idx") is not None:
            i = rec.pop("idx")
            rec["mahalanobis2"] = float(d2[i])
            if not active[i]:
                rec["used"] = False
                rec["reason"] = (f"disagrees with the series: Mahalanobis distance^2 {d2[i]:.1f} > {bound:.1f} "
                                 f"(chi2 {m} dof, {OUTLIER_QUANTILE:.1%})")
    rho_max = max(s["distortion"].get("rho_max_cm", R) for s in solutions if s["camera"] == camera)
    rho = np.linspace(0.0, rho_max, 121)
    from pipeline.report import distortion_band_um
    return {
        "camera": camera,
        "n_plates": len(solutions),
        "n_used": int(active.sum()),
        "pooled": {
            "R_cm": R, "degree": D, "A": mean.tolist(), "A_cov": cov.tolist(),
            "A_std": np.sqrt(np.diag(cov)).tolist(),
            "a": model.expanded_coefficients(R, mean).tolist(),
            "tau2": tau2.tolist(),
            "curve": {"r_cm": rho.tolist(), "dr_um": model.radial_distortion_um(rho, R, mean).tolist(),
                      "band_um": distortion_band_um(rho, R, cov).tolist()},
        },
        "coefficients": coeffs,
        "homogeneity": homog,
        "plates": plates,
        "method": {"pooling": "full-covariance weighted mean", "homogeneity": "chi-square, p < 0.05 rejects",
                   "extra_variance": "diag(tau^2) by REML where the vector test rejects",
                   "outlier_bound": f"Mahalanobis^2 > chi2.ppf({OUTLIER_QUANTILE}, {m})"},
    }


SERIES_CSV_COLUMNS = ("plate", "epoch_utc", "used", "reason", "degree_selected", "n_used", "rms_um", "sigma0_um",
                      "camera_constant_mm", "camera_constant_std_mm", "x0_mm", "y0_mm", "std_x0_mm", "std_y0_mm",
                      "temperature_c", "mahalanobis2")


def series_rows(result, solutions) -> list[dict]:
    """One row per plate for series.csv / series.parquet."""
    by_plate = {s["plate"]: s for s in solutions}
    D = result["pooled"]["degree"]
    rows = []
    for rec in result["plates"]:
        s = by_plate[rec["plate"]]
        row = {
            "plate": rec["plate"], "epoch_utc": rec["epoch_utc"], "used": rec["used"], "reason": rec["reason"] or "",
            "degree_selected": rec["degree_selected"], "n_used": s["n_used"], "rms_um": s["rms_um"],
            "sigma0_um": s["sigma0_um"], "camera_constant_mm": s["camera_constant_mm"]["value"],
            "camera_constant_std_mm": s["camera_constant_mm"]["std"], "x0_mm": s["principal_point_mm"]["x"],
            "y0_mm": s["principal_point_mm"]["y"], "std_x0_mm": s["principal_point_mm"]["std_x"],
            "std_y0_mm": s["principal_point_mm"]["std_y"],
            "temperature_c": s.get("metadata", {}).get("weather", {}).get("temperature_c"),
            "mahalanobis2": rec.get("mahalanobis2"),
        }
        for j in range((D - 1) // 2):
            row[f"A{2 * j + 1}"] = rec["A"][j] if "A" in rec else None
            row[f"A{2 * j + 1}_std"] = rec["A_std"][j] if "A_std" in rec else None
        rows.append(row)
    return rows


def _csv_text(rows) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0]))
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if v is None else v) for k, v in r.items()})
    return buf.getvalue()


def distortion_yaml(result) -> str:
    p = result["pooled"]
    doc = {"camera": result["camera"], "R_cm": p["R_cm"], "degree": p["degree"], "A": p["A"], "A_cov": p["A_cov"],
           "n_plates": result["n_used"],
           "units": {"R_cm": "cm", "A": [model.parameter_unit(f"A{2 * j + 1}") for j in range(len(p["A"]))]}}
    return "# Pooled systematic distortion: reduce --distortion applies it as a fixed correction.\n" + \
        yaml.safe_dump(doc, sort_keys=False)


def write_series(result, solutions, out_dir) -> Path:
    """series.json, series.csv, series.parquet, distortion.yaml, report.html into ``out_dir``, all or nothing."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from pipeline.report import series_report

    out_dir = Path(out_dir)
    if out_dir.exists() and any(out_dir.iterdir()) and not (out_dir / "series.json").exists():
        raise PipelineError(f"{out_dir}: exists and is not a series folder; it would be replaced: "
                            f"choose another --out")
    rows = series_rows(result, solutions)
    with atomic_folder(out_dir) as tmp:
        (tmp / "series.json").write_text(dump_json(result))
        (tmp / "series.csv").write_text(_csv_text(rows))
        pq.write_table(pa.Table.from_pylist(rows), tmp / "series.parquet")
        (tmp / "distortion.yaml").write_text(distortion_yaml(result))
        (tmp / "report.html").write_text(series_report(result, solutions))
    return Path(out_dir)
