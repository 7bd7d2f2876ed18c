"""A full disk: measure's three files and a re-reduced folder are all written or all left as they were, with
one line and exit 2 (the file system's refusal simulated at the nth write)."""
import errno
import hashlib
import os

import pytest

from conftest import run_cli


def _digest(folder):
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir()) if p.is_file()}


@pytest.fixture
def full_after(monkeypatch):
    """Make the nth and later os.fdopen writes of the pipeline's writers fail with ENOSPC."""
    def arm(n):
        real = os.fdopen
        calls = {"n": 0}

        def fdopen(fd, *a, **k):
            calls["n"] += 1
            if calls["n"] >= n:
                os.close(fd)
                raise OSError(errno.ENOSPC, "No space left on device")
            return real(fd, *a, **k)
        monkeypatch.setattr("pipeline.files.os.fdopen", fdopen)
    return arm


def test_measure_on_a_full_disk_leaves_the_old_results(small_plates, tmp_path, capsys, full_after):
    assert run_cli(capsys, "reduce", small_plates / "plates" / "ts-002.csv", "--out", tmp_path / "red")[0] == 0
    t = tmp_path / "t.csv"
    t.write_text("x_mm,y_mm\n1.0,2.0\n3.0,-4.0\n")
    out = tmp_path / "m" / "d.ecsv"
    assert run_cli(capsys, "measure", tmp_path / "red" / "ts-002", t, "--out", out)[0] == 0
    before = _digest(out.parent)
    t.write_text("x_mm,y_mm\n1.5,2.0\n")
    full_after(2)   # the table is written, the covariance is not
    rc, _, err = run_cli(capsys, "measure", tmp_path / "red" / "ts-002", t, "--out", out)
    assert rc == 2 and "No space left" in err and len(err.strip().splitlines()) == 1, err
    assert _digest(out.parent) == before
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")]


def test_rereduce_on_a_full_disk_leaves_the_old_folder(small_plates, tmp_path, capsys, monkeypatch):
    plate = small_plates / "plates" / "ts-002.csv"
    assert run_cli(capsys, "reduce", plate, "--out", tmp_path / "red")[0] == 0
    before = _digest(tmp_path / "red" / "ts-002")

    def no_space(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")
    # the folder's files go through pathlib's writers: a full disk at the star table
    monkeypatch.setattr("astropy.table.Table.write", lambda *a, **k: no_space())
    rc, _, err = run_cli(capsys, "reduce", plate, "--out", tmp_path / "red")
    assert rc != 0 and "No space left" in err and "internal error" not in err, err
    assert _digest(tmp_path / "red" / "ts-002") == before
