"""The viewer (app/viewer/mesh.py and its server, carrier and keeper) without a browser: frame validation, topology, camera, drag plumbing, server.

(These need a viser server but no Chromium, so they are not marked ``browser``.)
"""

from __future__ import annotations

import base64
import io
import json
import math
import time
from types import SimpleNamespace

import numpy as np
import pytest

from tissue_app.viewer.camera import OBLIQUE_VIEW_DEG, camera_for_surface, surface_frame
from tissue_app.viewer.mesh import MESH_NAME, TissueViewer
from tissue_app.viewer.overlays import GRAB_NAME
from tissue_app.viewer.texture_carrier import keeper_source, texture_carrier_glb
from tissue_app.viewer.viser_server import create_server, server_url
from tissue_tools.viewer_demo import grid_surface, grid_topology, procedural_texture

from .conftest import free_port


@pytest.fixture(scope="module")
def server():
    srv = create_server("127.0.0.1", free_port())
    try:
        yield srv
    finally:
        srv.stop()


@pytest.fixture
def viewer(server):
    faces, uv = grid_topology(16)
    v = TissueViewer(server, faces, uv, procedural_texture(64), grid_surface(16, 0.0))
    try:
        yield v
    finally:
        v.close()


def test_update_casts_to_float32_and_streams(viewer):
    frame = grid_surface(16, 0.5)
    assert viewer.update(frame) is True
    sent = viewer.mesh_handle.vertices
    assert sent.dtype == np.float32
    np.testing.assert_allclose(sent, frame.astype(np.float32))
    np.testing.assert_allclose(viewer.vertices, frame.astype(np.float32))
    assert viewer.n_updates == 1


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf, 1e39])
def test_update_refuses_non_finite_and_keeps_last_good_frame(viewer, bad):
    good = grid_surface(16, 0.25)
    assert viewer.update(good)
    frame = grid_surface(16, 0.75)
    frame[37, 1] = bad  # 1e39 is finite in float64 but inf in float32
    assert viewer.update(frame) is False
    np.testing.assert_allclose(viewer.mesh_handle.vertices, good.astype(np.float32))
    np.testing.assert_allclose(viewer.vertices, good.astype(np.float32))
    assert viewer.n_rejected == 1
    assert np.isfinite(viewer.mesh_handle.vertices).all()


def test_update_refuses_wrong_vertex_count(viewer):
    assert viewer.update(grid_surface(8, 0.0)) is False
    assert viewer.n_rejected == 1


def test_constructor_validates_inputs(server):
    faces, uv = grid_topology(8)
    verts = grid_surface(8)
    tex = procedural_texture(32)
    bad_faces = faces.copy()
    bad_faces[3, 2] = 64
    with pytest.raises(ValueError, match="faces"):
        TissueViewer(server, bad_faces, uv, tex, verts, name="/t/a")
    with pytest.raises(ValueError, match="uv"):
        TissueViewer(server, faces, uv[:-1], tex, verts, name="/t/b")
    with pytest.raises(ValueError, match="texture"):
        TissueViewer(server, faces, uv, tex.astype(np.float32), verts, name="/t/c")
    nan_verts = verts.copy()
    nan_verts[5, 0] = np.nan
    with pytest.raises(ValueError, match="row 5"):
        TissueViewer(server, faces, uv, tex, nan_verts, name="/t/d")


def test_set_topology_replaces_mesh_and_keeps_drag(viewer):
    calls = []
    viewer.set_drag_callback(lambda *a: calls.append(a))
    old = viewer.mesh_handle
    faces, uv = grid_topology(8)
    viewer.set_topology(faces, uv, grid_surface(8, 0.0))
    assert viewer.mesh_handle is not old
    assert viewer.mesh_handle.vertices.shape == (64, 3)
    assert viewer.faces.shape == (2 * 7 * 7, 3)
    # The new handle has a drag binding; streaming at the new size works.
    assert viewer.mesh_handle._impl.drag_cb, "drag callback lost on set_topology"
    assert viewer.update(grid_surface(8, 0.1)) is True
    assert viewer.update(grid_surface(16, 0.1)) is False


