"""What a result was made from: versions, checksums of the input, config and catalogue.

``solution.json`` carries it (``provenance``, ``input_sha256``) so that a
solution names its input unambiguously and a later look can tell an outdated
one (its input changed since) from a current one (``outdated``).
"""
from __future__ import annotations

import hashlib
import json
from functools import lru_cache
from pathlib import Path

_CHUNK = 1 << 20


def sha256_file(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(_CHUNK), b""):
            h.update(block)
    return h.hexdigest()


@lru_cache(maxsize=8)
def _sha256_cached(path: str, size: int, mtime_ns: int) -> str:
    return sha256_file(path)


def sha256_cached(path) -> str:
    """sha256 of a large file read once per process (keyed by path, size and modification time)."""
    st = Path(path).stat()
    return _sha256_cached(str(Path(path).resolve()), st.st_size, st.st_mtime_ns)


def sha256_json(obj) -> str:
    """sha256 of a JSON-able object in a canonical form (sorted keys)."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


def catalog_checksum(path) -> str:
    """sha256 of a catalogue: the file's, or for a directory (HATS, Parquet) that of its file names, sizes and
    modification times (reading terabytes for a checksum would serve no one)."""
    p = Path(path)
    if not p.is_dir():
        return sha256_cached(p)
    listing = [(str(f.relative_to(p)), f.stat().st_size, f.stat().st_mtime_ns) for f in sorted(p.rglob("*"))
               if f.is_file()]
    return sha256_json(listing)


def input_files(path) -> list[Path]:
    """The files a plate is read from: the plate file and its keyword sidecar ``<stem>.yaml`` if any."""
    from pipeline.plate_names import plate_stem

    path = Path(path)
    side = path.with_name(plate_stem(path) + ".yaml")  # P001.yaml beside P001.fits.fz
    return [path] + ([side] if side.is_file() and side != path else [])


def input_checksums(path) -> dict:
    """{file name: sha256} of a plate's input files."""
    return {p.name: sha256_file(p) for p in input_files(path)}


def input_stats(path) -> dict:
    """{file name: [size bytes, modification time ns]} of a plate's input files: a quick check, as rsync's,
    of whether they may have changed since (run.json records it; a difference asks the checksums)."""
    out = {}
    for p in input_files(path):
        st = p.stat()
        out[p.name] = [int(st.st_size), int(st.st_mtime_ns)]
    return out


def versions() -> dict:
    import astropy
    import erfa
    import numpy
    import scipy

    import pipeline

    return {"pipeline": f"pipeline {pipeline.__version__}", "numpy": numpy.__version__,
            "astropy": astropy.__version__, "erfa": erfa.__version__, "scipy": scipy.__version__}


def _file_sha256(path) -> str | None:
    """sha256 of a file, or None when it cannot be read (the reduction then reports it)."""
    try:
        return sha256_file(path)
    except OSError:
        return None


def reduction_options(*, camera=None, degree=None, distortion=None, catalog=None, wcs_kind="tpv",
                      wcs_header=False) -> dict:
    """What a reduction depends on beside its plate files: the options of ``reduce``/``batch``, files by content.

    run.json records it (``options``); a result made with other options is not
    current (:func:`outdated`). ``camera``: the config file named (by path, or
    by name in configs/cameras/), by checksum; None when TELESCOP picks it.
    """
    from pipeline.config import CAMERA_DIR, DEFAULT_CATALOG

    cam = None
    if camera is not None:
        path = Path(camera)
        if not path.suffix and not path.exists():
            path = CAMERA_DIR / f"{camera}.yaml"
        cam = _file_sha256(path) or f"unreadable {camera}"
    cat = Path(catalog) if catalog is not None else DEFAULT_CATALOG
    try:
        cat_sha = catalog_checksum(cat)    # a deep catalogue's directory too: batch sees it changed
    except OSError:
        cat_sha = None
    return {"camera_sha256": cam, "degree": None if degree is None else int(degree),
            "distortion_sha256": None if distortion is None else (_file_sha256(distortion) or f"unreadable {distortion}"),
            "catalog_sha256": cat_sha, "wcs": str(wcs_kind).lower(), "wcs_header": bool(wcs_header)}


def outdated(solution: dict, plate=None, *, options=None, recorded_options=None) -> str | None:
    """Why a solution is not the current result of its input, or None when it is: the one rule of "current".

    The plate's files (plate and keyword sidecar) by content: the checksums
    the solution recorded against those of ``plate`` now (default: the file it
    was reduced from). With ``options`` (:func:`reduction_options`, asked now)
    also the options the result was made with (``recorded_options``, run.json's).
    Solutions without checksums (written before them) are taken as current;
    with options asked, a result that recorded none is not.
    ``series`` asks it of each solution, ``batch`` of each plate.
    """
    prov = solution.get("provenance") if isinstance(solution.get("provenance"), dict) else {}
    want = prov.get("inputs") or {}
    if plate is None:
        if not want and solution.get("input_sha256") is None:
            return None
        plate = Path(str(prov.get("input_path") or solution.get("source", "")))
    plate = Path(plate)
    if not plate.is_file():
        return f"its input {plate} is gone"
    if want:
        now = input_checksums(plate)
        changed = sorted(set(now) ^ set(want) | {k for k in now if k in want and now[k] != want[k]})
        if changed:
            return f"its input {plate.parent / changed[0]} changed since it was reduced"
    elif solution.get("input_sha256") and sha256_file(plate) != solution["input_sha256"]:
        return f"its input {plate} changed since it was reduced"
    if options is not None:
        if not isinstance(recorded_options, dict):
            return "the options it was reduced with are not recorded"
        diff = sorted(k for k in set(options) | set(recorded_options) if options.get(k) != recorded_options.get(k))
        if diff:
            return f"reduced with other options ({', '.join(diff)})"
    return None
