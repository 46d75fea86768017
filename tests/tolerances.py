"""Named tolerances and the one float comparison of the tests.

``assert_close(a, b, name, tol)`` checks ``max |a - b| <= tol`` elementwise
(scalars or arrays of the same shape) and says which quantity failed, by how
much and against which tolerance. Tolerances are named for what limits them:

    ROUNDOFF   float64 rounding of a handful of operations on O(1) numbers
    SYMMETRY   an exactly symmetric problem solved iteratively (Newton to 1e-9 residual)
    SOLVER     a static / dynamic equilibrium solved to a residual of about 1e-6
"""

from __future__ import annotations

import numpy as np

ROUNDOFF = 1e-12
SYMMETRY = 1e-9
SOLVER = 1e-6


def assert_close(a, b, name: str, tol: float) -> None:
    """Assert ``max |a - b| <= tol`` (absolute, elementwise); the message names ``name``."""
    a_arr = np.asarray(a, dtype=np.float64)
    b_arr = np.asarray(b, dtype=np.float64)
    assert a_arr.shape == b_arr.shape or b_arr.ndim == 0, (
        f"{name}: shapes differ, {a_arr.shape} vs {b_arr.shape}")
    assert np.isfinite(a_arr).all() and np.isfinite(b_arr).all(), f"{name}: non-finite values"
    err = float(np.max(np.abs(a_arr - b_arr), initial=0.0))
    assert err <= tol, f"{name}: max |a - b| = {err:.3g} > tol {tol:g} (a = {a!r}, b = {b!r})"
