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
  threads (below).
"""

from __future__ import annotations

import asyncio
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


def _guard(buffer: Any) -> None:
    event = buffer.message_event
    if type(event) is asyncio.Event:
        # the same object (its waiters kept), so a producer already waiting on it still wakes
        event.__class__ = _LoopOnlyEvent
        event._owner = buffer.event_loop  # noqa: SLF001


def guard_message_events(server: Any) -> None:
    """Make the broadcast buffer of ``server`` (a ``viser.ViserServer``) and the buffer of
    every client that connects to it safe against pushes from other threads
    (:class:`_LoopOnlyEvent`). A client's buffer is guarded in viser's own connect step, in
    its event loop, first of viser's connect hooks (before any thread can push to it)."""
    infra = server._websock_server  # noqa: SLF001
    _guard(infra.get_message_buffer())
    infra._client_connect_cb.insert(0, lambda conn: _guard(conn.get_message_buffer()))  # noqa: SLF001
