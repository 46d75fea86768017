"""Worker processes of a private-mode server: ``tissue serve --mode private --workers N``.

Why: one Python process runs its sessions' loops, viser and the front under one GIL, so it
holds about 3 dragging tabs at >= 30 mesh updates/s whatever the cores (~1.2 cores busy);
two processes on the 2-core machine held 4 tabs each at >= 40 (docs/classroom.md).

How: the main process (the one public port, its front and its own sessions) starts
``N - 1`` child ``tissue serve --mode private`` processes on free 127.0.0.1 ports, each
with a token of the pool's own (never the user's) and session ids prefixed ``wK-``
(K = 1 .. N - 1). A status thread reads each child's ``/api/ready`` every
``POLL_S`` seconds. Then the main process's front:

- gives a new viewer websocket to the process with the most free sessions (its own
  included; :meth:`WorkerPool.pick`) and pumps it there through the child's own front;
- forwards ``/api/sessions/wK-...`` (a session's routes, ``DELETE``) to child K
  (:class:`WorkerRoutes`, inside the Guard: the caller's token is checked first);
- merges ``GET /api/sessions``, creates ``POST /api/sessions`` where there is most room,
  and counts every process in ``/api/health`` and ``/api/ready``.

Bounds: ``MAX_WORKERS`` processes; each child has the server's ``--max-sessions``; a
forwarded body is the front's (already limited) body; forwarded calls time out after
``FORWARD_TIMEOUT_S``, and at most ``MAX_FORWARDS`` are in flight (one more: 429 with
Retry-After, nothing forwarded). A child that stops answering is routed to no more; one
that dies loses its sessions (404) and is restarted in its place (at most ``RESPAWN_MAX``
times per ``RESPAWN_WINDOW_S``); stopping the server stops the children (SIGTERM, then kill).
"""

from __future__ import annotations

import logging
import math
import os
import re
import secrets
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass

from tissue.errors import ParameterError

log = logging.getLogger("tissue.workers")

#: most processes one server runs (main included)
MAX_WORKERS = 64
#: how often the status thread reads each child's /api/ready (s)
POLL_S = 0.5
#: a child that does not print its URL within this long failed to start (s)
START_TIMEOUT_S = 120.0
#: a tab just sent to a process counts against its room for this long (its session is
#: being built; then the process's own count has it) (s)
PENDING_S = 2.0
#: a call forwarded to a child gets this long to answer (s)
FORWARD_TIMEOUT_S = 60.0
#: forwarded calls in flight at once (all children together); one more gets 429 at once
MAX_FORWARDS = 16
#: a child that dies is restarted, at most this many times per index per window (s)
RESPAWN_MAX, RESPAWN_WINDOW_S = 3, 60.0
#: session ids of child K start with this (the main process's ids have no prefix)
PREFIX = "w{k}-"
PREFIX_RE = re.compile(r"w(\d{1,2})-")


def check_workers(workers: int, mode: str) -> None:
    """ParameterError naming ``--workers`` when out of range or without private mode."""
    if isinstance(workers, bool) or not isinstance(workers, int) or \
            not 1 <= workers <= MAX_WORKERS:
        raise ParameterError(f"--workers {workers!r}: expected 1..{MAX_WORKERS}")
    if workers > 1 and mode != "private":
        raise ParameterError(f"--workers {workers}: worker processes hold private sessions; "
                             "use --mode private (a shared tissue lives in one process)")


