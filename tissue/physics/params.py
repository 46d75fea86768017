"""The physics model's parameters: an internal, already-validated value.

The user-facing definition of the physics, with the only defaults, is the
scene schema :class:`tissue.scene.PhysicsSpec`; :func:`physics_model_params`
is the one function that turns it into these dataclasses, which the model is
built from. Code that builds a model directly (tests, benchmarks, experiments
with their own lattice) states its values; the fields' defaults here are
neutral (no damping, no virtual springs, unit mass, a unit linear spring), not
a second set of physics choices. The model checks only what it cannot survive
(:meth:`PhysicsParams.check`: non-finite or negative numbers, unknown names).

Units are the data's (the sample heart data is in millimetres); forces are in
model units, time in model seconds.

    FamilyParams   one spring family (structural / shear / bending / reinforcing)
    VirtualParams  virtual body springs (creep / relaxation law, damping, ramp)
    PhysicsParams  everything: families, virtual springs, masses, fixed particles,
                   global damping, gravity

Experiment files (``tissue/scenes/experiments/eN.toml``) state their physics in
the scene dialect (``[physics]``, ``[physics.structural]``, ``[physics.virtual]``)
and are read by :func:`experiment_config` / :func:`experiment_physics`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

import numpy as np

from tissue.errors import ParameterError
from tissue.names import FAMILY_NAMES, FIXED_NAMES
from tissue.physics.laws import StiffnessLaw, get_law

__all__ = [
    "FAMILY_NAMES",
    "FAMILY_OFFSETS",
    "FamilyParams",
    "PhysicsParams",
    "VirtualParams",
    "default_params",
    "experiment_config",
    "experiment_physics",
    "physics_model_params",
]


#: lattice offsets (di, dj) of each family: particle (i, j) joins (i + di, j + dj)
FAMILY_OFFSETS: Mapping[str, tuple[tuple[int, int], ...]] = MappingProxyType(
    {
        "structural": ((1, 0), (0, 1)),  # (i,j)-(i+1,j), (i,j)-(i,j+1)
        "shear": ((1, 1), (-1, 1)),  # (i,j)-(i+1,j+1), (i+1,j)-(i,j+1)
        "bending": ((2, 0), (0, 2)),  # (i,j)-(i+2,j), (i,j)-(i,j+2)
        "reinforcing": ((2, 2), (-2, 2)),  # (i,j)-(i+2,j+2), (i+2,j)-(i,j+2)
    }
)


def _finite(value: float, name: str, minimum: float | None = 0.0) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ParameterError(f"{name}: expected a number, got {value!r}") from None
    if not math.isfinite(x):
        raise ParameterError(f"{name}: expected a finite number, got {value!r}")
    if minimum is not None and x < minimum:
        raise ParameterError(f"{name}: expected a value >= {minimum}, got {x!r}")
    return x


@dataclass
class FamilyParams:
    """One spring family.

    enabled: build the family at all.
    k: small-strain stiffness (force/length), >= 0; ``k == 0`` means not built.
    c: damping along the spring (force*time/length), >= 0: ``c (v_b - v_a).e``.
    law: ``"linear"`` | ``"dynamic"`` | ``"exponential"`` or a StiffnessLaw instance.
    h: the law's parameter (dynamic: force/length^2; exponential: b in 1/length).
    k_field, c_field: optional (P, Q) float64 per-particle multipliers (regions /
        masks); a spring gets the mean of its two end particles' values.
    direction_scale: (s_u, s_v) anisotropy multiplier; a spring with lattice
        offset (di, dj) is scaled by (|di| s_u + |dj| s_v) / (|di| + |dj|).
    """

    enabled: bool = True
    k: float = 1.0
    c: float = 0.0
    law: str | StiffnessLaw = "linear"
    h: float = 0.0
    k_field: np.ndarray | None = None
    c_field: np.ndarray | None = None
    direction_scale: tuple[float, float] = (1.0, 1.0)

    @property
    def active(self) -> bool:
        """True when the family is enabled and its stiffness is non-zero."""
        if not self.enabled or self.k == 0.0:
            return False
        return not (self.k_field is not None and not np.any(np.asarray(self.k_field)))

    def check(self, name: str = "family") -> None:
        """Raise ParameterError for values the model cannot use (names the field)."""
        _finite(self.k, f"{name}.k")
        _finite(self.c, f"{name}.c")
        law = get_law(self.law, f"{name}.law")
        _finite(self.h, f"{name}.h", minimum=None)
        if law.name == "dynamic" and self.h < 0:
            raise ParameterError(f"{name}.h: dynamic law needs h >= 0, got {self.h!r}")
        if len(self.direction_scale) != 2:
            raise ParameterError(
                f"{name}.direction_scale: expected two numbers (s_u, s_v), got {self.direction_scale!r}"
            )
        for s in self.direction_scale:
            _finite(s, f"{name}.direction_scale")


@dataclass
class VirtualParams:
    """Virtual body springs: zero rest length from each free particle to its rest position.

    Magnitude ``phi(l) = h1 l^2 + h2 l + h3 ramp(l/eps)`` (SPEC 2.2), with
    ``creep = (h1, h2, h3)`` while the spring extends (``(v - v_anchor).(x - anchor) > 0``)
    and ``relax`` while it shortens; damping force ``-c (v - v_anchor)``.
    Units: h1 force/length^2, h2 force/length, h3 force, eps length, c force*time/length.

    continuous: at each extend -> shorten switch, scale the relaxation law by
        ``s = phi_creep(l_s) / phi_relax(l_s)`` (kept until the next switch) so the
        force is continuous (a Masing-type unloading curve from the turning point,
        still reaching zero at rest). ``False`` is the article's plain switch: the
        force then jumps at every reversal, and in a coupled lattice this relay
        settles on a limit cycle (relax stiffer than creep: energy
        ``oint (phi_r - phi_c) dl`` is gained per cycle) or chatters (relax
        softer) instead of reaching equilibrium (measured on E2: no convergence
        in 30 000 steps for any damping tried). With ``continuous`` the model
        is passive when ``phi_relax / phi_creep`` does not decrease with l
        (e.g. ``h1_r / h1_c >= h2_r / h2_c`` with h3 = 0).

    The defaults are neutral: all coefficients zero (``VirtualParams()`` builds
    nothing); the scene defaults are in :class:`tissue.scene.VirtualSpec`.
    """

    enabled: bool = True
    creep: tuple[float, float, float] = (0.0, 0.0, 0.0)
    relax: tuple[float, float, float] = (0.0, 0.0, 0.0)
    c: float = 0.0
    eps: float = 0.05
    continuous: bool = True

    @property
    def active(self) -> bool:
        """True when enabled and any coefficient or the damping is non-zero."""
        return self.enabled and (any(self.creep) or any(self.relax) or self.c != 0.0)

    def check(self, name: str = "virtual") -> None:
        """Raise ParameterError for values the model cannot use."""
        for key in ("creep", "relax"):
            val = getattr(self, key)
            if len(val) != 3:
                raise ParameterError(f"{name}.{key}: expected (h1, h2, h3), got {val!r}")
            for i, x in enumerate(val):
                _finite(x, f"{name}.{key}[{i}]")
        _finite(self.c, f"{name}.c")
        eps = _finite(self.eps, f"{name}.eps")
        if eps <= 0:
            raise ParameterError(f"{name}.eps: expected a ramp length > 0, got {self.eps!r}")


@dataclass
class PhysicsParams:
    """All parameters of one mass-spring model.

    families: family name -> FamilyParams (missing names are not built); no default.
    virtual: VirtualParams; no default (``VirtualParams(enabled=False)`` for none).
    mass: per-particle mass (mass units), a float or an array of shape (P, Q) / (N,).
    fixed: ``"corners"`` | ``"border"`` | ``"none"`` | list of flat particle
        indices (row-major ``i * Q + j``). Fixed particles follow the rest lattice.
    global_damping: mass-proportional damping rate gamma (1/time): force ``-gamma m v``.
    gravity: (3,) acceleration (length/time^2), force ``m g``.
    skip_fixed_springs: do not build springs whose two ends are both fixed
        (they cannot act on a free particle).
    """

    families: dict[str, FamilyParams]
    virtual: VirtualParams
    mass: float | np.ndarray = 1.0
    fixed: str | list[int] = "corners"
    global_damping: float = 0.0
    gravity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    skip_fixed_springs: bool = True

    def check(self) -> None:
        """Raise ParameterError naming the first value the model cannot use (a guard for
        code that builds PhysicsParams directly; scene input is validated by the schema)."""
        for name, fam in self.families.items():
            if name not in FAMILY_NAMES:
                raise ParameterError(
                    f"families: unknown spring family {name!r}; expected one of {list(FAMILY_NAMES)}"
                )
            if not isinstance(fam, FamilyParams):
                raise ParameterError(f"families.{name}: expected FamilyParams, got {type(fam).__name__}")
            fam.check(f"families.{name}")
        self.virtual.check()
        m = np.asarray(self.mass, dtype=np.float64)
        if not np.all(np.isfinite(m)) or np.any(m <= 0):
            raise ParameterError(f"mass: expected finite masses > 0, got {self.mass!r}")
        if isinstance(self.fixed, str):
            if self.fixed not in FIXED_NAMES:
                raise ParameterError(
                    f"fixed: expected 'corners', 'border', 'none' or a list of indices, got {self.fixed!r}"
                )
        _finite(self.global_damping, "global_damping")
        if len(self.gravity) != 3:
            raise ParameterError(f"gravity: expected 3 numbers, got {self.gravity!r}")
        for g in self.gravity:
            _finite(g, "gravity", minimum=None)



def physics_model_params(spec) -> PhysicsParams:
    """The model's parameters from a validated :class:`tissue.scene.PhysicsSpec`.

    The one place the scene schema becomes the model's value (scenes, the
    simulation, the step choice, the experiments all come through here). The
    physics lattice, step and accuracy fields are the simulation's, not the model's.
    """
    fams = {}
    for name in FAMILY_NAMES:
        f = getattr(spec, name)
        fams[name] = FamilyParams(enabled=f.enabled, k=f.k, c=f.c, law=f.law, h=f.h)
    v = spec.virtual
    virtual = VirtualParams(enabled=v.enabled, creep=tuple(v.creep), relax=tuple(v.relax),
                            c=v.c, eps=v.eps, continuous=v.continuous)
    fixed = spec.fixed if isinstance(spec.fixed, str) else list(spec.fixed)
    return PhysicsParams(families=fams, virtual=virtual, mass=spec.mass, fixed=fixed,
                         global_damping=spec.global_damping)


def default_params() -> PhysicsParams:
    """The scene schema's default physics (the built-in heart's) as the model's value."""
    from tissue.scene import PhysicsSpec

    return physics_model_params(PhysicsSpec())


