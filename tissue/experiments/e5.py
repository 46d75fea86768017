"""E5: creep and relaxation of the virtual body springs (SPEC 3, E5; SPEC 2.2).

The E2 model (article data, corners fixed) with two virtual-spring variants:
``two_law`` (creep law while a spring extends, relaxation law while it
shortens, E2's parameters) and ``linear`` (one law ``f = h2 l`` both ways, h2 =
the creep law's secant stiffness at the two-law loaded offset of point 5).

1. Step load: force (0, 10, 20) on point 5 for ``t_load`` s, then released for
   ``t_release`` s (the article's explicit scheme): offset |x5 - x5_rest|
   against time.
2. Load cycle: the force ramps linearly 0 -> (0, 10, 20) -> 0 over
   ``cycle_time`` s (slow, nearly static): force magnitude against offset. The
   two-law model loads along the creep law and unloads along the relaxation
   law scaled from the turning point: a hysteresis loop closing at the rest
   state; the linear law goes up and down one curve.

Result keys: ``time``, ``offset_two_law``, ``offset_linear`` (step-load time
series), ``branch_two_law`` (1 = creep, 0 = relaxation law on point 5),
``cycle`` ``{"force", "offset_two_law", "offset_linear"}``, ``linear_h2``,
``cycle_static`` (the same cycle by static solves: the laws' own hysteresis,
without the viscous lag), ``summary`` (loaded offsets, times to 90 % of the
loaded offset, times to recover to 10 % and to 1e-3 mm, loop areas),
``final_error`` (max distance to rest at the end).
"""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np

from tissue.experiments import claim_table
from tissue.experiments.config import experiment_config, experiment_physics, load_particle
from tissue.physics.equilibrium import static_solve
from tissue.physics.integrators import make_integrator
from tissue.physics.laws import virtual_magnitude
from tissue.physics.model import build_model
from tissue.physics.state import Control

SCENE = Path(__file__).resolve().parents[1] / "scenes" / "experiments" / "e5.toml"

__all__ = ["SCENE", "plot", "run", "simulate", "summary"]


def simulate(model, point: int, force_of_t, t_end: float, dt: float, integrator: str, backend: str,
             sample_every: int):  # fmt: skip
    """Integrate from rest with the force ``force_of_t(t)`` (3,) on particle ``point``.

    Returns ``(t (K,), offset (K,), force magnitude (K,), branch (K,) int, final state)``
    sampled every ``sample_every`` steps (offsets in length units).
    """
    integ = make_integrator(integrator, model, backend=backend)
    a, b = model.initial_state(), model.initial_state()
    f = np.zeros((model.n, 3))
    ctrl = Control(forces=f)
    steps = int(round(t_end / dt))
    ts, offs, fs, br = [0.0], [0.0], [0.0], [1]
    for k in range(steps):
        f[point] = force_of_t(a.t)
        integ.step(a, b, ctrl, dt)
        a, b = b, a
        if (k + 1) % sample_every == 0 or k == steps - 1:
            ts.append(a.t)
            offs.append(float(np.linalg.norm(a.x[point] - model.rest[point])))
            fs.append(float(np.linalg.norm(force_of_t(a.t))))
            br.append(int(a.extending[point]))
    return np.array(ts), np.array(offs), np.array(fs), np.array(br), a


def static_cycle(model, point: int, force, levels: int = 11):
    """Quasi-static load cycle without viscous lag: static solves on the creep branch while
    loading (force ``s F``, s = 0..1) and on the relaxation branch (switched at the peak,
    scaled there) while unloading. Returns ``(s F magnitudes (2L-1,), offsets (2L-1,))``."""
    F = np.asarray(force, dtype=float)
    up = np.linspace(0.0, 1.0, levels)
    state = model.initial_state()
    mags, offs = [], []
    for s in up:
        state = static_solve(model, state, Control.point_force(model.n, point, s * F), branch="creep").state
        mags.append(float(s * np.linalg.norm(F)))
        offs.append(float(np.linalg.norm(state.x[point] - model.rest[point])))
    branch = "relax"
    for s in up[::-1][1:]:
        state = static_solve(model, state, Control.point_force(model.n, point, s * F), branch=branch).state
        branch = "state"
        mags.append(float(s * np.linalg.norm(F)))
        offs.append(float(np.linalg.norm(state.x[point] - model.rest[point])))
    return np.array(mags), np.array(offs)


