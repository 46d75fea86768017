"""Issue 6.5: faults. A viewer that disconnects mid-drag leaves no force; an exception
inside one step is logged, the last good state restored and the loop keeps running;
NaN / inf never reach a client (websocket or REST); the API and the viewer stay
responsive while a long ``POST /api/step`` runs.

One in-process server (viewer + API + simulation thread) for the module; viewer
clients are real websocket clients speaking viser's protocol (``app.load.ViewerClient``:
the subprotocol, a camera message, drag messages; the fault tests decode every message
they receive and count non-finite numbers).
"""

from __future__ import annotations

import asyncio
import logging
import math
import threading
import time

import httpx
import numpy as np
import pytest
import timing

import tissue_app.web.api.app as api_module
from tissue.physics.fast.fused import FUSED
from tissue.physics.stability import SimulationDiverged
from tissue_tools.viser_client import ViewerClient

from .conftest import wait_for

PULL = np.array([0.0, 0.0, 3.0])


@pytest.fixture
def server(live_server):
    yield live_server
    live_server.loop.call(lambda sim: (sim.end_all_drags(), sim.reset()))


def _dev(info) -> float:
    return float(np.abs(info.positions - info.rest_positions).max())


def _at_rest(srv) -> bool:
    info = srv.loop.latest()
    return _dev(info) == 0.0 and not info.physics_active and not info.drags


async def _client(srv, decode=True) -> ViewerClient:
    """A connected viewer client, once viser has registered it (after its camera message)."""
    before = set(srv.viser.get_clients())
    c = ViewerClient(srv.viewer_url, decode=decode)
    await c.connect()
    for _ in range(250):
        if set(srv.viser.get_clients()) - before:
            break
        await asyncio.sleep(0.02)
    return c


async def _hold(c: ViewerClient, hit, target, seconds: float) -> None:
    await c.drag("start", hit, target)
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        await c.drag("update", hit, target)
        await asyncio.sleep(1 / 30)


@pytest.mark.parametrize("how", ["abrupt", "close-frame"])
def test_a_client_that_disconnects_mid_drag_leaves_no_force(server, how):
    async def run():
        c = await _client(server)
        info = server.loop.latest()
        hit = info.positions[120] - server.viewer.follower.shift  # tissue -> world (follow)
        await _hold(c, hit, hit + PULL, 0.6)
        pulled = server.loop.latest()
        assert pulled.drags, "the drag did not reach the simulation"
        assert _dev(pulled) > 0.05
        await c.close(abrupt=(how == "abrupt"))  # never sends "end"
        return c

    c = asyncio.run(run())
    assert c.nonfinite == 0
    assert wait_for(lambda: not server.loop.latest().drags, 5), "a drag was left behind"
    assert server.loop.call(lambda sim: sim.drag_ids()) == []
    assert wait_for(lambda: _at_rest(server), 15), f"not back at rest: {_dev(server.loop.latest())}"


def test_each_client_drags_on_its_own_and_a_disconnect_removes_only_its_drag(server):
    # These wire-level pulls run along the view direction (a browser's pointer stays in the
    # camera plane); without lift each target is exactly what the client sent.
    server.loop.call(lambda s: s.update_params({"interaction": {"lift": 0.0}}))

    async def run():
        a = await _client(server)
        b = await _client(server)
        info = server.loop.latest()
        shift = server.viewer.follower.shift  # tissue -> world: the follow frame
        ha, hb = info.positions[68] - shift, info.positions[187] - shift
        await a.drag("start", ha, ha + PULL)
        await b.drag("start", hb, hb - PULL)
        for _ in range(20):
            await a.drag("update", ha, ha + PULL)
            await b.drag("update", hb, hb - PULL)
            await asyncio.sleep(1 / 30)
        both = server.loop.latest()
        d = both.positions - both.rest_positions
        assert len(both.drags) == 2
        assert d[68, 2] > 0.05 and d[187, 2] < -0.05, "both drags must pull (summed forces)"
        await b.close(abrupt=True)
        assert await asyncio.to_thread(wait_for, lambda: len(server.loop.latest().drags) == 1,
                                       5)
        for _ in range(10):
            await a.drag("update", ha, ha + PULL)
            await asyncio.sleep(1 / 30)
        one = server.loop.latest()
        d = one.positions - one.rest_positions
        assert d[68, 2] > 0.05, "the remaining client's drag still pulls"
        await a.drag("end", ha, ha + PULL)
        await a.close()

    try:
        asyncio.run(run())
    finally:
        server.loop.call(lambda s: s.update_params({"interaction": {"lift": 1.0}}))
    assert wait_for(lambda: _at_rest(server), 15)


def _drag_in_background(srv, seconds):
    """Hold a drag from a decoding client in a thread; returns (thread, client box)."""
    box = {}

    def go():
        async def run():
            c = await _client(srv)
            box["client"] = c
            hit = srv.loop.latest().positions[120] - srv.viewer.follower.shift
            await _hold(c, hit, hit + PULL, seconds)
            await c.drag("end", hit, hit + PULL)
            await asyncio.sleep(0.3)
            await c.close()

        asyncio.run(run())

    t = threading.Thread(target=go, daemon=True)
    t.start()
    return t, box


