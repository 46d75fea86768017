"""Load-and-release protocols: a measured time series over load phases, its Jacobian across
the creep / relax switches, the relaxation law's cancelling scale, and experiments as scenes."""

import numpy as np
import pytest

from tissue.calibration.calibrate import calibrate
from tissue.calibration.measurement import Load, Measurement, Phase, TimeSeries
from tissue.calibration.parameters import parse_fit
from tissue.calibration.problem import Problem, simulate
from tissue.errors import DataError, SceneError
from tissue.experiments import load_experiment
from tissue.experiments.config import load_particle
from tissue.scene import load_scene_file, resolve_scene, scene_from_dict
from tissue.studies.scenes import scene_model, scene_rest_lattice, scene_to_toml, scene_with

FORCE = (0.0, 10.0, 20.0)
LOAD_S, TIMES = 1.0, np.arange(0.1, 5.0001, 0.1)


def _protocol_measurement(scene, noise=0.0, seed=0, sigma=0.01, load_s=LOAD_S):
    """The E2 scene's load (FORCE on particle 4) for ``load_s`` s, then released, measured
    every 0.1 s to 5 s on the free particles."""
    rest = scene_rest_lattice(scene)
    model = scene_model(scene, rest)
    f = np.zeros((9, 3))
    f[4] = FORCE
    xs = simulate(model, np.zeros((9, 3)), [(0.0, f), (load_s, np.zeros((9, 3)))], TIMES,
                  scene.physics.integrator, scene.physics.dt)
    xs = xs + noise * np.random.default_rng(seed).standard_normal(xs.shape)
    free = np.nonzero(~model.fixed)[0]
    series = TimeSeries(times=TIMES.tolist(), phases=[
        Phase(name="load", loads=[Load(particle=4, force=FORCE)], duration=load_s),
        Phase(name="release", duration=TIMES[-1] - load_s)],
        positions=[[tuple(x[i]) if i in free else None for i in range(9)] for x in xs])
    return Measurement(rest=rest.tolist(), sigma=sigma, series=[series])


# ------------------------------------------------------------------ experiments as scenes
def test_an_experiment_loads_as_a_scene_with_its_own_model():
    scene = resolve_scene("E2")
    assert scene.loads[0].particle == 4 and tuple(scene.loads[0].force) == FORCE
    assert scene.physics.structural.law == "linear" and scene.physics.integrator == "explicit"
    model = scene_model(scene, scene_rest_lattice(scene))
    e2 = load_experiment("E2")
    from tissue.experiments.config import experiment_config
    ref, control = e2.setup(experiment_config(e2.SCENE))
    assert np.array_equal(model.rest, ref.rest) and np.array_equal(model.fixed, ref.fixed)
    assert np.array_equal(model.springs.k, ref.springs.k)
    assert int(np.nonzero(control.forces.any(axis=1))[0][0]) == scene.loads[0].particle
    # the same file by path, and its TOML round trip
    by_path = load_scene_file(e2.SCENE)
    assert by_path.data.points == scene.data.points
    again = scene_from_dict(__import__("tomllib").loads(scene_to_toml(scene)))
    assert again.data.points == scene.data.points and again.loads == scene.loads


def test_a_hostile_experiment_file_is_refused_naming_the_file(tmp_path):
    bad = tmp_path / "bad.toml"
    for body, says in (("points = 5\n[physics]\n[load]\nforce = [0, 0, 1]\nparticle = 0\n[run]\n",
                        "points: expected a square lattice"),
                       ("run = 5\npoints = []\n[physics]\n", "must be tables"),
                       ("points = [[0, 0, 0]]\n[physics]\n[load]\nforce = [0, 0, 1]\n[run]\n",
                        "points: expected a square lattice")):
        bad.write_text(body)
        with pytest.raises(SceneError, match=says):
            load_scene_file(bad)


