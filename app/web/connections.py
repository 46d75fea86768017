"""Bounds per client: the front's TCP connections (below HTTP), and rate limits by address.

uvicorn (0.58, h11) keeps a connection that never sends a request open for as long as the
client likes, and a slow client that trickles header bytes cancels its keep-alive timer
with every byte; nothing limits how many connections one address holds. At a 1024 file
limit a thousand silent sockets from one address made the server answer nobody.

:func:`guarded_protocols` returns uvicorn HTTP and websocket protocol classes (subclasses
of uvicorn's own, given to ``uvicorn.Config(http=..., ws=...)``) that share one
:class:`ConnectionLimits`:

- at most ``per_client`` open connections per client address (an IPv6 address counts by
  its /64, what one host usually holds); one more is answered ``429`` and closed at once,
  and the refusal is logged (at most once per ``LOG_EVERY_S`` per address, with a count);
- at most ``total`` open connections in all, below the process's file limit;
- a request's headers must be complete within ``header_timeout_s`` of the connection
  opening or of the previous response (a silent or trickling client is closed then);
  between requests uvicorn's own keep-alive timeout applies, and a websocket's liveness
  is its ping (``tissue_app.web.gateway``).

The request body's own deadline is :data:`tissue_app.web.api.limits.BODY_TIMEOUT_S` (ASGI level).

:class:`RateLimiter` is the token bucket per client address behind the failed-token
throttle (:class:`tissue_app.web.gateway.Guard`) and the session-creation bound.
"""

from __future__ import annotations

import asyncio
import ipaddress
import logging
import resource
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field

from uvicorn.protocols.http.h11_impl import H11Protocol
from uvicorn.protocols.websockets.websockets_sansio_impl import WebSocketsSansIOProtocol

from tissue_app.serve_settings import PER_CLIENT
from tissue_app.web import passthrough

log = logging.getLogger("tissue.front")


#: seconds a connection may take to send a request's headers
HEADER_TIMEOUT_S = 10.0
#: a refused address is logged at most this often (s)
LOG_EVERY_S = 10.0
#: file descriptors kept free for everything but client connections (files, viser, workers)
FD_RESERVE = 128

_REFUSED = (b"HTTP/1.1 429 Too Many Requests\r\ncontent-type: text/plain; charset=utf-8\r\n"
            b"connection: close\r\ncontent-length: 40\r\n\r\n"
            b"too many open connections from this host")


def client_key(host: str | None) -> str:
    """The key a client address counts under: the address, an IPv6 one by its /64."""
    if not host:
        return "?"
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        return host
    if ip.version == 6:
        if ip.ipv4_mapped is not None:
            return str(ip.ipv4_mapped)
        return str(ipaddress.ip_network(f"{ip}/64", strict=False))
    return str(ip)


def parse_networks(values, flag: str = "--trusted-proxy") -> tuple:
    """IP networks from ``ADDR`` / ``ADDR/BITS`` strings; ParameterError naming ``flag``."""
    from tissue.errors import ParameterError

    out = []
    for v in values:
        try:
            out.append(ipaddress.ip_network(str(v).strip(), strict=False))
        except ValueError:
            raise ParameterError(f"{flag} {v!r}: expected an IP address or network "
                                 "(e.g. 10.0.0.5 or 10.0.0.0/8)") from None
    return tuple(out)


def in_networks(host: str | None, networks) -> bool:
    """Whether address ``host`` lies in one of ``networks``."""
    if not host or not networks:
        return False
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        return False
    if ip.version == 6 and ip.ipv4_mapped is not None:
        ip = ip.ipv4_mapped
    return any(ip.version == n.version and ip in n for n in networks)


def forwarded_client(peer: str | None, forwarded_for: str, trusted) -> str:
    """The client's address key: the peer's, or behind a trusted proxy (``peer`` in
    ``trusted``) the right-most ``X-Forwarded-For`` hop that is not itself a trusted proxy
    (the hops to its left are the client's own claims)."""
    if in_networks(peer, trusted):
        for hop in reversed([h.strip() for h in forwarded_for.split(",") if h.strip()]):
            if not in_networks(hop, trusted):
                return client_key(hop[:64])
    return client_key(peer)


