"""A plate series: the lens's systematic distortion pooled from the solutions of one camera.

The stage by job (docs/series.md):

==================  ================================================================
``solutions``       read the solutions, screen out outdated and suspect ones, the common degree
``homogeneity``     the statistics of pooling: weighted mean, REML plate-to-plate variance, chi-square tests
``trends``          the camera constant and the coefficients against temperature and date
``pooling``         ``pool_series``: the pooled distortion, its homogeneity, outliers (the method is described there)
``folder``          the series folder: series.json, series.csv, series.parquet, distortion.yaml, report.html
``gain``            the gain of holding the pooled distortion fixed (``--compare``)
``command``         the stage (degree by the joint rule, joint adjustment) and the ``series`` command
==================  ================================================================

Every public name is importable from ``pipeline.series`` as before the split.
"""
from scipy import stats  # noqa: F401  (series.stats: the distributions the tests judge against)

from pipeline.errors import PipelineError  # noqa: F401
from pipeline.series.command import (add_parser, cmd_series, joint_solution, run, run_series,  # noqa: F401
                                     series_degree)
from pipeline.series.folder import SERIES_CSV_COLUMNS, distortion_yaml, series_rows, write_series  # noqa: F401
from pipeline.series.gain import GAIN_QUANTITIES, reduction_gain  # noqa: F401
from pipeline.series.homogeneity import (OUTLIER_QUANTILE, P_HOMOGENEITY, coefficient_statistics,  # noqa: F401
                                         plate_to_plate_variance, pool)
from pipeline.series.pooling import pool_series  # noqa: F401
from pipeline.series.solutions import common_degree, load_solutions, screen_solutions  # noqa: F401
from pipeline.series.trends import series_trends, weighted_trend  # noqa: F401
