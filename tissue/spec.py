"""The scene's tables: the one definition of every field, its default, bounds, unit and label.

A scene (:class:`tissue.scene.Scene`) is made of these pydantic tables; the physics model is
built from :class:`PhysicsSpec` (:mod:`tissue.physics.params` derives its plain values from
the same fields), the viewer's panel lists its controls from the ``x-ui`` metadata here
(:func:`controls`), and the REST API's parameter bodies are these tables
(:func:`partial_model` makes the every-field-optional patch models). Unknown keys are refused.

This module sits below the physics and the scene files: it imports only the names and
limits (:mod:`tissue.names`) and pydantic.

Units: lengths in data units (millimetres for the sample, "mm" in the labels), time in
seconds, forces in model units ("force"), masses in model units per particle.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache
from typing import Annotated, Any, Literal, Optional, get_args, get_origin

from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    create_model,
    field_validator,
    model_validator,
)

from tissue.names import (
    ACCURACY_NAMES,
    FAMILY_NAMES,
    FIXED_NAMES,
    INTEGRATOR_NAMES,
    LAW_NAMES,
    MAX_DATA_COORDINATE,
    MAX_DISPLAY_RESOLUTION,
    MAX_PHYSICS_LATTICE,
    MAX_SUBSTEPS,
    PRECISION_NAMES,
    SERVE_MODES,
)

__all__ = [
    "FAMILY_DEFAULTS",
    "PARAMS_TABLES",
    "BaseSurfaceSpec",
    "DataSpec",
    "FamilySpec",
    "GeometrySpec",
    "InteractionSpec",
    "LoadSpec",
    "ParamControl",
    "PhysicsSpec",
    "PlaybackSpec",
    "ServeSpec",
    "VirtualSpec",
    "controls",
    "partial_model",
]

Finite = Annotated[float, Field(allow_inf_nan=False)]
NonNeg = Annotated[float, Field(ge=0.0, allow_inf_nan=False)]
Positive = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]
Vec3 = tuple[Finite, Finite, Finite]
#: a data coordinate (length units): bounded like every data file's
Coordinate = Annotated[float, Field(ge=-MAX_DATA_COORDINATE, le=MAX_DATA_COORDINATE,
                                    allow_inf_nan=False)]


#: the JSON-schema key of a field's panel metadata (an OpenAPI extension keyword)
UI_KEY = "x-ui"


def ui(label: str, unit: str = "", lo: float | None = None, hi: float | None = None,
       step: float | None = None, kind: str | None = None, help: str | None = None,
       items: tuple[str, ...] = (), units: tuple[str, ...] = ()) -> dict:
    """A field's panel metadata (``json_schema_extra={UI_KEY: ...}``): its label, unit, the
    panel's range ``lo..hi`` (within the field's bounds) and step, ``kind`` (``slider``
    default for numbers, ``number``: a typed box; booleans are checkboxes, choices
    dropdowns), a help line; a tuple field names its ``items`` (one control each, with
    ``units``)."""
    meta = {"label": label, "unit": unit, "lo": lo, "hi": hi, "step": step, "kind": kind,
            "help": help, "items": list(items), "units": list(units)}
    return {UI_KEY: {k: v for k, v in meta.items() if v not in (None, [])}}


class Table(BaseModel):
    """A table of the scene: unknown keys refused, assignments validated."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class DataSpec(Table):
    """Where the frames come from: the sample, a file, or one frame written in the scene
    (``source = "inline"``: ``points``, m x n [x, y, z] row-major in data units, mm)."""

    source: str = Field("sample", description='"sample", "inline" (the points below) or a path '
                        "to a CSV / NPY / JSON sequence")
    lattice: tuple[Annotated[int, Field(ge=2, le=16)], Annotated[int, Field(ge=2, le=16)]] = (3, 3)
    frames: Annotated[int, Field(ge=1, le=100_000)] = 800
    fps: Positive = Field(40.0, description="data frame rate, frames per second")
    points: list[tuple[Coordinate, Coordinate, Coordinate]] | None = Field(
        None, max_length=16 * 16, description='one frame, row-major, with source = "inline"')

    @model_validator(mode="after")
    def _inline(self) -> DataSpec:
        if self.source == "inline":
            m, n = self.lattice
            if self.points is None:
                raise ValueError('points: source = "inline" needs the points of its one frame')
            if len(self.points) != m * n:
                raise ValueError(f"points: {len(self.points)} points for a {m} x {n} lattice "
                                 f"(expected {m * n}, row-major)")
            if self.frames != 1:
                raise ValueError(f"frames: an inline frame is one frame, got frames = {self.frames}")
        elif self.points is not None:
            raise ValueError(f'points: given with source = {self.source!r}; inline points need '
                             'source = "inline"')
        return self


