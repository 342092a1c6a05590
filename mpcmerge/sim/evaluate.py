"""Closed-loop evaluation grid: planners × predictors × prediction horizons over recorded merges.

Every episode is independent and deterministic: one recorded HDV merge, a fresh planner and a fresh
predictor (from the registries of :mod:`mpcmerge.planning.registry` and
:mod:`mpcmerge.prediction.registry`). :func:`run_grid` runs them (sequentially or on a process
pool) and returns one tidy row of metrics per episode; :func:`~mpcmerge.sim.summary.summarise`
aggregates the rows into the ``runs`` list and the paper's Table 3. Infinite values (an ADS that
never closes on a vehicle has ``min TTC = inf``) are kept as ``inf`` in the rows. The summary's
names (``summarise``, ``bootstrap_ci``, ``table3_markdown``, ...) are also importable from here.
"""

from __future__ import annotations

import functools
import math
import warnings
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from mpcmerge.data.dataset import Dataset
from mpcmerge.data.events import MergeEvent
from mpcmerge.exceptions import ConfigError
from mpcmerge.planning.base import DrivingState
from mpcmerge.planning.config import retired_keyword
from mpcmerge.planning.mpc import SolverFallbackWarning
from mpcmerge.planning.registry import DEFAULT_HORIZON_S, DEFAULT_PLANNERS, PLANNERS, make_planner
from mpcmerge.prediction.base import Predictor
from mpcmerge.prediction.registry import PREDICTORS, cached_model, make_predictor
from mpcmerge.road import Road
from mpcmerge.sim.closed_loop import Episode, ScenarioConfig, make_scenario, run_episode, uses_context
from mpcmerge.sim.seat import HUMAN, SEATS, RecordedDriver, Seat, seat_of
from mpcmerge.sim.summary import PAPER_TABLE3, TABLE3_HORIZONS_S, bootstrap_ci, summarise, table3_markdown
from mpcmerge.sim.traffic import (
    TRAFFIC_MODES,
    TrafficConfig,
    TrafficIndex,
    context_traffic,
    hdv_traffic,
    lane_left_boundary_d_m,
    mainline_lane_centres,
    recorded_traffic,
)
from mpcmerge.style.classifier import StyleClassifier

__all__ = [
    "DEFAULT_HORIZON_S",
    "EVAL_PLANNERS",
    "HUMAN",
    "PAPER_TABLE3",
    "PLANNERS",
    "PREDICTORS",
    "SEATS",
    "TABLE3_HORIZONS_S",
    "EpisodeTask",
    "bootstrap_ci",
    "events_without_seat",
    "make_planner",
    "make_predictor",
    "run_grid",
    "run_task",
    "select_events",
    "summarise",
    "table3_markdown",
]

EVAL_PLANNERS = (*PLANNERS, HUMAN)
"""The planner rows of a grid: the planners, and ``human`` (the seat's drive, :mod:`mpcmerge.sim.seat`)."""

METRIC_KEYS = (
    "collision",
    "collision_at_fault",
    "collision_not_at_fault",
    "collision_rear_end",
    "collision_rear_end_braking",
    "rear_ends_while_braking",
    "contacts_at_fault",
    "contacts_not_at_fault",
    "fallbacks",
    "escalated_steps",
    "rear_limited_steps",
    "branched_steps",
    "binding_steps",
    "min_ttc_s",
    "mean_finite_ttc_s",
    "tet_s",
    "tit_s2",
    "max_drac_mps2",
    "min_gap_in_lane_m",
    "min_rear_ttc_s",
    "min_rear_gap_m",
    "n_vehicles_seen",
    "followers_reacted",
    "mean_vehicles_perceived",
    "max_decel_mps2",
    "rms_jerk_mps3",
    "hard_braking",
    "unwarranted_hard_braking",
    "unwarranted_hard_braking_at",
    "mean_speed_mps",
    "distance_m",
    "solve_ms_median",
    "solve_ms_p99",
)


