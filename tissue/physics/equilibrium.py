"""Run to equilibrium (dynamic) and a static equilibrium solver (Newton).

Equilibrium criterion (SPEC 2.3): the residual ``max_i |F_i|`` over the free
particles is at most ``tol`` (force units) AND the largest free-particle speed
is at most ``vtol`` (length/time).

``run_to_equilibrium`` integrates with any integrator until the criterion
holds (the article's way: "repeat until every particle's resultant force is
(near) zero"). ``static_solve`` finds ``F(x) = 0`` at zero velocity directly:
Newton on the free particles' positions with a Levenberg-type shift when the
tangent stiffness is not positive definite and a backtracking line search on
the potential energy (the residual norm as a fallback merit near convergence).

Which virtual-spring law does a static solve use? A static state has no
velocity, so the direction of motion is undefined; the branch is frozen for
the whole solve: ``branch="state"`` uses the flags in the given state
(initial states are flagged extending), ``"creep"`` forces the extending law
(loading), ``"relax"`` the shortening law (unloading; with
``VirtualParams.continuous`` the particles still extending switch at their
current offsets, i.e. the relaxation law is scaled to start where the creep
law left off, exactly as a dynamic release would). The result's flags are the
branch used.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from tissue.errors import ParameterError
from tissue.physics.forces import (
    compute_forces,
    force_jacobians,
    potential_energy,
    relax_scales,
    residual,
)
from tissue.physics.integrators import Integrator, make_integrator
from tissue.physics.stability import SimulationDiverged, critical_dt
from tissue.physics.state import State

__all__ = ["EquilibriumResult", "max_speed", "run_to_equilibrium", "static_solve"]


@dataclass
class EquilibriumResult:
    """Outcome of an equilibrium run.

    state: final State; converged: bool; steps: integrator steps or Newton
    iterations; residual: max |F| over free particles (force); max_speed
    (length/time); sim_time: simulated time (0 for static); wall_time (s);
    method: integrator name or ``"newton"``; dt: time step used (None for static).
    """

    state: State
    converged: bool
    steps: int
    residual: float
    max_speed: float
    sim_time: float
    wall_time: float
    method: str
    dt: float | None = None

    def summary(self) -> dict:
        """JSON-friendly dict of everything except the state."""
        return {
            "converged": self.converged,
            "steps": self.steps,
            "residual": self.residual,
            "max_speed": self.max_speed,
            "sim_time": self.sim_time,
            "wall_time": self.wall_time,
            "method": self.method,
            "dt": self.dt,
        }


def max_speed(model, state) -> float:
    """Largest speed |v_i| over the free particles (length/time)."""
    v = state.v[model.free_index]
    return float(np.sqrt(np.einsum("ij,ij->i", v, v)).max()) if len(v) else 0.0


def run_to_equilibrium(
    model,
    state: State,
    control=None,
    integrator: str | Integrator = "explicit",
    dt: float | None = None,
    tol: float = 1e-6,
    vtol: float | None = None,
    max_steps: int = 1_000_000,
    check_every: int = 10,
    dt_safety: float = 0.2,
    backend: str = "auto",
) -> EquilibriumResult:
    """Step from ``state`` until ``residual <= tol`` and ``max speed <= vtol`` (default vtol = tol).

    integrator: name or instance; dt: time step (default ``dt_safety *
    critical_dt``, Gershgorin bound at the start state); the criterion is
    checked every ``check_every`` steps. Raises SimulationDiverged on
    non-finite values. The input state is not modified. backend: for a named
    integrator, ``"auto"`` | ``"numba"`` | ``"numpy"`` (see make_integrator).
    """
    if tol <= 0:
        raise ParameterError(f"tol: expected a tolerance > 0, got {tol!r}")
    vtol = tol if vtol is None else float(vtol)
    integ = make_integrator(integrator, model, backend=backend)
    if dt is None:
        dtc = critical_dt(model, state, control)
        dt = dt_safety * (dtc if np.isfinite(dtc) else 1.0)
    t_start = time.perf_counter()
    a, b = state.copy(), state.copy()
    model.apply_fixed(a)
    steps = 0
    F = np.zeros((model.n, 3))
    res = residual(model, a, control, compute_forces(model, a, control, out=F))
    spd = max_speed(model, a)
    converged = res <= tol and spd <= vtol
    while not converged and steps < max_steps:
        for _ in range(check_every):
            integ.step(a, b, control, dt)
            a, b = b, a
            steps += 1
        res = residual(model, a, control, compute_forces(model, a, control, out=F))
        spd = max_speed(model, a)
        converged = res <= tol and spd <= vtol
    return EquilibriumResult(
        state=a,
        converged=bool(converged),
        steps=steps,
        residual=res,
        max_speed=spd,
        sim_time=a.t - state.t,
        wall_time=time.perf_counter() - t_start,
        method=integ.name,
        dt=float(dt),
    )


def static_solve(
    model,
    state: State,
    control=None,
    tol: float = 1e-9,
    max_iter: int = 200,
    branch: str = "state",
    check: Callable[[], None] | None = None,
) -> EquilibriumResult:
    """Static equilibrium ``F(x) = 0`` at ``v = 0`` by damped Newton; returns an EquilibriumResult.

    state: start positions (N, 3) (fixed particles put at their prescribed
    positions); branch: ``"state"`` | ``"creep"`` | ``"relax"`` (see module
    doc). tol: residual tolerance (force). Each iteration solves
    ``(K_ff + mu diag(K_ff)) dx = F_f`` (K = -dF/dx, exact), backtracks on the
    energy, and adapts mu (0 when Newton works). check: called before every linear
    solve; it may raise to abort the solve (a cancelled calibration stops here).
    """
    if branch not in ("state", "creep", "relax"):
        raise ParameterError(f"branch: expected 'state', 'creep' or 'relax', got {branch!r}")
    t_start = time.perf_counter()
    s = state.copy()
    s.v[:] = 0.0
    model.apply_fixed(s)
    s.v[:] = 0.0
    if branch == "creep":
        s.extending[:] = True
        s.relax_scale[:] = 1.0
    elif branch == "relax":
        new = np.zeros(model.n, dtype=bool)
        if model.virtual is not None and model.virtual.continuous:
            s.relax_scale[:] = relax_scales(
                s.x, model.rest, s.extending, new, s.relax_scale,
                model.creep, model.relax, model.virtual.eps,
            )  # fmt: skip
        s.extending[:] = new
    fd = (3 * model.free_index[:, None] + np.arange(3)).ravel()
    F = compute_forces(model, s, control)
    res = residual(model, s, control, F)
    mu = 0.0
    it = 0
    trial = s.copy()
    while res > tol and it < max_iter:
        it += 1
        Kx, _ = force_jacobians(model, s, control)
        K = (-Kx).tocsr()[fd][:, fd]
        Ff = F.reshape(-1)[fd]
        E0 = potential_energy(model, s, control)
        fnorm0 = float(Ff @ Ff)
        dscale = np.abs(K.diagonal())
        dscale = np.where(dscale > 0, dscale, max(float(dscale.max(initial=0.0)), 1.0))
        accepted = False
        for _attempt in range(30):
            if check is not None:
                check()
            A = (K + sp.diags(mu * dscale)).tocsc() if mu > 0 else K.tocsc()
            try:
                with np.errstate(all="ignore"), warnings.catch_warnings():
                    warnings.simplefilter("ignore", spla.MatrixRankWarning)
                    dx = spla.spsolve(A, Ff)
            except RuntimeError:
                dx = None
            if dx is None or not np.isfinite(dx).all() or float(dx @ Ff) <= 0.0:
                mu = max(1e-6, 10.0 * mu)
                continue
            alpha = 1.0
            slope = float(dx @ Ff)
            while alpha > 1e-10:
                trial.x[:] = s.x
                trial.x.reshape(-1)[fd] += alpha * dx
                trial.extending[:] = s.extending
                trial.relax_scale[:] = s.relax_scale
                E1 = potential_energy(model, trial, control)
                F1 = compute_forces(model, trial, control)
                f1 = F1.reshape(-1)[fd]
                if np.isfinite(E1) and (
                    E1 <= E0 - 1e-4 * alpha * slope or float(f1 @ f1) < (1 - 1e-4 * alpha) * fnorm0
                ):
                    accepted = True
                    break
                alpha *= 0.5
            if accepted:
                break
            mu = max(1e-6, 10.0 * mu)
        if not accepted:
            break
        s.x[:] = trial.x
        F = F1
        res = residual(model, s, control, F)
        mu = 0.0 if alpha == 1.0 else mu * 0.1
        if not np.isfinite(res):
            raise SimulationDiverged(f"static solve diverged at iteration {it} (residual {res})")
    return EquilibriumResult(
        state=s,
        converged=bool(res <= tol),
        steps=it,
        residual=float(res),
        max_speed=0.0,
        sim_time=0.0,
        wall_time=time.perf_counter() - t_start,
        method="newton",
        dt=None,
    )