def test_an_exception_in_one_step_is_logged_restored_and_the_loop_keeps_running(
        server, monkeypatch, caplog):
    sim = server.loop.simulation
    failures = server.loop.failures
    real = sim.integrator.steps  # a frame's substeps, in one call
    calls = {"n": 0}

    def flaky(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:
            raise IndexError("injected integrator failure")  # a bug (RuntimeError = solver failure, handled like divergence)
        return real(*args, **kwargs)

    monkeypatch.setattr(sim.integrator, "steps", flaky)
    caplog.set_level(logging.ERROR, logger="tissue.loop")
    t, box = _drag_in_background(server, 1.5)
    assert wait_for(lambda: calls["n"] > 3, 10), "physics did not run"
    seq = server.loop.latest().seq
    assert wait_for(lambda: server.loop.latest().seq > seq + 10, 5), "the loop stopped"
    t.join(15)
    assert server.loop.failures == failures + 1
    assert "injected integrator failure" in sim.message
    assert any("frame failed" in r.getMessage() and r.exc_info for r in caplog.records)
    assert server.loop.running
    assert np.isfinite(server.loop.latest().positions).all()
    assert box["client"].nonfinite == 0
    assert wait_for(lambda: _at_rest(server), 15)


@pytest.mark.parametrize("poison", ["nan-position", "inf-velocity", "diverged"])
def test_nan_or_inf_once_never_reaches_a_client(server, monkeypatch, poison):
    sim = server.loop.simulation
    failures = server.loop.failures
    real = sim.integrator.steps  # a frame's substeps, in one call
    calls = {"n": 0}

    def poisoned(a, b, control=None, dt=1e-3, count=1, deadline=math.inf):
        calls["n"] += 1
        done, newest, other = real(a, b, control, dt, count, deadline)
        if calls["n"] == 2:
            if poison == "nan-position":
                newest.x[5] = np.nan
            elif poison == "inf-velocity":
                newest.v[7] = np.inf
                newest.x[7] = 1e300
            else:
                raise SimulationDiverged("injected divergence", t=a.t, dt=dt)
        return done, newest, other

    monkeypatch.setattr(sim.integrator, "steps", poisoned)
    api = server.api_url.rstrip("/")
    states = []
    stop = threading.Event()

    def poll():
        with httpx.Client(base_url=api, timeout=10) as c:
            while not stop.is_set():
                states.append(c.get("/api/state"))
                time.sleep(0.03)

    p = threading.Thread(target=poll, daemon=True)
    p.start()
    t, box = _drag_in_background(server, 1.5)
    assert wait_for(lambda: calls["n"] > 2, 10)
    t.join(15)
    stop.set()
    p.join(5)
    assert "restored the last good state" in sim.message
    assert server.loop.failures == failures, "handled inside the simulation, not a crash"
    assert box["client"].nonfinite == 0 and box["client"].mesh_updates > 10
    assert states and all(r.status_code == 200 for r in states)
    for r in states:
        st = r.json()
        assert np.isfinite(np.asarray(st["positions"])).all()
        assert np.isfinite(st["residual"]) and np.isfinite(st["kinetic_energy"])
    assert wait_for(lambda: _at_rest(server), 15)


def test_the_viewer_refuses_non_finite_vertices(server):
    async def run():
        c = await _client(server)
        v = server.viewer.vertices.astype(np.float64)
        before = server.viewer.n_rejected
        v[3] = np.nan
        assert server.viewer.update(v) is False
        v[3] = 1e39  # finite in float64, inf once cast to float32
        assert server.viewer.update(v) is False
        assert server.viewer.n_rejected == before + 2
        await asyncio.sleep(0.5)
        await c.close()
        return c

    c = asyncio.run(run())
    assert c.nonfinite == 0 and c.mesh_updates > 5


def test_failing_commands_and_listeners_do_not_stop_the_loop(server):
    boom = {"n": 0}

    def bad_listener(_info):
        boom["n"] += 1
        if boom["n"] <= 3:
            raise RuntimeError("listener boom")

    server.loop.add_listener(bad_listener)
    try:
        server.loop.post(lambda sim: 1 / 0)
        with pytest.raises(ZeroDivisionError):
            server.loop.call(lambda sim: 1 / 0)
        seq = server.loop.latest().seq
        assert wait_for(lambda: server.loop.latest().seq > seq + 10, 5)
        assert boom["n"] > 3 and server.loop.running
    finally:
        server.loop._listeners.remove(bad_listener)


def test_a_frame_whose_recovery_fails_too_keeps_the_loop_alive(server, monkeypatch, caplog):
    sim = server.loop.simulation
    state = {"n": 0}
    real_advance, real_restore = sim.advance, sim.restore_last_good

    def advance(dt):
        state["n"] += 1
        if 5 <= state["n"] < 65:  # one second of failing frames
            raise RuntimeError("persistent failure")
        return real_advance(dt)

    def restore(msg):
        if state["n"] == 5:
            raise RuntimeError("restore failed too")
        return real_restore(msg)

    caplog.set_level(logging.ERROR, logger="tissue.loop")
    monkeypatch.setattr(sim, "advance", advance)
    monkeypatch.setattr(sim, "restore_last_good", restore)
    assert wait_for(lambda: state["n"] > 80, 10), "the loop died"
    assert server.loop.running
    frame_errors = [r for r in caplog.records if "frame failed" in r.getMessage()]
    assert 1 <= len(frame_errors) <= 2, "a repeating error is logged once, not 60 times a second"
    assert any("could not restore" in r.getMessage() for r in caplog.records)


def test_api_and_viewer_stay_responsive_during_a_long_step(server, monkeypatch):
    """A 100 000-step call stops at its time budget while health, params, frames and the
    viewer's stream go on. The budget derives from the measured step rate (half of what the
    whole call would take, within 1.5-4 s): a fixed 4 s was just under the ~4-4.5 s the call
    takes here, and a quiet machine finished it inside the budget."""
    api = server.api_url.rstrip("/")
    with httpx.Client(base_url=api, timeout=60) as c:
        c.post("/api/step", json={"steps": 50})  # the first steps start the fused compile
        # the rate is probed once it is done: in a CI run that probed while it (likely) ran,
        # the probe's rate was ~8x below the long call's, which then finished in its budget
        assert FUSED.wait(180), "the fused substeps' compile did not end within 180 s"
        probe = c.post("/api/step", json={"steps": 3000}).json()
    full = 100_000 * probe["wall_seconds"] / probe["steps"]
    budget = min(4.0, max(1.5, 0.5 * full))
    assert full > 1.2 * budget, f"100 000 steps take {full:.1f} s here: too few to outlast a {budget:.1f} s budget"
    monkeypatch.setattr(api_module, "STEP_BUDGET_S", budget)
    result = {}

    def long_step():
        with httpx.Client(base_url=api, timeout=60) as c:
            result["r"] = c.post("/api/step", json={"steps": 100_000})

    async def watch():
        c = await _client(server)
        seq0, mesh0 = server.loop.latest().seq, c.mesh_updates
        health, params = [], []
        t = threading.Thread(target=long_step, daemon=True)
        t0 = time.perf_counter()
        t.start()
        async with httpx.AsyncClient(base_url=api, timeout=30) as h:
            await asyncio.sleep(0.3)
            while t.is_alive() and time.perf_counter() - t0 < budget - 0.3:
                a = time.perf_counter()
                assert (await h.get("/api/health")).status_code == 200
                health.append(time.perf_counter() - a)
                a = time.perf_counter()
                assert (await h.get("/api/params")).status_code == 200  # via the sim thread
                params.append(time.perf_counter() - a)
                await asyncio.sleep(0.1)
        span = time.perf_counter() - t0
        frames = server.loop.latest().seq - seq0
        mesh = c.mesh_updates - mesh0
        await asyncio.to_thread(t.join, 30)
        await c.close()
        return health, params, frames / span, mesh / span

    health, params, fps, mesh_rate = asyncio.run(watch())
    r = result["r"]
    assert r.status_code == 200, r.text
    body = r.json()
    assert 0 < body["steps"] < 100_000, f"the request stops at its time budget ({budget:.1f} s of {full:.1f} s)"
    assert budget - 0.1 < body["wall_seconds"] < 15
    assert len(health) >= 5
    assert max(health) < timing.limit(1.0), health
    assert max(params) < timing.limit(2.0), params
    assert fps > timing.rate(15), f"frames kept coming during the step: {fps:.1f}/s"
    assert mesh_rate > timing.rate(10), f"the viewer kept streaming: {mesh_rate:.1f} updates/s"


def test_health_answers_while_every_worker_thread_waits_on_long_steps(server, monkeypatch):
    """50 concurrent long POST /api/step (before issue 11 they occupied all 40 worker
    threads; now 4 run, awaiting the simulation thread, and 46 get 429): the health check
    answers in time."""
    monkeypatch.setattr(api_module, "STEP_BUDGET_S", 4.0)
    api = server.api_url.rstrip("/")
    codes = []

    def long_step():
        with httpx.Client(base_url=api, timeout=120) as c:
            codes.append(c.post("/api/step", json={"steps": 100_000}).status_code)

    threads = [threading.Thread(target=long_step, daemon=True) for _ in range(50)]
    for t in threads:
        t.start()
    time.sleep(1.0)
    lat = []
    with httpx.Client(base_url=api, timeout=30) as c:
        for _ in range(5):
            a = time.perf_counter()
            assert c.get("/api/health").status_code == 200
            lat.append(time.perf_counter() - a)
            time.sleep(0.2)
    for t in threads:
        t.join(120)
    assert max(lat) < 2.0, lat  # without a free thread it would wait ~3 s for the budget
    # issue 11: at most MAX_PENDING_STEPS run at once, the rest are refused at once (429)
    assert len(codes) == 50 and set(codes) <= {200, 429} and codes.count(429) >= 40, codes
