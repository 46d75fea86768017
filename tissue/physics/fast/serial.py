"""A frame's explicit substeps on the serial passes as one compiled call.

A 16 x 16 lattice's stage costs ~25 us in the compiled passes and ~10 us in their Python
dispatch (about 20 arguments unboxed per pass, three passes a stage); each pass also
releases and takes back the GIL, which a server with a session per tab pays as a wait for
the other sessions' threads at every pass. :func:`serial_steps` runs ``count`` steps
(each: the lattice, segment and drag passes into the accumulator, then the particle pass)
in one call: one dispatch and one GIL hand-over a call instead of ~50 a frame. The results
are bit for bit those of the per-stage dispatch of :meth:`FastKernel._stage` (same passes,
same order; tests/physics/test_fast.py compares them).

numba compiles the passes again into this function: ~14 s per precision on a 2-core machine
the first time (then cached like every kernel, loaded in ~0.1 s), three times what the first
frame's own passes take. So a kernel never waits for it: it steps a stage at a time until
:class:`~tissue.physics.fast.fused.FusedCompile` has compiled it on a background thread,
started once a kernel has stepped (its own passes are ready then). This module holds the
compiled code only: numba checks a cache against its own file's timestamp, so editing the
Python around it does not recompile it, and after editing
:mod:`~tissue.physics.fast.springs` or :mod:`~tissue.physics.fast.particles` clear
``tissue/physics/fast/__pycache__`` (``find tissue -name '*.nbi' -delete``).
"""

from __future__ import annotations

from tissue.jit import JIT, njit
from tissue.physics.fast.particles import (
    MODE_VERLET1,
    MODE_VERLET2,
    _drag_pass,
    _particle_pass_serial,
)
from tissue.physics.fast.springs import _lattice_pass_serial, _spring_pass_serial


@njit(**JIT)
def _serial_stage(p, lat, gen, drag, mode, dt, x, v, v0, F, no_buf, ext_in, sc_in, anchors, anchor_v, fext,
                  has_fext, x_out, v_out, ext_out, sc_out, a_out):  # fmt: skip
    """One stage on the serial passes, as :meth:`FastKernel._stage` runs it; returns the
    non-finite count."""
    if lat:
        _lattice_pass_serial(p, x, v, F)
    if gen:
        _spring_pass_serial(p, x, v, F)
    if drag:
        _drag_pass(p, x, v, F)
    return _particle_pass_serial(p, 0, len(x), mode, dt, x, v, v0, F, no_buf, anchors, anchor_v, ext_in, sc_in,
                                 fext, has_fext, x_out, v_out, ext_out, sc_out, a_out)  # fmt: skip


@njit(**JIT)
def serial_steps(p, lat, gen, drag, mode, dt, count, xa, va, ea, sa, xb, vb, eb, sb, F, no_buf, anchors, anchor_v,
                 fext, has_fext, mx, mv, mext, msc, a0):  # fmt: skip
    """Up to ``count`` explicit steps of ``dt`` (time) from state a into b, then b into a,
    and so on; stops at the first step whose output holds a non-finite value.

    p: the packed model; lat, gen, drag: which spring passes run (lattice blocks, generic
    segments, drags); mode: the particle pass's mode of the scheme's first stage (Verlet:
    stage 1, then stage 2 on the predicted state mx, mv, mext, msc). States: x, v (N, 3)
    float64, extending (N,) bool, relax_scale (N,) float64, C-ordered; F (3, N) float64 the
    accumulator, a0 (N, 3) float64 the Verlet acceleration; anchors, anchor_v (N, 3) float64
    the kinematics, fext (N, 3) float64 read when has_fext.

    Returns (done, nbad): the steps completed, and the non-finite count of the step that
    failed (0 when all ``count`` steps were done); that step's output is the state a step
    ``done`` would write (b when ``done`` is even, else a)."""
    done = 0
    for _ in range(count):
        if mode != MODE_VERLET1:
            nbad = _serial_stage(p, lat, gen, drag, mode, dt, xa, va, va, F, no_buf, ea, sa, anchors, anchor_v,
                                 fext, has_fext, xb, vb, eb, sb, a0)  # fmt: skip
        else:
            _serial_stage(p, lat, gen, drag, MODE_VERLET1, dt, xa, va, va, F, no_buf, ea, sa, anchors, anchor_v,
                          fext, has_fext, mx, mv, mext, msc, a0)  # fmt: skip
            nbad = _serial_stage(p, lat, gen, drag, MODE_VERLET2, dt, mx, mv, va, F, no_buf, ea, sa, anchors,
                                 anchor_v, fext, has_fext, xb, vb, eb, sb, a0)  # fmt: skip
        if nbad:
            return done, nbad
        done += 1
        xa, xb = xb, xa
        va, vb = vb, va
        ea, eb = eb, ea
        sa, sb = sb, sa
    return done, 0
