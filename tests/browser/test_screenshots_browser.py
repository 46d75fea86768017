"""Screenshots for test suites (issue 12): one Screenshotter keeps one server and one
headless Chromium page; a further shot costs a fraction of starting one (on the branch
start every screenshot started its own server and browser: 31-34 s each).
"""

from __future__ import annotations

import time

import pytest

pytestmark = pytest.mark.browser


def test_further_screenshots_from_one_browser_are_fast(tmp_path):
    from PIL import Image

    from tissue_app.shots import Screenshotter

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
    # a further shot costs a fraction of starting one (measured in the same run)
    assert max(times) < 0.5 * start, (start, times)
