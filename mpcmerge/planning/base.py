"""What a planner sees and returns, and the planner protocol."""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Protocol, TypeAlias, runtime_checkable

import numpy as np

from mpcmerge.exceptions import ConfigError
from mpcmerge.prediction.base import Prediction
from mpcmerge.road import Road

__all__ = [
    "DEFAULT_WIDTH_M",
    "MAX_ACCEL_MPS2",
    "MAX_LATERAL_OFFSET_M",
    "MAX_SPEED_MPS",
    "ClampedInputWarning",
    "DrivingState",
    "Observation",
    "PlanResult",
    "PlanStatus",
    "Planner",
    "Predictions",
    "SurroundingVehicle",
    "VehicleState",
]


MAX_SPEED_MPS = 90.0
"""Largest speed magnitude a planner accepts [m/s] (324 km/h; the track schema's plausibility bound,
:data:`mpcmerge.data.schema.MAX_PLAUSIBLE_SPEED_MPS`): a larger one is a unit error (km/h, ft/s)."""
MAX_ACCEL_MPS2 = 50.0
"""Largest ego acceleration magnitude a planner accepts at all [m/s^2] (5 g): a larger one is a
sensor or unit error, not a measurement to clamp (:func:`~mpcmerge.planning.scene.check_observation`)."""
MAX_LATERAL_OFFSET_M = 1000.0
"""Largest lateral offset magnitude of a perceived vehicle or a lane boundary [m]: no road's cross
section is a kilometre wide; a larger offset is a frame or unit error."""


class ClampedInputWarning(RuntimeWarning):
    """An observation's ego acceleration was clamped into the actuator limits.

    Issued once per planner; every such step has ``PlanResult.ego_accel_clamped``.
    """


class DrivingState(StrEnum):
    """The paper's four driving states of the ADS (§4.4, Fig. 6)."""

    CRUISE = "cruise"
    FOLLOW = "follow"
    RTA = "rta"
    """Real-time avoidance: the HDV is already in the unsafe zone."""
    AIA = "aia"
    """Avoidance in advance: the prediction shows the HDV merging into the unsafe zone."""


class PlanStatus(StrEnum):
    """Outcome of one planning step."""

    OK = "ok"
    """The planner's own law or QP solved; the command is its result."""
    INACCURATE = "inaccurate"
    """OSQP reported 'solved inaccurate'; the solution passed the planner's own feasibility check."""
    FALLBACK = "fallback"
    """No solution passed the planner's check in time; the command is a fallback
    (:attr:`PlanResult.fallback` says which: the last plan shifted, comfort or maximum braking)."""


@dataclass(frozen=True)
class VehicleState:
    """Longitudinal state of a vehicle."""

    s_m: float
    """Longitudinal station of the centre [m]."""
    v_mps: float
    """Longitudinal speed [m/s]."""
    a_mps2: float = 0.0
    """Longitudinal acceleration [m/s^2]."""

    def __post_init__(self) -> None:
        for name in ("s_m", "v_mps", "a_mps2"):
            value = getattr(self, name)
            if not math.isfinite(value):  # math: this runs for every perceived vehicle every step
                raise ConfigError(f"VehicleState.{name} must be finite, got {value!r}")


DEFAULT_WIDTH_M = 1.8
"""Width of a perceived vehicle whose width is not known [m] (a passenger car)."""


