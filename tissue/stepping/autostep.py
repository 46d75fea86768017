"""Automatic step choice: an accuracy (or a tolerance) -> integrator, dt, substeps.

The user asks for ``accuracy = "fast" | "balanced" | "accurate"`` (relative
position-error tolerances :data:`ACCURACY_TOLERANCES`) or a tolerance; the
simulation must advance ``frame_dt`` of model time per display frame (real
time), so ``dt = frame_dt / substeps``. :func:`choose_step` picks the cheapest
``(integrator, substeps)`` whose error meets the tolerance:

1. Stability: ``lambda_K = lambda_max(M^-1 K)`` (power iteration, as
   tissue.physics.stability) and ``lambda_C``, the damping rate of that
   stiffest mode (Rayleigh quotient of ``M^-1 C`` on its vector). The leapfrog-type schemes (symplectic Euler,
   velocity Verlet) are linearly stable for the worst mode while
   ``lambda_K dt^2 + 2 lambda_C dt < 4``, i.e.

       dt < dt_crit = (sqrt(lambda_C^2 + 4 lambda_K) - lambda_C) / lambda_K

   (``= 2 / sqrt(lambda_K)`` undamped). They are only tried with
   ``dt <= STABILITY_SAFETY * dt_crit``. Implicit Euler is unconditionally
   stable. The article's explicit scheme grows its undamped modes at every dt
   (see stability.py); it is tried only below :func:`explicit_article_dt`
   (a bound from the model's damping), i.e. on damped models.
2. Error: measured, on this model, by a short pilot ("the measured front"):
   a drag (the viewer's pull, the scene's drag settings) of the free particle
   nearest the lattice centre, from rest, over :data:`PILOT_FRAMES` frames; the error of a
   setting is the worst frame's ``max_i |x_i - x_ref,i|`` over the largest displacement
   ``max |x_ref - x_0|`` (trajectory error, frames as displayed), against a
   velocity-Verlet reference refined until its own (Richardson) error is
   below tol / 20. For each integrator the substep count is raised from the
   stable minimum by the order-p prediction ``n' = 1.15 n (e / tol)^(1/p)``
   until the error meets the tolerance.
3. Cost: median wall time per step of each integrator on this model
   (measured in the pilot) times the substeps; the cheapest wins.

The choice is a :class:`StepChoice` (integrator, dt, substeps, est_error,
dt_crit, reason, ...) with a JSON-friendly :meth:`StepChoice.to_dict`.
``tissue bench`` compares it with the cheapest hand-tuned setting on a
different transient (a drag) -- see tools/bench/autostep.py.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from tissue.errors import ParameterError
from tissue.names import ACCURACY_TOLERANCES, MAX_SUBSTEPS
from tissue.physics.integrators import make_integrator
from tissue.physics.stability import SimulationDiverged, lambda_max
from tissue.physics.state import Control

__all__ = [
    "ACCURACY_TOLERANCES",
    "AUTO_INTEGRATORS",
    "PILOT_FRAMES",
    "STABILITY_SAFETY",
    "StepChoice",
    "StepChoiceCancelled",
    "GuardDecision",
    "choose_step",
    "explicit_article_dt",
    "guard_step",
    "damped_critical_dt",
    "stiffest_mode",
    "parse_accuracy",
    "normal_at",
    "pilot_drag",
    "pilot_error",
    "probe_particle",
    "rel_error",
    "run_frames",
]

#: integrators the automatic choice considers (order of accuracy in dt); the article's
#: explicit scheme only where explicit_article_dt says it is stable (damped models)
AUTO_INTEGRATORS = {"explicit": 1, "symplectic": 1, "verlet": 2, "implicit": 1}

#: leapfrog schemes are tried only at dt <= STABILITY_SAFETY * dt_crit
STABILITY_SAFETY = 0.9

#: length of the pilot transient, in display frames (10 frames = 1/6 s at 60 fps: long
#: enough that the error is not dominated by the first few steps of the pull)
PILOT_FRAMES = 10


#: a pilot is abandoned (error model only) past this many integrator steps in all
PILOT_STEP_BUDGET = 60_000

#: ... or past this many seconds of pilot runs; later candidates are then predicted by the
#: order-p error model from their last measured point (marked "predicted")
PILOT_TIME_BUDGET = 3.0


#: the smallest relative position-error tolerance that may run the float32 spring path: its
#: error against float64 is <= 5e-6 relative on the accuracy front (``tissue accuracy``,
#: key ``precision``: transient error at T and equilibrium error, docs/accuracy.json), i.e.
#: <= 0.5 % of this tolerance, so "fast" (1e-2) and "balanced" (1e-3) may get it; "accurate"
#: (1e-4) never does (its whole budget stays with the discretisation error)
FLOAT32_MIN_TOLERANCE = 1e-3

#: springs from which the float32 path is faster than float64 (``tissue bench --peers``: the
#: spring parameters stop fitting the caches, halving their bytes pays; below, the
#: conversions cost more than they save)
FLOAT32_MIN_SPRINGS = 100_000


def choose_precision(tolerance: float | None, springs: int) -> str:
    """The kernel precision the automatic step choice uses: ``"float32"`` when the
    tolerance allows it (``tolerance >= FLOAT32_MIN_TOLERANCE``; None: manual, never) and
    the model is large enough for it to pay (``springs >= FLOAT32_MIN_SPRINGS``), else
    ``"float64"``."""
    if tolerance is None or not tolerance >= FLOAT32_MIN_TOLERANCE:
        return "float64"
    return "float32" if springs >= FLOAT32_MIN_SPRINGS else "float64"


@dataclass
class StepChoice:
    """The automatic (or manual) step setting.

    integrator: name; dt: time step (s); substeps: steps per frame
    (``dt * substeps = frame_dt``); est_error: estimated relative position
    error (measured by the pilot; NaN when not measured); dt_crit: predicted
    leapfrog stability limit (s, inf without stiffness); tolerance: the
    requested relative error; accuracy: the level asked for; reason: one
    sentence on why; candidates: per integrator what the pilot found
    (substeps, error, cost per frame in microseconds); choose_ms: time the
    choice took; precision: the compiled kernel's (``"float64"``, or ``"float32"``
    where :func:`choose_precision` allows and it pays).
    """

    integrator: str
    dt: float
    substeps: int
    est_error: float
    dt_crit: float
    tolerance: float
    accuracy: str
    reason: str
    candidates: list = field(default_factory=list)
    choose_ms: float = 0.0
    precision: str = "float64"

    def to_dict(self) -> dict:
        """JSON-friendly dict (inf / NaN as strings)."""
        d = asdict(self)
        for key in ("est_error", "dt_crit"):
            v = d[key]
            if not math.isfinite(v):
                d[key] = str(v)
        return d


def parse_accuracy(accuracy) -> tuple[str, float | None]:
    """``"fast" | "balanced" | "accurate" | "manual"``, a float tolerance, or ``"tol:1e-4"``.

    Returns ``(label, tolerance)``; tolerance None for manual. Raises ParameterError.
    """
    if isinstance(accuracy, (int, float)) and not isinstance(accuracy, bool):
        tol = float(accuracy)
        label = f"tol:{tol:g}"
    elif isinstance(accuracy, str) and accuracy in ACCURACY_TOLERANCES:
        return accuracy, ACCURACY_TOLERANCES[accuracy]
    elif accuracy == "manual":
        return "manual", None
    elif isinstance(accuracy, str) and accuracy.startswith("tol:"):
        try:
            tol = float(accuracy[4:])
        except ValueError:
            tol = float("nan")
        label = accuracy
    else:
        raise ParameterError(
            f"accuracy: expected 'fast', 'balanced', 'accurate', 'manual', a tolerance or "
            f"'tol:<number>', got {accuracy!r}"
        )
    if not (math.isfinite(tol) and 0.0 < tol < 1.0):
        raise ParameterError(f"accuracy: expected a relative tolerance in (0, 1), got {accuracy!r}")
    return label, tol


def damped_critical_dt(model, state=None, control=None, iterations: int = 60) -> tuple[float, float, float]:
    """Leapfrog stability limit with damping, ``(dt_crit, lambda_K, lambda_C)``
    (:func:`stiffest_mode` from its fixed random start).

    ``dt_crit = (sqrt(lambda_C^2 + 4 lambda_K) - lambda_C) / lambda_K`` (s): the
    limit of symplectic Euler for the stiffest mode ``x'' = -lambda_K x - lambda_C x'``
    (characteristic polynomial ``z^2 - (2 - h c - h^2 k) z + (1 - h c)``:
    stable iff ``h^2 k + 2 h c < 4``). lambda_K (1/s^2): power iteration on
    ``M^-1/2 K M^-1/2``; lambda_C (1/s): the damping of that same mode, the
    Rayleigh quotient ``y^T M^-1/2 C M^-1/2 y`` of its (unit) iteration vector
    y. Without stiffness: ``2 / lambda_C`` (inf without damping either).
    """
    return stiffest_mode(model, state, control, iterations)[:3]


def stiffest_mode(model, state=None, control=None, iterations: int = 60,
                  start: np.ndarray | None = None) -> tuple[float, float, float, np.ndarray | None]:
    """:func:`damped_critical_dt` and the stiffest mode's (unit) iteration vector over the
    free dofs. ``start``: a vector to continue from (a previous call's, on the same free
    particles): after a small coefficient change a few iterations from it estimate as well as
    the cold start's 60 (the power iteration only moves closer to the true lambda_K)."""
    from tissue.physics.forces import force_jacobians

    free = model.free_index
    if len(free) == 0:
        return float("inf"), 0.0, 0.0, None
    st = model.initial_state() if state is None else state
    Kx, Cv = force_jacobians(model, st, control, definite=True)
    dofs = (3 * free[:, None] + np.arange(3)).ravel()
    K = (-Kx[dofs][:, dofs]).tocsr()
    C = (-Cv[dofs][:, dofs]).tocsr()
    s = 1.0 / np.sqrt(np.repeat(model.mass[free], 3))
    if start is not None and len(start) == len(dofs) and np.isfinite(start).all():
        y = np.array(start, dtype=np.float64)
    else:
        y = np.random.default_rng(12345).standard_normal(len(dofs))
    y /= np.linalg.norm(y)
    lam_k = 0.0
    for _ in range(iterations):
        z = s * (K @ (s * y))
        nz = np.linalg.norm(z)
        if nz == 0 or not np.isfinite(nz):
            break
        lam_k = float(y @ z)
        y = z / nz
    lam_k = max(lam_k, 0.0)
    lam_c = max(float(y @ (s * (C @ (s * y)))), 0.0) if C.nnz else 0.0
    if lam_k <= 0:
        return (float("inf") if lam_c <= 0 else 2.0 / lam_c), lam_k, lam_c, y
    return (math.sqrt(lam_c * lam_c + 4.0 * lam_k) - lam_c) / lam_k, lam_k, lam_c, y


