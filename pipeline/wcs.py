"""World coordinates for the rest of astronomy: a celestial FITS WCS fitted to the rigorous model.

plate-io.md: every reduced plate gets ``plate.wcs``, a FITS header (a
header-only FITS file, as astrometry.net writes them) with an ICRS WCS, TPV
by default, SIP on request, fitted to the rigorous model (inverse plate
model + ERFA's inverse chain, ``pipeline.directions``) on a dense grid over
the whole plate; its largest deviation from the model in ``WCSDEV`` (pixels,
or mm for a star list) and in solution.json's ``wcs`` block.

Pixel frame (plate-model.md): for a scan the WCS's pixel coordinates are the
scan's, FITS 1-based (pixel centre of 0-based column ``col`` at ``col + 1``);
``all_pix2world(col, row, 0)`` with 0-based coordinates. For a star list the
"pixel" axes are the plate coordinates in mm, 0-based origin at x = y = 0
(``CRPIX = 1`` there), and ``WCSDEV`` is in mm.

TPV (Calabretta et al., the wcslib convention): intermediate coordinates
``(x', y') = CD (p - CRPIX)`` degrees, then
``xi = sum PV1_k T_k(x', y')``, ``eta = sum PV2_k T_k(y', x')`` with the
monomials ``T`` in wcslib's order (1; x, y, r; x^2, xy, y^2; x^3 ..., r^3;
...), and the gnomonic projection about ``CRVAL``. We fit every monomial up
to the order and no radial ``r`` term. SIP: astropy's ``fit_wcs_from_points``.
"""
from __future__ import annotations

import io

import numpy as np
from astropy.io import fits

from pipeline import directions, places
from pipeline.plate_names import FITS_SUFFIXES, plate_suffix
from pipeline.star_columns import column_filled

TOLERANCE_PX = 0.05
STARLIST_TOLERANCE_MM = 0.05 * 0.025   # a star list has no pixel: 0.05 of a 25-um pixel (docs/spec-notes.md 13)
MAX_TPV_ORDER = 7        # wcslib's TPV goes to degree 7
GRID = 17                # fitting grid per axis: 289 points for 36 terms at most; the check grid lies between


def sky_context(oriented: directions.OrientedPlate):
    """The plate epoch's ERFA astrometry context: one Earth-orientation look-up for many transformations."""
    astrom, _ = places.astrometry_context(oriented.epoch, oriented.site, oriented.weather)
    return astrom


def plate_to_icrs(oriented: directions.OrientedPlate, x_mm, y_mm, astrom=None):
    """ICRS RA, Dec (deg) of plate coordinates at the plate epoch: the rigorous model, no errors.

    ``astrom``: :func:`sky_context` of the plate, when already at hand.
    """
    e = directions.plate_to_enu(np.asarray(x_mm, float), np.asarray(y_mm, float), oriented.params,
                                oriented.parity, oriented.R_cm, oriented.terms)
    az, alt = places.enu_to_azalt(e)
    return places.observed_to_icrs(az, alt, oriented.epoch, oriented.site, oriented.weather, astrom=astrom)


def icrs_to_plate(oriented: directions.OrientedPlate, ra_deg, dec_deg, astrom=None):
    """Plate coordinates (mm) of ICRS directions at the plate epoch: the rigorous forward model.

    ``astrom``: :func:`sky_context` of the plate, when already at hand.
    """
    az, alt = places.icrs_to_observed(ra_deg, dec_deg, oriented.epoch, oriented.site, oriented.weather,
                                      astrom=astrom)
    return oriented.project(places.enu_vectors(az, alt))


def _to_mm(oriented, px, py):
    return oriented.pixel_to_mm(px, py) if oriented.frame else (np.asarray(px, float), np.asarray(py, float))


def _to_px(oriented, x, y):
    return oriented.mm_to_pixel(x, y) if oriented.frame else (np.asarray(x, float), np.asarray(y, float))


