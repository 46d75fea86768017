"""What changes every step (State) and what comes from outside (Kinematics, Control).

State
    x (N, 3) float64 positions (length), v (N, 3) float64 velocities
    (length/time), extending (N,) bool: the virtual springs' direction flags
    (True = extending, creep law; False = shortening, relaxation law),
    relax_scale (N,) float64: the factor on the relaxation law set at the
    last extend -> shorten switch (1 when not used), t the time (float).
    Integrators read one State and write another (two buffers, swapped by the
    caller).

Kinematics
    the prescribed motion (the heartbeat): rest (N, 3) float64 rest positions (the
    virtual springs' anchors and the fixed particles' positions, length) and velocity
    (N, 3) float64 their velocities (length/time). An input of every step, like the
    loads: moving it changes no packed model data.

Control
    forces (N, 3) float64 constant external forces (force units) or None, DragForces
    (the viewers' pulls), and optionally the Kinematics of this step (None: the model's
    own, :attr:`tissue.physics.model.Model.kinematics`).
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

__all__ = ["Control", "DragForce", "Kinematics", "State", "grab_weights", "kinematics_of"]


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


@dataclass(frozen=True)
class Kinematics:
    """The prescribed motion of one step: where the rest lattice is and how fast it moves.

    rest: (N, 3) float64, C-ordered: the rest positions (length), i.e. the virtual springs'
    anchors and the positions the fixed particles are held at. velocity: (N, 3) float64,
    C-ordered: their velocities (length/time), used by the virtual springs' damping
    ``c (v_i - velocity_i)``, the direction test ``(v_i - velocity_i).(x_i - rest_i)`` and the
    fixed particles (``v = velocity``). Frozen: a new frame is a new Kinematics
    (:meth:`moved`); the arrays are read at every step, never copied into a kernel.
    Raises ParameterError naming the field for a wrong shape or a non-finite value.
    """

    rest: np.ndarray
    velocity: np.ndarray

    def __post_init__(self) -> None:
        rest = _checked_points(self.rest, "kinematics.rest")
        vel = _checked_points(self.velocity, "kinematics.velocity")
        if vel.shape != rest.shape:
            raise ParameterError(f"kinematics.velocity: expected shape {rest.shape} (as rest), got {vel.shape}")
        object.__setattr__(self, "rest", rest)
        object.__setattr__(self, "velocity", vel)

    @classmethod
    def at_rest(cls, positions: np.ndarray) -> Kinematics:
        """The rest lattice at ``positions`` (N, 3) float64 (copied), not moving."""
        rest = np.array(positions, dtype=np.float64).reshape(-1, 3)
        return cls(rest, np.zeros_like(rest))

    def moved(self, positions: np.ndarray, dt: float | None = None) -> Kinematics:
        """The rest lattice moved to ``positions`` (N, 3) float64 (copied): with ``dt`` (time
        since this one, > 0) the velocity ``(positions - rest) / dt``, without it zero (the
        anchors momentarily at rest)."""
        new = np.array(positions, dtype=np.float64).reshape(self.rest.shape)
        vel = (new - self.rest) / dt if dt is not None and dt > 0 else np.zeros_like(new)
        return Kinematics(new, vel)

    @classmethod
    def _unchecked(cls, rest: np.ndarray, velocity: np.ndarray) -> Kinematics:
        """A Kinematics of arrays the caller has checked (C-ordered (N, 3) float64, finite):
        the model's per-frame move, whose lattice ``set_rest`` has already checked."""
        kin = object.__new__(cls)
        object.__setattr__(kin, "rest", rest)
        object.__setattr__(kin, "velocity", velocity)
        return kin

    @property
    def n(self) -> int:
        """Number of particles."""
        return len(self.rest)


def _checked_points(arr, what: str) -> np.ndarray:
    """``arr`` as a C-ordered (N, 3) float64 array (no copy when it already is one)."""
    a = np.ascontiguousarray(arr, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ParameterError(f"{what}: expected an array of shape (N, 3), got shape {a.shape}")
    if not np.isfinite(a).all():
        raise ParameterError(f"{what}: non-finite value at particle {int(np.nonzero(~np.isfinite(a).all(1))[0][0])}")
    return a


def kinematics_of(model, control) -> Kinematics:
    """The Kinematics a step of ``model`` under ``control`` (a Control or None) uses:
    ``control.kinematics`` when set, else ``model.kinematics``. Raises ParameterError when
    the control's has another particle count than the model."""
    kin = None if control is None else control.kinematics
    if kin is None:
        return model.kinematics
    if kin.n != model.n:
        raise ParameterError(f"control.kinematics: expected {model.n} particles, got {kin.n}")
    return kin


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
    """External inputs: constant forces (N, 3) float64 or None, an optional drag, any
    number of further simultaneous drags (one per browser client), all summed, and the
    step's prescribed motion ``kinematics`` (None: the model's own, see :func:`kinematics_of`)."""

    forces: np.ndarray | None = None
    drag: DragForce | None = None
    drags: tuple[DragForce, ...] = ()
    kinematics: Kinematics | None = None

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
