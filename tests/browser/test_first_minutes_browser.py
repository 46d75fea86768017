"""Issue 12 in a real headless Chromium at the default page size (1280 x 800): the poke is
visible, the first visible frame is the textured tissue, the camera keeps the tissue clear
of the GUI panel (screenshots from one browser: test_screenshots_browser.py).

Each fails on the branch start: a 150 px mouse drag moved the grabbed point by 13 % of
the pointer's offset; the mesh was drawn white for seconds before its texture; the
patch's right part went under the panel.
"""

from __future__ import annotations

import contextlib
import time

import numpy as np
import pytest
from timing import poll

from tissue_app.rendering.chromium import (
    hide_overlays,
    launch_context,
    route_local_only,
    viewer_url,
)

from .conftest import start_logged_server
from .test_app_browser import _SCREEN_JS, _grab_point, _press_and_move, _screen

pytestmark = pytest.mark.browser

PAGE_W, PAGE_H = 1280, 800

#: Installed before the page's own scripts: every animation frame, is the tissue mesh drawn
#: (visible, not fully transparent) without its texture? And when is it first drawn textured?
_FIRST_FRAMES_JS = """
(() => {
  const rec = (window.__firstFrames = {ghostFrames: 0, firstTextured: -1, firstDrawn: -1});
  const tick = () => {
    const vm = window.__viserMutable;
    const root = vm && vm.nodeRefFromName && vm.nodeRefFromName["/tissue/surface"];
    if (root) {
      let mesh = null;
      root.traverse((o) => {
        if (!mesh && o.isMesh && o.material && o.material.isMeshStandardMaterial) mesh = o;
      });
      let vis = !!mesh;
      for (let o = mesh; o; o = o.parent) if (!o.visible) vis = false;
      if (vis && mesh.material.opacity > 0) {
        const now = performance.now();
        if (rec.firstDrawn < 0) rec.firstDrawn = now;
        if (mesh.material.map && mesh.material.map.image) {
          if (rec.firstTextured < 0) rec.firstTextured = now;
        } else {
          rec.ghostFrames += 1;
        }
      }
    }
    if (rec.firstTextured < 0) requestAnimationFrame(tick);
  };
  requestAnimationFrame(tick);
})();
"""


@pytest.fixture(scope="module")
def server():
    srv = start_logged_server()
    try:
        yield srv
    finally:
        srv.stop()


@pytest.fixture(scope="module")
def page(server):
    with launch_context(PAGE_W, PAGE_H) as ctx:
        pg = ctx.new_page()
        pg.route("**/*", route_local_only)
        pg.add_init_script(_FIRST_FRAMES_JS)
        pg.goto(viewer_url(server.viewer_url), wait_until="load", timeout=60_000)
        try:
            yield pg
        finally:
            with contextlib.suppress(Exception):
                pg.close()


def _textured(page) -> None:
    page.wait_for_function("() => window.__firstFrames && window.__firstFrames.firstTextured > 0",
                           timeout=120_000, polling=200)


def test_the_first_visible_frame_is_the_textured_tissue(page):
    _textured(page)
    rec = page.evaluate("() => window.__firstFrames")
    nav = page.evaluate("() => performance.getEntriesByType('navigation')[0].loadEventEnd")
    print(f"\nfirst textured frame {rec['firstTextured'] / 1000:.2f} s after navigation "
          f"(page load {nav / 1000:.2f} s); untextured frames drawn: {rec['ghostFrames']}")
    assert rec["ghostFrames"] == 0, rec
    assert rec["firstDrawn"] == rec["firstTextured"], rec


def _panel_left(page) -> float:
    """The left edge (px) of viser's control panel: the box holding the GUI's labels."""
    return page.evaluate("""() => {
      const lab = Array.from(document.querySelectorAll('label'))
                       .find(l => l.innerText.trim() === 'playing');
      let e = lab, best = null;
      while (e && e !== document.body) {
        const r = e.getBoundingClientRect();
        if (r.height > 300 && r.width < 0.6 * window.innerWidth) { best = r; break; }
        e = e.parentElement;
      }
      return best ? best.left : -1;
    }""")


