"""The GUI's live plots read as scientific plots (issue 12), checked in a real Chromium.

The test opens the Plots folder of `tissue serve`'s viewer, puts a constant load on a
particle through the REST API, and reads every uPlot instance in the page (viser's own
end-to-end hook ``window.__viserTestpoints.uplots``): its data, its x scale and the tick
labels uPlot drew. On the branch start's plots this fails: the x axes were clock times
over looping playback time, the energy ticks read "0.001, 0, 0", and "force vs
displacement" was a uPlot mode-2 chart fed aligned data (nothing drawn).
"""

from __future__ import annotations

import contextlib
import time

import httpx
import pytest
import timing

from tissue_app.rendering.chromium import (
    hide_overlays,
    launch_context,
    route_local_only,
    viewer_url,
)
from tissue_app.server import TissueServer
from tissue_app.viewer.plots import WINDOW_S

from .conftest import free_port

pytestmark = pytest.mark.browser

W, H = 800, 700  # the GUI panel at its full width; software WebGL costs grow with pixels

_CHARTS_JS = """
() => {
  const reg = (window.__viserTestpoints || {}).uplots || {};
  return Object.values(reg).map(({chart}) => ({
    title: chart.root.querySelector('.u-title')?.textContent || '',
    mode: chart.mode,
    time: chart.scales.x.time,
    labels: chart.axes.map((a) => a.label || ''),
    ticks: chart.axes.map((a) => (a._values || []).map(String)),
    series: chart.series.map((s) => s.label),
    data: chart.data.map((col) => Array.from(col)),
  }));
}
"""


@pytest.fixture(scope="module")
def app_server():
    srv = TissueServer("heart", port=free_port()).start()  # the API on the same origin
    try:
        yield srv
    finally:
        srv.stop()


@pytest.fixture(scope="module")
def page(app_server):
    """The viewer page; the plots need the GUI only, so no wait for the 3D scene."""
    with launch_context(W, H) as ctx:
        pg = ctx.new_page()
        pg.set_viewport_size({"width": W, "height": H})
        pg.route("**/*", route_local_only)
        pg.goto(viewer_url(app_server.viewer_url), wait_until="load",
                timeout=timing.limit(30) * 1000)
        hide_overlays(pg)
        try:
            yield pg
        finally:
            with contextlib.suppress(Exception):
                pg.close()


def _charts(page, want: int = 3) -> dict[str, dict]:
    t0, timeout = time.time(), timing.limit(30)
    charts: list = []
    while time.time() - t0 < timeout:
        charts = page.evaluate(_CHARTS_JS)
        # drawn: data, and tick labels on both axes (a chart whose axis label changed is
        # rebuilt by uPlot and has none until its next draw)
        if len(charts) >= want and all(len(c["data"][0]) > 3 and
                                       all(len(t) >= 2 for t in c["ticks"]) for c in charts):
            break
        page.wait_for_timeout(300)
    assert len(charts) >= want, f"only {len(charts)} charts in the page"
    return {c["title"]: c for c in charts}


def _open_folder(page, label: str) -> None:
    """Click a GUI folder's header (in the page: a pointer click waits for a quiet main
    thread, which software WebGL on a loaded machine may not give for a long time)."""
    page.wait_for_function(
        """(label) => Array.from(document.querySelectorAll('.mantine-Paper-root'))
             .some((e) => e.childNodes.length && e.childNodes[0].nodeType === 3 &&
                          e.childNodes[0].textContent.trim() === label)""",
        arg=label, timeout=timing.limit(45) * 1000.0, polling=200)
    assert page.evaluate(
        """(label) => {
             const el = Array.from(document.querySelectorAll('.mantine-Paper-root'))
               .find((e) => e.childNodes.length && e.childNodes[0].nodeType === 3 &&
                            e.childNodes[0].textContent.trim() === label);
             if (el) el.click();
             return !!el;
           }""", label), f"no folder {label!r}"


