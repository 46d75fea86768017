from collections import Counter

import numpy as np
import pytest

from tissue.data.sample import FIRST_FRAME
from tissue.errors import ParameterError
from tissue.geometry.mesh import face_normals, grid_faces, grid_uv, vertex_normals
from tissue.geometry.operators import surface_operator


@pytest.mark.parametrize("r", [2, 3, 17, 256])
def test_grid_faces_shape_range_dtype(r):
    f = grid_faces(r, r)
    assert f.shape == (2 * (r - 1) ** 2, 3) and f.dtype == np.int32
    assert f.min() == 0 and f.max() == r * r - 1
    assert len({tuple(sorted(t)) for t in f.tolist()}) == len(f)  # no duplicate triangles


def test_faces_consistently_oriented():
    f = grid_faces(6, 5)
    directed = Counter((int(a), int(b)) for tri in f for a, b in zip(tri, np.roll(tri, -1), strict=True))
    # every directed edge used once; an interior edge appears once in each direction
    assert max(directed.values()) == 1
    undirected = Counter(tuple(sorted(e)) for e in directed)
    for e, count in undirected.items():
        if count == 2:
            assert (e[1], e[0]) in directed and e in directed


def test_face_normals_agree_with_su_cross_sv():
    r = 24
    op = surface_operator(3, 3, r, r)
    V = op.apply(FIRST_FRAME)
    F = grid_faces(r, r)
    fn = face_normals(V, F)
    analytic = op.normals(FIRST_FRAME)[F].mean(axis=1)
    cos = (fn * analytic).sum(1) / np.linalg.norm(fn, axis=1) / np.linalg.norm(analytic, axis=1)
    assert cos.min() > 0.99


def test_grid_uv():
    uv = grid_uv(3, 2)
    np.testing.assert_array_equal(uv, [[0, 0], [0, 1], [0.5, 0], [0.5, 1], [1, 0], [1, 1]])


def test_vertex_normals_plane_and_curved():
    r = 5
    u, v = np.meshgrid(np.linspace(0, 1, r), np.linspace(0, 1, r), indexing="ij")
    plane = np.stack([u.ravel(), v.ravel(), np.zeros(r * r)], axis=1)  # S_u = x, S_v = y
    n = vertex_normals(plane, grid_faces(r, r))
    np.testing.assert_allclose(n, np.tile([0, 0, 1.0], (r * r, 1)), atol=1e-15)
    r = 96
    op = surface_operator(3, 3, r, r)
    V = op.apply(FIRST_FRAME)
    err = np.abs(vertex_normals(V, grid_faces(r, r)) - op.normals(FIRST_FRAME)).max(1)
    err = err.reshape(r, r)
    assert err.max() < 1e-2  # one-sided at the border
    assert err[1:-1, 1:-1].max() < 1e-4


def test_bad_arguments():
    with pytest.raises(ParameterError, match="resolution ru"):
        grid_faces(1, 4)
    with pytest.raises(ParameterError, match=r"\(N, 3\)"):
        vertex_normals(np.zeros((4, 2)), np.zeros((1, 3), int))


def test_grid_vertex_normals_match_analytic_and_mesh_normals():
    from tissue.geometry.mesh import grid_vertex_normals

    r = 64
    op = surface_operator(3, 3, r, r)
    V = op.apply(FIRST_FRAME)
    g = grid_vertex_normals(V, r, r)
    np.testing.assert_allclose(np.linalg.norm(g, axis=1), 1.0, atol=1e-14)
    err = np.abs(g - op.normals(FIRST_FRAME)).max(1).reshape(r, r)
    assert err[1:-1, 1:-1].max() < 1e-4 and err.max() < 2e-2
    fv = vertex_normals(V, grid_faces(r, r)).reshape(r, r, 3)
    assert np.abs(g.reshape(r, r, 3) - fv)[1:-1, 1:-1].max() < 1e-3
    with pytest.raises(ParameterError, match=r"expected \(4096, 3\)"):
        grid_vertex_normals(V[:-1], r, r)


def test_grid_face_normals_equal_the_gathered_ones_in_face_order():
    from tissue.geometry.mesh import face_normals, grid_face_normals

    rng = np.random.default_rng(3)
    for ru, rv in ((2, 2), (5, 3), (16, 16)):
        v = rng.normal(size=(ru * rv, 3))
        np.testing.assert_array_equal(grid_face_normals(v, ru, rv),
                                      face_normals(v, grid_faces(ru, rv)))
