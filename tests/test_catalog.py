"""The local catalogue: Hipparcos-2 parsing, cone queries, user tables, the catalog commands."""
import argparse

import numpy as np
import pytest
from astropy.table import Table

from catalogs.build import build_hipparcos, read_user_catalog
from catalogs.catalog import COLUMNS, Catalog
from catalogs.query import ConeIndex, angular_separation_deg, unit_vectors
from pipeline.catalog import add_catalog_parser, cmd_build, cmd_info, cmd_query, open_catalog
from pipeline.errors import ConfigError, PipelineError


@pytest.fixture(scope="session")
def hip():
    return build_hipparcos()


@pytest.fixture(scope="session")
def hip_index(hip):
    return ConeIndex(hip)


def _row(cat, hip_id):
    i = np.searchsorted(cat.id, hip_id)
    assert cat.id[i] == hip_id
    return i


def test_hip2_size_and_layout(hip):
    assert len(hip) == 117955
    assert hip.name == "hip2"
    assert np.all(np.diff(hip.id) > 0)
    assert np.all(hip.epoch_jyear == 1991.25)
    assert np.all(hip.rv_kms == 0)
    assert np.all((hip.ra_deg >= 0) & (hip.ra_deg < 360))
    assert np.all(np.abs(hip.dec_deg) <= 90)
    # Hp spans Sirius to the faintest HIP stars
    assert hip.mag.min() == pytest.approx(-1.0876) and 14 < hip.mag.max() < 15


# published HIP2 values (van Leeuwen 2007) and the ICRS J2000 positions of SIMBAD, which
# are the HIP2 positions carried to J2000 by the HIP2 proper motions
KNOWN = {
    # hip: (plx, e_plx, pmra, pmdec, Hp, B-V, ra_j2000_deg, dec_j2000_deg)
    32349: (379.21, 1.58, -546.01, -1223.07, -1.0876, 0.009,
            (6 + 45 / 60 + 8.91728 / 3600) * 15, -(16 + 42 / 60 + 58.0171 / 3600)),  # Sirius
    91262: (130.23, 0.36, 200.94, 286.23, 0.0868, -0.001,
            (18 + 36 / 60 + 56.33635 / 3600) * 15, 38 + 47 / 60 + 1.2802 / 3600),  # Vega
}


@pytest.mark.parametrize("hip_id", sorted(KNOWN))
def test_known_stars(hip, hip_id):
    plx, e_plx, pmra, pmdec, hp, bv, ra2000, dec2000 = KNOWN[hip_id]
    i = _row(hip, hip_id)
    assert hip.plx_mas[i] == pytest.approx(plx, abs=0.005)
    assert hip.e_plx_mas[i] == pytest.approx(e_plx, abs=0.005)
    assert hip.pmra_masyr[i] == pytest.approx(pmra, abs=0.005)
    assert hip.pmdec_masyr[i] == pytest.approx(pmdec, abs=0.005)
    assert hip.mag[i] == pytest.approx(hp, abs=1e-4)
    assert hip.bv[i] == pytest.approx(bv, abs=1e-3)
    # linear propagation over 8.75 yr is good to < 0.1 mas for these stars
    dt = 2000.0 - 1991.25
    dec = hip.dec_deg[i] + pmdec * dt / 3.6e6
    ra = hip.ra_deg[i] + pmra * dt / 3.6e6 / np.cos(np.radians(hip.dec_deg[i]))
    sep_mas = angular_separation_deg(ra, dec, ra2000, dec2000) * 3.6e6
    assert sep_mas < 2.0


def test_hip2_rejects_a_wrong_file(tmp_path):
    bad = tmp_path / "hip2.dat"
    bad.write_text("1 2 3\n")
    with pytest.raises(ConfigError, match="hip2.dat"):
        build_hipparcos(bad)
    with pytest.raises(ConfigError, match="not found"):
        build_hipparcos(tmp_path / "missing.dat")


def _brute_cone(cat, ra, dec, radius, mag_max=None):
    sep = angular_separation_deg(ra, dec, cat.ra_deg, cat.dec_deg)
    keep = sep <= radius
    if mag_max is not None:
        keep &= cat.mag <= mag_max
    return set(cat.id[keep].tolist())


