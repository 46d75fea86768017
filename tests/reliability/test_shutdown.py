"""``tissue serve`` stops within 3 s of SIGTERM however busy it is: a private-mode server with
a worker process, two viewer tabs connected (one on each process) and a calibration job
running (before: ~5 s here, ~15 s on the attacker's machine: the front waited for the open
websockets, the job ran on, each worker got 10 s). Real processes on 127.0.0.1."""

from __future__ import annotations

import asyncio
import signal
import subprocess
import sys
import textwrap
import time

import httpx
import psutil
from timing import limit, until

from tissue_tools.capacity import TabClient
from tissue_tools.load import ServerProcess

TOKEN = "class-" + "c" * 26
ADMIN = "admin-" + "a" * 26
LECTURER = {"Authorization": f"Bearer {ADMIN}"}
#: the target on a quiet machine (s)
STOP_S = 3.0


def _measurement(url: str, cases: int = 40) -> dict:
    pos = httpx.get(url + "api/state", headers=LECTURER, timeout=30).json()["rest_positions"]
    return {"sigma": 0.1, "cases": [
        {"loads": [{"particle": 17 + (7 * c) % 200, "force": [0.0, 0.3, 1.0 + 0.01 * c]}],
         "positions": [[x + 0.001 * c for x in q] for q in pos]} for c in range(cases)]}


def test_sigterm_stops_a_busy_server_within_3_s():
    srv = ServerProcess("heart", extra_args=["--mode", "private", "--workers", "2",
                                             "--max-sessions", "3", "--token", TOKEN,
                                             "--admin-token", ADMIN])
    srv.start()
    try:
        processes = [psutil.Process(srv.pid), *psutil.Process(srv.pid).children(recursive=True)]
        assert len(processes) >= 2  # the server and its worker

        async def busy_then_stop() -> tuple[float, list[str]]:
            tabs = [TabClient(srv.viewer_url, name=f"tab-{i}") for i in range(2)]
            for t in tabs:
                await t.connect(token=TOKEN)
            try:
                assert await until(lambda: all(t.session_id for t in tabs), 60)
                async with httpx.AsyncClient(base_url=srv.api_url, headers=LECTURER,
                                             timeout=60) as http:
                    r = await http.post("/api/calibrate", json={
                        "measurement": _measurement(srv.api_url), "fit": ["structural.k",
                                                                          "shear.k"],
                        "starts": 4})
                    assert r.status_code == 202, r.text
                    job = r.json()["id"]
                    assert await until(lambda: httpx.get(
                        f"{srv.api_url}api/calibrate/{job}", headers=LECTURER
                    ).json()["status"] == "running", 30)
                await asyncio.sleep(1.0)  # inside the job's first start
                t0 = time.perf_counter()
                srv.proc.send_signal(signal.SIGTERM)
                while srv.proc.poll() is None and time.perf_counter() - t0 < 60:
                    await asyncio.sleep(0.02)
                return time.perf_counter() - t0, [t.session_id for t in tabs]
            finally:
                for t in tabs:
                    await t.close()

        took, ids = asyncio.run(busy_then_stop())
        assert any(i.startswith("w1-") for i in ids) and any("-" not in i for i in ids), ids
        assert srv.proc.returncode == 0, srv.log()[-2000:]
        assert took < limit(STOP_S), f"SIGTERM took {took:.1f} s to stop the server"
        _, alive = psutil.wait_procs(processes, timeout=5)
        assert alive == [], "a worker process outlived the server"
        assert "Traceback" not in srv.log(), srv.log()[-2000:]
    finally:
        srv.stop()


def test_a_thread_that_would_keep_a_stopping_server_alive_is_named_and_the_process_ends():
    """The backstop behind every bounded stop: a process still alive ``after_s`` after its stop
    began (here a non-daemon thread the interpreter would wait for at exit forever) writes
    every thread's stack to stderr and exits with code 1."""
    code = textwrap.dedent("""
        import threading, time
        from tissue_app.server import exit_guard

        def stuck_in_a_call():
            time.sleep(120)

        threading.Thread(target=stuck_in_a_call, name="stuck").start()  # not a daemon
        exit_guard(1.0)
    """)
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=60)
    took = time.perf_counter() - t0
    assert proc.returncode == 1, proc.stderr[-2000:]
    assert "did not stop within 1 s" in proc.stderr
    assert "stuck_in_a_call" in proc.stderr  # the stack names what held the process
    assert took < 1.0 + limit(10.0), f"{took:.1f} s"
