"""Planning with the road: lane membership from the road's geometry, and the converging-ramp case."""

import numpy as np
import pandas as pd
import pytest

from mpcmerge.planning.base import DrivingState, Observation, SurroundingVehicle, VehicleState
from mpcmerge.planning.config import RealTimeConfig
from mpcmerge.planning.contingency import ContingencyMPCPlanner
from mpcmerge.planning.mpc import MPCConfig, MPCPlanner
from mpcmerge.planning.params import StrategyParams
from mpcmerge.planning.rule import RuleBasedPlanner
from mpcmerge.planning.scene import Role, assess_scene
from mpcmerge.prediction.models.kinematic import ConstantVelocityPredictor
from mpcmerge.prediction.models.lane import LaneConstantVelocityPredictor
from mpcmerge.road import Lane, Road
from mpcmerge.types import LaneRole

W = 3.5
L = 4.6


def converging_road(ramp_end_s=900.0, merges_into=1):
    """Lanes 1 (ADS, d 0..3.5) and 2; ramp lane 0, its centre 9 m right of d = 0, converging over
    s = 0..150 m, then parallel beside lane 1 until it ends into lane 1 at ``ramp_end_s``
    (``merges_into=None``: a lane that goes on, no merge)."""
    main = [
        Lane(k, LaneRole.MAINLINE, [-500.0, 3000.0], [(k - 1) * W] * 2, [k * W] * 2, 33.0) for k in (1, 2)
    ]
    ramp = Lane(
        0,
        LaneRole.ACCELERATION,
        s_knots=[-500.0, 0.0, 150.0, ramp_end_s],
        right_d=[-9.0 + W / 2 - W] * 2 + [-W, -W],
        left_d=[-9.0 + W / 2] * 2 + [0.0, 0.0],
        speed_limit_mps=33.0,
        merges_into=merges_into,
    )
    return Road((ramp, *main), source="test")


def ramp_history(road, s_now, v, t_now, seconds=2.0, dt=0.1):
    """A vehicle driving along the ramp lane's centre at ``v`` (its lateral speed is exactly the
    lane's convergence rate)."""
    t = t_now + dt * np.arange(-round(seconds / dt), 1)
    s = s_now + v * (t - t_now)
    d = np.array([road.centre_d(0, x) for x in s])
    vd = np.gradient(d, t)
    return pd.DataFrame({"t_s": t, "s_m": s, "d_m": d, "v_mps": np.hypot(v, vd), "vs_mps": v, "vd_mps": vd})


def test_lane_cv_follows_a_converging_lane_and_leaves_an_ending_one_by_its_end():
    road = converging_road(ramp_end_s=400.0)
    hist = ramp_history(road, 20.0, 29.0, 0.0)
    assert hist["vd_mps"].iloc[-1] == pytest.approx(29.0 * 7.25 / 150.0, rel=1e-6)  # 1.4 m/s drift
    lane = LaneConstantVelocityPredictor(road).predict(hist, 10.0)
    cv = ConstantVelocityPredictor().predict(hist, 10.0)
    np.testing.assert_allclose(lane.s_m, 20.0 + 29.0 * (lane.t_s - 0.0), atol=1e-9)
    centre = np.array([road.centre_d(0, s) for s in lane.s_m])
    t_end = (400.0 - 20.0) / 29.0  # 13.1 s: the lane change starts 4 s before, after this horizon
    before = lane.t_s < t_end - 4.0
    np.testing.assert_allclose(lane.d_m[before], centre[before], atol=1e-9)
    assert lane.extra["latest_entry_t_s"][0] == pytest.approx(t_end)
    assert np.max(cv.d_m) > 2.0  # plain CV carries the drift into the ADS's lane
    # a lane that ends inside the horizon: in the target lane's centre at its end
    short = LaneConstantVelocityPredictor(road).predict(ramp_history(road, 200.0, 29.0, 0.0), 10.0)
    at_end = short.s_m >= 400.0
    assert at_end.any()
    np.testing.assert_allclose(short.d_m[at_end], W / 2, atol=1e-9)
    assert short.extra["latest_entry_t_s"][0] == pytest.approx(200.0 / 29.0)


