"""Compiled (numba) backend of the force sum and the integrators (issue 5).

The NumPy code in :mod:`tissue.physics.forces` / :mod:`tissue.physics.integrators`
is the REFERENCE; this module computes the same quantities with numba kernels
(``@njit(**_JIT)``: cached, no fast-math, NumPy's error model) and is tested equal
to it to 1e-12 (relative) for every law, the virtual springs (creep / relaxation),
damping, fixed particles and drags, on both spring layouts (tests/physics/test_fast.py).

Design (chosen by measurement, see ``tissue bench``):

* springs, lattice layout (every linear or dynamic family whose springs are
  exactly ``family_pairs(shape, name)``: the usual case, e.g. corners fixed): the
  springs of one lattice offset (di, dj) form a block whose row i joins two
  contiguous particle ranges, so no index arrays are read. Positions and
  velocities are copied to SoA rows (x, y, z apart) just before a row is
  first needed; a block row's forces are computed by a loop without calls,
  views or data-dependent branches, with unsigned indices, which LLVM
  vectorizes (AVX2 ``vsqrtpd`` / ``vdivpd``), then added to the a-row and
  subtracted from the b-row of the SoA force accumulator. All blocks are swept
  row by row, so the rows in use stay in cache. ``tissue bench`` runs the
  index-pair kernel on the same models (``numba-pairs`` rows) for comparison.
* springs, generic layout (the exponential law, whose expm1 call keeps a loop
  scalar; springs skipped between fixed particles; hand-made spring sets): ONE
  pass over the flat :class:`~tissue.physics.model.SpringSet` (uint32 pairs),
  computing each spring once and scattering ``+g e`` / ``-g e`` to its two
  ends; the law is constant over a segment (one family).
* parallel variants (``prange``): lattice row bands, or contiguous spring
  chunks; band / chunk 0 scatters into the force buffer and t > 0 into a
  private buffer ``buf[t-1]`` (privatised scatter, no atomics, no colouring);
  the particle pass adds and re-zeroes the private buffers.
* particles: one pass in chunks of _CHUNK particles, each in three short
  loops: total force (gravity, the virtual body spring with its creep / relax
  law chosen by a select, the global damping, external forces); the
  integration stage (explicit / symplectic / Verlet), fixed particles and the
  finiteness test; the virtual springs' direction flags and relaxation
  factors (computed branch-free: the direction of a particle is
  unpredictable). A whole explicit step is two passes over memory.
* drags: a short serial pass over the (few) grabbed particles, any number of
  drags (``Control.drag`` and ``Control.drags``).
* implicit Euler: matrix-free. Per step the 3x3 spring blocks
  ``B_s = dt c e e^T + dt^2 J_s`` (J_s = f' e e^T + max(g/l, 0)(I - e e^T),
  the ``definite=True`` linearisation of the NumPy reference) and the diagonal
  particle blocks are computed once; Jacobi-preconditioned CG then applies
  ``A p = M p + sum_s ...`` spring by spring. Same equations, tolerance and
  start vector as the reference's CG.

Threads: numba's default thread count (2 here). The parallel kernels are
used only above :data:`PARALLEL_MIN_SPRINGS` springs (below it the thread
hand-off costs more than it saves; measured by ``tissue bench``).

Use it through ``make_integrator(name, model, backend="auto" | "numba" | "numpy")``
or directly: :func:`compute_forces` (same signature as the reference) and
:class:`FastKernel`.
"""

from __future__ import annotations

import math
import os
import types

import numpy as np

from tissue.errors import ParameterError
from tissue.physics.stability import SimulationDiverged

try:  # numba is a dependency, but keep the NumPy reference usable without it
    import numba
    from numba import njit, prange

    NUMBA_AVAILABLE = True
except ImportError:  # pragma: no cover - exercised only without numba
    numba = None
    NUMBA_AVAILABLE = False

    def njit(*args, **kwargs):  # type: ignore[no-redef]
        if args and callable(args[0]):
            return args[0]
        return lambda f: f

    prange = range

__all__ = [
    "BACKENDS",
    "NUMBA_AVAILABLE",
    "PARALLEL_MIN_SPRINGS",
    "FastKernel",
    "attach",
    "compute_forces",
    "kernel_for",
    "resolve_backend",
    "warmup",
]

#: backend names accepted by make_integrator(..., backend=...)
BACKENDS = ("auto", "numpy", "numba")

#: springs above which the prange kernels are used by default. Measured with ``tissue bench``
#: on the shared 2-core machines: under load (load average 5-7 from other jobs) a prange
#: region costs ~10 ms of thread hand-off (12 ms per step at N = 16..64 against 0.04-0.6 ms
#: serial); idle, the 2-thread lattice kernel was 0.8-1.2x the serial time at N = 64..128
#: and 0.7-0.95x at N = 256, depending on the run. So the default is serial everywhere; pass
#: ``FastKernel(model, parallel=True)`` on an idle multi-core machine (bench reports both).
PARALLEL_MIN_SPRINGS = 10**12

#: integrator names the fused kernel implements
FUSED_SCHEMES = ("explicit", "symplectic", "verlet", "implicit")

_TINY = 1e-300

#: numba options of every kernel: cached, no fast-math (IEEE results, comparable to the
#: reference), NumPy's error model (x / 0 gives inf / NaN like the reference instead of a
#: ZeroDivisionError check: no branch per division, so loops can vectorize)
_JIT = {"cache": True, "fastmath": False, "error_model": "numpy"}

_MODE_FORCES, _MODE_EXPLICIT, _MODE_SYMPLECTIC, _MODE_VERLET1, _MODE_VERLET2 = 0, 1, 2, 3, 4
_SCHEME_MODE = {"explicit": _MODE_EXPLICIT, "symplectic": _MODE_SYMPLECTIC}


def resolve_backend(backend: str = "auto") -> str:
    """``"auto"`` -> ``"numba"`` when numba imports, else ``"numpy"``; validates the name.

    The environment variable ``TISSUE_BACKEND`` (``numpy`` | ``numba``) overrides ``"auto"``
    (e.g. to run a whole application on the reference path).
    """
    if backend not in BACKENDS:
        raise ParameterError(f"backend: expected one of {list(BACKENDS)}, got {backend!r}")
    if backend == "auto":
        env = os.environ.get("TISSUE_BACKEND", "").strip().lower()
        if env in ("numpy", "numba"):
            return resolve_backend(env)
        return "numba" if NUMBA_AVAILABLE else "numpy"
    if backend == "numba" and not NUMBA_AVAILABLE:
        raise ParameterError("backend: 'numba' requested but numba is not importable; use 'numpy'")
    return backend


# ---------------------------------------------------------------------------
# kernels
# ---------------------------------------------------------------------------


