import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mpcmerge.exceptions import ConfigError
from mpcmerge.planning import NMPCReference as ExportedNMPC
from mpcmerge.planning.base import DrivingState, Observation, Planner, PlanStatus, VehicleState
from mpcmerge.planning.config import DecisionConfig, SafetyConfig, SolverConfig
from mpcmerge.planning.mpc import MPCConfig, MPCPlanner, SolverFallbackWarning
from mpcmerge.planning.nmpc import NMPCConfig, NMPCReference, NMPCSolution
from mpcmerge.planning.params import StrategyParams
from tests.planning.test_mpc import obs_with_hdv, straight_prediction

TIGHT = {"solver": SolverConfig(eps_abs=1e-7, eps_rel=1e-7, max_iter=100000)}


@pytest.fixture(scope="module")
def osqp_tight():
    return MPCPlanner(MPCConfig(**TIGHT))


@pytest.fixture(scope="module")
def nmpc_no_ttc():
    return NMPCReference(NMPCConfig(ttc_constraint=False))


@pytest.fixture(scope="module")
def nmpc():
    return NMPCReference()


def _plan(planner, obs, pred):
    planner.reset()
    return planner.plan(obs, pred)


CASES = {
    # interior commands (not at a jerk bound), so that agreement means the same optimum
    "follow": (obs_with_hdv(gap=15.0, v_ego=14.0, v_hdv=14.0), None, DrivingState.FOLLOW),
    "follow_opening": (obs_with_hdv(gap=16.0, v_ego=14.0, v_hdv=14.5, a_ego=0.1), None, DrivingState.FOLLOW),
    "cruise": (Observation(t_s=0.0, ego=VehicleState(0.0, 10.0, 0.1)), None, DrivingState.CRUISE),
    "aia": (
        obs_with_hdv(gap=8.0, in_lane=False, v_hdv=14.0),
        straight_prediction(0.0, 12.6, 14.0, -1.0, 0.5),
        DrivingState.AIA,
    ),
    # a merger 3 m ahead, 3 m/s slower: comfort braking would come within the standstill
    # distance of it, so both escalate (MPCConfig.braking "as_needed")
    "aia_escalated": (
        obs_with_hdv(gap=3.0, in_lane=False, v_hdv=11.0),
        straight_prediction(0.0, 7.6, 11.0, -1.0, 0.5),
        DrivingState.AIA,
    ),
}


@pytest.mark.parametrize("case", list(CASES))
def test_without_ttc_constraint_it_is_the_qp(case, osqp_tight, nmpc_no_ttc):
    obs, pred, state = CASES[case]
    ref = _plan(osqp_tight, obs, pred)
    res = _plan(nmpc_no_ttc, obs, pred)
    assert ref.state is res.state is state
    assert res.status is PlanStatus.OK
    assert res.braking_escalated == ref.braking_escalated == (case == "aia_escalated")
    assert res.accel_mps2 == pytest.approx(ref.accel_mps2, abs=1e-4)
    np.testing.assert_allclose(res.planned_v_mps, ref.planned_v_mps, atol=1e-3)
    # and the planner's own OSQP settings (eps 1e-3) to the accuracy they are tuned for (5e-2 m/s²:
    # at the emergency jerk bound of 15 m/s³ the loose solve lands 0.047 m/s² short of it)
    assert res.accel_mps2 == pytest.approx(_plan(MPCPlanner(), obs, pred).accel_mps2, abs=5e-2)


@pytest.mark.parametrize("case", ["follow", "follow_opening", "cruise"])
def test_ttc_constraint_not_binding_changes_nothing(case, osqp_tight, nmpc):
    obs, pred, _ = CASES[case]
    ref = _plan(osqp_tight, obs, pred)
    res = _plan(nmpc, obs, pred)
    assert res.status is PlanStatus.OK
    assert res.accel_mps2 == pytest.approx(ref.accel_mps2, abs=1e-4)


