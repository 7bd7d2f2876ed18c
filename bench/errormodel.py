"""Benchmark: the centroid error model on simulated small-camera frames (docs/errormodel.md).

    .venv/bin/python bench/errormodel.py [--frames 5] [--apply 3] [--out /tmp/errormodel-frames]

Frames of ``configs/cameras/cmos-35mm.yaml`` (``pipeline.simulate.smallcam``: depth 8.5 mag, Moffat FWHM
1.2-1.8 px, beta 2.5-4, coma 0.2 at the corner, image motion 0.06 px = 0.414 um, sky 30 e-, read noise 3 e-)
are written as FITS and reduced blind by ``pipeline.reduce.reduce_plate`` with no ``mag_limit``. Printed per
frame: the formal and modelled variance factors, the estimated floor and k with their standard errors, the
pixel-phase amplitude; then the model pooled over the frames (``errormodel.pool``) and applied unchanged to
``--apply`` further frames, where the global test tests it.
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import pipeline  # noqa: E402,F401
import numpy as np  # noqa: E402

from pipeline import errormodel  # noqa: E402
from pipeline.config import load_camera  # noqa: E402
from pipeline.reduce import reduce_plate  # noqa: E402
from pipeline.simulate import smallcam  # noqa: E402

JITTER_PX = 0.06


def frame(out: Path, cam, seed: int) -> Path:
    rng = np.random.default_rng(seed)
    fr = {"depth_mag": 8.5, "fwhm_px": float(rng.uniform(1.2, 1.8)), "beta": float(rng.uniform(2.5, 4)),
          "coma_corner": 0.2, "sky_e": 30.0, "read_e": 3.0, "jitter_px": JITTER_PX}
    t = smallcam.draw_field(rng, cam, depth_mag=fr["depth_mag"], parity=1, A=[float(rng.normal(0, 200))])
    counts, _ = smallcam.render_frame(t["x_mm"], t["y_mm"], t["mag"], cam.plate_size_mm, rng, **fr)
    path = out / f"frame{seed}.fits"
    smallcam.write_fits(path, counts, t, 6.9, plate=f"frame{seed}")
    return path, fr


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=5)
    ap.add_argument("--apply", type=int, default=3)
    ap.add_argument("--out", default="/tmp/errormodel-frames")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cam = load_camera("cmos-35mm")
    print(f"image motion {JITTER_PX} px = {JITTER_PX * 6.9:.3f} um (the floor to find)")
    blocks = []
    for seed in range(args.frames):
        path, fr = frame(out, cam, seed)
        s = reduce_plate(path).solution
        em = s["error_model"]
        ph = em["pixel_phase"] or {}
        blocks.append(em)
        print(f"frame {seed}: FWHM {fr['fwhm_px']:.2f} px beta {fr['beta']:.1f}, {s['n_used']} stars, degree "
              f"{s['distortion']['degree']}; formal vf {em['formal']['variance_factor']:.2f} "
              f"(p {em['formal']['global_test']['p']:.1e}); floor {em['s_floor_um']:.3f} +- "
              f"{em['s_floor_std_um']:.3f} um, k {em['k']:.2f} +- {em['k_std']:.2f}; pixel phase "
              f"{ph.get('amplitude_px', float('nan')):+.4f} px (t {ph.get('t', float('nan')):+.1f}"
              f"{', removed' if ph.get('corrected') else ''}); modelled vf {em['modelled']['variance_factor']:.2f}")
    pooled = errormodel.pool(blocks)
    print(f"pooled: floor {pooled['s_floor_um']:.3f} +- {pooled['s_floor_std_um']:.3f} um (spread "
          f"{pooled['s_floor_um_spread']:.3f}), k {pooled['k']:.3f} +- {pooled['k_std']:.3f} (spread "
          f"{pooled['k_spread']:.3f})")
    cam2 = dataclasses.replace(cam, error_model={"s_floor_um": pooled["s_floor_um"], "k": pooled["k"]})
    for seed in range(100, 100 + args.apply):
        path, _ = frame(out, cam2, seed)
        s = reduce_plate(path, camera=cam2).solution
        em = s["error_model"]
        print(f"applied to frame {seed}: formal vf {em['formal']['variance_factor']:.2f}, with the model "
              f"{em['modelled']['variance_factor']:.2f}, RMS standardised {em['modelled']['rms_standardised']:.3f}, "
              f"global test p {s['global_test']['p']:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
