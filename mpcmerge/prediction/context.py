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

from collections.abc import Mapping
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


def _neighbour(gaps: np.ndarray, dv: np.ndarray, sel: np.ndarray, out: np.ndarray, col: int) -> None:
    if not sel.any():
        out[col : col + 3] = (0.0, SEARCH_RANGE_M, 0.0)
        return
    j = int(np.argmin(np.where(sel, gaps, np.inf)))
    out[col : col + 3] = (1.0, min(max(gaps[j], _MIN_GAP_M), SEARCH_RANGE_M), dv[j])


def context_features(
    s_m: float, d_m: float, v_mps: float, scene: SceneContext, site: SiteGeometry
) -> np.ndarray:
    """The :data:`CONTEXT_FEATURES` of a vehicle at ``(s_m, d_m, v_mps)`` in ``scene``, shape ``(10,)``.

    Non-finite neighbours (e.g. a vehicle not on the road at this time) are ignored.
    """
    out = np.empty(len(CONTEXT_FEATURES))
    end = site.accel_end_s_m
    out[0] = float(np.clip(end - s_m, -100.0, 500.0)) if np.isfinite(end) else 0.0
    ds = scene.s_m - s_m
    ok = np.isfinite(ds) & np.isfinite(scene.d_m) & np.isfinite(scene.v_mps) & (np.abs(ds) <= SEARCH_RANGE_M)
    half = 0.5 * (scene.length_m + scene.target_length_m)
    dv = scene.v_mps - v_mps
    ahead_gap = ds - half
    behind_gap = -ds - half
    in_target = ok & (scene.d_m >= site.right_d_m) & (scene.d_m < site.right_d_m + site.lane_width_m)
    ahead = ds > 0
    _neighbour(ahead_gap, dv, in_target & ahead, out, 1)
    _neighbour(behind_gap, dv, in_target & ~ahead, out, 4)
    own = ok & (np.abs(scene.d_m - d_m) < 0.5 * site.lane_width_m) & ahead
    _neighbour(ahead_gap, dv, own, out, 7)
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
    for i in range(len(vehicle_id)):
        a, b = lo[i], hi[i]
        keep = vid_sorted[a:b] != vehicle_id[i]
        scene = SceneContext(
            cols["s_m"][a:b][keep],
            cols["d_m"][a:b][keep],
            cols["vs_mps"][a:b][keep],
            cols["length_m"][a:b][keep],
            float(own_len.get(int(vehicle_id[i]), 4.5)),
        )
        s0, d0, vs0, _ = anchor_states[i]
        out[i] = context_features(float(s0), float(d0), float(vs0), scene, site)
    return out
