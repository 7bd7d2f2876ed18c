"""What every column of a reduction's star table (stars.ecsv) is: its unit and a description in words.

One table here, applied just before the table is written (``describe``), so
that a user who opens stars.ecsv in TOPCAT or astropy finds a unit and a
sentence on every column, and the plate's epoch and camera in its meta. A
column not listed keeps whatever it had (and a test lists those).

A value that is none (an unmatched star's catalogue id, its catalogue place) is a masked value in the file
and -1 or NaN in memory: :func:`masked` before writing, :func:`read_stars` to read.
"""
from __future__ import annotations

# name: (unit, or "" for a dimensionless number, a flag or a count; description)
COLUMNS = {
    "id": ("", "the detection's number in the star list (its row from 1) or on the scan"),
    "x_mm": ("mm", "measured plate coordinate x (plate frame, origin at the scan centre)"),
    "y_mm": ("mm", "measured plate coordinate y"),
    "flux": ("", "the detection's flux, in the star list's or the detector's own units"),
    "sigma_x_um": ("um", "a-priori standard error of x: the list's, the camera's, a 2 um weight unit (a list "
                         "without errors, see solution errors.source) or the detector's formal one"),
    "sigma_y_um": ("um", "a-priori standard error of y, as sigma_x_um"),
    "sigma_model_x_um": ("um", "the standard error of x the adjustment used (a scan's error model applied)"),
    "sigma_model_y_um": ("um", "the standard error of y the adjustment used"),
    "corr_xy": ("", "correlation of the x and y errors (an elongated image), formal"),
    "corr_model_xy": ("", "correlation of the x and y errors the adjustment used"),
    "matched": ("", "true where the detection is identified with a catalogue star"),
    "catalog_id": ("", "the catalogue star's id (Hipparcos number by default); empty (masked) where unmatched"),
    "mag": ("mag", "the catalogue star's magnitude in the emulsion's band (m = Hp + colour_coeff (B-V) + zero_mag)"),
    "az_deg": ("deg", "the catalogue star's observed azimuth at the epoch (north through east, refraction included)"),
    "alt_deg": ("deg", "the catalogue star's observed altitude at the epoch (refraction included)"),
    "tau_deg": ("deg", "axis angle tau: the angle between the star's observed direction and the camera axis"),
    "x_calc_mm": ("mm", "the plate coordinate x the adjusted model computes for the catalogue star"),
    "y_calc_mm": ("mm", "the plate coordinate y the adjusted model computes"),
    "vx_um": ("um", "residual in x, measured minus computed"),
    "vy_um": ("um", "residual in y, measured minus computed"),
    "wx": ("", "standardised residual in x (residual over its own standard error, redundancy included)"),
    "wy": ("", "standardised residual in y"),
    "redundancy_x": ("", "redundancy number of x (its share of the degrees of freedom, 0..1)"),
    "redundancy_y": ("", "redundancy number of y"),
    "weight_x": ("1/um2", "weight of x in the adjustment, 1 / sigma^2"),
    "weight_y": ("1/um2", "weight of y in the adjustment"),
    "used": ("", "true where the star entered the adjustment"),
    "rejected": ("", "true where data snooping removed the star from the adjustment"),
    "ra_deg": ("deg", "measured ICRS right ascension of the detection: the catalogue place a star imaged there "
                      "at that epoch would have"),
    "dec_deg": ("deg", "measured ICRS declination of the detection"),
    "sigma_ra_cosdec": ("arcsec", "standard error of ra cos(dec): the detection's own and the plate's "
                                  "orientation part together"),
    "sigma_dec": ("arcsec", "standard error of dec, both parts together"),
    "corr_ra_dec": ("", "correlation of the ra cos(dec) and dec errors"),
    "cat_ra_deg": ("deg", "the matched catalogue star's ICRS right ascension carried to the epoch "
                          "(proper motion applied)"),
    "cat_dec_deg": ("deg", "the matched catalogue star's ICRS declination carried to the epoch"),
    "col": ("pix", "scan column of the centroid (0-based, pixel centres at integers)"),
    "row": ("pix", "scan row of the centroid (0-based)"),
    "peak": ("", "fitted peak above the local sky, raw image units (extrapolated for saturated images)"),
    "fwhm_px": ("pix", "full width at half maximum of the fitted image"),
    "ellipticity": ("", "1 - b/a of the fitted image"),
    "theta_deg": ("deg", "position angle of the image's major axis"),
    "background": ("", "local sky at the star, raw image units"),
    "snr": ("", "signal-to-noise ratio of the detection"),
    "flags": ("", "bit flags of the detection (meta flag_bits names them)"),
    "saturated": ("", "true where the image's core is saturated"),
    "disc_confusion_um": ("um", "a saturated disc's confusion error from the catalogue's stars inside it, per "
                                "coordinate; sigma_x_um and sigma_y_um are at least this (solution disc_confusion)"),
    "blended": ("", "true where the image is blended with a neighbour"),
    "edge": ("", "true where the image touches the edge of the exposed area or the scan"),
    "artefact": ("", "true where the image is no star image (dust, hair, scratch, plate edge)"),
    "t_s": ("s", "the image's epoch, seconds after DATE-OBS (a fixed camera's dash: mid-opening)"),
    "trail": ("", "the star trail the image belongs to (empty: none)"),
    "opening": ("", "0-based index of the shutter opening that made the dash (empty: none)"),
    "assignment": ("", "how the dash's opening was told (assigned, or why it was left out)"),
    "left_out": ("", "true where the dash was left out of the reduction (its opening not told with confidence)"),
    "opening_by": ("", "what told the dash's opening: the adjusted model, the trail's geometry, or none"),
    "orientation_set": ("", "the orientation set of the image (empty: none)"),
    "vx_set_um": ("um", "residual in x with the image's own orientation set"),
    "vy_set_um": ("um", "residual in y with the image's own orientation set"),
}

