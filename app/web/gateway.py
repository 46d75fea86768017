"""The gateway: one ASGI app (FastAPI) on ``--host:--port`` for the REST API and the viewer.

Design (docs/exposure.md): viser 1.1.1 has no authentication hook, so it listens on
127.0.0.1 on a port of its own and this app stands in front of it:

- ``/api/...``, ``/docs``, ``/openapi.json``: the REST API (:mod:`tissue_app.web.api.app`);
- every other ``GET``: viser's bundled client files, read from the installed wheel
  (``viser/client/build``; :mod:`tissue_app.web.proxy`);
- a websocket on any path: proxied to viser's websocket
  (:func:`tissue_app.web.proxy.proxy_viewer_socket`).

:class:`Guard` checks every request and websocket handshake *before* any of that runs:

1. exactly one ``Host`` header, and it names this server (:func:`allowed_hosts`): a
   DNS-rebound name (``evil.example`` resolving to 127.0.0.1) is refused;
2. ``Origin``, when present, is this server's own origin (``http(s)://`` + the Host);
3. with a token set, the token: ``Authorization: Bearer T`` (or ``X-Tissue-Token: T``), or
   the HttpOnly, SameSite=Strict cookie that ``GET /?token=T`` sets before redirecting to
   the same URL without the token. Compared with :func:`hmac.compare_digest`.

``GET /api/health`` and ``GET /api/ready`` need no token (container health checks, a
balancer's readiness probe); health shows the scene name and the sessions' ids only to an
authenticated caller. Without a token (loopback only) checks 1 and 2 still apply.

Refusals: HTTP 400 (Host), 403 (Origin), 401 (token; a browser asking for a page gets a
small login form); a refused websocket handshake is answered 403 and nothing is proxied.
"""

from __future__ import annotations

import hashlib
import hmac
import html
import ipaddress
import json
import logging
import math
import re
import secrets
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Literal
from urllib.parse import parse_qsl, urlencode, urlsplit

from tissue_app.web.connections import LOG_EVERY_S, RateLimiter, forwarded_client

log = logging.getLogger("tissue.front")

COOKIE_NAME = "tissue_session"
#: the browser-owner cookie: which browser a tab's session belongs to (signed, HttpOnly)
OWNER_COOKIE = "tissue_owner"
OWNER_RE = re.compile(r"[0-9a-f]{32}")
#: trusted hops (the front -> viser, a parent front -> a worker's) carry the owner and address
OWNER_HEADER = "X-Tissue-Owner"
CLIENT_HEADER = "X-Tissue-Client"
TOKEN_PARAM = "token"
#: wrong tokens per client address: this many at once, then this many per second (429 beyond)
AUTH_FAIL_BURST = 5
AUTH_FAIL_PER_S = 1.0
#: Paths that answer without the token (they show no scene data to an unauthenticated caller).
PUBLIC_PATHS = frozenset({"/api/health", "/api/ready"})


def _loopback(name: str) -> bool:
    if name == "localhost":
        return True
    try:
        return ipaddress.ip_address(name.strip("[]")).is_loopback
    except ValueError:
        return False


def _ip_literal(name: str) -> bool:
    try:
        ipaddress.ip_address(name.strip("[]"))
        return True
    except ValueError:
        return False


def allowed_hosts(bind_host: str, port: int, extra: Iterable[str] = ()) -> frozenset[str]:
    """The ``Host`` header values this server answers to (lower case, ``name:port``).

    The bound host, 127.0.0.1 / localhost / [::1] with the port, and every ``extra``
    name (``--allow-host``) both bare (as a reverse proxy on port 80/443 sends it) and
    with the port. A wildcard bind (0.0.0.0 / ::) additionally accepts any IP literal
    with the port (see :meth:`Policy.host_ok`): an IP cannot be DNS-rebound."""
    names = {"127.0.0.1", "localhost", "[::1]"}
    if bind_host not in ("0.0.0.0", "::", ""):
        names.add(f"[{bind_host}]" if ":" in bind_host else bind_host)
    out = {f"{n}:{port}".lower() for n in names}
    for name in extra:
        n = name.strip().lower()
        if n:
            out.add(n)
            if not n.rsplit(":", 1)[-1].isdigit() or n.endswith("]"):
                out.add(f"{n}:{port}")
    return frozenset(out)


Role = Literal["admin", "user"]


