"""Parameters of the four-state strategy (paper Table 4) and the actuator limits, shared by both planners."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mpcmerge.exceptions import ConfigError

__all__ = ["StrategyParams"]


@dataclass(frozen=True, kw_only=True)
class StrategyParams:
    """Distances, gains and limits of the cruise / follow / RTA / AIA logic (eqs. 13–19).

    The first seven fields are Table 4 of the paper. ``d_s0_m`` and ``a_d_mps2`` are used by the
    paper but not given; the values here are this library's choice (see Notes).

    Notes
    -----
    ``D_s(v) = d_s0 + ds_coef·v`` must stay below ``D_f(v) = d_f0 + gamma·v`` for the follow band
    ``D_s < ΔD < D_c`` to contain its own target ``D_f``: with Table 4 that holds for
    ``v < (d_f0 - d_s0)/(ds_coef - gamma)``, i.e. up to 20 m/s with ``d_s0 = 1 m``. ``a_d = 6 m/s²``
    is a firm but not emergency-stop braking level for a passenger car on dry asphalt (ISO 15622
    lets ACC use at most 3.5 m/s² (comfort); automated emergency braking reaches 8–10 m/s²).
    """

    d_c0_m: float = 30.0
    """D_c0: cruising distance at standstill [m] (Table 4)."""
    d_f0_m: float = 9.0
    """D_f0: following distance at standstill [m] (Table 4)."""
    alpha_s: float = 2.0
    """α: cruising distance per unit speed [s] (eq. 13, Table 4)."""
    ds_coef_s: float = 0.7
    """∂: safety distance per unit speed [s] (eq. 15, Table 4)."""
    delta_per_s: float = 0.4
    """δ: gain of the following law on the distance error [1/s] (eq. 17, Table 4)."""
    gamma_s: float = 0.3
    """γ: following distance per unit speed [s] (eq. 16, Table 4)."""
    v_cruise_mps: float = 13.72
    """v_C, the cruising speed; the paper's v_ADS(t0) = 13.72 m/s (Table 4)."""
    d_s0_m: float = 1.0
    """D_s0: safety distance at standstill [m] (not given in the paper)."""
    a_d_mps2: float = 6.0
    """a_d: maximum deceleration of real-time avoidance [m/s^2] (not given in the paper)."""
    a_comfort_mps2: float = 3.0
    """Largest deceleration outside RTA [m/s^2]."""
    a_max_mps2: float = 2.0
    """Largest acceleration [m/s^2]."""
    jerk_max_mps3: float = 2.5
    """Largest jerk, and largest comfort jerk magnitude when braking [m/s^3]."""
    jerk_emergency_mps3: float = 15.0
    """Largest braking jerk magnitude in RTA and in the fallback [m/s^3]."""
    v_max_mps: float = 33.0
    """Speed limit of the ADS [m/s]."""
    prediction_horizon_s: float = 10.0
    """t_p: how far ahead a predicted merge triggers AIA [s] (the paper's best: 10 s)."""
    speed_gain_per_s: float = 1.0
    """Gain of the rule planner's speed-tracking law a = k (v_ref - v) [1/s]."""
    merge_probability_threshold: float = 0.3
    """p*: with a forecast that carries a merge probability (``Prediction.p_merge``), the vehicle
    counts as entering the lane at the first step where that probability reaches p*, if this is
    earlier than where its mean trajectory enters (:func:`~mpcmerge.planning.situation.merge_index`).
    Below one half because a missed merge costs a collision and a false alarm a gentle braking;
    forecasts without ``p_merge`` are unaffected."""
    a_advance_mps2: float = 4.5
    """Largest deceleration for a vehicle that is not in the lane yet [m/s^2]: the MPC's avoidance
    in advance with braking as needed (:attr:`~mpcmerge.planning.config.SafetyConfig.braking`) brakes
    harder than comfort for a forecast entry up to this (clipped into ``[a_comfort, a_d]``), and up
    to ``a_d`` only for a vehicle in the lane. A forecast entry is uncertain; a merger that accepts
    a gap expects the follower's normal braking (SUMO's lane-change model checks a follower against
    its ``decel``, 4.5 m/s² for a passenger car); if it enters closer, it is in the lane and
    real-time avoidance has ``a_d``."""

    def __post_init__(self) -> None:
        for name, value in vars(self).items():
            if not np.isfinite(value) or value < 0:
                raise ConfigError(f"StrategyParams.{name} must be a finite number >= 0, got {value!r}")
        for name in (
            "a_d_mps2",
            "a_comfort_mps2",
            "jerk_max_mps3",
            "jerk_emergency_mps3",
            "prediction_horizon_s",
        ):
            if getattr(self, name) <= 0:
                raise ConfigError(f"StrategyParams.{name} must be > 0, got {getattr(self, name)!r}")
        if self.merge_probability_threshold > 1:
            raise ConfigError(
                f"StrategyParams.merge_probability_threshold must be in [0, 1], got "
                f"{self.merge_probability_threshold!r}"
            )
        if self.a_comfort_mps2 > self.a_d_mps2:
            raise ConfigError(
                f"StrategyParams.a_comfort_mps2 ({self.a_comfort_mps2}) must not exceed "
                f"a_d_mps2 ({self.a_d_mps2})"
            )

    @property
    def a_advance_limit_mps2(self) -> float:
        """:attr:`a_advance_mps2` clipped into ``[a_comfort_mps2, a_d_mps2]``."""
        return min(max(self.a_advance_mps2, self.a_comfort_mps2), self.a_d_mps2)

    def d_c(self, v_mps: float) -> float:
        """Cruising distance D_C = D_c0 + α v (eq. 13) [m]."""
        return self.d_c0_m + self.alpha_s * v_mps

    def d_s(self, v_mps: float) -> float:
        """Safety distance D_S = D_s0 + ∂ v (eq. 15) [m]."""
        return self.d_s0_m + self.ds_coef_s * v_mps

    def d_f(self, v_mps: float) -> float:
        """Following distance D_f = D_f0 + γ v (eq. 16) [m]."""
        return self.d_f0_m + self.gamma_s * v_mps
