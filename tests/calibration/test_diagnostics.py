"""Fit warnings (tissue.calibration.diagnostics): each fires on its case, with the reason,
and stays silent on a well-posed fit of the same scene."""

import numpy as np
import pytest

from tissue.calibration.calibrate import calibrate, synthetic_measurement
from tissue.calibration.diagnostics import fit_warnings
from tissue.calibration.parameters import parse_fit
from tissue.scene import scene_from_dict
from tissue.studies.scenes import scene_rest_lattice, scene_with

CASES = [[(4, (0.0, 10.0, 20.0))], [(1, (0.0, -5.0, 10.0)), (7, (5.0, 0.0, 0.0))],
         [(3, (0.0, 0.0, 15.0))]]


def _scene(**physics):
    ph = {"lattice": "data", "mass": 1.0, "global_damping": 0.0, "structural": {"k": 10.0},
          "shear": {"k": 5.0}, "bending": {"k": 2.0}, "virtual": {"creep": [1.0, 0.5, 0.0]}}
    ph.update(physics)
    return scene_from_dict({"name": "diagnostics", "physics": ph})


@pytest.fixture(scope="module")
def posed():
    """A well-posed fit: sigma stated and true, noise at that sigma."""
    scene = _scene()
    truth = scene_with(scene, {"physics.structural.k": 12.0, "physics.shear.k": 4.0})
    meas = synthetic_measurement(truth, scene_rest_lattice(scene), CASES, noise=0.01, seed=3,
                                 sigma=0.01)
    return scene, meas


def test_a_well_posed_fit_has_no_warning(posed):
    scene, meas = posed
    rep = calibrate(scene, meas, ["structural.k", "shear.k"])
    assert rep["warnings"] == [], rep["warnings"]


def test_a_sigma_far_below_the_residuals_is_said_with_the_worst_points(posed):
    scene, meas = posed
    bad = meas.model_copy(deep=True)
    p = list(bad.cases[0].positions[4])
    p[1] += 1.0  # one coordinate off by 1 mm against a stated sigma of 0.01 mm
    bad.cases[0].positions[4] = tuple(p)
    rep = calibrate(scene, bad, ["structural.k", "shear.k"])
    chi = [w for w in rep["warnings"] if w.startswith("chi^2/dof")]
    assert len(chi) == 1 and "particle 4 in case 0" in chi[0], rep["warnings"]


def test_a_parameter_at_its_bound_is_said(posed):
    scene, meas = posed
    rep = calibrate(scene, meas, ["structural.k", "shear.k=6:50"])  # the truth (4) is below
    assert rep["parameters"][1]["value"] == pytest.approx(6.0)
    assert any(w.startswith("shear.k = 6 is at its lower bound 6") for w in rep["warnings"]), \
        rep["warnings"]


def test_no_effect_says_why():
    scene = _scene()  # 3 x 3: no reinforcing springs; shear's law is linear
    meas = synthetic_measurement(scene, scene_rest_lattice(scene), CASES)
    rep = calibrate(scene, meas, ["structural.k", "reinforcing.k", "shear.h", "mass",
                                  "virtual.relax.0"])
    text = "\n".join(rep["warnings"])
    assert "reinforcing.k has no effect on the data (the model has no reinforcing springs: " \
           "a 3 x 3 lattice has none" in text, text
    assert "shear.h has no effect on the data (the shear law is linear" in text, text
    assert "mass has no effect on the data (mass and damping do not change a static" in text
    assert "virtual.relax.0 has no effect on the data (relaxation coefficients act only" in text
    assert "damping or mass" not in text


def test_huge_errors_and_implausible_ratios_are_said_and_sound_values_are_not():
    params = parse_fit(["structural.k", "bending.k"])
    pts = [{"case": "case 0", "time": None, "particle": 4, "residual": 0.01}]
    quiet = fit_warnings(params, np.array([10.0, 2.0]), np.array([5.0, 5.0]), [0.5, 0.1],
                         cost=3.0, dof=3, absolute_sigma=True, points=pts)
    assert quiet == []
    loud = fit_warnings(params, np.array([1.8e9, 2.0]), np.array([5.0, 5.0]), [6.7e6, 30.0],
                        cost=3.0, dof=3, absolute_sigma=True, points=pts)
    assert any(w.startswith("bending.k = 2 +- 30: the standard error is 15x") for w in loud), loud
    assert any(w.startswith("structural.k / bending.k = 9e+08") for w in loud), loud


