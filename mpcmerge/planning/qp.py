"""Assembly of the MPC's sparse QP as pure functions (testable without a solver).

Decision vector (``N`` steps)::

    z = [x_0 … x_N  (3 (N+1): s, v, a),  j_0 … j_{N-1}  (N),  ε_1 … ε_N  (N)]

Cost (OSQP form ½ zᵀPz + qᵀz), for k = 1 … N and jerk k = 0 … N−1::

    w_v (v_k − vref_k)² + w_a a_k² + w_y (s_k + τ v_k − yref_k)² + w_e1 ε_k + w_e2 ε_k² + w_j j_k²

Constraint rows (``l ≤ A z ≤ u``), in this order:

1. initial state ``x_0 = x_meas`` (3 rows, l = u);
2. dynamics ``x_{k+1} − A_d x_k − B_d j_k = 0`` (3N rows);
3. state bounds on ``x_1 … x_N`` (3N rows; s unbounded as ±BIG);
4. jerk bounds (N rows);
5. slack ``ε_k ≥ 0`` (N rows);
6. headway ``s_k + ∂ v_k − ε_k ≤ ub_k`` (N rows; ub = BIG where inactive);
7. optionally the linear TTC row ``s_k + T* v_k − ε_k ≤ ub_ttc_k`` (N rows).

Only ``q``, ``l`` and ``u`` change between steps and modes; ``P`` and ``A`` never do, so OSQP
factorises once. Inactive bounds are ``±BIG`` (1e6), never ``±inf``: switching a bound between
finite and infinite would force OSQP to refactorise.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp

__all__ = [
    "BIG",
    "BranchLayout",
    "QPLayout",
    "QPWeights",
    "branch_matrices",
    "build_matrices",
    "cost_vector",
    "scaled_weights",
]

BIG = 1.0e6
"""Stand-in for an infinite bound."""


@dataclass(frozen=True, kw_only=True)
class QPWeights:
    """Cost weights of the MPC."""

    w_v: float = 1.0
    """Speed tracking [1/(m/s)^2]."""
    w_a: float = 0.5
    """Acceleration [1/(m/s^2)^2]."""
    w_j: float = 0.5
    """Jerk [1/(m/s^3)^2]."""
    w_y: float = 0.2
    """Distance tracking of ``s + τ v`` [1/m^2]."""
    tau_s: float = 0.3
    """τ of the distance term: with τ = γ the target ``s + γ v = s_lead − L − D_f0`` is the gap D_f."""
    w_e1: float = 1.0e3
    """Linear slack penalty (exact penalty: large enough that the headway holds when it can)."""
    w_e2: float = 1.0e2
    """Quadratic slack penalty (≤ 1e2: larger made OSQP hit max_iter)."""


@dataclass(frozen=True)
class QPLayout:
    """Index bookkeeping of the decision vector and the constraint rows."""

    n_steps: int
    """N."""
    with_ttc_row: bool
    """Whether the linear TTC rows exist."""

    @property
    def n_var(self) -> int:
        """Length of z."""
        return 3 * (self.n_steps + 1) + 2 * self.n_steps

    def s(self, k: Any) -> Any:
        """Index of s_k."""
        return 3 * k

    def v(self, k: Any) -> Any:
        """Index of v_k."""
        return 3 * k + 1

    def a(self, k: Any) -> Any:
        """Index of a_k."""
        return 3 * k + 2

    def j(self, k: Any) -> Any:
        """Index of j_k (k = 0 … N−1)."""
        return 3 * (self.n_steps + 1) + k

    def eps(self, k: Any) -> Any:
        """Index of ε_k (k = 1 … N)."""
        return 3 * (self.n_steps + 1) + self.n_steps + (k - 1)

    @property
    def slacks(self) -> slice:
        """The slacks ε_1 … ε_N in z."""
        return slice(self.eps(1), self.eps(self.n_steps) + 1)

    # row blocks
    @property
    def rows_init(self) -> slice:
        """Initial-state rows."""
        return slice(0, 3)

    @property
    def rows_dyn(self) -> slice:
        """Dynamics rows."""
        return slice(3, 3 + 3 * self.n_steps)

    @property
    def rows_state(self) -> slice:
        """State-bound rows (x_1 … x_N)."""
        start = 3 + 3 * self.n_steps
        return slice(start, start + 3 * self.n_steps)

    @property
    def rows_jerk(self) -> slice:
        """Jerk-bound rows."""
        start = 3 + 6 * self.n_steps
        return slice(start, start + self.n_steps)

    @property
    def rows_eps(self) -> slice:
        """Slack rows."""
        start = 3 + 7 * self.n_steps
        return slice(start, start + self.n_steps)

    @property
    def rows_headway(self) -> slice:
        """Headway rows."""
        start = 3 + 8 * self.n_steps
        return slice(start, start + self.n_steps)

    @property
    def rows_ttc(self) -> slice:
        """Linear TTC rows (empty slice without them)."""
        start = 3 + 9 * self.n_steps
        return slice(start, start + (self.n_steps if self.with_ttc_row else 0))

    @property
    def n_con(self) -> int:
        """Number of constraint rows."""
        return 3 + (10 if self.with_ttc_row else 9) * self.n_steps


def build_matrices(
    layout: QPLayout,
    a_d: np.ndarray,
    b_d: np.ndarray,
    weights: QPWeights,
    *,
    ds_coef_s: float,
    ttc_time_s: float = 3.0,
) -> tuple[sp.csc_matrix, sp.csc_matrix]:
    """The constant matrices ``P`` (upper triangle) and ``A`` of the QP.

    Parameters
    ----------
    layout
        Index layout (N, TTC rows).
    a_d, b_d
        Discrete model, shapes (3, 3), (3, 1).
    weights
        Cost weights.
    ds_coef_s
        ∂ of the headway row (the speed coefficient of D_S, eq. 15) [s].
    ttc_time_s
        T* of the linear TTC row [s].

    Returns
    -------
    P, A
        CSC matrices of shapes (n, n) (upper triangular) and (m, n).
    """
    n = layout.n_steps
    w = weights
    rows, cols, vals = [], [], []

    def put(r: int, c: int, v: float) -> None:
        rows.append(r)
        cols.append(c)
        vals.append(v)

    for k in range(1, n + 1):
        s, v, a = layout.s(k), layout.v(k), layout.a(k)
        put(s, s, 2 * w.w_y)
        put(s, v, 2 * w.w_y * w.tau_s)
        put(v, v, 2 * (w.w_v + w.w_y * w.tau_s**2))
        put(a, a, 2 * w.w_a)
        put(layout.eps(k), layout.eps(k), 2 * w.w_e2)
    for k in range(n):
        put(layout.j(k), layout.j(k), 2 * w.w_j)
    p_mat = sp.csc_matrix((vals, (rows, cols)), shape=(layout.n_var, layout.n_var))

    rows, cols, vals = [], [], []
    for i in range(3):
        put(i, i, 1.0)
    r = layout.rows_dyn.start
    for k in range(n):
        for i in range(3):
            put(r + 3 * k + i, 3 * (k + 1) + i, 1.0)
            for c in range(3):
                if a_d[i, c] != 0.0:
                    put(r + 3 * k + i, 3 * k + c, -a_d[i, c])
            if b_d[i, 0] != 0.0:
                put(r + 3 * k + i, layout.j(k), -b_d[i, 0])
    r = layout.rows_state.start
    for k in range(1, n + 1):
        for i in range(3):
            put(r + 3 * (k - 1) + i, 3 * k + i, 1.0)
    for k in range(n):
        put(layout.rows_jerk.start + k, layout.j(k), 1.0)
    for k in range(1, n + 1):
        put(layout.rows_eps.start + k - 1, layout.eps(k), 1.0)
        rh = layout.rows_headway.start + k - 1
        put(rh, layout.s(k), 1.0)
        put(rh, layout.v(k), ds_coef_s)
        put(rh, layout.eps(k), -1.0)
        if layout.with_ttc_row:
            rt = layout.rows_ttc.start + k - 1
            put(rt, layout.s(k), 1.0)
            put(rt, layout.v(k), ttc_time_s)
            put(rt, layout.eps(k), -1.0)
    a_mat = sp.csc_matrix((vals, (rows, cols)), shape=(layout.n_con, layout.n_var))
    return sp.triu(p_mat, format="csc"), a_mat


def cost_vector(layout: QPLayout, weights: QPWeights, v_ref: np.ndarray, y_ref: np.ndarray) -> np.ndarray:
    """The linear cost ``q`` for references ``v_ref``, ``y_ref`` of shape (N,) (steps 1 … N)."""
    n = layout.n_steps
    w = weights
    q = np.zeros(layout.n_var)
    k = np.arange(1, n + 1)
    q[3 * k] = -2 * w.w_y * y_ref
    q[3 * k + 1] = -2 * w.w_v * v_ref - 2 * w.w_y * w.tau_s * y_ref
    q[layout.slacks] = w.w_e1
    return q


def scaled_weights(weights: QPWeights, factor: float) -> QPWeights:
    """``weights`` with the tracking terms (``w_v, w_a, w_j, w_y``) times ``factor``, the slack's unchanged.

    A branch of the contingency QP weighs its tracking cost by its probability; its headway
    row's exact penalty is not traded against probability (:func:`branch_matrices`).
    """
    w = weights
    return QPWeights(
        w_v=w.w_v * factor,
        w_a=w.w_a * factor,
        w_j=w.w_j * factor,
        w_y=w.w_y * factor,
        tau_s=w.tau_s,
        w_e1=w.w_e1,
        w_e2=w.w_e2,
    )


@dataclass(frozen=True)
class BranchLayout:
    """Index bookkeeping of the contingency QP: ``B`` copies of one horizon sharing the first inputs.

    Decision vector ``z = [z_0 | z_1 | … | z_{B−1}]``, each ``z_b`` laid out as :class:`QPLayout`
    (its own ``x_0 … x_N``, jerks and slacks). Constraint rows: branch ``b``'s rows of
    :class:`QPLayout` at offset ``b · m``, then the coupling rows ``j_k^b − j_k^0 = 0`` for
    ``b = 1 … B−1`` and ``k < shared_steps``. Every branch starts from the same measured ``x_0``,
    so sharing ``j_0`` shares ``x_1`` and the command ``a_1``.
    """

    branch: QPLayout
    """The layout of one branch (the single-forecast QP's)."""
    n_branches: int
    """B (>= 2)."""
    shared_steps: int = 1
    """How many first jerks all branches share (>= 1)."""

    @property
    def n_var(self) -> int:
        """Length of z."""
        return self.n_branches * self.branch.n_var

    @property
    def n_con(self) -> int:
        """Number of constraint rows."""
        return self.n_branches * self.branch.n_con + self.n_coupling

    @property
    def n_coupling(self) -> int:
        """Number of coupling rows."""
        return (self.n_branches - 1) * self.shared_steps

    def var(self, b: int) -> slice:
        """Branch ``b``'s block of z."""
        n = self.branch.n_var
        return slice(b * n, (b + 1) * n)

    def con(self, b: int) -> slice:
        """Branch ``b``'s block of rows."""
        m = self.branch.n_con
        return slice(b * m, (b + 1) * m)

    @property
    def rows_coupling(self) -> slice:
        """The coupling rows (branch 1's ``shared_steps`` rows first, then branch 2's, …)."""
        start = self.n_branches * self.branch.n_con
        return slice(start, start + self.n_coupling)


def branch_matrices(
    layout: BranchLayout,
    a_d: np.ndarray,
    b_d: np.ndarray,
    weights: QPWeights,
    branch_weights: np.ndarray,
    *,
    ds_coef_s: float,
    ttc_time_s: float = 3.0,
) -> tuple[sp.csc_matrix, sp.csc_matrix]:
    """``P`` (upper triangle) and ``A`` of the contingency QP (:class:`BranchLayout`).

    Branch ``b``'s cost is the single-forecast QP's with its tracking terms times
    ``branch_weights[b]`` (:func:`scaled_weights`); ``A`` does not depend on the weights, and
    neither does the sparsity of ``P`` (weights > 0), so new weights are an update of ``P``'s
    values only.
    """
    w = np.asarray(branch_weights, dtype=float)
    if w.shape != (layout.n_branches,) or not np.all(w > 0):
        raise ValueError(f"branch_matrices: {layout.n_branches} positive weights expected, got {w}")
    blocks = [
        build_matrices(
            layout.branch,
            a_d,
            b_d,
            scaled_weights(weights, float(wb)),
            ds_coef_s=ds_coef_s,
            ttc_time_s=ttc_time_s,
        )
        for wb in w
    ]
    p_mat = sp.block_diag([p for p, _ in blocks], format="csc")
    a_blocks = sp.block_diag([a for _, a in blocks], format="csr")
    lay = layout.branch
    rows, cols, vals = [], [], []
    r = 0
    for b in range(1, layout.n_branches):
        for k in range(layout.shared_steps):
            rows += [r, r]
            cols += [layout.var(b).start + lay.j(k), lay.j(k)]
            vals += [1.0, -1.0]
            r += 1
    coupling = sp.csr_matrix((vals, (rows, cols)), shape=(layout.n_coupling, layout.n_var))
    a_mat = sp.vstack([a_blocks, coupling], format="csc")
    return sp.csc_matrix(p_mat), a_mat
