"""Closed-loop evaluation grid: planners × predictors × prediction horizons over recorded merges.

Every episode is independent and deterministic: one recorded HDV merge (its own track only), a fresh
planner and a fresh predictor. :func:`run_grid` runs them (sequentially or on a process pool) and
returns one tidy row of metrics per episode; :func:`summarise` aggregates the rows into the
``runs`` list and the paper's Table 3 (with bootstrap confidence intervals over episodes).

Infinite values (an episode whose ADS never closes on the HDV in its lane has ``min TTC = inf``)
are kept as ``inf`` in the rows; quantiles use the ``inverted_cdf`` method (an observed value,
never an interpolation between ``inf`` and a number), and every ``inf`` becomes ``null`` in JSON
("never closing").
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
from mpcmerge.planning.mpc import SolverFallbackWarning
from mpcmerge.planning.registry import DEFAULT_HORIZON_S, PLANNERS, make_planner
from mpcmerge.prediction.base import Predictor
from mpcmerge.prediction.registry import PREDICTORS, cached_model, make_predictor
from mpcmerge.sim.closed_loop import Episode, ScenarioConfig, make_scenario, run_episode
from mpcmerge.sim.traffic import TRAFFIC_MODES, TrafficConfig, TrafficIndex, recorded_traffic
from mpcmerge.style.classifier import StyleClassifier

__all__ = [
    "DEFAULT_HORIZON_S",
    "PAPER_TABLE3",
    "PLANNERS",
    "PREDICTORS",
    "TABLE3_HORIZONS_S",
    "EpisodeTask",
    "bootstrap_ci",
    "make_planner",
    "make_predictor",
    "run_grid",
    "run_task",
    "select_events",
    "summarise",
    "table3_markdown",
]

TABLE3_HORIZONS_S = (10 / 3, 20 / 3, 10.0, 40 / 3, 50 / 3, 20.0, 70 / 3, 80 / 3, 30.0)
"""The prediction horizons of the paper's Table 3 [s]."""
PAPER_TABLE3: dict[str, dict[str, float]] = {
    "without": {"normal": 101.6988, "aggressive": 90.4932},
    "3.33": {"normal": 209.0554, "aggressive": 151.3918},
    "6.67": {"normal": 373.1847, "aggressive": 278.9912},
    "10": {"normal": 383.8816, "aggressive": 300.4004},
    "13.33": {"normal": 342.8960, "aggressive": 298.7944},
    "16.67": {"normal": 340.0593, "aggressive": 300.0429},
    "20": {"normal": 338.4308, "aggressive": 289.9127},
    "23.33": {"normal": 337.2220, "aggressive": 267.4048},
    "26.67": {"normal": 336.4743, "aggressive": 272.5936},
    "30": {"normal": 334.6756, "aggressive": 280.0317},
}
"""The paper's Table 3 ("TTC of ADS" [s]) by prediction horizon and population."""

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
    "min_ttc_s",
    "mean_finite_ttc_s",
    "tet_s",
    "tit_s2",
    "max_drac_mps2",
    "min_gap_in_lane_m",
    "min_rear_ttc_s",
    "min_rear_gap_m",
    "n_vehicles_seen",
    "mean_vehicles_perceived",
    "max_decel_mps2",
    "rms_jerk_mps3",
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
    """Refresh period of the forecast (:class:`~mpcmerge.prediction.refresh.RefreshingPredictor`:
    the model runs again for the HDV after this long, or at once when it leaves its forecast or
    its style estimate moves); ``None``: a new forecast every control step."""
    traffic: str = "hdv"
    """``"hdv"``: the two-body replay (the paper's protocol); ``"recorded"``: every recorded vehicle
    within sensor range replays its record (:mod:`mpcmerge.sim.traffic`)."""
    data_folder: str | None = None
    """The data folder whose tracks recorded traffic replays (loaded once per process)."""
    traffic_config: TrafficConfig | None = None
    """Sensor range of recorded traffic (``None``: the defaults)."""
    rear_guard: bool = True
    """The MPC's :attr:`~mpcmerge.planning.mpc.MPCConfig.rear_guard` (comfort braking for a close
    follower when it keeps clear of the vehicles ahead)."""

    def __post_init__(self) -> None:
        dt = self.prediction_interval_s
        if dt is not None and not (math.isfinite(dt) and dt >= 0):
            raise ConfigError(f"prediction_interval_s must be a finite number >= 0 or None, got {dt!r}")
        if self.traffic not in TRAFFIC_MODES:
            raise ConfigError(f"traffic must be one of {TRAFFIC_MODES}, got {self.traffic!r}")
        if self.traffic == "recorded" and self.data_folder is None:
            raise ConfigError("traffic='recorded' needs data_folder: the data folder whose tracks it replays")


