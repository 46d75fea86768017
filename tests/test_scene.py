"""Scene files: the schema accepts the built-ins and refuses bad input with a clear message."""

import pytest

from tissue.errors import SceneError
from tissue.scene import builtin_scene_names, load_scene_file, resolve_scene, scene_from_dict


def test_builtin_scenes_validate():
    names = builtin_scene_names()
    assert "heart" in names
    for name in names:
        sc = resolve_scene(name)
        assert sc.name == name


def test_unknown_key_is_refused_with_its_path(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text('name = "x"\n[physics.structural]\nstiffnes = 3\n')
    with pytest.raises(SceneError) as err:
        load_scene_file(p)
    msg = str(err.value)
    assert str(p) in msg and "physics.structural.stiffnes" in msg


def test_bad_value_names_field_value_and_expectation():
    with pytest.raises(SceneError) as err:
        scene_from_dict({"name": "x", "physics": {"dt": -1.0}}, source="a.toml")
    msg = str(err.value)
    assert "a.toml" in msg and "physics.dt" in msg and "-1.0" in msg and "greater than 0" in msg


@pytest.mark.parametrize("value", ["nan", "inf"])
def test_non_finite_numbers_refused(value):
    with pytest.raises(SceneError, match="physics.mass"):
        scene_from_dict({"name": "x", "physics": {"mass": float(value)}})


def test_load_index_out_of_range_refused():
    # the default physics lattice is the heart's 16 x 16 = 256 particles
    with pytest.raises(SceneError, match=r"loads\[0\].particle = 256 is out of range"):
        scene_from_dict({"name": "x", "loads": [{"particle": 256, "force": [0, 0, 1]}]})
    with pytest.raises(SceneError, match=r"loads\[0\].particle = 9 is out of range"):
        scene_from_dict({"name": "x", "physics": {"lattice": "data"},
                         "loads": [{"particle": 9, "force": [0, 0, 1]}]})


def test_invalid_toml_names_file(tmp_path):
    p = tmp_path / "broken.toml"
    p.write_text("name = \n")
    with pytest.raises(SceneError, match="broken.toml: not valid TOML"):
        load_scene_file(p)


def test_missing_file_and_unknown_name():
    with pytest.raises(SceneError, match="not found"):
        resolve_scene("/nonexistent/scene.toml")
    with pytest.raises(SceneError, match="unknown scene 'nope'"):
        resolve_scene("nope")


def test_data_file_becomes_a_scene(tmp_path):
    import numpy as np

    p = tmp_path / "seq.npy"
    np.save(p, np.random.default_rng(0).normal(size=(4, 3, 3, 3)))
    sc = resolve_scene(str(p))
    assert sc.data.source == str(p.resolve())
    assert sc.geometry.base_surface.enabled is False
