"""04 - a REST client: drive a running `tissue serve` from a script (httpx).

Starts `tissue serve --headless` on a free port (or uses --url of one you run),
reads the state, puts a constant load on a particle, steps the physics, and reads
the displacement back; then removes the load and resets.

    python examples/04_rest_client.py [--url http://127.0.0.1:8080/] [--token T]
"""

import argparse
import re
import socket
import subprocess
import sys
import time

import httpx
import numpy as np


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server() -> tuple[subprocess.Popen, str]:
    """`tissue serve --headless` on free ports; returns (process, REST base URL)."""
    ports = ["--port", str(free_port())]
    proc = subprocess.Popen(
        [sys.executable, "-m", "tissue_app.cli", "serve", "--headless", *ports],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        # the banner's "api:" line names the API's own URL (.../api); the routes below
        # are written from the server's root (/api/...)
        m = re.match(r"\s*(api|viewer):\s+(http://\S+?)(/api)?/?(\s|$)", line)
        if m and m.group(1) == "api":
            return proc, m.group(2) + "/"
    proc.kill()
    raise RuntimeError("tissue serve did not print its API URL")


def run(base: str, token: str | None) -> dict:
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    with httpx.Client(base_url=base, headers=headers, timeout=60) as api:
        api.post("/api/playback", json={"playing": False}).raise_for_status()
        before = np.array(api.get("/api/state").json()["positions"])
        particle = len(before) // 2 + 8
        api.post("/api/forces", json={"particle": particle, "force": [0.0, 0.0, 5.0]}).raise_for_status()
        api.post("/api/step", json={"steps": 2000}).raise_for_status()
        state = api.get("/api/state").json()
        moved = float(np.linalg.norm(np.array(state["positions"])[particle] - before[particle]))
        print(f"particle {particle}: moved {moved:.3f} mm under 5 force units; "
              f"residual {state['residual']:.2e}")
        api.delete("/api/forces").raise_for_status()
        api.post("/api/reset").raise_for_status()
    return {"particle": particle, "moved": moved}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--url", help="REST base URL of a running server (default: start one)")
    parser.add_argument("--token", help="the server's token, if it has one")
    args = parser.parse_args(argv)
    if args.url:
        run(args.url, args.token)
        return 0
    proc, base = start_server()
    try:
        run(base, args.token)
    finally:
        proc.terminate()
        proc.wait(10)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
