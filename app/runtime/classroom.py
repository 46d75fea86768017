"""Class mode (``tissue serve --mode class``): the lecturer's session, watched by every
student tab, and the students' own sessions copied from it.

- The lecturer's session is the session manager's ``default`` one. One simulation thread
  computes one frame for the whole room: a watching student tab is a read-only view of that
  session (:class:`tissue_app.viewer.classtabs.ClassTabs`), not a session of its own.
- A student's own session (the "take my own" button, or ``POST /api/sessions``) is a new
  simulation of the lecturer's scene and parameters at the lecturer's current time, its
  particles' positions, velocities and virtual-spring flags and its constant loads copied
  (:meth:`Classroom.fork_simulation`); the snapshot is read by the lecturer's own simulation
  thread, between its frames.
- A push (parameters or a scene) and a reset reach the lecturer's and every student's session
  through each session's simulation thread (``loop.call``): no physics in a request. A
  parameter push is checked against every session first (:func:`tissue.changes.plan_change`)
  and a scene push builds every new simulation before swapping any, so a refused push
  changes nothing.
- The lecturer's table (``GET /api/class``, the ``/class`` page) lists at most
  :data:`MAX_ROWS` rows and is built at most once per :data:`TABLE_EVERY_S` whatever the
  number of pages polling it.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from tissue.changes import plan_change
from tissue.names import FAMILY_NAMES
from tissue_app.runtime.loop import SimulationStopped
from tissue_app.runtime.sessions import DEFAULT_ID, Session, SessionManager

#: rows of the lecturer's table at most (watching tabs and students' sessions)
MAX_ROWS = 200
#: student tabs watching the lecturer's session at most (one process holds ~24 at 29 updates/s
#: and 39 at 19, docs/classroom.md); one more is told the class is full
MAX_WATCHERS = 40
#: the lecturer's table is rebuilt at most this often (s); pages poll every 0.5 s
TABLE_EVERY_S = 0.25


def check_class_tokens(token: str | None, admin_token: str | None) -> None:
    """ParameterError naming what is missing: class mode tells students (the class token)
    from the lecturer (the admin token), so it needs both."""
    from tissue.errors import ParameterError

    missing = [what for what, value in (("--token (the students' class token, or "
                                         "--token-file / $TISSUE_TOKEN)", token),
                                        ("--admin-token (the lecturer's, or "
                                         "--admin-token-file / $TISSUE_ADMIN_TOKEN)",
                                         admin_token)) if not value]
    if missing:
        raise ParameterError("--mode class needs " + " and ".join(missing) + ": students "
                             "watch or fork with the class token, the lecturer drives and "
                             "pushes with the admin token")


@dataclass(frozen=True)
class Snapshot:
    """What a student's session starts from: the lecturer's scene (a deep copy, with its
    live parameters), playback time (s), particle state (a copy) and constant loads."""

    scene: Any
    time: float
    state: Any
    loads: list[dict]
    params: dict


def _snapshot(sim) -> Snapshot:
    """Runs in the lecturer's simulation thread."""
    return Snapshot(sim.scene.model_copy(deep=True), float(sim.time), sim.state.copy(),
                    sim.loads(), sim.params())


def adopt(sim, snap: Snapshot, params: bool = True) -> None:
    """Make ``sim`` the lecturer's tissue of ``snap`` (in ``sim``'s own thread, or before its
    loop starts): its parameters (``params``), drags ended, its rest lattice moved to the
    lecturer's time, positions / velocities / flags copied (when the particle counts agree),
    the lecturer's constant loads."""
    if params:
        sim.update_params({k: v for k, v in snap.params.items() if k != "step"})
    sim.end_all_drags()
    sim.move_rest(snap.time)
    if sim.state.n == snap.state.n:
        sim.state.copy_from(snap.state)
        sim.stepper.remember_good()
    sim.clear_loads()
    for load in snap.loads:
        sim.set_load(load["particle"], load["force"])
    sim.params_version += 1  # every panel showing it sets its controls again


def _row(entry: Session, kind: str, client: int | None = None) -> dict:
    """One line of the lecturer's table, read from the published frame and the scene
    (no call into the simulation thread: the table costs the sessions nothing)."""
    loop = entry.loop
    st = loop.stats()
    try:
        info = loop.latest()
        dragging = bool(info.drags)
        physics = loop.simulation.scene.physics
        ks = {f: float(getattr(physics, f).k) for f in FAMILY_NAMES}
        scene = loop.simulation.scene.name
    except Exception:  # noqa: BLE001 - a session starting or ending: shown without numbers
        dragging, ks, scene = False, {}, ""
    return {"kind": kind, "session": entry.id, "client": client, "tabs": len(entry.clients),
            "scene": scene, "k": ks, "dragging": dragging and kind != "watching",
            "fps": 0.0 if st["dormant"] else round(float(st["fps"]), 1),
            "frame_ms": round(float(st["frame_ms_median"]), 2), "dormant": bool(st["dormant"])}


