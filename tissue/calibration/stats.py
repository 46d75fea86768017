"""Uncertainty of a least-squares fit: standard errors, correlations, identifiability.

With residuals ``r`` (M,) and Jacobian ``J = dr/dp`` (M, P) at the optimum:

    Cov(p) = s^2 (J^T J)^-1,   s^2 = r^T r / (M - P)   (no sigmas given: scaled by the residual)
    Cov(p) = (J^T J)^-1                                 (r already divided by the given sigmas)
    stderr_j = sqrt(Cov_jj),   corr_ij = Cov_ij / (stderr_i stderr_j)

Identifiability: on the column-scaled ``Js = J D^-1`` (``D = diag(|J_j|)``), a
parameter with ``|J_j| = 0`` has no effect on the data; a relative singular
value ``s_min / s_max < RANK_TOL`` means a combination of parameters the data
cannot see (the parameters with large weight in its singular vector are named);
``|corr_ij| > CORR_TOL`` names a pair the data cannot separate.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["CORR_TOL", "INTERVAL_Z", "RANK_TOL", "fit_statistics", "interval"]

CORR_TOL = 0.99
RANK_TOL = 1e-8


#: the intervals' half-width in standard errors (95 % of a normal distribution)
INTERVAL_Z = 1.96


def interval(value: float, stderr: float | None, lower_bound: float) -> dict:
    """The 95 % interval of a fitted value: on a log scale for a parameter bounded below by
    0 (``value * exp(+-z se / value)``: the delta method in ``log p``, whose curvature is the
    better guide for a stiffness; never below 0), else ``value +- z se``. Returns
    ``{"lo", "hi", "scale": "log" | "linear"}`` (None bounds when ``stderr`` is undetermined)."""
    if stderr is None or not math.isfinite(stderr):
        return {"lo": None, "hi": None, "scale": "linear"}
    if lower_bound >= 0.0 and value > 0.0:
        w = INTERVAL_Z * stderr / value
        hi = value * math.exp(w) if w < 700 else math.inf
        return {"lo": value * math.exp(-w), "hi": _finite_or_none(hi), "scale": "log"}
    return {"lo": value - INTERVAL_Z * stderr, "hi": value + INTERVAL_Z * stderr,
            "scale": "linear"}


def _finite_or_none(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def fit_statistics(J: np.ndarray, r: np.ndarray, names: list[str],
                   absolute_sigma: bool, no_effect: dict[str, str] | None = None) -> dict:
    """Standard errors, correlation matrix and identifiability warnings of a fit.

    J: (M, P) float64, r: (M,) float64 (both divided by the sigmas when
    ``absolute_sigma``). Returns ``{"stderr": [P], "correlation": [[P x P]],
    "sigma_scale": s, "dof": M - P, "singular_values": [P], "warnings": [str],
    "unidentifiable": [names]}`` with None where a value is undetermined. no_effect: name ->
    why that parameter cannot change the data (said when its column is zero).
    """
    m, p = J.shape
    dof = m - p
    norms = np.linalg.norm(J, axis=0)
    dead = norms == 0.0
    Js = J[:, ~dead] / norms[~dead]
    warnings, bad = [], set()
    for j in np.nonzero(dead)[0]:
        why = (no_effect or {}).get(names[j], "the measured points do not move when it changes")
        warnings.append(f"{names[j]} has no effect on the data ({why}): it cannot be determined")
        bad.add(names[j])
    live = [names[j] for j in np.nonzero(~dead)[0]]
    sv = np.zeros(0)
    cov_s = np.zeros((0, 0))
    if Js.shape[1]:
        _, sv, vt = np.linalg.svd(Js, full_matrices=False)
        rel = sv / sv[0] if sv[0] > 0 else np.zeros_like(sv)
        small = rel < RANK_TOL
        for k in np.nonzero(small)[0]:
            weights = np.abs(vt[k])
            involved = [live[i] for i in np.nonzero(weights > 0.2)[0]]
            warnings.append(f"the data cannot separate {', '.join(involved)} (relative singular "
                            f"value {rel[k]:.1e}): only a combination of them is determined")
            bad.update(involved)
        inv = np.where(small, 0.0, 1.0 / np.where(sv > 0, sv, 1.0) ** 2)
        cov_s = (vt.T * inv) @ vt
        if small.any():
            null = np.abs(vt[small]).max(axis=0) > 0.2
            cov_s[null, :] = np.nan
            cov_s[:, null] = np.nan
    s2 = 1.0
    if not absolute_sigma:
        s2 = float(r @ r) / dof if dof > 0 else math.nan
    unit = np.full((p, p), math.nan)  # (J^T J)^-1: its correlations do not depend on s^2
    live_idx = np.nonzero(~dead)[0]
    unit[np.ix_(live_idx, live_idx)] = cov_s / np.outer(norms[live_idx], norms[live_idx])
    u = np.sqrt(np.diag(unit))
    se = math.sqrt(s2) * u if s2 == s2 else np.full(p, math.nan)
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = unit / np.outer(u, u)
    for i in range(p):
        for j in range(i + 1, p):
            c = corr[i, j]
            if math.isfinite(c) and abs(c) > CORR_TOL and not {names[i], names[j]} <= bad:
                warnings.append(f"the data cannot separate {names[i]} and {names[j]} "
                                f"(correlation {c:+.4f}); add load cases that load them "
                                "differently, or fix one of them")
                bad.update((names[i], names[j]))
    if dof <= 0 and not absolute_sigma:
        warnings.append(f"{m} measured coordinates for {p} parameters: no degrees of freedom "
                        "left to estimate the noise; standard errors are undetermined")
    return {
        "stderr": [_finite_or_none(x) for x in se],
        "correlation": [[_finite_or_none(x) for x in row] for row in corr],
        "sigma_scale": _finite_or_none(math.sqrt(s2)) if s2 == s2 else None,
        "dof": int(dof),
        "singular_values": [float(x) for x in sv],
        "warnings": warnings,
        "unidentifiable": sorted(bad),
    }
