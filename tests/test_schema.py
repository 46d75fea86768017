"""One physics schema (issue 10): every built-in scene and experiment file goes through
tissue.scene.PhysicsSpec and builds its model; the defaults are the heart's; names and
limits are defined once."""

from importlib import resources

import numpy as np
import pytest

from tissue import names
from tissue.errors import ParameterError
from tissue.experiments import EXPERIMENTS, load_experiment
from tissue.experiments.config import experiment_config, experiment_physics
from tissue.physics.integrators import INTEGRATORS
from tissue.physics.laws import LAWS
from tissue.physics.model import build_model
from tissue.physics.params import physics_model_params
from tissue.scene import (
    PhysicsSpec,
    builtin_scene_names,
    builtin_scene_path,
    load_scene_file,
    scene_from_dict,
)
from tissue.simulation import Simulation

EXPERIMENT_FILES = sorted(
    f for f in (resources.files("tissue") / "scenes" / "experiments").iterdir()
    if f.name.endswith(".toml"))


@pytest.mark.parametrize("name", builtin_scene_names())
def test_every_builtin_scene_loads_and_builds_its_model(name):
    scene = load_scene_file(builtin_scene_path(name))
    sim = Simulation(scene)
    assert sim.model.n == scene.physics_lattice()[0] * scene.physics_lattice()[1]
    assert sim.model.params == physics_model_params(scene.physics)


@pytest.mark.parametrize("path", EXPERIMENT_FILES, ids=lambda p: p.name)
def test_every_experiment_file_goes_through_the_one_schema(path):
    cfg = experiment_config(path)
    assert "families" not in cfg.get("physics", {}), "the old [physics.families.*] dialect"
    if "physics" in cfg:
        params = experiment_physics(cfg["physics"], path.name)
        if "points" in cfg:
            lattice = np.asarray(cfg["points"], dtype=float).reshape(3, 3, 3)
        else:  # E3: its 4 x 4 lattice
            lattice = load_experiment("E3").lattice(cfg)
        model = build_model(lattice, params)
        assert model.n == lattice.shape[0] * lattice.shape[1]
        assert params.global_damping == cfg["physics"]["global_damping"]  # stated, not defaulted


def test_every_experiment_module_names_its_file():
    for key in EXPERIMENTS:
        scene = load_experiment(key).SCENE
        assert scene.name == f"{key.lower()}.toml" and scene.exists()


def test_a_bare_scene_is_the_builtin_heart():
    heart = load_scene_file(builtin_scene_path("heart"))
    bare = scene_from_dict({"name": "heart"})
    for table in ("data", "geometry", "physics", "interaction", "playback"):
        assert getattr(bare, table) == getattr(heart, table), table
    # name plus docs/scenes.md's [[loads]] entry is accepted
    scene_from_dict({"name": "mine", "loads": [{"particle": 136, "force": [0.0, 0.0, -20.0]}]})


def test_a_partial_family_table_keeps_the_family_defaults():
    ph = PhysicsSpec.model_validate({"structural": {"c": 0.5}})
    assert (ph.structural.k, ph.structural.c, ph.structural.law) == (40.0, 0.5, "dynamic")
    assert ph.shear == PhysicsSpec().shear


def test_experiment_physics_error_names_file_field_and_value():
    with pytest.raises(ParameterError, match=r"e9.toml: physics.shear.k = -1.0"):
        experiment_physics({"shear": {"k": -1.0}}, "e9.toml")
    with pytest.raises(ParameterError, match=r"physics.families"):
        experiment_physics({"families": {"shear": {"k": 1.0}}}, "old.toml")


def test_names_match_the_registries():
    assert tuple(LAWS) == names.LAW_NAMES
    assert tuple(INTEGRATORS) == names.INTEGRATOR_NAMES
    assert names.ACCURACY_NAMES == ("fast", "balanced", "accurate", "manual")
    schema = PhysicsSpec.model_json_schema()
    assert schema["properties"]["integrator"]["enum"] == list(names.INTEGRATOR_NAMES)
    assert schema["properties"]["substeps"]["maximum"] == names.MAX_SUBSTEPS



def _scene_example() -> str:
    import pathlib
    import re

    text = (pathlib.Path(__file__).resolve().parent.parent / "docs" / "scenes.md").read_text()
    return re.search(r"## Scene format.*?```toml\n(.*?)```", text, re.S).group(1)


def test_the_scene_example_lists_the_defaults():
    import tomllib

    block = _scene_example()
    example = scene_from_dict(tomllib.loads(block))
    bare = scene_from_dict({"name": "heart", "loads": [dict(ld) for ld in tomllib.loads(block)["loads"]]})
    tables = {"data", "geometry", "physics", "loads", "interaction", "playback", "serve"}
    assert example.model_dump(include=tables) == bare.model_dump(include=tables)


def test_the_scene_example_names_every_key_of_the_schema():
    """docs/scenes.md's example shows every key (set, or commented out when it has no default
    value worth writing): a new schema field without documentation fails here."""
    import re
    import typing

    from pydantic import BaseModel

    from tissue.scene import Scene

    def keys(model: type[BaseModel]) -> set[str]:
        out = set()
        for name, field in model.model_fields.items():
            if field.exclude:
                continue
            sub = field.annotation
            if typing.get_origin(sub) is list:  # [[loads]]: the keys of one entry
                sub = typing.get_args(sub)[0]
            sub = typing.get_args(sub)[0] if typing.get_origin(sub) is typing.Annotated else sub
            out |= keys(sub) if isinstance(sub, type) and issubclass(sub, BaseModel) else {name}
        return out

    block = _scene_example()
    shown = set(re.findall(r"^#? ?(\w+) *=", block, re.M))
    assert not keys(Scene) - shown, f"keys missing from docs/scenes.md: {sorted(keys(Scene) - shown)}"