def probe_particle(model) -> int:
    """The pilot's probe: the free particle nearest the lattice centre (-1 when none is free)."""
    P, Q = model.shape
    free = model.free_index
    if len(free) == 0:
        return -1
    ij = np.stack(np.divmod(free, Q), axis=1).astype(float)
    centre = np.array([(P - 1) / 2.0, (Q - 1) / 2.0])
    return int(free[np.argmin(((ij - centre) ** 2).sum(1))])


def pilot_drag(model, interaction):
    """``(stiffness, damping, max_force)`` of the pilot's drag: ``interaction`` as given, or
    for ``("auto", damping)`` (the scene's ``interaction.auto``) the setting a grab at the
    probe particle gets (:func:`tissue.physics.drag.auto_drag_setting`), so the step is tuned
    for the pull the user will really make. None stays None (the model's own default)."""
    if interaction is None or interaction[0] != "auto":
        return interaction
    from tissue.physics.drag import auto_drag_setting

    i = probe_particle(model)
    if i < 0:
        return None
    st = auto_drag_setting(model, model.initial_state(), model.rest[i], interaction[1])
    return st.stiffness, st.damping, st.max_force


def _probe(model, interaction=None) -> Control:
    """The pilot's excitation: a drag (the viewer's pull) of the free particle nearest the
    lattice centre towards a point one median spring length out along the surface normal.

    interaction: ``(stiffness, damping, max_force)`` of the scene's drag, or ``("auto",
    damping)`` (:func:`pilot_drag`); default ``(k_max, 0, 0.5 k_max l_median)`` from the
    model's own stiffest spring.
    """
    from tissue.physics.state import DragForce

    i = probe_particle(model)
    if i < 0:
        return Control()
    s = model.springs
    kmax = float(s.k.max()) if s.count else 1.0
    span = max(float(np.median(s.rest)) if s.count else 1.0, 1e-12)
    interaction = pilot_drag(model, interaction)
    stiffness, damping, max_force = interaction if interaction is not None else (kmax, 0.0, 0.5 * kmax * span)
    x = model.rest
    drag = DragForce.grab(x, x[i], radius=1.5 * span, target=x[i] + span * normal_at(model, i),
                          stiffness=stiffness, damping=damping, max_force=max_force, free=model.free)
    return Control(drags=(drag,))


