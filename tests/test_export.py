import numpy as np
import pytest
import trimesh

from tissue.data.sample import FIRST_FRAME
from tissue.errors import DataError, ParameterError
from tissue.export import export_mesh, sample_texture
from tissue.geometry.base_surface import generated_prior
from tissue.geometry.surface import DisplaySurface

R = 24
TEX = np.zeros((32, 32, 3), np.uint8)
TEX[..., 0] = np.linspace(0, 255, 32).astype(np.uint8)[None, :]  # red grows with u (image x)
TEX[..., 1] = np.linspace(255, 0, 32).astype(np.uint8)[:, None]  # green grows with v (up)


@pytest.fixture(scope="module")
def mesh():
    ds = DisplaySurface(3, 3, R, base=generated_prior())
    V, N = ds.evaluate_with_normals(FIRST_FRAME)
    return V, ds.faces, ds.uv, N


def _reload(path):
    return trimesh.load(path, force="mesh", process=False)


@pytest.mark.parametrize("suffix", [".glb", ".obj"])
def test_textured_exports_reload_with_uvs(tmp_path, mesh, suffix):
    V, F, uv, N = mesh
    written = export_mesh(V, F, uv, TEX, tmp_path / f"surf{suffix}", normals=N)
    m = _reload(tmp_path / f"surf{suffix}")
    assert len(m.vertices) == len(V) and len(m.faces) == len(F)
    np.testing.assert_allclose(m.bounds, [V.min(0), V.max(0)], atol=1e-5)
    assert m.visual.kind == "texture"
    np.testing.assert_allclose(m.visual.uv, uv, atol=1e-6)
    if suffix == ".obj":
        names = sorted(p.name for p in written)
        assert names == ["surf.mtl", "surf.obj", "surf_texture.png"]
        assert "map_Kd surf_texture.png" in (tmp_path / "surf.mtl").read_text()
        img = m.visual.material.image
    else:
        img = m.visual.material.baseColorTexture
    assert img.size == (32, 32)


def test_ply_reloads_with_texture_colours(tmp_path, mesh):
    V, F, uv, N = mesh
    export_mesh(V, F, uv, TEX, tmp_path / "surf.ply", normals=N)
    m = _reload(tmp_path / "surf.ply")
    assert len(m.vertices) == len(V)
    np.testing.assert_allclose(m.bounds, [V.min(0), V.max(0)], atol=1e-5)
    colours = m.visual.vertex_colors[:, :3].astype(int)
    np.testing.assert_array_equal(colours, sample_texture(TEX, uv))
    # the vertex at u = 1, v = 0 is red, the one at u = 0, v = 1 is green
    assert colours[R * (R - 1), 0] > 250 and colours[R * (R - 1), 1] < 5
    assert colours[R - 1, 1] > 250 and colours[R - 1, 0] < 5


def test_stl_reloads(tmp_path, mesh):
    V, F, uv, N = mesh
    export_mesh(V, F, uv, TEX, tmp_path / "surf.stl")
    m = _reload(tmp_path / "surf.stl")
    assert len(m.faces) == len(F)
    np.testing.assert_allclose(m.bounds, [V.min(0), V.max(0)], atol=1e-4)
    assert len(np.unique(np.round(m.vertices, 4), axis=0)) == len(V)


def test_default_texture_is_the_tissue_texture(tmp_path, mesh):
    V, F, uv, _ = mesh
    export_mesh(V, F, uv, None, tmp_path / "t.glb")
    m = _reload(tmp_path / "t.glb")
    assert m.visual.material.baseColorTexture.size == (1024, 1024)


def test_export_errors(tmp_path, mesh):
    V, F, uv, _ = mesh
    with pytest.raises(ParameterError, match=r"unknown format '\.fbx'"):
        export_mesh(V, F, uv, TEX, tmp_path / "x.fbx")
    with pytest.raises(DataError, match="does not exist"):
        export_mesh(V, F, uv, TEX, tmp_path / "no" / "x.glb")
    with pytest.raises(ParameterError, match="faces: indices"):
        export_mesh(V, F + len(V), uv, TEX, tmp_path / "x.glb")
    with pytest.raises(ParameterError, match="uv: got shape"):
        export_mesh(V, F, uv[:-1], TEX, tmp_path / "x.glb")
    with pytest.raises(ParameterError, match="uint8"):
        export_mesh(V, F, uv, TEX.astype(float), tmp_path / "x.glb")
