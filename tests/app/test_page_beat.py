"""The beat played in the page (app/viewer/page_beat.py): a tab whose tissue is at rest is sent
one lattice that hands the beat over and then nothing, until a drag or a pause takes it back; a
client that never registered the beat is streamed every frame. A real viser server and view,
one stand-in client that records what it is sent, the frames driven by hand. The page's own
evaluation of the beat: tests/browser/test_page_beat.py."""

from __future__ import annotations

import base64
import time

import numpy as np
import pytest
from views import heart_view

from tissue.simulation import build_simulation
from tissue_app.viewer import page_beat
from tissue_app.viewer.page_beat import BEAT_MAX_BYTES, PageBeat, beat_config, parse_call
from tissue_app.viewer.panel import PLOT_PERIOD_S
from tissue_app.viewer.surface_stream import lattice_name


class _Camera:
    image_width = image_height = 0
    position = (0.0, 0.0, 150.0)

    def on_update(self, _cb) -> None:
        return None


class _Connection:
    def __init__(self, sent: list) -> None:
        self.sent = sent

    def queue_message(self, message) -> None:
        self.sent.append(message)


class _Client:
    """What the viewer needs of a tab: its id, camera, and a connection that records the JS."""

    def __init__(self, client_id: int = 7) -> None:
        self.client_id = client_id
        self.camera = _Camera()
        self.sent: list = []
        self._websock_connection = _Connection(self.sent)

    def flush(self) -> None:
        return None

    def calls(self, fn: str) -> list[dict]:
        return [c for m in self.sent if (c := parse_call(m.source, fn)) is not None]


class _Target:
    """The viser server as a target with one stand-in tab (``gone`` hides it)."""

    def __init__(self, server, client) -> None:
        self._server, self.client = server, client
        self.scene, self.gui = server.scene, server.gui
        self.initial_camera = server.initial_camera
        self.gone = False

    def __getattr__(self, name):
        return getattr(self._server, name)

    def get_clients(self):
        return {} if self.gone else {self.client.client_id: self.client}


@pytest.fixture
def view():
    with heart_view(lambda server: _Target(server, _Client())) as out:
        yield out


def _lattice_rows(server) -> np.ndarray:
    """The lattice point cloud's rows as the tab holds them now."""
    handle = server.scene._handle_from_node_name[lattice_name("/tissue/surface")]  # noqa: SLF001
    return np.asarray(handle.points)


def _ack(v, client) -> None:
    beat = client.calls("beat")[-1]
    v.viewer.beat.acknowledged(client.client_id, beat["ack"])


def test_a_page_that_has_the_beat_is_sent_nothing_while_the_tissue_is_at_rest(view):
    v, target, sim = view
    client = target.client
    v.on_frame(sim.advance(1 / 30))  # the program and the beat go out with the first frame
    assert client.calls("beat") and not client.calls("play")
    assert v.wants_frame()  # not acknowledged yet: every frame is streamed
    _ack(v, client)
    sent = v.viewer.n_updates
    info = sim.advance(1 / 30)
    v.on_frame(info)
    assert v.viewer.n_updates == sent + 1  # the lattice that hands the beat over
    rows = _lattice_rows(target._server)
    play = client.calls("play")[-1]
    assert rows[-1, 1] == play["id"] > 0 and v.viewer.beat.play_id == play["id"]
    assert play["t"] == pytest.approx(info.time, abs=0.01) and play["speed"] == sim.speed
    assert play["offset"] is None  # at rest without loads: the particles are the rest lattice
    assert not v.wants_frame()  # the loop may leave this tab's frames out
    for _ in range(5):
        v.on_frame(sim.advance(1 / 30))
    assert v.viewer.n_updates == sent + 1  # nothing more was streamed
    time.sleep(PLOT_PERIOD_S)  # the status line is written a few times a second
    v.on_frame(sim.advance(1 / 30))
    assert "this page plays the beat" in v.gui.status.content

    # a drag takes the beat back: the next lattice says play 0, and frames stream again
    sim.begin_drag("t", sim.model.rest[120], target=sim.model.rest[120] + [0.0, 0.0, 2.0])
    v.on_frame(sim.advance(1 / 30))
    assert v.viewer.beat.play_id == 0 and v.wants_frame()
    assert v.viewer.n_updates == sent + 2 and _lattice_rows(target._server)[-1, 1] == 0
    v.on_frame(sim.advance(1 / 30))
    assert v.viewer.n_updates == sent + 3


def test_a_client_without_the_beat_is_streamed_every_frame(view):
    v, target, sim = view
    sent = v.viewer.n_updates
    for _ in range(4):
        v.on_frame(sim.advance(1 / 30))
    assert v.viewer.n_updates == sent + 4 and not target.client.calls("play")
    assert _lattice_rows(target._server)[-1, 1] == 0 and v.wants_frame()
    # an acknowledgement of another (older, forged) button counts for nothing
    v.viewer.beat.acknowledged(target.client.client_id, "not-the-button")
    v.on_frame(sim.advance(1 / 30))
    assert v.viewer.n_updates == sent + 5


