"""User files: read with a hard byte cap, written atomically, JSON written without NaN.

The bottom layer every reader and writer uses (geometry, data, scenes, exports, reports):
it imports only :mod:`tissue.errors` and :mod:`tissue.names`.

Reading (:func:`read_file_bytes`, :func:`read_file_text`, :func:`read_npy`): the file is opened
without blocking (a FIFO with no writer does not hang the open), anything but a
regular file is refused from the open descriptor's ``fstat`` (a name swapped
after a check cannot slip through: ``/dev/zero``, a FIFO, a socket, a folder),
and at most ``limit`` bytes are read whatever ``stat`` said (a ``/proc`` file
reports size 0, a file may grow while it is read): one byte more is an error.

Writing (:func:`atomic_output`, :func:`write_file_text`, :func:`write_file_bytes`):
the content goes to a new temporary file in the target's folder, which
``os.replace`` then renames onto the target. A failed or interrupted write leaves
the old file (or none), never half a file; an existing symbolic link at the
target is replaced by the new file, its target untouched (the CLI refuses such a
link before any work, :func:`tissue_app.cli.check_file_args`; this is the
guarantee when one appears later); a hard link's other names keep the old content.

JSON (:func:`finite_json`): non-finite floats become ``null`` and their field
paths are returned, so a report with an ``inf`` is still valid JSON and says so.

Every problem is a :class:`tissue.errors.TissueError` (``error``, default
:class:`DataError`) whose message names the file.
"""

from __future__ import annotations

import contextlib
import io
import math
import os
import secrets
import stat
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from tissue.errors import DataError, TissueError
from tissue.names import MAX_DATA_FILE_BYTES

__all__ = ["atomic_output", "file_kind", "finite_json", "read_file_bytes", "read_file_text",
           "read_npy", "write_file_bytes", "write_file_text"]

#: bytes per read() call
_CHUNK = 1 << 20


def file_kind(mode: int) -> str:
    """What a ``st_mode`` is, for messages: "a folder", "a FIFO", "a character device", ..."""
    for test, name in ((stat.S_ISDIR, "a folder"), (stat.S_ISFIFO, "a FIFO (named pipe)"),
                       (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
                       (stat.S_ISSOCK, "a socket"), (stat.S_ISLNK, "a symbolic link")):
        if test(mode):
            return name
    return "a regular file" if stat.S_ISREG(mode) else "not a regular file"


def read_file_bytes(path: str | Path, what: str = "data file", limit: int = MAX_DATA_FILE_BYTES,
                    error: type[TissueError] = DataError) -> bytes:
    """The bytes of the regular file ``path``, at most ``limit`` of them.

    Raises ``error`` naming the file: not found, unreadable, not a regular file,
    or more than ``limit`` bytes (by stat, or by what a read returned)."""
    p = Path(path)
    flags = os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0) | getattr(os, "O_NOCTTY", 0)
    try:
        fd = os.open(p, flags)
    except FileNotFoundError:
        raise error(f"{p}: {what} not found") from None
    except OSError as exc:
        raise error(f"{p}: cannot read {what} ({exc.strerror or exc})") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise error(f"{p}: cannot read {what}: it is {file_kind(st.st_mode)}, not a regular "
                        f"file")
        if st.st_size > limit:
            raise error(f"{p}: {what} of {st.st_size} bytes: expected at most {limit} bytes")
        chunks, total = [], 0
        while True:
            # the first read asks for the whole file at once (one copy); then chunks
            want = st.st_size + 1 if not chunks else _CHUNK
            try:
                chunk = os.read(fd, min(want, limit + 1 - total))
            except OSError as exc:
                raise error(f"{p}: cannot read {what} ({exc.strerror or exc})") from None
            if not chunk:
                break
            chunks.append(chunk)
            total += len(chunk)
            if total > limit:  # stat said st_size; the file gave more
                raise error(f"{p}: {what} of more than {limit} bytes (stat said {st.st_size}): "
                            f"expected at most {limit} bytes")
        return b"".join(chunks)
    finally:
        os.close(fd)


