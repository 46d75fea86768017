"""The static description of a mass-spring model (topology, rest data, parameters).

Particles sit on a P x Q lattice, flat index ``i * Q + j`` (row-major, ``i``
along u). All spring families are concatenated into ONE flat spring set
(:class:`SpringSet`: pairs (S, 2) int64, rest (S,), k (S,), c (S,), h (S,),
law_code (S,) int64) so that a compiled kernel can consume it directly; each
family is a contiguous slice with one stiffness law.

A family that is disabled or has zero stiffness is not built at all, nor are
springs whose two ends are both fixed (``skip_fixed_springs``).

During playback the rest lattice follows the current data frame:
:meth:`Model.set_rest` recomputes the rest lengths and moves the model's
:class:`~tissue.physics.state.Kinematics` (the virtual-spring anchors and the fixed
particles' prescribed positions, with their velocities) to the new lattice. The
kinematics is an input of every step, not model data: a compiled kernel packs the
model's arrays once and never the kinematics.

Every edit of the model's data goes through a method that records what it changed
(:class:`ModelChange`: coefficients, rest lengths, particles, virtual springs,
topology; :meth:`Model.notify_changed` for code that writes the arrays itself), so a
kernel repacks only that part (``Model.revision``, :meth:`Model.changes_since`).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntFlag

import numpy as np
import scipy.sparse as sp

from tissue.errors import ParameterError
from tissue.jit import JIT, JIT_HELD, NUMBA_AVAILABLE, clone_function, njit
from tissue.names import FAMILY_NAMES
from tissue.physics.laws import StiffnessLaw, get_law
from tissue.physics.params import FAMILY_OFFSETS, PhysicsParams, default_params
from tissue.physics.state import Kinematics, State

__all__ = [
    "Model",
    "ModelChange",
    "SpringSet",
    "build_model",
    "build_model_from_data",
    "family_pairs",
    "fixed_mask",
    "sample_rest_lattice",
]


@njit(**JIT_HELD)
def _rest_lengths(rest, pairs, out):
    """out[s] = |rest[b] - rest[a]| for spring s = (a, b): rest (N, 3) float64, pairs (S, 2)
    int, out (S,) float64 written in place (lengths in data units)."""
    for s in range(pairs.shape[0]):
        a, b = pairs[s, 0], pairs[s, 1]
        x = rest[b, 0] - rest[a, 0]
        y = rest[b, 1] - rest[a, 1]
        z = rest[b, 2] - rest[a, 2]
        out[s] = np.sqrt(x * x + y * y + z * z)


# the same loop letting the GIL go, for spring sets whose pass is long enough that the
# other threads should run meanwhile (~5 ms at 256 x 256, measured; ~12 us at 16 x 16)
_rest_lengths_released = njit(**JIT)(clone_function(getattr(_rest_lengths, "py_func", _rest_lengths),
                                                    "_rest_lengths_released"))
#: spring count from which the rest lengths are computed without the GIL (~40 x 40 lattice)
RELEASE_GIL_SPRINGS = 20_000


class ModelChange(IntFlag):
    """What an edit of a Model changed (the parts a compiled kernel repacks).

    COEFFICIENTS: the values of the springs' k, c, h (the same springs; arrays written in
    place); REST_LENGTHS: the springs' rest lengths (in place); PARTICLES: the values of
    mass, inverse mass (arrays in place or new ones), gravity, global damping; VIRTUAL: the
    virtual springs' values (``virtual``, ``creep``, ``relax``); TOPOLOGY: anything else (the
    spring set, its pairs, families or laws, the fixed set: new arrays). A kernel refreshes
    the first four in place and rebuilds its pack for TOPOLOGY. Moving the kinematics (the
    rest lattice) is not a model change.
    """

    NONE = 0
    COEFFICIENTS = 1
    REST_LENGTHS = 2
    PARTICLES = 4
    VIRTUAL = 8
    TOPOLOGY = 16
    ALL = 31


#: the single-bit members of ModelChange, in bit order
_CHANGE_BITS = (ModelChange.COEFFICIENTS, ModelChange.REST_LENGTHS, ModelChange.PARTICLES,
                ModelChange.VIRTUAL, ModelChange.TOPOLOGY)  # fmt: skip


@dataclass
class SpringSet:
    """All springs of a model as flat arrays (the compiled-backend seam).

    pairs: (S, 2) int64 particle indices (a, b); rest: (S,) float64 rest lengths
    (length); k: (S,) float64 small-strain stiffness (force/length); c: (S,)
    float64 damping (force*time/length); h: (S,) float64 law parameter;
    law_code: (S,) int64 (0 linear, 1 dynamic, 2 exponential, -1 custom);
    family: (S,) int64 index into FAMILY_NAMES.
    segments: tuple of (family name, law, start, stop): contiguous slices that
    share one law (one per built family). Written through the Model's methods, which
    record the change (:class:`ModelChange`); code writing these arrays directly calls
    :meth:`Model.notify_changed`.
    """

    pairs: np.ndarray
    rest: np.ndarray
    k: np.ndarray
    c: np.ndarray
    h: np.ndarray
    law_code: np.ndarray
    family: np.ndarray
    segments: tuple[tuple[str, StiffnessLaw, int, int], ...]

    @property
    def count(self) -> int:
        """Number of springs S."""
        return len(self.pairs)


def family_pairs(shape: tuple[int, int], family: str) -> tuple[np.ndarray, np.ndarray]:
    """Spring pairs of one family on a P x Q lattice.

    Returns ``(pairs (S, 2) int64, offsets (S, 2) int64)`` with flat indices
    ``i * Q + j`` and each spring's lattice offset (di, dj), in the order of
    FAMILY_OFFSETS then row-major.
    """
    P, Q = shape
    out, offs = [], []
    for di, dj in FAMILY_OFFSETS[family]:
        i0, i1 = max(0, -di), min(P, P - di)
        j0, j1 = max(0, -dj), min(Q, Q - dj)
        if i1 <= i0 or j1 <= j0:
            continue
        ii, jj = np.meshgrid(np.arange(i0, i1), np.arange(j0, j1), indexing="ij")
        a = (ii * Q + jj).ravel()
        b = ((ii + di) * Q + (jj + dj)).ravel()
        out.append(np.stack([a, b], axis=1))
        offs.append(np.tile([di, dj], (len(a), 1)))
    if not out:
        return np.zeros((0, 2), np.int64), np.zeros((0, 2), np.int64)
    return np.concatenate(out).astype(np.int64), np.concatenate(offs).astype(np.int64)


def fixed_mask(shape: tuple[int, int], fixed) -> np.ndarray:
    """(N,) bool mask of fixed particles for ``"corners"``, ``"border"``, ``"none"`` or indices."""
    P, Q = shape
    n = P * Q
    mask = np.zeros(n, dtype=bool)
    if isinstance(fixed, str):
        grid = mask.reshape(P, Q)
        if fixed == "corners":
            grid[0, 0] = grid[0, -1] = grid[-1, 0] = grid[-1, -1] = True
        elif fixed == "border":
            grid[0, :] = grid[-1, :] = True
            grid[:, 0] = grid[:, -1] = True
        elif fixed != "none":
            raise ParameterError(
                f"fixed: expected 'corners', 'border', 'none' or a list of indices, got {fixed!r}"
            )
        return mask
    idx = np.asarray(list(fixed), dtype=np.int64).reshape(-1)
    bad = idx[(idx < 0) | (idx >= n)]
    if len(bad):
        raise ParameterError(
            f"fixed: particle index {int(bad[0])} out of range 0..{n - 1} for a {P} x {Q} lattice"
        )
    mask[idx] = True
    return mask


def _check_lattice(lattice, shape=None, what="rest lattice") -> np.ndarray:
    arr = np.asarray(lattice, dtype=np.float64)
    if arr.ndim != 3 or arr.shape[2] != 3 or arr.shape[0] < 1 or arr.shape[1] < 1:
        raise ParameterError(f"{what}: expected an array of shape (P, Q, 3), got shape {arr.shape}")
    if shape is not None and arr.shape[:2] != tuple(shape):
        raise ParameterError(f"{what}: expected shape {tuple(shape) + (3,)}, got {arr.shape}")
    if not np.isfinite(arr).all():
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise ParameterError(f"{what}: non-finite value at lattice index {tuple(int(b) for b in bad[:2])}")
    return arr


class Model:
    """A built mass-spring model. Construct with :func:`build_model`.

    Attributes (N = P * Q particles, S springs):
        shape: (P, Q); n: N
        kinematics: the model's own Kinematics (the default prescribed motion of a step
            whose Control carries none): moved by :meth:`set_rest`
        rest: (N, 3) float64 rest positions (= virtual-spring anchors, and the
            prescribed positions of fixed particles): ``kinematics.rest``, read-only
        anchor_velocity: (N, 3) float64 velocity of the rest lattice (playback):
            ``kinematics.velocity``, read-only
        mass: (N,) float64; inv_mass: (N,) float64 (0 for fixed particles)
        fixed: (N,) bool; free: (N,) bool; free_index: (N_free,) int64
        springs: SpringSet; families: dict name -> slice into springs
        virtual: VirtualParams or None (not built); creep, relax: (3,) float64
        global_damping: float (1/time); gravity: (3,) float64
        incidence: (N, S) CSR with +1 at (a, s), -1 at (b, s): F = incidence @ f_vec
        params: the PhysicsParams it was built from
        revision: int, bumped by every recorded change (:meth:`notify_changed`)
    """

    def __init__(self, rest_lattice: np.ndarray, params: PhysicsParams):
        params.check()
        lattice = _check_lattice(rest_lattice)
        P, Q = lattice.shape[:2]
        self.params = params
        self.shape = (P, Q)
        self.n = P * Q
        self.revision = 0
        self._changed_at = [0] * len(_CHANGE_BITS)  # revision of each ModelChange bit's last change
        rest = lattice.reshape(-1, 3).copy()
        self.kinematics = Kinematics._unchecked(rest, np.zeros_like(rest))
        m = np.asarray(params.mass, dtype=np.float64)
        if m.ndim == 0:
            self.mass = np.full(self.n, float(m))
        elif m.size == self.n:
            self.mass = m.reshape(-1).copy()
        else:
            raise ParameterError(f"mass: expected a number or {P} x {Q} values, got shape {m.shape}")
        self.fixed = fixed_mask(self.shape, params.fixed)
        self.free = ~self.fixed
        self.free_index = np.nonzero(self.free)[0]
        self.inv_mass = np.where(self.fixed, 0.0, 1.0 / self.mass)
        self.global_damping = float(params.global_damping)
        self.gravity = np.asarray(params.gravity, dtype=np.float64).reshape(3)
        self._build_springs(params)
        self.set_virtual(params.virtual)
        self.data_operator = None
        self.data_shape: tuple[int, int] | None = None

    # ------------------------------------------------------------------ build
    def _build_springs(self, params: PhysicsParams) -> None:
        P, Q = self.shape
        parts = {key: [] for key in ("pairs", "k", "c", "h", "code", "fam")}
        segments = []
        families = {}
        start = 0
        for fi, name in enumerate(FAMILY_NAMES):
            fam = params.families.get(name)
            if fam is None or not fam.active:
                continue
            law = get_law(fam.law, f"families.{name}.law")
            pairs, offs = family_pairs(self.shape, name)
            if params.skip_fixed_springs and len(pairs):
                keep = ~(self.fixed[pairs[:, 0]] & self.fixed[pairs[:, 1]])
                pairs, offs = pairs[keep], offs[keep]
            if len(pairs) == 0:
                continue
            su, sv = fam.direction_scale
            adi, adj = np.abs(offs[:, 0]), np.abs(offs[:, 1])
            k = fam.k * (adi * su + adj * sv) / (adi + adj)
            c = np.full(len(pairs), float(fam.c))
            for fld, arr in (("k_field", k), ("c_field", c)):
                fv = getattr(fam, fld)
                if fv is not None:
                    fv = np.asarray(fv, dtype=np.float64)
                    if fv.size != self.n:
                        raise ParameterError(
                            f"families.{name}.{fld}: expected {P} x {Q} values, got shape {fv.shape}"
                        )
                    fv = fv.reshape(-1)
                    arr *= 0.5 * (fv[pairs[:, 0]] + fv[pairs[:, 1]])
            s = len(pairs)
            parts["pairs"].append(pairs)
            parts["k"].append(k)
            parts["c"].append(c)
            parts["h"].append(np.full(s, float(fam.h)))
            parts["code"].append(np.full(s, law.code, dtype=np.int64))
            parts["fam"].append(np.full(s, fi, dtype=np.int64))
            segments.append((name, law, start, start + s))
            families[name] = slice(start, start + s)
            start += s
        if segments:
            cat = {key: np.concatenate(val) for key, val in parts.items()}
        else:
            cat = {
                "pairs": np.zeros((0, 2), np.int64),
                "k": np.zeros(0),
                "c": np.zeros(0),
                "h": np.zeros(0),
                "code": np.zeros(0, np.int64),
                "fam": np.zeros(0, np.int64),
            }
        pairs = cat["pairs"].astype(np.int64)
        self.springs = SpringSet(
            pairs=pairs,
            rest=np.zeros(len(pairs)),
            k=cat["k"].astype(np.float64),
            c=cat["c"].astype(np.float64),
            h=cat["h"].astype(np.float64),
            law_code=cat["code"],
            family=cat["fam"],
            segments=tuple(segments),
        )
        self.families = families
        self._update_rest_lengths()
        S = len(pairs)
        rows = np.concatenate([pairs[:, 0], pairs[:, 1]])
        cols = np.concatenate([np.arange(S), np.arange(S)])
        vals = np.concatenate([np.ones(S), -np.ones(S)])
        self.incidence = sp.csr_matrix((vals, (rows, cols)), shape=(self.n, S))

    def _update_rest_lengths(self) -> None:
        """Spring rest lengths ``|rest_b - rest_a|`` (length) from the kinematics' rest
        positions, written in place into ``springs.rest`` (S,) float64."""
        p = self.springs.pairs
        rest = self.kinematics.rest
        if NUMBA_AVAILABLE:  # ~20x faster: every frame of a beating scene comes here
            fn = _rest_lengths if len(p) < RELEASE_GIL_SPRINGS else _rest_lengths_released
            fn(rest, p, self.springs.rest)
            return
        d = rest[p[:, 1]] - rest[p[:, 0]]
        self.springs.rest[:] = np.sqrt(np.einsum("ij,ij->i", d, d))

    # ------------------------------------------------------------------ change records
    @property
    def rest(self) -> np.ndarray:
        """(N, 3) float64 rest positions: ``kinematics.rest``."""
        return self.kinematics.rest

    @property
    def anchor_velocity(self) -> np.ndarray:
        """(N, 3) float64 velocities of the rest positions: ``kinematics.velocity``."""
        return self.kinematics.velocity

    def notify_changed(self, flags: ModelChange) -> None:
        """Record that the ``flags`` parts of the model changed. The editing methods call
        it; code that writes the arrays itself (e.g. ``springs.k[:] = ...``) must call it
        too, or a compiled kernel keeps stepping its old pack of those arrays."""
        flags = ModelChange(flags)
        if not flags:
            return
        self.revision += 1
        for i, bit in enumerate(_CHANGE_BITS):
            if flags & bit:
                self._changed_at[i] = self.revision

    def changes_since(self, revision: int) -> ModelChange:
        """What changed after ``revision`` (a value of :attr:`revision` seen earlier)."""
        out = ModelChange.NONE
        for i, bit in enumerate(_CHANGE_BITS):
            if self._changed_at[i] > revision:
                out |= bit
        return out

    # ------------------------------------------------------------------ playback
    def set_rest(self, rest_lattice: np.ndarray, dt: float | None = None) -> None:
        """Make ``rest_lattice`` (P, Q, 3) float64 the rest state (a new data frame).

        The model's kinematics moves to it (the virtual-spring anchors and the fixed
        particles' prescribed positions; new arrays, read by every step, packed by no
        kernel) and the rest lengths are recomputed from it (recorded as
        ``ModelChange.REST_LENGTHS``). With ``dt`` (time since the previous frame) the
        anchor velocity ``(new - old) / dt`` is stored (used by the virtual-spring damping
        and the fixed particles); without it the anchors are taken as momentarily at rest.
        Apply to a state with :meth:`apply_fixed`.
        """
        lattice = _check_lattice(rest_lattice, self.shape)
        new = lattice.reshape(-1, 3)
        old = self.kinematics.rest
        vel = (new - old) / dt if dt is not None and dt > 0 else np.zeros_like(new)
        self.kinematics = Kinematics._unchecked(new.copy(), vel)
        self._update_rest_lengths()
        self.notify_changed(ModelChange.REST_LENGTHS)

    def set_data(self, data_lattice: np.ndarray, dt: float | None = None) -> None:
        """Set the rest lattice from a data frame (m, n, 3) through the model's data operator.

        Only for models made by :func:`build_model_from_data`; one matrix product.
        """
        if self.data_shape is None:
            self.set_rest(data_lattice, dt)
            return
        data = _check_lattice(data_lattice, self.data_shape, "data frame")
        self.set_rest(sample_rest_lattice(data, self.shape, self.data_operator), dt)

    def apply_fixed(self, state: State, kinematics: Kinematics | None = None) -> State:
        """Put the fixed particles of ``state`` at their prescribed positions / velocities:
        those of ``kinematics`` (None: the model's own)."""
        kin = self.kinematics if kinematics is None else kinematics
        f = self.fixed
        state.x[f] = kin.rest[f]
        state.v[f] = kin.velocity[f]
        return state

    # ------------------------------------------------------------------ helpers
    def initial_state(self) -> State:
        """State at the rest positions, zero velocity, virtual springs flagged extending."""
        return State.at_rest(self.rest)

    def lattice(self, x: np.ndarray) -> np.ndarray:
        """View of flat positions (N, 3) as the lattice (P, Q, 3)."""
        return np.asarray(x).reshape(self.shape + (3,))

    def set_family_values(self, name: str, k=None, c=None, h=None) -> None:
        """Per-spring stiffness k (force/length), damping c (force*time/length) and law
        parameter h of a built family, in place: scalars or (S_family,) float64 arrays;
        None leaves one as it is. Recorded as ``ModelChange.COEFFICIENTS``."""
        if name not in self.families:
            raise ParameterError(f"family {name!r} is not built in this model; built: {list(self.families)}")
        sl = self.families[name]
        for arr, val in ((self.springs.k, k), (self.springs.c, c), (self.springs.h, h)):
            if val is not None:
                arr[sl] = val
        self.notify_changed(ModelChange.COEFFICIENTS)

    def set_particle_values(self, mass=None, global_damping=None) -> None:
        """Masses (scalar or (N,) / (P, Q), mass units, > 0) and the global damping rate
        (1/time) in place; the inverse masses follow (0 for fixed particles)."""
        if mass is not None:
            m = np.broadcast_to(np.asarray(mass, dtype=np.float64).reshape(-1) if np.ndim(mass)
                                else np.float64(mass), (self.n,))
            self.mass[:] = m
            self.inv_mass[:] = np.where(self.fixed, 0.0, 1.0 / self.mass)
        if global_damping is not None:
            self.global_damping = float(global_damping)
        self.notify_changed(ModelChange.PARTICLES)

    def set_virtual(self, vp) -> None:
        """New virtual-spring values (a VirtualParams) in place: built exactly as at
        construction (None when inactive or nothing is free)."""
        self.virtual = vp if vp.active and self.free.any() else None
        self.creep = np.asarray(vp.creep, dtype=np.float64)
        self.relax = np.asarray(vp.relax, dtype=np.float64)
        self.notify_changed(ModelChange.VIRTUAL)

    def __repr__(self) -> str:
        fams = ", ".join(f"{k}:{v.stop - v.start}" for k, v in self.families.items())
        return (
            f"Model(shape={self.shape}, fixed={int(self.fixed.sum())}, springs=[{fams}], "
            f"virtual={'on' if self.virtual is not None else 'off'})"
        )


def build_model(rest_lattice: np.ndarray, params: PhysicsParams | None = None) -> Model:
    """Build a Model from a rest lattice (P, Q, 3) float64 and PhysicsParams (None: the scene
    schema's defaults, :func:`tissue.physics.params.default_params`)."""
    return Model(rest_lattice, params if params is not None else default_params())


def sample_rest_lattice(data_lattice: np.ndarray, shape: tuple[int, int], operator=None) -> np.ndarray:
    """The physics lattice (P, Q, 3) sampled on the interpolating surface through the data.

    data_lattice: (m, n, 3) float64 measured points. ``shape == (m, n)`` gives
    the data itself (identity); otherwise ``X0 = W_phys @ D`` with the geometry's
    re-parameterisation operator ``surface_operator(m, n, P, Q)`` (uniform (u, v)
    grid, row-major, so the lattice's corners are the data's corners).
    """
    data = np.asarray(data_lattice, dtype=np.float64)
    m, n = data.shape[:2]
    P, Q = shape
    if (P, Q) == (m, n):
        return data.copy()
    if P < 1 or Q < 1:
        raise ParameterError(f"physics lattice: expected a shape of at least 1 x 1, got {shape}")
    if operator is None:
        from tissue.geometry.operators import surface_operator

        operator = surface_operator(m, n, P, Q)
    return np.asarray(operator.apply(data), dtype=np.float64).reshape(P, Q, 3)


def build_model_from_data(
    data_lattice: np.ndarray, params: PhysicsParams | None = None, shape: tuple[int, int] | None = None
) -> Model:
    """Build a Model on a physics lattice of ``shape`` (P, Q) sampled on the surface through the data.

    data_lattice: (m, n, 3) float64; ``shape=None`` uses the data lattice itself.
    The returned model keeps the operator: :meth:`Model.set_data` follows new frames.
    """
    data = _check_lattice(data_lattice, what="data frame")
    m, n = data.shape[:2]
    shape = (m, n) if shape is None else (int(shape[0]), int(shape[1]))
    operator = None
    if shape != (m, n):
        from tissue.geometry.operators import surface_operator

        operator = surface_operator(m, n, shape[0], shape[1])
    model = Model(sample_rest_lattice(data, shape, operator), params if params is not None else default_params())
    model.data_operator = operator
    model.data_shape = (m, n)
    return model
