"""A plate series: the lens's systematic distortion pooled from the solutions of one camera.

Pooling (docs/series.md):

* a common degree D, chosen once by Palman's rule on the joint adjustment of
  the series (``series_degree``; the top coefficient common to all plates),
  or given; ``pool_series`` alone falls back to the degree selected most often;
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
from collections import Counter
from pathlib import Path

import numpy as np
import yaml
from scipy import stats

from pipeline import errormodel, model
from pipeline.errors import PipelineError
from pipeline.files import atomic_folder, dump_json

P_HOMOGENEITY = 0.05
OUTLIER_QUANTILE = 0.999


def load_solutions(red_dir) -> list[dict]:
    """All ``<plate>/solution.json`` under a reduction folder (pipeline/paths.py), sorted by epoch."""
    from pipeline.paths import reductions

    sols = [d.load_solution() for d in reductions(red_dir)]
    if not sols:
        raise PipelineError(f"{red_dir}: no */solution.json found")
    return sorted(sols, key=lambda s: s["epoch_utc"])


def screen_solutions(solutions, *, include_suspect=False) -> tuple[list[dict], list[dict]]:
    """(solutions to pool, [{"plate", "reasons"}] left out): outdated ones always, suspect ones by default.

    Outdated: the input changed or vanished since the reduction (its
    checksum, pipeline/provenance.py). Suspect: ``status`` (pipeline/status.py;
    recomputed for solutions written before the field), but for the plate's own
    degree reaching max_degree (``status.series_reasons``).
    """
    from pipeline.provenance import outdated
    from pipeline.status import series_reasons, solution_status

    keep, left = [], []
    for s in solutions:
        reasons = []
        why = outdated(s)
        if why:
            reasons.append(f"outdated: {why}")
        status = s.get("status") or solution_status(s)
        if not include_suspect:
            reasons += [f"suspect: {r}" for r in series_reasons(status)]
        (left if reasons else keep).append(s if not reasons else {"plate": s["plate"], "reasons": reasons})
    return keep, left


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


# --------------------------------------------------------------------------------------------
# Trends: the camera constant and the coefficients against temperature and date
# --------------------------------------------------------------------------------------------

def _wls_line(x, y, w):
    """Weighted straight line y = a + b x: (a, b, covariance of (a, b) from the weights alone, chi2)."""
    X = np.c_[np.ones_like(x), x]
    N = X.T @ (X * w[:, None])
    cov = np.linalg.inv(N)
    a, b = cov @ (X.T @ (w * y))
    r = y - a - b * x
    return a, b, cov, float(np.sum(w * r * r))


def weighted_trend(x, y, sigma) -> dict:
    """Weighted linear regression of ``y`` on ``x`` with its significance.

    The plates' formal errors ``sigma`` seldom explain the whole scatter about
    a line (the camera constant has a random part of its own), so an extra
    variance ``s^2`` is added to every ``sigma^2`` where the chi-square exceeds
    its degrees of freedom, chosen so that it equals them (Paule-Mandel). The
    slope's standard error then carries the real scatter, and ``t = b / se``
    is judged against Student's t with ``n - 2`` degrees of freedom.

    Parameters
    ----------
    x, y, sigma : array_like
        Abscissa, ordinate and the ordinate's standard errors (same unit as y).

    Returns
    -------
    dict
        ``n``, ``x_ref`` (mean x; the line is ``value_at_ref + slope (x - x_ref)``),
        ``value_at_ref``, ``value_at_ref_std``, ``slope``, ``slope_std``, ``t``,
        ``p`` (two-sided), ``dof``, ``chi2`` (before the extra variance),
        ``extra_std`` (s), ``significant`` (p < 0.05). With fewer than three
        points or no spread in x the figures are None.
    """
    from scipy.optimize import brentq

    x, y, sigma = (np.asarray(v, float) for v in (x, y, sigma))
    ok = np.isfinite(x) & np.isfinite(y) & np.isfinite(sigma) & (sigma > 0)
    x, y, sigma = x[ok], y[ok], sigma[ok]
    n = len(x)
    empty = {"n": n, "x_ref": None, "value_at_ref": None, "value_at_ref_std": None, "slope": None,
             "slope_std": None, "t": None, "p": None, "dof": max(n - 2, 0), "chi2": None, "extra_std": None,
             "significant": None}
    if n < 3 or np.ptp(x) == 0:
        return empty
    x_ref = float(np.mean(x))
    dx = x - x_ref
    dof = n - 2
    _, _, _, chi2_0 = _wls_line(dx, y, 1 / sigma**2)

    def excess(s2):
        return _wls_line(dx, y, 1 / (sigma**2 + s2))[3] - dof

    s2 = 0.0
    if chi2_0 > dof:
        hi = float(np.var(y)) + float(np.max(sigma)) ** 2
        while excess(hi) > 0:
            hi *= 4
        s2 = brentq(excess, 0.0, hi, xtol=1e-14 * hi, rtol=1e-12)
    a, b, cov, _ = _wls_line(dx, y, 1 / (sigma**2 + s2))
    se = float(np.sqrt(cov[1, 1]))
    t = float(b / se)
    p = float(2 * stats.t.sf(abs(t), dof))
    return {"n": n, "x_ref": x_ref, "value_at_ref": float(a), "value_at_ref_std": float(np.sqrt(cov[0, 0])),
            "slope": float(b), "slope_std": se, "t": t, "p": p, "dof": dof, "chi2": chi2_0,
            "extra_std": float(np.sqrt(s2)), "significant": p < P_HOMOGENEITY}


def _temperature_c(sol):
    return sol.get("metadata", {}).get("weather", {}).get("temperature_c")


def _decimal_year(epochs):
    from astropy.time import Time

    return Time(list(epochs), scale="utc").decimalyear


def series_trends(solutions, degree: int) -> list[dict]:
    """Trends of the camera constant and of every coefficient against temperature and date.

    Each plate contributes its trial at the common ``degree`` (the camera
    constant of that trial, since c correlates with the distortion), so the
    figures are those that were pooled. The camera constant is regressed as
    ``c - offset_mm`` in um (slope in um per degree C, um per year; the
    record's ``offset_mm`` is the plates' mean c), the coefficients in their
    own units.

    Returns
    -------
    list of dict
        One per (quantity, against) pair: ``quantity`` (c, A1, A3, ...),
        ``against`` (temperature | date), ``x_unit``, ``y_unit``,
        ``slope_unit`` and the figures of ``weighted_trend``.
    """
    rows = []
    for s in solutions:
        t = _trial(s, degree)
        if t is None:
            continue
        own = s.get("camera_constant_mm", {"value": np.nan, "std": np.nan})
        c = t.get("camera_constant_mm", own["value"])
        c_std = t.get("camera_constant_std_mm", own["std"])
        temp = _temperature_c(s)
        rows.append((s["epoch_utc"], np.nan if temp is None else float(temp), c, c_std, t["A"], t["A_std"]))
    if not rows:
        return []
    year = _decimal_year([r[0] for r in rows])
    temp = np.array([r[1] for r in rows])
    c = np.array([r[2] for r in rows])
    c_std = np.array([r[3] for r in rows])
    A = np.array([r[4] for r in rows])
    A_std = np.array([r[5] for r in rows])
    c_ref = float(np.nanmean(c)) if np.isfinite(c).any() else 0.0
    quantities = [("c", (c - c_ref) * 1000.0, c_std * 1000.0, "um")]
    quantities += [(f"A{2 * j + 1}", A[:, j], A_std[:, j], model.parameter_unit(f"A{2 * j + 1}"))
                   for j in range(A.shape[1])]
    out = []
    for name, y, sig, unit in quantities:
        for against, x, x_unit in (("temperature", temp, "degC"), ("date", year, "yr")):
            rec = {"quantity": name, "against": against, "x_unit": x_unit, "y_unit": unit,
                   "slope_unit": f"{unit}/{x_unit}"}
            rec.update(weighted_trend(x, y, sig))
            if name == "c":
                rec["offset_mm"] = c_ref  # y is c - offset_mm, in um
            out.append(rec)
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
    rho_min = min(s["distortion"].get("rho_min_cm", 0.0) for s in solutions if s["camera"] == camera)
    rho = np.linspace(0.0, rho_max, 121)
    from pipeline.report import distortion_band_um
    used_sols = [s for s, rec in zip(solutions, plates) if rec["used"]]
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
        "trends": series_trends(used_sols, D),
        "rho_range_cm": [rho_min, rho_max],
        "plates": plates,
        # the centroid error model of the camera's scans (pipeline/errormodel.py; {} for star lists)
        "error_model": errormodel.pool([s.get("error_model") for s in solutions if s["camera"] == camera]),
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
    sp = result.get("scanner_pattern") or {}
    if sp.get("significant"):       # a fixed correction of every later scan, like the distortion (issue 15)
        doc["scanner_pattern"] = {k: sp[k] for k in ("axis", "x_mm", "dy_um")}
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


# --------------------------------------------------------------------------------------------
# The gain of applying the pooled distortion, and the joint adjustment
# --------------------------------------------------------------------------------------------

GAIN_QUANTITIES = (("c", "c", "mm"), ("x0", "x0", "mm"), ("y0", "y0", "mm"),
                   ("azimuth", "azimuth", "deg"), ("altitude", "altitude", "deg"), ("swing", "swing", "deg"))


def _param_cov(sol):
    """Names and a-posteriori covariance (reporting units) of a solution's unknowns."""
    p = sol["parameters"]
    std = np.asarray(p["std"], float)
    corr = np.asarray(sol["correlation"]["matrix"], float) if "correlation" in sol else np.eye(len(std))
    return list(p["names"]), corr * np.outer(std, std)


