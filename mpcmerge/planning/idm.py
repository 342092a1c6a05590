"""The Intelligent Driver Model as a baseline planner (``idm``): what a user would try first.

IDM (Treiber, Hennecke and Helbing, 2000, "Congested traffic states in empirical observations and
microscopic simulations") on the nearest leader in the ADS's lane, and on every merging vehicle
projected onto the ADS's lane, whichever gives the stronger braking:

``a = a_max [1 − (v/v_0)^δ − (s*/s)^2]``, ``s* = s_0 + max(0, v T + v Δv / (2 √(a_max b)))``,

with the published desired time gap ``T`` (1.5 s), minimum gap ``s_0`` (2 m) and exponent ``δ``
(4); ``v_0`` the ADS's cruise speed (its lane's lower limit with a road),
``a_max`` its acceleration limit and ``b`` its comfortable
braking (:class:`~mpcmerge.planning.params.StrategyParams`). The command is limited to the
actuator range ``[−a_d, a_max]`` only; IDM has no jerk limit. Nothing here is tuned against the MPC.

**Mergers: the virtual vehicle.** A vehicle in a lane that merges into the ADS's lane ahead of the
ADS (``Observation.road``: its lane's ``merges_into`` is the ADS's lane and the lane ends ahead)
is mapped onto the ADS's lane at the same distance to the merge point as it has in its own lane:
in the main road's frame, at its own station. It counts as a leader when that virtual position's
rear is ahead of the ADS's front; a merger alongside or behind is left to merge behind the ADS.
This is the "virtual vehicle" mapping of the cooperative-merging literature (Uno, Sakaguchi and
Tsugawa, 1999; Rios-Torres and Malikopoulos, 2017). Without a road a merger is what the scene's
forecast-based decision calls one (:class:`~mpcmerge.planning.scene.Role` ``MERGER``).

The reported state: CRUISE when no vehicle lowers the command by more than
:data:`INTERACTION_MPS2`, RTA when the command brakes harder than the comfort limit, FOLLOW
otherwise; ``critical_vehicle_id`` is the vehicle that sets the command.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

from mpcmerge.exceptions import ConfigError
from mpcmerge.planning.base import (
    DrivingState,
    Observation,
    PlanResult,
    PlanStatus,
    Predictions,
    SurroundingVehicle,
)
from mpcmerge.planning.params import StrategyParams
from mpcmerge.planning.scene import (
    Role,
    assess_scene,
    checked_once,
    cruise_speed_mps,
    occupies_lane,
    predictions_by_id,
)
from mpcmerge.planning.situation import gap_m

__all__ = ["INTERACTION_MPS2", "IDMParams", "IDMPlanner", "idm_accel"]

INTERACTION_MPS2 = 0.1
"""A vehicle that lowers IDM's command by more than this [m/s^2] makes the state FOLLOW."""
MIN_GAP_M = 0.1
"""Gap used when a vehicle's body already overlaps the ADS's [m] (IDM's s must stay positive)."""


