"""The packed model: one typed structure (a numba structref, :class:`Pack`) with every array
and constant the compiled passes read that does not change from step to step.

Every compiled pass takes the pack and the step's own arrays (state in / out, the
kinematics, the external forces) instead of 10-40 arguments (numba's dispatch: ~0.1 us per
array argument, ~1 us for the structure, measured), and the kernel keeps no per-call
Python bookkeeping of the model's arrays. :func:`pack_model` builds it from a Model; the kernel rebuilds or refreshes it
when the model records a change (:class:`tissue.physics.model.ModelChange`), never per step.

Fields (N particles, S springs, B lattice blocks, G / Z generic / all spring segments,
T band / chunk count of the parallel passes, ft the spring pass's float type: float64, or
float32 for ``precision="float32"``):

    Q, reach            int64: lattice columns; max |di| over the lattice blocks
    blocks              (B, BLOCK_COLUMNS) int64: the lattice blocks (BLOCK_* columns,
                        :func:`tissue.physics.fast.springs._lattice_rows`)
    bcoef               (B, COEF_COLUMNS) ft: per block (k, c, h, uniform) (COEF_* columns)
    gen_lo, gen_hi, gen_code   (G,) int64: segments swept by the index-pair kernel
    seg_lo, seg_hi, seg_code   (Z,) int64: every segment (the implicit step's blocks)
    pairs               (S, 2) uint32: spring ends (unsigned: no wrap-around code in loops)
    rest, k, c, h       (S,) ft: what the spring pass reads (the model's own float64 arrays,
                        or float32 copies refreshed on a change)
    rest64, k64, c64, h64      (S,) float64: the model's own arrays (the implicit step)
    mass, inv_mass      (N,) float64; fixed (N,) bool; gravity (3,) float64 (acceleration);
    use_gravity         bool; gamma float64: global damping (1/time)
    virtual_on, continuous     bool; creep, relax (3,) float64 (h1, h2, h3);
    eps                 float64 ramp length; cvirt float64 virtual damping
    F                   (3, N) ft: the force accumulator (SoA), zero between calls
    buf                 (T - 1, 3, N) ft: the parallel scatter's private accumulators, zero
                        between calls; no_buf (0, 3, N) ft: the empty list of them
    rows                (T, 3, Q) ft: one block row of forces per thread
    XS, VS              (3, R Q) ft: the serial lattice pass's SoA rings of x and v
                        (R = min(P, 2 reach + 1) rows); PXS, PVS (T, 3, R Q) ft: per band
    a0                  (N, 3) float64: the first Verlet stage's acceleration
    one, tiny           ft: 1 and the length below which a spring has no direction
    drag_idx, drag_w, drag_offs, drag_id    (K,) int64, (K,) float64, (K, 3) float64, (K,)
                        int64: every drag entry (particle, weight, grab offset, its drag)
    drag_target         (D, 3) float64; drag_par (DRAG_COLUMNS, D) float64: per drag its
                        target and (stiffness, damping, max_force) rows (DRAG_* rows),
                        written in place before each call (:func:`set_drags` packs a new
                        set of drags)
"""

from __future__ import annotations

import numpy as np

from tissue.jit import JIT, NUMBA_AVAILABLE, njit, structref, types
from tissue.physics.fast.springs import (
    BLOCK_BASE,
    BLOCK_COLUMNS,
    BLOCK_DI,
    BLOCK_DJ,
    BLOCK_I0,
    BLOCK_I1,
    BLOCK_J0,
    BLOCK_J1,
    BLOCK_LAW,
    COEF_COLUMNS,
    LATTICE_CONSTANTS,
)

__all__ = ["DRAG_COLUMNS", "FIELDS", "Pack", "block_coefficients", "lattice_layout", "pack_model", "particle_fields",
           "refresh_particles", "refresh_virtual", "set_drags", "virtual_fields"]

#: rows of ``drag_par``: per drag its stiffness, damping and force limit
DRAG_STIFFNESS, DRAG_DAMPING, DRAG_MAX_FORCE = range(3)
DRAG_COLUMNS = 3

