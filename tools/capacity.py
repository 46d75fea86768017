"""Capacity of one machine in private mode: N viewer tabs, each dragging its own tissue.

``tissue load --mode private --clients N [--minutes M | --seconds S] [--json FILE]``

Starts ``tissue serve --headless --mode private --max-sessions N+1 --sessions-per-client N+1``
(every tab comes from one address here) as a child process on
free 127.0.0.1 ports, then from this process:

- N websocket viewer clients (:class:`TabClient`, viser's protocol as far as a browser
  speaks it): each gets its own session, learns its scope from the messages it receives
  (the streamed mesh's ``owner``, its first vertices), and drags its own tissue: a press on
  a surface vertex near the middle, a pointer circling around it at ``DRAG_HZ`` updates per
  second for ``DRAG_S`` seconds, a release, ``REST_S`` at rest, again. Each decodes every
  frame and counts mesh vertex updates (and NaN / inf values).
- ``GET /api/sessions`` once a second: every session's server frame time (median / p95 of
  its last 240 frames) and achieved frame rate.
- the server's CPU time (user + system, psutil) and resident set size every ``--sample``
  seconds.

The report: per-client mesh updates/s, per-session frame time percentiles, CPU (% of one
core and ms of CPU per frame per session) and RSS over time, errors, and ``held``: whether
every client kept at least ``TARGET_UPDATES_PER_S`` updates/s. ``--sweep 1,2,4,8`` runs one
fresh server per N and prints the capacity table (docs/classroom.md's). The load generator runs
on the same machine and its CPU is reported too (``client_cpu_pct``): on a small machine it
competes with the server, so the figures are a lower bound of the server alone.

Exit status: 0 when every client held the target rate and there were no errors, 1 when
not, 2 for bad options.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import re
import time

import numpy as np

from tissue.errors import ParameterError
from tissue_tools.load import ServerProcess, log_problems, percentiles, write_report
from tissue_tools.tab_client import TabClient, private_drag_message

TARGET_UPDATES_PER_S = 30.0
DRAG_HZ = 30.0
DRAG_S = 3.0
REST_S = 1.0
#: Pull of the drag: the pointer sits this fraction of the surface's radius off the press.
PULL = 0.15
#: Seconds at the start left out of the rates (session build, JIT, first frames).
WARMUP_S = 5.0


async def _drive(client: TabClient, stop: asyncio.Event, phase0: float) -> None:
    """Drag the client's own tissue until ``stop``: press, circle, release, rest."""
    await asyncio.sleep(phase0)
    while not stop.is_set() and (client.vertices is None or client.owner is None):
        await asyncio.sleep(0.1)
    if client.vertices is None:
        return
    v = client.vertices.astype(np.float64)
    centre = v.mean(axis=0)
    i = int(np.argmin(np.linalg.norm(v - centre, axis=1)))
    hit = v[i]
    radius = float(np.linalg.norm(v - centre, axis=1).max())
    n = np.cross(v[1] - v[0], v[-1] - v[0])
    n = n / (np.linalg.norm(n) or 1.0)
    a = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    while not stop.is_set():
        with contextlib.suppress(Exception):
            await client.drag_own("start", hit, hit)
            t0 = time.perf_counter()
            while not stop.is_set() and time.perf_counter() - t0 < DRAG_S:
                ang = 2 * math.pi * (time.perf_counter() - t0) / DRAG_S
                ptr = hit + PULL * radius * (0.6 * n + math.cos(ang) * a + math.sin(ang) * b)
                await client.drag_own("update", hit, ptr)
                await asyncio.sleep(1.0 / DRAG_HZ)
            await client.drag_own("end", hit, hit)
        with contextlib.suppress(asyncio.TimeoutError):
            await asyncio.wait_for(stop.wait(), REST_S)


async def _poll_sessions(api_url: str, t0: float, out: list, errors: list,
                         stop: asyncio.Event) -> None:
    import httpx

    async with httpx.AsyncClient(base_url=api_url.rstrip("/"), timeout=10.0) as http:
        while not stop.is_set():
            try:
                r = await http.get("/api/sessions")
                if r.status_code == 200:
                    out.append((round(time.perf_counter() - t0, 2), r.json()))
                else:
                    errors.append(f"GET /api/sessions -> {r.status_code}")
            except Exception as exc:  # noqa: BLE001 - reported
                errors.append(f"GET /api/sessions: {type(exc).__name__}: {exc}")
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(stop.wait(), 1.0)


