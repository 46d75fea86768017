"""The whole app in a real headless Chromium: `tissue serve`'s server with the heart scene.

A real mouse drag on the tissue moves it in the drag direction (read back through the
REST API) and release lets it return; a GUI control change reaches the model; the
base-surface toggle changes the rendered image; two pages see the same tissue; a page
closed mid-drag leaves no force behind.
"""

from __future__ import annotations

import contextlib
import io

import httpx
import numpy as np
import pytest
from PIL import Image
from timing import poll

from tissue_app.rendering.chromium import canvas_png, hide_overlays, launch_context

from .conftest import SMALL_H, SMALL_W, open_page, start_logged_server

pytestmark = pytest.mark.browser

#: The server runs with a token, as an exposed one must: the first page opens
#: ``/?token=...`` (the front sets its cookie and redirects), later pages of the same
#: browser context need only the cookie; REST calls send the bearer header.
TOKEN = "browser-test-token"


@pytest.fixture(scope="module")
def app_server():
    srv = start_logged_server(token=TOKEN)  # drag_log: every drag phase viser delivered
    try:
        yield srv
    finally:
        srv.stop()


@pytest.fixture(scope="module")
def api(app_server):
    with httpx.Client(base_url=app_server.api_url, timeout=30,
                      headers={"Authorization": f"Bearer {TOKEN}"}) as client:
        yield client


#: Wider than the demo pages, so the GUI panel (right) leaves the tissue uncovered.
APP_W, APP_H = 1100, 640


@pytest.fixture(scope="module")
def context():
    with launch_context(APP_W, APP_H) as ctx:
        yield ctx


@pytest.fixture(scope="module")
def page(context, app_server):
    rec = open_page(context, f"{app_server.viewer_url}?token={TOKEN}", size=(APP_W, APP_H))
    assert "token" not in rec.page.url, "the login redirect must drop the token from the URL"
    hide_overlays(rec.page)
    try:
        yield rec.page
    finally:
        with contextlib.suppress(Exception):
            rec.page.close()




_SCREEN_JS = """
(pts) => {
  const vm = window.__viserMutable, cam = vm.camera;
  const node = vm.nodeRefFromName["/tissue/surface"];
  node.updateWorldMatrix(true, false);
  const rect = vm.canvas.getBoundingClientRect();
  const q = node.getWorldQuaternion(cam.quaternion.clone()).invert();
  const right = cam.position.clone().setFromMatrixColumn(cam.matrixWorld, 0).applyQuaternion(q);
  const out = pts.map(([x, y, z]) => {
    const p = cam.position.clone().set(x, y, z).applyMatrix4(node.matrixWorld).project(cam);
    return [rect.left + (p.x + 1) / 2 * rect.width, rect.top + (1 - p.y) / 2 * rect.height];
  });
  return {screen: out, right: [right.x, right.y, right.z]};
}
"""


