"""The viewer's control panel (viser GUI), shared by all clients.

Every control posts a parameter patch to the simulation thread (the same
``update_params`` the REST API uses, so the two can never disagree); nothing
here computes physics. When parameters change from elsewhere (the API), the
frame listener notices the bumped ``params_version`` and sets the controls'
values; programmatic assignments arrive with ``event.client is None`` and are
not posted back.

Validation: viser applies whatever value a websocket message carries (no slider
bounds, no dropdown options). Each control's new value is checked against the
control's own range / options (:func:`control_refusal`), then applied through the
scene schema (``Simulation.update_params``, the path ``PATCH /api/params`` takes);
a refused value is reported in Status and the control reverted for every viewer.

Folders: Playback, Geometry, Physics, Interaction, Plots, Status.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import viser
import viser.uplot

from tissue.names import FAMILY_NAMES
from tissue.spec import ParamControl, controls
from tissue_app.runtime.loop import SimulationLoop
from tissue_app.viewer.pinned import put_gui_prop
from tissue_app.viewer.plots import (
    WINDOW_S,
    PlotHistory,
    axis_top,
    engineering_exponent,
    scaled_label,
)

log = logging.getLogger("tissue.gui")

PLOT_PERIOD_S = 0.2
#: width / height of each live plot: ~280 x 156 px in the GUI panel's default width
PLOT_ASPECT = 1.8
#: uPlot padding (top, right, bottom, left px): room for the top y tick's label, which
#: uPlot centres on the plot area's top edge (half of it was cut off)
PLOT_PADDING = (10, 12, 4, 4)


def _controls(under: tuple[str, ...]) -> list[ParamControl]:
    """The schema's controls under a path (labels, units, ranges: :func:`tissue.spec.controls`)."""
    return controls(under)


def _control(*path: str) -> ParamControl:
    """The schema's control of one parameter path."""
    (c,) = controls(tuple(path))
    return c


def control_refusal(c: ParamControl, value: Any) -> str | None:
    """Why ``value`` is not one that control ``c`` itself offers (None when it is one):
    a checkbox takes a bool, a dropdown one of its options, a slider / number a finite
    number in [lo, hi]."""
    if c.kind == "checkbox":
        ok = isinstance(value, bool)
    elif c.kind == "dropdown":
        ok = isinstance(value, str) and value in c.options
    else:
        ok = isinstance(value, int | float) and not isinstance(value, bool) and \
            math.isfinite(value) and c.min <= value <= c.max
    return None if ok else f"{value!r} is outside the control's range " + (
        f"({', '.join(c.options)})" if c.kind == "dropdown" else
        "(true / false)" if c.kind == "checkbox" else f"[{c.min:g}, {c.max:g}]")


def _get(d: dict, path: tuple[str, ...]) -> Any:
    for key in path:
        d = d[int(key)] if isinstance(d, list | tuple) else d[key]
    return d


def _patch(path: tuple[str, ...], value: Any, scene) -> dict:
    """The one-field patch setting ``path`` to ``value``; a tuple item (``creep.0``) sends its
    tuple with that item replaced, the others read from ``scene`` (the running scene)."""
    if path[-1].isdigit():
        seq = list(_get_attr(scene, path[:-1]))
        seq[int(path[-1])] = value
        path, value = path[:-1], seq
    out: dict = {}
    node = out
    for key in path[:-1]:
        node = node.setdefault(key, {})
    node[path[-1]] = value
    return out


def _get_attr(obj: Any, path: tuple[str, ...]) -> Any:
    for key in path:
        obj = getattr(obj, key)
    return obj


def pull_line(drags: dict) -> str:
    """The Status line of the first held pull: its force (force units), how far it moved
    the grabbed point (mm) and the spring's stiffness and origin; "" without a pull."""
    if not drags:
        return ""
    d = next(iter(drags.values()))
    moved = float(np.linalg.norm(d.anchor - d.rest)) if d.rest is not None else 0.0
    st = d.setting
    origin = ("from the tissue as the scene started" if getattr(st, "source", "") == "model"
              else "the Interaction numbers")
    k = f", spring {st.stiffness:.3g} fu/mm {origin}" if st is not None else ""
    return (f"pull: {float(np.linalg.norm(d.force)):.3g} fu, grabbed point moved "
            f"{moved:.3g} mm{k}  \n")


