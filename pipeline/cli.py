"""The command line of the astrometric plate reduction: detect, reduce, pool a series, measure targets, and more.

One pattern for a command: each stage module has ``add_parser(subparsers)``,
registering its sub-command with ``set_defaults(func=run)``, and
``run(args) -> int`` (the exit code). One rule from error to exit code, here:

====================  =====  ==========================================
outcome               exit   what is printed
====================  =====  ==========================================
success               0      (the command's own output)
a check failed        1      the command says which (e.g. ``truth``, a bad plate of several)
PipelineError         2      its one line on stderr (names the file and the problem)
anything else         3      ``internal error: <Type>: <message>``; ``--debug`` adds the traceback
Ctrl-C                130    ``interrupted``
====================  =====  ==========================================

No command ever ends in a traceback unless ``--debug`` asks for one. A missing input file or folder is a
user error (2), named before any work starts. ``-v`` / ``-q`` (before or after the command) set the
level of the ``pipeline`` loggers for every command: ``-q`` warnings only and no progress bars, the
default the stages' progress lines, ``-v`` their details and timings.
"""
from __future__ import annotations

import argparse
import importlib
import os
import re
import sys
import threading
import traceback
import warnings

from pipeline.errors import PipelineError

#: Each command's module (its ``add_parser`` registers the command of that name), in the order of the help.
MODULE_OF = {"detect": "pipeline.detect.command", "reduce": "pipeline.reduce", "series": "pipeline.series",
             "design": "pipeline.design.run", "catalog": "pipeline.catalog", "simulate": "pipeline.simulate",
             "truth": "pipeline.truth", "measure": "pipeline.measure", "wcs": "pipeline.wcs",
             "batch": "pipeline.batch", "db": "pipeline.db.cli", "export": "pipeline.export",
             "motions": "pipeline.motions"}
COMMANDS = tuple(MODULE_OF.values())
GLOBAL_FLAGS = ("--debug", "-v", "--verbose", "-q", "--quiet")   # the top level's options, none with a value

EXIT_FAILED, EXIT_USER, EXIT_INTERNAL, EXIT_INTERRUPT = 1, 2, 3, 130


#: What a command does, for the commands whose module gives no description of its own.
DESCRIPTIONS = {
    "reduce": "Reduce plates one by one: read the scan or star list, detect the stars of a scan, identify them "
              "in the catalogue, adjust orientation, camera constant, principal point and distortion, and write "
              "one reduction folder per plate (solution.json, stars.ecsv, report.html, plate.wcs).",
    "series": "Pool the reductions of one camera's plates: the series' distortion degree, the pooled distortion "
              "with its covariance, the homogeneity of the plates, trends with date and temperature, the "
              "joint adjustment, and a distortion.yaml that later reductions hold fixed.",
    "truth": "Compare reductions of simulated plates with their truth (the simulator's truth/ folder): "
             "orientation, c, principal point and distortion in units of their errors; exit 1 when a check fails.",
    "detect": "Detect and measure the star images on a scanned plate (FITS, .fits.fz, or TIFF with a YAML "
              "sidecar) and write them as a star table (ECSV) that reduce reads as it reads a star list.",
    "batch": "Reduce many plates as tasks of a Dask cluster (a local one, or an existing scheduler), only those "
             "whose inputs changed since their last reduction.",
}
#: The positional arguments that name an existing input file or folder, by command.
INPUTS = {"detect": ("plate",), "reduce": ("plates",), "series": ("dir",), "design": ("config",),
          "truth": ("dir",), "measure": ("reduction", "targets"), "wcs": ("reduction",), "batch": ("plates",),
          "export": ("table",)}


def plain(text):
    """Help text without reStructuredText markup (``code`` and `name`)."""
    return None if text is None else re.sub(r"`{1,2}([^`]+)`{1,2}", r"\1", text)


def _add_verbosity(p, suppress: bool) -> None:
    """-v / -q on a parser (each unless it has its own); on a command's parser they default to SUPPRESS so
    that the top level's stay."""
    have = p._option_string_actions
    if "-v" not in have and "--verbose" not in have:
        p.add_argument("-v", "--verbose", action="count", help="more detail: each stage's timings",
                       default=argparse.SUPPRESS if suppress else 0)
    if "-q" not in have and "--quiet" not in have:
        p.add_argument("-q", "--quiet", action="store_true", help="warnings and errors only, no progress bars",
                       default=argparse.SUPPRESS if suppress else False)


