"""Astrometric reduction of sky plates (docs/architecture.md maps the modules).

Stages: ``io`` (plates in), ``detect`` (star images on a scan), ``trails``
(fixed cameras' dashes and trails), ``identify`` and ``blind``, ``places``
(observed places), ``model``, ``adjust``, ``degree_selection`` and
``errormodel`` (the adjustment), ``reduce`` (one plate, its folder),
``series`` with ``joint`` and ``scanner`` (a series of plates), ``directions``
and ``measure`` (targets), ``wcs``, ``design`` (pre-analysis), ``report``,
``db`` (results database), ``batch`` (Dask), ``simulate`` and ``truth``;
``paths``, ``files`` and ``schema`` are where results live, how they are
written and how inputs are checked; ``cli`` the command line.
"""
import os as _os
import signal as _signal
import sys as _sys


SIGINTS_IN_MAIN = []    # Ctrl-Cs raised as KeyboardInterrupt inside ``cli.main``


def _interrupted_at_start(signum, frame):
    """Ctrl-C of ``python -m pipeline``: KeyboardInterrupt inside ``cli.main`` (its one line, exit 130);
    before main runs (the imports take seconds) or after it returned, the same line and exit at once.

    Raised in the middle of an import, the KeyboardInterrupt can be lost and leave a module half made,
    whose next import fails instead (``cannot import name 'AuthenticationError' from partially initialized
    module 'multiprocessing'``, 0.2 s into a batch): ``cli.main`` reads :data:`SIGINTS_IN_MAIN` to tell."""
    while frame is not None:
        if frame.f_code.co_name == "main" and frame.f_code.co_filename.endswith(_os.path.join("pipeline", "cli.py")):
            SIGINTS_IN_MAIN.append(signum)
            raise KeyboardInterrupt
        frame = frame.f_back
    _signal.signal(_signal.SIGINT, _signal.SIG_IGN)   # a second Ctrl-C must not cut the line short
    _sys.stderr.write("interrupted\n")
    _sys.stderr.flush()
    _os._exit(130)


# while runpy looks for ``pipeline.__main__`` argv[0] is "-m": the command line, not a library import
if _sys.argv[:1] == ["-m"] and _signal.getsignal(_signal.SIGINT) is _signal.default_int_handler:
    _signal.signal(_signal.SIGINT, _interrupted_at_start)

# The linear algebra here is many small dense systems: BLAS threads only wait for each other (and for the
# other plate that make -j2 reduces beside this one). Set before numpy loads; a caller's choice wins.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")


def _offline(iers):
    """Nothing is fetched at run time: the tables of astropy-iers-data serve."""
    iers.conf.auto_download = False
    iers.conf.auto_max_age = None
    iers.conf.iers_degraded_accuracy = "warn"


class _OfflineIers:
    """Applies :func:`_offline` to ``astropy.utils.iers`` as its import ends, whoever imports it.

    Not imported here: astropy with its IERS module is half a second, and a
    command that needs neither (``batch``'s driver before it starts its workers'
    fork server, ``--help``) should not wait for it. Every use of the tables
    goes through that module, and its settings are read when a table is
    fetched, never at import: set as the import ends, they hold for all of them.
    """

    NAME = "astropy.utils.iers"

    def find_spec(self, name, path=None, target=None):
        if name != self.NAME:
            return None
        import importlib.util

        _sys.meta_path.remove(self)          # once, and not asked again for the search below
        spec = importlib.util.find_spec(name)
        if spec is None or spec.loader is None:
            return None
        run = spec.loader.exec_module

        def exec_module(module):
            run(module)
            _offline(module)
        spec.loader.exec_module = exec_module
        return spec


if _OfflineIers.NAME in _sys.modules:
    _offline(_sys.modules[_OfflineIers.NAME])
else:
    _sys.meta_path.insert(0, _OfflineIers())

__version__ = "0.1.0"
