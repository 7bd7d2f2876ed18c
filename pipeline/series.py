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
* a plate whose Mahalanobis distance from the pooled vector (metric
  ``C_i + T``) exceeds the 99.9% point of chi-square with m degrees of freedom
  is flagged and left out, and the rest pooled again.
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
    m = len(A_list[0])
    T = np.zeros((m, m)) if T is None else np.asarray(T)
    W = [np.linalg.inv(np.asarray(C) + T) for C in cov_list]
    cov = np.linalg.inv(np.sum(W, axis=0))
    mean = cov @ np.sum([Wi @ np.asarray(a) for Wi, a in zip(W, A_list)], axis=0)
    return mean, cov


def _reml_m2logl(A, C, T):
    """-2 log of the restricted likelihood of plate vectors A (n, m) with covariances C (n, m, m) + T."""
    mean, cov = pool(list(A), list(C), T)
    total = np.linalg.slogdet(np.linalg.inv(cov))[1]
    for a, c in zip(A, C):
        S = c + T
        r = a - mean
        total += np.linalg.slogdet(S)[1] + r @ np.linalg.solve(S, r)
    return float(total)


def plate_to_plate_variance(A, C):
    """REML estimate of diag(tau^2) (m,) and the likelihood-ratio p-value of tau = 0."""
    from scipy.optimize import minimize

    A, C = np.asarray(A), np.asarray(C)
    n, m = A.shape
    scale = np.maximum(np.std(A, axis=0, ddof=1), np.sqrt(np.median(C[:, range(m), range(m)], axis=0)))

    def f(s):
        return _reml_m2logl(A, C, np.diag((scale * np.exp(s)) ** 2))

    best = min((minimize(f, np.full(m, s0), method="Nelder-Mead", options={"xatol": 1e-4, "fatol": 1e-6,
                                                                          "maxiter": 400 * m})
                for s0 in (-3.0, -1.0)), key=lambda r: r.fun)
    s_hat = np.clip(best.x, -30, 10)
    tau2 = (scale * np.exp(s_hat)) ** 2
    tau2[s_hat < -12] = 0.0  # numerically zero
    lr = max(0.0, _reml_m2logl(A, C, np.zeros((m, m))) - best.fun)
    return tau2, float(stats.chi2.sf(lr, m))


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
    for _ in range(len(A)):
        var = np.array([np.diag(c) for c in C[active]])
        coeffs = coefficient_statistics(A[active], var)
        mean0, _ = pool(list(A[active]), list(C[active]))
        q = float(sum((a - mean0) @ np.linalg.solve(c, a - mean0) for a, c in zip(A[active], C[active])))
        q_dof = m * (int(active.sum()) - 1)
        p_vec = float(stats.chi2.sf(q, q_dof))
        tau2, p_tau = (plate_to_plate_variance(A[active], C[active]) if p_vec < P_HOMOGENEITY
                       else (np.zeros(m), None))
        T = np.diag(tau2)
        mean, cov = pool(list(A[active]), list(C[active]), T)
        # each plate against the pooled vector, in the metric of its own covariance plus T
        d2 = np.array([(a - mean) @ np.linalg.solve(c + T, a - mean) for a, c in zip(A, C)])
        worst = np.argmax(np.where(active, d2, -1))
        if d2[worst] <= bound or active.sum() <= 2:
            break
        active[worst] = False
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
        "homogeneity": {"chi2": q, "dof": q_dof, "p_homogeneous": p_vec, "homogeneous": p_vec >= P_HOMOGENEITY,
                        "tau2": tau2.tolist(), "p_tau_zero": p_tau},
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
