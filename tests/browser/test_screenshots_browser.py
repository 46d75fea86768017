"""Screenshots for test suites (issue 12): one Screenshotter keeps one server and one
headless Chromium page; a further shot costs a fraction of starting one (on the branch
start every screenshot started its own server and browser: 31-34 s each).
"""

from __future__ import annotations

import time

import pytest
import timing

pytestmark = pytest.mark.browser

#: what a further shot costs on the reference machine (idle share of this 2-core VM:
#: 0.2-0.6 s at 640 x 400 measured; the issue's target is 2 s at 1280 x 800)
FURTHER_SHOT_S = 2.0


def test_further_screenshots_from_one_browser_are_fast(tmp_path):
    from PIL import Image

    from tissue_app.rendering.shots import Screenshotter

    t0 = time.perf_counter()
    with Screenshotter("heart", 640, 400) as shots:
        start = time.perf_counter() - t0  # browser, page, scene: the baseline of one shot
        first = shots.shot(tmp_path / "a.png", frame=10)
        times = []
        for k, view in ((200, "front"), (400, "side")):
            t = time.perf_counter()
            shots.shot(tmp_path / f"f{k}.png", frame=k, view=view)
            times.append(time.perf_counter() - t)
    print(f"\nscreenshotter start {start:.1f} s, further shots {[round(t, 2) for t in times]} s")
    with Image.open(tmp_path / "a.png") as im:
        assert im.size == (640, 400)
    assert first != (tmp_path / "f200.png").read_bytes()  # another frame, another picture
    # a further shot costs a fraction of starting one (measured in the same run), and
    # at most the reference figure scaled by this machine's slowness (tests/timing.py)
    assert max(times) < 0.3 * start, (start, times)
    assert max(times) < timing.limit(FURTHER_SHOT_S), (times, timing.slowness())
    # the start's phases are all reported (tissue screenshot --timings prints them)
    for key in ("import_server", "scene", "server", "browser", "page_load", "page_client",
                "page_mesh", "page_texture", "page_drawn", "start", "shot1_png", "close"):
        assert shots.timings[key] >= 0.0, key


def _tissue_box(png: bytes) -> tuple[float, float, float, float]:
    """The tissue's bounding box (x0, y0, x1, y1) px in a screenshot on a white canvas."""
    import io

    import numpy as np
    from PIL import Image

    with Image.open(io.BytesIO(png)) as im:
        a = np.asarray(im.convert("RGB"), dtype=np.int32)
    ys, xs = np.nonzero((a < 235).any(axis=2))
    return float(xs.min()), float(ys.min()), float(xs.max()), float(ys.max())


def test_a_screenshot_of_one_frame_is_centred_in_every_view(tmp_path):
    """`tissue screenshot --frame 10 --view side` frames the patch at that frame: centred
    within 3 % of the picture's width and height. Before, it was framed on the whole cycle:
    the side view's patch sat at x = 528-920 of 1280 (its centre 6.6 % right)."""
    from tissue_app.rendering.shots import Screenshotter

    w, h = 640, 400
    for view in ("side", "front"):
        with Screenshotter("heart", w, h, frames=(10,), view=view) as shots:
            x0, y0, x1, y1 = _tissue_box(shots.shot(frame=10, view=view))
        cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
        print(f"\n{view}: tissue x {x0:.0f}..{x1:.0f}, y {y0:.0f}..{y1:.0f} of {w} x {h}")
        assert abs(cx - w / 2) < 0.03 * w and abs(cy - h / 2) < 0.03 * h, (view, x0, y0, x1, y1)
        assert x1 - x0 > 0.3 * w or y1 - y0 > 0.3 * h, "the patch fills the picture"
