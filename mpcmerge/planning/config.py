"""The MPC's configuration: four frozen groups (solver, real time, merge decision, safety).

:class:`MPCConfig` holds the horizon, the strategy's distances and limits, the cost weights and
one group of each kind; ``MPCConfig(solver=SolverConfig(eps_abs=1e-4))`` sets a field of a group.
The flat keywords of earlier releases (``MPCConfig(eps_abs=1e-4)``) and the flat attributes
(``config.eps_abs``) still work for this release, with a :class:`DeprecationWarning` naming the
new place. The switches that existed for one incident each (``monotone_margins``,
``braking_leaders``, ``go_first``, ``rear_guard``, ``shift_warm_start``) are no longer switches:
what they turned on is the MPC's model (:mod:`mpcmerge.planning.decision`); passing the value they
had by default warns, any other value is refused.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field, fields, replace
from typing import Any

import numpy as np

from mpcmerge.exceptions import ConfigError
from mpcmerge.planning.params import StrategyParams
from mpcmerge.planning.qp import QPWeights

__all__ = [
    "BRAKING_LAWS",
    "DecisionConfig",
    "MPCConfig",
    "RealTimeConfig",
    "SafetyConfig",
    "SolverConfig",
]

BRAKING_LAWS = ("as_needed", "maximum")
"""The values of :attr:`SafetyConfig.braking`."""


def _positive(owner: str, name: str, value: Any) -> None:
    if not isinstance(value, int | float) or not np.isfinite(value) or value <= 0:
        raise ConfigError(f"{owner}.{name} must be a positive finite number, got {value!r}")


def _count(owner: str, name: str, value: Any, least: int) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or value < least:
        raise ConfigError(f"{owner}.{name} must be an integer >= {least}, got {value!r}")


@dataclass(frozen=True, kw_only=True)
class SolverConfig:
    """The QP solver: which one, its tolerances and iteration budgets, its warm start."""

    backend: str = "osqp"
    """``"osqp"`` (set up once, update and warm-start) or a solver name of qpsolvers (the problem is
    solved anew each step; for comparisons)."""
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
    planner's own constraint check (status INACCURATE); otherwise it is refined. With a deadline
    and the bounded solver (:class:`RealTimeConfig`) the budget is
    :attr:`RealTimeConfig.osqp_budget_iter` instead."""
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
    """Warm-start each step from the previous step's primal and dual solution, shifted forward by
    the steps elapsed (the plan's tail extended at constant speed, stations re-expressed from the
    new origin) when the observation time advanced by a whole number of QP steps (1 … N−1) since
    the last solved step, else unshifted; after :meth:`~mpcmerge.planning.mpc.MPCPlanner.reset`
    the solve starts from OSQP's own iterate. The shift cut the mean OSQP iterations per step of
    the 1329 recorded 20-vehicle scene steps of ``benchmarks/bench_scene.py`` from 118 to 65.
    ``False``: OSQP's own iterate every step (a comparison)."""

    def __post_init__(self) -> None:
        for name in ("eps_abs", "eps_rel", "refine_eps"):
            _positive("SolverConfig", name, getattr(self, name))
        for name in ("max_iter", "refine_max_iter"):
            _count("SolverConfig", name, getattr(self, name), 1)
        for name in ("check_termination", "adaptive_rho_interval"):
            _count("SolverConfig", name, getattr(self, name), 0)


