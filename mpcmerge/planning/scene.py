"""Scenes: every perceived vehicle, its role and its own driving state, and the scene's state.

Both planners plan against a *scene* (docs/planning.md, "Scenes"):

* **Roles.** A vehicle whose centre is in the ADS's lane is a **leader** unless it is wholly
  behind the ADS (gap below −(L + L_ADS)); the nearest such vehicle behind is the **follower**
  (rear-end risk, no headway row). So is a vehicle whose centre lies left of the lane but whose
  body reaches more than :data:`ENCROACHMENT_M` into it: a vehicle on the lane line, changing
  lanes into or out of the ADS's lane, is in the way now, whatever its forecast
  (:func:`occupies_lane`). The merge boundary on the right keeps the paper's rule: a
  ramp vehicle counts from its centre's crossing. A vehicle outside the lane with a forecast that
  enters the lane band within t_p, not wholly behind the ADS at that time, is a **merger**. Every
  other vehicle (other lanes, further followers, vehicles without a forecast that are not in the
  lane) is **other**: perceived, kept for the metrics, not planned against.
* **States.** The four-state decision (:func:`~mpcmerge.planning.situation.assess_vehicle`) runs
  for each leader and merger with that vehicle's own previous state (AIA's hysteresis). The
  scene's state is the most severe, RTA > AIA > FOLLOW > CRUISE; the vehicle that has it is the
  **critical** one (ties: the smallest gap, for AIA the smallest predicted gap at the merge).
  A cruising scene has no critical vehicle.
* **Forecasts.** ``plan`` takes a mapping vehicle id → :class:`Prediction`, one
  :class:`Prediction` (for ``others[0]``, as before scenes) or ``None``. A vehicle without a
  forecast moves at constant speed and keeps its lateral offset. A forecast that ends before a
  time asked of it (one step, or fewer steps than the planner's horizon) is extended at constant
  speed from its last step, its margin growing at :data:`EXTENSION_MARGIN_RATE_MPS` or at the
  forecast's own mean growth rate if larger (:func:`future_on`); it is never held still. Its
  lateral offset stays at its last step's, so a lane entry is looked for on its own steps only.
* **Inputs** (:func:`check_observation`, :func:`predictions_by_id`; every planner, the rule
  planner, the MPC and the contingency MPC, runs both every step). A forecast must be of a
  perceived vehicle, have a step, and start between the observation's time and
  :data:`FORECAST_MAX_LEAD_S` after it (not stale, not misaligned); a
  :class:`~mpcmerge.exceptions.ConfigError` names the vehicle and the field otherwise. Speeds
  must lie within :data:`~mpcmerge.planning.base.MAX_SPEED_MPS` (the ADS's ``>= 0``); an ego
  acceleration outside the actuator limits is clamped into them (``PlanResult.ego_accel_clamped``).
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from enum import StrEnum

import numpy as np

from mpcmerge.exceptions import ConfigError
from mpcmerge.planning.base import (
    MAX_ACCEL_MPS2,
    MAX_SPEED_MPS,
    ClampedInputWarning,
    DrivingState,
    Observation,
    Predictions,
    SurroundingVehicle,
    VehicleState,
)
from mpcmerge.planning.params import StrategyParams
from mpcmerge.planning.situation import (
    Situation,
    assess_entry,
    assess_vehicle,
    entry_window,
    gap_m,
    lane_mask,
    probable_entry,
)
from mpcmerge.prediction.base import Prediction
from mpcmerge.road import ENCROACHMENT_M as _ROAD_ENCROACHMENT_M

__all__ = [
    "ACCEL_TOLERANCE_MPS2",
    "ENCROACHMENT_M",
    "EXTENSION_MARGIN_RATE_MPS",
    "FORECAST_MAX_LEAD_S",
    "SEVERITY",
    "TIME_TOLERANCE_S",
    "Role",
    "Scene",
    "SceneVehicle",
    "assess_scene",
    "check_observation",
    "checked_once",
    "cruise_speed_mps",
    "future_on",
    "occupies_lane",
    "predictions_by_id",
]

ENCROACHMENT_M = _ROAD_ENCROACHMENT_M
"""How far a vehicle's body must reach over the ADS's left lane line (or, with a road, over
either) to count as in the lane [m] (:func:`occupies_lane`): less is lane-keeping wander, a body
on the line, a passing car. The road's :data:`mpcmerge.road.ENCROACHMENT_M`."""

