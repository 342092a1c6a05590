"""mpcmerge: prediction-aware motion planning of an automated vehicle at a highway on-ramp merge.

Importing the package is cheap: torch, SUMO and Ray are imported only by the modules that need them.
"""

from __future__ import annotations

from mpcmerge.exceptions import CacheError, ConfigError, DataFormatError, MpcMergeError, SimulationError
from mpcmerge.types import LaneRole, Population

__version__ = "0.1.0"

# the planner API, imported on first use (``from mpcmerge import MPCPlanner`` loads OSQP then)
_LAZY = {
    "MPCConfig": "mpcmerge.planning.config",
    "SolverConfig": "mpcmerge.planning.config",
    "RealTimeConfig": "mpcmerge.planning.config",
    "DecisionConfig": "mpcmerge.planning.config",
    "SafetyConfig": "mpcmerge.planning.config",
    "MPCPlanner": "mpcmerge.planning.mpc",
    "ContingencyMPCPlanner": "mpcmerge.planning.contingency",
    "ContingencyConfig": "mpcmerge.planning.branches",
    "RuleBasedPlanner": "mpcmerge.planning.rule",
    "StrategyParams": "mpcmerge.planning.params",
    "Observation": "mpcmerge.planning.base",
    "VehicleState": "mpcmerge.planning.base",
    "SurroundingVehicle": "mpcmerge.planning.base",
    "PlanResult": "mpcmerge.planning.base",
    "DrivingState": "mpcmerge.planning.base",
    "PlanStatus": "mpcmerge.planning.base",
    "Prediction": "mpcmerge.prediction.base",
    "Predictor": "mpcmerge.prediction.base",
}

__all__ = [
    "CacheError",
    "ConfigError",
    "ContingencyConfig",
    "ContingencyMPCPlanner",
    "DataFormatError",
    "DecisionConfig",
    "DrivingState",
    "LaneRole",
    "MPCConfig",
    "MPCPlanner",
    "MpcMergeError",
    "Observation",
    "PlanResult",
    "PlanStatus",
    "Population",
    "Prediction",
    "Predictor",
    "RealTimeConfig",
    "RuleBasedPlanner",
    "SafetyConfig",
    "SimulationError",
    "SolverConfig",
    "StrategyParams",
    "SurroundingVehicle",
    "VehicleState",
    "__version__",
]


def __getattr__(name: str) -> object:
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'mpcmerge' has no attribute {name!r}")
