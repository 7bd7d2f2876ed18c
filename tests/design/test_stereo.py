"""Pre-analysis: the generic engine, the stereo model of Efendić, the design config and outputs."""
import argparse
import json

import numpy as np
import pytest
import yaml

import pipeline  # noqa: F401  (IERS settings first)
from pipeline.design import core, stereo
from pipeline.design import run_design, write_design, add_design_parser, cmd_design
from pipeline.errors import ConfigError

from _support import ROOT as REPO
CONFIG = REPO / "configs" / "design" / "efendic-umk1318.yaml"
B, C = 3.0, 0.1  # m
COL = {n: i for i, n in enumerate(stereo.ALL_UNKNOWNS)}


@pytest.fixture(scope="module")
def base_cfg():
    return yaml.safe_load(CONFIG.read_text())


@pytest.fixture(scope="module")
def result():
    return run_design(CONFIG)


def random_geometry(rng, n=20):
    s = rng.uniform(1, 30, n)
    mid = rng.uniform(-20, 20, n)
    a = rng.uniform(-15, 15, n)         # a fixed coordinate that may be x or z
    depth = rng.uniform(8, 40, n)       # a fixed depth (y)
    ymid = s / 2 + rng.uniform(3, 30, n)  # keeps both ends in front (y > 0)
    return s, mid, a, depth, ymid


# ---- the stereo model: (1a)-(1c) and the distance equations ----

def test_distance_coefficients_equal_endpoint_differences():
    rng = np.random.default_rng(1)
    s, mid, a, y, ym = random_geometry(rng)
    b, c = 2.7, 0.085
    z = a
    # parallel to x: ends at x_M -/+ s/2, same y, z; (5) from v_x, (5a) from v_z
    e1 = stereo.point_coefficients(mid - s / 2, y, z, b, c)
    e2 = stereo.point_coefficients(mid + s / 2, y, z, b, c)
    np.testing.assert_allclose(stereo.distance_x_coefficients(s, mid, y, z, b, c),
                               e2[:, 0] - e1[:, 0], rtol=1e-10, atol=1e-9)
    np.testing.assert_allclose(stereo.height_x_coefficients(s, mid, y, z, b, c),
                               e2[:, 2] - e1[:, 2], rtol=1e-10, atol=1e-9)
    # parallel to y at x = mid: (6) from v_y, (6a) from v_z
    x = mid
    e1 = stereo.point_coefficients(x, ym - s / 2, z, b, c)
    e2 = stereo.point_coefficients(x, ym + s / 2, z, b, c)
    np.testing.assert_allclose(stereo.distance_y_coefficients(s, ym, x, z, b, c),
                               e2[:, 1] - e1[:, 1], rtol=1e-10, atol=1e-9)
    np.testing.assert_allclose(stereo.height_y_coefficients(s, ym, x, z, b, c),
                               e2[:, 2] - e1[:, 2], rtol=1e-10, atol=1e-9)
    # parallel to z: ends at z_M -/+ s/2 at x, y; (7) from v_z
    zm = a
    e1 = stereo.point_coefficients(x, y, zm - s / 2, b, c)
    e2 = stereo.point_coefficients(x, y, zm + s / 2, b, c)
    np.testing.assert_allclose(stereo.distance_z_coefficients(s, zm, x, y, b, c),
                               e2[:, 2] - e1[:, 2], rtol=1e-10, atol=1e-9)


