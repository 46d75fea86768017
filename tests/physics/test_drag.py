"""The poke (issue 12): the default drag visibly deforms the tissue, from the model's numbers.

A 150 px pull from the centre at the default front camera (1280 x 800, fov 50 deg) is a
1.5 mm pointer offset on the heart patch. On the branch start (stiffness 20, cap 40,
radius 1 mm: ``interaction.auto = false`` here) the grabbed point moved 0.19 mm (13 %);
the derived setting must move it by at least half the pointer's offset.
"""

from __future__ import annotations

import numpy as np
import pytest

from tissue.physics.drag import (
    GRAB_RADIUS_SPACINGS,
    STIFFNESS_RATIO,
    effective_stiffness,
    grab_weights,
    lattice_spacing,
    lifted_target,
)
from tissue.simulation import build_simulation

POINTER_OFFSET_MM = 1.5  # 150 px at the default front camera (measured: 0.0102 mm / px)


@pytest.fixture()
def sim():
    s = build_simulation("heart")
    s.set_playback(playing=False)
    return s


def _centre(sim) -> int:
    P, Q = sim.shape
    return (P // 2) * Q + Q // 2


def _camera(sim):
    """A front camera: eye on the normal side, and an in-plane unit direction."""
    x = sim.state.x
    n = np.cross(x[-1] - x[0], x[sim.shape[1] - 1] - x[(sim.shape[0] - 1) * sim.shape[1]])
    n /= np.linalg.norm(n)
    p = x[_centre(sim)]
    inplane = x[_centre(sim) + 1] - p
    inplane -= (inplane @ n) * n
    return p + 15.0 * n, inplane / np.linalg.norm(inplane), n


def _pull(sim, offset_mm: float, frames: int = 240, eye=True):
    p = sim.state.x[_centre(sim)].copy()
    e, right, _n = _camera(sim)
    sim.begin_drag("d", p, target=p + offset_mm * right, eye=e if eye else None)
    for _ in range(frames):
        info = sim.advance(1 / 60)
    return info.drags["d"], info


def test_default_pull_moves_the_grab_point_by_most_of_the_pointer_offset(sim):
    drag, _info = _pull(sim, POINTER_OFFSET_MM)
    moved = np.linalg.norm(drag.anchor - drag.rest)
    assert drag.setting.source == "model"
    assert moved >= 0.5 * POINTER_OFFSET_MM, (moved, drag.setting)


def test_the_branch_start_numbers_barely_moved_it(sim):
    # the control: the old defaults (the scene's fixed numbers, the target in the camera
    # plane) give the invisible poke
    sim.update_params({"interaction": {"auto": False}})
    drag, _ = _pull(sim, POINTER_OFFSET_MM, eye=False)
    assert drag.setting.source == "scene"
    assert np.linalg.norm(drag.anchor - drag.rest) < 0.25 * POINTER_OFFSET_MM


def test_a_hard_pull_is_limited_by_the_force_cap(sim):
    drag, _ = _pull(sim, 4 * POINTER_OFFSET_MM)
    assert np.linalg.norm(drag.force) <= drag.setting.max_force * (1 + 1e-9)
    assert np.linalg.norm(drag.force) > 0.95 * drag.setting.max_force


def test_the_pull_rises_towards_the_viewer_and_bends_smoothly(sim):
    e, _right, n = _camera(sim)
    drag, info = _pull(sim, POINTER_OFFSET_MM)
    lift = (drag.anchor - drag.rest) @ n
    assert lift > 0.2 * POINTER_OFFSET_MM, lift  # a drag across the surface lifts it
    # no one-vertex spike: the ring one lattice spacing away follows the grabbed point
    c = _centre(sim)
    Q = sim.shape[1]
    dev = np.linalg.norm(info.positions - info.rest_positions, axis=1)
    ring = [c - 1, c + 1, c - Q, c + Q]
    assert dev[ring].min() > 0.5 * dev[c], (dev[c], dev[ring])
    # without the eye the target stays in the camera plane (no lift)
    p = np.zeros(3)
    np.testing.assert_array_equal(lifted_target(p, np.array([1.0, 0, 0]), None, 1.0), [1, 0, 0])
    t = lifted_target(p, np.array([1.0, 0, 0]), np.array([1.0, 0, 10.0]), 1.0)
    np.testing.assert_allclose(t, [1, 0, 1])  # on the ray to the eye, |d| towards it


def test_a_still_pointer_holds_its_target_while_the_heart_beats(sim):
    """Forceps held still: the target stays where the pointer is (drawn under the cursor)
    while the heart beats and slides under it; the grabbed point's rest is carried with the
    beating lattice (the drag's displacement is anchor - rest)."""
    sim.set_playback(playing=True)
    drag0, _ = _pull(sim, POINTER_OFFSET_MM, frames=30)
    rest0, target0 = drag0.rest, drag0.target
    for _ in range(60):  # one second of beating with the pointer still
        info = sim.advance(1 / 60)
    drag = info.drags["d"]
    assert np.linalg.norm(drag.rest - rest0) > 0.2  # the heart moved the grabbed point's rest
    np.testing.assert_array_equal(drag.target, target0)  # the target did not move
    # the rest point is the grabbed particles' weighted rest position, carried
    g = sim.interaction.grab("d").force
    np.testing.assert_allclose(drag.rest, g.weights @ (info.rest_positions[g.indices] - g.offsets),
                               atol=1e-9)


def test_settings_come_from_the_tissue_stiffness(sim):
    h = lattice_spacing(sim.model)
    c = sim.state.x[_centre(sim)]
    drag, _ = _pull(sim, 0.05, frames=300, eye=False)  # small: the linear regime
    s = drag.setting
    assert s.radius == pytest.approx(GRAB_RADIUS_SPACINGS * h)
    idx, w = grab_weights(sim.model.rest, c, s.radius, sim.model.free)
    kt = effective_stiffness(sim.model, sim.state, idx, w)
    assert s.stiffness == pytest.approx(STIFFNESS_RATIO * s.tissue_stiffness)
    # the condensed stiffness predicts the small in-plane pull: a spring k_d in series
    # with the tissue's stiffness along the pull moves the point by k_d / (k_d + k_t)
    u = drag.target - drag.rest
    e = u / np.linalg.norm(u)
    k_along = 1.0 / (e @ np.linalg.solve(kt, e))
    predicted = s.stiffness / (s.stiffness + k_along)
    measured = ((drag.anchor - drag.rest) @ e) / np.linalg.norm(u)
    assert measured == pytest.approx(predicted, abs=0.08), (measured, predicted)


def _faces_folded(v: np.ndarray, under: np.ndarray, faces: np.ndarray) -> int:
    """Faces of the mesh v (V, 3) that face against the same faces of ``under``."""
    def normals(x):
        a = x[faces[:, 0]]
        return np.cross(x[faces[:, 1]] - a, x[faces[:, 2]] - a)
    return int(((normals(v) * normals(under)).sum(1) <= 0.0).sum())


def test_a_pull_at_the_force_cap_does_not_fold_the_displayed_sheet(sim):
    # 4 mm (about 400 px at the default camera): the force cap holds the pull. The
    # sheet bends to radii of ~0.35 mm near the grab, under the base surface's 0.49 mm
    # ridge: with the relief laid along the normal as it was, 10 displayed triangles
    # turned over (the relief past the centre of curvature). Measured on the branch
    # start: 10-20 folded faces for 1.5-6 mm pulls.
    drag, info = _pull(sim, 4.0, frames=300)
    assert np.linalg.norm(drag.force) > 0.95 * drag.setting.max_force  # at the cap
    disp = sim.display
    shape = (*sim.shape, 3)
    smooth = disp.operator.apply(info.positions.reshape(shape))
    smooth_rest = disp.operator.apply(info.rest_positions.reshape(shape))
    assert _faces_folded(info.vertices.astype(np.float64), smooth, disp.faces) == 0
    assert _faces_folded(smooth, smooth_rest, disp.faces) == 0  # nor the sheet itself
    # the relief is kept wherever it does not fold: at rest exactly, here almost everywhere
    lat0 = info.rest_positions.reshape(shape)
    s0, n0 = disp.operator.apply(lat0), disp.operator.normals(lat0)
    assert disp.fold_free_offsets(s0, n0) is disp.base_offsets
    n = disp.operator.normals(info.positions.reshape(shape))
    kept = disp.fold_free_offsets(smooth, n) == disp.base_offsets
    assert kept.mean() > 0.98, kept.mean()


def _softened(sim, scale: float) -> None:
    """Every spring coefficient of the tissue (the four families' k, the virtual springs'
    creep and relax laws) times ``scale``, as the sliders change them."""
    ph = sim.scene.physics
    patch = {f: {"k": getattr(ph, f).k * scale}
             for f in ("structural", "shear", "bending", "reinforcing")}
    patch["virtual"] = {"creep": [h * scale for h in ph.virtual.creep],
                        "relax": [h * scale for h in ph.virtual.relax]}
    sim.update_params({"physics": patch})


def test_a_softer_tissue_moves_further_under_the_same_pull(sim):
    """The pull's spring is derived from the tissue as the scene started: a tissue made 4x
    softer with the sliders gets the same spring and force cap and moves at least twice as
    far under a 1.5 mm pull. Before, the spring was re-derived from the softened tissue at
    each grab (0.99x as far), then the cap reached a quarter of the patch (1.31x)."""
    stiff, _ = _pull(sim, POINTER_OFFSET_MM)
    soft_sim = build_simulation("heart")
    soft_sim.set_playback(playing=False)
    _softened(soft_sim, 0.25)
    soft, _ = _pull(soft_sim, POINTER_OFFSET_MM)
    assert soft.setting.stiffness == pytest.approx(stiff.setting.stiffness)
    moved = [float(np.linalg.norm(d.anchor - d.rest)) for d in (stiff, soft)]
    force = [float(np.linalg.norm(d.force)) for d in (stiff, soft)]
    print(f"\nsame pull, 4x softer: moved {moved[0]:.3f} -> {moved[1]:.3f} mm "
          f"({moved[1] / moved[0]:.2f}x), force {force[0]:.1f} -> {force[1]:.1f} fu")
    assert moved[1] >= 2.0 * moved[0], (moved, force)


def test_an_unchanged_tissue_gets_the_spring_of_the_live_model_at_any_frame(sim):
    """The reference tissue sits on the current rest lattice: at frame 120 (the beat has
    moved the rest lattice since the start) an unchanged tissue's pull is the one derived
    from the live model. Before, it was derived on the start frame's lattice: 861 instead
    of 470 force/mm (the dynamic law read the beat's stretch as strain)."""
    from tissue.physics.drag import auto_drag_setting

    sim.set_playback(playing=False, frame=120)
    p = sim.state.x[_centre(sim)].copy()
    live = auto_drag_setting(sim.model, sim.state, p, 0.1)
    ref = sim.interaction.setting(sim.model, sim.state, p)
    assert ref.stiffness == pytest.approx(live.stiffness, rel=1e-9)
    assert ref.max_force == pytest.approx(live.max_force, rel=1e-9)


@pytest.mark.parametrize("n, half", [(90, 7), (60, 40)])  # banded; wide band -> SuperLU
@pytest.mark.parametrize("definite", [True, False])
@pytest.mark.parametrize("cholesky", [True, False])
def test_the_local_solve_matches_a_sparse_lu(monkeypatch, n, half, definite, cholesky):
    """The grab's local solve (banded Cholesky for a definite tangent, else banded LU;
    SuperLU past a wide band) against SuperLU itself."""
    import scipy.linalg as sla
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    from tissue.physics.drag import _solve_local

    rng = np.random.default_rng(3)
    dense = np.zeros((n, n))
    for k in range(-half, half + 1):
        dense += np.diag(rng.normal(size=n - abs(k)), k)
    dense = dense @ dense.T + n * np.eye(n)  # SPD like a tangent; band 2 * half
    if not definite:
        dense[0, 0] = -dense[0, 0]  # symmetric, nonsingular, one negative pivot
    calls = []
    for name in ("solveh_banded", "solve_banded"):
        real = getattr(sla, name)
        monkeypatch.setattr(sla, name, lambda *a, _real=real, _n=name, **k: (calls.append(_n), _real(*a, **k))[1])
    A = sp.csc_matrix(dense)
    B = rng.normal(size=(n, 3))
    got = _solve_local(A, B, cholesky=cholesky)
    want = spla.splu(A).solve(B)
    assert got.shape == (n, 3)
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)
    if 4 * half + 1 > n // 2:
        assert calls == []  # SuperLU
    elif cholesky:
        assert calls == (["solveh_banded"] if definite else ["solveh_banded", "solve_banded"])
    else:
        assert calls == ["solve_banded"]


def test_a_singular_local_tangent_raises_what_the_grab_falls_back_on():
    import scipy.sparse as sp

    from tissue.physics.drag import _solve_local

    A = sp.csc_matrix(np.diag([1.0, 0.0, 2.0] * 10))  # a free dof with no spring
    with pytest.raises((np.linalg.LinAlgError, RuntimeError)):
        _solve_local(A, np.ones((30, 3)))
