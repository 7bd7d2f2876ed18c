"""HTML reports of a plate, of a series and of a design: one self-contained file each.

The pages are Jinja2 templates (``pipeline/templates/*.html.j2`` over
``base.html.j2``) with one stylesheet (``report.css``) inlined, and the
figures (:mod:`pipeline.report_figures`) embedded as PNG data URIs, so a
report is one file a person can mail. Every number goes through the filters
of :mod:`pipeline.report_format`: one format per quantity in every report.

This module only gathers what a page shows (the *context*) from
solution.json / series.json / a design result and the star tables; it reads
fields others add to those files when they are present and leaves their
section out when they are not.

Entry points: :func:`plate_report` (a :class:`pipeline.reduce.Reduction`),
:func:`plate_report_from_files` (a reduction folder), :func:`targets_report`; the series page is
:mod:`pipeline.report_series`'s, the design page :mod:`pipeline.design.page`'s, both through :func:`render`.
"""
from __future__ import annotations

import functools
from pathlib import Path

import jinja2
import numpy as np

from pipeline import report_figures as fig
from pipeline.report_format import FILTERS, field, without_citations

TEMPLATES = Path(__file__).parent / "templates"
#: Fewer used stars than this beyond R make the curve's outer part rest on few stars.
FEW_BEYOND_R = 20
#: Rows of the table of rejected stars (those with the largest standardised residuals).
REJECTED_ROWS = 30
TRAIL_ROWS = 30      # a scan has thousands of trails: the report lists those of largest RMS


@functools.lru_cache(maxsize=1)
def environment() -> jinja2.Environment:
    """The Jinja environment of the reports: autoescaped, strict about undefined names, with the format filters."""
    env = jinja2.Environment(loader=jinja2.FileSystemLoader(TEMPLATES), autoescape=True,
                             undefined=jinja2.StrictUndefined, trim_blocks=True, lstrip_blocks=True)
    env.filters.update(FILTERS)
    env.globals["stylesheet"] = (TEMPLATES / "report.css").read_text()
    return env


def render(template: str, **context) -> str:
    """Render one report template with ``context``."""
    return environment().get_template(template).render(**context)


# ---------------------------------------------------------------------------------------------
# plate
# ---------------------------------------------------------------------------------------------

def _colour(stars, solution):
    """B-V of each star: a ``bv`` column of the star table, else the catalogue's by ``catalog_id``, else None."""
    for name in ("bv", "b_v", "colour_bv"):
        if name in stars.colnames:
            return np.asarray(stars[name], float)
    if "catalog_id" not in stars.colnames:
        return None
    try:
        from pipeline.catalog import open_catalog
        cat_path = (solution.get("provenance") or {}).get("catalog", {})
        cat_path = cat_path.get("path") if isinstance(cat_path, dict) else None
        cat, _ = open_catalog(cat_path)
    except Exception:  # the colour panel is optional: no catalogue, no panel
        return None
    ids = np.asarray(stars["catalog_id"], np.int64)
    k = np.clip(np.searchsorted(cat.id, ids), 0, len(cat.id) - 1)
    ok = (ids >= 0) & (cat.id[k] == ids)
    return np.where(ok, cat.bv[k], np.nan)


def _beyond_r(stars, solution) -> tuple[int, int, float]:
    """(used stars beyond R, used stars, the outermost used star's rho in cm), rho from the principal point."""
    if "used" not in stars.colnames:
        return 0, 0, 0.0
    used = np.asarray(stars["used"], bool)
    pp = solution.get("principal_point_mm", {})
    r_cm = np.hypot(np.asarray(stars["x_mm"], float)[used] - pp.get("x", 0.0),
                    np.asarray(stars["y_mm"], float)[used] - pp.get("y", 0.0)) / 10
    return int((r_cm > solution["distortion"]["R_cm"]).sum()), int(used.sum()), float(r_cm.max(initial=0.0))


