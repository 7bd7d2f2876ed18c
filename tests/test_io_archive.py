"""Plates as archives distribute them: tile-compressed FITS (.fits.fz) and the plate-archive keywords.

Numbers checked against the corpus' truth files, published values (GMST at J2000.0, precession
rates, the tz database's historical offsets) and closed forms (dpi to um, focal length to scale).
"""
import gzip
import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from astropy.io import fits
from astropy.time import Time, TimeDelta

from pipeline.errors import PlateError
from pipeline.io import parse_keywords, read_plate
from pipeline.plate_names import plate_stem

from _support import CORPUS, ROOT
SITE = {"SITELAT": 52.380556, "SITELONG": 13.064167, "SITEELEV": 107.0}
KEYS = {"DATE-OBS": "1976-05-04T21:30:00", **SITE, "PIXSIZE1": 25.0, "PIXSIZE2": 25.0}


def corpus(case) -> Path:
    """A corpus case's folder; a missing corpus fails the test (never skips it)."""
    folder = CORPUS / case
    assert folder.is_dir(), f"the acceptance corpus is missing: {folder}"
    return folder


def truth(case) -> dict:
    with gzip.open(corpus(case) / "P001.truth.json.gz", "rt") as f:
        return json.load(f)


def write_fz(path, img, keys, primary_keys=None, extra_hdus=()):
    """A tile-compressed FITS as fpack writes it: an empty primary HDU, the image Rice-compressed in HDU 1."""
    prim = fits.PrimaryHDU()
    prim.header.update(primary_keys or {})
    comp = fits.CompImageHDU(img, compression_type="RICE_1")  # uint16: int16 with BZERO 32768
    comp.header.update(keys)
    fits.HDUList([prim, comp, *extra_hdus]).writeto(path)
    return path


def mapped(a) -> bool:
    """Whether an array's memory is a file's memory map (astropy hands out views of its np.memmap)."""
    import mmap
    while a is not None:
        if isinstance(a, (np.memmap, mmap.mmap)):
            return True
        a = getattr(a, "base", None)
    return False


def meta_of(keys, image=False):
    return parse_keywords(keys, "plate.fits", image=image)


# ------------------------------------------------------------------------------------------ .fits.fz
def test_compressed_fits_round_trip(tmp_path):
    rng = np.random.default_rng(7)
    img = rng.integers(0, 65536, (61, 83)).astype(np.uint16)
    img[0, 0], img[-1, -1] = 0, 65535                 # the ends of the unsigned range survive BZERO
    keys = {**KEYS, "PIXSIZE1": 12.5, "PIXSIZE2": 12.5, "OBJCTAZ": 120.0, "OBJCTALT": 60.0, "EXPTIME": 600.0}
    path = write_fz(tmp_path / "S7.fits.fz", img, keys, primary_keys={"TELESCOP": "bc4-demo", "PIXSIZE1": 99.0})
    with fits.open(path, do_not_scale_image_data=True) as h:
        assert isinstance(h[1], fits.CompImageHDU) and h[1].header["BZERO"] == 32768
        assert h[1].header["BITPIX"] == 16 and h[0].header["NAXIS"] == 0
    plate = read_plate(path)
    assert plate_stem(path) == "S7" and plate.meta.plate == "S7"
    assert plate.image.raw._data is None              # nothing decompressed until a pixel is read
    assert plate.image.shape == (61, 83) and plate.image.dtype == np.uint16
    assert np.array_equal(plate.image[...], img)      # Rice is lossless on integers
    assert np.array_equal(plate.image[10:20, 5:9], img[10:20, 5:9])
    m = plate.meta
    assert m.telescop == "bc4-demo"                   # from the primary header
    assert m.pixsize_um == (12.5, 12.5)               # the image HDU's card wins over the primary's
    assert m.axis_az_deg == 120.0 and m.exptime_s == 600.0
    assert abs(m.epoch.jd - 2442903.395833) < 1e-5


