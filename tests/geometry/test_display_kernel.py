"""The compiled display pass (tissue.geometry.display_kernel) against the NumPy path: the
same vertices at rest and where the relief folds (halved, then flattened, corners)."""

import numpy as np
import pytest

from tissue.errors import ParameterError
from tissue.geometry.base_surface import generated_prior
from tissue.geometry.display_kernel import NUMBA_AVAILABLE, displaced_vertices
from tissue.geometry.surface import FOLD_ITERATIONS, DisplaySurface

pytestmark = pytest.mark.skipif(not NUMBA_AVAILABLE, reason="numba not importable")


def _dented(depth=4.0, width=0.6):
    u, v = np.meshgrid(np.linspace(0, 9, 16), np.linspace(0, 9, 16), indexing="ij")
    return np.stack([u, v, -depth * np.exp(-((u - 4.8) ** 2 + (v - 4.8) ** 2) / (2 * width ** 2))],
                    axis=-1)


@pytest.mark.parametrize("relief", [1.0, 20.0, 500.0])
def test_the_compiled_pass_equals_the_numpy_one(relief):
    disp = DisplaySurface(16, 16, 64, generated_prior())
    lat = _dented()
    b = disp.base_offsets * relief  # a relief this high folds over the dent
    s = disp.operator.apply(lat)
    n = disp.operator.normals(lat)
    su, sv = disp.operator.partials(lat)
    disp._offsets = b
    kept = disp.fold_free_offsets(s, n)
    reference = s + kept[:, None] * n
    got = displaced_vertices(s, su, sv, b, 64, 64, FOLD_ITERATIONS)
    assert np.abs(got - reference).max() <= 1e-12 * np.abs(reference).max()
    if relief > 1.0:  # the fold loop runs: offsets halved ...
        assert (kept != b).sum() > 100
    if relief > 100.0:  # ... and, after FOLD_ITERATIONS halvings, flattened
        assert np.count_nonzero((kept == 0) & (b != 0)) > 0


def test_evaluate_takes_the_compiled_pass_with_the_same_result():
    disp = DisplaySurface(16, 16, 64, generated_prior())
    assert disp.compiled
    lat = _dented()
    fast = disp.evaluate(lat)
    disp.compiled = False
    slow = disp.evaluate(lat)
    assert np.abs(fast - slow).max() <= 1e-12 * np.abs(slow).max()
    disp.base_enabled = False
    disp.compiled = True
    assert np.array_equal(disp.evaluate(lat), disp.operator.apply(lat))  # base off: exactly S


def test_apply_with_partials_is_apply_and_partials():
    disp = DisplaySurface(16, 16, 64, generated_prior())
    lat = _dented()
    s, su, sv = disp.operator.apply_with_partials(lat)
    pu, pv = disp.operator.partials(lat)
    assert np.array_equal(s, disp.operator.apply(lat))
    assert np.array_equal(su, pu) and np.array_equal(sv, pv)


@pytest.mark.parametrize("compiled", [True, False])
@pytest.mark.parametrize("relief", [0.0, 1.0, 20.0, 500.0])
def test_one_vertex_is_the_whole_grids_vertex(relief, compiled):
    """DisplaySurface.vertex(k) on its patch equals evaluate()[k] for every k, where the
    relief folds over the dent (halved, flattened: a patch too small would differ near the
    fold) and with the base off; a bad index is refused."""
    disp = DisplaySurface(16, 16, 64, generated_prior())
    disp.compiled = compiled
    lat = _dented()
    if relief == 0.0:
        disp.base_enabled = False
    else:
        disp._offsets = disp.base_offsets * relief
    whole = disp.evaluate(lat)
    one = np.array([disp.vertex(lat, k) for k in range(len(whole))])
    assert np.abs(one - whole).max() <= 1e-12 * np.abs(whole).max()
    if relief > 100.0:
        smooth = disp.operator.apply(lat)
        normals = disp.operator.normals(lat)
        assert np.count_nonzero(disp.fold_free_offsets(smooth, normals) != disp._offsets) > 100
    for bad in (-1, len(whole), 2.0, True):
        with pytest.raises(ParameterError, match="vertex"):
            disp.vertex(lat, bad)
