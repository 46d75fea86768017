"""What letting the GIL go costs a kernel of a few microseconds while other threads want it.

A frame of a session reads the state with a compiled kernel of ~2 us
(:func:`tissue.physics.measures.frame_measures`). Compiled holding the GIL
(:data:`tissue.jit.JIT_HELD`, as shipped) or releasing it (:data:`tissue.jit.JIT`, the same
code as a second dispatcher), it is called ``calls`` times in a row, as one frame would,
beside ``busy`` threads running Python (what other sessions' threads and viser's loop do in a
server process), in alternating blocks of ``seconds``. Each row gives the median and p95 wall
time of those calls together. With no busy thread the two are equal; with busy threads a
call that lets the GIL go waits for it to come back (CPython hands it to a waiting thread,
which keeps it up to its switch interval, 5 ms).

``python -m tissue_tools.bench.gil [--rounds R] [--seconds S] [--calls C] [--busy B]``:
JSON on stdout (rows for 0 and B busy threads).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time

import numpy as np


def _kernels():
    """The shipped read-out kernel (GIL held) and the same code releasing the GIL."""
    from tissue.jit import JIT, clone_function, njit
    from tissue.physics import measures

    held = measures._measures  # noqa: SLF001 - the kernel itself
    released = njit(**{**JIT, "cache": False})(clone_function(held.py_func, "_measures_released"))
    return {"held": held, "released": released}


def _spin(stop: threading.Event) -> None:
    """Python work until ``stop``: what another session's thread or viser's loop does."""
    while not stop.is_set():
        sum(range(500))


def bench_gil(rounds: int = 3, seconds: float = 1.0, calls: int = 4, busy: int = 2) -> dict:
    """Rows ``{"variant", "busy", "frames", "median_ms", "p95_ms"}`` (the ``calls`` calls of one
    frame, wall ms) per block; ``summary``: per busy count, each variant's median of its
    blocks' medians and ``released_over_held``."""
    from tissue.simulation import build_simulation

    sim = build_simulation("heart")
    m, s = sim.model, sim.state
    args = (s.x, s.v, m.rest, np.zeros_like(s.x), m.mass, m.free)
    kernels = _kernels()
    for fn in kernels.values():
        fn(*args)  # compiled before timing
    rows = []
    for nbusy in sorted({0, busy}):
        stop = threading.Event()

        threads = [threading.Thread(target=_spin, args=(stop,), daemon=True) for _ in range(nbusy)]
        for t in threads:
            t.start()
        try:
            for r in range(rounds):
                for name in (("held", "released") if r % 2 == 0 else ("released", "held")):
                    fn, times = kernels[name], []
                    t_end = time.perf_counter() + seconds
                    while time.perf_counter() < t_end:
                        t0 = time.perf_counter()
                        for _ in range(calls):
                            fn(*args)
                        times.append(time.perf_counter() - t0)
                        time.sleep(0.001)  # between frames
                    ms = 1e3 * np.asarray(times)
                    rows.append({"variant": name, "busy": nbusy, "frames": len(times),
                                 "median_ms": round(float(np.median(ms)), 4),
                                 "p95_ms": round(float(np.percentile(ms, 95)), 4)})
        finally:
            stop.set()
            for t in threads:
                t.join(5.0)
    summary = {}
    for nbusy in sorted({0, busy}):
        med = {v: float(np.median([r["median_ms"] for r in rows if r["busy"] == nbusy and r["variant"] == v]))
               for v in kernels}  # fmt: skip
        summary[str(nbusy)] = {**{f"{v}_median_ms": round(x, 4) for v, x in med.items()},
                               "released_over_held": round(med["released"] / med["held"], 2)}
    return {"rows": rows, "summary": summary, "calls": calls, "seconds": seconds, "rounds": rounds}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tissue_tools.bench.gil", description=__doc__)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=1.0)
    ap.add_argument("--calls", type=int, default=4)
    ap.add_argument("--busy", type=int, default=2)
    a = ap.parse_args(argv)
    out = bench_gil(a.rounds, a.seconds, a.calls, a.busy)
    print(json.dumps({"command": "python -m tissue_tools.bench.gil", "load_avg": list(os.getloadavg()),
                      **out}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
