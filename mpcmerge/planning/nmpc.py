"""A CasADi/IPOPT nonlinear MPC with the exact TTC constraint: the optimality reference of the QP MPC.

The reference problem
---------------------
:class:`NMPCReference` solves, every control step, the problem of :class:`~mpcmerge.planning.mpc.MPCPlanner`
with the same numbers, built by that planner's :meth:`~mpcmerge.planning.mpc.MPCPlanner.qp_data`
(driving state, references, bounds, the AIA activation time): over
``z = [x_0 … x_N, j_0 … j_{N-1}, ε_1 … ε_N]`` (:mod:`mpcmerge.planning.qp`)::

    min  ½ zᵀ P z + qᵀ z                       the QP's cost (speed, acceleration, jerk, distance
                                               tracking; slack penalty w_e1 ε + w_e2 ε²)
    s.t. x_0 = x_meas,  x_{k+1} = A_d x_k + B_d j_k      the QP's jerk-integrator dynamics
         state, jerk and ε ≥ 0 bounds of the QP           (with the QP's reachability guards)
         s_k + ∂ v_k − ε_k ≤ ŝ_k − L − D_s0 − buffer − m_k  the QP's headway row (``headway_row``)
         g_k − T*·smax(v_k − v̂_k) + ε_k ≥ 0              the exact TTC constraint (``ttc_constraint``)

for the steps ``k`` where the QP's headway row is active (FOLLOW and RTA: all steps; AIA: from the
predicted merge on; CRUISE: none). ``g_k = ŝ_k − L − m_k − s_k`` is the predicted bumper-to-bumper
gap (``L`` half the sum of the lengths, ``m_k`` the prediction's margin if
:attr:`SafetyConfig.use_margins`), ``v̂_k`` the predicted HDV speed (constant speed without a prediction,
as the QP) and ``T* =`` :attr:`SafetyConfig.ttc_time_s`.

The TTC constraint is eq. 24 of the paper, ``TTC = gap / (v_ADS − v_HDV) ≥ T*`` whenever the ADS
is closing in (``v_k > v̂_k``), and no constraint otherwise; for a positive gap that is exactly
``g_k ≥ T*·max(0, v_k − v̂_k)``. The kink of ``max`` is smoothed,
``smax(x) = ½ (x + √(x² + μ²))`` (μ = :attr:`NMPCConfig.smooth_mps`), which lies above ``max(0, x)``
by at most μ/2: the smoothed constraint is conservative by at most ``T*·μ/2`` metres (1.5 cm with
the defaults). It is soft through the QP's own slack ε_k and its penalties, shared with the headway
row, so both problems pay for a violation the same way. The QP's optional linear TTC row
(:attr:`SafetyConfig.ttc_row`, the same constraint without the ``max``) is replaced by the exact one.

With the headway row kept (the default) the D_S row already forces ``g_k ≥ D_S(v_k) − ε_k``;
then the exact constraint and the linear TTC row cut out the same set (for the same slack), and
the difference between this reference and the default QP (which has no TTC constraint) is the TTC
criterion itself and the solver (an interior-point method to ``tol``, against OSQP at 1e-3).
With ``headway_row=False`` the exact TTC constraint *replaces* the D_S row, and the ``max``
matters (``g_k ≥ 0`` only while opening).
With ``ttc_constraint=False`` the problem is the QP itself (a test of both solvers).

Solving
-------
The NLP is built once in ``__init__`` with ``casadi.nlpsol("ipopt")``: its parameters are the QP's
linear cost ``q`` (which carries the references), the predicted gaps and HDV speeds; the initial
state, the bounds and the active mask (the TTC rows' lower bound, ``0`` or ``−∞``) are the solver's
per-call bound vectors. Only those change between steps. Each solve starts from the previous
solution shifted by one step (its slacks raised to what the new rows need) and its multipliers
(unshifted), with IPOPT's warm-start options; the first step, and a retry after a failed warm
solve, start cold (the acceleration brought to 0 within the jerk bounds, slacks feasible).

:meth:`NMPCReference.plan` takes the QP planner's decisions as they are: its driving state (with the same
hysteresis), and its escalation: when the plan outside RTA needs more slack than
:attr:`~mpcmerge.planning.config.SafetyConfig.escalate_slack_m` (or fails), the step is solved again with the
bounds of maximum braking (``qp_data(..., emergency=True)``) and that plan is used if it solves.

Every step returns a finite command within the actuator limits: if IPOPT does not return a
solution that passes the planner's own constraint check (the QP planner's, plus the TTC rows),
the command is the QP planner's maximum-braking fallback with ``status = FALLBACK`` (one
:class:`~mpcmerge.planning.mpc.SolverFallbackWarning` per planner).
"""

