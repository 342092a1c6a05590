# ruff: noqa: N803, N806  (scikit-learn naming: X is a data matrix, K the K-sequences, C the L2 constant)
"""Measuring the style stage: clusters against the truth, early prediction against labels and truth.

Protocol (paper §5.2, made repeatable):

* **Clusters.** :class:`DrivingStyleClusterer` on all events, once with the paper's features and
  once with the better set; sizes, the cluster -> style rule, and — where the simulator knows the
  populations — the adjusted Rand index and the purity against them. A few other physically
  motivated feature sets are listed beside them with the label-free silhouette score.
* **Early prediction.** For every step ``i`` after A up to ``max_time_s``, the
  :class:`StyleClassifier` of step ``i`` is trained on 80 % of the vehicles and tested on the
  other 20 % (``GroupShuffleSplit`` by vehicle id: all events of a vehicle fall on one side),
  repeated ``n_repeats`` times with a fixed seed; the same splits serve every step and every
  label set. Labels: the better set's clusters (the paper's protocol), the paper set's clusters,
  and the true populations (which the paper could not measure). Each step reports the mean over
  the splits of accuracy (eq. 21), balanced accuracy and ROC AUC, each with the 2.5–97.5
  percentile interval over the splits; the majority-class baseline predicts the training
  majority for every test event. The best step maximises mean accuracy (ties: the earliest); its
  confusion matrix sums the test predictions of all splits.

Clusters are fitted on all events before splitting, as in the paper: the labels are a property of
the data set, which the classifier then learns to predict early.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import sklearn
from scipy.stats import rankdata
from sklearn.metrics import adjusted_rand_score, silhouette_score
from sklearn.model_selection import GroupShuffleSplit

from mpcmerge import __version__
from mpcmerge.data.events import MergeEvent, events_table
from mpcmerge.data.io import jsonable, write_json
from mpcmerge.exceptions import ConfigError, DataFormatError
from mpcmerge.style.classifier import StyleClassifier
from mpcmerge.style.clustering import DrivingStyleClusterer
from mpcmerge.style.features import (
    AGGRESSIVE,
    CANDIDATE_FEATURE_SETS,
    KINEMATIC_FEATURES,
    NORMAL,
    PAPER_FEATURES,
    STYLE_NAMES,
    feature_table,
    k_matrix,
    step_times_s,
    truth_labels,
)

__all__ = [
    "PAPER_RESULTS",
    "StyleEvalConfig",
    "StyleEvaluation",
    "cluster_purity",
    "cluster_report",
    "early_prediction_curve",
    "evaluate_style",
    "evaluate_style_folder",
    "grouped_splits",
    "roc_auc",
    "step_nearest",
    "write_report",
]

logger = logging.getLogger(__name__)

PAPER_RESULTS: dict[str, Any] = {
    "n_events": 202,
    "cluster_sizes": {"aggressive": 99, "normal": 103},
    "best_step": 4,
    "best_t_s": 0.13,
    "best_accuracy": 0.74,
    "split": "80/20 train/test, once",
}
"""What the paper reports (§5.2) for its 202 Qujiang merges, for side-by-side tables."""


@dataclass(frozen=True, kw_only=True)
class StyleEvalConfig:
    """Settings of :func:`evaluate_style`."""

    paper_features: tuple[str, ...] = PAPER_FEATURES
    """The paper's clustering features (§4.2)."""
    better_features: tuple[str, ...] = KINEMATIC_FEATURES
    """The better clustering features; its clusters are the classifier's labels."""
    max_time_s: float = 2.0
    """Evaluate the steps up to this time after A [s] (the first step at or beyond it included)."""
    n_repeats: int = 30
    """Number of random grouped 80/20 splits (at least 20 for the percentile intervals)."""
    test_size: float = 0.2
    """Fraction of vehicles in each test split."""
    C: float = 1.0
    """Inverse L2 strength of the logistic regressions (:class:`StyleClassifier`)."""
    n_init: int = 10
    """K-means initialisations."""
    random_state: int = 0
    """Seed of K-means and of the splits."""
    report_times_s: tuple[float, ...] = (0.13, 1.0)
    """Times after A [s] summarised in ``metrics["at_times"]`` (the nearest step to each; keys
    formatted with two decimals, e.g. ``"0.13"``)."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.max_time_s) and self.max_time_s > 0):
            raise ConfigError(f"StyleEvalConfig.max_time_s must be positive, got {self.max_time_s!r}")
        if self.n_repeats < 20:
            raise ConfigError(
                f"StyleEvalConfig.n_repeats must be at least 20 for a 95 % percentile interval, "
                f"got {self.n_repeats}"
            )
        if not 0 < self.test_size < 1:
            raise ConfigError(f"StyleEvalConfig.test_size must be in (0, 1), got {self.test_size!r}")
        if not (math.isfinite(self.C) and self.C > 0):
            raise ConfigError(f"StyleEvalConfig.C must be positive, got {self.C!r}")
        if self.n_init < 10:
            raise ConfigError(f"StyleEvalConfig.n_init must be at least 10, got {self.n_init}")
        for name in ("paper_features", "better_features"):
            if len(getattr(self, name)) == 0:
                raise ConfigError(f"StyleEvalConfig.{name} must name at least one feature")

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form (recorded in the metrics)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


@dataclass(frozen=True)
class StyleEvaluation:
    """Everything :func:`evaluate_style` measured, with the models fitted on all events."""

    metrics: dict[str, Any]
    """The JSON-able metrics (written to ``metrics.json``)."""
    events: pd.DataFrame
    """The events table, with columns ``cluster_paper`` and ``cluster_better`` (style labels)."""
    clusterers: dict[str, DrivingStyleClusterer]
    """``"paper"`` and ``"better"`` clusterers fitted on all events."""
    classifiers: dict[str, StyleClassifier]
    """Classifiers fitted on all events: ``"clusters"`` (better-set cluster labels) and, where
    the truth is known, ``"truth"``."""


def cluster_purity(truth: np.ndarray, labels: np.ndarray) -> float:
    """Fraction of events whose cluster's majority true class is their own (orientation-free)."""
    truth = np.asarray(truth)
    labels = np.asarray(labels)
    total = 0
    for c in np.unique(labels):
        _, counts = np.unique(truth[labels == c], return_counts=True)
        total += int(counts.max())
    return total / len(truth)


