"""Compiled (numba) backend of the force sum and the integrators.

The NumPy code in :mod:`tissue.physics.forces` / :mod:`tissue.physics.integrators`
is the REFERENCE; this package computes the same quantities with numba kernels
(``@njit(**JIT)``: cached, no fast-math, NumPy's error model) and is tested equal
to it to 1e-12 (relative) for every law, the virtual springs (creep / relaxation),
damping, fixed particles and drags, on both spring layouts (tests/physics/test_fast.py).

One module per pass (chosen by measurement, see ``tissue bench``):

* :mod:`.springs` - the spring forces. Lattice layout (every linear or dynamic family
  whose springs are exactly ``family_pairs(shape, name)``: the usual case): the springs
  of one lattice offset (di, dj) form a block whose row i joins two contiguous particle
  ranges, so no index arrays are read; positions and velocities are copied to SoA rows
  just before a row is first needed, and a block row's loop has no calls, views or
  data-dependent branches, so LLVM vectorizes it (AVX2 ``vsqrtpd`` / ``vdivpd``).
  Generic layout (the exponential law, springs skipped between fixed particles,
  hand-made spring sets): one pass over the flat SpringSet (uint32 pairs). Parallel
  variants (``prange``) scatter into private buffers (no atomics, no colouring).
* :mod:`.particles` - one pass in chunks of 256 particles: total force (gravity, the
  virtual body spring with its creep / relax law, global damping, external forces),
  the integration stage (explicit / symplectic / Verlet), fixed particles, the
  finiteness count, the direction flags and relaxation factors (branch-free); and the
  drags (a short serial pass over the grabbed particles). A whole explicit step is two
  passes over memory.
* :mod:`.banded` - one parallel integration stage (spring and particle passes) as one
  region on row bands.
* :mod:`.implicit` - implicit Euler, matrix-free: per step the 3x3 spring blocks and the
  diagonal particle blocks, then Jacobi-preconditioned CG (the reference's equations,
  tolerance and start vector).
* :mod:`.pack` - the packed model: every array and constant the passes read that does not
  change per step, in one typed structure (a numba structref) every pass takes instead of
  10-40 arguments; the lattice block layout (named columns).
* :mod:`.kernel` - :class:`FastKernel`: one model's pack, its change tracking (the model
  records each edit as a :class:`~tissue.physics.model.ModelChange`; the kernel repacks
  only that part before its next call) and the dispatch; ``step(scheme, ...)`` /
  ``implicit_step(..., cg_rtol=..., cg_maxiter=..., definite=...)`` return a
  :class:`StepResult` (ok / fallback / non-finite with the first bad particle).
* :mod:`tissue.jit` - the only ``import numba`` (optional: without it ``njit`` is a no-op).

The step's kinematics (the rest lattice and its velocity: ``control.kinematics``, else
``model.kinematics``) and its loads are arguments of every call, never packed: the
heartbeat moving the rest lattice costs no repack (only its new rest lengths do).

The seam: integrators import this package, never the other way round. An integrator
owns its settings, asks its kernel for a step and handles the result itself (falls
back to the NumPy reference, raises the one divergence message).

Backends: ``make_integrator(name, model, backend="auto" | "numba" | "numpy")``.
``"auto"`` is numba when it imports; without numba it is the NumPy reference with one
warning (:class:`NumbaMissingWarning`), and ``"numba"`` raises a ParameterError.
Threads: measured per model (:mod:`.threads`): models with at least
:data:`PARALLEL_MIN_SPRINGS` springs time their first steps serial and parallel
(interleaved) and keep the faster, re-checking when the step time drifts;
``TISSUE_THREADS=1 | k | auto`` forces. Precision: ``FastKernel(model, precision="float32")``
runs the spring pass in float32 (parameters, SoA copies, accumulator), see :class:`FastKernel`.
"""

from __future__ import annotations

import os
import time
import warnings

import numpy as np

from tissue.errors import ParameterError
from tissue.jit import NUMBA_AVAILABLE
from tissue.physics.fast.kernel import (
    EXPLICIT_SCHEMES,
    PARALLEL_MIN_SPRINGS,
    PRECISIONS,
    FastKernel,
    StepResult,
)

__all__ = [
    "BACKENDS",
    "EXPLICIT_SCHEMES",
    "FUSED_SCHEMES",
    "NUMBA_AVAILABLE",
    "PARALLEL_MIN_SPRINGS",
    "PRECISIONS",
    "FastKernel",
    "NumbaMissingWarning",
    "StepResult",
    "compute_forces",
    "kernel_for",
    "resolve_backend",
    "select_kernel",
    "warmup",
]

#: backend names accepted by make_integrator(..., backend=...)
BACKENDS = ("auto", "numpy", "numba")

#: integrator names the compiled kernel implements
FUSED_SCHEMES = (*EXPLICIT_SCHEMES, "implicit")


class NumbaMissingWarning(RuntimeWarning):
    """numba is not importable: backend "auto" runs the (slower) NumPy reference."""


def resolve_backend(backend: str = "auto") -> str:
    """``"auto"`` -> ``"numba"`` when numba imports, else ``"numpy"``; validates the name.

    The environment variable ``TISSUE_BACKEND`` (``numpy`` | ``numba``) overrides ``"auto"``
    (e.g. to run a whole application on the reference path). Without numba, ``"auto"``
    warns once per process (:class:`NumbaMissingWarning`, Python's default warning filter
    shows a warning once per call site) and ``"numba"`` raises a ParameterError.
    """
    if backend not in BACKENDS:
        raise ParameterError(f"backend: expected one of {list(BACKENDS)}, got {backend!r}")
    if backend == "auto":
        env = os.environ.get("TISSUE_BACKEND", "").strip().lower()
        if env in ("numpy", "numba"):
            return resolve_backend(env)
        if NUMBA_AVAILABLE:
            return "numba"
        warnings.warn(
            "numba is not importable: the simulation runs on the NumPy reference, 10-30x slower "
            "(pip install numba for the compiled kernels)",
            NumbaMissingWarning,
            stacklevel=1,  # one call site: the default filter shows it once
        )
        return "numpy"
    if backend == "numba" and not NUMBA_AVAILABLE:
        raise ParameterError(
            "backend: 'numba' requested but numba is not importable (pip install numba); "
            "use backend='numpy' or 'auto'"
        )
    return backend


