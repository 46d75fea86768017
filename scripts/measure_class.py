"""Server CPU of a class: ``tissue serve --mode class`` with 1 lecturer tab and N watching
student tabs, against ``--mode private --workers 1`` with the same number of tabs each
computing its own tissue (the beating ``heart``, nothing dragged). Tabs are websocket clients
in this process (viser's protocol, no rendering); CPU is the server process's user + system
time over the window (one core = 100 %).

    python scripts/measure_class.py --students 8 --seconds 20
    python scripts/measure_class.py --students 39 --seconds 20 --class-only

Prints one JSON line per run (docs/classroom.md, "Class mode").
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import time

import psutil

from tissue_tools.capacity import TabClient
from tissue_tools.load import ServerProcess

TOKEN = "class-" + "c" * 26
ADMIN = "admin-" + "a" * 26
WARM_S = 5.0


async def _run(srv: ServerProcess, tabs: list[tuple[str, str]], seconds: float) -> dict:
    clients = []
    for i, (name, token) in enumerate(tabs):
        c = TabClient(srv.viewer_url, name=f"{name}-{i}")
        await c.connect(token=token)
        clients.append(c)
    deadline = time.time() + 120
    while time.time() < deadline and not all(c.session_id and c.vertices is not None
                                             for c in clients):
        await asyncio.sleep(0.1)
    await asyncio.sleep(WARM_S)
    proc = psutil.Process(srv.pid)
    procs = [proc, *proc.children(recursive=True)]
    cpu0 = sum(p.cpu_times().user + p.cpu_times().system for p in procs)
    n0 = [c.mesh_updates for c in clients]
    b0 = [c.bytes for c in clients]
    t0 = time.perf_counter()
    await asyncio.sleep(seconds)
    dt = time.perf_counter() - t0
    cpu1 = sum(p.cpu_times().user + p.cpu_times().system for p in procs)
    rates = sorted((c.mesh_updates - n) / dt for c, n in zip(clients, n0, strict=True))
    per_tab = sorted((c.bytes - b) / dt for c, b in zip(clients, b0, strict=True))
    sessions = sorted({c.session_id for c in clients})
    for c in clients:
        await c.close()
    return {"tabs": len(clients), "sessions": len(sessions),
            "server_cpu_pct": round(100 * (cpu1 - cpu0) / dt, 1),
            "updates_per_s_min": round(rates[0], 1),
            "updates_per_s_median": round(rates[len(rates) // 2], 1),
            "kb_per_s_per_tab_median": round(per_tab[len(per_tab) // 2] / 1e3, 1),
            "load_1min": round(os.getloadavg()[0], 2)}


def measure(mode: str, students: int, seconds: float) -> dict:
    if mode == "class":
        # every tab comes from this one address: let it hold them all
        args = ["--mode", "class", "--token", TOKEN, "--admin-token", ADMIN,
                "--connections-per-client", str(students + 8)]
        tabs = [("lecturer", ADMIN)] + [("student", TOKEN)] * students
    else:
        args = ["--mode", "private", "--workers", "1", "--max-sessions", str(students + 1),
                "--sessions-per-client", str(students + 1)]
        tabs = [("tab", "")] * (students + 1)
    srv = ServerProcess("heart", extra_args=args).start()
    try:
        out = asyncio.run(_run(srv, tabs, seconds))
    finally:
        srv.stop()
    return {"mode": mode, "students": students, **out}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--students", type=int, default=8)
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--class-only", action="store_true", help="only the class-mode run")
    args = p.parse_args()
    runs = ((("class", args.students),) if args.class_only else
            (("class", 0), ("class", args.students), ("private", args.students)))
    for mode, n in runs:
        print(json.dumps(measure(mode, n, args.seconds)), flush=True)


if __name__ == "__main__":
    main()
