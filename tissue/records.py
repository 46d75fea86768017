"""The read-only records a simulation publishes: what a frame produced
(:class:`FrameInfo`, with one :class:`DragInfo` per active drag) and the step the
loop uses (:class:`StepSetting`). Built by :mod:`tissue.simulation`, read by the
viewer, the GUI and the REST API.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from tissue.errors import TissueError


@dataclass(frozen=True)
class FrameInfo:
    """What one frame produced (read-only; published to the viewer and the API).

    vertices: display vertices (V, 3) float64, always finite (TissueError otherwise);
    evaluated from the lattice of ``positions`` by ``surface`` (the display surface as it
    stood at the frame, :meth:`tissue.geometry.surface.DisplaySurface.snapshot`) when first
    read, then kept: a frame no one reads the vertices of (a browser evaluates its own
    surface from the lattice) costs no server-side surface evaluation.
    positions, rest_positions: physics particles (N, 3) float64.
    lattice: ``positions`` viewed as the (m, n, 3) lattice.
    residual: max |F| over free particles (force units); kinetic_energy.
    topology: counter bumped when faces / UVs change (resolution, scene).
    params_version: counter bumped when a parameter changes (GUI sync).
    """

    seq: int
    time: float
    frame: int
    positions: np.ndarray
    rest_positions: np.ndarray
    residual: float
    kinetic_energy: float
    physics_active: bool
    frame_ms: float
    topology: int
    params_version: int
    surface: Any = field(repr=False, compare=False)
    message: str = ""
    drags: dict[str, DragInfo] = field(default_factory=dict)  # drag id -> DragInfo
    _vertices: np.ndarray | None = field(default=None, repr=False, compare=False)

    @property
    def lattice(self) -> np.ndarray:
        return self.positions.reshape(self.surface.m, self.surface.n, 3)

    @property
    def vertices(self) -> np.ndarray:
        v = self._vertices
        if v is None:
            v = display_vertices(self.surface, self.lattice)
            object.__setattr__(self, "_vertices", v)  # a cache: the record stays read-only
        return v

    def vertex(self, k: int) -> np.ndarray:
        """Display vertex ``k`` of :attr:`vertices`, (3,) float64, evaluated alone when they
        were not (:meth:`tissue.geometry.surface.DisplaySurface.vertex`, ~0.1 of the ~0.27 ms
        of all 64 x 64); TissueError when it is not finite."""
        v = self._vertices
        if v is not None:
            return v[k].copy()
        p = self.surface.vertex(self.lattice, k)
        if not np.isfinite(p).all():
            raise TissueError("non-finite display vertex")
        return p


def display_vertices(surface, lattice: np.ndarray) -> np.ndarray:
    """``surface.evaluate(lattice)`` (a DisplaySurface; lattice (m, n, 3) float64), the
    display vertices (R*R, 3) float64; TissueError when one is not finite (cannot happen
    with a good state: never let it out)."""
    v = surface.evaluate(lattice)
    if not np.isfinite(v).all():
        raise TissueError("non-finite display vertices")
    return v


@dataclass(frozen=True)
class DragInfo:
    """One active drag as a frame shows it.

    anchor: (3,) float64, the grabbed material point now, ``sum_q w_q (x_q - o_q)`` (the
    grab-time hit point moved with the grabbed particles; data units);
    target: (3,) float64, where the pointer pulls it (data units);
    force: (3,) float64, the total drag force on the grabbed particles (force units),
    ``sum_q f_q`` with ``f_q`` of :func:`tissue.physics.forces.drag_forces` (spring towards
    the target, damping, capped at max_force), as the physics applies it;
    rest: (3,) float64, where the grabbed point would be without the drag (the hit point
    carried with the beating rest lattice): ``anchor - rest`` is the drag's displacement;
    setting: the :class:`tissue.physics.drag.DragSetting` in use (stiffness, force limit,
    radius; derived from the model or the scene's numbers)."""

    anchor: np.ndarray
    target: np.ndarray
    force: np.ndarray
    rest: np.ndarray | None = None
    setting: object = None


@dataclass(frozen=True)
class StepSetting:
    """The step the simulation loop uses, owned by the simulation.

    The user's ``physics.integrator / dt / substeps`` stay as the user set them;
    this is what runs: ``source`` is ``"manual"`` (the user's values),
    ``"provisional"`` (a safe setting while the automatic choice measures) or
    ``"chosen"`` (the automatic choice's answer); ``reason`` says why. dt in
    seconds, substeps per display frame; precision the compiled kernel's
    (``"float64"`` | ``"float32"``)."""

    integrator: str
    dt: float
    substeps: int
    source: str
    reason: str = ""
    precision: str = "float64"

    def to_dict(self) -> dict:
        return {"integrator": self.integrator, "dt": self.dt, "substeps": self.substeps,
                "source": self.source, "reason": self.reason, "precision": self.precision}


__all__ = ["DragInfo", "FrameInfo", "StepSetting", "display_vertices"]
