"""Worker processes of a private-mode server: ``tissue serve --mode private --workers N``.

Why: one Python process runs its sessions' loops, viser and the front under one GIL, so it
holds about 3 dragging tabs at >= 30 mesh updates/s whatever the cores (~1.2 cores busy);
two processes on the 2-core machine held 4 tabs each at >= 40 (docs/classroom.md).

How: the main process (the one public port, its front and its own sessions) starts
``N - 1`` child ``tissue serve --mode private --behind-pool`` processes on free 127.0.0.1
ports, each with the pool's own two tokens (never the user's: ``$TISSUE_TOKEN`` for a
student's calls, ``$TISSUE_ADMIN_TOKEN`` for the lecturer's) and session ids prefixed
``wK-`` (K = 1 .. N - 1). A status thread reads each child's ``/api/ready`` every
``POLL_S`` seconds; each child's stderr goes to this process's log, prefixed ``worker K:``.
Then the main process's front:

- gives a new viewer websocket to the process with the most free sessions (its own
  included; :meth:`WorkerPool.pick`) and pumps it straight to the child's viser, with the
  pool's upstream secret (``$TISSUE_UPSTREAM_SECRET``, which the child's viser then takes
  instead of one of its own) and the tab's identity: the child's front would only relay
  it again (one more websocket parse and write per message: 9 % of a child's samples
  holding the GIL with 15 tabs, py-spy);
- forwards a worker session's routes to child K (:class:`WorkerRoutes`, inside the Guard:
  the caller's token is checked first). Only ids that match :data:`SESSION_ID_RE` and only
  the route names of :data:`SESSION_ROUTES` (and ``DELETE`` of the session) are forwarded;
  the upstream path is built from those two, never from the caller's path, so nothing
  else of a child (its default session, its docs, its calibration queue) is reachable;
- merges ``GET /api/sessions``, creates ``POST /api/sessions`` where there is most room,
  and counts every process in ``/api/health`` and ``/api/ready``.

Bounds: ``MAX_WORKERS`` processes; each child has the server's ``--max-sessions``; a
forwarded body is read in full (within the front's size limit and body deadline,
:class:`tissue_app.web.api.limits.BodySizeLimit`) before the call takes one of the
``MAX_FORWARDS`` forwarding slots (one more: 429 with Retry-After, nothing forwarded); a
forwarded call gets ``FORWARD_TIMEOUT_S`` (``ROUTE_TIMEOUT_S`` for the routes that
legitimately take longer) and is then answered 503 "worker K did not answer within S s".
A child that stops answering (its last status read failed, e.g. SIGSTOP) gets no new tabs
and its sessions answer 503 with Retry-After until it answers again. One that dies is
restarted in its place (at most ``RESPAWN_MAX`` times per ``RESPAWN_WINDOW_S``; its
sessions answer 503 with Retry-After meanwhile, 404 once it is given up): every child K
records its sessions in a journal directory of its own under :attr:`WorkerPool.journal_root`
(:mod:`tissue_app.runtime.journal`; at most ``--max-sessions`` records of at most 128 KiB
each), and the new child K restores them before it answers: the same ids, keys and owners,
scenes, parameters and loads, each tissue at rest. A browser's tab goes back to the process
that holds its browser's tissue (:meth:`WorkerPool.pick_tab`; asked to retry while it
restarts).
Stopping the server stops the children: SIGTERM to all at once, and SIGKILL to any still
running ``STOP_TIMEOUT_S`` later; then the journals are removed.
"""

from __future__ import annotations

import logging
import math
import os
import re
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field

from tissue.errors import ParameterError

log = logging.getLogger("tissue.workers")