class BaseSurfaceSpec(Table):
    """SPEC 1.5: a fixed detail field added along the smooth surface's normal."""

    enabled: bool = Field(True, json_schema_extra=ui(
        "base surface", help="superpose the prior detail field"))
    source: str = Field("generated", description='"generated" (sample prior) or a file path')
    scale: Finite = Field(1.0, description="height scale, data units (mm) per unit of the file")


class GeometrySpec(Table):
    resolution: Annotated[int, Field(ge=2, le=MAX_DISPLAY_RESOLUTION)] = Field(
        64, description="display grid R x R", json_schema_extra=ui(
            "refinement R", lo=4, hi=MAX_DISPLAY_RESOLUTION, step=1, help="display grid R x R"))
    method: Literal["auto", "bezier", "piecewise"] = "auto"
    base_surface: BaseSurfaceSpec = BaseSurfaceSpec()


#: The defaults of a bare scene are the built-in heart's: a scene that states only ``name``
#: simulates like ``tissue/scenes/heart.toml``. Values are ours (the article gives none):
#: k in force/length, c in force*time/length, h per the law (dynamic: force/length^2).
FAMILY_DEFAULTS: dict[str, dict[str, Any]] = {
    "structural": {"k": 40.0, "c": 0.3, "law": "dynamic", "h": 20.0},
    "shear": {"k": 20.0, "c": 0.2, "law": "linear", "h": 0.0},
    "bending": {"k": 8.0, "c": 0.02, "law": "linear", "h": 0.0},
    "reinforcing": {"k": 8.0, "c": 0.02, "law": "linear", "h": 0.0},
}


class FamilySpec(Table):
    """One spring family (SPEC 2): f = law(dl) + c * (relative velocity along the spring).

    No field defaults here: a family's defaults are its row of :data:`FAMILY_DEFAULTS`,
    filled in by :class:`PhysicsSpec` for the keys a scene leaves out."""

    enabled: bool = Field(True, json_schema_extra=ui("enabled"))
    k: NonNeg = Field(description="small-strain stiffness k0, force per length",
                      json_schema_extra=ui("k", "force/mm", 0.0, 200.0, 0.5,
                                           help="small-strain stiffness k0"))
    c: NonNeg = Field(description="damping, force per velocity",
                      json_schema_extra=ui("c", "force s/mm", 0.0, 2.0, 0.01,
                                           help="damping along the spring"))
    law: Literal[LAW_NAMES] = Field(json_schema_extra=ui(  # type: ignore[valid-type]
        "law", help="linear f = k dl; dynamic f = (k + h|dl|) dl; exponential"))
    h: NonNeg = Field(description="nonlinearity: dynamic law f = (k + h|dl|) dl; exponential b",
                      json_schema_extra=ui("h", "", 0.0, 200.0, 0.5,
                                           help="nonlinearity of the law"))


def _virtual_law(word: str) -> dict:
    return ui(word, lo=0.0, hi=20.0, step=0.01, items=("h1", "h2", "h3"),
              units=("force/mm^2", "force/mm", "force"),
              help="f = h1 l^2 + h2 l + h3 while " + ("extending" if word == "creep" else "shortening"))


class VirtualSpec(Table):
    """SPEC 2.2 virtual body springs: f = h1 l^2 + h2 l + h3 (ramped below eps) + c v.

    creep = (h1, h2, h3) while the spring extends, relax while it shortens (h1
    force/length^2, h2 force/length, h3 force); eps (length) ramps h3 to zero at
    rest; continuous scales the relaxation law at each extend -> shorten switch so the
    force is continuous (``false`` is the article's plain switch, see
    :class:`tissue.physics.params.VirtualParams`). Defaults: the heart's (ours)."""

    enabled: bool = Field(True, json_schema_extra=ui("enabled"))
    creep: tuple[NonNeg, NonNeg, NonNeg] = Field((2.0, 1.0, 0.02), json_schema_extra=_virtual_law("creep"))
    relax: tuple[NonNeg, NonNeg, NonNeg] = Field((2.0, 1.5, 0.02), json_schema_extra=_virtual_law("relax"))
    c: NonNeg = Field(0.1, description="damping, force per velocity",
                      json_schema_extra=ui("c", "force s/mm", 0.0, 2.0, 0.01))
    eps: Positive = Field(0.05, description="ramp length of h3 (length)")
    continuous: bool = True


