"""Plate in, star table out: ``python -m pipeline detect PLATE --out STARS.ecsv``.

I/O is kept thin: the plate is read by :func:`pipeline.io.read_plate` (FITS
scans memory-mapped by :func:`pipeline.io.open_fits_memmap`); everything else
is :func:`pipeline.detect.detect_stars` on the array.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from pipeline.errors import PipelineError, PlateError


def _pixsize_from_keys(keys, source):
    """PIXSIZE1/2 in um, or SCANRES1/2 in dpi converted, from a case-insensitive mapping."""
    k = {str(a).upper(): b for a, b in keys.items()}
    if "PIXSIZE1" in k:
        p1 = float(k["PIXSIZE1"])
        return p1, float(k.get("PIXSIZE2", p1))
    if "SCANRES1" in k:
        d1 = float(k["SCANRES1"])
        d2 = float(k.get("SCANRES2", d1))
        return 25400.0 / d1, 25400.0 / d2
    raise PlateError(source, "no pixel size: neither PIXSIZE1/2 (um) nor SCANRES1/2 (dpi) is given")


def read_scan(path):
    """The image and pixel size of a scanned plate.

    The plate is read by :func:`pipeline.io.read_plate` (FITS, or TIFF with
    its YAML sidecar).

    Returns
    -------
    image : ndarray, shape (NAXIS2, NAXIS1)
    pixsize_um : (float, float)
    meta : dict
        Plate keywords as found (may be empty).
    """
    path = Path(path)
    if not path.exists():
        raise PlateError(path, "no such file")
    from pipeline.io import read_plate

    plate = read_plate(path)
    image = getattr(plate, "image", None)
    if image is None:
        raise PlateError(path, "not a scanned image (a star list needs no detection)")
    meta = getattr(plate, "meta", None)
    keys = dict(meta) if isinstance(meta, dict) else (dict(vars(meta)) if meta is not None else {})
    px = keys.get("pixsize_um")
    if px is None:
        px = _pixsize_from_keys(keys, path)
    px = tuple(float(v) for v in np.broadcast_to(np.asarray(px, dtype=float), (2,)))
    if "plate" in keys:
        keys["PLATENUM"] = keys["plate"]
    return image, px, keys


def detect_plate(plate_image_path, **kwargs):
    """Detect the stars of a scanned plate file (see :func:`detect_stars` for ``kwargs``).

    FITS scans are memory-mapped (:func:`pipeline.io.open_fits_memmap`)
    and read tile by tile, so peak memory stays a few tiles whatever the scan
    size; TIFF scans go through :func:`read_scan`. ``pixsize_um`` defaults
    to the plate's own keywords.
    """
    from pipeline.detect.core import detect_stars

    path = Path(plate_image_path)
    if path.suffix.lower() in (".fits", ".fit", ".fts") and path.exists():
        # Memory-mapped, scaled tile by tile: the scan is never copied whole.
        from pipeline.io import open_fits_memmap

        image, keys = open_fits_memmap(path)
        px = None
        if "pixsize_um" not in kwargs:
            try:
                px = _pixsize_from_keys(keys, path)
            except PlateError:
                # Keywords may live elsewhere (a sidecar): ask the I/O stage.
                _, px, keys = read_scan(path)
    else:
        image, px, keys = read_scan(path)
    if px is not None:
        kwargs.setdefault("pixsize_um", px)
    from pipeline.guards import check_scan_values
    check_scan_values(image, path)
    tab = detect_stars(image, **kwargs)
    tab.meta["plate"] = str(keys.get("PLATENUM", keys.get("platenum", Path(plate_image_path).stem)))
    if keys.get("TELESCOP") or keys.get("telescop"):
        tab.meta["telescop"] = str(keys.get("TELESCOP") or keys.get("telescop"))
    tab.meta["source"] = str(plate_image_path)
    return tab


def write_table_atomic(table, out_path):
    """Write an ECSV table so that a reader never sees a partial file."""
    from pipeline.files import write_file

    return write_file(out_path, lambda tmp: table.write(tmp, format="ascii.ecsv", overwrite=True))


def add_detect_parser(subparsers):
    """Register ``detect PLATE --out STARS.ecsv`` on an argparse subparsers object."""
    p = subparsers.add_parser("detect", help="detect and measure star images on a scanned plate")
    p.add_argument("plate", help="scanned plate (FITS, or TIFF with a YAML sidecar)")
    p.add_argument("--out", required=True, help="output star table (ECSV)")
    p.add_argument("--polarity", choices=("auto", "negative", "positive"), default=None,
                   help="stars dark on bright (negative) or bright on dark (positive); "
                        "default: the camera's setting, else auto")
    p.add_argument("--camera", default=None, help="camera config (name or path), for its polarity")
    p.add_argument("--scale", choices=("auto", "linear", "density"), default="auto",
                   help="measure on the counts or on density -log10(counts) (default: density for negatives)")
    p.add_argument("--threshold", type=float, default=5.0, help="detection threshold, filtered-noise sigma")
    p.add_argument("--fwhm", type=float, default=None, help="stellar FWHM in pixels (default: measured)")
    p.add_argument("--saturation", type=float, default=None, help="clip level, image units (default: from data)")
    p.add_argument("--pixsize", type=float, nargs="+", default=None, metavar="UM",
                   help="pixel size in um (one or two values), overriding the plate keywords")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(func=cmd_detect)
    return p


def cmd_detect(args):
    """Run ``detect`` from parsed arguments; returns the exit code."""
    try:
        polarity = args.polarity
        if polarity is None and getattr(args, "camera", None):
            from pipeline.config import load_camera
            polarity = load_camera(args.camera).polarity
        kwargs = dict(polarity=polarity or "auto", scale=args.scale, threshold_sigma=args.threshold,
                      fwhm_px=args.fwhm, saturation=args.saturation, verbose=not args.quiet)
        if not args.quiet:
            from pipeline.progress import callback
            kwargs["progress"] = callback("detect: tiles", "tile")  # tqdm, quiet off a terminal
        if args.pixsize:
            kwargs["pixsize_um"] = tuple(args.pixsize) if len(args.pixsize) == 2 else args.pixsize[0]
        from pipeline.paths import check_outputs
        from pipeline.provenance import input_files
        check_outputs([args.out], input_files(args.plate))  # before the work: never onto the scan or its sidecar
        tab = detect_plate(args.plate, **kwargs)
        write_table_atomic(tab, args.out)
    except PipelineError:
        raise  # cli.main: one line, exit 2
    if not args.quiet:
        conf = tab.meta.get("polarity_confidence")
        how = f"polarity {tab.meta.get('polarity')}" + (f", confidence {conf:.2f}" if conf is not None else "")
        print(f"detect: {len(tab)} sources ({how}) -> {args.out}", file=sys.stderr)
    return 0


add_parser, run = add_detect_parser, cmd_detect  # the command pattern of pipeline/cli.py
