"""Compiled (numba) backend of the force sum and the integrators (issue 5).

The NumPy code in :mod:`tissue.physics.forces` / :mod:`tissue.physics.integrators`
is the REFERENCE; this module computes the same quantities with numba kernels
(``@njit(cache=True, fastmath=False)``) and is tested equal to it to 1e-12
(relative) for every law, the virtual springs (creep / relaxation), damping,
fixed particles and drags (tests/physics/test_fast.py).

Design (chosen by measurement, see ``tissue bench``):

* springs: ONE pass over the flat :class:`~tissue.physics.model.SpringSet`
  (in its own order, which is cache friendly), computing each spring once and
  scattering ``+g e`` / ``-g e`` to its two ends. The law is constant over a
  segment (one family), so the per-spring law code is never read. Parallel
  variant (``prange``): the spring range is cut into T contiguous chunks, chunk
  0 scatters into the force buffer and chunk t > 0 into a private buffer
  ``buf[t-1]`` (privatised scatter, no atomics, no colouring needed); the
  particle pass adds and re-zeroes the private buffers.
* particles: one pass that adds gravity, the virtual body spring (creep /
  relaxation branch, C1 ramp of h3), the global damping, the external forces,
  and then -- fused -- integrates (explicit / symplectic / Verlet stages),
  imposes the fixed particles, checks finiteness and updates the virtual
  springs' direction flags. A whole explicit step is two passes over memory.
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
#: on the shared 2-core machines (load average 5-7 from other jobs): a prange region then
#: costs ~10 ms of thread hand-off (12 ms per step at N = 16..64 against 0.04-0.6 ms serial),
#: so the default is serial everywhere; pass ``FastKernel(model, parallel=True)`` on an idle
#: multi-core machine (bench reports both).
PARALLEL_MIN_SPRINGS = 10**12

#: integrator names the fused kernel implements
FUSED_SCHEMES = ("explicit", "symplectic", "verlet", "implicit")

_TINY = 1e-300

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


@njit(cache=True, fastmath=False)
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


@njit(cache=True, fastmath=False)
def _law_derivative(code, dl, k, h):
    """df/ddl of :func:`_law`."""
    if code == 0:
        return k
    if code == 1:
        return k + 2.0 * h * abs(dl)
    return k * math.exp(h * abs(dl))


@njit(cache=True, fastmath=False)
def _springs_range(lo, hi, code, x, v, pairs, rest, k, c, h, out):
    """Scatter the forces of springs lo..hi-1 (one law ``code``) into out (N, 3)."""
    for s in range(lo, hi):
        a = pairs[s, 0]
        b = pairs[s, 1]
        d0 = x[b, 0] - x[a, 0]
        d1 = x[b, 1] - x[a, 1]
        d2 = x[b, 2] - x[a, 2]
        ln = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        inv = 1.0 / ln if ln > _TINY else 0.0
        e0 = d0 * inv
        e1 = d1 * inv
        e2 = d2 * inv
        g = _law(code, ln - rest[s], k[s], h[s])
        cs = c[s]
        if cs != 0.0:
            g += cs * ((v[b, 0] - v[a, 0]) * e0 + (v[b, 1] - v[a, 1]) * e1 + (v[b, 2] - v[a, 2]) * e2)
        f0 = g * e0
        f1 = g * e1
        f2 = g * e2
        out[a, 0] += f0
        out[a, 1] += f1
        out[a, 2] += f2
        out[b, 0] -= f0
        out[b, 1] -= f1
        out[b, 2] -= f2


@njit(cache=True, fastmath=False)
def _spring_pass_serial(x, v, pairs, rest, k, c, h, seg_lo, seg_hi, seg_code, out):
    for q in range(len(seg_lo)):
        _springs_range(seg_lo[q], seg_hi[q], seg_code[q], x, v, pairs, rest, k, c, h, out)


@njit(cache=True, fastmath=False, parallel=True)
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


@njit(cache=True, fastmath=False)
def _phi(ln, h1, h2, h3, eps):
    """Virtual spring magnitude ``h1 l^2 + h2 l + h3 ramp(l / eps)`` (laws.virtual_magnitude)."""
    s = ln / eps
    sc = s if s < 1.0 else 1.0
    return h1 * ln * ln + h2 * ln + h3 * (sc * sc * (3.0 - 2.0 * sc))


@njit(cache=True, fastmath=False)
def _switch_scale(d0, d1, d2, creep, relax, eps):
    """``phi_creep(l) / phi_relax(l)`` at an extend -> shorten switch (1 where phi_relax = 0)."""
    ln = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    pc = _phi(ln, creep[0], creep[1], creep[2], eps)
    pr = _phi(ln, relax[0], relax[1], relax[2], eps)
    return pc / pr if pr > _TINY else 1.0


@njit(cache=True, fastmath=False)
def _drag_pass(x, v, idx, w, offs, did, targets, stiff, damp, maxf, out):
    """Add every drag entry q: f = w r min(1, max_force/|r|), r = k (target + off - x) - c v."""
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
        out[i, 0] += ws * r0
        out[i, 1] += ws * r1
        out[i, 2] += ws * r2


def _particle_loop(mode, dt, x, v, v0, F, buf, a0, mass, inv_mass, fixed, gravity, use_gravity,
                   anchors, anchor_v, ext_in, sc_in, virtual_on, continuous, creep, relax, eps, cvirt,
                   gamma, fext, has_fext, x_out, v_out, ext_out, sc_out, a_out):  # fmt: skip
    """Per particle i: total force, then (mode > 0) one integration stage; returns the non-finite count.

    mode 0 forces only (into a_out); 1 explicit; 2 symplectic; 3 Verlet stage 1 (a0 -> a_out,
    predicted state -> x_out, v_out); 4 Verlet stage 2 (forces at the predicted state x, v;
    v' = v0 + dt/2 (a0 + a1), x' = x). Virtual springs: creep law where ext_in, else
    sc_in * relax; after the stage (mode != 3) the direction flag and, with ``continuous``,
    the relaxation factor are updated as forces.update_directions / relax_scales do. The loop body is written out (no helper call with
    array arguments: numba would reference-count each of them per particle).
    """
    nbad = 0
    inv_eps = 1.0 / eps
    for i in prange(len(x)):
        f0 = F[i, 0]
        f1 = F[i, 1]
        f2 = F[i, 2]
        for t in range(buf.shape[0]):
            f0 += buf[t, i, 0]
            f1 += buf[t, i, 1]
            f2 += buf[t, i, 2]
            buf[t, i, 0] = 0.0
            buf[t, i, 1] = 0.0
            buf[t, i, 2] = 0.0
        m = mass[i]
        if use_gravity:
            f0 += m * gravity[0]
            f1 += m * gravity[1]
            f2 += m * gravity[2]
        if virtual_on and not fixed[i]:
            d0 = x[i, 0] - anchors[i, 0]
            d1 = x[i, 1] - anchors[i, 1]
            d2 = x[i, 2] - anchors[i, 2]
            ln = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            if ext_in[i]:
                h1, h2, h3 = creep[0], creep[1], creep[2]
            else:
                sci = sc_in[i]
                h1, h2, h3 = relax[0] * sci, relax[1] * sci, relax[2] * sci
            s = ln * inv_eps
            if s < 1.0:
                r_over_l = s * (3.0 - 2.0 * s) * inv_eps
            else:
                r_over_l = 1.0 / ln
            phi_l = h1 * ln + h2 + h3 * r_over_l
            g0 = -phi_l * d0
            g1 = -phi_l * d1
            g2 = -phi_l * d2
            if cvirt != 0.0:
                g0 -= cvirt * (v[i, 0] - anchor_v[i, 0])
                g1 -= cvirt * (v[i, 1] - anchor_v[i, 1])
                g2 -= cvirt * (v[i, 2] - anchor_v[i, 2])
            f0 += g0
            f1 += g1
            f2 += g2
        if gamma != 0.0:
            gm = gamma * m
            f0 -= gm * v[i, 0]
            f1 -= gm * v[i, 1]
            f2 -= gm * v[i, 2]
        if has_fext:
            f0 += fext[i, 0]
            f1 += fext[i, 1]
            f2 += fext[i, 2]
        if mode == 0:
            a_out[i, 0] = f0
            a_out[i, 1] = f1
            a_out[i, 2] = f2
            continue
        im = inv_mass[i]
        ax = f0 * im
        ay = f1 * im
        az = f2 * im
        half = 0.5 * dt * dt
        if mode == 1:  # article explicit
            xo0 = x[i, 0] + v[i, 0] * dt + half * ax
            xo1 = x[i, 1] + v[i, 1] * dt + half * ay
            xo2 = x[i, 2] + v[i, 2] * dt + half * az
            vo0 = v[i, 0] + ax * dt
            vo1 = v[i, 1] + ay * dt
            vo2 = v[i, 2] + az * dt
        elif mode == 2:  # symplectic Euler
            vo0 = v[i, 0] + ax * dt
            vo1 = v[i, 1] + ay * dt
            vo2 = v[i, 2] + az * dt
            xo0 = x[i, 0] + vo0 * dt
            xo1 = x[i, 1] + vo1 * dt
            xo2 = x[i, 2] + vo2 * dt
        elif mode == 3:  # Verlet stage 1: a0 and the predicted (mid) state
            a_out[i, 0] = ax
            a_out[i, 1] = ay
            a_out[i, 2] = az
            xo0 = x[i, 0] + v[i, 0] * dt + half * ax
            xo1 = x[i, 1] + v[i, 1] * dt + half * ay
            xo2 = x[i, 2] + v[i, 2] * dt + half * az
            vo0 = v[i, 0] + ax * dt
            vo1 = v[i, 1] + ay * dt
            vo2 = v[i, 2] + az * dt
        else:  # Verlet stage 2: forces at mid, x' = mid x, v' = v0 + dt/2 (a0 + a1)
            hd = 0.5 * dt
            vo0 = v0[i, 0] + hd * (a0[i, 0] + ax)
            vo1 = v0[i, 1] + hd * (a0[i, 1] + ay)
            vo2 = v0[i, 2] + hd * (a0[i, 2] + az)
            xo0 = x[i, 0]
            xo1 = x[i, 1]
            xo2 = x[i, 2]
        if fixed[i]:
            xo0, xo1, xo2 = anchors[i, 0], anchors[i, 1], anchors[i, 2]
            vo0, vo1, vo2 = anchor_v[i, 0], anchor_v[i, 1], anchor_v[i, 2]
        x_out[i, 0] = xo0
        x_out[i, 1] = xo1
        x_out[i, 2] = xo2
        v_out[i, 0] = vo0
        v_out[i, 1] = vo1
        v_out[i, 2] = vo2
        prev = ext_in[i]
        sco = sc_in[i]
        new = prev
        if virtual_on and mode != 3:
            sd = ((vo0 - anchor_v[i, 0]) * (xo0 - anchors[i, 0]) + (vo1 - anchor_v[i, 1]) * (xo1 - anchors[i, 1])
                  + (vo2 - anchor_v[i, 2]) * (xo2 - anchors[i, 2]))  # fmt: skip
            if sd > 0.0:
                new = True
            elif sd < 0.0:
                new = False
            if continuous:
                if new and not prev:
                    sco = 1.0
                elif prev and not new:
                    sco = _switch_scale(xo0 - anchors[i, 0], xo1 - anchors[i, 1], xo2 - anchors[i, 2],
                                        creep, relax, eps)  # fmt: skip
        ext_out[i] = new
        sc_out[i] = sco
        ok = (math.isfinite(xo0) and math.isfinite(xo1) and math.isfinite(xo2) and math.isfinite(vo0)
              and math.isfinite(vo1) and math.isfinite(vo2))  # fmt: skip
        if not ok:
            nbad += 1
    return nbad


def _clone(fn, name):
    """A copy of a plain function under another name (two dispatchers, two cache entries)."""
    g = types.FunctionType(fn.__code__, fn.__globals__, name, fn.__defaults__, fn.__closure__)
    g.__qualname__ = name
    g.__doc__ = fn.__doc__
    return g


_particle_pass_serial = njit(cache=True, fastmath=False)(_clone(_particle_loop, "_particle_pass_serial"))
_particle_pass_parallel = njit(cache=True, fastmath=False, parallel=True)(
    _clone(_particle_loop, "_particle_pass_parallel")
)


# ----------------------------------------------------------------- implicit (matrix-free)


@njit(cache=True, fastmath=False)
def _implicit_blocks(x, pairs, rest, k, c, h, seg_lo, seg_hi, seg_code, dt, definite, Bs):
    """Per spring the symmetric block B_s = dt c e e^T + dt^2 J_s, stored (S, 6): xx yy zz xy xz yz."""
    dt2 = dt * dt
    for q in range(len(seg_lo)):
        code = seg_code[q]
        for s in range(seg_lo[q], seg_hi[q]):
            a = pairs[s, 0]
            b = pairs[s, 1]
            d0 = x[b, 0] - x[a, 0]
            d1 = x[b, 1] - x[a, 1]
            d2 = x[b, 2] - x[a, 2]
            ln = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            inv = 1.0 / ln if ln > _TINY else 0.0
            e0 = d0 * inv
            e1 = d1 * inv
            e2 = d2 * inv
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


@njit(cache=True, fastmath=False)
def _implicit_diag_virtual(x, anchors, ext_in, sc_in, fixed, creep, relax, eps, cvirt, dt, Dg):
    """Add the virtual springs' blocks dt^2 Kv + dt c I (Kv = phi' e e^T + phi/l (I - e e^T)) to Dg (N, 6)."""
    dt2 = dt * dt
    for i in range(len(x)):
        if fixed[i]:
            continue
        d0 = x[i, 0] - anchors[i, 0]
        d1 = x[i, 1] - anchors[i, 1]
        d2 = x[i, 2] - anchors[i, 2]
        ln = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        inv = 1.0 / ln if ln > _TINY else 0.0
        e0 = d0 * inv
        e1 = d1 * inv
        e2 = d2 * inv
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


@njit(cache=True, fastmath=False)
def _bmul(bxx, byy, bzz, bxy, bxz, byz, p0, p1, p2):
    """Symmetric 3x3 block (xx yy zz xy xz yz) times (p0, p1, p2); scalars only (no refcounts)."""
    return (bxx * p0 + bxy * p1 + bxz * p2,
            bxy * p0 + byy * p1 + byz * p2,
            bxz * p0 + byz * p1 + bzz * p2)  # fmt: skip


@njit(cache=True, fastmath=False)
def _amul(p, pairs, Bs, Dg, mass, fixed, y):
    """y = A p with A = M + sum_s B_s (graph Laplacian form) + Dg, rows of fixed particles zeroed."""
    _amul_full(p, pairs, Bs, Dg, mass, y)
    for i in range(len(p)):
        if fixed[i]:
            y[i, 0] = 0.0
            y[i, 1] = 0.0
            y[i, 2] = 0.0


@njit(cache=True, fastmath=False)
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


@njit(cache=True, fastmath=False)
def _amul_full(p, pairs, Bs, Dg, mass, y):
    """y = A p over all particles (no row masking)."""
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


@njit(cache=True, fastmath=False)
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


@njit(cache=True, fastmath=False)
def _stiffness_times(v, pairs, Bs_k, Dg_k, y):
    """y = -K v from the pure-stiffness blocks (dt^2 scaling removed by the caller)."""
    n = len(v)
    for i in range(n):
        q0, q1, q2 = _bmul(Dg_k[i, 0], Dg_k[i, 1], Dg_k[i, 2], Dg_k[i, 3], Dg_k[i, 4], Dg_k[i, 5],
                           v[i, 0], v[i, 1], v[i, 2])
        y[i, 0] = q0
        y[i, 1] = q1
        y[i, 2] = q2
    for s in range(len(pairs)):
        a = pairs[s, 0]
        b = pairs[s, 1]
        q0, q1, q2 = _bmul(Bs_k[s, 0], Bs_k[s, 1], Bs_k[s, 2], Bs_k[s, 3], Bs_k[s, 4], Bs_k[s, 5],
                           v[a, 0] - v[b, 0], v[a, 1] - v[b, 1], v[a, 2] - v[b, 2])
        y[a, 0] += q0
        y[a, 1] += q1
        y[a, 2] += q2
        y[b, 0] -= q0
        y[b, 1] -= q1
        y[b, 2] -= q2


@njit(cache=True, fastmath=False)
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
        prev = ext_in[i]
        sco = sc_in[i]
        new = prev
        if virtual_on:
            sd = ((vo0 - anchor_v[i, 0]) * (xo0 - anchors[i, 0]) + (vo1 - anchor_v[i, 1]) * (xo1 - anchors[i, 1])
                  + (vo2 - anchor_v[i, 2]) * (xo2 - anchors[i, 2]))  # fmt: skip
            if sd > 0.0:
                new = True
            elif sd < 0.0:
                new = False
            if continuous:
                if new and not prev:
                    sco = 1.0
                elif prev and not new:
                    sco = _switch_scale(xo0 - anchors[i, 0], xo1 - anchors[i, 1], xo2 - anchors[i, 2],
                                        creep, relax, eps)  # fmt: skip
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
    least :data:`PARALLEL_MIN_SPRINGS` springs).

    ``supported`` is False when a family uses a custom law (code -1): callers
    then keep the NumPy reference.
    """

    def __init__(self, model, parallel: bool | None = None):
        if not NUMBA_AVAILABLE:
            raise ParameterError("backend 'numba': numba is not importable")
        self.model = model
        s = model.springs
        self.supported = all(law.code in (0, 1, 2) for _n, law, _a, _b in s.segments)
        #: the continuous creep/relax switch (State.relax_scale) is implemented
        self.supports_relax_scale = True
        threads = numba.get_num_threads()
        if parallel is None:
            parallel = threads > 1 and s.count >= PARALLEL_MIN_SPRINGS
        self.parallel = bool(parallel) and threads > 1
        n = model.n
        self._F = np.zeros((n, 3))
        self._a0 = np.zeros((n, 3))
        self._mx = np.zeros((n, 3))
        self._mv = np.zeros((n, 3))
        self._mext = np.zeros(n, dtype=bool)
        self._msc = np.ones(n)
        self._msc2 = np.ones(n)
        self._ones = np.ones(n)
        self._buf = np.zeros((threads - 1 if self.parallel else 0, n, 3))
        self._dummy3 = np.zeros((1, 3))
        self._segkey = None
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
        """The spring pairs as int32 (8 B per spring instead of 16: less memory traffic)."""
        p = self.model.springs.pairs
        if self._p32_src is not p or self._p32.shape != p.shape:
            self._p32 = np.ascontiguousarray(p, dtype=np.int32)
            self._p32_src = p
        return self._p32

    def _spring_pass(self, x, v, out):
        s = self.model.springs
        lo, hi, code = self._segments()
        out[:] = 0.0
        if s.count == 0:
            return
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
        return kern(mode, dt, x, v, v0, self._F, self._buf, self._a0, m.mass, m.inv_mass, m.fixed,
                    m.gravity, bool(m.gravity.any()), m.rest, m.anchor_velocity, ext_in, sc_in,
                    virtual_on, continuous, m.creep, m.relax, eps, cvirt, float(m.global_damping),
                    fext, has_fext, x_out, v_out, ext_out, sc_out, a_out)  # fmt: skip

    # ------------------------------------------------------------------ API
    def forces(self, state, control=None, out: np.ndarray | None = None) -> np.ndarray:
        """Total force (N, 3) float64, equal to forces.compute_forces (same conventions)."""
        x, v = state.x, state.v
        if out is None:
            out = np.zeros_like(x)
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
                "Bs": np.zeros((S, 6)), "Bk": np.zeros((S, 6)), "Dg": np.zeros((n, 6)),
                "Dk": np.zeros((n, 6)), "dv": np.zeros((n, 3)), "r": np.zeros((n, 3)),
                "z": np.zeros((n, 3)), "p": np.zeros((n, 3)), "ap": np.zeros((n, 3)),
                "diag": np.zeros((n, 3)), "kv": np.zeros((n, 3)),
            }  # fmt: skip
        w = self._implicit
        sp_ = m.springs
        lo, hi, code = self._segments()
        definite = bool(getattr(integ, "definite", True))
        F = self.forces(s, control, out=w["r"].copy())
        virtual_on, continuous, eps, cvirt = self._virtual()
        sc = _scale_of(s, self._ones)
        # pure stiffness blocks (dt = 1, c = 0 -> B = J) for the K v term of the right-hand side
        Bk, Dk = w["Bk"], w["Dk"]
        zero_c = np.zeros(sp_.count) if "zc" not in w or len(w["zc"]) != sp_.count else w["zc"]
        w["zc"] = zero_c
        _implicit_blocks(s.x, sp_.pairs, sp_.rest, sp_.k, zero_c, sp_.h, lo, hi, code, 1.0, definite, Bk)
        Dk[:] = 0.0
        if virtual_on:
            _implicit_diag_virtual(s.x, m.rest, s.extending, sc, m.fixed, m.creep, m.relax, eps, 0.0, 1.0, Dk)
        drag_blocks = _drag_blocks(s.x, s.v, control)
        for idx, Dk6, _Dc6 in drag_blocks:
            np.add.at(Dk, idx, Dk6)
        kv = w["kv"]
        _stiffness_times(s.v, sp_.pairs, Bk, Dk, kv)  # kv = -K v
        rhs = F - dt * kv  # F + dt K v
        # system blocks: A = M + Lap(dt c ee^T + dt^2 J) + diag(dt^2 Kv + dt (cv + gamma m))
        Bs, Dg = w["Bs"], w["Dg"]
        _implicit_blocks(s.x, sp_.pairs, sp_.rest, sp_.k, sp_.c, sp_.h, lo, hi, code, dt, definite, Bs)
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
        iters = _implicit_solve(s.x, s.v, rhs, sp_.pairs, Bs, Dg, m.mass, m.fixed, m.anchor_velocity,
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
    from tissue.physics.params import FamilyParams, PhysicsParams

    t0 = time.perf_counter()
    grid = np.stack(np.meshgrid(np.arange(4.0), np.arange(4.0), indexing="ij"), -1)
    lat = np.concatenate([grid, np.zeros((4, 4, 1))], -1)
    fams = {"structural": FamilyParams(k=1.0, c=0.1), "shear": FamilyParams(k=1.0, law="dynamic", h=1.0),
            "bending": FamilyParams(k=1.0, law="exponential", h=0.5)}  # fmt: skip
    model = build_model(lat, PhysicsParams(families=fams, global_damping=0.1))
    for name in FUSED_SCHEMES:
        integ = make_integrator(name, model, backend="numba")
        a, b = model.initial_state(), model.initial_state()
        integ.step(a, b, None, 1e-3)
    return time.perf_counter() - t0