@dataclass(frozen=True)
class SurroundingVehicle:
    """A vehicle the ADS perceives: a merging HDV, a leader, a follower or any other vehicle."""

    vehicle_id: int
    """Identifier."""
    state: VehicleState
    """Its longitudinal state."""
    d_m: float
    """Lateral offset of its centre [m] (positive to the left)."""
    length_m: float
    """Its length [m]."""
    in_ego_lane: bool
    """Whether its centre is in the ADS's lane (for a merging vehicle: the merge happened)."""
    width_m: float = DEFAULT_WIDTH_M
    """Its width [m]. A vehicle whose centre lies left of the ADS's lane but whose body reaches
    into it counts as in the lane (docs/planning.md, "Scenes"); :data:`DEFAULT_WIDTH_M` (a
    passenger car) unless the sensor or the data tell."""
    lane_id: int | None = None
    """The lane its centre is in (:meth:`mpcmerge.road.Road.lane_at`; ``None``: not known, or off
    the road). Informative: with ``Observation.road`` the planners decide lane membership from the
    road's geometry and the vehicle's body."""
    lane_offset_m: float | None = None
    """Offset of its centre from its lane's centre [m] (positive to the left; ``None``: not known)."""

    def __post_init__(self) -> None:
        # math on scalars: this runs for every perceived vehicle every step
        w, length, d = self.width_m, self.length_m, self.d_m
        if not (math.isfinite(w) and w >= 0.0):
            raise ConfigError(f"SurroundingVehicle.width_m must be finite and >= 0, got {w!r}")
        if not (math.isfinite(length) and length >= 0.0):
            raise ConfigError(
                f"SurroundingVehicle.length_m of vehicle {self.vehicle_id!r} must be finite and >= 0, "
                f"got {length!r}"
            )
        if not (math.isfinite(d) and abs(d) <= MAX_LATERAL_OFFSET_M):
            raise ConfigError(
                f"SurroundingVehicle.d_m of vehicle {self.vehicle_id!r} must be finite with "
                f"|d_m| <= {MAX_LATERAL_OFFSET_M:g} m, got {d!r}"
            )
        off = self.lane_offset_m
        if off is not None and not (math.isfinite(off) and abs(off) <= MAX_LATERAL_OFFSET_M):
            raise ConfigError(
                f"SurroundingVehicle.lane_offset_m of vehicle {self.vehicle_id!r} must be finite with "
                f"|offset| <= {MAX_LATERAL_OFFSET_M:g} m or None, got {off!r}"
            )


