"""The float32 spring path (``physics.precision = "float32"``, issue 15): close to float64,
public arrays float64, refreshed after in-place parameter changes, and the automatic choice
never gives it to a tolerance below FLOAT32_MIN_TOLERANCE ("accurate")."""

import numpy as np
import pytest

from tissue.errors import ParameterError
from tissue.physics import fast
from tissue.physics.integrators import make_integrator
from tissue.scene import scene_from_dict
from tissue.stepping.autostep import FLOAT32_MIN_SPRINGS, FLOAT32_MIN_TOLERANCE, choose_precision
from tissue_tools.bench.common import bench_model

pytestmark = pytest.mark.skipif(not fast.NUMBA_AVAILABLE, reason="numba not importable")


def run_frames(model, state, precision, steps=300, dt=1e-4, scheme="symplectic"):
    integ = make_integrator(scheme, model, backend="numba", precision=precision)
    s = state.copy()
    for _ in range(steps):
        integ.step(s, s, None, dt)
    return s, integ


@pytest.mark.parametrize("scheme", ["explicit", "symplectic", "verlet"])
def test_float32_stays_within_its_measured_error_of_float64(scheme):
    model, state = bench_model(24)
    a, _ = run_frames(model, state, "float64", scheme=scheme)
    b, integ = run_frames(model, state, "float32", scheme=scheme)
    assert integ._fast.precision == "float32" and integ._fast._F.dtype == np.float32
    assert b.x.dtype == np.float64 and b.v.dtype == np.float64  # the public arrays stay float64
    moved = np.abs(a.x - state.x).max()
    err = np.abs(b.x - a.x).max() / moved
    assert 0 < err < 1e-3  # float32 rounding shows (not exactly float64) but stays small
    f32 = integ.forces(b)
    assert f32.dtype == np.float64 and f32.shape == (model.n, 3)


def test_float32_parameters_follow_set_rest_and_family_values():
    model, state = bench_model(12)
    k64 = fast.FastKernel(model, parallel=False)
    k32 = fast.FastKernel(model, parallel=False, precision="float32")
    before = k32.spring_params()[0].copy()
    model.set_rest(model.lattice(model.rest) * 1.1)
    model.set_family_values("shear", k=7.0)
    rest32, k32k = k32.spring_params()[:2]
    assert not np.allclose(rest32, before)
    np.testing.assert_allclose(rest32, model.springs.rest, rtol=1e-6)
    np.testing.assert_allclose(k32k, model.springs.k, rtol=1e-6)
    f64, f32 = k64.forces(state), k32.forces(state)
    assert np.abs(f32 - f64).max() <= 1e-4 * np.abs(f64).max()


def test_precision_is_validated():
    model, _ = bench_model(6)
    with pytest.raises(ParameterError, match="precision"):
        fast.FastKernel(model, precision="float16")
    with pytest.raises(ParameterError, match="precision"):
        make_integrator("symplectic", model, precision="half")


def test_the_automatic_choice_never_gives_float32_to_accurate():
    big = FLOAT32_MIN_SPRINGS
    assert choose_precision(1e-4, big * 10) == "float64"  # accurate
    assert choose_precision(None, big * 10) == "float64"  # manual
    assert choose_precision(FLOAT32_MIN_TOLERANCE, big) == "float32"
    assert choose_precision(1e-2, big - 1) == "float64"  # small: it does not pay


def test_the_scene_field_reaches_the_kernel():
    from tissue.simulation import Simulation

    scene = scene_from_dict({"name": "p32", "data": {"frames": 10},
                             "geometry": {"resolution": 8, "base_surface": {"enabled": False}},
                             "physics": {"lattice": [6, 6], "precision": "float32"}})
    sim = Simulation(scene)
    assert sim.step_setting.precision == "float32"
    assert sim.integrator._fast.precision == "float32"
    with pytest.raises(Exception, match="precision"):
        scene_from_dict({"name": "bad", "physics": {"precision": "float16"}})
