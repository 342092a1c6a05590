"""Which of the four driving states applies: the decision logic both planners share (§4.4)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from mpcmerge.planning.base import DrivingState, Observation, SurroundingVehicle
from mpcmerge.planning.model import jerk_limited_path
from mpcmerge.planning.params import StrategyParams
from mpcmerge.prediction.base import Prediction
from mpcmerge.road import ENCROACHMENT_M, Lane

__all__ = [
    "ADJACENT_M",
    "Situation",
    "assess",
    "assess_entry",
    "assess_vehicle",
    "can_yield",
    "conflict_entry",
    "entry_index",
    "entry_window",
    "gap_m",
    "lane_mask",
    "merge_index",
    "merging_lane",
    "predicted_merge_time",
    "probable_entry",
]


YIELD_STEP_S = 0.1
"""The step of :func:`can_yield`'s kinematic paths [s] (the QP's)."""

ADJACENT_M = 0.5
"""Two lanes whose strips are at most this far apart at a station lie beside each other there [m]
(:func:`entry_window`: where a vehicle can change from one to the other; lanes of a map abut
exactly, 0.5 m allows for their digitisation)."""


@dataclass(frozen=True)
class Situation:
    """The decision of one step and the quantities it was made on."""

    state: DrivingState
    """The driving state."""
    gap_m: float
    """ΔD: bumper-to-bumper distance from the ADS's front to the vehicle's rear now [m] (``inf``
    without a vehicle)."""
    merged: bool
    """Whether the vehicle's centre is in the ADS's lane."""
    t_merge_s: float
    """Time the vehicle entered (or is predicted to enter) the lane [s]; ``inf`` if not within t_p."""
    predicted_gap_at_merge_m: float
    """ΔD at ``t_merge_s`` if the ADS kept its speed (``inf`` if no merge is predicted)."""


def gap_m(s_lead: Any, s_ego: Any, length_lead: float, length_ego: float) -> Any:
    """Bumper-to-bumper gap between centres ``s_lead`` ahead and ``s_ego`` [m] (floats or arrays)."""
    return s_lead - s_ego - 0.5 * (length_lead + length_ego)


def steps_within(prediction: Prediction, t_now: float, horizon_s: float) -> int:
    """How many of the forecast's steps lie within ``horizon_s`` of ``t_now``."""
    return int(np.searchsorted(prediction.t_s, t_now + horizon_s + 1e-9, side="right"))


def predicted_merge_time(
    prediction: Prediction,
    boundary_d_m: float,
    t_now: float,
    horizon_s: float,
    left_boundary_d_m: float = float("inf"),
) -> float:
    """First predicted time within ``horizon_s`` at which the centre is in the lane (inf if none).

    The lane is ``[boundary_d_m, left_boundary_d_m)``; with the default ``inf`` everything left of
    the boundary (the two-body replay).
    """
    i = merge_index(prediction, boundary_d_m, t_now, horizon_s, left_boundary_d_m)
    return float(prediction.t_s[i]) if i >= 0 else float("inf")


def merge_index(
    prediction: Prediction,
    boundary_d_m: float,
    t_now: float,
    horizon_s: float,
    left_boundary_d_m: float = float("inf"),
    p_threshold: float | None = None,
) -> int:
    """Index of the first forecast step within ``horizon_s`` whose centre is in the lane (-1: none).

    As :func:`predicted_merge_time`; a scene runs it for every vehicle outside the lane, so it
    reads only the steps within the horizon. With ``p_threshold`` and a forecast carrying
    ``p_merge``, the first step whose merge probability reaches ``p_threshold`` counts too (the
    earlier of the two; :func:`probable_entry`).
    """
    n = steps_within(prediction, t_now, horizon_s)
    if n == 0:
        return -1
    d = prediction.d_m[:n]
    inside = d >= boundary_d_m
    if left_boundary_d_m != float("inf"):
        inside &= d < left_boundary_d_m
    i = int(inside.argmax())
    return probable_entry(prediction, n, i if inside[i] else -1, p_threshold)


