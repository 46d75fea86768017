import numpy as np
import pytest
from PIL import Image

from tissue.data.sample import FIRST_FRAME, sample_sequence
from tissue.errors import DataError, ParameterError
from tissue.geometry.base_surface import BaseSurface, generated_prior
from tissue.geometry.surface import DisplaySurface


def smooth_field(u, v):
    return 0.3 * np.sin(2 * u + 0.5) * np.cos(1.5 * v) + 0.1 * u * v


def test_base_off_is_exactly_the_plain_surface():
    prior = generated_prior()
    with_base = DisplaySurface(3, 3, 48, base=prior)
    plain = DisplaySurface(3, 3, 48)
    frames = sample_sequence(5)
    with_base.base_enabled = False
    for lattice in frames:
        expected = plain.operator.apply(lattice)
        assert (with_base.evaluate(lattice) == expected).all()
        assert (plain.evaluate(lattice) == expected).all()
        assert (with_base.normals(lattice) == plain.normals(lattice)).all()
    with_base.base_enabled = True
    assert not (with_base.evaluate(frames[0]) == plain.evaluate(frames[0])).all()


def test_base_on_offsets_along_the_smooth_normal():
    prior = generated_prior()
    ds = DisplaySurface(3, 3, 40, base=prior)
    V = ds.evaluate(FIRST_FRAME)
    S = ds.operator.apply(FIRST_FRAME)
    N = ds.operator.normals(FIRST_FRAME)
    delta = V - S
    np.testing.assert_allclose((delta * N).sum(1), ds.base_offsets, atol=1e-12)
    np.testing.assert_allclose(np.cross(delta, N), 0.0, atol=1e-12)
    V2, N2 = ds.evaluate_with_normals(FIRST_FRAME)
    assert (V2 == V).all()
    np.testing.assert_allclose(np.linalg.norm(N2, axis=1), 1.0, atol=1e-12)
    assert ((N2 * N).sum(1) > 0.5).all()  # mesh normals of the detail stay on the same side


def test_enable_without_base_is_refused():
    ds = DisplaySurface(3, 3, 8)
    assert ds.base_enabled is False
    with pytest.raises(ParameterError, match="no base surface"):
        ds.base_enabled = True


def test_resampling_passes_through_grid_and_is_smooth():
    h, w = 9, 13
    gu, gv = np.linspace(0, 1, h), np.linspace(0, 1, w)
    grid = smooth_field(*np.meshgrid(gu, gv, indexing="ij"))
    b = BaseSurface(grid)
    np.testing.assert_allclose(b.offsets(gu, gv), grid, atol=1e-12)
    t = np.linspace(0.1, 0.9, 33)  # interior: cubic spline close to the smooth function
    np.testing.assert_allclose(b.offsets(t, t), smooth_field(*np.meshgrid(t, t, indexing="ij")),
                               atol=2e-3)
    assert b.offsets(t, t).shape == (33, 33)


def test_generated_prior_deterministic_vessel_like():
    from tissue.geometry.base_surface import _prior

    a = generated_prior()
    assert generated_prior() is a, "built once per process and shared"
    assert not a.heights.flags.writeable, "shared, so read-only"
    fresh = _prior.__wrapped__(128, 0.45, 0.25, 0.08, 20230214)  # built again, not from the cache
    assert fresh is not a and (fresh.heights == a.heights).all(), "the same arguments, the same field"
    assert generated_prior(relief=0.04) is not a and generated_prior(relief=0.04).amplitude != a.amplitude
    for bad in (True, 7, 64.0, "128"):
        with pytest.raises(ParameterError, match="prior resolution"):
            generated_prior(resolution=bad)
    assert 0.3 <= a.amplitude <= 0.8
    assert a.heights.max() > 0.3  # the ridge
    row = a.heights[64]
    assert (row > 0.2).sum() < 0.4 * row.size  # a narrow ridge, not a plateau
    # The ridges follow the texture's vessels: high on a main vessel's centre line,
    # only fine relief far from every vessel.
    from scipy.spatial import cKDTree

    from tissue.texture import vessel_centrelines

    lines = vessel_centrelines()
    main = next(uv for uv, _r, level in lines if level == 0)
    inside = main[(main > 0.1).all(axis=1) & (main < 0.9).all(axis=1)]
    assert np.median(a.sample(inside[:, 0], inside[:, 1])) > 0.25
    g = np.linspace(0, 1, 128)
    grid = np.stack(np.meshgrid(g, g, indexing="ij"), axis=-1).reshape(-1, 2)
    every = np.concatenate([uv for uv, _r, _lev in lines])
    far = cKDTree(every).query(grid)[0].reshape(128, 128) > 0.2
    assert far.any() and np.abs(a.heights[far]).max() < 0.15


