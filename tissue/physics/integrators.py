"""Time integrators with one interface: ``step(state_in, state_out, control, dt) -> state_out``.

    explicit    the article's scheme (SPEC 2.3), order 1:
                    a = F(x, v) / m;  x' = x + v dt + a dt^2 / 2;  v' = v + a dt
                (needs damping to be stable, see tissue.physics.stability)
    symplectic  semi-implicit Euler, order 1:  v' = v + a(x, v) dt;  x' = x + v' dt
    verlet      velocity Verlet, order 2:
                    x' = x + v dt + a dt^2/2;  a' = F(x', v + a dt)/m;  v' = v + (a + a') dt/2
                (velocity-dependent forces evaluated at the Euler-predicted velocity)
    implicit    backward Euler linearised once per step (Baraff & Witkin 1998), order 1:
                    (M - dt C - dt^2 K) dv = dt (F + dt K v);  v' = v + dv;  x' = x + dt v'
                K = dF/dx (with the stiffness laws' derivatives), C = dF/dv, sparse,
                solved on the free particles by CG with a Jacobi preconditioner
                (``solver="cg"``) or a direct sparse solve (``solver="direct"``).

Fixed particles are prescribed by the step's kinematics (x = rest, v = velocity of
``control.kinematics``, else of ``model.kinematics``: :func:`~tissue.physics.state.kinematics_of`):
they get zero inverse mass in the explicit schemes and are eliminated from the
implicit system (their velocity change moved to the right-hand side).
After every step the virtual springs' direction flags are updated from the new
state, ``t`` advances, and a non-finite value raises SimulationDiverged; the
input state is never written, so it is the last good state. (Passing the same
State as input and output is allowed but then loses that guarantee.)
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from types import MappingProxyType

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from tissue.errors import ParameterError
from tissue.physics.forces import compute_forces, force_jacobians, update_directions
from tissue.physics.stability import SimulationDiverged
from tissue.physics.state import State, kinematics_of

__all__ = [
    "INTEGRATORS",
    "ArticleExplicit",
    "ImplicitEuler",
    "Integrator",
    "SymplecticEuler",
    "VelocityVerlet",
    "make_integrator",
]


class Integrator:
    """Base class. Constructed with the model; holds only scratch buffers (no physics state)."""

    name = "base"
    #: global order of accuracy in dt
    order = 1
    #: "numpy" (reference) or "numba" (tissue.physics.fast); set by set_backend / make_integrator
    backend = "numpy"
    #: the compiled kernel (tissue.physics.fast.FastKernel) or None (NumPy reference)
    _fast = None

    def __init__(self, model):
        self.model = model
        self._f = np.zeros((model.n, 3))
        self.force_evaluations = 0

    def step(self, state_in: State, state_out: State, control=None, dt: float = 1e-3) -> State:
        """Advance ``state_in`` by ``dt`` (time) into ``state_out``; returns ``state_out``.

        control: a Control (loads, drags, and the step's Kinematics: None there means the
        model's own) or None."""
        if not (dt > 0 and np.isfinite(dt)):
            raise ParameterError(f"dt: expected a finite time step > 0, got {dt!r}")
        t0 = state_in.t
        dt = float(dt)
        if self._fast is not None:  # compiled backend (tissue.physics.fast)
            res = self._kernel_step(state_in, state_out, control, dt)  # a fast.StepResult or None
            if res is not None:
                self.force_evaluations += res.evaluations
                if res.status == res.NONFINITE:
                    raise self._diverged(t0, dt, res.first_bad, res.bad_count)
                if res.status == res.OK:
                    state_out.t = t0 + dt
                    return state_out
            # None or FALLBACK (res.reason says why): the NumPy reference below does this step
        if state_out is not state_in:  # the direction update compares with the input's flags
            np.copyto(state_out.extending, state_in.extending)
            np.copyto(state_out.relax_scale, state_in.relax_scale)
        with np.errstate(over="ignore", invalid="ignore"):  # non-finite -> SimulationDiverged
            self._advance(state_in, state_out, control, dt)
        self._finish(state_out, t0, dt, kinematics_of(self.model, control))
        return state_out

    def steps(self, a: State, b: State, control=None, dt: float = 1e-3, count: int = 1,
              deadline: float = math.inf) -> tuple[int, State, State]:
        """Up to ``count`` steps of ``dt`` (time) from ``a``, alternating between the States
        ``a`` and ``b`` as :meth:`step` into the other one would; stops early, between steps,
        once ``time.perf_counter()`` passes ``deadline`` (the frame watchdog). Returns
        (done, newest, other). Bit for bit ``done`` calls of :meth:`step`; on the compiled
        backend the per-call work (checks, kinematics, the drags) is done once for all of
        them (a 16 x 16 frame of 16 substeps: see docs/performance.md). Raises as
        :meth:`step` does (SimulationDiverged at the step that went non-finite)."""
        if not (dt > 0 and np.isfinite(dt)):
            raise ParameterError(f"dt: expected a finite time step > 0, got {dt!r}")
        dt = float(dt)
        done = 0
        batch = self._kernel_steps(a, b, control, dt, count, deadline) \
            if self._fast is not None else None
        if batch is not None:
            done, res = batch
            self.force_evaluations += res.evaluations * (done + (res.status != res.OK))
            if done % 2:
                a, b = b, a
            if res.status == res.NONFINITE:  # a: the failing step's (intact) input
                raise self._diverged(a.t, dt, res.first_bad, res.bad_count)
            if res.status == res.OK or done >= count:
                return done, a, b
            # FALLBACK: the per-step path below says why and runs the NumPy reference
        while done < count:
            self.step(a, b, control, dt)
            a, b = b, a
            done += 1
            if done < count and time.perf_counter() > deadline:
                break
        return done, a, b

    def forces(self, state: State, control=None) -> np.ndarray:
        """Total force (N, 3) float64 on ``state`` with this integrator's backend (the
        compiled kernel when attached, else the NumPy reference; equal to 1e-12)."""
        if self._fast is not None:
            return self._fast.forces(state, control)
        return compute_forces(self.model, state, control)

    def notify_model_changed(self) -> None:
        """The model's coefficients changed in place (spring k / c / h through
        :meth:`tissue.physics.model.Model.set_family_values`, mass, damping, virtual
        springs): refresh what this integrator derived from them. The compiled kernel repacks
        just the parts the model recorded as changed (``Model.changes_since``, which
        ``set_family_values`` / ``set_particle_values`` / ``set_virtual`` record); its thread
        choice and compiled code stay."""

    def set_backend(self, backend: str = "auto", precision: str = "float64") -> Integrator:
        """``"numpy"`` (reference), ``"numba"`` (compiled, tissue.physics.fast) or ``"auto"``
        (numba when importable and the laws are built-in, else numpy). Returns self.
        ``precision``: the compiled kernel's, ``"float64"`` or ``"float32"`` (its float32
        spring path; the reference is float64).

        Imported here, not at the top: ``import tissue`` stays free of numba's import time;
        the dependency is one way (integrators -> fast, never back)."""
        from tissue.physics import fast

        self.backend, self._fast = fast.select_kernel(self.model, backend, precision)
        return self

    def _kernel_step(self, s, out, control, dt):
        """This scheme's step on the compiled kernel: a ``fast.StepResult``, or None when
        this integrator's settings need the NumPy reference (explicit schemes: the fused step)."""
        return self._fast.step(self.name, s, out, control, dt)

    def _kernel_steps(self, a, b, control, dt, count, deadline):
        """:meth:`steps` on the compiled kernel: (done, last StepResult), or None when each
        step must go through :meth:`step` (this integrator's settings, a timed thread
        choice)."""
        return self._fast.steps(self.name, a, b, control, dt, count, deadline)

    def _advance(self, s, out, control, dt):  # pragma: no cover - abstract
        raise NotImplementedError

    def _accel(self, state, control) -> np.ndarray:
        F = compute_forces(self.model, state, control, out=self._f)
        self.force_evaluations += 1
        return F * self.model.inv_mass[:, None]

    def _finish(self, out: State, t0: float, dt: float, kin) -> None:
        model = self.model
        model.apply_fixed(out, kin)
        if not out.is_finite():
            bad = np.nonzero(~(np.isfinite(out.x).all(1) & np.isfinite(out.v).all(1)))[0]
            raise self._diverged(t0, dt, int(bad[0]), len(bad))
        update_directions(model, out, kin)
        out.t = t0 + dt

    def _diverged(self, t0: float, dt: float, first: int, count: int) -> SimulationDiverged:
        """The one divergence error of every integrator and backend (the input state is intact)."""
        return SimulationDiverged(
            f"{self.name} step at t={t0:.6g} with dt={dt:.6g} produced non-finite values "
            f"(first particle {first}, {count} in all): reduce dt (see "
            "tissue.physics.stability.critical_dt), add damping or lower the stiffness; "
            "the input state is the last good one",
            t=t0,
            dt=dt,
        )


class ArticleExplicit(Integrator):
    """The article's explicit scheme (SPEC 2.3): ``x += v dt + a dt^2/2``, ``v += a dt``."""

    name = "explicit"
    order = 1

    def _advance(self, s, out, control, dt):
        a = self._accel(s, control)
        out.x[:] = s.x + s.v * dt + (0.5 * dt * dt) * a
        out.v[:] = s.v + a * dt


class SymplecticEuler(Integrator):
    """Semi-implicit Euler: ``v' = v + a(x, v) dt``, ``x' = x + v' dt``."""

    name = "symplectic"
    order = 1

    def _advance(self, s, out, control, dt):
        a = self._accel(s, control)
        out.v[:] = s.v + a * dt
        out.x[:] = s.x + out.v * dt


class VelocityVerlet(Integrator):
    """Velocity Verlet (two force evaluations per step; second order also with damping)."""

    name = "verlet"
    order = 2

    def __init__(self, model):
        super().__init__(model)
        self._mid = model.initial_state()

    def _advance(self, s, out, control, dt):
        a0 = self._accel(s, control).copy()
        mid = self._mid
        mid.x[:] = s.x + s.v * dt + (0.5 * dt * dt) * a0
        mid.v[:] = s.v + a0 * dt  # predicted velocity for velocity-dependent forces
        np.copyto(mid.extending, s.extending)
        np.copyto(mid.relax_scale, s.relax_scale)
        mid.t = s.t + dt
        self.model.apply_fixed(mid, kinematics_of(self.model, control))
        a1 = self._accel(mid, control)
        out.v[:] = s.v + (0.5 * dt) * (a0 + a1)
        out.x[:] = mid.x


class ImplicitEuler(Integrator):
    """Linearised backward Euler (Baraff-Witkin) with a sparse solve on the free particles.

    solver: ``"cg"`` (Jacobi-preconditioned conjugate gradients, ``cg_rtol``,
    ``cg_maxiter``; falls back to a direct solve if CG does not converge) or
    ``"direct"`` (scipy.sparse.linalg.spsolve).
    definite: clamp compressive terms of K so the matrix stays SPD (default True,
    required for CG; the linearisation is then inexact for compressed springs).
    After a step, ``last_iterations`` holds the CG iteration count (0 for direct).
    """

    name = "implicit"
    order = 1

    def __init__(self, model, solver: str = "cg", cg_rtol: float = 1e-10, cg_maxiter: int | None = None,
                 definite: bool = True):  # fmt: skip
        super().__init__(model)
        if solver not in ("cg", "direct"):
            raise ParameterError(f"solver: expected 'cg' or 'direct', got {solver!r}")
        self.solver = solver
        self.cg_rtol = float(cg_rtol)
        self.cg_maxiter = cg_maxiter
        self.definite = bool(definite)
        self.last_iterations = 0
        free = model.free_index
        self._fdofs = (3 * free[:, None] + np.arange(3)).ravel()
        fixed = np.nonzero(model.fixed)[0]
        self._cdofs = (3 * fixed[:, None] + np.arange(3)).ravel()
        self._mass3 = np.repeat(model.mass, 3)

    def notify_model_changed(self) -> None:
        """The masses may have changed: the system's mass diagonal is re-read."""
        self._mass3 = np.repeat(self.model.mass, 3)

    def _kernel_steps(self, a, b, control, dt, count, deadline):
        return None  # one solve a step: nothing per call to share

    def _kernel_step(self, s, out, control, dt):
        if self.solver != "cg":
            return None  # the direct sparse solve: the NumPy reference
        res = self._fast.implicit_step(s, out, control, dt, cg_rtol=self.cg_rtol,
                                       cg_maxiter=self.cg_maxiter, definite=self.definite)  # fmt: skip
        self.last_iterations = res.iterations
        return res

    def _advance(self, s, out, control, dt):
        model = self.model
        F = compute_forces(model, s, control, out=self._f)
        self.force_evaluations += 1
        Kx, Cv = force_jacobians(model, s, control, definite=self.definite)
        v0 = s.v.reshape(-1)
        A = (sp.diags(self._mass3) - dt * Cv - (dt * dt) * Kx).tocsr()
        b = dt * (F.reshape(-1) + dt * (Kx @ v0))
        fd, cd = self._fdofs, self._cdofs
        dv = np.zeros_like(v0)
        if len(cd):
            dv[cd] = kinematics_of(model, control).velocity.reshape(-1)[cd] - v0[cd]
        if len(fd):
            A_ff = A[fd][:, fd]
            b_f = b[fd]
            if len(cd):
                b_f = b_f - A[fd][:, cd] @ dv[cd]
            dv[fd] = self._solve(A_ff, b_f)
        out.v[:] = (v0 + dv).reshape(-1, 3)
        out.x[:] = s.x + dt * out.v

    def _solve(self, A, b):
        if self.solver == "direct":
            self.last_iterations = 0
            return spla.spsolve(A.tocsc(), b)
        diag = A.diagonal()
        if np.any(diag <= 0) or not np.isfinite(diag).all():
            self.last_iterations = 0
            return spla.spsolve(A.tocsc(), b)
        inv = 1.0 / diag
        M = spla.LinearOperator(A.shape, matvec=lambda r: inv * r, dtype=np.float64)
        count = [0]

        def cb(_xk):
            count[0] += 1

        x0 = inv * b
        sol, info = spla.cg(A, b, x0=x0, rtol=self.cg_rtol, atol=0.0, maxiter=self.cg_maxiter,
                            M=M, callback=cb)  # fmt: skip
        self.last_iterations = count[0]
        if info != 0:
            return spla.spsolve(A.tocsc(), b)
        return sol


#: integrator classes by name (read-only)
INTEGRATORS: Mapping[str, type[Integrator]] = MappingProxyType(
    {
        "explicit": ArticleExplicit,
        "symplectic": SymplecticEuler,
        "verlet": VelocityVerlet,
        "implicit": ImplicitEuler,
    }
)


def make_integrator(name: str, model, backend: str = "auto", precision: str = "float64",
                    **options) -> Integrator:  # fmt: skip
    """Integrator by name: ``"explicit"`` (article), ``"symplectic"``, ``"verlet"``, ``"implicit"``.

    backend: ``"auto"`` (numba when importable, else numpy), ``"numba"`` or ``"numpy"``
    (the reference). precision: the compiled kernel's (``"float64"`` | ``"float32"``, see
    tissue.physics.fast.FastKernel). options go to the constructor (implicit: solver,
    cg_rtol, cg_maxiter, definite).
    """
    if isinstance(name, Integrator):
        return name
    cls = INTEGRATORS.get(name)
    if cls is None:
        raise ParameterError(f"integrator: unknown name {name!r}; expected one of {list(INTEGRATORS)}")
    return cls(model, **options).set_backend(backend, precision)
