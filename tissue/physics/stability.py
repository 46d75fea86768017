"""Stability: the divergence error and a cheap estimate of the explicit time-step limit.

For an undamped leapfrog-type scheme (symplectic Euler, velocity Verlet) the
linearised system is stable while ``dt < dt_crit = 2 / sqrt(lambda_max)``,
``lambda_max`` the largest eigenvalue of ``M^-1 K`` (K = -dF/dx restricted to
the free particles, at the given state). Two estimates:

    gershgorin  upper bound of lambda_max (so dt_crit is a safe lower bound):
                max_i sum_j |K_ij| / sqrt(m_i m_j)
    power       a few power iterations on M^-1/2 K M^-1/2 (close to the true
                value from below, so dt_crit slightly optimistic)

The article's explicit scheme (``x += v dt + a dt^2/2; v += a dt``) is NOT
stable without damping at any dt (its amplification factor per step for a
mode of frequency w is ``sqrt(1 + (w dt)^2 / 2)``); it needs damping that
removes more than that, so use it with damped models and dt well below dt_crit.
"""

from __future__ import annotations

import numpy as np

from tissue.errors import ParameterError

__all__ = ["SimulationDiverged", "critical_dt", "lambda_max"]


class SimulationDiverged(ParameterError):
    """A step produced non-finite positions or velocities (dt too large, stiffness too high...).

    The integrator never writes into its input state, so the caller can restore
    it. Attributes: ``t`` (time of the last good state), ``dt``.
    """

    def __init__(self, message: str, t: float = float("nan"), dt: float = float("nan")):
        super().__init__(message)
        self.t = t
        self.dt = dt


def _free_stiffness(model, state, control):
    from tissue.physics.forces import force_jacobians

    if state is None:
        state = model.initial_state()
    Kx, _ = force_jacobians(model, state, control, definite=True)
    dofs = (3 * model.free_index[:, None] + np.arange(3)).ravel()
    K = -Kx[dofs][:, dofs]
    m = np.repeat(model.mass[model.free_index], 3)
    return K.tocsr(), m


def lambda_max(model, state=None, control=None, method: str = "gershgorin", iterations: int = 60) -> float:
    """Estimate of the largest eigenvalue of ``M^-1 K`` (1/time^2) over the free particles.

    method: ``"gershgorin"`` (upper bound) or ``"power"`` (power iteration,
    ``iterations`` steps, deterministic start). State defaults to the rest state.
    """
    if len(model.free_index) == 0:
        return 0.0
    K, m = _free_stiffness(model, state, control)
    s = 1.0 / np.sqrt(m)
    if method == "gershgorin":
        A = abs(K).tocsr()
        # sum_j |K_ij| s_i s_j
        row = s * (A @ s)
        return float(row.max()) if len(row) else 0.0
    if method == "power":
        n = K.shape[0]
        rng = np.random.default_rng(12345)
        y = rng.standard_normal(n)
        y /= np.linalg.norm(y)
        lam = 0.0
        for _ in range(iterations):
            z = s * (K @ (s * y))
            nz = np.linalg.norm(z)
            if nz == 0:
                return 0.0
            lam = float(y @ z)
            y = z / nz
        return max(lam, 0.0)
    raise ParameterError(f"method: expected 'gershgorin' or 'power', got {method!r}")


def critical_dt(model, state=None, control=None, method: str = "gershgorin", iterations: int = 60) -> float:
    """Explicit stability limit ``dt_crit = 2 / sqrt(lambda_max(M^-1 K))`` (time); inf if K = 0."""
    lam = lambda_max(model, state, control, method, iterations)
    return float("inf") if lam <= 0 else 2.0 / float(np.sqrt(lam))
