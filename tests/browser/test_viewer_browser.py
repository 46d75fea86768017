"""The viewer in a real headless Chromium: offline load, textured streaming, drag, clients.

Module layout: one demo server streaming a wavy 64 x 64 textured grid at 60 fps,
one Chromium, one main page (fixtures in conftest.py); tests that need another
page or server open it themselves.
"""

from __future__ import annotations

import io
import time

import numpy as np
import pytest
from PIL import Image

from tissue_app.rendering.chromium import (
    canvas_png,
    hide_overlays,
    is_local_url,
    mesh_state,
    wait_for_scene_ready,
)
from tissue_tools.viewer_demo import grid_surface, grid_topology, measure_update_rate

from .conftest import SMALL_H, SMALL_W, open_page

pytestmark = pytest.mark.browser


# ----------------------------------------------------------------------------- helpers


def tissue_stats(png: bytes) -> dict:
    """Pixel statistics of the tissue in a render.

    The background is white; the tissue mask is every pixel of the central
    box (middle 60 % of width and height) that differs from white by more
    than 12 in some channel (the untextured white mesh renders light grey). Returns the mask fraction of the box, the mean
    RGB of the tissue pixels and the standard deviation of their luminance.
    """
    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.float64)
    h, w, _ = img.shape
    box = img[int(0.2 * h) : int(0.8 * h), int(0.2 * w) : int(0.8 * w)]
    mask = (255.0 - box).max(axis=2) > 12.0
    px = box[mask]
    if len(px) == 0:
        return {"fraction": 0.0, "mean": (0.0, 0.0, 0.0), "lum_std": 0.0, "red_excess": 0.0}
    mean = px.mean(axis=0)
    lum = px @ np.array([0.299, 0.587, 0.114])
    return {
        "fraction": float(mask.mean()),
        "mean": tuple(float(x) for x in mean),
        "lum_std": float(lum.std()),
        "red_excess": float(mean[0] - max(mean[1], mean[2])),
    }


def foreign_fraction(rgb: np.ndarray) -> float:
    """Fraction of pixels that are neither white background nor tissue-coloured.

    Tissue pixels (the reddish texture, its yellow fat and purple vessels, and
    their anti-aliased edges on white) have R above G and B; GUI text is grey
    (R = G = B) and viser's buttons are blue.
    """
    non_bg = (255.0 - rgb).max(axis=2) > 30.0
    not_red = rgb[..., 0] - np.maximum(rgb[..., 1], rgb[..., 2]) < 8.0
    return float((non_bg & not_red).mean())


def assert_textured_tissue(stats: dict, label: str) -> None:
    assert stats["fraction"] > 0.25, f"{label}: tissue covers too little of the view: {stats}"
    assert stats["red_excess"] > 40.0, f"{label}: tissue is not reddish (no texture?): {stats}"
    assert stats["lum_std"] > 8.0, f"{label}: tissue colour is uniform (no texture?): {stats}"


_MATERIAL_JS = """
(name) => {
  const vm = window.__viserMutable;
  const root = vm && vm.nodeRefFromName[name];
  if (!root) return null;
  let mesh = null;
  root.traverse((o) => {
    if (mesh === null && o.isMesh && o.material && o.material.isMeshStandardMaterial) mesh = o;
  });
  if (mesh === null) return null;
  const g = mesh.geometry, m = mesh.material;
  const uv = g.attributes.uv;
  let uvMin = [1e9, 1e9], uvMax = [-1e9, -1e9];
  if (uv) for (let i = 0; i < uv.count; i++) {
    uvMin = [Math.min(uvMin[0], uv.getX(i)), Math.min(uvMin[1], uv.getY(i))];
    uvMax = [Math.max(uvMax[0], uv.getX(i)), Math.max(uvMax[1], uv.getY(i))];
  }
  return {
    type: m.type, flatShading: m.flatShading, hasMap: !!m.map,
    mapIsTexture: !!(m.map && m.map.isTexture),
    mapImageW: m.map && m.map.image ? m.map.image.width : 0,
    positionCount: g.attributes.position.count, positionVersion: g.attributes.position.version,
    uvCount: uv ? uv.count : 0, uvMin, uvMax,
    hasNormals: !!g.attributes.normal, visible: mesh.visible && root.visible,
  };
}
"""


