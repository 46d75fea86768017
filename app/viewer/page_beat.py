"""The beat played in the page: a tab whose tissue is at rest is sent no frames.

A tissue at rest (no physics ran, no drag) shows a frame that is a function of the
playback clock alone (:mod:`tissue.playback`): its particles are the rest lattice carried
with the beat plus a constant offset ``e`` (a load's equilibrium displacement, else ~0),

    x(t) = Lu D(t) Lv^T + e,   D(t) = (1 - a) F_k + a F_{k+1},   k + a = (t * fps) mod F

with F the recorded data frames (F, m, n, 3) in data units (mm), ``fps`` the data's frame
rate (frames/s), Lu (P, m) and Lv (Q, n) the playback operator's 1-D factors (the identity
when the physics lattice is the data lattice) and t the playback time (s). A page that has
F, Lu, Lv (the *beat*, sent once per scene) and e, t and the speed (a *play*, a few hundred
bytes) evaluates every frame itself at its display rate (``static/viewer_surface.js``), and
the session computes a frame only every ``SKIP_MAX_S`` (its clock and "follow" go on) until
the tissue stops being at rest: a drag, a load, a parameter, a pause.

Protocol (one mesh):

- ``beat`` (``window.__tissueSurface.beat``): the frames and factors, keyed; the page
  answers by "pressing" a hidden button (``ack``, one per beat), so only a page that
  registered the beat is ever left to play it (a client without the evaluator, e.g. a
  websocket script, keeps being streamed every frame);
- ``play``: ``{id, beat, t, speed, offset, follow}``; re-sent with the same id to anchor the
  clock again (drift, a late joiner, "follow" toggled);
- the streamed lattice's last row is ``(program key, play id, 0)``: a lattice with a play id
  hands the beat to the page, the next one with 0 takes it back. Both travel in order on the
  tab's websocket, whatever order the page applies them in.

Bounds: a beat over ``BEAT_MAX_BYTES`` (long recordings of large lattices) is not offered:
those tabs are streamed as before.
"""

from __future__ import annotations

import base64
import dataclasses
import json
import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from tissue_app.viewer.pinned import gui_uuid

log = logging.getLogger("tissue.viewer")

#: the largest beat (its float32 data frames) a page is sent, bytes
BEAT_MAX_BYTES = 2 * 2**20
#: the page's clock is anchored again when the session's drifted this far from it (s of
#: playback time); the page lags the server by its network latency anyway
DRIFT_S = 0.03
#: e (x - rest) differing by more than this (data units) is a new play
OFFSET_TOL = 1e-6


def _b64(arr: np.ndarray, dtype: str) -> str:
    return base64.b64encode(np.ascontiguousarray(arr, dtype=dtype).tobytes()).decode("ascii")


def beat_config(frames: np.ndarray, fps: float, shape: tuple[int, int], factors, key: int) -> dict | None:
    """The beat for the page, or None when it is over :data:`BEAT_MAX_BYTES`.

    frames (F, m, n, 3) float64 (data units); fps (frames/s); shape (P, Q) the physics
    lattice; factors: ``(Lu (P, m), Lv (Q, n))`` float64, or None for the identity;
    key: an int naming it."""
    f, m, n, _ = frames.shape
    if f * m * n * 3 * 4 > BEAT_MAX_BYTES:
        return None
    cfg = {"key": int(key), "F": int(f), "m": int(m), "n": int(n), "P": int(shape[0]),
           "Q": int(shape[1]), "fps": float(fps), "frames": _b64(frames, "<f4"),
           "Lu": None, "Lv": None}
    if factors is not None:
        cfg["Lu"], cfg["Lv"] = _b64(factors[0], "<f8"), _b64(factors[1], "<f8")
    return cfg


def _call(fn: str, cfg: dict) -> str:
    """JS calling the evaluator's ``fn`` (absent: nothing happens, so nothing is acked)."""
    return _CALL.format(fn=fn) + json.dumps(cfg) + ");"


_CALL = "const E = window.__tissueSurface; if (E && E.{fn}) E.{fn}("


def parse_call(source: str, fn: str) -> dict | None:
    """The config of a ``beat`` or ``play`` call in ``source`` (JS a page was sent), else
    None: what a client that plays the beat itself without a browser reads."""
    head = _CALL.format(fn=fn)
    if not source.startswith(head) or not source.endswith(");"):
        return None
    try:
        cfg = json.loads(source[len(head):-2])
    except ValueError:
        return None
    return cfg if isinstance(cfg, dict) else None


@dataclasses.dataclass
class Play:
    """One hand-over of the beat to the page: its ``id`` (> 0, in the lattice rows), the
    beat key, playback time ``t`` (s) at ``at`` (``time.perf_counter()``), ``speed`` (x real
    time), ``period`` (s) and the offset e, (P*Q, 3) float64 or None when ~0."""

    id: int
    beat: int
    t: float
    at: float
    speed: float
    period: float
    offset: np.ndarray | None

    def time_now(self, now: float) -> float:
        return (self.t + (now - self.at) * self.speed) % self.period