@dataclass(frozen=True)
class Observation:
    """Everything a planner receives at one control step: the ADS and the scene around it.

    Which perceived vehicles count (docs/planning.md, "Scenes"): those ahead in the ADS's lane
    (leaders), those predicted to enter it within t_p not wholly behind the ADS (mergers), the
    nearest one behind in the lane (the follower); the rest are kept for the metrics only.

    What the types check when an observation is made (each :class:`ConfigError` names the field):
    finite numbers everywhere (``lane_left_boundary_d_m`` may be ``inf``), lengths and widths
    ``>= 0``, lateral offsets and lane boundaries within :data:`MAX_LATERAL_OFFSET_M`, unique ids.
    What the planners check on top, every step, against their limits
    (:func:`~mpcmerge.planning.scene.check_observation`): speeds, and the ego acceleration (clamped
    into the actuator limits, see there).

    Raises
    ------
    ConfigError
        If two perceived vehicles have the same id (the message names it), or a field is out of
        the range above.
    """

    t_s: float
    """Current time [s]."""
    ego: VehicleState
    """The ADS's own state."""
    others: tuple[SurroundingVehicle, ...] = ()
    """Every perceived vehicle (none, one or many), ids unique. A single :class:`Prediction` given
    to ``plan`` is the forecast of the first one."""
    ego_length_m: float = 4.6
    """The ADS's length [m]."""
    lane_boundary_d_m: float = 0.0
    """Lateral position of the right boundary of the ADS's lane [m] (the merge boundary)."""
    lane_left_boundary_d_m: float = float("inf")
    """Lateral position of the left boundary of the ADS's lane [m]: a forecast entering the band
    ``[lane_boundary_d_m, lane_left_boundary_d_m)`` enters the lane. ``inf`` (the default, the
    two-body replay): everything left of the right boundary is the ADS's lane."""
    road: Road | None = None
    """The road (:class:`~mpcmerge.road.Road`, optional). With it, the ADS's lane is
    ``ego_lane_id``'s strip of the road, not the band of the two boundaries above: a vehicle is
    in the lane when its body reaches into that strip from either side, and a forecast enters
    the lane at its first step whose body does (docs/planning.md, "Scenes")."""
    ego_lane_id: int | None = None
    """The ADS's lane in ``road`` (needed with a road, and only with one)."""

    def __post_init__(self) -> None:
        t, length = self.t_s, self.ego_length_m
        if not math.isfinite(t):
            raise ConfigError(f"Observation.t_s must be finite, got {t!r}")
        if not (math.isfinite(length) and length >= 0.0):
            raise ConfigError(f"Observation.ego_length_m must be finite and >= 0, got {length!r}")
        right, left = self.lane_boundary_d_m, self.lane_left_boundary_d_m
        if not (math.isfinite(right) and abs(right) <= MAX_LATERAL_OFFSET_M):
            raise ConfigError(
                f"Observation.lane_boundary_d_m must be finite with |d| <= {MAX_LATERAL_OFFSET_M:g} m, "
                f"got {right!r}"
            )
        if not (left == math.inf or abs(left) <= MAX_LATERAL_OFFSET_M):
            raise ConfigError(
                f"Observation.lane_left_boundary_d_m must be inf or finite with |d| <= "
                f"{MAX_LATERAL_OFFSET_M:g} m, got {left!r}"
            )
        if len(self.others) > 1:
            ids = [o.vehicle_id for o in self.others]
            if len(set(ids)) != len(ids):
                dup = next(i for i, n in Counter(ids).items() if n > 1)
                raise ConfigError(
                    f"Observation.others: vehicle id {dup} appears {ids.count(dup)} times; "
                    "every perceived vehicle needs its own id"
                )
        if self.road is not None:
            if not isinstance(self.road, Road):
                raise ConfigError(f"Observation.road must be a Road or None, got {type(self.road).__name__}")
            if self.ego_lane_id is None or self.ego_lane_id not in self.road.lane_ids:
                raise ConfigError(
                    f"Observation.ego_lane_id must name a lane of Observation.road (lanes "
                    f"{self.road.lane_ids}), got {self.ego_lane_id!r}"
                )
        elif self.ego_lane_id is not None:
            raise ConfigError(
                f"Observation.ego_lane_id={self.ego_lane_id!r} needs Observation.road (the lanes it names)"
            )
        if not self.lane_left_boundary_d_m > self.lane_boundary_d_m:
            raise ConfigError(
                f"Observation.lane_left_boundary_d_m={self.lane_left_boundary_d_m!r} must lie left of "
                f"(be greater than) lane_boundary_d_m={self.lane_boundary_d_m!r}"
            )

    @property
    def hdv(self) -> SurroundingVehicle | None:
        """The first perceived vehicle (``None`` when there is none).

        A single ``Prediction`` given to ``plan`` is for it (in the two-body replay, the HDV).
        """
        return self.others[0] if self.others else None

    def in_lane_band(self, d_m: np.ndarray | float) -> np.ndarray:
        """Whether lateral positions ``d_m`` lie in the ADS's lane (``[right, left)``)."""
        d = np.asarray(d_m, dtype=float)
        return (d >= self.lane_boundary_d_m) & (d < self.lane_left_boundary_d_m)


Predictions: TypeAlias = Prediction | Mapping[int, Prediction] | None
"""What ``plan`` takes: one forecast per vehicle id, a single forecast (for ``others[0]``), or
``None`` (no predictor: every vehicle at constant speed)."""


