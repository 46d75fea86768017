"""A websocket viewer client speaking viser 1.1.1's protocol (no rendering), for ``tissue load``,
``tissue soak`` and the reliability tests.

It offers the ``viser-v<version>`` subprotocol, sends one camera message (after which viser
counts it as connected), reads every frame the server streams and counts messages and bytes;
with ``decode=True`` it also decodes viser's hybrid wire format (zstd-compressed msgpack + raw
arrays, private to viser: pinned with it), counts mesh vertex updates and NaN / inf numbers.
Positions are in data units (mm for the sample).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from tissue_app.viewer import MESH_NAME, ROOT_NAME
from tissue_app.viewer.surface_stream import lattice_name

LATTICE_NAME = lattice_name(MESH_NAME)

GAP_REPORT_S = 0.5  # waits longer than this are listed (with their time) in the report


# ----------------------------------------------------------------------- viser wire format
def viser_subprotocol() -> str:
    """The websocket subprotocol a viser client of this server's version offers."""
    import viser

    return f"viser-v{viser.__version__}"


def encode_client_message(message: Any) -> bytes:
    """A client -> server viser message (a ``viser._messages.Message``) as plain msgpack."""
    import msgspec

    return msgspec.msgpack.encode(message.as_serializable_dict())


def camera_message(position=(0.0, 0.0, 150.0), look_at=(0.0, 0.0, 0.0)) -> bytes:
    """The camera report a browser sends first; viser counts a client as connected after it."""
    from viser import _messages as vm

    msg = vm.ViewerCameraMessage(
        wxyz=(1.0, 0.0, 0.0, 0.0), position=tuple(map(float, position)), fov=0.9, near=0.01,
        far=10_000.0, image_height=480, image_width=640, look_at=tuple(map(float, look_at)),
        up_direction=(0.0, 1.0, 0.0))
    return encode_client_message(msg)


def drag_message(phase: str, hit, pointer, name: str = MESH_NAME) -> bytes:
    """A left-button drag message on scene node ``name``, as a browser sends it.

    phase "start" | "update" | "end"; hit (3,) world point on the surface
    (viser's ``start_position``), pointer (3,) the pointer on the drag plane
    (``end_position``), data units (mm for the sample)."""
    from viser import _messages as vm

    msg = vm.SceneNodeDragMessage(
        phase=phase, name=name, instance_index=None,
        start_position=tuple(float(x) for x in np.asarray(hit).reshape(3)),
        start_screen_pos=(0.0, 0.0),
        end_position=tuple(float(x) for x in np.asarray(pointer).reshape(3)),
        end_screen_pos=(0.0, 0.0), button="left", modifier=None)
    return encode_client_message(msg)


def decode_frame(raw: bytes) -> tuple[list[dict], list[memoryview]]:
    """Split one server -> client websocket frame into (messages, binary buffers).

    Layout (viser 1.1.1): [8 B msgpack length][8 B compressed length][zstd
    msgpack {"messages", "binaryBufferLengths", ...}][each buffer 8-byte
    aligned]. Arrays inside messages are placeholders ``{"__binary_index": i,
    "dtype": "<f4"}`` pointing into the buffers."""
    import msgspec
    import zstandard

    inner_len = int.from_bytes(raw[0:8], "little")
    clen = int.from_bytes(raw[8:16], "little")
    inner = msgspec.msgpack.decode(
        zstandard.ZstdDecompressor().decompress(raw[16:16 + clen], max_output_size=inner_len))
    off = 16 + clen
    view = memoryview(raw)
    bufs = []
    for n in inner.get("binaryBufferLengths", ()):
        off += (8 - off % 8) % 8
        bufs.append(view[off:off + n])
        off += n
    return list(inner.get("messages", ())), bufs


def count_nonfinite(obj: Any, buffers: Sequence[memoryview]) -> int:
    """Number of NaN / inf values in a decoded message (numbers and float arrays)."""
    if isinstance(obj, float):
        return 0 if math.isfinite(obj) else 1
    if isinstance(obj, dict):
        if "__binary_index" in obj:
            dtype = np.dtype(obj.get("dtype", "u1"))
            if dtype.kind != "f":
                return 0
            arr = np.frombuffer(buffers[int(obj["__binary_index"])], dtype=dtype)
            return int(arr.size - np.count_nonzero(np.isfinite(arr)))
        return sum(count_nonfinite(v, buffers) for v in obj.values())
    if isinstance(obj, list | tuple):
        return sum(count_nonfinite(v, buffers) for v in obj)
    return 0


