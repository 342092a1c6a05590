"""A step that finishes in time: the bounded solver, the emergency shortcut, the fallbacks."""

import json
import re
import warnings

import numpy as np
import pytest

from benchmarks.bench_worst_case import TightReference, cold_start_states
from benchmarks.bench_worst_case import main as bench_main
from mpcmerge.exceptions import ConfigError
from mpcmerge.planning.base import Observation, PlanStatus, SurroundingVehicle, VehicleState
from mpcmerge.planning.bounded import PIQPProblem
from mpcmerge.planning.config import RealTimeConfig, SolverConfig
from mpcmerge.planning.mpc import MPCConfig, MPCPlanner, SolverFallbackWarning
from tests.conftest import TickClock


def leader_obs(gap, v_ego, v_lead, a_ego=0.0, t=0.0, s_ego=0.0):
    lead = SurroundingVehicle(
        7, VehicleState(s_ego + gap + 4.6, v_lead), d_m=1.0, length_m=4.6, in_ego_lane=True
    )
    return Observation(t_s=t, ego=VehicleState(s_ego, v_ego, a_ego), others=(lead,), ego_length_m=4.6)


def test_the_bounded_solver_solves_the_mpcs_qp_as_clarabel_does():
    planner = MPCPlanner()
    piqp = PIQPProblem(planner.P, planner.A, planner.layout, eps=1e-6, max_iter=100)
    ref = TightReference()
    for obs, pred in cold_start_states(40, seed=3):
        data = planner.qp_data(obs, pred)
        z, status, iters = piqp.solve(data.q, data.lower, data.upper)
        ref.planner.reset()
        zc, _, _ = ref.planner._solve(ref.planner.qp_data(obs, pred))
        if zc is None or data.no_safe_plan:  # the planner brakes without a solve
            continue
        assert z is not None and status == "solved" and iters < 100
        assert z[planner.layout.a(1)] == pytest.approx(zc[planner.layout.a(1)], abs=2e-3)
        # its multipliers in OSQP's form satisfy stationarity: P z + q + Aᵀ y = 0
        p_full = (planner.P + planner.P.T).toarray() - np.diag(planner.P.diagonal())
        assert np.max(np.abs(p_full @ z + data.q + planner.A.T @ piqp.dual())) < 1e-3


def test_a_cold_step_goes_to_the_bounded_solver_and_the_next_is_warm_osqp():
    planner = MPCPlanner()
    first = planner.plan(leader_obs(30.0, 14.0, 12.0), None)
    assert first.solver == "piqp" and first.status is PlanStatus.OK
    later = [
        planner.plan(leader_obs(30.0 - 0.2 * k, 14.0, 12.0, t=0.1 * k, s_ego=1.4 * k), None)
        for k in range(1, 8)
    ]
    assert all(r.status in (PlanStatus.OK, PlanStatus.INACCURATE) for r in later)
    assert sum(r.solver == "osqp" for r in later) >= 5  # warm OSQP, the bounded solver when its answer fails
    planner.reset()
    assert planner.plan(leader_obs(30.0, 14.0, 12.0), None).solver == "piqp"
    # OSQP alone, as before
    alone = MPCPlanner(MPCConfig(realtime=RealTimeConfig(bounded_solver=None, deadline_ms=None))).plan(
        leader_obs(30.0, 14.0, 12.0), None
    )
    assert alone.solver == "osqp"
    assert alone.accel_mps2 == pytest.approx(first.accel_mps2, abs=0.02)


def test_an_osqp_solve_stopped_at_its_budget_is_replaced_by_the_bounded_solvers():
    planner = MPCPlanner(
        MPCConfig(realtime=RealTimeConfig(osqp_budget_iter=1))
    )  # every OSQP solve stops at its budget
    # (below the cruise speed: from 14 m/s, capped at v_C 13.72, one warm-started OSQP iteration
    # happens to end "solved inaccurate", which is kept)
    planner.plan(leader_obs(30.0, 12.0, 10.0), None)
    res = planner.plan(leader_obs(30.0 - 0.2, 12.0, 10.0, t=0.1, s_ego=1.2), None)
    assert res.solver == "piqp" and res.status is PlanStatus.OK


