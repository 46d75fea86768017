"""The front against an attacker who can reach its port: phishing through the login page,
silent and trickling sockets, floods of connections and of wrong tokens, tokens in logs, a
body that never comes, a chunked body over the limit, a rebound Host on a websocket.

Every test runs against a real in-process server (``TissueServer`` behind the front) on
127.0.0.1; the second client address (127.0.0.2) is also loopback, so nothing leaves
this machine. Each test failed on the main branch before the fix it names.
"""

from __future__ import annotations

import asyncio
import logging
import socket
import time

import httpx
import pytest
from timing import limit as scaled

import tissue_app.rendering.capture as screenshot_module
import tissue_app.server as server_module
import tissue_app.web.api.limits as limits_module
from tissue_app.web.gateway import AUTH_FAIL_BURST, COOKIE_NAME, Policy
from tissue_tools.load import free_port

from .conftest import tissue, wait_for

TOKEN = "class-" + "k" * 26
ADMIN = "admin-" + "a" * 26
EVIL = "evil.example"
PER_CLIENT = 8


@pytest.fixture(scope="module")
def srv():
    mp = pytest.MonkeyPatch()
    mp.setattr(server_module, "HEADER_TIMEOUT_S", 1.0)  # silent sockets: closed after 1 s
    mp.setattr(limits_module, "BODY_TIMEOUT_S", 1.0)  # a body that never comes: 408 after 1 s
    s = server_module.TissueServer("heart", host="127.0.0.1", port=free_port(), token=TOKEN,
                                   admin_token=ADMIN, connections_per_client=PER_CLIENT).start()
    try:
        yield s
    finally:
        s.stop()
        mp.undo()


def _port(srv) -> int:
    return int(srv.viewer_url.rstrip("/").rsplit(":", 1)[1])


def _raw(srv, request: str, source: str = "127.0.0.1", timeout: float = 10.0) -> bytes:
    """Send one raw HTTP request from ``source`` and read the whole answer."""
    with socket.create_connection(("127.0.0.1", _port(srv)), timeout=timeout,
                                  source_address=(source, 0)) as s:
        s.sendall(request.encode("latin-1"))
        out = b""
        while chunk := s.recv(65536):
            out += chunk
            if b"\r\n\r\n" in out and b"content-length" not in out.lower():
                break
            head, _, body = out.partition(b"\r\n\r\n")
            length = next((int(ln.split(b":")[1]) for ln in head.split(b"\r\n")
                           if ln.lower().startswith(b"content-length:")), None)
            if length is not None and len(body) >= length:
                break
        return out


def _get(srv, target: str, extra: str = "", source: str = "127.0.0.1") -> bytes:
    return _raw(srv, f"GET {target} HTTP/1.1\r\nHost: 127.0.0.1:{_port(srv)}\r\n"
                     f"Accept: text/html\r\nConnection: close\r\n{extra}\r\n", source)


def _status(answer: bytes) -> int:
    return int(answer.split(b" ", 2)[1])


def _header(answer: bytes, name: str) -> str | None:
    for line in answer.split(b"\r\n\r\n", 1)[0].split(b"\r\n")[1:]:
        k, _, v = line.partition(b":")
        if k.strip().lower() == name.lower().encode():
            return v.strip().decode("latin-1")
    return None


def test_the_login_form_and_its_redirect_never_leave_this_server(srv):
    """``GET //evil.example/`` answered the genuine login form with ``action="//evil..."``
    (the token typed into it went to another site) and the login redirect was an open one."""
    for target in ("//evil.example/", "/%2F%2Fevil.example/x", "//evil.example/%2e%2e/",
                   "/\\evil.example/"):
        page = _get(srv, target)
        assert _status(page) == 401 and b"<form" in page, target
        assert b'action="/"' in page and EVIL.encode() not in page, page[-600:]
        login = _get(srv, target.split("?")[0] + f"?token={TOKEN}&fixedDpr=1")
        assert _status(login) == 303, login[:200]
        assert _header(login, "location") == "/?fixedDpr=1", _header(login, "location")