@dataclass(frozen=True)
class EpisodeTask:
    """Everything one closed-loop episode needs (picklable, independent of every other task)."""

    event: MergeEvent
    """The recorded merge."""
    hdv_track: pd.DataFrame
    """The HDV's full canonical track."""
    planner: str
    """``"rule"`` or ``"mpc"``."""
    predictor: str
    """One of :data:`PREDICTORS`."""
    horizon_s: float
    """t_p: when a predicted merge can trigger AIA [s]."""
    model_path: str | None = None
    """Checkpoint of the ``"transformer"`` predictor."""
    scenario_config: ScenarioConfig | None = None
    """ADS placement (``None``: the defaults)."""
    keep_series: bool = False
    """Return the episode's series too."""
    style_model_path: str | None = None
    """Style classifier (``classifier_*.json`` of ``mpcmerge style evaluate``) whose online estimate
    of P(aggressive) the predictor receives (``None``: no style estimate)."""
    prediction_interval_s: float | None = None
    """Refresh period of the forecast (:class:`~mpcmerge.prediction.models.refresh.RefreshingPredictor`:
    the model runs again for the HDV after this long, or at once when it leaves its forecast or
    its style estimate moves); ``None``: a new forecast every control step."""
    traffic: str = "hdv"
    """``"hdv"``: the two-body replay (the paper's protocol); ``"recorded"`` (:mod:`mpcmerge.sim.traffic`)."""
    data_folder: str | None = None
    """The data folder whose tracks recorded traffic replays (loaded once per process). In the
    two-body replay, an interaction-aware predictor's scene comes from its tracks too (the recorded
    vehicles around the HDV, :func:`~mpcmerge.sim.traffic.context_traffic`); without it (``None``)
    that scene holds the ADS alone."""
    traffic_config: TrafficConfig | None = None
    """Sensor range and followers of recorded traffic (``None``: the defaults)."""
    lane_left_d_m: float = math.inf
    """The two-body replay's left boundary of the ADS's lane, the event's target lane
    (:func:`build_tasks`; ``inf``: everything left of the merge boundary)."""
    seat: Seat | None = None
    """Recorded traffic: the seat the ADS takes (:mod:`mpcmerge.sim.seat`; ``None``: the paper's rule)."""

    def __post_init__(self) -> None:
        dt = self.prediction_interval_s
        if dt is not None and not (math.isfinite(dt) and dt >= 0):
            raise ConfigError(f"prediction_interval_s must be a finite number >= 0 or None, got {dt!r}")
        if self.traffic not in TRAFFIC_MODES:
            raise ConfigError(f"traffic must be one of {TRAFFIC_MODES}, got {self.traffic!r}")
        if self.traffic == "recorded" and self.data_folder is None:
            raise ConfigError("traffic='recorded' needs data_folder: the data folder whose tracks it replays")
        if self.seat is not None and self.traffic != "recorded":
            raise ConfigError("a seat is taken in recorded traffic only (traffic='recorded')")
        if self.planner == HUMAN and self.seat is None:
            raise ConfigError(
                "the human row replays the drive of the seat the ADS takes: it needs recorded traffic "
                "and a seat (follower or leader), not the paper's placement"
            )


@functools.lru_cache(maxsize=2)
def _cached_traffic_index(folder: str) -> TrafficIndex:
    """A data folder's tracks indexed for replay, once per process (tasks of a grid share it)."""
    from mpcmerge.data.dataset import load_dataset

    ds = load_dataset(folder)
    return TrafficIndex.from_tracks(ds.tracks, ds.events, ds.road)


@functools.lru_cache(maxsize=4)
def _cached_road(folder: str) -> Road | None:
    """A data folder's road, once per process (``None``: its source has no map)."""
    from mpcmerge.data.dataset import load_road

    return load_road(folder)


@functools.lru_cache(maxsize=4)
def _cached_style(path: str) -> StyleClassifier:
    """A style classifier loaded once per process (tasks of a grid share it; it is only read)."""
    from mpcmerge.style.persistence import load_model

    return load_model(path, StyleClassifier)


