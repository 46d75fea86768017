"""Issue 11: a stateful fuzz of the REST API and the drag path from two clients.

Random sequences of PATCH /api/params (valid and invalid values), scene switches, loads,
steps, resets and drags (two drag ids, posted as the viewer does) run against one
in-process API on a started simulation session. After every action:

- no answer is a 5xx; every JSON answer parses without NaN / Infinity;
- ``GET /api/health`` answers in < 1 s;
- ``GET /api/params`` is a valid scene table set (it re-validates through the schema);
- the thread count stays bounded (baseline + a small margin: at most one pilot).

Runs ``TISSUE_FUZZ_SECONDS`` seconds (default 20: about 14 runs, 2800 requests on this
2-core machine, a third of the suite's former 60 s; set it higher for a longer run, e.g.
``TISSUE_FUZZ_SECONDS=600``). The figures (actions, statuses, worst health time, max
threads) are printed at the end.
"""

from __future__ import annotations

import collections
import json
import os
import threading
import time

from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, invariant, rule, run_state_machine_as_test

from tests.reliability.conftest import make_api as _make_api

TOKEN = {"Authorization": "Bearer T"}


def make_api(**kw):
    """The in-process API with token T, the client sending it on every request."""
    client, session = _make_api(**kw)
    client.headers.update(TOKEN)
    return client, session
SECONDS = float(os.environ.get("TISSUE_FUZZ_SECONDS", "20"))
THREAD_MARGIN = 8

numbers = st.one_of(st.floats(allow_nan=False, allow_infinity=False, min_value=-1e6,
                              max_value=1e6), st.integers(-10, 2000), st.sampled_from(
                    [0, 1e-9, 1e-4, 0.5, 200.0, 1e9]))
fields = st.sampled_from([
    ("physics", "dt"), ("physics", "substeps"), ("physics", "mass"), ("physics", "damping"),
    ("physics", "integrator"), ("physics", "accuracy"), ("physics", "enabled"),
    ("physics", "structural", "k"), ("physics", "structural", "h"),
    ("physics", "structural", "law"), ("physics", "virtual", "enabled"),
    ("geometry", "resolution"), ("interaction", "max_force"), ("playback", "speed"),
    ("playback", "playing")])
words = st.sampled_from(["implicit", "symplectic", "verlet", "explicit", "fast", "balanced",
                         "manual", "exponential", "linear", "dynamic", True, False, "x"])


def _nested(path, value):
    out = value
    for key in reversed(path):
        out = {key: out}
    return out


class Fuzz(RuleBasedStateMachine):
    ctx = None  # set by the test: (clients, session, baseline thread count, figures)

    def __init__(self):
        super().__init__()
        self.clients, self.loop, self.base_threads, self.fig = Fuzz.ctx

    def _check(self, r):
        self.fig["status"][r.status_code] += 1
        self.fig["actions"] += 1
        assert r.status_code < 500, (r.request.method, r.request.url, r.status_code, r.text)
        if r.headers.get("content-type", "").startswith("application/json"):
            json.loads(r.text, parse_constant=lambda c: (_ for _ in ()).throw(
                AssertionError(f"{c} in {r.request.url}: {r.text[:200]}")))
        return r

    @rule(who=st.integers(0, 1), path=fields, value=st.one_of(numbers, words))
    def patch(self, who, path, value):
        self._check(self.clients[who].patch("/api/params", json=_nested(path, value),
                                            headers=TOKEN))

    @rule(who=st.integers(0, 1), name=st.sampled_from(["heart", "heart-fine", "nope"]))
    def scene(self, who, name):
        self._check(self.clients[who].post("/api/scene", json={"name": name}, headers=TOKEN))

    @rule(who=st.integers(0, 1), particle=st.integers(0, 1100),
          force=st.tuples(numbers, numbers, numbers))
    def force(self, who, particle, force):
        self._check(self.clients[who].post("/api/forces", json={"particle": particle,
                                           "force": list(force)}, headers=TOKEN))

    @rule(who=st.integers(0, 1))
    def clear(self, who):
        self._check(self.clients[who].delete("/api/forces", headers=TOKEN))

    @rule(who=st.integers(0, 1), steps=st.integers(1, 3000))
    def step(self, who, steps):
        self._check(self.clients[who].post("/api/step", json={"steps": steps}, headers=TOKEN))

    @rule(who=st.integers(0, 1))
    def reset(self, who):
        self._check(self.clients[who].post("/api/reset", headers=TOKEN))

    @rule(who=st.sampled_from(["a", "b"]), phase=st.sampled_from(["start", "move", "end"]),
          point=st.tuples(numbers, numbers, numbers))
    def drag(self, who, phase, point):
        p = [float(c) for c in point]
        if phase == "start":
            self.loop.post(lambda s: s.begin_drag(who, s.state.x[len(s.state.x) // 2],
                                                     target=p))
        elif phase == "move":
            self.loop.post(lambda s: s.move_drag(who, p), key=("drag", who))
        else:
            self.loop.post(lambda s: s.end_drag(who))

    @invariant()
    def healthy(self):
        from tissue.scene import scene_from_dict

        t0 = time.perf_counter()
        r = self._check(self.clients[0].get("/api/health"))
        took = time.perf_counter() - t0
        self.fig["health_max_s"] = max(self.fig["health_max_s"], took)
        assert took < 1.0, took
        r = self._check(self.clients[1].get("/api/params"))
        tables = {k: v for k, v in r.json().items() if k != "step"}
        scene_from_dict({"name": "check", **tables})
        r = self._check(self.clients[0].get("/api/state"))
        n = threading.active_count()
        self.fig["threads_max"] = max(self.fig["threads_max"], n)
        assert n <= self.base_threads + THREAD_MARGIN, [t.name for t in threading.enumerate()]


def test_stateful_fuzz_two_clients():
    from fastapi.testclient import TestClient

    client, session = make_api()
    other = TestClient(client.app, raise_server_exceptions=False, headers=TOKEN)
    client.get("/api/health")
    other.get("/api/health")
    fig = {"actions": 0, "status": collections.Counter(), "health_max_s": 0.0,
           "threads_max": 0, "runs": 0}
    Fuzz.ctx = ([client, other], session, threading.active_count(), fig)
    end = time.monotonic() + SECONDS
    try:
        while time.monotonic() < end:
            run_state_machine_as_test(Fuzz, settings=settings(
                max_examples=2, stateful_step_count=25, deadline=None, database=None,
                suppress_health_check=list(HealthCheck)))
            fig["runs"] += 1
    finally:
        session.stop()
        Fuzz.ctx = None
    print(f"\nfuzz: {SECONDS:.0f} s, {fig['runs']} runs, {fig['actions']} requests, statuses "
          f"{dict(sorted(fig['status'].items()))}, worst health {fig['health_max_s'] * 1e3:.0f} "
          f"ms, max threads {fig['threads_max']}")
    assert fig["actions"] > 0