META_KEYS = ("PLATE", "CAMERA", "DATE-OBS", "MJD-OBS")


def apply_columns(table, columns: dict = COLUMNS) -> None:
    """Units (where a column has none) and descriptions of ``columns`` (name -> (unit, words)) onto the
    table's columns of those names, in place."""
    for name in table.colnames:
        spec = columns.get(name)
        if spec is None:
            continue
        unit, text = spec
        if unit and table[name].unit is None:
            table[name].unit = unit
        table[name].description = text


def epoch_meta(epoch_utc: str) -> dict:
    """A table's epoch as FITS says it: DATE-OBS (ISO 8601, UTC) and MJD-OBS (days)."""
    from astropy.time import Time

    t = Time(epoch_utc, scale="utc")
    return {"DATE-OBS": t.isot, "MJD-OBS": float(t.mjd)}


def describe(table, solution: dict, columns: dict = COLUMNS) -> None:
    """Units, descriptions (``columns``: name -> (unit, words)) and the plate's identity into a table of a
    reduction (its stars, or the directions measured on it), in place."""
    apply_columns(table, columns)
    table.meta.update({"PLATE": solution["plate"], "CAMERA": solution["camera"], **epoch_meta(solution["epoch_utc"])})


def table_of(columns, meta: dict | None = None):
    """A Table of ``columns``, each ``(name, values, unit or "", words)``; a None or "" value masked (a CSV's
    empty field, a design's undetermined unknown). The described twin (ECSV) of a CSV the pipeline writes."""
    import numpy as np
    from astropy.table import MaskedColumn, Table

    t = Table(meta=dict(meta or {}))
    for name, values, unit, words in columns:
        values = list(values)
        none = np.array([v is None or (isinstance(v, str) and v == "") for v in values], bool)
        some = next((v for v, n in zip(values, none) if not n), next((v for v in values if v is not None), 0.0))
        fill = "" if isinstance(some, str) else False if isinstance(some, (bool, np.bool_)) else \
            0 if isinstance(some, (int, np.integer)) else np.nan
        t[name] = MaskedColumn([fill if n else v for v, n in zip(values, none)], mask=none, unit=unit or None,
                               description=words)
    return t


def ecsv_text(table) -> str:
    """The ECSV text of a table."""
    import io

    buf = io.StringIO()
    table.write(buf, format="ascii.ecsv")
    return buf.getvalue()


# ---------------------------------------------------------------------------------------------- "none" values
# In memory a star table says "none" as the stages compute it: -1 in an integer id column, NaN in a float one.
# A file says it with a masked (empty) value, which TOPCAT, astropy and a database take for what it is; ECSV
# reads a masked value back as 0, so every reader goes through :func:`read_stars` (or :func:`matched_mask`,
# :func:`column_filled` for a table from elsewhere) and never compares a raw column.

#: Integer columns whose -1 means "none" (an unmatched star's catalogue id, a dash without trail, ...).
SENTINELS = {"catalog_id": -1, "trail": -1, "opening": -1, "orientation_set": -1}


def none_mask(name: str, data):
    """Where a column's value is a "none": the sentinel of a :data:`SENTINELS` integer column, a float that is
    not finite; None for a column that has no "none" value."""
    import numpy as np

    data = np.asarray(data)
    if name in SENTINELS and data.dtype.kind in "iu":
        return data == SENTINELS[name]
    if data.dtype.kind == "f":
        return ~np.isfinite(data)
    return None


