"""``batch``: the per-plate reduction of ``reduce`` as tasks of a Dask cluster (plate-io.md, "Archives").

Each plate is one task that calls exactly what ``reduce`` calls
(:func:`pipeline.reduce.reduce_plate`, :func:`pipeline.reduce.write_reduction`),
so the reduction folders are the same plate by plate. The task catches the
plate's error and returns it as a line of text: a bad plate is listed, the
others go on. A plate whose outputs are up to date (:func:`is_stale`: make's
rule, then the checksums of its files and the options run.json recorded) is
not submitted at all; two plates of one name are refused before any work.

Workers write into ``--out`` themselves, so on a real cluster ``--out`` must be
a file system every worker sees (the same path on every node); with ``--db``
each worker also writes its plate's rows into the results database.
"""
from __future__ import annotations

import logging
import os
import signal
import sys
import threading
import time
import traceback
from dataclasses import dataclass
from pathlib import Path

WARM_ENV = "PIPELINE_BATCH_WARM"   # set for the fork server's start only: JSON {"catalog": path, "report": bool}
# In the fork server (its preload imports this module, WARM_ENV set), first of all: SIGINT ignored, which the
# workers forked from it inherit, then let through (the driver blocked it while it started this process: a
# Ctrl-C of that instant stays pending in the driver, which leaves on it, and is discarded here). Never in the
# driver, which imported this module long before; popped, so nothing forked from it sees it.
_WARM = os.environ.pop(WARM_ENV, None)
if _WARM is not None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})

from pipeline.errors import PipelineError  # noqa: E402

DEFAULT_MEMORY_LIMIT = "3GiB"   # per worker: a 7200^2 scan is detected tile by tile well inside it
CONNECT_TIMEOUT_S = 10.0        # to reach an existing scheduler (dask's default waits 30 s, then retries)


# ------------------------------------------------------------------------------------------ staleness
def reduction_inputs(plate, *, camera=None, distortion=None) -> list[Path]:
    """The files a plate's reduction depends on, as make's rule lists them.

    The plate file, its YAML sidecar when present, the camera config (the file
    ``--camera`` names; without it every config in ``configs/cameras/``, since
    which one TELESCOP picks is only known after reading the plate) and the
    ``--distortion`` file.
    """
    from pipeline.config import CAMERA_DIR
    from pipeline.plate_names import plate_stem

    plate = Path(plate)
    files = [plate]
    side = plate.with_name(plate_stem(plate) + ".yaml")
    if side.is_file():
        files.append(side)
    if camera is not None:
        path = Path(camera)
        if not path.suffix and not path.exists():
            path = CAMERA_DIR / f"{camera}.yaml"
        files.append(path)
    else:
        files.extend(sorted(CAMERA_DIR.glob("*.yaml")))
    if distortion is not None:
        files.append(Path(distortion))
    return files


def is_stale(plate, out_dir, *, camera=None, distortion=None, options=None) -> bool:
    """True when ``OUT/<stem>/`` does not hold the current result of ``plate`` (and of ``options``).

    make's rule first: a target is remade when a prerequisite
    (:func:`reduction_inputs`) is newer (modification time) than it; a missing or
    unreadable input counts as stale so that the reduction runs and reports the
    problem. Then the one rule of "current" (:func:`pipeline.paths.up_to_date`):
    the checksums of plate and sidecar against the solution's (a file edited
    and given its old time back, or restored from a backup, is caught) and,
    given ``options`` (:func:`pipeline.provenance.reduction_options`), the
    options run.json recorded.
    """
    from pipeline.paths import ReductionDir, up_to_date

    d = ReductionDir.of_plate(out_dir, plate)
    try:
        t_out = d.solution.stat().st_mtime
    except OSError:
        return True
    for f in reduction_inputs(plate, camera=camera, distortion=distortion):
        try:
            if f.stat().st_mtime > t_out:
                return True
        except OSError:  # gone, or a link loop
            return True
    return not up_to_date(out_dir, plate, options)


# ------------------------------------------------------------------------------------------ one task
@dataclass
class PlateResult:
    """What a task returns: small and picklable (never the Reduction itself)."""

    plate: str                   # the plate file as given
    folder: str | None           # OUT/<stem> when reduced
    error: str | None            # one line naming the plate and the problem
    summary: str = ""
    seconds: float = 0.0         # wall time of the task
    cpu_s: float = 0.0           # CPU time of the task in its worker (user + system)