def _changing_history(s_now, v, d_now, vd, t_now=0.0, seconds=2.0, dt=0.1):
    """A vehicle at constant speed ``v`` whose offset ``d`` changes at ``vd`` (a lane change)."""
    t = t_now + dt * np.arange(-round(seconds / dt), 1)
    d = d_now + vd * (t - t_now)
    return pd.DataFrame(
        {
            "t_s": t,
            "s_m": s_now + v * (t - t_now),
            "d_m": d,
            "v_mps": np.hypot(v, vd),
            "vs_mps": v,
            "vd_mps": vd,
        }
    )


def test_lane_cv_carries_a_lane_change_in_progress_on_to_the_next_lane():
    """A vehicle of lane 2 moving right at 0.8 m/s, 1.2 m from its lane's centre (recorded traffic,
    seed 42, event 163): lane_cv's forecast enters lane 1 and stays on its centre; the offset held,
    it never would. A drift of 0.1 m/s is no lane change."""
    road = converging_road()
    lane_cv = LaneConstantVelocityPredictor(road)
    moving = lane_cv.predict(_changing_history(100.0, 20.0, 4.05, -0.8), 10.0)
    assert moving.d_m[0] < 4.05  # carried on from the first step
    k_in = int(np.argmax(moving.d_m < W))  # the first step in lane 1 (d < 3.5)
    assert moving.d_m[k_in] < W and moving.t_s[k_in] == pytest.approx((4.05 - W) / 0.8, abs=0.11)
    np.testing.assert_allclose(moving.d_m[moving.t_s > (4.05 - W / 2) / 0.8 + 0.1], W / 2, atol=1e-9)
    held = lane_cv.predict(_changing_history(100.0, 20.0, 4.05, -0.1), 10.0)
    np.testing.assert_allclose(held.d_m, 4.05, atol=1e-9)  # lane keeping: the offset held
    # leaving the ADS's lane to the left: carried on to lane 2's centre, then held
    leaving = lane_cv.predict(_changing_history(100.0, 20.0, 2.5, 0.8), 10.0)
    assert leaving.d_m[-1] == pytest.approx(1.5 * W) and np.all(np.diff(leaving.d_m) >= -1e-12)
    # no lane on that side (lane 2 moving left, off the road): the offset held
    edge = lane_cv.predict(_changing_history(100.0, 20.0, 5.5, 0.8), 10.0)
    np.testing.assert_allclose(edge.d_m, 5.5, atol=1e-9)


def _closed_loop(planner, predictor, road, seconds=6.0, dt=0.1):
    """ADS at 29 m/s in lane 1, the ramp vehicle 20 m ahead on the converging lane at 29 m/s."""
    ego = VehicleState(0.0, 29.0, 0.0)
    commands, states = [], []
    for k in range(round(seconds / dt)):
        t = k * dt
        s_v = 20.0 + 29.0 * t
        hist = ramp_history(road, s_v, 29.0, t)
        other = SurroundingVehicle(
            7, VehicleState(s_v, 29.0), d_m=float(hist["d_m"].iloc[-1]), length_m=L, in_ego_lane=False
        )
        obs = Observation(t_s=t, ego=ego, others=(other,), ego_length_m=L, road=road, ego_lane_id=1)
        res = planner.plan(obs, {7: predictor.predict(hist, 10.0)})
        commands.append(res.accel_mps2)
        states.append(res.state)
        a = res.accel_mps2
        ego = VehicleState(ego.s_m + ego.v_mps * dt + 0.5 * a * dt**2, ego.v_mps + a * dt, a)
    return np.array(commands), states


def _make(name, params):
    if name == "rule":
        return RuleBasedPlanner(params)
    config = MPCConfig(strategy=params, realtime=RealTimeConfig(wall_clock_guard=False))
    return ContingencyMPCPlanner(config) if name == "cmpc" else MPCPlanner(config)