class PageBeat:
    """The beat of one mesh on one target (a viser server or a ClientTarget: ``gui``,
    ``get_clients()``): which clients play it, and the current play.

    ``send(client, source)``: run JS in one client's page; ``follow()``: the follow state the
    page continues from (``{tau, ref, shift, root}``: :meth:`TissueViewer.follow_state`) or
    None (off)."""

    def __init__(self, target: Any, mesh: str, send: Callable[[Any, str], None],
                 follow: Callable[[], dict | None]) -> None:
        self.target = target
        self.mesh = mesh
        self._send = send
        self._follow = follow
        self._lock = threading.Lock()
        self._beat: dict | None = None
        self._button: Any = None
        self._acked: set[int] = set()
        self._play: Play | None = None
        self._ids = 0

    # ------------------------------------------------------------------ beat
    def set_beat(self, config: dict | None) -> None:
        """A new beat (a new scene or lattice) for every client, or None: none offered."""
        old = None
        with self._lock:
            old, self._button = self._button, None
            self._beat, self._acked, self._play = config, set(), None
        if old is not None:
            try:
                old.remove()
            except Exception:  # noqa: BLE001 - the tab's GUI went with it
                log.debug("could not remove the old beat button")
        if config is None:
            return
        button = self.target.gui.add_button("beat", visible=False)
        with self._lock:
            self._button = button
            self._beat = dict(config, mesh=self.mesh, ack=gui_uuid(button))

        uuid = gui_uuid(button)
        button.on_click(lambda event: self.acknowledged(event.client_id, uuid))
        for client in list(self.target.get_clients().values()):
            self.connected(client)

    def acknowledged(self, client_id: int, ack: str) -> None:
        """Client ``client_id`` pressed button ``ack``: it has the beat of that button (one
        of an older beat counts for nothing)."""
        with self._lock:
            if self._beat is not None and self._beat["ack"] == ack:
                self._acked.add(int(client_id))

    def connected(self, client: Any) -> None:
        """A client (a new tab, or on a new beat): the beat, and the play anchored now."""
        with self._lock:
            beat, play = self._beat, self._play
        if beat is None:
            return
        self._send(client, _call("beat", beat))
        if play is not None:
            self._send(client, self._play_source(play))

    def left(self, client_id: int) -> None:
        with self._lock:
            self._acked.discard(int(client_id))

    def ready(self) -> bool:
        """Whether every client of the target has the beat (at least one client)."""
        with self._lock:
            if self._beat is None:
                return False
            ids = set(self.target.get_clients())
            return bool(ids) and ids <= self._acked

    # ------------------------------------------------------------------ play
    @property
    def play_id(self) -> int:
        """The id of the play the page runs (0: none, the lattice is streamed)."""
        play = self._play
        return 0 if play is None else play.id

    def start(self, t: float, speed: float, period: float, offset: np.ndarray) -> int:
        """Hand the beat to the page from playback time ``t`` (s) now, with offset e
        (P*Q, 3) float64; sends the play to every client and returns its id (for the lattice
        rows of the frame that goes with it)."""
        with self._lock:
            self._ids += 1
            keep = offset if np.abs(offset).max(initial=0.0) > OFFSET_TOL else None
            self._play = Play(self._ids, self._beat["key"], float(t), time.perf_counter(),
                              float(speed), float(period), None if keep is None else keep.copy())
            play = self._play
        self._broadcast(play)
        return play.id

    def holds(self, t: float, speed: float, offset: np.ndarray) -> bool:
        """Whether the current play still shows this frame (playback time ``t``, ``speed``,
        offset e); anchors the page's clock again when it drifted over :data:`DRIFT_S`."""
        play = self._play
        if play is None or speed != play.speed:
            return False
        ref = play.offset if play.offset is not None else 0.0
        if np.abs(offset - ref).max(initial=0.0) > OFFSET_TOL:
            return False
        drift = abs(play.time_now(time.perf_counter()) - t)
        if min(drift, play.period - drift) > DRIFT_S:
            self.anchor(t)
        return True

    def anchor(self, t: float | None = None) -> None:
        """Send the play again from playback time ``t`` now (None: where it is now), e.g.
        "follow" was toggled."""
        with self._lock:
            play = self._play
            if play is None:
                return
            now = time.perf_counter()
            play.t, play.at = (play.time_now(now) if t is None else float(t)), now
        self._broadcast(play)

    def stop(self) -> None:
        """The session streams again (the next lattice carries play id 0)."""
        with self._lock:
            self._play = None

    def _broadcast(self, play: Play) -> None:
        for client in list(self.target.get_clients().values()):
            self._send(client, self._play_source(play))

    def _play_source(self, play: Play) -> str:
        cfg = {"mesh": self.mesh, "id": play.id, "beat": play.beat,
               "t": play.time_now(time.perf_counter()), "speed": play.speed,
               "offset": None if play.offset is None else _b64(play.offset, "<f4"),
               "follow": self._follow()}
        return _call("play", cfg)
