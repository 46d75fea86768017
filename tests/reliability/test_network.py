"""Issue 6.4: network defaults. The real ``tissue serve`` binds 127.0.0.1 unless told
otherwise; ``--host 0.0.0.0`` prints a warning and needs a token (flag or
``$TISSUE_TOKEN``) for every request; viser's share button is off; the viewer and the
API share one origin and foreign origins (a foreign page's "simple" POST, a DNS-rebound
host name) are refused. Every connection goes to 127.0.0.1. (Issue 11's exposure breaks:
tests/reliability/test_exposure.py.)
"""

from __future__ import annotations

import asyncio
import os
import secrets

import httpx
import psutil
import pytest
import websockets

from tissue.errors import ParameterError
from tissue_app.server import TissueServer
from tissue_tools.load import ServerProcess
from tissue_tools.viser_client import ViewerClient

from .conftest import tissue

EVIL = "http://evil.example"


def _listening(pid: int) -> list[tuple[str, int]]:
    return [(c.laddr.ip, c.laddr.port) for c in psutil.Process(pid).net_connections("inet")
            if c.status == psutil.CONN_LISTEN]


def _port(url: str) -> int:
    return int(url.rstrip("/").rsplit(":", 1)[1])


@pytest.fixture(scope="module")
def default_server():
    srv = ServerProcess("heart", host=None)  # no --host: the default
    srv.start()
    yield srv
    srv.stop()


def test_default_bind_is_loopback_only(default_server):
    socks = _listening(default_server.pid)
    ports = {p for _, p in socks}
    assert _port(default_server.viewer_url) in ports and _port(default_server.api_url) in ports
    assert socks and all(ip == "127.0.0.1" for ip, _ in socks), socks


def test_viser_share_button_is_off(default_server):
    async def theme():
        c = ViewerClient(default_server.viewer_url, decode=True)
        await c.connect()
        for _ in range(100):
            if c.theme is not None:
                break
            await asyncio.sleep(0.05)
        await c.close()
        return c.theme

    t = asyncio.run(theme())
    assert t is not None, "no theme message received"
    assert t["show_share_button"] is False


def test_a_foreign_origin_gets_no_answer_and_no_allow_origin(default_server):
    api = default_server.api_url.rstrip("/")
    r = httpx.options(f"{api}/api/reset", headers={
        "Origin": EVIL, "Access-Control-Request-Method": "POST"})
    assert r.status_code == 403 and "access-control-allow-origin" not in r.headers
    r = httpx.get(f"{api}/api/state", headers={"Origin": EVIL})
    assert r.status_code == 403 and "positions" not in r.text


def test_viewer_and_api_share_one_origin(default_server):
    assert default_server.viewer_url == default_server.api_url
    api = default_server.api_url.rstrip("/")
    assert httpx.get(f"{api}/api/health", headers={"Origin": api}).status_code == 200
    page = httpx.get(f"{api}/", headers={"Origin": api})
    assert page.status_code == 200 and "<html" in page.text.lower()


def test_cross_site_simple_post_is_refused(default_server):
    """A foreign page can send a CORS-"simple" POST (no preflight) to 127.0.0.1: it must
    not reset the simulation."""
    api = default_server.api_url.rstrip("/")
    with httpx.Client(base_url=api) as c:
        assert c.post("/api/forces", json={"particle": 100, "force": [0, 0, 1]}).status_code == 200
        r = c.post("/api/reset", headers={"Origin": EVIL, "Content-Type": "text/plain"})
        assert r.status_code == 403, r.text
        r = c.delete("/api/forces", headers={"Origin": EVIL})
        assert r.status_code == 403
        # DNS rebinding: the browser thinks it talks to evil.example (Host and Origin agree).
        port = _port(api)
        r = c.post("/api/reset", headers={"Origin": f"http://evil.example:{port}",
                                          "Host": f"evil.example:{port}"})
        assert r.status_code == 400
        assert c.get("/api/forces").json()["forces"] == [{"particle": 100,
                                                          "force": [0.0, 0.0, 1.0]}]
        # Same-origin pages (the viewer, the API's own /docs) may write.
        assert c.post("/api/reset", headers={"Origin": api}).status_code == 200
        assert c.delete("/api/forces", headers={"Origin": api}).status_code == 200
        assert c.get("/api/forces").json()["forces"] == []


