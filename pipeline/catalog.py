"""The pipeline's access to the local star catalogue, and the ``catalog`` sub-commands.

``python -m pipeline catalog build [--out PATH] [--source hip2.dat] [--user FILE --epoch YEAR]``
    build the catalogue (default: Hipparcos-2 into ``catalogs/data/hip2.npz``);
``python -m pipeline catalog info [PATH]``
    print its name, size, epochs and magnitude range;
``python -m pipeline catalog query RA DEC RADIUS [--mag-max M] [--out FILE.csv] [--catalog PATH]``
    print (or write as CSV) the stars of a cone, brightest first;
``python -m pipeline catalog index SOURCE --out DIR [--order K]``
    write a deep catalogue (Gaia extract, Tycho-2: CSV, FITS, Parquet) as a HEALPix-partitioned
    (HATS) directory whose cones read only their pixels (docs/catalogs.md).

``--catalog PATH`` of ``reduce``, ``batch`` and ``catalog query`` takes a ``.npz`` built here or a
deep catalogue as it is (:func:`open_catalog`).

Importing this module has no side effects; :func:`add_catalog_parser`
registers the commands on the CLI's argparse sub-parsers, each with
``func(args) -> int`` as its default.
"""
from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np

from catalogs.catalog import COLUMNS, Catalog
from catalogs.query import ConeIndex
from pipeline.config import DEFAULT_CATALOG
from pipeline.errors import PipelineError

REPO = Path(__file__).resolve().parent.parent

_CACHE: dict = {}


def default_catalog_path() -> Path:
    """``catalogs/data/hip2.npz`` in the repository (built by ``catalog build``): ``config.DEFAULT_CATALOG``."""
    return DEFAULT_CATALOG


def is_deep(path) -> bool:
    """Whether a catalogue path names a deep catalogue read in place (anything but a ``.npz``)."""
    return path is not None and not str(path).lower().endswith(".npz")


def open_catalog(path=None) -> tuple[Catalog, ConeIndex]:
    """Load a catalogue (.npz) and its cone index, or open a deep catalogue for cone queries.

    Parameters
    ----------
    path : path-like, optional
        Default :func:`default_catalog_path`. A path not ending in ``.npz`` is a deep catalogue
        (``catalogs.deep.DeepCatalog``: Gaia or Tycho-2 columns in CSV, FITS, Parquet or HATS).

    Returns
    -------
    (Catalog, ConeIndex)
        Cached per file (path and modification time): callers must not
        modify the arrays. For a deep catalogue ``(None, DeepCatalog)``: its
        cones are read from disk on demand, the whole sky never.

    Raises
    ------
    PipelineError
        The file is missing or unreadable; the message says how to build it.
    """
    if is_deep(path):
        from catalogs.deep import DeepCatalog

        deep = DeepCatalog(path)
        return deep.cat, deep
    path = Path(path) if path is not None else default_catalog_path()
    try:
        key = (str(path.resolve()), path.stat().st_mtime_ns)
    except FileNotFoundError:
        build = "python -m pipeline catalog build"
        if path != default_catalog_path():
            build += f" --out {path}"
        raise PipelineError(f"{path}: catalogue not found; run `{build}`") from None
    if key not in _CACHE:
        try:
            cat = Catalog.load(path)
        except Exception as exc:
            raise PipelineError(f"{path}: cannot read catalogue ({exc}); rebuild it with "
                                f"`python -m pipeline catalog build`") from None
        _CACHE.clear()  # one catalogue at a time is plenty
        _CACHE[key] = (cat, ConeIndex(cat))
    return _CACHE[key]


STARS_PER_DETECTION = 1.5   # catalogue stars expected on the plate per detection when no mag_limit is given


def plate_solid_angle_sr(c_mm: float, plate_size_mm) -> float:
    """Solid angle of a rectangular format of sides ``plate_size_mm`` behind a camera constant ``c_mm``
    (gnomonic; the rectangle's exact formula ``4 atan(a b / (c sqrt(a^2 + b^2 + c^2)))`` for half-sides a, b), sr."""
    a, b = (float(s) / 2.0 for s in plate_size_mm)
    return 4.0 * math.atan(a * b / (c_mm * math.sqrt(a * a + b * b + c_mm * c_mm)))


