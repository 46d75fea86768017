"""Profile-likelihood intervals: where the curvature at the optimum is a poor guide.

For a fitted parameter ``p_j`` the profile is the least cost with ``p_j`` held at ``v`` and
every other fitted parameter refitted:

    c_j(v) = min over p_-j of  sum rho(r(v, p_-j))          (dimensionless, as the fit's cost)

and the 95 % profile interval is ``{v : c_j(v) - c_min <= DELTA}`` with ``DELTA`` the 95 %
point of chi^2 with one degree of freedom (3.841), times ``s^2 = c_min / dof`` when the
measurement states no sigma (the residuals are then lengths). Unlike ``p +- 1.96 se`` it
follows the cost where it is not a parabola (a parameter the data bound on one side only,
strongly nonlinear laws), at the price of refits.

Each end is found in ``t = log v`` (a parameter fitted on the log scale) or ``t = v``: a step
out from the optimum of the curvature interval's half-width, doubled until the cost rises by
more than ``DELTA`` (at most ``MAX_EXPANSIONS`` times, or to the parameter's bound: then the
interval reaches the bound, or is open: ``None``), then ``BISECTIONS`` bisections of the bracket. So an
end costs at most ``MAX_EXPANSIONS + BISECTIONS`` refits, each one bounded by ``max_nfev``.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

__all__ = ["BISECTIONS", "CHI2_95", "MAX_EXPANSIONS", "profile_interval"]

#: the 95 % point of chi^2 with one degree of freedom
CHI2_95 = 3.841458820694124
MAX_EXPANSIONS = 8
BISECTIONS = 7


def profile_interval(cost_at: Callable[[float, np.ndarray], tuple[float, np.ndarray]],
                     value: float, others: np.ndarray, cost_min: float, delta: float,
                     half_width: float | None, log: bool, lo: float, hi: float) -> dict:
    """The profile interval of one parameter (module docstring).

    cost_at(v, start) -> (least cost with the parameter at v, the other parameters there),
    ``start`` the others' starting values (P - 1,) float64; value: the fitted value;
    others: the other parameters at the optimum; cost_min: the optimum's cost; delta: the
    cost rise that bounds the interval; half_width: the curvature interval's half-width in t
    (None: undetermined); log: search in log v; lo, hi: the parameter's bounds.
    Returns ``{"lo", "hi", "fits"}``: an end is the bound itself when the cost stays within
    delta up to a finite bound, None when it never rose that far (open)."""
    to_t = math.log if log else float
    to_v = math.exp if log else float
    t0 = to_t(value)
    t_lo = to_t(lo) if (lo > 0 or not log) else -math.inf
    t_hi = to_t(hi) if math.isfinite(hi) else math.inf
    step0 = half_width if half_width and math.isfinite(half_width) and half_width > 0 else (
        0.1 if log else 0.1 * max(abs(value), 1.0))
    fits = 0
    ends = []
    for side in (-1.0, 1.0):
        bound = t_lo if side < 0 else t_hi
        t_in, start, t_out, at_bound = t0, others, None, False
        step = step0
        for _ in range(MAX_EXPANSIONS):
            t = t0 + side * step
            at_bound = (t <= bound) if side < 0 else (t >= bound)
            if at_bound:
                t = bound if math.isfinite(bound) else t
            c, x = cost_at(to_v(t), start)
            fits += 1
            if c - cost_min > delta:
                t_out = t
                break
            t_in, start = t, x
            if at_bound:
                break
            step *= 2.0
        if t_out is None:  # never rose past delta: open up to the bound (or the search's end)
            ends.append(to_v(t_in) if at_bound and math.isfinite(bound) else None)
            continue
        for _ in range(BISECTIONS):
            t = 0.5 * (t_in + t_out)
            c, x = cost_at(to_v(t), start)
            fits += 1
            if c - cost_min > delta:
                t_out = t
            else:
                t_in, start = t, x
        ends.append(to_v(0.5 * (t_in + t_out)))
    return {"lo": ends[0], "hi": ends[1], "fits": fits}
