"""Serial or parallel passes chosen by measurement (tissue.physics.fast.threads, issue 15).

The decision logic runs on a fake clock and fed step times; the CPU-hog test runs the real
kernel beside a busy process and compares the automatic choice with serial in interleaved
rounds (the limit derives from the measured serial time)."""

import os
import subprocess
import sys
import time

import numpy as np
import pytest

from tissue.errors import ParameterError
from tissue.physics import fast
from tissue.physics.fast.threads import (
    ABORT_FACTOR,
    ABORT_STEPS,
    WAKE_GAP_S,
    ThreadChoice,
    cpu_idle_seconds,
    default_choice,
    threads_setting,
)


def feed(ch, serial_s, parallel_s, steps):
    for _ in range(steps):
        par = ch.parallel_next()
        ch.record(par, parallel_s if par else serial_s)


def quick(**kw):
    """A ThreadChoice without the serial window and with no idle-core reading (always tries)."""
    return ThreadChoice(True, window_s=0.0, trial_s=0.0, idle=lambda: None, **kw)


def test_parallel_is_chosen_only_when_it_is_clearly_faster():
    ch = quick()
    ch.record(True, 1.0, compiled=True)  # a call that compiled is not a step time
    feed(ch, 1e-3, 0.5e-3, 20)
    assert (ch.mode, ch.phase) == ("parallel", "settled")
    ch = quick()
    feed(ch, 1e-3, 0.95e-3, 20)  # 5 % faster is inside the margin: serial
    assert ch.mode == "serial"


def test_serial_samples_come_in_one_block_before_any_parallel_step():
    """numba's OpenMP workers spin ~2 ms after a region: a serial step right after a parallel
    one is slowed by them, so calibration takes its serial samples first."""
    ch = quick()
    seen = []
    for _ in range(2 * ch.trials + 1):
        seen.append(ch.parallel_next())
        ch.record(seen[-1], 0.5e-3 if seen[-1] else 1e-3)
    assert seen == [False] * ch.trials + [True] * (ch.trials + 1)  # + the wake-up step
    assert ch.mode == "parallel" and ch.history[-1][2] == 1e-3


def test_stalled_parallel_steps_end_the_trial_at_once():
    """ABORT_STEPS slow steps in a row end the trial; one alone (a preempted step on a
    shared machine) does not: the trial goes on and decides on its median."""
    ch = quick()
    for _ in range(ch.trials):
        assert ch.parallel_next() is False
        ch.record(False, 1e-3)
    assert ch.parallel_next() is True
    ch.record(True, 0.5e-3)  # the wake-up step
    for _ in range(ABORT_STEPS - 1):
        ch.record(True, ABORT_FACTOR * 1e-3 * 1.01)
    assert ch.phase == "calibrating" and ch.parallel_next() is True
    ch.record(True, ABORT_FACTOR * 1e-3 * 1.01)
    assert (ch.mode, ch.phase) == ("serial", "settled") and ch.parallel_next() is False
    ch = quick()  # one slow step between fast ones: parallel still wins on the median
    feed(ch, 1e-3, 0.5e-3, ch.trials + 2)  # serial samples, the wake-up step, one trial step
    ch.record(True, 100e-3)
    feed(ch, 1e-3, 0.5e-3, ch.trials)
    assert (ch.mode, ch.phase) == ("parallel", "settled") and ch.history[-1][3] == 0.5e-3


def test_a_trial_lasts_trial_s_and_decides_on_the_median():
    """At least ``trial_s`` seconds of parallel steps (4 are too few on a jittery machine), and
    one slow step among them (2x: jitter, under the 3x abort rule) does not decide."""
    now = [0.0]
    ch = ThreadChoice(True, window_s=0.0, trial_s=0.02, idle=lambda: None, clock=lambda: now[0])
    feed(ch, 1e-3, 0.7e-3, ch.trials + 1)  # serial samples, the wake-up step
    steps = 0
    while ch.phase == "calibrating":
        ch.record(True, 2e-3 if steps == 3 else 0.7e-3)
        steps += 1
    total = 2e-3 + (steps - 1) * 0.7e-3
    assert steps > 4 and total >= 0.02 > total - 0.7e-3  # 20 ms of steps (27 here), not 4
    assert ch.mode == "parallel" and ch.history[-1][3] == 0.7e-3  # the median, not the mean