def _carried_variance(free_sol, pooled) -> dict | None:
    """Variance of each own unknown that the pooled distortion's own uncertainty adds when it is held fixed.

    Holding A at the pooled value moves an own unknown x by ``g dA`` with
    ``g = C_xA C_AA^-1`` of the plate's free solution (the regression of x on
    A), so the error of the pooled A adds ``g C_pool g'``. Needs the free
    solution at the pooled degree; None otherwise.
    """
    names, C = _param_cov(free_sol)
    a_idx = [i for i, n in enumerate(names) if n.startswith("A")]
    if len(a_idx) != len(pooled["A"]):
        return None
    Cp = np.asarray(pooled["A_cov"], float)
    out = {}
    for name, _, _ in GAIN_QUANTITIES:
        i = names.index(name)
        g = np.linalg.solve(C[np.ix_(a_idx, a_idx)], C[i, a_idx])
        out[name] = float(g @ Cp @ g)
    return out


def reduction_gain(before, after, pooled=None) -> dict:
    """Standard errors of the camera constant, principal point and orientation without and with the fixed distortion.

    Parameters
    ----------
    before : list of dict
        Solutions reduced with a free distortion (the series' folder).
    after : list of dict
        Solutions of the same plates reduced with ``reduce --distortion``.
    pooled : dict, optional
        The series' pooled block: with it each "after" std is also given with
        the pooled distortion's own uncertainty carried (``std_after_total``).

    Returns
    -------
    dict
        ``plates``: per plate and quantity std before, after, ratio after/before;
        ``summary``: per quantity the median before, after and ratio;
        ``distortion``: where the fixed distortion came from and whether it is
        this series' pooled one.
    """
    by_plate = {s["plate"]: s for s in before}
    matched = [(by_plate[s["plate"]], s) for s in after if s["plate"] in by_plate]
    if not matched:
        raise PipelineError("--compare: no plate of the fixed-distortion folder is in the series folder")
    not_fixed = [a["plate"] for _, a in matched if not a["distortion"].get("fixed")]
    if not_fixed:
        raise PipelineError(f"--compare: plate(s) {', '.join(not_fixed)} were not reduced with --distortion")
    plates, ratios = [], {q: [] for q, _, _ in GAIN_QUANTITIES}
    for b, a in matched:
        nb, Cb = _param_cov(b)
        na, Ca = _param_cov(a)
        carried = _carried_variance(b, pooled) if pooled is not None else None
        rec = {"plate": b["plate"], "degree_before": b["distortion"]["degree"],
               "sigma0_before_um": b["sigma0_um"], "sigma0_after_um": a["sigma0_um"],
               "c_before_mm": b["camera_constant_mm"]["value"], "c_after_mm": a["camera_constant_mm"]["value"]}
        for q, name, unit in GAIN_QUANTITIES:
            sb = float(np.sqrt(Cb[nb.index(name), nb.index(name)]))
            sa = float(np.sqrt(Ca[na.index(name), na.index(name)]))
            rec[q] = {"unit": unit, "std_before": sb, "std_after": sa, "ratio": sa / sb,
                      "std_after_total": None if carried is None else float(np.sqrt(sa**2 + carried[name]))}
            ratios[q].append(rec[q])
        plates.append(rec)
    summary = []
    for q, _, unit in GAIN_QUANTITIES:
        r = ratios[q]
        tot = [x["std_after_total"] for x in r if x["std_after_total"] is not None]
        summary.append({"quantity": q, "unit": unit, "n": len(r),
                        "median_std_before": float(np.median([x["std_before"] for x in r])),
                        "median_std_after": float(np.median([x["std_after"] for x in r])),
                        "median_ratio": float(np.median([x["ratio"] for x in r])),
                        "median_std_after_total": float(np.median(tot)) if tot else None})
    src = {a["distortion"].get("fixed_source") for _, a in matched}
    A_fixed = np.array([a["distortion"]["A"] for _, a in matched], float)
    same, off = None, None
    if pooled is not None and A_fixed.shape[1] == len(pooled["A"]):
        # the same distortion up to the rounding of a re-run: far below its own uncertainty
        off = float(np.max(np.abs(A_fixed - np.asarray(pooled["A"])) / np.sqrt(np.diag(pooled["A_cov"]))))
        same = off < 0.01
    return {"n_plates": len(plates), "plates": plates, "summary": summary,
            "distortion": {"sources": sorted(str(x) for x in src), "is_this_series_pooled": same,
                           "max_difference_in_pooled_std": off},
            "note": ("std_after treats the applied distortion as exact; std_after_total adds the pooled "
                     "distortion's own covariance, carried through each plate's free solution")}


