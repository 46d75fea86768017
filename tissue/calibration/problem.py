"""The least-squares problem of a calibration: residuals and their Jacobian.

Residuals (dimensionless, one per measured coordinate):

    r = (x_model(p) - x_measured) / sigma

Load cases: ``x_model`` is the static equilibrium ``F(x*, p) = 0`` under the
case's loads (Newton, :func:`tissue.physics.equilibrium.static_solve`, creep
branch: loading from rest). Its derivative comes from the implicit function
theorem through the static solver's Jacobian, never from re-solving:

    dF/dx dx*/dp + dF/dp = 0   =>   dx*/dp = -(dF/dx)^-1 dF/dp   (free coordinates)

``dF/dx`` is :func:`tissue.physics.forces.force_jacobians` at ``x*`` (one sparse
LU per case and Jacobian), ``dF/dp`` a central difference of the FORCE sum at
the fixed ``x*`` (cheap; exact for k and the virtual coefficients, in which the
force is linear). Time series: ``x_model(t_k)`` from the scene's integrator at
its ``dt`` (linear interpolation between steps) through the series' load phases,
derivatives by forward differences of whole simulations (P + 1 simulations per
Jacobian) that follow the nominal run's virtual-spring branches step by step
(:class:`Branches`): a perturbed run whose creep / relax switch moves by one step would
jump by an amount that does not shrink with the difference step, so a derivative across
the switch would grow like 1/h; with the branches held, it is the derivative of the smooth
trajectory between switches (exact as dt -> 0 when the force is continuous at the switch,
``continuous = true``; without it the switch-timing term is left out).

Shapes: a model has N particles; ``p`` is (P,) float64 in the scene's units;
``r`` (M,), ``J`` (M, P) float64.

Cancellation: a ``should_stop`` () -> bool is asked before every linear solve of a static
solve, every case, every ``SERIES_CHECK_STEPS`` integrator steps and every finite-difference
column; when it answers True the computation raises :class:`Cancelled` (not a user error).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.sparse.linalg as spla

from tissue.calibration.measurement import Load, Measurement, check_measurement
from tissue.calibration.parameters import FitParam
from tissue.errors import DataError, ParameterError
from tissue.physics.equilibrium import static_solve
from tissue.physics.forces import compute_forces, force_jacobians, relax_scales
from tissue.physics.integrators import make_integrator
from tissue.physics.state import Control
from tissue.scene import Scene
from tissue.studies.scenes import get_path, scene_model, scene_rest_lattice, scene_with

__all__ = ["MAX_SERIES_STEPS", "Branches", "Cancelled", "Problem", "equilibrium", "forces_of",
           "simulate"]

#: integrator steps one time series may take per simulation (bounds the work)
MAX_SERIES_STEPS = 2_000_000
#: a time-series simulation asks ``should_stop`` every this many integrator steps
SERIES_CHECK_STEPS = 256
#: the branch flags one series' Jacobian replays are kept up to this many bytes
MAX_BRANCH_BYTES = 64 * 2**20


class Cancelled(Exception):
    """The caller's ``should_stop`` answered True: the calibration stopped where it was."""


def _checker(should_stop: Callable[[], bool] | None) -> Callable[[], None] | None:
    """``should_stop`` as a check that raises :class:`Cancelled` (None: no check)."""
    if should_stop is None:
        return None

    def check() -> None:
        if should_stop():
            raise Cancelled("calibration cancelled")

    return check


@dataclass
class _Target:
    """Measured positions of one case / one series time: flat dof indices (K,) into 3N,
    the measured values (K,) and sigma (length)."""

    dofs: np.ndarray
    values: np.ndarray
    sigma: float
    particles: np.ndarray  # (K // 3,) particle of every measured point


def _target(points, sigma: float, fixed: frozenset[int] = frozenset()) -> _Target:
    """The measured points of one case / time, leaving out those on ``fixed`` particles."""
    idx = np.array([i for i, p in enumerate(points) if p is not None and i not in fixed],
                   dtype=np.int64)
    vals = np.array([points[i] for i in idx], dtype=np.float64).reshape(-1)
    dofs = (3 * idx[:, None] + np.arange(3)).reshape(-1)
    return _Target(dofs, vals, sigma, idx)


