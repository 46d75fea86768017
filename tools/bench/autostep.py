"""``tissue bench`` autostep part: the automatic (integrator, substeps) choice vs the cheapest
hand-tuned setting meeting the same tolerance on a drag transient (errors relative, costs
microseconds per frame)."""

from __future__ import annotations

import time

import numpy as np

from tissue.names import ACCURACY_TOLERANCES, INTEGRATOR_NAMES
from tissue_tools.bench.common import side_by_side, step_fn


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
    from tissue.physics.integrators import make_integrator
    from tissue.physics.stability import SimulationDiverged
    from tissue.stepping.autostep import rel_error, run_frames

    integ = make_integrator(integrator, model, backend=backend)
    start = model.initial_state()
    t0 = time.perf_counter()
    try:
        with np.errstate(all="ignore"):
            traj = run_frames(model, integ, start, control, frame_dt / substeps, substeps, frames)
    except SimulationDiverged:
        return float("inf"), (time.perf_counter() - t0) / (substeps * frames)
    per = (time.perf_counter() - t0) / (substeps * frames)
    return rel_error(traj, ref_traj, start.x), per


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
    from tissue.physics.integrators import make_integrator
    from tissue.scene import resolve_scene
    from tissue.simulation import Simulation
    from tissue.stepping.autostep import ACCURACY_TOLERANCES, choose_step

    scene = resolve_scene("heart")
    sim = Simulation(scene)
    model = sim.model
    frame_dt = 1.0 / scene.playback.fps
    frames = 15 if quick else 30
    control = _drag_transient(model, frames)
    ref_sub = 2048 if quick else 4096
    from tissue.stepping.autostep import run_frames

    ref_x = run_frames(model, make_integrator("verlet", model), model.initial_state(), control,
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
    meds = side_by_side({name: step_fn(make_integrator(name, model), st, control, frame_dt / 64)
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