def reduce_one(plate, out_dir, *, camera=None, degree=None, distortion=None, catalog=None, db=None,
               options=None, debug=False, recorded=None, report=True) -> PlateResult:
    """Reduce one plate into ``out_dir`` as ``reduce`` does (and fill the database); never raises.

    ``options``: further keyword arguments of ``reduce_plate`` (the WCS options, :func:`pipeline.cli_options.reduce_options`);
    ``recorded``: the options as run.json records them (:func:`pipeline.provenance.reduction_options`).
    A plate that fails leaves its folder as it was, and the database says what
    the folder holds: its earlier reduction when there is one, else the failure.
    """
    from pipeline.reduce import reduce_plate, write_reduction
    from pipeline.reduce.command import summary_line

    t0, c0 = time.perf_counter(), time.process_time()
    plate = str(plate)
    try:
        red = reduce_plate(plate, camera=camera, degree=degree, distortion=distortion, catalog_path=catalog,
                           **(options or {}))
        folder = write_reduction(red, out_dir, options=recorded, report=report)
        summary = summary_line(folder, red.solution)   # reduce's own line: SUSPECT and its reasons included
        error = None
    except PipelineError as exc:
        folder, summary, msg = None, "", str(exc)
        error = msg if msg.startswith(plate) else f"{plate}: {msg}"
    except Exception as exc:  # one bad plate never stops the batch
        folder, summary = None, ""
        error = f"{plate}: internal error: {type(exc).__name__}: {exc}"
        if debug:
            error += "\n" + traceback.format_exc()
    if db is not None:
        error = record_in_db(db, plate, out_dir, folder, error)
    return PlateResult(plate, str(folder) if folder else None, error, summary,
                       round(time.perf_counter() - t0, 3), round(time.process_time() - c0, 3))


def record_in_db(db, plate, out_dir, folder, error):
    """Put a plate's outcome in the database; returns ``error`` with a database failure appended.

    A reduced plate: its folder. A failed one: the folder's earlier reduction
    when it holds one (the failure left it as it was), else a ``failed`` row
    with the first line of ``error`` as its reason.
    """
    try:
        from pipeline import db as results
        from pipeline.paths import ReductionDir

        kept = ReductionDir.of_plate(out_dir, plate)
        if folder is not None:
            results.ingest_reduction(db, folder)
        elif kept.solution.is_file():
            results.ingest_reduction(db, kept.root)
        else:
            results.record_failure(db, plate, out_dir, error.splitlines()[0])
    except Exception as exc:
        error = (error + "; " if error else "") + f"{plate}: database: {type(exc).__name__}: {exc}"
    return error


# ------------------------------------------------------------------------------------------ the cluster
# One thread per worker and each BLAS single-threaded: the processes give the
# parallelism; two BLAS pools of two threads on two cores would fight each other.
# A scan's detection likewise runs its tiles on one thread (pipeline.detect.core.THREADS_ENV).
WORKER_ENVIRON = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
                  "VECLIB_MAXIMUM_THREADS": "1", "NUMEXPR_NUM_THREADS": "1", "PIPELINE_DETECT_THREADS": "1"}
# imported once in the fork server, so that a worker (and a worker the nanny restarts) starts warm;
# pipeline.batch last: its import there also loads what every worker's first plate would (_warm_fork_server).
# The database writer (SQLAlchemy, 0.2 s of the server's start, before any worker can fork) only with --db.
WORKER_PRELOAD = ["distributed", "pipeline.reduce", "pipeline.batch"]
DB_PRELOAD = "pipeline.db.ingest"
KILLS_TO_FAIL = 2   # a plate whose worker died is tried once more; a plate that kills two workers has failed


