"""The read-only records a simulation publishes: what a frame produced
(:class:`FrameInfo`, with one :class:`DragInfo` per active drag) and the step the
loop uses (:class:`StepSetting`). Built by :mod:`tissue.simulation`, read by the
viewer, the GUI and the REST API.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class FrameInfo:
    """What one frame produced (read-only; published to the viewer and the API).

    vertices: display vertices (V, 3) float64, always finite.
    positions, rest_positions: physics particles (N, 3) float64.
    residual: max |F| over free particles (force units); kinetic_energy.
    topology: counter bumped when faces / UVs change (resolution, scene).
    params_version: counter bumped when a parameter changes (GUI sync).
    """

    seq: int
    time: float
    frame: int
    vertices: np.ndarray
    positions: np.ndarray
    rest_positions: np.ndarray
    residual: float
    kinetic_energy: float
    physics_active: bool
    frame_ms: float
    topology: int
    params_version: int
    message: str = ""
    drags: dict[str, DragInfo] = field(default_factory=dict)  # drag id -> DragInfo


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


__all__ = ["DragInfo", "FrameInfo", "StepSetting"]
