"""``tissue accuracy``: error against cost of every integrator, and time to equilibrium.

Standard scenes (``heart``: the default scene's 16 x 16 physics, dynamic law,
damped; ``lattice``: the bench model, 16 x 16, --quick skips it), two regimes:

Transient
    A drag (the viewer's pull: the centre particle towards a point 1 unit
    off the surface, stiffness 20, clamp 40) held from rest for ``T`` seconds
    (0.5 s; --quick 0.25 s). Error = ``max_i |x_i(T) - x_ref,i(T)| /
    max_i |x_ref,i(T) - x_i(0)|`` (relative position error) against a
    reference run of the same model: velocity Verlet (the most accurate
    scheme here, order 2) at ``dt_crit / 256``, checked by Richardson (its own
    estimated error is reported). Every integrator runs over a dt sweep
    ``dt = dt_crit * 2^-k`` (k = -3 .. 8; implicit also far above dt_crit);
    wall time is the run's own (numba backend). A run that diverges or ends
    with error > 1 is reported ``"unstable": true`` with its dt -- never
    omitted.
Precision
    The float32 spring path against float64 on both regimes (see :func:`precision_errors`).
Equilibrium
    A constant load on the centre particle along the surface normal
    (0.2 k_max l_median, about 20 % strain of the stiffest spring) from rest; wall time until ``residual <= tol |F|``
    and ``max speed <= tol |F|`` (run_to_equilibrium's criterion, tolerances
    relative to the load) for tol = 1e-2 .. 1e-6, per integrator at its
    fastest stable dt (leapfrog 0.9 dt_crit, the article's scheme at its
    guarded dt, implicit at 1, 10, 100 x dt_crit) and the static (Newton)
    solver.

``main(json_path, plot_path, quick)`` is what ``tissue accuracy`` calls.
"""

from __future__ import annotations

import functools
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from tissue.files import atomic_output, write_file_text
from tissue.names import INTEGRATOR_NAMES
from tissue_tools.bench.common import jsonable

__all__ = ["equilibrium_times", "main", "precision_errors", "run_accuracy", "transient_front"]

INTEGRATORS = INTEGRATOR_NAMES
TOLERANCES = (1e-2, 1e-3, 1e-4, 1e-5, 1e-6)


def _scene_model(name: str):
    if name == "heart":
        from tissue.scene import resolve_scene
        from tissue.simulation import Simulation

        return Simulation(resolve_scene("heart")).model
    from tissue_tools.bench.common import bench_model

    return bench_model(16)[0]


def _drag_control(model):
    from tissue.physics.state import Control, DragForce

    i = model.n // 2 + model.shape[1] // 2
    x = model.rest
    drag = DragForce.grab(x, x[i], radius=1.5 * float(np.median(model.springs.rest)),
                          target=x[i] + np.array([0.3, 0.0, 1.0]), stiffness=20.0, damping=0.1,
                          max_force=40.0, free=model.free)  # fmt: skip
    return Control(drags=(drag,))


def run_frames(model, integrator, dt, steps, control, precision="float64"):
    """(final State or None if diverged, wall seconds)."""
    from tissue.physics.integrators import make_integrator
    from tissue.physics.stability import SimulationDiverged

    integ = make_integrator(integrator, model, precision=precision)
    a, b = model.initial_state(), model.initial_state()
    t0 = time.perf_counter()
    try:
        with np.errstate(all="ignore"):
            for k in range(steps):
                integ.step(a, b, control, dt)
                a, b = b, a
                if k % 256 == 255 and not np.abs(a.x - model.rest).max() < 1e6:
                    return None, time.perf_counter() - t0
    except SimulationDiverged:
        return None, time.perf_counter() - t0
    return a, time.perf_counter() - t0