@pytest.mark.parametrize("headway_row", [True, False])
def test_ttc_constraint_holds_when_active(headway_row):
    # closing on a slower HDV while still accelerating: the QP (no TTC constraint) plans a TTC
    # below T* = 5 s; the reference keeps TTC >= T* on every active step without slack
    t_star = 5.0
    # (the follow references alone: above v_C the cruise cap would slow the QP's plan by itself)
    mpc_cfg = MPCConfig(
        horizon_steps=60,
        safety=SafetyConfig(ttc_time_s=t_star),
        decision=DecisionConfig(keep_to_cruise=False),
    )
    obs = obs_with_hdv(gap=40.0, v_ego=14.0, v_hdv=8.0, a_ego=1.0)
    ref = NMPCReference(NMPCConfig(mpc=mpc_cfg, headway_row=headway_row))
    data = ref.qp_data(obs, None)
    assert data.situation.state is DrivingState.FOLLOW
    ttc = ref.ttc_data(obs, None, data)
    assert ttc.active.all()
    np.testing.assert_allclose(ttc.v_hdv_mps, 8.0)
    sol = ref.solve(data, ttc)
    assert sol.status == "Solve_Succeeded" and sol.z is not None
    lay = ref.layout
    k = np.arange(1, lay.n_steps + 1)
    assert np.max(sol.z[lay.eps(k)]) < 1e-5  # feasible: no slack used
    assert np.min(ref.ttc_residual(sol.z, ttc)) >= -1e-6
    gap = ttc.gap_m - sol.z[lay.s(k)]
    closing = sol.z[lay.v(k)] - ttc.v_hdv_mps
    ttc_plan = gap[closing > 1e-3] / closing[closing > 1e-3]
    assert len(ttc_plan) > 0 and ttc_plan.min() >= t_star - 1e-3  # eq. 24 itself
    # the QP alone violates it, so the constraint is what changed the plan
    qp = MPCPlanner(
        MPCConfig(
            horizon_steps=60,
            **TIGHT,
            safety=SafetyConfig(ttc_time_s=t_star),
            decision=DecisionConfig(keep_to_cruise=False),
        )
    )
    z_qp, _, _ = qp._solve(qp.qp_data(obs, None))
    assert z_qp is not None and ref.ttc_residual(z_qp, ttc).min() < -1.0
    assert sol.cost > float(0.5 * z_qp @ (ref._p_full @ z_qp) + data.q @ z_qp)  # a smaller feasible set
    res = ref.plan(obs, None)
    assert res.accel_mps2 == pytest.approx(sol.z[lay.a(1)], abs=1e-6)
    assert res.accel_mps2 < _plan(qp, obs, None).accel_mps2 - 0.05


def test_warm_start_gives_the_cold_solution():
    cfg = MPCConfig(horizon_steps=50)
    warm = NMPCReference(NMPCConfig(mpc=cfg))
    cold = NMPCReference(NMPCConfig(mpc=cfg, warm_start=False))
    a_d, b_d = warm.qp.a_d, warm.qp.b_d[:, 0]
    x = np.array([0.0, 16.0, 0.0])
    s_hdv = 30.0
    for step in range(6):
        t = 0.1 * step
        obs = obs_with_hdv(gap=s_hdv - x[0] - 4.6, v_ego=x[1], a_ego=x[2], v_hdv=12.0, t=t)
        obs = Observation(
            t_s=t, ego=VehicleState(x[0], x[1], x[2]), others=obs.others, ego_length_m=obs.ego_length_m
        )
        r_w, r_c = warm.plan(obs, None), cold.plan(obs, None)
        assert r_w.accel_mps2 == pytest.approx(r_c.accel_mps2, abs=1e-5)
        x = a_d @ x + b_d * (r_w.accel_mps2 - x[2]) / 0.1
        s_hdv += 1.2