def pixel_extent(oriented) -> tuple[np.ndarray, np.ndarray]:
    """0-based pixel limits (lo, hi) over the whole plate: the scan, or the plate format in mm."""
    if oriented.frame:
        n1, n2 = oriented.frame["naxis"]
        return np.array([0.0, 0.0]), np.array([n1 - 1.0, n2 - 1.0])
    h = np.asarray(oriented.half_format_mm, float)
    return -h, h


def gnomonic(ra_deg, dec_deg, ra0_deg, dec0_deg):
    """Standard coordinates (xi, eta) in degrees of directions about a tangent point (TAN)."""
    a, d = np.radians(ra_deg) - np.radians(ra0_deg), np.radians(dec_deg)
    d0 = np.radians(dec0_deg)
    cosc = np.sin(d0) * np.sin(d) + np.cos(d0) * np.cos(d) * np.cos(a)
    xi = np.cos(d) * np.sin(a) / cosc
    eta = (np.cos(d0) * np.sin(d) - np.sin(d0) * np.cos(d) * np.cos(a)) / cosc
    return np.degrees(xi), np.degrees(eta)


def tpv_terms(order: int):
    """(k, i, j) of the TPV monomials x^i y^j up to ``order``, wcslib's PV index k (radial r^n skipped)."""
    out, k = [], 0
    for n in range(order + 1):
        for j in range(n + 1):
            out.append((k, n - j, j))
            k += 1
        if n % 2 == 1:
            k += 1  # the radial term r^n
    return out


class _TPVFit:
    """TPV fits of every order on one grid: CD once, the monomials of the highest order once.

    ``terms`` of an order are a prefix of the highest order's, and the set of
    monomials is symmetric in x', y', so ``eta = sum PV2_k T_k(y', x')`` is a
    fit over the same columns as ``xi`` (its coefficient of x'^i y'^j is
    ``PV2`` of the term y'^i x'^j): one linear least-squares solve with two
    right-hand sides per order.
    """

    def __init__(self, u, v, xi, eta, max_order):
        self.cd = np.linalg.lstsq(np.c_[u, v], np.c_[xi, eta], rcond=None)[0].T
        xp, yp = self.cd @ np.vstack([u, v])
        self.s = max(np.abs(xp).max(), np.abs(yp).max(), 1e-12)
        self.terms = tpv_terms(max_order)
        self.X = self.design(xp, yp)
        self.sky = np.c_[xi, eta]
        self.index = {(i, j): c for c, (_, i, j) in enumerate(self.terms)}

    def design(self, xp, yp, dx=0, dy=0):
        """Monomials (x'/s)^i (y'/s)^j of every term, or their derivatives d/dx' (dx=1), d/dy' (dy=1)."""
        xs, ys = xp / self.s, yp / self.s
        cols = []
        for _, i, j in self.terms:
            f = (i if dx else 1) * (j if dy else 1) / self.s ** (dx + dy)
            cols.append(f * xs ** max(i - dx, 0) * ys ** max(j - dy, 0) if f else np.zeros_like(xs))
        return np.stack(cols, -1)

    def coefficients(self, order):
        """(m, 2) coefficients of the scaled monomials for xi and eta, the first m terms of ``order``."""
        m = len(tpv_terms(order))
        return np.linalg.lstsq(self.X[:, :m], self.sky, rcond=None)[0]

    def pv(self, order, coef):
        """(pv1, pv2) {k: c} of an order's coefficients (the scaling undone, eta's monomials transposed)."""
        terms = tpv_terms(order)
        pv1 = {k: coef[c, 0] * self.s ** -(i + j) for c, (k, i, j) in enumerate(terms)}
        pv2 = {k: coef[self.index[(j, i)], 1] * self.s ** -(i + j) for k, i, j in terms}
        return pv1, pv2

    def deviation_estimate(self, order, coef, u, v, xi, eta):
        """|pixel error| at points (u, v) with rigorous sky (xi, eta): the sky residual through the local Jacobian.

        The first order of the pixel round trip :func:`_deviation` measures
        (the residuals are microscopic), without building a WCS per order.
        """
        m = coef.shape[0]
        xp, yp = self.cd @ np.vstack([u, v])
        res = self.design(xp, yp)[:, :m] @ coef - np.c_[xi, eta]
        jx = self.design(xp, yp, dx=1)[:, :m] @ coef      # d(xi, eta)/dx'
        jy = self.design(xp, yp, dy=1)[:, :m] @ coef      # d(xi, eta)/dy'
        J = np.stack([jx, jy], -1) @ self.cd              # d(xi, eta)/d(u, v), (N, 2, 2)
        dp = np.linalg.solve(J, res[..., None])[..., 0]
        return np.hypot(dp[:, 0], dp[:, 1])