def test_grab_sphere_sits_on_the_drawn_vertex_nearest_the_grab_for_the_whole_drag(viewer):
    frame = grid_surface(16, 0.0)
    viewer.update(frame)
    k = 5 * 16 + 7
    under = frame[k] - np.array([0.0, 0.0, 0.3])  # a grab point under the drawn surface
    viewer.overlays.show_drag(under, under + 1.0)
    np.testing.assert_allclose(viewer.overlays._marker_handles[GRAB_NAME].position, frame[k], atol=1e-6)
    moved = frame + np.array([0.5, 0.0, 0.0])  # the drawn tissue moves: the sphere with it
    viewer.update(moved)
    viewer.overlays.show_drag(under + 10.0, under + 1.0)  # the same drag: the vertex is kept
    np.testing.assert_allclose(viewer.overlays._marker_handles[GRAB_NAME].position, moved[k], atol=1e-6)
    viewer.overlays.hide_drag()
    viewer.overlays.show_drag(moved[3], moved[3] + 1.0)  # a new drag picks its own vertex
    np.testing.assert_allclose(viewer.overlays._marker_handles[GRAB_NAME].position, moved[3], atol=1e-6)


def test_drag_forwarding_and_disconnect_releases(viewer):
    calls = []
    viewer.set_drag_callback(lambda cid, phase, hit, ptr: calls.append((cid, phase, hit, ptr)))
    viewer.drags.forward(7, "start", (1.0, 2.0, 3.0), (1.0, 2.0, 3.0))
    viewer.drags.forward(7, "update", (1.0, 2.0, 3.0), (1.5, 2.0, 3.0))
    assert [c[1] for c in calls] == ["start", "update"]
    assert calls[1][3].dtype == np.float64 and calls[1][3].shape == (3,)
    # Client 7 disconnects mid-drag: a synthetic "end" releases its force.
    viewer._on_disconnect(SimpleNamespace(client_id=7))
    assert [c[1] for c in calls] == ["start", "update", "end"]
    np.testing.assert_allclose(calls[-1][3], [1.5, 2.0, 3.0])
    # A client without an active drag: nothing.
    viewer._on_disconnect(SimpleNamespace(client_id=8))
    assert len(calls) == 3


def test_keeper_source_flips_v_for_gltf_texture():
    _, uv = grid_topology(4)
    src = keeper_source(MESH_NAME, MESH_NAME + "_texture", uv, 3)
    cfg = json.loads(src[src.rindex("(") + 1 : src.rindex(")")])
    assert cfg["mesh"] == MESH_NAME and cfg["count"] == 16 and cfg["key"] == 3
    sent = np.frombuffer(base64.b64decode(cfg["uv"]), dtype=np.float32).reshape(-1, 2)
    np.testing.assert_allclose(sent[:, 0], uv[:, 0])
    np.testing.assert_allclose(sent[:, 1], 1.0 - uv[:, 1])
    assert src.lstrip().startswith("//") and "__viserMutable" in src


def test_texture_carrier_glb_holds_the_image_and_no_draco():
    import trimesh

    from tissue.texture import load_texture

    tex = load_texture()  # the real 1024 x 1024 texture: the carrier stores it as JPEG
    glb = texture_carrier_glb(tex)
    assert glb[:4] == b"glTF"
    assert b"draco" not in glb.lower()
    assert b"image/jpeg" in glb and len(glb) < 0.2 * tex.nbytes  # compressed, not a raw PNG
    scene = trimesh.load(io.BytesIO(glb), file_type="glb")
    (mesh,) = scene.geometry.values()
    image = np.asarray(mesh.visual.material.baseColorTexture.convert("RGB")).astype(float)
    assert image.shape == tex.shape
    # lossy but faithful: PSNR measured 38.8 dB (JPEG quality as re-encoded by trimesh)
    psnr = 10 * np.log10(255.0**2 / np.mean((image - tex) ** 2))
    assert psnr > 33.0, psnr