def _warm_fork_server(spec: dict):
    """Load, in the fork server, what each worker's first plate would load on its own, once for all.

    The IERS-A table that every ERFA context reads (0.9 CPU s to parse), the
    catalogue (shared copy-on-write by the forked workers) and the modules
    imported on first use: with two workers each paid them on its first
    plate, serial start-up the second worker could not win back.
    """
    from astropy.time import Time

    from pipeline import places
    from pipeline.catalog import is_deep, open_catalog

    places.earth_orientation(Time("2000-01-01", scale="utc"))
    if not is_deep(spec.get("catalog")):
        open_catalog(spec.get("catalog"))
    import astropy.wcs  # noqa: F401  (the WCS fit's)
    import pipeline.emulsion  # noqa: F401  (these four: imported by a reduction where used)
    import pipeline.errormodel  # noqa: F401
    import pipeline.files  # noqa: F401
    import pipeline.report_format  # noqa: F401
    if spec.get("report"):
        import pipeline.report  # noqa: F401  (matplotlib, Jinja2)


def dask_setup(worker):
    """``dask worker --preload pipeline.batch``: a worker one starts oneself (``--scheduler``, a batch
    system's jobs) loads at its start what its first plate would (:func:`_warm_fork_server`: the pipeline's
    modules, the IERS table, the default catalogue), not inside the first batch's wall time. The report's
    modules too: ``batch`` writes report.html unless ``--no-report``. Distributed calls it once per worker."""
    import pipeline.reduce  # noqa: F401
    _warm_fork_server({"catalog": None, "report": True})


def _start_fork_server(catalog=None, report=True, db=False):
    """Start multiprocessing's fork server with SIGINT ignored and the worker environment; idempotent.

    Local workers are forked from it (``distributed.worker.multiprocessing-method:
    forkserver``), so they inherit its SIGINT disposition, ignored: a Ctrl-C
    at the terminal reaches the driver alone, which closes them. The server
    ignores SIGINT itself, first thing (the top of this module); while this
    process starts it, SIGINT is blocked here, not ignored, so that a Ctrl-C
    of that instant waits for the driver's handler instead of being lost
    (multiprocessing starts its resource tracker so). The server imports
    ``WORKER_PRELOAD`` once (with ``db``, the database writer too): every
    worker starts with the pipeline imported (a fresh interpreter costs seconds).
    """
    import multiprocessing
    from multiprocessing import forkserver, resource_tracker

    import json

    os.environ.update(WORKER_ENVIRON)  # read by the BLAS libraries when the server loads them
    preload = WORKER_PRELOAD[:-1] + ([DB_PRELOAD] if db else []) + WORKER_PRELOAD[-1:]   # pipeline.batch last
    multiprocessing.get_context("forkserver").set_forkserver_preload(preload)
    os.environ[WARM_ENV] = json.dumps({"catalog": None if catalog is None else str(catalog), "report": bool(report)})
    # after a Ctrl-C the driver leaves at once (_leave_on_ctrl_c); multiprocessing's resource tracker then
    # removes the semaphores of the cluster it left, and need not warn about them on the terminal
    warn = os.environ.get("PYTHONWARNINGS")
    os.environ["PYTHONWARNINGS"] = ",".join(filter(None, [warn, "ignore:resource_tracker:UserWarning"]))
    mask = None
    try:
        resource_tracker.ensure_running()   # first: its own start unblocks SIGINT when it ends
        mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})   # the server inherits it blocked
        forkserver.ensure_running()
    finally:
        os.environ.pop(WARM_ENV, None)
        if mask is not None:
            signal.pthread_sigmask(signal.SIG_SETMASK, mask)
        if warn is None:
            os.environ.pop("PYTHONWARNINGS", None)
        else:
            os.environ["PYTHONWARNINGS"] = warn


