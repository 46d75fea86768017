"""Shared timing helpers of ``tissue bench``: interleaved side-by-side medians, memory
bandwidth, the benchmark lattice model and JSON conversion (numpy scalars, inf / NaN).

Times are seconds (medians of rounds); bandwidths bytes/s; ``bench_model`` positions (N*N, 3)
float64 on a unit-spacing lattice.
"""

from __future__ import annotations

import math
import time

import numpy as np


def side_by_side(fns: dict, rounds: int = 7, block_s: float = 0.02, max_calls: int = 2000,
                 cpu: dict | None = None, shuffle: bool = False, gap_s: float = 0.01) -> dict:  # fmt: skip
    """Median seconds per call of each callable, measured in interleaved rounds.

    fns: name -> zero-argument callable. Each round times a block of calls of
    every contender (order rotated per round), the block length calibrated so
    it lasts about ``block_s``. Returns name -> median seconds per call (wall clock).
    ``cpu``: a dict to fill with name -> median CPU seconds per call of the calling thread
    (``time.thread_time``: robust on a loaded machine, where wall time includes the time
    the thread waits for a core; meaningless for a contender that works on other threads).
    ``shuffle``: each round in a new order (seeded permutation) instead of the rotation, in
    which every contender always follows the same one: in the peer bench the row after
    ``taichi-cpu`` ran up to 1.25x slower at N = 128, in CPU time as well as wall, whichever
    row it was (measured by swapping ``tissue`` and ``tissue-serial``).
    ``gap_s``: a pause before every block, so worker threads a previous contender left
    spinning (Taichi's CPU threads, libgomp's OpenMP pool keep spinning for milliseconds
    after their last loop) have parked and do not share the cores with the next block: the
    likely cause of the slow row after ``taichi-cpu`` (a serial kernel's row ran 1.16x the
    time, CPU time as well, of the same kernel's other row in one peer run at N = 64).
    """
    calls = {}
    for name, fn in fns.items():
        fn()  # warm up (compile, caches)
        t0 = time.perf_counter()
        fn()
        dt = max(time.perf_counter() - t0, 1e-7)
        calls[name] = int(min(max_calls, max(1, round(block_s / dt))))
    times = {name: [] for name in fns}
    cpu_times = {name: [] for name in fns}
    names = list(fns)
    rng = np.random.default_rng(0)
    for r in range(rounds):
        order = [names[i] for i in rng.permutation(len(names))] if shuffle else names[r % len(names):] + names[: r % len(names)]
        for name in order:
            fn, k = fns[name], calls[name]
            time.sleep(gap_s)
            c0 = time.thread_time()
            t0 = time.perf_counter()
            for _ in range(k):
                fn()
            times[name].append((time.perf_counter() - t0) / k)
            cpu_times[name].append((time.thread_time() - c0) / k)
    if cpu is not None:
        cpu.update({name: float(np.median(t)) for name, t in cpu_times.items()})
    return {name: float(np.median(t)) for name, t in times.items()}


def measure_bandwidth(mib: int = 256, rounds: int = 7) -> float:
    """Memory bandwidth (bytes/s) of ``np.copyto`` on a ``mib`` MiB float64 array.

    Counted as 2 x size per copy (read + write; STREAM convention, the
    write-allocate read not counted). Median of ``rounds``. On these machines a
    copy of 256 MiB or more reaches ~1.7x the bandwidth of a 64 or 128 MiB copy (most
    likely glibc's non-temporal large-copy path, without write-allocate), which an
    ordinary-store kernel cannot use; bench_floor therefore divides by the 64 MiB copy.
    """
    n = mib * 2**20 // 8
    src = np.ones(n)
    dst = np.empty(n)
    np.copyto(dst, src)
    ts = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        np.copyto(dst, src)
        ts.append(time.perf_counter() - t0)
    return 2.0 * n * 8 / float(np.median(ts))


def measure_read_bandwidth(mib: int = 256, rounds: int = 7) -> float:
    """Read-only memory bandwidth (bytes/s) of ``np.sum`` over a ``mib`` MiB float64 array (median)."""
    a = np.ones(mib * 2**20 // 8)
    a.sum()
    ts = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        a.sum()
        ts.append(time.perf_counter() - t0)
    return a.nbytes / float(np.median(ts))


def bench_model(N: int, families=("structural", "shear", "bending", "reinforcing"), virtual=True,
                law="dynamic", seed=0):  # fmt: skip
    """The benchmark model: an N x N lattice on a gentle dome (spacing 1), corners fixed.

    Structural springs follow the dynamic law (k 10, h 20), shear k 5, bending
    and reinforcing k 2 (linear), spring damping ~k/20, virtual springs on,
    global damping 1/s, masses 0.01. Returns ``(model, state)`` with a small
    random displacement and velocity so every branch is exercised.
    """
    from tissue.physics.model import build_model
    from tissue.physics.params import FamilyParams, PhysicsParams, VirtualParams

    ks = {"structural": 10.0, "shear": 5.0, "bending": 2.0, "reinforcing": 2.0}
    fams = {}
    for name, k in ks.items():
        fams[name] = FamilyParams(enabled=name in families, k=k, c=k / 20.0,
                                  law=law if name == "structural" else "linear",
                                  h=20.0 if name == "structural" else 0.0)  # fmt: skip
    vp = VirtualParams(enabled=virtual, creep=(2.0, 1.0, 0.02), relax=(2.0, 1.5, 0.02), c=0.1, eps=0.05)
    i, j = np.meshgrid(np.arange(N, dtype=float), np.arange(N, dtype=float), indexing="ij")
    z = 0.02 * N * np.sin(np.pi * i / max(N - 1, 1)) * np.sin(np.pi * j / max(N - 1, 1))
    lat = np.stack([i, j, z], axis=-1)
    model = build_model(lat, PhysicsParams(families=fams, virtual=vp, mass=0.01, global_damping=1.0))
    rng = np.random.default_rng(seed)
    state = model.initial_state()
    state.x += 0.01 * rng.standard_normal(state.x.shape)
    state.v = 0.1 * rng.standard_normal(state.x.shape)
    model.apply_fixed(state)
    return model, state


def step_fn(integ, state, control, dt):
    out = state.copy()

    def fn():
        integ.step(state, out, control, dt)

    return fn


def numba_threads() -> int:
    try:
        import numba

        return int(numba.get_num_threads())
    except ImportError:  # pragma: no cover
        return 1


def jsonable(obj):
    """``obj`` with numpy scalars as Python numbers and inf / NaN as strings (for JSON)."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return str(obj)
    return obj
