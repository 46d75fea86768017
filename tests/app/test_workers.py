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
from servers import still_heart
from tabs import bypass_front
from timing import until

from tissue_tools.capacity import TabClient
from tissue_tools.load import ServerProcess

TOKEN = "workers-test-token"
ADMIN = "workers-admin-token"  # the lecturer's: lists and drives every session


@pytest.fixture(scope="module")
def two_workers(tmp_path_factory):
    scene = still_heart(tmp_path_factory.mktemp("scene"))
    srv = ServerProcess(str(scene), extra_args=["--mode", "private", "--workers", "2",
                                                "--max-sessions", "3", "--token", TOKEN,
                                                "--admin-token", ADMIN])
    srv.start()
    yield srv
    children = psutil.Process(srv.proc.pid).children(recursive=True)
    assert srv.stop() == 0
    _, alive = psutil.wait_procs(children, timeout=15)
    assert alive == [], "a worker process outlived the server"


def test_tabs_spread_over_the_workers_and_stay_isolated(two_workers):
    url = two_workers.viewer_url
    auth = {"Authorization": f"Bearer {ADMIN}"}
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


def _child(srv, prefix: str = "w1-") -> psutil.Process:
    (child,) = [p for p in psutil.Process(srv.proc.pid).children()
                if prefix in " ".join(p.cmdline())]
    return child


def test_a_workers_tabs_go_straight_to_its_viser_which_takes_only_the_front(two_workers):
    """A tab the front gives to worker 1 is pumped to that child's viser port (its own front
    would only relay it again), and that port still refuses a connection without the pool's
    upstream secret: none, or a wrong one of the same length."""
    from tissue_app.web.proxy import UPSTREAM_HEADER

    url = two_workers.viewer_url
    child = _child(two_workers)
    argv = child.cmdline()
    front_port = int(argv[argv.index("--port") + 1])
    listening = {c.laddr.port for c in child.net_connections("tcp") if c.status == "LISTEN"}
    (viser_port,) = listening - {front_port}
    parent = psutil.Process(two_workers.proc.pid)

    def to(port):
        return [c for c in parent.net_connections("tcp")
                if c.status == "ESTABLISHED" and c.raddr and c.raddr.port == port]

    async def run():
        tabs = [TabClient(url, name=f"tab-{i}") for i in range(2)]
        for t in tabs:
            await t.connect(token=TOKEN)
        try:
            assert await until(lambda: all(t.session_id for t in tabs), 60), \
                [t.errors for t in tabs]
            on_child = [t for t in tabs if t.session_id.startswith("w1-")]
            assert on_child, [t.session_id for t in tabs]
            assert await until(lambda: on_child[0].vertices is not None, 30)
            direct = len(to(viser_port))
        finally:
            for t in tabs:
                await t.close()
        return len(on_child), direct

    n_child, direct = asyncio.run(run())
    assert direct >= n_child, (direct, n_child)

    for headers in ({}, {UPSTREAM_HEADER: "x" * 43}):  # token_urlsafe(32): 43 characters
        assert asyncio.run(bypass_front(viser_port, headers)) == (0, True), headers


def test_a_worker_that_dies_is_restarted(two_workers):
    """SIGKILL worker 1: a new child takes its place within seconds (the server counts both
    processes again), its sessions come back on it (tests/reliability/test_worker_restore.py
    checks their parameters and owners) and new sessions land on it."""
    http = httpx.Client(base_url=two_workers.viewer_url, headers={"Authorization": f"Bearer {ADMIN}"},
                        timeout=30)

    def worker1():
        return [p for p in psutil.Process(two_workers.proc.pid).children()
                if "w1-" in " ".join(p.cmdline())]

    def waits(pred, timeout):
        return asyncio.run(until(pred, timeout))

    def create():  # the status thread's counts lag by up to a poll (0.5 s)
        made = []
        assert waits(lambda: made.append(http.post("/api/sessions")) or made[-1].status_code == 201, 30), \
            made[-1].text
        return made[-1].json()["id"]

    for s in http.get("/api/sessions").json():  # the earlier test's tabs: kept until idle
        if s["id"] != "default":
            http.delete(f"/api/sessions/{s['id']}")
    (old,) = worker1()
    # each goes where there is most room, as the status thread last counted it (it lags the
    # deletions above by up to a poll): create until one is on worker 1
    made = [create(), create()]
    while not any(i.startswith("w1-") for i in made) and len(made) < 4:
        made.append(create())
    before = [i for i in made if i.startswith("w1-")]
    assert before, made
    old.kill()
    old.wait(10)
    assert waits(lambda: http.get("/api/ready").json()["max_sessions"] == 3, 10)  # main only
    assert waits(lambda: [p.pid for p in worker1()] not in ([], [old.pid]), 20)
    assert waits(lambda: http.get("/api/ready").json()["max_sessions"] == 6, 90)  # both again
    for sid in before:
        assert http.get(f"/api/sessions/{sid}/state").status_code == 200, sid
    ids = [create() for _ in range(2)]
    assert any(i.startswith("w1-") for i in ids), ids
    for i in [*ids, *made]:
        http.delete(f"/api/sessions/{i}")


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