def lane_mask(obs: Observation, vehicle: SurroundingVehicle, s_m: np.ndarray, d_m: np.ndarray) -> np.ndarray:
    """Which positions ``(s_m[k], d_m[k])`` of ``vehicle`` put it in the ADS's lane.

    With ``obs.road``: its body reaches more than :data:`~mpcmerge.road.ENCROACHMENT_M` into the
    ADS's lane strip (:meth:`~mpcmerge.road.Road.overlap_array`), from either side. Without: its
    centre lies in the band ``[lane_boundary_d_m, lane_left_boundary_d_m)``.
    """
    d = np.asarray(d_m, dtype=float)
    road = obs.road
    if road is not None and obs.ego_lane_id is not None:
        reach = road.overlap_array(obs.ego_lane_id, s_m, d, vehicle.length_m, vehicle.width_m)
        return reach > ENCROACHMENT_M
    inside = d >= obs.lane_boundary_d_m
    if obs.lane_left_boundary_d_m != float("inf"):
        inside &= d < obs.lane_left_boundary_d_m
    return inside


def entry_index(
    obs: Observation,
    vehicle: SurroundingVehicle,
    prediction: Prediction,
    horizon_s: float,
    p_threshold: float | None = None,
) -> int:
    """The first step of :func:`entry_window` (-1: the vehicle does not enter within ``horizon_s``)."""
    return entry_window(obs, vehicle, prediction, horizon_s, p_threshold)[0]


def entry_window(
    obs: Observation,
    vehicle: SurroundingVehicle,
    prediction: Prediction,
    horizon_s: float,
    p_threshold: float | None = None,
) -> tuple[int, int]:
    """The forecast steps ``(first, last)`` within ``horizon_s`` at which the vehicle may enter the lane.

    Without a road, or for a vehicle whose lane does not end into the ADS's: the forecast's own
    entry, :func:`merge_index` in the observation's lane (:func:`lane_mask`: the road's, or the
    band), as ``(i, i)`` (``(-1, -1)``: none). A vehicle in a lane that ends and merges into the
    ADS's lane (:func:`merging_lane`) must enter by the step its front reaches the lane's end
    (the horizon's last step if that lies beyond it), and can from the first step at which its
    lane lies beside the ADS's (their strips within :data:`ADJACENT_M` at its forecast station:
    not on a converging ramp still apart from the main road). A forecast that enters by its
    latest step is kept, ``(i, i)``. One that does not contradicts the road, and its timing says
    nothing: the vehicle may enter at any step from the first it can to its latest (a
    constant-velocity forecast of a vehicle driving straight along an acceleration lane, or
    ``lane_cv``'s of one whose lane ends beyond the horizon). The road-following forecast
    ``lane_cv`` enters by the lane's end and keeps its entry: read as "any time", it made the MPC
    crawl at 2 m/s behind the ramp's vehicles in the co-simulation on the taper network.
    """
    n = steps_within(prediction, obs.t_s, horizon_s)
    if n == 0:
        return -1, -1
    inside = lane_mask(obs, vehicle, prediction.s_m[:n], prediction.d_m[:n])
    i = int(inside.argmax())
    index = probable_entry(prediction, n, i if inside[i] else -1, p_threshold)
    lane = merging_lane(obs, vehicle)
    if lane is None:
        return index, index
    s = prediction.s_m[:n]
    reached = s + 0.5 * vehicle.length_m >= lane.end_s
    latest = int(reached.argmax()) if reached.any() else n - 1
    if 0 <= index < latest:
        return index, index
    assert obs.road is not None  # merging_lane found one
    assert obs.ego_lane_id is not None
    ego_lane = obs.road.lane(obs.ego_lane_id)
    apart = np.maximum(lane.right(s) - ego_lane.left(s), ego_lane.right(s) - lane.left(s))
    beside = apart[: latest + 1] <= ADJACENT_M
    if not beside.any():
        return index, index
    return int(beside.argmax()), n - 1


def merging_lane(obs: Observation, vehicle: SurroundingVehicle) -> Lane | None:
    """The lane of a vehicle outside the ADS's lane, if that lane ends and merges into the ADS's.

    The vehicle's lane is its ``lane_id``, else the road's lane at its centre
    (:meth:`~mpcmerge.road.Road.lane_at`). ``None`` without a road, for a vehicle on no lane or in
    the ADS's own lane, and for a lane that does not end into the ADS's
    (:attr:`~mpcmerge.road.Lane.merges_into`).
    """
    road = obs.road
    if road is None or obs.ego_lane_id is None:
        return None
    lane_id = vehicle.lane_id
    if lane_id is None or lane_id not in road.lane_ids:
        lane_id = road.lane_at(vehicle.state.s_m, vehicle.d_m)
    if lane_id is None or lane_id == obs.ego_lane_id:
        return None
    lane = road.lane(lane_id)
    return lane if lane.merges_into == obs.ego_lane_id else None


