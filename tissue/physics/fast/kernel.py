"""The compiled kernel object: one Model's packed data, its change tracking and the dispatch.

:class:`FastKernel` packs the model once (:func:`~tissue.physics.fast.pack.pack_model`:
one typed structure), refreshes or repacks only what the model records as changed
(:class:`~tissue.physics.model.ModelChange`, read once per call), and runs a stage as a
few compiled passes (:mod:`~tissue.physics.fast.springs`, :mod:`~tissue.physics.fast.particles`,
:mod:`~tissue.physics.fast.banded`; implicit Euler: :mod:`~tissue.physics.fast.implicit`),
each taking the pack. The step's kinematics (rest positions and their velocities) and its
loads are arguments of every call, never packed.
It reports what happened in a :class:`StepResult`; it never raises on a bad step and knows
nothing about integrator objects. The caller (``tissue.physics.integrators``) passes the
scheme and its settings explicitly and handles the status: ``FALLBACK`` -> run the NumPy
reference, ``NONFINITE`` -> raise SimulationDiverged (one message, the integrator's). The
kernel writes ``x``, ``v``, ``extending`` and ``relax_scale`` of the output state; the
time ``t`` is the caller's.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from tissue.errors import ParameterError
from tissue.jit import NUMBA_AVAILABLE, num_threads, start_thread_pool, typeof
from tissue.names import PRECISION_NAMES
from tissue.physics.fast.banded import _banded_step, band_rows
from tissue.physics.fast.fused import FUSED, chunked_steps
from tissue.physics.fast.implicit import (
    _amul_full,
    _implicit_blocks,
    _implicit_diag_virtual,
    _implicit_finish,
    _implicit_solve,
    drag_blocks,
)
from tissue.physics.fast.pack import (
    DRAG_DAMPING,
    DRAG_MAX_FORCE,
    DRAG_STIFFNESS,
    block_coefficients,
    pack_model,
    refresh_particles,
    refresh_virtual,
    set_drags,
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
from tissue.physics.fast.serial import serial_steps
from tissue.physics.fast.springs import (
    _lattice_pass_parallel,
    _lattice_pass_serial,
    _spring_pass_parallel,
    _spring_pass_serial,
)
from tissue.physics.fast.threads import PARALLEL_MIN_SPRINGS, default_choice, threads_setting
from tissue.physics.model import ModelChange
from tissue.physics.state import kinematics_of

__all__ = ["EXPLICIT_SCHEMES", "PARALLEL_MIN_SPRINGS", "PRECISIONS", "FastKernel", "StepResult"]

#: the kernel's precisions (``physics.precision``): float64 everywhere, or the float32 spring
#: path (spring parameters, the SoA position / velocity copies and the force accumulator in
#: float32; the state and the integration stay float64, see :class:`FastKernel`)
PRECISIONS = PRECISION_NAMES

#: schemes :meth:`FastKernel.step` implements (implicit Euler: :meth:`FastKernel.implicit_step`)
EXPLICIT_SCHEMES = ("explicit", "symplectic", "verlet")

#: the particle pass's mode of each explicit scheme's (first) stage
_SCHEME_MODE = {"explicit": MODE_EXPLICIT, "symplectic": MODE_SYMPLECTIC, "verlet": MODE_VERLET1}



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


#: the compiled passes of an explicit stage
_STAGE_PASSES = (_lattice_pass_serial, _lattice_pass_parallel, _spring_pass_serial, _spring_pass_parallel, _drag_pass,
                 _particle_pass_serial, _particle_pass_parallel, _banded_step)  # fmt: skip


def _compiled_count() -> int:
    """Compiled specialisations of the explicit stages' passes (a change: the last call
    compiled or loaded one from the cache, so its time is not a step time)."""
    return sum(len(fn.signatures) for fn in _STAGE_PASSES)


class FastKernel:
    """Compiled force sum and fused integrator steps for one Model.

    model: a built Model. Its data is packed once (:mod:`tissue.physics.fast.pack`); every
    edit the model records (``set_family_values``, ``set_rest``, ``notify_changed``)
    reaches the kernel before its next call, which refreshes only that part in place or,
    for a topology change, packs the model anew (:meth:`notify_model_changed`). The
    kinematics (``control.kinematics``, else ``model.kinematics``) and the loads are read
    at every call. parallel: True / False force the prange / serial passes; None (default)
    lets a :class:`~tissue.physics.fast.threads.ThreadChoice` pick per step from
    measurement (``TISSUE_THREADS`` = 1 | k | auto forces it; see
    :mod:`tissue.physics.fast.threads`).
    lattice: use the lattice (stencil) kernel for the families laid out as ``family_pairs``
    (default); False sends every spring through the index-pair kernel (for comparison and
    tests). banded: the parallel step as one region (:mod:`tissue.physics.fast.banded`,
    default, where it applies); False keeps the parallel spring and particle passes as two
    regions (for comparison and tests).

    precision: ``"float64"`` (default) or ``"float32"``: the spring pass reads float32
    copies of rest / k / c / h (refreshed when the model records a change of them), works
    on float32 SoA copies of x, v and scatters into a float32 force accumulator (16 instead
    of 32 B per spring read per step); the particle pass adds the particle forces to it
    (float32-rounded total force) and integrates in float64. The public arrays (State x, v,
    the forces returned) stay float64: the kernel converts at its edge. The implicit step's
    system blocks stay float64.

    ``supported`` is False when a family uses a custom law (code -1): callers then keep
    the NumPy reference (the kernel's own calls fall back to it too). ``threads`` is the
    chunk count of the parallel passes, ``choice`` the ThreadChoice
    (``choice.describe()``: the current mode).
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
        forced = threads_setting() if parallel is None else None
        threads = forced if forced is not None and forced > 1 else num_threads()
        self.threads = threads
        self.choice = default_choice(model.springs.count, threads, parallel)
        if self.choice.timing:
            start_thread_pool()  # the pool's one-time launch is not a trial step
        self._par = self.choice.parallel_next()
        self._ran: set[bool] = set()  # the variants (parallel True / False) stepped so far
        self._bands = threads if threads > 1 and (self.choice.timing or self._par) else 1
        n = model.n
        self._mx = np.zeros((n, 3))  # the Verlet predicted state (and forces()' unused outputs)
        self._mv = np.zeros((n, 3))
        self._mext = np.zeros(n, dtype=bool)
        self._msc = np.ones(n)
        self._zero_mass = np.zeros(n)  # _amul_full without M: the stiffness product K v
        self._no_pairs = np.zeros((0, 2), np.uint32)  # ... and without springs: Dk v only
        self._no_blocks = np.zeros((0, 6))
        self._dummy3 = np.zeros((1, 3))
        self._step_s = 1e-4  # seconds a serial step took in the last call (sizes the next)
        self._fused, self.fuse = False, True  # compiled for the pack; False: a stage at a time
        self._repack()

    @property
    def parallel(self) -> bool:
        """True when the next passes run the prange variants (the current thread choice)."""
        return self._par

    # ------------------------------------------------------------------ packing
    def _repack(self) -> None:
        """Pack the whole model anew (layout, parameters, particle data, scratch)."""
        m = self.model
        self._revision = m.revision
        self._springs = m.springs
        self.supported = all(law.code in (0, 1, 2) for _n, law, _a, _b in m.springs.segments)
        self._pack, self._arr = pack_model(m, self.precision, self._bands, self.lattice)
        self._packed_type = None  # numba's type of the pack (the fused substeps' compile key)
        a = self._arr
        self._F, self._buf, self._no_buf, self._a0 = a["F"], a["buf"], a["no_buf"], a["a0"]
        self._lat = len(a["pairs"]) > 0 and len(a["blocks"]) > 0  # the stage's spring passes
        self._gen = len(a["pairs"]) > 0 and len(a["gen_lo"]) > 0
        self._ndrag = 0  # drag entries packed
        self._can_band = (self.banded and len(a["pairs"]) > 0 and len(a["blocks"]) > 0 and len(a["gen_lo"]) == 0
                          and band_rows(m.shape[0], self._bands, a["reach"]))  # fmt: skip
        self._drag_refs: tuple = ()  # the drags packed: (DragForce, indices, weights, offsets) each
        self._implicit = None  # the implicit step's work arrays (sized by the spring count)

    def _aliases(self) -> bool:
        """True when the pack still holds the model's own spring arrays (float64: no copy)."""
        s, a = self.model.springs, self._arr
        return s is self._springs and all(a[f"{f}64"] is getattr(s, f) for f in ("rest", "k", "c", "h"))

    def notify_model_changed(self, flags) -> None:
        """Bring the pack up to date after the model's ``flags`` (a ModelChange) changed:
        TOPOLOGY (or spring arrays the pack does not hold) rebuilds it; the others refresh
        it in place: COEFFICIENTS the lattice blocks' constants (and the float32 copies of
        k, c, h), REST_LENGTHS the float32 copy of the rest lengths, PARTICLES the masses,
        gravity and global damping, VIRTUAL the virtual springs' values. Called before every
        call that finds the model's ``revision`` moved on; callable directly too (as
        Newton's solvers are told)."""
        flags = ModelChange(flags)
        if flags & ModelChange.TOPOLOGY or not self._aliases():
            self._repack()
            return
        s, a = self.model.springs, self._arr
        copies = self.precision != "float64"
        if flags & ModelChange.COEFFICIENTS:
            if copies:
                for f in ("k", "c", "h"):
                    np.copyto(a[f], getattr(s, f), casting="same_kind")
            np.copyto(a["bcoef"], block_coefficients(s, a["blocks"], a["bcoef"].dtype.type))
        if flags & ModelChange.REST_LENGTHS and copies:
            np.copyto(a["rest"], s.rest, casting="same_kind")
        if flags & ModelChange.PARTICLES:
            refresh_particles(self._pack, a, self.model)
        if flags & ModelChange.VIRTUAL:
            refresh_virtual(self._pack, a, self.model)

    def _sync(self) -> None:
        """Apply what the model recorded since the pack was last brought up to date."""
        m = self.model
        flags = m.changes_since(self._revision)
        self._revision = m.revision
        if flags:
            self.notify_model_changed(flags)

    def spring_params(self):
        """``(rest, k, c, h)`` (S,) arrays the spring pass reads: the model's float64 arrays,
        or (precision float32) the float32 copies."""
        if self.model.revision != self._revision:
            self._sync()
        a = self._arr
        return a["rest"], a["k"], a["c"], a["h"]

    def block_coefficients(self) -> np.ndarray:
        """``(B, COEF_COLUMNS)`` per lattice block of :meth:`layout`: ``(k, c, h, uniform)``
        (see :func:`tissue.physics.fast.pack.block_coefficients`), as packed."""
        if self.model.revision != self._revision:
            self._sync()
        return self._arr["bcoef"]

    def layout(self):
        """``(blocks (B, BLOCK_COLUMNS) int64, generic (lo, hi, code) arrays)``: how the
        springs are swept (see :func:`tissue.physics.fast.pack.lattice_layout`)."""
        if self.model.revision != self._revision:
            self._sync()
        a = self._arr
        return a["blocks"], (a["gen_lo"], a["gen_hi"], a["gen_code"])

    def _banded(self) -> bool:
        """True when the parallel step runs banded: springs, all of them in lattice blocks,
        and bands of at least 2 reach + 1 rows (:func:`banded.band_rows`)."""
        if self.model.revision != self._revision:
            self._sync()
        return self._can_band

    # ------------------------------------------------------------------ per-call inputs
    def _fext(self, control):
        f = None if control is None else control.forces
        if f is None:
            return self._dummy3, False
        f = np.asarray(f, dtype=np.float64)
        if f.shape != (self.model.n, 3):
            raise ParameterError(f"control.forces: expected shape ({self.model.n}, 3), got {f.shape}")
        return np.ascontiguousarray(f), True

    def _drags(self, control) -> None:
        """Pack the drags of ``control`` (a new set of them: :func:`pack.set_drags`) and write
        their targets, stiffness, damping and force limit, which may change between calls."""
        drags = () if control is None else control.all_drags()
        refs = self._drag_refs
        if not drags and not refs:
            return
        if len(drags) != len(refs) or any(r[0] is not d or r[1] is not d.indices or r[2] is not d.weights
                                          or r[3] is not d.offsets for r, d in zip(refs, drags, strict=True)):  # fmt: skip
            set_drags(self._pack, self._arr, drags)
            self._drag_refs = tuple((d, d.indices, d.weights, d.offsets) for d in drags)
            self._ndrag = len(self._arr["drag_idx"])
        targets, par = self._arr["drag_target"], self._arr["drag_par"]
        for j, d in enumerate(drags):
            targets[j] = d.target
            par[DRAG_STIFFNESS, j] = d.stiffness
            par[DRAG_DAMPING, j] = d.damping
            par[DRAG_MAX_FORCE, j] = d.max_force

    def _add_drags(self, x, v, control, out) -> None:
        """Add the drag forces of ``control`` at (x, v) to out (3, N) (the frame bench times
        this part alone)."""
        self._drags(control)
        if self._ndrag:
            _drag_pass(self._pack, x, v, out)

    def _stage(self, mode, dt, x, v, v0, ext_in, sc_in, anchors, anchor_v, fext, has_fext, x_out, v_out, ext_out,
               sc_out, a_out, banded=True):  # fmt: skip
        """One integration stage (``mode`` of the particle pass) at (x, v); returns the
        non-finite count. The drags of the call must be packed (:meth:`_drags`).

        Serial: the spring passes (lattice blocks, then the generic segments) and the drags
        into the accumulator, then the particle pass, which re-zeroes it. Parallel: the same
        as two regions (the spring passes' privatised scatter, then the particle pass, which
        sums and re-zeroes the private buffers), or with ``banded`` where it applies the
        banded step (one region, the drags first: :mod:`tissue.physics.fast.banded`). The
        passes are called from here, not from a compiled stage: each compiled layer
        re-optimises everything it calls (numba links and optimises the callees again), so a
        fused stage cost ~40 % more compile time for ~1 dispatch (a few us) less per stage.

        x, v, v0 (N, 3) float64 (v0: the step's start velocity, Verlet stage 2); ext_in,
        sc_in (N,) bool / float64; anchors, anchor_v (N, 3) float64: the kinematics; fext
        (N, 3) float64 read when has_fext; the outputs x_out, v_out (N, 3), ext_out, sc_out
        (N,), a_out (N, 3): the total force (mode 0) or the acceleration (Verlet stage 1).
        """
        p, F = self._pack, self._F
        if not self._par:
            if self._lat:
                _lattice_pass_serial(p, x, v, F)
            if self._gen:
                _spring_pass_serial(p, x, v, F)
            if self._ndrag:
                _drag_pass(p, x, v, F)
            return _particle_pass_serial(p, 0, len(x), mode, dt, x, v, v0, F, self._no_buf, anchors, anchor_v, ext_in,
                                         sc_in, fext, has_fext, x_out, v_out, ext_out, sc_out, a_out)  # fmt: skip
        if banded and self._can_band:
            if self._ndrag:
                _drag_pass(p, x, v, F)
            return _banded_step(p, mode, dt, x, v, v0, ext_in, sc_in, anchors, anchor_v, fext, has_fext, x_out, v_out,
                                ext_out, sc_out, a_out)  # fmt: skip
        if self._lat:
            _lattice_pass_parallel(p, x, v, F)
        if self._gen:
            _spring_pass_parallel(p, x, v, F)
        if self._ndrag:
            _drag_pass(p, x, v, F)
        return _particle_pass_parallel(p, 0, len(x), mode, dt, x, v, v0, F, self._buf, anchors, anchor_v, ext_in,
                                       sc_in, fext, has_fext, x_out, v_out, ext_out, sc_out, a_out)  # fmt: skip

    # ------------------------------------------------------------------ API
    def forces(self, state, control=None, out: np.ndarray | None = None) -> np.ndarray:
        """Total force (N, 3) float64 on ``state`` (a State), equal to forces.compute_forces."""
        x, v = state.x, state.v
        if out is None:
            out = np.zeros((self.model.n, 3))
        if self.model.revision != self._revision:
            self._sync()
        if not self.supported or not _c_contiguous(x, v, out):  # the kernels take flat views
            from tissue.physics.forces import compute_forces as reference

            return reference(self.model, state, control, out)
        kin = kinematics_of(self.model, control)
        fext, has = self._fext(control)
        self._drags(control)
        self._stage(MODE_FORCES, 0.0, x, v, v, state.extending, state.relax_scale, kin.rest, kin.velocity, fext, has,
                    self._mx, self._mv, self._mext, self._msc, out, banded=False)  # fmt: skip
        return out

    def step(self, scheme: str, state_in, state_out, control, dt: float) -> StepResult:
        """One fused step of ``scheme`` (one of :data:`EXPLICIT_SCHEMES`) from ``state_in``
        into ``state_out`` (States; x, v, extending, relax_scale written, t left alone),
        under ``control`` (loads, drags, kinematics; None: none, the model's kinematics),
        ``dt`` (time).

        FALLBACK for another scheme, a custom law or arrays that are not C-ordered float64
        (the kernels take flat views); NONFINITE when the result holds inf / NaN. With an
        automatic thread choice (``self.choice.timing``) the step is timed and reported to
        it, which picks the serial or parallel passes of the next step.
        """
        ch = self.choice
        if not ch.timing:
            return self._step(scheme, state_in, state_out, control, dt)
        # only a variant's first step in this kernel can compile (or load) it: counting the
        # specialisations every step would cost a tenth of a small step
        first = self._par not in self._ran
        before = _compiled_count() if first else 0
        t0 = time.perf_counter()
        res = self._step(scheme, state_in, state_out, control, dt)
        elapsed = time.perf_counter() - t0
        # not a step time: a call that compiled (or loaded) a kernel, or the kernel's first step
        # (page faults on its fresh buffers: several times a warm step)
        cold = not self._ran or (first and _compiled_count() != before)
        self._ran.add(self._par)
        ch.record(self._par, elapsed, compiled=cold)
        self._par = ch.parallel_next()
        return res

    def _step(self, scheme, state_in, state_out, control, dt):
        inputs = self._inputs(scheme, state_in, state_out, control)
        if isinstance(inputs, StepResult):
            return inputs
        return self._run(dt, state_in, state_out, *inputs)

    def steps(self, scheme: str, a, b, control, dt: float, count: int,
              deadline: float = math.inf) -> tuple[int, StepResult] | None:
        """Up to ``count`` steps of ``scheme`` from State ``a``, alternating between ``a``
        and ``b`` (a -> b -> a ...; x, v, extending, relax_scale written and t advanced by
        ``dt`` each step), the same, bit for bit, as ``count`` calls of :meth:`step` with
        the per-call work (the checks, kinematics, external forces, the drags' packing) done
        once for all of them: a frame's substeps share one Control. Stops, between steps,
        once ``time.perf_counter()`` passes ``deadline``, and at a step that is not OK.

        Returns (done, result): ``done`` steps completed (the newest state is ``b`` when
        ``done`` is odd, else ``a``); ``result`` the last step's: OK, NONFINITE (that
        step's output, the other State, holds inf / NaN) or FALLBACK before any step. None
        when the thread choice is timing steps (each is timed alone: step one at a time).
        """
        if self.choice.timing:
            return None
        inputs = self._inputs(scheme, a, b, control)
        if isinstance(inputs, StepResult):
            return 0, inputs
        if not self._par and self._fused_ready():
            return self._serial_steps(a, b, dt, count, deadline, *inputs)
        src, dst, t = a, b, a.t
        done, res = 0, _OK_EVALS[1]
        while done < count:
            res = self._run(dt, src, dst, *inputs)
            if res.status != StepResult.OK:
                break
            t += dt
            dst.t = t
            src, dst = dst, src
            done += 1
            if done < count and time.perf_counter() > deadline:
                break
        if not self._par and self.fuse and done:  # this call's passes are compiled: now the fused ones
            FUSED.start(self._packed_type, lambda: self._compile_fused(a, b, *inputs))
        return done, res

    def _fused_ready(self) -> bool:
        """Whether :meth:`steps` runs the serial substeps as one compiled call (compiled or
        loaded in this process: :class:`~tissue.physics.fast.fused.FusedCompile`)."""
        if not self._fused and self.fuse:
            if self._packed_type is None:
                self._packed_type = typeof(self._pack)
            self._fused = FUSED.ready(self._packed_type)
        return self._fused and self.fuse

    def compile_fused(self, scheme: str, a, b) -> bool:
        """Compile (or load) the fused substeps for steps of ``scheme`` between the States
        ``a`` and ``b`` with no control, now, on this thread (:func:`warmup`, tests; a kernel
        otherwise starts it on a thread of its own). True when :meth:`steps` runs them."""
        inputs = self._inputs(scheme, a, b, None)
        if isinstance(inputs, StepResult):
            return False
        self._compile_fused(a, b, *inputs)
        return self._fused_ready()

    def _compile_fused(self, a, b, mode, *kin) -> None:
        """A fused call of no step (it touches no array): compiles or loads the code for these
        arguments' types (:meth:`_inputs`' of a step a -> b)."""
        self._fused_call(a, b, mode, 0.0, 0, *kin)

    def _fused_call(self, src, dst, mode, dt, k, rest, vel, fext, has) -> tuple[int, int]:
        return serial_steps(self._pack, self._lat, self._gen, self._ndrag > 0, mode, dt, k, src.x, src.v,
                            src.extending, src.relax_scale, dst.x, dst.v, dst.extending, dst.relax_scale, self._F,
                            self._no_buf, rest, vel, fext, has, self._mx, self._mv, self._mext, self._msc,
                            self._a0)  # fmt: skip

    def _serial_steps(self, a, b, dt, count, deadline, mode, *kin):
        """:meth:`steps` on the serial passes as fused calls of several steps each
        (:func:`~tissue.physics.fast.fused.chunked_steps`)."""
        done, nbad, dst, self._step_s = chunked_steps(
            lambda src, out, k: self._fused_call(src, out, mode, dt, k, *kin), a, b, dt, count, deadline,
            self._step_s)  # fmt: skip
        return done, _outcome(nbad, dst, 2 if mode == MODE_VERLET1 else 1)

    def _inputs(self, scheme, state_in, state_out, control):
        """What an explicit step of ``scheme`` needs besides its states, (mode, anchors (N, 3),
        anchor velocities (N, 3), external forces (N, 3) float64, whether there are any),
        with the drags of ``control`` packed; a FALLBACK StepResult when the fused step does
        not apply."""
        mode = _SCHEME_MODE.get(scheme)
        if mode is None:
            return StepResult(StepResult.FALLBACK, reason=f"scheme {scheme!r} has no fused step")
        if self.model.revision != self._revision:
            self._sync()
        if not self.supported:
            return StepResult(StepResult.FALLBACK, reason="a custom stiffness law")
        if not _c_contiguous(state_in.x, state_in.v, state_out.x, state_out.v):
            return StepResult(StepResult.FALLBACK, reason="arrays not C-ordered float64")
        kin = kinematics_of(self.model, control)
        fext, has = self._fext(control)
        self._drags(control)
        return mode, kin.rest, kin.velocity, fext, has

    def _run(self, dt, state_in, state_out, mode, rest, vel, fext, has) -> StepResult:
        """One explicit step from :meth:`_inputs`' inputs (t left alone)."""
        stage, ext, sc, a0 = self._stage, state_in.extending, state_in.relax_scale, self._a0
        x, v, xo, vo = state_in.x, state_in.v, state_out.x, state_out.v
        if mode != MODE_VERLET1:
            nbad = stage(mode, dt, x, v, v, ext, sc, rest, vel, fext, has, xo, vo, state_out.extending,
                         state_out.relax_scale, a0)  # fmt: skip
            return _outcome(nbad, state_out, 1)
        mx, mv = self._mx, self._mv  # verlet: the predicted state, then the forces there
        stage(MODE_VERLET1, dt, x, v, v, ext, sc, rest, vel, fext, has, mx, mv, self._mext, self._msc, a0)
        nbad = stage(MODE_VERLET2, dt, mx, mv, v, ext, sc, rest, vel, fext, has, xo, vo, state_out.extending,
                     state_out.relax_scale, a0)  # fmt: skip
        return _outcome(nbad, state_out, 2)

    # ------------------------------------------------------------------ implicit
    def implicit_step(self, state_in, state_out, control, dt: float, *, cg_rtol: float,
                      cg_maxiter: int | None = None, definite: bool = True) -> StepResult:  # fmt: skip
        """One linearised backward-Euler step solved matrix-free by Jacobi-preconditioned CG
        (see :mod:`tissue.physics.fast.implicit`), the reference's CG settings passed in:
        ``cg_rtol`` (relative residual), ``cg_maxiter`` (None: 30 N iterations) and
        ``definite`` (clamp the compressive terms of K). ``iterations`` of the result: CG
        iterations. FALLBACK when CG does not converge, a law is custom or the arrays are
        not C-ordered float64 (the caller's reference then solves, with its direct-solve
        fallback).
        """
        s, out = state_in, state_out
        if self.model.revision != self._revision:
            self._sync()
        if not self.supported:
            return StepResult(StepResult.FALLBACK, reason="a custom stiffness law")
        if not _c_contiguous(s.x, s.v, out.x, out.v):
            return StepResult(StepResult.FALLBACK, reason="arrays not C-ordered float64")
        m, p, a = self.model, self._pack, self._arr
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
        F = self.forces(s, control, out=w["r"].copy())
        kin = kinematics_of(m, control)
        sc = s.relax_scale
        # -K v of the right-hand side: the particle blocks (virtual springs, drags; dt = 1,
        # no damping) here, the springs' part while their system blocks are built below
        Dk = w["Dk"]
        Dk[:] = 0.0
        if a["virtual_on"]:
            _implicit_diag_virtual(p, s.x, kin.rest, s.extending, sc, 0.0, 1.0, Dk)
        drags = drag_blocks(s.x, s.v, () if control is None else control.all_drags())
        for idx, Dk6, _Dc6 in drags:
            np.add.at(Dk, idx, Dk6)
        kv = w["kv"]
        _amul_full(s.v, self._no_pairs, self._no_blocks, Dk, self._zero_mass, kv)  # kv = Dk v
        # system blocks: A = M + Lap(dt c ee^T + dt^2 J) + diag(dt^2 Kv + dt (cv + gamma m))
        Bs, Dg = w["Bs"], w["Dg"]
        _implicit_blocks(p, s.x, s.v, dt, bool(definite), Bs, kv)
        rhs = F - dt * kv  # F + dt K v (kv = -K v)
        Dg[:] = 0.0
        if a["virtual_on"]:
            _implicit_diag_virtual(p, s.x, kin.rest, s.extending, sc, a["cvirt"], dt, Dg)
        for idx, Dk6, Dc6 in drags:
            np.add.at(Dg, idx, (dt * dt) * Dk6 + dt * Dc6)
        if m.global_damping:
            gm = dt * m.global_damping * m.mass
            Dg[:, 0] += gm
            Dg[:, 1] += gm
            Dg[:, 2] += gm
        maxiter = int(cg_maxiter) if cg_maxiter else 10 * 3 * n
        iters = _implicit_solve(p, s.v, rhs, kin.velocity, dt, float(cg_rtol), maxiter, Bs, Dg, w["dv"], w["r"],
                                w["z"], w["p"], w["ap"], w["diag"])  # fmt: skip
        if iters < 0:
            return StepResult(StepResult.FALLBACK, evaluations=1, reason="CG did not converge")
        nbad = _implicit_finish(p, s.x, s.v, w["dv"], dt, kin.rest, kin.velocity, s.extending, sc, out.x, out.v,
                                out.extending, out.relax_scale)  # fmt: skip
        return _outcome(nbad, out, 1, iters)