@dataclass(frozen=True, kw_only=True)
class RealTimeConfig:
    """The step's deadline and what meets it: OSQP's share, the bounded solver, the budgets."""

    deadline_ms: float | None = 10.0
    """Wall-time bound of one :meth:`~mpcmerge.planning.mpc.MPCPlanner.plan` step [ms]
    (docs/planning.md, "A step that finishes in time"). OSQP gets :attr:`osqp_share` of what is
    left after the data are assembled (its ``time_limit``); the refinement and the escalated solve
    only what is left then. A step that starts cold (after a reset, a jump in time, or a failed
    step) goes to the :attr:`bounded_solver` at once; so does a warm step whose OSQP solve did not
    finish in its share. Without a checked solution in time the command comes from the last plan
    shifted, if it still keeps this step's bounds, else from braking at comfort or, when nothing
    else keeps the headway, at maximum (``PlanResult.fallback``). ``None``: no deadline (OSQP's
    iteration budgets alone)."""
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
    """A step without a safe plan (:attr:`~mpcmerge.planning.decision.QPData.no_safe_plan`) is
    recognised before solving either way, and goes straight to the bounded solver (OSQP needed
    thousands of iterations on these QPs). ``True``: no solve at all; the braking path is the
    plan and its first acceleration the command (``PlanResult.emergency``). Off by default: on
    the closed-loop emergencies of seed 42 the QP's optimum (Clarabel) brakes less than the path
    on the first step (by 0.25 m/s² at the median, up to 1.75), its jerk and acceleration costs
    traded against slack the path cannot remove anyway."""

    @property
    def clocked(self) -> bool:
        """Whether the step watches the clock (a deadline and :attr:`wall_clock_guard`)."""
        return self.deadline_ms is not None and self.wall_clock_guard

    def __post_init__(self) -> None:
        if self.deadline_ms is not None:
            _positive("RealTimeConfig", "deadline_ms", self.deadline_ms)
        if not (isinstance(self.osqp_share, int | float) and 0 < self.osqp_share <= 1):
            raise ConfigError(f"RealTimeConfig.osqp_share must be in (0, 1], got {self.osqp_share!r}")
        if self.bounded_solver not in (None, "piqp"):
            raise ConfigError(
                f"RealTimeConfig.bounded_solver must be 'piqp' or None, got {self.bounded_solver!r}"
            )
        _count("RealTimeConfig", "osqp_budget_iter", self.osqp_budget_iter, 1)
        _count("RealTimeConfig", "bounded_max_iter", self.bounded_max_iter, 1)
        _positive("RealTimeConfig", "bounded_eps", self.bounded_eps)


@dataclass(frozen=True, kw_only=True)
class DecisionConfig:
    """The merge decision: when a merger is a conflict, and the references the plan follows."""

    conflict_probability: float = 0.2
    """AIA for a vehicle outside the lane whose forecast carries a merge probability when the
    probability that it enters while the ADS, keeping its speed, would be within ``D_S`` of it
    (``D_C`` in AIA) plus the distance to come down to its speed reaches this, summed over the
    entry times within t_p (:func:`~mpcmerge.planning.situation.conflict_entry`). 0.2 rather than
    0.1: both gave no two-body collision on seed 42, and 0.1 jammed the co-simulation (yielding to
    drivers who did not go). The rule planner keeps the paper's first step with
    ``p_merge ≥ p*``."""
    yield_gap_m: float = 4.0
    """The standstill distance a merger accepts in front of its new follower [m]: the headway row
    toward a vehicle in AIA keeps ``D_s0 + buffer + ∂ v̂`` (``v̂`` its forecast speed) at least
    this large, and a merge whose predicted gap is below ``yield_gap − ∂ v̂`` is a conflict. A
    driver who merges from a standstill or a crawl needs a gap it accepts (SUMO's lane changer
    wants at least the follower's ``minGap``, 1.0–3.5 m in the data set's two populations): an
    ADS 1.5 m behind a driver waiting at the end of the acceleration lane waited for it while it
    waited for the ADS (docs/cosim.md, "The jam is a standoff"). A vehicle merging at
    ``v̂ ≥ (yield_gap − D_s0 − buffer) / ∂`` (3.6 m/s by default) is unaffected, and so are the
    vehicles in the ADS's lane."""
    keep_to_cruise: bool = True
    """In every state the references follow the binding vehicle, capped at CRUISE's (speed to the
    cruise speed: v_C, or the lane's limit where the road gives a lower one,
    :func:`~mpcmerge.planning.scene.cruise_speed_mps`). ``False``: the follow references alone,
    the paper's follow law (eq. 17, no cap; :meth:`MPCConfig.paper`)."""
    cruise_time_constant_s: float = 3.0
    """Time constant of the speed reference towards v_C in CRUISE [s]."""

    def __post_init__(self) -> None:
        if self.conflict_probability is None:
            raise ConfigError(
                "DecisionConfig.conflict_probability=None (the p* rule) is no longer an option of "
                "the MPC: it weighs the conflict probability (the rule planner keeps the p* rule)"
            )
        if not (isinstance(self.conflict_probability, int | float) and 0 < self.conflict_probability <= 1):
            raise ConfigError(
                f"DecisionConfig.conflict_probability must be in (0, 1], got {self.conflict_probability!r}"
            )
        if not isinstance(self.yield_gap_m, int | float) or not (
            np.isfinite(self.yield_gap_m) and self.yield_gap_m >= 0
        ):
            raise ConfigError(
                f"DecisionConfig.yield_gap_m must be a finite number >= 0, got {self.yield_gap_m!r}"
            )
        _positive("DecisionConfig", "cruise_time_constant_s", self.cruise_time_constant_s)