def depth_for_detections(mag_sorted, n_detections: int, cone_radius_deg: float, c_mm: float, plate_size_mm,
                         per_detection: float = STARS_PER_DETECTION) -> int:
    """How many of a cone's stars (sorted brightest first) to keep so that the plate is expected to show
    ``per_detection`` of them per detection: the cone's density taken as the plate's (a local count, not
    the all-sky mean), the count scaled by the cone's solid angle over the plate's.

    The plate's own content sets the depth: a list of N detections is compared with about 1.5 N catalogue
    stars, deep enough to hold the stars it shows (detections also hold spurious images, and stars are lost),
    shallow enough that the matching is not crowded with stars the plate cannot show."""
    cone_sr = 2.0 * math.pi * (1.0 - math.cos(math.radians(min(cone_radius_deg, 180.0))))
    n = int(math.ceil(per_detection * n_detections * cone_sr / plate_solid_angle_sr(c_mm, plate_size_mm)))
    return min(len(mag_sorted), max(n, 0))


def field_stars(index: ConeIndex, ra_deg: float, dec_deg: float, radius_deg: float, camera,
                epoch_jyear=None, n_detections=None) -> Catalog:
    """The catalogue stars a plate of ``camera`` shows in a cone, brightest first.

    Their ``mag`` is the emulsion's magnitude (``camera.emulsion_model``, see
    pipeline/emulsion.py) and the cut is ``mag <= camera.mag_limit``: the B-V
    colour enters the selection. Without a ``mag_limit`` and with
    ``n_detections`` (the plate's usable detections) the depth follows from the
    plate: :func:`depth_for_detections`; with neither, the whole cone.
    """
    from pipeline.emulsion import emulsion_magnitude

    cone = index.cone(ra_deg, dec_deg, radius_deg, epoch_jyear=epoch_jyear)
    m = emulsion_magnitude(cone.mag, cone.bv, camera.emulsion_model)
    keep = np.flatnonzero(m <= camera.mag_limit) if camera.mag_limit is not None else \
        np.flatnonzero(np.isfinite(m))
    keep = keep[np.argsort(m[keep], kind="stable")]
    if camera.mag_limit is None and n_detections is not None:
        keep = keep[:depth_for_detections(m[keep], n_detections, radius_deg, camera.c_mm, camera.plate_size_mm)]
    sub = cone.subset(keep)
    sub.mag = m[keep]
    return sub


def cmd_build(out=None, source=None, user=None, epoch=None) -> Path:
    """Build a catalogue and save it.

    Parameters
    ----------
    out : path-like, optional
        Output .npz; default :func:`default_catalog_path`.
    source : path-like, optional
        A ``hip2.dat`` other than the packaged one.
    user : path-like, optional
        A user's CSV/ECSV/FITS catalogue instead of Hipparcos-2.
    epoch : float, optional
        Epoch of the user's positions, Julian years (if the table has no
        ``epoch_jyear`` column).

    Returns
    -------
    Path of the written file.
    """
    from catalogs.build import build_hipparcos, read_user_catalog

    if user is not None and source is not None:
        raise PipelineError("catalog build: give either --source (hip2.dat) or --user, not both")
    cat = _read_user(user, epoch) if user is not None else build_hipparcos(source)
    out = Path(out) if out is not None else default_catalog_path()
    cat.save(out)
    print(f"{out}: {len(cat)} stars ({cat.name})")
    return out


def _read_user(path, epoch):
    """A user's small table whole: the Catalog's own names (``read_user_catalog``) or Gaia / Tycho-2 columns."""
    from catalogs.build import read_user_catalog
    from catalogs.deep import DeepCatalog

    if Path(path).is_file() and Path(path).suffix.lower() in (".csv", ".ecsv", ".fits", ".fit", ".fts", ".txt"):
        try:
            return read_user_catalog(path, epoch)
        except PipelineError as exc:
            if "missing required column" not in str(exc):
                raise
    return DeepCatalog(path, epoch).read_all()


