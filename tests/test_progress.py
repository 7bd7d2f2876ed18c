"""Progress bars: tqdm on a terminal, nothing in a log; the algorithms only call back."""
import io

import numpy as np

from pipeline import progress


class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_callback_draws_on_a_terminal_and_is_quiet_in_a_log():
    tty, log = _Tty(), io.StringIO()
    for stream in (tty, log):
        cb = progress.callback("detect: tiles", "tile", file=stream)
        for k in range(1, 5):
            cb(k, 4)
    assert "detect: tiles" in tty.getvalue() and "/4 [" in tty.getvalue()
    assert log.getvalue() == ""


def test_iterate_yields_every_item_once():
    log = io.StringIO()
    assert list(progress.iterate(range(7), "x", file=log)) == list(range(7))
    assert log.getvalue() == ""


def test_detection_calls_back_once_per_tile_and_prints_no_bar(capsys):
    from pipeline.detect import detect_stars

    rng = np.random.default_rng(5)
    img = rng.normal(1000.0, 10.0, (600, 600))
    yy, xx = np.mgrid[0:600, 0:600]
    for r, c in rng.uniform(40, 560, (30, 2)):
        img += 800.0 * np.exp(-((yy - r) ** 2 + (xx - c) ** 2) / (2 * 1.3**2))
    calls = []
    t = detect_stars(img, pixsize_um=20.0, polarity="positive", tile_px=256, workers=1,
                     progress=lambda done, total: calls.append((done, total)))
    total = calls[-1][1]
    assert total >= 4 and [d for d, _ in calls][-total:] == list(range(1, total + 1))
    assert len(t) >= 25
    assert capsys.readouterr().err == ""          # the algorithm prints nothing itself
