"""The compiled kernel object: one Model's layout, scratch buffers and pass dispatch.

:class:`FastKernel` runs the passes of :mod:`~tissue.physics.fast.springs`,
:mod:`~tissue.physics.fast.particles` and :mod:`~tissue.physics.fast.implicit` for one
model and reports what happened in a :class:`StepResult`; it never raises on a bad step
and knows nothing about integrator objects. The caller (``tissue.physics.integrators``)
passes the scheme and its settings explicitly and handles the status: ``FALLBACK`` ->
run the NumPy reference, ``NONFINITE`` -> raise SimulationDiverged (one message, the
integrator's). The kernel writes ``x``, ``v``, ``extending`` and ``relax_scale`` of the
output state; the time ``t`` is the caller's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tissue.errors import ParameterError
from tissue.physics.fast._numba import NUMBA_AVAILABLE, num_threads
from tissue.physics.fast.implicit import (
    _amul_full,
    _implicit_blocks,
    _implicit_diag_virtual,
    _implicit_finish,
    _implicit_solve,
    drag_blocks,
)
from tissue.physics.fast.particles import (
    MODE_EXPLICIT,
    MODE_FORCES,
    MODE_SYMPLECTIC,
    MODE_VERLET1,
    MODE_VERLET2,
    _drag_pass,
    _particle_pass_parallel,
    _particle_pass_serial,
)
from tissue.physics.fast.springs import (
    _lattice_pass_parallel,
    _lattice_pass_serial,
    _spring_pass_parallel,
    _spring_pass_serial,
)

__all__ = ["EXPLICIT_SCHEMES", "PARALLEL_MIN_SPRINGS", "FastKernel", "StepResult"]

#: springs above which the prange kernels are used by default. Measured with ``tissue bench``
#: on the shared 2-core machines: under load (load average 5-7 from other jobs) a prange
#: region costs ~10 ms of thread hand-off (12 ms per step at N = 16..64 against 0.04-0.6 ms
#: serial); idle, the 2-thread lattice kernel was 0.8-1.2x the serial time at N = 64..128
#: and 0.7-0.95x at N = 256, depending on the run. So the default is serial everywhere; pass
#: ``FastKernel(model, parallel=True)`` on an idle multi-core machine (bench reports both).
PARALLEL_MIN_SPRINGS = 10**12

#: schemes :meth:`FastKernel.step` implements (implicit Euler: :meth:`FastKernel.implicit_step`)
EXPLICIT_SCHEMES = ("explicit", "symplectic", "verlet")

_SCHEME_MODE = {"explicit": MODE_EXPLICIT, "symplectic": MODE_SYMPLECTIC}


@dataclass(frozen=True, slots=True)
class StepResult:
    """What a kernel step did.

    status: ``"ok"`` (``state_out`` holds the new state), ``"fallback"`` (not done here,
    ``reason`` says why: the caller runs the NumPy reference; ``state_out`` may have been
    written) or ``"nonfinite"`` (``state_out`` holds inf / NaN: ``bad_count`` particles,
    the first ``first_bad``). evaluations: force evaluations done; iterations: CG
    iterations (implicit only).
    """

    status: str
    evaluations: int = 0
    iterations: int = 0
    first_bad: int = -1
    bad_count: int = 0
    reason: str = ""

    OK = "ok"
    FALLBACK = "fallback"
    NONFINITE = "nonfinite"


def _c_contiguous(*arrays) -> bool:
    """True when every array is C-contiguous float64 (the kernels' flat-view requirement)."""
    return all(a.flags.c_contiguous and a.dtype == np.float64 for a in arrays)


#: the OK results of the explicit steps, built once (a StepResult is immutable; building one
#: per step costs ~1 us, 4 % of a 16 x 16 step)
_OK_EVALS = (None, StepResult(StepResult.OK, 1), StepResult(StepResult.OK, 2))


def _outcome(nbad: int, state_out, evaluations: int, iterations: int = 0) -> StepResult:
    """OK, or NONFINITE with the first particle whose x or v is not finite."""
    if not nbad:
        return _OK_EVALS[evaluations] if not iterations else StepResult(StepResult.OK, evaluations, iterations)
    bad = np.nonzero(~(np.isfinite(state_out.x).all(1) & np.isfinite(state_out.v).all(1)))[0]
    return StepResult(StepResult.NONFINITE, evaluations, iterations,
                      first_bad=int(bad[0]) if len(bad) else -1, bad_count=int(nbad))  # fmt: skip


class FastKernel:
    """Compiled force sum and fused integrator steps for one Model.

    model: a built Model (its arrays are read at every call, so ``set_rest``,
    ``set_family_values`` and playback stay in effect). parallel: True / False /
    None (auto: prange kernels when numba has > 1 thread and the model has at
    least :data:`PARALLEL_MIN_SPRINGS` springs). lattice: use the lattice (stencil)
    kernel for the families laid out as ``family_pairs`` (default); False sends every
    spring through the index-pair kernel (for comparison and tests).

    ``supported`` is False when a family uses a custom law (code -1): callers
    then keep the NumPy reference.
    """

    def __init__(self, model, parallel: bool | None = None, lattice: bool = True):
        if not NUMBA_AVAILABLE:
            raise ParameterError("backend 'numba': numba is not importable (pip install numba)")
        self.model = model
        self.lattice = bool(lattice)  # False: every family through the index-pair kernel
        s = model.springs
        self.supported = all(law.code in (0, 1, 2) for _n, law, _a, _b in s.segments)
        threads = num_threads()
        if parallel is None:
            parallel = threads > 1 and s.count >= PARALLEL_MIN_SPRINGS
        self.parallel = bool(parallel) and threads > 1
        n = model.n
        self._F = np.zeros((3, n))  # spring + drag force accumulator (SoA), zero between steps
        self._dirty = False  # True while _F holds a partial sum (a pass was interrupted)
        self._XS = np.zeros((3, n))  # SoA copies of x and v for the lattice kernel
        self._VS = np.zeros((3, n))
        self._rows = np.zeros((threads if self.parallel else 1, 3, model.shape[1]))
        self._a0 = np.zeros((n, 3))
        self._mx = np.zeros((n, 3))
        self._mv = np.zeros((n, 3))
        self._mext = np.zeros(n, dtype=bool)
        self._msc = np.ones(n)
        self._zero_mass = np.zeros(n)  # _amul_full without M: the stiffness product K v
        self._no_pairs = np.zeros((0, 2), np.uint32)  # ... and without springs: Dk v only
        self._no_blocks = np.zeros((0, 6))
        self._buf = np.zeros((threads - 1 if self.parallel else 0, 3, n))
        self._dummy3 = np.zeros((1, 3))
        self._segkey = None
        self._layout_key = None
        self._drag_key = None
        self._drag_pack = None
        self._p32_src = None
        self._p32 = np.zeros((0, 2), np.int32)
        self._implicit = None
        self._segments()

    # ------------------------------------------------------------------ packing
    def _segments(self):
        s = self.model.springs
        key = (id(s), s.segments)
        if key != self._segkey:
            seg = s.segments
            self._seg_lo = np.array([a for _n, _l, a, _b in seg], dtype=np.int64)
            self._seg_hi = np.array([b for _n, _l, _a, b in seg], dtype=np.int64)
            self._seg_code = np.array([law.code for _n, law, _a, _b in seg], dtype=np.int64)
            self._segkey = key
        return self._seg_lo, self._seg_hi, self._seg_code

    def _fext(self, control):
        f = None if control is None else control.forces
        if f is None:
            return self._dummy3, False
        f = np.asarray(f, dtype=np.float64)
        if f.shape != (self.model.n, 3):
            raise ParameterError(f"control.forces: expected shape ({self.model.n}, 3), got {f.shape}")
        return np.ascontiguousarray(f), True

    def _add_drags(self, x, v, control, out):
        drags = () if control is None else control.all_drags()
        if not drags:
            return
        # indices / weights / offsets are fixed per DragForce (packed once); target, stiffness,
        # damping and max_force may change between calls (move_drag) and are read every time
        key = tuple((id(d), id(d.indices), id(d.weights), id(d.offsets)) for d in drags)
        if key != self._drag_key:
            self._drag_pack = (
                np.concatenate([d.indices for d in drags]).astype(np.int64),
                np.concatenate([d.weights for d in drags]),
                np.ascontiguousarray(np.concatenate([d.offsets for d in drags])),
                np.concatenate([np.full(len(d.indices), j, np.int64) for j, d in enumerate(drags)]),
                np.zeros((len(drags), 3)),
                np.zeros((4, len(drags))),
            )
            self._drag_key = key
        idx, w, offs, did, targets, par = self._drag_pack
        for j, d in enumerate(drags):
            targets[j] = d.target
            par[0, j] = d.stiffness
            par[1, j] = d.damping
            par[2, j] = d.max_force
        _drag_pass(x, v, idx, w, offs, did, targets, par[0], par[1], par[2], out)

    def _pairs32(self):
        """The spring pairs as uint32 (8 B per spring instead of 16: less memory traffic)."""
        p = self.model.springs.pairs
        if self._p32_src is not p or self._p32.shape != p.shape:
            self._p32 = np.ascontiguousarray(p, dtype=np.uint32)
            self._p32_src = p
        return self._p32

    def layout(self):
        """``(blocks (B, 8) int64, generic (lo, hi, code) arrays)``: how the springs are swept.

        A family with a linear or dynamic law whose springs are exactly
        ``model.family_pairs(shape, name)`` (every spring built: nothing skipped) runs
        through the lattice kernel, one block per lattice offset (see
        :func:`_lattice_rows`); any other segment (the exponential law, whose expm1 call
        keeps a loop scalar; springs skipped between fixed particles; a hand-made
        SpringSet) through the generic index-pair kernel. Cached per spring set.
        """
        s = self.model.springs
        key = (s.pairs, s.segments)  # holds the pairs array: an id cannot be reused while cached
        if self._layout_key is None or key[0] is not self._layout_key[0] or key[1] != self._layout_key[1]:
            from tissue.physics.model import family_pairs
            from tissue.physics.params import FAMILY_OFFSETS

            P, Q = self.model.shape
            blocks, glo, ghi, gcode = [], [], [], []
            for name, law, lo, hi in s.segments:
                stencil = self.lattice and name in FAMILY_OFFSETS and law.code in (0, 1)
                expected = family_pairs((P, Q), name)[0] if stencil else None
                if expected is None or not np.array_equal(s.pairs[lo:hi], expected):
                    glo.append(lo), ghi.append(hi), gcode.append(law.code)
                    continue
                base = lo
                for di, dj in FAMILY_OFFSETS[name]:
                    i0, i1 = max(0, -di), min(P, P - di)
                    j0, j1 = max(0, -dj), min(Q, Q - dj)
                    if i1 > i0 and j1 > j0:
                        blocks.append((di, dj, i0, i1, j0, j1, base, law.code))
                        base += (i1 - i0) * (j1 - j0)
            self._blocks = np.array(blocks, dtype=np.int64).reshape(-1, 8)
            self._reach = int(np.abs(self._blocks[:, 0]).max()) if len(blocks) else 0
            self._generic = (np.array(glo, np.int64), np.array(ghi, np.int64), np.array(gcode, np.int64))
            self._layout_key = key
        return self._blocks, self._generic

    def _spring_pass(self, x, v, out):
        """Spring forces into out (3, N): the lattice blocks, then any generic segments."""
        s = self.model.springs
        if self._dirty:  # an earlier call stopped between the passes: start from zero
            out[:] = 0.0
            self._buf[:] = 0.0
        self._dirty = True
        if s.count == 0:
            return
        blocks, (lo, hi, code) = self.layout()
        Q = self.model.shape[1]
        if len(blocks):
            if self.parallel:
                _lattice_pass_parallel(Q, blocks, self._reach, x, v, self._XS, self._VS, s.rest, s.k, s.c,
                                       s.h, out, self._buf, self._rows)  # fmt: skip
            else:
                _lattice_pass_serial(Q, blocks, self._reach, x, v, self._XS, self._VS, s.rest, s.k, s.c,
                                     s.h, out, self._rows)  # fmt: skip
        if len(lo):
            pairs = self._pairs32()
            if self.parallel:
                _spring_pass_parallel(x, v, pairs, s.rest, s.k, s.c, s.h, lo, hi, code, out, self._buf)
            else:
                _spring_pass_serial(x, v, pairs, s.rest, s.k, s.c, s.h, lo, hi, code, out)

    def _virtual(self):
        vp = self.model.virtual
        if vp is None:
            return False, False, 1.0, 0.0
        return True, bool(vp.continuous), float(vp.eps), float(vp.c)

    def _particle_pass(self, mode, dt, x, v, v0, ext_in, sc_in, fext, has_fext, x_out, v_out, ext_out,
                       sc_out, a_out):  # fmt: skip
        m = self.model
        virtual_on, continuous, eps, cvirt = self._virtual()
        kern = _particle_pass_parallel if self.parallel else _particle_pass_serial
        self._dirty = False  # the particle pass reads and re-zeroes _F and _buf
        return kern(mode, dt, x, v, v0, self._F, self._buf, self._a0, m.mass, m.inv_mass, m.fixed,
                    m.gravity, bool(m.gravity.any()), m.rest, m.anchor_velocity, ext_in, sc_in,
                    virtual_on, continuous, m.creep, m.relax, eps, cvirt, float(m.global_damping),
                    fext, has_fext, x_out, v_out, ext_out, sc_out, a_out)  # fmt: skip

    # ------------------------------------------------------------------ API
    def forces(self, state, control=None, out: np.ndarray | None = None) -> np.ndarray:
        """Total force (N, 3) float64 on ``state`` (a State), equal to forces.compute_forces."""
        x, v = state.x, state.v
        if out is None:
            out = np.zeros((self.model.n, 3))
        if not _c_contiguous(x, v, out):  # the kernels take flat views: other layouts via NumPy
            from tissue.physics.forces import compute_forces as reference

            return reference(self.model, state, control, out)
        F = self._F
        self._spring_pass(x, v, F)
        self._add_drags(x, v, control, F)
        fext, has = self._fext(control)
        self._particle_pass(MODE_FORCES, 0.0, x, v, v, state.extending, state.relax_scale,
                            fext, has, self._mx, self._mv, self._mext, self._msc, out)  # fmt: skip
        return out

    def step(self, scheme: str, state_in, state_out, control, dt: float) -> StepResult:
        """One fused step of ``scheme`` (one of :data:`EXPLICIT_SCHEMES`) from ``state_in``
        into ``state_out`` (States; x, v, extending, relax_scale written, t left alone).

        FALLBACK for another scheme or arrays that are not C-ordered float64 (the
        kernels take flat views); NONFINITE when the result holds inf / NaN.
        """
        if scheme not in EXPLICIT_SCHEMES:
            return StepResult(StepResult.FALLBACK, reason=f"scheme {scheme!r} has no fused step")
        if not _c_contiguous(state_in.x, state_in.v, state_out.x, state_out.v):
            return StepResult(StepResult.FALLBACK, reason="arrays not C-ordered float64")
        x, v, ext, sc = state_in.x, state_in.v, state_in.extending, state_in.relax_scale
        fext, has = self._fext(control)
        F = self._F
        self._spring_pass(x, v, F)
        self._add_drags(x, v, control, F)
        if scheme in _SCHEME_MODE:
            nbad = self._particle_pass(_SCHEME_MODE[scheme], dt, x, v, v, ext, sc, fext, has, state_out.x,
                                       state_out.v, state_out.extending, state_out.relax_scale,
                                       self._a0)  # fmt: skip
            return _outcome(nbad, state_out, 1)
        mx, mv, mext, msc = self._mx, self._mv, self._mext, self._msc  # verlet: predicted state
        self._particle_pass(MODE_VERLET1, dt, x, v, v, ext, sc, fext, has, mx, mv, mext, msc, self._a0)
        self._spring_pass(mx, mv, F)
        self._add_drags(mx, mv, control, F)
        nbad = self._particle_pass(MODE_VERLET2, dt, mx, mv, v, ext, sc, fext, has, state_out.x,
                                   state_out.v, state_out.extending, state_out.relax_scale,
                                   self._a0)  # fmt: skip
        return _outcome(nbad, state_out, 2)

    # ------------------------------------------------------------------ implicit
    def implicit_step(self, state_in, state_out, control, dt: float, *, cg_rtol: float,
                      cg_maxiter: int | None = None, definite: bool = True) -> StepResult:  # fmt: skip
        """One linearised backward-Euler step solved matrix-free by Jacobi-preconditioned CG
        (see :mod:`tissue.physics.fast.implicit`), the reference's CG settings passed in:
        ``cg_rtol`` (relative residual), ``cg_maxiter`` (None: 30 N iterations) and
        ``definite`` (clamp the compressive terms of K). ``iterations`` of the result: CG
        iterations. FALLBACK when CG does not converge or the arrays are not C-ordered
        float64 (the caller's reference then solves, with its direct-solve fallback).
        """
        s, out = state_in, state_out
        if not _c_contiguous(s.x, s.v, out.x, out.v):
            return StepResult(StepResult.FALLBACK, reason="arrays not C-ordered float64")
        m = self.model
        n = m.n
        if self._implicit is None:
            S = m.springs.count
            self._implicit = {
                "Bs": np.zeros((S, 6)), "Dg": np.zeros((n, 6)),
                "Dk": np.zeros((n, 6)), "dv": np.zeros((n, 3)), "r": np.zeros((n, 3)),
                "z": np.zeros((n, 3)), "p": np.zeros((n, 3)), "ap": np.zeros((n, 3)),
                "diag": np.zeros((n, 3)), "kv": np.zeros((n, 3)),
            }  # fmt: skip
        w = self._implicit
        sp_ = m.springs
        pairs = self._pairs32()  # unsigned: no negative-index wrap-around code in the loops
        lo, hi, code = self._segments()
        F = self.forces(s, control, out=w["r"].copy())
        virtual_on, continuous, eps, cvirt = self._virtual()
        sc = s.relax_scale
        # -K v of the right-hand side: the particle blocks (virtual springs, drags; dt = 1,
        # no damping) here, the springs' part while their system blocks are built below
        Dk = w["Dk"]
        Dk[:] = 0.0
        if virtual_on:
            _implicit_diag_virtual(s.x, m.rest, s.extending, sc, m.fixed, m.creep, m.relax, eps, 0.0, 1.0, Dk)
        drags = drag_blocks(s.x, s.v, () if control is None else control.all_drags())
        for idx, Dk6, _Dc6 in drags:
            np.add.at(Dk, idx, Dk6)
        kv = w["kv"]
        _amul_full(s.v, self._no_pairs, self._no_blocks, Dk, self._zero_mass, kv)  # kv = Dk v
        # system blocks: A = M + Lap(dt c ee^T + dt^2 J) + diag(dt^2 Kv + dt (cv + gamma m))
        Bs, Dg = w["Bs"], w["Dg"]
        _implicit_blocks(s.x, s.v, pairs, sp_.rest, sp_.k, sp_.c, sp_.h, lo, hi, code, dt, bool(definite),
                         Bs, kv)  # fmt: skip
        rhs = F - dt * kv  # F + dt K v (kv = -K v)
        Dg[:] = 0.0
        if virtual_on:
            _implicit_diag_virtual(s.x, m.rest, s.extending, sc, m.fixed, m.creep, m.relax, eps, cvirt, dt, Dg)
        for idx, Dk6, Dc6 in drags:
            np.add.at(Dg, idx, (dt * dt) * Dk6 + dt * Dc6)
        if m.global_damping:
            gm = dt * m.global_damping * m.mass
            Dg[:, 0] += gm
            Dg[:, 1] += gm
            Dg[:, 2] += gm
        maxiter = int(cg_maxiter) if cg_maxiter else 10 * 3 * n
        iters = _implicit_solve(s.x, s.v, rhs, pairs, Bs, Dg, m.mass, m.fixed, m.anchor_velocity,
                                dt, float(cg_rtol), maxiter, w["dv"], w["r"], w["z"],
                                w["p"], w["ap"], w["diag"])  # fmt: skip
        if iters < 0:
            return StepResult(StepResult.FALLBACK, evaluations=1, reason="CG did not converge")
        nbad = _implicit_finish(s.x, s.v, w["dv"], dt, m.fixed, m.rest, m.anchor_velocity, s.extending,
                                sc, virtual_on, continuous, m.creep, m.relax, eps, out.x, out.v,
                                out.extending, out.relax_scale)  # fmt: skip
        return _outcome(nbad, out, 1, iters)
