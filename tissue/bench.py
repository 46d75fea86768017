"""``tissue bench``: speed side by side, the memory-traffic floor, the auto step choice, stability.

One run measures everything side by side (the machines are shared and noisy:
each comparison interleaves its contenders in rounds, medians are reported,
never single timings):

    explicit    one symplectic-Euler step of an N x N lattice (all four
                families, dynamic law on the structural springs, virtual
                springs, damping), NumPy reference vs the numba kernel (serial
                lattice kernel, serial index-pair kernel "numba-pairs", and
                prange), N = 16, 32, 64, 128, 256 (--quick: 16, 32, 64)
    floor       memory-traffic floor of the explicit step at the largest N:
                bytes that must move per step / bandwidth of a NumPy copy of a
                64 MiB array measured in rounds paired with the kernel
    implicit    one implicit-Euler step (CG), NumPy (scipy) vs numba (matrix-free)
    geometry    naive (solve + evaluate) vs the operator (through its factors, and as
                one product W @ D) per frame, 3x3, 4x4, 8x8 data, R = 16..256
    frame       one interactive frame split into phases (drag, substeps,
                surface, vertex payload) at 32 x 32 physics / 64 x 64 display /
                16 substeps, both backends
    startup     fresh-process time to the first physics frame (warm numba cache)
    scene_cost  only what a scene requires: families off, virtual off, at rest
    autostep    the automatic choice vs the cheapest hand-tuned setting that
                meets the same tolerance on a drag transient
    stability   (--stability: the whole matrix; otherwise not run) see
                :func:`stability_matrix`

``main(quick, json_path, plot_dir, stability)`` is what ``tissue bench`` calls.
JSON: one object with the lists above (rows ``{"n", "backend", "median_us", ...}``).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from tissue.errors import DataError, ParameterError, SceneError, TissueError
from tissue.names import ACCURACY_TOLERANCES, INTEGRATOR_NAMES, LAW_NAMES

__all__ = [
    "bench_model",
    "main",
    "measure_bandwidth",
    "measure_read_bandwidth",
    "growth_rate",
    "measured_dt_limit",
    "run_bench",
    "side_by_side",
    "stability_matrix",
]

FULL_SIZES = (16, 32, 64, 128, 256)
#: the NumPy/scipy implicit step is only timed up to this N (it takes seconds per step beyond)
NUMPY_IMPLICIT_MAX_N = 128
QUICK_SIZES = (16, 32, 64)


# ----------------------------------------------------------------------------- helpers
def side_by_side(fns: dict, rounds: int = 7, block_s: float = 0.02, max_calls: int = 2000) -> dict:
    """Median seconds per call of each callable, measured in interleaved rounds.

    fns: name -> zero-argument callable. Each round times a block of calls of
    every contender (order rotated per round), the block length calibrated so
    it lasts about ``block_s``. Returns name -> median seconds per call.
    """
    calls = {}
    for name, fn in fns.items():
        fn()  # warm up (compile, caches)
        t0 = time.perf_counter()
        fn()
        dt = max(time.perf_counter() - t0, 1e-7)
        calls[name] = int(min(max_calls, max(1, round(block_s / dt))))
    times = {name: [] for name in fns}
    names = list(fns)
    for r in range(rounds):
        order = names[r % len(names):] + names[: r % len(names)]
        for name in order:
            fn, k = fns[name], calls[name]
            t0 = time.perf_counter()
            for _ in range(k):
                fn()
            times[name].append((time.perf_counter() - t0) / k)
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


def _step_fn(integ, state, control, dt):
    out = state.copy()

    def fn():
        integ.step(state, out, control, dt)

    return fn


def _numba_threads() -> int:
    try:
        import numba

        return int(numba.get_num_threads())
    except ImportError:  # pragma: no cover
        return 1


#: bytes per spring the step must read: rest, k, c, h float64 (+ 2 x uint32 pair indices for
#: springs the lattice kernel does not cover); bytes per particle: x, v read (48) and written
#: (48), anchors + anchor velocity (48), mass + inverse mass (16), fixed flag (1), virtual
#: direction flag read + write (2), relaxation factor read + write (16)
FLOOR_SPRING_BYTES, FLOOR_PAIR_BYTES, FLOOR_PARTICLE_BYTES = 32, 8, 48 + 48 + 48 + 16 + 1 + 2 + 16


def _explicit_floor_bytes(model, kernel=None) -> tuple[int, int]:
    """``(bytes, springs read with their index pairs)``: what an explicit step must move at least.

    Per spring 32 B (+ 8 B of index pairs for the springs outside the lattice blocks of
    ``kernel``, a FastKernel; all of them without one); per particle 179 B (see
    FLOOR_PARTICLE_BYTES). The force accumulator and the SoA copies are scratch (cache
    resident row by row), not counted.
    """
    S = model.springs.count
    paired = S
    if kernel is not None:
        blocks, _generic = kernel.layout()
        paired = S - int(sum((b[3] - b[2]) * (b[5] - b[4]) for b in blocks))
    return int(S * FLOOR_SPRING_BYTES + paired * FLOOR_PAIR_BYTES + model.n * FLOOR_PARTICLE_BYTES), paired


# ----------------------------------------------------------------------------- parts
def bench_explicit(sizes, rounds=7, log=print, prange_sizes=None):
    """Rows {"n", "backend", "median_us", "springs", "particles", "speedup", "ns_per_spring"}."""
    from tissue.physics import fast
    from tissue.physics.integrators import make_integrator

    rows = []
    threads = _numba_threads()
    for N in sizes:
        model, state = bench_model(N)
        fns = {"numpy": _step_fn(make_integrator("symplectic", model, backend="numpy"), state, None, 1e-4)}
        if fast.NUMBA_AVAILABLE:
            for label, par, lattice in (("numba", False, True), ("numba-pairs", False, False),
                                        ("numba-prange", True, True)):  # fmt: skip
                if par and (threads < 2 or (prange_sizes is not None and N not in prange_sizes)):
                    continue
                integ = make_integrator("symplectic", model, backend="numba")
                integ._fast = fast.FastKernel(model, parallel=par, lattice=lattice)
                fns[label] = _step_fn(integ, state, None, 1e-4)
        block = 0.05 if N >= 128 else 0.02
        med = side_by_side(fns, rounds=rounds if N < 256 else max(3, rounds - 2), block_s=block)
        for name, t in med.items():
            rows.append({"n": N, "backend": name, "median_us": t * 1e6, "springs": model.springs.count,
                         "particles": model.n, "speedup": med["numpy"] / t,
                         "ns_per_spring": t * 1e9 / max(model.springs.count, 1),
                         "threads": threads if name == "numba-prange" else 1})  # fmt: skip
        log(f"explicit N={N}: " + ", ".join(f"{k} {v * 1e6:.0f} us" for k, v in med.items()))
    return rows


def bench_floor(N, explicit_rows, rounds=9, log=print):
    """Memory-traffic floor of the explicit step at N x N vs the measured kernel.

    floor = bytes the step must move (see _explicit_floor_bytes) / bandwidth. The
    bandwidth is measured in the same rounds as the kernel (paired, so both see the
    same machine load) by copying a 64 MiB array (DRAM, not cache: read + write = 2 x
    size), so per round ``ratio = t_step / (bytes / bandwidth)``; the median of the
    per-round ratios is reported, with the read-only and 256 MiB copy bandwidths for
    context. Each round times the first step after the copy apart (``ratio_cold``: its
    data comes back from DRAM) from the next five (``ratio``: a stepping loop, whose data
    may partly stay in the last-level cache between steps, as in the application).
    (For small N the step's data sits in cache and can beat this DRAM floor.)
    """
    from tissue.physics import fast
    from tissue.physics.integrators import make_integrator

    model, state = bench_model(N)
    integ = make_integrator("symplectic", model, backend="numba") if fast.NUMBA_AVAILABLE else None
    nbytes, paired = _explicit_floor_bytes(model, getattr(integ, "_fast", None))
    bw_big = measure_bandwidth()
    bw_read = measure_read_bandwidth()
    out = {"n": N, "bytes_per_step": nbytes, "springs": model.springs.count, "particles": model.n,
           "springs_with_pairs": paired, "bandwidth_256MiB_GBps": bw_big / 1e9,
           "read_bandwidth_256MiB_GBps": bw_read / 1e9}  # fmt: skip
    if integ is None:
        return out
    src = np.ones(64 * 2**20 // 8)
    dst = np.empty_like(src)
    step = _step_fn(integ, state, None, 1e-4)
    step()
    np.copyto(dst, src)
    t_step, t_cold, t_copy, ratios, cold = [], [], [], [], []
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(2):
            np.copyto(dst, src)
        tc = (time.perf_counter() - t0) / 2
        t0 = time.perf_counter()
        step()  # the first step after the copy: its data comes back from DRAM
        t1 = time.perf_counter() - t0
        k = 5
        t0 = time.perf_counter()
        for _ in range(k):
            step()
        ts = (time.perf_counter() - t0) / k
        floor_round = nbytes * tc / (2 * src.nbytes)
        t_copy.append(tc)
        t_step.append(ts)
        t_cold.append(t1)
        ratios.append(ts / floor_round)
        cold.append(t1 / floor_round)
    tc, ts = float(np.median(t_copy)), float(np.median(t_step))
    bw = 2 * src.nbytes / tc
    floor = nbytes / bw
    out.update({"bandwidth_GBps": bw / 1e9, "floor_us": floor * 1e6, "numba_us": ts * 1e6,
                "ratio": float(np.median(ratios)), "ratio_min": float(np.min(ratios)),
                "ratio_max": float(np.max(ratios)), "numba_cold_us": float(np.median(t_cold)) * 1e6,
                "ratio_cold": float(np.median(cold))})  # fmt: skip
    pairs = f" + {paired} x {FLOOR_PAIR_BYTES} B (index pairs)" if paired else ""
    out["arithmetic"] = (
        f"{model.springs.count} springs x {FLOOR_SPRING_BYTES} B{pairs} + {model.n} particles x "
        f"{FLOOR_PARTICLE_BYTES} B = {nbytes / 1e6:.2f} MB per step; / {bw / 1e9:.2f} GB/s (np.copyto "
        f"of a 64 MiB array, paired with the kernel, 2 x size per copy; read-only sum of 256 MiB: "
        f"{bw_read / 1e9:.2f} GB/s; 256 MiB copy, likely non-temporal stores: {bw_big / 1e9:.2f} GB/s) "
        f"= {floor * 1e6:.0f} us"
    )
    log(f"floor N={N}: {out['arithmetic']}; numba step {ts * 1e6:.0f} us (steady: steps 2-6 after "
        f"the copy); median paired ratio {out['ratio']:.2f} (min {out['ratio_min']:.2f}, max "
        f"{out['ratio_max']:.2f}); first step after the copy {out['numba_cold_us']:.0f} us = "
        f"{out['ratio_cold']:.2f} x floor")  # fmt: skip
    return out


def bench_implicit(sizes, rounds=5, log=print):
    """Rows {"n", "backend", "median_us", "cg_iterations", "speedup"} for one implicit step (dt 2 ms)."""
    from tissue.physics import fast
    from tissue.physics.integrators import make_integrator

    rows = []
    for N in sizes:
        model, state = bench_model(N)
        fns, integs = {}, {}
        backends = ["numpy"] + (["numba"] if fast.NUMBA_AVAILABLE else [])
        if N > NUMPY_IMPLICIT_MAX_N:  # the scipy reference takes seconds per step there
            backends = [b for b in backends if b != "numpy"]
        for be in backends:
            integs[be] = make_integrator("implicit", model, backend=be, cg_rtol=1e-8)
            fns[be] = _step_fn(integs[be], state, None, 2e-3)
        med = side_by_side(fns, rounds=rounds if N < 128 else 3, block_s=0.05)
        for be, t in med.items():
            rows.append({"n": N, "backend": be, "median_us": t * 1e6, "springs": model.springs.count,
                         "cg_iterations": int(integs[be].last_iterations),
                         "speedup": med["numpy"] / t if "numpy" in med else None})
        log(f"implicit N={N}: " + ", ".join(f"{k} {v * 1e6:.0f} us" for k, v in med.items()))
    return rows


def bench_geometry(quick, log=print):
    """Rows {"data", "r", "method", "median_us", "speedup"} per frame.

    method: "naive" (solve for the control points, then evaluate), "operator" (the
    precomputed operator applied through its 1-D factors, what the app runs) and
    "W-product" (the same operator as one product with the (R^2, m n) matrix W).
    """
    from tissue.geometry.bezier import naive_surface
    from tissue.geometry.operators import surface_operator

    rows = []
    rs = (16, 64, 256) if quick else (16, 32, 64, 128, 256)
    rng = np.random.default_rng(0)
    for m in (3, 4, 8):
        D = np.stack(np.meshgrid(np.linspace(0, 1, m), np.linspace(0, 1, m), indexing="ij"), -1)
        D = np.concatenate([D, 0.1 * rng.standard_normal((m, m, 1))], -1)
        for R in rs:
            op = surface_operator(m, m, R, R)
            flat = D.reshape(-1, 3)
            med = side_by_side({"naive": lambda D=D, R=R: naive_surface(D, R, R),
                                "operator": lambda D=D, op=op: op.apply(D),
                                "W-product": lambda flat=flat, op=op: np.asarray(op.W @ flat)},
                               rounds=5, block_s=0.01)  # fmt: skip
            for name, t in med.items():
                rows.append({"data": f"{m}x{m}", "r": R, "method": name, "median_us": t * 1e6,
                             "operator_kind": op.method, "speedup": med["naive"] / t})
        log(f"geometry {m}x{m}: " + ", ".join(
            f"R={r['r']} {r['method']} {r['median_us']:.0f}" for r in rows if r["data"] == f"{m}x{m}"))
    return rows


def _frame_sim(backend: str, physics=(32, 32), resolution=64, substeps=16):
    from tissue.physics.integrators import make_integrator
    from tissue.scene import resolve_scene
    from tissue.simulation import Simulation

    scene = resolve_scene("heart")
    scene = scene.model_copy(deep=True)
    scene.physics.lattice = physics
    scene.physics.substeps = substeps
    scene.physics.dt = 1.0 / 60.0 / substeps
    scene.geometry.resolution = resolution
    scene.playback.playing = False
    sim = Simulation(scene)
    sim.integrator = make_integrator(scene.physics.integrator, sim.model, backend=backend)
    centre = sim.model.rest[sim.model.n // 2 + physics[1] // 2]
    sim.begin_drag("bench", centre)
    sim.move_drag("bench", centre + np.array([0.0, 0.0, 1.0]))
    return sim


def bench_frame(rounds=7, log=print):
    """Rows {"phase", "backend", "median_us"} of one interactive frame (drag active)."""
    from tissue.physics import fast
    from tissue.physics.forces import drag_forces

    rows = []
    backends = ["numpy"] + (["numba"] if fast.NUMBA_AVAILABLE else [])
    sims = {be: _frame_sim(be) for be in backends}
    fns = {}
    for be, sim in sims.items():
        sub = sim.scene.physics.substeps
        target = sim._drags["bench"].target.copy()

        def drag_phase(sim=sim, target=target, be=be):
            sim.move_drag("bench", target)
            control = sim._control()
            if be == "numba":  # the kernel's force accumulator is SoA, (3, N)
                sim.integrator._fast._add_drags(sim.state.x, sim.state.v, control, np.zeros((3, sim.model.n)))
            else:
                out = np.zeros_like(sim.state.x)
                for d in control.all_drags():
                    drag_forces(sim.state.x, sim.state.v, d.indices, d.weights, d.offsets, d.target,
                                d.stiffness, d.damping, d.max_force, out)  # fmt: skip

        def substeps_phase(sim=sim, sub=sub):
            sim._substeps(sub)
            sim.state.x[:] = sim.model.rest  # stay near the same state every call
            sim.state.v[:] = 0.0

        def surface_phase(sim=sim):
            sim.display.evaluate(sim.model.lattice(sim.state.x))

        verts = sim.vertices()

        def payload_phase(verts=verts):
            np.ascontiguousarray(verts, dtype=np.float32).tobytes()

        def frame_total(sim=sim):
            sim.advance(1.0 / 60.0)
            sim.state.x[:] = sim.model.rest
            sim.state.v[:] = 0.0

        for phase, fn in (("drag", drag_phase), ("substeps", substeps_phase), ("surface", surface_phase),
                          ("payload", payload_phase), ("frame_total", frame_total)):  # fmt: skip
            fns[(phase, be)] = fn
    med = side_by_side(fns, rounds=rounds, block_s=0.02)
    for (phase, be), t in med.items():
        rows.append({"phase": phase, "backend": be, "median_us": t * 1e6, "physics": "32x32",
                     "display": "64x64", "substeps": 16})
    for be in backends:
        tot = med[("frame_total", be)]
        rows.append({"phase": "fps", "backend": be, "median_us": tot * 1e6, "fps": 1.0 / tot})
    log("frame: " + ", ".join(f"{p}/{b} {t * 1e6:.0f} us" for (p, b), t in med.items()))
    return rows


_STARTUP_CODE = r"""
import time, json, os
t0 = time.perf_counter()
from tissue.simulation import build_simulation
t_import = time.perf_counter() - t0
sim = build_simulation("heart")
t_build = time.perf_counter() - t0
sim.begin_drag("s", sim.model.rest[sim.model.n // 2])
sim.move_drag("s", sim.model.rest[sim.model.n // 2] + 0.5)
sim.advance(1.0 / 60.0)
t_first = time.perf_counter() - t0
print(json.dumps({"import_s": t_import, "build_s": t_build, "first_frame_s": t_first,
                  "backend": sim.integrator.backend}))
"""


def bench_startup(repeats=3, log=print):
    """Fresh-process start-up to the first physics frame (heart scene, a drag active), warm cache.

    Rows {"backend", "first_frame_s" (median), "import_s", "build_s", "runs"}. The numba
    cache is warm: run_bench calls fast.warmup() (and the kernels compile on import of a
    cached module) before this part.
    """
    rows = []
    for be in ("numba", "numpy"):
        env = dict(os.environ, TISSUE_BACKEND=be)
        runs = []
        for _k in range(repeats):
            out = subprocess.run([sys.executable, "-c", _STARTUP_CODE], env=env, capture_output=True,
                                 text=True, timeout=300)  # fmt: skip
            if out.returncode != 0:
                raise TissueError(f"startup bench failed: {out.stderr[-2000:]}")
            runs.append(json.loads(out.stdout.strip().splitlines()[-1]))
        row = {"backend": runs[0]["backend"], "runs": len(runs)}
        for key in ("import_s", "build_s", "first_frame_s"):
            row[key] = float(np.median([r[key] for r in runs]))
        row["median_us"] = row["first_frame_s"] * 1e6
        rows.append(row)
        log(f"startup {row['backend']}: first frame {row['first_frame_s']:.2f} s "
            f"(import {row['import_s']:.2f}, build {row['build_s']:.2f})")
    return rows


def bench_scene_cost(N=64, rounds=7, log=print):
    """Only what a scene requires: step cost with families / virtual springs off, and a frame at rest."""
    from tissue.physics import fast
    from tissue.physics.integrators import make_integrator

    rows = []
    cases = {
        "all families + virtual": dict(),
        "structural + shear only": dict(families=("structural", "shear")),
        "structural only": dict(families=("structural",)),
        "all families, virtual off": dict(virtual=False),
    }
    backends = ["numpy"] + (["numba"] if fast.NUMBA_AVAILABLE else [])
    fns, springs = {}, {}
    for case, kw in cases.items():
        model, state = bench_model(N, **kw)
        springs[case] = model.springs.count
        for be in backends:
            fns[(case, be)] = _step_fn(make_integrator("symplectic", model, backend=be), state, None, 1e-4)
    med = side_by_side(fns, rounds=rounds, block_s=0.02)
    for be in backends:
        base = med[("all families + virtual", be)]
        for case in cases:
            t = med[(case, be)]
            rows.append({"case": case, "backend": be, "n": N, "springs": springs[case],
                         "median_us": t * 1e6, "relative_time": t / base,
                         "relative_springs": springs[case] / springs["all families + virtual"]})
    # a scene at rest: nothing to simulate -> the frame costs the surface evaluation only
    from tissue.scene import resolve_scene
    from tissue.simulation import Simulation

    scene = resolve_scene("heart").model_copy(deep=True)
    scene.playback.playing = False
    sim = Simulation(scene)
    lattice = sim.model.lattice(sim.state.x)
    m2 = side_by_side({"frame at rest": lambda: sim.advance(1.0 / 60.0),
                       "surface only": lambda: sim.display.evaluate(lattice),
                       "vertices + frame info": lambda: sim.frame_info()}, rounds=rounds, block_s=0.02)
    for case, t in m2.items():
        rows.append({"case": case, "backend": sim.integrator.backend, "n": sim.shape[0],
                     "median_us": t * 1e6, "relative_time": t / m2["vertices + frame info"],
                     "physics_active": bool(sim._active)})  # fmt: skip
    log("scene cost: " + "; ".join(f"{r['case']}/{r['backend']} {r['median_us']:.0f} us" for r in rows))
    return rows


# ----------------------------------------------------------------------------- autostep vs hand-tuned
def _drag_transient(model, frames):
    """The test drag: a particle a quarter of the way across the lattice (NOT the pilot's
    centre particle) pulled towards a point (0.3, 0, 1) away, held for ``frames`` frames."""
    from tissue.physics.state import Control, DragForce

    P, Q = model.shape
    i = (P // 4) * Q + Q // 3
    x = model.rest
    free = model.free
    drag = DragForce.grab(x, x[i], radius=1.5 * float(np.median(model.springs.rest)),
                          target=x[i] + np.array([0.3, 0.0, 1.0]), stiffness=20.0, damping=0.1,
                          max_force=40.0, free=free)  # fmt: skip
    return Control(drags=(drag,))


def _transient_error(model, integrator, substeps, frame_dt, frames, control, ref_traj, backend="auto"):
    """Trajectory error (autostep's metric: worst frame, relative to the largest displacement)."""
    from tissue.physics.autostep import _rel_error, _run
    from tissue.physics.integrators import make_integrator
    from tissue.physics.stability import SimulationDiverged

    integ = make_integrator(integrator, model, backend=backend)
    start = model.initial_state()
    t0 = time.perf_counter()
    try:
        with np.errstate(all="ignore"):
            traj = _run(model, integ, start, control, frame_dt / substeps, substeps, frames)
    except SimulationDiverged:
        return float("inf"), (time.perf_counter() - t0) / (substeps * frames)
    per = (time.perf_counter() - t0) / (substeps * frames)
    return _rel_error(traj, ref_traj, start.x), per


#: accuracy levels bench_autostep compares (tests may shorten it)
AUTOSTEP_LEVELS = tuple(ACCURACY_TOLERANCES)

SUBSTEP_GRID = (1, 2, 3, 4, 5, 6, 8, 10, 12, 16, 20, 24, 32, 40, 48, 64, 80, 96, 128, 160, 192, 256,
                320, 384, 512, 640, 768, 1000)


def bench_autostep(quick, log=print):
    """Auto choice vs the cheapest hand-tuned (integrator, substeps) meeting the same tolerance.

    Model: the heart scene's physics (16 x 16). Test transient (NOT the
    pilot's: another particle, another target, 3x longer): a drag held for 0.5 s
    (30 frames; --quick 15); error: the trajectory error over those frames (the
    pilot's metric); reference: velocity Verlet at 4096 substeps per frame. Hand-tuned: for every integrator the smallest
    substep count of SUBSTEP_GRID meeting the tolerance (bisection, the error
    being monotone in the substeps), cost = measured time per step x substeps.
    """
    from tissue.physics.autostep import ACCURACY_TOLERANCES, choose_step
    from tissue.physics.integrators import make_integrator
    from tissue.scene import resolve_scene
    from tissue.simulation import Simulation

    scene = resolve_scene("heart")
    sim = Simulation(scene)
    model = sim.model
    frame_dt = 1.0 / scene.playback.fps
    frames = 15 if quick else 30
    control = _drag_transient(model, frames)
    ref_sub = 2048 if quick else 4096
    from tissue.physics.autostep import _run

    ref_x = _run(model, make_integrator("verlet", model), model.initial_state(), control,
                 frame_dt / ref_sub, ref_sub, frames)  # reference trajectory (frames, N, 3)
    rows = []
    levels = AUTOSTEP_LEVELS
    cache = {}

    def err_of(name, n):
        if (name, n) not in cache:
            cache[(name, n)] = _transient_error(model, name, n, frame_dt, frames, control, ref_x)
        return cache[(name, n)]

    # one time-per-step figure per integrator, measured side by side (noise-robust)
    per_step = {}
    st = model.initial_state()
    meds = side_by_side({name: _step_fn(make_integrator(name, model), st, control, frame_dt / 64)
                         for name in INTEGRATOR_NAMES},
                        rounds=5, block_s=0.02)  # fmt: skip
    per_step.update(meds)
    for level in levels:
        tol = ACCURACY_TOLERANCES[level]
        it = scene.interaction
        choice = choose_step(model, level, frame_dt, interaction=(it.drag_stiffness, it.drag_damping, it.max_force))
        auto_err, _ = err_of(choice.integrator, choice.substeps)
        auto_cost = per_step[choice.integrator] * choice.substeps
        best = None
        hand = []
        # cheapest per step first; a setting costing more than the best found so far cannot win,
        # so the grid is cut there (keeps the search short)
        for name in sorted(INTEGRATOR_NAMES, key=lambda k: per_step[k]):
            grid = [n for n in SUBSTEP_GRID if best is None or per_step[name] * n < best[2]]
            lo, hi = 0, len(grid) - 1
            if not grid or err_of(name, grid[hi])[0] > tol:
                hand.append({"integrator": name, "substeps": None, "meets": False,
                             "note": "no cheaper setting meets the tolerance"})
                continue
            while lo < hi:
                mid = (lo + hi) // 2
                if err_of(name, grid[mid])[0] <= tol:
                    hi = mid
                else:
                    lo = mid + 1
            n = grid[lo]
            cost = per_step[name] * n
            hand.append({"integrator": name, "substeps": n, "error": err_of(name, n)[0],
                         "frame_us": cost * 1e6, "meets": True})  # fmt: skip
            if best is None or cost < best[2]:
                best = (name, n, cost)
        row = {"accuracy": level, "tolerance": tol, "auto_integrator": choice.integrator,
               "auto_substeps": choice.substeps, "auto_est_error": choice.est_error,
               "auto_error": auto_err, "auto_meets": bool(auto_err <= tol),
               "auto_frame_us": auto_cost * 1e6, "choose_ms": choice.choose_ms, "hand": hand}  # fmt: skip
        if best is not None:
            row.update({"hand_integrator": best[0], "hand_substeps": best[1], "hand_frame_us": best[2] * 1e6,
                        "cost_ratio": auto_cost / best[2]})
        rows.append(row)
        log(f"autostep {level} (tol {tol:g}): auto {choice.integrator} x{choice.substeps} "
            f"err {auto_err:.2g} {auto_cost * 1e6:.0f} us/frame; hand "
            + (f"{best[0]} x{best[1]} {best[2] * 1e6:.0f} us/frame, ratio {auto_cost / best[2]:.2f}"
               if best else "none meets"))  # fmt: skip
    return rows


# ----------------------------------------------------------------------------- stability
def growth_rate(model, integrator, dt, steps=1500, seed=0, amp=1e-6):
    """Asymptotic log-amplification per step of the linearised step map at rest (1/step).

    A tiny random position perturbation (size ``amp`` so the model stays linear) is
    stepped ``steps`` times and renormalised every 25 steps (power iteration of the
    step map); the rate is the mean log growth of the energy norm over the second half.
    > 0: unstable; a diverged (non-finite) run counts as +inf.
    """
    from tissue.physics.forces import force_jacobians
    from tissue.physics.integrators import make_integrator
    from tissue.physics.stability import SimulationDiverged

    rng = np.random.default_rng(seed)
    integ = make_integrator(integrator, model)
    a = model.initial_state()
    Kx, _ = force_jacobians(model, a)
    K = (-Kx).tocsr()
    m3 = np.repeat(model.mass, 3)
    a.x += amp * rng.standard_normal(a.x.shape)
    model.apply_fixed(a)
    b = a.copy()

    def size(st):
        # energy norm sqrt(v^T M v + dx^T K dx): constant for an undamped linear oscillation,
        # so slow modes do not fake a growth over a short run
        dx = (st.x - model.rest).reshape(-1)
        vv = st.v.reshape(-1)
        return math.sqrt(max(float(vv @ (m3 * vv)) + float(dx @ (K @ dx)), 0.0))

    logs = []
    n0 = size(a)
    try:
        with np.errstate(all="ignore"):
            for k in range(1, steps + 1):
                integ.step(a, b, None, dt)
                a, b = b, a
                if k % 25 == 0:
                    n1 = size(a)
                    if not (math.isfinite(n1) and n1 > 0):
                        return float("inf")
                    logs.append(math.log(n1 / n0) / 25.0)
                    scale = amp / n1
                    a.x[:] = model.rest + (a.x - model.rest) * scale
                    a.v *= scale
                    n0 = size(a)
    except SimulationDiverged:
        return float("inf")
    tail = logs[len(logs) // 2:]
    return float(np.mean(tail)) if tail else 0.0


def measured_dt_limit(model, integrator="symplectic", steps=1500, lo=None, hi=None, iters=14, seed=0,
                      tol=1e-3):  # fmt: skip
    """Largest dt whose linearised step map does not grow (bisection on :func:`growth_rate`).

    Stable: asymptotic growth rate <= ``tol`` per step. The leapfrog schemes jump from
    ~0 (their modified energy oscillates: |rate| < 1e-3) to > 0.2 just past the limit,
    so the default tol = 1e-3 is sharp; the article's scheme grows slowly near its
    limit: use tol ~ 1e-6 and ~4000 steps there. Returns the midpoint of the final bracket (s).
    """
    from tissue.physics.stability import critical_dt

    guess = critical_dt(model, method="power")
    if not math.isfinite(guess):
        guess = 1.0
    lo = 0.5 * guess if lo is None else lo
    hi = 2.0 * guess if hi is None else hi

    def stable(dt):
        return growth_rate(model, integrator, dt, steps, seed) <= tol

    while not stable(lo) and lo > 1e-12:
        hi = lo
        lo *= 0.5
    while stable(hi) and hi < 1e6:
        lo = hi
        hi *= 2.0
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        if stable(mid):
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def _plane_model(N=8, k=1.0, mass=1.0, c=0.0, gamma=0.0, law="linear", virtual=None, fixed="corners",
                 lattice=None, families=("structural", "shear", "bending", "reinforcing"), h=0.0):  # fmt: skip
    from tissue.physics.model import build_model
    from tissue.physics.params import FamilyParams, PhysicsParams, VirtualParams

    fams = {name: FamilyParams(enabled=name in families, k=k, c=c, law=law, h=h)
            for name in ("structural", "shear", "bending", "reinforcing")}
    vp = VirtualParams(enabled=False) if virtual is None else VirtualParams(**virtual)
    if lattice is None:
        i, j = np.meshgrid(np.arange(N, dtype=float), np.arange(N, dtype=float), indexing="ij")
        lattice = np.stack([i, j, 0.05 * np.sin(i) * np.cos(j)], -1)
    return build_model(lattice, PhysicsParams(families=fams, virtual=vp, mass=mass, fixed=fixed,
                                              global_damping=gamma))


def _run_guarded(model, integrator, dt, steps, control=None, bound=None):
    """Run ``steps`` requested steps of dt through GuardedStepper (guard_step + re-guard on
    divergence); outcome dict: bounded | auto-<action> | refused | FAIL."""
    from tissue.physics.autostep import GuardedStepper
    from tissue.physics.stability import SimulationDiverged

    stepper = GuardedStepper(model, integrator, dt)
    first = stepper.decision
    a = model.initial_state()
    rng = np.random.default_rng(1)
    a.x += 1e-3 * rng.standard_normal(a.x.shape)
    model.apply_fixed(a)
    bound = stepper.bound if bound is None else bound  # the runaway criterion (as tissue.simulation)
    t0 = time.perf_counter()
    worst = 0.0
    k = 0
    try:
        for k in range(steps):
            a = stepper.advance(a, control)
            if k % 8 == 0 or k == steps - 1:
                worst = max(worst, float(np.abs(a.x - model.rest).max()))
                if not (math.isfinite(worst) and worst <= bound):
                    break
    except SimulationDiverged as exc:  # accepted up front, diverged mid-run (stopped cleanly)
        return {"outcome": "diverged", "message": str(exc), "finite": True, "steps_done": k,
                "seconds": time.perf_counter() - t0}
    finite = bool(a.is_finite())
    ok = finite and worst <= bound
    d = stepper.decision
    action = first.action if stepper.regards == 0 else "re-guarded"
    outcome = ("bounded" if action == "ok" else "auto-" + action) if ok else "FAIL"
    msg = first.message + ("; " + "; ".join(stepper.messages[-2:]) if stepper.messages else "")
    return {"outcome": outcome, "integrator": d.integrator, "dt": d.dt, "substeps": d.substeps,
            "finite": finite, "max_deviation": worst, "bound": bound, "message": msg,
            "regards": stepper.regards, "seconds": time.perf_counter() - t0}  # fmt: skip


def _refused(fn):
    try:
        fn()
    except (TissueError, ParameterError, SceneError, DataError) as exc:
        return {"outcome": "refused", "message": str(exc), "finite": True}
    return {"outcome": "FAIL", "message": "accepted a value that should be refused", "finite": True}


def stability_matrix(quick: bool = False, log=print) -> list:
    """The stability matrix (issue 5). Every row: {"case", "outcome", ...}; outcome is
    ``bounded`` | ``auto-substepped`` | ``auto-implicit`` | ``auto-symplectic`` |
    ``auto-re-guarded`` (a step diverged under load and was redone with more substeps /
    implicit) | ``refused`` (refused up front: the input was rejected) | ``diverged`` (accepted,
    then a step diverged mid-run after ``steps_done`` steps and the run stopped cleanly with a
    finite state) | ``FAIL`` (never expected). ``quick``: the CI subset (small lattices, fewer steps)."""
    rows = []
    steps = 100 if quick else 400
    N = 6 if quick else 10

    def add(case, res, **extra):
        res = {"case": case, **extra, **res}
        rows.append(res)
        log(f"  {case}: {res['outcome']} ({res.get('message', '')[:100]})")

    # stiffness x dt x mass, symplectic Euler (the default scene's scheme)
    ks = (1e-3, 1.0, 1e3, 1e6)
    dts = (1e-5, 1e-3, 0.5) if not quick else (1e-3, 0.5)
    masses = (1e-3, 1.0, 1e3) if not quick else (1e-3, 1e3)
    for k in ks:
        for dt in dts:
            for mass in masses:
                if quick and dt == 1e-3 and mass != 1e-3:
                    continue
                model = _plane_model(N, k=k, mass=mass, c=0.01 * k, gamma=0.1)
                add(f"k={k:g} dt={dt:g} m={mass:g}", _run_guarded(model, "symplectic", dt, steps // 4),
                    k=k, dt_requested=dt, mass=mass)  # fmt: skip
    # integrators at a too-large dt
    for integ in ("explicit", "verlet", "implicit"):
        model = _plane_model(N, k=1e3, mass=1.0, c=1.0, gamma=0.5)
        add(f"{integ} k=1e3 dt=0.05", _run_guarded(model, integ, 0.05, steps // 4), integrator_requested=integ)
    # large forces
    for F in (1e3, 1e6):
        for law in LAW_NAMES:
            model = _plane_model(N, k=10.0, mass=1.0, c=0.5, gamma=1.0, law=law,
                                 h={"linear": 0.0, "dynamic": 5.0, "exponential": 0.5}[law])
            from tissue.physics.equilibrium import static_solve
            from tissue.physics.state import Control

            f = np.zeros((model.n, 3))
            f[model.n // 2 + N // 2, 2] = F
            control = Control(forces=f)
            try:
                with np.errstate(all="ignore"):
                    st = static_solve(model, model.initial_state(), control, tol=1e-6 * F, max_iter=100)
                static_dev = float(np.abs(st.state.x - model.rest).max()) if st.converged else float("nan")
            except TissueError:
                static_dev = float("nan")
            res = _run_guarded(model, "symplectic", 1e-3, steps, control)
            add(f"force {F:g} law={law}", res, static_deviation=static_dev,
                overshoot=res.get("max_deviation", float("nan")) / static_dev)  # fmt: skip
    # damping extremes
    add("zero damping symplectic", _run_guarded(_plane_model(N, k=10.0, c=0.0, gamma=0.0), "symplectic", 0.05, steps))
    add("zero damping article explicit", _run_guarded(_plane_model(N, k=10.0, c=0.0, gamma=0.0), "explicit", 0.01, steps))
    add("huge damping c=1e6", _run_guarded(_plane_model(N, k=10.0, c=1e6, gamma=0.0), "symplectic", 1e-3, steps // 4))
    add("huge global damping 1e6", _run_guarded(_plane_model(N, k=10.0, gamma=1e6), "verlet", 1e-3, steps // 4))
    # degenerate geometry
    i, j = np.meshgrid(np.arange(N, dtype=float), np.arange(N, dtype=float), indexing="ij")
    lat = np.stack([i, j, np.zeros_like(i)], -1)
    lat[1, 1] = lat[1, 2]  # two coincident particles: zero-length springs
    from tissue.physics.state import Control

    f = np.zeros((N * N, 3))
    f[N + 1] = (0.0, 0.0, 1.0)
    add("zero-length springs", _run_guarded(_plane_model(lattice=lat, k=10.0, c=0.1, gamma=0.5),
                                            "symplectic", 1e-2, steps, Control(forces=f)))  # fmt: skip
    lat0 = np.zeros((N, N, 3))
    add("all particles coincident", _run_guarded(_plane_model(lattice=lat0 + 1.0, k=10.0, c=0.1, gamma=0.5),
                                                 "symplectic", 1e-2, steps, Control(forces=f), bound=1e3))  # fmt: skip
    # h3 near l = 0 (steep ramp): virtual springs only
    for eps in (1e-2, 1e-6):
        model = _plane_model(N, k=1.0, c=0.1, gamma=0.5,
                             virtual={"creep": (0.0, 1.0, 5.0), "relax": (0.0, 1.0, 5.0), "c": 0.1, "eps": eps})
        add(f"h3=5 eps={eps:g}", _run_guarded(model, "symplectic", 1e-2, steps), eps=eps)
    # geometry operators: single patches up to 12 x 12
    from tissue.geometry.operators import surface_operator

    for m in (3, 4, 6, 8, 10, 12) if not quick else (3, 8, 12):
        for method in ("auto", "bezier"):
            try:
                op = surface_operator(m, m, 64, 64, method)
                W = op.W.toarray() if hasattr(op.W, "toarray") else np.asarray(op.W)
                leb = float(np.abs(W).sum(axis=1).max())
                rng = np.random.default_rng(m)
                D = rng.standard_normal((m, m, 3))
                S = op.apply(D)
                finite = bool(np.isfinite(S).all())
                res = {"outcome": "bounded" if finite else "FAIL", "finite": finite,
                       "message": f"{op.method}: max |W| row sum (Lebesgue, data amplification) {leb:.3g}",
                       "lebesgue": leb, "operator": op.method}  # fmt: skip
            except TissueError as exc:
                res = {"outcome": "refused", "message": str(exc), "finite": True}
            add(f"patch {m}x{m} {method}", res)
    # NaN / inf in data and inputs
    from tissue.data.loaders import validate_frames
    from tissue.physics.model import build_model
    from tissue.physics.params import default_params

    bad = np.zeros((2, 3, 3, 3))
    bad[1, 1, 1, 2] = np.nan
    add("NaN in data frames", _refused(lambda: validate_frames(bad, "bench")))
    bad2 = np.zeros((1, 3, 3, 3))
    bad2[0, 0, 0, 0] = np.inf
    add("inf in data frames", _refused(lambda: validate_frames(bad2, "bench")))
    lat_nan = lat.copy()
    lat_nan[2, 2, 0] = np.nan
    add("NaN rest lattice", _refused(lambda: build_model(lat_nan, default_params())))
    nan_mass = default_params()
    nan_mass.mass = float("nan")
    add("NaN mass", _refused(lambda: build_model(lat, nan_mass)))
    add("negative stiffness", _refused(lambda: _plane_model(N, k=-1.0)))
    add("dt = inf", _refused(lambda: _run_guarded(_plane_model(N), "symplectic", float("inf"), 1)))
    from tissue.scene import resolve_scene
    from tissue.simulation import Simulation

    sim = Simulation(resolve_scene("heart"))
    add("NaN load via Simulation.set_load", _refused(lambda: sim.set_load(5, [0.0, float("nan"), 0.0])))
    add("inf drag point", _refused(lambda: sim.begin_drag("x", [np.inf, 0.0, 0.0])))
    add("NaN dt in scene", _refused(lambda: sim.update_params({"physics": {"dt": float("nan")}})))
    return rows


def dt_limit_table(quick: bool = False, log=print) -> list:
    """Predicted (2 / sqrt(lambda_max(M^-1 K)), power iteration and Gershgorin) vs measured
    (bisection) explicit limits of symplectic Euler on undamped models; ratio measured/predicted."""
    from tissue.physics.autostep import damped_critical_dt
    from tissue.physics.stability import critical_dt

    cases = [("4x4 k=1 m=1", dict(N=4)), ("8x8 k=1 m=1", dict(N=8)),
             ("8x8 k=1e4 m=1e-2", dict(N=8, k=1e4, mass=1e-2)),
             ("8x8 dynamic h=5 (at rest)", dict(N=8, law="dynamic", h=5.0)),
             ("8x8 structural only", dict(N=8, families=("structural",))),
             ("8x8 + virtual", dict(N=8, virtual={"creep": (0.0, 3.0, 0.0), "relax": (0.0, 3.0, 0.0), "c": 0.0}))]
    if not quick:
        cases += [("16x16 k=1 m=1", dict(N=16)), ("16x16 k=1e6 m=1e3", dict(N=16, k=1e6, mass=1e3)),
                  ("8x8 damped c=0.05 gamma=0.2", dict(N=8, c=0.05, gamma=0.2))]
    rows = []
    for name, kw in cases:
        model = _plane_model(**kw)
        pred_power = critical_dt(model, method="power", iterations=200)
        pred_gersh = critical_dt(model, method="gershgorin")
        pred_damped = damped_critical_dt(model, iterations=200)[0]
        meas = measured_dt_limit(model, steps=800 if quick else 1500, iters=10 if quick else 14)
        damped = kw.get("c", 0.0) > 0 or kw.get("gamma", 0.0) > 0
        pred = pred_damped if damped else pred_power
        row = {"case": name, "predicted_power": pred_power, "predicted_gershgorin": pred_gersh,
               "predicted_damped": pred_damped, "measured": meas, "ratio": meas / pred,
               "within_10pct": bool(abs(meas / pred - 1.0) <= 0.10)}  # fmt: skip
        rows.append(row)
        log(f"  dt limit {name}: predicted {pred:.4g} (gershgorin {pred_gersh:.4g}), measured {meas:.4g}, "
            f"ratio {meas / pred:.3f}")
    return rows


# ----------------------------------------------------------------------------- plots
def _finish_axis(ax, ticks, xlabel: str, ylabel: str, title: str) -> None:
    """Log-log axis of a bench plot: the measured sizes as ticks, labels, grid, legend."""
    ax.set_xticks(ticks, [str(t) for t in ticks])
    ax.minorticks_off()
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)


def _plots(result: dict, plot_dir: Path) -> list:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plot_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    ax = axes[0]
    for be in sorted({r["backend"] for r in result["explicit"]}):
        rs = [r for r in result["explicit"] if r["backend"] == be]
        ax.loglog([r["n"] for r in rs], [r["median_us"] for r in rs], "o-", label=f"explicit {be}")
    for be in sorted({r["backend"] for r in result["implicit"]}):
        rs = [r for r in result["implicit"] if r["backend"] == be]
        ax.loglog([r["n"] for r in rs], [r["median_us"] for r in rs], "s--", label=f"implicit {be}")
    fl = result.get("floor")
    if fl:
        ax.loglog([fl["n"]], [fl["floor_us"]], "k*", ms=12, label="memory-traffic floor")
    _finish_axis(ax, sorted({r["n"] for r in result["explicit"]}), "lattice N (N x N particles)",
                 "median time per step (us)", "one step, median of interleaved rounds")
    ax = axes[1]
    for k, data in enumerate(sorted({r["data"] for r in result["geometry"]})):
        for meth, style in (("naive", "o-"), ("operator", "s--"), ("W-product", "^:")):
            rs = [r for r in result["geometry"] if r["data"] == data and r["method"] == meth]
            if rs:
                ax.loglog([r["r"] for r in rs], [r["median_us"] for r in rs], style, color=f"C{k}",
                          label=f"{data} {meth}")  # fmt: skip
    _finish_axis(ax, sorted({r["r"] for r in result["geometry"]}), "display resolution R (R x R)",
                 "median time per frame (us)", "surface per frame: naive vs operator (factors / one W product)")
    fig.tight_layout()
    p = plot_dir / "bench_speed.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)
    if result.get("frame"):
        fig, ax = plt.subplots(figsize=(7, 4))
        phases = ["drag", "substeps", "surface", "payload", "frame_total"]
        bes = sorted({r["backend"] for r in result["frame"] if r["phase"] in phases})
        w = 0.8 / max(len(bes), 1)
        for k, be in enumerate(bes):
            vals = [next(r["median_us"] for r in result["frame"] if r["phase"] == ph and r["backend"] == be)
                    for ph in phases]
            ax.bar(np.arange(len(phases)) + k * w, vals, w, label=be)
        ax.set_xticks(np.arange(len(phases)) + 0.4 - w / 2, phases)
        ax.set_yscale("log")
        ax.set_ylabel("median us")
        ax.set_title("interactive frame: 32x32 physics, 64x64 display, 16 substeps, drag")
        ax.legend()
        fig.tight_layout()
        p = plot_dir / "bench_frame.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)
    return paths


# ----------------------------------------------------------------------------- main
_TABLE_BACKENDS = ("numpy", "numba", "numba-pairs", "numba-prange")


def _table(result: dict) -> str:
    lines = ["explicit step (symplectic), median us:",
             f"  {'N':>4} {'springs':>8} " + " ".join(f"{b:>13}" for b in _TABLE_BACKENDS)
             + "  speedup(best)"]  # fmt: skip
    for N in sorted({r["n"] for r in result["explicit"]}):
        rs = {r["backend"]: r for r in result["explicit"] if r["n"] == N}
        vals = " ".join(f"{rs[b]['median_us']:13.0f}" if b in rs else f"{'-':>13}"
                        for b in _TABLE_BACKENDS)  # fmt: skip
        best = max(r["speedup"] for b, r in rs.items() if b != "numpy") if len(rs) > 1 else 1.0
        lines.append(f"  {N:>4} {rs['numpy']['springs']:>8} {vals}  {best:6.1f}x")
    if result.get("floor"):
        fl = result["floor"]
        lines.append(f"floor N={fl['n']}: {fl.get('arithmetic', '')}; numba step {fl.get('numba_us', float('nan')):.0f} us"
                     f" = {fl.get('ratio', float('nan')):.2f} x floor (median of paired rounds; the first step"
                     f" after the copy: {fl.get('ratio_cold', float('nan')):.2f} x)")
    lines.append("implicit step (CG), median us:")
    for N in sorted({r["n"] for r in result["implicit"]}):
        rs = {r["backend"]: r for r in result["implicit"] if r["n"] == N}
        lines.append(f"  {N:>4} " + ", ".join(f"{b} {r['median_us']:.0f} ({r['cg_iterations']} it)"
                                               for b, r in rs.items()))
    return "\n".join(lines)


def run_bench(quick: bool = False, stability: bool = False, log=print) -> dict:
    """All bench parts; returns the JSON-serialisable result."""
    from tissue.physics import fast

    t0 = time.perf_counter()
    sizes = QUICK_SIZES if quick else FULL_SIZES
    result = {"quick": bool(quick), "machine": {"cpus": os.cpu_count(), "numba_threads": _numba_threads(),
              "numba": fast.NUMBA_AVAILABLE, "load_avg": list(os.getloadavg())}}  # fmt: skip
    if fast.NUMBA_AVAILABLE:
        result["numba_warmup_s"] = fast.warmup()
    timings = result["part_seconds"] = {}

    def part(name, fn):
        t = time.perf_counter()
        result[name] = fn()
        timings[name] = time.perf_counter() - t

    part("explicit", lambda: bench_explicit(sizes, rounds=5 if quick else 7, log=log,
                                            prange_sizes=(max(sizes),) if quick else None))
    part("floor", lambda: bench_floor(max(sizes), result["explicit"], rounds=15, log=log))
    part("implicit", lambda: bench_implicit(sizes if not quick else (16, 32), rounds=3 if quick else 5, log=log))
    part("geometry", lambda: bench_geometry(quick, log=log))
    part("frame", lambda: bench_frame(rounds=5 if quick else 7, log=log))
    part("startup", lambda: bench_startup(repeats=1 if quick else 3, log=log))
    part("scene_cost", lambda: bench_scene_cost(N=32 if quick else 64, rounds=5, log=log))
    part("autostep", lambda: bench_autostep(quick, log=log))
    if stability:
        log("stability matrix:")
        part("stability", lambda: stability_matrix(quick=False, log=log))
        log("dt limits:")
        part("dt_limits", lambda: dt_limit_table(quick=False, log=log))
    log("part seconds: " + ", ".join(f"{k} {v:.1f}" for k, v in timings.items()))
    result["elapsed_s"] = time.perf_counter() - t0
    return result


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


def main(quick: bool = False, json_path=None, plot_dir=None, stability: bool = False) -> int:
    """``tissue bench``: run, write the JSON (file or stdout), plots; exit code 0 (1 if a
    stability case FAILed)."""

    def log(msg):
        print(msg, file=sys.stderr if json_path is None else sys.stdout, flush=True)

    result = jsonable(run_bench(quick=quick, stability=stability, log=log))
    log(_table(result))
    text = json.dumps(result, indent=1)
    if json_path is None:
        print(text)
    else:
        Path(json_path).write_text(text)
        log(f"wrote {json_path}")
    if plot_dir is not None:
        for p in _plots(result, Path(plot_dir)):
            log(f"wrote {p}")
    fails = [r for r in result.get("stability", []) if r.get("outcome") == "FAIL"]
    bad_dt = [r for r in result.get("dt_limits", []) if not r.get("within_10pct")]
    if fails or bad_dt:
        log(f"stability: {len(fails)} FAIL case(s), {len(bad_dt)} dt limit(s) off by more than 10 %")
        return 1
    return 0