def _family_field(name: str):
    return Field(default_factory=lambda: FamilySpec(**FAMILY_DEFAULTS[name]))


class PhysicsSpec(Table):
    """The physics model and its step (SPEC 2). The only user-facing definition of the
    physics: the model is built from it by :func:`tissue.physics.params.physics_model_params`.

    ``integrator`` / ``dt`` / ``substeps`` are what the user asked for; with an
    ``accuracy`` other than manual (or a ``tolerance``) the simulation chooses its own
    step and shows it beside these (``Simulation.step_setting``), leaving them as set.
    Defaults: the built-in heart's (16 x 16 particles, 1/960 s x 16 substeps = real time
    at 60 frames/s; mass and damping ours)."""

    enabled: bool = Field(True, json_schema_extra=ui("physics on"))
    lattice: tuple[
        Annotated[int, Field(ge=2, le=MAX_PHYSICS_LATTICE)],
        Annotated[int, Field(ge=2, le=MAX_PHYSICS_LATTICE)],
    ] | Literal["data"] = (16, 16)
    mass: Positive = Field(0.01, description="mass per particle",
                           json_schema_extra=ui("mass / particle", "", 1e-4, 100.0, 1e-3, "number"))
    fixed: Literal[FIXED_NAMES] | Annotated[  # type: ignore[valid-type]
        list[Annotated[int, Field(ge=0, lt=MAX_PHYSICS_LATTICE**2)]],
        Field(max_length=MAX_PHYSICS_LATTICE**2)] = "corners"
    global_damping: NonNeg = Field(5.0, description="mass-proportional damping rate, 1/s",
                                   json_schema_extra=ui("global damping", "1/s", 0.0, 50.0, 0.1))
    integrator: Literal[INTEGRATOR_NAMES] = Field(  # type: ignore[valid-type]
        "symplectic", json_schema_extra=ui("integrator"))
    dt: Annotated[float, Field(gt=0.0, le=1.0, allow_inf_nan=False)] = Field(
        1.0 / 960.0, description="time step, s",
        json_schema_extra=ui("dt", "s", 1e-6, 0.1, 1e-5, "number"))
    substeps: Annotated[int, Field(ge=1, le=MAX_SUBSTEPS)] = Field(
        16, description="integrator steps per display frame",
        json_schema_extra=ui("substeps / frame", "", 1, min(MAX_SUBSTEPS, 200), 1))
    accuracy: Literal[ACCURACY_NAMES] = Field(  # type: ignore[valid-type]
        "manual", description="fast / balanced / accurate (relative position error 1e-2 / 1e-3 / "
        "1e-4): the simulation picks integrator, dt and substeps; manual uses them as given",
        json_schema_extra=ui("accuracy", help="fast / balanced / accurate pick the integrator, "
                             "dt and substeps; manual uses the values below"))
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


class LoadSpec(Table):
    """A constant external force on one physics particle (row-major index)."""

    particle: Annotated[int, Field(ge=0)]
    force: Vec3


class InteractionSpec(Table):
    """Point-and-drag: a spring pulling the picked particles towards the pointer
    (defaults: the heart's, ours; :class:`tissue.physics.state.DragForce` takes its
    defaults from here too).

    ``auto`` (default): stiffness, force limit and grab radius are derived at each grab
    point from the tissue as the scene started (:mod:`tissue.physics.drag`), so a tissue
    made softer later moves further under the same pull; the three numbers below are used
    only with ``auto = false``. ``lift``: the pull also rises towards the viewer by ``lift`` times
    the pointer's offset (on the pointer's ray; 0 = in the camera-facing plane)."""

    auto: bool = Field(True, description="derive drag stiffness, force limit and grab radius "
                                         "from the tissue as the scene started",
                       json_schema_extra=ui("drag from the model", help="stiffness, force limit "
                                            "and grab radius derived from the tissue as the "
                                            "scene started (a softer tissue then moves "
                                            "further); off uses the three below"))
    lift: Annotated[float, Field(ge=0.0, le=5.0, allow_inf_nan=False)] = Field(
        1.0, description="rise towards the viewer per unit of pointer offset",
        json_schema_extra=ui("lift towards viewer", "", 0.0, 2.0, 0.05))
    drag_stiffness: NonNeg = Field(20.0, description="drag spring stiffness, force per length",
                                   json_schema_extra=ui("drag stiffness", "force/mm", 0.0, 200.0, 0.5))
    drag_damping: NonNeg = Field(0.1, description="drag damping, force per velocity")
    max_force: Positive = Field(40.0, description="largest total drag force",
                                json_schema_extra=ui("force limit", "", 0.1, 500.0, 0.1))
    radius: NonNeg = Field(1.0, description="falloff radius (data units); 0 = nearest particle only",
                           json_schema_extra=ui("grab radius", "mm", 0.0, 5.0, 0.05))


