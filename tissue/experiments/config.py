"""Experiment scene files: ``tissue/scenes/experiments/eN.toml`` read and checked.

An experiment file states its physics in the scene dialect (``[physics]``,
``[physics.structural]``, ``[physics.virtual]``), checked through the scene schema
(:class:`tissue.spec.PhysicsSpec`) here, above the physics: :func:`experiment_physics`
gives the model's parameters, :func:`experiment_config` the whole file with run options.

Particles are named 0-based in row-major order everywhere (``[load] particle = 4``, as in a
scene's ``[[loads]]`` and a measurement's ``loads``); the article's 1-based point numbers
appear only in comments and printed labels. An experiment with measured points, physics
and one load loads as a scene (:func:`tissue.scene.experiment_scene`, through
:func:`tissue.scene.load_scene_file`): ``tissue calibrate --scene E2``,
``tissue run E2`` and the viewer take it like any scene file.
"""

from __future__ import annotations

import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from tissue.errors import ParameterError
from tissue.names import FAMILY_NAMES
from tissue.physics.params import PhysicsParams, physics_model_params
from tissue.scene import format_validation_error, load_particle, load_scene_file
from tissue.spec import PhysicsSpec

__all__ = ["COEFFICIENT_KEYS", "coefficients_line", "coefficients_of", "experiment_config",
           "experiment_physics", "load_particle", "scene_coefficients"]

#: the [physics] tables ``tissue experiment --physics FILE`` takes from another scene: its
#: coefficients, never the experiment's lattice, fixed points or step
COEFFICIENT_KEYS = (*FAMILY_NAMES, "virtual", "mass", "global_damping")


def coefficients_of(physics: PhysicsSpec) -> dict[str, Any]:
    """A scene's coefficient tables (``COEFFICIENT_KEYS``, scene dialect, JSON types): the
    spring families (k, c, law, h, enabled), the virtual springs, mass, global damping."""
    d = physics.model_dump(mode="json")
    return {k: d[k] for k in COEFFICIENT_KEYS}


def scene_coefficients(path) -> dict[str, Any]:
    """:func:`coefficients_of` the scene file at ``path`` (``tissue experiment --physics``)."""
    return coefficients_of(load_scene_file(path).physics)


def coefficients_line(coeffs: dict[str, Any]) -> str:
    """One line naming the families' k and the creep law of :func:`coefficients_of`'s dict."""
    return (", ".join(f"{f}.k {coeffs[f]['k']:.4g}" for f in FAMILY_NAMES) + ", virtual creep ("
            + ", ".join(f"{h:.4g}" for h in coeffs["virtual"]["creep"]) + ")")


def experiment_physics(table: Mapping[str, Any], source: str = "physics") -> PhysicsParams:
    """An experiment's ``[physics]`` table (scene dialect) through the scene schema.

    Raises ParameterError naming ``source``, the field and the value."""
    try:
        spec = PhysicsSpec.model_validate(dict(table))
    except ValidationError as err:
        raise ParameterError(format_validation_error(err, source, prefix="physics.",
                                                     root=PhysicsSpec)) from None
    return physics_model_params(spec)


def experiment_config(path, options: Mapping[str, Any] | None = None) -> dict:
    """Read an experiment scene file (plain TOML) and apply run options.

    path: the ``tissue/scenes/experiments/eN.toml`` file. ``options`` override
    keys of its ``[run]`` table by name (``run(dt=0.01)``); an unknown name
    raises ParameterError listing the accepted ones. The option ``physics`` (a dict of
    whole ``[physics]`` tables, e.g. :func:`coefficients_of` another scene) replaces those
    tables of the file's ``[physics]`` (ParameterError when the file has none). A ``[physics]`` table is
    checked through the scene schema here (:func:`experiment_physics`), so a bad
    value is refused on load naming the file and field. Returns the whole table.
    """
    p = Path(path)
    try:
        cfg = tomllib.loads(p.read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ParameterError(f"{p}: cannot read the experiment scene: {exc}") from exc
    options = dict(options or {})
    physics = options.pop("physics", None)
    if physics is not None:
        if "physics" not in cfg:
            raise ParameterError(f"{p.name}: this experiment has no [physics] table: "
                                 "there are no coefficients to replace")
        cfg["physics"].update(physics)
    if "physics" in cfg:
        experiment_physics(cfg["physics"], p.name)
    run = cfg.setdefault("run", {})
    for key, value in options.items():
        if key not in run:
            raise ParameterError(
                f"{p.name}: unknown option {key!r}; expected one of {sorted(run)} (the [run] table)"
            )
        run[key] = value
    return cfg