def forces_of(loads: list[Load], n: int) -> np.ndarray:
    """The (n, 3) float64 external forces of ``loads`` (several on one particle add up)."""
    f = np.zeros((n, 3))
    for load in loads:
        f[load.particle] += load.force
    return f



def equilibrium(model, forces: np.ndarray, warm: np.ndarray | None = None,
                should_stop: Callable[[], bool] | None = None):
    """Static equilibrium F(x) = 0 under constant ``forces`` (N, 3) (creep branch: loading).

    warm: optional start positions (N, 3); the rest state is tried when Newton
    does not converge from them. should_stop: asked before every linear solve
    (:class:`Cancelled` when it answers True). Returns (state, control, number of solves).
    """
    control = Control(forces=forces) if forces.any() else None
    tol = 1e-10 * max(1.0, float(np.abs(forces).max(initial=0.0)))
    solves = 0
    for start in ((warm, None) if warm is not None else (None,)):
        state = model.initial_state()
        if start is not None:
            state.x[:] = start
        res = static_solve(model, state, control, tol=tol, branch="creep",
                           check=_checker(should_stop))
        solves += 1
        if res.converged:
            break
    if not np.isfinite(res.state.x).all() or res.residual > 1e3 * tol:
        raise ParameterError(f"calibration: the static solve did not converge (residual "
                             f"{res.residual:.3g} after {res.steps} Newton iterations)")
    return res.state, control, solves


class Branches:
    """The virtual springs' branch flags of one simulation, step by step: recorded by the
    nominal run, replayed by the runs of a finite-difference Jacobian (module docstring).

    Only the steps where the flags change are kept, (N,) bool each, at most
    ``MAX_BRANCH_BYTES`` in all; past that the record is ``complete = False`` and a replay
    leaves the later steps' flags to the run itself."""

    def __init__(self) -> None:
        self.changes: dict[int, np.ndarray] = {}
        self.complete, self._bytes = True, 0

    def record(self, step: int, flags: np.ndarray, previous: np.ndarray) -> None:
        if self.complete and not np.array_equal(flags, previous):
            self._bytes += flags.nbytes
            if self._bytes > MAX_BRANCH_BYTES:
                self.complete = False
                return
            self.changes[step] = flags.copy()

    def flags(self, step: int, previous: np.ndarray) -> np.ndarray:
        return self.changes.get(step, previous)


def _replay(model, branches: Branches, step: int, before, after) -> None:
    """Force the nominal run's flags on ``after`` (the state after ``step``), its relaxation
    factors recomputed at the forced switches with this model's laws."""
    if not branches.complete and step > max(branches.changes, default=-1):
        return
    forced = branches.flags(step, before.extending)
    if np.array_equal(forced, after.extending):
        return
    vp = model.virtual
    if vp is not None and vp.continuous:
        after.relax_scale[:] = relax_scales(after.x, model.kinematics.rest, before.extending,
                                            forced, before.relax_scale, model.creep,
                                            model.relax, vp.eps)
    after.extending[:] = forced


def simulate(model, initial_forces: np.ndarray, schedule, times: np.ndarray,
             integrator: str, dt: float,
             should_stop: Callable[[], bool] | None = None,
             record: Branches | None = None, replay: Branches | None = None) -> np.ndarray:
    """Positions (T, N, 3) at ``times`` (T,) s of a load protocol starting at t = 0.

    Starts at the static equilibrium under ``initial_forces`` (N, 3) (at rest when
    zero), at zero velocity. schedule: [(t_start s, forces (N, 3))] in order (the first at
    0), or one (N, 3) array acting from t = 0; a step starting at ``k dt`` uses the phase
    that has begun by then. The integrator steps at ``dt`` (s) and positions are
    interpolated linearly between steps. record / replay: the virtual springs' branch
    flags of every step kept into / forced from a :class:`Branches`. should_stop: asked
    every ``SERIES_CHECK_STEPS`` steps (:class:`Cancelled`).
    """
    if isinstance(schedule, np.ndarray):
        schedule = [(0.0, schedule)]
    check = _checker(should_stop)
    state = (equilibrium(model, initial_forces, should_stop=should_stop)[0]
             if initial_forces.any() else model.initial_state())
    state.v[:] = 0.0
    controls = [(t0, Control(forces=f) if f.any() else None) for t0, f in schedule]
    integ = make_integrator(integrator, model)
    a, b = state.copy(), state.copy()
    prev = a.x.copy()
    out = np.empty((len(times), model.n, 3))
    steps, phase = 0, 0
    for k, t in enumerate(times):
        while steps * dt < t - 1e-9 * dt:
            while phase + 1 < len(controls) and controls[phase + 1][0] <= steps * dt + 1e-9 * dt:
                phase += 1
            prev[:] = a.x
            integ.step(a, b, controls[phase][1], dt)
            if replay is not None:
                _replay(model, replay, steps, a, b)
            elif record is not None:
                record.record(steps, b.extending, a.extending)
            a, b = b, a
            steps += 1
            if check is not None and steps % SERIES_CHECK_STEPS == 0:
                check()
        w = (steps * dt - t) / dt if steps else 0.0
        out[k] = w * prev + (1.0 - w) * a.x
    if not np.isfinite(out).all():
        raise ParameterError("calibration: a time-series simulation diverged")
    return out


