"""The sessions of one server process: a tissue for the class, or one per browser tab.

Modes (``tissue serve --mode``; a scene file may set ``[serve] mode``):

- ``shared`` (default, the lecturer's projector): one session, ``"default"``, shown on
  ``server.scene`` / ``server.gui`` to every browser; every drag, PATCH and reset is seen
  by all.
- ``private``: every browser tab gets its own session (its own simulation, parameters,
  drags, playback and plots) shown on that tab's ``client.scene`` / ``client.gui`` only.
  The ``"default"`` session still exists for today's REST routes (``/api/state`` ...);
  nobody's tab shows it.

Every session is one :class:`~tissue_app.runtime.loop.SimulationLoop` (its own simulation
thread: thread-per-session was measured against a round-robin pool, see
docs/decisions/classroom.md). A session lives in this process only: replicas behind a
balancer with sticky websocket routing share nothing (``deploy/``). A worker process of a
``--workers N`` server also keeps a small record of each session in its journal
(:mod:`tissue_app.runtime.journal`: id, key, owner, scene, parameters, loads), from which the
worker started in its place restores them (:meth:`SessionManager.restore`, from rest).

Ownership: a session belongs to whoever made it: the browser whose tab made it (its signed
owner cookie, :class:`tissue_app.web.gateway.Policy`) and whoever holds its ``key`` (the answer of
``POST /api/sessions``, sent back as ``X-Session-Key``). The lecturer (the admin token)
may use and end every session; the class token alone opens no session but one's own
(:meth:`Session.owned_by`; the routes check it, :mod:`tissue_app.web.api.sessions`). A tab
whose session is ended while it shows it, or that comes back after its session was
released, is told so (``notify``) and offered a new one.

Limits: ``max_sessions`` counts the sessions users see (in private and class mode not the
default one); a tab beyond it
gets a "class is full" notice instead of a tissue, ``POST /api/sessions`` a 503.
``sessions_per_client`` bounds the live sessions one client address made in this process
(its tabs' and its REST ones; the lecturer's are not counted).
A session with no viewer and no REST use for ``idle_s`` seconds is released (the default
session never is). In private mode a session with no tab and no REST use for
``DORMANT_S`` goes dormant first (:meth:`SimulationLoop.set_dormant`: its clock stops and
it costs no CPU; the default session, which no tab shows, spends most of its life so) and
wakes on its next REST call or tab. Thread safety: one lock guards the table; building a simulation (up to
~1 s) happens outside it, on the caller's thread (viser's pool for a tab, a worker for
REST).
"""

from __future__ import annotations

import hmac
import logging
import secrets
import threading
import time
from collections import Counter, OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

from tissue.errors import ParameterError
from tissue.names import SERVE_MODES
from tissue_app.runtime.journal import Record, SessionJournal
from tissue_app.runtime.loop import SimulationLoop, SimulationStopped
from tissue_app.serve_settings import DEFAULT_MAX_SESSIONS, IDLE_MINUTES, SESSIONS_PER_CLIENT

log = logging.getLogger("tissue.sessions")

#: what a session asked for after the manager began to stop is refused with
NO_NEW_SESSION = "the server is stopping: no new session"

Mode = Literal[SERVE_MODES]  # type: ignore[valid-type]
MODES: tuple[str, ...] = SERVE_MODES
DEFAULT_ID = "default"
#: How often the reaper looks for idle sessions (s); a smaller idle limit checks faster.
REAP_PERIOD_S = 5.0
#: Private mode: a session without a tab or REST use for this long goes dormant (s).
DORMANT_S = 10.0
#: owners whose session was released or ended, remembered (most recent) to tell their next tab
REMEMBER_RELEASED = 1024


class SessionLimitError(Exception):
    """No room for another session (``max_sessions`` reached)."""


class ClientLimitError(SessionLimitError):
    """This client address already made ``sessions_per_client`` live sessions."""


