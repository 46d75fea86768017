"""The physics model's parameters: plain values derived from the scene's physics table.

The user-facing definition of the physics, with the only defaults, bounds and units, is
the scene schema (:class:`tissue.spec.PhysicsSpec`, :class:`tissue.spec.FamilySpec`,
:class:`tissue.spec.VirtualSpec`). The model is built from plain values whose fields ARE
those tables' fields (the dataclasses below are generated from them, not restated), plus
what only code can give (per-particle fields, anisotropy, a custom law instance, gravity):

    FamilyParams   one spring family: FamilySpec's fields + k_field, c_field, direction_scale
    VirtualParams  virtual body springs: VirtualSpec's fields
    PhysicsParams  families, virtual, PhysicsSpec's mass / fixed / global_damping (mass may be
                   a per-particle array) + gravity, skip_fixed_springs

:func:`physics_model_params` turns a validated PhysicsSpec into these (field by field from the
table's own field list). Code that builds a model directly (tests, benchmarks, experiments
with their own lattice) states its values; the defaults here are neutral (no damping, no
virtual springs, unit mass, a unit linear spring), not a second set of physics choices. The
model checks only what it cannot survive (``check()``: the table's own bounds, unknown names),
with a :class:`~tissue.errors.ParameterError` naming the field.

Units are the data's (the sample heart data is in millimetres); forces are in model units,
time in model seconds. Experiment files are read above the physics
(:mod:`tissue.experiments.config`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from types import MappingProxyType
from typing import Annotated, Any

import numpy as np
from pydantic import TypeAdapter, ValidationError

from tissue.errors import ParameterError
from tissue.names import FAMILY_NAMES, FIXED_NAMES
from tissue.physics.laws import get_law
from tissue.spec import FamilySpec, PhysicsSpec, VirtualSpec

__all__ = [
    "FAMILY_NAMES",
    "FAMILY_OFFSETS",
    "FamilyParams",
    "PhysicsParams",
    "VirtualParams",
    "default_params",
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

#: the PhysicsSpec fields the model takes (the rest are the simulation's: lattice, step, accuracy)
MODEL_FIELDS = ("mass", "fixed", "global_damping")


def _adapter(spec, name: str) -> TypeAdapter:
    field = spec.model_fields[name]
    if not field.metadata:
        return TypeAdapter(field.annotation)
    return TypeAdapter(Annotated[(field.annotation, *field.metadata)])


def _expected(err: dict) -> str:
    """A pydantic error as "expected ...", in the words the model's messages use."""
    ctx, kind = err.get("ctx", {}), err.get("type")
    words = {"greater_than_equal": "a value >= {ge}", "greater_than": "a value > {gt}",
             "less_than_equal": "a value <= {le}", "less_than": "a value < {lt}",
             "finite_number": "a finite number"}
    if kind in words:
        return "expected " + words[kind].format(**ctx)
    if kind in ("float_parsing", "float_type", "int_type", "int_parsing"):
        return "expected a number"
    return "expected " + err.get("msg", "a valid value")[0].lower() + err.get("msg", " ")[1:]


def _check_fields(obj, adapters: Mapping[str, TypeAdapter], name: str) -> None:
    """Validate ``obj``'s table fields with the table's own bounds; ParameterError naming
    ``name.field`` (and the item of a tuple) and the value."""
    for key, adapter in adapters.items():
        value = getattr(obj, key)
        try:
            adapter.validate_python(value)
        except ValidationError as exc:
            err = exc.errors()[0]
            loc = "".join(f"[{x}]" for x in err.get("loc", ()) if isinstance(x, int))
            raise ParameterError(f"{name}.{key}{loc}: {_expected(err)}, got {value!r}") from None


def _derive(spec, cls_name: str, neutral: Mapping[str, Any], extra=(), bases=(), doc: str = "",
            required=()):
    """A dataclass whose fields are ``spec``'s named in ``neutral`` (the table's order,
    ``neutral`` defaults), after the ``required`` ``(name, type)`` rows and before the
    ``extra`` ``(name, type, dataclasses.field)`` rows: the plain value the model reads,
    derived from the table instead of restating it."""
    fields = [(key, Any, dataclasses.field(default=neutral[key])) for key in spec.model_fields
              if key in neutral]
    cls = dataclasses.make_dataclass(cls_name, [*required, *fields, *extra], bases=bases)
    cls.__module__ = __name__
    cls.__doc__ = doc
    return cls


class _FamilyMethods:
    @property
    def active(self) -> bool:
        """True when the family is enabled and its stiffness is non-zero."""
        if not self.enabled or self.k == 0.0:
            return False
        return not (self.k_field is not None and not np.any(np.asarray(self.k_field)))

    def check(self, name: str = "family") -> None:
        """Raise ParameterError for values the model cannot use (names the field)."""
        _check_fields(self, _FAMILY_ADAPTERS, name)
        law = get_law(self.law, f"{name}.law")
        # h's domain is the law's (an exponential law's b may be negative): finite here
        _finite(self.h, f"{name}.h")
        if law.name == "dynamic" and self.h < 0:
            raise ParameterError(f"{name}.h: dynamic law needs h >= 0, got {self.h!r}")
        if len(self.direction_scale) != 2:
            raise ParameterError(
                f"{name}.direction_scale: expected two numbers (s_u, s_v), got {self.direction_scale!r}"
            )
        for s in self.direction_scale:
            _finite(s, f"{name}.direction_scale")