def test_forwarded_calls_in_flight_are_bounded(monkeypatch):
    """At most ``max_forwards`` calls to worker sessions wait on the children at once; one more
    gets 429 with Retry-After at once (nothing forwarded), and the slot frees when a call ends."""
    from tissue_app.runtime.workers import Worker
    from tissue_app.web.forwarding import MAX_FORWARDS, WorkerRoutes

    assert MAX_FORWARDS >= 1
    release = asyncio.Event()
    sent = []

    async def slow_request(self, method, url, **kw):  # a child that answers only when released
        sent.append(url)
        await release.wait()
        return httpx.Response(200, json={"ok": True}, request=httpx.Request(method, url))

    monkeypatch.setattr(httpx.AsyncClient, "request", slow_request)

    class Pool:
        def worker(self, k):
            return Worker(index=k, proc=None, url="http://127.0.0.1:9/", alive=True)

        def upstream_headers(self, scope, headers):
            return headers

        def restarting(self, w):
            return False

    async def inner(scope, receive, send):  # the main process's own routes: not used here
        raise AssertionError("a wK- session call must not reach the local app")

    routes = WorkerRoutes(inner, Pool(), max_forwards=3)

    async def call():
        out = []

        async def receive():
            return {"type": "http.request", "body": b"", "more_body": False}

        async def send(msg):
            out.append(msg)

        scope = {"type": "http", "method": "GET", "path": "/api/sessions/w1-0000abcd/state",
                 "headers": [], "query_string": b""}
        await routes(scope, receive, send)
        start = next(m for m in out if m["type"] == "http.response.start")
        return start["status"], dict(start["headers"])

    async def scenario():
        waiting = [asyncio.create_task(call()) for _ in range(3)]
        await until_async(lambda: routes.in_flight == 3)
        status, headers = await asyncio.wait_for(call(), 2.0)  # the fourth: refused at once
        assert status == 429 and headers[b"retry-after"] == b"1"
        assert len(sent) == 3
        release.set()
        assert [s for s, _h in await asyncio.gather(*waiting)] == [200, 200, 200]
        assert routes.in_flight == 0
        assert (await call())[0] == 200  # the slots are free again

    async def until_async(cond, timeout=5.0):
        loop = asyncio.get_running_loop()
        end = loop.time() + timeout
        while not cond():
            assert loop.time() < end, "the forwarded calls never started"
            await asyncio.sleep(0.01)

    asyncio.run(scenario())


