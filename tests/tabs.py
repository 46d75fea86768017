"""A websocket tab client for tests that keeps what the viewer's panel sent it."""

from __future__ import annotations

from tissue_tools.capacity import TabClient
from tissue_tools.viser_client import decode_frame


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