def _poly(u, v, order, lowest):
    pq = [(p, q) for p in range(order + 1) for q in range(order + 1 - p) if p + q >= lowest]
    return pq, np.stack([u**p * v**q for p, q in pq], -1)


def _fit_sip(u, v, xi, eta, order):
    """SIP of one order, linear least squares: (cd, A, B, AP, BP) with {(p, q): coefficient}.

    With ``(U, V) = CD0^-1 (xi, eta)`` fitted as ``M (u, v) + g(u, v)`` (g of
    orders >= 2), ``CD = CD0 M`` and the SIP polynomial ``f = M^-1 g``, exactly;
    the inverse AP, BP likewise from ``(U', V') = M (u, v) ...`` read backwards.
    """
    s = max(np.abs(u).max(), np.abs(v).max())
    cd0 = np.linalg.lstsq(np.c_[u, v], np.c_[xi, eta], rcond=None)[0].T
    U, V = np.linalg.solve(cd0, np.vstack([xi, eta]))
    pq, X = _poly(u / s, v / s, order, 1)
    cU, cV = (np.linalg.lstsq(X, t / s, rcond=None)[0] for t in (U, V))
    lin = [pq.index((1, 0)), pq.index((0, 1))]
    M = np.array([[cU[lin[0]], cU[lin[1]]], [cV[lin[0]], cV[lin[1]]]])
    hi = [k for k, t in enumerate(pq) if sum(t) >= 2]
    g = np.linalg.solve(M, np.vstack([cU[hi], cV[hi]]))
    sc = np.array([s ** (1 - sum(pq[k])) for k in hi])
    A = {pq[k]: c for k, c in zip(hi, g[0] * sc)}
    B = {pq[k]: c for k, c in zip(hi, g[1] * sc)}
    cd = cd0 @ M
    # inverse: from the intermediate pixel offsets (u + f) back to (u, v)
    Ui, Vi = np.linalg.solve(cd, np.vstack([xi, eta]))
    pq2, X2 = _poly(Ui / s, Vi / s, order, 1)
    cu, cv = (np.linalg.lstsq(X2, (t - T) / s, rcond=None)[0] for t, T in ((u, Ui), (v, Vi)))
    sc2 = np.array([s ** (1 - sum(t)) for t in pq2])
    AP = {t: c for t, c in zip(pq2, cu * sc2)}
    BP = {t: c for t, c in zip(pq2, cv * sc2)}
    return cd, A, B, AP, BP


def _linear_header(ctype, ra0, dec0, crpix, cd) -> fits.Header:
    """The keywords a SIP and a TPV header share: projection type, reference point and CD matrix."""
    h = fits.Header()
    h["WCSAXES"] = 2
    h["CTYPE1"], h["CTYPE2"] = ctype
    h["CUNIT1"], h["CUNIT2"] = "deg", "deg"
    h["CRVAL1"], h["CRVAL2"] = float(ra0), float(dec0)
    h["CRPIX1"], h["CRPIX2"] = float(crpix[0]), float(crpix[1])
    for i in range(2):
        for j in range(2):
            h[f"CD{i + 1}_{j + 1}"] = float(cd[i, j])
    h["RADESYS"] = "ICRS"
    return h


