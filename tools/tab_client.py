"""A websocket tab of a private-mode server, as a browser's page speaks to it: it learns its
own tissue (its scope and first vertices, its session id from the panel), drags it, and, like
a page with the display's evaluator, may play the beat of a tissue at rest itself
(:mod:`tissue_app.viewer.page_beat`). Used by ``tissue load --mode private``
(:mod:`tissue_tools.capacity`) and the tests."""

from __future__ import annotations

import asyncio
import math
import re
import time

import numpy as np
from viser._messages import GuiUpdateMessage

from tissue_app.viewer.page_beat import parse_call
from tissue_tools.viser_client import (
    LATTICE_NAME,
    MESH_NAME,
    ViewerClient,
    encode_client_message,
)

#: The panel's session label (tissue_app.server: ``**session** `<id>` (<mode>)``).
SESSION_LABEL = re.compile(r"session\W+((?:w\d{1,2}-)?[0-9a-f]{8}|default)\W")


def private_drag_message(phase: str, hit, pointer, owner: str, name: str = MESH_NAME) -> bytes:
    """A left-button drag on the client-scoped node ``name`` of scope ``owner`` (viser echoes
    the dragged variant's owner so the server dispatches to that client's scene only)."""
    from viser import _messages as vm

    msg = vm.SceneNodeDragMessage(
        phase=phase, name=name, instance_index=None,
        start_position=tuple(float(x) for x in np.asarray(hit).reshape(3)),
        start_screen_pos=(0.0, 0.0),
        end_position=tuple(float(x) for x in np.asarray(pointer).reshape(3)),
        end_screen_pos=(0.0, 0.0), button="left", modifier=None, owner=owner)
    return encode_client_message(msg)


class TabClient(ViewerClient):
    """A viewer client that knows its own tissue: ``owner`` (the scope id of the streamed
    mesh it was sent), ``vertices`` (V, 3) float32 of the first mesh it received, and
    ``session_id`` (from the panel's session label). Counts mesh updates and received bytes
    from ``t_count`` on (``counted``, ``bytes_counted``); ``drags`` False: it only watches."""

    def __init__(self, url: str, name: str = "client", page_beat: bool = False) -> None:
        super().__init__(url, decode=True, name=name)
        #: act as a page that plays the beat (tissue_app.viewer.page_beat): acknowledge it,
        #: and count the time the server leaves the tab to play it (``played_s``)
        self.page_beat = page_beat
        self.played_s = 0.0
        self.counted_s = 0.0  # the counted window's length, set at the end of a run
        self._play_from: float | None = None  # perf_counter() the current play began
        self.owner: str | None = None
        self.vertices: np.ndarray | None = None
        self.session_id: str | None = None
        self.full_notice = False
        self.markdown: list[str] = []  # the panel's markdown texts received (first 200 chars)
        self.t_count = math.inf
        self.counted = 0
        self.bytes_counted = 0  # websocket payload bytes received from t_count on
        self.drags = True  # False: the tab only watches
        self.first_update = math.inf  # perf_counter() of the first mesh update received

    def played_until(self, now: float) -> float:
        """Seconds of the counted window the page played the beat itself, up to ``now``."""
        extra = 0.0 if self._play_from is None else now - max(self._play_from, self.t_count)
        return self.played_s + max(0.0, extra)

    def _beat(self, msgs: list[dict], bufs) -> None:
        """What a page that plays the beat does with a frame: press a beat's hidden button,
        and note when a lattice hands the beat over (play id > 0) or takes it back."""
        for m in msgs:
            typ = m.get("type")
            if typ == "RunJavascriptMessage":
                cfg = parse_call(str(m.get("source", "")), "beat")
                if cfg is not None and cfg.get("ack"):
                    ack = GuiUpdateMessage(str(cfg["ack"]), {"value": True})
                    asyncio.ensure_future(self.send(encode_client_message(ack)))
            elif typ == "SceneNodeUpdateMessage" and m.get("name") == LATTICE_NAME:
                pts = (m.get("updates") or {}).get("points")
                if not (isinstance(pts, dict) and "__binary_index" in pts):
                    continue
                rows = np.frombuffer(bufs[int(pts["__binary_index"])], dtype="<f4")
                now = time.perf_counter()
                if rows[-2] > 0 and self._play_from is None:
                    self._play_from = now
                elif rows[-2] <= 0 and self._play_from is not None:
                    self.played_s = self.played_until(now)
                    self._play_from = None

    def _inspect(self, raw: bytes) -> None:
        before = self.mesh_updates
        super()._inspect(raw)
        if self.mesh_updates > before and self.first_update == math.inf:
            self.first_update = time.perf_counter()
        if time.perf_counter() >= self.t_count:
            self.counted += self.mesh_updates - before
            self.bytes_counted += len(raw)

    def _messages(self, msgs: list[dict], bufs) -> None:
        if self.page_beat:
            self._beat(msgs, bufs)
        if self.owner is not None and self.session_id is not None:
            return
        for m in msgs:
            typ = m.get("type")
            if typ == "MeshMessage" and m.get("name") == MESH_NAME and self.owner is None:
                self.owner = str(m.get("owner", ""))
                v = (m.get("props") or {}).get("vertices")
                if isinstance(v, dict) and "__binary_index" in v:
                    self.vertices = np.frombuffer(bufs[int(v["__binary_index"])],
                                                  dtype=v.get("dtype", "<f4")).reshape(-1, 3)
            elif typ in ("GuiMarkdownMessage", "GuiUpdateMessage"):
                # the content comes with the element, or (set a moment later) in an update
                src = m.get("props") if typ == "GuiMarkdownMessage" else m.get("updates")
                if not isinstance(src, dict) or "_markdown" not in src:
                    continue
                text = str(src["_markdown"])
                self.markdown.append(text[:200])
                found = SESSION_LABEL.search(text)
                if found:
                    self.session_id = found.group(1)
                elif "class is full" in text:
                    self.full_notice = True

    async def drag_own(self, phase: str, hit, pointer) -> None:
        await self.send(private_drag_message(phase, hit, pointer, self.owner or ""))