class Classroom:
    """The class of one server process: ``sessions`` (its SessionManager; the ``default``
    session is the lecturer's) and ``build`` (scene spec or Scene -> Simulation). Which tabs
    on the lecturer's session are the lecturer's own and which are watching students is
    told by the viewer (:meth:`tab_joined` / :meth:`tab_left`)."""

    def __init__(self, sessions: SessionManager, build: Callable[[Any], Any]) -> None:
        self.sessions = sessions
        self.build = build
        self._lock = threading.Lock()
        self.max_watchers = MAX_WATCHERS
        self._lecturer_tabs: set[int] = set()
        self._watching: set[int] = set()
        self._table: tuple[float, dict] | None = None  # (monotonic time built, table)

    # ------------------------------------------------------------------ who is where
    @property
    def lecturer(self) -> Session:
        return self.sessions.default

    def students(self) -> list[Session]:
        """Every session but the lecturer's (forked tabs and REST-made ones)."""
        return [e for e in self.sessions.entries() if e.id != DEFAULT_ID]

    def tab_joined(self, client_id: int, lecturer: bool) -> bool:
        """Count tab ``client_id`` on the lecturer's session; False (not counted) for a
        student's beyond ``max_watchers``."""
        with self._lock:
            if not lecturer and len(self._watching) >= self.max_watchers:
                return False
            (self._lecturer_tabs if lecturer else self._watching).add(int(client_id))
            return True

    def tab_left(self, client_id: int) -> None:
        with self._lock:
            self._lecturer_tabs.discard(int(client_id))
            self._watching.discard(int(client_id))

    def watching(self) -> list[int]:
        with self._lock:
            return sorted(self._watching)

    # ------------------------------------------------------------------ forks
    def snapshot(self) -> Snapshot:
        """The lecturer's tissue now (read by its simulation thread)."""
        return self.lecturer.loop.call(_snapshot, reads=True)

    def fork_simulation(self):
        """A new Simulation that is the lecturer's tissue now (the manager's ``start_from``)."""
        snap = self.snapshot()
        sim = self.build(snap.scene)
        adopt(sim, snap, params=False)  # the scene copy carries the parameters already
        return sim

    # ------------------------------------------------------------------ the lecturer's commands
    def _targets(self) -> list[Session]:
        return [self.lecturer, *self.students()]

    def push_params(self, patch: dict) -> list[str]:
        """Apply ``patch`` (``Simulation.update_params``' layout) to the lecturer's and every
        student's session; SceneError naming the field (and nothing changed) when any
        session refuses it. The ids of the sessions changed."""
        targets = self._live(self._targets(), lambda sim: plan_change(sim, patch))
        # every check before any change: a refused push changes nothing
        return [e.id for e in self._live(targets, lambda sim: sim.update_params(patch))]

    def _live(self, targets: list[Session], fn: Callable[[Any], Any]) -> list[Session]:
        """Run ``fn`` in each target's simulation thread; the targets it ran in. A student's
        session that ended meanwhile is left out; the lecturer's raises (the server stops)."""
        done = []
        for e in targets:
            try:
                e.loop.call(fn)
            except SimulationStopped:
                if e is self.lecturer:
                    raise
                continue
            done.append(e)
        return done

    def push_scene(self, spec: Any) -> list[str]:
        """Load scene ``spec`` in the lecturer's and every student's session (each its own
        new simulation, all built before any is swapped in). The ids of the sessions changed."""
        targets = self._targets()
        sims = [self.build(spec) for _ in targets]  # a bad scene raises here: nothing changed
        for e, sim in zip(targets, sims, strict=True):
            e.loop.replace_simulation(sim)
        return [e.id for e in targets]

    def reset(self) -> list[str]:
        """Every student's session back to the lecturer's tissue now (its scene's parameters,
        positions, velocities and loads; drags ended). The ids of the sessions reset."""
        snap = self.snapshot()
        done = []
        for e in self.students():
            try:
                if e.loop.simulation.scene.name != snap.scene.name:
                    e.loop.replace_simulation(self.build(snap.scene.model_copy(deep=True)))
                e.loop.call(lambda sim: adopt(sim, snap))
            except SimulationStopped:
                continue  # ended meanwhile: nothing to reset
            done.append(e.id)
        return done

    # ------------------------------------------------------------------ the lecturer's table
    def table(self) -> dict:
        """The lecturer's session and every student tab / session, at most ``MAX_ROWS`` rows;
        rebuilt at most once per ``TABLE_EVERY_S`` (the same dict in between)."""
        now = time.monotonic()
        with self._lock:
            cached = self._table
            if cached is not None and now - cached[0] < TABLE_EVERY_S:
                return cached[1]
            watching = sorted(self._watching)
            lecturer_tabs = len(self._lecturer_tabs)
        lecturer = self.lecturer
        rows = [_row(lecturer, "watching", cid) for cid in watching
                if cid in lecturer.clients]
        rows += [_row(e, "forked" if e.origin == "tab" else "rest") for e in self.students()]
        out = {"generated": time.time(), "refresh_s": TABLE_EVERY_S,
               "lecturer": {**_row(lecturer, "lecturer"), "tabs": lecturer_tabs},
               "watching": sum(r["kind"] == "watching" for r in rows),
               "forked": sum(r["kind"] != "watching" for r in rows),
               "max_sessions": self.sessions.max_sessions, "max_watchers": self.max_watchers,
               "rows": rows[:MAX_ROWS], "truncated": max(0, len(rows) - MAX_ROWS)}
        with self._lock:
            self._table = (now, out)
        return out
