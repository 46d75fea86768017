"""The viewer's control panel (viser GUI), shared by all clients.

Every control posts a parameter patch to the simulation thread (the same
``update_params`` the REST API uses, so the two can never disagree); nothing
here computes physics. When parameters change from elsewhere (the API), the
frame listener notices the bumped ``params_version`` and sets the controls'
values; programmatic assignments arrive with ``event.client is None`` and are
not posted back.

Folders: Playback, Geometry, Physics, Interaction, Plots, Status.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import viser
import viser.uplot

from tissue.names import (
    ACCURACY_NAMES,
    FAMILY_NAMES,
    INTEGRATOR_NAMES,
    LAW_NAMES,
    MAX_DISPLAY_RESOLUTION,
    MAX_SUBSTEPS,
)
from tissue_app.session import SimulationSession

log = logging.getLogger("tissue.gui")

PLOT_POINTS = 300
PLOT_PERIOD_S = 0.2


@dataclass(frozen=True)
class ParamControl:
    """One GUI control bound to a parameter path, e.g. ("physics", "structural", "k")."""

    path: tuple[str, ...]
    label: str
    kind: str  # slider | number | checkbox | dropdown
    lo: float = 0.0
    hi: float = 1.0
    step: float = 0.01
    options: tuple[str, ...] = ()
    hint: str | None = None


def _family_controls(name: str) -> list[ParamControl]:
    p = ("physics", name)
    return [
        ParamControl(p + ("enabled",), "enabled", "checkbox"),
        ParamControl(p + ("k",), "k (force/mm)", "slider", 0.0, 200.0, 0.5,
                hint="small-strain stiffness k0"),
        ParamControl(p + ("c",), "c (force s/mm)", "slider", 0.0, 2.0, 0.01,
                hint="damping along the spring"),
        ParamControl(p + ("law",), "law", "dropdown", options=LAW_NAMES,
                hint="linear f = k dl; dynamic f = (k + h|dl|) dl; exponential"),
        ParamControl(p + ("h",), "h", "slider", 0.0, 200.0, 0.5, hint="nonlinearity of the law"),
    ]


def _virtual_controls() -> list[ParamControl]:
    p = ("physics", "virtual")
    out = [ParamControl(p + ("enabled",), "enabled", "checkbox")]
    for law, word in (("creep", "extending"), ("relax", "shortening")):
        for i, coef in enumerate(("h1 (force/mm^2)", "h2 (force/mm)", "h3 (force)")):
            out.append(ParamControl(p + (law, str(i)), f"{law} {coef}", "slider", 0.0, 20.0, 0.01,
                               hint=f"f = h1 l^2 + h2 l + h3 while {word}"))
    out.append(ParamControl(p + ("c",), "c (force s/mm)", "slider", 0.0, 2.0, 0.01))
    return out


def _get(d: dict, path: tuple[str, ...]) -> Any:
    for key in path:
        d = d[int(key)] if isinstance(d, list | tuple) else d[key]
    return d


def _patch(path: tuple[str, ...], value: Any, current: dict) -> dict:
    """A nested patch setting ``path`` to ``value`` (tuples replaced whole)."""
    if path[-1].isdigit():
        seq = list(_get(current, path[:-1]))
        seq[int(path[-1])] = value
        path, value = path[:-1], seq
    out: dict = {}
    node = out
    for key in path[:-1]:
        node = node.setdefault(key, {})
    node[path[-1]] = value
    return out


class TissueGui:
    """Builds the control panel on ``server.gui`` and keeps it in sync with the simulation."""

    def __init__(self, server: viser.ViserServer, session: SimulationSession,
                 on_view: Callable[[str], None] | None = None) -> None:
        self.server = server
        self.session = session
        self._on_view = on_view
        self._handles: dict[tuple[str, ...], Any] = {}
        self._params_version = -1
        self._last_plot = 0.0
        self._hist: dict[str, deque] = {k: deque(maxlen=PLOT_POINTS) for k in
                                         ("t", "residual", "ke", "force", "disp")}
        self.overlays: dict[str, bool] = {"points": False, "lattice": False}
        self.overlays.update({f: False for f in FAMILY_NAMES})
        params = session.call(lambda sim: sim.params())
        self._build(params)

    # ------------------------------------------------------------------ building
    def _bind(self, c: ParamControl, params: dict) -> Any:
        gui = self.server.gui
        value = _get(params, c.path)
        if c.kind == "checkbox":
            h = gui.add_checkbox(c.label, bool(value), hint=c.hint)
        elif c.kind == "dropdown":
            h = gui.add_dropdown(c.label, c.options, initial_value=str(value), hint=c.hint)
        elif c.kind == "number":
            h = gui.add_number(c.label, value, min=c.lo, max=c.hi, step=c.step, hint=c.hint)
        else:
            integer = isinstance(value, int) and not isinstance(value, bool)
            lo, hi, st = (int(c.lo), int(c.hi), int(c.step)) if integer else (c.lo, c.hi, c.step)
            h = gui.add_slider(c.label, min=lo, max=hi, step=st,
                               initial_value=min(max(value, lo), hi), hint=c.hint)
        self._handles[c.path] = h

        @h.on_update
        def _(event: viser.GuiEvent, c=c, h=h) -> None:
            if event.client is None:  # our own sync assignment
                return
            self._post_param(c.path, h.value)

        return h

    def _post_param(self, path: tuple[str, ...], value: Any) -> None:
        def apply(sim):
            try:
                sim.update_params(_patch(path, value, sim.params()))
            except Exception as exc:  # noqa: BLE001 - shown in the GUI, state unchanged
                sim.message = f"{'.'.join(path)} = {value!r} refused: {exc}"

        self.session.post(apply, key=("param",) + path)

    def _build(self, params: dict) -> None:
        gui = self.server.gui
        with gui.add_folder("Playback"):
            self._bind(ParamControl(("playback", "playing"), "playing", "checkbox"), params)
            sim = self.session.simulation
            nframes = len(sim.frames)
            self.frame_slider = gui.add_slider("frame", min=0, max=max(nframes - 1, 1), step=1,
                                               initial_value=0)

            @self.frame_slider.on_update
            def _(event: viser.GuiEvent) -> None:
                if event.client is None:
                    return
                k = int(self.frame_slider.value)
                self.session.post(lambda s: s.set_playback(frame=k), key=("frame",))

            self._bind(ParamControl(("playback", "speed"), "speed (x real time)", "slider", 0.0, 4.0,
                               0.05), params)
            gui.add_markdown("Data: *synthetic* sample (800 frames generated from the "
                             "article's first frame)" if sim.scene.data.source == "sample"
                             else f"Data: `{sim.scene.data.source}`")
        with gui.add_folder("Geometry"):
            self._bind(ParamControl(("geometry", "resolution"), "refinement R", "slider", 4,
                               MAX_DISPLAY_RESOLUTION, 1, hint="display grid R x R"), params)
            self._bind(ParamControl(("geometry", "base_surface", "enabled"), "base surface",
                               "checkbox", hint="superpose the prior detail field"), params)
            for key, label in (("points", "show data points"), ("lattice", "show lattice")):
                self._overlay_checkbox(key, label)
            with gui.add_folder("Springs", expand_by_default=False):
                for fam in FAMILY_NAMES:
                    self._overlay_checkbox(fam, f"show {fam}")
        with gui.add_folder("Physics", expand_by_default=False):
            self._bind(ParamControl(("physics", "enabled"), "physics on", "checkbox"), params)
            self._bind(ParamControl(("physics", "accuracy"), "accuracy", "dropdown",
                               options=ACCURACY_NAMES, hint="fast / balanced / accurate pick "
                               "the integrator, dt and substeps; manual uses the values below"),
                       params)
            self._bind(ParamControl(("physics", "integrator"), "integrator", "dropdown",
                               options=INTEGRATOR_NAMES), params)
            self._bind(ParamControl(("physics", "dt"), "dt (s)", "number", 1e-6, 0.1, 1e-5), params)
            self._bind(ParamControl(("physics", "substeps"), "substeps / frame", "slider", 1,
                               min(MAX_SUBSTEPS, 200), 1), params)
            self._bind(ParamControl(("physics", "mass"), "mass / particle", "number", 1e-4, 100.0,
                               1e-3), params)
            self._bind(ParamControl(("physics", "global_damping"), "global damping (1/s)", "slider",
                               0.0, 50.0, 0.1), params)
            for fam in FAMILY_NAMES:
                with gui.add_folder(fam.capitalize(), expand_by_default=False):
                    for c in _family_controls(fam):
                        self._bind(c, params)
            with gui.add_folder("Virtual springs", expand_by_default=False):
                for c in _virtual_controls():
                    self._bind(c, params)
            reset = gui.add_button("Reset")

            @reset.on_click
            def _(_event: viser.GuiEvent) -> None:
                self.session.post(lambda s: s.reset())

        with gui.add_folder("Interaction"):
            self._bind(ParamControl(("interaction", "drag_stiffness"), "drag stiffness (force/mm)",
                               "slider", 0.0, 200.0, 0.5), params)
            self._bind(ParamControl(("interaction", "max_force"), "force limit", "slider", 0.1,
                               500.0, 0.1), params)
            self._bind(ParamControl(("interaction", "radius"), "grab radius (mm)", "slider", 0.0,
                               5.0, 0.05), params)
            if self._on_view is not None:
                view = gui.add_dropdown("camera", ("front", "top", "side"), initial_value="front")

                @view.on_update
                def _(_event: viser.GuiEvent) -> None:
                    self._on_view(view.value)

        with gui.add_folder("Plots", expand_by_default=False):
            empty = (np.zeros(1), np.zeros(1))
            self.plot_residual = gui.add_uplot(
                empty, (viser.uplot.Series(label="t (s)"),
                        viser.uplot.Series(label="residual |F| max", stroke="red", width=2)),
                title="Residual force", aspect=2.0)
            self.plot_ke = gui.add_uplot(
                empty, (viser.uplot.Series(label="t (s)"),
                        viser.uplot.Series(label="kinetic energy", stroke="blue", width=2)),
                title="Kinetic energy", aspect=2.0)
            self.plot_fd = gui.add_uplot(
                empty, (viser.uplot.Series(label="displacement (mm)"),
                        viser.uplot.Series(label="force", stroke="green", width=2)),
                mode=2, title="Loaded point: force vs displacement", aspect=2.0)
        with gui.add_folder("Status"):
            self.status = gui.add_markdown("starting...")

    def _overlay_checkbox(self, key: str, label: str) -> None:
        h = self.server.gui.add_checkbox(label, False)

        @h.on_update
        def _(_event: viser.GuiEvent) -> None:
            self.overlays[key] = bool(h.value)

    # ------------------------------------------------------------------ sync
    def on_frame(self, info, sim) -> None:
        """Called in the simulation thread after each frame."""
        if info.params_version != self._params_version:
            self._params_version = info.params_version
            self._sync(sim.params())
        now = time.perf_counter()
        if now - self._last_plot < PLOT_PERIOD_S:
            return
        self._last_plot = now
        self.frame_slider.value = int(info.frame)
        self._update_plots(info, sim)
        st = self.session.stats()
        msg = f"\n\n**{info.message}**" if info.message else ""
        ph, used = sim.scene.physics, sim.step_setting
        step = f"{used.integrator}, dt = {used.dt:.3g} s x {used.substeps} ({used.source})"
        if used.source != "manual":
            choice = sim.step_choice
            step += (" choosing..." if choice is None else
                     f", auto {choice.accuracy}: est. error {choice.est_error:.1e}")
            step += f"  \nasked: {ph.integrator}, dt = {ph.dt:.3g} s x {ph.substeps}"
        self.status.content = (
            f"frame {info.frame} / {len(sim.frames)} &nbsp; t = {info.time:.2f} s  \n"
            f"physics: {'running' if info.physics_active else 'at rest (skipped)'}, "
            f"{sim.model.n} particles, {len(sim.model.springs.pairs)} springs  \n"
            f"step: {step}  \n"
            f"server frame {st['frame_ms_median']:.2f} ms (median), {st['fps']:.0f} fps"
            f"{msg}")

    def _sync(self, params: dict) -> None:
        for path, h in self._handles.items():
            try:
                value = _get(params, path)
                if isinstance(h.value, bool):
                    value = bool(value)
                elif isinstance(h.value, int) and not isinstance(value, str):
                    value = int(value)
                h.value = value
            except Exception:  # noqa: BLE001 - a control out of range must not stop syncing
                log.debug("could not sync %s", path)

    def _update_plots(self, info, sim) -> None:
        h = self._hist
        h["t"].append(info.time)
        h["residual"].append(info.residual)
        h["ke"].append(info.kinetic_energy)
        loads = sim.loads()
        force, disp = 0.0, 0.0
        if loads:
            i = loads[0]["particle"]
            force = float(np.linalg.norm(loads[0]["force"]))
            disp = float(np.linalg.norm(info.positions[i] - info.rest_positions[i]))
        elif info.drags:
            drag = next(iter(info.drags.values()))
            force = float(np.linalg.norm(drag.force))
            idx = int(np.argmin(np.linalg.norm(info.positions - drag.anchor, axis=1)))
            disp = float(np.linalg.norm(info.positions[idx] - info.rest_positions[idx]))
        h["force"].append(force)
        h["disp"].append(disp)
        t = np.asarray(h["t"])
        self.plot_residual.data = (t, np.asarray(h["residual"]))
        self.plot_ke.data = (t, np.asarray(h["ke"]))
        order = np.argsort(np.asarray(h["disp"]))
        self.plot_fd.data = (np.asarray(h["disp"])[order], np.asarray(h["force"])[order])