def joint_solution(red_dir, result, solutions) -> dict:
    """The joint adjustment of the plates the pooling used, compared with the pooled mean.

    Reads each plate's stars.ecsv from ``red_dir`` and adjusts all plates at
    once at the pooled degree (``pipeline.joint``), starting from each plate's
    own solution and the pooled coefficients.

    Returns
    -------
    dict
        ``joint`` (``JointFit.to_dict``) and ``comparison`` (``compare_with_pooled``).
    """
    from pipeline import joint

    used = {r["plate"] for r in result["plates"] if r["used"]}
    sols = [s for s in solutions if s["plate"] in used]
    with_terms = [s["plate"] for s in sols if s.get("plate_terms")]
    if with_terms:
        raise PipelineError(f"joint adjustment: plate(s) {', '.join(with_terms)} were reduced with plate terms, "
                            f"which the joint adjustment does not model; pool without --joint")
    p = result["pooled"]
    from pipeline.progress import callback
    data = joint.load_plate_data(red_dir, sols, progress=callback("series: star tables", "plate"))
    fit = joint.joint_adjustment(data, p["R_cm"], p["degree"], A0=p["A"])
    jd = fit.to_dict()
    lo, hi = result.get("rho_range_cm", [0.0, p["curve"]["r_cm"][-1]])
    return {"joint": jd, "comparison": joint.compare_with_pooled(jd, p, lo, hi)}


