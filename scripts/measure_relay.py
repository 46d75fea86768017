"""The front thread's CPU per tab update: watching tabs through the front, in-process.

    .venv/bin/python scripts/measure_relay.py [--tabs 10] [--seconds 12]

Starts a private server in this process (one worker, the ``heart``), connects ``--tabs``
watching websocket tabs through the front (viser's protocol, no rendering), waits until each
has its tissue, then over ``--seconds`` reads the CPU time (user + system) of the front's
thread (uvicorn's event loop: the handshake check and the relay of every frame) and of the
whole process, and the mesh updates the tabs received. Prints one JSON object;
``front_ms_per_update`` is the front thread's CPU divided by the updates received.
Run it with another tree's interpreter to compare two trees side by side.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import threading
import time

import psutil

from tissue_app.server import TissueServer
from tissue_tools.capacity import TabClient
from tissue_tools.load import free_port

WARM_S = 3.0


def _thread_cpu(native_id: int) -> float:
    t = next(t for t in psutil.Process().threads() if t.id == native_id)
    return t.user_time + t.system_time


async def _run(url: str, tabs: int, seconds: float, front_id: int) -> dict:
    clients = []
    for i in range(tabs):
        c = TabClient(url, name=f"tab-{i}")
        await c.connect()
        clients.append(c)
    deadline = time.time() + 120
    while time.time() < deadline and not all(c.vertices is not None for c in clients):
        await asyncio.sleep(0.1)
    await asyncio.sleep(WARM_S)
    me = psutil.Process()
    front0, proc0 = _thread_cpu(front_id), sum(me.cpu_times()[:2])
    n0 = sum(c.mesh_updates for c in clients)
    t0 = time.perf_counter()
    await asyncio.sleep(seconds)
    dt = time.perf_counter() - t0
    front1, proc1 = _thread_cpu(front_id), sum(me.cpu_times()[:2])
    updates = sum(c.mesh_updates for c in clients) - n0
    for c in clients:
        await c.close()
    return {"tabs": tabs, "seconds": round(dt, 2), "updates": updates,
            "updates_per_s_per_tab": round(updates / dt / tabs, 2),
            "front_cpu_pct": round(100 * (front1 - front0) / dt, 1),
            "process_cpu_pct": round(100 * (proc1 - proc0) / dt, 1),
            "front_ms_per_update": round(1e3 * (front1 - front0) / max(updates, 1), 4),
            "load_1min": round(os.getloadavg()[0], 2)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tabs", type=int, default=10)
    p.add_argument("--seconds", type=float, default=12.0)
    args = p.parse_args()
    srv = TissueServer("heart", port=free_port(), mode="private", workers=1,
                       max_sessions=args.tabs + 1, sessions_per_client=args.tabs + 1,
                       connections_per_client=args.tabs + 8, headless=True).start()
    try:
        front = next(t for t in threading.enumerate() if t.name == "front")
        out = asyncio.run(_run(srv.viewer_url, args.tabs, args.seconds, front.native_id))
    finally:
        srv.stop()
    print(json.dumps(out), flush=True)


if __name__ == "__main__":
    main()