@dataclass(frozen=True, kw_only=True)
class SafetyConfig:
    """The safe distance and how hard the plan may brake to keep it."""

    use_margins: bool = True
    """Tighten the headway constraint by the prediction's ``s_margin_m`` (its error quantile)."""
    headway_buffer_m: float = 0.5
    """Extra distance on the headway row [m], so that solver tolerance never puts the planned gap
    just inside D_S (which the state logic would read as RTA)."""
    braking: str = "as_needed"
    """How hard RTA and an escalation brake (:data:`BRAKING_LAWS`). ``"as_needed"``: the least
    deceleration, in steps of 0.5 m/s² from the comfort limit up to the step's limit, whose jerk-limited
    braking path (the QP's own model) keeps the ADS behind every bound of the headway row taken without its
    ``∂ v`` term, that is at least the standstill distance behind each forecast
    (:meth:`~mpcmerge.planning.decision.DecisionModel.needed_braking`); a plan inside D_S but clear of that
    brakes at the comfort limits and uses the soft row's slack. ``"maximum"``: the paper's RTA, ``a_d``
    whenever the state is RTA or comfort braking cannot keep the whole headway row (D_S)
    (:meth:`MPCConfig.paper`)."""
    escalate_slack_m: float = 0.5
    """When the plan at comfort braking (CRUISE, FOLLOW, AIA) violates the headway row by more than
    this anywhere on the horizon (its slack), or that solve fails, the step is solved again with
    the bounds of harder braking: a conflict predicted in advance that comfort braking cannot
    resolve gets hard braking now, not at the merge [m]. ``inf``: never."""
    rear_ttc_s: float = 3.0
    """A follower is close when its time to collision with the ADS is below this [s] (or its gap
    below its own D_S): then braking harder than comfort is used only if braking at the comfort
    limits would run into a vehicle ahead (``PlanResult.rear_limited``)."""
    ttc_row: bool = False
    """Add the linear TTC row ``s + T* v ≤ ŝ_HDV − L + T* v̂_HDV`` (soft, with the same slack)."""
    ttc_time_s: float = 3.0
    """T* of the TTC row [s]."""

    def __post_init__(self) -> None:
        if self.braking not in BRAKING_LAWS:
            raise ConfigError(f"SafetyConfig.braking must be one of {BRAKING_LAWS}, got {self.braking!r}")
        _positive("SafetyConfig", "rear_ttc_s", self.rear_ttc_s)
        _positive("SafetyConfig", "ttc_time_s", self.ttc_time_s)
        if not isinstance(self.headway_buffer_m, int | float) or not (
            np.isfinite(self.headway_buffer_m) and self.headway_buffer_m >= 0
        ):
            raise ConfigError(
                f"SafetyConfig.headway_buffer_m must be a finite number >= 0, got {self.headway_buffer_m!r}"
            )
        if not isinstance(self.escalate_slack_m, int | float) or not self.escalate_slack_m >= 0:
            raise ConfigError(
                f"SafetyConfig.escalate_slack_m must be >= 0 (or inf), got {self.escalate_slack_m!r}"
            )


