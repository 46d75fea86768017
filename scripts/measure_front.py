"""The cost of the ASGI front: websocket clients through it vs direct to viser, side by side.

    .venv/bin/python scripts/measure_front.py [--scene heart] [--clients 3] [--seconds 20]

Starts the app's server with a token, holds a drag (physics every frame while the heart
beats), then connects ``--clients`` websocket viewer clients through the front (token) and
as many directly to viser's loopback port (with the front's upstream secret, as the front
itself connects) at the same time, and prints one JSON object: each group's mesh vertex
updates per second per client (decoded, as a browser receives them), the server's frame
rate over the same window, and the ratio front / direct.
"""

import argparse
import asyncio
import json
import statistics
import time

import numpy as np
import websockets

from tissue_app.server import TissueServer
from tissue_app.web.proxy import UPSTREAM_HEADER
from tissue_tools.load import free_port
from tissue_tools.viser_client import MESH_NAME, camera_message, decode_frame, viser_subprotocol

TOKEN = "measure-front-token"


async def client(url: str, headers: dict, seconds: float, out: list) -> None:
    async with websockets.connect(url, subprotocols=[viser_subprotocol()], max_size=None,
                                  additional_headers=headers, ping_interval=None) as ws:
        await ws.send(camera_message())
        t_end = time.perf_counter() + 3.0  # skip the scene replay
        while time.perf_counter() < t_end:
            await ws.recv()
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            msgs, _ = decode_frame(await ws.recv())
            n += sum(m.get("type") == "SceneNodeUpdateMessage" and m.get("name") == MESH_NAME
                     and "vertices" in (m.get("updates") or {}) for m in msgs)
        out.append(n / (time.perf_counter() - t0))


async def run(srv: TissueServer, clients: int, seconds: float) -> dict:
    front = srv.viewer_url.replace("http", "ws")
    direct = f"ws://127.0.0.1:{srv.viser.get_port()}/"
    via_front: list[float] = []
    via_direct: list[float] = []
    tasks = [client(front, {"Authorization": f"Bearer {TOKEN}"}, seconds, via_front)
             for _ in range(clients)]
    tasks += [client(direct, {UPSTREAM_HEADER: srv.upstream_secret}, seconds, via_direct)
              for _ in range(clients)]
    await asyncio.sleep(0)
    srv.loop._frame_times.clear()  # noqa: SLF001 - measure this window only
    await asyncio.gather(*tasks)
    front_rate = statistics.median(via_front)
    direct_rate = statistics.median(via_direct)
    return {"clients_each": clients, "seconds": seconds,
            "front_mesh_updates_per_s": via_front, "direct_mesh_updates_per_s": via_direct,
            "ratio_front_over_direct": front_rate / direct_rate,
            "server_fps": srv.loop.stats()["fps"]}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scene", default="heart")
    ap.add_argument("--clients", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=20.0)
    args = ap.parse_args()
    srv = TissueServer(args.scene, port=free_port(), token=TOKEN).start()
    try:
        def grab(sim) -> None:
            k = (sim.shape[0] // 2) * sim.shape[1] + sim.shape[1] // 2
            p = sim.state.x[k]
            sim.begin_drag("measure", p, target=p + np.array([0.0, 0.0, 1.5]))

        srv.loop.call(grab, timeout=300)
        time.sleep(2.0)
        idle_fps = srv.loop.stats()["fps"]
        result = asyncio.run(run(srv, args.clients, args.seconds))
        print(json.dumps({"scene": args.scene, "server_fps_before_clients": idle_fps,
                          **result}, indent=1))
    finally:
        srv.stop()


if __name__ == "__main__":
    main()