def test_camera_front_looks_along_normal_with_texture_up():
    faces, uv = grid_topology(16)
    verts = grid_surface(16, 0.0)
    centroid, n, a, b, radius = surface_frame(verts, faces, uv)
    assert n[2] > 0.98, n  # the wavy grid faces +z on average
    assert b[1] > 0.98, b  # v grows along +y
    np.testing.assert_allclose(np.cross(a, b), n, atol=1e-9)
    pose = camera_for_surface(verts, faces, "front", uv=uv, fov_deg=50.0)
    d = pose.position - pose.look_at
    np.testing.assert_allclose(pose.look_at, centroid)
    assert d @ n / np.linalg.norm(d) > 0.99
    # The whole patch fits the vertical field of view (its in-plane extent, not
    # the bounding sphere: the camera frames the surface tightly).
    half_height = np.abs((verts - centroid) @ b).max()
    assert np.linalg.norm(d) * math.tan(math.radians(25.0)) >= half_height
    assert np.linalg.norm(d) * math.sin(math.radians(25.0)) < radius  # and not loosely
    np.testing.assert_allclose(pose.up, b, atol=1e-9)
    for view in ("top", "side"):
        p = camera_for_surface(verts, faces, view, uv=uv)
        dv = (p.position - p.look_at) / np.linalg.norm(p.position - p.look_at)
        tilt = math.cos(math.radians(OBLIQUE_VIEW_DEG))
        assert dv @ n == pytest.approx(tilt, abs=0.02), (view, dv)  # tilted, normal side
        assert abs(p.up @ dv) < 1e-9
    with pytest.raises(ValueError):
        camera_for_surface(verts, faces, "back")
    params = pose.url_params()
    assert set(params) == {"initialCameraPosition", "initialCameraLookAt", "initialCameraUp"}
    assert len(params["initialCameraPosition"].split(",")) == 3


def test_close_unregisters_client_hooks(server):
    faces, uv = grid_topology(4)
    n_before = len(server._client_connect_cb)
    v = TissueViewer(server, faces, uv, procedural_texture(16), grid_surface(4), name="/t/close")
    assert len(server._client_connect_cb) == n_before + 1
    v.close()
    assert len(server._client_connect_cb) == n_before
    assert v.update(grid_surface(4)) is False


def test_server_is_local_and_busy_port_shifts(server):
    assert server.get_host() == "127.0.0.1"
    port = server.get_port()
    other = create_server("127.0.0.1", port)
    try:
        assert other.get_port() > port
        assert server_url(other) == f"http://127.0.0.1:{other.get_port()}/"
    finally:
        other.stop()


def test_share_button_is_off(server):
    buffer = server._websock_server._broadcast_buffer
    with buffer.buffer_lock:
        themes = [m for m in buffer.message_from_id.values() if type(m).__name__ == "ThemeConfigurationMessage"]
    assert themes, "no theme message"
    assert themes[-1].show_share_button is False


def _slide(viewer, frames: int, step: float, start: float = 0.0) -> float:
    """Stream ``frames`` frames of the grid sliding along x by ``step`` each, 10 ms apart."""
    x = start
    for _ in range(frames):
        x += step
        viewer.update(grid_surface(16, 0.0) + np.array([x, 0.0, 0.0], dtype=np.float32))
        time.sleep(0.01)
    return x


def test_follow_holds_the_view_still_while_a_drag_is_held(viewer):
    """With "follow the tissue" on, the frame the tissue hangs under does not move while a
    drag is held (the grabbed point's target stays under the pointer), and follows again after."""
    viewer.set_view("front")  # framing starts the follow
    x = _slide(viewer, 10, 0.2)
    before = np.array(viewer._root.position)
    viewer.drags.forward(3, "start", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    x = _slide(viewer, 20, 0.2, x)
    np.testing.assert_array_equal(np.array(viewer._root.position), before)
    viewer.drags.forward(3, "end", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    _slide(viewer, 20, 0.2, x)
    assert np.abs(np.array(viewer._root.position) - before).max() > 0.5


def test_turning_follow_on_applies_at_once_without_a_new_frame(viewer):
    viewer.set_view("front")
    viewer.set_follow(False)
    _slide(viewer, 10, 1.0)  # the tissue moves 10 units in a still view
    still = np.array(viewer._root.position)
    viewer.set_follow(True)  # paused: no frame comes after this
    now = np.array(viewer._root.position)
    assert np.abs(now - still).max() > 5.0  # moved at the toggle, not at the next frame
    drawn = viewer.vertices.mean(axis=0) + now  # where the tissue's centre is drawn
    np.testing.assert_allclose(drawn, viewer.follower._ref, atol=1e-4)
