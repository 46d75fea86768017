"""E1: spring directionality (SPEC 3, E1) -- bending vs reinforcing springs.

A planar 5 x 5 unit grid (``tissue/scenes/experiments/e1.toml``); the model
keeps only the bending or only the reinforcing springs (stiffness 1, linear,
rest lengths = initial distances). The centre particle is moved (a) left by
0.5, (b) up-right by sqrt(2)/2, the other particles stay, and the restoring
force on it is ``tissue.physics.forces.compute_forces`` at that configuration.

Article's claim: bending springs restore more for the lateral move,
reinforcing springs more for the diagonal one.

Result: ``{"lateral": {"bending": {"force": [fx, fy, fz], "magnitude": m},
"reinforcing": {...}}, "diagonal": {...}, "claim_holds": bool, "grid": ...}``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tissue.experiments import claim_table
from tissue.experiments.config import experiment_config, experiment_physics
from tissue.names import FAMILY_NAMES
from tissue.physics.forces import compute_forces
from tissue.physics.model import build_model
from tissue.physics.state import State

SCENE = Path(__file__).resolve().parents[1] / "scenes" / "experiments" / "e1.toml"

__all__ = ["SCENE", "planar_grid", "plot", "restoring_force", "run", "summary"]


def planar_grid(size: int, spacing: float) -> np.ndarray:
    """(size, size, 3) float64 lattice in the x-y plane: ``[i, j] = (j, i, 0) * spacing``.

    Row i goes up (+y), column j goes right (+x).
    """
    i, j = np.meshgrid(np.arange(size), np.arange(size), indexing="ij")
    return np.stack([j * spacing, i * spacing, np.zeros_like(i, dtype=float)], axis=-1).astype(float)


def restoring_force(lattice: np.ndarray, family: str, k: float, law: str, move) -> np.ndarray:
    """Force (3,) on the centre particle of ``lattice`` after moving it by ``move`` (3,).

    Only ``family`` is built (stiffness k, the given law, no damping, no
    virtual springs, nothing fixed); the other particles stay at rest.
    """
    table = {name: {"enabled": name == family, "k": k, "c": 0.0, "law": law, "h": 0.0}
             for name in FAMILY_NAMES}
    table.update(fixed="none", virtual={"enabled": False})
    model = build_model(lattice, experiment_physics(table, "e1.toml"))
    P, Q = model.shape
    centre = (P // 2) * Q + Q // 2
    state = State.at_rest(model.rest)
    state.x[centre] += np.asarray(move, dtype=float)
    return compute_forces(model, state)[centre].copy()


def run(**options) -> dict:
    """Run E1; returns the JSON-serialisable result (see module doc)."""
    cfg = experiment_config(SCENE, options)
    lat = planar_grid(int(cfg["lattice"]["size"]), float(cfg["lattice"]["spacing"]))
    k = float(cfg["springs"]["k"])
    law = str(cfg["springs"]["law"])
    result: dict = {}
    for move_name, move in cfg["moves"].items():
        result[move_name] = {}
        for fam in ("bending", "reinforcing"):
            f = restoring_force(lat, fam, k, law, move)
            result[move_name][fam] = {"force": f.tolist(), "magnitude": float(np.linalg.norm(f))}
    lat_b = result["lateral"]["bending"]["magnitude"] > result["lateral"]["reinforcing"]["magnitude"]
    dia_r = result["diagonal"]["reinforcing"]["magnitude"] > result["diagonal"]["bending"]["magnitude"]
    result["claim_holds"] = bool(lat_b and dia_r)
    result["grid"] = {"size": int(cfg["lattice"]["size"]), "spacing": float(cfg["lattice"]["spacing"]), "k": k}
    result["moves"] = {name: list(map(float, mv)) for name, mv in cfg["moves"].items()}
    return result


def plot(result: dict, path) -> None:
    """Bar chart of the restoring force magnitudes per move and family (PNG at ``path``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    moves = ["lateral", "diagonal"]
    fams = ["bending", "reinforcing"]
    fig, ax = plt.subplots(figsize=(6, 4), dpi=110)
    width = 0.38
    for fi, fam in enumerate(fams):
        vals = [result[m][fam]["magnitude"] for m in moves]
        bars = ax.bar(np.arange(2) + (fi - 0.5) * width, vals, width, label=f"{fam} springs only")
        for b, v in zip(bars, vals, strict=True):
            ax.text(b.get_x() + b.get_width() / 2, v, f"{v:.3f}", ha="center", va="bottom", fontsize=9)
    ax.set_xticks(np.arange(2))
    ax.set_xticklabels(["lateral move (-0.5, 0)", "diagonal move (0.5, 0.5)"])
    ax.set_ylabel("restoring force on the centre particle")
    ax.set_title(f"E1: spring directionality (5 x 5 unit grid, k = 1) - claim holds: {result['claim_holds']}")
    ax.title.set_fontsize(9)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def summary(result: dict) -> str:
    """The CLI's human summary: the restoring forces and the claim's verdict."""
    lat, dia = result["lateral"], result["diagonal"]
    return claim_table("E1: spring directionality (5 x 5 unit grid, k = 1)", [
        (f"lateral move: bending {lat['bending']['magnitude']:.3g}, reinforcing "
         f"{lat['reinforcing']['magnitude']:.3g}", "bending restores more",
         lat["bending"]["magnitude"] > lat["reinforcing"]["magnitude"]),
        (f"diagonal move: bending {dia['bending']['magnitude']:.3g}, reinforcing "
         f"{dia['reinforcing']['magnitude']:.3g}", "reinforcing restores more",
         dia["reinforcing"]["magnitude"] > dia["bending"]["magnitude"]),
    ])
