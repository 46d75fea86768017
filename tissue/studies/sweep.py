"""``tissue sweep``: a parameter study over the cartesian product of varied scene fields.

``--vary physics.structural.k=10:100:10`` gives 10, 20, ..., 100 (``start:stop:step``,
stop included); ``--vary physics.integrator=symplectic,verlet`` a list. Every
point of the product is one independent task (:func:`sweep_point`) carrying
only the scene's TOML text, the point's values and (when no varied field
changes it) the rest lattice, run by :func:`tissue.studies.runner.run_tasks`.

A point runs the scene's model from rest under the scene's constant loads with
its integrator and ``dt`` until the residual and the largest speed are below
``tol`` (or ``max_steps``). Metrics:

    equilibrium_error   max |F| over the free particles at the end (force units)
    max_displacement    max |x - rest| over the particles at the end (length units)
    wall_time           seconds of the run (excluding the model build)
    steps               integrator steps taken
    converged           the tolerance was met; diverged: the run blew up (metrics null)
"""

from __future__ import annotations

import csv
import io
import itertools
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from tissue.batch import NOTHING_TO_DO
from tissue.errors import ParameterError
from tissue.files import atomic_output, finite_json, write_file_text
from tissue.physics.equilibrium import run_to_equilibrium
from tissue.physics.stability import SimulationDiverged
from tissue.physics.state import Control
from tissue.scene import Scene, resolve_scene
from tissue.studies.runner import run_tasks, terminal_progress
from tissue.studies.scenes import (
    scene_from_toml,
    scene_model,
    scene_rest_lattice,
    scene_to_toml,
    scene_with,
)

__all__ = ["METRICS", "csv_output", "main", "parse_vary", "sweep", "sweep_point", "write_json"]

METRICS = ("equilibrium_error", "max_displacement", "wall_time", "steps", "converged")
#: varied fields that change the rest lattice (the worker then computes it itself)
REST_FIELDS = ("data.", "physics.lattice", "geometry.method", "playback.frame")
MAX_POINTS = 100_000


def _value(text: str):
    t = text.strip()
    if t.lower() in ("true", "false"):
        return t.lower() == "true"
    try:
        return int(t)
    except ValueError:
        pass
    try:
        return float(t)
    except ValueError:
        return t


def parse_vary(specs: list[str]) -> list[tuple[str, list]]:
    """``["a.b=1:3:1", "c=x,y"]`` -> ``[("a.b", [1, 2, 3]), ("c", ["x", "y"])]``."""
    out = []
    for spec in specs:
        path, sep, rhs = spec.partition("=")
        path = path.strip()
        if not sep or not path or not rhs.strip():
            raise ParameterError(f"--vary {spec}: expected FIELD=START:STOP:STEP or FIELD=A,B,...")
        if ":" in rhs:
            try:
                start, stop, step = (float(x) for x in rhs.split(":"))
            except ValueError:
                raise ParameterError(f"--vary {spec}: expected START:STOP:STEP numbers") from None
            if not (step > 0 and stop >= start and all(map(math.isfinite, (start, stop, step)))):
                raise ParameterError(f"--vary {spec}: expected STEP > 0 and STOP >= START")
            count = int(math.floor((stop - start) / step + 1e-9)) + 1
            if count > MAX_POINTS:
                raise ParameterError(f"--vary {spec}: {count} values, more than {MAX_POINTS}")
            vals = [start + i * step for i in range(count)]
            ints = all(float(x).is_integer() for x in (start, step))
            values = [int(round(v)) if ints else round(v, 12) for v in vals]
        else:
            values = [_value(v) for v in rhs.split(",") if v.strip()]
        if any(p == path for p, _ in out):
            raise ParameterError(f"--vary {path}: given twice")
        out.append((path, values))
    if not out:
        raise ParameterError("--vary: give at least one field to vary")
    return out