from __future__ import annotations

import logging
import time
import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp

from mpcmerge.exceptions import ConfigError
from mpcmerge.planning.base import (
    DrivingState,
    Observation,
    PlanResult,
    PlanStatus,
    Predictions,
    VehicleState,
)
from mpcmerge.planning.mpc import MPCConfig, MPCPlanner, QPData, SolverFallbackWarning
from mpcmerge.planning.params import StrategyParams
from mpcmerge.planning.qp import BIG
from mpcmerge.planning.scene import future_on

__all__ = ["NMPCConfig", "NMPCReference", "NMPCSolution", "TTCData"]

logger = logging.getLogger(__name__)

_INF_BOUND = 0.999 * BIG
"""A QP bound at least this large is an absent bound (``±BIG``); IPOPT gets ``±inf`` for it."""


@dataclass(frozen=True, kw_only=True)
class NMPCConfig:
    """Configuration of :class:`NMPCReference`."""

    mpc: MPCConfig = field(default_factory=MPCConfig)
    """The QP planner whose problem is the reference's (horizon, dt, weights, strategy, T*)."""
    ttc_constraint: bool = True
    """Add the exact TTC constraint ``gap ≥ T*·max(0, v − v̂)`` on the active steps."""
    headway_row: bool = True
    """Keep the QP's headway (D_S) row; ``False``: the TTC constraint replaces it."""
    smooth_mps: float = 0.01
    """μ of the smooth ``max(0, x) ≈ ½ (x + √(x² + μ²))`` [m/s] (conservative by at most T*·μ/2 m)."""
    max_iter: int = 300
    """IPOPT iteration limit."""
    tol: float = 1e-8
    """IPOPT's (scaled) convergence tolerance."""
    acceptable_tol: float = 1e-6
    """IPOPT's acceptable tolerance (a solve stopped there is reported ``INACCURATE``)."""
    warm_start: bool = True
    """Start each solve from the previous solution shifted by one step, with its multipliers."""
    linear_solver: str = "mumps"
    """IPOPT's linear solver (``mumps`` ships with CasADi)."""

    def __post_init__(self) -> None:
        if not isinstance(self.mpc, MPCConfig):
            raise ConfigError(f"NMPCConfig.mpc must be an MPCConfig, got {type(self.mpc).__name__}")
        if not isinstance(self.max_iter, int) or isinstance(self.max_iter, bool) or self.max_iter < 1:
            raise ConfigError(f"NMPCConfig.max_iter must be an integer >= 1, got {self.max_iter!r}")
        for name in ("smooth_mps", "tol", "acceptable_tol"):
            value = getattr(self, name)
            if not isinstance(value, int | float) or not np.isfinite(value) or value <= 0:
                raise ConfigError(f"NMPCConfig.{name} must be a positive finite number, got {value!r}")
        if self.acceptable_tol < self.tol:
            raise ConfigError(
                f"NMPCConfig.acceptable_tol ({self.acceptable_tol}) must not be below tol ({self.tol})"
            )
        if not (self.ttc_constraint or self.headway_row):
            raise ConfigError(
                "NMPCConfig: ttc_constraint=False with headway_row=False leaves no safety constraint; "
                "enable one of them"
            )

    @property
    def strategy(self) -> StrategyParams:
        """The strategy parameters of :attr:`mpc` (read by the closed loop for t_p)."""
        return self.mpc.strategy

    @property
    def horizon_steps(self) -> int:
        """N of :attr:`mpc`."""
        return self.mpc.horizon_steps

    @property
    def dt_s(self) -> float:
        """Step of :attr:`mpc` [s]."""
        return self.mpc.dt_s


@dataclass(frozen=True)
class TTCData:
    """The step data of the exact TTC constraint (what :class:`QPData` does not carry)."""

    gap_m: np.ndarray
    """``ŝ_k − L − m_k`` relative to the QP's origin: the predicted gap is ``gap_m − s_k`` [m], (N,)."""
    v_hdv_mps: np.ndarray
    """Predicted HDV speed v̂_k [m/s], (N,)."""
    active: np.ndarray
    """Steps on which the constraint holds (those of the QP's headway row), bool (N,)."""