def normal_at(model, i):
    """Unit normal (3,) of the rest lattice at particle ``i`` (central differences of the
    lattice directions; +z where they are parallel)."""
    lat = model.lattice(model.rest)
    P, Q = model.shape
    a, b = divmod(i, Q)
    du = lat[min(a + 1, P - 1), b] - lat[max(a - 1, 0), b]
    dv = lat[a, min(b + 1, Q - 1)] - lat[a, max(b - 1, 0)]
    n = np.cross(du, dv)
    nn = np.linalg.norm(n)
    return n / nn if nn > 0 else np.array([0.0, 0.0, 1.0])


class StepChoiceCancelled(Exception):
    """The step choice was cancelled (a newer choice or a scene switch superseded it)."""


def run_frames(model, integ, state, control, dt, substeps, frames, cancel=None):
    """Positions at the end of every frame, (frames, N, 3) float64 (``substeps`` steps of dt each).

    cancel: an object with ``is_set()`` (a ``threading.Event``), checked before every step;
    when set, raises :class:`StepChoiceCancelled` (a pilot never outlives its use)."""
    a, b = state.copy(), state.copy()
    out = np.empty((frames, model.n, 3))
    for f in range(frames):
        for _ in range(substeps):
            if cancel is not None and cancel.is_set():
                raise StepChoiceCancelled("step choice cancelled")
            integ.step(a, b, control, dt)
            a, b = b, a
        out[f] = a.x
    return out