def test_measured_fixed_points_are_left_out_and_said(posed):
    scene, free_only = posed
    truth = scene_with(scene, {"physics.structural.k": 12.0, "physics.shear.k": 4.0})
    every = synthetic_measurement(truth, scene_rest_lattice(scene), CASES, noise=0.01, seed=3,
                                  sigma=0.01, measured=range(9))
    a = calibrate(scene, free_only, ["structural.k", "shear.k"])
    b = calibrate(scene, every, ["structural.k", "shear.k"])
    assert any(w.startswith("4 measured points are on fixed particles (0, 2, 6, 8): left out")
               for w in b["warnings"]), b["warnings"]
    # the corners count for nothing: the same residual points, dof and standard errors
    assert b["dof"] == a["dof"] and len(b["residual"]["points"]) == len(a["residual"]["points"])
    assert {p["particle"] for p in b["residual"]["points"]}.isdisjoint({0, 2, 6, 8})
    for pa, pb in zip(a["parameters"], b["parameters"], strict=True):
        assert pb["stderr"] == pytest.approx(pa["stderr"], rel=1e-9), (pa, pb)


def test_a_positive_parameter_gets_a_log_scale_interval_and_a_signed_one_a_symmetric_one():
    from tissue.calibration.stats import INTERVAL_Z, interval

    iv = interval(2.0, 1.0, 0.0)
    assert iv["scale"] == "log" and iv["lo"] > 0  # a symmetric one would reach below 0
    assert iv["lo"] * iv["hi"] == pytest.approx(4.0)  # symmetric in log p around the value
    assert iv["hi"] == pytest.approx(2.0 * np.exp(INTERVAL_Z * 0.5))
    assert interval(2.0, 1.0, -5.0) == {"lo": 2.0 - INTERVAL_Z, "hi": 2.0 + INTERVAL_Z,
                                        "scale": "linear"}
    assert interval(1e-3, 1e3, 0.0)["hi"] is None  # beyond any float: unbounded above
    assert interval(2.0, None, 0.0)["lo"] is None


def test_the_stated_intervals_hold_the_truth(posed):
    scene, meas = posed
    rep = calibrate(scene, meas, ["structural.k", "shear.k"])
    for p, truth in zip(rep["parameters"], (12.0, 4.0), strict=True):
        iv = p["interval"]
        assert iv["scale"] == "log" and iv["lo"] <= truth <= iv["hi"], p


def test_a_robust_loss_names_the_outlier_and_keeps_the_fit(posed):
    """One coordinate off by 1 mm (100 sigma): least squares is pulled away from the truth,
    soft_l1 keeps it and names the point it down-weighted; on clean data it names none."""
    scene, meas = posed
    bad = meas.model_copy(deep=True)
    p = list(bad.cases[0].positions[4])
    p[1] += 1.0
    bad.cases[0].positions[4] = tuple(p)
    plain = calibrate(scene, bad, ["structural.k", "shear.k"])
    robust = calibrate(scene, bad, ["structural.k", "shear.k"], loss="soft_l1")
    err = {name: [abs(r["parameters"][i]["value"] - t) for i, t in enumerate((12.0, 4.0))]
           for name, r in (("plain", plain), ("robust", robust))}
    assert max(err["robust"]) < 0.2 * max(err["plain"]), err
    assert robust["loss"]["down_weighted"] == [{"case": "case 0", "time": None, "particle": 4}]
    assert any("soft_l1 loss down-weighted 1 measured points" in w and "particle 4 in case 0"
               in w for w in robust["warnings"]), robust["warnings"]
    clean = calibrate(scene, meas, ["structural.k", "shear.k"], loss="huber")
    assert clean["loss"]["down_weighted"] == [] and clean["warnings"] == []
    with pytest.raises(Exception, match="loss: expected one of linear, soft_l1, huber"):
        calibrate(scene, meas, ["structural.k"], loss="cauchy")


def test_log_and_linear_scales_reach_the_same_optimum_and_log_stays_positive(posed):
    scene, meas = posed
    far = scene_with(scene, {"physics.structural.k": 1.0, "physics.shear.k": 50.0})
    lin = calibrate(scene, meas, ["structural.k", "shear.k"], scale="linear")
    log = calibrate(scene, meas, ["structural.k", "shear.k"], scale="log")
    for a, b in zip(lin["parameters"], log["parameters"], strict=True):
        assert b["value"] == pytest.approx(a["value"], rel=1e-6)
        assert b["stderr"] == pytest.approx(a["stderr"], rel=1e-4)
    assert log["scale"] == "log" and lin["scale"] == "linear"
    far_fit = calibrate(far, meas, ["structural.k", "shear.k"])  # starts 12x and 12x off
    for p, truth in zip(far_fit["parameters"], (12.0, 4.0), strict=True):
        assert p["value"] == pytest.approx(truth, rel=0.05), far_fit["parameters"]
