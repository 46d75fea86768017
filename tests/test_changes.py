"""A parameter change is a typed diff (tissue.changes): coefficients change in place on the
live model (the kernel, its thread choice and the step choice stay), structural changes build
new objects and swap them in whole, the pilot reruns only past its margin and pulls with the
drag the simulation really uses, and a held drag's setting follows an interaction change."""

import numpy as np
import pytest

from tissue.changes import classify, plan_change
from tissue.errors import DataError, SceneError
from tissue.physics.model import ModelChange
from tissue.scene import resolve_scene
from tissue.simulation import Simulation
from tissue.stepping.stepper import PILOT_RERUN_MARGIN


def _heart(**physics):
    scene = resolve_scene("heart").model_copy(deep=True)
    scene.playback.playing = False
    for key, value in physics.items():
        setattr(scene.physics, key, value)
    return scene


def test_a_coefficient_change_is_in_place_and_steps_like_a_rebuilt_model():
    sim = Simulation(_heart())
    model, integ, state = sim.model, sim.integrator, sim.state
    version = model.revision
    sim.update_params({"physics": {"structural": {"k": 41.0, "h": 21.0}, "shear": {"c": 0.25},
                                   "mass": 0.02, "global_damping": 4.0,
                                   "virtual": {"creep": [2.5, 1.0, 0.02], "c": 0.2}}})
    assert sim.model is model and sim.integrator is integ and sim.state is state
    changed = model.changes_since(version)
    assert ModelChange.COEFFICIENTS in changed and ModelChange.PARTICLES in changed
    assert ModelChange.VIRTUAL in changed and ModelChange.TOPOLOGY not in changed
    sl = model.families["structural"]
    assert (model.springs.k[sl] == 41.0).all() and (model.springs.h[sl] == 21.0).all()
    # the same numbers as a model built with them from the start, bit for bit
    fresh = Simulation(sim.scene.model_copy(deep=True))
    for a in (sim, fresh):
        a.set_load(100, (0.0, 0.0, -5.0))
        a.step(40, watchdog=False)
    np.testing.assert_array_equal(sim.state.x, fresh.state.x)
    assert sim.model.params == fresh.model.params


def test_a_structural_change_builds_a_new_model_and_keeps_the_state():
    sim = Simulation(_heart())
    sim.set_load(100, (0.0, 0.0, -5.0))
    sim.step(20, watchdog=False)
    before = sim.state.x.copy()
    old = sim.model
    sim.update_params({"physics": {"bending": {"enabled": False}}})
    assert sim.model is not old and "bending" not in sim.model.families
    np.testing.assert_array_equal(sim.state.x, before)


def test_a_failed_build_leaves_the_running_simulation_as_it_was():
    sim = Simulation(_heart())
    model, display, scene = sim.model, sim.display, sim.scene
    with pytest.raises(DataError):
        sim.update_params({"physics": {"bending": {"enabled": False}, "structural": {"k": 9.0}},
                           "geometry": {"base_surface": {"source": "/no/such/base.npy"}}})
    assert sim.model is model and sim.display is display and sim.scene is scene
    assert (model.springs.k[model.families["structural"]] == 40.0).all()


def test_a_bad_value_names_the_field_and_changes_nothing():
    sim = Simulation(_heart())
    with pytest.raises(SceneError, match=r"physics\.shear\.k = -1\.0"):
        sim.update_params({"physics": {"shear": {"k": -1.0}}})
    assert sim.scene.physics.shear.k == 20.0


@pytest.mark.parametrize(("patch", "kind"), [
    ({"physics": {"structural": {"k": 41.0}}}, "coefficient"),
    ({"physics": {"structural": {"k": 0.0}}}, "topology"),  # its springs vanish
    ({"physics": {"shear": {"law": "dynamic"}}}, "topology"),
    ({"physics": {"fixed": "border"}}, "topology"),
    ({"physics": {"virtual": {"eps": 0.1}}}, "coefficient"),
    ({"physics": {"dt": 1e-4}}, "step"),
    ({"interaction": {"drag_stiffness": 30.0}}, "interaction"),
    ({"geometry": {"resolution": 32}}, "display"),
    ({"playback": {"speed": 2.0}}, "live"),
])
def test_every_changed_field_is_classified(patch, kind):
    sim = Simulation(_heart())
    change = plan_change(sim, patch)
    assert list(change.fields) == [kind]
    (path,) = change.fields[kind]
    assert classify(path, sim.scene, change.scene) == kind