def pilot_error(model, integrator: str, substeps: int, frame_dt: float, control=None,
                frames: int = PILOT_FRAMES, reference=None, backend: str = "auto",
                cancel=None):  # fmt: skip
    """Relative trajectory error of ``(integrator, substeps)`` over ``frames`` frames, and the reference.

    Error = ``max_frames max_i |x_i - x_ref,i| / max_frames max_i |x_ref,i - x_i(0)|``
    (the worst position error over the frames shown, relative to the largest
    displacement). control: excitation (default: the probe drag). reference: an
    already computed reference trajectory (frames, N, 3) (else computed here).
    cancel: see :func:`run_frames`.
    Returns ``(error, reference, seconds_per_step)``; error is inf when the run diverges.
    """
    control = _probe(model) if control is None else control
    start = model.initial_state()
    if reference is None:
        reference = _reference(model, start, control, frame_dt, frames, 1e-6, cancel=cancel)[0]
    integ = make_integrator(integrator, model, backend=backend)
    steps = substeps * frames
    t0 = time.perf_counter()
    try:
        with np.errstate(all="ignore"):
            traj = run_frames(model, integ, start, control, frame_dt / substeps, substeps, frames,
                        cancel)
    except SimulationDiverged:
        return float("inf"), reference, (time.perf_counter() - t0) / steps
    per_step = (time.perf_counter() - t0) / steps
    return rel_error(traj, reference, start.x), reference, per_step


def rel_error(traj, ref, x0) -> float:
    """``max |traj - ref| / max |ref - x0|`` over frames and particles (inf when non-finite)."""
    amp = float(np.abs(ref - x0[None]).max())
    err = float(np.abs(traj - ref).max())
    if not math.isfinite(err):
        return float("inf")
    return err / amp if amp > 0 else (0.0 if err == 0 else float("inf"))


