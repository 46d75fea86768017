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

:class:`Simulation` is the coordinator of four parts, each in its own module:
:class:`tissue.playback.Playback` (``player``: steps 1-2), :class:`tissue.interaction.Interaction`
(loads and drags), :class:`tissue.stepping.stepper.Stepper` (step 3: substeps, watchdog,
last-good recovery, the step choice) and the display surface (step 4); a parameter change
is a typed diff applied by :mod:`tissue.changes`. Its file loading lives in
:mod:`tissue.data.scene_files`.

Arrays: positions (N, 3) float64, N = P * Q, row-major ``i * Q + j``;
vertices (R * R, 3) float64. Units: data units (mm for the sample), seconds.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from tissue.changes import apply_change, plan_change
from tissue.data.scene_files import load_base_surface, load_scene_frames
from tissue.errors import DataError, ParameterError, SceneError, TissueError
from tissue.geometry.surface import DisplaySurface
from tissue.interaction import Interaction
from tissue.physics.measures import frame_measures
from tissue.physics.model import Model, build_model
from tissue.physics.params import physics_model_params
from tissue.playback import Playback
from tissue.records import DragInfo, FrameInfo, StepSetting, display_vertices
from tissue.scene import Scene
from tissue.stepping.budget import check_step_work
from tissue.stepping.stepper import RUNAWAY_FACTOR, STEP_FAILURES, Stepper

__all__ = ["RUNAWAY_FACTOR", "STEP_FAILURES", "DragInfo", "FrameInfo", "Simulation",
           "StepSetting", "build_simulation"]