def test_printed_forms_differ_by_the_slips():
    s, xm, y, z, x = 10.0, 4.0, 12.0, -2.0, 7.0
    d = stereo.distance_x_coefficients(s, xm, y, z, B, C)
    p = stereo.distance_x_coefficients(s, xm, y, z, B, C, printed=True)
    # -s^2/4 instead of +s^2/4 in dphi1; -b^2 instead of +b^2 in dphi2
    assert d[COL["dphi1"]] - p[COL["dphi1"]] == pytest.approx(s ** 3 / (2 * y * B))
    assert d[COL["dphi2"]] - p[COL["dphi2"]] == pytest.approx(-2 * s * B / y)
    d7 = stereo.distance_z_coefficients(s, 6.0, x, y, B, C)
    p7 = stereo.distance_z_coefficients(s, 6.0, x, y, B, C, printed=True)
    assert d7[COL["dphi1"]] == pytest.approx(s * (y ** 2 + x ** 2 - x * B) / (y * B))
    assert p7[COL["dphi1"]] == pytest.approx(-s * (y ** 2 - x * B) / (y * B))


def _intersect(x1, z1, x2, b, c1, c2):
    """Normal-case model point from image 1 (x', z') and image 2 (x')."""
    y = b / (x1 / c1 - x2 / c2)
    return np.array([x1 * y / c1, y, z1 * y / c1])


def _image(P, centre, c, phi):
    """Image x', z' of P in a camera at `centre` looking along +y, turned by phi about z."""
    d = P - centre
    ca, sa = np.cos(phi), np.sin(phi)
    xc, yc = ca * d[0] + sa * d[1], -sa * d[0] + ca * d[1]
    return c * xc / yc, c * d[2] / yc


@pytest.mark.parametrize("unknown", ["db", "dck", "dphi1", "dphi2"])
def test_point_coefficients_are_the_normal_case_derivatives(unknown):
    """(1a)-(1c) against finite differences of a normal-case intersection (up to one sign per unknown)."""
    rng = np.random.default_rng(7)
    h = 1e-7

    def recon(P, e):
        x1, z1 = _image(P, np.zeros(3), C, e if unknown == "dphi1" else 0.0)
        x2, _ = _image(P, np.array([B, 0.0, 0.0]), C, e if unknown == "dphi2" else 0.0)
        # the model assumes the nominal normal case, except a wrong base or c_k2
        return _intersect(x1, z1, x2, B + (e if unknown == "db" else 0.0),
                          C, C + (e if unknown == "dck" else 0.0))

    signs = []
    for _ in range(10):
        P = np.array([rng.uniform(-15, 20), rng.uniform(8, 40), rng.uniform(-4, 10)])
        np.testing.assert_allclose(recon(P, 0.0), P, rtol=1e-12)
        num = (recon(P, h) - recon(P, -h)) / (2 * h)
        ana = stereo.point_coefficients(*P, B, C)[:, COL[unknown]]
        np.testing.assert_allclose(np.abs(num), np.abs(ana), rtol=1e-5, atol=1e-6 * np.abs(ana).max())
        big = np.abs(ana) > 1e-6 * np.abs(ana).max()
        signs.append(np.sign(num[big] * ana[big]))
    signs = np.concatenate(signs)
    assert np.all(signs == signs[0])  # one sign convention for the unknown, all rows, all points


def test_rotation_columns_are_rigid_tilts():
    x, y, z = 2.0, 17.0, -3.0
    a = stereo.point_coefficients(x, y, z, B, C)
    # dchi: rotation about y (v_x = z, v_z = -x); domega: rotation about x (v_y = -z, v_z = y)
    np.testing.assert_array_equal(a[:, COL["dchi"]], [z, 0, -x])
    np.testing.assert_array_equal(a[:, COL["domega"]], [0, -z, y])


# ---- weights ----

