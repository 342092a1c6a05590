"""Scenes: every perceived vehicle, one QP (docs/planning.md, "Scenes")."""

import warnings
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mpcmerge.exceptions import ConfigError
from mpcmerge.planning.base import DrivingState, Observation, PlanStatus, SurroundingVehicle, VehicleState
from mpcmerge.planning.config import DecisionConfig, RealTimeConfig, SolverConfig
from mpcmerge.planning.mpc import MPCConfig, MPCPlanner, SolverFallbackWarning
from mpcmerge.planning.params import StrategyParams
from mpcmerge.planning.qp import BIG
from mpcmerge.planning.rule import RuleBasedPlanner
from mpcmerge.planning.scene import (
    EXTENSION_MARGIN_RATE_MPS,
    Role,
    assess_scene,
    future_on,
    occupies_lane,
    predictions_by_id,
)
from mpcmerge.prediction.base import Prediction
from tests.planning.golden.make_one_vehicle import OUT as GOLDEN
from tests.planning.golden.make_one_vehicle import replay
from tests.planning.golden.make_qp_digest import OUT as QP_DIGEST
from tests.planning.golden.make_qp_digest import digest, qp_vectors, step_inputs
from tests.planning.golden.make_qp_digest import sequences as qp_sequences

UNCLOCKED = MPCConfig(realtime=RealTimeConfig(wall_clock_guard=False))
UNCAPPED = MPCConfig(
    realtime=RealTimeConfig(wall_clock_guard=False), decision=DecisionConfig(keep_to_cruise=False)
)
"""The follow references alone: the scene tests below run the ADS above v_C (13.72 m/s)."""
"""The default MPC deciding by its iteration budgets alone: these tests are about decisions, and a
loaded machine must not make a step fall back (test_deadline.py tests the clock)."""

L = 4.6
HALF = L  # half of the two lengths (both 4.6 m)
P = StrategyParams()


def car(vid, s, v, *, d=1.75, in_lane=True, length=L):
    return SurroundingVehicle(vid, VehicleState(s, v), d_m=d, length_m=length, in_ego_lane=in_lane)


def scene_obs(*others, v_ego=14.0, a_ego=0.0, t=0.0, left=3.5):
    return Observation(
        t_s=t,
        ego=VehicleState(0.0, v_ego, a_ego),
        others=tuple(others),
        ego_length_m=L,
        lane_boundary_d_m=0.0,
        lane_left_boundary_d_m=left,
    )


def line(t0, s0, v, d0, d_rate, *, horizon=10.0, dt=0.1, margin=0.0, d_max=1.75):
    t = t0 + dt * np.arange(1, round(horizon / dt) + 1)
    tau = t - t0
    return Prediction(
        t_s=t,
        s_m=s0 + v * tau,
        d_m=np.minimum(d0 + d_rate * tau, d_max),
        v_mps=np.full_like(t, v),
        s_margin_m=np.full_like(t, margin),
        d_margin_m=np.zeros_like(t),
        predictor="test",
    )


# -- one vehicle: the commands of the planners before scenes ---------------------------------------


def _sequences():
    z = np.load(GOLDEN)
    for k in range(int(z["n_sequences"])):
        yield k, {n[len(f"s{k}_") :]: z[n] for n in z.files if n.startswith(f"s{k}_")}


def test_one_vehicle_scenes_give_the_stored_qp_data():
    """Every step of the 10 sequences: the QP (q, l, u) equals that of the planners of c63de1f.

    ``tests/planning/golden/make_qp_digest.py``; a direct computation, so it holds on any CPU.
    Those planners had no ``yield_gap_m`` (it changes the steps with a slow merger: below), no
    cruise cap (``keep_to_cruise``: it changes the steps whose follow references lie beyond
    cruising's) and braked at ``a_d`` in RTA (``braking="maximum"``): the paper's preset,
    :meth:`MPCConfig.paper`."""
    z = np.load(QP_DIGEST)
    planner = MPCPlanner(MPCConfig.paper(decision=DecisionConfig(keep_to_cruise=False, yield_gap_m=0.0)))
    n_steps = 0
    for k, seq in enumerate(qp_sequences()):
        proj, norm = digest(qp_vectors(planner, seq))
        np.testing.assert_allclose(norm, z[f"s{k}_norm"], rtol=1e-9, atol=0)
        scale = z[f"s{k}_norm"][:, None]
        assert np.max(np.abs(proj - z[f"s{k}_proj"]) / scale) <= 1e-9, k
        n_steps += len(norm)
    assert n_steps == 1200


def test_the_yield_gap_changes_only_the_steps_with_a_slow_merger():
    """The default MPCPlanner (yield_gap_m = 4 m) on the stored steps: where it keeps no extra
    room its QP data are those without the yield gap; 32 of the 1200 steps keep some."""
    default = MPCPlanner(MPCConfig.paper())
    plain = MPCPlanner(MPCConfig.paper(decision=DecisionConfig(keep_to_cruise=False, yield_gap_m=0.0)))
    n_room = 0
    for seq in qp_sequences():
        for i in range(len(seq["t"])):
            default.reset()
            plain.reset()
            inputs = step_inputs(seq, i)
            a, b = default.qp_data(*inputs), plain.qp_data(*inputs)
            if a.headway_room_m is None:
                assert a.situation.state == b.situation.state
                np.testing.assert_array_equal(a.upper, b.upper)
                np.testing.assert_array_equal(a.q, b.q)
            else:
                n_room += 1
                assert a.situation.state is DrivingState.AIA
                assert np.all(a.upper <= b.upper)
    assert n_room == 32


