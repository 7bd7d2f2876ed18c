"""stars.ecsv as a user opens it in TOPCAT or astropy: every column with a description (and a unit where it
carries a quantity), the plate, camera and epoch in the meta."""
from astropy.table import Table

from conftest import run_cli
from pipeline.star_columns import COLUMNS


def test_every_column_described(small_plates, tmp_path, capsys):
    rc, _, err = run_cli(capsys, "reduce", small_plates / "plates" / "ts-002.csv", "--out", tmp_path)
    assert rc == 0, err
    t = Table.read(tmp_path / "ts-002" / "stars.ecsv")
    undescribed = [c for c in t.colnames if not t[c].description]
    assert not undescribed, undescribed
    for c in t.colnames:
        assert (t[c].unit is not None) == bool(COLUMNS[c][0]), c
    assert t.meta["PLATE"] == "ts-002" and t.meta["CAMERA"] == "test-small"
    assert t.meta["DATE-OBS"].startswith("19") and 40000 < t.meta["MJD-OBS"] < 50000
