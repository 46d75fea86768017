"""Serial or parallel passes, chosen by measurement: :class:`ThreadChoice`.

A ``prange`` region pays on an idle multi-core machine at large lattices and stalls when
the other cores are busy (a thread of the region waits for a time slice), so each kernel
decides from its own steps. The measurements behind every rule: docs/decisions/threads.md.

1. calibrating: the first steps run serial (at least ``trials`` of them, for at least
   ``window_s`` seconds, in one block: a serial step right after a region shares the
   cores with its still-spinning workers) while the machine's idle CPU time is read
   (Linux ``/proc/stat``, :func:`cpu_idle_seconds`). Less than ``min_idle`` idle cores
   beside the caller: serial, without a parallel step (a region would wait for busy cores).
   Otherwise one wake-up step (the pool's threads sleep after the serial window) and at
   least ``trials`` parallel steps lasting ``trial_s`` seconds (fewer decide by noise).
   :data:`ABORT_STEPS` steps in a row slower than :data:`ABORT_FACTOR` x the slowest
   recent serial step end the trial (a stall; one slow step alone is a preemption).
   Parallel is chosen when its median step is below ``margin`` x the serial median.
2. settled: the chosen mode's step time is followed by an exponential average; a drift by
   more than ``drift`` in the direction that could change the answer, or ``recheck_s``
   seconds (``retry_s`` after an inconclusive trial: within the margin either way),
   calibrate again, while the time lost in parallel trials that did not pay stays below
   ``budget`` of all the stepping time (the bound on what the choice can cost).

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

#: springs below which a model always runs serial (a region's hand-off costs more than it saves)
PARALLEL_MIN_SPRINGS = 16_000

#: ABORT_STEPS parallel trial steps in a row, each slower than ABORT_FACTOR x the slowest
#: recent serial one, end the trial (a stalled region is 15-250x; a jittery one under 2x)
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
        # within the margin either way the trial is inconclusive (one preempted stretch decides it)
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
        (dropped): after a pause the first region waits for the pool's sleeping threads,
        which would read as "parallel got slower"."""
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
