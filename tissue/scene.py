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

import tomllib
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from tissue.errors import SceneError

DATA_SUFFIXES = (".csv", ".npy", ".json")
FAMILY_NAMES = ("structural", "shear", "bending", "reinforcing")
LAW_NAMES = ("linear", "dynamic", "exponential")
INTEGRATOR_NAMES = ("explicit", "symplectic", "verlet", "implicit")
ACCURACY_NAMES = ("fast", "balanced", "accurate", "manual")

# Limits that keep memory and per-frame work bounded (REST input passes through here too).
MAX_DISPLAY_RESOLUTION = 256
MAX_PHYSICS_LATTICE = 256
MAX_SUBSTEPS = 1000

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


class FamilySpec(_Strict):
    """One spring family (SPEC 2): f = law(dl) + c * (relative velocity along the spring)."""

    enabled: bool = True
    k: NonNeg = Field(1.0, description="small-strain stiffness k0, force per length")
    c: NonNeg = Field(0.1, description="damping, force per velocity")
    law: Literal["linear", "dynamic", "exponential"] = "linear"
    h: NonNeg = Field(0.0, description="nonlinearity: dynamic law f = (k + h|dl|) dl")


class VirtualSpec(_Strict):
    """SPEC 2.2 virtual body springs: f = h1 l^2 + h2 l + h3 (ramped below eps) + c v."""

    enabled: bool = True
    creep: tuple[NonNeg, NonNeg, NonNeg] = (0.0, 1.0, 0.0)
    relax: tuple[NonNeg, NonNeg, NonNeg] = (0.0, 1.0, 0.0)
    c: NonNeg = 0.1
    eps: Positive = 1e-3


class PhysicsSpec(_Strict):
    enabled: bool = True
    lattice: tuple[
        Annotated[int, Field(ge=2, le=MAX_PHYSICS_LATTICE)],
        Annotated[int, Field(ge=2, le=MAX_PHYSICS_LATTICE)],
    ] | Literal["data"] = "data"
    mass: Positive = Field(1.0, description="mass per particle")
    fixed: Literal["corners", "border", "none"] | list[Annotated[int, Field(ge=0)]] = "corners"
    global_damping: NonNeg = Field(2.0, description="mass-proportional damping rate, 1/s")
    integrator: Literal["explicit", "symplectic", "verlet", "implicit"] = "symplectic"
    dt: Annotated[float, Field(gt=0.0, le=1.0, allow_inf_nan=False)] = 1e-3
    substeps: Annotated[int, Field(ge=1, le=MAX_SUBSTEPS)] = 16
    accuracy: Literal["fast", "balanced", "accurate", "manual"] = Field(
        "manual", description="fast / balanced / accurate (relative position error 1e-2 / 1e-3 / "
        "1e-4): the simulation picks integrator, dt and substeps; manual uses them as given")
    tolerance: Annotated[float, Field(gt=0.0, lt=1.0, allow_inf_nan=False)] | None = Field(
        None, description="a relative position-error tolerance; overrides accuracy when set")
    structural: FamilySpec = FamilySpec()
    shear: FamilySpec = FamilySpec()
    bending: FamilySpec = FamilySpec()
    reinforcing: FamilySpec = FamilySpec()
    virtual: VirtualSpec = VirtualSpec()


class LoadSpec(_Strict):
    """A constant external force on one physics particle (row-major index)."""

    particle: Annotated[int, Field(ge=0)]
    force: Vec3


class InteractionSpec(_Strict):
    """Point-and-drag: a spring pulling the picked particles towards the pointer."""

    drag_stiffness: NonNeg = 50.0
    drag_damping: NonNeg = 1.0
    max_force: Positive = 200.0
    radius: NonNeg = Field(0.0, description="falloff radius (data units); 0 = nearest particle only")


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
    loads: list[LoadSpec] = []
    interaction: InteractionSpec = InteractionSpec()
    playback: PlaybackSpec = PlaybackSpec()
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
def _format_validation_error(err: ValidationError, source: str) -> str:
    lines = []
    for e in err.errors():
        loc = ".".join(str(x) for x in e.get("loc", ())) or "(top level)"
        msg = e.get("msg", "invalid")
        if "input" in e and e.get("type") not in ("missing",):
            value = e["input"]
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
        raise SceneError(_format_validation_error(err, source)) from None
    return scene


def load_scene_file(path: str | Path) -> Scene:
    """Read and validate a TOML scene file."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise SceneError(f"{p}: scene file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise SceneError(f"{p}: cannot read scene file ({exc})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SceneError(f"{p}: not valid TOML: {exc}") from None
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
        if not p.is_file():
            raise SceneError(f"{p}: data file not found")
        return scene_for_data_file(p)
    if p.suffix.lower() == ".toml" or p.exists():
        return load_scene_file(p)
    raise SceneError(
        f"unknown scene {spec!r}: expected a built-in scene ({', '.join(builtin_scene_names())}), "
        f"a .toml scene file, or a data file ({', '.join(DATA_SUFFIXES)})"
    )