def test_weights_equal_propagated_endpoint_precisions():
    rng = np.random.default_rng(3)
    s, mid, a, y, ym = random_geometry(rng)
    z = a
    var8 = stereo.point_variance_factors  # (m_x^2, m_y^2, m_z^2) / (m_px/(b c))^2

    def pair(p1, p2, i):
        return var8(*p1)[..., i] + var8(*p2)[..., i]

    x1, x2 = mid - s / 2, mid + s / 2
    np.testing.assert_allclose(1 / stereo.weight_distance_x(s, mid, y), pair((x1, y, z), (x2, y, z), 0))
    np.testing.assert_allclose(1 / stereo.weight_height_x(y, z), pair((x1, y, z), (x2, y, z), 2))
    y1, y2 = ym - s / 2, ym + s / 2
    np.testing.assert_allclose(1 / stereo.weight_distance_y(s, ym), pair((mid, y1, z), (mid, y2, z), 1))
    np.testing.assert_allclose(1 / stereo.weight_height_y(s, ym, z), pair((mid, y1, z), (mid, y2, z), 2))
    z1, z2 = a - s / 2, a + s / 2
    np.testing.assert_allclose(1 / stereo.weight_distance_z(s, a, y), pair((mid, y, z1), (mid, y, z2), 2))


def test_weight_of_distance_3_is_1_1_in_metres():
    p3 = stereo.K_PAPER * stereo.weight_distance_x(40.0, 1.5, 30.0)
    assert round(float(p3), 1) == 1.1
    assert float(p3) == pytest.approx(1.1229, abs=1e-4)


def test_m0_from_distance_3_and_unit_weight(result, base_cfg):
    mpx, b, c = 10e-6, 3.0, 0.1
    m_s3 = 30.0 * np.sqrt(2 * 1.5 ** 2 + 40 ** 2 / 2) * mpx / (b * c)
    assert result["m0_mm"] == pytest.approx(m_s3 * 1e3, rel=1e-12)
    assert result["m0_mm"] == pytest.approx(28.364, abs=1e-3)
    r = run_design(dict(base_cfg, m0="unit_weight"))
    assert r["m0_mm"] == pytest.approx(np.sqrt(1e6 / 1.23) * mpx / (b * c) * 1e3, rel=1e-12)
    assert r["m0_mm"] / result["m0_mm"] == pytest.approx(np.sqrt(1.1228618604810452), rel=1e-9)


# The printed table of the paper (its absolute mean errors), as far as the project has it: the seed
# copy withholds the table; these two figures of variant A are the ones quoted to the project.
# (variant, unknown): (printed value, half a unit of its last printed digit), in mm / cc.
PRINTED = {
    ("A", "db"): (0.84, 0.005),
    ("A", "domega"): (24.8, 0.05),
}


def _m0_window_mm(result):
    """The m0 [mm] for which every PRINTED figure is reproduced to its rounding (lo, hi)."""
    rows = {v["variant"]: v["mean_errors"] for v in result["variants"]}
    lo, hi = 0.0, np.inf
    for (var, n), (val, half) in PRINTED.items():
        per_mm = rows[var][n] / result["m0_mm"]   # mean errors are linear in m0
        lo, hi = max(lo, (val - half) / per_mm), min(hi, (val + half) / per_mm)
    return lo, hi


def test_printed_figures_imply_one_m0(result, base_cfg):
    """One m0 reproduces every printed figure: the model is the paper's up to m0; that m0 (18.006-18.038 mm)
    is not the paper's stated one (distance no. 3: 28.36 mm), nor any reading of (8)-(10) in docs section 5."""
    lo, hi = _m0_window_mm(result)
    assert lo < hi
    assert (lo, hi) == (pytest.approx(18.0062, abs=1e-3), pytest.approx(18.0384, abs=1e-3))
    m_s3 = result["m0_mm"]
    assert 1.5724 < m_s3 / hi < m_s3 / lo < 1.5753
    k, unit = stereo.K_PAPER, run_design(dict(base_cfg, m0="unit_weight"))["m0_mm"]
    readings = {"distance 3": m_s3, "unit weight": unit, "sqrt(2 1.23)": m_s3 / np.sqrt(2 * 1.23),
                "pi/2": m_s3 / (np.pi / 2), "sqrt(0.4)": m_s3 * np.sqrt(0.4), "18 mm": 18.0,
                "one end of no. 3": 18.5, "p3 taken as 1.1": unit / np.sqrt(1.1),
                "distance 7": unit / np.sqrt(k * stereo.weight_distance_y(24.0, 18.0))}
    for name, m0 in readings.items():
        assert not lo <= m0 <= hi, name
    assert lo <= np.sqrt(k) * 2e-5 * 1e3 <= hi   # would need m_px/(b c_k) = 2e-5 /m, stated nowhere
    # with an m0 inside the window, every printed figure to its rounding, end to end
    fitted = run_design(dict(base_cfg, m0={"value_mm": 0.5 * (lo + hi)}))
    rows = {v["variant"]: v["mean_errors"] for v in fitted["variants"]}
    for (var, n), (val, half) in PRINTED.items():
        assert abs(rows[var][n] - val) <= half, (var, n, rows[var][n])


