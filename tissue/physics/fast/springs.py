"""Spring pass of the compiled backend: the spring forces scattered into a (3, N) accumulator.

Spring force on end a of spring s = (a, b) (the reference: tissue.physics.forces):
``g e`` with ``g = f(l - rest; k, h) + c (v_b - v_a).e``, ``e = (x_b - x_a) / l``, l = |x_b - x_a|
(force units; lengths, velocities as in the model); end b gets ``-g e``. f is the law:
0 linear ``k dl``, 1 dynamic ``(k + h |dl|) dl``, 2 exponential ``sign(dl) k expm1(h |dl|) / h``.

Two layouts (chosen per family by :meth:`FastKernel.layout <tissue.physics.fast.kernel.FastKernel.layout>`):

* lattice (stencil): the springs of one lattice offset (di, dj) form a block whose row i
  joins two contiguous particle ranges, so no index arrays are read
  (:func:`_lattice_rows`, linear and dynamic laws);
* index pairs: one pass over the flat SpringSet (uint32 pairs), each spring once
  (:func:`_springs_range`, every law).

Both have a serial and a ``prange`` variant (privatised scatter: thread 0 into ``out``,
thread t > 0 into ``buf[t - 1]``; the particle pass adds and re-zeroes ``buf``). The
passes read the model from the packed model ``p`` (:mod:`tissue.physics.fast.pack`).
The scalar helpers :func:`_law`, :func:`_law_derivative`, :func:`_unit` are shared with
the implicit pass.
"""

from __future__ import annotations

import math

import numpy as np

from tissue.jit import JIT, njit, prange

#: lengths at or below this have no direction (coincident ends: no force)
TINY = 1e-300

#: (one, tiny) constants of the lattice kernel per scratch precision: float32 (its tiny:
#: 1e-38, near float32's smallest normal) keeps the spring arithmetic in float32 lanes
LATTICE_CONSTANTS = {"float64": (1.0, TINY), "float32": (np.float32(1.0), np.float32(1e-38))}

#: columns of a lattice block (a row of ``blocks``, (B, BLOCK_COLUMNS) int64): the lattice
#: offset (di, dj) from a to b, the a ends' rows i0 <= i < i1 and columns j0 <= j < j1, the
#: index of the block's first spring, its law code
BLOCK_DI, BLOCK_DJ, BLOCK_I0, BLOCK_I1, BLOCK_J0, BLOCK_J1, BLOCK_BASE, BLOCK_LAW = range(8)
BLOCK_COLUMNS = 8

#: columns of a block's coefficients (a row of ``bcoef``, (B, COEF_COLUMNS)): the k, c, h
#: its springs share and ``uniform`` (non-zero when they share them: only rest is read)
COEF_K, COEF_C, COEF_H, COEF_UNIFORM = range(4)
COEF_COLUMNS = 4


@njit(**JIT)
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


@njit(**JIT)
def _law_derivative(code, dl, k, h):
    """df/ddl of :func:`_law`."""
    if code == 0:
        return k
    if code == 1:
        return k + 2.0 * h * abs(dl)
    return k * math.exp(h * abs(dl))


@njit(**JIT)
def _unit(d0, d1, d2):
    """``(l, 1/l, e0, e1, e2)`` of the vector d (length): its norm, inverse norm and unit
    direction ``e = d / l``; ``1/l`` and e are 0 for l <= 1e-300 (coincident ends: no
    direction, no force). Scalars only (inlined; loops calling it still vectorize)."""
    ln = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    inv = 1.0 / ln if ln > TINY else 0.0
    return ln, inv, d0 * inv, d1 * inv, d2 * inv


@njit(**JIT)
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


@njit(**JIT)
def _spring_pass_serial(p, x, v, out):
    """The generic segments of ``p`` (gen_lo / gen_hi / gen_code) into out (3, N)."""
    pairs, rest, k, c, h = p.pairs, p.rest, p.k, p.c, p.h
    seg_lo, seg_hi, seg_code = p.gen_lo, p.gen_hi, p.gen_code
    for q in range(len(seg_lo)):
        _springs_range(seg_lo[q], seg_hi[q], seg_code[q], x, v, pairs, rest, k, c, h, out)


@njit(**JIT, parallel=True)
def _spring_pass_parallel(p, x, v, out):
    """The generic segments in T = len(p.buf) + 1 chunks of the spring index: chunk 0 into
    out (3, N), chunk t > 0 into p.buf[t - 1]."""
    pairs, rest, k, c, h, buf = p.pairs, p.rest, p.k, p.c, p.h, p.buf
    seg_lo, seg_hi, seg_code = p.gen_lo, p.gen_hi, p.gen_code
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


