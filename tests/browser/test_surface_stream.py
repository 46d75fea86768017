"""The display surface evaluated in the browser from the streamed lattice
(static/viewer_surface.js, app/viewer/surface_stream.py).

In headless Chromium the evaluator gives the server's vertices to float32 rounding: at rest,
with the base surface off, and where the relief folds (offsets halved, then flattened); a
served page draws the server's frame while the tissue beats. What a tab receives: the
lattice (tests/app/test_lattice_stream.py).
"""

from __future__ import annotations

import numpy as np
import pytest
from timing import poll

from tissue.geometry.base_surface import generated_prior
from tissue.geometry.display_kernel import displaced_vertices
from tissue.geometry.surface import FOLD_ITERATIONS, DisplaySurface
from tissue_app.rendering.chromium import launch_context
from tissue_app.viewer.surface_stream import _surface_js_text, lattice_rows, program_config

from .conftest import ALL_POSITIONS_JS, open_page, start_logged_server

pytestmark = pytest.mark.browser

_EVALUATE_JS = """
([cfg, rows]) => {
  const E = window.__tissueSurface;
  const p = {m: cfg.m, n: cfg.n, ru: cfg.ru, rv: cfg.rv, it: cfg.it,
             Lu: E.decode(cfg.Lu), Lv: E.decode(cfg.Lv), dLu: E.decode(cfg.dLu),
             dLv: E.decode(cfg.dLv), b: cfg.b === null ? null : E.decode(cfg.b)};
  return Array.from(E.evaluate(p, Float32Array.from(rows)));
}
"""


def _dented(depth=4.0, width=0.6):
    """A 16 x 16 lattice (mm) with a narrow dent: a high relief folds over it."""
    u, v = np.meshgrid(np.linspace(0, 9, 16), np.linspace(0, 9, 16), indexing="ij")
    return np.stack([u, v, -depth * np.exp(-((u - 4.8) ** 2 + (v - 4.8) ** 2) / (2 * width ** 2))],
                    axis=-1)


@pytest.fixture(scope="module")
def context():
    with launch_context(900, 600) as ctx:
        yield ctx


@pytest.fixture(scope="module")
def blank(context):
    page = context.new_page()
    page.set_content("<html><body></body></html>")
    page.add_script_tag(content=_surface_js_text() + "(null);")
    yield page
    page.close()


@pytest.mark.parametrize("relief,base", [(1.0, True), (1.0, False), (20.0, True), (500.0, True)])
def test_the_browser_evaluates_the_servers_vertices(blank, relief, base):
    disp = DisplaySurface(16, 16, 64, generated_prior())
    disp._offsets = disp.base_offsets * relief  # relief > 1 folds over the dent
    disp.base_enabled = base
    lat = _dented()
    rows = lattice_rows(lat, 7)
    # the server's vertices from the lattice the browser receives (float32)
    lat32 = rows[:-1].astype(np.float64).reshape(16, 16, 3)
    want = disp.evaluate(lat32)
    got = np.asarray(blank.evaluate(_EVALUATE_JS, [program_config(disp, 7), rows.ravel().tolist()]))
    assert got.shape == (64 * 64 * 3,)
    scale = np.abs(want).max()
    assert np.abs(got - want.ravel()).max() <= 1e-9 * scale
    if base and relief > 1.0:  # the fold check ran: the relief differs from the plain one
        s, (su, sv) = disp.operator.apply(lat32), disp.operator.partials(lat32)
        plain = s + disp.base_offsets[:, None] * disp.operator.normals(lat32)
        assert np.abs(plain - want).max() > 1e-3
        assert np.abs(displaced_vertices(s, su, sv, disp.base_offsets, 64, 64,
                                         FOLD_ITERATIONS) - want).max() <= 1e-9 * scale


def test_a_page_draws_the_beating_frame_from_the_lattice(context):
    srv = start_logged_server()
    try:
        rec = open_page(context, srv.viewer_url, size=(900, 600))
        page = rec.page
        stats = "() => (window.__tissueSurface.stats['/tissue/surface'] || {}).evaluations || 0"
        n0 = page.evaluate(stats)
        assert poll(lambda: page.evaluate(stats) > n0 + 5, 30), "the page never evaluated"
        srv.loop.post(lambda s: s.set_playback(playing=False))

        def same():
            got = np.asarray(page.evaluate(ALL_POSITIONS_JS))
            want = srv.viewer.vertices.reshape(-1)
            return len(got) == len(want) and np.abs(got - want).max() < 1e-4

        assert poll(same, 30, 0.25), "the page never drew the server's frame"
        errors, key = page.evaluate(
            "() => { const s = window.__tissueSurface.stats['/tissue/surface'];"
            " return [s.errors, s.key]; }")
        assert errors == 0 and key >= 1, (errors, key)
        page.close()
    finally:
        srv.stop()