def cpu_quota_cores(root: str = "/sys/fs/cgroup", own: str = "/proc/self/cgroup") -> float | None:
    """The CPU quota of this process's cgroup in cores (quota / period: a container run with
    ``--cpus 1.5`` gives 1.5), or None when none is set or it cannot be read. cgroup v2:
    ``cpu.max`` (``"max 100000"`` = none) of the process's own group (from ``own``), else of
    the root; v1: ``cpu/cpu.cfs_quota_us`` / ``cpu/cpu.cfs_period_us`` (quota -1 = none)."""
    group = ""
    try:
        with open(own, encoding="ascii") as f:
            for line in f:
                if line.startswith("0::"):
                    group = line[3:].strip().lstrip("/")
    except OSError:
        pass
    try:
        candidates = [os.path.join(root, group, "cpu.max")] if group else []
        for path in [*candidates, os.path.join(root, "cpu.max")]:
            if os.path.exists(path):
                with open(path, encoding="ascii") as f:
                    quota, period = f.read().split()[:2]
                return None if quota == "max" else int(quota) / int(period)
        with open(os.path.join(root, "cpu", "cpu.cfs_quota_us"), encoding="ascii") as f:
            quota = int(f.read())
        with open(os.path.join(root, "cpu", "cpu.cfs_period_us"), encoding="ascii") as f:
            period = int(f.read())
        return None if quota <= 0 or period <= 0 else quota / period
    except (OSError, ValueError):
        return None


def auto_workers(quota=cpu_quota_cores) -> int:
    """``--workers auto``: one process per core this process may use: its CPU affinity,
    capped by its cgroup's CPU quota rounded up (a container with ``--cpus 2`` on a
    16-core host gets 2), each process uses ~1.2 cores at most."""
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cores = os.cpu_count() or 1
    q = quota()
    if q is not None:
        cores = min(cores, math.ceil(q))
    return max(1, min(MAX_WORKERS, cores))


def worker_of(session_id: str) -> int:
    """The worker index K of a session id (``wK-...``), 0 for the main process's."""
    m = PREFIX_RE.match(session_id)
    return int(m.group(1)) if m else 0


@dataclass
class Worker:
    """One child process and what its last ``/api/ready`` said."""

    index: int
    proc: subprocess.Popen
    url: str = ""  # http://127.0.0.1:PORT/ once started
    sessions: int = 0
    max_sessions: int = 0
    alive: bool = False
    gave_up: bool = False  # died too often: not restarted (logged once)

    @property
    def room(self) -> int:
        return self.max_sessions - self.sessions if self.alive else 0