def test_the_wake_up_step_of_a_trial_is_not_a_measurement():
    """After the serial window numba's OpenMP threads sleep: the trial's first parallel step
    waits for them (measured 2-4x a warm step at N = 64). It neither ends the trial through
    the abort rule nor counts in the parallel mean."""
    ch = quick()
    feed(ch, 1e-3, 0.5e-3, ch.trials)
    assert ch.parallel_next() is True
    ch.record(True, 4e-3)  # 4x the serial step: would abort (1.5x) if it were a measurement
    assert ch.phase == "calibrating" and ch.parallel_next() is True
    feed(ch, 1e-3, 0.5e-3, ch.trials)
    assert (ch.mode, ch.phase) == ("parallel", "settled") and ch.history[-1][3] == 0.5e-3


def test_busy_cores_mean_serial_without_a_single_parallel_step():
    """Over the serial window the machine's idle CPU time is read: under 0.5 idle cores
    (a CPU hog per core) no parallel step runs at all; with a core idle the trial runs."""
    now, idle = [0.0], [0.0]
    ch = ThreadChoice(True, window_s=0.2, clock=lambda: now[0], idle=lambda: idle[0])
    ran = []
    for _ in range(300):  # serial steps of 1 ms, 0.1 idle cores beside them
        ran.append(ch.parallel_next())
        now[0] += 1e-3
        idle[0] += 0.1e-3
        ch.record(ran[-1], 1e-3)
        if ch.phase == "settled":
            break
    assert not any(ran) and (ch.mode, ch.busy) == ("serial", 1)
    assert ch.idle_cores == pytest.approx(0.1) and ch.history[-1][3] is None and ch.lost == 0.0
    ch = ThreadChoice(True, window_s=0.2, clock=lambda: now[0], idle=lambda: idle[0])
    for _ in range(400):  # a whole core idle: after the window, parallel trials
        par = ch.parallel_next()
        now[0] += 1e-3
        idle[0] += 1e-3
        ch.record(par, 0.4e-3 if par else 1e-3)
    assert ch.busy == 0 and ch.mode == "parallel" and ch.idle_cores == pytest.approx(1.0)


def test_the_serial_window_starts_at_the_first_step_not_at_construction():
    """A kernel built seconds before it steps (the bench builds every contender first) still
    gets a whole window of serial samples: its first, slower steps do not decide alone."""
    now = [0.0]
    ch = ThreadChoice(True, window_s=0.2, clock=lambda: now[0], idle=lambda: None)
    now[0] = 5.0
    for t in (3e-3, 2e-3, 2e-3, 2e-3):  # cold first steps
        now[0] += t
        ch.record(False, t)
    assert ch.parallel_next() is False  # not yet: 0.2 s of steps first
    for _ in range(400):  # warm: serial 1 ms, parallel 1.5 ms
        par = ch.parallel_next()
        now[0] += 1.5e-3 if par else 1e-3
        ch.record(par, 1.5e-3 if par else 1e-3)
    assert ch.mode == "serial" and ch.history[-1][2] == 1e-3 and ch.history[-1][3] == 1.5e-3


def test_cpu_idle_seconds_reads_proc_stat(tmp_path):
    stat = tmp_path / "stat"
    stat.write_text("cpu  100 0 50 700 30 0 0 0 0 0\ncpu0 50 0 25 350 15 0 0 0 0 0\n")
    assert cpu_idle_seconds(str(stat)) == pytest.approx(730 / os.sysconf("SC_CLK_TCK"))
    assert cpu_idle_seconds(str(tmp_path / "missing")) is None
    stat.write_text("garbage\n")
    assert cpu_idle_seconds(str(stat)) is None


def test_a_drift_or_the_recheck_interval_recalibrates():
    now = [0.0]
    ch = quick(clock=lambda: now[0], recheck_s=10.0)
    feed(ch, 1e-3, 0.5e-3, 12)
    assert ch.mode == "parallel"
    feed(ch, 1e-3, 4e-3, 30)  # the machine got busy: parallel steps stall (4x)
    assert ch.mode == "serial"  # recalibrated (and the stalled trial ended it)
    feed(ch, 1e-3, 4e-3, 300)  # (long enough that the stalled trial steps are < 2 % of the stepping)
    assert ch.phase == "settled" and ch.mode == "serial"
    now[0] = 11.0  # the interval: calibrate again, the machine is idle again
    feed(ch, 1e-3, 0.4e-3, 20)
    assert ch.mode == "parallel"