def _first_time(t, cond):
    idx = np.nonzero(cond)[0]
    return float(t[idx[0]]) if len(idx) else None


def run(**options) -> dict:
    """Run E5 (options override the scene's [run] table)."""
    cfg = experiment_config(SCENE, options)
    rc = cfg["run"]
    lat = np.asarray(cfg["points"], dtype=float).reshape(3, 3, 3)
    point = load_particle(cfg, "e5.toml")
    F = np.asarray(cfg["load"]["force"], dtype=float)
    dt, integ, backend = float(rc["dt"]), str(rc["integrator"]), str(rc["backend"])
    every = int(rc["sample_every"])
    t_load, t_rel, t_cyc = float(rc["t_load"]), float(rc["t_release"]), float(rc["cycle_time"])

    two = build_model(lat, experiment_physics(cfg["physics"], "e5.toml"))
    vp = two.virtual
    # linear law: secant stiffness of the creep law at the two-law loaded offset of the point
    st = static_solve(two, two.initial_state(), Control.point_force(two.n, point, F), branch="creep")
    lstar = float(np.linalg.norm(st.state.x[point] - two.rest[point]))
    phi, _, _ = virtual_magnitude(np.array([lstar]), *vp.creep, vp.eps)
    h2 = float(phi[0] / lstar)
    ph = copy.deepcopy(cfg["physics"])
    ph["virtual"] = {**ph["virtual"], "creep": [0.0, h2, 0.0], "relax": [0.0, h2, 0.0]}
    lin = build_model(lat, experiment_physics(ph, "e5.toml (linear)"))

    def step_load(t):
        return F if t < t_load - 1e-12 else np.zeros(3)

    def cycle(t):
        s = t / t_cyc
        return F * (2 * s if s <= 0.5 else max(0.0, 2 - 2 * s))

    series, loops, finals = {}, {}, {}
    for name, model in (("two_law", two), ("linear", lin)):
        t, off, _, br, fin = simulate(model, point, step_load, t_load + t_rel, dt, integ, backend, every)
        series[name] = (t, off, br)
        finals[name] = float(np.abs(fin.x - model.rest).max())
        tc, offc, fc, _, _ = simulate(model, point, cycle, t_cyc, dt, integ, backend, every)
        loops[name] = (fc, offc)

    summary = {}
    for name, (t, off, _) in series.items():
        on = t < t_load
        l_loaded = float(off[on][-1])
        after = ~on
        summary[name] = {
            "loaded_offset": l_loaded,
            "time_to_90pct_loaded": _first_time(t, on & (off >= 0.9 * l_loaded)),
            "time_to_recover_10pct": (
                None if (r := _first_time(t[after], off[after] <= 0.1 * l_loaded)) is None else r - t_load
            ),
            "time_to_recover_1e-3": (
                None if (r := _first_time(t[after], off[after] <= 1e-3)) is None else r - t_load
            ),
            "final_offset": float(off[-1]),
        }
        fc, offc = loops[name]
        # loop area = closed integral of F d(offset) (energy lost per cycle, force*mm)
        summary[name]["cycle_loop_area"] = float(-np.trapezoid(offc, fc))
        summary[name]["cycle_max_offset"] = float(offc.max())
    sf, so2 = static_cycle(two, point, F)
    _, sol = static_cycle(lin, point, F)
    for name, so in (("two_law", so2), ("linear", sol)):
        summary[name]["static_loop_area"] = float(-np.trapezoid(so, sf))
    t, off2, br2 = series["two_law"]
    return {
        "cycle_static": {"force": sf.tolist(), "offset_two_law": so2.tolist(), "offset_linear": sol.tolist()},
        "time": t.tolist(),
        "offset_two_law": off2.tolist(),
        "offset_linear": series["linear"][1].tolist(),
        "branch_two_law": br2.tolist(),
        "cycle": {
            "force": loops["two_law"][0].tolist(),
            "offset_two_law": loops["two_law"][1].tolist(),
            "offset_linear": loops["linear"][1].tolist(),
        },
        "linear_h2": h2,
        "static_loaded_offset": lstar,
        "summary": summary,
        "final_error": finals,
        "t_load": t_load,
        "t_release": t_rel,
        "cycle_time": t_cyc,
        "force": F.tolist(),
        "particle": point,
        "virtual": {"creep": list(vp.creep), "relax": list(vp.relax), "c": vp.c, "eps": vp.eps},
    }


