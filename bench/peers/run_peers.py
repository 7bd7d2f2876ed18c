"""Peers of bench/identify.py, run inside bench/.venv-peers (numpy, tetra3 from cedar-solve, astroalign).

    bench/.venv-peers/bin/python bench/peers/run_peers.py PLATES.json HIP_MAIN.dat RESULTS.json

PLATES.json (written by bench/identify.py): ``plates`` and ``nulls``, each a list of
``{xy_mm, flux, c_mm, plate_mm, fov_deg, ra_deg, dec_deg, parity, cat_xy_mm}``.

tetra3 gets the detections as pixel centroids (10 um pixels), brightest first, the field
estimate and its own database built here from HIP_MAIN.dat for 10-50 degree fields. It
has no notion of a mirrored image, so each plate is tried as given and then flipped; the
time counts both. A solution is right when its centre is within 0.5 deg of the truth.

astroalign is no plate solver: it matches two point lists by triangle invariants. It gets
the detections and the catalogue stars projected about the *true* centre (``cat_xy_mm``,
the 60 brightest), again as given and flipped; it is right when the similarity maps the
plate centre within 1% of the plate size of the projection centre. (For the null fields
it gets a catalogue projection of a random field.)
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

PIXEL_MM = 0.010


def sep_deg(ra1, dec1, ra2, dec2):
    r1, d1, r2, d2 = np.radians([ra1, dec1, ra2, dec2])
    c = np.sin(d1) * np.sin(d2) + np.cos(d1) * np.cos(d2) * np.cos(r1 - r2)
    return float(np.degrees(np.arccos(np.clip(c, -1, 1))))


def tetra3_db(hip_main: Path, out: Path, fov_range=(10.0, 50.0)):
    import tetra3

    db = hip_main.parent / f"tetra3_hip_{fov_range[0]:g}_{fov_range[1]:g}"
    t = tetra3.Tetra3(load_database=None)
    t0 = time.perf_counter()
    if not db.with_suffix(".npz").is_file():
        t.generate_database(max_fov=float(fov_range[1]), min_fov=float(fov_range[0]), star_catalog=str(hip_main),
                            save_as=str(db), epoch_proper_motion=None)
        built = time.perf_counter() - t0
    else:
        built = None
    t.load_database(str(db))
    return t, built, db.with_suffix(".npz").stat().st_size / 1e6


def run_tetra3(t3, plate):
    xy = np.asarray(plate["xy_mm"])
    order = np.argsort(-np.asarray(plate["flux"]))
    pix = plate.get("pixel_mm", PIXEL_MM)
    # a square plate of plate_mm, or a sensor of size_px (columns, rows) of pixel_mm
    nx, ny = plate.get("size_px") or (plate["plate_mm"] / pix, plate["plate_mm"] / pix)
    t0 = time.perf_counter()
    for flip in (1, -1):
        # tetra3 centroids are (y, x) pixels from the top-left corner
        cen = np.c_[ny / 2 + flip * xy[order, 1] / pix, nx / 2 + xy[order, 0] / pix]
        res = t3.solve_from_centroids(cen, (ny, nx), fov_estimate=plate["fov_deg"], fov_max_error=plate["fov_deg"] * 0.1,
                                      distortion=(-0.05, 0.05), solve_timeout=2000)
        if res.get("RA") is not None:
            return res["RA"], res["Dec"], flip, time.perf_counter() - t0
    return None, None, None, time.perf_counter() - t0


def run_astroalign(plate):
    import astroalign

    xy = np.asarray(plate["xy_mm"])
    order = np.argsort(-np.asarray(plate["flux"]))
    # astroalign's tolerances are in the units it is given (2 units): pixels for a small camera's frame
    unit = plate.get("pixel_mm", 1.0)
    src = xy[order][:60] / unit
    dst = np.asarray(plate["cat_xy_mm"])[:60] / unit
    t0 = time.perf_counter()
    for flip in (1, -1):
        try:
            tf, _ = astroalign.find_transform(src * [1, flip], dst, max_control_points=60)
        except Exception:
            continue
        return tf, flip, time.perf_counter() - t0
    return None, None, time.perf_counter() - t0


def main(argv):
    plates_json, hip_main, results_json = (Path(a) for a in argv[1:4])
    data = json.loads(plates_json.read_text())
    out = results_json.parent
    results = {}
    try:
        fov_range = data.get("fov_range_deg", (10.0, 50.0))
        t3, built, mb = tetra3_db(hip_main, out, fov_range)
        print(f"tetra3 database (cedar-solve) for {fov_range[0]:g}-{fov_range[1]:g} deg fields: "
              f"{'built in %.1f s, ' % built if built else 'cached, '}{mb:.1f} MB")
        r = {"ok": [], "wrong": [], "seconds": [], "null_accepted": []}
        for p in data["plates"]:
            ra, dec, flip, sec = run_tetra3(t3, p)
            good = ra is not None and sep_deg(ra, dec, p["ra_deg"], p["dec_deg"]) < 0.5
            r["ok"].append(bool(good))
            r["wrong"].append(bool(ra is not None and not good))
            r["seconds"].append(sec)
        for p in data["nulls"]:
            ra, _, _, _ = run_tetra3(t3, p)
            r["null_accepted"].append(ra is not None)
        r["build_seconds"], r["size_mb"] = built, mb
        results["tetra3"] = r
    except Exception as exc:  # a peer that cannot run is reported, not fatal
        results["tetra3"] = {"error": f"{type(exc).__name__}: {exc}"}
    try:
        r = {"ok": [], "wrong": [], "seconds": [], "null_accepted": []}
        for p in data["plates"]:
            tf, flip, sec = run_astroalign(p)
            good = False
            if tf is not None:
                centre = tf(np.array([[0.0, 0.0]]))[0] * p.get("pixel_mm", 1.0)
                good = bool(np.hypot(*centre) < 0.01 * p["plate_mm"])
            r["ok"].append(good)
            r["wrong"].append(bool(tf is not None and not good))
            r["seconds"].append(sec)
        for p in data["nulls"]:
            tf, _, _ = run_astroalign(p)
            r["null_accepted"].append(tf is not None)
        results["astroalign"] = r
    except Exception as exc:
        results["astroalign"] = {"error": f"{type(exc).__name__}: {exc}"}
    results_json.write_text(json.dumps(results))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
