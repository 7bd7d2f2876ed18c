"""The one atomic writer (pipeline/files.py): whole or nothing, no gap, concurrent writers, leftovers, modes."""
import multiprocessing as mp
import os
import stat
import time

import numpy as np
import pytest

from pipeline import files
from pipeline.files import atomic_folder, clean_leftovers, install_folder, write_file


def _make(final, token):
    with atomic_folder(final) as tmp:
        (tmp / "solution.json").write_text(f'{{"token": "{token}", "end": 1}}\n')
        (tmp / "stars.ecsv").write_text(f"# token {token}\n")


def test_write_file_text_bytes_function_and_mode(tmp_path):
    old = os.umask(0o022)
    try:
        a = write_file(tmp_path / "a.txt", "hello")
        b = write_file(tmp_path / "b.bin", b"\x00\x01")
        c = write_file(tmp_path / "c.npz", lambda p: np.savez(p, x=np.arange(3)))
    finally:
        os.umask(old)
    assert a.read_text() == "hello" and b.read_bytes() == b"\x00\x01"
    assert np.load(c)["x"].tolist() == [0, 1, 2]
    for p in (a, b, c):
        assert stat.S_IMODE(p.stat().st_mode) == 0o644
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt", "b.bin", "c.npz"]  # no temporary left


def test_write_file_failure_leaves_old_and_no_temporary(tmp_path):
    write_file(tmp_path / "a.txt", "old")

    def fail(p):
        p.write_text("half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError):
        write_file(tmp_path / "a.txt", fail)
    assert (tmp_path / "a.txt").read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["a.txt"]


def test_folder_mode_and_replacement(tmp_path):
    old = os.umask(0o022)
    try:
        _make(tmp_path / "p", "1")
        _make(tmp_path / "p", "2")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "p").stat().st_mode) == 0o755
    assert stat.S_IMODE((tmp_path / "p" / "stars.ecsv").stat().st_mode) == 0o644
    assert '"2"' in (tmp_path / "p" / "solution.json").read_text()
    assert [p.name for p in tmp_path.iterdir()] == ["p"]


def test_failed_folder_leaves_old(tmp_path):
    _make(tmp_path / "p", "1")
    with pytest.raises(ValueError):
        with atomic_folder(tmp_path / "p") as tmp:
            (tmp / "solution.json").write_text("half")
            raise ValueError("boom")
    assert '"1"' in (tmp_path / "p" / "solution.json").read_text()
    assert [p.name for p in tmp_path.iterdir()] == ["p"]


def test_leftovers_of_a_dead_process_are_cleaned_not_a_live_ones(tmp_path):
    proc = mp.get_context("fork").Process(target=os._exit, args=(0,))
    proc.start()
    proc.join()
    dead = tmp_path / f".p.tmp-{proc.pid}-0123abcd"
    dead.mkdir()
    (dead / "solution.json").write_text("{}")
    live = tmp_path / f".p.tmp-{os.getpid()}-0123abcd"
    live.mkdir()
    user = tmp_path / ".p.notes"  # a user's hidden file: not ours
    user.write_text("mine")
    assert clean_leftovers(tmp_path / "p") == [dead]
    _make(tmp_path / "p", "1")
    assert live.exists() and user.exists() and not dead.exists()


def test_link_fallback_without_exchange(tmp_path, monkeypatch):
    monkeypatch.setattr(files, "_RENAMEAT2", [None])
    _make(tmp_path / "p", "1")  # new: a plain folder
    _make(tmp_path / "p", "2")  # converted to a link to a version
    _make(tmp_path / "p", "3")  # the link switched
    p = tmp_path / "p"
    assert p.is_symlink() and '"3"' in (p / "solution.json").read_text()
    monkeypatch.setattr(files, "VERSION_GRACE_S", 0.0)
    _make(p, "4")
    assert len(list(tmp_path.iterdir())) == 3  # the link, its version, the version replaced (kept for readers)


def _writer(final, n, tag, errors):
    for i in range(n):
        try:
            _make(final, f"{tag}{i}")
        except Exception as exc:  # noqa: BLE001 - counted, the test asserts none
            errors.put(f"{type(exc).__name__}: {exc}")
            return


@pytest.mark.slow  # about 15 s on two idle cores: 10,000 replacements
@pytest.mark.parametrize("exchange", [True, False], ids=["renameat2", "link"])
def test_two_writers_and_a_poller_never_see_missing_or_mixed(tmp_path, exchange):
    """10,000 replacements of one reduction by two processes; a poller reads it all along."""
    if not exchange:
        files._RENAMEAT2[:] = [None]  # inherited by the forked writers
    try:
        final = tmp_path / "plate"
        _make(final, "start")
        _make(final, "start")  # the link layout's one non-atomic step (a real folder into a link) before the race
        if not exchange:
            assert final.is_symlink()
        ctx = mp.get_context("fork")
        errors = ctx.Queue()
        n = 5000 if exchange else 300
        writers = [ctx.Process(target=_writer, args=(final, n, t, errors)) for t in "ab"]
        for w in writers:
            w.start()
        polls = missing = mixed = 0
        while any(w.is_alive() for w in writers):
            polls += 1
            try:
                dfd = os.open(final, os.O_RDONLY | os.O_DIRECTORY)
            except FileNotFoundError:
                missing += 1
                continue
            try:
                with open(os.open("solution.json", os.O_RDONLY, dir_fd=dfd)) as f:
                    sol = f.read()
                with open(os.open("stars.ecsv", os.O_RDONLY, dir_fd=dfd)) as f:
                    stars = f.read()
            except FileNotFoundError:
                # the version opened was swapped out and is being removed: fine only if it is gone from the path
                if os.fstat(dfd).st_ino == os.stat(final).st_ino:
                    missing += 1
                continue
            finally:
                os.close(dfd)
            token = sol.split('"token": "')[1].split('"')[0]
            if stars != f"# token {token}\n" or not sol.endswith("1}\n"):
                mixed += 1
        for w in writers:
            w.join()
        errs = []
        while not errors.empty():
            errs.append(errors.get())
    finally:
        files._RENAMEAT2[:] = []
    assert errs == []
    assert polls > 100 and missing == 0 and mixed == 0, (polls, missing, mixed)
    if not exchange:
        files.VERSION_GRACE_S = 0.0
        try:
            _make(final, "end")
        finally:
            files.VERSION_GRACE_S = 60.0
    left = sorted(p.name for p in tmp_path.iterdir())
    assert "plate" in left and len(left) <= 3, left  # the link, its version and at most the one it replaced


def test_install_into_nothing_and_over_an_empty_folder(tmp_path):
    t = tmp_path / ".x.tmp-1-00000000"
    t.mkdir()
    (t / "f").write_text("1")
    install_folder(t, tmp_path / "x")
    assert (tmp_path / "x" / "f").read_text() == "1" and not t.exists()
