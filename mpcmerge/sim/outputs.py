"""Closed loops written to a folder: what ``mpcmerge plan simulate | evaluate`` and the demo run.

:class:`GridSpec` holds every option of a closed-loop run (with the defaults of the command line);
:func:`simulate_to_folder` writes one planner × predictor's series and metrics, and
:func:`evaluate_to_folder` the grid's rows, ``metrics.json``, Table 3 and the Scenario figures.
Every file is written atomically (temp file + rename), and ``metrics.json`` last: a previous
run's is removed before the first write, so a folder with a ``metrics.json`` is complete. A file
that cannot be written (a full disk, a read-only folder) raises
:class:`~mpcmerge.exceptions.OutputError` naming it and leaves no temporary file.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from mpcmerge.data.io import atomic_open, jsonable, write_json, write_parquet
from mpcmerge.exceptions import ConfigError
from mpcmerge.planning.registry import DEFAULT_HORIZON_S, DEFAULT_PLANNERS
from mpcmerge.sim.evaluate import EpisodeTask, build_tasks, run_task, run_tasks
from mpcmerge.sim.summary import TABLE3_HORIZONS_S, summarise, table3_markdown
from mpcmerge.sim.traffic import TrafficConfig

__all__ = ["GridSpec", "evaluate_to_folder", "simulate_to_folder"]


@dataclass(frozen=True, kw_only=True)
class GridSpec:
    """Every option of a closed-loop run (the command line's defaults)."""

    planners: tuple[str, ...] = DEFAULT_PLANNERS
    """Planner names (:data:`~mpcmerge.planning.registry.PLANNERS`)."""
    predictors: tuple[str, ...] = ("none", "oracle", "cv")
    """Predictor names (:data:`~mpcmerge.prediction.registry.PREDICTORS`)."""
    horizons_s: tuple[float, ...] = (DEFAULT_HORIZON_S,)
    """Prediction horizons t_p [s]."""
    paper_horizons: bool = False
    """All nine horizons of the paper's Table 3 instead of :attr:`horizons_s`."""
    events: int | None = None
    """Events, evenly spaced by id (``None``: all)."""
    model: str | None = None
    """The transformer's model folder or checkpoint."""
    style_model: str | None = None
    """Style classifier whose online P(aggressive) goes to the predictors."""
    prediction_interval_s: float | None = None
    """Forecast refresh period (``None``: every control step)."""
    traffic: str = "hdv"
    """``"hdv"`` (the two-body replay) or ``"recorded"``."""
    sensor_range_m: float = 150.0
    """Recorded traffic's perception range [m]."""
    bounded_lane: bool = True
    """The two-body replay's ADS lane ends at the target lane's left boundary
    (:func:`~mpcmerge.sim.evaluate.build_tasks`; ``False``: everything left of the merge boundary)."""
    seat: str = "follower"
    """Recorded traffic: the seat the ADS takes (:data:`~mpcmerge.sim.seat.SEATS`)."""
    followers: str = "reactive"
    """Recorded traffic: how the replayed vehicles respond to the ADS
    (:data:`~mpcmerge.sim.followers.FOLLOWER_MODES`)."""
    workers: int = 2
    """Processes (1: sequential)."""
    n_boot: int = 1000
    """Bootstrap resamples of the summary."""
    seed: int = 0
    """Bootstrap seed."""
    figures: bool = True
    """Draw the Scenario figures (two-body grids with the rule planner without prediction)."""

    def __post_init__(self) -> None:
        for name in ("planners", "predictors", "horizons_s"):
            object.__setattr__(self, name, tuple(getattr(self, name)))
        if self.workers < 1:
            raise ConfigError(f"GridSpec.workers must be at least 1, got {self.workers!r}")

    @property
    def horizons(self) -> tuple[float, ...]:
        """The horizons run [s]."""
        return tuple(round(h, 2) for h in TABLE3_HORIZONS_S) if self.paper_horizons else self.horizons_s

    def settings(self) -> dict[str, Any]:
        """The options as a JSON-able mapping (a cache key, the ``config`` of ``metrics.json``)."""
        return jsonable(asdict(self))

    def tasks(
        self, data: str | Path, *, keep_series: bool = False, unseated: list[int] | None = None
    ) -> list[EpisodeTask]:
        """The episodes of this run on a data folder (``unseated``: gets the events without a seat)."""
        from mpcmerge.data.dataset import load_dataset

        return build_tasks(
            load_dataset(data),
            self.planners,
            self.predictors,
            self.horizons,
            n_events=self.events,
            model_path=self.model,
            keep_series=keep_series,
            style_model_path=self.style_model,
            prediction_interval_s=self.prediction_interval_s,
            traffic=self.traffic,
            traffic_config=TrafficConfig(sensor_range_m=self.sensor_range_m, followers=self.followers),
            bounded_lane=self.bounded_lane,
            seat=self.seat,
            unseated=unseated,
        )


def simulate_to_folder(
    data: str | Path, out: str | Path, spec: GridSpec, *, progress: Callable[[int, int], None] | None = None
) -> dict[str, Any]:
    """One planner × predictor × horizon over the events: ``series.parquet`` and ``metrics.json``.

    Returns
    -------
    dict
        The ``metrics.json`` written (``runs`` and one record per episode), with ``written`` (the
        files) and ``wall_s``.

    Raises
    ------
    ConfigError
        If ``spec`` holds more than one planner, predictor or horizon, or on a bad option.
    """
    t0 = time.perf_counter()
    if len(spec.planners) != 1 or len(spec.predictors) != 1 or len(spec.horizons) != 1:
        raise ConfigError("simulate_to_folder runs one planner, one predictor and one horizon")
    tasks = spec.tasks(data, keep_series=True)
    rows, episodes = run_tasks(tasks, workers=spec.workers, progress=progress)
    out = Path(out)
    _unmark(out)
    series = pd.concat(
        [e.series.assign(event_id=e.event_id, population=e.population) for e in episodes], ignore_index=True
    )
    write_parquet(series, out / "series.parquet")
    summary = summarise(rows, n_boot=spec.n_boot, seed=spec.seed)
    metrics = jsonable(
        {
            "traffic": spec.traffic,
            "planner": spec.planners[0],
            "predictor": spec.predictors[0],
            "prediction_horizon_s": spec.horizons[0],
            "data": str(data),
            "runs": summary["runs"],
            "episodes": rows.to_dict(orient="records"),
        }
    )
    write_json(metrics, out / "metrics.json")
    return {**metrics, "written": ["series.parquet", "metrics.json"], "wall_s": time.perf_counter() - t0}


def evaluate_to_folder(
    data: str | Path, out: str | Path, spec: GridSpec, *, progress: Callable[[int, int], None] | None = None
) -> dict[str, Any]:
    """The grid: ``episodes.parquet`` and ``metrics.json``, and Table 3 for the two-body replay.

    Table 3 is ``table3.json`` and ``table3.md``; the Scenario figures are drawn too (two-body
    grids with the rule planner without prediction).

    Returns
    -------
    dict
        The ``metrics.json`` written (``runs``, ``table3`` for the two-body replay, ``config``),
        with ``table3_markdown``, ``written`` (the files) and ``wall_s``.
    """
    from mpcmerge.sim.figures import choose_scenario_event, plot_scenario

    t0 = time.perf_counter()
    unseated: list[int] = []
    tasks = spec.tasks(data, unseated=unseated)
    rows, _ = run_tasks(tasks, workers=spec.workers, progress=progress)
    out = Path(out)
    _unmark(out)
    write_parquet(rows, out / "episodes.parquet")
    summary = jsonable(summarise(rows, n_boot=spec.n_boot, seed=spec.seed))
    summary["config"] = {
        **spec.settings(),
        "data": str(data),
        "sensor_range_m": spec.sensor_range_m if spec.traffic == "recorded" else None,
        "followers": spec.followers if spec.traffic == "recorded" else None,
        "n_events_run": int(rows["event_id"].nunique()),
        "events_without_seat": unseated,
        "horizons_s": [float(h) for h in spec.horizons],
    }
    two_body = spec.traffic == "hdv"  # Table 3 and the Scenario figures are the paper's protocol
    written = ["metrics.json", "episodes.parquet"]
    markdown = ""
    if two_body:
        write_json(summary["table3"], out / "table3.json")
        with_prediction = [q for q in spec.predictors if q != "none"] or ["oracle"]
        markdown = "\n".join(table3_markdown(summary, predictor=q) for q in with_prediction)
        with atomic_open(out / "table3.md", "w") as fh:
            fh.write(markdown)
        written += ["table3.json", "table3.md"]
    else:
        summary.pop("table3")
    if two_body and spec.figures and "rule" in spec.planners and "none" in spec.predictors:
        by_id = {int(t.event.features["event_id"]): t for t in tasks}
        for pop in ("aggressive", "normal"):
            eid = choose_scenario_event(rows, pop)
            if eid is None:
                continue
            base = by_id[eid]
            _, rta = run_task(EpisodeTask(base.event, base.hdv_track, "rule", "none", 10.0, keep_series=True))
            _, aia = run_task(
                EpisodeTask(base.event, base.hdv_track, "mpc", "oracle", 10.0, keep_series=True)
            )
            assert rta is not None
            assert aia is not None
            path = out / f"planning_scenario_{pop}.png"
            plot_scenario(
                rta,
                aia,
                path,
                title=f"{pop} HDV, event {eid}: RTA (rule, no prediction) vs AIA (MPC + oracle, t_p 10 s)",
            )
            written.append(path.name)
    if two_body and spec.figures and {"mpc", "cmpc"} <= set(spec.planners):
        drawn = _contingency_figure(rows, tasks, out)
        if drawn is not None:
            written.append(drawn.name)
    write_json(summary, out / "metrics.json")  # last: its presence means the folder is complete
    return {**summary, "table3_markdown": markdown, "written": written, "wall_s": time.perf_counter() - t0}


def _unmark(out: Path) -> None:
    """Remove a previous run's ``metrics.json`` before writing anything (written last again).

    A run that fails part-way (a full disk, a kill) then leaves no ``metrics.json`` beside files
    of two runs, so the folder does not look complete.

    Raises
    ------
    OutputError
        If it cannot be removed (a read-only folder).
    """
    from mpcmerge.data.io import output_error

    try:
        (out / "metrics.json").unlink(missing_ok=True)
    except OSError as exc:
        raise output_error(out / "metrics.json", exc) from exc


def _contingency_figure(rows: pd.DataFrame, tasks: list[EpisodeTask], out: Path) -> Path | None:
    """``planning_contingency.png``: the MPC and the contingency MPC on one event, side by side.

    The event (of the grid's predictor with the most branched steps) where the contingency MPC
    cut the time with TTC below 3 s the most; if it cut it nowhere, where it raised it the most
    (the figure then shows where it does not help). ``None`` when the grid has no branched step.
    """
    from dataclasses import replace

    from mpcmerge.sim.figures import plot_scenario

    if "branched_steps" not in rows:
        return None
    c = rows[rows["planner"] == "cmpc"]
    if not len(c) or int(c["branched_steps"].sum()) == 0:
        return None
    predictor = str(c.groupby("predictor")["branched_steps"].sum().idxmax())
    key = ["event_id", "horizon_s"]
    pair = c[c["predictor"] == predictor].merge(
        rows[(rows["planner"] == "mpc") & (rows["predictor"] == predictor)], on=key, suffixes=("_c", "_m")
    )
    pair = pair[pair["branched_steps_c"] > 0]
    if not len(pair):
        return None
    gain = (pair["tet_s_m"] - pair["tet_s_c"]).to_numpy(dtype=float)
    pick = int(np.argmax(gain)) if gain.max() > 0 else int(np.argmin(gain))
    eid, horizon = int(pair["event_id"].iloc[pick]), float(pair["horizon_s"].iloc[pick])
    base = next(
        t
        for t in tasks
        if int(t.event.features["event_id"]) == eid and t.predictor == predictor and t.horizon_s == horizon
    )
    _, single = run_task(replace(base, planner="mpc", keep_series=True))
    _, branched = run_task(replace(base, planner="cmpc", keep_series=True))
    assert single is not None
    assert branched is not None
    path = out / "planning_contingency.png"
    verdict = "cuts" if gain[pick] > 0 else "does not cut"
    plot_scenario(
        single,
        branched,
        path,
        labels=(f"mpc + {predictor}", f"cmpc + {predictor}"),
        title=(
            f"event {eid}: the contingency MPC {verdict} the time below TTC 3 s "
            f"({pair['tet_s_m'].iloc[pick]:.1f} s → {pair['tet_s_c'].iloc[pick]:.1f} s; "
            "ticks: steps with a contingency branch)"
        ),
    )
    return path
