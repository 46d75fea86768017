"""THE force computation of the mass-spring model (article eq. 20) and its Jacobians.

    F_i = sum_springs f_s e_s + f_virtual,i - gamma m_i v_i + m_i g + f_external,i + f_drag,i

Everything is vectorised over flat arrays. :func:`compute_forces` composes the
pure array kernels below; the compiled backend (:mod:`tissue.physics.fast`) computes
the same sum:

    spring_forces(x, v, pairs, rest, k, c, h, segments, out, incidence=None)
    virtual_forces(x, v, anchors, anchor_v, extending, free_index, creep, relax, eps, c, out)
    drag_forces(x, v, indices, weights, offsets, target, stiffness, damping, max_force, out)
    virtual_directions(x, v, anchors, anchor_v, previous)

Conventions: positions x and velocities v are (N, 3) float64; ``pairs`` (S, 2)
int64 with ``e_s = (x_b - x_a) / l`` so a spring in tension (f > 0) pulls a
towards b; damping along the spring is ``c (v_b - v_a) . e``. Fixed particles
get forces too (reactions); integrators ignore them. The anchors and their velocities
come from the step's :class:`~tissue.physics.state.Kinematics` (``control.kinematics``,
else the model's own: :func:`~tissue.physics.state.kinematics_of`).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from tissue.physics.laws import virtual_energy, virtual_magnitude
from tissue.physics.state import kinematics_of

__all__ = [
    "compute_forces",
    "drag_forces",
    "drag_total",
    "force_jacobians",
    "kinetic_energy",
    "potential_energy",
    "relax_scales",
    "residual",
    "spring_forces",
    "spring_geometry",
    "total_momentum",
    "update_directions",
    "virtual_directions",
    "virtual_forces",
]

_TINY = 1e-300


# ---------------------------------------------------------------------------
# pure array kernels
# ---------------------------------------------------------------------------


def spring_geometry(x: np.ndarray, pairs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Spring vectors: ``d = x_b - x_a`` (S, 3), lengths ``l`` (S,), unit ``e`` (S, 3).

    A zero-length spring gets ``e = 0`` (no direction, no force), never NaN.
    """
    d = x[pairs[:, 1]] - x[pairs[:, 0]]
    ln = np.sqrt(np.einsum("ij,ij->i", d, d))
    inv_l = np.divide(1.0, ln, out=np.zeros_like(ln), where=ln > _TINY)
    return d, ln, d * inv_l[:, None]


def _spring_scalar(x, v, pairs, rest, k, c, h, segments):
    """Scalar spring forces g = f_law(dl) + c dv.e (S,), plus geometry (l, e) and dl."""
    _, ln, e = spring_geometry(x, pairs)
    dl = ln - rest
    g = np.empty_like(ln)
    for _name, law, s0, s1 in segments:
        g[s0:s1] = law.force(dl[s0:s1], k[s0:s1], h[s0:s1])
    if v is not None and c.any():
        dv = v[pairs[:, 1]] - v[pairs[:, 0]]
        g += c * np.einsum("ij,ij->i", dv, e)
    return g, ln, e, dl


def spring_forces(
    x: np.ndarray,
    v: np.ndarray | None,
    pairs: np.ndarray,
    rest: np.ndarray,
    k: np.ndarray,
    c: np.ndarray,
    h: np.ndarray,
    segments,
    out: np.ndarray,
    incidence: sp.spmatrix | None = None,
) -> np.ndarray:
    """Add all spring forces to ``out`` (N, 3) float64 and return it.

    Per spring s = (a, b): ``g = f_law(l - l0; k, h) + c (v_b - v_a).e``,
    ``F_a += g e``, ``F_b -= g e`` (article eq. 10 with a stiffness law).
    x, v: (N, 3) float64 (v None = no damping); pairs (S, 2) int64; rest, k,
    c, h: (S,) float64; segments: tuple of (name, law, start, stop) slices
    sharing one law. incidence: optional (N, S) sparse matrix (+1 at a, -1 at b)
    for the scatter; otherwise ``np.bincount`` is used.
    """
    if len(pairs) == 0:
        return out
    g, _, e, _ = _spring_scalar(x, v, pairs, rest, k, c, h, segments)
    ge = g[:, None] * e
    if incidence is not None:
        out += incidence @ ge
    else:
        n = len(out)
        for comp in range(3):
            out[:, comp] += np.bincount(pairs[:, 0], ge[:, comp], n) - np.bincount(
                pairs[:, 1], ge[:, comp], n
            )
    return out