OSQP_ACCURACY_MPS2 = 0.25
"""How far a command of OSQP at the MPC's tolerances (eps_abs = eps_rel = 1e-3) may lie from the
exact optimum of its step's QP. OSQP stops on its residuals, not on the distance to the optimum;
on the 1200 steps of the golden sequences that distance was at most 0.200 m/s^2 (median 0.0017,
p99 0.151), for the stored commands and for a replay alike; the tolerance is that maximum with a
quarter more. Which iterate OSQP stops at depends on the CPU's last bits, so the stored commands
are compared with the optimum, which does not."""


def test_one_vehicle_scenes_give_the_stored_decisions():
    """10 recorded sequences (tests/planning/golden/make_one_vehicle.py, planners of c63de1f).

    The planners of c63de1f warm-started each solve from the unshifted previous solution, so the
    MPC replays them with ``shift_warm_start=False``; ``test_warm_start.py`` compares the default
    (shifted) warm start with it. States and statuses are discrete: identical. The rule planner's
    commands are closed-form arithmetic: identical to 1e-9. The MPC's commands are OSQP's answers
    at its tolerances, whose last bits (and so the iteration it stops at) depend on the CPU: the
    stored ones (made on an Intel Xeon) and the replayed ones are each compared with the exact
    optimum of the step's QP (Clarabel, on the same QP data, which the test above checks
    exactly), within :data:`OSQP_ACCURACY_MPS2`."""
    seqs = list(_sequences())
    assert len(seqs) == 10
    kinds = {str(seq["kind"]) for _, seq in seqs}
    assert kinds == {"oracle", "cv", "none"}
    osqp_only = RealTimeConfig(bounded_solver=None, deadline_ms=None)
    states = set()
    stored, replayed = [], []
    for _, seq in seqs:
        out = replay(seq, MPCConfig.paper(realtime=osqp_only))
        exact = replay(seq, MPCConfig.paper(realtime=osqp_only, solver=SolverConfig(backend="clarabel")))
        assert np.max(np.abs(out["rule_a"] - seq["rule_a"])) <= 1e-9
        assert (out["mpc_state"] == seq["mpc_state"]).all()
        assert (exact["mpc_state"] == seq["mpc_state"]).all()
        assert (out["rule_state"] == seq["rule_state"]).all()
        assert (out["mpc_status"] == seq["mpc_status"]).all()
        stored.append(np.abs(seq["mpc_a"] - exact["mpc_a"]))
        replayed.append(np.abs(out["mpc_a"] - exact["mpc_a"]))
        states |= {str(s) for s in seq["mpc_state"]}
    assert states == {"cruise", "follow", "aia", "rta"}  # the reference covers every state
    for deltas in (np.concatenate(stored), np.concatenate(replayed)):
        assert np.max(deltas) <= OSQP_ACCURACY_MPS2
        assert np.mean(deltas <= 0.02) >= 0.9  # most steps far closer (p90 0.009 measured)


# -- several vehicles, one QP ----------------------------------------------------------------------


def test_a_braking_leader_is_taken_to_brake_until_it_stops():
    """The headway bound follows a braking leader's braking path, not CV (planning.decision)."""
    braking = SurroundingVehicle(1, VehicleState(30.0, 12.0, -2.0), d_m=1.75, length_m=L, in_ego_lane=True)
    steady = car(1, 30.0, 12.0)
    planner = MPCPlanner(UNCAPPED)
    t = planner._t_rel
    t_stop = np.minimum(t, 6.0)
    s_brake = 30.0 + 12.0 * t_stop - t_stop**2
    for pred in (None, line(0.0, 30.0, 12.0, 1.75, 0.0)):  # constant speed, or a CV forecast
        data = planner.qp_data(scene_obs(braking, v_ego=15.0), pred)
        bound = data.upper[planner.layout.rows_headway]
        np.testing.assert_allclose(
            bound, s_brake - HALF - P.d_s0_m - planner.config.safety.headway_buffer_m, atol=1e-9
        )
        res = planner.plan(scene_obs(braking, v_ego=15.0), pred)
        planner.reset()
        plain = planner.plan(scene_obs(steady, v_ego=15.0), pred)
        planner.reset()
        assert res.accel_mps2 < plain.accel_mps2 - 0.2  # it brakes for the stop ahead
    # accelerating leaders and braking mergers keep their forecast
    faster = SurroundingVehicle(1, VehicleState(30.0, 12.0, 1.0), d_m=1.75, length_m=L, in_ego_lane=True)
    np.testing.assert_array_equal(
        planner.qp_data(scene_obs(faster, v_ego=15.0), None).upper,
        planner.qp_data(scene_obs(steady, v_ego=15.0), None).upper,
    )
    merger = SurroundingVehicle(2, VehicleState(10.0, 12.0, -2.0), d_m=-1.75, length_m=L, in_ego_lane=False)
    merger0 = SurroundingVehicle(2, VehicleState(10.0, 12.0), d_m=-1.75, length_m=L, in_ego_lane=False)
    fc = {2: line(0.0, 10.0, 12.0, -1.75, 1.0)}
    np.testing.assert_array_equal(
        planner.qp_data(scene_obs(merger, v_ego=15.0), fc).upper,
        planner.qp_data(scene_obs(merger0, v_ego=15.0), fc).upper,
    )