# ----------------------------------------------------------------------- viewer client
class ViewerClient:
    """One websocket viewer client (no rendering): connects, reads and counts.

    ``decode=True`` decodes every frame: ``mesh_updates`` counts surface updates (the
    vertices of :data:`MESH_NAME`, or the lattice of :data:`LATTICE_NAME` the page evaluates
    them from), ``nonfinite`` counts NaN / inf numbers received,
    ``types`` counts message types. ``gaps_max_s`` is the longest wait between
    two frames once streaming started."""

    def __init__(self, url: str, *, decode: bool = False, name: str = "client") -> None:
        self.url = url.replace("http://", "ws://").replace("https://", "wss://")
        self.decode = decode
        self.name = name
        self.ws: Any = None
        self.messages = 0
        self.bytes = 0
        self.mesh_updates = 0
        self.nonfinite = 0
        self.types: dict[str, int] = {}
        self.theme: dict | None = None
        self.root_position = np.zeros(3)  # the ROOT_NAME frame's position, as last sent
        self.errors: list[str] = []
        self.closed_by_server = False
        self.gap_max_s = 0.0
        self.gaps: list[tuple[float, float]] = []  # (unix time at the end, gap s) > GAP_REPORT_S
        self._last = 0.0
        self._task: asyncio.Task | None = None

    async def connect(self, timeout: float = 15.0, origin: str | None = None,
                      token: str | None = None, headers: dict[str, str] | None = None) -> None:
        """Open the websocket (``origin``: an Origin header to send; ``token``: the
        server's token, sent as ``Authorization: Bearer``; ``headers``: more, e.g. a
        balancer's routing cookie) and send the camera message."""
        import websockets

        headers = {**({"Origin": origin} if origin else {}), **(headers or {})}
        if token:
            headers["Authorization"] = f"Bearer {token}"
        self.ws = await asyncio.wait_for(websockets.connect(
            self.url, subprotocols=[viser_subprotocol()], max_size=None, open_timeout=timeout,
            additional_headers=headers or None, ping_interval=None), timeout)
        await self.ws.send(camera_message())
        self._last = time.perf_counter()
        self._task = asyncio.ensure_future(self._read())

    async def _read(self) -> None:
        import websockets

        try:
            async for raw in self.ws:
                now = time.perf_counter()
                if self.messages:
                    gap = now - self._last
                    self.gap_max_s = max(self.gap_max_s, gap)
                    if gap > GAP_REPORT_S and len(self.gaps) < 100:
                        self.gaps.append((round(time.time(), 2), round(gap, 3)))
                self._last = now
                self.messages += 1
                self.bytes += len(raw)
                if self.decode:
                    self._inspect(raw)
            self.closed_by_server = True
        except websockets.ConnectionClosed:
            self.closed_by_server = True
        except asyncio.CancelledError:
            raise
        except Exception as exc:  # noqa: BLE001 - reported in the load report
            self.errors.append(f"{self.name}: {type(exc).__name__}: {exc}")

    def _inspect(self, raw: bytes) -> None:
        try:
            msgs, bufs = decode_frame(raw)
        except Exception as exc:  # noqa: BLE001 - a frame we cannot decode is an error
            self.errors.append(f"{self.name}: undecodable frame: {exc}")
            return
        for m in msgs:
            typ = str(m.get("type"))
            self.types[typ] = self.types.get(typ, 0) + 1
            if typ == "SceneNodeUpdateMessage" and (
                    (m.get("name") == MESH_NAME and "vertices" in (m.get("updates") or {}))
                    or (m.get("name") == LATTICE_NAME and "points" in (m.get("updates") or {}))):
                self.mesh_updates += 1  # a new surface: its vertices, or the lattice they come from
            elif typ == "ThemeConfigurationMessage":
                self.theme = m
            elif typ == "SetPositionMessage" and m.get("name") == ROOT_NAME:
                self.root_position = np.asarray(m["position"], dtype=float).reshape(3)
            self.nonfinite += count_nonfinite(m, bufs)
        self._messages(msgs, bufs)

    def _messages(self, msgs: list[dict], bufs: Sequence[memoryview]) -> None:
        """A decoded frame's messages and binary buffers, after the counts (a subclass reads
        more of them here without decoding the frame again)."""

    async def send(self, data: bytes) -> None:
        await self.ws.send(data)

    async def drag(self, phase: str, hit, pointer) -> None:
        await self.send(drag_message(phase, hit, pointer))

    def world(self, point) -> np.ndarray:
        """A point (3,) in the tissue's coordinates (``/api/state``) -> the world point a
        browser's pointer reports on it: the tissue is drawn under the ROOT_NAME frame,
        which "follow the tissue" moves (needs ``decode=True`` to hear it move)."""
        return np.asarray(point, dtype=float).reshape(3) + self.root_position

    def stalled_for(self) -> float:
        """Seconds since the last frame."""
        return time.perf_counter() - self._last

    async def close(self, abrupt: bool = False) -> None:
        """Close politely, or ``abrupt=True``: drop the TCP connection without a close
        frame (what a crashed or killed browser does)."""
        if self.ws is None:
            return
        if abrupt:
            self.ws.transport.abort()
        else:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self.ws.close(), 5.0)
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._task
        self.ws = None