def plate_warnings(solution, stars) -> list[str]:
    """The plain-words warnings at the top of a plate report (status, stages' warnings, degree, R, tests)."""
    out = []
    status = solution.get("status") or {}
    if status.get("value") == "suspect":
        reasons = status.get("reasons") or []
        out.append("This solution is suspect" + (": " + "; ".join(reasons) if reasons else "."))
    seen = set(status.get("reasons") or [])
    out += [without_citations(w) for w in solution.get("warnings") or [] if w not in seen]
    d = solution["distortion"]
    max_deg = (solution.get("camera_config") or {}).get("max_degree")
    if _max_degree_reached(solution) and not any("max" in r and "degree" in r for r in out):
        out.append(f"No degree up to the camera's maximum degree (`max_degree`) {max_deg if max_deg else d['degree']} "
                   f"made the top term negligible: degree {d['degree']} was taken, and the distortion may need more terms.")
    if not d.get("fixed"):
        n_beyond, n_used, r_out = _beyond_r(stars, solution)
        if n_used and n_beyond == 0:
            out.append(f"No used star lies beyond R = {d['R_cm']:g} cm (the outermost at {r_out:.2f} cm): the "
                       f"curve beyond R is extrapolated.")
        elif n_used and n_beyond < FEW_BEYOND_R:
            out.append(f"Only {n_beyond} of the {n_used:,} used stars lie beyond R = {d['R_cm']:g} cm: the curve "
                       f"out to {r_out:.2f} cm rests on them.")
    g = solution.get("global_test") or {}
    if g.get("tested") is False and "estimated on this plate" in g.get("not_tested_because", ""):
        out.append("The centroid error model was estimated on this plate's own residuals, so the variance "
                   "factor is 1 by construction and the global test says nothing. The test that means "
                   "something is against the camera's pooled model: pool it over a series (`series` writes it "
                   "to series.json) and give it in the camera config as `error_model`.")
    elif g.get("tested") is False:
        out.append("The star list gives no a-priori errors and the camera config states none: the unit-weight "
                   f"error sigma0 = {solution.get('sigma0_um', float('nan')):.2f} µm is estimated from the "
                   "residuals, and the global test has nothing to test.")
    elif g.get("p_high", g.get("p")) is not None and g.get("p_high", g.get("p")) < 0.01 and not status:
        out.append(f"The global test rejects the model at 1 % (chi² {g['chi2']:.1f} for {g['dof']} degrees of "
                   f"freedom): the residuals are larger than the measuring errors allow.")
    adj = solution.get("adjustment") or {}
    if adj.get("converged") is False:
        out.append(f"The adjustment did not converge in {adj.get('iterations')} iterations.")
    wcs = solution.get("wcs") or {}
    if wcs and wcs.get("ok") is False and not any("WCS" in w for w in out):
        if wcs.get("max_deviation_px") is not None:
            dev = f"{wcs['max_deviation_px']:.2g} px"
        elif wcs.get("max_deviation_mm") is not None:
            dev = f"{wcs['max_deviation_mm'] * 1000:.2g} µm"
        else:
            dev = "more than its tolerance"
        out.append(f"The {wcs.get('ctype', '')} WCS written beside the solution departs from the plate model by up "
                   f"to {dev}: use the solution, not the WCS, where that matters.")
    return out


