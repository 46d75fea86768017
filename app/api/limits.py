"""Request limits of the REST API (issue 11): the body size (413) and the long-step queue (429).

:class:`BodySizeLimit` is a plain ASGI middleware: it refuses a declared
``Content-Length`` over the limit before reading anything, and counts the bytes
of a chunked body as they arrive, answering 413 as soon as the count passes
the limit (the handler sees a client that went away; its answer is dropped). Being ASGI, it works the same
when the API is mounted inside another app (the viewer's front).

:class:`StepQueue` bounds the ``POST /api/step`` calls in progress: beyond
``limit`` a call is refused with 429 at once instead of waiting (long steps never
pile up, and never take the worker threads readers need: the step handler awaits
the simulation thread without holding one).
"""

from __future__ import annotations

import json

__all__ = ["MAX_BODY_BYTES", "MAX_PENDING_STEPS", "BodySizeLimit", "StepQueue"]

#: largest request body (bytes); the biggest legitimate one, a PATCH listing every particle
#: of a 256 x 256 lattice in ``physics.fixed``, is ~0.5 MB
MAX_BODY_BYTES = 1024 * 1024
#: ``POST /api/step`` calls in progress at once (more get 429)
MAX_PENDING_STEPS = 4


class BodySizeLimit:
    """ASGI middleware: 413 for an HTTP request body over ``max_bytes``."""

    def __init__(self, app, max_bytes: int = MAX_BODY_BYTES) -> None:
        self.app = app
        self.max_bytes = int(max_bytes)

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        declared = None
        for key, val in scope.get("headers", ()):
            if key == b"content-length":
                try:
                    declared = int(val)
                except ValueError:
                    return await self._refuse(send, 400, "Content-Length is not a number")
        if declared is not None and declared > self.max_bytes:
            return await self._refuse(send, 413, self._message(declared))
        seen = 0
        started = refused = False

        async def counted_receive():
            nonlocal seen, refused
            if refused:
                return {"type": "http.disconnect"}
            msg = await receive()
            if msg["type"] == "http.request":
                seen += len(msg.get("body", b""))
                if seen > self.max_bytes and not started:
                    # answer now; the app sees a client that went away, its answer is dropped
                    refused = True
                    await self._refuse(send, 413, self._message(seen))
                    return {"type": "http.disconnect"}
            return msg

        async def tracked_send(msg):
            nonlocal started
            if refused:
                return
            if msg["type"] == "http.response.start":
                started = True
            await send(msg)

        await self.app(scope, counted_receive, tracked_send)

    def _message(self, size: int) -> str:
        return f"request body of {size}+ bytes: the limit is {self.max_bytes} bytes"

    @staticmethod
    async def _refuse(send, status: int, detail: str) -> None:
        body = json.dumps({"detail": detail}).encode()
        await send({"type": "http.response.start", "status": status,
                    "headers": [(b"content-type", b"application/json"),
                                (b"content-length", str(len(body)).encode()),
                                (b"connection", b"close")]})
        await send({"type": "http.response.body", "body": body})


class StepQueue:
    """At most ``limit`` step calls in progress (event-loop only: no lock needed)."""

    def __init__(self, limit: int = MAX_PENDING_STEPS) -> None:
        self.limit = int(limit)
        self.active = 0

    def try_enter(self) -> bool:
        if self.active >= self.limit:
            return False
        self.active += 1
        return True

    def leave(self) -> None:
        self.active -= 1