def test_uncompressed_image_extension_is_memory_mapped(tmp_path):
    img = (np.arange(30 * 40, dtype=np.uint32).reshape(30, 40) * 53 % 65536).astype(np.uint16)
    prim = fits.PrimaryHDU()
    prim.header.update(KEYS)
    path = tmp_path / "ext.fits"
    fits.HDUList([prim, fits.ImageHDU(img)]).writeto(path)
    plate = read_plate(path)
    assert mapped(plate.image.raw)
    assert np.array_equal(plate.image[...], img) and plate.image.dtype == np.uint16


@pytest.mark.parametrize("name,stem", [("P001.fits.fz", "P001"), ("P001.FITS.FZ", "P001"), ("a.b.fits", "a.b"),
                                       ("x.fit.fz", "x"), ("s.tiff", "s"), ("l.ecsv", "l"), ("odd.fz", "odd")])
def test_plate_stem(name, stem):
    assert plate_stem(name) == stem


def test_fz_sidecar_is_the_stems(tmp_path):
    from pipeline.provenance import input_files

    path = write_fz(tmp_path / "Q1.fits.fz", np.zeros((8, 8), np.uint16), {k: v for k, v in KEYS.items()
                                                                           if k != "DATE-OBS"})
    (tmp_path / "Q1.yaml").write_text("date-avg: '1976-05-04T21:30:00'\n")
    plate = read_plate(path)
    assert plate.meta.keyword_sources["DATE-OBS"] == "DATE-AVG"
    assert [p.name for p in input_files(path)] == ["Q1.fits.fz", "Q1.yaml"]


def test_corpus_scan_margin_keywords_and_pixels():
    t = truth("scan-margin")
    plate = read_plate(corpus("scan-margin") / "P001.fits.fz")
    hdr, im = t["image"]["header"], t["image"]
    m = plate.meta
    assert plate_stem(m.source) == "P001" and m.plate == hdr["PLATENUM"]
    assert plate.image.shape == (im["naxis2"], im["naxis1"]) and plate.image.dtype == np.uint16
    assert m.epoch.isot == Time(hdr["DATE-OBS"], scale="utc").isot == t["epoch_utc"][:23]
    assert (m.lat_deg, m.lon_deg, m.height_m) == (hdr["SITELAT"], hdr["SITELONG"], hdr["SITEELEV"])
    assert m.pixsize_um == (hdr["PIXSIZE1"], hdr["PIXSIZE2"]) == (im["pixsize_um"],) * 2
    assert (m.telescop, m.axis_az_deg, m.axis_alt_deg) == (hdr["TELESCOP"], hdr["OBJCTAZ"], hdr["OBJCTALT"])
    assert (m.pressure_hpa, m.temperature_c, m.humidity_pct) == (hdr["PRESSURE"], hdr["TEMPERAT"], hdr["HUMIDITY"])
    assert m.exptime_s == hdr["EXPTIME"] and m.tracking == "sidereal" and m.shutter_s is None
    assert m.keyword_sources["DATE-OBS"] == "DATE-OBS"
    # The pixels decoded with their BZERO: a negative, so the brightest stars' true centres are darker than
    # the sky around them (a lost BZERO would wrap the values and break this).
    s = t["stars"]
    order = np.argsort(s["hpmag"])
    img = plate.image[...].astype(float)
    darker = []
    for i in order[:30]:
        c, r = int(round(s["col"][i])), int(round(s["row"][i]))
        if 25 <= r < img.shape[0] - 25 and 25 <= c < img.shape[1] - 25:
            darker.append(img[r, c] < np.median(img[r - 25:r + 26, c - 25:c + 26]) - 1000.0)
    assert len(darker) >= 20 and all(darker)