@njit(**JIT)
def _transpose_ring(x, v, XS, VS, r_lo, r_hi, Q):
    """Lattice rows r_lo..r_hi-1 of x, v (N, 3) into slots ``r % R`` of XS, VS (3, R * Q)
    (a ring of R rows; R = P: the plain SoA copy)."""
    R = XS.shape[1] // Q
    for r in range(r_lo, r_hi):
        base = (r % R) * Q
        q0 = r * Q
        for j in range(Q):
            XS[0, base + j] = x[q0 + j, 0]
            XS[1, base + j] = x[q0 + j, 1]
            XS[2, base + j] = x[q0 + j, 2]
            VS[0, base + j] = v[q0 + j, 0]
            VS[1, base + j] = v[q0 + j, 1]
            VS[2, base + j] = v[q0 + j, 2]


@njit(**JIT)
def _pair_force(d0, d1, d2, w0, w1, w2, rest, k, c, h, one, tiny):
    """Force ``(f0, f1, f2) = g e`` on end a of one spring of the linear / dynamic law.

    d = x_b - x_a (length), w = v_b - v_a (length / time); ``g = (k + h |dl|) dl + c w.e``,
    dl = |d| - rest, e = d / |d| (0 for |d| <= tiny): h = 0 is the linear law exactly. Scalars
    of one precision (``one``, ``tiny`` of it), no branch on data (a select): inlined into the
    block-row loops, which LLVM still vectorizes (vsqrtpd / vdivpd).
    """
    zero = one - one
    ln = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    inv = one / ln if ln > tiny else zero
    e0 = d0 * inv
    e1 = d1 * inv
    e2 = d2 * inv
    dl = ln - rest
    g = (k + h * abs(dl)) * dl
    dmp = c * (w0 * e0 + w1 * e1 + w2 * e2)
    g += dmp if c != zero else zero
    return g * e0, g * e1, g * e2


