"""Whether a solution can be trusted as it stands: ``status = {"value": "ok"|"suspect", "reasons": [...]}``.

A solution is *suspect* (shared contract of solution.json) when

* its global test fails: the chi-square of the standardised residuals has
  ``p < P_GLOBAL_SUSPECT`` (0.001: one plate in a thousand of a sound series is
  called suspect by chance; at the 5 % of a single test one in twenty would be);
* its epoch lies outside the Earth-orientation tables (UT1-UTC and the pole are
  then extrapolated: the observed places, and so the orientation, are off);
* the distortion selection stopped at the camera's ``max_degree``
  (``distortion.selection.max_degree_reached``): the series may need a higher one;
* any stage left ``warnings`` (plain words, each one a reason).

Pure function of the solution dict: ``series`` recomputes it for solutions
written before the field existed.
"""
from __future__ import annotations

P_GLOBAL_SUSPECT = 1e-3


def solution_status(solution: dict) -> dict:
    """The ``status`` block of a solution (see the module docstring)."""
    reasons = []
    g = solution.get("global_test") or {}
    p = g.get("p")
    if p is not None and p < P_GLOBAL_SUSPECT:
        reasons.append(f"global test fails: chi2 {g.get('chi2', float('nan')):.1f} on {g.get('dof')} degrees of "
                       f"freedom, p = {p:.2g} < {P_GLOBAL_SUSPECT:g}")
    eop = (solution.get("provenance") or {}).get("earth_orientation") or {}
    if eop.get("covered") is False:
        reasons.append(f"epoch {solution.get('epoch_utc')} outside the Earth-orientation tables "
                       f"({eop.get('table_range', 'their range')}): UT1-UTC and the pole extrapolated")
    sel = (solution.get("distortion") or {}).get("selection") or {}
    if sel.get("max_degree_reached"):
        reasons.append(f"distortion degree selection stopped at the camera's max_degree "
                       f"({solution['distortion'].get('degree')}): a higher degree may be needed")
    reasons += [str(w) for w in solution.get("warnings") or []]
    return {"value": "suspect" if reasons else "ok", "reasons": reasons}
