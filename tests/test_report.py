"""Reports rendered from solution.json / series.json shapes: the contract's fields shown when present,
sections left out when absent, every figure a decodable PNG, and the figures' numbers against truth."""
import base64
import html
import re

import numpy as np
import pytest
from astropy.table import Table

from pipeline import model, propagate, report
from pipeline import report_figures as figs
from pipeline.series import pool_series

R_CM = 2.5
A_TRUE = [0.15, -2.0e-3]


def _stars(n=300, seed=1, half_mm=30.0, rho_limit_cm=None):
    """A star table as reduce writes it: used, rejected and unmatched stars with residuals."""
    rng = np.random.default_rng(seed)
    x, y = rng.uniform(-half_mm, half_mm, n), rng.uniform(-half_mm, half_mm, n)
    if rho_limit_cm is not None:
        keep = np.hypot(x, y) / 10 < rho_limit_cm
        x, y, n = x[keep], y[keep], int(keep.sum())
    t = Table({"x_mm": x, "y_mm": y, "id": np.arange(1, n + 1)})
    matched = rng.random(n) < 0.9
    rejected = matched & (rng.random(n) < 0.03)
    t["matched"] = matched
    t["used"] = matched & ~rejected
    t["rejected"] = rejected
    t["catalog_id"] = np.where(matched, np.arange(n) + 1000, -1)
    t["mag"] = np.where(matched, rng.uniform(3, 9, n), np.nan)
    t["vx_um"] = np.where(matched, rng.normal(0, 1.0, n), np.nan)
    t["vy_um"] = np.where(matched, rng.normal(0, 1.0, n), np.nan)
    t["wx"] = np.where(matched, t["vx_um"], np.nan)
    t["wy"] = np.where(matched, t["vy_um"], np.nan)
    t["bv"] = rng.uniform(-0.2, 1.6, n)
    return t


def _trial(degree, A, sd, c=99.98):
    m = (degree - 1) // 2
    return {"degree": degree, "top_influence_um": 3.0 / degree, "sigma_influence_um": 0.02, "own_term_um": 5.0,
            "t": 12.0 / degree, "p": 0.3 if degree == 7 else 1e-6, "negligible": degree == 7,
            "criterion": "significance" if degree == 7 else None, "rms_um": 1.5, "n_used": 250,
            "A": list(A[:m]), "A_std": [sd] * m, "A_cov": np.diag([sd**2] * m).tolist(),
            "camera_constant_mm": c, "camera_constant_std_mm": 6e-4, "after_stop": degree == 7}


def _solution(plate="p1", *, full=True, A=A_TRUE, temp=7.0, epoch="1976-01-01T22:00:00", c=99.98):
    A = list(A)
    names = ["azimuth", "altitude", "swing", "c", "x0", "y0", "A1", "A3"]
    corr = np.eye(len(names))
    corr[3, 6] = corr[6, 3] = 0.56
    s = {
        "plate": plate, "camera": "test-small", "epoch_utc": epoch, "source": f"data/{plate}.csv",
        "kind": "starlist", "n_detected": 300, "n_matched": 270, "n_used": 262, "n_rejected": 8,
        "rms_um": 1.46, "sigma0_um": 1.5, "variance_factor": 0.95,
        "global_test": {"chi2": 480.2, "dof": 516, "p": 0.86},
        "camera_constant_mm": {"value": c, "std": 6e-4},
        "principal_point_mm": {"x": 0.01, "y": -0.02, "std_x": 1e-3, "std_y": 1e-3},
        "axis": {"azimuth_deg": 120.0, "altitude_deg": 60.0, "swing_deg": 30.0, "parity": 1},
        "distortion": {"R_cm": R_CM, "degree": 5, "A": A, "A_std": [5e-3, 1e-4], "fixed": False,
                       "fixed_source": None, "rho_max_cm": 4.2, "rho_min_cm": 0.1,
                       "trials": [_trial(3, A, 5e-3, c), _trial(5, A, 5e-3, c), _trial(7, A + [1e-5], 5e-3, c)]},
        "parameters": {"names": names, "values": [120.0, 60.0, 30.0, c, 0.01, -0.02] + A,
                       "std": [1e-4, 1e-4, 1e-4, 6e-4, 1e-3, 1e-3, 5e-3, 1e-4],
                       "units": ["deg"] * 3 + ["mm"] * 3 + ["um/cm^3", "um/cm^5"]},
        "correlation": {"names": names, "matrix": corr.tolist()},
        "metadata": {"weather": {"temperature_c": temp}},
        "camera_config": {"max_degree": 7, "plate_size_mm": [60.0, 60.0]},
    }
    if full:   # the fields the other engineers add (shared contract of common.md)
        s["status"] = {"value": "suspect", "reasons": ["epoch outside the Earth-orientation tables"]}
        s["warnings"] = ["distortion extrapolated beyond the outermost star"]
        s["distortion"]["selection"] = {"stopped_by": "significance", "negligible_degree": 7,
                                        "max_degree_reached": True}
        s["wcs"] = {"ctype": "TPV", "max_deviation_mm": 2.5e-4, "ok": False}
        s["error_model"] = {"kind": "magnitude law", "ref_um": 1.2, "slope_um_per_mag": 0.1}
        s["targets"] = [{"id": 1, "ra_deg": 10.5, "dec_deg": -3.25}, {"id": 2, "ra_deg": 11.0, "dec_deg": -3.5}]
        s["parameters"]["std_systematic"] = [2e-4] * 8
        s["parameters"]["std_total"] = [3e-4] * 8
        s["certificate"] = {"use": "prior", "A": [0.149, -1.9e-3], "A_cov": [[1e-6, 0], [0, 1e-9]], "degree": 5,
                            "residual_rms_um": 0.12, "dc_mm": 4e-4, "k_um_per_cm": 0.0}
    return s