EXTENSION_MARGIN_RATE_MPS = 0.5
"""Least growth of a forecast's margin past its last step [m/s] (a speed error of 0.5 m/s)."""

FORECAST_MAX_LEAD_S = 1.0
"""Latest first forecast time after the observation's [s]. A predictor's grid starts one output
step after the last observed time (0.1 s in the closed loops, 0.2–0.5 s for slower predictors); a
forecast that starts later does not cover the near future, where the headway binds first
(:func:`predictions_by_id` raises). Between the observation and the first step :func:`future_on`
runs the first step back at its speed."""

TIME_TOLERANCE_S = 1e-6
"""Rounding allowed when a forecast's first time is compared with the observation's [s]."""

ACCEL_TOLERANCE_MPS2 = 1e-6
"""An ego acceleration this close outside the actuator limits is clamped without a flag [m/s^2]."""

SEVERITY: dict[DrivingState, int] = {
    DrivingState.CRUISE: 0,
    DrivingState.FOLLOW: 1,
    DrivingState.AIA: 2,
    DrivingState.RTA: 3,
}
"""Order of the driving states for the scene's state (the most severe wins)."""

_NO_VEHICLE = Situation(DrivingState.CRUISE, float("inf"), False, float("inf"), float("inf"))


class Role(StrEnum):
    """What a perceived vehicle is to the ADS (module docstring)."""

    LEADER = "leader"
    """Ahead in the ADS's lane (not wholly behind it)."""
    MERGER = "merger"
    """Predicted to enter the ADS's lane within t_p, not wholly behind the ADS."""
    FOLLOWER = "follower"
    """The nearest vehicle wholly behind the ADS in its lane."""
    OTHER = "other"
    """Anything else: kept for the metrics only."""


@dataclass(frozen=True)
class SceneVehicle:
    """A leader or merger with its own decision."""

    vehicle: SurroundingVehicle
    """The perceived vehicle."""
    role: Role
    """``LEADER`` or ``MERGER``."""
    situation: Situation
    """The four-state decision for this vehicle alone."""
    prediction: Prediction | None
    """Its forecast (``None``: constant speed)."""

    @property
    def key_gap_m(self) -> float:
        """The gap that orders vehicles of equal severity [m].

        The predicted gap at the merge in AIA, else the current gap.
        """
        sit = self.situation
        return sit.predicted_gap_at_merge_m if sit.state is DrivingState.AIA else sit.gap_m


@dataclass(frozen=True)
class Scene:
    """The decision of one step over every perceived vehicle."""

    state: DrivingState
    """The scene's driving state (the most severe of its vehicles')."""
    critical: SceneVehicle | None
    """The vehicle that decided the state (``None`` when the scene cruises)."""
    relevant: tuple[SceneVehicle, ...]
    """Leaders and mergers, in the order of ``Observation.others``."""
    roles: dict[int, Role] = field(default_factory=dict)
    """Every perceived vehicle's role, by id."""
    follower: SurroundingVehicle | None = None
    """The nearest vehicle wholly behind the ADS in its lane."""
    rear_gap_m: float = float("inf")
    """Bumper-to-bumper gap from the follower's front to the ADS's rear [m]."""
    rear_ttc_s: float = float("inf")
    """The follower's time to collision with the ADS at constant speeds [s] (``inf``: not closing)."""

    @property
    def situation(self) -> Situation:
        """The critical vehicle's decision (a cruising one without vehicles if none)."""
        return self.critical.situation if self.critical is not None else _NO_VEHICLE

    @property
    def critical_id(self) -> int | None:
        """Id of the critical vehicle."""
        return self.critical.vehicle.vehicle_id if self.critical is not None else None

    @property
    def vehicle_states(self) -> dict[int, DrivingState]:
        """Each leader's and merger's own state, by id."""
        return {sv.vehicle.vehicle_id: sv.situation.state for sv in self.relevant}

    @property
    def active(self) -> tuple[SceneVehicle, ...]:
        """The relevant vehicles the plan reacts to: those whose own state is not CRUISE."""
        return tuple(sv for sv in self.relevant if sv.situation.state is not DrivingState.CRUISE)


def cruise_speed_mps(observation: Observation, params: StrategyParams) -> float:
    """The speed the ADS keeps to: ``v_C``, or its lane's lower speed limit with a road [m/s]."""
    v = params.v_cruise_mps
    if observation.road is not None and observation.ego_lane_id is not None:
        lane_ids = observation.road.lane_ids
        if observation.ego_lane_id in lane_ids:
            v = min(v, observation.road.lane(observation.ego_lane_id).speed_limit_mps)
    return v