def _reference(model, start, control, frame_dt, frames, tol, n0=None, backend="auto", deadline=None,
               cancel=None):
    """Velocity-Verlet trajectory refined (x2) until its Richardson error estimate is below tol/20."""
    deadline = time.perf_counter() + PILOT_TIME_BUDGET if deadline is None else deadline
    dtc, _, _ = damped_critical_dt(model)
    n = n0 or max(8, int(math.ceil(frame_dt / (0.25 * dtc))) if math.isfinite(dtc) else 8)
    integ = make_integrator("verlet", model, backend=backend)
    prev = run_frames(model, integ, start, control, frame_dt / n, n, frames, cancel)
    used = n * frames
    est = float("inf")
    for _ in range(6):
        n *= 2
        cur = run_frames(model, integ, start, control, frame_dt / n, n, frames, cancel)
        used += n * frames
        est = rel_error(prev, cur, start.x) / 3.0  # error of cur ~ |prev - cur| / (2^2 - 1)
        prev = cur
        if est < tol / 20.0 or used > 4 * PILOT_STEP_BUDGET or time.perf_counter() > deadline:
            break
    return prev, est, n


def choose_step(model, accuracy="balanced", frame_dt: float = 1.0 / 60.0, manual=None,
                control=None, backend: str = "auto", interaction=None,
                cancel=None) -> StepChoice:  # fmt: skip
    """Pick integrator, dt and substeps for ``accuracy`` with ``dt * substeps = frame_dt``.

    model: Model; accuracy: ``"fast" | "balanced" | "accurate"``, a tolerance
    (float or ``"tol:1e-4"``) or ``"manual"`` with ``manual = (integrator, dt,
    substeps)`` passed through. frame_dt: model time per display frame (s).
    control: the pilot's excitation (default: a drag of the centre particle, see _probe,
    with ``interaction = (stiffness, damping, max_force)``, the scene's drag, or ``("auto",
    damping)``: the drag derived from the model, :func:`pilot_drag`). Returns a
    StepChoice. cancel: a ``threading.Event``; once set, the pilot stops within one
    integrator step and raises :class:`StepChoiceCancelled`. Never raises for a hard model: when no setting meets the
    tolerance within MAX_SUBSTEPS it returns the most accurate one tried and
    says so in ``reason``.
    """
    t_start = time.perf_counter()
    label, tol = parse_accuracy(accuracy)
    if not (frame_dt > 0 and math.isfinite(frame_dt)):
        raise ParameterError(f"frame_dt: expected a finite time > 0, got {frame_dt!r}")
    dtc, lam_k, lam_c = damped_critical_dt(model)
    if tol is None:
        if manual is None:
            raise ParameterError("accuracy 'manual': pass manual=(integrator, dt, substeps)")
        name, dt, sub = manual
        return StepChoice(integrator=name, dt=float(dt), substeps=int(sub), est_error=float("nan"),
                          dt_crit=dtc, tolerance=float("nan"), accuracy="manual",
                          reason="manual: integrator, dt and substeps as given",
                          choose_ms=(time.perf_counter() - t_start) * 1e3)  # fmt: skip
    if len(model.free_index) == 0 or not math.isfinite(dtc) and lam_c == 0:
        return StepChoice(integrator="symplectic", dt=frame_dt, substeps=1, est_error=0.0,
                          dt_crit=dtc, tolerance=tol, accuracy=label,
                          reason="nothing to integrate (no free particle or no stiffness): one step per frame",
                          choose_ms=(time.perf_counter() - t_start) * 1e3)  # fmt: skip
    control = _probe(model, interaction) if control is None else control
    start = model.initial_state()
    deadline = time.perf_counter() + PILOT_TIME_BUDGET
    ref, ref_err, _ = _reference(model, start, control, frame_dt, PILOT_FRAMES, tol, backend=backend,
                                 deadline=deadline, cancel=cancel)  # fmt: skip
    candidates = []
    budget = [PILOT_STEP_BUDGET]
    for name, order in AUTO_INTEGRATORS.items():
        if name == "implicit":
            n = 1
        elif name == "explicit":
            lim = min(explicit_article_dt(model, lam_k), dtc)
            if not lim > 0:
                continue
            n = max(1, int(math.ceil(frame_dt / (STABILITY_SAFETY * lim))))
        else:
            n = max(1, int(math.ceil(frame_dt / (STABILITY_SAFETY * dtc))))
        best = None
        tried = []
        predicted = False
        for _attempt in range(6):
            if n > MAX_SUBSTEPS or n * PILOT_FRAMES > budget[0]:
                break
            if best is not None and time.perf_counter() > deadline and math.isfinite(best[1]):
                # out of pilot time: order-p prediction from the last measured point
                n0, e0, ps0 = best
                n = min(MAX_SUBSTEPS, int(math.ceil(n0 * (e0 / tol) ** (1.0 / order))))
                best = (n, e0 * (n0 / n) ** order, ps0)
                predicted = True
                break
            err, _, per_step = pilot_error(model, name, n, frame_dt, control, reference=ref,
                                           backend=backend, cancel=cancel)  # fmt: skip
            budget[0] -= n * PILOT_FRAMES
            tried.append({"substeps": n, "error": err})
            best = (n, err, per_step)
            if err <= tol:
                break
            if not math.isfinite(err):
                n = 2 * n
            else:
                n_new = int(math.ceil(1.15 * n * (err / tol) ** (1.0 / order)))
                n = min(max(n_new, n + 1), MAX_SUBSTEPS if n < MAX_SUBSTEPS else n + 1)
        if best is None:
            continue
        n_b, err_b, per_step_b = best
        candidates.append({"integrator": name, "substeps": n_b, "error": err_b,
                           "meets": bool(err_b <= tol), "step_us": per_step_b * 1e6,
                           "frame_us": per_step_b * n_b * 1e6, "tried": tried,
                           "predicted": predicted})  # fmt: skip
    ok = [c for c in candidates if c["meets"]]
    if ok:
        pick = min(ok, key=lambda c: c["frame_us"])
        reason = (f"cheapest setting meeting relative error {tol:g} in the pilot "
                  f"({PILOT_FRAMES} frames, probe drag): {pick['integrator']} x {pick['substeps']} "
                  f"substeps, {pick['frame_us']:.0f} us/frame")  # fmt: skip
    elif candidates:
        pick = min(candidates, key=lambda c: (c["error"], c["frame_us"]))
        reason = (f"no setting within {MAX_SUBSTEPS} substeps met {tol:g}; most accurate tried: "
                  f"{pick['integrator']} x {pick['substeps']} (error {pick['error']:.2g})")  # fmt: skip
    else:
        pick = {"integrator": "implicit", "substeps": 1, "error": float("nan")}
        reason = "pilot budget exhausted before any run: implicit Euler, one step per frame"
    for c in candidates:
        for key in ("error",):
            if not math.isfinite(c[key]):
                c[key] = str(c[key])
        for t in c["tried"]:
            if not math.isfinite(t["error"]):
                t["error"] = str(t["error"])
    err = pick["error"]
    err = float(err) if not isinstance(err, str) else float("inf")
    precision = choose_precision(tol, model.springs.count) if pick["integrator"] != "implicit" else "float64"
    if precision == "float32":
        reason += f"; float32 spring path (tolerance {tol:g} >= {FLOAT32_MIN_TOLERANCE:g}, {model.springs.count} springs)"
    return StepChoice(integrator=pick["integrator"], dt=frame_dt / pick["substeps"],
                      substeps=int(pick["substeps"]), est_error=err, dt_crit=dtc, tolerance=tol,
                      accuracy=label, reason=reason, candidates=candidates,
                      choose_ms=(time.perf_counter() - t_start) * 1e3, precision=precision)  # fmt: skip