def plot(result: dict, path) -> None:
    """Offset against time (step load / release) and force against offset (cycle); PNG at ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(11, 4.3), dpi=110)
    t = np.asarray(result["time"])
    ax.plot(t, result["offset_two_law"], label="two laws (creep while extending, relaxation while shortening)")
    ax.plot(t, result["offset_linear"], "--", label=f"single linear law (h2 = {result['linear_h2']:.2f})")
    ax.axvline(result["t_load"], color="0.5", ls=":", lw=1)
    ax.text(result["t_load"], 0.02, " load removed", fontsize=8, color="0.4")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("offset of point 5 from rest (mm)")
    ax.set_title(f"E5: step load {tuple(result['force'])} on particle {result['particle']}, then release", fontsize=9)
    ax.legend(fontsize=7, loc="center right")
    cyc = result["cycle"]
    f = np.asarray(cyc["force"])
    n = len(f)
    half = int(np.argmax(f))
    o2 = np.asarray(cyc["offset_two_law"])
    ol = np.asarray(cyc["offset_linear"])
    ax2.plot(o2[: half + 1], f[: half + 1], color="tab:blue", label="two laws, loading (creep)")
    ax2.plot(o2[half:n], f[half:n], color="tab:green", label="two laws, unloading (relaxation)")
    ax2.plot(ol, f, "--", color="tab:orange", label="single linear law (up and down)")
    cs = result["cycle_static"]
    ax2.plot(cs["offset_two_law"], cs["force"], "k.:", lw=0.8, ms=4,
             label="two laws, static (no viscous lag): creep up, relaxation down")  # fmt: skip
    s = result["summary"]
    ax2.set_xlabel("offset of point 5 from rest (mm)")
    ax2.set_ylabel("force magnitude")
    ax2.set_title(
        f"slow load cycle ({result['cycle_time']:g} s): loop area two laws {s['two_law']['cycle_loop_area']:.2f}, "
        f"linear {s['linear']['cycle_loop_area']:.2f}",
        fontsize=8,
    )
    ax2.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def summary(result: dict) -> str:
    """The CLI's human summary: loop areas and recovery of both virtual-spring laws."""
    s2, sl = result["summary"]["two_law"], result["summary"]["linear"]
    fe = result["final_error"]
    return claim_table("E5: creep and relaxation of the virtual body springs", [
        (f"cycle loop area: two-law {s2['cycle_loop_area']:.3g}, linear "
         f"{sl['cycle_loop_area']:.3g} (force mm)", "two laws give a hysteresis loop",
         s2["cycle_loop_area"] > sl["cycle_loop_area"]),
        (f"static loop area: two-law {s2['static_loop_area']:.3g}, linear "
         f"{sl['static_loop_area']:.3g}", "the laws' own hysteresis (no viscous lag)",
         s2["static_loop_area"] > sl["static_loop_area"]),
        (f"recovery to 10 % of the loaded offset: two-law {_s(s2['time_to_recover_10pct'])}, "
         f"linear {_s(sl['time_to_recover_10pct'])}; left at the end {fe['two_law']:.2g} mm",
         "(figures only: the recovery's pace)", None),
    ])


def _s(seconds: float | None) -> str:
    return "not within the run" if seconds is None else f"{seconds:.2f} s"
