"""HTML reports of a plate and of a series: tables and plots a person reads in a browser (self-contained)."""
from __future__ import annotations

import base64
import html
import io

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from pipeline import model  # noqa: E402

STYLE = """
body{font-family:system-ui,sans-serif;margin:2em;max-width:1100px;color:#222}
table{border-collapse:collapse;margin:0.6em 0 1.4em}
td,th{border:1px solid #ccc;padding:3px 8px;text-align:right;font-variant-numeric:tabular-nums}
th{background:#f0f0f0} td.l,th.l{text-align:left}
h1{font-size:1.5em} h2{font-size:1.15em;margin-top:1.6em;border-bottom:1px solid #ddd}
.warn{color:#a40} img{max-width:100%}
"""


def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    plt.close(fig)
    return '<img src="data:image/png;base64,' + base64.b64encode(buf.getvalue()).decode() + '">'


def _fmt(v, digits=6):
    if v is None:
        return "-"
    if isinstance(v, (bool, np.bool_)):
        return str(bool(v))
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        if not np.isfinite(v):
            return "-"
        return f"{v:.{digits}g}"
    return html.escape(str(v))


def table(rows, header=None, left_cols=1) -> str:
    """An HTML table from rows of values (first ``left_cols`` columns left-aligned)."""
    out = ["<table>"]
    if header:
        out.append("<tr>" + "".join(f'<th class="{"l" if i < left_cols else ""}">{html.escape(str(h))}</th>'
                                    for i, h in enumerate(header)) + "</tr>")
    for r in rows:
        out.append("<tr>" + "".join(f'<td class="{"l" if i < left_cols else ""}">{_fmt(v)}</td>'
                                    for i, v in enumerate(r)) + "</tr>")
    out.append("</table>")
    return "\n".join(out)


def page(title, body) -> str:
    return (f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
            f"<style>{STYLE}</style></head><body><h1>{html.escape(title)}</h1>\n{body}\n</body></html>\n")


def distortion_band_um(rho_cm, R_cm, A_cov):
    """1-sigma band of dr(rho) from the covariance of A, um."""
    rho = np.asarray(rho_cm, float)
    n = len(A_cov)
    if n == 0:
        return np.zeros_like(rho)
    G = np.stack([rho * (rho**2 - R_cm**2) * rho ** (2 * j) for j in range(n)], axis=1)
    return np.sqrt(np.einsum("ij,jk,ik->i", G, np.asarray(A_cov), G))


def _residual_plot(stars):
    used = np.asarray(stars["used"], bool)
    rej = np.asarray(stars["rejected"], bool)
    x, y = np.asarray(stars["x_mm"]), np.asarray(stars["y_mm"])
    vx, vy = np.asarray(stars["vx_um"]), np.asarray(stars["vy_um"])
    fig, ax = plt.subplots(1, 2, figsize=(12, 5.5))
    scale = 5.0  # mm of plot per um of residual
    ax[0].quiver(x[used], y[used], vx[used], vy[used], angles="xy", scale_units="xy", scale=1 / scale,
                 width=0.002, color="k")
    ax[0].plot(x[rej], y[rej], "rx", ms=5, label=f"rejected ({rej.sum()})")
    ax[0].plot(x[~used & ~rej], y[~used & ~rej], ".", color="0.75", ms=2, label="not matched")
    ax[0].set_aspect("equal")
    ax[0].set_xlabel("x [mm]")
    ax[0].set_ylabel("y [mm]")
    ax[0].set_title(f"residuals ({scale:g} mm of arrow = 1 um)")
    ax[0].legend(loc="upper right", fontsize=8)
    r = np.hypot(x, y)
    vr = (vx * x + vy * y) / np.where(r > 0, r, 1)
    ax[1].plot(r[used], vr[used], ".", ms=2, color="k")
    ax[1].axhline(0, color="0.5", lw=0.8)
    ax[1].set_xlabel("r [mm]")
    ax[1].set_ylabel("radial residual [um]")
    ax[1].set_title("radial residuals")
    return _png(fig)


def curve_plot(curves, title):
    """curves: list of (label, rho_cm, dr_um, band_um or None, style)."""
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for label, rho, dr, band, style in curves:
        ax.plot(rho, dr, style, label=label, lw=1.2 if style != "-" else 2)
        if band is not None:
            ax.fill_between(rho, dr - band, dr + band, alpha=0.25)
    ax.axhline(0, color="0.5", lw=0.8)
    ax.set_xlabel("rho [cm]")
    ax.set_ylabel("dr [um]")
    ax.set_title(title)
    if len(curves) <= 12:
        ax.legend(fontsize=8)
    return _png(fig)


