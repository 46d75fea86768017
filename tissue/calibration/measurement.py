"""Measurement files for calibration: tracked points at rest and under known loads.

A measurement is one JSON object (schema: ``docs/measurement.schema.json``,
regenerate with ``python -m tissue.calibration.measurement``):

    rest     optional (m, n, 3) rest lattice, row-major; absent = the scene's rest lattice
    sigma    optional default standard deviation of every measured coordinate (length, mm)
    cases    load cases: ``loads`` [{particle, force}] and ``positions``: one entry per
             particle (row-major), ``[x, y, z]`` or ``null`` (not measured), the measured
             static equilibrium under those loads; optional ``sigma``
    series   time series: the model starts at equilibrium under ``initial_loads`` (none =
             at rest), ``loads`` act from t = 0 on (creep: a load; relaxation: none), or a
             protocol of ``phases`` [{loads, duration}] one after the other (load, then
             release: the loads change at the first integrator step at or after a phase's
             start); ``positions[k]`` are measured at ``times[k]`` (s from t = 0); optional ``sigma``

Units: lengths in the data's units (mm for the sample), forces in model units,
times in seconds. Every number must be finite. Validation errors name the file,
the field path (``cases[0].positions[4]``, as the scene schema writes it) and the value (CLI exit 2, REST 422).

Against the scene (:func:`check_measurement`, before any solve), with ``D`` the
diagonal of the rest lattice's bounding box and ``c`` its centre (length units;
a ``rest`` given here has coordinates within ``MAX_DATA_COORDINATE``, 1e12, like
every data file, and D must be finite and non-zero):

    positions   |p - c| <= POSITION_BOUND * D                (1000 D)
    sigma       SIGMA_RANGE[0] * D <= sigma <= SIGMA_RANGE[1] * D   (1e-9 D .. 1000 D)
    forces      |f| <= FORCE_BOUND * k * D                   (1e6 k D)

where ``k`` (force/length) is the stiffest enabled spring family's small-strain
stiffness (1 when every family is off or has k = 0): ``k D`` is the force that
stretches that family by the whole lattice. Beyond these, weights ``1 / sigma``
and squared residuals overflow float64 (cost, RMS and max come out ``inf``/null).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from tissue.data.loaders import read_json
from tissue.errors import DataError
from tissue.names import FAMILY_NAMES, MAX_DATA_COORDINATE
from tissue.scene import Scene, format_validation_error
from tissue.studies.scenes import scene_rest_lattice

__all__ = ["FORCE_BOUND", "POSITION_BOUND", "SIGMA_RANGE", "LoadCase", "Measurement", "Phase",
           "TimeSeries", "check_measurement", "load_measurement", "measured_points",
           "measurement_from_dict", "measurement_schema"]

Finite = Annotated[float, Field(allow_inf_nan=False)]
Positive = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]
Vec3 = tuple[Finite, Finite, Finite]
Points = list[Vec3 | None]

#: size limits that bound the work of one calibration (REST input passes through here)
MAX_PARTICLES = 256 * 256
MAX_TIMES = 10_000
MAX_PHASES = 100
#: value bounds against the scene, in diagonals D of the rest lattice (module docstring)
POSITION_BOUND = 1e3
SIGMA_RANGE = (1e-9, 1e3)
#: ... and in k D, the force that stretches the stiffest spring family by the whole lattice
FORCE_BOUND = 1e6


#: length units a measurement file may use, and their size in mm (the scene's data units)
LENGTH_UNITS = {"mm": 1.0, "cm": 10.0, "m": 1000.0, "um": 1e-3, "µm": 1e-3}


def _scaled(points: list, f: float) -> list:
    return [None if p is None else tuple(f * c for c in p) for p in points]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Load(_Strict):
    """A constant external force (force units) on one particle (row-major index)."""

    particle: Annotated[int, Field(ge=0, lt=MAX_PARTICLES)]
    force: Vec3


class LoadCase(_Strict):
    """Measured static equilibrium under constant loads."""

    name: str = ""
    loads: list[Load] = Field(default_factory=list)
    positions: Points = Field(description="one [x, y, z] or null per particle, row-major (length)")
    sigma: Positive | None = Field(None, description="standard deviation of each coordinate")

    @model_validator(mode="after")
    def _some_measured(self) -> LoadCase:
        if all(p is None for p in self.positions):
            raise ValueError("positions: every entry is null; measure at least one point")
        return self


class Phase(_Strict):
    """One phase of a protocol: constant loads for ``duration`` seconds."""

    name: str = ""
    loads: list[Load] = Field(default_factory=list, description="loads during this phase")
    duration: Positive = Field(description="length of the phase (s)")


class TimeSeries(_Strict):
    """Measured positions over time after a change of loads: one change (``loads`` from
    t = 0: creep, or a release with none) or a protocol (``phases``: load, then release, ...)."""

    name: str = ""
    initial_loads: list[Load] = Field(default_factory=list,
                                      description="loads at equilibrium before t = 0")
    loads: list[Load] = Field(default_factory=list, description="loads from t = 0 on")
    phases: list[Phase] = Field(default_factory=list, max_length=MAX_PHASES, description=(
        "a protocol instead of `loads`: each phase's loads act for its duration, from t = 0"))
    times: list[Annotated[float, Field(ge=0.0, allow_inf_nan=False)]] = Field(
        min_length=1, max_length=MAX_TIMES, description="strictly increasing (s)")
    positions: list[Points] = Field(description="positions[k]: the particles at times[k]")
    sigma: Positive | None = None

    @model_validator(mode="after")
    def _consistent(self) -> TimeSeries:
        if any(b <= a for a, b in zip(self.times, self.times[1:], strict=False)):
            raise ValueError("times: expected strictly increasing times")
        if len(self.positions) != len(self.times):
            raise ValueError(f"positions: {len(self.positions)} rows for {len(self.times)} times")
        if self.phases and self.loads:
            raise ValueError("loads: give either loads (one change at t = 0) or phases (a "
                             "protocol), not both")
        end = sum(ph.duration for ph in self.phases)
        if self.phases and self.times[-1] > end * (1 + 1e-12):
            raise ValueError(f"times: the last time {self.times[-1]:g} s is after the "
                             f"protocol's end at {end:g} s")
        if all(p is None for row in self.positions for p in row):
            raise ValueError("positions: every entry is null; measure at least one point")
        return self

    def schedule(self) -> list[tuple[float, list[Load]]]:
        """(start time s, loads) of each phase in order: the protocol, or ``loads`` from 0."""
        if not self.phases:
            return [(0.0, self.loads)]
        starts = np.concatenate([[0.0], np.cumsum([ph.duration for ph in self.phases])[:-1]])
        return [(float(t), ph.loads) for t, ph in zip(starts, self.phases, strict=True)]

    def all_loads(self) -> list[tuple[str, Load]]:
        """(field path, load) of every load this series names."""
        out = [(f"initial_loads[{j}]", ld) for j, ld in enumerate(self.initial_loads)]
        out += [(f"loads[{j}]", ld) for j, ld in enumerate(self.loads)]
        out += [(f"phases[{k}].loads[{j}]", ld) for k, ph in enumerate(self.phases)
                for j, ld in enumerate(ph.loads)]
        return out


class Measurement(_Strict):
    """A whole measurement file."""

    name: str = ""
    description: str = ""
    units: str = Field("mm", description="length unit of every position and sigma: mm, cm, m or "
                                         "um, converted to mm (the scene's data units) on load")
    rest: list[list[Vec3]] | None = Field(
        None, description="(m, n, 3) rest lattice, row-major; absent = the scene's")
    sigma: Positive | None = Field(None, description="default standard deviation (length)")
    cases: list[LoadCase] = Field(default_factory=list)
    series: list[TimeSeries] = Field(default_factory=list)

    @model_validator(mode="after")
    def _in_mm(self) -> Measurement:
        """Every length converted to mm (positions, rest, sigma): the model's data units."""
        f = LENGTH_UNITS.get(self.units)
        if f is None:
            raise ValueError(f"units: {self.units!r} is not a length unit this reads; expected "
                             f"one of {', '.join(LENGTH_UNITS)} (converted to mm)")
        if f != 1.0:
            for c in self.cases:
                c.positions = _scaled(c.positions, f)
                c.sigma = None if c.sigma is None else c.sigma * f
            for t in self.series:
                t.positions = [_scaled(row, f) for row in t.positions]
                t.sigma = None if t.sigma is None else t.sigma * f
            if self.rest is not None:
                self.rest = [_scaled(row, f) for row in self.rest]
            self.sigma = None if self.sigma is None else self.sigma * f
            self.units = "mm"
        return self

    @model_validator(mode="after")
    def _consistent(self) -> Measurement:
        if not self.cases and not self.series:
            raise ValueError("cases / series: a measurement needs at least one load case or "
                             "time series")
        if self.rest is not None:
            m, n = len(self.rest), len(self.rest[0]) if self.rest else 0
            if m < 2 or n < 2 or any(len(row) != n for row in self.rest):
                raise ValueError(f"rest: expected an m x n lattice (m, n >= 2) of [x, y, z], got "
                                 f"rows of lengths {[len(r) for r in self.rest][:8]}")
            self.check_particles(m * n)
        return self

    def check_particles(self, n: int) -> None:
        """Raise ValueError naming the field when a case does not fit N = ``n`` particles."""
        rows = [(f"cases[{i}].positions", c.positions) for i, c in enumerate(self.cases)]
        rows += [(f"series[{i}].positions[{k}]", row) for i, s in enumerate(self.series)
                 for k, row in enumerate(s.positions)]
        loads = [(f"cases[{i}].loads[{j}]", ld) for i, c in enumerate(self.cases)
                 for j, ld in enumerate(c.loads)]
        loads += [(f"series[{i}].{where}", ld) for i, s in enumerate(self.series)
                  for where, ld in s.all_loads()]
        for where, row in rows:
            if len(row) != n:
                raise ValueError(f"{where}: {len(row)} entries, expected one per particle ({n})")
        for where, load in loads:
            if load.particle >= n:
                raise ValueError(f"{where}.particle = {load.particle}: out of range 0..{n - 1}")