def test_auto_workers_respects_a_container_cpu_quota(tmp_path):
    from tissue_app.runtime.workers import auto_workers, cpu_quota_cores

    def cg(files, own="0::/\n"):
        root = tmp_path / f"cg{len(list(tmp_path.iterdir()))}"
        for rel, text in files.items():
            (root / rel).parent.mkdir(parents=True, exist_ok=True)
            (root / rel).write_text(text)
        root.mkdir(exist_ok=True)
        (root / "self").write_text(own)
        return cpu_quota_cores(str(root), str(root / "self"))

    assert cg({"cpu.max": "150000 100000\n"}) == 1.5  # cgroup v2, docker --cpus 1.5
    assert cg({"cpu.max": "max 100000\n"}) is None
    assert cg({"kubepods/pod1/cpu.max": "200000 100000\n", "cpu.max": "max 100000\n"},
              own="0::/kubepods/pod1\n") == 2.0  # the process's own group first
    assert cg({"cpu/cpu.cfs_quota_us": "50000\n", "cpu/cpu.cfs_period_us": "100000\n"}) == 0.5  # v1
    assert cg({"cpu/cpu.cfs_quota_us": "-1\n", "cpu/cpu.cfs_period_us": "100000\n"}) is None
    assert cg({}) is None and cg({"cpu.max": "garbage"}) is None
    assert auto_workers(quota=lambda: 0.5) == 1  # a half-core container: one process
    assert auto_workers(quota=lambda: None) == auto_workers(quota=lambda: 1e6) >= 1


def test_calls_to_children_share_one_client_and_its_connections(monkeypatch):
    """``WorkerPool.call`` (the lecturer's session list asks every child) reuses one HTTP
    client and its keep-alive connections: a client per call built a TLS context each time
    (~60 ms of CPU per call). 20 calls to a live loopback server: one client, at most 4
    connections, every call answered."""
    import http.server
    import threading

    from tissue_app.runtime.workers import Worker, WorkerPool

    connections = []

    class Handler(http.server.BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"  # keep-alive

        def setup(self):
            connections.append(self.client_address)
            super().setup()

        def do_GET(self):  # noqa: N802 - the http.server API
            body = b"[]"
            self.send_response(200)
            self.send_header("content-length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args):
            pass

    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    made = []
    real_init = httpx.Client.__init__

    def counting_init(self, *a, **kw):
        made.append(kw)
        real_init(self, *a, **kw)

    monkeypatch.setattr(httpx.Client, "__init__", counting_init)
    pool = WorkerPool(2, [], local_room=lambda: 0)
    w = Worker(index=1, proc=None, url=f"http://127.0.0.1:{srv.server_address[1]}/",
               sessions=0, max_sessions=3, alive=True)
    try:
        answers = [pool.call(w, "GET", "api/sessions", timeout=5.0) for _ in range(20)]
    finally:
        pool.wait(0.1)  # no children: closes the pool's client
        srv.shutdown()
    assert all(r is not None and r.json() == [] for r in answers)
    assert len(made) == 1, f"{len(made)} HTTP clients for 20 calls"
    assert len(connections) <= 4, f"{len(connections)} connections for 20 calls"


def test_a_burst_of_tabs_is_split_evenly_between_the_processes():
    """Thirty tabs arriving at once (a class logging in), each main-process session built
    before the next tab comes: the main process's new sessions were counted twice (as built
    and as pending for 2 s), so it took 1 tab in 3 and the worker, with 20, ran at half the
    frame rate; the draggers among the first tabs split 4 / 6."""
    from tissue_app.runtime.workers import Worker, WorkerPool

    main = {"sessions": 0}
    pool = WorkerPool(2, [], local_room=lambda: 31 - main["sessions"])
    worker = Worker(index=1, proc=None, url="http://127.0.0.1:1/", max_sessions=31, alive=True)
    pool.workers.append(worker)
    where = []
    for _ in range(30):
        best = pool.pick()
        if best is None:
            main["sessions"] += 1  # built at once, as a tab of the main process is
        where.append(0 if best is None else best.index)
    assert where.count(0) == 15 and worker.room == 31 - 15, where
    assert where[:10].count(0) == 5, where  # the first tabs too (the load test's draggers)


def test_a_worker_gets_the_fronts_per_address_limits():
    """The front forwards each tab's address, so a worker must count connections and sessions
    per address with the front's limits (a class behind one address got 32 tabs a worker)."""
    from tissue_app.server import TissueServer

    srv = TissueServer("heart", port=18080, mode="private", workers=2, connections_per_client=90,
                       sessions_per_client=40, max_sessions=50)
    argv = srv._worker_argv()  # noqa: SLF001 - the flags each worker process is started with
    assert argv[argv.index("--connections-per-client") + 1] == "90"
    assert argv[argv.index("--sessions-per-client") + 1] == "40"
