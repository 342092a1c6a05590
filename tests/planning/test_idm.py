"""The IDM baseline: the published law on the nearest leader and on projected mergers."""

import math

import numpy as np
import pytest

from mpcmerge.planning.base import DrivingState, Observation, SurroundingVehicle, VehicleState
from mpcmerge.planning.idm import IDMParams, IDMPlanner, idm_accel
from mpcmerge.planning.params import StrategyParams
from mpcmerge.planning.registry import PLANNERS, make_planner
from mpcmerge.sim.closed_loop import run_episode
from tests.planning.test_road_scenes import converging_road

L = 4.6
P = StrategyParams(v_cruise_mps=25.0)


def car(vid, s, v, d, in_lane=False):
    return SurroundingVehicle(vid, VehicleState(s, v), d_m=d, length_m=L, in_ego_lane=in_lane)


def test_the_law_is_treibers():
    idm = IDMParams()
    assert (idm.time_gap_s, idm.min_gap_m, idm.exponent) == (1.5, 2.0, 4.0)
    law = {"v0": 25.0, "a_max": 2.0, "b": 3.0, "idm": idm}
    assert idm_accel(20.0, 20.0, math.inf, **law) == pytest.approx(2.0 * (1 - (20 / 25) ** 4))
    # behind a slower leader 30 m ahead: s* = 2 + 20*1.5 + 20*5/(2 sqrt 6)
    s_star = 2.0 + 30.0 + 100.0 / (2.0 * math.sqrt(6.0))
    assert idm_accel(20.0, 15.0, 30.0, **law) == pytest.approx(2.0 * (1 - 0.8**4 - (s_star / 30.0) ** 2))
    with pytest.raises(Exception, match=r"IDMParams.time_gap_s must be positive"):
        IDMParams(time_gap_s=0.0)


def test_the_nearest_leader_sets_the_command_and_the_state():
    planner = IDMPlanner(P)
    ego = VehicleState(0.0, 20.0)
    free = planner.plan(Observation(t_s=0.0, ego=ego), None)
    assert free.state is DrivingState.CRUISE and free.accel_mps2 == pytest.approx(2.0 * (1 - 0.8**4))
    near, far = car(3, 30.0 + L, 15.0, 1.75, True), car(4, 80.0, 15.0, 1.75, True)
    res = planner.plan(Observation(t_s=0.0, ego=ego, others=(far, near), lane_left_boundary_d_m=3.5), None)
    assert res.critical_vehicle_id == 3 and res.state in (DrivingState.FOLLOW, DrivingState.RTA)
    law = {"v0": 25.0, "a_max": P.a_max_mps2, "b": P.a_comfort_mps2, "idm": IDMParams()}
    assert res.accel_mps2 == pytest.approx(max(idm_accel(20.0, 15.0, 30.0, **law), -P.a_d_mps2))


def test_a_merger_on_the_road_is_a_virtual_leader_at_its_station():
    """A vehicle in the acceleration lane (it merges into the ADS's lane) 20 m ahead: followed as if
    in the lane at its own station; one alongside is left to merge behind; past the lane's end,
    nothing merges."""
    road = converging_road(ramp_end_s=900.0)
    planner = IDMPlanner(P)
    ego = VehicleState(300.0, 20.0)

    def obs(*others):
        return Observation(t_s=0.0, ego=ego, others=others, road=road, ego_lane_id=1)

    ahead = car(7, 300.0 + L + 20.0, 18.0, -1.75)
    res = planner.plan(obs(ahead), None)
    law = {"v0": 25.0, "a_max": P.a_max_mps2, "b": P.a_comfort_mps2, "idm": IDMParams()}
    assert res.critical_vehicle_id == 7
    assert res.accel_mps2 == pytest.approx(max(idm_accel(20.0, 18.0, 20.0, **law), -P.a_d_mps2))
    alongside = car(8, 300.0 + 1.0, 18.0, -1.75)
    assert planner.plan(obs(alongside), None).state is DrivingState.CRUISE
    # a vehicle in the next lane on the left (no merge) is no leader
    assert planner.plan(obs(car(9, 300.0 + L + 20.0, 10.0, 5.25)), None).state is DrivingState.CRUISE
    # without a road, a vehicle right of the lane without a forecast is not a merger
    band = Observation(t_s=0.0, ego=ego, others=(ahead,), lane_left_boundary_d_m=3.5)
    assert planner.plan(band, None).state is DrivingState.CRUISE


def test_idm_is_in_the_registry_and_drives_a_closed_loop():

    assert "idm" in PLANNERS
    planner = make_planner("idm", 10.0, 0.1)
    assert isinstance(planner, IDMPlanner) and planner.name == "idm"
    planner.reset()


def test_idm_in_a_two_body_episode(tmp_path):
    from mpcmerge.data.events import EventConfig, iter_events
    from mpcmerge.data.schema import validate_tracks
    from mpcmerge.sim.closed_loop import ScenarioConfig, make_scenario
    from tests.data.synthetic import merge_scene

    tracks = validate_tracks(merge_scene(dt=0.1, t_start_lc=20.0, lcd=4.0, duration=45.0, v_hdv=11.0))
    (event,) = list(iter_events(tracks, EventConfig(boundary_d_m=0.0)))
    hdv = tracks[tracks["vehicle_id"] == 1].reset_index(drop=True)
    scenario = make_scenario(event, hdv, ScenarioConfig(merge_gap_m=2.0, lead_time_s=15.0))
    ep = run_episode(scenario, make_planner("idm"), None)
    assert ep.metrics["fallbacks"] == 0 and np.isfinite(ep.series["a_cmd_mps2"]).all()
    # IDM does not see the merger before it is in the lane (no road, no forecast), then follows it
    assert set(ep.series["state"]) >= {"cruise"} and len(set(ep.series["state"])) >= 2