def select_kernel(model, backend: str = "auto", precision: str = "float64") -> tuple[str, FastKernel | None]:
    """Resolve ``backend`` for ``model``; returns ``(backend name, FastKernel | None)``.

    ``precision`` (``"float64"`` | ``"float32"``) is the kernel's (see :class:`FastKernel`);
    the NumPy reference is always float64.

    ``"numpy"`` -> ("numpy", None). ``"numba"`` / ``"auto"`` -> a kernel when the
    model's laws are all built-in, else the NumPy reference (auto) or a
    ParameterError (numba requested explicitly).
    """
    if precision not in PRECISIONS:
        raise ParameterError(f"precision: expected one of {list(PRECISIONS)}, got {precision!r}")
    name = resolve_backend(backend)
    if name == "numpy":
        return "numpy", None
    kern = FastKernel(model, precision=precision)
    if not kern.supported:
        if backend == "numba":
            raise ParameterError(
                "backend 'numba': a spring family uses a custom StiffnessLaw (code -1) that the "
                "compiled kernel does not know; use backend='numpy' or 'auto'"
            )
        return "numpy", None
    return "numba", kern


def kernel_for(model, parallel: bool | None = None) -> FastKernel:
    """A FastKernel for ``model`` (new each call; integrators keep theirs)."""
    return FastKernel(model, parallel)


def compute_forces(model, state, control=None, out: np.ndarray | None = None,
                   parallel: bool | None = None) -> np.ndarray:  # fmt: skip
    """Total force (N, 3) float64 with the compiled kernels; same as forces.compute_forces.

    Builds a throw-away FastKernel (a few microseconds); hot loops should keep
    one (``kernel_for``) or use an integrator made with ``backend="numba"``.
    """
    kern = FastKernel(model, parallel)
    if not kern.supported:
        from tissue.physics.forces import compute_forces as reference

        return reference(model, state, control, out)
    return kern.forces(state, control, out)


def warmup() -> float:
    """Compile (or load from the cache) every kernel on a tiny model; returns the seconds taken.

    Drives a FastKernel directly (every scheme, both spring layouts, the implicit CG, both
    precisions, the parallel variants when numba has more than one thread: the two-region
    passes and, on a lattice of 5 rows per thread, the banded step),
    so this package never imports the integrators.
    """
    from tissue.physics.measures import drag_reading, frame_measures
    from tissue.physics.model import build_model
    from tissue.physics.params import FamilyParams, PhysicsParams, VirtualParams
    from tissue.physics.state import DragForce

    if not NUMBA_AVAILABLE:
        raise ParameterError("warmup: numba is not importable (pip install numba)")
    t0 = time.perf_counter()
    grid = np.stack(np.meshgrid(np.arange(4.0), np.arange(4.0), indexing="ij"), -1)
    lat = np.concatenate([grid, np.zeros((4, 4, 1))], -1)
    fams = {"structural": FamilyParams(k=1.0, c=0.1), "shear": FamilyParams(k=1.0, law="dynamic", h=1.0),
            "bending": FamilyParams(k=1.0, law="exponential", h=0.5)}  # fmt: skip
    vp = VirtualParams(creep=(1.0, 0.5, 0.0), relax=(3.0, 0.2, 0.02), c=1.0)
    model = build_model(lat, PhysicsParams(families=fams, virtual=vp, global_damping=0.1))
    for prec in PRECISIONS:
        kern = FastKernel(model, parallel=False, precision=prec)
        a, b = model.initial_state(), model.initial_state()
        kern.forces(a)
        for scheme in EXPLICIT_SCHEMES:
            kern.step(scheme, a, b, None, 1e-3)
            kern.compile_fused(scheme, a, b)  # a frame's substeps in one call
        kern.implicit_step(a, b, None, 1e-3, cg_rtol=1e-10)
        frame_measures(model, a, kern.forces(a))  # a frame's read-outs and a drag's
        drag_reading(a.x, a.v, DragForce([0, 1], [0.5, 0.5], target=np.zeros(3)))
        par = FastKernel(model, parallel=True, precision=prec)  # what the thread choice may try
        if par.parallel:
            for scheme in EXPLICIT_SCHEMES:
                par.step(scheme, a, b, None, 1e-3)
    # the banded parallel step needs lattice laws only and bands of 2 reach + 1 = 5 rows: a
    # lattice of 5 rows per band of the last parallel kernel (its band count, TISSUE_THREADS
    # included)
    if par.parallel:
        P = 5 * par.threads
        grid = np.stack(np.meshgrid(np.arange(float(P)), np.arange(4.0), indexing="ij"), -1)
        banded = build_model(np.concatenate([grid, np.zeros((P, 4, 1))], -1),
                             PhysicsParams(families={"structural": fams["structural"], "shear": fams["shear"]},
                                           virtual=vp, global_damping=0.1))  # fmt: skip
        for prec in PRECISIONS:
            par = FastKernel(banded, parallel=True, precision=prec)
            a, b = banded.initial_state(), banded.initial_state()
            for scheme in EXPLICIT_SCHEMES:
                par.step(scheme, a, b, None, 1e-3)
    return time.perf_counter() - t0
