"""Names and limits defined once: the scene schema, the physics, the GUI and the REST API
import them from here (issue 10: no second copy of a name list anywhere).

The registries that implement the names (``tissue.physics.laws.LAWS``,
``tissue.physics.integrators.INTEGRATORS``) are checked against these tuples by
``tests/test_scene.py``.
"""

from __future__ import annotations

from types import MappingProxyType

#: spring families, in build order (SPEC 2)
FAMILY_NAMES: tuple[str, ...] = ("structural", "shear", "bending", "reinforcing")
#: stiffness laws of a spring family (SPEC 2.1)
LAW_NAMES: tuple[str, ...] = ("linear", "dynamic", "exponential")
#: time integrators (SPEC 2.3)
INTEGRATOR_NAMES: tuple[str, ...] = ("explicit", "symplectic", "verlet", "implicit")
#: named accuracies -> relative position-error tolerance of the automatic step choice
ACCURACY_TOLERANCES = MappingProxyType({"fast": 1e-2, "balanced": 1e-3, "accurate": 1e-4})
#: the ``physics.accuracy`` choices: the named tolerances, or "manual" (dt / substeps as given)
ACCURACY_NAMES: tuple[str, ...] = (*ACCURACY_TOLERANCES, "manual")
#: the named sets of fixed particles (``physics.fixed`` also takes a list of indices)
FIXED_NAMES: tuple[str, ...] = ("corners", "border", "none")

# Limits that keep memory and per-frame work bounded (REST input passes through the schema too).
MAX_DISPLAY_RESOLUTION = 256
MAX_PHYSICS_LATTICE = 256
MAX_SUBSTEPS = 1000

__all__ = [
    "ACCURACY_NAMES",
    "ACCURACY_TOLERANCES",
    "FAMILY_NAMES",
    "FIXED_NAMES",
    "INTEGRATOR_NAMES",
    "LAW_NAMES",
    "MAX_DISPLAY_RESOLUTION",
    "MAX_PHYSICS_LATTICE",
    "MAX_SUBSTEPS",
]
