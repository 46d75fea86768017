"""Frame-sequence loaders and validation (SPEC 1.4).

A frame sequence is a float64 array ``(F, m, n, 3)``: F frames, each an
m x n lattice of measured surface points ``(x, y, z)`` in data units (mm for
the sample). ``[f, i, j]`` is the point in lattice row i (the u direction) and
column j (the v direction) of frame f. Requirements: F >= 1, m >= 2, n >= 2,
the same lattice size in every frame, every value finite.

File formats (:func:`load_frames` picks by suffix):

``.csv``
    A header naming the columns ``frame,i,j,x,y,z`` (any order, names
    case-insensitive, extra columns ignored), then one row per point::

        frame,i,j,x,y,z
        0,0,0,2.449,-5.161,43.124
        0,0,1,5.597,-5.083,42.853
        ...

    Rows may come in any order; blank lines and lines starting with ``#`` are
    skipped. ``frame``, ``i`` and ``j`` are integers, each numbered
    consecutively from 0 (or each from 1); the lattice size is taken from the
    largest i and j. Completeness is strict: every (frame, i, j) must appear
    exactly once.
``.npy``
    A real numeric array of shape (F, m, n, 3), or (m, n, 3) for one frame
    (loaded with ``allow_pickle=False``).
``.json``
    ``{"frames": [frame, ...]}`` (other keys ignored) or a plain list of
    frames, each frame a list of m rows, each row a list of n points
    ``[x, y, z]``; a single frame (a list of rows of points) is accepted too.

Limits (``tissue.names``), checked before the content is parsed so
peak memory stays bounded: a regular file of at most ``MAX_DATA_FILE_BYTES``
bytes (read with that hard cap, :func:`tissue.files.read_file_bytes`, so a
device, a FIFO or a file whose size ``stat`` misreports cannot take more), a
lattice of at most ``MAX_DATA_LATTICE`` points a side and ``MAX_DATA_POINTS``
points in the whole sequence (an NPY's shape is read from its header, whose data
size must match the file; CSV indices are checked row by row). A JSON file nested
deeper than the parser's recursion limit is an error like any other.

Every problem raises :class:`tissue.errors.DataError` whose message names the
file, the line / frame / point, the offending value and what was expected.
"""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path

import numpy as np

from tissue.errors import DataError
from tissue.files import read_file_bytes, read_file_text, read_npy
from tissue.names import MAX_DATA_COORDINATE, MAX_DATA_LATTICE, MAX_DATA_POINTS

__all__ = ["load_frames", "validate_frames", "CSV_COLUMNS"]

#: Required CSV columns.
CSV_COLUMNS = ("frame", "i", "j", "x", "y", "z")


def validate_frames(arr, source: str = "<array>") -> np.ndarray:
    """Check and normalise a frame sequence.

    arr : array-like (F, m, n, 3) or (m, n, 3) (one frame), real numbers, each finite and
        at most ``MAX_DATA_COORDINATE`` in magnitude.
    source : name used in error messages (a file name or "<array>").
    Returns a new (F, m, n, 3) float64 C-contiguous array. Raises DataError.
    """
    try:
        a = np.asarray(arr)
    except (TypeError, ValueError) as exc:
        raise DataError(f"{source}: not a numeric array ({exc})") from None
    if a.dtype == object:
        raise DataError(
            f"{source}: ragged or non-numeric data (object array of shape {a.shape}): "
            f"expected (frames, m, n, 3) numbers"
        )
    if a.dtype.kind not in "biuf":
        raise DataError(f"{source}: values of type {a.dtype}: expected real numbers")
    if a.ndim == 3:
        a = a[None]
    if a.ndim != 4 or a.shape[-1] != 3:
        raise DataError(
            f"{source}: array of shape {tuple(np.shape(arr))}: expected (frames, m, n, 3) "
            f"or (m, n, 3) with 3 coordinates x, y, z last"
        )
    f, m, n, _ = a.shape
    check_sequence_shape(f, m, n, source)
    out = np.array(a, dtype=np.float64, order="C")
    bad = ~np.isfinite(out)
    if bad.any():
        fi, i, j, c = np.argwhere(bad)[0]
        raise DataError(
            f"{source}: frame {fi}, point (i={i}, j={j}), {'xyz'[c]} = {out[fi, i, j, c]}: "
            f"expected a finite number"
        )
    if out.size and max(out.max(), -out.min()) > MAX_DATA_COORDINATE:  # two reductions
        fi, i, j, c = np.argwhere(np.abs(out) > MAX_DATA_COORDINATE)[0]
        raise DataError(
            f"{source}: frame {fi}, point (i={i}, j={j}), {'xyz'[c]} = {out[fi, i, j, c]:.6g}: "
            f"expected |{'xyz'[c]}| <= {MAX_DATA_COORDINATE:g} (data units)"
        )
    return out