def _seat_cruise_mps(task: EpisodeTask, human: np.ndarray | None) -> float | None:
    """An ADS in a human's seat cruises at its lane's speed limit, else at the seat's starting speed.

    (The paper's 13.72 m/s belongs to its two-body placement, not to a seat in faster traffic.)
    """
    road = _cached_road(str(task.data_folder)) if task.data_folder is not None else None
    lane = int(task.event.features["target_lane"])
    if road is not None and lane in road.lane_ids:
        return road.lane(lane).speed_limit_mps
    return float(human[0, 1]) if human is not None and human[0, 1] > 0 else None


def run_task(task: EpisodeTask) -> tuple[dict[str, Any], Episode | None]:
    """Run one episode; return its tidy metrics row (and the episode if ``keep_series``)."""
    scenario = make_scenario(
        task.event, task.hdv_track, task.scenario_config, lane_left_d_m=task.lane_left_d_m, seat=task.seat
    )
    traffic = None
    cfg = scenario.config
    n = int(np.floor((scenario.t1_s - scenario.t0_s) / cfg.dt_s + 1e-9)) + 1
    times = scenario.t0_s + cfg.dt_s * np.arange(n)
    human = task.seat.states(times) if task.seat is not None else None
    v_cruise = None if task.seat is None else _seat_cruise_mps(task, human)
    planner = (
        RecordedDriver(human, task.seat.d_at(times))
        if task.planner == HUMAN and human is not None and task.seat is not None
        else make_planner(  # the paper's protocol (Table 3): the paper's laws (make_planner(paper=))
            task.planner,
            task.horizon_s,
            cfg.dt_s,
            v_cruise_mps=v_cruise,
            paper=task.traffic == "hdv",
        )
    )
    if task.traffic == "recorded":
        assert task.data_folder is not None  # checked by EpisodeTask
        index = _cached_traffic_index(str(task.data_folder))
        traffic = recorded_traffic(
            index,
            task.event,
            times,
            ego_s0_m=scenario.ego0.s_m,
            ego_length_m=cfg.ego_length_m,
            config=task.traffic_config,
            seat_id=None if task.seat is None else task.seat.vehicle_id,
            seat_s_m=None if human is None else human[:, 0],
            seat_d_m=None if task.seat is None else task.seat.d_at(times),
        )
    predictor: Predictor | None
    if task.predictor == "transformer" and task.model_path is not None:
        predictor = cached_model(str(task.model_path))
    else:  # the oracle knows every replayed vehicle's future in recorded traffic
        series = traffic.series if traffic is not None else None
        road = _cached_road(str(task.data_folder)) if task.data_folder is not None else None
        predictor = make_predictor(task.predictor, task.hdv_track, task.model_path, series=series, road=road)
    if traffic is None and task.data_folder is not None and uses_context(predictor):
        # the two-body replay: the HDV's recorded neighbours for the predictor's scene only
        scene = context_traffic(
            _cached_traffic_index(str(task.data_folder)),
            task.event,
            times,
            ego_s0_m=scenario.ego0.s_m,
            ego_length_m=cfg.ego_length_m,
        )
        traffic = hdv_traffic(
            scenario.hdv,
            scenario.hdv_length_m,
            scenario.boundary_d_m,
            times,
            scenario.t_a_s,
            context=scene,
            left_d_m=scenario.lane_left_d_m,
        )
    style = None if task.style_model_path is None else _cached_style(str(task.style_model_path))
    if predictor is not None and task.prediction_interval_s is not None:
        from mpcmerge.prediction.models.refresh import RefreshingPredictor

        predictor = RefreshingPredictor(predictor, interval_s=task.prediction_interval_s)
    with warnings.catch_warnings():
        # a failed QP solve is counted in the metrics (fallbacks), not raised
        warnings.simplefilter("ignore", SolverFallbackWarning)
        episode = run_episode(scenario, planner, predictor, style, traffic)
    row: dict[str, Any] = {
        "planner": task.planner,
        "predictor": task.predictor,
        "horizon_s": round(float(task.horizon_s), 4),
        "event_id": episode.event_id,
        "population": episode.population,
        "traffic": task.traffic,
    }
    row.update({k: episode.metrics[k] for k in METRIC_KEYS})
    row["seat"] = "paper" if task.seat is None else task.seat.kind
    row["seat_id"] = scenario.seat_id
    # progress against the human: the distance the seat's own drive covered in the same episode
    human_m = float(human[-1, 0] - human[0, 0]) if human is not None else math.nan
    row["human_distance_m"] = human_m
    row["progress_ratio"] = episode.metrics["distance_m"] / human_m if human_m > 0.1 else math.nan
    stats = getattr(predictor, "stats", None)
    if stats is not None:  # a RefreshingPredictor: how often the model ran
        row["prediction_interval_s"] = task.prediction_interval_s
        row["prediction_model_share"] = round(stats.model_share, 4)
    times = episode.metrics["time_in_state_s"]
    for state in DrivingState:
        row[f"time_{state.value}_s"] = float(times.get(state.value, 0.0))
    return row, (episode if task.keep_series else None)