def occupies_lane(observation: Observation, vehicle: SurroundingVehicle) -> bool:
    """Whether a perceived vehicle is in the ADS's lane for the planner.

    With ``observation.road``: its body reaches more than :data:`ENCROACHMENT_M` into the ADS's
    lane strip, from the right or the left, whatever the reader's lane numbering
    (:func:`~mpcmerge.planning.situation.lane_mask`; ``in_ego_lane`` is not read). Without a road:
    its centre is in the lane (``in_ego_lane``), or its centre lies left of the lane
    (``d ≥ lane_left_boundary_d_m``) and its body reaches more than :data:`ENCROACHMENT_M` into
    it (``d − width/2 <`` the left boundary − :data:`ENCROACHMENT_M`). The right boundary is then
    the merge boundary: there a vehicle counts from its centre's crossing, the paper's lane-change
    point, and before it through its forecast (a merger).
    """
    if observation.road is not None:
        return bool(
            lane_mask(observation, vehicle, np.array([vehicle.state.s_m]), np.array([vehicle.d_m]))[0]
        )
    if vehicle.in_ego_lane:
        return True
    left = observation.lane_left_boundary_d_m
    d = vehicle.d_m
    return left <= d < left + 0.5 * vehicle.width_m - ENCROACHMENT_M


def check_observation(observation: Observation, params: StrategyParams) -> tuple[Observation, bool]:
    """The observation a planner plans from, checked against the planner's limits; clamped or not.

    What :class:`~mpcmerge.planning.base.Observation` itself checks (finite values, lengths,
    lateral offsets) holds already; this adds, every step (math on scalars, a few microseconds for
    30 vehicles):

    * the ADS's speed in ``[0, MAX_SPEED_MPS]`` (a planner does not reverse), every perceived
      vehicle's in ``[−MAX_SPEED_MPS, MAX_SPEED_MPS]``: a recorded longitudinal speed of a
      standing vehicle is noisy around 0, and a vehicle backing up is planned against as it
      moves (constant speed toward the ADS if it is ahead, the cautious reading);
    * the ADS's acceleration ``a_0`` within :data:`~mpcmerge.planning.base.MAX_ACCEL_MPS2` at all
      (larger is a sensor or unit error), and **clamped** into the actuator limits
      ``[−a_d, a_max]`` of ``params``. A measured acceleration exceeds them briefly in a closed
      loop (a bump, a road slope, SUMO's own emergency braking, a speed differentiated over one
      step) and the step must still command something; planning from the nearest limit keeps the
      command within the limits and its jerk relative to that limit. A clamp by more than
      :data:`ACCEL_TOLERANCE_MPS2` is reported (the second value; ``PlanResult.ego_accel_clamped``).

    Returns
    -------
    tuple
        The observation to plan from (``observation`` itself when nothing was clamped) and whether
        the ego acceleration was clamped.

    Raises
    ------
    ConfigError
        For a speed or acceleration outside the ranges above; the message names the field (and
        the vehicle), the value and the valid range.
    """
    ego = observation.ego
    v, a = ego.v_mps, ego.a_mps2
    if not 0.0 <= v <= MAX_SPEED_MPS:
        raise ConfigError(
            f"Observation.ego.v_mps must be in [0, {MAX_SPEED_MPS:g}] m/s (the ADS does not reverse), "
            f"got {v!r}"
        )
    for i, other in enumerate(observation.others):
        vo = other.state.v_mps
        if not -MAX_SPEED_MPS <= vo <= MAX_SPEED_MPS:
            raise ConfigError(
                f"Observation.others[{i}].state.v_mps (vehicle {other.vehicle_id!r}) must be in "
                f"[-{MAX_SPEED_MPS:g}, {MAX_SPEED_MPS:g}] m/s, got {vo!r}"
            )
    if abs(a) > MAX_ACCEL_MPS2:
        raise ConfigError(
            f"Observation.ego.a_mps2 must be within +-{MAX_ACCEL_MPS2:g} m/s^2 (a measurement, clamped "
            f"into the actuator limits [-{params.a_d_mps2:g}, {params.a_max_mps2:g}]), got {a!r}"
        )
    lo, hi = -params.a_d_mps2, params.a_max_mps2
    if lo <= a <= hi:
        return observation, False
    clamped = lo if a < lo else hi
    flagged = abs(a - clamped) > ACCEL_TOLERANCE_MPS2
    ego = VehicleState(s_m=ego.s_m, v_mps=v, a_mps2=clamped)
    return replace(observation, ego=ego), flagged


