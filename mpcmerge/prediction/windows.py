"""Sliding windows over merge events: resampled histories in, future states out (paper §4.3.1).

A **window** is anchored at a time ``t0`` of one merging vehicle. Its input is the vehicle's state
``(s, d, vs, v)`` (eq. 22: longitudinal and lateral position, longitudinal speed, speed) resampled
on the grid ``t0 - (T - 1)·input_step_s, …, t0`` and its target the same state on
``t0 + step_s, …, t0 + H·step_s``. Only samples at or before ``t0`` enter the input: the future
can only leak through the target.

Definitions (fields of :class:`WindowConfig`):

* ``input_step_s`` (default 0.2 s, 5 Hz) is the input grid and ``step_s`` (default 0.1 s, 10 Hz)
  the output grid; the 30 Hz data are linearly interpolated onto both. The paper slides by one
  0.033 s sample and predicts one such sample ahead; we keep sequences short (an 11.67 s window is
  59 inputs, a 10 s horizon 100 outputs) so that training fits in minutes on two cores.
* The input window ``w`` is one of ``window_choices_s`` (the paper's seven, 1.67–11.67 s); a
  window holds ``round(w / input_step_s) + 1`` samples (so it spans ``w`` rounded to the input
  grid). The arrays hold the longest window; shorter ones are its last samples.
* Anchors run every ``anchor_step_s`` from the earliest time with a full longest window inside the
  event's series (``t_series_start_s + max(window_choices_s)``) to ``t_B + anchor_end_after_b_s``.
* Targets come from the vehicle's whole track, so they reach beyond the event's series end
  (``B + 5 s``) where the track goes on; ``mask[i, k]`` is false where the track has ended.
* Before its first sample a track is extended backwards at its first speed (``s = s_0 + vs_0·(t -
  t_0)``, ``d, vs, v`` held); this only happens at inference, when a planner asks for a prediction
  with less history than the window (the windows of training never need it).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from mpcmerge.exceptions import ConfigError, DataFormatError
from mpcmerge.types import Population

__all__ = [
    "PAPER_WINDOWS_S",
    "STATE_COLUMNS",
    "STYLE_CODES",
    "WindowConfig",
    "WindowSet",
    "build_windows",
    "resample_states",
    "split_vehicles",
    "style_code",
    "vehicle_series",
]

STATE_COLUMNS: tuple[str, str, str, str] = ("s_m", "d_m", "vs_mps", "v_mps")
"""The state of eq. 22, in canonical columns: longitudinal station, lateral offset, longitudinal
speed and speed. Channel ``j`` of every state array is ``STATE_COLUMNS[j]``."""

PAPER_WINDOWS_S: tuple[float, ...] = (1.67, 3.33, 5.0, 6.67, 8.33, 10.0, 11.67)
"""The input windows of the paper (§5.3, Table 2) [s]."""

STYLE_CODES: Mapping[str, int] = {Population.NORMAL.value: 0, Population.AGGRESSIVE.value: 1}
"""Integer style of a population name (as :mod:`mpcmerge.style`); unknown populations are -1."""


def style_code(population: object) -> int:
    """0 (normal), 1 (aggressive) or -1 (unknown) for a population name."""
    return STYLE_CODES.get(str(population), -1)


@dataclass(frozen=True, kw_only=True)
class WindowConfig:
    """How windows are cut from the merge events."""

    step_s: float = 0.1
    """Sampling step of the outputs [s] (10 Hz)."""
    input_step_s: float = 0.2
    """Sampling step of the inputs [s] (5 Hz); a whole multiple of ``step_s``."""
    window_choices_s: tuple[float, ...] = PAPER_WINDOWS_S
    """Input windows the models are trained on (one drawn per batch) [s]."""
    horizon_s: float = 10.0
    """Prediction horizon [s]; configurable up to 30 s and beyond."""
    anchor_step_s: float = 0.5
    """Time between the anchors of consecutive windows of one vehicle [s]."""
    anchor_end_after_b_s: float = 0.0
    """The last anchor is at ``t_B`` plus this [s]."""

    def __post_init__(self) -> None:
        for name in ("step_s", "input_step_s", "horizon_s", "anchor_step_s"):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise ConfigError(f"WindowConfig.{name} must be a positive finite number, got {value!r}")
        if not np.isfinite(self.anchor_end_after_b_s):
            raise ConfigError(
                f"WindowConfig.anchor_end_after_b_s must be finite, got {self.anchor_end_after_b_s!r}"
            )
        ratio = self.input_step_s / self.step_s
        if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
            raise ConfigError(
                f"WindowConfig.input_step_s ({self.input_step_s}) must be a whole multiple of step_s "
                f"({self.step_s}); e.g. input_step_s=0.2 with step_s=0.1"
            )
        choices = tuple(float(w) for w in self.window_choices_s)
        if not choices or any(not np.isfinite(w) or w < self.input_step_s for w in choices):
            raise ConfigError(
                f"WindowConfig.window_choices_s must be a non-empty tuple of windows >= input_step_s "
                f"({self.input_step_s} s), got {self.window_choices_s!r}"
            )
        if sorted(set(choices)) != list(choices):
            raise ConfigError(
                f"WindowConfig.window_choices_s must be strictly increasing, got {self.window_choices_s!r}"
            )
        object.__setattr__(self, "window_choices_s", choices)
        steps = self.horizon_s / self.step_s
        if abs(steps - round(steps)) > 1e-6:
            raise ConfigError(
                f"WindowConfig.horizon_s ({self.horizon_s}) must be a whole number of steps of "
                f"step_s ({self.step_s}); e.g. horizon_s=10.0 with step_s=0.1"
            )

    @property
    def horizon_steps(self) -> int:
        """Number of output steps ``H``."""
        return round(self.horizon_s / self.step_s)

    @property
    def input_ratio(self) -> int:
        """Output steps per input step (``input_step_s / step_s``)."""
        return round(self.input_step_s / self.step_s)

    def window_steps(self, window_s: float) -> int:
        """Number of input samples of a window of ``window_s`` seconds (both ends included)."""
        return round(window_s / self.input_step_s) + 1

    @property
    def max_window_steps(self) -> int:
        """Samples of the longest window ``T``."""
        return self.window_steps(self.window_choices_s[-1])

    def to_dict(self) -> dict[str, object]:
        """JSON-able form."""
        return {
            "step_s": self.step_s,
            "input_step_s": self.input_step_s,
            "window_choices_s": list(self.window_choices_s),
            "horizon_s": self.horizon_s,
            "anchor_step_s": self.anchor_step_s,
            "anchor_end_after_b_s": self.anchor_end_after_b_s,
        }

    @classmethod
    def from_dict(cls, values: Mapping[str, object]) -> WindowConfig:
        """Inverse of :meth:`to_dict`."""
        vals = dict(values)
        if "window_choices_s" in vals:
            vals["window_choices_s"] = tuple(vals["window_choices_s"])  # type: ignore[arg-type]
        return cls(**vals)  # type: ignore[arg-type]


def resample_states(t_s: np.ndarray, states: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Linear interpolation of a state series at arbitrary times.

    Parameters
    ----------
    t_s
        Sample times of the series, shape ``(n,)`` [s], strictly increasing.
    states
        The series, shape ``(n, 4)``: channels :data:`STATE_COLUMNS` [m, m, m/s, m/s].
    times
        Query times, any shape ``S`` [s].

    Returns
    -------
    numpy.ndarray
        Shape ``S + (4,)``. Before ``t_s[0]`` the series is extended at its first speed
        (``s_0 + vs_0 (t - t_0)``, the other channels held); after ``t_s[-1]`` it is held.
    """
    flat = np.asarray(times, dtype=float).ravel()
    out = np.empty((flat.size, 4))
    for j in range(4):
        out[:, j] = np.interp(flat, t_s, states[:, j])
    before = flat < t_s[0]
    if np.any(before):
        out[before, 0] = states[0, 0] + states[0, 2] * (flat[before] - t_s[0])
    return out.reshape((*np.shape(times), 4))


