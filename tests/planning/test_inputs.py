"""Planner inputs: what every planner refuses (a ConfigError naming the field) and what it handles.

The rule planner, the MPC and the contingency MPC run the same checks
(:func:`~mpcmerge.planning.scene.check_observation`, :func:`~mpcmerge.planning.scene.predictions_by_id`);
the property tests at the end step each through random scenes over the whole observation space.
"""

from __future__ import annotations

import contextlib
import math
import re
import warnings
from collections.abc import Iterator
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mpcmerge.exceptions import ConfigError
from mpcmerge.planning.base import (
    MAX_ACCEL_MPS2,
    MAX_LATERAL_OFFSET_M,
    MAX_SPEED_MPS,
    ClampedInputWarning,
    Observation,
    Planner,
    PlanResult,
    SurroundingVehicle,
    VehicleState,
)
from mpcmerge.planning.bounded import MIN_ITER_S
from mpcmerge.planning.contingency import ContingencyMPCPlanner
from mpcmerge.planning.mpc import MPCPlanner, SolverFallbackWarning
from mpcmerge.planning.params import StrategyParams
from mpcmerge.planning.registry import make_planner
from mpcmerge.planning.rule import RuleBasedPlanner
from mpcmerge.planning.scene import (
    EXTENSION_MARGIN_RATE_MPS,
    FORECAST_MAX_LEAD_S,
    check_observation,
    future_on,
)
from mpcmerge.prediction.base import Prediction

P = StrategyParams()
JERK_TOL = 0.1
"""The MPC's command keeps its jerk band to its solution check's tolerance (MPCPlanner, "Inputs")."""
L = 4.6
DT = 0.1
PLANNERS = ("rule", "mpc", "cmpc")


def make(name: str) -> Planner:
    """The planner under test: ``MPCPlanner()`` (the default config), the registry's ``"cmpc"``."""
    if name == "mpc":
        return MPCPlanner()
    return make_planner(name)


def car(vid=1, s=30.0, v=14.0, *, d=1.75, in_lane=True, length=L, a=0.0):
    return SurroundingVehicle(vid, VehicleState(s, v, a), d_m=d, length_m=length, in_ego_lane=in_lane)


def scene(*others, v_ego=14.0, a_ego=0.0, t=0.0):
    return Observation(
        t_s=t,
        ego=VehicleState(0.0, v_ego, a_ego),
        others=tuple(others),
        ego_length_m=L,
        lane_boundary_d_m=0.0,
        lane_left_boundary_d_m=3.5,
    )


def line(first, s0, v, *, steps=100, dt=DT, d=1.75, d_rate=0.0, margin_rate=0.0):
    """A constant-speed forecast whose first step is at ``first`` (``s0`` its position then)."""
    tau = dt * np.arange(steps)
    return Prediction(
        t_s=first + tau,
        s_m=s0 + v * tau,
        d_m=d + d_rate * tau,
        v_mps=np.full(steps, v),
        s_margin_m=margin_rate * tau,
        d_margin_m=np.zeros(steps),
        predictor="test",
    )


@contextlib.contextmanager
def quiet() -> Iterator[None]:
    """Let fallbacks and clamps pass (each warned once per planner)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SolverFallbackWarning)
        warnings.simplefilter("ignore", ClampedInputWarning)
        yield


def assert_command_in_limits(res: PlanResult) -> None:
    assert math.isfinite(res.accel_mps2)
    assert -P.a_d_mps2 - 1e-9 <= res.accel_mps2 <= P.a_max_mps2 + 1e-9


# -- forecasts: stale, misaligned, short, NaN, ids --------------------------------------------------


@pytest.mark.parametrize("name", PLANNERS)
def test_a_stale_forecast_is_refused_by_every_planner(name):
    """First time before the observation's (wholly or partly in the past): a ConfigError."""
    planner = make(name)
    obs = scene(car(), t=10.0)
    past = line(5.0, 30.0, 14.0, steps=20)  # 5.0 … 6.9 s, all before 10 s
    partly = line(9.5, 30.0, 14.0)  # 9.5 … 19.4 s: its first steps are the past
    for pred in (past, partly, {1: past}):
        with pytest.raises(ConfigError, match=r"vehicle 1 is stale.*Prediction\.t_s\[0\]"):
            planner.plan(obs, pred)
    # the observation's own time, or a rounding below it, is not stale
    with quiet():
        for first in (10.0, 10.0 - 1e-9, 10.1):
            assert_command_in_limits(planner.plan(obs, line(first, 30.0, 14.0)))


