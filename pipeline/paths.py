"""The one owner of where results live: reduction, series, truth and simulation folders.

No stage builds a path of these folders itself; it asks an object here
(``ReductionDir(out, plate).solution``, ``reductions(out)``, ``TruthDir(d).plate(stem)``).

A reduction folder ``OUT/<plate>/`` (plate-io.md)::

    solution.json   the solution; its ``provenance.pipeline`` is the folder's signature
    stars.ecsv      every detection, matched or not
    report.html     the plate's report
    plate.wcs       FITS WCS header of the plate
    stars.reg       DS9 regions of the stars
    run.json        how the folder was made: timings, host, and the list of the files written

``reduce`` replaces a reduction folder only when it is one (signature, or the
shape of an earlier version's solution.json) and holds nothing the pipeline
did not write; it never replaces the folder its input lies in, and two plates
of one run never share one (``claim_folder``, for ``batch`` too). No command's
``--out`` lands on an input, on a file the pipeline wrote into a reduction or
series folder, or on a results database (``check_outputs``).
"""
from __future__ import annotations

import json
import os
from contextlib import contextmanager
from pathlib import Path

from pipeline.errors import PipelineError
from pipeline.schema import SOLUTION_SHAPE, shape_problem

SIGNATURE = "pipeline"  # provenance.pipeline is "pipeline <version>"


def _read_json(path: Path, what: str):
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise PipelineError(f"{path}: no {what}") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise PipelineError(f"{path}: unreadable {what} ({exc})") from None


def _read_table(path: Path, what: str):
    from pipeline.star_columns import read_stars
    return read_stars(path, what)


def signed(solution) -> bool:
    """Whether a parsed solution.json was written by this pipeline (or by an earlier version of it)."""
    if not isinstance(solution, dict):
        return False
    prov = solution.get("provenance")
    if isinstance(prov, dict) and str(prov.get("pipeline", "")).startswith(SIGNATURE):
        return True
    return {"plate", "source", "global_test", "distortion"} <= solution.keys()  # before the signature


