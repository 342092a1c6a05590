"""The other vehicles of a closed loop: the HDV alone, or every recorded vehicle around the ADS.

Two ways to move the other vehicles (DESIGN.md, "Three closed loops"):

* **two-body** (``--traffic hdv``, the paper's protocol): the merging HDV replays its record and
  nothing else is on the road (:func:`hdv_traffic`).
* **recorded traffic** (``--traffic recorded``, nuPlan's closed loop): every recorded vehicle
  replays its record, except that a vehicle in the ADS's lane whose record would bring it closer to
  the vehicle ahead than it came in the recording reacts (:mod:`mpcmerge.sim.followers`;
  ``TrafficConfig.followers="replay"``: nobody reacts, nuPlan's non-reactive agents); the ADS
  perceives those within
  :attr:`TrafficConfig.sensor_range_m` ahead and behind, in every lane (:func:`recorded_traffic`).
  The recorded vehicle whose place the ADS takes is removed: the event's target-lane follower
  (the vehicle directly behind the HDV in the target lane at its LCP), and any recorded vehicle
  whose box overlaps the ADS's at the start in the target lane.

An interaction-aware predictor (``uses_context``) also reads the scene around each vehicle it
forecasts. In recorded traffic that is the replayed traffic itself; in the two-body replay the
HDV's record is its response to the recorded vehicles around it, so :func:`context_traffic`
resamples those (the same ones removed as in :func:`recorded_traffic`) into a
:class:`ContextTraffic` carried by :attr:`Traffic.context`: the predictor's scene only, never
what the planner perceives nor what the safety metrics score.

Positions are resampled onto the control grid once per episode (linear interpolation, ``NaN``
outside a vehicle's record). **With the data set's road** (``road.json``; recorded traffic) a
vehicle is in the ADS's lane when its body reaches more than
:data:`~mpcmerge.road.ENCROACHMENT_M` into the target lane's strip of the road, from either side
(:meth:`Traffic.occupancy`), and the planner gets the road in ``Observation.road``. **Without a
road** (the two-body replay, the paper's protocol, and data sets whose source has no map) a
vehicle's centre is in the ADS's lane when its ``d`` lies in ``[right, left)``, the target lane's
boundaries (the right one is the event's merge boundary; the left one, for recorded traffic,
``right + 2 (c − right)`` with ``c`` the median ``d`` of the target lane's rows of the data set).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from mpcmerge.data.events import MergeEvent
from mpcmerge.exceptions import ConfigError
from mpcmerge.prediction.base import HISTORY_COLUMNS
from mpcmerge.prediction.context import SEARCH_RANGE_M
from mpcmerge.prediction.windows import STATE_COLUMNS, vehicle_series
from mpcmerge.road import ENCROACHMENT_M, Road
from mpcmerge.sim.followers import FOLLOWER_MODES, FollowerParams
from mpcmerge.types import LaneRole

__all__ = [
    "TRAFFIC_MODES",
    "ContextTraffic",
    "Traffic",
    "TrafficConfig",
    "TrafficIndex",
    "context_traffic",
    "hdv_traffic",
    "recorded_traffic",
]

TRAFFIC_MODES = ("hdv", "recorded")
"""``"hdv"``: the two-body replay; ``"recorded"``: every recorded vehicle within sensor range."""


@dataclass(frozen=True, kw_only=True)
class TrafficConfig:
    """What the ADS perceives in recorded traffic."""

    sensor_range_m: float = 150.0
    """Vehicles whose centre is within this distance ahead or behind the ADS's (along the road,
    any lane) are perceived [m]."""
    followers: str = "reactive"
    """How the replayed vehicles respond to the ADS (:data:`~mpcmerge.sim.followers.FOLLOWER_MODES`):
    ``reactive`` (a vehicle its record would bring closer to the vehicle ahead than in the
    recording reacts, :mod:`mpcmerge.sim.followers`) or ``replay`` (every record is kept)."""
    follower_params: FollowerParams = field(default_factory=FollowerParams)
    """The reacting vehicles' car-following model."""

    def __post_init__(self) -> None:
        if not math.isfinite(self.sensor_range_m) or self.sensor_range_m <= 0:
            raise ConfigError(
                f"TrafficConfig.sensor_range_m must be a positive number, got {self.sensor_range_m!r}"
            )
        if self.followers not in FOLLOWER_MODES:
            raise ConfigError(
                f"TrafficConfig.followers must be one of {FOLLOWER_MODES}, got {self.followers!r}"
            )