def test_a_margin_never_puts_the_bound_behind_where_the_vehicle_is_or_was_bound_to_be():
    """ŝ − margin floored at the station and kept non-decreasing (planning.decision)."""
    slow = car(1, 40.0, 2.0)
    pred = line(0.0, 40.0, 2.0, 1.75, 0.0)
    grow = {1: replace(pred, s_margin_m=6.0 * (pred.t_s - pred.t_s[0]))}  # 6 m/s of margin, 2 m/s of motion
    obs = scene_obs(slow, v_ego=5.0)
    planner = MPCPlanner(UNCLOCKED)
    lay = planner.layout
    t = planner._t_rel
    bound = planner.qp_data(obs, grow).upper[lay.rows_headway]
    floor = 40.0 - HALF - P.d_s0_m - planner.config.safety.headway_buffer_m
    assert np.all(np.diff(bound) >= -1e-12) and bound.min() >= floor - 1e-12
    # the margin outgrows the motion everywhere: the first step's bound (margin 0 there) holds on
    np.testing.assert_allclose(bound, floor + 2.0 * 0.1, atol=1e-9)
    since = t - t[0]  # the margins grow from the forecast's first step, the QP's first
    raw_bound = floor + 2.0 * since - 6.0 * since  # ŝ − margin as forecast
    assert raw_bound[-1] < floor - 35.0  # taken as it is, the bound would fall behind the vehicle at 4 m/s
    # a margin slower than the motion, and no margin, are kept as they are
    for m in (0.0, 0.5):
        fc = {1: replace(pred, s_margin_m=m * (pred.t_s - pred.t_s[0]))}
        np.testing.assert_allclose(
            planner.qp_data(obs, fc).upper[lay.rows_headway], floor + 2.0 * t - m * since, rtol=0.0, atol=1e-9
        )
    # braking at comfort keeps the floored bound: no escalation
    assert not planner.plan(obs, grow).braking_escalated


def test_two_leaders_the_lower_bound_binds_at_each_step():
    # B is nearer and faster, A farther and slower: B binds for t < 2.5 s, A after
    a, b = car(1, 30.0, 10.0), car(2, 20.0, 14.0)
    planner = MPCPlanner(UNCAPPED)
    obs = scene_obs(a, b)
    data = planner.qp_data(obs, None)
    lay = planner.layout
    t = planner._t_rel
    bound_a = 30.0 + 10.0 * t - HALF - P.d_s0_m - planner.config.safety.headway_buffer_m
    bound_b = 20.0 + 14.0 * t - HALF - P.d_s0_m - planner.config.safety.headway_buffer_m
    np.testing.assert_allclose(data.upper[lay.rows_headway], np.minimum(bound_a, bound_b), atol=1e-12)
    assert data.situation.state is DrivingState.FOLLOW
    # the distance reference follows the binding vehicle: y_ref = rear − D_f0
    y_ref = np.minimum(30.0 + 10.0 * t, 20.0 + 14.0 * t) - HALF - P.d_f0_m
    q_s = data.q[lay.s(np.arange(1, lay.n_steps + 1))]
    np.testing.assert_allclose(q_s, -2 * planner.config.weights.w_y * y_ref, atol=1e-12)
    res = planner.plan(obs, None)
    assert res.critical_vehicle_id == 2  # tie in FOLLOW: the nearer one
    assert res.vehicle_states == {1: DrivingState.FOLLOW, 2: DrivingState.FOLLOW}
    lhs = res.planned_s_m + P.ds_coef_s * res.planned_v_mps
    assert np.all(lhs <= np.minimum(bound_a, bound_b) + 0.06)
    # the same QP structure whatever the number of vehicles
    assert planner.P.shape[0] == lay.n_var and data.q.shape == (lay.n_var,)


def test_a_merger_behind_a_slower_leader():
    # leader 40 m ahead at 10 m/s in the lane; a merger beside-ahead at 12 m/s enters at t = 2.9 s
    leader = car(1, 45.0, 10.0)
    merger = car(2, 15.0, 12.0, d=-1.75, in_lane=False)
    obs = scene_obs(leader, merger, v_ego=13.72)
    pred = {2: line(0.0, 15.0, 12.0, -1.75, 0.6)}
    planner = MPCPlanner(UNCLOCKED)
    data = planner.qp_data(obs, pred)
    scene = data.scene
    assert scene.roles == {1: Role.LEADER, 2: Role.MERGER}
    assert scene.state is DrivingState.AIA and scene.critical_id == 2
    t_merge = scene.critical.situation.t_merge_s
    assert t_merge == pytest.approx(3.0, abs=0.051)  # d = -1.75 + 0.6 t crosses 0 at 2.92 s
    lay = planner.layout
    t = planner._t_rel
    buf = P.d_s0_m + planner.config.safety.headway_buffer_m
    lead_bound = 45.0 + 10.0 * t - HALF - buf
    merge_bound = np.where(t >= t_merge - 1e-9, 15.0 + 12.0 * t - HALF - buf, BIG)
    np.testing.assert_allclose(data.upper[lay.rows_headway], np.minimum(lead_bound, merge_bound), atol=1e-9)
    before = t < t_merge - 1e-9
    np.testing.assert_allclose(data.upper[lay.rows_headway][before], lead_bound[before], atol=1e-9)
    res = planner.plan(obs, pred)
    assert res.state is DrivingState.AIA and res.critical_vehicle_id == 2
    assert res.accel_mps2 < 0.0  # it makes room before the merge
    lhs = res.planned_s_m + P.ds_coef_s * res.planned_v_mps
    assert np.all(lhs <= np.minimum(lead_bound, merge_bound) + 0.6)  # the soft row holds (slack ≤ 0.5)
    rule = RuleBasedPlanner().plan(obs, pred)
    assert rule.state is DrivingState.AIA and rule.critical_vehicle_id == 2


