"""The receding-horizon MPC: the four driving states as data of one sparse QP solved by OSQP."""

from __future__ import annotations

import logging
import time
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from mpcmerge.exceptions import ConfigError
from mpcmerge.planning.base import (
    DrivingState,
    Observation,
    PlanResult,
    PlanStatus,
    Predictions,
)
from mpcmerge.planning.bounded import PIQPProblem
from mpcmerge.planning.model import jerk_integrator, jerk_limited_path
from mpcmerge.planning.params import StrategyParams
from mpcmerge.planning.qp import BIG, QPLayout, QPWeights, build_matrices, cost_vector
from mpcmerge.planning.scene import (
    Role,
    Scene,
    SceneVehicle,
    assess_scene,
    check_observation,
    checked_once,
    cruise_speed_mps,
    future_on,
    predictions_by_id,
)
from mpcmerge.planning.situation import Situation

__all__ = [
    "BRAKING_LAWS",
    "Clock",
    "MPCConfig",
    "MPCPlanner",
    "OSQPProblem",
    "QPData",
    "SolverFallbackWarning",
    "constraints_hold",
    "shift_solution",
    "solve_in_time",
]

logger = logging.getLogger(__name__)

Clock = Callable[[], float]
"""A clock: seconds since any fixed point (``time.perf_counter`` for the step's deadline)."""
DEFAULT_CLOCK: Clock | None = None
"""The deadline clock of a planner made without ``clock=`` (``None``: the wall clock,
``time.perf_counter``). A test suite may set it to a clock of its own, so that no result depends
on how busy the machine is."""


BRAKING_LAWS = ("as_needed", "maximum")
"""The values of :attr:`MPCConfig.braking`."""


def _clock(clock: Clock | None) -> tuple[Clock, bool]:
    """The clock a planner uses and whether it is the real one (wall time)."""
    chosen = clock if clock is not None else DEFAULT_CLOCK
    return (time.perf_counter, True) if chosen is None else (chosen, chosen is time.perf_counter)


class SolverFallbackWarning(RuntimeWarning):
    """A step had no solution and the planner used a fallback; the message names the cause.

    Once per planner and episode: after :meth:`MPCPlanner.reset` a fallback warns again.
    """