def test_corpus_fixed_scan_shutter():
    t = truth("fixed-scan")
    plate = read_plate(corpus("fixed-scan") / "P001.fits.fz")
    hdr = t["image"]["header"]
    m = plate.meta
    assert m.tracking == hdr["TRACKING"] == "fixed" and m.exptime_s == hdr["EXPTIME"]
    assert m.epoch.isot == Time(hdr["DATE-OBS"], scale="utc").isot
    assert (m.lat_deg, m.lon_deg) == (hdr["SITELAT"], hdr["SITELONG"])
    truth_openings = np.array(t["tracking"]["shutter"]["openings"])
    assert m.shutter_s.shape == (19, 2) and np.array_equal(m.shutter_s, truth_openings)
    assert plate.image.shape == (t["image"]["naxis2"], t["image"]["naxis1"])


# ------------------------------------------------------------------------------------------ keywords
def test_date_avg_serves_for_date_obs():
    m = meta_of({"DATE-AVG": "1910-08-02T20:26:16.5", **SITE})
    assert m.epoch.isot == "1910-08-02T20:26:16.500" and m.keyword_sources["DATE-OBS"] == "DATE-AVG"
    # the contract's keyword, where given, wins
    m = meta_of({"DATE-OBS": "1910-08-02T20:00:00", "DATE-AVG": "1910-08-02T20:26:16", **SITE})
    assert m.epoch.isot == "1910-08-02T20:00:00.000" and m.keyword_sources["DATE-OBS"] == "DATE-OBS"


@pytest.mark.parametrize("zone,start,end,mid_utc", [
    ("UT", "20:11:16", "20:41:16", "1910-08-02T20:26:16.000"),
    ("+03:00", "23:50:00", "00:20:00", "1910-08-02T21:05:00.000"),      # past midnight: the next day
    ("Europe/Berlin", "21:10:00", "21:50:00", "1910-08-02T20:30:00.000"),  # CET since 1893
    ("LMT", "21:00:00", "21:20:00", "1910-08-02T20:17:44.600"),          # 13.064167 deg E: 52 min 15.4 s
])
def test_recorded_times_on_their_clock(zone, start, end, mid_utc):
    m = meta_of({"DATEORIG": "1910-08-02", "TMS-ORIG": start, "TME-ORIG": end, "TZ-ORIG": zone, **SITE})
    assert abs((m.epoch - Time(mid_utc, scale="utc")).sec) < 1e-3
    assert m.keyword_sources["DATE-OBS"] == "DATEORIG+TMS-ORIG+TME-ORIG+TZ-ORIG"


def test_tz_database_knows_summer_time_by_year():
    # Germany kept no summer time from 1950 to 1979: +1 h in July 1975, +2 h in July 1985.
    for year, hours in ((1975, 1), (1985, 2)):
        m = meta_of({"DATEORIG": f"{year}-07-01", "TMS-ORIG": "23:00", "EXPTIME": 1200.0, "TZ-ORIG": "Europe/Berlin",
                     **SITE})
        want = Time(f"{year}-07-01T23:10:00", scale="utc") - TimeDelta(3600.0 * hours, format="sec")
        assert abs((m.epoch - want).sec) < 1e-3
        assert m.keyword_sources["DATE-OBS"] == "DATEORIG+TMS-ORIG+EXPTIME+TZ-ORIG"


def test_sidereal_recorded_time():
    # GMST at 2000-01-01 12:00 UT1 is 18h 41m 50.548s (IAU 1982); a sidereal hour later is 3590.17 s of UT later.
    at_greenwich = {**SITE, "SITELONG": 0.0}
    m = meta_of({"DATEORIG": "2000-01-01", "TMS-ORIG": "ST 19:41:50.548", "TME-ORIG": "ST 19:41:50.548",
                 **at_greenwich})
    assert abs((m.epoch - Time("2000-01-01T12:59:50.170", scale="utc")).sec) < 0.05
    # 15 deg east: the local sidereal time is an hour ahead, so the same instant reads an hour later
    m = meta_of({"DATEORIG": "2000-01-01", "TMS-ORIG": "19:41:50.548", "TME-ORIG": "21:41:50.548", "TZ-ORIG": "ST",
                 **{**SITE, "SITELONG": 15.0}})
    assert abs((m.epoch - Time("2000-01-01T11:59:59.98", scale="utc")).sec - 3590.17) < 0.05


