"""Attack a running ``tissue serve`` the way the exposure review does, through 127.0.0.1 only.

``python -m tissue_tools.attack [--private]`` starts ``tissue serve --headless --host 0.0.0.0
--token T`` (``--private``: also ``--mode private --workers 2 --max-sessions 6
--admin-token A``) on a free port, sends hostile requests and sockets to 127.0.0.1 (other
loopback source addresses, 127.0.0.2 .. 127.0.0.40, stand for other clients) and prints one
JSON object: per probe what was sent, how many, and what came back. Nothing here targets
another address. The probes and what "held" means: docs/exposure.md.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import socket
import sys
import time
import urllib.parse
from collections import Counter

import httpx
import psutil
import websockets

from tissue_tools.load import ServerProcess

TOKEN = "class-token-" + "k" * 20
ADMIN = "lecturer-token-" + "a" * 17
#: one source address per probe, so one probe's throttling does not colour the next
ADDR = {name: f"127.0.0.{i}" for i, name in enumerate(
    ["phish", "tokens", "guess", "silent", "victim", "slow", "bodies", "ws", "steps",
     "student_a", "student_b", "create", "forward", "forward_victim", "calib", "paths"], 2)}


def client(addr: str, base: str, token: str | None = TOKEN, **kw) -> httpx.Client:
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    return httpx.Client(base_url=base, headers=headers, follow_redirects=False, timeout=30,
                        transport=httpx.HTTPTransport(local_address=addr), **kw)


def raw(addr: str, port: int, timeout: float = 30.0) -> socket.socket:
    s = socket.socket()
    s.bind((addr, 0))
    s.settimeout(timeout)
    s.connect(("127.0.0.1", port))
    return s


def closed_by_server(s: socket.socket) -> bool:
    """Whether the server answered or closed ``s`` (an answer then a close, e.g. 408, counts)."""
    try:
        s.recv(65536)
        return True
    except (TimeoutError, BlockingIOError):
        return False
    except OSError:
        return True


# ---------------------------------------------------------------------------- probes
def phishing(base: str) -> dict:
    out = Counter()
    with client(ADDR["phish"], base, token=None) as c:
        for path in ("//evil.example/", "/%2F%2Fevil.example/x", "/\\evil.example/",
                     "//evil.example/%2e%2e/", "/.//evil.example"):
            r = c.get(path)
            out["login_pages"] += 1
            out["leaks"] += "evil" in r.text.split("<form", 1)[-1].split(">", 1)[0]
            r = c.get(path, params={"token": TOKEN})
            loc = r.headers.get("location", "")
            out["redirects"] += 1
            out["leaks"] += (not loc.startswith("/")) or loc.startswith("//") or "evil" in loc
    return dict(out)


def same_length_tokens(base: str) -> dict:
    wrong = "".join("x" if ch != "x" else "y" for ch in TOKEN)
    assert len(wrong) == len(TOKEN)
    got = Counter()
    with client(ADDR["tokens"], base, token=None) as c:
        for kind, kw in (("bearer", {"headers": {"Authorization": f"Bearer {wrong}"}}),
                         ("header", {"headers": {"X-Tissue-Token": wrong}}),
                         ("query", {"params": {"token": wrong}}),
                         ("cookie", {"headers": {"Cookie": f"tissue_session={wrong}"}}),
                         ("forged_signed_cookie",
                          {"headers": {"Cookie": "tissue_session=admin.deadbeef" + "0" * 56}})):
            got[f"{kind}:{c.get('/api/params', **kw).status_code}"] += 1
            time.sleep(1.1)  # stay under the guess throttle: each answer is the check's own (/api/health needs no token: not used)
    return dict(got)


def guesses(base: str, n: int = 1000) -> dict:
    got = Counter()
    t0 = time.perf_counter()
    with client(ADDR["guess"], base, token=None) as c:
        for i in range(n):
            got[c.get("/api/params", headers={"Authorization": f"Bearer guess-{i:026d}"}
                      ).status_code] += 1
    took = time.perf_counter() - t0
    return {"sent": n, "statuses": dict(got), "seconds": round(took, 1),
            "checked_per_s": round(got.get(401, 0) / took, 2)}


def silent_sockets(base: str, port: int, n: int = 1100) -> dict:
    socks, refused = [], 0
    for _ in range(n):
        try:
            socks.append(raw(ADDR["silent"], port, timeout=0.05))
        except OSError:
            refused += 1
    with client(ADDR["victim"], base) as c:
        t0 = time.perf_counter()
        status = c.get("/api/health").status_code
        latency = time.perf_counter() - t0
    time.sleep(12.0)  # past the header deadline
    closed = sum(closed_by_server(s) for s in socks)
    for s in socks:
        s.close()
    return {"opened": len(socks), "refused_at_connect": refused,
            "health_from_another_address": status, "health_ms": round(1000 * latency),
            "closed_by_server_after_12_s": closed}


def slowloris(port: int, n: int = 30) -> dict:
    socks = [raw(ADDR["slow"], port, timeout=0.05) for _ in range(n)]
    request = f"GET /api/health HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nX-Slow: ".encode() + b"a" * 200
    t0, closed_at = time.perf_counter(), {}
    for i in range(len(request)):
        for k, s in enumerate(socks):
            if k in closed_at:
                continue
            try:
                s.send(request[i:i + 1])
                if closed_by_server(s):
                    closed_at[k] = time.perf_counter() - t0
            except OSError:
                closed_at[k] = time.perf_counter() - t0
        if len(closed_at) == n or time.perf_counter() - t0 > 40:
            break
        time.sleep(1.0)
    for s in socks:
        s.close()
    times = sorted(closed_at.values())
    return {"sockets": n, "closed": len(times),
            "closed_after_s_max": round(times[-1], 1) if times else None}


def bodies(base: str, port: int) -> dict:
    out = {}
    with client(ADDR["bodies"], base) as c:
        out["3MB_json"] = c.patch("/api/params", content=b"{" + b" " * 3_000_000 + b"}",
                                 headers={"Content-Type": "application/json"}).status_code

        def chunks():
            for _ in range(40):
                yield b" " * 65536
        out["chunked_2.5MB"] = c.patch("/api/params", content=chunks(),
                                      headers={"Content-Type": "application/json"}).status_code
        out["nested_json"] = c.patch("/api/params", content=b"[" * 100_000 + b"]" * 100_000,
                                    headers={"Content-Type": "application/json"}).status_code
    s = raw(ADDR["bodies"], port, timeout=20)
    s.sendall(f"PATCH /api/params HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nAuthorization: Bearer "
              f"{TOKEN}".encode() + b"\r\nContent-Type: application/json\r\n"
              b"Content-Length: 1000\r\n\r\n")
    t0 = time.perf_counter()
    try:
        head = s.recv(200).split(b"\r\n", 1)[0].decode(errors="replace")
    except TimeoutError:
        head = "no answer in 20 s"
    out["declared_body_never_sent"] = head
    out["declared_body_answered_after_s"] = round(time.perf_counter() - t0, 1)
    s.close()
    return out


async def _ws_status(url: str, addr: str, **kw) -> str:
    try:
        async with websockets.connect(url, open_timeout=10, **kw,
                                      local_addr=(addr, 0)) as ws:
            await ws.close()
            return "101"
    except websockets.InvalidStatus as exc:
        return str(exc.response.status_code)
    except Exception as exc:  # noqa: BLE001 - reported, not raised
        return type(exc).__name__


def websocket_checks(base: str) -> dict:
    ws = base.replace("http://", "ws://")
    port = urllib.parse.urlsplit(base).port

    async def run():
        own = {"Authorization": f"Bearer {TOKEN}"}
        return {
            "no_token": await _ws_status(ws, ADDR["ws"]),
            "foreign_origin": await _ws_status(ws, ADDR["ws"], additional_headers={
                **own, "Origin": "http://evil.example"}),
            "rebound_host": await _ws_status(ws, ADDR["ws"], additional_headers={
                **own, "Host": f"evil.example:{port}"}),
            "own": await _ws_status(ws, ADDR["ws"], additional_headers=own),
        }
    return asyncio.run(run())


def long_steps(base: str, n: int = 40) -> dict:
    async def run():
        transport = httpx.AsyncHTTPTransport(local_address=ADDR["steps"])
        async with httpx.AsyncClient(base_url=base, transport=transport, timeout=120,
                                     headers={"Authorization": f"Bearer {TOKEN}"}) as c:
            tasks = [asyncio.create_task(c.post("/api/step", json={"steps": 5000}))
                     for _ in range(n)]
            await asyncio.sleep(0.5)
            with client(ADDR["victim"], base) as v:
                t0 = time.perf_counter()
                health = await asyncio.to_thread(lambda: v.get("/api/health").status_code)
                ms = round(1000 * (time.perf_counter() - t0))
            got = Counter()
            for t in tasks:
                try:
                    got[(await t).status_code] += 1
                except httpx.HTTPError as exc:
                    got[type(exc).__name__] += 1
            return {"sent": n, "statuses": dict(got), "health_meanwhile": health,
                    "health_ms": ms}
    return asyncio.run(run())


# ---------------------------------------------------------------------------- private mode
def students(base: str) -> dict:
    out = {}
    with client(ADDR["student_a"], base) as a, client(ADDR["student_b"], base) as b, \
            client(ADDR["victim"], base, token=ADMIN) as lecturer:
        r = a.post("/api/sessions")
        mine = r.json()
        sid, key = mine["id"], mine["key"]
        wrong = "".join("0" if ch != "0" else "1" for ch in key)
        rb = b.post("/api/sessions").json()
        tries = Counter()
        for name, headers in (("no_key", {}), ("other_students_key", {"X-Session-Key": rb["key"]}),
                              ("same_length_wrong_key", {"X-Session-Key": wrong})):
            for method, path, body in (("GET", "state", None), ("PATCH", "params", {}),
                                       ("POST", "reset", None), ("POST", "step", {"steps": 1}),
                                       ("DELETE", "", None)):
                url = f"/api/sessions/{sid}" + (f"/{path}" if path else "")
                st = b.request(method, url, headers=headers,
                               json=body if body is not None else None).status_code
                tries[f"{name}:{st}"] += 1
        out["foreign_session_calls"] = dict(tries)
        listed = b.get("/api/sessions").json()
        ids = [s["id"] for s in (listed["sessions"] if isinstance(listed, dict) else listed)]
        out["student_b_lists"] = {"own": rb["id"] in ids, "a_visible": sid in ids}
        out["owner_with_key"] = a.get(f"/api/sessions/{sid}/state",
                                      headers={"X-Session-Key": key}).status_code
        out["default_routes_for_student"] = a.get("/api/params").status_code
        out["health_ids_shown_to_student"] = bool(a.get("/api/health").json().get("session_load"))
        every = lecturer.get("/api/sessions").json()
        ids = [s["id"] for s in (every["sessions"] if isinstance(every, dict) else every)]
        out["lecturer_lists_both"] = sid in ids and rb["id"] in ids
        out["lecturer_ends_a"] = lecturer.delete(f"/api/sessions/{sid}").status_code
        b.delete(f"/api/sessions/{rb['id']}", headers={"X-Session-Key": rb["key"]})
    with client(ADDR["create"], base) as c:
        got = Counter(c.post("/api/sessions").status_code for _ in range(10))
        out["ten_creations_from_one_address"] = dict(got)
    return out


def forwarding(base: str, port: int) -> dict:
    out = {}
    with client(ADDR["forward_victim"], base) as v:
        sessions = [v.post("/api/sessions").json() for _ in range(2)]
    worker = next((s for s in sessions if s["id"].startswith("w")), None)
    if worker is None:
        return {"error": f"no worker session among {[s['id'] for s in sessions]}"}
    sid, key = worker["id"], worker["key"]
    held = []
    for _ in range(16):
        s = raw(ADDR["forward"], port, timeout=0.05)
        s.sendall(f"POST /api/sessions/{sid}/step HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n"
                  f"Authorization: Bearer {TOKEN}\r\nContent-Type: application/json\r\n"
                  f"Content-Length: 1000\r\n\r\n".encode())
        held.append(s)
    time.sleep(0.5)
    with client(ADDR["forward_victim"], base) as v:
        t0 = time.perf_counter()
        out["step_while_16_bodies_never_come"] = v.post(
            f"/api/sessions/{sid}/step", json={"steps": 1},
            headers={"X-Session-Key": key}).status_code
        out["step_ms"] = round(1000 * (time.perf_counter() - t0))
    for s in held:
        s.close()
    bad = Counter()
    for path in (f"/api/sessions/{sid}/../../params", f"/api/sessions/{sid}/..%2F..%2Fparams",
                 "/api/sessions/w1-x/../../docs", "/api/sessions/w1-%0d%0aX/state",
                 "/api/sessions/w1-%00/state", "/api/sessions/w1-%09/state",
                 "/api/sessions/w1-%7f/state", "/api/sessions/w1-x%2F..%2F..%2Fparams/state"):
        # send the path as written: httpx would normalise ../
        s = raw(ADDR["paths"], port, timeout=10)
        s.sendall(f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nAuthorization: Bearer "
                  f"{TOKEN}\r\nConnection: close\r\n\r\n".encode())
        try:
            line = s.recv(100).split(b"\r\n", 1)[0].decode()
            bad[line.split(" ")[1] if " " in line else line] += 1
        except TimeoutError:
            bad["timeout"] += 1
        s.close()
    out["hostile_paths"] = dict(bad)
    with client(ADDR["forward_victim"], base) as v:
        for s in sessions:
            v.delete(f"/api/sessions/{s['id']}", headers={"X-Session-Key": s["key"]})
    return out


def calibration_flood(base: str, server_pid: int, pairs: int = 150) -> dict:
    with client(ADDR["calib"], base, token=ADMIN) as c:
        rest = c.get("/api/state").json()["rest_positions"]
        cases = [{"loads": [{"particle": (7 * i) % len(rest), "force": [0.0, 0.0, 0.5]}],
                  "positions": [[x + 1e-4 * i for x in q] for q in rest]} for i in range(16)]
        measurement = {"sigma": 0.1, "cases": cases}
        size = len(json.dumps(measurement))
        proc = psutil.Process(server_pid)
        tree = [proc, *proc.children(recursive=True)]
        rss0 = sum(p.memory_info().rss for p in tree) / 2**20
        got = Counter()
        t0 = time.perf_counter()
        for _ in range(pairs):
            r = c.post("/api/calibrate", json={"measurement": measurement,
                                                "fit": ["structural.k"], "starts": 8})
            got[f"post:{r.status_code}"] += 1
            if r.status_code == 202:
                job = r.json()["id"]
                got[f"delete:{c.delete(f'/api/calibrate/{job}').status_code}"] += 1
        took = time.perf_counter() - t0
        time.sleep(3.0)
        tree = [proc, *proc.children(recursive=True)]
        rss1 = sum(p.memory_info().rss for p in tree) / 2**20
        for p in tree:
            p.cpu_percent(None)
        time.sleep(5.0)
        cpu = sum(p.cpu_percent(None) for p in tree) / 100
    return {"pairs": pairs, "payload_bytes": size, "statuses": dict(got),
            "seconds": round(took, 1), "rss_mb_before": round(rss0), "rss_mb_after": round(rss1),
            "cores_used_5_s_later": round(cpu, 2)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tissue_tools.attack", description=__doc__)
    p.add_argument("--private", action="store_true", help="a private-mode server with workers")
    args = p.parse_args(argv)
    extra = ["--token", TOKEN]
    if args.private:
        extra += ["--mode", "private", "--workers", "2", "--max-sessions", "6",
                  "--admin-token", ADMIN]
    env = {**os.environ, "TISSUE_TOKEN": TOKEN}
    srv = ServerProcess("heart", extra_args=extra, env=env, host="0.0.0.0").start()
    base = srv.api_url.replace("0.0.0.0", "127.0.0.1")
    port = urllib.parse.urlsplit(base).port
    report: dict = {"mode": "private" if args.private else "shared"}
    try:
        probes = [("phishing", lambda: phishing(base)),
                  ("same_length_tokens", lambda: same_length_tokens(base)),
                  ("guesses", lambda: guesses(base)),
                  ("silent_sockets", lambda: silent_sockets(base, port)),
                  ("slowloris", lambda: slowloris(port)),
                  ("bodies", lambda: bodies(base, port)),
                  ("websockets", lambda: websocket_checks(base))]
        if args.private:
            probes += [("students", lambda: students(base)),
                       ("forwarding", lambda: forwarding(base, port)),
                       ("calibration_flood", lambda: calibration_flood(base, srv.pid))]
        else:
            probes += [("long_steps", lambda: long_steps(base))]
        for name, probe in probes:
            t0 = time.perf_counter()
            try:
                report[name] = probe()
            except Exception as exc:  # noqa: BLE001 - a probe that breaks is a finding
                report[name] = {"probe_error": f"{type(exc).__name__}: {exc}"}
            report[name]["probe_s"] = round(time.perf_counter() - t0, 1)
            print(f"{name}: done", file=sys.stderr, flush=True)
        procs = [psutil.Process(srv.pid), *psutil.Process(srv.pid).children(recursive=True)]
        t0 = time.perf_counter()
        srv.proc.send_signal(signal.SIGTERM)
        srv.proc.wait(30)
        report["sigterm_stop_s"] = round(time.perf_counter() - t0, 2)
        report["processes_left"] = len(psutil.wait_procs(procs, timeout=5)[1])
    finally:
        srv.stop()
    log = srv.log()
    report["log"] = {"token_in_log": TOKEN in log or ADMIN in log,
                     "tracebacks": log.count("Traceback"), "lines": log.count("\n")}
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