@pytest.mark.parametrize("name", ["rule", "mpc", "cmpc"])
def test_a_vehicle_on_a_converging_lane_causes_no_braking_with_lane_cv(name):
    """The phantom case: a vehicle 9 m to the right on a lane that converges and goes on beside
    the ADS's (it does not end into it), moving laterally at exactly the convergence rate, the
    ADS at 29 m/s. lane_cv predicts no entry, and the planners cruise; plain CV extrapolates the
    drift into the ADS's lane: avoidance in advance for a vehicle that never comes."""
    road = converging_road(merges_into=None)
    params = StrategyParams(v_cruise_mps=29.0)
    lane_cmds, lane_states = _closed_loop(_make(name, params), LaneConstantVelocityPredictor(road), road)
    assert np.min(lane_cmds) >= -1.0 and set(lane_states) == {DrivingState.CRUISE}
    cv_cmds, cv_states = _closed_loop(_make(name, params), ConstantVelocityPredictor(), road)
    assert DrivingState.AIA in cv_states and np.min(cv_cmds) < np.min(lane_cmds)  # the phantom


@pytest.mark.parametrize("name", ["rule", "mpc", "cmpc"])
def test_a_vehicle_on_a_converging_ramp_that_ends_causes_no_hard_braking(name):
    """The same vehicle on a ramp that ends into the ADS's lane 900 m on: once its lane lies
    beside the ADS's (from s = 140 m, 4 s on) it may enter at any step, 15 m ahead at the ADS's
    speed, inside D_S (21 m at 29 m/s): both forecasts give avoidance in advance, and the
    planners make room at comfort levels (no command below -1 m/s^2), never RTA."""
    road = converging_road()
    params = StrategyParams(v_cruise_mps=29.0)
    for predictor in (LaneConstantVelocityPredictor(road), ConstantVelocityPredictor()):
        cmds, states = _closed_loop(_make(name, params), predictor, road)
        assert np.min(cmds) >= -1.0 and DrivingState.RTA not in states
        assert DrivingState.AIA in states


def test_with_a_road_a_body_in_the_lane_is_a_leader_from_either_side():
    """A vehicle that merged from the right, its centre 0.4 m right of the ADS's lane and its body
    0.5 m into it, 1.5 m ahead: a leader with the road (the band counted it from its centre's
    crossing only); a vehicle reaching in 0.5 m from the left is one too."""
    road = converging_road()
    params = StrategyParams()
    ego = VehicleState(100.0, 13.0)
    right = SurroundingVehicle(
        5, VehicleState(100.0 + L + 1.5, 12.0), d_m=-0.4, length_m=L, in_ego_lane=False
    )
    left = SurroundingVehicle(
        6, VehicleState(100.0 + L + 20.0, 12.0), d_m=W + 0.4, length_m=L, in_ego_lane=False
    )
    clear = SurroundingVehicle(
        8, VehicleState(100.0 + L + 10.0, 12.0), d_m=-1.75, length_m=L, in_ego_lane=False
    )
    band = Observation(t_s=0.0, ego=ego, others=(right, left, clear), lane_left_boundary_d_m=W)
    with_road = Observation(t_s=0.0, ego=ego, others=(right, left, clear), road=road, ego_lane_id=1)
    roles_band = assess_scene(band, {}, params, {}).roles
    roles_road = assess_scene(with_road, {}, params, {}).roles
    assert roles_band[5] is Role.OTHER and roles_band[6] is Role.LEADER  # the band: from the left only
    assert roles_road == {5: Role.LEADER, 6: Role.LEADER, 8: Role.OTHER}
    assert assess_scene(with_road, {}, params, {}).critical_id == 5  # 1.5 m ahead: RTA
    # a vehicle flagged in the lane whose body is not in the road's lane: the road decides
    flagged = SurroundingVehicle(9, VehicleState(130.0, 12.0), d_m=-3.0, length_m=L, in_ego_lane=True)
    obs = Observation(t_s=0.0, ego=ego, others=(flagged,), road=road, ego_lane_id=1)
    assert assess_scene(obs, {}, params, {}).roles[9] is Role.OTHER


def test_a_road_needs_the_ads_lane_and_the_lane_needs_a_road():
    road = converging_road()
    ego = VehicleState(0.0, 10.0)
    with pytest.raises(Exception, match=r"ego_lane_id must name a lane of Observation.road"):
        Observation(t_s=0.0, ego=ego, road=road)
    with pytest.raises(Exception, match=r"ego_lane_id must name a lane"):
        Observation(t_s=0.0, ego=ego, road=road, ego_lane_id=7)
    with pytest.raises(Exception, match=r"needs Observation.road"):
        Observation(t_s=0.0, ego=ego, ego_lane_id=1)