class Problem:
    """Residuals and Jacobian of fitting ``params`` of ``scene`` to ``measurement``.

    gradient: ``"ift"`` (implicit function theorem, default) or ``"fd"`` (forward
    differences of whole solves, for comparison). ``solves`` counts static solves
    and simulations done so far. should_stop: () -> bool, asked as the computation goes
    (see the module docstring); True raises :class:`Cancelled`.
    """

    def __init__(self, scene: Scene, measurement: Measurement, params: list[FitParam],
                 gradient: str = "ift", should_stop: Callable[[], bool] | None = None) -> None:
        if gradient not in ("ift", "fd"):
            raise ParameterError(f"gradient: expected 'ift' or 'fd', got {gradient!r}")
        self.scene, self.measurement, self.params, self.gradient = scene, measurement, params, gradient
        rest = (np.asarray(measurement.rest, dtype=np.float64) if measurement.rest is not None
                else scene_rest_lattice(scene))
        self.rest = rest
        self.n = rest.shape[0] * rest.shape[1]
        check_measurement(measurement, scene, rest)  # counts and bounds: DataError
        items = [*measurement.cases, *measurement.series]
        self.absolute_sigma = all((it.sigma or measurement.sigma) is not None for it in items)
        sig = [float(it.sigma or measurement.sigma or 1.0) for it in items]
        # a fixed particle cannot move: as data it would only shrink the standard errors
        start = scene_model(scene, rest)
        fixed = frozenset(int(i) for i in np.nonzero(start.fixed)[0])
        #: springs per family in the model (the fitted coefficients never change which exist)
        self.springs_built = {f: sl.stop - sl.start for f, sl in start.families.items()}
        rows = [c.positions for c in measurement.cases] + \
            [row for s in measurement.series for row in s.positions]
        #: fixed particles the measurement gives positions for (left out of the fit)
        self.fixed_measured = sorted({i for row in rows for i, q in enumerate(row)
                                      if q is not None and i in fixed})
        self.cases = [(forces_of(c.loads, self.n), _target(c.positions, s, fixed))
                      for c, s in zip(measurement.cases, sig, strict=False)]
        self.series = [(forces_of(s.initial_loads, self.n),
                        [(t0, forces_of(loads, self.n)) for t0, loads in s.schedule()],
                        np.asarray(s.times, dtype=np.float64),
                        [_target(row, sg, fixed) for row in s.positions])
                       for s, sg in zip(measurement.series, sig[len(self.cases):], strict=True)]
        if rows and not any(len(tg.dofs) for _, tg in self.cases) and \
                not any(len(tg.dofs) for ser in self.series for tg in ser[3]):
            raise DataError("measurement: every measured point is on a fixed particle "
                            f"({', '.join(map(str, self.fixed_measured))}): nothing to fit")
        dt = scene.physics.dt
        for i, s in enumerate(measurement.series):
            if s.times[-1] / dt > MAX_SERIES_STEPS:
                raise DataError(f"measurement: series.{i}.times ends at {s.times[-1]} s = "
                                f"{s.times[-1] / dt:.0f} steps of dt = {dt}: more than "
                                f"{MAX_SERIES_STEPS}")
        self.solves = 0
        self.should_stop = should_stop
        self._check = _checker(should_stop) or (lambda: None)
        self._warm: dict[int, np.ndarray] = {}
        #: (p bytes, model, case equilibria, case residuals, series residuals, series
        #: branches) at the last p
        self._last: tuple | None = None

    # ------------------------------------------------------------------ parameters
    def initial(self) -> np.ndarray:
        """The scene's current values of the fitted parameters, (P,) float64."""
        return np.array([float(get_path(self.scene, q.path)) for q in self.params])

    @property
    def lower(self) -> np.ndarray:
        return np.array([q.lo for q in self.params])

    @property
    def upper(self) -> np.ndarray:
        return np.array([q.hi for q in self.params])

    def scene_at(self, p: np.ndarray) -> Scene:
        """The scene with the fitted parameters set to ``p`` (validated)."""
        return scene_with(self.scene, {q.path: float(v) for q, v in zip(self.params, p,
                                                                        strict=True)},
                          source="calibration")

    def model_at(self, p: np.ndarray):
        return scene_model(self.scene_at(p), self.rest)

    # ------------------------------------------------------------------ model runs
    def _equilibrium(self, model, forces: np.ndarray, warm: np.ndarray | None = None):
        self._check()
        state, control, solves = equilibrium(model, forces, warm, self.should_stop)
        self.solves += solves
        return state, control

    def _simulate(self, model, series, record=None, replay=None) -> np.ndarray:
        f0, schedule, times, _ = series
        self.solves += 1 + int(f0.any())
        ph = self.scene.physics
        return simulate(model, f0, schedule, times, ph.integrator, ph.dt, self.should_stop,
                        record=record, replay=replay)

    def _series_residuals(self, model, record: list | None = None,
                          replay: list | None = None) -> list[np.ndarray]:
        """Residuals of every series; record: a list that gets each series' Branches;
        replay: such a list, whose branch flags the simulations are made to follow."""
        out = []
        for i, ser in enumerate(self.series):
            rec = Branches() if record is not None else None
            xs = self._simulate(model, ser, rec, replay[i] if replay is not None else None)
            if record is not None:
                record.append(rec)
            for x, tg in zip(xs, ser[3], strict=True):
                out.append((x.reshape(-1)[tg.dofs] - tg.values) / tg.sigma)
        return out

    def residuals(self, p: np.ndarray) -> np.ndarray:
        """r(p), (M,) float64; remembers the equilibria for :meth:`jacobian` at the same p."""
        p = np.asarray(p, dtype=np.float64)
        model = self.model_at(p)
        states, out = [], []
        for ci, (forces, tg) in enumerate(self.cases):
            state, control = self._equilibrium(model, forces, self._warm.get(ci))
            self._warm[ci] = state.x.copy()
            states.append((state, control))
            out.append((state.x.reshape(-1)[tg.dofs] - tg.values) / tg.sigma)
        ncase = sum(len(x) for x in out)
        branches: list[Branches] = []
        out += self._series_residuals(model, record=branches)
        r = np.concatenate(out)
        self._last = (p.tobytes(), model, states, r[:ncase], r[ncase:], branches)
        return r

    def jacobian(self, p: np.ndarray) -> np.ndarray:
        """dr/dp, (M, P) float64 (IFT for load cases, forward differences for time series)."""
        p = np.asarray(p, dtype=np.float64)
        if self._last is None or self._last[0] != p.tobytes():
            self.residuals(p)
        _, model, states, r_cases, r_series, branches = self._last
        blocks = []
        if self.cases:
            if self.gradient == "ift":
                perturbed = self._perturbed(p)
                blocks += [self._ift(model, st, ctl, tg, perturbed)
                           for (st, ctl), (_, tg) in zip(states, self.cases, strict=True)]
            else:
                blocks.append(self._fd(p, self._case_residuals, r_cases))
        if self.series:
            blocks.append(self._fd(p, functools.partial(self._series_residuals,
                                                        replay=branches), r_series))
        return np.vstack(blocks)

    def _case_residuals(self, model) -> list[np.ndarray]:
        out = []
        for ci, (forces, tg) in enumerate(self.cases):
            state, _ = self._equilibrium(model, forces, self._warm.get(ci))
            out.append((state.x.reshape(-1)[tg.dofs] - tg.values) / tg.sigma)
        return out

    def _step(self, p: np.ndarray, j: int) -> float:
        return 1e-6 * max(abs(float(p[j])), 1e-3)

    def _fd(self, p, residual_fn, base: np.ndarray) -> np.ndarray:
        """Forward differences of whole solves / simulations around ``base`` = r(p): (M_part, P)."""
        cols = []
        for j in range(len(p)):
            self._check()
            h = self._step(p, j)
            q = p.copy()
            q[j] = p[j] + h if p[j] + h <= self.params[j].hi else p[j] - h
            cols.append((np.concatenate(residual_fn(self.model_at(q))) - base) / (q[j] - p[j]))
        return np.stack(cols, axis=1)

    def _perturbed(self, p: np.ndarray) -> list[tuple[float, float, object, object]]:
        """Per parameter j: (p_j - h, p_j + h, model there, model at p_j + h); the lower
        point is p_j itself (model None) when p_j - h would leave the bounds."""
        out = []
        for j, q in enumerate(self.params):
            h = self._step(p, j)
            lo = p[j] - h if p[j] - h >= max(q.lo, 0.0) else p[j]
            plus, minus = p.copy(), p.copy()
            plus[j], minus[j] = p[j] + h, lo
            out.append((lo, p[j] + h, self.model_at(minus) if lo != p[j] else None,
                        self.model_at(plus)))
        return out

    def _ift(self, model, state, control, tg: _Target, perturbed) -> np.ndarray:
        """dr/dp of one load case by the implicit function theorem, (K, P).

        ``dx*/dp = -(dF/dx)^-1 dF/dp`` on the free coordinates, dF/dp a central
        difference of the force at the fixed equilibrium ``state`` (``perturbed``
        from :meth:`_perturbed`)."""
        self._check()
        fd = (3 * model.free_index[:, None] + np.arange(3)).reshape(-1)
        Kx, _ = force_jacobians(model, state, control)
        lu = spla.splu(Kx.tocsr()[fd][:, fd].tocsc())
        dF = np.empty((len(fd), len(perturbed)))
        for j, (lo, hi, m_lo, m_hi) in enumerate(perturbed):
            fp = compute_forces(m_hi, state, control).reshape(-1)
            fm = compute_forces(m_lo if m_lo is not None else model, state, control).reshape(-1)
            dF[:, j] = (fp - fm)[fd] / (hi - lo)
        dx = np.zeros((3 * model.n, len(perturbed)))
        dx[fd] = -lu.solve(dF)
        return dx[tg.dofs] / tg.sigma

    # ------------------------------------------------------------------ report helpers
    def point_residuals(self, p: np.ndarray) -> list[dict]:
        """Distance |x_model - x_measured| (length) of every measured point at ``p``."""
        model = self.model_at(p)
        out = []
        for ci, (forces, tg) in enumerate(self.cases):
            state, _ = self._equilibrium(model, forces, self._warm.get(ci))
            d = state.x.reshape(-1)[tg.dofs].reshape(-1, 3) - tg.values.reshape(-1, 3)
            name = self.measurement.cases[ci].name or f"case {ci}"
            out += [{"case": name, "time": None, "particle": int(i),
                     "residual": float(math.sqrt(float(v @ v)))}
                    for i, v in zip(tg.particles, d, strict=True)]
        for si, ser in enumerate(self.series):
            xs = self._simulate(model, ser)
            name = self.measurement.series[si].name or f"series {si}"
            for x, t, tg in zip(xs, ser[2], ser[3], strict=True):
                d = x.reshape(-1)[tg.dofs].reshape(-1, 3) - tg.values.reshape(-1, 3)
                out += [{"case": name, "time": float(t), "particle": int(i),
                         "residual": float(math.sqrt(float(v @ v)))}
                        for i, v in zip(tg.particles, d, strict=True)]
        return out

    def equilibria(self, p: np.ndarray) -> list[np.ndarray]:
        """Model equilibrium positions (N, 3) of every load case at ``p`` (for plots)."""
        model = self.model_at(p)
        return [self._equilibrium(model, f, self._warm.get(i))[0].x.copy()
                for i, (f, _) in enumerate(self.cases)]
