"""The MPC's bounded-time solver: the same QP through PIQP's interior-point method, set up once.

OSQP (ADMM) is the planner's hot path: warm-started from the last step's shifted solution it needs
5–100 iterations. From a cold start, or when the headway slack is active, it can need thousands
(hundreds of milliseconds). An interior-point method's iteration count hardly depends on the start
or the active set: PIQP (a proximal interior-point method for sparse QPs) solves the MPC's QP in
9–20 iterations, 1–2 ms (``benchmarks/bench_worst_case.py``). :class:`MPCPlanner` uses it for
cold starts and when OSQP does not finish within its share of the step's deadline
(:attr:`~mpcmerge.planning.config.RealTimeConfig.deadline_ms`).

The problem is PIQP's form of the MPC's ``l ≤ A z ≤ u``: the initial-state and dynamics rows are
its equalities, the state, jerk and slack rows (each on one variable) its box constraints, the
headway (and TTC) rows its general inequalities. Set up once; each step updates ``c``, ``b``,
``h_u``, ``x_l``, ``x_u`` (the matrices never change, so PIQP refactors only numerically).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from mpcmerge.exceptions import ConfigError
from mpcmerge.planning.qp import BIG, BranchLayout, QPLayout

__all__ = ["PIQPProblem"]

FREE_ROW_BOUND = 1.0e4
"""Upper bound given to a headway row that binds nothing this step (the MPC's ``BIG``) [m]. PIQP
removes a row whose two bounds are both infinite from its matrix for good at set-up (keeping the
sparsity), so a row that is free at one step and active at the next needs a finite bound; 10 km
lies far beyond any reachable ``s + ∂ v`` of a 10 s horizon."""


CALIBRATION_FACTOR = 2.0
"""The first :attr:`PIQPProblem.iter_s` is this many times the CPU time of one iteration of a
solve of the set-up problem itself (zero data, at most :data:`CALIBRATION_ITERS` iterations).
An iteration on a step's data costs more than on zero data: on the fuzzed scenes
(``benchmarks/fuzz_planner.py``) 84 µs against 61 µs for the MPC's QP and 175–255 µs against
123 µs for the contingency MPC's two-branch QP (fewer iterations, more time each: PIQP's fixed
start-up cost). A fixed first guess (once 1e-4 s) held the branched QP's first solve to too many
iterations and the step ran 1–2 ms over its deadline."""
CALIBRATION_ITERS = 10
"""Iteration cap of the calibration solve."""
MIN_ITER_S = 1e-9
"""Floor of :attr:`PIQPProblem.iter_s` [s]: the caller's iteration cap, time left / ``iter_s``,
stays a finite integer."""


class PIQPProblem:
    """The MPC's QP (``QPLayout``) in PIQP's form: set up once, then :meth:`solve` per step.

    Parameters
    ----------
    p_mat, a_mat
        The MPC's constant matrices (``P`` upper triangular, ``A``).
    layout
        Their layout.
    eps
        PIQP's absolute tolerance (the relative one is a tenth of it).
    max_iter
        Iteration cap of one solve (bounds its time).
    clock
        The clock its iterations are timed by (default this thread's CPU time,
        ``time.thread_time``); a test injects its own.
    """

    name = "piqp"

    def __init__(
        self,
        p_mat: Any,
        a_mat: Any,
        layout: QPLayout | BranchLayout,
        *,
        eps: float,
        max_iter: int,
        clock: Callable[[], float] | None = None,
    ) -> None:
        self.clock = clock if clock is not None else time.thread_time
        try:
            import piqp
        except ImportError as exc:  # a core dependency; a broken install says so
            raise ConfigError(
                "RealTimeConfig.bounded_solver='piqp' needs the piqp package (pip install piqp), "
                "or set bounded_solver=None"
            ) from exc
        self._piqp = piqp
        a_csr = a_mat.tocsr()
        self.eq_rows, self.box_rows, self.g_rows = _row_sets(layout)
        box = a_csr[self.box_rows]
        if not (np.all(np.diff(box.indptr) == 1) and np.allclose(box.data, 1.0)):
            raise ConfigError("PIQPProblem: the state, jerk and slack rows must each bound one variable")
        self.box_vars = box.indices.copy()
        self.n_var = a_mat.shape[1]
        self.n_con = a_mat.shape[0]
        self.max_iter = int(max_iter)
        self.solver = piqp.SparseSolver()
        st = self.solver.settings
        st.verbose = False
        st.eps_abs = eps
        st.eps_rel = eps * 0.1
        st.max_iter = max_iter
        zeros = np.zeros(self.n_var)
        b = np.zeros(len(self.eq_rows))
        h_l = np.full(len(self.g_rows), -np.inf)
        h_u = np.full(len(self.g_rows), FREE_ROW_BOUND)
        x_l = np.full(self.n_var, -np.inf)
        x_u = np.full(self.n_var, np.inf)
        self.solver.setup(
            p_mat.tocsc(),
            zeros,
            a_csr[self.eq_rows].tocsc(),
            b,
            a_csr[self.g_rows].tocsc(),
            h_l,
            h_u,
            x_l,
            x_u,
        )
        self.iter_s = self._calibrated_iter_s()
        """Running mean of the CPU time of one iteration [s] (before the first solve a
        calibration's, :data:`CALIBRATION_FACTOR`)."""

    def _calibrated_iter_s(self) -> float:
        """:data:`CALIBRATION_FACTOR` × one iteration's CPU time on the set-up (zero) data."""
        st = self.solver.settings
        st.max_iter = min(CALIBRATION_ITERS, self.max_iter)
        try:
            t_start = self.clock()
            self.solver.solve()
            used = self.clock() - t_start
        finally:
            st.max_iter = self.max_iter
        iters = max(int(self.solver.result.info.iter), 1)
        return max(CALIBRATION_FACTOR * used / iters, MIN_ITER_S)

    def solve(
        self, q: np.ndarray, lower: np.ndarray, upper: np.ndarray, max_iter: int | None = None
    ) -> tuple[np.ndarray | None, str, int]:
        """Solve the QP with data ``q, l, u``: (solution or ``None``, status name, iterations).

        ``max_iter``: a lower iteration cap for this solve (what a deadline's time left holds).
        """
        cap = self.max_iter if max_iter is None else max(1, min(int(max_iter), self.max_iter))
        if cap != self.solver.settings.max_iter:
            self.solver.settings.max_iter = cap
        x_l = np.full(self.n_var, -np.inf)
        x_u = np.full(self.n_var, np.inf)
        lo = lower[self.box_rows]
        hi = upper[self.box_rows]
        x_l[self.box_vars] = np.where(lo <= -BIG * 0.999, -np.inf, lo)
        x_u[self.box_vars] = np.where(hi >= BIG * 0.999, np.inf, hi)
        h_u = upper[self.g_rows]
        h_u = np.where(h_u >= BIG * 0.999, FREE_ROW_BOUND, h_u)
        self.solver.update(c=q, b=lower[self.eq_rows], h_u=h_u, x_l=x_l, x_u=x_u)
        t_start = self.clock()
        status = self.solver.solve()
        used = self.clock() - t_start
        res = self.solver.result
        iters = int(res.info.iter)
        if iters > 0:  # the time of one iteration, for the caller's deadline (a running mean)
            # timed here (PIQP's own info.run_time is 0 unless it times itself), in this thread's
            # CPU time: with the wall time a solve that waited for a core made one iteration look
            # 10 ms long, the time left never held MIN_BOUNDED_ITER again, and the solver, no
            # longer called, never updated the mean; each sample is also held to 4x the mean
            sample = min(used / iters, 4.0 * self.iter_s)
            self.iter_s = max(0.8 * self.iter_s + 0.2 * sample, MIN_ITER_S)
        if status == self._piqp.PIQP_SOLVED:
            return np.array(res.x), "solved", iters
        if status == self._piqp.PIQP_MAX_ITER_REACHED:
            return np.array(res.x), "budget", iters  # the caller's check decides on the iterate
        return None, str(status).rsplit(".", 1)[-1].lower(), iters

    def dual(self) -> np.ndarray:
        """The last solve's multipliers in OSQP's form, to warm-start OSQP from PIQP's solution.

        One per row of ``A``, > 0 where the upper bound binds.
        """
        res = self.solver.result
        y = np.zeros(self.n_con)
        y[self.eq_rows] = np.asarray(res.y)
        y[self.g_rows] = np.asarray(res.z_u) - np.asarray(res.z_l)
        y[self.box_rows] = (np.asarray(res.z_bu) - np.asarray(res.z_bl))[self.box_vars]
        return np.nan_to_num(y, nan=0.0, posinf=0.0, neginf=0.0)


def _row_sets(layout: QPLayout | BranchLayout) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The equality, box and general rows of a (branched) MPC QP."""

    def rng(sl: slice, offset: int = 0) -> np.ndarray:
        return np.arange(sl.start + offset, sl.stop + offset)

    one = layout.branch if isinstance(layout, BranchLayout) else layout
    offsets = (
        [layout.con(b).start for b in range(layout.n_branches)] if isinstance(layout, BranchLayout) else [0]
    )
    eq = [np.r_[rng(one.rows_init, o), rng(one.rows_dyn, o)] for o in offsets]
    box = [np.r_[rng(one.rows_state, o), rng(one.rows_jerk, o), rng(one.rows_eps, o)] for o in offsets]
    g = [np.r_[rng(one.rows_headway, o), rng(one.rows_ttc, o)] for o in offsets]
    if isinstance(layout, BranchLayout):
        eq.append(rng(layout.rows_coupling))
    return np.concatenate(eq), np.concatenate(box), np.concatenate(g)
