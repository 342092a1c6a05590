"""The planning stage: the four-state rule planner and the OSQP MPC, on one decision logic."""

from mpcmerge.planning.base import (
    DrivingState,
    Observation,
    Planner,
    PlanResult,
    PlanStatus,
    SurroundingVehicle,
    VehicleState,
)
from mpcmerge.planning.mpc import MPCConfig, MPCPlanner, SolverFallbackWarning
from mpcmerge.planning.nmpc import NMPCReference
from mpcmerge.planning.params import StrategyParams
from mpcmerge.planning.qp import QPWeights
from mpcmerge.planning.rule import RuleBasedPlanner

__all__ = [
    "DrivingState",
    "MPCConfig",
    "MPCPlanner",
    "NMPCReference",
    "Observation",
    "PlanResult",
    "PlanStatus",
    "Planner",
    "QPWeights",
    "RuleBasedPlanner",
    "SolverFallbackWarning",
    "StrategyParams",
    "SurroundingVehicle",
    "VehicleState",
]
