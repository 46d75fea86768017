"""Stiffness laws of the springs (SPEC 2.1) and the virtual body spring law (SPEC 2.2).

A stiffness law maps the elongation ``dl = l - l0`` (length units) of a spring
to the scalar force along it (force units, positive = tension):

    linear       f = k dl                                  df/ddl = k
    dynamic      f = (k + h |dl|) dl                       df/ddl = k + 2 h |dl|
    exponential  f = sign(dl) k (exp(b |dl|) - 1) / b      df/ddl = k exp(b |dl|)

``k`` is the small-strain stiffness (force/length) and ``h`` the law's own
parameter (dynamic: force/length^2; exponential: ``b`` in 1/length). The
article's example ``k = h dl`` gives ``f = h dl^2`` and loses the sign in
compression; the dynamic law keeps it (``k0`` = small-strain stiffness). The
exponential law is an odd extension (sign-safe, stiffening in both tension and
compression) and tends to the linear law as ``b -> 0``.

Every law provides the force, its derivative (for the implicit integrator and
Newton) and the stored energy ``U(dl) = int_0^dl f`` (for tests and line
searches). All functions take and return float64 arrays of one shape (S,).
Further laws: subclass :class:`StiffnessLaw` and pass the instance as
``FamilyParams.law``; ``code`` = -1 marks a law a compiled backend does not
know (the NumPy path is then used).

The virtual body spring (zero rest length, to the rest position) has the
magnitude

    phi(l) = h1 l^2 + h2 l + h3 ramp(l / eps),   ramp(s) = 3 s^2 - 2 s^3 (s < 1), 1 (s >= 1)

with ``l`` the distance to the anchor: the article's ``K = h1 l + h2 + h3 / l``
times ``l``, with the constant ``h3`` ramped smoothly (C1) to zero below
``eps`` so the particle can settle exactly at its rest position.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping
from types import MappingProxyType

import numpy as np

from tissue.errors import ParameterError

__all__ = [
    "LAWS",
    "DynamicLaw",
    "ExponentialLaw",
    "LinearLaw",
    "StiffnessLaw",
    "get_law",
    "ramp",
    "virtual_energy",
    "virtual_magnitude",
]


class StiffnessLaw(ABC):
    """Interface of a spring stiffness law ``f(dl; k, h)``.

    Subclasses implement :meth:`force`, :meth:`derivative` and :meth:`energy`,
    each vectorised over springs: ``dl, k, h`` are (S,) float64 arrays (or
    broadcastable scalars), the result is (S,) float64.
    """

    #: short name used in scene files
    name: str = "custom"
    #: integer id for compiled backends (0 linear, 1 dynamic, 2 exponential; -1 unknown)
    code: int = -1

    @abstractmethod
    def force(self, dl: np.ndarray, k: np.ndarray, h: np.ndarray) -> np.ndarray:
        """Scalar spring force f (force units, > 0 in tension), (S,) float64."""

    @abstractmethod
    def derivative(self, dl: np.ndarray, k: np.ndarray, h: np.ndarray) -> np.ndarray:
        """df/ddl (force/length), (S,) float64."""

    @abstractmethod
    def energy(self, dl: np.ndarray, k: np.ndarray, h: np.ndarray) -> np.ndarray:
        """Stored energy U(dl) = int_0^dl f(s) ds (force*length), (S,) float64."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


class LinearLaw(StiffnessLaw):
    """Hooke's law ``f = k dl`` (the article's classical model, eq. 10)."""

    name = "linear"
    code = 0

    def force(self, dl, k, h):
        return k * dl

    def derivative(self, dl, k, h):
        return np.broadcast_to(np.asarray(k, dtype=np.float64), np.shape(dl)).copy()

    def energy(self, dl, k, h):
        return 0.5 * k * dl * dl


class DynamicLaw(StiffnessLaw):
    """Parameter dynamics ``f = (k + h |dl|) dl`` (sign kept), ``h >= 0`` stiffens."""

    name = "dynamic"
    code = 1

    def force(self, dl, k, h):
        return (k + h * np.abs(dl)) * dl

    def derivative(self, dl, k, h):
        return k + 2.0 * h * np.abs(dl)

    def energy(self, dl, k, h):
        a = np.abs(dl)
        return 0.5 * k * a * a + h * a * a * a / 3.0


