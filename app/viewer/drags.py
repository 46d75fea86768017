"""The pointer drags on a viewer's mesh, per browser tab: each drag's grab and pointer in the
tissue's own coordinates, its lease, and the synthetic "end" of a drag whose tab left.

The tissue is drawn moved by ``-shift`` while "follow" holds the sliding patch in view
(:class:`tissue_app.viewer.camera.Follower`), so viser's world points are the tissue's
coordinates minus that shift; a drag keeps the shift of its start for its whole length
(the pointer's offset is what the user sees on screen).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

import numpy as np

log = logging.getLogger("tissue.viewer")

#: ``callback(client_id, phase, hit_point, pointer_point)``. phase: "start" | "update" |
#: "end"; hit_point (3,) float64: where the press hit the surface (viser's ``start_position``,
#: live); pointer_point (3,) float64: the pointer projected on the camera-facing plane through
#: the hit point (``end_position``); both in the tissue's coordinates. Called on viser's event
#: loop: it only posts a command (no physics, no blocking). A tab that leaves mid-drag gets a
#: synthetic "end", as does one whose drag outlives its lease (:meth:`PointerDrags.expire`).
DragCallback = Callable[[int, str, np.ndarray, np.ndarray], None]


class PointerDrags:
    """The drags held on one mesh, keyed by viser client id.

    ``lock``: the viewer's lock (the follower's shift is read under it); ``shift()``: the
    follow shift now, (3,) float64 in the tissue's units; ``callback``: see
    :meth:`tissue_app.viewer.mesh.TissueViewer.set_drag_callback`."""

    def __init__(self, lock: threading.RLock, shift: Callable[[], np.ndarray],
                 callback: DragCallback | None = None) -> None:
        self._lock = lock
        self._shift = shift
        self.callback = callback
        # client id -> (hit, pointer, perf_counter time of its last start / update)
        self._active: dict[int, tuple[np.ndarray, np.ndarray, float]] = {}
        self._start_shift: dict[int, np.ndarray] = {}  # client -> follow shift at its grab

    def held(self) -> bool:
        """Whether any tab holds a drag (call with the viewer's lock held)."""
        return bool(self._active)

    def shift_of(self, client_id: int) -> np.ndarray:
        """The shift a client's points are taken with: its drag's start shift while it drags,
        else the follow shift now; (3,) float64."""
        with self._lock:
            return self._start_shift.get(client_id, self._shift())

    def forward(self, client_id: int, phase: str, hit, pointer) -> None:
        """A drag event of viser's (world points ``hit``, ``pointer``, (3,)): kept in the
        tissue's coordinates and passed to the callback."""
        with self._lock:
            if phase == "start" or client_id not in self._start_shift:
                self._start_shift[client_id] = np.array(self._shift(), dtype=np.float64)
            shift = self._start_shift[client_id]
        hit_a = np.asarray(hit, dtype=np.float64).reshape(3) + shift
        ptr_a = np.asarray(pointer, dtype=np.float64).reshape(3) + shift
        with self._lock:
            if phase == "end":
                self._active.pop(client_id, None)
                self._start_shift.pop(client_id, None)
            else:
                self._active[client_id] = (hit_a, ptr_a, time.perf_counter())
        self._call(client_id, phase, hit_a, ptr_a)

    def left(self, client_id: int) -> None:
        """A tab left: a drag it held never gets its "end" from the browser, so it gets a
        synthetic one (no force is left behind)."""
        with self._lock:
            last = self._active.pop(client_id, None)
            self._start_shift.pop(client_id, None)
        if last is not None:
            self._call(client_id, "end", last[0], last[1])

    def expire(self, lease_s: float) -> list[int]:
        """End (synthetic "end") every drag whose last start / update is older than
        ``lease_s`` seconds; their client ids. The drag lease: a tab that holds a drag
        without a single pointer update for that long loses it."""
        now = time.perf_counter()
        with self._lock:
            stale = [cid for cid, d in self._active.items() if now - d[2] > lease_s]
            ended = [(cid, self._active.pop(cid)) for cid in stale]
            # the start shift stays: pointer updates still coming map as the drag began
        for cid, (hit, ptr, _t) in ended:
            log.info("drag of client %s ended: no update for %.0f s", cid, lease_s)
            self._call(cid, "end", hit, ptr)
        return stale

    def _call(self, client_id: int, phase: str, hit: np.ndarray, ptr: np.ndarray) -> None:
        cb = self.callback
        if cb is None:
            return
        try:
            cb(client_id, phase, hit, ptr)
        except Exception:
            log.exception("drag callback failed (client %s, phase %s)", client_id, phase)