@dataclass(frozen=True, kw_only=True)
class MPCConfig:
    """Configuration of :class:`MPCPlanner`."""

    horizon_steps: int = 100
    """N, the number of steps of the horizon."""
    dt_s: float = 0.1
    """Step of the horizon and the control interval [s]."""
    strategy: StrategyParams = field(default_factory=StrategyParams)
    """The four-state logic's distances and the actuator limits (shared with the rule planner)."""
    weights: QPWeights = field(default_factory=QPWeights)
    """Cost weights."""
    cruise_time_constant_s: float = 3.0
    """Time constant of the speed reference towards v_C in CRUISE [s]."""
    use_margins: bool = True
    """Tighten the headway constraint by the prediction's ``s_margin_m`` (its error quantile)."""
    monotone_margins: bool = True
    """A forecast's lower bound ``ŝ − margin`` is kept from falling behind the vehicle's current
    station or the bound of an earlier step: vehicles do not reverse, so ``s_k ≥ s_j`` for ``j ≤ k``
    and the running maximum of the bounds (floored at the current station) holds at the same level
    as each bound. A margin that grows faster than a slow vehicle moves (the transformer's error
    quantile grows by 3–5 m/s between 2 and 10 s) otherwise puts the headway bound of a slow or
    stopped leader behind the ADS late in the horizon: the QP needs the soft headway row's slack
    while braking at its limits, escalates to maximum braking, and OSQP runs to its iteration budget
    (docs/cosim.md, "With the transformer"). A zero margin (constant velocity, no forecast) is
    unchanged."""
    braking_leaders: bool = True
    """A leader (ahead in the ADS's lane) perceived braking (``state.a_mps2 < 0``) is taken to keep
    braking at that rate until it stops, wherever that lies behind its forecast or constant-speed
    extrapolation: the headway bounds and the rear guard's contact check use the nearer of the two.
    A forecast from the history of positions and speeds (constant velocity, the transformer) says
    nothing of a deceleration that began a moment ago; openpilot's lead model likewise extrapolates
    the lead's measured acceleration. Observations whose other vehicles carry no acceleration (the
    replays: ``a_mps2 = 0``) are unaffected."""
    headway_buffer_m: float = 0.5
    """Extra distance on the headway row [m], so that solver tolerance never puts the planned gap
    just inside D_S (which the state logic would read as RTA)."""
    yield_gap_m: float = 4.0
    """Room left in front of the ADS for a slow vehicle it yields to (AIA) [m]. The headway row
    toward a vehicle in AIA keeps ``D_s0 + buffer + ∂ v̂`` (``v̂`` its forecast speed) at least this
    large: a driver who merges from a standstill or a crawl needs a gap it accepts in front of its
    new follower, and ``D_s0 + buffer = 1.5 m`` is less than many accept (SUMO's lane changer wants
    at least the follower's ``minGap``, 1.0–3.5 m in the data set's two populations): an ADS that
    stopped 1.5 m behind a driver waiting at the end of the acceleration lane waited for it while it
    waited for the ADS (docs/cosim.md, "The jam is a standoff"). A vehicle merging at
    ``v̂ ≥ (yield_gap − D_s0 − buffer) / ∂`` (3.6 m/s by default) is unaffected, and so are the
    vehicles in the ADS's lane. The MPC also enters AIA for a vehicle whose predicted gap at the
    merge is below ``yield_gap − ∂ v̂`` (:func:`~mpcmerge.planning.scene.assess_scene`; the rule
    planner keeps the paper's ``D_S``). 0: the plain ``D_s0 + buffer`` and ``D_S``."""
    go_first: bool = True
    """A merge the ADS cannot yield to is left to the merger: no AIA for a vehicle whose predicted
    merge the ADS could not get behind even braking at ``a_d`` from now (at the emergency jerk,
    :func:`~mpcmerge.planning.model.jerk_limited_path`), when accelerating would
    put the vehicle wholly behind it by then (:func:`~mpcmerge.planning.situation.can_yield`).
    Without it an ADS that came to a stop beside a driver stopped half-way through its lane change
    stood until SUMO removed it, the driver waiting for the place the ADS occupied (docs/cosim.md).
    ``False``: the paper's AIA decision (as the rule planner)."""
    keep_to_cruise: bool = True
    """In every state the references follow the binding vehicle, capped at CRUISE's (speed to the
    cruise speed: v_C, or the lane's limit where the road gives a lower one,
    :func:`~mpcmerge.planning.scene.cruise_speed_mps`). The follow references alone, toward a
    merger far ahead or standing at the end of the acceleration lane, made the ADS speed up to
    18 m/s (v_C 13.72) toward the vehicle it was yielding to (event 0 of seed 42); behind a
    departing leader in recorded traffic they took it to 29 m/s on a road limited to 22.2 m/s,
    60 m ahead of where the human drove, into a merger's cut-in it then hit at maximum braking
    (seed 7, event 198; docs/planning.md). ``False``: the follow references alone (the paper's
    follow law, eq. 17, has no cap; the stored golden sequences were made so)."""
    aia_cruise_cap: bool | None = None
    """Deprecated (the cap held in AIA only): use :attr:`keep_to_cruise`, which it sets."""
    conflict_probability: float | None = 0.2
    """AIA for a vehicle outside the lane whose forecast carries a merge probability when the
    probability that it enters while the ADS, keeping its speed, would be within ``D_S`` of it
    (``D_C`` in AIA) plus the distance to come down to its speed at the comfort deceleration
    reaches this, summed over the entry times within t_p
    (:func:`~mpcmerge.planning.situation.conflict_entry`; ``p_merge`` is the entry time's
    distribution function). It replaces the first step with ``p_merge ≥ p*``
    (``StrategyParams.merge_probability_threshold``), which looks at when the vehicle may enter but
    not at where the ADS will be then: a driver waiting at the end of the acceleration lane whose
    merge probability rises slowly reached p* while the ADS was still far, and pulled out when it
    was close (docs/planning.md). 0.2 rather than 0.1: both gave no two-body collision on seed 42,
    and 0.1 jammed the co-simulation (yielding to drivers who did not go). ``None``: the p* rule,
    as the rule planner."""
    braking: str = "as_needed"
    """How hard RTA and an escalation brake (:data:`BRAKING_LAWS`). ``"as_needed"``: the least
    deceleration, in steps of 0.5 m/s² from the comfort limit up to ``a_d``, whose jerk-limited
    braking path (the QP's own model) keeps the ADS behind every bound of the headway row taken
    without its ``∂ v`` term, that is at least the standstill distance behind each forecast; a
    plan inside D_S but clear of that brakes at the comfort limits and uses the soft row's slack.
    Escalation (:attr:`escalate_slack_m`) and "no safe plan" are judged on that distance too.
    ``"maximum"``: the paper's RTA, ``a_d`` whenever the state is RTA or comfort braking cannot
    keep the whole headway row (D_S) (:meth:`paper`). Why: braking at ``a_d`` to restore D_S after
    a cut-in 7 m ahead closing at 2 m/s, or behind a seat placed inside D_S, reached 6 m/s² in 22
    of 227 recorded-traffic episodes (MPC + CV, seed 42) where the human it replaced braked at
    most 4.8 m/s² (p95); as needed, 15 (the oracle's 49 → 4), no contact at fault
    (docs/planning.md)."""
    escalate_slack_m: float = 0.5
    """When the plan at comfort braking (CRUISE, FOLLOW, AIA) violates the headway row by more than
    this anywhere on the horizon (its slack), or that solve fails, the step is solved again with
    the bounds of maximum braking: a conflict predicted in advance that comfort braking cannot
    resolve gets hard braking now, not at the merge [m]. ``inf``: never."""
    rear_guard: bool = True
    """With a follower close behind (:attr:`rear_ttc_s`, or inside its own D_S), maximum braking
    (RTA, or an escalation) is used only if braking at the comfort limits would run into a vehicle
    ahead; otherwise the step keeps the comfort bounds and the soft headway row lets the plan
    enter D_S (``PlanResult.rear_limited``). ``False``: the follower is ignored."""
    rear_ttc_s: float = 3.0
    """The follower is close when its time to collision with the ADS is below this [s]."""
    ttc_row: bool = False
    """Add the linear TTC row ``s + T* v ≤ ŝ_HDV − L + T* v̂_HDV`` (soft, with the same slack)."""
    ttc_time_s: float = 3.0
    """T* of the TTC row [s]."""
    eps_abs: float = 1e-3
    """OSQP absolute tolerance (1e-3 against 1e-4: a third fewer iterations; the command changes by
    far less than the actuator resolves, measured in ``benchmarks/bench_solver.py``)."""
    eps_rel: float = 1e-3
    """OSQP relative tolerance."""
    refine_eps: float = 1e-4
    """When a solve at ``eps_abs``/``eps_rel`` does not pass the planner's own constraint check
    (which happens on some cold starts), OSQP continues from it at this tolerance once, before the
    fallback is used (1e-4 against 1e-5: a third of the iterations, and every refined solve of
    the closed-loop sequences still passed the check; ``benchmarks/bench_solver.py``)."""
    max_iter: int = 4000
    """OSQP iteration budget of one solve. An iterate that reaches it is used if it passes the
    planner's own constraint check (status INACCURATE); otherwise it is refined. The few QPs that
    need thousands of iterations (headway slack active while braking at its limits) take 50–110 ms
    at 4000; a real-time budget (e.g. ``max_iter=300, refine_max_iter=1200``) caps them at the
    price of more fallbacks (measured in ``benchmarks/bench_cycle.py``)."""
    refine_max_iter: int = 4000
    """Iteration budget of the refinement (:attr:`refine_eps`)."""
    check_termination: int = 5
    """OSQP checks convergence every this many iterations (its default 25 makes every warm-started
    solve run at least 25 iterations; from a warm start 5–15 usually suffice)."""
    adaptive_rho_interval: int = 50
    """Iterations between OSQP's step-size (rho) updates; each update refactorises. OSQP's default (0:
    chosen from the setup time, a multiple of ``check_termination``) refactorised far more often
    with ``check_termination = 5``."""
    check_dualgap: bool = True
    """OSQP 1.x also requires a small duality gap to stop (OSQP 0.6 stopped on the primal and dual
    residuals alone); computing it is part of every termination check."""
    warm_start: bool = True
    """Warm-start each solve from the previous solution."""
    shift_warm_start: bool = True
    """Warm-start each step from the previous step's primal and dual solution shifted forward by
    the steps elapsed (the plan's tail extended at constant speed, stations re-expressed from the
    new origin) instead of the unshifted previous solution, which lies one step out of phase with
    the new horizon. Applies when the observation time advanced by a whole number of QP steps
    (1 … N−1) since the last solved step; otherwise, and after :meth:`MPCPlanner.reset`, the solve
    starts from OSQP's own iterate as without it. On the 1329 recorded 20-vehicle scene steps of
    ``benchmarks/bench_scene.py`` it cut the mean OSQP iterations per step from 118 to 65 and
    made the scene's solve time equal to the one-vehicle solve's (``bench_scene.md``); on the
    golden one-vehicle sequences it needs 42 % fewer iterations and lands closer to Clarabel's
    optimum. ``False``: the unshifted warm start, the previous default (the commands differ within
    OSQP's tolerance, by up to 0.12 m/s² on single steps; the docs say which closed-loop runs used
    which)."""
    backend: str = "osqp"
    """``"osqp"`` (set up once, update and warm-start) or a solver name of qpsolvers (the problem is
    solved anew each step; for comparisons)."""
    deadline_ms: float | None = 10.0
    """Wall-time bound of one :meth:`MPCPlanner.plan` step [ms] (docs/planning.md, "A step that
    finishes in time"). OSQP gets :attr:`osqp_share` of what is left after the data are assembled
    (its ``time_limit``); the refinement and the escalated solve only what is left then. A step
    that starts cold (after :meth:`~MPCPlanner.reset`, a jump in time, or a failed step) goes to
    the :attr:`bounded_solver` at once; so does a warm step whose OSQP solve did not finish in its
    share. Without a checked solution in time the command comes from the last plan shifted, if it
    still keeps this step's bounds, else from braking at comfort or, when nothing else keeps the
    headway, at maximum (``PlanResult.fallback``). ``None``: no deadline (OSQP's iteration budgets
    alone, as before)."""
    wall_clock_guard: bool = True
    """Enforce :attr:`deadline_ms` on the clock as well as by the iteration budgets
    (:attr:`osqp_budget_iter`, :attr:`bounded_max_iter`, which alone keep the step within it on
    this machine: ``benchmarks/bench_worst_case.py``): OSQP's ``time_limit``, and no escalated
    re-solve once the time is up. What the clock decides does not repeat: the closed loops
    (:func:`~mpcmerge.planning.registry.make_planner`) turn it off, so that their runs repeat
    exactly; a planner on a vehicle keeps it."""
    osqp_share: float = 0.5
    """Share of the step's remaining time OSQP may use before the bounded solver takes over."""
    bounded_solver: str | None = "piqp"
    """``"piqp"``: the interior-point solver of :mod:`mpcmerge.planning.bounded`, set up once and
    updated each step, for cold starts and OSQP solves that miss their share of the deadline.
    ``None``: OSQP alone."""
    osqp_budget_iter: int = 50
    """With a deadline and a bounded solver: OSQP's iteration budget of one solve (and of its
    refinement); a solve that reaches it is left for the bounded solver's solution. Warm-started
    OSQP needs 5–15 iterations on most steps; on the recorded merges of
    ``benchmarks/bench_worst_case.py`` a budget of 50 sent 1.7 % of the steps to PIQP with a step
    p99 of 3.1 ms, 250 sent 0.5 % with 4.7 ms (30: 8 %, 3.2 ms). An iteration budget rather than
    the clock decides, so that closed loops repeat exactly; OSQP's ``time_limit`` (its
    :attr:`osqp_share` of the time left) only guards a loaded machine."""
    bounded_max_iter: int = 60
    """Iteration cap of the bounded solver (the MPC's QPs need 9–20; 60 bounds a solve at about
    4 ms here)."""
    bounded_eps: float = 1e-5
    """Absolute tolerance of the bounded solver."""
    emergency_shortcut: bool = False
    """A step without a safe plan (:attr:`QPData.no_safe_plan`: braking as hard as the step's
    bounds allow still violates the headway row by more than :attr:`escalate_slack_m`) is
    recognised before solving either way, and goes straight to the bounded solver (OSQP needed
    thousands of iterations on these QPs). ``True``: no solve at all; the braking path is the
    plan and its first acceleration the command (``PlanResult.emergency``). Off by default: on
    the closed-loop emergencies of seed 42 the QP's optimum (Clarabel) brakes less than the path
    on the first step (by 0.25 m/s² at the median, up to 1.75), its jerk and acceleration costs
    traded against slack the path cannot remove anyway; with the shortcut every MPC episode
    without a forecast reached 6 m/s² (mean maximum deceleration 4.67 before)."""

    @classmethod
    def paper(cls, **overrides: Any) -> MPCConfig:
        """The preset of the paper's protocol (the two-body replay's Table 3 and Scenarios 1–4).

        The paper's laws where ours differ: RTA and escalations brake at ``a_d``
        (``braking="maximum"``) and the follow references are not capped at the cruise speed
        (``keep_to_cruise=False``, the paper's eq. 17). Every other field is the default;
        ``overrides`` set any field.
        """
        fields: dict[str, Any] = {"braking": "maximum", "keep_to_cruise": False}
        fields.update(overrides)
        return cls(**fields)

    @property
    def clocked(self) -> bool:
        """Whether the step watches the clock (a deadline and :attr:`wall_clock_guard`)."""
        return self.deadline_ms is not None and self.wall_clock_guard

    def __post_init__(self) -> None:
        if self.aia_cruise_cap is not None:
            warnings.warn(
                "MPCConfig.aia_cruise_cap is deprecated and will be removed: the references keep to "
                "the cruise speed in every state; use MPCConfig.keep_to_cruise",
                DeprecationWarning,
                stacklevel=3,
            )
            object.__setattr__(self, "keep_to_cruise", bool(self.aia_cruise_cap))
        if self.braking not in BRAKING_LAWS:
            raise ConfigError(f"MPCConfig.braking must be one of {BRAKING_LAWS}, got {self.braking!r}")
        if not isinstance(self.horizon_steps, int) or self.horizon_steps < 2:
            raise ConfigError(f"MPCConfig.horizon_steps must be an integer >= 2, got {self.horizon_steps!r}")
        if self.deadline_ms is not None and not (
            isinstance(self.deadline_ms, int | float)
            and np.isfinite(self.deadline_ms)
            and self.deadline_ms > 0
        ):
            raise ConfigError(
                f"MPCConfig.deadline_ms must be a positive finite number of milliseconds or None, "
                f"got {self.deadline_ms!r}"
            )
        if not (isinstance(self.osqp_share, int | float) and 0 < self.osqp_share <= 1):
            raise ConfigError(f"MPCConfig.osqp_share must be in (0, 1], got {self.osqp_share!r}")
        if self.bounded_solver not in (None, "piqp"):
            raise ConfigError(f"MPCConfig.bounded_solver must be 'piqp' or None, got {self.bounded_solver!r}")
        if not isinstance(self.bounded_max_iter, int) or self.bounded_max_iter < 1:
            raise ConfigError(
                f"MPCConfig.bounded_max_iter must be a positive integer, got {self.bounded_max_iter!r}"
            )
        if not (np.isfinite(self.bounded_eps) and self.bounded_eps > 0):
            raise ConfigError(
                f"MPCConfig.bounded_eps must be a positive finite number, got {self.bounded_eps!r}"
            )
        for name in (
            "max_iter",
            "refine_max_iter",
            "osqp_budget_iter",
            "check_termination",
            "adaptive_rho_interval",
        ):
            value = getattr(self, name)
            if not isinstance(value, int) or value < (1 if name.endswith("iter") else 0):
                raise ConfigError(f"MPCConfig.{name} must be a non-negative integer, got {value!r}")
        for name in (
            "dt_s",
            "cruise_time_constant_s",
            "ttc_time_s",
            "eps_abs",
            "eps_rel",
            "refine_eps",
            "rear_ttc_s",
        ):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise ConfigError(f"MPCConfig.{name} must be a positive finite number, got {value!r}")
        if self.conflict_probability is not None and not (
            isinstance(self.conflict_probability, int | float) and 0 < self.conflict_probability <= 1
        ):
            raise ConfigError(
                f"MPCConfig.conflict_probability must be in (0, 1] or None, got {self.conflict_probability!r}"
            )
        if not isinstance(self.yield_gap_m, int | float) or not (
            np.isfinite(self.yield_gap_m) and self.yield_gap_m >= 0
        ):
            raise ConfigError(f"MPCConfig.yield_gap_m must be a finite number >= 0, got {self.yield_gap_m!r}")
        if self.weights.w_e2 > 1e2:
            raise ConfigError(
                f"MPCConfig.weights.w_e2={self.weights.w_e2} > 1e2 makes OSQP hit its iteration limit; "
                "use <= 1e2"
            )


