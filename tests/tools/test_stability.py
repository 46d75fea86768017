"""Stability at the extremes (issue 5): the fast cases of the matrix (``tissue bench --stability``
runs all of them) and predicted vs measured explicit time-step limits."""

import math

import pytest

from tissue_tools.bench.stability import dt_limit_table, stability_matrix

ALLOWED = {"bounded", "auto-substepped", "auto-implicit", "auto-symplectic", "auto-re-guarded", "refused",
           "diverged"}
#: the cases whose input is bad: refused up front, before any step
REFUSED_UP_FRONT = {"NaN in data frames", "inf in data frames", "NaN rest lattice", "NaN mass",
                    "negative stiffness", "dt = inf", "NaN load via Simulation.set_load",
                    "inf drag point", "NaN dt in scene"}


@pytest.fixture(scope="module")
def matrix():
    return stability_matrix(quick=True, log=lambda msg: None)


def test_every_case_bounded_substepped_or_refused(matrix):
    assert len(matrix) >= 30
    bad = [(r["case"], r["outcome"], r.get("message")) for r in matrix if r["outcome"] not in ALLOWED]
    assert not bad
    for r in matrix:
        assert r["finite"] is True, r["case"]
        if "max_deviation" in r:
            assert math.isfinite(r["max_deviation"]) and r["max_deviation"] <= r["bound"], r["case"]


def test_diverged_mid_run_is_told_from_refused_up_front(matrix):
    refused = {r["case"] for r in matrix if r["outcome"] == "refused"}
    assert refused == REFUSED_UP_FRONT
    for r in matrix:
        if r["outcome"] == "refused":
            assert "steps_done" not in r, r["case"]  # no step was taken
        if r["outcome"] == "diverged":  # accepted, ran, then stopped cleanly
            assert r["steps_done"] >= 1 and r["finite"] is True and "diverged" in r["message"], r
    # a million-unit force on linear springs outruns even implicit Euler's re-guards
    assert {r["case"] for r in matrix if r["outcome"] == "diverged"} == {"force 1e+06 law=linear"}


def test_matrix_covers_the_issue(matrix):
    cases = " | ".join(r["case"] for r in matrix)
    for needle in ("k=1e+06", "k=0.001", "dt=0.5", "m=0.001", "m=1000", "force 1e+06", "zero damping",
                   "huge damping", "zero-length", "coincident", "h3=", "patch 12x12", "NaN in data",
                   "inf in data"):  # fmt: skip
        assert needle in cases, needle


def test_stiff_cases_are_auto_substepped_not_blown_up(matrix):
    by = {r["case"]: r for r in matrix}
    assert by["k=1e+06 dt=0.5 m=1000"]["outcome"] == "auto-substepped"
    assert by["k=1e+06 dt=0.5 m=0.001"]["outcome"] == "auto-implicit"
    assert by["zero damping article explicit"]["outcome"] == "auto-symplectic"


def test_refusals_name_the_value(matrix):
    by = {r["case"]: r for r in matrix}
    assert "nan" in by["NaN in data frames"]["message"].lower()
    assert "frame 1" in by["NaN in data frames"]["message"]
    assert "mass" in by["NaN mass"]["message"]
    assert "dt" in by["dt = inf"]["message"]
    assert "families.structural.k" in by["negative stiffness"]["message"]


def test_single_patch_amplification_reported(matrix):
    by = {r["case"]: r for r in matrix}
    assert by["patch 12x12 auto"]["operator"] == "piecewise"
    assert by["patch 12x12 auto"]["lebesgue"] < 2.0
    assert by["patch 12x12 bezier"]["lebesgue"] > 100.0  # the single patch amplifies data noise


def test_predicted_dt_limit_within_10_percent():
    rows = dt_limit_table(quick=True, log=lambda msg: None)
    assert len(rows) >= 5
    for r in rows:
        assert r["within_10pct"], r
        assert r["predicted_gershgorin"] <= r["predicted_power"] * (1 + 1e-9)  # Gershgorin is a safe bound