#: the pack's fields, in the order of :func:`_new_pack`'s parameters
FIELDS = (
    "Q", "reach", "blocks", "bcoef", "gen_lo", "gen_hi", "gen_code", "seg_lo", "seg_hi", "seg_code", "pairs",
    "rest", "k", "c", "h", "rest64", "k64", "c64", "h64",
    "mass", "inv_mass", "fixed", "gravity", "use_gravity", "gamma",
    "virtual_on", "continuous", "creep", "relax", "eps", "cvirt",
    "F", "buf", "no_buf", "rows", "XS", "VS", "PXS", "PVS", "a0", "one", "tiny",
    "drag_idx", "drag_w", "drag_offs", "drag_id", "drag_target", "drag_par",
)  # fmt: skip

if NUMBA_AVAILABLE:

    @structref.register
    class PackType(types.StructRef):
        """numba type of a :class:`Pack` (one per combination of field types: per precision)."""

        def preprocess_fields(self, fields):
            return tuple((name, types.unliteral(typ)) for name, typ in fields)

    class Pack(structref.StructRefProxy):
        """The packed model (fields: see the module docstring). Built by :func:`pack_model`;
        Python reads the arrays through the dict it returns beside it."""

    structref.define_proxy(Pack, PackType, list(FIELDS))
else:  # pragma: no cover - nothing packs without numba
    Pack = None


@njit(**JIT)
def _new_pack(Q, reach, blocks, bcoef, gen_lo, gen_hi, gen_code, seg_lo, seg_hi, seg_code, pairs,
              rest, k, c, h, rest64, k64, c64, h64,
              mass, inv_mass, fixed, gravity, use_gravity, gamma,
              virtual_on, continuous, creep, relax, eps, cvirt,
              F, buf, no_buf, rows, XS, VS, PXS, PVS, a0, one, tiny,
              drag_idx, drag_w, drag_offs, drag_id, drag_target, drag_par):  # fmt: skip
    """A new Pack of these fields (compiled and cached: the proxy's own constructor would
    compile in every process)."""
    return Pack(Q, reach, blocks, bcoef, gen_lo, gen_hi, gen_code, seg_lo, seg_hi, seg_code, pairs,
                rest, k, c, h, rest64, k64, c64, h64,
                mass, inv_mass, fixed, gravity, use_gravity, gamma,
                virtual_on, continuous, creep, relax, eps, cvirt,
                F, buf, no_buf, rows, XS, VS, PXS, PVS, a0, one, tiny,
                drag_idx, drag_w, drag_offs, drag_id, drag_target, drag_par)  # fmt: skip


@njit(**JIT)
def _store_drags(p, idx, w, offs, did, target, par):
    p.drag_idx = idx
    p.drag_w = w
    p.drag_offs = offs
    p.drag_id = did
    p.drag_target = target
    p.drag_par = par


def set_drags(pack, arrays: dict, drags) -> None:
    """Pack the drag entries of ``drags`` (a sequence of DragForce) into ``pack`` and its
    ``arrays`` dict: indices, weights, offsets and the drag of every entry, concatenated
    (fixed per DragForce), and zeroed target / parameter arrays the caller fills before
    each call (they may change between calls: ``move_drag``)."""
    new = {
        "drag_idx": np.concatenate([d.indices for d in drags]).astype(np.int64) if drags else np.zeros(0, np.int64),
        "drag_w": np.ascontiguousarray(np.concatenate([d.weights for d in drags]) if drags else np.zeros(0)),
        "drag_offs": np.ascontiguousarray(np.concatenate([d.offsets for d in drags]) if drags else np.zeros((0, 3))),
        "drag_id": (np.concatenate([np.full(len(d.indices), j, np.int64) for j, d in enumerate(drags)])
                    if drags else np.zeros(0, np.int64)),
        "drag_target": np.zeros((len(drags), 3)),
        "drag_par": np.zeros((DRAG_COLUMNS, len(drags))),
    }  # fmt: skip
    _store_drags(pack, *new.values())
    arrays.update(new)


def particle_fields(model) -> dict:
    """The pack's particle fields of ``model``: mass, inv_mass (N,) float64 (the model's own
    arrays when they are C-ordered float64), gravity (3,) float64 (acceleration),
    use_gravity, gamma (the global damping rate, 1/time)."""
    return {
        "mass": np.ascontiguousarray(model.mass, dtype=np.float64),
        "inv_mass": np.ascontiguousarray(model.inv_mass, dtype=np.float64),
        "gravity": np.ascontiguousarray(model.gravity, dtype=np.float64),
        "use_gravity": bool(model.gravity.any()), "gamma": float(model.global_damping),
    }  # fmt: skip


