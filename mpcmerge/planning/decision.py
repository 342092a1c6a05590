"""The MPC's decision model: from the scene to one step's QP data.

The scene's relations (:mod:`mpcmerge.planning.scene`, :mod:`mpcmerge.planning.situation`: each
vehicle's role, its state, a merger's entry window) become the vectors ``q, l, u`` of the QP
(:mod:`mpcmerge.planning.qp`): the references the plan follows, the headway row's bound at each
step, and how hard the plan may brake. Every decision taken outside the QP (how hard to brake as
needed, whether to escalate, whether a close follower keeps the braking at comfort, whether any
safe plan exists) reads the QP's own jerk-limited model
(:func:`~mpcmerge.planning.model.jerk_limited_path`).

What the model assumes of the other vehicles, always (these were switches once):

* a leader perceived braking (``state.a_mps2 < 0``) keeps braking at that rate until it stops,
  wherever that lies behind its forecast (a forecast from positions and speeds says nothing of a
  deceleration that began a moment ago; openpilot's lead model likewise extrapolates the lead's
  measured acceleration);
* a vehicle does not reverse: a forecast's lower bound ``ŝ − margin`` never falls behind the
  vehicle's station or the bound of an earlier step (a margin that grows faster than a slow
  vehicle moves would otherwise put the bound of a stopped leader behind the ADS late in the
  horizon);
* a merge the ADS cannot yield to, braking at ``a_d`` from now, is left to the merger when
  accelerating puts the merger wholly behind it (:func:`~mpcmerge.planning.situation.can_yield`);
* with a follower close behind (:attr:`~mpcmerge.planning.config.SafetyConfig.rear_ttc_s`),
  braking harder than comfort is used only if braking at the comfort limits would run into a
  vehicle ahead (``QPData.rear_limited``).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from mpcmerge.exceptions import ConfigError
from mpcmerge.planning.base import DrivingState, Observation, Predictions
from mpcmerge.planning.config import MPCConfig
from mpcmerge.planning.model import jerk_limited_path
from mpcmerge.planning.qp import BIG, QPLayout, cost_vector
from mpcmerge.planning.scene import (
    Role,
    Scene,
    SceneVehicle,
    assess_scene,
    check_observation,
    cruise_speed_mps,
    future_on,
    predictions_by_id,
)
from mpcmerge.planning.situation import Situation

__all__ = ["DecisionModel", "QPData"]


@dataclass(frozen=True)
class QPData:
    """The step-dependent data of the QP (what a mode changes)."""

    q: np.ndarray
    """Linear cost."""
    lower: np.ndarray
    """Constraint lower bounds."""
    upper: np.ndarray
    """Constraint upper bounds."""
    situation: Situation
    """The decision the data encode."""
    origin_s_m: float = 0.0
    """Station the QP's positions are measured from (the ADS's at the step) [m]."""
    emergency_braking: bool = False
    """The bounds are those of maximum braking although the state is not RTA (escalated)."""
    max_braking: bool = False
    """The bounds are those of maximum braking (RTA, or escalated)."""
    rear_limited: bool = False
    """Maximum braking was called for but a close follower kept the comfort bounds
    (the module notes)."""
    scene: Scene | None = None
    """The scene's decision (roles, each vehicle's state, the follower)."""
    headway_room_m: np.ndarray | None = None
    """Per step, the distance the headway row keeps beyond ``D_s0 + buffer`` for the vehicle whose
    bound it is (:attr:`~mpcmerge.planning.config.DecisionConfig.yield_gap_m`; ``None``: none anywhere) [m].
    """
    y_ref: np.ndarray | None = None
    """The position reference of ``s_k + τ v_k`` on steps 1 … N (what ``q`` encodes) [m]."""
    v_ref: np.ndarray | None = None
    """The speed reference on steps 1 … N [m/s]."""
    braking_path: tuple[np.ndarray, np.ndarray] | None = None
    """Stations (from the origin) and speeds on steps 1 … N braking as hard as the data's bounds
    allow (``None`` without a headway bound)."""
    braking_accel_mps2: float = 0.0
    """The acceleration after one step of :attr:`braking_path` [m/s²]."""
    brake_limit_mps2: float = float("inf")
    """The step's maximum braking [m/s²]: ``a_d``, or with braking as needed and only vehicles
    not in the lane yet, :attr:`~mpcmerge.planning.params.StrategyParams.a_advance_mps2`; the
    maximum-braking fallback brakes at it (``inf``: ``a_d``)."""
    no_safe_plan: bool = False
    """Even :attr:`braking_path` violates the headway row by more than
    :attr:`~mpcmerge.planning.config.SafetyConfig.escalate_slack_m`
    (:attr:`~mpcmerge.planning.config.RealTimeConfig.emergency_shortcut`)."""


class DecisionModel:
    """One step's QP data from an observation and forecasts (pure: no solver, no clock).

    Built on the planner's configuration and QP layout; :meth:`qp_data` is
    :meth:`~mpcmerge.planning.mpc.MPCPlanner.qp_data` (see the planner's class notes).
    """

    def __init__(self, config: MPCConfig, layout: QPLayout) -> None:
        self.config = config
        self.layout = layout
        self._t_rel = np.arange(1, layout.n_steps + 1) * config.dt_s

    def qp_data(
        self,
        obs: Observation,
        prediction: Predictions,
        *,
        emergency: bool = False,
        previous: Mapping[int, DrivingState] | None = None,
    ) -> QPData:
        """The vectors ``q, l, u`` of the QP for this observation (pure: no solver involved).

        ``prediction`` is a mapping vehicle id → forecast, one forecast (for ``obs.others[0]``) or
        ``None`` (:func:`~mpcmerge.planning.scene.predictions_by_id`). The scene's decision
        (:func:`~mpcmerge.planning.scene.assess_scene`) sets the data; see the class notes.

        ``emergency`` gives the acceleration and jerk lower bounds of maximum braking whatever the state (RTA
        has them anyway); :meth:`~mpcmerge.planning.mpc.MPCPlanner.plan` uses it to escalate a comfort-limited
        plan. ``previous``: each vehicle's state at the last step (AIA's hysteresis; ``None``: none, a new
        episode). The observation is checked as in :meth:`~mpcmerge.planning.mpc.MPCPlanner.plan`
        (:func:`~mpcmerge.planning.scene.check_observation`: an ego acceleration outside the actuator limits
        is clamped into them).

        Raises
        ------
        ConfigError
            On a bad forecast (an unknown vehicle id, a stale, misaligned or empty forecast), a
            speed out of range (the class notes, "Inputs"), or if the data would have a lower bound
            above an upper bound (a bug guard: OSQP would silently keep its old bounds).
        """
        cfg = self.config
        p, dec, safe = cfg.strategy, cfg.decision, cfg.safety
        lay = self.layout
        obs, _ = check_observation(obs, p)
        scene = assess_scene(
            obs,
            predictions_by_id(obs, prediction),
            p,
            {} if previous is None else previous,
            yield_gap_m=dec.yield_gap_m,
            go_first=True,
            conflict_probability=dec.conflict_probability,
        )
        sit = scene.situation
        t_k = obs.t_s + self._t_rel
        ego = obs.ego
        # positions are relative to the ADS's current station: the QP's numbers stay small
        origin = ego.s_m
        active_vehicles = scene.active  # leaders and mergers whose own state is not CRUISE
        # each one's predicted rear (relative), speed, margin and the steps its bound holds
        rears, speeds, margins, actives, room = [], [], [], [], []
        standstill = p.d_s0_m + safe.headway_buffer_m
        for sv in active_vehicles:
            s_hat, v_hat, margin = self.future(sv, t_k)
            half = 0.5 * (sv.vehicle.length_m + obs.ego_length_m)
            rears.append(s_hat - half - origin)
            speeds.append(v_hat)
            if sv.situation.state is DrivingState.AIA:
                actives.append(t_k >= sv.situation.t_merge_s - 1e-9)
                # room for a slow merger (yield_gap_m), on the headway row only
                room.append(np.maximum(dec.yield_gap_m - standstill - p.ds_coef_s * v_hat, 0.0))
            else:
                actives.append(np.ones_like(t_k, bool))
                room.append(np.zeros_like(t_k))
            margins.append(margin)
        # references: follow the vehicle whose target position is the lowest at each step (the
        # one that binds), never beyond cruising's; cruise when no vehicle calls for more than cruising
        v_cruise = cruise_speed_mps(obs, p)
        if active_vehicles:
            if len(rears) == 1:  # the arithmetic of the one-vehicle planner, exactly
                y_ref = rears[0] - p.d_f0_m
                v_ref = np.clip(speeds[0], 0.0, p.v_max_mps)
            else:
                targets = np.stack(rears) - p.d_f0_m  # (n_vehicles, N)
                binding = np.argmin(targets, axis=0)
                cols = np.arange(lay.n_steps)
                y_ref = targets[binding, cols]
                v_ref = np.clip(np.stack(speeds)[binding, cols], 0.0, p.v_max_mps)
            if dec.keep_to_cruise:
                # following never means speeding beyond the cruise speed: no reference beyond cruising's
                y_c, v_c = self.cruise_references(ego.v_mps, v_cruise)
                y_ref = np.minimum(y_ref, y_c)
                v_ref = np.minimum(v_ref, v_c)
        else:
            y_ref, v_ref = self.cruise_references(ego.v_mps, v_cruise)
        q = cost_vector(lay, cfg.weights, v_ref, y_ref)
        lower = np.full(lay.n_con, -BIG)
        upper = np.full(lay.n_con, BIG)
        x0 = np.array([0.0, ego.v_mps, ego.a_mps2])
        lower[lay.rows_init] = upper[lay.rows_init] = x0
        lower[lay.rows_dyn] = upper[lay.rows_dyn] = 0.0
        st = lay.rows_state.start
        j_hi = p.jerk_max_mps3
        # the same guard as for a below, for v >= 0: braking hard at low speed cannot stop within
        # the jerk limit exactly at v = 0, so the speeds the jerk limit cannot avoid are allowed
        v_floor = self.min_speed_path(ego.v_mps, ego.a_mps2, j_hi)
        lower[st + 1 : st + 3 * lay.n_steps : 3] = np.minimum(0.0, v_floor - 1e-3)
        upper[st + 1 : st + 3 * lay.n_steps : 3] = p.v_max_mps
        lower[lay.rows_eps] = 0.0
        forced = emergency
        need = p.a_d_mps2  # the deceleration RTA and an escalation allow
        brake_limit = p.a_d_mps2  # the most the step may brake (its maximum braking)
        as_needed = safe.braking == "as_needed"
        term = 0.0 if as_needed else p.ds_coef_s  # the ∂ v term a safe plan must keep
        rear_limited = False
        headway_room = None
        if active_vehicles:
            # the headway row's bound at step k: the lowest over the vehicles active at k (its
            # left-hand side s_k + ∂ v_k − ε_k is the same for all, so the minimum is exact);
            # with several vehicles the same arithmetic on (vehicles, N) arrays
            one = len(rears) == 1
            rear_a = rears[0] if one else np.stack(rears)
            margin_a = margins[0] if one else np.stack(margins)
            active_a = actives[0] if one else np.stack(actives)
            room_a = room[0] if one else np.stack(room)
            bound = np.where(active_a, rear_a - standstill - room_a - margin_a, BIG)
            active = active_a if one else active_a.any(axis=0)
            upper[lay.rows_headway] = bound if one else bound.min(axis=0)
            # a vehicle not in the lane yet (AIA) is a forecast: braking as needed brakes for it
            # up to a_advance, for one in the lane up to a_d (StrategyParams.a_advance_mps2)
            # (in_lane_rows: the rows a safe plan must keep; the forecasts' rows beyond a_advance
            # are soft by design: their slack is no "no safe plan")
            in_lane_rows = upper[lay.rows_headway]
            if as_needed and np.isfinite(safe.escalate_slack_m):
                ahead = np.array([sv.situation.state is DrivingState.AIA for sv in active_vehicles])
                paths: dict[tuple[float, float], np.ndarray] = {}  # the two groups share their levels
                a_adv = p.a_advance_limit_mps2
                bounds, on = np.atleast_2d(bound), np.atleast_2d(active_a)  # (vehicles, N)
                need_lane = need_ahead = 0.0
                in_lane_rows = np.full(lay.n_steps, BIG)
                if (~ahead).any():
                    in_lane_rows = bounds[~ahead].min(axis=0)
                    need_lane = self.needed_braking(
                        ego.v_mps,
                        ego.a_mps2,
                        in_lane_rows,
                        on[~ahead].any(axis=0),
                        j_hi,
                        p.a_d_mps2,
                        standstill,
                        paths,
                    )
                if ahead.any():
                    need_ahead = self.needed_braking(
                        ego.v_mps,
                        ego.a_mps2,
                        bounds[ahead].min(axis=0),
                        on[ahead].any(axis=0),
                        j_hi,
                        a_adv,
                        standstill,
                        paths,
                    )
                brake_limit = p.a_d_mps2 if need_lane > a_adv else a_adv
                need = brake_limit if forced else max(need_lane, need_ahead)
            if np.any(room_a > 0):
                headway_room = room_a if one else room_a[bound.argmin(axis=0), np.arange(lay.n_steps)]
                headway_room = np.where(active, headway_room, 0.0)
            if lay.with_ttc_row:
                speed_a = speeds[0] if one else np.stack(speeds)
                ttc_bound = np.where(active_a, rear_a + safe.ttc_time_s * speed_a - margin_a, BIG)
                upper[lay.rows_ttc] = ttc_bound if one else ttc_bound.min(axis=0)
            # braking harder than comfort only as far as needed: the least deceleration whose
            # braking path keeps the ADS behind every bound of the headway row without its ∂ v
            # term (the standstill distance behind the forecast); inside D_S but clear of that,
            # comfort braking and the soft row's slack
            # (SafetyConfig.braking "maximum": the maximum-braking bounds as soon as comfort braking
            # cannot keep the whole row, ∂ v included)
            comfort_path = None
            if not emergency and np.isfinite(safe.escalate_slack_m) and as_needed:
                emergency = need > p.a_comfort_mps2 and sit.state is not DrivingState.RTA
            elif not emergency and sit.state is not DrivingState.RTA and np.isfinite(safe.escalate_slack_m):
                comfort_path = self.braking_path(
                    ego.v_mps, ego.a_mps2, -p.a_comfort_mps2, -p.jerk_max_mps3, j_hi
                )
                s_c, v_c = comfort_path
                excess = s_c + p.ds_coef_s * v_c - upper[lay.rows_headway]
                emergency = bool(np.any(active & (excess > safe.escalate_slack_m)))
            # a follower close behind: no maximum braking unless braking at comfort limits would
            # run into a vehicle ahead (the headway row stays, soft: the plan may enter D_S)
            if not forced and (sit.state is DrivingState.RTA or emergency) and self.follower_close(scene):
                if comfort_path is None:
                    comfort_path = self.braking_path(
                        ego.v_mps, ego.a_mps2, -p.a_comfort_mps2, -p.jerk_max_mps3, j_hi
                    )
                contact = np.where(active_a, rear_a - margin_a, BIG)
                if not one:
                    contact = contact.min(axis=0)
                if np.all(comfort_path[0] <= contact - safe.headway_buffer_m):
                    rear_limited, emergency = True, False
        rta = (sit.state is DrivingState.RTA and not rear_limited) or emergency
        a_lo = -(brake_limit if forced else need if rta else p.a_comfort_mps2)
        j_lo = -(p.jerk_emergency_mps3 if rta else p.jerk_max_mps3)
        # reachability guard: bounds the jerk limits cannot reach from a_0 in k steps are relaxed
        lower[st + 2 : st + 3 * lay.n_steps : 3] = np.minimum(a_lo, ego.a_mps2 + j_hi * self._t_rel - 1e-3)
        upper[st + 2 : st + 3 * lay.n_steps : 3] = np.maximum(
            p.a_max_mps2, ego.a_mps2 + j_lo * self._t_rel + 1e-3
        )
        lower[lay.rows_jerk] = j_lo
        upper[lay.rows_jerk] = j_hi
        # the same guard for v <= v_max: from a high speed and a positive acceleration the jerk
        # limit cannot avoid a little more speed
        upper[st + 1 : st + 3 * lay.n_steps : 3] = np.maximum(
            p.v_max_mps, self.max_speed_path(ego.v_mps, ego.a_mps2, j_lo) + 1e-3
        )
        braking_path = None
        no_safe_plan = False
        if active_vehicles:
            braking_path = self.braking_path(ego.v_mps, ego.a_mps2, a_lo, j_lo, j_hi)
            excess = braking_path[0] + term * braking_path[1] - in_lane_rows
            no_safe_plan = bool(np.any(active & (excess > safe.escalate_slack_m)))
        braking_accel = self.first_braking_accel(ego.a_mps2, a_lo, j_lo, j_hi)
        bad = lower > upper
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ConfigError(f"QP data: row {i} has lower bound {lower[i]} > upper bound {upper[i]}")
        return QPData(
            q=q,
            lower=lower,
            upper=upper,
            situation=sit,
            origin_s_m=origin,
            emergency_braking=rta and sit.state is not DrivingState.RTA,
            max_braking=rta,
            rear_limited=rear_limited,
            scene=scene,
            headway_room_m=headway_room,
            y_ref=y_ref,
            v_ref=v_ref,
            braking_path=braking_path,
            brake_limit_mps2=brake_limit,
            braking_accel_mps2=braking_accel,
            no_safe_plan=no_safe_plan,
        )

    def cruise_references(self, v0_mps: float, v_cruise: float) -> tuple[np.ndarray, np.ndarray]:
        """CRUISE's references ``(y_ref, v_ref)``: from ``v0_mps`` to ``v_cruise``, first order."""
        cfg = self.config
        tc = cfg.decision.cruise_time_constant_s
        decay = np.exp(-self._t_rel / tc)
        v_ref = v_cruise + (v0_mps - v_cruise) * decay
        s_ref = v_cruise * self._t_rel + (v0_mps - v_cruise) * tc * (1 - decay)
        return s_ref + cfg.weights.tau_s * v_ref, v_ref

    def future(self, sv: SceneVehicle, t_k: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """A vehicle's predicted station, speed and station margin on the QP's steps.

        Its forecast (extended past its end by :func:`~mpcmerge.planning.scene.future_on`), or
        constant speed from its current state with zero margin.
        """
        pred = sv.prediction
        state = sv.vehicle.state
        if pred is not None:
            s_hat, v_hat, margin = future_on(pred, t_k)
            if not self.config.safety.use_margins:
                margin = 0.0 * t_k
        else:
            s_hat = state.s_m + state.v_mps * self._t_rel
            v_hat, margin = np.full_like(t_k, state.v_mps), np.zeros_like(t_k)
        if state.a_mps2 < 0.0 and sv.role is Role.LEADER:
            # braking at its current rate until it stops (the module notes)
            a, v0, t = state.a_mps2, max(state.v_mps, 0.0), self._t_rel
            t_b = np.minimum(t, v0 / -a)
            s_b = state.s_m + v0 * t_b + 0.5 * a * t_b**2
            nearer = s_b < s_hat
            s_hat = np.where(nearer, s_b, s_hat)
            v_hat = np.where(nearer, v0 + a * t_b, v_hat)
        if np.any(margin > 0.0):
            # the lower bound never behind where the vehicle is, or was bound to be (it does not reverse)
            lower = np.maximum.accumulate(np.maximum(s_hat - margin, state.s_m))
            margin = np.maximum(s_hat - lower, 0.0)
        return s_hat, v_hat, margin

    def follower_close(self, scene: Scene) -> bool:
        """Whether the scene's follower is close.

        Close: its TTC to the ADS below ``rear_ttc_s``, or its gap below its own safety distance
        D_S (eq. 15 at its speed).
        """
        f = scene.follower
        if f is None:
            return False
        return (
            scene.rear_ttc_s < self.config.safety.rear_ttc_s
            or scene.rear_gap_m < self.config.strategy.d_s(f.state.v_mps)
        )

    def braking_path(
        self, v0: float, a0: float, a_lo: float, j_lo: float, j_hi: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Stations and speeds on steps 1..N when braking as hard as ``a_lo``, ``j_lo`` allow.

        The acceleration falls from ``a0`` at ``j_lo`` to ``a_lo`` (or, from below ``a_lo``, rises at
        ``j_hi`` to it: the reachability guard), the speed stops at 0; positions by the trapezoid
        rule on the horizon's steps (relative to now).
        """
        return jerk_limited_path(self._t_rel, v0, a0, a_lo, j_lo, j_hi)

    def needed_braking(
        self,
        v0: float,
        a0: float,
        bound: np.ndarray,
        active: np.ndarray,
        j_hi: float,
        limit: float,
        standstill_m: float,
        paths: dict[tuple[float, float], np.ndarray] | None = None,
    ) -> float:
        """The least deceleration whose braking path keeps ``s_k ≤ bound_k`` (braking as needed).

        :attr:`~mpcmerge.planning.config.SafetyConfig.braking` ``"as_needed"``.

        The levels run from the comfort limit to ``limit`` (``a_d`` for a vehicle in the lane,
        :attr:`~mpcmerge.planning.params.StrategyParams.a_advance_mps2` for one that is not) in steps of 0.5
        m/s². ``bound`` is the headway row's bound (the forecast rear less the standstill distance and
        margins), checked at the ``active`` steps within
        :attr:`~mpcmerge.planning.config.SafetyConfig.escalate_slack_m`. The comfort level brakes at the
        comfort jerk, the others at the emergency jerk (the QP's own jerk-limited model,
        :meth:`braking_path`). At a step that even braking at ``limit`` cannot keep, a level need only keep as
        far back as ``limit`` does there (within the slack) and short of contact (``bound`` plus
        ``standstill_m``). ``limit`` when none keeps it. ``paths``: the step's braking stations by (level,
        jerk) already computed, filled in (the groups of :meth:`qp_data` share them).
        """
        p = self.config.strategy
        slack = self.config.safety.escalate_slack_m
        paths = {} if paths is None else paths

        def path(level: float, jerk: float) -> np.ndarray:
            if (level, jerk) not in paths:
                paths[level, jerk] = self.braking_path(v0, a0, -level, -jerk, j_hi)[0]
            return paths[level, jerk]

        levels = np.unique(np.clip(np.arange(p.a_comfort_mps2, limit + 1e-9, 0.5), 0.0, limit))
        # a step that braking at the limit cannot keep either asks only for what the limit keeps
        # there, short of contact (the bound plus the standstill distance): braking harder does
        # not help where a vehicle that came in too close pulls away
        s_lim = path(float(levels[-1]), p.jerk_emergency_mps3)
        kept = s_lim - bound <= slack
        allowed = np.where(kept, bound + slack, np.minimum(s_lim + slack, bound + standstill_m))
        for i, level in enumerate(levels):
            jerk = p.jerk_max_mps3 if i == 0 else p.jerk_emergency_mps3
            if not np.any(active & (path(float(level), jerk) > allowed)):
                return float(level)
        return float(limit)

    def min_speed_path(self, v0: float, a0: float, j_hi: float) -> np.ndarray:
        """Lowest speeds reachable on steps 1..N when the acceleration rises at ``j_hi`` until 0."""
        t = self._t_rel
        if a0 >= 0.0:
            return np.full_like(t, v0)
        t_zero = -a0 / j_hi
        rising = v0 + a0 * t + 0.5 * j_hi * t**2
        v_at_zero = v0 + a0 * t_zero + 0.5 * j_hi * t_zero**2
        return np.where(t < t_zero, rising, v_at_zero)

    def max_speed_path(self, v0: float, a0: float, j_lo: float) -> np.ndarray:
        """Highest speeds the jerk limit ``j_lo`` (< 0) forces on steps 1..N from ``a0 > 0``."""
        t = self._t_rel
        if a0 <= 0.0:
            return np.full_like(t, v0)
        t_zero = a0 / -j_lo
        falling = v0 + a0 * t + 0.5 * j_lo * t**2
        v_at_zero = v0 + a0 * t_zero + 0.5 * j_lo * t_zero**2
        return np.where(t < t_zero, falling, v_at_zero)

    def first_braking_accel(self, a0: float, a_lo: float, j_lo: float, j_hi: float) -> float:
        """The acceleration after one step of :meth:`braking_path`."""
        dt = self.config.dt_s
        return float(max(min(a_lo, a0 + j_hi * dt), a0 + j_lo * dt))

    # -- fallbacks: braking paths without a solve --------------------------------------------------
    def fallback_accel(self, obs: Observation, limit: float | None = None) -> float:
        """One step of braking towards ``-limit`` (default ``a_d``) at the emergency jerk.

        From an acceleration already below ``-limit`` it rises at the jerk limit, no faster.
        """
        p = self.config.strategy
        if obs.ego.v_mps <= 0.0:
            return 0.0
        limit = p.a_d_mps2 if limit is None else limit
        a0, dt = obs.ego.a_mps2, self.config.dt_s
        lo = -limit if a0 >= -limit else min(-limit, a0 + p.jerk_max_mps3 * dt)
        return float(max(lo, a0 - p.jerk_emergency_mps3 * dt))

    def braking_fallback(self, obs: Observation, data: QPData) -> tuple[float, np.ndarray, np.ndarray, str]:
        """Braking at the comfort limits if that keeps the headway row, else at the step's maximum.

        (command, planned stations, planned speeds, ``PlanResult.fallback``).
        """
        p = self.config.strategy
        ego = obs.ego
        s_c, v_c = self.braking_path(
            ego.v_mps, ego.a_mps2, -p.a_comfort_mps2, -p.jerk_max_mps3, p.jerk_max_mps3
        )
        excess = s_c + p.ds_coef_s * v_c - data.upper[self.layout.rows_headway]
        if np.all(excess <= 0.0):
            a = self.first_braking_accel(ego.a_mps2, -p.a_comfort_mps2, -p.jerk_max_mps3, p.jerk_max_mps3)
            return a, s_c + data.origin_s_m, v_c, "comfort braking"
        limit = min(p.a_d_mps2, data.brake_limit_mps2)
        s_m, v_m = self.braking_path(ego.v_mps, ego.a_mps2, -limit, -p.jerk_emergency_mps3, p.jerk_max_mps3)
        return self.fallback_accel(obs, limit), s_m + data.origin_s_m, v_m, "maximum braking"
