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

import time
from dataclasses import dataclass

import numpy as np

from tissue.errors import ParameterError
from tissue.names import PRECISION_NAMES
from tissue.physics.fast._numba import NUMBA_AVAILABLE, num_threads, start_thread_pool
from tissue.physics.fast.banded import _banded_step, band_rows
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
    LATTICE_CONSTANTS,
    _lattice_pass_parallel,
    _lattice_pass_serial,
    _spring_pass_parallel,
    _spring_pass_serial,
)
from tissue.physics.fast.threads import PARALLEL_MIN_SPRINGS, default_choice, threads_setting

__all__ = ["EXPLICIT_SCHEMES", "PARALLEL_MIN_SPRINGS", "PRECISIONS", "FastKernel", "StepResult"]

#: the kernel's precisions (``physics.precision``): float64 everywhere, or the float32 spring
#: path (spring parameters, the SoA position / velocity copies and the force accumulator in
#: float32; the state and the integration stay float64, see :class:`FastKernel`)
PRECISIONS = PRECISION_NAMES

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


def _compiled_count() -> int:
    """Compiled specialisations of the explicit passes (a change: the last call compiled or
    loaded one from the cache, so its time is not a step time)."""
    return sum(len(d.signatures) for d in (_lattice_pass_serial, _lattice_pass_parallel, _banded_step,
                                           _particle_pass_serial, _particle_pass_parallel))  # fmt: skip


