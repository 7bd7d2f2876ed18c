"""Memory-mapped scans: FITS raw data read tile by tile, scaled on the fly.

``astropy.io.fits`` with ``memmap=True`` maps the file, but ``hdu.data``
applies ``BZERO``/``BSCALE`` to the whole array at once (a full-size copy).
:func:`open_fits_memmap` maps the raw big-endian integers instead
(``do_not_scale_image_data=True``) and wraps them in :class:`ScaledImage`,
whose slices come out scaled: a 16-bit scan with ``BZERO = 32768`` becomes
native ``uint16`` by flipping the sign bit, other scalings become float32.
Only the pixels a slice touches are read, so detection holds a few tiles in
memory, not the scan.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.errors import PlateError


class ScaledImage:
    """A read-only 2-D array view of raw FITS data with BZERO/BSCALE applied per slice.

    Parameters
    ----------
    raw : ndarray or numpy.memmap
        The stored integers (any byte order).
    bzero, bscale : float
        FITS scaling: ``physical = bzero + bscale * raw``.

    Attributes
    ----------
    shape : tuple of int
    dtype : numpy.dtype
        Of the scaled values: uint16 (or uint8 / int16 unscaled) when the
        scaling is the unsigned-16-bit convention or absent, else float32.
    """

    def __init__(self, raw, bzero=0.0, bscale=1.0):
        self.raw = raw
        self.bzero, self.bscale = float(bzero), float(bscale)
        kind, size = raw.dtype.kind, raw.dtype.itemsize
        self._u16 = kind == "i" and size == 2 and self.bscale == 1.0 and self.bzero == 32768.0
        self._plain = self.bscale == 1.0 and self.bzero == 0.0
        if self._u16:
            self.dtype = np.dtype(np.uint16)
        elif self._plain:
            self.dtype = raw.dtype.newbyteorder("=")
        else:
            self.dtype = np.dtype(np.float32)
        self.shape = tuple(raw.shape)
        self.ndim = len(self.shape)

    def __len__(self):
        return self.shape[0]

    def __getitem__(self, key):
        a = np.asarray(self.raw[key])
        if self._u16:
            # int16 + 32768 is the uint16 with the sign bit flipped.
            return np.bitwise_xor(a.view(a.dtype.str.replace("i", "u")), np.uint16(0x8000), dtype=np.uint16)
        if self._plain:
            return a.astype(self.dtype, copy=False)
        out = a.astype(np.float32)
        out *= np.float32(self.bscale)
        out += np.float32(self.bzero)
        return out

    def __array__(self, dtype=None, copy=None):
        out = self[...]
        return out if dtype is None else out.astype(dtype)


def open_fits_memmap(path):
    """The first 2-D image of a FITS file, memory-mapped, and its header.

    Returns
    -------
    image : ScaledImage
    header : dict
    """
    from astropy.io import fits

    path = Path(path)
    try:
        hdul = fits.open(path, memmap=True, do_not_scale_image_data=True)
    except (OSError, ValueError) as err:
        raise PlateError(path, f"cannot read FITS: {err}") from None
    for hdu in hdul:
        if hdu.is_image and hdu.header.get("NAXIS", 0) == 2:
            data = hdu.data
            if data is None or data.ndim != 2:
                continue
            h = hdu.header
            # The hdul must stay open while the map is used; it closes with the last reference.
            img = ScaledImage(data, h.get("BZERO", 0.0), h.get("BSCALE", 1.0))
            img._hdul = hdul
            return img, dict(h)
    hdul.close()
    raise PlateError(path, "no 2-D image in the primary HDU or any image extension")