@dataclass(frozen=True)
class ContextTraffic:
    """Recorded vehicles around the HDV on the control grid (``m`` vehicles, ``T`` steps).

    Only the predictor's scene context (:class:`~mpcmerge.prediction.context.SceneContext`) of the
    two-body replay reads them: the planner does not perceive them and the safety metrics ignore
    them.
    """

    ids: np.ndarray
    """Vehicle ids ``(m,)``."""
    length_m: np.ndarray
    """Lengths ``(m,)`` [m]."""
    s_m: np.ndarray
    """Stations ``(m, T)`` [m] (``NaN`` outside the vehicle's record)."""
    v_mps: np.ndarray
    """Longitudinal speeds ``(m, T)`` [m/s]."""
    d_m: np.ndarray
    """Lateral offsets ``(m, T)`` [m]."""
    lane_width_m: float = math.nan
    """Width of the target lane (the ADS's) [m] (``NaN``: unknown)."""


@dataclass(frozen=True)
class Traffic:
    """The other vehicles of one episode on its control grid (``n`` vehicles, ``T`` steps)."""

    ids: np.ndarray
    """Vehicle ids ``(n,)``; the HDV is first."""
    length_m: np.ndarray
    """Lengths ``(n,)`` [m]."""
    s_m: np.ndarray
    """Stations ``(n, T)`` [m] (``NaN`` outside the vehicle's record)."""
    v_mps: np.ndarray
    """Longitudinal speeds ``(n, T)`` [m/s]."""
    d_m: np.ndarray
    """Lateral offsets ``(n, T)`` [m]."""
    series: dict[int, tuple[np.ndarray, np.ndarray]] = field(repr=False)
    """Each vehicle's whole record ``(t, states)`` at the data rate (channels
    :data:`~mpcmerge.prediction.windows.STATE_COLUMNS`): the histories a predictor reads."""
    right_d_m: float
    """Right boundary of the ADS's lane (the merge boundary) [m]."""
    left_d_m: float = math.inf
    """Left boundary of the ADS's lane [m] (``inf`` in the two-body replay)."""
    sensor_range_m: float = math.inf
    """Perception range ahead and behind [m] (``inf``: the HDV is always perceived)."""
    recorded: bool = False
    """Recorded traffic (``True``) or the two-body replay."""
    removed_ids: tuple[int, ...] = ()
    """Recorded vehicles taken out because the ADS takes their place."""
    merge_points: dict[int, tuple[float, float, float]] = field(default_factory=dict, repr=False)
    """Vehicles with a recorded merge: id → (t_A, d at A, boundary) for the online style estimate."""
    frames: dict[int, pd.DataFrame] = field(default_factory=dict, repr=False)
    """History tables of the vehicles (for predictors without an array path), filled on demand."""
    source: pd.DataFrame | None = field(default=None, repr=False)
    """Where :attr:`frames` come from: a track table with the vehicles' rows."""
    width_m: np.ndarray | None = None
    """Widths ``(n,)`` [m] (``None``: unknown, the planner's default width)."""
    context: ContextTraffic | None = field(default=None, repr=False)
    """More vehicles for the predictor's scene context only (:func:`context_traffic`; the two-body
    replay), on top of :attr:`ids`'."""
    road: Road | None = field(default=None, repr=False)
    """The site's road (``None``: the ADS's lane is the band ``[right_d_m, left_d_m)``)."""
    ego_lane_id: int | None = None
    """The ADS's lane in :attr:`road`."""
    followers: str = "replay"
    """``reactive``: vehicles react to the ADS (:mod:`mpcmerge.sim.followers`); ``replay``: none does."""
    seat_s_m: np.ndarray | None = field(default=None, repr=False)
    """The station of the recorded vehicle whose place the ADS takes, on the control grid ``(T,)``
    (``NaN`` outside its record; ``None``: nobody's): where the recording's followers followed it."""
    seat_d_m: np.ndarray | None = field(default=None, repr=False)
    """Its lateral offset on the control grid ``(T,)`` [m] (``None`` with :attr:`seat_s_m`)."""
    follower_params: FollowerParams | None = field(default=None, repr=False)
    """The reacting vehicles' model (``None``: :class:`~mpcmerge.sim.followers.FollowerParams`)."""

    def widths(self, default_width_m: float) -> np.ndarray:
        """The vehicles' widths ``(n,)``, ``default_width_m`` where unknown [m]."""
        if self.width_m is None:
            return np.full(len(self.length_m), float(default_width_m))
        return np.where(np.isfinite(self.width_m), self.width_m, float(default_width_m))

    def occupancy(self, s_m: np.ndarray, d_m: np.ndarray, default_width_m: float) -> np.ndarray:
        """Whether the vehicles are in the ADS's lane at stations ``s_m`` and offsets ``d_m``.

        Shapes ``(n,)`` (one step) or ``(n, T)``. With a road: the body (its length and width,
        ``default_width_m`` where unknown) reaches into the ADS's lane from either side; without:
        :meth:`in_lane` (the centre in the band). ``NaN``: no.
        """
        if self.road is None or self.ego_lane_id is None:
            return self.in_lane(d_m)
        widths = self.widths(default_width_m)
        shape = (-1,) + (1,) * (np.ndim(s_m) - 1)
        reach = self.road.overlap_array(
            self.ego_lane_id, s_m, d_m, self.length_m.reshape(shape), widths.reshape(shape)
        )
        with np.errstate(invalid="ignore"):
            return reach > ENCROACHMENT_M

    @property
    def lane_width_m(self) -> float:
        """Width of the ADS's lane [m] (``inf`` without a left boundary)."""
        return self.left_d_m - self.right_d_m

    def in_lane(self, d_m: np.ndarray) -> np.ndarray:
        """Whether lateral offsets lie in the ADS's lane (``NaN``: no)."""
        with np.errstate(invalid="ignore"):
            return (d_m >= self.right_d_m) & (d_m < self.left_d_m)

    def forecast_band(self, d_m: np.ndarray) -> np.ndarray:
        """Whether lateral offsets lie in the ADS's lane or a lane next to it (who may enter)."""
        if not self.recorded:
            return np.isfinite(d_m)
        w = self.lane_width_m
        with np.errstate(invalid="ignore"):
            return (d_m >= self.right_d_m - w) & (d_m < self.left_d_m + w)

    def history_frame(self, vehicle_id: int) -> pd.DataFrame:
        """The vehicle's rows (``vehicle_id`` and :data:`HISTORY_COLUMNS`), for ``Predictor.predict``."""
        frame = self.frames.get(vehicle_id)
        if frame is None:
            if self.source is None:
                raise ConfigError(f"no track rows for vehicle {vehicle_id}")
            rows = self.source[self.source["vehicle_id"] == vehicle_id]
            cols = [c for c in ("vehicle_id", *HISTORY_COLUMNS) if c in rows.columns]
            frame = rows[cols].sort_values("t_s").reset_index(drop=True)
            self.frames[vehicle_id] = frame
        return frame


