"""A parameter change as a typed diff: validated, classified, then applied where it belongs.

``Simulation.update_params(patch)`` (the GUI's controls and ``PATCH /api/params``) goes:

1. **Validate** (:func:`plan_change`): the patch is merged into the current scene's tables and
   the whole scene validated by the schema (:func:`tissue.scene.scene_from_dict`), so a bad
   value raises SceneError naming the field and the value, and nothing changes.
2. **Diff and classify**: the changed leaf fields (``physics.structural.k``, ...) are compared
   old against new, and each is one :data:`KINDS` kind:

   - ``coefficient``: spring k / c / h of a family whose spring set stays the same, mass,
     global damping, the virtual springs: written IN PLACE into the live model
     (:meth:`tissue.physics.model.Model.set_family_values` and friends), the stepper told once
     (:meth:`tissue.stepping.stepper.Stepper.model_changed`: the kernel keeps its compiled
     code and its thread choice; the step choice reruns only when the damped critical step
     moved by more than :data:`tissue.stepping.stepper.PILOT_RERUN_MARGIN`, 10 %).
   - ``topology``: a family switched on / off or its law changed, a family's k to or from 0
     (its springs appear or vanish), the fixed particles: a new model and stepper are built
     from the current rest lattice (the state carried over) and swapped in whole.
   - ``step``: integrator, dt, substeps, accuracy, tolerance, precision (and, with an
     automatic step, playback fps): a new step setting; a new integrator only for another
     scheme or precision.
   - ``display``: resolution, surface method; ``base``: the base surface's file or scale (the
     file reloaded); ``interaction``: the drag settings (the drags held retuned);
     ``live``: values read as they are (physics on, base surface on, playing, speed, fps).

3. **Build, then swap** (:func:`apply_change`): everything that can fail (a file, a model, a
   work-budget refusal, an integrator) is built first into new objects; only when all of it
   succeeded are they swapped in and the in-place values written, so a failure leaves the
   running simulation exactly as it was (no snapshot, no undo).

``physics.lattice`` cannot change while running (load a scene); ``step`` is read-only.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field

from pydantic import BaseModel

from tissue.errors import SceneError
from tissue.names import FAMILY_NAMES
from tissue.physics.model import build_model
from tissue.physics.params import physics_model_params
from tissue.scene import Scene, scene_from_dict
from tissue.spec import PARAMS_TABLES

__all__ = ["KINDS", "Change", "apply_change", "classify", "deep_merge", "diff_tables", "plan_change"]

KINDS = ("coefficient", "topology", "step", "display", "base", "interaction", "live")

_STEP_FIELDS = {"integrator", "dt", "substeps", "accuracy", "tolerance", "precision"}


def deep_merge(base: dict, patch: dict) -> dict:
    """``base`` with ``patch``'s values (tables merged key by key, anything else replaced)."""
    out = dict(base)
    for key, val in patch.items():
        if isinstance(val, dict) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], val)
        else:
            out[key] = val
    return out