@pytest.mark.parametrize("name", PLANNERS)
def test_a_forecast_that_starts_late_is_misaligned_for_every_planner(name):
    """First time more than FORECAST_MAX_LEAD_S after the observation: the near future is not covered."""
    planner = make(name)
    obs = scene(car(), t=10.0)
    late = line(10.0 + FORECAST_MAX_LEAD_S + 0.5, 50.0, 14.0)
    with pytest.raises(ConfigError, match=r"vehicle 1 is misaligned.*Prediction\.t_s\[0\].*1\.500 s after"):
        planner.plan(obs, {1: late})
    with quiet():
        assert_command_in_limits(planner.plan(obs, line(10.0 + FORECAST_MAX_LEAD_S, 44.0, 14.0)))


def test_before_its_first_step_a_forecast_is_its_first_step_run_back():
    """A forecast that starts 0.8 s after the observation: the QP's first steps run the first step
    back at its speed (not its first position held), so the vehicle is where it is now."""
    pred = line(0.8, 30.0 + 14.0 * 0.8, 14.0)  # the vehicle at 30 m now, at 14 m/s
    t = DT * np.arange(1, 101)
    s, v, m = future_on(pred, t)
    np.testing.assert_allclose(s, 30.0 + 14.0 * t, atol=1e-9)
    np.testing.assert_allclose(v, 14.0)
    assert np.all(m == 0.0)
    planner = MPCPlanner()
    on_time = planner.qp_data(scene(car()), {1: line(DT, 30.0 + 14.0 * DT, 14.0, steps=120)})
    late = planner.qp_data(scene(car()), {1: pred})
    rows = planner.layout.rows_headway
    np.testing.assert_allclose(late.upper[rows], on_time.upper[rows], atol=1e-9)


@pytest.mark.parametrize("steps", [1, 2, 30])
def test_a_short_forecast_continues_at_constant_speed_in_every_planner(steps):
    """One step, or fewer steps than the horizon: past its end the vehicle keeps its last speed
    (never held still), the margin grows at EXTENSION_MARGIN_RATE_MPS (or faster, the forecast's
    own rate); the MPC's headway bound follows, and every planner plans with it."""
    v = 12.0
    pred = line(DT, 20.0 + v * DT, v, steps=steps, margin_rate=0.2)  # the leader at 20 m now
    t = DT * np.arange(1, 101)
    s, v_hat, m = future_on(pred, t)
    np.testing.assert_allclose(s, 20.0 + v * t, atol=1e-9)
    np.testing.assert_allclose(v_hat, v)
    t_end = DT * steps
    rate = EXTENSION_MARGIN_RATE_MPS  # 0.5 m/s > the forecast's own 0.2 m/s
    np.testing.assert_allclose(
        m[t > t_end + 1e-9], 0.2 * (t_end - DT) + rate * (t[t > t_end + 1e-9] - t_end), atol=1e-9
    )
    planner = MPCPlanner()
    obs = scene(car(s=20.0, v=v))
    ub = planner.qp_data(obs, {1: pred}).upper[planner.layout.rows_headway]
    assert ub[-1] > 20.0 + v * 10.0 - 30.0  # the leader 10 s on, not where its forecast ended
    with quiet():
        for name in PLANNERS:
            assert_command_in_limits(make(name).plan(obs, pred))


@pytest.mark.parametrize("field", ["t_s", "s_m", "d_m", "v_mps", "s_margin_m", "d_margin_m"])
@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_a_non_finite_forecast_is_a_config_error_naming_the_field(field, bad):
    pred = line(DT, 30.0, 14.0, steps=10)
    values = {n: getattr(pred, n).copy() for n in ("t_s", "s_m", "d_m", "v_mps", "s_margin_m", "d_margin_m")}
    values[field][4] = bad
    with pytest.raises(ConfigError, match=rf"Prediction\.{field} holds non-finite values"):
        Prediction(**values, predictor="test")
    paths = np.stack([values["s_m"], values["d_m"], values["v_mps"]], axis=-1)[None]
    with pytest.raises(ConfigError, match=r"Prediction\.\w+ holds non-finite values"):
        Prediction.batch(
            values["t_s"][None],
            paths,
            values["s_margin_m"][None],
            values["d_margin_m"][None],
            predictor="test",
            p_aggressive=[None],
        )