def _resample(times: np.ndarray, t: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``x`` (``(m,)``) at ``times`` by linear interpolation, ``NaN`` outside ``[t[0], t[-1]]``."""
    out = np.full(len(times), np.nan)
    inside = (times >= t[0] - 1e-9) & (times <= t[-1] + 1e-9)
    if inside.any():
        out[inside] = np.interp(times[inside], t, x)
    return out


def hdv_traffic(
    hdv: pd.DataFrame,
    length_m: float,
    boundary_d_m: float,
    times: np.ndarray,
    t_a_s: float = math.nan,
    *,
    context: ContextTraffic | None = None,
    left_d_m: float = math.inf,
) -> Traffic:
    """The two-body replay: the HDV's record alone, always perceived.

    Parameters
    ----------
    hdv
        The HDV's canonical rows (increasing time).
    length_m
        Its length [m].
    boundary_d_m
        The merge boundary (the right boundary of the ADS's lane) [m].
    times
        The control grid ``(T,)`` [s].
    t_a_s
        Its point A (the online style estimate starts there; ``NaN``: no estimate).
    context
        The recorded vehicles around it, for the predictor's scene only (:func:`context_traffic`).
    left_d_m
        The left boundary of the ADS's lane (:func:`lane_left_boundary_d_m`; ``inf``: everything
        left of the merge boundary).
    """
    th = hdv["t_s"].to_numpy(dtype=float)
    vid = int(hdv["vehicle_id"].iloc[0])
    states = np.column_stack([hdv[c].to_numpy(dtype=float) for c in STATE_COLUMNS])
    s, d, vs = (np.interp(times, th, hdv[c].to_numpy()) for c in ("s_m", "d_m", "vs_mps"))
    points = {}
    if math.isfinite(t_a_s):
        points[vid] = (float(t_a_s), float(np.interp(t_a_s, th, hdv["d_m"].to_numpy())), float(boundary_d_m))
    return Traffic(
        ids=np.array([vid]),
        length_m=np.array([float(length_m)]),
        s_m=s[None, :],
        v_mps=vs[None, :],
        d_m=d[None, :],
        series={vid: (th, states)},
        right_d_m=float(boundary_d_m),
        left_d_m=float(left_d_m),
        merge_points=points,
        source=hdv,
        context=context,
    )


@dataclass(frozen=True)
class TrafficIndex:
    """A data set's tracks arranged for replaying any part of them (built once per process)."""

    series: dict[int, tuple[np.ndarray, np.ndarray]] = field(repr=False)
    """Each vehicle's record ``(t, states)``."""
    length_m: dict[int, float] = field(repr=False)
    """Each vehicle's length [m]."""
    span: pd.DataFrame = field(repr=False)
    """Per vehicle (index ``vehicle_id``): ``t_first, t_last, s_min, s_max``."""
    lane_centre_d_m: dict[int, float]
    """Median lateral offset of each mainline lane's rows [m]."""
    merge_points: dict[int, tuple[float, float, float]] = field(repr=False)
    """Vehicles with a merge event: id → (t_A, d at A, boundary)."""
    tracks: pd.DataFrame = field(repr=False)
    """The track table (for history tables of predictors without an array path)."""
    width_m: dict[int, float] = field(default_factory=dict, repr=False)
    """Each vehicle's width [m] (from the tracks' ``width_m``; a vehicle without one is unknown)."""
    road: Road | None = field(default=None, repr=False)
    """The data set's road (``None``: the source has no map)."""

    @classmethod
    def from_tracks(
        cls, tracks: pd.DataFrame, events: pd.DataFrame | None = None, road: Road | None = None
    ) -> TrafficIndex:
        """Index a canonical track table (and its events table, for the merge points; its road)."""
        series = vehicle_series(tracks)
        g = tracks.groupby("vehicle_id", sort=True)
        span = pd.DataFrame(
            {
                "t_first": g["t_s"].min(),
                "t_last": g["t_s"].max(),
                "s_min": g["s_m"].min(),
                "s_max": g["s_m"].max(),
            }
        )
        cols = ["length_m"] + (["width_m"] if "width_m" in tracks.columns else [])
        first = g[cols].first()
        keys = first.index.to_numpy().tolist()
        lengths = dict(zip(keys, first["length_m"].to_numpy(dtype=float).tolist(), strict=True))
        widths: dict[int, float] = {}
        if "width_m" in first.columns:
            widths = {
                k: w
                for k, w in zip(keys, first["width_m"].to_numpy(dtype=float).tolist(), strict=True)
                if math.isfinite(w) and w > 0
            }
        centres = mainline_lane_centres(tracks)
        points: dict[int, tuple[float, float, float]] = {}
        if events is not None and len(events):
            for vid, t_a, boundary in zip(
                events["vehicle_id"], events["t_A_s"], events["boundary_d_m"], strict=True
            ):
                t, x = series[int(vid)]
                points[int(vid)] = (float(t_a), float(np.interp(float(t_a), t, x[:, 1])), float(boundary))
        return cls(
            series=series,
            length_m=lengths,
            width_m=widths,
            span=span,
            lane_centre_d_m=centres,
            merge_points=points,
            tracks=tracks,
            road=road,
        )

    def left_boundary_d_m(self, lane: int, right_d_m: float) -> float:
        """Left boundary of mainline ``lane`` whose right boundary is ``right_d_m`` [m]."""
        left = lane_left_boundary_d_m(self.lane_centre_d_m, lane, right_d_m)
        if left == math.inf:
            raise ConfigError(
                f"recorded traffic: lane {lane} has no mainline rows right of its boundary "
                f"d = {right_d_m} m; cannot tell the ADS's lane"
            )
        return left


def mainline_lane_centres(tracks: pd.DataFrame) -> dict[int, float]:
    """Each mainline lane's centre: the median offset ``d`` of the tracks' rows in it [m]."""
    main = tracks[tracks["lane_role"] == LaneRole.MAINLINE.value]
    med = main.groupby("lane")["d_m"].median()
    return dict(zip(med.index.to_numpy().tolist(), med.to_numpy(dtype=float).tolist(), strict=True))


def lane_left_boundary_d_m(centres: Mapping[int, float], lane: int, right_d_m: float) -> float:
    """Left boundary of mainline ``lane`` with right boundary ``right_d_m``: mirrored about its centre.

    ``inf`` when its centre is unknown or not left of ``right_d_m`` (the two-body replay then
    keeps everything left of the boundary as the ADS's lane).
    """
    centre = centres.get(int(lane))
    if centre is None or not centre > right_d_m:
        return math.inf
    return right_d_m + 2.0 * (centre - right_d_m)


def recorded_traffic(
    index: TrafficIndex,
    event: MergeEvent,
    times: np.ndarray,
    *,
    ego_s0_m: float,
    ego_length_m: float,
    config: TrafficConfig | None = None,
    seat_id: int | None = None,
    seat_s_m: np.ndarray | None = None,
    seat_d_m: np.ndarray | None = None,
) -> Traffic:
    """Every recorded vehicle that can come within sensor range of the ADS during an episode.

    Parameters
    ----------
    index
        The data set's tracks (:meth:`TrafficIndex.from_tracks`).
    event
        The episode's merge event (its HDV comes first; its target-lane follower is removed).
    times
        The control grid ``(T,)`` [s].
    ego_s0_m
        The ADS's station at ``times[0]`` [m] (vehicles overlapping it in the lane are removed).
    ego_length_m
        The ADS's length [m].
    config
        Sensor range.
    seat_id
        The recorded vehicle whose seat the ADS takes (:mod:`mpcmerge.sim.seat`): it is removed.
        ``None``: the ADS is placed by the paper's rule and the event's target-lane follower is
        removed.
    seat_s_m, seat_d_m
        The seat's recorded station and offset on ``times`` (where reactive followers measure their
        recorded gaps; :attr:`Traffic.seat_s_m`). ``None``: the removed seat's (or follower's)
        record resampled here.
    """
    cfg = config or TrafficConfig()
    f = event.features
    hdv_id = int(f["vehicle_id"])
    right = float(f["boundary_d_m"])
    lane = int(f["target_lane"])
    left = index.left_boundary_d_m(lane, right)
    t0, t1 = float(times[0]), float(times[-1])
    # every vehicle recorded during the episode that could come within range of the ADS (which
    # never moves faster than 45 m/s), the HDV first
    reach = cfg.sensor_range_m
    sp = index.span
    near = (
        (sp["t_last"] >= t0)
        & (sp["t_first"] <= t1)
        & (sp["s_max"] >= ego_s0_m - reach)
        & (sp["s_min"] <= ego_s0_m + 45.0 * (t1 - t0) + reach)
    )
    ids = [hdv_id] + [int(v) for v in sp.index[near] if int(v) != hdv_id]
    removed = []
    replaced = int(f.get("follower_id", -1)) if seat_id is None else int(seat_id)
    if replaced >= 0 and replaced in ids:
        removed.append(replaced)
    kept: list[int] = []
    rows_s, rows_v, rows_d = [], [], []
    for vid in ids:
        if vid in removed:
            continue
        t, x = index.series[vid]
        s = _resample(times, t, x[:, 0])
        d = _resample(times, t, x[:, 1])
        v = _resample(times, t, x[:, 2])
        if vid != hdv_id and np.isfinite(s[0]):
            overlap = abs(s[0] - ego_s0_m) < 0.5 * (index.length_m[vid] + ego_length_m)
            if overlap and right <= d[0] < left:  # it stands where the ADS starts
                removed.append(vid)
                continue
        kept.append(vid)
        rows_s.append(s)
        rows_v.append(v)
        rows_d.append(d)
    points = {vid: index.merge_points[vid] for vid in kept if vid in index.merge_points}
    if seat_s_m is None and replaced >= 0 and replaced in removed:
        t_seat, x_seat = index.series[replaced]
        seat_s_m = _resample(times, t_seat, x_seat[:, 0])
        seat_d_m = _resample(times, t_seat, x_seat[:, 1])
    return Traffic(
        ids=np.array(kept),
        length_m=np.array([index.length_m[v] for v in kept]),
        s_m=np.stack(rows_s),
        v_mps=np.stack(rows_v),
        d_m=np.stack(rows_d),
        series={v: index.series[v] for v in kept},
        right_d_m=right,
        left_d_m=left,
        sensor_range_m=cfg.sensor_range_m,
        recorded=True,
        removed_ids=tuple(removed),
        merge_points=points,
        source=index.tracks,
        width_m=np.array([index.width_m.get(v, math.nan) for v in kept]),
        road=index.road if index.road is not None and lane in index.road.lane_ids else None,
        ego_lane_id=lane if index.road is not None and lane in index.road.lane_ids else None,
        followers=cfg.followers,
        seat_s_m=None if seat_s_m is None else np.asarray(seat_s_m, dtype=float),
        seat_d_m=None if seat_d_m is None else np.asarray(seat_d_m, dtype=float),
        follower_params=cfg.follower_params,
    )


def context_traffic(
    index: TrafficIndex,
    event: MergeEvent,
    times: np.ndarray,
    *,
    ego_s0_m: float,
    ego_length_m: float,
    range_m: float = SEARCH_RANGE_M,
) -> ContextTraffic:
    """The recorded vehicles around the HDV of a two-body replay, for the predictor's scene.

    Every recorded vehicle that comes within ``range_m`` of the HDV (along the road, any lane)
    during the episode, except the HDV and those the ADS replaces, as in
    :func:`recorded_traffic`: the event's target-lane follower, and a vehicle whose box overlaps
    the ADS's at the start in the target lane.

    Parameters
    ----------
    index
        The data set's tracks (:meth:`TrafficIndex.from_tracks`).
    event
        The episode's merge event.
    times
        The control grid ``(T,)`` [s].
    ego_s0_m, ego_length_m
        The ADS's station at ``times[0]`` and its length [m].
    range_m
        How far from the HDV a vehicle matters [m] (the context's search range).
    """
    f = event.features
    hdv_id = int(f["vehicle_id"])
    right = float(f["boundary_d_m"])
    try:
        width = index.left_boundary_d_m(int(f["target_lane"]), right) - right
    except ConfigError:  # no mainline rows in the target lane: the ADS's lane centre is a default
        width = math.nan
    t_h, x_h = index.series[hdv_id]
    hdv_s = np.interp(times, t_h, x_h[:, 0])
    t0, t1 = float(times[0]), float(times[-1])
    sp = index.span
    near = (
        (sp["t_last"] >= t0)
        & (sp["t_first"] <= t1)
        & (sp["s_max"] >= float(hdv_s.min()) - range_m)
        & (sp["s_min"] <= float(hdv_s.max()) + range_m)
    )
    skip = {hdv_id, int(f.get("follower_id", -1))}
    kept: list[int] = []
    rows_s, rows_v, rows_d = [], [], []
    for vid in (int(v) for v in sp.index[near]):
        if vid in skip:
            continue
        t, x = index.series[vid]
        s = _resample(times, t, x[:, 0])
        with np.errstate(invalid="ignore"):
            if not np.any(np.abs(s - hdv_s) <= range_m):
                continue
        d = _resample(times, t, x[:, 1])
        overlap = np.isfinite(s[0]) and abs(s[0] - ego_s0_m) < 0.5 * (index.length_m[vid] + ego_length_m)
        if overlap and right <= d[0] < right + width:  # it stands where the ADS starts
            continue
        kept.append(vid)
        rows_s.append(s)
        rows_v.append(_resample(times, t, x[:, 2]))
        rows_d.append(d)
    empty = np.empty((0, len(times)))
    return ContextTraffic(
        ids=np.array(kept, dtype=np.int64),
        length_m=np.array([index.length_m[v] for v in kept], dtype=float),
        s_m=np.stack(rows_s) if kept else empty,
        v_mps=np.stack(rows_v) if kept else empty,
        d_m=np.stack(rows_d) if kept else empty,
        lane_width_m=float(width),
    )
