"""A reduced scan's saturated discs and the catalogue's stars inside them (pipeline/reduce/discs.py)."""
import numpy as np
import pytest
import yaml
from astropy.table import Table

from pipeline.disc_halos import INSIDE_H
from pipeline.reduce import reduce_plate
from pipeline.report import plate_report
from pipeline.simulate import deepsky
from pipeline.simulate.run import simulate_series

PLATE = "praesepe-1910"


@pytest.fixture(scope="module")
def scan(tmp_path_factory):
    """The narrow series' 1910 scan (1"/px, discs 5-28 px of Praesepe's bright members, halo scale 5 px)."""
    d = tmp_path_factory.mktemp("praesepe")
    cat = d / "deepsky-praesepe.npz"
    assert deepsky.main(["--out", str(cat), "--mag-limit", "16", "--cone", "130.1", "19.7", "3"]) == 0
    cfg = yaml.safe_load(open("configs/series/narrow-praesepe.yaml"))
    cfg["catalog"] = str(cat)
    simulate_series(cfg, d / "sim", only=[PLATE])
    return d / "sim" / "plates" / f"{PLATE}.fits", cat, Table.read(d / "sim" / "truth" / f"{PLATE}_stars.ecsv")


def _with_companion(cat, star_id, offset_arcsec, dmag, out):
    """The catalogue with one more star ``offset_arcsec`` east of ``star_id``, ``dmag`` fainter."""
    z = dict(np.load(cat))
    i = int(np.flatnonzero(z["id"] == star_id)[0])
    for k, v in z.items():
        if v.ndim == 1:
            z[k] = np.r_[v, v[i]]
    z["id"][-1] = z["id"].max() + 1
    z["ra_deg"][-1] += offset_arcsec / 3600.0 / np.cos(np.radians(z["dec_deg"][i]))
    z["mag"][-1] += dmag
    np.savez(out, **z)
    return out


def test_discs_without_companions_keep_the_detectors_errors(scan):
    path, cat, truth = scan
    red = reduce_plate(path, catalog_path=cat)
    block = red.solution["disc_confusion"]
    assert block["applied"] and block["discs"] >= 15
    # the halo's scale from the plate's own discs: the simulator's halo_scale_px is 5
    assert block["halo_scale_px"] == pytest.approx(5.0, abs=0.4)
    assert block["with_companions"] == 0 and block["errors_raised"] == 0
    assert "disc_confusion_um" not in red.stars.colnames        # adjusted once: the detector's errors


def test_a_catalogue_star_inside_a_disc_raises_its_error(scan, tmp_path):
    """A star 2 mag fainter 3" (3 px) from the brightest disc's star, 11 px inside its 14 px contour,
    moves its edge by about 2 h eps I1(s / h) = 0.5 px: that disc's error becomes |p| / sqrt 2, no other's."""
    path, cat, truth = scan
    bright = truth[np.argmin(truth["mag"])]
    red0 = reduce_plate(path, catalog_path=cat)
    red = reduce_plate(path, catalog_path=_with_companion(cat, bright["catalog_id"], 3.0, 2.0,
                                                          tmp_path / "with-companion.npz"))
    block = red.solution["disc_confusion"]
    assert block["with_companions"] == 1 and block["errors_raised"] == 1
    t, t0 = red.stars, red0.stars
    j = int(np.flatnonzero(np.asarray(t["catalog_id"]) == bright["catalog_id"])[0])
    term = float(t["disc_confusion_um"][j])
    assert 0.25 < term / 17.0 < 0.6                      # |p| / sqrt 2 in px (17 um pixels)
    assert float(t["sigma_x_um"][j]) == pytest.approx(term) and float(t["sigma_y_um"][j]) == pytest.approx(term)
    assert float(t["fwhm_px"][j]) / 2 > 3.0 + INSIDE_H * 5.0      # the companion is inside by the margin
    assert term > float(t0["sigma_x_um"][j])                          # the detector's error, before
    others = np.isfinite(np.asarray(t["disc_confusion_um"], float)) & (np.arange(len(t)) != j)
    assert np.all(np.asarray(t["disc_confusion_um"])[others] == 0.0)
    same = np.arange(len(t)) != j                                      # one detection, the same table
    assert np.array_equal(np.asarray(t["sigma_x_um"])[same], np.asarray(t0["sigma_x_um"])[same])
    # what the reader sees: the report's section, with the count raised
    html = plate_report(red)
    assert 'id="disc-confusion"' in html and 'href="#disc-confusion"' in html
    assert html.count('id="disc-confusion"') == 1 and "errors raised" in html


def test_a_modern_scans_saturated_cores_are_no_discs(tmp_path):
    """The test camera's scan: its saturated images are Gaussian cores 1.4-1.8 px in radius, growing by 0.18 px
    per magnitude (a halo scale of 0.19 px): no halo, no term, one adjustment, and nothing in the report."""
    simulate_series("configs/series/test-small.yaml", tmp_path, only=["ts-004"])
    red = reduce_plate(tmp_path / "plates" / "ts-004.fits")
    block = red.solution["disc_confusion"]
    assert block["applied"] is False and block["saturated_images"] >= 8 and "no discs" in block["why"]
    assert "disc_confusion_um" not in red.stars.colnames
    assert 'id="disc-confusion"' not in plate_report(red)
