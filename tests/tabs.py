"""A websocket tab client for tests that keeps what the viewer's panel sent it, and a direct
connection to a viser port that the front should be the only way into."""

from __future__ import annotations

import asyncio
import contextlib

import websockets

from tissue_tools.capacity import TabClient
from tissue_tools.viser_client import ViewerClient, decode_frame


async def bypass_front(port: int, headers: dict[str, str] | None = None) -> tuple[int, bool]:
    """Connect straight to viser's loopback ``port`` (not through the front) with ``headers``
    and try a drag; (messages viser sent, whether it closed the connection) a second later."""
    c = ViewerClient(f"http://127.0.0.1:{port}/", decode=True)
    with contextlib.suppress(websockets.ConnectionClosed):  # closed at once: either call
        await c.connect(headers=headers)
        await c.drag("start", [0, 0, 0], [0, 0, 5])
    await asyncio.sleep(1.0)
    closed = c.closed_by_server or c.ws is None or c.ws.close_code is not None
    await c.close()
    return c.messages, closed


class RecordingTab(TabClient):
    """A tab client that keeps the markdown texts, buttons and sliders it is sent."""

    def __init__(self, url: str) -> None:
        super().__init__(url)
        self.texts: list[str] = []
        self.buttons: dict[str, str] = {}  # label -> uuid
        self.sliders: list[tuple[str, str]] = []  # (label, uuid) in the order sent
        self.values: dict[str, object] = {}  # uuid -> the last value the server set

    def _inspect(self, raw: bytes) -> None:
        super()._inspect(raw)
        for m in decode_frame(raw)[0]:
            props = m.get("props") or {}
            if m.get("type") == "GuiMarkdownMessage":
                self.texts.append(str(props.get("_markdown", "")))
            elif m.get("type") == "GuiButtonMessage":
                self.buttons[str(props.get("label"))] = m["uuid"]
            elif m.get("type") == "GuiSliderMessage":
                self.sliders.append((str(props.get("label")), m["uuid"]))
                self.values[m["uuid"]] = m.get("value")
            elif m.get("type") == "GuiUpdateMessage" and "value" in (m.get("updates") or {}):
                self.values[m["uuid"]] = m["updates"]["value"]
