"""Both planners keep to the cruise speed in every state (v_C, or the lane's lower limit)."""

from __future__ import annotations

import numpy as np
import pytest

from mpcmerge.planning.base import DrivingState, Observation, SurroundingVehicle, VehicleState
from mpcmerge.planning.config import DecisionConfig, RealTimeConfig
from mpcmerge.planning.mpc import MPCConfig, MPCPlanner
from mpcmerge.planning.params import StrategyParams
from mpcmerge.planning.rule import RuleBasedPlanner
from mpcmerge.planning.scene import cruise_speed_mps
from mpcmerge.road import Lane, Road
from mpcmerge.types import LaneRole

L = 4.6
P = StrategyParams()


def _departing(
    v_ego: float = 13.0, gap: float = 25.0, v_lead: float = 21.0, road: Road | None = None
) -> Observation:
    """A leader pulling away at ``v_lead``: the follow laws alone ask for more than v_C."""
    lead = SurroundingVehicle(1, VehicleState(gap + L, v_lead), d_m=1.75, length_m=L, in_ego_lane=True)
    return Observation(
        t_s=0.0,
        ego=VehicleState(0.0, v_ego),
        others=(lead,),
        ego_length_m=L,
        lane_boundary_d_m=0.0,
        lane_left_boundary_d_m=3.5,
        road=road,
        ego_lane_id=None if road is None else 1,
    )


def _road(limit: float) -> Road:
    lane = Lane(1, LaneRole.MAINLINE, [-500.0, 3000.0], [0.0, 0.0], [3.5, 3.5], limit)
    return Road((lane,), source="test")


def test_the_rule_planner_follows_a_departing_leader_no_faster_than_cruising():
    obs = _departing()
    capped = RuleBasedPlanner().plan(obs, None)
    paper = RuleBasedPlanner(keep_to_cruise=False).plan(obs, None)
    assert capped.state is paper.state is DrivingState.FOLLOW
    assert paper.v_ref_mps > P.v_cruise_mps + 1.0  # eq. 17 alone: v_lead + δ (ΔD − D_f)
    assert capped.v_ref_mps == pytest.approx(P.v_cruise_mps)
    # the lane's lower limit is the cruise speed then
    low = RuleBasedPlanner().plan(_departing(v_ego=11.0, road=_road(12.0)), None)
    assert low.v_ref_mps == pytest.approx(12.0)
    assert cruise_speed_mps(_departing(road=_road(30.0)), P) == P.v_cruise_mps


def test_the_mpc_follows_a_departing_leader_no_faster_than_cruising():
    obs = _departing()
    capped = MPCPlanner(MPCConfig(realtime=RealTimeConfig(wall_clock_guard=False))).plan(obs, None)
    free = MPCPlanner(
        MPCConfig(
            realtime=RealTimeConfig(wall_clock_guard=False), decision=DecisionConfig(keep_to_cruise=False)
        )
    ).plan(obs, None)
    assert capped.state is free.state is DrivingState.FOLLOW
    assert np.max(free.planned_v_mps) > P.v_cruise_mps + 1.0
    assert np.max(capped.planned_v_mps) <= P.v_cruise_mps + 0.05
    low = MPCPlanner(MPCConfig(realtime=RealTimeConfig(wall_clock_guard=False))).plan(
        _departing(v_ego=11.0, road=_road(12.0)), None
    )
    assert np.max(low.planned_v_mps) <= 12.0 + 0.05


def test_the_old_aia_keyword_still_works_with_a_deprecation_warning():
    with pytest.warns(DeprecationWarning, match="keep_to_cruise"):
        cfg = MPCConfig(aia_cruise_cap=False)
    assert cfg.decision.keep_to_cruise is False
    assert MPCConfig().decision.keep_to_cruise is True


def test_the_paper_protocol_runs_the_rule_planner_as_published():
    from mpcmerge.planning.registry import make_planner

    assert make_planner("rule").keep_to_cruise is True
    assert make_planner("rule", paper=True).keep_to_cruise is False
    paper = make_planner("mpc", paper=True).config
    assert paper.decision.keep_to_cruise is False and paper.safety.braking == "maximum"  # MPCConfig.paper()
    assert make_planner("mpc").config.decision.keep_to_cruise is True