def _free_plates(solutions, camera):
    cams = {s["camera"] for s in solutions}
    if camera is None:
        if len(cams) > 1:
            raise PipelineError(f"solutions of several cameras ({', '.join(sorted(cams))}): give --camera")
        camera = next(iter(cams))
    return [s for s in solutions if s["camera"] == camera and not s["distortion"]["fixed"]]


def series_degree(red_dir, solutions, camera=None) -> tuple[int, dict]:
    """The series' common degree, chosen once by Palman's rule on the joint adjustment of its plates.

    Every plate of the camera with a free distortion enters with the stars its
    own reduction kept; the search runs up to the highest degree the plates
    were tried at (the camera's ``max_degree``). Returns (degree, the record
    for series.json: method, trials, the contract's ``selection``).
    """
    from pipeline import joint

    free = _free_plates(solutions, camera)
    if not free:
        raise PipelineError("no plate of the series has a free distortion to pool")
    for s in free:
        if s.get("plate_terms"):
            raise PipelineError(f"plate {s['plate']}: plate terms {', '.join(s['plate_terms'])} are switched on, "
                                f"and the joint adjustment models none; give --degree to pool without it")
    max_degree = max(t["degree"] for s in free for t in s["distortion"]["trials"])
    R = free[0]["distortion"]["R_cm"]
    data = joint.load_plate_data(red_dir, free)
    D, trials, selection = joint.select_joint_degree(data, R, max_degree)
    return D, {"method": "Palman's rule on the joint adjustment (plate-model.md)", "degree": D,
               "n_plates": len(free), "plate_degrees": {s["plate"]: s["distortion"]["degree"] for s in free},
               "selection": selection, "trials": trials}


