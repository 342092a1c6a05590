"""The receding-horizon MPC: the four driving states as data of one sparse QP solved by OSQP."""

from __future__ import annotations

import logging
import time
import warnings
from collections.abc import Mapping
from dataclasses import replace
from typing import Any

import numpy as np

from mpcmerge.planning.base import (
    DrivingState,
    Observation,
    PlanResult,
    PlanStatus,
    Predictions,
)
from mpcmerge.planning.bounded import PIQPProblem
from mpcmerge.planning.config import (
    BRAKING_LAWS,
    DecisionConfig,
    MPCConfig,
    RealTimeConfig,
    SafetyConfig,
    SolverConfig,
)
from mpcmerge.planning.decision import DecisionModel, QPData
from mpcmerge.planning.model import jerk_integrator
from mpcmerge.planning.qp import BIG, QPLayout, build_matrices
from mpcmerge.planning.scene import checked_once
from mpcmerge.planning.solve import (
    DATA_MARGIN,
    DEADLINE_RESERVE,
    Clock,
    OSQPProblem,
    QPSolversProblem,
    constraints_hold,
    shift_solution,
    solve_in_time,
)

__all__ = [
    "BRAKING_LAWS",
    "Clock",
    "DecisionConfig",
    "MPCConfig",
    "MPCPlanner",
    "OSQPProblem",
    "QPData",
    "RealTimeConfig",
    "SafetyConfig",
    "SolverConfig",
    "SolverFallbackWarning",
    "constraints_hold",
    "shift_solution",
    "solve_in_time",
]

logger = logging.getLogger(__name__)

DEFAULT_CLOCK: Clock | None = None
"""The deadline clock of a planner made without ``clock=`` (``None``: the wall clock,
``time.perf_counter``). A test suite may set it to a clock of its own, so that no result depends
on how busy the machine is."""


def _clock(clock: Clock | None) -> tuple[Clock, bool]:
    """The clock a planner uses and whether it is the real one (wall time)."""
    chosen = clock if clock is not None else DEFAULT_CLOCK
    return (time.perf_counter, True) if chosen is None else (chosen, chosen is time.perf_counter)