def test_recorded_time_with_ut_beside_it():
    m = meta_of({"DATEORIG": "1910-08-02", "TMS-ORIG": "21:10:00, UT 20:10:00", "TME-ORIG": "UT 20:50:00",
                 "TZ-ORIG": "Europe/Berlin", **SITE})
    assert abs((m.epoch - Time("1910-08-02T20:30:00", scale="utc")).sec) < 1e-3


def test_sexagesimal_site_and_centre():
    m = meta_of({"DATE-OBS": "2000-01-01T12:00:00", "SITELAT": "-22:57:09", "SITELONG": "68 10 48 W",
                 "SITEELEV": 2400.0, "RA-ORIG": "19:11:42", "DEC-ORIG": "+15:04:00", "EQUINOX": 2000.0})
    assert m.lat_deg == pytest.approx(-(22 + 57 / 60 + 9 / 3600), abs=1e-9)
    assert m.lon_deg == pytest.approx(-(68 + 10 / 60 + 48 / 3600), abs=1e-9)
    assert m.keyword_sources["SITELONG"] == "SITELONG (sexagesimal)"
    # J2000 FK5 to ICRS: the frame bias, under 0.03 arcsec
    assert m.ra_deg == pytest.approx(15 * (19 + 11 / 60 + 42 / 3600), abs=1e-5)
    assert m.dec_deg == pytest.approx(15 + 4 / 60, abs=1e-5)
    assert m.keyword_sources["RA"] == "RA-ORIG (EQUINOX)"


def test_log_book_equinox_of_date_is_precessed():
    # Without EQUINOX the log book's coordinates are taken as of the date (1975.0): a star at 0h, 0 deg moves
    # by m = 46.12"/yr in RA and n = 20.04"/yr in Dec over the 25 years to J2000 (Lieske's rates).
    m = meta_of({"DATE-OBS": "1975-01-01T00:00:00", **SITE, "RA-ORIG": "00:00:00", "DEC-ORIG": "00:00:00"})
    assert m.keyword_sources["RA"] == "RA-ORIG (equinox of date assumed)"
    assert (m.ra_deg + 180) % 360 - 180 == pytest.approx(25 * 46.12 / 3600, abs=3 / 3600)
    assert m.dec_deg == pytest.approx(25 * 20.04 / 3600, abs=3 / 3600)


def test_b1950_log_book_to_icrs():
    # 3C 273: B1950 12h26m33.246s +02d19m43.29s (FK4), ICRF 12h29m06.6997s +02d03m08.598s
    m = meta_of({"DATE-OBS": "1960-03-01T00:00:00", **SITE, "RA-ORIG": "12 26 33.246", "DEC-ORIG": "+02 19 43.29",
                 "EQUINOX": "B1950"})
    assert m.ra_deg == pytest.approx(15 * (12 + 29 / 60 + 6.6997 / 3600), abs=1.5 / 3600)
    assert m.dec_deg == pytest.approx(2 + 3 / 60 + 8.598 / 3600, abs=1.5 / 3600)


def test_centre_from_ra_deg_and_plain_ra():
    m = meta_of({**KEYS, "RA_DEG": 287.925, "DEC_DEG": "15.0667", "RA-ORIG": "01:00:00", "DEC-ORIG": "00:00:00"})
    assert (m.ra_deg, m.dec_deg, m.keyword_sources["RA"], m.keyword_sources["DEC"]) == (287.925, 15.0667, "RA_DEG",
                                                                                       "DEC_DEG")
    m = meta_of({**KEYS, "RA": "19:11:42", "DEC": "15:04:00"})      # sexagesimal RA is in hours
    assert m.ra_deg == pytest.approx(287.925) and m.keyword_sources["DEC"] == "DEC"