class ExponentialLaw(StiffnessLaw):
    """Odd exponential law ``f = sign(dl) k (exp(b|dl|) - 1)/b`` with ``b = h`` (1/length).

    ``b = 0`` is the linear law (evaluated by its limit, no division by zero).
    """

    name = "exponential"
    code = 2

    @staticmethod
    def _expm1_over_b(a, b):
        # (exp(b a) - 1) / b, equal to a at b = 0
        b = np.asarray(b, dtype=np.float64)
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            safe_b = np.where(b == 0.0, 1.0, b)
            val = np.expm1(b * a) / safe_b
        return np.where(b == 0.0, a, val)

    def force(self, dl, k, h):
        a = np.abs(dl)
        return np.sign(dl) * k * self._expm1_over_b(a, h)

    def derivative(self, dl, k, h):
        with np.errstate(over="ignore"):
            return k * np.exp(np.asarray(h) * np.abs(dl))

    def energy(self, dl, k, h):
        # U = k (expm1(b a) - b a) / b^2 ; series a^2/2 + b a^3/6 for small b a
        a = np.abs(dl)
        b = np.asarray(h, dtype=np.float64)
        ba = b * a
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            safe_b = np.where(b == 0.0, 1.0, b)
            exact = (np.expm1(ba) - ba) / (safe_b * safe_b)
        series = a * a * (0.5 + ba / 6.0 + ba * ba / 24.0)
        return k * np.where(np.abs(ba) < 1e-4, series, exact)


#: built-in laws by scene-file name (read-only mapping)
LAWS: Mapping[str, StiffnessLaw] = MappingProxyType(
    {law.name: law for law in (LinearLaw(), DynamicLaw(), ExponentialLaw())}
)


def get_law(law: str | StiffnessLaw, field: str = "law") -> StiffnessLaw:
    """Resolve a law name (``"linear"``, ``"dynamic"``, ``"exponential"``) or instance.

    Raises :class:`ParameterError` naming ``field`` for an unknown name.
    """
    if isinstance(law, StiffnessLaw):
        return law
    if isinstance(law, str) and law in LAWS:
        return LAWS[law]
    raise ParameterError(
        f"{field}: unknown stiffness law {law!r}; expected one of {sorted(LAWS)} "
        "or a tissue.physics.laws.StiffnessLaw instance"
    )


# ---------------------------------------------------------------------------
# virtual body spring law
# ---------------------------------------------------------------------------


def ramp(s: np.ndarray) -> np.ndarray:
    """Smooth C1 ramp: ``3 s^2 - 2 s^3`` for 0 <= s < 1, 1 for s >= 1, 0 for s <= 0.

    s: dimensionless, any shape, float64. Returns the same shape.
    """
    s = np.clip(s, 0.0, 1.0)
    return s * s * (3.0 - 2.0 * s)


def virtual_magnitude(
    ln: np.ndarray, h1: np.ndarray, h2: np.ndarray, h3: np.ndarray, eps: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Virtual spring magnitude ``phi(l) = h1 l^2 + h2 l + h3 ramp(l/eps)`` and derivatives.

    l: distances to the anchors (length), (N,) float64, >= 0.
    h1 (force/length^2), h2 (force/length), h3 (force): (N,) or scalars.
    eps: ramp length (> 0).

    Returns ``(phi, dphi/dl, phi/l)``, each (N,) float64; ``phi/l`` is evaluated
    in closed form (``h1 l + h2 + h3 (3 s - 2 s^2)/eps`` below ``eps``), finite at l = 0.
    """
    s = ln / eps
    inside = s < 1.0
    sc = np.minimum(s, 1.0)
    r = sc * sc * (3.0 - 2.0 * sc)
    dr = np.where(inside, 6.0 * sc * (1.0 - sc) / eps, 0.0)
    phi = h1 * ln * ln + h2 * ln + h3 * r
    dphi = 2.0 * h1 * ln + h2 + h3 * dr
    with np.errstate(divide="ignore", invalid="ignore"):
        r_over_l = np.where(inside, sc * (3.0 - 2.0 * sc) / eps, 1.0 / np.where(inside, 1.0, ln))
    phi_over_l = h1 * ln + h2 + h3 * r_over_l
    return phi, dphi, phi_over_l


def virtual_energy(ln: np.ndarray, h1, h2, h3, eps: float) -> np.ndarray:
    """Energy of the virtual spring ``int_0^l phi`` (force*length), (N,) float64.

    ``= h1 l^3/3 + h2 l^2/2 + h3 eps R(l/eps)``, ``R(s) = s^3 - s^4/2`` (s < 1),
    ``1/2 + (s - 1)`` (s >= 1).
    """
    s = ln / eps
    sc = np.minimum(s, 1.0)
    R = np.where(s < 1.0, sc**3 - 0.5 * sc**4, 0.5 + (s - 1.0))
    return h1 * ln**3 / 3.0 + 0.5 * h2 * ln * ln + h3 * eps * R