def transient_front(scene: str = "heart", T: float = 0.5, quick: bool = False, log=print) -> dict:
    """Error vs wall time of each integrator over a dt sweep (see the module doc)."""
    from tissue.stepping.autostep import damped_critical_dt

    model = _scene_model(scene)
    control = _drag_control(model)
    dtc = damped_critical_dt(model)[0]
    x0 = model.initial_state().x

    def ref_at(div):
        n = int(math.ceil(T / (dtc / div)))
        st, wall = run_frames(model, "verlet", T / n, n, control)
        return st, n, wall

    ref_lo, n_lo, _ = ref_at(64 if quick else 128)
    ref, n_ref, ref_wall = ref_at(128 if quick else 256)
    amp = float(np.abs(ref.x - x0).max())
    ref_err = float(np.abs(ref_lo.x - ref.x).max()) / amp / 3.0  # Richardson, order 2
    rows = []
    ks = range(-3, 7) if quick else range(-3, 9)
    for name in INTEGRATORS:
        kk = list(ks)
        if name == "implicit":
            kk = list(range(-7 if not quick else -6, 7 if not quick else 5))
        for k in kk:
            dt_target = dtc * 2.0 ** (-k)
            steps = max(1, int(math.ceil(T / dt_target)))
            if steps > (60_000 if quick else 200_000) or (name == "verlet" and steps >= n_ref):
                continue  # too long, or the reference run itself
            dt = T / steps
            st, wall = run_frames(model, name, dt, steps, control)
            if st is None:
                err, unstable = float("inf"), True
            else:
                err = float(np.abs(st.x - ref.x).max()) / amp
                unstable = not (err <= 1.0)
            rows.append({"integrator": name, "dt": dt, "dt_over_crit": dt / dtc, "steps": steps,
                         "error": err, "wall_s": wall, "unstable": bool(unstable)})  # fmt: skip
        log(f"transient {scene} {name}: " + ", ".join(
            f"dt/dtc={r['dt_over_crit']:.3g} " + ("UNSTABLE" if r["unstable"] else f"err {r['error']:.2g}")
            for r in rows if r["integrator"] == name))  # fmt: skip
    return {"scene": scene, "T": T, "dt_crit": dtc, "amplitude": amp,
            "reference": {"integrator": "verlet", "dt": T / n_ref, "steps": n_ref, "wall_s": ref_wall,
                          "estimated_error": ref_err},
            "rows": rows}  # fmt: skip


def equilibrium_times(scene: str = "heart", quick: bool = False, log=print) -> dict:
    """Wall time to residual tolerances 1e-2 .. 1e-6 (relative to the load) per integrator + Newton."""
    from tissue.physics import fast
    from tissue.physics.equilibrium import max_speed, static_solve
    from tissue.physics.forces import residual
    from tissue.physics.integrators import make_integrator
    from tissue.physics.stability import SimulationDiverged
    from tissue.physics.state import Control
    from tissue.stepping.autostep import damped_critical_dt, guard_step, normal_at

    model = _scene_model(scene)
    i = model.n // 2 + model.shape[1] // 2
    sp = model.springs
    fmag = 0.2 * float(sp.k.max()) * float(np.median(sp.rest))  # ~20 % strain of the stiffest spring
    forces = np.zeros((model.n, 3))
    forces[i] = fmag * normal_at(model, i)
    control = Control(forces=forces)
    dtc = damped_critical_dt(model)[0]
    kern = fast.FastKernel(model) if fast.NUMBA_AVAILABLE else None
    tols = TOLERANCES
    max_time = 20.0 if quick else 60.0
    settings = [("symplectic", 0.9 * dtc), ("verlet", 0.9 * dtc)]
    g = guard_step(model, "explicit", 0.9 * dtc)
    if g.integrator == "explicit":
        settings.append(("explicit", g.dt))
    settings += [("implicit", dtc), ("implicit", 10 * dtc), ("implicit", 100 * dtc)]
    rows = []
    for name, dt in settings:
        integ = make_integrator(name, model)
        a, b = model.initial_state(), model.initial_state()
        t0 = time.perf_counter()
        pending = list(tols)
        steps = 0
        check = 10 if name != "implicit" else 1
        try:
            while pending and time.perf_counter() - t0 < max_time:
                for _ in range(check):
                    integ.step(a, b, control, dt)
                    a, b = b, a
                steps += check
                F = kern.forces(a, control) if kern is not None else None
                res = residual(model, a, control, F)
                spd = max_speed(model, a)
                while pending and res <= pending[0] * fmag and spd <= pending[0] * fmag:
                    rows.append({"method": name, "dt": dt, "dt_over_crit": dt / dtc, "tol": pending[0],
                                 "wall_s": time.perf_counter() - t0, "steps": steps, "converged": True})
                    pending.pop(0)
        except SimulationDiverged:
            pass
        for tol in pending:
            rows.append({"method": name, "dt": dt, "dt_over_crit": dt / dtc, "tol": tol,
                         "wall_s": time.perf_counter() - t0, "steps": steps, "converged": False})
    for tol in tols:
        t0 = time.perf_counter()
        res = static_solve(model, model.initial_state(), control, tol=tol * fmag)
        rows.append({"method": "static (Newton)", "dt": None, "dt_over_crit": None, "tol": tol,
                     "wall_s": time.perf_counter() - t0, "steps": res.steps, "converged": res.converged})
    log(f"equilibrium {scene}: " + "; ".join(
        f"{r['method']}@{r['dt_over_crit'] if r['dt_over_crit'] is None else round(r['dt_over_crit'], 2)}"
        f" tol {r['tol']:g}: {r['wall_s'] * 1e3:.1f} ms" + ("" if r["converged"] else " (not reached)")
        for r in rows if r["tol"] in (1e-2, 1e-6)))  # fmt: skip
    return {"scene": scene, "load": fmag, "dt_crit": dtc, "rows": rows}


