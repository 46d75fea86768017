"""Serial or parallel passes, chosen by measurement: :class:`ThreadChoice`.

A ``prange`` region pays on an idle multi-core machine at large lattices and stalls when
the other cores are busy (a thread of the region waits for a time slice: measured ~10 ms
per step under load on the shared 2-core machines, against 0.04-0.6 ms serial). So the
kernel decides per model from its own steps:

1. calibrating: the first steps run serial (at least ``trials`` of them, and for at least
   ``window_s`` seconds) while the machine's idle CPU time is read (Linux ``/proc/stat``,
   :func:`cpu_idle_seconds`). When less than ``min_idle`` cores stood idle beside the
   caller over that window, the other cores are busy: serial is chosen without any parallel
   step (a region there waits for time slices of busy cores). Otherwise one wake-up step
   and parallel steps follow, at least ``trials`` of them and at least ``trial_s`` seconds
   of them (the wake-up step is not a measurement: after the serial window numba's OpenMP
   threads sleep, and the first region waits for them to wake: measured 2-4x a warm
   parallel step at N = 64, which ended every trial at once through the abort rule below;
   and 4 steps were too few: steps 2-5 of a trial at N = 128 ran 0.80-0.92x serial, steps
   6-64 0.80x, so the 10 % margin was a coin toss). :data:`ABORT_STEPS` (2) steps in a
   row, each slower than :data:`ABORT_FACTOR` x the slowest of the last ``trials`` serial
   steps, end the trial at once (two stalled steps are the whole price; one alone is a
   preemption, not a stall). Parallel is chosen only if its median step
   time is below ``margin`` x the serial median. The serial
   steps come first and in one block: a serial step right after a parallel one shares the
   cores with numba's OpenMP workers, which spin ~2 ms after each region (libgomp's default
   wait policy; measured), so interleaved serial samples were inflated (a serial step
   right after a parallel one: 1.9-2.7x the median serial step at load 9.5, N = 96 / 64)
   and fired false "serial got faster" re-checks, each costing another trial. The window
   starts at the first measured step (not at the kernel's construction: in the peer bench
   the kernels are built seconds before their first steps, so the window was over after 4
   cold samples, 2.4x the warm serial step, and parallel was chosen where it did not pay).
2. settled: the chosen mode's step time is followed by an exponential average; when it
   drifts by more than ``drift`` (relative) from its calibrated value in the direction
   that could change the answer (parallel got slower: the cores got busy; serial got
   faster: they may have become idle), or every ``recheck_s`` seconds (``retry_s`` after an
   inconclusive trial: parallel within the margin of serial, either way), calibration runs
   again - but only while the time lost in parallel trials that did not pay stays below
   ``budget`` (2 %) of all the stepping time so far. That bounds what the choice can cost
   against plain serial: nothing while the machine is busy, else one stalled trial step,
   then at most 2 % of the run.

``TISSUE_THREADS`` forces: ``1`` serial, ``2`` (or any k > 1) parallel with k chunks,
``auto`` (the default) the measurement above. Models below :data:`PARALLEL_MIN_SPRINGS`
springs never go parallel (the region's fixed cost exceeds their whole step) and are not
timed at all. Times are seconds (``time.perf_counter``).
"""

from __future__ import annotations

import os
import time

from tissue.errors import ParameterError

__all__ = ["ABORT_FACTOR", "ABORT_STEPS", "PARALLEL_MIN_SPRINGS", "WAKE_GAP_S", "ThreadChoice", "cpu_idle_seconds",
           "threads_setting"]

#: springs below which a model always runs serial (N = 48: ~17 000 springs; a 2-thread
#: region's hand-off is ~5-20 us idle, a step there ~150 us)
PARALLEL_MIN_SPRINGS = 16_000

#: ABORT_STEPS parallel trial steps in a row, each slower than ABORT_FACTOR x the slowest
#: recent serial one, end the trial (a stalled region under load: ~10 ms, 15-250x a serial
#: step, every step; a jittery step of an idle machine's trial stays under 2x, but one
#: preempted step among the ~100-800 of a 20 ms trial happens on a shared VM: it ended a
#: trial at N = 64 whose median was 0.8x serial, so one slow step alone does not abort)
ABORT_FACTOR = 3.0
ABORT_STEPS = 2

#: a step starting more than this (seconds) after the previous one ended is not timed (the
#: pool's threads went to sleep meanwhile; libgomp spins ~2 ms, then sleeps)
WAKE_GAP_S = 1e-3

#: /proc/stat counts in USER_HZ ticks (100 per second on Linux)
_TICK_S = 1.0 / (os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100)


