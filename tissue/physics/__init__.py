"""The article's mass-spring model: parameters, model, forces, integrators, equilibrium.

    params        FamilyParams, VirtualParams, PhysicsParams (the model's value; physics_model_params(spec))
    laws          stiffness laws (linear, dynamic, exponential) and the virtual-spring law
    model         build_model / build_model_from_data -> Model (flat SpringSet), set_rest
    state         State (x, v, extending, t), Control (forces, DragForce)
    forces        compute_forces (THE force sum), force_jacobians, energies, residual
    integrators   make_integrator("explicit" | "symplectic" | "verlet" | "implicit", model)
    equilibrium   run_to_equilibrium (dynamic), static_solve (Newton)
    stability     critical_dt (Gershgorin / power iteration), SimulationDiverged
"""

from tissue.physics.equilibrium import EquilibriumResult, run_to_equilibrium, static_solve
from tissue.physics.forces import (
    compute_forces,
    force_jacobians,
    kinetic_energy,
    potential_energy,
    residual,
    total_momentum,
)
from tissue.physics.integrators import INTEGRATORS, Integrator, make_integrator
from tissue.physics.laws import LAWS, StiffnessLaw, get_law
from tissue.physics.model import Model, SpringSet, build_model, build_model_from_data
from tissue.physics.params import (
    FAMILY_NAMES,
    FamilyParams,
    PhysicsParams,
    VirtualParams,
    physics_model_params,
)
from tissue.physics.stability import SimulationDiverged, critical_dt, lambda_max
from tissue.physics.state import Control, DragForce, State

__all__ = [
    "FAMILY_NAMES",
    "INTEGRATORS",
    "LAWS",
    "Control",
    "DragForce",
    "EquilibriumResult",
    "FamilyParams",
    "Integrator",
    "Model",
    "PhysicsParams",
    "SimulationDiverged",
    "SpringSet",
    "State",
    "StiffnessLaw",
    "VirtualParams",
    "build_model",
    "build_model_from_data",
    "compute_forces",
    "critical_dt",
    "physics_model_params",
    "force_jacobians",
    "get_law",
    "kinetic_energy",
    "lambda_max",
    "make_integrator",
    "potential_energy",
    "residual",
    "run_to_equilibrium",
    "static_solve",
    "total_momentum",
]