def _virtual_coeffs(extending, relax_scale, creep, relax):
    """Per-particle (h1, h2, h3): creep where extending, else relax * relax_scale."""
    ext = extending[:, None]
    h = np.where(ext, creep[None, :], relax[None, :] * relax_scale[:, None])
    return h[:, 0], h[:, 1], h[:, 2]


def virtual_forces(
    x: np.ndarray,
    v: np.ndarray | None,
    anchors: np.ndarray,
    anchor_v: np.ndarray,
    extending: np.ndarray,
    relax_scale: np.ndarray,
    free_index: np.ndarray,
    creep: np.ndarray,
    relax: np.ndarray,
    eps: float,
    c: float,
    out: np.ndarray,
) -> np.ndarray:
    """Add the virtual body spring forces of the free particles to ``out`` (N, 3).

    ``F_i = -phi(l_i) e_i - c (v_i - v_anchor,i)`` with ``d_i = x_i - anchor_i``,
    ``l_i = |d_i|``, ``e_i = d_i / l_i`` and
    ``phi = h1 l^2 + h2 l + h3 ramp(l/eps)``, (h1, h2, h3) = ``creep`` (3,) where
    ``extending[i]`` else ``relax_scale[i] * relax`` (3,). anchors, anchor_v:
    (N, 3) float64; extending (N,) bool; relax_scale (N,) float64; free_index
    (F,) int64; eps (length) > 0; c >= 0.
    """
    idx = free_index
    d = x[idx] - anchors[idx]
    ln = np.sqrt(np.einsum("ij,ij->i", d, d))
    h1, h2, h3 = _virtual_coeffs(extending[idx], relax_scale[idx], creep, relax)
    _, _, phi_l = virtual_magnitude(ln, h1, h2, h3, eps)
    f = -phi_l[:, None] * d
    if c and v is not None:
        f -= c * (v[idx] - anchor_v[idx])
    out[idx] += f
    return out


def virtual_directions(
    x: np.ndarray, v: np.ndarray, anchors: np.ndarray, anchor_v: np.ndarray, previous: np.ndarray
) -> np.ndarray:
    """Direction flags of the virtual springs, (N,) bool: True = extending (creep law).

    ``s_i = (v_i - v_anchor,i) . (x_i - anchor_i)`` = l dl/dt: extending when
    s > 0, shortening when s < 0 (plain sign test, no hysteresis band); when
    s == 0 exactly (at rest, or on the anchor) the previous flag is kept.
    """
    s = np.einsum("ij,ij->i", v - anchor_v, x - anchors)
    return np.where(s > 0.0, True, np.where(s < 0.0, False, previous))


def drag_forces(
    x: np.ndarray,
    v: np.ndarray | None,
    indices: np.ndarray,
    weights: np.ndarray,
    offsets: np.ndarray,
    target: np.ndarray,
    stiffness: float,
    damping: float,
    max_force: float,
    out: np.ndarray,
) -> np.ndarray:
    """Add the drag force to ``out`` (N, 3).

    ``r_q = stiffness (target + offset_q - x_q) - damping v_q``;
    ``f_q = w_q r_q min(1, max_force / |r_q|)`` on particle ``indices[q]``
    (K,) int64 (unique), weights (K,) summing to 1, offsets (K, 3), target (3,).
    """
    out[indices] += _drag_terms(x, v, indices, weights, offsets, target, stiffness, damping, max_force)
    return out


def drag_total(x, v, indices, weights, offsets, target, stiffness, damping, max_force) -> np.ndarray:
    """``sum_q f_q`` (3,) float64 of :func:`drag_forces` (the same arguments, no ``out``): the
    drag's total force, computed on its K particles only."""
    return _drag_terms(x, v, indices, weights, offsets, target, stiffness, damping, max_force).sum(axis=0)


def _drag_terms(x, v, indices, weights, offsets, target, stiffness, damping, max_force) -> np.ndarray:
    """The drag's ``f_q`` (K, 3) float64 (:func:`drag_forces`)."""
    r = stiffness * (target[None, :] + offsets - x[indices])
    if damping and v is not None:
        r -= damping * v[indices]
    n = np.sqrt(np.einsum("ij,ij->i", r, r))
    scale = np.minimum(1.0, np.divide(max_force, n, out=np.ones_like(n), where=n > max_force))
    return (weights * scale)[:, None] * r