def _cell(v) -> str:
    """A table cell: numbers to 6 significant digits (never a cut string), '-' for none."""
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def _clean(x):
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def sweep_point(task: dict) -> dict:
    """One sweep point (a study task): ``{"scene": TOML, "values": {path: v}, "rest": lattice
    or None, "tol", "max_steps"}`` -> the values and the metrics."""
    scene = scene_with(scene_from_toml(task["scene"], "sweep scene"), task["values"],
                       source="--vary")
    rest = (np.asarray(task["rest"], dtype=np.float64) if task["rest"] is not None
            else scene_rest_lattice(scene))
    model = scene_model(scene, rest)
    forces = np.zeros((model.n, 3))
    for load in scene.loads:
        forces[load.particle] += load.force
    control = Control(forces=forces) if forces.any() else None
    ph = scene.physics
    out = dict(task["values"])
    try:
        res = run_to_equilibrium(model, model.initial_state(), control, integrator=ph.integrator,
                                 dt=ph.dt, tol=task["tol"], max_steps=task["max_steps"])
    except SimulationDiverged as exc:
        out.update({m: None for m in METRICS}, diverged=True, message=str(exc))
        return out
    x = res.state.x
    disp = np.sqrt(np.einsum("ij,ij->i", x - model.rest, x - model.rest))
    out.update(equilibrium_error=_clean(float(res.residual)),
               max_displacement=_clean(float(disp.max(initial=0.0))),
               wall_time=float(res.wall_time), steps=int(res.steps),
               converged=bool(res.converged), diverged=not np.isfinite(x).all())
    return out


def sweep(scene: Scene, vary: list[tuple[str, list]], scheduler: str | None = None,
          tol: float = 1e-6, max_steps: int = 100_000, workers: int | None = None,
          progress=None) -> dict:
    """Run every point of the product of ``vary``; returns ``{"scene", "vary", "metrics",
    "points" [in product order], "runner", "wall_time"}`` (JSON-ready, no NaN)."""
    if not (tol > 0 and math.isfinite(tol)):
        raise ParameterError(f"--tol {tol}: expected a positive number")
    if max_steps < 1:
        raise ParameterError(f"--max-steps {max_steps}: expected >= 1")
    t0 = time.perf_counter()
    paths = [p for p, _ in vary]
    combos = list(itertools.product(*(v for _, v in vary)))
    if len(combos) > MAX_POINTS:
        raise ParameterError(f"--vary: {len(combos)} points, more than {MAX_POINTS}")
    values = [dict(zip(paths, c, strict=True)) for c in combos]
    for v in values[:1] + values[-1:]:
        scene_with(scene, v, source="--vary")  # a bad field or value fails here, not in a worker
    rest = None
    if not any(p.startswith(REST_FIELDS) for p in paths):
        rest = scene_rest_lattice(scene).tolist()
    text = scene_to_toml(scene)
    tasks = [{"scene": text, "values": v, "rest": rest, "tol": tol, "max_steps": max_steps}
             for v in values]
    info: dict = {}
    points = run_tasks(sweep_point, tasks, scheduler=scheduler, workers=workers,
                       progress=progress, info=info)
    out = {"scene": scene.name, "vary": {p: v for p, v in vary}, "metrics": list(METRICS),
           "points": points, "runner": info, "wall_time": time.perf_counter() - t0}
    if points and all(pt.get("steps") == 0 for pt in points):  # every metric is then 0
        out["warnings"] = [f"{scene.name}: every point: {NOTHING_TO_DO}"]
    return out


def csv_output(json_path: str | None, csv_path: str | None) -> str | None:
    """Where ``tissue sweep`` writes its CSV: ``--csv``, else beside ``--json`` (same name,
    ``.csv``), else nowhere."""
    if csv_path:
        return csv_path
    if json_path and json_path != "-":
        return str(Path(json_path).with_suffix(".csv"))
    return None


def write_csv(result: dict, path: str) -> None:
    """One row per point: the varied fields, then the metrics (written atomically)."""
    cols = list(result["vary"]) + list(METRICS) + ["diverged"]
    buf = io.StringIO(newline="")
    w = csv.writer(buf)
    w.writerow(cols)
    for pt in result["points"]:
        w.writerow(["" if pt.get(c) is None else pt.get(c) for c in cols])
    write_file_text(path, buf.getvalue())


