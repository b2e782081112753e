"""The batched Warp simulator: Model / State / Control, builder, solvers and the quasi-static sweep."""

from .builder import SPRING_KINDS, ModelBuilder, WorldSpec
from .energy import potential_energy
from .model import Control, Model, SimParams, State
from .solvers import SolverSemiImplicit, SolverXPBD, make_solver, stability_bound

__all__ = ["Control", "Model", "ModelBuilder", "SPRING_KINDS", "SimParams", "SolverSemiImplicit", "SolverXPBD",
           "State", "WorldSpec", "make_solver", "potential_energy", "stability_bound"]