def test_the_camera_keeps_the_whole_cycle_clear_of_the_panel(page, server):
    _textured(page)
    hide_overlays(page)
    left = _panel_left(page)
    assert 0 < left < PAGE_W, left
    # the patch over its whole playback cycle, as drawn (the "follow" frame applied)
    # (_screen projects tissue coordinates through the mesh's world matrix: the follow
    # frame included)
    pts = server.loop.simulation.cycle_points(samples=16, stride=8)
    server.loop.call(lambda s: s.set_playback(playing=False))  # the follow frame settles
    try:
        time.sleep(3.0)
        screen, _ = _screen(page, pts)
    finally:
        server.loop.call(lambda s: s.set_playback(playing=True))
    x, y = screen[:, 0], screen[:, 1]
    assert x.min() > 0 and y.min() > 0 and y.max() < PAGE_H, (x.min(), y.min(), y.max())
    assert x.max() < left, f"tissue reaches x = {x.max():.0f} px, the panel starts at {left:.0f}"


def test_a_75px_drag_moves_the_grab_point_most_of_the_pointer_offset(page, server):
    """A short pull follows the pointer (a long one is held at the pull's force cap, so a
    softer tissue goes further: tests/physics/test_drag.py)."""
    _textured(page)
    hide_overlays(page)
    server.loop.call(lambda s: s.set_playback(playing=False))
    try:
        st = server.loop.latest()
        (x0, y0), _right, sign = _grab_point(page, st.positions, 30, 0, 5)
        server.drag_log.clear()
        _press_and_move(page, x0, y0, sign * 15, 0)  # 5 x 15 px = 75 px
        assert poll(lambda: bool(server.loop.latest().drags), 30), server.drag_log[-3:]
        pointer = {}

        def followed():
            moves = [e for e in server.drag_log if e[1] in ("start", "update")]
            if not moves:
                return False
            hit, ptr = moves[0][2], moves[-1][3]
            drag = next(iter(server.loop.latest().drags.values()))
            pointer.update(offset=float(np.linalg.norm(ptr - hit)),
                           moved=float(np.linalg.norm(drag.anchor - drag.rest)))
            return pointer["offset"] > 0 and pointer["moved"] >= 0.5 * pointer["offset"]

        ok = poll(followed, 20, 0.25)
        print(f"\n75 px drag: pointer offset {pointer.get('offset', 0):.2f} mm, grab point moved "
              f"{pointer.get('moved', 0):.2f} mm")
        assert ok, pointer
        # the grab point and the target are shown
        assert server.viewer.overlays._marker_handles and all(
            h.visible for h in server.viewer.overlays._marker_handles.values())
        page.mouse.up()
        assert poll(lambda: not server.loop.latest().drags, 15), "release kept the drag"
    finally:
        server.loop.call(lambda s: s.set_playback(playing=True))


def _cyan_pixels(png: bytes, centre: np.ndarray, half: int = 30) -> int:
    """Pixels of the grab sphere's cyan (0, 200, 255), lit or shaded, within ``half`` px
    of ``centre`` (x, y) in a page screenshot; the tissue's texture has none."""
    import io

    from PIL import Image

    with Image.open(io.BytesIO(png)) as im:
        a = np.asarray(im.convert("RGB"), dtype=np.int32)
    x, y = (int(round(c)) for c in centre)
    r = a[max(y - half, 0):y + half, max(x - half, 0):x + half]
    red, green, blue = r[..., 0], r[..., 1], r[..., 2]
    return int(((blue > 120) & (green > 0.55 * blue) & (red < 0.45 * blue)).sum())


def test_the_grab_sphere_shows_on_the_textured_tissue(page, server):
    """The cyan grab sphere is drawn on the displayed surface (base surface on), not on
    the lattice's smooth surface under the relief (hidden: ~0 cyan pixels at the branch
    start for the README's 150 px pull at the centre)."""
    from tissue_app.rendering.shots import hold_pull
    from tissue_app.viewer.overlays import GRAB_NAME

    _textured(page)
    hide_overlays(page)
    try:
        hold_pull(server, server.viewer.camera_pose("front"), 150.0, PAGE_H, drag_id="sphere")
        assert poll(lambda: server.loop.latest().drags and GRAB_NAME in
                     server.viewer.overlays._marker_handles, 30)
        time.sleep(3.0)  # the tissue follows the pull; the follow frame settles
        grab = np.asarray(server.viewer.overlays._marker_handles[GRAB_NAME].position, float)
        (centre,), _ = _screen(page, grab[None])
        page.wait_for_timeout(1500)
        n = _cyan_pixels(page.screenshot(timeout=120_000), centre)
        print(f"\ngrab sphere at {centre.round(0)} px: {n} cyan pixels around it")
        assert n >= 30, f"the grab sphere is hidden: {n} cyan pixels near {centre}"
    finally:
        server.loop.call(lambda s: (s.end_all_drags(), s.set_playback(playing=True)))