def test_wrong_tokens_of_the_right_length_are_refused_every_way(srv):
    """A token check that compared only lengths passed every earlier test (their wrong tokens
    all had other lengths)."""
    wrong = TOKEN[:-1] + ("x" if TOKEN[-1] != "x" else "y")
    forged = "0" * len(Policy(token=TOKEN).cookie_value())
    assert len(wrong) == len(TOKEN)
    with httpx.Client(base_url=srv.api_url) as h:
        assert h.get("/api/state", headers={"Authorization": f"Bearer {TOKEN}"}).status_code \
            == 200
        assert h.get("/api/state", headers={"Authorization": f"Bearer {wrong}"}).status_code \
            == 401
        assert h.get("/api/state", headers={"X-Tissue-Token": wrong}).status_code == 401
        assert h.get(f"/api/state?token={wrong}").status_code == 401
        assert h.get("/?token=" + wrong).status_code == 401
        h.cookies.set(COOKIE_NAME, forged)
        assert h.get("/api/state").status_code == 401
        h.cookies.set(COOKIE_NAME, Policy(token=TOKEN).cookie_value())
        assert h.get("/api/state").status_code == 200


def _handshake(srv, host: str) -> bytes:
    return _raw(srv, f"GET / HTTP/1.1\r\nHost: {host}\r\nAuthorization: Bearer {TOKEN}\r\n"
                     "Upgrade: websocket\r\nConnection: Upgrade\r\n"
                     "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
                     "Sec-WebSocket-Version: 13\r\n\r\n")


def test_a_websocket_with_one_foreign_host_header_is_refused_by_the_allow_list(srv):
    """The DNS-rebinding case used to send two Host headers (the client library's and the
    test's), so the duplicate rule refused it and the allow-list was never tried."""
    port = _port(srv)
    answer = _handshake(srv, f"{EVIL}:{port}")
    assert _status(answer) == 400 and b"unknown Host" in answer, answer[:300]
    assert _status(_handshake(srv, f"127.0.0.1:{port}")) == 101  # the same, own Host: opens


def test_silent_and_trickling_connections_are_closed_after_the_header_deadline(srv):
    """Silent TCP connections stayed open for good (>= 30 s seen); a client that sends a
    header byte now and then cancelled uvicorn's keep-alive timer with each one."""
    limit = scaled(1.0 + 3.0)  # the 1 s deadline (fixture) plus slack for a loaded machine
    with socket.create_connection(("127.0.0.1", _port(srv)), timeout=limit + 5) as silent, \
            socket.create_connection(("127.0.0.1", _port(srv)), timeout=limit + 5) as slow:
        t0 = time.monotonic()
        slow.sendall(b"GET /api/health HTTP/1.1\r\n")
        closed_slow = None
        while time.monotonic() - t0 < limit + 2:
            try:
                slow.sendall(b"X")
            except OSError:
                closed_slow = time.monotonic() - t0
                break
            time.sleep(0.2)
        assert silent.recv(100) == b""  # the server closed it (recv would block otherwise)
        closed_silent = time.monotonic() - t0
    assert closed_silent < limit, closed_silent
    assert closed_slow is not None and closed_slow < limit + 1, closed_slow


def test_an_idle_keep_alive_connection_is_closed(srv):
    limit = scaled(server_module.KEEP_ALIVE_S + 3.0)
    with socket.create_connection(("127.0.0.1", _port(srv)), timeout=limit + 5) as s:
        s.sendall(f"GET /api/health HTTP/1.1\r\nHost: 127.0.0.1:{_port(srv)}\r\n\r\n".encode())
        assert s.recv(4096).startswith(b"HTTP/1.1 200")
        t0 = time.monotonic()
        while s.recv(4096):
            pass
        assert time.monotonic() - t0 < limit


def test_a_flood_of_sockets_from_one_address_does_not_stop_another(srv, caplog):
    """1,011 silent sockets from one address made /api/health time out for everyone."""
    caplog.set_level(logging.WARNING, logger="tissue.front")
    held = []
    try:
        for _ in range(PER_CLIENT):
            held.append(socket.create_connection(("127.0.0.1", _port(srv)), timeout=5))
        assert wait_for(lambda: srv.connection_limits.count("127.0.0.1") == PER_CLIENT, 5)
        refused = _get(srv, "/api/health")
        assert _status(refused) == 429 and b"too many open connections" in refused
        assert any("refused a connection from 127.0.0.1" in r.getMessage() and
                   "--connections-per-client" in r.getMessage() for r in caplog.records)
        t0 = time.monotonic()
        other = _get(srv, "/api/health", source="127.0.0.2")
        assert _status(other) == 200 and time.monotonic() - t0 < scaled(2.0)
    finally:
        for s in held:
            s.close()
    assert wait_for(lambda: srv.connection_limits.count("127.0.0.1") == 0, 5)
    assert _status(_get(srv, "/api/health")) == 200  # the address is welcome again