def test_scanres_wfpdb_id_and_camera_constant():
    keys = {k: v for k, v in KEYS.items() if not k.startswith("PIXSIZE")}
    m = meta_of({**keys, "SCANRES1": 1270, "WFPDB-ID": "POT015A000123", "FOCLEN": 1.5, "PLTSCALE": 137.68},
                image=True)
    assert m.pixsize_um == (20.0, 20.0) and m.keyword_sources["PIXSIZE2"] == "SCANRES1"
    assert m.plate == "POT015A000123" and m.keyword_sources["PLATENUM"] == "WFPDB-ID"
    assert m.c_mm_approx == 1500.0 and m.keyword_sources["c_mm"] == "FOCLEN"
    m = meta_of({**keys, "SCANRES1": 2540, "SCANRES2": 1016, "PLTSCALE": 137.68}, image=True)
    assert m.pixsize_um == pytest.approx((10.0, 25.0)) and m.keyword_sources["PIXSIZE1"] == "SCANRES1/2"
    assert m.c_mm_approx == pytest.approx(206264.806 / 137.68) and m.keyword_sources["c_mm"] == "PLTSCALE"
    assert m.keyword_sources["PLATENUM"] == "file name" and m.plate == "plate"
    assert m.to_dict()["keyword_sources"] == m.keyword_sources      # what solution.json's metadata carries


@pytest.mark.parametrize("change,keyword", [
    ({"SCANRES1": 0}, "SCANRES1"),
    ({"SITELONG": "13:xx:51"}, "SITELONG"),
    ({"DATE-AVG": "last tuesday"}, "DATE-AVG"),
    ({"DATEORIG": "1910-08-02", "TMS-ORIG": "20:11:16", "TME-ORIG": "20:41:16"}, "TMS-ORIG"),  # no zone
    ({"DATEORIG": "1910-08-02", "TMS-ORIG": "20:11", "TME-ORIG": "20:41", "TZ-ORIG": "Mars/Olympus"}, "TZ-ORIG"),
    ({"DATEORIG": "1910-08-02", "TMS-ORIG": "25:71:00", "TZ-ORIG": "UT", "EXPTIME": 60}, "TMS-ORIG"),
    ({"DATEORIG": "2.8.1910", "TMS-ORIG": "20:11", "TZ-ORIG": "UT", "EXPTIME": 60}, "DATEORIG"),
    ({"DATEORIG": "1910-08-02", "TMS-ORIG": "20:11", "TZ-ORIG": "UT"}, "TME-ORIG or EXPTIME"),
    ({"RA-ORIG": "19:1x:42", "DEC-ORIG": "+15:04:00"}, "RA-ORIG"),
    ({"FOCLEN": 0}, "FOCLEN"),
])
def test_bad_archive_values_name_the_file_and_keyword(tmp_path, change, keyword):
    keys = {k: v for k, v in KEYS.items() if not k.startswith("PIXSIZE") and k != "DATE-OBS"}
    keys = {**keys, "SCANRES1": 1270, "DATE-AVG": "1910-08-02T20:26:16", **change}
    if "DATEORIG" in change:
        keys.pop("DATE-AVG")
    path = write_fz(tmp_path / "bad.fits.fz", np.zeros((8, 8), np.uint16), keys)
    with pytest.raises(PlateError) as err:
        read_plate(path)
    text = str(err.value)
    assert text.startswith(str(path)) and keyword in text and "\n" not in text


