import json

import numpy as np
import pytest
from PIL import Image
from tolerances import SYMMETRY, assert_close

from tissue.errors import ParameterError
from tissue.experiments import e3
from tissue.experiments.config import experiment_config


@pytest.fixture(scope="module")
def result():
    return e3.run(sensitivity=False, backend="numpy")


def test_e3_lattice_matches_the_article():
    lat = e3.lattice(experiment_config(e3.SCENE)).reshape(-1, 3)
    np.testing.assert_array_equal(lat[0], [-3, 0, 45])
    np.testing.assert_array_equal(lat[5], [-1, 0, 43])  # point 6
    np.testing.assert_array_equal(lat[15], [3, 0, 39])


def test_e3_equilibria_are_symmetric_about_the_diagonal_through_point_6(result):
    lat0 = e3.lattice(experiment_config(e3.SCENE))
    for case in ("A", "B"):
        x = np.array(result[case]["positions"])
        assert x.shape == (16, 3) and result[case]["converged"]
        assert_close(e3.diagonal_mirror(x, lat0), x, f"E3 {case} mirror symmetry", SYMMETRY)
        # the in-plane displacement of point 6 lies on the diagonal: dx = -dz
        d = result[case]["displacement"]
        assert_close(d[0], -d[2], f"E3 {case} in-plane displacement dx = -dz", SYMMETRY)
        assert d[1] > 1.0  # moved along the force
    assert_close(result["symmetry_error"], 0.0, "E3 reported symmetry error", SYMMETRY)
    # the mirror map itself is not trivial: an asymmetric perturbation is detected
    x = np.array(result["A"]["positions"])
    x[1, 1] += 0.1
    assert np.abs(e3.diagonal_mirror(x, lat0) - x).max() > 0.05


def test_e3_reports_the_claim_honestly(result, tmp_path):
    json.dumps(result)
    a, b = result["A"], result["B"]
    assert result["claim_parts"] == {"along_force": a["along_force"] > b["along_force"],
                                     "oblique": abs(a["oblique"]) > abs(b["oblique"])}  # fmt: skip
    assert result["claim_holds"] == all(result["claim_parts"].values())
    assert result["claim_holds"] is True  # with the stated model the article's claim holds
    assert result["claim_parts"]["oblique"]  # the stiff reinforcing spring to corner 16 pulls obliquely
    e3.plot(result, tmp_path / "e3.png")
    with Image.open(tmp_path / "e3.png") as img:
        assert img.format == "PNG"


def test_e3_unknown_option():
    with pytest.raises(ParameterError, match="unknown option 'stiffness'"):
        e3.run(stiffness=3)


def test_e3_summary_gives_a_verdict_only_on_the_articles_claim(result):
    """The sensitivity rows (stiffnesses the article does not state) are not the article's
    claim: no "does NOT hold" under a claim that holds. Before, three such rows read
    "both parts hold here too ... does NOT hold"."""
    sens = [{"name": "no virtual springs", "claim_parts": {"along_force": False, "oblique": True},
             "claim_holds": False}]
    lines = e3.summary({**result, "sensitivity": sens}).splitlines()
    assert "the article's claim is the first two rows" in lines[0]
    claim_rows, sens_rows = lines[3:5], lines[5:]
    assert all(r.rstrip().endswith("holds") for r in claim_rows), claim_rows
    assert len(sens_rows) == 1 and "does NOT hold" not in sens_rows[0]
    assert "sensitivity, not the claim: not both parts" in sens_rows[0]
    assert "along_force A <= B, oblique A > B" in sens_rows[0]
