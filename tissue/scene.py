"""Scenes: one TOML file describes everything a simulation run needs.

A scene names its data (the built-in synthetic sample or a frame-sequence
file), the display geometry, the physics model and its parameters, constant
loads, interaction settings and playback. The schema is the single source of
truth: the CLI, the viewer and the REST API all validate through it. Its tables
(with every field's default, bounds, unit and label) are :mod:`tissue.spec`; this
module is the whole scene, its error messages and its files.
Unknown keys are refused (a typo must not be silently ignored).

Built-in scenes live in ``tissue/scenes/*.toml``; users pass their own by path.
A data file (``.csv``, ``.npy``, ``.json``) given where a scene is expected is
run with the default physics (:func:`scene_for_data_file`).

Units: lengths in data units (millimetres for the sample), time in seconds,
forces in model units, masses in model units per particle.
"""

from __future__ import annotations

import difflib
import math
import tomllib
from collections.abc import Mapping
from importlib import resources
from pathlib import Path
from typing import Annotated, Any

from pydantic import BaseModel, Field, ValidationError, field_validator, model_validator

from tissue.errors import SceneError
from tissue.names import FAMILY_NAMES, MAX_LOADS, MAX_SCENE_FILE_BYTES
from tissue.spec import (
    FAMILY_DEFAULTS,
    BaseSurfaceSpec,
    DataSpec,
    FamilySpec,
    GeometrySpec,
    InteractionSpec,
    LoadSpec,
    PhysicsSpec,
    PlaybackSpec,
    ServeSpec,
    Table,
    VirtualSpec,
)

DATA_SUFFIXES = (".csv", ".npy", ".json")

__all__ = [
    "DATA_SUFFIXES",
    "FAMILY_DEFAULTS",
    "FAMILY_NAMES",
    "BaseSurfaceSpec",
    "DataSpec",
    "FamilySpec",
    "GeometrySpec",
    "InteractionSpec",
    "LoadSpec",
    "PhysicsSpec",
    "PlaybackSpec",
    "Scene",
    "ServeSpec",
    "VirtualSpec",
    "builtin_scene_names",
    "builtin_scene_path",
    "format_validation_error",
    "builtin_experiment_names",
    "experiment_scene",
    "load_particle",
    "load_scene_file",
    "resolve_scene",
    "scene_for_data_file",
    "scene_from_dict",
]


class Scene(Table):
    """A whole scene. ``path`` is where it was read from (for resolving relative files)."""

    name: str
    title: str = ""
    description: str = ""
    data: DataSpec = DataSpec()
    geometry: GeometrySpec = GeometrySpec()
    physics: PhysicsSpec = PhysicsSpec()
    loads: Annotated[list[LoadSpec], Field(max_length=MAX_LOADS)] = []
    interaction: InteractionSpec = InteractionSpec()
    playback: PlaybackSpec = PlaybackSpec()
    measurement: str | None = Field(
        None, description="a measurement JSON file (relative to this file) whose measured "
        "points the viewer can overlay (tissue calibrate)")
    serve: ServeSpec = ServeSpec()
    path: str | None = Field(None, exclude=True)

    @field_validator("name")
    @classmethod
    def _name_ok(cls, v: str) -> str:
        if not v or len(v) > 64 or not all(ch.isalnum() or ch in "-_." for ch in v):
            raise ValueError("must be 1-64 characters of letters, digits, '-', '_' or '.'")
        return v

    @model_validator(mode="after")
    def _consistent(self) -> Scene:
        p, q = self.physics_lattice()
        n = p * q
        for i, load in enumerate(self.loads):
            if load.particle >= n:
                raise ValueError(
                    f"loads[{i}].particle = {load.particle} is out of range: the physics lattice "
                    f"is {p} x {q} = {n} particles (indices 0..{n - 1})"
                )
        if isinstance(self.physics.fixed, list):
            bad = [i for i in self.physics.fixed if i >= n]
            if bad:
                raise ValueError(
                    f"physics.fixed has indices {bad} out of range 0..{n - 1} "
                    f"({p} x {q} physics lattice)"
                )
        return self

    # ------------------------------------------------------------------ helpers
    def physics_lattice(self) -> tuple[int, int]:
        """(P, Q) of the physics lattice; ``"data"`` means the data lattice itself."""
        if self.physics.lattice == "data":
            return self.data_lattice()
        return tuple(self.physics.lattice)  # type: ignore[return-value]

    def data_lattice(self) -> tuple[int, int]:
        """(m, n) of the data lattice. For a file source this needs the file: the
        scene stores the declared one, :class:`tissue.simulation.Simulation`
        re-checks against the loaded frames."""
        return tuple(self.data.lattice)  # type: ignore[return-value]

    def resolve(self, relpath: str) -> Path:
        """Resolve a file named in the scene relative to the scene file's folder."""
        p = Path(relpath).expanduser()
        if not p.is_absolute() and self.path:
            p = Path(self.path).parent / p
        return p