@dataclass(frozen=True)
class Policy:
    """What :class:`Guard` enforces. ``hosts=None`` skips the Host check (in-process
    test clients only: :class:`tissue_app.server.TissueServer` always sets it).

    token: the class token (role "user"); admin_token: the lecturer's (role "admin": every
    session). Without any token (loopback only) every caller is the one user and "admin".
    behind_pool: a worker process, whose only token holder is its parent front: the owner
    and client address it forwards (:func:`identity_headers`) are taken as given.
    trusted_proxies: networks of reverse proxies whose ``X-Forwarded-For`` names the client
    (:func:`~tissue_app.web.connections.forwarded_client`; ``--trusted-proxy``).
    secret: signs the browser-owner cookies (one per process)."""

    token: str | None = None
    admin_token: str | None = None
    hosts: frozenset[str] | None = None
    port: int = 0
    wildcard: bool = False
    behind_pool: bool = False
    trusted_proxies: tuple = ()
    secret: bytes = field(default_factory=lambda: secrets.token_bytes(32), repr=False)

    def cookie_value(self, role: Role = "user") -> str:
        """The login cookie's value for ``role``: an HMAC of its token (never the token)."""
        token = self.admin_token if role == "admin" else self.token
        assert token is not None
        return hmac.new(token.encode(), f"tissue viewer cookie {role}".encode(),
                        hashlib.sha256).hexdigest()

    def host_ok(self, host: str) -> bool:
        if self.hosts is None:
            return True
        host = host.lower()
        if host in self.hosts:
            return True
        name, _, port = host.rpartition(":")
        return self.wildcard and port == str(self.port) and _ip_literal(name)

    def token_role(self, given: str) -> Role | None:
        """The role a presented token gives (constant-time comparisons), None if wrong."""
        ok_admin = self.admin_token is not None and hmac.compare_digest(
            given.encode(), self.admin_token.encode())
        ok_user = self.token is not None and hmac.compare_digest(given.encode(),
                                                                 self.token.encode())
        return "admin" if ok_admin else "user" if ok_user else None

    @staticmethod
    def presented_token(headers: dict[str, str]) -> str | None:
        """The token a request presents in ``Authorization: Bearer`` / ``X-Tissue-Token``."""
        auth = headers.get("authorization", "")
        if auth.lower().startswith("bearer "):
            return auth[7:].strip()
        return headers.get("x-tissue-token")

    def role(self, headers: dict[str, str], cookies: dict[str, str]) -> Role | None:
        """The caller's role from its token header or login cookie; None when neither is
        right (no token on the server: "admin", the one user)."""
        if self.token is None:
            return "admin"
        given = self.presented_token(headers)
        if given is not None:
            return self.token_role(given)
        cookie = cookies.get(COOKIE_NAME)
        for role in ("admin", "user"):
            if cookie is not None and (role == "user" or self.admin_token is not None) and \
                    hmac.compare_digest(cookie.encode(), self.cookie_value(role).encode()):
                return role  # type: ignore[return-value]
        return None

    def new_owner_cookie(self) -> str:
        """A fresh browser-owner cookie: ``ID.SIGNATURE`` (a forged or altered one is not
        an owner, :meth:`owner_of`)."""
        oid = secrets.token_hex(16)
        return f"{oid}.{self._sign(oid)}"

    def owner_of(self, cookie: str | None) -> str | None:
        """The owner id of a signed owner cookie, None when absent, forged or altered."""
        oid, _, sig = (cookie or "").partition(".")
        if not OWNER_RE.fullmatch(oid) or not hmac.compare_digest(sig.encode(),
                                                                   self._sign(oid).encode()):
            return None
        return oid

    def _sign(self, oid: str) -> str:
        return hmac.new(self.secret, oid.encode(), hashlib.sha256).hexdigest()[:32]


def redact(text: str, tokens: Iterable[str | None]) -> str:
    """``text`` with every token in ``tokens`` replaced by ``<token>``."""
    for t in tokens:
        if t:
            text = text.replace(t, "<token>")
    return text


class RedactTokens(logging.Filter):
    """A log filter that writes ``<token>`` for the server's tokens in every record (its
    message and its traceback), so no log line carries a token whatever raised."""

    def __init__(self, *tokens: str | None) -> None:
        super().__init__()
        self.tokens = tuple(t for t in tokens if t)

    def filter(self, record: logging.LogRecord) -> bool:
        if not self.tokens:
            return True
        msg = record.getMessage()
        if any(t in msg for t in self.tokens):
            record.msg, record.args = redact(msg, self.tokens), None
        if record.exc_info and not record.exc_text:
            record.exc_text = logging.Formatter().formatException(record.exc_info)
        if record.exc_text:
            record.exc_text = redact(record.exc_text, self.tokens)
        return True