def plate_report(red) -> str:
    """The per-plate report.html."""
    s = red.solution
    d = s["distortion"]
    chi = s["global_test"]
    summary = [
        ("plate", s["plate"]), ("camera", s["camera"]), ("epoch (UTC)", s["epoch_utc"]),
        ("source", s["source"]), ("stars detected / matched / used", f"{s['n_detected']} / {s['n_matched']} / "
                                                                      f"{s['n_used']}"),
        ("rejected by data snooping", s["n_rejected"]),
        ("residual RMS per coordinate [um]", s["rms_um"]), ("sigma0 [um]", s["sigma0_um"]),
        ("variance factor", s["variance_factor"]),
        ("global test chi2 / dof / p", f"{chi['chi2']:.1f} / {chi['dof']} / {chi['p']:.3g}"),
        ("identification", f"{s['identification']['method']}, votes {s['identification']['votes']} "
                           f"(next {s['identification']['votes_second_best']}), parity {s['axis']['parity']}"),
        ("linearisation check [um]", s["adjustment"]["linearisation_um"]),
    ]
    p = s["parameters"]
    prm = [(n, v, e, u, e * 3600 if u == "deg" else None)
           for n, v, e, u in zip(p["names"], p["values"], p["std"], p["units"])]
    body = [table(summary, left_cols=1)]
    body.append("<h2>Unknowns</h2>" + table(prm, ["unknown", "value", "std", "unit", "std [arcsec]"]))
    corr = np.asarray(s["correlation"]["matrix"])
    names = s["correlation"]["names"]
    body.append("<h2>Correlations</h2>" + table([[n, *[f"{c:+.3f}" for c in row]] for n, row in zip(names, corr)],
                                                ["", *names]))
    trials = [(t["degree"], t["top_influence_um"], t["rms_um"], t.get("top_t"), t.get("top_p"), t.get("n_used"),
               "after the stop (for the series)" if t.get("after_stop") else "")
              for t in d["trials"]]
    fixed = f" (fixed, from {html.escape(str(d['fixed_source']))})" if d["fixed"] else ""
    body.append(f"<h2>Distortion: degree {d['degree']}{fixed}, R = {d['R_cm']} cm</h2>")
    body.append(table([(f"A{2 * i + 1}", a, sd) for i, (a, sd) in enumerate(zip(d["A"], d["A_std"]))],
                      ["coefficient", "value", "std"]))
    body.append("<p>Degree selection (plate-model.md): the first degree whose top coefficient influences the "
                "image coordinates by less than 0.1 um stops the search; the optimal degree is the one before."
                "</p>" + table(trials, ["degree", "top influence [um]", "rms [um]", "t of top", "p of top",
                                        "stars used", ""]))
    rho = np.linspace(0, max(d["rho_max_cm"], 1e-3), 200)
    curves = [("dr", rho, model.radial_distortion_um(rho, d["R_cm"], d["A"]),
               distortion_band_um(rho, d["R_cm"], red.fit.A_cov) if not d["fixed"] else None, "-")]
    body.append(curve_plot(curves, f"radial distortion, degree {d['degree']} (1-sigma band)"))
    cmp = s.get("classical_comparison", {})
    if cmp.get("available"):
        dec, cl = cmp["decorrelated"], cmp["classical"]
        rows = []
        for i in range(max(len(dec["names"]), len(cl["names"])) - 6):
            dn = dec["names"][6 + i] if 6 + i < len(dec["names"]) else None
            cn = cl["names"][6 + i] if 6 + i < len(cl["names"]) else None
            rows.append((dn or "", dec["correlation_c"].get(dn) if dn else None,
                         dec["column_cosine_c"].get(dn) if dn else None, cn or "",
                         (cl["correlation_c"] or {}).get(cn) if cn else None,
                         cl["column_cosine_c"].get(cn) if cn else None))
        body.append("<h2>Camera constant and distortion: decorrelated against classical form</h2>"
                    f"<p>Decorrelated: rank {dec['rank']} of {dec['n_unknowns']}, condition {dec['condition']:.3g}. "
                    f"Classical free polynomial with c: rank {cl['rank']} of {cl['n_unknowns']}, condition "
                    f"{cl['condition']:.3g}: <b>{html.escape(cmp['verdict'])}</b>.</p>"
                    + table(rows, ["decorrelated", "corr(c, .)", "column cosine with c", "classical",
                                   "corr(c, .)", "column cosine with c"], left_cols=1))
    weak = s.get("weakest")
    if weak:
        body.append("<h2>Weakest unknowns</h2><p>Variance inflation by correlation (largest first); the weakest "
                    f"direction (eigenvalue {weak['weakest_direction']['eigenvalue']:.3g} of the unit-diagonal "
                    "normal matrix): " + ", ".join(f"{n} {v:+.2f}" for n, v in
                                                   weak['weakest_direction']['components'].items()) + "</p>"
                    + table(list(weak["vif"].items())[:6], ["unknown", "variance inflation"]))
    body.append("<h2>Residuals</h2>" + _residual_plot(red.stars))
    st = red.stars
    rej = np.flatnonzero(np.asarray(st["rejected"], bool))
    if len(rej):
        w = np.maximum(np.abs(np.asarray(st["wx"])[rej]), np.abs(np.asarray(st["wy"])[rej]))
        rej = rej[np.argsort(-w)][:30]
        rows = [(int(st["id"][i]), int(st["catalog_id"][i]), st["x_mm"][i], st["y_mm"][i], st["vx_um"][i],
                 st["vy_um"][i], st["wx"][i], st["wy"][i]) for i in rej]
        body.append(f"<h2>Rejected by data snooping ({s['n_rejected']}, |w| > {s['adjustment']['k_crit']})</h2>"
                    + table(rows, ["id", "catalogue id", "x [mm]", "y [mm]", "vx [um]", "vy [um]", "wx", "wy"]))
    return page(f"Plate {s['plate']}", "\n".join(body))