def cmd_index(source, out, order=3) -> dict:
    """Write a deep catalogue as a HATS directory (``catalogs.deep.write_hats``); print and return its counts."""
    from catalogs.deep import DeepCatalog, write_hats
    from pipeline.files import atomic_folder

    def replaceable(p):
        if not (Path(p) / "partition_info.csv").is_file():
            raise PipelineError(f"{p}: exists and is not a HATS directory; not replaced")

    src = DeepCatalog(source)
    with atomic_folder(Path(out), replaceable=replaceable) as tmp:
        counts = write_hats(src, Path(tmp), order=order)
    print(f"{out}: {counts['rows']} stars ({src.kind}) in {counts['partitions']} HEALPix pixels of order {order} "
          f"({counts['pixel_deg']:.2f} deg)")
    return counts


def catalogue_covariance_um2(cat: Catalog, x_mm, y_mm, epoch_jyear) -> np.ndarray | None:
    """(N, 2, 2) covariance of the identified stars' catalogue places at the plate epoch on the plate, um^2.

    ``cat`` row k is the star measured at ``(x_mm[k], y_mm[k])``. None unless the catalogue weighs
    its errors (``Catalog.weigh_errors``: Gaia, Tycho-2; Hipparcos-2 does not, its reductions stay
    as they were). The sky covariance (``places.propagated_covariance_mas2``: each star's five
    parameters carried from its own epoch) is mapped by the affine map from the stars' gnomonic
    coordinates about their mean direction to their plate coordinates, fitted to the stars
    themselves: scale, rotation and parity of the plate, exact to the field's distortion (a part in
    10^3 of the catalogue error on a narrow field, never more than a few parts in 10^2).
    A star without errors gets none (zeros).
    """
    from pipeline.places import propagated_covariance_mas2

    if not cat.weigh_errors or len(cat) < 3:
        return None
    from catalogs.query import unit_vectors

    u = unit_vectors(cat.ra_deg, cat.dec_deg)
    w = u.mean(axis=0)
    w /= np.linalg.norm(w)
    east = np.cross([0.0, 0.0, 1.0], w)
    east = east / np.linalg.norm(east) if np.linalg.norm(east) > 1e-12 else np.array([1.0, 0.0, 0.0])
    north = np.cross(w, east)
    d = u @ w
    xi, eta = (u @ east) / d, (u @ north) / d    # radians
    A = np.c_[xi, eta, np.ones(len(xi))]
    coef, *_ = np.linalg.lstsq(A, np.c_[x_mm, y_mm], rcond=None)
    J = coef[:2].T * 1000.0 / (180.0 / np.pi * 3600.0 * 1000.0)   # um per mas, (x, y) by (east, north)
    # the star's own east-north axes against the mean ones: a rotation by the meridians' convergence
    ra = np.radians(cat.ra_deg)
    e_k = np.stack([-np.sin(ra), np.cos(ra), np.zeros_like(ra)], axis=-1)
    cos_q, sin_q = e_k @ east, e_k @ north
    R = np.stack([np.stack([cos_q, -sin_q], -1), np.stack([sin_q, cos_q], -1)], axis=-2)
    M = J[None] @ R
    C = np.nan_to_num(propagated_covariance_mas2(cat, epoch_jyear))
    return M @ C @ np.swapaxes(M, 1, 2)


def with_catalogue_errors(obs, cov_um2):
    """The observations with the catalogue's covariance (um^2, N x 2 x 2) added to each star's own; as they are
    for None. The adjustment then weighs each star by its measurement and its catalogue place together."""
    import dataclasses

    if cov_um2 is None:
        return obs
    if len(cov_um2) != len(obs):
        raise ValueError(f"catalogue covariance of {len(cov_um2)} stars for {len(obs)} observations")
    sx, sy = np.asarray(obs.sigma_x_um, float), np.asarray(obs.sigma_y_um, float)
    r = np.zeros(len(obs)) if obs.corr_xy is None else np.asarray(obs.corr_xy, float)
    vx, vy = sx ** 2 + cov_um2[:, 0, 0], sy ** 2 + cov_um2[:, 1, 1]
    cxy = r * sx * sy + cov_um2[:, 0, 1]
    corr = cxy / np.sqrt(vx * vy)
    return dataclasses.replace(obs, sigma_x_um=np.sqrt(vx), sigma_y_um=np.sqrt(vy),
                               corr_xy=corr if np.any(corr != 0) else obs.corr_xy)