@njit(**_JIT)
def _law(code, dl, k, h):
    """Scalar law force f(dl; k, h): 0 linear, 1 dynamic, 2 exponential (see laws.py)."""
    if code == 0:
        return k * dl
    if code == 1:
        return (k + h * abs(dl)) * dl
    a = abs(dl)
    val = a if h == 0.0 else math.expm1(h * a) / h
    sgn = 1.0 if dl > 0.0 else (-1.0 if dl < 0.0 else 0.0)
    return sgn * k * val


@njit(**_JIT)
def _law_derivative(code, dl, k, h):
    """df/ddl of :func:`_law`."""
    if code == 0:
        return k
    if code == 1:
        return k + 2.0 * h * abs(dl)
    return k * math.exp(h * abs(dl))


@njit(**_JIT)
def _unit(d0, d1, d2):
    """``(l, 1/l, e0, e1, e2)`` of the vector d (length): its norm, inverse norm and unit
    direction ``e = d / l``; ``1/l`` and e are 0 for l <= 1e-300 (coincident ends: no
    direction, no force). Scalars only (inlined; loops calling it still vectorize)."""
    ln = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    inv = 1.0 / ln if ln > _TINY else 0.0
    return ln, inv, d0 * inv, d1 * inv, d2 * inv


@njit(**_JIT)
def _springs_range(lo, hi, code, x, v, pairs, rest, k, c, h, out):
    """Scatter the forces of springs lo..hi-1 (one law ``code``) into out (3, N) float64 (SoA).

    x, v (N, 3) float64; pairs (S, 2) uint32 (unsigned: no negative-index wrap-around code).
    Spring force on a: ``g e`` with ``g = f(l - rest) + c (v_b - v_a).e``, ``e = (x_b - x_a)/l``.
    """
    for s in range(lo, hi):
        a = pairs[s, 0]
        b = pairs[s, 1]
        d0 = x[b, 0] - x[a, 0]
        d1 = x[b, 1] - x[a, 1]
        d2 = x[b, 2] - x[a, 2]
        ln, inv, e0, e1, e2 = _unit(d0, d1, d2)
        g = _law(code, ln - rest[s], k[s], h[s])
        cs = c[s]
        if cs != 0.0:
            g += cs * ((v[b, 0] - v[a, 0]) * e0 + (v[b, 1] - v[a, 1]) * e1 + (v[b, 2] - v[a, 2]) * e2)
        f0 = g * e0
        f1 = g * e1
        f2 = g * e2
        out[0, a] += f0
        out[1, a] += f1
        out[2, a] += f2
        out[0, b] -= f0
        out[1, b] -= f1
        out[2, b] -= f2


@njit(**_JIT)
def _spring_pass_serial(x, v, pairs, rest, k, c, h, seg_lo, seg_hi, seg_code, out):
    for q in range(len(seg_lo)):
        _springs_range(seg_lo[q], seg_hi[q], seg_code[q], x, v, pairs, rest, k, c, h, out)


@njit(**_JIT, parallel=True)
def _spring_pass_parallel(x, v, pairs, rest, k, c, h, seg_lo, seg_hi, seg_code, out, buf):
    T = buf.shape[0] + 1
    S = len(pairs)
    for t in prange(T):
        c0 = t * S // T
        c1 = (t + 1) * S // T
        target = out if t == 0 else buf[t - 1]
        for q in range(len(seg_lo)):
            lo = max(seg_lo[q], c0)
            hi = min(seg_hi[q], c1)
            if lo < hi:
                _springs_range(lo, hi, seg_code[q], x, v, pairs, rest, k, c, h, target)


# ----------------------------------------------------------------- lattice (stencil) springs


@njit(**_JIT)
def _transpose_rows(x, v, XS, VS, lo, hi):
    """XS[:, q] = x[q], VS[:, q] = v[q] for particles lo..hi-1 (x, v (N, 3); XS, VS (3, N))."""
    for q in range(lo, hi):
        XS[0, q] = x[q, 0]
        XS[1, q] = x[q, 1]
        XS[2, q] = x[q, 2]
        VS[0, q] = v[q, 0]
        VS[1, q] = v[q, 1]
        VS[2, q] = v[q, 2]


@njit(**_JIT)
def _lattice_rows(r0, r1, Q, blocks, reach, x, v, XS, VS, rest, k, c, h, out, row, lazy):
    """Scatter the springs whose a end lies in lattice rows r0..r1-1 into out (3, N) float64.

    blocks (B, 8) int64 rows ``(di, dj, i0, i1, j0, j1, base, code)``: the springs
    ``(i, j) - (i + di, j + dj)`` for i0 <= i < i1, j0 <= j < j1 are stored row-major
    from index ``base`` (the layout of ``model.family_pairs``), so a block row is W = j1 - j0
    consecutive springs joining two contiguous particle ranges: no index arrays are read.
    Laws 0 (linear) and 1 (dynamic) only. Per block row, the forces on the a ends go to
    row (3, Q) scratch by a loop without data-dependent branches (same equation as
    :func:`_springs_range`; unsigned indices, so LLVM vectorizes it: vsqrtpd / vdivpd),
    then are added to the a range and subtracted from the b range of out. All blocks are
    swept row by row (rows i - reach .. i + reach stay in cache). XS, VS (3, N): SoA
    copies of x, v (N, 3); with ``lazy`` the rows are copied here just before they are
    first needed (``reach`` = max |di|), else the caller has filled them. No array views
    and no calls with array arguments in the loops (numba reference-counts each of them).
    """
    P = len(x) // Q
    done = 0
    for i in range(r0, r1):
        if lazy:
            need = min(P, i + reach + 1)
            if need > done:
                _transpose_rows(x, v, XS, VS, done * Q, need * Q)
                done = need
        for r in range(len(blocks)):
            di = blocks[r, 0]
            i0 = blocks[r, 2]
            i1 = blocks[r, 3]
            if i < i0 or i >= i1:
                continue
            j0 = blocks[r, 4]
            W = np.uint64(blocks[r, 5] - j0)
            s0 = np.uint64(blocks[r, 6] + (i - i0) * (blocks[r, 5] - j0))
            a0 = np.uint64(i * Q + j0)
            b0 = np.uint64((i + di) * Q + j0 + blocks[r, 1])
            hm = 1.0 if blocks[r, 7] == 1 else 0.0  # linear: (k + 0 |dl|) dl == k dl
            for jj in range(W):
                a = a0 + jj
                b = b0 + jj
                s = s0 + jj
                d0 = XS[0, b] - XS[0, a]
                d1 = XS[1, b] - XS[1, a]
                d2 = XS[2, b] - XS[2, a]
                ln, inv, e0, e1, e2 = _unit(d0, d1, d2)
                dl = ln - rest[s]
                g = (k[s] + hm * h[s] * abs(dl)) * dl
                cj = c[s]
                dmp = cj * ((VS[0, b] - VS[0, a]) * e0 + (VS[1, b] - VS[1, a]) * e1 + (VS[2, b] - VS[2, a]) * e2)
                g += dmp if cj != 0.0 else 0.0
                row[0, jj] = g * e0
                row[1, jj] = g * e1
                row[2, jj] = g * e2
            for cc in range(3):
                for jj in range(W):
                    out[cc, a0 + jj] += row[cc, jj]
                for jj in range(W):
                    out[cc, b0 + jj] -= row[cc, jj]