def test_protocol_and_export():
    ref = NMPCReference(NMPCConfig(mpc=MPCConfig(horizon_steps=20)))
    assert isinstance(ref, Planner)
    assert ExportedNMPC is NMPCReference
    assert ref.name == "nmpc"
    assert ref.config.horizon_steps == 20 and ref.config.strategy == StrategyParams()


def test_failed_solve_falls_back_to_maximum_braking(monkeypatch):
    ref = NMPCReference(NMPCConfig(mpc=MPCConfig(horizon_steps=20)))

    def broken(data, ttc, warm=None):
        return NMPCSolution(
            z=None, status="Infeasible_Problem_Detected", iterations=3, solve_time_s=0.0, cost=np.nan
        )

    monkeypatch.setattr(ref, "solve", broken)
    obs = obs_with_hdv(gap=10.0, v_ego=15.0, a_ego=-1.0)
    with pytest.warns(SolverFallbackWarning, match="maximum-braking fallback"):
        res = ref.plan(obs, None)
    assert res.status is PlanStatus.FALLBACK
    assert res.accel_mps2 == pytest.approx(max(-6.0, -1.0 - 15.0 * 0.1))
    assert ref.n_fallbacks == 1
    stopped = Observation(t_s=0.0, ego=VehicleState(0.0, 0.0, 0.0))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # warned once per planner only
        assert ref.plan(stopped, None).accel_mps2 == 0.0


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"tol": 0.0}, "tol"),
        ({"tol": float("nan")}, "tol"),
        ({"smooth_mps": -0.1}, "smooth_mps"),
        ({"max_iter": 0}, "max_iter"),
        ({"tol": 1e-6, "acceptable_tol": 1e-8}, "acceptable_tol"),
        ({"ttc_constraint": False, "headway_row": False}, "no safety constraint"),
        ({"mpc": "mpc"}, "MPCConfig"),
    ],
)
def test_bad_config_is_a_config_error(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        NMPCConfig(**kwargs)


def test_unavailable_linear_solver_is_a_config_error():
    with pytest.raises(ConfigError, match="linear_solver"):
        NMPCReference(NMPCConfig(mpc=MPCConfig(horizon_steps=10), linear_solver="ma27"))
    with pytest.raises(ConfigError, match="NMPCConfig"):
        NMPCReference(MPCConfig())  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def short():
    return NMPCReference(NMPCConfig(mpc=MPCConfig(horizon_steps=40)))


@settings(
    max_examples=15,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
@given(
    gap=st.floats(-3.0, 120.0),
    v_ego=st.floats(0.0, 30.0),
    a_ego=st.floats(-6.0, 2.0),
    v_hdv=st.floats(0.0, 30.0),
    in_lane=st.booleans(),
    d_rate=st.floats(0.0, 2.0),
    margin=st.floats(0.0, 5.0),
)
def test_every_command_is_finite_and_within_limits(short, gap, v_ego, a_ego, v_hdv, in_lane, d_rate, margin):
    p = StrategyParams()
    obs = obs_with_hdv(gap=gap, v_ego=v_ego, a_ego=a_ego, v_hdv=v_hdv, in_lane=in_lane)
    pred = straight_prediction(0.0, obs.hdv.state.s_m, v_hdv, obs.hdv.d_m, d_rate, horizon=4.0, margin=margin)
    for prediction in (None, pred):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", SolverFallbackWarning)  # the fallback is a valid command
            res = short.plan(obs, prediction)
        assert np.isfinite(res.accel_mps2)
        assert -p.a_d_mps2 - 1e-9 <= res.accel_mps2 <= p.a_max_mps2 + 1e-9
        if v_ego == 0.0:
            assert res.accel_mps2 >= 0.0
        if res.status is not PlanStatus.FALLBACK:
            assert len(res.planned_v_mps) == 40 and np.all(np.isfinite(res.planned_s_m))