def load_cluster_config(path) -> dict:
    """A cluster described in YAML: ``class`` (an importable name), ``options`` (its keyword arguments),
    ``scale`` (keyword arguments of ``cluster.scale``, e.g. ``jobs: 4``), all checked here."""
    import yaml

    try:
        cfg = yaml.safe_load(Path(path).read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise PipelineError(f"{path}: cannot read the cluster file ({exc})") from None
    if not isinstance(cfg, dict) or not isinstance(cfg.get("class"), str) or "." not in cfg["class"]:
        raise PipelineError(f"{path}: a cluster file needs 'class: module.ClassName' (e.g. dask_jobqueue.SLURMCluster)")
    unknown = set(cfg) - {"class", "options", "scale"}
    if unknown:
        raise PipelineError(f"{path}: unknown keys {sorted(unknown)} (class, options, scale)")
    for key in ("options", "scale"):
        if not isinstance(cfg.get(key) or {}, dict):
            raise PipelineError(f"{path}: '{key}' must be a mapping")
    return {"class": cfg["class"], "options": cfg.get("options") or {}, "scale": cfg.get("scale") or {},
            "path": str(path)}


def _cluster_from_config(cfg: dict):
    """The cluster a cluster file describes (SLURM, Kubernetes, a LocalCluster stand-in), scaled as it asks."""
    import importlib

    module, _, name = cfg["class"].rpartition(".")
    try:
        cls = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as exc:
        raise PipelineError(f"{cfg['path']}: cannot import {cfg['class']} ({exc}); is its package installed?"
                            ) from None
    try:
        cluster = cls(**cfg["options"])
    except TypeError as exc:
        raise PipelineError(f"{cfg['path']}: {cfg['class']}: {exc}") from None
    if cfg["scale"]:
        cluster.scale(**cfg["scale"])
    return cluster


def _probe_scheduler(address: str) -> None:
    """PipelineError unless a Dask scheduler at ``address`` answers its identity within ``CONNECT_TIMEOUT_S``.

    Bounded as a whole, connection and first answer: a peer that accepts and never answers would
    otherwise hold the client for distributed's TCP timeout and its retries (minutes). distributed's own
    timeouts stay as they are: its TCP timeout sets every connection's keep-alive probes and refuses a
    value below their count ("Timeout too low" under 11 s), which once refused every scheduler.
    """
    import asyncio

    from distributed.core import rpc

    async def identity():
        async with rpc(address) as scheduler:
            return await scheduler.identity()

    try:
        asyncio.run(asyncio.wait_for(identity(), CONNECT_TIMEOUT_S))
    except (asyncio.TimeoutError, TimeoutError):
        why = "the connection was accepted, nothing answered"
    except OSError as exc:           # refused, unreachable; distributed's CommClosedError is one
        why = (str(exc).splitlines() or [type(exc).__name__])[0]
    except ValueError as exc:        # not an address distributed can parse
        raise PipelineError(f"{address}: not a Dask scheduler address ({exc})") from None
    else:
        return
    raise PipelineError(f"{address}: no Dask scheduler answered within {CONNECT_TIMEOUT_S:g} s ({why})")


def _client(scheduler=None, workers=2, memory_limit=DEFAULT_MEMORY_LIMIT, cluster_config=None, catalog=None,
            report=True, db=False):
    """A dask.distributed Client and the cluster it owns (None for an existing scheduler).

    ``scheduler``: an address; ``cluster_config``: :func:`load_cluster_config`;
    else a LocalCluster of ``workers`` processes on loopback, one thread each
    (the reduction is numpy-bound and holds a catalogue per process; the nanny
    restarts a worker that exceeds its memory limit, and its plate is retried
    once elsewhere).
    """
    import dask
    from dask.distributed import Client, LocalCluster

    if scheduler:
        # bounded: a scheduler that refuses, or accepts and never answers, is one line within seconds
        _probe_scheduler(scheduler)
        return Client(scheduler, timeout=CONNECT_TIMEOUT_S), None
    if cluster_config is None and workers < 1:
        raise PipelineError(f"--workers must be >= 1, got {workers}")
    _start_fork_server(catalog, report, db)
    with dask.config.set({"distributed.worker.multiprocessing-method": "forkserver",
                          "distributed.scheduler.allowed-failures": 0,   # retried by _in_flight
                          "distributed.nanny.pre-spawn-environ": WORKER_ENVIRON}):
        if cluster_config is not None:
            cluster = _cluster_from_config(cluster_config)
        else:
            cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                   memory_limit=memory_limit, host="127.0.0.1",
                                   dashboard_address="127.0.0.1:0",  # loopback only, any free port
                                   silence_logs=logging.ERROR)
        return Client(cluster), cluster