@pytest.mark.parametrize("ra,dec,radius,mag_max", [
    (279.23, 38.78, 5.0, None),
    (0.5, -3.0, 4.0, 8.0),           # across RA = 0
    (123.0, 89.2, 3.0, None),        # over the north pole
    (300.0, -88.0, 10.0, 9.0),       # south pole cap
    (45.0, 10.0, 0.0, None),         # empty
    (200.0, 0.0, 60.0, 6.0),         # a big cone
])
def test_cone_matches_brute_force(hip, hip_index, ra, dec, radius, mag_max):
    sel = hip_index.cone(ra, dec, radius, mag_max)
    assert set(sel.id.tolist()) == _brute_cone(hip, ra, dec, radius, mag_max)
    assert np.all(np.diff(sel.mag) >= 0)
    assert sel.name == "hip2"


def test_cone_whole_sky_and_padding(hip, hip_index):
    assert len(hip_index.cone(10.0, 20.0, 180.0)) == len(hip)
    # Barnard's star (HIP 87937, 10.36 arcsec/yr) has moved 0.31 deg by 2100
    i = _row(hip, 87937)
    dt = 2100.0 - 1991.25
    ra = hip.ra_deg[i] + hip.pmra_masyr[i] * dt / 3.6e6 / np.cos(np.radians(hip.dec_deg[i]))
    dec = hip.dec_deg[i] + hip.pmdec_masyr[i] * dt / 3.6e6
    assert 87937 not in hip_index.cone(ra, dec, 0.05).id
    assert 87937 in hip_index.cone(ra, dec, 0.05, epoch_jyear=2100.0).id
    assert hip_index.max_pm_degyr * 3600 == pytest.approx(10.359, abs=0.01)


def test_unit_vectors():
    v = unit_vectors([0, 90, 0], [0, 0, 90])
    np.testing.assert_allclose(v, np.eye(3), atol=1e-15)


def _write_user_csv(path, cat, drop=()):
    cols = {c: getattr(cat, c) for c in COLUMNS if c not in drop}
    Table(cols).write(path, format="ascii.csv", overwrite=True)


def test_user_csv_round_trip(tmp_path, hip):
    sub = hip.subset(np.arange(0, 2000, 7))
    path = tmp_path / "mine.csv"
    _write_user_csv(path, sub)
    back = read_user_catalog(path)
    assert back.name == "mine" and len(back) == len(sub)
    for c in COLUMNS:
        np.testing.assert_allclose(getattr(back, c), getattr(sub, c), rtol=1e-13, atol=1e-12)


def test_user_csv_defaults_and_epoch(tmp_path):
    path = tmp_path / "few.csv"
    path.write_text("id,ra_deg,dec_deg,mag,plx_mas\n7,10.5,-20.25,5.5,12.0\n3,370.0,89.0,7.25,\n")
    cat = read_user_catalog(path, epoch_jyear=2000.0)
    np.testing.assert_array_equal(cat.id, [3, 7])                 # sorted by id
    np.testing.assert_allclose(cat.ra_deg, [10.0, 10.5])          # 370 wraps to 10
    np.testing.assert_allclose(cat.plx_mas, [0.0, 12.0])          # empty entry -> default 0
    np.testing.assert_allclose(cat.epoch_jyear, [2000.0, 2000.0])
    assert np.all(cat.pmra_masyr == 0) and np.all(cat.rv_kms == 0)
    assert np.all(np.isnan(cat.bv)) and np.all(np.isnan(cat.e_dec_mas))


def test_user_fits(tmp_path, hip):
    sub = hip.subset(slice(100, 150))
    path = tmp_path / "mine.fits"
    cols = {c: getattr(sub, c) for c in COLUMNS if c != "epoch_jyear"}
    Table(cols).write(path, format="fits")
    back = read_user_catalog(path, epoch_jyear=1991.25)
    np.testing.assert_allclose(back.dec_deg, sub.dec_deg, rtol=1e-15)
    np.testing.assert_array_equal(back.id, sub.id)