class ReductionDir:
    """The files of one plate's reduction folder ``OUT/<plate>/``."""

    FILES = {"solution": "solution.json", "stars": "stars.ecsv", "report": "report.html", "wcs": "plate.wcs",
             "regions": "stars.reg", "run": "run.json"}

    def __init__(self, out_dir, name: str):
        self.root = Path(out_dir) / name
        self.name = name

    @classmethod
    def at(cls, root) -> "ReductionDir":
        root = Path(root)
        return cls(root.parent, root.name)

    @classmethod
    def of_plate(cls, out_dir, plate_path) -> "ReductionDir":
        """The reduction folder of a plate file in ``out_dir``: named by the file's stem (``P001`` of
        ``P001.fits.fz``), whatever the plate's PLATENUM; every stage finds it so."""
        from pipeline.plate_names import plate_stem
        return cls(out_dir, plate_stem(plate_path))

    solution = property(lambda self: self.root / "solution.json")
    stars = property(lambda self: self.root / "stars.ecsv")
    report = property(lambda self: self.root / "report.html")
    wcs = property(lambda self: self.root / "plate.wcs")
    regions = property(lambda self: self.root / "stars.reg")
    run = property(lambda self: self.root / "run.json")

    def __repr__(self):
        return f"ReductionDir({str(self.root)!r})"

    def load_solution(self, *, check=True) -> dict:
        """The parsed solution.json; with ``check`` the fields later stages read are checked (SOLUTION_SHAPE)."""
        sol = _read_json(self.solution, "solution")
        if not isinstance(sol, dict):
            raise PipelineError(f"{self.solution}: not a solution (a JSON object expected, "
                                f"got {type(sol).__name__})")
        if check:
            problem = shape_problem(sol, SOLUTION_SHAPE)
            if problem:
                raise PipelineError(f"{self.solution}: not a solution of this pipeline: {problem}")
        return sol

    def load_run(self) -> dict:
        return _read_json(self.run, "run record") if self.run.is_file() else {}

    def load_stars(self):
        return _read_table(self.stars, "star table")

    def load_report(self) -> str:
        try:
            return self.report.read_text()
        except (OSError, UnicodeDecodeError) as exc:
            raise PipelineError(f"{self.report}: unreadable report ({exc})") from None

    # ------------------------------------------------------------------ saving (each file atomic, files.py)
    def save_solution(self, solution: dict) -> Path:
        from pipeline.files import dump_json, write_file
        return write_file(self.solution, dump_json(solution))

    def save_stars(self, stars) -> Path:
        from pipeline.files import write_file
        from pipeline.star_columns import masked_ecsv_text
        return write_file(self.stars, masked_ecsv_text(stars))

    def save_report(self, html: str) -> Path:
        from pipeline.files import write_file
        return write_file(self.report, html)

    def save_run(self, run: dict) -> Path:
        from pipeline.files import dump_json, write_file
        return write_file(self.run, dump_json(run))

    def save_file(self, name: str, data) -> Path:
        """One more file of the folder (plate.wcs, stars.reg, ...): ``data`` text or bytes."""
        from pipeline.files import write_file
        return write_file(self.root / name, data)

    # ------------------------------------------------------------------ replacing
    def foreign_entries(self) -> list[str]:
        """Entries of the folder the pipeline did not write (by the file list of run.json, or the known names).

        Known: the files of ``FILES`` and those the ``wcs`` command adds later
        (``plate-sip.wcs``, ``<stem>.wcs.hdr``).
        """
        known = self.written_names()
        return sorted(e.name for e in self.root.iterdir() if e.name not in known)

    def written_names(self) -> set[str]:
        """The names of the files the pipeline writes into this folder: ``FILES``, those the ``wcs`` command
        adds later (``plate-sip.wcs``, ``<stem>.wcs.hdr``, ``<stem>-sip.wcs.hdr``) and run.json's list."""
        known = set(self.FILES.values()) | {"plate-sip.wcs", f"{self.name}.wcs.hdr", f"{self.name}-sip.wcs.hdr"}
        try:
            listed = self.load_run().get("files", [])
            if isinstance(listed, list):
                known |= {str(f) for f in listed}
        except PipelineError:
            pass
        return known

    def check_replaceable(self, inputs=()) -> None:
        """Raise PipelineError unless writing this folder loses nothing the pipeline did not make."""
        for p in inputs:
            inside = Path(os.path.realpath(p)).is_relative_to(os.path.realpath(self.root))  # a link loop: as it is
            if inside:
                raise PipelineError(f"{p}: the input lies inside its own reduction folder {self.root}, "
                                    f"which reduce would replace: choose another --out")
        if not os.path.lexists(self.root):
            return
        if not self.root.is_dir():
            raise PipelineError(f"{self.root}: exists and is not a folder; reduce will not replace it")
        sol = None
        if self.solution.is_file():
            try:
                sol = json.loads(self.solution.read_text())
            except (OSError, UnicodeDecodeError, json.JSONDecodeError):
                sol = None
        if not signed(sol):
            if not any(self.root.iterdir()):
                return  # an empty folder holds nothing to lose
            raise PipelineError(f"{self.root}: exists and is not a reduction folder (no solution.json of this "
                                f"pipeline); reduce will not replace it: move it or choose another --out")
        foreign = self.foreign_entries()
        if foreign:
            raise PipelineError(f"{self.root}: holds files the pipeline did not write ({', '.join(foreign[:5])}"
                                f"{', ...' if len(foreign) > 5 else ''}); reduce will not replace it: "
                                f"move them or choose another --out")

    @contextmanager
    def writing(self, run_info=None, inputs=()):
        """Yield a hidden ReductionDir to save the reduction in; on success it replaces this one whole.

        ``run.json`` is added last, with ``run_info`` and the list of every
        file written (so that a later run knows what it may replace).
        """
        from pipeline.files import atomic_folder

        self.check_replaceable(inputs)
        with atomic_folder(self.root, replaceable=lambda _: self.check_replaceable(inputs)) as tmp:
            staged = ReductionDir.at(tmp)
            yield staged
            run = dict(run_info or {})
            run["files"] = sorted([e.name for e in tmp.iterdir()] + [self.FILES["run"]])
            staged.save_run(run)


def reductions(red_dir) -> list[ReductionDir]:
    """The reduction folders in ``red_dir`` (those with a solution.json), sorted by name; hidden ones skipped."""
    red_dir = Path(red_dir)
    if not red_dir.is_dir():
        raise PipelineError(f"{red_dir}: not a folder of reductions")
    return [ReductionDir.at(d) for d in sorted(red_dir.iterdir())
            if not d.name.startswith(".") and d.is_dir() and (d / "solution.json").is_file()]


