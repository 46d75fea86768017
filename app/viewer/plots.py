"""The data behind the GUI's live plots (plots you can read).

Pure bookkeeping, no viser: :class:`PlotHistory` is fed one sample per plot
period by the GUI (in the simulation thread) and returns the arrays the uPlot
charts show.

- Residual and kinetic energy against **wall time**, a rolling window of the
  last :data:`WINDOW_S` seconds: x = seconds relative to now (-10 .. 0), so the
  x axis never loops with playback and pausing keeps the window rolling (the
  simulation thread calls the GUI every tick, paused or not).
- Force against **displacement** of the loaded or dragged point: x = |x_i -
  x0_i| (data units, mm) of the tracked particle i against its current rest
  position, y = |force| (force units) on it; samples are split into a loading
  branch (displacement not decreasing) and an unloading branch (decreasing).
  A new drag or a new load starts a new record; after the drag is released or
  the load removed the particle is followed with force 0 for :data:`RELEASE_S`
  s (the return), then the record stays on screen until the next one.

Tick labels: uPlot's default number format shows at most three decimals, so
small values read "0.001, 0, 0"; and a JavaScript tick formatter cannot travel
through viser's JSON. Each series is therefore scaled to engineering units
(:func:`engineering_exponent`: a power of 1000 that brings the largest value
into 1 .. 1000) and the axis label names the factor in a short form, e.g.
``E (1e-6 fu mm)`` (fu: the model's force unit). The y label runs along a chart
~110 px high in the GUI panel's default width: it must stay short (about 20
characters at 11 px), the chart's title says the rest.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

#: seconds of wall time the residual and energy plots show
WINDOW_S = 10.0
#: seconds a released drag / removed load is still followed (the unloading branch)
RELEASE_S = 5.0
#: most samples kept in one force-displacement record
FD_POINTS = 2000


def engineering_exponent(values: np.ndarray, current: int | None = None) -> int:
    """A multiple of 3, e, such that max |values| / 10**e lies in [1, 1000).

    ``current`` (the exponent in use) is kept while the maximum stays within
    [0.5, 2000) of it, so the label does not flap at a boundary. 0 for no data
    or all zeros (an empty chart carries no factor: "fu", not "1e-6 fu")."""
    vmax = float(np.max(np.abs(values), initial=0.0)) if len(values) else 0.0
    if not math.isfinite(vmax) or vmax <= 0.0:
        return 0
    if current is not None and 0.5 <= vmax / 10.0**current < 2000.0:
        return current
    return 3 * math.floor(math.log10(vmax) / 3.0)


#: the axis tops :func:`axis_top` chooses from, per decade
_NICE = (1.0, 2.0, 5.0)
#: a range is kept while the data's maximum fills at least this share of it
_FILL = 0.3


def axis_top(values: np.ndarray, current: float | None = None) -> float:
    """The top of an axis that starts at 0 and shows ``values`` (>= 0, any shape): the
    smallest of 1, 2, 5 x 10**k at or above 1.05 x max (room for the line at the top).

    viser's uPlot never re-ranges an axis on a data update, so the server sends each
    range; ``current`` (the top in use) is kept while the maximum lies in
    [:data:`_FILL` x top, top], so the chart is not rebuilt at every sample."""
    vmax = float(np.max(values, initial=0.0)) if np.size(values) else 0.0
    if not math.isfinite(vmax) or vmax <= 0.0:
        return 1.0 if current is None else current
    if current is not None and _FILL * current <= vmax <= current:
        return current
    want = 1.05 * vmax
    decade = 10.0 ** math.floor(math.log10(want))
    return next(m * decade for m in (*_NICE, 10.0) if m * decade >= want * (1 - 1e-12))


def scaled_label(name: str, unit: str, exponent: int) -> str:
    """Axis label with the engineering factor, e.g. ``|F| (1e-3 fu)``."""
    factor = "" if exponent == 0 else f"1e{exponent} "
    return f"{name} ({factor}{unit})" if (factor or unit) else name


@dataclass
class ForceDisplacement:
    """One record: the tracked particle and its (displacement, force, loading) samples."""

    key: tuple | None = None  # ("load", particle) or ("drag", drag id)
    particle: int = -1
    released_at: float | None = None  # wall time the force went away
    samples: deque = field(default_factory=lambda: deque(maxlen=FD_POINTS))

    def add(self, disp: float, force: float) -> None:
        loading = not self.samples or disp >= self.samples[-1][0]
        self.samples.append((disp, force, loading))

    def branches(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(x, loading, unloading): x the sorted displacements of all samples (K,), each
        branch's force at x (K,) float64. A branch is linear between its own samples and
        held at its end values outside its displacement span (uPlot's aligned mode has one x
        and a typed array cannot carry gaps); with no samples it is 0."""
        if not self.samples:
            return np.zeros(1), np.zeros(1), np.zeros(1)
        s = np.asarray(self.samples, dtype=np.float64)
        x = np.sort(s[:, 0])
        out = []
        for mask in (s[:, 2] > 0.5, s[:, 2] < 0.5):
            d, f = s[mask, 0], s[mask, 1]
            if len(d) == 0:
                out.append(np.zeros_like(x))
                continue
            order = np.argsort(d, kind="stable")
            out.append(np.interp(x, d[order], f[order]))
        return x, out[0], out[1]


class PlotHistory:
    """Rolling wall-time series and the current force-displacement record."""

    def __init__(self, window_s: float = WINDOW_S) -> None:
        self.window_s = window_s
        self._t: deque = deque()
        self._residual: deque = deque()
        self._ke: deque = deque()
        self.fd = ForceDisplacement()

    def add(self, now: float, residual: float, kinetic_energy: float) -> None:
        """One sample at wall time ``now`` (s, e.g. time.monotonic()); older than the window
        are dropped."""
        self._t.append(now)
        self._residual.append(residual)
        self._ke.append(kinetic_energy)
        while self._t and self._t[0] < now - self.window_s:
            self._t.popleft()
            self._residual.popleft()
            self._ke.popleft()

    def series(self, now: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(x seconds relative to ``now`` (K,) in [-window, 0], residual (K,), energy (K,))."""
        t = np.asarray(self._t, dtype=np.float64) - now
        return t, np.asarray(self._residual, np.float64), np.asarray(self._ke, np.float64)

    def track(self, now: float, key: tuple | None, particle: int, force: float,
              positions: np.ndarray, rest: np.ndarray) -> None:
        """Feed the force-displacement record.

        ``key`` identifies what applies the force now (None: nothing), ``particle`` the
        particle it acts on (for a drag: the one nearest the grab point, chosen by the
        caller at the drag's start), ``force`` its magnitude; positions / rest (N, 3)."""
        fd = self.fd
        if key is not None and key != fd.key:
            self.fd = fd = ForceDisplacement(key=key, particle=particle)
        if fd.key is None or fd.particle < 0:
            return
        if fd.particle >= len(positions):  # the scene changed under a released record
            self.fd = ForceDisplacement()
            return
        if key is None:
            if fd.released_at is None:
                fd.released_at = now
            if now - fd.released_at > RELEASE_S:
                return  # the record stays on screen as it was
            force = 0.0
        else:
            fd.released_at = None
        i = fd.particle
        fd.add(float(np.linalg.norm(positions[i] - rest[i])), float(force))
