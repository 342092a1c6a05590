# ruff: noqa: N803, N806  (scikit-learn naming: X is a data matrix, K the K-sequences, C the L2 constant)
"""Early driving-style prediction: logistic regression on ``K_1 … K_i`` (paper eqs. 4–5, 20)."""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.special import expit
from sklearn.base import BaseEstimator, ClassifierMixin
from sklearn.linear_model import LogisticRegression
from sklearn.pipeline import Pipeline
from sklearn.preprocessing import StandardScaler
from sklearn.utils.multiclass import check_classification_targets
from sklearn.utils.validation import check_is_fitted, validate_data
from threadpoolctl import threadpool_limits  # type: ignore[import-untyped]

from mpcmerge.exceptions import ConfigError, DataFormatError
from mpcmerge.style.features import AGGRESSIVE

__all__ = ["StyleClassifier"]


class StyleClassifier(ClassifierMixin, BaseEstimator):
    """One logistic regression per step ``i`` after A, on the K-sequence ``K_1 … K_i``.

    A scikit-learn classifier. ``X`` holds one K-sequence per event (eq. 20):
    ``X[:, i - 1] = K_i = (D_i - D_A) / (t_i - t_A)`` [m/s] at the data's own sampling steps
    (:func:`mpcmerge.style.features.k_matrix`). :meth:`fit` trains, for every step
    ``i = 1 … n_steps_``, a ``Pipeline(StandardScaler(), LogisticRegression())`` on the first ``i``
    columns; :meth:`predict_proba_at` applies the model of one step, so the style can be
    predicted ``i`` samples after A. :meth:`predict_proba` and :meth:`predict` use the last step.

    Parameters
    ----------
    max_steps
        Fit the steps ``1 … max_steps`` (``X`` must have at least that many columns); ``None``:
        one model per column of ``X``.
    C
        Inverse strength of the L2 penalty on the standardised K's (scikit-learn's ``C``; the
        penalty is ``||beta||² / (2 C)`` beside the summed log-loss). The K's of neighbouring
        steps are almost collinear, so some shrinkage is needed; ``C = 1`` is scikit-learn's default
        and was not tuned.
    max_iter
        Iteration limit of the L-BFGS solver.
    aggressive_label
        The label in ``y`` that means aggressive (1 with :mod:`mpcmerge.style.features` labels;
        ``"aggressive"`` with population names); :meth:`p_aggressive` returns its probability.
    dt_s
        Sampling interval of the K-steps [s], recorded for the online form
        (:class:`mpcmerge.style.OnlineStyleEstimator`) and saved with the model; not used by
        :meth:`fit`.

    Attributes
    ----------
    classes_ : numpy.ndarray, shape (2,)
        The two labels of ``y``, sorted.
    n_steps_ : int
        Number of fitted steps.
    pipelines_ : list of sklearn.pipeline.Pipeline
        ``pipelines_[i - 1]`` is the model of step ``i``.
    class_prior_ : numpy.ndarray, shape (2,)
        Fraction of training events per class (the estimate before the first step).
    n_iter_ : numpy.ndarray of int, shape (n_steps_,)
        Solver iterations of each step's model.
    n_features_in_ : int
        Number of columns of the training ``X``.

    Notes
    -----
    Step ``i``'s model is eq. 5, ``P(aggressive) = 1 / (1 + exp(-(b + sum_j beta_j z_j)))``, on the
    standardised ``z_j = (K_j - mean_j) / sd_j``, ``j = 1 … i``, with the L2 penalty above.

    Examples
    --------
    >>> import numpy as np
    >>> from mpcmerge.style import StyleClassifier
    >>> rng = np.random.default_rng(0)
    >>> y = np.repeat([0, 1], 20)
    >>> K = -np.cumsum(rng.normal(0.02 + 0.02 * y[:, None], 0.01, (40, 5)), axis=1)
    >>> clf = StyleClassifier(dt_s=0.033).fit(K, y)
    >>> clf.n_steps_, clf.p_aggressive(K[:2, :3], step=3).shape
    (5, (2,))
    """

    def __init__(
        self,
        *,
        max_steps: int | None = None,
        C: float = 1.0,
        max_iter: int = 1000,
        aggressive_label: Any = AGGRESSIVE,
        dt_s: float | None = None,
    ) -> None:
        self.max_steps = max_steps
        self.C = C
        self.max_iter = max_iter
        self.aggressive_label = aggressive_label
        self.dt_s = dt_s

    def __sklearn_tags__(self) -> Any:
        tags = super().__sklearn_tags__()
        tags.classifier_tags.multi_class = False  # two styles
        return tags

    def _check_params(self) -> None:
        if self.max_steps is not None and (
            not isinstance(self.max_steps, int | np.integer) or self.max_steps < 1
        ):
            raise ConfigError(
                f"StyleClassifier: max_steps must be a positive integer or None, got {self.max_steps!r}"
            )
        if not np.isfinite(self.C) or self.C <= 0:
            raise ConfigError(f"StyleClassifier: C must be a positive finite number, got {self.C!r}")
        if not isinstance(self.max_iter, int | np.integer) or self.max_iter < 1:
            raise ConfigError(f"StyleClassifier: max_iter must be a positive integer, got {self.max_iter!r}")
        if self.dt_s is not None and (not np.isfinite(self.dt_s) or self.dt_s <= 0):
            raise ConfigError(
                f"StyleClassifier: dt_s must be a positive finite number or None, got {self.dt_s!r}"
            )

    def fit(self, X: Any, y: Any) -> StyleClassifier:
        """Fit one logistic regression per step.

        Parameters
        ----------
        X
            K-sequences, shape ``(n_events, n_steps)`` [m/s].
        y
            Style of each event, shape ``(n_events,)``: two distinct labels.

        Returns
        -------
        StyleClassifier
            ``self``, fitted.

        Raises
        ------
        ConfigError
            If a parameter is invalid.
        DataFormatError
            If ``X`` contains NaN or inf, has fewer than ``max_steps`` columns, or ``y`` has only one
            class or more than two.
        """
        self._check_params()
        Xv, yv = validate_data(self, X, y, ensure_all_finite=False, dtype="numeric")
        Xv = np.asarray(Xv, dtype=float)
        _check_finite(Xv, "fit")
        check_classification_targets(yv)
        classes, counts = np.unique(yv, return_counts=True)
        if len(classes) < 2:
            raise DataFormatError(
                f"StyleClassifier.fit: y has only one class ({classes.tolist()!r}); both styles are "
                "needed to learn to tell them apart: give events of both, or check the labels"
            )
        if len(classes) > 2:
            raise DataFormatError(
                f"StyleClassifier.fit: y has {len(classes)} classes {classes.tolist()!r}. "
                "Only binary classification is supported: the styles are aggressive and normal"
            )
        n_steps = Xv.shape[1] if self.max_steps is None else int(self.max_steps)
        if Xv.shape[1] < n_steps:
            raise DataFormatError(
                f"StyleClassifier.fit: the K-sequences have {Xv.shape[1]} step(s), shorter than "
                f"max_steps={n_steps}; pass longer sequences or lower max_steps"
            )
        self.classes_ = classes
        self.class_prior_ = counts / counts.sum()
        self.pipelines_ = []
        # The problems are small (events x steps); multi-threaded BLAS only adds overhead here and,
        # on a busy machine, made the fits ten times slower. One thread is the fastest.
        with threadpool_limits(limits=1, user_api="blas"):
            for i in range(1, n_steps + 1):
                pipe = Pipeline(
                    [
                        ("scale", StandardScaler()),
                        ("logreg", LogisticRegression(C=self.C, max_iter=self.max_iter)),
                    ]
                )
                pipe.fit(Xv[:, :i], yv)
                self.pipelines_.append(pipe)
        self.n_steps_ = n_steps
        self.n_iter_ = np.array([int(p[-1].n_iter_[0]) for p in self.pipelines_])
        return self

    def _k_at(self, K: Any, step: int | None, method: str) -> tuple[np.ndarray, int]:
        """Validate ``K`` for ``step`` and return its first ``step`` columns."""
        check_is_fitted(self)
        step = self.n_steps_ if step is None else step
        if not isinstance(step, int | np.integer) or not 1 <= step <= self.n_steps_:
            raise ConfigError(
                f"StyleClassifier.{method}: step must be an integer in 1..{self.n_steps_} "
                f"(the fitted steps), got {step!r}"
            )
        Kv = np.asarray(K, dtype=float)
        if Kv.ndim == 1:
            Kv = Kv[None, :]
        if Kv.ndim != 2:
            raise DataFormatError(
                f"StyleClassifier.{method}: K must have shape (n_events, n_steps), got {Kv.shape}"
            )
        if Kv.shape[1] < step:
            raise DataFormatError(
                f"StyleClassifier.{method}: the K-sequence has {Kv.shape[1]} step(s), shorter than the "
                f"requested step {step}; wait for more samples after A or ask for an earlier step"
            )
        Kv = Kv[:, :step]
        _check_finite(Kv, method)
        return Kv, int(step)

    def predict_proba_at(self, K: Any, step: int | None = None) -> np.ndarray:
        """Class probabilities from the model of one step.

        Parameters
        ----------
        K
            K-sequences, shape ``(n_events, m)`` with ``m >= step`` (only the first ``step``
            columns are used), or one sequence of shape ``(m,)``.
        step
            Step ``i`` after A (1-based); default the last fitted step.

        Returns
        -------
        numpy.ndarray, shape (n_events, 2)
            Column ``c`` is the probability of ``classes_[c]``.

        Raises
        ------
        ConfigError
            If ``step`` is not a fitted step.
        DataFormatError
            If the K-sequence is shorter than ``step`` or contains NaN or inf.
        """
        Kv, step = self._k_at(K, step, "predict_proba_at")
        return np.asarray(self.pipelines_[step - 1].predict_proba(Kv))

    def p_aggressive(self, K: Any, step: int | None = None) -> np.ndarray:
        """P(aggressive) from the model of one step, shape ``(n_events,)`` (see :meth:`predict_proba_at`).

        Raises
        ------
        ConfigError
            If ``aggressive_label`` is not one of ``classes_``.
        """
        return self.predict_proba_at(K, step)[:, self._aggressive_column()]

    def _aggressive_column(self) -> int:
        """Index of ``aggressive_label`` in ``classes_``."""
        check_is_fitted(self)
        hits = np.flatnonzero(self.classes_ == self.aggressive_label)
        if len(hits) != 1:
            raise ConfigError(
                f"StyleClassifier: aggressive_label={self.aggressive_label!r} is not one of the "
                f"training labels {self.classes_.tolist()!r}; set it to the label meaning aggressive"
            )
        return int(hits[0])

    def p_aggressive_online(self, k_sequence: np.ndarray, step: int) -> float:
        """P(aggressive) of one K-sequence at ``step`` without sklearn's per-call overhead.

        The same number as :meth:`p_aggressive` (to rounding): each step's StandardScaler and
        logistic regression are folded, once, into the log-odds ``b_i + w_i · K_1…i``, so that an
        online estimator asking every control step for several vehicles pays microseconds, not
        the ~0.5 ms of a pipeline call. Inputs are not validated (the estimator forms them).
        """
        table = self._folded()
        w, b = table[0][step - 1, :step], table[1][step - 1]
        z = float(np.dot(w, k_sequence[:step])) + b
        return float(expit(z))

    def _folded(self) -> tuple[np.ndarray, np.ndarray]:
        """Step ``i``'s log-odds of the aggressive label as ``W[i - 1, :i] · K + b[i - 1]``.

        ``(W, b)`` is computed once per fit and label (the scaler folded into the coefficients).
        """
        check_is_fitted(self)
        cached = getattr(self, "_folded_cache", None)
        if cached is not None and cached[0] is self.pipelines_ and cached[1] == self.aggressive_label:
            return cached[2]
        self._aggressive_column()  # the label must be one of the classes
        n = len(self.pipelines_)
        w_all, b_all = np.zeros((n, n)), np.zeros(n)
        for i, pipe in enumerate(self.pipelines_):
            scaler, logreg = pipe[0], pipe[-1]
            sign = 1.0 if logreg.classes_[1] == self.aggressive_label else -1.0
            coef = sign * logreg.coef_[0] / scaler.scale_
            w_all[i, : i + 1] = coef
            b_all[i] = sign * float(logreg.intercept_[0]) - float(coef @ scaler.mean_)
        table = (w_all, b_all)
        self._folded_cache = (self.pipelines_, self.aggressive_label, table)
        return table

    def predict_at(self, K: Any, step: int | None = None) -> np.ndarray:
        """Predicted label from the model of one step (probability 0.5 threshold)."""
        return np.asarray(self.classes_[np.argmax(self.predict_proba_at(K, step), axis=1)])

    def _full(self, X: Any) -> np.ndarray:
        check_is_fitted(self)
        Xv = np.asarray(
            validate_data(self, X, reset=False, ensure_all_finite=False, dtype="numeric"), dtype=float
        )
        _check_finite(Xv, "predict")
        return Xv

    def predict_proba(self, X: Any) -> np.ndarray:
        """Class probabilities from the last step's model, shape ``(n_events, 2)``."""
        return self.predict_proba_at(self._full(X), self.n_steps_)

    def decision_function(self, X: Any) -> np.ndarray:
        """Log-odds of ``classes_[1]`` from the last step's model, shape ``(n_events,)``."""
        Xv = self._full(X)
        return np.asarray(self.pipelines_[-1].decision_function(Xv[:, : self.n_steps_]))

    def predict(self, X: Any) -> np.ndarray:
        """Predicted label from the last step's model, shape ``(n_events,)``."""
        return self.predict_at(self._full(X), self.n_steps_)


def _check_finite(K: np.ndarray, method: str) -> None:
    bad = ~np.isfinite(K)
    if bad.any():
        i, j = (int(v) for v in np.argwhere(bad)[0])
        raise DataFormatError(
            f"StyleClassifier.{method}: K contains NaN or inf ({int(bad.sum())} value(s); first at "
            f"event row {i}, step {j + 1}: {K[i, j]!r}); K_i = (D_i - D_A)/(t_i - t_A) needs finite "
            "lateral positions and strictly increasing times"
        )