def test_non_finite_modes_or_merge_probabilities_are_config_errors():
    pred = line(DT, 30.0, 14.0, steps=10)
    modes = np.stack([np.stack([pred.s_m, pred.d_m, pred.v_mps], axis=-1)] * 2)
    modes[1, 3, 0] = np.nan
    with pytest.raises(ConfigError, match=r"Prediction\.modes must be finite"):
        replace(pred, modes=modes, mode_probs=np.array([0.5, 0.5]))
    with pytest.raises(ConfigError, match=r"Prediction\.p_merge"):
        replace(pred, p_merge=np.full(10, np.nan))


@pytest.mark.parametrize("name", PLANNERS)
def test_forecast_ids_must_match_the_scene_for_every_planner(name):
    planner = make(name)
    obs = scene(car(1), car(2, s=60.0))
    with pytest.raises(ConfigError, match=r"vehicle 9, which is not in Observation\.others \(ids \[1, 2\]\)"):
        planner.plan(obs, {1: line(DT, 30.0, 14.0), 9: line(DT, 30.0, 14.0)})
    with pytest.raises(ConfigError, match=r"vehicle '1', which is not in Observation\.others"):
        planner.plan(obs, {"1": line(DT, 30.0, 14.0)})  # a key of another type is another id
    with pytest.raises(ConfigError, match="vehicle 2 is a NoneType, not a Prediction"):
        planner.plan(obs, {2: None})
    with quiet():
        assert_command_in_limits(planner.plan(obs, {2: line(DT, 60.0, 14.0)}))  # a subset is fine
        # a single forecast with nothing perceived is ignored (documented)
        assert_command_in_limits(planner.plan(scene(), line(DT, 30.0, 14.0)))


# -- observations out of range -------------------------------------------------------------------


@pytest.mark.parametrize(
    ("build", "field"),
    [
        (lambda: scene(t=float("nan")), r"Observation\.t_s must be finite"),
        (lambda: scene(t=float("inf")), r"Observation\.t_s must be finite"),
        (lambda: replace(scene(), ego_length_m=-1.0), r"Observation\.ego_length_m"),
        (lambda: replace(scene(), ego_length_m=float("nan")), r"Observation\.ego_length_m"),
        (lambda: car(length=-0.5), r"SurroundingVehicle\.length_m of vehicle 1"),
        (lambda: car(length=float("inf")), r"SurroundingVehicle\.length_m of vehicle 1"),
        (lambda: car(d=float("nan")), r"SurroundingVehicle\.d_m of vehicle 1"),
        (lambda: car(d=MAX_LATERAL_OFFSET_M + 1.0), r"SurroundingVehicle\.d_m of vehicle 1"),
        (lambda: car(d=-1e9), r"SurroundingVehicle\.d_m of vehicle 1"),
        (lambda: replace(car(), width_m=-1.0), r"SurroundingVehicle\.width_m"),
        (lambda: replace(scene(), lane_boundary_d_m=float("nan")), r"Observation\.lane_boundary_d_m"),
        (lambda: replace(scene(), lane_boundary_d_m=-float("inf")), r"Observation\.lane_boundary_d_m"),
        (lambda: replace(scene(), lane_boundary_d_m=-2000.0), r"Observation\.lane_boundary_d_m"),
        (
            lambda: replace(scene(), lane_left_boundary_d_m=float("nan")),
            r"Observation\.lane_left_boundary_d_m",
        ),
        (lambda: replace(scene(), lane_left_boundary_d_m=5000.0), r"Observation\.lane_left_boundary_d_m"),
        (lambda: VehicleState(0.0, float("nan")), r"VehicleState\.v_mps must be finite"),
        (lambda: VehicleState(float("inf"), 1.0), r"VehicleState\.s_m must be finite"),
        (lambda: VehicleState(0.0, 1.0, float("-inf")), r"VehicleState\.a_mps2 must be finite"),
    ],
)
def test_an_observation_field_out_of_range_is_a_config_error_naming_it(build, field):
    with pytest.raises(ConfigError, match=field):
        build()


def test_edge_values_inside_the_ranges_are_accepted():
    """Zero lengths and widths, offsets at the bound, an infinite left boundary, negative time."""
    vehicle = replace(car(length=0.0, d=MAX_LATERAL_OFFSET_M, in_lane=False), width_m=0.0)
    obs = Observation(t_s=-5.0, ego=VehicleState(0.0, 0.0), others=(vehicle,), ego_length_m=0.0)
    assert obs.lane_left_boundary_d_m == math.inf
    for name in PLANNERS:
        assert_command_in_limits(make(name).plan(obs, None))


