"""The command line: ``python -m pipeline detect|reduce|series|design|catalog|simulate ...`` (plate-io.md)."""
from __future__ import annotations

import argparse
import sys
import traceback
from pathlib import Path

from pipeline.errors import PipelineError


def _cmd_reduce(args) -> int:
    from pipeline import wcs
    from pipeline.reduce import reduce_plate, write_reduction

    failed = 0
    for plate in args.plates:
        try:
            red = reduce_plate(plate, camera=args.camera, degree=args.degree, distortion=args.distortion,
                               catalog_path=args.catalog, **wcs.reduce_options(args))
            folder = write_reduction(red, args.out)
            if getattr(args, "db", None) is not None:  # results database (pipeline/db)
                from pipeline.db import ingest_reduction, resolve_url
                ingest_reduction(resolve_url(args.db, default_dir=args.out), folder)
            s = red.solution
            top = " (max_degree reached)" if s["distortion"].get("selection", {}).get("max_degree_reached") else ""
            print(f"{folder}: {s['n_used']} stars, rms {s['rms_um']:.2f} um, degree {s['distortion']['degree']}{top}, "
                  f"c = {s['camera_constant_mm']['value']:.4f} +- {s['camera_constant_mm']['std']:.4f} mm")
        except PipelineError as exc:
            failed += 1
            msg = str(exc)
            print(msg if msg.startswith(str(plate)) else f"{plate}: {msg}", file=sys.stderr)
        except Exception as exc:  # one bad plate never stops the batch
            failed += 1
            print(f"{plate}: internal error: {type(exc).__name__}: {exc}", file=sys.stderr)
            if args.debug:
                traceback.print_exc()
    return 1 if failed else 0


def _cmd_series(args) -> int:
    from pipeline.series import cmd_series

    return cmd_series(args)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m pipeline", description=__doc__)
    parser.add_argument("--debug", action="store_true", help="print tracebacks of internal errors")
    sub = parser.add_subparsers(dest="command", required=True)

    from pipeline.detect import add_detect_parser
    add_detect_parser(sub)

    r = sub.add_parser("reduce", help="reduce plates: identification, orientation, distortion")
    r.add_argument("plates", nargs="+", metavar="PLATE", help="FITS/TIFF scans or CSV/ECSV star lists")
    r.add_argument("--camera", help="camera config (name in configs/cameras/ or path); default: TELESCOP")
    r.add_argument("--degree", type=int, help="fix the odd distortion degree instead of selecting it")
    r.add_argument("--distortion", help="distortion.yaml of a series: applied as a fixed correction")
    r.add_argument("--catalog", help="catalogue .npz (default catalogs/data/hip2.npz)")
    r.add_argument("--out", required=True, help="output folder: one sub-folder per plate")
    from pipeline.wcs import add_reduce_options
    add_reduce_options(r)
    from pipeline.batch import add_db_option
    add_db_option(r)
    r.set_defaults(func=_cmd_reduce)

    s = sub.add_parser("series", help="pool the plates of a series into the systematic distortion")
    s.add_argument("dir", help="folder of reductions (<plate>/solution.json)")
    s.add_argument("--camera", help="pool only this camera's plates")
    s.add_argument("--degree", type=int, help="common degree (default: Palman's rule on the joint adjustment)")
    s.add_argument("--joint", action="store_true",
                   help="also adjust the series jointly (common distortion; reads each plate's stars.ecsv)")
    s.add_argument("--compare", metavar="DIR_FIXED",
                   help="reductions of the same plates made with reduce --distortion: tabulate the gain")
    s.add_argument("--out", required=True, help="output folder of the series")
    add_db_option(s)  # bare --db: DIR/results.sqlite of the reductions
    s.set_defaults(func=_cmd_series)

    from pipeline.design import add_design_parser
    add_design_parser(sub)
    from pipeline.catalog import add_catalog_parser
    add_catalog_parser(sub)
    from pipeline.simulate import add_simulate_parser
    add_simulate_parser(sub)
    from pipeline.truth import add_truth_parser
    add_truth_parser(sub)
    from pipeline import measure
    measure.add_parser(sub)
    from pipeline import wcs
    wcs.add_parser(sub)
    from pipeline import batch
    batch.add_parser(sub)
    from pipeline.db import cli as db_cli
    db_cli.add_parser(sub)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not hasattr(args, "debug"):
        args.debug = False
    try:
        return int(args.func(args) or 0)
    except PipelineError as exc:
        print(str(exc), file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
