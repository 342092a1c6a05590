import warnings

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mpcmerge.exceptions import ConfigError
from mpcmerge.planning.base import DrivingState, Observation, PlanStatus, SurroundingVehicle, VehicleState
from mpcmerge.planning.config import DecisionConfig, RealTimeConfig, SafetyConfig, SolverConfig
from mpcmerge.planning.model import actuator_lag_model, jerk_integrator
from mpcmerge.planning.mpc import MPCConfig, MPCPlanner, SolverFallbackWarning
from mpcmerge.planning.params import StrategyParams
from mpcmerge.planning.qp import BIG, QPLayout, QPWeights, build_matrices, cost_vector
from mpcmerge.prediction.base import Prediction

UNCLOCKED = MPCConfig(realtime=RealTimeConfig(wall_clock_guard=False))
"""The default MPC deciding by its iteration budgets alone: these tests are about decisions, and a
loaded machine must not make a step fall back (test_deadline.py tests the clock)."""

OSQP_ONLY = {"realtime": RealTimeConfig(bounded_solver=None, deadline_ms=None)}
"""OSQP's own solves and budgets (the default's deadline and bounded solver:
tests/planning/test_deadline.py)."""


def obs_with_hdv(gap=20.0, v_ego=14.0, a_ego=0.0, v_hdv=14.0, in_lane=True, d=1.0, t=0.0):
    L = 4.6
    hdv = SurroundingVehicle(
        7, VehicleState(gap + L, v_hdv), d_m=d if in_lane else -1.0, length_m=L, in_ego_lane=in_lane
    )
    return Observation(t_s=t, ego=VehicleState(0.0, v_ego, a_ego), others=(hdv,), ego_length_m=L)


def straight_prediction(t0, s0, v, d0, d_rate, horizon=10.0, dt=0.1, margin=0.0):
    t = t0 + dt * np.arange(1, round(horizon / dt) + 1)
    return Prediction(
        t_s=t,
        s_m=s0 + v * (t - t0),
        d_m=d0 + d_rate * (t - t0),
        v_mps=np.full_like(t, v),
        s_margin_m=np.full_like(t, margin),
        d_margin_m=np.zeros_like(t),
        predictor="test",
    )