class SolverFallbackWarning(RuntimeWarning):
    """A step had no solution and the planner used a fallback; the message names the cause.

    Once per planner and episode: after :meth:`MPCPlanner.reset` a fallback warns again.
    """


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
    | RTA | as FOLLOW | as FOLLOW | braking as needed (the paper's preset: maximum braking) |

    Outside RTA a plan that needs more than ``escalate_slack_m`` of headway slack at comfort braking
    (or whose solve fails) is solved again with harder braking bounds (as needed,
    :attr:`SafetyConfig.braking`). The data of a step come from the decision model
    (:class:`~mpcmerge.planning.decision.DecisionModel`, :attr:`model`); this class solves them
    (:mod:`mpcmerge.planning.solve`), checks, escalates and falls back.

    "Follow" references: ``v_ref = v̂_HDV`` and ``s + τ v = ŝ_HDV − L − D_f0`` (with τ = γ this is
    the gap D_f of eq. 16). The headway row ``s + ∂ v − ε ≤ ŝ_HDV − L − D_s0`` is the gap D_S of
    eq. 15, soft through ε ≥ 0. Without a prediction the HDV is extrapolated at constant speed.

    **Scenes** (:mod:`mpcmerge.planning.scene`). The state is the scene's (the most severe over
    leaders and mergers); every leader or merger whose own state is not CRUISE bounds the headway
    row, each from its own entry step (all steps for a leader, from the predicted merge for a
    merger in AIA) with its own length and margin, and the row's bound at step k is the lowest
    of theirs. The references follow, at each step, the vehicle with the lowest target position.
    Only ``q, l, u`` change: the QP and its factorisation are the same for any number of
    vehicles. With a follower close behind (:attr:`SafetyConfig.rear_ttc_s`), maximum braking is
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
        self.layout = QPLayout(n_steps=cfg.horizon_steps, with_ttc_row=cfg.safety.ttc_row)
        self.a_d, self.b_d = jerk_integrator(cfg.dt_s)
        self.P, self.A = build_matrices(
            self.layout,
            self.a_d,
            self.b_d,
            cfg.weights,
            ds_coef_s=cfg.strategy.ds_coef_s,
            ttc_time_s=cfg.safety.ttc_time_s,
        )
        self._k = np.arange(1, cfg.horizon_steps + 1)
        self._t_rel = self._k * cfg.dt_s
        self.model = DecisionModel(cfg, self.layout)
        """The decision model: the step's QP data from the scene (:mod:`mpcmerge.planning.decision`)."""
        self._solver: Any = None
        self._qp: OSQPProblem | None = None
        self._bounded: PIQPProblem | None = None
        self._solver_used = ""
        # the bound rows (state, jerk, slack, headway) a shifted previous plan must keep
        self._a_bounds = self.A[self.layout.rows_state.start :].tocsr()
        # after a solved step: its solution, origin and time (the previous-plan fallback)
        self._last_plan: tuple[np.ndarray, float, float] | None = None
        self._qps: QPSolversProblem | None = None  # a qpsolvers backend (comparisons)
        if cfg.solver.backend == "osqp":
            self._setup_solvers()
        else:
            self._qps = QPSolversProblem(self.P, self.A, cfg.solver.backend)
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
        self._qp = OSQPProblem(self.P, self.A, cfg, lower, upper, clock=self.clock)
        self._solver = self._qp.solver
        if cfg.realtime.bounded_solver == "piqp":
            self._bounded = PIQPProblem(
                self.P,
                self.A,
                self.layout,
                eps=cfg.realtime.bounded_eps,
                max_iter=cfg.realtime.bounded_max_iter,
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

        :meth:`DecisionModel.qp_data <mpcmerge.planning.decision.DecisionModel.qp_data>`, from
        the planner's own vehicle states unless ``previous`` is given (a contingency branch passes
        its own). ``emergency`` gives the bounds of maximum braking whatever the state
        (:meth:`plan` uses it to escalate a comfort-limited plan).

        Raises
        ------
        ConfigError
            On a bad forecast or observation (the class notes, "Inputs").
        """
        t_start = self.clock()
        data = self.model.qp_data(
            obs,
            prediction,
            emergency=emergency,
            previous=self._vehicle_states if previous is None else previous,
        )
        self._data_s = self.clock() - t_start  # what an escalation's build will take
        return data

    # -- solving ---------------------------------------------------------------------------------
    def _solve(self, data: QPData) -> tuple[np.ndarray | None, str, int]:
        """Solve the step's QP once (no check): (solution or ``None``, status, iterations)."""
        solver = self._qp if self._qp is not None else self._qps
        assert solver is not None
        return solver.solve(data.q, data.lower, data.upper)

    def _solve_checked(
        self, data: QPData, until: float | None = None, cold: bool = False
    ) -> tuple[np.ndarray | None, str, int, bool]:
        """Solve, check the solution, refine once if OSQP's answer fails the check.

        ``until``: the :attr:`clock` time by which the solve must end (``None``: no deadline).
        OSQP gets :attr:`RealTimeConfig.osqp_share` of the time left; if its answer fails the check (or
        at once, for a ``cold`` step) the bounded solver solves the QP and its solution becomes
        OSQP's warm start. ``self._solver_used`` names the solver whose solution passed.
        """
        if self._qp is None:  # qpsolvers, solved anew (comparisons)
            z, status, iters = self._solve(data)
            feasible = z is not None and self._feasible(z, data)
            self._solver_used = self.config.solver.backend if feasible else ""
            return z, status, iters, feasible
        share = self.config.realtime.osqp_share if self._bounded is not None else 1.0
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

        See :attr:`SolverConfig.warm_start`. Whether it did.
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
        return constraints_hold(self.A, z, data.lower, data.upper, self.config.solver.eps_rel)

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
        if not constraints_hold(
            self._a_bounds, z, data.lower[rows], data.upper[rows], self.config.solver.eps_rel
        ):
            return None
        return z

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
        rt = cfg.realtime
        until = (
            None
            if rt.deadline_ms is None or not rt.clocked
            else t0 + rt.deadline_ms * 1e-3 * (1.0 - DEADLINE_RESERVE)
        )
        if data.no_safe_plan and rt.emergency_shortcut:
            return self._emergency(observation, data, t0)
        t_solve = self.clock()
        warm = cfg.solver.warm_start and self._shift_iterate(observation)
        cold = cfg.solver.warm_start and not warm
        cold = cold or data.no_safe_plan  # recognised before solving: the bounded solver at once
        z, status, iters, feasible = self._solve_checked(data, until, cold)
        cause = "" if feasible else self._cause(status, z)
        solver = self._solver_used
        solve_s = self.clock() - t_solve
        escalated = data.emergency_braking
        lay = self.layout
        # the plan keeps too little of the row (SafetyConfig.braking): as needed, its slack exceeds
        # the row's ∂ v term (it comes within the standstill distance); maximum, any slack
        term = cfg.strategy.ds_coef_s if cfg.safety.braking == "as_needed" else 0.0
        needs_slack = (
            not feasible
            or z is None
            or bool(np.any(z[lay.slacks] - term * z[lay.v(self._k)] > cfg.safety.escalate_slack_m))
        )
        if (
            not data.max_braking
            and np.isfinite(cfg.safety.escalate_slack_m)
            and (not feasible or z is None or (needs_slack and not data.rear_limited))
        ):
            # the same decision (qp_data reads the previous states, not this step's), harder
            # braking; a plan kept at comfort for a close follower is expected to use slack
            if hard is None and self._time_for_builds(until):
                hard = self.qp_data(observation, prediction, emergency=True)
            if hard is not None and hard.no_safe_plan and rt.emergency_shortcut:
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
                fallback = self.model.braking_fallback(observation, data)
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
        return f"{self.config.solver.backend} " + (
            f"status {status!r}" if z is None else f"{status!r}, failed the constraint check"
        )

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
                    self.model.fallback_accel(observation),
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
