"""The per-frame setters that bypass viser's generic ones (tissue_app.viewer.pinned): what a
real client receives over a real socket is what viser's own setter sends (same message, same
values), only to the tab whose scene the handle is in, and the handle reads the new value."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
from timing import poll, until

from tissue_app.viewer.pinned import put_gui_prop, put_position, put_prop
from tissue_app.viewer.viser_server import create_server
from tissue_tools.load import free_port
from tissue_tools.viser_client import ViewerClient, decode_frame


class _Recording(ViewerClient):
    """A viewer client that keeps every scene message it decodes (name -> list of them)."""

    def __init__(self, url: str) -> None:
        super().__init__(url, decode=True)
        self.seen: list[tuple[dict, list]] = []

    def _inspect(self, raw: bytes) -> None:
        msgs, bufs = decode_frame(raw)
        self.seen.extend((m, bufs) for m in msgs)

    def updates(self, name: str, typ: str) -> list[tuple[dict, list]]:
        return [(m, b) for m, b in self.seen if m.get("type") == typ and m.get("name") == name]


def _array(msg: dict, bufs: list, prop: str) -> np.ndarray:
    ref = msg["updates"][prop]
    return np.frombuffer(bufs[int(ref["__binary_index"])], dtype=np.dtype(ref["dtype"]))


@pytest.fixture
def two_tabs():
    server = create_server("127.0.0.1", free_port())
    loop = asyncio.new_event_loop()
    tabs = [_Recording(f"http://127.0.0.1:{server.get_port()}/") for _ in range(2)]
    try:
        for tab in tabs:
            loop.run_until_complete(tab.connect())
        assert poll(lambda: len(server.get_clients()) == 2, 10.0)
        clients = sorted(server.get_clients().values(), key=lambda c: c.client_id)
        yield server, loop, tabs, clients
    finally:
        for tab in tabs:
            loop.run_until_complete(tab.close())
        loop.close()
        server.stop()


def _pump(loop, pred) -> None:
    """Let the clients read until ``pred()`` holds (a few seconds at most on a loaded machine)."""
    assert loop.run_until_complete(until(pred, 5.0))


def test_put_prop_and_put_position_send_what_the_setters_send_to_that_tab_only(two_tabs):
    server, loop, (mine, other), (client, _) = two_tabs
    cloud = client.scene.add_point_cloud("/t/lattice", np.zeros((5, 3), np.float32),
                                         colors=(0, 0, 0), point_size=0.0, precision="float32")
    frame = client.scene.add_frame("/t", show_axes=False)
    arrow = client.scene.add_arrows("/t/arrow", np.zeros((1, 2, 3), np.float32), colors=(1, 2, 3),
                                    shaft_radius=0.1, head_radius=0.2, head_length=0.5)
    rows_a = np.arange(15, dtype=np.float32).reshape(5, 3)
    rows_b = rows_a + 100.0
    cloud.points = rows_a  # viser's setter, for comparison
    frame.position = (1.0, 2.0, 3.0)
    client.flush()
    _pump(loop, lambda: mine.updates("/t", "SetPositionMessage"))
    put_prop(cloud, "points", rows_b)
    put_position(frame, (4.0, 5.0, 6.0))
    put_prop(arrow, "head_length", 0.25)
    client.flush()
    _pump(loop, lambda: mine.updates("/t/arrow", "SceneNodeUpdateMessage"))

    sets = mine.updates("/t/lattice", "SceneNodeUpdateMessage")
    assert len(sets) == 2, [m for m, _ in mine.seen if m.get("name") == "/t/lattice"]
    (by_setter, b1), (by_put, b2) = sets
    assert by_setter.keys() == by_put.keys()  # same fields, owner stamp included
    assert by_setter["owner"] == by_put["owner"] != ""  # a private scene's stamp
    assert np.array_equal(_array(by_setter, b1, "points"), rows_a.ravel())
    assert np.array_equal(_array(by_put, b2, "points"), rows_b.ravel())
    moves = mine.updates("/t", "SetPositionMessage")
    assert [tuple(m["position"]) for m, _ in moves] == [(1.0, 2.0, 3.0), (4.0, 5.0, 6.0)]
    assert moves[0][0].keys() == moves[1][0].keys()
    heads = mine.updates("/t/arrow", "SceneNodeUpdateMessage")
    assert [m["updates"] for m, _ in heads] == [{"head_length": 0.25}]

    # the handles read what was put, from a copy the caller's array is not
    assert np.array_equal(cloud.points, rows_b) and cloud.points is not rows_b
    assert tuple(frame.position) == (4.0, 5.0, 6.0) and arrow.head_length == 0.25
    # nothing of a tab's private scene reaches the other tab
    assert not [m for m, _ in other.seen if str(m.get("name", "")).startswith("/t")]


def test_put_gui_prop_sends_what_the_setter_sends_to_that_tab_only(two_tabs):
    import viser

    server, loop, (mine, other), (client, _) = two_tabs
    series = (viser.uplot.Series(label="t"), viser.uplot.Series(label="y"))
    chart = client.gui.add_uplot((np.zeros(1), np.zeros(1)), series, title="chart")
    a = (np.linspace(-1.0, 0.0, 4), np.arange(4.0))
    b = (np.linspace(-2.0, 0.0, 3), np.array([5.0, 6.0, 7.0]))

    def sets():
        return [(m, bufs) for m, bufs in mine.seen if m.get("type") == "GuiUpdateMessage"
                and "data" in m.get("updates", {})]

    chart.data = a  # viser's setter, for comparison
    client.flush()
    _pump(loop, lambda: len(sets()) == 1)  # sent apart: the buffer keeps one update a prop
    put_gui_prop(chart, "data", b)
    client.flush()
    _pump(loop, lambda: len(sets()) == 2)
    (by_setter, b1), (by_put, b2) = sets()
    assert by_setter.keys() == by_put.keys() and by_setter["uuid"] == by_put["uuid"]

    def arrays(msg, bufs):
        return [np.frombuffer(bufs[int(r["__binary_index"])], dtype=np.dtype(r["dtype"]))
                for r in msg["updates"]["data"]]

    for got, want in ((arrays(by_setter, b1), a), (arrays(by_put, b2), b)):
        assert len(got) == 2 and all(np.array_equal(g, w) for g, w in zip(got, want, strict=True))
    assert all(np.array_equal(x, y) for x, y in zip(chart.data, b, strict=True))
    assert not [m for m, _ in other.seen if m.get("type") == "GuiUpdateMessage"]
    chart.remove()
    with pytest.raises(RuntimeError, match="removed"):
        put_gui_prop(chart, "data", a)


def test_put_on_a_removed_handle_raises_and_sends_nothing(two_tabs):
    server, loop, (mine, _), (client, _) = two_tabs
    cloud = client.scene.add_point_cloud("/gone", np.zeros((2, 3), np.float32), colors=(0, 0, 0),
                                         point_size=0.0, precision="float32")
    frame = client.scene.add_frame("/gone_frame", show_axes=False)
    cloud.remove()
    frame.remove()
    marker = client.scene.add_frame("/after", show_axes=False)
    with pytest.raises(RuntimeError, match="removed"):
        put_prop(cloud, "points", np.ones((2, 3), np.float32))
    with pytest.raises(RuntimeError, match="removed"):
        put_position(frame, (1.0, 1.0, 1.0))
    put_position(marker, (2.0, 2.0, 2.0))  # queued after the refused ones
    client.flush()
    _pump(loop, lambda: mine.updates("/after", "SetPositionMessage"))
    assert not mine.updates("/gone", "SceneNodeUpdateMessage")
    assert not mine.updates("/gone_frame", "SetPositionMessage")


def test_a_push_from_another_thread_leaves_the_buffers_wake_up_to_its_loop():
    """viser's push sets the buffer's asyncio.Event from the pushing thread too; guarded, a
    foreign set() never touches the waiters (the thread-safe wake-up that follows does)."""
    import threading

    from tissue_app.viewer.pinned import CoalescedWakeups, _guard

    loop = asyncio.new_event_loop()
    thread = threading.Thread(target=loop.run_forever, daemon=True)
    thread.start()
    try:
        class Buffer:
            event_loop = loop
            message_event = asyncio.Event()

        buf = Buffer()
        _guard(buf, CoalescedWakeups(loop))
        assert isinstance(buf.event_loop, CoalescedWakeups)
        waiter = asyncio.run_coroutine_threadsafe(buf.message_event.wait(), loop)
        assert poll(lambda: len(buf.message_event._waiters) == 1, 5.0)
        buf.message_event.set()  # this (foreign) thread: left to the loop
        assert not buf.message_event.is_set() and not waiter.done()
        assert len(buf.message_event._waiters) == 1
        loop.call_soon_threadsafe(buf.message_event.set)  # what viser queues after a push
        assert waiter.result(5.0) is True
    finally:
        loop.call_soon_threadsafe(loop.stop)
        thread.join(5.0)
        loop.close()


def test_every_buffer_of_a_server_is_guarded_and_a_threads_messages_arrive(two_tabs):
    import threading

    from tissue_app.viewer.pinned import CoalescedWakeups, _LoopOnlyEvent

    server, loop, (mine, _), (client, _) = two_tabs
    for buf in (server._websock_server.get_message_buffer(),
                client._websock_connection.get_message_buffer()):
        assert type(buf.message_event) is _LoopOnlyEvent
        assert isinstance(buf.event_loop, CoalescedWakeups)
    frame = client.scene.add_frame("/pushed", show_axes=False)

    def push():
        for i in range(200):  # a simulation thread's frames, as fast as it can
            put_position(frame, (float(i), 0.0, 0.0))

    t = threading.Thread(target=push)
    t.start()
    while t.is_alive():
        loop.run_until_complete(asyncio.sleep(0.01))
    t.join()
    _pump(loop, lambda: any(m["position"][0] == 199.0
                            for m, _ in mine.updates("/pushed", "SetPositionMessage")))


def test_wake_ups_asked_for_while_one_is_pending_join_it_and_all_run_in_order():
    """A burst of wake-ups from a thread while the loop is busy: one loop callback runs them
    all (each distinct one once, in the order first asked), then a new one schedules again."""
    import threading

    from tissue_app.viewer.pinned import CoalescedWakeups

    loop = asyncio.new_event_loop()
    thread = threading.Thread(target=loop.run_forever, daemon=True)
    thread.start()
    try:
        wake = CoalescedWakeups(loop)
        busy, ran = threading.Event(), []
        loop.call_soon_threadsafe(busy.wait, 10.0)  # the loop is busy until released
        for i in range(50):
            wake.call_soon_threadsafe(ran.append, i % 5)
        assert (wake.asked, wake.scheduled) == (50, 1)
        busy.set()
        assert poll(lambda: len(ran) == 5, 5.0)
        assert ran == [0, 1, 2, 3, 4]
        wake.call_soon_threadsafe(ran.append, 9)
        assert poll(lambda: ran[-1:] == [9], 5.0) and wake.scheduled == 2
        task = asyncio.run_coroutine_threadsafe(asyncio.sleep(0, "through"), loop)
        assert task.result(5.0) == "through"  # what is not a wake-up is the loop's own
        assert wake.create_task.__self__ is loop
    finally:
        loop.call_soon_threadsafe(loop.stop)
        thread.join(5.0)
        loop.close()
    with pytest.raises(RuntimeError):  # a closed loop: as asyncio says, and nothing kept
        wake.call_soon_threadsafe(ran.append, 1)
    assert wake._pending == {} and not wake._scheduled