@pytest.mark.parametrize("name", PLANNERS)
@pytest.mark.parametrize(
    ("obs", "field"),
    [
        (scene(v_ego=-0.1), r"Observation\.ego\.v_mps must be in \[0, 90\]"),
        (scene(v_ego=-1e-12), r"Observation\.ego\.v_mps must be in \[0, 90\]"),
        (scene(v_ego=MAX_SPEED_MPS + 0.1), r"Observation\.ego\.v_mps"),
        (scene(car(), car(2, v=95.0)), r"Observation\.others\[1\]\.state\.v_mps \(vehicle 2\)"),
        (scene(car(v=-400.0)), r"Observation\.others\[0\]\.state\.v_mps \(vehicle 1\)"),
        (scene(a_ego=MAX_ACCEL_MPS2 + 1.0), r"Observation\.ego\.a_mps2 must be within"),
        (scene(a_ego=-1e6), r"Observation\.ego\.a_mps2 must be within"),
    ],
)
def test_speeds_and_accelerations_out_of_range_are_refused_by_every_planner(name, obs, field):
    with pytest.raises(ConfigError, match=field):
        make(name).plan(obs, None)


@pytest.mark.parametrize("name", PLANNERS)
def test_a_vehicle_backing_up_is_planned_against_as_it_moves(name):
    """A perceived vehicle's negative speed (recorded noise at standstill, a vehicle reversing) is
    in the contract: constant speed toward the ADS, the cautious reading."""
    obs = scene(car(s=60.0, v=-2.0))
    with quiet():
        assert_command_in_limits(make(name).plan(obs, None))
    mpc = MPCPlanner()
    ub = mpc.qp_data(obs, None).upper[mpc.layout.rows_headway]
    assert np.all(np.diff(ub) < 0)  # the leader comes closer at every step


@pytest.mark.parametrize("name", PLANNERS)
@pytest.mark.parametrize("a0", [-12.0, -6.5, 2.5, 12.0, 49.0])
def test_an_ego_acceleration_beyond_the_actuator_limits_is_clamped(name, a0):
    """Planned from the nearest limit, flagged on the result, warned once per planner; the command
    is within the limits and within one step's jerk of that limit (MPCs: [−j_emergency, j_max])."""
    planner = make(name)
    limit = min(max(a0, -P.a_d_mps2), P.a_max_mps2)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        warnings.simplefilter("ignore", SolverFallbackWarning)
        results = [planner.plan(scene(a_ego=a0, t=k * DT), None) for k in range(2)]
    assert [w.category for w in caught] == [ClampedInputWarning]  # once per planner
    assert f"{a0!r} m/s^2" in str(caught[0].message)
    for k, res in enumerate(results):
        assert res.ego_accel_clamped
        assert_command_in_limits(res)
        band = _jerk_claimed(name, res, scene(a_ego=a0, t=k * DT), limit)
        if band is not None:  # the rule planner: unless the state's band excludes the limit
            assert band[0] - 1e-6 <= res.accel_mps2 <= band[1] + 1e-6
    clamped, flagged = check_observation(scene(a_ego=a0), P)
    assert flagged and clamped.ego.a_mps2 == limit and clamped.ego.v_mps == 14.0


def test_a_rounding_beyond_a_limit_is_clamped_without_a_flag():
    obs = scene(a_ego=-P.a_d_mps2 - 1e-9)
    clamped, flagged = check_observation(obs, P)
    assert not flagged and clamped.ego.a_mps2 == -P.a_d_mps2
    same, flagged = check_observation(scene(a_ego=-P.a_d_mps2), P)
    assert not flagged and same.ego.a_mps2 == -P.a_d_mps2
    for name in PLANNERS:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", SolverFallbackWarning)
            assert not make(name).plan(obs, None).ego_accel_clamped  # no ClampedInputWarning either


