"""The prediction stage: trajectory predictors of the merging vehicle behind one protocol.

Importing this package does not import torch: the learned predictors (:class:`TransformerPredictor`,
:class:`LSTMPredictor`, :func:`load_predictor`) and the pipelines are loaded on first access.

* :class:`Predictor` / :class:`Prediction` (the protocol the planner uses);
* windows (:func:`build_windows`, :func:`split_vehicles`) and features;
* baselines: :class:`ConstantVelocityPredictor`, :class:`ConstantAccelerationPredictor`,
  :class:`NoMotionPredictor`, :class:`OraclePredictor`;
* :class:`RefreshingPredictor`: any of them at a lower rate than the planner;
* learned: :class:`TransformerPredictor`, :class:`LSTMPredictor`, per-style
  :class:`StyleMixturePredictor`;
* :func:`train_models` / :func:`load_models` / :func:`load_default_predictor` (model folders) and
  :func:`evaluate_models` (``mpcmerge predict train`` / ``evaluate``).

Layout, along the flow: the protocol and the shared inputs here (:mod:`.base`, :mod:`.config`,
:mod:`.windows`, :mod:`.features`, :mod:`.margins`, :mod:`.registry`, :mod:`.commands`); the
predictors in :mod:`.models`; training into model folders in :mod:`.training`; the evaluation with
its figures in :mod:`.evaluation`. The module paths from before these sub-packages
(``mpcmerge.prediction.kinematic``, ``.neural``, ``.pipeline``, ``.evaluate`` …, :data:`MOVED`) keep
importing: they are the same modules (:mod:`._moved`).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from mpcmerge.prediction._moved import MOVED
from mpcmerge.prediction.base import HISTORY_COLUMNS, Prediction, Predictor
from mpcmerge.prediction.config import LSTMConfig, PipelineConfig, TrainConfig, TransformerConfig
from mpcmerge.prediction.margins import MarginTable
from mpcmerge.prediction.models.core import StyleMixturePredictor, WindowPredictor
from mpcmerge.prediction.models.kinematic import (
    ConstantAccelerationPredictor,
    ConstantVelocityPredictor,
    NoMotionPredictor,
    OraclePredictor,
)
from mpcmerge.prediction.models.refresh import RefreshingPredictor
from mpcmerge.prediction.windows import (
    PAPER_WINDOWS_S,
    STATE_COLUMNS,
    WindowConfig,
    WindowSet,
    build_windows,
    split_vehicles,
)

if TYPE_CHECKING:
    from mpcmerge.prediction.evaluation.evaluate import evaluate_models
    from mpcmerge.prediction.models.neural import (
        LSTMPredictor,
        NeuralPredictor,
        TransformerPredictor,
        load_predictor,
    )
    from mpcmerge.prediction.training.pipeline import (
        ModelBundle,
        load_default_predictor,
        load_models,
        train_models,
    )

_LAZY = {
    "TransformerPredictor": "mpcmerge.prediction.models.neural",
    "LSTMPredictor": "mpcmerge.prediction.models.neural",
    "NeuralPredictor": "mpcmerge.prediction.models.neural",
    "load_predictor": "mpcmerge.prediction.models.neural",
    "train_models": "mpcmerge.prediction.training.pipeline",
    "load_models": "mpcmerge.prediction.training.pipeline",
    "load_default_predictor": "mpcmerge.prediction.training.pipeline",
    "ModelBundle": "mpcmerge.prediction.training.pipeline",
    "evaluate_models": "mpcmerge.prediction.evaluation.evaluate",
}

__all__ = [
    "HISTORY_COLUMNS",
    "MOVED",
    "PAPER_WINDOWS_S",
    "STATE_COLUMNS",
    "ConstantAccelerationPredictor",
    "ConstantVelocityPredictor",
    "LSTMConfig",
    "LSTMPredictor",
    "MarginTable",
    "ModelBundle",
    "NeuralPredictor",
    "NoMotionPredictor",
    "OraclePredictor",
    "PipelineConfig",
    "Prediction",
    "Predictor",
    "RefreshingPredictor",
    "StyleMixturePredictor",
    "TrainConfig",
    "TransformerConfig",
    "TransformerPredictor",
    "WindowConfig",
    "WindowPredictor",
    "WindowSet",
    "build_windows",
    "evaluate_models",
    "load_default_predictor",
    "load_models",
    "load_predictor",
    "split_vehicles",
    "train_models",
]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'mpcmerge.prediction' has no attribute {name!r}")
