"""numba, optional: the one place that imports it (``NUMBA_AVAILABLE``, ``njit``, ``prange``,
``structref`` and ``types`` for the packed model of :mod:`tissue.physics.fast.pack`), at the
base of the library so that geometry's display kernel (:mod:`tissue.geometry.display_kernel`)
and physics' kernels share it.

Without numba (``import numba`` fails) ``njit`` returns the plain Python function and
``prange`` is ``range``, so the kernel modules still import; nothing runs them then
(:func:`tissue.physics.fast.resolve_backend` turns ``"auto"`` into ``"numpy"`` with one
warning and refuses an explicit ``"numba"``; the display surface takes its NumPy path).

Every kernel is compiled with :data:`JIT` (``cache=True``: the machine code is stored
in ``__pycache__`` next to each module and reloaded by later processes). numba checks a
cached kernel against the timestamp of ITS OWN file only: after editing a scalar helper
another module inlines (``springs._unit`` / ``_law``, ``particles._direction_update`` /
``drag_term``), touch or clear the caller's cache (``find tissue -name '*.nbi' -delete``).
"""

from __future__ import annotations

import types as _pytypes

try:
    import numba
    from numba import njit, prange, typeof
    from numba.core import types
    from numba.experimental import structref

    NUMBA_AVAILABLE = True
except ImportError:  # exercised by tests/physics/test_fast_package.py (numba blocked)
    numba = types = structref = typeof = None
    NUMBA_AVAILABLE = False

    def njit(*args, **kwargs):  # type: ignore[no-redef]
        """Stand-in for numba.njit: the function itself (never called without numba)."""
        if args and callable(args[0]):
            return args[0]
        return lambda f: f

    prange = range

__all__ = ["JIT", "JIT_HELD", "NUMBA_AVAILABLE", "clone_function", "njit", "num_threads", "prange",
           "start_thread_pool", "structref", "typeof", "types"]

#: numba options of every kernel: cached, no fast-math (IEEE results, comparable to the
#: reference), NumPy's error model (x / 0 gives inf / NaN like the reference instead of a
#: ZeroDivisionError check: no branch per division, so loops can vectorize), and no GIL
#: (the kernels touch arrays only: other sessions' threads run Python meanwhile)
JIT = {"cache": True, "fastmath": False, "error_model": "numpy", "nogil": True}

#: :data:`JIT` holding the GIL, for kernels of a few microseconds called once a frame (a
#: frame's read-outs, the rest lengths of a small lattice): a thread that lets the GIL go
#: while other threads want it waits for it to come back, up to the interpreter's switch
#: interval (5 ms), far more than such a call gives the others (``python -m
#: tissue_tools.bench.gil``)
JIT_HELD = {**JIT, "nogil": False}


def clone_function(fn, name: str):
    """A copy of a plain function under another name, to compile it twice with different
    options (two dispatchers, two cache entries)."""
    g = _pytypes.FunctionType(fn.__code__, fn.__globals__, name, fn.__defaults__, fn.__closure__)
    g.__qualname__ = name
    g.__doc__ = fn.__doc__
    return g


def num_threads() -> int:
    """numba's thread count (1 without numba)."""
    return numba.get_num_threads() if NUMBA_AVAILABLE else 1


@njit(cache=True, parallel=True)
def _touch_pool(a):
    for i in prange(len(a)):
        a[i] += 1.0


def start_thread_pool() -> None:
    """Launch numba's worker threads now (the first parallel region pays that once per
    process), so a kernel's timed serial / parallel trials measure steps, not the launch."""
    if NUMBA_AVAILABLE and num_threads() > 1:
        import numpy as np

        _touch_pool(np.zeros(2 * num_threads()))
