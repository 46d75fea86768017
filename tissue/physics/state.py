"""What changes every step (State) and what comes from outside (Control).

State
    x (N, 3) float64 positions (length), v (N, 3) float64 velocities
    (length/time), extending (N,) bool: the virtual springs' direction flags
    (True = extending, creep law; False = shortening, relaxation law),
    relax_scale (N,) float64: the factor on the relaxation law set at the
    last extend -> shorten switch (1 when not used), t the time (float).
    Integrators read one State and write another (two buffers, swapped by the
    caller).

Control
    forces (N, 3) float64 constant external forces (force units) or None, and an
    optional DragForce (the viewer's pull).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tissue.errors import ParameterError
from tissue.spec import InteractionSpec

#: the one set of drag defaults: the scene's ``[interaction]`` table (force/length, force
#: time/length, force)
DRAG_STIFFNESS, DRAG_DAMPING, DRAG_MAX_FORCE = (
    InteractionSpec.model_fields[key].default for key in ("drag_stiffness", "drag_damping", "max_force"))

__all__ = ["Control", "DragForce", "State", "grab_weights"]


@dataclass
class State:
    """Positions, velocities and virtual-spring direction flags of N particles.

    x: (N, 3) float64 positions; v: (N, 3) float64 velocities;
    extending: (N,) bool (True = the virtual spring extends -> creep law);
    relax_scale: (N,) float64 factor on the relaxation law (see
    VirtualParams.continuous), ones by default; t: time (float).
    """

    x: np.ndarray
    v: np.ndarray
    extending: np.ndarray
    relax_scale: np.ndarray | None = None
    t: float = 0.0

    def __post_init__(self) -> None:
        if self.relax_scale is None:
            self.relax_scale = np.ones(len(self.x))

    @classmethod
    def at_rest(cls, positions: np.ndarray) -> State:
        """State with ``x = positions`` (N, 3), zero velocity, all flags extending."""
        x = np.array(positions, dtype=np.float64).reshape(-1, 3)
        return cls(x=x, v=np.zeros_like(x), extending=np.ones(len(x), dtype=bool))

    @property
    def n(self) -> int:
        """Number of particles."""
        return len(self.x)

    def copy(self) -> State:
        """Deep copy (new arrays)."""
        return State(self.x.copy(), self.v.copy(), self.extending.copy(), self.relax_scale.copy(), self.t)

    def copy_from(self, other: State) -> State:
        """Copy ``other``'s values into this state's arrays (no allocation); returns self."""
        np.copyto(self.x, other.x)
        np.copyto(self.v, other.v)
        np.copyto(self.extending, other.extending)
        np.copyto(self.relax_scale, other.relax_scale)
        self.t = other.t
        return self

    def is_finite(self) -> bool:
        """True when every position and velocity is finite."""
        return bool(np.isfinite(self.x).all() and np.isfinite(self.v).all())


def grab_weights(positions: np.ndarray, point: np.ndarray, radius: float,
                 free: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Particles grabbed at ``point`` (3,): (indices (K,) int64, weights (K,) float64 summing to 1).

    positions (N, 3) float64. Weight ``(1 - (d / radius)^2)^2`` for particles within
    ``radius`` (length) of the point, the nearest grabbable particle weight 1 whatever
    the radius; ``free`` (N,) bool mask of grabbable particles."""
    x = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    p = np.asarray(point, dtype=np.float64).reshape(3)
    d = np.linalg.norm(x - p, axis=1)
    if free is not None:
        d = np.where(np.asarray(free, dtype=bool), d, np.inf)
    if not np.isfinite(d).any():
        raise ParameterError("drag: no grabbable particle (all are fixed)")
    w = np.zeros(len(x))
    if radius > 0:
        inside = d < radius
        w[inside] = (1.0 - (d[inside] / radius) ** 2) ** 2
    w[int(np.argmin(d))] = 1.0
    idx = np.nonzero(w > 0)[0]
    return idx, w[idx] / w[idx].sum()