def selection_words(d) -> str | None:
    """How the degree was chosen, in words (distortion.selection, or the trials alone)."""
    sel = d.get("selection") or {}
    how = sel.get("stopped_by")
    deg = d["degree"]
    if d.get("fixed"):
        return f"The distortion was held fixed at degree {deg} (from {d.get('fixed_source')})."
    nd = sel.get("negligible_degree")
    words = {
        "tolerance": f"degree {nd} was the first whose top term changes no image coordinate by 0.1 µm (Iₙ < 0.1 "
                     f"µm, Palman's tolerance), so degree {deg} was taken",
        "significance": f"degree {nd} was the first whose top coefficient the data cannot tell from zero "
                        f"(|t| < 1.96), so degree {deg} was taken",
        "max_degree": f"no degree up to the camera's maximum made its top term negligible: degree {deg} was taken",
        "fixed_degree": f"the degree was fixed at {deg} by --degree",
        "fixed_distortion": f"the distortion was held fixed at degree {deg}",
        "prior": f"the certificate's degree {deg} was fitted with the certificate as a prior",
    }
    if how in words:
        return "Degree selection: " + words[how] + "."
    # no selection block (an older solution): what the trials alone say
    tried = [t["degree"] for t in d.get("trials") or [] if not t.get("after_stop")]
    if len(tried) > 1 and deg == max(tried):
        return (f"Degree selection: degree {deg}, the highest tried; no lower degree's successor "
                f"was negligible.")
    if len(tried) > 1 and deg + 2 in tried:
        return (f"Degree selection: degree {deg + 2} was the first whose top term was "
                f"negligible, so degree {deg} was taken.")
    return None


def _max_degree_reached(solution) -> bool:
    """``distortion.selection.max_degree_reached``, or (older solutions) the chosen degree is the camera's
    max_degree and was the last tried before any stop."""
    d = solution["distortion"]
    sel = d.get("selection") or {}
    if "max_degree_reached" in sel:
        return bool(sel["max_degree_reached"])
    if d.get("fixed") or len(d.get("trials") or []) < 2:
        return False
    max_deg = (solution.get("camera_config") or {}).get("max_degree")
    tried = [t["degree"] for t in d["trials"] if not t.get("after_stop")]
    return max_deg is not None and d["degree"] == max_deg == max(tried)


def trial_rows(d) -> list[dict]:
    rows = []
    for t in d.get("trials") or []:
        rows.append({
            "degree": t["degree"], "I": t.get("top_influence_um"), "sigma_I": t.get("sigma_influence_um"),
            "own": t.get("own_term_um"), "t": t.get("t", t.get("top_t")), "p": t.get("p", t.get("top_p")),
            "negligible": t.get("negligible"), "criterion": t.get("criterion"), "rms": t.get("rms_um"),
            "n_used": t.get("n_used"), "after_stop": t.get("after_stop", False),
            "chosen": t["degree"] == d["degree"] and not d.get("fixed"),
            "c": t.get("camera_constant_mm"), "c_std": t.get("camera_constant_std_mm"),
        })
    return rows


def _unknown_rows(solution) -> list[dict]:
    p = solution["parameters"]
    n = len(p["names"])
    units = p.get("units") or [""] * n
    extra = {k: p[k] for k in ("std_systematic", "std_total") if p.get(k)}
    return [{"name": p["names"][i], "value": p["values"][i], "std": p["std"][i], "unit": units[i],
             **{k: v[i] for k, v in extra.items()}} for i in range(n)]


def _classical_rows(cmp) -> list[dict]:
    dec, cl = cmp["decorrelated"], cmp["classical"]
    rows = []
    for i in range(6, max(len(dec["names"]), len(cl["names"]))):
        dn = dec["names"][i] if i < len(dec["names"]) else None
        cn = cl["names"][i] if i < len(cl["names"]) else None
        rows.append({"dn": dn, "d_corr": (dec.get("correlation_c") or {}).get(dn),
                     "d_cos": (dec.get("column_cosine_c") or {}).get(dn), "cn": cn,
                     "c_corr": (cl.get("correlation_c") or {}).get(cn),
                     "c_cos": (cl.get("column_cosine_c") or {}).get(cn)})
    return rows


