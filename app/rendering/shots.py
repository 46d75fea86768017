"""Screenshots of scenes for people and test suites: ``tissue screenshot`` and
:class:`Screenshotter`, which keeps one server and one headless Chromium page for many shots.

    with Screenshotter("heart", 1280, 800) as s:
        s.shot("f10.png", frame=10)               # data frame 10, front view
        s.shot("f20_side.png", frame=20, view="side")

Where the time of one ``tissue screenshot`` goes (a fresh process; see
docs/viewer.md): Python imports, building the scene, starting the viewer, launching Chromium,
loading the viser client page, the scene's replay and the texture, then the read-back.
Here Chromium is launched while the scene builds and the viewer starts (another
thread), the page loads once, and every further shot only moves playback and the
camera: it waits until the page has drawn exactly the vertices of the requested frame
(a sample of them compared in the page) with the requested camera, then reads the
canvas back. Playback is paused and "follow" is off, so every frame is framed the same
way (on the patch at the frames asked for, or over its whole cycle; no GUI panel:
``panel_px = 0``).

Layering: shots -> server -> screenshot / browser (server never imports this module).
"""

from __future__ import annotations

import contextlib
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from tissue.data.files import write_file_bytes
from tissue.errors import ParameterError, TissueError
from tissue_app.rendering.chromium import (
    canvas_png,
    hide_overlays,
    launch_context,
    route_local_only,
    viewer_url,
    wait_for_scene_ready,
)

VIEWS = ("front", "top", "side")

#: Compare this many display vertices (evenly spaced) to know the page shows a frame.
_SAMPLE = 16

_SHOWS_JS = """
(a) => {
  const vm = window.__viserMutable;
  const root = vm && vm.nodeRefFromName && vm.nodeRefFromName[a.name];
  if (!root) return false;
  let mesh = null;
  root.traverse((o) => {
    if (mesh === null && o.isMesh && o.material && o.material.isMeshStandardMaterial) mesh = o;
  });
  if (mesh === null || !mesh.material.map || mesh.material.opacity < 1) return false;
  const pos = mesh.geometry.attributes.position.array;
  for (let k = 0; k < a.idx.length; k++) {
    for (let c = 0; c < 3; c++) {
      if (Math.abs(pos[3 * a.idx[k] + c] - a.xyz[3 * k + c]) > a.tol) return false;
    }
  }
  // then one more frame drawn with this state (the counter is read between frames)
  const info = window.__viserTestpoints && window.__viserTestpoints.rendererInfo;
  const frame = info ? info.render.frame : 0;
  const marks = (window.__tissueShotMarks = window.__tissueShotMarks || {});
  if (marks[a.token] === undefined) marks[a.token] = frame;
  if (typeof vm.requestRender === "function") vm.requestRender();
  return frame >= marks[a.token] + 1;
}
"""


