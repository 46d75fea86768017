"""Shared builders for the physics tests (NumPy reference backend)."""

import numpy as np
import pytest

from tissue.physics.model import build_model
from tissue.physics.params import FamilyParams, PhysicsParams, VirtualParams

ARTICLE = np.array(
    [
        [2.449, -5.161, 43.124], [5.597, -5.083, 42.853], [8.698, -5.136, 42.088],
        [2.508, -2.281, 41.294], [5.550, -2.241, 41.133], [8.599, -2.287, 41.717],
        [2.612, 0.480, 40.384], [5.550, 0.444, 39.870], [8.581, 0.434, 40.607],
    ]
).reshape(3, 3, 3)  # fmt: skip


def lattice(P=4, Q=5, seed=0, noise=0.1):
    """A slightly perturbed, slightly curved P x Q lattice (P, Q, 3)."""
    rng = np.random.default_rng(seed)
    i, j = np.meshgrid(np.arange(P, dtype=float), np.arange(Q, dtype=float), indexing="ij")
    lat = np.stack([j, i, 0.1 * (i - P / 2) ** 2 - 0.05 * j], axis=-1)
    return lat + noise * rng.standard_normal(lat.shape)


def e2_virtual(**kw) -> VirtualParams:
    """E2's virtual springs (tissue/scenes/experiments/e2.toml), stated here: the tests need a
    fixed model, not whatever the scene defaults become."""
    return VirtualParams(**{"creep": (1.0, 0.5, 0.0), "relax": (3.0, 0.2, 0.02), "c": 1.0,
                            "eps": 0.05, **kw})


def e2_params(**kw) -> PhysicsParams:
    """E2's model (the article's 3 x 3 data setup): families k 10 / 5 / 2 / 2, c 0.5 / 0.25 /
    0.1 / 0.1, linear; E2's virtual springs; unit mass, corners fixed, no global damping."""
    fams = {"structural": FamilyParams(k=10.0, c=0.5), "shear": FamilyParams(k=5.0, c=0.25),
            "bending": FamilyParams(k=2.0, c=0.1), "reinforcing": FamilyParams(k=2.0, c=0.1)}
    return PhysicsParams(**{"families": fams, "virtual": e2_virtual(), **kw})


def mixed_params(fixed="corners", virtual=True, damping=True, continuous=True, creep=(1.0, 0.5, 0.3),
                 relax=(2.0, 0.8, 0.1), eps=0.2, global_damping=None, mass=1.0, gravity=(0.0, 0.0, 0.0)):  # fmt: skip
    """Every family with a different law; virtual springs with distinct branches."""
    c = 0.3 if damping else 0.0
    fams = {
        "structural": FamilyParams(k=10.0, c=c, law="linear"),
        "shear": FamilyParams(k=5.0, c=c / 2, law="dynamic", h=3.0),
        "bending": FamilyParams(k=2.0, c=c / 3, law="exponential", h=0.7),
        "reinforcing": FamilyParams(k=3.0, c=c / 4, law="dynamic", h=1.0),
    }
    vp = VirtualParams(enabled=virtual, creep=creep, relax=relax, c=0.5 if damping else 0.0, eps=eps,
                       continuous=continuous)  # fmt: skip
    gd = (0.2 if damping else 0.0) if global_damping is None else global_damping
    return PhysicsParams(families=fams, virtual=vp, fixed=fixed, global_damping=gd, mass=mass, gravity=gravity)


@pytest.fixture
def make_model():
    """Factory: make_model(P=4, Q=5, seed=0, **mixed_params kwargs) -> Model."""

    def _make(P=4, Q=5, seed=0, noise=0.1, **kw):
        return build_model(lattice(P, Q, seed, noise), mixed_params(**kw))

    return _make


def random_state(model, seed=1, dx=0.2, dv=0.5):
    """A state near rest with random offsets / velocities (fixed particles prescribed)."""
    rng = np.random.default_rng(seed)
    s = model.initial_state()
    s.x += dx * rng.standard_normal(s.x.shape)
    s.v += dv * rng.standard_normal(s.v.shape)
    s.extending[:] = rng.random(model.n) < 0.5
    s.relax_scale[:] = rng.uniform(0.5, 1.5, model.n)
    model.apply_fixed(s)
    return s


@pytest.fixture
def rand_state():
    return random_state


@pytest.fixture
def article_lattice():
    return ARTICLE.copy()