def test_roles_in_the_lane_band():
    ego_lane = car(1, 30.0, 14.0)
    follower = car(2, -20.0, 15.0)
    further_back = car(3, -60.0, 15.0)
    left_lane = car(4, 10.0, 14.0, d=5.25, in_lane=False)
    left_merger = car(5, 12.0, 14.0, d=5.25, in_lane=False)
    wholly_behind_merger = car(6, -30.0, 14.0, d=-1.75, in_lane=False)
    obs = scene_obs(ego_lane, follower, further_back, left_lane, left_merger, wholly_behind_merger)
    preds = {
        4: line(0.0, 10.0, 14.0, 5.25, 0.0, d_max=9.0),  # keeps its lane
        5: line(0.0, 12.0, 14.0, 5.25, -0.7, d_max=9.0),  # moves right into the ADS's lane
        6: line(0.0, -30.0, 14.0, -1.75, 0.7),
    }
    scene = assess_scene(obs, predictions_by_id(obs, preds), P, {})
    assert scene.roles == {
        1: Role.LEADER,
        2: Role.FOLLOWER,
        3: Role.OTHER,
        4: Role.OTHER,
        5: Role.MERGER,
        6: Role.OTHER,
    }
    assert scene.follower is follower
    rear_gap = 20.0 - L
    assert scene.rear_gap_m == pytest.approx(rear_gap)
    assert scene.rear_ttc_s == pytest.approx(rear_gap / 1.0)
    # without the left boundary (the two-body default) vehicle 4 would count as entering at once
    wide = Observation(t_s=0.0, ego=obs.ego, others=obs.others, ego_length_m=L)
    assert assess_scene(wide, predictions_by_id(wide, preds), P, {}).roles[4] == Role.MERGER


def test_a_vehicle_on_the_left_lane_line_is_a_leader_by_its_body():
    # centre 0.2 m left of the lane, body (1.8 m wide) 0.7 m into it: in the way now
    on_line = car(1, 12.0, 9.0, d=3.70, in_lane=False)
    clear = car(2, 30.0, 9.0, d=4.35, in_lane=False)  # body 0.05 m over the line: on it, not in the lane
    narrow = car(3, 50.0, 9.0, d=3.70, in_lane=False)
    narrow = SurroundingVehicle(3, narrow.state, d_m=3.70, length_m=L, in_ego_lane=False, width_m=0.3)
    ramp_side = car(4, 12.0, 9.0, d=-0.2, in_lane=False)  # merge boundary: the centre counts
    obs = scene_obs(on_line, clear, narrow, ramp_side)
    assert [occupies_lane(obs, o) for o in obs.others] == [True, False, False, False]
    scene = assess_scene(obs, {}, P, {})
    assert scene.roles == {1: Role.LEADER, 2: Role.OTHER, 3: Role.OTHER, 4: Role.OTHER}
    assert scene.state is DrivingState.RTA and scene.critical_id == 1  # gap 7.4 m at 14 m/s
    res = MPCPlanner(UNCLOCKED).plan(obs, None)
    assert res.state is DrivingState.RTA and res.critical_vehicle_id == 1
    assert RuleBasedPlanner().plan(obs, None).critical_vehicle_id == 1
    # without a left boundary (the two-body replay) nothing changes
    wide = Observation(t_s=0.0, ego=obs.ego, others=obs.others, ego_length_m=L)
    assert not any(occupies_lane(wide, o) for o in wide.others)
    with pytest.raises(ConfigError, match="width_m"):
        SurroundingVehicle(5, VehicleState(0.0, 1.0), d_m=0.0, length_m=L, in_ego_lane=True, width_m=-1.0)


def test_scene_state_is_the_most_severe():
    far = car(1, 60.0, 14.0)  # FOLLOW (D_S < gap <= D_C)
    near = car(2, 8.0, 10.0)  # RTA (gap 3.4 m)
    res = MPCPlanner(UNCLOCKED).plan(scene_obs(far, near), None)
    assert res.state is DrivingState.RTA and res.critical_vehicle_id == 2
    assert res.vehicle_states == {1: DrivingState.FOLLOW, 2: DrivingState.RTA}
    rule = RuleBasedPlanner()
    r = rule.plan(scene_obs(far, near), None)
    assert r.state is DrivingState.RTA and r.critical_vehicle_id == 2
    assert MPCPlanner(UNCLOCKED).plan(scene_obs(), None).critical_vehicle_id is None


