"""The contingency MPC: branch structure, one mode = the MPC, an analytic two-mode case, random scenes."""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mpcmerge.exceptions import ConfigError
from mpcmerge.planning.base import DrivingState, Observation, PlanStatus, SurroundingVehicle, VehicleState
from mpcmerge.planning.branches import (
    Branch,
    ContingencyConfig,
    branch_weights,
    contingency_branches,
    mode_prediction,
)
from mpcmerge.planning.config import RealTimeConfig, SolverConfig
from mpcmerge.planning.contingency import ContingencyMPCPlanner
from mpcmerge.planning.mpc import MPCConfig, MPCPlanner
from mpcmerge.planning.params import StrategyParams
from mpcmerge.planning.registry import make_planner
from mpcmerge.planning.scene import assess_scene, predictions_by_id
from mpcmerge.prediction.base import Prediction

UNCLOCKED = MPCConfig(realtime=RealTimeConfig(wall_clock_guard=False))
"""The default MPC deciding by its iteration budgets alone: these tests are about decisions, and a
loaded machine must not make a step fall back (test_deadline.py tests the clock)."""

L = 4.6


def ramp_obs(gap=8.0, v_ego=14.0, v_hdv=10.0, t=0.0, s_ego=0.0, a_ego=0.0):
    hdv = SurroundingVehicle(7, VehicleState(s_ego + gap + L, v_hdv), d_m=-1.0, length_m=L, in_ego_lane=False)
    return Observation(t_s=t, ego=VehicleState(s_ego, v_ego, a_ego), others=(hdv,), ego_length_m=L)


def two_mode_prediction(obs, p_merge_mode, *, enter_rate=1.0, horizon=10.0, dt=0.1):
    """The ramp vehicle at constant speed; mode 0 stays on the ramp, mode 1 changes lane at ``enter_rate``."""
    h = obs.others[0]
    t = obs.t_s + dt * np.arange(1, round(horizon / dt) + 1)
    tau = t - obs.t_s
    s = h.state.s_m + h.state.v_mps * tau
    stay = np.stack([s, np.full_like(t, h.d_m), np.full_like(t, h.state.v_mps)], axis=1)
    merge = np.stack([s, np.minimum(h.d_m + enter_rate * tau, 1.75), np.full_like(t, h.state.v_mps)], axis=1)
    probs = np.array([1.0 - p_merge_mode, p_merge_mode])
    mean = probs[0] * stay + probs[1] * merge
    return Prediction(
        t_s=t,
        s_m=mean[:, 0],
        d_m=mean[:, 1],
        v_mps=mean[:, 2],
        s_margin_m=np.zeros_like(t),
        d_margin_m=np.zeros_like(t),
        predictor="test",
        modes=np.stack([stay, merge]),
        mode_probs=probs,
    )


def test_branch_structure_shares_the_first_input():
    planner = ContingencyMPCPlanner(
        MPCConfig(horizon_steps=40, realtime=RealTimeConfig(wall_clock_guard=False)),
        ContingencyConfig(n_branches=3, shared_steps=2),
    )
    lay, one = planner.branch_layout, planner.layout
    assert lay.n_var == 3 * one.n_var
    assert lay.n_con == 3 * one.n_con + 2 * 2
    assert planner.branch_A.shape == (lay.n_con, lay.n_var)
    assert planner.branch_P.shape == (lay.n_var, lay.n_var)
    # the coupling rows tie branch b's first jerks to the nominal's
    coupling = planner.branch_A[lay.rows_coupling].toarray()
    for r, (b, k) in enumerate([(1, 0), (1, 1), (2, 0), (2, 1)]):
        assert coupling[r, lay.var(b).start + one.j(k)] == 1.0
        assert coupling[r, one.j(k)] == -1.0
        assert np.count_nonzero(coupling[r]) == 2
    obs = ramp_obs()
    res = planner.plan(obs, two_mode_prediction(obs, 0.3))
    assert res.branches == 2  # one contingency; the third branch repeats the nominal
    x, _ = planner._bqp.last_xy
    a1 = [x[lay.var(b)][one.a(1)] for b in range(3)]
    j = [x[lay.var(b)][[one.j(0), one.j(1)]] for b in range(3)]
    np.testing.assert_allclose(a1, a1[0], atol=1e-3)  # equal to OSQP's tolerance
    np.testing.assert_allclose(j, [j[0]] * 3, atol=1e-2)
    assert res.accel_mps2 == pytest.approx(a1[0], abs=1e-9)