def test_experiments_that_are_not_one_scene_say_why():
    for name in ("E1", "E3", "E4", "E6"):
        with pytest.raises(SceneError, match=f"not one scene.*tissue experiment {name}"):
            resolve_scene(name)


def test_the_old_one_based_point_is_refused_naming_the_fix():
    with pytest.raises(SceneError, match=r"load.point = 5: particles are 0-based.*"
                                             r"particle = 4"):
        load_particle({"load": {"point": 5}}, "e2.toml")
    assert load_particle({"load": {"particle": 4}}, "e2.toml") == 4


def test_inline_points_are_checked_against_the_lattice():
    base = {"name": "x", "data": {"source": "inline", "lattice": [2, 2], "frames": 1}}
    with pytest.raises(SceneError, match="needs the points"):
        scene_from_dict(base)
    with pytest.raises(SceneError, match="3 points for a 2 x 2 lattice"):
        scene_from_dict({**base, "data": {**base["data"], "points": [[0, 0, 0]] * 3}})
    with pytest.raises(SceneError, match="inline points need"):
        scene_from_dict({"name": "x", "data": {"points": [[0, 0, 0]] * 9}})
    with pytest.raises(SceneError, match="points"):
        scene_from_dict({**base, "data": {**base["data"], "points": [[1e300, 0, 0]] * 4}})


# ------------------------------------------------------------------ protocols
def test_a_protocol_loads_then_releases():
    scene = resolve_scene("E2")
    meas = _protocol_measurement(scene)
    rest = np.asarray(meas.rest).reshape(-1, 3)
    pos = meas.series[0].positions
    d = [np.linalg.norm(np.asarray(row[4]) - rest[4]) for row in pos]
    k_end = int(np.searchsorted(TIMES, LOAD_S))
    assert d[k_end - 1] > 1.0  # loaded: point 5 moved about 2 mm
    assert d[-1] < 0.2 * max(d)  # released: on its way back
    with pytest.raises(ValueError, match="after the protocol's end"):
        TimeSeries(times=[0.5, 3.0], phases=[Phase(duration=1.0)], positions=[[None], [None]])
    with pytest.raises(ValueError, match="either loads"):
        TimeSeries(times=[0.5], loads=[Load(particle=0, force=FORCE)],
                   phases=[Phase(duration=1.0)], positions=[[None]])


def test_a_protocols_loads_are_checked_against_the_model():
    scene = resolve_scene("E2")
    meas = _protocol_measurement(scene).model_dump(mode="json")
    meas["series"][0]["phases"][0]["loads"][0]["particle"] = 40
    from tissue.calibration.measurement import measurement_from_dict
    with pytest.raises(DataError, match=r"series\[0\].phases\[0\].loads\[0\].particle = 40"):
        Problem(scene, measurement_from_dict(meas), parse_fit(["structural.k"]))


def _column_gap(a, b):
    """Largest relative difference of two Jacobians' columns, ||a_j - b_j|| / ||b_j||."""
    return float(np.max(np.linalg.norm(a - b, axis=0) / np.linalg.norm(b, axis=0)))


def test_the_series_jacobian_does_not_depend_on_the_difference_step():
    """Held branches: the derivative is the same at 1e-6 and 1e-4 relative steps, at points
    where letting the perturbed runs switch on their own gives a different one."""
    scene = resolve_scene("E2")
    meas = _protocol_measurement(scene)
    names = ["virtual.creep.0", "virtual.creep.1", "virtual.relax.0", "virtual.relax.1",
             "virtual.relax.2"]
    prob = Problem(scene, meas, parse_fit(names))
    rng = np.random.default_rng(1)
    free_differ = 0
    for _ in range(12):
        p = prob.initial() * np.exp(0.3 * rng.standard_normal(len(names)))
        cols = {}
        for rel in (1e-6, 1e-4):
            prob._step = lambda p_, j, rel=rel: rel * abs(float(p_[j]))
            cols[rel] = prob.jacobian(p)
            prob._last = None
        assert _column_gap(cols[1e-4], cols[1e-6]) < 2e-3
        base = prob.residuals(p)  # the same steps without the held branches
        free = np.stack([(np.concatenate(prob._series_residuals(prob.model_at(
            p + 1e-4 * abs(p[j]) * np.eye(len(p))[j]))) - base) / (1e-4 * abs(p[j]))
            for j in range(len(p))], axis=1)
        free_differ += _column_gap(free, cols[1e-6]) > 2e-2
    assert free_differ >= 1  # the test has a case where the switch matters