def _tidy(p: argparse.ArgumentParser, command: str | None, help_text: str | None = None) -> None:
    """Every parser of a command: a description (else its help line), help texts in plain words, the
    verbosity options."""
    if not p.description:
        p.description = DESCRIPTIONS.get(command) or (help_text[:1].upper() + help_text[1:] + "."
                                                      if help_text else None)
    p.description = plain(p.description)
    p.epilog = plain(p.epilog)
    for action in p._actions:
        action.help = plain(action.help)
        if isinstance(action, argparse._SubParsersAction):
            for choice in action._choices_actions:
                choice.help = plain(choice.help)
            helps = {c.dest: c.help for c in action._choices_actions}
            for name, sp in action.choices.items():
                _tidy(sp, name if command is None else None, helps.get(name))
    if command is not None:
        _add_verbosity(p, suppress=True)


def command_of(argv) -> str | None:
    """The command ``argv`` names (its first word after the top level's flags), or None (help, a typo)."""
    for word in argv:
        if word not in GLOBAL_FLAGS:
            return word if word in MODULE_OF else None
    return None


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The command line; with ``command`` only that command's parser, so that only its module is imported (a
    fresh ``reduce`` of a star list need not import the detector, the simulator, the design, ...)."""
    from pipeline import __version__

    parser = argparse.ArgumentParser(prog="python -m pipeline", description=plain(__doc__.split("\n\n")[0]))
    parser.add_argument("--version", action="version", version=f"pipeline {__version__}")
    parser.add_argument("--debug", action="store_true", help="print tracebacks of internal errors")
    _add_verbosity(parser, suppress=False)
    sub = parser.add_subparsers(dest="command", required=True)
    for name in COMMANDS if command is None else (MODULE_OF[command],):
        importlib.import_module(name).add_parser(sub)
    _tidy(parser, None)
    return parser


def check_inputs(args) -> None:
    """A missing input names itself before any work (exit 2), for every command alike."""
    for dest in INPUTS.get(getattr(args, "command", None), ()):
        value = getattr(args, dest, None)
        for path in value if isinstance(value, list) else [value]:
            # lexists: a link that leads nowhere is there; the stage says what is wrong with it
            if path is not None and not os.path.lexists(path):
                raise PipelineError(f"{path}: no such file or folder")


def internal_error_line(exc: BaseException) -> str:
    return f"internal error: {type(exc).__name__}: {exc}"


def _one_line_warning(message, category, filename, lineno, line=None):
    return f"warning: {message}\n"


def main(argv=None) -> int:
    from_command_line = argv is None and threading.current_thread() is threading.main_thread()
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    if not debug:
        warnings.formatwarning = _one_line_warning  # a user reads the message, not our source line
    try:
        parser = build_parser(command_of(argv))
        args = parser.parse_args(argv)
        if not hasattr(args, "debug"):
            args.debug = debug
        from pipeline import progress
        progress.setup_logging(verbose=getattr(args, "verbose", 0) or 0, quiet=bool(getattr(args, "quiet", False)))
        check_inputs(args)
        return int(args.func(args) or 0)
    except PipelineError as exc:
        print(str(exc), file=sys.stderr)
        if debug:
            traceback.print_exc()
        return EXIT_USER
    except KeyboardInterrupt:  # one line; every output is written whole or not at all (pipeline/files.py)
        return _interrupted(from_command_line, debug)
    except SystemExit as exc:  # argparse: --help (0) and usage errors (2)
        return exc.code if isinstance(exc.code, int) else EXIT_USER
    except Exception as exc:  # the catch-all: never a traceback unless asked for
        import pipeline
        if pipeline.SIGINTS_IN_MAIN:    # a Ctrl-C lost in an import, whose half-made module failed next
            return _interrupted(from_command_line, debug)
        print(internal_error_line(exc), file=sys.stderr)
        if debug:
            traceback.print_exc()
        return EXIT_INTERNAL


def _interrupted(from_command_line: bool, debug: bool) -> int:
    """Ctrl-C: the one line, exit 130."""
    if from_command_line:   # a second Ctrl-C (a terminal's, or the cluster's processes') must not cut it short
        import signal
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    print("interrupted", file=sys.stderr)
    if debug:
        traceback.print_exc()
    return EXIT_INTERRUPT


if __name__ == "__main__":
    sys.exit(main())
