"""One scene end to end: data frames -> rest lattice -> physics -> display surface.

Per display frame (docs/design.md, "One frame, end to end"):

1. Playback time ``t`` advances by ``dt_wall * speed``; the data frame is
   ``D(t)``, linearly interpolated between the two recorded frames around
   ``t * fps`` (the sequence loops).
2. Rest lattice ``X0 = W_phys @ D`` (the identity when the physics lattice is
   the data lattice).
3. The physics runs in the moving frame of the rest lattice: when ``X0``
   moves by ``dX0`` the particles are carried with it (``x += dX0``), so the
   springs and virtual springs only see the tissue's deviation from the
   beating rest shape (the carrier motion's inertial forces are neglected: the
   heart's motion is prescribed, SPEC 1.4). Then ``substeps`` integrator steps
   of ``dt`` with the constant loads and the drag forces.
4. Display vertices ``V = W_disp @ X (+ base offsets)``.

A frame with nothing to simulate (no loads, no drag, particles at rest within
``rest_tol``) skips step 3 and shows ``X = X0``. A step that produces a
non-finite or runaway state restores the last good state and reports a
message; no non-finite vertex ever leaves this module.

Arrays: positions (N, 3) float64, N = P * Q, row-major ``i * Q + j``;
vertices (R * R, 3) float64. Units: data units (mm for the sample), seconds.
"""

from __future__ import annotations

import copy
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from tissue.errors import DataError, ParameterError, SceneError, TissueError
from tissue.geometry.base_surface import BaseSurface, generated_prior
from tissue.geometry.operators import surface_operator
from tissue.geometry.surface import DisplaySurface
from tissue.names import MAX_SUBSTEPS
from tissue.physics import forces as F
from tissue.physics.integrators import make_integrator
from tissue.physics.model import Model, build_model
from tissue.physics.params import physics_model_params
from tissue.physics.stability import SimulationDiverged
from tissue.physics.state import Control, DragForce
from tissue.records import DragInfo, FrameInfo, StepSetting
from tissue.scene import Scene, scene_from_dict

# A state whose deviation from rest exceeds this many lattice diagonals has blown up.
RUNAWAY_FACTOR = 50.0


def load_scene_frames(scene: Scene) -> np.ndarray:
    """The scene's frame sequence, (F, m, n, 3) float64."""
    from tissue.data.loaders import load_frames
    from tissue.data.sample import sample_sequence

    if scene.data.source == "sample":
        m, n = scene.data.lattice
        return sample_sequence(scene.data.frames, m, n)
    path = scene.resolve(scene.data.source)
    return load_frames(path)


