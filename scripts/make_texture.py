#!/usr/bin/env python
"""Write the procedural tissue texture to static/tissue_texture.png (1024 x 1024).

Usage: python scripts/make_texture.py [--size 1024] [--seed 2493] [--out PATH]

Deterministic: the same size and seed give the same PNG bytes. No third-party
images are involved (see tissue/texture.py for how it is made).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from tissue.texture import TEXTURE_PATH, TEXTURE_SEED, TEXTURE_SIZE, generate_texture  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=TEXTURE_SIZE)
    parser.add_argument("--seed", type=int, default=TEXTURE_SEED)
    parser.add_argument("--out", type=Path, default=TEXTURE_PATH)
    args = parser.parse_args(argv)
    from PIL import Image

    rgb = generate_texture(args.size, args.seed)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(rgb, "RGB").save(args.out, format="PNG", optimize=True)
    print(f"wrote {args.out} ({args.size} x {args.size})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