def test_discretisation_is_exact():
    dt = 0.1
    a, b = jerk_integrator(dt)
    np.testing.assert_allclose(a, [[1, dt, dt**2 / 2], [0, 1, dt], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(b[:, 0], [dt**3 / 6, dt**2 / 2, dt], atol=1e-12)
    a0, b0 = actuator_lag_model(dt, 0.0)
    x = a0 @ np.array([0.0, 10.0, -3.0]) + b0[:, 0] * 1.0
    np.testing.assert_allclose(x, [10 * dt + 0.5 * dt**2, 10 + dt, 1.0])
    al, bl = actuator_lag_model(dt, 0.5)
    assert al[2, 2] == pytest.approx(np.exp(-dt / 0.5))  # first-order lag pole
    assert bl[2, 0] == pytest.approx(1 - np.exp(-dt / 0.5))


def finite_horizon_lqr(a, b, q, r, n):
    """Riccati recursion for min sum_{k=1}^{N} x'Qx + sum_{k=0}^{N-1} r u^2; returns gains K_0..K_{N-1}."""
    p = q.copy()
    gains = []
    for _ in range(n):
        k = np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)
        gains.append(k)
        p = q + a.T @ p @ (a - b @ k)
    return gains[::-1]


def test_unconstrained_mpc_equals_finite_horizon_lqr():
    n, dt = 30, 0.1
    w = QPWeights(w_v=1.0, w_a=0.5, w_j=0.5, w_y=0.2, tau_s=0.3, w_e1=0.0, w_e2=1.0)
    layout = QPLayout(n_steps=n, with_ttc_row=False)
    a, b = jerk_integrator(dt)
    p_mat, a_mat = build_matrices(layout, a, b, w, ds_coef_s=0.7)
    q = cost_vector(layout, w, np.zeros(n), np.zeros(n))
    x0 = np.array([3.0, -1.5, 0.4])
    # equality-constrained QP (initial state + dynamics) solved exactly through its KKT system
    rows = np.r_[layout.rows_init, layout.rows_dyn]
    aeq = a_mat[rows]
    beq = np.zeros(len(rows))
    beq[:3] = x0
    p_full = (p_mat + p_mat.T - sp.diags(p_mat.diagonal())).toarray()
    kkt = np.block([[p_full, aeq.T.toarray()], [aeq.toarray(), np.zeros((len(rows), len(rows)))]])
    z = np.linalg.solve(kkt, np.r_[-q, beq])[: layout.n_var]
    qx = np.array(
        [[w.w_y, w.w_y * w.tau_s, 0], [w.w_y * w.tau_s, w.w_v + w.w_y * w.tau_s**2, 0], [0, 0, w.w_a]]
    )
    gains = finite_horizon_lqr(a, b, qx, np.array([[w.w_j]]), n)
    x = x0.copy()
    for k in range(n):
        u = float(-(gains[k] @ x)[0])
        assert z[layout.j(k)] == pytest.approx(u, abs=1e-8)
        x = a @ x + b[:, 0] * u
        np.testing.assert_allclose(z[3 * (k + 1) : 3 * (k + 2)], x, atol=1e-8)
    # and OSQP, with every inequality inactive, finds the same first input
    planner = MPCPlanner(
        MPCConfig(
            horizon_steps=n, weights=w, solver=SolverConfig(eps_abs=1e-9, eps_rel=1e-9, max_iter=100000)
        )
    )
    lower = np.full(layout.n_con, -BIG)
    upper = np.full(layout.n_con, BIG)
    lower[:3] = upper[:3] = x0
    lower[layout.rows_dyn] = upper[layout.rows_dyn] = 0.0
    planner._solver.update(q=q, l=lower, u=upper)
    res = planner._solver.solve(raise_error=False)
    assert res.x[layout.j(0)] == pytest.approx(z[layout.j(0)], abs=1e-5)


@pytest.mark.parametrize(
    ("obs", "pred", "state"),
    [
        (Observation(t_s=0.0, ego=VehicleState(0.0, 14.0)), None, DrivingState.CRUISE),
        (obs_with_hdv(gap=30.0), None, DrivingState.FOLLOW),
        (obs_with_hdv(gap=3.0), None, DrivingState.RTA),
        (obs_with_hdv(gap=5.0, in_lane=False, v_hdv=14.0), "merging", DrivingState.AIA),
    ],
)
def test_modes_change_only_vectors(obs, pred, state):
    planner = MPCPlanner(UNCLOCKED)
    p0, a0 = planner.P.copy(), planner.A.copy()
    prediction = None
    if pred:
        prediction = straight_prediction(0.0, obs.hdv.state.s_m, 14.0, -1.0, 0.5)
    data = planner.qp_data(obs, prediction)
    assert data.situation.state is state
    result = planner.plan(obs, prediction)
    assert result.state is state
    assert (p0 != planner.P).nnz == 0 and (a0 != planner.A).nnz == 0
    assert data.q.shape == (planner.layout.n_var,) and data.upper.shape == (planner.layout.n_con,)
    assert np.all(np.isfinite(data.lower)) and np.all(np.isfinite(data.upper))  # never ±inf
    assert np.all(data.lower <= data.upper)


def test_rta_brakes_as_needed_or_at_the_maximum_and_aia_bound_starts_at_the_merge():
    planner = MPCPlanner(UNCLOCKED)
    lay = planner.layout
    a_lo = lay.rows_state.start + 2
    # 2 m behind a vehicle at its speed: RTA, and comfort braking keeps the standstill distance
    rta = planner.qp_data(obs_with_hdv(gap=2.0), None)
    assert rta.situation.state is DrivingState.RTA and rta.max_braking
    assert rta.lower[a_lo] == pytest.approx(-3.0)
    # 6 m behind one 5 m/s slower: comfort braking (its jerk 2.5 m/s³) would come within the
    # standstill distance; 3.5 m/s² at the emergency jerk keeps clear
    closing = planner.qp_data(obs_with_hdv(gap=6.0, v_hdv=9.0), None)
    assert closing.situation.state is DrivingState.RTA
    assert closing.lower[a_lo] == pytest.approx(-3.5)
    # 0.3 m behind one that came in 3 m/s faster: no braking keeps the standstill distance over
    # the first steps, and braking harder than comfort keeps no more of it there (the vehicle
    # pulls away): comfort, not a_d
    away = planner.qp_data(obs_with_hdv(gap=0.3, v_ego=16.0, v_hdv=19.0), None)
    assert away.situation.state is DrivingState.RTA and away.no_safe_plan
    assert away.lower[a_lo] == pytest.approx(-3.0)
    # as close, closing at 4 m/s: short of a_d the ADS would touch it (the forecast rear less
    # its margin); closing at 2 m/s, 5.5 m/s² keeps as clear as a_d within escalate_slack_m
    near = planner.qp_data(obs_with_hdv(gap=1.0, v_ego=16.0, v_hdv=12.0), None)
    assert near.lower[a_lo] == pytest.approx(-6.0)
    slower = planner.qp_data(obs_with_hdv(gap=1.0, v_ego=16.0, v_hdv=14.0), None)
    assert slower.lower[a_lo] == pytest.approx(-5.5)
    # the paper's RTA brakes at a_d
    paper = MPCPlanner(MPCConfig.paper(realtime=RealTimeConfig(wall_clock_guard=False))).qp_data(
        obs_with_hdv(gap=2.0), None
    )
    assert paper.lower[a_lo] == pytest.approx(-6.0)
    follow = planner.qp_data(obs_with_hdv(gap=30.0), None)
    assert follow.lower[lay.rows_state.start + 2] == pytest.approx(-3.0)
    pred = straight_prediction(0.0, 9.6, 14.0, -1.0, 0.5)  # crosses d = 0 at t = 2 s
    aia = planner.qp_data(obs_with_hdv(gap=5.0, in_lane=False), pred)
    head = aia.upper[lay.rows_headway]
    t = 0.1 * np.arange(1, lay.n_steps + 1)
    assert np.all(head[t < 2.0 - 1e-9] == BIG) and np.all(head[t >= 2.0 - 1e-9] < BIG)


@pytest.mark.parametrize(("v_ego", "v_hdv"), [(10.0, 12.0), (0.5, 0.0)])
def test_leaving_rta_stays_feasible_thanks_to_the_reachability_guard(v_ego, v_hdv):
    # braking at -6 m/s^2 (RTA) when the situation becomes FOLLOW, whose comfort bound is -3:
    # the jerk limit cannot bring a from -6 to -3 in one step, and at low speed v >= 0 is not
    # reachable exactly either; the guard relaxes exactly those bounds
    obs = obs_with_hdv(gap=25.0, v_ego=v_ego, a_ego=-6.0, v_hdv=v_hdv)
    exact = MPCPlanner(
        MPCConfig(solver=SolverConfig(backend="clarabel"))
    )  # an interior-point solver decides feasibility
    data = exact.qp_data(obs, None)
    assert data.situation.state is DrivingState.FOLLOW
    z, status, _ = exact._solve(data)
    assert z is not None and status == "solved"
    assert exact._feasible(z, data)
    lay = exact.layout
    assert -6.0 - 1e-6 <= z[lay.a(1)] <= -6.0 + 2.5 * 0.1 + 1e-6  # at most one jerk step up
    # without the guard the same data are infeasible
    unguarded_lower = data.lower.copy()
    rows_a = np.arange(lay.rows_state.start + 2, lay.rows_state.stop, 3)
    rows_v = rows_a - 1
    unguarded_lower[rows_a] = -3.0
    unguarded_lower[rows_v] = 0.0
    bad = type(data)(q=data.q, lower=unguarded_lower, upper=data.upper, situation=data.situation)
    z_bad, _, _ = exact._solve(bad)
    assert z_bad is None or not exact._feasible(z_bad, bad)
    # and OSQP, warm or cold, returns a solution of the guarded problem, not the fallback
    res = MPCPlanner(UNCLOCKED).plan(obs, None)
    assert res.status in (PlanStatus.OK, PlanStatus.INACCURATE)


def test_infeasible_data_fall_back_to_maximum_braking(monkeypatch):
    planner = MPCPlanner(UNCLOCKED)
    obs = obs_with_hdv(gap=15.0, v_ego=15.0, a_ego=-1.0, v_hdv=8.0)

    def broken(*args, **kw):
        return None, "primal infeasible", 50

    monkeypatch.setattr(planner._qp, "solve", broken)
    monkeypatch.setattr(planner._bounded, "solve", broken)
    data = planner.qp_data(obs, None)
    assert not data.no_safe_plan  # maximum braking keeps the headway: a solve is tried
    with pytest.warns(RuntimeWarning, match="maximum braking fallback"):
        res = planner.plan(obs, None)
    assert res.status is PlanStatus.FALLBACK and res.fallback == "maximum braking"
    assert res.accel_mps2 == pytest.approx(max(-6.0, -1.0 - 15.0 * 0.1))
    assert planner.n_fallbacks == 1
    # where braking at the comfort limits keeps the headway, that is the fallback
    gentle = MPCPlanner(UNCLOCKED)
    monkeypatch.setattr(gentle._qp, "solve", broken)
    monkeypatch.setattr(gentle._bounded, "solve", broken)
    with pytest.warns(RuntimeWarning, match="comfort braking fallback"):
        soft = gentle.plan(obs_with_hdv(gap=15.0, v_ego=15.0, a_ego=-1.0, v_hdv=12.0), None)
    assert soft.status is PlanStatus.FALLBACK and soft.fallback == "comfort braking"
    assert soft.accel_mps2 == pytest.approx(-1.0 - 2.5 * 0.1)  # a_0 − j_max·dt, above −a_comfort


def test_config_validation():
    with pytest.raises(ConfigError, match="w_e2"):
        MPCConfig(weights=QPWeights(w_e2=1e4))
    with pytest.raises(ConfigError, match="horizon_steps"):
        MPCConfig(horizon_steps=1)
    with pytest.raises(ConfigError, match="not an installed qpsolvers solver"):
        MPCPlanner(MPCConfig(solver=SolverConfig(backend="no-such-solver")))


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    gap=st.floats(-3.0, 120.0),
    v_ego=st.floats(0.0, 30.0),
    a_ego=st.floats(-6.0, 2.0),
    v_hdv=st.floats(0.0, 30.0),
    in_lane=st.booleans(),
    d_rate=st.floats(0.0, 2.0),
    margin=st.floats(0.0, 5.0),
)
def test_every_command_is_finite_and_within_limits(gap, v_ego, a_ego, v_hdv, in_lane, d_rate, margin):
    planner = MPCPlanner(MPCConfig(horizon_steps=40))
    p = StrategyParams()
    obs = obs_with_hdv(gap=gap, v_ego=v_ego, a_ego=a_ego, v_hdv=v_hdv, in_lane=in_lane)
    pred = straight_prediction(0.0, obs.hdv.state.s_m, v_hdv, obs.hdv.d_m, d_rate, horizon=4.0, margin=margin)
    for prediction in (None, pred):
        with warnings.catch_warnings():
            # a hard case may end in the documented fallback; that is a valid command too
            warnings.simplefilter("ignore", SolverFallbackWarning)
            res = planner.plan(obs, prediction)
        assert np.isfinite(res.accel_mps2)
        assert -p.a_d_mps2 - 1e-9 <= res.accel_mps2 <= p.a_max_mps2 + 1e-9
        if v_ego == 0.0:
            assert res.accel_mps2 >= 0.0