def select_events(events: Sequence[MergeEvent], n: int | None) -> list[MergeEvent]:
    """The events sorted by id; with ``n``, ``n`` of them evenly spaced over that order."""
    ordered = sorted(events, key=lambda e: int(e.features["event_id"]))
    if n is None or n >= len(ordered):
        return ordered
    if n <= 0:
        raise ConfigError(f"the number of events must be positive, got {n}")
    idx = np.unique(np.linspace(0, len(ordered) - 1, n).round().astype(int))
    return [ordered[i] for i in idx]


def _settings(
    planners: Iterable[str], predictors: Iterable[str], horizons_s: Iterable[float]
) -> list[tuple[str, str, float]]:
    out: list[tuple[str, str, float]] = []
    hs = [float(h) for h in horizons_s]
    for planner in planners:
        if planner == HUMAN:  # the recorded drive: no forecast, no horizon
            out.append((HUMAN, "none", DEFAULT_HORIZON_S))
            continue
        if planner not in PLANNERS:
            raise ConfigError(f"unknown planner {planner!r}; expected one of {EVAL_PLANNERS}")
        for predictor in predictors:
            if predictor not in PREDICTORS:
                raise ConfigError(f"unknown predictor {predictor!r}; expected one of {PREDICTORS}")
            # without a prediction t_p has no effect: one run at the default
            for h in [DEFAULT_HORIZON_S] if predictor == "none" else hs:
                out.append((planner, predictor, h))
    return out


def build_tasks(
    dataset: Dataset,
    planners: Iterable[str] = DEFAULT_PLANNERS,
    predictors: Iterable[str] = ("none", "oracle", "cv"),
    horizons_s: Iterable[float] = (DEFAULT_HORIZON_S,),
    *,
    event_ids: Iterable[int] | None = None,
    n_events: int | None = None,
    model_path: str | Path | None = None,
    scenario_config: ScenarioConfig | None = None,
    keep_series: bool = False,
    style_model_path: str | Path | None = None,
    prediction_interval_s: float | None = None,
    traffic: str = "hdv",
    traffic_config: TrafficConfig | None = None,
    bounded_lane: bool = True,
    seat: str = "follower",
    unseated: list[int] | None = None,
) -> list[EpisodeTask]:
    """The tasks of a grid (see :func:`run_grid`).

    In recorded traffic the ADS takes ``seat`` (:mod:`mpcmerge.sim.seat`); an event without that
    seat (no such vehicle, or a record too short) has no task, and its id is appended to
    ``unseated`` where given (:func:`events_without_seat` lists them too). The two-body replay
    ignores ``seat``: the paper's placement.

    With ``bounded_lane`` the two-body replay's ADS lane is the event's target lane, its left
    boundary mirrored about the lane's centre (the median offset of the mainline rows in it,
    :func:`~mpcmerge.sim.traffic.mainline_lane_centres`): an HDV that goes on into the next lane
    leaves the ADS's lane (recorded traffic always has it). ``False``: everything left of the merge
    boundary is the ADS's lane, as the two-body replay had before 2026-12-18.
    """
    events = dataset.merge_events()
    if event_ids is not None:
        wanted = {int(i) for i in event_ids}
        events = [e for e in events if int(e.features["event_id"]) in wanted]
        missing = wanted - {int(e.features["event_id"]) for e in events}
        if missing:
            raise ConfigError(f"events {sorted(missing)} are not in the data folder")
    events = select_events(events, n_events)
    tracks = {
        int(str(v)): g.reset_index(drop=True) for v, g in dataset.tracks.groupby("vehicle_id", sort=True)
    }
    settings = _settings(planners, predictors, horizons_s)
    seats: dict[int, Seat | None] = {int(e.features["event_id"]): None for e in events}
    if traffic == "recorded" and seat != "paper":
        selected = [int(e.features["event_id"]) for e in events]
        seats, events = _seated(events, tracks, seat, scenario_config)
        if unseated is not None:
            unseated.extend(sorted(set(selected) - {int(e.features["event_id"]) for e in events}))
    elif seat not in SEATS:
        raise ConfigError(f"unknown seat {seat!r}; expected one of {SEATS}")
    if any(p == HUMAN for p, _, _ in settings) and (traffic != "recorded" or seat == "paper"):
        raise ConfigError(
            "the human row replays the drive of the seat the ADS takes: use traffic 'recorded' with "
            "the seat 'follower' or 'leader'"
        )
    model = None if model_path is None else str(model_path)
    centres = mainline_lane_centres(dataset.tracks) if bounded_lane else {}
    left = {  # no centres (unbounded): inf
        int(e.features["event_id"]): lane_left_boundary_d_m(
            centres, int(e.features["target_lane"]), float(e.features["boundary_d_m"])
        )
        for e in events
    }
    return [
        EpisodeTask(
            event=e,
            hdv_track=tracks[int(e.features["vehicle_id"])],
            planner=p,
            predictor=q,
            horizon_s=h,
            model_path=model,
            scenario_config=scenario_config,
            keep_series=keep_series,
            style_model_path=None if style_model_path is None else str(style_model_path),
            prediction_interval_s=prediction_interval_s,
            traffic=traffic,
            data_folder=str(dataset.folder),  # the two-body replay's scene context reads it too
            traffic_config=traffic_config,
            lane_left_d_m=left[int(e.features["event_id"])],
            seat=seats[int(e.features["event_id"])],
        )
        for (p, q, h) in settings
        for e in events
    ]