def probable_entry(prediction: Prediction, n: int, index: int, p_threshold: float | None) -> int:
    """The earlier of ``index`` (-1: none) and the first step (of ``n``) with ``p_merge >= p_threshold``.

    ``index`` unchanged without a threshold or without ``p_merge``.
    """
    pm = prediction.p_merge
    if p_threshold is None or pm is None or n <= 0:
        return index
    hit = pm[:n] >= p_threshold
    j = int(hit.argmax())
    if not hit[j]:
        return index
    return j if index < 0 else min(index, j)


def assess(
    obs: Observation,
    prediction: Prediction | None,
    params: StrategyParams,
    previous: DrivingState | None,
) -> Situation:
    """Decide the driving state for ``obs.others[0]`` (the HDV of the two-body replay).

    The one-vehicle form of :func:`assess_vehicle`, which documents the rules; no vehicle: CRUISE.
    """
    return assess_vehicle(obs, obs.hdv, prediction, params, previous)


def assess_vehicle(
    obs: Observation,
    hdv: SurroundingVehicle | None,
    prediction: Prediction | None,
    params: StrategyParams,
    previous: DrivingState | None,
) -> Situation:
    """Decide the driving state the ADS would have for one vehicle ``hdv`` (eqs. 13–19, Fig. 6).

    ``previous`` is the state the planner had for that vehicle at the last step (AIA's
    hysteresis). A scene runs this for each of its vehicles (:mod:`mpcmerge.planning.scene`).

    * No vehicle, or a vehicle wholly behind the ADS (gap below −(L_HDV + L_ADS)): CRUISE.
    * HDV in the ADS's lane: ΔD > D_C → CRUISE; D_S < ΔD ≤ D_C → FOLLOW; ΔD ≤ D_S → RTA. Avoidance
      in advance acts before the merge; an HDV that is in the lane and inside D_S needs real-time
      avoidance whatever was predicted (the paper's Scenario 2 keeps "AIA" until the gap reaches
      D_S; braking that late at AIA's comfort level is what collided in our first closed loops).
    * HDV not yet in the lane: with a prediction that puts it in the lane within ``t_p`` at a
      distance below D_S (ADS keeping its speed) and not wholly behind the ADS → AIA, which then
      holds until the merge unless that distance grows beyond D_C; otherwise CRUISE. Without a
      prediction the ADS cannot know, and cruises.

    The distances use the ADS speed of the previous step, as eqs. 13, 15 and 16 (``v_ADS(t-1)``);
    the observation's speed is that speed.
    """
    inf = float("inf")
    if hdv is None:
        return Situation(DrivingState.CRUISE, inf, False, inf, inf)
    v = obs.ego.v_mps
    gap = gap_m(hdv.state.s_m, obs.ego.s_m, hdv.length_m, obs.ego_length_m)
    behind = -(hdv.length_m + obs.ego_length_m)  # a gap below this: the HDV is wholly behind the ADS
    if hdv.in_ego_lane and gap <= behind:
        return Situation(DrivingState.CRUISE, gap, True, obs.t_s, gap)  # it follows the ADS
    if hdv.in_ego_lane:
        if gap > params.d_c(v):
            state = DrivingState.CRUISE
        elif gap > params.d_s(v):
            state = DrivingState.FOLLOW
        else:
            state = DrivingState.RTA
        return Situation(state, gap, True, obs.t_s, gap)
    if prediction is None:
        return Situation(DrivingState.CRUISE, gap, False, inf, inf)
    p_star = params.merge_probability_threshold
    i, last = entry_window(obs, hdv, prediction, params.prediction_horizon_s, p_star)
    return assess_entry(obs, hdv, prediction, i, params, previous, last=last)