class TissueGui:
    """Builds the control panel on ``server.gui`` and keeps it in sync with the simulation."""

    def __init__(self, server: viser.ViserServer, session: SimulationLoop,
                 on_view: Callable[[str], None] | None = None,
                 on_follow: Callable[[bool], None] | None = None,
                 readonly: bool = False) -> None:
        """``readonly``: the controls show the session's values but are disabled and their
        messages ignored (a student watching the lecturer's session in class mode)."""
        self.server = server
        self.loop = session
        self.readonly = bool(readonly)
        self._on_view = on_view
        self._on_follow = on_follow
        self._handles: dict[tuple[str, ...], Any] = {}
        self._params_version = -1
        self._last_plot = 0.0
        self._hist = PlotHistory()
        self._exp: dict[str, int] = {}  # plot -> engineering exponent in use
        self._labels: dict[str, tuple[str, str]] = {}  # plot -> axis labels sent
        self._drawn: dict[str, object] = {}  # plot -> its data sent ("flat": 0 across the window)
        self._tops: dict[str, tuple[float | None, float]] = {}  # plot -> (x top, y top) sent
        #: the page plays the beat itself (the tissue is at rest): the view says so each frame
        self.beat_in_page = False
        self.overlays: dict[str, bool] = {"points": False, "lattice": False, "measured": False}
        self.overlays.update({f: False for f in FAMILY_NAMES})
        params = session.call(lambda sim: sim.params(), reads=True)
        self._build(params)

    # ------------------------------------------------------------------ building
    def _bind(self, c: ParamControl, params: dict) -> Any:
        gui = self.server.gui
        value = _get(params, c.path)
        off = self.readonly
        if c.kind == "checkbox":
            h = gui.add_checkbox(c.text, bool(value), hint=c.help, disabled=off)
        elif c.kind == "dropdown":
            h = gui.add_dropdown(c.text, c.options, initial_value=str(value), hint=c.help,
                                 disabled=off)
        elif c.kind == "number":
            h = gui.add_number(c.text, value, min=c.min, max=c.max, step=c.step, hint=c.help,
                               disabled=off)
        else:
            integer = isinstance(value, int) and not isinstance(value, bool)
            lo, hi, st = (int(c.min), int(c.max), int(c.step)) if integer else (c.min, c.max, c.step)
            h = gui.add_slider(c.text, min=lo, max=hi, step=st,
                               initial_value=min(max(value, lo), hi), hint=c.help, disabled=off)
        self._handles[c.path] = h

        @h.on_update
        def _(event: viser.GuiEvent, c=c, h=h) -> None:
            if event.client is None:  # our own sync assignment
                return
            if self.readonly:  # a watcher's message for a disabled control: shown back
                self._show_back(c.path)
                return
            self._post_param(c, h.value)

        return h

    def _show_back(self, path: tuple[str, ...]) -> None:
        """Set this panel's control at ``path`` to the session's value again (read in the
        session's thread; latest wins per control, so a flood of messages is one read)."""
        self.loop.post(lambda sim: self._sync(sim.params(), only=path),
                       key=("show back", id(self)) + path)

    def _post_param(self, c: ParamControl, value: Any) -> None:
        """Apply one control's new value in the simulation thread, or refuse and revert it."""
        path = c.path
        problem = control_refusal(c, value)

        def apply(sim):
            try:
                if problem is not None:
                    raise ValueError(problem)
                sim.update_params(_patch(path, value, sim.scene))
            except Exception as exc:  # noqa: BLE001 - shown in the GUI, state unchanged
                sim.message = f"{'.'.join(path)} = {value!r} refused: {exc}"
                log.warning("GUI value refused: %s", sim.message)
                self._sync(sim.params(), only=path)

        self.loop.post(apply, key=("param",) + path)

    def _build(self, params: dict) -> None:
        gui = self.server.gui
        with gui.add_folder("Playback"):
            self._bind(_control("playback", "playing"), params)
            sim = self.loop.simulation
            nframes = len(sim.frames)
            self.frame_slider = gui.add_slider("frame", min=0, max=max(nframes - 1, 1), step=1,
                                               initial_value=0, disabled=self.readonly)

            @self.frame_slider.on_update
            def _(event: viser.GuiEvent) -> None:
                if event.client is None or self.readonly:
                    return
                k = self.frame_slider.value
                if not isinstance(k, int) or not 0 <= k < len(self.loop.simulation.frames):
                    log.warning("GUI frame %r refused", k)
                    return
                self.loop.post(lambda s: s.set_playback(frame=k), key=("frame",))

            self._bind(_control("playback", "speed"), params)
            gui.add_markdown("Data: *synthetic* sample (800 frames generated from the "
                             "article's first frame)" if sim.scene.data.source == "sample"
                             else f"Data: `{sim.scene.data.source}`")
        with gui.add_folder("Geometry"):
            self._bind(_control("geometry", "resolution"), params)
            self._bind(_control("geometry", "base_surface", "enabled"), params)
            for key, label in (("points", "show data points"), ("lattice", "show lattice")):
                self._overlay_checkbox(key, label)
            if sim.scene.measurement:  # the scene names a measurement file (tissue calibrate)
                self._overlay_checkbox("measured", "show measured points")
            with gui.add_folder("Springs", expand_by_default=False):
                for fam in FAMILY_NAMES:
                    self._overlay_checkbox(fam, f"show {fam}")
        with gui.add_folder("Physics", expand_by_default=False):
            self._bind(_control("physics", "enabled"), params)
            self._bind(_control("physics", "accuracy"), params)
            self._bind(_control("physics", "integrator"), params)
            self._bind(_control("physics", "dt"), params)
            self._bind(_control("physics", "substeps"), params)
            self._bind(_control("physics", "mass"), params)
            self._bind(_control("physics", "global_damping"), params)
            for fam in FAMILY_NAMES:
                with gui.add_folder(fam.capitalize(), expand_by_default=False):
                    for c in _controls(("physics", fam)):
                        self._bind(c, params)
            with gui.add_folder("Virtual springs", expand_by_default=False):
                for c in _controls(("physics", "virtual")):
                    self._bind(c, params)
            if not self.readonly:
                reset = gui.add_button("Reset")

                @reset.on_click
                def _(_event: viser.GuiEvent) -> None:
                    self.loop.post(lambda s: s.reset())

        with gui.add_folder("Interaction"):
            self._bind(_control("interaction", "auto"), params)
            self._bind(_control("interaction", "lift"), params)
            self._bind(_control("interaction", "drag_stiffness"), params)
            self._bind(_control("interaction", "max_force"), params)
            self._bind(_control("interaction", "radius"), params)
            self._enable_drag_numbers(params)
            gui.add_markdown("The pull is a spring from the grabbed point (cyan) to the "
                             "pointer (yellow); the Status gives its force. From the model, "
                             "the spring is set by the tissue as the scene started: make the "
                             "tissue softer and the same pull moves it further.")
            if self._on_view is not None:
                view = gui.add_dropdown("camera", ("front", "top", "side"), initial_value="front")

                @view.on_update
                def _(_event: viser.GuiEvent) -> None:
                    if view.value in ("front", "top", "side"):
                        self._on_view(view.value)
            if self._on_follow is not None:
                follow = gui.add_checkbox("follow the tissue", True, hint="keep the sliding "
                                          "patch in view (the heartbeat is smoothed out)")

                @follow.on_update
                def _(_event: viser.GuiEvent) -> None:
                    self._on_follow(bool(follow.value))

        with gui.add_folder("Plots", expand_by_default=False):
            self._build_plots()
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
            params = sim.params()
            self._sync(params)
            self._enable_drag_numbers(params)
        now = time.perf_counter()
        if now - self._last_plot < PLOT_PERIOD_S:
            return
        self._last_plot = now
        self.frame_slider.value = int(info.frame)
        self._update_plots(info, sim)
        st = self.loop.stats()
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
            f"{pull_line(info.drags)}"
            f"physics: {'running' if info.physics_active else 'at rest (skipped)'}, "
            f"{sim.model.n} particles, {len(sim.model.springs.pairs)} springs  \n"
            f"step: {step}  \n"
            f"server frame {st['frame_ms_median']:.2f} ms (median), {st['fps']:.0f} fps"
            f"{self._rate_note(sim)}"
            f"{msg}")

    def _rate_note(self, sim) -> str:
        if self.beat_in_page:
            return " (at rest: this page plays the beat; a drag streams frames again)"
        if sim.frame_rate < sim.scene.playback.fps:
            return " (the beat alone; a drag gets the full rate)"
        return ""

    #: the drag's own numbers: used only with "drag from the model" off
    _DRAG_NUMBERS = (("interaction", "drag_stiffness"), ("interaction", "max_force"),
                     ("interaction", "radius"))

    def _enable_drag_numbers(self, params: dict) -> None:
        """Grey out the drag's own numbers while the drag is derived from the model."""
        auto = bool(_get(params, ("interaction", "auto"))) or self.readonly
        for path in self._DRAG_NUMBERS:
            h = self._handles.get(path)
            if h is not None and h.disabled != auto:
                h.disabled = auto

    def _sync(self, params: dict, only: tuple[str, ...] | None = None) -> None:
        """Set the controls (or just the one at path ``only``) to ``params``' values; a
        control already showing its value is not sent again (one message per change, not
        one per control), except ``only``: a refused value is reverted for every viewer."""
        for path, h in self._handles.items():
            if only is not None and path != only:
                continue
            try:
                value = _get(params, path)
                if isinstance(h.value, bool):
                    value = bool(value)
                elif isinstance(h.value, int) and not isinstance(value, str):
                    value = int(value)
                if only is None and h.value == value:
                    continue
                h.value = value
            except Exception:  # noqa: BLE001 - a control out of range must not stop syncing
                log.debug("could not sync %s", path)

    # ------------------------------------------------------------------ plots
    #: (handle attribute, title, y name, y unit, colour); x is wall time, -WINDOW_S .. 0 s
    _TIME_PLOTS = (("plot_residual", "Residual force max |F| (fu: force units)", "|F|", "fu",
                    "red"),
                   ("plot_ke", "Kinetic energy E (fu mm)", "E", "fu mm", "blue"))
    _T_LABEL = f"t (s, 0 = now, last {WINDOW_S:g} s)"

    def _build_plots(self) -> None:
        """Scientific plots: numeric x axes (never uPlot's clock time), units and
        engineering factors in the labels (app/viewer/plots.py says why), data scaled to match."""
        gui = self.server.gui
        empty2 = (np.zeros(1), np.zeros(1))
        for attr, title, name, unit, colour in self._TIME_PLOTS:
            handle = gui.add_uplot(
                empty2, (viser.uplot.Series(label="t (s)"),
                         viser.uplot.Series(label=name, stroke=colour, width=2)),
                scales=self._scales(None, 1.0),
                axes=self._axes(self._T_LABEL, scaled_label(name, unit, 0)),
                title=title, aspect=PLOT_ASPECT, padding=PLOT_PADDING, legend={"show": False})
            setattr(self, attr, handle)
        self.plot_fd = gui.add_uplot(
            (np.zeros(1), np.zeros(1), np.zeros(1)),
            (viser.uplot.Series(label="displacement"),
             viser.uplot.Series(label="loading", stroke="green", width=2),
             viser.uplot.Series(label="unloading", stroke="orange", width=2, dash=(6.0, 4.0))),
            scales=self._scales(1.0, 1.0),
            axes=self._axes(scaled_label("displacement", "mm", 0), scaled_label("|f|", "fu", 0)),
            title="Loaded / dragged point: |f| vs displacement", aspect=PLOT_ASPECT, padding=PLOT_PADDING)

    @staticmethod
    def _scales(x_top: float | None, y_top: float) -> dict:
        """Fixed ranges from 0 (every plotted quantity is >= 0): viser's uPlot keeps a
        chart's first range on data updates, so the server sends each new one. x_top None:
        wall time, -WINDOW_S .. 0 s."""
        x = (-WINDOW_S, 0.0) if x_top is None else (0.0, x_top)
        return {"x": {"time": False, "range": x}, "y": {"range": (0.0, y_top)}}

    def _set_ranges(self, handle, key: str, x, y) -> None:
        """Re-send a chart's ranges when the data leaves them (:func:`axis_top`); x None:
        the wall-time axis."""
        x_old, y_old = self._tops.get(key, (None, None))
        x_top = None if x is None else axis_top(x, x_old)
        y_top = axis_top(y, y_old)
        if self._tops.get(key) != (x_top, y_top):
            self._tops[key] = (x_top, y_top)
            handle.scales = self._scales(x_top, y_top)

    @staticmethod
    def _axes(xlabel: str, ylabel: str) -> tuple:
        """Compact axes, so a chart in the panel's default width (~280 px) has a plot area
        ~110 px high: the y label (11 px, about 20 characters) fits along it and uPlot
        puts a y tick every >= 18 px (3 or more). uPlot's defaults (bold 12 px, 30 px
        label rows, a tick every >= 30 px) left 60 px: one or two ticks, a clipped label."""
        font = "11px system-ui, -apple-system, sans-serif"
        return (viser.uplot.Axis(label=xlabel, size=30, labelSize=16, font=font,
                                 labelFont=font),
                viser.uplot.Axis(label=ylabel, size=48, labelSize=16, space=18, font=font,
                                 labelFont=font))

    def _set_axes(self, handle, key: str, xlabel: str, ylabel: str) -> None:
        """Re-send a chart's axes only when a label changes (uPlot rebuilds the chart)."""
        if self._labels.get(key) != (xlabel, ylabel):
            self._labels[key] = (xlabel, ylabel)
            handle.axes = self._axes(xlabel, ylabel)

    def _set_data(self, handle, key: str, data: tuple, flat: bool = False) -> None:
        """Send a chart's data unless the chart would draw what it shows already: the same
        arrays again, or (``flat``: a time plot whose values are all 0 across its whole
        window) a flat line again. A tissue at rest then sends no plot 5 times a second."""
        last = self._drawn.get(key)
        if flat and last == "flat":
            return
        if isinstance(last, tuple) and len(last) == len(data) and \
                all(np.array_equal(a, b, equal_nan=True) for a, b in zip(last, data, strict=True)):
            return
        data = tuple(np.array(a, dtype=np.float64) for a in data)  # the chart's own copies
        self._drawn[key] = "flat" if flat else data
        put_gui_prop(handle, "data", data)

    def _update_plots(self, info, sim) -> None:
        now = time.monotonic()
        h = self._hist
        h.add(now, float(info.residual), float(info.kinetic_energy))
        key, particle, force = None, -1, 0.0
        loads = sim.loads()
        if info.drags:
            drag_id, drag = next(iter(info.drags.items()))
            key, force = ("drag", drag_id), float(np.linalg.norm(drag.force))
            particle = int(np.argmin(np.linalg.norm(info.positions - drag.anchor, axis=1)))
        elif loads:
            particle = int(loads[0]["particle"])
            key, force = ("load", particle), float(np.linalg.norm(loads[0]["force"]))
        h.track(now, key, particle, force, info.positions, info.rest_positions)

        t, residual, ke = h.series(now)
        xlabel = self._T_LABEL
        for (attr, _title, name, unit, _c), y in zip(self._TIME_PLOTS, (residual, ke),
                                                      strict=True):
            e = self._exp[attr] = engineering_exponent(y, self._exp.get(attr))
            handle = getattr(self, attr)
            self._set_axes(handle, attr, xlabel, scaled_label(name, unit, e))
            self._set_ranges(handle, attr, None, y / 10.0**e)
            full = len(t) > 0 and t[0] <= -WINDOW_S + 2 * PLOT_PERIOD_S
            self._set_data(handle, attr, (t, y / 10.0**e), flat=full and not y.any())
        x, up, down = h.fd.branches()
        ex = self._exp["fd_x"] = engineering_exponent(x, self._exp.get("fd_x"))
        ey = self._exp["fd_y"] = engineering_exponent(np.concatenate([up, down]),
                                                      self._exp.get("fd_y"))
        self._set_axes(self.plot_fd, "fd", scaled_label("displacement", "mm", ex),
                       scaled_label("|f|", "fu", ey))
        xs, ups, downs = x / 10.0**ex, up / 10.0**ey, down / 10.0**ey
        self._set_ranges(self.plot_fd, "fd", xs, np.concatenate([ups, downs]))
        self._set_data(self.plot_fd, "fd", (xs, ups, downs))