@functools.lru_cache(maxsize=2)
def _cached_traffic_index(folder: str) -> TrafficIndex:
    """A data folder's tracks indexed for replay, once per process (tasks of a grid share it)."""
    from mpcmerge.data.dataset import load_dataset

    ds = load_dataset(folder)
    return TrafficIndex.from_tracks(ds.tracks, ds.events)


@functools.lru_cache(maxsize=4)
def _cached_style(path: str) -> StyleClassifier:
    """A style classifier loaded once per process (tasks of a grid share it; it is only read)."""
    from mpcmerge.style.persistence import load_model

    return load_model(path, StyleClassifier)


def run_task(task: EpisodeTask) -> tuple[dict[str, Any], Episode | None]:
    """Run one episode; return its tidy metrics row (and the episode if ``keep_series``)."""
    scenario = make_scenario(task.event, task.hdv_track, task.scenario_config)
    planner = make_planner(task.planner, task.horizon_s, scenario.config.dt_s, rear_guard=task.rear_guard)
    traffic = None
    if task.traffic == "recorded":
        assert task.data_folder is not None  # checked by EpisodeTask
        index = _cached_traffic_index(str(task.data_folder))
        cfg = scenario.config
        n = int(np.floor((scenario.t1_s - scenario.t0_s) / cfg.dt_s + 1e-9)) + 1
        traffic = recorded_traffic(
            index,
            task.event,
            scenario.t0_s + cfg.dt_s * np.arange(n),
            ego_s0_m=scenario.ego0.s_m,
            ego_length_m=cfg.ego_length_m,
            config=task.traffic_config,
        )
    predictor: Predictor | None
    if task.predictor == "transformer" and task.model_path is not None:
        predictor = cached_model(str(task.model_path))
    else:  # the oracle knows every replayed vehicle's future in recorded traffic
        series = traffic.series if traffic is not None else None
        predictor = make_predictor(task.predictor, task.hdv_track, task.model_path, series=series)
    style = None if task.style_model_path is None else _cached_style(str(task.style_model_path))
    if predictor is not None and task.prediction_interval_s is not None:
        from mpcmerge.prediction.refresh import RefreshingPredictor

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
    stats = getattr(predictor, "stats", None)
    if not task.rear_guard:
        row["rear_guard"] = False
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
        if planner not in PLANNERS:
            raise ConfigError(f"unknown planner {planner!r}; expected one of {PLANNERS}")
        for predictor in predictors:
            if predictor not in PREDICTORS:
                raise ConfigError(f"unknown predictor {predictor!r}; expected one of {PREDICTORS}")
            # without a prediction t_p has no effect: one run at the default
            for h in [DEFAULT_HORIZON_S] if predictor == "none" else hs:
                out.append((planner, predictor, h))
    return out


