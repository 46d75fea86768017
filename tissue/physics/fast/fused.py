"""The fused serial substeps' Python side: their one compile per process on a background
thread (:class:`FusedCompile`, :data:`FUSED`) and the frame's calls of several steps each before
a deadline (:func:`chunked_steps`). The compiled code: :mod:`tissue.physics.fast.serial`."""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable

from tissue.physics.fast.serial import serial_steps


def chunked_steps(call, a, b, dt: float, count: int, deadline: float, step_s: float):
    """Up to ``count`` steps of ``dt`` (time) from State ``a``, alternating with ``b``, as
    fused calls ``call(src, dst, k) -> (done, nbad)`` of up to ``k`` steps; the States' times
    are set as a step at a time sets them. Before a ``deadline`` (``time.perf_counter()``) a
    call takes the steps that fit by ``step_s`` (s a step, at least one), so the frame still
    stops between steps once it has passed. Returns (done, nbad, the last call's output
    State: the failing step's when nbad > 0, the time per step of the last call)."""
    done, nbad, t, src, dst = 0, 0, a.t, a, b
    while done < count:
        k = count - done
        if deadline != math.inf:
            k = max(1, min(k, int((deadline - time.perf_counter()) / step_s)))
        t0 = time.perf_counter()
        n, nbad = call(src, dst, k)
        if n:
            step_s = max((time.perf_counter() - t0) / n, 1e-7)
        for _ in range(n):
            t += dt
            dst.t = t
            src, dst = dst, src
        done += n
        if nbad or (done < count and time.perf_counter() > deadline):
            break
    return done, nbad, dst, step_s


class FusedCompile:
    """Whether :func:`serial_steps` is compiled (or loaded) for a pack type, and its one
    compile per pack type on a daemon thread. One per process (:data:`FUSED`), as numba's
    dispatcher is: the compiled code it records is shared by every kernel of the process."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._started: set = set()  # pack types whose compile was started (at most 2: precisions)
        self._threads: list[threading.Thread] = []  # their compile threads (at most 2)

    @staticmethod
    def ready(pack_type) -> bool:
        """True when :func:`serial_steps` has code for packs of ``pack_type`` (numba type)."""
        return any(sig[0] == pack_type for sig in serial_steps.signatures)

    def start(self, pack_type, compile_it: Callable[[], None]) -> None:
        """Run ``compile_it()`` (one call of :func:`serial_steps` on packs of ``pack_type``)
        on a daemon thread, once per pack type; a failure is logged and the kernels keep
        stepping a stage at a time."""
        with self._lock:
            if pack_type in self._started:
                return
            self._started.add(pack_type)

        def work() -> None:
            try:
                compile_it()
            except Exception:  # noqa: BLE001 - the per-stage path stays
                logging.getLogger(__name__).exception("compiling the fused substeps failed")

        t = threading.Thread(target=work, name="fused-steps-compile", daemon=True)
        with self._lock:
            self._threads.append(t)
        t.start()

    def wait(self, timeout: float) -> bool:
        """Wait up to ``timeout`` seconds in all for the compiles started so far; whether none
        is still running (a caller that times steps wants them all at the same speed)."""
        end = time.perf_counter() + timeout
        with self._lock:
            threads = list(self._threads)
        for t in threads:
            t.join(max(0.0, end - time.perf_counter()))
        return not any(t.is_alive() for t in threads)


#: this process's record of the fused substeps' compiles
FUSED = FusedCompile()