def _rejected_rows(stars, limit=30) -> list[dict]:
    if "rejected" not in stars.colnames:
        return []
    rej = np.flatnonzero(np.asarray(stars["rejected"], bool))
    w = np.maximum(np.abs(np.asarray(stars["wx"], float)[rej]), np.abs(np.asarray(stars["wy"], float)[rej]))
    rej = rej[np.argsort(-w)][:limit]
    cols = ("id", "catalog_id", "x_mm", "y_mm", "vx_um", "vy_um", "wx", "wy", "mag")
    return [{c: (stars[c][i].item() if c in stars.colnames else None) for c in cols} for i in rej]


def _integral(v):
    """A median count as an int where it is one (10.0 -> 10, 9.5 stays)."""
    return int(v) if isinstance(v, (int, float)) and float(v).is_integer() else v


def _trail_summary(s) -> dict | None:
    """The trails block of a fixed camera's solution.json (pipeline/trails/epochs.py) and its shutter, in words
    for the report; None for any other plate."""
    tr = s.get("trails")
    if not isinstance(tr, dict):
        return None
    ep = s.get("epochs") or {}
    shutter = np.asarray(ep.get("shutter_s") or np.empty((0, 2)), float).reshape(-1, 2)
    mid = shutter.mean(axis=1)
    dashes = dict(tr.get("dashes") or {})
    assigned = dashes.pop("assigned", None)
    return {"tracking": ep.get("tracking"), "n_openings": len(shutter) or ep.get("n_openings"),
            "open_s": float(np.median(np.diff(shutter, axis=1))) if len(shutter) else None,
            "period_s": float(np.min(np.diff(mid))) if len(mid) > 1 else None,   # the shortest: a time mark skips
            "t_first_s": ep.get("t_s_min"), "t_last_s": ep.get("t_s_max"),
            "n_trails": tr.get("n_trails"), "matched": tr.get("n_images_matched"), "used": tr.get("n_images_used"),
            "per_trail": _integral(tr.get("images_per_trail_median")),
            "assigned": assigned, "left_out": sum(dashes.values()) if tr.get("dashes") else None,
            "left_out_by": sorted(dashes.items()), "check": tr.get("opening_check")}


def block(value):
    """A free-form block of solution.json (targets, WCS fields, provenance, ...) as rows for the generic table
    macro, its keys in words with their units."""
    if isinstance(value, dict):
        return {"kind": "dict", "rows": [field(k, v) for k, v in value.items() if not isinstance(v, (dict, list))],
                "nested": {field(k, None)[0]: block(v) for k, v in value.items()
                           if isinstance(v, (dict, list)) and v}}
    if isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
        keys = list(dict.fromkeys(k for v in value for k, x in v.items() if not isinstance(x, (dict, list))))
        return {"kind": "records", "columns": [field(k, None)[0] for k in keys],
                "rows": [[field(k, v.get(k))[1] for k in keys] for v in value]}
    if isinstance(value, list):
        return {"kind": "list", "rows": value}
    return {"kind": "scalar", "rows": [value]}