GROUPS: dict[str, type] = {
    "solver": SolverConfig,
    "realtime": RealTimeConfig,
    "decision": DecisionConfig,
    "safety": SafetyConfig,
}
"""The groups of :class:`MPCConfig` by field name."""
FLAT: dict[str, str] = {f.name: group for group, cls in GROUPS.items() for f in fields(cls)}
"""The flat keywords of earlier releases and the group each now lives in."""
RETIRED: dict[str, bool] = {
    "monotone_margins": True,
    "braking_leaders": True,
    "go_first": True,
    "rear_guard": True,
    "shift_warm_start": True,
}
"""Switches that are gone and the value they had (what the model now always does)."""
_RETIRED_WHAT = {
    "monotone_margins": "a forecast's lower bound never falls behind where the vehicle was",
    "braking_leaders": "a braking leader is taken to keep braking until it stops",
    "go_first": "a merge the ADS cannot yield to is left to the merger",
    "rear_guard": "a close follower keeps the braking at comfort unless that runs into a vehicle ahead",
    "shift_warm_start": "the warm start is shifted by the steps elapsed (SolverConfig.warm_start)",
}


def retired_keyword(name: str, value: Any, where: str = "MPCConfig", stacklevel: int = 4) -> None:
    """A retired switch passed as a keyword: its old default warns, any other value is refused.

    Raises
    ------
    ConfigError
        ``value`` is not what the model now always does (:data:`RETIRED`).
    """
    if value != RETIRED[name]:
        raise ConfigError(
            f"{where}({name}=...) is no longer a switch ({_RETIRED_WHAT[name]}, always): "
            f"{name}={value!r} cannot be set"
        )
    warnings.warn(
        f"{where}({name}=...) is no longer a switch ({_RETIRED_WHAT[name]}, always); the keyword is "
        "ignored and will be removed",
        DeprecationWarning,
        stacklevel=stacklevel,
    )


