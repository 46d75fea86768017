"""Scenes: one TOML file describes everything a simulation run needs.

A scene names its data (the built-in synthetic sample or a frame-sequence
file), the display geometry, the physics model and its parameters, constant
loads, interaction settings and playback. The schema below is the single
source of truth: the CLI, the viewer and the REST API all validate through it.
Unknown keys are refused (a typo must not be silently ignored).

Built-in scenes live in ``tissue/scenes/*.toml``; users pass their own by path.
A data file (``.csv``, ``.npy``, ``.json``) given where a scene is expected is
run with the default physics (:func:`scene_for_data_file`).

Units: lengths in data units (millimetres for the sample), time in seconds,
forces in model units, masses in model units per particle.
"""

from __future__ import annotations

import difflib
import tomllib
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from tissue.errors import SceneError
from tissue.names import (
    ACCURACY_NAMES,
    FAMILY_NAMES,
    FIXED_NAMES,
    INTEGRATOR_NAMES,
    LAW_NAMES,
    MAX_DISPLAY_RESOLUTION,
    MAX_LOADS,
    MAX_PHYSICS_LATTICE,
    MAX_SCENE_FILE_BYTES,
    MAX_SUBSTEPS,
    PRECISION_NAMES,
)

DATA_SUFFIXES = (".csv", ".npy", ".json")

Finite = Annotated[float, Field(allow_inf_nan=False)]
NonNeg = Annotated[float, Field(ge=0.0, allow_inf_nan=False)]
Positive = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]
Vec3 = tuple[Finite, Finite, Finite]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class DataSpec(_Strict):
    """Where the frames come from."""

    source: str = Field("sample", description='"sample" or a path to a CSV / NPY / JSON sequence')
    lattice: tuple[Annotated[int, Field(ge=2, le=16)], Annotated[int, Field(ge=2, le=16)]] = (3, 3)
    frames: Annotated[int, Field(ge=1, le=100_000)] = 800
    fps: Positive = Field(40.0, description="data frame rate, frames per second")


class BaseSurfaceSpec(_Strict):
    """SPEC 1.5: a fixed detail field added along the smooth surface's normal."""

    enabled: bool = True
    source: str = Field("generated", description='"generated" (sample prior) or a file path')
    scale: Finite = Field(1.0, description="height scale, data units (mm) per unit of the file")


class GeometrySpec(_Strict):
    resolution: Annotated[int, Field(ge=2, le=MAX_DISPLAY_RESOLUTION)] = 64
    method: Literal["auto", "bezier", "piecewise"] = "auto"
    base_surface: BaseSurfaceSpec = BaseSurfaceSpec()


#: The defaults of a bare scene are the built-in heart's (issue 12): a scene that states only
#: ``name`` simulates like ``tissue/scenes/heart.toml``. Values are ours (the article gives
#: none): k in force/length, c in force*time/length, h per the law (dynamic: force/length^2).
FAMILY_DEFAULTS: dict[str, dict[str, Any]] = {
    "structural": {"k": 40.0, "c": 0.3, "law": "dynamic", "h": 20.0},
    "shear": {"k": 20.0, "c": 0.2, "law": "linear", "h": 0.0},
    "bending": {"k": 8.0, "c": 0.02, "law": "linear", "h": 0.0},
    "reinforcing": {"k": 8.0, "c": 0.02, "law": "linear", "h": 0.0},
}


class FamilySpec(_Strict):
    """One spring family (SPEC 2): f = law(dl) + c * (relative velocity along the spring).

    No field defaults here: a family's defaults are its row of :data:`FAMILY_DEFAULTS`,
    filled in by :class:`PhysicsSpec` for the keys a scene leaves out."""

    enabled: bool = True
    k: NonNeg = Field(description="small-strain stiffness k0, force per length")
    c: NonNeg = Field(description="damping, force per velocity")
    law: Literal[LAW_NAMES]  # type: ignore[valid-type]
    h: NonNeg = Field(description="nonlinearity: dynamic law f = (k + h|dl|) dl; exponential b")


class VirtualSpec(_Strict):
    """SPEC 2.2 virtual body springs: f = h1 l^2 + h2 l + h3 (ramped below eps) + c v.

    creep = (h1, h2, h3) while the spring extends, relax while it shortens (h1
    force/length^2, h2 force/length, h3 force); eps (length) ramps h3 to zero at
    rest; continuous scales the relaxation law at each extend -> shorten switch so the
    force is continuous (``false`` is the article's plain switch, see
    :class:`tissue.physics.params.VirtualParams`). Defaults: the heart's (ours)."""

    enabled: bool = True
    creep: tuple[NonNeg, NonNeg, NonNeg] = (2.0, 1.0, 0.02)
    relax: tuple[NonNeg, NonNeg, NonNeg] = (2.0, 1.5, 0.02)
    c: NonNeg = 0.1
    eps: Positive = 0.05
    continuous: bool = True


def _family_field(name: str):
    return Field(default_factory=lambda: FamilySpec(**FAMILY_DEFAULTS[name]))