def catalog_summary(cat: Catalog) -> dict:
    """Name, size, epoch range and magnitude range of a catalogue."""
    mag = cat.mag[np.isfinite(cat.mag)]
    return {
        "name": cat.name, "n_stars": int(len(cat)),
        "epoch_jyear": [float(np.min(cat.epoch_jyear)), float(np.max(cat.epoch_jyear))] if len(cat) else [],
        "mag": [float(mag.min()), float(mag.max())] if mag.size else [],
        "n_parallax_positive": int(np.sum(cat.plx_mas > 0)),
    }


def cmd_info(path=None) -> dict:
    """Print a summary of a catalogue file; return it as a dict."""
    cat, index = open_catalog(path)
    if cat is None:  # a deep catalogue: what it is, not a pass over it
        s = {"name": index.name, "kind": index.kind, "form": index.form, "n_stars": len(index)}
        if index.form == "hats":
            s["partitions"] = len(index._partitions)
        print(f"{path}: {s['name']}, {s['kind']} columns in {s['form']}, {s['n_stars']} rows"
              + (f" in {s['partitions']} HEALPix partitions" if "partitions" in s else ""))
        return s
    s = catalog_summary(cat)
    path = Path(path) if path is not None else default_catalog_path()
    ep = "-".join(f"{e:g}" for e in sorted(set(s["epoch_jyear"])))
    mag = " to ".join(f"{m:.2f}" for m in s["mag"])
    print(f"{path}: {s['name']}, {s['n_stars']} stars, epoch J{ep}, mag {mag}, "
          f"{s['n_parallax_positive']} with positive parallax")
    return s


def check_cone(ra_deg, dec_deg, radius_deg) -> None:
    """Refuse a cone that names no place on the sky (PipelineError), rather than answering for another one."""
    for name, v in (("RA", ra_deg), ("Dec", dec_deg), ("radius", radius_deg)):
        if not np.isfinite(v):
            raise PipelineError(f"catalog query: {name} {v} is not a finite number")
    if not 0.0 <= ra_deg < 360.0:
        raise PipelineError(f"catalog query: RA {ra_deg} deg outside [0, 360)")
    if not -90.0 <= dec_deg <= 90.0:
        raise PipelineError(f"catalog query: Dec {dec_deg} deg outside [-90, 90]")
    if not 0.0 < radius_deg <= 180.0:
        raise PipelineError(f"catalog query: radius {radius_deg} deg outside (0, 180]")


def cmd_query(path, ra, dec, radius, mag_max=None, out=None) -> Catalog:
    """Cone query: print the stars (brightest first) or write them as CSV to ``out``.

    Parameters
    ----------
    path : path-like or None
        Catalogue .npz (None: the default).
    ra, dec, radius : float
        Cone centre (ICRS) and radius, degrees.
    mag_max : float, optional
        Faintest magnitude kept.
    out : path-like, optional
        CSV file with the Catalog column names (readable by ``catalog build --user``).

    Raises PipelineError for a centre off the sphere or a radius not in (0, 180] deg.
    """
    check_cone(ra, dec, radius)
    _, index = open_catalog(path)
    sel = index.cone(ra, dec, radius, mag_max)
    if out is not None:
        from astropy.table import Table

        from pipeline.files import write_file

        out = write_file(out, lambda p: Table({c: getattr(sel, c) for c in COLUMNS}).write(
            p, format="ascii.csv", overwrite=True))
        print(f"{out}: {len(sel)} stars")
    else:
        print(f"# {len(sel)} stars within {radius:g} deg of ({ra:g}, {dec:g})"
              + (f", mag <= {mag_max:g}" if mag_max is not None else ""))
        print(f"{'id':>8} {'ra_deg':>11} {'dec_deg':>11} {'mag':>7} {'bv':>6} {'plx_mas':>8}")
        for i in range(len(sel)):
            print(f"{sel.id[i]:>8d} {sel.ra_deg[i]:11.6f} {sel.dec_deg[i]:11.6f} "
                  f"{sel.mag[i]:7.3f} {sel.bv[i]:6.3f} {sel.plx_mas[i]:8.2f}")
    return sel


