"""What a dragging tab's pointer updates cost the simulation thread: woken for each, or not.

A :class:`tissue_app.runtime.loop.SimulationLoop` on the built-in heart at 60 frames/s holds a
drag; this thread posts a pointer update (``move_drag``, keyed: the latest wins) ``hz`` times a
second, with ``wake=True`` (the thread is woken to run it at once) or ``wake=False`` (it runs
with the next frame's commands, what a viewer's drag does), in alternating blocks of
``seconds``. Each block's figure is the process's CPU (``time.process_time``: every thread) over
the frames the loop computed in it: ms of CPU per frame. The two conditions run side by side,
so the machine's load falls on both; compare the medians.

``python -m tissue_tools.bench.pointer [--rounds R] [--seconds S] [--hz HZ]``: JSON on stdout.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np


def bench_pointer(rounds: int = 3, seconds: float = 5.0, hz: float = 60.0) -> dict:
    """Rows ``{"wake", "cpu_pct_one_core", "cpu_ms_per_frame", "fps"}`` per block and each
    condition's median ``cpu_ms_per_frame``; ``no_wake_over_wake``: their ratio."""
    from tissue.simulation import build_simulation
    from tissue_app.runtime.loop import SimulationLoop

    sim = build_simulation("heart")
    loop = SimulationLoop(sim, fps=60.0, name="bench-pointer")
    loop.start()
    rows = []
    try:
        hit = sim.state.x[sim.model.n // 2 + sim.shape[1] // 2].copy()
        loop.post(lambda s: s.begin_drag("bench", hit, target=hit))
        time.sleep(1.0)  # the drag's first frames out of the way (run with a warm numba cache)
        for r in range(rounds):
            for wake in ((True, False) if r % 2 == 0 else (False, True)):
                seq0, cpu0, t0 = loop.latest().seq, time.process_time(), time.perf_counter()
                i = 0
                while time.perf_counter() - t0 < seconds:
                    p = hit + np.array([0.0, 0.0, 2.0 * np.sin(i / 10.0)])
                    i += 1
                    loop.post(lambda s, p=p: s.move_drag("bench", p), key=("drag", "bench"),
                              wake=wake)
                    time.sleep(1.0 / hz)
                dt = time.perf_counter() - t0
                frames = max(1, loop.latest().seq - seq0)
                cpu = time.process_time() - cpu0
                rows.append({"wake": wake, "cpu_pct_one_core": round(100 * cpu / dt, 2),
                             "cpu_ms_per_frame": round(1e3 * cpu / frames, 4),
                             "fps": round(frames / dt, 2)})
    finally:
        loop.stop()
    med = {w: float(np.median([r["cpu_ms_per_frame"] for r in rows if r["wake"] == w]))
           for w in (True, False)}
    return {"rows": rows, "wake_ms_per_frame": med[True], "no_wake_ms_per_frame": med[False],
            "no_wake_over_wake": round(med[False] / med[True], 4) if med[True] else None,
            "hz": hz, "seconds": seconds, "rounds": rounds}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tissue_tools.bench.pointer", description=__doc__)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--hz", type=float, default=60.0)
    a = ap.parse_args(argv)
    out = bench_pointer(a.rounds, a.seconds, a.hz)
    print(json.dumps({"command": "python -m tissue_tools.bench.pointer",
                      "load_avg": list(os.getloadavg()), **out}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