def test_branch_weights_floor_normalise_and_round():
    cfg = ContingencyConfig()
    w = branch_weights([0.3], cfg)
    np.testing.assert_allclose(w, [0.7, 0.3])
    np.testing.assert_allclose(branch_weights([0.01], cfg), [0.9, 0.1])  # the floor
    np.testing.assert_allclose(branch_weights([], cfg), [0.5, 0.5])  # the repeat shares the nominal's
    w3 = branch_weights([0.42], ContingencyConfig(n_branches=3))
    assert w3[1] == pytest.approx(0.4) and w3[0] == pytest.approx(w3[2]) == pytest.approx(0.3)
    assert np.all(np.abs(w3 / 0.05 - np.round(w3 / 0.05)) < 1e-9)


def test_new_weights_change_only_the_values_of_p():
    planner = ContingencyMPCPlanner(
        MPCConfig(horizon_steps=30, realtime=RealTimeConfig(wall_clock_guard=False))
    )
    p_a = planner._p_values(np.array([0.7, 0.3]))
    p_b = planner._p_values(np.array([0.9, 0.1]))
    assert (p_a.indices == p_b.indices).all() and (p_a.indptr == p_b.indptr).all()
    one = planner.layout
    # a tracking entry scales with its branch's weight, a slack entry does not
    dense_a, dense_b = p_a.toarray(), p_b.toarray()
    v1 = planner.branch_layout.var(1).start + one.v(3)
    e1 = planner.branch_layout.var(1).start + one.eps(3)
    assert dense_a[v1, v1] / dense_b[v1, v1] == pytest.approx(3.0)
    assert dense_a[e1, e1] == dense_b[e1, e1]


def test_without_modes_every_command_is_the_mpcs():
    # the clock decides nothing (MPCConfig.wall_clock_guard): the two compare exactly on a loaded machine
    cfg = MPCConfig(realtime=RealTimeConfig(wall_clock_guard=False))
    mpc, cmpc = MPCPlanner(cfg), ContingencyMPCPlanner(cfg)
    x = np.array([0.0, 14.0, 0.0])
    s_hdv, v_hdv = 30.0, 11.0
    for step in range(60):
        t = 0.1 * step
        hdv = SurroundingVehicle(
            7,
            VehicleState(s_hdv + v_hdv * t, v_hdv),
            d_m=-1.0 + 0.05 * step,
            length_m=L,
            in_ego_lane=-1.0 + 0.05 * step >= 0,
        )
        obs = Observation(t_s=t, ego=VehicleState(*x), others=(hdv,), ego_length_m=L)
        tt = t + 0.1 * np.arange(1, 101)
        pred = Prediction(
            t_s=tt,
            s_m=hdv.state.s_m + v_hdv * (tt - t),
            d_m=hdv.d_m + 0.5 * (tt - t),
            v_mps=np.full_like(tt, v_hdv),
            s_margin_m=0.05 * (tt - t),
            d_margin_m=np.zeros_like(tt),
            predictor="test",
        )
        a, b = mpc.plan(obs, pred), cmpc.plan(obs, pred)
        assert a.accel_mps2 == b.accel_mps2 and a.state is b.state and b.branches == 1
        x = np.array([x[0] + x[1] * 0.1 + 0.5 * a.accel_mps2 * 0.01, x[1] + a.accel_mps2 * 0.1, a.accel_mps2])


def test_a_single_mode_or_unlikely_modes_are_the_mpc():
    obs = ramp_obs()
    pred = two_mode_prediction(obs, 0.3)
    one = Prediction(**{**pred.__dict__, "modes": pred.modes[:1], "mode_probs": np.array([1.0])})
    unlikely = two_mode_prediction(obs, 0.05)  # below p_min
    for p in (one, unlikely):
        cfg = MPCConfig(realtime=RealTimeConfig(wall_clock_guard=False))
        a, b = MPCPlanner(cfg).plan(obs, p), ContingencyMPCPlanner(cfg).plan(obs, p)
        assert a.accel_mps2 == b.accel_mps2 and b.branches == 1 and b.binding_branch == 0