def _seated(
    events: Sequence[MergeEvent],
    tracks: dict[int, pd.DataFrame],
    seat: str,
    scenario_config: ScenarioConfig | None,
) -> tuple[dict[int, Seat | None], list[MergeEvent]]:
    """Each event's seat, and the events that have one (in order)."""
    seats: dict[int, Seat | None] = {}
    kept = []
    for e in events:
        taken = seat_of(e, seat, tracks)
        if taken is None:
            continue
        try:  # the record must cover enough of the episode
            make_scenario(e, tracks[int(e.features["vehicle_id"])], scenario_config, seat=taken)
        except ConfigError:
            continue
        seats[int(e.features["event_id"])] = taken
        kept.append(e)
    return seats, kept


def events_without_seat(
    dataset: Dataset,
    seat: str = "follower",
    *,
    n_events: int | None = None,
    scenario_config: ScenarioConfig | None = None,
) -> list[int]:
    """The ids of the selected events that have no episode in ``seat`` (recorded traffic)."""
    unseated: list[int] = []
    kw: dict[str, Any] = {"scenario_config": scenario_config, "traffic": "recorded", "seat": seat}
    build_tasks(dataset, [], n_events=n_events, unseated=unseated, **kw)
    return unseated


def _init_worker(neural: bool) -> None:
    """Give each worker process one torch thread.

    The workers already share the cores, and one HDV per call gains nothing from intra-op threads
    (2.8 ms against 8.1 ms with 2 threads when the other core was busy, default transformer).
    """
    if neural:
        import torch

        torch.set_num_threads(1)