def test_rule_planner_takes_the_most_restrictive_reference():
    a, b = car(1, 40.0, 12.0), car(2, 30.0, 13.0)  # both FOLLOW at v = 14
    rule = RuleBasedPlanner(keep_to_cruise=False)
    res = rule.plan(scene_obs(a, b), None)
    gap_a, gap_b = 40.0 - L, 30.0 - L
    ref = min(12.0 + P.delta_per_s * (gap_a - P.d_f(14.0)), 13.0 + P.delta_per_s * (gap_b - P.d_f(14.0)))
    assert res.v_ref_mps == pytest.approx(ref)
    assert res.state is DrivingState.FOLLOW


# -- a follower close behind ------------------------------------------------------------------------


def test_close_follower_keeps_comfort_braking_when_it_suffices():
    # RTA (gap 8 m < D_S = 10.8 m) but closing slowly: comfort braking avoids contact
    leader = car(1, 8.0 + L, 13.0)
    follower = car(2, -(4.0 + L), 15.0)  # 4 m behind, closing at 1 m/s: rear TTC 4 s, inside D_S(15)
    obs = scene_obs(leader, follower)
    guarded = MPCPlanner(UNCLOCKED).plan(obs, None)
    comfort_step = -P.jerk_max_mps3 * 0.1  # the most the comfort jerk allows in one step from a = 0
    assert guarded.state is DrivingState.RTA and guarded.rear_limited
    assert guarded.accel_mps2 >= comfort_step - 1e-6
    alone = MPCPlanner(UNCLOCKED).plan(scene_obs(leader), None)
    assert not alone.rear_limited  # no follower: RTA's braking bounds
    assert alone.accel_mps2 < comfort_step - 0.1  # RTA's braking jerk
    far = MPCPlanner(UNCLOCKED).plan(scene_obs(leader, car(2, -(40.0 + L), 15.0)), None)
    assert not far.rear_limited  # a follower far behind (rear TTC 20 s, outside D_S) is not close
    lay = MPCPlanner(UNCLOCKED).layout
    data = MPCPlanner(UNCLOCKED).qp_data(scene_obs(leader), None)
    assert data.lower[lay.rows_jerk][0] == -P.jerk_emergency_mps3
    assert MPCPlanner(UNCLOCKED).qp_data(obs, None).lower[lay.rows_jerk][0] == -P.jerk_max_mps3


def test_close_follower_does_not_stop_braking_that_avoids_a_collision():
    leader = car(1, 3.0 + L, 6.0)  # 3 m ahead, closing at 8 m/s: comfort braking cannot avoid it
    follower = car(2, -(3.0 + L), 14.0)
    res = MPCPlanner(UNCLOCKED).plan(scene_obs(leader, follower), None)
    assert res.state is DrivingState.RTA and not res.rear_limited
    assert res.accel_mps2 < -P.jerk_max_mps3 * 0.1 - 0.1  # harder than comfort braking can start


# -- forecasts: checks and the extension rule -------------------------------------------------------


def test_bad_scene_input_is_a_config_error_naming_the_vehicle():
    with pytest.raises(ConfigError, match="vehicle id 3 appears 2 times"):
        scene_obs(car(3, 10.0, 14.0), car(3, 20.0, 14.0))
    obs = scene_obs(car(1, 20.0, 14.0))
    planner = MPCPlanner(UNCLOCKED)
    with pytest.raises(ConfigError, match=r"vehicle 9, which is not in Observation\.others"):
        planner.plan(obs, {9: line(0.0, 20.0, 14.0, 1.75, 0.0)})
    stale = line(-1.0, 20.0, 14.0, 1.75, 0.0)  # made a second ago: first step at -0.9 s
    with pytest.raises(ConfigError, match="vehicle 1 is stale"):
        planner.plan(obs, {1: stale})
    with pytest.raises(ConfigError, match="vehicle 1 is stale"):
        RuleBasedPlanner().plan(obs, stale)  # a single forecast is checked too
    with pytest.raises(ConfigError, match="vehicle 1 is a str"):
        planner.plan(obs, {1: "soon"})
    empty = Prediction(*(np.zeros(0) for _ in range(6)), predictor="empty")
    with pytest.raises(ConfigError, match="vehicle 1 has no step"):
        planner.plan(obs, {1: empty})
    with pytest.raises(ConfigError, match="mapping vehicle id"):
        planner.plan(obs, [line(0.0, 20.0, 14.0, 1.75, 0.0)])
    with pytest.raises(ConfigError, match="left of"):
        Observation(t_s=0.0, ego=VehicleState(0.0, 1.0), lane_boundary_d_m=1.0, lane_left_boundary_d_m=0.0)


def test_a_single_forecast_without_vehicles_is_ignored():
    res = MPCPlanner(UNCLOCKED).plan(scene_obs(), line(0.0, 20.0, 14.0, 1.75, 0.0))
    assert res.state is DrivingState.CRUISE