def read_file_text(path: str | Path, what: str = "data file", limit: int = MAX_DATA_FILE_BYTES,
                   error: type[TissueError] = DataError, encoding: str = "utf-8") -> str:
    """:func:`read_file_bytes` decoded (``encoding``, default UTF-8; ``utf-8-sig`` drops a BOM)."""
    data = read_file_bytes(path, what, limit, error)
    try:
        return data.decode(encoding)
    except UnicodeDecodeError as exc:
        raise error(f"{path}: cannot read {what}: not UTF-8 text ({exc})") from None


@contextlib.contextmanager
def atomic_output(path: str | Path) -> Iterator[Path]:
    """Yield a new temporary path beside ``path`` (same suffix, for writers that pick the
    format from it); when the block succeeds it is synced and renamed onto ``path``, when it
    fails it is removed and the old ``path`` (if any) is untouched.

    The temporary file is created empty (``O_EXCL``: never an existing file or a link) with
    the permissions a plain ``open(path, "w")`` would give. An OSError on the way (no such
    folder, no permission, disk full, also from the writer) is a DataError naming ``path``."""
    p = Path(path).expanduser()
    tmp = p.with_name(f".{p.stem[:100]}.{secrets.token_hex(6)}.tmp{p.suffix}")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0),
                     0o666)
    except OSError as exc:
        raise DataError(f"{p}: cannot write ({exc.strerror or exc})") from None
    os.close(fd)
    try:
        yield tmp
        with open(tmp, "rb+") as fh:  # the bytes reach the disk before the name does
            os.fsync(fh.fileno())
        os.replace(tmp, p)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(exc, OSError):
            raise DataError(f"{p}: cannot write ({exc.strerror or exc})") from None
        raise


def write_file_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (:func:`atomic_output`)."""
    with atomic_output(path) as tmp:
        tmp.write_bytes(data)


def write_file_text(path: str | Path, text: str, encoding: str = "utf-8") -> None:
    """Write ``text`` to ``path`` atomically (:func:`atomic_output`)."""
    write_file_bytes(path, text.encode(encoding))


def finite_json(obj: Any, where: str = "") -> tuple[Any, list[str]]:
    """``obj`` with every non-finite float replaced by None, and the paths of those fields
    (``residual.rms``, ``points[3].max``). Dicts, lists and tuples are copied; other values
    are kept as they are."""
    bad: list[str] = []

    def clean(x: Any, at: str) -> Any:
        if isinstance(x, float) and not math.isfinite(x):
            bad.append(at or "(top level)")
            return None
        if isinstance(x, dict):
            return {k: clean(v, f"{at}.{k}" if at else str(k)) for k, v in x.items()}
        if isinstance(x, list | tuple):
            return [clean(v, f"{at}[{i}]") for i, v in enumerate(x)]
        return x

    return clean(obj, where), bad


def read_npy(path: Path, what: str = "data file",
             check_shape: Callable[[tuple[int, ...]], None] | None = None) -> np.ndarray:
    """The array of an NPY file (read-only, its dtype), read with the byte cap of
    :func:`read_file_bytes`.

    The header is parsed first: objects (pickles) are refused, ``check_shape(shape)`` may
    refuse the shape, and the data the header claims must fit in the bytes the file holds
    (else numpy would allocate the claimed array before finding out). DataError naming the
    file for every problem."""
    data = read_file_bytes(path, what)
    fh = io.BytesIO(data)
    try:
        version = np.lib.format.read_magic(fh)
        read = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                else np.lib.format.read_array_header_2_0)
        shape, fortran, dtype = read(fh)
    except (ValueError, EOFError, SyntaxError, TypeError) as exc:
        raise DataError(f"{path}: not a readable NPY file ({exc})") from None
    shape = tuple(int(d) for d in shape)
    if dtype.hasobject:
        raise DataError(f"{path}: not a readable NPY file (it holds Python objects; pickles are "
                        "refused): expected real numbers")
    if check_shape is not None:
        check_shape(shape)
    count, start = math.prod(shape), fh.tell()
    need, have = count * dtype.itemsize, len(data) - start
    if need > have:
        raise DataError(f"{path}: not a readable NPY file (its header claims shape {shape}, "
                        f"{need} bytes of data; the file holds {have})")
    try:  # a read-only view of the bytes read: no second copy
        flat = np.frombuffer(data, dtype=dtype, count=count, offset=start)
        return flat.reshape(shape, order="F" if fortran else "C")
    except ValueError as exc:
        raise DataError(f"{path}: not a readable NPY file ({exc})") from None
