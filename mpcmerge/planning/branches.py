"""Which futures become branches of the contingency MPC (docs/planning.md, "Contingency MPC").

A multimodal forecast (:attr:`Prediction.modes`, :attr:`Prediction.mode_probs`) gives ``K``
futures of a vehicle. The single-forecast MPC plans against their mean with a margin (the
*nominal* future). A mode becomes a **contingency** when

* its probability is at least :attr:`ContingencyConfig.p_min`, and
* it is more dangerous than the nominal future, by enough to matter:

  - a vehicle outside the ADS's lane (a ramp vehicle, a vehicle in the next lane): the mode
    enters the lane within t_p and the four-state decision for that mode alone is AIA
    (:func:`~mpcmerge.planning.situation.assess_entry`: a conflict the ADS can yield to, not
    wholly behind it), while the nominal decision for the vehicle is not AIA, or enters at least
    :attr:`ContingencyConfig.min_earlier_s` later, or with a predicted gap at least
    :attr:`ContingencyConfig.min_gap_difference_m` larger;
  - a vehicle in the lane ahead (a leader): somewhere within t_p the mode's station lies at least
    :attr:`ContingencyConfig.min_gap_difference_m` behind the nominal's lower bound (mean −
    margin), e.g. a leader that brakes where the mean keeps going.

  A less dangerous mode needs no branch: the nominal, planned with the margin, already keeps it
  safe.

A vehicle's contingencies are ordered from the most dangerous (earliest entry, then smallest gap;
for a leader the largest shortfall) and split into at most ``B − 1`` consecutive groups. Branch
``g`` holds, for every vehicle with a ``g``-th group, that group's most dangerous mode (every other
vehicle keeps its nominal forecast); its probability is the chance that at least one of its
vehicles does what its group stands for, ``1 − Π (1 − Σ π_group)`` (the vehicles taken as
independent). A mode's forecast in a branch is its path with :attr:`ContingencyConfig.mode_margin`
of the nominal's margin and no merge probability (the path enters or it does not).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from mpcmerge.exceptions import ConfigError
from mpcmerge.planning.base import DrivingState, Observation
from mpcmerge.planning.params import StrategyParams
from mpcmerge.planning.scene import Role, Scene, future_on
from mpcmerge.planning.situation import assess_entry, lane_mask, steps_within
from mpcmerge.prediction.base import Prediction

__all__ = ["Branch", "ContingencyConfig", "branch_weights", "contingency_branches", "mode_prediction"]


@dataclass(frozen=True, kw_only=True)
class ContingencyConfig:
    """Options of the contingency MPC (:class:`~mpcmerge.planning.contingency.ContingencyMPCPlanner`)."""

    n_branches: int = 2
    """B, the number of branches of the QP (the nominal and ``B − 1`` contingencies), fixed at
    set-up (>= 2)."""
    shared_steps: int = 1
    """How many first jerks the branches share (1: the first input, and so the command)."""
    p_min: float = 0.1
    """Least probability of a mode that becomes a contingency."""
    min_earlier_s: float = 1.0
    """A mode entering at least this much earlier than the nominal is a contingency [s]."""
    min_gap_difference_m: float = 2.0
    """A mode whose gap (at the entry; for a leader, station against the nominal's lower bound)
    is at least this much smaller than the nominal's is a contingency [m]."""
    mode_margin: float = 0.0
    """A mode's forecast in a branch carries this fraction of the nominal forecast's margin (0:
    the mode's path itself; the nominal keeps its calibrated margin)."""
    weight_floor: float = 0.1
    """Least cost weight of a branch: a contingency of probability 0.1 still shapes the plan's
    tracking cost a little, and the nominal never drops out of it."""
    weight_step: float = 0.05
    """Branch weights are rounded to multiples of this: the weights sit in ``P``, and OSQP
    refactorises when they change, so they change only when a probability moves by a step."""
    braking: str = "state"
    """Acceleration and jerk bounds of a contingency branch: ``"state"`` (its own four-state
    decision's, as the nominal's: comfort unless RTA or an escalation) or ``"maximum"``
    (maximum braking from the shared steps on: the way out is an emergency stop)."""

    def __post_init__(self) -> None:
        for name in ("n_branches", "shared_steps"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < (2 if name == "n_branches" else 1):
                raise ConfigError(
                    f"ContingencyConfig.{name} must be an integer >= {2 if name == 'n_branches' else 1}, "
                    f"got {value!r}"
                )
        for name in ("p_min", "weight_floor", "weight_step"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and 0 < value <= 1):
                raise ConfigError(f"ContingencyConfig.{name} must be in (0, 1], got {value!r}")
        for name in ("min_earlier_s", "min_gap_difference_m", "mode_margin"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and np.isfinite(value) and value >= 0):
                raise ConfigError(f"ContingencyConfig.{name} must be a finite number >= 0, got {value!r}")
        if self.braking not in ("state", "maximum"):
            raise ConfigError(f"ContingencyConfig.braking must be 'state' or 'maximum', got {self.braking!r}")
        if self.weight_floor * self.n_branches > 1 + 1e-9:
            raise ConfigError(
                f"ContingencyConfig.weight_floor={self.weight_floor} times {self.n_branches} branches "
                "exceeds 1"
            )


@dataclass(frozen=True)
class Branch:
    """One contingency future of a step."""

    predictions: dict[int, Prediction]
    """The forecasts of the branch: the nominal's, with each of its vehicles' mode in place."""
    probability: float
    """The chance of the future it stands for."""
    modes: tuple[tuple[int, int], ...]
    """(vehicle id, mode index) of the modes it puts in place of the nominal forecasts."""


def mode_prediction(prediction: Prediction, k: int, margin_fraction: float = 0.0) -> Prediction:
    """Mode ``k`` of a multimodal forecast as a single-trajectory :class:`Prediction`.

    Its path, ``margin_fraction`` of the forecast's margins, no merge probability and no modes.
    """
    assert prediction.modes is not None
    path = prediction.modes[k]
    return Prediction(
        t_s=prediction.t_s,
        s_m=path[:, 0],
        d_m=path[:, 1],
        v_mps=path[:, 2],
        s_margin_m=margin_fraction * prediction.s_margin_m,
        d_margin_m=margin_fraction * prediction.d_margin_m,
        predictor=prediction.predictor,
        p_aggressive=prediction.p_aggressive,
        quantile=None,
    )


def _leader_shortfalls(
    obs: Observation, prediction: Prediction, params: StrategyParams, ks: np.ndarray
) -> np.ndarray:
    """For modes ``ks`` of a leader's forecast, how far each lies behind the nominal lower bound [m]."""
    assert prediction.modes is not None
    n = steps_within(prediction, obs.t_s, params.prediction_horizon_s)
    if n == 0:
        return np.zeros(len(ks))
    s_hat, _, margin = future_on(prediction, prediction.t_s[:n])
    lower = s_hat - margin
    return np.max(lower[None, :] - prediction.modes[ks, :n, 0], axis=1)


def contingency_branches(
    obs: Observation,
    predictions: Mapping[int, Prediction],
    scene: Scene,
    params: StrategyParams,
    config: ContingencyConfig,
    *,
    yield_gap_m: float = 0.0,
    go_first: bool = False,
) -> list[Branch]:
    """The step's contingency branches (module docstring), at most ``B − 1``; ``[]`` when none.

    ``scene`` is the nominal decision (:func:`~mpcmerge.planning.scene.assess_scene` on
    ``predictions``); ``yield_gap_m`` and ``go_first`` as there (the MPC's).
    """
    nominal = {sv.vehicle.vehicle_id: sv for sv in scene.relevant}
    per_vehicle: list[tuple[int, list[tuple[int, float]]]] = []  # (vid, [(mode, prob)] most dangerous first)
    for vehicle in obs.others:
        vid = vehicle.vehicle_id
        pred = predictions.get(vid)
        if pred is None or pred.modes is None or pred.mode_probs is None:
            continue
        probs = pred.mode_probs
        ks = np.flatnonzero(probs >= config.p_min)
        if len(ks) == 0:
            continue
        role = scene.roles.get(vid)
        sv = nominal.get(vid)
        found: list[tuple[tuple[float, float], int, float]] = []  # (danger key, mode, prob)
        if role is Role.LEADER:
            short = _leader_shortfalls(obs, pred, params, ks)
            for k, gap_short in zip(ks.tolist(), short.tolist(), strict=True):
                if gap_short >= config.min_gap_difference_m:
                    found.append(((obs.t_s, -gap_short), k, float(probs[k])))
        elif role in (Role.MERGER, Role.OTHER) and not vehicle.in_ego_lane:
            nominal_aia = sv is not None and sv.situation.state is DrivingState.AIA
            # every mode's first step in the lane within t_p at once (merge_index of each mode)
            n = steps_within(pred, obs.t_s, params.prediction_horizon_s)
            inside = lane_mask(obs, vehicle, pred.modes[ks, :n, 0], pred.modes[ks, :n, 1])
            entering = inside.any(axis=1)
            first = inside.argmax(axis=1) if n else np.zeros(len(ks), dtype=int)
            for k, index in zip(ks[entering].tolist(), first[entering].tolist(), strict=True):
                mode = mode_prediction(pred, k, config.mode_margin)
                sit = assess_entry(  # the mode alone, from cruising (no hysteresis)
                    obs, vehicle, mode, index, params, None, yield_gap_m=yield_gap_m, go_first=go_first
                )
                if sit.state is not DrivingState.AIA:
                    continue
                if nominal_aia:
                    assert sv is not None
                    nom = sv.situation
                    earlier = nom.t_merge_s - sit.t_merge_s >= config.min_earlier_s
                    closer = (
                        nom.predicted_gap_at_merge_m - sit.predicted_gap_at_merge_m
                        >= config.min_gap_difference_m
                    )
                    if not (earlier or closer):
                        continue
                found.append(((sit.t_merge_s, sit.predicted_gap_at_merge_m), k, float(probs[k])))
        if found:
            found.sort(key=lambda item: item[0])
            per_vehicle.append((vid, [(k, p) for _, k, p in found]))
    if not per_vehicle:
        return []
    n_groups = config.n_branches - 1
    branches: list[Branch] = []
    for g in range(n_groups):
        preds = dict(predictions)
        modes: list[tuple[int, int]] = []
        none_happen = 1.0
        for vid, modes_v in per_vehicle:
            groups = np.array_split(np.arange(len(modes_v)), min(n_groups, len(modes_v)))
            if g >= len(groups):
                continue
            members = [modes_v[i] for i in groups[g].tolist()]
            k = members[0][0]
            preds[vid] = mode_prediction(predictions[vid], k, config.mode_margin)
            modes.append((vid, k))
            none_happen *= 1.0 - min(sum(p for _, p in members), 1.0)
        if modes:
            branches.append(Branch(preds, 1.0 - none_happen, tuple(modes)))
    return branches


def branch_weights(probabilities: list[float], config: ContingencyConfig) -> np.ndarray:
    """The cost weights of the ``B`` branches: the nominal's first, then the contingencies'.

    A contingency weighs its probability, the nominal the rest (``1 − Σ``); each at least
    :attr:`ContingencyConfig.weight_floor`, normalised to sum 1 and rounded to
    :attr:`ContingencyConfig.weight_step`. Branches without a future of their own (fewer
    contingencies than ``B − 1``) repeat the nominal and share its weight equally.
    """
    b = config.n_branches
    contingency = [min(max(p, 0.0), 1.0) for p in probabilities[: b - 1]]
    w_nominal = max(1.0 - sum(contingency), 0.0)
    n_copies = b - len(contingency)  # the nominal and its repeats
    raw = np.array([w_nominal / n_copies] * 1 + contingency + [w_nominal / n_copies] * (n_copies - 1))
    w = np.maximum(raw, config.weight_floor)
    w = w / w.sum()
    step = config.weight_step
    return np.maximum(np.round(w / step) * step, config.weight_floor)
