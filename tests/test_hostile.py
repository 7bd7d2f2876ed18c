"""Hostile use of db, batch, measure, wcs, detect: nothing lost, nothing hangs.

Each test is one class of the README's "Reliability" table (``CLASSES`` below,
appended to tests/test_robustness.py's list, which keeps the table and the
lists equal). A refusal is one line, exit 2, and the file it would have hit is
compared byte for byte before and after; a server that never answers is a
socket on 127.0.0.1 that accepts and stays silent, closed at the end.
"""
import hashlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from astropy.table import Table

from conftest import REPO, run_cli

# (class of input, outcome): rows of the README's reliability table, after tests/test_robustness.py's own
CLASSES = [
    ("db export --out onto the results database", "refused, exit 2, the database unchanged byte for byte"),
    ("db query with several statements, SET TRANSACTION READ WRITE, DO ... COMMIT or ATTACH",
     "refused by the database, exit 2, nothing written (tests/db/test_db.py)"),
    ("measure or wcs --out onto a reduction folder's own file", "refused, exit 2, the file unchanged"),
    ("--out onto an input (detect, measure, wcs), or measure's report onto its table",
     "refused, exit 2, the input unchanged"),
    ("batch of two plates with the same name", "refused before any work, exit 2"),
    ("a failed re-reduction in batch --db", "the folder and the database keep the earlier reduction "
                                            "(tests/test_batch.py)"),
    ("batch re-run with another --degree, --wcs, --distortion or --catalog", "reduced again, never 'up to date'"),
    ("a plate edited to the same size, its old time restored", "batch reduces it again; series and batch agree "
                                                               "(tests/test_batch.py)"),
    ("a failed db export over an earlier one", "the earlier file unchanged (tests/db/test_db.py)"),
    ("a database path with ?, # or % in it", "that path, never another file (tests/db/test_db.py)"),
    ("a database server or Dask scheduler that accepts and never answers, or refuses",
     "one line, exit 2, within 30 s"),
    ("a solution.json that is [] (measure, wcs)", "one line, exit 2"),
    ("measure --at asking for 10^10 epochs", "one line, exit 2"),
    ("a symbolic link loop as a plate", "one line, exit 1, no internal error"),
    ("db export into a missing folder, or a malformed database URL", "one line, exit 2"),
    ("db ingest of a solution of the wrong shape", "one line naming the file, exit 2"),
    ("Ctrl-C on batch", "one line 'interrupted', exit 130, no traceback"),
    ("wcs run from another folder than reduce", "the scan found by its recorded absolute path"),
    ("wcs --sip --write-wcs-header after a TPV one", "both headers kept, the SIP one as <stem>-sip.wcs.hdr"),
]

PY = [sys.executable, "-m", "pipeline"]


