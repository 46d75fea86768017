"""Issue 11, bounded work per request: one regression test per break 2 (the pilot threads),
4, 5, 6, 7 and 8. Each failed on the branch start (2cd7f83); see the commit message.

In-process API (``make_api``: TestClient on a started session), 127.0.0.1 only for the CLI.
"""

from __future__ import annotations

import json
import math
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import pytest

import tissue_app.web.api.app as api_module
from tests.reliability.bad_files import write_bad_files
from tests.reliability.conftest import make_api as _make_api
from tests.reliability.conftest import tissue, wait_for

TOKEN = {"Authorization": "Bearer T"}


def make_api(**kw):
    """The in-process API with token T, the client sending it on every request."""
    client, session = _make_api(**kw)
    client.headers.update(TOKEN)
    return client, session


def _pilots() -> int:
    return sum(1 for t in threading.enumerate() if t.name == "step-choice" and t.is_alive())


# ---------------------------------------------------------------- break 2: pilot threads
def test_break2_at_most_one_pilot_and_a_scene_switch_cancels_it():
    client, session = make_api()
    try:
        for tol in ("fast", "balanced", "accurate", "fast", "balanced", "accurate", "fast",
                    "balanced", "accurate"):
            r = client.patch("/api/params", json={"physics": {"accuracy": tol}}, headers=TOKEN)
            assert r.status_code == 200, r.text
        # a cancelled pilot stops within one integrator step: at most the newest one is left
        assert wait_for(lambda: _pilots() <= 1, timeout=5.0), _pilots()
        r = client.post("/api/scene", json={"name": "heart"}, headers=TOKEN)
        assert r.status_code == 200, r.text
        assert wait_for(lambda: _pilots() == 0, timeout=5.0), _pilots()
    finally:
        session.stop()


# ---------------------------------------------------------------- break 4: NaN
def _finite_json(text: str) -> None:
    json.loads(text, parse_constant=lambda c: pytest.fail(f"{c} in a JSON answer: {text[:200]}"))


def test_break4_no_nan_reaches_a_client_and_the_solver_failure_is_handled():
    client, session = make_api()
    try:
        others = {f: {"k": 0.0} for f in ("shear", "bending", "reinforcing")}
        patch = {"physics": {"integrator": "implicit", "dt": 0.01, "substeps": 1,
                             "accuracy": "manual", "virtual": {"enabled": False},
                             "structural": {"law": "linear", "k": 0.5}, **others}}
        assert client.patch("/api/params", json=patch, headers=TOKEN).status_code == 200
        r = client.post("/api/forces", json={"particle": 136, "force": [0, 0, 40]},
                        headers=TOKEN)
        assert r.status_code == 200, r.text
        assert client.post("/api/step", json={"steps": 200}, headers=TOKEN).status_code == 200
        r = client.patch("/api/params", json={"physics": {"structural": {
            "law": "exponential", "h": 200.0, "k": 200.0}}}, headers=TOKEN)
        assert r.status_code == 200, r.text
        for _ in range(5):
            r = client.post("/api/step", json={"steps": 50}, headers=TOKEN)
            assert r.status_code == 200, r.text
            _finite_json(r.text)
            assert math.isfinite(r.json()["residual"])
            r = client.get("/api/state")
            assert r.status_code == 200
            _finite_json(r.text)
            assert math.isfinite(session.latest().residual)
        assert session.latest().message  # the user is told the state was restored
    finally:
        session.stop()