def _error_model(block, global_test) -> dict | None:
    """The centroid error model of a scan (solution.json ``error_model``) in words: what it is, where it
    comes from, its two components, and each global test named by the errors it tests."""
    if not block or (block.get("source") == "none" and block.get("s_floor_um") is None and not block.get("notes")):
        return None       # a star list's errors, or a scan without one: nothing to say
    from pipeline import report_format as rf

    src = block.get("source")
    origin = {"plate": "estimated on this plate's own residuals (variance components)",
              "camera": "the camera's pooled model, given in its config and applied unchanged",
              "none": "none: the detector's formal errors as they are"}.get(src, str(src or rf.DASH))
    from markupsafe import Markup

    rows = [("error of a coordinate", Markup("σ² = s<sub>floor</sub>² + k² σ<sub>formal</sub>²: a floor and a "
                                             "multiple of the detector's formal error")),
            ("where it comes from", origin)]
    if block.get("s_floor_um") is not None:
        fl, fl_s = block["s_floor_um"], block.get("s_floor_std_um")
        floor = rf.um_unit(fl) if fl >= 5e-4 else f"0 {rf.MICRO} (none)"
        if rf._finite(fl_s):
            floor += f" ± {rf.um_unit(fl_s)}"
        rows.append((Markup("floor s<sub>floor</sub>"), floor))
    if block.get("k") is not None:
        k = rf.ratio(block["k"]) + (f" ± {rf.std(block['k_std'])}" if rf._finite(block.get("k_std")) else "")
        rows.append(("factor k on the formal errors", k))
    if rf._finite(block.get("corr_floor_k")):
        rows.append(("correlation of the two estimates", rf.corr(block["corr_floor_k"])))
    if block.get("sigma_formal_um_median") is not None:
        rows.append(("median error of a coordinate", f"{rf.um_unit(block['sigma_formal_um_median'])} formal, "
                                                     f"{rf.um_unit(block.get('sigma_um_median'))} by the model"))
    known = {"model", "source", "s_floor_um", "s_floor_std_um", "k", "k_std", "corr_floor_k", "n_obs", "redundancy",
             "iterations", "converged", "notes", "formal", "modelled", "pixel_phase", "sigma_um_median",
             "sigma_formal_um_median"}
    rows += [field(k, v) for k, v in block.items() if k not in known and not isinstance(v, (dict, list))]
    if block.get("n_obs"):
        it = block.get("iterations")
        rows.append(("estimated from", f"{rf.count(block['n_obs'])} coordinates"
                     + (f" in {it} iterations" if it else "")
                     + ("" if block.get("converged", True) else ", not converged")))
    tests = []
    against = {"plate": "the plate's own error model (1 by construction: says nothing)",
               "camera": "the camera's pooled error model"}.get(src)
    for key, words in (("formal", "the a-priori errors (the detector's formal errors)"), ("modelled", against)):
        t = block.get(key) or {}
        g = t.get("global_test") or {}
        if words and g:
            tests.append({"against": words, "chi2": g.get("chi2"), "dof": g.get("dof"), "p": g.get("p"),
                          "vf": t.get("variance_factor"), "rms": t.get("rms_standardised"), "n": t.get("n_used")})
    phase = block.get("pixel_phase")
    phase_words = None
    if phase:
        amp = f"{rf.um_unit(phase.get('amplitude_um'))} ± {rf.um_unit(phase.get('std_um'))}"
        if phase.get("amplitude_px") is not None:
            amp += f" ({rf.sig(phase['amplitude_px'], 2)} px)"
        verdict = ("significant and removed from the positions" if phase.get("corrected")
                   else "not significant, left as it is")
        phase_words = (f"Pixel-phase bias (a shift of a centroid towards the pixel's centre, a sin 2π phase): "
                       f"amplitude {amp}, t = {rf.tstat(phase.get('t'))}; {verdict} "
                       f"(the limit is |t| > {rf.sig(phase.get('t_limit'), 2)}).")
    summary_against = {"plate": "against the plate's own error model", "camera": "against the camera's pooled "
                       "error model"}.get(src, "against the a-priori errors")
    return {"rows": rows, "tests": tests, "phase": phase_words, "notes": list(block.get("notes") or []),
            "global_against": summary_against}


#: Words and units of the targets' columns (DIRECTIONS.ecsv), in the order the report shows them.
TARGET_HEADERS = {
    "id": "target", "t_s": "t after DATE-OBS [s]", "x_mm": "x [mm]", "y_mm": "y [mm]",
    "ra_deg": "right ascension (ICRS) [°]", "dec_deg": "declination (ICRS) [°]",
    "sigma_ra_cosdec": "σ of ra cos dec [″]", "sigma_dec": "σ of dec [″]",
    "sigma_dec_orient": "σ of dec from the orientation [″]",
    "az_deg": "azimuth (observed) [°]", "alt_deg": "altitude (observed) [°]",
}
#: The targets' flags, said in the one column of remarks.
TARGET_FLAGS = {"outside_format": "beyond the plate's format", "extrapolated": "beyond the stars (extrapolated)",
                "outside_exposure": "outside the exposure"}


