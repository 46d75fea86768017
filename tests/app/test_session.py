"""The simulation thread: commands run in it, latest wins, failures do not stop it."""

import threading
import time

import numpy as np

from tissue.simulation import build_simulation
from tissue_app.runtime.loop import SimulationLoop


def _wait(pred, timeout=5.0):
    t0 = time.time()
    while time.time() - t0 < timeout:
        if pred():
            return True
        time.sleep(0.01)
    return False


def test_commands_run_in_the_simulation_thread_and_frames_publish():
    session = SimulationLoop(build_simulation("heart"), fps=60)
    session.start()
    try:
        names = []
        session.post(lambda sim: names.append(threading.current_thread().name))
        assert _wait(lambda: names)
        assert names == ["sim-loop"]
        seq = session.latest().seq
        assert _wait(lambda: session.latest().seq > seq + 5)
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
        assert _wait(lambda: calls["n"] > 10)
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