def check_sequence_shape(f: int, m: int, n: int, source: str) -> None:
    """Raise DataError unless F >= 1 frames of an m x n lattice are within the limits."""
    if f < 1:
        raise DataError(f"{source}: 0 frames: expected at least 1 frame")
    if m < 2 or n < 2:
        raise DataError(f"{source}: lattice of {m} x {n} points: expected at least 2 x 2")
    if m > MAX_DATA_LATTICE or n > MAX_DATA_LATTICE:
        raise DataError(f"{source}: lattice of {m} x {n} points: expected at most "
                        f"{MAX_DATA_LATTICE} x {MAX_DATA_LATTICE}")
    if f * m * n > MAX_DATA_POINTS:
        raise DataError(f"{source}: {f} frames of {m} x {n} = {f * m * n} points: expected at "
                        f"most {MAX_DATA_POINTS} points in the sequence")


def load_frames(path) -> np.ndarray:
    """Load and validate a frame sequence from .csv, .npy or .json.

    path : str or Path. Returns (F, m, n, 3) float64. Raises DataError (missing
    file, unknown suffix, unparsable content, incomplete or inconsistent
    lattice, non-finite values); see the module docstring for the formats.
    """
    path = Path(path)
    if not path.exists():
        raise DataError(f"{path}: file not found")
    if not path.is_file():
        raise DataError(f"{path}: not a regular file")
    suffix = path.suffix.lower()
    loader = {".csv": _load_csv, ".npy": _load_npy, ".json": _load_json}.get(suffix)
    if loader is not None:
        try:
            return loader(path)
        except MemoryError:
            raise DataError(f"{path}: too large to load in memory") from None
        except (csv.Error, OverflowError) as exc:
            raise DataError(f"{path}: not a readable {suffix[1:].upper()} file ({exc})") from None
    raise DataError(f"{path}: unsupported file type {suffix or '(none)'!r}: expected .csv, .npy or .json")


# ----------------------------------------------------------------------------- NPY


def _load_npy(path: Path) -> np.ndarray:
    def frames_shape(shape: tuple[int, ...]) -> None:
        if len(shape) in (3, 4) and shape[-1] == 3:
            f, m, n = (1, *shape[:2]) if len(shape) == 3 else shape[:3]
            check_sequence_shape(f, m, n, str(path))

    return validate_frames(read_npy(path, check_shape=frames_shape), source=str(path))


# ----------------------------------------------------------------------------- JSON


def read_json(path: Path, what: str = "data file"):
    """The parsed JSON document of ``path`` (a regular file of at most ``MAX_DATA_FILE_BYTES``,
    :func:`read_file_text`); DataError naming the file and the line / column of a syntax error,
    or the nesting that is too deep to parse. Shared by every JSON input file."""
    text = read_file_text(path, what)
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise DataError(f"{path}: invalid JSON at line {exc.lineno}, column {exc.colno}: "
                        f"{exc.msg}") from None
    except RecursionError:
        raise DataError(f"{path}: not a readable JSON file (nested too deeply: expected the "
                        f"few levels of its schema)") from None