@dataclass(frozen=True, kw_only=True)
class IDMParams:
    """IDM's own parameters (Treiber et al. 2000); the speed and limits come from the ADS's."""

    time_gap_s: float = 1.5
    """T: desired time gap [s]."""
    min_gap_m: float = 2.0
    """s_0: gap at standstill [m]."""
    exponent: float = 4.0
    """δ: acceleration exponent."""

    def __post_init__(self) -> None:
        for name in ("time_gap_s", "min_gap_m", "exponent"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ConfigError(f"IDMParams.{name} must be positive and finite, got {value!r}")


def idm_accel(
    v: float, v_lead: float, gap: float, *, v0: float, a_max: float, b: float, idm: IDMParams
) -> float:
    """IDM's acceleration behind a leader (``gap = inf``: the free road) [m/s^2]."""
    free = 1.0 - (max(v, 0.0) / v0) ** idm.exponent
    if not math.isfinite(gap):
        return a_max * free
    s_star = idm.min_gap_m + max(0.0, v * idm.time_gap_s + v * (v - v_lead) / (2.0 * math.sqrt(a_max * b)))
    return a_max * (free - (s_star / max(gap, MIN_GAP_M)) ** 2)


class IDMPlanner:
    """IDM on the nearest leader and every projected merger (module docstring).

    Parameters
    ----------
    params
        The ADS's cruise speed and limits (``v_cruise_mps``, ``a_max_mps2``, ``a_comfort_mps2`` as
        IDM's ``b``, ``a_d_mps2``).
    dt_s
        Control interval [s] (kept for the planner protocol; IDM's law has no memory).
    idm
        IDM's own parameters.

    The inputs are checked as the other planners check them
    (:func:`~mpcmerge.planning.scene.check_observation`, :func:`~mpcmerge.planning.scene.predictions_by_id`).
    """

    name = "idm"

    def __init__(
        self, params: StrategyParams | None = None, *, dt_s: float = 0.1, idm: IDMParams | None = None
    ) -> None:
        self.params = params or StrategyParams()
        self.dt_s = float(dt_s)
        self.idm = idm or IDMParams()
        self._clamp_warned = False

    def reset(self) -> None:
        """Start a new episode (IDM keeps no state but the warning issued)."""
        self._clamp_warned = False

    def candidates(
        self, obs: Observation, predictions: Predictions
    ) -> list[tuple[SurroundingVehicle, float]]:
        """The vehicles IDM follows, with their (virtual) gaps: the nearest leader, then the mergers."""
        preds = predictions_by_id(obs, predictions)
        ego = obs.ego
        lead: tuple[SurroundingVehicle, float] | None = None
        mergers: list[tuple[SurroundingVehicle, float]] = []
        road, ego_lane = obs.road, obs.ego_lane_id
        roles = None
        if road is None:  # mergers from the forecasts, as the scene's decision finds them
            roles = assess_scene(obs, preds, self.params, {}).roles
        for vehicle in obs.others:
            gap = gap_m(vehicle.state.s_m, ego.s_m, vehicle.length_m, obs.ego_length_m)
            if gap <= -(vehicle.length_m + obs.ego_length_m):
                continue  # wholly behind the ADS
            if occupies_lane(obs, vehicle):
                if lead is None or gap < lead[1]:
                    lead = (vehicle, gap)
                continue
            if gap < 0.0:
                continue  # alongside: left to merge behind the ADS
            if road is not None and ego_lane is not None:
                lane_id = road.lane_at(vehicle.state.s_m, vehicle.d_m)
                if lane_id is None:
                    continue
                lane = road.lane(lane_id)
                if lane.merges_into == ego_lane and lane.end_s > ego.s_m:
                    mergers.append((vehicle, gap))
            elif roles is not None and roles.get(vehicle.vehicle_id) is Role.MERGER:
                mergers.append((vehicle, gap))
        return ([lead] if lead is not None else []) + mergers

    def plan(self, observation: Observation, prediction: Predictions) -> PlanResult:
        """One step of IDM (module docstring)."""
        t0 = time.perf_counter()
        p = self.params
        observation, clamped, self._clamp_warned = checked_once(
            observation, p, "IDMPlanner", self._clamp_warned
        )
        v = observation.ego.v_mps
        v0 = cruise_speed_mps(observation, p)

        def law(v_lead: float, gap: float) -> float:
            return idm_accel(v, v_lead, gap, v0=v0, a_max=p.a_max_mps2, b=p.a_comfort_mps2, idm=self.idm)

        free = law(v, math.inf)
        a_cmd, critical = free, None
        for vehicle, gap in self.candidates(observation, prediction):
            a = law(vehicle.state.v_mps, gap)
            if a < a_cmd:
                a_cmd, critical = a, vehicle
        if critical is None or free - a_cmd <= INTERACTION_MPS2:
            state = DrivingState.CRUISE
        elif a_cmd < -p.a_comfort_mps2:
            state = DrivingState.RTA
        else:
            state = DrivingState.FOLLOW
        a_cmd = min(max(a_cmd, -p.a_d_mps2), p.a_max_mps2)
        if v <= 0.0 and a_cmd < 0.0:
            a_cmd = 0.0
        elapsed = time.perf_counter() - t0
        return PlanResult(
            accel_mps2=float(a_cmd),
            state=state,
            status=PlanStatus.OK,
            solve_time_s=elapsed,
            step_time_s=elapsed,
            critical_vehicle_id=None
            if state is DrivingState.CRUISE or critical is None
            else critical.vehicle_id,
            ego_accel_clamped=clamped,
        )
