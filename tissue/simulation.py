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

Size: ~615 lines, the one pipeline object (its file loading lives in
:mod:`tissue.data.scene_files`, its step-choice thread in :mod:`tissue.pilot`).

Arrays: positions (N, 3) float64, N = P * Q, row-major ``i * Q + j``;
vertices (R * R, 3) float64. Units: data units (mm for the sample), seconds.
"""

from __future__ import annotations

import copy
import tempfile
import time
from pathlib import Path

import numpy as np

from tissue.budget import WATCHDOG_MS, check_step_work, step_ms
from tissue.data.scene_files import load_base_surface, load_scene_frames
from tissue.errors import DataError, ParameterError, SceneError, TissueError
from tissue.frame_budget import FrameBudget
from tissue.geometry.operators import surface_operator
from tissue.geometry.surface import DisplaySurface
from tissue.names import MAX_LOADS, MAX_SUBSTEPS
from tissue.physics import forces as F
from tissue.physics.drag import DragSetting, Grab, auto_drag_setting, lifted_target
from tissue.physics.integrators import make_integrator
from tissue.physics.model import Model, build_model
from tissue.physics.params import physics_model_params
from tissue.physics.stability import SimulationDiverged
from tissue.physics.state import Control, DragForce
from tissue.pilot import PilotRunner
from tissue.records import DragInfo, FrameInfo, StepSetting
from tissue.scene import Scene, scene_from_dict

# A state whose deviation from rest exceeds this many lattice diagonals has blown up.
RUNAWAY_FACTOR = 50.0
#: What an integrator step may raise on a hopeless state, handled like a divergence: the
#: implicit solver's SuperLU ``RuntimeError`` (singular factor), a CG breakdown, overflow.
STEP_FAILURES = (SimulationDiverged, RuntimeError, ArithmeticError, np.linalg.LinAlgError)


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
        self._check_work(scene, "scene")
        self._pilot = PilotRunner()
        self.watchdog_cuts = 0  # frames / step calls the watchdog cut between substeps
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
        self._drags: dict[str, Grab] = {}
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

    def _check_work(self, scene: Scene, what: str) -> None:
        """Refuse (SceneError) a manual setting whose ONE step no frame budget can bound
        (:mod:`tissue.budget`: any substeps count is scheduled by the frame budget)."""
        ph = scene.physics
        if ph.accuracy == "manual" and ph.tolerance is None:
            check_step_work(self.shape, ph.integrator, what)

    def _new_frame_budget(self, enabled: bool = True) -> FrameBudget:
        """A frame budget for the step in use, its first frame planned on the estimate."""
        return FrameBudget(enabled=enabled,
                           prior_s=step_ms(self.model.n, self.step_setting.integrator) * 1e-3)

    def close(self) -> None:
        """Stop background work (the step-choice pilot); the simulation stays readable."""
        self._pilot.cancel()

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
        self._pilot.cancel()
        self.step_setting = StepSetting(ph.integrator, ph.dt, ph.substeps, "manual",
                                        "physics.accuracy = manual: dt and substeps as set",
                                        ph.precision)
        if ph.accuracy != "manual" or ph.tolerance is not None:
            self._start_step_choice()
        self.integrator = make_integrator(self.step_setting.integrator, self.model,
                                          precision=self.step_setting.precision)
        self.frame_budget = self._new_frame_budget()  # large lattices: never a frozen loop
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
        worker thread on their own copy of the model (:class:`tissue.pilot.PilotRunner`:
        one at a time, a new one cancels the old); until the answer comes, a
        provisional setting that is stable by the stability estimate is used
        (symplectic Euler at half the damped critical step), itself checked against
        the work budget. The answer is applied between frames (:meth:`_apply_step_choice`)."""
        from tissue.physics.autostep import damped_critical_dt

        ph = self.scene.physics
        frame_dt = 1.0 / self.scene.playback.fps
        dtc = damped_critical_dt(self.model)[0]
        sub = 1 if not np.isfinite(dtc) else int(np.ceil(frame_dt / (0.5 * dtc)))
        sub = min(max(sub, 1), MAX_SUBSTEPS)
        self.step_setting = StepSetting(
            "symplectic", min(frame_dt / sub, 1.0), sub, "provisional",
            "symplectic Euler at half the damped critical step while the choice measures")
        check_step_work(self.shape, "symplectic",
                        f"physics.accuracy = {ph.accuracy}: the provisional step")
        accuracy = ph.tolerance if ph.tolerance is not None else ph.accuracy
        it = self.scene.interaction
        self._pilot.start(self.model.lattice(self.model.rest).copy(),
                          physics_model_params(self.scene.physics), accuracy, frame_dt,
                          (it.drag_stiffness, it.drag_damping, it.max_force))

    def _apply_step_choice(self) -> None:
        """Apply a finished automatic step choice (simulation thread, between frames)."""
        future = self._pilot.take()
        if future is None:
            return
        try:
            choice = future.result()
        except Exception as exc:  # noqa: BLE001 - the safe provisional setting stays
            self.message = f"automatic step choice failed, keeping the safe setting: {exc}"
            return
        try:  # a choice whose one step no frame budget can bound is not applied
            check_step_work(self.shape, choice.integrator, "automatic step choice")
        except SceneError as exc:
            self.message = f"{exc}; keeping the safe provisional setting"
            return
        self.step_choice = choice
        # the simulation's own setting: the user's physics.* stay as they set them
        self.step_setting = StepSetting(choice.integrator, choice.dt, choice.substeps, "chosen",
                                        choice.reason, choice.precision)
        self.integrator = make_integrator(choice.integrator, self.model, precision=choice.precision)
        self.frame_budget = self._new_frame_budget(self.frame_budget.enabled)  # another step: re-measure
        self.params_version += 1

    def wait_for_step_choice(self, timeout: float = 60.0) -> None:
        """Block until a pending automatic step choice is applied (batch runs, tests)."""
        if self._pilot.pending:
            self._pilot.wait(timeout)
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
        return Control(forces=forces, drags=tuple(g.force for g in self._drags.values()))

    def set_load(self, particle: int, force) -> None:
        """Constant external force (3,) on physics particle ``particle`` (replaces its load)."""
        if not 0 <= particle < self.model.n:
            raise ParameterError(f"particle {particle} out of range 0..{self.model.n - 1}")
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

    def begin_drag(self, drag_id: str, hit_point, target=None, eye=None) -> None:
        """Grab the tissue at the world point ``hit_point`` (3,) for drag ``drag_id``.

        ``target`` (3,): the pointer on the camera-facing plane through the hit point
        (default: the hit point); ``eye`` (3,): the camera position, for the lift towards
        the viewer (:func:`tissue.physics.drag.lifted_target`; None: no lift). With
        ``interaction.auto`` the stiffness, force limit and radius come from the model at
        the grab point (:func:`tissue.physics.drag.auto_drag_setting`)."""
        hit = np.asarray(hit_point, dtype=np.float64).reshape(3)
        if not np.isfinite(hit).all():
            raise ParameterError(f"drag point {hit.tolist()}: expected finite coordinates")
        setting = self._drag_setting(hit)
        force = DragForce.grab(
            self.state.x, hit, radius=setting.radius, target=hit,
            stiffness=setting.stiffness, damping=setting.damping, max_force=setting.max_force,
            free=self.model.free)
        self._drags[drag_id] = Grab(force, hit, setting)
        if target is not None:
            self.move_drag(drag_id, target, eye)

    def _drag_setting(self, hit: np.ndarray) -> DragSetting:
        it = self.scene.interaction
        if it.auto:
            return auto_drag_setting(self.model, self.state, hit, it.drag_damping)
        return DragSetting(it.drag_stiffness, it.max_force, it.radius, it.drag_damping)

    def move_drag(self, drag_id: str, target, eye=None) -> None:
        """Pull drag ``drag_id`` towards the world point ``target`` (3,) (see begin_drag)."""
        grab = self._drags.get(drag_id)
        tgt = np.asarray(target, dtype=np.float64).reshape(3)
        if grab is None or not np.isfinite(tgt).all():
            return
        if eye is not None and np.isfinite(np.asarray(eye, dtype=np.float64)).all():
            tgt = lifted_target(grab.hit, tgt, eye, self.scene.interaction.lift)
        grab.pull_to(tgt)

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

    def cycle_points(self, samples: int = 32, stride: int = 4) -> np.ndarray:
        """The display surface at rest over the whole playback cycle, (K, 3) float64: every
        ``stride``-th vertex per grid direction (and the last row / column) at ``samples``
        evenly spaced data frames. What a camera must keep in view (camera framing)."""
        R = self.display.resolution
        keep = np.unique(np.r_[np.arange(0, R, stride), R - 1])
        idx = (keep[:, None] * R + keep[None, :]).reshape(-1)
        nf = len(self.frames)
        ks = np.unique(np.linspace(0, nf, max(1, samples), endpoint=False).astype(int))
        return np.concatenate([self.display.evaluate(self._rest_lattice(self.frames[k]))[idx]
                               for k in ks])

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
        for grab in self._drags.values():
            grab.carry_by(delta)  # the grabbed material point beats with the heart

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

    def _substeps(self, count: int, dt: float | None = None, watchdog: bool = True) -> int:
        """Up to ``count`` integrator steps of ``dt`` (default: the step setting's); returns
        the number done, -1 when one diverged (the last good state is restored). The watchdog
        (``watchdog=True``, the interactive loop): once ``WATCHDOG_MS`` have passed, the
        remaining steps are skipped (checked between steps; ``watchdog_cuts`` counts it).
        Batch runs pass ``watchdog=False``."""
        dt = self.step_setting.dt if dt is None else dt
        control = self._control()
        state, scratch = self.state, self._scratch
        deadline = time.perf_counter() + WATCHDOG_MS * 1e-3 if watchdog else float("inf")
        done = 0
        try:
            with np.errstate(all="ignore"):  # a non-finite result is caught by _check_good
                while done < count:
                    self.integrator.step(state, scratch, control, dt)
                    state, scratch = scratch, state
                    done += 1
                    if done < count and time.perf_counter() > deadline:
                        self.watchdog_cuts += 1
                        self.message = (f"the frame ran over {WATCHDOG_MS:.0f} ms: {done} of "
                                        f"{count} steps done (lower substeps or the lattice)")
                        break
        except STEP_FAILURES as exc:
            # The integrator raised mid-loop: ``self.state`` may be the half-written buffer.
            self.restore_last_good(f"the step failed ({type(exc).__name__}: {exc}): restored "
                                   "the last good state; lower dt, loads or stiffness")
            return -1
        self.state, self._scratch = state, scratch
        return done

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
        """One display frame of ``wall_dt`` seconds (playback, then physics). The physics
        runs the step setting's substeps while they fit the frame budget; on a lattice too
        large for that, fewer and longer steps within the stability guard (slower than real
        time if need be; ``frame_budget.note`` says so): see :mod:`tissue.frame_budget`."""
        t0 = time.perf_counter()
        self._apply_step_choice()
        if self.playing and self.speed > 0:
            self._move_rest(self.time + wall_dt * self.speed)
        self._active = self._needs_physics()
        if self._active:
            st = self.step_setting
            n, dt = self.frame_budget.plan(st.integrator, st.substeps, st.dt, self.model)
            t1 = time.perf_counter()
            done = self._substeps(n, dt)
            self.frame_budget.record(max(done, 0), time.perf_counter() - t1)
            if done >= 0:
                self._check_good()
        else:
            self._remember_good()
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
            k = self._substeps(n, watchdog=watchdog)
            if k < 0 or not self._check_good():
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
        integrator's backend (the compiled force sum in the interactive loop).

        Never NaN / inf: a state whose forces are not finite (e.g. an exponential law
        overflowing) is replaced by the last good one, then by the rest state, with a message."""
        control = self._control()
        for fallback in ("last good", "rest", None):
            with np.errstate(all="ignore"):
                forces = self.integrator.forces(self.state, control)
                r = float(F.residual(self.model, self.state, control, forces=forces))
            if np.isfinite(r) or fallback is None:
                break
            if fallback == "rest":
                self._good = self.model.initial_state()
                self._good.x -= self.model.rest
            self.restore_last_good(f"the forces were not finite (residual {r}): restored the "
                                   f"{fallback} state; lower the loads or the stiffness law")
        return r if np.isfinite(r) else 0.0

    def vertices(self) -> np.ndarray:
        """Display vertices (R*R, 3) float64 of the current particle positions."""
        v = self.display.evaluate(self.model.lattice(self.state.x))
        if not np.isfinite(v).all():  # cannot happen with a good state; never let it out
            raise TissueError("non-finite display vertices")
        return v

    def frame_info(self, frame_ms: float = 0.0) -> FrameInfo:
        # the residual first: a state with non-finite forces is restored by it (no NaN out)
        residual = self.residual() if self._active or self._loads else 0.0
        with np.errstate(all="ignore"):
            ke = float(F.kinetic_energy(self.model, self.state))
        if not np.isfinite(ke):
            self.restore_last_good("the kinetic energy overflowed: restored the last good state")
            ke = float(F.kinetic_energy(self.model, self.state))
        drags = {}
        for key, g in self._drags.items():
            d = g.force
            out = F.drag_forces(self.state.x, self.state.v, d.indices, d.weights, d.offsets,
                                np.asarray(d.target, float), d.stiffness, d.damping, d.max_force,
                                np.zeros_like(self.state.x))
            f = out[d.indices].sum(axis=0)
            drags[key] = DragInfo(g.anchor(self.state.x), np.asarray(d.target, float).copy(),
                                  np.asarray(f, float), g.rest.copy(), g.setting)
        return FrameInfo(
            seq=0, time=self.time, frame=self.frame, vertices=self.vertices(),
            positions=self.state.x.copy(), rest_positions=self.model.rest.copy(),
            residual=residual, kinetic_energy=ke if np.isfinite(ke) else 0.0,
            physics_active=self._active, frame_ms=frame_ms, topology=self.topology,
            params_version=self.params_version, drags=drags,
            message=self.message or (self.frame_budget.note if self._active else ""))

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
        if frame is not None and not 0 <= frame < len(self.frames):
            raise SceneError(f"params: playback.frame = {frame}: expected 0..{len(self.frames) - 1}")
        if new != old:
            self._check_work(new, "params")  # refused before anything is applied
            snapshot = dict(self.__dict__)
            self.scene = new
            self._stage = "params"
            try:
                self._apply_changes(old, new)
            except Exception as exc:  # noqa: BLE001 - any failure rolls the whole change back
                self._roll_back(snapshot, old)
                if isinstance(exc, TissueError):
                    raise
                raise SceneError(f"{self._stage}: {type(exc).__name__}: {exc} (nothing "
                                 "changed)") from None
            self.params_version += 1
        if frame is not None:
            self.set_playback(frame=int(frame))
        return self.params()

    def _roll_back(self, snapshot: dict, old: Scene) -> None:
        """Put back every attribute as it was before a failed :meth:`update_params`."""
        self.__dict__.clear()
        self.__dict__.update(snapshot)
        bs = old.geometry.base_surface
        self.display.base_enabled = bool(bs.enabled and self._base is not None)
        it = old.interaction
        for d in self._drags.values():
            d.stiffness, d.damping, d.max_force = it.drag_stiffness, it.drag_damping, it.max_force
        if self.step_setting.source == "provisional":  # its pilot was cancelled: start again
            self._start_step_choice()

    def _apply_changes(self, old: Scene, new: Scene) -> None:
        self._stage = "params: geometry.resolution"
        if new.geometry.resolution != old.geometry.resolution or (
                new.geometry.method != old.geometry.method):
            self._build_display()
        if new.geometry.base_surface != old.geometry.base_surface:
            bs = new.geometry.base_surface
            self._stage = f"params: geometry.base_surface.source = {bs.source!r}"
            if (bs.source, bs.scale) != (old.geometry.base_surface.source,
                                         old.geometry.base_surface.scale):
                self._base = load_base_surface(new)
                self._build_display()
            self.display.base_enabled = bool(bs.enabled and self._base is not None)
        if new.physics != old.physics:
            self._stage = "params: physics"
            self._build_physics(self.model.lattice(self.model.rest).copy(), keep_state=True)
            self._remember_good()
        if new.interaction != old.interaction:
            it = new.interaction
            for g in self._drags.values():
                if g.setting.source == "model":
                    g.force.damping = it.drag_damping
                    continue
                d = g.force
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