#: The "refinement R" slider's hint tooltip is on screen.
_TIP_JS = """() => Array.from(document.querySelectorAll('.mantine-Tooltip-tooltip'))
  .some((e) => e.textContent.includes('display grid') && e.getBoundingClientRect().height > 0)"""

#: viser's Slider component state `dragging` (React hook: a boolean state followed by the
#: effect on [dragging]) of the slider under the point (x, y); it disables the hint. Read from
#: the committed tree: a DOM node keeps the fiber it was created with, which after later
#: renders may be the stale alternate (its state one render old: a CI run read `true` there
#: after the drag had ended), so the chain whose root is not the root's current is swapped.
_DRAGGING_JS = """([x, y]) => {
  const el = document.elementFromPoint(x, y);
  const key = el && Object.keys(el).find((k) => k.startsWith('__reactFiber$'));
  let start = key ? el[key] : null, top = start;
  while (top && top.return) top = top.return;
  if (start && top && top.stateNode && top.stateNode.current !== top && start.alternate) start = start.alternate;
  for (let f = start; f; f = f.return) {
    const h = f.memoizedState;
    if (typeof f.type === 'function' && h && typeof h.memoizedState === 'boolean' && h.next &&
        h.next.memoizedState && h.next.memoizedState.deps &&
        h.next.memoizedState.deps.length === 1) return h.memoizedState;
  }
  return null;
}"""


def _r_slider(page) -> dict:
    """The bounding box of the "refinement R" slider (the Mantine Slider on its row)."""
    box = page.get_by_text("refinement R", exact=True).first.bounding_box()
    mid = box["y"] + box["height"] / 2
    roots = page.locator(".mantine-Slider-root")
    for i in range(roots.count()):
        b = roots.nth(i).bounding_box()
        if b and abs(b["y"] + b["height"] / 2 - mid) < 15:
            return b
    raise AssertionError("no slider on the 'refinement R' row")


def _tooltip_on_hover(page, x: float, y: float, timeout_s: float = 15.0) -> bool:
    """Hover (x, y) and wait for the R slider's tooltip (the page renders a few frames a
    second in software WebGL: the 500 ms open delay takes seconds)."""
    page.mouse.move(x, y)
    t0 = time.time()
    while time.time() - t0 < timeout_s:
        page.wait_for_timeout(250)
        if page.evaluate(_TIP_JS):
            return True
        page.mouse.move(x + 1, y)
        page.mouse.move(x, y)
    return False


