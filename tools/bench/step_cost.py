"""``tissue bench`` part ``step_cost``: ns per particle-step of each integrator, measured beside
the work policy's table (:data:`tissue.stepping.budget.COST_NS`, via :func:`tissue.stepping.budget.cost_ns`).

The heart scene's model with an N x N physics lattice (its laws, damping, virtual springs,
fixed corners), a small random displacement, one step of 1/960 s from the same state
repeated (the compiled kernel, the thread choice as a user gets it) for at most ``seconds``
or 200 steps per integrator. Rows ``{"n", "integrator", "min_ns", "median_ns", "table_ns"}``:
the fastest and the median step over the particles, and the table's estimate. The table is
meant to be at or below ``min_ns`` on an idle machine (a lower bound: the policy refuses only
what even an idle machine cannot bound); ``python -m tissue_tools.bench.step_cost [N ...]``.
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np

__all__ = ["STEP_COST_SIZES", "bench_step_cost"]

STEP_COST_SIZES = (32, 128, 256)

INTEGRATORS = ("symplectic", "explicit", "verlet", "implicit")


def _heart_model(N: int):
    from tissue.physics.model import build_model
    from tissue.physics.params import physics_model_params
    from tissue.scene import resolve_scene
    from tissue.simulation import Simulation

    scene = resolve_scene("heart").model_copy(deep=True)
    scene.physics.lattice = (N, N)
    scene.playback.playing = False
    sim = Simulation(scene)
    return build_model(sim.model.lattice(sim.model.rest).copy(), physics_model_params(scene.physics))


def bench_step_cost(sizes=STEP_COST_SIZES, seconds: float = 1.0, log=print) -> list[dict]:
    """The rows above, one per (N, integrator)."""
    from tissue.physics.integrators import make_integrator
    from tissue.stepping.budget import cost_ns

    rows = []
    for N in sizes:
        model = _heart_model(N)
        state = model.initial_state()
        state.x += 1e-3 * np.random.default_rng(0).standard_normal(state.x.shape)
        model.apply_fixed(state)
        out = state.copy()
        for name in INTEGRATORS:
            integ = make_integrator(name, model)
            integ.step(state, out, None, 1.0 / 960.0)  # compile / load, thread-choice start
            ts, end = [], time.perf_counter() + seconds
            while time.perf_counter() < end and len(ts) < 200:
                t0 = time.perf_counter()
                integ.step(state, out, None, 1.0 / 960.0)
                ts.append(time.perf_counter() - t0)
            row = {"n": N, "integrator": name, "min_ns": min(ts) * 1e9 / model.n,
                   "median_ns": float(np.median(ts)) * 1e9 / model.n, "table_ns": cost_ns(name, model.n)}
            rows.append(row)
            log(f"step cost N={N} {name}: {row['min_ns']:.0f} ns (median {row['median_ns']:.0f}) per "
                f"particle-step; table {row['table_ns']:.0f}")
    return rows


if __name__ == "__main__":  # python -m tissue_tools.bench.step_cost [N ...]
    sizes = tuple(int(a) for a in sys.argv[1:]) or STEP_COST_SIZES
    print(json.dumps(bench_step_cost(sizes, log=lambda m: print(m, file=sys.stderr, flush=True)), indent=1))