def plot_sweep(result: dict, path: str, metrics: list[str]) -> None:
    """One panel per metric against the first varied field, one line per other combination."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = list(result["vary"])
    first, others = paths[0], paths[1:]
    numeric = all(isinstance(v, int | float) and not isinstance(v, bool)
                  for v in result["vary"][first])
    fig, axes = plt.subplots(1, len(metrics), figsize=(4.5 * len(metrics), 3.8), squeeze=False)
    groups: dict = {}
    for pt in result["points"]:
        groups.setdefault(tuple(pt[o] for o in others), []).append(pt)
    for ax, metric in zip(axes[0], metrics, strict=True):
        for key, pts in groups.items():
            xs = [p[first] if numeric else str(p[first]) for p in pts]
            ys = [np.nan if p.get(metric) is None else float(p[metric]) for p in pts]
            label = ", ".join(f"{o.split('.')[-1]}={k}" for o, k in zip(others, key, strict=True))
            ax.plot(xs, ys, "o-", label=label or None)
        ax.set_xlabel(first)
        ax.set_ylabel(metric)
        if metric in ("equilibrium_error", "wall_time"):
            ax.set_yscale("log")
        if others:
            ax.legend(fontsize=7)
    fig.tight_layout()
    with atomic_output(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


def write_json(obj: dict, path: str) -> None:
    """Write ``obj`` as JSON to ``path`` (atomically), or print it when path is ``-``.

    A non-finite number is written as null (JSON has no inf / NaN): the fields are named
    in a warning on stderr and, for a dict, in its ``warnings`` list."""
    clean, bad = finite_json(obj)
    if bad:
        note = (f"{len(bad)} non-finite value(s) written as null: {', '.join(bad[:5])}"
                + (", ..." if len(bad) > 5 else ""))
        print(f"warning: {'stdout' if path == '-' else path}: {note}", file=sys.stderr)
        if isinstance(clean, dict):
            clean["warnings"] = [*(clean.get("warnings") or []), note]
    text = json.dumps(clean, allow_nan=False, indent=1)
    if path == "-":
        print(text)
    else:
        write_file_text(path, text)
        print(f"JSON written to {path}")


def main(scene: str, vary: list[str], metrics: list[str] | None = None,
         scheduler: str | None = None, json_path: str | None = None,
         csv_path: str | None = None, plot_path: str | None = None, tol: float = 1e-6,
         max_steps: int = 100_000, workers: int | None = None) -> int:
    """The ``tissue sweep`` command; returns the exit status."""
    metrics = metrics or ["equilibrium_error", "wall_time", "max_displacement"]
    bad = [m for m in metrics if m not in METRICS]
    if bad:
        raise ParameterError(f"--metric {','.join(bad)}: unknown; expected {', '.join(METRICS)}")
    result = sweep(resolve_scene(scene), parse_vary(vary), scheduler=scheduler, tol=tol,
                   max_steps=max_steps, workers=workers,
                   progress=terminal_progress("sweep"))
    for note in result.get("warnings", []):
        print(f"tissue sweep: warning: {note}", file=sys.stderr)
    paths = list(result["vary"])
    print("  ".join(f"{c:>18}" for c in paths + metrics))
    for pt in result["points"]:
        print("  ".join(f"{_cell(pt.get(c)):>18}" for c in paths + metrics))
    r = result["runner"]
    print(f"{len(result['points'])} points on {r['scheduler']} ({r['workers']} workers): "
          f"start {r['start_s']:.2f} s, run {r['run_s']:.2f} s, total {result['wall_time']:.2f} s")
    if json_path:
        write_json(result, json_path)
    csv_path = csv_output(json_path, csv_path)
    if csv_path:
        write_csv(result, csv_path)
        print(f"CSV written to {csv_path}")
    if plot_path:
        plot_sweep(result, plot_path, metrics)
        print(f"plot written to {plot_path}")
    return 0
