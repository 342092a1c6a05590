"""The road's entry window: a vehicle in a lane that ends into the ADS's may enter at any step
from the first at which its lane lies beside the ADS's to the step its front reaches the end."""

from __future__ import annotations

import numpy as np
import pytest

from mpcmerge.planning.base import DrivingState, Observation, SurroundingVehicle, VehicleState
from mpcmerge.planning.config import RealTimeConfig
from mpcmerge.planning.mpc import MPCConfig, MPCPlanner
from mpcmerge.planning.params import StrategyParams
from mpcmerge.planning.rule import RuleBasedPlanner
from mpcmerge.planning.scene import Role, assess_scene
from mpcmerge.planning.situation import entry_window, merging_lane
from mpcmerge.prediction.base import Prediction
from mpcmerge.road import Lane, Road
from mpcmerge.types import LaneRole

L = 4.6
W = 3.5
P = StrategyParams(v_cruise_mps=22.0)


def _road(beside_from_s: float = 400.0, end_s: float = 746.0) -> Road:
    """Main lanes 1 (the ADS's, d 0..3.5) and 2; acceleration lane 0 right of lane 1, converging
    from 6 m apart at s = 0 to beside it at ``beside_from_s``, ending into lane 1 at ``end_s``."""
    main = [
        Lane(k, LaneRole.MAINLINE, [-500.0, 3000.0], [(k - 1) * W] * 2, [k * W] * 2, 22.2) for k in (1, 2)
    ]
    ramp = Lane(
        0,
        LaneRole.ACCELERATION,
        s_knots=[-500.0, 0.0, beside_from_s, end_s],
        right_d=[-6.0 - W, -6.0 - W, -W, -W],
        left_d=[-6.0, -6.0, 0.0, 0.0],
        speed_limit_mps=22.2,
        merges_into=1,
    )
    return Road((ramp, *main), source="test")


def _straight(s0: float, v: float, d: float, t0: float = 0.0, n: int = 100) -> Prediction:
    """Constant velocity along the road, the lateral offset held (a vehicle not yet turning)."""
    t = t0 + 0.1 * np.arange(1, n + 1)
    z = np.zeros(n)
    return Prediction(
        t_s=t,
        s_m=s0 + v * (t - t0),
        d_m=np.full(n, d),
        v_mps=np.full(n, v),
        s_margin_m=z,
        d_margin_m=z,
        predictor="cv",
    )


def _obs(road: Road | None, ego_s: float, ego_v: float, *others: SurroundingVehicle) -> Observation:
    if road is None:
        return Observation(
            t_s=0.0, ego=VehicleState(ego_s, ego_v), others=others, ego_length_m=L, lane_left_boundary_d_m=W
        )
    ego = VehicleState(ego_s, ego_v)
    return Observation(t_s=0.0, ego=ego, others=others, ego_length_m=L, road=road, ego_lane_id=1)


def _ramp_vehicle(s: float, v: float, vid: int = 7) -> SurroundingVehicle:
    return SurroundingVehicle(vid, VehicleState(s, v), d_m=-1.75, length_m=L, in_ego_lane=False)


def test_the_window_runs_from_where_the_lanes_are_beside_each_other_to_the_lane_end():
    road = _road()
    ramp = _ramp_vehicle(500.0, 15.0)
    obs = _obs(road, 480.0, 22.0, ramp)
    assert merging_lane(obs, ramp) is road.lane(0)
    first, last = entry_window(obs, ramp, _straight(500.0, 15.0, -1.75), 10.0)
    # beside from the first step; its front (s + L/2) reaches 746 m at s = 743.7: step 162 is beyond t_p
    assert (first, last) == (0, 99)
    near_end = _ramp_vehicle(700.0, 15.0)
    # its front reaches the end at step 29 (43.7 m at 1.5 m a step); one that has not entered by
    # then waits there and may enter later: the window runs to the horizon's end
    obs = _obs(road, 680.0, 22.0, near_end)
    assert entry_window(obs, near_end, _straight(700.0, 15.0, -1.75), 10.0) == (0, 99)
    # on the converging stretch (6 m apart at s = 0, beside from 400 m): from the step it is beside
    far = SurroundingVehicle(8, VehicleState(300.0, 20.0), d_m=-4.0, length_m=L, in_ego_lane=False)
    first, last = entry_window(_obs(road, 290.0, 22.0, far), far, _straight(300.0, 20.0, -4.0), 10.0)
    s_beside = 400.0 - 0.5 / 6.0 * 400.0  # the strips 0.5 m apart (ADJACENT_M)
    assert first == int(np.ceil((s_beside - 300.0) / 2.0)) - 1 and last == 99


