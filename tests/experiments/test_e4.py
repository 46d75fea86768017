import json

import numpy as np
from PIL import Image

from tissue.experiments import e4


def test_e4_parameter_dynamics_gives_smaller_displacement_with_a_growing_gap(tmp_path):
    res = e4.run()
    json.dumps(res)
    F, lin, dyn = (np.array(res[k]) for k in ("forces", "linear", "dynamic"))
    assert len(F) == len(lin) == len(dyn) >= 5 and res["converged"]
    assert lin[0] == dyn[0] == 0.0
    assert np.all(np.diff(lin) > 0) and np.all(np.diff(dyn) > 0)  # more force, more displacement
    assert np.all(dyn[1:] < lin[1:]) and res["dynamic_smaller"]
    assert np.all(np.diff(lin - dyn) > 0) and res["gap_grows"]
    e4.plot(res, tmp_path / "e4.png")
    with Image.open(tmp_path / "e4.png") as img:
        assert img.format == "PNG"
