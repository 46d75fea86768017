"""Model building: families, fixed particles, per-spring values, rest lattice playback, params."""

import numpy as np
import pytest
from tolerances import ROUNDOFF, assert_close

from tissue.errors import ParameterError
from tissue.physics.model import build_model, build_model_from_data, family_pairs, fixed_mask
from tissue.physics.params import FamilyParams, PhysicsParams, VirtualParams, physics_model_params

from .conftest import e2_params, e2_virtual, lattice, mixed_params


@pytest.mark.parametrize(
    "family, count",
    [
        ("structural", lambda P, Q: (P - 1) * Q + P * (Q - 1)),
        ("shear", lambda P, Q: 2 * (P - 1) * (Q - 1)),
        ("bending", lambda P, Q: (P - 2) * Q + P * (Q - 2)),
        ("reinforcing", lambda P, Q: 2 * (P - 2) * (Q - 2)),
    ],
)
def test_family_pair_counts_and_offsets(family, count):
    P, Q = 5, 7
    pairs, offs = family_pairs((P, Q), family)
    assert len(pairs) == count(P, Q)
    ia, ja = np.divmod(pairs[:, 0], Q)
    ib, jb = np.divmod(pairs[:, 1], Q)
    np.testing.assert_array_equal(np.stack([ib - ia, jb - ja], 1), offs)
    assert len({tuple(p) for p in np.sort(pairs, 1)}) == len(pairs)  # no duplicates


def test_article_lattice_builds_only_useful_springs(article_lattice):
    model = build_model(article_lattice, e2_params())
    # 3 x 3, corners fixed: reinforcing springs join corner to corner -> not built;
    # bending keeps the two springs through the centre row / column
    assert set(model.families) == {"structural", "shear", "bending"}
    assert model.families["bending"].stop - model.families["bending"].start == 2
    assert model.fixed.sum() == 4 and list(np.nonzero(model.fixed)[0]) == [0, 2, 6, 8]
    np.testing.assert_allclose(
        model.springs.rest, np.linalg.norm(model.rest[model.springs.pairs[:, 1]] - model.rest[model.springs.pairs[:, 0]], axis=1)
    )
    keep_all = build_model(article_lattice, e2_params(skip_fixed_springs=False))
    assert "reinforcing" in keep_all.families


def test_disabled_or_zero_families_are_not_built():
    fams = {
        "structural": FamilyParams(k=1.0),
        "shear": FamilyParams(enabled=False, k=4.0),
        "bending": FamilyParams(k=0.0, c=1.0),
    }
    model = build_model(lattice(4, 4), PhysicsParams(families=fams, virtual=VirtualParams(enabled=False)))
    assert list(model.families) == ["structural"]
    assert model.virtual is None
    assert set(model.springs.family.tolist()) == {0}


def test_fixed_masks_and_errors():
    assert fixed_mask((3, 4), "none").sum() == 0
    assert fixed_mask((3, 4), "corners").sum() == 4
    assert fixed_mask((3, 4), "border").sum() == 10
    np.testing.assert_array_equal(np.nonzero(fixed_mask((3, 4), [1, 5]))[0], [1, 5])
    with pytest.raises(ParameterError, match="index 12 out of range 0..11"):
        fixed_mask((3, 4), [12])
    with pytest.raises(ParameterError, match="fixed"):
        build_model(lattice(3, 3), e2_params(fixed="edges"))


def test_per_spring_values_direction_scale_and_fields():
    P, Q = 4, 4
    field = np.ones((P, Q))
    field[:, 2:] = 3.0  # a stiffer region
    fams = {"structural": FamilyParams(k=2.0, direction_scale=(1.0, 5.0), k_field=field)}
    model = build_model(lattice(P, Q, noise=0), PhysicsParams(families=fams, virtual=e2_virtual(), fixed="none"))
    s = model.springs
    di = np.divmod(s.pairs[:, 1], Q)[0] - np.divmod(s.pairs[:, 0], Q)[0]
    ja, jb = s.pairs[:, 0] % Q, s.pairs[:, 1] % Q
    expect = 2.0 * np.where(di != 0, 1.0, 5.0) * 0.5 * (field.reshape(-1)[s.pairs[:, 0]] + field.reshape(-1)[s.pairs[:, 1]])
    np.testing.assert_allclose(s.k, expect)
    assert s.k[(di == 0) & (ja >= 2) & (jb >= 2)].min() > s.k[(di == 0) & (jb <= 1)].max()
    model.set_family_values("structural", k=7.0)
    assert np.all(model.springs.k == 7.0)
    with pytest.raises(ParameterError, match="not built"):
        model.set_family_values("shear", k=1.0)


