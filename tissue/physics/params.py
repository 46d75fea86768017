"""Parameters of the mass-spring model (plain dataclasses) and their validation.

Units are the data's (the sample heart data is in millimetres); forces are in
model units, time in model seconds. Defaults are OUR choices (the article gives
no values for them); every experiment scene file states its own values.

    FamilyParams   one spring family (structural / shear / bending / reinforcing)
    VirtualParams  virtual body springs (creep / relaxation law, damping, ramp)
    PhysicsParams  everything: families, virtual springs, masses, fixed particles,
                   global damping, gravity

``PhysicsParams.from_dict`` reads the plain-dict form used by TOML scene files
(``[physics]``, ``[physics.families.structural]``, ``[physics.virtual]``) and
rejects unknown keys with a :class:`ParameterError` naming the field.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from types import MappingProxyType
from typing import Any

import numpy as np

from tissue.errors import ParameterError
from tissue.physics.laws import StiffnessLaw, get_law

__all__ = [
    "FAMILY_NAMES",
    "FAMILY_OFFSETS",
    "FamilyParams",
    "PhysicsParams",
    "VirtualParams",
    "default_families",
    "experiment_config",
]

#: spring families in build order
FAMILY_NAMES: tuple[str, ...] = ("structural", "shear", "bending", "reinforcing")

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

    def validate(self, name: str = "family") -> None:
        """Raise ParameterError for out-of-range values (names the field)."""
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

    Defaults are ours (the E2 values): creep soft at small offsets and
    stiffening (large early offset under a small force, flattening as it
    grows); relaxation with a dominant quadratic term (scaled from the turning
    point: steeper there -> fast first recovery; small linear term -> slowing
    near rest), which also makes the loop dissipative.
    """

    enabled: bool = True
    creep: tuple[float, float, float] = (1.0, 0.5, 0.0)
    relax: tuple[float, float, float] = (3.0, 0.2, 0.02)
    c: float = 1.0
    eps: float = 0.05
    continuous: bool = True

    @property
    def active(self) -> bool:
        """True when enabled and any coefficient or the damping is non-zero."""
        return self.enabled and (any(self.creep) or any(self.relax) or self.c != 0.0)

    def validate(self, name: str = "virtual") -> None:
        """Raise ParameterError for out-of-range values."""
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


def default_families() -> dict[str, FamilyParams]:
    """Our default families (the article gives no values): k in force/length, c in force*time/length."""
    return {
        "structural": FamilyParams(k=10.0, c=0.5),
        "shear": FamilyParams(k=5.0, c=0.25),
        "bending": FamilyParams(k=2.0, c=0.1),
        "reinforcing": FamilyParams(k=2.0, c=0.1),
    }