class PlaybackSpec(Table):
    playing: bool = Field(True, json_schema_extra=ui("playing"))
    speed: Annotated[float, Field(ge=0.0, le=10.0, allow_inf_nan=False)] = Field(
        1.0, description="playback speed, x real time",
        json_schema_extra=ui("speed", "x real time", 0.0, 4.0, 0.05))
    frame: Annotated[int, Field(ge=0)] = 0
    fps: Annotated[float, Field(gt=0.0, le=240.0, allow_inf_nan=False)] = Field(
        60.0, description="simulation / display frame rate"
    )
    watch_fps: Annotated[float, Field(ge=0.0, le=240.0, allow_inf_nan=False)] = Field(
        30.0, description="frame rate while the tissue only follows the beat (nothing "
        "dragged, loaded or settling), at most fps; 0: fps; else at least 1")

    @field_validator("watch_fps")
    @classmethod
    def _watch_rate(cls, v: float) -> float:
        if 0.0 < v < 1.0:  # a frame a minute would stall the loop's commands' frames
            raise ValueError(f"{v}: expected 0 (the full rate) or 1..240 frames/s")
        return v


class ServeSpec(Table):
    """How ``tissue serve`` shows the scene when its ``--mode`` is not given."""

    mode: Literal[SERVE_MODES] = Field(  # type: ignore[valid-type]
        "shared", description="shared: one tissue for every browser; private: one per tab; "
        "class: every student's tab watches the lecturer's tissue until it takes its own "
        "(needs --token and --admin-token)")


#: the tables a running simulation's parameters are made of (``Simulation.params``), by key
PARAMS_TABLES: dict[str, type[BaseModel]] = {
    "geometry": GeometrySpec, "physics": PhysicsSpec, "interaction": InteractionSpec,
    "playback": PlaybackSpec}


# ---------------------------------------------------------------------- panel controls
@dataclass(frozen=True)
class ParamControl:
    """One panel control derived from a schema field (:func:`controls`).

    path: the parameter path, e.g. ``("physics", "structural", "k")`` (a tuple item's index
    as its last key: ``("physics", "virtual", "creep", "0")``); label and unit (``text``:
    both, as the panel shows them); kind: ``checkbox`` | ``dropdown`` | ``slider`` |
    ``number``; min / max / step: the panel's range (numbers); options (dropdowns); help."""

    path: tuple[str, ...]
    label: str
    kind: str
    unit: str = ""
    min: float = 0.0
    max: float = 1.0
    step: float = 0.01
    options: tuple[str, ...] = ()
    help: str | None = None

    @property
    def text(self) -> str:
        """The label as shown: ``"k (force/mm)"``."""
        return f"{self.label} ({self.unit})" if self.unit else self.label


def _literal_options(annotation: Any) -> tuple[str, ...]:
    if get_origin(annotation) is Literal:
        return tuple(str(a) for a in get_args(annotation))
    return ()


def _field_controls(path: tuple[str, ...], field) -> list[ParamControl]:
    meta = (field.json_schema_extra or {}).get(UI_KEY) if isinstance(field.json_schema_extra, dict) else None
    if meta is None:
        return []
    ann = field.annotation
    rng = {"min": meta.get("lo", 0.0), "max": meta.get("hi", 1.0), "step": meta.get("step", 0.01)}
    options = _literal_options(ann)
    if ann is bool:
        kind = "checkbox"
    elif options:
        kind = "dropdown"
    else:
        kind = meta.get("kind", "slider")
    if meta.get("items"):  # a tuple field: one control per item
        units = meta.get("units") or [""] * len(meta["items"])
        return [ParamControl(path + (str(i),), f"{meta['label']} {item}", kind, units[i],
                             options=options, help=meta.get("help"), **rng)
                for i, item in enumerate(meta["items"])]
    return [ParamControl(path, meta["label"], kind, meta.get("unit", ""), options=options,
                         help=meta.get("help"), **rng)]


