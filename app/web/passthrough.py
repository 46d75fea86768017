"""viser's websocket frames passed to the browser as they are, without decoding them.

The front checks a viewer's handshake, then only relays: viser's frames (server frames:
unmasked, uncompressed since the front offers no extension) are valid frames for the browser
byte for byte. So the front reads viser's stream as raw bytes, finds the frame boundaries
(:class:`FrameSplitter`) and writes whole data frames to the browser's transport
(:class:`RawFrames`, the ASGI extension :data:`EXTENSION` of the front's websocket protocol,
:mod:`tissue_app.web.connections`), instead of parsing every message into an object and
framing it again (~0.2 ms a message at 30 tabs, the front's share of a server's CPU).

Control frames stay on their own hop: viser's pings are answered here (masked pongs up);
the browser's pings and the close handshake are uvicorn's, on the browser side.

Bounds: a data frame is forwarded once whole, so one frame is buffered at most, of at most
:data:`MAX_FRAME` bytes (viser's own message limit: 50 MiB); larger is a protocol error.
"""

from __future__ import annotations

import asyncio
from typing import Protocol
from urllib.parse import urlsplit

from websockets.client import ClientProtocol
from websockets.frames import Frame, Opcode
from websockets.protocol import State
from websockets.uri import parse_uri

#: the ASGI scope extension (``scope["extensions"][EXTENSION]``) of the front's websocket
#: protocol: a :class:`RawFrames`
EXTENSION = "tissue.raw_frames"
#: largest frame accepted from viser (bytes): viser's own ``max_size``
MAX_FRAME = 50 * 1024 * 1024
#: largest handshake response head from viser (bytes); also the reader's buffer limit
MAX_HEAD = 64 * 1024
_CONTROL_MAX = 125  # RFC 6455: a control frame's payload


class RawFrames(Protocol):
    """The browser side of a relayed connection, after the handshake (uvicorn's protocol)."""

    writable: asyncio.Event  # set while the transport's write buffer is below its high mark

    def send_frames(self, data: bytes) -> bool:
        """Write whole frames; False when the browser's connection is gone."""


class ProtocolError(ValueError):
    """viser's stream is not what a websocket server sends (masked, compressed, too big)."""


class FrameSplitter:
    """Cuts a server's websocket byte stream into frames.

    :meth:`feed` takes the next bytes and returns ``(data, controls)``: ``data`` the complete
    data frames among them (headers included, ready to write as they are), ``controls``
    ``(opcode, payload)`` of the control frames. A partial frame waits for the next bytes."""

    def __init__(self, max_frame: int = MAX_FRAME) -> None:
        self._buf = bytearray()
        self._max = int(max_frame)

    def feed(self, chunk: bytes) -> tuple[bytes, list[tuple[int, bytes]]]:
        buf = self._buf
        buf += chunk
        out: list[bytes] = []
        controls: list[tuple[int, bytes]] = []
        pos, end = 0, len(buf)
        while end - pos >= 2:
            b0, b1 = buf[pos], buf[pos + 1]
            if b1 & 0x80 or b0 & 0x70:
                raise ProtocolError("a masked or compressed frame from the server")
            size, head = b1 & 0x7F, 2
            if size == 126:
                if end - pos < 4:
                    break
                size, head = int.from_bytes(buf[pos + 2:pos + 4], "big"), 4
            elif size == 127:
                if end - pos < 10:
                    break
                size, head = int.from_bytes(buf[pos + 2:pos + 10], "big"), 10
            if size > self._max:
                raise ProtocolError(f"a {size}-byte frame (at most {self._max})")
            stop = pos + head + size
            if stop > end:
                break
            opcode = b0 & 0x0F
            if opcode & 0x08:
                if size > _CONTROL_MAX or not b0 & 0x80:
                    raise ProtocolError("a control frame over 125 bytes or fragmented")
                controls.append((opcode, bytes(buf[pos + head:stop])))
            else:
                out.append(bytes(buf[pos:stop]))
            pos = stop
        del buf[:pos]
        return b"".join(out), controls


def pong(payload: bytes) -> bytes:
    """A client's (masked) pong frame answering a ping of ``payload``."""
    return Frame(Opcode.PONG, payload).serialize(mask=True)


def client_frame(data: bytes | str) -> bytes:
    """A client's (masked) message frame: binary for bytes, text for str."""
    if isinstance(data, str):
        return Frame(Opcode.TEXT, data.encode("utf-8")).serialize(mask=True)
    return Frame(Opcode.BINARY, data).serialize(mask=True)


async def open_upstream(url: str, headers: dict[str, str], subprotocol: str | None,
                        timeout: float = 10.0) -> tuple[asyncio.StreamReader, asyncio.StreamWriter]:
    """Connect to the websocket server at ``url`` (ws://host:port/...) with ``headers``,
    offering ``subprotocol`` and no extension, and check its handshake answer; returns the
    raw streams after the handshake (the reader buffers at most ~2 ``MAX_HEAD`` before the
    socket's reading pauses: the server then waits). Raises OSError, TimeoutError or
    ProtocolError."""
    parts = urlsplit(url)
    client = ClientProtocol(parse_uri(url), subprotocols=[subprotocol] if subprotocol else None)
    request = client.connect()
    for name, value in headers.items():
        request.headers[name] = value
    client.send_request(request)
    async with asyncio.timeout(timeout):
        reader, writer = await asyncio.open_connection(parts.hostname, parts.port, limit=MAX_HEAD)
        try:
            writer.write(b"".join(client.data_to_send()))
            head = await reader.readuntil(b"\r\n\r\n")
        except (asyncio.LimitOverrunError, asyncio.IncompleteReadError) as exc:
            writer.transport.abort()
            raise ProtocolError(f"no websocket handshake answer from {url}") from exc
    client.receive_data(head)
    client.events_received()
    if client.state is not State.OPEN:
        writer.transport.abort()
        raise ProtocolError(f"websocket handshake refused by {url}: {client.handshake_exc}")
    return reader, writer