@njit(**_JIT)
def _lattice_pass_serial(Q, blocks, reach, x, v, XS, VS, rest, k, c, h, out, rows):
    _lattice_rows(0, len(x) // Q, Q, blocks, reach, x, v, XS, VS, rest, k, c, h, out, rows[0], True)


@njit(**_JIT, parallel=True)
def _lattice_pass_parallel(Q, blocks, reach, x, v, XS, VS, rest, k, c, h, out, buf, rows):
    """Row bands in parallel: band 0 into out, band t > 0 into buf[t - 1] (privatised scatter)."""
    n = len(x)
    T = buf.shape[0] + 1
    for t in prange(T):
        _transpose_rows(x, v, XS, VS, t * n // T, (t + 1) * n // T)
    P = n // Q
    for t in prange(T):
        target = out if t == 0 else buf[t - 1]
        _lattice_rows(t * P // T, (t + 1) * P // T, Q, blocks, reach, x, v, XS, VS, rest, k, c, h,
                      target, rows[t], False)  # fmt: skip


@njit(**_JIT)
def _switch_scale(d0, d1, d2, c1, c2, c3, r1, r2, r3, inv_eps):
    """``phi_creep(l) / phi_relax(l)`` at an extend -> shorten switch (1 where phi_relax = 0).

    (d0, d1, d2): offset from the anchor (length), l its norm; ``phi(l) = h1 l^2 + h2 l +
    h3 ramp(l / eps)`` (laws.virtual_magnitude) with the creep (c1, c2, c3) and relax
    (r1, r2, r3) coefficients; the ramp ``s^2 (3 - 2 s)``, s = min(l / eps, 1), is shared.
    Scalars only (no array arguments: no reference counting in the particle loop).
    """
    ln = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    s = ln * inv_eps
    sc = s if s < 1.0 else 1.0
    ramp = sc * sc * (3.0 - 2.0 * sc)
    pc = c1 * ln * ln + c2 * ln + c3 * ramp
    pr = r1 * ln * ln + r2 * ln + r3 * ramp
    return pc / pr if pr > _TINY else 1.0


@njit(**_JIT)
def _direction_update(prev, sco, sd, q0, q1, q2, continuous, cr1, cr2, cr3, rl1, rl2, rl3, inv_eps):
    """``(flag, relaxation factor)`` of one virtual spring after a step, as
    forces.update_directions / relax_scales: extending where ``sd = (v - v_anchor).(x -
    anchor)`` > 0, shortening where < 0, unchanged at 0; with ``continuous`` an extend ->
    shorten switch gets ``phi_creep(l) / phi_relax(l)`` (:func:`_switch_scale`, offset
    (q0, q1, q2)), shorten -> extend gets 1, otherwise ``sco`` stays. Integer flags and
    selects, no branches (a particle's direction is unpredictable); scalars only.
    """
    pv = np.int64(prev)
    nw = np.int64(sd > 0.0) | (pv & np.int64(not sd < 0.0))
    if continuous:
        sw = _switch_scale(q0, q1, q2, cr1, cr2, cr3, rl1, rl2, rl3, inv_eps)
        sco = sw if (pv & (1 - nw)) != 0 else sco
        sco = 1.0 if (nw & (1 - pv)) != 0 else sco
    return nw != 0, sco


@njit(**_JIT)
def _drag_pass(x, v, idx, w, offs, did, targets, stiff, damp, maxf, out):
    """Add every drag entry q to out (3, N): f = w r min(1, max_force/|r|), r = k (target + off - x) - c v."""
    for q in range(len(idx)):
        i = idx[q]
        j = did[q]
        r0 = stiff[j] * (targets[j, 0] + offs[q, 0] - x[i, 0])
        r1 = stiff[j] * (targets[j, 1] + offs[q, 1] - x[i, 1])
        r2 = stiff[j] * (targets[j, 2] + offs[q, 2] - x[i, 2])
        if damp[j] != 0.0:
            r0 -= damp[j] * v[i, 0]
            r1 -= damp[j] * v[i, 1]
            r2 -= damp[j] * v[i, 2]
        n = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
        scale = maxf[j] / n if n > maxf[j] else 1.0
        ws = w[q] * scale
        out[0, i] += ws * r0
        out[1, i] += ws * r1
        out[2, i] += ws * r2


#: particles per chunk of the particle pass (both phases of a chunk run while it is in L1)
_CHUNK = 256


def _particle_loop(mode, dt, x, v, v0, F, buf, a0, mass, inv_mass, fixed, gravity, use_gravity,
                   anchors, anchor_v, ext_in, sc_in, virtual_on, continuous, creep, relax, eps, cvirt,
                   gamma, fext, has_fext, x_out, v_out, ext_out, sc_out, a_out):  # fmt: skip
    """Per particle i: total force, then (mode > 0) one integration stage; returns the non-finite count.

    mode 0 forces only (into a_out); 1 explicit; 2 symplectic; 3 Verlet stage 1 (a0 -> a_out,
    predicted state -> x_out, v_out); 4 Verlet stage 2 (forces at the predicted state x, v;
    v' = v0 + dt/2 (a0 + a1), x' = x). Virtual springs: creep law where ext_in, else
    sc_in * relax; after the stage (mode != 3) the direction flag and, with ``continuous``,
    the relaxation factor are updated as forces.update_directions / relax_scales do.

    F (3, N) float64: the spring and drag forces (SoA), re-zeroed here as they are read, as
    are the parallel scatter's private buffers buf (T - 1, 3, N). x, v, ... (N, 3) float64,
    C-ordered (read through flat views). The particles go in chunks of _CHUNK, each in
    three short loops: (1) the total force into F (gravity, virtual spring, damping,
    external force), (2) the integration stage, fixed particles and the finiteness test,
    (3) the direction flags and relaxation factors. The loops use unsigned indices and
    selects instead of per-particle branches (the creep / relax state of a particle is
    unpredictable), so LLVM vectorizes them; terms switched off are multiplied by zero
    (exact for finite values). No calls with array arguments and no views inside the
    loops (numba reference-counts each of them).
    """
    nbad = 0
    n = len(x)
    # flat (3N,) views: one data pointer per array in the loops
    xf, vf, v0f, a0f = x.reshape(-1), v.reshape(-1), v0.reshape(-1), a0.reshape(-1)
    anf, avf, fef = anchors.reshape(-1), anchor_v.reshape(-1), fext.reshape(-1)
    xof, vof, aof = x_out.reshape(-1), v_out.reshape(-1), a_out.reshape(-1)
    inv_eps = 1.0 / eps
    half = 0.5 * dt * dt
    hd = 0.5 * dt
    # the small parameter arrays as scalars (loaded once); switched-off terms as zero factors
    gx = gravity[0] if use_gravity else 0.0
    gy = gravity[1] if use_gravity else 0.0
    gz = gravity[2] if use_gravity else 0.0
    cr1, cr2, cr3 = creep[0], creep[1], creep[2]
    rl1, rl2, rl3 = relax[0], relax[1], relax[2]
    u1 = np.uint64(1)
    u2 = np.uint64(2)
    u3 = np.uint64(3)
    T = buf.shape[0]
    nchunks = (n + _CHUNK - 1) // _CHUNK
    for cb in prange(nchunks):
        c0 = np.uint64(cb * _CHUNK)
        c1 = np.uint64(min(n, cb * _CHUNK + _CHUNK))
        # ---- (1) total force
        for t in range(T):
            for i in range(c0, c1):
                F[0, i] += buf[t, 0, i]
                F[1, i] += buf[t, 1, i]
                F[2, i] += buf[t, 2, i]
                buf[t, 0, i] = 0.0
                buf[t, 1, i] = 0.0
                buf[t, 2, i] = 0.0
        if virtual_on:
            for i in range(c0, c1):
                p = u3 * i
                d0 = xf[p] - anf[p]
                d1 = xf[p + u1] - anf[p + u1]
                d2 = xf[p + u2] - anf[p + u2]
                ln = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
                e_in = ext_in[i]
                sci = sc_in[i]
                h1 = cr1 if e_in else rl1 * sci
                h2 = cr2 if e_in else rl2 * sci
                h3 = cr3 if e_in else rl3 * sci
                s = ln * inv_eps
                inv_l = 1.0 / ln
                r_over_l = s * (3.0 - 2.0 * s) * inv_eps if s < 1.0 else inv_l
                phi_l = h1 * ln + h2 + h3 * r_over_l
                w = 0.0 if fixed[i] else 1.0
                F[0, i] -= w * (phi_l * d0 + cvirt * (vf[p] - avf[p]))
                F[1, i] -= w * (phi_l * d1 + cvirt * (vf[p + u1] - avf[p + u1]))
                F[2, i] -= w * (phi_l * d2 + cvirt * (vf[p + u2] - avf[p + u2]))
        for i in range(c0, c1):
            p = u3 * i
            m = mass[i]
            gm = gamma * m
            F[0, i] += m * gx - gm * vf[p]
            F[1, i] += m * gy - gm * vf[p + u1]
            F[2, i] += m * gz - gm * vf[p + u2]
        if has_fext:
            for i in range(c0, c1):
                p = u3 * i
                F[0, i] += fef[p]
                F[1, i] += fef[p + u1]
                F[2, i] += fef[p + u2]
        # ---- (2) integration stage, fixed particles, finiteness; F re-zeroed
        bad = 0
        for i in range(c0, c1):
            p = u3 * i
            f0 = F[0, i]
            f1 = F[1, i]
            f2 = F[2, i]
            F[0, i] = 0.0
            F[1, i] = 0.0
            F[2, i] = 0.0
            if mode == 0:
                aof[p] = f0
                aof[p + u1] = f1
                aof[p + u2] = f2
                continue
            im = inv_mass[i]
            ax = f0 * im
            ay = f1 * im
            az = f2 * im
            if mode == 1 or mode == 3:  # article explicit / Verlet stage 1 (predicted state)
                xo0 = xf[p] + vf[p] * dt + half * ax
                xo1 = xf[p + u1] + vf[p + u1] * dt + half * ay
                xo2 = xf[p + u2] + vf[p + u2] * dt + half * az
                vo0 = vf[p] + ax * dt
                vo1 = vf[p + u1] + ay * dt
                vo2 = vf[p + u2] + az * dt
                if mode == 3:
                    aof[p] = ax
                    aof[p + u1] = ay
                    aof[p + u2] = az
            elif mode == 2:  # symplectic Euler
                vo0 = vf[p] + ax * dt
                vo1 = vf[p + u1] + ay * dt
                vo2 = vf[p + u2] + az * dt
                xo0 = xf[p] + vo0 * dt
                xo1 = xf[p + u1] + vo1 * dt
                xo2 = xf[p + u2] + vo2 * dt
            else:  # Verlet stage 2: forces at mid, x' = mid x, v' = v0 + dt/2 (a0 + a1)
                vo0 = v0f[p] + hd * (a0f[p] + ax)
                vo1 = v0f[p + u1] + hd * (a0f[p + u1] + ay)
                vo2 = v0f[p + u2] + hd * (a0f[p + u2] + az)
                xo0 = xf[p]
                xo1 = xf[p + u1]
                xo2 = xf[p + u2]
            fx = fixed[i]
            xo0 = anf[p] if fx else xo0
            xo1 = anf[p + u1] if fx else xo1
            xo2 = anf[p + u2] if fx else xo2
            vo0 = avf[p] if fx else vo0
            vo1 = avf[p + u1] if fx else vo1
            vo2 = avf[p + u2] if fx else vo2
            xof[p] = xo0
            xof[p + u1] = xo1
            xof[p + u2] = xo2
            vof[p] = vo0
            vof[p + u1] = vo1
            vof[p + u2] = vo2
            # x * 0 is 0 for a finite x and NaN for inf / NaN: one test, no branch per component
            chk = xo0 * 0.0 + xo1 * 0.0 + xo2 * 0.0 + vo0 * 0.0 + vo1 * 0.0 + vo2 * 0.0
            bad += 0 if chk == 0.0 else 1
        nbad += bad
        if mode == 0:
            continue
        # ---- (3) direction flags and relaxation factors from the new state
        if not virtual_on or mode == 3:
            for i in range(c0, c1):
                ext_out[i] = ext_in[i]
                sc_out[i] = sc_in[i]
            continue
        for i in range(c0, c1):
            p = u3 * i
            q0 = xof[p] - anf[p]
            q1 = xof[p + u1] - anf[p + u1]
            q2 = xof[p + u2] - anf[p + u2]
            sd = (vof[p] - avf[p]) * q0 + (vof[p + u1] - avf[p + u1]) * q1 + (vof[p + u2] - avf[p + u2]) * q2
            ext_out[i], sc_out[i] = _direction_update(ext_in[i], sc_in[i], sd, q0, q1, q2, continuous,
                                                      cr1, cr2, cr3, rl1, rl2, rl3, inv_eps)  # fmt: skip
    return nbad


def _clone(fn, name):
    """A copy of a plain function under another name (two dispatchers, two cache entries)."""
    g = types.FunctionType(fn.__code__, fn.__globals__, name, fn.__defaults__, fn.__closure__)
    g.__qualname__ = name
    g.__doc__ = fn.__doc__
    return g


_particle_pass_serial = njit(**_JIT)(_clone(_particle_loop, "_particle_pass_serial"))
_particle_pass_parallel = njit(**_JIT, parallel=True)(
    _clone(_particle_loop, "_particle_pass_parallel")
)


# ----------------------------------------------------------------- implicit (matrix-free)


@njit(**_JIT)
def _implicit_blocks(x, v, pairs, rest, k, c, h, seg_lo, seg_hi, seg_code, dt, definite, Bs, kv):
    """Per spring the symmetric block B_s = dt c e e^T + dt^2 J_s, stored (S, 6): xx yy zz xy xz yz,
    and -- in the same pass -- the springs' part of ``-K v`` added to kv (N, 3):
    ``kv[a] += J_s (v_a - v_b)``, ``kv[b] -= J_s (v_a - v_b)``.

    J_s = f' e e^T + (g/l)(I - e e^T) (force/length), with ``definite`` both factors
    clamped at 0 (the reference's ``definite=True`` linearisation). x, v (N, 3) float64;
    pairs (S, 2) uint32.
    """
    dt2 = dt * dt
    for q in range(len(seg_lo)):
        code = seg_code[q]
        for s in range(seg_lo[q], seg_hi[q]):
            a = pairs[s, 0]
            b = pairs[s, 1]
            d0 = x[b, 0] - x[a, 0]
            d1 = x[b, 1] - x[a, 1]
            d2 = x[b, 2] - x[a, 2]
            ln, inv, e0, e1, e2 = _unit(d0, d1, d2)
            dl = ln - rest[s]
            g = _law(code, dl, k[s], h[s])
            df = _law_derivative(code, dl, k[s], h[s])
            gl = g * inv
            if definite:
                if df < 0.0:
                    df = 0.0
                if gl < 0.0:
                    gl = 0.0
            # J = df e e^T + gl (I - e e^T) = (df - gl) e e^T + gl I
            alpha = dt2 * (df - gl) + dt * c[s]
            beta = dt2 * gl
            Bs[s, 0] = alpha * e0 * e0 + beta
            Bs[s, 1] = alpha * e1 * e1 + beta
            Bs[s, 2] = alpha * e2 * e2 + beta
            Bs[s, 3] = alpha * e0 * e1
            Bs[s, 4] = alpha * e0 * e2
            Bs[s, 5] = alpha * e1 * e2
            w0 = v[a, 0] - v[b, 0]
            w1 = v[a, 1] - v[b, 1]
            w2 = v[a, 2] - v[b, 2]
            ew = (df - gl) * (e0 * w0 + e1 * w1 + e2 * w2)
            q0 = ew * e0 + gl * w0
            q1 = ew * e1 + gl * w1
            q2 = ew * e2 + gl * w2
            kv[a, 0] += q0
            kv[a, 1] += q1
            kv[a, 2] += q2
            kv[b, 0] -= q0
            kv[b, 1] -= q1
            kv[b, 2] -= q2


@njit(**_JIT)
def _implicit_diag_virtual(x, anchors, ext_in, sc_in, fixed, creep, relax, eps, cvirt, dt, Dg):
    """Add the virtual springs' blocks dt^2 Kv + dt c I (Kv = phi' e e^T + phi/l (I - e e^T)) to Dg (N, 6)."""
    dt2 = dt * dt
    for i in range(len(x)):
        if fixed[i]:
            continue
        d0 = x[i, 0] - anchors[i, 0]
        d1 = x[i, 1] - anchors[i, 1]
        d2 = x[i, 2] - anchors[i, 2]
        ln, inv, e0, e1, e2 = _unit(d0, d1, d2)
        if ext_in[i]:
            h1, h2, h3 = creep[0], creep[1], creep[2]
        else:
            sci = sc_in[i]
            h1, h2, h3 = relax[0] * sci, relax[1] * sci, relax[2] * sci
        s = ln / eps
        if s < 1.0:
            sc = s
            dr = 6.0 * sc * (1.0 - sc) / eps
            rl = sc * (3.0 - 2.0 * sc) / eps
        else:
            dr = 0.0
            rl = 1.0 / ln
        dphi = 2.0 * h1 * ln + h2 + h3 * dr
        phil = h1 * ln + h2 + h3 * rl
        alpha = dt2 * (dphi - phil)
        beta = dt2 * phil + dt * cvirt
        Dg[i, 0] += alpha * e0 * e0 + beta
        Dg[i, 1] += alpha * e1 * e1 + beta
        Dg[i, 2] += alpha * e2 * e2 + beta
        Dg[i, 3] += alpha * e0 * e1
        Dg[i, 4] += alpha * e0 * e2
        Dg[i, 5] += alpha * e1 * e2


@njit(**_JIT)
def _bmul(bxx, byy, bzz, bxy, bxz, byz, p0, p1, p2):
    """Symmetric 3x3 block (xx yy zz xy xz yz) times (p0, p1, p2); scalars only (no refcounts)."""
    return (bxx * p0 + bxy * p1 + bxz * p2,
            bxy * p0 + byy * p1 + byz * p2,
            bxz * p0 + byz * p1 + bzz * p2)  # fmt: skip


@njit(**_JIT)
def _implicit_solve(x, v, F, pairs, Bs, Dg, mass, fixed, anchor_v, dt, rtol, maxiter, dv,
                    r, z, p, ap, diag):  # fmt: skip
    """Solve ``(M - dt C - dt^2 K) dv = dt F`` for the free particles, dv prescribed on the fixed ones.

    F (N, 3): the caller passes ``F + dt K v`` (the linearised right-hand side).
    The matrix is ``M + Laplacian(Bs) + blockdiag(Dg)`` (Bs (S, 6), Dg (N, 6) symmetric
    3x3 blocks, see _implicit_blocks). Jacobi-preconditioned CG from ``x0 = b / diag``
    (the reference's start), stopping at ``|r| <= rtol |b|``. Returns the iteration
    count, or -1 when CG did not converge in ``maxiter`` (the caller falls back).
    """
    n = len(x)
    # b = dt * F (F already holds F + dt K v); subtract A dv_fixed
    for i in range(n):
        if fixed[i]:
            dv[i, 0] = anchor_v[i, 0] - v[i, 0]
            dv[i, 1] = anchor_v[i, 1] - v[i, 1]
            dv[i, 2] = anchor_v[i, 2] - v[i, 2]
        else:
            dv[i, 0] = 0.0
            dv[i, 1] = 0.0
            dv[i, 2] = 0.0
    # r = b - A dv_c (free rows); diag of A
    _amul_full(dv, pairs, Bs, Dg, mass, ap)
    for i in range(n):
        m = mass[i]
        diag[i, 0] = m + Dg[i, 0]
        diag[i, 1] = m + Dg[i, 1]
        diag[i, 2] = m + Dg[i, 2]
    for s in range(len(pairs)):
        a = pairs[s, 0]
        b = pairs[s, 1]
        for c3 in range(3):
            diag[a, c3] += Bs[s, c3]
            diag[b, c3] += Bs[s, c3]
    bnorm2 = 0.0
    for i in range(n):
        for c3 in range(3):
            if fixed[i]:
                r[i, c3] = 0.0
            else:
                r[i, c3] = dt * F[i, c3] - ap[i, c3]
                bnorm2 += r[i, c3] * r[i, c3]
    # x0 = inv_diag * b (free part): start with dv_f = r / diag
    for i in range(n):
        if not fixed[i]:
            for c3 in range(3):
                dv[i, c3] = r[i, c3] / diag[i, c3]
    # r = b - A x
    _amul_free(dv, pairs, Bs, Dg, mass, fixed, ap)
    rr_z = 0.0
    for i in range(n):
        for c3 in range(3):
            if fixed[i]:
                r[i, c3] = 0.0
                z[i, c3] = 0.0
                p[i, c3] = 0.0
            else:
                r[i, c3] = r[i, c3] - ap[i, c3]
                z[i, c3] = r[i, c3] / diag[i, c3]
                p[i, c3] = z[i, c3]
                rr_z += r[i, c3] * z[i, c3]
    tol2 = rtol * rtol * bnorm2
    it = 0
    while True:
        rn2 = 0.0
        for i in range(n):
            for c3 in range(3):
                rn2 += r[i, c3] * r[i, c3]
        if rn2 <= tol2:
            return it
        if it >= maxiter:
            return -1
        it += 1
        _amul_free(p, pairs, Bs, Dg, mass, fixed, ap)
        pap = 0.0
        for i in range(n):
            for c3 in range(3):
                pap += p[i, c3] * ap[i, c3]
        if not (pap > 0.0):
            return -1
        alpha = rr_z / pap
        new_rz = 0.0
        for i in range(n):
            if fixed[i]:
                continue
            for c3 in range(3):
                dv[i, c3] += alpha * p[i, c3]
                r[i, c3] -= alpha * ap[i, c3]
                z[i, c3] = r[i, c3] / diag[i, c3]
                new_rz += r[i, c3] * z[i, c3]
        beta = new_rz / rr_z
        rr_z = new_rz
        for i in range(n):
            if fixed[i]:
                continue
            for c3 in range(3):
                p[i, c3] = z[i, c3] + beta * p[i, c3]


@njit(**_JIT)
def _amul_full(p, pairs, Bs, Dg, mass, y):
    """y = A p over all particles (no row masking), A = diag(mass) + Lap(Bs) + blockdiag(Dg).

    p, y (N, 3); Bs (S, 6), Dg (N, 6) symmetric 3x3 blocks. With mass = 0, no springs and
    the particles' pure stiffness blocks it gives their part of ``-K p`` (the implicit
    right-hand side's ``K v`` term; _implicit_blocks adds the springs' part)."""
    n = len(p)
    for i in range(n):
        m = mass[i]
        q0, q1, q2 = _bmul(Dg[i, 0], Dg[i, 1], Dg[i, 2], Dg[i, 3], Dg[i, 4], Dg[i, 5],
                           p[i, 0], p[i, 1], p[i, 2])
        y[i, 0] = m * p[i, 0] + q0
        y[i, 1] = m * p[i, 1] + q1
        y[i, 2] = m * p[i, 2] + q2
    for s in range(len(pairs)):
        a = pairs[s, 0]
        b = pairs[s, 1]
        q0, q1, q2 = _bmul(Bs[s, 0], Bs[s, 1], Bs[s, 2], Bs[s, 3], Bs[s, 4], Bs[s, 5],
                           p[a, 0] - p[b, 0], p[a, 1] - p[b, 1], p[a, 2] - p[b, 2])
        y[a, 0] += q0
        y[a, 1] += q1
        y[a, 2] += q2
        y[b, 0] -= q0
        y[b, 1] -= q1
        y[b, 2] -= q2


@njit(**_JIT)
def _amul_free(p, pairs, Bs, Dg, mass, fixed, y):
    """y = A_ff p_f: p's fixed rows are treated as zero, y's fixed rows are zeroed."""
    n = len(p)
    for i in range(n):
        if fixed[i]:
            y[i, 0] = 0.0
            y[i, 1] = 0.0
            y[i, 2] = 0.0
            continue
        m = mass[i]
        q0, q1, q2 = _bmul(Dg[i, 0], Dg[i, 1], Dg[i, 2], Dg[i, 3], Dg[i, 4], Dg[i, 5],
                           p[i, 0], p[i, 1], p[i, 2])
        y[i, 0] = m * p[i, 0] + q0
        y[i, 1] = m * p[i, 1] + q1
        y[i, 2] = m * p[i, 2] + q2
    for s in range(len(pairs)):
        a = pairs[s, 0]
        b = pairs[s, 1]
        fa = fixed[a]
        fb = fixed[b]
        pa0 = 0.0 if fa else p[a, 0]
        pa1 = 0.0 if fa else p[a, 1]
        pa2 = 0.0 if fa else p[a, 2]
        pb0 = 0.0 if fb else p[b, 0]
        pb1 = 0.0 if fb else p[b, 1]
        pb2 = 0.0 if fb else p[b, 2]
        q0, q1, q2 = _bmul(Bs[s, 0], Bs[s, 1], Bs[s, 2], Bs[s, 3], Bs[s, 4], Bs[s, 5],
                           pa0 - pb0, pa1 - pb1, pa2 - pb2)
        if not fa:
            y[a, 0] += q0
            y[a, 1] += q1
            y[a, 2] += q2
        if not fb:
            y[b, 0] -= q0
            y[b, 1] -= q1
            y[b, 2] -= q2


@njit(**_JIT)
def _implicit_finish(x, v, dv, dt, fixed, anchors, anchor_v, ext_in, sc_in, virtual_on, continuous, creep,
                     relax, eps, x_out, v_out, ext_out, sc_out):  # fmt: skip
    nbad = 0
    for i in range(len(x)):
        vo0 = v[i, 0] + dv[i, 0]
        vo1 = v[i, 1] + dv[i, 1]
        vo2 = v[i, 2] + dv[i, 2]
        xo0 = x[i, 0] + dt * vo0
        xo1 = x[i, 1] + dt * vo1
        xo2 = x[i, 2] + dt * vo2
        if fixed[i]:
            xo0, xo1, xo2 = anchors[i, 0], anchors[i, 1], anchors[i, 2]
            vo0, vo1, vo2 = anchor_v[i, 0], anchor_v[i, 1], anchor_v[i, 2]
        x_out[i, 0] = xo0
        x_out[i, 1] = xo1
        x_out[i, 2] = xo2
        v_out[i, 0] = vo0
        v_out[i, 1] = vo1
        v_out[i, 2] = vo2
        new, sco = ext_in[i], sc_in[i]
        if virtual_on:
            q0 = xo0 - anchors[i, 0]
            q1 = xo1 - anchors[i, 1]
            q2 = xo2 - anchors[i, 2]
            sd = (vo0 - anchor_v[i, 0]) * q0 + (vo1 - anchor_v[i, 1]) * q1 + (vo2 - anchor_v[i, 2]) * q2
            new, sco = _direction_update(new, sco, sd, q0, q1, q2, continuous, creep[0], creep[1], creep[2],
                                         relax[0], relax[1], relax[2], 1.0 / eps)  # fmt: skip
        ext_out[i] = new
        sc_out[i] = sco
        if not (math.isfinite(xo0) and math.isfinite(xo1) and math.isfinite(xo2) and math.isfinite(vo0)
                and math.isfinite(vo1) and math.isfinite(vo2)):  # fmt: skip
            nbad += 1
    return nbad


# ---------------------------------------------------------------------------
# Python side
# ---------------------------------------------------------------------------


def _scale_of(state, default):
    """The state's relax_scale (N,) float64, or ``default`` (ones) for states without one."""
    sc = getattr(state, "relax_scale", None)
    return default if sc is None else sc


def _c_contiguous(*arrays) -> bool:
    """True when every array is C-contiguous float64 (the kernels' flat-view requirement)."""
    return all(a.flags.c_contiguous and a.dtype == np.float64 for a in arrays)


def _control_drags(control) -> list:
    if control is None:
        return []
    out = [] if getattr(control, "drag", None) is None else [control.drag]
    out.extend(d for d in (getattr(control, "drags", None) or ()) if d is not None)
    return out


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
            raise ParameterError("backend 'numba': numba is not importable")
        self.model = model
        self.lattice = bool(lattice)  # False: every family through the index-pair kernel
        s = model.springs
        self.supported = all(law.code in (0, 1, 2) for _n, law, _a, _b in s.segments)
        #: the continuous creep/relax switch (State.relax_scale) is implemented
        self.supports_relax_scale = True
        threads = numba.get_num_threads()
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
        self._msc2 = np.ones(n)
        self._ones = np.ones(n)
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
        drags = _control_drags(control)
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
        return True, bool(getattr(vp, "continuous", False)), float(vp.eps), float(vp.c)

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
        """Total force (N, 3) float64, equal to forces.compute_forces (same conventions)."""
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
        self._particle_pass(_MODE_FORCES, 0.0, x, v, v, state.extending, _scale_of(state, self._ones),
                            fext, has, self._mx, self._mv, self._mext, self._msc, out)  # fmt: skip
        return out

    def step(self, integrator, state_in, state_out, control, dt: float) -> int:
        """One fused step of ``integrator`` (its ``name`` picks the scheme). Sets ``state_out.t``.

        Returns the number of force evaluations done (0 = not handled here: the
        caller runs the NumPy reference instead). Raises SimulationDiverged on a
        non-finite result, with the reference's message.
        """
        name = getattr(integrator, "name", integrator)
        if not self.supported or name not in FUSED_SCHEMES:
            return 0
        if not _c_contiguous(state_in.x, state_in.v, state_out.x, state_out.v):
            return 0  # the kernels take flat views of C-ordered (N, 3) arrays
        t0 = state_in.t
        x, v, ext = state_in.x, state_in.v, state_in.extending
        sc = _scale_of(state_in, self._ones)
        sc_out = _scale_of(state_out, self._msc2)
        fext, has = self._fext(control)
        F = self._F
        if name in _SCHEME_MODE:
            self._spring_pass(x, v, F)
            self._add_drags(x, v, control, F)
            nbad = self._particle_pass(_SCHEME_MODE[name], dt, x, v, v, ext, sc, fext, has, state_out.x,
                                       state_out.v, state_out.extending, sc_out, self._a0)  # fmt: skip
            evals = 1
        elif name == "verlet":
            mx, mv, mext, msc = self._mx, self._mv, self._mext, self._msc
            self._spring_pass(x, v, F)
            self._add_drags(x, v, control, F)
            self._particle_pass(_MODE_VERLET1, dt, x, v, v, ext, sc, fext, has, mx, mv, mext, msc, self._a0)
            self._spring_pass(mx, mv, F)
            self._add_drags(mx, mv, control, F)
            nbad = self._particle_pass(_MODE_VERLET2, dt, mx, mv, v, ext, sc, fext, has, state_out.x,
                                       state_out.v, state_out.extending, sc_out, self._a0)  # fmt: skip
            evals = 2
        else:
            if getattr(integrator, "solver", "cg") != "cg":
                return 0  # direct sparse solve: the NumPy reference
            nbad, iters = self._implicit_step(integrator, state_in, state_out, control, dt)
            integrator.last_iterations = iters
            evals = 1
        if nbad:
            bad = np.nonzero(~(np.isfinite(state_out.x).all(1) & np.isfinite(state_out.v).all(1)))[0]
            first = int(bad[0]) if len(bad) else -1
            raise SimulationDiverged(
                f"{name} step at t={t0:.6g} with dt={dt:.6g} produced non-finite values "
                f"(first particle {first}, {nbad} in all): reduce dt (see "
                "tissue.physics.stability.critical_dt), add damping or lower the stiffness; "
                "the input state is the last good one",
                t=t0,
                dt=dt,
            )
        state_out.t = t0 + dt
        return evals

    # ------------------------------------------------------------------ implicit
    def _implicit_step(self, integ, s, out, control, dt):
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
        definite = bool(getattr(integ, "definite", True))
        F = self.forces(s, control, out=w["r"].copy())
        virtual_on, continuous, eps, cvirt = self._virtual()
        sc = _scale_of(s, self._ones)
        # -K v of the right-hand side: the particle blocks (virtual springs, drags; dt = 1,
        # no damping) here, the springs' part while their system blocks are built below
        Dk = w["Dk"]
        Dk[:] = 0.0
        if virtual_on:
            _implicit_diag_virtual(s.x, m.rest, s.extending, sc, m.fixed, m.creep, m.relax, eps, 0.0, 1.0, Dk)
        drag_blocks = _drag_blocks(s.x, s.v, control)
        for idx, Dk6, _Dc6 in drag_blocks:
            np.add.at(Dk, idx, Dk6)
        kv = w["kv"]
        _amul_full(s.v, self._no_pairs, self._no_blocks, Dk, self._zero_mass, kv)  # kv = Dk v
        # system blocks: A = M + Lap(dt c ee^T + dt^2 J) + diag(dt^2 Kv + dt (cv + gamma m))
        Bs, Dg = w["Bs"], w["Dg"]
        _implicit_blocks(s.x, s.v, pairs, sp_.rest, sp_.k, sp_.c, sp_.h, lo, hi, code, dt, definite, Bs, kv)
        rhs = F - dt * kv  # F + dt K v (kv = -K v)
        Dg[:] = 0.0
        if virtual_on:
            _implicit_diag_virtual(s.x, m.rest, s.extending, sc, m.fixed, m.creep, m.relax, eps, cvirt, dt, Dg)
        for idx, Dk6, Dc6 in drag_blocks:
            np.add.at(Dg, idx, (dt * dt) * Dk6 + dt * Dc6)
        if m.global_damping:
            gm = dt * m.global_damping * m.mass
            Dg[:, 0] += gm
            Dg[:, 1] += gm
            Dg[:, 2] += gm
        maxiter = integ.cg_maxiter if getattr(integ, "cg_maxiter", None) else 10 * 3 * n
        iters = _implicit_solve(s.x, s.v, rhs, pairs, Bs, Dg, m.mass, m.fixed, m.anchor_velocity,
                                dt, float(integ.cg_rtol), int(maxiter), w["dv"], w["r"], w["z"],
                                w["p"], w["ap"], w["diag"])  # fmt: skip
        if iters < 0:  # CG failed: the reference's fallback (direct solve) through NumPy
            integ._advance(s, out, control, dt)
            integ._finish(out, s.t, dt)
            out.t = s.t  # step() adds dt again
            return 0, integ.last_iterations
        nbad = _implicit_finish(s.x, s.v, w["dv"], dt, m.fixed, m.rest, m.anchor_velocity, s.extending,
                                sc, virtual_on, continuous, m.creep, m.relax, eps, out.x, out.v,
                                out.extending, _scale_of(out, self._msc2))  # fmt: skip
        return nbad, iters


_SYM6 = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))


