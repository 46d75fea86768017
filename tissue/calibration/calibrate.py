"""Calibration: fit a scene's physics parameters to a measurement.

Nonlinear least squares, ``scipy.optimize.least_squares(method="trf")`` with
bounds, on the residuals of :class:`tissue.calibration.problem.Problem`
(equilibria by the static solver with IFT gradients, time series by the
integrators). Several starts (the scene's values, then log-uniform guesses
within a factor 10 of them, clipped to the bounds, seeded) run as independent
tasks of :func:`tissue.studies.runner.run_tasks`; the best (least cost) wins.
At the optimum: standard errors, correlation matrix and identifiability
warnings (:func:`tissue.calibration.stats.fit_statistics`), the distance of
every measured point (length units), wall time and number of solves.

A caller that may cancel passes ``should_stop`` (() -> bool, e.g. an Event's ``is_set``):
the residuals, Jacobians and static solves ask it as they go and raise
:class:`~tissue.calibration.problem.Cancelled` when it answers True (on a Dask
scheduler it is asked as each start finishes).
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable

import numpy as np
from pydantic import ValidationError
from scipy.optimize import least_squares

from tissue.calibration.diagnostics import cancelling_scale, fit_warnings, no_effect_reason
from tissue.calibration.measurement import (
    Load,
    LoadCase,
    Measurement,
    TimeSeries,
    measurement_from_dict,
)
from tissue.calibration.parameters import FitParam, parse_fit
from tissue.calibration.problem import Cancelled, Problem, equilibrium, forces_of, simulate
from tissue.calibration.profile import CHI2_95, profile_interval
from tissue.calibration.stats import fit_statistics, interval
from tissue.errors import DataError, ParameterError, TissueError
from tissue.physics.stability import SimulationDiverged
from tissue.scene import Scene, format_validation_error
from tissue.studies.runner import run_tasks
from tissue.studies.scenes import scene_from_toml, scene_model, scene_to_toml, scene_with

__all__ = ["DOWN_WEIGHT", "LOSSES", "Cancelled", "calibrate", "fit_task", "fitted_scene",
           "loss_cost", "loss_weights", "protocol_measurement", "stable_as_written",
           "start_points", "synthetic_measurement"]


def start_points(x0: np.ndarray, lo: np.ndarray, hi: np.ndarray, starts: int,
                 seed: int = 0) -> list[np.ndarray]:
    """Initial guesses (each (P,)): ``x0`` itself, then ``x0 * 10^U(-1, 1)`` (1 where x0 = 0)."""
    if starts < 1:
        raise ParameterError(f"--starts {starts}: expected >= 1")
    rng = np.random.default_rng(seed)
    base = np.where(x0 > 0, x0, 1.0)
    pts = [x0] + [base * 10.0 ** rng.uniform(-1.0, 1.0, len(x0)) for _ in range(starts - 1)]
    return [np.clip(p, lo, hi) for p in pts]


#: what a model solve at a trial point may raise: that point is a rejected step
SOLVE_FAILURES = (TissueError, SimulationDiverged, np.linalg.LinAlgError, RuntimeError,
                  ArithmeticError)
#: a rejected point's residuals: this many times the start's largest residual
REJECTED_SCALE = 1e3


class _RejectFailedSolves:
    """``prob.residuals`` for the optimiser, with a failed solve (or non-finite residuals)
    answered by large residuals (:data:`REJECTED_SCALE` x the start's largest), so the
    trust-region step is rejected and shrunk instead of the whole fit aborting. A failure
    at the start itself is raised (there is no step to reject)."""

    def __init__(self, prob: Problem) -> None:
        self.prob, self.rejected, self._bad = prob, 0, None

    def __call__(self, x: np.ndarray) -> np.ndarray:
        try:
            r = self.prob.residuals(x)
        except SOLVE_FAILURES:
            if self._bad is None:
                raise
            r = None
        if r is not None and np.isfinite(r).all():
            if self._bad is None:
                self._bad = np.full(len(r), REJECTED_SCALE * max(1.0, float(np.abs(r).max())))
            return r
        if self._bad is None:
            raise SimulationDiverged("the residuals at the start are not finite")
        self.rejected += 1
        return self._bad


#: robust losses (scipy's ``least_squares``): rho(z) of z = (r / f)^2 and its weight rho'(z)
LOSSES = ("linear", "soft_l1", "huber")
#: a point is named as down-weighted when a coordinate's weight rho'(z) falls below this
DOWN_WEIGHT = 0.5


def loss_weights(r: np.ndarray, loss: str, f_scale: float) -> np.ndarray:
    """Weights rho'(z) (M,) of residuals ``r`` (M,) under ``loss`` with z = (r / f_scale)^2:
    1 (linear), 1 / sqrt(1 + z) (soft_l1), min(1, 1 / sqrt(z)) (huber)."""
    z = (np.asarray(r, dtype=np.float64) / f_scale) ** 2
    if loss == "soft_l1":
        return 1.0 / np.sqrt(1.0 + z)
    if loss == "huber":
        return np.where(z <= 1.0, 1.0, 1.0 / np.sqrt(np.maximum(z, 1.0)))
    return np.ones_like(z)


def loss_cost(r: np.ndarray, loss: str, f_scale: float) -> float:
    """The fit's cost of residuals ``r`` (M,): ``sum f^2 rho((r / f)^2)`` with scipy's rho
    (linear: z; soft_l1: 2 (sqrt(1 + z) - 1); huber: z up to 1, then 2 sqrt(z) - 1)."""
    z = (np.asarray(r, dtype=np.float64) / f_scale) ** 2
    if loss == "soft_l1":
        rho = 2.0 * (np.sqrt(1.0 + z) - 1.0)
    elif loss == "huber":
        rho = np.where(z <= 1.0, z, 2.0 * np.sqrt(np.maximum(z, 1.0)) - 1.0)
    else:
        rho = z
    return float(f_scale ** 2 * rho.sum())


class _Scale:
    """The optimiser's variables: ``u = log p`` for a parameter bounded below by 0 that
    starts above 0 (its natural scale: a stiffness is as likely halved as doubled, and a
    step can never cross 0), ``u = p`` for the others. ``log`` (P,) bool."""

    def __init__(self, prob: Problem, x0: np.ndarray, scale: str) -> None:
        self.log = (np.array([q.lo >= 0.0 for q in prob.params]) & (x0 > 0.0)
                    if scale == "log" else np.zeros(len(x0), dtype=bool))
        with np.errstate(divide="ignore"):
            self.lower = np.where(self.log, np.log(np.maximum(prob.lower, 0.0)), prob.lower)
            self.upper = np.where(self.log, np.log(prob.upper), prob.upper)

    def u(self, p: np.ndarray) -> np.ndarray:
        return np.where(self.log, np.log(np.where(self.log, p, 1.0)), p)

    def p(self, u: np.ndarray) -> np.ndarray:
        return np.where(self.log, np.exp(np.where(self.log, u, 0.0)), u)


def _fit(prob: Problem, x0: np.ndarray, max_nfev: int, scale: str = "log",
         loss: str = "linear", f_scale: float = 3.0) -> dict:
    t0, s0 = time.perf_counter(), prob.solves
    out = {"x0": x0.tolist(), "x": None, "cost": None, "nfev": 0, "njev": 0, "success": False}
    fun = _RejectFailedSolves(prob)
    sc = _Scale(prob, x0, scale)

    def jac(u: np.ndarray) -> np.ndarray:
        p = sc.p(u)
        return prob.jacobian(p) * np.where(sc.log, p, 1.0)  # dp/du = p on the log scale

    try:
        u0 = np.clip(sc.u(x0), sc.lower, sc.upper)
        res = least_squares(lambda u: fun(sc.p(u)), u0, jac=jac,
                            bounds=(sc.lower, sc.upper), method="trf", x_scale="jac",
                            loss=loss, f_scale=f_scale,
                            ftol=1e-12, xtol=1e-12, gtol=1e-12, max_nfev=max_nfev)
        x = np.clip(sc.p(res.x), prob.lower, prob.upper)  # exp's last bit
        out.update(x=x.tolist(), cost=float(2.0 * res.cost), nfev=int(res.nfev),
                   njev=int(res.njev or 0), success=bool(res.status > 0), message=res.message)
    except SOLVE_FAILURES as exc:
        out["message"] = f"{type(exc).__name__}: {exc}"
    out.update(solves=prob.solves - s0, wall_time=time.perf_counter() - t0,
               rejected_steps=fun.rejected)
    return out


def fit_task(task: dict, should_stop: Callable[[], bool] | None = None) -> dict:
    """One start of a calibration as a study task (plain data in, plain data out).

    task: ``{"scene": TOML text, "measurement": dict (with its rest lattice),
    "params": [[name, path, lo, hi], ...], "x0": [P], "gradient", "max_nfev", "scale",
    "loss", "f_scale"}`` (:func:`calibrate`'s arguments);
    should_stop: see the module docstring (in-process schedulers only).
    """
    scene = scene_from_toml(task["scene"], "calibration task scene")
    meas = measurement_from_dict(task["measurement"], "calibration task measurement")
    params = [FitParam(*p) for p in task["params"]]
    prob = Problem(scene, meas, params, gradient=task["gradient"], should_stop=should_stop)
    return _fit(prob, np.asarray(task["x0"], dtype=np.float64), int(task["max_nfev"]),
                task.get("scale", "log"), task.get("loss", "linear"), task.get("f_scale", 3.0))


def _clean(x):
    return float(x) if x is not None and math.isfinite(x) else None


def calibrate(scene: Scene, measurement: Measurement, fit: list[str] | list[FitParam],
              starts: int = 1, seed: int = 0, scheduler: str | None = "serial",
              gradient: str = "ift", max_nfev: int = 100, workers: int | None = None,
              progress: Callable[[int, int], None] | None = None,
              should_stop: Callable[[], bool] | None = None, scale: str = "log",
              loss: str = "linear", f_scale: float = 3.0, profile: bool = False) -> dict:
    """Fit ``fit`` parameters of ``scene`` to ``measurement``; returns a JSON-ready report.

    Report keys: ``parameters`` [{name, value, stderr, initial, lo, hi, interval {lo, hi,
    scale}}] (the 95 % interval: :func:`tissue.calibration.stats.interval`),
    ``correlation`` (P x P), ``warnings``, ``unidentifiable``, ``residual``
    {rms, max, points [{case, time, particle, residual}]} (length units),
    ``cost`` (sum of squared weighted residuals), ``dof``, ``sigma_scale``,
    ``absolute_sigma``, ``starts`` (each start's result), ``solves``,
    ``wall_time`` (s), ``gradient``, ``runner`` (scheduler timings), ``cases``
    [{name, measured (N x 3 or null), fitted (N x 3)}] and ``rest`` (N x 3).
    should_stop: () -> bool; True stops the fit where it is (:class:`Cancelled`).
    scale: ``"log"`` (default: a parameter bounded below by 0 that starts above 0 is fitted
    as ``log p``) or ``"linear"``. loss: ``"linear"`` (least squares), ``"soft_l1"`` or
    ``"huber"`` (robust: a residual beyond ``f_scale`` counts less, in the residuals' units:
    sigmas when the measurement states them, else length); the report names the points
    down-weighted (a coordinate's weight below :data:`DOWN_WEIGHT`), and its standard
    errors use the weighted residuals and Jacobian at the optimum. profile: also each
    parameter's 95 % profile-likelihood interval (``parameters[j].profile`` {lo, hi, fits};
    :mod:`tissue.calibration.profile`), with a warning where it and the curvature interval
    disagree.
    """
    if scale not in ("log", "linear"):
        raise ParameterError(f"scale: expected 'log' or 'linear', got {scale!r}")
    if loss not in LOSSES:
        raise ParameterError(f"loss: expected one of {', '.join(LOSSES)}, got {loss!r}")
    if not (math.isfinite(f_scale) and f_scale > 0):
        raise ParameterError(f"loss scale: expected a finite value > 0, got {f_scale!r}")
    t0 = time.perf_counter()
    params = parse_fit(fit) if fit and isinstance(fit[0], str) else list(fit)
    prob = Problem(scene, measurement, params, gradient=gradient, should_stop=should_stop)
    x0 = prob.initial()
    points = start_points(x0, prob.lower, prob.upper, starts, seed)
    meas = measurement.model_dump(mode="json")
    meas["rest"] = prob.rest.tolist()  # the task needs no file
    text = scene_to_toml(scene)
    rows = [[q.name, q.path, q.lo, q.hi] for q in params]
    tasks = [{"scene": text, "measurement": meas, "params": rows, "x0": p.tolist(),
              "gradient": gradient, "max_nfev": max_nfev, "scale": scale, "loss": loss,
              "f_scale": f_scale} for p in points]
    info: dict = {}
    task_fn, report = fit_task, progress
    if should_stop is not None:
        if scheduler == "serial":  # the check travels with the task (same process)
            task_fn = functools.partial(fit_task, should_stop=should_stop)

        def report(done: int, total: int) -> None:  # a Dask run stops between starts
            if should_stop():
                raise Cancelled("calibration cancelled")
            if progress is not None:
                progress(done, total)

    results = run_tasks(task_fn, tasks, scheduler=scheduler, workers=workers,
                        progress=report, info=info)
    good = [r for r in results if r["x"] is not None]
    if not good:
        raise ParameterError("calibration failed from every start: "
                             + "; ".join(r.get("message", "") for r in results))
    best = min(good, key=lambda r: r["cost"])
    p = np.asarray(best["x"])
    r = prob.residuals(p)
    J = prob.jacobian(p)
    w = np.sqrt(loss_weights(r, loss, f_scale))  # robust: the weights at the optimum
    r, J = w * r, w[:, None] * J
    names = [q.name for q in params]
    static_only = not measurement.series
    shape = tuple(prob.rest.shape[:2])
    why = {q.name: no_effect_reason(q, scene, prob.springs_built, shape, static_only)
           for q in params}
    st = fit_statistics(J, r, names, prob.absolute_sigma, no_effect=why)
    pts = prob.point_residuals(p)
    down = []
    if loss != "linear":  # residuals come three per point, in the order of the points
        low = (w.reshape(-1, 3) ** 2).min(axis=1) < DOWN_WEIGHT
        down = [pt for pt, flag in zip(pts, low, strict=True) if flag]
    warnings = st["warnings"] + fit_warnings(params, p, x0, st["stderr"], float(r @ r),
                                             st["dof"], prob.absolute_sigma, pts)
    unidentifiable = set(st["unidentifiable"])
    cancel = cancelling_scale(params, p, scene)
    if cancel is not None:
        warnings.append(cancel)
        unidentifiable.update(q.name for q in params if q.name.startswith("virtual.relax."))
    if down:
        named = ", ".join(f"particle {q['particle']} in {q['case']}"
                          + (f" at {q['time']:g} s" if q["time"] is not None else "")
                          + f" ({q['residual']:.3g})" for q in down[:8])
        more = f" and {len(down) - 8} more" if len(down) > 8 else ""
        warnings.append(f"the {loss} loss down-weighted {len(down)} measured points (residual "
                        f"beyond {f_scale:g} x sigma): {named}{more}")
    if prob.fixed_measured:
        warnings.append(f"{len(prob.fixed_measured)} measured points are on fixed particles "
                        f"({', '.join(map(str, prob.fixed_measured))}): left out of the fit, "
                        "since they cannot move (as data they would shrink the standard "
                        "errors and dilute the RMS)")
    intervals = [interval(float(v), se, q.lo) for q, v, se in zip(params, p, st["stderr"],
                                                                  strict=True)]
    profiles: list[dict | None] = [None] * len(params)
    if profile:
        ctx = dict(gradient=gradient, should_stop=should_stop, max_nfev=max_nfev, scale=scale,
                   loss=loss, f_scale=f_scale)
        cost_min = loss_cost(prob.residuals(p), loss, f_scale)
        delta = CHI2_95 * (1.0 if prob.absolute_sigma else cost_min / max(st["dof"], 1))
        for j in range(len(params)):
            profiles[j] = _profile(scene, measurement, params, j, p, cost_min, delta,
                                   intervals[j], ctx)
            gap = _interval_gap(params[j].name, intervals[j], profiles[j])
            if gap is not None:
                warnings.append(gap)
    dist = np.array([q["residual"] for q in pts])
    cases = [{"name": c.name or f"case {i}", "measured": [None if q is None else list(q)
                                                         for q in c.positions],
              "fitted": x.tolist()}
             for i, (c, x) in enumerate(zip(measurement.cases, prob.equilibria(p), strict=True))]
    return {
        "parameters": [{"name": q.name, "value": float(v), "stderr": se, "initial": float(i),
                        "lo": _clean(q.lo), "hi": _clean(q.hi), "interval": iv,
                        **({"profile": pr} if pr is not None else {})}
                       for q, v, se, i, iv, pr in zip(params, p, st["stderr"], x0, intervals,
                                                      profiles, strict=True)],
        "correlation": st["correlation"],
        "warnings": warnings,
        "unidentifiable": sorted(unidentifiable),
        "residual": {"rms": float(np.sqrt(np.mean(dist ** 2))), "max": float(dist.max()),
                     "points": pts, "units": measurement.units},
        "cost": float(r @ r),
        "dof": st["dof"],
        "sigma_scale": st["sigma_scale"],
        "absolute_sigma": prob.absolute_sigma,
        "singular_values": st["singular_values"],
        "starts": results,
        "best_start": results.index(best),
        "solves": int(sum(s["solves"] for s in results) + prob.solves),
        "wall_time": time.perf_counter() - t0,
        "gradient": gradient,
        "scale": scale,
        "loss": {"name": loss, "f_scale": f_scale,
                 "down_weighted": [{k: q[k] for k in ("case", "time", "particle")}
                                   for q in down]},
        "runner": info,
        "cases": cases,
        "rest": prob.rest.reshape(-1, 3).tolist(),
        "rest_shape": list(prob.rest.shape[:2]),
    }


def _profile(scene: Scene, measurement: Measurement, params: list[FitParam], j: int,
             p: np.ndarray, cost_min: float, delta: float, iv: dict, ctx: dict) -> dict:
    """The profile interval of ``params[j]`` around the optimum ``p`` (P,): each point a
    refit of the others with ``params[j]`` held (:func:`profile_interval`)."""
    q = params[j]
    others = [o for i, o in enumerate(params) if i != j]
    rest = np.delete(p, j)

    def cost_at(v: float, start: np.ndarray) -> tuple[float, np.ndarray]:
        held = scene_with(scene, {q.path: float(v)}, source="profile")
        if not others:
            prob = Problem(held, measurement, [q], gradient=ctx["gradient"],
                           should_stop=ctx["should_stop"])
            try:
                return loss_cost(prob.residuals(np.array([v])), ctx["loss"], ctx["f_scale"]), start
            except SOLVE_FAILURES:
                return math.inf, start
        prob = Problem(held, measurement, others, gradient=ctx["gradient"],
                       should_stop=ctx["should_stop"])
        out = _fit(prob, start, ctx["max_nfev"], ctx["scale"], ctx["loss"], ctx["f_scale"])
        if out["x"] is None:
            return math.inf, start
        return out["cost"], np.asarray(out["x"])

    log = iv["scale"] == "log"
    half = None
    if iv["lo"] is not None and iv["hi"] is not None:
        half = (math.log(iv["hi"] / iv["lo"]) if log else iv["hi"] - iv["lo"]) / 2.0
    return profile_interval(cost_at, float(p[j]), rest, cost_min, delta, half, log, q.lo, q.hi)


#: the curvature and profile intervals disagree when an end moves by more than this
#: fraction of the curvature interval's width (on its scale)
PROFILE_GAP = 0.25


def _interval_gap(name: str, iv: dict, pr: dict) -> str | None:
    """The warning when the curvature interval ``iv`` and the profile interval ``pr``
    disagree (:data:`PROFILE_GAP`), else None."""
    if iv["lo"] is None or iv["hi"] is None:
        return None
    log = iv["scale"] == "log"
    t = (lambda x: math.log(x) if x > 0 else -math.inf) if log else float
    width = t(iv["hi"]) - t(iv["lo"])
    ends = ((iv["lo"], pr["lo"]), (iv["hi"], pr["hi"]))
    if all(b is not None and abs(t(b) - t(a)) <= PROFILE_GAP * width for a, b in ends):
        return None

    def fmt(x):
        return "open" if x is None else f"{x:.4g}"

    return (f"{name}: the profile-likelihood interval {fmt(pr['lo'])} .. {fmt(pr['hi'])} and the "
            f"curvature interval {iv['lo']:.4g} .. {iv['hi']:.4g} disagree: the cost is not a "
            "parabola here, so quote the profile one")


def fitted_scene(scene: Scene, report: dict, measurement_file: str | None = None) -> Scene:
    """``scene`` with the report's fitted values (and the measurement file it came from)."""
    values = {f"physics.{p['name']}": p["value"] for p in report["parameters"]}
    if measurement_file is not None:
        values["measurement"] = measurement_file
    return scene_with(scene, values, source="fitted scene")


def stable_as_written(scene: Scene, rest: np.ndarray) -> tuple[Scene, str | None]:
    """``scene`` with a step its own model is stable at: the fitted stiffness may be far
    above the template's, whose explicit dt then diverges. With ``physics.accuracy =
    manual`` the step is guarded (:func:`tissue.stepping.autostep.guard_step`: split into
    substeps, or another integrator) and the frame's time kept (dt x substeps); an automatic
    accuracy chooses its own step. Returns the scene and a sentence saying what changed
    (None: nothing). rest: the rest lattice (P, Q, 3) float64."""
    from tissue.stepping.autostep import guard_step

    ph = scene.physics
    if ph.accuracy != "manual" or ph.tolerance is not None:
        return scene, None
    d = guard_step(scene_model(scene, rest), ph.integrator, ph.dt)
    if d.action == "ok":
        return scene, None
    fixed = scene_with(scene, {"physics.integrator": d.integrator, "physics.dt": d.dt,
                               "physics.substeps": ph.substeps * d.substeps},
                       source="fitted scene")
    return fixed, (f"the template's step ({ph.integrator}, dt = {ph.dt:g} s) is unstable for the "
                   f"fitted model: written as {d.integrator}, dt = {d.dt:.6g} s x "
                   f"{ph.substeps * d.substeps} substeps ({d.message})")


def synthetic_measurement(scene: Scene, rest: np.ndarray, cases: list[list[tuple[int, tuple]]],
                          noise: float = 0.0, seed: int = 0, measured=None,
                          sigma: float | None = None, include_rest: bool = True) -> Measurement:
    """Measurements made by the model itself: the scene's equilibria under ``cases``.

    rest: (P, Q, 3) rest lattice (kept in the measurement); cases: per case a
    list of (particle, force (3,)); noise: standard deviation of the Gaussian
    noise added to every coordinate (length); measured: particle indices that
    are measured (default every particle that is not fixed); sigma: the sigma written into the file;
    include_rest: write ``rest`` (else the measurement uses the scene's).
    """
    rng = np.random.default_rng(seed)
    model = scene_model(scene, rest)
    idx = set(np.nonzero(~model.fixed)[0].tolist() if measured is None else measured)
    out = []
    for k, loads in enumerate(cases):
        f = np.zeros((model.n, 3))
        for i, force in loads:
            f[i] += force
        x = equilibrium(model, f)[0].x + noise * rng.standard_normal((model.n, 3))
        out.append(LoadCase(name=f"case {k}", loads=[Load(particle=i, force=tuple(force))
                                                      for i, force in loads],
                            positions=[tuple(x[i]) if i in idx else None
                                       for i in range(model.n)]))
    return Measurement(rest=np.asarray(rest).tolist() if include_rest else None, sigma=sigma,
                       cases=out)


def protocol_measurement(scene: Scene, rest: np.ndarray, protocol: dict, noise: float = 0.0,
                         seed: int = 0, sigma: float | None = None) -> Measurement:
    """A measurement made by the model itself under a load protocol.

    protocol: one time series without positions (``initial_loads``, ``loads`` or
    ``phases`` [{loads, duration s}], ``times`` s; :class:`TimeSeries` fields) and optional
    ``measured`` (particle indices; default every free particle); rest: (P, Q, 3) float64.
    The scene's integrator and dt run it; noise: Gaussian standard deviation added to every
    coordinate (length); sigma: written into the file. DataError naming the field."""
    if not isinstance(protocol, dict):
        raise DataError(f"protocol: expected a JSON object, got {type(protocol).__name__}")
    model = scene_model(scene, rest)
    spec = {k: v for k, v in protocol.items() if k != "measured"}
    times = spec.get("times")
    at_rest = [tuple(q) for q in np.asarray(rest, dtype=np.float64).reshape(-1, 3)]
    spec["positions"] = [at_rest] * len(times) if isinstance(times, list) else []  # to fill
    try:
        series = TimeSeries.model_validate(spec)
    except ValidationError as err:
        raise DataError(format_validation_error(err, "protocol")) from None
    measured = protocol.get("measured")
    n = model.n
    if measured is not None and not (isinstance(measured, list) and all(
            isinstance(i, int) and not isinstance(i, bool) and 0 <= i < n for i in measured)):
        text = repr(measured)
        raise DataError(f"protocol: measured = {text[:80]}{'...' if len(text) > 80 else ''}: "
                        f"expected a list of particle indices 0..{n - 1}")
    idx = set(np.nonzero(~model.fixed)[0].tolist() if measured is None else measured)
    meas = Measurement(rest=np.asarray(rest).tolist(), sigma=sigma, series=[series])
    # the particle counts, value bounds and the series' step bound, as a fit checks them
    Problem(scene, meas, parse_fit(["structural.k"]))
    xs = simulate(model, forces_of(series.initial_loads, n),
                  [(t0, forces_of(loads, n)) for t0, loads in series.schedule()],
                  np.asarray(series.times), scene.physics.integrator, scene.physics.dt)
    xs = xs + noise * np.random.default_rng(seed).standard_normal(xs.shape)
    series.positions = [[tuple(x[i]) if i in idx else None for i in range(n)] for x in xs]
    return Measurement(rest=np.asarray(rest).tolist(), sigma=sigma, series=[series])