class WorkerPool:
    """``workers - 1`` child servers of one private-mode server (see the module docstring).

    ``argv``: the scene and limit flags every child gets (``--scene``, ``--max-sessions``,
    ``--idle-minutes``, ``--data-dir``); ``local_room``: () -> free sessions of the main
    process."""

    def __init__(self, workers: int, argv: list[str], local_room) -> None:
        self.size = workers
        self.token = secrets.token_urlsafe(32)  # the children's token: the pool's own
        self._argv = list(argv)
        self._local_room = local_room
        self.workers: list[Worker] = []
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._poller: threading.Thread | None = None
        self._local_picks: list[float] = []  # when tabs went to the main process (monotonic)
        self._respawns: dict[int, list[float]] = {}  # child index -> restart times (monotonic)

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> WorkerPool:
        """Start the children (in parallel) and the status thread; returns at once: a child
        gets tabs once its first status read succeeds."""
        self.workers = [self._launch(k) for k in range(1, self.size)]
        self._poller = threading.Thread(target=self._poll_loop, name="worker-status",
                                        daemon=True)
        self._poller.start()
        return self

    def _launch(self, k: int) -> Worker:
        """Start child ``k`` on a free loopback port (its URL is read from its stdout)."""
        env = dict(os.environ, TISSUE_TOKEN=self.token, PYTHONUNBUFFERED="1")
        cmd = [sys.executable, "-m", "tissue_app.cli", "serve", "--headless",
               "--host", "127.0.0.1", "--port", str(_free_port()), "--mode", "private",
               "--workers", "1", "--session-prefix", PREFIX.format(k=k), *self._argv]
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                                stdin=subprocess.DEVNULL, text=True, env=env)
        w = Worker(k, proc)
        threading.Thread(target=self._read_url, args=(w,), daemon=True,
                         name=f"worker-{k}-stdout").start()
        return w

    def wait_ready(self, timeout: float = START_TIMEOUT_S) -> bool:
        """Wait until every child answered once (or died); whether all are alive."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if all(w.alive or w.proc.poll() is not None for w in self.workers):
                break
            time.sleep(0.05)
        return all(w.alive for w in self.workers)

    def stop(self) -> None:
        with self._lock:  # no respawn starts a child after this (see _respawn)
            self._stop.set()
        for w in self.workers:
            if w.proc.poll() is None:
                w.proc.send_signal(signal.SIGTERM)
        for w in self.workers:
            try:
                w.proc.wait(10)
            except subprocess.TimeoutExpired:
                w.proc.kill()
                w.proc.wait(5)
            w.alive = False
        if self._poller is not None:
            self._poller.join(5)

    # ------------------------------------------------------------------ routing
    def pick(self) -> Worker | None:
        """The child with the most free sessions if it has more than the main process,
        else None (the main process takes it; when everything is full the main process
        shows the "class is full" notice)."""
        now = time.monotonic()
        with self._lock:
            # tabs just sent to the main process whose session is not built yet count too
            self._local_picks = [t for t in self._local_picks if now - t < PENDING_S]
            local = self._local_room() - len(self._local_picks)
            best = max((w for w in self.workers if w.room > 0), key=lambda w: w.room,
                       default=None)
            if best is None or best.room <= local:
                self._local_picks.append(now)
                return None
            best.sessions += 1  # count it now: the next tab goes elsewhere before the poll
            return best

    def worker(self, index: int) -> Worker | None:
        """Child ``index`` if it is alive."""
        for w in self.workers:
            if w.index == index and w.alive:
                return w
        return None

    def totals(self) -> tuple[int, int, bool]:
        """(sessions, max_sessions, accepting) over the live children."""
        live = [w for w in self.workers if w.alive]
        return (sum(w.sessions for w in live), sum(w.max_sessions for w in live),
                any(w.room > 0 for w in live))

    def headers(self, role=None) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.token}"}

    def call(self, w: Worker, method: str, path: str, timeout: float, scope=None,
             headers=None):
        """Child ``w``'s REST ``path`` (e.g. ``"api/sessions"``) with the pool's token: the
        httpx Response, or None when the child does not answer (died, timed out)."""
        import httpx

        try:
            return httpx.request(method, w.url + path, headers=self.headers(), timeout=timeout)
        except httpx.HTTPError as exc:
            log.warning("worker %d did not answer %s %s: %s", w.index, method, path, exc)
            return None

    # ------------------------------------------------------------------ internals
    def _read_url(self, w: Worker) -> None:
        for line in w.proc.stdout:  # type: ignore[union-attr]
            if line.startswith("viewer:") and not w.url:
                w.url = line.split(None, 1)[1].strip()
        # stdout closed: the child ended

    def _respawn(self, dead: Worker) -> None:
        """Start a new child in place of ``dead`` (its sessions are lost; new tabs go to
        the new one), at most ``RESPAWN_MAX`` times per ``RESPAWN_WINDOW_S`` per index, so a
        child that keeps dying is not restarted in a tight loop. Under the pool's lock, with
        the stop flag checked there: :meth:`stop` never misses a child started here."""
        now = time.monotonic()
        with self._lock:
            if self._stop.is_set():
                return
            times = [t for t in self._respawns.get(dead.index, []) if now - t < RESPAWN_WINDOW_S]
            self._respawns[dead.index] = times
            if len(times) >= RESPAWN_MAX:
                if not dead.gave_up:
                    log.error("worker %d died %d times within %.0f s: not restarted for now",
                              dead.index, len(times), RESPAWN_WINDOW_S)
                dead.gave_up = True
                return
            times.append(now)
            new = self._launch(dead.index)
            self.workers = [new if w is dead else w for w in self.workers]
        log.warning("worker %d restarted (pid %d)", dead.index, new.proc.pid)

    def _poll_loop(self) -> None:
        import httpx

        with httpx.Client(timeout=2.0, headers=self.headers()) as http:
            while not self._stop.wait(POLL_S):
                for w in self.workers:
                    self._poll(http, w)

    def _poll(self, http, w: Worker) -> None:
        if w.proc.poll() is not None:
            if w.alive:
                log.error("worker %d exited (%s): its sessions are gone", w.index,
                          w.proc.returncode)
            w.alive = False
            self._respawn(w)
            return
        if not w.url:
            return
        try:
            body = http.get(w.url + "api/ready").json()
        except Exception as exc:  # noqa: BLE001 - a child that does not answer gets no tabs
            if w.alive:
                log.warning("worker %d does not answer: %s", w.index, exc)
            w.alive = False
            return
        with self._lock:
            w.sessions, w.max_sessions = int(body["sessions"]), int(body["max_sessions"])
            w.alive = True


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class WorkerRoutes:
    """ASGI middleware (inside the Guard): ``/api/sessions/wK-...`` calls go to child K's
    front (same method, path, query and body; the pool's token), everything else to the
    app. An unknown or dead K: 404 like any unknown session."""

    def __init__(self, app, pool: WorkerPool, max_forwards: int = MAX_FORWARDS) -> None:
        self.app = app
        self.pool = pool
        self.max_forwards = max_forwards
        self.in_flight = 0  # forwarded calls not answered yet (one event loop: no lock)

    async def __call__(self, scope, receive, send) -> None:
        path = scope.get("path", "")
        if scope["type"] != "http" or not path.startswith("/api/sessions/"):
            return await self.app(scope, receive, send)
        sid = path[len("/api/sessions/"):].split("/", 1)[0]
        k = worker_of(sid)
        if k == 0:
            return await self.app(scope, receive, send)
        if self.in_flight >= self.max_forwards:
            from fastapi.responses import JSONResponse

            resp = JSONResponse({"detail": f"{self.in_flight} calls to worker sessions are in flight "
                                 f"(at most {self.max_forwards}); retry shortly"},
                                status_code=429, headers={"Retry-After": "1"})
            return await resp(scope, receive, send)
        self.in_flight += 1
        try:
            await self._forward(scope, receive, send, k)
        finally:
            self.in_flight -= 1

    async def _forward(self, scope, receive, send, k: int) -> None:
        import httpx
        from fastapi.responses import JSONResponse, Response

        w = self.pool.worker(k)
        if w is None:
            resp = JSONResponse({"detail": f"no session {scope['path'].split('/')[3]!r} "
                                 "(its worker process is gone); GET /api/sessions lists them"},
                                status_code=404)
            return await resp(scope, receive, send)
        body = b""
        while True:
            msg = await receive()
            body += msg.get("body", b"")
            if not msg.get("more_body"):
                break
        headers = {k_.decode("latin-1"): v.decode("latin-1") for k_, v in scope["headers"]
                   if k_.lower() in (b"content-type", b"accept")}
        url = w.url.rstrip("/") + scope["path"]
        qs = scope.get("query_string", b"").decode("latin-1")
        try:
            async with httpx.AsyncClient(timeout=FORWARD_TIMEOUT_S) as http:
                r = await http.request(scope["method"], url + (f"?{qs}" if qs else ""),
                                       content=body, headers={**headers,
                                                              **self.pool.headers()})
        except httpx.HTTPError as exc:
            resp = JSONResponse({"detail": f"worker {k} did not answer: {exc}"},
                                status_code=503)
            return await resp(scope, receive, send)
        keep = {h: r.headers[h] for h in ("content-type", "content-disposition", "retry-after")
                if h in r.headers}
        await Response(r.content, status_code=r.status_code, headers=keep)(scope, receive, send)
