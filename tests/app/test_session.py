"""The simulation thread: commands run in it, latest wins, failures do not stop it."""

import dataclasses
import threading
import time

import numpy as np
import pytest
from timing import poll

from tissue.simulation import build_simulation
from tissue_app.runtime.loop import SimulationLoop, SimulationStopped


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


def test_a_command_the_stopped_loop_will_never_run_fails_at_once():
    """A caller waiting on a loop that stops (a session ended, the server stopping) is told at
    once rather than waiting out its timeout: a server's stop waits for such callers."""
    session = SimulationLoop(build_simulation("heart"), fps=60)
    session.start()
    gate, busy = threading.Event(), threading.Event()

    def hold(_sim):
        busy.set()
        gate.wait(10)

    first = session.submit(hold)
    assert busy.wait(10)  # the thread is inside a command: the next one queues
    queued = session.submit(lambda sim: sim.params())
    t0 = time.perf_counter()
    session.stop(timeout=0.2)  # the thread is still busy when stop returns
    try:
        with pytest.raises(SimulationStopped, match="stopped"):
            queued.result(timeout=2)
        with pytest.raises(SimulationStopped):
            session.call(lambda sim: sim.params(), timeout=2)
        assert time.perf_counter() - t0 < 2.0
    finally:
        gate.set()
    first.result(timeout=10)  # the command running when stop came still ends normally
    assert poll(lambda: not session.running, 10)
    session.start()  # a session released while it was being built is never started
    assert not session.running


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


class _Slow(_Beat):
    """A stand-in simulation at one frame a second."""

    frame_rate = 1.0


def test_a_post_without_wake_runs_with_the_next_frame_and_one_with_wake_at_once():
    sim = _Slow()
    loop = SimulationLoop(sim, fps=60)
    loop.start()
    try:
        ran: dict[str, tuple[float, int]] = {}
        for name, wake in (("later", False), ("now", True)):
            n = len(sim.dts)
            assert poll(lambda n=n: len(sim.dts) > n, 5, every=0.002)  # just after a frame
            t_post, frames = time.perf_counter(), len(sim.dts)
            loop.post(lambda s, name=name: ran.setdefault(
                name, (time.perf_counter(), len(sim.dts))), key=name, wake=wake)
            assert poll(lambda name=name: name in ran, 5)
            t_ran, frames_then = ran[name]
            if wake:  # woken: it ran in the second between two frames
                assert frames_then == frames and t_ran - t_post < 0.5, (t_ran - t_post, frames)
            else:  # with the next frame's commands, just before its advance, ~1 s on
                assert poll(lambda frames=frames: len(sim.dts) > frames, 5)
                t_frame = sim.dts[frames][0]
                assert t_ran - t_post > 0.5 and 0 <= t_frame - t_ran < 0.25, \
                    (t_ran - t_post, t_frame - t_ran)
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


def test_loop_stats_are_numpys_quantiles_of_the_frame_times():
    """The frame-time median / p95 / max the GUI and the API show equal numpy's over the
    loop's window (they are computed without numpy, one sort, for every status update)."""
    loop = SimulationLoop(build_simulation("heart"), fps=60)
    assert loop.stats()["frame_ms_median"] == 0.0  # no frame yet
    rng = np.random.default_rng(3)
    for n in (1, 2, 7, 240):
        times = rng.exponential(2.0, n).tolist()
        loop._frame_times.clear()  # noqa: SLF001 - the loop's own window, filled by hand
        loop._frame_times.extend(times)  # noqa: SLF001
        st = loop.stats()
        assert abs(st["frame_ms_median"] - np.median(times)) <= 1e-12 * max(times)
        assert abs(st["frame_ms_p95"] - np.percentile(times, 95)) <= 1e-12 * max(times)
        assert st["frame_ms_max"] == max(times)