def targets_context(directions) -> dict | None:
    """The targets' table for the report (headers in words with units, every row), and their plate places."""
    if directions is None:
        return None
    cols = [c for c in TARGET_HEADERS if c in directions.colnames]

    def shown(c, v):  # a direction to 1e-7 deg (0.4 mas), its errors in arcsec to 1 mas, flags in words
        v = v.item() if hasattr(v, "item") else v
        if isinstance(v, bool):
            return "yes" if v else "no"
        if isinstance(v, float) and c.endswith("_deg"):
            return f"{v:.7f}"
        if isinstance(v, float) and c.startswith("sigma_"):
            return f"{v:.3f}"
        if isinstance(v, float) and c.endswith("_mm"):
            return f"{v:.3f}"
        if isinstance(v, float) and c == "t_s":
            return f"{v:.3f}"
        return v

    xy = None
    if {"x_mm", "y_mm"} <= set(directions.colnames):
        xy = (np.asarray(directions["x_mm"], float), np.asarray(directions["y_mm"], float),
              [str(v) for v in directions["id"]] if "id" in directions.colnames else [""] * len(directions))
    flags = [c for c in TARGET_FLAGS if c in directions.colnames]

    def remarks(row):
        said = [TARGET_FLAGS[c] for c in flags if bool(row[c])]
        return "; ".join(said) if said else "–"

    return {"headers": [TARGET_HEADERS[c] for c in cols] + (["remarks"] if flags else []),
            "rows": [[shown(c, row[c]) for c in cols] + ([remarks(row)] if flags else []) for row in directions],
            "xy": xy}


def _orientation_sets(block):
    """The orientation-sets block (pipeline/trails/sets.py) for its table, or None."""
    if not block:
        return None
    iv = block.get("intervals_s") or []
    rows = [dict(r, t0=iv[r["set"]][0] if r["set"] < len(iv) else None,
                 t1=iv[r["set"]][1] if r["set"] < len(iv) else None) for r in block["sets"]]
    return {"n_sets": block["n_sets"], "rms_um": block["rms_um"], "variance_factor": block["variance_factor"],
            "rows": rows, "tests": block.get("difference_test") or []}


