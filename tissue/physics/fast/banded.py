"""Parallel step of the compiled backend in one region: each thread sweeps its band of
lattice rows through the spring pass and then integrates the rows only its own springs
reach; the rows along the band boundaries are integrated after the region.

The equations are those of the two passes (:func:`tissue.physics.fast.springs._lattice_rows`,
:func:`tissue.physics.fast.particles._particle_loop`); only the order of the work changes.
Band t holds lattice rows ``r0 = t P // T`` .. ``r1 = (t + 1) P // T``; its springs (a end in
those rows) reach rows ``r0 - reach .. r1 - 1 + reach`` (``reach`` = max |di| of the lattice
blocks) and scatter into its private accumulator (``out`` for t = 0, else ``buf[t - 1]``,
both (3, N)). Rows ``r0 + reach .. r1 - reach`` (all of them up to the lattice edge for the
first and last bands) get forces from band t's springs only, so thread t integrates them
right after its springs, reading its own accumulator; the ``2 reach`` rows around each
boundary sum every accumulator and are integrated serially after the region. One fork /
join per step instead of two (spring pass, particle pass), and the private buffers are
summed only over the boundary rows. Other bands' springs never read rows a thread
integrates, so an output state sharing memory with the input is fine.

Drag forces go into ``p.F`` before the call: thread t > 0 adds ``p.F``'s entries of its
rows to its own accumulator (the particle loop's ``buf`` argument) and zeroes them.

The step compiles ``springs._lattice_rows`` and ``particles._particle_pass_serial`` into
itself: numba's cache checks only this file's timestamp, so after editing those touch this
file (or clear ``__pycache__``), as :mod:`tissue.jit` says.
"""

from __future__ import annotations

import numpy as np

from tissue.jit import JIT, njit, prange
from tissue.physics.fast.particles import _particle_pass_serial
from tissue.physics.fast.springs import _lattice_rows


def band_rows(P: int, T: int, reach: int) -> bool:
    """True when every one of T bands of a P-row lattice has an interior row (at least
    ``2 reach + 1`` rows), so the banded step applies."""
    return T > 1 and P // T >= 2 * reach + 1


@njit(**JIT, parallel=True)
def _banded_step(p, mode, dt, x, v, v0, ext_in, sc_in, anchors, anchor_v, fext, has_fext, x_out, v_out, ext_out,
                 sc_out, a_out):  # fmt: skip
    """One stage (``mode`` of the particle loop) of a lattice model on T = len(p.buf) + 1
    threads; returns the non-finite count.

    p: the packed model (its lattice blocks, the per-band rings p.PXS / p.PVS (T, 3, R Q),
    p.rows (T, 3, Q) scratch, the accumulators p.F (3, N) and p.buf (T - 1, 3, N): zero on
    entry except the drag forces in p.F, zero again on return). The other arguments: those
    of the particle loop (x, v, v0, x_out, v_out, anchors, anchor_v, fext, a_out (N, 3)
    float64; ext_in, ext_out (N,) bool; sc_in, sc_out (N,) float64; dt time), as
    ``FastKernel._stage`` passes them."""
    out, buf, XS, VS, rows, no_buf = p.F, p.buf, p.PXS, p.PVS, p.rows, p.no_buf
    reach = p.reach
    Q = p.Q
    T = buf.shape[0] + 1
    n = len(x)
    P = n // Q
    nb = np.zeros(T, np.int64)
    out_list = out.reshape((1, 3, n))
    for t in prange(T):
        r0 = t * P // T
        r1 = (t + 1) * P // T
        acc = out if t == 0 else buf[t - 1]
        _lattice_rows(p, r0, r1, x, v, XS[t], VS[t], acc, rows[t])
        lo = 0 if t == 0 else r0 + reach
        hi = P if t == T - 1 else r1 - reach
        extra = no_buf if t == 0 else out_list
        nb[t] = _particle_pass_serial(p, lo * Q, hi * Q, mode, dt, x, v, v0, acc, extra, anchors, anchor_v, ext_in,
                                      sc_in, fext, has_fext, x_out, v_out, ext_out, sc_out, a_out)  # fmt: skip
    nbad = 0
    for t in range(T):
        nbad += nb[t]
    for t in range(1, T):
        r = t * P // T
        nbad += _particle_pass_serial(p, (r - reach) * Q, (r + reach) * Q, mode, dt, x, v, v0, out, buf, anchors,
                                      anchor_v, ext_in, sc_in, fext, has_fext, x_out, v_out, ext_out, sc_out,
                                      a_out)  # fmt: skip
    return nbad
