"""viser's private API, in one place (pinned ``viser==1.1.1`` in pyproject.toml).

- :func:`run_javascript`: run JavaScript in one client's page (the texture keeper, the
  display program): viser 1.1.1 has no public call for it.
- :func:`message_backlog`: whether a client's messages still wait to be sent.
- :func:`gui_uuid`: a GUI element's id on the wire.
- :func:`put_prop` / :func:`put_position` / :func:`put_gui_prop`: a handle's property or
  position set without viser's generic setter. The setter re-derives the property's type
  from typing hints, casts, compares with the value held (``np.allclose`` for a position)
  and copies the array twice: ~0.1 ms a message, which is a tenth of a streamed frame's CPU when a frame
  sends 2-6 such messages. These build the message the setter would queue and queue it the
  same way (stamped with the handle's owner, so private scenes stay private); the caller
  has already decided that the value changed and made it the right dtype.
- :func:`guard_message_events`: viser's message buffers made safe to push to from our
  threads, and their wake-ups of viser's event loop coalesced (below).
"""

from __future__ import annotations

import asyncio
import threading
from typing import Any

import numpy as np
from viser import _messages as viser_messages


def run_javascript(client: Any, source: str) -> None:
    """Run ``source`` in one client's page (the client runs it with ``new Function(source)()``),
    on the wire before any later scene message."""
    client._websock_connection.queue_message(  # noqa: SLF001
        viser_messages.RunJavascriptMessage(source=source)
    )
    client.flush()


def message_backlog(client: Any) -> bool:
    """Whether messages queued for ``client`` (a ``viser.ClientHandle``) still wait to be sent
    (its link, or the server's sender, is behind). False for a viser without that buffer."""
    try:
        buf = client._websock_connection.get_message_buffer()  # noqa: SLF001
        return len(buf.message_from_id) > 0
    except AttributeError:
        return False


def gui_uuid(handle: Any) -> str:
    """The id viser names a GUI element by on the wire (a page "presses" a hidden button
    by sending a ``GuiUpdateMessage`` with it: :mod:`tissue_app.viewer.page_beat`)."""
    return str(handle._impl.uuid)  # noqa: SLF001


def _live(handle: Any, what: str):
    """The handle's state; RuntimeError for a removed handle (viser's setters refuse it too:
    an update to a removed node would re-create it on the client)."""
    impl = handle._impl  # noqa: SLF001
    if impl.removed:
        raise RuntimeError(f"cannot {what} on a removed {type(handle).__name__}")
    return impl


def put_prop(handle: Any, prop: str, value: np.ndarray | float) -> None:
    """``handle.<prop> = value``: an array property (a point cloud's or an arrow set's
    ``points``) already of the property's dtype and owned by the caller's frame, queued as is
    and never written again (the handle keeps a copy, which viser's own setter may later
    update in place), or a float one (an arrow's ``head_length``)."""
    impl = _live(handle, f"set {prop!r}")
    setattr(impl.props, prop, value.copy() if isinstance(value, np.ndarray) else value)
    impl.api._queue_scene_message(  # noqa: SLF001
        viser_messages.SceneNodeUpdateMessage(impl.name, {prop: value}))


def put_position(handle: Any, position: tuple[float, float, float]) -> None:
    """``handle.position = position`` (three Python floats), sent even when unchanged."""
    impl = _live(handle, "move")
    impl.position[:] = position
    impl.api._queue_scene_message(  # noqa: SLF001
        viser_messages.SetPositionMessage(impl.name, position))


def put_gui_prop(handle: Any, prop: str, value: Any) -> None:
    """``handle.<prop> = value`` for a GUI element's plain property (a chart's ``data``: a
    tuple of float64 arrays the caller owns and never writes again), queued to the clients
    the element's GUI belongs to as viser's setter queues it, without the setter's cast of
    each array (its typing-hint comparisons: 2-3 % of a worker's GIL samples in a py-spy
    profile at 30 tabs, for the charts' 5 updates a second)."""
    impl = _live(handle, f"set {prop!r}")
    setattr(impl.props, prop, value)
    impl.gui_api._websock_interface.queue_message(  # noqa: SLF001
        viser_messages.GuiUpdateMessage(impl.uuid, {prop: value}))