def _by_word(charts: dict[str, dict], word: str) -> dict:
    return next(c for title, c in charts.items() if word in title.lower())


def test_plots_have_numeric_axes_units_and_data(page, app_server):
    with httpx.Client(base_url=app_server.api_url, timeout=30) as api:
        api.post("/api/forces", json={"particle": 136, "force": [0.0, 0.0, 2.0]})
        try:
            _open_folder(page, "Plots")
            page.wait_for_timeout(3000)  # a few plot periods with the load on
            charts = _charts(page)
        finally:
            api.delete("/api/forces")
    residual, energy = _by_word(charts, "residual"), _by_word(charts, "energy")
    fd = _by_word(charts, "displacement")
    for c in (residual, energy, fd):
        assert c["mode"] == 1 and c["time"] is False, c["title"]  # numbers, not clock times
        assert all(c["labels"]), f"{c['title']}: every axis has a label {c['labels']}"
        for ticks in c["ticks"]:
            assert not any(":" in t or "/" in t for t in ticks), f"clock-time ticks {ticks}"
    for c in (residual, energy):
        x = c["data"][0]
        assert -WINDOW_S - 1.0 <= x[0] and x[-1] <= 0.0, f"x is wall time, -10..0 s: {x[:3]}"
        assert all(b > a for a, b in zip(x, x[1:], strict=False)), "x never runs backwards"
        assert "(s" in c["labels"][0]
        y_ticks = c["ticks"][1]
        assert len(y_ticks) == len(set(y_ticks)) >= 2, f"readable y ticks {y_ticks}"
    assert "energy" in energy["title"].lower() and energy["labels"][1].startswith("E (")
    x, loading, unloading = fd["data"]
    assert fd["series"][1:] == ["loading", "unloading"]
    assert "mm" in fd["labels"][0] and "fu" in fd["labels"][1]
    assert max(x) > 0.0 and max(loading) > 0.0, "force vs displacement shows the load"
    assert abs(max(loading) - 2.0 * 10.0 ** -_exp(fd["labels"][1])) < 1e-6


def _exp(label: str) -> int:
    """The engineering exponent in a label such as '|f| (1e-3 fu)'."""
    return int(label.split("(1e")[1].split()[0]) if "(1e" in label else 0


#: Per chart, its y axis as uPlot drew it on the canvas (axis labels and ticks are canvas
#: text, not DOM): the label's and the widest tick's widths in the axis fonts, the plot
#: area's height, the axis' size (device pixels).
_Y_AXIS_JS = """
() => Object.values((window.__viserTestpoints || {}).uplots || {}).map(({chart}) => {
  const c = document.createElement('canvas').getContext('2d');
  const font = (f) => (Array.isArray(f) ? f[0] : f);
  const ax = chart.axes[1];
  c.font = font(ax.labelFont);
  const labelW = c.measureText(ax.label || '').width;
  c.font = font(ax.font);
  const ticks = (ax._values || []).map(String).filter((v) => v.trim());
  const pxr = window.devicePixelRatio || 1;
  return {title: chart.root.querySelector('.u-title')?.textContent || '', label: ax.label,
          ticks, labelW: labelW, plotH: chart.bbox.height / pxr, room: ax._size -
          (ax.ticks && ax.ticks.show !== false ? ax.ticks.size : 0) - ax.gap,
          tickW: Math.max(0, ...ticks.map((v) => c.measureText(v).width))};
})
"""


_SHOWN_JS = """() => Object.values((window.__viserTestpoints || {}).uplots || {})
                 .some(({chart}) => chart.root.getBoundingClientRect().height > 0)"""