@dataclass
class DragForce:
    """Pull a weighted patch of particles towards a target point (the viewer's drag).

    Particle ``indices[q]`` (K,) int64 with weight ``weights[q]`` (K,) float64
    (normalised to sum 1) and grab offset ``offsets[q]`` (K, 3) gets

        f_q = w_q * clamp(stiffness (target + offset_q - x_q) - damping v_q, max_force)

    where clamp scales a vector down to length ``max_force`` if longer: the whole
    drag then acts like one spring of stiffness ``stiffness`` (force/length) and
    damping ``damping`` (force*time/length) on the patch, and its total force is
    at most ``max_force``.
    """

    indices: np.ndarray
    weights: np.ndarray
    target: np.ndarray
    offsets: np.ndarray | None = None
    stiffness: float = DRAG_STIFFNESS
    damping: float = DRAG_DAMPING
    max_force: float = DRAG_MAX_FORCE

    def __post_init__(self) -> None:
        self.indices = np.asarray(self.indices, dtype=np.int64).reshape(-1)
        w = np.asarray(self.weights, dtype=np.float64).reshape(-1)
        if len(w) != len(self.indices) or len(w) == 0:
            raise ParameterError(
                f"drag.weights: expected {len(self.indices)} weights (one per index, at least one), got {len(w)}"
            )
        if np.any(w < 0) or not np.isfinite(w).all() or w.sum() <= 0:
            raise ParameterError(f"drag.weights: expected finite non-negative weights with a positive sum, got {w}")
        self.weights = w / w.sum()
        self.target = np.asarray(self.target, dtype=np.float64).reshape(3)
        if self.offsets is None:
            self.offsets = np.zeros((len(self.indices), 3))
        else:
            self.offsets = np.asarray(self.offsets, dtype=np.float64).reshape(len(self.indices), 3)
        for name in ("stiffness", "damping", "max_force"):
            val = float(getattr(self, name))
            if not np.isfinite(val) or val < 0:
                raise ParameterError(f"drag.{name}: expected a finite value >= 0, got {val!r}")

    @classmethod
    def grab(
        cls,
        positions: np.ndarray,
        point: np.ndarray,
        radius: float,
        target: np.ndarray | None = None,
        stiffness: float = DRAG_STIFFNESS,
        damping: float = DRAG_DAMPING,
        max_force: float = DRAG_MAX_FORCE,
        free: np.ndarray | None = None,
    ) -> DragForce:
        """Grab the particles near ``point`` (3,): the nearest one plus a smooth falloff.

        positions: (N, 3) float64 current positions. radius (length): particles
        within it get weight ``(1 - (d/radius)^2)^2``; the nearest particle always
        gets weight 1. free: optional (N,) bool mask of grabbable particles.
        The offsets keep the patch's shape (each particle is pulled towards
        ``target + (x_q - point)``). ``target`` defaults to ``point``.
        """
        x = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
        p = np.asarray(point, dtype=np.float64).reshape(3)
        idx, w = grab_weights(x, p, radius, free)
        return cls(
            indices=idx,
            weights=w,
            target=p if target is None else target,
            offsets=x[idx] - p,
            stiffness=stiffness,
            damping=damping,
            max_force=max_force,
        )


@dataclass
class Control:
    """External inputs: constant forces (N, 3) float64 or None, an optional drag, and any
    number of further simultaneous drags (one per browser client), all summed."""

    forces: np.ndarray | None = None
    drag: DragForce | None = None
    drags: tuple[DragForce, ...] = ()

    def all_drags(self) -> tuple[DragForce, ...]:
        """``drag`` (if set) followed by ``drags``: every drag acting this step."""
        extra = tuple(d for d in self.drags if d is not None)
        return extra if self.drag is None else (self.drag,) + extra

    @classmethod
    def point_force(cls, n: int, index: int, force) -> Control:
        """Control with one constant force (3,) on particle ``index`` of ``n``."""
        if not 0 <= index < n:
            raise ParameterError(f"force: particle index {index} out of range 0..{n - 1}")
        f = np.zeros((n, 3))
        f[index] = np.asarray(force, dtype=np.float64).reshape(3)
        return cls(forces=f)