def test_a_forecast_that_enters_by_the_lane_end_keeps_its_own_entry():
    road = _road()
    ramp = _ramp_vehicle(500.0, 15.0)
    pred = _straight(500.0, 15.0, -1.75)
    turning = Prediction(**{**pred.__dict__, "d_m": np.linspace(-1.75, 1.75, 100)})
    i, j = entry_window(_obs(road, 480.0, 22.0, ramp), ramp, turning, 10.0)
    assert i == j and 0 < i < 99
    # lane_cv's forecast, which enters by the lane's end, keeps its entry too
    placed = Prediction(**{**turning.__dict__, "extra": {"latest_entry_t_s": np.array([16.0])}})
    assert entry_window(_obs(road, 480.0, 22.0, ramp), ramp, placed, 10.0) == (i, j)


def test_no_window_without_a_road_or_for_a_lane_that_does_not_end_into_the_ads_lane():
    road = _road()
    ramp = _ramp_vehicle(500.0, 15.0)
    assert entry_window(_obs(None, 480.0, 22.0, ramp), ramp, _straight(500.0, 15.0, -1.75), 10.0) == (-1, -1)
    left = SurroundingVehicle(9, VehicleState(500.0, 15.0), d_m=5.25, length_m=L, in_ego_lane=False)
    obs = _obs(road, 480.0, 22.0, left)
    assert merging_lane(obs, left) is None
    assert entry_window(obs, left, _straight(500.0, 15.0, 5.25), 10.0) == (-1, -1)


@pytest.mark.parametrize("name", ["rule", "mpc"])
def test_the_ads_does_not_run_up_beside_a_slower_vehicle_that_must_merge(name):
    """A vehicle 25 m ahead on the acceleration lane at 15 m/s, driving straight (its
    constant-velocity forecast never enters), the ADS at 22 m/s: with the road it is a merger
    that may enter at any step, the ADS would be within D_S of it, so AIA and the ADS slows;
    without the road the ADS keeps its speed and runs up beside it."""
    road = _road()
    ramp = _ramp_vehicle(505.0 + L, 15.0)
    pred = {7: _straight(505.0 + L, 15.0, -1.75)}
    with_road = _obs(road, 480.0, 22.0, ramp)
    scene = assess_scene(with_road, pred, P, {})
    assert scene.roles[7] is Role.MERGER and scene.state is DrivingState.AIA
    # it may enter at any step: the conflict is the first step at which the gap is below D_S
    t_conflict = np.ceil(10.0 * (25.0 - P.d_s(22.0)) / 7.0) / 10.0
    assert scene.situation.t_merge_s == pytest.approx(t_conflict)
    assert assess_scene(_obs(None, 480.0, 22.0, ramp), pred, P, {}).roles[7] is Role.OTHER

    def make():
        if name == "rule":
            return RuleBasedPlanner(P)
        return MPCPlanner(MPCConfig(strategy=P, realtime=RealTimeConfig(wall_clock_guard=False)))

    with_ = make().plan(with_road, pred)
    without = make().plan(_obs(None, 480.0, 22.0, ramp), pred)
    assert with_.state is DrivingState.AIA and without.state is DrivingState.CRUISE
    if name == "mpc":  # the rule planner's eq. 19 aims at D_f (< D_S) at the conflict, 1.3 s ahead
        assert with_.accel_mps2 < 0.0 <= without.accel_mps2 + 1e-6


def test_a_vehicle_wholly_behind_all_window_long_is_no_merger():
    road = _road()
    ramp = _ramp_vehicle(470.0 - 2 * L, 15.0)  # behind the ADS and slower: it merges behind it
    scene = assess_scene(_obs(road, 480.0, 22.0, ramp), {7: _straight(ramp.state.s_m, 15.0, -1.75)}, P, {})
    assert scene.roles[7] is Role.OTHER and scene.state is DrivingState.CRUISE


def test_a_vehicle_waiting_at_the_lane_end_is_seen_before_the_ads_is_within_d_s_of_it():
    """Standing at the end of the acceleration lane, 80 m ahead of an ADS at 15 m/s: it may enter
    at any step, and the ADS keeping its speed would be within D_S of it in 4.6 s: AIA now (its
    front at the end: the step its lane forces it out is the first, but it can wait)."""
    road = _road()
    waiting = _ramp_vehicle(746.0 - L / 2, 0.0)
    obs = _obs(road, 746.0 - L / 2 - 80.0, 15.0, waiting)
    scene = assess_scene(obs, {7: _straight(waiting.state.s_m, 0.0, -1.75)}, P, {})
    assert scene.roles[7] is Role.MERGER and scene.state is DrivingState.AIA
    gap_now = 80.0 - L
    assert scene.situation.t_merge_s == pytest.approx(np.ceil(10.0 * (gap_now - P.d_s(15.0)) / 15.0) / 10.0)


def test_a_vehicle_alongside_does_not_enter_into_the_ads_side():
    """Alongside and slower (its centre 2 m behind the ADS's): it falls behind, never ahead of the
    ADS's front, so no entry conflicts; the ADS goes on."""
    road = _road()
    beside = _ramp_vehicle(478.0, 18.0)
    scene = assess_scene(_obs(road, 480.0, 22.0, beside), {7: _straight(478.0, 18.0, -1.75)}, P, {})
    assert scene.state is DrivingState.CRUISE