@dataclass
class Session:
    """One tissue: its id, simulation session, and the viewers showing it.

    ``origin``: "default" | "tab" (made for a browser tab) | "rest" (POST /api/sessions).
    ``clients``: viser client ids whose tab shows this session. ``last_used``: monotonic
    time of the last REST call or client event (the idle clock). ``key``: the secret that
    makes its holder an owner; ``owner``: the browser-owner id of the tab or REST client
    that made it (None: unknown); ``client``: the address key of its maker (counted by
    ``sessions_per_client``; None for the lecturer's and the default session). ``views``
    and ``ended`` change under the manager's lock."""

    id: str
    loop: SimulationLoop
    origin: str
    owner: str | None = None
    client: str | None = None
    key: str = field(default_factory=lambda: secrets.token_urlsafe(24), repr=False)
    created: float = field(default_factory=time.time)
    last_used: float = field(default_factory=time.monotonic)
    clients: set[int] = field(default_factory=set)
    views: dict[int, Any] = field(default_factory=dict)  # client id (or -1: shared) -> view
    ended: str | None = None  # why it was released (or the server stopped): no view is added

    def gone_text(self) -> str:
        """What a tab of this ended session is told (the reason it was released with)."""
        return f"Your tissue (session `{self.id}`) is gone: {self.ended or 'it ended'}."

    def touch(self) -> None:
        """Count as used now (the idle clock restarts) and wake the session if dormant."""
        self.last_used = time.monotonic()
        if self.loop.dormant:
            self.loop.set_dormant(False)

    def idle_s(self) -> float:
        return 0.0 if self.clients else time.monotonic() - self.last_used

    def owned_by(self, owner: str | None, key: str | None) -> bool:
        """Whether a caller with browser-owner id ``owner`` and ``X-Session-Key`` ``key``
        owns this session (the key compared in constant time)."""
        if key is not None and hmac.compare_digest(key.encode(), self.key.encode()):
            return True
        return owner is not None and self.owner is not None and \
            hmac.compare_digest(owner.encode(), self.owner.encode())

    def summary(self, mode: str) -> dict:
        st = self.loop.stats()
        return {"id": self.id, "mode": mode, "origin": self.origin,
                "clients": len(self.clients), "client_ids": sorted(self.clients),
                "created": self.created, "idle_s": round(self.idle_s(), 3),
                "scene": self.loop.simulation.scene.name,
                "frame_ms": st["frame_ms_median"], "frame_ms_p95": st["frame_ms_p95"],
                "fps": 0.0 if st["dormant"] else st["fps"], "dormant": st["dormant"]}


def check_limits(mode: str, max_sessions: int, idle_minutes: float,
                 sessions_per_client: int = SESSIONS_PER_CLIENT) -> None:
    """ParameterError naming the flag when a limit is out of range."""
    if mode not in MODES:
        raise ParameterError(f"--mode {mode!r}: expected one of {', '.join(MODES)}")
    if isinstance(max_sessions, bool) or not isinstance(max_sessions, int) or \
            not 1 <= max_sessions <= 1000:
        raise ParameterError(f"--max-sessions {max_sessions!r}: expected 1..1000")
    if not (isinstance(idle_minutes, int | float) and 0 < idle_minutes <= 24 * 60):
        raise ParameterError(f"--idle-minutes {idle_minutes!r}: expected 0 < minutes <= 1440")
    if isinstance(sessions_per_client, bool) or not isinstance(sessions_per_client, int) or \
            not 1 <= sessions_per_client <= 1000:
        raise ParameterError(f"--sessions-per-client {sessions_per_client!r}: expected 1..1000")