def dashboard(client, local=True) -> str | None:
    """The address of the Dask dashboard when the scheduler serves one, else None.

    The dashboard needs bokeh where the scheduler runs: in this process for a
    local cluster or a cluster file (``local``), elsewhere for ``--scheduler``.
    """
    import importlib.util

    try:
        if "dashboard" not in client.scheduler_info().get("services", {}) or \
                (local and importlib.util.find_spec("bokeh") is None):
            return None
        return client.dashboard_link
    except Exception:  # an old scheduler, a comm error: the batch does not depend on it
        return None


def _in_flight(client, submit, n, poll_s=2.0):
    """Yield (index, result or the exception) of plates ``0..n-1`` as each ends; a plate whose worker died is
    submitted again, and fails when it has killed ``KILLS_TO_FAIL`` workers.

    ``submit(i, attempt)`` makes plate i's future. No more plates are in
    flight than the cluster has worker threads (polled, so that workers
    joining later are used), and the scheduler never retries a plate itself
    (``distributed.scheduler.allowed-failures`` = 0): Dask blames every task
    placed on a dying worker, the one it ran and any waiting behind it, and
    after a death it may stack the plates on the workers left. Here a worker
    holds the one plate it reduces, so only the plate that killed it is
    counted.
    """
    from collections import Counter, deque

    from dask.distributed import KilledWorker, wait

    queue, running, kills = deque(range(n)), {}, Counter()
    while queue or running:
        cap = max(1, sum(client.nthreads().values()))
        while queue and len(running) < cap:
            i = queue.popleft()
            running[submit(i, kills[i])] = i
        try:
            done, _ = wait(list(running), timeout=poll_s, return_when="FIRST_COMPLETED")
        except TimeoutError:
            continue
        for fut in done:
            i = running.pop(fut)
            try:
                out = fut.result()
            except KilledWorker as exc:
                kills[i] += 1
                if kills[i] < KILLS_TO_FAIL:
                    queue.appendleft(i)    # again, on a new worker
                    fut.release()
                    continue
                out = exc
            except Exception as exc:    # the task itself never raises (reduce_one): a comm failure, a cancel
                out = exc
            fut.release()   # the result is ours now: the scheduler forgets the task
            yield i, out


def run_batch(plates, out_dir, *, scheduler=None, workers=2, memory_limit=DEFAULT_MEMORY_LIMIT, camera=None,
              degree=None, distortion=None, catalog=None, db=None, options=None, force=False, progress=None,
              debug=False, cluster_config=None, on_result=None, on_start=None, task=None, report=True):
    """Reduce ``plates`` on a cluster; returns (results of the plates run, plates skipped as up to date).

    ``db`` is a database URL (see :func:`pipeline.db.resolve_url`); the schema is
    made here, once, before any worker writes. ``on_result(PlateResult)`` is
    called as each plate ends, ``on_start(client)`` once the cluster is up.
    A plate that killed two workers comes back failed ("worker lost"), and
    with ``db`` gets its ``failed`` row. ``task`` replaces :func:`reduce_one`
    (tests: a task that kills its worker).
    """
    from tqdm import tqdm

    from pipeline.paths import claim_folder
    from pipeline.provenance import reduction_options

    out_dir = Path(out_dir)
    plates = [str(p) for p in plates]
    claimed = {}
    for p in plates:  # as reduce: two plates of one name would share OUT/<stem>/, one lost
        claim_folder(p, out_dir, claimed)
    recorded = reduction_options(camera=camera, degree=degree, distortion=distortion, catalog=catalog,
                                 **{k: v for k, v in (options or {}).items() if k in ("wcs_kind", "wcs_header")})
    todo = plates if force else [p for p in plates
                                 if is_stale(p, out_dir, camera=camera, distortion=distortion, options=recorded)]
    submitted = set(todo)   # one set: with 100,000 plates a set per plate would be 10^10 steps
    skipped = [p for p in plates if p not in submitted]
    if todo and scheduler is None and cluster_config is None and workers >= 1:
        # the fork server's imports and warm state (1.3 s) on the other core while this process imports Dask and
        # starts the scheduler: a local batch's start is the serial part of its wall time
        _start_fork_server(catalog, report, db is not None)
    if db is not None:
        from sqlalchemy.exc import SQLAlchemyError

        from pipeline import db as results

        try:
            results.create_schema(db)
        except SQLAlchemyError as exc:  # before any plate: the database is unreachable or refuses
            raise PipelineError(f"{results.describe(db)}: {results.first_line(exc)}") from None
    if not todo:
        return [], skipped
    out_dir.mkdir(parents=True, exist_ok=True)
    client, cluster = _client(scheduler, workers, memory_limit, cluster_config, catalog, report, db is not None)
    results_ = []
    try:
        if on_start is not None:
            on_start(client)
        def submit(i, attempt):
            return client.submit(task or reduce_one, todo[i], str(out_dir), camera=camera, degree=degree,
                                 distortion=distortion, catalog=catalog, db=db, options=options, debug=debug,
                                 recorded=recorded, report=report, key=f"reduce-{i}-{attempt}-{Path(todo[i]).name}",
                                 pure=False)

        if progress is None:
            progress = sys.stderr.isatty()
        with tqdm(total=len(todo), unit="plate", disable=not progress, file=sys.stderr) as bar:
            for i, res in _in_flight(client, submit, len(todo)):
                if isinstance(res, BaseException):   # it killed its workers (memory limit, a crash in a library)
                    why = (str(res).splitlines() or [""])[0]
                    lost = type(res).__name__ in ("KilledWorker", "CommClosedError", "WorkerLost")
                    error = f"{todo[i]}: {'worker lost' if lost else 'internal error'}: {type(res).__name__}: {why}"
                    if db is not None:
                        error = record_in_db(db, todo[i], out_dir, None, error)
                    res = PlateResult(todo[i], None, error)
                results_.append(res)
                if on_result is not None:
                    on_result(res)
                bar.update(1)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    order = {p: i for i, p in enumerate(todo)}
    results_.sort(key=lambda r: order[r.plate])
    return results_, skipped