@pytest.mark.parametrize("name", ["mpc", "cmpc"])
def test_the_braking_fallback_from_a_high_measured_acceleration_stays_within_the_limits(name):
    """Before the clamp the maximum-braking fallback, max(−a_d, a_0 − j_emergency·dt), commanded
    10.5 m/s² from a_0 = 12 m/s² (a leader at 5 m/s 3 m ahead of the ADS at 30 m/s); now the
    braking starts from a_max, one emergency jerk step down."""
    obs = scene(car(s=L + 3.0, v=5.0), v_ego=30.0, a_ego=12.0)
    with quiet():
        res = make(name).plan(obs, None)
    assert res.emergency and res.ego_accel_clamped
    assert res.accel_mps2 == pytest.approx(P.a_max_mps2 - P.jerk_emergency_mps3 * DT)


def test_a_planner_keeps_planning_after_thousands_of_cold_steps():
    """The bounded solver's running mean of its iteration time (the deadline's iteration cap is
    time left / mean) is floored at MIN_ITER_S. PIQP reports ``info.run_time`` 0 unless it times
    itself: the mean fell by a fifth per solve, underflowed after about 3200 bounded solves, and
    every later clocked step raised OverflowError (benchmarks/fuzz_planner.py, 100 000 scenes)."""
    planner = MPCPlanner()
    bounded = planner._bounded
    assert bounded is not None
    bounded.iter_s = 2.0 * MIN_ITER_S  # where ~50 solves had brought the mean from 1e-4
    obs = scene(car(s=20.0, v=5.0))
    with quiet():
        for k in range(10):  # a jump in time: a cold step, the bounded solver
            assert_command_in_limits(planner.plan(replace(obs, t_s=obs.t_s + 100.0 * k), None))
    assert bounded.iter_s >= MIN_ITER_S
    assert int(1.0 / bounded.iter_s) < 2**62  # a second left is still a finite iteration cap


# -- property tests over the whole observation space --------------------------------------------------

_forecast = st.fixed_dictionaries(
    {
        "steps": st.sampled_from([1, 2, 10, 100, 150]),
        "dt": st.sampled_from([0.1, 0.2, 0.5]),
        "lead": st.one_of(st.none(), st.floats(0.0, FORECAST_MAX_LEAD_S)),  # None: one step dt
        "accel": st.floats(-9.0, 3.0),
        "d_rate": st.floats(-2.0, 2.0),
        "margin_rate": st.floats(0.0, 1.5),
        "p_merge": st.booleans(),
        "modes": st.booleans(),
        "seed": st.integers(0, 2**16),
    }
)
_vehicle = st.fixed_dictionaries(
    {
        "gap": st.one_of(
            st.just(0.0), st.floats(-40.0, 40.0), st.floats(-300.0, 300.0), st.floats(-1e5, 1e5)
        ),
        "v": st.one_of(st.sampled_from([0.0, 60.0]), st.floats(0.0, 60.0), st.floats(-3.0, 0.0)),
        "a": st.one_of(st.just(0.0), st.floats(-15.0, 5.0)),
        "d": st.one_of(st.floats(-8.0, 8.0), st.floats(-MAX_LATERAL_OFFSET_M, MAX_LATERAL_OFFSET_M)),
        "sensor": st.sampled_from([None, None, True, False]),  # None: in_ego_lane from the offset
        "length": st.one_of(st.just(0.0), st.floats(0.0, 25.0)),
        "width": st.one_of(st.just(0.0), st.floats(0.0, 3.0)),
        "forecast": st.one_of(st.none(), _forecast),
    }
)
_scene = st.fixed_dictionaries(
    {
        "t": st.one_of(st.just(0.0), st.floats(-100.0, 1e5)),
        "s": st.one_of(st.just(0.0), st.floats(-1e6, 1e6)),
        "v": st.one_of(st.sampled_from([0.0, 60.0]), st.floats(0.0, 60.0)),
        "a": st.one_of(
            st.sampled_from([-P.a_d_mps2, P.a_max_mps2]),
            st.floats(-P.a_d_mps2, P.a_max_mps2),
            st.floats(-MAX_ACCEL_MPS2, MAX_ACCEL_MPS2),  # beyond the limits: clamped
        ),
        "ego_length": st.one_of(st.just(L), st.floats(0.0, 20.0)),
        "right": st.one_of(st.just(0.0), st.floats(-10.0, 10.0)),
        "lane_width": st.one_of(st.none(), st.floats(0.5, 8.0)),  # None: inf
        "vehicles": st.one_of(st.lists(_vehicle, max_size=4), st.lists(_vehicle, min_size=20, max_size=30)),
        "given": st.sampled_from(["none", "single", "mapping", "mapping"]),
        "steps": st.integers(1, 3),
    }
)