# ---- the generic engine ----

def test_one_unknown_closed_form():
    a = np.array([1.0, -2.0, 0.5, 3.0])
    p = np.array([2.0, 1.0, 4.0, 0.5])
    cof = core.cofactors(a[:, None], p, ["u"])
    m0 = 0.7
    assert core.mean_errors(cof, m0)["u"] == pytest.approx(m0 / np.sqrt(np.sum(p * a ** 2)), rel=1e-12)
    # a full weight matrix equal to diag(p) gives the same
    cof2 = core.cofactors(a[:, None], np.diag(p), ["u"])
    assert cof2.q("u") == pytest.approx(cof.q("u"), rel=1e-12)


def test_two_unknowns_closed_form_and_units():
    rng = np.random.default_rng(5)
    A = rng.normal(size=(6, 2))
    p = rng.uniform(0.5, 2, 6)
    N = A.T @ (p[:, None] * A)
    Qtrue = np.linalg.inv(N)
    cof = core.cofactors(A, p, ["t", "r"])
    np.testing.assert_allclose(cof.Q, Qtrue, rtol=1e-10)
    me = core.mean_errors(cof, 2.0, {"t": core.unit_factor("mm"), "r": core.unit_factor("cc")})
    assert me["t"] == pytest.approx(2.0 * np.sqrt(Qtrue[0, 0]) * 1000, rel=1e-10)
    assert me["r"] == pytest.approx(2.0 * np.sqrt(Qtrue[1, 1]) * 636619.772, rel=1e-9)
    assert core.unit_factor("arcsec") == pytest.approx(206264.8062, rel=1e-9)


def test_rank_deficiency_found_and_named():
    rng = np.random.default_rng(11)
    a, b = rng.normal(size=8), rng.normal(size=8)
    p = rng.uniform(0.5, 2, 8)
    # u1 and u2 only as u1 + 2 u2 (scaled by 1e4 to show the test is unit-independent); u4 absent
    A = np.column_stack([a, 1e4 * 2 * a, b, np.zeros(8)])
    names = ["u1", "u2", "u3", "u4"]
    cof = core.cofactors(A, p, names)
    assert cof.rank == 2
    assert cof.undetermined == ("u1", "u2", "u4")
    assert cof.determined == ("u3",)
    assert "zero column" in cof.reasons["u4"] and "u2" in cof.reasons["u1"]
    # the null direction: u1 = +1, u2 = -1/(2e4)
    k = np.flatnonzero(np.abs(cof.null_space[3]) == 0)
    v = cof.null_space[:, k[0]]
    assert v[1] / v[0] == pytest.approx(-0.5e-4, rel=1e-8)
    # free: the estimable variance of u3 (u1, u2 merged); fixed: u1, u2 held at zero
    Pa, Pb = np.sum(p * a * a), np.sum(p * b * b)
    Pab = np.sum(p * a * b)
    assert cof.q("u3") == pytest.approx(1 / (Pb - Pab ** 2 / Pa), rel=1e-9)
    assert core.cofactors(A, p, names, policy="fixed").q("u3") == pytest.approx(1 / Pb, rel=1e-12)
    assert core.mean_errors(cof, 1.0)["u1"] is None


