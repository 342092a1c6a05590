"""Planners by name: the one place where a name and its options become a planner.

The closed loops, the evaluation grid, the sweep, the demo and the co-simulation all build their
planners here, so a planner added here is available to every one of them.
"""

from __future__ import annotations

import dataclasses

from mpcmerge.exceptions import ConfigError
from mpcmerge.planning.base import Planner
from mpcmerge.planning.config import RealTimeConfig, retired_keyword
from mpcmerge.planning.mpc import MPCConfig, MPCPlanner
from mpcmerge.planning.params import StrategyParams
from mpcmerge.planning.rule import RuleBasedPlanner

__all__ = ["DEFAULT_HORIZON_S", "DEFAULT_PLANNERS", "PLANNERS", "make_planner"]

PLANNERS = ("rule", "mpc", "cmpc", "idm")
"""Planner names: the paper's rule planner, the MPC, the contingency MPC and the IDM baseline
(:class:`~mpcmerge.planning.idm.IDMPlanner`)."""
DEFAULT_PLANNERS = ("rule", "mpc")
"""The planners a command runs when none are named: the contingency MPC is asked for by name
(``--planners rule mpc cmpc``); with a forecast without modes it plans as the MPC."""
DEFAULT_HORIZON_S = 10.0
"""The default t_p (the paper's best, :class:`StrategyParams`' default) [s]."""


def make_planner(
    name: str,
    horizon_s: float = DEFAULT_HORIZON_S,
    dt_s: float = 0.1,
    *,
    rear_guard: bool | None = None,
    wall_clock_guard: bool = False,
    v_cruise_mps: float | None = None,
    paper: bool = False,
) -> Planner:
    """A fresh planner with ``StrategyParams(prediction_horizon_s=horizon_s)``.

    Parameters
    ----------
    name
        ``"rule"``, ``"mpc"``, ``"cmpc"`` or ``"idm"`` (:data:`PLANNERS`; ``"cmpc"``: the
        contingency MPC, :class:`~mpcmerge.planning.contingency.ContingencyMPCPlanner` with its
        default :class:`~mpcmerge.planning.branches.ContingencyConfig`; ``"idm"``: the IDM baseline,
        :class:`~mpcmerge.planning.idm.IDMPlanner` with the published parameters).
    horizon_s
        t_p, how far ahead a predicted merge triggers AIA [s]. For the MPC its QP horizon stays at
        :class:`MPCConfig`'s default.
    dt_s
        Control interval [s].
    rear_guard
        Deprecated: no longer a switch (the MPC's close-follower rule,
        :mod:`mpcmerge.planning.decision`, always holds); ``True`` warns, ``False`` is refused.
    wall_clock_guard
        :attr:`~mpcmerge.planning.config.RealTimeConfig.wall_clock_guard`. Off here: the closed loops decide
        by the MPC's iteration budgets alone, so that their runs repeat exactly whatever the machine's load
        (the step times are measured all the same).
    v_cruise_mps
        The cruise speed ``v_C`` (``None``: :class:`StrategyParams`' default, the paper's 13.72 m/s).
    paper
        The paper's laws, for its protocol (the two-body replay's Table 3): the rule planner
        uncapped (``keep_to_cruise=False``; eq. 17 follows a departing leader beyond v_C), the
        MPCs on :meth:`MPCConfig.paper` (RTA at ``a_d``, uncapped references). IDM has no preset.

    Raises
    ------
    ConfigError
        For an unknown name (the message lists the known ones).
    """
    if rear_guard is not None:
        retired_keyword("rear_guard", rear_guard, "make_planner", stacklevel=3)
    params = StrategyParams(prediction_horizon_s=float(horizon_s))
    if v_cruise_mps is not None:
        params = dataclasses.replace(params, v_cruise_mps=float(v_cruise_mps))
    if name == "rule":
        return RuleBasedPlanner(params, dt_s=dt_s, keep_to_cruise=not paper)
    preset = MPCConfig.paper if paper else MPCConfig
    config = preset(strategy=params, dt_s=dt_s, realtime=RealTimeConfig(wall_clock_guard=wall_clock_guard))
    if name == "mpc":
        return MPCPlanner(config)
    if name == "cmpc":
        from mpcmerge.planning.contingency import ContingencyMPCPlanner

        return ContingencyMPCPlanner(config)
    if name == "idm":
        from mpcmerge.planning.idm import IDMPlanner

        return IDMPlanner(params, dt_s=dt_s)
    raise ConfigError(f"unknown planner {name!r}; expected one of {PLANNERS}")