def raise_file_limit() -> int:
    """Raise this process's soft open-file limit to its hard limit (at most 65536); the
    limit in force."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    want = min(hard if hard != resource.RLIM_INFINITY else 65536, 65536)
    if soft != resource.RLIM_INFINITY and soft < want:
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (want, hard))
            soft = want
        except (ValueError, OSError):
            pass
    return int(soft if soft != resource.RLIM_INFINITY else 65536)


class RateLimiter:
    """Token buckets per key (a client address): ``burst`` events at once, refilled at
    ``per_s`` events per second. At most ``max_keys`` keys are remembered (the least
    recently used forgotten first), so a flood of addresses cannot grow the table without
    bound. Thread-safe: the front's event loop and viser's thread pool may share one."""

    def __init__(self, burst: float, per_s: float, max_keys: int = 10_000) -> None:
        self.burst, self.per_s, self.max_keys = float(burst), float(per_s), int(max_keys)
        self._buckets: OrderedDict[str, tuple[float, float]] = OrderedDict()
        self._lock = threading.Lock()

    def _level(self, key: str, now: float) -> float:
        level, t = self._buckets.get(key, (self.burst, now))
        return min(self.burst, level + (now - t) * self.per_s)

    def allowed(self, key: str) -> bool:
        """Whether ``key`` has an event left (nothing is taken)."""
        with self._lock:
            return self._level(key, time.monotonic()) >= 1.0

    def take(self, key: str) -> bool:
        """Take one event for ``key``; False (nothing taken) when its bucket is empty."""
        now = time.monotonic()
        with self._lock:
            level = self._level(key, now)
            ok = level >= 1.0
            self._buckets[key] = (level - 1.0 if ok else level, now)
            self._buckets.move_to_end(key)
            while len(self._buckets) > self.max_keys:
                self._buckets.popitem(last=False)
            return ok

    def retry_after(self, key: str) -> float:
        """Seconds until ``key`` has an event again (0 when it has one now)."""
        with self._lock:
            level = self._level(key, time.monotonic())
        return 0.0 if level >= 1.0 else (1.0 - level) / self.per_s


@dataclass
class ConnectionLimits:
    """The open connections of one front, by client key (event-loop only: no lock)."""

    per_client: int = PER_CLIENT
    total: int = 1000
    header_timeout_s: float = HEADER_TIMEOUT_S
    #: trusted proxies (``--trusted-proxy``): every client's connections come from them, so
    #: they are not held to ``per_client`` (the proxy bounds its clients; ``total`` holds)
    exempt: tuple = ()
    open: dict[str, set] = field(default_factory=dict)
    refused: int = 0  # connections refused since start (both caps)
    _total: int = 0
    _logged: RateLimiter = field(default_factory=lambda: RateLimiter(1, 1.0 / LOG_EVERY_S))

    def count(self, key: str | None = None) -> int:
        return self._total if key is None else len(self.open.get(key, ()))

    def admit(self, key: str, transport) -> bool:
        """Count ``transport`` under ``key``; False (not counted) when a cap is reached."""
        mine = self.open.get(key)
        if mine is not None and transport in mine:
            return True
        over_client = mine is not None and len(mine) >= self.per_client and \
            not in_networks(key, self.exempt)
        if over_client or self._total >= self.total:
            self.refused += 1
            self._log_refusal(key, "per_client" if over_client else "total")
            return False
        self.open.setdefault(key, set()).add(transport)
        self._total += 1
        return True

    def release(self, key: str, transport) -> None:
        mine = self.open.get(key)
        if mine is not None and transport in mine:
            mine.discard(transport)
            self._total -= 1
            if not mine:
                del self.open[key]

    def _log_refusal(self, key: str, which: str) -> None:
        if self._logged.take(key):
            cap = (f"{self.per_client} open connections from this address "
                   "(--connections-per-client)" if which == "per_client" else
                   f"{self.total} open connections in all (the file limit)")
            log.warning("refused a connection from %s: %s (logged at most every %.0f s)",
                        key, cap, LOG_EVERY_S)


def guarded_protocols(limits: ConnectionLimits) -> tuple[type, type]:
    """(HTTP protocol class, websocket protocol class) for ``uvicorn.Config`` enforcing
    ``limits`` (see the module docstring)."""

    class GuardedHTTP(H11Protocol):
        _key = "?"
        _deadline: asyncio.TimerHandle | None = None
        _seen_cycle = None

        def connection_made(self, transport) -> None:
            super().connection_made(transport)
            self._key = client_key(self.client[0] if self.client else None)
            if not limits.admit(self._key, transport):
                transport.write(_REFUSED)
                transport.close()
                return
            self._arm()

        def connection_lost(self, exc) -> None:
            self._disarm()
            limits.release(self._key, self.transport)
            super().connection_lost(exc)

        def data_received(self, data: bytes) -> None:
            super().data_received(data)
            if self.cycle is not self._seen_cycle or self.transport.get_protocol() is not self:
                self._seen_cycle = self.cycle  # headers complete (a request or an upgrade)
                self._disarm()

        def on_response_complete(self) -> None:
            done = self.cycle
            super().on_response_complete()  # may start a pipelined request's cycle
            if self.transport.is_closing():
                return
            if self.cycle is done:
                self._arm()  # the next request's headers have the same deadline
            else:
                self._seen_cycle = self.cycle

        def _arm(self) -> None:
            self._disarm()
            self._deadline = self.loop.call_later(limits.header_timeout_s, self._expired)

        def _disarm(self) -> None:
            if self._deadline is not None:
                self._deadline.cancel()
                self._deadline = None

        def _expired(self) -> None:
            self._deadline = None
            if self.transport.get_protocol() is self and not self.transport.is_closing():
                log.debug("closed a connection from %s: no request headers within %.0f s",
                          self._key, limits.header_timeout_s)
                self.transport.close()

    class GuardedWebSocket(WebSocketsSansIOProtocol):
        _key = "?"

        def connection_made(self, transport) -> None:
            super().connection_made(transport)
            self._key = client_key(self.client[0] if self.client else None)
            limits.admit(self._key, transport)  # already counted by the HTTP protocol

        def connection_lost(self, exc) -> None:
            limits.release(self._key, self.transport)
            super().connection_lost(exc)

        def handle_connect(self, event) -> None:
            super().handle_connect(event)
            scope = getattr(self, "scope", None)  # none when the handshake was refused
            if scope is not None:
                scope["extensions"][passthrough.EXTENSION] = self

        def send_frames(self, data: bytes) -> bool:
            """Write whole websocket frames as they are (a relay's; see
            :mod:`tissue_app.web.passthrough`); False once the connection is gone."""
            if self.disconnected or self.close_sent or self.transport.is_closing() \
                    or not self.handshake_complete:
                return False
            self.transport.write(data)
            return True

    return GuardedHTTP, GuardedWebSocket