def build_tasks(
    dataset: Dataset,
    planners: Iterable[str] = PLANNERS,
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
    rear_guard: bool = True,
) -> list[EpisodeTask]:
    """The tasks of a grid (see :func:`run_grid`)."""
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
    model = None if model_path is None else str(model_path)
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
            data_folder=str(dataset.folder) if traffic == "recorded" else None,
            traffic_config=traffic_config,
            rear_guard=rear_guard,
        )
        for (p, q, h) in settings
        for e in events
    ]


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
    if workers <= 1 or total <= 1:
        for i, task in enumerate(tasks):
            results.append(run_task(task))
            if progress is not None:
                progress(i + 1, total)
    else:
        neural = any(t.predictor == "transformer" for t in tasks)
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
    planners: Iterable[str] = PLANNERS,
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
    rear_guard: bool = True,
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
        The MPC's rear guard (:attr:`~mpcmerge.planning.mpc.MPCConfig.rear_guard`).

    Returns
    -------
    pandas.DataFrame
        Columns ``planner, predictor, horizon_s, event_id, population, traffic`` and the metrics of
        :func:`mpcmerge.sim.closed_loop.episode_metrics` (``time_<state>_s`` for the time per state),
        in grid order (planner, predictor, horizon, event id).
    """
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
        rear_guard=rear_guard,
    )
    rows, _ = run_tasks(tasks, workers=workers, progress=progress)
    return rows


# ---------------------------------------------------------------------------------------------- summary


def _finite_or_none(x: float) -> float | None:
    x = float(x)
    return round(x, 4) if math.isfinite(x) else None


def _quantile(x: np.ndarray, q: float) -> float:
    if len(x) == 0:
        return float("nan")
    return float(np.quantile(x, q, method="inverted_cdf"))


def bootstrap_ci(
    values: np.ndarray,
    stat: Callable[[np.ndarray], float],
    *,
    n_boot: int = 1000,
    level: float = 0.95,
    seed: int = 0,
) -> tuple[float, float, float]:
    """``(estimate, low, high)``: a statistic and its percentile-bootstrap interval over the values.

    Resamples with a fresh ``numpy.random.default_rng(seed)`` (the same numbers every call); the
    interval's bounds are observed bootstrap statistics (``inverted_cdf``), so they may be ``inf``.
    """
    values = np.asarray(values, dtype=float)
    if len(values) == 0:
        nan = float("nan")
        return nan, nan, nan
    est = float(stat(values))
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(values), size=(n_boot, len(values)))
    boots = np.array([stat(values[i]) for i in idx])
    alpha = (1 - level) / 2
    lo = float(np.quantile(boots, alpha, method="inverted_cdf"))
    hi = float(np.quantile(boots, 1 - alpha, method="inverted_cdf"))
    return est, min(lo, est), max(hi, est)


def _ci_dict(
    values: np.ndarray, stat: Callable[[np.ndarray], float], n_boot: int, seed: int
) -> dict[str, Any]:
    est, lo, hi = bootstrap_ci(values, stat, n_boot=n_boot, seed=seed)
    return {
        "estimate": _finite_or_none(est),
        "ci95": [_finite_or_none(lo), _finite_or_none(hi)],
        "n": len(values),
    }


def _median(x: np.ndarray) -> float:
    return _quantile(x, 0.5)


def _mean(x: np.ndarray) -> float:
    return float(np.mean(x))


def _count(g: pd.DataFrame, column: str) -> int:
    return int(g[column].sum()) if column in g else 0


def _run_entry(g: pd.DataFrame) -> dict[str, Any]:
    ttc = g["min_ttc_s"].to_numpy(dtype=float)
    rear = g["min_rear_ttc_s"].to_numpy(dtype=float) if "min_rear_ttc_s" in g else np.full(len(g), np.inf)
    return {
        "traffic": str(g["traffic"].iloc[0]) if "traffic" in g else "hdv",
        "planner": str(g["planner"].iloc[0]),
        "predictor": str(g["predictor"].iloc[0]),
        "n_episodes": len(g),
        "collisions": int(g["collision"].sum()),
        "collisions_at_fault": _count(g, "collision_at_fault"),
        "collisions_not_at_fault": _count(g, "collision_not_at_fault"),
        "collisions_rear_end": _count(g, "collision_rear_end"),
        "collisions_rear_end_braking": _count(g, "collision_rear_end_braking"),
        "fallbacks": int(g["fallbacks"].sum()),
        "escalated_steps": _count(g, "escalated_steps"),
        "rear_limited_steps": _count(g, "rear_limited_steps"),
        "n_vehicles_seen": round(float(g["n_vehicles_seen"].mean()), 2) if "n_vehicles_seen" in g else 1.0,
        "min_ttc_s": {"p10": _finite_or_none(_quantile(ttc, 0.1)), "median": _finite_or_none(_median(ttc))},
        "rear_ttc_s": {
            "p10": _finite_or_none(_quantile(rear, 0.1)),
            "median": _finite_or_none(_median(rear)),
        },
        "tet_s": {"mean": round(float(g["tet_s"].mean()), 4)},
        "max_decel_mps2": {"p95": round(float(np.percentile(g["max_decel_mps2"], 95)), 4)},
        "rms_jerk_mps3": {"mean": round(float(g["rms_jerk_mps3"].mean()), 4)},
        "solve_ms": {
            "median": round(float(g["solve_ms_median"].median()), 4),
            "p99": round(float(np.percentile(g["solve_ms_p99"], 99)), 4),
        },
    }


def _horizon_key(h: float | None) -> str:
    if h is None:
        return "without"
    return f"{h:.2f}".rstrip("0").rstrip(".")


def summarise(rows: pd.DataFrame, *, n_boot: int = 1000, seed: int = 0) -> dict[str, Any]:
    """The ``runs`` list and Table 3 of a grid's rows (see :func:`run_grid`).

    ``runs``: one entry per traffic × planner × predictor at t_p = :data:`DEFAULT_HORIZON_S`
    (predictor ``"none"`` has no t_p), with ``min_ttc_s`` quantiles over episodes of the
    per-episode minimum TTC to any vehicle ahead in the lane (``null``: infinite, the ADS never
    closes on one), ``rear_ttc_s`` likewise of the follower's TTC to the ADS, ``collisions``
    (episodes with any overlap) split into ``collisions_at_fault`` (the ADS ran into a vehicle
    ahead in its lane) and ``collisions_not_at_fault`` (episodes may have both), of those
    ``collisions_rear_end`` (a follower ran into the ADS) and ``collisions_rear_end_braking`` (one
    began within a second of the ADS braking harder than 1 m/s²),
    ``n_vehicles_seen`` (mean over episodes of the distinct vehicles perceived),
    ``solve_ms.median`` the median of the per-episode medians and ``solve_ms.p99`` the 99th
    percentile of the per-episode 99th percentiles.

    ``table3``: per planner, predictor, horizon (``null`` = without prediction) and population
    (``normal``, ``aggressive``, and ``all``), with 95 % percentile-bootstrap intervals over
    episodes (``n_boot`` resamples, ``numpy.random.default_rng(seed)``):

    * ``agg_ttc_s``: mean over episodes of the per-episode mean of the finite TTC values while
      the HDV is in the ADS's lane (episodes without any finite value are left out; ``n`` counts
      the rest) — our operational reading of the paper's "TTC of ADS";
    * ``min_ttc_median_s``: median over episodes of the per-episode minimum TTC;
    * ``tet_mean_s``: mean TET (TTC* = 3 s);
    * ``collisions``: count, and rate with its interval.
    """
    if rows.empty:
        raise ConfigError("no episodes to summarise")
    runs = []
    keys = ["traffic", "planner", "predictor"] if "traffic" in rows else ["planner", "predictor"]
    for _, group in rows.groupby(keys, sort=False):
        g = group[(group["predictor"] == "none") | np.isclose(group["horizon_s"], DEFAULT_HORIZON_S)]
        if len(g):
            runs.append(_run_entry(g))
    table_rows = []
    cell = 0
    for (planner, predictor, horizon), g in rows.groupby(["planner", "predictor", "horizon_s"], sort=False):
        pops = [p for p in ("normal", "aggressive") if (g["population"] == p).any()]
        for pop in [*pops, "all"]:
            h = g if pop == "all" else g[g["population"] == pop]
            agg = h["mean_finite_ttc_s"].to_numpy(dtype=float)
            agg = agg[np.isfinite(agg)]
            coll = h["collision"].to_numpy(dtype=float)
            cell += 1
            table_rows.append(
                {
                    "planner": planner,
                    "predictor": predictor,
                    "horizon_s": None if predictor == "none" else float(str(horizon)),
                    "population": pop,
                    "n_episodes": len(h),
                    "agg_ttc_s": _ci_dict(agg, _mean, n_boot, seed + cell),
                    "min_ttc_median_s": _ci_dict(
                        h["min_ttc_s"].to_numpy(dtype=float), _median, n_boot, seed + cell
                    ),
                    "tet_mean_s": _ci_dict(h["tet_s"].to_numpy(dtype=float), _mean, n_boot, seed + cell),
                    "collisions": {
                        "count": int(coll.sum()),
                        "rate": _ci_dict(coll, _mean, n_boot, seed + cell),
                    },
                }
            )
    return {
        "runs": runs,
        "table3": {
            "definition": (
                "agg_ttc_s = mean over episodes of the per-episode mean of finite TTC values (eq. 24) "
                "while the HDV is in the ADS's lane; min_ttc_median_s = median of per-episode minimum "
                "TTC (null: infinite); tet_mean_s = mean TET at TTC* = 3 s; 95% percentile bootstrap "
                "over episodes"
            ),
            "n_boot": n_boot,
            "seed": seed,
            "rows": table_rows,
            "paper": PAPER_TABLE3,
        },
    }


def _fmt(x: float | None, nd: int = 2) -> str:
    return "∞" if x is None else f"{x:.{nd}f}"


def _fmt_ci(d: dict[str, Any], nd: int = 2) -> str:
    lo, hi = d["ci95"]
    return f"{_fmt(d['estimate'], nd)} [{_fmt(lo, nd)}, {_fmt(hi, nd)}]"


def table3_markdown(summary: dict[str, Any], predictor: str = "oracle") -> str:
    """Table 3 as Markdown: the paper's value beside ours, per horizon, planner and population."""
    rows = summary["table3"]["rows"]
    lines = [
        f"Aggregate TTC [s] (mean of in-lane finite TTC per episode, mean over episodes, 95 % CI); "
        f"predictor `{predictor}` for the horizons.",
        "",
        "| t_p [s] | population | paper | planner | n | agg. TTC | min TTC median | TET mean [s] "
        "| collisions |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    keyed = {}
    for r in rows:
        if r["predictor"] in ("none", predictor):
            keyed[(_horizon_key(r["horizon_s"]), r["population"], r["planner"])] = r
    horizon_keys = ["without", *sorted({k[0] for k in keyed if k[0] != "without"}, key=float)]
    for hk in horizon_keys:
        for pop in ("normal", "aggressive", "all"):
            for planner in PLANNERS:
                r = keyed.get((hk, pop, planner))
                if r is None:
                    continue
                paper = PAPER_TABLE3.get(hk, {}).get(pop)
                coll = r["collisions"]
                paper_s = "—" if paper is None else f"{paper:.2f}"
                lines.append(
                    f"| {hk} | {pop} | {paper_s} | {planner} | {r['n_episodes']} | "
                    f"{_fmt_ci(r['agg_ttc_s'])} | {_fmt_ci(r['min_ttc_median_s'])} | "
                    f"{_fmt_ci(r['tet_mean_s'])} | {coll['count']} ({_fmt_ci(coll['rate'])}) |"
                )
    return "\n".join(lines) + "\n"