def test_ratios():
    assert core.ratios({"a": 2.0, "b": None, "c": 3.0}, {"a": 4.0, "b": 1.0, "c": None}) == \
        {"a": 0.5, "b": None, "c": None}


# ---- the Efendić case ----

def test_equation_counts_match_the_paper(result):
    assert [v["variant"] for v in result["variants"]] == list("ABCDEFG")
    assert [v["equations"] for v in result["variants"]] == [17, 11, 9, 10, 6, 4, 5]


def test_undetermined_unknowns_per_variant(result):
    """The paper's table: E-G drop dck and dchi (all distances at x = b/2 = 1.5 m: db ~ dck; none
    parallel to x: no dchi) and report db, dphi, domega."""
    und = {v["variant"]: set(v["undetermined"]) for v in result["variants"]}
    assert all(u == set() for u in und.values())
    for v in result["variants"]:
        if v["variant"] in "EFG":
            assert v["dropped"] == ["dck", "dchi"]
            assert set(v["with_all_unknowns"]["undetermined"]) == {"db", "dck", "dchi"}
            assert "not separable" in v["with_all_unknowns"]["reasons"]["db"]
            for n in ("db", "dphi", "domega"):
                assert v["mean_errors"][n] > 0
        else:
            assert v["dropped"] == []
        for n in v["dropped"]:
            assert v["mean_errors"][n] is None and v["ratio_to_reference"][n] is None
    assert result["options"]["height_differences"] == "tilt_only"       # the printed (5a), (6a)
    assert {c["options"].get("height_differences") for c in result["comparisons"]} >= {"full"}


def test_variant_unknowns_and_drop_are_validated(base_cfg):
    v = [dict(base_cfg["variants"][0], drop=["dchi"], unknowns=["db"])]
    with pytest.raises(ConfigError, match="either unknowns or drop"):
        run_design(dict(base_cfg, variants=v, reference="A"))
    v = [dict(base_cfg["variants"][0], drop=["dkappa"])]
    with pytest.raises(ConfigError, match="drop must be a list"):
        run_design(dict(base_cfg, variants=v, reference="A"))
    v = [{k: x for k, x in base_cfg["variants"][0].items() if k != "drop"}]
    r = run_design(dict(base_cfg, variants=[dict(v[0], unknowns=["db", "dphi"])], reference="A"))
    assert r["variants"][0]["dropped"] == ["dck", "domega", "dchi"] and r["variants"][0]["mean_errors"]["db"] > 0


def test_point_weights_from_the_end_points_errors(base_cfg):
    """Model (8): the diagonal of the full covariance gives the paper's weights; a y distance's length and
    height equations correlate as the closed form says; without height differences both weightings agree."""
    d = {e["id"]: e for e in base_cfg["distances"]}
    dists = [dict(d[i], height_difference=d[i]["axis"] != "z") for i in (3, 7, 13)]
    C = stereo.equation_covariance(dists, [])
    _, p, labels = stereo.equations(dists, [], B, 0.1)   # camera constant 0.1 m: the weights do not depend on it
    assert labels == ["3 (5)", "3 (5a)", "7 (6)", "7 (6a)", "13 (7)"]
    np.testing.assert_allclose(stereo.K_PAPER / np.diag(C), p, rtol=1e-12)
    y1, y2, z = 18 - 12, 18 + 12, -2.0
    corr = C[2, 3] / np.sqrt(C[2, 2] * C[3, 3])
    assert corr == pytest.approx(z * (y1**3 + y2**3) / np.sqrt((y1**4 + y2**4) * z**2 * (y1**2 + y2**2)))
    assert abs(corr) > 0.9 and C[0, 2] == 0 and C[4, 0] == 0
    no_h = [dict(e, height_difference=False) for e in base_cfg["distances"]]
    a = run_design(dict(base_cfg, distances=no_h, weights="diagonal", variants=[{"name": "A",
                        "distances": [1, 2, 3, 6, 7, 10, 11, 12, 13, 14], "drop": ["domega", "dchi"]}]))
    b = run_design(dict(base_cfg, distances=no_h, weights="points", variants=[{"name": "A",
                        "distances": [1, 2, 3, 6, 7, 10, 11, 12, 13, 14], "drop": ["domega", "dchi"]}]))
    for n in ("db", "dck", "dphi"):
        assert a["variants"][0]["mean_errors"][n] == pytest.approx(b["variants"][0]["mean_errors"][n], rel=1e-10)
    full = run_design(dict(base_cfg, weights="points"))
    assert full["options"]["weights"] == "points"
    assert full["comparisons"][1]["options"] == {"weights": "diagonal"}


