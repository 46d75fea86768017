"""What acts on the tissue from outside: constant loads and the users' drags.

Loads: a constant force (3,) per physics particle (at most ``MAX_LOADS``). Drags: one
:class:`tissue.physics.drag.Grab` per drag id (every client's drag is its own force, all
summed), each holding a material point that moves with the beating rest lattice. The drag's
stiffness, force limit and radius are the scene's ``[interaction]`` numbers, or with
``interaction.auto`` derived at the grab point from the tissue as the scene started
(:func:`tissue.physics.drag.auto_drag_setting`; a tissue made softer later moves further); :meth:`Interaction.retune` applies a changed
``[interaction]`` table to the drags held, their forces and their ``setting`` alike.

Units: data units (mm for the sample), force units of the model; arrays (3,) / (N, 3) float64.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from tissue.errors import ParameterError
from tissue.names import MAX_LOADS
from tissue.physics.drag import DragSetting, Grab, auto_drag_setting, lifted_target
from tissue.physics.measures import drag_reading
from tissue.physics.state import Control, DragForce
from tissue.records import DragInfo

__all__ = ["Interaction"]


class Interaction:
    """The loads and drags of one simulation. ``spec``: the scene's ``[interaction]`` table;
    ``loads``: the scene's ``[[loads]]`` (LoadSpec rows); ``reference``: a callable returning
    the Model a drag derived from the model (``interaction.auto``) is derived from (None: the
    live model)."""

    def __init__(self, spec, loads=(), reference=None) -> None:
        self.spec = spec
        self.reference = reference
        self._loads: dict[int, np.ndarray] = {}
        self._drags: dict[str, Grab] = {}
        self.reset(loads)

    def reset(self, loads=()) -> None:
        """Back to the scene's loads, no drag."""
        self._loads = {load.particle: np.array(load.force, float) for load in loads}
        self._drags.clear()

    # ------------------------------------------------------------------ loads
    def set_load(self, particle: int, force, n: int) -> None:
        """Constant external force (3,) on particle ``particle`` of ``n`` (replaces its load;
        a zero force removes it)."""
        if not 0 <= particle < n:
            raise ParameterError(f"particle {particle} out of range 0..{n - 1}")
        f = np.asarray(force, dtype=np.float64).reshape(3)
        if not np.isfinite(f).all():
            raise ParameterError(f"force {list(force)}: expected finite numbers")
        if np.any(f != 0.0):
            if particle not in self._loads and len(self._loads) >= MAX_LOADS:
                raise ParameterError(f"particle {particle}: already {MAX_LOADS} loads (the "
                                     "limit); clear some first")
            self._loads[int(particle)] = f
        else:
            self._loads.pop(int(particle), None)

    def clear_loads(self) -> None:
        self._loads.clear()

    def loads(self) -> list[dict]:
        return [{"particle": i, "force": f.tolist()} for i, f in sorted(self._loads.items())]

    @property
    def active(self) -> bool:
        """True while a load or a drag acts."""
        return bool(self._loads or self._drags)

    @property
    def has_loads(self) -> bool:
        return bool(self._loads)

    def control(self, n: int) -> Control:
        """The loads summed per particle (N, 3) and every drag's force, for the integrator."""
        forces = None
        if self._loads:
            forces = np.zeros((n, 3))
            for i, f in self._loads.items():
                forces[i] += f
        return Control(forces=forces, drags=tuple(g.force for g in self._drags.values()))

    # ------------------------------------------------------------------ drags
    def setting(self, model, state, hit: np.ndarray) -> DragSetting:
        """The drag setting a grab at ``hit`` (3,) gets now: with ``interaction.auto``,
        derived at ``hit`` from the reference model (the tissue as the scene started), so
        the same mouse pull is the same spring on a tissue made softer since: it moves
        further, with less force."""
        it = self.spec
        if it.auto:
            ref = model if self.reference is None else self.reference()
            if ref.n != model.n:
                ref = model
            return auto_drag_setting(ref, state, hit, it.drag_damping)
        return DragSetting(it.drag_stiffness, it.max_force, it.radius, it.drag_damping)

    def begin_drag(self, drag_id: str, model, state, hit_point) -> None:
        """Grab the tissue at the world point ``hit_point`` (3,) for drag ``drag_id``."""
        hit = np.asarray(hit_point, dtype=np.float64).reshape(3)
        if not np.isfinite(hit).all():
            raise ParameterError(f"drag point {hit.tolist()}: expected finite coordinates")
        st = self.setting(model, state, hit)
        force = DragForce.grab(
            state.x, hit, radius=st.radius, target=hit, stiffness=st.stiffness,
            damping=st.damping, max_force=st.max_force, free=model.free)
        self._drags[drag_id] = Grab(force, hit, st)

    def move_drag(self, drag_id: str, target, eye=None) -> None:
        """Pull drag ``drag_id`` towards the world point ``target`` (3,), lifted towards the
        eye (3,) by ``interaction.lift`` (:func:`tissue.physics.drag.lifted_target`)."""
        grab = self._drags.get(drag_id)
        tgt = np.asarray(target, dtype=np.float64).reshape(3)
        if grab is None or not np.isfinite(tgt).all():
            return
        if eye is not None and np.isfinite(np.asarray(eye, dtype=np.float64)).all():
            tgt = lifted_target(grab.hit, tgt, eye, self.spec.lift)
        grab.pull_to(tgt)

    def end_drag(self, drag_id: str) -> None:
        self._drags.pop(drag_id, None)

    def end_all_drags(self) -> None:
        self._drags.clear()

    def drag_ids(self) -> list[str]:
        return list(self._drags)

    def grab(self, drag_id: str) -> Grab | None:
        """The held drag ``drag_id`` (None when not held)."""
        return self._drags.get(drag_id)

    def carry_by(self, delta: np.ndarray) -> None:
        """The rest lattice moved by delta (N, 3): the grabbed material points beat with it."""
        for grab in self._drags.values():
            grab.carry_by(delta)

    def retune(self, spec) -> None:
        """A new ``[interaction]`` table: the drags held take its numbers. A drag derived from
        the model keeps its derived stiffness, force limit and radius and takes the new
        damping; a drag with the scene's numbers takes them all. Each drag's force and its
        ``setting`` (what a frame reports) change together."""
        self.spec = spec
        for g in self._drags.values():
            d = g.force
            if g.setting.source == "model":
                g.setting = dataclasses.replace(g.setting, damping=float(spec.drag_damping))
            else:
                g.setting = DragSetting(spec.drag_stiffness, spec.max_force, g.setting.radius,
                                        spec.drag_damping)
            d.stiffness, d.damping, d.max_force = (g.setting.stiffness, g.setting.damping,
                                                   g.setting.max_force)

    def drag_infos(self, state) -> dict[str, DragInfo]:
        """Each drag as a frame shows it (anchor, target, total force, rest, setting)."""
        out = {}
        for key, g in self._drags.items():
            force, anchor = drag_reading(state.x, state.v, g.force)
            out[key] = DragInfo(anchor, np.array(g.force.target, float), force, g.rest.copy(),
                                g.setting)
        return out
