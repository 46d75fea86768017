"""Issue 11 (exposure): one regression test per break, named after it, against a real
server started with a token (``tissue serve --token T``: the viewer and the API behind one
ASGI front on 127.0.0.1). Every connection goes to 127.0.0.1.

Each of these failed on the main branch before the front (af8b2ec / 35f2ecd): the
websocket took no token and any Origin-less or DNS-rebound client, a foreign Origin was
dropped only at its first camera message, a duplicate Host failed open, the GUI took mass
1e-9, screenshots ran concurrently at 4096 px without a token, /api/mesh was unbounded, and
a suspended client kept its drag for as long as its TCP connection lived.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import pytest
import websockets
from tabs import bypass_front

import tissue_app.rendering.capture as screenshot_module
import tissue_app.server as server_module
import tissue_app.viewer.view as tab_module
import tissue_app.web.api.app as api_module
from tissue_tools.viser_client import ViewerClient, encode_client_message

from .conftest import REPO, make_api, start_live_server, wait_for

TOKEN = "t0k-" + "x" * 20
AUTH = {"Authorization": f"Bearer {TOKEN}"}
EVIL = "evil.example"


@pytest.fixture(scope="module")
def srv():
    s = start_live_server(token=TOKEN)
    try:
        yield s
    finally:
        s.stop()


@pytest.fixture
def server(srv):
    yield srv
    srv.loop.call(lambda sim: (sim.end_all_drags(), sim.clear_loads(), sim.reset()))


def _port(srv) -> int:
    return int(srv.viewer_url.rstrip("/").rsplit(":", 1)[1])


async def _handshake_status(srv, headers: dict) -> int | None:
    """The HTTP status a websocket handshake gets (None: it was accepted)."""
    try:
        ws = await websockets.connect(srv.viewer_url.replace("http", "ws"),
                                      additional_headers=headers, open_timeout=10,
                                      subprotocols=[f"viser-v{_viser_version()}"])
    except websockets.InvalidStatus as exc:
        return exc.response.status_code
    await ws.close()
    return None


def _viser_version() -> str:
    import viser

    return viser.__version__


def test_break1_viewer_websocket_needs_the_token_and_refuses_rebound_hosts(server):
    port = _port(server)
    cases = {
        "no Origin, no token": {},
        "own Origin, no token": {"Origin": f"http://127.0.0.1:{port}"},
        "wrong token": {"Authorization": "Bearer wrong"},
        "DNS rebinding, with the token": {**AUTH, "Host": f"{EVIL}:{port}",
                                          "Origin": f"http://{EVIL}:{port}"},
    }
    for what, headers in cases.items():
        assert asyncio.run(_handshake_status(server, headers)) in (400, 401, 403), what
    assert asyncio.run(_handshake_status(server, AUTH)) is None, "the token opens the viewer"

    # viser's own port (loopback) takes no connection that bypasses the front.
    assert asyncio.run(bypass_front(server.viser.get_port())) == (0, True)
    assert not server.loop.latest().drags
    # REST, docs and the viewer page need the token too (health is public, scene-free).
    with httpx.Client(base_url=server.api_url) as h:  # the same origin as viewer_url now
        for path in ("/", "/api/state", "/api/params", "/openapi.json", "/docs"):
            assert h.get(path).status_code == 401, path
            assert h.get(path, headers=AUTH).status_code == 200, path
        assert h.post("/api/reset").status_code == 401
        assert h.get("/api/health").json()["scene"] is None


def test_break1_login_url_sets_an_httponly_samesite_cookie_and_redirects(server):
    with httpx.Client(base_url=server.viewer_url) as h:
        page = h.get("/", headers={"Accept": "text/html"})
        assert page.status_code == 401 and "<form" in page.text  # the login form
        r = h.get(f"/?token={TOKEN}&fixedDpr=1")
        assert r.status_code == 303 and r.headers["location"] == "/?fixedDpr=1"
        cookie = r.headers["set-cookie"].lower()
        assert "httponly" in cookie and "samesite=strict" in cookie and TOKEN not in cookie
        assert h.get("/api/state").status_code == 200  # the cookie now authenticates
        assert h.get("/?token=wrong").status_code == 401


def test_break2_gui_refuses_values_its_sliders_forbid(server):
    """A raw GUI message with mass 1e-9 (the control's minimum is 1e-4) changes nothing
    and the control is reverted for every viewer."""
    from viser import _messages as vm

    handle = server.gui._handles[("physics", "mass")]  # noqa: SLF001

    async def run():
        c = ViewerClient(server.viewer_url)
        await c.connect(token=TOKEN)
        assert await asyncio.to_thread(wait_for, lambda: server.viser.get_clients(), 10)
        for value in (1e-9, 1e9):
            await c.send(encode_client_message(vm.GuiUpdateMessage(handle._impl.uuid, {"value": value})))
        integ = server.gui._handles[("physics", "integrator")]  # noqa: SLF001
        await c.send(encode_client_message(vm.GuiUpdateMessage(integ._impl.uuid, {"value": "rk99"})))
        await asyncio.sleep(1.0)
        await c.close()

    asyncio.run(run())
    params = server.loop.call(lambda sim: sim.params())
    assert params["physics"]["mass"] == 0.01
    assert params["physics"]["integrator"] == "symplectic"
    assert wait_for(lambda: handle.value == 0.01, 5), handle.value
    assert "refused" in server.loop.simulation.message


def test_break3_foreign_origin_websocket_refused_at_the_handshake(server):
    """Refused before viser sees it: no GUI state, no mesh, even with the token and
    without ever sending a camera message."""
    before = set(server.viser.get_clients())  # an earlier test's client may still be leaving
    port = _port(server)
    for origin in (f"http://{EVIL}", f"http://{EVIL}:{port}", "null"):
        assert asyncio.run(_handshake_status(server, {**AUTH, "Origin": origin})) == 403
    assert set(server.viser.get_clients()) <= before, "a refused handshake reached viser"
    assert server.viser._websock_server._live_connections.keys() <= {  # noqa: SLF001
        c for c in server.viser.get_clients()}


def test_break3_duplicate_host_header_fails_closed(server):
    port = _port(server)
    req = (f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nHost: {EVIL}:{port}\r\n"
           f"Authorization: Bearer {TOKEN}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
           "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n"
           f"Sec-WebSocket-Protocol: viser-v{_viser_version()}\r\n\r\n")
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
        s.sendall(req.encode())
        status = s.recv(200).split(b"\r\n", 1)[0]
    assert b" 101 " not in status and (b" 400 " in status or b" 403 " in status), status


def test_a_viewer_message_over_the_limit_closes_that_socket_only(server):
    """A client message over ``CLIENT_MAX_MESSAGE`` ends that websocket (1009, before the
    relay sees it); a second tab on the same server keeps getting frames."""
    from tissue_app.web.proxy import CLIENT_MAX_MESSAGE

    async def main():
        other = ViewerClient(server.viewer_url, decode=True)
        await other.connect(token=TOKEN)
        ws = await websockets.connect(server.viewer_url.replace("http", "ws"),
                                      additional_headers=AUTH, open_timeout=10,
                                      subprotocols=[f"viser-v{_viser_version()}"],
                                      max_size=None, ping_interval=None, max_queue=None)
        # read as a browser does (never pausing: max_queue=None), what a page is sent first
        # included: a client that stops reading is dropped after SEND_STALL_S without a close
        # frame, which two full suite runs saw here while this client sat in its send
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(1.5):
                while True:
                    await ws.recv()
        await ws.send(b"\x00" * (CLIENT_MAX_MESSAGE + 1))
        with pytest.raises(websockets.ConnectionClosed) as closed:
            async with asyncio.timeout(10):
                while True:
                    await ws.recv()
        n0 = other.mesh_updates
        await asyncio.sleep(1.0)
        n1 = other.mesh_updates
        await other.close()
        return closed.value.rcvd, n1 - n0

    rcvd, updates = asyncio.run(main())
    assert rcvd is not None and rcvd.code == 1009, rcvd
    assert updates > 5, f"the other tab got {updates} updates in 1 s after the refusal"


def test_break9_screenshots_one_at_a_time_with_the_token_and_a_size_limit(server, monkeypatch):
    """Two concurrent screenshots: one renders, the other gets 429 (no 500, never through
    another browser); 4096 px is refused by the schema; no token, no render."""
    active, peak, calls = [0], [0], []
    lock = threading.Lock()

    def fake_render(url, out, width, height, **kw):
        with lock:
            active[0] += 1
            peak[0] = max(peak[0], active[0])
        calls.append((url, kw.get("cookies")))
        time.sleep(getattr(server_module, "SCREENSHOT_WAIT_S", 2.0) + 1.5)
        with lock:
            active[0] -= 1
        return b"\x89PNG fake"

    monkeypatch.setattr(screenshot_module, "render_screenshot", fake_render)
    monkeypatch.setattr(server_module, "SCREENSHOT_WAIT_S", 0.5)  # the second waits less
    with httpx.Client(base_url=server.api_url, timeout=30) as h:
        assert h.get("/api/screenshot.png?width=4096&height=4096", headers=AUTH).status_code \
            == 422
        assert h.get("/api/screenshot.png").status_code == 401
        results = []
        ts = [threading.Thread(target=lambda: results.append(
            h.get("/api/screenshot.png?width=640&height=480", headers=AUTH).status_code))
            for _ in range(2)]
        for t in ts:
            t.start()
        for t in ts:
            t.join(30)
    assert sorted(results) == [200, 429], results
    assert peak[0] == 1 and len(calls) == 1
    url, cookies = calls[0]
    assert "token" not in url, "no token in a URL (an error message may show it)"
    assert cookies and cookies[0]["value"] not in ("", TOKEN), \
        "the server's own browser opens the viewer with the login cookie"


def test_break9_mesh_exports_are_bounded(server, monkeypatch):
    active, peak = [0], [0]
    lock = threading.Lock()
    real = api_module.mesh_file_bytes

    def slow(*args):
        with lock:
            active[0] += 1
            peak[0] = max(peak[0], active[0])
        time.sleep(getattr(api_module, "MESH_WAIT_S", 1.0) + 1.0)
        with lock:
            active[0] -= 1
        return real(*args)

    monkeypatch.setattr(api_module, "mesh_file_bytes", slow)
    monkeypatch.setattr(api_module, "MESH_WAIT_S", 0.3)  # the refused ones wait less
    codes = []
    with httpx.Client(base_url=server.api_url, timeout=60) as h:
        assert h.get("/api/mesh?format=ply").status_code == 401
        ts = [threading.Thread(target=lambda: codes.append(
            h.get("/api/mesh?format=ply", headers=AUTH).status_code)) for _ in range(6)]
        for t in ts:
            t.start()
        for t in ts:
            t.join(60)
    assert peak[0] <= getattr(api_module, "MESH_CONCURRENCY", 2)
    assert codes.count(200) >= 1 and codes.count(429) >= 1 and set(codes) <= {200, 429}, codes


CLIENT = """
import asyncio, sys, time
import numpy as np
from tissue_tools.viser_client import ViewerClient
async def main():
    c = ViewerClient(sys.argv[1])
    await c.connect(token=sys.argv[2])
    hit = np.array([float(x) for x in sys.argv[3].split(",")])
    await c.drag("start", hit, hit + [0, 0, 3.0])
    print("dragging", flush=True)
    while True:
        await c.drag("update", hit, hit + [0, 0, 3.0])
        await asyncio.sleep(1 / 30)
asyncio.run(main())
"""


def test_break10_a_client_that_dies_silently_mid_drag_loses_it_within_10s(server):
    """The client is suspended (SIGSTOP: no close frame, no reset, its socket stays open);
    the front's ping timeout / stalled sends drop it and its drag ends within 10 s."""
    hit = ",".join(str(x) for x in server.loop.latest().positions[120])
    proc = subprocess.Popen([sys.executable, "-c", CLIENT, server.viewer_url, TOKEN, hit],
                            stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "dragging"
        assert wait_for(lambda: server.loop.latest().drags, 20), "the drag never arrived"
        os.kill(proc.pid, signal.SIGSTOP)
        t0 = time.perf_counter()
        assert wait_for(lambda: not server.loop.latest().drags, 15)
        lost = time.perf_counter() - t0
        assert lost < 10.0, f"the suspended client kept its drag for {lost:.1f} s"
    finally:
        proc.kill()
        proc.wait(10)


def test_break10_a_drag_without_updates_ends_after_its_lease(server, monkeypatch):
    monkeypatch.setattr(tab_module, "DRAG_LEASE_S", 1.0)
    hit = server.loop.latest().positions[120]

    async def run():
        c = ViewerClient(server.viewer_url)
        await c.connect(token=TOKEN)
        assert await asyncio.to_thread(wait_for, lambda: server.viser.get_clients(), 10)
        await c.drag("start", hit, hit + [0, 0, 3.0])
        assert await asyncio.to_thread(wait_for, lambda: server.loop.latest().drags, 5)
        t0 = time.perf_counter()
        gone = await asyncio.to_thread(wait_for, lambda: not server.loop.latest().drags, 5)
        await c.close()
        return gone, time.perf_counter() - t0

    gone, after = asyncio.run(run())
    assert gone and after < 3.0, after


def test_a_drag_whose_updates_keep_coming_outlives_three_leases(server, monkeypatch):
    """Each update renews the lease: a drag held with an update every 0.2 s for three lease
    lengths is still on; once the updates stop it ends within about one lease."""
    monkeypatch.setattr(tab_module, "DRAG_LEASE_S", 1.0)
    hit = server.loop.latest().positions[120]

    async def run():
        c = ViewerClient(server.viewer_url)
        await c.connect(token=TOKEN)
        assert await asyncio.to_thread(wait_for, lambda: server.viser.get_clients(), 10)
        await c.drag("start", hit, hit + [0, 0, 3.0])
        assert await asyncio.to_thread(wait_for, lambda: server.loop.latest().drags, 5)
        held = []
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < 3 * tab_module.DRAG_LEASE_S:
            await c.drag("update", hit, hit + [0, 0, 3.0])
            await asyncio.sleep(0.2)
            held.append(bool(server.loop.latest().drags))
        gone = await asyncio.to_thread(wait_for, lambda: not server.loop.latest().drags, 5)
        await c.close()
        return held, gone

    held, gone = asyncio.run(run())
    assert all(held[2:]), held  # the first frames may predate the start's publication
    assert gone


def test_reset_removes_user_loads_and_returns_to_rest():
    """A load added by a client, then reset: no forces, and the positions are the rest
    positions again (a reset that kept the loads would pull the tissue straight back)."""
    client, session = make_api()
    try:
        assert client.post("/api/playback", json={"playing": False}).status_code == 200
        assert client.post("/api/forces", json={"particle": 40,
                                                "force": [0.0, 0.0, 5.0]}).status_code == 200
        assert client.post("/api/step", json={"steps": 200}).status_code == 200
        st = client.get("/api/state").json()
        import numpy as np
        moved = np.abs(np.array(st["positions"]) - np.array(st["rest_positions"])).max()
        assert moved > 1e-3  # the load did something
        assert client.post("/api/reset").status_code == 200
        assert client.get("/api/forces").json() == {"forces": []}
        assert client.post("/api/step", json={"steps": 50}).status_code == 200
        st = client.get("/api/state").json()
        drift = np.abs(np.array(st["positions"]) - np.array(st["rest_positions"])).max()
        assert drift < 0.05 * moved, (drift, moved)
    finally:
        session.stop()


def test_a_state_read_after_a_step_or_a_reset_shows_it():
    """GET /api/state answers the last published frame: after POST /api/step or /api/reset
    it is the frame those published, not the last tick's (here a tick a second, so the
    tick's frame would be up to 1 s old; the test above raced 60 ticks a second)."""
    import numpy as np

    client, session = make_api()

    def slow(sim):
        sim.set_playback(playing=False)
        sim.scene.playback.fps = sim.scene.playback.watch_fps = 1.0

    try:
        session.call(slow)
        time.sleep(1.2)  # the loop's next tick is a second away from here on
        assert client.post("/api/forces", json={"particle": 40,
                                                "force": [0.0, 0.0, 5.0]}).status_code == 200
        assert client.post("/api/step", json={"steps": 200}).status_code == 200
        st = client.get("/api/state").json()
        moved = np.abs(np.array(st["positions"]) - np.array(st["rest_positions"])).max()
        assert moved > 1e-3
        assert client.post("/api/reset").status_code == 200
        st = client.get("/api/state").json()
        assert np.abs(np.array(st["positions"]) - np.array(st["rest_positions"])).max() \
            < 1e-9 * max(1.0, moved)
    finally:
        session.stop()


def test_health_reports_degraded_when_the_loop_stops_publishing():
    client, session = make_api()
    try:
        assert client.get("/api/health").json()["status"] == "ok"
        session.stop()  # the loop no longer publishes frames
        stale = getattr(api_module, "HEALTH_STALE_S", 2.0)
        time.sleep(stale + 0.3)
        h = client.get("/api/health").json()
        assert h["status"] == "degraded" and h["frame_age_s"] > stale
    finally:
        session.stop()


def test_the_image_compiles_numbas_kernels_as_the_user_that_serves():
    """The build's warm-up runs after ``USER`` (the cache is the serving user's, so a run can
    read and extend it), into a cache under that user's home, and calls what exists."""
    lines = [ln.strip() for ln in (Path(REPO) / "Dockerfile").read_text().splitlines()]
    user = next(i for i, ln in enumerate(lines) if ln.startswith("USER "))
    name = lines[user].split()[1]
    env = next(i for i, ln in enumerate(lines) if ln.startswith("ENV NUMBA_CACHE_DIR="))
    run = next(i for i, ln in enumerate(lines) if ln.startswith("RUN ") and "warmup" in ln)
    assert user < env < run < next(i for i, ln in enumerate(lines) if ln.startswith("CMD "))
    assert lines[env].split("=", 1)[1].startswith(f"/home/{name}/")
    assert not [ln for ln in lines[:user] if "NUMBA_CACHE_DIR" in ln]
    code = lines[run].split('python -c "', 1)[1].rsplit('"', 1)[0]
    compile(code, "Dockerfile", "exec")
    from tissue.physics import fast

    assert "fast.warmup()" in code and callable(fast.warmup)


def test_docker_default_command_refuses_to_start_without_a_token():
    text = (Path(REPO) / "Dockerfile").read_text()
    cmd = json.loads(next(ln for ln in text.splitlines() if ln.startswith("CMD "))[4:])
    env = {k: v for k, v in os.environ.items() if k != "TISSUE_TOKEN"}
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=30)
    assert out.returncode == 2 and "TISSUE_TOKEN" in out.stderr
    assert "--host" in cmd[-1] and "0.0.0.0" in cmd[-1] and "--api-port" not in cmd[-1]
