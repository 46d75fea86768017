"""Calibration (issue 14): exact recovery, noise coverage, IFT gradients, identifiability."""

import json
import pathlib

import numpy as np
import pytest

from tissue.calibration.calibrate import calibrate, synthetic_measurement
from tissue.calibration.measurement import measurement_from_dict, measurement_schema
from tissue.calibration.parameters import parse_fit
from tissue.calibration.problem import Problem
from tissue.errors import DataError, ParameterError
from tissue.scene import scene_from_dict
from tissue.studies.scenes import scene_from_toml, scene_to_toml, scene_with

ROOT = pathlib.Path(__file__).resolve().parents[2]

#: a planar 3 x 3 grid (spacing 1 mm) in the x-z plane
GRID = np.array([[[x, 0.0, z] for x in (0.0, 1.0, 2.0)] for z in (0.0, 1.0, 2.0)])
CASES = [[(4, (0.0, 10.0, 20.0))], [(1, (0.0, -5.0, 10.0)), (7, (5.0, 0.0, 0.0))],
         [(3, (0.0, 0.0, 15.0))]]


def _scene(**physics):
    ph = {"lattice": "data", "mass": 1.0, "global_damping": 0.0, "structural": {"k": 10.0}, "shear": {"k": 5.0},
          "bending": {"k": 2.0}, "virtual": {"creep": [1.0, 0.5, 0.0]}}
    ph.update(physics)
    return scene_from_dict({"name": "calib-test", "physics": ph})


def _rest(scene):
    from tissue.studies.scenes import scene_rest_lattice

    return scene_rest_lattice(scene)


TRUTH = {"structural.k": 12.0, "shear.k": 4.0, "bending.k": 3.0, "virtual.creep.0": 1.5,
         "virtual.creep.1": 0.8}


@pytest.mark.parametrize("names", [["structural.k", "bending.k"],
                                   ["structural.k", "bending.k", "virtual.creep.1"],
                                   list(TRUTH)])
def test_noise_free_measurements_are_recovered_to_1e6(names):
    guess = _scene()
    truth = scene_with(guess, {f"physics.{n}": TRUTH[n] for n in names})
    meas = synthetic_measurement(truth, _rest(guess), CASES)
    rep = calibrate(guess, meas, names)
    for p in rep["parameters"]:
        assert p["value"] == pytest.approx(TRUTH[p["name"]], rel=1e-6), p
    assert rep["residual"]["max"] < 1e-6
    assert rep["warnings"] == []


def test_ift_gradient_equals_finite_differences_of_whole_solves():
    scene = _scene()
    meas = synthetic_measurement(scene, _rest(scene), CASES, noise=0.05, seed=1)
    prob = Problem(scene, meas, parse_fit(["structural.k", "bending.k", "virtual.creep",
                                           "shear.k"]))
    p = prob.initial() * 1.3 + 0.1
    J = prob.jacobian(p)
    fd = np.empty_like(J)
    for j in range(len(p)):
        h = 1e-5 * max(abs(p[j]), 1e-3)
        a, b = p.copy(), p.copy()
        a[j] += h
        b[j] -= h
        fd[:, j] = (prob.residuals(a) - prob.residuals(b)) / (2 * h)
    assert np.abs(J - fd).max() <= 1e-4 * np.abs(J).max()
    assert np.abs(J).max() > 0


def test_standard_errors_cover_the_truth_under_noise():
    """0.05 mm noise, given as sigma, 100 seeded trials (3 x 3 lattice, 3 parameters): every
    true value within 3 standard errors in >= 90 % of the trials, and the stated 95 %
    intervals (log scale) hold the truth within the binomial band of 300 intervals."""
    guess = _scene()
    names = ["structural.k", "bending.k", "virtual.creep.1"]
    truth = scene_with(guess, {f"physics.{n}": TRUTH[n] for n in names})
    rest = _rest(guess)
    hits = 0
    inside: list[bool] = []
    trials = 100
    for seed in range(trials):
        meas = synthetic_measurement(truth, rest, CASES, noise=0.05, seed=seed, sigma=0.05)
        rep = calibrate(guess, meas, names)
        hits += all(abs(p["value"] - TRUTH[p["name"]]) <= 3 * p["stderr"]
                    for p in rep["parameters"])
        inside += [p["interval"]["lo"] <= TRUTH[p["name"]] <= p["interval"]["hi"]
                   for p in rep["parameters"]]
    assert hits >= 0.9 * trials
    # 300 intervals at 95 %: 15 misses expected, P(>= 28) = 0.1 % (binomial): more would say
    # the intervals are too narrow. Measured: 4 misses (98.7 %): on the safe side here.
    misses = len(inside) - sum(inside)
    assert misses <= 27, misses


