"""Issue 6.2: schemathesis against the live OpenAPI spec of the REST API.

The app is the real one (``create_api``) on a started simulation session of the
built-in heart scene, called in-process (ASGI) to stay fast; schemathesis reads
``/openapi.json`` from it and generates valid and invalid requests for every
operation (positive and negative modes, its coverage and fuzzing phases).
Checks: all of schemathesis' (issue 11: ``--checks all``), except where a bound depends on
the running scene (``DYNAMIC_BOUNDS``: docs/reliability.md, "Fuzz"), and no hang (every call must answer within the
transport timeout). Screenshots are off (``screenshot_png=None``: the route's
documented 503), so no browser is launched. ``POST /api/step`` runs with a
0.5-second budget so a fuzzed ``steps`` cannot make the suite slow (the budget is
part of what is tested: the answer says how many steps were done).

Examples per operation: ``FUZZ_EXAMPLES`` (environment ``TISSUE_FUZZ_EXAMPLES``).
"""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import positive_data_acceptance

import tissue_app.web.api.app as api_module
from tissue.simulation import build_simulation
from tissue_app.runtime.loop import SimulationLoop
from tissue_app.runtime.sessions import SessionManager
from tissue_app.web.api import create_api
from tissue_app.web.context import AppContext, Settings

FUZZ_EXAMPLES = int(os.environ.get("TISSUE_FUZZ_EXAMPLES", "15"))
CALL_TIMEOUT_S = 20.0
#: operations whose valid inputs depend on the running scene (see the test)
DYNAMIC_BOUNDS = ("/api/scene", "/api/params", "/api/forces", "/api/playback", "/api/calibrate")
#: sessions the fuzzed POST /api/sessions may create (then 503): bounded work
FUZZ_MAX_SESSIONS = 3


# The app is built at import (schemathesis reads its spec at collection); the simulation
# session and the data directory are attached by the module fixture below.
_CTX = AppContext(loop=None, settings=Settings(), build_simulation=build_simulation,
                  screenshot_png=None)
_APP = create_api(_CTX)
schema = schemathesis.openapi.from_asgi("/openapi.json", _APP)
schema.config.generation.update(max_examples=FUZZ_EXAMPLES)


@pytest.fixture(scope="module", autouse=True)
def fuzz_app(tmp_path_factory):
    data = tmp_path_factory.mktemp("fuzz_data")
    np.save(data / "frames.npy", np.random.default_rng(0).normal(size=(3, 3, 3, 3)))
    (data / "bad.toml").write_text("name = 1\n")
    session = SimulationLoop(build_simulation("heart"), fps=60)
    manager = SessionManager(build_simulation, "heart", mode="private",
                             max_sessions=FUZZ_MAX_SESSIONS, idle_minutes=60)
    manager.start(session)
    _CTX.loop = session
    _CTX.sessions = manager
    _CTX.settings = Settings(data_dir=data)
    mp = pytest.MonkeyPatch()
    mp.setattr(api_module, "STEP_BUDGET_S", 0.5)
    yield _APP, session
    mp.undo()
    manager.stop()


@schema.parametrize()
@settings(max_examples=FUZZ_EXAMPLES, deadline=None, database=None,
          suppress_health_check=list(HealthCheck))
def test_api_fuzz_no_server_errors_no_hangs(case, fuzz_app):
    _app, session = fuzz_app
    response = case.call(timeout=CALL_TIMEOUT_S)  # a hang fails here (read timeout)
    excluded = []
    if case.operation.path == "/api/screenshot.png" and response.status_code == 503:
        excluded.append(not_a_server_error)  # the documented 503: no browser in this test
    if case.operation.path == "/api/sessions" and response.status_code == 503:
        assert "full" in response.json()["detail"]
        excluded.append(not_a_server_error)  # the documented 503: FUZZ_MAX_SESSIONS reached
    if case.operation.path in DYNAMIC_BOUNDS or (
            case.operation.path.startswith("/api/sessions/{session_id}")
            and response.status_code == 404):
        # (under /api/sessions/{session_id}/ a generated id names no session: the
        # documented 404; the routes themselves are fuzzed under /api/...)
        # bounds that depend on the running scene are a documented 422 (docs/reliability.md,
        # "Fuzz"): a file name that is not there, a particle / frame index past the scene's
        # counts, a parameter table key or value the scene schema refuses
        excluded.append(positive_data_acceptance)
    # issue 11: every check schemathesis has (``--checks all``), see docs/reliability.md for exclusions
    case.validate_response(response, excluded_checks=excluded)
    assert session.running, "the simulation thread died"


def test_after_fuzzing_the_server_still_works(fuzz_app):
    """Runs after the fuzz cases (file order): the loop runs and the state is finite."""
    from fastapi.testclient import TestClient

    app, session = fuzz_app
    client = TestClient(app)
    seq = session.latest().seq
    h = client.get("/api/health")
    assert h.status_code == 200 and h.json()["status"] == "ok"
    st = client.get("/api/state").json()
    assert all(math.isfinite(v) for p in st["positions"] for v in p)
    assert client.post("/api/reset").status_code == 200
    assert client.get("/api/health").status_code == 200
    import time

    t0 = time.time()
    while session.latest().seq <= seq + 3 and time.time() - t0 < 10:
        time.sleep(0.05)
    assert session.latest().seq > seq + 3, "frames stopped after fuzzing"
