"""The data files of issue 11 break 8, written small: each is refused from its header or by a
bound checked while parsing, so none of them needs the memory it claims."""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np


def png_header_only(path: Path, width: int, height: int, bit_depth: int = 8,
                    color_type: int = 0) -> Path:
    """A PNG whose header claims ``width x height`` pixels, with a tiny (truncated) IDAT: a
    reader that decodes before checking the size would allocate the whole image."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return (struct.pack(">I", len(data)) + kind + data
                + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF))

    ihdr = struct.pack(">IIBBBBB", width, height, bit_depth, color_type, 0, 0, 0)
    idat = zlib.compress(b"\0" * 1024)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat)
                     + chunk(b"IEND", b""))
    return path


def write_bad_files(d: Path) -> dict[str, Path]:
    """name -> file for every bad-file case of break 8 (in folder ``d``)."""
    d.mkdir(parents=True, exist_ok=True)
    out = {}
    p = d / "huge_index.csv"
    p.write_text("frame,i,j,x,y,z\n0,0,0,0,0,0\n0,9000000000000000000,1,1,1,1\n")
    out["huge_index.csv"] = p
    p = d / "sparse.csv"
    with open(p, "wb") as fh:  # 1 GB, sparse: no disk space used
        fh.write(b"frame,i,j,x,y,z\n")
        fh.truncate(1 << 30)
    out["sparse.csv"] = p
    p = d / "bigfield.csv"
    p.write_text("frame,i,j,x,y,z\n0,0,0," + "1" * 200_000 + ",0,0\n")  # csv.Error: field limit
    out["bigfield.csv"] = p
    out["bomb.png"] = png_header_only(d / "bomb.png", 20000, 20000, bit_depth=1)
    out["grey12k.png"] = png_header_only(d / "grey12k.png", 12000, 12000)
    p = d / "truncated.png"
    p.write_bytes(png_header_only(d / "t.png", 64, 64).read_bytes()[:40])
    out["truncated.png"] = p
    p = d / "big_lattice.npy"  # header says 1 x 1200 x 1200 x 3; only the header is written
    with open(p, "wb") as fh:
        np.lib.format.write_array_header_1_0(fh, {"descr": "<f8", "fortran_order": False,
                                                  "shape": (1, 1200, 1200, 3)})
    out["big_lattice.npy"] = p
    p = d / "truncated.npy"
    np.save(p, np.zeros((2, 8, 8, 3)))
    p.write_bytes(p.read_bytes()[:300])
    out["truncated.npy"] = p
    return out