class Charged:
    """PIQP's solver whose iterations cost ``cost`` seconds each on an injected clock (and one
    solve ``stall`` seconds more: a solve that waited for a core)."""

    def __init__(self, real, clock, cost, stall=0.0):
        self._real, self._clock, self._cost, self.stall = real, clock, cost, stall

    def __getattr__(self, name):
        return getattr(self._real, name)

    def solve(self):
        status = self._real.solve()
        self._clock.advance(self._cost * self._real.result.info.iter + self.stall)
        self.stall = 0.0
        return status


def _charged_planner(cost=1e-4):
    """An MPC on a manual clock whose bounded solver costs ``cost`` s per iteration."""
    clock = TickClock(tick=0.0)
    planner = MPCPlanner(clock=clock)
    bounded = planner._bounded
    assert bounded is not None and bounded.clock is clock
    bounded.solver = Charged(bounded.solver, clock, cost)
    return planner, bounded, clock


def test_the_bounded_solvers_iteration_time_is_measured_and_caps_it_by_the_time_left():
    """The deadline's cap on the bounded solver is time left / the running mean of its measured
    iteration time. (PIQP's own info.run_time is 0 unless it times itself: the mean once decayed
    from its start value 1e-4 by a fifth per solve and the cap never bound.)"""
    from mpcmerge.planning.mpc import solve_in_time

    planner, bounded, clock = _charged_planner(1e-4)
    states = cold_start_states(60, seed=5)
    for obs, pred in states:
        data = planner.qp_data(obs, pred)
        bounded.solve(data.q, data.lower, data.upper)
    # the mean follows the measured cost (from the calibration's 0 on a clock that had not moved,
    # each sample held to 4x the mean: x1.6 per solve at most, then a fifth of the error per solve)
    assert bounded.iter_s == pytest.approx(1e-4, rel=1e-2)
    data = planner.qp_data(*states[0])
    # time left for 10.5 iterations: the bounded solver is given 10, not its 60
    until = clock() + 10.5 * bounded.iter_s
    _, _, iters, _, _ = solve_in_time(
        planner._qp, bounded, data.q, data.lower, data.upper, until=until, cold=True, share=0.5
    )
    assert iters <= 10


def test_a_bounded_solve_that_waited_for_a_core_does_not_lock_the_solver_out():
    """A solve descheduled for 50 ms (a loaded machine) must not make the mean iteration time so
    long that the time left of later steps never holds MIN_BOUNDED_ITER iterations again (with the
    wall time it did: 70 625 of 100 000 fuzzed contingency-MPC steps then fell back)."""
    from mpcmerge.planning.mpc import solve_in_time

    planner, bounded, clock = _charged_planner(1e-4)
    states = cold_start_states(60, seed=5)
    for obs, pred in states:
        data = planner.qp_data(obs, pred)
        bounded.solve(data.q, data.lower, data.upper)
    before = bounded.iter_s
    bounded.solver.stall = 0.05
    bounded.solve(data.q, data.lower, data.upper)
    assert bounded.iter_s == pytest.approx(0.8 * before + 0.2 * 4.0 * before)  # the sample held to 4x
    until = clock() + 5e-3
    _, _, iters, _, _ = solve_in_time(
        planner._qp, bounded, data.q, data.lower, data.upper, until=until, cold=True, share=0.5
    )
    assert iters > 0  # the bounded solver still runs


def _emergency_builds(planner, monkeypatch, data_s=None):
    """Count the planner's own maximum-braking data builds; ``data_s``: the build time it assumes."""
    real = planner.qp_data
    builds = []

    def qp_data(obs, pred, *, emergency=False, previous=None):
        data = real(obs, pred, emergency=emergency, previous=previous)
        builds.append(emergency and previous is None)
        if data_s is not None:
            planner._data_s = data_s
        return data

    monkeypatch.setattr(planner, "qp_data", qp_data)
    return builds


def _failing(planner, monkeypatch):
    def broken(*args, **kw):
        return None, "primal infeasible", 5

    monkeypatch.setattr(planner._qp, "solve", broken)
    monkeypatch.setattr(planner._bounded, "solve", broken)