# ---------------------------------------------------------------------------
# model-level composition
# ---------------------------------------------------------------------------


def compute_forces(model, state, control=None, out: np.ndarray | None = None) -> np.ndarray:
    """Total force on every particle, (N, 3) float64 (article eq. 20). THE single force sum.

    model: Model; state: State (x, v, extending); control: Control or None (its
    kinematics, else the model's, gives the anchors). out: optional (N, 3) float64 buffer
    (overwritten). Fixed particles' rows hold their reaction forces (integrators ignore them).
    """
    x, v = state.x, state.v
    if out is None:
        out = np.zeros_like(x)
    else:
        out[:] = 0.0
    if model.gravity.any():
        out += model.mass[:, None] * model.gravity[None, :]
    s = model.springs
    spring_forces(x, v, s.pairs, s.rest, s.k, s.c, s.h, s.segments, out, model.incidence)
    vp = model.virtual
    if vp is not None:
        kin = kinematics_of(model, control)
        virtual_forces(
            x, v, kin.rest, kin.velocity, state.extending, state.relax_scale,
            model.free_index,
            model.creep, model.relax, vp.eps, vp.c, out,
        )  # fmt: skip
    if model.global_damping:
        out -= (model.global_damping * model.mass)[:, None] * v
    if control is not None:
        if control.forces is not None:
            out += control.forces
        for dr in control.all_drags():
            drag_forces(
                x, v, dr.indices, dr.weights, dr.offsets, dr.target,
                dr.stiffness, dr.damping, dr.max_force, out,
            )  # fmt: skip
    return out


def relax_scales(
    x: np.ndarray,
    anchors: np.ndarray,
    previous: np.ndarray,
    new: np.ndarray,
    scale: np.ndarray,
    creep: np.ndarray,
    relax: np.ndarray,
    eps: float,
) -> np.ndarray:
    """Relaxation-law factors after a direction update, (N,) float64.

    A particle switching extend -> shorten (``previous & ~new``) gets
    ``phi_creep(l) / phi_relax(l)`` at its current offset l (1 where phi_relax = 0),
    so the virtual force is continuous; one switching to extending gets 1;
    the others keep ``scale``.
    """
    out = np.where(new & ~previous, 1.0, scale)
    sw = np.nonzero(previous & ~new)[0]
    if len(sw):
        d = x[sw] - anchors[sw]
        ln = np.sqrt(np.einsum("ij,ij->i", d, d))
        pc, _, _ = virtual_magnitude(ln, creep[0], creep[1], creep[2], eps)
        pr, _, _ = virtual_magnitude(ln, relax[0], relax[1], relax[2], eps)
        out[sw] = np.divide(pc, pr, out=np.ones_like(pc), where=pr > _TINY)
    return out


def update_directions(model, state, kinematics=None) -> None:
    """Update ``state.extending`` (and ``relax_scale``) in place from the sign test.

    See :func:`virtual_directions` and :func:`relax_scales`
    (the latter only with ``VirtualParams.continuous``). kinematics: the step's
    Kinematics (None: the model's own).
    """
    vp = model.virtual
    if vp is None:
        return
    kin = model.kinematics if kinematics is None else kinematics
    new = virtual_directions(state.x, state.v, kin.rest, kin.velocity, state.extending)
    if vp.continuous:
        state.relax_scale[:] = relax_scales(
            state.x, kin.rest, state.extending, new, state.relax_scale,
            model.creep, model.relax, vp.eps,
        )  # fmt: skip
    state.extending[:] = new


def residual(model, state, control=None, forces: np.ndarray | None = None) -> float:
    """Equilibrium residual: ``max_i |F_i|`` over the free particles (force units)."""
    if forces is None:
        forces = compute_forces(model, state, control)
    f = forces[model.free_index]
    if len(f) == 0:
        return 0.0
    return float(np.sqrt(np.einsum("ij,ij->i", f, f)).max())


def kinetic_energy(model, state) -> float:
    """``sum_i m_i |v_i|^2 / 2`` over the free particles (force*length)."""
    v = state.v[model.free_index]
    return float(0.5 * np.sum(model.mass[model.free_index] * np.einsum("ij,ij->i", v, v)))


def total_momentum(model, state) -> np.ndarray:
    """``sum_i m_i v_i`` over all particles, (3,) float64."""
    return (model.mass[:, None] * state.v).sum(axis=0)


