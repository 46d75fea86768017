"""Implicit Euler pass of the compiled backend: matrix-free blocks and Jacobi-preconditioned CG.

Linearised backward Euler (Baraff & Witkin 1998; the reference:
``tissue.physics.integrators.ImplicitEuler``): ``(M - dt C - dt^2 K) dv = dt (F + dt K v)``,
``v' = v + dv``, ``x' = x + dt v'``. Per step the 3x3 spring blocks
``B_s = dt c e e^T + dt^2 J_s`` (J_s = f' e e^T + max(g/l, 0)(I - e e^T) force/length,
the ``definite=True`` linearisation) and the diagonal particle blocks (virtual springs,
drags, global damping) are computed once (:func:`_implicit_blocks`,
:func:`_implicit_diag_virtual`, :func:`drag_blocks`); CG then applies
``A p = M p + sum_s ...`` spring by spring (:func:`_amul_free`). Same equations,
tolerance and start vector as the reference's CG. Blocks are stored symmetric
(K, 6) float64 in the order xx yy zz xy xz yz. The model's arrays come from the packed
model ``p`` (:mod:`tissue.physics.fast.pack`; the springs' float64 arrays ``rest64`` ..
``h64`` whatever the spring pass's precision), the anchors and their velocities from the
step's kinematics.
"""

from __future__ import annotations

import math

import numpy as np

from tissue.jit import JIT, njit
from tissue.physics.fast.particles import _direction_update
from tissue.physics.fast.springs import _law, _law_derivative, _unit


@njit(**JIT)
def _implicit_blocks(p, x, v, dt, definite, Bs, kv):
    """Per spring the symmetric block B_s = dt c e e^T + dt^2 J_s, stored (S, 6): xx yy zz xy xz yz,
    and -- in the same pass -- the springs' part of ``-K v`` added to kv (N, 3):
    ``kv[a] += J_s (v_a - v_b)``, ``kv[b] -= J_s (v_a - v_b)``.

    J_s = f' e e^T + (g/l)(I - e e^T) (force/length), with ``definite`` both factors
    clamped at 0 (the reference's ``definite=True`` linearisation). x, v (N, 3) float64;
    the springs: p.pairs (S, 2) uint32, p.rest64 / k64 / c64 / h64, every segment of p.
    """
    pairs, rest, k, c, h = p.pairs, p.rest64, p.k64, p.c64, p.h64
    seg_lo, seg_hi, seg_code = p.seg_lo, p.seg_hi, p.seg_code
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


@njit(**JIT)
def _implicit_diag_virtual(p, x, anchors, ext_in, sc_in, cvirt, dt, Dg):
    """Add the virtual springs' blocks dt^2 Kv + dt cvirt I (Kv = phi' e e^T + phi/l (I - e e^T))
    of the free particles to Dg (N, 6); x, anchors (N, 3) float64 (the law: p's creep,
    relax, eps; cvirt: the damping to add, 0 for the stiffness part alone)."""
    fixed, creep, relax, eps = p.fixed, p.creep, p.relax, p.eps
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


@njit(**JIT)
def _bmul(bxx, byy, bzz, bxy, bxz, byz, p0, p1, p2):
    """Symmetric 3x3 block (xx yy zz xy xz yz) times (p0, p1, p2); scalars only (no refcounts)."""
    return (bxx * p0 + bxy * p1 + bxz * p2,
            bxy * p0 + byy * p1 + byz * p2,
            bxz * p0 + byz * p1 + bzz * p2)  # fmt: skip


@njit(**JIT)
def _implicit_solve(pk, v, F, anchor_v, dt, rtol, maxiter, Bs, Dg, dv, r, z, p, ap, diag):
    """Solve ``(M - dt C - dt^2 K) dv = dt F`` for the free particles, dv prescribed on the fixed ones.

    pk: the packed model (pairs, mass, fixed flags). v, anchor_v (N, 3) float64: the
    velocities and the kinematics' velocities. dv, r, z, p, ap, diag (N, 3) float64: the
    solution and CG's work arrays.
    F (N, 3): the caller passes ``F + dt K v`` (the linearised right-hand side).
    The matrix is ``M + Laplacian(Bs) + blockdiag(Dg)`` (Bs (S, 6), Dg (N, 6) symmetric
    3x3 blocks, see _implicit_blocks). Jacobi-preconditioned CG from ``x0 = b / diag``
    (the reference's start), stopping at ``|r| <= rtol |b|``. Returns the iteration
    count, or -1 when CG did not converge in ``maxiter`` (the caller falls back).
    """
    pairs, mass, fixed = pk.pairs, pk.mass, pk.fixed
    n = len(v)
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


@njit(**JIT)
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


@njit(**JIT)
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


@njit(**JIT)
def _implicit_finish(p, x, v, dv, dt, anchors, anchor_v, ext_in, sc_in, x_out, v_out, ext_out, sc_out):
    """``v' = v + dv``, ``x' = x + dt v'`` (fixed particles: the kinematics' anchors, anchor_v),
    then the virtual springs' direction flags and relaxation factors as the particle pass
    updates them; returns the non-finite count. Arrays (N, 3) float64, (N,) bool / float64."""
    fixed, virtual_on, continuous, creep, relax, eps = p.fixed, p.virtual_on, p.continuous, p.creep, p.relax, p.eps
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


_SYM6 = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))


def drag_blocks(x, v, drags):
    """Per drag of ``drags`` (DragForce sequence): (indices (K,), -dF/dx blocks (K, 6),
    -dF/dv blocks (K, 6)) in the (xx yy zz xy xz yz) layout, with the force clamp
    differentiated exactly (as forces.force_jacobians). x, v (N, 3) float64."""
    out = []
    eye = np.eye(3)
    for dr in drags:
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