def virtual_fields(model) -> dict:
    """The pack's virtual-spring fields of ``model``: virtual_on, continuous, creep, relax
    (3,) float64 (h1, h2, h3), eps (length) and cvirt (the damping; eps 1, cvirt 0 without
    virtual springs)."""
    vp = model.virtual
    return {
        "virtual_on": vp is not None, "continuous": vp is not None and bool(vp.continuous),
        "creep": np.ascontiguousarray(model.creep, dtype=np.float64),
        "relax": np.ascontiguousarray(model.relax, dtype=np.float64),
        "eps": 1.0 if vp is None else float(vp.eps), "cvirt": 0.0 if vp is None else float(vp.c),
    }  # fmt: skip


@njit(**JIT)
def _store_particles(p, mass, inv_mass, gravity, use_gravity, gamma):
    p.mass = mass
    p.inv_mass = inv_mass
    p.gravity = gravity
    p.use_gravity = use_gravity
    p.gamma = gamma


@njit(**JIT)
def _store_virtual(p, virtual_on, continuous, creep, relax, eps, cvirt):
    p.virtual_on = virtual_on
    p.continuous = continuous
    p.creep = creep
    p.relax = relax
    p.eps = eps
    p.cvirt = cvirt


def refresh_particles(pack, arrays: dict, model) -> None:
    """Write ``model``'s particle values (:func:`particle_fields`) into ``pack`` and its
    ``arrays`` dict, in place (the pack's layout and buffers stay)."""
    new = particle_fields(model)
    _store_particles(pack, *new.values())
    arrays.update(new)


def refresh_virtual(pack, arrays: dict, model) -> None:
    """Write ``model``'s virtual-spring values (:func:`virtual_fields`) into ``pack`` and its
    ``arrays`` dict, in place."""
    new = virtual_fields(model)
    _store_virtual(pack, *new.values())
    arrays.update(new)


def lattice_layout(model, lattice: bool = True):
    """``(blocks (B, BLOCK_COLUMNS) int64, (gen_lo, gen_hi, gen_code) (G,) int64, reach)``:
    how the model's springs are swept.

    A family with a linear or dynamic law whose springs are exactly
    ``model.family_pairs(shape, name)`` (every spring built: nothing skipped) runs through
    the lattice kernel, one block per lattice offset (see
    :func:`tissue.physics.fast.springs._lattice_rows`); any other segment (the exponential
    law, whose expm1 call keeps a loop scalar; springs skipped between fixed particles; a
    hand-made SpringSet; every segment with ``lattice=False``) through the index-pair kernel.
    ``reach`` = max |di| over the blocks (0 without blocks).
    """
    from tissue.physics.model import family_pairs
    from tissue.physics.params import FAMILY_OFFSETS

    s = model.springs
    P, Q = model.shape
    blocks, glo, ghi, gcode = [], [], [], []
    for name, law, lo, hi in s.segments:
        stencil = lattice and name in FAMILY_OFFSETS and law.code in (0, 1)
        expected = family_pairs((P, Q), name)[0] if stencil else None
        if expected is None or not np.array_equal(s.pairs[lo:hi], expected):
            glo.append(lo), ghi.append(hi), gcode.append(law.code)
            continue
        base = lo
        for di, dj in FAMILY_OFFSETS[name]:
            i0, i1 = max(0, -di), min(P, P - di)
            j0, j1 = max(0, -dj), min(Q, Q - dj)
            if i1 > i0 and j1 > j0:
                row = [0] * BLOCK_COLUMNS
                for col, val in ((BLOCK_DI, di), (BLOCK_DJ, dj), (BLOCK_I0, i0), (BLOCK_I1, i1), (BLOCK_J0, j0),
                                 (BLOCK_J1, j1), (BLOCK_BASE, base), (BLOCK_LAW, law.code)):  # fmt: skip
                    row[col] = val
                blocks.append(row)
                base += (i1 - i0) * (j1 - j0)
    out = np.array(blocks, dtype=np.int64).reshape(-1, BLOCK_COLUMNS)
    reach = int(np.abs(out[:, BLOCK_DI]).max()) if len(out) else 0
    generic = (np.array(glo, np.int64), np.array(ghi, np.int64), np.array(gcode, np.int64))
    return out, generic, reach


