"""The paper's four-state rule-based planner (eqs. 13–19) with a speed-tracking law."""

from __future__ import annotations

import time

import numpy as np

from mpcmerge.planning.base import (
    DrivingState,
    Observation,
    PlanResult,
    PlanStatus,
    Predictions,
    SurroundingVehicle,
)
from mpcmerge.planning.params import StrategyParams
from mpcmerge.planning.scene import (
    Scene,
    assess_scene,
    checked_once,
    cruise_speed_mps,
    future_on,
    predictions_by_id,
)
from mpcmerge.planning.situation import Situation
from mpcmerge.prediction.base import Prediction

__all__ = ["RuleBasedPlanner"]


class RuleBasedPlanner:
    """Reference velocity from the four driving states, acceleration from a speed-tracking law.

    Parameters
    ----------
    params
        Strategy parameters (Table 4 and the choices of :class:`StrategyParams`).
    dt_s
        Control interval [s]; the jerk limits act over it.
    keep_to_cruise
        The reference never exceeds the cruise speed (``v_C``, or the lane's limit where the road
        gives a lower one, :func:`~mpcmerge.planning.scene.cruise_speed_mps`), in every state. With
        the library defaults the follow law alone followed a departing leader up to 21 m/s
        (v_C 13.72) and then braked at 3 m/s² for a second with nothing within 150 m. ``False``:
        the paper's laws uncapped (eq. 17 has no cap; the stored golden sequences were made so).

    Notes
    -----
    Reference velocity ``v_ref`` per state:

    * CRUISE: ``v_C`` (eq. 14).
    * FOLLOW: ``v_HDV + δ (ΔD − D_f)`` (eq. 17).
    * RTA: ``v_0,RTA − a_d (t − t_0,RTA)`` (eq. 18), from the speed at RTA entry.
    * AIA: the constant speed that closes the distance error (eq. 19):
      ``∫ (v_HDV − v_ADS) dt = D_f − D_0`` over ``[t, t + T]`` gives
      ``v_ADS = mean(v̂_HDV) − (D_f − D_0)/T``, evaluated every step on the latest prediction
      (``D_0`` the current distance). The paper integrates over the prediction horizon t_p; we
      integrate up to the predicted merge, ``T = min(t_p, max(t_merge − t, 1 s))``, so that the
      distance is reached when the HDV arrives rather than t_p later.

    With ``keep_to_cruise`` every reference is capped at the cruise speed. The command is
    ``a = k (v_ref − v)``, limited to ``[−a_d, a_max]`` in RTA and
    ``[−a_comfort, a_max]`` otherwise, and to the jerk limits over one interval.

    **Scenes** (:mod:`mpcmerge.planning.scene`): the state is the scene's (the most severe over
    leaders and mergers), and ``v_ref`` is the lowest of the references of the vehicles whose own
    state is not CRUISE (each by its own state's law; RTA's ramp starts when the scene enters RTA).
    The law is the paper's: it does not look at the follower.

    **Inputs** (:func:`~mpcmerge.planning.scene.check_observation`,
    :func:`~mpcmerge.planning.scene.predictions_by_id`, as the MPC): a stale, misaligned or
    unknown vehicle's forecast, or a speed out of range, raises
    :class:`~mpcmerge.exceptions.ConfigError`; an ego acceleration ``a_0`` outside
    ``[−a_d, a_max]`` is clamped into it (``PlanResult.ego_accel_clamped``, one
    :class:`~mpcmerge.planning.base.ClampedInputWarning` per planner). The command always lies
    in ``[−a_d, a_max]``; the jerk limits hold relative to the (clamped) ``a_0`` unless the
    state's acceleration band excludes ``a_0 ± jerk·dt`` (the band wins: entering CRUISE from
    RTA's braking, the command steps up to ``−a_comfort``), and at standstill (``v <= 0``) a
    negative command is 0.
    """

    name = "rule"

    def __init__(
        self, params: StrategyParams | None = None, *, dt_s: float = 0.1, keep_to_cruise: bool = True
    ) -> None:
        self.params = params or StrategyParams()
        self.dt_s = float(dt_s)
        self.keep_to_cruise = bool(keep_to_cruise)
        self._state: DrivingState | None = None
        self._vehicle_states: dict[int, DrivingState] = {}
        self._rta_start: tuple[float, float] | None = None  # (t0, v0)
        self._clamp_warned = False

    def reset(self) -> None:
        """Start a new episode: from here the planner behaves exactly as a new one.

        The driving states, the RTA start and the warnings issued are forgotten.
        """
        self._state = None
        self._vehicle_states = {}
        self._rta_start = None
        self._clamp_warned = False

    def reference_speed(
        self,
        obs: Observation,
        prediction: Prediction | None,
        sit: Situation,
        vehicle: SurroundingVehicle | None = None,
    ) -> float:
        """The reference velocity v_ADS(t) of a driving state [m/s].

        ``sit`` is the decision for ``vehicle`` (default ``obs.others[0]``), ``prediction`` its
        forecast.
        """
        p = self.params
        v = obs.ego.v_mps
        hdv = obs.hdv if vehicle is None else vehicle
        if sit.state is DrivingState.CRUISE or hdv is None:
            return cruise_speed_mps(obs, p) if self.keep_to_cruise else p.v_cruise_mps
        if sit.state is DrivingState.FOLLOW:
            return hdv.state.v_mps + p.delta_per_s * (sit.gap_m - p.d_f(v))
        if sit.state is DrivingState.RTA:
            if self._rta_start is None:
                self._rta_start = (obs.t_s, v)
            t0, v0 = self._rta_start
            return max(0.0, v0 - p.a_d_mps2 * (obs.t_s - t0))
        # AIA, eq. 19, over the time left until the predicted merge (at least one second)
        horizon = min(p.prediction_horizon_s, max(sit.t_merge_s - obs.t_s, 1.0))
        if prediction is not None:
            grid = obs.t_s + np.linspace(0.0, horizon, 51)
            _, v_hat, _ = future_on(prediction, grid)
            mean_v = float(np.mean(v_hat))
        else:  # pragma: no cover - AIA needs a prediction
            mean_v = hdv.state.v_mps
        return mean_v - (p.d_f(v) - sit.gap_m) / horizon

    def scene_reference_speed(self, obs: Observation, scene: Scene) -> float:
        """The most restrictive reference of a scene [m/s].

        The lowest over the vehicles whose own state is not CRUISE (the cruise speed when there
        is none), at most the cruise speed with ``keep_to_cruise``.
        """
        active = scene.active
        cruise = cruise_speed_mps(obs, self.params) if self.keep_to_cruise else self.params.v_cruise_mps
        if not active:
            return cruise
        v_ref = min(self.reference_speed(obs, sv.prediction, sv.situation, sv.vehicle) for sv in active)
        return min(v_ref, cruise) if self.keep_to_cruise else v_ref

    def plan(self, observation: Observation, prediction: Predictions) -> PlanResult:
        """Plan one step (see the class notes).

        ``prediction``: a mapping vehicle id → forecast, one forecast (for
        ``observation.others[0]``) or ``None``.

        Raises
        ------
        ConfigError
            On a bad forecast (an unknown vehicle id, a stale, misaligned or empty forecast) or a
            speed out of range (the class notes, "Inputs").
        """
        t0 = time.perf_counter()
        p = self.params
        observation, clamped, self._clamp_warned = checked_once(
            observation, p, "RuleBasedPlanner", self._clamp_warned
        )
        scene = assess_scene(observation, predictions_by_id(observation, prediction), p, self._vehicle_states)
        sit = scene.situation
        if sit.state is not DrivingState.RTA:
            self._rta_start = None
        v_ref = self.scene_reference_speed(observation, scene)
        self._state = sit.state
        self._vehicle_states = scene.vehicle_states
        v, a = observation.ego.v_mps, observation.ego.a_mps2
        rta = sit.state is DrivingState.RTA
        a_lo = -(p.a_d_mps2 if rta else p.a_comfort_mps2)
        j_lo = -(p.jerk_emergency_mps3 if rta else p.jerk_max_mps3)
        a_cmd = p.speed_gain_per_s * (v_ref - v)
        a_cmd = min(max(a_cmd, a + j_lo * self.dt_s), a + p.jerk_max_mps3 * self.dt_s)
        a_cmd = min(max(a_cmd, a_lo), p.a_max_mps2)
        # the hard actuator range always holds, whatever the state and jerk history
        a_cmd = float(np.clip(a_cmd, -p.a_d_mps2, p.a_max_mps2))
        if v <= 0.0 and a_cmd < 0.0:
            a_cmd = 0.0  # standing still: no reversing
        return PlanResult(
            accel_mps2=a_cmd,
            state=sit.state,
            status=PlanStatus.OK,
            solve_time_s=time.perf_counter() - t0,
            step_time_s=time.perf_counter() - t0,
            v_ref_mps=float(v_ref),
            critical_vehicle_id=scene.critical_id,
            vehicle_states=self._vehicle_states,
            ego_accel_clamped=clamped,
        )
