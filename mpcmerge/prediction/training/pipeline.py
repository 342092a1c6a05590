"""``mpcmerge predict train``: the split, every model, and the model folder the planner loads.

Layout of a model folder::

    DIR/transformer.pt               the default: interaction-aware, multimodal, calibrated
                                     (:mod:`mpcmerge.prediction.models.multimodal`)
    DIR/transformer_direct.pt        the previous style-conditioned transformer, direct decoding (--compare)
    DIR/transformer_rollout.pt       the same, rollout (one-step-ahead) decoding (--modes rollout)
    DIR/transformer_<mode>_normal.pt per-style previous transformers (as the paper; --per-style)
    DIR/transformer_<mode>_aggressive.pt
    DIR/lstm.pt                      LSTM encoder–decoder baseline (style-conditioned, same inputs; --compare)
    DIR/baselines.json               CV / CA / no-motion parameters and their validation margins
    DIR/index.json                   split, configuration, selection, wall times
    DIR/manifest.json                SHA-256 of every file above; written last, checked by load_models

Protocol: vehicles are split 70/5/10/15 (seeded, stratified by style) into train / validation /
calibration / test. Every model is fitted on the training windows, early-stopped and given its
input window on the validation windows; the previous models' margins are validation-error
quantiles, the default transformer's are split-conformal on the calibration vehicles (with its
merge-probability calibration). The choices between decoding modes and between per-style and
conditioned previous models are made on validation. The test vehicles are only recorded here and
are used by :func:`mpcmerge.prediction.evaluation.evaluate.evaluate_models` alone.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mpcmerge import __version__
from mpcmerge.data.io import invalidate, read_manifest, write_json, write_manifest
from mpcmerge.exceptions import ConfigError, ModelFormatError
from mpcmerge.prediction.config import PipelineConfig
from mpcmerge.prediction.context import SiteGeometry, window_contexts
from mpcmerge.prediction.margins import MarginTable
from mpcmerge.prediction.models.core import StyleMixturePredictor, WindowPredictor
from mpcmerge.prediction.models.kinematic import (
    ConstantAccelerationPredictor,
    ConstantVelocityPredictor,
    NoMotionPredictor,
)
from mpcmerge.prediction.windows import WindowSet, build_windows, split_vehicles, style_code

__all__ = [
    "INDEX_FORMAT",
    "INDEX_FORMAT_VERSION",
    "ModelBundle",
    "ProgressFn",
    "baseline_predictors",
    "load_default_predictor",
    "load_models",
    "train_models",
]

logger = logging.getLogger(__name__)

INDEX_FORMAT = "mpcmerge-prediction-models"
"""``format`` field of ``index.json``."""
INDEX_FORMAT_VERSION = 1
"""Bumped when the folder layout changes."""

ProgressFn = Callable[[str, int, int, dict[str, float]], None]
"""``progress(stage, done, total, info)``: e.g. ``("transformer_direct", epoch, max_epochs, losses)``."""

BASELINE_HORIZON_S = 30.0
"""Horizon up to which the kinematic baselines' margins are fitted [s]."""


def baseline_predictors(step_s: float, input_step_s: float) -> dict[str, WindowPredictor]:
    """The kinematic baselines with their default parameters (no margins yet)."""
    return {
        "cv": ConstantVelocityPredictor(lateral="velocity", step_s=step_s, input_step_s=input_step_s),
        "cv_hold_d": ConstantVelocityPredictor(lateral="hold", step_s=step_s, input_step_s=input_step_s),
        "ca": ConstantAccelerationPredictor(step_s=step_s, input_step_s=input_step_s),
        "no_motion": NoMotionPredictor(step_s=step_s, input_step_s=input_step_s),
    }


def _data_key(folder: Path) -> str | None:
    manifest = read_manifest(folder, verify=False)
    return None if manifest is None else str(manifest.get("key"))


