import json

import numpy as np
from PIL import Image

from tissue.data.sample import FIRST_FRAME
from tissue.experiments import e2
from tissue.experiments.config import experiment_config


def test_e2_scene_holds_the_article_points():
    cfg = experiment_config(e2.SCENE)
    np.testing.assert_array_equal(np.array(cfg["points"]).reshape(3, 3, 3), FIRST_FRAME)


def test_e2_load_and_exact_recovery(tmp_path):
    res = e2.run(backend="numpy")
    json.dumps(res)
    for key in ("initial", "loaded", "loaded_residual_max", "recovered", "recovered_max_error",
                "steps_loaded", "steps_recovered"):  # fmt: skip
        assert key in res
    x0, xl, xr = (np.array(res[k]) for k in ("initial", "loaded", "recovered"))
    assert x0.shape == xl.shape == xr.shape == (9, 3)
    assert res["converged"]
    assert res["loaded_residual_max"] <= 1e-6
    assert np.linalg.norm(xl[4] - x0[4]) > 1.0  # the loaded point is displaced ...
    assert np.dot(xl[4] - x0[4], [0, 10, 20]) > 0  # ... along the force
    np.testing.assert_array_equal(xl[[0, 2, 6, 8]], x0[[0, 2, 6, 8]])  # corners fixed
    assert res["recovered_max_error"] <= 1e-3  # back at the initial positions
    assert res["recovered_max_error"] == np.abs(xr - x0).max()
    assert res["static_max_difference"] < 1e-5  # the dynamic equilibrium is Newton's (creep branch)
    e2.plot(res, tmp_path / "e2.png")
    with Image.open(tmp_path / "e2.png") as img:
        assert img.format == "PNG"