@dataclass(frozen=True)
class WindowSet:
    """Windows of many vehicles as arrays (row ``i`` is one window).

    The state channels are :data:`STATE_COLUMNS`; ``T`` is the longest window's sample count and
    ``H`` the horizon's step count.
    """

    config: WindowConfig
    """How the windows were cut."""
    inputs: np.ndarray
    """Observed states every ``input_step_s``, shape ``(N, T, 4)`` [m, m, m/s, m/s];
    ``inputs[:, -1]`` is the anchor."""
    targets: np.ndarray
    """True future states, shape ``(N, H, 4)``; step ``k`` is ``t_anchor + (k + 1)·step_s``."""
    mask: np.ndarray
    """``(N, H)`` bool: the track still exists at that future step."""
    vehicle_id: np.ndarray
    """``(N,)`` int."""
    event_id: np.ndarray
    """``(N,)`` int."""
    style: np.ndarray
    """``(N,)`` int: 0 normal, 1 aggressive, -1 unknown (see :data:`STYLE_CODES`)."""
    t_anchor_s: np.ndarray
    """``(N,)`` absolute anchor times [s]."""
    t_rel_a_s: np.ndarray
    """``(N,)`` anchor time minus the event's ``t_A`` [s]."""
    t_rel_b_s: np.ndarray
    """``(N,)`` anchor time minus the event's ``t_B`` [s]."""
    event_min: np.ndarray
    """``(N, 4)``: per channel, the minimum of the window's event series (for Table 2's min–max
    normalisation)."""
    event_max: np.ndarray
    """``(N, 4)``: the maximum, as ``event_min``."""
    extra: dict[str, np.ndarray] = field(default_factory=dict)
    """Optional per-window arrays (e.g. a style probability from the style stage)."""

    def __len__(self) -> int:
        return int(self.inputs.shape[0])

    def subset(self, rows: np.ndarray) -> WindowSet:
        """The windows at ``rows`` (an index or boolean array)."""
        idx = np.asarray(rows)
        return WindowSet(
            config=self.config,
            inputs=self.inputs[idx],
            targets=self.targets[idx],
            mask=self.mask[idx],
            vehicle_id=self.vehicle_id[idx],
            event_id=self.event_id[idx],
            style=self.style[idx],
            t_anchor_s=self.t_anchor_s[idx],
            t_rel_a_s=self.t_rel_a_s[idx],
            t_rel_b_s=self.t_rel_b_s[idx],
            event_min=self.event_min[idx],
            event_max=self.event_max[idx],
            extra={k: v[idx] for k, v in self.extra.items()},
        )

    def of_vehicles(self, vehicle_ids: Sequence[int] | np.ndarray) -> WindowSet:
        """The windows of the given vehicles."""
        return self.subset(np.isin(self.vehicle_id, np.asarray(vehicle_ids)))

    def last_steps(self, n_steps: int) -> np.ndarray:
        """The inputs of the window with ``n_steps`` samples, shape ``(N, n_steps, 4)``."""
        return self.inputs[:, self.inputs.shape[1] - n_steps :]

    def future_times_s(self) -> np.ndarray:
        """Horizon of each output step relative to the anchor, shape ``(H,)`` [s]."""
        return self.config.step_s * np.arange(1, self.targets.shape[1] + 1)


