"""Large lattices stay interactive (tissue.stepping.frame_budget, issue 15): a frame whose substeps
do not fit the budget runs fewer, longer steps within the stability guard, never freezing."""

import math
import time

import numpy as np
import pytest

from tissue.errors import SceneError
from tissue.scene import resolve_scene
from tissue.simulation import Simulation
from tissue.stepping.autostep import STABILITY_SAFETY, damped_critical_dt
from tissue.stepping.budget import WATCHDOG_MS, check_step_work, frame_work_ms, step_ms
from tissue.stepping.frame_budget import FrameBudget


class _Model:  # plan() needs the model only for the guard, which these tests set
    pass


def test_full_substeps_while_they_fit():
    b = FrameBudget(budget_s=0.02)
    assert b.plan("symplectic", 16, 1e-3, _Model()) == (16, 1e-3)  # nothing measured yet
    b.record(16, 0.016)  # 1 ms per step: 16 ms fit in 20 ms
    assert b.plan("symplectic", 16, 1e-3, _Model()) == (16, 1e-3) and b.note == "" and b.speed == 1.0


def test_fewer_steps_longer_within_the_guard_then_slower_than_real_time():
    b = FrameBudget(budget_s=0.02)
    for _ in range(3):
        b.record(16, 0.064)  # 4 ms per step: 5 fit
    b._dt_guard = 5e-3  # the stability guard allows 5 x the set dt
    n, dt = b.plan("symplectic", 16, 1e-3, _Model())
    assert n == 5 and math.isclose(dt, 16e-3 / 5) and b.speed == 1.0  # real time kept
    b._dt_guard = 2e-3  # a stiffer model: the guard caps dt, the model runs slower
    n, dt = b.plan("symplectic", 16, 1e-3, _Model())
    assert n == 5 and dt == 2e-3 and math.isclose(b.speed, 10e-3 / 16e-3)
    assert "5 of 16 substeps" in b.note and "0.62 x real time" in b.note
    b.record(5, 0.002)  # steps got cheap again: back to the full setting (the median follows)
    assert b.plan("symplectic", 16, 1e-3, _Model())[0] == 5  # one cheap frame is not enough
    for _ in range(8):
        b.record(5, 0.002)
    assert b.plan("symplectic", 16, 1e-3, _Model()) == (16, 1e-3)
    for _ in range(3):
        b.record(16, 1.0)  # a few load spikes do not cut the substeps
    assert b.plan("symplectic", 16, 1e-3, _Model()) == (16, 1e-3)