def cpu_idle_seconds(path: str = "/proc/stat") -> float | None:
    """Idle CPU seconds of the whole machine since boot, summed over its cores (the ``idle``
    and ``iowait`` columns of the ``cpu`` line of ``/proc/stat``, in USER_HZ ticks: 10 ms
    resolution), or None where that file does not exist or does not parse (not Linux)."""
    try:
        with open(path, encoding="ascii") as f:
            fields = f.readline().split()
        return (int(fields[4]) + int(fields[5])) * _TICK_S if fields[0] == "cpu" else None
    except (OSError, ValueError, IndexError):
        return None


def threads_setting(env: str | None = None) -> int | None:
    """``TISSUE_THREADS`` as ``None`` (auto), 1 (serial) or k > 1 (parallel, k chunks).

    Raises ParameterError naming the variable and the value when it is not ``auto`` or a
    positive integer.
    """
    raw = os.environ.get("TISSUE_THREADS", "auto") if env is None else env
    raw = raw.strip().lower()
    if raw in ("", "auto"):
        return None
    try:
        k = int(raw)
    except ValueError:
        k = 0
    if k < 1:
        raise ParameterError(f"TISSUE_THREADS: expected 'auto' or a positive integer, got {raw!r}")
    return k


def _median(values: list[float]) -> float:
    """The upper median of a non-empty list (no interpolation: one of the samples)."""
    return sorted(values)[len(values) // 2]


class ThreadChoice:
    """Which variant (serial / parallel) the next step runs, learnt from timed steps.

    Use: ``par = choice.parallel_next()``, run the step with that variant, then
    ``choice.record(par, seconds)``. ``candidate`` False (small model, one thread, or
    forced): :meth:`parallel_next` returns ``forced`` (False by default) and nothing is
    timed (``timing`` is False). ``mode`` is ``"serial"`` / ``"parallel"`` (the current
    choice), ``phase`` ``"calibrating"`` / ``"settled"`` / ``"fixed"``; ``history`` the
    decisions ``(time, mode, serial median s, parallel median s or None)`` (last 20; None:
    no parallel trial, the other cores were busy); ``idle_cores`` the idle cores measured
    over the last calibration's serial window (None: not measurable here); ``busy`` how
    many calibrations found the machine busy and ran no parallel step; ``retry`` True when
    the last trial was inconclusive (parallel within the margin of serial, either way:
    calibrated again after ``retry_s``, not ``recheck_s``). ``clock`` (seconds)
    and ``idle`` (idle CPU seconds of the machine, or None) are injectable for tests.
    """

    #: serial samples kept per calibration (the median and the abort reference use them)
    KEEP = 64

    def __init__(self, candidate: bool, forced: bool | None = None, trials: int = 4,
                 margin: float = 0.9, drift: float = 0.25, recheck_s: float = 20.0, retry_s: float = 1.0,
                 budget: float = 0.02, window_s: float = 0.2, min_idle: float = 0.5,
                 trial_s: float = 0.02, clock=time.perf_counter, idle=cpu_idle_seconds):  # fmt: skip
        self.trials, self.margin, self.drift, self.recheck_s = int(trials), float(margin), float(drift), recheck_s
        self.retry_s = float(retry_s)
        self._wait = recheck_s  # seconds from the last decision to the next calibration
        self.trial_s = float(trial_s)
        self.budget, self.window_s, self.min_idle = float(budget), float(window_s), float(min_idle)
        self.clock, self.idle = clock, idle
        self.spent = 0.0  # seconds of all timed steps
        self.lost = 0.0  # seconds parallel trial steps took beyond the serial median
        self.busy = 0
        self.idle_cores: float | None = None
        self.history: list[tuple[float, str, float, float | None]] = []
        self.retry = False  # the last trial was inconclusive: calibrate again after retry_s
        self._last_end: float | None = None  # when the last recorded step ended (clock)
        if forced is not None or not candidate:
            self.phase = "fixed"
            self.mode = "parallel" if forced else "serial"
            self.timing = False
        else:
            self.timing = True
            self._start()

    def _start(self) -> None:
        self.phase = "calibrating"
        self.mode = "serial"
        self._serial: list[float] = []
        self._parallel: list[float] = []
        self._trying = False  # True once the serial window is done and the cores were idle
        self._woke = False  # True once the trial's first (wake-up) parallel step ran
        self._slow = 0  # consecutive trial steps slower than ABORT_FACTOR x serial
        self._t0, self._idle0 = self.clock(), None  # (re)set at the first serial sample

    def parallel_next(self) -> bool:
        """True when the next step should run the parallel variant."""
        if self.phase == "calibrating":
            return self._trying
        return self.mode == "parallel"

    def _settle(self, mode: str) -> None:
        ser = _median(self._serial)
        par = _median(self._parallel) if self._parallel else None
        if mode == "serial" and par is not None:
            self.lost += max(0.0, par - ser) * len(self._parallel)
        self.mode = mode
        self.phase = "settled"
        self._ref = par if mode == "parallel" else ser
        self._avg = self._ref
        self._since = self.clock()
        # a trial within the margin either way (parallel median between margin x and 1 /
        # margin x the serial one) is inconclusive: one preempted stretch of a 20 ms trial
        # decides it (peer runs at N = 128: first trials at 0.92-1.03x serial where the other
        # kernels' trials a second later measured 0.55-0.65x): asked again soon
        self.retry = mode == "serial" and par is not None and par < ser / self.margin
        self._wait = self.retry_s if self.retry else self.recheck_s
        self.history = [*self.history[-19:], (self._since, mode, ser, par)]

    def _window_done(self) -> None:
        """After the serial window: try parallel, or settle serial when the cores are busy."""
        elapsed = self.clock() - self._t0
        now = self.idle() if self._idle0 is not None else None
        self.idle_cores = None if now is None or elapsed <= 0 else (now - self._idle0) / elapsed
        if self.idle_cores is not None and self.idle_cores < self.min_idle:
            self.busy += 1
            self._settle("serial")
        else:
            self._trying = True

    def record(self, parallel: bool, seconds: float, compiled: bool = False) -> None:
        """Account one step of ``seconds`` run with the ``parallel`` variant, just ended;
        ``compiled``: that call compiled or loaded a kernel. Neither such a step nor one that
        started more than :data:`WAKE_GAP_S` after the previous one ended is a measurement
        (dropped): after a pause numba's OpenMP threads sleep and the first region waits for
        them (measured, N = 64: +50-70 % after a 2-20 ms pause), as after every frame of the
        viewer, whose substeps come in bursts, or a block of the bench's interleaved rounds;
        counted, those steps read as "parallel got slower" and fired re-calibrations."""
        now = self.clock()
        paused = self._last_end is not None and now - seconds - self._last_end > WAKE_GAP_S
        self._last_end = now
        if not self.timing or compiled or paused:
            return
        self.spent += seconds
        if self.phase == "calibrating":
            if not parallel:
                if not self._serial:  # the window starts at the first measured step
                    self._t0, self._idle0 = self.clock(), self.idle()
                self._serial = [*self._serial[1 - self.KEEP:], seconds]
                if not self._trying and len(self._serial) >= self.trials and self.clock() - self._t0 >= self.window_s:
                    self._window_done()
                return
            if not self._woke:  # the region's first step wakes the pool's sleeping threads
                self._woke = True
                return
            self._parallel.append(seconds)
            slow = seconds > ABORT_FACTOR * max(self._serial[-self.trials:])
            self._slow = self._slow + 1 if slow else 0
            if self._slow >= ABORT_STEPS:
                self._settle("serial")  # a stalled region: no more trials now
            elif len(self._parallel) >= self.trials and sum(self._parallel) >= self.trial_s:
                faster = _median(self._parallel) < self.margin * _median(self._serial)
                self._settle("parallel" if faster else "serial")
            return
        self._avg += 0.1 * (seconds - self._avg)
        ratio = self._avg / self._ref if self._ref > 0 else 1.0
        drifted = ratio > 1.0 + self.drift if self.mode == "parallel" else ratio < 1.0 - self.drift
        if (drifted or self.clock() - self._since > self._wait) and self.lost <= self.budget * self.spent:
            self._start()

    def describe(self) -> dict:
        """The current choice as a plain dict (for FrameInfo / logs / the bench JSON)."""
        out = {"mode": self.mode, "phase": self.phase, "idle_cores": self.idle_cores, "busy": self.busy}
        if self.history:
            _t, _m, ser, par = self.history[-1]
            out.update(serial_us=ser * 1e6, parallel_us=None if par is None else par * 1e6)
        return out


def default_choice(springs: int, threads: int, parallel: bool | None) -> ThreadChoice:
    """The ThreadChoice of a kernel: ``parallel`` True / False forces; None reads
    ``TISSUE_THREADS`` (auto: measured when the model has >= PARALLEL_MIN_SPRINGS springs
    and numba more than one thread)."""
    if parallel is not None:
        return ThreadChoice(False, forced=bool(parallel) and threads > 1)
    k = threads_setting()
    if k is not None:
        return ThreadChoice(False, forced=k > 1 and threads > 1)
    return ThreadChoice(threads > 1 and springs >= PARALLEL_MIN_SPRINGS)
