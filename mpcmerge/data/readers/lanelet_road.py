"""The road of a CommonRoad lanelet network, in the frame of its reference line (private).

:func:`commonroad_road` joins lanelets into lanes and projects their bounds onto the reference line
(the centre lines of the reference lanelets, joined: :func:`reference_polyline`, :func:`project`);
:mod:`mpcmerge.data.readers.commonroad` reads the scenario and uses both for its tracks too.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from mpcmerge.data.readers.lanelets import LaneletInfo, LaneletLayout
from mpcmerge.exceptions import DataFormatError
from mpcmerge.road import Lane, Road
from mpcmerge.types import LaneRole

__all__ = [
    "MIN_LANE_WIDTH_M",
    "OFF_NETWORK_LANE",
    "commonroad_road",
    "off_network_lane",
    "project",
    "reference_polyline",
]

_CHUNK = 1024


def reference_polyline(network: Any, lanelet_ids: Sequence[int], source: str) -> np.ndarray:
    """Join the centre lines of the given lanelets, in order, into one polyline (k x 2)."""
    pieces: list[np.ndarray] = []
    for lid in lanelet_ids:
        lanelet = network.find_lanelet_by_id(int(lid))
        if lanelet is None:
            raise DataFormatError(f"{source}: reference lanelet {lid} is not in the lanelet network")
        pts = np.asarray(lanelet.center_vertices, dtype="float64")
        if pieces and np.allclose(pieces[-1][-1], pts[0]):
            pts = pts[1:]
        pieces.append(pts)
    line = np.vstack(pieces)
    keep = np.ones(len(line), dtype=bool)
    keep[1:] = np.linalg.norm(np.diff(line, axis=0), axis=1) > 1e-9
    line = line[keep]
    if len(line) < 2:
        raise DataFormatError(f"{source}: the reference lanelets {list(lanelet_ids)} give no centre line")
    return line


def project(points: np.ndarray, line: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Project points onto a polyline: arc length s, signed offset d (positive left), tangent angle."""
    a, b = line[:-1], line[1:]
    seg = b - a
    seg_len = np.linalg.norm(seg, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    heading = np.arctan2(seg[:, 1], seg[:, 0])
    s = np.empty(len(points))
    d = np.empty(len(points))
    phi = np.empty(len(points))
    last = len(seg) - 1
    for lo in range(0, len(points), _CHUNK):
        p = points[lo : lo + _CHUNK]
        rel = p[:, None, :] - a[None, :, :]
        u = np.einsum("nkj,kj->nk", rel, seg) / seg_len**2
        # extend the first and last segments beyond the ends of the line
        u_clip = np.clip(u, 0.0, 1.0)
        u_clip[:, 0] = np.minimum(u[:, 0], 1.0)
        u_clip[:, last] = np.maximum(u[:, last], 0.0) if last > 0 else u[:, last]
        foot = a[None, :, :] + u_clip[..., None] * seg[None, :, :]
        dist = np.linalg.norm(p[:, None, :] - foot, axis=2)
        k = np.argmin(dist, axis=1)
        rows = np.arange(len(p))
        s[lo : lo + _CHUNK] = cum[k] + u_clip[rows, k] * seg_len[k]
        cross = seg[k, 0] * rel[rows, k, 1] - seg[k, 1] * rel[rows, k, 0]
        d[lo : lo + _CHUNK] = cross / seg_len[k]
        phi[lo : lo + _CHUNK] = heading[k]
    return s, d, phi


def _lane_chains(infos: Mapping[int, LaneletInfo], roles: Mapping[int, LaneRole]) -> list[list[int]]:
    """The lanelets joined into lanes: each chain in driving order (:func:`commonroad_road`)."""

    def joins(a: int, b: int) -> bool:
        if b not in infos or infos[a].successors != (b,) or infos[b].predecessors != (a,):
            return False
        ra, rb = roles.get(a, LaneRole.MAINLINE), roles.get(b, LaneRole.MAINLINE)
        return ra is rb or (ra is LaneRole.RAMP and rb is LaneRole.ACCELERATION)

    nxt = {
        a: infos[a].successors[0] for a in infos if infos[a].successors and joins(a, infos[a].successors[0])
    }
    has_prev = set(nxt.values())
    chains: list[list[int]] = []
    seen: set[int] = set()

    def walk(head: int) -> None:
        chain = [head]
        seen.add(head)
        while chain[-1] in nxt and nxt[chain[-1]] not in seen:
            chain.append(nxt[chain[-1]])
            seen.add(chain[-1])
        chains.append(chain)

    for head in sorted(infos):
        if head not in has_prev and head not in seen:
            walk(head)
    for k in sorted(set(infos) - seen):  # a circle of lanelets: one lane from its smallest id
        if k not in seen:
            walk(k)
    return chains


def _increasing(s: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The points of a projected bound along which ``s`` strictly increases (the others dropped)."""
    keep = []
    last = -math.inf
    for i, x in enumerate(s):
        if x > last + 1e-6:
            keep.append(i)
            last = x
    return s[keep], d[keep]


OFF_NETWORK_LANE = -1
"""The ``lane`` of a sample off the lanelet network, unless a lane has that id (then
:func:`off_network_lane`). ``lanelet_roles`` gives such samples a role under the key ``-1``."""


def off_network_lane(lane_ids: Iterable[int]) -> int:
    """:data:`OFF_NETWORK_LANE`, or one less than the smallest lane id when a lane is numbered ``-1``."""
    ids = set(lane_ids)
    return OFF_NETWORK_LANE if OFF_NETWORK_LANE not in ids else min(ids) - 1


MIN_LANE_WIDTH_M = 0.01
"""Knots of a lane narrower than this (the point of a taper) are left out of the road's lane."""


def commonroad_road(
    network: Any, layout: LaneletLayout, infos: Mapping[int, LaneletInfo], source: str
) -> tuple[Road | None, dict[int, int], list[str]]:
    """The road of a lanelet network: the road, the lane of every lanelet, and what was left out.

    ``infos`` are the lanelets (:func:`_lanelet_infos`), ``layout`` their roles and reference chain.

    **Lanes.** Lanelets are joined along successors into lanes: a lanelet and its successor are one
    lane when each is the other's only successor and predecessor and they have the same role (an
    on-ramp joins the acceleration lane it feeds). A lane's id is the id of its first lanelet; its
    role is its last lanelet's. **Geometry.** The left and right bounds of its lanelets, joined, are
    projected onto the reference line (as the vehicles are); the knots are the stations of both
    bounds' points where both exist, each bound interpolated at the other's; points along which the
    station does not increase (a lanelet driven the other way, a bound that turns back) are
    dropped, and so are knots narrower than :data:`MIN_LANE_WIDTH_M` (the point of a taper). A lane
    with fewer than two knots left is not in the road (named in the returned notes). **Merges.** An
    acceleration lane merges into the lane of its last lanelet's left neighbour, and so does a lane
    whose last lanelet has no successor while that neighbour has one (a lane drop; at the network's
    end no lane merges). **Speed limit:** the road's default
    (CommonRoad keeps limits as traffic signs, which are not read).
    """
    chains = _lane_chains(infos, layout.roles)
    lane_of = {k: chain[0] for chain in chains for k in chain}
    line = reference_polyline(network, layout.reference, source) if layout.reference else None
    lanes: list[Lane] = []
    notes: list[str] = []
    for chain in chains:
        bounds = []
        for side in ("right", "left"):
            pts = np.vstack(
                [np.asarray(getattr(network.find_lanelet_by_id(k), f"{side}_vertices")) for k in chain]
            )
            if line is None:
                sb, db = pts[:, 0].astype(float), pts[:, 1].astype(float)
            else:
                sb, db, _ = project(pts.astype(float), line)
            bounds.append(_increasing(sb, db))
        (sr, dr), (sl, dl) = bounds
        lo, hi = max(sr[0], sl[0]), min(sr[-1], sl[-1])
        knots = np.unique(np.r_[sr, sl])
        knots = knots[(knots >= lo) & (knots <= hi)]
        right, left = np.interp(knots, sr, dr), np.interp(knots, sl, dl)
        ok = left - right >= MIN_LANE_WIDTH_M
        knots, right, left = knots[ok], right[ok], left[ok]
        if len(knots) < 2:
            notes.append(
                f"lanelets {' -> '.join(map(str, chain))}: no stretch along the reference line with "
                "both bounds (driven the other way, or across the road); not in the road"
            )
            continue
        last = infos[chain[-1]]
        role = layout.roles.get(chain[-1], LaneRole.MAINLINE)
        merges = None
        beside = infos.get(last.left) if last.left is not None else None
        # an acceleration lane merges left; so does a lane that ends while the lane on its left goes
        # on (a lane drop; at the network's end every lane ends and none merges)
        if beside is not None and (
            role is LaneRole.ACCELERATION or (not last.successors and beside.successors)
        ):
            merges = lane_of.get(beside.lanelet_id)
        lanes.append(
            Lane(
                lane_id=chain[0],
                role=role,
                s_knots=knots,
                right_d=right,
                left_d=left,
                merges_into=merges,
            )
        )
    if not lanes:
        return (
            None,
            lane_of,
            [*notes, "no lane of the lanelet network lies along the reference line: no road"],
        )
    ids = {ln.lane_id for ln in lanes}
    lanes = [
        ln
        if ln.merges_into is None or ln.merges_into in ids
        else Lane(ln.lane_id, ln.role, ln.s_knots, ln.right_d, ln.left_d, ln.speed_limit_mps, None)
        for ln in lanes
    ]
    return Road(tuple(lanes), source=source), lane_of, notes
