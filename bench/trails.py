"""Benchmark: a fixed-camera scan's dashes detected, grouped, assigned and reduced, against the same
scan's point-image detection (pipeline.detect), time and peak memory of each in its own process.

    python bench/trails.py                  # the BC-4-like demo camera, 25 openings: ~2,000 trails
    python bench/trails.py --mag-limit 9.0  # fewer trails (faster)
    python bench/trails.py --catalog-mag 9  # the catalogue a magnitude shallower than the plate: the
                                            # fainter trails unidentified, their openings the geometry's

The scan is simulated once (pipeline.simulate, kind ``trail_scan``) into
``bench/out/trails/`` and reused. Each measurement runs in a fresh process on
the FITS file, so its peak resident memory (``ru_maxrss``) is its own:

* ``trails``: ``pipeline.trails.scan_dashes`` (detection of the dashes, the
  trails, the opening of each dash), timed alone, and then the whole reduction
  (``reduce_plate``, timed alone: it reads and scans the plate itself, then
  identification on the trails, adjustment with every image at its own epoch,
  every dash placed by the adjusted plate, adjustment again);
* ``point detection``: ``pipeline.detect.detect_stars`` on the same scan
  (what a point-image plate costs to detect; it does not know dashes).

It prints the counts (dashes detected, assigned, left out; trails) of the
geometric assignment alone and of the reduction's final one, the check of
every assigned dash against the truth (right: a true dash of that opening
within 0.1 mm), and the ratios.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import resource
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
OUT = ROOT / "bench" / "out" / "trails"


def series(mag_limit: float) -> dict:
    import yaml

    cam = yaml.safe_load((ROOT / "configs" / "cameras" / "bc4-demo.yaml").read_text())
    cam.update(name="bc4-bench", mag_limit=float(mag_limit))
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "bc4-bench.yaml").write_text(yaml.safe_dump(cam))
    return {
        "name": "bench-trails", "seed": 2025, "camera": str(OUT / "bc4-bench.yaml"),
        "site": {"name": "Zimmerwald", "lat_deg": 46.8772, "lon_deg": 7.4652, "elevation_m": 951.3},
        "epochs": {"start": "1976-01-01", "end": "1976-12-31", "local_hours": [21.0, 26.0]},
        "distortion": {"A": [1.0e-2, -2.0e-5, 2.0e-8], "plate_std": [0.0, 0.0, 0.0]},
        # dashes ~4 px long (25 um pixels, c = 304.5 mm: 17"/px), 25 openings 30 s apart (a bright star's
        # dashes stay apart), one skipped
        "trails": {"n_openings": 26, "period_s": 30.0, "open_s": 4.5, "skip": [8]},
        "image": {"pixel_size_um": 25.0, "dust": 12, "hairs": 0},
        "plates": [{"name": "bench-trails", "kind": "trail_scan", "az_deg": 180.0, "alt_deg": 48.0}],
    }


def _run_trails(path, q, camera):
    t0 = time.perf_counter()
    from pipeline.io import read_plate
    from pipeline.reduce import reduce_plate, resolve_camera
    from pipeline.trails import scan_dashes

    plate = read_plate(path)
    cam = resolve_camera(plate.meta, camera)
    t = scan_dashes(plate, cam)
    t_detect = time.perf_counter() - t0
    t1 = time.perf_counter()
    red = reduce_plate(path, camera=camera)   # the whole reduction: it reads and scans the plate again
    st = red.solution["trails"]
    fin = red.stars
    q.put({"seconds_dashes_assigned": t_detect, "seconds_reduce": time.perf_counter() - t1,
           "rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
           "n_dashes": len(t),
           "status": {str(k): int(v) for k, v in zip(*np.unique(t["assignment"], return_counts=True))},
           "x": np.asarray(t["x_mm"]).tolist(), "y": np.asarray(t["y_mm"]).tolist(),
           "opening": np.asarray(t["opening"]).tolist(), "final_opening": np.asarray(fin["opening"]).tolist(),
           "final_status": {str(k): int(v) for k, v in zip(*np.unique(fin["assignment"], return_counts=True))},
           "opening_check": st.get("opening_check"),
           "opening_by": np.asarray(fin["opening_by"]).tolist() if "opening_by" in fin.colnames else None,
           "n_trails": st["n_trails"], "n_used": red.solution["n_used"],
           "rms_um": red.solution["rms_um"], "degree": red.solution["distortion"]["degree"]})


def _run_points(path, q, camera=None):
    t0 = time.perf_counter()
    from pipeline.detect import detect_stars
    from pipeline.io import read_plate

    plate = read_plate(path)
    t = detect_stars(plate.image, pixsize_um=plate.meta.pixsize_um, polarity="negative")
    q.put({"seconds": time.perf_counter() - t0, "rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
           "n": len(t)})


def _guarded(fn, path, q, camera):
    try:
        fn(path, q, camera)
    except Exception as exc:  # reported by the parent, which would otherwise wait for ever
        q.put({"error": f"{type(exc).__name__}: {exc}"})


def _in_process(fn, path, camera=None):
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_guarded, args=(fn, str(path), q, camera))
    p.start()
    out = q.get()
    p.join()
    if "error" in out:
        raise SystemExit(f"bench/trails.py: {out['error']}")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mag-limit", type=float, default=10.0, help="faintest stars of the bench camera")
    ap.add_argument("--no-points", action="store_true", help="skip the point-image detection")
    ap.add_argument("--catalog-mag", type=float, default=None,
                    help="reduce with the catalogue to this magnitude (default: the plate's --mag-limit)")
    args = ap.parse_args(argv)
    from astropy.table import Table
    from scipy.spatial import cKDTree

    from pipeline.simulate import simulate_series

    tag = f"m{args.mag_limit:g}"
    path = OUT / "plates" / "bench-trails.fits"
    stamp = OUT / f".simulated-{tag}"
    if not stamp.is_file() or not path.is_file():
        for old in OUT.glob(".simulated-*"):
            old.unlink()
        t0 = time.perf_counter()
        simulate_series(series(args.mag_limit), OUT)
        stamp.touch()
        print(f"simulated {path} in {time.perf_counter() - t0:.0f} s")
    truth = Table.read(OUT / "truth" / "bench-trails_stars.ecsv")
    tj = json.loads((OUT / "truth" / "bench-trails.json").read_text())
    print(f"scan {tj['image_shape'][1]} x {tj['image_shape'][0]} px, {tj['n_trails']} trails, {len(truth)} dashes "
          f"on the plate (25 openings, one skipped)")

    camera = str(OUT / "bc4-bench.yaml")
    if args.catalog_mag is not None:
        import yaml
        cam = yaml.safe_load(Path(camera).read_text())
        cam["mag_limit"] = float(args.catalog_mag)
        camera = str(OUT / f"bc4-bench-cat{args.catalog_mag:g}.yaml")
        Path(camera).write_text(yaml.safe_dump(cam))
        print(f"reduced with the catalogue to magnitude {args.catalog_mag:g} (the plate's stars to {args.mag_limit:g})")
    r = _in_process(_run_trails, path, camera)
    # an assigned dash is right when a true dash of that opening lies within 0.1 mm (a blend of two stars'
    # dashes of one opening sits between them) and wrong otherwise
    true_open = np.asarray(truth["opening"])
    near = cKDTree(np.c_[truth["x_true_mm"], truth["y_true_mm"]]).query_ball_point(np.c_[r["x"], r["y"]], 0.1)
    for label, key in (("geometry alone (trails)", "opening"), ("with the adjusted plate", "final_opening")):
        op = np.asarray(r[key])
        asg = op >= 0
        right = np.array([o >= 0 and bool(np.any(true_open[q] == o)) for o, q in zip(op, near)])
        print(f"{label}: {r['n_dashes']} dashes detected, {asg.sum()} assigned ({right.sum()} with the right "
              f"opening, {(asg & ~right).sum()} wrong), {(~asg).sum()} left out")
        if key == "final_opening" and r.get("opening_by"):
            geo = asg & (np.asarray(r["opening_by"]) == "trail")
            print(f"        of them by the geometry alone (no catalogue star to check): {geo.sum()}, "
                  f"{(geo & ~right).sum()} wrong")
    print(f"        geometry {r['status']}; final {r['final_status']}; the adjusted plate {r['opening_check']}")
    print(f"        {r['n_trails']} trails identified, {r['n_used']} images used, rms {r['rms_um']:.2f} um, "
          f"degree {r['degree']}")
    print(f"        dashes+trails+openings {r['seconds_dashes_assigned']:.1f} s; the whole reduction of the "
          f"scan (reduce_plate, its own detection included) {r['seconds_reduce']:.1f} s; peak RSS "
          f"{r['rss_mb']:.0f} MB")
    if not args.no_points:
        p = _in_process(_run_points, path)
        print(f"point detection: {p['n']} images in {p['seconds']:.1f} s, peak RSS {p['rss_mb']:.0f} MB")
        print(f"ratio trails (detect+assign) / point detection: time "
              f"{r['seconds_dashes_assigned'] / p['seconds']:.2f}, "
              f"memory {r['rss_mb'] / p['rss_mb']:.2f}; the whole reduction: time "
              f"{r['seconds_reduce'] / p['seconds']:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