def test_a_large_lattice_keeps_its_frame_rate_and_stays_stable(monkeypatch):
    # serial kernel: the thread choice's parallel trials (a stalled region under load costs
    # ~20 ms) would make the measured baseline and the budgeted frames incomparable
    monkeypatch.setenv("TISSUE_THREADS", "1")
    scene = resolve_scene("heart").model_copy(deep=True)
    scene.physics.lattice = (96, 96)
    scene.playback.playing = False
    sim = Simulation(scene)
    centre = sim.model.rest[sim.model.n // 2 + 48]
    sim.begin_drag("t", centre)
    sim.move_drag("t", centre + np.array([0.0, 0.0, 1.0]))
    sim.frame_budget.enabled = False
    full = [sim.advance(1 / 60).frame_ms for _ in range(4)][1:]  # the measured baseline
    t_full = float(np.median(full))
    sim.frame_budget = FrameBudget(budget_s=t_full / 4e3)  # a quarter of a full frame's time
    frames = [sim.advance(1 / 60) for _ in range(8)]
    ms = float(np.median([f.frame_ms for f in frames[2:]]))
    guard = STABILITY_SAFETY * damped_critical_dt(sim.model)[0]
    assert ms < 0.6 * t_full, (ms, t_full, sim.frame_budget.describe())
    assert "substeps per frame" in sim.frame_budget.note
    assert sim.frame_budget._dt_guard == guard
    assert np.isfinite(sim.state.x).all() and frames[-1].physics_active
    assert "restored" not in sim.message  # no divergence (a watchdog cut under load may be said)
    assert np.abs(sim.state.x - sim.model.rest).max() > 1e-3  # the drag still moves the tissue


def test_the_policy_refuses_only_what_one_step_cannot_bound():
    """tissue.stepping.budget: any substeps count is the frame budget's to schedule; one step over the
    watchdog is refused, naming the lattice and the integrator, with what would fit."""
    for integ in ("symplectic", "explicit", "verlet"):
        check_step_work((256, 256), integ, "scene")  # the largest lattice: one step fits
    assert frame_work_ms(128 * 128, 16, "symplectic") < 50.0  # the 128 x 128 heart was refused
    check_step_work((128, 128), "implicit", "scene")
    with pytest.raises(SceneError) as err:
        check_step_work((256, 256), "implicit", "params")
    msg = str(err.value)
    assert msg.startswith("params: physics.lattice = 256 x 256 with physics.integrator = implicit")
    assert f"over the {WATCHDOG_MS:.0f} ms" in msg and "symplectic" in msg
    side = int(msg.split("at most ")[1].split(" x ")[0])
    assert step_ms(side**2, "implicit") <= WATCHDOG_MS < step_ms((side + 1) ** 2, "implicit")
    assert step_ms(256**2, "implicit") == pytest.approx(8 * step_ms(128**2, "implicit"))  # CG: x side


def test_many_substeps_on_a_large_lattice_are_scheduled_from_the_first_frame(monkeypatch):
    monkeypatch.setenv("TISSUE_THREADS", "1")  # no parallel trial steps in the frames timed
    scene = resolve_scene("heart").model_copy(deep=True)
    scene.physics.lattice = (128, 128)
    scene.physics.substeps = 1000  # refused before issue 15's policy (~4 s per frame estimated)
    scene.playback.playing = False
    sim = Simulation(scene)
    assert sim.frame_budget.step_s == pytest.approx(step_ms(sim.model.n, "symplectic") * 1e-3)
    centre = sim.model.rest[sim.model.n // 2 + 64]
    sim.begin_drag("t", centre)
    sim.move_drag("t", centre + np.array([0.0, 0.0, 1.0]))
    planned = sim.frame_budget.plan("symplectic", 1000, scene.physics.dt, sim.model)[0]
    assert 1 <= planned < 1000  # planned on the estimate before anything was measured
    sim.advance(1 / 60)  # the first call loads the compiled kernels (the watchdog may cut it)
    sim.message = ""
    info = sim.advance(1 / 60)
    assert info.physics_active and "of 1000 substeps per frame" in info.message, info.message
    assert np.isfinite(sim.state.x).all()


def test_a_recovery_message_outlives_the_watchdogs_warning(monkeypatch):
    """The last good state restored, then a frame over the watchdog: the user still reads what
    happened for KEEP_RECOVERY_S; after that the watchdog's own warning shows again."""
    import tissue.stepping.stepper as stepper_module

    scene = resolve_scene("heart").model_copy(deep=True)
    scene.playback.playing = False
    sim = Simulation(scene)
    st = sim.stepper
    st.restore_last_good("the step diverged: restored the last good state")
    monkeypatch.setattr(stepper_module, "WATCHDOG_MS", 0.0)  # every frame runs over
    control = sim.control()
    assert st.substeps(4, control) < 4 and st.watchdog_cuts >= 1
    assert "restored the last good state" in st.message
    st._recovered_at -= stepper_module.KEEP_RECOVERY_S + 1.0
    st.substeps(4, control)
    assert "the frame ran over" in st.message


def test_the_live_warning_says_when_and_clears_when_it_no_longer_holds(monkeypatch):
    """The watchdog's warning shows while frames run over and clears SHOW_CONDITION_S after
    the last cut; an event (a restored state) shows with its age for SHOW_EVENT_S. Before,
    "the frame ran over 100 ms" stayed in the Status for good after one slow frame."""
    import tissue.stepping.stepper as stepper_module

    scene = resolve_scene("heart").model_copy(deep=True)
    scene.playback.playing = False
    sim = Simulation(scene)
    st, control = sim.stepper, sim.control()
    monkeypatch.setattr(stepper_module, "WATCHDOG_MS", 0.0)  # this frame runs over
    st.substeps(4, control)
    now = time.monotonic()
    assert st.live_message(now).startswith("the frame ran over") and "(now)" in st.live_message(now)
    assert "last 2 s ago" in st.live_message(now + 2.0)
    later = now + stepper_module.SHOW_CONDITION_S + 0.5
    assert st.live_message(later) == ""  # no frame ran over since: it no longer holds
    assert "ran over" in st.message  # the record stays for reports
    assert sim.frame_info().message == "" or "ran over" in sim.frame_info().message

    st.restore_last_good("the step diverged: restored the last good state")
    now = time.monotonic()
    assert st.live_message(now + 12.0).endswith("(12 s ago)")
    assert st.live_message(now + stepper_module.SHOW_EVENT_S + 1.0) == ""
    # a stepper built for a new model keeps the message and when it happened
    sim.update_params({"physics": {"reinforcing": {"k": 0.0}}})  # a family off: new objects
    assert sim.stepper is not st
    assert sim.stepper.live_message(now + 12.0).endswith("(12 s ago)")
