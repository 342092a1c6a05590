"""Lanes in the main road's frame, and the questions a planner asks of them.

The frame is the main road's: ``s`` is the station along its reference line [m], ``d`` the lateral
offset from it [m], positive to the left (the track table's ``s_m``, ``d_m``). A :class:`Lane` is
a strip between two boundaries given at shared knots: at each knot station ``s_i`` its right and
left boundary offsets. Between knots the boundaries are linear, so a taper, a converging ramp or
lanes that are not exactly parallel are exact; the lane starts at its first knot and ends at its
last. A lane whose traffic must leave it before its end names the lane it merges into
(``merges_into``): the acceleration lane merges into the rightmost main lane.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mpcmerge.exceptions import ConfigError
from mpcmerge.types import LaneRole

__all__ = ["ENCROACHMENT_M", "ROAD_FORMAT", "Lane", "Road"]

ENCROACHMENT_M = 0.1
"""How far a vehicle's body must reach over a lane's boundary to count as in the lane [m]
(:meth:`Road.overlaps`): less is lane-keeping wander or a body on the line."""
ROAD_FORMAT = "mpcmerge-road/1"
"""The ``format`` field of a stored road (``road.json``)."""


def _floats(name: str, values: Iterable[float], lane_id: int) -> np.ndarray:
    try:
        arr = np.asarray(list(values), dtype=float)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"Road lane {lane_id}: {name} must be numbers ({exc})") from exc
    if arr.ndim != 1:
        raise ConfigError(f"Road lane {lane_id}: {name} must be a sequence of numbers")
    bad = np.flatnonzero(~np.isfinite(arr))
    if len(bad):
        raise ConfigError(f"Road lane {lane_id}: {name}[{bad[0]}] is not finite ({arr[bad[0]]!r})")
    return arr


@dataclass(frozen=True, eq=False)
class Lane:
    """One lane: boundaries at shared knots, a role, a speed limit, where its traffic merges.

    Raises
    ------
    ConfigError
        Naming the lane and the field: fewer than two knots, knots of different lengths, a
        non-finite knot, knot stations that do not increase (a lane ending before it starts), a
        left boundary at or right of the right one at a knot (crossing boundaries), a speed limit
        that is not positive and finite.
    """

    lane_id: int
    """The lane's id (the ``lane`` column of the site's tracks)."""
    role: LaneRole
    """Main road, acceleration lane or ramp."""
    s_knots: np.ndarray
    """Knot stations [m], strictly increasing; the lane runs from the first to the last."""
    right_d: np.ndarray
    """Right boundary's offset at each knot [m]."""
    left_d: np.ndarray
    """Left boundary's offset at each knot [m]."""
    speed_limit_mps: float = 33.0
    """Speed limit [m/s]."""
    merges_into: int | None = None
    """The lane its traffic must move into before this lane ends (``None``: it does not end into
    another lane)."""

    def __post_init__(self) -> None:
        vid = self.lane_id
        if isinstance(vid, bool) or not isinstance(vid, int | np.integer):
            raise ConfigError(f"Road lane id must be an integer, got {vid!r}")
        object.__setattr__(self, "lane_id", int(vid))
        try:
            object.__setattr__(self, "role", LaneRole(self.role))
        except ValueError as exc:
            raise ConfigError(
                f"Road lane {vid}: role {self.role!r} is not one of {[r.value for r in LaneRole]}"
            ) from exc
        s = _floats("s_knots", self.s_knots, vid)
        right = _floats("right_d", self.right_d, vid)
        left = _floats("left_d", self.left_d, vid)
        if len(s) < 2:
            raise ConfigError(f"Road lane {vid}: s_knots needs at least two stations (its start and end)")
        if not len(right) == len(left) == len(s):
            raise ConfigError(
                f"Road lane {vid}: right_d ({len(right)}) and left_d ({len(left)}) need one value per "
                f"knot in s_knots ({len(s)})"
            )
        step = np.diff(s)
        if np.any(step <= 0):
            i = int(np.flatnonzero(step <= 0)[0])
            raise ConfigError(
                f"Road lane {vid}: s_knots must increase (the lane ends before it starts): "
                f"s_knots[{i + 1}] = {s[i + 1]:g} m after s_knots[{i}] = {s[i]:g} m"
            )
        crossed = np.flatnonzero(left <= right)
        if len(crossed):
            i = int(crossed[0])
            raise ConfigError(
                f"Road lane {vid}: its boundaries cross: left_d[{i}] = {left[i]:g} m is not left of "
                f"right_d[{i}] = {right[i]:g} m at s = {s[i]:g} m"
            )
        v = self.speed_limit_mps
        if not (isinstance(v, int | float | np.floating) and math.isfinite(v) and v > 0):
            raise ConfigError(f"Road lane {vid}: speed_limit_mps must be positive and finite, got {v!r}")
        object.__setattr__(self, "speed_limit_mps", float(v))
        if self.merges_into is not None:
            object.__setattr__(self, "merges_into", int(self.merges_into))
        for name, arr in (("s_knots", s), ("right_d", right), ("left_d", left)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        # plain floats for the scalar queries of the planners (np.interp costs microseconds a call)
        object.__setattr__(self, "_s", s.tolist())
        object.__setattr__(self, "_r", right.tolist())
        object.__setattr__(self, "_l", left.tolist())

    def bounds_at(self, s: float) -> tuple[float, float]:
        """``(right, left)`` boundary offsets at one station ``s`` (held beyond the ends) [m].

        The same numbers as :meth:`right` and :meth:`left` for a scalar, without numpy's call cost.
        """
        ks: list[float] = self._s  # type: ignore[attr-defined]
        rs: list[float] = self._r  # type: ignore[attr-defined]
        ls: list[float] = self._l  # type: ignore[attr-defined]
        if s <= ks[0]:
            return rs[0], ls[0]
        if s >= ks[-1]:
            return rs[-1], ls[-1]
        i = bisect.bisect_right(ks, s) - 1
        step, x = ks[i + 1] - ks[i], s - ks[i]  # numpy.interp's arithmetic, so the same bits
        return (rs[i + 1] - rs[i]) / step * x + rs[i], (ls[i + 1] - ls[i]) / step * x + ls[i]

    @property
    def start_s(self) -> float:
        """Where the lane starts [m]."""
        return float(self.s_knots[0])

    @property
    def end_s(self) -> float:
        """Where the lane ends [m]."""
        return float(self.s_knots[-1])

    def right(self, s: Any) -> Any:
        """Right boundary's offset at ``s`` (a number or an array; held beyond the ends) [m]."""
        return np.interp(s, self.s_knots, self.right_d)

    def left(self, s: Any) -> Any:
        """Left boundary's offset at ``s`` [m]."""
        return np.interp(s, self.s_knots, self.left_d)

    def centre(self, s: Any) -> Any:
        """The lane centre's offset at ``s`` [m]."""
        return 0.5 * (self.right(s) + self.left(s))

    def contains_s(self, s: float) -> bool:
        """Whether the station ``s`` lies within the lane's extent."""
        return self.start_s <= s <= self.end_s

    def to_dict(self) -> dict[str, Any]:
        """The lane as plain JSON values."""
        return {
            "lane_id": self.lane_id,
            "role": self.role.value,
            "s_knots": self.s_knots.tolist(),
            "right_d": self.right_d.tolist(),
            "left_d": self.left_d.tolist(),
            "speed_limit_mps": self.speed_limit_mps,
            "merges_into": self.merges_into,
        }


@dataclass(frozen=True, eq=False)
class Road:
    """The lanes of a site in the main road's frame (module docstring).

    Raises
    ------
    ConfigError
        For no lane, two lanes with one id, or a ``merges_into`` that names no lane of the road
        (or the lane itself); each lane checks its own fields (:class:`Lane`).
    """

    lanes: tuple[Lane, ...]
    """The lanes, in any order."""
    source: str = ""
    """Where the road came from (a file, a generator)."""
    _by_id: dict[int, Lane] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        lanes = tuple(self.lanes)
        if not lanes:
            raise ConfigError("Road: it needs at least one lane")
        by_id: dict[int, Lane] = {}
        for lane in lanes:
            if not isinstance(lane, Lane):
                raise ConfigError(f"Road: lanes must be Lane objects, got {type(lane).__name__}")
            if lane.lane_id in by_id:
                raise ConfigError(f"Road: lane id {lane.lane_id} appears twice; every lane needs its own id")
            by_id[lane.lane_id] = lane
        for lane in lanes:
            if lane.merges_into is not None and (
                lane.merges_into not in by_id or lane.merges_into == lane.lane_id
            ):
                raise ConfigError(
                    f"Road lane {lane.lane_id}: merges_into={lane.merges_into} is not another lane of "
                    f"the road (lanes {sorted(by_id)})"
                )
        object.__setattr__(self, "lanes", lanes)
        object.__setattr__(self, "_by_id", by_id)

    @property
    def lane_ids(self) -> list[int]:
        """The lane ids, sorted."""
        return sorted(self._by_id)

    def lane(self, lane_id: int) -> Lane:
        """The lane of an id.

        Raises
        ------
        ConfigError
            For an id that is not a lane of the road.
        """
        try:
            return self._by_id[int(lane_id)]
        except (KeyError, TypeError, ValueError):
            raise ConfigError(f"Road: no lane {lane_id!r} (lanes {self.lane_ids})") from None

    def lane_at(self, s: float, d: float) -> int | None:
        """The lane whose strip holds the point ``(s, d)`` (``None``: off the road).

        A point on a boundary belongs to the lane on its left (``right ≤ d < left``).
        """
        s, d = float(s), float(d)
        for lane in self.lanes:
            if lane.start_s <= s <= lane.end_s:
                right, left = lane.bounds_at(s)
                if right <= d < left:
                    return lane.lane_id
        return None

    def centre_d(self, lane_id: int, s: float) -> float:
        """The lane centre's offset at ``s`` [m]."""
        right, left = self.lane(lane_id).bounds_at(float(s))
        return 0.5 * (right + left)

    def end_s(self, lane_id: int) -> float:
        """Where a lane ends [m]."""
        return self.lane(lane_id).end_s

    def merge_point(self, lane_id: int) -> tuple[float, int] | None:
        """Where a lane's traffic must have merged, and into which lane: ``(end station, lane id)``.

        ``None`` for a lane that does not merge into another.
        """
        lane = self.lane(lane_id)
        return None if lane.merges_into is None else (lane.end_s, lane.merges_into)

    def mergers_into(self, lane_id: int) -> list[int]:
        """The lanes that merge into ``lane_id``."""
        return [lane.lane_id for lane in self.lanes if lane.merges_into == int(lane_id)]

    def overlap_m(self, lane_id: int, s: float, d: float, length: float, width: float) -> float:
        """How far a vehicle's body reaches into a lane [m] (``≤ 0``: it does not).

        The body is the rectangle of ``length`` × ``width`` centred at ``(s, d)`` (aligned with the
        road); its lateral overlap with the lane's strip is taken at its rear, centre and front
        (those within the lane's extent), and the largest counts. A body that covers the whole
        strip overlaps by the strip's width.
        """
        lane = self.lane(lane_id)
        s, d = float(s), float(d)
        lo, hi = d - 0.5 * width, d + 0.5 * width
        start, end = lane.start_s, lane.end_s
        best = -math.inf
        for x in (s - 0.5 * length, s, s + 0.5 * length):
            if start <= x <= end:
                right, left = lane.bounds_at(x)
                best = max(best, min(hi, left) - max(lo, right))
        return float(best)

    def overlap_array(self, lane_id: int, s: Any, d: Any, length: Any, width: Any) -> np.ndarray:
        """:meth:`overlap_m` at many positions ``(s[k], d[k])`` at once.

        ``length`` and ``width`` are numbers or arrays that broadcast with ``s`` and ``d`` (one per
        vehicle, say); a ``NaN`` position overlaps nothing (``-inf``).
        """
        lane = self.lane(lane_id)
        s = np.asarray(s, dtype=float)
        d = np.asarray(d, dtype=float)
        if s.size == 1 and d.size == 1 and np.ndim(length) == 0 and np.ndim(width) == 0:
            one, dd = s.item(), d.item()
            finite = math.isfinite(one) and math.isfinite(dd)
            reach = self.overlap_m(lane_id, one, dd, float(length), float(width)) if finite else -np.inf
            return np.full(np.broadcast(s, d).shape, reach)
        lo, hi = d - 0.5 * width, d + 0.5 * width
        best = np.full(np.broadcast(s, d, lo).shape, -np.inf)
        for x in (s - 0.5 * length, s, s + 0.5 * length):
            inside = (x >= lane.start_s) & (x <= lane.end_s)
            reach = np.minimum(hi, lane.left(x)) - np.maximum(lo, lane.right(x))
            best = np.maximum(best, np.where(inside, reach, -np.inf))
        return best

    def overlaps(
        self,
        lane_id: int,
        s: float,
        d: float,
        length: float,
        width: float,
        encroachment_m: float = ENCROACHMENT_M,
    ) -> bool:
        """Whether a vehicle's body reaches more than ``encroachment_m`` into a lane, from either side."""
        return self.overlap_m(lane_id, s, d, length, width) > encroachment_m

    def to_dict(self) -> dict[str, Any]:
        """The road as plain JSON values (stored with a data folder as ``road.json``)."""
        return {"format": ROAD_FORMAT, "source": self.source, "lanes": [ln.to_dict() for ln in self.lanes]}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Road:
        """A road from :meth:`to_dict`'s values.

        Raises
        ------
        ConfigError
            For a value a lane or the road refuses (see :class:`Lane`, :class:`Road`), or a
            mapping that is not a stored road.
        """
        if not isinstance(data, Mapping) or data.get("format") != ROAD_FORMAT:
            raise ConfigError(f"Road: not a stored road (format {ROAD_FORMAT!r} expected)")
        lanes_raw = data.get("lanes")
        if not isinstance(lanes_raw, Sequence) or isinstance(lanes_raw, str):
            raise ConfigError("Road: 'lanes' must be a list of lanes")
        lanes = []
        for i, raw in enumerate(lanes_raw):
            if not isinstance(raw, Mapping):
                raise ConfigError(f"Road: lanes[{i}] is not a lane (a mapping of its fields)")
            missing = [k for k in ("lane_id", "role", "s_knots", "right_d", "left_d") if k not in raw]
            if missing:
                raise ConfigError(f"Road: lanes[{i}] has no {missing[0]!r}")
            lanes.append(
                Lane(
                    lane_id=raw["lane_id"],
                    role=raw["role"],
                    s_knots=raw["s_knots"],
                    right_d=raw["right_d"],
                    left_d=raw["left_d"],
                    speed_limit_mps=raw.get("speed_limit_mps", 33.0),
                    merges_into=raw.get("merges_into"),
                )
            )
        return cls(tuple(lanes), source=str(data.get("source", "")))
