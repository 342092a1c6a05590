"""The planning stage: the rule planner, the OSQP MPC and the contingency MPC, on one decision logic."""

from mpcmerge.planning.base import (
    ClampedInputWarning,
    DrivingState,
    Observation,
    Planner,
    PlanResult,
    PlanStatus,
    SurroundingVehicle,
    VehicleState,
)
from mpcmerge.planning.branches import ContingencyConfig
from mpcmerge.planning.config import DecisionConfig, RealTimeConfig, SafetyConfig, SolverConfig
from mpcmerge.planning.contingency import ContingencyMPCPlanner
from mpcmerge.planning.mpc import MPCConfig, MPCPlanner, SolverFallbackWarning
from mpcmerge.planning.nmpc import NMPCReference
from mpcmerge.planning.params import StrategyParams
from mpcmerge.planning.qp import QPWeights
from mpcmerge.planning.rule import RuleBasedPlanner

__all__ = [
    "ClampedInputWarning",
    "ContingencyConfig",
    "ContingencyMPCPlanner",
    "DecisionConfig",
    "DrivingState",
    "MPCConfig",
    "MPCPlanner",
    "NMPCReference",
    "Observation",
    "PlanResult",
    "PlanStatus",
    "Planner",
    "QPWeights",
    "RealTimeConfig",
    "RuleBasedPlanner",
    "SafetyConfig",
    "SolverConfig",
    "SolverFallbackWarning",
    "StrategyParams",
    "SurroundingVehicle",
    "VehicleState",
]
