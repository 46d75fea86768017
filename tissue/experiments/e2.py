"""E2: load and recovery on the article's measured points (SPEC 3, E2).

The 9 points of the article's first frame (``tissue/scenes/experiments/e2.toml``),
corners fixed, all spring families that fit plus the virtual body springs. A
constant force (0, 10, 20) on point 5 is applied and the model is integrated
(the article's explicit scheme by default) until equilibrium: residual
``max |F|`` over the free particles <= tol and max speed <= vtol. Then the force
is removed and the model integrated until it is at equilibrium again; the
recovered positions are compared with the initial ones (they must agree within
1e-3: the virtual springs' rest state is an exact equilibrium).

Result keys: ``initial``, ``loaded``, ``recovered`` (9 x [x, y, z] in point
order), ``loaded_residual_max``, ``recovered_max_error``, ``steps_loaded``,
``steps_recovered``, plus ``loaded_displacement`` (point 5), ``wall_time_loaded``,
``wall_time_recovered``, ``static_max_difference`` (dynamic vs Newton
equilibrium), ``branches_loaded`` (virtual-spring law per point at the end of
loading), ``integrator``, ``dt``, ``converged``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tissue.errors import ParameterError
from tissue.experiments import claim_table
from tissue.experiments.config import experiment_config, experiment_physics, load_particle
from tissue.physics.equilibrium import run_to_equilibrium, static_solve
from tissue.physics.model import build_model
from tissue.physics.state import Control

SCENE = Path(__file__).resolve().parents[1] / "scenes" / "experiments" / "e2.toml"

__all__ = ["SCENE", "plot", "run", "setup", "summary"]


def setup(cfg: dict):
    """(model, control) of E2 from a config dict (the scene file's tables)."""
    pts = np.asarray(cfg["points"], dtype=np.float64)
    if pts.shape != (9, 3):
        raise ParameterError(f"e2.toml: points: expected 9 points [x, y, z], got shape {pts.shape}")
    model = build_model(pts.reshape(3, 3, 3), experiment_physics(cfg["physics"], "e2.toml"))
    control = Control.point_force(model.n, load_particle(cfg, "e2.toml"), cfg["load"]["force"])
    return model, control


def run(**options) -> dict:
    """Run E2 (options override the scene's [run] table, e.g. ``integrator="implicit"``)."""
    cfg = experiment_config(SCENE, options)
    rc = cfg["run"]
    model, control = setup(cfg)
    start = model.initial_state()
    common = dict(
        integrator=rc["integrator"], dt=float(rc["dt"]), tol=float(rc["tol"]), vtol=float(rc["vtol"]),
        max_steps=int(rc["max_steps"]), check_every=int(rc["check_every"]), backend=rc["backend"],
    )  # fmt: skip
    loaded = run_to_equilibrium(model, start, control, **common)
    recovered = run_to_equilibrium(model, loaded.state, None, **common)
    x0 = model.rest
    idx = load_particle(cfg, "e2.toml")
    result = {
        "initial": x0.tolist(),
        "loaded": loaded.state.x.tolist(),
        "loaded_residual_max": loaded.residual,
        "recovered": recovered.state.x.tolist(),
        "recovered_max_error": float(np.abs(recovered.state.x - x0).max()),
        "steps_loaded": loaded.steps,
        "steps_recovered": recovered.steps,
        "loaded_displacement": (loaded.state.x[idx] - x0[idx]).tolist(),
        "loaded_displacement_norm": float(np.linalg.norm(loaded.state.x[idx] - x0[idx])),
        "recovered_residual_max": recovered.residual,
        "wall_time_loaded": loaded.wall_time,
        "wall_time_recovered": recovered.wall_time,
        "sim_time_loaded": loaded.sim_time,
        "sim_time_recovered": recovered.sim_time,
        "branches_loaded": ["creep" if e else "relax" for e in loaded.state.extending],
        "converged": bool(loaded.converged and recovered.converged),
        "integrator": loaded.method,
        "dt": loaded.dt,
        "force": list(map(float, cfg["load"]["force"])),
        "particle": idx,
    }
    if rc.get("static_check", False):
        st = static_solve(model, start, control, tol=1e-10, branch="creep")
        result["static_max_difference"] = float(np.abs(st.state.x - loaded.state.x).max())
        result["static_iterations"] = st.steps
    return result


def _lattice_lines(ax, pts, **kw):
    P = np.asarray(pts).reshape(3, 3, 3)
    first = True
    for i in range(3):
        for line in (P[i, :, :], P[:, i, :]):
            ax.plot(line[:, 0], line[:, 1], line[:, 2], **({**kw} if first else {**kw, "label": None}))
            first = False


def plot(result: dict, path) -> None:
    """3-D view of the initial, loaded and recovered lattices (PNG at ``path``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(10, 4.6), dpi=110)
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    _lattice_lines(ax, result["initial"], color="0.4", lw=1.5, label="initial (article Table 2)")
    _lattice_lines(ax, result["loaded"], color="tab:red", lw=1.5, label="loaded equilibrium")
    _lattice_lines(ax, result["recovered"], color="tab:green", lw=1, ls="--", label="recovered")
    x0 = np.asarray(result["initial"])
    xl = np.asarray(result["loaded"])
    k = result["particle"]
    f = np.asarray(result["force"])
    f = f / np.linalg.norm(f) * 2.0
    ax.quiver(xl[k, 0], xl[k, 1], xl[k, 2], f[0], f[1], f[2], color="k", lw=1.5)
    ax.scatter(*x0.T, color="0.4", s=12)
    ax.scatter(*xl.T, color="tab:red", s=12)
    for i, p in enumerate(x0):
        ax.text(p[0], p[1], p[2], f" {i + 1}", fontsize=7)
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_zlabel("z (mm)")
    ax.legend(fontsize=7, loc="upper left")
    ax.set_title(f"E2: force {tuple(result['force'])} on particle {k} (point {k + 1})", fontsize=9)
    ax2 = fig.add_subplot(1, 2, 2)
    disp = np.linalg.norm(xl - x0, axis=1)
    err = np.abs(np.asarray(result["recovered"]) - x0).max(axis=1)
    moved = disp > 0  # the fixed corners do not move at all: no bars, marked "fixed"
    pts = np.arange(1, 10)
    ax2.bar(pts[moved] - 0.2, disp[moved], 0.4, label="|loaded - initial| (mm)", color="tab:red")
    ax2.bar(pts[moved] + 0.2, np.maximum(err[moved], 1e-16), 0.4, label="max |recovered - initial| (mm)",
            color="tab:green")  # fmt: skip
    for p in pts[~moved]:
        ax2.text(p, 1e-3, "fixed", ha="center", va="top", rotation=90, fontsize=7, color="0.4")
    ax2.set_yscale("log")
    ax2.axhline(1e-3, color="k", ls=":", lw=1, label="1e-3 requirement")
    ax2.set_xticks(range(1, 10))
    ax2.set_xlim(0.4, 9.6)
    ax2.set_xlabel("point")
    ax2.legend(fontsize=7)
    ax2.set_title(
        f"residual loaded {result['loaded_residual_max']:.1e}, steps {result['steps_loaded']} / "
        f"{result['steps_recovered']}, recovery error {result['recovered_max_error']:.1e}",
        fontsize=8,
    )
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def summary(result: dict) -> str:
    """The CLI's human summary: loaded displacement, recovery error, the claim's verdict."""
    k = result["particle"]
    return claim_table(f"E2: load {result['force']} on particle {k} (point {k + 1}) and recovery "
                       f"({result['integrator']}, dt = {result['dt']:.3g} s)", [
        (f"particle {k} loaded |d| = {result['loaded_displacement_norm']:.4g} mm "
         f"({result['steps_loaded']} steps)", "reaches an equilibrium", bool(result["converged"])),
        (f"max |recovered - initial| = {result['recovered_max_error']:.2g} mm "
         f"({result['steps_recovered']} steps)", "recovers the initial shape (< 1e-3 mm)",
         result["recovered_max_error"] < 1e-3),
    ])
