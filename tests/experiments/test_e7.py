import json

import numpy as np
from PIL import Image
from tolerances import SOLVER, assert_close

from tissue.experiments import e7
from tissue.geometry.mesh import grid_faces


def test_max_neighbour_normal_angle():
    # a flat grid has no crease; fold it along a line and the angle is the fold angle
    ru = rv = 5
    u, v = np.meshgrid(np.linspace(0, 1, ru), np.linspace(0, 1, rv), indexing="ij")
    flat = np.stack([u.ravel(), v.ravel(), np.zeros(ru * rv)], 1)
    f = grid_faces(ru, rv)
    assert_close(e7.max_neighbour_normal_angle(flat, f), 0.0, "E7 crease of a flat grid, deg", SOLVER)
    folded = flat.copy()
    folded[:, 2] = np.where(flat[:, 0] > 0.5, (flat[:, 0] - 0.5) * np.tan(np.radians(30)), 0.0)
    assert_close(e7.max_neighbour_normal_angle(folded, f), 30.0, "E7 crease of a 30 deg fold, deg", SOLVER)


def test_e7_surface_stays_smooth_while_deforming(tmp_path):
    res = e7.run(resolutions=[9, 17, 33], backend="numpy")
    json.dumps(res)
    assert res["converged"] and res["residual"] <= 1e-6
    assert res["max_displacement"] > 1.0  # it deformed
    # smooth: the display surface's creases are far below the coarse mesh's, and shrink with R
    assert res["max_normal_angle_deg_after"] < 0.3 * res["coarse_max_normal_angle_deg_after"]
    after = res["angle_by_resolution"]["after"]
    assert after[0] > after[1] > after[2]
    assert after[1] / after[2] > 1.6  # ~ 1/R: no crease that survives refinement
    e7.plot(res, tmp_path / "e7.png")
    with Image.open(tmp_path / "e7.png") as img:
        assert img.format == "PNG"
