import json

import numpy as np
from PIL import Image
from tolerances import SOLVER, assert_close

from tissue.experiments import e5


def test_e5_creep_and_relaxation(tmp_path):
    res = e5.run(t_load=12.0, t_release=20.0, cycle_time=40.0, backend="numpy")
    json.dumps(res)
    t = np.array(res["time"])
    two, lin = np.array(res["offset_two_law"]), np.array(res["offset_linear"])
    assert len(t) == len(two) == len(lin) == len(res["branch_two_law"])
    br = np.array(res["branch_two_law"])
    on = t < res["t_load"]
    # creep: the loaded point extends (creep law) first, then settles; relaxation after the release
    assert br[1] == 1 and br[np.argmax(t > res["t_load"] + 0.5)] == 0
    s = res["summary"]
    assert s["two_law"]["loaded_offset"] > 1.0 and s["linear"]["loaded_offset"] > 1.0
    assert two[on][-1] == s["two_law"]["loaded_offset"]
    # relaxation: fast first recovery, slowing near rest -> falls to 10 % later than the linear law
    assert s["two_law"]["time_to_recover_10pct"] > s["linear"]["time_to_recover_10pct"]
    assert two[-1] < 0.1 * s["two_law"]["loaded_offset"]
    # the quasi-static cycle: creep up, relaxation down -> a hysteresis loop (linear: none)
    assert s["two_law"]["static_loop_area"] > 0.1
    assert_close(s["linear"]["static_loop_area"], 0.0, "E5 linear-law loop area", SOLVER)
    cs = res["cycle_static"]
    n = len(cs["force"])
    up, down = np.array(cs["offset_two_law"][: n // 2]), np.array(cs["offset_two_law"][n // 2 + 1:][::-1])
    assert np.all(down[1:] >= up[1:] - 1e-9)  # unloading offsets at or beyond loading ones
    assert_close(cs["offset_two_law"][-1], 0.0, "E5 offset at the end of the cycle", SOLVER)
    e5.plot(res, tmp_path / "e5.png")
    with Image.open(tmp_path / "e5.png") as img:
        assert img.format == "PNG"
