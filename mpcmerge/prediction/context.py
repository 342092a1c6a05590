"""What decides a merge, around the predicted vehicle: the scene context of an interaction-aware predictor.

A merging driver waits for a gap; when the merge happens depends on the vehicles of the target
lane and on how much acceleration lane is left, which a predictor reading the vehicle's own
history never sees. :class:`SceneContext` is the raw scene a caller hands a predictor (the
vehicles around the predicted one now, any lane); :func:`context_features` turns it into the
fixed features the interaction-aware transformer reads (:data:`CONTEXT_FEATURES`):

* ``accel_left_m``: the acceleration lane still ahead of the vehicle's centre,
  ``SiteGeometry.accel_end_s_m - s`` (negative past its end; meaningful on the ramp side);
* for three neighbours, ``present`` (0/1), the bumper-to-bumper ``gap`` [m] and the speed
  difference ``dv = v_other - v`` [m/s]:

  - ``tl``: the target-lane leader, the nearest vehicle ahead whose centre lies in the target
    lane ``[right_d_m, right_d_m + lane_width_m)``;
  - ``tf``: the target-lane follower, the nearest such vehicle behind (centre at or behind);
  - ``ol``: the own-lane leader, the nearest vehicle ahead whose centre lies within half a lane
    width of the vehicle's own ``d`` (a queue in the acceleration lane).

  A neighbour is looked for within :data:`SEARCH_RANGE_M` of the vehicle's centre; a missing one
  has ``present = 0``, ``gap = SEARCH_RANGE_M`` and ``dv = 0``. Gaps are clipped to
  ``[-10, SEARCH_RANGE_M]`` m (negative: boxes overlap along the road, side by side).

The ADS is one of the vehicles of the scene (usually the target-lane follower of a merging
vehicle): every closed loop puts it into :attr:`SceneContext` like any other vehicle, and the
training windows see the recorded vehicle in its place. The same function serves training
(:func:`window_contexts`, from the track table at each window's anchor) and the closed loops, so
the features mean the same in both.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from mpcmerge.exceptions import ConfigError, DataFormatError

__all__ = [
    "CONTEXT_FEATURES",
    "SEARCH_RANGE_M",
    "SceneContext",
    "SiteGeometry",
    "context_features",
    "context_features_batch",
    "empty_context_features",
    "window_contexts",
]

CONTEXT_FEATURES: tuple[str, ...] = (
    "accel_left_m",
    "tl_present",
    "tl_gap_m",
    "tl_dv_mps",
    "tf_present",
    "tf_gap_m",
    "tf_dv_mps",
    "ol_present",
    "ol_gap_m",
    "ol_dv_mps",
)
"""Names of the context features, in the order of :func:`context_features`' output."""

SEARCH_RANGE_M = 150.0
"""Neighbours are looked for within this distance along the road [m]; also the gap of a missing one."""

_MIN_GAP_M = -10.0


@dataclass(frozen=True)
class SiteGeometry:
    """Where the merge happens, in the track table's frame."""

    right_d_m: float = 0.0
    """The merge boundary: the right edge of the target lane [m] (events' ``boundary_d_m``)."""
    lane_width_m: float = 3.5
    """Width of the target lane [m]."""
    accel_end_s_m: float = float("nan")
    """Station where the acceleration lane ends [m] (NaN: unknown, ``accel_left_m`` is 0)."""

    def __post_init__(self) -> None:
        if not np.isfinite(self.right_d_m) or not (np.isfinite(self.lane_width_m) and self.lane_width_m > 0):
            raise ConfigError(
                f"SiteGeometry needs a finite right_d_m and a positive lane_width_m, got "
                f"{self.right_d_m!r} and {self.lane_width_m!r}"
            )

    def to_dict(self) -> dict[str, float]:
        """JSON-able form (NaN as ``None``)."""
        end = float(self.accel_end_s_m)
        return {
            "right_d_m": float(self.right_d_m),
            "lane_width_m": float(self.lane_width_m),
            "accel_end_s_m": end if np.isfinite(end) else None,  # type: ignore[dict-item]
        }

    @classmethod
    def from_dict(cls, values: Mapping[str, object]) -> SiteGeometry:
        """Inverse of :meth:`to_dict`."""
        end = values.get("accel_end_s_m")
        return cls(
            right_d_m=float(values.get("right_d_m", 0.0)),  # type: ignore[arg-type]
            lane_width_m=float(values.get("lane_width_m", 3.5)),  # type: ignore[arg-type]
            accel_end_s_m=float("nan") if end is None else float(end),  # type: ignore[arg-type]
        )

    @classmethod
    def from_data(cls, tracks: pd.DataFrame, events: pd.DataFrame) -> SiteGeometry:
        """The geometry of a data set.

        ``right_d_m`` is the median of the events' ``boundary_d_m``; the lane width is twice the
        distance from it to the median ``d`` of the target lane's rows (3.5 m if unknown); the
        acceleration lane ends at the 99.9th percentile of ``s`` over the rows whose ``lane_role``
        is ``"acceleration"`` (NaN where there are none).
        """
        right = float(np.median(events["boundary_d_m"])) if "boundary_d_m" in events and len(events) else 0.0
        width = 3.5
        if "target_lane" in events and "lane" in tracks and len(events):
            target = int(pd.Series(events["target_lane"]).mode().iloc[0])
            d = tracks.loc[tracks["lane"] == target, "d_m"]
            if len(d):
                c = float(np.median(d))
                if c > right:
                    width = 2.0 * (c - right)
        end = float("nan")
        if "lane_role" in tracks:
            s = tracks.loc[tracks["lane_role"].astype(str) == "acceleration", "s_m"]
            if len(s):
                end = float(np.quantile(s, 0.999))
        return cls(right_d_m=right, lane_width_m=width, accel_end_s_m=end)


