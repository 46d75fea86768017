"""``tissue bench`` application parts: one interactive frame split into phases, fresh-process
start-up to the first frame, and what a scene costs with parts of the model switched off
(microseconds / seconds, medians)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np

from tissue.errors import TissueError
from tissue_tools.bench.common import bench_model, side_by_side, step_fn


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
        target = sim.interaction.grab("bench").force.target.copy()

        def drag_phase(sim=sim, target=target, be=be):
            sim.move_drag("bench", target)
            control = sim.control()
            if be == "numba":  # the kernel's force accumulator is SoA, (3, N)
                sim.integrator._fast._add_drags(sim.state.x, sim.state.v, control, np.zeros((3, sim.model.n)))
            else:
                out = np.zeros_like(sim.state.x)
                for d in control.all_drags():
                    drag_forces(sim.state.x, sim.state.v, d.indices, d.weights, d.offsets, d.target,
                                d.stiffness, d.damping, d.max_force, out)  # fmt: skip

        def substeps_phase(sim=sim, sub=sub):
            sim.substeps(sub)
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


def _substep_runs(n: int, substeps: int) -> tuple[dict, dict]:
    """The two contenders of :func:`bench_substep_batch` at N x N, each on a simulation of
    its own, and the dict each writes its end state's positions to."""
    ends: dict = {}

    def run(mode: str):
        sim = _frame_sim("numba", physics=(n, n), substeps=substeps)
        st = sim.stepper
        kern = st.integrator._fast
        if mode == "batch" and not kern.parallel:  # one compiled call (compiled here, not later)
            if not kern.compile_fused(st.integrator.name, st.state, st._scratch):
                raise RuntimeError(f"the fused substeps do not apply to {st.integrator.name}")
        kern.fuse = mode == "batch"

        def frame():
            control, dt = sim.control(), sim.scene.physics.dt
            if mode != "each":
                _done, st.state, st._scratch = st.integrator.steps(st.state, st._scratch, control,
                                                                   dt, substeps)
            else:
                a, b = st.state, st._scratch
                for _ in range(substeps):
                    st.integrator.step(a, b, control, dt)
                    a, b = b, a
                st.state, st._scratch = a, b
            ends[mode] = st.state.x.copy()
            sim.state.x[:] = sim.model.rest  # stay near the same state every call
            sim.state.v[:] = 0.0

        return frame

    return {mode: run(mode) for mode in ("batch", "stages", "each")}, ends


def bench_substep_batch(sizes=(16, 32), substeps: int = 16, rounds: int = 7, log=print):
    """A frame's substeps in one :meth:`Integrator.steps` call, as one compiled call of every
    substep ("batch": :mod:`tissue.physics.fast.serial` on the serial passes) and dispatched a
    stage at a time ("stages"), beside ``substeps`` calls of :meth:`Integrator.step`
    ("each"), on the heart scene at N x N physics with a drag, the compiled backend: rows
    {"n", "mode", "median_us" (CPU time of a frame's substeps), "per_substep_us",
    "substeps", "same_state" (the three ended bit for bit in the same positions)}."""
    from tissue.physics import fast

    if not fast.NUMBA_AVAILABLE:
        return []
    rows = []
    for n in sizes:
        fns, ends = _substep_runs(n, substeps)
        cpu: dict = {}
        side_by_side(fns, rounds=rounds, block_s=0.02, cpu=cpu)
        same = bool(np.array_equal(ends["batch"], ends["each"]) and np.array_equal(ends["stages"], ends["each"]))
        for mode in ("batch", "stages", "each"):
            rows.append({"n": n, "mode": mode, "median_us": cpu[mode] * 1e6,
                         "per_substep_us": cpu[mode] * 1e6 / substeps, "substeps": substeps,
                         "same_state": same})
        log(f"substep batch N={n}: {cpu['batch'] * 1e6:.0f} us per frame's {substeps} substeps "
            f"in one compiled call, {cpu['stages'] * 1e6:.0f} us a stage at a time "
            f"({cpu['stages'] / cpu['batch']:.2f}x), {cpu['each'] * 1e6:.0f} us one call each "
            f"({cpu['each'] / cpu['batch']:.2f}x), same state: {same}")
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
            fns[(case, be)] = step_fn(make_integrator("symplectic", model, backend=be), state, None, 1e-4)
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
                     "physics_active": bool(sim.physics_active)})  # fmt: skip
    log("scene cost: " + "; ".join(f"{r['case']}/{r['backend']} {r['median_us']:.0f} us" for r in rows))
    return rows


if __name__ == "__main__":  # python -m tissue_tools.bench.frame: the substep_batch part alone
    print(json.dumps({"command": "python -m tissue_tools.bench.frame",
                      "load_avg": list(os.getloadavg()),
                      "rows": bench_substep_batch(rounds=15, log=lambda m: print(
                          m, file=sys.stderr, flush=True))}, indent=1))
