"""One number format per quantity, the same in every report (the Jinja filters of pipeline/templates).

Every report shows a quantity the same way and in the unit a reader thinks
in (plate-model.md, "Units in reports"):

=====================  ==========================================  ===========================
quantity               format                                      example
=====================  ==========================================  ===========================
camera constant        value in mm to the error's 2nd digit,        ``304.512345 mm ± 0.027 um``
                       error in um
principal point        as c                                        ``0.02421 mm ± 0.10 um``
angles                 value in deg to the error's 2nd digit,       ``191.87213° ± 0.22″``
                       error in arcsec
residuals, distortion  um, 3 significant digits, at most 3 decimals ``0.447 um``
coefficients           value to the 2nd significant digit of its    ``1.0025e-2 ± 1.3e-4``
                       std, std to 2 significant digits
p-values               2 significant digits, powers of ten below    ``0.66``, ``3.2 × 10⁻⁵``
                       0.001
t, chi2                2 decimals (t), 1 decimal (chi2)             ``3.41``
counts                 integers with thousands separated            ``2,020``
correlations           signed, 3 decimals                          ``+0.559``
=====================  ==========================================  ===========================

The functions return plain strings (Jinja escapes them; powers of ten are
written with Unicode superscripts). ``None`` and non-finite values print as
an en dash.
"""
from __future__ import annotations

import math
import re

DASH = "–"
ARCSEC_PER_DEG = 3600.0
UM_PER_MM = 1000.0
_SUP = str.maketrans("-0123456789", "⁻⁰¹²³⁴⁵⁶⁷⁸⁹")


def _finite(v) -> bool:
    try:
        return v is not None and not isinstance(v, bool) and math.isfinite(float(v))
    except (TypeError, ValueError):
        return False


def sig(v, digits: int = 2) -> str:
    """``v`` to ``digits`` significant digits, fixed notation between 1e-3 and 1e5, else ``a.b × 10ⁿ``."""
    if not _finite(v):
        return DASH
    v = float(v)
    if v == 0:
        return "0"
    e = math.floor(math.log10(abs(v)))
    if -3 <= e < 5:
        dec = max(0, digits - 1 - e)
        return f"{v:.{dec}f}"
    m = v / 10.0**e
    if round(abs(m), digits - 1) >= 10:
        m, e = m / 10, e + 1
    return f"{m:.{digits - 1}f} × 10{str(e).translate(_SUP)}"


def decimals_for(std, digits: int = 2) -> int:
    """Decimals that show ``std`` to ``digits`` significant digits (0 for a std of 10**(digits-1) or more)."""
    if not _finite(std) or float(std) <= 0:
        return 6
    return max(0, digits - 1 - math.floor(math.log10(abs(float(std)))))


def fixed_to(v, std, digits: int = 2, min_decimals: int = 0) -> str:
    """``v`` in fixed notation to the decimal of the ``digits``-th significant digit of ``std``."""
    if not _finite(v):
        return DASH
    return f"{float(v):.{max(min_decimals, decimals_for(std, digits))}f}"


def std(s) -> str:
    """A standard error: 2 significant digits."""
    return sig(s, 2)


def coefficient(v, s=None) -> str:
    """A coefficient with its meaningful digits given its std (alone when ``s`` is missing: 4 digits).

    The value is written as mantissa and the power of ten of the value, the
    mantissa to the std's second significant digit; a coefficient not
    different from zero (|v| < s) is written to the std's power.
    """
    if not _finite(v):
        return DASH
    v = float(v)
    if not _finite(s) or float(s) <= 0:
        return sig(v, 4)
    s = float(s)
    ref = max(abs(v), s)
    e = math.floor(math.log10(ref))
    if -3 <= e < 5:
        return fixed_to(v, s)
    scale = 10.0**e
    dec = decimals_for(s / scale)
    return f"{v / scale:.{dec}f} × 10{str(e).translate(_SUP)}"


def coefficient_pm(v, s) -> str:
    """``coefficient ± std`` in one string (same power of ten for both)."""
    if not _finite(v):
        return DASH
    if not _finite(s) or float(s) <= 0:
        return coefficient(v)
    v, s = float(v), float(s)
    e = math.floor(math.log10(max(abs(v), s)))
    if -3 <= e < 5:
        dec = decimals_for(s)
        return f"{v:.{dec}f} ± {s:.{dec}f}"
    scale = 10.0**e
    dec = decimals_for(s / scale)
    return f"({v / scale:.{dec}f} ± {s / scale:.{dec}f}) × 10{str(e).translate(_SUP)}"


def um(v) -> str:
    """A residual or a distortion in um: 3 significant digits, at most 3 decimals (no unit)."""
    if not _finite(v):
        return DASH
    v = float(v)
    a = abs(v)
    if 0 < a < 0.001:
        return sig(v, 2)
    dec = 3 if a < 10 else 2 if a < 100 else 1 if a < 1000 else 0
    return f"{v:.{dec}f}"


def um_unit(v) -> str:
    """:func:`um` with its unit."""
    return DASH if not _finite(v) else f"{um(v)} um"


