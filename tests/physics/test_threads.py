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
from tissue.physics.fast.threads import ABORT_FACTOR, ThreadChoice, default_choice, threads_setting


def feed(ch, serial_s, parallel_s, steps):
    for _ in range(steps):
        par = ch.parallel_next()
        ch.record(par, parallel_s if par else serial_s)


def test_parallel_is_chosen_only_when_it_is_clearly_faster():
    ch = ThreadChoice(True)
    ch.record(True, 1.0, compiled=True)  # a call that compiled is not a step time
    feed(ch, 1e-3, 0.5e-3, 20)
    assert (ch.mode, ch.phase) == ("parallel", "settled")
    ch = ThreadChoice(True)
    feed(ch, 1e-3, 0.95e-3, 20)  # 5 % faster is inside the margin: serial
    assert ch.mode == "serial"


def test_a_stalled_parallel_step_ends_the_trial_at_once():
    ch = ThreadChoice(True)
    assert ch.parallel_next() is False
    ch.record(False, 1e-3)
    assert ch.parallel_next() is True
    ch.record(True, ABORT_FACTOR * 1e-3 * 1.01)
    assert (ch.mode, ch.phase) == ("serial", "settled") and ch.parallel_next() is False


def test_a_drift_or_the_recheck_interval_recalibrates():
    now = [0.0]
    ch = ThreadChoice(True, clock=lambda: now[0], recheck_s=10.0)
    feed(ch, 1e-3, 0.5e-3, 12)
    assert ch.mode == "parallel"
    feed(ch, 1e-3, 2e-3, 30)  # the machine got busy: parallel steps slow down
    assert ch.mode == "serial"  # recalibrated (and the stalled trial ended it)
    feed(ch, 1e-3, 2e-3, 50)
    assert ch.phase == "settled" and ch.mode == "serial"
    now[0] = 11.0  # the interval: calibrate again, the machine is idle again
    feed(ch, 1e-3, 0.4e-3, 20)
    assert ch.mode == "parallel"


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
    for _ in range(12):  # through calibration: serial and parallel steps alternate
        auto.step("symplectic", a, a2, None, 1e-4)
        ser.step("symplectic", b, b2, None, 1e-4)
        a, a2, b, b2 = a2, a, b2, b
    assert np.abs(a.x - b.x).max() <= 1e-12 * np.abs(b.x).max()
    assert auto.choice.phase == "settled"


@pytestmark_numba
@pytest.mark.slow
def test_under_a_cpu_hog_auto_is_at_most_5_percent_slower_than_serial():
    """A busy process per core beside the kernel: the automatic choice (its calibration
    included) against serial, in interleaved rounds of blocks of steps; the machine's own
    noise is measured in the same rounds by a second serial kernel ("control": the paired
    control / serial ratios' offset from 1 and half their interquartile range) and added to
    the 5 % allowance (the limit derives from the measured baseline)."""
    from tissue_tools.bench.common import bench_model

    model, state = bench_model(96)
    fast.FastKernel(model, parallel=True).step("symplectic", state, state.copy(), None, 1e-4)  # compile
    fast.FastKernel(model, parallel=False).step("symplectic", state, state.copy(), None, 1e-4)
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(os.cpu_count() or 2)]
    try:
        time.sleep(0.3)
        kerns = {"auto": fast.FastKernel(model), "serial": fast.FastKernel(model, parallel=False),
                 "control": fast.FastKernel(model, parallel=False)}
        outs = {k: [state.copy(), state.copy()] for k in kerns}
        totals = {k: [] for k in kerns}
        names = list(kerns)
        for r in range(15):  # interleaved rounds, order rotated
            for name in names[r % 3:] + names[: r % 3]:
                a, b = outs[name]
                t0 = time.perf_counter()
                for _ in range(25):
                    kerns[name].step("symplectic", a, b, None, 1e-4)
                    a, b = b, a
                totals[name].append(time.perf_counter() - t0)
    finally:
        for h in hogs:
            h.kill()
            h.wait()
    # per round, paired: auto / serial and (the machine's noise) control / serial
    auto = np.array(totals["auto"]) / np.array(totals["serial"])
    ctrl = np.array(totals["control"]) / np.array(totals["serial"])
    q1, q3 = np.percentile(ctrl, [25, 75])
    noise = abs(float(np.median(ctrl)) - 1.0) + (q3 - q1) / 2
    choice = kerns["auto"].choice
    assert choice.history, "the automatic choice never measured"
    assert float(np.median(auto)) <= 1.05 + noise, (totals, choice.describe(), choice.history)
    # what the trials may cost: 2 % of the stepping time, exceeded by at most the trial that ended it
    assert choice.lost <= choice.budget * choice.spent + max(h[3] or 0 for h in choice.history) * choice.trials