def _finite(value, name: str) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ParameterError(f"{name}: expected a number, got {value!r}") from None
    if not math.isfinite(x):
        raise ParameterError(f"{name}: expected a finite number, got {value!r}")
    return x


_FAMILY_ADAPTERS = MappingProxyType({key: _adapter(FamilySpec, key) for key in ("enabled", "k", "c")})

FamilyParams = _derive(
    FamilySpec, "FamilyParams", {"enabled": True, "k": 1.0, "c": 0.0, "law": "linear", "h": 0.0},
    extra=[("k_field", Any, dataclasses.field(default=None)),
           ("c_field", Any, dataclasses.field(default=None)),
           ("direction_scale", Any, dataclasses.field(default=(1.0, 1.0)))],
    bases=(_FamilyMethods,), doc="""One spring family: the fields of :class:`tissue.spec.FamilySpec`
    (enabled, k force/length, c force*time/length, law, h) with neutral defaults, plus:

    law: also a StiffnessLaw instance; ``k == 0`` means not built.
    k_field, c_field: optional (P, Q) float64 per-particle multipliers (regions /
        masks); a spring gets the mean of its two end particles' values.
    direction_scale: (s_u, s_v) anisotropy multiplier; a spring with lattice
        offset (di, dj) is scaled by (|di| s_u + |dj| s_v) / (|di| + |dj|).
    """)


class _VirtualMethods:
    @property
    def active(self) -> bool:
        """True when enabled and any coefficient or the damping is non-zero."""
        return self.enabled and (any(self.creep) or any(self.relax) or self.c != 0.0)

    def check(self, name: str = "virtual") -> None:
        """Raise ParameterError for values the model cannot use."""
        _check_fields(self, _VIRTUAL_ADAPTERS, name)


_VIRTUAL_ADAPTERS = MappingProxyType({key: _adapter(VirtualSpec, key) for key in VirtualSpec.model_fields})

VirtualParams = _derive(
    VirtualSpec, "VirtualParams", {"enabled": True, "creep": (0.0, 0.0, 0.0),
                                   "relax": (0.0, 0.0, 0.0), "c": 0.0, "eps": 0.05,
                                   "continuous": True},
    bases=(_VirtualMethods,), doc="""Virtual body springs: zero rest length from each free
    particle to its rest position; the fields of :class:`tissue.spec.VirtualSpec`.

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
    nothing); the scene defaults are in :class:`tissue.spec.VirtualSpec`.
    """)


class _PhysicsMethods:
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
        if isinstance(self.fixed, str) and self.fixed not in FIXED_NAMES:
            raise ParameterError(
                f"fixed: expected 'corners', 'border', 'none' or a list of indices, got {self.fixed!r}"
            )
        _check_fields(self, _PHYSICS_ADAPTERS, "physics")
        if len(self.gravity) != 3:
            raise ParameterError(f"gravity: expected 3 numbers, got {self.gravity!r}")
        for g in self.gravity:
            _finite(g, "gravity")


_PHYSICS_ADAPTERS = MappingProxyType({"global_damping": _adapter(PhysicsSpec, "global_damping")})

PhysicsParams = _derive(
    PhysicsSpec, "PhysicsParams", {"mass": 1.0, "fixed": "corners", "global_damping": 0.0},
    required=[("families", dict[str, Any]), ("virtual", Any)],
    extra=[("gravity", Any, dataclasses.field(default=(0.0, 0.0, 0.0))),
           ("skip_fixed_springs", Any, dataclasses.field(default=True))],
    bases=(_PhysicsMethods,), doc="""All parameters of one mass-spring model.

    families: family name -> FamilyParams (missing names are not built); no default.
    virtual: VirtualParams; no default (``VirtualParams(enabled=False)`` for none).
    mass, fixed, global_damping: :class:`tissue.spec.PhysicsSpec`'s fields (neutral
    defaults: unit mass, corners fixed, no damping); mass may also be an array of shape
    (P, Q) / (N,); fixed a list of flat particle indices (row-major ``i * Q + j``). Fixed
    particles follow the rest lattice; global damping is mass-proportional, force
    ``-gamma m v`` (1/time).
    gravity: (3,) acceleration (length/time^2), force ``m g``.
    skip_fixed_springs: do not build springs whose two ends are both fixed
        (they cannot act on a free particle).
    """)


def physics_model_params(spec: PhysicsSpec) -> PhysicsParams:
    """The model's parameters from a validated :class:`tissue.spec.PhysicsSpec`, field by
    field from the tables' own field lists (nothing restated).

    The one place the scene schema becomes the model's value (scenes, the simulation, the
    step choice, the experiments all come through here). The physics lattice, step and
    accuracy fields are the simulation's, not the model's."""
    fams = {name: FamilyParams(**dict(getattr(spec, name))) for name in FAMILY_NAMES}
    virtual = VirtualParams(**dict(spec.virtual))
    shared = {key: getattr(spec, key) for key in MODEL_FIELDS}
    if not isinstance(shared["fixed"], str):
        shared["fixed"] = list(shared["fixed"])
    return PhysicsParams(families=fams, virtual=virtual, **shared)


def default_params() -> PhysicsParams:
    """The scene schema's default physics (the built-in heart's) as the model's value."""
    return physics_model_params(PhysicsSpec())
