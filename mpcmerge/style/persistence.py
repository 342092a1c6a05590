"""Saving and loading fitted style models as checksummed JSON (no pickle).

A model file is a JSON object::

    {"format": "mpcmerge-style-model", "format_version": 1, "kind": "StyleClassifier",
     "mpcmerge_version": "0.1.0", "sklearn_version": "1.9.1", "model": {...}, "sha256": "..."}

``model`` holds the estimator's parameters and the numbers its predictions need: scaler means and
scales, K-means centres (standardised units) and the cluster -> style mapping, logistic-regression
coefficients per step, the feature list and the labels. ``sha256`` is the hash of the canonical
JSON of everything else, so a file edited or truncated by accident is refused. JSON is used instead
of pickle/joblib because loading it runs no code and does not depend on scikit-learn's private
object layout; the price is that only these two estimators can be saved.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any, cast

import numpy as np
import sklearn
from sklearn.cluster import KMeans
from sklearn.exceptions import NotFittedError
from sklearn.linear_model import LogisticRegression
from sklearn.pipeline import Pipeline
from sklearn.preprocessing import StandardScaler
from sklearn.utils.validation import check_is_fitted

from mpcmerge import __version__
from mpcmerge.data.io import write_json
from mpcmerge.exceptions import ConfigError, ModelFormatError
from mpcmerge.style.classifier import StyleClassifier
from mpcmerge.style.clustering import DrivingStyleClusterer

__all__ = ["MODEL_FORMAT", "MODEL_FORMAT_VERSION", "load_model", "save_model"]

MODEL_FORMAT = "mpcmerge-style-model"
"""Value of the ``format`` field of every model file."""
MODEL_FORMAT_VERSION = 1
"""Bumped whenever the layout of ``model`` changes; files of another version are refused."""

Model = DrivingStyleClusterer | StyleClassifier


def _checksum(doc: dict[str, Any]) -> str:
    body = {k: v for k, v in doc.items() if k != "sha256"}
    blob = json.dumps(body, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(blob.encode()).hexdigest()


def _scaler_state(sc: StandardScaler) -> dict[str, Any]:
    return {
        "mean": sc.mean_.tolist(),
        "scale": sc.scale_.tolist(),
        "var": sc.var_.tolist(),
        "n_samples_seen": int(np.max(sc.n_samples_seen_)),
    }


def _scaler_from(state: dict[str, Any]) -> StandardScaler:
    sc = StandardScaler()
    sc.mean_ = np.asarray(state["mean"], dtype=float)
    sc.scale_ = np.asarray(state["scale"], dtype=float)
    sc.var_ = np.asarray(state["var"], dtype=float)
    sc.n_samples_seen_ = int(state["n_samples_seen"])
    sc.n_features_in_ = len(sc.mean_)
    return sc


def _label(value: Any) -> Any:
    """A class label as a JSON value (numpy scalars to Python)."""
    return value.item() if isinstance(value, np.generic) else value


def _clusterer_state(m: DrivingStyleClusterer) -> dict[str, Any]:
    km = m.pipeline_[-1]
    rs = m.random_state if isinstance(m.random_state, int) or m.random_state is None else None
    return {
        "params": {
            "features": None if m.features is None else [str(f) for f in m.features],
            "n_init": int(m.n_init),
            "max_iter": int(m.max_iter),
            "random_state": rs,
        },
        "feature_names": [str(f) for f in m.feature_names_],
        "feature_names_in": (
            [str(f) for f in m.feature_names_in_] if hasattr(m, "feature_names_in_") else None
        ),
        "scaler": _scaler_state(m.pipeline_[0]),
        "centres_standardised": np.asarray(km.cluster_centers_).tolist(),
        "cluster_to_style": m.cluster_to_style_.tolist(),
        "kmeans_labels": np.asarray(km.labels_).tolist(),
        "inertia": float(km.inertia_),
        "n_iter": int(m.n_iter_),
        "mapping_rule": m.mapping_rule_,
    }


def _clusterer_from(state: dict[str, Any]) -> DrivingStyleClusterer:
    p = state["params"]
    m = DrivingStyleClusterer(
        features=None if p["features"] is None else tuple(p["features"]),
        n_init=int(p["n_init"]),
        max_iter=int(p["max_iter"]),
        random_state=p["random_state"],
    )
    centres = np.asarray(state["centres_standardised"], dtype=float)
    # A fitted K-means through the public API only (no private attributes): one Lloyd step from
    # the centres on the centres themselves, then the stored centres set exactly (fit centres the
    # data internally, which can change the last bit).
    km = KMeans(n_clusters=len(centres), init=centres, n_init=1, max_iter=1).fit(centres)
    if not np.allclose(km.cluster_centers_, centres, rtol=1e-12, atol=1e-12):  # pragma: no cover
        raise ModelFormatError("could not restore the K-means centres")
    km.cluster_centers_ = centres
    km.labels_ = np.asarray(state["kmeans_labels"], dtype=np.int32)
    km.inertia_ = float(state["inertia"])
    km.n_iter_ = int(state["n_iter"])
    m.pipeline_ = Pipeline([("scale", _scaler_from(state["scaler"])), ("kmeans", km)])
    m.feature_names_ = np.asarray(state["feature_names"], dtype=object)
    if state["feature_names_in"] is not None:
        m.feature_names_in_ = np.asarray(state["feature_names_in"], dtype=object)
    m.n_features_in_ = len(m.feature_names_)
    m.n_iter_ = int(state["n_iter"])
    m._set_mapping()
    if m.cluster_to_style_.tolist() != list(state["cluster_to_style"]):
        raise ModelFormatError(
            f"stored cluster -> style mapping {state['cluster_to_style']} differs from the rule's "
            f"{m.cluster_to_style_.tolist()}"
        )
    m.labels_ = m.cluster_to_style_[km.labels_].astype(np.int64)
    return m


def _classifier_state(m: StyleClassifier) -> dict[str, Any]:
    steps = []
    for pipe in m.pipelines_:
        lr = pipe[-1]
        steps.append(
            {
                "scaler": _scaler_state(pipe[0]),
                "coef": np.asarray(lr.coef_).ravel().tolist(),
                "intercept": float(np.asarray(lr.intercept_).ravel()[0]),
                "n_iter": int(np.asarray(lr.n_iter_).ravel()[0]),
            }
        )
    return {
        "params": {
            "max_steps": None if m.max_steps is None else int(m.max_steps),
            "C": float(m.C),
            "max_iter": int(m.max_iter),
            "aggressive_label": _label(m.aggressive_label),
            "dt_s": None if m.dt_s is None else float(m.dt_s),
        },
        "classes": [_label(c) for c in m.classes_],
        "class_prior": m.class_prior_.tolist(),
        "n_features_in": int(m.n_features_in_),
        "feature_names_in": (
            [str(f) for f in m.feature_names_in_] if hasattr(m, "feature_names_in_") else None
        ),
        "steps": steps,
    }


def _classifier_from(state: dict[str, Any]) -> StyleClassifier:
    p = state["params"]
    m = StyleClassifier(
        max_steps=p["max_steps"],
        C=float(p["C"]),
        max_iter=int(p["max_iter"]),
        aggressive_label=p["aggressive_label"],
        dt_s=p["dt_s"],
    )
    m.classes_ = np.asarray(state["classes"])
    m.class_prior_ = np.asarray(state["class_prior"], dtype=float)
    m.n_features_in_ = int(state["n_features_in"])
    if state["feature_names_in"] is not None:
        m.feature_names_in_ = np.asarray(state["feature_names_in"], dtype=object)
    m.pipelines_ = []
    for i, s in enumerate(state["steps"], start=1):
        coef = np.asarray(s["coef"], dtype=float)
        if coef.shape != (i,) or len(s["scaler"]["mean"]) != i:
            raise ModelFormatError(f"step {i} has {coef.size} coefficient(s), expected {i}")
        lr = LogisticRegression(C=m.C, max_iter=m.max_iter)
        lr.coef_ = coef[None, :]
        lr.intercept_ = np.array([float(s["intercept"])])
        lr.classes_ = m.classes_
        lr.n_features_in_ = i
        lr.n_iter_ = np.array([int(s["n_iter"])], dtype=np.int32)
        m.pipelines_.append(Pipeline([("scale", _scaler_from(s["scaler"])), ("logreg", lr)]))
    m.n_steps_ = len(m.pipelines_)
    m.n_iter_ = np.array([int(s["n_iter"]) for s in state["steps"]])
    return m


_KINDS: dict[str, tuple[type[Any], Callable[[Any], dict[str, Any]], Callable[[dict[str, Any]], Any]]] = {
    "DrivingStyleClusterer": (DrivingStyleClusterer, _clusterer_state, _clusterer_from),
    "StyleClassifier": (StyleClassifier, _classifier_state, _classifier_from),
}


def save_model(model: Model, path: str | Path) -> Path:
    """Write a fitted clusterer or classifier to a JSON model file (atomically).

    Parameters
    ----------
    model
        A fitted :class:`DrivingStyleClusterer` or :class:`StyleClassifier`.
    path
        File to write (conventionally ``*.json``).

    Returns
    -------
    pathlib.Path
        ``path``.

    Raises
    ------
    ConfigError
        If the model is of another type or not fitted.
    OutputError
        If the file cannot be written (full disk, read-only folder); no file is left behind.
    """
    kind = type(model).__name__
    if kind not in _KINDS:
        raise ConfigError(f"save_model: cannot save a {kind}; only {sorted(_KINDS)} are supported")
    try:
        check_is_fitted(model)
    except NotFittedError as exc:
        raise ConfigError(f"save_model: the {kind} is not fitted; call fit() before saving it") from exc
    _, state_of, _ = _KINDS[kind]
    doc: dict[str, Any] = {
        "format": MODEL_FORMAT,
        "format_version": MODEL_FORMAT_VERSION,
        "kind": kind,
        "mpcmerge_version": __version__,
        "sklearn_version": sklearn.__version__,
        "model": state_of(model),
    }
    doc["sha256"] = _checksum(doc)
    path = Path(path)
    write_json(doc, path)
    return path


def load_model(path: str | Path, kind: type[Model] | None = None) -> Model:
    """Read a model file written by :func:`save_model`.

    Parameters
    ----------
    path
        The model file.
    kind
        Expected class (:class:`DrivingStyleClusterer` or :class:`StyleClassifier`); ``None``
        accepts either.

    Returns
    -------
    DrivingStyleClusterer or StyleClassifier
        The fitted model; it predicts exactly as the saved one did.

    Raises
    ------
    ModelFormatError
        If the file is missing, not JSON, not a model file, corrupted (checksum), of another kind
        than ``kind``, or of another format version.
    """
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError as exc:
        raise ModelFormatError(f"model file {path} does not exist") from exc
    except OSError as exc:  # a folder, no permission
        raise ModelFormatError(f"{path}: cannot read the model file ({exc.strerror or exc})") from exc
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ModelFormatError(
            f"{path}: not a valid model file (not JSON: {exc}); it is corrupted or not written by "
            "mpcmerge.style.save_model: save the model again"
        ) from exc
    if not isinstance(doc, dict) or doc.get("format") != MODEL_FORMAT:
        got = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
        raise ModelFormatError(
            f"{path}: not an mpcmerge style model file (format {got!r}, expected {MODEL_FORMAT!r})"
        )
    version = doc.get("format_version")
    if version != MODEL_FORMAT_VERSION:
        raise ModelFormatError(
            f"{path}: model format version {version!r} "
            f"(written by mpcmerge {doc.get('mpcmerge_version')!r}); "
            f"this mpcmerge {__version__} reads version {MODEL_FORMAT_VERSION} only: refit the model "
            "(e.g. `mpcmerge style evaluate`) and save it again"
        )
    try:
        checksum = _checksum(doc)
    except ValueError:  # NaN or Infinity in the file: never written by save_model
        checksum = None
    if checksum is None or doc.get("sha256") != checksum:
        raise ModelFormatError(
            f"{path}: checksum mismatch: the file changed after it was written (corrupted or edited); "
            "save the model again"
        )
    name = doc.get("kind")
    if name not in _KINDS:
        raise ModelFormatError(f"{path}: unknown model kind {name!r}; expected one of {sorted(_KINDS)}")
    cls, _, build = _KINDS[name]
    if kind is not None and cls is not kind:
        raise ModelFormatError(f"{path}: holds a {name}, expected a {kind.__name__}")
    try:
        model = build(doc["model"])
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        if isinstance(exc, ModelFormatError):
            raise ModelFormatError(f"{path}: {exc}") from exc
        raise ModelFormatError(f"{path}: malformed {name} content ({type(exc).__name__}: {exc})") from exc
    return cast(Model, model)