#: most processes one server runs (main included)
MAX_WORKERS = 64
#: calls to children in flight at once through :meth:`WorkerPool.call` (more wait for one)
MAX_CALLS = 16
#: how often the status thread reads each child's /api/ready (s)
POLL_S = 0.5
#: a child that does not print its URL within this long failed to start (s)
START_TIMEOUT_S = 120.0
#: a tab just sent to a process counts against its room for this long (its session is
#: being built; then the process's own count has it) (s)
PENDING_S = 2.0
#: a tab or session sent to a child counts against its room until the child's status shows
#: it, or for at most this long (a tab that left before its session was built) (s)
PICKED_S = 10.0
#: stopping the pool: children still running this long after SIGTERM are killed (s)
STOP_TIMEOUT_S = 2.0
#: a line of a child's stderr longer than this is cut (characters)
MAX_LOG_LINE = 2000
#: a child that dies is restarted, at most this many times per index per window (s)
RESPAWN_MAX, RESPAWN_WINDOW_S = 3, 60.0
#: browsers remembered with the process their last tab went to (most recent first out)
MAX_HOMES = 4096
#: a tab whose browser's tissue is on a child started this recently that does not answer yet
#: is asked to retry rather than sent elsewhere (s)
HOME_WAIT_S = 30.0
#: session ids of child K start with this (the main process's ids have no prefix)
PREFIX = "w{k}-"
PREFIX_RE = re.compile(r"w([1-9][0-9]?)-")
#: the environment variable a child's viser port takes the front's upstream secret from
UPSTREAM_ENV = "TISSUE_UPSTREAM_SECRET"
#: THE session id: ``default``, or what :meth:`tissue_app.runtime.sessions.SessionManager.create`
#: makes (its process's prefix, then 8 hex digits); group 1 is the worker index K
SESSION_ID_RE = re.compile(r"default|(?:w([1-9][0-9]?)-)?[0-9a-f]{8}")


def check_workers(workers: int, mode: str) -> None:
    """ParameterError naming ``--workers`` when out of range or without private mode."""
    if isinstance(workers, bool) or not isinstance(workers, int) or \
            not 1 <= workers <= MAX_WORKERS:
        raise ParameterError(f"--workers {workers!r}: expected 1..{MAX_WORKERS}")
    if workers > 1 and mode == "class":
        raise ParameterError(f"--workers {workers}: --mode class runs in one process (every "
                             "student's tab watches the lecturer's session, which lives in "
                             "one process); use --workers 1")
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


def worker_of(session_id: str) -> int | None:
    """The worker index K of a session id (``wK-...``), 0 for the main process's, None for
    anything that is not a session id (:data:`SESSION_ID_RE`)."""
    m = SESSION_ID_RE.fullmatch(session_id)
    if m is None:
        return None
    return int(m.group(1)) if m.group(1) else 0


class WorkerRestarting(Exception):
    """The process holding a tab's tissue is restarting: the tab should retry shortly."""

    def __init__(self, index: int) -> None:
        super().__init__(f"worker {index} is restarting")
        self.index = index


@dataclass
class Worker:
    """One child process and what its last ``/api/ready`` said."""

    index: int
    proc: subprocess.Popen
    url: str = ""  # http://127.0.0.1:PORT/ once started
    upstream: str = ""  # its viser's ws://127.0.0.1:PORT/ (the pool's secret), once started
    sessions: int = 0
    max_sessions: int = 0
    alive: bool = False  # its last status read succeeded
    gave_up: bool = False  # died too often: not restarted (logged once)
    #: when tabs / sessions were sent here that its last status did not count yet (monotonic)
    picked: list[float] = field(default_factory=list)
    started: float = field(default_factory=time.monotonic)

    @property
    def room(self) -> int:
        return self.max_sessions - self.sessions - len(self.picked) if self.alive else 0

    @property
    def exited(self) -> bool:
        """The process has ended (its sessions wait for the child started in its place)."""
        return self.proc is not None and self.proc.poll() is not None