def assess_entry(
    obs: Observation,
    hdv: SurroundingVehicle,
    prediction: Prediction,
    index: int,
    params: StrategyParams,
    previous: DrivingState | None,
    *,
    yield_gap_m: float = 0.0,
    go_first: bool = False,
    conflict_probability: float | None = None,
    last: int | None = None,
) -> Situation:
    """The decision for a vehicle outside the lane whose forecast enters it at step ``index``.

    ``index`` is :func:`merge_index` of the forecast (-1: it does not enter within t_p: CRUISE);
    the rest as :func:`assess_vehicle`. With ``last`` (:func:`entry_window`) the vehicle may
    enter at any step from ``index`` to ``last``: the merge is a conflict at the first of them at
    which the gap would be one (the ADS keeping its speed), and is predicted at ``last`` if none
    is. With ``yield_gap_m`` (the MPC's
    :attr:`~mpcmerge.planning.config.DecisionConfig.yield_gap_m`) a merge is a conflict also when the
    predicted gap is below ``yield_gap_m − ∂ v̂`` (``v̂`` the forecast speed at the merge): a slow
    merger needs more room than ``D_S`` in front of the ADS; 0 (the rule planner): ``D_S`` alone.

    With ``go_first`` (the MPC's, always; the rule planner's paper decision without) a conflict the
    ADS cannot yield to is left to the merger: when even braking at ``a_d`` from now the ADS's
    front would not be behind the vehicle's rear at the predicted merge (:func:`can_yield`, on the
    QP's jerk-limited kinematic model), and
    accelerating at ``a_max`` up to ``max(v, v_C)`` would put the vehicle wholly behind it by then,
    the state is CRUISE (the ADS goes first; the merger enters behind it). Yielding then only
    blocks both: a merger stopped beside a standing ADS waits for room the ADS cannot give
    (docs/cosim.md, "What holds the teleported ADSs").

    With ``conflict_probability`` (the MPC's
    :attr:`~mpcmerge.planning.config.DecisionConfig.conflict_probability`) and a forecast carrying
    ``p_merge``, a merge is a conflict also when the probability that the vehicle enters while the
    ADS would be too close reaches it (:func:`conflict_entry`), whether or not the mean enters; the
    merge then counts from the first such step (the earlier of the two when the mean's entry is a
    conflict too). ``index`` is then best the mean's own entry (no ``p*``).
    """
    inf = float("inf")
    v = obs.ego.v_mps
    gap = gap_m(hdv.state.s_m, obs.ego.s_m, hdv.length_m, obs.ego_length_m)
    behind = -(hdv.length_m + obs.ego_length_m)
    # enter AIA when the merge would be inside D_S; once in AIA, stay until the merge unless the
    # predicted distance grows beyond D_C (hysteresis: braking in advance raises the predicted
    # distance, and leaving at D_S would make the state chatter)
    base = params.d_c(v) if previous is DrivingState.AIA else params.d_s(v)

    def gap_at(i: int) -> float:  # the forecast gap at step i, the ADS keeping its speed
        s_ego_m = obs.ego.s_m + v * (float(prediction.t_s[i]) - obs.t_s)
        return gap_m(float(prediction.s_m[i]), s_ego_m, hdv.length_m, obs.ego_length_m)

    candidates: list[int] = []
    if index >= 0 and last is not None and last > index:
        # an entry at any step of the window: the first step of it with a conflicting gap; a
        # vehicle that has not entered by its lane's end waits there; one alongside the ADS
        # (its rear not ahead of the ADS's front) does not enter into its side
        steps = np.arange(index, last + 1)
        s_hat = prediction.s_m[steps]
        lane = merging_lane(obs, hdv)
        if lane is not None:
            s_hat = np.minimum(s_hat, lane.end_s - 0.5 * hdv.length_m)
        s_ego_m = obs.ego.s_m + v * (prediction.t_s[steps] - obs.t_s)
        gaps = gap_m(s_hat, s_ego_m, hdv.length_m, obs.ego_length_m)
        thr = np.full(len(steps), base)
        if yield_gap_m > 0:
            thr = np.maximum(thr, yield_gap_m - params.ds_coef_s * prediction.v_mps[steps])
        hit = (gaps > 0.0) & (gaps < thr)
        j = int(hit.argmax())
        if hit[j]:
            candidates.append(int(steps[j]))
        else:
            index = last
    elif index >= 0:
        threshold = base
        if yield_gap_m > 0:
            threshold = max(threshold, yield_gap_m - params.ds_coef_s * float(prediction.v_mps[index]))
        if behind < gap_at(index) < threshold:  # an HDV merging wholly behind is no conflict
            candidates.append(index)
    if conflict_probability is not None and prediction.p_merge is not None:
        k = conflict_entry(obs, hdv, prediction, params, base, yield_gap_m, conflict_probability)
        if k >= 0:
            candidates.append(k)
    if not candidates and index < 0:
        return Situation(DrivingState.CRUISE, gap, False, inf, inf)
    i = min(candidates) if candidates else index
    t_m = float(prediction.t_s[i])
    conflict = bool(candidates)
    if conflict and go_first and not can_yield(obs, hdv, float(prediction.s_m[i]), t_m, params):
        conflict = False  # the ADS goes first (docstring)
    state = DrivingState.AIA if conflict else DrivingState.CRUISE
    return Situation(state, gap, False, t_m, gap_at(i))