def measurement_from_dict(data: Any, source: str = "<measurement>") -> Measurement:
    """Validate a parsed JSON object; DataError naming ``source``, the field and the value."""
    if not isinstance(data, dict):
        raise DataError(f"{source}: a measurement must be a JSON object, got "
                        f"{type(data).__name__}")
    try:
        return Measurement.model_validate(data)
    except ValidationError as err:
        raise DataError(format_validation_error(err, source)) from None


def load_measurement(path: str | Path) -> Measurement:
    """Read and validate a measurement JSON file."""
    p = Path(path)
    data = read_json(p, "measurement file")  # size-limited like every data file
    return measurement_from_dict(data, source=str(p))


def _vec(v) -> str:
    return "[" + ", ".join(f"{c:.6g}" for c in v) + "]"


def _lengths(v: np.ndarray) -> np.ndarray:
    """Euclidean lengths of the rows of ``v`` (K, 3) without overflow (1e300 stays 1e300)."""
    scale = np.max(np.abs(v), axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        unit = np.where(scale > 0, v / scale, 0.0)
    return scale[:, 0] * np.linalg.norm(unit, axis=1)


def check_measurement(measurement: Measurement, scene: Scene, rest: np.ndarray | None = None,
                      source: str = "measurement") -> None:
    """Refuse values a calibration of ``scene`` cannot use (bounds: the module docstring).

    rest: the model's rest lattice (P, Q, 3) or (N, 3) float64, length units; default the
    measurement's own ``rest``, else the scene's (:func:`scene_rest_lattice`). DataError
    naming ``source``, the field, the value and the bound."""
    if rest is None:
        rest = (np.asarray(measurement.rest, dtype=np.float64) if measurement.rest is not None
                else scene_rest_lattice(scene))
    pts = np.asarray(rest, dtype=np.float64).reshape(-1, 3)
    units = measurement.units
    try:
        measurement.check_particles(len(pts))
    except ValueError as err:
        raise DataError(f"{source}: {err} (the model has {len(pts)} particles)") from None
    far = np.nonzero(np.abs(pts).max(axis=1) > MAX_DATA_COORDINATE)[0]
    if far.size:  # a scene's own data is checked so when loaded
        m = np.asarray(rest).shape[1] if np.ndim(rest) == 3 else 1
        i, j = divmod(int(far[0]), m)
        raise DataError(f"{source}: rest[{i}][{j}] = {_vec(pts[far[0]])}: expected coordinates "
                        f"within +-{MAX_DATA_COORDINATE:g} {units}")
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    with np.errstate(over="ignore", invalid="ignore"):
        diag = float(_lengths((hi - lo)[None])[0])
        centre = lo / 2 + hi / 2
    what = "rest" if measurement.rest is not None else "the scene's rest lattice"
    if not (math.isfinite(diag) and diag > 0):
        raise DataError(f"{source}: {what}: the lattice's diagonal is {diag:.6g} {units}: "
                        "expected a finite, non-zero size")
    of_d = f"the rest lattice's diagonal D = {diag:.6g} {units}"
    reach = POSITION_BOUND * diag
    rows = [(f"cases[{i}].positions", c.positions) for i, c in enumerate(measurement.cases)]
    rows += [(f"series[{i}].positions[{k}]", row) for i, s in enumerate(measurement.series)
             for k, row in enumerate(s.positions)]
    for where, row in rows:
        xyz = np.array([(math.nan,) * 3 if q is None else q for q in row], dtype=np.float64)
        with np.errstate(over="ignore", invalid="ignore"):
            dist = _lengths(xyz - centre)
        far = np.nonzero(dist > reach)[0]  # NaN (not measured) compares False
        if far.size:
            j = int(far[0])
            raise DataError(f"{source}: {where}[{j}] = {_vec(row[j])} is {dist[j]:.6g} {units} "
                            f"from the rest lattice's centre: expected at most {reach:.6g} "
                            f"{units} ({POSITION_BOUND:g} x {of_d})")
    lo_s, hi_s = SIGMA_RANGE[0] * diag, SIGMA_RANGE[1] * diag
    sigmas = [("sigma", measurement.sigma)]
    sigmas += [(f"cases[{i}].sigma", c.sigma) for i, c in enumerate(measurement.cases)]
    sigmas += [(f"series[{i}].sigma", s.sigma) for i, s in enumerate(measurement.series)]
    for where, sigma in sigmas:
        if sigma is not None and not lo_s <= sigma <= hi_s:
            raise DataError(f"{source}: {where} = {sigma:.6g} {units}: expected {lo_s:.3g} .. "
                            f"{hi_s:.3g} {units} ({SIGMA_RANGE[0]:g} .. {SIGMA_RANGE[1]:g} x "
                            f"{of_d})")
    ph = scene.physics
    ks = [getattr(ph, f).k for f in FAMILY_NAMES if getattr(ph, f).enabled]
    k = max(ks, default=0.0) or 1.0
    strongest = FORCE_BOUND * k * diag
    loads = [(f"cases[{i}].loads[{j}]", ld) for i, c in enumerate(measurement.cases)
             for j, ld in enumerate(c.loads)]
    loads += [(f"series[{i}].{where}", ld) for i, s in enumerate(measurement.series)
              for where, ld in s.all_loads()]
    for where, load in loads:
        size = float(_lengths(np.array([load.force], dtype=np.float64))[0])
        if not size <= strongest:
            raise DataError(f"{source}: {where}.force = {_vec(load.force)} has magnitude "
                            f"{size:.6g}: expected at most {strongest:.6g} ({FORCE_BOUND:g} x "
                            f"the stiffest spring family's k = {k:g} x {of_d})")


def measured_points(measurement: Measurement, loads: dict[int, Any]) -> np.ndarray:
    """The measured points (K, 3) float64 of the load case matching ``loads``.

    loads: particle -> force (3,) now acting (e.g. ``Simulation.loads``); the case
    with exactly these loads is chosen, else the first case (the rest lattice, or
    an empty array, when there are no cases). For the viewer's overlay.
    """
    def key(items):
        return sorted((int(i), tuple(float(c) for c in f)) for i, f in items)

    now = key(loads.items())
    cases = measurement.cases
    case = next((c for c in cases if key((ld.particle, ld.force) for ld in c.loads) == now),
                cases[0] if cases else None)
    if case is None:
        rest = measurement.rest or []
        return np.array([p for row in rest for p in row], dtype=np.float64).reshape(-1, 3)
    return np.array([p for p in case.positions if p is not None], dtype=np.float64).reshape(-1, 3)


def measurement_schema() -> dict:
    """The JSON schema of a measurement file (what ``docs/measurement.schema.json`` holds)."""
    schema = Measurement.model_json_schema()
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    schema["title"] = "tissue measurement"
    return schema


if __name__ == "__main__":  # python -m tissue.calibration.measurement > docs/measurement.schema.json
    print(json.dumps(measurement_schema(), indent=2))