#: a worker's session id starts with its prefix ("w1-"); the main process's have none
_WORKER_ID = re.compile(r"w[1-9][0-9]?-")


def _process_key(proc) -> str:
    """Which of the server's processes ``proc`` (psutil) is: "main", or a worker's session
    prefix ("w1-", ...), from its command line."""
    argv = proc.cmdline()
    if "--session-prefix" in argv[:-1]:
        return argv[argv.index("--session-prefix") + 1] or "main"
    return "main"


async def _sample_process(pid: int, t0: float, every: float, out: list,
                          stop: asyncio.Event) -> None:
    """(s since t0, RSS MiB, server CPU % of one core since the last sample, this process's
    CPU %, {process key: its CPU %}) every ``every`` seconds. The server's figures include
    its worker processes (``--workers``: its children; keys as :func:`_process_key`)."""
    import psutil

    srv, me = psutil.Process(pid), psutil.Process(os.getpid())
    procs = {_process_key(p): p for p in [srv, *srv.children(recursive=True)]}

    def cpu() -> dict[str, float]:
        return {k: sum(p.cpu_times()[:2]) for k, p in procs.items()}

    def rss() -> float:
        return sum(p.memory_info().rss for p in procs.values())

    last = (time.perf_counter(), cpu(), sum(me.cpu_times()[:2]))
    while not stop.is_set():
        with contextlib.suppress(asyncio.TimeoutError):
            await asyncio.wait_for(stop.wait(), every)
        with contextlib.suppress(Exception):
            now = (time.perf_counter(), cpu(), sum(me.cpu_times()[:2]))
            dt = now[0] - last[0]
            each = {k: round(100 * (now[1][k] - last[1][k]) / dt, 1) for k in now[1]}
            out.append((round(now[0] - t0, 2), round(rss() / 2**20, 1),
                        round(sum(each.values()), 1),
                        round(100 * (now[2] - last[2]) / dt, 1), each))
            last = now


def _by_process(steady: list, tabs: list[dict]) -> dict:
    """Each server process's median CPU (% of one core) over the ``steady`` samples, its tab
    sessions' frames per second and the CPU per frame (ms): the cost of a session frame in
    the process that computes it (a worker's; the main process also runs the front)."""
    out = {}
    for key in sorted({k for p in steady for k in p[4]}):
        cpu = float(np.median([p[4][key] for p in steady if key in p[4]]))
        fps = sum(s["fps"] for s in tabs
                  if (key == "main" and not _WORKER_ID.match(s["id"])) or s["id"].startswith(key))
        out[key] = {"cpu_pct_one_core": round(cpu, 1), "session_fps": round(fps, 1),
                    "cpu_ms_per_session_frame": round(10.0 * cpu / fps, 3) if fps else None}
    return out


async def _run(server: ServerProcess, seconds: float, n: int, sample_s: float,
               dragging: int, page_beat: bool = True) -> dict:
    t0 = time.perf_counter()
    stop = asyncio.Event()
    errors: list[str] = []
    clients = [TabClient(server.viewer_url, name=f"client-{i}", page_beat=page_beat)
               for i in range(n)]
    for c in clients[dragging:]:
        c.drags = False
    for c in clients:
        try:
            await c.connect()
        except Exception as exc:  # noqa: BLE001 - reported
            errors.append(f"{c.name}: could not connect: {type(exc).__name__}: {exc}")
    sessions: list = []
    proc: list = []
    tasks = [asyncio.ensure_future(_drive(c, stop, 0.05 * i))
             for i, c in enumerate(clients) if c.drags]
    tasks += [asyncio.ensure_future(_poll_sessions(server.api_url, t0, sessions, errors, stop)),
              asyncio.ensure_future(_sample_process(server.pid, t0, sample_s, proc, stop))]
    t_count = t0 + min(WARMUP_S, 0.3 * seconds)
    for c in clients:
        c.t_count = t_count
    end = t0 + seconds
    dragged: dict[str, bool] = {}
    while time.perf_counter() < end and server.alive():
        await asyncio.sleep(min(0.5, max(0.0, end - time.perf_counter())))
        if end - time.perf_counter() < 0.2 * seconds and not dragged:
            dragged = await _physics_active(server.api_url, clients)
    if not server.alive():
        errors.append("the server process exited")
    stop.set()
    await asyncio.gather(*tasks, return_exceptions=True)
    t_end = time.perf_counter()
    counted_s = t_end - t_count
    for c in clients:
        c.played_s = c.played_until(t_end)
        c.counted_s = counted_s
        errors.extend(c.errors)
        await c.close()
    return {"clients": clients, "counted_s": counted_s, "sessions": sessions, "proc": proc,
            "errors": errors, "dragged": dragged, "t0": t0, "t_count": t_count}