def _model_controls(path: tuple[str, ...], model: type[BaseModel]) -> list[ParamControl]:
    out: list[ParamControl] = []
    for name, field in model.model_fields.items():
        sub = field.annotation
        if isinstance(sub, type) and issubclass(sub, BaseModel):
            out += _model_controls(path + (name,), sub)
        else:
            out += _field_controls(path + (name,), field)
    return out


@cache
def _all_controls() -> tuple[ParamControl, ...]:
    out: list[ParamControl] = []
    for key, model in PARAMS_TABLES.items():
        out += _model_controls((key,), model)
    return tuple(out)


def controls(under: tuple[str, ...] = ()) -> list[ParamControl]:
    """The panel's controls, in schema order, derived from the ``x-ui`` metadata of the
    parameter tables (:data:`PARAMS_TABLES`): every field that has it, each tuple item of a
    tuple field. ``under``: only those whose path starts with it, e.g. ``("physics", "shear")``."""
    return [c for c in _all_controls() if c.path[:len(under)] == tuple(under)]


# ---------------------------------------------------------------------- patch models
@cache
def partial_model(model: type[BaseModel]) -> type[BaseModel]:
    """``model`` with every field optional (default None), nested tables partial too: the
    body of a partial change (``PATCH /api/params``), generated from the table itself so its
    types, choices, descriptions and panel metadata are the table's. A field's own bounds
    are shown in its JSON schema (``minimum`` ...) and checked where every change is: by the
    whole merged scene's validation (one message naming the field and value). Unknown keys
    are refused.

    A JSON body is taken at its word, as its schema says (strict types): ``0`` is not
    ``false``, ``"1.5"`` not a number, ``true`` not an integer; an integer is a number, an
    array a tuple, and an integral float (``7.0``) an integer."""
    fields: dict[str, Any] = {}
    for name, field in model.model_fields.items():
        if field.exclude:
            continue
        ann = field.annotation
        if isinstance(ann, type) and issubclass(ann, BaseModel):
            ann = partial_model(ann)
        else:
            ann = Annotated[ann, BeforeValidator(_from_json(ann))]
        extra = {**(field.json_schema_extra or {}), **_bounds_schema(field)}
        fields[name] = (Optional[ann], Field(None, description=field.description,  # noqa: UP045
                                             json_schema_extra=extra or None))
    return create_model(f"{model.__name__}Patch",
                        __config__=ConfigDict(extra="forbid", strict=True),
                        __doc__=f"A partial {model.__name__}: any of its fields.", **fields)


def _kinds(ann: Any) -> set[type]:
    """The container / scalar types an annotation admits (through Annotated, unions)."""
    origin = get_origin(ann)
    if origin is Annotated:
        return _kinds(get_args(ann)[0])
    if origin is Literal:
        return {type(a) for a in get_args(ann)}
    if origin in (tuple, list):
        return {origin}
    if origin is not None:  # a union
        return set().union(*(_kinds(a) for a in get_args(ann)))
    return {ann} if isinstance(ann, type) else set()


def _from_json(ann: Any):
    """What strict validation would refuse but JSON cannot say otherwise: an array where a
    tuple is expected, an integral float where an integer is (never a bool)."""
    kinds = _kinds(ann)
    to_tuple = tuple in kinds and list not in kinds
    to_int = int in kinds and float not in kinds

    def convert(v: Any) -> Any:
        if to_tuple and isinstance(v, list):
            return tuple(v)
        if to_int and isinstance(v, float) and v.is_integer():
            return int(v)
        return v

    return convert


_JSON_BOUNDS = {"ge": "minimum", "gt": "exclusiveMinimum", "le": "maximum", "lt": "exclusiveMaximum"}


def _bounds_schema(field) -> dict:
    """A field's own bounds (``Field(ge=...)``) as JSON-schema keywords."""
    out = {}
    for m in field.metadata:
        for key, word in _JSON_BOUNDS.items():
            val = getattr(m, key, None)
            if val is not None:
                out[word] = val
    return out
