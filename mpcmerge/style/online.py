"""Streaming style estimate for one merging vehicle, updated by the planner every control step."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mpcmerge.exceptions import ConfigError, DataFormatError
from mpcmerge.style.classifier import StyleClassifier
from mpcmerge.style.features import STYLE_NAMES

__all__ = ["OnlineStyleEstimator", "StyleEstimate"]

_ON_GRID = 1e-3
"""A sample within this fraction of a step of a step's time is that step's sample (absorbs the
rounding of times such as ``t_A + 3 * 0.033``); any other sample time is off the grid."""


@dataclass(frozen=True, kw_only=True)
class StyleEstimate:
    """The style estimate after one :meth:`OnlineStyleEstimator.update`."""

    p_aggressive: float
    """P(aggressive) from the model of ``step`` (the training class share while ``step == 0``)."""
    time_since_a_s: float
    """Time since point A of the latest sample [s]."""
    step: int
    """Number of K-steps used (0 before the first step after A is reached)."""
    final: bool
    """True once the classifier's last fitted step is reached: later samples do not change it."""

    @property
    def style(self) -> str:
        """``"aggressive"`` if ``p_aggressive >= 0.5``, else ``"normal"``."""
        return STYLE_NAMES[int(self.p_aggressive >= 0.5)]