@pytest.mark.parametrize(("data_s", "built"), [(None, 1), (1.0, 0)])
def test_an_escalation_builds_its_data_only_when_the_time_left_holds_the_build(monkeypatch, data_s, built):
    """A failed solve escalates to maximum braking; with the last build taking 1 s (it never
    fits in a 10 ms step) the step goes to its fallback at once instead of building the data
    after its deadline (fuzzed steps once ended 0.6–1.3 ms late so)."""
    obs = leader_obs(30.0, 14.0, 12.0)
    planner = MPCPlanner()
    assert planner.config.clocked
    builds = _emergency_builds(planner, monkeypatch, data_s)
    _failing(planner, monkeypatch)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SolverFallbackWarning)
        res = planner.plan(obs, None)
    assert sum(builds) == built
    assert res.status is PlanStatus.FALLBACK and np.isfinite(res.accel_mps2)
    # unclocked the step decides by its iteration budgets alone: the build always happens
    unclocked = MPCPlanner(MPCConfig(realtime=RealTimeConfig(wall_clock_guard=False)))
    builds = _emergency_builds(unclocked, monkeypatch, 1.0)
    _failing(unclocked, monkeypatch)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SolverFallbackWarning)
        unclocked.plan(obs, None)
    assert sum(builds) == 1


def test_the_contingency_mpcs_fallback_step_reuses_the_escalations_data(monkeypatch):
    """No branched solve passes: the single-forecast step that follows takes the nominal's
    maximum-braking data the branched escalation built (a second build cost up to 1.3 ms)."""
    from mpcmerge.planning.contingency import ContingencyMPCPlanner
    from tests.planning.test_contingency import ramp_obs, two_mode_prediction

    obs = ramp_obs()
    pred = two_mode_prediction(obs, 0.3)
    planner = ContingencyMPCPlanner(MPCConfig(realtime=RealTimeConfig(wall_clock_guard=False)))
    builds = _emergency_builds(planner, monkeypatch)

    def fails(q, lower, upper, **kw):
        return None, "primal infeasible", 10, False

    monkeypatch.setattr(planner._bqp, "solve_checked", fails)
    monkeypatch.setattr(planner._bbounded, "solve", lambda *a, **k: (None, "primal infeasible", 5))
    _failing(planner, monkeypatch)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SolverFallbackWarning)
        res = planner.plan(obs, pred)
    assert res.branches == 2 and res.status is PlanStatus.FALLBACK
    assert sum(builds) == 1  # built once, by the branched escalation


def test_a_fresh_bounded_solvers_iteration_time_is_calibrated_to_its_problem():
    """Before its first solve the bounded solver's iteration time is measured on its own problem:
    CALIBRATION_FACTOR x the time per iteration of a solve of the set-up problem (a fixed first
    guess of 0.1 ms let the contingency MPC's first branched solve run 1-2 ms past its share of the
    deadline). Here on an injected clock; the wall-clock figures (the two-branch QP's calibration
    is about twice the single one's) are measured in benchmarks/bench_worst_case.py."""
    from mpcmerge.planning.bounded import CALIBRATION_FACTOR, CALIBRATION_ITERS
    from mpcmerge.planning.contingency import ContingencyMPCPlanner

    for make, attr in ((MPCPlanner, "_bounded"), (ContingencyMPCPlanner, "_bbounded")):
        clock = TickClock(tick=3e-3)  # the calibration solve reads the clock twice: 3 ms apart
        bounded = getattr(make(clock=clock), attr)
        assert bounded is not None and bounded.clock is clock
        iters = bounded.solver.result.info.iter  # the calibration's (no solve since)
        assert 1 <= iters <= CALIBRATION_ITERS
        assert bounded.iter_s == pytest.approx(CALIBRATION_FACTOR * 3e-3 / iters)
        assert bounded.solver.settings.max_iter == MPCConfig().realtime.bounded_max_iter  # restored after it


def test_a_step_out_of_time_falls_back_at_once():
    planner = MPCPlanner(MPCConfig(realtime=RealTimeConfig(deadline_ms=1e-3)))  # no time for any solve
    with pytest.warns(SolverFallbackWarning, match="comfort braking fallback"):
        res = planner.plan(leader_obs(30.0, 14.0, 12.0), None)
    assert res.status is PlanStatus.FALLBACK and res.fallback == "comfort braking"
    assert np.isfinite(res.accel_mps2) and res.iterations == 0


