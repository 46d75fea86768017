"""Batch runs without a browser: ``tissue run`` and ``tissue export``.

A batch run holds playback still at the scene's start frame (the rest lattice
does not move) and steps the physics with the scene's constant loads:
``--steps N`` runs N steps, ``--until-equilibrium`` runs until the residual
``max |F|`` over free particles (force units) and the largest speed are both
below ``tol``.
"""

from __future__ import annotations

import sys
import time

import numpy as np

from tissue.errors import ParameterError
from tissue.simulation import Simulation, build_simulation

#: what a run or a sweep that starts (and stays) at equilibrium says
NOTHING_TO_DO = ("nothing to do, the tissue starts at equilibrium (the scene has no load: add "
                 "[[loads]] to it as the built-in heart-loaded does, or push it with "
                 "POST /api/forces in `tissue serve`)")


def _progress(done: int, total: int, residual: float, stream=sys.stderr) -> None:
    width = 30
    frac = min(1.0, done / total) if total else 1.0
    bar = "#" * int(frac * width)
    stream.write(f"\r[{bar:<{width}}] {done}/{total} steps  residual {residual:.3e}")
    stream.flush()


def _at_rest(sim: Simulation, tol: float, residual: float | None = None) -> bool:
    """Equilibrium test: the largest speed (length/s) and the residual max |F| over free
    particles (force units) both below ``tol`` (the residual is computed only when needed)."""
    if float(np.abs(sim.state.v).max(initial=0.0)) >= tol:
        return False
    return (sim.residual() if residual is None else residual) < tol


def run_batch(spec: str, steps: int | None = None, until_equilibrium: bool = False,
              tol: float = 1e-6, max_steps: int = 1_000_000, progress: bool = False) -> dict:
    """Run a scene in batch and return a JSON-ready summary.

    Returns ``{"scene", "steps", "time", "residual", "max_speed", "converged",
    "wall_seconds", "positions"}`` with positions (N, 3) as nested lists; with
    ``until_equilibrium``, ``steps`` is the exact number of steps to the first state at
    rest (0 for a scene that starts at rest).
    """
    if steps is not None and steps < 0:
        raise ParameterError(f"--steps {steps}: expected >= 0")
    if max_steps < 1:
        raise ParameterError(f"--max-steps {max_steps}: expected >= 1")
    if not (np.isfinite(tol) and tol > 0):
        raise ParameterError(f"--tol {tol}: expected a positive number")
    sim: Simulation = build_simulation(spec)
    sim.set_playback(playing=False)
    total = steps if steps is not None else max_steps
    chunk = max(1, min(1000, total // 100 or 1))
    done = 0
    converged = until_equilibrium and _at_rest(sim, tol)  # a scene at rest runs 0 steps
    t0 = time.perf_counter()
    while done < total and not converged:
        n = min(chunk, total - done)
        before = sim.state.copy() if until_equilibrium else None
        out = sim.step(n, watchdog=False)  # a batch run has no frame to keep
        if sim.message:
            done += out["steps"]
            break
        if until_equilibrium and _at_rest(sim, tol, out["residual"]):
            # Converged inside this chunk: replay it from its start one step at a time (the
            # integration is deterministic) so that ``steps`` is the first step at rest.
            sim.state.copy_from(before)
            k = 0
            while k < n:
                sim.step(1, watchdog=False)
                k += 1
                if _at_rest(sim, tol):
                    break
            done += k
            converged = True
            break
        done += out["steps"]
        if progress:
            _progress(done, total, out["residual"])
    if progress:
        sys.stderr.write("\n")
    residual = sim.residual()
    return {
        "scene": sim.scene.name,
        "steps": done,
        "time": float(sim.state.t),
        "residual": residual,
        "max_speed": float(np.abs(sim.state.v).max(initial=0.0)),
        "converged": converged if until_equilibrium else residual < tol,
        "message": sim.message,
        "wall_seconds": time.perf_counter() - t0,
        "positions": sim.state.x.tolist(),
    }


def export_scene(spec: str, out: str, frame: int = 0, steps: int = 0) -> list[str]:
    """Export a scene's display surface at data frame ``frame`` after ``steps`` physics steps.

    Returns the files written."""
    sim = build_simulation(spec)
    sim.set_playback(playing=False, frame=frame)
    if steps:
        sim.step(steps, watchdog=False)
    return [str(p) for p in sim.export(out)]