def test_a_release_recovers_what_it_can_and_names_the_cancelling_scale():
    truth = resolve_scene("E2")
    meas = _protocol_measurement(truth, noise=0.005, seed=0, sigma=0.005, load_s=2.0)
    start = scene_with(truth, {"physics.virtual.creep.0": 1.5, "physics.virtual.relax.0": 2.0})
    rep = calibrate(start, meas, ["virtual.creep.0", "virtual.relax.0"])
    got = {q["name"]: q for q in rep["parameters"]}
    for name, true in (("virtual.creep.0", 1.0), ("virtual.relax.0", 3.0)):
        assert got[name]["interval"]["lo"] < true < got[name]["interval"]["hi"], got[name]
    assert not any("cancels" in w for w in rep["warnings"]), rep["warnings"]
    every = ["virtual.relax.0", "virtual.relax.1", "virtual.relax.2"]
    rep = calibrate(start, meas, ["virtual.creep.0", *every])
    assert any("overall scale cancels" in w and "virtual.relax.2" in w for w in rep["warnings"])
    assert set(every) <= set(rep["unidentifiable"])
    plain = scene_with(start, {"physics.virtual.continuous": False})
    meas_plain = _protocol_measurement(scene_with(truth, {"physics.virtual.continuous": False}),
                                       noise=0.005, seed=0, sigma=0.005, load_s=2.0)
    rep = calibrate(plain, meas_plain, ["virtual.creep.0", *every])
    assert not any("cancels" in w for w in rep["warnings"])


def test_a_profile_interval_ends_where_the_cost_has_risen_by_the_chi2_point():
    """The committed release example. One relaxation coefficient: its profile ends lie where
    the cost is 3.84 above the optimum (chi^2, 1 dof, sigma stated), and its nearly parabolic
    cost draws no warning. Two of them: the cost is far from a parabola, the profile interval
    of relax.2 holds its true 0.02 where the curvature interval does not, and both are said."""
    from tissue.calibration.measurement import load_measurement
    from tissue.calibration.profile import CHI2_95

    scene = resolve_scene("E2")
    meas = load_measurement("examples/calibration/release_measurement.json")
    rep = calibrate(scene, meas, ["virtual.relax.1"], profile=True)
    q = rep["parameters"][0]
    prob = Problem(scene, meas, parse_fit(["virtual.relax.1"]))

    def rise(v):
        r = prob.residuals(np.array([v]))
        return float(r @ r) - rep["cost"]

    pr = q["profile"]
    assert pr["lo"] < q["value"] < pr["hi"] and pr["fits"] <= 2 * 15
    for end in (pr["lo"], pr["hi"]):
        assert rise(end) == pytest.approx(CHI2_95, rel=0.03), (end, rise(end))
    assert not any("profile" in w for w in rep["warnings"]), rep["warnings"]

    two = calibrate(scene, meas, ["virtual.relax.1", "virtual.relax.2"], profile=True)
    relax2 = two["parameters"][1]
    assert not relax2["interval"]["lo"] <= 0.02 <= relax2["interval"]["hi"], relax2
    assert relax2["profile"]["lo"] <= 0.02 <= relax2["profile"]["hi"], relax2
    said = [w for w in two["warnings"] if "profile-likelihood interval" in w]
    assert {w.split(":")[0] for w in said} == {"virtual.relax.1", "virtual.relax.2"}, said
