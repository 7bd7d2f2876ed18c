"""Bounded fuzz of the readers a user's files reach: FITS, TIFF, CSV/ECSV star lists, YAML sidecars and configs.

Every mutated input must end in a result or a clean PipelineError (one line naming the file), never in
another exception. Bounded: a few dozen examples per reader, derandomised so that a run is reproducible.
"""
import io

import numpy as np
from astropy.io import fits
from hypothesis import HealthCheck, given, settings, strategies as st

from pipeline.errors import PipelineError

fuzz = settings(max_examples=40, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])

KEYS = {"DATE-OBS": "1976-06-05T00:12:09", "SITELAT": 46.9, "SITELONG": 7.5, "SITEELEV": 951.0,
        "PIXSIZE1": 25.0, "PIXSIZE2": 25.0, "TELESCOP": "test-small", "OBJCTAZ": 54.0, "OBJCTALT": 57.0}
SIDECAR = "".join(f"{k.lower()}: {v}\n" for k, v in KEYS.items() if not k.startswith("PIX"))
CSV = "id,x_mm,y_mm\n" + "".join(f"{i},{0.5 * i - 5:.3f},{0.3 * i - 3:.3f}\n" for i in range(20))


def mutate(data: bytes, edits) -> bytes:
    """Apply (position fraction, kind, byte) edits: overwrite, delete, insert, or truncate."""
    b = bytearray(data)
    for frac, kind, byte in edits:
        if not b:
            break
        i = min(int(frac * len(b)), len(b) - 1)
        if kind == 0:
            b[i] = byte
        elif kind == 1:
            del b[i]
        elif kind == 2:
            b.insert(i, byte)
        else:
            del b[i:]
    return bytes(b)


edits = st.lists(st.tuples(st.floats(0, 1), st.integers(0, 3), st.integers(0, 255)), min_size=1, max_size=6)


def clean(fn, *args):
    try:
        return fn(*args)
    except PipelineError as exc:
        assert "\n" not in str(exc)
        return exc


def read_and_touch(path):
    """read_plate, and the data a stage would read next (a memory-mapped scan is read lazily)."""
    from pipeline.io import read_plate

    plate = read_plate(path)
    if plate.image is not None:
        np.asarray(plate.image[0:4])
    return plate


def fits_bytes() -> bytes:
    img = np.random.default_rng(0).integers(0, 60000, (32, 32)).astype(np.uint16)
    hdu = fits.PrimaryHDU(img)
    hdu.header.update(KEYS)
    buf = io.BytesIO()
    hdu.writeto(buf)
    return buf.getvalue()


FITS = fits_bytes()


@fuzz
@given(edits=edits)
def test_fits(tmp_path, edits):
    path = tmp_path / "p.fits"
    path.write_bytes(mutate(FITS, edits))
    clean(read_and_touch, path)


@fuzz
@given(edits=edits)
def test_fits_header_text(tmp_path, edits):
    """Mutations inside the header block (the first 2880 bytes): keyword values and cards."""
    path = tmp_path / "p.fits"
    head, rest = FITS[:2880], FITS[2880:]
    path.write_bytes(mutate(head, [(f * 0.3, 0, max(32, min(b, 126))) for f, _, b in edits]) + rest)
    clean(read_and_touch, path)


@fuzz
@given(edits=edits)
def test_tiff(tmp_path, edits):
    import tifffile

    path = tmp_path / "p.tif"
    tifffile.imwrite(path, np.arange(32 * 32, dtype=np.uint16).reshape(32, 32))
    path.write_bytes(mutate(path.read_bytes(), edits))
    (tmp_path / "p.yaml").write_text(SIDECAR + "pixsize1: 25\npixsize2: 25\n")
    clean(read_and_touch, path)


@fuzz
@given(edits=edits)
def test_csv(tmp_path, edits):
    path = tmp_path / "p.csv"
    path.write_bytes(mutate(CSV.encode(), edits))
    (tmp_path / "p.yaml").write_text(SIDECAR)
    clean(read_and_touch, path)


@fuzz
@given(text=st.text(max_size=200))
def test_yaml_sidecar_random_text(tmp_path, text):
    path = tmp_path / "p.csv"
    path.write_text(CSV)
    (tmp_path / "p.yaml").write_text(text)
    clean(read_and_touch, path)


@fuzz
@given(edits=edits)
def test_yaml_sidecar_mutated(tmp_path, edits):
    path = tmp_path / "p.csv"
    path.write_text(CSV)
    (tmp_path / "p.yaml").write_bytes(mutate(SIDECAR.encode(), edits))
    clean(read_and_touch, path)


@fuzz
@given(edits=edits)
def test_camera_config(tmp_path, edits):
    from pipeline.config import REPO, load_camera

    path = tmp_path / "cam.yaml"
    path.write_bytes(mutate((REPO / "configs" / "cameras" / "test-small.yaml").read_bytes(), edits))
    clean(load_camera, path)
