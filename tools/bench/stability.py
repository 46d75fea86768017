"""The stability matrix and the dt-limit table (``tissue bench --stability``).

``growth_rate`` / ``measured_dt_limit`` measure the linearised step map's growth (1/step) and
the largest stable dt (s) by bisection; ``stability_matrix`` runs every extreme case through
the guarded stepper; ``dt_limit_table`` compares predicted and measured explicit limits.
"""

from __future__ import annotations

import math
import time

import numpy as np

from tissue.errors import DataError, ParameterError, SceneError, TissueError
from tissue.names import LAW_NAMES


def growth_rate(model, integrator, dt, steps=1500, seed=0, amp=1e-6):
    """Asymptotic log-amplification per step of the linearised step map at rest (1/step).

    A tiny random position perturbation (size ``amp`` so the model stays linear) is
    stepped ``steps`` times and renormalised every 25 steps (power iteration of the
    step map); the rate is the mean log growth of the energy norm over the second half.
    > 0: unstable; a diverged (non-finite) run counts as +inf.
    """
    from tissue.physics.forces import force_jacobians
    from tissue.physics.integrators import make_integrator
    from tissue.physics.stability import SimulationDiverged

    rng = np.random.default_rng(seed)
    integ = make_integrator(integrator, model)
    a = model.initial_state()
    Kx, _ = force_jacobians(model, a)
    K = (-Kx).tocsr()
    m3 = np.repeat(model.mass, 3)
    a.x += amp * rng.standard_normal(a.x.shape)
    model.apply_fixed(a)
    b = a.copy()

    def size(st):
        # energy norm sqrt(v^T M v + dx^T K dx): constant for an undamped linear oscillation,
        # so slow modes do not fake a growth over a short run
        dx = (st.x - model.rest).reshape(-1)
        vv = st.v.reshape(-1)
        return math.sqrt(max(float(vv @ (m3 * vv)) + float(dx @ (K @ dx)), 0.0))

    logs = []
    n0 = size(a)
    try:
        with np.errstate(all="ignore"):
            for k in range(1, steps + 1):
                integ.step(a, b, None, dt)
                a, b = b, a
                if k % 25 == 0:
                    n1 = size(a)
                    if not (math.isfinite(n1) and n1 > 0):
                        return float("inf")
                    logs.append(math.log(n1 / n0) / 25.0)
                    scale = amp / n1
                    a.x[:] = model.rest + (a.x - model.rest) * scale
                    a.v *= scale
                    n0 = size(a)
    except SimulationDiverged:
        return float("inf")
    tail = logs[len(logs) // 2:]
    return float(np.mean(tail)) if tail else 0.0


def measured_dt_limit(model, integrator="symplectic", steps=1500, lo=None, hi=None, iters=14, seed=0,
                      tol=1e-3):  # fmt: skip
    """Largest dt whose linearised step map does not grow (bisection on :func:`growth_rate`).

    Stable: asymptotic growth rate <= ``tol`` per step. The leapfrog schemes jump from
    ~0 (their modified energy oscillates: |rate| < 1e-3) to > 0.2 just past the limit,
    so the default tol = 1e-3 is sharp; the article's scheme grows slowly near its
    limit: use tol ~ 1e-6 and ~4000 steps there. Returns the midpoint of the final bracket (s).
    """
    from tissue.physics.stability import critical_dt

    guess = critical_dt(model, method="power")
    if not math.isfinite(guess):
        guess = 1.0
    lo = 0.5 * guess if lo is None else lo
    hi = 2.0 * guess if hi is None else hi

    def stable(dt):
        return growth_rate(model, integrator, dt, steps, seed) <= tol

    while not stable(lo) and lo > 1e-12:
        hi = lo
        lo *= 0.5
    while stable(hi) and hi < 1e6:
        lo = hi
        hi *= 2.0
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        if stable(mid):
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def _plane_model(N=8, k=1.0, mass=1.0, c=0.0, gamma=0.0, law="linear", virtual=None, fixed="corners",
                 lattice=None, families=("structural", "shear", "bending", "reinforcing"), h=0.0):  # fmt: skip
    from tissue.physics.model import build_model
    from tissue.physics.params import FamilyParams, PhysicsParams, VirtualParams

    fams = {name: FamilyParams(enabled=name in families, k=k, c=c, law=law, h=h)
            for name in ("structural", "shear", "bending", "reinforcing")}
    vp = VirtualParams(enabled=False) if virtual is None else VirtualParams(**virtual)
    if lattice is None:
        i, j = np.meshgrid(np.arange(N, dtype=float), np.arange(N, dtype=float), indexing="ij")
        lattice = np.stack([i, j, 0.05 * np.sin(i) * np.cos(j)], -1)
    return build_model(lattice, PhysicsParams(families=fams, virtual=vp, mass=mass, fixed=fixed,
                                              global_damping=gamma))


def _run_guarded(model, integrator, dt, steps, control=None, bound=None):
    """Run ``steps`` requested steps of dt through GuardedStepper (guard_step + re-guard on
    divergence); outcome dict: bounded | auto-<action> | diverged | FAIL."""
    from tissue.physics.stability import SimulationDiverged
    from tissue_tools.guarded import GuardedStepper

    stepper = GuardedStepper(model, integrator, dt)
    first = stepper.decision
    a = model.initial_state()
    rng = np.random.default_rng(1)
    a.x += 1e-3 * rng.standard_normal(a.x.shape)
    model.apply_fixed(a)
    bound = stepper.bound if bound is None else bound  # the runaway criterion (as tissue.simulation)
    t0 = time.perf_counter()
    worst = 0.0
    k = 0
    try:
        for k in range(steps):
            a = stepper.advance(a, control)
            if k % 8 == 0 or k == steps - 1:
                worst = max(worst, float(np.abs(a.x - model.rest).max()))
                if not (math.isfinite(worst) and worst <= bound):
                    break
    except SimulationDiverged as exc:  # accepted up front, diverged mid-run (stopped cleanly)
        return {"outcome": "diverged", "message": str(exc), "finite": True, "steps_done": k,
                "seconds": time.perf_counter() - t0}
    finite = bool(a.is_finite())
    ok = finite and worst <= bound
    d = stepper.decision
    action = first.action if stepper.regards == 0 else "re-guarded"
    outcome = ("bounded" if action == "ok" else "auto-" + action) if ok else "FAIL"
    msg = first.message + ("; " + "; ".join(stepper.messages[-2:]) if stepper.messages else "")
    return {"outcome": outcome, "integrator": d.integrator, "dt": d.dt, "substeps": d.substeps,
            "finite": finite, "max_deviation": worst, "bound": bound, "message": msg,
            "regards": stepper.regards, "seconds": time.perf_counter() - t0}  # fmt: skip


def _refused(fn):
    try:
        fn()
    except (TissueError, ParameterError, SceneError, DataError) as exc:
        return {"outcome": "refused", "message": str(exc), "finite": True}
    return {"outcome": "FAIL", "message": "accepted a value that should be refused", "finite": True}


def stability_matrix(quick: bool = False, log=print) -> list:
    """The stability matrix. Every row: {"case", "outcome", ...}; outcome is
    ``bounded`` | ``auto-substepped`` | ``auto-implicit`` | ``auto-symplectic`` |
    ``auto-re-guarded`` (a step diverged under load and was redone with more substeps /
    implicit) | ``refused`` (refused up front: the input was rejected) | ``diverged`` (accepted,
    then a step diverged mid-run after ``steps_done`` steps and the run stopped cleanly with a
    finite state) | ``FAIL`` (never expected). ``quick``: the CI subset (small lattices, fewer steps)."""
    rows = []
    steps = 100 if quick else 400
    N = 6 if quick else 10

    def add(case, res, **extra):
        res = {"case": case, **extra, **res}
        rows.append(res)
        log(f"  {case}: {res['outcome']} ({res.get('message', '')[:100]})")

    # stiffness x dt x mass, symplectic Euler (the default scene's scheme)
    ks = (1e-3, 1.0, 1e3, 1e6)
    dts = (1e-5, 1e-3, 0.5) if not quick else (1e-3, 0.5)
    masses = (1e-3, 1.0, 1e3) if not quick else (1e-3, 1e3)
    for k in ks:
        for dt in dts:
            for mass in masses:
                if quick and dt == 1e-3 and mass != 1e-3:
                    continue
                model = _plane_model(N, k=k, mass=mass, c=0.01 * k, gamma=0.1)
                add(f"k={k:g} dt={dt:g} m={mass:g}", _run_guarded(model, "symplectic", dt, steps // 4),
                    k=k, dt_requested=dt, mass=mass)  # fmt: skip
    # integrators at a too-large dt
    for integ in ("explicit", "verlet", "implicit"):
        model = _plane_model(N, k=1e3, mass=1.0, c=1.0, gamma=0.5)
        add(f"{integ} k=1e3 dt=0.05", _run_guarded(model, integ, 0.05, steps // 4), integrator_requested=integ)
    # large forces
    for F in (1e3, 1e6):
        for law in LAW_NAMES:
            model = _plane_model(N, k=10.0, mass=1.0, c=0.5, gamma=1.0, law=law,
                                 h={"linear": 0.0, "dynamic": 5.0, "exponential": 0.5}[law])
            from tissue.physics.equilibrium import static_solve
            from tissue.physics.state import Control

            f = np.zeros((model.n, 3))
            f[model.n // 2 + N // 2, 2] = F
            control = Control(forces=f)
            try:
                with np.errstate(all="ignore"):
                    st = static_solve(model, model.initial_state(), control, tol=1e-6 * F, max_iter=100)
                static_dev = float(np.abs(st.state.x - model.rest).max()) if st.converged else float("nan")
            except TissueError:
                static_dev = float("nan")
            res = _run_guarded(model, "symplectic", 1e-3, steps, control)
            add(f"force {F:g} law={law}", res, static_deviation=static_dev,
                overshoot=res.get("max_deviation", float("nan")) / static_dev)  # fmt: skip
    # damping extremes
    add("zero damping symplectic", _run_guarded(_plane_model(N, k=10.0, c=0.0, gamma=0.0), "symplectic", 0.05, steps))
    add("zero damping article explicit", _run_guarded(_plane_model(N, k=10.0, c=0.0, gamma=0.0), "explicit", 0.01, steps))
    add("huge damping c=1e6", _run_guarded(_plane_model(N, k=10.0, c=1e6, gamma=0.0), "symplectic", 1e-3, steps // 4))
    add("huge global damping 1e6", _run_guarded(_plane_model(N, k=10.0, gamma=1e6), "verlet", 1e-3, steps // 4))
    # degenerate geometry
    i, j = np.meshgrid(np.arange(N, dtype=float), np.arange(N, dtype=float), indexing="ij")
    lat = np.stack([i, j, np.zeros_like(i)], -1)
    lat[1, 1] = lat[1, 2]  # two coincident particles: zero-length springs
    from tissue.physics.state import Control

    f = np.zeros((N * N, 3))
    f[N + 1] = (0.0, 0.0, 1.0)
    add("zero-length springs", _run_guarded(_plane_model(lattice=lat, k=10.0, c=0.1, gamma=0.5),
                                            "symplectic", 1e-2, steps, Control(forces=f)))  # fmt: skip
    lat0 = np.zeros((N, N, 3))
    add("all particles coincident", _run_guarded(_plane_model(lattice=lat0 + 1.0, k=10.0, c=0.1, gamma=0.5),
                                                 "symplectic", 1e-2, steps, Control(forces=f), bound=1e3))  # fmt: skip
    # h3 near l = 0 (steep ramp): virtual springs only
    for eps in (1e-2, 1e-6):
        model = _plane_model(N, k=1.0, c=0.1, gamma=0.5,
                             virtual={"creep": (0.0, 1.0, 5.0), "relax": (0.0, 1.0, 5.0), "c": 0.1, "eps": eps})
        add(f"h3=5 eps={eps:g}", _run_guarded(model, "symplectic", 1e-2, steps), eps=eps)
    # geometry operators: single patches up to 12 x 12
    from tissue.geometry.operators import surface_operator

    for m in (3, 4, 6, 8, 10, 12) if not quick else (3, 8, 12):
        for method in ("auto", "bezier"):
            try:
                op = surface_operator(m, m, 64, 64, method)
                W = op.W.toarray() if hasattr(op.W, "toarray") else np.asarray(op.W)
                leb = float(np.abs(W).sum(axis=1).max())
                rng = np.random.default_rng(m)
                D = rng.standard_normal((m, m, 3))
                S = op.apply(D)
                finite = bool(np.isfinite(S).all())
                res = {"outcome": "bounded" if finite else "FAIL", "finite": finite,
                       "message": f"{op.method}: max |W| row sum (Lebesgue, data amplification) {leb:.3g}",
                       "lebesgue": leb, "operator": op.method}  # fmt: skip
            except TissueError as exc:
                res = {"outcome": "refused", "message": str(exc), "finite": True}
            add(f"patch {m}x{m} {method}", res)
    # NaN / inf in data and inputs
    from tissue.data.loaders import validate_frames
    from tissue.physics.model import build_model
    from tissue.physics.params import default_params

    bad = np.zeros((2, 3, 3, 3))
    bad[1, 1, 1, 2] = np.nan
    add("NaN in data frames", _refused(lambda: validate_frames(bad, "bench")))
    bad2 = np.zeros((1, 3, 3, 3))
    bad2[0, 0, 0, 0] = np.inf
    add("inf in data frames", _refused(lambda: validate_frames(bad2, "bench")))
    lat_nan = lat.copy()
    lat_nan[2, 2, 0] = np.nan
    add("NaN rest lattice", _refused(lambda: build_model(lat_nan, default_params())))
    nan_mass = default_params()
    nan_mass.mass = float("nan")
    add("NaN mass", _refused(lambda: build_model(lat, nan_mass)))
    add("negative stiffness", _refused(lambda: _plane_model(N, k=-1.0)))
    add("dt = inf", _refused(lambda: _run_guarded(_plane_model(N), "symplectic", float("inf"), 1)))
    from tissue.scene import resolve_scene
    from tissue.simulation import Simulation

    sim = Simulation(resolve_scene("heart"))
    add("NaN load via Simulation.set_load", _refused(lambda: sim.set_load(5, [0.0, float("nan"), 0.0])))
    add("inf drag point", _refused(lambda: sim.begin_drag("x", [np.inf, 0.0, 0.0])))
    add("NaN dt in scene", _refused(lambda: sim.update_params({"physics": {"dt": float("nan")}})))
    return rows


def dt_limit_table(quick: bool = False, log=print) -> list:
    """Predicted (2 / sqrt(lambda_max(M^-1 K)), power iteration and Gershgorin) vs measured
    (bisection) explicit limits of symplectic Euler on undamped models; ratio measured/predicted."""
    from tissue.physics.stability import critical_dt
    from tissue.stepping.autostep import damped_critical_dt

    cases = [("4x4 k=1 m=1", dict(N=4)), ("8x8 k=1 m=1", dict(N=8)),
             ("8x8 k=1e4 m=1e-2", dict(N=8, k=1e4, mass=1e-2)),
             ("8x8 dynamic h=5 (at rest)", dict(N=8, law="dynamic", h=5.0)),
             ("8x8 structural only", dict(N=8, families=("structural",))),
             ("8x8 + virtual", dict(N=8, virtual={"creep": (0.0, 3.0, 0.0), "relax": (0.0, 3.0, 0.0), "c": 0.0}))]
    if not quick:
        cases += [("16x16 k=1 m=1", dict(N=16)), ("16x16 k=1e6 m=1e3", dict(N=16, k=1e6, mass=1e3)),
                  ("8x8 damped c=0.05 gamma=0.2", dict(N=8, c=0.05, gamma=0.2))]
    rows = []
    for name, kw in cases:
        model = _plane_model(**kw)
        pred_power = critical_dt(model, method="power", iterations=200)
        pred_gersh = critical_dt(model, method="gershgorin")
        pred_damped = damped_critical_dt(model, iterations=200)[0]
        meas = measured_dt_limit(model, steps=800 if quick else 1500, iters=10 if quick else 14)
        damped = kw.get("c", 0.0) > 0 or kw.get("gamma", 0.0) > 0
        pred = pred_damped if damped else pred_power
        row = {"case": name, "predicted_power": pred_power, "predicted_gershgorin": pred_gersh,
               "predicted_damped": pred_damped, "measured": meas, "ratio": meas / pred,
               "within_10pct": bool(abs(meas / pred - 1.0) <= 0.10)}  # fmt: skip
        rows.append(row)
        log(f"  dt limit {name}: predicted {pred:.4g} (gershgorin {pred_gersh:.4g}), measured {meas:.4g}, "
            f"ratio {meas / pred:.3f}")
    return rows
