import json

import numpy as np
import pytest
from PIL import Image
from tolerances import ROUNDOFF, assert_close

from tissue.data.sample import sample_sequence
from tissue.errors import ParameterError
from tissue.experiments import e6
from tissue.geometry.bernstein import collocation_matrix
from tissue.geometry.bezier import grid_bernstein_matrices, naive_surface
from tissue.geometry.operators import surface_operator


def test_run_small_result(tmp_path):
    res = e6.run(repeats=3, frames=30, resolution=16)
    json.dumps(res)  # serialisable
    for key in ("max_abs_diff", "naive_fps", "reparam_fps", "speedup", "runs"):
        assert key in res
    # data ~ 45 mm: the same shape to rounding
    assert_close(res["max_abs_diff"], 0.0, "E6 naive vs re-parameterized, mm", 50 * ROUNDOFF)
    assert_close(res["max_rel_diff"], 0.0, "E6 naive vs re-parameterized, relative", ROUNDOFF)
    assert len(res["runs"]["naive"]) == len(res["runs"]["reparam"]) == 3
    assert res["naive_fps"] == pytest.approx(np.median(res["runs"]["naive"]))
    assert res["speedup"] == pytest.approx(res["reparam_fps"] / res["naive_fps"])
    assert "synthetic" in res["data"].lower()
    out = tmp_path / "e6.png"
    e6.plot(res, out)
    with Image.open(out) as img:
        assert img.format == "PNG" and img.size[0] > 400


def test_play_functions_match_library_methods():
    m, n, r = 4, 3, 12
    frames = sample_sequence(5, m, n)
    bu, bv = grid_bernstein_matrices(m, n, r, r)
    out = np.empty((r * r, 3))
    e6.play_naive(frames, collocation_matrix(m), collocation_matrix(n), np.kron(bu, bv), out)
    assert_close(out, naive_surface(frames[-1], r, r), "E6 play_naive vs naive_surface", ROUNDOFF)
    w = surface_operator(m, n, r, r, "bezier").W
    e6.play_reparam(frames, w, out)
    assert_close(out, surface_operator(m, n, r, r, "bezier").apply(frames[-1]),
                 "E6 play_reparam vs the operator", ROUNDOFF)


def test_bad_options():
    with pytest.raises(ParameterError, match="repeats"):
        e6.run(repeats=0)
    with pytest.raises(ParameterError, match="resolution"):
        e6.run(resolution=1)


def test_summary_mentions_numbers():
    res = e6.run(repeats=1, frames=5, resolution=8)
    text = e6.summary(res)
    assert "speedup" in text and f"{res['speedup']:.2f}x" in text and "SYNTHETIC" in text
