"""Plate input: keywords, FITS scaling, TIFF with sidecar, star-list validation, camera configs."""
import numpy as np
import pytest
import yaml
from astropy.io import fits

from pipeline.config import camera_from_dict, load_camera
from pipeline.errors import ConfigError, PlateError
from pipeline.io import read_plate

KEYS = {"DATE-OBS": "1976-05-04T21:30:00", "SITELAT": 46.88, "SITELONG": 7.47, "SITEELEV": 951.0,
        "PIXSIZE1": 25.0, "PIXSIZE2": 25.0, "TELESCOP": "bc4-demo", "OBJCTAZ": 120.0, "OBJCTALT": 60.0}


def test_fits_uint16_with_bzero_and_keywords(tmp_path):
    img = np.arange(12 * 10, dtype=np.uint16).reshape(12, 10) * 500
    hdu = fits.PrimaryHDU(img)                     # stored as int16 with BZERO = 32768
    for k, v in KEYS.items():
        hdu.header[k] = v
    hdu.header["SCANRES1"] = 1016.0                # ignored: PIXSIZE wins
    path = tmp_path / "p.fits"
    hdu.writeto(path)
    assert fits.getheader(path)["BZERO"] == 32768
    plate = read_plate(path)
    assert plate.kind == "image" and plate.image.dtype == np.uint16
    assert np.array_equal(plate.image, img)
    m = plate.meta
    assert m.pixsize_um == (25.0, 25.0) and m.plate == "p" and m.telescop == "bc4-demo"
    assert m.axis_az_deg == 120.0 and m.temperature_c == 10.0 and m.humidity_pct == 50.0
    assert m.pressure_hpa is None                  # standard atmosphere applied downstream
    assert abs(m.epoch.jd - 2442903.395833) < 1e-5


def test_fits_float_image_in_extension_and_scanres(tmp_path):
    keys = {k: v for k, v in KEYS.items() if not k.startswith("PIXSIZE")}
    prim = fits.PrimaryHDU()
    for k, v in keys.items():
        prim.header[k] = v
    ext = fits.ImageHDU(np.ones((4, 5), np.float32))
    ext.header["SCANRES1"] = 2540.0
    path = tmp_path / "e.fits"
    fits.HDUList([prim, ext]).writeto(path)
    plate = read_plate(path)
    assert plate.image.shape == (4, 5) and plate.image.dtype == np.float32
    assert plate.meta.pixsize_um == pytest.approx((10.0, 10.0))


def test_tiff_needs_its_sidecar(tmp_path):
    import tifffile
    path = tmp_path / "s.tif"
    tifffile.imwrite(path, np.zeros((8, 8), np.uint8))
    with pytest.raises(PlateError, match="s.yaml"):
        read_plate(path)
    (tmp_path / "s.yaml").write_text(yaml.safe_dump({k.lower(): v for k, v in KEYS.items()}))
    assert read_plate(path).image.dtype == np.uint8


@pytest.mark.parametrize("change,message", [
    ({"DATE-OBS": None}, "missing keyword DATE-OBS"),
    ({"DATE-OBS": "yesterday"}, "DATE-OBS"),
    ({"SITELAT": 123.0}, "SITELAT"),
    ({"PIXSIZE1": None, "PIXSIZE2": None}, "PIXSIZE1"),
    ({"OBJCTALT": None}, "together"),
])
def test_bad_keywords_name_the_file_and_the_problem(tmp_path, change, message):
    keys = {**KEYS, **change}
    hdu = fits.PrimaryHDU(np.zeros((4, 4), np.uint16))
    for k, v in keys.items():
        if v is not None:
            hdu.header[k] = v
    path = tmp_path / "bad.fits"
    hdu.writeto(path)
    with pytest.raises(PlateError) as err:
        read_plate(path)
    assert str(err.value).startswith(str(path)) and message in str(err.value)
    assert "\n" not in str(err.value)


def test_star_list_columns_are_checked(tmp_path):
    (tmp_path / "l.yaml").write_text(yaml.safe_dump({k.lower(): v for k, v in KEYS.items()}))
    (tmp_path / "l.csv").write_text("x_mm,flux\n1,2\n")
    with pytest.raises(PlateError, match="no column y_mm"):
        read_plate(tmp_path / "l.csv")
    (tmp_path / "l.csv").write_text("x_mm,y_mm,sigma_x_um\n1,2,0\n")
    with pytest.raises(PlateError, match="sigma_x_um must be positive"):
        read_plate(tmp_path / "l.csv")
    (tmp_path / "l.csv").write_text("x_mm,y_mm\n1.5,-2.25\n")
    plate = read_plate(tmp_path / "l.csv")
    assert plate.kind == "starlist" and plate.meta.pixsize_um is None and float(plate.stars["y_mm"][0]) == -2.25


def test_ecsv_meta_carries_the_keywords(tmp_path):
    from astropy.table import Table
    t = Table({"x_mm": [1.0], "y_mm": [2.0]}, meta={k.lower(): v for k, v in KEYS.items()})
    t.write(tmp_path / "m.ecsv", format="ascii.ecsv")
    assert read_plate(tmp_path / "m.ecsv").meta.lat_deg == 46.88


def test_camera_config_defaults_and_errors():
    cam = load_camera("bc4-demo")
    assert cam.c_mm == 304.5 and cam.R_cm == 7.0 and cam.plate_size_mm == (180.0, 180.0)
    assert cam.terms == {"decentering": False, "affinity": False, "symmetry_point": False}
    base = {"name": "x", "c_mm": 100, "plate_size_mm": [60, 60], "R_cm": 2.5}
    assert camera_from_dict(base).max_degree == 9
    with pytest.raises(ConfigError, match="unknown key"):
        camera_from_dict({**base, "c_mn": 1})
    with pytest.raises(ConfigError, match="max_degree"):
        camera_from_dict({**base, "max_degree": 8})
    with pytest.raises(ConfigError, match="unknown plate term"):
        camera_from_dict({**base, "terms": {"tilt": True}})
    with pytest.raises(ConfigError, match="missing required key 'R_cm'"):
        camera_from_dict({k: v for k, v in base.items() if k != "R_cm"})