def vehicle_series(
    tracks: pd.DataFrame, vehicle_ids: np.ndarray | None = None
) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Each vehicle's ``(t, states)`` (``(n,)``, ``(n, 4)``, time-sorted) of ``vehicle_ids`` (None: all)."""
    needed = {"vehicle_id", "t_s", *STATE_COLUMNS}
    missing = sorted(needed - set(tracks.columns))
    if missing:
        raise DataFormatError(f"track table lacks columns {missing}; validate it first")
    rows = tracks["vehicle_id"].isin(vehicle_ids) if vehicle_ids is not None else slice(None)
    sub = tracks.loc[rows, ["vehicle_id", "t_s", *STATE_COLUMNS]]
    sub = sub.sort_values(["vehicle_id", "t_s"], kind="stable")
    vid = sub["vehicle_id"].to_numpy()
    t = sub["t_s"].to_numpy(dtype=float)
    x = sub[list(STATE_COLUMNS)].to_numpy(dtype=float)
    out: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    bounds = np.flatnonzero(np.diff(vid)) + 1
    for a, b in zip(np.r_[0, bounds], np.r_[bounds, len(vid)], strict=True):
        if b > a:
            out[int(vid[a])] = (t[a:b], x[a:b])
    return out


def build_windows(
    events: pd.DataFrame,
    tracks: pd.DataFrame,
    config: WindowConfig | None = None,
    *,
    horizon_s: float | None = None,
    styles: Mapping[int, int] | None = None,
) -> WindowSet:
    """Cut the windows of every merge event.

    Parameters
    ----------
    events
        The tidy events table (:data:`mpcmerge.data.events.EVENT_COLUMNS`; uses ``event_id,
        vehicle_id, population, t_A_s, t_B_s, t_series_start_s, t_series_end_s``).
    tracks
        The canonical track table holding those vehicles.
    config
        Window definitions (default :class:`WindowConfig`).
    horizon_s
        Overrides ``config.horizon_s`` for the targets (e.g. 30 s to evaluate kinematic baselines
        further than a model was trained).
    styles
        ``event_id -> style code`` overriding the ``population`` column (e.g. cluster labels of
        the style stage on data without ground truth).

    Returns
    -------
    WindowSet
        All windows, ordered by event then anchor time.

    Raises
    ------
    DataFormatError
        If a column is missing or an event's vehicle has no track.
    """
    cfg = config or WindowConfig()
    if horizon_s is not None:
        cfg = WindowConfig(
            step_s=cfg.step_s,
            input_step_s=cfg.input_step_s,
            window_choices_s=cfg.window_choices_s,
            horizon_s=horizon_s,
            anchor_step_s=cfg.anchor_step_s,
            anchor_end_after_b_s=cfg.anchor_end_after_b_s,
        )
    needed = {"event_id", "vehicle_id", "population", "t_A_s", "t_B_s", "t_series_start_s"}
    missing = sorted(needed - set(events.columns))
    if missing:
        raise DataFormatError(f"build_windows: events table lacks columns {missing}")
    n_in, n_out, step = cfg.max_window_steps, cfg.horizon_steps, cfg.step_s
    back = cfg.input_step_s * np.arange(-(n_in - 1), 1)  # (T,) offsets of the input samples, last is 0
    ahead = step * np.arange(1, n_out + 1)  # (H,)
    by_vehicle = vehicle_series(tracks, events["vehicle_id"].to_numpy())
    parts: dict[str, list[np.ndarray]] = {
        k: []
        for k in (
            "inputs",
            "targets",
            "mask",
            "vehicle_id",
            "event_id",
            "style",
            "t_anchor_s",
            "t_rel_a_s",
            "t_rel_b_s",
            "event_min",
            "event_max",
        )
    }
    ev = events.sort_values("event_id", kind="stable")
    cols = {c: ev[c].to_numpy() for c in needed}
    ends = ev["t_series_end_s"].to_numpy(dtype=float) if "t_series_end_s" in ev.columns else None
    for r in range(len(ev)):
        vid, eid = int(cols["vehicle_id"][r]), int(cols["event_id"][r])
        t_start, t_a, t_b = (float(cols[c][r]) for c in ("t_series_start_s", "t_A_s", "t_B_s"))
        if vid not in by_vehicle:
            raise DataFormatError(f"build_windows: event {eid} has vehicle {vid} with no track rows")
        t, x = by_vehicle[vid]
        t_first = max(t_start, float(t[0])) + (n_in - 1) * cfg.input_step_s
        t_last = t_b + cfg.anchor_end_after_b_s
        if t_last < t_first - 1e-9:
            continue
        n_anchor = int(np.floor((t_last - t_first) / cfg.anchor_step_s + 1e-9)) + 1
        anchors = t_first + cfg.anchor_step_s * np.arange(n_anchor)  # (A,)
        series_end = float(ends[r]) if ends is not None else float(t[-1])
        in_series = (t >= t_start - 1e-9) & (t <= series_end + 1e-9)
        lo, hi = x[in_series].min(axis=0), x[in_series].max(axis=0)
        code = styles.get(eid, -1) if styles is not None else style_code(cols["population"][r])
        parts["inputs"].append(resample_states(t, x, anchors[:, None] + back[None, :]))
        parts["targets"].append(resample_states(t, x, anchors[:, None] + ahead[None, :]))
        parts["mask"].append(anchors[:, None] + ahead[None, :] <= t[-1] + 1e-9)
        parts["vehicle_id"].append(np.full(n_anchor, vid))
        parts["event_id"].append(np.full(n_anchor, eid))
        parts["style"].append(np.full(n_anchor, code))
        parts["t_anchor_s"].append(anchors)
        parts["t_rel_a_s"].append(anchors - t_a)
        parts["t_rel_b_s"].append(anchors - t_b)
        parts["event_min"].append(np.repeat(lo[None], n_anchor, axis=0))
        parts["event_max"].append(np.repeat(hi[None], n_anchor, axis=0))
    if not parts["inputs"]:
        raise DataFormatError(
            "build_windows: no event has a full input window of "
            f"{cfg.window_choices_s[-1]} s before B; use shorter window_choices_s"
        )
    a = {k: np.concatenate(v) for k, v in parts.items()}
    return WindowSet(
        config=cfg,
        inputs=a["inputs"],
        targets=a["targets"],
        mask=a["mask"],
        vehicle_id=a["vehicle_id"],
        event_id=a["event_id"],
        style=a["style"],
        t_anchor_s=a["t_anchor_s"],
        t_rel_a_s=a["t_rel_a_s"],
        t_rel_b_s=a["t_rel_b_s"],
        event_min=a["event_min"],
        event_max=a["event_max"],
    )


