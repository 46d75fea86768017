"""Write examples/calibration/e2_measurement.json: synthetic "measurements" of the E2 setup.

The model itself, with known parameters (the E2 experiment's values: structural
k = 10, shear k = 5, bending k = 2, virtual creep h2 = 0.5), is solved to static
equilibrium under three load cases (the article's (0, 10, 20) on point 5 and two
more that load the lattice differently); 0.05 mm Gaussian noise (seed 0) is added
to every coordinate of the free particles. Run from the repository root:

    python scripts/make_calibration_example.py
"""

from __future__ import annotations

import json
import re
from pathlib import Path

from tissue.calibration.calibrate import synthetic_measurement
from tissue.scene import load_scene_file
from tissue.studies.scenes import scene_rest_lattice, scene_with

HERE = Path(__file__).resolve().parent.parent / "examples" / "calibration"
TRUTH = {"physics.structural.k": 10.0, "physics.shear.k": 5.0, "physics.bending.k": 2.0,
         "physics.virtual.creep.1": 0.5}
CASES = [[(4, (0.0, 10.0, 20.0))], [(1, (0.0, -10.0, 10.0))], [(5, (10.0, 0.0, 5.0))]]


def main() -> None:
    scene = load_scene_file(HERE / "e2.toml")
    truth = scene_with(scene, TRUTH)
    meas = synthetic_measurement(truth, scene_rest_lattice(scene), CASES, noise=0.05, seed=0,
                                 sigma=0.05, include_rest=False,
                                 measured=[1, 3, 4, 5, 7])
    meas.name = "e2-synthetic"
    meas.description = ("SYNTHETIC: the E2 model's own equilibria with structural.k = 10, "
                        "shear.k = 5, bending.k = 2, virtual.creep.1 = 0.5, plus 0.05 mm "
                        "Gaussian noise (seed 0); corners (fixed) not measured")
    doc = meas.model_dump(mode="json", exclude_none=True)
    for case in doc["cases"]:
        case["positions"] = [None if p is None else [round(c, 4) for c in p]
                             for p in case["positions"]]
    text = json.dumps(doc, indent=1)
    text = re.sub(r"\[\s+([^\[\]{}]+?)\s+\]", lambda m: "[" + " ".join(m.group(1).split()) + "]",
                  text)  # innermost lists (points, forces) on one line
    (HERE / "e2_measurement.json").write_text(text + "\n")


if __name__ == "__main__":
    main()