def checked_once(
    observation: Observation, params: StrategyParams, owner: str, warned: bool, *, stacklevel: int = 3
) -> tuple[Observation, bool, bool]:
    """:func:`check_observation`, and a :class:`ClampedInputWarning` the first time a planner clamps.

    ``owner`` names the planner in the message, ``warned`` says whether it has warned already.
    Returns the observation to plan from, whether it was clamped, and whether the planner has
    warned now. Every planner runs its observation through this.
    """
    obs, clamped = check_observation(observation, params)
    if clamped and not warned:
        warnings.warn(
            f"{owner}: the ego acceleration {observation.ego.a_mps2!r} m/s^2 at t={observation.t_s:.2f} s "
            f"lay outside the actuator limits [-{params.a_d_mps2:g}, {params.a_max_mps2:g}] and was "
            "clamped (counted in PlanResult.ego_accel_clamped; further clamps are not warned)",
            ClampedInputWarning,
            stacklevel=stacklevel,
        )
        warned = True
    return obs, clamped, warned


def predictions_by_id(observation: Observation, predictions: Predictions) -> dict[int, Prediction]:
    """The forecasts of a step as a mapping vehicle id → :class:`Prediction`, checked.

    A single :class:`Prediction` is the forecast of ``observation.others[0]`` (ignored when
    nothing is perceived, as before scenes); ``None`` gives no forecast.

    The rule for a forecast's times: its first time ``t_s[0]`` lies in
    ``[t − TIME_TOLERANCE_S, t + FORECAST_MAX_LEAD_S]`` of the observation's time ``t``. Earlier is
    **stale** (a forecast of an older observation: its first steps are the past); later is
    **misaligned** (the near future is not covered). How far it reaches is free: a forecast
    shorter than the planner's horizon (even one step) is extended at constant speed
    (:func:`future_on`). Its values are finite (:class:`Prediction` checks them when it is made).

    Raises
    ------
    ConfigError
        For a forecast of an id that is not in ``observation.others``, a forecast that is not a
        :class:`Prediction` or has no step, or one that is stale or misaligned (the rule above);
        the message names the vehicle and the field.
    """
    if predictions is None:
        return {}
    if isinstance(predictions, Prediction):
        if not observation.others:
            return {}
        out = {observation.others[0].vehicle_id: predictions}
    elif isinstance(predictions, Mapping):
        out = dict(predictions)
        ids = {o.vehicle_id for o in observation.others}
        unknown = [vid for vid in out if vid not in ids]
        if unknown:
            raise ConfigError(
                f"plan: a prediction for vehicle {unknown[0]!r}, which is not in Observation.others "
                f"(ids {sorted(ids)}); forecast only perceived vehicles"
            )
    else:
        raise ConfigError(
            f"plan: predictions must be a Prediction, a mapping vehicle id -> Prediction or None, "
            f"got {type(predictions).__name__}"
        )
    t_now = observation.t_s
    for vid, pred in out.items():
        if not isinstance(pred, Prediction):
            raise ConfigError(
                f"plan: the prediction for vehicle {vid!r} is a {type(pred).__name__}, not a Prediction"
            )
        if len(pred.t_s) == 0:
            raise ConfigError(
                f"plan: the prediction for vehicle {vid!r} has no step (Prediction.t_s is empty)"
            )
        first = float(pred.t_s[0])
        if first < t_now - TIME_TOLERANCE_S:
            raise ConfigError(
                f"plan: the prediction for vehicle {vid!r} is stale: its first time Prediction.t_s[0] = "
                f"{first:.3f} s lies before the observation's time {t_now:.3f} s; "
                "forecast from the latest observation"
            )
        if first > t_now + FORECAST_MAX_LEAD_S:
            raise ConfigError(
                f"plan: the prediction for vehicle {vid!r} is misaligned: its first time Prediction.t_s[0] "
                f"= {first:.3f} s lies {first - t_now:.3f} s after the observation's time {t_now:.3f} s; "
                f"it must start within {FORECAST_MAX_LEAD_S:g} s (FORECAST_MAX_LEAD_S) so that the near "
                "future is covered"
            )
    return out


