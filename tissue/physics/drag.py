"""The drag's settings derived from the model at the grab point ("the poke").

The viewer's drag is a spring of stiffness ``k_d`` (force/length) pulling the grabbed
material point towards a target, its total force clamped to ``F_max``
(:class:`tissue.physics.state.DragForce`). Chosen from the tissue itself:

- **Grab radius** ``r = GRAB_RADIUS_SPACINGS * h`` with ``h`` the median structural
  rest length (the lattice spacing): the smooth weight ``(1 - (d / r)^2)^2`` then
  spreads the pull over about ``pi (r / h)^2 / 3 ~ 6`` particles, so the surface bends
  smoothly around the grab point instead of showing a one-vertex spike.
- **Stiffness** ``k_d = STIFFNESS_RATIO * k_t`` with ``k_t`` the tissue's effective
  stiffness at the grab point: the largest eigenvalue of the 3 x 3 condensed stiffness
  ``K_t = (W^T K^-1 W)^-1``, ``K = -dF/dx`` the tangent stiffness (force/length) of the
  particles within ``LOCAL_RINGS`` lattice steps of the grabbed ones (the others held),
  ``W`` (3n, 3) the grab weights times the identity (a force ``f`` on the grab point is
  ``w_q f`` on particle q, and the grab point moves by ``sum_q w_q u_q``). A linear
  tissue in series with the drag spring then moves the grabbed point by
  ``k_d / (k_d + k_t) = 3/4`` of the pointer's offset in its stiffest direction, and
  more in the softer ones (out of the surface).
- **Force cap** ``F_max = k_t * REACH_FRACTION * L`` with ``L`` the patch's shorter side:
  the cap stops the pull where the linear tissue would be displaced by a tenth of the
  patch, so short pulls follow the pointer and a longer one holds the force: the same
  mouse pull on a tissue made softer after the scene started moves it further (the
  setting is derived from the tissue as the scene started, 4x softer moves 2x as far
  under a 1.5 mm pull on the sample).

Units: data units (mm for the sample), force units of the model. Costs the tangent and one
banded solve of at most ``3 (2 LOCAL_RINGS + 1 + ...)^2`` unknowns per grab (~10 ms at
16 x 16 on the 2-core machine, in the simulation thread; bounded at any lattice size).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse.linalg as spla

from tissue.physics.state import grab_weights

__all__ = [
    "GRAB_RADIUS_SPACINGS",
    "LOCAL_RINGS",
    "REACH_FRACTION",
    "STIFFNESS_RATIO",
    "DragSetting",
    "Grab",
    "auto_drag_setting",
    "effective_stiffness",
    "grab_weights",
    "lattice_spacing",
    "lifted_target",
]

GRAB_RADIUS_SPACINGS = 2.5
STIFFNESS_RATIO = 3.0
REACH_FRACTION = 0.1  # a quarter moved a 4x softer tissue only 1.3x as far
LOCAL_RINGS = 6


@dataclass(frozen=True)
class DragSetting:
    """What a drag uses: stiffness (force/length), max_force (force), radius (length),
    damping (force time/length), tissue_stiffness ``k_t`` (force/length, 0 when not
    derived) and source: ``"model"`` (derived at the grab) or ``"scene"`` (the
    ``[interaction]`` numbers, ``interaction.auto = false``)."""

    stiffness: float
    max_force: float
    radius: float
    damping: float
    tissue_stiffness: float = 0.0
    source: str = "scene"

    def to_dict(self) -> dict:
        return {"stiffness": self.stiffness, "max_force": self.max_force, "radius": self.radius,
                "damping": self.damping, "tissue_stiffness": self.tissue_stiffness,
                "source": self.source}


def lattice_spacing(model) -> float:
    """Median structural-spring rest length (length); the rest lattice's median
    neighbour distance along i when the model has no structural springs."""
    sl = model.families.get("structural")
    if sl is not None and sl.stop > sl.start:
        return float(np.median(model.springs.rest[sl]))
    P, Q = model.shape
    lat = model.rest.reshape(P, Q, 3)
    d = np.linalg.norm(np.diff(lat, axis=1), axis=2) if Q > 1 else np.ones(1)
    return float(np.median(d)) or 1.0


def effective_stiffness(model, state, indices: np.ndarray, weights: np.ndarray,
                        rings: int = LOCAL_RINGS) -> np.ndarray:
    """The tissue's 3 x 3 stiffness at a weighted grab point, ``K_t = (W^T K^-1 W)^-1``.

    model: Model; state: State (the tangent is taken there); indices (K,) int64 and
    weights (K,) float64 (sum 1) of the grabbed particles. ``K = -dF/dx`` restricted to
    the free particles within ``rings`` lattice steps (Chebyshev) of a grabbed one; the
    rest are held where they are (a slight over-estimate of the stiffness for big
    lattices, exact when the neighbourhood covers the lattice). Returns (3, 3) float64
    (force/length), symmetric.
    """
    from tissue.physics.forces import force_jacobians

    P, Q = model.shape
    ii, jj = np.divmod(np.asarray(indices, dtype=np.int64), Q)
    near = np.zeros((P, Q), dtype=bool)
    for i, j in zip(ii, jj, strict=True):
        near[max(0, i - rings):i + rings + 1, max(0, j - rings):j + rings + 1] = True
    sub = np.nonzero(near.reshape(-1) & model.free)[0]
    grabbed = np.asarray(indices)[np.isin(indices, sub)]
    if len(grabbed) == 0:
        return np.zeros((3, 3))
    kx, _ = force_jacobians(model, state, velocity=False)
    dofs = (3 * sub[:, None] + np.arange(3)).reshape(-1)
    K = -kx[dofs][:, dofs]
    K = 0.5 * (K + K.T)
    pos = {int(p): k for k, p in enumerate(sub)}
    W = np.zeros((len(dofs), 3))
    for q, wq in zip(indices, weights, strict=True):
        if int(q) in pos:
            W[3 * pos[int(q)]:3 * pos[int(q)] + 3] += wq * np.eye(3)
    scale = float(np.abs(K.diagonal()).max(initial=0.0)) or 1.0
    try:
        U = _solve_local((K + 1e-9 * scale * _eye(len(dofs))).tocsc(), W)
        C = W.T @ U
        C = 0.5 * (C + C.T)
        Kt = np.linalg.inv(C)
    except (RuntimeError, np.linalg.LinAlgError):
        # singular tangent: fall back to the weighted diagonal blocks (an upper bound)
        Kt = np.zeros((3, 3))
        for q, wq in zip(indices, weights, strict=True):
            if int(q) in pos:
                a = 3 * pos[int(q)]
                Kt += wq * K[a:a + 3, a:a + 3].toarray()
    Kt = 0.5 * (Kt + Kt.T)
    return Kt if np.isfinite(Kt).all() else np.zeros((3, 3))


def _solve_local(A, B: np.ndarray, cholesky: bool = True) -> np.ndarray:
    """``A^-1 B`` for the local tangent ``A`` (n, n) sparse, symmetric, and B (n, 3) float64.

    The particles are numbered along the lattice's rows, so ``A`` is banded (half-width
    ~3 (reach Q + reach) dofs). A tangent that is positive definite (springs in tension: the
    usual grab) is solved by a banded Cholesky (LAPACK pbsv, the upper band only); one that
    is not (compressed springs of a nonlinear law), or with ``cholesky=False``, by a banded
    LU (gbsv). With the Cholesky a grab's start on the 16 x 16 heart took 12.5 ms against
    17.2 (``python -m tissue_tools.bench.grab``); both beat SuperLU, whose column ordering
    fills the band in. A wide band (springs a scene adds across the lattice) goes to SuperLU.
    Raises LinAlgError or RuntimeError when A is singular."""
    import scipy.linalg as sla

    coo = A.tocoo()  # one entry per position: a CSC sum has merged duplicates
    n = A.shape[0]
    off = coo.col - coo.row
    lower, upper = (int(max(0, -off.min())), int(max(0, off.max()))) if len(off) else (0, 0)
    if lower + upper + 1 > n // 2:
        return spla.splu(A).solve(B)
    if cholesky and lower == upper:
        up = off >= 0
        ab = np.zeros((upper + 1, n))
        ab[upper + coo.row[up] - coo.col[up], coo.col[up]] = coo.data[up]
        try:
            return sla.solveh_banded(ab, B, check_finite=False)
        except np.linalg.LinAlgError:
            pass  # not positive definite: the LU below
    ab = np.zeros((lower + upper + 1, n))
    ab[upper + coo.row - coo.col, coo.col] = coo.data
    return sla.solve_banded((lower, upper), ab, B, check_finite=False)


def _eye(n: int):
    import scipy.sparse as sp

    return sp.identity(n, format="csr")


def auto_drag_setting(model, state, point: np.ndarray, damping: float) -> DragSetting:
    """The drag setting derived from the model at ``point`` (3,) (see the module doc).

    damping (force time/length) is taken as given (the scene's ``drag_damping``)."""
    h = lattice_spacing(model)
    radius = GRAB_RADIUS_SPACINGS * h
    idx, w = grab_weights(state.x, point, radius, model.free)
    Kt = effective_stiffness(model, state, idx, w)
    kt = float(np.linalg.eigvalsh(Kt).max()) if Kt.any() else 0.0
    if not np.isfinite(kt) or kt <= 0.0:
        kt = 1.0
    ext = np.ptp(model.rest, axis=0)
    side = float(np.sort(ext)[1]) if np.sort(ext)[1] > 0 else float(ext.max()) or 1.0
    return DragSetting(stiffness=STIFFNESS_RATIO * kt, max_force=kt * REACH_FRACTION * side,
                       radius=radius, damping=float(damping), tissue_stiffness=kt,
                       source="model")


def lifted_target(hit: np.ndarray, pointer: np.ndarray, eye: np.ndarray | None,
                  lift: float) -> np.ndarray:
    """The drag target for a pointer: on the pointer's ray, ``lift * |d|`` towards the eye.

    hit (3,): the grabbed surface point; pointer (3,): the pointer on the camera-facing
    plane through ``hit`` (``d = pointer - hit``); eye (3,): the camera position (None:
    no lift). ``target = pointer + lift |d| (eye - pointer) / |eye - pointer|`` stays on
    the ray from the eye through the pointer (it is drawn under the cursor), and a pull
    across the surface also lifts it towards the viewer, like forceps: ``lift = 1`` pulls
    at 45 degrees out of the camera plane, 0 stays in it. Length units."""
    p = np.asarray(pointer, dtype=np.float64).reshape(3)
    if eye is None or lift <= 0.0:
        return p
    to_eye = np.asarray(eye, dtype=np.float64).reshape(3) - p
    n = float(np.linalg.norm(to_eye))
    d = float(np.linalg.norm(p - np.asarray(hit, dtype=np.float64).reshape(3)))
    if n <= 0.0 or not np.isfinite(n):
        return p
    # never past the eye
    return p + min(lift * d, 0.5 * n) * to_eye / n


class Grab:
    """One held drag: a :class:`DragForce` on a material point of the beating heart.

    The grabbed material point is ``sum_q w_q (x_q - o_q)`` (particles ``q`` with weights
    ``w_q`` and grab offsets ``o_q``, fixed at the grab; it is ``hit`` then). Its rest
    position ``rest = hit + carry`` is carried with the beating rest lattice
    (``carry += sum_q w_q dX0_q`` each frame, :meth:`carry_by`): ``anchor - rest`` is the
    drag's displacement. The target is where the pointer is (:meth:`pull_to`) and stays
    there while the pointer is still, as forceps held still: the heart beats and slides
    under the pull, and the drawn target stays under the cursor. Lengths in data units;
    arrays (3,) float64.
    """

    def __init__(self, force, hit: np.ndarray, setting: DragSetting) -> None:
        self.force = force
        self.hit = np.asarray(hit, dtype=np.float64).reshape(3).copy()
        self.carry = np.zeros(3)
        self.setting = setting

    @property
    def rest(self) -> np.ndarray:
        """Where the grabbed material point would be without the drag, (3,)."""
        return self.hit + self.carry

    def anchor(self, x: np.ndarray) -> np.ndarray:
        """The grabbed material point's current position, (3,), from positions x (N, 3)."""
        f = self.force
        return f.weights @ (x[f.indices] - f.offsets)

    def carry_by(self, delta: np.ndarray) -> None:
        """The rest lattice moved by delta (N, 3): move the grabbed point's rest with it (the
        target stays where the pointer is)."""
        f = self.force
        self.carry += f.weights @ delta[f.indices]

    def pull_to(self, target: np.ndarray) -> None:
        """A new pointer target (3,) in the tissue's coordinates."""
        self.force.target = np.asarray(target, dtype=np.float64).reshape(3).copy()
