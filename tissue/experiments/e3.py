"""E3: reinforcing vs bending stiffness on a 4 x 4 lattice (SPEC 3, E3).

Lattice x in {-3, -1, 1, 3}, z in {45, 43, 41, 39}, y = 0, corners fixed,
force (0, 75, 0) on point 6, all four families plus virtual springs
(``tissue/scenes/experiments/e3.toml``). Case A: bending 2, reinforcing 10;
case B: swapped. Each case runs to equilibrium with the article's explicit
scheme.

The article's claim is checked in two parts on point 6's displacement d:
``along_force`` = d . f/|f| and ``oblique`` = the in-plane component along the
lattice diagonal through point 6 (towards point 16; by symmetry the in-plane
displacement lies on that diagonal). ``claim_holds`` is True when A exceeds B in
both. The article does not give the structural / shear stiffness nor the
virtual springs; ``sensitivity`` repeats the check for other choices.

Result: ``{"A": {"positions": [16 x [x, y, z]], "displacement", "along_force",
"oblique", "steps", "residual"}, "B": {...}, "claim_holds", "claim_parts",
"symmetry_error", "sensitivity": [...]}``.
"""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np

from tissue.experiments import claim_table
from tissue.experiments.config import experiment_config, experiment_physics, load_particle
from tissue.physics.equilibrium import run_to_equilibrium, static_solve
from tissue.physics.model import build_model
from tissue.physics.state import Control

SCENE = Path(__file__).resolve().parents[1] / "scenes" / "experiments" / "e3.toml"

__all__ = ["SCENE", "diagonal_mirror", "lattice", "plot", "run", "summary"]


def lattice(cfg: dict) -> np.ndarray:
    """(4, 4, 3) float64 lattice: ``[i, j] = (x_j, y, z_i)``; point p = 4 i + j + 1."""
    xs, zs, y = cfg["lattice"]["x"], cfg["lattice"]["z"], float(cfg["lattice"]["y"])
    return np.array([[[float(x), y, float(z)] for x in xs] for z in zs])


def diagonal_mirror(positions: np.ndarray, lat0: np.ndarray) -> np.ndarray:
    """Mirror positions (16, 3) about the lattice diagonal through points 1, 6, 11, 16.

    The reflection maps lattice node (i, j) to (j, i); in coordinates (x, z) ->
    (x0 + z0 - z, x0 + z0 - x) for this lattice (x0 = -3, z0 = 45), y unchanged.
    Returns the mirrored positions re-indexed so that ``mirror[p]`` is the image
    of point ``transpose(p)``; a symmetric solution gives ``mirror == positions``.
    """
    x0, z0 = lat0[0, 0, 0], lat0[0, 0, 2]
    P = np.asarray(positions).reshape(4, 4, 3)
    T = np.transpose(P, (1, 0, 2))
    out = np.empty_like(T)
    out[..., 0] = x0 + z0 - T[..., 2]
    out[..., 1] = T[..., 1]
    out[..., 2] = x0 + z0 - T[..., 0]
    return out.reshape(-1, 3)


def _params(cfg: dict, bending: float, reinforcing: float, structural=None, shear=None, virtual=None):
    ph = copy.deepcopy(cfg["physics"])
    ph.setdefault("bending", {})["k"] = float(bending)
    ph.setdefault("reinforcing", {})["k"] = float(reinforcing)
    if structural is not None:
        ph.setdefault("structural", {})["k"] = float(structural)
    if shear is not None:
        ph.setdefault("shear", {})["k"] = float(shear)
    if virtual is not None:
        ph.setdefault("virtual", {})["enabled"] = bool(virtual)
    return experiment_physics(ph, "e3.toml")


def _measures(x, lat0, idx, force):
    d = x[idx] - lat0.reshape(-1, 3)[idx]
    fhat = np.asarray(force, float) / np.linalg.norm(force)
    diag = lat0[3, 3] - lat0[1, 1]
    diag = diag / np.linalg.norm(diag)
    return d, float(d @ fhat), float(d @ diag)


