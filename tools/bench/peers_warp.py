"""The Warp peer's kernels (``tissue bench --peers``), written as Warp's own mass-spring
examples write them: one thread per spring with ``wp.atomic_add`` / ``wp.atomic_sub`` into the
force array, then one thread per particle integrating (symplectic Euler) and zeroing the force.

No ``from __future__ import annotations`` here: Warp reads the annotations as types.
Equations: see :mod:`tissue_tools.bench.peers`. Arrays: x, v, x0, f (N,) vec3; pairs (S, 2)
int32; rest, ke, kd (S,) and m, inv_m (N,) scalars; float64 (vec3d) or float32 (vec3f).
"""

import warp as wp

__all__ = ["warp_kernels"]


def _make(vec, scal):
    @wp.kernel
    def springs(x: wp.array(dtype=vec), v: wp.array(dtype=vec), pairs: wp.array(dtype=wp.int32, ndim=2),
                rest: wp.array(dtype=scal), ke: wp.array(dtype=scal), kd: wp.array(dtype=scal),
                f: wp.array(dtype=vec)):  # fmt: skip
        s = wp.tid()
        a = pairs[s, 0]
        b = pairs[s, 1]
        d = x[b] - x[a]
        ln = wp.length(d)
        e = d / ln
        g = ke[s] * (ln - rest[s]) + kd[s] * wp.dot(v[b] - v[a], e)
        wp.atomic_add(f, a, g * e)
        wp.atomic_sub(f, b, g * e)

    @wp.kernel
    def integrate(x: wp.array(dtype=vec), v: wp.array(dtype=vec), x0: wp.array(dtype=vec),
                  m: wp.array(dtype=scal), inv_m: wp.array(dtype=scal), f: wp.array(dtype=vec),
                  kv: scal, cv: scal, gamma: scal, dt: scal):  # fmt: skip
        i = wp.tid()
        fi = f[i] - kv * (x[i] - x0[i]) - (cv + gamma * m[i]) * v[i]
        f[i] = vec()
        vi = v[i] + fi * (inv_m[i] * dt)
        v[i] = vi
        x[i] = x[i] + vi * dt

    return springs, integrate


def warp_kernels(precision: str = "float64"):
    """``(springs kernel, integrate kernel, vec type, scalar type)`` for ``precision``."""
    vec, scal = (wp.vec3f, wp.float32) if precision == "float32" else (wp.vec3d, wp.float64)
    return (*_make(vec, scal), vec, scal)
