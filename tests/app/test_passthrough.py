"""The front's raw relay of viser's websocket frames: frame boundaries, refusals, the handshake."""

from __future__ import annotations

import asyncio
import os

import pytest
from websockets.frames import Frame, Opcode
from websockets.server import ServerProtocol

from tissue_app.web import passthrough


def server_frame(opcode: Opcode, payload: bytes, fin: bool = True) -> bytes:
    return Frame(opcode, payload, fin=fin).serialize(mask=False)


def _frames(data: bytes) -> list[Frame]:
    """The frames a server reads from ``data``, a client's bytes (unmasking them)."""
    from websockets.streams import StreamReader

    reader = StreamReader()
    reader.feed_data(data)
    reader.feed_eof()
    out = []
    while reader.buffer:
        parse = Frame.parse(reader.read_exact, mask=True)
        try:
            next(parse)
        except StopIteration as done:
            out.append(done.value)
        else:
            raise AssertionError("an incomplete frame")
    return out


@pytest.mark.parametrize("size", [0, 1, 125, 126, 4000, 65535, 65536, 200_000])
def test_every_length_header_is_cut_at_the_frame_boundary(size):
    """7-bit, 16-bit (126) and 64-bit (127) lengths; the output is the input byte for byte."""
    payload = os.urandom(size)
    frames = server_frame(Opcode.BINARY, payload) + server_frame(Opcode.TEXT, b"hello")
    data, controls = passthrough.FrameSplitter().feed(frames)
    assert data == frames
    assert controls == []


def test_partial_frames_wait_for_the_rest_fed_a_byte_at_a_time():
    a = server_frame(Opcode.BINARY, os.urandom(70_000))
    b = server_frame(Opcode.BINARY, b"x" * 300)
    stream = a + b
    splitter = passthrough.FrameSplitter()
    outputs = [splitter.feed(stream[k:k + 1])[0] for k in range(len(stream))]
    whole = [o for o in outputs if o]
    assert whole == [a, b]  # each released once, at its last byte
    assert outputs[len(a) - 1] == a
    assert outputs[-1] == b


def test_control_frames_are_taken_out_and_data_around_them_kept():
    d1 = server_frame(Opcode.BINARY, b"one")
    d2 = server_frame(Opcode.BINARY, b"two")
    ping = server_frame(Opcode.PING, b"p1")
    close = server_frame(Opcode.CLOSE, b"\x03\xe8")
    data, controls = passthrough.FrameSplitter().feed(d1 + ping + d2 + close)
    assert data == d1 + d2
    assert controls == [(int(Opcode.PING), b"p1"), (int(Opcode.CLOSE), b"\x03\xe8")]


def test_fragmented_data_frames_pass_as_they_are():
    first = server_frame(Opcode.BINARY, b"ab", fin=False)
    rest = server_frame(Opcode.CONT, b"cd", fin=True)
    data, _ = passthrough.FrameSplitter().feed(first + rest)
    assert data == first + rest


@pytest.mark.parametrize("bad, words", [
    (Frame(Opcode.BINARY, b"x").serialize(mask=True), "masked"),
    (bytes([0x80 | 0x40 | 0x2, 1]) + b"x", "compressed"),  # RSV1: permessage-deflate
    (bytes([0x89, 126]) + (126).to_bytes(2, "big") + b"x" * 126, "control"),  # a long ping
    (bytes([0x09, 1]) + b"x", "control"),  # a ping without FIN
])
def test_what_a_server_never_sends_is_a_protocol_error(bad, words):
    with pytest.raises(passthrough.ProtocolError, match=words):
        passthrough.FrameSplitter().feed(bad)


def test_a_frame_over_the_limit_is_refused_from_its_header_alone():
    splitter = passthrough.FrameSplitter(max_frame=1000)
    header = bytes([0x82, 127]) + (10**9).to_bytes(8, "big")  # a 1 GB frame announced
    with pytest.raises(passthrough.ProtocolError, match="1000000000-byte"):
        splitter.feed(header)
    ok = passthrough.FrameSplitter(max_frame=1000)
    assert ok.feed(server_frame(Opcode.BINARY, b"y" * 1000))[0]