def test_short_forecast_is_extended_at_constant_speed_with_a_growing_margin():
    pred = line(0.0, 20.0, 12.0, 1.75, 0.0, horizon=3.0, margin=0.4)  # ends at 3.0 s
    t = 0.1 * np.arange(1, 101)
    s, v, m = future_on(pred, t)
    inside = t <= 3.0 + 1e-12
    np.testing.assert_allclose(s[inside], 20.0 + 12.0 * t[inside], atol=1e-9)
    np.testing.assert_allclose(s[~inside], 20.0 + 12.0 * t[~inside], atol=1e-9)  # not held at 56 m
    np.testing.assert_allclose(v, 12.0)
    np.testing.assert_allclose(m[~inside], 0.4 + EXTENSION_MARGIN_RATE_MPS * (t[~inside] - 3.0), atol=1e-9)
    # a forecast whose own margin grows faster keeps its rate
    t3 = 0.1 * np.arange(1, 31)
    fast = Prediction(t3, 20 + 12 * t3, np.full_like(t3, 1.75), np.full_like(t3, 12.0), 2.0 * t3, 0 * t3, "p")
    _, _, m2 = future_on(fast, t)
    assert m2[-1] == pytest.approx(6.0 + 2.0 * 7.0, rel=1e-9)  # (6.0 - 0.2) / (3.0 - 0.1) = 2 m/s
    # in the QP: the leader's bound keeps moving past the forecast's end
    planner = MPCPlanner(UNCLOCKED)
    data = planner.qp_data(scene_obs(car(1, 20.0, 12.0)), {1: pred})
    ub = data.upper[planner.layout.rows_headway]
    expect = 20.0 + 12.0 * t - HALF - 1.5 - m
    np.testing.assert_allclose(ub, expect, atol=1e-9)


# -- invariants over random scenes ------------------------------------------------------------------

_state = st.fixed_dictionaries(
    {
        "s": st.floats(-300.0, 300.0),
        "v": st.floats(0.0, 45.0),
        "d": st.floats(-6.0, 9.0),
        "length": st.floats(2.5, 20.0),
        "predict": st.booleans(),
        "d_rate": st.floats(-2.0, 2.0),
        "a": st.floats(-8.0, 4.0),
    }
)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    vehicles=st.lists(_state, min_size=0, max_size=30),
    v_ego=st.floats(0.0, 35.0),
    a_ego=st.floats(-6.0, 2.0),
    t0=st.floats(0.0, 1e4),
)
def test_random_scenes_always_give_a_feasible_command(vehicles, v_ego, a_ego, t0):
    others, preds = [], {}
    for i, x in enumerate(vehicles):
        in_lane = 0.0 <= x["d"] < 3.5
        others.append(car(i, x["s"], x["v"], d=x["d"], in_lane=in_lane, length=x["length"]))
        if x["predict"]:
            t = t0 + 0.1 * np.arange(1, 101)
            tau = t - t0
            v = np.maximum(x["v"] + x["a"] * tau, 0.0)
            preds[i] = Prediction(
                t_s=t,
                s_m=x["s"] + np.cumsum(v) * 0.1,
                d_m=x["d"] + x["d_rate"] * tau,
                v_mps=v,
                s_margin_m=0.3 * tau,
                d_margin_m=0.05 * tau,
                predictor="random",
            )
    obs = Observation(
        t_s=t0,
        ego=VehicleState(0.0, v_ego, a_ego),
        others=tuple(others),
        ego_length_m=L,
        lane_left_boundary_d_m=3.5,
    )
    mpc = MPCPlanner(UNCLOCKED)
    data = mpc.qp_data(obs, preds)  # raises ConfigError if any l > u
    assert np.all(data.lower <= data.upper)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SolverFallbackWarning)
        for planner in (mpc, RuleBasedPlanner()):
            res = planner.plan(obs, preds)
            assert np.isfinite(res.accel_mps2)
            assert -P.a_d_mps2 - 1e-9 <= res.accel_mps2 <= P.a_max_mps2 + 1e-9
            if res.critical_vehicle_id is not None:
                assert res.vehicle_states[res.critical_vehicle_id] is res.state


def test_a_likely_merge_counts_before_the_mean_trajectory_enters():
    # a vehicle waiting beside the ADS's lane: its mean forecast stays out (d -1.75), but its merge
    # probability reaches p* = 0.3 at 2 s and 0.9 at 4 s
    mean = line(0.0, 15.0, 12.0, -1.75, 0.0)
    p = np.clip((mean.t_s - 1.0) / 3.0 * 0.9, 0.0, 0.9)
    with_p = replace(mean, p_merge=np.maximum.accumulate(p))
    merger = car(7, 15.0, 12.0, d=-1.75, in_lane=False)
    obs = scene_obs(merger)
    assert assess_scene(obs, {7: mean}, P, {}).roles[7] is Role.OTHER  # the mean alone misses it
    scene = assess_scene(obs, {7: with_p}, P, {})
    assert scene.roles[7] is Role.MERGER and scene.state is DrivingState.AIA
    t_hit = float(with_p.t_s[np.argmax(with_p.p_merge >= P.merge_probability_threshold)])
    assert scene.critical is not None and scene.critical.situation.t_merge_s == pytest.approx(t_hit)
    # a higher threshold waits for more evidence; above every probability, the mean decides again
    late = assess_scene(obs, {7: with_p}, replace(P, merge_probability_threshold=0.8), {})
    assert late.critical is not None and late.critical.situation.t_merge_s > t_hit
    never = assess_scene(obs, {7: with_p}, replace(P, merge_probability_threshold=0.95), {})
    assert never.roles[7] is Role.OTHER
    # the same with two outside vehicles (the stacked path of the scene)
    other = car(8, 60.0, 10.0, d=-1.75, in_lane=False)
    two = assess_scene(scene_obs(merger, other), {7: with_p, 8: line(0.0, 60.0, 10.0, -1.75, 0.0)}, P, {})
    assert two.roles[7] is Role.MERGER and two.roles[8] is Role.OTHER
    with pytest.raises(ConfigError, match="merge_probability_threshold"):
        StrategyParams(merge_probability_threshold=1.5)