def _images(html):
    """Every <img> source of a page, decoded (all must be embedded PNGs)."""
    srcs = re.findall(r'<img src="([^"]+)"', html)
    out = []
    for src in srcs:
        assert src.startswith("data:image/png;base64,"), src[:60]
        data = base64.b64decode(src.split(",", 1)[1])
        assert data[:8] == b"\x89PNG\r\n\x1a\n"
        out.append(data)
    return out


def _text(page):
    """The words a reader sees: no stylesheet, no tags, entities resolved."""
    page = re.sub(r"<style>.*?</style>", "", page, flags=re.S)
    return html.unescape(re.sub(r"\s+", " ", re.sub(r"<[^>]+>", " ", re.sub(r'src="[^"]+"', "", page))))


def test_distortion_band_is_the_propagated_std_of_the_curve():
    assert report.distortion_band_um is propagate.distortion_band_um     # re-exported for series.py, joint.py
    rng = np.random.default_rng(7)
    A0 = np.array([0.15, -2.0e-3, 1e-5])
    L = rng.normal(size=(3, 3)) * np.array([3e-3, 1e-4, 2e-6])
    C = L @ L.T
    rho = np.linspace(0, 4, 9)
    draws = rng.multivariate_normal(A0, C, size=40000)
    dr = np.array([model.radial_distortion_um(rho, R_CM, a) for a in draws])
    band = propagate.distortion_band_um(rho, R_CM, C)
    assert band[0] == 0 and band[np.argmin(abs(rho - R_CM))] == pytest.approx(0, abs=1e-12)
    ok = band > 0
    assert np.allclose(dr.std(axis=0)[ok], band[ok], rtol=0.03)
    assert np.all(propagate.distortion_band_um(rho, R_CM, []) == 0)


def test_binned_mean_vectors_recover_an_injected_field():
    rng = np.random.default_rng(3)
    x, y = rng.uniform(-50, 50, 20000), rng.uniform(-50, 50, 20000)
    vx, vy = 0.02 * x + rng.normal(0, 0.5, x.size), -0.01 * y + rng.normal(0, 0.5, x.size)
    xc, yc, mx, my, n = figs.binned_mean_vectors(x, y, vx, vy, bins=5, extent=(-50, 50, -50, 50))
    X, Y = np.meshgrid(xc, yc)
    assert n.sum() == x.size
    # each cell's mean is the field at the cell's centre within 4 standard errors: per star the noise (0.5 um)
    # and the field's spread over a cell of 20 mm (0.02 um/mm * 20 mm / sqrt(12))
    se_x = np.sqrt(0.5**2 + (0.02 * 20 / np.sqrt(12)) ** 2) / np.sqrt(n)
    se_y = np.sqrt(0.5**2 + (0.01 * 20 / np.sqrt(12)) ** 2) / np.sqrt(n)
    assert np.all(np.abs(mx - 0.02 * X) < 4 * se_x)
    assert np.all(np.abs(my + 0.01 * Y) < 4 * se_y)