@njit(**JIT)
def _lattice_rows(p, r0, r1, x, v, XS, VS, out, row):
    """Scatter the springs whose a end lies in lattice rows r0..r1-1 into out (3, N) of the
    scratch precision (``p``: the packed model; x, v (N, 3) float64).

    ``p.blocks`` (B, BLOCK_COLUMNS) int64, one row per block (the BLOCK_* columns): the
    springs ``(i, j) - (i + di, j + dj)`` for i0 <= i < i1, j0 <= j < j1 are stored
    row-major from index ``base`` (the layout of ``model.family_pairs``), so a block row is
    W = j1 - j0 consecutive springs joining two contiguous particle ranges: no index arrays
    are read. Laws 0 (linear) and 1 (dynamic) only. ``p.bcoef`` (B, COEF_COLUMNS): per block
    ``(k, c, h, uniform)``; uniform != 0 when every spring of the block has those k, c, h
    (then only ``rest`` is read per spring: 8 B instead of 32), else the (S,) arrays k, c, h
    are read. Per block row, the forces on the a ends go to
    row (3, Q) scratch by a loop without data-dependent branches (:func:`_pair_force`, the
    equation of :func:`_springs_range`; unsigned indices, so LLVM vectorizes it),
    then are added to the a range and subtracted from the b range of out. All blocks are
    swept row by row (rows i - reach .. i + reach stay in cache). XS, VS (3, R Q): a ring of
    SoA copies of x, v (N, 3), lattice row r in slot ``r % R``, R = min(P, 2 reach + 1)
    (``reach`` = max |di|), filled here just before a row is first needed (from row r0 -
    reach on), so the copies stay in L1 / L2 instead of costing 48 B per particle of memory
    traffic. row (3, Q) scratch. No array views
    and no calls with array arguments in the loops (numba reference-counts each of them).
    """
    Q, reach, blocks, bcoef = p.Q, p.reach, p.blocks, p.bcoef
    rest, k, c, h, one, tiny = p.rest, p.k, p.c, p.h, p.one, p.tiny
    P = len(x) // Q
    R = XS.shape[1] // Q  # rows of the SoA ring (P: no wrap)
    zero = one - one  # one, tiny: scalars of the scratch precision (float32 math stays float32)
    done = max(0, r0 - reach)  # the ring's first row: the lowest row a spring of row r0 reaches
    for i in range(r0, r1):
        need = min(P, i + reach + 1)
        if need > done:
            _transpose_ring(x, v, XS, VS, done, need, Q)
            done = need
        for r in range(len(blocks)):
            di = blocks[r, BLOCK_DI]
            dj = blocks[r, BLOCK_DJ]
            i0 = blocks[r, BLOCK_I0]
            i1 = blocks[r, BLOCK_I1]
            if i < i0 or i >= i1:
                continue
            j0 = blocks[r, BLOCK_J0]
            j1 = blocks[r, BLOCK_J1]
            W = np.uint64(j1 - j0)
            s0 = np.uint64(blocks[r, BLOCK_BASE] + (i - i0) * (j1 - j0))
            a0 = np.uint64(i * Q + j0)
            b0 = np.uint64((i + di) * Q + j0 + dj)
            xa0 = np.uint64((i % R) * Q + j0)  # the same particles' slots in the SoA ring
            xb0 = np.uint64(((i + di) % R) * Q + j0 + dj)
            # three copies of the block-row loop on purpose, one load pattern each (LLVM does not
            # unswitch them reliably): a block whose springs share k, c, h (COEF_UNIFORM set: the
            # default, one value per family) reads only rest (8 B per spring); a dynamic one its
            # four arrays; a linear one no h (h = 0 is exact: (k + 0 |dl|) dl = k dl)
            if bcoef[r, COEF_UNIFORM] != zero:
                kb = bcoef[r, COEF_K]
                cb = bcoef[r, COEF_C]
                hb = bcoef[r, COEF_H]
                for jj in range(W):
                    a = xa0 + jj
                    b = xb0 + jj
                    row[0, jj], row[1, jj], row[2, jj] = _pair_force(
                        XS[0, b] - XS[0, a], XS[1, b] - XS[1, a], XS[2, b] - XS[2, a],
                        VS[0, b] - VS[0, a], VS[1, b] - VS[1, a], VS[2, b] - VS[2, a],
                        rest[s0 + jj], kb, cb, hb, one, tiny)  # fmt: skip
            elif blocks[r, BLOCK_LAW] == 1:  # dynamic: (k + h |dl|) dl
                for jj in range(W):
                    a = xa0 + jj
                    b = xb0 + jj
                    s = s0 + jj
                    row[0, jj], row[1, jj], row[2, jj] = _pair_force(
                        XS[0, b] - XS[0, a], XS[1, b] - XS[1, a], XS[2, b] - XS[2, a],
                        VS[0, b] - VS[0, a], VS[1, b] - VS[1, a], VS[2, b] - VS[2, a],
                        rest[s], k[s], c[s], h[s], one, tiny)  # fmt: skip
            else:  # linear: k dl (h is not read)
                for jj in range(W):
                    a = xa0 + jj
                    b = xb0 + jj
                    s = s0 + jj
                    row[0, jj], row[1, jj], row[2, jj] = _pair_force(
                        XS[0, b] - XS[0, a], XS[1, b] - XS[1, a], XS[2, b] - XS[2, a],
                        VS[0, b] - VS[0, a], VS[1, b] - VS[1, a], VS[2, b] - VS[2, a],
                        rest[s], k[s], c[s], zero, one, tiny)  # fmt: skip
            for cc in range(3):
                for jj in range(W):
                    out[cc, a0 + jj] += row[cc, jj]
                for jj in range(W):
                    out[cc, b0 + jj] -= row[cc, jj]


@njit(**JIT)
def _lattice_pass_serial(p, x, v, out):
    """Every lattice block of ``p`` into out (3, N), through the serial ring p.XS / p.VS."""
    _lattice_rows(p, 0, len(x) // p.Q, x, v, p.XS, p.VS, out, p.rows[0])


@njit(**JIT, parallel=True)
def _lattice_pass_parallel(p, x, v, out):
    """Row bands in parallel: band 0 into out, band t > 0 into p.buf[t - 1] (privatised scatter).

    p.PXS, p.PVS (T, 3, R Q): each band's own SoA ring (R = 2 reach + 1 rows, filled lazily as
    in the serial pass, from ``reach`` rows before its first row), so one parallel region per
    pass and no full SoA copy of x, v (48 B per particle of memory traffic less)."""
    buf, XS, VS, rows = p.buf, p.PXS, p.PVS, p.rows
    T = buf.shape[0] + 1
    P = len(x) // p.Q
    for t in prange(T):
        target = out if t == 0 else buf[t - 1]
        _lattice_rows(p, t * P // T, (t + 1) * P // T, x, v, XS[t], VS[t], target, rows[t])