def test_reference_ratio_is_one(result):
    a = result["variants"][0]
    assert a["variant"] == result["reference"] == "A"
    assert all(r == 1.0 for r in a["ratio_to_reference"].values())
    assert result["units"] == {"db": "mm", "dck": "mm", "dphi": "cc", "domega": "cc", "dchi": "cc"}


def test_tilts_closed_form_with_tilt_only_height_differences(base_cfg):
    """With the printed (5a), (6a), domega and dchi are decoupled: m = rho m0 / sqrt(sum p s^2)."""
    r = run_design(dict(base_cfg, height_differences="tilt_only"))
    m0 = r["m0_mm"] * 1e-3
    k = stereo.K_PAPER
    d = {e["id"]: e for e in base_cfg["distances"]}
    for v in r["variants"]:
        xs = [d[i] for i in v["distances"] if d[i]["axis"] == "x"]
        ys = [d[i] for i in v["distances"] if d[i]["axis"] == "y"]
        sx = sum(k * stereo.weight_height_x(e["y_m"], e["z_m"]) * e["s_m"] ** 2 for e in xs)
        sy = sum(k * stereo.weight_height_y(e["s_m"], e["mid_m"], e["z_m"]) * e["s_m"] ** 2 for e in ys)
        assert v["mean_errors"]["domega"] == pytest.approx(core.RHO_CC * m0 / np.sqrt(sy), rel=1e-9)
        if xs:
            assert v["mean_errors"]["dchi"] == pytest.approx(core.RHO_CC * m0 / np.sqrt(sx), rel=1e-9)
        else:
            assert v["mean_errors"]["dchi"] is None


def test_variant_f_dphi_closed_form(base_cfg):
    """F: 2 distances parallel to y at x = 1.5 m: (6) fixes one db/dck combination and dphi, (6a) domega."""
    r = run_design(dict(base_cfg, height_differences="tilt_only"))
    f = next(v for v in r["variants"] if v["variant"] == "F")
    assert f["rank"] == 3
    # (6) alone: dphi from two equations in (db - 15 dck) and dphi (phi coefficient -2 y_M s / b)
    k = stereo.K_PAPER
    s, ym = np.array([24.0, 6.0]), np.array([18.0, 9.0])
    A = np.column_stack([s / B, -2 * ym * s / B])
    p = k * stereo.weight_distance_y(s, ym)
    q = np.linalg.inv(A.T @ (p[:, None] * A))[1, 1]
    assert f["mean_errors"]["dphi"] == pytest.approx(core.RHO_CC * r["m0_mm"] * 1e-3 * np.sqrt(q), rel=1e-9)


