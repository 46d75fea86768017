"""Warnings about a finished fit that its numbers alone do not show.

Each names the parameter or the points, the value and the reason:

- **at a bound**: ``|p_j - bound| <= BOUND_RTOL * scale_j`` (scale: the larger of
  ``|p_j|``, ``|initial_j|`` and ``|bound|``). The optimum lies on (or beyond) the bound, so
  ``stderr_j`` (a curvature at an interior optimum) is not an interval.
- **misfit**: with sigmas given, ``chi^2 / dof = cost / dof > CHI2_DOF_TOL``: the residuals
  are larger than the stated noise, so the standard errors (computed from that noise) are too
  small by ``sqrt(chi^2 / dof)``; the largest residuals are named.
- **undetermined**: ``stderr_j > SE_RTOL * |p_j|``: the data hardly determine ``p_j``.
- **implausible**: fitted stiffnesses ``<family>.k`` whose largest / smallest ratio is over
  ``STIFFNESS_RATIO_TOL`` (one tissue's spring families are within a few orders of magnitude).
- **cancelling scale**: with ``virtual.continuous`` the relaxation law is rescaled at each
  switch so that the force is continuous (``phi_relax * phi_creep(l) / phi_relax(l)``): its
  overall scale cancels exactly, so fitting every non-zero ``virtual.relax`` coefficient
  leaves one direction (all of them scaled together) that no data can see.
- **no effect**, with the reason: a family the model has no springs of, an ``h`` under a
  linear law, damping or mass on static equilibria, relaxation coefficients where nothing
  is released.

Inputs are plain data (the report's parts), so the same checks serve the CLI and the API.
"""

from __future__ import annotations

import math

import numpy as np

from tissue.calibration.parameters import FitParam

__all__ = ["BOUND_RTOL", "CHI2_DOF_TOL", "SE_RTOL", "STIFFNESS_RATIO_TOL", "cancelling_scale",
           "fit_warnings", "no_effect_reason"]

BOUND_RTOL = 1e-6
CHI2_DOF_TOL = 4.0
SE_RTOL = 10.0
STIFFNESS_RATIO_TOL = 1e3
_FAMILIES = ("structural", "shear", "bending", "reinforcing")


def no_effect_reason(param: FitParam, scene, springs_built: dict[str, int],
                     shape: tuple[int, int], static_only: bool) -> str:
    """Why ``param`` cannot change the data. springs_built: family -> springs in the model;
    shape: its lattice (P, Q); static_only: the measurement has load cases only."""
    parts = param.name.split(".")
    ph = scene.physics
    if parts[0] in _FAMILIES:
        fam = getattr(ph, parts[0])
        if not springs_built.get(parts[0]):
            why = ("it is disabled in the scene" if not fam.enabled else
                   f"a {shape[0]} x {shape[1]} lattice has none")
            return f"the model has no {parts[0]} springs: {why}"
        if parts[1] == "h" and fam.law == "linear":
            return f"the {parts[0]} law is linear: h acts only under the dynamic and exponential laws"
        if parts[1] == "c" and static_only:
            return "spring damping does not change a static equilibrium"
    if parts[0] == "virtual":
        if not ph.virtual.enabled:
            return "the virtual springs are disabled in the scene"
        if len(parts) > 1 and parts[1] == "c" and static_only:
            return "virtual-spring damping does not change a static equilibrium"
        if len(parts) > 1 and parts[1] == "relax" and static_only:
            return ("relaxation coefficients act only while a virtual spring shortens (a "
                    "release); a loaded equilibrium is reached on the creep branch")
    if param.name in ("mass", "global_damping") and static_only:
        return "mass and damping do not change a static equilibrium"
    return "the measured points do not move when it changes"


def cancelling_scale(params: list[FitParam], values: np.ndarray, scene) -> str | None:
    """The warning when the fitted relaxation coefficients' common scale cancels (module
    docstring), else None. values: (P,) float64, the fitted values."""
    vp = scene.physics.virtual
    if not (vp.enabled and vp.continuous):
        return None
    fitted = {int(q.name.split(".")[2]): v for q, v in zip(params, values, strict=True)
              if q.name.startswith("virtual.relax.")}
    relax = [fitted.get(i, h) for i, h in enumerate(vp.relax)]
    live = {i for i, h in enumerate(relax) if h != 0.0}
    if not fitted or not live <= set(fitted):
        return None
    names = ", ".join(f"virtual.relax.{i}" for i in sorted(fitted))
    return (f"{names}: with virtual.continuous = true the relaxation law is rescaled at each "
            "switch to keep the force continuous, so its overall scale cancels: scaled "
            "together they give the same residuals, and only their ratios are determined "
            "(fix one of them, e.g. at its current value)")


def fit_warnings(params: list[FitParam], values: np.ndarray, initial: np.ndarray,
                 stderr: list[float | None], cost: float, dof: int, absolute_sigma: bool,
                 points: list[dict]) -> list[str]:
    """The warnings of the module docstring (bound, misfit, undetermined, implausible).

    values, initial: (P,) float64; stderr: [P] (None undetermined); cost: sum of squared
    weighted residuals; points: the report's residual points ({case, time, particle,
    residual}, length units)."""
    out: list[str] = []
    for q, v, x0, se in zip(params, values, initial, stderr, strict=True):
        for side, b in (("lower", q.lo), ("upper", q.hi)):
            if not math.isfinite(b):
                continue
            scale = max(abs(v), abs(x0), abs(b), 1e-300)
            if abs(v - b) <= BOUND_RTOL * scale:
                out.append(f"{q.name} = {v:.4g} is at its {side} bound {b:g}: the best fit lies "
                           "on or beyond it, so its standard error is not an interval (widen "
                           "the bound, or fix the parameter)")
        if se is not None and v != 0 and se > SE_RTOL * abs(v):
            out.append(f"{q.name} = {v:.4g} +- {se:.3g}: the standard error is "
                       f"{se / abs(v):.3g}x the value, so the data hardly determine it")
    if absolute_sigma and dof > 0 and cost / dof > CHI2_DOF_TOL:
        ratio = cost / dof
        worst = sorted(points, key=lambda p: -p["residual"])[:3]
        named = ", ".join(f"particle {p['particle']} in {p['case']} ({p['residual']:.3g})"
                          for p in worst)
        out.append(f"chi^2/dof = {ratio:.3g} with the stated sigma: the residuals are "
                   f"{math.sqrt(ratio):.3g}x the noise the measurement states, so the standard "
                   f"errors are too small by that factor (a wrong sigma, a wrong model or bad "
                   f"points; largest residuals: {named})")
    ks = {q.name.split(".")[0]: v for q, v in zip(params, values, strict=True)
          if q.name.endswith(".k") and v > 0}
    if len(ks) >= 2:
        hi, lo = max(ks, key=ks.get), min(ks, key=ks.get)
        if ks[hi] / ks[lo] > STIFFNESS_RATIO_TOL:
            out.append(f"{hi}.k / {lo}.k = {ks[hi] / ks[lo]:.3g} ({ks[hi]:.4g} / {ks[lo]:.4g}): "
                       "an excellent fit can still be implausible for one tissue; check that "
                       "the load cases excite both families, or bound them")
    return out
