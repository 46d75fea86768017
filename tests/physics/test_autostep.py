"""Automatic step choice and the step guard (tissue.stepping.autostep)."""

import math

import numpy as np
import pytest

from tissue.errors import ParameterError
from tissue.physics.model import build_model
from tissue.physics.params import FamilyParams, PhysicsParams, VirtualParams
from tissue.physics.stability import critical_dt
from tissue.stepping.autostep import (
    ACCURACY_TOLERANCES,
    AUTO_INTEGRATORS,
    MAX_SUBSTEPS,
    StepChoice,
    choose_step,
    damped_critical_dt,
    explicit_article_dt,
    guard_step,
    parse_accuracy,
    pilot_error,
)


def plane(N=6, k=10.0, c=0.2, gamma=1.0, mass=0.05, law="linear", h=0.0, virtual=True):
    i, j = np.meshgrid(np.arange(N, dtype=float), np.arange(N, dtype=float), indexing="ij")
    lat = np.stack([i, j, 0.1 * np.sin(i) * np.cos(j)], -1)
    fams = {n: FamilyParams(k=k, c=c, law=law, h=h) for n in ("structural", "shear", "bending", "reinforcing")}
    vp = VirtualParams(enabled=virtual, creep=(0.0, 1.0, 0.0), relax=(0.0, 1.5, 0.0), c=0.1)
    return build_model(lat, PhysicsParams(families=fams, virtual=vp, mass=mass, global_damping=gamma))


def test_parse_accuracy():
    for name, tol in ACCURACY_TOLERANCES.items():
        assert parse_accuracy(name) == (name, tol)
    assert parse_accuracy("manual") == ("manual", None)
    assert parse_accuracy("tol:1e-4") == ("tol:1e-4", 1e-4)
    assert parse_accuracy(3e-3)[1] == 3e-3
    for bad in ("precise", "tol:abc", "tol:2", 0.0, -1e-3, float("nan"), True):
        with pytest.raises(ParameterError, match="accuracy"):
            parse_accuracy(bad)


def test_damped_critical_dt_reduces_to_undamped():
    undamped = plane(c=0.0, gamma=0.0, virtual=False)
    dtc, lam_k, lam_c = damped_critical_dt(undamped, iterations=200)
    assert lam_c == 0.0
    assert dtc == pytest.approx(2.0 / math.sqrt(lam_k))
    assert dtc == pytest.approx(critical_dt(undamped, method="power", iterations=200), rel=1e-6)
    damped = plane(c=0.5, gamma=2.0, virtual=False)
    assert damped_critical_dt(damped)[0] < critical_dt(damped, method="power")


@pytest.mark.parametrize("accuracy", ["fast", "balanced", "accurate", "tol:3e-4"])
def test_choose_step_meets_tolerance(accuracy):
    model = plane()
    frame_dt = 1.0 / 60.0
    choice = choose_step(model, accuracy, frame_dt)
    assert isinstance(choice, StepChoice)
    assert choice.integrator in AUTO_INTEGRATORS
    assert 1 <= choice.substeps <= MAX_SUBSTEPS
    assert choice.dt * choice.substeps == pytest.approx(frame_dt)
    tol = parse_accuracy(accuracy)[1]
    assert choice.tolerance == tol
    assert choice.est_error <= tol, choice.reason
    # leapfrog schemes are never chosen beyond their stability limit
    if choice.integrator != "implicit":
        assert choice.dt <= choice.dt_crit
    # the pilot, re-run on its own, confirms the estimate
    err, _, _ = pilot_error(model, choice.integrator, choice.substeps, frame_dt)
    assert err <= 1.5 * tol
    d = choice.to_dict()
    assert d["integrator"] == choice.integrator and isinstance(d["candidates"], list)


