import numpy as np
import pytest

from tissue.data.sample import FIRST_FRAME, sample_sequence
from tissue.errors import ParameterError
from tissue.geometry.surface import DisplaySurface


@pytest.mark.parametrize("r", [2, 64, 256])
def test_display_surface_shapes(r):
    ds = DisplaySurface(3, 3, r)
    V, N = ds.evaluate_with_normals(FIRST_FRAME)
    assert V.shape == N.shape == (r * r, 3) and V.dtype == np.float64
    assert ds.faces.shape == (2 * (r - 1) ** 2, 3)
    assert ds.uv.shape == (r * r, 2)
    # corners of the display grid are the lattice corners
    np.testing.assert_allclose(V[0], FIRST_FRAME[0, 0], atol=1e-12)
    np.testing.assert_allclose(V[-1], FIRST_FRAME[-1, -1], atol=1e-12)
    np.testing.assert_allclose(ds.uv[r * (r - 1)], [1.0, 0.0])  # vertex (a=R-1, b=0): u=1


def test_sample_normals_face_the_camera():
    # the sample lies at z ~ 40 mm in front of the camera (tilted ~35 deg): S_u x S_v -> -z
    N = DisplaySurface(3, 3, 16).normals(FIRST_FRAME)
    assert (N[:, 2] < -0.7).all()


def test_fine_lattice_uses_piecewise_and_reads_read_only():
    frames = sample_sequence(3, 10, 10)
    ds = DisplaySurface(10, 10, 32)
    assert ds.method == "piecewise"
    V = ds.evaluate(frames[1])
    assert np.isfinite(V).all() and V.shape == (1024, 3)
    with pytest.raises(ValueError):
        ds.faces[0, 0] = 1


def test_bad_arguments():
    with pytest.raises(ParameterError, match="display resolution"):
        DisplaySurface(3, 3, 1)
    with pytest.raises(ParameterError, match="BaseSurface"):
        DisplaySurface(3, 3, 8, base=np.zeros((4, 4)))
    with pytest.raises(ParameterError, match=r"expected \(3, 3, 3\)"):
        DisplaySurface(3, 3, 8).evaluate(np.zeros((4, 4, 3)))


def test_set_base_replaces_and_removes():
    from tissue.geometry.base_surface import BaseSurface

    ds = DisplaySurface(3, 3, 8)
    plain = ds.evaluate(FIRST_FRAME)
    ds.set_base(BaseSurface(np.full((4, 4), 0.5)))
    assert ds.base_enabled
    V = ds.evaluate(FIRST_FRAME)
    np.testing.assert_allclose(np.linalg.norm(V - plain, axis=1), 0.5, atol=1e-12)
    ds.set_base(None)
    assert not ds.base_enabled and (ds.evaluate(FIRST_FRAME) == plain).all()