# ---------------------------------------------------------------------- errors
def _model_at(loc: tuple, root: type[BaseModel]) -> type[BaseModel] | None:
    """The schema model that holds the field at ``loc`` (a pydantic error location), or None."""
    model: Any = root
    for key in loc:
        if isinstance(key, int):  # a list item: the model stays the item's
            continue
        field = model.model_fields.get(key) if isinstance(model, type) else None
        if field is None:
            return None
        model = _submodel(field.annotation)
        if model is None:
            return None
    return model


def _submodel(annotation: Any) -> type[BaseModel] | None:
    """The BaseModel inside an annotation such as ``FamilySpec`` or ``list[LoadSpec]``."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    for arg in getattr(annotation, "__args__", ()):
        found = _submodel(arg)
        if found is not None:
            return found
    return None


def _unknown_key_message(loc: tuple, root: type[BaseModel]) -> str:
    """"unknown key; did you mean 'x'?" from the valid keys at that level (difflib)."""
    model = _model_at(loc[:-1], root)
    valid = [k for k in (model.model_fields if model else {}) if k != "path"]
    close = difflib.get_close_matches(str(loc[-1]), valid, n=1, cutoff=0.6)
    hint = f"did you mean {close[0]!r}?" if close else f"valid keys: {', '.join(valid)}"
    return f"unknown key ({hint})" if valid else "unknown key"


def format_validation_error(err: ValidationError, source: str, prefix: str = "",
                            root: type[BaseModel] | None = None) -> str:
    """One line per error: ``source: field.path = value: what was expected``.

    ``prefix`` is prepended to the field path (e.g. ``"physics."``) and ``root`` is the schema
    model validated (default :class:`Scene`): an unknown key names the closest valid key at its
    level ("did you mean ..."). A value is shown only when it is a scalar (never a table's repr).
    """
    root = root or Scene
    lines = []
    for e in err.errors():
        loc_t = tuple(e.get("loc", ()))
        loc = prefix + "".join(f"[{x}]" if isinstance(x, int) else f".{x}" for x in loc_t
                               ).lstrip(".") or "(top level)"
        kind = e.get("type")
        msg = e.get("msg", "invalid").removeprefix("Value error, ")
        if kind == "extra_forbidden" and loc_t:
            lines.append(f"{source}: {loc}: {_unknown_key_message(loc_t, root)}")
            continue
        if not loc_t:  # a whole-scene check: its message names the fields itself
            lines.append(f"{source}: {msg}")
            continue
        value = e.get("input")
        if "input" in e and kind != "missing" and not isinstance(value, dict | list):
            text = repr(value)
            if len(text) > 80:
                text = text[:77] + "..."
            lines.append(f"{source}: {loc} = {text}: {msg}")
        else:
            lines.append(f"{source}: {loc}: {msg}")
    return "\n".join(lines)


def scene_from_dict(data: dict[str, Any], source: str = "<scene>", path: str | None = None) -> Scene:
    """Validate a plain dict (parsed TOML or JSON) into a :class:`Scene`.

    Raises :class:`SceneError` naming ``source``, the field path, the value and
    what was expected.
    """
    if not isinstance(data, dict):
        raise SceneError(f"{source}: a scene must be a table/object, got {type(data).__name__}")
    try:
        scene = Scene.model_validate({**data, "path": path})
    except ValidationError as err:
        raise SceneError(format_validation_error(err, source)) from None
    return scene


def load_scene_file(path: str | Path) -> Scene:
    """Read and validate a TOML scene file: a regular file of at most ``MAX_SCENE_FILE_BYTES``
    (:func:`tissue.files.read_file_text`), nested no deeper than the parser's recursion
    limit; SceneError naming the file otherwise."""
    from tissue.files import read_file_text

    p = Path(path)
    text = read_file_text(p, "scene file", limit=MAX_SCENE_FILE_BYTES, error=SceneError)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SceneError(f"{p}: not valid TOML: {exc}") from None
    except RecursionError:
        raise SceneError(f"{p}: not valid TOML: arrays or tables nested too deeply") from None
    if "run" in data and "name" not in data:  # an article experiment's file loads as its scene
        title = next((ln.lstrip("# ").strip() for ln in text.splitlines() if ln.startswith("#")), "")
        return experiment_scene(data, p.resolve(), title)
    return scene_from_dict(data, source=str(p), path=str(p.resolve()))


def builtin_scene_names() -> list[str]:
    """Names of the built-in scenes (``tissue/scenes/*.toml``)."""
    root = resources.files("tissue") / "scenes"
    return sorted(f.name[:-5] for f in root.iterdir() if f.name.endswith(".toml"))


def builtin_experiment_names() -> list[str]:
    """Names of the article's experiments with a scene file (``E1`` .. ``E7``)."""
    root = resources.files("tissue") / "scenes" / "experiments"
    return sorted(f.name[:-5].upper() for f in root.iterdir() if f.name.endswith(".toml"))


def builtin_scene_path(name: str) -> Path:
    return Path(str(resources.files("tissue") / "scenes" / f"{name}.toml"))


def scene_for_data_file(path: str | Path) -> Scene:
    """A scene that plays a user's frame-sequence file with the default physics."""
    p = Path(path).expanduser().resolve()
    name = "".join(ch if (ch.isalnum() or ch in "-_.") else "_" for ch in p.stem)[:64] or "data"
    return scene_from_dict(
        {"name": name, "title": f"Data file {p.name}", "data": {"source": str(p)},
         "geometry": {"base_surface": {"enabled": False}}},
        source=str(p),
        path=str(p),
    )


def resolve_scene(spec: str) -> Scene:
    """Resolve what a user typed: a built-in scene name, an experiment's name (``E2``: its
    scene), a scene file path, or a data file path."""
    if spec in builtin_scene_names():
        return load_scene_file(builtin_scene_path(spec))
    if spec.upper() in builtin_experiment_names():
        return load_scene_file(builtin_scene_path(f"experiments/{spec.lower()}"))
    p = Path(spec).expanduser()
    if p.suffix.lower() in DATA_SUFFIXES:
        if not p.exists():
            raise SceneError(f"{p}: data file not found")
        if not p.is_file():
            raise SceneError(f"{p}: cannot read data file: not a regular file")
        return scene_for_data_file(p)
    if p.suffix.lower() == ".toml" or p.exists():
        return load_scene_file(p)
    raise SceneError(
        f"unknown scene {spec!r}: expected a built-in scene ({', '.join(builtin_scene_names())}), "
        f"a .toml scene file, or a data file ({', '.join(DATA_SUFFIXES)})"
    )


# ------------------------------------------------------------------ experiment files
def load_particle(cfg: Mapping[str, Any], source: str) -> int:
    """The 0-based row-major particle of an experiment's ``[load]`` table.

    Raises SceneError naming ``source`` for a missing index or the old 1-based ``point``."""
    load = cfg.get("load") or {}
    if "point" in load:
        p = load["point"]
        hint = f"particle = {p - 1}" if isinstance(p, int) and p >= 1 else "particle = INDEX"
        raise SceneError(f"{source}: load.point = {p!r}: particles are 0-based like a "
                         f"scene's [[loads]] and a measurement's loads; write {hint}")
    p = load.get("particle")
    if not isinstance(p, int) or isinstance(p, bool) or p < 0:
        raise SceneError(f"{source}: load.particle = {p!r}: expected a 0-based particle index")
    return p


def experiment_scene(cfg: Mapping[str, Any], path: Path, title: str = "") -> Scene:
    """The scene of an experiment table with measured ``points``, ``[physics]`` and one
    ``[load]`` force (E2, E5, E7): its points as the one inline frame and the physics
    lattice (m x n, m = n = sqrt(len(points))), its physics as written with ``[run]``'s
    integrator and dt as the manual step, its load as the scene's one constant load,
    paused. Raises SceneError naming the file for an experiment that is not one scene
    (a sweep of forces, two cases, a force evaluation, a timing)."""
    p = Path(path)
    if not all(isinstance(cfg.get(k), dict | None) for k in ("load", "physics", "run")):
        raise SceneError(f"{p.name}: [load], [physics] and [run] must be tables")
    missing = [k for k in ("points", "physics") if k not in cfg]
    if missing or "force" not in (cfg.get("load") or {}):
        what = ", ".join(missing) or "[load] force"
        raise SceneError(f"{p.name}: this experiment is not one scene (it has no "
                         f"{what}); run it with `tissue experiment {p.stem.upper()}`")
    points = cfg["points"]
    side = math.isqrt(len(points)) if isinstance(points, list) else 0
    if side < 2 or side * side != len(points):
        raise SceneError(f"{p.name}: points: expected a square lattice of [x, y, z] points")
    run = cfg.get("run") or {}
    physics = {**cfg["physics"], "lattice": "data", "accuracy": "manual", "substeps": 1}
    for key in ("integrator", "dt"):
        if key in run:
            physics[key] = run[key]
    data = {
        "name": p.stem,
        "title": title or p.stem.upper(),
        "data": {"source": "inline", "lattice": [side, side], "frames": 1, "points": points},
        "geometry": {"base_surface": {"enabled": False}},
        "physics": physics,
        "loads": [{"particle": load_particle(cfg, p.name), "force": cfg["load"]["force"]}],
        "playback": {"playing": False},
    }
    return scene_from_dict(data, p.name, path=str(p))