@dataclass
class GuardDecision:
    """What :func:`guard_step` makes of a requested (integrator, dt).

    integrator, dt, substeps: the setting to run for one requested step of
    ``dt * substeps`` (substeps > 1 = split); action: ``"ok"`` |
    ``"substepped"`` | ``"implicit"`` (switched to implicit Euler) |
    ``"symplectic"`` (switched from the article's scheme); message: why.
    """

    integrator: str
    dt: float
    substeps: int
    action: str
    message: str


def explicit_article_dt(model, lam_k: float | None = None) -> float:
    """Stability limit of the article's explicit scheme for the worst mode (s); 0 = unstable at any dt.

    Per mode (stiffness k = omega^2, damping rate c) the scheme
    ``x' = x + h v + h^2 a / 2, v' = v + h a`` has the matrix
    ``[[1 - h^2 k/2, h - h^2 c/2], [-h k, 1 - h c]]``, det ``1 - h c + h^2 k/2``,
    trace ``2 - h c - h^2 k/2``: stable iff ``h < 2 c / k`` and ``h < 2 / c``.
    With mass-proportional damping gamma (global) and stiffness-proportional
    beta = min over the springs of c/k (and the virtual springs' c / h2),
    ``c >= gamma + beta k`` (C >= gamma M + beta K at rest): ``h < 2 gamma /
    lambda_K + 2 beta`` at the stiffest mode (a bound: C and K do not commute).
    """
    if lam_k is None:
        lam_k = lambda_max(model, method="power")
    if lam_k <= 0:
        return float("inf")
    s = model.springs
    gamma = float(model.global_damping)
    ratios = [float(np.min(s.c / np.where(s.k > 0, s.k, np.inf)))] if s.count else []
    vp = model.virtual
    if vp is not None:  # virtual springs: stiffness ~h2 (+ ramp) per particle, damping c
        kv = max(vp.creep[1], vp.relax[1] * 3.0, 1e-300)  # relax may be scaled (continuous switch)
        ratios.append(float(vp.c) / kv)
    beta = min(ratios) if ratios else 0.0
    return 2.0 * gamma / lam_k + 2.0 * beta