def precision_errors(scene: str = "heart", T: float = 0.5, quick: bool = False, log=print) -> dict:
    """The float32 spring path against float64 (``physics.precision``).

    Per explicit integrator at dt = 0.5 dt_crit: the transient of :func:`transient_front`
    (the drag held for T) in both precisions -> ``transient_error`` = ``max |x32(T) -
    x64(T)| / max |x64(T) - x(0)|``, beside ``float64_error`` (float64 against the Verlet
    reference at dt_crit / 256: the discretisation error the float32 error adds to); and
    the equilibrium under the constant load of :func:`equilibrium_times` (``steps`` steps,
    run until the float64 residual is below 1e-6 of the load) -> ``equilibrium_error`` =
    ``max |x32 - x64| / max |x64 - x(0)|``. Wall times of both runs (numba backend).
    """
    from tissue.physics import fast
    from tissue.physics.state import Control
    from tissue.stepping.autostep import damped_critical_dt, normal_at

    if not fast.NUMBA_AVAILABLE:
        return {"scene": scene, "rows": [], "skipped": "numba is not importable"}
    model = _scene_model(scene)
    control = _drag_control(model)
    dtc = damped_critical_dt(model)[0]
    x0 = model.initial_state().x
    n_ref = int(math.ceil(T / (dtc / (128 if quick else 256))))
    ref, _ = run_frames(model, "verlet", T / n_ref, n_ref, control)
    i = model.n // 2 + model.shape[1] // 2
    fmag = 0.2 * float(model.springs.k.max()) * float(np.median(model.springs.rest))
    forces = np.zeros((model.n, 3))
    forces[i] = fmag * normal_at(model, i)
    load = Control(forces=forces)
    rows = []
    for name in ("explicit", "symplectic", "verlet"):
        dt_target = 0.5 * dtc if name != "explicit" else 0.25 * dtc
        steps = max(1, int(math.ceil(T / dt_target)))
        dt = T / steps
        a, w64 = run_frames(model, name, dt, steps, control, "float64")
        b, w32 = run_frames(model, name, dt, steps, control, "float32")
        if a is None or b is None:
            rows.append({"integrator": name, "dt_over_crit": dt / dtc, "unstable": True})
            continue
        amp = float(np.abs(a.x - x0).max())
        eq_steps = int(math.ceil((4.0 if quick else 8.0) / dt))  # long enough to settle (damped)
        e64, _ = run_frames(model, name, dt, eq_steps, load, "float64")
        e32, _ = run_frames(model, name, dt, eq_steps, load, "float32")
        eq_amp = float(np.abs(e64.x - x0).max())
        rows.append({"integrator": name, "dt": dt, "dt_over_crit": dt / dtc, "T": T, "steps": steps,
                     "transient_error": float(np.abs(b.x - a.x).max()) / amp,
                     "float64_error": float(np.abs(a.x - ref.x).max()) / float(np.abs(ref.x - x0).max()),
                     "equilibrium_error": float(np.abs(e32.x - e64.x).max()) / eq_amp,
                     "equilibrium_steps": eq_steps, "wall_float64_s": w64, "wall_float32_s": w32,
                     "unstable": False})  # fmt: skip
    log(f"precision {scene}: " + "; ".join(
        f"{r['integrator']} float32 vs float64: transient {r['transient_error']:.2g} (float64 vs ref "
        f"{r['float64_error']:.2g}), equilibrium {r['equilibrium_error']:.2g}"
        for r in rows if not r["unstable"]))  # fmt: skip
    return {"scene": scene, "T": T, "dt_crit": dtc, "rows": rows}