def experiment_physics(table: Mapping[str, Any], source: str = "physics") -> PhysicsParams:
    """An experiment's ``[physics]`` table (scene dialect) through the scene schema.

    Raises ParameterError naming ``source``, the field and the value."""
    from pydantic import ValidationError

    from tissue.scene import PhysicsSpec, format_validation_error

    try:
        spec = PhysicsSpec.model_validate(dict(table))
    except ValidationError as err:
        raise ParameterError(format_validation_error(err, source, prefix="physics.")) from None
    return physics_model_params(spec)


def experiment_config(path, options: Mapping[str, Any] | None = None) -> dict:
    """Read an experiment scene file (plain TOML) and apply run options.

    path: the ``tissue/scenes/experiments/eN.toml`` file. ``options`` override
    keys of its ``[run]`` table by name (``run(dt=0.01)``); an unknown name
    raises ParameterError listing the accepted ones. A ``[physics]`` table is
    checked through the scene schema here (:func:`experiment_physics`), so a bad
    value is refused on load naming the file and field. Returns the whole table.
    """
    import tomllib
    from pathlib import Path

    p = Path(path)
    try:
        cfg = tomllib.loads(p.read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ParameterError(f"{p}: cannot read the experiment scene: {exc}") from exc
    if "physics" in cfg:
        experiment_physics(cfg["physics"], p.name)
    run = cfg.setdefault("run", {})
    for key, value in (options or {}).items():
        if key not in run:
            raise ParameterError(
                f"{p.name}: unknown option {key!r}; expected one of {sorted(run)} (the [run] table)"
            )
        run[key] = value
    return cfg
