"""A frame's read-outs in one pass (tissue.physics.measures) against the NumPy reference."""

import math

import numpy as np
import pytest

from tissue.physics import forces as F
from tissue.physics import measures
from tissue.physics.measures import deviation, frame_measures
from tissue.simulation import build_simulation


@pytest.fixture(params=["compiled", "numpy"])
def path(request, monkeypatch):
    if request.param == "numpy":
        monkeypatch.setattr(measures, "NUMBA_AVAILABLE", False)
    return request.param


def _moved(seed=0):
    sim = build_simulation("heart")
    rng = np.random.default_rng(seed)
    m, s = sim.model, sim.state
    assert m.fixed.any() and m.free.any()  # the reference skips the fixed particles
    s.x += rng.normal(scale=0.3, size=s.x.shape)
    s.v[:] = rng.normal(size=s.v.shape)
    forces = rng.normal(size=s.x.shape)
    forces[m.fixed] *= 1e3  # reaction forces: not in the residual
    return m, s, forces


def test_measures_equal_the_reference(path):
    m, s, forces = _moved()
    r, ke, dev = frame_measures(m, s, forces)
    assert r == pytest.approx(F.residual(m, s, forces=forces), rel=1e-12)
    assert ke == pytest.approx(F.kinetic_energy(m, s), rel=1e-12)
    assert dev == np.abs(s.x - m.rest).max()
    assert deviation(m, s) == dev
    assert frame_measures(m, s, None)[0] == 0.0


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_a_non_finite_value_is_never_read_as_finite(path, bad):
    m, s, forces = _moved(1)
    free, fixed = int(m.free_index[3]), int(np.nonzero(m.fixed)[0][0])
    f = forces.copy()
    f[fixed, 1] = bad  # a fixed particle's reaction: not part of the residual
    assert math.isfinite(frame_measures(m, s, f)[0])
    f[free, 2] = bad
    assert not math.isfinite(frame_measures(m, s, f)[0])
    s.v[free, 0] = bad
    assert not math.isfinite(frame_measures(m, s, None)[1])
    assert math.isnan(deviation(m, s))  # a velocity alone makes the deviation NaN
    s.v[free, 0] = 0.0
    s.x[fixed, 2] = bad
    assert math.isnan(deviation(m, s)) and not deviation(m, s) < 1e300


def test_a_frame_whose_velocity_overflowed_is_restored_not_shown():
    sim = build_simulation("heart")
    sim.set_playback(playing=False)
    good = sim.state.x.copy()
    sim.stepper.remember_good()
    sim.state.v[sim.model.free_index[0], 0] = math.inf  # not caught by a step in between
    info = sim.frame_info()
    assert math.isfinite(info.kinetic_energy) and "kinetic energy was not finite" in sim.message
    assert np.isfinite(sim.state.v).all()
    np.testing.assert_array_equal(sim.state.x, good)
