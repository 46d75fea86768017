"""The instruments' guarded stepper (tissue_tools.guarded): it re-guards a divergence
instead of returning NaN, and refuses with a clear message when even implicit Euler fails."""

import numpy as np
import pytest

from tissue.physics.model import build_model
from tissue.physics.params import FamilyParams, PhysicsParams, VirtualParams
from tissue.physics.stability import SimulationDiverged
from tissue.physics.state import Control
from tissue.stepping.autostep import damped_critical_dt
from tissue_tools.guarded import GuardedStepper


def plane(N, k, law, h, c, gamma):
    """An N x N unit-spacing plane, all four families of one law, no virtual springs."""
    i, j = np.meshgrid(np.arange(N, dtype=float), np.arange(N, dtype=float), indexing="ij")
    lat = np.stack([i, j, 0.1 * np.sin(i) * np.cos(j)], -1)
    fams = {n: FamilyParams(k=k, c=c, law=law, h=h) for n in ("structural", "shear", "bending", "reinforcing")}
    return build_model(lat, PhysicsParams(families=fams, virtual=VirtualParams(enabled=False), mass=0.05,
                                          global_damping=gamma))


def test_guarded_stepper_recovers_from_stiffening_under_load():
    """A dynamic law under a large load stiffens: the rest-state guard is not enough, the
    stepper re-guards at the loaded state instead of returning NaN."""
    model = plane(N=5, k=10.0, law="dynamic", h=200.0, c=0.1, gamma=1.0)
    f = np.zeros((model.n, 3))
    f[12, 2] = 5e3
    stepper = GuardedStepper(model, "symplectic", 0.9 * damped_critical_dt(model)[0])
    s = model.initial_state()
    for _ in range(200):
        s = stepper.advance(s, Control(forces=f))
        assert s.is_finite()
    assert stepper.regards >= 1 and stepper.messages


def test_guarded_stepper_refuses_clearly():
    model = plane(N=4, k=10.0, law="exponential", h=5.0, c=0.0, gamma=0.0)
    f = np.zeros((model.n, 3))
    f[5, 2] = 1e12
    stepper = GuardedStepper(model, "symplectic", 1e-2)
    s = model.initial_state()
    with pytest.raises(SimulationDiverged, match="implicit Euler"):
        for _ in range(500):
            s = stepper.advance(s, Control(forces=f))
    assert s.is_finite()  # the last returned state is good