@dataclass(frozen=True)
class QPData:
    """The step-dependent data of the QP (what a mode changes)."""

    q: np.ndarray
    """Linear cost."""
    lower: np.ndarray
    """Constraint lower bounds."""
    upper: np.ndarray
    """Constraint upper bounds."""
    situation: Situation
    """The decision the data encode."""
    origin_s_m: float = 0.0
    """Station the QP's positions are measured from (the ADS's at the step) [m]."""
    emergency_braking: bool = False
    """The bounds are those of maximum braking although the state is not RTA (escalated)."""
    max_braking: bool = False
    """The bounds are those of maximum braking (RTA, or escalated)."""
    rear_limited: bool = False
    """Maximum braking was called for but a close follower kept the comfort bounds
    (:attr:`MPCConfig.rear_guard`)."""
    scene: Scene | None = None
    """The scene's decision (roles, each vehicle's state, the follower)."""
    headway_room_m: np.ndarray | None = None
    """Per step, the distance the headway row keeps beyond ``D_s0 + buffer`` for the vehicle whose
    bound it is (:attr:`MPCConfig.yield_gap_m`; ``None``: none anywhere) [m]."""
    y_ref: np.ndarray | None = None
    """The position reference of ``s_k + τ v_k`` on steps 1 … N (what ``q`` encodes) [m]."""
    v_ref: np.ndarray | None = None
    """The speed reference on steps 1 … N [m/s]."""
    braking_path: tuple[np.ndarray, np.ndarray] | None = None
    """Stations (from the origin) and speeds on steps 1 … N braking as hard as the data's bounds
    allow (``None`` without a headway bound)."""
    braking_accel_mps2: float = 0.0
    """The acceleration after one step of :attr:`braking_path` [m/s²]."""
    brake_limit_mps2: float = float("inf")
    """The step's maximum braking [m/s²]: ``a_d``, or with braking as needed and only vehicles
    not in the lane yet, :attr:`~mpcmerge.planning.params.StrategyParams.a_advance_mps2`; the
    maximum-braking fallback brakes at it (``inf``: ``a_d``)."""
    no_safe_plan: bool = False
    """Even :attr:`braking_path` violates the headway row by more than
    :attr:`MPCConfig.escalate_slack_m` (:attr:`MPCConfig.emergency_shortcut`)."""


def constraints_hold(a_mat: Any, z: np.ndarray, lower: np.ndarray, upper: np.ndarray, eps_rel: float) -> bool:
    """The planner's own check of a QP solution: finite, and ``l ≤ A z ≤ u`` to a loose tolerance.

    OSQP's tolerance holds on its scaled problem; what is physically negligible is accepted.
    """
    if not np.all(np.isfinite(z)):
        return False
    az = a_mat @ z
    scale = np.maximum(np.abs(az), np.minimum(np.abs(upper), np.abs(az) + 1.0))
    tol = 0.05 + 10.0 * eps_rel * scale
    return bool(np.all(az <= upper + tol) and np.all(az >= lower - tol))


def shift_solution(
    x: np.ndarray, y: np.ndarray, layout: QPLayout, elapsed_s: float, dt_s: float, moved_m: float
) -> tuple[np.ndarray, np.ndarray] | None:
    """A solution ``(x, y)`` of :class:`QPLayout` moved forward by ``elapsed_s``.

    :attr:`MPCConfig.shift_warm_start`.

    The states, jerks, slacks and the multipliers of each row block move forward by the whole
    number of steps elapsed (their tails repeated; stations extended at the last speed), and the
    stations are re-expressed from the new origin, ``moved_m`` ahead of the old. ``None`` when
    ``elapsed_s`` is not a whole number of steps in ``1 … N−1``.
    """
    lay, n = layout, layout.n_steps
    ratio = elapsed_s / dt_s
    m = round(ratio)
    if not 1 <= m < n or abs(ratio - m) > 1e-6:
        return None
    states = x[: 3 * (n + 1)].reshape(n + 1, 3)
    tail = np.repeat(states[-1:], m, axis=0)
    tail[:, 0] += states[-1, 1] * dt_s * np.arange(1, m + 1)
    shifted = np.vstack([states[m:], tail])
    shifted[:, 0] -= moved_m

    def block(v: np.ndarray, width: int) -> np.ndarray:
        tail = np.repeat(v[-width:].reshape(1, width), m, axis=0).ravel()
        return np.concatenate([v[width * m :], tail])

    jerk = x[lay.j(0) : lay.j(n - 1) + 1]
    slack = x[lay.slacks]
    x_new = np.concatenate([shifted.ravel(), block(jerk, 1), block(slack, 1)])
    y_new = y.copy()
    for rows, width in (
        (lay.rows_dyn, 3),
        (lay.rows_state, 3),
        (lay.rows_jerk, 1),
        (lay.rows_eps, 1),
        (lay.rows_headway, 1),
        (lay.rows_ttc, 1),
    ):
        if rows.stop > rows.start:
            y_new[rows] = block(y[rows], width)
    return x_new, y_new


MIN_BOUNDED_ITER = 8
"""Fewer bounded-solver iterations than this in the time left: no bounded solve (the MPC's QPs
need 9–20; an emergency's more)."""
DEADLINE_RESERVE = 0.1
"""Share of :attr:`MPCConfig.deadline_ms` kept for the step's end (the result, a fallback's check).
A solve given the time left ends up to 0.2 ms after it (OSQP's ``time_limit`` is checked between
iterations, after its vector update and any refactorisation) and the step's end takes 0.3 ms with
the previous-plan check: with 5 % (0.5 ms of 10) fuzzed contingency-MPC steps ended at 9.95 ms."""
BUDGET_STATUS = {"budget": "maximum iterations reached", "time": "time limit reached"}
"""Status of a solve stopped at its budget whose iterate fails the check."""
DATA_MARGIN = 1.5
"""An escalation builds its maximum-braking data only if the time left before the solve's end
holds this many times the step's last :meth:`MPCPlanner.qp_data` build (otherwise the step goes
to its fallback at once: a build finished after the deadline would leave no time to solve it)."""
NO_TIME_LIMIT_S = 1.0e10
"""OSQP's ``time_limit`` when the planner sets none [s]."""


