"""``tissue bench --peers`` part ``interactive``: the largest physics lattice that keeps 60 and
30 frames/s with the default scene's substeps, and what the frame budget does beyond it.

For each N the built-in heart scene with an N x N physics lattice (its own integrator, dt and
16 substeps per frame, a drag held on the centre so the physics runs every frame) advances
``frames`` frames of 1/60 s through :meth:`Simulation.advance` after two warm-up frames and the thread
choice's calibration (playback paused: the physics,
the display surface and the frame record, i.e. what the viewer's loop calls). Rows per
(N, variant): ``full_ms`` the median frame time with the frame budget off (all substeps),
``cpu_ms`` the median CPU time of those frames (the thread's), ``fps_full`` = 1000 /
full_ms; ``budget_ms`` / ``substeps_run`` / ``speed`` with the budget on
(:mod:`tissue.stepping.frame_budget`). Variants: ``float64`` and ``float32`` (physics.precision).
Works on older trees too (no precision, no frame budget: those rows are skipped), so the
same function measures the "before" of a checkout (``python -m tissue_tools.bench.interactive``).
"""

from __future__ import annotations

import json
import os
import sys

# run as a module (a checkout's "before"): one BLAS thread, as the tissue CLI sets it; with
# OpenBLAS's pool its spinning threads read as a busy core and the kernel's thread choice stays
# serial (measured, heart scene N = 256: 38 ms per frame instead of 24)
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

__all__ = ["INTERACTIVE_SIZES", "bench_interactive", "largest_interactive"]

INTERACTIVE_SIZES = (16, 32, 48, 64, 96, 128, 192, 256)


def _sim(N: int, precision: str):
    from tissue.scene import resolve_scene
    from tissue.simulation import Simulation

    scene = resolve_scene("heart").model_copy(deep=True)
    scene.physics.lattice = (N, N)
    if precision != "float64":
        scene.physics.precision = precision
    scene.playback.playing = False
    sim = Simulation(scene)
    centre = sim.model.rest[sim.model.n // 2 + N // 2]
    sim.begin_drag("bench", centre)
    sim.move_drag("bench", centre + np.array([0.0, 0.0, 1.0]))
    return sim


def _settle(sim, max_s: float = 3.0) -> None:
    """Advance frames until the physics kernel's thread choice has settled (at most ``max_s``
    seconds), as in a viewer after its first second: the choice's serial window and parallel
    trial take ~0.25 s of steps, longer than the two warm-up frames at large N."""
    import time

    choice = getattr(getattr(sim.integrator, "_fast", None), "choice", None)
    t0 = time.perf_counter()
    while choice is not None and choice.phase == "calibrating" and time.perf_counter() - t0 < max_s:
        sim.advance(1.0 / 60.0)


def _frames(sim, frames: int, cpu: list | None = None) -> list[float]:
    """``frames`` frames' ``frame_ms`` (wall ms); their CPU ms (``time.thread_time``: what a
    loaded machine's waits for a core leave out) appended to ``cpu`` when given."""
    import time

    out = []
    for _ in range(frames):
        c0 = time.thread_time()
        out.append(sim.advance(1.0 / 60.0).frame_ms)
        if cpu is not None:
            cpu.append(1e3 * (time.thread_time() - c0))
    return out


def bench_interactive(sizes=INTERACTIVE_SIZES, frames: int = 9, precisions=("float64", "float32"),
                      log=print) -> list[dict]:  # fmt: skip
    """Rows ``{"n", "precision", "substeps", "full_ms", "cpu_ms", "fps_full", "watchdog_cuts",
    "budget_ms", "fps_budget", "substeps_run", "speed"}`` (medians over ``frames`` frames after two warm-up
    frames; ``watchdog_cuts``: full-substep frames the watchdog cut, so ``full_ms`` is a lower
    bound there), or ``{"n", "precision", "refused"}`` for a scene the work policy refuses
    (:mod:`tissue.stepping.budget`): the bench never stops on one."""
    from tissue.errors import TissueError
    from tissue.scene import PhysicsSpec

    has_precision = "precision" in PhysicsSpec.model_fields
    rows = []
    for N in sizes:
        for prec in precisions:
            if prec != "float64" and not has_precision:
                continue
            try:
                sim = _sim(N, prec)
            except TissueError as exc:  # refused by the work policy (tissue.stepping.budget): a row, no crash
                rows.append({"n": N, "precision": prec, "refused": str(exc)})
                log(f"interactive N={N} {prec}: refused: {exc}")
                continue
            budget = getattr(sim, "frame_budget", None)
            if budget is not None:
                budget.enabled = False
            _frames(sim, 2)  # compile
            _settle(sim)
            cpu: list[float] = []
            full = float(np.median(_frames(sim, frames, cpu)))
            row = {"n": N, "precision": prec, "substeps": sim.step_setting.substeps, "full_ms": full,
                   "cpu_ms": float(np.median(cpu)), "fps_full": 1e3 / full,
                   "watchdog_cuts": sim.watchdog_cuts}  # fmt: skip
            if budget is not None:
                budget.enabled = True
                _frames(sim, 2)
                ms, runs = [], []
                for _ in range(frames):
                    info = sim.advance(1.0 / 60.0)
                    ms.append(info.frame_ms)
                    runs.append(sim.frame_budget.plan(sim.step_setting.integrator, sim.step_setting.substeps,
                                                      sim.step_setting.dt, sim.model)[0])  # fmt: skip
                row.update(budget_ms=float(np.median(ms)), fps_budget=1e3 / float(np.median(ms)),
                           substeps_run=int(np.median(runs)), speed=sim.frame_budget.speed,
                           note=sim.frame_budget.note)  # fmt: skip
            rows.append(row)
            log(f"interactive N={N} {prec}: {full:.1f} ms/frame = {1e3 / full:.0f} fps at "
                f"{row['substeps']} substeps" + (f"; with the budget {row['budget_ms']:.1f} ms, "
                f"{row['substeps_run']} substeps, speed {row['speed']:.2f}" if "budget_ms" in row else ""))
            if full > 400:  # the next size would take seconds per frame: stop here
                break
    return rows


def largest_interactive(rows, fps: float, precision: str = "float64") -> int | None:
    """The largest N whose full-substep frame rate is >= fps (None if none)."""
    ok = [r["n"] for r in rows if r["precision"] == precision and r.get("fps_full", 0.0) >= fps]
    return max(ok) if ok else None


if __name__ == "__main__":
    # python -m tissue_tools.bench.interactive [--frames F] [N ...]; on another checkout's
    # code: that checkout's python running this file (it imports only numpy and tissue)
    args = sys.argv[1:]
    nframes = 9
    if args[:1] == ["--frames"]:
        nframes, args = int(args[1]), args[2:]
    sizes = tuple(int(a) for a in args) or INTERACTIVE_SIZES
    res = bench_interactive(sizes, frames=nframes, log=lambda m: print(m, file=sys.stderr, flush=True))
    print(json.dumps({"rows": res, "largest_60fps": largest_interactive(res, 60),
                      "largest_30fps": largest_interactive(res, 30)}, indent=1))