# ---------------------------------------------------------------- break 5: long steps
def test_break5_concurrent_long_steps_are_bounded_and_readers_are_not_starved(monkeypatch):
    # each long step ends at a 4 s budget (as in test_faults.py) instead of running its 100 000
    # steps (~18 s for the four): the readers are measured in the first 2 s either way
    monkeypatch.setattr(api_module, "STEP_BUDGET_S", 4.0)
    client, session = make_api()
    try:
        t0 = time.perf_counter()
        assert client.get("/api/state").status_code == 200
        baseline = time.perf_counter() - t0
        with ThreadPoolExecutor(45) as pool:
            futs = [pool.submit(client.post, "/api/step", json={"steps": 100_000},
                                headers=TOKEN) for _ in range(45)]
            time.sleep(1.0)
            waits = []
            for _ in range(5):
                t0 = time.perf_counter()
                assert client.get("/api/state").status_code == 200
                waits.append(time.perf_counter() - t0)
            r = client.get("/api/params")
            assert r.status_code == 200
            codes = sorted(f.result(timeout=120).status_code for f in futs)
        assert max(waits) < max(2.0, 20 * baseline), waits
        assert codes.count(429) >= 30, codes  # at most 4 run at once; a finished one frees a place
        assert set(codes) <= {200, 429}, codes
    finally:
        session.stop()


# ---------------------------------------------------------------- break 6: work budget, watchdog
# Issue 15 changed the policy (tissue/stepping/budget.py): any substeps count is scheduled by the frame
# budget, so what is refused is ONE step over the watchdog (an implicit solve on a huge lattice);
# the wedge below is still refused, now for its lattice x integrator, and the patch that is
# refused is the one that makes one step unbounded (substeps alone are accepted).
def test_break6_a_scene_over_the_work_budget_is_refused_before_it_is_applied(tmp_path):
    (tmp_path / "wedge.toml").write_text(
        'name = "wedge"\n[physics]\nlattice = [256, 256]\nintegrator = "implicit"\n'
        'substeps = 1000\naccuracy = "manual"\n[[loads]]\nparticle = 100\nforce = [0, 0, 1]\n')
    (tmp_path / "big.toml").write_text(
        'name = "big"\n[physics]\nlattice = [256, 256]\n[playback]\nplaying = false\n')
    client, session = make_api(data_dir=tmp_path)
    try:
        r = client.post("/api/scene", json={"name": "wedge.toml"}, headers=TOKEN)
        assert r.status_code == 422, r.text
        assert "physics.lattice" in r.text and "physics.integrator" in r.text and "budget" in r.text
        r = client.post("/api/scene", json={"name": "big.toml"}, headers=TOKEN)
        assert r.status_code == 200, r.text
        before = client.get("/api/params").json()
        r = client.patch("/api/params", json={"physics": {"integrator": "implicit",
                         "accuracy": "manual"}}, headers=TOKEN)
        assert r.status_code == 422, r.text
        assert "physics.integrator = implicit" in r.text and "budget" in r.text
        after = client.get("/api/params").json()
        assert (after["physics"], after["step"]) == (before["physics"], before["step"])
        r = client.patch("/api/params", json={"physics": {"substeps": 1000}}, headers=TOKEN)
        assert r.status_code == 200, r.text  # scheduled by the frame budget, not refused
        assert r.json()["step"]["substeps"] == 1000
        assert client.post("/api/scene", json={"name": "heart"}, headers=TOKEN).status_code == 200
    finally:
        session.stop()
    r = tissue("run", str(tmp_path / "wedge.toml"), "--steps", "1")
    assert r.returncode == 2 and "budget" in r.stderr and "Traceback" not in r.stderr


def test_break6_the_watchdog_cuts_a_long_frame_between_substeps(monkeypatch):
    import tissue.stepping.stepper as simmod
    from tissue.simulation import build_simulation

    sim = build_simulation("heart-fine")
    sim.set_load(500, (0, 0, 1.0))
    sim.advance(1 / 60)  # compile
    t0 = time.perf_counter()
    sim.advance(1 / 60)
    one = time.perf_counter() - t0
    sim.step_setting = sim.step_setting.__class__("symplectic", 1e-5, 1000, "manual", "test")
    # The frame budget would plan fewer substeps before the frame starts; the watchdog is the
    # backstop when the steps cost more than planned (a load spike): plan all of them here.
    monkeypatch.setattr(sim.frame_budget, "plan", lambda _integ, n, dt, _model: (n, dt))
    monkeypatch.setattr(simmod, "WATCHDOG_MS", max(20.0, 2e3 * one))
    t0 = time.perf_counter()
    sim.advance(1 / 60)
    took = time.perf_counter() - t0
    assert sim.watchdog_cuts == 1
    assert took < 3 * max(20.0, 2e3 * one) * 1e-3 + 0.05, took
    assert "ran over" in sim.message