class Simulation:
    """A scene's whole pipeline. Not thread-safe: one thread drives it
    (the app's simulation thread, or a batch script)."""

    def __init__(self, scene: Scene, frames: np.ndarray | None = None) -> None:
        self.scene = scene
        frames = load_scene_frames(scene) if frames is None else frames
        _f, m, n, _ = frames.shape
        shape = (m, n) if scene.physics.lattice == "data" else scene.physics.lattice
        self.shape = (int(shape[0]), int(shape[1]))
        self._check_scene_indices()
        self.check_work(scene, "scene")
        self.player = Playback(frames, scene.data.fps, self.shape, scene.geometry.method)
        self.base = load_base_surface(scene)
        self.topology = 0
        self.params_version = 0
        self.set_display(self.new_display(scene, self.base), self.base)
        self.interaction = Interaction(scene.interaction, scene.loads,
                                       reference=self._start_tissue)
        rest = self.player.seek(scene.playback.frame / scene.data.fps)
        model = build_model(rest, physics_model_params(scene.physics))
        self._start = (scene.physics, None)  # the start's [physics], its Model (lazy)
        self.stepper = Stepper(model, self.shape, scene.physics, scene.interaction,
                               1.0 / scene.playback.fps)
        self.stepper.start()
        self._active = False

    def _start_tissue(self) -> Model:
        """The tissue as the scene started: a Model of its ``[physics]`` table then, on the
        current rest lattice (the beat moves it; ~1-2 ms to build, at a grab). Coefficient
        changes edit the live model in place and leave this one: what a drag from the model
        is derived from."""
        physics, model = self._start
        rest = self.model.rest
        if model is None or not np.array_equal(model.rest, rest):
            model = build_model(self.model.lattice(rest), physics_model_params(physics))
            self._start = (physics, model)
        return model

    # ------------------------------------------------------------------ parts
    @property
    def frames(self) -> np.ndarray:
        """The data frame sequence, (F, m, n, 3) float64."""
        return self.player.frames

    @property
    def data_shape(self) -> tuple[int, int]:
        return self.player.data_shape

    @property
    def time(self) -> float:
        """Playback time (s, within one period)."""
        return self.player.time

    @property
    def frame(self) -> int:
        """The recorded data frame at or before the playback time."""
        return self.player.frame

    @property
    def model(self) -> Model:
        return self.stepper.model

    @property
    def state(self):
        return self.stepper.state

    @state.setter
    def state(self, value) -> None:
        self.stepper.state = value

    @property
    def integrator(self):
        return self.stepper.integrator

    @integrator.setter
    def integrator(self, value) -> None:
        self.stepper.integrator = value

    @property
    def step_setting(self) -> StepSetting:
        """The step the loop uses (the user's, provisional, or the automatic choice's)."""
        return self.stepper.step_setting

    @step_setting.setter
    def step_setting(self, value: StepSetting) -> None:
        self.stepper.step_setting = value

    @property
    def step_choice(self):
        return self.stepper.step_choice

    @property
    def frame_budget(self):
        return self.stepper.frame_budget

    @frame_budget.setter
    def frame_budget(self, value) -> None:
        self.stepper.frame_budget = value

    @property
    def watchdog_cuts(self) -> int:
        return self.stepper.watchdog_cuts

    @property
    def message(self) -> str:
        """The last problem worth showing (a refused value, a restored state), or ""."""
        return self.stepper.message

    @message.setter
    def message(self, value: str) -> None:
        self.stepper.message = value

    @property
    def physics_active(self) -> bool:
        """Whether the last frame stepped the physics."""
        return self._active

    @property
    def frame_rate(self) -> float:
        """Frames per second the next frame needs (1/s): ``playback.fps`` while the physics
        runs or a drag is held, ``playback.watch_fps`` (at most fps; 0: fps) while the
        tissue only follows the beat: the heartbeat is smooth at 30 Hz, a drag wants 60."""
        pb = self.scene.playback
        if self._active or self.interaction.active or not pb.watch_fps:
            return pb.fps
        return min(pb.watch_fps, pb.fps)

    # ------------------------------------------------------------------ building
    def _check_scene_indices(self) -> None:
        n = self.shape[0] * self.shape[1]
        for load in self.scene.loads:
            if load.particle >= n:
                raise SceneError(f"{self.scene.name}: loads particle {load.particle} out of range "
                                 f"0..{n - 1} for the {self.shape[0]} x {self.shape[1]} lattice")

    def check_work(self, scene: Scene, what: str) -> None:
        """Refuse (SceneError) a manual setting whose ONE step no frame budget can bound
        (:mod:`tissue.stepping.budget`: any substeps count is scheduled by the frame budget)."""
        ph = scene.physics
        if ph.accuracy == "manual" and ph.tolerance is None:
            check_step_work(self.shape, ph.integrator, what)

    def load_base(self, scene: Scene):
        """The base surface ``scene`` names (DataError for a bad file), not yet in use."""
        return load_base_surface(scene)

    def new_display(self, scene: Scene, base) -> DisplaySurface:
        """A display surface for ``scene``'s geometry over ``base``, not yet in use."""
        g = scene.geometry
        display = DisplaySurface(self.shape[0], self.shape[1], g.resolution, base, method=g.method)
        display.base_enabled = bool(g.base_surface.enabled and base is not None)
        return display

    def set_display(self, display: DisplaySurface, base) -> None:
        """Show ``display`` (faces / UVs may change: the topology counter moves)."""
        self.display, self.base = display, base
        self.topology += 1

    def set_stepper(self, stepper: Stepper) -> None:
        """Swap in a stepper built for a new model; the old one's pilot stops."""
        old, self.stepper = self.stepper, stepper
        old.close()
        stepper.inherit_message(old)
        stepper.start()

    def close(self) -> None:
        """Stop background work (the step-choice pilot); the simulation stays readable."""
        self.stepper.close()

    def wait_for_step_choice(self, timeout: float = 60.0) -> None:
        """Block until a pending automatic step choice is applied (batch runs, tests)."""
        if self.stepper.wait_for_step_choice(timeout):
            self.params_version += 1

    # ------------------------------------------------------------------ controls
    def control(self):
        """The loads and drags acting now (a :class:`tissue.physics.state.Control`)."""
        return self.interaction.control(self.model.n)

    def set_load(self, particle: int, force) -> None:
        """Constant external force (3,) on physics particle ``particle`` (replaces its load)."""
        self.interaction.set_load(particle, force, self.model.n)

    def clear_loads(self) -> None:
        self.interaction.clear_loads()

    def loads(self) -> list[dict]:
        return self.interaction.loads()

    def begin_drag(self, drag_id: str, hit_point, target=None, eye=None) -> None:
        """Grab the tissue at the world point ``hit_point`` (3,) for drag ``drag_id``.

        ``target`` (3,): the pointer on the camera-facing plane through the hit point
        (default: the hit point); ``eye`` (3,): the camera position, for the lift towards
        the viewer (:func:`tissue.physics.drag.lifted_target`; None: no lift). With
        ``interaction.auto`` the stiffness, force limit and radius come from the tissue as the
        scene started, at the grab point (:func:`tissue.physics.drag.auto_drag_setting`)."""
        self.interaction.begin_drag(drag_id, self.model, self.state, hit_point)
        if target is not None:
            self.move_drag(drag_id, target, eye)

    def move_drag(self, drag_id: str, target, eye=None) -> None:
        """Pull drag ``drag_id`` towards the world point ``target`` (3,) (see begin_drag)."""
        self.interaction.move_drag(drag_id, target, eye)

    def end_drag(self, drag_id: str) -> None:
        self.interaction.end_drag(drag_id)

    def end_all_drags(self) -> None:
        self.interaction.end_all_drags()

    def drag_ids(self) -> list[str]:
        return self.interaction.drag_ids()

    # ------------------------------------------------------------------ playback
    @property
    def playing(self) -> bool:
        return self.scene.playback.playing

    @property
    def speed(self) -> float:
        return self.scene.playback.speed

    def cycle_points(self, samples: int = 32, stride: int = 4,
                     frames: tuple[int, ...] | None = None) -> np.ndarray:
        """The display surface at rest over the whole playback cycle, (K, 3) float64: every
        ``stride``-th vertex per grid direction (and the last row / column) at ``samples``
        evenly spaced data frames, or at the data frames ``frames``. What a camera must keep
        in view (camera framing)."""
        R = self.display.resolution
        keep = np.unique(np.r_[np.arange(0, R, stride), R - 1])
        idx = (keep[:, None] * R + keep[None, :]).reshape(-1)
        nf = len(self.frames)
        ks = (np.unique(np.asarray(frames, dtype=int) % nf) if frames else
              np.unique(np.linspace(0, nf, max(1, samples), endpoint=False).astype(int)))
        return np.concatenate([self.display.evaluate(self.player.rest_lattice(self.frames[k]))[idx]
                               for k in ks])

    def data_points(self) -> np.ndarray:
        """The current (interpolated) data frame's measured points, (m*n, 3) float64."""
        return self.player.data_frame.reshape(-1, 3).copy()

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
            self.move_rest(frame / self.scene.data.fps)
        self.params_version += 1

    def playback(self) -> dict:
        return {"playing": self.playing, "frame": self.frame, "frames": len(self.frames),
                "speed": self.speed}

    def move_rest(self, t: float) -> None:
        """Move the rest lattice to playback time t (s), carrying the particles and the
        grabbed points with it."""
        old = self.model.rest
        rest = self.player.seek(t)
        delta = rest.reshape(-1, 3) - old
        self.model.set_rest(rest)
        self.state.x += delta
        self.interaction.carry_by(delta)  # the grabbed material point beats with the heart

    # ------------------------------------------------------------------ stepping
    def substeps(self, count: int, dt: float | None = None, watchdog: bool = True) -> int:
        """Up to ``count`` steps with the loads and drags acting now (see
        :meth:`tissue.stepping.stepper.Stepper.substeps`); -1 when one failed."""
        return self.stepper.substeps(count, self.control(), dt, watchdog)

    def restore_last_good(self, message: str) -> None:
        """Put back the last finite, bounded state (velocities zeroed) and keep a message."""
        self.stepper.restore_last_good(message)

    def advance(self, wall_dt: float) -> FrameInfo:
        """One display frame of ``wall_dt`` seconds (playback, then physics). The physics
        runs the step setting's substeps while they fit the frame budget; on a lattice too
        large for that, fewer and longer steps within the stability guard (slower than real
        time if need be; ``frame_budget.note`` says so): see :mod:`tissue.stepping.frame_budget`."""
        t0 = time.perf_counter()
        st = self.stepper
        if st.apply_step_choice():
            self.params_version += 1
        if self.playing and self.speed > 0:
            self.move_rest(self.time + wall_dt * self.speed)
        self._active = st.needs_physics(self.scene.physics.enabled, self.interaction.active)
        if self._active:
            s = st.step_setting
            n, dt = st.frame_budget.plan(s.integrator, s.substeps, s.dt, st.model)
            t1 = time.perf_counter()
            done = self.substeps(n, dt)
            st.frame_budget.record(max(done, 0), time.perf_counter() - t1)
            if done >= 0:
                st.check_good()
        else:
            st.remember_good()
        return self.frame_info((time.perf_counter() - t0) * 1e3)

    def step(self, steps: int, watchdog: bool = True) -> dict:
        """Run ``steps`` physics steps now, without advancing playback (e.g. while paused).

        ``watchdog=False`` (batch runs: no frame to keep) never cuts a chunk for time."""
        if steps < 0:
            raise ParameterError(f"steps {steps}: expected >= 0")
        done, diverged, cut = 0, False, False
        chunk = max(1, self.step_setting.substeps)
        while done < steps:
            n = min(chunk, steps - done)
            k = self.substeps(n, watchdog=watchdog)
            if k < 0 or not self.stepper.check_good():
                diverged = True
                break
            done += k
            if k < n:  # the watchdog cut it
                cut = True
                break
        return {"steps": done, "time": self.state.t, "residual": self.residual(),
                "diverged": diverged, "cut": cut}

    def reset(self) -> None:
        """Back to the scene's start: frame, particles at rest, loads as in the scene, no drag."""
        self.interaction.reset(self.scene.loads)
        self.move_rest(self.scene.playback.frame / self.scene.data.fps)
        self.stepper.reset_state()
        self.message = ""
        self.params_version += 1

    # ------------------------------------------------------------------ reading
    def residual(self) -> float:
        """Equilibrium residual max |F| over the free particles (force units), with the
        integrator's backend (the compiled force sum in the interactive loop).

        Never NaN / inf: a state whose forces are not finite (e.g. an exponential law
        overflowing) is replaced by the last good one, then by the rest state, with a message."""
        return self._read_out(with_residual=True)[0]

    def _read_out(self, with_residual: bool) -> tuple[float, float]:
        """``(residual, kinetic energy)`` of the state (:func:`frame_measures`, one pass;
        residual 0.0 without ``with_residual``), both finite: a state whose forces or
        energy are not is replaced by the last good one, then by the rest state, with a
        message. TissueError when even that has non-finite positions (no NaN out)."""
        control = self.control() if with_residual else None
        for fallback in ("last good", "rest", None):
            with np.errstate(all="ignore"):
                forces = self.integrator.forces(self.state, control) if with_residual else None
                r, ke, dev = frame_measures(self.model, self.state, forces)
            if np.isfinite(r) and np.isfinite(ke) or fallback is None:
                break
            if fallback == "rest":
                self.stepper.forget_good()
            what = (f"the forces were not finite (residual {r})" if not np.isfinite(r) else
                    f"the kinetic energy was not finite ({ke})")
            self.restore_last_good(f"{what}: restored the {fallback} state; lower the loads "
                                   "or the stiffness law")
        # the frame's vertices come from the positions (dev is NaN when x or v is not finite)
        if not np.isfinite(dev) and not np.isfinite(self.state.x).all():
            raise TissueError("non-finite particle positions")
        return (r if np.isfinite(r) else 0.0), (ke if np.isfinite(ke) else 0.0)

    def vertices(self) -> np.ndarray:
        """Display vertices (R*R, 3) float64 of the current particle positions."""
        return display_vertices(self.display, self.model.lattice(self.state.x))

    def frame_info(self, frame_ms: float = 0.0) -> FrameInfo:
        # first: a state with non-finite forces or energy is restored by it (no NaN out)
        residual, ke = self._read_out(self._active or self.interaction.has_loads)
        return FrameInfo(
            seq=0, time=self.time, frame=self.frame, surface=self.display.snapshot(),
            positions=self.state.x.copy(), rest_positions=self.model.rest.copy(),
            residual=residual, kinetic_energy=ke,
            physics_active=self._active, frame_ms=frame_ms, topology=self.topology,
            params_version=self.params_version, drags=self.interaction.drag_infos(self.state),
            message=self.stepper.live_message() or (self.frame_budget.note if self._active else ""))

    def describe(self) -> dict:
        return {"name": self.scene.name, "title": self.scene.title, "particles": self.model.n,
                "lattice": list(self.shape), "frames": len(self.frames),
                "step_choice": None if self.step_choice is None else self.step_choice.to_dict(),
                "frame_budget": self.frame_budget.describe()}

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
        """Apply a partial parameter dict (same layout as :meth:`params`) as a typed diff
        (:mod:`tissue.changes`): validated by the scene schema first (a bad value raises
        SceneError naming the field and value and changes nothing), coefficients changed
        in place on the live model, anything structural built anew and swapped in whole.
        Returns the new parameters."""
        change = plan_change(self, patch)
        if not change.empty:
            try:
                apply_change(self, change)
            except TissueError:
                raise
            except Exception as exc:  # noqa: BLE001 - a build failure left everything as it was
                raise SceneError(f"params: {type(exc).__name__}: {exc} (nothing changed)") from None
            self.params_version += 1
        if change.frame is not None:
            self.set_playback(frame=int(change.frame))
        return self.params()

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