def mm_um(v_mm, std_mm) -> str:
    """A length in mm with its error in um: ``304.512345 mm ± 0.027 um`` (c, principal point)."""
    if not _finite(v_mm):
        return DASH
    if not _finite(std_mm):
        return f"{float(v_mm):.4f} mm"
    return f"{fixed_to(v_mm, std_mm, min_decimals=4)} mm ± {std(float(std_mm) * UM_PER_MM)} um"


def mm(v) -> str:
    """A plate coordinate in mm (to 1 um)."""
    return DASH if not _finite(v) else f"{float(v):.3f}"


def deg_arcsec(v_deg, std_deg) -> str:
    """An angle in degrees with its error in arcsec: ``191.87213° ± 0.22″``."""
    if not _finite(v_deg):
        return DASH
    if not _finite(std_deg):
        return f"{float(v_deg):.4f}°"
    return f"{fixed_to(v_deg, std_deg, min_decimals=1)}° ± {std(float(std_deg) * ARCSEC_PER_DEG)}″"


def arcsec(std_deg) -> str:
    """An angular error given in degrees, written in arcsec (2 significant digits)."""
    return DASH if not _finite(std_deg) else std(float(std_deg) * ARCSEC_PER_DEG)


def deg(v) -> str:
    """An angle without its error, degrees to 4 decimals (0.36 arcsec)."""
    return DASH if not _finite(v) else f"{float(v):.4f}"


def pvalue(p) -> str:
    """A p-value: 2 significant digits; below 0.001 as a power of ten; 0 as ``< 10⁻³⁰⁰``."""
    if not _finite(p):
        return DASH
    p = float(p)
    if p <= 0:
        return "< 10⁻³⁰⁰"
    if p >= 0.001:
        return f"{p:.{decimals_for(p)}f}" if p < 0.995 else "1.0"
    return sig(p, 2)


def tstat(t) -> str:
    """A t statistic: 2 decimals (1 significant digit more than a reader uses against 1.96)."""
    if not _finite(t):
        return DASH
    return f"{float(t):.2f}" if abs(float(t)) < 1e4 else sig(t, 3)


def chi2(v) -> str:
    """A chi-square: 1 decimal."""
    return DASH if not _finite(v) else f"{float(v):.1f}"


def count(n) -> str:
    """An integer count, thousands separated: ``2,020``."""
    if n is None:
        return DASH
    try:
        return f"{int(n):,}"
    except (TypeError, ValueError):
        return DASH


def corr(r) -> str:
    """A correlation coefficient: signed, 3 decimals."""
    return DASH if not _finite(r) else f"{float(r):+.3f}"


def ratio(v) -> str:
    """A ratio or factor (variance factor, ratio of errors): 3 significant digits."""
    return sig(v, 3)


def number(v) -> str:
    """Any other number: 4 significant digits (ints as counts)."""
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return count(v)
    return sig(v, 4)


def yesno(v) -> str:
    """A flag: yes, no, or a dash when unknown (None, NaN)."""
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return DASH
    return "yes" if v else "no"


def seconds(v) -> str:
    return DASH if not _finite(v) else f"{float(v):.1f} s"


def t_s(v) -> str:
    """An epoch in seconds after DATE-OBS (a shutter's times, a trail's span): 0.1 s, no unit."""
    return DASH if not _finite(v) else f"{float(v):.1f}"


def percent(v) -> str:
    """A fraction as a percentage, 1 decimal."""
    return DASH if not _finite(v) else f"{100 * float(v):.1f} %"


def unit(u) -> str:
    """A unit as printed: powers as superscripts (``um/cm^3`` -> ``um/cm³``)."""
    return re.sub(r"\^(-?\d+)", lambda m: m.group(1).translate(_SUP), str(u or ""))


def by_unit(v, s, unit_name: str) -> str:
    """A parameter of the adjustment by its unit: angles, lengths, or coefficients."""
    if unit_name == "deg":
        return deg_arcsec(v, s)
    if unit_name == "mm":
        return mm_um(v, s)
    return f"{coefficient_pm(v, s)} {unit(unit_name)}".rstrip()


def std_by_unit(s, unit_name: str) -> str:
    """A standard error by the unit of its value: arcsec for degrees, um for mm, 2 digits otherwise."""
    if not _finite(s):
        return DASH
    if unit_name == "deg":
        return f"{arcsec(s)}″"
    if unit_name == "mm":
        return f"{std(float(s) * UM_PER_MM)} um"
    return f"{std(s)} {unit(unit_name)}".rstrip()


FILTERS = {
    "unit": unit,
    "std_by_unit": std_by_unit,
    "sig": sig, "std": std, "coef": coefficient, "coef_pm": coefficient_pm, "um": um, "um_unit": um_unit,
    "mm_um": mm_um, "mm": mm, "deg_arcsec": deg_arcsec, "arcsec": arcsec, "deg": deg, "pvalue": pvalue,
    "tstat": tstat, "chi2": chi2, "count": count, "corr": corr, "ratio": ratio, "number": number,
    "yesno": yesno, "seconds": seconds, "t_s": t_s, "percent": percent, "by_unit": by_unit,
}