def _sha(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _refused(capsys, *argv, victims=()):
    """Run the CLI, expect one line on stderr and exit 2, the victims unchanged byte for byte; the line."""
    before = {v: _sha(v) for v in victims}
    rc, out, err = run_cli(capsys, *argv)
    assert rc == 2, (rc, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "internal error" not in lines[0] and "Traceback" not in err
    assert {v: _sha(v) for v in victims} == before
    return lines[0]


@pytest.fixture(scope="module")
def red(small_plates, tmp_path_factory):
    """ts-003 reduced with --db into OUT (a module's own copy of the plate): (OUT, its reduction folder, plate)."""
    from pipeline.cli import main

    root = tmp_path_factory.mktemp("hostile")
    for ext in ("csv", "yaml"):
        shutil.copy(small_plates / "plates" / f"ts-003.{ext}", root)
    plate = root / "ts-003.csv"
    assert main(["reduce", str(plate), "--out", str(root / "out"), "--db"]) == 0
    return root / "out", root / "out" / "ts-003", plate


@pytest.fixture(scope="module")
def targets(red, tmp_path_factory):
    """Three targets on the plate with epochs (a pass's images)."""
    path = tmp_path_factory.mktemp("targets") / "t.csv"
    Table({"id": ["a", "b", "c"], "x_mm": [1.0, 3.0, 5.0], "y_mm": [2.0, 4.0, 4.0], "t_s": [0.0, 10.0, 20.0]}
          ).write(path, format="ascii.csv")
    return path


# ------------------------------------------------------------------------------------------ lost or overwritten
def test_export_onto_the_database_is_refused(red, capsys):
    out, _, _ = red
    line = _refused(capsys, "db", out, "export", "--table", "plates", "--out", out / "results.sqlite",
                    victims=[out / "results.sqlite"])
    assert line.startswith(f"{out / 'results.sqlite'}: ")
    # another spelling of the same file, and another results database, are refused too
    other = out.parent / "copy.sqlite"
    shutil.copy(out / "results.sqlite", other)
    _refused(capsys, "db", out, "export", "--out", out / ".." / out.name / "results.sqlite",
             victims=[out / "results.sqlite"])
    _refused(capsys, "db", out, "export", "--out", other, victims=[other])


@pytest.mark.parametrize("argv", [("measure", "{R}", "{T}", "--out", "{R}/stars.ecsv"),
                                  ("measure", "{R}", "{T}", "--out", "{R}/solution.json"),
                                  ("measure", "{R}", "{T}", "--out", "{R}/report.ecsv"),   # its html: report.html
                                  ("wcs", "{R}", "--out", "{R}/solution.json"),
                                  ("wcs", "{R}", "--out", "{R}/stars.ecsv")])
def test_out_onto_a_reductions_own_file_is_refused(red, targets, capsys, argv):
    _, folder, _ = red
    argv = [a.format(R=folder, T=targets) for a in argv]
    victims = [folder / n for n in ("solution.json", "stars.ecsv", "report.html", "run.json", "stars.reg")]
    line = _refused(capsys, *argv, victims=victims)
    assert f"reduction folder {folder}" in line


def test_out_onto_an_input_is_refused(red, targets, tmp_path, capsys):
    _, folder, plate = red
    scan = tmp_path / "scan.fits"
    scan.write_bytes(b"SIMPLE  =                    T" + b" " * 2850)  # refused before it is read
    _refused(capsys, "detect", scan, "--out", scan, victims=[scan])
    link = tmp_path / "link.fits"
    link.symlink_to(scan)
    _refused(capsys, "detect", scan, "--out", link, victims=[scan])          # the same file by a link
    _refused(capsys, "wcs", folder, "--out", plate, victims=[plate])          # the reduction's own plate file
    _refused(capsys, "measure", folder, targets, "--out", targets, victims=[targets])
    os.chdir(targets.parent)
    try:
        _refused(capsys, "measure", folder, "t.csv", "--out", f"../{targets.parent.name}/t.csv", victims=[targets])
    finally:
        os.chdir(REPO)
    # the report goes to OUT.html: not onto the table itself, nor onto an input
    html = tmp_path / "D.html"
    html.write_text("<p>a user's page</p>")
    _refused(capsys, "measure", folder, targets, "--out", html, victims=[html])
    t_html = targets.with_suffix(".html")
    shutil.copy(targets, t_html)
    try:
        _refused(capsys, "measure", folder, t_html, "--out", targets.with_suffix(".ecsv"), victims=[t_html])
    finally:
        t_html.unlink()
    assert not targets.with_suffix(".ecsv").exists()


def test_batch_of_two_plates_of_one_name_is_refused(small_plates, tmp_path, capsys):
    a, b = tmp_path / "A", tmp_path / "B"
    for d, plate in ((a, "ts-001"), (b, "ts-002")):
        d.mkdir()
        for ext in ("csv", "yaml"):
            shutil.copy(small_plates / "plates" / f"{plate}.{ext}", d / f"x.{ext}")
    line = _refused(capsys, "batch", a / "x.csv", b / "x.csv", "--out", tmp_path / "X", "--db")
    assert line.startswith(f"{b / 'x.csv'}: same name as {a / 'x.csv'}")
    assert not (tmp_path / "X").exists()      # refused before any work


def test_batch_sees_changed_options(red, tmp_path):
    from pipeline.batch import is_stale
    from pipeline.provenance import reduction_options

    out, folder, plate = red
    recorded = __import__("json").loads((folder / "run.json").read_text())["options"]
    same = reduction_options()
    assert recorded == same and not is_stale(plate, out, options=same)
    dist = tmp_path / "distortion.yaml"
    dist.write_text("R_cm: 2.5\nA: [0.1, 0.0]\n")
    cat = tmp_path / "cat.npz"
    shutil.copy(REPO / "catalogs" / "data" / "hip2.npz", cat)
    with open(cat, "ab") as f:
        f.write(b"\0")                        # another catalogue under another name
    for kw in ({"degree": 3}, {"wcs_kind": "sip"}, {"wcs_header": True}, {"distortion": dist}, {"catalog": cat},
               {"camera": "test-small"}):
        assert is_stale(plate, out, options=reduction_options(**kw)), kw
    # a copy of the default catalogue under another name is the same catalogue
    same_cat = tmp_path / "same.npz"
    shutil.copy(REPO / "catalogs" / "data" / "hip2.npz", same_cat)
    assert not is_stale(plate, out, options=reduction_options(catalog=same_cat))


# ------------------------------------------------------------------------------------------ hangs
@pytest.fixture
def silent_port():
    """A TCP port on 127.0.0.1 that accepts connections and never says a word; closed after the test."""
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(16)
    srv.settimeout(0.2)
    held, stop = [], threading.Event()

    def accept():
        while not stop.is_set():
            try:
                held.append(srv.accept()[0])
            except OSError:  # the accept timeout, or the socket closed
                continue

    t = threading.Thread(target=accept, daemon=True)
    t.start()
    yield srv.getsockname()[1]
    stop.set()
    t.join(5)
    for c in held:
        c.close()
    srv.close()


def _within(seconds, fn):
    """fn() in a thread, which must end within ``seconds``; its result."""
    box = []
    t = threading.Thread(target=lambda: box.append(fn()), daemon=True)
    t0 = time.monotonic()
    t.start()
    t.join(seconds)
    assert not t.is_alive(), f"still running after {seconds} s"
    return box[0], time.monotonic() - t0


def test_silent_database_server_is_one_line_in_time(silent_port, small_plates, tmp_path, capsys, monkeypatch):
    import importlib

    engine = importlib.import_module("pipeline.db.engine")  # the module (pipeline.db.engine is its function)
    assert engine.CONNECT_TIMEOUT_S < 30
    monkeypatch.setattr(engine, "CONNECT_TIMEOUT_S", 2)
    url = f"postgresql://u@127.0.0.1:{silent_port}/db"
    plate = small_plates / "plates" / "ts-001.csv"
    for argv in (("db", url, "plates"), ("batch", plate, "--out", tmp_path / "o", "--db", url)):
        (rc, _, err), dt = _within(30, lambda: run_cli(capsys, *argv))
        lines = err.strip().splitlines()
        assert rc == 2 and len(lines) == 1 and "127.0.0.1" in lines[0] and dt < 10, (argv, err, dt)
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("silent", [True, False])
def test_silent_or_refused_scheduler_is_one_line_in_time(silent, silent_port, small_plates, tmp_path, capsys,
                                                         monkeypatch):
    from pipeline import batch
    from pipeline.db.server import _free_port

    assert batch.CONNECT_TIMEOUT_S < 30
    monkeypatch.setattr(batch, "CONNECT_TIMEOUT_S", 2)
    port = silent_port if silent else _free_port()   # nothing listens on a free port: refused
    plate = small_plates / "plates" / "ts-001.csv"
    res, dt = _within(30, lambda: run_cli(capsys, "batch", plate, "--out", tmp_path / "o",
                                          "--scheduler", f"tcp://127.0.0.1:{port}"))
    rc, _, err = res
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and lines[0].startswith(f"tcp://127.0.0.1:{port}: "), err
    assert dt < 15


# ------------------------------------------------------------------------------------------ minor
def test_solution_that_is_a_list(red, targets, tmp_path, capsys):
    _, folder, _ = red
    bad = tmp_path / "bad"
    shutil.copytree(folder, bad)
    (bad / "solution.json").write_text("[]")
    for argv in (("measure", bad, targets, "--out", tmp_path / "d.ecsv"), ("wcs", bad)):
        line = _refused(capsys, *argv)
        assert line.startswith(str(bad / "solution.json"))


def test_absurd_count_of_epochs(red, targets, tmp_path, capsys):
    _, folder, _ = red
    line = _refused(capsys, "measure", folder, targets, "--out", tmp_path / "d.ecsv", "--fit-pass",
                    "--at", "0:1e10:1")
    assert "epochs" in line and not (tmp_path / "d.ecsv").exists()


def test_symlink_loop_as_a_plate(tmp_path, capsys):
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    a.symlink_to(b)
    b.symlink_to(a)
    rc, _, err = run_cli(capsys, "reduce", a, "--out", tmp_path / "o")
    assert rc == 1 and len(err.strip().splitlines()) == 1 and "internal error" not in err
    assert err.startswith(str(a))
    _refused(capsys, "detect", a, "--out", tmp_path / "s.ecsv")


def test_export_into_a_missing_folder_and_a_malformed_url(red, tmp_path, capsys):
    out, _, _ = red
    line = _refused(capsys, "db", out, "export", "--out", tmp_path / "nowhere" / "x.parquet")
    assert line.startswith(str(tmp_path / "nowhere" / "x.parquet"))
    assert not (tmp_path / "nowhere").exists()
    for url in ("postgresql://u@h:notaport/db", "postgresql://u@[::1/db"):
        assert "not a database URL" in _refused(capsys, "db", url, "plates")


def test_ingest_of_a_solution_of_the_wrong_shape(red, tmp_path, capsys):
    import json

    _, folder, _ = red
    sol = json.loads((folder / "solution.json").read_text())
    for k, (field, value) in enumerate((("epoch_utc", 5), ("axis", []), ("camera_constant_mm", {"value": "big"}),
                                        ("epoch_utc", "yesterday"))):
        bad = tmp_path / f"bad-{k}" / "ts-003"
        shutil.copytree(folder, bad)
        (bad / "solution.json").write_text(json.dumps({**sol, field: value}))
        line = _refused(capsys, "db", tmp_path / "db", "ingest", bad)
        assert line.startswith(str(bad / "solution.json")), line


@pytest.mark.slow  # a local cluster started and interrupted: 10 to 40 s on two shared cores
def test_ctrl_c_on_batch(small_plates, tmp_path):
    """SIGINT to the whole process group (as a terminal sends it) while the workers reduce."""
    plates = []
    for i in range(6):
        for ext in ("csv", "yaml"):
            shutil.copy(small_plates / "plates" / f"ts-00{1 + i % 3}.{ext}", tmp_path / f"p{i}.{ext}")
        plates.append(str(tmp_path / f"p{i}.csv"))
    out = tmp_path / "out"
    proc = subprocess.Popen([*PY, "batch", *plates, "--workers", "2", "--out", str(out)], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        t0 = time.monotonic()
        # a worker has started writing a reduction: the hidden folder of pipeline/files.py appears
        while not (out.is_dir() and any(e.name.startswith(".") for e in out.iterdir())):
            assert proc.poll() is None and time.monotonic() - t0 < 90, "batch ended before it could be interrupted"
            time.sleep(0.02)
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 130, err
    assert err.strip().splitlines() == ["interrupted"], err
    time.sleep(1)  # the workers' last writes: whole folders or none
    for d in out.iterdir():
        if not d.name.startswith("."):
            assert (d / "run.json").is_file() and (d / "solution.json").is_file()


@pytest.fixture(scope="module")
def scan_reduction(tmp_path_factory):
    """ts-004 (a FITS scan) reduced with --write-wcs-header from its own folder by a relative path."""
    from pipeline.simulate import simulate_series

    root = tmp_path_factory.mktemp("scan")
    simulate_series(REPO / "configs" / "series" / "test-small.yaml", root / "data", only=["ts-004"])
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    subprocess.run([*PY, "reduce", "plates/ts-004.fits", "--out", str(root / "out"), "--write-wcs-header"],
                   cwd=root / "data", env=env, check=True, capture_output=True)
    return root / "out" / "ts-004", env


def test_wcs_from_another_folder_and_sip_beside_tpv(scan_reduction, tmp_path):
    folder, env = scan_reduction
    tpv = folder / "ts-004.wcs.hdr"
    before = _sha(tpv)
    res = subprocess.run([*PY, "wcs", str(folder), "--sip", "--write-wcs-header"], cwd=tmp_path, env=env,
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert _sha(tpv) == before                  # the TPV header kept
    from astropy.io import fits

    sip = fits.getheader(folder / "ts-004-sip.wcs.hdr")
    assert sip["CTYPE1"].endswith("-SIP") and fits.getheader(tpv)["CTYPE1"].endswith("-TPV")
    scan = fits.getheader(folder.parents[1] / "data" / "plates" / "ts-004.fits")
    assert sip["DATE-OBS"] == scan["DATE-OBS"]  # the scan's header, found from elsewhere
    assert (folder / "plate-sip.wcs").is_file()


def test_a_ctrl_c_lost_in_an_import_is_still_an_interrupt(monkeypatch, capsys):
    """A KeyboardInterrupt raised in the middle of an import can be lost, and the half-made module's next
    import fails instead (CI, 0.2 s into a batch: ``ImportError: cannot import name 'AuthenticationError'
    from partially initialized module 'multiprocessing'``, exit 3). Once main has seen a Ctrl-C, whatever
    fails after it is the interrupt: one line, 130; without one the same error is an internal error."""
    import argparse

    import pipeline
    from pipeline import cli

    def half_imported(args):
        raise ImportError("cannot import name 'AuthenticationError' from partially initialized module "
                          "'multiprocessing' (most likely due to a circular import)")

    def parser(command):
        p = argparse.ArgumentParser()
        p.set_defaults(func=half_imported)
        return p

    monkeypatch.setattr(cli, "build_parser", parser)
    assert cli.main([]) == cli.EXIT_INTERNAL
    assert capsys.readouterr().err.startswith("internal error: ImportError")
    monkeypatch.setattr(pipeline, "SIGINTS_IN_MAIN", [2])
    assert cli.main([]) == cli.EXIT_INTERRUPT
    assert capsys.readouterr().err.strip().splitlines() == ["interrupted"]
