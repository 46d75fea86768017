"""``tissue bench`` part ``params``: what a parameter change costs the running simulation.

Two measurements on a :class:`tissue_app.session.SimulationSession` stepping the built-in heart
scene at 60 frames/s in its own thread, with a drag held on the lattice centre (so the physics
runs every frame, as while a user pulls the tissue):

``patch`` rows: the time from posting a structural-stiffness change (a command that calls
``Simulation.update_params`` in the simulation thread, as ``PATCH /api/params`` and the GUI
do) to the first frame published after it, median and max over ``rounds`` changes (ms). It
includes the wait for the next frame tick (up to one 16.7 ms period). ``variant``:
``field`` patches ``{"physics": {"structural": {"k": v}}}`` (the REST API's partial patch);
``full`` patches the whole of ``sim.params()`` with that one value changed (what the GUI
sent per slider tick before parameter changes became typed diffs). ``accuracy``: ``manual``
(the step as set) or ``balanced`` (the automatic step choice; ``pilot_reruns`` counts the
changes after which the step went back to the provisional setting, i.e. the 0.3-5 s pilot
ran again).

``slider`` rows: the frame time (ms, ``SimulationSession.stats`` style: command time plus
the frame, median and 95th percentile) and the achieved frame rate while k changes 30 times
per second for ``seconds`` seconds (a slider drag through the GUI's keyed post: latest
wins), beside the same window without changes (``variant`` ``none``).

Runs on older trees too (only ``Simulation.update_params`` / ``params`` and the session's
``post``), so ``python -m tissue_tools.bench.params`` measures a checkout's "before".
"""

from __future__ import annotations

import copy
import json
import os
import sys
import threading
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

__all__ = ["PARAMS_SIZES", "bench_params"]

#: physics lattice sides measured (16: the heart's own)
PARAMS_SIZES = (16, 64)
#: slider ticks per second of the drag measurement
SLIDER_HZ = 30.0


def _session(N: int, accuracy: str):
    from tissue.scene import resolve_scene
    from tissue.simulation import Simulation
    from tissue_app.session import SimulationSession

    scene = resolve_scene("heart").model_copy(deep=True)
    scene.physics.lattice = (N, N)
    scene.physics.accuracy = accuracy
    scene.playback.playing = False
    sim = Simulation(scene)
    sim.wait_for_step_choice(120.0)
    centre = sim.model.rest[sim.model.n // 2 + N // 2]
    sim.begin_drag("bench", centre)
    sim.move_drag("bench", centre + np.array([0.0, 0.0, 1.0]))
    session = SimulationSession(sim, fps=60.0, name="bench-params")
    frames: list[tuple[float, float]] = []  # (publish time, frame_ms)
    lock = threading.Lock()

    def listener(info) -> None:
        with lock:
            frames.append((time.perf_counter(), float(info.frame_ms)))

    session.add_listener(listener)
    session.start()
    return session, frames, lock


def _patch(variant: str, k: float, sim) -> dict:
    if variant == "field":
        return {"physics": {"structural": {"k": k}}}
    full = copy.deepcopy(sim.params())
    full.pop("step", None)
    full["physics"]["structural"]["k"] = k
    return full


def _wait_settled(session, seconds: float) -> None:
    """Let the kernel's thread choice and (balanced) the step choice settle."""
    t_end = time.perf_counter() + seconds
    while time.perf_counter() < t_end:
        src = session.call(lambda s: s.step_setting.source)
        if src != "provisional":
            break
        time.sleep(0.05)
    time.sleep(max(0.0, t_end - time.perf_counter()) if seconds < 1.5 else 1.0)


def _patch_rows(N, accuracy, variant, rounds, log) -> dict:
    session, frames, lock = _session(N, accuracy)
    try:
        _wait_settled(session, 1.5)
        times, reruns = [], 0
        for r in range(rounds):
            k = 40.0 + (r % 2) * 5.0 + 1.0
            applied = {}
            done = threading.Event()

            def cmd(sim, k=k, applied=applied, done=done):
                sim.update_params(_patch(variant, k, sim))
                applied["t"] = time.perf_counter()
                applied["source"] = sim.step_setting.source
                done.set()

            t0 = time.perf_counter()
            session.post(cmd)
            done.wait(60.0)
            t_first = None
            deadline = time.perf_counter() + 60.0
            while t_first is None and time.perf_counter() < deadline:
                with lock:
                    later = [t for t, _ in frames if t > applied.get("t", float("inf"))]
                if later:
                    t_first = later[0]
                else:
                    time.sleep(0.001)
            times.append(((t_first or float("nan")) - t0) * 1e3)
            reruns += applied.get("source") == "provisional"
            # the next change after the loop has settled (the pilot, if one started, finished)
            _wait_settled(session, 0.3)
        row = {"n": N, "accuracy": accuracy, "variant": variant, "rounds": rounds,
               "median_ms": float(np.median(times)), "max_ms": float(np.max(times)),
               "pilot_reruns": int(reruns)}
        log(f"params patch N={N} {accuracy} {variant}: {row['median_ms']:.1f} ms median, "
            f"{row['max_ms']:.1f} max to the first frame; pilot reruns {reruns}/{rounds}")
        return row
    finally:
        session.stop()


def _slider_rows(N, seconds, log) -> list[dict]:
    session, frames, lock = _session(N, "manual")
    rows = []
    try:
        _wait_settled(session, 1.5)
        for variant in ("none", "field", "full"):
            with lock:
                start = len(frames)
            t0 = time.perf_counter()
            ticks = 0
            while time.perf_counter() - t0 < seconds:
                if variant != "none":
                    k = 30.0 + 20.0 * (ticks % 30) / 30.0

                    def cmd(sim, k=k, variant=variant):
                        sim.update_params(_patch(variant, k, sim))

                    session.post(cmd, key=("param", "physics", "structural", "k"))
                ticks += 1
                time.sleep(max(0.0, t0 + ticks / SLIDER_HZ - time.perf_counter()))
            elapsed = time.perf_counter() - t0
            with lock:
                ms = [m for _, m in frames[start:]]
            row = {"n": N, "variant": variant, "seconds": elapsed, "ticks": ticks if variant != "none" else 0,
                   "frames": len(ms), "fps": len(ms) / elapsed,
                   "frame_ms_median": float(np.median(ms)) if ms else float("nan"),
                   "frame_ms_p95": float(np.percentile(ms, 95)) if ms else float("nan")}
            rows.append(row)
            log(f"params slider N={N} {variant}: frame {row['frame_ms_median']:.2f} ms median, "
                f"{row['frame_ms_p95']:.2f} p95, {row['fps']:.0f} fps")
            time.sleep(0.5)
    finally:
        session.stop()
    return rows


def bench_params(sizes=PARAMS_SIZES, rounds: int = 7, seconds: float = 3.0, log=print) -> dict:
    """``{"patch": [rows], "slider": [rows]}`` (see the module doc)."""
    patch, slider = [], []
    for N in sizes:
        for accuracy in ("manual", "balanced"):
            for variant in ("field", "full"):
                patch.append(_patch_rows(N, accuracy, variant, rounds, log))
        slider.extend(_slider_rows(N, seconds, log))
    return {"patch": patch, "slider": slider}


if __name__ == "__main__":  # python -m tissue_tools.bench.params [N ...] (e.g. on a checkout)
    sizes = tuple(int(a) for a in sys.argv[1:]) or PARAMS_SIZES
    res = bench_params(sizes, log=lambda m: print(m, file=sys.stderr, flush=True))
    print(json.dumps(res, indent=1))
