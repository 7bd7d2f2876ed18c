"""Per-image epochs in plate input: t_s and trail columns, TRACKING, the shutter (sidecar or FITS HDU)."""
import numpy as np
import pytest
import yaml
from astropy.io import fits

from pipeline.errors import PlateError
from pipeline.io import read_plate

KEYS = {"date-obs": "1976-05-04T21:30:00", "sitelat": 46.88, "sitelong": 7.47, "siteelev": 951.0}


def _list(tmp_path, rows, header="x_mm,y_mm,t_s,trail", keys=None, name="f"):
    (tmp_path / f"{name}.csv").write_text(header + "\n" + "\n".join(rows) + "\n")
    (tmp_path / f"{name}.yaml").write_text(yaml.safe_dump({**KEYS, **(keys or {})}))
    return tmp_path / f"{name}.csv"


def test_star_list_with_epochs_trails_tracking_and_shutter(tmp_path):
    path = _list(tmp_path, ["1.0,2.0,-2.0,7", "1.1,2.0,0.0,7", "5.0,5.0,-2.0,8"],
                 keys={"tracking": "FIXED", "shutter": [[-2.1, -1.9], [-0.1, 0.1]]})
    plate = read_plate(path)
    assert plate.meta.tracking == "fixed"
    assert plate.meta.shutter_s.tolist() == [[-2.1, -1.9], [-0.1, 0.1]]
    assert plate.stars["t_s"].dtype.kind == "f" and plate.stars["trail"].dtype.kind == "i"
    assert list(plate.stars["trail"]) == [7, 7, 8]
    assert plate.meta.to_dict()["tracking"] == "fixed"


def test_default_tracking_is_sidereal(tmp_path):
    plate = read_plate(_list(tmp_path, ["1,2"], header="x_mm,y_mm"))
    assert plate.meta.tracking == "sidereal" and plate.meta.shutter_s is None


@pytest.mark.parametrize("rows,header,keys,message", [
    (["1,2,x,1"], "x_mm,y_mm,t_s,trail", {}, "column t_s is not numeric"),
    (["1,2,,1"], "x_mm,y_mm,t_s,trail", {}, "t_s has missing"),
    (["1,2,1e6,1"], "x_mm,y_mm,t_s,trail", {}, "more than a day"),
    (["1,2,0,1.5"], "x_mm,y_mm,t_s,trail", {}, "trail must be an integer"),
    (["1,2,3"], "x_mm,y_mm,trail", {}, "trail needs column t_s"),
    (["1,2,0,1", "1,3,0,1"], "x_mm,y_mm,t_s,trail", {}, "trail 1 has two images at the same t_s"),
    (["1,2"], "x_mm,y_mm", {"tracking": "fixed"}, "no column t_s"),
    (["1,2"], "x_mm,y_mm", {"tracking": "drift"}, "TRACKING must be one of sidereal, fixed"),
    (["1,2"], "x_mm,y_mm", {"shutter": [[1, 0]]}, "shutter opening 1 closes before it opens"),
    (["1,2"], "x_mm,y_mm", {"shutter": [[0, 2], [1, 3]]}, "openings 1 and 2 overlap"),
    (["1,2"], "x_mm,y_mm", {"shutter": [1, 2, 3]}, "pairs"),
    (["1,2"], "x_mm,y_mm", {"shutter": [["a", 2]]}, "pairs of numbers"),
])
def test_bad_epoch_input_is_one_line_naming_the_file(tmp_path, rows, header, keys, message):
    with pytest.raises(PlateError, match=message) as err:
        read_plate(_list(tmp_path, rows, header=header, keys=keys))
    assert "\n" not in str(err.value) and "f." in str(err.value)


def test_fits_shutter_hdu(tmp_path):
    prim = fits.PrimaryHDU(np.zeros((8, 8), np.uint16))
    for k, v in {**KEYS, "pixsize1": 20.0, "tracking": "fixed"}.items():
        prim.header[k.upper()] = v
    tab = fits.BinTableHDU.from_columns([fits.Column("OPEN", "D", array=[0.0, 2.0, 6.0]),
                                         fits.Column("CLOSE", "D", array=[0.5, 2.5, 6.5])], name="SHUTTER")
    fits.HDUList([prim, tab]).writeto(tmp_path / "s.fits")
    plate = read_plate(tmp_path / "s.fits")
    assert plate.meta.tracking == "fixed"
    assert plate.meta.shutter_s.tolist() == [[0.0, 0.5], [2.0, 2.5], [6.0, 6.5]]
    bad = fits.BinTableHDU.from_columns([fits.Column("T0", "D", array=[0.0])], name="SHUTTER")
    fits.HDUList([fits.PrimaryHDU(np.zeros((8, 8), np.uint16), header=prim.header), bad]).writeto(
        tmp_path / "b.fits")
    with pytest.raises(PlateError, match="SHUTTER needs columns OPEN and CLOSE"):
        read_plate(tmp_path / "b.fits")