class PhysicsSpec(_Strict):
    """The physics model and its step (SPEC 2). The only user-facing definition of the
    physics: the model is built from it by :func:`tissue.physics.params.physics_model_params`.

    ``integrator`` / ``dt`` / ``substeps`` are what the user asked for; with an
    ``accuracy`` other than manual (or a ``tolerance``) the simulation chooses its own
    step and shows it beside these (``Simulation.step_setting``), leaving them as set.
    Defaults: the built-in heart's (16 x 16 particles, 1/960 s x 16 substeps = real time
    at 60 frames/s; mass and damping ours)."""

    enabled: bool = True
    lattice: tuple[
        Annotated[int, Field(ge=2, le=MAX_PHYSICS_LATTICE)],
        Annotated[int, Field(ge=2, le=MAX_PHYSICS_LATTICE)],
    ] | Literal["data"] = (16, 16)
    mass: Positive = Field(0.01, description="mass per particle")
    fixed: Literal[FIXED_NAMES] | Annotated[  # type: ignore[valid-type]
        list[Annotated[int, Field(ge=0, lt=MAX_PHYSICS_LATTICE**2)]],
        Field(max_length=MAX_PHYSICS_LATTICE**2)] = "corners"
    global_damping: NonNeg = Field(5.0, description="mass-proportional damping rate, 1/s")
    integrator: Literal[INTEGRATOR_NAMES] = "symplectic"  # type: ignore[valid-type]
    dt: Annotated[float, Field(gt=0.0, le=1.0, allow_inf_nan=False)] = 1.0 / 960.0
    substeps: Annotated[int, Field(ge=1, le=MAX_SUBSTEPS)] = 16
    accuracy: Literal[ACCURACY_NAMES] = Field(  # type: ignore[valid-type]
        "manual", description="fast / balanced / accurate (relative position error 1e-2 / 1e-3 / "
        "1e-4): the simulation picks integrator, dt and substeps; manual uses them as given")
    tolerance: Annotated[float, Field(gt=0.0, lt=1.0, allow_inf_nan=False)] | None = Field(
        None, description="a relative position-error tolerance; overrides accuracy when set")
    precision: Literal[PRECISION_NAMES] = Field(  # type: ignore[valid-type]
        "float64", description="the compiled kernel's spring path: float64, or float32 (half the "
        "spring bytes, relative error ~1e-5; see docs/performance.md); manual accuracy only: the "
        "automatic choice picks its own (float32 only for tolerances >= 1e-3)")
    structural: FamilySpec = _family_field("structural")
    shear: FamilySpec = _family_field("shear")
    bending: FamilySpec = _family_field("bending")
    reinforcing: FamilySpec = _family_field("reinforcing")
    virtual: VirtualSpec = VirtualSpec()

    @model_validator(mode="before")
    @classmethod
    def _family_defaults(cls, data: Any) -> Any:
        """A family table fills in only what it states; the rest is its default row."""
        if not isinstance(data, dict):
            return data
        out = dict(data)
        for name in FAMILY_NAMES:
            given = out.get(name)
            if isinstance(given, dict):
                out[name] = {**FAMILY_DEFAULTS[name], **given}
        return out


class LoadSpec(_Strict):
    """A constant external force on one physics particle (row-major index)."""

    particle: Annotated[int, Field(ge=0)]
    force: Vec3


class InteractionSpec(_Strict):
    """Point-and-drag: a spring pulling the picked particles towards the pointer
    (defaults: the heart's, ours).

    ``auto`` (default): stiffness, force limit and grab radius are derived from the model
    at each grab (:mod:`tissue.physics.drag`); the three numbers below are used only with
    ``auto = false``. ``lift``: the pull also rises towards the viewer by ``lift`` times
    the pointer's offset (on the pointer's ray; 0 = in the camera-facing plane)."""

    auto: bool = Field(True, description="derive drag stiffness, force limit and grab radius "
                                         "from the model at each grab")
    lift: Annotated[float, Field(ge=0.0, le=5.0, allow_inf_nan=False)] = Field(
        1.0, description="rise towards the viewer per unit of pointer offset")
    drag_stiffness: NonNeg = 20.0
    drag_damping: NonNeg = 0.1
    max_force: Positive = 40.0
    radius: NonNeg = Field(1.0, description="falloff radius (data units); 0 = nearest particle only")


class PlaybackSpec(_Strict):
    playing: bool = True
    speed: Annotated[float, Field(ge=0.0, le=10.0, allow_inf_nan=False)] = 1.0
    frame: Annotated[int, Field(ge=0)] = 0
    fps: Annotated[float, Field(gt=0.0, le=240.0, allow_inf_nan=False)] = Field(
        60.0, description="simulation / display frame rate"
    )


class ServeSpec(_Strict):
    """How ``tissue serve`` shows the scene when its ``--mode`` is not given."""

    mode: Literal["shared", "private"] = Field(
        "shared", description="shared: one tissue for every browser; private: one per tab")


class Scene(_Strict):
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
    (:func:`tissue.data.files.read_file_text`), nested no deeper than the parser's recursion
    limit; SceneError naming the file otherwise."""
    from tissue.data.files import read_file_text

    p = Path(path)
    text = read_file_text(p, "scene file", limit=MAX_SCENE_FILE_BYTES, error=SceneError)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SceneError(f"{p}: not valid TOML: {exc}") from None
    except RecursionError:
        raise SceneError(f"{p}: not valid TOML: arrays or tables nested too deeply") from None
    return scene_from_dict(data, source=str(p), path=str(p.resolve()))


def builtin_scene_names() -> list[str]:
    """Names of the built-in scenes (``tissue/scenes/*.toml``)."""
    root = resources.files("tissue") / "scenes"
    return sorted(f.name[:-5] for f in root.iterdir() if f.name.endswith(".toml"))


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
    """Resolve what a user typed: a built-in scene name, a scene file path, or a data file path."""
    if spec in builtin_scene_names():
        return load_scene_file(builtin_scene_path(spec))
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
