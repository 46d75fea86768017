"""The beat played in the page (static/viewer_surface.js, app/viewer/page_beat.py) in headless
Chromium: a page registers the beat, the server hands it over while the tissue is at rest and
streams nothing, the page draws a new frame on (nearly) every animation frame, what it draws
is the server's playback, and a drag takes the beat back until the tissue is at rest again.
What a tab is sent: tests/app/test_page_beat.py."""

from __future__ import annotations

import numpy as np
import pytest
from timing import poll

from tissue.simulation import build_simulation
from tissue_app.rendering.chromium import launch_context

from .conftest import open_page, start_logged_server

pytestmark = pytest.mark.browser

MESH = "/tissue/surface"
_STATS = f"() => Object.assign({{}}, window.__tissueSurface.stats['{MESH}'], {{latArray: null}})"

#: rAF ticks, frames the page played and lattice changes it saw over ``ms`` milliseconds
_WATCH_JS = f"""
async (ms) => {{
  const st = window.__tissueSurface.stats['{MESH}'];
  const p0 = st.played;
  let ticks = 0, changes = 0, a = st.latArray, v = st.latVersion;
  const t0 = performance.now();
  await new Promise((done) => {{
    const f = () => {{
      ticks += 1;
      if (st.latArray !== a || st.latVersion !== v) {{ changes += 1; a = st.latArray; v = st.latVersion; }}
      if (performance.now() - t0 < ms) requestAnimationFrame(f); else done();
    }};
    requestAnimationFrame(f);
  }});
  return {{ticks, played: st.played - p0, changes, seconds: (performance.now() - t0) / 1000}};
}}
"""


@pytest.fixture(scope="module")
def context():
    with launch_context(900, 600) as ctx:
        yield ctx


def test_a_page_plays_the_beat_at_rest_and_a_drag_takes_it_back(context):
    srv = start_logged_server()
    try:
        page = open_page(context, srv.viewer_url, size=(900, 600)).page
        beat = srv.view.viewer.beat
        assert poll(lambda: page.evaluate(_STATS)["play"] > 0, 30), page.evaluate(_STATS)
        first = beat.play_id
        assert first > 0 and not srv.view.wants_frame()

        got = page.evaluate(_WATCH_JS, 2000)
        assert got["changes"] == 0, got  # no lattice came while the page played
        assert got["ticks"] >= 10 and got["played"] >= 0.9 * got["ticks"] - 2, got
        assert page.evaluate(_STATS)["errors"] == 0

        # what the page plays is the server's playback (float32 data frames)
        player = build_simulation("heart").player
        for t in (0.0, 3.7, 11.05, 19.99):
            want = player.seek(t).reshape(-1)
            lat = np.asarray(page.evaluate(f"() => window.__tissueSurface.beatAt('{MESH}', {t})"))
            assert lat.shape == want.shape and np.abs(lat - want).max() < 1e-4 * np.abs(want).max()

        # a drag: the server streams again (play 0), and hands the beat back once at rest
        p = srv.loop.simulation.model.rest[120].copy()
        srv.loop.post(lambda s: s.begin_drag("test", p, target=p + [0.0, 0.0, 3.0]))
        assert poll(lambda: page.evaluate(_STATS)["play"] == 0, 20), page.evaluate(_STATS)
        streamed = page.evaluate(_WATCH_JS, 1000)
        assert streamed["changes"] >= 3 and streamed["played"] == 0, streamed
        srv.loop.post(lambda s: s.end_drag("test"))
        assert poll(lambda: page.evaluate(_STATS)["play"] > first, 60), page.evaluate(_STATS)
        assert beat.play_id > first
        page.close()
    finally:
        srv.stop()