def block_coefficients(springs, blocks: np.ndarray, ft) -> np.ndarray:
    """``(B, COEF_COLUMNS)`` array of dtype ``ft``, one row per lattice block:
    ``(k, c, h, uniform)``, uniform 1 when every spring of the block has exactly those k, c,
    h (the default: one value per family), else 0 (the block reads the per-spring arrays:
    ``set_family_values`` with arrays). float32: the float32-rounded values, compared as
    such. The linear law reads no h (its h is 0 here, whatever the array holds)."""
    s = springs
    out = np.zeros((len(blocks), COEF_COLUMNS), ft)
    for r, row in enumerate(blocks):
        base, code = int(row[BLOCK_BASE]), int(row[BLOCK_LAW])
        sl = slice(base, base + int((row[BLOCK_I1] - row[BLOCK_I0]) * (row[BLOCK_J1] - row[BLOCK_J0])))
        vals = [np.asarray(a[sl], ft) for a in ((s.k, s.c, s.h) if code == 1 else (s.k, s.c))]
        if all(len(a) and a.min() == a.max() for a in vals):
            out[r] = (vals[0][0], vals[1][0], vals[2][0] if code == 1 else 0.0, 1)
    return out


def spring_copies(springs, ft) -> list[np.ndarray]:
    """``[rest, k, c, h]`` as the spring pass reads them: the SpringSet's own float64 arrays
    (no copy) or new ``ft`` copies."""
    own = [np.ascontiguousarray(a, dtype=np.float64) for a in (springs.rest, springs.k, springs.c, springs.h)]
    return own if ft is np.float64 else [np.ascontiguousarray(a, dtype=ft) for a in own]


def pack_model(model, precision: str, threads: int, lattice: bool = True):
    """``(Pack, arrays)``: the packed model of ``model`` for a kernel of ``precision``
    (``"float64"`` | ``"float32"``) whose parallel passes use ``threads`` bands / chunks (1:
    serial only, no private buffers); ``arrays`` maps every field name to the value packed
    (the same array objects: the kernel writes the drag targets and the float32 copies in
    place through it)."""
    ft = np.float32 if precision == "float32" else np.float64
    s = model.springs
    n, (P, Q) = model.n, model.shape
    blocks, (glo, ghi, gcode), reach = lattice_layout(model, lattice)
    seg = s.segments
    own = spring_copies(s, np.float64)
    ring = min(P, 2 * reach + 1) * Q
    arrays = {
        "Q": int(Q), "reach": int(reach), "blocks": blocks, "bcoef": block_coefficients(s, blocks, ft),
        "gen_lo": glo, "gen_hi": ghi, "gen_code": gcode,
        "seg_lo": np.array([a for _n, _l, a, _b in seg], np.int64),
        "seg_hi": np.array([b for _n, _l, _a, b in seg], np.int64),
        "seg_code": np.array([law.code for _n, law, _a, _b in seg], np.int64),
        "pairs": np.ascontiguousarray(s.pairs, dtype=np.uint32),
        **dict(zip(("rest", "k", "c", "h"), own if ft is np.float64 else spring_copies(s, ft), strict=True)),
        **dict(zip(("rest64", "k64", "c64", "h64"), own, strict=True)),
        **particle_fields(model), "fixed": np.ascontiguousarray(model.fixed, dtype=np.bool_),
        **virtual_fields(model),
        "F": np.zeros((3, n), ft), "buf": np.zeros((threads - 1, 3, n), ft), "no_buf": np.zeros((0, 3, n), ft),
        "rows": np.zeros((threads, 3, Q), ft),
        "XS": np.zeros((3, ring), ft), "VS": np.zeros((3, ring), ft),
        "PXS": np.zeros((threads, 3, ring), ft), "PVS": np.zeros((threads, 3, ring), ft),
        "a0": np.zeros((n, 3)),
        **dict(zip(("one", "tiny"), LATTICE_CONSTANTS[precision], strict=True)),
    }  # fmt: skip
    drags = {"drag_idx": np.zeros(0, np.int64), "drag_w": np.zeros(0), "drag_offs": np.zeros((0, 3)),
             "drag_id": np.zeros(0, np.int64), "drag_target": np.zeros((0, 3)),
             "drag_par": np.zeros((DRAG_COLUMNS, 0))}  # fmt: skip
    arrays.update(drags)
    return _new_pack(*(arrays[name] for name in FIELDS)), arrays