@dataclass(frozen=True)
class SceneContext:
    """The vehicles around a predicted vehicle now (not the vehicle itself), as arrays ``(n,)``.

    Closed loops build one per forecast from what they simulate; include the ADS. Only vehicles
    within :data:`SEARCH_RANGE_M` along the road matter; more are allowed.
    """

    s_m: np.ndarray
    """Stations of the centres [m]."""
    d_m: np.ndarray
    """Lateral offsets of the centres [m]."""
    v_mps: np.ndarray
    """Longitudinal speeds [m/s]."""
    length_m: np.ndarray
    """Lengths [m]."""
    target_length_m: float = 4.5
    """Length of the predicted vehicle [m]."""

    def __post_init__(self) -> None:
        arrays = [
            np.asarray(getattr(self, n), dtype=float).ravel() for n in ("s_m", "d_m", "v_mps", "length_m")
        ]
        if len({a.shape for a in arrays}) != 1:
            raise ConfigError(
                f"SceneContext arrays must have one shape, got {[a.shape for a in arrays]} "
                "(s_m, d_m, v_mps, length_m)"
            )
        for name, arr in zip(("s_m", "d_m", "v_mps", "length_m"), arrays, strict=True):
            object.__setattr__(self, name, arr)

    @classmethod
    def empty(cls, target_length_m: float = 4.5) -> SceneContext:
        """A scene with no other vehicle."""
        z = np.zeros(0)
        return cls(z, z, z, z, target_length_m)


def _neighbours(gaps: np.ndarray, dv: np.ndarray, sel: np.ndarray, out: np.ndarray, col: int) -> None:
    """``present, gap, dv`` of the nearest selected vehicle of each row (``(N, M)`` arrays)."""
    g = np.where(sel, gaps, np.inf)
    j = np.argmin(g, axis=1)
    rows = np.arange(len(g))
    present = sel[rows, j]
    out[:, col] = present
    out[:, col + 1] = np.where(present, np.clip(gaps[rows, j], _MIN_GAP_M, SEARCH_RANGE_M), SEARCH_RANGE_M)
    out[:, col + 2] = np.where(present, dv[rows, j], 0.0)


def context_features(
    s_m: float, d_m: float, v_mps: float, scene: SceneContext, site: SiteGeometry
) -> np.ndarray:
    """The :data:`CONTEXT_FEATURES` of a vehicle at ``(s_m, d_m, v_mps)`` in ``scene``, shape ``(10,)``.

    Non-finite neighbours (e.g. a vehicle not on the road at this time) are ignored.
    """
    return context_features_batch(np.array([[s_m, d_m, v_mps]], dtype=float), [scene], site)[0]


