"""The simulation thread: commands run in it, latest wins, failures do not stop it."""

import dataclasses
import threading
import time

import numpy as np
from timing import poll

from tissue.simulation import build_simulation
from tissue_app.runtime.loop import SimulationLoop


def test_commands_run_in_the_simulation_thread_and_frames_publish():
    session = SimulationLoop(build_simulation("heart"), fps=60)
    session.start()
    try:
        names = []
        session.post(lambda sim: names.append(threading.current_thread().name))
        assert poll(lambda: names)
        assert names == ["sim-loop"]
        seq = session.latest().seq
        assert poll(lambda: session.latest().seq > seq + 5)
        assert session.call(lambda sim: 41 + 1) == 42
    finally:
        session.stop()
    assert not session.running


def test_keyed_posts_keep_only_the_latest():
    session = SimulationLoop(build_simulation("heart"), fps=60)  # not started: drain by hand
    seen = []
    for i in range(5):
        session.post(lambda sim, i=i: seen.append(i), key="drag")
    session._drain()
    assert seen == [4]


def test_a_failing_frame_restores_and_the_loop_keeps_running():
    sim = build_simulation("heart")
    session = SimulationLoop(sim, fps=60)
    calls = {"n": 0}
    real = sim.advance

    def flaky(dt):
        calls["n"] += 1
        if calls["n"] == 3:
            sim.state.x[:] = np.nan
            raise RuntimeError("injected")
        return real(dt)

    sim.advance = flaky
    session.start()
    try:
        assert poll(lambda: calls["n"] > 10)
        info = session.latest()
        assert np.isfinite(info.vertices).all()
        # read the state in the simulation thread (never mid-frame)
        finite, message, dev = session.call(lambda s: (
            bool(np.isfinite(s.state.x).all()), s.message,
            float(np.abs(s.state.x - s.model.rest).max())))
        assert finite and "injected" in message
        assert dev < 1e-6  # restored at rest
    finally:
        session.stop()


def test_call_propagates_errors():
    session = SimulationLoop(build_simulation("heart"), fps=60)
    session.start()
    try:
        try:
            session.call(lambda sim: sim.set_load(10_000, [0, 0, 1]))
        except Exception as exc:  # noqa: BLE001
            assert "out of range" in str(exc)
        else:
            raise AssertionError("expected an error")
        assert session.running
    finally:
        session.stop()


@dataclasses.dataclass(frozen=True)
class _Frame:
    seq: int = 0
    frame_ms: float = 0.0


class _Beat:
    """A stand-in simulation: frame_rate 30 while nothing is dragged, 60 with a drag."""

    def __init__(self):
        self.dragging = False
        self.dts: list[tuple[float, float]] = []  # (wall time, dt) of each frame

    @property
    def frame_rate(self):
        return 60.0 if self.dragging else 30.0

    def advance(self, dt):
        self.dts.append((time.perf_counter(), dt))
        return _Frame()

    def frame_info(self):
        return self.advance(0.0)


def test_a_tissue_that_only_beats_gets_the_watch_rate_and_a_drag_the_full_rate():
    sim = _Beat()
    loop = SimulationLoop(sim, fps=60)
    loop.start()
    try:
        time.sleep(1.0)
        beat = [dt for _t, dt in sim.dts[1:]]
        # never faster than the watch rate while only beating (a loaded machine: slower)
        assert len(beat) <= 33 and all(dt == 1 / 30 for dt in beat), (len(beat), beat[:5])
        t_drag = time.perf_counter()
        loop.post(lambda s: setattr(s, "dragging", True))
        time.sleep(1.0)
        after = [(t, dt) for t, dt in sim.dts if t >= t_drag]
        # the frame after the drag's command is brought forward to a full-rate period (the
        # one running as the command came may still be a watch frame)
        assert 1 / 60 in (after[0][1], after[1][1]), after[:2]
        assert len(after) > 1.4 * len(beat) and after[2][1] == 1 / 60, (len(after), len(beat))
    finally:
        loop.stop()


def test_the_simulation_asks_the_full_rate_only_while_it_simulates():
    sim = build_simulation("heart")
    assert sim.scene.playback.watch_fps == 30.0
    sim.advance(1 / 30)
    assert not sim.physics_active and sim.frame_rate == 30.0
    sim.begin_drag("d", sim.state.x[100].copy(), target=sim.state.x[100] + 0.5)
    assert sim.frame_rate == 60.0
    sim.update_params({"playback": {"watch_fps": 0.0}})
    sim.end_drag("d")
    assert sim.frame_rate == 60.0, "0: the full rate always"


def test_a_frame_rate_out_of_bounds_neither_stalls_nor_kills_the_loop():
    for rate, period in ((1e-300, 1.0), (0.0, 1 / 60), (float("nan"), 1 / 60), (1e9, 1 / 240)):
        sim = type("Odd", (_Beat,), {"frame_rate": property(lambda self, r=rate: r)})()
        assert SimulationLoop(sim, fps=60)._period() == period, rate


def test_a_watch_rate_below_one_frame_per_second_is_refused():
    import pytest

    from tissue.errors import SceneError

    sim = build_simulation("heart")
    with pytest.raises(SceneError, match="watch_fps"):
        sim.update_params({"playback": {"watch_fps": 1e-300}})
    assert sim.scene.playback.watch_fps == 30.0
    sim.update_params({"playback": {"watch_fps": 0.0}})
    assert sim.frame_rate == 60.0