def series_report(result, solutions) -> str:
    """The series report.html: every plate's curve, the pooled curve with its band, coefficients over time,
    trends against temperature and date, and (where computed) the joint adjustment and the fixed-distortion gain.
    """
    p = result["pooled"]
    R = p["R_cm"]
    rho = np.asarray(p["curve"]["r_cm"])
    curves = []
    for rec in result["plates"]:
        if "A" in rec:
            curves.append((rec["plate"], rho, model.radial_distortion_um(rho, R, rec["A"]), None,
                           "--" if rec["used"] else ":"))
    curves.append(("pooled", rho, np.asarray(p["curve"]["dr_um"]), np.asarray(p["curve"]["band_um"]), "-"))
    body = [table([("camera", result["camera"]), ("plates / used", f"{result['n_plates']} / {result['n_used']}"),
                   ("common degree", p["degree"]), ("R [cm]", R)])]
    body.append("<h2>Pooled distortion</h2>" + curve_plot(curves, "per-plate curves (dashed) and the pooled curve "
                                                                   "with its 1-sigma band"))
    body.append(table([(f"A{2 * j + 1}", a, sd, t2) for j, (a, sd, t2) in enumerate(zip(p["A"], p["A_std"],
                                                                                       p["tau2"]))],
                      ["coefficient", "pooled", "std", "extra variance tau^2"]))
    body.append("<h2>Plate-to-plate statistics</h2>" + table(
        [(c["name"], c["mean"], c["std"], c["sem"], c["chi2"], c["dof"], c["p_homogeneous"],
          "yes" if c["homogeneous"] else "NO") for c in result["coefficients"]],
        ["coefficient", "weighted mean", "std over plates", "sem", "chi2", "dof", "p (homogeneous)", "homogeneous"]))
    by_plate = {s["plate"]: s for s in solutions}
    rows = []
    for rec in result["plates"]:
        s = by_plate[rec["plate"]]
        rows.append((rec["plate"], rec["epoch_utc"][:10], rec["used"], rec["degree_selected"],
                     s["camera_constant_mm"]["value"], s["camera_constant_mm"]["std"], s["rms_um"],
                     rec["reason"] or ""))
    body.append("<h2>Plates</h2>" + table(rows, ["plate", "epoch", "used", "degree", "c [mm]", "std c [mm]",
                                                 "rms [um]", "reason"]))
    # coefficients and camera constant over time
    used = [r for r in result["plates"] if "A" in r]
    if used:
        from astropy.time import Time
        t = Time([r["epoch_utc"] for r in used]).decimalyear
        m = len(p["A"])
        fig, ax = plt.subplots(1, m + 1, figsize=(4 * (m + 1), 3.2))
        for j in range(m):
            ax[j].errorbar(t, [r["A"][j] for r in used], yerr=[r["A_std"][j] for r in used], fmt="o", ms=3)
            ax[j].axhline(p["A"][j], color="k", lw=0.8)
            ax[j].set_title(f"A{2 * j + 1} [{model.parameter_unit(f'A{2 * j + 1}')}]")
        cs = [by_plate[r["plate"]]["camera_constant_mm"] for r in used]
        ax[m].errorbar(t, [c["value"] for c in cs], yerr=[c["std"] for c in cs], fmt="o", ms=3)
        ax[m].set_title("c [mm]")
        for a in ax:
            a.set_xlabel("year")
        fig.tight_layout()
        body.append("<h2>Over time</h2>" + _png(fig))
    # the sections below are nested so that the series stage owns all of its report
    def _series_trends_html(result, solutions):
        """Trend table and the camera constant against temperature and date (part of series_report)."""
        trends = result.get("trends") or []
        if not trends:
            return []
        rows = [(t["quantity"], t["against"], t["n"], t["slope"], t["slope_std"], t["slope_unit"], t["t"], t["p"],
                 t["extra_std"], "yes" if t["significant"] else ("-" if t["significant"] is None else "no"))
                for t in trends]
        out = ["<h2>Trends</h2><p>Weighted linear regression of each plate's value (at the common degree) on "
               "temperature and date; where the formal errors do not explain the scatter an extra variance is "
               "added (Paule-Mandel), p from Student's t with n - 2 degrees of freedom. The camera constant is "
               "regressed in um about the plates' mean.</p>"
               + table(rows, ["quantity", "against", "n", "slope", "std", "unit", "t", "p", "extra std (y unit)",
                              "significant (5%)"])]
        by_plate = {s["plate"]: s for s in solutions}
        D = result["pooled"]["degree"]
        pts = []
        for rec in result["plates"]:
            s = by_plate.get(rec["plate"])
            if not rec["used"] or s is None:
                continue
            tr = next((t for t in s["distortion"]["trials"] if t["degree"] == D), {})
            temp = s.get("metadata", {}).get("weather", {}).get("temperature_c")
            pts.append((rec["epoch_utc"], temp, tr.get("camera_constant_mm", s["camera_constant_mm"]["value"]),
                        tr.get("camera_constant_std_mm", s["camera_constant_mm"]["std"])))
        ct = [t for t in trends if t["quantity"] == "c" and t["slope"] is not None]
        if pts and ct:
            from astropy.time import Time
            year = Time([p[0] for p in pts]).decimalyear
            temp = np.array([np.nan if p[1] is None else p[1] for p in pts], float)
            off = ct[0]["offset_mm"]
            c_um = (np.array([p[2] for p in pts]) - off) * 1000
            c_std = np.array([p[3] for p in pts]) * 1000
            fig, ax = plt.subplots(1, 2, figsize=(11, 3.6))
            for a, x, t in zip(ax, (temp, year), (("temperature", "T [deg C]"), ("date", "year"))):
                a.errorbar(x, c_um, yerr=c_std, fmt="o", ms=3)
                tr = next((q for q in ct if q["against"] == t[0]), None)
                if tr is not None:
                    xs = np.linspace(np.nanmin(x), np.nanmax(x), 2)
                    a.plot(xs, tr["value_at_ref"] + tr["slope"] * (xs - tr["x_ref"]), "k-", lw=1,
                           label=f"{tr['slope']:+.3g} +- {tr['slope_std']:.2g} {tr['slope_unit']} (p {tr['p']:.2g})")
                    a.legend(fontsize=8)
                a.set_xlabel(t[1])
                a.set_ylabel(f"c - {off:.4f} mm [um]")
            fig.tight_layout()
            out.append(_png(fig))
        return out


    def _series_joint_html(result):
        """The joint adjustment against the pooled mean (part of series_report)."""
        if "joint" not in result:
            return []
        j, cmp_ = result["joint"], result["comparison"]
        out = ["<h2>Joint adjustment of the series</h2><p>One adjustment of all pooled plates: a common "
               "distortion, each plate its own orientation, camera constant and principal point (reduced through "
               "the block structure). <b>Plate-to-plate variation of the distortion is not modelled</b> in it: its "
               "covariance is the formal one of the star residuals, while the pooled covariance carries the "
               "plate-to-plate variance tau^2 where the homogeneity test rejects.</p>",
               table([("plates / stars", f"{j['n_plates']} / {j['n_stars']}"), ("sigma0 [um]", j["sigma0_um"]),
                      ("variance factor", j["variance_factor"]), ("degrees of freedom", j["dof"]),
                      ("iterations / converged", f"{j['iterations']} / {j['converged']}"),
                      ("seconds", j["seconds"])]),
               table([(c["name"], c["joint"], c["joint_std"], c["pooled"], c["pooled_std"], c["difference"],
                       c["difference_in_pooled_std"]) for c in cmp_["coefficients"]],
                     ["coefficient", "joint", "std", "pooled", "std", "joint - pooled", "in pooled std"])]
        cv = cmp_["curve"]
        rho = np.asarray(cv["r_cm"])
        dj, dp = np.asarray(cv["joint_um"]), np.asarray(cv["pooled_um"])
        fig, ax = plt.subplots(1, 2, figsize=(11, 3.8))
        ax[0].plot(rho, dp, "-", lw=2, label="pooled")
        ax[0].fill_between(rho, dp - cv["pooled_band_um"], dp + np.asarray(cv["pooled_band_um"]), alpha=0.25)
        ax[0].plot(rho, dj, "--", lw=1.5, label="joint")
        ax[0].fill_between(rho, dj - cv["joint_band_um"], dj + np.asarray(cv["joint_band_um"]), alpha=0.25)
        ax[0].set_ylabel("dr [um]")
        ax[0].legend(fontsize=8)
        ax[1].plot(rho, dj - dp, "k-", label="joint - pooled")
        ax[1].fill_between(rho, -np.asarray(cv["pooled_band_um"]), cv["pooled_band_um"], alpha=0.2,
                           label="pooled 1-sigma")
        ax[1].axhline(0, color="0.5", lw=0.8)
        ax[1].set_ylabel("difference [um]")
        ax[1].legend(fontsize=8)
        for a in ax:
            a.set_xlabel("rho [cm]")
        fig.tight_layout()
        out.append(_png(fig) + f"<p>Largest |joint - pooled| over the radii carrying stars: "
                               f"{cmp_['max_abs_difference_um']:.3g} um "
                               f"({cmp_['max_difference_in_pooled_band']:.2g} of the pooled band).</p>")
        return out


    def _series_gain_html(result):
        """Standard errors before and after applying the pooled distortion (part of series_report)."""
        if "gain" not in result:
            return []
        g = result["gain"]
        src = ", ".join(g["distortion"]["sources"])
        same = g["distortion"]["is_this_series_pooled"]
        out = [f"<h2>Gain of the fixed distortion</h2><p>{g['n_plates']} plates reduced again with the distortion "
               f"held fixed (from {html.escape(src)}; this series' pooled distortion: "
               f"{'yes' if same else 'no' if same is not None else '-'}). 'after' treats the distortion as exact; "
               f"'after, total' adds the pooled distortion's own covariance.</p>",
               table([(s["quantity"], s["unit"], s["median_std_before"], s["median_std_after"],
                       s["median_std_after_total"], s["median_ratio"]) for s in g["summary"]],
                     ["unknown", "unit", "median std before", "median std after", "after, total",
                      "median ratio after/before"])]
        out.append(table([(p["plate"], p["degree_before"], p["c"]["std_before"] * 1000, p["c"]["std_after"] * 1000,
                           None if p["c"]["std_after_total"] is None else p["c"]["std_after_total"] * 1000,
                           p["swing"]["std_before"] * 3600, p["swing"]["std_after"] * 3600,
                           (p["c_after_mm"] - p["c_before_mm"]) * 1000) for p in g["plates"]],
                         ["plate", "degree before", "std c before [um]", "after [um]", "after, total [um]",
                          "std swing before [arcsec]", "after [arcsec]", "c after - before [um]"]))
        return out

    body.extend(_series_trends_html(result, solutions))
    body.extend(_series_joint_html(result))
    body.extend(_series_gain_html(result))
    return page(f"Series of camera {result['camera']}", "\n".join(body))

