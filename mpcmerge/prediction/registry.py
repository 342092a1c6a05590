"""Predictors by name, with their checkpoint loading: the one place where a name becomes a predictor.

The closed loops, the evaluation grid, the sweep, the demo and the co-simulation all build their
predictors here.
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import pandas as pd

from mpcmerge.exceptions import ConfigError
from mpcmerge.prediction.base import Predictor
from mpcmerge.road import Road

__all__ = ["PREDICTORS", "cached_model", "find_checkpoint", "make_predictor"]

PREDICTORS = ("none", "oracle", "cv", "lane_cv", "transformer")
"""Predictor names (``"none"``: the planner gets no prediction; ``"lane_cv"``: constant velocity
along the vehicle's lane, which needs the site's road)."""


def find_checkpoint(model: str | Path) -> Path:
    """The checkpoint file of ``model``: the file, or a folder's one ``*.pt``/``*.pth``/``*.ckpt``.

    Raises
    ------
    ConfigError
        If the path does not exist, or a folder holds no checkpoint or several.
    """
    path = Path(model)
    if path.is_file():
        return path
    if path.is_dir():
        found = sorted(p for ext in ("*.pt", "*.pth", "*.ckpt") for p in path.glob(ext))
        if len(found) == 1:
            return found[0]
        names = [p.name for p in found]
        raise ConfigError(
            f"{path}: expected exactly one checkpoint (*.pt, *.pth, *.ckpt) for the transformer "
            f"predictor, found {names}; pass the file itself with --model"
        )
    raise ConfigError(f"{path}: model folder or checkpoint does not exist")


def make_predictor(
    name: str,
    tracks: pd.DataFrame | None = None,
    model_path: str | Path | None = None,
    *,
    series: dict[int, tuple[np.ndarray, np.ndarray]] | None = None,
    road: Road | None = None,
) -> Predictor | None:
    """A fresh predictor by name (``None`` for ``"none"``).

    Parameters
    ----------
    name
        One of :data:`PREDICTORS`.
    tracks
        The records the ``"oracle"`` replays (a canonical track table), unless ``series`` is given.
    model_path
        The ``"transformer"``'s model: a model folder with ``index.json``
        (:func:`mpcmerge.prediction.training.pipeline.load_default_predictor`, the variant chosen on
        validation), else a checkpoint file or a folder holding exactly one ``*.pt``
        (:func:`mpcmerge.prediction.models.neural.load_predictor`).
    series
        The oracle's records already split by vehicle (id → ``(t, states)``).
    road
        The site's road, for ``"lane_cv"``.

    Notes
    -----
    ``"oracle"`` replays the recorded future (an upper bound); ``"cv"`` extrapolates at constant
    velocity; ``"lane_cv"`` moves at constant speed along the vehicle's own lane
    (:class:`~mpcmerge.prediction.models.lane.LaneConstantVelocityPredictor`).

    Raises
    ------
    ConfigError
        For an unknown name, an oracle without records, a transformer without a model, or
        ``lane_cv`` without a road.
    """
    if name == "none":
        return None
    if name == "oracle":
        from mpcmerge.prediction.models.kinematic import OraclePredictor

        if series is not None:
            return OraclePredictor.from_series(series)
        if tracks is None:
            raise ConfigError("the oracle predictor needs the recorded tracks it replays")
        return OraclePredictor(tracks)
    if name in ("cv", "lane_cv"):
        return _constant_velocity(name, road)
    if name == "transformer":
        if model_path is None:
            raise ConfigError("the transformer predictor needs a trained model: pass --model DIR")
        predictor: Predictor
        try:
            if (Path(model_path) / "index.json").is_file():  # a model folder of `train_models`
                from mpcmerge.prediction.training.pipeline import load_default_predictor

                predictor = load_default_predictor(model_path)
                return predictor
            from mpcmerge.prediction.models.neural import load_predictor
        except ImportError as exc:  # pragma: no cover - depends on the prediction stage's state
            raise ConfigError(f"the transformer predictor is not available in this build ({exc})") from exc
        predictor = load_predictor(find_checkpoint(model_path))
        return predictor
    raise ConfigError(f"unknown predictor {name!r}; expected one of {PREDICTORS}")


def _constant_velocity(name: str, road: Road | None) -> Predictor:
    """``cv`` or ``lane_cv`` (which needs the road)."""
    if name == "cv":
        from mpcmerge.prediction.models.kinematic import ConstantVelocityPredictor

        return ConstantVelocityPredictor()
    from mpcmerge.prediction.models.lane import LaneConstantVelocityPredictor

    if road is None:
        raise ConfigError(
            "the lane_cv predictor needs the site's road (a data folder's road.json; this source has "
            "no map): use cv"
        )
    return LaneConstantVelocityPredictor(road)


@functools.lru_cache(maxsize=4)
def cached_model(model_path: str) -> Predictor:
    """The ``"transformer"`` of ``model_path``, loaded once per process (it is only read)."""
    predictor = make_predictor("transformer", model_path=model_path)
    assert predictor is not None
    return predictor