def potential_energy(model, state, control=None) -> float:
    """Potential energy whose negative gradient is the conservative part of compute_forces.

    ``U = sum_s U_law(dl_s) + sum_free U_virtual(l_i) - sum_i (f_ext,i + m_i g) . x_i + U_drag``
    with the virtual springs' branch frozen at ``state.extending`` and the drag's
    clamp continued linearly (a Huber potential). Damping is not conservative
    and not included. Returns a float (force*length).
    """
    x = state.x
    s = model.springs
    U = 0.0
    if s.count:
        _, ln, _ = spring_geometry(x, s.pairs)
        dl = ln - s.rest
        for _name, law, s0, s1 in s.segments:
            U += float(np.sum(law.energy(dl[s0:s1], s.k[s0:s1], s.h[s0:s1])))
    vp = model.virtual
    if vp is not None:
        idx = model.free_index
        d = x[idx] - kinematics_of(model, control).rest[idx]
        ln = np.sqrt(np.einsum("ij,ij->i", d, d))
        h1, h2, h3 = _virtual_coeffs(
            state.extending[idx], state.relax_scale[idx], model.creep, model.relax
        )
        U += float(np.sum(virtual_energy(ln, h1, h2, h3, vp.eps)))
    if model.gravity.any():
        U -= float(np.sum(model.mass * (x @ model.gravity)))
    if control is not None:
        if control.forces is not None:
            U -= float(np.sum(control.forces * x))
        for dr in control.all_drags():
            if dr.stiffness <= 0:
                continue
            r = np.linalg.norm(dr.target[None, :] + dr.offsets - x[dr.indices], axis=1)
            rc = dr.max_force / dr.stiffness
            quad = 0.5 * dr.stiffness * r * r
            lin = dr.max_force * (r - rc) + 0.5 * dr.stiffness * rc * rc
            U += float(np.sum(dr.weights * np.where(r <= rc, quad, lin)))
    return U


# ---------------------------------------------------------------------------
# Jacobians (implicit integrator, Newton, stability estimate)
# ---------------------------------------------------------------------------


def _blocks_to_coo(p, q, blocks):
    """COO triplets of 3x3 blocks ``blocks[t]`` at block position (p[t], q[t])."""
    r = 3 * p[:, None, None] + np.arange(3)[None, :, None]
    cidx = 3 * q[:, None, None] + np.arange(3)[None, None, :]
    r, cidx = np.broadcast_arrays(r, cidx)
    return r.ravel(), cidx.ravel(), blocks.ravel()