def _load_json(path: Path) -> np.ndarray:
    doc = read_json(path)
    if isinstance(doc, dict):
        if "frames" not in doc:
            raise DataError(
                f"{path}: JSON object without a 'frames' key (keys: {sorted(doc)[:8]}): "
                f'expected {{"frames": [[[[x, y, z], ...], ...], ...]}}'
            )
        frames = doc["frames"]
    else:
        frames = doc
    if not isinstance(frames, list):
        raise DataError(f"{path}: 'frames' is a {type(frames).__name__}: expected a list of frames")
    if not frames:
        raise DataError(f"{path}: 0 frames: expected at least 1 frame")
    # one frame given directly: [[ [x,y,z], ...], ...]
    try:
        single = _is_number(frames[0][0][0])
    except (TypeError, IndexError, KeyError):
        single = False
    if single:
        frames = [frames]
    src = str(path)
    ref = None
    out = []
    for f, frame in enumerate(frames):
        if not isinstance(frame, list) or not frame:
            raise DataError(f"{src}: frame {f} is {_describe(frame)}: expected a list of lattice rows")
        if ref is None:
            if not isinstance(frame[0], list):
                raise DataError(f"{src}: frame {f}, row 0 is {_describe(frame[0])}: expected a list of points")
            ref = (len(frame), len(frame[0]))
            if ref[0] < 2 or ref[1] < 2:
                raise DataError(f"{src}: frame {f} has a {ref[0]} x {ref[1]} lattice: expected at least 2 x 2")
        m, n = ref
        if len(frame) != m:
            raise DataError(
                f"{src}: frame {f} has {len(frame)} rows: expected {m} (the {m} x {n} lattice of frame 0)"
            )
        rows = []
        for i, row in enumerate(frame):
            if not isinstance(row, list):
                raise DataError(f"{src}: frame {f}, row {i} is {_describe(row)}: expected a list of points")
            if len(row) != n:
                raise DataError(
                    f"{src}: frame {f}, row {i} has {len(row)} points: expected {n} "
                    f"(the {m} x {n} lattice of frame 0)"
                )
            pts = []
            for j, pt in enumerate(row):
                if not isinstance(pt, list) or len(pt) != 3:
                    raise DataError(
                        f"{src}: frame {f}, point (i={i}, j={j}) is {_describe(pt)}: "
                        f"expected [x, y, z] (3 numbers)"
                    )
                for c, val in enumerate(pt):
                    if not _is_number(val):
                        raise DataError(
                            f"{src}: frame {f}, point (i={i}, j={j}), {'xyz'[c]} = {val!r}: "
                            f"expected a number"
                        )
                pts.append(pt)
            rows.append(pts)
        out.append(rows)
    return validate_frames(np.array(out, dtype=np.float64), source=src)


def _is_number(val) -> bool:
    return isinstance(val, int | float) and not isinstance(val, bool)


def _describe(val) -> str:
    if isinstance(val, list):
        return f"a list of {len(val)}"
    text = repr(val)
    return f"{type(val).__name__} {text[:40]}"


# ----------------------------------------------------------------------------- CSV