async def _physics_active(api_url: str, clients: list[TabClient]) -> dict[str, bool]:
    """Whether each client's own session runs physics now (its drag reached it), read
    through ``/api/sessions/{id}/state``: sampled a few times over ~1.5 s (the drags rest
    ``REST_S`` between circles)."""
    import httpx

    out: dict[str, bool] = {}
    async with httpx.AsyncClient(base_url=api_url.rstrip("/"), timeout=10.0) as http:
        for _ in range(6):
            for c in clients:
                if c.drags and c.session_id and not out.get(c.session_id):
                    r = await http.get(f"/api/sessions/{c.session_id}/state")
                    out[c.session_id] = r.status_code == 200 and r.json()["physics_active"]
            await asyncio.sleep(0.25)
    return out


def _streamed_rate(c: TabClient) -> float | None:
    """Mesh updates per second a tab received while its frames were streamed (the rest of
    the counted window its page played the beat itself); None when it was streamed for
    less than a second."""
    streamed = c.counted_s - c.played_s
    return c.counted / streamed if streamed >= 1.0 else None


def run_private(clients: int = 4, seconds: float = 60.0, scene: str = "heart",
                sample_s: float = 2.0, workers: str = "auto", dragging: int | None = None,
                page_beat: bool = True) -> dict:
    """One capacity run against a fresh private-mode server (``workers``: its
    ``--workers``, each process allowed every client); ``dragging`` of the ``clients``
    drag (default all), the others watch; ``page_beat``: the tabs play the beat of a tissue
    at rest themselves, as a browser does (False: every frame is streamed to them, as to a
    client without the page's evaluator); returns the report.

    A tab's ``updates_per_s`` is counted over the time it was streamed; ``page_played_share``
    is the share of the window its page played the beat (at the page's own display rate:
    tests/browser/test_page_beat.py)."""
    dragging = clients if dragging is None else dragging
    # every tab comes from 127.0.0.1 here: one address may hold them all (a class has many)
    server = ServerProcess(scene, extra_args=["--mode", "private", "--max-sessions",
                                              str(clients + 1), "--workers", str(workers),
                                              "--sessions-per-client", str(clients + 1),
                                              "--connections-per-client", str(clients + 8)])
    load_start = os.getloadavg()
    server.start()
    try:
        res = asyncio.run(_run(server, seconds, clients, sample_s, dragging, page_beat))
    finally:
        code = server.stop()
    load_end = os.getloadavg()
    problems = log_problems(server.log())
    cl: list[TabClient] = res["clients"]
    streamed = [_streamed_rate(c) for c in cl]
    rates = [r for r in streamed if r is not None]  # the tabs played throughout hold
    shares = [c.played_s / res["counted_s"] for c in cl]
    received = [c.counted / res["counted_s"] for c in cl]
    first = [round(c.first_update - res["t0"], 2) for c in cl if c.first_update < math.inf]
    bytes_s = [c.bytes_counted / res["counted_s"] for c in cl]
    last = res["sessions"][-1][1] if res["sessions"] else []
    tabs = [s for s in last if s["origin"] == "tab"]
    steady = [p for p in res["proc"] if p[0] >= min(WARMUP_S, 0.3 * seconds)] or res["proc"]
    cpu = float(np.median([p[2] for p in steady])) if steady else 0.0
    fps = sum(s["fps"] for s in tabs) or 1.0
    ms_per_frame = 10.0 * cpu / fps  # cpu % of one core -> ms of CPU per second / frames
    # per update a tab received: the figure frames a session leaves out (no tab would be sent
    # them) do not flatter, unlike the one per frame computed
    ms_per_update = 10.0 * cpu / (sum(received) or 1.0)
    errors = res["errors"] + [f"server log: {ln}" for ln in problems[:50]]
    p95 = [s["frame_ms_p95"] for s in tabs]
    # each tab's session's p95 by the tab's role (a watching tab's session computes ~1 frame/s,
    # so its 240 frames span its whole life, the session's start included)
    by_id = {s["id"]: s["frame_ms_p95"] for s in tabs}
    tab_p95 = [by_id.get(c.session_id) for c in cl]
    report = {
        "command": "load --mode private", "scene": scene, "clients": clients, "workers": workers,
        "duration_s": seconds, "counted_s": round(res["counted_s"], 2),
        "cpus": os.cpu_count(), "exit_code": code,
        # The machine's load averages (1, 5, 15 min): other work on it lowers the rates.
        "loadavg_start": load_start, "loadavg_end": load_end,
        "updates_per_s": {**percentiles(rates), "min": min(rates, default=0.0),
                          "per_client": [None if r is None else round(r, 2) for r in streamed]},
        "page_beat": page_beat,
        "page_played_share": {**_by_role(shares, cl), "per_client": [round(x, 3) for x in shares]},
        "updates_received_per_s": [round(r, 2) for r in received],
        # seconds from the first tab's connect to each tab's first mesh update (a class
        # logging in at once), and the warm-up after which updates are counted
        "first_update_s": {**percentiles(first), "never": len(cl) - len(first)},
        "count_from_s": round(res["t_count"] - res["t0"], 2),
        "dragging": dragging, "watching": clients - dragging,
        "updates_per_s_by_role": _by_role(streamed, cl),
        # websocket payload bytes per second received by each tab (after the warm-up)
        "bytes_per_s": {**_by_role(bytes_s, cl), "per_client": [round(b) for b in bytes_s]},
        "target_updates_per_s": TARGET_UPDATES_PER_S,
        "held": bool(cl) and min(rates, default=TARGET_UPDATES_PER_S) >= TARGET_UPDATES_PER_S
        and not errors and all(c.first_update < math.inf for c in cl),
        "sessions_seen": len(tabs), "distinct_owners": len({(c.session_id, c.owner) for c in cl}),
        # (a mesh's owner is a viser client id: unique per process, so with the session id)
        "sessions_dragged": sum(res["dragged"].values()),
        "session_frame_ms": {"median": [round(s["frame_ms"], 3) for s in tabs],
                             "p95": [round(x, 3) for x in p95],
                             "p95_max": max(p95, default=0.0),
                             "p95_by_role": _by_role(tab_p95, cl)},
        "session_fps": [round(s["fps"], 1) for s in tabs],
        "server_cpu_pct_one_core": cpu, "cpu_ms_per_session_frame": round(ms_per_frame, 3),
        "by_process": _by_process(steady, tabs),
        "server_cpu_pct_per_tab": round(cpu / max(1, clients), 2),
        "cpu_ms_per_update": round(ms_per_update, 3),
        "client_cpu_pct_one_core": float(np.median([p[3] for p in steady])) if steady else 0.0,
        "rss_mb": {"samples": [(p[0], p[1]) for p in res["proc"]],
                   "max": max((p[1] for p in res["proc"]), default=0.0)},
        "cpu_samples": [(p[0], p[2]) for p in res["proc"]],
        "nonfinite": sum(c.nonfinite for c in cl),
        "errors": errors[:200], "error_count": len(errors),
    }
    report["passed"] = report["held"] and report["nonfinite"] == 0 and \
        report["sessions_dragged"] == dragging
    return report