def _verdict(a, b):
    parts = {"along_force": a[1] > b[1], "oblique": abs(a[2]) > abs(b[2])}
    return bool(all(parts.values())), {k: bool(v) for k, v in parts.items()}


def run(**options) -> dict:
    """Run E3 (options override the scene's [run] table)."""
    cfg = experiment_config(SCENE, options)
    rc = cfg["run"]
    lat0 = lattice(cfg)
    idx = load_particle(cfg, "e3.toml")
    force = cfg["load"]["force"]
    result: dict = {}
    meas = {}
    for case, spec in cfg["cases"].items():
        model = build_model(lat0, _params(cfg, spec["bending"], spec["reinforcing"]))
        control = Control.point_force(model.n, idx, force)
        eq = run_to_equilibrium(
            model, model.initial_state(), control, integrator=rc["integrator"], dt=float(rc["dt"]),
            tol=float(rc["tol"]), vtol=float(rc["vtol"]), max_steps=int(rc["max_steps"]),
            check_every=int(rc["check_every"]), backend=rc["backend"],
        )  # fmt: skip
        d, along, obl = _measures(eq.state.x, lat0, idx, force)
        meas[case] = (d, along, obl)
        result[case] = {
            "bending": float(spec["bending"]),
            "reinforcing": float(spec["reinforcing"]),
            "positions": eq.state.x.tolist(),
            "displacement": d.tolist(),
            "along_force": along,
            "oblique": obl,
            "steps": eq.steps,
            "residual": eq.residual,
            "converged": eq.converged,
            "wall_time": eq.wall_time,
            "symmetry_error": float(np.abs(diagonal_mirror(eq.state.x, lat0) - eq.state.x).max()),
        }
    holds, parts = _verdict(meas["A"], meas["B"])
    result["claim_holds"] = holds
    result["claim_parts"] = parts
    result["symmetry_error"] = max(result["A"]["symmetry_error"], result["B"]["symmetry_error"])
    result["initial"] = lat0.reshape(-1, 3).tolist()
    result["particle"] = idx
    result["force"] = list(map(float, force))
    sens = []
    if rc.get("sensitivity", False):
        for var in cfg.get("sensitivity", []):
            mv = {}
            for case, spec in cfg["cases"].items():
                params = _params(cfg, spec["bending"], spec["reinforcing"], var["structural"], var["shear"],
                                 var["virtual"])  # fmt: skip
                model = build_model(lat0, params)
                control = Control.point_force(model.n, idx, force)
                st = static_solve(model, model.initial_state(), control, tol=1e-9, max_iter=400, branch="creep")
                mv[case] = _measures(st.state.x, lat0, idx, force) + (st.converged,)
            h, pp = _verdict(mv["A"], mv["B"])
            sens.append({
                "name": var["name"],
                "claim_holds": h,
                "claim_parts": pp,
                "along_force": {c: mv[c][1] for c in mv},
                "oblique": {c: mv[c][2] for c in mv},
                "converged": bool(mv["A"][3] and mv["B"][3]),
            })  # fmt: skip
    result["sensitivity"] = sens
    return result


