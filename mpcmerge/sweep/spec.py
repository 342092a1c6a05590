"""The sweep's specification: :class:`Sweep`, its cells and their stable keys.

A sweep is events × planners × predictors × horizons × parameters.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from mpcmerge.exceptions import ConfigError

if TYPE_CHECKING:
    from mpcmerge.data.dataset import Dataset
    from mpcmerge.sim.closed_loop import ScenarioConfig
    from mpcmerge.sim.evaluate import EpisodeTask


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
