"""Solving one step's QP: OSQP set up once and warm-started, the bounded solver, the check.

:class:`OSQPProblem` is the MPC's OSQP workspace; :func:`solve_in_time` gives OSQP its share of the
step's deadline and hands a failed or late solve to the bounded solver
(:mod:`mpcmerge.planning.bounded`); :func:`constraints_hold` is the planner's own check of a
solution and :func:`shift_solution` moves a solution forward by the steps elapsed (the warm start,
the previous-plan fallback).
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from mpcmerge.exceptions import ConfigError
from mpcmerge.planning.bounded import PIQPProblem
from mpcmerge.planning.qp import BIG, QPLayout

if TYPE_CHECKING:
    from mpcmerge.planning.config import MPCConfig

__all__ = [
    "BUDGET_STATUS",
    "DATA_MARGIN",
    "DEADLINE_RESERVE",
    "MIN_BOUNDED_ITER",
    "Clock",
    "OSQPProblem",
    "QPSolversProblem",
    "constraints_hold",
    "shift_solution",
    "solve_in_time",
]

Clock = Callable[[], float]
"""A clock: seconds since any fixed point (``time.perf_counter`` for the step's deadline)."""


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

    The warm start (:attr:`~mpcmerge.planning.config.SolverConfig.warm_start`).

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
"""Share of :attr:`~mpcmerge.planning.config.RealTimeConfig.deadline_ms` kept for the step's end
(the result, a fallback's check). A solve given the time left ends up to 0.2 ms after it (OSQP's
``time_limit`` is checked between iterations, after its vector update and any refactorisation)
and the step's end takes 0.3 ms with the previous-plan check: with 5 % (0.5 ms of 10) fuzzed
contingency-MPC steps ended at 9.95 ms."""
BUDGET_STATUS = {"budget": "maximum iterations reached", "time": "time limit reached"}
"""Status of a solve stopped at its budget whose iterate fails the check."""
DATA_MARGIN = 1.5
"""An escalation builds its maximum-braking data only if the time left before the solve's end
holds this many times the step's last :meth:`~mpcmerge.planning.mpc.MPCPlanner.qp_data` build (otherwise the
step goes to its fallback at once: a build finished after the deadline would leave no time to solve it)."""
NO_TIME_LIMIT_S = 1.0e10
"""OSQP's ``time_limit`` when the planner sets none [s]."""


class OSQPProblem:
    """One OSQP workspace of the MPC: set up once, then ``update(q, l, u)``, warm start, solve, check.

    Solved, solved inaccurately, or stopped at the iteration budget with an iterate (which the
    check decides on) gives a solution; otherwise the iterate is forgotten (after a failed solve
    OSQP's iterate is garbage, not NaN). A solution that fails the check is refined once at
    :attr:`~mpcmerge.planning.config.SolverConfig.refine_eps`.

    ``clock``: the deadline's clock (default the wall clock, ``time.perf_counter``). OSQP's own
    ``time_limit`` follows the wall clock only, so with another clock a solve is bounded by its
    iteration budget alone.
    """

    def __init__(
        self,
        p_mat: Any,
        a_mat: Any,
        config: MPCConfig,
        lower: np.ndarray,
        upper: np.ndarray,
        clock: Clock = time.perf_counter,
    ) -> None:
        import osqp

        self.clock, self.wall = clock, clock is time.perf_counter
        self.config = config
        cfg, rt = config.solver, config.realtime
        self.A = a_mat
        # with a bounded solver OSQP's solve and refinement stop at its budget and the bounded
        # solver takes over: an iteration budget, not the clock, decides, so runs repeat exactly
        self.bounded = rt.bounded_solver is not None and rt.deadline_ms is not None
        self.max_iter = rt.osqp_budget_iter if self.bounded else cfg.max_iter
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
        return constraints_hold(self.A, z, lower, upper, self.config.solver.eps_rel)

    def refine(self) -> tuple[np.ndarray | None, str, int]:
        """Continue the last solve (warm) at ``refine_eps``, then restore the tolerances."""
        cfg = self.config.solver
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


class QPSolversProblem:
    """The QP solved anew each step by a solver of qpsolvers (for comparisons, no warm start).

    Raises
    ------
    ConfigError
        ``backend`` is not an installed qpsolvers solver.
    """

    def __init__(self, p_mat: Any, a_mat: Any, backend: str) -> None:
        import qpsolvers
        import scipy.sparse as sp

        if backend not in qpsolvers.available_solvers:
            raise ConfigError(
                f"SolverConfig.backend={backend!r} is not an installed qpsolvers solver; "
                f"available: {sorted(qpsolvers.available_solvers)} or 'osqp'"
            )
        self.backend = backend
        # qpsolvers takes the full symmetric P and inequality rows; both are fixed, so convert once
        self.p_full = (p_mat + p_mat.T - sp.diags(p_mat.diagonal())).tocsc()
        self.a_csr = a_mat.tocsr()

    def solve(
        self, q: np.ndarray, lower: np.ndarray, upper: np.ndarray
    ) -> tuple[np.ndarray | None, str, int]:
        """(solution or ``None``, ``"solved"`` or ``"failed"``, 0)."""
        import qpsolvers
        import scipy.sparse as sp

        # qpsolvers: min ½ zᵀPz + qᵀz, G z ≤ h, A z = b; P must be the full symmetric matrix
        eq = lower == upper
        ineq = ~eq
        g_mat = sp.vstack([self.a_csr[ineq], -self.a_csr[ineq]]).tocsc()
        h_vec = np.concatenate([upper[ineq], -lower[ineq]])
        keep = np.isfinite(h_vec) & (np.abs(h_vec) < BIG * 0.999)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # qpsolvers warns on infeasibility; we return None
            z = qpsolvers.solve_qp(
                self.p_full,
                q,
                g_mat[keep],
                h_vec[keep],
                self.a_csr[eq].tocsc(),
                upper[eq],
                solver=self.backend,
            )
        if z is None:
            return None, "failed", 0
        return np.asarray(z), "solved", 0