def force_jacobians(
    model, state, control=None, geometric_damping: bool = False, definite: bool = False,
    velocity: bool = True,
) -> tuple[sp.csr_matrix, sp.csr_matrix | None]:
    """Jacobians of compute_forces: ``Kx = dF/dx`` and ``Cv = dF/dv``, each (3N, 3N) CSR.

    Row/column ``3 i + k`` is particle i, component k. Spring block (a, b):
    ``J = f'(dl) e e^T + (g / l)(I - e e^T)`` with ``g`` the spring's scalar force;
    ``dF_a/dx_b = dF_b/dx_a = J``, ``dF_a/dx_a = dF_b/dx_b = -J``; damping
    ``dF_a/dv_b = c e e^T``. Virtual spring: ``-[phi' e e^T + (phi/l)(I - e e^T)]``
    and ``-c I``; global damping ``-gamma m I``; drag (with its clamp) exact.
    The virtual springs' branch is frozen at ``state.extending``.

    geometric_damping: include the position derivative of the damping term
        (non-symmetric; Baraff-Witkin drop it). Without it ``g`` is the law force only.
    definite: clamp ``f' >= 0`` and ``g / l >= 0`` (compressed springs) so that
        ``-Kx`` is positive semi-definite (for CG); not the exact derivative then.
    velocity: False skips ``Cv`` (returned as None), for a caller that needs ``Kx`` alone.
    """
    n3 = 3 * model.n
    x, v = state.x, state.v
    rows, cols, vals = [], [], []
    crow, ccol, cval = [], [], []
    s = model.springs
    eye = np.eye(3)
    if s.count:
        pairs = s.pairs
        _, ln, e = spring_geometry(x, pairs)
        dl = ln - s.rest
        f = np.empty_like(ln)
        df = np.empty_like(ln)
        for _name, law, s0, s1 in s.segments:
            f[s0:s1] = law.force(dl[s0:s1], s.k[s0:s1], s.h[s0:s1])
            df[s0:s1] = law.derivative(dl[s0:s1], s.k[s0:s1], s.h[s0:s1])
        inv_l = np.divide(1.0, ln, out=np.zeros_like(ln), where=ln > _TINY)
        ee = e[:, :, None] * e[:, None, :]
        proj = eye[None] - ee
        g = f
        extra = None
        if geometric_damping and s.c.any():
            dv = v[pairs[:, 1]] - v[pairs[:, 0]]
            dve = np.einsum("ij,ij->i", dv, e)
            g = f + s.c * dve
            # c/l * e (dv^T P)
            dvP = np.einsum("sj,sjk->sk", dv, proj)
            extra = (s.c * inv_l)[:, None, None] * e[:, :, None] * dvP[:, None, :]
        if definite:
            df = np.maximum(df, 0.0)
            gl = np.maximum(g * inv_l, 0.0)
        else:
            gl = g * inv_l
        J = df[:, None, None] * ee + gl[:, None, None] * proj
        if extra is not None:
            J = J + extra
        a, b = pairs[:, 0], pairs[:, 1]
        for p, q, sign in ((a, b, 1.0), (b, a, 1.0), (a, a, -1.0), (b, b, -1.0)):
            r_, c_, v_ = _blocks_to_coo(p, q, sign * J)
            rows.append(r_)
            cols.append(c_)
            vals.append(v_)
        if velocity and s.c.any():
            C = s.c[:, None, None] * ee
            for p, q, sign in ((a, b, 1.0), (b, a, 1.0), (a, a, -1.0), (b, b, -1.0)):
                r_, c_, v_ = _blocks_to_coo(p, q, sign * C)
                crow.append(r_)
                ccol.append(c_)
                cval.append(v_)
    vp = model.virtual
    if vp is not None:
        idx = model.free_index
        d = x[idx] - kinematics_of(model, control).rest[idx]
        ln = np.sqrt(np.einsum("ij,ij->i", d, d))
        inv_l = np.divide(1.0, ln, out=np.zeros_like(ln), where=ln > _TINY)
        e = d * inv_l[:, None]
        h1, h2, h3 = _virtual_coeffs(
            state.extending[idx], state.relax_scale[idx], model.creep, model.relax
        )
        _, dphi, phi_l = virtual_magnitude(ln, h1, h2, h3, vp.eps)
        ee = e[:, :, None] * e[:, None, :]
        B = -((dphi - phi_l)[:, None, None] * ee + phi_l[:, None, None] * eye[None])
        r_, c_, v_ = _blocks_to_coo(idx, idx, B)
        rows.append(r_)
        cols.append(c_)
        vals.append(v_)
        if vp.c:
            dofs = (3 * idx[:, None] + np.arange(3)).ravel()
            crow.append(dofs)
            ccol.append(dofs)
            cval.append(np.full(len(dofs), -float(vp.c)))
    if model.global_damping:
        dofs = np.arange(n3)
        crow.append(dofs)
        ccol.append(dofs)
        cval.append(-model.global_damping * np.repeat(model.mass, 3))
    for dr in control.all_drags() if control is not None else ():
        rvec = dr.stiffness * (dr.target[None, :] + dr.offsets - x[dr.indices])
        if dr.damping:
            rvec = rvec - dr.damping * v[dr.indices]
        rn = np.linalg.norm(rvec, axis=1)
        clamped = rn > dr.max_force
        # d f / d r = w (I) unclamped, w M/|r| (I - r^ r^T) clamped
        safe = np.where(rn > 0, rn, 1.0)
        rh = rvec / safe[:, None]
        D = np.where(
            clamped[:, None, None],
            (dr.max_force / safe)[:, None, None] * (eye[None] - rh[:, :, None] * rh[:, None, :]),
            eye[None],
        ) * dr.weights[:, None, None]
        r_, c_, v_ = _blocks_to_coo(dr.indices, dr.indices, -dr.stiffness * D)
        rows.append(r_)
        cols.append(c_)
        vals.append(v_)
        if dr.damping:
            r_, c_, v_ = _blocks_to_coo(dr.indices, dr.indices, -dr.damping * D)
            crow.append(r_)
            ccol.append(c_)
            cval.append(v_)

    def _csr(rr, cc, vv):
        if not rr:
            return sp.csr_matrix((n3, n3))
        return sp.csr_matrix(
            (np.concatenate(vv), (np.concatenate(rr), np.concatenate(cc))), shape=(n3, n3)
        )

    return _csr(rows, cols, vals), (_csr(crow, ccol, cval) if velocity else None)