class WorkerPool:
    """``workers - 1`` child servers of one private-mode server (see the module docstring).

    ``argv``: the scene and limit flags every child gets (``--scene``, ``--max-sessions``,
    ``--idle-minutes``, ``--data-dir``); ``local_room``: () -> free sessions of the main
    process. ``token`` / ``admin_token``: the children's class and lecturer tokens (the
    pool's own; a forwarded call carries the one of its caller's role)."""

    def __init__(self, workers: int, argv: list[str], local_room) -> None:
        self.size = workers
        self.token = secrets.token_urlsafe(32)
        self.admin_token = secrets.token_urlsafe(32)
        #: what the children's viser ports take from the front (proxy.UPSTREAM_HEADER)
        self.upstream_secret = secrets.token_urlsafe(32)
        self._argv = list(argv)
        self._local_room = local_room
        self.workers: list[Worker] = []
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._poller: threading.Thread | None = None
        self._local_picks: list[float] = []  # when tabs went to the main process (monotonic)
        self._local_seen: int | None = None  # the main process's room at the last pick
        self._respawns: dict[int, list[float]] = {}  # child index -> restart times (monotonic)
        self._homes: OrderedDict[str, int] = OrderedDict()  # browser owner id -> process index
        self.journal_root: str | None = None  # the children's session journals, from start()
        self._http = None  # the httpx.Client of :meth:`call` (made on first use)

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> WorkerPool:
        """Start the children (in parallel) and the status thread; returns at once: a child
        gets tabs once its first status read succeeds."""
        self.journal_root = tempfile.mkdtemp(prefix="tissue-sessions-")  # mode 0700
        self.workers = [self._launch(k) for k in range(1, self.size)]
        self._poller = threading.Thread(target=self._poll_loop, name="worker-status",
                                        daemon=True)
        self._poller.start()
        return self

    def _launch(self, k: int) -> Worker:
        """Start child ``k`` on a free loopback port (its URL is read from its stdout, its
        stderr goes to this process's log)."""
        env = dict(os.environ, TISSUE_TOKEN=self.token, TISSUE_ADMIN_TOKEN=self.admin_token,
                   PYTHONUNBUFFERED="1", **{UPSTREAM_ENV: self.upstream_secret})
        cmd = [sys.executable, "-m", "tissue_app.cli", "serve", "--headless",
               "--host", "127.0.0.1", "--port", str(_free_port()), "--mode", "private",
               "--workers", "1", "--session-prefix", PREFIX.format(k=k), "--behind-pool",
               "--journal-dir", os.path.join(self.journal_root, f"w{k}"), *self._argv]
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                stdin=subprocess.DEVNULL, text=True, errors="replace",
                                env=env)
        w = Worker(k, proc)
        threading.Thread(target=self._read_url, args=(w,), daemon=True,
                         name=f"worker-{k}-stdout").start()
        threading.Thread(target=pipe_log, args=(proc.stderr, f"worker {k}: "), daemon=True,
                         name=f"worker-{k}-stderr").start()
        return w

    def wait_ready(self, timeout: float = START_TIMEOUT_S) -> bool:
        """Wait until every child answered once (or died); whether all are alive."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if all(w.alive or w.exited for w in self.workers):
                break
            time.sleep(0.05)
        return all(w.alive for w in self.workers)

    def stop(self, timeout: float = STOP_TIMEOUT_S) -> None:
        """SIGTERM to every child at once (:meth:`terminate`), then :meth:`wait`."""
        self.terminate()
        self.wait(timeout)

    def terminate(self) -> None:
        """Tell every child to stop (SIGTERM) and start none again; returns at once."""
        with self._lock:  # no respawn starts a child after this (see _respawn)
            self._stop.set()
            workers = list(self.workers)
        for w in workers:
            if w.proc.poll() is None:
                w.proc.send_signal(signal.SIGTERM)

    def wait(self, timeout: float = STOP_TIMEOUT_S) -> None:
        """Wait up to ``timeout`` s in all for the children; kill those still running."""
        deadline = time.monotonic() + timeout
        for w in self.workers:
            try:
                w.proc.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.warning("worker %d did not stop within %.1f s: killed", w.index, timeout)
                w.proc.kill()
                w.proc.wait(5)
            w.alive = False
        if self._poller is not None:
            self._poller.join(max(0.1, deadline - time.monotonic()))
        if self._http is not None:
            self._http.close()
        if self.journal_root is not None:  # the children are gone: nothing restores them now
            shutil.rmtree(self.journal_root, ignore_errors=True)

    # ------------------------------------------------------------------ routing
    def pick(self) -> Worker | None:
        """The child with the most free sessions if it has more than the main process,
        else None (the main process takes it; when everything is full the main process
        shows the "class is full" notice)."""
        now = time.monotonic()
        with self._lock:
            # tabs just sent to the main process whose session is not built yet count too;
            # the room it lost since the last pick is picks it has built, not to count twice
            # (a burst of tabs, a class logging in, would go 1 in 3 to the main process)
            room = self._local_room()
            seen = room if self._local_seen is None else self._local_seen
            del self._local_picks[:max(0, seen - room)]
            self._local_seen = room
            self._local_picks = [t for t in self._local_picks if now - t < PENDING_S]
            local = room - len(self._local_picks)
            best = max((w for w in self.workers if w.room > 0), key=lambda w: w.room,
                       default=None)
            if best is None or best.room <= local:
                self._local_picks.append(now)
                return None
            best.picked.append(now)  # counted until its status shows it (see _poll)
            return best

    def pick_tab(self, owner: str | None) -> Worker | None:
        """The child a new tab of browser ``owner`` goes to (None: the main process): the
        process its browser's last tab went to (its tissue is there: a reload, or a tab whose
        worker was restarted, gets it back), else :meth:`pick` (remembered for the browser).
        WorkerRestarting when that child is restarting or starting (for up to
        ``HOME_WAIT_S``): its tissue comes back there."""
        k = self.home(owner)
        if k == 0:
            return None
        w = self.worker(k) if k is not None else None
        if w is not None and not w.gave_up:
            if w.alive and w.url and not w.exited:
                return w
            if self.restarting(w) or not w.exited and \
                    time.monotonic() - w.started < HOME_WAIT_S:
                raise WorkerRestarting(k)
        best = self.pick()
        self.remember(owner, best.index if best is not None else 0)
        return best

    def home(self, owner: str | None) -> int | None:
        """The process index (0: the main one) that browser ``owner``'s last tab went to,
        or None when unknown."""
        with self._lock:
            return self._homes.get(owner) if owner is not None else None

    def remember(self, owner: str | None, index: int) -> None:
        """Browser ``owner``'s tab went to process ``index`` (its tissue lives there)."""
        if owner is None:
            return
        with self._lock:
            self._homes[owner] = index
            self._homes.move_to_end(owner)
            while len(self._homes) > MAX_HOMES:
                self._homes.popitem(last=False)

    def restarting(self, w: Worker) -> bool:
        """Whether child ``w`` ended and will be (or is being) started again."""
        return w.exited and not w.gave_up and not self._stop.is_set()

    def worker(self, index: int) -> Worker | None:
        """Child ``index`` (the current process of that index, whatever its state), or None."""
        for w in self.workers:
            if w.index == index:
                return w
        return None

    def totals(self) -> tuple[int, int, bool]:
        """(sessions, max_sessions, accepting) over the live children."""
        live = [w for w in self.workers if w.alive]
        return (sum(w.sessions for w in live), sum(w.max_sessions for w in live),
                any(w.room > 0 for w in live))

    def headers(self, role: str | None = None) -> dict[str, str]:
        """The child's authorization for a caller of ``role``: the lecturer's ("admin") gets
        the children's admin token, everyone else their class token."""
        return {"Authorization": f"Bearer {self.admin_token if role == 'admin' else self.token}"}

    def upstream_headers(self, scope=None, headers: dict[str, str] | None = None
                         ) -> dict[str, str]:
        """Headers of a call made for the caller of ASGI ``scope`` (None: the pool itself):
        its role's token and identity (owner, address), plus ``headers``."""
        from tissue_app.web.gateway import identity_headers, role_of

        who = identity_headers(scope) if scope is not None else {}
        role = role_of(scope) if scope is not None else None
        return {**(headers or {}), **who, **self.headers(role)}

    def call(self, w: Worker, method: str, path: str, timeout: float, scope=None,
             headers: dict[str, str] | None = None):
        """Child ``w``'s REST ``path`` (e.g. ``"api/sessions"``) for the caller of ``scope``
        (:meth:`upstream_headers`): the httpx Response, or None when the child does not
        answer (died, timed out)."""
        import httpx

        try:
            return self._client().request(method, w.url + path, timeout=timeout,
                                          headers=self.upstream_headers(scope, headers))
        except httpx.HTTPError as exc:
            log.warning("worker %d did not answer %s %s: %s", w.index, method, path, exc)
            return None

    def _client(self):
        """One client for every call (thread-safe): ``httpx.request`` would build a client, and
        with it a TLS context (~60 ms of CPU), per call. The children speak plain HTTP on
        127.0.0.1, so nothing is verified."""
        import httpx

        with self._lock:
            if self._http is None:
                self._http = httpx.Client(verify=False, limits=httpx.Limits(
                    max_connections=MAX_CALLS, max_keepalive_connections=4))
            return self._http

    # ------------------------------------------------------------------ internals
    def _read_url(self, w: Worker) -> None:
        for line in w.proc.stdout:  # type: ignore[union-attr]
            if line.startswith("viewer:") and not w.url:
                w.url = line.split(None, 1)[1].strip()
            elif line.startswith("upstream:") and not w.upstream:
                w.upstream = line.split(None, 1)[1].strip()
        # stdout closed: the child ended

    def _respawn(self, dead: Worker) -> None:
        """Start a new child in place of ``dead`` (it restores ``dead``'s sessions from their
        journal; new tabs go to it), at most ``RESPAWN_MAX`` times per ``RESPAWN_WINDOW_S`` per index, so a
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
        log.warning("worker %d restarted (pid %d); it restores its sessions from their journal "
                    "(their tissues at rest)", dead.index, new.proc.pid)

    def _poll_loop(self) -> None:
        import httpx

        with httpx.Client(timeout=2.0, headers=self.headers(), verify=False) as http:
            while not self._stop.wait(POLL_S):
                for w in self.workers:
                    self._poll(http, w)

    def _poll(self, http, w: Worker) -> None:
        if w.proc.poll() is not None:
            if w.alive:
                log.error("worker %d exited (%s): restarting it", w.index, w.proc.returncode)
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
            sessions = int(body["sessions"])
            # the sessions it gained are the picks it has built; a pick it never builds
            # (the tab left) stops counting after PICKED_S
            del w.picked[:max(0, sessions - w.sessions)]
            now = time.monotonic()
            w.picked = [t for t in w.picked if now - t < PICKED_S]
            w.sessions, w.max_sessions = sessions, int(body["max_sessions"])
            w.alive = True


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


#: a child's log line's first word -> its level (other lines, e.g. a traceback's, keep the
#: level of the line before)
_LEVELS = {name: getattr(logging, name) for name in ("DEBUG", "INFO", "WARNING", "ERROR",
                                                     "CRITICAL")}


def pipe_log(stream, prefix: str, logger: logging.Logger = log,
             max_line: int = MAX_LOG_LINE) -> None:
    """Log every line of ``stream`` (a child's stderr, text) as ``prefix + line`` at the
    level its first word names, until the stream ends; a line longer than ``max_line``
    characters is cut (its rest read and dropped)."""
    level = logging.INFO
    while True:
        line = stream.readline(max_line)
        if not line:
            return
        cut = not line.endswith("\n")
        while cut:  # the rest of an over-long line
            more = stream.readline(max_line)
            if not more or more.endswith("\n"):
                break
        text = line.rstrip("\n") + (" [line cut]" if cut else "")
        word = text.split(" ", 1)[0]
        level = _LEVELS.get(word, logging.ERROR if text.startswith("Traceback") else level)
        logger.log(level, "%s%s", prefix, text)