def material_state(page, name: str = "/tissue/surface") -> dict | None:
    """The streamed mesh's three.js material and geometry, read from the scene graph."""
    return page.evaluate(_MATERIAL_JS, name)


def assert_texture_on_streamed_mesh(page, n_vertices: int) -> dict:
    st = material_state(page)
    assert st is not None, "streamed mesh not in the three.js scene"
    assert st["type"] == "MeshStandardMaterial" and not st["flatShading"], st
    assert st["hasMap"] and st["mapIsTexture"] and st["mapImageW"] > 0, f"no texture: {st}"
    assert st["uvCount"] == st["positionCount"] == n_vertices, f"uv / vertex mismatch: {st}"
    assert st["uvMin"][0] == pytest.approx(0.0, abs=1e-6), st
    assert st["uvMax"][1] == pytest.approx(1.0, abs=1e-6), st
    assert st["hasNormals"] and st["visible"], st
    return st


def wait_for_mesh(page, n_vertices: int, timeout: float = 20.0) -> None:
    """Wait until the streamed mesh has ``n_vertices`` positions, a map and matching uv."""
    page.wait_for_function(
        """(n) => {
          const root = window.__viserMutable.nodeRefFromName["/tissue/surface"];
          let mesh = null;
          if (root) root.traverse((o) => {
            if (!mesh && o.isMesh && o.material.isMeshStandardMaterial) mesh = o;
          });
          const g = mesh && mesh.geometry;
          return !!(g && g.attributes.position.count === n && mesh.material.map &&
                    g.attributes.uv && g.attributes.uv.count === n);
        }""",
        arg=n_vertices,
        timeout=timeout * 1000.0,
        polling=100,
    )


# ----------------------------------------------------------------------------- tests


def test_page_loads_offline(page_record, demo_app):
    """Every request the viewer page makes goes to this machine (no CDN, no share server)."""
    assert page_record.requests, "no requests recorded"
    assert any(u.startswith(demo_app.url) for u in page_record.requests), page_record.requests
    external = [u for u in page_record.requests + page_record.websockets if not is_local_url(u)]
    assert external == [], f"external requests: {external}"
    for ws in page_record.websockets:
        assert ws.startswith("ws://127.0.0.1:"), ws


def test_textured_mesh_visible_in_every_screenshot_while_streaming(page, demo_app):
    n_shots = 5
    versions, images = [], []
    for k in range(n_shots):
        png = canvas_png(page)
        stats = tissue_stats(png)
        assert_textured_tissue(stats, f"screenshot {k}")
        st = assert_texture_on_streamed_mesh(page, 64 * 64)
        versions.append(st["positionVersion"])
        images.append(np.asarray(Image.open(io.BytesIO(png)).convert("L"), dtype=np.int16))
        if k == 0:
            Image.open(io.BytesIO(png)).save("/tmp/tissue_browser_stream_0.png")
        page.wait_for_timeout(300)
    # It is streaming: the browser applied new vertex frames between shots ...
    assert versions[-1] > versions[0], f"positions never updated: {versions}"
    # ... and the picture changes (the surface moves).
    diffs = [np.abs(a - b).mean() for a, b in zip(images, images[1:], strict=False)]
    assert max(diffs) > 0.5, f"images do not change while streaming: {diffs}"
    assert demo_app.viewer.n_rejected == 0


def test_software_webgl_notice_hidden_from_page_screenshots(page):
    notices = page.locator(".mantine-Notifications-root").get_by_text("Software WebGL")
    assert notices.count() >= 1, "expected viser's software-WebGL notice under SwiftShader"
    hide_overlays(page)
    assert not notices.first.is_visible()
    png = page.screenshot(type="png")
    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.float64)
    # The notice sat at the top left (about 20em x 9em); now that area shows
    # only background or tissue.
    assert foreign_fraction(img[10:150, 10:300]) < 0.003