def test_a_slow_merger_gets_the_yield_gap_and_a_fast_one_the_plain_bound():
    """MPCConfig.yield_gap_m: toward a slow merger the ADS keeps D_s0 + buffer + ∂ v̂ ≥ yield_gap_m."""
    planner = MPCPlanner(UNCLOCKED)
    plain = MPCPlanner(MPCConfig(decision=DecisionConfig(yield_gap_m=0.0)))
    cfg = planner.config
    lay = planner.layout
    # a driver waiting at the end of the acceleration lane, forecast to enter at 0.8 s, 3.8 m
    # ahead of the ADS's front then: inside the yield gap (4 m), outside D_S (2.4 m at 2 m/s)
    waiting = car(2, 10.0, 0.0, d=-1.6, in_lane=False)
    fc = {2: line(0.0, 10.0, 0.0, -1.6, 2.0)}
    obs = scene_obs(waiting, v_ego=2.0)
    data, ref = planner.qp_data(obs, fc), plain.qp_data(obs, fc)
    assert data.situation.state is DrivingState.AIA
    assert ref.situation.state is DrivingState.CRUISE and ref.headway_room_m is None
    head = data.upper[lay.rows_headway]
    on = head < BIG
    assert on.any() and not on[0]
    np.testing.assert_allclose(head[on], 10.0 - HALF - cfg.decision.yield_gap_m, atol=1e-9)
    np.testing.assert_allclose(
        data.headway_room_m[on], cfg.decision.yield_gap_m - P.d_s0_m - cfg.safety.headway_buffer_m, atol=1e-12
    )
    # the plan stops with the yield gap left in front of the ADS; the rule planner's logic does not yield
    res = planner.plan(obs, fc)
    assert res.status is PlanStatus.OK and res.state is DrivingState.AIA
    # (braking as needed keeps the bound within escalate_slack_m; the paper's law to 0.05 m)
    assert res.planned_s_m[-1] <= 10.0 - HALF - cfg.decision.yield_gap_m + cfg.safety.escalate_slack_m
    paper = MPCPlanner(MPCConfig.paper(realtime=RealTimeConfig(wall_clock_guard=False))).plan(obs, fc)
    assert paper.planned_s_m[-1] <= 10.0 - HALF - cfg.decision.yield_gap_m + 0.05
    assert RuleBasedPlanner().plan(obs, fc).state is DrivingState.CRUISE
    # a vehicle merging at speed, and a stopped leader in the lane, keep the plain bound
    fast = car(2, 12.0, 12.0, d=-1.6, in_lane=False)
    fc_fast = {2: line(0.0, 12.0, 12.0, -1.6, 2.0)}
    np.testing.assert_array_equal(
        planner.qp_data(scene_obs(fast), fc_fast).upper, plain.qp_data(scene_obs(fast), fc_fast).upper
    )
    leader = car(1, 12.0, 0.0)
    np.testing.assert_array_equal(
        planner.qp_data(scene_obs(leader, v_ego=2.0), None).upper,
        plain.qp_data(scene_obs(leader, v_ego=2.0), None).upper,
    )
    with pytest.raises(ConfigError, match="yield_gap_m"):
        MPCConfig(decision=DecisionConfig(yield_gap_m=float("nan")))


def test_a_merger_the_ads_cannot_get_behind_goes_behind_it():
    """The MPC leaves a merge it cannot yield to to the merger: the standoff of docs/cosim.md.

    A driver stopped half-way through its lane change beside a standing ADS (its rear 7.9 m behind
    the ADS's front), forecast to stay there and enter the lane in 5 s: the ADS cannot get behind
    it, so it goes first instead of waiting.
    """
    beside = car(2, -3.3, 0.0, d=-0.7, in_lane=False)
    fc = {2: line(0.0, -3.3, 0.0, -0.7, 0.2)}
    obs = scene_obs(beside, v_ego=0.0)
    # the paper's decision (the rule planner's) waits for room it cannot give
    assert assess_scene(obs, fc, P, {}).state is DrivingState.AIA
    res = MPCPlanner(UNCLOCKED).plan(obs, fc)
    assert res.state is DrivingState.CRUISE and res.accel_mps2 > 0.1
    # the same driver ahead of the ADS's front, or an ADS fast enough to brake behind it: AIA as before
    ahead = car(2, 6.0, 0.0, d=-0.7, in_lane=False)
    res = MPCPlanner(UNCLOCKED).plan(scene_obs(ahead, v_ego=0.0), {2: line(0.0, 6.0, 0.0, -0.7, 0.2)})
    assert res.state is DrivingState.AIA
    moving = car(2, 20.0, 8.0, d=-0.7, in_lane=False)
    res = MPCPlanner(UNCLOCKED).plan(scene_obs(moving, v_ego=12.0), {2: line(0.0, 20.0, 8.0, -0.7, 0.2)})
    assert res.state is DrivingState.AIA