def test_wrong_token_guesses_are_throttled_per_address(srv, caplog):
    """1,633 wrong-token guesses per second from one client went unchecked."""
    caplog.set_level(logging.WARNING, logger="tissue.front")
    codes = [_status(_get(srv, "/api/state", f"Authorization: Bearer wrong-{i:026d}\r\n",
                          source="127.0.0.3")) for i in range(AUTH_FAIL_BURST + 15)]
    assert codes[:AUTH_FAIL_BURST] == [401] * AUTH_FAIL_BURST, codes
    assert codes.count(429) >= 10, codes
    # once throttled, even the right token from that address waits: nothing is compared
    right = f"Authorization: Bearer {TOKEN}\r\n"
    assert _status(_get(srv, "/api/state", right, source="127.0.0.3")) == 429
    assert _status(_get(srv, "/api/state", right, source="127.0.0.4")) == 200
    assert any("throttled failed authentication from 127.0.0.3" in r.getMessage()
               for r in caplog.records)


def test_a_body_that_never_comes_is_a_408_not_a_held_handler(srv):
    with socket.create_connection(("127.0.0.1", _port(srv)), timeout=scaled(10.0)) as s:
        s.sendall((f"PATCH /api/params HTTP/1.1\r\nHost: 127.0.0.1:{_port(srv)}\r\n"
                   f"Authorization: Bearer {TOKEN}\r\nContent-Type: application/json\r\n"
                   "Content-Length: 1000\r\n\r\n{").encode())
        t0 = time.monotonic()
        answer = s.recv(4096)
    assert answer.startswith(b"HTTP/1.1 408"), answer[:200]
    assert time.monotonic() - t0 < scaled(4.0)


def test_a_chunked_body_over_the_limit_is_refused_on_its_running_total(srv):
    """A body limit that compared each chunk with the limit, not their sum, let any body
    through in small chunks (the in-process test client sends one chunk)."""
    chunk = b"x" * 65536  # 40 chunks: 2.5 MiB, each far below the 1 MiB limit

    def chunks():
        for _ in range(40):
            yield chunk

    with httpx.Client(base_url=srv.api_url, timeout=30) as h:
        r = h.patch("/api/params", content=chunks(),
                    headers={"Authorization": f"Bearer {TOKEN}",
                             "Content-Type": "application/json"})
    assert r.status_code == 413 and "limit" in r.json()["detail"]

    async def asgi():
        from tissue_app.web.api.limits import BodySizeLimit

        reached = []

        async def app(scope, receive, send):
            total = 0
            while True:
                msg = await receive()
                if msg["type"] == "http.disconnect":
                    return
                total += len(msg.get("body", b""))
                if not msg.get("more_body"):
                    reached.append(total)
                    return

        sent = []
        parts = [{"type": "http.request", "body": chunk, "more_body": i < 39}
                 for i in range(40)]

        async def receive():
            return parts.pop(0)

        async def send(msg):
            sent.append(msg)

        await BodySizeLimit(app)({"type": "http", "headers": []}, receive, send)
        return sent, reached

    sent, reached = asyncio.run(asgi())
    assert sent[0]["status"] == 413 and not reached, "the app read the whole body"


def test_no_token_in_a_screenshot_error_or_the_log(srv, monkeypatch, caplog):
    """A screenshot whose page load timed out raised Playwright's TimeoutError with the
    login URL ``?token=...`` in its message, and the API answered it."""
    caplog.set_level(logging.DEBUG)
    seen = {}

    def timing_out(url, out, width, height, **kw):
        seen.update(url=url, cookies=kw.get("cookies"))
        raise TimeoutError(f"Timeout 60000ms exceeded navigating to {url}")

    monkeypatch.setattr(screenshot_module, "render_screenshot", timing_out)
    with httpx.Client(base_url=srv.api_url, timeout=30) as h:
        r = h.get("/api/screenshot.png?width=320&height=200",
                  headers={"Authorization": f"Bearer {TOKEN}"})
    assert r.status_code == 503 and TOKEN not in r.text
    assert TOKEN not in seen["url"] and "token=" not in seen["url"]
    assert seen["cookies"][0]["value"] == Policy(token=TOKEN).cookie_value()
    assert not any(TOKEN in r.getMessage() for r in caplog.records)


