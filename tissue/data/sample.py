"""Built-in SYNTHETIC sample sequence, generated from the article's first frame (SPEC sample data).

The article's 800 measured frames are not public. Only its first frame (its
Table 2, points 1..9 row by row: ``FIRST_FRAME[i, j]`` = point ``3 i + j + 1``,
millimetres) is real; every other frame here is generated:

    X_k(u, v) = X_0(u, v) + d_k(u, v) - d_0(u, v)          (frame 0 == FIRST_FRAME exactly)
    d_k = c_k(u, v) (A_c g(u, v) + kappa (X_0 - X_c)) + r_k A_r

* cardiac ``c_k = sum_h a_h sin(h (theta_k - lag(u, v)) + psi_h)``, 1.2 Hz with
  harmonics h = 1, 2, 3 (a = 1, 0.35, 0.15), a contraction wave crossing the
  patch (``lag = 0.25 (u + 0.5 v)`` rad), mostly along z (``A_c`` =
  (0.3, 0.5, -1.1) mm, spatial gain ``g = 1 + 0.2 (2u-1) - 0.15 (2v-1)``)
  plus a 3 % in-plane contraction about the patch centre ``X_c``
  (``kappa = 0.03``);
* respiratory ``r_k = sin(phi_k) + 0.1 sin(2 phi_k + 0.5)``, 0.25 Hz, a rigid
  shift ``A_r`` = (0.2, 1.2, 0.6) mm.

At ``SAMPLE_FPS`` = 40 frames/s the 800 frames span 20 s = 24 heart beats and
5 breaths exactly. The phases are computed from integers
(``theta_k = 2 pi ((24 h k) mod 800) / 800``), so frame ``k + 800`` is
bit-identical to frame ``k``: the sequence is exactly periodic with period
800 frames and fully deterministic (no random numbers). The motion is a few
millimetres: peak-to-peak 1.3 / 4.2 / 4.7 mm in x / y / z, at most 2.7 mm from
frame 0 (3 x 3 lattice).

Finer lattices (:func:`sample_sequence` with m, n > 3) sample the
interpolating (biquadratic) surface through the first frame at uniform
parameters and move with the same field ``d_k(u, v)``; lattice points at
``u, v in {0, 1/2, 1}`` coincide with the 3 x 3 sequence (to rounding).

Label it :data:`SAMPLE_LABEL` wherever it is shown.
"""

from __future__ import annotations

import numpy as np

from tissue.errors import ParameterError

__all__ = [
    "FIRST_FRAME",
    "SAMPLE_FPS",
    "SAMPLE_FRAMES",
    "SAMPLE_PERIOD_FRAMES",
    "SAMPLE_LABEL",
    "CARDIAC_HZ",
    "RESPIRATORY_HZ",
    "sample_sequence",
    "sample_times",
]

#: The article's first frame (Table 2), (3, 3, 3) float64, mm. [i, j] = point 3 i + j + 1.
FIRST_FRAME = np.array(
    [
        [[2.449, -5.161, 43.124], [5.597, -5.083, 42.853], [8.698, -5.136, 42.088]],
        [[2.508, -2.281, 41.294], [5.550, -2.241, 41.133], [8.599, -2.287, 41.717]],
        [[2.612, 0.480, 40.384], [5.550, 0.444, 39.870], [8.581, 0.434, 40.607]],
    ],
    dtype=np.float64,
)
FIRST_FRAME.setflags(write=False)

SAMPLE_FPS = 40
SAMPLE_FRAMES = 800
SAMPLE_PERIOD_FRAMES = 800
CARDIAC_HZ = 1.2
RESPIRATORY_HZ = 0.25
SAMPLE_LABEL = (
    "SYNTHETIC sample: generated from the article's first frame (Table 2) with "
    "simulated cardiac (1.2 Hz) and respiratory (0.25 Hz) motion; not measured data"
)