def _front(rows):
    """Pareto front (error vs wall time) of the stable rows."""
    pts = sorted((r for r in rows if not r["unstable"]), key=lambda r: r["wall_s"])
    out, best = [], float("inf")
    for r in pts:
        if r["error"] < best:
            out.append(r)
            best = r["error"]
    return out


def scene_fronts(task: dict, log=None) -> dict:
    """One scene's transient front and equilibrium times: a study task
    (``{"scene": built-in name, "quick": bool}``, see tissue.studies.runner)."""
    from tissue.physics import fast

    log = log or (lambda _msg: None)
    if fast.NUMBA_AVAILABLE:
        fast.warmup()  # compile / load every kernel before anything is timed
    sc, quick = task["scene"], bool(task["quick"])
    tr = transient_front(sc, T=0.25 if quick else 0.5, quick=quick, log=log)
    tr["front"] = [{"integrator": r["integrator"], "dt": r["dt"], "error": r["error"], "wall_s": r["wall_s"]}
                   for r in _front(tr["rows"])]
    return {"transient": tr, "equilibrium": equilibrium_times(sc, quick=quick, log=log),
            "precision": precision_errors(sc, T=0.25 if quick else 0.5, quick=quick, log=log)}


def run_accuracy(quick: bool = False, log=print, scheduler: str | None = "serial") -> dict:
    """Both regimes on the standard scenes; JSON-serialisable.

    Each scene is one task of :func:`tissue.studies.runner.run_tasks`; the default
    ``scheduler="serial"`` times every run alone on this machine (workers sharing
    cores would distort the wall-time axis of the fronts)."""
    from tissue.studies.runner import run_tasks

    t0 = time.perf_counter()
    scenes = ("heart",) if quick else ("heart", "lattice")
    fn = functools.partial(scene_fronts, log=log) if scheduler == "serial" else scene_fronts
    parts = run_tasks(fn, [{"scene": sc, "quick": quick} for sc in scenes], scheduler=scheduler)
    out = {"quick": bool(quick), "transient": [p["transient"] for p in parts],
           "equilibrium": [p["equilibrium"] for p in parts], "precision": [p["precision"] for p in parts]}
    out["summary"] = _summary(out)
    out["elapsed_s"] = time.perf_counter() - t0
    return out


def _summary(out) -> dict:
    """What to use when: the cheapest stable setting per error level, and the fastest equilibrium."""
    summ = {}
    for tr in out["transient"]:
        levels = {}
        for tol in (1e-1, 1e-2, 1e-3, 1e-4):
            ok = [r for r in tr["rows"] if not r["unstable"] and r["error"] <= tol]
            if ok:
                best = min(ok, key=lambda r: r["wall_s"])
                levels[f"{tol:g}"] = {"integrator": best["integrator"], "dt_over_crit": best["dt_over_crit"],
                                      "wall_s": best["wall_s"], "error": best["error"]}  # fmt: skip
        unstable = sorted({(r["integrator"], round(r["dt_over_crit"], 3)) for r in tr["rows"] if r["unstable"]})
        summ[tr["scene"]] = {"cheapest_for_error": levels,
                             "unstable": [{"integrator": a, "dt_over_crit": b} for a, b in unstable]}
    for eq in out["equilibrium"]:
        fastest = {}
        for tol in TOLERANCES:
            ok = [r for r in eq["rows"] if r["tol"] == tol and r["converged"]]
            if ok:
                b = min(ok, key=lambda r: r["wall_s"])
                fastest[f"{tol:g}"] = {"method": b["method"], "dt_over_crit": b["dt_over_crit"], "wall_s": b["wall_s"]}
        summ[eq["scene"]]["fastest_equilibrium"] = fastest
    return summ