@dataclass(frozen=True, init=False)
class MPCConfig:
    """Configuration of :class:`~mpcmerge.planning.mpc.MPCPlanner`.

    ``MPCConfig(horizon_steps=50, solver=SolverConfig(eps_abs=1e-4),
    realtime=RealTimeConfig(deadline_ms=None))``. A flat keyword of earlier releases
    (``MPCConfig(deadline_ms=None)``) is put into its group with a :class:`DeprecationWarning`;
    :func:`dataclasses.replace` takes them too.
    """

    horizon_steps: int = 100
    """N, the number of steps of the horizon."""
    dt_s: float = 0.1
    """Step of the horizon and the control interval [s]."""
    strategy: StrategyParams = field(default_factory=StrategyParams)
    """The four-state logic's distances and the actuator limits (shared with the rule planner)."""
    weights: QPWeights = field(default_factory=QPWeights)
    """Cost weights."""
    solver: SolverConfig = field(default_factory=SolverConfig)
    """The QP solver."""
    realtime: RealTimeConfig = field(default_factory=RealTimeConfig)
    """The step's deadline."""
    decision: DecisionConfig = field(default_factory=DecisionConfig)
    """The merge decision."""
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    """The safe distance and the braking."""

    def __init__(
        self,
        *,
        horizon_steps: int = 100,
        dt_s: float = 0.1,
        strategy: StrategyParams | None = None,
        weights: QPWeights | None = None,
        solver: SolverConfig | None = None,
        realtime: RealTimeConfig | None = None,
        decision: DecisionConfig | None = None,
        safety: SafetyConfig | None = None,
        **flat: Any,
    ) -> None:
        groups: dict[str, Any] = {
            "solver": solver if solver is not None else SolverConfig(),
            "realtime": realtime if realtime is not None else RealTimeConfig(),
            "decision": decision if decision is not None else DecisionConfig(),
            "safety": safety if safety is not None else SafetyConfig(),
        }
        for name, cls in GROUPS.items():
            if not isinstance(groups[name], cls):
                raise ConfigError(f"MPCConfig.{name} must be a {cls.__name__}, got {groups[name]!r}")
        moved: dict[str, dict[str, Any]] = {}
        for key, value in flat.items():
            if key == "aia_cruise_cap":
                if value is None:
                    continue
                warnings.warn(
                    "MPCConfig.aia_cruise_cap is deprecated and will be removed: the references keep to "
                    "the cruise speed in every state; use "
                    "MPCConfig(decision=DecisionConfig(keep_to_cruise=...))",
                    DeprecationWarning,
                    stacklevel=2,
                )
                moved.setdefault("decision", {})["keep_to_cruise"] = bool(value)
            elif key in RETIRED:
                retired_keyword(key, value, stacklevel=3)
            elif key in FLAT:
                group = FLAT[key]
                warnings.warn(
                    f"MPCConfig({key}=...) is deprecated and will be removed: use "
                    f"MPCConfig({group}={GROUPS[group].__name__}({key}=...))",
                    DeprecationWarning,
                    stacklevel=2,
                )
                moved.setdefault(group, {})[key] = value
            else:
                raise TypeError(f"MPCConfig() got an unexpected keyword argument {key!r}")
        for group, values in moved.items():
            groups[group] = replace(groups[group], **values)
        set_ = object.__setattr__
        set_(self, "horizon_steps", horizon_steps)
        set_(self, "dt_s", dt_s)
        set_(self, "strategy", strategy if strategy is not None else StrategyParams())
        set_(self, "weights", weights if weights is not None else QPWeights())
        for name, value in groups.items():
            set_(self, name, value)
        self.__post_init__()

    @classmethod
    def paper(cls, **overrides: Any) -> MPCConfig:
        """The preset of the paper's protocol (the two-body replay's Table 3 and Scenarios 1–4).

        The paper's laws where ours differ: RTA and escalations brake at ``a_d``
        (``SafetyConfig(braking="maximum")``) and the follow references are not capped at the
        cruise speed (``DecisionConfig(keep_to_cruise=False)``, the paper's eq. 17). Every other
        field is the default; ``overrides`` set any field (a group given whole replaces the
        preset's).
        """
        fields_: dict[str, Any] = {
            "safety": SafetyConfig(braking="maximum"),
            "decision": DecisionConfig(keep_to_cruise=False),
        }
        fields_.update(overrides)
        return cls(**fields_)

    @property
    def clocked(self) -> bool:
        """Whether the step watches the clock (:attr:`RealTimeConfig.clocked`)."""
        return self.realtime.clocked

    def __post_init__(self) -> None:
        _count("MPCConfig", "horizon_steps", self.horizon_steps, 2)
        _positive("MPCConfig", "dt_s", self.dt_s)
        if self.weights.w_e2 > 1e2:
            raise ConfigError(
                f"MPCConfig.weights.w_e2={self.weights.w_e2} > 1e2 makes OSQP hit its iteration limit; "
                "use <= 1e2"
            )


def _flat_property(name: str, group: str) -> property:
    def get(self: MPCConfig) -> Any:
        warnings.warn(
            f"MPCConfig.{name} is deprecated and will be removed: use MPCConfig.{group}.{name}",
            DeprecationWarning,
            stacklevel=2,
        )
        return getattr(getattr(self, group), name)

    get.__doc__ = f"Deprecated: :attr:`{GROUPS[group].__name__}.{name}` (``config.{group}.{name}``)."
    return property(get)


def _retired_property(name: str) -> property:
    def get(self: MPCConfig) -> Any:
        warnings.warn(
            f"MPCConfig.{name} is no longer a switch ({_RETIRED_WHAT[name]}, always)",
            DeprecationWarning,
            stacklevel=2,
        )
        return RETIRED[name]

    get.__doc__ = f"Deprecated, always ``{RETIRED[name]}``: {_RETIRED_WHAT[name]}."
    return property(get)


# the flat attributes of earlier releases, read-only and warning (not seen by the type checker, so
# that the package itself cannot use them)
for _name, _group in FLAT.items():
    setattr(MPCConfig, _name, _flat_property(_name, _group))
for _name in RETIRED:
    setattr(MPCConfig, _name, _retired_property(_name))
del _name, _group
