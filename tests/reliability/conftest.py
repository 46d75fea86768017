"""Shared helpers for the reliability tests (issue 6).

- :func:`tissue` runs the real ``tissue`` command in a subprocess (as a user does).
- :func:`make_api` builds the REST API in-process on a started simulation
  session (no sockets), like tests/app/test_api.py.
- ``live_server``: one in-process :class:`tissue_app.server.TissueServer` (viewer +
  API + simulation thread) per module on free 127.0.0.1 ports, for websocket
  and HTTP tests that need the real thing but want to poke at its internals.

Only 127.0.0.1 is ever connected to.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from timing import poll

from tissue_tools.load import free_port

REPO = Path(__file__).resolve().parents[2]


def tissue(*args: str, timeout: float = 60.0, env: dict | None = None,
           cwd: str | Path | None = None) -> subprocess.CompletedProcess:
    """``python -m app.cli ARGS`` (the ``tissue`` command) with captured text output."""
    full_env = dict(os.environ)
    full_env.pop("TISSUE_TOKEN", None)
    if env:
        full_env.update(env)
    return subprocess.run([sys.executable, "-m", "tissue_app.cli", *args], capture_output=True,
                          text=True, timeout=timeout, env=full_env, cwd=cwd or REPO)


def wait_for(pred, timeout: float = 10.0, every: float = 0.02) -> bool:
    """Poll ``pred()`` until it is true or ``timeout`` seconds (scaled: timing.poll) pass."""
    return poll(pred, timeout, every)


def make_api(token=None, data_dir=None, scene="heart", host="127.0.0.1",
             screenshot=None):
    """(TestClient, session) for the REST API on a started session of ``scene``."""
    from fastapi.testclient import TestClient

    from tissue.simulation import build_simulation
    from tissue_app.runtime.loop import SimulationLoop
    from tissue_app.web.api import create_api
    from tissue_app.web.context import AppContext, Settings

    sim = build_simulation(scene)
    session = SimulationLoop(sim, fps=60)
    session.start()
    settings = Settings(host=host, token=token, data_dir=Path(data_dir) if data_dir else None)
    ctx = AppContext(loop=session, settings=settings, build_simulation=build_simulation,
                     screenshot_png=screenshot)
    return TestClient(create_api(ctx), raise_server_exceptions=False), session


@pytest.fixture
def api():
    client, session = make_api()
    yield client
    session.stop()


def start_live_server(token: str | None = None):
    """A started in-process TissueServer (viewer + REST API behind the front + simulation
    thread) on 127.0.0.1, physics kernels compiled; the caller stops it."""
    from tissue_app.server import TissueServer

    srv = TissueServer("heart", host="127.0.0.1", port=free_port(), token=token).start()

    def warm_up(sim):  # compile the physics kernels (numba) before any timing matters
        sim.begin_drag("warm-up", sim.state.x[120])
        sim.step(32)
        sim.end_drag("warm-up")
        sim.reset()

    srv.loop.call(warm_up, timeout=300)
    return srv


@pytest.fixture(scope="module")
def live_server():
    """An in-process server without a token (:func:`start_live_server`)."""
    srv = start_live_server()
    try:
        yield srv
    finally:
        srv.stop()