def _screen(page, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Screen pixels (K, 2) of world points (K, 3) and the camera's right vector in world.

    Waits until the page's camera has settled (a newly connected page applies the
    server's initial camera a moment after its scene is ready)."""
    pts = np.asarray(points, float).tolist()
    prev = None
    for _ in range(30):
        out = page.evaluate(_SCREEN_JS, pts)
        cur = np.asarray(out["screen"])
        if prev is not None and np.abs(cur - prev).max() < 0.5:
            return cur, np.asarray(out["right"])
        prev = cur
        page.wait_for_timeout(200)
    raise AssertionError(f"the page's camera never settled: {prev}")


def _grab_point(page, positions: np.ndarray, dx: float, dy: float, moves: int):
    """An interior particle whose press point and whole drag path (or the mirrored
    path, -dx, -dy) are on the 3D canvas (not under the GUI panel; the beating
    heart moves a few mm). Returns (screen point (2,), camera right (3,), sign):
    drag by ``sign * (dx, dy)`` per move."""
    n = int(round(np.sqrt(len(positions))))
    interior = [i * n + j for i in range(3, n - 3) for j in range(3, n - 3)]
    mid = (n // 2) * n + n // 2
    interior.sort(key=lambda k: abs(k // n - mid // n) + abs(k % n - mid % n))
    screen, right = _screen(page, positions[interior])
    for sign in (1.0, -1.0):
        for x, y in screen:
            path = [[x + sign * dx * t, y + sign * dy * t] for t in range(moves + 1)]
            on_canvas = page.evaluate(
                """(pts) => pts.every(([x, y]) => {
                     const e = document.elementFromPoint(x, y);
                     return !!e && e.tagName === 'CANVAS';
                   })""", path)
            if on_canvas:
                return np.array([x, y]), right, sign
    raise AssertionError("no particle with a drag path on the canvas")


def _state(api) -> dict:
    st = api.get("/api/state").json()
    st["positions"] = np.asarray(st["positions"])
    st["rest_positions"] = np.asarray(st["rest_positions"])
    return st


def _press_and_move(page, x0: float, y0: float, dx: float, dy: float, moves: int = 5) -> None:
    """Hover, press the left button and move in steps (the button stays down).

    Software WebGL draws a few frames per second and each input event waits for
    one: hover first so the pointer is over the mesh before the press. The page is
    brought to the front first: Chromium draws only a window's active tab at full rate
    (a background tab about one frame per second, measured: 17 s for this drag)."""
    page.bring_to_front()
    page.mouse.move(x0 - 3, y0)
    page.wait_for_timeout(250)
    page.mouse.move(x0, y0)
    page.wait_for_timeout(250)
    page.mouse.down()
    page.wait_for_timeout(150)
    for k in range(1, moves + 1):
        page.mouse.move(x0 + dx * k, y0 + dy * k, steps=3)
        page.wait_for_timeout(80)


def _drag_ids(app_server) -> list[str]:
    return app_server.loop.call(lambda sim: sim.drag_ids())


@pytest.fixture
def paused(api, app_server):
    """Playback held still, so that every deviation from rest is the drag's (and the view:
    "follow the tissue" off, so its low-pass does not move the picture after the pause)."""
    api.post("/api/playback", json={"playing": False})
    app_server.viewer.set_follow(False)
    yield
    app_server.viewer.set_follow(True)
    api.post("/api/playback", json={"playing": True})


def test_mouse_drag_moves_the_tissue_and_release_lets_it_return(page, api, app_server, paused):
    st = _state(api)
    (x0, y0), right, sign = _grab_point(page, st["positions"], 30, 0, 5)
    right = sign * right  # the drag's direction in the world
    _press_and_move(page, x0, y0, sign * 15, 0)  # 75 px: within the pull's force cap
    assert poll(lambda: len(_drag_ids(app_server)) == 1, 20), (
        f"the drag did not reach the model: viser delivered {app_server.drag_log[-5:]}")
    moved = {}

    def pulled():
        s = _state(api)
        dev = s["positions"] - s["rest_positions"]
        k = int(np.argmax(np.linalg.norm(dev, axis=1)))
        moved.update(dev=dev[k], along=float(dev[k] @ right))
        return moved["along"] > 0.1

    assert poll(pulled, 10), f"tissue did not move right: {moved}"
    assert moved["along"] > 0.5 * np.linalg.norm(moved["dev"]), moved  # mostly along the drag
    page.mouse.up()
    assert poll(lambda: _drag_ids(app_server) == [], 10), "release did not remove the force"

    def returned():
        s = _state(api)
        return np.abs(s["positions"] - s["rest_positions"]).max() < 1e-3

    assert poll(returned, 20), "the tissue did not return to rest after release"


def _set_gui_number(page, label: str, value: float) -> None:
    """Type a value into the number box of the GUI control labelled ``label``."""
    box = page.evaluate(
        """(label) => {
          const lab = Array.from(document.querySelectorAll('label'))
                           .find(l => l.innerText.trim() === label);
          if (!lab) return null;
          let row = lab;
          for (let i = 0; i < 6 && row; i++) {
            row = row.parentElement;
            const inp = row && row.querySelector('input[type=text]');
            if (inp) { inp.setAttribute('data-test-target', label); return true; }
          }
          return null;
        }""",
        label,
    )
    assert box, f"no GUI number box for {label!r}"
    inp = page.locator(f'input[data-test-target="{label}"]')
    inp.click()
    inp.fill(str(value))
    inp.press("Enter")


def test_gui_control_change_reaches_the_model(page, api):
    _set_gui_number(page, "drag stiffness (force/mm)", 33)
    assert poll(lambda: api.get("/api/params").json()["interaction"]["drag_stiffness"] == 33, 10)
    # ... and a change through the API shows in the GUI.
    api.patch("/api/params", json={"interaction": {"drag_stiffness": 21}})
    assert poll(lambda: page.evaluate(
        """() => Array.from(document.querySelectorAll('input[type=text]'))
                      .some(i => i.getAttribute('data-test-target') ===
                                 'drag stiffness (force/mm)' && i.value === '21')"""), 10)


_POSITIONS_JS = """
() => {
  const root = window.__viserMutable.nodeRefFromName["/tissue/surface"];
  let mesh = null;
  root.traverse((o) => { if (!mesh && o.isMesh) mesh = o; });
  return Array.from(mesh.geometry.attributes.position.array.slice(0, 3 * 200));
}
"""


def _synced(page, app_server, timeout: float = 30.0) -> None:
    """Wait until the page shows the server's last frame (software WebGL lags)."""
    def same():
        got = np.asarray(page.evaluate(_POSITIONS_JS))
        want = app_server.viewer.vertices.reshape(-1)[: len(got)]
        return len(got) == len(want) and np.abs(got - want).max() < 1e-5

    assert poll(same, timeout, 0.25), "the page never caught up with the server's frame"
    page.wait_for_timeout(500)  # and drew it


def _canvas(page) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(canvas_png(page))).convert("RGB"), dtype=np.float64)


def test_base_surface_toggle_changes_the_rendered_image(page, api, app_server, paused):
    try:
        _synced(page, app_server)
        a, b = _canvas(page), (page.wait_for_timeout(700), _canvas(page))[1]
        still = np.abs(a - b).mean()
        shown = np.array(app_server.viewer.vertices, copy=True)
        page.get_by_label("base surface").click()
        assert poll(lambda: api.get("/api/params").json()["geometry"]["base_surface"]["enabled"]
                     is False, 10)
        # the frame without it: the next tick computes it (the page shows it once drawn)
        assert poll(lambda: not np.array_equal(app_server.viewer.vertices, shown), 10), \
            "no frame without the base surface"
        _synced(page, app_server)
        c = _canvas(page)
        changed = np.abs(a - c).mean()
        assert changed > 3 * still + 0.5, (still, changed)
    finally:
        api.patch("/api/params", json={"geometry": {"base_surface": {"enabled": True}}})




def test_two_pages_see_the_same_tissue(context, page, api, app_server, paused):
    second = open_page(context, app_server.viewer_url, size=(SMALL_W, SMALL_H))
    try:
        _synced(page, app_server)
        _synced(second.page, app_server)
        a = np.asarray(page.evaluate(_POSITIONS_JS))
        b = np.asarray(second.page.evaluate(_POSITIONS_JS))
        server = app_server.viewer.vertices.reshape(-1)[: 3 * 200]
        np.testing.assert_allclose(a, b, atol=1e-5)
        np.testing.assert_allclose(a, server, atol=1e-5)
    finally:
        second.page.close()


def test_a_page_closed_mid_drag_leaves_no_force(context, api, app_server, paused):
    # Paused while pressing: with software WebGL the drawn frame lags the beating heart
    # by up to a second, so a press aimed at a particle could miss the moving mesh.
    rec = open_page(context, app_server.viewer_url, size=(APP_W, APP_H))
    hide_overlays(rec.page)
    st = _state(api)
    (x0, y0), _right, sign = _grab_point(rec.page, st["positions"], 0, -25, 3)
    _press_and_move(rec.page, x0, y0, 0, sign * -25, moves=3)
    assert poll(lambda: len(_drag_ids(app_server)) == 1, 20), (
        f"the drag did not start: viser delivered {app_server.drag_log[-5:]}, press at {(x0, y0)}")
    rec.page.close()  # no mouse up: the browser goes away mid-drag
    assert poll(lambda: _drag_ids(app_server) == [], 15), "a force was left behind"


def test_api_screenshot_is_a_real_render_of_the_tissue(page, api):
    r = api.get("/api/screenshot.png", params={"width": 480, "height": 320}, timeout=120)
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    img = np.asarray(Image.open(io.BytesIO(r.content)).convert("RGB"), dtype=np.float64)
    assert img.shape == (320, 480, 3)
    red = (img[..., 0] > img[..., 1] + 40) & (img[..., 0] > img[..., 2] + 30)
    # the patch fills 10-12 % of a 480 x 320 canvas as the beat goes (framed clear of the
    # GUI panel the shot's page has); an empty or untextured canvas has none of it
    assert red.mean() > 0.05, f"no tissue in the render: {red.mean():.3f} reddish"
    assert img[red].std() > 5  # textured, not a flat colour
