"""Names and limits defined once: the scene schema, the physics, the GUI and the REST API
import them from here (no second copy of a name list anywhere).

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
#: the compiled kernel's precisions (``physics.precision``; tissue.physics.fast.PRECISIONS)
PRECISION_NAMES: tuple[str, ...] = ("float64", "float32")
#: the named sets of fixed particles (``physics.fixed`` also takes a list of indices)
FIXED_NAMES: tuple[str, ...] = ("corners", "border", "none")
#: how ``tissue serve`` shows a scene: one tissue for all, one per tab, or a lecturer's class
SERVE_MODES: tuple[str, ...] = ("shared", "private", "class")

# Limits that keep memory and per-frame work bounded (REST input passes through the schema too).
MAX_DISPLAY_RESOLUTION = 256
MAX_PHYSICS_LATTICE = 256
MAX_SUBSTEPS = 1000
#: constant loads of a scene (each a particle and a force)
MAX_LOADS = 1024
# Data files: checked before reading / decoding, so a file cannot take unbounded
# memory or time. A data lattice is limited like the physics lattice.
MAX_DATA_LATTICE = MAX_PHYSICS_LATTICE
#: points of a whole frame sequence (frames x m x n): 2 M points = 48 MB as float64
MAX_DATA_POINTS = 2_000_000
#: largest |coordinate| of a data point or a measurement's rest lattice (data units): squared
#: spring lengths stay far from float64 overflow (a 1 mm lattice at 1e12 mm still resolves)
MAX_DATA_COORDINATE = 1e12
#: bytes of one data, base-surface or measurement file
MAX_DATA_FILE_BYTES = 64 * 1024 * 1024
#: bytes of one scene TOML file (the longest ``physics.fixed`` list of 65 536 indices: ~0.5 MB)
MAX_SCENE_FILE_BYTES = 1024 * 1024
#: pixels of a height image (decoded to float64: 32 MB at the limit)
MAX_IMAGE_PIXELS = 2048 * 2048

__all__ = [
    "ACCURACY_NAMES",
    "ACCURACY_TOLERANCES",
    "FAMILY_NAMES",
    "FIXED_NAMES",
    "SERVE_MODES",
    "INTEGRATOR_NAMES",
    "LAW_NAMES",
    "MAX_DATA_COORDINATE",
    "MAX_DATA_FILE_BYTES",
    "MAX_DATA_LATTICE",
    "MAX_DATA_POINTS",
    "MAX_DISPLAY_RESOLUTION",
    "MAX_IMAGE_PIXELS",
    "MAX_LOADS",
    "MAX_PHYSICS_LATTICE",
    "MAX_SCENE_FILE_BYTES",
    "MAX_SUBSTEPS",
    "PRECISION_NAMES",
]
