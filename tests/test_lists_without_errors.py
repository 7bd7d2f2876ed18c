"""Star lists without error columns, as other projects' comparators write them (the simulator's
``starlist.error_columns: false``), of two precisions in one series, with a camera that states none."""
import json

import numpy as np
import pytest
import yaml

from conftest import REPO, SMALL_SERIES

NOISE_UM = {"nx-1": 0.8, "nx-2": 0.8, "nx-3": 3.0, "nx-4": 3.0}


@pytest.fixture(scope="module")
def series_without_errors(tmp_path_factory):
    from pipeline.cli import main
    from pipeline.simulate import simulate_series

    root = tmp_path_factory.mktemp("noerr")
    cfg = yaml.safe_load(SMALL_SERIES.read_text())
    cfg["starlist"]["error_columns"] = False
    cfg["plates"] = [{"name": n, "kind": "starlist", "noise_um": s} for n, s in NOISE_UM.items()]
    (root / "series.yaml").write_text(yaml.safe_dump(cfg))
    simulate_series(root / "series.yaml", root / "sim")
    cam = yaml.safe_load((REPO / "configs" / "cameras" / "test-small.yaml").read_text())
    cam.pop("position_sigma_um")
    (root / "cam.yaml").write_text(yaml.safe_dump(cam))
    plates = sorted((root / "sim" / "plates").glob("*.csv"))
    assert main(["reduce", *map(str, plates), "--camera", str(root / "cam.yaml"), "--out", str(root / "red")]) == 0
    assert main(["series", str(root / "red"), "--camera", str(root / "cam.yaml"), "--joint",
                 "--out", str(root / "series")]) == 0
    return root


def test_lists_have_no_error_columns(series_without_errors):
    header = (series_without_errors / "sim" / "plates" / "nx-1.csv").read_text().splitlines()[0]
    assert header == "x_mm,y_mm,flux,id"


def test_each_plate_estimates_its_own_error(series_without_errors):
    for name, noise in NOISE_UM.items():
        sol = json.loads((series_without_errors / "red" / name / "solution.json").read_text())
        assert sol["errors"]["source"] == "none" and sol["global_test"]["tested"] is False
        assert sol["status"]["value"] == "ok", sol["status"]
        # sigma0 within 10 % of the plate's own noise (about 350 stars: its relative std is ~3 %)
        assert abs(sol["sigma0_um"] / noise - 1) < 0.1, (name, sol["sigma0_um"], noise)


def test_series_weighs_plates_as_they_measured(series_without_errors):
    s = json.loads((series_without_errors / "series" / "series.json").read_text())
    assert s["n_used"] == len(NOISE_UM)
    # with each plate in its own a-posteriori scale the joint adjustment's variance factor is 1; with the
    # weight unit alone (all at one sigma) it would be (0.8^2 + 3^2) / 2 / 2^2 = 1.2 and the 0.8 um plates
    # would count no more than the 3 um ones
    vf = s["joint"]["variance_factor"]
    assert abs(vf - 1) < 0.08, vf
