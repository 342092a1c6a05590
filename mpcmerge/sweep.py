"""Large closed-loop grids through one interface: ``mpcmerge sweep`` on a process pool or on Ray.

A :class:`Sweep` is the cartesian product events × planners × predictors × horizons × parameters,
where "parameters" are :class:`~mpcmerge.sim.closed_loop.ScenarioConfig` fields given as lists
(``{"merge_gap_m": [1, 2, 4], "v0_mps": [12, 14]}`` → six ADS placements per episode). Every
cell is one :class:`~mpcmerge.sim.evaluate.EpisodeTask` with a stable key (:func:`cell_key`), e.g.
``mpc/oracle/h=10.0/e=17/merge_gap_m=4.0``.

:func:`run_sweep` writes into one output folder:

* ``rows.jsonl``: one line per finished cell, appended (flushed and fsynced) as each cell finishes.
  A rerun reads the finished keys and runs only the rest, so an interrupted sweep resumes without
  redoing finished cells; a partially written last line (a crash mid-write) is dropped. Lines are
  Python's JSON (``Infinity`` for a never-closing TTC, ``NaN`` where a metric is undefined).
* ``rows.parquet`` and ``summary.json``: written atomically at the end, from ``rows.jsonl``, rows
  sorted by cell key: the same rows on either backend, with any number of workers, resumed or not
  (only the wall-clock columns ``solve_ms_*`` vary between runs).
* ``sweep.json``: the data folder's key and the model paths the rows were made with (a rerun with
  another data folder or model into the same folder is refused), the hashes of the code versions
  that wrote rows (a change only warns) and the last run's spec.

Importing this module is cheap: pandas, the planners and Ray are imported when a sweep runs.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import itertools
import json
import logging
import math
import os
import signal
import sys
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from mpcmerge.exceptions import ConfigError, DataFormatError

if TYPE_CHECKING:
    import pandas as pd

    from mpcmerge.data.dataset import Dataset
    from mpcmerge.data.events import MergeEvent
    from mpcmerge.sim.closed_loop import ScenarioConfig
    from mpcmerge.sim.evaluate import EpisodeTask

__all__ = [
    "CONTEXT_FILE",
    "PARQUET_FILE",
    "ROWS_FILE",
    "SUMMARY_FILE",
    "Backend",
    "Cell",
    "Sweep",
    "SweepResult",
    "add_commands",
    "cell_key",
    "cmd_sweep",
    "parse_param",
    "read_rows",
    "run_sweep",
    "scenario_params",
]

log = logging.getLogger(__name__)

ROWS_FILE = "rows.jsonl"
"""One JSON line per finished cell, appended as cells finish."""
PARQUET_FILE = "rows.parquet"
"""The consolidated rows (sorted by cell key)."""
SUMMARY_FILE = "summary.json"
""":func:`~mpcmerge.sim.evaluate.summarise` per parameter combination."""
CONTEXT_FILE = "sweep.json"
"""What the rows were made from (data key, models) and the last run's spec."""
_LOCK_FILE = ".sweep.lock"
_FORMAT = "mpcmerge-sweep/1"
_DISTRIBUTED_HINT = 'the Ray backend needs Ray: pip install "mpcmerge[distributed]"'

Backend = Literal["process", "ray"]
"""Where the cells run: a local process pool or Ray."""


# -------------------------------------------------------------------------------------------- the spec


def scenario_params() -> tuple[str, ...]:
    """The :class:`~mpcmerge.sim.closed_loop.ScenarioConfig` fields a sweep can vary (the numeric ones)."""
    from mpcmerge.sim.closed_loop import ScenarioConfig

    default = ScenarioConfig()
    return tuple(
        f.name
        for f in dataclasses.fields(ScenarioConfig)
        if isinstance(getattr(default, f.name), int | float)
        and not isinstance(getattr(default, f.name), bool)
    )


