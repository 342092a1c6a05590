"""Roads of the readers whose formats give lanes as parallel strips: NGSIM and highD (private).

Both formats lay their lanes along a straight section in the tracks' frame (``s_m`` along the
section, ``d_m`` from its left edge), so a lane is a strip of constant lateral extent over the
stations where it exists. What each format carries decides the strips:

* **highD**: the lane markings of the recording meta bound the lanes exactly; a lane id is the strip
  that holds the median centre of its vehicles.
* **NGSIM**: the data set has lane ids but no markings, so the strips are found from the tracks:
  each lane's centre is the median ``d_m`` of its samples, neighbouring lanes share the boundary
  halfway between their centres, and the outer boundaries lie half the median lane spacing beyond
  the outer centres. On-ramp and off-ramp lanes (right of the auxiliary lane) share its right
  boundary and have the median lane width.

Where a lane starts and ends: mainline lanes span the section (the stations of every sample); a
lane with another role spans the stations of its own samples (the 0.5th to the 99.5th percentile, so
that a few mislabelled samples do not stretch it). A lane that is not mainline **merges into** the
lane its vehicles move into most when they leave it by a lane change; a lane most of whose vehicles
leave the section in it (an off-ramp) merges into none.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping, Sequence

import numpy as np
import pandas as pd

from mpcmerge.exceptions import ConfigError, DataFormatError
from mpcmerge.road import Lane, Road
from mpcmerge.types import LaneRole

__all__ = ["EXTENT_PERCENTILE", "lane_extents", "lane_medians", "lane_roles", "merge_targets", "strip_road"]

EXTENT_PERCENTILE = 0.5
"""A lane that is not mainline spans the stations of its samples from this percentile to 100 minus it."""


def lane_roles(tracks: pd.DataFrame) -> dict[int, LaneRole]:
    """Each lane's role: that of its first sample in the table."""
    lanes = tracks["lane"].to_numpy()
    ids, first = np.unique(lanes, return_index=True)
    roles = tracks["lane_role"].to_numpy()
    return {int(k): LaneRole(roles[i]) for k, i in zip(ids, first, strict=True)}


def lane_medians(tracks: pd.DataFrame) -> dict[int, float]:
    """Each lane's median ``d_m`` over its samples."""
    lanes = tracks["lane"].to_numpy()
    d = tracks["d_m"].to_numpy(dtype=float)
    return {int(k): float(np.median(d[lanes == k])) for k in np.unique(lanes)}


def lane_extents(tracks: pd.DataFrame, roles: Mapping[int, LaneRole]) -> dict[int, tuple[float, float]]:
    """Each lane's first and last station [m]: the section's for mainline lanes, its samples' otherwise."""
    s = tracks["s_m"].to_numpy(dtype=float)
    lanes = tracks["lane"].to_numpy()
    section = (float(np.min(s)), float(np.max(s)))
    out: dict[int, tuple[float, float]] = {}
    for lane, role in roles.items():
        if role is LaneRole.MAINLINE:
            out[lane] = section
            continue
        own = s[lanes == lane]
        if len(own) == 0:
            continue
        lo, hi = np.percentile(own, [EXTENT_PERCENTILE, 100.0 - EXTENT_PERCENTILE])
        out[lane] = (float(lo), float(hi))
    return out


def merge_targets(
    tracks: pd.DataFrame, lanes: Sequence[int], into: Mapping[int, Collection[int]] | None = None
) -> dict[int, int | None]:
    """Where the traffic of each lane goes: the lane its vehicles change into most, or ``None``.

    A vehicle leaves a lane by a change into another lane (the next sample of the same vehicle in
    another lane) or by leaving the section in it (its last sample). A lane merges into the lane most
    of its leaving vehicles change into (among ``into[lane]`` where given), unless more of them leave
    the section in it.
    """
    ordered = tracks.sort_values(["vehicle_id", "t_s"], kind="stable")
    vid = ordered["vehicle_id"].to_numpy()
    lane = ordered["lane"].to_numpy()
    nxt_vid = np.r_[vid[1:], -1]
    nxt_lane = np.r_[lane[1:], -1]
    same = nxt_vid == vid
    out: dict[int, int | None] = {}
    for k in lanes:
        here = lane == k
        changed = here & same & (nxt_lane != k)
        if into is not None and k in into:
            changed &= np.isin(nxt_lane, list(into[k]))
        changes = pd.Series(nxt_lane[changed])
        stays = int(np.sum(here & ~same))
        if changes.empty:
            out[k] = None
            continue
        counts = changes.value_counts()
        target, n = int(counts.index[0]), int(counts.iloc[0])
        out[k] = target if n >= stays else None
    return out


def strip_road(
    strips: Mapping[int, tuple[float, float]],
    extents: Mapping[int, tuple[float, float]],
    roles: Mapping[int, LaneRole],
    merges_into: Mapping[int, int | None],
    *,
    speed_limit_mps: float,
    source: str,
) -> Road:
    """A road of straight strips: ``strips[lane] = (right_d, left_d)``, ``extents[lane] = (start, end)``.

    Lanes missing from ``strips`` or ``extents`` are left out (and so is a ``merges_into`` naming
    one); the message of a strip the road refuses names the source.

    Raises
    ------
    DataFormatError
        If no lane has both a strip and an extent, or a strip or extent is degenerate (the lane's
        boundaries cross, or it ends before it starts): the data do not describe a road.
    """
    lanes = [k for k in sorted(strips) if k in extents]
    if not lanes:
        raise DataFormatError(
            f"{source}: no lane with both a lateral extent and stations; cannot build a road"
        )
    built = []
    try:
        for k in lanes:
            (right, left), (start, end) = strips[k], extents[k]
            target = merges_into.get(k)
            built.append(
                Lane(
                    lane_id=int(k),
                    role=roles.get(k, LaneRole.MAINLINE),
                    s_knots=np.array([start, end]),
                    right_d=np.array([right, right]),
                    left_d=np.array([left, left]),
                    speed_limit_mps=speed_limit_mps,
                    merges_into=target if target in lanes and target != k else None,
                )
            )
        return Road(tuple(built), source=source)
    except ConfigError as exc:
        raise DataFormatError(f"{source}: the lanes do not form a road: {exc}") from exc
