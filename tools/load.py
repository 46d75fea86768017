"""Load test: many viewer clients plus REST polling against a real ``tissue serve``.

``tissue load [--minutes 5] [--clients 10] [--rest-hz 20] [--scene heart] [--json FILE]``

Starts ``tissue serve --headless`` as a child process on free 127.0.0.1 ports
(so the resident memory measured is the server's alone), then, from this
process, for the whole run:

- ``--clients`` websocket viewer clients: each speaks viser's protocol as far as
  a browser must to count as connected (the ``viser-v<version>`` subprotocol
  and one camera message), then reads every message the server streams and
  counts messages and bytes. Client 0 also decodes every message (viser's
  hybrid wire format: zstd-compressed msgpack + raw arrays), counts the mesh
  vertex updates it received and checks that every number in them is finite.
- one REST poller: ``GET /api/state`` at ``--rest-hz`` (latency, status,
  finite positions) and ``GET /api/health`` once a second (the server's own
  frame rate: its simulation loop's achieved frames per second).
- the server's resident set size (RSS, MiB) every ``--sample`` seconds.

The JSON report (``--json FILE``; a summary goes to stdout) holds RSS over
time, frame rates, REST latency, errors, and the verdict (``passed``): no
errors, no client disconnected, no stall (a REST answer and a websocket
message at least every ``STALL_LIMIT_S``), RSS growth after warm-up below
``--max-growth-mb``, and the median server frame rate at least
``FPS_HELD_FRACTION`` of its target. Exit status 0 when passed, 1 when not,
2 for bad options.

The building blocks (:class:`ServerProcess` here, the websocket client
:class:`tissue_tools.viser_client.ViewerClient`) are shared with ``tissue soak``
(:mod:`tissue_tools.soak`) and the reliability tests. Only 127.0.0.1 is ever used.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from tissue.errors import ParameterError
from tissue.files import write_file_text
from tissue_tools.viser_client import GAP_REPORT_S, ViewerClient

LOCALHOST = "127.0.0.1"
STALL_LIMIT_S = 2.0
FPS_HELD_FRACTION = 0.8
START_TIMEOUT_S = 90.0


# ----------------------------------------------------------------------- server process
def free_port() -> int:
    """A 127.0.0.1 port that was free a moment ago (viser moves on to +1 when it is taken)."""
    with contextlib.closing(socket.socket(socket.AF_INET, socket.SOCK_STREAM)) as s:
        s.bind((LOCALHOST, 0))
        return int(s.getsockname()[1])


class ServerProcess:
    """``tissue serve --headless`` in a child process on free 127.0.0.1 ports.

    ``start()`` waits for both printed URLs; ``rss_mb()`` is the child's
    resident set size (MiB); ``stop()`` sends SIGTERM (the documented way to
    stop it) and returns the exit status. stderr goes to ``log_path`` (a temp
    file by default); ``log()`` reads it. ``host=None`` leaves ``--host`` to its default."""

    def __init__(self, scene: str = "heart", *, extra_args: Sequence[str] = (),
                 env: dict | None = None, log_path: str | Path | None = None,
                 host: str | None = LOCALHOST) -> None:
        self.scene = scene
        self.extra_args = list(extra_args)
        self.env = env
        self.host = host
        self.log_path = Path(log_path) if log_path else Path(
            tempfile.mkstemp(prefix="tissue-serve-", suffix=".log")[1])
        self.proc: subprocess.Popen | None = None
        self.viewer_url = ""
        self.api_url = ""
        self.stdout_lines: list[str] = []
        self._ready = threading.Event()

    def command(self) -> list[str]:
        host = [] if self.host is None else ["--host", self.host]
        return [sys.executable, "-m", "tissue_app.cli", "serve", "--headless", "--scene", self.scene,
                *host, "--port", str(free_port()),
                *self.extra_args]

    def start(self, timeout: float = START_TIMEOUT_S) -> ServerProcess:
        env = dict(os.environ if self.env is None else self.env)
        env.setdefault("PYTHONUNBUFFERED", "1")
        self._log = open(self.log_path, "w", encoding="utf-8")  # noqa: SIM115 - closed in stop
        self.proc = subprocess.Popen(self.command(), stdout=subprocess.PIPE, stderr=self._log,
                                     stdin=subprocess.DEVNULL, text=True, env=env)
        threading.Thread(target=self._read_stdout, daemon=True).start()
        deadline = time.time() + timeout
        while time.time() < deadline and not self._ready.is_set():
            if self.proc.poll() is not None:
                break
            self._ready.wait(0.1)
        if not self._ready.is_set():
            code = self.proc.poll()
            self.stop()
            raise RuntimeError(f"tissue serve did not start (exit {code}): {self.log()[-2000:]}")
        return self

    def _read_stdout(self) -> None:
        assert self.proc is not None and self.proc.stdout is not None
        for line in self.proc.stdout:
            line = line.rstrip("\n")
            self.stdout_lines.append(line)
            if line.startswith("viewer:"):
                self.viewer_url = line.split(None, 1)[1].strip()
            elif line.startswith("api:"):
                url = line.split()[1].strip()  # http://HOST:PORT/api: the routes' base is /
                self.api_url = url[:-3] if url.endswith("/api") else url
            if self.viewer_url and self.api_url:
                self._ready.set()

    @property
    def pid(self) -> int:
        assert self.proc is not None
        return self.proc.pid

    def rss_mb(self) -> float:
        import psutil

        return psutil.Process(self.pid).memory_info().rss / 2**20

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self, timeout: float = 20.0) -> int | None:
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        with contextlib.suppress(Exception):
            self._log.close()
        return self.proc.returncode

    def log(self) -> str:
        try:
            return self.log_path.read_text(encoding="utf-8", errors="replace")
        except OSError:
            return ""

    def __enter__(self) -> ServerProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def log_problems(text: str) -> list[str]:
    """Lines of a server log that report a problem (tracebacks, errors, warnings)."""
    keys = ("Traceback", "ERROR", "Error", "WARNING", "Exception")
    return [ln for ln in text.splitlines() if any(k in ln for k in keys)]


# ----------------------------------------------------------------------- helpers
def percentiles(values: Sequence[float]) -> dict[str, float]:
    """median / p95 / max of a list (zeros when empty)."""
    if not values:
        return {"median": 0.0, "p95": 0.0, "max": 0.0, "n": 0}
    a = np.asarray(values, dtype=float)
    return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95)),
            "max": float(a.max()), "n": int(a.size)}


def rss_growth(samples: Sequence[tuple[float, float]], warmup_s: float) -> dict[str, float]:
    """RSS growth after warm-up: median of the last quarter minus median of the first
    quarter of the samples taken after ``warmup_s`` (MiB), and the least-squares slope
    (MiB per minute) over the same samples."""
    pts = [(t, m) for t, m in samples if t >= warmup_s] or list(samples)
    if len(pts) < 2:
        return {"growth_mb": 0.0, "slope_mb_per_min": 0.0}
    q = max(1, len(pts) // 4)
    first = statistics.median(m for _, m in pts[:q])
    last = statistics.median(m for _, m in pts[-q:])
    t = np.array([p[0] for p in pts])
    m = np.array([p[1] for p in pts])
    slope = float(np.polyfit(t, m, 1)[0] * 60.0) if np.ptp(t) > 0 else 0.0
    return {"growth_mb": float(last - first), "slope_mb_per_min": slope}


class RestPoller:
    """``GET /api/state`` at ``hz`` and ``/api/health`` every second (httpx, async)."""

    def __init__(self, api_url: str, hz: float, t0: float) -> None:
        self.api_url = api_url.rstrip("/")
        self.hz = hz
        self.t0 = t0
        self.latency_ms: list[float] = []
        self.health_ms: list[float] = []
        self.fps: list[tuple[float, float]] = []
        self.target_fps = 0.0
        self.ok = 0
        self.errors: list[str] = []
        self.nonfinite = 0
        self.gap_max_s = 0.0
        self.gaps: list[tuple[float, float]] = []
        self.retries = 0
        self._last_ok = time.perf_counter()
        self.last_state: dict | None = None

    async def get(self, client: Any, path: str) -> Any:
        """GET ``path``, retried once when the server closed an idle keep-alive connection
        just as it was reused (an HTTP/1.1 race every client meets; counted in
        ``retries``, not an error unless the retry fails too)."""
        import httpx

        try:
            return await client.get(path)
        except httpx.RemoteProtocolError:
            self.retries += 1
            return await client.get(path)

    def _gap(self) -> None:
        now = time.perf_counter()
        gap = now - self._last_ok
        self.gap_max_s = max(self.gap_max_s, gap)
        if gap > GAP_REPORT_S and len(self.gaps) < 100:
            self.gaps.append((round(time.time(), 2), round(gap, 3)))
        self._last_ok = now

    async def run(self, stop: asyncio.Event) -> None:
        import httpx

        period = 1.0 / self.hz
        next_t = time.perf_counter()
        next_health = next_t
        async with httpx.AsyncClient(base_url=self.api_url, timeout=10.0) as client:
            while not stop.is_set():
                now = time.perf_counter()
                if now >= next_health:
                    next_health += 1.0
                    await self._health(client)
                t = time.perf_counter()
                try:
                    r = await self.get(client, "/api/state")
                    ms = (time.perf_counter() - t) * 1e3
                    if r.status_code != 200:
                        self.errors.append(f"{self._t():.1f}s GET /api/state -> {r.status_code}")
                    else:
                        st = r.json()
                        pos = np.asarray(st["positions"], dtype=float)
                        self.nonfinite += int(pos.size - np.count_nonzero(np.isfinite(pos)))
                        self.latency_ms.append(ms)
                        self.ok += 1
                        self.last_state = st
                        self._gap()
                except Exception as exc:  # noqa: BLE001 - counted as an error
                    self.errors.append(f"{self._t():.1f}s GET /api/state: {type(exc).__name__}: "
                                       f"{exc}")
                next_t += period
                delay = next_t - time.perf_counter()
                if delay > 0:
                    with contextlib.suppress(asyncio.TimeoutError):
                        await asyncio.wait_for(stop.wait(), delay)
                else:
                    next_t = time.perf_counter()

    async def _health(self, client: Any) -> None:
        t = time.perf_counter()
        try:
            r = await self.get(client, "/api/health")
            self.health_ms.append((time.perf_counter() - t) * 1e3)
            if r.status_code != 200:
                self.errors.append(f"{self._t():.1f}s GET /api/health -> {r.status_code}")
                return
            h = r.json()
            self.fps.append((round(self._t(), 2), float(h["fps"])))
            self._gap()
        except Exception as exc:  # noqa: BLE001 - counted as an error
            self.errors.append(f"{self._t():.1f}s GET /api/health: {type(exc).__name__}: {exc}")

    def _t(self) -> float:
        return time.perf_counter() - self.t0


async def sample_rss(server: ServerProcess, t0: float, every: float, out: list,
                     stop: asyncio.Event) -> None:
    """Append (seconds since t0, RSS MiB) every ``every`` seconds until ``stop``."""
    while not stop.is_set():
        with contextlib.suppress(Exception):
            out.append((round(time.perf_counter() - t0, 2), round(server.rss_mb(), 2)))
        with contextlib.suppress(asyncio.TimeoutError):
            await asyncio.wait_for(stop.wait(), every)


def _check_options(seconds: float, clients: int, rest_hz: float, sample_s: float) -> None:
    if not (math.isfinite(seconds) and seconds > 0):
        raise ParameterError(f"duration {seconds!r} s: expected a positive number")
    if not 1 <= clients <= 100:
        raise ParameterError(f"--clients {clients}: expected 1..100")
    if not (math.isfinite(rest_hz) and 0 < rest_hz <= 200):
        raise ParameterError(f"--rest-hz {rest_hz}: expected 0 < rate <= 200")
    if not (math.isfinite(sample_s) and 0.1 <= sample_s <= 600):
        raise ParameterError(f"--sample {sample_s}: expected 0.1..600 s")


# ----------------------------------------------------------------------- the load test
async def _load(server: ServerProcess, seconds: float, n_clients: int, rest_hz: float,
                sample_s: float) -> dict:
    t0 = time.perf_counter()
    stop = asyncio.Event()
    rss: list[tuple[float, float]] = []
    clients = [ViewerClient(server.viewer_url, decode=(i == 0), name=f"client-{i}")
               for i in range(n_clients)]
    errors: list[str] = []
    for c in clients:
        try:
            await c.connect()
        except Exception as exc:  # noqa: BLE001 - reported
            errors.append(f"{c.name}: could not connect: {type(exc).__name__}: {exc}")
    poller = RestPoller(server.api_url, rest_hz, t0)
    tasks = [asyncio.ensure_future(poller.run(stop)),
             asyncio.ensure_future(sample_rss(server, t0, sample_s, rss, stop))]
    stall_s = 0.0
    end = t0 + seconds
    while time.perf_counter() < end:
        await asyncio.sleep(min(0.5, max(0.0, end - time.perf_counter())))
        live = [c for c in clients if c.ws is not None and not c.closed_by_server]
        if live:
            stall_s = max(stall_s, min(c.stalled_for() for c in live))
        if not server.alive():
            errors.append(f"{time.perf_counter() - t0:.1f}s: the server process exited")
            break
    stop.set()
    await asyncio.gather(*tasks, return_exceptions=True)
    elapsed = time.perf_counter() - t0
    per_client = []
    for c in clients:
        per_client.append({
            "name": c.name, "messages": c.messages, "bytes": c.bytes,
            "messages_per_s": c.messages / elapsed, "mib_per_s": c.bytes / elapsed / 2**20,
            "max_gap_s": c.gap_max_s, "gaps": c.gaps, "disconnected": c.closed_by_server})
        errors.extend(c.errors)
    c0 = clients[0]
    for c in clients:
        await c.close()
    return {"elapsed_s": elapsed, "rss": rss, "clients": per_client, "poller": poller,
            "errors": errors, "stall_s": stall_s, "mesh_updates": c0.mesh_updates,
            "nonfinite_ws": c0.nonfinite, "message_types": c0.types}


def run_with_server(scene: str, body, warm: float) -> dict:
    """Start a fresh ``tissue serve`` child on ``scene``, ``asyncio.run(body(server))``, stop it.

    body: async function of the ServerProcess whose result has an ``"rss"`` list of
    (seconds, MiB) samples. warm: seconds of samples left out of the growth figure.
    Returns ``{"res": body's result, "machine": cpus and load averages before / after,
    "rss_mb": {start, end, max, warmup_s, growth..., samples}, "exit_code", "problems":
    error lines of the child's log}`` (shared by the load and soak reports).
    """
    machine = {"cpus": os.cpu_count(), "loadavg_start": os.getloadavg(),
               "started_unix": round(time.time(), 2)}
    server = ServerProcess(scene)
    server.start()
    try:
        rss_start = server.rss_mb()
        res = asyncio.run(body(server))
        rss_end = server.rss_mb() if server.alive() else None
    finally:
        code = server.stop()
    machine["loadavg_end"] = os.getloadavg()
    rss = {"start": round(rss_start, 2), "end": None if rss_end is None else round(rss_end, 2),
           "max": max((m for _, m in res["rss"]), default=rss_start), "warmup_s": warm,
           **rss_growth(res["rss"], warm), "samples": res["rss"]}
    return {"res": res, "machine": machine, "rss_mb": rss, "exit_code": code,
            "problems": log_problems(server.log())}


def run_load(seconds: float = 300.0, clients: int = 10, rest_hz: float = 20.0,
             scene: str = "heart", sample_s: float = 5.0, warmup_s: float | None = None,
             max_growth_mb: float = 50.0) -> dict:
    """Run the load test against a fresh ``tissue serve`` child process; returns the report.

    seconds: duration; clients: websocket viewer clients; rest_hz: ``/api/state`` polls
    per second; sample_s: RSS sampling period (s); warmup_s: samples before this are
    left out of the growth figure (default: 20 % of the run, at most 60 s);
    max_growth_mb: RSS growth (MiB) after warm-up that still passes."""
    _check_options(seconds, clients, rest_hz, sample_s)
    warm = min(60.0, 0.2 * seconds) if warmup_s is None else float(warmup_s)
    run = run_with_server(scene, lambda server: _load(server, seconds, clients, rest_hz, sample_s), warm)
    res, problems, rss = run["res"], run["problems"], run["rss_mb"]
    poller: RestPoller = res["poller"]
    elapsed = res["elapsed_s"]
    fps_vals = [f for _, f in poller.fps[2:]] or [f for _, f in poller.fps]
    target = 60.0
    client_rates = [c["messages_per_s"] for c in res["clients"]]
    errors = res["errors"] + poller.errors + [f"server log: {ln}" for ln in problems[:50]]
    report = {
        "command": "load",
        "scene": scene,
        "duration_s": round(elapsed, 2),
        "clients": clients,
        "rest_hz": rest_hz,
        "server_pid_exit_code": run["exit_code"],
        "rss_mb": rss,
        "server_fps": {**percentiles(fps_vals), "min": min(fps_vals, default=0.0),
                       "target": target, "samples": poller.fps},
        "viewer": {
            "mesh_updates_per_s_client0": res["mesh_updates"] / elapsed,
            "messages_per_s": percentiles(client_rates),
            "mib_per_s_total": sum(c["mib_per_s"] for c in res["clients"]),
            "max_gap_s": max((c["max_gap_s"] for c in res["clients"]), default=0.0),
            "disconnected": sum(c["disconnected"] for c in res["clients"]),
            "nonfinite_values_client0": res["nonfinite_ws"],
            "message_types_client0": res["message_types"],
            "per_client": res["clients"],
        },
        "rest": {"requests_ok": poller.ok, "achieved_hz": poller.ok / elapsed,
                 "latency_ms": percentiles(poller.latency_ms),
                 "health_latency_ms": percentiles(poller.health_ms),
                 "max_gap_s": poller.gap_max_s, "gaps": poller.gaps,
                 "keepalive_retries": poller.retries,
                 "nonfinite_values": poller.nonfinite},
        "machine": run["machine"],
        "errors": errors[:200],
        "error_count": len(errors),
    }
    checks = {
        "no_errors": not errors,
        "no_disconnects": report["viewer"]["disconnected"] == 0,
        "no_stall": max(poller.gap_max_s, report["viewer"]["max_gap_s"], res["stall_s"])
        < STALL_LIMIT_S,
        "finite": res["nonfinite_ws"] == 0 and poller.nonfinite == 0,
        "memory_bounded": rss["growth_mb"] < max_growth_mb,
        "frame_rate_held": report["server_fps"]["median"] >= FPS_HELD_FRACTION * target,
        "rest_rate_held": poller.ok / elapsed >= 0.8 * rest_hz,
    }
    report["checks"] = checks
    report["passed"] = all(checks.values())
    return report


def write_report(report: dict, json_path: str | None) -> None:
    """Write the report as JSON to ``json_path`` (``-`` or None: stdout)."""
    text = json.dumps(report, indent=2, allow_nan=False)
    if json_path and json_path != "-":
        _check_json_path(json_path)
        write_file_text(Path(json_path).expanduser(), text + "\n")
    else:
        sys.stdout.write(text + "\n")


def _check_json_path(json_path: str | None) -> None:
    if json_path and json_path != "-":
        parent = Path(json_path).expanduser().resolve().parent
        if not parent.is_dir():
            raise ParameterError(f"--json {json_path}: directory {parent} does not exist")


def main(minutes: float = 5.0, clients: int = 10, rest_hz: float = 20.0, scene: str = "heart",
         json_path: str | None = None, sample_s: float = 5.0, seconds: float | None = None,
         max_growth_mb: float = 50.0) -> int:
    """``tissue load``: run, write the JSON, print a summary; 0 when every check passed."""
    duration = float(seconds) if seconds is not None else float(minutes) * 60.0
    _check_options(duration, clients, rest_hz, sample_s)
    _check_json_path(json_path)
    from tissue.scene import resolve_scene

    resolve_scene(scene)  # a bad scene is a user error before anything starts
    report = run_load(duration, clients, rest_hz, scene, sample_s, max_growth_mb=max_growth_mb)
    if json_path:
        write_report(report, json_path)
    out = sys.stderr if not json_path or json_path == "-" else sys.stdout
    r, f, v = report["rss_mb"], report["server_fps"], report["viewer"]
    print(f"load: {clients} clients + REST {rest_hz:g} Hz for {report['duration_s']:.0f} s "
          f"({scene})", file=out)
    print(f"  RSS MiB start {r['start']:.1f} end {r['end'] or 0:.1f} max {r['max']:.1f} "
          f"growth after warm-up {r['growth_mb']:+.1f} ({r['slope_mb_per_min']:+.2f}/min)",
          file=out)
    print(f"  server fps median {f['median']:.1f} min {f['min']:.1f} (target {f['target']:.0f}); "
          f"client 0 mesh updates {v['mesh_updates_per_s_client0']:.1f}/s; "
          f"{v['mib_per_s_total']:.1f} MiB/s to all clients", file=out)
    rest = report["rest"]
    print(f"  REST {rest['achieved_hz']:.1f} Hz, latency median "
          f"{rest['latency_ms']['median']:.1f} ms p95 {rest['latency_ms']['p95']:.1f} ms max "
          f"{rest['latency_ms']['max']:.1f} ms", file=out)
    print(f"  errors {report['error_count']}, checks {report['checks']}, "
          f"{'PASSED' if report['passed'] else 'FAILED'}", file=out)
    return 0 if report["passed"] else 1


__all__ = ["ServerProcess", "RestPoller", "run_load", "main", "free_port", "rss_growth",
           "log_problems", "percentiles", "write_report"]
