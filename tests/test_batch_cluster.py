"""batch on a cluster described in a file (the LocalCluster stand-in of SLURM and Kubernetes, one code path),
workers that die mid-plate, one line per plate as it ends, Ctrl-C while the batch starts."""
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cloudpickle
import pytest
from astropy.table import Table
from test_batch import _strip

from pipeline import db
from pipeline.batch import WARM_ENV, load_cluster_config, run_batch
from pipeline.cli import main
from pipeline.errors import PipelineError

from _support import ROOT as REPO
CLUSTERS = REPO / "configs" / "clusters"


@pytest.fixture(scope="module")
def plates(small_plates, tmp_path_factory):
    return tmp_path_factory.mktemp("cluster"), [str(small_plates / "plates" / f"{p}.csv") for p in ("ts-002", "ts-003")]


def test_the_cluster_file_path_equals_reduce(plates, capsys):
    """configs/clusters/local.yaml through --cluster: the folders of a serial reduce, one line per plate."""
    root, paths = plates
    assert main(["reduce", *paths, "--out", str(root / "serial"), "--no-report"]) == 0
    serial_lines = capsys.readouterr().out.splitlines()
    out = root / "file"
    rc = main(["batch", *paths, "--cluster", str(CLUSTERS / "local.yaml"), "--out", str(out), "--no-report", "--db"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    # reduce's own summary line per plate (the order is the order the plates ended in)
    assert sorted(cap.out.splitlines()) == sorted(line.replace(str(root / "serial"), str(out))
                                                  for line in serial_lines)
    assert "2 reduced, 0 failed" in cap.err.splitlines()[-1]
    for p in ("ts-002", "ts-003"):
        a = json.loads((root / "serial" / p / "solution.json").read_text())
        b = json.loads((out / p / "solution.json").read_text())
        assert _strip(a) == _strip(b)
        assert not (out / p / "report.html").exists()
        assert len(Table.read(out / p / "stars.ecsv")) == a["n_detected"] > 100
    got = db.list_plates(db.resolve_url(str(out)))
    assert sorted(got["plate"]) == ["ts-002", "ts-003"] and None not in got["n_used"]


def test_the_shipped_cluster_files(tmp_path):
    slurm = load_cluster_config(CLUSTERS / "slurm.yaml")
    assert slurm["class"] == "dask_jobqueue.SLURMCluster" and slurm["scale"] == {"jobs": 8}
    assert slurm["options"]["cores"] == slurm["options"]["processes"]      # one thread per worker
    assert slurm["options"]["worker_extra_args"][-2:] == ["--preload", "pipeline.batch"]   # warm at start
    kube = load_cluster_config(CLUSTERS / "kubernetes.yaml")
    assert kube["class"] == "dask_kubernetes.operator.KubeCluster"
    spec = (REPO / kube["options"]["custom_cluster_spec"]).read_text()
    assert '--nthreads, "1"' in spec and "claimName: archive" in spec and "--preload, pipeline.batch]" in spec
    bad = tmp_path / "bad.yaml"
    bad.write_text("class: LocalCluster\n")
    with pytest.raises(PipelineError, match="module.ClassName"):
        load_cluster_config(bad)
    bad.write_text("class: distributed.LocalCluster\nworkers: 2\n")
    with pytest.raises(PipelineError, match="unknown keys"):
        load_cluster_config(bad)


def test_a_missing_cluster_package_is_one_line(plates, tmp_path, capsys):
    root, paths = plates
    cfg = tmp_path / "c.yaml"
    cfg.write_text("class: no_such_jobqueue.SLURMCluster\noptions: {cores: 2}\nscale: {jobs: 1}\n")
    assert main(["batch", paths[0], "--cluster", str(cfg), "--out", str(tmp_path / "o"), "--force"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(str(cfg)) and "no_such_jobqueue.SLURMCluster" in err[0]


def _killing_task(plate, out_dir, **kw):
    """reduce_one, except that a plate named 'once' kills its worker the first time and 'always' every time."""
    import os
    from pathlib import Path

    from pipeline.batch import reduce_one

    name = Path(plate).stem
    mark = Path(out_dir) / f"killed-{name}-{len(list(Path(out_dir).glob(f'killed-{name}-*')))}"
    if name == "always" or (name == "once" and not any(Path(out_dir).glob("killed-once-*"))):
        mark.touch()
        os._exit(1)   # the worker process dies mid-plate, as under the kernel's OOM killer
    return reduce_one(plate, out_dir, **kw)


def test_a_dead_worker_is_retried_and_a_plate_that_kills_two_fails(plates, tmp_path):
    root, paths = plates
    src = Path(paths[0])
    for name in ("once", "always"):
        shutil.copy(src, tmp_path / f"{name}.csv")
        shutil.copy(src.with_suffix(".yaml"), tmp_path / f"{name}.yaml")
    todo = [str(tmp_path / "once.csv"), str(tmp_path / "always.csv"), paths[1]]
    out = tmp_path / "out"
    url = db.resolve_url(str(out))
    cloudpickle.register_pickle_by_value(sys.modules[__name__])   # the workers cannot import this test module
    try:
        done, skipped = run_batch(todo, out, workers=2, db=url, task=_killing_task, report=False)
    finally:
        cloudpickle.unregister_pickle_by_value(sys.modules[__name__])
    res = {Path(r.plate).stem: r for r in done}
    assert res["once"].error is None and (out / "once" / "solution.json").is_file()   # retried on a new worker
    assert len(list(out.glob("killed-once-*"))) == 1
    assert res["ts-003"].error is None
    assert len(list(out.glob("killed-always-*"))) == 2                                 # two workers, then failed
    assert res["always"].error.startswith(f"{todo[1]}: worker lost: KilledWorker")
    failed = db.list_plates(url, status="failed")
    assert failed["plate"] == ["always"] and failed["reason"][0] == res["always"].error
    assert sorted(db.list_plates(url)["plate"]) == ["always", "once", "ts-003"]


def _interrupted_after(argv, delay_s, times=1):
    """(exit status, stderr) of ``python -m pipeline ARGV`` given SIGINT on its process group after ``delay_s``
    (``times`` of them, 2 ms apart: a user pressing again, or the cluster's processes passing it on)."""
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    with subprocess.Popen([sys.executable, "-m", "pipeline", *argv], cwd=REPO, env=env, stdin=subprocess.PIPE,
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                          preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL)) as proc:
        time.sleep(delay_s)
        running = proc.poll() is None
        for _ in range(times):
            try:
                os.killpg(proc.pid, signal.SIGINT if running else 0)
            except ProcessLookupError:   # gone after the first: as it should
                break
            time.sleep(0.002)
        try:
            err = proc.communicate(timeout=90)[1]
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            raise
    assert running, "the batch ended before it could be interrupted"
    return proc.returncode, err


@pytest.mark.parametrize("delay_s", [1.2, 2.0])
def test_ctrl_c_thrice_while_the_batch_starts(plates, tmp_path, delay_s):
    """Three SIGINTs 2 ms apart: still one line and exit 130 (before, the second cut the first's exit short:
    the process ended by the signal, -2, after its 'interrupted')."""
    root, paths = plates
    rc, err = _interrupted_after(["batch", *paths, "--workers", "2", "--out", str(tmp_path / "out"), "--force"],
                                 delay_s, times=3)
    assert rc == 130, err
    assert err.strip().splitlines() == ["interrupted"], err


@pytest.mark.parametrize("delay_s", [0.2, 1.5, 4.0])
def test_ctrl_c_while_the_batch_starts(plates, tmp_path, delay_s):
    """SIGINT to the process group before and while the local cluster starts: one line, exit 130."""
    root, paths = plates
    rc, err = _interrupted_after(["batch", *paths, "--workers", "2", "--out", str(tmp_path / "out"), "--force"],
                                 delay_s)
    assert rc == 130, err
    assert err.strip().splitlines() == ["interrupted"], err


def _what_the_worker_holds(plate, out_dir, **kw):
    """reduce_one's result, its summary replaced by what the worker held before the plate: warm state, threads."""
    import json
    import os

    from astropy.utils import iers

    from pipeline import catalog
    from pipeline.batch import reduce_one
    from pipeline.detect.core import default_threads

    # the table astropy takes: its own parse (IERS_Auto's) or the one places set from its cache
    table = iers.earth_orientation_table._value
    held = {"iers": table is not None or iers.IERS_Auto.iers_table is not None, "catalogues": len(catalog._CACHE),
            "detect_threads": default_threads(), "blas": os.environ.get("OPENBLAS_NUM_THREADS"), "pid": os.getpid()}
    res = reduce_one(plate, out_dir, **kw)
    res.summary = json.dumps(held)
    return res


def test_workers_start_warm_and_single_threaded(plates, tmp_path):
    """Forked from the fork server that loaded the IERS table and the catalogue, one thread for BLAS and
    detection: a second worker pays no start-up of its own on its first plate."""
    _, paths = plates
    cloudpickle.register_pickle_by_value(sys.modules[__name__])
    try:
        done, _ = run_batch(paths, tmp_path / "out", workers=2, task=_what_the_worker_holds, report=False,
                            force=True)
    finally:
        cloudpickle.unregister_pickle_by_value(sys.modules[__name__])
    assert [r.error for r in done] == [None, None]
    held = [json.loads(r.summary) for r in done]
    for h in held:   # also on the first plate a worker gets
        assert h["iers"] and h["catalogues"] == 1 and h["detect_threads"] == 1 and h["blas"] == "1", h


def test_the_fork_server_leaves_without_its_interpreters_teardown():
    """The fork server holds the batch's stdout and stderr (its workers write there), so a reader of the
    batch's output (make, a pipe) sees the end only once it has gone: it skips the exit hooks and the
    teardown of an interpreter with the pipeline loaded (0.3 s after the driver's last line, seen by
    bench/batch.py). A process started as the server is (WARM_ENV set) ends by SystemExit, as the server
    ends when the driver has left: no exit hook registered before its warm-up runs."""
    code = ("import atexit; atexit.register(print, 'teardown'); import pipeline.batch; print('warm', flush=True); "
            "raise SystemExit(3)")
    env = {**os.environ, "PYTHONPATH": str(REPO), WARM_ENV: json.dumps({"catalog": None, "report": False})}
    out = subprocess.run([sys.executable, "-c", code], env=env, cwd=REPO, capture_output=True, text=True,
                         timeout=120)
    assert (out.stdout, out.returncode) == ("warm\n", 0), out.stderr


def _warm_state():
    """What a worker holds before its first plate: the reduction's and the report's modules, the IERS table,
    the catalogues opened."""
    from astropy.utils import iers

    from pipeline import catalog
    return {"reduce": "pipeline.reduce.plate" in sys.modules, "report": "pipeline.report" in sys.modules,
            "iers": iers.earth_orientation_table._value is not None, "catalogues": len(catalog._CACHE)}


def test_a_scheduler_of_ones_own_reduces_as_the_local_cluster(plates, tmp_path, capsys):
    """`dask scheduler` and a `dask worker` started by hand, as on a cluster, and `batch --scheduler`: the
    folders of a serial reduce (before: every such run refused in 1 s, its TCP timeout below distributed's
    keep-alive probe count)."""
    import socket

    root, paths = plates
    if not (root / "serial").is_dir():
        assert main(["reduce", *paths, "--out", str(root / "serial"), "--no-report"]) == 0
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    dask = str(Path(sys.executable).with_name("dask"))
    env = {**os.environ, "PYTHONPATH": str(REPO), "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    log = open(tmp_path / "cluster.log", "w")
    procs = [subprocess.Popen([dask, "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
                              env=env, cwd=REPO, stdout=log, stderr=subprocess.STDOUT)]
    try:
        procs.append(subprocess.Popen([dask, "worker", f"tcp://127.0.0.1:{port}", "--nthreads", "1", "--host",
                                       "127.0.0.1", "--no-dashboard", "--preload", "pipeline.batch"], env=env,
                                      cwd=REPO, stdout=log, stderr=subprocess.STDOUT))
        from distributed import Client
        with Client(f"tcp://127.0.0.1:{port}", timeout=120) as c:
            c.wait_for_workers(1, timeout=120)
            # --preload pipeline.batch (docs/archives.md): warm before any plate, as the local cluster's workers
            cloudpickle.register_pickle_by_value(sys.modules[__name__])
            try:
                held = list(c.run(_warm_state).values())
            finally:
                cloudpickle.unregister_pickle_by_value(sys.modules[__name__])
            assert held == [{"reduce": True, "report": True, "iers": True, "catalogues": 1}], held
        out = tmp_path / "out"
        rc = main(["batch", *paths, "--scheduler", f"tcp://127.0.0.1:{port}", "--out", str(out), "--no-report"])
        cap = capsys.readouterr()
        assert rc == 0, cap.err
        assert "2 reduced, 0 failed" in cap.err.splitlines()[-1]
        for p in ("ts-002", "ts-003"):
            a = json.loads((root / "serial" / p / "solution.json").read_text())
            b = json.loads((out / p / "solution.json").read_text())
            assert _strip(a) == _strip(b)
    finally:
        for p in reversed(procs):
            p.send_signal(signal.SIGTERM)
        for p in reversed(procs):
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
        log.close()