class ReductionSet:
    """The reductions of one folder, loaded once: every solution.json read when the set is made, each
    stars.ecsv on first use and kept.

    The series stage hands one set to its degree selection, pooling, scanner
    pattern, joint adjustment and report, so that no file of a reduction is
    read twice in one run. A solution's folder is the one it was read from
    (folders are keyed by their name, never by the plate's PLATENUM).
    """

    def __init__(self, red_dir, *, pairs=None):
        self.root = Path(red_dir)
        if pairs is None:
            pairs = [(d, d.load_solution()) for d in reductions(red_dir)]
        self.folders = [d for d, _ in pairs]
        self.solutions = [s for _, s in pairs]
        self._folder = {id(s): d for d, s in pairs}
        self._stars = {}

    @classmethod
    def of(cls, red_dir_or_set) -> "ReductionSet":
        """A set as it is, or the set of a folder of reductions."""
        return red_dir_or_set if isinstance(red_dir_or_set, cls) else cls(red_dir_or_set)

    def __len__(self):
        return len(self.folders)

    def folder(self, solution: dict) -> ReductionDir | None:
        """The folder ``solution`` was read from; for a solution read elsewhere (a report made later from
        series.json), the one folder whose solution names the same plate, else None."""
        d = self._folder.get(id(solution))
        if d is not None:
            return d
        same = [d for d, s in zip(self.folders, self.solutions) if s.get("plate") == solution.get("plate")]
        return same[0] if len(same) == 1 else None

    def has_stars(self, solution: dict) -> bool:
        d = self.folder(solution)
        return d is not None and (d.name in self._stars or d.stars.is_file())

    def stars(self, solution: dict):
        """The star table of ``solution``'s folder, read once (PipelineError when there is none)."""
        d = self.folder(solution)
        if d is None:
            raise PipelineError(f"{self.root}: no reduction folder holds plate {solution.get('plate')}")
        if d.name not in self._stars:
            self._stars[d.name] = d.load_stars()
        return self._stars[d.name]


def claim_folder(plate, out_dir, claimed: dict) -> ReductionDir:
    """The reduction folder of ``plate`` in ``out_dir``, refused (PlateError) when an earlier plate of the same
    run (``claimed``: {stem: plate}, filled here) is reduced into it: one would silently replace the other."""
    from pipeline.errors import PlateError

    d = ReductionDir.of_plate(out_dir, plate)
    stem = d.name
    if stem in claimed:
        raise PlateError(plate, f"same name as {claimed[stem]}: both would be reduced into {d.root}; rename one "
                                f"or reduce them into different --out folders")
    claimed[stem] = str(plate)
    return d


def plate_source(solution: dict, folder) -> Path:
    """The plate file a solution was reduced from, wherever the command runs.

    ``source`` is the path as given to ``reduce`` (relative to where it ran), so
    the absolute ``provenance.input_path`` comes first; then ``source`` as it is,
    then against the reduction folder. The first that is a file, else the first.
    """
    prov = solution.get("provenance") if isinstance(solution.get("provenance"), dict) else {}
    src = str(solution.get("source") or "")
    tries = [Path(p) for p in (prov.get("input_path"), src) if p] + ([Path(folder) / src] if src else [])
    return next((p for p in tries if p.is_file()), tries[0] if tries else Path(src))


class SeriesDir:
    """The files of a series folder (``series ... --out DIR``)."""

    FILES = ("series.json", "series.csv", "series.ecsv", "series.parquet", "distortion.yaml", "report.html")

    def __init__(self, root):
        self.root = Path(root)

    series = property(lambda self: self.root / "series.json")
    csv = property(lambda self: self.root / "series.csv")
    parquet = property(lambda self: self.root / "series.parquet")
    distortion = property(lambda self: self.root / "distortion.yaml")
    report = property(lambda self: self.root / "report.html")

    def load(self) -> dict:
        s = _read_json(self.series, "series result")
        if not isinstance(s, dict):
            raise PipelineError(f"{self.series}: not a series result (a JSON object expected)")
        return s

    def check_replaceable(self) -> None:
        if self.root.exists() and any(self.root.iterdir()) and not self.series.exists():
            raise PipelineError(f"{self.root}: exists and is not a series folder; it would be replaced: "
                                f"choose another --out")

    @contextmanager
    def writing(self):
        """Yield a hidden SeriesDir to save the series in; on success it replaces this one whole."""
        from pipeline.files import atomic_folder

        self.check_replaceable()
        with atomic_folder(self.root) as tmp:
            yield SeriesDir(tmp)

    def save(self, result: dict) -> Path:
        from pipeline.files import dump_json, write_file
        return write_file(self.series, dump_json(result))

    def save_file(self, name: str, content) -> Path:
        """series.csv, distortion.yaml, report.html (text), or a function writing series.parquet's path."""
        from pipeline.files import write_file
        if name not in self.FILES:
            raise ValueError(f"{name}: not a file of a series folder")
        return write_file(self.root / name, content)