def _headers(scope) -> tuple[dict[str, str], int]:
    """(lower-cased header dict, number of Host headers) of an ASGI scope."""
    out: dict[str, str] = {}
    n_host = 0
    for k, v in scope.get("headers", ()):
        key = k.decode("latin-1").lower()
        n_host += key == "host"
        out[key] = v.decode("latin-1")
    return out, n_host


def _cookies(header: str) -> dict[str, str]:
    out = {}
    for part in header.split(";"):
        k, sep, v = part.strip().partition("=")
        if sep:
            out[k] = v
    return out


def is_authenticated(request) -> bool:
    """Whether a request (Starlette) carried the token; for handlers on public paths."""
    return bool(request.scope.get("tissue_authenticated", False))


def role_of(scope) -> Role | None:
    """The caller's role (:meth:`Policy.role`) the Guard put in an ASGI scope."""
    return scope.get("tissue_role")


def owner_of(scope) -> str | None:
    """The caller's verified browser-owner id (its signed cookie), or None."""
    return scope.get("tissue_owner")


def client_of(scope) -> str:
    """The caller's address key (:func:`tissue_app.web.connections.client_key`)."""
    return scope.get("tissue_client") or "?"


def identity_headers(scope) -> dict[str, str]:
    """The headers that carry the caller's owner id and address to a trusted hop (viser
    behind this front, or a worker process's front behind its parent)."""
    out = {CLIENT_HEADER: client_of(scope)}
    if owner_of(scope):
        out[OWNER_HEADER] = owner_of(scope)
    return out


LOGIN_PAGE = """<!doctype html><html><head><meta charset="utf-8"><title>tissue: token</title>
<style>body{{font:16px sans-serif;max-width:32em;margin:4em auto}}input{{font-size:1em}}</style>
</head><body><h1>Heart soft-tissue viewer</h1><p>{message}</p>
<form method="get" action="/"><label>Token <input type="password" name="token"
autofocus></label> <button>Open the viewer</button></form>
<p><small>Or open <code>/?token=...</code> once; the browser then keeps an HttpOnly cookie.
</small></p></body></html>"""


