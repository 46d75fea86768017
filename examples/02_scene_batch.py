"""02 - a scene in batch: load a scene (TOML text), add a load, run it to equilibrium.

Scenes are the product's unit of configuration (the same schema the viewer, the
REST API and the CLI use). This builds one from text, runs it without a browser
and prints the summary `tissue run SCENE --until-equilibrium --json` prints.

    python examples/02_scene_batch.py
"""

import tempfile
from pathlib import Path

from tissue.batch import run_batch

SCENE = """
name = "example-batch"
title = "The built-in heart patch with one load"

[physics]
lattice = [12, 12]

[[loads]]
particle = 78          # row-major index i * Q + j on the 12 x 12 physics lattice
force = [0.0, 0.0, 2.0]
"""


def main() -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "example.toml"
        path.write_text(SCENE)
        out = run_batch(str(path), until_equilibrium=True, tol=1e-6, max_steps=50_000)
    print(f"{out['scene']}: converged={out['converged']} after {out['steps']} steps, "
          f"residual {out['residual']:.2e}, {out['wall_seconds']:.2f} s")
    return out


if __name__ == "__main__":
    main()