class TruthDir:
    """The simulator's truth folder: ``<plate>.json``, ``<plate>_stars.ecsv``, ``series.json``."""

    def __init__(self, root):
        self.root = Path(root)

    def plate(self, stem: str) -> Path:
        return self.root / f"{stem}.json"

    def stars(self, stem: str) -> Path:
        return self.root / f"{stem}_stars.ecsv"

    def satellite_pass(self, stem: str) -> Path:
        """A fixed camera's satellite pass: its true images."""
        return self.root / f"{stem}_pass.ecsv"

    series = property(lambda self: self.root / "series.json")

    def check(self) -> "TruthDir":
        if not self.root.is_dir():
            raise PipelineError(f"{self.root}: no truth folder (the simulator's DIR/truth)")
        return self

    def load_plate(self, stem: str) -> dict:
        return _read_json(self.plate(stem), f"truth of plate {stem}")

    def load_series(self) -> dict:
        return _read_json(self.series, "truth of the series")

    def load_stars(self, stem: str):
        return _read_table(self.stars(stem), f"true star table of plate {stem}")


class SimulationDir:
    """A simulated data folder: ``plates/`` (the inputs), ``truth/`` and, for a fixed camera's satellite
    pass, ``targets/``."""

    def __init__(self, root):
        self.root = Path(root)

    plates = property(lambda self: self.root / "plates")
    truth = property(lambda self: TruthDir(self.root / "truth"))
    targets = property(lambda self: self.root / "targets")
    SUBFOLDERS = ("plates", "truth", "targets")

    def plate_file(self, name: str, ext: str) -> Path:
        return self.plates / f"{name}.{ext.lstrip('.')}"

    def target_file(self, name: str) -> Path:
        """The satellite pass's images of plate ``name``, a target list for ``measure``."""
        return self.targets / f"{name}.csv"


def up_to_date(out_dir, plate_path, options=None) -> bool:
    """Whether ``OUT/<stem>/`` holds the current result of this plate file (and, given, these options).

    The one rule of :func:`pipeline.provenance.outdated` (checksums of plate
    and sidecar, the options run.json recorded); ``batch`` (:func:`pipeline.batch.is_stale`)
    and ``series`` ask the same.
    """
    from pipeline.provenance import outdated

    d = ReductionDir.of_plate(out_dir, plate_path)
    if not d.solution.is_file():
        return False
    try:
        sol = d.load_solution(check=False)
        run = d.load_run() if options is not None else {}
    except PipelineError:
        return False
    recorded = run.get("options") if isinstance(run, dict) else None
    return outdated(sol, plate_path, options=options, recorded_options=recorded) is None


# ------------------------------------------------------------------------------------------------ --out
SQLITE_MAGIC = b"SQLite format 3\x00"


def _same_file(a, b) -> bool:
    """Whether two paths name one file: the same inode when both exist (hard and symbolic links), else the
    same resolved path."""
    try:
        return os.path.samefile(a, b)
    except OSError:
        return os.path.realpath(a) == os.path.realpath(b)


def _pipeline_file(path: Path) -> str | None:
    """What of the pipeline's ``path`` already is: a file of a reduction or series folder, a results database."""
    folder = path.parent
    if (folder / "solution.json").is_file() and path.name in ReductionDir.at(folder).written_names():
        return f"the reduction folder {folder}'s {path.name}"
    if (folder / "series.json").is_file() and path.name in SeriesDir.FILES:
        return f"the series folder {folder}'s {path.name}"
    try:
        with open(path, "rb") as f:
            if f.read(len(SQLITE_MAGIC)) == SQLITE_MAGIC:
                return "a results database"
    except OSError:
        pass
    return None


def check_outputs(outputs, inputs=(), *, own=()) -> None:
    """Refuse (PipelineError, one line) to write any of ``outputs`` onto what must survive the command.

    An output may not be one of the ``inputs`` (compared as files: links and
    relative spellings name the same file), another of the outputs, nor a file
    the pipeline wrote into a reduction or series folder or a results database,
    except the files ``own`` names (those the command itself makes there,
    e.g. ``wcs``'s plate.wcs). Every command's ``--out`` goes through here.
    """
    outputs = [Path(o) for o in outputs]
    inputs = [Path(i) for i in inputs if i]
    for k, out in enumerate(outputs):
        for i in inputs:
            if _same_file(out, i):
                raise PipelineError(f"{out}: --out is the input {i}; it would be overwritten: choose another file")
        for other in outputs[:k]:
            if _same_file(out, other):
                raise PipelineError(f"{out}: two outputs of this command would be written to one file "
                                    f"({other} too): choose another --out")
        if any(_same_file(out, o) for o in own):
            continue
        what = _pipeline_file(out)
        if what:
            raise PipelineError(f"{out}: --out would overwrite {what}: choose another file")