def _forecast_of(vehicle: SurroundingVehicle, t: float, f: dict) -> Prediction:
    """A valid random forecast of ``vehicle`` made at ``t``."""
    rng = np.random.default_rng(f["seed"])
    dt = f["dt"]
    lead = dt if f["lead"] is None else f["lead"]
    tau = lead + dt * np.arange(f["steps"])
    st_ = vehicle.state
    v = np.maximum(st_.v_mps + f["accel"] * tau, 0.0)
    s = (
        st_.s_m
        + st_.v_mps * tau[0]
        + np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(tau))])
    )
    h = len(tau)
    kw: dict = {}
    if f["p_merge"]:
        kw["p_merge"] = np.maximum.accumulate(np.clip(rng.uniform(-0.5, 1.2, h), 0.0, 1.0))
    if f["modes"]:
        k = int(rng.integers(2, 4))
        modes = np.empty((k, h, 3))
        for m in range(k):
            v_m = np.maximum(st_.v_mps + rng.uniform(-6.0, 2.0) * tau, 0.0)
            modes[m] = np.stack(
                [st_.s_m + np.cumsum(v_m) * dt, vehicle.d_m + rng.uniform(-2, 2) * tau, v_m], -1
            )
        kw["modes"], kw["mode_probs"] = modes, rng.dirichlet(np.ones(k))
    return Prediction(
        t_s=t + tau,
        s_m=s,
        d_m=vehicle.d_m + f["d_rate"] * tau,
        v_mps=v,
        s_margin_m=f["margin_rate"] * tau,
        d_margin_m=0.3 * f["margin_rate"] * tau,
        predictor="random",
        **kw,
    )


def _build(x: dict, t: float, ego: VehicleState, moved: float = 0.0):
    """The observation and forecasts of a drawn scene at time ``t`` (vehicles moved ``moved`` s)."""
    right = x["right"]
    left = math.inf if x["lane_width"] is None else right + x["lane_width"]
    others = []
    for i, w in enumerate(x["vehicles"]):
        d = w["d"]
        in_lane = right <= d < left if w["sensor"] is None else w["sensor"]
        state = VehicleState(x["s"] + w["gap"] + w["v"] * moved, w["v"], w["a"])
        others.append(
            SurroundingVehicle(i, state, d_m=d, length_m=w["length"], in_ego_lane=in_lane, width_m=w["width"])
        )
    obs = Observation(
        t_s=t,
        ego=ego,
        others=tuple(others),
        ego_length_m=x["ego_length"],
        lane_boundary_d_m=right,
        lane_left_boundary_d_m=left,
    )
    preds = {
        o.vehicle_id: _forecast_of(o, t, w["forecast"])
        for o, w in zip(others, x["vehicles"], strict=True)
        if w["forecast"]
    }
    if x["given"] == "none":
        return obs, None
    if x["given"] == "single":
        first = x["vehicles"][0]["forecast"] if x["vehicles"] else None
        return obs, (preds.get(0) if first else None)
    return obs, preds


def _jerk_claimed(name: str, res: PlanResult, obs: Observation, a0: float) -> tuple[float, float] | None:
    """The command's jerk band the planner claims from ``a0`` (the clamped a_0); ``None`` if none."""
    if obs.ego.v_mps <= 0.0:
        return None  # standstill: a negative command becomes 0
    if name == "rule":
        rta = res.state.value == "rta"
        if not -(P.a_d_mps2 if rta else P.a_comfort_mps2) <= a0 <= P.a_max_mps2:
            return None  # the state's band wins
        j_lo = P.jerk_emergency_mps3 if rta else P.jerk_max_mps3
        return a0 - j_lo * DT, a0 + P.jerk_max_mps3 * DT
    if res.fallback == "previous plan":
        return None
    return a0 - P.jerk_emergency_mps3 * DT, a0 + P.jerk_max_mps3 * DT


_PLANNERS: dict[str, Planner] = {}


def _planner(name: str) -> Planner:
    if name not in _PLANNERS:  # made once: the MPCs' set-up is the slow part
        _PLANNERS[name] = make(name)
    planner = _PLANNERS[name]
    planner.reset()
    return planner