def plate_context(solution: dict, stars, *, image=None, colour=None, directions=None, progress=None) -> dict:
    """Everything the plate template shows, from solution.json, the star table and (optionally) the scan
    and the targets measured on the plate (``directions``: the DIRECTIONS table, shown first); ``progress(done,
    total)`` after each figure."""
    s = solution
    d = s["distortion"]
    meta = s.get("metadata") or {}
    pixsize = meta.get("pixsize_um")
    plate_size = (s.get("camera_config") or {}).get("plate_size_mm")
    pp = s.get("principal_point_mm") or {}
    if colour is None:
        colour = _colour(stars, s)
    targets = targets_context(directions)
    figures = {   # each drawn when called: a figure takes seconds on a large plate
        "plate": lambda: fig.plate_map(
            stars, image=image, pixsize_um=pixsize, plate_size_mm=plate_size,
            title=("the scan" if image is not None else "the plate") + ": used, rejected and unmatched images"
            + (" and the targets" if targets and targets["xy"] else ""),   # a pass's epochs: no plate place
            polarity=stars.meta.get("polarity") if hasattr(stars, "meta") else None,
            targets=targets["xy"] if targets else None),
        "residual_maps": lambda: fig.residual_maps(stars),
        "residuals_against": lambda: fig.residuals_against(stars, colour, (pp.get("x", 0.0), pp.get("y", 0.0))),
        "correlation": lambda: fig.correlation_heatmap(s["correlation"]["names"], s["correlation"]["matrix"]),
        "degrees": lambda: fig.degree_curves(d, _certificate_for_plot(s)),
        "wcs": lambda: fig.wcs_deviation((s.get("wcs") or {}).get("deviation_map") or {},
                                         (s.get("wcs") or {}).get("tolerance"), pixsize),
    }
    for k, name in enumerate(figures, start=1):
        figures[name] = figures[name]()
        if progress is not None:
            progress(k, len(figures))
    cmp = s.get("classical_comparison") or {}
    blocks = {k: block(s[k]) for k in ("targets", "provenance") if s.get(k)}
    if (s.get("disc_confusion") or {}).get("applied"):   # a modern scan's saturated cores: nothing to say
        blocks["disc_confusion"] = block(s["disc_confusion"])
    from pipeline.trails.epochs import trail_rows

    trails = trail_rows(stars)
    worst = sorted(trails, key=lambda r: -1.0 if r["rms_um"] is None else r["rms_um"], reverse=True)[:TRAIL_ROWS]
    if s.get("wcs"):   # the map is drawn; the grid is the fit's, not a reader's
        blocks["wcs"] = block({k: v for k, v in s["wcs"].items() if k not in ("deviation_map", "grid")})
    return {
        "title": f"Plate {s['plate']}",
        "s": s, "d": d,
        "status": (s.get("status") or {}).get("value"),
        "warnings": plate_warnings(s, stars),
        "selection_words": selection_words(d),
        "trials": trial_rows(d),
        "unknowns": _unknown_rows(s),
        "has_systematic": bool((s["parameters"].get("std_systematic") or s["parameters"].get("std_total"))),
        "classical": _classical_rows(cmp) if cmp.get("available") else None,
        "cmp": cmp,
        "weak": s.get("weakest"),
        "wcs": s.get("wcs"),
        "rejected": _rejected_rows(stars, REJECTED_ROWS),
        "rejected_truncated": "rejected" in stars.colnames and int(np.sum(stars["rejected"])) > REJECTED_ROWS,
        "trails": worst,
        "trails_total": len(trails),
        "trail_summary": _trail_summary(s),
        "osets": _orientation_sets(s.get("orientation_sets")),
        "blocks": blocks,
        "error_model": _error_model(s.get("error_model"), s.get("global_test")),
        "targets": targets,
        "arrows": "used" in stars.colnames and int(np.sum(stars["used"])) <= fig.MAX_ARROWS,
        "figures": figures,
        "colour_from": None if colour is None else "B-V",
    }


def _certificate_for_plot(s):
    cert = s.get("certificate")
    if not cert:
        return None
    return {"R_cm": s["distortion"]["R_cm"], **cert}


def plate_report(red, progress=None) -> str:
    """The per-plate report.html of a :class:`pipeline.reduce.Reduction` (the scan's thumbnail for an image);
    ``progress(done, total)`` after each figure."""
    image = getattr(red.plate, "image", None) if getattr(red.plate, "kind", None) == "image" else None
    return render("plate.html.j2", **plate_context(red.solution, red.stars, image=image, progress=progress))


def plate_report_from_files(folder, plate_file=None) -> str:
    """A plate report from a reduction folder (solution.json, stars.ecsv) and, for a scan, the plate file."""
    from pipeline.paths import ReductionDir

    d = ReductionDir.at(folder)
    solution, stars = d.load_solution(check=False), d.load_stars()
    image = None
    if plate_file is not None and solution.get("kind") == "image":
        from pipeline.io import read_plate
        image = read_plate(plate_file).image
    return render("plate.html.j2", **plate_context(solution, stars, image=image))


def targets_report(folder, directions) -> str:
    """DIRECTIONS.html (``measure``): the targets first (their table, marked on the plate), then the plate's
    report; the reduction folder and the directions table."""
    from pipeline.paths import ReductionDir

    d = ReductionDir.at(folder)
    solution, stars = d.load_solution(check=False), d.load_stars()
    ctx = plate_context(solution, stars, directions=directions)
    ctx["title"] = f"Targets on plate {solution['plate']}"
    return render("plate.html.j2", **ctx)