def load_base_surface(scene: Scene) -> BaseSurface | None:
    """The scene's base surface (SPEC 1.5), or None when it has none."""
    spec = scene.geometry.base_surface
    src = spec.source
    if src == "generated":
        return generated_prior()
    if src in ("", "none"):
        return None
    path = scene.resolve(src)
    if path.suffix.lower() in (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff"):
        return BaseSurface.from_height_image(path, scale=spec.scale)
    return BaseSurface.from_points_file(path)


def _deep_merge(base: dict, patch: dict) -> dict:
    out = dict(base)
    for key, val in patch.items():
        if isinstance(val, dict) and isinstance(out.get(key), dict):
            out[key] = _deep_merge(out[key], val)
        else:
            out[key] = val
    return out


class Simulation:
    """A scene's whole pipeline. Not thread-safe: one thread drives it
    (the app's simulation thread, or a batch script)."""

    def __init__(self, scene: Scene, frames: np.ndarray | None = None) -> None:
        self.scene = scene
        self.frames = load_scene_frames(scene) if frames is None else frames
        _f, m, n, _ = self.frames.shape
        self.data_shape = (m, n)
        shape = (m, n) if scene.physics.lattice == "data" else scene.physics.lattice
        self.shape = (int(shape[0]), int(shape[1]))
        self._check_scene_indices()
        self._phys_op = (
            None if self.shape == self.data_shape
            else surface_operator(m, n, self.shape[0], self.shape[1], scene.geometry.method)
        )
        self._base = load_base_surface(scene)
        self.topology = 0
        self.params_version = 0
        self._build_display()
        self.time = 0.0
        self._loads: dict[int, np.ndarray] = {load.particle: np.array(load.force, float)
                                              for load in scene.loads}
        self._drags: dict[str, DragForce] = {}
        self.message = ""
        self.frame = 0
        self._data_frame = self._frame_data(scene.playback.frame / scene.data.fps)
        self.time = scene.playback.frame / scene.data.fps
        rest = self._rest_lattice(self._data_frame)
        self._build_physics(rest, keep_state=False)
        self._remember_good()
        self._active = False

    # ------------------------------------------------------------------ building
    def _check_scene_indices(self) -> None:
        n = self.shape[0] * self.shape[1]
        for load in self.scene.loads:
            if load.particle >= n:
                raise SceneError(f"{self.scene.name}: loads particle {load.particle} out of range "
                                 f"0..{n - 1} for the {self.shape[0]} x {self.shape[1]} lattice")

    def _build_display(self) -> None:
        g = self.scene.geometry
        self.display = DisplaySurface(self.shape[0], self.shape[1], g.resolution, self._base,
                                      method=g.method)
        self.display.base_enabled = bool(g.base_surface.enabled and self._base is not None)
        self.topology += 1

    def _build_physics(self, rest_lattice: np.ndarray, keep_state: bool) -> None:
        ph = self.scene.physics
        old = getattr(self, "state", None)
        self.model: Model = build_model(rest_lattice, physics_model_params(self.scene.physics))
        self.step_choice = None
        self._choice_pending = None
        self.step_setting = StepSetting(ph.integrator, ph.dt, ph.substeps, "manual",
                                        "physics.accuracy = manual: dt and substeps as set")
        if ph.accuracy != "manual" or ph.tolerance is not None:
            self._start_step_choice()
        self.integrator = make_integrator(self.step_setting.integrator, self.model)
        if keep_state and old is not None and old.n == self.model.n:
            self.state = old
        else:
            self.state = self.model.initial_state()
        self._scratch = self.state.copy()
        size = np.ptp(self.model.rest, axis=0)
        self._length_scale = float(np.linalg.norm(size)) or 1.0

    # ------------------------------------------------------------------ automatic step
    def _start_step_choice(self) -> None:
        """Issue 5: pick integrator / dt / substeps for the scene's accuracy.

        The pilot runs that measure the error take 0.3-5 s, so they run on a
        worker thread on their own copy of the model; until the answer comes, a
        provisional setting that is stable by the stability estimate is used
        (symplectic Euler at half the damped critical step). The answer is
        applied between frames (:meth:`_apply_step_choice`)."""
        from concurrent.futures import Future

        from tissue.physics.autostep import damped_critical_dt

        ph = self.scene.physics
        frame_dt = 1.0 / self.scene.playback.fps
        dtc = damped_critical_dt(self.model)[0]
        sub = 1 if not np.isfinite(dtc) else int(np.ceil(frame_dt / (0.5 * dtc)))
        sub = min(max(sub, 1), MAX_SUBSTEPS)
        self.step_setting = StepSetting(
            "symplectic", min(frame_dt / sub, 1.0), sub, "provisional",
            "symplectic Euler at half the damped critical step while the choice measures")
        accuracy = ph.tolerance if ph.tolerance is not None else ph.accuracy
        it = self.scene.interaction
        rest = self.model.lattice(self.model.rest).copy()
        params = physics_model_params(self.scene.physics)
        future: Future = Future()

        def work() -> None:
            from tissue.physics.autostep import choose_step

            try:
                future.set_result(choose_step(
                    build_model(rest, params), accuracy, frame_dt,
                    interaction=(it.drag_stiffness, it.drag_damping, it.max_force)))
            except BaseException as exc:  # noqa: BLE001 - reported by _apply_step_choice
                future.set_exception(exc)

        self._choice_pending = future
        threading.Thread(target=work, name="step-choice", daemon=True).start()

    def _apply_step_choice(self) -> None:
        """Apply a finished automatic step choice (simulation thread, between frames)."""
        future = self._choice_pending
        if future is None or not future.done():
            return
        self._choice_pending = None
        try:
            choice = future.result()
        except Exception as exc:  # noqa: BLE001 - the safe provisional setting stays
            self.message = f"automatic step choice failed, keeping the safe setting: {exc}"
            return
        self.step_choice = choice
        # the simulation's own setting: the user's physics.* stay as they set them
        self.step_setting = StepSetting(choice.integrator, choice.dt, choice.substeps, "chosen",
                                        choice.reason)
        self.integrator = make_integrator(choice.integrator, self.model)
        self.params_version += 1

    def wait_for_step_choice(self, timeout: float = 60.0) -> None:
        """Block until a pending automatic step choice is applied (batch runs, tests)."""
        if self._choice_pending is not None:
            self._choice_pending.result(timeout)
            self._apply_step_choice()

    def _rest_lattice(self, data: np.ndarray) -> np.ndarray:
        if self._phys_op is None:
            return data
        return self._phys_op.apply(data).reshape(self.shape[0], self.shape[1], 3)

    def _frame_data(self, t: float) -> np.ndarray:
        """Data lattice at playback time t (s): linear between recorded frames, looping."""
        nf = len(self.frames)
        pos = (t * self.scene.data.fps) % nf
        k = int(np.floor(pos))
        a = pos - k
        self.frame = k
        if nf == 1 or a == 0.0:
            return self.frames[k]
        return (1.0 - a) * self.frames[k] + a * self.frames[(k + 1) % nf]

    # ------------------------------------------------------------------ controls
    def _control(self) -> Control:
        forces = None
        if self._loads:
            forces = np.zeros((self.model.n, 3))
            for i, f in self._loads.items():
                forces[i] += f
        # Every client's drag is its own force, all summed (issue 4).
        return Control(forces=forces, drags=tuple(self._drags.values()))

    def set_load(self, particle: int, force) -> None:
        """Constant external force (3,) on physics particle ``particle`` (replaces its load)."""
        if not 0 <= particle < self.model.n:
            raise ParameterError(f"particle {particle} out of range 0..{self.model.n - 1}")
        f = np.asarray(force, dtype=np.float64).reshape(3)
        if not np.isfinite(f).all():
            raise ParameterError(f"force {list(force)}: expected finite numbers")
        if np.any(f != 0.0):
            self._loads[int(particle)] = f
        else:
            self._loads.pop(int(particle), None)

    def clear_loads(self) -> None:
        self._loads.clear()

    def loads(self) -> list[dict]:
        return [{"particle": i, "force": f.tolist()} for i, f in sorted(self._loads.items())]

    def begin_drag(self, drag_id: str, hit_point, target=None) -> None:
        """Grab the particles nearest the world point ``hit_point`` (3,) for drag ``drag_id``."""
        it = self.scene.interaction
        hit = np.asarray(hit_point, dtype=np.float64).reshape(3)
        if not np.isfinite(hit).all():
            raise ParameterError(f"drag point {hit.tolist()}: expected finite coordinates")
        self._drags[drag_id] = DragForce.grab(
            self.state.x, hit, radius=it.radius, target=hit if target is None else target,
            stiffness=it.drag_stiffness, damping=it.drag_damping, max_force=it.max_force,
            free=self.model.free)

    def move_drag(self, drag_id: str, target) -> None:
        drag = self._drags.get(drag_id)
        tgt = np.asarray(target, dtype=np.float64).reshape(3)
        if drag is not None and np.isfinite(tgt).all():
            drag.target = tgt

    def end_drag(self, drag_id: str) -> None:
        self._drags.pop(drag_id, None)

    def end_all_drags(self) -> None:
        self._drags.clear()

    def drag_ids(self) -> list[str]:
        return list(self._drags)

    # ------------------------------------------------------------------ playback
    @property
    def playing(self) -> bool:
        return self.scene.playback.playing

    @property
    def speed(self) -> float:
        return self.scene.playback.speed

    def data_points(self) -> np.ndarray:
        """The current (interpolated) data frame's measured points, (m*n, 3) float64."""
        return self._data_frame.reshape(-1, 3).copy()

    def set_playback(self, playing: bool | None = None, frame: int | None = None,
                     speed: float | None = None) -> None:
        """Play / pause, jump to a data frame, set the speed (x real time, 0..10)."""
        if playing is not None:
            self.scene.playback.playing = bool(playing)
        if speed is not None:
            if not (np.isfinite(speed) and 0.0 <= speed <= 10.0):
                raise ParameterError(f"speed {speed!r}: expected 0..10")
            self.scene.playback.speed = float(speed)
        if frame is not None:
            nf = len(self.frames)
            if not 0 <= frame < nf:
                raise ParameterError(f"frame {frame}: expected 0..{nf - 1} ({nf} frames)")
            self._move_rest(frame / self.scene.data.fps)
        self.params_version += 1

    def playback(self) -> dict:
        return {"playing": self.playing, "frame": self.frame, "frames": len(self.frames),
                "speed": self.speed}

    def _move_rest(self, t: float) -> None:
        """Move the rest lattice to playback time t, carrying the particles with it."""
        self.time = t % (len(self.frames) / self.scene.data.fps)  # the sequence loops
        self._data_frame = self._frame_data(t)
        old = self.model.rest
        rest = self._rest_lattice(self._data_frame)
        delta = rest.reshape(-1, 3) - old
        self.model.set_rest(rest)
        self.state.x += delta

    # ------------------------------------------------------------------ stepping
    def _needs_physics(self) -> bool:
        if not self.scene.physics.enabled:
            return False
        if self._loads or self._drags:
            return True
        dev = np.abs(self.state.x - self.model.rest).max(initial=0.0)
        vel = np.abs(self.state.v).max(initial=0.0)
        tol = 1e-6 * self._length_scale
        if dev < tol and vel < tol:
            self.state.x[:] = self.model.rest
            self.state.v[:] = 0.0
            return False
        return True

    def _substeps(self, count: int) -> bool:
        """``count`` integrator steps; False (last good state restored) when one diverged."""
        dt = self.step_setting.dt
        control = self._control()
        state, scratch = self.state, self._scratch
        try:
            for _ in range(count):
                self.integrator.step(state, scratch, control, dt)
                state, scratch = scratch, state
        except SimulationDiverged as exc:
            # The integrator raised mid-loop: ``self.state`` may be the half-written buffer.
            self.restore_last_good(f"{exc} (restored the last good state)")
            return False
        self.state, self._scratch = state, scratch
        return True

    def _check_good(self) -> bool:
        x = self.state.x
        ok = self.state.is_finite()
        if ok:
            dev = np.abs(x - self.model.rest).max(initial=0.0)
            ok = dev < RUNAWAY_FACTOR * self._length_scale
        if ok:
            self._remember_good()
            return True
        self.restore_last_good(
            f"the step diverged (dt = {self.step_setting.dt:g} s with "
            f"{self.step_setting.integrator}): restored the last good state; lower dt, raise "
            "substeps or damping, or choose the implicit integrator")
        return False

    def _remember_good(self) -> None:
        """Keep the current state as the last good one, as a deviation from its rest lattice."""
        self._good = self.state.copy()
        self._good.x -= self.model.rest

    def restore_last_good(self, message: str) -> None:
        """Put back the last finite, bounded state (velocities zeroed) and keep a message.

        The deviation from rest is restored on the current rest lattice (playback
        may have moved it since)."""
        if self._good.n != self.model.n:
            self._good = self.model.initial_state()
            self._good.x -= self.model.rest
        self.state.copy_from(self._good)
        self.state.x += self.model.rest
        self.state.v[:] = 0.0
        self.message = message

    def advance(self, wall_dt: float) -> FrameInfo:
        """One display frame of ``wall_dt`` seconds (playback, then physics)."""
        t0 = time.perf_counter()
        self._apply_step_choice()
        if self.playing and self.speed > 0:
            self._move_rest(self.time + wall_dt * self.speed)
        self._active = self._needs_physics()
        if self._active:
            if self._substeps(self.step_setting.substeps):
                self._check_good()
        else:
            self._remember_good()
        return self.frame_info((time.perf_counter() - t0) * 1e3)

    def step(self, steps: int) -> dict:
        """Run ``steps`` physics steps now, without advancing playback (e.g. while paused)."""
        if steps < 0:
            raise ParameterError(f"steps {steps}: expected >= 0")
        done = 0
        chunk = max(1, self.step_setting.substeps)
        while done < steps:
            n = min(chunk, steps - done)
            if not self._substeps(n):
                break
            done += n
            if not self._check_good():
                break
        return {"steps": done, "time": self.state.t, "residual": self.residual()}

    def reset(self) -> None:
        """Back to the scene's start: frame, particles at rest, loads as in the scene, no drag."""
        self._loads = {load.particle: np.array(load.force, float) for load in self.scene.loads}
        self._drags.clear()
        self._move_rest(self.scene.playback.frame / self.scene.data.fps)
        self.state = self.model.initial_state()
        self._scratch = self.state.copy()
        self._remember_good()
        self.message = ""
        self.params_version += 1

    # ------------------------------------------------------------------ reading
    def residual(self) -> float:
        """Equilibrium residual max |F| over the free particles (force units), with the
        integrator's backend (the compiled force sum in the interactive loop)."""
        control = self._control()
        forces = self.integrator.forces(self.state, control)
        return float(F.residual(self.model, self.state, control, forces=forces))

    def vertices(self) -> np.ndarray:
        """Display vertices (R*R, 3) float64 of the current particle positions."""
        v = self.display.evaluate(self.model.lattice(self.state.x))
        if not np.isfinite(v).all():  # cannot happen with a good state; never let it out
            raise TissueError("non-finite display vertices")
        return v

    def frame_info(self, frame_ms: float = 0.0) -> FrameInfo:
        drags = {}
        for key, d in self._drags.items():
            p = np.average(self.state.x[d.indices], axis=0, weights=d.weights)
            out = F.drag_forces(self.state.x, self.state.v, d.indices, d.weights, d.offsets,
                                np.asarray(d.target, float), d.stiffness, d.damping, d.max_force,
                                np.zeros_like(self.state.x))
            f = out[d.indices].sum(axis=0)
            drags[key] = DragInfo(p, np.asarray(d.target, float).copy(), np.asarray(f, float))
        return FrameInfo(
            seq=0, time=self.time, frame=self.frame, vertices=self.vertices(),
            positions=self.state.x.copy(), rest_positions=self.model.rest.copy(),
            residual=self.residual() if self._active or self._loads else 0.0,
            kinetic_energy=float(F.kinetic_energy(self.model, self.state)),
            physics_active=self._active, frame_ms=frame_ms, topology=self.topology,
            params_version=self.params_version, message=self.message, drags=drags)

    def describe(self) -> dict:
        return {"name": self.scene.name, "title": self.scene.title, "particles": self.model.n,
                "lattice": list(self.shape), "frames": len(self.frames),
                "step_choice": None if self.step_choice is None else self.step_choice.to_dict()}

    # ------------------------------------------------------------------ parameters
    def params(self) -> dict:
        """The adjustable tables of the scene (``geometry``, ``physics``, ``interaction``,
        ``playback``), with the live playback values, and ``step``: the step the loop
        uses (:class:`StepSetting`, read-only)."""
        d = self.scene.model_dump(mode="json", include={"geometry", "physics", "interaction",
                                                        "playback"})
        d["playback"]["frame"] = self.frame
        d["step"] = self.step_setting.to_dict()
        return d

    def update_params(self, patch: dict) -> dict:
        """Apply a partial parameter dict (same layout as :meth:`params`).

        Validated by the scene schema first: a bad value raises SceneError and
        changes nothing. Returns the new parameters."""
        if "step" in patch:
            raise SceneError("params: step is read-only (the step the simulation uses); set "
                             "physics.integrator / dt / substeps, or physics.accuracy")
        unknown = set(patch) - {"geometry", "physics", "interaction", "playback"}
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
        current = self.scene.model_dump(mode="python")
        merged = _deep_merge(current, patch)
        new = scene_from_dict(merged, source="params", path=self.scene.path)
        old = self.scene
        if new.physics.lattice != old.physics.lattice:
            raise SceneError("params: physics.lattice cannot change while running; load a scene")
        if frame is not None:
            self.set_playback(frame=int(frame))  # validates the index against the frames
        if new == old:
            return self.params()
        self.scene = new
        try:
            self._apply_changes(old, new)
        except TissueError:
            self.scene = old
            self._apply_changes(new, old)
            raise
        self.params_version += 1
        return self.params()

    def _apply_changes(self, old: Scene, new: Scene) -> None:
        if new.geometry.resolution != old.geometry.resolution or (
                new.geometry.method != old.geometry.method):
            self._build_display()
        if new.geometry.base_surface != old.geometry.base_surface:
            bs = new.geometry.base_surface
            if (bs.source, bs.scale) != (old.geometry.base_surface.source,
                                         old.geometry.base_surface.scale):
                self._base = load_base_surface(new)
                self._build_display()
            self.display.base_enabled = bool(bs.enabled and self._base is not None)
        if new.physics != old.physics:
            self._build_physics(self.model.lattice(self.model.rest).copy(), keep_state=True)
            self._remember_good()
        if new.interaction != old.interaction:
            it = new.interaction
            for d in self._drags.values():
                d.stiffness, d.damping, d.max_force = (it.drag_stiffness, it.drag_damping,
                                                       it.max_force)

    # ------------------------------------------------------------------ export
    def export(self, path: str | Path) -> list[Path]:
        """Write the current display surface (textured where the format allows).

        Returns the files written (OBJ writes .obj, .mtl and .png)."""
        from tissue.export import export_mesh

        return export_mesh(self.vertices(), self.display.faces, self.display.uv, None, path)

    def export_bytes(self, fmt: str) -> bytes:
        """The current surface as one file's bytes: glb, obj (UVs, no texture), ply, stl."""
        if fmt not in ("glb", "obj", "ply", "stl"):
            raise ParameterError(f"format {fmt!r}: expected glb, obj, ply or stl")
        with tempfile.TemporaryDirectory() as tmp:
            main = Path(tmp) / f"tissue.{fmt}"
            self.export(main)
            return main.read_bytes()


def build_simulation(spec: str | Scene) -> Simulation:
    """A Simulation from a scene name / path / data file, or a Scene."""
    from tissue.scene import resolve_scene

    scene = resolve_scene(spec) if isinstance(spec, str) else spec
    try:
        return Simulation(scene)
    except DataError:
        raise
    except (ValueError, OSError) as exc:  # e.g. a data file that is not what it claims
        raise SceneError(f"{scene.path or scene.name}: {exc}") from None


__all__ = ["DragInfo", "FrameInfo", "Simulation", "StepSetting", "build_simulation"]
