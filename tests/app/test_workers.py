"""``tissue serve --mode private --workers 2``: the tabs of one port are spread over two
processes (the GIL holds one process to ~3 dragging tabs at >= 30 updates/s), every session
is reachable through the one port (REST forwarded inside the token check), isolation holds
across processes, and stopping the server stops its workers. Real child processes and
websocket viewer clients."""

from __future__ import annotations

import asyncio
import subprocess
import sys

import httpx
import numpy as np
import psutil
import pytest
from timing import until

from tissue.scene import builtin_scene_path
from tissue_tools.capacity import TabClient
from tissue_tools.load import ServerProcess

TOKEN = "workers-test-token"


@pytest.fixture(scope="module")
def two_workers(tmp_path_factory):
    scene = tmp_path_factory.mktemp("scene") / "heart-still.toml"
    scene.write_text(builtin_scene_path("heart").read_text().replace(
        'name = "heart"', 'name = "heart-still"') + "\n[playback]\nplaying = false\n")
    srv = ServerProcess(str(scene), extra_args=["--mode", "private", "--workers", "2",
                                                "--max-sessions", "3", "--token", TOKEN])
    srv.start()
    yield srv
    children = psutil.Process(srv.proc.pid).children(recursive=True)
    assert srv.stop() == 0
    _, alive = psutil.wait_procs(children, timeout=15)
    assert alive == [], "a worker process outlived the server"


def test_tabs_spread_over_the_workers_and_stay_isolated(two_workers):
    url = two_workers.viewer_url
    auth = {"Authorization": f"Bearer {TOKEN}"}
    http = httpx.Client(base_url=url, headers=auth, timeout=30)
    ready = http.get("/api/ready").json()
    assert ready["max_sessions"] == 6 and ready["accepting"]  # 3 per process, 2 processes

    async def run():
        tabs = [TabClient(url, name=f"tab-{i}") for i in range(4)]
        for t in tabs:
            await t.connect(token=TOKEN)
        try:
            assert await until(lambda: all(t.session_id and t.vertices is not None
                                           for t in tabs), 60), [t.errors for t in tabs]
            ids = [t.session_id for t in tabs]
            assert len(set(ids)) == 4
            # both processes hold tabs: the worker's ids carry its prefix
            assert any(i.startswith("w1-") for i in ids) and any("-" not in i for i in ids), ids
            listed = {e["id"] for e in http.get("/api/sessions").json()}
            assert set(ids) <= listed and "default" in listed
            for i, t in enumerate(tabs):
                hit = t.vertices[len(t.vertices) // 2].astype(float)
                await t.drag_own("start", hit, hit + np.array([0.0, 0.0, 4.0]))

                def active():
                    return {s: http.get(f"/api/sessions/{s}/state").json()["physics_active"]
                            for s in ids}
                assert await until(lambda t=t: active()[t.session_id], 20), i
                assert [s for s, a in active().items() if a] == [t.session_id], (i, active())
                await t.drag_own("end", hit, hit)
                assert await until(lambda t=t: not active()[t.session_id], 30), i
        finally:
            for t in tabs:
                await t.close()
        return ids

    ids = asyncio.run(run())
    remote = next(i for i in ids if i.startswith("w1-"))
    # the token is checked before a call is forwarded to a worker
    assert httpx.get(f"{url}api/sessions/{remote}/state").status_code == 401
    assert http.patch(f"/api/sessions/{remote}/params",
                      json={"interaction": {"drag_stiffness": 17}}).status_code == 200
    assert http.get(f"/api/sessions/{remote}/params").json()["interaction"][
        "drag_stiffness"] == 17
    assert http.delete(f"/api/sessions/{remote}").status_code == 204
    assert http.get(f"/api/sessions/{remote}/state").status_code == 404
    assert http.get("/api/sessions/w9-00000000/state").status_code == 404  # no such worker


@pytest.mark.parametrize("args, problem", [
    (["--workers", "2"], "--mode private"),
    (["--mode", "private", "--workers", "0"], "--workers 0"),
    (["--mode", "private", "--workers", "many"], "--workers"),
])
def test_bad_workers_are_one_line_errors(args, problem):
    r = subprocess.run([sys.executable, "-m", "tissue_app.cli", "serve", "--headless", *args],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and problem in r.stderr, r.stderr
    assert "Traceback" not in r.stderr
