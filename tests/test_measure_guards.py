"""measure refuses or flags what would otherwise be a silent wrong answer, and keeps its covariance to a size
that fits (targets of a reduced simulated star list)."""
import numpy as np
import pytest
from astropy.table import Table

from conftest import run_cli
from pipeline import directions, measure
from pipeline.errors import PlateError


@pytest.fixture(scope="module")
def reduced(small_plates, tmp_path_factory):
    from pipeline.cli import main

    out = tmp_path_factory.mktemp("guards")
    assert main(["reduce", str(small_plates / "plates" / "ts-002.csv"), "--out", str(out)]) == 0
    return out / "ts-002"


def _targets(path, text):
    path.write_text(text)
    return path


def test_epoch_a_day_away_refused(reduced, tmp_path, capsys):
    t = _targets(tmp_path / "t.csv", "x_mm,y_mm,t_s\n1.0,2.0,1e9\n")
    rc, _, err = run_cli(capsys, "measure", reduced, t, "--out", tmp_path / "d.ecsv")
    assert rc == 2 and "t_s" in err and not (tmp_path / "d.ecsv").exists()


def test_empty_cell_is_no_zero(reduced, tmp_path, capsys):
    t = _targets(tmp_path / "t.csv", "x_mm,y_mm\n1.0,2.0\n,3.0\n")
    rc, _, err = run_cli(capsys, "measure", reduced, t, "--out", tmp_path / "d.ecsv")
    assert rc == 2 and "x_mm" in err


def test_epoch_outside_the_exposure_flagged(reduced, tmp_path, capsys):
    t = _targets(tmp_path / "t.csv", "x_mm,y_mm,t_s\n1.0,2.0,0.5\n1.0,2.0,600\n")
    rc, out, _ = run_cli(capsys, "measure", reduced, t, "--out", tmp_path / "d.ecsv")
    assert rc == 0 and "1 flagged" in out
    assert list(Table.read(tmp_path / "d.ecsv")["outside_exposure"]) == [False, True]


@pytest.mark.parametrize("at", ["nan", "inf", ","])
def test_pass_epochs_must_be_numbers(reduced, tmp_path, capsys, at):
    t = _targets(tmp_path / "t.csv", "x_mm,y_mm,t_s\n1.0,2.0,-1\n1.1,2.1,0\n1.2,2.2,1\n1.3,2.3,2\n")
    rc, _, err = run_cli(capsys, "measure", reduced, t, "--out", tmp_path / "d.ecsv", "--fit-pass", "--at", at)
    assert rc == 2, err


def test_fixed_camera_target_needs_its_epoch(tmp_path):
    plate = directions.OrientedPlate(params=np.zeros(6), cov=np.eye(6), names=(), terms=(), parity=1, R_cm=1.0,
                                     epoch=None, site=None, weather=None, tracking="fixed")
    t = _targets(tmp_path / "t.csv", "x_mm,y_mm\n1.0,2.0\n")
    with pytest.raises(PlateError, match="t_s"):
        measure.read_targets(t, plate)


def test_many_targets_get_the_covariance_factored(reduced, tmp_path, capsys, monkeypatch):
    """Above the limit the factors, whose product is the very matrix written below it."""
    rng = np.random.default_rng(3)
    xy = rng.uniform(-20, 20, (12, 2))
    t = _targets(tmp_path / "t.csv", "x_mm,y_mm\n" + "".join(f"{x:.4f},{y:.4f}\n" for x, y in xy))
    assert run_cli(capsys, "measure", reduced, t, "--out", tmp_path / "full.ecsv")[0] == 0
    full = np.load(tmp_path / "full.cov.npy")
    monkeypatch.setattr(measure, "FULL_COV_MAX_TARGETS", 5)
    assert run_cli(capsys, "measure", reduced, t, "--out", tmp_path / "parts.ecsv")[0] == 0
    assert not (tmp_path / "parts.cov.npy").exists()
    p = np.load(tmp_path / "parts.cov-parts.npz")
    G = p["G_radec_arcsec"].reshape(-1, p["C_p"].shape[0])
    rebuilt = G @ p["C_p"] @ G.T
    for i in range(2):
        for j in range(2):
            rebuilt[2 * np.arange(12) + i, 2 * np.arange(12) + j] += p["meas_radec_arcsec2"][:, i, j]
    np.testing.assert_allclose(rebuilt, full, rtol=1e-10, atol=1e-14)


def test_directions_table_described(reduced, tmp_path, capsys):
    t = _targets(tmp_path / "t.csv", "x_mm,y_mm,t_s\n1.0,2.0,0.5\n")
    assert run_cli(capsys, "measure", reduced, t, "--out", tmp_path / "d.ecsv")[0] == 0
    d = Table.read(tmp_path / "d.ecsv")
    assert [c for c in d.colnames if not d[c].description] == []
    assert d.meta["PLATE"] == "ts-002" and d.meta["MJD-OBS"] > 40000
    from astropy.time import Time
    dt = (Time(d["utc"][0]) - Time(d.meta["DATE-OBS"])).sec
    assert abs(dt - 0.5) < 1e-3
