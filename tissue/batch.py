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


def _progress(done: int, total: int, residual: float, stream=sys.stderr) -> None:
    width = 30
    frac = min(1.0, done / total) if total else 1.0
    bar = "#" * int(frac * width)
    stream.write(f"\r[{bar:<{width}}] {done}/{total} steps  residual {residual:.3e}")
    stream.flush()


def run_batch(spec: str, steps: int | None = None, until_equilibrium: bool = False,
              tol: float = 1e-6, max_steps: int = 1_000_000, progress: bool = False) -> dict:
    """Run a scene in batch and return a JSON-ready summary.

    Returns ``{"scene", "steps", "time", "residual", "max_speed", "converged",
    "wall_seconds", "positions"}`` with positions (N, 3) as nested lists.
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
    converged = False
    t0 = time.perf_counter()
    while done < total:
        n = min(chunk, total - done)
        out = sim.step(n)
        done += out["steps"]
        if sim.message:
            break
        speed = float(np.abs(sim.state.v).max(initial=0.0))
        if until_equilibrium and out["residual"] < tol and speed < tol:
            converged = True
            break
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
        sim.step(steps)
    return [str(p) for p in sim.export(out)]
