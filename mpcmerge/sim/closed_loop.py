"""Closed loop: recorded vehicles replay their records, the ADS obeys its planner (a longitudinal model)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import pandas as pd

from mpcmerge.data.events import MergeEvent
from mpcmerge.exceptions import ConfigError
from mpcmerge.planning.base import (
    DEFAULT_WIDTH_M,
    Observation,
    Planner,
    SurroundingVehicle,
    VehicleState,
)
from mpcmerge.planning.model import actuator_lag_model
from mpcmerge.planning.params import StrategyParams
from mpcmerge.prediction.base import Prediction, Predictor
from mpcmerge.prediction.context import SceneContext, SiteGeometry
from mpcmerge.road import Road
from mpcmerge.sim.followers import ReactiveFollowers
from mpcmerge.sim.metrics import episode_metrics, scene_safety
from mpcmerge.sim.seat import MIN_SEAT_S, Seat
from mpcmerge.sim.traffic import Traffic, hdv_traffic
from mpcmerge.style.classifier import StyleClassifier
from mpcmerge.style.online import OnlineStyleEstimator

__all__ = [
    "Episode",
    "Scenario",
    "ScenarioConfig",
    "episode_metrics",
    "make_scenario",
    "run_episode",
    "uses_context",
]


@dataclass(frozen=True, kw_only=True)
class ScenarioConfig:
    """How an ADS is placed behind a recorded merge."""

    v0_mps: float = 13.72
    """Initial ADS speed (the paper's v_ADS(t0), Table 4) [m/s]."""
    merge_gap_m: float = 2.0
    """Gap the ADS would have to the HDV at the HDV's LCP if it kept v0 (the HDV merges into the
    ADS's safety zone: D_S(13.72) = 10.6 m) [m]."""
    lead_time_s: float = 30.0
    """The episode starts this long before LCP (or at the first recorded HDV sample) [s]."""
    tail_s: float = 10.0
    """The episode ends this long after B (or at the last recorded HDV sample) [s]."""
    dt_s: float = 0.1
    """Control interval [s]."""
    ego_length_m: float = 4.6
    """ADS length [m]."""
    ego_width_m: float = DEFAULT_WIDTH_M
    """ADS width [m] (recorded traffic's contacts are overlaps of the bodies)."""
    actuator_lag_s: float = 0.0
    """First-order actuator lag of the ADS [s] (0: the acceleration follows the command)."""

    def __post_init__(self) -> None:
        for name in ("v0_mps", "lead_time_s", "tail_s", "dt_s", "ego_length_m", "ego_width_m"):
            if not np.isfinite(getattr(self, name)) or getattr(self, name) <= 0:
                raise ConfigError(f"ScenarioConfig.{name} must be positive, got {getattr(self, name)!r}")


@dataclass(frozen=True)
class Scenario:
    """One recorded HDV merge and the ADS's start."""

    event_id: int
    """The merge event."""
    population: str
    """The HDV's ground-truth population ('' if unknown)."""
    hdv: pd.DataFrame = field(repr=False)
    """The HDV's canonical rows over the episode (and its full history before it)."""
    hdv_length_m: float
    """HDV length [m]."""
    boundary_d_m: float
    """The merge boundary."""
    t0_s: float
    """Episode start [s]."""
    t1_s: float
    """Episode end [s]."""
    t_lcp_s: float
    """The HDV's recorded LCP [s]."""
    ego0: VehicleState
    """The ADS at t0."""
    config: ScenarioConfig
    """How it was made."""
    t_a_s: float = float("nan")
    """The HDV's recorded point A (start of its lateral manoeuvre), where online style estimation
    starts [s] (NaN: unknown, no style estimate)."""
    lane_left_d_m: float = float("inf")
    """The left boundary of the ADS's lane (``inf``: everything left of the merge boundary is the
    ADS's lane, as before 2026-12-18; an HDV that went on into the next lane then counted as in
    the ADS's lane, and overtaking it there as a collision)."""
    seat_id: int = -1
    """The recorded vehicle whose seat the ADS takes (:mod:`mpcmerge.sim.seat`; −1: placed by the
    paper's rule)."""


def make_scenario(
    event: MergeEvent,
    hdv_track: pd.DataFrame,
    config: ScenarioConfig | None = None,
    *,
    lane_left_d_m: float = float("inf"),
    seat: Seat | None = None,
) -> Scenario:
    """Place an ADS behind a recorded merge (see :class:`ScenarioConfig`), or in a human's seat.

    Parameters
    ----------
    event
        The merge event.
    hdv_track
        The HDV's full canonical track (all its rows), increasing time.
    config
        Placement and timing.
    lane_left_d_m
        The left boundary of the ADS's lane, the event's target lane
        (:func:`~mpcmerge.sim.traffic.lane_left_boundary_d_m`; ``inf``: none).
    seat
        The recorded vehicle the ADS replaces (:func:`~mpcmerge.sim.seat.seat_of`): the episode is
        cut to the times its record covers, the ADS starts from its recorded station, speed along
        the road and acceleration (within the ADS's default actuator limits, −6 to 2 m/s²), with
        its length and width; ``None``: the paper's placement (``v0_mps``, ``merge_gap_m``).

    Raises
    ------
    ConfigError
        If the seat's record overlaps the episode by less than
        :data:`~mpcmerge.sim.seat.MIN_SEAT_S` or misses the merger's lane-change point.
    """
    cfg = config or ScenarioConfig()
    f = event.features
    t = hdv_track["t_s"].to_numpy()
    t_lcp = float(f["t_LCP_s"])
    t0 = max(float(t[0]), t_lcp - cfg.lead_time_s)
    t1 = min(float(t[-1]), float(f["t_B_s"]) + cfg.tail_s)
    s_lcp = float(np.interp(t_lcp, t, hdv_track["s_m"].to_numpy()))
    length = float(f["length_m"])
    if seat is not None:
        t0, t1 = max(t0, seat.t_first_s), min(t1, seat.t_last_s)
        if t1 - t0 < MIN_SEAT_S or not (t0 <= t_lcp <= t1):
            raise ConfigError(
                f"event {int(f['event_id'])}: the seat of vehicle {seat.vehicle_id} covers "
                f"{max(t1 - t0, 0.0):.1f} s of the episode (at least {MIN_SEAT_S} s, with the "
                "lane-change point, needed)"
            )
        cfg = replace(cfg, ego_length_m=seat.length_m, ego_width_m=seat.width_m)
        s_seat, v_seat, a_seat = seat.states(np.array([t0]))[0]
        limits = StrategyParams()  # the ADS cannot start outside its actuator limits
        a0 = min(max(float(a_seat), -limits.a_d_mps2), limits.a_max_mps2)
        ego0 = VehicleState(s_m=float(s_seat), v_mps=max(float(v_seat), 0.0), a_mps2=a0)
    else:
        s0 = s_lcp - 0.5 * (length + cfg.ego_length_m) - cfg.merge_gap_m - cfg.v0_mps * (t_lcp - t0)
        ego0 = VehicleState(s_m=s0, v_mps=cfg.v0_mps, a_mps2=0.0)
    return Scenario(
        event_id=int(f["event_id"]),
        population=str(f["population"]),
        hdv=hdv_track,
        hdv_length_m=length,
        boundary_d_m=float(f["boundary_d_m"]),
        t0_s=t0,
        t1_s=t1,
        t_lcp_s=t_lcp,
        ego0=ego0,
        config=cfg,
        t_a_s=float(f.get("t_A_s", float("nan"))),
        lane_left_d_m=float(lane_left_d_m),
        seat_id=-1 if seat is None else seat.vehicle_id,
    )


@dataclass(frozen=True)
class Episode:
    """Time series of one closed-loop run and its metrics."""

    planner: str
    """Planner name."""
    predictor: str
    """Predictor name (``"none"`` without one)."""
    event_id: int
    """The merge event."""
    population: str
    """HDV ground-truth population."""
    series: pd.DataFrame = field(repr=False)
    """One row per control step: t_s, s/v/a of the ADS, a_cmd, s/v/d of the HDV, in_lane, gap_m
    (to the HDV), p_aggressive, state, status, escalated (MPC: maximum-braking bounds outside
    RTA), rear_limited, branches and binding_branch (the contingency MPC's; 1 and 0 otherwise),
    critical_id (-1: none), n_seen (vehicles perceived), solve_time_s,
    step_time_s, and the safety over every vehicle (:func:`~mpcmerge.sim.metrics.scene_safety`):
    ttc_s, drac_mps2, lead_gap_m, contact_at_fault, contact_not_at_fault, contact_rear_end,
    rear_gap_m, rear_ttc_s.
    With the HDV alone these are the HDV's."""
    metrics: dict[str, Any]
    """See :func:`episode_metrics`."""


def _lane_of(road: Road | None, s: float, d: float) -> dict[str, Any]:
    """A perceived vehicle's lane and offset from its centre on the road (none without a road)."""
    if road is None:
        return {}
    lane_id = road.lane_at(s, d)
    if lane_id is None:
        return {}
    return {"lane_id": lane_id, "lane_offset_m": d - road.centre_d(lane_id, s)}


def _prediction_horizon_s(planner: Planner, dt_s: float) -> float:
    """How far ahead the planner looks: its t_p, and the MPC's horizon if longer [s]."""
    params = getattr(planner, "params", None)
    config = getattr(planner, "config", None)
    if params is None and config is not None:
        params = getattr(config, "strategy", None)
    t_p = float(getattr(params, "prediction_horizon_s", 10.0))
    steps = int(getattr(config, "horizon_steps", 0))
    return max(t_p, steps * dt_s)


def uses_context(predictor: object) -> bool:
    """Whether a predictor reads a scene (``predict_arrays_batch(..., context=...)``)."""
    return bool(getattr(predictor, "uses_context", False))


_Block = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def _context_block(traffic: Traffic) -> _Block:
    """Every vehicle a forecast's scene may hold, ``(ids, length, s, v, d)``.

    The traffic's, then those of :attr:`Traffic.context` (the two-body replay's recorded
    neighbours) it lacks.
    """
    ids, length = traffic.ids, traffic.length_m
    s, v, d = traffic.s_m, traffic.v_mps, traffic.d_m
    extra = traffic.context
    if extra is not None and len(extra.ids):
        new = ~np.isin(extra.ids, ids)
        ids, length = np.r_[ids, extra.ids[new]], np.r_[length, extra.length_m[new]]
        s, v, d = (np.vstack([a, b[new]]) for a, b in ((s, extra.s_m), (v, extra.v_mps), (d, extra.d_m)))
    return ids, length, s, v, d


def _ads_lane_centre_d_m(traffic: Traffic) -> float:
    """Where the ADS drives laterally in a scene: the centre of its lane.

    The two-body replay has no left boundary: the lane width is its context's, else
    :class:`~mpcmerge.prediction.context.SiteGeometry`'s default (3.5 m).
    """
    width = traffic.lane_width_m
    if not math.isfinite(width) and traffic.context is not None:
        width = traffic.context.lane_width_m
    if not (math.isfinite(width) and width > 0):
        width = SiteGeometry().lane_width_m
    return traffic.right_d_m + 0.5 * width


def _scene_contexts(
    block: _Block,
    k: int,
    vids: list[int],
    target_lengths: np.ndarray,
    ads: tuple[float, float, float, float],
) -> list[SceneContext]:
    """The scene of each forecast vehicle at step ``k``.

    Every other vehicle of ``block`` on the road, and the ADS (``ads``: its ``s, d, v, length``).
    """
    ids, length, s, v, d = block
    sk, vk, dk = s[:, k], v[:, k], d[:, k]
    on = np.isfinite(sk) & np.isfinite(vk) & np.isfinite(dk)
    a_s, a_d, a_v, a_len = ads
    out = []
    for vid, own in zip(vids, target_lengths, strict=True):
        sel = on & (ids != vid)
        out.append(
            SceneContext(
                np.r_[sk[sel], a_s],
                np.r_[dk[sel], a_d],
                np.r_[vk[sel], a_v],
                np.r_[length[sel], a_len],
                float(own),
            )
        )
    return out


def _forecast(
    predictor: Any,
    traffic: Traffic,
    vids: list[int],
    uptos: list[int],
    horizon_s: float,
    dt_s: float,
    ps: list[float | None],
    contexts: list[SceneContext] | None = None,
) -> list[Prediction]:
    """Forecasts of several vehicles: one batched call where the predictor has an array path.

    ``contexts`` (one scene per vehicle) goes to a predictor that :func:`uses_context` only.
    """
    series = traffic.series
    histories = [(series[v][0][:u], series[v][1][:u]) for v, u in zip(vids, uptos, strict=True)]
    batch = getattr(predictor, "predict_arrays_batch", None)
    if batch is not None:
        extra = {"context": contexts} if contexts is not None and uses_context(predictor) else {}
        out: list[Prediction] = batch(
            histories, horizon_s, dt_s=dt_s, p_aggressive=ps, vehicle_ids=vids, **extra
        )
        return out
    single = getattr(predictor, "predict_arrays", None)
    if single is not None:
        return [
            single(t, x, horizon_s, dt_s=dt_s, p_aggressive=p, vehicle_id=v)
            for (t, x), p, v in zip(histories, ps, vids, strict=True)
        ]
    return [
        predictor.predict(traffic.history_frame(v).iloc[:u], horizon_s, dt_s=dt_s, p_aggressive=p)
        for v, u, p in zip(vids, uptos, ps, strict=True)
    ]


def run_episode(
    scenario: Scenario,
    planner: Planner,
    predictor: Predictor | None = None,
    style: StyleClassifier | None = None,
    traffic: Traffic | None = None,
) -> Episode:
    """Run one closed loop and return its series and metrics.

    Every control step: the other vehicles' recorded states are interpolated at ``t``; the ADS
    perceives them (:class:`~mpcmerge.sim.traffic.Traffic`: the HDV alone by default, or every
    recorded vehicle within sensor range); the predictor (if any) forecasts, in one batched call,
    those that may matter (the HDV in the two-body replay; in recorded traffic the vehicles in the
    ADS's lane or a lane next to it that are not wholly behind it) over the planner's prediction
    horizon, from their histories up to ``t``; the planner returns a command; the ADS moves by the
    longitudinal model (with the configured actuator lag) for one interval. The ADS's speed never
    goes below 0.

    With a fitted ``style`` classifier (and a predictor), an :class:`OnlineStyleEstimator` per
    merging vehicle (the HDV, and in recorded traffic every vehicle with a recorded merge event)
    receives its recorded samples after its point A up to ``t`` (what a sensor at the data rate
    sees), and its ``p_aggressive`` goes to the predictor; before A, and without a classifier, the
    predictor gets ``None`` (its own prior). Point A is the event's recorded one (detecting A
    online is not modelled). The series records the HDV's probability (NaN for none).

    A predictor that :func:`uses_context` also gets each forecast vehicle's scene now
    (:class:`~mpcmerge.prediction.context.SceneContext`): every other vehicle of the traffic on
    the road (any lane, perceived or not), the vehicles of :attr:`Traffic.context` (the two-body
    replay's recorded neighbours of the HDV, :func:`~mpcmerge.sim.traffic.context_traffic`), and
    the ADS (its station and speed, at the centre of its lane). A two-body ``traffic`` without a
    context (the default one) gives the HDV a scene of the ADS alone.
    """
    cfg = scenario.config
    dt = cfg.dt_s
    ad, bd = actuator_lag_model(dt, cfg.actuator_lag_s)
    n = int(np.floor((scenario.t1_s - scenario.t0_s) / dt + 1e-9)) + 1
    times = scenario.t0_s + dt * np.arange(n)
    if traffic is None:
        traffic = hdv_traffic(
            scenario.hdv,
            scenario.hdv_length_m,
            scenario.boundary_d_m,
            times,
            scenario.t_a_s,
            left_d_m=scenario.lane_left_d_m,
        )
    if traffic.s_m.shape[1] != n:
        raise ConfigError(
            f"run_episode: the traffic has {traffic.s_m.shape[1]} steps, the episode {n}; build it "
            "on the episode's control grid"
        )
    x = np.array([scenario.ego0.s_m, scenario.ego0.v_mps, scenario.ego0.a_mps2])
    # a recorded driver (the human row) drives its record: its state is read, not integrated
    recorded = getattr(planner, "recorded_states", None)
    if recorded is not None and len(recorded) != n:
        raise ConfigError(f"run_episode: the recorded drive has {len(recorded)} steps, the episode {n}")
    followers = None
    if traffic.recorded and traffic.followers == "reactive":
        # the realised states: a reacting vehicle's columns are overwritten step by step
        traffic = replace(traffic, s_m=traffic.s_m.copy(), v_mps=traffic.v_mps.copy(), d_m=traffic.d_m.copy())
        followers = ReactiveFollowers(
            traffic,
            seat_s_m=traffic.seat_s_m,
            seat_d_m=traffic.seat_d_m,
            ego_length_m=cfg.ego_length_m,
            ego_width_m=cfg.ego_width_m,
            dt_s=dt,
            default_width_m=DEFAULT_WIDTH_M,
            params=traffic.follower_params,
        )
    planner.reset()
    reset = getattr(predictor, "reset", None)
    if callable(reset):
        reset()  # e.g. a RefreshingPredictor's kept forecasts belong to the last episode
    pred_horizon = _prediction_horizon_s(planner, dt)
    block = _context_block(traffic) if uses_context(predictor) else None
    ads_d = _ads_lane_centre_d_m(traffic)
    estimators: dict[int, list[Any]] = {}  # id -> [estimator, next sample, p]
    if style is not None and predictor is not None:
        for vid, (t_a, d_a, boundary) in traffic.merge_points.items():
            est = OnlineStyleEstimator(style, t_a_s=t_a, d_a_m=d_a, boundary_d_m=boundary)
            t_v = traffic.series[vid][0]
            estimators[vid] = [est, int(np.searchsorted(t_v, t_a, side="right")), None]
    hdv_id = int(traffic.ids[0])
    hdv_s, hdv_v, hdv_d = traffic.s_m[0], traffic.v_mps[0], traffic.d_m[0]
    lengths = traffic.length_m
    widths = traffic.widths(DEFAULT_WIDTH_M)
    half_ego = 0.5 * cfg.ego_length_m
    left = traffic.left_d_m
    road = traffic.road if traffic.ego_lane_id is not None else None
    rows: list[dict[str, Any]] = []
    ego_s = np.empty(n)
    ego_v = np.empty(n)
    # where the ADS is across the road: the recorded driver's offset, else its lane's centre
    ego_d = np.full(n, ads_d)
    recorded_d = getattr(planner, "recorded_d_m", None)
    seen_ids: set[int] = set()
    for k, t in enumerate(times):
        ego_s[k], ego_v[k] = x[0], x[1]
        if recorded_d is not None:
            ego_d[k] = recorded_d[k]
        elif road is not None and traffic.ego_lane_id is not None:
            ego_d[k] = road.centre_d(traffic.ego_lane_id, float(x[0]))
        if followers is not None:
            followers.step(k, float(x[0]), float(x[1]), float(ego_d[k]))
        s_col, v_col, d_col = traffic.s_m[:, k], traffic.v_mps[:, k], traffic.d_m[:, k]
        with np.errstate(invalid="ignore"):
            perceived = np.abs(s_col - x[0]) <= traffic.sensor_range_m  # NaN (not on the road): no
        idx = np.flatnonzero(perceived)
        lane = traffic.occupancy(s_col, d_col, DEFAULT_WIDTH_M)
        others = tuple(
            SurroundingVehicle(
                vehicle_id=int(traffic.ids[i]),
                state=VehicleState(s_m=float(s_col[i]), v_mps=float(v_col[i])),
                d_m=float(d_col[i]),
                length_m=float(lengths[i]),
                in_ego_lane=bool(lane[i]),
                width_m=float(widths[i]),
                **_lane_of(road, float(s_col[i]), float(d_col[i])),
            )
            for i in idx
        )
        seen_ids.update(int(traffic.ids[i]) for i in idx)
        obs = Observation(
            t_s=float(t),
            ego=VehicleState(s_m=float(x[0]), v_mps=float(x[1]), a_mps2=float(x[2])),
            others=others,
            ego_length_m=cfg.ego_length_m,
            lane_boundary_d_m=traffic.right_d_m,
            lane_left_boundary_d_m=left,
            road=road,
            ego_lane_id=traffic.ego_lane_id if road is not None else None,
        )
        predictions: dict[int, Prediction] = {}
        if predictor is not None and len(idx):
            # who may matter: not wholly behind the ADS, in its lane or a lane next to it
            gap = s_col[idx] - x[0] - (0.5 * lengths[idx] + half_ego)
            wanted = idx[(gap > -(lengths[idx] + cfg.ego_length_m)) & traffic.forecast_band(d_col[idx])]
            if not traffic.recorded:
                wanted = idx  # the two-body replay forecasts the HDV at every step
            vids = [int(traffic.ids[i]) for i in wanted]
            uptos = [int(np.searchsorted(traffic.series[v][0], t + 1e-9)) for v in vids]
            ps: list[float | None] = []
            for vid, upto in zip(vids, uptos, strict=True):
                entry = estimators.get(vid)
                if entry is not None and entry[1] < upto:
                    est, nxt = entry[0], entry[1]
                    t_v, x_v = traffic.series[vid]
                    for j in range(nxt, upto):
                        est.push(float(t_v[j]), float(x_v[j, 1]))
                    entry[1] = upto
                    entry[2] = est.estimate().p_aggressive
                ps.append(entry[2] if entry is not None else None)
            if vids:
                scenes = None
                if block is not None:
                    ads = (float(x[0]), ads_d, float(x[1]), cfg.ego_length_m)
                    scenes = _scene_contexts(block, k, vids, lengths[wanted], ads)
                forecasts = _forecast(predictor, traffic, vids, uptos, pred_horizon, dt, ps, scenes)
                if followers is not None:
                    moved = zip(wanted, forecasts, strict=True)
                    forecasts = [followers.shift(int(i), k, f, float(t)) for i, f in moved]
                predictions = dict(zip(vids, forecasts, strict=True))
        res = planner.plan(obs, predictions if predictor is not None else None)
        hdv_entry = estimators.get(hdv_id)
        p_hdv = hdv_entry[2] if hdv_entry is not None else None
        rows.append(
            {
                "t_s": float(t),
                "s_ego_m": float(x[0]),
                "v_ego_mps": float(x[1]),
                "a_ego_mps2": float(x[2]),
                "a_cmd_mps2": res.accel_mps2,
                "s_hdv_m": float(hdv_s[k]),
                "v_hdv_mps": float(hdv_v[k]),
                "d_hdv_m": float(hdv_d[k]),
                "in_lane": bool(lane[0]),
                "gap_m": float(hdv_s[k]) - float(x[0]) - 0.5 * (float(lengths[0]) + cfg.ego_length_m),
                "p_aggressive": float("nan") if p_hdv is None else p_hdv,
                "state": res.state.value,
                "status": res.status.value,
                "escalated": bool(res.braking_escalated),
                "rear_limited": bool(res.rear_limited),
                "branches": int(res.branches),
                "binding_branch": int(res.binding_branch),
                "critical_id": -1 if res.critical_vehicle_id is None else int(res.critical_vehicle_id),
                "n_seen": len(idx),
                "solve_time_s": res.solve_time_s,
                "step_time_s": res.step_time_s,
            }
        )
        if recorded is not None:
            x = np.array(recorded[min(k + 1, n - 1)], dtype=float)
            continue
        x = ad @ x + bd[:, 0] * res.accel_mps2
        if x[1] < 0.0:  # the ADS stops; it does not reverse
            x[1], x[2] = 0.0, max(x[2], 0.0)
    series = pd.DataFrame(rows)
    gaps = traffic.s_m - ego_s[None, :] - 0.5 * (lengths[:, None] + cfg.ego_length_m)
    touching = None
    if traffic.recorded:  # a contact is an overlap of the bodies: where the ADS is laterally counts
        with np.errstate(invalid="ignore"):
            touching = np.abs(traffic.d_m - ego_d[None, :]) < 0.5 * (widths[:, None] + cfg.ego_width_m)
    safety = scene_safety(
        gaps,
        traffic.occupancy(traffic.s_m, traffic.d_m, DEFAULT_WIDTH_M),
        ego_v,
        traffic.v_mps,
        lengths + cfg.ego_length_m,
        touching,
    )
    for name, values in safety.items():
        if values.ndim == 1:
            series[name] = values
    series.attrs.update(
        contacts_at_fault=int(safety["contacts_at_fault"]),
        contacts_not_at_fault=int(safety["contacts_not_at_fault"]),
        n_vehicles_seen=len(seen_ids),
        n_followers_reacted=0 if followers is None else int(followers.reacting.sum()),
    )
    overlap = scenario.hdv_length_m + cfg.ego_length_m
    return Episode(
        planner=planner.name,
        predictor=predictor.name if predictor is not None else "none",
        event_id=scenario.event_id,
        population=scenario.population,
        series=series,
        metrics=episode_metrics(series, dt, overlap),
    )