def _fit_margins(pred: WindowPredictor, windows: WindowSet, quantile: float) -> MarginTable:
    fut = pred.predict_states(windows.inputs, None, windows.targets.shape[1])
    err = fut - windows.targets
    return MarginTable.fit(
        err[..., 0], err[..., 1], windows.mask, windows.style, windows.future_times_s(), quantile=quantile
    )


def _val_score(pred: WindowPredictor, val: WindowSet, cfg: PipelineConfig) -> float:
    from mpcmerge.prediction.models.neural import _selection_score, position_rmse, window_p

    fut = pred.predict_states(val.inputs, window_p(val), val.targets.shape[1])
    return _selection_score(
        position_rmse(fut, val.targets, val.mask), val.config.step_s, cfg.selection_horizons_s
    )


def train_models(
    data: str | Path,
    out: str | Path,
    cfg: PipelineConfig | None = None,
    *,
    progress: ProgressFn | None = None,
) -> dict[str, Any]:
    """Train every predictor on a data folder and write the model folder.

    Parameters
    ----------
    data
        A data folder (:func:`mpcmerge.data.dataset.load_dataset`).
    out
        The model folder to write (its ``index.json`` is removed first and written last).
    cfg
        What to train (default :class:`PipelineConfig`).
    progress
        Called after every epoch of every model (see :data:`ProgressFn`).

    Returns
    -------
    dict
        The contents of ``index.json``.

    Raises
    ------
    DataFormatError
        If the data folder is incomplete.
    ConfigError
        If the data has too few events of a style to split, or no windows.
    """
    from mpcmerge.data.dataset import load_dataset
    from mpcmerge.prediction.models.multimodal import CONTEXT_KEY, InteractionPredictor
    from mpcmerge.prediction.models.neural import LSTMPredictor, NeuralPredictor, TransformerPredictor

    cfg = cfg or PipelineConfig()
    t_start = time.perf_counter()
    ds = load_dataset(data)  # bad data stop before the output folder is touched
    events = ds.events
    codes = events["population"].map(style_code).to_numpy()
    split = split_vehicles(events["vehicle_id"].to_numpy(), codes, fractions=cfg.split, seed=cfg.seed)
    for part in ("train", "val"):
        if len(split[part]) == 0:
            raise ConfigError(
                f"predict train: the {part} split is empty; the data has only {len(events)} events"
            )
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    invalidate(folder)
    (folder / "index.json").unlink(missing_ok=True)
    cal_ids = split.get("cal", split["val"])
    fit_events = events[events["vehicle_id"].isin(np.r_[split["train"], split["val"], cal_ids])]
    windows = build_windows(fit_events, ds.tracks, cfg.windows)
    site = SiteGeometry.from_data(ds.tracks, events)
    if cfg.train_interaction:
        windows.extra[CONTEXT_KEY] = window_contexts(
            windows.vehicle_id, windows.t_anchor_s, windows.inputs[:, -1], ds.tracks, site
        )
    train_w, val_w = windows.of_vehicles(split["train"]), windows.of_vehicles(split["val"])
    # the default transformer's conformal margins and merge calibration: validation and
    # calibration vehicles together (never trained on; more vehicles, less noisy quantiles)
    cal_w = windows.of_vehicles(np.unique(np.r_[split["val"], cal_ids]))
    if len(train_w) == 0 or len(val_w) == 0:
        raise ConfigError(
            f"predict train: {len(train_w)} training and {len(val_w)} validation windows; need both. "
            "Use more data or shorter window_choices_s"
        )
    wall: dict[str, float] = {"windows": round(time.perf_counter() - t_start, 2)}
    models: dict[str, dict[str, Any]] = {}
    trained: dict[str, WindowPredictor] = {}

    def stage(name: str) -> Callable[[int, int, dict[str, float]], None] | None:
        if progress is None:
            return None
        return lambda done, total, info: progress(name, done, total, info)

    common: dict[str, Any] = {
        "train_config": cfg.train,
        "seed": cfg.seed,
        "margin_quantile": cfg.margin_quantile,
        "selection_horizons_s": cfg.selection_horizons_s,
    }

    def fit_one(cls: type[NeuralPredictor], name: str, entry: dict[str, Any], **kw: Any) -> NeuralPredictor:
        """Train one model, save ``<name>.pt`` and record it in ``models`` and ``wall``."""
        t0 = time.perf_counter()
        pred = cls.fit(train_w, val_w, name=name, progress=stage(name), **kw, **common)
        pred.save(folder / f"{name}.pt")
        wall[name] = round(time.perf_counter() - t0, 2)
        summary = pred.train_summary
        models[name] = {
            "file": f"{name}.pt",
            **entry,
            "input_window_s": pred.input_window_s,
            "val_score_m": summary["val_selection_score_m"],
            "n_parameters": summary["n_parameters"],
            "best_epoch": summary["best_epoch"],
            "epochs_run": summary["epochs_run"],
            "train_wall_s": wall[name],
            "fit_cpu_s": summary["cpu_s"],
        }
        return pred

    conditioned = (*cfg.features, "p")
    selection: dict[str, Any] = {
        "criterion": f"mean validation position RMSE [m] at {list(cfg.selection_horizons_s)} s"
    }
    default_name = ""
    if cfg.train_interaction:
        t0 = time.perf_counter()
        inter = InteractionPredictor.fit(
            train_w,
            val_w,
            cal_w,
            site=site,
            model_config=cfg.interaction,
            features=conditioned,
            train_config=cfg.train,
            seed=cfg.seed,
            margin_quantile=cfg.margin_quantile,
            conformal_levels=cfg.conformal_levels,
            selection_horizons_s=cfg.selection_horizons_s,
            name="transformer",
            progress=stage("transformer"),
        )
        inter.save(folder / "transformer.pt")
        wall["transformer"] = round(time.perf_counter() - t0, 2)
        summary = inter.train_summary
        models["transformer"] = {
            "file": "transformer.pt",
            "kind": "interaction",
            "conditioned": True,
            "n_modes": inter.n_modes,
            "input_window_s": inter.input_window_s,
            "val_score_m": summary["val_selection_score_m"],
            "n_parameters": summary["n_parameters"],
            "best_epoch": summary["best_epoch"],
            "epochs_run": summary["epochs_run"],
            "train_wall_s": wall["transformer"],
            "fit_cpu_s": summary["cpu_s"],
        }
        trained["transformer"] = inter
        default_name = "transformer"
    for mode in cfg.decoding_modes:
        name = f"transformer_{mode}"
        trained[name] = fit_one(
            TransformerPredictor,
            name,
            {"kind": "transformer", "decoding": mode, "conditioned": True},
            model_config=dataclasses.replace(cfg.transformer, decoding=mode),
            features=conditioned,
        )
    best_mode = ""
    if cfg.decoding_modes:
        best_mode = min(cfg.decoding_modes, key=lambda m: float(models[f"transformer_{m}"]["val_score_m"]))
        selection["decoding"] = {m: models[f"transformer_{m}"]["val_score_m"] for m in cfg.decoding_modes}
        selection["best_decoding"] = best_mode
    if not cfg.train_interaction:
        default_name = f"transformer_{best_mode}"
    if cfg.per_style and best_mode:
        per: dict[str, Any] = {}
        for style in ("normal", "aggressive"):
            per[style] = fit_one(
                TransformerPredictor,
                f"transformer_{best_mode}_{style}",
                {"kind": "transformer", "decoding": best_mode, "conditioned": False, "style": style},
                model_config=dataclasses.replace(cfg.transformer, decoding=best_mode),
                features=cfg.features,
                style=style,
            )
        share = float(np.mean(codes[np.isin(events["vehicle_id"].to_numpy(), split["train"])] == 1))
        mixture = StyleMixturePredictor(per["normal"], per["aggressive"], prior_p_aggressive=share)
        mix_score = round(_val_score(mixture, val_w, cfg), 6)
        cond_score = float(models[f"transformer_{best_mode}"]["val_score_m"])
        selection["per_style_vs_conditioned"] = {"per_style": mix_score, "conditioned": cond_score}
        if mix_score < cond_score and not cfg.train_interaction:
            default_name = "transformer_per_style"
        selection["prior_p_aggressive"] = share
    selection["default"] = default_name
    if cfg.train_lstm:
        fit_one(
            LSTMPredictor,
            "lstm",
            {"kind": "lstm", "conditioned": True},
            model_config=cfg.lstm,
            features=conditioned,
        )
    # kinematic baselines: margins on validation, up to 30 s where the tracks reach
    t0 = time.perf_counter()
    val_events = events[events["vehicle_id"].isin(split["val"])]
    h_base = max(BASELINE_HORIZON_S, cfg.windows.horizon_s)
    val_long = build_windows(val_events, ds.tracks, cfg.windows, horizon_s=h_base)
    baselines: dict[str, Any] = {}
    for name, base in baseline_predictors(cfg.windows.step_s, cfg.windows.input_step_s).items():
        table = _fit_margins(base, val_long, cfg.margin_quantile)
        baselines[name] = {"margins": table.to_dict()}
    write_json(baselines, folder / "baselines.json")
    wall["baselines"] = round(time.perf_counter() - t0, 2)
    wall["total"] = round(time.perf_counter() - t_start, 2)
    index: dict[str, Any] = {
        "format": INDEX_FORMAT,
        "format_version": INDEX_FORMAT_VERSION,
        "mpcmerge_version": __version__,
        "config": cfg.to_dict(),
        "data": {"folder": str(Path(data)), "key": _data_key(Path(data)), "n_events": len(events)},
        "split": {k: [int(v) for v in ids] for k, ids in split.items()},
        "n_windows": {"train": len(train_w), "val": len(val_w), "cal": len(cal_w)},
        "site": site.to_dict(),
        "models": models,
        "baselines": sorted(baselines),
        "selection": selection,
        "default": default_name,
        "wall_s": wall,
    }
    write_json(index, folder / "index.json")
    files = {Path(m["file"]).stem: folder / m["file"] for m in models.values()}
    write_manifest(
        folder,
        str(index["data"]["key"]),
        {**files, "baselines": folder / "baselines.json", "index": folder / "index.json"},
        {"kind": INDEX_FORMAT},
    )
    return index