def _fallback(planner, obs):
    with pytest.warns(SolverFallbackWarning) as caught:
        res = planner.plan(obs, None)
    assert res.status is PlanStatus.FALLBACK and len(caught) == 1
    message = str(caught[0].message)
    assert res.fallback_cause and res.fallback_cause in message and "solve failed" not in message
    return res, message


def test_a_fallbacks_warning_names_its_cause(monkeypatch):
    """The deadline, an infeasible QP, or solutions that failed the check: never "solve failed"
    for a solved QP (a wall-clock guard that fired read "MPC solve failed ... (status 'solved')")."""
    obs = leader_obs(30.0, 14.0, 12.0)
    # the deadline: a clock on which every reading takes 2 ms (a step's 9 ms go by in 5 readings)
    res, message = _fallback(MPCPlanner(clock=TickClock(tick=2e-3)), obs)
    assert res.fallback_cause.startswith("deadline reached after ")
    assert re.search(r"deadline reached after \d+ iterations", message)
    # an infeasible QP, as both solvers report it
    planner = MPCPlanner(MPCConfig(realtime=RealTimeConfig(wall_clock_guard=False)))
    _failing(planner, monkeypatch)
    res, _ = _fallback(planner, obs)
    assert res.fallback_cause.startswith("the QP is infeasible")
    assert "'primal infeasible'" in res.fallback_cause
    # solved, but the planner's own check refuses every solution
    planner = MPCPlanner(MPCConfig(realtime=RealTimeConfig(wall_clock_guard=False)))
    monkeypatch.setattr(planner._qp, "feasible", lambda *a: False)
    res, _ = _fallback(planner, obs)
    assert res.fallback_cause.startswith("no solution passed the constraint check")
    assert "failed the constraint check" in res.fallback_cause.split("(", 1)[1]
    # a step with a solution has no cause
    ok = MPCPlanner(MPCConfig(realtime=RealTimeConfig(wall_clock_guard=False))).plan(obs, None)
    assert ok.status is PlanStatus.OK and ok.fallback_cause == ""


def test_no_safe_plan_is_recognised_before_solving():
    obs = leader_obs(8.0, 25.0, 0.0, a_ego=-1.0)  # a stopped vehicle 8 m ahead at 25 m/s
    planner = MPCPlanner()
    data = planner.qp_data(obs, None)
    assert data.no_safe_plan and data.max_braking
    # by default the bounded solver solves it at once (no OSQP attempt); within its iteration cap
    # (this QP needs more: its slack is 20 m) the fallback brakes as hard as it may
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SolverFallbackWarning)
        res = planner.plan(obs, None)
    assert res.emergency and res.iterations <= planner.config.realtime.bounded_max_iter
    assert res.status is PlanStatus.FALLBACK and res.fallback == "maximum braking"
    # a milder one: the bounded solver's plan is the QP's optimum
    mild = leader_obs(8.0, 18.0, 8.0)
    assert planner.qp_data(mild, None).no_safe_plan
    planner.reset()
    solved = planner.plan(mild, None)
    exact = MPCPlanner(MPCConfig(solver=SolverConfig(backend="clarabel"))).plan(mild, None)
    assert solved.emergency and solved.solver == "piqp"
    assert solved.accel_mps2 == pytest.approx(exact.accel_mps2, abs=0.01)
    # the shortcut brakes as hard as the bounds allow, without a solve
    short = MPCPlanner(MPCConfig(realtime=RealTimeConfig(emergency_shortcut=True))).plan(obs, None)
    assert short.emergency and short.status is PlanStatus.OK and short.iterations == 0
    assert short.accel_mps2 == pytest.approx(max(-6.0, -1.0 - 15.0 * 0.1))
    assert short.planned_s_m.shape == (100,) and np.all(np.diff(short.planned_v_mps) <= 1e-12)
    assert short.accel_mps2 <= res.accel_mps2 + 1e-9