def test_a_likely_early_merge_makes_the_first_command_brake():
    """Analytic case: 70 % the ramp vehicle 8 m ahead stays, 30 % it changes lane within 1 s.

    The mean (d at 0.3 m/s) does not enter within 3 s; the MPC keeps cruising. The merging mode
    puts the vehicle 8 − 4·1 = 4 m ahead at its entry, inside D_S: its branch is in AIA and the
    shared first command brakes.
    """
    obs = ramp_obs()
    pred = two_mode_prediction(obs, 0.3)
    mpc = MPCPlanner(UNCLOCKED).plan(obs, pred)
    planner = ContingencyMPCPlanner(UNCLOCKED)
    res = planner.plan(obs, pred)
    assert mpc.state is DrivingState.CRUISE and res.state is DrivingState.CRUISE  # the nominal's
    assert res.branches == 2 and res.branch_states == (DrivingState.AIA,)
    assert res.binding_branch == 1
    assert res.accel_mps2 < mpc.accel_mps2 - 0.1
    assert res.status in (PlanStatus.OK, PlanStatus.INACCURATE)
    # which mode, and the branch's probability
    scene = assess_scene(
        obs,
        predictions_by_id(obs, pred),
        StrategyParams(),
        {},
        yield_gap_m=4.0,
        go_first=True,
        conflict_probability=0.2,
    )
    branches = contingency_branches(
        obs, {7: pred}, scene, StrategyParams(), ContingencyConfig(), yield_gap_m=4.0
    )
    assert [b.modes for b in branches] == [((7, 1),)]
    assert branches[0].probability == pytest.approx(0.3)


def test_mode_prediction_is_the_modes_path():
    obs = ramp_obs()
    pred = two_mode_prediction(obs, 0.3)
    m = mode_prediction(pred, 1, 0.5)
    np.testing.assert_array_equal(m.d_m, pred.modes[1, :, 1])
    assert m.modes is None and m.p_merge is None
    np.testing.assert_allclose(m.s_margin_m, 0.5 * pred.s_margin_m)


def test_config_validation_and_registry():
    with pytest.raises(ConfigError, match="n_branches"):
        ContingencyConfig(n_branches=1)
    with pytest.raises(ConfigError, match="braking"):
        ContingencyConfig(braking="hard")
    with pytest.raises(ConfigError, match="p_min"):
        ContingencyConfig(p_min=0.0)
    with pytest.raises(ConfigError, match="weight_floor"):
        ContingencyConfig(n_branches=3, weight_floor=0.5)
    with pytest.raises(ConfigError, match="OSQP"):
        ContingencyMPCPlanner(MPCConfig(solver=SolverConfig(backend="clarabel")))
    with pytest.raises(ConfigError, match="shared_steps"):
        ContingencyMPCPlanner(MPCConfig(horizon_steps=5), ContingencyConfig(shared_steps=5))
    planner = make_planner("cmpc")
    assert isinstance(planner, ContingencyMPCPlanner) and planner.name == "cmpc"


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    gap=st.floats(-8.0, 60.0),
    v_ego=st.floats(0.0, 25.0),
    a_ego=st.floats(-6.0, 2.0),
    v_hdv=st.floats(0.0, 25.0),
    p_mode=st.floats(0.0, 1.0),
    rate=st.floats(0.2, 2.5),
    braking=st.sampled_from(["state", "maximum"]),
    n_branches=st.sampled_from([2, 3]),
)
def test_random_two_mode_scenes_give_finite_commands_in_limits(
    gap, v_ego, a_ego, v_hdv, p_mode, rate, braking, n_branches
):
    obs = ramp_obs(gap=gap, v_ego=v_ego, v_hdv=v_hdv, a_ego=a_ego)
    pred = two_mode_prediction(obs, p_mode, enter_rate=rate)
    planner = ContingencyMPCPlanner(UNCLOCKED, ContingencyConfig(braking=braking, n_branches=n_branches))
    preds = predictions_by_id(obs, pred)
    nominal = planner.qp_data(obs, preds)
    assert np.all(nominal.lower <= nominal.upper)
    for b, branch in enumerate(
        contingency_branches(
            obs, preds, nominal.scene, planner.config.strategy, planner.contingency, yield_gap_m=4.0
        ),
        start=1,
    ):
        data = planner._branch_data(obs, branch, b)
        assert np.all(data.lower <= data.upper)
    p = planner.config.strategy
    for _ in range(3):  # a few steps: hysteresis, warm starts and weight changes
        res = planner.plan(obs, pred)
        assert np.isfinite(res.accel_mps2)
        assert -p.a_d_mps2 - 1e-9 <= res.accel_mps2 <= p.a_max_mps2 + 1e-9
        assert 1 <= res.branches <= n_branches


