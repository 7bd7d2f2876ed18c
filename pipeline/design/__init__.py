"""Pre-analysis from a design alone (no measurements): which unknowns a design fixes, and how well.

- :mod:`pipeline.design.core`: the generic engine (design matrix + weights in,
  cofactors, rank deficiency and mean errors out), shared with the plate
  pre-analysis.
- :mod:`pipeline.design.stereo`: the terrestrial normal-case stereo model
  (Efendić): error equations of control points and measured distances, weights.
- :mod:`pipeline.design.run`: design configs, ``run_design``, outputs, CLI.
"""
from pipeline.design.run import (add_design_parser, cmd_design, load_design, run_design,
                                 validate_design, write_design)

__all__ = ["run_design", "write_design", "load_design", "validate_design",
           "add_design_parser", "cmd_design"]