def run_series(red_dir, *, camera=None, degree=None, joint=False, compare=None, include_suspect=False):
    """The series stage: pool, and on request the joint adjustment and the gain of the fixed distortion.

    Parameters
    ----------
    red_dir : path-like
        Folder of reductions with a free distortion.
    camera, degree
        As ``pool_series``.
    joint : bool
        Also adjust the series jointly (reads every plate's stars.ecsv).
    compare : path-like, optional
        A second reduction folder of the same plates made with
        ``reduce --distortion``: tabulates the gain (``reduction_gain``).
    include_suspect : bool
        Pool suspect plates too (outdated ones never); see ``screen_solutions``.

    Returns
    -------
    (result, solutions)
        The dict for series.json and the solutions it was made from.
    """
    sols, left_out = screen_solutions(load_solutions(red_dir), include_suspect=include_suspect)
    if not sols:
        raise PipelineError(f"{red_dir}: every plate was left out: " +
                            "; ".join(f"{r['plate']} ({', '.join(r['reasons'])})" for r in left_out))
    selection = None
    if degree is None:
        degree, selection = series_degree(red_dir, sols, camera)
    result = pool_series(sols, camera=camera, degree=degree)
    result["left_out"] = left_out
    result["reductions_dir"] = str(red_dir)  # the report reads each plate's stars.ecsv from it
    from pipeline.scanner import pattern_of_reductions
    result["scanner_pattern"] = pattern_of_reductions(red_dir, sols)     # issue 15: the scanner's own pattern
    result["degree_selection"] = selection or {"method": "given", "degree": degree,
                                               "selection": {"stopped_by": "fixed_degree", "negligible_degree": None,
                                                             "max_degree_reached": False}}
    if joint:
        result.update(joint_solution(red_dir, result, sols))
    if compare is not None:
        result["gain"] = reduction_gain(sols, load_solutions(compare), result["pooled"])
    return result, sols


def cmd_series(args) -> int:
    """Handler of ``series DIR [--camera] [--degree] [--joint] [--compare DIR_FIXED] --out DIR``."""
    camera = None
    if getattr(args, "camera", None) is not None:
        from pipeline.config import load_camera
        camera = load_camera(args.camera).name
    result, sols = run_series(args.dir, camera=camera, degree=args.degree, joint=getattr(args, "joint", False),
                              compare=getattr(args, "compare", None),
                              include_suspect=getattr(args, "include_suspect", False))
    out = write_series(result, sols, args.out)
    for r in result["left_out"]:
        print(f"  left out {r['plate']}: {'; '.join(r['reasons'])}")
    if getattr(args, "db", None) is not None:  # results database (pipeline/db)
        from pipeline.db import ingest_series, resolve_url
        ingest_series(resolve_url(args.db, default_dir=args.dir), out)
    p = result["pooled"]
    sel = result.get("degree_selection", {}).get("selection", {})
    how = " (joint rule: max_degree reached)" if sel.get("max_degree_reached") else \
        (f" (joint rule, stopped by {sel['stopped_by']} at {sel['negligible_degree']})"
         if sel.get("negligible_degree") else "")
    print(f"{out}: {result['n_used']} of {result['n_plates']} plates pooled at degree {p['degree']}{how}; "
          f"A = {', '.join(f'{a:.4g}' for a in p['A'])}")
    for t in result["trends"]:
        if t["quantity"] == "c" and t["slope"] is not None:
            print(f"  c against {t['against']}: {t['slope']:+.3g} +- {t['slope_std']:.2g} {t['slope_unit']} "
                  f"(p = {t['p']:.2g})")
    if "joint" in result:
        j = result["joint"]
        print(f"  joint adjustment: {j['n_plates']} plates, {j['n_stars']} stars, sigma0 {j['sigma0_um']:.3f} um, "
              f"{j['iterations']} iterations, {j['seconds']:.1f} s; "
              f"max |joint - pooled| {result['comparison']['max_abs_difference_um']:.3f} um")
    if "gain" in result:
        c = next(s for s in result["gain"]["summary"] if s["quantity"] == "c")
        print(f"  fixed distortion: median std of c {c['median_std_before'] * 1000:.2f} -> "
              f"{c['median_std_after'] * 1000:.2f} um ({result['gain']['n_plates']} plates)")
    return 0


run = cmd_series


def add_parser(subparsers):
    s = subparsers.add_parser("series", help="pool the plates of a series into the systematic distortion")
    s.add_argument("dir", help="folder of reductions (<plate>/solution.json)")
    s.add_argument("--camera", help="pool only this camera's plates")
    s.add_argument("--degree", type=int, help="common degree (default: Palman's rule on the joint adjustment)")
    s.add_argument("--joint", action="store_true",
                   help="also adjust the series jointly (common distortion; reads each plate's stars.ecsv)")
    s.add_argument("--compare", metavar="DIR_FIXED",
                   help="reductions of the same plates made with reduce --distortion: tabulate the gain")
    s.add_argument("--include-suspect", dest="include_suspect", action="store_true",
                   help="pool suspect plates too (left out by default and listed; outdated ones always are)")
    s.add_argument("--out", required=True, help="output folder of the series")
    from pipeline.batch import add_db_option
    add_db_option(s)  # bare --db: DIR/results.sqlite of the reductions
    s.set_defaults(func=run)
    return s