def test_client_frames_are_masked_and_decode_to_the_message():
    for message, opcode in ((b"\x00\x01binary", Opcode.BINARY), ("text é", Opcode.TEXT)):
        raw = passthrough.client_frame(message)
        assert raw[1] & 0x80, "a client's frame must be masked"
        (frame,) = _frames(raw)
        assert frame.opcode is opcode
        expected = message.encode() if isinstance(message, str) else message
        assert frame.data == expected
    (pong,) = _frames(passthrough.pong(b"ping-7"))
    assert pong.opcode is Opcode.PONG and pong.data == b"ping-7"


async def _serve(handler_answer: bytes | None):
    """A raw TCP server answering one websocket handshake with ``handler_answer`` (None: a
    real websockets handshake accept), then sending one binary frame and a ping."""
    seen: dict = {}

    async def handle(reader, writer):
        head = await reader.readuntil(b"\r\n\r\n")
        seen["request"] = head
        if handler_answer is None:
            server = ServerProtocol(subprotocols=["viser-v1"])
            server.receive_data(head)
            (request,) = server.events_received()
            server.send_response(server.accept(request))
            writer.write(b"".join(server.data_to_send()))
            writer.write(server_frame(Opcode.BINARY, b"frame-1"))
            writer.write(server_frame(Opcode.PING, b"are-you-there"))
            await writer.drain()
            seen["after"] = await reader.read(1024)
        else:
            writer.write(handler_answer)
            await writer.drain()
        writer.close()

    server = await asyncio.start_server(handle, "127.0.0.1", 0)
    return server, server.sockets[0].getsockname()[1], seen


def test_open_upstream_shakes_hands_offers_no_extension_and_relays():
    async def main():
        server, port, seen = await _serve(None)
        async with server:
            reader, writer = await passthrough.open_upstream(
                f"ws://127.0.0.1:{port}/", {"X-Tissue-Owner": "abc"}, "viser-v1")
            data, controls = passthrough.FrameSplitter().feed(await reader.read(4096))
            assert data == server_frame(Opcode.BINARY, b"frame-1")
            assert controls == [(int(Opcode.PING), b"are-you-there")]
            writer.write(passthrough.pong(controls[0][1]))
            await writer.drain()
            for _ in range(100):
                if "after" in seen:
                    break
                await asyncio.sleep(0.02)
            writer.close()
        request = seen["request"].decode().lower()
        assert "x-tissue-owner: abc" in request
        assert "sec-websocket-protocol: viser-v1" in request
        assert "sec-websocket-extensions" not in request  # so viser's frames stay uncompressed
        (pong,) = _frames(seen["after"])
        assert pong.opcode is Opcode.PONG and pong.data == b"are-you-there"

    asyncio.run(main())


@pytest.mark.parametrize("answer, words", [
    (b"HTTP/1.1 403 Forbidden\r\ncontent-length: 0\r\n\r\n", "refused"),
    (b"HTTP/1.1 200 OK\r\n", "no websocket handshake answer"),   # closes before the head ends
    (b"HTTP/1.1 101 Switching\r\n" + b"x-pad: " + b"y" * (passthrough.MAX_HEAD + 10), "no websocket"),
])
def test_open_upstream_refuses_what_is_not_a_websocket_accept(answer, words):
    async def main():
        server, port, _ = await _serve(answer)
        async with server:
            with pytest.raises(passthrough.ProtocolError, match=words):
                await passthrough.open_upstream(f"ws://127.0.0.1:{port}/", {}, None)

    asyncio.run(main())


def test_open_upstream_gives_up_on_a_server_that_never_answers():
    async def main():
        async def silent(reader, writer):
            await asyncio.sleep(5)

        server = await asyncio.start_server(silent, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        async with server:
            with pytest.raises(TimeoutError):
                await passthrough.open_upstream(f"ws://127.0.0.1:{port}/", {}, None, timeout=0.3)

    asyncio.run(main())