def _by_role(values: list[float | None], clients: list[TabClient]) -> dict:
    """min / median / max of ``values`` (one per client, None: none for that tab) for the
    dragging and the watching tabs (None for a role no tab has a value for)."""
    out = {}
    for role, drags in (("dragging", True), ("watching", False)):
        v = [x for x, c in zip(values, clients, strict=True) if c.drags == drags and x is not None]
        out[role] = ({"min": round(min(v), 2), "median": round(float(np.median(v)), 2),
                      "max": round(max(v), 2)} if v else None)
    return out


def compare_scheduling(n: int = 8, seconds: float = 10.0, scene: str = "heart",
                       fps: float = 60.0) -> dict:
    """Thread-per-session against one thread stepping every session round-robin, without a
    viewer: ``n`` simulations of ``scene``, each with a drag held (physics active), for
    ``seconds`` each way. Returns per way: CPU % of one core (this process), achieved frames
    per second per session (median, min) and frame time p50 / p95 (ms), the time of one
    ``advance`` + publish. Run it with nothing else on the machine."""
    import psutil

    from tissue.simulation import build_simulation
    from tissue_app.runtime.loop import SimulationLoop

    def sims() -> list:
        out = []
        for _ in range(n):
            sim = build_simulation(scene)
            v = sim.frame_info().vertices
            hit = v[len(v) // 2]
            sim.begin_drag("probe", hit, target=hit + np.array([0.0, 0.0, 3.0]))
            out.append(sim)
        return out

    me = psutil.Process(os.getpid())
    result: dict = {"sessions": n, "seconds": seconds, "cpus": os.cpu_count()}
    # thread per session (what the server does)
    sessions = [SimulationLoop(s, fps=fps, name=f"bench-{i}") for i, s in enumerate(sims())]
    c0, t0 = sum(me.cpu_times()[:2]), time.perf_counter()
    for s in sessions:
        s.start()
    time.sleep(seconds)
    stats = [s.stats() for s in sessions]
    c1, t1 = sum(me.cpu_times()[:2]), time.perf_counter()
    for s in sessions:
        s.stop()
    result["thread_per_session"] = {
        "cpu_pct": round(100 * (c1 - c0) / (t1 - t0), 1),
        "fps_median": float(np.median([st["fps"] for st in stats])),
        "fps_min": float(min(st["fps"] for st in stats)),
        "frame_ms_p50": float(np.median([st["frame_ms_median"] for st in stats])),
        "frame_ms_p95": float(max(st["frame_ms_p95"] for st in stats))}
    # one thread, round-robin: every session advanced once per tick
    pool = sims()
    period = 1.0 / fps
    frames, times = [0] * n, []
    c0, t0 = sum(me.cpu_times()[:2]), time.perf_counter()
    next_tick = t0
    while time.perf_counter() - t0 < seconds:
        now = time.perf_counter()
        if now < next_tick:
            time.sleep(next_tick - now)
        for i, sim in enumerate(pool):
            f0 = time.perf_counter()
            sim.advance(period)
            times.append((time.perf_counter() - f0) * 1e3)
            frames[i] += 1
        next_tick += period
        if next_tick < time.perf_counter() - period:
            next_tick = time.perf_counter()
    c1, t1 = sum(me.cpu_times()[:2]), time.perf_counter()
    result["round_robin_one_thread"] = {
        "cpu_pct": round(100 * (c1 - c0) / (t1 - t0), 1),
        "fps_median": float(np.median(frames)) / (t1 - t0),
        "fps_min": float(min(frames)) / (t1 - t0),
        "frame_ms_p50": float(np.median(times)), "frame_ms_p95": float(np.percentile(times, 95))}
    return result


def _check(clients: int, seconds: float, sample_s: float) -> None:
    if not 1 <= clients <= 200:
        raise ParameterError(f"--clients {clients}: expected 1..200")
    if not (math.isfinite(seconds) and seconds >= 5):
        raise ParameterError(f"duration {seconds!r} s: expected at least 5 s")
    if not (math.isfinite(sample_s) and 0.2 <= sample_s <= 60):
        raise ParameterError(f"--sample {sample_s}: expected 0.2..60 s")


def table_row(r: dict) -> str:
    """One line of the capacity table in docs/classroom.md."""
    u = r["updates_per_s"]
    k = r.get("dragging", r["clients"])
    n = r["clients"] if k == r["clients"] else f"{r['clients']} ({k} dragging)"
    return (f"| {n} | {u['min']:.1f} / {u['median']:.1f} | "
            f"{r['session_frame_ms']['p95_max']:.2f} | {r['server_cpu_pct_one_core']:.0f} % | "
            f"{r['cpu_ms_per_session_frame']:.2f} | {r['rss_mb']['max']:.0f} | "
            f"{'yes' if r['held'] else 'no'} | {r['loadavg_end'][0]:.1f} |")


TABLE_HEAD = ("| clients | updates/s per client (min / median) | p95 frame ms (worst session) "
              "| server CPU (one core = 100 %) | CPU ms per session frame | RSS MiB | all >= 30/s "
              "| machine load (1 min) |\n|---|---|---|---|---|---|---|---|")


ROLE_TABLE_HEAD = ("| run | clients | dragging tabs: updates/s (min / median) | watching tabs: "
                   "updates/s (min / median) | p95 frame ms (worst session) | server CPU | "
                   "CPU ms per session frame | MB/s per tab (dragging / watching, median) | "
                   "machine load (1 min) |\n|---|---|---|---|---|---|---|---|---|")


def role_row(r: dict, label: str = "") -> str:
    """One line of docs/classroom.md's table of runs with dragging and watching tabs."""
    u, b = r["updates_per_s_by_role"], r["bytes_per_s"]
    share = r.get("page_played_share", {})

    def rates(role):
        played = (share.get(role) or {}).get("median", 0.0)
        if not u[role]:
            return f"in the page ({played:.0%})" if played else "-"
        text = f"{u[role]['min']:.1f} / {u[role]['median']:.1f}"
        return text + (f" (in the page {played:.0%})" if played >= 0.005 else "")

    def mb(role):
        return f"{b[role]['median'] / 1e6:.2f}" if b[role] else "-"

    return (f"| {label} | {r['clients']} ({r['dragging']} dragging) | {rates('dragging')} | "
            f"{rates('watching')} | {r['session_frame_ms']['p95_max']:.1f} | "
            f"{r['server_cpu_pct_one_core']:.0f} % | {r['cpu_ms_per_session_frame']:.2f} | "
            f"{mb('dragging')} / {mb('watching')} | {r['loadavg_end'][0]:.1f} |")


LOGIN_TABLE_HEAD = ("| run | clients | first mesh update, s after the first connect (median / "
                    "last tab) | watching tabs: updates/s (min / median) | server CPU | RSS MiB "
                    "| machine load (1 min) |\n|---|---|---|---|---|---|---|")


def login_row(r: dict, label: str = "") -> str:
    """One line of docs/classroom.md's table of a class logging in (every tab connecting at
    the run's start: how soon each has its tissue on screen)."""
    f, w = r["first_update_s"], r["updates_per_s_by_role"]["watching"]
    rates = f"{w['min']:.1f} / {w['median']:.1f}" if w else "-"
    return (f"| {label} | {r['clients']} ({r['dragging']} dragging) | {f['median']:.2f} / "
            f"{f['max']:.2f} | {rates} | {r['server_cpu_pct_one_core']:.0f} % | "
            f"{r['rss_mb']['max']:.0f} | {r['loadavg_end'][0]:.1f} |")


def dragging_count(spec: str | None, clients: int) -> int:
    """How many of ``clients`` drag: ``spec`` None or "all" (every one), an integer K
    (0..clients) or a fraction "A/B" of the clients (rounded, at least 1)."""
    if spec is None or spec == "all":
        return clients
    try:
        if "/" in spec:
            a, b = (float(x) for x in spec.split("/", 1))
            if not (a >= 0 and b > 0 and a <= b):
                raise ValueError
            return max(1, round(clients * a / b))
        k = int(spec)
    except ValueError:
        raise ParameterError(f"--dragging {spec!r}: expected all, a count or a fraction "
                             "such as 1/3") from None
    if not 0 <= k <= clients:
        raise ParameterError(f"--dragging {k}: expected 0..{clients} (the --clients)")
    return k


def main(clients: int = 4, minutes: float = 1.0, seconds: float | None = None,
         scene: str = "heart", json_path: str | None = None, sample_s: float = 2.0,
         sweep: str | None = None, workers: str = "auto", dragging: str | None = None,
         page_beat: bool = True) -> int:
    """``tissue load --mode private``: one run (or a sweep), the JSON, a summary.
    A sweep also reports ``largest_held``: the largest client count whose run held."""
    duration = float(seconds) if seconds is not None else float(minutes) * 60.0
    counts = [int(x) for x in sweep.split(",")] if sweep else [clients]
    for n in counts:
        _check(n, duration, sample_s)
        dragging_count(dragging, n)
    from tissue.scene import resolve_scene

    resolve_scene(scene)
    reports = []
    print(TABLE_HEAD, flush=True)
    for n in counts:
        r = run_private(n, duration, scene, sample_s, workers, dragging_count(dragging, n),
                        page_beat)
        reports.append(r)
        print(table_row(r), flush=True)
        b = r["bytes_per_s"]
        print("  bytes/s per tab: " + ", ".join(
            f"{role} median {b[role]['median'] / 1e6:.2f} MB/s (max {b[role]['max'] / 1e6:.2f})"
            for role in ("dragging", "watching") if b[role])
            + f"; server CPU per tab update {r['cpu_ms_per_update']:.2f} ms", flush=True)
        if page_beat:
            s = r["page_played_share"]
            print("  share of the time the page played the beat itself: " + ", ".join(
                f"{role} median {s[role]['median']:.0%}" for role in ("dragging", "watching")
                if s[role]), flush=True)
        print("  per process (CPU, its sessions' frames/s, CPU ms per frame): " + ", ".join(
            f"{k} {p['cpu_pct_one_core']:.0f} % {p['session_fps']:.0f}/s "
            f"{p['cpu_ms_per_session_frame'] or 0:.2f} ms" for k, p in r["by_process"].items()),
            flush=True)
        f = r["first_update_s"]
        print(f"  first mesh update after the first tab connected: median {f['median']:.2f} s, "
              f"max {f['max']:.2f} s" + (f", {f['never']} tabs none" if f["never"] else ""),
              flush=True)
        for e in r["errors"][:5]:
            print(f"  error: {e}", flush=True)
    held = [r["clients"] for r in reports if r["passed"]]
    if len(reports) > 1:
        print(f"largest client count that held: {max(held) if held else 'none'}", flush=True)
    if json_path:
        write_report(reports[0] if len(reports) == 1 else
                     {"runs": reports, "largest_held": max(held, default=None)}, json_path)
    return 0 if all(r["passed"] for r in reports) else 1




def measure_memory(counts: tuple[int, ...] = (1, 5, 10), scene: str = "heart",
                   settle_s: float = 3.0) -> dict:
    """Server RSS (MiB) with ``counts`` sessions: made by REST (``POST /api/sessions``: a
    simulation and its thread, no viewer) and by viewer tabs (plus the tab's viewer, GUI and
    websocket buffers). One fresh private-mode server per kind; RSS read ``settle_s`` after
    each step. Returns {"rest": {n: MiB}, "tab": {n: MiB}, "base": {kind: MiB}} and the
    per-session slopes (MiB per session, least squares)."""
    import httpx

    top = max(counts)
    out: dict = {"rest": {}, "tab": {}, "base": {}}
    for kind in ("rest", "tab"):
        server = ServerProcess(scene, extra_args=["--mode", "private", "--max-sessions",
                                                  str(top + 1), "--sessions-per-client",
                                                  str(top + 1)])
        server.start()
        try:
            time.sleep(settle_s)
            out["base"][kind] = round(server.rss_mb(), 1)

            async def grow(server=server, kind=kind) -> None:
                tabs: list[TabClient] = []
                made = 0
                async with httpx.AsyncClient(base_url=server.api_url.rstrip("/"),
                                             timeout=30) as http:
                    for n in counts:
                        while made < n:
                            if kind == "rest":
                                (await http.post("/api/sessions")).raise_for_status()
                            else:
                                c = TabClient(server.viewer_url, name=f"tab-{made}")
                                await c.connect()
                                tabs.append(c)
                            made += 1
                        await asyncio.sleep(settle_s)
                        out[kind][n] = round(server.rss_mb(), 1)
                for c in tabs:
                    await c.close()

            asyncio.run(grow())
        finally:
            server.stop()
    for kind in ("rest", "tab"):
        xs = np.array([0, *out[kind]], dtype=float)
        ys = np.array([out["base"][kind], *out[kind].values()], dtype=float)
        out[f"{kind}_mb_per_session"] = round(float(np.polyfit(xs, ys, 1)[0]), 2)
    return out


__all__ = ["TabClient", "private_drag_message", "run_private", "main", "table_row", "dragging_count", "role_row",
           "compare_scheduling", "measure_memory"]
