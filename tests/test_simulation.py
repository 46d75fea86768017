"""The end-to-end pipeline of one scene (tissue.simulation)."""

import numpy as np
import pytest

from tissue.errors import SceneError
from tissue.scene import scene_from_dict
from tissue.simulation import DragInfo, Simulation, build_simulation
from tissue.stepping.autostep import damped_critical_dt


@pytest.fixture
def sim():
    s = build_simulation("heart")
    s.set_playback(playing=False)
    return s


def _small(**physics):
    return Simulation(scene_from_dict({
        "name": "small", "data": {"frames": 40},
        "geometry": {"resolution": 16, "base_surface": {"enabled": False}},
        "physics": {"lattice": [6, 6], "global_damping": 5.0, **physics},
    }))


def test_at_rest_the_physics_is_skipped_and_the_surface_is_the_rest_surface(sim):
    info = sim.advance(1 / 60)
    assert info.physics_active is False
    expected = sim.display.evaluate(sim.model.lattice(sim.model.rest))
    np.testing.assert_array_equal(info.vertices, expected)


def test_playback_moves_the_rest_lattice_and_loops():
    s = _small()
    r0 = s.model.rest.copy()
    for _ in range(30):
        s.advance(1 / 60)
    assert np.abs(s.model.rest - r0).max() > 1e-3  # the heart beats
    s.set_playback(frame=0)
    np.testing.assert_allclose(s.model.rest, r0, atol=1e-12)
    s.move_rest(len(s.frames) / s.scene.data.fps)  # one full period later: same frame
    np.testing.assert_allclose(s.model.rest, r0, atol=1e-9)
    assert s.frame == 0


def test_load_deforms_then_recovers_to_rest(sim):
    sim.set_load(120, [0.0, 0.0, 3.0])
    for _ in range(60):
        info = sim.advance(1 / 60)
    assert info.physics_active
    assert np.linalg.norm(sim.state.x[120] - sim.model.rest[120]) > 0.05
    sim.clear_loads()
    for _ in range(600):
        info = sim.advance(1 / 60)
        if not info.physics_active:
            break
    assert not info.physics_active
    assert np.abs(sim.state.x - sim.model.rest).max() < 1e-5


def test_drag_pulls_towards_the_target_and_release_removes_it(sim):
    p = sim.state.x[120].copy()
    target = p + np.array([0.0, 0.0, 2.0])
    sim.begin_drag("a", p, target=target)
    for _ in range(30):
        info = sim.advance(1 / 60)
    moved = sim.state.x[120] - sim.model.rest[120]
    assert moved[2] > 0.1 and abs(moved[2]) > abs(moved[0])
    drag = info.drags["a"]
    assert isinstance(drag, DragInfo) and drag.anchor.shape == drag.target.shape == drag.force.shape == (3,)
    np.testing.assert_array_equal(drag.target, target)
    # the force is the one the physics applies: towards the target, at most max_force
    assert np.dot(drag.force, drag.target - drag.anchor) > 0
    assert 0 < np.linalg.norm(drag.force) <= drag.setting.max_force * (1 + 1e-12)
    sim.end_drag("a")
    assert sim.drag_ids() == []
    assert sim.control().drag is None


def test_bad_param_patch_changes_nothing(sim):
    before = sim.params()
    with pytest.raises(SceneError, match="physics.structural.k"):
        sim.update_params({"physics": {"structural": {"k": -5}}})
    assert sim.params() == before
    with pytest.raises(SceneError, match="unknown table"):
        sim.update_params({"bogus": {}})


def test_param_patch_applies_and_bumps_the_version(sim):
    v = sim.params_version
    out = sim.update_params({"physics": {"structural": {"k": 12.5}}})
    assert out["physics"]["structural"]["k"] == 12.5
    sl = sim.model.families["structural"]
    assert np.allclose(sim.model.springs.k[sl], 12.5)
    assert sim.params_version == v + 1
    sim.update_params({"physics": {"structural": {"k": 12.5}}})  # no change: no bump
    assert sim.params_version == v + 1


def test_resolution_change_bumps_topology(sim):
    t = sim.topology
    sim.update_params({"geometry": {"resolution": 20}})
    assert sim.topology == t + 1
    assert sim.frame_info().vertices.shape == (400, 3)


def test_base_surface_toggle_changes_vertices_and_off_is_the_plain_surface(sim):
    on = sim.vertices()
    sim.update_params({"geometry": {"base_surface": {"enabled": False}}})
    off = sim.vertices()
    assert np.abs(on - off).max() > 0.05
    plain = sim.display.operator.apply(sim.model.lattice(sim.state.x))
    np.testing.assert_array_equal(off, plain)


def test_divergence_restores_the_last_good_state_and_never_leaks_nan():
    s = _small(dt=0.5, substeps=4, integrator="explicit")
    s.set_playback(playing=False)
    s.set_load(14, [0.0, 0.0, 1e5])
    good = s.state.x.copy()
    info = s.advance(1 / 60)
    assert "diverged" in info.message
    assert np.isfinite(info.vertices).all()
    np.testing.assert_array_equal(s.state.x, good)


def test_set_load_validates():
    s = _small()
    with pytest.raises(Exception, match="out of range"):
        s.set_load(36, [0, 0, 1])
    with pytest.raises(Exception, match="finite"):
        s.set_load(3, [0, float("nan"), 1])


def test_export_bytes_formats(sim):
    assert sim.export_bytes("glb")[:4] == b"glTF"
    assert b"v " in sim.export_bytes("obj")[:2000]
    assert sim.export_bytes("ply").startswith(b"ply")
    assert len(sim.export_bytes("stl")) > 84


def test_scene_data_file(tmp_path):
    frames = np.zeros((2, 3, 3, 3))
    g = np.linspace(0, 4, 3)
    frames[..., 0] = g[:, None]
    frames[..., 1] = g[None, :]
    p = tmp_path / "two.npy"
    np.save(p, frames)
    s = build_simulation(str(p))
    assert s.data_shape == (3, 3) and len(s.frames) == 2
    assert s.shape == (16, 16)  # the default physics lattice: the built-in heart's
    assert np.isfinite(s.advance(1 / 60).vertices).all()


def test_automatic_step_choice_runs_off_thread_and_is_applied_between_frames():
    s = _small(accuracy="fast")
    asked = s.scene.physics.model_copy()
    st = s.step_setting
    assert s.step_choice is None and (st.integrator, st.source) == ("symplectic", "provisional")
    dtc = damped_critical_dt(s.model)[0]
    assert st.dt <= 0.5 * dtc + 1e-12  # provisional, stable
    s.wait_for_step_choice(120)
    c = s.step_choice
    assert c is not None and c.accuracy == "fast"
    st = s.step_setting
    assert (st.integrator, st.dt, st.substeps, st.source) == (c.integrator, c.dt, c.substeps, "chosen")
    assert s.params()["step"]["integrator"] == c.integrator
    assert s.scene.physics == asked  # the user's physics.integrator / dt / substeps untouched
    with pytest.raises(SceneError, match="step is read-only"):
        s.update_params({"step": {"dt": 0.1}})
    s.set_load(14, [0.0, 0.0, 1.0])
    info = s.advance(1 / 60)
    assert np.isfinite(info.vertices).all() and info.message == ""