def test_set_rest_moves_rest_lengths_anchors_and_fixed_particles():
    lat = lattice(4, 5)
    model = build_model(lat, mixed_params())
    state = model.initial_state()
    new = lat * 1.1 + np.array([0.0, 0.0, 2.0])
    model.set_rest(new, dt=0.5)
    np.testing.assert_allclose(model.rest, new.reshape(-1, 3))
    d = new.reshape(-1, 3)[model.springs.pairs[:, 1]] - new.reshape(-1, 3)[model.springs.pairs[:, 0]]
    np.testing.assert_allclose(model.springs.rest, np.linalg.norm(d, axis=1))
    np.testing.assert_allclose(model.anchor_velocity, (new - lat).reshape(-1, 3) / 0.5)
    model.apply_fixed(state)
    np.testing.assert_allclose(state.x[model.fixed], new.reshape(-1, 3)[model.fixed])
    with pytest.raises(ParameterError, match=r"expected shape \(4, 5, 3\)"):
        model.set_rest(lat[:3])
    bad = new.copy()
    bad[1, 2, 0] = np.nan
    with pytest.raises(ParameterError, match=r"non-finite value at lattice index \(1, 2\)"):
        model.set_rest(bad)


@pytest.mark.parametrize("threshold, expect", [(10**9, "held"), (0, "released")])
def test_rest_lengths_hold_the_gil_only_for_a_small_spring_set(monkeypatch, threshold, expect):
    """A small spring set's pass (a few us) keeps the GIL, a large one's lets other threads
    run; both give the reference lengths."""
    from tissue.physics import model as M

    assert M.NUMBA_AVAILABLE  # a dependency (pyproject.toml)
    called = []
    for name, tag in (("_rest_lengths", "held"), ("_rest_lengths_released", "released")):
        real = getattr(M, name)
        monkeypatch.setattr(M, name, lambda *a, _real=real, _tag=tag: (called.append(_tag), _real(*a)))
    monkeypatch.setattr(M, "RELEASE_GIL_SPRINGS", threshold)
    lat = lattice(6, 7)
    model = build_model(lat, mixed_params())
    new = lat * 1.3
    called.clear()
    model.set_rest(new)
    assert called == [expect]
    d = new.reshape(-1, 3)[model.springs.pairs[:, 1]] - new.reshape(-1, 3)[model.springs.pairs[:, 0]]
    np.testing.assert_allclose(model.springs.rest, np.linalg.norm(d, axis=1), rtol=1e-15)


def test_physics_lattice_sampled_on_the_interpolating_surface(article_lattice):
    model = build_model_from_data(article_lattice, e2_params(), shape=(5, 5))
    assert model.shape == (5, 5)
    rest = model.lattice(model.rest)
    # uniform (u, v) grid through the data: corners and the centre are data points
    for (a, b), (c, d) in (((0, 0), (0, 0)), ((4, 4), (2, 2)), ((2, 2), (1, 1)), ((0, 4), (0, 2))):
        assert_close(rest[a, b], article_lattice[c, d], f"physics lattice {a, b} on data {c, d}", 50 * ROUNDOFF)
    moved = article_lattice + 1.0
    model.set_data(moved)
    assert_close(model.lattice(model.rest)[4, 0], moved[2, 0], "corner after set_data", 50 * ROUNDOFF)
    same = build_model_from_data(article_lattice, e2_params())
    np.testing.assert_array_equal(same.rest, article_lattice.reshape(-1, 3))


def test_params_come_from_the_scene_schema_and_the_model_guards_its_inputs():
    from tissue.scene import PhysicsSpec

    spec = PhysicsSpec.model_validate(
        {"mass": 2.0, "fixed": [0, 1], "shear": {"k": 3.0, "law": "dynamic", "h": 1.0},
         "bending": {"enabled": False}, "virtual": {"creep": [1, 2, 3], "eps": 0.1}})  # fmt: skip
    p = physics_model_params(spec)
    assert p.families["shear"].k == 3.0 and p.families["shear"].law == "dynamic"
    assert p.families["structural"].k == PhysicsSpec().structural.k  # the schema's default kept
    assert not p.families["bending"].enabled
    assert p.virtual.creep == (1.0, 2.0, 3.0) and (p.mass, p.fixed) == (2.0, [0, 1])
    with pytest.raises(ParameterError, match=r"families\.structural\.k: expected a value >= 0"):
        build_model(lattice(3, 3), e2_params(families={"structural": FamilyParams(k=-1.0)}))
    with pytest.raises(ParameterError, match=r"virtual\.eps"):
        e2_params(virtual=e2_virtual(eps=0.0)).check()
    with pytest.raises(ParameterError, match="mass"):
        e2_params(mass=0.0).check()


def test_set_rest_recomputes_every_spring_length_as_the_distance_of_its_ends():
    """The compiled rest-length pass (every frame of a beating scene) gives |rest_b - rest_a|."""
    from tissue.simulation import build_simulation

    model = build_simulation("heart").model
    rng = np.random.default_rng(3)
    moved = model.lattice(model.rest) + 0.2 * rng.standard_normal((*model.shape, 3))
    model.set_rest(moved)
    p, rest = model.springs.pairs, moved.reshape(-1, 3)
    want = np.linalg.norm(rest[p[:, 1]] - rest[p[:, 0]], axis=1)
    np.testing.assert_allclose(model.springs.rest, want, rtol=1e-14, atol=0)