# ---------------------------------------------------------------- break 7: body size, lists
def test_break7_big_bodies_are_refused_with_413_before_they_are_read():
    client, session = make_api()
    try:
        big = b'{"physics": {"fixed": [' + b"0," * 2_500_000 + b'0]}}'
        t0 = time.perf_counter()
        r = client.patch("/api/params", content=big, headers={
            **TOKEN, "Content-Type": "application/json"})
        assert r.status_code == 413, r.text[:200]
        assert time.perf_counter() - t0 < 5.0

        def chunks():  # no Content-Length: counted as it arrives
            for _ in range(40):
                yield b" " * 65536

        r = client.patch("/api/params", content=chunks(), headers={
            **TOKEN, "Content-Type": "application/json"})
        assert r.status_code == 413, r.text[:200]
        assert client.get("/api/health").status_code == 200
        assert len(client.get("/api/params").text) < 100_000
    finally:
        session.stop()


def test_break7_list_lengths_are_bounded_in_the_schema():
    from tissue.errors import SceneError
    from tissue.scene import scene_from_dict

    with pytest.raises(SceneError, match="physics.fixed"):
        scene_from_dict({"name": "x", "physics": {"fixed": [0] * 70_000}})
    with pytest.raises(SceneError, match="loads"):
        scene_from_dict({"name": "x", "loads": [{"particle": 0, "force": [0, 0, 1]}] * 2000})


# ---------------------------------------------------------------- break 8: bad files
BAD_DATA = ["huge_index.csv", "sparse.csv", "bigfield.csv", "big_lattice.npy", "truncated.npy"]
BAD_IMAGES = ["bomb.png", "grey12k.png", "truncated.png"]


@pytest.fixture(scope="module")
def bad_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("bad")
    write_bad_files(d)
    return d


@pytest.fixture(scope="module")
def bad_api(bad_dir):
    client, session = make_api(data_dir=bad_dir)
    yield client
    session.stop()


@pytest.mark.parametrize("name", BAD_DATA)
def test_break8_bad_data_files_are_422_quickly(bad_api, name):
    t0 = time.perf_counter()
    r = bad_api.post("/api/scene", json={"name": name}, headers=TOKEN)
    assert r.status_code == 422, r.text
    assert name in r.text
    assert time.perf_counter() - t0 < 10.0
    assert bad_api.get("/api/health").status_code == 200


@pytest.mark.parametrize("name", BAD_IMAGES)
def test_break8_bad_base_surface_patch_is_422_and_rolled_back(bad_api, bad_dir, name):
    before = bad_api.get("/api/params").json()
    r = bad_api.patch("/api/params", json={"geometry": {"base_surface": {
        "source": str(bad_dir / name), "enabled": True}}}, headers=TOKEN)
    assert r.status_code == 422, r.text
    assert name in r.text
    assert bad_api.get("/api/params").json()["geometry"] == before["geometry"]


@pytest.mark.parametrize("name", BAD_DATA + BAD_IMAGES)
def test_break8_the_cli_gives_one_line_and_exit_2(bad_dir, tmp_path, name):
    if name.endswith(".png"):
        scene = tmp_path / "s.toml"
        scene.write_text(f'name = "s"\n[geometry.base_surface]\nsource = "{bad_dir / name}"\n'
                         "enabled = true\n")
        target = str(scene)
    else:
        target = str(bad_dir / name)
    r = tissue("run", target, "--steps", "1")
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and name in lines[0], r.stderr