def test_the_pilot_reruns_only_when_the_stable_step_moves_past_the_margin():
    sim = Simulation(_heart(accuracy="fast"))
    sim.wait_for_step_choice(120.0)
    assert sim.step_setting.source == "chosen"
    chosen = sim.step_setting
    # 1 % stiffer: dt_crit moves by ~0.5 %, well inside the margin: the choice stays
    sim.update_params({"physics": {"structural": {"k": 40.4}}})
    assert sim.step_setting == chosen and sim.step_choice is not None
    # 4 x stiffer: dt_crit halves, past the margin: the pilot runs again
    assert PILOT_RERUN_MARGIN < 0.5
    sim.update_params({"physics": {"structural": {"k": 160.0}, "shear": {"k": 80.0}}})
    assert sim.step_setting.source == "provisional"
    sim.close()


def test_the_pilot_pulls_with_the_drag_the_simulation_uses(monkeypatch):
    from tissue.stepping import pilot

    seen = []
    monkeypatch.setattr(pilot.PilotRunner, "start", lambda self, *args: seen.append(args[-1]))
    Simulation(_heart(accuracy="fast"))  # interaction.auto, the default
    assert seen[-1][0] == "auto"
    scene = _heart(accuracy="fast")
    scene.interaction.auto = False
    Simulation(scene)
    assert seen[-1] == (20.0, 0.1, 40.0)


def test_the_auto_pilot_drag_is_the_grab_setting_at_the_probe():
    from tissue.physics.drag import auto_drag_setting
    from tissue.stepping.autostep import pilot_drag, probe_particle

    sim = Simulation(_heart())
    model = sim.model
    i = probe_particle(model)
    st = auto_drag_setting(model, model.initial_state(), model.rest[i], 0.1)
    assert pilot_drag(model, ("auto", 0.1)) == (st.stiffness, 0.1, st.max_force)
    assert st.stiffness != 20.0  # not the scene's numbers


def test_a_held_drags_setting_follows_an_interaction_change():
    scene = _heart()
    scene.interaction.auto = False
    sim = Simulation(scene)
    hit = sim.model.rest[sim.model.n // 2 + 8]
    sim.begin_drag("d", hit, target=hit + np.array([0.0, 0.0, 1.0]))
    sim.update_params({"interaction": {"drag_stiffness": 55.0, "max_force": 70.0}})
    info = sim.frame_info().drags["d"]
    assert (info.setting.stiffness, info.setting.max_force) == (55.0, 70.0)
    force = sim.interaction.grab("d").force
    assert (force.stiffness, force.max_force) == (55.0, 70.0)


def test_the_margin_check_continues_from_the_last_stiffest_mode():
    """A few power iterations from the last estimate's vector give the cold start's dt_crit
    after a coefficient change (to well inside the margin), and a cold call is unchanged."""
    from tissue.stepping.autostep import damped_critical_dt, stiffest_mode
    from tissue.stepping.stepper import MARGIN_CHECK_ITERATIONS

    sim = Simulation(_heart(accuracy="fast"))
    st = sim.stepper
    assert st._mode is not None
    assert stiffest_mode(sim.model)[:3] == damped_critical_dt(sim.model)
    for k in (44.0, 80.0):
        sim.model.set_family_values("structural", k=k)
        warm = stiffest_mode(sim.model, iterations=MARGIN_CHECK_ITERATIONS, start=st._mode)[0]
        cold = damped_critical_dt(sim.model)[0]
        assert abs(warm / cold - 1.0) < 0.25 * PILOT_RERUN_MARGIN, (k, warm, cold)
    sim.close()