def _run_build(args) -> int:
    cmd_build(args.out, source=args.source, user=args.user, epoch=args.epoch)
    return 0


def _run_info(args) -> int:
    cmd_info(args.path)
    return 0


def _run_index(args) -> int:
    cmd_index(args.source, args.out, args.order)
    return 0


def _run_query(args) -> int:
    cmd_query(args.path, args.ra, args.dec, args.radius, args.mag_max, args.out)
    return 0


def add_catalog_parser(subparsers):
    """Register ``catalog build|info|query`` on an argparse sub-parsers object.

    Each leaf parser sets ``func(args) -> int``; the CLI calls
    ``args.func(args)`` and prints a :class:`PipelineError` as one line.
    Returns the ``catalog`` parser.
    """
    p = subparsers.add_parser("catalog", help="build, inspect or query the local star catalogue")
    sub = p.add_subparsers(dest="catalog_command", metavar="{build,info,query,index}")
    sub.required = True

    b = sub.add_parser("build", help="build the catalogue (Hipparcos-2 or a user's table)")
    b.add_argument("--out", default=None,
                   help=f"output .npz (default {default_catalog_path().relative_to(REPO)})")
    b.add_argument("--source", default=None, help="a hip2.dat other than the packaged one")
    b.add_argument("--user", default=None, help="a user's small catalogue (.csv, .ecsv, .fits, .parquet): the "
                                                "Catalog's names, Gaia's or Tycho-2's")
    b.add_argument("--epoch", type=float, default=None,
                   help="epoch of the user's positions, Julian years (if no epoch_jyear column)")
    b.set_defaults(func=_run_build)

    i = sub.add_parser("info", help="summarise a catalogue file")
    i.add_argument("path", nargs="?", default=None, help="catalogue .npz (default: the built one) or a deep one")
    i.set_defaults(func=_run_info)

    q = sub.add_parser("query", help="stars in a cone, brightest first")
    q.add_argument("ra", type=float, help="centre RA, deg (ICRS)")
    q.add_argument("dec", type=float, help="centre Dec, deg (ICRS)")
    q.add_argument("radius", type=float, help="radius, deg")
    q.add_argument("--mag-max", dest="mag_max", type=float, default=None, help="faintest magnitude")
    q.add_argument("--out", default=None, help="write the stars as CSV instead of printing")
    q.add_argument("--catalog", dest="path", default=None,
                   help="catalogue .npz (default: the built one) or a deep catalogue (docs/catalogs.md)")
    q.set_defaults(func=_run_query)

    x = sub.add_parser("index", help="a deep catalogue as a HEALPix-partitioned (HATS) directory")
    x.add_argument("source", help="Gaia extract or Tycho-2 (.csv, .fits, .parquet, a Parquet directory)")
    x.add_argument("--out", required=True, help="the HATS directory to write")
    x.add_argument("--order", type=int, default=3, choices=range(0, 10), metavar="K",
                   help="HEALPix order of the partitions (default 3: 768 pixels of 7.3 deg)")
    x.set_defaults(func=_run_index)
    return p


add_parser = add_catalog_parser  # the command pattern of pipeline/cli.py


def main(argv=None) -> int:
    """Stand-alone entry: ``python -m pipeline.catalog build|info|query ...``."""
    import argparse

    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] != ["catalog"]:
        argv = ["catalog"] + argv
    parser = argparse.ArgumentParser(prog="python -m pipeline")
    add_catalog_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except PipelineError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