def test_can_yield_compares_braking_and_going_first():
    """can_yield: True when braking at a_d puts the ADS behind the merger's rear at the merge, or
    when even accelerating cannot put the merger wholly behind it; False only in between."""
    from mpcmerge.planning.situation import can_yield

    obs = scene_obs(v_ego=0.0)
    hdv = car(2, 0.0, 0.0, d=-0.7, in_lane=False)
    assert not can_yield(obs, hdv, -3.3, 5.0, P)  # beside: 5 s at 2 m/s² takes the ADS 25 m on
    assert can_yield(obs, hdv, 6.0, 5.0, P)  # its rear ahead of the standing ADS's front
    assert can_yield(obs, hdv, -3.3, 0.5, P)  # in 0.5 s the ADS cannot get past it either way
    fast = scene_obs(v_ego=14.0)
    assert can_yield(fast, hdv, 20.0, 1.0, P)  # braking from 14 m/s for 1 s: 11 m on, behind its rear
    assert not can_yield(fast, hdv, 4.0, 3.0, P)  # 3 s: no braking gets behind it, going first does


def test_the_conflict_probability_weighs_where_the_ads_is_when_the_vehicle_may_enter():
    """MPCConfig.conflict_probability: p_merge as the entry time's distribution. A driver waiting at
    the end of the acceleration lane, 70 m ahead of the ADS (14 m/s): its mean forecast stays out,
    its merge probability rises by 0.04 per second. p* = 0.3 is reached at 7.5 s, when the ADS
    would be past it: the p* rule sees no conflict. An entry is a conflict while the gap is below
    D_S + 14² / (2 a_comfort) = 43.5 m and the ADS not past it (1.6 to 5.3 s): probability about
    0.15, AIA at 0.1, not at 0.2."""
    mean = line(0.0, 70.0, 0.0, -1.75, 0.0)
    with_p = replace(mean, p_merge=np.minimum(0.04 * mean.t_s, 1.0))
    waiting = car(7, 70.0, 0.0, d=-1.75, in_lane=False)
    obs = scene_obs(waiting)
    assert assess_scene(obs, {7: with_p}, P, {}).roles[7] is Role.OTHER  # the p* rule
    low = assess_scene(obs, {7: with_p}, P, {}, conflict_probability=0.1)
    assert low.roles[7] is Role.MERGER and low.state is DrivingState.AIA
    t_in = low.critical.situation.t_merge_s
    window = P.d_s(14.0) + 14.0**2 / (2 * P.a_comfort_mps2)
    gap_in = 70.0 - 14.0 * t_in - HALF
    assert window - 14.0 * 0.1 <= gap_in < window  # the first step of the conflict window
    assert assess_scene(obs, {7: with_p}, P, {}, conflict_probability=0.2).roles[7] is Role.OTHER
    # in the planner: with the default (0.2) and a faster-rising probability the plan stops
    # behind the waiting driver; the p* rule cruises past it
    fast = replace(mean, p_merge=np.minimum(0.1 * mean.t_s, 1.0))
    res = MPCPlanner(UNCLOCKED).plan(obs, {7: fast})
    assert res.state is DrivingState.AIA and res.planned_s_m[-1] <= 70.0 - HALF - P.d_s0_m
    assert assess_scene(obs, {7: fast}, P, {}).state is DrivingState.CRUISE  # the p* rule (rule planner)
    with pytest.raises(ConfigError, match="p\\* rule"):
        DecisionConfig(conflict_probability=None)
    # all of the probability before the ADS arrives (entering far ahead of it): no conflict
    early = replace(mean, p_merge=np.minimum(mean.t_s, 1.0))  # all of it within 1 s
    assert assess_scene(obs, {7: early}, P, {}, conflict_probability=0.1).roles[7] is Role.OTHER
    for bad in (0.0, 1.5, float("nan")):
        with pytest.raises(ConfigError, match="conflict_probability"):
            MPCConfig(decision=DecisionConfig(conflict_probability=bad))


def test_yielding_never_speeds_the_ads_up():
    """MPCConfig.keep_to_cruise: in AIA for a driver standing at the end of the acceleration lane
    100 m ahead, the follow references alone pull the ADS (14 m/s) toward it faster than v_C; capped
    at cruising's, the plan never exceeds its own speed and slows down."""
    standing = car(7, 100.0, 0.0, d=-1.75, in_lane=False)
    fc = replace(line(0.0, 100.0, 0.0, -1.75, 0.0), p_merge=None)
    fc = replace(fc, p_merge=np.minimum(0.1 * fc.t_s, 1.0))
    obs = scene_obs(standing, v_ego=14.0)
    capped = MPCPlanner(UNCLOCKED).plan(obs, {7: fc})
    free = MPCPlanner(MPCConfig(decision=DecisionConfig(keep_to_cruise=False))).plan(obs, {7: fc})
    assert capped.state is DrivingState.AIA and free.state is DrivingState.AIA
    assert np.max(free.planned_v_mps) > P.v_cruise_mps + 1.0
    assert np.max(capped.planned_v_mps) <= 14.0 + 0.05 and capped.accel_mps2 <= free.accel_mps2