@dataclass(frozen=True)
class NMPCSolution:
    """The outcome of one IPOPT solve."""

    z: np.ndarray | None
    """The decision vector (the QP's layout), or ``None`` if IPOPT returned nothing usable."""
    status: str
    """IPOPT's return status."""
    iterations: int
    """IPOPT iterations (of the cold retry too, if one was needed)."""
    solve_time_s: float
    """Wall time of the solver calls [s]."""
    cost: float
    """Objective ``½ zᵀPz + qᵀz`` at ``z`` (NaN without a solution)."""
    multipliers: tuple[np.ndarray, np.ndarray] | None = field(default=None, repr=False)
    """IPOPT's multipliers of the variable bounds and the constraints (for a warm start)."""

    @property
    def max_slack_m(self) -> float:
        """Largest slack ε_k of the solution [m] (NaN without one)."""
        if self.z is None:
            return float("nan")
        n = (len(self.z) - 3) // 5
        return float(np.max(self.z[len(self.z) - n :]))


class NMPCReference:
    """Nonlinear MPC (CasADi + IPOPT) with the exact TTC constraint; see the module docstring.

    Parameters
    ----------
    config
        The reference's options and, in ``config.mpc``, the QP planner whose problem it solves.

    Raises
    ------
    ConfigError
        On a bad configuration, or if IPOPT is not available in the installed CasADi.
    """

    name = "nmpc"

    def __init__(self, config: NMPCConfig | None = None) -> None:
        self.config = cfg = config or NMPCConfig()
        if not isinstance(cfg, NMPCConfig):
            raise ConfigError(f"NMPCReference: config must be an NMPCConfig, got {type(cfg).__name__}")
        try:
            import casadi as ca
        except ImportError as exc:  # pragma: no cover - casadi is a dependency
            raise ConfigError(f"NMPCReference needs casadi ({exc})") from exc
        if not ca.has_nlpsol("ipopt"):  # pragma: no cover - the PyPI wheels ship IPOPT
            raise ConfigError("NMPCReference: the installed casadi has no IPOPT plugin")
        # the QP planner supplies the data (it is never asked to solve)
        self.qp = MPCPlanner(cfg.mpc)
        lay = self.layout = self.qp.layout
        n = lay.n_steps
        self._k = np.arange(1, n + 1)
        self._t_rel = self._k * cfg.mpc.dt_s
        a_csr = self.qp.A.tocsr()
        # rows that are bounds on one variable (initial state, state, jerk, slack) become IPOPT's
        # variable bounds; the others (dynamics, headway, linear TTC) stay general constraints
        bound_rows = np.r_[
            np.arange(lay.rows_init.start, lay.rows_init.stop),
            np.arange(lay.rows_state.start, lay.rows_state.stop),
            np.arange(lay.rows_jerk.start, lay.rows_jerk.stop),
            np.arange(lay.rows_eps.start, lay.rows_eps.stop),
        ]
        sub = a_csr[bound_rows]
        if not (np.all(np.diff(sub.indptr) == 1) and np.all(sub.data == 1.0)):
            raise ConfigError("NMPCReference: the QP's bound rows are not unit rows (layout changed?)")
        self._bound_rows = bound_rows
        self._bound_cols = sub.indices.copy()
        if len(np.unique(self._bound_cols)) != len(self._bound_cols):
            raise ConfigError("NMPCReference: two QP bound rows act on the same variable")
        general = [np.arange(lay.rows_dyn.start, lay.rows_dyn.stop)]
        if cfg.headway_row:
            general.append(np.arange(lay.rows_headway.start, lay.rows_headway.stop))
        if lay.with_ttc_row and not cfg.ttc_constraint:
            general.append(np.arange(lay.rows_ttc.start, lay.rows_ttc.stop))
        self._general_rows = np.concatenate(general)
        n_lin = len(self._general_rows)
        self._n_g = n_lin + (n if cfg.ttc_constraint else 0)
        self._ttc_slice = slice(n_lin, self._n_g)

        p_up = self.qp.P
        self._p_full = (p_up + p_up.T - sp.diags(p_up.diagonal())).tocsc()
        z = ca.SX.sym("z", lay.n_var)
        q = ca.SX.sym("q", lay.n_var)
        gap = ca.SX.sym("gap", n)
        v_hat = ca.SX.sym("v_hat", n)
        cost = 0.5 * ca.bilin(_to_casadi(self._p_full), z, z) + ca.dot(q, z)
        g_parts = [ca.mtimes(_to_casadi(a_csr[self._general_rows].tocsc()), z)]
        if cfg.ttc_constraint:
            s_k, v_k, e_k = z[lay.s(self._k)], z[lay.v(self._k)], z[lay.eps(self._k)]
            closing = v_k - v_hat
            smax = 0.5 * (closing + ca.sqrt(closing**2 + cfg.smooth_mps**2))
            g_parts.append(gap - s_k - cfg.mpc.safety.ttc_time_s * smax + e_k)
        self._nlp = nlp = {"x": z, "p": ca.vertcat(q, gap, v_hat), "f": cost, "g": ca.vertcat(*g_parts)}
        base: dict[str, Any] = {
            "print_time": False,
            "error_on_fail": False,
            "ipopt.print_level": 0,
            "ipopt.sb": "yes",
            "ipopt.max_iter": cfg.max_iter,
            "ipopt.tol": cfg.tol,
            "ipopt.acceptable_tol": cfg.acceptable_tol,
            "ipopt.linear_solver": cfg.linear_solver,
        }
        try:
            self._cold = ca.nlpsol("nmpc_cold", "ipopt", nlp, base)
            self._warm = (
                ca.nlpsol(
                    "nmpc_warm",
                    "ipopt",
                    nlp,
                    {
                        **base,
                        "ipopt.warm_start_init_point": "yes",
                        "ipopt.warm_start_bound_push": 1e-6,
                        "ipopt.warm_start_slack_bound_push": 1e-6,
                        "ipopt.warm_start_mult_bound_push": 1e-6,
                        "ipopt.mu_init": 1e-4,
                    },
                )
                if cfg.warm_start
                else None
            )
        except RuntimeError as exc:
            raise ConfigError(f"NMPCReference: IPOPT rejected the options ({exc})") from exc
        self._state: DrivingState | None = None
        self._vehicle_states: dict[int, DrivingState] = {}
        self._last: NMPCSolution | None = None
        self._warned = False
        self.n_fallbacks = 0
        # one trial solve (cruising, no HDV): options IPOPT only checks when it runs (e.g. a linear
        # solver that is not installed) become a ConfigError here instead of a fallback every step
        trial = Observation(t_s=0.0, ego=VehicleState(0.0, cfg.mpc.strategy.v_cruise_mps))
        data = self.qp_data(trial, None)
        status = self.solve(data, self.ttc_data(trial, None, data)).status
        self.reset()
        if status == "Invalid_Option":
            raise ConfigError(
                f"NMPCReference: IPOPT rejected the options at its first solve (linear_solver="
                f"{cfg.linear_solver!r} not available?); 'mumps' ships with casadi"
            )

    # -- data of one step ------------------------------------------------------------------------
    def reset(self) -> None:
        """Start a new episode: from here the reference behaves as a new one.

        The driving state, the warm start, the fallback counter and the warnings issued are
        forgotten.
        """
        self._state = None
        self._vehicle_states = {}
        self._last = None
        self._warned = False
        self.n_fallbacks = 0
        self.qp.reset()

    def qp_data(self, obs: Observation, prediction: Predictions, *, emergency: bool = False) -> QPData:
        """The QP planner's data for this step, with this planner's driving state (its hysteresis)."""
        self.qp._state = self._state
        self.qp._vehicle_states = self._vehicle_states
        return self.qp.qp_data(obs, prediction, emergency=emergency)

    def ttc_data(self, obs: Observation, prediction: Predictions, data: QPData) -> TTCData:
        """Predicted gaps and HDV speeds of the TTC constraint for the step of ``data``.

        The active steps are those of the QP's headway row; the gap is read back from its bound
        (``ŝ − L − m = ub + D_s0 + buffer + room``, :attr:`QPData.headway_room_m`), the HDV speed
        as :meth:`MPCPlanner.qp_data` forms it.
        """
        cfg = self.config.mpc
        lay = self.layout
        ub = data.upper[lay.rows_headway]
        active = ub < _INF_BOUND
        room = data.headway_room_m if data.headway_room_m is not None else 0.0
        gap = np.where(active, ub + cfg.strategy.d_s0_m + cfg.safety.headway_buffer_m + room, 0.0)
        # the speed of the vehicle that decided the state (a scene's critical vehicle; this
        # reference has one TTC row, so other vehicles enter through the headway bound only)
        critical = data.scene.critical if data.scene is not None else None
        if critical is not None and critical.prediction is not None:
            _, v_hat, _ = future_on(critical.prediction, obs.t_s + self._t_rel)
        elif critical is not None:
            v_hat = np.full(lay.n_steps, critical.vehicle.state.v_mps)
        else:
            v_hat = np.zeros(lay.n_steps)  # no headway row is active: the TTC row is not either
        return TTCData(gap_m=gap, v_hdv_mps=np.asarray(v_hat, dtype=float), active=active)

    def ttc_residual(self, z: np.ndarray, ttc: TTCData) -> np.ndarray:
        """``gap_k − T*·max(0, v_k − v̂_k)`` on every step (no slack; ≥ 0 where the constraint holds) [m]."""
        lay = self.layout
        closing = np.maximum(0.0, z[lay.v(self._k)] - ttc.v_hdv_mps)
        return np.asarray(ttc.gap_m - z[lay.s(self._k)] - self.config.mpc.safety.ttc_time_s * closing)

    # -- solving ---------------------------------------------------------------------------------
    def _bounds(self, data: QPData, ttc: TTCData) -> dict[str, np.ndarray]:
        lay = self.layout
        lbx = np.full(lay.n_var, -np.inf)
        ubx = np.full(lay.n_var, np.inf)
        lbx[self._bound_cols] = data.lower[self._bound_rows]
        ubx[self._bound_cols] = data.upper[self._bound_rows]
        lbg = np.full(self._n_g, -np.inf)
        ubg = np.full(self._n_g, np.inf)
        n_lin = self._ttc_slice.start
        lbg[:n_lin] = data.lower[self._general_rows]
        ubg[:n_lin] = data.upper[self._general_rows]
        if self.config.ttc_constraint:
            lbg[self._ttc_slice] = np.where(ttc.active, 0.0, -np.inf)
        for arr in (lbx, ubx, lbg, ubg):
            arr[np.abs(arr) >= _INF_BOUND] = np.copysign(np.inf, arr[np.abs(arr) >= _INF_BOUND])
        return {"lbx": lbx, "ubx": ubx, "lbg": lbg, "ubg": ubg}

    def _initial_guess(self, data: QPData) -> np.ndarray:
        """A cold start: from the measured state, the acceleration goes to 0 within the jerk bounds."""
        lay = self.layout
        n = lay.n_steps
        x = data.lower[lay.rows_init].copy()
        z = np.zeros(lay.n_var)
        j_lo = data.lower[lay.rows_jerk]
        j_hi = data.upper[lay.rows_jerk]
        a_d, b_d = self.qp.a_d, self.qp.b_d[:, 0]
        dt = self.config.mpc.dt_s
        z[:3] = x
        for k in range(n):
            j = float(np.clip(-x[2] / dt, j_lo[k], j_hi[k]))
            x = a_d @ x + b_d * j
            z[lay.j(k)] = j
            z[3 * (k + 1) : 3 * (k + 2)] = x
        return z

    def _with_slack(self, z: np.ndarray, data: QPData, ttc: TTCData) -> np.ndarray:
        """``z`` with each ε_k raised to what its rows need (an interior point for IPOPT's start)."""
        lay = self.layout
        k = self._k
        s, v = z[lay.s(k)], z[lay.v(k)]
        need = np.zeros(lay.n_steps)
        if self.config.headway_row:
            ub = data.upper[lay.rows_headway]
            need = np.where(ub < _INF_BOUND, s + self.config.mpc.strategy.ds_coef_s * v - ub, 0.0)
        if self.config.ttc_constraint:
            need = np.maximum(need, np.where(ttc.active, -self.ttc_residual(z, ttc), 0.0))
        out = z.copy()
        out[lay.eps(k)] = np.maximum(z[lay.eps(k)], np.maximum(need, 0.0) + 1e-2)
        return out

    def _shifted(self, z: np.ndarray, data: QPData) -> np.ndarray:
        """The previous solution one step on (last step repeated), starting at the measured state."""
        lay = self.layout
        n = lay.n_steps
        out = z.copy()
        x = z[: 3 * (n + 1)].reshape(n + 1, 3)
        x_new = np.vstack([x[1:], x[-1:]])
        x_new[:, 0] -= x[1, 0]  # positions are relative to the ADS: the new origin is the old s_1
        out[: 3 * (n + 1)] = x_new.ravel()
        out[:3] = data.lower[lay.rows_init]
        j = z[lay.j(0) : lay.j(0) + n]
        out[lay.j(0) : lay.j(0) + n] = np.r_[j[1:], j[-1:]]
        e = z[lay.slacks]
        out[lay.slacks] = np.r_[e[1:], e[-1:]]
        return out

    def solve(self, data: QPData, ttc: TTCData, *, warm: NMPCSolution | None = None) -> NMPCSolution:
        """Solve the reference problem of one step (see the module docstring).

        Parameters
        ----------
        data
            The QP planner's data of the step (:meth:`qp_data`).
        ttc
            The TTC constraint's data of the step (:meth:`ttc_data`).
        warm
            The solution of the previous step: the solve starts from it shifted by one step (with
            its multipliers), and from a cold start if that fails. ``None``: cold start.
        """
        bounds = self._bounds(data, ttc)
        params = np.concatenate([data.q, ttc.gap_m, ttc.v_hdv_mps])
        t0 = time.perf_counter()
        iters = 0
        status = "not solved"
        attempts: list[tuple[Any, dict[str, np.ndarray]]] = []
        if self._warm is not None and warm is not None and warm.z is not None and warm.multipliers:
            lam_x, lam_g = warm.multipliers
            z0 = self._with_slack(self._shifted(warm.z, data), data, ttc)
            attempts.append((self._warm, {"x0": z0, "lam_x0": lam_x, "lam_g0": lam_g}))
        attempts.append((self._cold, {"x0": self._with_slack(self._initial_guess(data), data, ttc)}))
        for solver, start in attempts:
            try:
                sol = solver(p=params, **bounds, **start)
            except RuntimeError as exc:  # pragma: no cover - error_on_fail is off
                status = f"error: {exc}"
                continue
            stats = solver.stats()
            iters += int(stats.get("iter_count", 0))
            status = str(stats.get("return_status", "unknown"))
            z = np.asarray(sol["x"]).ravel()
            if status in ("Solve_Succeeded", "Solved_To_Acceptable_Level") and self._check(z, data, ttc):
                return NMPCSolution(
                    z=z,
                    status=status,
                    iterations=iters,
                    solve_time_s=time.perf_counter() - t0,
                    cost=float(0.5 * z @ (self._p_full @ z) + data.q @ z),
                    multipliers=(np.asarray(sol["lam_x"]).ravel(), np.asarray(sol["lam_g"]).ravel()),
                )
        return NMPCSolution(
            z=None, status=status, iterations=iters, solve_time_s=time.perf_counter() - t0, cost=float("nan")
        )

    def _check(self, z: np.ndarray, data: QPData, ttc: TTCData) -> bool:
        """The QP planner's constraint check (on the rows this problem has), plus the TTC rows."""
        if not np.all(np.isfinite(z)):
            return False
        lay = self.layout
        upper = data.upper.copy()
        if not self.config.headway_row:
            upper[lay.rows_headway] = BIG
        if lay.with_ttc_row and self.config.ttc_constraint:
            upper[lay.rows_ttc] = BIG
        relaxed = QPData(
            q=data.q, lower=data.lower, upper=upper, situation=data.situation, origin_s_m=data.origin_s_m
        )
        if not self.qp._feasible(z, relaxed):
            return False
        if self.config.ttc_constraint and ttc.active.any():
            eps = z[lay.eps(self._k)]
            smooth_gap = self.config.mpc.safety.ttc_time_s * self.config.smooth_mps
            residual = self.ttc_residual(z, ttc) + eps
            return bool(np.all(residual[ttc.active] >= -(0.05 + smooth_gap)))
        return True

    def _short_of_row(self, sol: NMPCSolution) -> float:
        """How far the plan falls short of the headway row as :attr:`SafetyConfig.braking` judges it.

        ``"as_needed"``: the slack beyond the row's ``∂ v`` term; ``"maximum"``: the slack (NaN
        without a solution).
        """
        mpc = self.config.mpc
        if sol.z is None or mpc.safety.braking != "as_needed":
            return sol.max_slack_m
        lay = self.layout
        short = sol.z[lay.eps(self._k)] - mpc.strategy.ds_coef_s * sol.z[lay.v(self._k)]
        return float(np.max(short))

    def plan(self, observation: Observation, prediction: Predictions) -> PlanResult:
        """Plan one step as :meth:`MPCPlanner.plan` does, with IPOPT on the reference problem.

        The same decision, the same escalation to the maximum-braking bounds when the plan needs more slack
        than :attr:`~mpcmerge.planning.config.SafetyConfig.escalate_slack_m` (or fails) outside RTA, the same
        command ``a_1`` clipped to the actuator limits, the same fallback.
        """
        t0 = time.perf_counter()
        mpc = self.config.mpc
        p = mpc.strategy
        data = self.qp_data(observation, prediction)
        ttc = self.ttc_data(observation, prediction, data)
        sol = self.solve(data, ttc, warm=self._last)
        solve_s, iters = sol.solve_time_s, sol.iterations
        escalated = data.emergency_braking  # escalated before the solve (comfort braking cannot hold)
        needs_slack = self._short_of_row(sol) > mpc.safety.escalate_slack_m and not data.rear_limited
        if (
            not data.max_braking
            and np.isfinite(mpc.safety.escalate_slack_m)
            and (sol.z is None or needs_slack)
        ):
            hard = self.qp_data(observation, prediction, emergency=True)
            ttc_hard = self.ttc_data(observation, prediction, hard)
            sol_hard = self.solve(hard, ttc_hard, warm=self._last)
            solve_s += sol_hard.solve_time_s
            iters += sol_hard.iterations
            if sol_hard.z is not None:
                data, sol, escalated = hard, sol_hard, True
        self._state = data.situation.state
        if data.scene is not None:
            self._vehicle_states = data.scene.vehicle_states
        self._last = sol if sol.z is not None else None
        lay = self.layout
        if sol.z is not None:
            z = sol.z
            lo = data.lower[lay.rows_state.start + 2]
            hi = data.upper[lay.rows_state.start + 2]
            a_cmd = float(np.clip(z[lay.a(1)], max(lo, -p.a_d_mps2), min(hi, p.a_max_mps2)))
            if observation.ego.v_mps <= 0.0 and a_cmd < 0.0:
                a_cmd = 0.0
            status = PlanStatus.OK if sol.status == "Solve_Succeeded" else PlanStatus.INACCURATE
            planned_s = z[lay.s(self._k)] + data.origin_s_m
            planned_v = z[lay.v(self._k)]
        else:
            a_cmd = self.qp.model.fallback_accel(observation)
            status = PlanStatus.FALLBACK
            planned_s = planned_v = np.zeros(0)
            self.n_fallbacks += 1
            if not self._warned:
                warnings.warn(
                    f"NMPC solve failed at t={observation.t_s:.2f} s (IPOPT status {sol.status!r}); "
                    "using the maximum-braking fallback (counted in PlanResult.status; further "
                    "failures are not warned)",
                    SolverFallbackWarning,
                    stacklevel=2,
                )
                self._warned = True
            logger.debug("NMPC fallback at t=%.2f status=%s", observation.t_s, sol.status)
        return PlanResult(
            accel_mps2=a_cmd,
            state=data.situation.state,
            status=status,
            solve_time_s=solve_s,
            step_time_s=time.perf_counter() - t0,
            planned_s_m=planned_s,
            planned_v_mps=planned_v,
            iterations=iters,
            braking_escalated=escalated,
            critical_vehicle_id=data.scene.critical_id if data.scene is not None else None,
            vehicle_states=self._vehicle_states,
            rear_limited=data.rear_limited,
        )


def _to_casadi(mat: sp.spmatrix) -> Any:
    """A scipy sparse matrix as a sparse ``casadi.DM`` (structure kept)."""
    import casadi as ca

    csc = sp.csc_matrix(mat)
    csc.sort_indices()
    sparsity = ca.Sparsity(csc.shape[0], csc.shape[1], csc.indptr.tolist(), csc.indices.tolist())
    return ca.DM(sparsity, csc.data.tolist())