def split_vehicles(
    vehicle_ids: Sequence[int] | np.ndarray,
    styles: Sequence[int] | np.ndarray,
    *,
    fractions: tuple[float, ...] = (0.7, 0.15, 0.15),
    seed: int = 0,
) -> dict[str, np.ndarray]:
    """Split vehicles into train / validation / test, stratified by style.

    Parameters
    ----------
    vehicle_ids
        One id per vehicle (unique).
    styles
        Its style code (any integers; each value is split on its own).
    fractions
        Shares of train, validation and test, or of train, validation, calibration and test;
        they must sum to 1.
    seed
        Seed of the shuffle (``numpy.random.default_rng``).

    Returns
    -------
    dict
        ``{"train": ids, "val": ids, "test": ids}`` (and ``"cal"`` with four shares), each sorted;
        disjoint and covering the input. Within each style the validation, calibration and test
        counts are ``round(fraction · n)``, at least 1 for a positive share when the style has
        more vehicles than there are parts; the test vehicles are drawn first, so a split with
        four shares has the same test vehicles as one with three and the same test share.

    Raises
    ------
    ConfigError
        If the fractions are not three or four non-negative numbers summing to 1, or ids repeat.
    """
    ids = np.asarray(vehicle_ids)
    codes = np.asarray(styles)
    if len(fractions) not in (3, 4) or min(fractions) < 0 or abs(sum(fractions) - 1) > 1e-9:
        raise ConfigError(f"split fractions must be three or four shares summing to 1, got {fractions!r}")
    if len(np.unique(ids)) != len(ids) or codes.shape != ids.shape:
        raise ConfigError("split_vehicles: vehicle_ids must be unique, with one style per vehicle")
    rng = np.random.default_rng(seed)
    with_cal = len(fractions) == 4
    out: dict[str, list[np.ndarray]] = {"train": [], "val": [], "test": []}
    if with_cal:
        out["cal"] = []
    for code in np.unique(codes):
        group = np.sort(ids[codes == code])
        group = group[rng.permutation(len(group))]

        def count(share: float, n: int = len(group)) -> int:
            # a positive share of a group large enough for every part gets at least one vehicle
            return max(1, round(share * n)) if share > 0 and n >= len(fractions) + 1 else round(share * n)

        n_val = count(fractions[1])
        n_cal = count(fractions[2]) if with_cal else 0
        n_test = count(fractions[-1])
        out["test"].append(group[:n_test])
        out["val"].append(group[n_test : n_test + n_val])
        if with_cal:
            out["cal"].append(group[n_test + n_val : n_test + n_val + n_cal])
        out["train"].append(group[n_test + n_val + n_cal :])
    return {k: np.sort(np.concatenate(v)) for k, v in out.items()}