def context_features_batch(
    states: np.ndarray, scenes: Sequence[SceneContext | None], site: SiteGeometry
) -> np.ndarray:
    """:func:`context_features` of ``N`` vehicles at once, shape ``(N, 10)``.

    Parameters
    ----------
    states
        ``(N, 3)`` or more columns: ``s_m, d_m, v_mps`` of each predicted vehicle.
    scenes
        Its :class:`SceneContext` each (``None``: nobody around).
    site
        The site geometry.
    """
    x = np.asarray(states, dtype=float)
    n = len(scenes)
    if x.ndim != 2 or x.shape[0] != n or x.shape[1] < 3:
        raise ConfigError(f"context_features_batch: states must have shape ({n}, >=3), got {x.shape}")
    out = empty_context_features(x[:, 0], site)
    sizes = [0 if sc is None else len(sc.s_m) for sc in scenes]
    m = max(sizes, default=0)
    if m == 0:
        return out
    # the scenes side by side, padded with NaN (ignored as non-finite neighbours)
    cols = np.full((4, n, m), np.nan)
    target_len = np.full(n, 4.5)
    for i, sc in enumerate(scenes):
        if sc is not None and sizes[i]:
            k = sizes[i]
            cols[0, i, :k] = sc.s_m
            cols[1, i, :k] = sc.d_m
            cols[2, i, :k] = sc.v_mps
            cols[3, i, :k] = sc.length_m
            target_len[i] = sc.target_length_m
    s0, d0, v0 = x[:, 0:1], x[:, 1:2], x[:, 2:3]
    ds = cols[0] - s0
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(ds) & np.isfinite(cols[1]) & np.isfinite(cols[2]) & (np.abs(ds) <= SEARCH_RANGE_M)
        half = 0.5 * (cols[3] + target_len[:, None])
        dv = cols[2] - v0
        ahead_gap = ds - half
        behind_gap = -ds - half
        in_target = ok & (cols[1] >= site.right_d_m) & (cols[1] < site.right_d_m + site.lane_width_m)
        ahead = ds > 0
        own = ok & (np.abs(cols[1] - d0) < 0.5 * site.lane_width_m) & ahead
    _neighbours(ahead_gap, dv, in_target & ahead, out, 1)
    _neighbours(behind_gap, dv, in_target & ~ahead, out, 4)
    _neighbours(ahead_gap, dv, own, out, 7)
    return out


def empty_context_features(s_m: np.ndarray, site: SiteGeometry) -> np.ndarray:
    """Features of vehicles at stations ``s_m`` ``(N,)`` with nobody around, shape ``(N, 10)``."""
    s = np.asarray(s_m, dtype=float)
    out = np.zeros((len(s), len(CONTEXT_FEATURES)))
    end = site.accel_end_s_m
    out[:, 0] = np.clip(end - s, -100.0, 500.0) if np.isfinite(end) else 0.0
    out[:, [2, 5, 8]] = SEARCH_RANGE_M
    return out


def window_contexts(
    vehicle_id: np.ndarray,
    t_anchor_s: np.ndarray,
    anchor_states: np.ndarray,
    tracks: pd.DataFrame,
    site: SiteGeometry,
) -> np.ndarray:
    """Context features of training windows, from the track table at each anchor, shape ``(N, 10)``.

    Parameters
    ----------
    vehicle_id, t_anchor_s
        ``(N,)`` the windows' vehicles and anchor times.
    anchor_states
        ``(N, 4)`` their anchor states (``s, d, vs, v``).
    tracks
        The canonical track table (every vehicle of the recording).
    site
        The site geometry.

    Notes
    -----
    The other vehicles are taken at the frame nearest the anchor (within half a frame interval;
    the data's own step), the predicted vehicle's state is the window's anchor state.
    """
    need = {"vehicle_id", "t_s", "s_m", "d_m", "vs_mps", "length_m"}
    missing = sorted(need - set(tracks.columns))
    if missing:
        raise DataFormatError(f"window_contexts: track table lacks columns {missing}")
    t = tracks["t_s"].to_numpy(dtype=float)
    dt = float(np.median(np.diff(np.unique(t[: min(len(t), 200_000)])))) if len(t) > 1 else 0.1
    frame = np.rint(t / dt).astype(np.int64)
    order = np.argsort(frame, kind="stable")
    frame_sorted = frame[order]
    cols = {c: tracks[c].to_numpy(dtype=float)[order] for c in ("s_m", "d_m", "vs_mps", "length_m")}
    vid_sorted = tracks["vehicle_id"].to_numpy()[order]
    lengths = pd.Series(tracks["length_m"].to_numpy(dtype=float), index=tracks["vehicle_id"].to_numpy())
    own_len = lengths.groupby(level=0).first()
    out = np.empty((len(vehicle_id), len(CONTEXT_FEATURES)))
    anchor_frame = np.rint(np.asarray(t_anchor_s, dtype=float) / dt).astype(np.int64)
    lo = np.searchsorted(frame_sorted, anchor_frame, side="left")
    hi = np.searchsorted(frame_sorted, anchor_frame, side="right")
    chunk = 2048
    for c0 in range(0, len(vehicle_id), chunk):
        scenes = []
        for i in range(c0, min(c0 + chunk, len(vehicle_id))):
            a, b = lo[i], hi[i]
            keep = vid_sorted[a:b] != vehicle_id[i]
            scenes.append(
                SceneContext(
                    cols["s_m"][a:b][keep],
                    cols["d_m"][a:b][keep],
                    cols["vs_mps"][a:b][keep],
                    cols["length_m"][a:b][keep],
                    float(own_len.get(int(vehicle_id[i]), 4.5)),
                )
            )
        rows = slice(c0, c0 + len(scenes))
        out[rows] = context_features_batch(np.asarray(anchor_states, float)[rows, :3], scenes, site)
    return out