def test_grid_and_points_files(tmp_path):
    gu, gv = np.linspace(0, 1, 7), np.linspace(0, 1, 6)
    grid = smooth_field(*np.meshgrid(gu, gv, indexing="ij"))
    p = tmp_path / "grid.csv"
    p.write_text("\n".join(",".join(f"{x:.17g}" for x in row) for row in grid))
    np.testing.assert_allclose(BaseSurface.from_points_file(p).heights, grid, atol=1e-15)
    np.save(tmp_path / "grid.npy", grid)
    np.testing.assert_array_equal(BaseSurface.from_points_file(tmp_path / "grid.npy").heights, grid)

    rng = np.random.default_rng(3)
    uv = rng.uniform(0, 1, (300, 2))
    pts = np.c_[uv, smooth_field(uv[:, 0], uv[:, 1])]
    q = tmp_path / "points.csv"
    q.write_text("h,u,v\n" + "\n".join(f"{c},{a},{b}" for a, b, c in pts))
    b = BaseSurface.from_points_file(q, resolution=32)
    t = np.linspace(0.15, 0.85, 9)
    truth = smooth_field(*np.meshgrid(t, t, indexing="ij"))
    assert np.abs(b.offsets(t, t) - truth).max() < 0.01
    np.save(tmp_path / "points.npy", pts)
    b2 = BaseSurface.from_points_file(tmp_path / "points.npy", resolution=32)
    np.testing.assert_allclose(b2.heights, b.heights, atol=1e-9)


@pytest.mark.parametrize(
    "content, message",
    [
        ("u,v,height\n0,0,1\n", "lacks column"),
        ("u,v,h\n0,0,1\n1,0,1\n0,1,oops\n1,1,0\n", "line 4, column h: 'oops' is not a number"),
        ("u,v,h\n0,0,1\n1.5,0,1\n0,1,0\n1,1,0\n", "line 3: u = 1.5: expected a value in [0, 1]"),
        ("u,v,h\n0,0,1\n1,0,1\n", "2 points, expected at least 4"),
        ("u,v,h\n0,0,1\n0.5,0.5,1\n1,1,0\n0.2,0.2,0\n", "lie on a line"),
        ("u,v,h\n0,0,1\n1,0,1\n0,1,0\n1,0,3\n", "line 5: duplicate (u, v)"),
        ("u,v,h\n0,0,1\n1,0\n", "line 3: 2 values, expected 3"),
        ("1,2,3\n4,5\n", "line 2: 2 values, expected 3"),
        ("1,2\n3,nan\n", "row 1, column 1 is nan"),
        ("1,2,3\n", "shape (1, 3)"),
        ("", "empty base-surface file"),
    ],
)
def test_bad_points_files(tmp_path, content, message):
    p = tmp_path / "bad.csv"
    p.write_text(content)
    with pytest.raises(DataError) as err:
        BaseSurface.from_points_file(p)
    assert message in str(err.value)
    assert "bad.csv" in str(err.value)


def test_bad_npy_and_missing(tmp_path):
    np.save(tmp_path / "cube.npy", np.zeros((2, 2, 2)))
    with pytest.raises(DataError, match=r"cube.npy.*shape \(2, 2, 2\)"):
        BaseSurface.from_points_file(tmp_path / "cube.npy")
    with pytest.raises(DataError, match="not found"):
        BaseSurface.from_points_file(tmp_path / "nope.csv")
    (tmp_path / "x.txt.gz").write_bytes(b"")
    with pytest.raises(DataError, match="unsupported"):
        BaseSurface.from_points_file(tmp_path / "x.txt.gz")


def test_height_image_orientation_scale_and_bit_depth(tmp_path):
    w, h = 40, 30
    # grey increases to the right (image x = u); bright bar at the top rows (v = 1)
    img = np.tile(np.linspace(0, 200, w), (h, 1))
    img[:3] = 255
    Image.fromarray(img.astype(np.uint8), "L").save(tmp_path / "h8.png")
    b = BaseSurface.from_height_image(tmp_path / "h8.png", scale=0.5, zero="min")
    assert b.shape == (w, h)  # heights[u index, v index]
    assert b.heights.min() == 0.0 and abs(b.heights.max() - 0.5) < 1e-12
    assert b.heights[-1, h // 2] > b.heights[0, h // 2]  # u grows with image x
    assert b.heights[w // 2, -1] > b.heights[w // 2, 0]  # v grows up the image
    bm = BaseSurface.from_height_image(tmp_path / "h8.png", scale=0.5)
    assert abs(bm.heights.mean()) < 1e-12

    img16 = (np.tile(np.linspace(0, 65535, w), (h, 1))).astype(np.uint16)
    Image.fromarray(img16).save(tmp_path / "h16.png")
    b16 = BaseSurface.from_height_image(tmp_path / "h16.png", scale=2.0, zero="none")
    assert abs(b16.heights.max() - 2.0) < 1e-9 and b16.heights.min() == 0.0


def test_bad_height_images(tmp_path):
    (tmp_path / "junk.png").write_bytes(b"not a png")
    with pytest.raises(DataError, match="junk.png: not a readable image"):
        BaseSurface.from_height_image(tmp_path / "junk.png", scale=1.0)
    with pytest.raises(DataError, match="height image not found"):
        BaseSurface.from_height_image(tmp_path / "none.png", scale=1.0)
    Image.fromarray(np.zeros((4, 4), np.uint8)).save(tmp_path / "ok.png")
    with pytest.raises(ParameterError, match="scale"):
        BaseSurface.from_height_image(tmp_path / "ok.png", scale=0)


def test_bad_arrays():
    with pytest.raises(DataError, match="at least 2 x 2"):
        BaseSurface(np.zeros((1, 5)))
    with pytest.raises(DataError, match="row 1, column 0 is inf"):
        BaseSurface([[0, 0], [np.inf, 0]])