def diff_tables(old: BaseModel, new: BaseModel, prefix: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    """The leaf field paths whose values differ between two tables of one schema."""
    out = []
    for name in type(old).model_fields:
        a, b = getattr(old, name), getattr(new, name)
        if isinstance(a, BaseModel) and isinstance(b, BaseModel):
            out += diff_tables(a, b, prefix + (name,))
        elif a != b:
            out.append(prefix + (name,))
    return out


def _family_active(spec) -> bool:
    return bool(spec.enabled and spec.k != 0.0)


def classify(path: tuple[str, ...], old: Scene, new: Scene) -> str:
    """The :data:`KINDS` kind of one changed leaf field (see the module doc)."""
    table, name = path[0], path[1]
    automatic = new.physics.accuracy != "manual" or new.physics.tolerance is not None
    if table == "geometry":
        if name == "base_surface":
            return "live" if path[2] == "enabled" else "base"
        return "display"
    if table == "interaction":
        return "interaction"
    if table == "playback":
        return "step" if name == "fps" and automatic else "live"
    # physics
    if name in FAMILY_NAMES:
        if path[2] == "law" or _family_active(getattr(old.physics, name)) != _family_active(
                getattr(new.physics, name)):
            return "topology"
        return "coefficient"
    if name in ("mass", "global_damping", "virtual"):
        return "coefficient"
    if name in _STEP_FIELDS:
        return "step"
    if name == "enabled":
        return "live"
    return "topology"  # fixed


@dataclass
class Change:
    """A validated change: the new scene, the changed fields by kind, a frame to seek to."""

    scene: Scene
    fields: dict[str, list[tuple[str, ...]]] = field(default_factory=dict)
    frame: int | None = None

    def has(self, kind: str) -> bool:
        return bool(self.fields.get(kind))

    @property
    def empty(self) -> bool:
        return not any(self.fields.values())


def plan_change(sim, patch: dict) -> Change:
    """Validate ``patch`` (same layout as ``Simulation.params``) against the scene schema and
    classify what it changes; raises SceneError (naming the field and value) and changes
    nothing."""
    if not isinstance(patch, dict):
        raise SceneError(f"params: expected a table of tables, got {type(patch).__name__}")
    if "step" in patch:
        raise SceneError("params: step is read-only (the step the simulation uses); set "
                         "physics.integrator / dt / substeps, or physics.accuracy")
    unknown = set(patch) - set(PARAMS_TABLES)
    if unknown:
        raise SceneError(f"params: unknown table(s) {sorted(unknown)}; expected geometry, "
                         "physics, interaction, playback")
    patch = copy.deepcopy(patch)
    pb = patch.get("playback")
    frame = pb.pop("frame", None) if isinstance(pb, dict) else None
    if isinstance(frame, float) and frame.is_integer():
        frame = int(frame)
    if frame is not None and (isinstance(frame, bool) or not isinstance(frame, int)):
        raise SceneError(f"params: playback.frame = {frame!r}: expected an integer frame index")
    old = sim.scene
    merged = deep_merge(old.model_dump(mode="python"), patch)
    new = scene_from_dict(merged, source="params", path=old.path)
    if new.physics.lattice != old.physics.lattice:
        raise SceneError("params: physics.lattice cannot change while running; load a scene")
    if frame is not None and not 0 <= frame < len(sim.frames):
        raise SceneError(f"params: playback.frame = {frame}: expected 0..{len(sim.frames) - 1}")
    change = Change(new, frame=frame)
    for key in PARAMS_TABLES:
        for path in diff_tables(getattr(old, key), getattr(new, key), (key,)):
            if path == ("playback", "frame"):
                continue
            change.fields.setdefault(classify(path, old, new), []).append(path)
    return change


def _family_values(sim, new: Scene) -> list[tuple[str, dict]]:
    """The in-place writes of the families' k / c / h: (family, values) for the built ones."""
    out = []
    for name in FAMILY_NAMES:
        if name not in sim.model.families:
            continue  # not built (off, k = 0, or all its springs between fixed particles)
        a, b = getattr(sim.scene.physics, name), getattr(new.physics, name)
        vals = {key: float(getattr(b, key)) for key in ("k", "c", "h") if getattr(a, key) != getattr(b, key)}
        if vals:
            out.append((name, vals))
    return out


def apply_change(sim, change: Change) -> None:
    """Apply a planned change to ``sim``: build what is new, then swap it in and write the
    in-place values (see the module doc). A failure while building raises with ``sim``
    unchanged."""
    from tissue.stepping.stepper import Stepper

    new = change.scene
    # ---- build: everything that can fail, into new objects
    base = sim.base
    if change.has("base"):
        base = sim.load_base(new)
    display = sim.new_display(new, base) if change.has("display") or change.has("base") else None
    stepper = params = None
    frame_dt = 1.0 / new.playback.fps
    if change.has("topology"):
        sim.check_work(new, "params")
        model = build_model(sim.model.lattice(sim.model.rest).copy(), physics_model_params(new.physics))
        stepper = Stepper(model, sim.shape, new.physics, new.interaction, frame_dt, state=sim.state)
    elif change.has("coefficient"):
        params = physics_model_params(new.physics)
        params.check()
        families = _family_values(sim, new)
    if stepper is None and change.has("step"):
        sim.check_work(new, "params")
    # ---- swap: nothing below raises on valid input
    sim.scene = new
    if display is not None:
        sim.set_display(display, base)
    sim.display.base_enabled = bool(new.geometry.base_surface.enabled and sim.base is not None)
    if stepper is not None:
        sim.set_stepper(stepper)
    else:
        st = sim.stepper
        if params is not None:
            model = st.model
            for name, vals in families:
                model.set_family_values(name, **vals)
            model.set_particle_values(mass=params.mass, global_damping=params.global_damping)
            model.set_virtual(params.virtual)
            model.params = params
            if not st.model_changed(new.physics) and change.has("step"):
                st.set_step(new.physics, frame_dt)
        elif change.has("step"):
            st.set_step(new.physics, frame_dt)
    sim.interaction.retune(new.interaction)
    sim.stepper.set_interaction(new.interaction)