def _sip_header(ra0, dec0, crpix, cd, A, B, AP, BP, order) -> fits.Header:
    h = _linear_header(("RA---TAN-SIP", "DEC--TAN-SIP"), ra0, dec0, crpix, cd)
    for name, coef in (("A", A), ("B", B), ("AP", AP), ("BP", BP)):
        h[f"{name}_ORDER"] = order
        for (p, q), c in sorted(coef.items()):
            h[f"{name}_{p}_{q}"] = float(c)
    return h


def _tpv_header(ra0, dec0, crpix, cd, pv1, pv2) -> fits.Header:
    h = _linear_header(("RA---TPV", "DEC--TPV"), ra0, dec0, crpix, cd)
    for ax, pv in ((1, pv1), (2, pv2)):
        for k, c in sorted(pv.items()):
            h[f"PV{ax}_{k}"] = float(c)
    return h


def _deviation(oriented, w, px, py, astrom=None):
    """|WCS pixel - rigorous pixel| of the WCS's sky places of pixels (px, py): pixels (mm for star lists)."""
    ra, dec = w.all_pix2world(px, py, 0)
    x, y = icrs_to_plate(oriented, ra, dec, astrom)
    qx, qy = _to_px(oriented, x, y)
    return np.hypot(qx - px, qy - py)


def _grids(lo, hi, grid):
    """The fitting grid (``grid`` nodes per axis) and the check grid (its midpoints and the edges), flattened."""
    ax = [np.linspace(lo[k], hi[k], grid) for k in (0, 1)]
    check = [np.r_[(a[:-1] + a[1:]) / 2, a[0], a[-1]] for a in ax]
    return [g.ravel() for g in np.meshgrid(*ax)], [g.ravel() for g in np.meshgrid(*check)]


def fit_wcs(oriented: directions.OrientedPlate, *, kind="TPV", order=None, grid=GRID):
    """A celestial WCS of the plate fitted to the rigorous model: (astropy WCS, fits.Header, info dict).

    ``order`` fixes the polynomial order (TPV up to 7, SIP any); by default the
    lowest order from 3 whose largest deviation over a check grid between
    the fitting points is below a fifth of the tolerance, else the highest.
    A TPV order is tried on the fit's own polynomial first (its sky residual
    at the check points through its Jacobian); the WCS is built, and its
    deviation measured through astropy, only for the order that passes.
    """
    from astropy.wcs import WCS

    kind = kind.upper()
    if kind not in ("TPV", "SIP"):
        raise ValueError(f"WCS kind must be TPV or SIP, got {kind!r}")
    astrom = sky_context(oriented)
    lo, hi = pixel_extent(oriented)
    (px, py), (kx, ky) = _grids(lo, hi, grid)
    # the rigorous sky of the fitting and the check points in one pass of the inverse chain
    ra, dec = plate_to_icrs(oriented, *_to_mm(oriented, np.r_[px, kx], np.r_[py, ky]), astrom)
    # tangent point: the sky at the plate centre (x = y = 0 mm)
    ra0, dec0 = (float(np.squeeze(v)) for v in plate_to_icrs(oriented, 0.0, 0.0, astrom))
    c0 = np.asarray(_to_px(oriented, 0.0, 0.0), float)
    xi, eta = gnomonic(ra, dec, ra0, dec0)
    n_fit = len(px)
    u, v, ku, kv = px - c0[0], py - c0[1], kx - c0[0], ky - c0[1]
    orders = [order] if order else list(range(3, (MAX_TPV_ORDER if kind == "TPV" else 7) + 1))
    unit = "px" if oriented.frame else "mm"
    tol = TOLERANCE_PX if oriented.frame else STARLIST_TOLERANCE_MM
    tpv = _TPVFit(u, v, xi[:n_fit], eta[:n_fit], max(orders)) if kind == "TPV" else None
    for n in orders:
        if kind == "TPV":
            coef = tpv.coefficients(n)
            last = n == orders[-1]
            if not last and tpv.deviation_estimate(n, coef, ku, kv, xi[n_fit:], eta[n_fit:]).max() >= tol / 5:
                continue
            header = _tpv_header(ra0, dec0, c0 + 1.0, tpv.cd, *tpv.pv(n, coef))
        else:
            header = _sip_header(ra0, dec0, c0 + 1.0, *_fit_sip(u, v, xi[:n_fit], eta[:n_fit], n), n)
        w = WCS(header)
        dev = _deviation(oriented, w, kx, ky, astrom)
        if dev.max() < tol / 5:
            break
    dev_max = float(dev.max())
    header["WCSDEV"] = (dev_max, f"[{unit}] largest deviation from the rigorous model")
    header["WCSORDER"] = (n, "polynomial order of the distortion")
    header["DATE-OBS"] = oriented.epoch.utc.isot
    header["MJD-OBS"] = float(oriented.epoch.utc.mjd)
    if oriented.frame:
        header["IMAGEW"], header["IMAGEH"] = oriented.frame["naxis"]
    info = {"ctype": kind, "order": int(n), f"max_deviation_{unit}": dev_max,
            f"rms_deviation_{unit}": float(np.sqrt(np.mean(dev**2))), "ok": bool(dev_max < tol),
            "tolerance": tol, "unit": unit, "crval_deg": [ra0, dec0], "grid": grid,
            "deviation_map": _deviation_map(oriented, w, lo, hi, unit, astrom)}
    if not oriented.frame:
        info["tolerance_note"] = "star list: WCSDEV in mm; tolerance 0.05 px of 25 um (1.25 um)"
    return w, header, info


