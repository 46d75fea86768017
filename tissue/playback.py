"""Playback: playback time -> the data frame -> the physics rest lattice.

The data frame at playback time ``t`` (s) is ``D(t)``, linearly interpolated between the two
recorded frames around ``pos = t * fps`` (the sequence loops, frame ``k = floor(pos)``,
weight ``a = pos - k``): ``D = (1 - a) F_k + a F_{k+1}``. The rest lattice is
``X0 = W_phys @ D`` (the geometry's re-parameterisation operator, precomputed once; the
identity when the physics lattice is the data lattice): a frame is products, never a solve.

Arrays: frames (F, m, n, 3) float64; data lattice (m, n, 3); rest lattice (P, Q, 3) float64.
"""

from __future__ import annotations

import numpy as np

from tissue.geometry.operators import surface_operator

__all__ = ["Playback"]


class Playback:
    """The frame sequence and where playback is in it.

    frames: (F, m, n, 3) float64; fps: the data's frame rate (frames/s); shape: the physics
    lattice (P, Q); method: the geometry's surface method (``"auto"`` | ``"bezier"`` |
    ``"piecewise"``). ``time`` (s, within one period), ``frame`` (the recorded frame at or
    before it) and ``data_frame`` (m, n, 3) follow :meth:`seek`."""

    def __init__(self, frames: np.ndarray, fps: float, shape: tuple[int, int], method: str) -> None:
        self.frames = frames
        _f, m, n, _ = frames.shape
        self.data_shape = (m, n)
        self.shape = (int(shape[0]), int(shape[1]))
        self.fps = float(fps)
        self._op = (None if self.shape == self.data_shape
                    else surface_operator(m, n, self.shape[0], self.shape[1], method))
        self.time = 0.0
        self.frame = 0
        self.data_frame = frames[0]

    @property
    def operator(self):
        """The data -> physics lattice operator (its ``Lu`` (P, m), ``Lv`` (Q, n) float64
        factors: ``X0 = Lu D Lv^T``), or None when the physics lattice is the data lattice."""
        return self._op

    @property
    def period(self) -> float:
        """Length of the sequence (s): it loops after this."""
        return len(self.frames) / self.fps

    def frame_data(self, t: float) -> np.ndarray:
        """Data lattice (m, n, 3) at playback time t (s): linear between recorded frames,
        looping; sets :attr:`frame`."""
        nf = len(self.frames)
        pos = (t * self.fps) % nf
        k = int(np.floor(pos))
        a = pos - k
        self.frame = k
        if nf == 1 or a == 0.0:
            return self.frames[k]
        return (1.0 - a) * self.frames[k] + a * self.frames[(k + 1) % nf]

    def rest_lattice(self, data: np.ndarray) -> np.ndarray:
        """The physics rest lattice (P, Q, 3) of a data lattice (m, n, 3)."""
        if self._op is None:
            return data
        return self._op.apply(data).reshape(self.shape[0], self.shape[1], 3)

    def seek(self, t: float) -> np.ndarray:
        """Go to playback time ``t`` (s); returns the rest lattice (P, Q, 3) there."""
        self.time = t % self.period  # the sequence loops
        self.data_frame = self.frame_data(t)
        return self.rest_lattice(self.data_frame)
