"""Nothing is fetched at run time: astropy's IERS settings hold however astropy's IERS module is reached.

``import pipeline`` no longer imports astropy (half a second that ``batch``'s
driver spent before it could start its workers' fork server); the settings are
applied as astropy.utils.iers's import ends, whoever imports it, or at once
when it was imported before the pipeline.
"""
import os
import subprocess
import sys

import pytest

from _support import ROOT

SETTINGS = ("from astropy.utils import iers; c = iers.conf; "
            "print(c.auto_download, c.auto_max_age, c.iers_degraded_accuracy)")


def _run(code: str) -> str:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


@pytest.mark.parametrize("first", [
    "import pipeline; import astropy.coordinates",            # the usual order: the pipeline, then what it uses
    "import pipeline; import astropy.utils.iers.iers",        # the module itself, by its full name
    "import pipeline; from astropy.time import Time; Time('2020-01-01', scale='utc').ut1",   # a table fetched
    "import astropy.coordinates; import pipeline",            # a user's script that loaded astropy first
])
def test_the_iers_settings_hold_whoever_imports_astropy(first):
    # astropy's defaults are True, 30.0 and "error": any of them here would try the network or refuse old epochs
    assert _run(f"{first}; {SETTINGS}") == "False None warn"


def test_importing_the_pipeline_loads_no_astropy_and_leaves_no_hook_behind():
    code = ("import sys, pipeline; print('astropy' in sys.modules); import astropy.coordinates; "
            "print(sum(type(f).__name__ == '_OfflineIers' for f in sys.meta_path))")
    assert _run(code).split() == ["False", "0"]