def test_viewer_websocket_from_a_foreign_origin_is_refused_and_cannot_drag(default_server):
    """Refused at the handshake (the front), so it never reaches viser."""
    api = default_server.api_url.rstrip("/")

    async def attempt(origin):
        c = ViewerClient(default_server.viewer_url)
        try:
            await c.connect(origin=origin, timeout=10)
        except websockets.InvalidStatus as exc:
            return exc.response.status_code, 0.0
        hit = httpx.get(f"{api}/api/state").json()["positions"][120]
        for _ in range(15):
            await c.drag("start", hit, [hit[0], hit[1], hit[2] + 3.0])
            await asyncio.sleep(0.02)
        await asyncio.sleep(0.5)
        st = httpx.get(f"{api}/api/state").json()
        dev = max(abs(a - b) for p, r in zip(st["positions"], st["rest_positions"], strict=True)
                  for a, b in zip(p, r, strict=True))
        await c.drag("end", hit, hit)
        await c.close()
        return None, dev

    status, dev = asyncio.run(attempt(EVIL))
    assert status == 403 and dev == 0.0
    status, dev = asyncio.run(attempt(api))
    assert status is None and dev > 0.05, "the viewer's own origin works (and drags)"
    httpx.post(f"{api}/api/reset")


def test_exposed_host_without_token_refuses_to_start():
    out = tissue("serve", "--headless", "--host", "0.0.0.0", "--port", "18931", timeout=60)
    assert out.returncode == 2
    assert "WARNING" in out.stderr and "0.0.0.0" in out.stderr
    assert "token" in out.stderr and "TISSUE_TOKEN" in out.stderr
    assert "Traceback" not in out.stderr


def test_exposed_host_token_from_flag_or_environment(monkeypatch):
    monkeypatch.delenv("TISSUE_TOKEN", raising=False)
    with pytest.raises(ParameterError, match="token"):
        TissueServer(host="0.0.0.0")
    assert TissueServer(host="0.0.0.0", token="flag-token-0123456").token == \
        "flag-token-0123456"
    monkeypatch.setenv("TISSUE_TOKEN", "env-token-0123456")
    assert TissueServer(host="0.0.0.0").token == "env-token-0123456"


def test_exposed_host_requires_the_token_for_every_request():
    token = secrets.token_urlsafe(16)
    env = {**os.environ, "TISSUE_TOKEN": token}
    srv = ServerProcess("heart", host="0.0.0.0", env=env)  # token from the environment
    srv.start()
    try:
        assert "WARNING" in srv.log() and "0.0.0.0" in srv.log()
        assert any(ip == "0.0.0.0" for ip, _ in _listening(srv.pid))
        api = f"http://127.0.0.1:{_port(srv.api_url)}"
        assert srv.api_url == srv.viewer_url and "?token=<TOKEN>" in "\n".join(srv.stdout_lines)
        writes = [("POST", "/api/reset", None), ("DELETE", "/api/forces", None),
                  ("POST", "/api/forces", {"particle": 1, "force": [0, 0, 1]}),
                  ("POST", "/api/step", {"steps": 1}),
                  ("POST", "/api/playback", {"playing": False}),
                  ("PATCH", "/api/params", {"physics": {"mass": 0.02}}),
                  ("POST", "/api/scene", {"name": "heart"})]
        with httpx.Client(base_url=api, timeout=30) as c:
            assert c.get("/api/health").status_code == 200  # health needs no token
            assert c.get("/api/health").json()["scene"] is None  # ... and shows no scene
            for path in ("/api/state", "/api/params", "/", "/docs", "/openapi.json"):
                assert c.get(path).status_code == 401, path  # reads need it too
        # the wrong tokens come from their own address: after a few, its guesses are
        # throttled (429), which must not hold the right token back from 127.0.0.1
        with httpx.Client(base_url=api, timeout=30, transport=httpx.HTTPTransport(
                local_address="127.0.0.2")) as guesser:
            for method, path, body in writes:
                for headers in ({}, {"Authorization": "Bearer wrong"},
                                {"X-Tissue-Token": token[:-1]}, {"Authorization": token}):
                    r = guesser.request(method, path, json=body, headers=headers)
                    assert r.status_code in (401, 429), (method, path, headers, r.status_code)
                    assert token not in r.text
        with httpx.Client(base_url=api, timeout=30) as c:
            assert c.get("/api/params", headers={"Authorization": f"Bearer {token}"}
                         ).json()["physics"]["mass"] == 0.01
            for i, (method, path, body) in enumerate(writes):
                headers = ({"Authorization": f"Bearer {token}"} if i % 2 else
                           {"X-Tissue-Token": token})
                r = c.request(method, path, json=body, headers=headers)
                assert r.status_code == 200, (method, path, r.text)
    finally:
        srv.stop()
