import numpy as np
import pytest

from mpcmerge.planning.base import DrivingState, Observation, SurroundingVehicle, VehicleState
from mpcmerge.planning.params import StrategyParams
from mpcmerge.planning.rule import RuleBasedPlanner
from mpcmerge.planning.situation import assess
from tests.planning.test_mpc import obs_with_hdv, straight_prediction

P = StrategyParams()
V = 14.0


def test_table4_distances():
    assert P.d_c(V) == pytest.approx(30 + 2 * V)
    assert P.d_s(V) == pytest.approx(1.0 + 0.7 * V)
    assert P.d_f(V) == pytest.approx(9 + 0.3 * V)
    assert P.d_s(V) < P.d_f(V) < P.d_c(V)


@pytest.mark.parametrize(
    ("gap", "state"),
    [
        (P.d_c(V) + 1e-6, DrivingState.CRUISE),
        (P.d_c(V) - 1e-6, DrivingState.FOLLOW),
        (P.d_s(V) + 1e-6, DrivingState.FOLLOW),
        (P.d_s(V) - 1e-6, DrivingState.RTA),
    ],
)
def test_states_switch_exactly_at_dc_and_ds(gap, state):
    planner = RuleBasedPlanner()
    assert planner.plan(obs_with_hdv(gap=gap, v_ego=V, v_hdv=V), None).state is state


def test_follow_reference_is_eq17_and_zero_at_df():
    planner = RuleBasedPlanner(keep_to_cruise=False)  # the paper's law
    at_df = planner.plan(obs_with_hdv(gap=P.d_f(V), v_ego=V, v_hdv=V), None)
    assert at_df.v_ref_mps == pytest.approx(V)  # on D_f the reference is the lead's speed
    assert at_df.accel_mps2 == pytest.approx(0.0)
    beyond = planner.plan(obs_with_hdv(gap=P.d_f(V) + 5.0, v_ego=V, v_hdv=V), None)
    assert beyond.v_ref_mps == pytest.approx(V + 0.4 * 5.0)


def test_rta_reference_decreases_at_ad_from_entry_speed():
    planner = RuleBasedPlanner(keep_to_cruise=False)  # the paper's law
    first = planner.plan(obs_with_hdv(gap=2.0, v_ego=V, v_hdv=10.0, t=10.0), None)
    later = planner.plan(obs_with_hdv(gap=2.0, v_ego=V - 1, v_hdv=10.0, t=10.5), None)
    assert first.state is later.state is DrivingState.RTA
    assert first.v_ref_mps == pytest.approx(V)
    assert later.v_ref_mps == pytest.approx(V - P.a_d_mps2 * 0.5)  # eq. 18 from the entry speed
    assert later.accel_mps2 >= -P.a_d_mps2


def test_without_prediction_the_hdv_is_ignored_until_it_crosses():
    planner = RuleBasedPlanner()
    obs = obs_with_hdv(gap=3.0, in_lane=False)
    assert planner.plan(obs, None).state is DrivingState.CRUISE
    # a prediction of it crossing the boundary in 2 s, 5 m ahead: avoidance in advance
    pred = straight_prediction(0.0, obs.hdv.state.s_m, 14.0, -1.0, 0.5)
    res = planner.plan(obs, pred)
    assert res.state is DrivingState.AIA
    assert res.accel_mps2 < 0.0
    # a predicted merge well ahead of the ADS is no conflict
    far = obs_with_hdv(gap=60.0, in_lane=False)
    assert (
        planner.plan(far, straight_prediction(0.0, far.hdv.state.s_m, 14.0, -1.0, 0.5)).state
        is DrivingState.CRUISE
    )


def test_aia_needs_the_merge_within_tp():
    obs = obs_with_hdv(gap=3.0, in_lane=False)
    slow = straight_prediction(0.0, obs.hdv.state.s_m, 14.0, -1.0, 0.05, horizon=30.0)  # crosses at 20 s
    assert assess(obs, slow, StrategyParams(prediction_horizon_s=10.0), None).state is DrivingState.CRUISE
    assert assess(obs, slow, StrategyParams(prediction_horizon_s=30.0), None).state is DrivingState.AIA


def test_commands_respect_limits_and_standstill():
    planner = RuleBasedPlanner()
    stopped = Observation(
        t_s=0.0,
        ego=VehicleState(0.0, 0.0, 0.0),
        others=(SurroundingVehicle(1, VehicleState(3.0, 0.0), 1.0, 4.6, True),),
    )
    assert planner.plan(stopped, None).accel_mps2 == 0.0
    for gap in np.linspace(-2, 100, 30):
        a = planner.plan(obs_with_hdv(gap=float(gap), v_ego=20.0, v_hdv=5.0), None).accel_mps2
        assert -P.a_d_mps2 <= a <= P.a_max_mps2


def test_hdv_merging_wholly_behind_is_no_conflict():
    # the HDV is (and is predicted to stay) 15 m behind the ADS: neither AIA nor RTA
    obs = obs_with_hdv(gap=-15.0, in_lane=False, v_hdv=5.0)
    pred = straight_prediction(0.0, obs.hdv.state.s_m, 5.0, -1.0, 0.5)
    assert assess(obs, pred, P, None).state is DrivingState.CRUISE
    merged = obs_with_hdv(gap=-15.0, in_lane=True, v_hdv=5.0)
    assert assess(merged, None, P, None).state is DrivingState.CRUISE
    # alongside (overlapping) and merging: brake in advance
    alongside = obs_with_hdv(gap=-3.0, in_lane=False, v_hdv=14.0)
    pred = straight_prediction(0.0, alongside.hdv.state.s_m, 14.0, -1.0, 0.5)
    assert assess(alongside, pred, P, None).state is DrivingState.AIA
