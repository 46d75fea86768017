"""A calibration stops where it is when its ``should_stop`` says so (the REST job's cancel and
the server's stop rely on it): inside a start, inside a static solve, inside a time series."""

import numpy as np
import pytest

from tissue.calibration.calibrate import Cancelled, calibrate, synthetic_measurement
from tissue.calibration.measurement import measurement_from_dict
from tissue.calibration.problem import SERIES_CHECK_STEPS, equilibrium, simulate
from tissue.physics import equilibrium as eq_module
from tissue.scene import scene_from_dict
from tissue.studies.scenes import scene_model, scene_rest_lattice, scene_with

CASES = [[(4, (0.0, 10.0, 20.0))], [(1, (0.0, -5.0, 10.0)), (7, (5.0, 0.0, 0.0))]]


def _scene(**physics):
    ph = {"lattice": "data", "mass": 1.0, "global_damping": 0.0, "structural": {"k": 10.0},
          "shear": {"k": 5.0}, "bending": {"k": 2.0}, "virtual": {"creep": [1.0, 0.5, 0.0]}}
    ph.update(physics)
    return scene_from_dict({"name": "cancel-test", "physics": ph})


def after(n: int):
    """A should_stop that answers True from its ``n``-th question on; ``asked[0]`` counts."""
    asked = [0]

    def should_stop() -> bool:
        asked[0] += 1
        return asked[0] >= n

    return should_stop, asked


def test_a_calibration_stops_inside_its_first_start():
    guess = _scene()
    truth = scene_with(guess, {"physics.structural.k": 12.0})
    meas = synthetic_measurement(truth, scene_rest_lattice(guess), CASES)
    full = calibrate(guess, meas, ["structural.k", "bending.k"])
    assert full["solves"] > 10  # what the whole fit costs
    done = []
    stop, asked = after(5)
    with pytest.raises(Cancelled):
        calibrate(guess, meas, ["structural.k", "bending.k"], starts=3,
                  progress=lambda d, t: done.append(d), should_stop=stop)
    assert done == [] and asked[0] == 5  # stopped at its fifth question, inside start 1
    with pytest.raises(Cancelled):  # asked before the first solve
        calibrate(guess, meas, ["structural.k"], should_stop=lambda: True)


def test_a_static_solve_is_stopped_between_its_linear_solves(monkeypatch):
    scene = _scene()
    model = scene_model(scene, scene_rest_lattice(scene))
    f = np.zeros((model.n, 3))
    f[4] = (0.0, 10.0, 20.0)
    solves = []
    real = eq_module.spla.spsolve
    monkeypatch.setattr(eq_module.spla, "spsolve", lambda *a: solves.append(1) or real(*a))
    equilibrium(model, f)
    newton = len(solves)
    assert newton >= 2
    solves.clear()
    stop, asked = after(2)
    with pytest.raises(Cancelled):
        equilibrium(model, f, should_stop=stop)
    assert len(solves) == 1 < newton and asked[0] == 2


def test_a_time_series_is_stopped_within_its_check_interval():
    scene = _scene(integrator="verlet", dt=0.01)
    model = scene_model(scene, scene_rest_lattice(scene))
    f = np.zeros((9, 3))
    f[4] = (0.0, 10.0, 20.0)
    steps = 50 * SERIES_CHECK_STEPS
    stop, asked = after(3)
    with pytest.raises(Cancelled):
        simulate(model, np.zeros((9, 3)), f, np.array([steps * 0.01]), "verlet", 0.01,
                 should_stop=stop)
    assert asked[0] == 3  # at step 3 x SERIES_CHECK_STEPS of 50 x that
    meas = measurement_from_dict({"series": [{"loads": [{"particle": 4, "force": [0, 10, 20]}],
                                              "times": [1.0, 2.0],
                                              "positions": [[[0, 0, 0]] * 9] * 2}]})
    with pytest.raises(Cancelled):
        calibrate(scene, meas, ["virtual.c"], should_stop=after(2)[0])