def cluster_report(
    events: pd.DataFrame,
    features: Sequence[str],
    truth: np.ndarray | None,
    *,
    n_init: int = 10,
    random_state: int = 0,
) -> tuple[dict[str, Any], DrivingStyleClusterer]:
    """Fit a :class:`DrivingStyleClusterer` and describe it.

    Parameters
    ----------
    events
        Events table.
    features
        Feature names (see :func:`mpcmerge.style.features.feature_table`).
    truth
        True style labels (1 aggressive, 0 normal) or ``None``.
    n_init
        K-means restarts.
    random_state
        K-means seed.

    Returns
    -------
    tuple of (dict, DrivingStyleClusterer)
        The description — ``features``, ``cluster_sizes``, ``mapping_rule``, ``centres`` (per
        style, in the features' units), ``silhouette`` (standardised space), and
        ``ari_vs_truth``, ``purity_vs_truth``, ``agreement_vs_truth`` (fraction whose style label
        equals the truth: also checks the rule's orientation) or ``None`` without truth — and
        the fitted clusterer.
    """
    clusterer = DrivingStyleClusterer(features=tuple(features), n_init=n_init, random_state=random_state)
    clusterer.fit(events)
    labels = clusterer.labels_
    z = clusterer.pipeline_[0].transform(feature_table(events, list(features)).to_numpy())
    report: dict[str, Any] = {
        "features": list(features),
        "cluster_sizes": clusterer.cluster_sizes(),
        "mapping_rule": clusterer.mapping_rule_,
        "centres": {
            STYLE_NAMES[s]: {
                str(f): float(v)
                for f, v in zip(clusterer.feature_names_, clusterer.cluster_centers_[s], strict=True)
            }
            for s in (AGGRESSIVE, NORMAL)
        },
        "silhouette": float(silhouette_score(z, labels)) if len(np.unique(labels)) > 1 else None,
        "ari_vs_truth": None,
        "purity_vs_truth": None,
        "agreement_vs_truth": None,
    }
    if truth is not None:
        report["ari_vs_truth"] = float(adjusted_rand_score(truth, labels))
        report["purity_vs_truth"] = float(cluster_purity(truth, labels))
        report["agreement_vs_truth"] = float(np.mean(truth == labels))
    return report, clusterer