def conflict_entry(
    obs: Observation,
    hdv: SurroundingVehicle,
    prediction: Prediction,
    params: StrategyParams,
    threshold_m: float,
    yield_gap_m: float,
    probability: float,
) -> int:
    """First forecast step of a probable conflicting entry (-1: none), from the merge probability.

    ``p_merge`` is the distribution function of the entry time: ``p_merge[k] − p_merge[k−1]`` is
    the probability that the vehicle enters at step ``k``. An entry at ``k`` is a conflict when
    the forecast gap at ``k`` with the ADS keeping its speed lies between wholly behind and
    ``threshold_m`` (``D_S``, or ``D_C`` in AIA; with ``yield_gap_m`` at least
    ``yield_gap_m − ∂ v̂_k``) plus the distance the ADS needs to come down to the vehicle's forecast
    speed at the comfort deceleration, ``max(v² − v̂_k², 0) / (2 a_comfort)``: ``D_S`` alone lets a
    driver pulling out from a standstill 11 m ahead of an ADS at 14 m/s count as no conflict,
    though the ADS then needs 16 m to stop even at ``a_d``. When the probability of a conflicting
    entry within t_p, summed over the steps, reaches ``probability``, the result is the first
    conflicting step with some of it.
    """
    pm = prediction.p_merge
    assert pm is not None
    n = steps_within(prediction, obs.t_s, params.prediction_horizon_s)
    if n == 0:
        return -1
    v = obs.ego.v_mps
    s_ego = obs.ego.s_m + v * (prediction.t_s[:n] - obs.t_s)
    gaps = gap_m(prediction.s_m[:n], s_ego, hdv.length_m, obs.ego_length_m)
    v_hat = prediction.v_mps[:n]
    thr = np.full(n, threshold_m)
    if yield_gap_m > 0:
        thr = np.maximum(thr, yield_gap_m - params.ds_coef_s * v_hat)
    # a slower vehicle entering needs the ADS to shed the speed difference behind it as well
    thr = thr + np.maximum(v * v - v_hat * v_hat, 0.0) / (2.0 * params.a_comfort_mps2)
    conflict = (gaps > -(hdv.length_m + obs.ego_length_m)) & (gaps < thr)
    mass = np.diff(pm[:n], prepend=0.0)
    at = conflict & (mass > 0)
    if not at.any() or float(mass[at].sum()) < probability:
        return -1
    return int(at.argmax())


def can_yield(
    obs: Observation, hdv: SurroundingVehicle, s_hdv_m: float, t_m: float, params: StrategyParams
) -> bool:
    """Whether the ADS can yield to a vehicle predicted at ``s_hdv_m`` when it enters the lane at ``t_m``.

    ``True`` when braking at ``a_d`` from now (down to a stop) puts the ADS's front behind the
    vehicle's rear at ``t_m``, or when going first is impossible too: accelerating at ``a_max`` up
    to ``max(v, v_C)`` does not put the vehicle wholly behind the ADS by then (then yielding, as
    far as it goes, is still the better of the two). Both on the QP's own kinematic model
    (:func:`~mpcmerge.planning.model.jerk_limited_path`: from the ADS's acceleration now, braking
    at the emergency jerk, accelerating at the comfort jerk), on 0.1 s steps.
    :func:`assess_entry` with ``go_first``.
    """
    v, a0 = obs.ego.v_mps, obs.ego.a_mps2
    dt = t_m - obs.t_s
    if dt <= 0:
        return gap_m(s_hdv_m, obs.ego.s_m, hdv.length_m, obs.ego_length_m) > 0
    t = np.linspace(0.0, dt, max(int(np.ceil(dt / YIELD_STEP_S - 1e-9)), 1) + 1)[1:]
    j_e, j_c = params.jerk_emergency_mps3, params.jerk_max_mps3
    s_b, _ = jerk_limited_path(t, v, a0, -params.a_d_mps2, -j_e, j_c)
    if gap_m(s_hdv_m, obs.ego.s_m + float(s_b[-1]), hdv.length_m, obs.ego_length_m) > 0:
        return True
    s_g, _ = jerk_limited_path(t, v, a0, params.a_max_mps2, -j_e, j_c, v_cap=max(v, params.v_cruise_mps))
    s_go = obs.ego.s_m + float(s_g[-1])
    return gap_m(s_hdv_m, s_go, hdv.length_m, obs.ego_length_m) > -(hdv.length_m + obs.ego_length_m)