def test_pause_an_overlay_or_a_tab_that_left_takes_the_beat_back(view):
    v, target, sim = view
    v.on_frame(sim.advance(1 / 30))
    _ack(v, target.client)
    v.on_frame(sim.advance(1 / 30))
    assert v.viewer.beat.play_id
    v.gui.overlays["lattice"] = True  # the lattice lines move with the beat: streamed
    v.on_frame(sim.advance(1 / 30))
    assert v.viewer.beat.play_id == 0
    v.gui.overlays["lattice"] = False
    v.on_frame(sim.advance(1 / 30))
    first = v.viewer.beat.play_id
    assert first
    sim.set_playback(playing=False)  # paused: the frame stands still, the server's frame shows
    v.on_frame(sim.advance(1 / 30))
    assert v.viewer.beat.play_id == 0 and _lattice_rows(target._server)[-1, 1] == 0
    sim.set_playback(playing=True)
    v.on_frame(sim.advance(1 / 30))
    assert v.viewer.beat.play_id > first  # a new play, from where the server's clock is
    target.gone = True  # every client must have the beat: none is not "all"
    v.on_frame(sim.advance(1 / 30))
    assert v.viewer.beat.play_id == 0


def test_a_deformed_tissue_with_physics_off_plays_with_its_offset(view):
    v, target, sim = view
    p = sim.model.rest[120].copy()
    sim.begin_drag("t", p, target=p + [0.0, 0.0, 3.0])
    for _ in range(20):
        sim.advance(1 / 30)
    sim.end_drag("t")
    sim.update_params({"physics": {"enabled": False}})  # the dent stays, carried with the beat
    info = sim.advance(1 / 30)
    assert not info.physics_active
    v.on_frame(info)
    _ack(v, target.client)
    info = sim.advance(1 / 30)
    v.on_frame(info)
    play = target.client.calls("play")[-1]
    assert play["offset"] is not None
    off = np.frombuffer(base64.b64decode(play["offset"]), "<f4").reshape(-1, 3)
    np.testing.assert_allclose(off, info.positions - info.rest_positions, atol=1e-5)
    assert np.abs(off).max() > 0.1  # the dent, in mm
    info = sim.advance(1 / 30)
    assert v.viewer.beat.holds(info.time, sim.speed, info.positions - info.rest_positions)


def test_the_pages_clock_is_anchored_again_when_it_drifts(view):
    v, target, sim = view
    v.on_frame(sim.advance(1 / 30))
    _ack(v, target.client)
    v.on_frame(sim.advance(1 / 30))
    beat = v.viewer.beat
    plays = len(target.client.calls("play"))
    zero = np.zeros((sim.model.n, 3))
    now = beat._play.time_now(time.perf_counter())  # noqa: SLF001 - where the page is
    assert beat.holds(now, sim.speed, zero)
    assert len(target.client.calls("play")) == plays  # in step: nothing sent
    assert beat.holds(now + 0.5 * page_beat.DRIFT_S, sim.speed, zero)
    assert len(target.client.calls("play")) == plays  # within the tolerance
    assert beat.holds(now + 3 * page_beat.DRIFT_S, sim.speed, zero)  # the server is ahead
    again = target.client.calls("play")[-1]
    assert len(target.client.calls("play")) == plays + 1 and again["id"] == beat.play_id
    assert again["t"] == pytest.approx(now + 3 * page_beat.DRIFT_S, abs=0.01)
    assert not beat.holds(now, 2.0, zero)  # a new speed is a new play


def test_the_beat_config_is_the_playback_and_has_a_bound():
    sim = build_simulation("heart")
    pb = sim.player
    op = pb.operator
    cfg = beat_config(pb.frames, pb.fps, sim.shape, (op.Lu, op.Lv), 3)
    frames = np.frombuffer(base64.b64decode(cfg["frames"]), "<f4").reshape(pb.frames.shape)
    np.testing.assert_allclose(frames, pb.frames, rtol=1e-6)
    Lu = np.frombuffer(base64.b64decode(cfg["Lu"]), "<f8").reshape(cfg["P"], cfg["m"])
    Lv = np.frombuffer(base64.b64decode(cfg["Lv"]), "<f8").reshape(cfg["Q"], cfg["n"])
    t = 7.3
    k, a = divmod(t * pb.fps, 1.0)
    k = int(k) % len(pb.frames)
    D = (1 - a) * pb.frames[k] + a * pb.frames[(k + 1) % len(pb.frames)]
    X = np.einsum("pi,ijc,qj->pqc", Lu, D, Lv)  # the page's Lu D(t) Lv^T
    np.testing.assert_allclose(X, pb.seek(t), atol=1e-9)
    over = np.zeros((BEAT_MAX_BYTES // (16 * 16 * 3 * 4) + 1, 16, 16, 3))
    assert beat_config(over, 40.0, (16, 16), None, 1) is None


def test_a_page_beat_sends_the_play_to_a_late_joiner_from_the_clock_now():
    sent: list[tuple[int, str]] = []

    class Gui:
        def add_button(self, *_a, **_k):
            class B:
                _impl = type("I", (), {"uuid": "u1"})()

                def on_click(self, fn):
                    return fn

                def remove(self):
                    return None
            return B()

    clients = {1: _Client(1)}
    target = type("T", (), {"gui": Gui(), "get_clients": lambda self: dict(clients)})()
    beat = PageBeat(target, "/m", lambda c, src: sent.append((c.client_id, src)), lambda: None)
    beat.set_beat({"key": 1})
    beat.acknowledged(1, "u1")
    assert beat.ready()
    beat.start(2.0, 1.0, 20.0, np.zeros((4, 3)))
    time.sleep(0.2)
    beat.connected(_Client(2))
    late = parse_call(sent[-1][1], "play")
    assert sent[-1][0] == 2 and late["t"] == pytest.approx(2.2, abs=0.1)
    clients[2] = _Client(2)
    assert not beat.ready()  # the late joiner has not registered the beat yet