def _load_csv(path: Path) -> np.ndarray:
    data = read_file_bytes(path)
    try:  # decoded as it is parsed: no second whole copy of the text
        with io.TextIOWrapper(io.BytesIO(data), encoding="utf-8-sig", newline="") as fh:
            records = [
                (no, row)
                for no, row in enumerate(csv.reader(fh), start=1)
                if row and any(c.strip() for c in row) and not row[0].lstrip().startswith("#")
            ]
    except UnicodeDecodeError as exc:
        raise DataError(f"{path}: cannot read data file: not UTF-8 text ({exc})") from None
    del data
    src = str(path)
    if not records:
        raise DataError(f"{src}: empty file: expected a header {','.join(CSV_COLUMNS)} and rows")
    header_line, header = records[0]
    names = [c.strip().lower() for c in header]
    missing = [c for c in CSV_COLUMNS if c not in names]
    if missing:
        raise DataError(
            f"{src}: line {header_line}: header {header} lacks column(s) {', '.join(missing)}: "
            f"expected a header naming {','.join(CSV_COLUMNS)}"
        )
    dup = sorted({c for c in CSV_COLUMNS if names.count(c) > 1})
    if dup:
        raise DataError(f"{src}: line {header_line}: column(s) {', '.join(dup)} appear twice in the header")
    col = {c: names.index(c) for c in CSV_COLUMNS}
    if len(records) == 1:
        raise DataError(f"{src}: header only, no data rows: expected at least one frame of points")
    count = len(records) - 1
    idx = np.empty((count, 3), dtype=np.int64)
    xyz = np.empty((count, 3), dtype=np.float64)
    lines = np.empty(count, dtype=np.int64)
    for r, (no, row) in enumerate(records[1:]):
        if len(row) != len(header):
            raise DataError(
                f"{src}: line {no}: {len(row)} values, expected {len(header)} ({','.join(header)})"
            )
        lines[r] = no
        for k, name in enumerate(("frame", "i", "j")):
            raw = row[col[name]].strip()
            try:
                val = int(raw)
            except ValueError:
                try:
                    fval = float(raw)
                except ValueError:
                    fval = math.nan
                if not (math.isfinite(fval) and fval == int(fval)):
                    raise DataError(
                        f"{src}: line {no}, column {name}: {raw!r} is not an integer index"
                    ) from None
                val = int(fval)
            if val < 0:
                raise DataError(f"{src}: line {no}, column {name}: {val} is negative: expected >= 0")
            most = MAX_DATA_POINTS if name == "frame" else MAX_DATA_LATTICE
            if val > most:
                raise DataError(f"{src}: line {no}, column {name}: {val} is too large: expected "
                                f"at most {most} (the data limits)")
            idx[r, k] = val
        for k, name in enumerate(("x", "y", "z")):
            raw = row[col[name]].strip()
            try:
                val = float(raw)
            except ValueError:
                raise DataError(f"{src}: line {no}, column {name}: {raw!r} is not a number") from None
            if not math.isfinite(val):
                raise DataError(
                    f"{src}: line {no} (frame {idx[r, 0]}, i={idx[r, 1]}, j={idx[r, 2]}), "
                    f"column {name}: {raw!r}: expected a finite number"
                )
            xyz[r, k] = val
    # index bases and sizes
    sizes, bases = [], []
    for k, name in enumerate(("frame", "i", "j")):
        lo, hi = int(idx[:, k].min()), int(idx[:, k].max())
        if lo not in (0, 1):
            row = int(np.argmin(idx[:, k]))
            raise DataError(
                f"{src}: column {name} starts at {lo} (line {lines[row]}): expected numbering from 0 (or 1)"
            )
        present = np.zeros(hi - lo + 1, dtype=bool)
        present[idx[:, k] - lo] = True
        if not present.all():
            gap = int(np.argmin(present)) + lo
            raise DataError(
                f"{src}: column {name}: no row has {name} = {gap} (values run from {lo} to {hi}): "
                f"expected consecutive numbers"
            )
        idx[:, k] -= lo
        sizes.append(hi - lo + 1)
        bases.append(lo)
    f, m, n = sizes
    check_sequence_shape(f, m, n, f"{src} (from frame, i and j)")
    flat = (idx[:, 0] * m + idx[:, 1]) * n + idx[:, 2]
    seen = np.full(f * m * n, -1, dtype=np.int64)
    order = np.argsort(flat, kind="stable")
    sorted_flat = flat[order]
    dups = np.nonzero(sorted_flat[1:] == sorted_flat[:-1])[0]
    if dups.size:
        a, b = order[dups[0]], order[dups[0] + 1]
        fr, i, j = idx[a] + bases
        raise DataError(
            f"{src}: lines {lines[a]} and {lines[b]} both give frame {fr}, i={i}, j={j}: "
            f"expected each point exactly once"
        )
    seen[flat] = np.arange(count)
    if count != f * m * n:
        hole = int(np.argmax(seen < 0))
        fr, rem = divmod(hole, m * n)
        i, j = divmod(rem, n)
        have = int(np.count_nonzero(seen[fr * m * n : (fr + 1) * m * n] >= 0))
        raise DataError(
            f"{src}: frame {fr + bases[0]} has {have} of {m * n} points: point "
            f"i={i + bases[1]}, j={j + bases[2]} is missing; expected a complete {m} x {n} "
            f"lattice in each of the {f} frames ({f * m * n} rows, found {count})"
        )
    out = np.empty((f * m * n, 3), dtype=np.float64)
    out[flat] = xyz
    return validate_frames(out.reshape(f, m, n, 3), source=src)