def test_a_tissue_at_rest_no_viewer_would_show_computes_no_frame_but_keeps_its_clock():
    """Every frame gate says "not now" (its tab is still sending the last frame) and the
    heart only beats: the loop leaves the frames out, but computes one at least every
    ``SKIP_MAX_S`` and each advances the clock by the ticks it skipped (the beat keeps its
    pace). A gate that says yes, or a drag, gets every frame."""
    from tissue_app.runtime.loop import SKIP_MAX_S

    sim = build_simulation("heart")
    loop = SimulationLoop(sim, fps=60)
    frames: list = []
    loop.add_listener(frames.append)
    want = {"now": False}
    loop.add_frame_gate(lambda: want["now"])
    loop.start()
    try:
        period = 1.0 / sim.frame_rate
        t0, wall0 = loop.latest().time, time.perf_counter()
        time.sleep(3.5 * SKIP_MAX_S)
        t1, wall1 = loop.latest().time, time.perf_counter()
        skipped = loop.skipped_frames
        gaps = np.diff([f.time for f in frames])
        assert skipped > 0 and len(frames) <= 3.5 + 3, (skipped, len(frames))
        # each frame computed is at most SKIP_MAX_S (plus the tick it is due at) after the last
        assert gaps.max() <= SKIP_MAX_S + 2 * period + 1e-9, gaps.max()
        # the clock kept the beat's pace: the playback time moved with the wall time
        assert t1 - t0 >= 0.7 * (wall1 - wall0) - SKIP_MAX_S, (t1 - t0, wall1 - wall0)
        want["now"] = True
        n = len(frames)
        assert poll(lambda: len(frames) > n, timeout=2.0)  # a tick that read "no" has passed
        n, skipped = len(frames), loop.skipped_frames
        assert poll(lambda: len(frames) - n >= 10, timeout=2.0), "a gate that says yes gets frames"
        assert loop.skipped_frames == skipped
        want["now"] = False
        hit = sim.state.x[100].copy()
        loop.post(lambda s: s.begin_drag("d", hit, target=hit + 0.5))
        assert poll(lambda: loop.latest().physics_active, timeout=5.0)
        skipped, n = loop.skipped_frames, len(frames)
        assert poll(lambda: len(frames) - n >= 10, timeout=2.0)
        assert loop.skipped_frames == skipped, "a simulating tissue skips no frame"
    finally:
        loop.stop()


def test_a_command_between_ticks_makes_the_next_frame_but_a_read_does_not():
    """A tissue at rest whose tabs play the beat themselves (every gate says "not now")
    computes ~1 frame a second; a parameter change posted between two ticks is shown at the
    next tick, not up to ``SKIP_MAX_S`` later; a REST read (``reads=True``) buys no frame."""
    from tissue_app.runtime.loop import SKIP_MAX_S

    sim = build_simulation("heart")
    loop = SimulationLoop(sim, fps=60)
    frames: list = []
    loop.add_listener(frames.append)
    loop.add_frame_gate(lambda: False)
    loop.start()
    try:
        period = 1.0 / sim.frame_rate
        assert poll(lambda: loop.skipped_frames > 3, timeout=5.0)  # leaving frames out now
        for _ in range(5):
            n, t0 = len(frames), time.perf_counter()
            loop.call(lambda s: s.params(), reads=True)
            time.sleep(4 * period)
            if len(frames) == n:  # no frame due to the clock came in between: none bought
                break
        else:
            raise AssertionError("a read was followed by a frame five times out of five")
        n = len(frames)
        assert poll(lambda: len(frames) > n, timeout=3 * SKIP_MAX_S, every=0.005)
        # just after a frame computed: the next one the clock forces is ~SKIP_MAX_S away
        n, t0 = len(frames), time.perf_counter()
        loop.call(lambda s: s.update_params({"physics": {"global_damping": 3.0}}))
        assert poll(lambda: len(frames) > n, timeout=3 * SKIP_MAX_S, every=0.005)
        waited = time.perf_counter() - t0
        assert frames[-1].params_version == sim.params_version
        assert waited < 0.5 * SKIP_MAX_S, waited  # the next tick's frame, not the 1 s one
    finally:
        loop.stop()