def grouped_splits(
    groups: np.ndarray, *, n_repeats: int, test_size: float, random_state: int
) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n_repeats`` random (train, test) index pairs, never splitting a group (vehicle)."""
    groups = np.asarray(groups)
    n_groups = len(np.unique(groups))
    if n_groups < 2:
        raise DataFormatError(
            f"grouped_splits: the events come from {n_groups} vehicle(s); a grouped split needs at least 2"
        )
    gss = GroupShuffleSplit(n_splits=n_repeats, test_size=test_size, random_state=random_state)
    zeros = np.zeros(len(groups))
    return [(tr, te) for tr, te in gss.split(zeros, zeros, groups)]


def step_nearest(t_s: np.ndarray, time_s: float) -> int:
    """The step (1-based) whose time after A is nearest ``time_s`` (ties: the earlier)."""
    return int(np.argmin(np.abs(np.asarray(t_s) - time_s))) + 1


def _balanced_accuracy(y: np.ndarray, pred: np.ndarray) -> float:
    """Mean recall over the classes present in ``y`` (scikit-learn's definition, without its warning)."""
    return float(np.mean([np.mean(pred[y == c] == c) for c in np.unique(y)]))


def roc_auc(y: np.ndarray, score: np.ndarray) -> float:
    """Area under the ROC curve of ``score`` for ``y == 1`` (Mann–Whitney form, ties count half).

    Equal to :func:`sklearn.metrics.roc_auc_score`, without its input checks (it is called for
    every step of every split). NaN if ``y`` has one class only.
    """
    y = np.asarray(y)
    n_pos = int(np.sum(y == 1))
    n_neg = len(y) - n_pos
    if n_pos == 0 or n_neg == 0:
        return math.nan
    ranks = rankdata(score)  # average ranks for ties
    return float((np.sum(ranks[y == 1]) - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def _mean_ci(x: np.ndarray) -> tuple[float | None, list[float] | None]:
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    if len(x) == 0:
        return None, None
    lo, hi = np.percentile(x, [2.5, 97.5])
    return float(np.mean(x)), [float(lo), float(hi)]


def early_prediction_curve(
    K: np.ndarray,
    t_s: np.ndarray,
    y: np.ndarray,
    splits: Sequence[tuple[np.ndarray, np.ndarray]],
    *,
    C: float = 1.0,
    dt_s: float | None = None,
    progress: Callable[[], None] | None = None,
) -> dict[str, Any]:
    """Accuracy, balanced accuracy and AUC of the per-step classifiers over repeated splits.

    Parameters
    ----------
    K
        K-sequences, shape ``(n_events, n_steps)`` [m/s].
    t_s
        Time after A of each step [s], shape ``(n_steps,)``.
    y
        Labels, 1 aggressive / 0 normal, shape ``(n_events,)``.
    splits
        (train, test) index pairs (:func:`grouped_splits`).
    C
        Inverse L2 strength.
    dt_s
        Recorded in the classifiers (not used by the evaluation).
    progress
        Called once per split.

    Returns
    -------
    dict
        ``majority_baseline`` (mean test accuracy of predicting the training majority),
        ``majority_baseline_ci95``, ``accuracy_by_step`` (one entry per step: ``step``, ``t_s``,
        ``accuracy``, ``ci95`` (of accuracy), ``balanced_accuracy``, ``balanced_accuracy_ci95``,
        ``auc``, ``auc_ci95``, ``n_splits_auc``), ``best_step`` (the entry of the best step plus
        ``confusion_matrix`` ``[[TN, FP], [FN, TP]]`` summed over the splits, rows true
        normal/aggressive, columns predicted), ``n_splits``, ``n_splits_skipped`` (splits whose
        training part had one class).
    """
    y = np.asarray(y, dtype=np.int64)
    n_steps = K.shape[1]
    acc = np.full((len(splits), n_steps), np.nan)
    bal = np.full_like(acc, np.nan)
    auc = np.full_like(acc, np.nan)
    base = np.full(len(splits), np.nan)
    conf = np.zeros((n_steps, 2, 2), dtype=np.int64)
    skipped = 0
    for r, (tr, te) in enumerate(splits):
        if len(np.unique(y[tr])) < 2:
            skipped += 1
            logger.warning("split %d: the training part has one class only; skipped", r)
            if progress:
                progress()
            continue
        clf = StyleClassifier(max_steps=n_steps, C=C, dt_s=dt_s).fit(K[tr], y[tr])
        majority = int(np.mean(y[tr]) > 0.5)
        base[r] = float(np.mean(y[te] == majority))
        for i in range(1, n_steps + 1):
            p = clf.p_aggressive(K[te], step=i)
            pred = (p >= 0.5).astype(np.int64)
            acc[r, i - 1] = float(np.mean(pred == y[te]))
            bal[r, i - 1] = _balanced_accuracy(y[te], pred)
            auc[r, i - 1] = roc_auc(y[te], p)
            np.add.at(conf[i - 1], (y[te], pred), 1)
        if progress:
            progress()
    entries = []
    for i in range(n_steps):
        a, a_ci = _mean_ci(acc[:, i])
        b, b_ci = _mean_ci(bal[:, i])
        u, u_ci = _mean_ci(auc[:, i])
        entries.append(
            {
                "step": i + 1,
                "t_s": round(float(t_s[i]), 6),
                "accuracy": a,
                "ci95": a_ci,
                "balanced_accuracy": b,
                "balanced_accuracy_ci95": b_ci,
                "auc": u,
                "auc_ci95": u_ci,
                "n_splits_auc": int(np.sum(np.isfinite(auc[:, i]))),
            }
        )
    mean_acc = np.array([-1.0 if e["accuracy"] is None else e["accuracy"] for e in entries])
    best = int(np.argmax(mean_acc))
    b_mean, b_ci = _mean_ci(base)
    return {
        "majority_baseline": b_mean,
        "majority_baseline_ci95": b_ci,
        "accuracy_by_step": entries,
        "best_step": {**entries[best], "confusion_matrix": conf[best].tolist()},
        "n_splits": len(splits),
        "n_splits_skipped": skipped,
    }


def _n_steps_for(t_first: np.ndarray, max_time_s: float) -> int:
    """Smallest number of steps whose last time reaches ``max_time_s`` (within a millisecond)."""
    reach = np.flatnonzero(t_first >= max_time_s - 1e-3)
    return int(reach[0]) + 1 if len(reach) else len(t_first)


def evaluate_style(
    events: Sequence[MergeEvent],
    cfg: StyleEvalConfig | None = None,
    *,
    progress: Callable[[int, int], None] | None = None,
) -> StyleEvaluation:
    """Run the whole style protocol (module docstring) on a set of merge events.

    Parameters
    ----------
    events
        Merge events with their series (e.g. ``load_dataset(dir).merge_events()``).
    cfg
        Settings (default :class:`StyleEvalConfig`).
    progress
        ``progress(done, total)`` after each classifier split.

    Returns
    -------
    StyleEvaluation
        Metrics (the layout of ``metrics.json``, see ``docs/style.md``) and the fitted models.

    Raises
    ------
    DataFormatError
        If there are too few events or vehicles, a feature is missing or not finite, an event's
        series ends before ``max_time_s`` after A, or the events have different sampling intervals.
    """
    cfg = cfg or StyleEvalConfig()
    if len(events) < 10:
        raise DataFormatError(
            f"evaluate_style: {len(events)} event(s) is too few to cluster and to split 80/20 "
            "repeatedly; at least 10 are needed (the paper had 202)"
        )
    table = events_table(list(events))
    truth = truth_labels(table["population"].to_numpy())
    dt_s = round(float(table["dt_s"].iloc[0]), 9)
    t_first, _ = events[0].k_series()
    n_steps = _n_steps_for(t_first, cfg.max_time_s)
    t_s = step_times_s(events, n_steps)
    K = k_matrix(events, n_steps)

    paper, paper_clusterer = cluster_report(
        table, cfg.paper_features, truth, n_init=cfg.n_init, random_state=cfg.random_state
    )
    better, better_clusterer = cluster_report(
        table, cfg.better_features, truth, n_init=cfg.n_init, random_state=cfg.random_state
    )
    candidates = []
    for name, feats in CANDIDATE_FEATURE_SETS.items():
        rep, _ = cluster_report(table, feats, truth, n_init=cfg.n_init, random_state=cfg.random_state)
        candidates.append(
            {
                "name": name,
                "features": list(feats),
                "silhouette": rep["silhouette"],
                "ari_vs_truth": rep["ari_vs_truth"],
                "purity_vs_truth": rep["purity_vs_truth"],
                "cluster_sizes": rep["cluster_sizes"],
            }
        )
    targets: dict[str, np.ndarray] = {
        "clusters": better_clusterer.labels_,
        "paper_clusters": paper_clusterer.labels_,
    }
    if truth is not None:
        targets["truth"] = truth
    splits = grouped_splits(
        table["vehicle_id"].to_numpy(),
        n_repeats=cfg.n_repeats,
        test_size=cfg.test_size,
        random_state=cfg.random_state,
    )
    total = len(targets) * len(splits)
    done = [0]

    def tick() -> None:
        done[0] += 1
        if progress:
            progress(done[0], total)

    curves = {
        name: early_prediction_curve(K, t_s, y, splits, C=cfg.C, dt_s=dt_s, progress=tick)
        for name, y in targets.items()
    }
    at_times: dict[str, Any] = {}
    for time_s in cfg.report_times_s:
        i = step_nearest(t_s, time_s)
        at_times[f"{time_s:.2f}"] = {name: curve["accuracy_by_step"][i - 1] for name, curve in curves.items()}
    clusters = curves["clusters"]
    metrics: dict[str, Any] = {
        "n_events": len(table),
        "n_vehicles": int(table["vehicle_id"].nunique()),
        "dt_s": dt_s,
        "n_steps": n_steps,
        "population_sizes": (
            None if truth is None else {STYLE_NAMES[s]: int(np.sum(truth == s)) for s in (AGGRESSIVE, NORMAL)}
        ),
        "cluster_sizes": better["cluster_sizes"],
        "ari_vs_truth": better["ari_vs_truth"],
        "purity_vs_truth": better["purity_vs_truth"],
        "majority_baseline": clusters["majority_baseline"],
        "accuracy_by_step": clusters["accuracy_by_step"],
        "best_step": clusters["best_step"],
        "labels": "accuracy_by_step / best_step / majority_baseline: against the better set's clusters "
        "(the paper's protocol); see classifier.* for the paper set's clusters and the truth",
        "clustering": {"paper": paper, "better": better, "candidates": candidates},
        "classifier": curves,
        "at_times": at_times,
        "paper": PAPER_RESULTS,
        "config": cfg.to_dict(),
        "mpcmerge_version": __version__,
        "sklearn_version": sklearn.__version__,
    }
    table = table.assign(cluster_paper=paper_clusterer.labels_, cluster_better=better_clusterer.labels_)
    classifiers = {
        name: StyleClassifier(max_steps=n_steps, C=cfg.C, dt_s=dt_s).fit(K, y)
        for name, y in targets.items()
        if name != "paper_clusters"
    }
    return StyleEvaluation(
        metrics=jsonable(metrics),
        events=table,
        clusterers={"paper": paper_clusterer, "better": better_clusterer},
        classifiers=classifiers,
    )


def write_report(evaluation: StyleEvaluation, out: str | Path) -> dict[str, Path]:
    """Write the metrics, the figures and the fitted models of an evaluation into a folder.

    Files: ``metrics.json``; ``accuracy_vs_time.png`` (:func:`~mpcmerge.style.figures.plot_accuracy_curve`);
    ``clusters.png`` (:func:`~mpcmerge.style.figures.plot_clusters`); ``clusterer_paper.json``,
    ``clusterer_better.json``, ``classifier_clusters.json`` and, with ground truth,
    ``classifier_truth.json`` (:func:`~mpcmerge.style.persistence.save_model`). Each is written
    atomically; ``metrics.json`` last.

    Parameters
    ----------
    evaluation
        The result of :func:`evaluate_style`.
    out
        Output folder (created if missing).

    Returns
    -------
    dict of str to pathlib.Path
        What was written, by name.
    """
    from mpcmerge.style.figures import plot_accuracy_curve, plot_clusters
    from mpcmerge.style.persistence import save_model

    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    written: dict[str, Path] = {
        "accuracy_figure": plot_accuracy_curve(evaluation.metrics, folder / "accuracy_vs_time.png"),
        "clusters_figure": plot_clusters(evaluation.events, folder / "clusters.png"),
    }
    for name, model in evaluation.clusterers.items():
        written[f"clusterer_{name}"] = save_model(model, folder / f"clusterer_{name}.json")
    for name, clf in evaluation.classifiers.items():
        written[f"classifier_{name}"] = save_model(clf, folder / f"classifier_{name}.json")
    write_json(evaluation.metrics, folder / "metrics.json")
    written["metrics"] = folder / "metrics.json"
    return written


def evaluate_style_folder(
    data: str | Path,
    out: str | Path,
    config: StyleEvalConfig | None = None,
    *,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[StyleEvaluation, dict[str, Path]]:
    """The style stage on a data folder (what ``mpcmerge style evaluate`` and the demo run).

    :func:`evaluate_style` on the folder's merge events, then :func:`write_report` into ``out``.

    Returns
    -------
    (StyleEvaluation, dict of str to pathlib.Path)
        The evaluation and the files written.
    """
    from mpcmerge.data.dataset import load_dataset

    evaluation = evaluate_style(load_dataset(data).merge_events(), config, progress=progress)
    return evaluation, write_report(evaluation, out)
