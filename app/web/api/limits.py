"""Request limits of the REST API: the body's size (413) and deadline (408), the long-step
queue (429).

:class:`BodySizeLimit` is a plain ASGI middleware: it refuses a declared
``Content-Length`` over the limit before reading anything, and counts the bytes
of a chunked body as they arrive, answering 413 as soon as the running total passes
the limit, or 408 when the body is not complete ``timeout_s`` after the headers (the
handler sees a client that went away; its answer is dropped). Being ASGI, it works the
same when the API is mounted inside another app (the viewer's front).

:class:`StepQueue` bounds the ``POST /api/step`` calls in progress: beyond
``limit`` a call is refused with 429 at once instead of waiting (long steps never
pile up, and never take the worker threads readers need: the step handler awaits
the simulation thread without holding one).
"""

from __future__ import annotations

import asyncio
import json
import time

__all__ = ["BODY_TIMEOUT_S", "MAX_BODY_BYTES", "MAX_PENDING_STEPS", "BodySizeLimit", "StepQueue"]

#: largest request body (bytes); the biggest legitimate one, a PATCH listing every particle
#: of a 256 x 256 lattice in ``physics.fixed``, is ~0.5 MB
MAX_BODY_BYTES = 1024 * 1024
#: ``POST /api/step`` calls in progress at once (more get 429)
MAX_PENDING_STEPS = 4
#: seconds from a request's headers to the end of its body (a client that declares a body
#: and never sends it would hold its connection and a handler otherwise): 408 beyond
BODY_TIMEOUT_S = 10.0


class BodySizeLimit:
    """ASGI middleware: 413 for an HTTP request body over ``max_bytes``."""

    def __init__(self, app, max_bytes: int = MAX_BODY_BYTES,
                 timeout_s: float | None = None) -> None:
        self.app = app
        self.max_bytes = int(max_bytes)
        self.timeout_s = float(BODY_TIMEOUT_S if timeout_s is None else timeout_s)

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
        started = refused = complete = False
        deadline = time.monotonic() + self.timeout_s

        async def counted_receive():
            nonlocal seen, refused, complete
            if refused:
                return {"type": "http.disconnect"}
            if complete:  # after the body only the disconnect can come: no deadline
                return await receive()
            try:
                msg = await asyncio.wait_for(receive(), max(0.0, deadline - time.monotonic()))
            except TimeoutError:
                refused = True
                if not started:
                    await self._refuse(send, 408, f"the request body did not arrive within "
                                       f"{self.timeout_s:g} s")
                return {"type": "http.disconnect"}
            if msg["type"] == "http.request":
                complete = not msg.get("more_body", False)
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