@dataclass
class PhysicsParams:
    """All parameters of one mass-spring model.

    families: family name -> FamilyParams (missing names are not built).
    virtual: VirtualParams.
    mass: per-particle mass (mass units), a float or an array of shape (P, Q) / (N,).
    fixed: ``"corners"`` | ``"border"`` | ``"none"`` | list of flat particle
        indices (row-major ``i * Q + j``). Fixed particles follow the rest lattice.
    global_damping: mass-proportional damping rate gamma (1/time): force ``-gamma m v``.
    gravity: (3,) acceleration (length/time^2), force ``m g``.
    skip_fixed_springs: do not build springs whose two ends are both fixed
        (they cannot act on a free particle).
    """

    families: dict[str, FamilyParams] = field(default_factory=default_families)
    virtual: VirtualParams = field(default_factory=VirtualParams)
    mass: float | np.ndarray = 1.0
    fixed: str | list[int] = "corners"
    global_damping: float = 0.0
    gravity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    skip_fixed_springs: bool = True

    def validate(self) -> None:
        """Check every field; raise ParameterError naming the first bad one."""
        for name, fam in self.families.items():
            if name not in FAMILY_NAMES:
                raise ParameterError(
                    f"families: unknown spring family {name!r}; expected one of {list(FAMILY_NAMES)}"
                )
            if not isinstance(fam, FamilyParams):
                raise ParameterError(f"families.{name}: expected FamilyParams, got {type(fam).__name__}")
            fam.validate(f"families.{name}")
        self.virtual.validate()
        m = np.asarray(self.mass, dtype=np.float64)
        if not np.all(np.isfinite(m)) or np.any(m <= 0):
            raise ParameterError(f"mass: expected finite masses > 0, got {self.mass!r}")
        if isinstance(self.fixed, str):
            if self.fixed not in ("corners", "border", "none"):
                raise ParameterError(
                    f"fixed: expected 'corners', 'border', 'none' or a list of indices, got {self.fixed!r}"
                )
        _finite(self.global_damping, "global_damping")
        if len(self.gravity) != 3:
            raise ParameterError(f"gravity: expected 3 numbers, got {self.gravity!r}")
        for g in self.gravity:
            _finite(g, "gravity", minimum=None)

    # ------------------------------------------------------------------ dict / TOML
    @classmethod
    def from_dict(cls, table: Mapping[str, Any], where: str = "physics") -> PhysicsParams:
        """Build from a plain dict (a TOML table). Unknown keys raise ParameterError.

        Missing families take our defaults; ``{"families": {"shear": {"enabled": false}}}``
        switches one off. ``families.<name>.k_field`` may be a nested list (P x Q).
        """
        table = dict(table)
        known = {f.name for f in fields(cls)}
        for key in table:
            if key not in known:
                raise ParameterError(f"{where}.{key}: unknown physics parameter; expected one of {sorted(known)}")
        fams = default_families()
        fam_table = table.pop("families", {}) or {}
        fam_fields = {f.name for f in fields(FamilyParams)}
        for name, ft in fam_table.items():
            if name not in FAMILY_NAMES:
                raise ParameterError(
                    f"{where}.families.{name}: unknown spring family; expected one of {list(FAMILY_NAMES)}"
                )
            ft = dict(ft)
            for key in ft:
                if key not in fam_fields:
                    raise ParameterError(
                        f"{where}.families.{name}.{key}: unknown family parameter; expected one of {sorted(fam_fields)}"
                    )
            for key in ("k_field", "c_field"):
                if ft.get(key) is not None:
                    ft[key] = np.asarray(ft[key], dtype=np.float64)
            if "direction_scale" in ft:
                ft["direction_scale"] = tuple(ft["direction_scale"])
            base = fams[name]
            fams[name] = FamilyParams(**{**base.__dict__, **ft})
        vt = dict(table.pop("virtual", {}) or {})
        v_fields = {f.name for f in fields(VirtualParams)}
        for key in vt:
            if key not in v_fields:
                raise ParameterError(
                    f"{where}.virtual.{key}: unknown virtual-spring parameter; expected one of {sorted(v_fields)}"
                )
        for key in ("creep", "relax"):
            if key in vt:
                vt[key] = tuple(float(x) for x in vt[key])
        virtual = VirtualParams(**vt)
        if "gravity" in table:
            table["gravity"] = tuple(table["gravity"])
        if "mass" in table and not np.isscalar(table["mass"]):
            table["mass"] = np.asarray(table["mass"], dtype=np.float64)
        params = cls(families=fams, virtual=virtual, **table)
        params.validate()
        return params


def experiment_config(path, options: Mapping[str, Any] | None = None) -> dict:
    """Read an experiment scene file (plain TOML) and apply run options.

    path: the ``tissue/scenes/experiments/eN.toml`` file. ``options`` override
    keys of its ``[run]`` table by name (``run(dt=0.01)``); an unknown name
    raises ParameterError listing the accepted ones. Returns the whole table.
    """
    import tomllib
    from pathlib import Path

    p = Path(path)
    try:
        cfg = tomllib.loads(p.read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ParameterError(f"{p}: cannot read the experiment scene: {exc}") from exc
    run = cfg.setdefault("run", {})
    for key, value in (options or {}).items():
        if key not in run:
            raise ParameterError(
                f"{p.name}: unknown option {key!r}; expected one of {sorted(run)} (the [run] table)"
            )
        run[key] = value
    return cfg
