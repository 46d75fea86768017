"""Fit parameters: names like ``structural.k`` mapped to scene fields, with bounds.

Accepted names (each maps to ``physics.<name>`` in the scene):

    <family>.k | .c | .h      family in structural, shear, bending, reinforcing
    virtual.creep             the three creep coefficients (h1, h2, h3) -> 3 parameters
    virtual.creep.1           one of them (0 = h1, 1 = h2, 2 = h3); same for virtual.relax
    virtual.c                 virtual-spring damping
    mass, global_damping

A name may carry bounds: ``structural.k=0.5:200`` (default ``0:inf``; mass > 0).
Units are the scene's: k force/length, c force*time/length, h per law, h1
force/length^2, h2 force/length, h3 force, mass per particle, global_damping 1/s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from tissue.errors import ParameterError
from tissue.scene import FAMILY_NAMES

__all__ = ["FitParam", "parse_fit"]

_VECTORS = ("creep", "relax")
#: parameters that act on equilibria at all (the others only on time series)
STATIC_KINDS = ("k", "h", "creep", "relax")


@dataclass(frozen=True)
class FitParam:
    """One fitted scalar: display ``name``, dotted scene ``path``, bounds ``lo`` <= value <= ``hi``."""

    name: str
    path: str
    lo: float
    hi: float

    @property
    def static(self) -> bool:
        """Whether the parameter can change a static equilibrium (damping and mass cannot)."""
        parts = self.name.split(".")
        return len(parts) > 1 and parts[1] in STATIC_KINDS


def _bounds(text: str, name: str) -> tuple[float, float]:
    try:
        lo_s, hi_s = text.split(":")
        lo, hi = float(lo_s) if lo_s else 0.0, float(hi_s) if hi_s else math.inf
    except ValueError:
        raise ParameterError(f"--fit {name}={text}: expected bounds LO:HI, e.g. 0.1:100") from None
    if math.isnan(lo) or math.isnan(hi) or not lo < hi or lo == math.inf:
        raise ParameterError(f"--fit {name}={text}: expected LO < HI")
    return lo, hi


def _expand(name: str) -> list[str]:
    parts = name.split(".")
    if name in ("mass", "global_damping"):
        return [name]
    if len(parts) == 2 and parts[0] in FAMILY_NAMES and parts[1] in ("k", "c", "h"):
        return [name]
    if parts[0] == "virtual":
        if len(parts) == 2 and parts[1] in _VECTORS:
            return [f"{name}.{i}" for i in range(3)]
        if len(parts) == 3 and parts[1] in _VECTORS and parts[2] in ("0", "1", "2"):
            return [name]
        if len(parts) == 2 and parts[1] == "c":
            return [name]
    raise ParameterError(
        f"--fit {name}: unknown parameter; expected <family>.k|c|h (families "
        f"{', '.join(FAMILY_NAMES)}), virtual.creep[.i], virtual.relax[.i], virtual.c, mass "
        "or global_damping")


def parse_fit(specs: list[str] | str) -> list[FitParam]:
    """Parse ``--fit`` values (a list, or one comma-separated string) into FitParams.

    ``["structural.k=1:100", "virtual.creep"]`` -> structural.k, virtual.creep.0..2.
    Raises ParameterError naming the bad entry (unknown name, bad bounds, duplicate).
    """
    items = [s for spec in ([specs] if isinstance(specs, str) else specs)
             for s in spec.split(",") if s.strip()]
    out: list[FitParam] = []
    for item in items:
        name, _, bounds = item.strip().partition("=")
        lo, hi = _bounds(bounds, name) if bounds else (0.0, math.inf)
        for full in _expand(name):
            if full == "mass":
                lo = max(lo, 1e-12)
            if any(p.name == full for p in out):
                raise ParameterError(f"--fit {full}: given twice")
            out.append(FitParam(full, f"physics.{full}", lo, hi))
    if not out:
        raise ParameterError("--fit: name at least one parameter, e.g. structural.k")
    return out