class Guard:
    """ASGI middleware applying :class:`Policy` to every HTTP request and websocket.

    Wrong tokens (a header or ``?token=``) count against the caller's address in
    ``failures`` (:class:`~tissue_app.web.api.limits.RateLimiter`): once its bucket is empty,
    every request presenting a token is answered 429 before the token is compared, so
    guessing runs at ``AUTH_FAIL_PER_S`` per address at most. A wrong cookie is a 401
    but no guess (the cookie is a 256-bit HMAC)."""

    def __init__(self, app, policy: Policy) -> None:
        self.app = app
        self.policy = policy
        self.failures = RateLimiter(AUTH_FAIL_BURST, AUTH_FAIL_PER_S)
        self._logged = RateLimiter(1, 1.0 / LOG_EVERY_S)  # one throttle line per address

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] not in ("http", "websocket"):
            return await self.app(scope, receive, send)
        headers, n_host = _headers(scope)
        p = self.policy
        host = headers.get("host", "")
        origin = headers.get("origin")
        if p.hosts is not None and (n_host != 1 or not p.host_ok(host)):
            return await self._refuse(scope, receive, send, 400, f"unknown Host {host!r}"
                                      if n_host == 1 else "expected exactly one Host header")
        if origin is not None and urlsplit(origin).netloc.lower() != host.lower() or \
                origin is not None and urlsplit(origin).scheme not in ("http", "https"):
            log.warning("refused a %s from origin %s", scope["type"], origin)
            return await self._refuse(scope, receive, send, 403, f"origin {origin} refused")
        client = forwarded_client((scope.get("client") or (None,))[0],
                                  headers.get("x-forwarded-for", ""), p.trusted_proxies)
        query = dict(parse_qsl(scope.get("query_string", b"").decode("latin-1"),
                               keep_blank_values=True))
        cookies = _cookies(headers.get("cookie", ""))
        guess = p.token is not None and (TOKEN_PARAM in query and scope["type"] == "http"
                                         or p.presented_token(headers) is not None)
        if guess and not self.failures.allowed(client):
            return await self._throttled(scope, receive, send, client)
        if scope["type"] == "http" and TOKEN_PARAM in query and p.token is not None:
            return await self._login(scope, receive, send, query, cookies, client)
        role = p.role(headers, cookies)
        if guess and role is None:
            self.failures.take(client)
        if p.behind_pool and role is not None:  # the parent vouches for owner and address
            owner = headers.get(OWNER_HEADER.lower())
            owner = owner if owner and OWNER_RE.fullmatch(owner) else None
            client = headers.get(CLIENT_HEADER.lower(), client)[:64]
        else:
            owner = p.owner_of(cookies.get(OWNER_COOKIE))
        scope["tissue_authenticated"] = role is not None
        scope["tissue_role"], scope["tissue_owner"], scope["tissue_client"] = role, owner, client
        path = scope.get("path", "")
        if role is None and path not in PUBLIC_PATHS:
            return await self._refuse(scope, receive, send, 401, "missing or wrong token")
        if owner is None and not p.behind_pool and scope["type"] == "http" and \
                scope.get("method") == "GET" and not path.startswith("/api/"):
            return await self.app(scope, receive, self._with_owner_cookie(send))
        return await self.app(scope, receive, send)

    def _with_owner_cookie(self, send):
        """``send`` that adds a new owner cookie to the response (a page without one: the
        tabs it opens will belong to this browser)."""
        value = self.policy.new_owner_cookie()

        async def sending(msg):
            if msg["type"] == "http.response.start":
                msg = {**msg, "headers": [*msg.get("headers", []),
                                          (b"set-cookie", _cookie_header(OWNER_COOKIE, value))]}
            await send(msg)

        return sending

    async def _login(self, scope, receive, send, query: dict[str, str],
                     cookies: dict[str, str], client: str) -> None:
        """``GET /?token=T``: set the cookie and redirect to ``/`` with the rest of the
        query (the target is built here, never taken from the request's path)."""
        from fastapi.responses import RedirectResponse

        role = self.policy.token_role(query.pop(TOKEN_PARAM))
        if role is None:
            self.failures.take(client)
            return await self._refuse(scope, receive, send, 401, "wrong token")
        qs = urlencode(query, safe=",")
        resp = RedirectResponse("/" + (f"?{qs}" if qs else ""), 303)
        resp.set_cookie(COOKIE_NAME, self.policy.cookie_value(role), httponly=True,
                        samesite="strict", path="/")
        if self.policy.owner_of(cookies.get(OWNER_COOKIE)) is None:
            resp.set_cookie(OWNER_COOKIE, self.policy.new_owner_cookie(), httponly=True,
                            samesite="strict", path="/")
        await resp(scope, receive, send)

    async def _throttled(self, scope, receive, send, client: str) -> None:
        wait = max(1, math.ceil(self.failures.retry_after(client)))
        if self._logged.take(client):
            log.warning("throttled failed authentication from %s: more than %d wrong tokens "
                        "(then %g per s) answered 429", client, AUTH_FAIL_BURST, AUTH_FAIL_PER_S)
        await self._refuse(scope, receive, send, 429, "too many wrong tokens from this "
                           f"address; try again in {wait} s", {"Retry-After": str(wait)})

    async def _refuse(self, scope, receive, send, status: int, detail: str,
                      headers: dict[str, str] | None = None) -> None:
        from fastapi.responses import HTMLResponse, JSONResponse

        if scope["type"] == "websocket":
            if "websocket.http.response" not in scope.get("extensions", {}):
                # Before accept: the server answers the handshake with HTTP 403.
                await send({"type": "websocket.close", "code": 1008, "reason": detail[:100]})
                return
            # The handshake's answer is the refusal itself: its status and reason.
            body = json.dumps({"detail": detail}).encode()
            await send({"type": "websocket.http.response.start", "status": status,
                        "headers": [(b"content-type", b"application/json"),
                                    (b"content-length", str(len(body)).encode()),
                                    *((k.lower().encode(), v.encode())
                                      for k, v in (headers or {}).items())]})
            await send({"type": "websocket.http.response.body", "body": body})
            return
        path = scope.get("path", "")
        wants_page = status == 401 and not path.startswith("/api/") and \
            b"text/html" in dict(scope.get("headers", ())).get(b"accept", b"")
        if wants_page:
            resp = HTMLResponse(LOGIN_PAGE.format(message=html.escape(
                "This viewer needs its token." if detail.startswith("missing") else
                "Wrong token.")), status_code=401)
        else:
            resp = JSONResponse({"detail": detail}, status_code=status, headers=headers)
        await resp(scope, receive, send)


def _cookie_header(name: str, value: str) -> bytes:
    return f"{name}={value}; HttpOnly; Path=/; SameSite=strict".encode("latin-1")


# --------------------------------------------------------------------- the viewer routes