_CARDIAC_CYCLES = 24  # CARDIAC_HZ * SAMPLE_PERIOD_FRAMES / SAMPLE_FPS
_RESP_CYCLES = 5  # RESPIRATORY_HZ * SAMPLE_PERIOD_FRAMES / SAMPLE_FPS
_HARMONICS = ((1, 1.0, 0.0), (2, 0.35, 0.6), (3, 0.15, 1.3))  # (h, a_h, psi_h)
_A_CARDIAC = np.array([0.3, 0.5, -1.1])
_A_RESP = np.array([0.2, 1.2, 0.6])
_KAPPA = 0.03


def sample_times(n_frames: int = SAMPLE_FRAMES) -> np.ndarray:
    """Frame times ``k / SAMPLE_FPS`` in seconds: (n_frames,) float64."""
    return np.arange(_check_frames(n_frames)) / SAMPLE_FPS


def _check_frames(n_frames) -> int:
    if isinstance(n_frames, bool) or not isinstance(n_frames, int | np.integer) or n_frames < 1:
        raise ParameterError(f"n_frames: got {n_frames!r}, expected an integer >= 1")
    return int(n_frames)


def _phase(cycles: int, k: np.ndarray) -> np.ndarray:
    """2 pi ((cycles k) mod P) / P from exact integers: (K,) float64."""
    return 2.0 * np.pi * ((cycles * k) % SAMPLE_PERIOD_FRAMES) / SAMPLE_PERIOD_FRAMES


def _rest_lattice(m: int, n: int) -> np.ndarray:
    if (m, n) == (3, 3):
        return np.array(FIRST_FRAME)
    from tissue.geometry.operators import surface_operator

    op = surface_operator(3, 3, m, n, method="bezier")
    return op.apply(FIRST_FRAME).reshape(m, n, 3)


def _displacement(k: np.ndarray, rest: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """d_k(u, v): (K, m, n, 3) float64 (see the module docstring)."""
    lag = 0.25 * (u[:, None] + 0.5 * v[None, :])  # (m, n)
    cardiac = np.zeros((k.shape[0],) + lag.shape)
    for h, a, psi in _HARMONICS:
        theta = _phase(h * _CARDIAC_CYCLES, k)
        cardiac += a * np.sin(theta[:, None, None] - h * lag[None] + psi)
    phi = _phase(_RESP_CYCLES, k)
    resp = np.sin(phi) + 0.1 * np.sin(2.0 * phi + 0.5)
    gain = 1.0 + 0.2 * (2.0 * u[:, None] - 1.0) - 0.15 * (2.0 * v[None, :] - 1.0)
    pattern = gain[..., None] * _A_CARDIAC + _KAPPA * (rest - FIRST_FRAME[1, 1])  # (m, n, 3)
    return cardiac[..., None] * pattern[None] + resp[:, None, None, None] * _A_RESP


def sample_sequence(n_frames: int = SAMPLE_FRAMES, m: int = 3, n: int = 3) -> np.ndarray:
    """The synthetic sample: (n_frames, m, n, 3) float64, mm, at SAMPLE_FPS frames/s.

    n_frames >= 1 (any length; the motion repeats every 800 frames exactly);
    m, n >= 2 lattice size (3 x 3 = the article's lattice; frame 0 is then
    exactly FIRST_FRAME). Deterministic. See :data:`SAMPLE_LABEL`.
    """
    n_frames = _check_frames(n_frames)
    for name, val in (("m", m), ("n", n)):
        if isinstance(val, bool) or not isinstance(val, int | np.integer) or val < 2:
            raise ParameterError(f"sample lattice {name}: got {val!r}, expected an integer >= 2")
    m, n = int(m), int(n)
    rest = _rest_lattice(m, n)
    u = np.linspace(0.0, 1.0, m)
    v = np.linspace(0.0, 1.0, n)
    k = np.arange(n_frames, dtype=np.int64)
    d = _displacement(k, rest, u, v)
    d0 = _displacement(np.zeros(1, dtype=np.int64), rest, u, v)
    return rest[None] + (d - d0)