def test_comfort_braking_escalates_when_it_cannot_keep_the_headway():
    # an HDV nearly at rest merges 2 s ahead, 38 m in front of an ADS at 15 m/s: stopping at
    # 3 m/s² needs 37.5 m, at 6 m/s² 18.75 m (plus the jerk-limited onset), so the comfort-limited
    # plan violates the headway and the step is escalated to maximum braking
    pred = straight_prediction(0.0, 38.0 + 4.6, 0.5, -1.0, 0.5)
    obs = obs_with_hdv(gap=38.0, v_ego=15.0, v_hdv=0.5, in_lane=False)
    planner = MPCPlanner(UNCLOCKED)
    res = planner.plan(obs, pred)
    assert res.state is DrivingState.AIA and res.status is PlanStatus.OK
    assert res.braking_escalated and res.accel_mps2 < -0.5
    hard = planner.qp_data(obs, pred, emergency=True)
    # a vehicle not in the lane yet: braking as needed brakes for it up to a_advance (4.5 m/s²),
    # the paper's law (braking "maximum") up to a_d
    assert hard.lower[planner.layout.rows_state.start + 2] == pytest.approx(-4.5)
    assert hard.brake_limit_mps2 == pytest.approx(StrategyParams().a_advance_mps2)
    paper = MPCPlanner(MPCConfig.paper(realtime=RealTimeConfig(wall_clock_guard=False)))
    paper_hard = paper.qp_data(obs, pred, emergency=True)
    assert paper_hard.lower[paper.layout.rows_state.start + 2] == pytest.approx(-6.0)
    # far enough for comfort braking: no escalation
    far = straight_prediction(0.0, 70.0 + 4.6, 10.0, -1.5, 0.5)
    relaxed = MPCPlanner(UNCLOCKED).plan(obs_with_hdv(gap=70.0, v_ego=15.0, v_hdv=10.0, in_lane=False), far)
    assert not relaxed.braking_escalated
    # the decision is made before the solve: one solve, at the maximum-braking bounds
    assert planner.qp_data(obs, pred).emergency_braking
    # never escalating leaves the comfort problem: OSQP alone (no deadline, no bounded solver)
    # runs to its iteration budgets, and the
    # last iterate (which passes the check: the headway row is soft) brakes far less (without
    # yield_gap_m, whose larger gap changes how many iterations that takes)
    never = MPCPlanner(
        MPCConfig(
            **OSQP_ONLY,
            safety=SafetyConfig(escalate_slack_m=float("inf")),
            decision=DecisionConfig(yield_gap_m=0.0),
        )
    ).plan(obs, pred)
    assert not never.braking_escalated and never.status is PlanStatus.INACCURATE
    assert never.iterations == 2 * MPCConfig().solver.max_iter
    assert res.accel_mps2 < never.accel_mps2 - 0.5
    # an iterate at the budget that fails the check, refined within too small a budget: the fallback
    with pytest.warns(SolverFallbackWarning, match="maximum iterations"):
        failed = MPCPlanner(
            MPCConfig(
                **OSQP_ONLY,
                safety=SafetyConfig(escalate_slack_m=float("inf")),
                solver=SolverConfig(refine_max_iter=50),
                decision=DecisionConfig(yield_gap_m=0.0),
            )
        ).plan(obs, pred)
    assert failed.status is PlanStatus.FALLBACK and failed.accel_mps2 == pytest.approx(-1.5)
