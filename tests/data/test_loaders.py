import json

import numpy as np
import pytest

from tissue.data.loaders import load_frames, validate_frames
from tissue.data.sample import sample_sequence
from tissue.errors import DataError

FRAMES = sample_sequence(4)  # (4, 3, 3, 3)


def write_csv(path, frames, base=0, shuffle=False, extra=False):
    rows = []
    f_, m, n, _ = frames.shape
    for f in range(f_):
        for i in range(m):
            for j in range(n):
                x, y, z = frames[f, i, j].tolist()
                rows.append(f"{f + base},{i + base},{j + base},{x!r},{y!r},{z!r}"
                            + (",note" if extra else ""))
    if shuffle:
        rows = [rows[k] for k in np.random.default_rng(0).permutation(len(rows))]
    header = "frame,i,j,x,y,z" + (",comment" if extra else "")
    path.write_text("# exported for a test\n" + header + "\n" + "\n".join(rows) + "\n")
    return path


# ---------------------------------------------------------------- good files


def test_csv_round_trip_any_order_and_one_based(tmp_path):
    np.testing.assert_array_equal(load_frames(write_csv(tmp_path / "a.csv", FRAMES)), FRAMES)
    got = load_frames(write_csv(tmp_path / "b.csv", FRAMES, base=1, shuffle=True, extra=True))
    np.testing.assert_array_equal(got, FRAMES)
    p = tmp_path / "c.csv"  # columns in another order, upper case names
    p.write_text("X,Y,Z,J,I,FRAME\n" + "\n".join(
        ",".join(repr(c) for c in FRAMES[0, i, j].tolist()) + f",{j},{i},0"
        for i in range(3) for j in range(3)))
    np.testing.assert_array_equal(load_frames(p), FRAMES[:1])


def test_npy_round_trip(tmp_path):
    np.save(tmp_path / "seq.npy", FRAMES)
    np.testing.assert_array_equal(load_frames(tmp_path / "seq.npy"), FRAMES)
    np.save(tmp_path / "one.npy", FRAMES[0].astype(np.float32))
    got = load_frames(tmp_path / "one.npy")
    assert got.shape == (1, 3, 3, 3) and got.dtype == np.float64


def test_json_round_trip(tmp_path):
    (tmp_path / "a.json").write_text(json.dumps({"frames": FRAMES.tolist(), "fps": 40}))
    np.testing.assert_array_equal(load_frames(tmp_path / "a.json"), FRAMES)
    (tmp_path / "b.json").write_text(json.dumps(FRAMES.tolist()))
    np.testing.assert_array_equal(load_frames(tmp_path / "b.json"), FRAMES)
    (tmp_path / "c.json").write_text(json.dumps(FRAMES[2].tolist()))
    np.testing.assert_array_equal(load_frames(tmp_path / "c.json"), FRAMES[2:3])


def test_validate_frames_array():
    out = validate_frames(FRAMES[0].tolist())
    assert out.shape == (1, 3, 3, 3) and out.dtype == np.float64
    assert validate_frames(FRAMES) is not FRAMES


# ---------------------------------------------------------------- bad files

HEADER = "frame,i,j,x,y,z\n"


def _grid_rows(m=2, n=2, frames=1, skip=()):
    rows = []
    for f in range(frames):
        for i in range(m):
            for j in range(n):
                if (f, i, j) not in skip:
                    rows.append(f"{f},{i},{j},{i}.0,{j}.0,40.0")
    return "\n".join(rows) + "\n"


@pytest.mark.parametrize(
    "content, expected",
    [
        ("", ["empty file", "frame,i,j,x,y,z"]),
        ("frame,i,j,x,y\n0,0,0,1,2\n", ["lacks column(s) z"]),
        (HEADER, ["header only"]),
        (HEADER + "0,0,0,1,2,3\n0,0,1,1,2\n", ["line 3", "5 values, expected 6"]),
        (HEADER + "0,0,0,1,abc,3\n", ["line 2, column y", "'abc' is not a number"]),
        (HEADER + "0,0,0,1,2,nan\n", ["line 2", "column z", "'nan'", "finite"]),
        (HEADER + "0,0,0,1,2,inf\n", ["column z", "'inf'", "finite"]),
        (HEADER + "0,0.5,0,1,2,3\n", ["line 2, column i", "'0.5' is not an integer"]),
        (HEADER + "0,-1,0,1,2,3\n", ["column i", "-1 is negative"]),
        (HEADER + _grid_rows() + "0,1,1,9,9,9\n", ["lines 5 and 6", "frame 0, i=1, j=1", "exactly once"]),
        (HEADER + _grid_rows(3, 3, 2, skip={(1, 2, 1)}),
         ["frame 1 has 8 of 9 points", "i=2, j=1 is missing", "3 x 3"]),
        (HEADER + _grid_rows(2, 2, 1).replace("0,", "2,", 1), ["column frame", "no row has frame = 1"]),
        (HEADER + "5,0,0,1,2,3\n", ["column frame starts at 5", "from 0 (or 1)"]),
        (HEADER + "0,0,0,1,2,3\n0,0,1,1,2,3\n", ["lattice of 1 x 2 points", "at least 2 x 2"]),
    ],
)
def test_bad_csv(tmp_path, content, expected):
    p = tmp_path / "bad.csv"
    p.write_text(content)
    with pytest.raises(DataError) as err:
        load_frames(p)
    msg = str(err.value)
    assert str(p) in msg
    for part in expected:
        assert part in msg, msg