def summary_text(summ: dict) -> str:
    """:func:`_summary` as lines for a person: per scene, the cheapest stable setting per
    error level, the unstable settings and the fastest equilibrium per tolerance."""
    lines = []
    for scene, s in summ.items():
        lines.append(f"{scene}:")
        for tol, b in s.get("cheapest_for_error", {}).items():
            lines.append(f"  error <= {tol}: {b['integrator']} at dt = {b['dt_over_crit']:.3g} "
                         f"dt_crit, {b['wall_s']:.3g} s (error {b['error']:.2g})")
        if s.get("unstable"):
            lines.append("  unstable: " + ", ".join(f"{u['integrator']} at {u['dt_over_crit']:g} "
                                                    "dt_crit" for u in s["unstable"]))
        for tol, b in s.get("fastest_equilibrium", {}).items():
            lines.append(f"  equilibrium to {tol}: {b['method']} at {b['dt_over_crit']:.3g} "
                         f"dt_crit, {b['wall_s']:.3g} s")
    return "\n".join(lines)


def plot(result: dict, path) -> None:
    """Transient fronts (error vs wall time) and equilibrium times, one row per scene (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(result["transient"])
    fig, axes = plt.subplots(n, 2, figsize=(12, 4.6 * n), squeeze=False)
    colors = {"explicit": "C3", "symplectic": "C0", "verlet": "C2", "implicit": "C1", "static (Newton)": "k"}
    for row, (tr, eq) in enumerate(zip(result["transient"], result["equilibrium"], strict=True)):
        ax = axes[row, 0]
        top = max([r["error"] for r in tr["rows"] if not r["unstable"]] + [1.0]) * 3
        for name in INTEGRATORS:
            rs = [r for r in tr["rows"] if r["integrator"] == name]
            st = [r for r in rs if not r["unstable"]]
            un = [r for r in rs if r["unstable"]]
            ax.loglog([r["wall_s"] for r in st], [r["error"] for r in st], "o-", color=colors[name],
                      label=name, ms=4)  # fmt: skip
            if un:
                ax.loglog([max(r["wall_s"], 1e-5) for r in un], [top] * len(un), "x", color=colors[name], ms=8,
                          label=f"{name} unstable (dt/dt_crit {min(r['dt_over_crit'] for r in un):.2g}+)")
        fr = tr.get("front", [])
        if fr:
            ax.loglog([r["wall_s"] for r in fr], [r["error"] for r in fr], "k--", lw=1, alpha=0.6, label="front")
        ax.axhline(tr["reference"]["estimated_error"], color="gray", ls=":", lw=1, label="reference error (est.)")
        ax.set_xlabel("wall time of the run (s)")
        ax.set_ylabel(f"relative position error at T = {tr['T']} s")
        ax.set_title(f"{tr['scene']}: transient (drag), dt sweep; x = unstable")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
        ax = axes[row, 1]
        methods = []
        for r in eq["rows"]:
            key = (r["method"], r["dt_over_crit"])
            if key not in methods:
                methods.append(key)
        for meth, dtr in methods:
            rs = [r for r in eq["rows"] if r["method"] == meth and r["dt_over_crit"] == dtr and r["converged"]]
            if not rs:
                continue
            lab = meth if dtr is None else f"{meth} dt={dtr:.2g} dt_crit"
            style = "s-" if meth.startswith("static") else ("o-" if meth != "implicit" else "^--")
            ax.loglog([r["tol"] for r in rs], [r["wall_s"] for r in rs], style, color=colors.get(meth, "C5"),
                      label=lab, ms=4, alpha=0.9 if meth != "implicit" else 0.5 + 0.15 * math.log10(dtr))
        ax.invert_xaxis()
        ax.set_xlabel("residual tolerance (relative to the load)")
        ax.set_ylabel("wall time to reach it (s)")
        ax.set_title(f"{eq['scene']}: equilibrium under a constant load")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    with atomic_output(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


def main(json_path=None, plot_path=None, quick: bool = False, scheduler: str | None = "serial") -> int:
    """``tissue accuracy``: run both regimes, write JSON (file or stdout) and the plot; exit 0."""

    def log(msg):
        print(msg, file=sys.stderr if json_path is None else sys.stdout, flush=True)

    result = run_accuracy(quick=quick, log=log, scheduler=scheduler)
    if plot_path is not None:
        Path(plot_path).parent.mkdir(parents=True, exist_ok=True)
        plot(result, plot_path)
        log(f"wrote {plot_path}")
    text = json.dumps(jsonable(result), indent=1)
    if json_path is None:
        print(text)
    else:
        write_file_text(json_path, text)
        log(f"wrote {json_path}")
    log(summary_text(result["summary"]))  # the JSON went to its file (or is stdout)
    return 0