def _number(text: str, what: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise ConfigError(f"{what}: {text!r} is not a number") from None
    if not math.isfinite(value):
        raise ConfigError(f"{what}: {text!r} is not a finite number")
    return value


def parse_param(text: str) -> tuple[str, tuple[float, ...]]:
    """Parse one ``--param`` value, ``NAME=V1,V2,...`` (a ScenarioConfig field and its values).

    Raises
    ------
    ConfigError
        If it is not ``NAME=V1[,V2...]``, the name is not a field of :func:`scenario_params`, or a
        value is not a finite number or repeats.
    """
    name, sep, values = text.partition("=")
    name = name.strip()
    if not sep or not name or not values.strip():
        raise ConfigError(f"--param {text!r}: expected NAME=V1,V2,... (e.g. merge_gap_m=1,2,4)")
    parsed = tuple(_number(v.strip(), f"--param {name}") for v in values.split(","))
    _check_param(name, parsed)
    return name, parsed


def _check_param(name: str, values: Sequence[float]) -> None:
    known = scenario_params()
    if name not in known:
        raise ConfigError(
            f"unknown sweep parameter {name!r}; expected a ScenarioConfig field, one of {known}"
        )
    if not values:
        raise ConfigError(f"sweep parameter {name!r} has no values")
    if len(set(values)) != len(values):
        raise ConfigError(f"sweep parameter {name!r} repeats a value: {list(values)}")


def _unique(values: Iterable[Any], what: str) -> tuple[Any, ...]:
    out = tuple(values)
    if not out:
        raise ConfigError(f"a sweep needs at least one {what}")
    seen = set()
    for v in out:
        if v in seen:
            raise ConfigError(f"{what} {v!r} is given twice")
        seen.add(v)
    return out


@dataclass(frozen=True)
class Sweep:
    """A closed-loop grid: events × planners × predictors × horizons × scenario parameters.

    Sequences are stored as tuples, ``params`` as a dict sorted by name. The predictor
    ``"none"`` runs once per event and parameter combination, at t_p = 10 s (without a prediction
    t_p has no effect), as in :func:`~mpcmerge.sim.evaluate.build_tasks`.

    Raises
    ------
    ConfigError
        On an unknown planner, predictor or parameter, a repeated or non-finite value, a
        non-positive horizon or event count, or the transformer predictor without ``model_path``.
    """

    data: str
    """The data folder (``mpcmerge data simulate | read``)."""
    planners: Sequence[str] = ("rule", "mpc")
    """Planner names (:data:`~mpcmerge.sim.evaluate.PLANNERS`); stored as a tuple."""
    predictors: Sequence[str] = ("none", "oracle", "cv")
    """Predictor names (:data:`~mpcmerge.sim.evaluate.PREDICTORS`); stored as a tuple."""
    horizons_s: Sequence[float] = (10.0,)
    """Prediction horizons t_p [s]; stored as a tuple."""
    n_events: int | None = None
    """Keep this many events, evenly spaced in id order (``None``: all)."""
    event_ids: Sequence[int] | None = None
    """Restrict to these events (applied before ``n_events``); stored as a tuple."""
    params: Mapping[str, Sequence[float]] = field(default_factory=dict)
    """ScenarioConfig fields (:func:`scenario_params`) and the values each takes; their cartesian
    product gives the ADS placements of every episode (empty: the defaults). Stored as a dict
    sorted by name, of tuples."""
    model_path: str | None = None
    """Transformer model (see :func:`~mpcmerge.sim.evaluate.make_predictor`)."""
    style_model_path: str | None = None
    """Style classifier whose online P(aggressive) goes to the predictor."""
    prediction_interval_s: float | None = None
    """Forecast refresh period (see :class:`~mpcmerge.sim.evaluate.EpisodeTask`; ``None``: every step)."""
    n_boot: int = 1000
    """Bootstrap resamples of the summary."""
    seed: int = 0
    """Bootstrap seed of the summary."""

    def __post_init__(self) -> None:
        from mpcmerge.sim.evaluate import PLANNERS, PREDICTORS

        put = object.__setattr__
        put(self, "data", str(self.data))
        put(self, "planners", _unique((str(p) for p in self.planners), "planner"))
        for p in self.planners:
            if p not in PLANNERS:
                raise ConfigError(f"unknown planner {p!r}; expected one of {PLANNERS}")
        put(self, "predictors", _unique((str(p) for p in self.predictors), "predictor"))
        for p in self.predictors:
            if p not in PREDICTORS:
                raise ConfigError(f"unknown predictor {p!r}; expected one of {PREDICTORS}")
        if "transformer" in self.predictors and self.model_path is None:
            raise ConfigError("the transformer predictor needs a trained model: pass --model DIR")
        put(self, "horizons_s", _unique((float(h) for h in self.horizons_s), "horizon"))
        for h in self.horizons_s:
            if not (math.isfinite(h) and h > 0):
                raise ConfigError(f"prediction horizons must be positive and finite, got {h!r}")
        if self.n_events is not None and int(self.n_events) <= 0:
            raise ConfigError(f"the number of events must be positive, got {self.n_events}")
        if self.event_ids is not None:
            put(self, "event_ids", _unique((int(e) for e in self.event_ids), "event id"))
        params: dict[str, tuple[float, ...]] = {}
        for name, values in sorted(self.params.items()):
            if isinstance(values, str | bytes) or not isinstance(values, Iterable):
                raise ConfigError(f"sweep parameter {name!r}: expected a list of values, got {values!r}")
            params[str(name)] = tuple(_number(str(v), f"sweep parameter {name}") for v in values)
            _check_param(str(name), params[str(name)])
        put(self, "params", params)
        for combo in self.param_grid():  # every combination must be a valid ScenarioConfig
            self._scenario(combo)
        if self.n_boot < 1:
            raise ConfigError(f"n_boot must be at least 1, got {self.n_boot}")

    @property
    def param_names(self) -> tuple[str, ...]:
        """The names of the parameter axes (sorted)."""
        return tuple(self.params)

    def param_grid(self) -> list[tuple[tuple[str, float], ...]]:
        """Every parameter combination as ``((name, value), ...)`` (one empty one without axes)."""
        names = self.param_names
        return [tuple(zip(names, vals, strict=True)) for vals in itertools.product(*self.params.values())]

    @staticmethod
    def _scenario(combo: Sequence[tuple[str, float]]) -> ScenarioConfig | None:
        from mpcmerge.sim.closed_loop import ScenarioConfig

        if not combo:
            return None
        return dataclasses.replace(ScenarioConfig(), **dict(combo))

    def cells(self, dataset: Dataset) -> list[Cell]:
        """The cells of the grid on a loaded data folder, in grid order.

        Raises
        ------
        ConfigError
            If an id of ``event_ids`` is not in the data folder.
        """
        from mpcmerge.sim.evaluate import build_tasks

        tasks = build_tasks(
            dataset,
            self.planners,
            self.predictors,
            self.horizons_s,
            event_ids=self.event_ids,
            n_events=self.n_events,
            model_path=self.model_path,
            style_model_path=self.style_model_path,
            prediction_interval_s=self.prediction_interval_s,
        )
        out = []
        for combo in self.param_grid():
            cfg = self._scenario(combo)
            for base in tasks:
                task = dataclasses.replace(base, scenario_config=cfg)
                out.append(Cell(cell_key(task), task, combo))
        return out

    def to_json(self) -> dict[str, Any]:
        """The spec as JSON-able data."""
        return {
            "data": self.data,
            "planners": list(self.planners),
            "predictors": list(self.predictors),
            "horizons_s": list(self.horizons_s),
            "n_events": self.n_events,
            "event_ids": None if self.event_ids is None else list(self.event_ids),
            "params": {n: list(v) for n, v in self.params.items()},
            "model_path": self.model_path,
            "style_model_path": self.style_model_path,
            "prediction_interval_s": self.prediction_interval_s,
            "n_boot": self.n_boot,
            "seed": self.seed,
        }


@dataclass(frozen=True)
class Cell:
    """One cell of a sweep: its key, its episode and its parameter values."""

    key: str
    """Stable key (:func:`cell_key`)."""
    task: EpisodeTask = field(repr=False)
    """The episode."""
    params: tuple[tuple[str, float], ...]
    """The values of the sweep's parameter axes."""

    @property
    def event_id(self) -> int:
        """The merge event."""
        return int(self.task.event.features["event_id"])


def _fmt_value(value: Any) -> str:
    if isinstance(value, int | float) and not isinstance(value, bool):
        return repr(float(value))
    return repr(value)


def cell_key(task: EpisodeTask) -> str:
    """The stable key of an episode: ``planner/predictor/h=<t_p>/e=<event id>[/<field>=<value>...]``.

    The ScenarioConfig fields that differ from their defaults follow in field order (so a cell
    with ``merge_gap_m=2.0``, the default, has the key of the default placement). Numbers are
    written with :func:`repr` of the float (exact, shortest round trip).
    """
    from mpcmerge.sim.closed_loop import ScenarioConfig

    parts = [
        task.planner,
        task.predictor,
        f"h={float(task.horizon_s)!r}",
        f"e={int(task.event.features['event_id'])}",
    ]
    if task.scenario_config is not None:
        default = ScenarioConfig()
        for f in dataclasses.fields(ScenarioConfig):
            value = getattr(task.scenario_config, f.name)
            if value != getattr(default, f.name):
                parts.append(f"{f.name}={_fmt_value(value)}")
    return "/".join(parts)


# ------------------------------------------------------------------------------------- the rows file


def _plain(value: Any) -> Any:
    """Python scalars for numpy ones (non-finite floats are kept)."""
    if hasattr(value, "item") and not isinstance(value, str | bytes):
        value = value.item()
    return value


def _scan(path: Path) -> tuple[dict[str, dict[str, Any]], int, int]:
    """``(records by key, end of the last complete line, file size)``; the first record of a key wins."""
    records: dict[str, dict[str, Any]] = {}
    data = path.read_bytes()
    end = 0
    lines = data.split(b"\n")
    for i, line in enumerate(lines):
        last = i == len(lines) - 1  # after the last "\n": empty, or a line cut by a crash
        if not line.strip():
            if not last:
                end += len(line) + 1
            continue
        try:
            rec = json.loads(line)
            if not isinstance(rec, dict) or not isinstance(rec.get("cell"), str):
                raise ValueError("not a row with a 'cell' key")
        except ValueError as exc:
            if last:
                break  # a partially written last line: ignored (and cut before appending)
            raise DataFormatError(
                f"{path}: line {i + 1} is not a sweep row ({exc}); only a crash's partial last line "
                "is repaired: remove the line or the file"
            ) from exc
        if last:
            break  # complete JSON but no newline: the write may have been cut; run it again
        records.setdefault(rec["cell"], rec)
        end += len(line) + 1
    return records, end, len(data)


def read_rows(path: str | Path) -> dict[str, dict[str, Any]]:
    """The finished rows of a ``rows.jsonl`` by cell key (empty if there is no such file).

    A partially written last line (a crash mid-write) is ignored; it is cut off when the sweep
    appends again.

    Raises
    ------
    DataFormatError
        If a line other than the last is not a JSON row with a ``cell`` key.
    """
    path = Path(path)
    if not path.exists():
        return {}
    return _scan(path)[0]


class _RowLog:
    """Appends rows to ``rows.jsonl``: one ``write`` per line, flushed and fsynced."""

    def __init__(self, path: Path) -> None:
        self.path = path
        records, end, size = _scan(path) if path.exists() else ({}, 0, 0)
        if end < size:
            log.warning("%s: dropping a partially written last line (%d bytes)", path, size - end)
            with open(path, "r+b") as fh:
                fh.truncate(end)
                fh.flush()
                os.fsync(fh.fileno())
        self.done = set(records)
        self._fh = open(path, "ab")  # noqa: SIM115 - closed in close()

    def append(self, record: Mapping[str, Any]) -> None:
        line = json.dumps(record, allow_nan=True, separators=(",", ":")).encode() + b"\n"
        self._fh.write(line)
        self._fh.flush()
        os.fsync(self._fh.fileno())
        self.done.add(str(record["cell"]))

    def close(self) -> None:
        self._fh.close()


@contextlib.contextmanager
def _locked(folder: Path) -> Iterator[None]:
    """Hold an exclusive lock on the output folder (one sweep writes to a folder at a time)."""
    import fcntl

    with open(folder / _LOCK_FILE, "a") as fh:
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise ConfigError(f"{folder}: another sweep is writing to this folder") from None
        try:
            yield
        finally:
            fcntl.flock(fh.fileno(), fcntl.LOCK_UN)


def _code_key() -> str:
    """A hash (16 hex digits) of the mpcmerge package's Python sources."""
    import hashlib

    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        h.update(path.relative_to(root).as_posix().encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()[:16]


def _check_context(out: Path, spec: Sweep, context: dict[str, Any]) -> None:
    """Refuse a folder of another sweep's rows; record this run (``sweep.json``).

    The data folder's key and the model paths must match. A change of the code only warns (a
    sweep may be resumed after an unrelated edit): ``code_keys`` lists every version that wrote.
    """
    path = out / CONTEXT_FILE
    code = _code_key()
    codes = [code]
    if path.exists():
        try:
            stored_file = json.loads(path.read_text())
            stored = stored_file["context"]
            codes = [str(c) for c in stored_file.get("code_keys", [])]
        except (ValueError, KeyError, TypeError, AttributeError) as exc:
            raise DataFormatError(f"{path}: not a sweep description ({exc}); remove it") from exc
        diff = sorted(k for k in set(stored) | set(context) if stored.get(k) != context.get(k))
        if diff:
            detail = ", ".join(f"{k}: {stored.get(k)!r} there, {context.get(k)!r} now" for k in diff)
            raise ConfigError(
                f"{out} holds the rows of another sweep ({detail}); use another --out or remove the folder"
            )
        if code not in codes:
            log.warning(
                "%s: its finished rows were made by another version of the mpcmerge code (%s, now %s); "
                "they are kept: remove %s to run every cell again",
                out,
                ", ".join(codes),
                code,
                ROWS_FILE,
            )
            codes.append(code)
    from mpcmerge.data.io import write_json

    write_json({"format": _FORMAT, "context": context, "code_keys": codes, "spec": spec.to_json()}, path)


# ---------------------------------------------------------------------------------------- the workers

_LightCell = tuple[
    str,
    str,
    str,
    float,
    "ScenarioConfig | None",
    str | None,
    str | None,
    float | None,
    tuple[tuple[str, float], ...],
]
"""What a worker needs of a cell besides its event: key, planner, predictor, t_p, placement,
model, style model, parameter values."""

_WORKER_READY = False


def _prepare_worker(neural: bool) -> None:
    """Once per worker process: one torch thread (the workers already share the cores)."""
    global _WORKER_READY  # noqa: PLW0603 - a per-process flag
    if neural and not _WORKER_READY:
        import torch

        torch.set_num_threads(1)
    _WORKER_READY = True


def _run_chunk(
    shared: tuple[MergeEvent, pd.DataFrame], cells: Sequence[_LightCell], worker: bool = True
) -> list[dict[str, Any]]:
    """Run cells of one event; one JSON-able record per cell (``cell``, parameters, row)."""
    from mpcmerge.sim.evaluate import EpisodeTask, run_task

    event, track = shared
    if worker:
        _prepare_worker(any(c[2] == "transformer" for c in cells))
    out = []
    for key, planner, predictor, horizon, cfg, model, style, interval, params in cells:
        task = EpisodeTask(
            event=event,
            hdv_track=track,
            planner=planner,
            predictor=predictor,
            horizon_s=horizon,
            model_path=model,
            scenario_config=cfg,
            style_model_path=style,
            prediction_interval_s=interval,
        )
        row, _ = run_task(task)
        rec: dict[str, Any] = {"cell": key}
        rec.update(params)
        rec.update({k: _plain(v) for k, v in row.items()})
        out.append(rec)
    return out


@dataclass
class _Chunk:
    event_id: int
    shared: tuple[MergeEvent, pd.DataFrame]
    cells: list[_LightCell]


def _chunks(cells: Sequence[Cell], batch_size: int) -> list[_Chunk]:
    """Cells grouped by event (in first-seen order), at most ``batch_size`` per chunk."""
    by_event: dict[int, list[Cell]] = {}
    for c in cells:
        by_event.setdefault(c.event_id, []).append(c)
    out = []
    for eid, group in by_event.items():
        t = group[0].task
        for i in range(0, len(group), batch_size):
            light: list[_LightCell] = [
                (
                    c.key,
                    c.task.planner,
                    c.task.predictor,
                    float(c.task.horizon_s),
                    c.task.scenario_config,
                    c.task.model_path,
                    c.task.style_model_path,
                    c.task.prediction_interval_s,
                    c.params,
                )
                for c in group[i : i + batch_size]
            ]
            out.append(_Chunk(eid, (t.event, t.hdv_track), light))
    return out


def _run_process(
    chunks: Sequence[_Chunk], workers: int, on_done: Callable[[list[dict[str, Any]]], None]
) -> None:
    if workers <= 1 or len(chunks) <= 1:
        for ch in chunks:
            on_done(_run_chunk(ch.shared, ch.cells, worker=False))
        return
    from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait

    todo = iter(chunks)
    pending: set[Future[list[dict[str, Any]]]] = set()
    with ProcessPoolExecutor(max_workers=workers) as pool:
        try:

            def submit() -> None:
                ch = next(todo, None)
                if ch is not None:
                    pending.add(pool.submit(_run_chunk, ch.shared, ch.cells))

            for _ in range(2 * workers):  # a queue of one chunk per worker keeps every worker busy
                submit()
            while pending:
                finished, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in finished:
                    pending.discard(fut)
                    on_done(fut.result())
                    submit()
        except BaseException:
            pool.shutdown(wait=False, cancel_futures=True)
            raise


def _import_ray() -> Any:
    try:
        import ray
    except ImportError as exc:
        raise ConfigError(f"{_DISTRIBUTED_HINT} ({exc})") from exc
    return ray


def _run_ray(
    chunks: Sequence[_Chunk],
    workers: int | None,
    address: str | None,
    on_done: Callable[[list[dict[str, Any]]], None],
) -> None:
    ray = _import_ray()
    import threading

    owned = not ray.is_initialized()
    main_thread = threading.current_thread() is threading.main_thread()
    before = signal.getsignal(signal.SIGTERM) if owned and main_thread else None
    if owned:
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
        options: dict[str, Any] = {"include_dashboard": False, "logging_level": logging.WARNING}
        if address:
            ray.init(address=address, **options)  # the cluster's own resources
        else:
            ray.init(num_cpus=workers or os.cpu_count() or 1, **options)
        if callable(
            before
        ):  # keep the caller's SIGTERM handler (the CLI's stops like Ctrl-C), not Ray's abort
            signal.signal(signal.SIGTERM, before)
    try:
        cpus = max(1, int(ray.cluster_resources().get("CPU", 1)))
        window = 2 * (workers if workers is not None else cpus)
        remote = ray.remote(num_cpus=1)(_run_chunk)
        # chunks not yet submitted per event: its object is dropped after the last one
        left: dict[int, int] = {}
        for ch in chunks:
            left[ch.event_id] = left.get(ch.event_id, 0) + 1
        shared: dict[int, Any] = {}
        todo = iter(chunks)
        pending: list[Any] = []

        def submit() -> None:
            ch = next(todo, None)
            if ch is None:
                return
            if ch.event_id not in shared:  # the event and its track go to the object store once
                shared[ch.event_id] = ray.put(ch.shared)
            pending.append(remote.remote(shared[ch.event_id], ch.cells))
            left[ch.event_id] -= 1
            if not left[ch.event_id]:
                del shared[ch.event_id]

        for _ in range(window):
            submit()
        try:
            while pending:
                ready, pending = ray.wait(pending, num_returns=1)
                for ref in ready:
                    on_done(ray.get(ref))
                    submit()
        except BaseException:
            for ref in pending:
                with contextlib.suppress(Exception):
                    ray.cancel(ref)
            raise
    finally:
        if owned:
            ray.shutdown()
        if before is not None:
            signal.signal(signal.SIGTERM, before)


# ------------------------------------------------------------------------------------------ the sweep


@dataclass(frozen=True)
class SweepResult:
    """What :func:`run_sweep` did and made."""

    rows: pd.DataFrame = field(repr=False)
    """The rows of every cell of the spec, sorted by cell key (as in ``rows.parquet``)."""
    summary: dict[str, Any] = field(repr=False)
    """The contents of ``summary.json``."""
    n_cells: int
    """Cells of the spec."""
    n_skipped: int
    """Cells already finished in the output folder (not run again)."""
    n_run: int
    """Cells run now."""
    run_s: float
    """Wall time of running them [s] (without loading the data and writing the outputs)."""
    out_dir: Path
    """The output folder."""


def _jsonable(value: Any) -> Any:
    """Strict JSON: ``inf`` / ``nan`` → ``None``, numpy scalars → Python."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    value = _plain(value)
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _consolidate(cells: Sequence[Cell], records: Mapping[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """The spec's rows in cell-key order, with its parameter columns after ``population``."""
    drop = set(scenario_params())
    rows = []
    for cell in sorted(cells, key=lambda c: c.key):
        row: dict[str, Any] = {}
        for k, v in records[cell.key].items():
            if k in drop:
                continue  # parameter columns come from this spec (an older one may have had others)
            row[k] = v
            if k == "population":
                row.update(cell.params)
        rows.append(row)
    return rows


def _summary(spec: Sweep, rows: pd.DataFrame) -> dict[str, Any]:
    from mpcmerge.sim.evaluate import summarise

    names = list(spec.param_names)
    groups: list[dict[str, Any]] = []
    parts = [((), rows)] if not names else rows.groupby(names, sort=True)
    for values, g in parts:
        vals = values if isinstance(values, tuple) else (values,)
        s = summarise(g.reset_index(drop=True), n_boot=spec.n_boot, seed=spec.seed)
        groups.append(
            {
                "params": dict(zip(names, vals, strict=True)),
                "n_episodes": len(g),
                "runs": s["runs"],
                "table3": s["table3"],
            }
        )
    return _jsonable(
        {
            "n_cells": len(rows),
            "spec": spec.to_json(),
            "params": {n: list(v) for n, v in spec.params.items()},
            "groups": groups,
        }
    )


def run_sweep(
    spec: Sweep,
    out_dir: str | Path,
    *,
    backend: Backend = "process",
    workers: int | None = None,
    address: str | None = None,
    batch_size: int = 1,
    progress: Callable[[int, int], None] | None = None,
) -> SweepResult:
    """Run the cells of ``spec`` not yet finished in ``out_dir``; write the consolidated outputs.

    Parameters
    ----------
    spec
        The grid.
    out_dir
        Output folder (created): ``rows.jsonl``, ``rows.parquet``, ``summary.json``, ``sweep.json``.
    backend
        ``"process"``: a local process pool (``workers`` = 1 runs in this process); ``"ray"``: a
        local Ray instance with ``num_cpus=workers``, or the cluster at ``address``.
    workers
        Parallel episodes (default: every core; with ``address``: the cluster's CPUs).
    address
        Ray only: an existing cluster (``"auto"``, or the ``HOST:PORT`` of its head node).
    batch_size
        Cells of one event run per task (1: finest load balancing; larger cuts the per-task
        overhead; rows are appended when their task finishes).
    progress
        Called with ``(finished cells, cells of the spec)``, first with the cells already finished.

    Returns
    -------
    SweepResult
        The consolidated rows (all cells of the spec, sorted by cell key), the summary and counts.

    Raises
    ------
    ConfigError
        On a bad backend, worker count or batch size, a missing data folder, Ray missing, an
        output folder holding another sweep's rows or in use by another sweep.
    """
    import pandas as pd

    from mpcmerge.data.dataset import load_dataset
    from mpcmerge.data.io import read_manifest, write_json, write_parquet

    if backend not in ("process", "ray"):
        raise ConfigError(f"unknown backend {backend!r}; expected 'process' or 'ray'")
    if workers is not None and workers < 1:
        raise ConfigError(f"workers must be at least 1, got {workers}")
    if batch_size < 1:
        raise ConfigError(f"batch_size must be at least 1, got {batch_size}")
    if address is not None and backend != "ray":
        raise ConfigError("--address is for the Ray backend (--backend ray)")
    data = Path(spec.data)
    if not data.is_dir():
        raise ConfigError(
            f"{data}: data folder does not exist (make one with `mpcmerge data simulate --out DIR`)"
        )
    if backend == "ray":
        _import_ray()  # fail before the data are loaded
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    with _locked(out):
        ds = load_dataset(data)
        manifest = read_manifest(data, verify=False) or {}
        context = {
            "data_key": manifest.get("key"),
            "model_path": spec.model_path,
            "style_model_path": spec.style_model_path,
            "prediction_interval_s": spec.prediction_interval_s,
        }
        _check_context(out, spec, context)
        cells = spec.cells(ds)
        rows_log = _RowLog(out / ROWS_FILE)
        try:
            todo = [c for c in cells if c.key not in rows_log.done]
            n_cells, n_skipped = len(cells), len(cells) - len(todo)
            finished = n_skipped
            if progress is not None:
                progress(finished, n_cells)
            if n_skipped:
                log.info("%s: %d of %d cells already finished", out, n_skipped, n_cells)

            def on_done(records: list[dict[str, Any]]) -> None:
                nonlocal finished
                for rec in records:
                    rows_log.append(rec)
                finished += len(records)
                if progress is not None:
                    progress(finished, n_cells)

            t0 = time.perf_counter()
            chunks = _chunks(todo, batch_size)
            if chunks and backend == "process":
                _run_process(chunks, workers or os.cpu_count() or 1, on_done)
            elif chunks:
                _run_ray(chunks, workers, address, on_done)
            run_s = time.perf_counter() - t0
        finally:
            rows_log.close()
        rows = pd.DataFrame(_consolidate(cells, read_rows(out / ROWS_FILE)))
        summary = _summary(spec, rows)
        write_parquet(rows, out / PARQUET_FILE)
        write_json(summary, out / SUMMARY_FILE)
    return SweepResult(rows, summary, n_cells, n_skipped, len(todo), run_s, out)


# ------------------------------------------------------------------------------------------------ CLI


def cmd_sweep(args: argparse.Namespace) -> int:
    """``mpcmerge sweep``: run (or resume) a grid; print what ran and where the outputs are."""
    from tqdm import tqdm

    params = dict(parse_param(p) for p in args.param)
    if len(params) != len(args.param):
        raise ConfigError(f"a --param name is given twice: {[p.partition('=')[0] for p in args.param]}")
    spec = Sweep(
        data=args.data,
        planners=tuple(args.planners),
        predictors=tuple(args.predictors),
        horizons_s=tuple(args.horizons),
        n_events=args.events,
        params=params,
        model_path=args.model,
        style_model_path=args.style_model,
        prediction_interval_s=args.prediction_interval,
        n_boot=args.n_boot,
        seed=args.seed,
    )
    bar: list[Any] = []

    def update(done: int, total: int) -> None:
        if not bar:
            bar.append(
                tqdm(
                    total=total, initial=done, desc="sweep", unit="cell", file=sys.stderr, dynamic_ncols=True
                )
            )
        bar[0].update(done - bar[0].n)

    def terminate(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt  # a job scheduler's SIGTERM stops the sweep like Ctrl-C

    previous = signal.signal(signal.SIGTERM, terminate)
    try:
        result = run_sweep(
            spec,
            args.out,
            backend=args.backend,
            workers=args.workers,
            address=args.address,
            batch_size=args.batch_size,
            progress=update,
        )
    finally:
        signal.signal(signal.SIGTERM, previous)
        if bar:
            bar[0].close()
    rate = f", {result.n_run / result.run_s:.2f} cells/s" if result.n_run and result.run_s > 0 else ""
    print(
        f"sweep of {result.n_cells} cells on {args.backend}: {result.n_run} run in "
        f"{result.run_s:.1f} s{rate}, {result.n_skipped} already finished"
    )
    for group in result.summary["groups"]:
        label = ", ".join(f"{k}={v:g}" for k, v in group["params"].items()) or "default placement"
        for run in group["runs"]:
            print(
                f"  [{label}] {run['planner']:>4}+{run['predictor']:<11} n={run['n_episodes']:<4} "
                f"collisions={run['collisions']:<3} TET mean={run['tet_s']['mean']:.2f} s"
            )
    print(f"wrote {ROWS_FILE}, {PARQUET_FILE}, {SUMMARY_FILE} to {result.out_dir}")
    return 0


def add_commands(groups: Any) -> None:
    """Add the ``sweep`` command to the CLI's sub-parsers ``groups``."""
    from mpcmerge.sim.evaluate import PLANNERS, PREDICTORS

    p = groups.add_parser(
        "sweep",
        help="large closed-loop grids (events × planners × predictors × horizons × parameters), resumable",
        description="Run a closed-loop grid on a local process pool or on Ray. Finished cells are appended "
        "to OUT/rows.jsonl as they finish; rerunning the same command resumes. See docs/sweep.md.",
    )
    p.add_argument("--data", required=True, help="data folder (from `mpcmerge data ...`)")
    p.add_argument("--out", required=True, help="output folder (rows.jsonl, rows.parquet, summary.json)")
    p.add_argument("--planners", nargs="+", choices=PLANNERS, default=list(PLANNERS))
    p.add_argument("--predictors", nargs="+", choices=PREDICTORS, default=["none", "oracle", "cv"])
    p.add_argument("--horizons", nargs="+", type=float, default=[10.0], help="t_p values [s] (default 10)")
    p.add_argument("--events", type=int, default=None, help="run N events, evenly spaced by id (default all)")
    p.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="NAME=V1,V2,...",
        help="a ScenarioConfig field and its values, e.g. merge_gap_m=1,2,4 (repeat for more axes: "
        "their cartesian product)",
    )
    p.add_argument("--backend", choices=["process", "ray"], default="process", help="default: process")
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        help="parallel episodes (default: all cores; with --address: the cluster's)",
    )
    p.add_argument(
        "--address", default=None, help="Ray: an existing cluster ('auto' or HOST:PORT of its head)"
    )
    p.add_argument("--batch-size", type=int, default=1, help="cells of one event per task (default 1)")
    from mpcmerge.sim.commands import add_model_arguments

    add_model_arguments(p)
    p.add_argument(
        "--n-boot", type=int, default=1000, help="bootstrap resamples of the summary (default 1000)"
    )
    p.add_argument("--seed", type=int, default=0, help="bootstrap seed (default 0)")
    p.set_defaults(func=cmd_sweep)