def test_every_y_axis_shows_its_whole_label_and_three_ticks(page, app_server):
    """At the GUI panel's default width each chart's y label fits along its plot area and
    it has >= 3 numeric ticks that fit beside it. Fails on the branch start: plot areas
    60 px high, labels 120-220 px long ('residual (x1e-15 fo...' cut), 1-2 ticks."""
    with httpx.Client(base_url=app_server.api_url, timeout=30) as api:
        api.post("/api/forces", json={"particle": 136, "force": [0.0, 0.0, 2.0]})
        try:
            if not page.evaluate(_SHOWN_JS):  # open (an earlier test may have opened it)
                _open_folder(page, "Plots")
            _charts(page)  # drawn, with data
            page.wait_for_timeout(2000)
            # under load a chart may get its first points late (no range yet: no ticks); wait
            # for every chart to have its ticks, up to a limit from the machine's baseline
            end = time.monotonic() + timing.limit(20.0)
            axes = page.evaluate(_Y_AXIS_JS)
            while time.monotonic() < end and not (
                    len(axes) >= 3 and all(len(a["ticks"]) >= 3 for a in axes)):
                page.wait_for_timeout(250)
                axes = page.evaluate(_Y_AXIS_JS)
        finally:
            api.delete("/api/forces")
    assert len(axes) >= 3, axes
    for a in axes:
        print(f"\n{a['title']}: y label {a['label']!r} {a['labelW']:.0f} px along a "
              f"{a['plotH']:.0f} px plot, ticks {a['ticks']}")
        assert a["labelW"] <= a["plotH"], f"{a['title']}: y label cut off {a}"
        assert len(set(a["ticks"])) == len(a["ticks"]) >= 3, f"{a['title']}: y ticks {a['ticks']} {page.evaluate(_CHART_STATE_JS)}"
        assert all(_is_number(t) for t in a["ticks"]), a["ticks"]
        assert a["tickW"] <= a["room"], f"{a['title']}: tick labels wider than the axis {a}"


#: every chart as uPlot holds it (scales, last samples, ticks): printed when a check fails
_CHART_STATE_JS = """() => Object.values((window.__viserTestpoints||{}).uplots||{}).map(({chart, createCount}) => ({
 title: chart.root.querySelector('.u-title')?.textContent||'', created: createCount, h: chart.root.getBoundingClientRect().height,
 x:[chart.scales.x.min, chart.scales.x.max], y:[chart.scales.y.min, chart.scales.y.max], n: chart.data[0].length,
 d0: Array.from(chart.data[0]).slice(-3), d1: Array.from(chart.data[1]).slice(-3), d2: Array.from(chart.data[2]||[]).slice(-3),
 ticks: (chart.axes[1]._values||[]).map(String), xticks: (chart.axes[0]._values||[]).map(String)}))"""


def _is_number(text: str) -> bool:
    try:
        float(text.replace("\u2212", "-").replace(",", ""))
    except ValueError:
        return False
    return True


def test_a_chart_whose_axes_came_out_empty_gets_them_back(page, app_server):
    """viser's uPlot wrapper redraws on new data without recalculating the axes, so a chart
    whose ticks came out empty (seen under load: the last CI run) kept empty axes. The
    page keeper recalculates them: emptied by hand here, they are back within seconds."""
    with httpx.Client(base_url=app_server.api_url, timeout=30) as api:
        api.post("/api/forces", json={"particle": 136, "force": [0.0, 0.0, 2.0]})
        try:
            if not page.evaluate(_SHOWN_JS):
                _open_folder(page, "Plots")
            _charts(page)  # drawn, with data and ticks
            page.evaluate("""() => Object.values(window.__viserTestpoints.uplots)
                               .forEach(({chart}) => chart.axes.forEach((a) => { a._values = []; }))""")
            end = time.monotonic() + timing.limit(10.0)
            axes = page.evaluate(_Y_AXIS_JS)
            while time.monotonic() < end and not all(a["ticks"] for a in axes):
                page.wait_for_timeout(250)
                axes = page.evaluate(_Y_AXIS_JS)
        finally:
            api.delete("/api/forces")
    assert len(axes) >= 3 and all(len(a["ticks"]) >= 3 for a in axes), axes