def test_drag_on_mesh_fires_callback_in_drag_direction(page, demo_app):
    demo_app.drags.clear()
    # Screen position of the surface centre, and the camera's right vector in
    # viser's world frame (three.js world is y-up; viser's root node rotates
    # its +z-up world into it, so undo the mesh node's world rotation).
    geo = page.evaluate(
        """() => {
          const vm = window.__viserMutable, cam = vm.camera;
          const node = vm.nodeRefFromName["/tissue/surface"];
          node.updateWorldMatrix(true, false);
          const centre = cam.position.clone().set(0, 0, 0).applyMatrix4(node.matrixWorld);
          const p = centre.project(cam);
          const rect = vm.canvas.getBoundingClientRect();
          const q = node.getWorldQuaternion(cam.quaternion.clone()).invert();
          const right = cam.position.clone().setFromMatrixColumn(cam.matrixWorld, 0)
            .applyQuaternion(q);
          return {x: rect.left + (p.x + 1) / 2 * rect.width,
                  y: rect.top + (1 - p.y) / 2 * rect.height,
                  right: [right.x, right.y, right.z]};
        }"""
    )
    x0, y0 = geo["x"], geo["y"]
    right = np.asarray(geo["right"])
    page.mouse.move(x0, y0)
    page.mouse.down()
    # Each input event waits for a (software-rendered) frame: keep moves few.
    for k in range(1, 7):
        page.mouse.move(x0 + 25 * k, y0)
        page.wait_for_timeout(60)
    page.mouse.up()
    assert demo_app.drags.wait_for_phase("end", timeout=5.0), demo_app.drags.snapshot()
    events = demo_app.drags.snapshot()
    phases = [e[1] for e in events]
    assert phases[0] == "start" and phases[-1] == "end", phases
    assert phases.count("start") == 1 and phases.count("end") == 1, phases
    assert phases.count("update") >= 2, phases
    hit = events[0][2]
    # The press hit the surface near its centre (the grid is 10 x 10 units).
    assert np.linalg.norm(hit[:2]) < 1.5, hit
    pointers = np.array([e[3] for e in events])
    motion = pointers[-1] - pointers[0]
    along = float(motion @ right)
    assert along > 1.0, f"pointer did not move right: motion {motion}, right {right}"
    assert along > 0.9 * np.linalg.norm(motion), (motion, right)
    # All events came from one client.
    assert len({e[0] for e in events}) == 1


def test_two_pages_see_the_same_mesh(browser_context, page, demo_app):
    second = open_page(browser_context, demo_app.url, size=(SMALL_W, SMALL_H))
    try:
        demo_app.streamer.pause()
        expected = demo_app.viewer.vertices
        js = """(name) => {
          const root = window.__viserMutable.nodeRefFromName[name];
          let mesh = null;
          root.traverse((o) => { if (!mesh && o.isMesh && o.material.isMeshStandardMaterial) mesh = o; });
          return Array.from(mesh.geometry.attributes.position.array);
        }"""
        deadline = time.monotonic() + 15.0
        while True:
            got = [np.asarray(p.evaluate(js, "/tissue/surface")).reshape(-1, 3)
                   for p in (page, second.page)]
            errs = [float(np.abs(g - expected).max()) for g in got]
            if max(errs) < 1e-5 or time.monotonic() > deadline:
                break
            page.wait_for_timeout(250)
        assert max(errs) < 1e-5, f"pages differ from the server's last frame: {errs}"
        # The late joiner got the texture too (keeper JS sent on connect).
        assert_texture_on_streamed_mesh(second.page, 64 * 64)
        assert_textured_tissue(tissue_stats(canvas_png(second.page)), "second page")
    finally:
        demo_app.streamer.resume()
        second.page.close()


