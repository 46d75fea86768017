"""05 - exporting: the current display surface as GLB (textured), OBJ (+MTL+PNG), PLY, STL.

    python examples/05_export.py [OUT_DIR]
"""

import sys
import tempfile
from pathlib import Path

import trimesh

from tissue.simulation import build_simulation


def main(out_dir: str | None = None) -> list[Path]:
    out = Path(out_dir or tempfile.mkdtemp(prefix="tissue-export-"))
    out.mkdir(parents=True, exist_ok=True)
    sim = build_simulation("heart")
    sim.set_playback(playing=False, frame=120)  # a frame mid-beat
    sim.set_load(136, (0.0, 0.0, 2.0))
    sim.step(200)
    written = []
    for fmt in ("glb", "obj", "ply", "stl"):
        written += sim.export(out / f"heart.{fmt}")
    for path in written:
        print(path)
    mesh = trimesh.load(out / "heart.glb", force="mesh")
    print(f"GLB: {len(mesh.vertices)} vertices, {len(mesh.faces)} faces")
    return written


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else None)