class _LoopOnlyEvent(asyncio.Event):
    """A message buffer's wake-up event whose ``set()`` acts only in the buffer's own event
    loop. viser 1.1.1's ``AsyncMessageBuffer.push`` calls ``message_event.set()`` in the
    pushing thread (a session's simulation thread) as well as through
    ``call_soon_threadsafe``; ``asyncio.Event`` is not thread-safe, and that direct call
    walks the waiters while the loop adds one ("RuntimeError: deque mutated during
    iteration" in a frame's publish, the frame lost). Every push is followed by the
    thread-safe call (at once, or at the end of its ``atomic()`` block), so the direct one
    can be left out: it has no other reader."""

    _owner: asyncio.AbstractEventLoop | None = None

    def set(self) -> None:
        try:
            running = asyncio.get_running_loop()
        except RuntimeError:
            running = None
        if running is not None and running is self._owner:
            super().set()


class CoalescedWakeups:
    """Stands for viser's event loop in its message buffers: their wake-ups from other
    threads coalesced. A buffer wakes the loop with ``call_soon_threadsafe(event.set)`` after
    every push or ``atomic()`` block; asyncio then writes a byte to its self-pipe each time,
    a syscall that also lets the GIL go, per frame of every session (~5 % of a worker's
    busy samples at 30 tabs, py-spy). Here a wake-up asked for while an earlier one has not
    run yet joins it: one loop callback sets them all, in the order asked. The pending set
    holds each distinct (callback, args) once, so it is bounded by the buffers' events (two
    per client). Everything else (``create_task``...) is the loop's own."""

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop
        self._lock = threading.Lock()
        self._pending: dict[tuple, None] = {}
        self._scheduled = False
        self.asked = self.scheduled = 0  # wake-ups asked for and loop callbacks made

    def call_soon_threadsafe(self, callback, *args) -> None:
        with self._lock:
            self.asked += 1
            self._pending[(callback, args)] = None
            if self._scheduled:
                return
            self._scheduled = True
            self.scheduled += 1
        try:
            self._loop.call_soon_threadsafe(self._run)
        except RuntimeError:  # the loop closed: nothing will run them (viser tolerates it)
            with self._lock:
                self._pending.clear()
                self._scheduled = False
            raise

    def _run(self) -> None:
        with self._lock:
            pending, self._pending, self._scheduled = self._pending, {}, False
        for callback, args in pending:
            try:
                callback(*args)
            except Exception as exc:  # as asyncio's own handle would: reported, the rest run
                self._loop.call_exception_handler({"message": "wake-up callback failed",
                                                   "exception": exc})

    def __getattr__(self, name: str):
        return getattr(self._loop, name)


def _guard(buffer: Any, wakeups: CoalescedWakeups) -> None:
    event = buffer.message_event
    if type(event) is asyncio.Event:
        # the same object (its waiters kept), so a producer already waiting on it still wakes
        event.__class__ = _LoopOnlyEvent
        event._owner = wakeups._loop  # noqa: SLF001
    if buffer.event_loop is wakeups._loop:  # noqa: SLF001
        buffer.event_loop = wakeups


def guard_message_events(server: Any) -> CoalescedWakeups:
    """Make the broadcast buffer of ``server`` (a ``viser.ViserServer``) and the buffer of
    every client that connects to it safe against pushes from other threads
    (:class:`_LoopOnlyEvent`), their wake-ups of the server's event loop coalesced
    (:class:`CoalescedWakeups`, returned: one per server). A client's buffer is guarded in
    viser's own connect step, in its event loop, first of viser's connect hooks (before any
    thread can push to it)."""
    infra = server._websock_server  # noqa: SLF001
    broadcast = infra.get_message_buffer()
    wakeups = CoalescedWakeups(broadcast.event_loop)
    _guard(broadcast, wakeups)
    infra._client_connect_cb.insert(0, lambda conn: _guard(conn.get_message_buffer(), wakeups))  # noqa: SLF001
    return wakeups
