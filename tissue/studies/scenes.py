"""Scenes as task payloads: TOML text, dotted-path values, and THE model builder.

A study task (a sweep point, a calibration start) carries only picklable data:
the scene as TOML text plus the values to set. This module is the one place
that turns a :class:`tissue.scene.Scene` into a physics model for studies and
calibration (:func:`scene_model`), so the unified physics schema is
a one-line change here.

Dotted paths address scene fields: ``physics.structural.k``,
``physics.integrator``, ``physics.virtual.creep.1`` (an index into a vector).
"""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from tissue.errors import ParameterError, SceneError
from tissue.scene import Scene, scene_from_dict

__all__ = [
    "NO_FILE_SOURCES",
    "get_path",
    "scene_input_files",
    "scene_from_toml",
    "scene_model",
    "scene_rest_lattice",
    "scene_to_toml",
    "scene_with",
]

#: scene fields that name a file, resolved relative to the scene file
FILE_FIELDS = (("data", "source"), ("geometry", "base_surface", "source"), ("measurement",))
#: scene ``source`` values that name no file
NO_FILE_SOURCES = ("sample", "inline", "generated", "", "none")


def scene_model(scene: Scene, rest_lattice: np.ndarray):
    """The physics Model of ``scene`` on ``rest_lattice`` (P, Q, 3) float64 (data units).

    THE scene -> model call of studies and calibration.
    """
    from tissue.physics.model import build_model
    from tissue.physics.params import physics_model_params

    return build_model(rest_lattice, physics_model_params(scene.physics))


def scene_rest_lattice(scene: Scene) -> np.ndarray:
    """The physics rest lattice (P, Q, 3) float64 of a scene at its start frame.

    The data frame at ``playback.frame`` sampled on the interpolating surface
    (the identity when the physics lattice is the data lattice), as
    :class:`tissue.simulation.Simulation` does.
    """
    from tissue.geometry.operators import surface_operator
    from tissue.simulation import load_scene_frames

    frames = load_scene_frames(scene)
    data = frames[scene.playback.frame % len(frames)]
    m, n = data.shape[:2]
    shape = scene.physics_lattice() if scene.physics.lattice != "data" else (m, n)
    if tuple(shape) == (m, n):
        return np.array(data, dtype=np.float64)
    op = surface_operator(m, n, shape[0], shape[1], scene.geometry.method)
    return np.asarray(op.apply(data), dtype=np.float64).reshape(shape[0], shape[1], 3)


# ------------------------------------------------------------------------ TOML text
def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ParameterError(f"cannot write the non-finite value {v!r} to TOML")
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise ParameterError(f"cannot write {type(v).__name__} {v!r} to TOML")


def _toml_table(d: dict, prefix: str, out: list[str]) -> None:
    scalars = {k: v for k, v in d.items() if v is not None and not isinstance(v, dict)
               and not (isinstance(v, list) and v and all(isinstance(x, dict) for x in v))}
    for k, v in scalars.items():
        out.append(f"{k} = {_toml_value(v)}")
    for k, v in d.items():
        name = f"{prefix}.{k}" if prefix else k
        if isinstance(v, dict):
            out.append(f"\n[{name}]")
            _toml_table(v, name, out)
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            for item in v:
                out.append(f"\n[[{name}]]")
                _toml_table(item, name, out)


def scene_to_toml(scene: Scene, absolute_paths: bool = True) -> str:
    """The scene as TOML text that :func:`scene_from_toml` (and ``tissue run``) read back equal.

    absolute_paths: write file fields (data, base surface, measurement) as
    absolute paths, so the text means the same from anywhere (a worker, a new file).
    """
    d = scene.model_dump(mode="json")
    if absolute_paths and scene.path:
        for fields, node, val in _named_files(d):
            node[fields[-1]] = str(scene.resolve(val).resolve())
    out: list[str] = []
    _toml_table(d, "", out)
    return "\n".join(out).lstrip() + "\n"


def scene_input_files(scene: Scene) -> list[tuple[str, Path]]:
    """The files running ``scene`` reads, as (field, path): ``scene`` (the scene file itself, or
    the data file it was made for), then each :data:`FILE_FIELDS` field naming a file."""
    out = [("scene", Path(scene.path))] if scene.path else []
    out += [(".".join(fields), scene.resolve(val))
            for fields, _node, val in _named_files(scene.model_dump(mode="json"))]
    return out


def _named_files(d: dict):
    """(fields, the table holding the last field, value) of each :data:`FILE_FIELDS` field of
    the scene dump ``d`` that names a file."""
    for fields in FILE_FIELDS:
        node = d
        for f in fields[:-1]:
            node = node.get(f) or {}
        val = node.get(fields[-1])
        if isinstance(val, str) and val not in NO_FILE_SOURCES:
            yield fields, node, val


def scene_from_toml(text: str, source: str = "<scene text>") -> Scene:
    """Parse and validate scene TOML text (SceneError naming ``source`` when bad)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SceneError(f"{source}: not valid TOML: {exc}") from None
    return scene_from_dict(data, source=source)


# ------------------------------------------------------------------------ dotted paths
def _walk(d: Any, parts: list[str], path: str):
    node = d
    for p in parts[:-1]:
        node = _child(node, p, path)
    return node, parts[-1]


def _child(node: Any, key: str, path: str):
    if isinstance(node, dict) and key in node:
        return node[key]
    if isinstance(node, list | tuple) and key.isdigit() and int(key) < len(node):
        return node[int(key)]
    raise ParameterError(f"{path}: no such scene field (at {key!r})")


def get_path(scene: Scene, path: str) -> Any:
    """The value of a dotted scene path, e.g. ``physics.structural.k`` or ``physics.virtual.creep.1``."""
    d = scene.model_dump(mode="python")
    node, last = _walk(d, path.split("."), path)
    return _child(node, last, path)


def scene_with(scene: Scene, values: dict[str, Any], source: str = "values") -> Scene:
    """A validated copy of ``scene`` with dotted-path ``values`` set (the scene's path kept).

    Raises ParameterError for an unknown path, SceneError (naming the field) for a bad value.
    """
    d = _lists(scene.model_dump(mode="python"))
    for path, val in values.items():
        node, last = _walk(d, path.split("."), path)
        if isinstance(node, dict) and last in node:
            node[last] = val
        elif isinstance(node, list) and last.isdigit() and int(last) < len(node):
            node[int(last)] = val
        else:
            raise ParameterError(f"{path}: no such scene field (at {last!r})")
    return scene_from_dict(d, source=source, path=scene.path)


def _lists(d: Any) -> Any:
    """Tuples -> lists, recursively (so vector entries can be set by index)."""
    if isinstance(d, dict):
        return {k: _lists(v) for k, v in d.items()}
    if isinstance(d, list | tuple):
        return [_lists(v) for v in d]
    return d