def test_identifiability_warning_fires_for_an_unseparable_pair_and_not_otherwise():
    # Only the centre free (border fixed) on a planar grid: structural and shear springs
    # give the same in-plane stiffness 2 k I, so a small in-plane load sees only k_s + k_sh.
    border = _scene(fixed="border")
    small = [[(4, (0.1, 0.0, 0.05))]]
    rep = calibrate(border, synthetic_measurement(border, GRID, small), ["structural.k",
                                                                          "shear.k"])
    assert any("structural.k and shear.k" in w for w in rep["warnings"]), rep["warnings"]
    assert rep["unidentifiable"] == ["shear.k", "structural.k"]
    corners = _scene()
    three = small + [[(1, (0.0, 0.1, 0.05))], [(5, (0.05, 0.0, 0.1))]]
    rep = calibrate(corners, synthetic_measurement(corners, GRID, three), ["structural.k",
                                                                            "shear.k"])
    assert rep["warnings"] == [] and rep["unidentifiable"] == []
    assert abs(rep["correlation"][0][1]) < 0.5


def test_a_parameter_without_effect_is_named():
    scene = _scene()
    rep = calibrate(scene, synthetic_measurement(scene, GRID, CASES[:1]),
                    ["structural.k", "structural.c"])
    assert any(w.startswith("structural.c has no effect") for w in rep["warnings"])
    assert rep["parameters"][1]["stderr"] is None


def test_time_series_fit_recovers_virtual_damping():
    scene = _scene(integrator="verlet", dt=0.01, virtual={"creep": [1.0, 0.5, 0.0], "c": 1.0})
    rest = _rest(scene)
    truth = scene_with(scene, {"physics.virtual.c": 2.0})
    from tissue.calibration.problem import simulate

    model = __import__("tissue.studies.scenes", fromlist=["x"]).scene_model(truth, rest)
    f = np.zeros((9, 3))
    f[4] = (0.0, 10.0, 20.0)
    times = np.linspace(0.0, 2.0, 9)
    xs = simulate(model, np.zeros((9, 3)), f, times, "verlet", 0.01)
    meas = measurement_from_dict({"series": [{"loads": [{"particle": 4, "force": [0, 10, 20]}],
                                              "times": times.tolist(),
                                              "positions": xs.tolist()}]})
    rep = calibrate(scene, meas, ["virtual.c=0.1:10"])
    assert rep["parameters"][0]["value"] == pytest.approx(2.0, rel=1e-5)


def test_multistart_runs_every_start_and_keeps_the_best():
    guess = _scene()
    truth = scene_with(guess, {"physics.structural.k": 12.0})
    rep = calibrate(guess, synthetic_measurement(truth, _rest(guess), CASES), ["structural.k"],
                    starts=3, seed=4)
    assert len(rep["starts"]) == 3
    assert rep["parameters"][0]["value"] == pytest.approx(12.0, rel=1e-6)
    assert rep["starts"][rep["best_start"]]["cost"] == min(s["cost"] for s in rep["starts"])


@pytest.mark.parametrize("doc, field", [
    ({"cases": [{"loads": [], "positions": [[0, 0, "x"]]}]}, "cases[0].positions[0]"),
    ({"cases": []}, "a measurement needs at least one"),
    ({"series": [{"times": [0, 1], "positions": [[[0, 0, 0]]]}]}, "positions: 1 rows for 2"),
    ({"cases": [{"positions": [None]}]}, "every entry is null"),
    ({"cases": [{"positions": [[0, 0, 0]]}], "bogus": 1}, "bogus"),
])
def test_bad_measurements_name_the_field(doc, field):
    with pytest.raises(DataError, match="m.json") as err:
        measurement_from_dict(doc, "m.json")
    assert field in str(err.value)


def test_measurement_that_does_not_fit_the_model_names_the_field():
    meas = measurement_from_dict({"cases": [{"positions": [[0, 0, 0]] * 4}]})
    with pytest.raises(DataError, match=r"cases\[0\].positions: 4 entries, expected .* \(9\)"):
        Problem(_scene(), meas, parse_fit("structural.k"))


def test_bad_fit_names_are_refused():
    for bad in ("structural.q", "virtual.creep.3", "structural.k=5:1", "mass,mass"):
        with pytest.raises(ParameterError):
            parse_fit(bad)
    assert [p.name for p in parse_fit("virtual.creep,mass")] == [
        "virtual.creep.0", "virtual.creep.1", "virtual.creep.2", "mass"]