# ------------------------------------------------------------------------------------------ command
def add_parser(subparsers):
    b = subparsers.add_parser("batch", help="reduce plates as tasks of a Dask cluster (local or existing)")
    b.add_argument("plates", nargs="+", metavar="PLATE", help="FITS (.fits.fz too)/TIFF scans or CSV/ECSV star lists")
    b.add_argument("--out", required=True, help="output folder: one sub-folder per plate, as reduce")
    where = b.add_mutually_exclusive_group()
    where.add_argument("--scheduler", metavar="ADDRESS", help="an existing Dask scheduler, e.g. tcp://host:8786")
    where.add_argument("--workers", type=int, default=2, help="processes of the local cluster (default 2)")
    where.add_argument("--cluster", metavar="FILE.yaml",
                       help="a cluster described in YAML (class, options, scale): dask-jobqueue's SLURMCluster, "
                            "dask-kubernetes' KubeCluster, a LocalCluster; see configs/clusters/")
    b.add_argument("--memory-limit", default=DEFAULT_MEMORY_LIMIT,
                   help=f"memory per local worker (default {DEFAULT_MEMORY_LIMIT})")
    b.add_argument("--force", action="store_true", help="reduce every plate, also those up to date")
    from pipeline.cli_options import add_db_option, add_reduce_options, add_report_option
    add_reduce_options(b)   # the same reduction options as reduce
    add_db_option(b)
    add_report_option(b)
    b.set_defaults(func=run)
    return b


