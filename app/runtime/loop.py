"""One running scene: a :class:`tissue.simulation.Simulation` and the thread that steps it.

Threads (docs/design.md): viser runs GUI callbacks on a thread pool and FastAPI runs
handlers on its own loop / pool. None of them touch the simulation. They post
commands here; the simulation thread runs them between frames, in order, with
"latest wins" for keyed commands (a drag update replaces the previous,
not-yet-applied update of the same drag). A caller that needs an answer
(``call``) waits on a future the simulation thread completes.

After each frame the thread publishes an immutable :class:`FrameInfo`
(reads never block on the simulation) and calls the frame listeners (the
viewer's mesh update). An exception inside a frame is logged, the simulation
restores its last good state, and the loop keeps running.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable, Hashable
from concurrent.futures import Future
from typing import Any

from tissue.simulation import FrameInfo

log = logging.getLogger("tissue.loop")

#: A frame error that repeats is logged with its traceback at most this often (s).
FAILURE_LOG_PERIOD_S = 10.0
#: a dormant loop looks at its dormancy this often (s) even without a command
DORMANT_POLL_S = 1.0
#: the frame rates a loop runs at, whatever a scene asks (frames/s)
MIN_FPS, MAX_FPS = 1.0, 240.0
#: a tissue at rest that no viewer would show a frame of now skips its frames, but computes
#: one at least this often (s): its clock, status line and published state stay this fresh
SKIP_MAX_S = 1.0


Listener = Callable[[FrameInfo], None]


class SimulationStopped(RuntimeError):
    """A command reached a loop that has been stopped (a session ended, or the server is
    stopping): nothing ran, and nobody waits for an answer that cannot come."""


def _quantile(ordered: list[float], q: float) -> float:
    """The ``q`` quantile (0..1) of an ascending list, interpolated linearly between the
    two nearest ranks (numpy's default, ``np.quantile``); 0.0 for an empty list."""
    if not ordered:
        return 0.0
    pos = q * (len(ordered) - 1)
    lo = int(pos)
    hi = min(lo + 1, len(ordered) - 1)
    return float(ordered[lo] + (ordered[hi] - ordered[lo]) * (pos - lo))


class SimulationLoop:
    """Steps one simulation at ``fps`` frames per second in its own thread."""

    def __init__(self, sim: Any, fps: float = 60.0, name: str = "sim") -> None:
        self._sim = sim
        self.fps = float(fps)
        self._name = name
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._keyed: OrderedDict[Hashable, Callable[[Any], Any]] = OrderedDict()
        # (fn, future or None, whether fn only reads: it gives no reason for a frame)
        self._queue: deque[tuple[Callable[[Any], Any], Future | None, bool]] = deque()
        self._listeners: list[Listener] = []
        self._scene_listeners: list[Callable[[Any], None]] = []
        self._command_listeners: list[Callable[[Any], None]] = []
        self._gates: list[Callable[[], bool]] = []
        self.skipped_frames = 0  # frames not computed: at rest, and no viewer would show them
        self._thread: threading.Thread | None = None
        self._running = threading.Event()
        self._stopped = False  # set once by stop(): no command is queued after it
        self._dormant = False
        self._latest: FrameInfo | None = None
        self._frame_times: deque[float] = deque(maxlen=240)
        self._tick_times: deque[float] = deque(maxlen=240)
        self._seq = 0
        self._published_at = time.perf_counter()
        self.failures = 0  # frames that raised (each restored the last good state)
        self._last_failure = ""
        self._last_failure_log = 0.0

    # ---------------------------------------------------------------- lifecycle
    def start(self) -> None:
        """Start the thread (once; a stopped loop stays stopped: its session was released
        while it was being built)."""
        if self._thread is not None or self._stopped:
            return
        self._running.set()
        self._publish(self._sim.frame_info(), 0.0)
        self._thread = threading.Thread(target=self._loop, name=f"{self._name}-loop", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 5.0) -> None:
        """Stop the thread (waiting up to ``timeout`` s for its frame to end); every command
        still queued, and every later one, fails with :class:`SimulationStopped`."""
        with self._lock:
            self._stopped = True
        self._running.clear()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None
        self._fail_pending()
        close = getattr(self._sim, "close", None)
        if close is not None:
            close()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # ---------------------------------------------------------------- commands
    @property
    def dormant(self) -> bool:
        return self._dormant

    def set_dormant(self, dormant: bool) -> None:
        """Dormant: the loop still runs every command as it arrives, but advances no frame
        (the session's clock stops): a session nobody watches or calls costs no CPU.
        Waking resumes the frames from where they stopped (no catch-up)."""
        self._dormant = bool(dormant)
        self._wake.set()

    def post(self, fn: Callable[[Any], Any], key: Hashable | None = None,
             wake: bool = True) -> None:
        """Run ``fn(sim)`` in the simulation thread before the next frame.

        With a ``key``, a later post with the same key replaces this one if it
        has not run yet (latest wins). ``wake`` False: the thread is not woken for it, it
        runs with the next frame's commands (a pointer update changes nothing before the
        next frame, and 30-60 of them a second each woke a thread that had nothing else
        to do). A stopped loop drops it (nothing would run it)."""
        with self._lock:
            if self._stopped:
                return
            if key is None:
                self._queue.append((fn, None, False))
            else:
                self._keyed.pop(key, None)
                self._keyed[key] = fn
        if wake:
            self._wake.set()

    def call(self, fn: Callable[[Any], Any], timeout: float = 30.0, reads: bool = False) -> Any:
        """Run ``fn(sim)`` in the simulation thread and return its result (or raise its error).
        ``reads``: see :meth:`submit`."""
        return self.submit(fn, reads).result(timeout=timeout)

    def submit(self, fn: Callable[[Any], Any], reads: bool = False) -> Future:
        """Queue ``fn(sim)`` for the simulation thread; the future gets its result. An async
        caller awaits it (``asyncio.wrap_future``) without holding a worker thread.

        Any command makes the next frame computed, even one a frame gate would leave out
        (a tissue at rest whose tabs play the beat themselves): it may have changed what
        they show. ``reads=True`` says ``fn`` only reads (a REST GET, a snapshot), so a
        client that polls does not buy frames."""
        fut: Future = Future()
        with self._lock:
            if self._stopped:
                fut.set_exception(self._stopped_error())
                return fut
            queued = self.running
            if queued:
                self._queue.append((fn, fut, reads))
        if not queued:
            # Not started (tests, batch): run inline, there is no other thread.
            self._run_command(fn, fut)
            return fut
        self._wake.set()
        return fut

    def _stopped_error(self) -> SimulationStopped:
        return SimulationStopped(f"the {self._name} simulation has stopped")

    def _fail_pending(self) -> None:
        """After the thread's last frame: fail the commands nobody will run (their callers
        would wait out their timeouts, and a server's stop would wait for those callers)."""
        with self._lock:
            queued = list(self._queue)
            self._queue.clear()
            self._keyed.clear()
        for _fn, fut, _reads in queued:
            if fut is not None and not fut.done():
                fut.set_exception(self._stopped_error())

    def add_listener(self, fn: Listener) -> None:
        with self._lock:
            self._listeners.append(fn)

    def remove_listener(self, fn: Listener) -> None:
        """Stop calling ``fn`` after frames (a viewer that went away); unknown ``fn``: no-op."""
        with self._lock:
            if fn in self._listeners:
                self._listeners.remove(fn)

    def add_frame_gate(self, fn: Callable[[], bool]) -> None:
        """``fn()`` (any thread's state, read in the simulation thread; quick): whether its
        viewer would show a frame made now. While every gate says no and the tissue is at
        rest (the last frame simulated nothing: no drag, no load, particles at rest, so a
        frame is a function of the clock alone) and no command came, the loop computes no
        frame; the next one it computes advances the clock by the ticks it skipped. At most
        ``SKIP_MAX_S`` go by without a frame. Without gates (a session only the API uses)
        every frame is computed."""
        with self._lock:
            self._gates.append(fn)

    def remove_frame_gate(self, fn: Callable[[], bool]) -> None:
        """Forget a gate (its viewer went away); unknown ``fn``: no-op."""
        with self._lock:
            if fn in self._gates:
                self._gates.remove(fn)

    def add_scene_listener(self, fn: Callable[[Any], None]) -> None:
        """``fn(sim)`` runs in the simulation thread after a new scene is swapped in."""
        with self._lock:
            self._scene_listeners.append(fn)

    def remove_scene_listener(self, fn: Callable[[Any], None]) -> None:
        """Stop calling ``fn`` on a scene switch; unknown ``fn``: no-op."""
        with self._lock:
            if fn in self._scene_listeners:
                self._scene_listeners.remove(fn)

    def add_command_listener(self, fn: Callable[[Any], None]) -> None:
        """``fn(sim)`` runs in the simulation thread after each batch of commands (a
        parameter change, a load, a scene switch: whatever may have changed the session)."""
        with self._lock:
            self._command_listeners.append(fn)

    def replace_simulation(self, sim: Any) -> None:
        """Swap in a new (already built) simulation; runs in the simulation thread."""

        def swap(old: Any) -> None:
            self._sim = sim
            close = getattr(old, "close", None)
            if close is not None:
                close()  # a scene switch cancels the old scene's background work
            for fn in list(self._scene_listeners):
                fn(sim)
            self._publish(sim.frame_info(), 0.0)

        self.call(swap)

    def publish_now(self) -> None:
        """Publish the simulation's frame as it stands. Call inside a command (the simulation
        thread) that changed the state: a read right after it (:meth:`latest`, ``GET
        /api/state``) sees what it did, not the frame of the last tick before it."""
        self._publish(self._sim.frame_info(), 0.0)

    # ---------------------------------------------------------------- reading
    def latest(self) -> FrameInfo:
        """The last published frame (never blocks on the simulation)."""
        info = self._latest
        assert info is not None, "session not started"
        return info

    @property
    def simulation(self) -> Any:
        """The simulation object. Read-only use outside the simulation thread
        (e.g. static metadata); anything mutable goes through post / call."""
        return self._sim

    def stats(self) -> dict[str, float | bool]:
        """Server-side frame time (median / p95 / max ms over the last 240 frames), the
        achieved frame rate, ``frame_age_s``: seconds since the last frame was published
        (grows when the loop is stuck, or while dormant), and ``dormant``."""
        ft = sorted(self._frame_times)  # one sort in Python: a few us, not numpy's ~60 for three
        ticks = list(self._tick_times)
        rate = (len(ticks) - 1) / (ticks[-1] - ticks[0]) if len(ticks) > 2 else 0.0
        return {
            "frame_ms_median": _quantile(ft, 0.5),
            "frame_ms_p95": _quantile(ft, 0.95),
            "frame_ms_max": ft[-1] if ft else 0.0,
            "fps": rate,
            "target_fps": self.fps,
            "frame_age_s": time.perf_counter() - self._published_at,
            "dormant": self._dormant,
        }

    # ---------------------------------------------------------------- loop
    def _drain(self) -> bool:
        """Run the commands posted since the last drain; whether one of them may have changed
        the simulation (any but a ``reads`` one)."""
        with self._lock:
            keyed = list(self._keyed.values())
            self._keyed.clear()
            queued = list(self._queue)
            self._queue.clear()
        for fn, fut, _reads in queued:
            self._run_command(fn, fut)
        for fn in keyed:
            self._run_command(fn, None)
        if queued or keyed:
            for listener in list(self._command_listeners):
                try:
                    listener(self._sim)
                except Exception:  # noqa: BLE001 - a listener must not stop the loop
                    log.exception("command listener failed")
        return bool(keyed) or not all(reads for _fn, _fut, reads in queued)

    def _unseen(self, since_s: float) -> bool:
        """Whether the frame due now can be left out (:meth:`add_frame_gate`); ``since_s``:
        seconds since the last frame computed."""
        latest = self._latest
        with self._lock:
            gates = list(self._gates)
        if not gates or latest is None or latest.physics_active or latest.drags \
                or since_s >= SKIP_MAX_S:
            return False
        try:
            return not any(gate() for gate in gates)
        except Exception:  # noqa: BLE001 - a gate that fails: compute the frame
            log.exception("frame gate failed")
            return False

    def _run_command(self, fn: Callable[[Any], Any], fut: Future | None) -> None:
        try:
            result = fn(self._sim)
        except BaseException as exc:  # noqa: BLE001 - reported to the caller or logged
            if fut is not None:
                fut.set_exception(exc)
            else:
                log.warning("command failed: %s", exc)
            return
        if fut is not None:
            fut.set_result(result)

    def _publish(self, info: FrameInfo, frame_ms: float) -> None:
        self._seq += 1
        info = dataclasses.replace(info, seq=self._seq, frame_ms=frame_ms)
        self._latest = info
        self._published_at = time.perf_counter()
        for fn in list(self._listeners):
            try:
                fn(info)
            except Exception:  # noqa: BLE001 - a listener must not stop the loop
                log.exception("frame listener failed")

    def _recover(self, exc: Exception) -> FrameInfo:
        """A frame raised: log it (a repeating error once per ``FAILURE_LOG_PERIOD_S``, not
        60 tracebacks a second), restore the last good state, and return a frame to
        publish. If even that fails, the last published frame is published again: the
        loop never dies."""
        self.failures += 1
        text = f"{type(exc).__name__}: {exc}"
        now = time.perf_counter()
        if text != self._last_failure or now - self._last_failure_log > FAILURE_LOG_PERIOD_S:
            log.error("frame failed (%d failures so far); restoring the last good state",
                      self.failures, exc_info=exc)
            self._last_failure, self._last_failure_log = text, now
        try:
            self._sim.restore_last_good(f"frame failed: {exc}")
            return self._sim.frame_info()
        except Exception:  # noqa: BLE001 - keep the loop alive whatever happens
            log.exception("could not restore the last good state; showing the last frame")
            return self._latest

    def _period(self) -> float:
        """Seconds to the next frame: the simulation's ``frame_rate`` (lower while its
        tissue only follows the beat), else the loop's ``fps``; within 1 .. 240 frames/s
        whatever a scene says (the loop must come round to its commands)."""
        try:
            rate = float(getattr(self._sim, "frame_rate", self.fps))
        except Exception:  # noqa: BLE001 - a frame rate that cannot be read: the loop's own
            rate = self.fps
        if not math.isfinite(rate) or rate <= 0:
            rate = self.fps
        return 1.0 / min(max(rate, MIN_FPS), MAX_FPS)

    def _loop(self) -> None:
        period = self._period()  # the wall time the next frame advances by
        owed = 0.0  # wall time of the frames skipped since the last one computed (s)
        changed = False  # a command that may change the frame ran since the last one computed
        next_tick = last_tick = time.perf_counter()
        while self._running.is_set():
            if self._dormant:
                self._wake.wait(DORMANT_POLL_S)  # a command or set_dormant wakes it
                self._wake.clear()
                changed |= self._drain()
                next_tick = last_tick = time.perf_counter()
                owed = 0.0
                continue
            now = time.perf_counter()
            if now < next_tick:
                # Between frames: run commands as they arrive, advance only on the tick.
                self._wake.wait(next_tick - now)
                self._wake.clear()
                changed |= self._drain()
                faster = self._period()
                if faster < period:  # e.g. a drag began: its first frame comes sooner
                    period, next_tick = faster, min(next_tick, last_tick + faster)
                continue
            t0 = now
            changed |= self._drain()
            if not changed and self._unseen(t0 - last_tick):
                self.skipped_frames += 1
                owed += period  # the next frame computed catches the clock up
            else:
                try:
                    info = self._sim.advance(period + owed)
                except Exception as exc:  # noqa: BLE001 - keep the loop alive
                    info = self._recover(exc)
                owed, changed = 0.0, False
                ms = (time.perf_counter() - t0) * 1e3
                self._frame_times.append(ms)
                self._tick_times.append(t0)
                self._publish(info, ms)
                last_tick = t0
            period = self._period()
            next_tick += period
            if next_tick < time.perf_counter() - period:
                next_tick = time.perf_counter()  # fell behind: no catch-up burst
        self._fail_pending()