class FastKernel:
    """Compiled force sum and fused integrator steps for one Model.

    model: a built Model (its arrays are read at every call, so ``set_rest``,
    ``set_family_values`` and playback stay in effect). parallel: True / False force the
    prange / serial passes; None (default) lets a :class:`~tissue.physics.fast.threads.ThreadChoice`
    pick per step from measurement (``TISSUE_THREADS`` = 1 | k | auto forces it; see
    :mod:`tissue.physics.fast.threads`). lattice: use the lattice (stencil) kernel for the
    families laid out as ``family_pairs`` (default); False sends every spring through the
    index-pair kernel (for comparison and tests). banded: the parallel step as one region
    (:mod:`tissue.physics.fast.banded`, default, where it applies); False keeps the parallel
    spring and particle passes as two regions (for comparison and tests).

    precision: ``"float64"`` (default) or ``"float32"``: the spring pass reads float32
    copies of rest / k / c / h (refreshed when ``model.springs.version`` changes), works on
    float32 SoA copies of x, v and scatters into a float32 force accumulator (16 instead of
    32 B per spring read per step); the particle pass adds the particle forces to it
    (float32-rounded total force) and integrates in float64. The public arrays (State x, v,
    the forces returned) stay float64: the kernel converts at its edge. The implicit step's
    system blocks stay float64.

    ``supported`` is False when a family uses a custom law (code -1): callers
    then keep the NumPy reference. ``threads`` is the chunk count of the parallel passes,
    ``choice`` the ThreadChoice (``choice.describe()``: the current mode).
    """

    def __init__(self, model, parallel: bool | None = None, lattice: bool = True,
                 precision: str = "float64", banded: bool = True):  # fmt: skip
        if not NUMBA_AVAILABLE:
            raise ParameterError("backend 'numba': numba is not importable (pip install numba)")
        if precision not in PRECISIONS:
            raise ParameterError(f"precision: expected one of {list(PRECISIONS)}, got {precision!r}")
        self.model = model
        self.precision = precision
        self.lattice = bool(lattice)  # False: every family through the index-pair kernel
        self.banded = bool(banded)  # False: the parallel step as two regions (comparison, tests)
        s = model.springs
        self.supported = all(law.code in (0, 1, 2) for _n, law, _a, _b in s.segments)
        forced = threads_setting() if parallel is None else None
        threads = forced if forced is not None and forced > 1 else num_threads()
        self.threads = threads
        self.choice = default_choice(s.count, threads, parallel)
        if self.choice.timing:
            start_thread_pool()  # the pool's one-time launch is not a trial step
        self._par = self.choice.parallel_next()
        self._ran: set[bool] = set()  # the variants (parallel True / False) stepped so far
        n = model.n
        ft = np.float32 if precision == "float32" else np.float64
        self._consts = LATTICE_CONSTANTS[precision]
        self._F = np.zeros((3, n), ft)  # spring + drag force accumulator (SoA), zero between steps
        self._dirty = False  # True while _F holds a partial sum (a pass was interrupted)
        self._ft = ft
        self._ring = None  # (XS, VS) rings of 2 reach + 1 rows for the serial lattice kernel
        self._pring = None  # ... and (T, 3, R Q) per-band rings for the parallel one
        may_par = threads > 1 and (self.choice.timing or self._par)
        self._rows = np.zeros((threads if may_par else 1, 3, model.shape[1]), ft)
        self._a0 = np.zeros((n, 3))
        self._mx = np.zeros((n, 3))
        self._mv = np.zeros((n, 3))
        self._mext = np.zeros(n, dtype=bool)
        self._msc = np.ones(n)
        self._zero_mass = np.zeros(n)  # _amul_full without M: the stiffness product K v
        self._no_pairs = np.zeros((0, 2), np.uint32)  # ... and without springs: Dk v only
        self._no_blocks = np.zeros((0, 6))
        self._buf = np.zeros((threads - 1 if may_par else 0, 3, n), ft)  # the parallel scatter's
        self._no_buf = np.zeros((0, 3, n), ft)  # ... private buffers; serial passes read none
        self._dummy3 = np.zeros((1, 3))
        self._segkey = None
        self._layout_key = None
        self._drag_key = None
        self._drag_pack = None
        self._p32_src = None
        self._p32 = np.zeros((0, 2), np.int32)
        self._params_key = None
        self._params = None
        self._bcoef_key = None
        self._bcoef = None
        self._implicit = None
        self._segments()

    @property
    def parallel(self) -> bool:
        """True when the next passes run the prange variants (the current thread choice)."""
        return self._par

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

    def spring_params(self):
        """``(rest, k, c, h)`` (S,) arrays the spring pass reads: the model's float64 arrays,
        or (precision float32) float32 copies refreshed when the spring set or its version
        changes."""
        s = self.model.springs
        if self.precision == "float64":
            return s.rest, s.k, s.c, s.h
        key = (id(s), s.version, s.count)
        if key != self._params_key:
            self._params = tuple(np.ascontiguousarray(a, dtype=np.float32) for a in (s.rest, s.k, s.c, s.h))
            self._params_key = key
        return self._params

    def block_coefficients(self) -> np.ndarray:
        """``(B, 4)`` array of the scratch precision, one row per lattice block of
        :meth:`layout`: ``(k, c, h, uniform)``, uniform 1 when every spring of the block has
        exactly those k, c, h (the default: one value per family), else 0 (the block reads the
        per-spring arrays: ``set_family_values`` with arrays). Recomputed when the spring set,
        its layout or ``springs.coef_version`` changes (one pass over k, c, h: not per step,
        not per playback frame). float32: the float32-rounded values, compared as such.
        """
        s = self.model.springs
        blocks, _generic = self.layout()
        key = (self._layout_key[0], s.coef_version, s.count)  # holds the pairs array (see layout)
        if self._bcoef_key is None or key[0] is not self._bcoef_key[0] or key[1:] != self._bcoef_key[1:]:
            out = np.zeros((len(blocks), 4), self._ft)
            for r, (_di, _dj, i0, i1, j0, j1, base, code) in enumerate(blocks):
                sl = slice(base, base + (i1 - i0) * (j1 - j0))
                # the linear law reads no h (its h is 0 here, whatever the array holds)
                vals = [np.asarray(a[sl], self._ft) for a in ((s.k, s.c, s.h) if code == 1 else (s.k, s.c))]
                if all(len(a) and a.min() == a.max() for a in vals):
                    out[r] = (vals[0][0], vals[1][0], vals[2][0] if code == 1 else 0.0, 1)
            self._bcoef = out
            self._bcoef_key = key
        return self._bcoef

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

    def _start_sum(self):
        """Mark ``_F`` as holding a partial sum from here on; if an earlier call stopped
        between its passes (``_dirty``), zero ``_F`` and the private buffers first."""
        if self._dirty:
            self._F[:] = 0.0
            self._buf[:] = 0.0
        self._dirty = True

    def _banded(self) -> bool:
        """True when the parallel step can run banded: springs, all of them in lattice
        blocks, and bands of at least 2 reach + 1 rows (:func:`banded.band_rows`)."""
        if not self.banded or self.model.springs.count == 0:
            return False
        blocks, generic = self.layout()
        return len(blocks) > 0 and len(generic[0]) == 0 and band_rows(self.model.shape[0], self._buf.shape[0] + 1,
                                                                      self._reach)  # fmt: skip

    def _ring_shape(self) -> tuple[int, int]:
        """``(3, R Q)``: one SoA ring of the lattice pass, R = min(P, 2 reach + 1) rows."""
        P, Q = self.model.shape
        return 3, min(P, 2 * self._reach + 1) * Q

    def _serial_ring(self):
        """The serial lattice pass's SoA rings of x and v, (3, R Q) each."""
        shape = self._ring_shape()
        if self._ring is None or self._ring[0].shape != shape:
            self._ring = (np.zeros(shape, self._ft), np.zeros(shape, self._ft))
        return self._ring

    def _par_ring(self):
        """The parallel lattice pass's per-band SoA rings of x and v, (T, 3, R Q) each."""
        shape = (self._buf.shape[0] + 1, *self._ring_shape())
        if self._pring is None or self._pring[0].shape != shape:
            self._pring = (np.zeros(shape, self._ft), np.zeros(shape, self._ft))
        return self._pring

    def _spring_pass(self, x, v, out):
        """Spring forces into out (3, N): the lattice blocks, then any generic segments."""
        s = self.model.springs
        self._start_sum()
        if s.count == 0:
            return
        blocks, (lo, hi, code) = self.layout()
        rest, k, c, h = self.spring_params()
        Q = self.model.shape[1]
        if len(blocks):
            bc = self.block_coefficients()
            if self._par:
                _lattice_pass_parallel(Q, blocks, bc, self._reach, x, v, *self._par_ring(), rest, k, c, h,
                                       out, self._buf, self._rows, *self._consts)  # fmt: skip
            else:
                _lattice_pass_serial(Q, blocks, bc, self._reach, x, v, *self._serial_ring(), rest, k, c, h,
                                     out, self._rows, *self._consts)  # fmt: skip
        if len(lo):
            pairs = self._pairs32()
            if self._par:
                _spring_pass_parallel(x, v, pairs, rest, k, c, h, lo, hi, code, out, self._buf)
            else:
                _spring_pass_serial(x, v, pairs, rest, k, c, h, lo, hi, code, out)

    def _virtual(self):
        vp = self.model.virtual
        if vp is None:
            return False, False, 1.0, 0.0
        return True, bool(vp.continuous), float(vp.eps), float(vp.c)

    def _particle_args(self, ext_in, sc_in, fext, has_fext, x_out, v_out, ext_out, sc_out, a_out) -> tuple:
        """The particle loop's arguments from ``a0`` on (the model's particle arrays and
        parameters, the stage's inputs and outputs): the tail shared by the particle pass and
        the banded step."""
        m = self.model
        virtual_on, continuous, eps, cvirt = self._virtual()
        return (self._a0, m.mass, m.inv_mass, m.fixed, m.gravity, bool(m.gravity.any()), m.rest,
                m.anchor_velocity, ext_in, sc_in, virtual_on, continuous, m.creep, m.relax, eps, cvirt,
                float(m.global_damping), fext, has_fext, x_out, v_out, ext_out, sc_out, a_out)  # fmt: skip

    def _particle_pass(self, mode, dt, x, v, v0, ext_in, sc_in, fext, has_fext, x_out, v_out, ext_out,
                       sc_out, a_out):  # fmt: skip
        kern = _particle_pass_parallel if self._par else _particle_pass_serial
        tail = self._particle_args(ext_in, sc_in, fext, has_fext, x_out, v_out, ext_out, sc_out, a_out)
        self._dirty = False  # the particle pass reads and re-zeroes _F and _buf
        return kern(0, self.model.n, mode, dt, x, v, v0, self._F, self._buf if self._par else self._no_buf, *tail)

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
        kernels take flat views); NONFINITE when the result holds inf / NaN. With an
        automatic thread choice (``self.choice.timing``) the step is timed and reported to
        it, which picks the serial or parallel passes of the next step.
        """
        ch = self.choice
        if not ch.timing:
            return self._step(scheme, state_in, state_out, control, dt)
        # only a variant's first step in this kernel can compile (or load) it: counting the
        # specialisations costs ~13 us (measured, N = 64: a step is ~150 us), so not every step
        first = self._par not in self._ran
        before = _compiled_count() if first else 0
        t0 = time.perf_counter()
        res = self._step(scheme, state_in, state_out, control, dt)
        elapsed = time.perf_counter() - t0
        # not a step time: a call that compiled (or loaded) a kernel, or the kernel's first step
        # (page faults on its fresh buffers: measured 5-10x a warm step at N = 64)
        cold = not self._ran or (first and _compiled_count() != before)
        self._ran.add(self._par)
        ch.record(self._par, elapsed, compiled=cold)
        self._par = ch.parallel_next()
        return res

    def _step(self, scheme, state_in, state_out, control, dt):
        if scheme not in EXPLICIT_SCHEMES:
            return StepResult(StepResult.FALLBACK, reason=f"scheme {scheme!r} has no fused step")
        if not _c_contiguous(state_in.x, state_in.v, state_out.x, state_out.v):
            return StepResult(StepResult.FALLBACK, reason="arrays not C-ordered float64")
        x, v, ext, sc = state_in.x, state_in.v, state_in.extending, state_in.relax_scale
        fext, has = self._fext(control)
        out = (state_out.x, state_out.v, state_out.extending, state_out.relax_scale)
        if scheme in _SCHEME_MODE:
            nbad = self._stage(_SCHEME_MODE[scheme], dt, x, v, v, ext, sc, fext, has, control, *out)
            return _outcome(nbad, state_out, 1)
        mx, mv, mext, msc = self._mx, self._mv, self._mext, self._msc  # verlet: predicted state
        self._stage(MODE_VERLET1, dt, x, v, v, ext, sc, fext, has, control, mx, mv, mext, msc)
        nbad = self._stage(MODE_VERLET2, dt, mx, mv, v, ext, sc, fext, has, control, *out)
        return _outcome(nbad, state_out, 2)

    def _stage(self, mode, dt, x, v, v0, ext, sc, fext, has, control, x_out, v_out, ext_out, sc_out):
        """One integration stage (``mode`` of the particle pass) at (x, v): the spring pass, the
        drags and the particle pass, or in parallel the banded step (one region, see
        :mod:`tissue.physics.fast.banded`) when every spring is in a lattice block and each
        band has an interior row. Returns the non-finite count."""
        F = self._F
        if self._par and self._banded():
            self._start_sum()
            self._add_drags(x, v, control, F)
            blocks, _generic = self.layout()
            rest, k, c, h = self.spring_params()
            tail = self._particle_args(ext, sc, fext, has, x_out, v_out, ext_out, sc_out, self._a0)
            self._dirty = False  # the banded step reads and re-zeroes _F and _buf
            return _banded_step(self.model.shape[1], blocks, self.block_coefficients(), self._reach, *self._par_ring(),
                                rest, k, c, h, F, self._buf, self._rows, *self._consts, mode, dt, x, v, v0,
                                self._no_buf, *tail)  # fmt: skip
        self._spring_pass(x, v, F)
        self._add_drags(x, v, control, F)
        return self._particle_pass(mode, dt, x, v, v0, ext, sc, fext, has, x_out, v_out, ext_out, sc_out, self._a0)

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