def test_points_give_their_coordinate_equations(base_cfg):
    cfg = dict(base_cfg, points=[{"name": "P1", "x_m": -10.0, "y_m": 20.0, "z_m": 3.0},
                                 {"name": "P2", "x_m": 12.0, "y_m": 28.0, "z_m": -1.5, "control": ["z"]}],
               reference="P", variants=[{"name": "P", "points": ["P1", "P2"], "expected_equations": 4},
                         {"name": "Q", "distances": [7], "points": ["P2"]}])
    r = run_design(cfg)
    assert [v["equations"] for v in r["variants"]] == [4, 3]
    A, p, labels = stereo.equations([], [dict(cfg["points"][0], control=["x", "y", "z"])], B, C)
    assert labels == ["P1 x", "P1 y", "P1 z"]
    np.testing.assert_allclose(A, stereo.point_coefficients(-10.0, 20.0, 3.0, B, C))
    np.testing.assert_allclose(p, stereo.K_PAPER / np.array([200.0 ** 2, 20.0 ** 4, 60.0 ** 2]))


# ---- config validation, outputs, CLI ----

def _write(tmp_path, data, name="d.yaml"):
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data))
    return path


def test_unknown_keys_are_errors_naming_the_file(tmp_path, base_cfg):
    path = _write(tmp_path, dict(base_cfg, colour="red"))
    with pytest.raises(ConfigError, match=r"d\.yaml: .*colour"):
        run_design(path)
    bad = dict(base_cfg, distances=base_cfg["distances"][:1] + [dict(base_cfg["distances"][1], x_m=1.0)])
    with pytest.raises(ConfigError, match=r"d2\.yaml: distance 2 .*x_m"):
        run_design(_write(tmp_path, bad, "d2.yaml"))
    (tmp_path / "d3.yaml").write_text("name: x\nb_m: 3\nc_k_mm: 100\nm_px_um: 10\n"
                                      "distances:\n  - {no: 1, axis: x, s_m: 1, mid_m: 0, y_m: 5, z_m: 1}\n"
                                      "variants: [{name: A, distances: [1]}]\n")
    with pytest.raises(ConfigError, match=r"d3\.yaml: .*'id'"):
        run_design(tmp_path / "d3.yaml")


def test_expected_equations_are_checked(base_cfg):
    v = [dict(base_cfg["variants"][0], expected_equations=16)]
    with pytest.raises(ConfigError, match="variant A: 17 equations"):
        run_design(dict(base_cfg, variants=v))


def test_bad_choices_are_errors(base_cfg):
    for key, val in [("dphi_image", 3), ("rotation_unit", "mm"), ("unknowns", ["db", "dkappa"]),
                     ("reference", "Z"), ("height_differences", "some")]:
        with pytest.raises(ConfigError):
            run_design(dict(base_cfg, **{key: val}))


def test_write_design_and_cli(tmp_path, result):
    out = tmp_path / "out"
    ap = argparse.ArgumentParser()
    add_design_parser(ap.add_subparsers(dest="cmd"))
    args = ap.parse_args(["design", str(CONFIG), "--out", str(out)])
    assert args.func(args) == 0
    data = json.loads((out / "design.json").read_text())
    e = next(v for v in data["variants"] if v["variant"] == "E")
    assert e["mean_errors"]["dck"] is None and e["mean_errors"]["db"] > 0 and e["mean_errors"]["dphi"] > 0
    assert data["variants"][0]["mean_errors"] == pytest.approx(result["variants"][0]["mean_errors"])
    rows = (out / "design.csv").read_text().splitlines()
    assert rows[0].startswith("variant,equations,rank,m_db_mm,")
    assert len(rows) == 8 and rows[5].split(",")[4] == "-" and rows[5].endswith(",dck;dchi")
    md = (out / "design.md").read_text()
    assert "| E | 6 | 5.028 | - |" in md and "## Comparison: height differences full" in md
    assert not list(out.glob(".*.tmp"))
    # writing again replaces the files in place (same content for the same design)
    before = (out / "design.json").read_text()
    paths = write_design(result, out)
    assert [p.name for p in paths] == ["design.json", "design.csv", "design.ecsv", "design.md", "design.html"]
    assert (out / "design.json").read_text() == before
    from pipeline.cli import main
    assert main(["design", str(tmp_path / "missing.yaml"), "--out", str(out)]) == 2  # cli.main: user error