def test_slider_tooltips_come_back_after_a_drag(page, server):
    """Drags of "refinement R" released below the slider (each a mesh rebuild), then a
    hover: the tooltip shows. Then a press that ends without a mouseup (a pointercancel:
    the browser took the pointer), which left viser's Slider `dragging` (its hint
    disabled) on for good at the branch start: the keeper's window mouseup ends it."""
    _textured(page)
    hide_overlays(page)
    sb = _r_slider(page)
    cx, cy = sb["x"] + 0.3 * sb["width"], sb["y"] + sb["height"] / 2
    r0 = server.loop.simulation.scene.geometry.resolution
    # playback held still: the slider's state is under test, not the beating tissue, and a
    # still scene draws much faster in software WebGL (each input event and the tooltip's
    # open delay wait for frames: 34 s for this test while playing, 19 s paused)
    server.loop.call(lambda s: s.set_playback(playing=False))
    try:
        for k in range(3):
            x0 = sb["x"] + sb["width"] * (0.2 + 0.1 * k)
            page.mouse.move(x0, cy)
            page.mouse.down()
            for s in range(1, 6):
                page.mouse.move(x0 + 8 * s, cy + 12 * s)
            page.mouse.up()
            page.wait_for_timeout(1000)  # a few frames: the release is handled
            assert page.evaluate(_DRAGGING_JS, [cx, cy]) is False, f"drag {k}: still dragging"
            assert _tooltip_on_hover(page, cx, cy), f"drag {k}: no tooltip on hover"
        # a lost mouseup: React's onMouseDown on the slider's root (not its track, so
        # Mantine does not start scrubbing), then the press is cancelled
        page.mouse.move(20, PAGE_H - 20)
        page.evaluate("""([x, y]) => {
          const root = Array.from(document.querySelectorAll('.mantine-Slider-root')).find((e) => {
            const r = e.getBoundingClientRect();
            return Math.abs(r.top + r.height / 2 - y) < 15 && r.left < x && x < r.right;
          });
          const o = {bubbles: true, cancelable: true, clientX: x, clientY: y, pointerType: 'mouse'};
          root.dispatchEvent(new PointerEvent('pointerdown', o));
          root.dispatchEvent(new MouseEvent('mousedown', o));
        }""", [cx, cy])
        # React applies the press's state update on its next render, not inside dispatchEvent
        # (in one CI run the state was read before it: False)
        assert poll(lambda: page.evaluate(_DRAGGING_JS, [cx, cy]) is True, timeout=5.0), \
            "the press did not start a drag"
        # a real cancel comes tens of ms after the press at the earliest: let the render that
        # set the state also run its effects (the Slider's window mouseup listener) first
        page.wait_for_timeout(300)
        page.evaluate("""([x, y]) => document.elementFromPoint(x, y).dispatchEvent(
          new PointerEvent('pointercancel', {bubbles: true, pointerType: 'mouse'}))""", [cx, cy])
        # polled, not read once after 500 ms: the state changes on React's next render, and a
        # software-WebGL frame takes 0.1-0.9 s (without the keeper it stays set for good)
        assert poll(lambda: page.evaluate(_DRAGGING_JS, [cx, cy]) is False, timeout=5.0), \
            "pointercancel left it dragging"
        assert _tooltip_on_hover(page, cx, cy), "no tooltip after a cancelled press"
    finally:
        page.mouse.move(20, PAGE_H - 20)
        server.loop.post(lambda s: s.update_params({"geometry": {"resolution": r0}}))
        server.loop.call(lambda s: s.set_playback(playing=True))


#: The force-displacement chart as uPlot holds it: its scales and the data's maxima.
_FD_JS = """() => Object.values((window.__viserTestpoints || {}).uplots || {})
  .map(({chart}) => ({title: chart.root.querySelector('.u-title')?.textContent || '',
                      x: [chart.scales.x.min, chart.scales.x.max],
                      y: [chart.scales.y.min, chart.scales.y.max],
                      labels: chart.axes.map((a) => a.label || ''),
                      dx: Math.max(...chart.data[0]),
                      dy: Math.max(...chart.data.slice(1).map((c) => Math.max(...c)))}))
  .find((c) => c.title.includes('displacement'))"""


def test_the_force_displacement_chart_rescales_during_a_real_drag(page, server):
    """Mouse drags of 30 px and then 150 px: at each, the chart's x and y axes start at 0
    and the data's maximum fills at least 30 % of each (and stays inside). Fails before the
    server sent the ranges: viser's uPlot keeps its first range on data updates (the pull's
    line left the top, or a range set by the first samples)."""
    from .test_plots_browser import _exp, _open_folder

    _textured(page)
    hide_overlays(page)
    _open_folder(page, "Plots")
    server.loop.call(lambda s: s.set_playback(playing=False))
    seen = []

    def fills() -> bool:
        c = page.evaluate(_FD_JS)
        if not c:
            return False
        seen.append(c)
        return all(lo == 0 and 0.3 * hi <= top <= hi * (1 + 1e-9) and top > 0
                   for (lo, hi), top in ((c["x"], c["dx"]), (c["y"], c["dy"])))

    try:
        st = server.loop.latest()
        (x0, y0), _right, sign = _grab_point(page, st.positions, 30, 0, 5)
        _press_and_move(page, x0, y0, sign * 6, 0)  # 30 px
        assert poll(lambda: bool(server.loop.latest().drags), 30)
        assert poll(fills, 20, 0.5), f"30 px: {seen[-1:]}"
        first = seen[-1]
        for k in range(1, 6):  # on to 150 px, the button still down
            page.mouse.move(x0 + sign * (30 + 24 * k), y0, steps=3)
            page.wait_for_timeout(80)
        def mm(c):  # the displacement axis' maximum in mm (its label names the factor)
            return c["dx"] * 10.0 ** _exp(c["labels"][0])

        # (the pull's force cap holds the displacement near 1 mm: 2x the 30 px one)
        assert poll(lambda: fills() and mm(seen[-1]) > 1.5 * mm(first), 20, 0.5), \
            f"150 px: first {first}, last {seen[-1:]}"
        print(f"\nforce-displacement chart: 30 px {first}, 150 px {seen[-1]}")
    finally:
        page.mouse.up()
        server.loop.call(lambda s: (s.end_all_drags(), s.set_playback(playing=True)))


