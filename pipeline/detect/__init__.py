"""Detection stage: star images on a scanned plate -> star table (a valid star list).

``detect_stars(image, *, pixsize_um, ...)`` is the array-in, table-out core;
``detect_plate(path)`` reads a scan first; ``add_detect_parser`` and
``cmd_detect`` are the command line; ``open_fits_memmap`` maps a FITS scan
for tile-by-tile reading. Submodules: ``core`` (the driver: survey,
polarity, tiles, threads), ``scan`` (working scale, block maps), ``background``
and ``clipstats`` (sky and noise mesh), ``polarity``, ``segment`` (matched
filter, components, peaks), ``measure`` (per-source stamps and fits),
``centroid`` (batched Gaussian fits, the Levenberg-Marquardt solver),
``stamps`` (stamps, windowed centroids), ``pairs`` and ``deblend`` (close
pairs), ``table`` (the star table), ``artefacts`` (shape flags and bits),
``command`` (the command line).
"""
from pipeline.detect.artefacts import (
    ARTEFACT, BLENDED, EDGE, FLAG_BITS, LINEAR, NOFIT, NOISE, SATURATED, SHARP)
from pipeline.detect.command import add_detect_parser, cmd_detect, detect_plate, read_scan
from pipeline.detect.core import decide_polarity, detect_stars, tile_grid
from pipeline.io import ScaledImage, open_fits_memmap

__all__ = [
    "detect_stars", "detect_plate", "read_scan", "add_detect_parser", "cmd_detect",
    "decide_polarity", "FLAG_BITS", "SATURATED", "BLENDED", "EDGE", "ARTEFACT", "NOFIT",
    "SHARP", "LINEAR", "NOISE", "tile_grid", "ScaledImage", "open_fits_memmap",
]