@pytest.mark.parametrize("name", PLANNERS)
@settings(
    max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large]
)
@given(x=_scene)
def test_every_in_contract_step_gives_a_finite_command_within_the_limits(name, x):
    """0–30 vehicles, extreme finite states, with and without forecasts, 1–3 consecutive steps (the
    warm start carries over): no error, a finite command within [−a_d, a_max] and the claimed jerk
    band, the clamp flagged exactly when a_0 lies beyond the limits. (How long a step takes is
    measured in ``benchmarks/fuzz_planner.py``, not asserted here.)"""
    planner = _planner(name)
    ego = VehicleState(x["s"], x["v"], x["a"])
    with quiet():
        for k in range(x["steps"]):
            obs, preds = _build(x, x["t"] + k * DT, ego, moved=k * DT)
            res = planner.plan(obs, preds)
            assert_command_in_limits(res)
            a0 = min(max(obs.ego.a_mps2, -P.a_d_mps2), P.a_max_mps2)
            assert res.ego_accel_clamped == (abs(obs.ego.a_mps2 - a0) > 1e-6)
            band = _jerk_claimed(name, res, obs, a0)
            if band is not None:  # to the tolerance of the MPC's own solution check
                assert band[0] - JERK_TOL <= res.accel_mps2 <= band[1] + JERK_TOL, (res, a0)
            if res.critical_vehicle_id is not None:
                assert res.vehicle_states[res.critical_vehicle_id] is res.state
            # the next step: the ADS moved by its command, its acceleration the command
            v = max(obs.ego.v_mps + res.accel_mps2 * DT, 0.0)
            ego = VehicleState(obs.ego.s_m + 0.5 * (obs.ego.v_mps + v) * DT, v, res.accel_mps2)


_BAD = {
    "stale": r"vehicle \d+ is stale.*Prediction\.t_s\[0\]",
    "misaligned": r"vehicle \d+ is misaligned.*Prediction\.t_s\[0\]",
    "unknown id": r"which is not in Observation\.others",
    "negative ego speed": r"Observation\.ego\.v_mps",
    "ego too fast": r"Observation\.ego\.v_mps",
    "vehicle too fast": r"Observation\.others\[\d+\]\.state\.v_mps \(vehicle \d+\)",
    "absurd acceleration": r"Observation\.ego\.a_mps2",
}


@pytest.mark.parametrize("name", PLANNERS)
@settings(
    max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large]
)
@given(x=_scene, bad=st.sampled_from(sorted(_BAD)), amount=st.floats(0.01, 1e4))
def test_every_out_of_contract_step_is_a_config_error_naming_the_field(name, x, bad, amount):
    """The same scenes with one input outside the contract: a ConfigError whose message names the
    field (and the vehicle), never a command."""
    planner = _planner(name)
    obs, preds = _build(x, x["t"], VehicleState(x["s"], x["v"], x["a"]))
    preds = dict(preds) if isinstance(preds, dict) else {}
    if bad in ("stale", "misaligned", "unknown id", "vehicle too fast") and not obs.others:
        obs = replace(obs, others=(car(0, s=obs.ego.s_m + 30.0),))
    if bad in ("stale", "misaligned"):
        shift = -amount if bad == "stale" else FORECAST_MAX_LEAD_S + amount
        preds[0] = line(obs.t_s + shift, obs.others[0].state.s_m, 10.0)
    elif bad == "unknown id":
        preds[len(obs.others) + 7] = line(obs.t_s + DT, 0.0, 10.0)
    elif bad == "negative ego speed":
        obs = replace(obs, ego=replace(obs.ego, v_mps=-amount * 1e-3))
    elif bad == "ego too fast":
        obs = replace(obs, ego=replace(obs.ego, v_mps=MAX_SPEED_MPS + amount))
    elif bad == "vehicle too fast":
        o = obs.others[-1]
        fast = replace(o, state=replace(o.state, v_mps=-(MAX_SPEED_MPS + amount)))
        obs = replace(obs, others=(*obs.others[:-1], fast))
    else:
        obs = replace(obs, ego=replace(obs.ego, a_mps2=MAX_ACCEL_MPS2 + amount))
    with quiet(), pytest.raises(ConfigError) as info:
        planner.plan(obs, preds)
    assert re.search(_BAD[bad], str(info.value)), str(info.value)


def test_the_contingency_planner_in_the_property_tests_is_the_registrys():
    assert isinstance(make("cmpc"), ContingencyMPCPlanner)
    assert type(make("rule")) is RuleBasedPlanner and type(make("mpc")) is MPCPlanner