def test_thumbnail_keeps_a_star_of_one_pixel_on_a_negative():
    img = np.full((1000, 1400), 30000.0) + np.linspace(0, 5000, 1400)[None, :]   # a sky gradient
    img[612, 873] = 100.0                                                         # a dark star
    thumb, b = figs.downsample(img, max_px=200, polarity="negative")
    assert b == 7 and thumb.shape == (1000 // 7, 1400 // 7)
    assert np.unravel_index(np.argmin(thumb), thumb.shape) == (612 // 7, 873 // 7)
    # the gradient is gone: the sky is flat to a few counts around the star's depth
    assert np.ptp(np.delete(thumb.ravel(), np.argmin(thumb))) < 0.05 * abs(thumb.min())


def test_plate_report_shows_every_contract_field():
    s = _solution()
    page = report.render("plate.html.j2", **report.plate_context(s, _stars()))
    text = _text(page)
    assert "{{" not in page and "None" not in text and "nan" not in text
    assert 'class="badge suspect"' in page
    assert "This solution is suspect: epoch outside the Earth-orientation tables" in text
    assert "distortion extrapolated beyond the outermost star" in text
    assert "max_degree 7" in text                                # max degree reached, in words
    assert "cannot tell from zero (|t| < 1.96), so degree 5 was taken" in text
    assert "99.98000 mm ± 0.60 um" in text                      # c with its error in um
    assert "120.00000° ± 0.36″" in text                          # angles with their errors in arcsec
    assert "0.1500 ± 0.0050" in text                              # A1 to its std's digits
    assert "significance" in text and "after the stop" in text   # the trial's criterion and the stop
    assert "0.250 um" in text and "beyond its tolerance" in text  # the WCS deviation of a star list (mm -> um)
    assert "magnitude law" in text and "10.5" in text            # error model, targets
    assert "Certificate (prior): degree 5" in text and "moves c by 0.400 um" in text
    assert "std, systematic" in text and "0.72″" in text         # fixed distortion's systematic std
    assert len(_images(page)) == 5                               # plate, residual maps, against, corr, degrees


def test_plate_report_degrades_gracefully_without_the_new_fields():
    s = _solution(full=False)
    s.pop("camera_config")
    stars = _stars(rho_limit_cm=2.0)
    page = report.render("plate.html.j2", **report.plate_context(s, stars))
    text = _text(page)
    assert "badge" not in page.split("<main>")[1].split("</h1>")[0]     # no status, no badge
    assert 'id="wcs"' not in page and "Error model" not in text and "Targets" not in text
    assert "No used star lies beyond R = 2.5 cm" in text                 # all stars inside 2 cm
    assert "std, systematic" not in text
    assert len(_images(page)) == 5


def test_plate_warning_for_few_stars_beyond_r():
    s = _solution(full=False)
    stars = _stars(n=400, half_mm=20.0)             # rho up to 2.8 cm: a few stars beyond R = 2.5 cm
    n_beyond = int((np.hypot(stars["x_mm"] - 0.01, stars["y_mm"] + 0.02)[stars["used"]] / 10 > R_CM).sum())
    assert 0 < n_beyond < report.FEW_BEYOND_R
    words = report.plate_warnings(s, stars)
    assert any(w.startswith(f"Only {n_beyond} of the") for w in words)


def test_series_report_from_pooled_solutions(tmp_path):
    rng = np.random.default_rng(11)
    sols = []
    for k in range(5):
        A = [A_TRUE[0] + rng.normal(0, 5e-3), A_TRUE[1] + rng.normal(0, 1e-4)]
        sols.append(_solution(f"p{k}", full=False, A=A, temp=2.0 + 3 * k, epoch=f"197{k}-03-01T21:00:00",
                              c=99.98 + 2e-3 * k))
        folder = tmp_path / f"p{k}"
        folder.mkdir()
        st = _stars(seed=k)
        st["vy_um"] = st["vy_um"] + 0.8                        # a shift common to all plates
        st.write(folder / "stars.ecsv", format="ascii.ecsv")
    result = pool_series(sols)
    result["scanner_pattern"] = {"axis": "y", "x_mm": [-30, 0, 30], "dy_um": [0.5, -0.2, 0.4],
                                 "band_um": [0.1, 0.1, 0.1], "p": 0.001}
    page = report.series_report(result, sols, red_dir=tmp_path)
    text = _text(page)
    assert "{{" not in page and "None" not in text
    assert "used stars of 5 plates" in text                          # the pooled residual map read them
    assert "The scanner's pattern" in text
    assert re.search(r"A1: (homogeneous|varies)", text)            # the homogeneity tests in words
    assert len(_images(page)) == 5                                   # curves, residual map, date, temp, scanner
    # without the star tables: the map is left out with a note, not an error
    page = report.series_report(result, sols)
    assert "were not found" in _text(page) and len(_images(page)) == 4