@pytest.mark.parametrize(
    "array, expected",
    [
        (np.zeros((4, 3)), ["shape (4, 3)", "(frames, m, n, 3)"]),
        (np.zeros((2, 3, 3, 2)), ["shape (2, 3, 3, 2)", "x, y, z"]),
        (np.zeros((0, 3, 3, 3)), ["0 frames", "at least 1 frame"]),
        (np.zeros((2, 1, 3, 3)), ["1 x 3 points", "at least 2 x 2"]),
        (np.where(np.arange(54).reshape(2, 3, 3, 3) == 40, np.nan, 1.0),
         ["frame 1, point (i=1, j=1), y = nan", "finite"]),
        (np.zeros((2, 3, 3, 3), dtype=complex), ["complex", "real numbers"]),
    ],
)
def test_bad_npy(tmp_path, array, expected):
    p = tmp_path / "bad.npy"
    np.save(p, array)
    with pytest.raises(DataError) as err:
        load_frames(p)
    msg = str(err.value)
    assert str(p) in msg
    for part in expected:
        assert part in msg, msg


def test_npy_pickle_and_garbage_refused(tmp_path):
    p = tmp_path / "obj.npy"
    np.save(p, np.array([[1, 2], [3]], dtype=object), allow_pickle=True)
    with pytest.raises(DataError, match="obj.npy: not a readable NPY file"):
        load_frames(p)
    q = tmp_path / "junk.npy"
    q.write_bytes(b"hello")
    with pytest.raises(DataError, match="junk.npy: not a readable NPY file"):
        load_frames(q)


def _frame(m=2, n=2, v=1.0):
    return [[[v, v, v] for _ in range(n)] for _ in range(m)]


@pytest.mark.parametrize(
    "text, expected",
    [
        ('{"frames": [', ["invalid JSON at line 1"]),
        ('{"points": []}', ["without a 'frames' key", "'points'"]),
        ('{"frames": 3}', ["'frames' is a int", "list of frames"]),
        ("[]", ["0 frames"]),
        (json.dumps([_frame(), _frame(3, 2)]), ["frame 1 has 3 rows", "expected 2", "2 x 2 lattice of frame 0"]),
        (json.dumps([_frame(), [[[1, 1, 1], [1, 1, 1]], [[1, 1, 1]]]]),
         ["frame 1, row 1 has 1 points", "expected 2"]),
        (json.dumps([[[[1, 1], [1, 1, 1]], [[1, 1, 1], [1, 1, 1]]]]),
         ["frame 0, point (i=0, j=0) is a list of 2", "[x, y, z]"]),
        (json.dumps([[[[1, 1, 1], [1, "a", 1]], [[1, 1, 1], [1, 1, 1]]]]),
         ["frame 0, point (i=0, j=1), y = 'a'", "expected a number"]),
        ('[[[[1, 1, 1], [1, 1, NaN]], [[1, 1, 1], [1, 1, 1]]]]',
         ["frame 0, point (i=0, j=1), z = nan", "finite"]),
        (json.dumps([[[[1, 1, 1]], [[1, 1, 1]]]]), ["2 x 1 lattice", "at least 2 x 2"]),
        (json.dumps([_frame(), 5]), ["frame 1 is int 5", "list of lattice rows"]),
    ],
)
def test_bad_json(tmp_path, text, expected):
    p = tmp_path / "bad.json"
    p.write_text(text)
    with pytest.raises(DataError) as err:
        load_frames(p)
    msg = str(err.value)
    assert str(p) in msg
    for part in expected:
        assert part in msg, msg


def test_missing_and_unknown_files(tmp_path):
    with pytest.raises(DataError, match="nope.csv: file not found"):
        load_frames(tmp_path / "nope.csv")
    (tmp_path / "data.xlsx").write_bytes(b"x")
    with pytest.raises(DataError, match=r"unsupported file type '\.xlsx'.*\.csv, \.npy or \.json"):
        load_frames(tmp_path / "data.xlsx")
    with pytest.raises(DataError, match="not a regular file"):
        load_frames(tmp_path)