def test_topology_change_keeps_texture(page, demo_app):
    """set_topology (a new display resolution) re-creates the mesh; the texture follows."""
    app = demo_app
    before = mesh_state(page)["keeper"]
    try:
        app.streamer.pause()
        faces, uv = grid_topology(32)
        app.viewer.set_topology(faces, uv, grid_surface(32, 0.3))
        app.streamer.resolution = 32
        app.streamer.resume()
        wait_for_mesh(page, 32 * 32)
        page.wait_for_timeout(800)
        assert_texture_on_streamed_mesh(page, 32 * 32)
        assert_textured_tissue(tissue_stats(canvas_png(page)), "after set_topology(32)")
    finally:
        app.streamer.pause()
        faces, uv = grid_topology(64)
        app.viewer.set_topology(faces, uv, grid_surface(64, 0.0))
        app.streamer.resolution = 64
        app.streamer.resume()
    wait_for_mesh(page, 64 * 64)
    wait_for_scene_ready(page, 20.0)
    assert_texture_on_streamed_mesh(page, 64 * 64)
    after = mesh_state(page)["keeper"]
    assert after["key"] == app.viewer._topology_key and after["renders"] > before["renders"], (before, after)
    # The UVs reach the page before the new mesh: no frame was drawn untextured.
    assert after["untexturedRenders"] == before["untexturedRenders"], (before, after)


def test_updates_reach_the_browser(page, demo_app):
    """Streamed frames are drawn (software WebGL: a few per second; numbers printed)."""
    rate = measure_update_rate(page, 3.0)
    assert rate is not None
    ms = np.asarray(demo_app.streamer.update_ms[-2000:])
    print(
        f"\n[viewer] browser drew {rate['updates']} vertex updates in {rate['seconds']:.2f} s "
        f"({rate['updates_per_s']:.1f}/s, {rate['frames_per_s']:.1f} frames/s); "
        f"server update() median {np.median(ms):.3f} ms, p95 {np.percentile(ms, 95):.3f} ms "
        f"at 64x64 ({demo_app.streamer.frames} frames sent)"
    )
    assert rate["updates"] >= 2, rate
    assert mesh_state(page)["keeper"]["attached"] is True


def test_render_screenshot_shows_texture_without_overlays(browser_context, demo_app, tmp_path):
    """tissue_app.rendering.capture.render_screenshot in page mode: tissue textured, GUI and notice hidden."""
    from tissue_app.rendering.capture import render_screenshot

    out = tmp_path / "shots" / "viewer.png"
    png = render_screenshot(
        demo_app.url, out, SMALL_W, SMALL_H, mode="page", camera=demo_app.viewer.camera_pose("front"),
        context=browser_context,
    )
    assert out.read_bytes() == png
    img = Image.open(io.BytesIO(png))
    assert img.size == (SMALL_W, SMALL_H)
    w = SMALL_W
    img.save("/tmp/tissue_browser_render_screenshot.png")
    assert_textured_tissue(tissue_stats(png), "render_screenshot")
    rgb = np.asarray(img.convert("RGB"), dtype=np.float64)
    # Where the notice (top left) and the GUI panel (top right) would be, every
    # pixel is background or tissue: no grey text, no blue buttons.
    for label, region in (("notice", rgb[10:150, 10:300]), ("panel", rgb[10:260, w - 300 : w - 10])):
        assert foreign_fraction(region) < 0.003, f"{label}: overlay pixels {foreign_fraction(region)}"


def test_texture_check_fails_without_texture(browser_context, demo_app, bare_demo_app):
    """Negative control: without the keeper JS the same checks detect the bare mesh."""
    demo_app.streamer.pause()  # the main page then stops drawing (on-demand frames)
    app = bare_demo_app
    app.streamer.resume()
    try:
        rec = open_page(browser_context, app.url, textured=False, size=(SMALL_W, SMALL_H))
        try:
            rec.page.wait_for_timeout(500)
            with pytest.raises(AssertionError):
                assert_texture_on_streamed_mesh(rec.page, 64 * 64)
            st = material_state(rec.page)
            assert st is not None and not st["hasMap"] and st["uvCount"] == 0, st
            stats = tissue_stats(canvas_png(rec.page))
            assert stats["fraction"] > 0.25, stats  # the mesh is there ...
            assert stats["red_excess"] < 10.0, stats  # ... white-grey, not reddish ...
            with pytest.raises(AssertionError):  # ... and the texture check fails
                assert_textured_tissue(stats, "untextured")
        finally:
            rec.page.close()
    finally:
        app.streamer.pause()
        demo_app.streamer.resume()