def test_user_catalog_errors(tmp_path, hip):
    sub = hip.subset(slice(0, 10))
    no_mag = tmp_path / "nomag.csv"
    _write_user_csv(no_mag, sub, drop=("mag",))
    with pytest.raises(ConfigError) as err:
        read_user_catalog(no_mag)
    assert str(err.value) == f"{no_mag}: missing required column 'mag'"

    no_epoch = tmp_path / "noepoch.csv"
    _write_user_csv(no_epoch, sub, drop=("epoch_jyear",))
    with pytest.raises(ConfigError, match="noepoch.csv: missing column 'epoch_jyear'"):
        read_user_catalog(no_epoch)
    with pytest.raises(ConfigError, match="disagrees"):
        read_user_catalog(_dup(tmp_path, sub), epoch_jyear=2000.0)

    dup = tmp_path / "dup.csv"
    dup.write_text("id,ra_deg,dec_deg,mag\n1,0,0,1\n1,1,1,2\n")
    with pytest.raises(ConfigError, match="dup.csv: column 'id' has duplicate"):
        read_user_catalog(dup, 2000.0)
    bad = tmp_path / "bad.csv"
    bad.write_text("id,ra_deg,dec_deg,mag\n1,0,95,1\n")
    with pytest.raises(ConfigError, match="dec_deg"):
        read_user_catalog(bad, 2000.0)
    with pytest.raises(ConfigError, match="unknown catalogue format"):
        read_user_catalog(_touch(tmp_path / "cat.xlsx"))
    with pytest.raises(ConfigError, match="not found"):
        read_user_catalog(tmp_path / "absent.csv")


def _dup(tmp_path, sub):
    path = tmp_path / "with_epoch.csv"
    _write_user_csv(path, sub)     # epoch 1991.25 in the table
    return path


def _touch(path):
    path.write_text("x\n")
    return path


def test_commands_build_info_query(tmp_path, hip, capsys):
    src = tmp_path / "user.csv"
    _write_user_csv(src, hip.subset(np.arange(0, len(hip), 50)), drop=("epoch_jyear",))
    out = cmd_build(tmp_path / "cat.npz", user=src, epoch=1991.25)
    cat, index = open_catalog(out)
    assert len(cat) == len(range(0, len(hip), 50)) and cat.name == "user"
    assert cmd_info(out)["n_stars"] == len(cat)

    sel = cmd_query(out, 279.23, 38.78, 10.0, 7.0, out=tmp_path / "q.csv")
    again = read_user_catalog(tmp_path / "q.csv")
    np.testing.assert_array_equal(np.sort(again.id), np.sort(sel.id))
    assert set(sel.id.tolist()) == _brute_cone(cat, 279.23, 38.78, 10.0, 7.0)
    printed = capsys.readouterr().out
    assert f"{len(cat)} stars" in printed

    with pytest.raises(PipelineError, match="catalog build"):
        open_catalog(tmp_path / "absent.npz")


def test_catalog_parser():
    parser = argparse.ArgumentParser()
    add_catalog_parser(parser.add_subparsers(dest="command"))
    a = parser.parse_args(["catalog", "build", "--user", "x.csv", "--epoch", "2000.0"])
    assert (a.user, a.epoch, a.out, a.source) == ("x.csv", 2000.0, None, None)
    a = parser.parse_args(["catalog", "query", "10", "-5", "2", "--mag-max", "8"])
    assert (a.ra, a.dec, a.radius, a.mag_max, a.path) == (10.0, -5.0, 2.0, 8.0, None)
    assert callable(a.func)
    a = parser.parse_args(["catalog", "info", "some.npz"])
    assert a.path == "some.npz"


def test_save_load_round_trip(tmp_path, hip):
    sub = hip.subset(slice(0, 500))
    back = Catalog.load(sub.save(tmp_path / "s.npz"))
    assert back.name == "hip2"
    for c in COLUMNS:
        np.testing.assert_array_equal(getattr(back, c), getattr(sub, c))