def test_stricter_accuracy_costs_more_and_errs_less(monkeypatch):
    """Asserts only what does not depend on wall time: which candidate is cheapest is
    measured (us per frame) and may differ under load (it once picked explicit, which the
    old cost table did not list: KeyError), so the test compares each integrator's own
    pilot result, with the pilot's time budget out of the way (no deadline cut-offs)."""
    from tissue.stepping import autostep

    monkeypatch.setattr(autostep, "PILOT_TIME_BUDGET", 1e9)
    model = plane()
    fast_, acc = choose_step(model, "fast"), choose_step(model, "accurate")
    assert acc.est_error <= ACCURACY_TOLERANCES["accurate"] < ACCURACY_TOLERANCES["fast"]
    assert fast_.est_error <= ACCURACY_TOLERANCES["fast"]
    by_fast = {c["integrator"]: c for c in fast_.candidates if c["meets"]}
    by_acc = {c["integrator"]: c for c in acc.candidates if c["meets"]}
    assert acc.integrator in by_acc and fast_.integrator in by_fast
    common = set(by_fast) & set(by_acc)
    assert common
    for name in common:  # the same scheme needs at least as many substeps for the stricter level
        assert by_acc[name]["substeps"] >= by_fast[name]["substeps"], name
        assert by_acc[name]["error"] <= by_fast[name]["error"] or (
            by_acc[name]["substeps"] == by_fast[name]["substeps"]), name
    assert any(by_acc[n]["substeps"] > by_fast[n]["substeps"] for n in common)


def test_manual_passes_through():
    model = plane()
    c = choose_step(model, "manual", manual=("explicit", 1e-4, 7))
    assert (c.integrator, c.dt, c.substeps, c.accuracy) == ("explicit", 1e-4, 7, "manual")
    with pytest.raises(ParameterError, match="manual"):
        choose_step(model, "manual")


def test_guard_step_actions():
    model = plane(k=1e3, mass=1e-3, c=0.0, gamma=0.0)
    dtc = damped_critical_dt(model)[0]
    assert guard_step(model, "symplectic", 0.5 * dtc).action == "ok"
    g = guard_step(model, "symplectic", 10 * dtc)
    assert g.action == "substepped" and g.substeps == math.ceil(10 / 0.9) and g.dt * g.substeps == pytest.approx(10 * dtc)
    assert guard_step(model, "verlet", 5000 * dtc).integrator == "implicit"
    assert guard_step(model, "implicit", 1.0).action == "ok"
    g = guard_step(model, "explicit", 0.1 * dtc)  # undamped: the article's scheme is never stable
    assert g.integrator == "symplectic" and "unstable at every dt" in g.message
    with pytest.raises(ParameterError, match="dt"):
        guard_step(model, "symplectic", float("nan"))


def test_explicit_article_limit_predicted():
    """The article's scheme with mass-proportional damping: dt < 2 gamma / lambda_max (within 10 %)."""
    from tissue_tools.bench.stability import measured_dt_limit

    model = plane(N=5, c=0.0, gamma=2.0, virtual=False)
    pred = explicit_article_dt(model)
    meas = measured_dt_limit(model, "explicit", steps=4000, lo=0.3 * pred, hi=3.0 * pred, iters=10, tol=1e-6)
    assert abs(meas / pred - 1.0) < 0.10


def test_simulation_uses_the_choice():
    """tissue.simulation: accuracy != "manual" picks the step and shows it (params / describe)."""
    from tissue.scene import resolve_scene
    from tissue.simulation import Simulation

    scene = resolve_scene("heart").model_copy(deep=True)
    scene.physics.accuracy = "fast"
    sim = Simulation(scene)
    sim.wait_for_step_choice(120)  # the pilot runs off the simulation thread
    choice = sim.describe()["step_choice"]
    params = sim.params()
    step, ph = params["step"], params["physics"]
    assert (step["integrator"], step["substeps"], step["source"]) == (
        choice["integrator"], choice["substeps"], "chosen")
    assert step["dt"] * step["substeps"] == pytest.approx(1.0 / scene.playback.fps)
    # the user's own values stay as the scene set them
    assert (ph["integrator"], ph["dt"], ph["substeps"]) == (
        scene.physics.integrator, scene.physics.dt, scene.physics.substeps)
    assert sim.integrator.name == choice["integrator"]
    assert choice["est_error"] <= ACCURACY_TOLERANCES["fast"]
    sim.begin_drag("t", sim.model.rest[100])
    sim.move_drag("t", sim.model.rest[100] + 0.5)
    for _ in range(10):
        info = sim.advance(1.0 / 60.0)
    assert info.message == "" and np.isfinite(info.vertices).all()
    manual = resolve_scene("heart")
    assert Simulation(manual).describe()["step_choice"] is None