def test_a_failed_solve_follows_the_previous_plan_while_it_keeps_the_bounds(monkeypatch):
    planner = MPCPlanner()
    planner.plan(leader_obs(40.0, 14.0, 12.0), None)
    previous = planner._last_plan[0]
    lay = planner.layout

    def broken(*args, **kw):
        return None, "primal infeasible", 50

    monkeypatch.setattr(planner._qp, "solve", broken)
    monkeypatch.setattr(planner._bounded, "solve", broken)
    with pytest.warns(SolverFallbackWarning, match="previous plan fallback"):
        res = planner.plan(leader_obs(40.0 - 0.2, 14.0, 12.0, t=0.1, s_ego=1.4), None)
    assert res.status is PlanStatus.FALLBACK and res.fallback == "previous plan"
    assert res.accel_mps2 == pytest.approx(previous[lay.a(2)])
    # a jump in time leaves no plan to shift: braking
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SolverFallbackWarning)
        later = planner.plan(leader_obs(40.0, 14.0, 12.0, t=5.05, s_ego=70.0), None)
    assert later.fallback in ("comfort braking", "maximum braking")


def test_high_speed_with_positive_acceleration_is_not_infeasible():
    """33 m/s accelerating: the jerk limit cannot keep v ≤ v_max; the speed bound is relaxed."""
    obs = Observation(t_s=0.0, ego=VehicleState(0.0, 32.9, 1.9), others=(), ego_length_m=4.6)
    for cfg in (MPCConfig(), MPCConfig(realtime=RealTimeConfig(bounded_solver=None, deadline_ms=None))):
        res = MPCPlanner(cfg).plan(obs, None)
        assert res.status is not PlanStatus.FALLBACK and res.accel_mps2 < 1.9


def test_cold_start_states_never_fall_back():
    # by iteration budgets alone: on a loaded machine the clock may stop a solve (benchmarks time it)
    planner = MPCPlanner(MPCConfig(realtime=RealTimeConfig(wall_clock_guard=False)))
    ref = TightReference()
    p = planner.config.strategy
    for obs, pred in cold_start_states(150, seed=1):
        planner.reset()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", SolverFallbackWarning)
            res = planner.plan(obs, pred)
        assert np.isfinite(res.accel_mps2) and -p.a_d_mps2 <= res.accel_mps2 <= p.a_max_mps2
        if res.status is PlanStatus.FALLBACK:
            assert not ref(obs, pred)[1], "a fallback where a plan keeps the headway"


@pytest.mark.parametrize(
    ("field", "value"),
    [("deadline_ms", 0.0), ("deadline_ms", float("nan")), ("osqp_share", 1.5), ("bounded_solver", "gurobi"),
     ("bounded_max_iter", 0), ("osqp_budget_iter", 0), ("bounded_eps", -1.0)],
)  # fmt: skip
def test_deadline_settings_are_checked(field, value):
    with pytest.raises(ConfigError, match=field):
        RealTimeConfig(**{field: value})


def test_bench_worst_case_writes_its_table(tmp_path):
    with pytest.raises(SystemExit, match="no such folder"):
        bench_main(["--states", "12", "--out", str(tmp_path), "--data", str(tmp_path / "none")])
    bench_main(["--states", "12", "--events", "0", "--out", str(tmp_path)])
    out = json.loads((tmp_path / "bench_worst_case.json").read_text())
    assert out["default"] == "default"
    names = [c["name"] for c in out["configs"]]
    assert "default" in names and "before" in names
    for c in out["configs"]:
        assert {"name", "p50_ms", "p99_ms", "p999_ms", "max_ms", "fallbacks", "n"} <= set(c)
        assert c["n"] == 12
    assert "Adversarial cold-start set" in (tmp_path / "bench_worst_case.md").read_text()


def test_the_closed_loops_planners_decide_by_iteration_budgets_alone():
    from mpcmerge.planning.registry import make_planner

    planner = make_planner("mpc")
    assert planner.config.realtime.deadline_ms == 10.0 and not planner.config.clocked
    assert MPCConfig().clocked and planner._qp.max_iter == MPCConfig().realtime.osqp_budget_iter
    # a budget, not the clock: the same steps give the same commands, however slow the machine
    runs = []
    for _ in range(2):
        planner.reset()
        runs.append(
            [
                planner.plan(leader_obs(25.0 - 0.3 * k, 15.0, 12.0, t=0.1 * k, s_ego=1.5 * k), None)
                for k in range(10)
            ]
        )
    assert [r.accel_mps2 for r in runs[0]] == [r.accel_mps2 for r in runs[1]]