def test_a_step_after_a_pause_is_not_a_measurement():
    """Bursts of steps with pauses between them (the viewer's frames): the first step of a
    burst waits for the pool's sleeping threads. It neither counts as drift nor as a sample."""
    now = [0.0]

    def burst(ch, step_s, first_s, pause_s, bursts=40):
        for _ in range(bursts):
            now[0] += pause_s
            for j in range(4):
                par = ch.parallel_next()
                t = (first_s if j == 0 else step_s) if par else 1e-3
                now[0] += t
                ch.record(par, t)

    ch = quick(clock=lambda: now[0])
    burst(ch, 0.5e-3, 0.5e-3, 0.0, 5)
    assert (ch.mode, ch.phase) == ("parallel", "settled")
    burst(ch, 0.5e-3, 2e-3, 10 * WAKE_GAP_S)  # a slow first step after every pause: dropped
    assert (ch.mode, ch.phase) == ("parallel", "settled") and ch._avg == pytest.approx(0.5e-3)
    burst(ch, 0.5e-3, 2e-3, 0.5 * WAKE_GAP_S)  # no pause: the same steps are drift
    assert ch.phase == "calibrating" or len(ch.history) > 1


def test_an_inconclusive_trial_is_retried_soon():
    """Parallel within the margin of serial (5 % faster here): serial for now, asked again
    after retry_s (a preempted stretch of a 20 ms trial decides such a trial); parallel
    clearly slower (1.2x): the next calibration waits recheck_s."""
    now = [0.0]
    ch = quick(clock=lambda: now[0], recheck_s=20.0, retry_s=1.0)
    feed(ch, 1e-3, 0.95e-3, 20)
    assert (ch.mode, ch.retry) == ("serial", True)
    now[0] = 0.5
    feed(ch, 1e-3, 0.6e-3, 1)
    assert ch.phase == "settled"  # not yet
    now[0] = 1.5
    feed(ch, 1e-3, 0.6e-3, 20)  # the retry: parallel clearly faster now
    assert (ch.mode, ch.phase, ch.retry) == ("parallel", "settled", False) and len(ch.history) == 2
    ch = quick(clock=lambda: now[0], recheck_s=20.0, retry_s=1.0)
    feed(ch, 1e-3, 1.2e-3, 20)
    assert (ch.mode, ch.retry) == ("serial", False)
    now[0] += 5.0
    feed(ch, 1e-3, 0.6e-3, 20)
    assert ch.mode == "serial" and len(ch.history) == 1  # waits recheck_s, not retry_s


def test_small_models_and_forced_settings_are_not_timed(monkeypatch):
    assert default_choice(100, 2, None).timing is False
    assert default_choice(10**6, 1, None).timing is False
    assert default_choice(10**6, 2, True).mode == "parallel"
    monkeypatch.setenv("TISSUE_THREADS", "1")
    ch = default_choice(10**6, 2, None)
    assert (ch.timing, ch.mode) == (False, "serial")
    monkeypatch.setenv("TISSUE_THREADS", "2")
    assert default_choice(10**6, 2, None).mode == "parallel"
    assert threads_setting("auto") is None and threads_setting("3") == 3
    with pytest.raises(ParameterError, match="TISSUE_THREADS"):
        threads_setting("many")


pytestmark_numba = pytest.mark.skipif(not fast.NUMBA_AVAILABLE, reason="numba not importable")


@pytestmark_numba
def test_auto_kernel_equals_serial_results():
    from tissue_tools.bench.common import bench_model

    model, state = bench_model(64)
    auto = fast.FastKernel(model)
    ser = fast.FastKernel(model, parallel=False)
    assert auto.choice.timing  # 64 x 64 has enough springs to be measured
    a, b = state.copy(), state.copy()
    a2, b2 = state.copy(), state.copy()
    steps = 0
    while steps < 12 or (auto.choice.phase == "calibrating" and steps < 20_000):
        auto.step("symplectic", a, a2, None, 1e-4)  # through calibration: serial, then parallel trials
        ser.step("symplectic", b, b2, None, 1e-4)  # (unless the other cores are busy)
        a, a2, b, b2 = a2, a, b2, b
        steps += 1
    assert np.abs(a.x - b.x).max() <= 1e-12 * np.abs(b.x).max()
    assert auto.choice.phase == "settled"