def _leave_on_ctrl_c(signum, frame):
    """Ctrl-C of the batch command: one line and exit 130 at once, wherever the driver is.

    Not a KeyboardInterrupt: raised inside Dask's start-up or shutdown it can
    be swallowed, or leave half-started clusters for atexit hooks that print
    tracebacks. Nothing is lost: the workers write whole folders or none; the
    local ones are ended first, by their fork server (:func:`_end_local_workers`),
    any others leave when the driver is gone (they watch its pipe), and a
    scheduler elsewhere drops the tasks of a client that went away.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)   # a second Ctrl-C must not cut the line short
    _end_local_workers()
    sys.stderr.write("interrupted\n")
    sys.stderr.flush()
    os._exit(130)


END_SIGNAL = signal.SIGUSR1     # the driver to its fork server: end, and every worker forked from you
END_WAIT_S = 2.0


def _end_local_workers():
    """Before the driver's one line: the local workers ended (SIGKILL, by the fork server they were forked from).

    Left to see the driver gone, a worker that is past its start may first
    log its failed heartbeat to the scheduler that lived in the driver, a
    traceback after "interrupted". Its plate is lost either way: a folder is
    written whole or not at all. Bounded: a server that does not end within
    ``END_WAIT_S`` is left to end as the driver's pipe closes.
    """
    import multiprocessing.forkserver as mpfs

    logging.disable(logging.CRITICAL)   # the cluster's threads here, seeing workers or server end, say nothing
    pid = getattr(mpfs._forkserver, "_forkserver_pid", None)   # noqa: SLF001  (Python 3.11, pinned)
    if pid is None:
        return
    try:
        os.kill(pid, END_SIGNAL)   # still in its imports: the signal's default, the server alone ends (no workers yet)
        t_end = time.monotonic() + END_WAIT_S
        while time.monotonic() < t_end and os.waitpid(pid, os.WNOHANG) == (0, 0):
            time.sleep(0.005)
    except (OSError, ChildProcessError):   # gone already, or reaped by multiprocessing
        pass


def _end_with_workers(signum, frame):
    """The fork server's END_SIGNAL: its children, the workers, killed, then the server itself."""
    if os.getpid() != _SERVER_PID:    # a worker inherits this handler; the driver ends it through its server
        return
    me = str(os.getpid())
    for d in Path("/proc").iterdir():   # the server's children (Linux; elsewhere they end as the pipe closes)
        try:
            if d.name.isdigit() and (d / "stat").read_text().rsplit(")", 1)[1].split()[1] == me:
                os.kill(int(d.name), signal.SIGKILL)
        except (OSError, IndexError):
            pass
    os._exit(0)


def run(args) -> int:
    if threading.current_thread() is not threading.main_thread():
        return _run(args)
    old = signal.signal(signal.SIGINT, _leave_on_ctrl_c)
    try:
        return _run(args)
    finally:
        signal.signal(signal.SIGINT, old)


def _run(args) -> int:
    from pipeline import db as results
    from pipeline.cli_options import reduce_options

    db = results.resolve_url(args.db, default_dir=args.out) if args.db is not None else None
    cluster_config = load_cluster_config(args.cluster) if getattr(args, "cluster", None) else None
    t0 = time.perf_counter()

    def started(client):
        link = dashboard(client, local=not args.scheduler)
        if link:
            print(f"batch: Dask dashboard at {link}", file=sys.stderr, flush=True)

    def ended(r):  # one line per plate as it ends, as reduce prints them
        if r.error:
            print(r.error, file=sys.stderr, flush=True)
        else:
            print(r.summary, flush=True)

    done, skipped = run_batch(args.plates, args.out, scheduler=args.scheduler, workers=args.workers,
                              memory_limit=args.memory_limit, camera=args.camera, degree=args.degree,
                              distortion=args.distortion, catalog=args.catalog, db=db,
                              options=reduce_options(args), force=args.force,
                              debug=getattr(args, "debug", False), cluster_config=cluster_config,
                              on_result=ended, on_start=started, report=not args.no_report)
    failed = [r for r in done if r.error]
    print(f"batch: {len(done) - len(failed)} reduced, {len(failed)} failed, {len(skipped)} up to date "
          f"({time.perf_counter() - t0:.1f} s)", file=sys.stderr)
    return 1 if failed else 0


def _leave_at_once():
    """The fork server's exit, once the driver has gone: no interpreter teardown.

    The server holds the driver's stdout and stderr (its workers write there),
    so a reader of the batch's output (make, a pipe) sees its end only when
    the server has gone too; the teardown of an interpreter with Dask and the
    pipeline loaded is 0.3 s of that. The server has nothing to flush or close:
    its workers (forked children, which never run these exit hooks) are gone.
    """
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(0)


# In the fork server (see _WARM at the top): the workers' shared warm state, and a quick exit (registered after
# the exit hooks of every module loaded here, so it runs first).
if _WARM is not None:
    import atexit as _atexit

    try:
        import json as _json

        _warm_fork_server(_json.loads(_WARM))
    except Exception:  # noqa: BLE001  only a head start: a worker loads whatever is missing on its first plate
        pass
    _atexit.register(_leave_at_once)
    _SERVER_PID = os.getpid()
    signal.signal(END_SIGNAL, _end_with_workers)