def test_a_branch_is_a_way_out_never_a_reason_to_go_faster():
    """A kept branch bounds the headway row more tightly than the nominal somewhere, and its
    references never exceed the nominal's."""
    obs = ramp_obs()
    pred = two_mode_prediction(obs, 0.3)
    planner = ContingencyMPCPlanner(UNCLOCKED)
    preds = predictions_by_id(obs, pred)
    nominal = planner.qp_data(obs, preds)
    (branch,) = contingency_branches(
        obs, preds, nominal.scene, planner.config.strategy, planner.contingency, yield_gap_m=4.0
    )
    data = planner._contingency_data(obs, nominal, branch, 1)
    assert data is not None
    rows = planner.layout.rows_headway
    assert np.any(data.upper[rows] < nominal.upper[rows] - 2.0)
    assert np.all(data.v_ref <= nominal.v_ref) and np.all(data.y_ref <= nominal.y_ref)
    # a "mode" that is the mean itself asks nothing more of the plan: no branch
    mean_path = np.stack([pred.s_m, pred.d_m, pred.v_mps], axis=1)[None]
    as_mode = Prediction(**{**pred.__dict__, "modes": mean_path, "mode_probs": np.array([1.0])})
    same = Branch({7: mode_prediction(as_mode, 0)}, 0.5, ((7, 0),))
    assert planner._contingency_data(obs, nominal, same, 1) is None


def test_the_step_after_a_branched_one_warm_starts_from_its_nominal_branch():
    """Branched, then single, then branched steps: every step solves, and the single QP's warm
    start is the nominal branch of the branched solution shifted by one step."""
    planner = ContingencyMPCPlanner(UNCLOCKED)
    seen = []
    for step, p_mode in enumerate([0.3, 0.05, 0.3, 0.3]):
        obs = ramp_obs(t=0.1 * step, s_ego=1.4 * step)
        res = planner.plan(obs, two_mode_prediction(obs, p_mode))
        seen.append(res.branches)
        assert res.status in (PlanStatus.OK, PlanStatus.INACCURATE)
        x, y, origin, t = planner._last_step
        assert len(x) == planner.layout.n_var and len(y) == planner.layout.n_con
        assert t == pytest.approx(obs.t_s) and origin == pytest.approx(obs.ego.s_m)
    assert seen == [2, 1, 2, 2]


def test_a_failed_escalation_keeps_the_first_branched_solution(monkeypatch):
    obs = ramp_obs()
    pred = two_mode_prediction(obs, 0.3)
    planner = ContingencyMPCPlanner(
        MPCConfig(realtime=RealTimeConfig(bounded_solver=None, deadline_ms=None))
    )  # OSQP's own solves
    real = planner._bqp.solve_checked
    calls = []

    def second_fails(q, lower, upper, **kw):
        calls.append(1)
        if len(calls) == 2:
            planner._bqp.forget()
            return None, "primal infeasible", 10, False
        return real(q, lower, upper, **kw)

    monkeypatch.setattr(planner._bqp, "solve_checked", second_fails)
    monkeypatch.setattr(planner, "_slack_needed", lambda z_b: 1.0)  # every branch "needs slack"
    res = planner.plan(obs, pred)
    assert len(calls) == 2
    assert res.branches == 2 and res.status in (PlanStatus.OK, PlanStatus.INACCURATE)
    assert planner._branch_last is not None and np.isfinite(res.accel_mps2)


def test_no_branched_solution_gives_the_mpcs_step(monkeypatch):
    obs = ramp_obs()
    pred = two_mode_prediction(obs, 0.3)
    planner = ContingencyMPCPlanner(MPCConfig(realtime=RealTimeConfig(bounded_solver=None, deadline_ms=None)))

    def fails(q, lower, upper, **kw):
        return None, "primal infeasible", 10, False

    monkeypatch.setattr(planner._bqp, "solve_checked", fails)
    res = planner.plan(obs, pred)
    expected = MPCPlanner(MPCConfig(realtime=RealTimeConfig(bounded_solver=None, deadline_ms=None))).plan(
        obs, pred
    )
    assert res.accel_mps2 == expected.accel_mps2 and res.status is expected.status
    assert res.branches == 2 and res.binding_branch == 0 and planner.n_fallbacks == 0