def masked(table):
    """A copy of a table (sharing its data) whose "none" values are masked: the form every file is written in."""
    import numpy as np
    from astropy.table import MaskedColumn

    t = table.copy(copy_data=False)
    for name in t.colnames:
        col = t[name]
        none = none_mask(name, col)
        if none is None or not none.any():
            continue
        old = getattr(col, "mask", None)
        mask = none | (np.asarray(old, bool) if old is not None else False)
        t[name] = MaskedColumn(np.asarray(col), mask=mask, unit=col.unit, description=col.description,
                               format=col.format, meta=col.meta)
    return t


def masked_ecsv_text(table) -> str:
    """ECSV text of ``table`` with its "none" values masked (:func:`masked`): astropy's own file, made fast.

    astropy writes a masked column one element at a time through numpy.ma (0.5 CPU s for a 1,700-star
    table, five times the same table unmasked: more than the plate's whole reduction). Where every
    column is one-dimensional and numeric or boolean, each value is one space-free token, so the
    unmasked table is written and the masked cells' tokens replaced by astropy's empty value ``""``;
    the header is the same (ECSV's header does not tell a masked column from a plain one). Other tables
    go through astropy's masked writing.
    """
    import io

    import numpy as np

    t = masked(table)
    cells = {name: np.asarray(t[name].mask, bool) for name in t.colnames if getattr(t[name], "mask", None) is not None}
    simple = all(t[n].ndim == 1 and t[n].dtype.kind in "biuf" for n in t.colnames)
    out = io.StringIO()
    if not simple or not any(m.any() for m in cells.values()) or len(t) == 0:
        t.write(out, format="ascii.ecsv")
        return out.getvalue()
    table.write(out, format="ascii.ecsv")
    text = out.getvalue()
    lines = text.split("\n")
    first = next(i for i, line in enumerate(lines) if not line.startswith("#")) + 1   # the column names' row
    rows = lines[first:first + len(t)]
    tokens = np.array([r.split(" ") for r in rows], dtype=object)
    if tokens.shape != (len(t), len(t.colnames)):   # a token with a space after all: astropy's own way
        out = io.StringIO()
        t.write(out, format="ascii.ecsv")
        return out.getvalue()
    for j, name in enumerate(t.colnames):
        if name in cells:
            tokens[cells[name], j] = '""'
    lines[first:first + len(t)] = [" ".join(r) for r in tokens]
    return "\n".join(lines)


def filled(table):
    """The table in memory's form, in place (and returned): a masked value of an integer column of
    :data:`SENTINELS` its -1, of a float column NaN, of a text column ""; other masked columns stay masked."""
    import numpy as np
    from astropy.table import Column

    for name in table.colnames:
        col = table[name]
        mask = getattr(col, "mask", None)
        if mask is None:
            continue
        kind = col.dtype.kind
        fill = SENTINELS[name] if name in SENTINELS and kind in "iu" else np.nan if kind == "f" else \
            "" if kind in "US" else None
        if fill is None and not np.any(mask):
            fill = 0                      # nothing masked: a plain column
        if fill is None:
            continue
        table[name] = Column(col.filled(fill), unit=col.unit, description=col.description, format=col.format,
                             meta=col.meta)
    return table


def read_stars(path, what: str = "star table"):
    """A star table the pipeline wrote (stars.ecsv, a truth or pass table), in memory's form (:func:`filled`);
    a missing or unreadable file: one line naming it."""
    from pathlib import Path

    from astropy.table import Table

    from pipeline.errors import PipelineError

    if not Path(path).is_file():
        raise PipelineError(f"{path}: no {what}")
    try:
        table = Table.read(path, format="ascii.ecsv")
    except Exception as exc:  # astropy raises many kinds on a damaged table
        raise PipelineError(f"{path}: unreadable {what} ({exc})") from None
    return filled(table)


def column_filled(table, name: str, fill, dtype=None):
    """A column as a plain array, its masked values (if any) ``fill``; ``fill`` everywhere when there is no
    such column."""
    import numpy as np

    if name not in table.colnames:
        return np.full(len(table), fill, dtype)
    col = table[name]
    data = np.ma.filled(col, fill) if getattr(col, "mask", None) is not None else np.asarray(col)
    return np.asarray(data, dtype)


def matched_mask(table):
    """Where a detection is identified with a catalogue star: a ``catalog_id`` neither masked nor -1."""
    return column_filled(table, "catalog_id", -1, "int64") >= 0
