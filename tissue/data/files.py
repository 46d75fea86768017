"""The file helpers under the name the app imports: everything is :mod:`tissue.files`."""

from tissue.files import (
    atomic_output,
    file_kind,
    finite_json,
    read_file_bytes,
    read_file_text,
    read_npy,
    write_file_bytes,
    write_file_text,
)

__all__ = ["atomic_output", "file_kind", "finite_json", "read_file_bytes", "read_file_text",
           "read_npy", "write_file_bytes", "write_file_text"]