@pytestmark_numba
@pytest.mark.slow
def test_under_a_cpu_hog_auto_is_at_most_5_percent_slower_than_serial():
    """A busy process per core beside the kernel: the automatic choice (its calibration
    included) against serial, in interleaved rounds of blocks of steps; the machine's own
    noise is measured in the same rounds by a second serial kernel ("control": the paired
    control / serial ratios' offset from 1 and half their interquartile range) and added to
    the 5 % allowance (the limit derives from the measured baseline). 31 rounds; a block lasts
    ~30 ms of serial stepping (several scheduler slices: one preemption of a few ms does not decide
    a round's ratio, as it did with 25-step blocks of ~10 ms). The calling thread's CPU-time
    ratio is printed beside it (not asserted: its margin under the hogs was ~5 % in 5 runs)."""
    from tissue_tools.bench.common import bench_model

    model, state = bench_model(96)
    fast.FastKernel(model, parallel=True).step("symplectic", state, state.copy(), None, 1e-4)  # compile
    probe = fast.FastKernel(model, parallel=False)
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(os.cpu_count() or 2)]
    try:
        time.sleep(0.3)
        out = state.copy()
        step_s = []
        for _ in range(30):  # a serial step's time beside the hogs (the median: preemptions aside)
            t0 = time.perf_counter()
            probe.step("symplectic", state, out, None, 1e-4)
            step_s.append(time.perf_counter() - t0)
        steps = int(min(400, max(25, 0.03 / float(np.median(step_s)))))
        kerns = {"auto": fast.FastKernel(model), "serial": fast.FastKernel(model, parallel=False),
                 "control": fast.FastKernel(model, parallel=False)}
        outs = {k: [state.copy(), state.copy()] for k in kerns}
        totals = {k: [] for k in kerns}
        cpus = {k: [] for k in kerns}  # the calling thread's CPU time: the per-step bookkeeping
        names = list(kerns)
        for r in range(31):  # interleaved rounds, order rotated
            for name in names[r % 3:] + names[: r % 3]:
                a, b = outs[name]
                c0, t0 = time.thread_time(), time.perf_counter()
                for _ in range(steps):
                    kerns[name].step("symplectic", a, b, None, 1e-4)
                    a, b = b, a
                totals[name].append(time.perf_counter() - t0)
                cpus[name].append(time.thread_time() - c0)
    finally:
        for h in hogs:
            h.kill()
            h.wait()
    def paired(t):  # per round, paired: auto / serial and (the machine's noise) control / serial
        auto, ctrl = np.array(t["auto"]) / np.array(t["serial"]), np.array(t["control"]) / np.array(t["serial"])
        q1, q3 = np.percentile(ctrl, [25, 75])
        return auto, abs(float(np.median(ctrl)) - 1.0) + (q3 - q1) / 2

    auto, noise = paired(totals)
    auto_cpu, noise_cpu = paired(cpus)
    choice = kerns["auto"].choice
    print(f"auto / serial median {np.median(auto):.3f} (limit {1.05 + noise:.3f}; CPU {np.median(auto_cpu):.3f},"
          f" limit {1.05 + noise_cpu:.3f}; {steps} steps a block): "
          f"{np.round(auto, 2).tolist()}; {choice.describe()}")
    assert choice.history, "the automatic choice never measured"
    assert float(np.median(auto)) <= 1.05 + noise, (np.round(auto, 2).tolist(), noise, choice.describe())
    # what the trials may cost: 2 % of the stepping time, exceeded by at most the trial that ended it
    assert choice.lost <= choice.budget * choice.spent + max(h[3] or 0 for h in choice.history) * choice.trials
    if choice.idle_cores is not None:  # the hogs left no core idle (Linux): not one parallel step
        assert choice.busy >= 1 and choice.lost == 0.0 and choice.mode == "serial", choice.describe()