def test_a_log_record_that_carries_a_token_is_redacted():
    from tissue_app.web.gateway import RedactTokens

    f = RedactTokens(TOKEN, ADMIN)
    rec = logging.LogRecord("x", logging.ERROR, __file__, 1, "opened %s", (f"/?token={TOKEN}",),
                            None)
    try:
        raise RuntimeError(f"boom {ADMIN}")
    except RuntimeError:
        import sys

        rec.exc_info = sys.exc_info()
    assert f.filter(rec)
    assert TOKEN not in rec.getMessage() and "<token>" in rec.getMessage()
    assert ADMIN not in rec.exc_text and "<token>" in rec.exc_text


@pytest.mark.parametrize("how", ["flag", "env", "file"])
def test_a_short_token_is_refused_at_start(how, tmp_path):
    short = "short-token"  # 11 characters
    args, env = ["serve", "--headless", "--port", str(free_port())], {}
    if how == "flag":
        args += ["--token", short]
    elif how == "env":
        env["TISSUE_TOKEN"] = short
    else:
        (tmp_path / "t").write_text(short + "\n")
        args += ["--token-file", str(tmp_path / "t")]
    out = tissue(*args, env=env, timeout=60)
    assert out.returncode == 2, out.stderr
    assert "11 characters" in out.stderr and "openssl rand" in out.stderr
    assert "Traceback" not in out.stderr


def test_token_files_and_the_admin_token_are_checked(tmp_path):
    from tissue.errors import ParameterError
    from tissue_app.web.context import resolve_tokens

    good = tmp_path / "token"
    good.write_text(f"{TOKEN}\n")
    assert resolve_tokens(token_file=str(good)) == (TOKEN, None)
    assert resolve_tokens(token=TOKEN, admin_token=ADMIN) == (TOKEN, ADMIN)
    for kw, needle in (({"token_file": str(tmp_path / "nope")}, "cannot read"),
                       ({"token_file": str(tmp_path)}, "not a regular file"),
                       ({"token": TOKEN, "token_file": str(good)}, "give one of them"),
                       ({"admin_token": ADMIN}, "needs a class token"),
                       ({"token": TOKEN, "admin_token": TOKEN}, "must differ"),
                       ({"token": TOKEN + " x"}, "no spaces")):
        with pytest.raises(ParameterError, match=needle):
            resolve_tokens(**kw)
    big = tmp_path / "big"
    big.write_bytes(b"x" * 5000)
    with pytest.raises(ParameterError, match="one line"):
        resolve_tokens(token_file=str(big))


def test_a_trusted_proxy_names_the_client_and_an_untrusted_one_cannot():
    """Behind nginx every student came from the proxy's address, so the per-address bounds
    counted the whole class as one client; an X-Forwarded-For from anyone else is a claim."""
    from tissue_app.web.connections import forwarded_client, parse_networks
    from tissue_app.web.gateway import Guard

    trusted = parse_networks(["127.0.0.1", "10.0.0.0/8"])
    assert forwarded_client("127.0.0.1", "203.0.113.7", trusted) == "203.0.113.7"
    # the left hops are the client's own claims: the right-most untrusted hop counts
    assert forwarded_client("127.0.0.1", "1.2.3.4, 203.0.113.7, 10.1.2.3", trusted) == \
        "203.0.113.7"
    assert forwarded_client("198.51.100.9", "203.0.113.7", trusted) == "198.51.100.9"
    assert forwarded_client("127.0.0.1", "", trusted) == "127.0.0.1"
    assert forwarded_client("2001:db8::1", "", ()) == "2001:db8::/64"  # a host's /64

    async def client_seen(peer: str, xff: str) -> str:
        seen = {}

        async def app(scope, receive, send):
            seen["client"] = scope["tissue_client"]

        guard = Guard(app, Policy(token=TOKEN, trusted_proxies=trusted))
        await guard({"type": "http", "method": "GET", "path": "/api/state", "query_string": b"",
                     "client": (peer, 5000), "headers": [
                         (b"authorization", f"Bearer {TOKEN}".encode()),
                         (b"x-forwarded-for", xff.encode())]}, None, None)
        return seen["client"]

    assert asyncio.run(client_seen("127.0.0.1", "203.0.113.7")) == "203.0.113.7"
    assert asyncio.run(client_seen("198.51.100.9", "203.0.113.7")) == "198.51.100.9"
    from tissue.errors import ParameterError

    with pytest.raises(ParameterError, match="--trusted-proxy 'nope'"):
        parse_networks(["nope"])
