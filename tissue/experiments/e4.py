"""E4: force vs displacement of one particle, classical vs parameter dynamics (SPEC 3, E4).

The E2 model (article data, corners fixed) with a sweep of force magnitudes on
point 5 along (0, 10, 20); each load is solved to static equilibrium
(``static_solve``, continuation). Case ``linear``: every family ``f = k dl``;
case ``dynamic``: ``f = (k + h |dl|) dl`` with ``h = h_over_k * k``. The virtual
springs are the same linear law in both, so only the stiffness law differs.
Claim: the nonlinear mapping gives smaller displacements, and the gap grows
with the force.

Result: ``{"forces": [F...], "linear": [|d|...], "dynamic": [|d|...], "gap":
[...], "dynamic_smaller": bool, "gap_grows": bool, "converged": bool,
"direction": [...], "h_over_k": ...}`` (displacements in mm).
"""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np

from tissue.experiments import claim_table
from tissue.experiments.config import experiment_config, experiment_physics, load_particle
from tissue.names import FAMILY_NAMES
from tissue.physics.equilibrium import static_solve
from tissue.physics.model import build_model
from tissue.physics.params import PhysicsParams
from tissue.physics.state import Control

SCENE = Path(__file__).resolve().parents[1] / "scenes" / "experiments" / "e4.toml"

__all__ = ["SCENE", "plot", "run", "summary", "sweep"]


def _params(cfg: dict, law: str) -> PhysicsParams:
    ph = copy.deepcopy(cfg["physics"])
    hk = float(cfg["families"]["h_over_k"])
    for name in FAMILY_NAMES:
        k = float(cfg["families"][name])
        ph[name] = {"k": k, "c": 0.0, "law": law, "h": hk * k if law == "dynamic" else 0.0}
    return experiment_physics(ph, "e4.toml")


def sweep(model, point: int, direction, forces, tol: float, max_iter: int):
    """Displacement norms (K,) of particle ``point`` (0-based) under each force magnitude.

    Static Newton solves, each starting from the previous equilibrium. Returns
    ``(displacements (K,) float64, all_converged bool, total Newton iterations)``.
    """
    dirn = np.asarray(direction, dtype=float)
    dirn = dirn / np.linalg.norm(dirn)
    state = model.initial_state()
    out, ok, iters = [], True, 0
    for F in forces:
        st = static_solve(model, state, Control.point_force(model.n, point, F * dirn), tol=tol,
                          max_iter=max_iter, branch="creep")  # fmt: skip
        ok = ok and st.converged
        iters += st.steps
        state = st.state
        out.append(float(np.linalg.norm(state.x[point] - model.rest[point])))
    return np.array(out), ok, iters


def run(**options) -> dict:
    """Run E4 (options override the scene's [run] table)."""
    cfg = experiment_config(SCENE, options)
    lat = np.asarray(cfg["points"], dtype=float).reshape(3, 3, 3)
    point = load_particle(cfg, "e4.toml")
    forces = [float(f) for f in cfg["load"]["forces"]]
    res: dict = {"forces": forces}
    ok_all = True
    for law in ("linear", "dynamic"):
        model = build_model(lat, _params(cfg, law))
        d, ok, iters = sweep(model, point, cfg["load"]["direction"], forces, float(cfg["run"]["tol"]),
                             int(cfg["run"]["max_iter"]))  # fmt: skip
        res[law] = d.tolist()
        res[f"{law}_newton_iterations"] = iters
        ok_all = ok_all and ok
    lin, dyn = np.array(res["linear"]), np.array(res["dynamic"])
    gap = lin - dyn
    res["gap"] = gap.tolist()
    res["dynamic_smaller"] = bool(np.all(dyn[1:] < lin[1:]))
    res["gap_grows"] = bool(np.all(np.diff(gap) > 0))
    res["converged"] = bool(ok_all)
    res["direction"] = list(map(float, cfg["load"]["direction"]))
    res["h_over_k"] = float(cfg["families"]["h_over_k"])
    res["particle"] = point
    return res


def plot(result: dict, path) -> None:
    """Displacement against force for both laws, and their gap (PNG at ``path``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    F = np.asarray(result["forces"])
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(10, 4.2), dpi=110)
    ax.plot(F, result["linear"], "o-", label="classical: f = k dl")
    ax.plot(F, result["dynamic"], "s-", label=f"parameter dynamics: f = (k + h|dl|) dl, h = {result['h_over_k']:g} k")
    ax.axvline(np.hypot(10, 20), color="0.6", ls=":", lw=1, label="|(0, 10, 20)| (E2's load)")
    ax.set_xlabel("force magnitude on point 5 (direction (0, 10, 20))")
    ax.set_ylabel("displacement of point 5 (mm)")
    ax.set_title("E4: force vs displacement (static equilibria, article data)", fontsize=9)
    ax.legend(fontsize=7)
    ax2.plot(F, result["gap"], "d-", color="tab:purple")
    ax2.set_xlabel("force magnitude")
    ax2.set_ylabel("classical - dynamic displacement (mm)")
    ax2.set_title(f"gap grows with force: {result['gap_grows']}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def summary(result: dict) -> str:
    """The CLI's human summary: displacements per force for both laws, the verdict."""
    f, lin, dyn = result["forces"], result["linear"], result["dynamic"]
    return claim_table(f"E4: force vs displacement of particle {result['particle']} (point {result['particle'] + 1}) "
                       f"(static equilibria, h = {result['h_over_k']:g} k)", [
        (f"largest force {f[-1]:.3g}: classical {lin[-1]:.4g} mm, dynamic {dyn[-1]:.4g} mm",
         "parameter dynamics displaces less", bool(result["dynamic_smaller"])),
        (f"gap {result['gap'][1]:.3g} -> {result['gap'][-1]:.3g} mm over {len(f)} forces",
         "the gap grows with the force", bool(result["gap_grows"])),
        ("Newton solves", "all converged", bool(result["converged"])),
    ])
