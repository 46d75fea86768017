"""E7: a force on a coarse mesh until stable; the displayed surface stays smooth (SPEC 3, E7).

The coarse mesh is the article's 3 x 3 lattice (E2's model, corners fixed);
force (0, 10, 20) on the centre; the article's explicit scheme runs to
equilibrium. The displayed surface is the interpolating surface through the
lattice (the geometry's re-parameterization operator ``surface_operator(3, 3,
R, R)``), before and after.

Smoothness measure: the largest angle between the normals of two triangles
sharing an edge (degrees). For a smooth surface it falls like 1/R as the
display grid is refined; the coarse mesh itself (the lattice triangulated)
keeps its large creases. Result keys: ``resolution``, ``lattice_before``,
``lattice_after`` (9 x [x, y, z]), ``max_normal_angle_deg_before`` / ``_after``
(display surface at R), ``coarse_max_normal_angle_deg_before`` / ``_after``,
``angle_by_resolution`` ``{"R": [...], "before": [...], "after": [...]}``,
``steps``, ``residual``, ``max_displacement``, ``surface_max_displacement``,
``method`` (operator kind), ``converged``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tissue.experiments import claim_table
from tissue.experiments.config import experiment_config, experiment_physics, load_particle
from tissue.physics.equilibrium import run_to_equilibrium
from tissue.physics.model import build_model
from tissue.physics.state import Control

SCENE = Path(__file__).resolve().parents[1] / "scenes" / "experiments" / "e7.toml"

__all__ = ["SCENE", "display_surface", "max_neighbour_normal_angle", "plot", "run", "summary"]


def max_neighbour_normal_angle(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Largest angle (degrees) between the unit normals of two triangles sharing an edge.

    vertices: (V, 3) float64; faces: (F, 3) int. Degenerate triangles are skipped.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    ln = np.linalg.norm(n, axis=1)
    ok = ln > 0
    n = n / np.where(ok, ln, 1.0)[:, None]
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    edges.sort(axis=1)
    face_id = np.tile(np.arange(len(f)), 3)
    order = np.lexsort((edges[:, 1], edges[:, 0]))
    e, fid = edges[order], face_id[order]
    same = np.all(e[1:] == e[:-1], axis=1)
    a, b = fid[:-1][same], fid[1:][same]
    keep = ok[a] & ok[b]
    if not keep.any():
        return 0.0
    cos = np.clip(np.einsum("ij,ij->i", n[a[keep]], n[b[keep]]), -1.0, 1.0)
    return float(np.degrees(np.arccos(cos)).max())


def display_surface(lattice: np.ndarray, resolution: int):
    """(vertices (R*R, 3), faces (F, 3), method) of the interpolating surface through ``lattice`` (m, n, 3)."""
    from tissue.geometry.mesh import grid_faces
    from tissue.geometry.operators import surface_operator

    m, n = lattice.shape[:2]
    op = surface_operator(m, n, resolution, resolution)
    return op.apply(lattice), grid_faces(resolution, resolution), op.method


def _coarse_angle(lattice):
    from tissue.geometry.mesh import grid_faces

    m, n = lattice.shape[:2]
    return max_neighbour_normal_angle(lattice.reshape(-1, 3), grid_faces(m, n))


def run(**options) -> dict:
    """Run E7 (options override the scene's [run] table)."""
    cfg = experiment_config(SCENE, options)
    rc = cfg["run"]
    lat = np.asarray(cfg["points"], dtype=float).reshape(3, 3, 3)
    model = build_model(lat, experiment_physics(cfg["physics"], "e7.toml"))
    point = load_particle(cfg, "e7.toml")
    control = Control.point_force(model.n, point, cfg["load"]["force"])
    eq = run_to_equilibrium(
        model, model.initial_state(), control, integrator=rc["integrator"], dt=float(rc["dt"]),
        tol=float(rc["tol"]), vtol=float(rc["vtol"]), max_steps=int(rc["max_steps"]), backend=rc["backend"],
    )  # fmt: skip
    after = model.lattice(eq.state.x).copy()
    R = int(rc["resolution"])
    vb, faces, method = display_surface(lat, R)
    va, _, _ = display_surface(after, R)
    angles = {"R": [], "before": [], "after": []}
    for r in rc["resolutions"]:
        b, fb, _ = display_surface(lat, int(r))
        a, _, _ = display_surface(after, int(r))
        angles["R"].append(int(r))
        angles["before"].append(max_neighbour_normal_angle(b, fb))
        angles["after"].append(max_neighbour_normal_angle(a, fb))
    return {
        "resolution": R,
        "method": method,
        "lattice_before": lat.reshape(-1, 3).tolist(),
        "lattice_after": eq.state.x.tolist(),
        "max_normal_angle_deg_before": max_neighbour_normal_angle(vb, faces),
        "max_normal_angle_deg_after": max_neighbour_normal_angle(va, faces),
        "coarse_max_normal_angle_deg_before": _coarse_angle(lat),
        "coarse_max_normal_angle_deg_after": _coarse_angle(after),
        "angle_by_resolution": angles,
        "steps": eq.steps,
        "residual": eq.residual,
        "converged": eq.converged,
        "wall_time": eq.wall_time,
        "max_displacement": float(np.linalg.norm(eq.state.x - model.rest, axis=1).max()),
        "surface_max_displacement": float(np.linalg.norm(va - vb, axis=1).max()),
        "force": list(map(float, cfg["load"]["force"])),
        "particle": point,
    }


def plot(result: dict, path) -> None:
    """Displayed surface before / after (coloured by displacement) and the smoothness vs R (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    R = result["resolution"]
    before = np.asarray(result["lattice_before"]).reshape(3, 3, 3)
    after = np.asarray(result["lattice_after"]).reshape(3, 3, 3)
    vb, _, _ = display_surface(before, R)
    va, _, _ = display_surface(after, R)
    disp = np.linalg.norm(va - vb, axis=1).reshape(R, R)
    fig = plt.figure(figsize=(14, 4.6), dpi=110)
    cmap = plt.get_cmap("viridis")
    lims = np.array([np.minimum(vb.min(0), va.min(0)), np.maximum(vb.max(0), va.max(0))])
    for k, (title, V, L, col) in enumerate((
        (f"before (max crease {result['max_normal_angle_deg_before']:.2f} deg at R = {R})", vb, before, None),
        (f"after (max crease {result['max_normal_angle_deg_after']:.2f} deg at R = {R})", va, after, disp),
    )):  # fmt: skip
        ax = fig.add_subplot(1, 3, k + 1, projection="3d")
        X, Y, Z = (V[:, c].reshape(R, R) for c in range(3))
        if col is None:
            ax.plot_surface(X, Y, Z, color="tab:pink", alpha=0.85, linewidth=0, antialiased=True)
        else:
            ax.plot_surface(X, Y, Z, facecolors=cmap(col / max(col.max(), 1e-12)), linewidth=0,
                            antialiased=True, shade=False)  # fmt: skip
        for i in range(3):
            ax.plot(L[i, :, 0], L[i, :, 1], L[i, :, 2], "k-", lw=0.8)
            ax.plot(L[:, i, 0], L[:, i, 1], L[:, i, 2], "k-", lw=0.8)
        ax.scatter(*L.reshape(-1, 3).T, color="k", s=10)
        ax.set_xlim(*lims[:, 0])
        ax.set_ylim(*lims[:, 1])
        ax.set_zlim(*lims[:, 2])
        ax.set_title(title, fontsize=8)
        ax.set_xlabel("x")
        ax.set_ylabel("y")
        ax.set_zlabel("z")
    ax3 = fig.add_subplot(1, 3, 3)
    ang = result["angle_by_resolution"]
    ax3.loglog(ang["R"], ang["before"], "o-", label="display surface, before")
    ax3.loglog(ang["R"], ang["after"], "s-", label="display surface, after")
    ax3.axhline(result["coarse_max_normal_angle_deg_after"], color="tab:red", ls="--",
                label="coarse 3 x 3 mesh itself, after")  # fmt: skip
    ax3.set_xlabel("display resolution R (R x R grid)")
    ax3.set_ylabel("largest angle between neighbouring triangle normals (deg)")
    ax3.legend(fontsize=7)
    ax3.set_title(f"E7: force {tuple(result['force'])} on particle {result['particle']}; colour = displacement",
                  fontsize=8)  # fmt: skip
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def summary(result: dict) -> str:
    """The CLI's human summary: crease angles of the coarse mesh vs the displayed surface."""
    ang = result["angle_by_resolution"]
    return claim_table(f"E7: force {result['force']} on a coarse 3 x 3 mesh, displayed at "
                       f"R = {result['resolution']} ({result['method']})", [
        (f"equilibrium after {result['steps']} steps, max displacement "
         f"{result['max_displacement']:.4g} mm", "the coarse mesh becomes stable",
         bool(result["converged"])),
        (f"largest crease after: display {result['max_normal_angle_deg_after']:.3g} deg, coarse "
         f"mesh {result['coarse_max_normal_angle_deg_after']:.3g} deg",
         "the displayed surface stays smooth",
         result["max_normal_angle_deg_after"] < result["coarse_max_normal_angle_deg_after"]),
        (f"crease vs R {ang['R'][0]}..{ang['R'][-1]}: {ang['after'][0]:.3g} -> "
         f"{ang['after'][-1]:.3g} deg", "falls as the display is refined",
         all(b < a for a, b in zip(ang["after"], ang["after"][1:], strict=False))),
    ])
