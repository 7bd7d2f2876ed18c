"""The gain of applying the pooled distortion: standard errors of each plate without and with it held fixed."""
from __future__ import annotations

import numpy as np

from pipeline.errors import PipelineError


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
