"""Astrometric reduction of sky plates.

Stages (one module each): ``io`` (plates in), ``catalog`` (local catalogue),
``places`` (observed places), ``detect``, ``identify``, ``model`` (the camera
model and its partial derivatives), ``adjust``, ``series``, ``design``,
``report``, ``simulate``, ``cli``.
"""
from astropy.utils import iers as _iers

# Nothing is fetched at run time: the tables of astropy-iers-data serve.
_iers.conf.auto_download = False
_iers.conf.auto_max_age = None
_iers.conf.iers_degraded_accuracy = "warn"

__version__ = "0.1.0"