def _drag_blocks(x, v, control):
    """Per drag: (indices (K,), -dF/dx blocks (K, 6), -dF/dv blocks (K, 6)) in the (xx yy zz xy xz yz)
    layout, with the force clamp differentiated exactly (as forces.force_jacobians)."""
    out = []
    eye = np.eye(3)
    for dr in _control_drags(control):
        rvec = dr.stiffness * (dr.target[None, :] + dr.offsets - x[dr.indices])
        if dr.damping:
            rvec = rvec - dr.damping * v[dr.indices]
        rn = np.linalg.norm(rvec, axis=1)
        safe = np.where(rn > 0, rn, 1.0)
        rh = rvec / safe[:, None]
        D = np.where(
            (rn > dr.max_force)[:, None, None],
            (dr.max_force / safe)[:, None, None] * (eye[None] - rh[:, :, None] * rh[:, None, :]),
            eye[None],
        ) * dr.weights[:, None, None]
        D6 = np.stack([D[:, a, b] for a, b in _SYM6], axis=1)
        out.append((dr.indices, dr.stiffness * D6, dr.damping * D6))
    return out


def control_has_drag(control) -> bool:
    """True when the control carries at least one drag (Control.drag or Control.drags)."""
    return bool(_control_drags(control))


def kernel_for(model, parallel: bool | None = None) -> FastKernel:
    """A FastKernel for ``model`` (new each call; integrators keep theirs)."""
    return FastKernel(model, parallel)