def test_detect_reads_fz_and_refuses_zero_dpi_in_one_line(tmp_path, capsys):
    from pipeline.cli import main
    from pipeline.detect import detect_plate, detect_stars

    rng = np.random.default_rng(3)
    yy, xx = np.mgrid[0:200, 0:220]
    img = rng.normal(30000.0, 60.0, yy.shape)
    for r, c in rng.uniform(20, 180, (12, 2)):
        img -= 9000.0 * np.exp(-((yy - r) ** 2 + (xx - c) ** 2) / (2 * 1.6 ** 2))   # dark stars: a negative
    img = np.round(img).astype(np.uint16)
    keys = {"SCANRES1": 1270, "WFPDB-ID": "ARC-1", "TELESCOP": "arc"}
    path = write_fz(tmp_path / "d.fits.fz", img, keys)
    tab = detect_plate(path)
    direct = detect_stars(img, pixsize_um=20.0)
    assert len(tab) == len(direct) >= 10 and np.allclose(tab["x_mm"], direct["x_mm"])
    assert tab.meta["plate"] == "ARC-1" and tab.meta["telescop"] == "arc" and tab.meta["pixsize_um"] == [20.0, 20.0]
    bad = write_fz(tmp_path / "z.fits.fz", img, {"SCANRES1": 0})
    assert main(["detect", str(bad), "--out", str(tmp_path / "z.ecsv"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(bad) in err and "SCANRES1" in err


def test_tiff_sidecar_with_archive_keys_in_lower_case(tmp_path):
    import tifffile

    tifffile.imwrite(tmp_path / "t.tif", np.zeros((8, 8), np.uint16))
    # unquoted sexagesimal values, as a person writes them (YAML 1.1 would make 13:03:51 the integer 47031)
    (tmp_path / "t.yaml").write_text(
        "dateorig: 1910-08-02\ntms-orig: 20:11:16\ntme-orig: 20:41:16\ntz-orig: UT\n"
        "sitelat: 52:22:50\nsitelong: 13:03:51\nsiteelev: 107\nscanres1: 1270\nwfpdb-id: POT015A000123\n"
        "ra-orig: 19:11:42\ndec-orig: -15:04:00\nequinox: 1910.0\nfoclen: 1.5\n")
    m = read_plate(tmp_path / "t.tif").meta
    assert abs((m.epoch - Time("1910-08-02T20:26:16", scale="utc")).sec) < 1e-3
    assert m.lon_deg == pytest.approx(13 + 3 / 60 + 51 / 3600) and m.lat_deg == pytest.approx(52 + 22 / 60 + 50 / 3600)
    assert m.pixsize_um == (20.0, 20.0) and m.plate == "POT015A000123" and m.c_mm_approx == 1500.0
    assert m.keyword_sources == {
        "SITELAT": "SITELAT (sexagesimal)", "SITELONG": "SITELONG (sexagesimal)",
        "DATE-OBS": "DATEORIG+TMS-ORIG+TME-ORIG+TZ-ORIG", "SITEELEV": "SITEELEV", "PLATENUM": "WFPDB-ID",
        "PIXSIZE1": "SCANRES1", "PIXSIZE2": "SCANRES1", "RA": "RA-ORIG (EQUINOX)", "DEC": "DEC-ORIG (EQUINOX)",
        "c_mm": "FOCLEN"}
    # B1910 to ICRS: about 1.25 deg of precession in RA at this place (3.07 s/yr + 1.34 s/yr sin(a) tan(d))
    assert 1.0 < (m.ra_deg - 287.925) < 1.5


def test_camera_without_c_mm_takes_the_plates(tmp_path):
    from pipeline.reduce.inputs import resolve_camera

    cfg = {"name": "ARC", "plate_size_mm": [160, 160], "R_cm": 6.0}
    (tmp_path / "arc.yaml").write_text(yaml.safe_dump(cfg))
    m = meta_of({**KEYS, "PLTSCALE": 137.68})
    cam = resolve_camera(m, tmp_path / "arc.yaml")
    assert cam.c_mm == pytest.approx(1498.1465, abs=1e-3) and m.keyword_sources["c_mm"] == "PLTSCALE"
    with pytest.raises(PlateError, match="no c_mm and the plate no FOCLEN or PLTSCALE"):
        resolve_camera(meta_of(KEYS), tmp_path / "arc.yaml")
    (tmp_path / "arc2.yaml").write_text(yaml.safe_dump({**cfg, "c_mm": 1500.5}))
    cam = resolve_camera(m, tmp_path / "arc2.yaml")
    assert cam.c_mm == 1500.5 and m.keyword_sources["c_mm"] == "camera config"
    from pipeline.config import ConfigError, load_camera
    with pytest.raises(ConfigError, match="missing required key 'c_mm'"):   # elsewhere c_mm stays required
        load_camera(tmp_path / "arc.yaml")


def test_archive_keywords_reduce_as_the_contracts(plate_copy, tmp_path, capsys):
    """ts-003 with its keywords rewritten as an archive writes them reduces to the same solution, which says
    which keywords it read."""
    from tests.conftest import run_cli

    side = yaml.safe_load(plate_copy.with_suffix(".yaml").read_text())
    assert side["date-obs"] == "1976-06-17T20:09:57.387" and side["exptime"] == 4.0
    archive = tmp_path / "arch"
    archive.mkdir()
    (archive / "ts-003.csv").write_text(plate_copy.read_text())
    keys = {k: v for k, v in side.items() if k not in ("date-obs", "sitelat", "sitelong", "platenum", "telescop")}
    # Switzerland kept no summer time in 1976: Europe/Zurich is UT + 1 h; the 4-s exposure centred on DATE-OBS
    keys.update({"dateorig": "1976-06-17", "tms-orig": "21:09:55.387", "tme-orig": "21:09:59.387",
                 "tz-orig": "Europe/Zurich", "sitelat": "46 52 37.92 N", "sitelong": "7:27:54.72",
                 "wfpdb-id": "ts-003", "foclen": 0.1})
    (archive / "ts-003.yaml").write_text(yaml.safe_dump(keys))
    cam = yaml.safe_load((ROOT / "configs/cameras/test-small.yaml").read_text())
    cam.pop("c_mm")                                   # the plate's FOCLEN gives it
    (tmp_path / "nocmm.yaml").write_text(yaml.safe_dump(cam))
    rc, _, err = run_cli(capsys, "reduce", plate_copy, "--camera", "test-small", "--out", tmp_path / "a")
    assert rc == 0, err
    rc, _, err = run_cli(capsys, "reduce", archive / "ts-003.csv", "--camera", tmp_path / "nocmm.yaml",
                         "--out", tmp_path / "b")
    assert rc == 0, err
    a = json.loads((tmp_path / "a" / "ts-003" / "solution.json").read_text())
    b = json.loads((tmp_path / "b" / "ts-003" / "solution.json").read_text())
    assert b["plate"] == a["plate"] == "ts-003" and b["epoch_utc"] == a["epoch_utc"] == "1976-06-17T20:09:57.387"
    assert b["metadata"]["site"] == pytest.approx(a["metadata"]["site"], abs=1e-9)
    assert (b["n_used"], b["distortion"]["degree"]) == (a["n_used"], a["distortion"]["degree"])
    assert b["camera_constant_mm"]["value"] == pytest.approx(a["camera_constant_mm"]["value"], abs=1e-9)
    assert b["axis"]["azimuth_deg"] == pytest.approx(a["axis"]["azimuth_deg"], abs=1e-9)
    assert b["metadata"]["keyword_sources"] == {
        "SITELAT": "SITELAT (sexagesimal)", "SITELONG": "SITELONG (sexagesimal)",
        "DATE-OBS": "DATEORIG+TMS-ORIG+TME-ORIG+TZ-ORIG", "SITEELEV": "SITEELEV", "PLATENUM": "WFPDB-ID",
        "OBJCTAZ": "OBJCTAZ/OBJCTALT", "OBJCTALT": "OBJCTAZ/OBJCTALT", "c_mm": "FOCLEN"}
    assert a["metadata"]["keyword_sources"]["DATE-OBS"] == "DATE-OBS"