def hold_pull(srv: Any, pose: Any, pull_px: float = 150.0, page_h: int = 800, *,
              frame: int = 120, drag_id: str = "pull", fov_deg: float = 50.0) -> None:
    """Pause ``srv`` (a started TissueServer) at data frame ``frame`` and hold a drag at
    the centre particle exactly as a ``pull_px`` mouse move to the right would make it
    on a page ``page_h`` px high seen from ``pose`` (a CameraPose, world coordinates):
    the pointer on the camera-facing plane through the grab point, the camera position
    for the lift. The README's pictures and the browser tests use it.

    The simulation's coordinates are the tissue's, which "follow the tissue" draws moved
    by ``-shift``: the eye is moved back by ``+shift``."""
    shift = srv.viewer.follower.shift.copy()
    eye, look = pose.position + shift, pose.look_at + shift
    fwd = (look - eye) / np.linalg.norm(look - eye)
    right = np.cross(fwd, pose.up)
    right /= np.linalg.norm(right)

    def grab(sim) -> None:
        sim.set_playback(playing=False, frame=frame)
        P, Q = sim.shape
        hit = sim.state.x[(P // 2) * Q + Q // 2].copy()
        depth = float((hit - eye) @ fwd)
        mm_per_px = 2.0 * depth * np.tan(np.radians(fov_deg / 2.0)) / page_h
        sim.begin_drag(drag_id, hit, target=hit + pull_px * mm_per_px * right, eye=eye)

    srv.loop.call(grab)


def _check_size(width: int, height: int) -> None:
    for name, val in (("width", width), ("height", height)):
        if isinstance(val, bool) or not isinstance(val, int) or not 64 <= val <= 4096:
            raise ParameterError(f"--{name} {val!r}: expected 64..4096 pixels")


class Screenshotter:
    """One server and one headless Chromium page that take many screenshots of a scene.

    Args:
        scene: a built-in scene name, a scene ``.toml`` or a data file.
        width, height: the PNG size in pixels (64..4096).
        base: the base surface on (True) or off.
        timeout: seconds for the start (page load and scene ready) and for each shot.

    Use as a context manager; :meth:`shot` renders one frame. Raises TissueError for a
    bad scene or size (a bad size before anything starts), FileNotFoundError when
    Chromium is missing, TimeoutError when the page does not show the scene.

    :attr:`timings` (seconds): ``import_server``, ``scene`` (build), ``server`` (viewer,
    GUI, front) run in one thread while ``browser`` (Chromium's launch, from the start)
    runs in this one; ``wait_server`` is what the browser then waited for the server;
    ``page_load`` (the viser client's files), ``page_client`` (its boot),
    ``page_mesh`` (the scene replay until the mesh node exists), ``page_texture``
    (until the texture is attached), ``page_drawn`` (one frame drawn with it);
    ``start`` (all of that); per shot ``shotK`` (all of it) and ``shotK_png`` (the
    read-back); ``close``.
    """

    def __init__(self, scene: str = "heart", width: int = 1280, height: int = 800, *,
                 base: bool = True, timeout: float = 90.0, frames: tuple[int, ...] = (),
                 view: str = "front") -> None:
        _check_size(width, height)
        if view not in VIEWS:
            raise ParameterError(f"--view {view!r}: expected front, top or side")
        self._check_frames = tuple(int(k) for k in frames)
        # the page opens on the first frame and view asked for: its first shot is a read-back
        self._shown = (self._check_frames[0] if self._check_frames else 0, view)
        self.scene, self.width, self.height = scene, int(width), int(height)
        self.base, self.timeout = bool(base), float(timeout)
        self.timings: dict[str, float] = {}
        self._stack: contextlib.ExitStack | None = None
        self._srv: Any = None
        self._page: Any = None
        self._n = 0

    # ---------------------------------------------------------------- lifecycle
    def _prepare(self) -> Any:
        """Build the scene and start its server (the screenshot-server thread): every
        phase's seconds go to :attr:`timings`. Returns the running TissueServer."""
        t = time.perf_counter()
        from tissue_app.server import TissueServer, free_port

        self.timings["import_server"] = (t1 := time.perf_counter()) - t
        srv = TissueServer(self.scene, port=free_port("127.0.0.1", 8090))
        try:
            srv.prepare()  # a bad scene fails here (the browser launch is then cut short)
            nf = len(srv.loop.simulation.frames)
            for k in self._check_frames:
                if not 0 <= k < nf:
                    raise ParameterError(f"--frame {k}: expected 0..{nf - 1} ({nf} frames)")
            base, first = self.base, self._shown[0]

            def hold(sim) -> None:
                sim.set_playback(playing=False, frame=first)
                sim.update_params({"geometry": {"base_surface": {"enabled": base}}})

            srv.loop.call(hold)  # not started yet: runs inline
            self.timings["scene"] = (t2 := time.perf_counter()) - t1
            srv.start()
            srv.viewer.panel_px = 0.0  # the canvas alone: framed without the GUI panel
            srv.viewer.set_follow(False)
            if self._check_frames:  # framed on the frames asked for: one frame is centred
                shots = self._check_frames
                srv.viewer.set_extent(srv.loop.call(lambda sim: sim.cycle_points(frames=shots)))
            srv.viewer.set_view(self._shown[1])
            self.timings["server"] = time.perf_counter() - t2
        except BaseException:
            srv.stop()
            raise
        return srv

    def __enter__(self) -> Screenshotter:
        t0 = time.perf_counter()
        result: list[Any] = []
        errors: list[BaseException] = []

        def prepare() -> None:
            try:
                result.append(self._prepare())
            except BaseException as exc:  # noqa: BLE001 - re-raised in the caller
                errors.append(exc)

        # Chromium launches in this thread (Playwright's sync API stays in the thread that
        # started it) while another one imports the server, builds the scene and starts it.
        starter = threading.Thread(target=prepare, name="screenshot-server", daemon=True)
        starter.start()
        stack = contextlib.ExitStack()
        try:
            stack.callback(self._stop_server, starter)
            ctx = stack.enter_context(launch_context(self.width, self.height))
            self.timings["browser"] = time.perf_counter() - t0
            starter.join()
            if errors:
                raise errors[0]
            srv = self._srv = result[0]
            self.timings["wait_server"] = (t1 := time.perf_counter()) - t0 - self.timings["browser"]
            pose = self._pose(self._shown[1])
            ctx.add_cookies(srv.browser_cookies())
            page = ctx.new_page()
            page.set_viewport_size({"width": self.width, "height": self.height})
            page.route("**/*", route_local_only)
            page.goto(viewer_url(srv.viewer_url, **pose.url_params()), wait_until="load",
                      timeout=self.timeout * 1000.0)
            self.timings["page_load"] = time.perf_counter() - t1
            hide_overlays(page)
            stages: dict[str, float] = {}
            wait_for_scene_ready(page, self.timeout, stages=stages)
            self.timings.update({f"page_{k}": v for k, v in stages.items()})
            self.timings["start"] = time.perf_counter() - t0
            self._page = page
        except BaseException:
            stack.close()
            raise
        self._stack = stack
        return self

    def _stop_server(self, starter: threading.Thread) -> None:
        starter.join(30)
        if self._srv is not None:
            self._srv.stop()
            self._srv = None

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Close the page, the browser and the server (idempotent)."""
        stack, self._stack = self._stack, None
        self._page = None
        if stack is not None:
            t = time.perf_counter()
            stack.close()
            self.timings["close"] = time.perf_counter() - t

    # ---------------------------------------------------------------- shots
    def _pose(self, view: str):
        return self._srv.viewer.camera_pose(view, page=(self.width, self.height), panel_px=0.0)

    def _wait_camera(self, clients: list, eye: np.ndarray, t0: float) -> None:
        """Until every client reports the camera at ``eye`` (3,) (viser world coordinates)."""
        tol = 1e-4 * max(1.0, float(np.linalg.norm(eye)))
        while time.perf_counter() - t0 < self.timeout:
            if all(np.linalg.norm(np.asarray(c.camera.position) - eye) < tol for c in clients):
                return
            time.sleep(0.02)
        raise TimeoutError(f"the page's camera did not move within {self.timeout:.0f} s")

    def shot(self, out: str | Path | None = None, *, frame: int | None = None,
             view: str = "front") -> bytes:
        """Render data frame ``frame`` (None: the current one) from ``view`` (front / top /
        side); write the PNG to ``out`` (if given) and return its bytes.

        The canvas only (what WebGL drew: no GUI, no notification over the tissue)."""
        if self._page is None:
            raise TissueError("Screenshotter: not started (use it as a context manager)")
        if view not in VIEWS:
            raise ParameterError(f"--view {view!r}: expected front, top or side")
        t0 = time.perf_counter()
        want = (self._shown[0] if frame is None else int(frame), view)
        if want != self._shown:
            self._show(*want, t0)
            self._shown = want
        t1 = time.perf_counter()
        png = canvas_png(self._page)
        self.timings[f"shot{self._n + 1}_png"] = time.perf_counter() - t1
        if out is not None:
            path = Path(out)
            path.parent.mkdir(parents=True, exist_ok=True)
            write_file_bytes(path, png)
        self._n += 1
        self.timings[f"shot{self._n}"] = time.perf_counter() - t0
        return png

    def _show(self, frame: int, view: str, t0: float) -> None:
        """Move playback to ``frame`` and the camera to ``view``; return once the page has
        drawn that frame's vertices from that camera (one frame after they are in place)."""
        session, viewer = self._srv.loop, self._srv.viewer
        session.call(lambda sim: sim.set_playback(playing=False, frame=frame))
        verts = session.call(lambda sim: sim.vertices()).astype(np.float32)
        if view != self._shown[1]:
            pose = self._pose(view)
            clients = list(self._srv.viser.get_clients().values())
            for client in clients:
                with client.atomic():
                    client.camera.up_direction = pose.up
                    client.camera.position = pose.position
                    client.camera.look_at = pose.look_at
            self._wait_camera(clients, pose.position, t0)
        idx = np.linspace(0, len(verts) - 1, _SAMPLE).astype(int)
        # float32 vertices as sent; the page's buffer holds them exactly, bar the follow
        # frame (off here) - compare loosely in data units.
        tol = 1e-4 * float(np.ptp(verts, axis=0).max() or 1.0)
        from playwright.sync_api import TimeoutError as PlaywrightTimeout

        try:
            self._page.wait_for_function(
                _SHOWS_JS, arg={"name": viewer.name, "idx": idx.tolist(),
                                "xyz": verts[idx].reshape(-1).tolist(), "tol": tol,
                                "token": f"shot-{self._n}-{frame}-{view}"},
                timeout=self.timeout * 1000.0, polling=50)
        except PlaywrightTimeout as exc:
            raise TimeoutError(f"the page did not show frame {frame} ({view}) within "
                               f"{self.timeout:.0f} s") from exc


def frame_paths(out: str | Path, frames: list[int]) -> list[Path]:
    """``F.png`` and frames [10, 20] -> ``F_10.png``, ``F_20.png`` (one frame: ``F.png``)."""
    p = Path(out)
    if len(frames) == 1:
        return [p]
    return [p.with_name(f"{p.stem}_{k}{p.suffix}") for k in frames]


def screenshot_scene(
    scene: str,
    out_path: str | Path,
    width: int = 1280,
    height: int = 800,
    *,
    frame: int = 0,
    frames: list[int] | None = None,
    view: str = "front",
    base: bool = True,
    timeout: float = 90.0,
    timings: dict[str, float] | None = None,
) -> list[Path]:
    """``tissue screenshot``: render a scene at data frame ``frame`` (or each of
    ``frames``, written as ``OUT_K.png``) in headless Chromium from ``view``.

    The canvas only (texture visible, nothing drawn over the tissue). Raises
    TissueError for a bad scene, size, view, frame or output path before anything
    starts. Returns the files written; ``timings`` (a dict) receives
    :attr:`Screenshotter.timings`."""
    _check_size(width, height)
    if view not in VIEWS:
        raise ParameterError(f"--view {view!r}: expected front, top or side")
    out = Path(out_path)
    if out.suffix.lower() != ".png":
        raise ParameterError(f"--out {out}: expected a .png file")
    if not out.parent.exists():
        raise ParameterError(f"--out {out}: directory {out.parent} does not exist")
    ks = [int(frame)] if frames is None else [int(k) for k in frames]
    if not ks:
        raise ParameterError("--frames: expected at least one frame")
    paths = frame_paths(out, ks)
    with Screenshotter(scene, width, height, base=base, timeout=timeout, frames=ks,
                       view=view) as shots:
        for k, path in zip(ks, paths, strict=True):
            shots.shot(path, frame=k, view=view)
    if timings is not None:
        timings.update(shots.timings)
    return paths


__all__ = ["Screenshotter", "frame_paths", "screenshot_scene"]