def future_on(
    prediction: Prediction, t_s: np.ndarray, *, margin_rate_mps: float = EXTENSION_MARGIN_RATE_MPS
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Station, speed and station margin of a forecast at times ``t_s`` (shape ``(N,)``).

    Inside the forecast's grid: linear interpolation (as :meth:`Prediction.at`). Past its last
    step ``t_H``: constant speed, ``s = s_H + v_H (t − t_H)``, ``v = v_H``, and the margin grows,
    ``m = m_H + r (t − t_H)`` with ``r = max(margin_rate_mps, (m_H − m_1)/(t_H − t_1))``; a
    one-step forecast is its step continued at constant speed with ``r = margin_rate_mps``. Before
    the first step ``t_1`` (between the observation and a forecast that starts up to
    :data:`FORECAST_MAX_LEAD_S` later): the first step run back at its speed,
    ``s = s_1 − v_1 (t_1 − t)``, ``v = v_1``, ``m = m_1``; a vehicle is never held still.
    """
    s = np.interp(t_s, prediction.t_s, prediction.s_m)
    v = np.interp(t_s, prediction.t_s, prediction.v_mps)
    m = np.interp(t_s, prediction.t_s, prediction.s_margin_m)
    t_first = float(prediction.t_s[0])
    if t_s[0] < t_first:
        early = t_s < t_first
        s[early] = prediction.s_m[0] - prediction.v_mps[0] * (t_first - t_s[early])
    t_end = float(prediction.t_s[-1])
    if t_s[-1] > t_end:
        past = t_s > t_end
        dt = t_s[past] - t_end
        rate = margin_rate_mps
        if len(prediction.t_s) > 1:
            span = t_end - float(prediction.t_s[0])
            rate = max(rate, float(prediction.s_margin_m[-1] - prediction.s_margin_m[0]) / span)
        s[past] = prediction.s_m[-1] + prediction.v_mps[-1] * dt
        v[past] = prediction.v_mps[-1]
        m[past] = prediction.s_margin_m[-1] + rate * dt
    return s, v, m


def _entry_steps(
    observation: Observation,
    outside: list[tuple[int, SurroundingVehicle, Prediction]],
    params: StrategyParams,
    *,
    p_star: float | None,
) -> list[tuple[int, int]]:
    """For each vehicle outside the lane, the steps within t_p at which it may enter ((-1, -1): none).

    :func:`~mpcmerge.planning.situation.entry_window`. Without a road, the forecast's
    :func:`~mpcmerge.planning.situation.merge_index` for all of them at once: forecasts with as
    many steps within t_p are stacked, so a scene costs a few array operations, not a few per
    vehicle.
    """
    right, left = observation.lane_boundary_d_m, observation.lane_left_boundary_d_m
    if len(outside) == 1 or observation.road is not None:  # the road's lane: vehicle by vehicle
        return [
            entry_window(observation, vehicle, pred, params.prediction_horizon_s, p_star)
            for _, vehicle, pred in outside
        ]
    limit = observation.t_s + params.prediction_horizon_s + 1e-9
    counts = []
    for _, _, pred in outside:
        t = pred.t_s
        counts.append(len(t) if t[-1] <= limit else int(np.searchsorted(t, limit, side="right")))
    out = [(-1, -1)] * len(outside)
    groups: dict[int, list[int]] = {}
    for i, n in enumerate(counts):
        if n > 0:
            groups.setdefault(n, []).append(i)
    for n, members in groups.items():
        d = np.stack([outside[i][2].d_m[:n] for i in members])  # (vehicles, steps)
        inside = d >= right
        if left != float("inf"):
            inside &= d < left
        first = inside.argmax(axis=1)
        hit = inside[np.arange(len(members)), first]
        for i, f, h in zip(members, first.tolist(), hit.tolist(), strict=True):
            index = probable_entry(outside[i][2], n, f if h else -1, p_star)
            out[i] = (index, index)
    return out


def assess_scene(
    observation: Observation,
    predictions: Mapping[int, Prediction],
    params: StrategyParams,
    previous: Mapping[int, DrivingState],
    *,
    yield_gap_m: float = 0.0,
    go_first: bool = False,
    conflict_probability: float | None = None,
) -> Scene:
    """Roles, each relevant vehicle's state and the scene's state (module docstring).

    Parameters
    ----------
    observation
        The ADS and every perceived vehicle.
    predictions
        Checked forecasts by vehicle id (:func:`predictions_by_id`).
    params
        The four-state logic's distances and t_p.
    previous
        Each vehicle's state at the last step (AIA's hysteresis).
    yield_gap_m
        The gap a slow merger needs in front of the ADS (:func:`assess_entry`; 0: the paper's
        ``D_S`` alone, as the rule planner).
    go_first
        Leave a merge the ADS cannot yield to to the merger (:func:`assess_entry`; ``False``: the
        paper's logic, as the rule planner).
    conflict_probability
        AIA when the probability of an entry while the ADS would be too close reaches this
        (:func:`~mpcmerge.planning.situation.conflict_entry`), in place of the first step with
        ``p_merge ≥ p*`` (``None``: that rule, as the rule planner).
    """
    ego = observation.ego
    relevant: list[tuple[int, SceneVehicle]] = []  # (position in others, vehicle)
    roles: dict[int, Role] = {}
    follower: SurroundingVehicle | None = None
    follower_gap = -float("inf")
    outside: list[tuple[int, SurroundingVehicle, Prediction]] = []  # (position, vehicle, forecast)
    for pos, perceived in enumerate(observation.others):
        vehicle = perceived
        vid = vehicle.vehicle_id
        pred = predictions.get(vid)
        inside = occupies_lane(observation, vehicle)
        if inside != vehicle.in_ego_lane:
            # on the lane line: in the way now; with a road, the road decides either way
            vehicle = replace(vehicle, in_ego_lane=inside)
        if vehicle.in_ego_lane:
            gap = gap_m(vehicle.state.s_m, ego.s_m, vehicle.length_m, observation.ego_length_m)
            if gap <= -(vehicle.length_m + observation.ego_length_m):  # wholly behind in the lane
                roles[vid] = Role.OTHER
                if gap > follower_gap:  # the nearest is the follower
                    follower, follower_gap = vehicle, gap
                continue
            sit = assess_vehicle(observation, vehicle, pred, params, previous.get(vid))
            roles[vid] = Role.LEADER
            relevant.append((pos, SceneVehicle(vehicle, Role.LEADER, sit, pred)))
        elif pred is None:  # constant speed and offset: it never enters the lane
            roles[vid] = Role.OTHER
        else:
            roles[vid] = Role.OTHER  # until its forecast says otherwise
            outside.append((pos, vehicle, pred))
    n_leaders = len(relevant)
    mass = conflict_probability is not None
    entries = _entry_steps(
        observation, outside, params, p_star=None if mass else params.merge_probability_threshold
    )
    for (pos, vehicle, pred), (index, last) in zip(outside, entries, strict=True):
        if index < 0 and not (mass and pred.p_merge is not None):
            continue
        vid = vehicle.vehicle_id
        sit = assess_entry(
            observation,
            vehicle,
            pred,
            index,
            params,
            previous.get(vid),
            yield_gap_m=yield_gap_m,
            go_first=go_first,
            conflict_probability=conflict_probability,
            last=last,
        )
        if sit.t_merge_s == float("inf"):
            continue  # neither its mean nor its merge probability enters within t_p
        if sit.predicted_gap_at_merge_m > -(vehicle.length_m + observation.ego_length_m):
            roles[vid] = Role.MERGER  # not wholly behind the ADS when it enters
            relevant.append((pos, SceneVehicle(vehicle, Role.MERGER, sit, pred)))
    if len(relevant) > n_leaders:
        relevant.sort(key=lambda item: item[0])  # in the order of Observation.others
    rear_gap = rear_ttc = float("inf")
    if follower is not None:
        roles[follower.vehicle_id] = Role.FOLLOWER
        rear_gap = -follower_gap - (follower.length_m + observation.ego_length_m)
        closing = follower.state.v_mps - ego.v_mps
        rear_ttc = max(rear_gap, 0.0) / closing if closing > 0 else float("inf")
    vehicles = tuple(sv for _, sv in relevant)
    critical: SceneVehicle | None = None
    for sv in vehicles:
        if sv.situation.state is DrivingState.CRUISE:
            continue
        if critical is None:
            critical = sv
            continue
        rank, best = SEVERITY[sv.situation.state], SEVERITY[critical.situation.state]
        if rank > best or (rank == best and sv.key_gap_m < critical.key_gap_m):
            critical = sv
    state = critical.situation.state if critical is not None else DrivingState.CRUISE
    return Scene(
        state=state,
        critical=critical,
        relevant=vehicles,
        roles=roles,
        follower=follower,
        rear_gap_m=rear_gap,
        rear_ttc_s=rear_ttc,
    )