def _deviation_map(oriented, w, lo, hi, unit, astrom=None, n=15):
    """The deviation on a coarse grid, for the report's map: {x, y, dev, unit} (rows along y)."""
    gx, gy = np.linspace(lo[0], hi[0], n), np.linspace(lo[1], hi[1], n)
    X, Y = np.meshgrid(gx, gy)
    d = _deviation(oriented, w, X.ravel(), Y.ravel(), astrom).reshape(X.shape)
    return {"x": gx.tolist(), "y": gy.tolist(), "dev": d.tolist(), "unit": unit,
            "frame": "pixel (0-based)" if unit == "px" else "plate mm"}


_STRUCTURE = ("SIMPLE", "XTENSION", "BITPIX", "NAXIS", "EXTEND", "PCOUNT", "GCOUNT", "GROUPS", "END")


def header_bytes(header: fits.Header) -> bytes:
    """A header-only FITS file (NAXIS = 0) holding ``header``.

    A header without structural keywords (a fitted WCS) is joined from its
    cards' images, which astropy formatted once already: the same bytes as
    through a PrimaryHDU, without re-verifying every card twice.
    """
    if not any(k.startswith(_STRUCTURE) for k in header.keys()):
        lead = fits.PrimaryHDU().header
        text = "".join(c.image for c in lead.cards) + "".join(c.image for c in header.cards) + "END".ljust(80)
        return text.ljust(-(-len(text) // 2880) * 2880).encode("ascii")
    hdu = fits.PrimaryHDU()
    hdu.header.update(header)
    buf = io.BytesIO()
    hdu.writeto(buf)
    return buf.getvalue()


def merged_header(scan_header: fits.Header, wcs_header: fits.Header) -> fits.Header:
    """A copy of a scan's header with the WCS merged in (any earlier celestial WCS keywords replaced)."""
    h = scan_header.copy()
    stale = ("CTYPE", "CUNIT", "CRVAL", "CRPIX", "CDELT", "CD1_", "CD2_", "PC1_", "PC2_", "PV1_", "PV2_", "A_",
             "B_", "AP_", "BP_", "LONPOLE", "LATPOLE", "RADESYS", "EQUINOX", "WCSAXES")
    for key in list(h.keys()):
        # a header-only file carries no data: its scaling keywords would describe nothing
        if key.startswith(stale) or key in ("BZERO", "BSCALE", "BLANK", "BUNIT", "DATAMIN", "DATAMAX"):
            del h[key]
    for card in wcs_header.cards:
        if card.keyword not in ("DATE-OBS", "MJD-OBS") or card.keyword not in h:
            h[card.keyword] = (card.value, card.comment)
    return h


# --------------------------------------------------------------------------------------------
# DS9 regions
# --------------------------------------------------------------------------------------------

REGION_COLOURS = {"identified": "green", "rejected": "red", "unmatched": "yellow"}


def ds9_regions(stars, oriented: directions.OrientedPlate, radius_px: float = 6.0) -> str:
    """A DS9 region file of the detections: identified (used), rejected, unmatched in three colours.

    Scans in image coordinates (1-based), star lists in ICRS (their measured places).
    """
    matched = np.asarray(stars["matched"], bool) if "matched" in stars.colnames else np.zeros(len(stars), bool)
    rejected = np.asarray(stars["rejected"], bool) if "rejected" in stars.colnames else np.zeros(len(stars), bool)
    cls = np.where(~matched, "unmatched", np.where(rejected, "rejected", "identified"))
    lines = ["# Region file format: DS9 version 4.1",
             # no ';' in a comment: DS9's and the regions package's parsers take it for the end of a region
             "# green: identified and used, red: identified and rejected by data snooping, yellow: not identified",
             'global font="helvetica 9 normal" width=1']
    ids = np.asarray(stars["id"]) if "id" in stars.colnames else np.arange(len(stars))
    cid = column_filled(stars, "catalog_id", -1)
    if oriented.frame:
        lines.append("image")
        col, row = oriented.mm_to_pixel(np.asarray(stars["x_mm"], float), np.asarray(stars["y_mm"], float))
        for c, r, k, i, j in zip(col, row, cls, ids, cid):
            text = f" text={{{j}}}" if j >= 0 else ""
            lines.append(f"circle({c + 1:.3f},{r + 1:.3f},{radius_px}) # color={REGION_COLOURS[k]}{text} "
                         f"tag={{{k}}} tag={{det {i}}}")
    else:
        lines.append("icrs")
        ra, dec = np.asarray(stars["ra_deg"], float), np.asarray(stars["dec_deg"], float)
        r_arcsec = 2 * radius_px * 0.025 / oriented.params[3] * directions.RAD2AS
        for a, d, k, i, j in zip(ra, dec, cls, ids, cid):
            text = f" text={{{j}}}" if j >= 0 else ""
            lines.append(f'circle({a:.7f},{d:.7f},{r_arcsec:.2f}") # color={REGION_COLOURS[k]}{text} '
                         f"tag={{{k}}} tag={{det {i}}}")
    return "\n".join(lines) + "\n"


def reduction_files(solution: dict, stars, kind="TPV", scan_header_too=False) -> tuple[dict, dict, list]:
    """The WCS outputs of a reduction: ({file name: bytes or text}, solution.json's ``wcs`` block, warnings).

    ``plate.wcs`` (header-only FITS) and ``stars.reg`` (DS9); with
    ``scan_header_too`` and a FITS scan also ``<stem>.wcs.hdr``, the scan's
    header with the WCS merged in. The reduction writer writes them beside
    solution.json. ``solution`` is read, not changed.
    """
    kind = kind.upper()
    oriented = directions.from_solution(solution)
    try:
        _, header, info = fit_wcs(oriented, kind=kind)
    except (np.linalg.LinAlgError, ValueError) as exc:
        # a plate reduced without its WCS is worth more than no reduction at all
        return ({"stars.reg": ds9_regions(stars, oriented)},
                {"ctype": kind, "ok": False, "error": f"{type(exc).__name__}: {exc}"},
                [f"no WCS could be fitted: {exc}"])
    info["file"] = "plate.wcs"
    warnings = [] if info["ok"] else [
        f"WCS deviates from the rigorous model by {info['max_deviation_' + info['unit']]:.3g} "
        f"{info['unit']} (over the {info['tolerance']:.3g} tolerance)"]
    files = {"plate.wcs": header_bytes(header), "stars.reg": ds9_regions(stars, oriented)}
    src = str(solution.get("source", ""))
    if scan_header_too and oriented.frame and plate_suffix(src) in FITS_SUFFIXES:
        from pipeline.plate_names import plate_stem

        files[f"{plate_stem(src)}.wcs.hdr"] = header_bytes(merged_header(scan_header(src), header))
    return files, info, warnings


__all__ = ["fit_wcs", "reduction_files", "ds9_regions", "merged_header", "header_bytes", "plate_to_icrs",
           "icrs_to_plate", "gnomonic", "tpv_terms", "add_parser", "run"]


# --------------------------------------------------------------------------------------------
# The command: python -m pipeline wcs REDUCTION [--sip] [--order N] [--write-wcs-header] [--out FILE]
# --------------------------------------------------------------------------------------------

def scan_header(source) -> fits.Header:
    """The header of a FITS scan's image HDU (primary, or the first image extension), read only."""
    from pipeline.errors import PlateError

    try:
        with fits.open(source, memmap=True) as hdul:
            for hdu in hdul:
                if hdu.is_image and hdu.header.get("NAXIS", 0) >= 2:
                    return hdu.header.copy()
    except OSError as exc:
        raise PlateError(source, f"cannot read the scan's header: {exc}") from None
    raise PlateError(source, "no image HDU in the scan")


def add_parser(subparsers):
    """Register ``wcs REDUCTION``: a WCS of a reduced plate (SIP on request), the scan's header merged."""
    p = subparsers.add_parser("wcs", help="celestial WCS of a reduced plate (TPV or SIP), scan header with it",
                              description="Fit a FITS WCS to a reduction's rigorous model (plate-io.md).")
    p.add_argument("reduction", metavar="REDUCTION", help="a plate's reduction folder (with solution.json)")
    p.add_argument("--sip", action="store_true", help="SIP instead of TPV")
    p.add_argument("--order", type=int, help="polynomial order (default: the lowest that fits)")
    p.add_argument("--out", help="WCS file (default REDUCTION/plate.wcs, REDUCTION/plate-sip.wcs with --sip)")
    p.add_argument("--write-wcs-header", action="store_true",
                   help="also write a copy of the scan's header with the WCS merged in, REDUCTION/<stem>.wcs.hdr "
                        "(a header-only FITS file; the scan itself is never touched)")
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    from pathlib import Path

    from pipeline.errors import PipelineError
    from pipeline.measure import load_reduction
    from pipeline.plate_names import plate_stem

    oriented, sol = load_reduction(args.reduction)
    kind = "SIP" if args.sip else "TPV"
    if args.order is not None and not (1 <= args.order <= (MAX_TPV_ORDER if kind == "TPV" else 9)):
        raise PipelineError(f"--order {args.order} outside 1..{MAX_TPV_ORDER if kind == 'TPV' else 9} for {kind}")
    _, header, info = fit_wcs(oriented, kind=kind, order=args.order)
    from pipeline.files import write_files
    from pipeline.paths import check_outputs, plate_source

    folder = Path(args.reduction)
    source = plate_source(sol, folder)  # wherever wcs runs from
    suffix = "-sip" if args.sip else ""  # the SIP files beside the TPV ones, never over them
    out = Path(args.out) if args.out else folder / f"plate{suffix}.wcs"
    outputs = {out: header_bytes(header)}
    if args.write_wcs_header:
        if not oriented.frame or plate_suffix(str(source)) not in FITS_SUFFIXES:
            raise PipelineError(f"{args.reduction}: --write-wcs-header needs a reduction of a FITS scan")
        merged = merged_header(scan_header(source), header)
        outputs[folder / f"{plate_stem(source)}{suffix}.wcs.hdr"] = header_bytes(merged)
    own = [folder / n for n in ("plate.wcs", "plate-sip.wcs", f"{plate_stem(source)}.wcs.hdr",
                                f"{plate_stem(source)}-sip.wcs.hdr")]
    check_outputs(list(outputs), [source], own=own)
    write_files(outputs)   # the WCS and its merged header as one
    unit = info["unit"]
    print(f"{out}: {kind} order {info['order']}, largest deviation {info['max_deviation_' + unit]:.2e} {unit}"
          f"{'' if info['ok'] else ' (over the tolerance)'}")
    for path in list(outputs)[1:]:
        print(path)
    return 0
