"""Particle pass of the compiled backend: total force, one integration stage, fixed
particles, the finiteness count and the virtual springs' direction flags, in one sweep.

Per particle i (mass m_i, the reference: tissue.physics.forces / integrators):
``F_i = S_i + m_i g - gamma m_i v_i - [free] (phi(l)/l d + c_v (v_i - v_anchor)) + f_ext,i``
with S the spring + drag forces (the (3, N) accumulator the spring pass filled),
d = x_i - anchor_i (length), phi the virtual law (creep where extending, else
relax_scale x relax; SPEC 2.2). Then ``a = F / m`` and the stage of ``mode``:
0 forces only; 1 explicit ``x' = x + v dt + a dt^2/2, v' = v + a dt``; 2 symplectic
``v' = v + a dt, x' = x + v' dt``; 3 / 4 the two Verlet stages. Fixed particles take
``x' = anchor, v' = anchor velocity`` (the anchors and their velocities: the step's
kinematics). Arrays (N, 3) float64 C-ordered, flags (N,) bool, relax scales (N,) float64;
the model's arrays and constants come from the packed model ``p``
(:mod:`tissue.physics.fast.pack`). :func:`_drag_pass` adds the drags (few particles) to S.

The scalar :func:`_direction_update` is shared with the implicit pass.
"""

from __future__ import annotations

import math

import numpy as np

from tissue.jit import JIT, clone_function, njit, prange
from tissue.physics.fast.springs import TINY

#: the particle pass's stages (``mode`` argument)
MODE_FORCES, MODE_EXPLICIT, MODE_SYMPLECTIC, MODE_VERLET1, MODE_VERLET2 = 0, 1, 2, 3, 4

@njit(**JIT)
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
    return pc / pr if pr > TINY else 1.0


@njit(**JIT)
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


@njit(**JIT)
def drag_term(x, v, i, target, off, k, c, max_force, w):
    """One drag entry's force on particle ``i`` of x, v (N, 3) float64, as a 3-tuple (force
    units): ``f = w r min(1, max_force / |r|)``, ``r = k (target + off - x_i) - c v_i``;
    target, off (3,) float64. The drag pass and a frame's drag read-out
    (:func:`tissue.physics.measures.drag_reading`) both inline it."""
    r0 = k * (target[0] + off[0] - x[i, 0])
    r1 = k * (target[1] + off[1] - x[i, 1])
    r2 = k * (target[2] + off[2] - x[i, 2])
    if c != 0.0:
        r0 -= c * v[i, 0]
        r1 -= c * v[i, 1]
        r2 -= c * v[i, 2]
    n = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
    ws = w * (max_force / n if n > max_force else 1.0)
    return ws * r0, ws * r1, ws * r2


@njit(**JIT)
def _drag_pass(p, x, v, out):
    """Add every drag entry q of ``p`` to out (3, N) (:func:`drag_term`; k, c, max_force: the
    entry's drag's)."""
    idx, w, offs, did, targets = p.drag_idx, p.drag_w, p.drag_offs, p.drag_id, p.drag_target
    stiff, damp, maxf = p.drag_par[0], p.drag_par[1], p.drag_par[2]
    for q in range(len(idx)):
        i = idx[q]
        j = did[q]
        f0, f1, f2 = drag_term(x, v, i, targets[j], offs[q], stiff[j], damp[j], maxf[j], w[q])
        out[0, i] += f0
        out[1, i] += f1
        out[2, i] += f2


#: particles per chunk of the particle pass (both phases of a chunk run while it is in L1)
_CHUNK = 256


def _particle_loop(p, lo, hi, mode, dt, x, v, v0, F, buf, anchors, anchor_v, ext_in, sc_in, fext, has_fext,
                   x_out, v_out, ext_out, sc_out, a_out):  # fmt: skip
    """Per particle lo <= i < hi: total force, then (mode > 0) one integration stage; returns
    the non-finite count.

    p: the packed model (mass, inverse mass, fixed flags, gravity, global damping gamma, the
    virtual law's creep / relax / eps / damping, the first Verlet stage's acceleration a0).
    anchors, anchor_v (N, 3) float64: the kinematics (rest positions, their velocities).
    fext (N, 3) float64 (read when has_fext). dt: time step.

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
    unpredictable); terms switched off are multiplied by zero (exact for finite values).
    LLVM keeps most of these loops scalar (checked on the optimized IR: its runtime-check
    limits with this many arrays); written one loop per function it did vectorize them, at
    the same 11-12 ns per particle (the stride-3 AoS loads and stores cost their shuffles),
    so they stay fused. No calls with array arguments and no views inside the loops (numba
    reference-counts each of them).
    """
    a0, mass, inv_mass, fixed, gravity, use_gravity = p.a0, p.mass, p.inv_mass, p.fixed, p.gravity, p.use_gravity
    virtual_on, continuous, creep, relax, eps, cvirt = p.virtual_on, p.continuous, p.creep, p.relax, p.eps, p.cvirt
    gamma = p.gamma
    nbad = 0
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
    nchunks = (hi - lo + _CHUNK - 1) // _CHUNK
    for cb in prange(nchunks):
        c0 = np.uint64(lo + cb * _CHUNK)
        c1 = np.uint64(min(hi, lo + cb * _CHUNK + _CHUNK))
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


_particle_pass_serial = njit(**JIT)(clone_function(_particle_loop, "_particle_pass_serial"))
_particle_pass_parallel = njit(**JIT, parallel=True)(
    clone_function(_particle_loop, "_particle_pass_parallel")
)