def plot(result: dict, path) -> None:
    """Side and top views of both equilibria and point 6's displacement (PNG at ``path``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x0 = np.asarray(result["initial"]).reshape(4, 4, 3)
    fig, axes = plt.subplots(1, 3, figsize=(13, 4.3), dpi=110)
    colors = {"A": "tab:red", "B": "tab:blue"}
    k = result["particle"]
    for case in ("A", "B"):
        P = np.asarray(result[case]["positions"]).reshape(4, 4, 3)
        lab = f"{case}: bending {result[case]['bending']:g}, reinforcing {result[case]['reinforcing']:g}"
        for i in range(4):
            axes[0].plot(P[i, :, 0], P[i, :, 2], color=colors[case], lw=1, label=lab if i == 0 else None)
            axes[0].plot(P[:, i, 0], P[:, i, 2], color=colors[case], lw=1)
        # section along the diagonal 1-6-11-16: height y against diagonal coordinate
        dg = np.array([P[i, i] for i in range(4)])
        s = ((dg[:, 0] - x0[0, 0, 0]) - (dg[:, 2] - x0[0, 0, 2])) / np.sqrt(2)
        axes[1].plot(s, dg[:, 1], "o-", color=colors[case], label=lab)
        axes[1].plot(s[1], dg[1, 1], "*", ms=14, color=colors[case])
    for i in range(4):
        axes[0].plot(x0[i, :, 0], x0[i, :, 2], color="0.7", lw=0.8)
        axes[0].plot(x0[:, i, 0], x0[:, i, 2], color="0.7", lw=0.8)
    p6 = x0.reshape(-1, 3)[k]
    axes[0].plot(p6[0], p6[2], "k*", ms=10, label="point 6 at rest")
    axes[0].plot([x0[0, 0, 0], x0[3, 3, 0]], [x0[0, 0, 2], x0[3, 3, 2]], "k:", lw=0.8, label="diagonal 1-6-11-16")
    axes[0].set_xlabel("x")
    axes[0].set_ylabel("z")
    axes[0].set_aspect("equal")
    axes[0].set_title("in-plane view (x-z); grey: rest", fontsize=9)
    axes[0].legend(fontsize=7)
    axes[1].set_xlabel("in-plane distance from point 1 along the diagonal 1 -> 16")
    axes[1].set_ylabel("y (along the force)")
    axes[1].set_title("section along the diagonal (star: point 6)", fontsize=9)
    axes[1].legend(fontsize=7)
    names = ["along force", "oblique (diagonal)"]
    va = [result["A"]["along_force"], result["A"]["oblique"]]
    vb = [result["B"]["along_force"], result["B"]["oblique"]]
    xx = np.arange(2)
    ba = axes[2].bar(xx - 0.2, va, 0.4, color=colors["A"], label="A (reinforcing 10)")
    bb = axes[2].bar(xx + 0.2, vb, 0.4, color=colors["B"], label="B (bending 10)")
    for bars in (ba, bb):
        for b in bars:
            axes[2].text(b.get_x() + b.get_width() / 2, b.get_height(), f"{b.get_height():.4f}",
                         ha="center", va="bottom", fontsize=8)  # fmt: skip
    axes[2].set_xticks(xx)
    axes[2].set_xticklabels(names)
    axes[2].set_ylabel("displacement of point 6")
    axes[2].legend(fontsize=7)
    axes[2].set_title(f"claim holds: {result['claim_holds']} {result['claim_parts']}", fontsize=8)
    fig.suptitle(f"E3: force {tuple(result['force'])} on point 6, corners fixed", fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def summary(result: dict) -> str:
    """The CLI's human summary: point 6's displacement in cases A and B, the verdict."""
    a, b = result["A"], result["B"]
    rows = [(f"along the force: A {a['along_force']:.4g}, B {b['along_force']:.4g} mm",
             "A (reinforcing 10) moves more", a["along_force"] > b["along_force"]),
            (f"oblique (diagonal): A {a['oblique']:.4g}, B {b['oblique']:.4g} mm",
             "A moves more obliquely", a["oblique"] > b["oblique"])]
    for s in result.get("sensitivity", []):  # stiffnesses the article does not state
        parts = ", ".join(f"{k} {'A > B' if v else 'A <= B'}" for k, v in s["claim_parts"].items())
        both = "both parts hold" if s["claim_holds"] else "not both parts"
        rows.append((f"{s['name']}: {parts}", f"sensitivity, not the claim: {both}", None))
    return claim_table("E3: reinforcing vs bending stiffness (4 x 4 lattice, force on particle "
                       f"{result['particle']}, point {result['particle'] + 1}); the article's claim is the first two rows, the "
                       "others vary stiffnesses it does not state", rows)
