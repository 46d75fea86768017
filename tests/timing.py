"""Time limits that follow the machine (issue 12): a loaded machine gives a slow pass.

The test machines are shared (2 cores, other jobs beside the suite), so a fixed 45 s
readiness timeout or a "more than 10 updates/s" threshold fails for reasons that are
not bugs. Every timing-sensitive limit is instead a reference value (what this code
needs on an idle 2-core machine, with margin) scaled by :func:`slowness`:

    slowness = clamp(wall / cpu, 1, 8) * clamp(cpu / REFERENCE_CPU_S, 1, 4)

measured once per test process on a fixed workload (NumPy products plus a Python loop,
single-threaded): ``wall / cpu`` is the share of a core this process gets (contention),
``cpu / REFERENCE_CPU_S`` how much slower this CPU is than the reference machine. The
figure is measured at the first call (the session's start: tests/conftest.py prints it)
and cached for the process (``functools.cache``: the one piece of process-wide state,
on purpose, so that every test in a session uses the same baseline).

Use :func:`limit` for durations (timeouts, gaps: longer when slow) and :func:`rate`
for rates (frames or updates per second: lower when slow).
"""

from __future__ import annotations

import functools
import time

import numpy as np

#: CPU seconds of :func:`_workload` on the reference machine (this 2-core VM, idle share)
REFERENCE_CPU_S = 0.05
MAX_CONTENTION = 8.0
MAX_CPU_FACTOR = 4.0


def _workload() -> float:
    """A fixed single-threaded mix (products of 120 x 120 matrices, a Python loop)."""
    rng = np.random.default_rng(0)
    a = rng.standard_normal((120, 120))
    acc = 0.0
    for _ in range(30):
        a = np.tanh(a @ a.T * 1e-2)
        acc += float(a[0, 0])
    total = 0
    for i in range(200_000):
        total += i % 7
    return acc + total


@functools.cache
def measure() -> dict:
    """``{"wall_s", "cpu_s", "contention", "cpu_factor", "slowness"}`` of the workload
    (the best of three runs: a momentary stall does not set the session's baseline)."""
    best = None
    for _ in range(3):
        w0, c0 = time.perf_counter(), time.process_time()
        _workload()
        wall, cpu = time.perf_counter() - w0, max(time.process_time() - c0, 1e-6)
        if best is None or wall < best[0]:
            best = (wall, cpu)
    wall, cpu = best
    contention = min(max(wall / cpu, 1.0), MAX_CONTENTION)
    cpu_factor = min(max(cpu / REFERENCE_CPU_S, 1.0), MAX_CPU_FACTOR)
    return {"wall_s": wall, "cpu_s": cpu, "contention": contention, "cpu_factor": cpu_factor,
            "slowness": contention * cpu_factor}


def slowness() -> float:
    """>= 1: how much slower than the reference this session's machine runs."""
    return float(measure()["slowness"])


def limit(seconds: float) -> float:
    """A duration limit (timeout, gap, wall time) for this machine: ``seconds`` x slowness."""
    return seconds * slowness()


def rate(per_second: float) -> float:
    """A minimum rate (frames or updates per second) for this machine: divided by slowness."""
    return per_second / slowness()


def poll(pred, timeout: float = 10.0, every: float = 0.05) -> bool:
    """Call ``pred()`` every ``every`` s for ``limit(timeout)`` seconds; whether it came true."""
    end = time.time() + limit(timeout)
    while time.time() < end:
        if pred():
            return True
        time.sleep(every)
    return bool(pred())


async def until(pred, timeout: float) -> bool:
    """Poll ``pred()`` every 50 ms for ``limit(timeout)`` seconds, yielding to the event loop
    between tries (websocket clients read meanwhile); whether it came true."""
    import asyncio

    end = time.time() + limit(timeout)
    while time.time() < end:
        await asyncio.sleep(0.05)
        if pred():
            return True
    return bool(pred())
