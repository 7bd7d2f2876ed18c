"""A camera's max_degree far above what a plate can carry: the trials after the stop that the stars cannot
determine end the trials, never the reduction."""
import json

import yaml

from conftest import REPO, run_cli


def test_max_degree_31_selects_as_max_degree_7(small_plates, tmp_path, capsys):
    cam = yaml.safe_load((REPO / "configs" / "cameras" / "test-small.yaml").read_text())
    cam["max_degree"] = 31
    (tmp_path / "cam.yaml").write_text(yaml.safe_dump(cam))
    plate = small_plates / "plates" / "ts-003.csv"
    rc, _, err = run_cli(capsys, "reduce", plate, "--camera", tmp_path / "cam.yaml", "--out", tmp_path / "wide")
    assert rc == 0, err
    rc, _, err = run_cli(capsys, "reduce", plate, "--out", tmp_path / "narrow")
    assert rc == 0, err
    wide = json.loads((tmp_path / "wide" / "ts-003" / "solution.json").read_text())
    narrow = json.loads((tmp_path / "narrow" / "ts-003" / "solution.json").read_text())
    assert wide["distortion"]["degree"] == narrow["distortion"]["degree"] == 5
    assert wide["distortion"]["A"] == narrow["distortion"]["A"]
    # the trials went on after the stop as far as the stars carry them
    assert max(t["degree"] for t in wide["distortion"]["trials"]) >= 7