@dataclass(frozen=True)
class ModelBundle:
    """A loaded model folder."""

    folder: Path
    """Where it lives."""
    index: dict[str, Any]
    """Contents of ``index.json``."""
    predictors: dict[str, WindowPredictor]
    """Name -> predictor: the trained models, ``transformer_per_style`` (if trained) and the
    kinematic baselines with their margins."""

    @property
    def default(self) -> WindowPredictor:
        """The transformer variant chosen on validation (``index["default"]``)."""
        return self.predictors[str(self.index["default"])]

    @property
    def config(self) -> PipelineConfig:
        """The configuration it was trained with."""
        return PipelineConfig.from_dict(self.index["config"])

    @property
    def split(self) -> dict[str, np.ndarray]:
        """Vehicle ids of ``train``, ``val`` and ``test``."""
        return {k: np.asarray(v, dtype=int) for k, v in self.index["split"].items()}


def load_models(folder: str | Path) -> ModelBundle:
    """Load a model folder written by :func:`train_models`.

    Every file listed in the folder's ``manifest.json`` (the checkpoints, ``baselines.json`` and
    ``index.json``) is checked against its SHA-256 there; a folder without a manifest (written
    before it existed, or by a run killed after ``index.json``) is read without that check.

    Raises
    ------
    ModelFormatError
        If ``index.json`` is missing (training did not finish), unreadable or of another format, a
        file changed after training (a flipped byte, a truncated or replaced file; named), or a
        checkpoint is corrupt or does not match.
    """
    from mpcmerge.data.io import manifest_problem
    from mpcmerge.exceptions import CacheError
    from mpcmerge.prediction.models.neural import load_predictor

    folder = Path(folder)
    path = folder / "index.json"
    fix = "retrain it with `mpcmerge predict train --data DIR --out DIR`"
    if not path.is_file():
        raise ModelFormatError(
            f"{folder}: not a complete model folder (index.json missing); "
            "train one with `mpcmerge predict train --data DIR --out DIR`"
        )
    try:
        manifest = read_manifest(folder, verify=False)
    except CacheError as exc:
        raise ModelFormatError(f"{exc}; {fix}") from exc
    if manifest is not None and manifest.get("kind") != INDEX_FORMAT:
        raise ModelFormatError(
            f"{folder}: not a model folder (its manifest.json is of another kind of folder); "
            "give the --out folder of `mpcmerge predict train`"
        )
    try:
        index = json.loads(path.read_bytes())
    except (OSError, ValueError) as exc:  # JSONDecodeError, UnicodeDecodeError
        raise ModelFormatError(f"{path}: not valid JSON ({exc}); {fix}") from exc
    if not isinstance(index, dict):
        raise ModelFormatError(f"{path}: a JSON {type(index).__name__}, expected an object; {fix}")
    if index.get("format") != INDEX_FORMAT or index.get("format_version") != INDEX_FORMAT_VERSION:
        raise ModelFormatError(
            f"{path}: format {index.get('format')!r} version {index.get('format_version')!r}; expected "
            f"{INDEX_FORMAT!r} version {INDEX_FORMAT_VERSION}; retrain with this mpcmerge ({__version__})"
        )
    try:
        predictors: dict[str, WindowPredictor] = {}
        for name, info in index["models"].items():
            predictors[name] = load_predictor(folder / info["file"])
        per = [n for n, i in index["models"].items() if not i.get("conditioned", True)]
        if len(per) == 2:
            by_style = {index["models"][n]["style"]: predictors[n] for n in per}
            predictors["transformer_per_style"] = StyleMixturePredictor(
                by_style["normal"],
                by_style["aggressive"],
                prior_p_aggressive=float(index["selection"].get("prior_p_aggressive", 0.5)),
            )
        wcfg = PipelineConfig.from_dict(index["config"]).windows
    except ModelFormatError:
        raise
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise ModelFormatError(f"{path}: malformed model index ({type(exc).__name__}: {exc}); {fix}") from exc
    bpath = folder / "baselines.json"
    try:
        base = json.loads(bpath.read_bytes())
        for name, pred in baseline_predictors(wcfg.step_s, wcfg.input_step_s).items():
            if name in base:
                pred.margins = MarginTable.from_dict(base[name]["margins"])
                pred.max_horizon_s = pred.margins.max_horizon_s
            predictors[name] = pred
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise ModelFormatError(f"{bpath}: unreadable ({type(exc).__name__}: {exc}); {fix}") from exc
    if index.get("default") not in predictors:
        raise ModelFormatError(f"{path}: default model {index.get('default')!r} is not in the folder")
    # last, so that an unreadable file gets its own message first
    problem = None if manifest is None else manifest_problem(folder, manifest)
    if problem is not None:
        raise ModelFormatError(f"{folder}: {problem}: the file is corrupted or was replaced; {fix}")
    return ModelBundle(folder=folder, index=index, predictors=predictors)


def load_default_predictor(folder: str | Path) -> WindowPredictor:
    """The predictor the planner should use: the transformer variant chosen on validation.

    Examples
    --------
    >>> predictor = load_default_predictor("runs/models")  # doctest: +SKIP
    >>> pred = predictor.predict(history, 10.0, dt_s=0.1, p_aggressive=0.8)  # doctest: +SKIP
    """
    return load_models(folder).default
