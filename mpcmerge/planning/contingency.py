"""The contingency MPC: one nominal plan and a way out for every likely dangerous future, one QP.

:class:`ContingencyMPCPlanner` plans ``B`` copies of the MPC's horizon in one sparse QP
(:class:`~mpcmerge.planning.qp.BranchLayout`): branch 0 is the single-forecast MPC's (the mean
forecasts with their margins), branches ``1 … B−1`` put a likely dangerous mode in place of a
vehicle's forecast (:func:`~mpcmerge.planning.branches.contingency_branches`). The branches share
their first input(s), so the command keeps every branch feasible: the ADS acts now so that each
future stays safe, and commits only when the driver shows which it is (Alsterda, Brown and
Gerdes, 2019; Bouzidi et al., 2024). Each branch runs the four-state decision on its own
forecasts with its own hysteresis; the cost weighs each branch's tracking terms by its
probability (:func:`~mpcmerge.planning.branches.branch_weights`), the headway rows' exact
penalty is the same in every branch. A step without a contingency is the MPC's step, exactly
(the single-branch QP, set up beside the branched one).
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np

from mpcmerge.exceptions import ConfigError
from mpcmerge.planning.base import DrivingState, Observation, PlanResult, Predictions
from mpcmerge.planning.bounded import PIQPProblem
from mpcmerge.planning.branches import Branch, ContingencyConfig, branch_weights, contingency_branches
from mpcmerge.planning.mpc import (
    Clock,
    MPCConfig,
    MPCPlanner,
    OSQPProblem,
    QPData,
    shift_solution,
    solve_in_time,
)
from mpcmerge.planning.qp import BIG, BranchLayout, branch_matrices, cost_vector
from mpcmerge.planning.scene import predictions_by_id

__all__ = ["BINDING_PULL", "ContingencyMPCPlanner"]

BRANCHED_SHARE = 0.7
"""Share of ``RealTimeConfig.deadline_ms`` the branched solve may use (the rest is left for the
single-forecast MPC's step that follows a failed branched solve)."""
BINDING_PULL = 1.0
"""Least multiplier of a coupling row for its branch to bind the first input (cost per m/s³ of
the first jerk; 485 in the analytic two-mode case of the tests, where the branch's headway row
makes the command brake)."""


class ContingencyMPCPlanner(MPCPlanner):
    """Contingency MPC (module docstring; docs/planning.md, "Contingency MPC").

    ``plan(observation, prediction)`` as :class:`MPCPlanner`; the reported ``state`` is the
    nominal branch's, ``PlanResult.branches`` says how many futures the step planned for,
    ``PlanResult.branch_states`` the contingencies' states and ``PlanResult.binding_branch``
    which branch binds the shared first input. With forecasts that carry no modes (or no mode
    that qualifies) every step is :class:`MPCPlanner`'s, command for command.
    """

    name = "cmpc"

    def __init__(
        self,
        config: MPCConfig | None = None,
        contingency: ContingencyConfig | None = None,
        *,
        clock: Clock | None = None,
    ) -> None:
        super().__init__(config, clock=clock)
        cfg = self.config
        if cfg.solver.backend != "osqp":
            raise ConfigError(
                "ContingencyMPCPlanner solves its branched QP with OSQP; "
                f"SolverConfig.backend={cfg.solver.backend!r}"
            )
        self.contingency = ccfg = contingency or ContingencyConfig()
        if ccfg.shared_steps >= cfg.horizon_steps:
            raise ConfigError(
                f"ContingencyConfig.shared_steps={ccfg.shared_steps} must be below the horizon "
                f"({cfg.horizon_steps} steps)"
            )
        self.branch_layout = BranchLayout(self.layout, ccfg.n_branches, ccfg.shared_steps)
        self.branch_P, self.branch_A = branch_matrices(
            self.branch_layout,
            self.a_d,
            self.b_d,
            cfg.weights,
            np.ones(ccfg.n_branches),
            ds_coef_s=cfg.strategy.ds_coef_s,
            ttc_time_s=cfg.safety.ttc_time_s,
        )
        # P(w).data = unit.data * factor: each stored entry belongs to one branch's tracking terms
        # (times that branch's weight) or to a slack term (times 1)
        unit = self.branch_P
        cols = np.repeat(np.arange(unit.shape[1]), np.diff(unit.indptr))
        self._p_unit = unit.data.copy()
        self._p_branch = cols // self.layout.n_var
        within = cols % self.layout.n_var
        self._p_slack = within >= self.layout.slacks.start
        self._setup_branched()
        self._branch_states: list[dict[int, DrivingState]] = [{} for _ in range(ccfg.n_branches - 1)]
        self._branch_last: tuple[np.ndarray, np.ndarray, float, float] | None = None
        self.n_branched_steps = 0
        """Steps planned with contingency branches since the planner was made or :meth:`reset`."""

    def _setup_branched(self) -> None:
        """Set the branched QP's solvers up at the default branch weights: a new planner's."""
        cfg = self.config
        lay = self.branch_layout
        # set up with the equality rows as equalities (initial state, dynamics, coupling), as the
        # MPC: OSQP picks each row's step size from its type at set-up
        lower = np.full(lay.n_con, -BIG)
        upper = np.full(lay.n_con, BIG)
        n_eq = self.layout.rows_dyn.stop  # initial-state and dynamics rows of a branch
        for b in range(lay.n_branches):
            start = lay.con(b).start
            lower[start : start + n_eq] = upper[start : start + n_eq] = 0.0
        lower[lay.rows_coupling] = upper[lay.rows_coupling] = 0.0
        self._weights = branch_weights([], self.contingency)
        self.branch_P = self._p_values(self._weights)
        self._bqp = OSQPProblem(self.branch_P, self.branch_A, cfg, lower, upper, clock=self.clock)
        self._bbounded = (
            PIQPProblem(
                self.branch_P,
                self.branch_A,
                lay,
                eps=cfg.realtime.bounded_eps,
                max_iter=cfg.realtime.bounded_max_iter,
                clock=None if self._wall else self.clock,
            )
            if cfg.realtime.bounded_solver == "piqp" and cfg.solver.backend == "osqp"
            else None
        )
        self._branched_since_setup = False

    def _p_values(self, weights: np.ndarray) -> Any:
        p_mat = self.branch_P.copy()
        factor = np.where(self._p_slack, 1.0, weights[self._p_branch])
        p_mat.data = self._p_unit * factor
        return p_mat

    def reset(self) -> None:
        """As :meth:`MPCPlanner.reset`: a new planner's behaviour from here.

        Also each branch's states, the branched QP's solvers and weights, and
        :attr:`n_branched_steps`.
        """
        super().reset()
        self._branch_states = [{} for _ in range(self.contingency.n_branches - 1)]
        self._branch_last = None
        self.n_branched_steps = 0
        if self._branched_since_setup:
            self._setup_branched()

    def plan(self, observation: Observation, prediction: Predictions) -> PlanResult:
        """Plan one step (class notes).

        The inputs are checked as :meth:`MPCPlanner.plan` checks them (its class notes, "Inputs"):
        the same :class:`~mpcmerge.exceptions.ConfigError` for a bad forecast or observation, the
        same clamp of the ego acceleration (``PlanResult.ego_accel_clamped``).
        """
        t0 = self.clock()
        cfg = self.config
        # the MPC's input checks (MPCPlanner, "Inputs"): the observation, then the forecasts
        observation, clamped = self._checked(observation)
        preds = predictions_by_id(observation, prediction)
        nominal = self.qp_data(observation, preds)
        assert nominal.scene is not None
        branches = contingency_branches(
            observation,
            preds,
            nominal.scene,
            cfg.strategy,
            self.contingency,
            yield_gap_m=cfg.decision.yield_gap_m,
            go_first=True,
        )
        if not branches:
            self._branch_states = [{} for _ in self._branch_states]
            self._branch_last = None
            result = self._plan_with(observation, preds, nominal, t0)
        else:
            result = self._plan_branched(observation, preds, nominal, branches, t0)
        return replace(result, ego_accel_clamped=True) if clamped else result

    # -- the branched step -----------------------------------------------------------------------
    def _branch_data(self, obs: Observation, branch: Branch, b: int, *, emergency: bool = False) -> QPData:
        maximum = self.contingency.braking == "maximum"
        return self.qp_data(
            obs, branch.predictions, emergency=emergency or maximum, previous=self._branch_states[b - 1]
        )

    def _contingency_data(
        self, obs: Observation, nominal: QPData, branch: Branch, b: int, *, emergency: bool = False
    ) -> QPData | None:
        """Branch ``b``'s data, or ``None`` when it asks nothing more of the plan than the nominal.

        A branch is kept when its headway row's bound lies at least
        :attr:`~ContingencyConfig.min_gap_difference_m` below the nominal's at some step; its
        references are capped at the nominal's (a way out is never a reason to go faster).
        """
        data = self._branch_data(obs, branch, b, emergency=emergency)
        rows = self.layout.rows_headway
        if not np.any(data.upper[rows] < nominal.upper[rows] - self.contingency.min_gap_difference_m):
            self._branch_states[b - 1] = data.scene.vehicle_states if data.scene is not None else {}
            return None
        y_b, v_b, y_0, v_0 = data.y_ref, data.v_ref, nominal.y_ref, nominal.v_ref
        assert y_b is not None and y_0 is not None  # noqa: PT018 (qp_data sets both)
        assert v_b is not None and v_0 is not None  # noqa: PT018
        y_ref = np.minimum(y_b, y_0)
        v_ref = np.minimum(v_b, v_0)
        q = cost_vector(self.layout, self.config.weights, v_ref, y_ref)
        return replace(data, q=q, y_ref=y_ref, v_ref=v_ref)

    def _stack(self, datas: list[QPData], weights: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        w_e1 = self.config.weights.w_e1
        eps = self.layout.slacks
        qs = []
        for d, w in zip(datas, weights, strict=True):
            q = d.q * w  # the tracking terms' linear part scales with the weight ...
            q[eps] = w_e1  # ... the slack's exact penalty does not
            qs.append(q)
        n_c = self.branch_layout.n_coupling
        q = np.concatenate(qs)
        lower = np.concatenate([d.lower for d in datas] + [np.zeros(n_c)])
        upper = np.concatenate([d.upper for d in datas] + [np.zeros(n_c)])
        return q, lower, upper

    def _warm_start_branched(self, obs: Observation) -> bool:
        """Warm-start the branched QP from the last step's solution, moved forward (either QP's).

        Whether it did.
        """
        blay = self.branch_layout
        nb = blay.n_branches
        if self._branch_last is not None:
            x, y, origin, t_prev = self._branch_last
            xs = [x[blay.var(b)] for b in range(nb)]
            ys = [y[blay.con(b)] for b in range(nb)]
            y_c = y[blay.rows_coupling]
        elif self._last_step is not None:  # a single-branch step: every branch starts from it
            x0, y0, origin, t_prev = self._last_step
            xs, ys, y_c = [x0] * nb, [y0] * nb, np.zeros(blay.n_coupling)
        else:
            return False
        moved = [
            shift_solution(xb, yb, self.layout, obs.t_s - t_prev, self.config.dt_s, obs.ego.s_m - origin)
            for xb, yb in zip(xs, ys, strict=True)
        ]
        if any(m is None for m in moved):
            return False
        x_new = np.concatenate([m[0] for m in moved if m is not None])
        y_new = np.concatenate([m[1] for m in moved if m is not None] + [y_c])
        self._bqp.solver.warm_start(x=x_new, y=y_new)
        return True

    def _slack_needed(self, z_b: np.ndarray) -> float:
        """How far a branch's plan falls short of the headway row as the braking law judges it.

        :attr:`~mpcmerge.planning.config.SafetyConfig.braking` ``"as_needed"``: the slack beyond the
        row's ``∂ v`` term (how far inside the standstill distance); ``"maximum"``: the slack itself.
        """
        lay = self.layout
        slack = z_b[lay.slacks]
        if self.config.safety.braking == "as_needed":
            slack = slack - self.config.strategy.ds_coef_s * z_b[lay.v(self._k)]
        return float(np.max(slack))

    def _plan_branched(
        self, obs: Observation, preds: Predictions, nominal: QPData, branches: list[Branch], t0: float
    ) -> PlanResult:
        cfg, ccfg = self.config, self.contingency
        blay = self.branch_layout
        nb = blay.n_branches
        kept: list[Branch] = []
        datas = [nominal]
        for br in branches:
            data = self._contingency_data(obs, nominal, br, len(kept) + 1)
            if data is not None:
                kept.append(br)
                datas.append(data)
        if not kept:  # no branch asks more of the plan than the nominal: the MPC's step
            self._branch_last = None
            return self._plan_with(obs, preds, nominal, t0)
        branches = kept
        datas += [nominal] * (nb - len(datas))  # branches without a future of their own repeat the nominal
        weights = branch_weights([br.probability for br in branches], ccfg)
        t_solve = self.clock()
        self._branched_since_setup = True
        if not np.array_equal(weights, self._weights):
            self._bqp.solver.update(Px=self._p_values(weights).data)
            self._weights = weights
        warm = cfg.solver.warm_start and self._warm_start_branched(obs)
        cold = cfg.solver.warm_start and not warm
        share = cfg.realtime.osqp_share if self._bbounded is not None else 1.0
        # the branched solve gets most of the step's deadline; the single-forecast MPC's step,
        # which follows when it fails, the rest
        until = (
            None
            if cfg.realtime.deadline_ms is None or not cfg.clocked
            else t0 + BRANCHED_SHARE * 1e-3 * cfg.realtime.deadline_ms
        )
        q, lower, upper = self._stack(datas, weights)
        z, status, iters, feasible, solver = solve_in_time(
            self._bqp, self._bbounded, q, lower, upper, until=until, cold=cold, share=share
        )
        solve_s = self.clock() - t_solve
        solution = self._bqp.last_xy  # (x, y) of z, kept if a harder re-solve is not taken
        escalate = np.isfinite(cfg.safety.escalate_slack_m)
        hard_nominal: QPData | None = None  # the nominal's maximum-braking data, once built
        if escalate:
            # a branch that needs headway slack at comfort braking (or a failed solve): that branch
            # again with the maximum-braking bounds, as the single-forecast MPC escalates
            redo = [
                b
                for b in range(len(branches) + 1)
                if not datas[b].max_braking
                and (
                    not feasible
                    or z is None
                    or (
                        self._slack_needed(z[blay.var(b)]) > cfg.safety.escalate_slack_m
                        and not datas[b].rear_limited
                    )
                )
            ]
            # the harder data are built only if the time left holds their builds (DATA_MARGIN)
            if redo and self._time_for_builds(until, len(redo)):
                hard = list(datas)
                for b in redo:
                    if b == 0:
                        hard[0] = hard_nominal = self.qp_data(obs, preds, emergency=True)
                    else:
                        capped = self._contingency_data(obs, hard[0], branches[b - 1], b, emergency=True)
                        hard[b] = capped if capped is not None else hard[0]
                hard[len(branches) + 1 :] = [hard[0]] * (nb - len(branches) - 1)
                t_hard = self.clock()
                q2, lower2, upper2 = self._stack(hard, weights)
                z2, status2, more, feasible2, solver2 = solve_in_time(
                    self._bqp, self._bbounded, q2, lower2, upper2, until=until, cold=False, share=share
                )
                solve_s += self.clock() - t_hard
                iters += more
                if feasible2:
                    datas, z, status, feasible, solver = hard, z2, status2, True, solver2
                    solution = self._bqp.last_xy
        if not feasible or z is None:
            # no plan keeps every future: the single-forecast MPC's step (its fallback if that fails)
            self._branch_last = None
            for b in range(1, len(branches) + 1):
                scene_b = datas[b].scene
                self._branch_states[b - 1] = scene_b.vehicle_states if scene_b is not None else {}
            result = self._plan_with(obs, preds, nominal, t0, hard=hard_nominal)
            return _with_branches(result, len(branches) + 1, 0, ())
        self.n_branched_steps += 1
        assert solution is not None
        x, y = solution
        self._branch_last = (x, y, nominal.origin_s_m, obs.t_s)
        self._last_step = (x[blay.var(0)], y[blay.con(0)], nominal.origin_s_m, obs.t_s)
        for b in range(1, len(branches) + 1):
            scene_b = datas[b].scene
            assert scene_b is not None
            self._branch_states[b - 1] = scene_b.vehicle_states
        binding = self._binding(y)
        self._last_plan = (z[blay.var(0)].copy(), nominal.origin_s_m, obs.t_s)
        result = self._finish(
            obs,
            datas[0],
            z[blay.var(0)],
            status,
            True,
            datas[0].emergency_braking,
            solve_s,
            iters,
            t0,
            solver=solver,
        )
        states = tuple(d.situation.state for d in datas[1 : len(branches) + 1])
        return _with_branches(result, len(branches) + 1, binding, states)

    def _binding(self, y: np.ndarray) -> int:
        """The branch whose coupling row pulls the shared first jerk down the most (0: none does).

        The coupling row ``j_0^b − j_0^0 = 0`` has multiplier ``y_b`` (OSQP's sign convention):
        ``y_b < 0`` says branch ``b``'s cost would fall with a lower first jerk than the nominal's,
        by ``|y_b|`` per m/s³. A pull below :data:`BINDING_PULL` counts as none.
        """
        blay = self.branch_layout
        s = blay.shared_steps
        pull = -y[blay.rows_coupling].reshape(blay.n_branches - 1, s)[:, 0]
        b = int(np.argmax(pull))
        return b + 1 if pull[b] > BINDING_PULL else 0


def _with_branches(
    result: PlanResult, branches: int, binding: int, states: tuple[DrivingState, ...]
) -> PlanResult:
    return replace(result, branches=branches, binding_branch=binding, branch_states=states)