def run_tasks(
    tasks: Sequence[EpisodeTask],
    *,
    workers: int = 1,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[pd.DataFrame, list[Episode]]:
    """Run tasks (on ``workers`` processes if > 1); rows in task order, whatever the scheduling."""
    results: list[tuple[dict[str, Any], Episode | None]] = []
    total = len(tasks)
    neural = any(t.predictor == "transformer" for t in tasks)
    if workers <= 1 or total <= 1:
        from contextlib import nullcontext

        # one torch thread, as in the workers: on shared cores more threads spin against the
        # other jobs (a recorded-traffic run took 49 s per episode instead of about 7 s)
        limit: Any = nullcontext()
        if neural:
            from mpcmerge.prediction.models.fit import thread_limit

            limit = thread_limit(1)
        with limit:
            for i, task in enumerate(tasks):
                results.append(run_task(task))
                if progress is not None:
                    progress(i + 1, total)
    else:
        with ProcessPoolExecutor(max_workers=workers, initializer=_init_worker, initargs=(neural,)) as pool:
            for i, res in enumerate(pool.map(run_task, tasks, chunksize=1)):
                results.append(res)
                if progress is not None:
                    progress(i + 1, total)
    rows = pd.DataFrame([r for r, _ in results])
    episodes = [e for _, e in results if e is not None]
    return rows, episodes


def run_grid(
    dataset: Dataset,
    planners: Iterable[str] = DEFAULT_PLANNERS,
    predictors: Iterable[str] = ("none", "oracle", "cv"),
    horizons_s: Iterable[float] = (DEFAULT_HORIZON_S,),
    event_ids: Iterable[int] | None = None,
    progress: Callable[[int, int], None] | None = None,
    *,
    n_events: int | None = None,
    workers: int = 1,
    model_path: str | Path | None = None,
    scenario_config: ScenarioConfig | None = None,
    style_model_path: str | Path | None = None,
    prediction_interval_s: float | None = None,
    traffic: str = "hdv",
    traffic_config: TrafficConfig | None = None,
    rear_guard: bool | None = None,
    bounded_lane: bool = True,
    seat: str = "follower",
) -> pd.DataFrame:
    """Run every planner × predictor × horizon on every selected event; one row per episode.

    Parameters
    ----------
    dataset
        A loaded data folder.
    planners
        Planner names (:data:`PLANNERS`).
    predictors
        Predictor names (:data:`PREDICTORS`).
    horizons_s
        Prediction horizons t_p [s]; the predictor ``"none"`` runs once, at :data:`DEFAULT_HORIZON_S`.
    event_ids
        Restrict to these events (default: all).
    progress
        Called with ``(done, total)`` episodes.
    n_events
        Keep ``n_events`` of the events, evenly spaced in id order (:func:`select_events`).
    workers
        Processes (1: sequential).
    model_path
        Checkpoint for ``"transformer"``.
    scenario_config
        ADS placement.
    style_model_path
        Style classifier for the online P(aggressive) given to the predictor (see
        :class:`EpisodeTask`).
    prediction_interval_s
        Forecast refresh period (see :class:`EpisodeTask`; ``None``: every step).
    traffic
        ``"hdv"`` (the two-body replay) or ``"recorded"`` (every recorded vehicle within sensor
        range; :mod:`mpcmerge.sim.traffic`).
    traffic_config
        Sensor range of recorded traffic.
    rear_guard
        Deprecated: no longer a switch (the MPC's close-follower rule always holds); ``True``
        warns, ``False`` is refused.
    bounded_lane
        The two-body replay's ADS lane has the target lane's left boundary (:func:`build_tasks`).
    seat
        Recorded traffic: the seat the ADS takes (:data:`~mpcmerge.sim.seat.SEATS`; default the
        recorded follower). The planner ``human`` replays that seat's drive.

    Returns
    -------
    pandas.DataFrame
        Columns ``planner, predictor, horizon_s, event_id, population, traffic`` and the metrics of
        :func:`mpcmerge.sim.closed_loop.episode_metrics` (``time_<state>_s`` for the time per state),
        in grid order (planner, predictor, horizon, event id).
    """
    if rear_guard is not None:
        retired_keyword("rear_guard", rear_guard, "run_grid", stacklevel=3)
    tasks = build_tasks(
        dataset,
        planners,
        predictors,
        horizons_s,
        event_ids=event_ids,
        n_events=n_events,
        model_path=model_path,
        scenario_config=scenario_config,
        style_model_path=style_model_path,
        prediction_interval_s=prediction_interval_s,
        traffic=traffic,
        traffic_config=traffic_config,
        bounded_lane=bounded_lane,
        seat=seat,
    )
    rows, _ = run_tasks(tasks, workers=workers, progress=progress)
    return rows