class SessionManager:
    """The table of sessions of one process.

    build: scene spec -> Simulation (validated); scene: the spec every new session starts
    from; show: ``show(target, session)`` -> a view object with ``close()`` (builds the
    viewer + GUI on a viser target; None for a REST-only manager, e.g. in tests);
    notify: ``notify(client_id, text, ended)`` tells a tab something about its session
    (``ended``: the session it showed is gone, offer a new one); journal: where every session
    but the default one is recorded (a worker process's, None: nowhere); start_from: builds
    the Simulation of every new session but the default one (None: ``build(scene)``; class
    mode: a copy of the lecturer's, :mod:`tissue_app.runtime.classroom`)."""

    def __init__(self, build: Callable[[str], Any], scene: str, *, mode: str = "shared",
                 max_sessions: int = DEFAULT_MAX_SESSIONS, idle_minutes: float = IDLE_MINUTES,
                 show: Callable[[Any, Session], Any] | None = None,
                 id_prefix: str = "", sessions_per_client: int = SESSIONS_PER_CLIENT,
                 notify: Callable[[int, str, bool], None] | None = None,
                 journal: SessionJournal | None = None,
                 start_from: Callable[[], Any] | None = None) -> None:
        check_limits(mode, max_sessions, idle_minutes, sessions_per_client)
        self.start_from = start_from  # a new session's Simulation (class mode: the lecturer's copy)
        self.journal = journal
        self.sessions_per_client = sessions_per_client
        self.notify = notify
        self._released: OrderedDict[str, str] = OrderedDict()  # owner -> what happened
        self.id_prefix = id_prefix  # a worker process's "wK-" (tissue_app.runtime.workers)
        self.build = build
        self.scene = scene
        self.mode = mode
        self.max_sessions = max_sessions
        self.idle_s = float(idle_minutes) * 60.0
        self.show = show
        self._lock = threading.Lock()
        self._sessions: dict[str, Session] = {}
        # sessions being built, by the address that asked (None: not counted per address):
        # they count against both limits, so a burst cannot pass the checks before any is built
        self._building: Counter[str | None] = Counter()
        self._by_client: dict[int, str] = {}
        self._stop = threading.Event()
        self._reaper: threading.Thread | None = None
        self.refused = 0  # tabs / POSTs turned away because the class was full
        self.released = 0  # sessions released for idleness

    # ------------------------------------------------------------------ lifecycle
    def start(self, default: SimulationLoop | None = None) -> Session:
        """Create (or adopt) the default session, start it and the idle reaper."""
        sess = default or self._new_simulation_session(DEFAULT_ID)
        entry = Session(DEFAULT_ID, sess, "default")
        with self._lock:
            self._sessions[DEFAULT_ID] = entry
        sess.start()
        self._reaper = threading.Thread(target=self._reap_loop, name="session-reaper",
                                        daemon=True)
        self._reaper.start()
        return entry

    def stop(self) -> None:
        self._stop.set()
        with self._lock:
            entries = list(self._sessions.values())
            self._sessions.clear()
            self._by_client.clear()
            for e in entries:
                e.ended = "the server is stopping"
        for e in entries:
            self._close(e)
        if self._reaper is not None:
            self._reaper.join(5)

    # ------------------------------------------------------------------ table
    @property
    def default(self) -> Session:
        return self._sessions[DEFAULT_ID]

    def get(self, sid: str, touch: bool = True) -> Session | None:
        with self._lock:
            entry = self._sessions.get(sid)
        if entry is not None and touch:
            entry.touch()
        return entry

    def for_client(self, client_id: int) -> Session | None:
        with self._lock:
            sid = self._by_client.get(int(client_id))
            return self._sessions.get(sid) if sid else None

    def list(self, owner: str | None = None, key: str | None = None,
             everyone: bool = True) -> list[dict]:
        """Summaries of every session (``everyone``), else of those that ``owner`` /
        ``key`` own (:meth:`Session.owned_by`)."""
        with self._lock:
            entries = list(self._sessions.values())
        return [e.summary(self.mode) for e in entries
                if everyone or e.owned_by(owner, key)]

    def entries(self) -> list[Session]:
        """Every session of this process (a snapshot of the table)."""
        with self._lock:
            return list(self._sessions.values())

    def count(self) -> int:
        """Sessions counted against ``max_sessions``: what users count (in private mode the
        hidden default session, which no tab shows, is not one of them)."""
        with self._lock:
            return self._counted()

    def _counted(self) -> int:
        hidden = self.mode != "shared" and DEFAULT_ID in self._sessions
        return len(self._sessions) - hidden + self._building.total()

    @property
    def room(self) -> int:
        """Sessions this process can still start."""
        return max(0, self.max_sessions - self.count())

    @property
    def accepting(self) -> bool:
        """Whether this process can take another session (the balancer's readiness)."""
        return self.room > 0

    def create(self, origin: str = "rest", owner: str | None = None,
               client: str | None = None) -> Session:
        """A new session on the server's scene, started, belonging to ``owner`` (and the
        holder of its key). SessionLimitError when full, ClientLimitError when ``client``
        (the maker's address key; None: not counted) made ``sessions_per_client`` live
        sessions already."""
        with self._lock:
            if self._stop.is_set():
                raise SimulationStopped(NO_NEW_SESSION)
            if self._counted() >= self.max_sessions:
                self.refused += 1
                raise SessionLimitError(
                    f"the server is full: {self.max_sessions} sessions (--max-sessions)")
            mine = self._made_by(client)
            if mine >= self.sessions_per_client:
                self.refused += 1
                raise ClientLimitError(
                    f"this computer ({client}) already runs {mine} sessions here "
                    f"(--sessions-per-client {self.sessions_per_client}); close one first")
            self._reserve(client, +1)
            sid = self.id_prefix + secrets.token_hex(4)
            while sid in self._sessions:
                sid = self.id_prefix + secrets.token_hex(4)
        try:
            sess = self._new_simulation_session(sid)
        except BaseException:
            with self._lock:
                self._reserve(client, -1)
            raise
        entry = Session(sid, sess, origin, owner=owner, client=client)
        with self._lock:
            self._reserve(client, -1)
            stopping = self._stop.is_set()
            if not stopping:
                self._sessions[sid] = entry
        if stopping:  # stop() ran while this one was built: it is never started
            sess.stop()
            raise SimulationStopped(NO_NEW_SESSION)
        self._record(entry)
        sess.start()
        log.info("session %s created (%s); %d sessions", sid, origin, self.count())
        return entry

    def delete(self, sid: str, why: str = "it was ended") -> bool:
        """Release a session (not the default one: ValueError). False if unknown. A tab
        showing it is told ``why`` and offered a new one (``notify``)."""
        if sid == DEFAULT_ID:
            raise ValueError("the default session cannot be deleted")
        with self._lock:
            entry = self._sessions.pop(sid, None)
            if entry is None:
                return False
            entry.ended = why
            shown = sorted(entry.views)  # a tab whose view is still being built: _show tells it
            for cid in entry.clients:
                self._by_client.pop(cid, None)
            if entry.owner is not None and not entry.clients:
                self._remember(entry.owner, why)
        self._close(entry)
        if self.journal is not None:  # after its loop stopped: no later write brings it back
            self.journal.remove(sid)
        for cid in shown:
            self._tell(cid, entry.gone_text(), ended=True)
        log.info("session %s released (%s); %d sessions", sid, why, self.count())
        return True

    def _remember(self, owner: str, why: str) -> None:
        """Keep what happened to ``owner``'s session for its next tab (under the lock)."""
        self._released[owner] = why
        self._released.move_to_end(owner)
        while len(self._released) > REMEMBER_RELEASED:
            self._released.popitem(last=False)

    def _tell(self, client_id: int, text: str, ended: bool) -> None:
        if self.notify is None:
            return
        try:
            self.notify(client_id, text, ended)
        except Exception:  # noqa: BLE001 - the tab may have left meanwhile
            log.exception("telling client %s about its session failed", client_id)

    # ------------------------------------------------------------------ browser tabs
    def attach(self, target: Any, client_id: int, owner: str | None = None,
               client: str | None = None) -> Session:
        """A browser tab connected. Shared mode: it watches the default session (already on
        ``server.scene``). Private mode: the tab's browser (``owner``) gets back its session
        that no tab shows (a reload keeps the tissue), else a new session of its own shown
        on ``target`` (the tab's :class:`~tissue_app.viewer.view.ClientTarget`); when there
        is no room for one, the session another tab of that browser shows (a reload that
        connects before its old tab closed); SessionLimitError when the class is full or
        ``client`` runs ``sessions_per_client`` already and the browser has no session."""
        released = None
        if self.mode == "shared":
            entry = self.default
        else:
            with self._lock:
                entry = next((e for e in self._sessions.values() if owner is not None and
                              e.origin == "tab" and e.owner == owner and not e.clients), None)
                released = self._released.pop(owner, None) if owner and entry is None \
                    else None
            if entry is None and not self._has_room(client):
                # a reload whose old tab has not closed yet (or a second tab of the same
                # browser) shows that browser's own tissue rather than "the class is full"
                entry = self._shown_to(owner)
            if entry is None:
                entry = self.create(origin="tab", owner=owner, client=client)
        if self.mode == "private" and self.show is not None:
            self._show(entry, client_id, lambda: self.show(target, entry))
        else:
            self._add_client(entry, client_id)
        entry.touch()
        if released is not None:
            self._tell(client_id, f"Your earlier tissue is gone ({released}); this is a new "
                       "one.", ended=False)
        return entry

    def own_tab_session(self, owner: str | None) -> Session | None:
        """Browser ``owner``'s tab session that no tab shows (a reload gets it back), or None."""
        if owner is None:
            return None
        with self._lock:
            return next((e for e in self._sessions.values() if e.origin == "tab" and
                         e.owner == owner and not e.clients), None)

    def watch(self, entry: Session, client_id: int, show: Callable[[], Any]) -> None:
        """Tab ``client_id`` shows ``entry`` through the view ``show()`` builds (class mode:
        a student watching the lecturer's session); :meth:`detach` ends it."""
        self._show(entry, client_id, show)
        entry.touch()

    def _add_client(self, entry: Session, client_id: int) -> None:
        with self._lock:
            entry.clients.add(int(client_id))
            self._by_client[int(client_id)] = entry.id

    def _show(self, entry: Session, client_id: int, show: Callable[[], Any]) -> None:
        """Count tab ``client_id`` on ``entry`` and keep the view ``show()`` builds. When the
        session ends while the view is built (its owner or the lecturer ended it, the server
        stops) the view is closed, the tab is counted nowhere, and SimulationStopped tells
        the caller, who tells the tab (:meth:`delete` tells only the tabs with a view)."""
        cid = int(client_id)
        self._add_client(entry, cid)
        try:
            view = show()
        except SimulationStopped:  # the session's loop stopped under the view's first reads
            self._uncount(entry, cid)
            raise SimulationStopped(entry.gone_text()) from None
        except BaseException:
            self._uncount(entry, cid)
            raise
        with self._lock:
            ended = entry.ended is not None
            if not ended:
                entry.views[cid] = view
        if ended:
            view.close()
            self._uncount(entry, cid)
            raise SimulationStopped(entry.gone_text())

    def _uncount(self, entry: Session, cid: int) -> None:
        with self._lock:
            entry.clients.discard(cid)
            if self._by_client.get(cid) == entry.id:
                del self._by_client[cid]

    def _made_by(self, client: str | None) -> int:
        """Live sessions made by ``client`` (an address key; None: not counted), those being
        built included. Lock held."""
        if client is None:
            return 0
        return self._building[client] + sum(e.client == client for e in self._sessions.values())

    def _reserve(self, client: str | None, change: int) -> None:
        """A session for ``client`` starts (+1) or ends (-1) being built. Lock held."""
        self._building[client] += change
        if self._building[client] <= 0:
            del self._building[client]  # holds only the addresses building one now

    def _has_room(self, client: str | None) -> bool:
        """Whether :meth:`create` would make a session for ``client`` now."""
        with self._lock:
            return self._counted() < self.max_sessions and \
                self._made_by(client) < self.sessions_per_client

    def _shown_to(self, owner: str | None) -> Session | None:
        """The newest tab session of browser ``owner`` that a tab shows now, or None."""
        if owner is None:
            return None
        with self._lock:
            mine = [e for e in self._sessions.values()
                    if e.origin == "tab" and e.owner == owner and e.clients]
        return mine[-1] if mine else None

    def detach(self, client_id: int) -> None:
        """A tab went away: its view stops; its session stays until idle (a REST client may
        still use it) and is then released."""
        with self._lock:
            sid = self._by_client.pop(int(client_id), None)
            entry = self._sessions.get(sid) if sid else None
            if entry is not None:
                entry.clients.discard(int(client_id))
        if entry is None:
            return
        view = entry.views.pop(int(client_id), None)
        if view is not None:
            view.close()
        entry.touch()

    # ------------------------------------------------------------------ journal
    def _record(self, entry: Session) -> None:
        """Write ``entry``'s journal record now (its loop not started yet: on this thread)
        and again after each batch of its commands that changed its scene, parameters or
        loads (in its simulation thread)."""
        journal = self.journal
        if journal is None or entry.id == DEFAULT_ID:
            return
        written: list[tuple] = []  # the description last written (one element at most)

        def record(sim) -> None:
            desc = journal.describe(sim)
            if written and written[0] == desc:
                return
            with self._lock:
                live = self._sessions.get(entry.id) is entry
            if live and journal.write(Record(entry.id, entry.key, entry.owner, entry.client,
                                             entry.origin, entry.created, *desc)):
                written[:] = [desc]

        record(entry.loop.simulation)
        entry.loop.add_command_listener(record)

    def restore(self, scene_ok: Callable[[str], bool] = lambda spec: True) -> list[str]:
        """Bring back the sessions the journal records (a worker process started in place of
        one that died): each with its id, key, owner, maker's address, origin, scene
        (``scene_ok(spec)`` must accept it), parameters and loads, its tissue at rest; at
        most ``max_sessions`` (the newest records). A record that cannot be restored is
        skipped, logged with its id and removed. The restored ids."""
        if self.journal is None:
            return []
        done = []
        for rec in self.journal.read():
            if not self._has_room(None):
                log.warning("journal record %s skipped and removed: already %d sessions "
                            "(--max-sessions)", rec.id, self.max_sessions)
                self.journal.remove(rec.id)
                continue
            try:
                done.append(self._restore(rec, scene_ok).id)
            except Exception as exc:  # noqa: BLE001 - one bad record must not stop the worker
                log.warning("journal record %s skipped and removed: %s: %s", rec.id,
                            type(exc).__name__, exc)
                self.journal.remove(rec.id)
        return done

    def _restore(self, rec: Record, scene_ok: Callable[[str], bool]) -> Session:
        if not scene_ok(rec.scene):
            raise ValueError(f"scene {rec.scene[:200]!r} is not one this server may load")
        with self._lock:
            if rec.id in self._sessions:
                raise ValueError("its id is in use")
        sim = self.build(rec.scene)
        sim.update_params(rec.params)
        for load in rec.loads:
            sim.set_load(load["particle"], load["force"])
        loop = SimulationLoop(sim, fps=sim.scene.playback.fps, name=f"sim-{rec.id}")
        entry = Session(rec.id, loop, rec.origin, owner=rec.owner, client=rec.client,
                        key=rec.key, created=rec.created)
        with self._lock:
            self._sessions[rec.id] = entry
        self._record(entry)
        loop.start()
        log.info("session %s restored from its journal (%s, scene %s, its parameters, %d "
                 "constant loads, its owner and key kept); its positions and velocities "
                 "restart from rest", rec.id, rec.origin, sim.scene.name, len(rec.loads))
        return entry

    # ------------------------------------------------------------------ internals
    def _new_simulation_session(self, sid: str) -> SimulationLoop:
        sim = self.start_from() if self.start_from is not None and sid != DEFAULT_ID \
            else self.build(self.scene)
        return SimulationLoop(sim, fps=sim.scene.playback.fps, name=f"sim-{sid}")

    @staticmethod
    def _close(entry: Session) -> None:
        for view in list(entry.views.values()):
            try:
                view.close()
            except Exception:  # noqa: BLE001 - release the rest anyway
                log.exception("closing a view of session %s failed", entry.id)
        entry.views.clear()
        entry.loop.stop()

    def reap(self) -> list[str]:
        """Release every session idle for ``idle_s`` (no tab, no REST use); their ids."""
        with self._lock:
            idle = [e.id for e in self._sessions.values()
                    if e.id != DEFAULT_ID and not e.clients and e.idle_s() >= self.idle_s]
        why = f"released after {self.idle_s / 60:g} min without a tab or REST use"
        done = [sid for sid in idle if self.delete(sid, why)]
        self.released += len(done)
        self.doze()
        return done

    def doze(self) -> list[str]:
        """Private and class mode: put every session without a tab and unused for ``DORMANT_S`` to
        sleep (no frames, no CPU) until its next use; their ids."""
        if self.mode == "shared":
            return []
        with self._lock:
            entries = [e for e in self._sessions.values()
                       if not e.clients and not e.loop.dormant and e.idle_s() >= DORMANT_S]
        for e in entries:
            e.loop.set_dormant(True)
            log.info("session %s dormant (no tab, no REST use for %.0f s)", e.id, DORMANT_S)
        return [e.id for e in entries]

    def _reap_loop(self) -> None:
        soonest = min(self.idle_s, DORMANT_S) if self.mode != "shared" else self.idle_s  # doze: not shared
        period = min(REAP_PERIOD_S, max(0.2, soonest / 4))
        while not self._stop.wait(period):
            try:
                self.reap()
            except Exception:  # noqa: BLE001 - the reaper must keep running
                log.exception("reaping idle sessions failed")