def test_committed_schema_is_the_generated_one():
    committed = json.loads((ROOT / "docs" / "measurement.schema.json").read_text())
    assert committed == measurement_schema()


def test_example_measurement_is_valid_and_scene_toml_round_trips():
    from tissue.calibration.measurement import load_measurement

    meas = load_measurement(ROOT / "examples" / "calibration" / "e2_measurement.json")
    assert len(meas.cases) == 3
    scene = _scene()
    assert scene_from_toml(scene_to_toml(scene)) == scene


def test_a_measurement_in_metres_is_converted_to_mm_and_an_unknown_unit_refused(tmp_path):
    """`units` converts (m, cm, um -> mm: the scene's data units) or is refused naming the
    value. Before, "m" was accepted and printed, nothing rescaled."""
    from tissue.calibration.measurement import load_measurement

    src = pathlib.Path(__file__).resolve().parents[2] / "examples" / "calibration"
    data = json.loads((src / "e2_measurement.json").read_text())
    mm = load_measurement(src / "e2_measurement.json")
    metres = json.loads(json.dumps(data))
    metres["units"], metres["sigma"] = "m", data["sigma"] / 1000.0
    for case in metres["cases"]:
        case["positions"] = [None if p is None else [c / 1000.0 for c in p]
                             for p in case["positions"]]
    (tmp_path / "m.json").write_text(json.dumps(metres))
    m = load_measurement(tmp_path / "m.json")
    assert m.units == "mm" and m.sigma == pytest.approx(mm.sigma)
    for a, b in zip(m.cases, mm.cases, strict=True):
        for p, q in zip(a.positions, b.positions, strict=True):
            assert (p is None) == (q is None) and (p is None or np.allclose(p, q, rtol=1e-12))
    metres["units"] = "furlong"
    (tmp_path / "f.json").write_text(json.dumps(metres))
    with pytest.raises(DataError, match="units: 'furlong' is not a length unit"):
        load_measurement(tmp_path / "f.json")


def test_a_fitted_scene_runs_as_written_when_the_fit_is_much_stiffer(tmp_path):
    """Fitted stiffness 40-80 x the template's: the template's explicit dt 0.02 s diverges
    on the fitted model (`tissue run` ended "converged: False"), so the fitted scene is
    written with a guarded step (substeps, the frame's time kept) and reaches equilibrium."""
    from tissue.batch import run_batch
    from tissue.calibration.report import write_fitted_scene
    from tissue.scene import load_scene_file
    from tissue.studies.scenes import scene_rest_lattice, scene_with

    src = ROOT / "examples" / "calibration" / "e2.toml"
    template = load_scene_file(src)
    truth = scene_with(template, {"physics.structural.k": 400.0, "physics.shear.k": 200.0})
    meas = synthetic_measurement(truth, scene_rest_lattice(template), [[(4, (0.0, 10.0, 20.0))]])
    (tmp_path / "m.json").write_text(meas.model_dump_json())
    report = calibrate(template, meas, ["structural.k", "shear.k"])
    said = []
    out = tmp_path / "fitted.toml"
    write_fitted_scene(template, report, str(out), str(tmp_path / "m.json"), True, log=said.append)
    fitted = load_scene_file(out)
    ph = fitted.physics
    assert said and "unstable for the fitted model" in said[0], said
    assert ph.dt < template.physics.dt
    assert ph.dt * ph.substeps == pytest.approx(template.physics.dt * template.physics.substeps)
    assert run_batch(str(out), until_equilibrium=True, max_steps=200_000)["converged"]


def test_a_failed_solve_is_a_rejected_step_not_a_failed_fit(monkeypatch):
    """One model solve at a trial point fails (SuperLU's singular factor): the optimiser
    rejects that step and goes on to the truth. Before, one failed solve aborted the start
    ("calibration failed from every start")."""
    from tissue.scene import load_scene_file
    from tissue.studies.scenes import scene_rest_lattice, scene_with

    template = load_scene_file(ROOT / "examples" / "calibration" / "e2.toml")
    truth = scene_with(template, {"physics.structural.k": 10.0})
    meas = synthetic_measurement(truth, scene_rest_lattice(template), [[(4, (0.0, 10.0, 20.0))]])
    real, calls = Problem.residuals, []

    def flaky(self, p):
        calls.append(1)
        if len(calls) == 2:  # the first trial step
            raise RuntimeError("Factor is exactly singular")
        return real(self, p)

    monkeypatch.setattr(Problem, "residuals", flaky)
    report = calibrate(template, meas, ["structural.k"])
    assert report["starts"][0]["rejected_steps"] == 1
    assert report["parameters"][0]["value"] == pytest.approx(10.0, rel=1e-6)