class OSQPProblem:
    """One OSQP workspace of the MPC: set up once, then ``update(q, l, u)``, warm start, solve, check.

    Solved, solved inaccurately, or stopped at the iteration budget with an iterate (which the
    check decides on) gives a solution; otherwise the iterate is forgotten (after a failed solve
    OSQP's iterate is garbage, not NaN). A solution that fails the check is refined once at
    :attr:`MPCConfig.refine_eps`.

    ``clock``: the deadline's clock (default the wall clock). OSQP's own ``time_limit`` follows the
    wall clock only, so with another clock a solve is bounded by its iteration budget alone.
    """

    def __init__(
        self,
        p_mat: Any,
        a_mat: Any,
        config: MPCConfig,
        lower: np.ndarray,
        upper: np.ndarray,
        clock: Clock | None = None,
    ) -> None:
        import osqp

        self.clock, self.wall = _clock(clock)
        self.config = cfg = config
        self.A = a_mat
        # with a bounded solver OSQP's solve and refinement stop at its budget and the bounded
        # solver takes over: an iteration budget, not the clock, decides, so runs repeat exactly
        self.bounded = cfg.bounded_solver is not None and cfg.deadline_ms is not None
        self.max_iter = cfg.osqp_budget_iter if self.bounded else cfg.max_iter
        self.n_var, self.n_con = a_mat.shape[1], a_mat.shape[0]
        self._status = osqp.SolverStatus
        self.solver = osqp.OSQP()
        self.solver.setup(
            p_mat,
            np.zeros(self.n_var),
            a_mat,
            lower,
            upper,
            verbose=False,
            eps_abs=cfg.eps_abs,
            eps_rel=cfg.eps_rel,
            max_iter=self.max_iter,
            warm_starting=cfg.warm_start,
            polishing=False,
            check_termination=cfg.check_termination,
            adaptive_rho_interval=cfg.adaptive_rho_interval,
            check_dualgap=cfg.check_dualgap,
        )
        self.last_xy: tuple[np.ndarray, np.ndarray] | None = None
        """The last usable solution (primal, dual)."""
        self._limited = False
        self.timed_out = False
        """The last solve stopped at its ``time_limit``."""
        self.stopped = False
        """The last solve stopped at its iteration budget or its ``time_limit``."""
        self.cause = ""
        """Why the last :func:`solve_in_time` gave no solution that passed the check (``""``: it did)."""

    def adopt(self, x: np.ndarray, y: np.ndarray) -> None:
        """Take another solver's solution as the last one (and as OSQP's iterate)."""
        self.solver.warm_start(x=x, y=y)
        self.last_xy = (x, y)

    def solve(
        self, q: np.ndarray, lower: np.ndarray, upper: np.ndarray, time_limit_s: float | None = None
    ) -> tuple[np.ndarray | None, str, int]:
        """Update the vectors and solve: (solution or ``None``, status name, iterations).

        ``time_limit_s``: OSQP's ``time_limit`` for this solve (``None``: none).
        """
        self.solver.update(q=q, l=lower, u=upper)
        self._time_limit(time_limit_s)
        return self.take(self.solver.solve(raise_error=False))

    def _time_limit(self, seconds: float | None) -> None:
        if seconds is not None or self._limited:
            self.solver.update_settings(time_limit=NO_TIME_LIMIT_S if seconds is None else max(seconds, 1e-5))
            self._limited = seconds is not None

    def solve_checked(
        self,
        q: np.ndarray,
        lower: np.ndarray,
        upper: np.ndarray,
        *,
        until: float | None = None,
        share: float = 1.0,
    ) -> tuple[np.ndarray | None, str, int, bool]:
        """Solve, check the solution, refine once if OSQP's answer fails the check.

        ``until``: the :attr:`clock` time by which the solve must end (``None``: no deadline);
        the solve gets ``share`` of the time left, the refinement ``share`` of what is left then
        (as OSQP's ``time_limit`` when the clock is the wall clock).
        """
        now = self.clock
        timed = until is not None and self.wall
        limit = share * (until - now()) if timed and until is not None else None
        z, status, iters = self.solve(q, lower, upper, limit)
        feasible = z is not None and self.feasible(z, lower, upper)
        if z is not None and not feasible and not (until is not None and now() >= until):
            self._time_limit(share * (until - now()) if timed and until is not None else None)
            z, status, more = self.refine()
            iters += more
            feasible = z is not None and self.feasible(z, lower, upper)
            if not feasible and z is not None:
                self.forget()  # a budget iterate that failed twice is no warm start
        if status in ("budget", "time"):  # an iterate at the iteration budget or the time limit
            status = "inaccurate" if feasible else BUDGET_STATUS[status]
        return z, status, iters, feasible

    def feasible(self, z: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> bool:
        """:func:`constraints_hold` for this problem."""
        return constraints_hold(self.A, z, lower, upper, self.config.eps_rel)

    def refine(self) -> tuple[np.ndarray | None, str, int]:
        """Continue the last solve (warm) at ``refine_eps``, then restore the tolerances."""
        cfg = self.config
        self.solver.update_settings(
            eps_abs=cfg.refine_eps,
            eps_rel=cfg.refine_eps,
            max_iter=min(cfg.refine_max_iter, self.max_iter) if self.bounded else cfg.refine_max_iter,
        )
        try:
            res = self.solver.solve(raise_error=False)
        finally:
            self.solver.update_settings(eps_abs=cfg.eps_abs, eps_rel=cfg.eps_rel, max_iter=self.max_iter)
        return self.take(res)

    def take(self, res: Any) -> tuple[np.ndarray | None, str, int]:
        """An OSQP result as (solution, status name, iterations); keeps it for the warm start."""
        ok = self._status
        status = res.info.status_val
        self.timed_out = status == ok.OSQP_TIME_LIMIT_REACHED
        self.stopped = status in (ok.OSQP_MAX_ITER_REACHED, ok.OSQP_TIME_LIMIT_REACHED)
        if status in (ok.OSQP_SOLVED, ok.OSQP_SOLVED_INACCURATE) or (
            status in (ok.OSQP_MAX_ITER_REACHED, ok.OSQP_TIME_LIMIT_REACHED)
            and res.x is not None
            and np.all(np.isfinite(res.x))
        ):
            self.last_xy = (np.array(res.x), np.array(res.y))
            name = {
                ok.OSQP_SOLVED: "solved",
                ok.OSQP_SOLVED_INACCURATE: "inaccurate",
                ok.OSQP_TIME_LIMIT_REACHED: "time",
            }.get(status, "budget")
            return self.last_xy[0], name, int(res.info.iter)
        self.forget()
        return None, str(res.info.status), int(res.info.iter)

    def forget(self) -> None:
        """Start the next solve from zero, not from the last iterate."""
        self.solver.warm_start(x=np.zeros(self.n_var), y=np.zeros(self.n_con))
        self.last_xy = None


def solve_in_time(
    qp: OSQPProblem,
    bounded: PIQPProblem | None,
    q: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    *,
    until: float | None,
    cold: bool,
    share: float,
) -> tuple[np.ndarray | None, str, int, bool, str]:
    """OSQP, then the bounded solver if OSQP's answer fails the check (at once if ``cold``).

    ``until``: the ``qp.clock`` time by which the solve must end (``None``: no deadline);
    OSQP gets ``share`` of the time left. A bounded solution that passes the check becomes OSQP's
    last solution and iterate. (solution, status, iterations, passed, the solver that passed).
    Without a solution that passed, ``qp.cause`` says why (:func:`_cause`).
    """
    z, status, iters, feasible = None, "not solved", 0, False
    tried: list[str] = []  # what each solver gave, for the cause
    deadline = False
    qp.cause = ""
    if not (cold and bounded is not None):
        z, status, iters, feasible = qp.solve_checked(q, lower, upper, until=until, share=share)
        deadline = qp.timed_out or (until is not None and not feasible and qp.clock() >= until)
        if qp.stopped and bounded is not None:
            # an iterate at the budget (or the clock) is left for the bounded solver's solution:
            # more accurate, and what the clock decides would not repeat
            feasible = False
        tried.append(f"osqp {_outcome(status, z is not None and not feasible, iters)}")
        if feasible or bounded is None:
            if not feasible:
                qp.cause = _cause(tried, deadline, iters, status)
            return z, status, iters, feasible, "osqp" if feasible else ""
    cap = None
    if until is not None:  # as many iterations as the time left holds
        cap = int((until - qp.clock()) / bounded.iter_s)
        if cap < MIN_BOUNDED_ITER:
            tried.append(f"{bounded.name} not started: the time left held {max(cap, 0)} iterations")
            qp.cause = _cause(tried, True, iters, status)
            return z, status, iters, False, ""
    zb, status_b, more = bounded.solve(q, lower, upper, cap)
    iters += more
    if zb is not None and qp.feasible(zb, lower, upper):
        qp.adopt(zb, bounded.dual())
        return zb, "solved" if status_b == "solved" else "inaccurate", iters, True, bounded.name
    deadline = deadline or (status_b == "budget" and cap is not None and cap < bounded.max_iter)
    shown = BUDGET_STATUS["budget"] if status_b == "budget" else status_b
    tried.append(f"{bounded.name} {_outcome(shown, zb is not None, more)}")
    qp.cause = _cause(tried, deadline, iters, status_b)
    return z, status if z is not None else f"{bounded.name}: {status_b}", iters, False, ""


def _outcome(status: str, failed_check: bool, iters: int) -> str:
    """One solver's result for a fallback's cause, e.g. ``'solved' in 12 iterations, failed the check``."""
    return f"{status!r} in {iters} iterations" + (", failed the constraint check" if failed_check else "")


def _cause(tried: list[str], deadline: bool, iters: int, status: str) -> str:
    """Why a step has no solution: the deadline, infeasibility, or what the solvers gave."""
    if deadline:
        head = f"deadline reached after {iters} iterations"
    elif "infeasible" in status:
        head = "the QP is infeasible"
    else:
        head = "no solution passed the constraint check"
    return f"{head} ({'; '.join(tried)})"


class MPCPlanner:
    """Prediction-aware MPC for the ADS following a merging HDV (docs/planning.md, "The MPC").

    The QP is built once in ``__init__``; every :meth:`plan` only updates ``q``, ``l``, ``u``,
    warm-starts and solves. The driving state (the same decision logic as the rule planner)
    changes only these vectors:

    | state | headway-row upper bound | references | a / jerk lower |
    |---|---|---|---|
    | CRUISE | BIG | speed → v_C (first order) | comfort |
    | AIA | BIG before the predicted merge, then ŝ_HDV − L − D_s0 − margin | follow the HDV | comfort |
    | FOLLOW | ŝ_HDV − L − D_s0 − margin | follow the predicted HDV | comfort |
    | RTA | as FOLLOW | as FOLLOW | maximum braking |

    Outside RTA a plan that needs more than ``escalate_slack_m`` of headway slack at comfort braking
    (or whose solve fails) is solved again with the maximum-braking bounds.

    "Follow" references: ``v_ref = v̂_HDV`` and ``s + τ v = ŝ_HDV − L − D_f0`` (with τ = γ this is
    the gap D_f of eq. 16). The headway row ``s + ∂ v − ε ≤ ŝ_HDV − L − D_s0`` is the gap D_S of
    eq. 15, soft through ε ≥ 0. Without a prediction the HDV is extrapolated at constant speed.

    **Scenes** (:mod:`mpcmerge.planning.scene`). The state is the scene's (the most severe over
    leaders and mergers); every leader or merger whose own state is not CRUISE bounds the headway
    row, each from its own entry step (all steps for a leader, from the predicted merge for a
    merger in AIA) with its own length and margin, and the row's bound at step k is the lowest
    of theirs. The references follow, at each step, the vehicle with the lowest target position.
    Only ``q, l, u`` change: the QP and its factorisation are the same for any number of
    vehicles. With a follower close behind (:attr:`MPCConfig.rear_guard`), maximum braking is
    used only when braking at the comfort limits would run into a vehicle ahead.

    Every step returns a finite command within the actuator limits: if the solve fails (no
    solution — solved, solved-inaccurate, or an iterate at the iteration budget — passes the
    planner's own constraint check, even after one refinement), the command is the
    maximum-braking fallback, ``a = max(−a_d, a_0 − j_emergency·dt)`` (0 at standstill), with
    ``status = FALLBACK`` and the cause in ``fallback_cause``; one :class:`SolverFallbackWarning`
    is issued per planner and episode.

    **Inputs** (:func:`~mpcmerge.planning.scene.check_observation` and
    :func:`~mpcmerge.planning.scene.predictions_by_id`, the same for the rule planner and the
    contingency MPC). A forecast of a vehicle that is not perceived, without a step, stale (its
    first time before the observation's) or misaligned (its first time more than
    :data:`~mpcmerge.planning.scene.FORECAST_MAX_LEAD_S` after it), a non-finite value anywhere, a
    negative length, an absurd lateral offset, a negative ego speed or a speed beyond
    :data:`~mpcmerge.planning.base.MAX_SPEED_MPS` raise :class:`~mpcmerge.exceptions.ConfigError`
    naming the field. A forecast shorter than the horizon is extended at constant speed
    (:func:`~mpcmerge.planning.scene.future_on`). An ego acceleration ``a_0`` outside the actuator
    limits ``[−a_d, a_max]`` is **clamped** into them, not refused: in a closed loop (SUMO, a real
    vehicle) a measured acceleration exceeds the limits briefly, and a step that raised would leave
    the vehicle without a command. The step plans from the nearest limit: the command lies in
    ``[−a_d, a_max]`` and, relative to the (clamped) ``a_0``, within one interval of the jerk
    limits, ``a_0 − j_emergency·dt ≤ a ≤ a_0 + j_max·dt`` to the tolerance of the planner's own
    solution check (:func:`constraints_hold`; below 0.1 m/s² on the command, at most 0.02 seen in
    ``benchmarks/fuzz_planner.py``), except at standstill (a negative command becomes 0) and for
    the previous-plan fallback (it continues the last plan);
    ``PlanResult.ego_accel_clamped`` marks the step, one
    :class:`~mpcmerge.planning.base.ClampedInputWarning` is issued per planner. An acceleration
    beyond :data:`~mpcmerge.planning.base.MAX_ACCEL_MPS2` is refused.
    """

    name = "mpc"

    def __init__(self, config: MPCConfig | None = None, *, clock: Clock | None = None) -> None:
        self.config = cfg = config or MPCConfig()
        self.clock, self._wall = _clock(clock)
        """The deadline's clock (``clock=``; default the wall clock, :data:`DEFAULT_CLOCK`). Inject
        one to test the deadline machinery without depending on the machine's speed or load."""
        self._clock_arg = clock
        self.layout = QPLayout(n_steps=cfg.horizon_steps, with_ttc_row=cfg.ttc_row)
        self.a_d, self.b_d = jerk_integrator(cfg.dt_s)
        self.P, self.A = build_matrices(
            self.layout,
            self.a_d,
            self.b_d,
            cfg.weights,
            ds_coef_s=cfg.strategy.ds_coef_s,
            ttc_time_s=cfg.ttc_time_s,
        )
        self._k = np.arange(1, cfg.horizon_steps + 1)
        self._t_rel = self._k * cfg.dt_s
        self._solver: Any = None
        self._qp: OSQPProblem | None = None
        self._bounded: PIQPProblem | None = None
        self._solver_used = ""
        # the bound rows (state, jerk, slack, headway) a shifted previous plan must keep
        self._a_bounds = self.A[self.layout.rows_state.start :].tocsr()
        # after a solved step: its solution, origin and time (the previous-plan fallback)
        self._last_plan: tuple[np.ndarray, float, float] | None = None
        if cfg.backend == "osqp":
            self._setup_solvers()
        else:
            import qpsolvers
            import scipy.sparse as sp

            # qpsolvers takes the full symmetric P and inequality rows; both are fixed, so convert once
            self._p_full = (self.P + self.P.T - sp.diags(self.P.diagonal())).tocsc()
            self._a_csr = self.A.tocsr()
            if cfg.backend not in qpsolvers.available_solvers:
                raise ConfigError(
                    f"MPCConfig.backend={cfg.backend!r} is not an installed qpsolvers solver; "
                    f"available: {sorted(qpsolvers.available_solvers)} or 'osqp'"
                )
        self._state: DrivingState | None = None
        self._vehicle_states: dict[int, DrivingState] = {}
        self._warned = False
        self._clamp_warned = False
        self.n_fallbacks = 0
        """Fallback steps since the planner was made or :meth:`reset`."""
        self._data_s = 0.0  # the last qp_data build's time [s] (DATA_MARGIN)
        # after a step, the step's OSQP solution, origin and time (x, y, origin, time)
        self._last_step: tuple[np.ndarray, np.ndarray, float, float] | None = None
        self._solved_since_setup = False  # whether reset() must set the solvers up anew

    def _setup_solvers(self) -> None:
        """Set OSQP (and the bounded solver) up on the constant matrices: a new planner's solvers."""
        cfg = self.config
        n = self.layout
        lower = np.full(n.n_con, -BIG)
        upper = np.full(n.n_con, BIG)
        lower[n.rows_init] = upper[n.rows_init] = 0.0
        lower[n.rows_dyn] = upper[n.rows_dyn] = 0.0
        self._qp = OSQPProblem(self.P, self.A, cfg, lower, upper, clock=self._clock_arg)
        self._solver = self._qp.solver
        if cfg.bounded_solver == "piqp":
            self._bounded = PIQPProblem(
                self.P,
                self.A,
                self.layout,
                eps=cfg.bounded_eps,
                max_iter=cfg.bounded_max_iter,
                clock=None if self._wall else self.clock,
            )
        self._solved_since_setup = False

    # -- data of one step ------------------------------------------------------------------------
    def reset(self) -> None:
        """Start a new episode: from here the planner behaves exactly as a new one.

        The driving states and their hysteresis, the previous plan, the fallback counter and the
        warnings issued are forgotten; if the planner has solved since it was set up, its solvers
        are set up anew (OSQP keeps its iterate, its step size rho and its adaptive-rho history
        across solves, PIQP its iteration-time estimate: a planner that kept them planned the
        same episode differently the second time, by 1e-14 at first, which a closed loop
        amplifies). The matrices are not rebuilt.
        """
        self._state = None
        self._last_step = None
        self._last_plan = None
        self._vehicle_states = {}
        self._warned = False
        self._clamp_warned = False
        self.n_fallbacks = 0
        self._data_s = 0.0
        if self._qp is not None and self._solved_since_setup:
            self._setup_solvers()

    def qp_data(
        self,
        obs: Observation,
        prediction: Predictions,
        *,
        emergency: bool = False,
        previous: Mapping[int, DrivingState] | None = None,
    ) -> QPData:
        """The vectors ``q, l, u`` of the QP for this observation (pure: no solver involved).

        ``prediction`` is a mapping vehicle id → forecast, one forecast (for ``obs.others[0]``) or
        ``None`` (:func:`~mpcmerge.planning.scene.predictions_by_id`). The scene's decision
        (:func:`~mpcmerge.planning.scene.assess_scene`) sets the data; see the class notes.

        ``emergency`` gives the acceleration and jerk lower bounds of maximum braking whatever the
        state (RTA has them anyway); :meth:`plan` uses it to escalate a comfort-limited plan.
        ``previous``: each vehicle's state at the last step (AIA's hysteresis; default the
        planner's own, a contingency branch passes its own). The observation is checked as in
        :meth:`plan` (:func:`~mpcmerge.planning.scene.check_observation`: an ego acceleration
        outside the actuator limits is clamped into them).

        Raises
        ------
        ConfigError
            On a bad forecast (an unknown vehicle id, a stale, misaligned or empty forecast), a
            speed out of range (the class notes, "Inputs"), or if the data would have a lower bound
            above an upper bound (a bug guard: OSQP would silently keep its old bounds).
        """
        t_start = self.clock()
        cfg = self.config
        p = cfg.strategy
        lay = self.layout
        obs, _ = check_observation(obs, p)
        scene = assess_scene(
            obs,
            predictions_by_id(obs, prediction),
            p,
            self._vehicle_states if previous is None else previous,
            yield_gap_m=cfg.yield_gap_m,
            go_first=cfg.go_first,
            conflict_probability=cfg.conflict_probability,
        )
        sit = scene.situation
        t_k = obs.t_s + self._t_rel
        ego = obs.ego
        # positions are relative to the ADS's current station: the QP's numbers stay small
        origin = ego.s_m
        active_vehicles = scene.active  # leaders and mergers whose own state is not CRUISE
        # each one's predicted rear (relative), speed, margin and the steps its bound holds
        rears, speeds, margins, actives, room = [], [], [], [], []
        standstill = p.d_s0_m + cfg.headway_buffer_m
        for sv in active_vehicles:
            s_hat, v_hat, margin = self._future(sv, t_k)
            half = 0.5 * (sv.vehicle.length_m + obs.ego_length_m)
            rears.append(s_hat - half - origin)
            speeds.append(v_hat)
            if sv.situation.state is DrivingState.AIA:
                actives.append(t_k >= sv.situation.t_merge_s - 1e-9)
                # room for a slow merger (yield_gap_m), on the headway row only
                room.append(np.maximum(cfg.yield_gap_m - standstill - p.ds_coef_s * v_hat, 0.0))
            else:
                actives.append(np.ones_like(t_k, bool))
                room.append(np.zeros_like(t_k))
            margins.append(margin)
        # references: follow the vehicle whose target position is the lowest at each step (the
        # one that binds), never beyond cruising's; cruise when no vehicle calls for more than cruising
        v_cruise = cruise_speed_mps(obs, p)
        if active_vehicles:
            if len(rears) == 1:  # the arithmetic of the one-vehicle planner, exactly
                y_ref = rears[0] - p.d_f0_m
                v_ref = np.clip(speeds[0], 0.0, p.v_max_mps)
            else:
                targets = np.stack(rears) - p.d_f0_m  # (n_vehicles, N)
                binding = np.argmin(targets, axis=0)
                cols = np.arange(lay.n_steps)
                y_ref = targets[binding, cols]
                v_ref = np.clip(np.stack(speeds)[binding, cols], 0.0, p.v_max_mps)
            if cfg.keep_to_cruise:
                # following never means speeding beyond the cruise speed: no reference beyond cruising's
                y_c, v_c = self._cruise_references(ego.v_mps, v_cruise)
                y_ref = np.minimum(y_ref, y_c)
                v_ref = np.minimum(v_ref, v_c)
        else:
            y_ref, v_ref = self._cruise_references(ego.v_mps, v_cruise)
        q = cost_vector(lay, cfg.weights, v_ref, y_ref)
        lower = np.full(lay.n_con, -BIG)
        upper = np.full(lay.n_con, BIG)
        x0 = np.array([0.0, ego.v_mps, ego.a_mps2])
        lower[lay.rows_init] = upper[lay.rows_init] = x0
        lower[lay.rows_dyn] = upper[lay.rows_dyn] = 0.0
        st = lay.rows_state.start
        j_hi = p.jerk_max_mps3
        # the same guard as for a below, for v >= 0: braking hard at low speed cannot stop within
        # the jerk limit exactly at v = 0, so the speeds the jerk limit cannot avoid are allowed
        v_floor = self._min_speed_path(ego.v_mps, ego.a_mps2, j_hi)
        lower[st + 1 : st + 3 * lay.n_steps : 3] = np.minimum(0.0, v_floor - 1e-3)
        upper[st + 1 : st + 3 * lay.n_steps : 3] = p.v_max_mps
        lower[lay.rows_eps] = 0.0
        forced = emergency
        need = p.a_d_mps2  # the deceleration RTA and an escalation allow
        brake_limit = p.a_d_mps2  # the most the step may brake (its maximum braking)
        as_needed = cfg.braking == "as_needed"
        term = 0.0 if as_needed else p.ds_coef_s  # the ∂ v term a safe plan must keep
        rear_limited = False
        headway_room = None
        if active_vehicles:
            # the headway row's bound at step k: the lowest over the vehicles active at k (its
            # left-hand side s_k + ∂ v_k − ε_k is the same for all, so the minimum is exact);
            # with several vehicles the same arithmetic on (vehicles, N) arrays
            one = len(rears) == 1
            rear_a = rears[0] if one else np.stack(rears)
            margin_a = margins[0] if one else np.stack(margins)
            active_a = actives[0] if one else np.stack(actives)
            room_a = room[0] if one else np.stack(room)
            bound = np.where(active_a, rear_a - standstill - room_a - margin_a, BIG)
            active = active_a if one else active_a.any(axis=0)
            upper[lay.rows_headway] = bound if one else bound.min(axis=0)
            # a vehicle not in the lane yet (AIA) is a forecast: braking as needed brakes for it
            # up to a_advance, for one in the lane up to a_d (StrategyParams.a_advance_mps2)
            # (in_lane_rows: the rows a safe plan must keep; the forecasts' rows beyond a_advance
            # are soft by design: their slack is no "no safe plan")
            in_lane_rows = upper[lay.rows_headway]
            if as_needed and np.isfinite(cfg.escalate_slack_m):
                ahead = np.array([sv.situation.state is DrivingState.AIA for sv in active_vehicles])
                paths: dict[tuple[float, float], np.ndarray] = {}  # the two groups share their levels
                a_adv = p.a_advance_limit_mps2
                bounds, on = np.atleast_2d(bound), np.atleast_2d(active_a)  # (vehicles, N)
                need_lane = need_ahead = 0.0
                in_lane_rows = np.full(lay.n_steps, BIG)
                if (~ahead).any():
                    in_lane_rows = bounds[~ahead].min(axis=0)
                    need_lane = self._needed_braking(
                        ego.v_mps,
                        ego.a_mps2,
                        in_lane_rows,
                        on[~ahead].any(axis=0),
                        j_hi,
                        p.a_d_mps2,
                        standstill,
                        paths,
                    )
                if ahead.any():
                    need_ahead = self._needed_braking(
                        ego.v_mps,
                        ego.a_mps2,
                        bounds[ahead].min(axis=0),
                        on[ahead].any(axis=0),
                        j_hi,
                        a_adv,
                        standstill,
                        paths,
                    )
                brake_limit = p.a_d_mps2 if need_lane > a_adv else a_adv
                need = brake_limit if forced else max(need_lane, need_ahead)
            if np.any(room_a > 0):
                headway_room = room_a if one else room_a[bound.argmin(axis=0), np.arange(lay.n_steps)]
                headway_room = np.where(active, headway_room, 0.0)
            if lay.with_ttc_row:
                speed_a = speeds[0] if one else np.stack(speeds)
                ttc_bound = np.where(active_a, rear_a + cfg.ttc_time_s * speed_a - margin_a, BIG)
                upper[lay.rows_ttc] = ttc_bound if one else ttc_bound.min(axis=0)
            # braking harder than comfort only as far as needed: the least deceleration whose
            # braking path keeps the ADS behind every bound of the headway row without its ∂ v
            # term (the standstill distance behind the forecast); inside D_S but clear of that,
            # comfort braking and the soft row's slack
            # (MPCConfig.braking "maximum": the maximum-braking bounds as soon as comfort braking
            # cannot keep the whole row, ∂ v included)
            comfort_path = None
            if not emergency and np.isfinite(cfg.escalate_slack_m) and as_needed:
                emergency = need > p.a_comfort_mps2 and sit.state is not DrivingState.RTA
            elif not emergency and sit.state is not DrivingState.RTA and np.isfinite(cfg.escalate_slack_m):
                comfort_path = self._braking_path(
                    ego.v_mps, ego.a_mps2, -p.a_comfort_mps2, -p.jerk_max_mps3, j_hi
                )
                s_c, v_c = comfort_path
                excess = s_c + p.ds_coef_s * v_c - upper[lay.rows_headway]
                emergency = bool(np.any(active & (excess > cfg.escalate_slack_m)))
            # a follower close behind: no maximum braking unless braking at comfort limits would
            # run into a vehicle ahead (the headway row stays, soft: the plan may enter D_S)
            if (
                not forced
                and cfg.rear_guard
                and (sit.state is DrivingState.RTA or emergency)
                and self._follower_close(scene)
            ):
                if comfort_path is None:
                    comfort_path = self._braking_path(
                        ego.v_mps, ego.a_mps2, -p.a_comfort_mps2, -p.jerk_max_mps3, j_hi
                    )
                contact = np.where(active_a, rear_a - margin_a, BIG)
                if not one:
                    contact = contact.min(axis=0)
                if np.all(comfort_path[0] <= contact - cfg.headway_buffer_m):
                    rear_limited, emergency = True, False
        rta = (sit.state is DrivingState.RTA and not rear_limited) or emergency
        a_lo = -(brake_limit if forced else need if rta else p.a_comfort_mps2)
        j_lo = -(p.jerk_emergency_mps3 if rta else p.jerk_max_mps3)
        # reachability guard: bounds the jerk limits cannot reach from a_0 in k steps are relaxed
        lower[st + 2 : st + 3 * lay.n_steps : 3] = np.minimum(a_lo, ego.a_mps2 + j_hi * self._t_rel - 1e-3)
        upper[st + 2 : st + 3 * lay.n_steps : 3] = np.maximum(
            p.a_max_mps2, ego.a_mps2 + j_lo * self._t_rel + 1e-3
        )
        lower[lay.rows_jerk] = j_lo
        upper[lay.rows_jerk] = j_hi
        # the same guard for v <= v_max: from a high speed and a positive acceleration the jerk
        # limit cannot avoid a little more speed
        upper[st + 1 : st + 3 * lay.n_steps : 3] = np.maximum(
            p.v_max_mps, self._max_speed_path(ego.v_mps, ego.a_mps2, j_lo) + 1e-3
        )
        braking_path = None
        no_safe_plan = False
        if active_vehicles:
            braking_path = self._braking_path(ego.v_mps, ego.a_mps2, a_lo, j_lo, j_hi)
            excess = braking_path[0] + term * braking_path[1] - in_lane_rows
            no_safe_plan = bool(np.any(active & (excess > cfg.escalate_slack_m)))
        braking_accel = self._first_braking_accel(ego.a_mps2, a_lo, j_lo, j_hi)
        bad = lower > upper
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ConfigError(f"QP data: row {i} has lower bound {lower[i]} > upper bound {upper[i]}")
        self._data_s = self.clock() - t_start  # what an escalation's build will take
        return QPData(
            q=q,
            lower=lower,
            upper=upper,
            situation=sit,
            origin_s_m=origin,
            emergency_braking=rta and sit.state is not DrivingState.RTA,
            max_braking=rta,
            rear_limited=rear_limited,
            scene=scene,
            headway_room_m=headway_room,
            y_ref=y_ref,
            v_ref=v_ref,
            braking_path=braking_path,
            brake_limit_mps2=brake_limit,
            braking_accel_mps2=braking_accel,
            no_safe_plan=no_safe_plan,
        )

    def _cruise_references(self, v0_mps: float, v_cruise: float) -> tuple[np.ndarray, np.ndarray]:
        """CRUISE's references ``(y_ref, v_ref)``: from ``v0_mps`` to ``v_cruise``, first order."""
        cfg = self.config
        tc = cfg.cruise_time_constant_s
        decay = np.exp(-self._t_rel / tc)
        v_ref = v_cruise + (v0_mps - v_cruise) * decay
        s_ref = v_cruise * self._t_rel + (v0_mps - v_cruise) * tc * (1 - decay)
        return s_ref + cfg.weights.tau_s * v_ref, v_ref

    def _future(self, sv: SceneVehicle, t_k: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """A vehicle's predicted station, speed and station margin on the QP's steps.

        Its forecast (extended past its end by :func:`~mpcmerge.planning.scene.future_on`), or
        constant speed from its current state with zero margin.
        """
        pred = sv.prediction
        state = sv.vehicle.state
        if pred is not None:
            s_hat, v_hat, margin = future_on(pred, t_k)
            if not self.config.use_margins:
                margin = 0.0 * t_k
        else:
            s_hat = state.s_m + state.v_mps * self._t_rel
            v_hat, margin = np.full_like(t_k, state.v_mps), np.zeros_like(t_k)
        if state.a_mps2 < 0.0 and sv.role is Role.LEADER and self.config.braking_leaders:
            # braking at its current rate until it stops (MPCConfig.braking_leaders)
            a, v0, t = state.a_mps2, max(state.v_mps, 0.0), self._t_rel
            t_b = np.minimum(t, v0 / -a)
            s_b = state.s_m + v0 * t_b + 0.5 * a * t_b**2
            nearer = s_b < s_hat
            s_hat = np.where(nearer, s_b, s_hat)
            v_hat = np.where(nearer, v0 + a * t_b, v_hat)
        if self.config.monotone_margins and np.any(margin > 0.0):
            # the lower bound never behind where the vehicle is, or was bound to be (it does not reverse)
            lower = np.maximum.accumulate(np.maximum(s_hat - margin, state.s_m))
            margin = np.maximum(s_hat - lower, 0.0)
        return s_hat, v_hat, margin

    def _follower_close(self, scene: Scene) -> bool:
        """Whether the scene's follower is close.

        Close: its TTC to the ADS below ``rear_ttc_s``, or its gap below its own safety distance
        D_S (eq. 15 at its speed).
        """
        f = scene.follower
        if f is None:
            return False
        return scene.rear_ttc_s < self.config.rear_ttc_s or scene.rear_gap_m < self.config.strategy.d_s(
            f.state.v_mps
        )

    def _braking_path(
        self, v0: float, a0: float, a_lo: float, j_lo: float, j_hi: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Stations and speeds on steps 1..N when braking as hard as ``a_lo``, ``j_lo`` allow.

        The acceleration falls from ``a0`` at ``j_lo`` to ``a_lo`` (or, from below ``a_lo``, rises at
        ``j_hi`` to it: the reachability guard), the speed stops at 0; positions by the trapezoid
        rule on the horizon's steps (relative to now).
        """
        return jerk_limited_path(self._t_rel, v0, a0, a_lo, j_lo, j_hi)

    def _needed_braking(
        self,
        v0: float,
        a0: float,
        bound: np.ndarray,
        active: np.ndarray,
        j_hi: float,
        limit: float,
        standstill_m: float,
        paths: dict[tuple[float, float], np.ndarray] | None = None,
    ) -> float:
        """The least deceleration whose braking path keeps ``s_k ≤ bound_k`` (:attr:`MPCConfig.braking`).

        The levels run from the comfort limit to ``limit`` (``a_d`` for a vehicle in the lane,
        :attr:`~mpcmerge.planning.params.StrategyParams.a_advance_mps2` for one that is not) in
        steps of 0.5 m/s². ``bound`` is the headway row's bound (the forecast rear less the
        standstill distance and margins), checked at the ``active`` steps within
        :attr:`MPCConfig.escalate_slack_m`. The comfort level brakes at the comfort jerk, the
        others at the emergency jerk (the QP's own jerk-limited model, :meth:`_braking_path`).
        At a step that even braking at ``limit`` cannot keep, a level need only keep as far back
        as ``limit`` does there (within the slack) and short of contact (``bound`` plus
        ``standstill_m``). ``limit`` when none keeps it. ``paths``: the step's braking stations by
        (level, jerk) already computed, filled in (the groups of :meth:`qp_data` share them).
        """
        p = self.config.strategy
        slack = self.config.escalate_slack_m
        paths = {} if paths is None else paths

        def path(level: float, jerk: float) -> np.ndarray:
            if (level, jerk) not in paths:
                paths[level, jerk] = self._braking_path(v0, a0, -level, -jerk, j_hi)[0]
            return paths[level, jerk]

        levels = np.unique(np.clip(np.arange(p.a_comfort_mps2, limit + 1e-9, 0.5), 0.0, limit))
        # a step that braking at the limit cannot keep either asks only for what the limit keeps
        # there, short of contact (the bound plus the standstill distance): braking harder does
        # not help where a vehicle that came in too close pulls away
        s_lim = path(float(levels[-1]), p.jerk_emergency_mps3)
        kept = s_lim - bound <= slack
        allowed = np.where(kept, bound + slack, np.minimum(s_lim + slack, bound + standstill_m))
        for i, level in enumerate(levels):
            jerk = p.jerk_max_mps3 if i == 0 else p.jerk_emergency_mps3
            if not np.any(active & (path(float(level), jerk) > allowed)):
                return float(level)
        return float(limit)

    def _min_speed_path(self, v0: float, a0: float, j_hi: float) -> np.ndarray:
        """Lowest speeds reachable on steps 1..N when the acceleration rises at ``j_hi`` until 0."""
        t = self._t_rel
        if a0 >= 0.0:
            return np.full_like(t, v0)
        t_zero = -a0 / j_hi
        rising = v0 + a0 * t + 0.5 * j_hi * t**2
        v_at_zero = v0 + a0 * t_zero + 0.5 * j_hi * t_zero**2
        return np.where(t < t_zero, rising, v_at_zero)

    def _max_speed_path(self, v0: float, a0: float, j_lo: float) -> np.ndarray:
        """Highest speeds the jerk limit ``j_lo`` (< 0) forces on steps 1..N from ``a0 > 0``."""
        t = self._t_rel
        if a0 <= 0.0:
            return np.full_like(t, v0)
        t_zero = a0 / -j_lo
        falling = v0 + a0 * t + 0.5 * j_lo * t**2
        v_at_zero = v0 + a0 * t_zero + 0.5 * j_lo * t_zero**2
        return np.where(t < t_zero, falling, v_at_zero)

    # -- solving ---------------------------------------------------------------------------------
    def _fallback_accel(self, obs: Observation, limit: float | None = None) -> float:
        """One step of braking towards ``-limit`` (default ``a_d``) at the emergency jerk.

        From an acceleration already below ``-limit`` it rises at the jerk limit, no faster.
        """
        p = self.config.strategy
        if obs.ego.v_mps <= 0.0:
            return 0.0
        limit = p.a_d_mps2 if limit is None else limit
        a0, dt = obs.ego.a_mps2, self.config.dt_s
        lo = -limit if a0 >= -limit else min(-limit, a0 + p.jerk_max_mps3 * dt)
        return float(max(lo, a0 - p.jerk_emergency_mps3 * dt))

    def _solve(self, data: QPData) -> tuple[np.ndarray | None, str, int]:
        cfg = self.config
        if self._qp is not None:
            return self._qp.solve(data.q, data.lower, data.upper)
        import qpsolvers
        import scipy.sparse as sp

        # qpsolvers: min ½ zᵀPz + qᵀz, G z ≤ h, A z = b; P must be the full symmetric matrix
        p_full, a_csr = self._p_full, self._a_csr
        eq = data.lower == data.upper
        ineq = ~eq

        g_mat = sp.vstack([a_csr[ineq], -a_csr[ineq]]).tocsc()
        h_vec = np.concatenate([data.upper[ineq], -data.lower[ineq]])
        keep = np.isfinite(h_vec) & (np.abs(h_vec) < BIG * 0.999)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # qpsolvers warns on infeasibility; we return None
            z = qpsolvers.solve_qp(
                p_full,
                data.q,
                g_mat[keep],
                h_vec[keep],
                a_csr[eq].tocsc(),
                data.upper[eq],
                solver=cfg.backend,
            )
        if z is None:
            return None, "failed", 0
        return np.asarray(z), "solved", 0

    def _solve_checked(
        self, data: QPData, until: float | None = None, cold: bool = False
    ) -> tuple[np.ndarray | None, str, int, bool]:
        """Solve, check the solution, refine once if OSQP's answer fails the check.

        ``until``: the :attr:`clock` time by which the solve must end (``None``: no deadline).
        OSQP gets :attr:`MPCConfig.osqp_share` of the time left; if its answer fails the check (or
        at once, for a ``cold`` step) the bounded solver solves the QP and its solution becomes
        OSQP's warm start. ``self._solver_used`` names the solver whose solution passed.
        """
        if self._qp is None:  # qpsolvers, solved anew (comparisons)
            z, status, iters = self._solve(data)
            feasible = z is not None and self._feasible(z, data)
            self._solver_used = self.config.backend if feasible else ""
            return z, status, iters, feasible
        share = self.config.osqp_share if self._bounded is not None else 1.0
        self._solved_since_setup = True
        z, status, iters, feasible, self._solver_used = solve_in_time(
            self._qp, self._bounded, data.q, data.lower, data.upper, until=until, cold=cold, share=share
        )
        return z, status, iters, feasible

    @property
    def _last_xy(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The last usable OSQP solution ``(x, y)`` (``None`` after a failed solve, or without OSQP)."""
        return self._qp.last_xy if self._qp is not None else None

    def _shift_iterate(self, obs: Observation) -> bool:
        """Warm-start from the last step's solution moved forward by the elapsed steps.

        See :attr:`MPCConfig.shift_warm_start`. Whether it did.
        """
        last = self._last_step
        if last is None or self._solver is None:
            return False
        x, y, origin, t_prev = last
        shifted = shift_solution(x, y, self.layout, obs.t_s - t_prev, self.config.dt_s, obs.ego.s_m - origin)
        if shifted is not None:
            self._solver.warm_start(x=shifted[0], y=shifted[1])
            return True
        return False

    def _feasible(self, z: np.ndarray, data: QPData) -> bool:
        """The planner's own check: finite, and the constraints hold to a loose tolerance."""
        return constraints_hold(self.A, z, data.lower, data.upper, self.config.eps_rel)

    def _previous_plan(self, obs: Observation, data: QPData) -> np.ndarray | None:
        """The last solved plan moved forward to now, if it still keeps this step's bounds.

        Its states, jerks and slacks shifted by the elapsed steps (:func:`shift_solution`), the
        slacks set to zero: it must keep the state, jerk and headway rows of ``data`` without any
        (the initial-state and dynamics rows are not checked: the ADS is not exactly where the
        plan put it). ``None`` when there is none or it does not.
        """
        last = self._last_plan
        if last is None:
            return None
        x, origin, t_prev = last
        lay = self.layout
        shifted = shift_solution(
            x, np.zeros(lay.n_con), lay, obs.t_s - t_prev, self.config.dt_s, obs.ego.s_m - origin
        )
        if shifted is None:
            return None
        z = shifted[0]
        z[lay.slacks] = 0.0
        rows = slice(lay.rows_state.start, lay.n_con)
        if not constraints_hold(self._a_bounds, z, data.lower[rows], data.upper[rows], self.config.eps_rel):
            return None
        return z

    def _braking_fallback(self, obs: Observation, data: QPData) -> tuple[float, np.ndarray, np.ndarray, str]:
        """Braking at the comfort limits if that keeps the headway row, else at the maximum.

        (command, planned stations, planned speeds, :attr:`PlanResult.fallback`).
        """
        p = self.config.strategy
        lay = self.layout
        ego = obs.ego
        s_c, v_c = self._braking_path(
            ego.v_mps, ego.a_mps2, -p.a_comfort_mps2, -p.jerk_max_mps3, p.jerk_max_mps3
        )
        excess = s_c + p.ds_coef_s * v_c - data.upper[lay.rows_headway]
        if np.all(excess <= 0.0):
            a = self._first_braking_accel(ego.a_mps2, -p.a_comfort_mps2, -p.jerk_max_mps3, p.jerk_max_mps3)
            return a, s_c + data.origin_s_m, v_c, "comfort braking"
        limit = min(p.a_d_mps2, data.brake_limit_mps2)
        s_m, v_m = self._braking_path(ego.v_mps, ego.a_mps2, -limit, -p.jerk_emergency_mps3, p.jerk_max_mps3)
        return self._fallback_accel(obs, limit), s_m + data.origin_s_m, v_m, "maximum braking"

    def _first_braking_accel(self, a0: float, a_lo: float, j_lo: float, j_hi: float) -> float:
        """The acceleration after one step of :meth:`_braking_path`."""
        dt = self.config.dt_s
        return float(max(min(a_lo, a0 + j_hi * dt), a0 + j_lo * dt))

    def plan(self, observation: Observation, prediction: Predictions) -> PlanResult:
        """Plan one step: update the QP data, warm-start, solve, check, command ``a_1``.

        ``prediction``: a mapping vehicle id → forecast, one forecast (for
        ``observation.others[0]``) or ``None`` (every vehicle at constant speed).

        Raises
        ------
        ConfigError
            On a bad forecast or observation (the class notes, "Inputs"; see :meth:`qp_data`); a
            failed solve is never raised (fallback).
        """
        t0 = self.clock()
        observation, clamped = self._checked(observation)
        result = self._plan_with(observation, prediction, self.qp_data(observation, prediction), t0)
        return replace(result, ego_accel_clamped=True) if clamped else result

    def _checked(self, observation: Observation) -> tuple[Observation, bool]:
        """:func:`~mpcmerge.planning.scene.check_observation` with this planner's limits; warns once."""
        obs, clamped, self._clamp_warned = checked_once(
            observation, self.config.strategy, type(self).__name__, self._clamp_warned, stacklevel=4
        )
        return obs, clamped

    def _plan_with(
        self,
        observation: Observation,
        prediction: Predictions,
        data: QPData,
        t0: float,
        hard: QPData | None = None,
    ) -> PlanResult:
        """:meth:`plan` from the step's data (``t0``: when the step began, for ``step_time_s``).

        ``hard``: the step's maximum-braking data if already built (the contingency MPC's
        escalation); otherwise an escalation builds it, if the time left holds the build
        (:data:`DATA_MARGIN`).
        """
        cfg = self.config
        until = (
            None
            if cfg.deadline_ms is None or not cfg.clocked
            else t0 + cfg.deadline_ms * 1e-3 * (1.0 - DEADLINE_RESERVE)
        )
        if data.no_safe_plan and cfg.emergency_shortcut:
            return self._emergency(observation, data, t0)
        t_solve = self.clock()
        warm = cfg.shift_warm_start and cfg.warm_start and self._shift_iterate(observation)
        cold = cfg.warm_start and not warm and (cfg.shift_warm_start or self._last_step is None)
        cold = cold or data.no_safe_plan  # recognised before solving: the bounded solver at once
        z, status, iters, feasible = self._solve_checked(data, until, cold)
        cause = "" if feasible else self._cause(status, z)
        solver = self._solver_used
        solve_s = self.clock() - t_solve
        escalated = data.emergency_braking
        lay = self.layout
        # the plan keeps too little of the row (MPCConfig.braking): as needed, its slack exceeds
        # the row's ∂ v term (it comes within the standstill distance); maximum, any slack
        term = cfg.strategy.ds_coef_s if cfg.braking == "as_needed" else 0.0
        needs_slack = (
            not feasible
            or z is None
            or bool(np.any(z[lay.slacks] - term * z[lay.v(self._k)] > cfg.escalate_slack_m))
        )
        if (
            not data.max_braking
            and np.isfinite(cfg.escalate_slack_m)
            and (not feasible or z is None or (needs_slack and not data.rear_limited))
        ):
            # the same decision (qp_data reads the previous states, not this step's), harder
            # braking; a plan kept at comfort for a close follower is expected to use slack
            if hard is None and self._time_for_builds(until):
                hard = self.qp_data(observation, prediction, emergency=True)
            if hard is not None and hard.no_safe_plan and cfg.emergency_shortcut:
                return self._emergency(observation, hard, t0)
            if hard is not None and (until is None or self.clock() < until):
                t_hard = self.clock()
                z2, status2, more, feasible2 = self._solve_checked(
                    hard, until, (cold and not feasible) or hard.no_safe_plan
                )
                solve_s += self.clock() - t_hard
                iters += more
                if feasible2:
                    data, z, status, feasible, escalated = hard, z2, status2, True, True
                    solver = self._solver_used
                elif not feasible:
                    cause = f"{self._cause(status2, z2)}; at maximum braking too"
            elif not feasible and not cause.startswith("deadline"):
                cause = f"deadline reached before the maximum-braking re-solve (first solve: {cause})"
        if feasible and self._last_xy is not None:
            self._last_step = (*self._last_xy, data.origin_s_m, observation.t_s)
        else:
            self._last_step = None
        fallback = None
        if feasible:
            assert z is not None
            self._last_plan = (z.copy(), data.origin_s_m, observation.t_s)
        else:
            previous = self._previous_plan(observation, data)
            if previous is not None:
                fallback = (
                    float(previous[lay.a(1)]),
                    previous[lay.s(self._k)] + observation.ego.s_m,
                    previous[lay.v(self._k)],
                    "previous plan",
                )
            else:
                fallback = self._braking_fallback(observation, data)
            self._last_plan = None
        return self._finish(
            observation,
            data,
            z,
            status,
            feasible,
            escalated,
            solve_s,
            iters,
            t0,
            fallback=fallback,
            solver=solver,
            cause=cause,
        )

    def _cause(self, status: str, z: np.ndarray | None) -> str:
        """Why the last solve gave no solution that passed the check (:attr:`PlanResult.fallback_cause`)."""
        if self._qp is not None:
            return self._qp.cause
        if z is None:
            return f"{self.config.backend} status {status!r}"
        return f"{self.config.backend} {status!r}, failed the constraint check"

    def _time_for_builds(self, until: float | None, n: int = 1) -> bool:
        """Whether the time left before ``until`` holds ``n`` more data builds (:data:`DATA_MARGIN`)."""
        return until is None or self.clock() + DATA_MARGIN * n * self._data_s < until

    def _emergency(self, observation: Observation, data: QPData, t0: float) -> PlanResult:
        """No plan keeps the headway (:attr:`QPData.no_safe_plan`): brake as the bounds allow, no solve."""
        assert data.braking_path is not None
        self._last_step = None
        self._last_plan = None
        s_b, v_b = data.braking_path
        plan = (data.braking_accel_mps2, s_b + data.origin_s_m, v_b, "")
        return self._finish(
            observation,
            data,
            None,
            "emergency",
            False,
            data.emergency_braking,
            0.0,
            0,
            t0,
            fallback=plan,
            emergency=True,
        )

    def _finish(
        self,
        observation: Observation,
        data: QPData,
        z: np.ndarray | None,
        status: str,
        feasible: bool,
        escalated: bool,
        solve_s: float,
        iters: int,
        t0: float,
        *,
        fallback: tuple[float, np.ndarray, np.ndarray, str] | None = None,
        emergency: bool = False,
        solver: str = "",
        cause: str = "",
    ) -> PlanResult:
        """The step's command and result from its (checked) solution ``z``.

        Without one: ``fallback`` (command, planned stations, speeds, kind) or, if ``None``, the
        maximum-braking fallback; ``emergency`` marks the braking path of a step without a safe
        plan (status OK, no fallback); ``cause``: why there is no solution (a fallback's).
        """
        p = self.config.strategy
        lay = self.layout
        self._state = data.situation.state
        scene = data.scene
        assert scene is not None
        self._vehicle_states = scene.vehicle_states
        kind = ""
        lo = data.lower[lay.rows_state.start + 2]
        hi = data.upper[lay.rows_state.start + 2]
        if feasible:
            assert z is not None
            a_cmd = float(z[lay.a(1)])
            plan_status = PlanStatus.OK if status == "solved" else PlanStatus.INACCURATE
            planned_s = z[lay.s(self._k)] + data.origin_s_m
            planned_v = z[lay.v(self._k)]
        elif emergency:
            assert fallback is not None
            a_cmd, planned_s, planned_v, _ = fallback
            plan_status = PlanStatus.OK
        else:
            if fallback is None:
                a_cmd, planned_s, planned_v, kind = (
                    self._fallback_accel(observation),
                    np.zeros(0),
                    np.zeros(0),
                    ("maximum braking"),
                )
            else:
                a_cmd, planned_s, planned_v, kind = fallback
            plan_status = PlanStatus.FALLBACK
            self.n_fallbacks += 1
            if not self._warned:
                warnings.warn(
                    f"{type(self).__name__}: no plan at t={observation.t_s:.2f} s: "
                    f"{cause or f'solver status {status!r}'}; using the {kind} fallback (counted in "
                    "PlanResult.status, the cause in PlanResult.fallback_cause; further fallbacks "
                    "of this episode are not warned)",
                    SolverFallbackWarning,
                    stacklevel=2,
                )
                self._warned = True
            logger.debug("fallback (%s) at t=%.2f status=%s", kind, observation.t_s, status)
        if kind != "maximum braking":
            a_cmd = float(np.clip(a_cmd, max(lo, -p.a_d_mps2), min(hi, p.a_max_mps2)))
        else:  # the hard actuator range holds whatever a_0 (check_observation clamps it into it)
            a_cmd = min(max(a_cmd, -p.a_d_mps2), p.a_max_mps2)
        if observation.ego.v_mps <= 0.0 and a_cmd < 0.0:
            a_cmd = 0.0
        return PlanResult(
            accel_mps2=a_cmd,
            state=data.situation.state,
            status=plan_status,
            solve_time_s=solve_s,
            step_time_s=self.clock() - t0,
            planned_s_m=planned_s,
            planned_v_mps=planned_v,
            iterations=iters,
            braking_escalated=escalated,
            critical_vehicle_id=scene.critical_id,
            vehicle_states=self._vehicle_states,
            rear_limited=data.rear_limited,
            fallback=kind,
            emergency=emergency or data.no_safe_plan,
            solver=solver,
            fallback_cause=(cause or f"solver status {status!r}")
            if plan_status is PlanStatus.FALLBACK
            else "",
        )