def test_a_small_window_frames_the_patch_clear_of_the_panel(page, server):
    """The page resized to 1024 x 700: the camera is framed again for the page's own size,
    and in every view the patch over its whole cycle stays on the canvas, left of the GUI
    panel. Before, every page got the 1280 x 800 framing: at 1024 x 700 the front view ran
    off the canvas's left edge (x = -24 px). "Follow" is off here: following, the patch is
    drawn moved by the shift of the phase it was paused at, which the whole cycle's points are
    not (they went up to ~150 px either way with the phase), and the framing is of the cycle."""
    w, h = 1024, 700
    _textured(page)
    hide_overlays(page)
    page.set_viewport_size({"width": w, "height": h})
    pts = server.loop.simulation.cycle_points(samples=16, stride=8)
    server.loop.call(lambda s: s.set_playback(playing=False))
    server.viewer.set_follow(False)
    seen = {}
    try:
        # the page reports its new size and its camera is framed again for it
        assert poll(lambda: (w, h) in server.viewer._pages.values(), 20, 0.1), \
            server.viewer._pages
        time.sleep(1.0)
        left = _panel_left(page)
        for view in ("front", "top", "side"):
            server.viewer.set_view(view)  # as the camera dropdown does
            time.sleep(2.0)
            seen[view], _ = _screen(page, pts)
    finally:
        server.viewer.set_follow(True)
        server.viewer.set_view("front")
        server.loop.call(lambda s: s.set_playback(playing=True))
        page.set_viewport_size({"width": PAGE_W, "height": PAGE_H})
    assert 0 < left < w, left
    for view, screen in seen.items():
        x, y = screen[:, 0], screen[:, 1]
        print(f"\n1024 x 700, {view}: patch x {x.min():.0f}..{x.max():.0f} px, "
              f"y {y.min():.0f}..{y.max():.0f} px, panel from x = {left:.0f} px")
        assert x.min() > 0 and y.min() > 0 and y.max() < h, (view, x.min(), y.min(), y.max())
        assert x.max() < left, f"{view}: tissue reaches x = {x.max():.0f} px, the panel at {left:.0f}"


def test_the_pulled_points_target_stays_under_the_pointer_in_every_mode(page, server):
    """A 150 px mouse pull held still, with "follow the tissue" on (playing and paused) and
    off: the drawn target (yellow sphere) projects within 12 px of the pointer. Before, with
    follow on it sat 80-100 px away (the view kept following the tissue under a held drag)."""
    from tissue_app.viewer.overlays import TARGET_NAME

    _textured(page)
    hide_overlays(page)
    out = {}
    try:
        for follow, playing in ((True, True), (True, False), (False, True)):
            server.viewer.set_follow(follow)
            server.loop.call(lambda s: s.set_playback(playing=False))  # a still grab point
            time.sleep(1.0)
            st = server.loop.latest()
            (x0, y0), _right, sign = _grab_point(page, st.positions, 30, 0, 5)
            server.loop.call(lambda s, p=playing: s.set_playback(playing=p))
            _press_and_move(page, x0, y0, sign * 30, 0)
            pointer = np.array([x0 + sign * 150, y0])
            assert poll(lambda: TARGET_NAME in server.viewer.overlays._marker_handles
                         and server.loop.latest().drags, 30)
            time.sleep(1.5)  # held still: the tissue beats, the view must not move
            dist = []
            for _ in range(3):
                tgt = np.asarray(server.viewer.overlays._marker_handles[TARGET_NAME].position, float)
                px = np.asarray(page.evaluate(_SCREEN_JS, [tgt.tolist()])["screen"][0])
                dist.append(float(np.linalg.norm(px - pointer)))
                page.wait_for_timeout(300)
            page.mouse.up()
            assert poll(lambda: not server.loop.latest().drags, 15)
            out[(follow, playing)] = max(dist)
    finally:
        page.mouse.up()
        server.viewer.set_follow(True)
        server.loop.call(lambda s: (s.end_all_drags(), s.set_playback(playing=True)))
    print(f"\ntarget to pointer, px (follow, playing): {out}")
    assert all(d < 12.0 for d in out.values()), out