def compute_forces(model, state, control=None, out: np.ndarray | None = None,
                   parallel: bool | None = None) -> np.ndarray:  # fmt: skip
    """Total force (N, 3) float64 with the compiled kernels; same as forces.compute_forces.

    Builds a throw-away FastKernel (a few microseconds); hot loops should keep
    one (``kernel_for``) or use an integrator made with ``backend="numba"``.
    """
    kern = FastKernel(model, parallel)
    if not kern.supported:
        from tissue.physics.forces import compute_forces as reference

        return reference(model, state, control, out)
    return kern.forces(state, control, out)


def attach(integrator, backend: str = "auto"):
    """Resolve ``backend`` for ``integrator``; returns ``(name, FastKernel | None)``.

    ``"numpy"`` -> ("numpy", None). ``"numba"`` / ``"auto"`` -> a kernel when the
    model's laws are all built-in, else the NumPy reference (auto) or a
    ParameterError (numba requested explicitly).
    """
    name = resolve_backend(backend)
    if name == "numpy":
        return "numpy", None
    kern = FastKernel(integrator.model)
    if not kern.supported:
        if backend == "numba":
            raise ParameterError(
                "backend 'numba': a spring family uses a custom StiffnessLaw (code -1) that the "
                "compiled kernel does not know; use backend='numpy' or 'auto'"
            )
        return "numpy", None
    return "numba", kern


def warmup() -> float:
    """Compile (or load from the cache) every kernel on a tiny model; returns the seconds taken."""
    import time

    from tissue.physics.integrators import make_integrator
    from tissue.physics.model import build_model
    from tissue.physics.params import FamilyParams, PhysicsParams, VirtualParams

    t0 = time.perf_counter()
    grid = np.stack(np.meshgrid(np.arange(4.0), np.arange(4.0), indexing="ij"), -1)
    lat = np.concatenate([grid, np.zeros((4, 4, 1))], -1)
    fams = {"structural": FamilyParams(k=1.0, c=0.1), "shear": FamilyParams(k=1.0, law="dynamic", h=1.0),
            "bending": FamilyParams(k=1.0, law="exponential", h=0.5)}  # fmt: skip
    vp = VirtualParams(creep=(1.0, 0.5, 0.0), relax=(3.0, 0.2, 0.02), c=1.0)
    model = build_model(lat, PhysicsParams(families=fams, virtual=vp, global_damping=0.1))
    for name in FUSED_SCHEMES:
        integ = make_integrator(name, model, backend="numba")
        a, b = model.initial_state(), model.initial_state()
        integ.step(a, b, None, 1e-3)
    return time.perf_counter() - t0
