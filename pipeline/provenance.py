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


def input_files(path) -> list[Path]:
    """The files a plate is read from: the plate file and its keyword sidecar ``<stem>.yaml`` if any."""
    from pipeline.io import plate_stem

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


def outdated(solution: dict) -> str | None:
    """Why a solution no longer describes its input (changed or gone), or None when it still does.

    Solutions without checksums (written before them) are taken as current.
    """
    want = (solution.get("provenance") or {}).get("inputs") or {}
    if not want and solution.get("input_sha256") is None:
        return None
    src = Path(str((solution.get("provenance") or {}).get("input_path") or solution.get("source", "")))
    if not src.is_file():
        return f"its input {src} is gone"
    if solution.get("input_sha256") and sha256_file(src) != solution["input_sha256"]:
        return f"its input {src} changed since it was reduced"
    for p in input_files(src)[1:]:
        if p.name in want and sha256_file(p) != want[p.name]:
            return f"its input {p} changed since it was reduced"
    return None