def guard_step(model, integrator: str, dt: float, max_substeps: int = MAX_SUBSTEPS, state=None,
               control=None, safety: float = STABILITY_SAFETY) -> GuardDecision:  # fmt: skip
    """Make a requested step safe: split it, or switch integrator, so it cannot blow up.

    Leapfrog schemes (symplectic, verlet): split into
    ``ceil(dt / (STABILITY_SAFETY dt_crit))`` substeps (damped dt_crit, see
    :func:`damped_critical_dt`); past ``max_substeps`` switch to implicit Euler.
    The article's explicit scheme: split below :func:`explicit_article_dt`, or
    switch to symplectic Euler (then guarded as above) when that limit is 0 or
    needs too many substeps. Implicit Euler is returned as is. state / control:
    where the stiffness is linearised (default: the rest state; a loaded
    state of a stiffening law is stiffer). safety: fraction of dt_crit used.
    """
    if not (dt > 0 and math.isfinite(dt)):
        raise ParameterError(f"dt: expected a finite time step > 0, got {dt!r}")
    if integrator == "implicit":
        return GuardDecision("implicit", dt, 1, "ok", "implicit Euler: unconditionally stable")
    dtc, lam_k, _lam_c = damped_critical_dt(model, state, control)
    if integrator == "explicit":
        lim = explicit_article_dt(model, lam_k)
        lim = min(lim, dtc)
        if lim > 0 and dt <= safety * lim:
            return GuardDecision("explicit", dt, 1, "ok", f"dt {dt:.3g} below the article scheme's limit {lim:.3g}")
        if lim > 0 and math.ceil(dt / (safety * lim)) <= max_substeps:
            n = int(math.ceil(dt / (safety * lim)))
            return GuardDecision("explicit", dt / n, n, "substepped",
                                 f"dt {dt:.3g} above the article scheme's limit {lim:.3g}: {n} substeps")
        sub = guard_step(model, "symplectic", dt, max_substeps, state, control, safety)
        why = ("is unstable at every dt for this model (not enough damping)" if lim <= 0 else
               f"needs more than {max_substeps} substeps (limit {lim:.3g} s)")
        return GuardDecision(sub.integrator, sub.dt, sub.substeps, "symplectic" if sub.integrator == "symplectic"
                             else sub.action, f"the article's explicit scheme {why}: {sub.message}")  # fmt: skip
    if not math.isfinite(dtc) or dt <= safety * dtc:
        return GuardDecision(integrator, dt, 1, "ok", f"dt {dt:.3g} below {safety} x dt_crit {dtc:.3g}")
    n = int(math.ceil(dt / (safety * dtc)))
    if n <= max_substeps:
        return GuardDecision(integrator, dt / n, n, "substepped",
                             f"dt {dt:.3g} above {safety} x dt_crit {dtc:.3g}: split into {n} substeps")
    return GuardDecision("implicit", dt, 1, "implicit",
                         f"dt {dt:.3g} would need {n} > {max_substeps} substeps of {integrator} "
                         f"(dt_crit {dtc:.3g}): implicit Euler instead")
