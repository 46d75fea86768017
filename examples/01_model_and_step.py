"""01 - a model and a step: the article's E2 setup from the public physics API.

The article's first measured frame (9 points, mm), corners fixed, the scene
schema's physics (structural, shear, bending, reinforcing springs + virtual body
springs), a constant force (0, 10, 20) on the centre point (index 4), integrated
with symplectic Euler until every free particle's resultant force is below 1e-6.

    python examples/01_model_and_step.py
"""

import numpy as np

from tissue.data.sample import FIRST_FRAME
from tissue.physics import Control, make_integrator, run_to_equilibrium
from tissue.physics.model import build_model
from tissue.physics.params import physics_model_params
from tissue.scene import PhysicsSpec


def main() -> dict:
    # The one user-facing physics definition; unset fields take the built-in heart's defaults.
    spec = PhysicsSpec(lattice="data", fixed="corners", global_damping=5.0)
    model = build_model(FIRST_FRAME.reshape(3, 3, 3), physics_model_params(spec))
    control = Control.point_force(model.n, 4, (0.0, 10.0, 20.0))

    # One step by hand: step(state_in, state_out, control, dt), positions (N, 3) float64.
    integrator = make_integrator("symplectic", model)
    a, b = model.initial_state(), model.initial_state()
    integrator.step(a, b, control, 1e-3)
    print(f"one step: centre moved {np.linalg.norm(b.x[4] - a.x[4]):.3e} mm")

    # Then to equilibrium (the stable step is chosen from the model's stiffness).
    res = run_to_equilibrium(model, model.initial_state(), control, "symplectic", tol=1e-6)
    moved = float(np.linalg.norm(res.state.x[4] - model.rest[4]))
    print(f"equilibrium: converged={res.converged} after {res.steps} steps, "
          f"residual {res.residual:.2e}, centre displaced {moved:.3f} mm")
    return {"converged": res.converged, "displacement": moved}


if __name__ == "__main__":
    main()