class OnlineStyleEstimator:
    """The :class:`StyleClassifier` applied sample by sample to one vehicle after its point A.

    Each :meth:`update` receives the vehicle's lateral position at the current time. The
    estimator forms ``K_j = (D_j - D_A) / (t_j - t_A)`` (eq. 3, ``D = boundary_d_m - d``) at the
    classifier's step times ``t_A + j·dt_s`` reached so far and returns the probability from the
    model of the latest step. On the same samples it gives exactly the batch
    :meth:`StyleClassifier.p_aggressive`.

    Parameters
    ----------
    classifier
        A fitted :class:`StyleClassifier` with ``dt_s`` set (the K-step of its training data).
    t_a_s
        Time of the vehicle's point A [s] (the start of its lateral manoeuvre).
    d_a_m
        Its lateral position at A [m].
    boundary_d_m
        Lateral position of the lane boundary it crosses [m]; ``D`` is measured from it. ``K`` only
        depends on differences of ``D``, so this changes nothing but rounding; kept so that the
        numbers equal those of :meth:`mpcmerge.data.events.MergeEvent.k_series`.

    Raises
    ------
    ConfigError
        If the classifier is not fitted, has no ``dt_s`` or does not know the aggressive label, or
        a time or position is not finite.

    Notes
    -----
    If the planner's samples fall on the training grid (to within a thousandth of a step) they
    are used as they are; otherwise ``D`` is linearly interpolated to the step time between the two
    samples around it. Before the first step is reached the estimate is the training share of
    aggressive events; after the last fitted step it stays at that step's value (``final``).
    Detecting A online is not done here: the caller supplies it.

    Examples
    --------
    >>> import numpy as np
    >>> from mpcmerge.style import OnlineStyleEstimator, StyleClassifier
    >>> y = np.repeat([0, 1], 10)
    >>> K = -np.outer(0.5 + y + np.linspace(0, 0.1, 20), np.ones(3))
    >>> clf = StyleClassifier(dt_s=0.1).fit(K, y)
    >>> est = OnlineStyleEstimator(clf, t_a_s=10.0, d_a_m=-1.75)
    >>> est.update(10.1, -1.55).step
    1
    """

    def __init__(
        self, classifier: StyleClassifier, *, t_a_s: float, d_a_m: float, boundary_d_m: float = 0.0
    ) -> None:
        if not hasattr(classifier, "pipelines_"):
            raise ConfigError("OnlineStyleEstimator: the classifier is not fitted; call fit() first")
        if classifier.dt_s is None:
            raise ConfigError(
                "OnlineStyleEstimator: the classifier's dt_s is None; set it to the sampling interval of "
                "its training K-steps (StyleClassifier(dt_s=...))"
            )
        for name, value in (("t_a_s", t_a_s), ("d_a_m", d_a_m), ("boundary_d_m", boundary_d_m)):
            if not math.isfinite(value):
                raise ConfigError(f"OnlineStyleEstimator: {name} must be finite, got {value!r}")
        self.classifier = classifier
        self.dt_s = float(classifier.dt_s)
        self.t_a_s = float(t_a_s)
        self.boundary_d_m = float(boundary_d_m)
        self.big_d_a_m = self.boundary_d_m - float(d_a_m)
        hits = np.flatnonzero(classifier.classes_ == classifier.aggressive_label)
        if len(hits) != 1:
            raise ConfigError(
                f"OnlineStyleEstimator: the classifier's aggressive_label={classifier.aggressive_label!r} "
                f"is not one of its labels {classifier.classes_.tolist()!r}"
            )
        self._prior = float(classifier.class_prior_[hits[0]])
        self._t: list[float] = [self.t_a_s]
        self._big_d: list[float] = [self.big_d_a_m]
        self._k: list[float] = []
        self._cached: tuple[int, float] | None = None

    @property
    def k_sequence(self) -> np.ndarray:
        """``K_1 … K_step`` formed so far [m/s], shape ``(step,)``."""
        return np.asarray(self._k, dtype=float)

    def update(self, t_s: float, d_m: float) -> StyleEstimate:
        """Add the vehicle's lateral position at time ``t_s`` and return the current estimate.

        Parameters
        ----------
        t_s
            Time [s], after the previous sample (and not before A).
        d_m
            Lateral position [m] at ``t_s``, in the same frame as ``d_a_m``.

        Returns
        -------
        StyleEstimate
            P(aggressive), time since A, the number of steps used.

        Raises
        ------
        DataFormatError
            If ``t_s`` is not after the previous sample or a value is not finite.
        """
        self.push(t_s, d_m)
        return self.estimate()

    def push(self, t_s: float, d_m: float) -> None:
        """Add a sample without evaluating the classifier (see :meth:`update`; then :meth:`estimate`).

        A sensor faster than the planner pushes every sample and asks for the estimate once per
        control step.
        """
        if not (math.isfinite(t_s) and math.isfinite(d_m)):
            raise DataFormatError(f"OnlineStyleEstimator.update: t_s={t_s!r} and d_m={d_m!r} must be finite")
        if t_s <= self._t[-1]:
            raise DataFormatError(
                f"OnlineStyleEstimator.update: t_s={t_s!r} is not after the previous sample "
                f"(t={self._t[-1]!r}); samples must come in increasing time, after A"
            )
        self._t.append(float(t_s))
        self._big_d.append(self.boundary_d_m - float(d_m))
        n_max = self.classifier.n_steps_
        reached = min(n_max, math.floor((t_s - self.t_a_s) / self.dt_s + _ON_GRID))
        while len(self._k) < reached:
            self._k.append(self._k_at(len(self._k) + 1))

    def estimate(self) -> StyleEstimate:
        """The estimate from the samples pushed so far (the classifier runs once per new step)."""
        step = len(self._k)
        if step == 0:
            p = self._prior
        elif self._cached is not None and self._cached[0] == step:
            p = self._cached[1]
        else:
            p = self.classifier.p_aggressive_online(self.k_sequence, step)
            self._cached = (step, p)
        return StyleEstimate(
            p_aggressive=p,
            time_since_a_s=self._t[-1] - self.t_a_s,
            step=step,
            final=step == self.classifier.n_steps_,
        )

    def _k_at(self, j: int) -> float:
        """K of step ``j`` from the samples received (nearest on-grid sample, else interpolated)."""
        target = self.t_a_s + j * self.dt_s
        t = np.asarray(self._t)
        i = int(np.argmin(np.abs(t - target)))
        if i > 0 and abs(t[i] - target) <= _ON_GRID * self.dt_s:
            return (self._big_d[i] - self.big_d_a_m) / (t[i] - self.t_a_s)
        big_d = float(np.interp(target, t, np.asarray(self._big_d)))
        return (big_d - self.big_d_a_m) / (j * self.dt_s)