@dataclass(frozen=True)
class PlanResult:
    """The outcome of one planning step."""

    accel_mps2: float
    """Commanded acceleration for the next control interval [m/s^2]; always finite and within
    the planner's actuator limits."""
    state: DrivingState
    """The driving state the step was planned in."""
    status: PlanStatus
    """Whether the command comes from the planner's law, or from the fallback."""
    solve_time_s: float
    """Wall time of the solve [s]: the QP update and solve for the MPC, the law for the rule planner."""
    step_time_s: float = 0.0
    """Wall time of the whole planning step, data assembly included [s]."""
    planned_s_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """Planned positions over the horizon [m] (empty for the rule planner)."""
    planned_v_mps: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """Planned speeds over the horizon [m/s]."""
    v_ref_mps: float = float("nan")
    """Reference speed of the step (the rule planner's v_ADS(t) of eqs. 14, 17–19)."""
    iterations: int = 0
    """Solver iterations (0 for the rule planner)."""
    braking_escalated: bool = False
    """The MPC solved this step with the maximum-braking bounds although the state is not RTA
    (comfort braking could not keep the headway; see ``SafetyConfig.escalate_slack_m``)."""
    critical_vehicle_id: int | None = None
    """The vehicle whose own state is the scene's (the most severe); ``None`` when the scene
    cruises."""
    vehicle_states: Mapping[int, DrivingState] = field(default_factory=dict)
    """The driving state of each leader and merger, by vehicle id (the scene's state is the most
    severe: RTA > AIA > FOLLOW > CRUISE)."""
    rear_limited: bool = False
    """Maximum braking was not used although the state (RTA) or an escalation called for it: a
    follower is close behind and braking at comfort limits still avoids the vehicle ahead
    (the close-follower rule, ``SafetyConfig.rear_ttc_s``)."""
    branches: int = 1
    """How many futures the step planned for: 1, or the contingency MPC's nominal branch plus
    its contingency branches (:class:`~mpcmerge.planning.contingency.ContingencyMPCPlanner`)."""
    binding_branch: int = 0
    """The branch that binds the shared first input: 0 (the nominal future) unless a
    contingency branch pulls the command below the nominal's own choice
    (:class:`~mpcmerge.planning.contingency.ContingencyMPCPlanner`)."""
    branch_states: tuple[DrivingState, ...] = ()
    """Each contingency branch's driving state (``state`` is the nominal branch's)."""
    fallback: str = ""
    """With ``status`` FALLBACK, where the command came from: ``"previous plan"`` (the last
    solved plan shifted to now, which still keeps the step's bounds), ``"comfort braking"`` (it
    keeps the headway) or ``"maximum braking"``; ``""`` otherwise."""
    fallback_cause: str = ""
    """With ``status`` FALLBACK, why no solution was used: the step's deadline reached (after how
    many iterations), the QP infeasible, a solver status, or solutions that failed the planner's
    own constraint check; ``""`` otherwise."""
    emergency: bool = False
    """The MPC recognised before solving that no plan keeps the headway (braking as hard as the
    step's bounds allow still violates it): the bounded solver solved the step at once, or, with
    ``RealTimeConfig.emergency_shortcut``, the command is that braking path without a solve (status OK,
    ``solver`` empty)."""
    solver: str = ""
    """The solver whose solution gave the command (``"osqp"``, ``"piqp"``, a qpsolvers name); ``""``
    for the rule planner, an emergency or a fallback."""
    ego_accel_clamped: bool = False
    """The observation's ego acceleration lay outside the actuator limits ``[−a_d, a_max]`` and the
    step was planned from the nearest limit (:func:`~mpcmerge.planning.scene.check_observation`;
    a :class:`ClampedInputWarning` once per planner)."""


@runtime_checkable
class Planner(Protocol):
    """One control step: observation and prediction in, :class:`PlanResult` out."""

    name: str
    """Short name used in reports (``"rule"``, ``"mpc"``)."""

    def reset(self) -> None:
        """Forget the state carried between steps (start of a new episode)."""
        ...

    def plan(self, observation: Observation, prediction: Predictions) -> PlanResult:
        """Plan one step.

        ``prediction`` is a mapping vehicle id → forecast, a single forecast (for
        ``observation.others[0]``), or ``None`` without a predictor.
        """
        ...
