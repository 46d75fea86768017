import numpy as np
import pytest
from PIL import Image

from tissue import texture
from tissue.errors import DataError, ParameterError


def test_texture_path_is_repo_static():
    assert texture.TEXTURE_PATH.parent.name == "static"
    assert texture.TEXTURE_PATH.parent.parent == texture.Path(texture.__file__).resolve().parent.parent


def test_committed_texture_loads():
    assert texture.TEXTURE_PATH.is_file()
    img = texture.load_texture()
    assert img.shape == (1024, 1024, 3) and img.dtype == np.uint8


def test_generated_texture_deterministic_and_tissue_coloured():
    a = texture.generate_texture(256)
    b = texture.generate_texture(256)
    assert (a == b).all()
    assert not (a == texture.generate_texture(256, seed=1)).all()
    rgb = a.reshape(-1, 3).astype(float)
    r, g, bl = rgb.T
    assert r.mean() > 1.8 * g.mean() and r.mean() > 1.8 * bl.mean()  # reddish muscle
    fat = (r > 200) & (g > 150) & (bl < 150)  # yellow fat
    assert 0.02 < fat.mean() < 0.4
    vessel = (r < 120) & (bl > g)  # dark purple-red vessels
    assert vessel.mean() > 0.002


def test_fallback_when_file_missing(tmp_path, monkeypatch):
    monkeypatch.setattr(texture, "TEXTURE_PATH", tmp_path / "missing.png")
    monkeypatch.setattr(texture, "generate_texture", lambda: np.full((4, 4, 3), 7, np.uint8))
    assert (texture.load_texture() == 7).all()


def test_explicit_path_errors(tmp_path):
    with pytest.raises(DataError, match="not found"):
        texture.load_texture(tmp_path / "nope.png")
    (tmp_path / "bad.png").write_bytes(b"xx")
    with pytest.raises(DataError, match="bad.png: not a readable image"):
        texture.load_texture(tmp_path / "bad.png")
    Image.fromarray(np.zeros((3, 5, 3), np.uint8)).save(tmp_path / "ok.png")
    assert texture.load_texture(tmp_path / "ok.png").shape == (3, 5, 3)
    with pytest.raises(ParameterError, match="texture size"):
        texture.generate_texture(10)
