"""Which lanelets of a road map are the mainline, the acceleration lane and the ramps, and the reference.

A pure function of the lanelet graph (:class:`LaneletInfo`: successors, predecessors, neighbours in
the same direction, types, the first and last centre-line points), so it is tested without
``commonroad-io``; :func:`mpcmerge.data.readers.commonroad.read_commonroad` feeds it the lanelet
network of a scenario.

The rules (:func:`infer_layout`):

1. **Types first.** A lanelet whose CommonRoad ``laneletType`` is ``accessRamp`` or ``exitRamp`` is a
   ramp, whatever its neighbours.
2. **The road.** The other lanelets with a neighbour in the same direction (left or right) form the
   road's cross-sections; a lanelet with no neighbour is *isolated*.
3. **Through lanes.** A road lanelet is a *through* lanelet when it can be reached from the road's
   entry and can reach the road's exit along successors of road lanelets. The entry is the set of
   road lanelets without a predecessor whose first point lies within :data:`END_TOLERANCE_M` of the
   most upstream first point (along the road's mean direction); the exit likewise at the other end.
   A lane fed by a ramp has a predecessor (the ramp), so it is not an entry.
4. **The acceleration lane** is a road lanelet that is not through and whose left neighbour is the
   rightmost through lanelet of its cross-section (it begins or ends within the section: an
   auxiliary lane from an on-ramp, which may continue to an off-ramp).
5. **Ramps** are isolated lanelets connected to the road through successors or predecessors
   (possibly through other isolated lanelets): on-ramps that feed the road and off-ramps it feeds.
6. Every other lanelet is **mainline** (a lane that ends on the left, an unconnected single lane).
7. **The reference line** is the chain of the rightmost through lanelets from the entry to the exit,
   following successors.

Without any road lanelet (a one-lane map), every lanelet is mainline and the reference is the
longest chain of successors.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

import numpy as np

from mpcmerge.types import LaneRole

__all__ = ["END_TOLERANCE_M", "LaneletInfo", "LaneletLayout", "infer_layout"]

END_TOLERANCE_M = 30.0
"""How far (along the road) a lanelet's first (last) point may lie from the most upstream
(downstream) one for the lanelet to count as an entry (exit) of the road [m]."""

_RAMP_TYPES = frozenset({"accessRamp", "exitRamp"})


@dataclass(frozen=True)
class LaneletInfo:
    """What the inference needs of one lanelet."""

    lanelet_id: int
    """Its id."""
    predecessors: tuple[int, ...]
    """Ids of its predecessors."""
    successors: tuple[int, ...]
    """Ids of its successors."""
    left: int | None
    """Its left neighbour in the same direction (``None``: none, or one driven the other way)."""
    right: int | None
    """Its right neighbour in the same direction."""
    types: frozenset[str]
    """Its CommonRoad ``laneletType`` values (``"mainCarriageWay"``, ``"accessRamp"``, …)."""
    start_xy: tuple[float, float]
    """First point of its centre line [m]."""
    end_xy: tuple[float, float]
    """Last point of its centre line [m]."""
    length_m: float
    """Length of its centre line [m]."""


@dataclass(frozen=True)
class LaneletLayout:
    """The roles and the reference line found in a lanelet network."""

    roles: dict[int, LaneRole]
    """Every lanelet's role."""
    reference: tuple[int, ...]
    """The lanelets whose centre lines, joined in this order, are the reference line of ``s``, ``d``."""
    why: dict[int, str] = field(default_factory=dict)
    """How each lanelet's role was decided (for the reader's report)."""

    def describe(self) -> str:
        """A few lines for the user: the lanelets of each role and the reference chain."""
        lines = []
        for role in LaneRole:
            ids = sorted(k for k, r in self.roles.items() if r is role)
            if ids:
                lines.append(f"  {role.value:<12} lanelets {', '.join(map(str, ids))}")
        lines.append(f"  reference    lanelets {' -> '.join(map(str, self.reference)) or '(none)'}")
        return "\n".join(lines)


def _reach(starts: Iterable[int], links: Mapping[int, tuple[int, ...]], allowed: set[int]) -> set[int]:
    """Lanelets reachable from ``starts`` along ``links`` without leaving ``allowed``."""
    seen: set[int] = set()
    todo = [s for s in starts if s in allowed]
    while todo:
        k = todo.pop()
        if k in seen:
            continue
        seen.add(k)
        todo.extend(n for n in links.get(k, ()) if n in allowed and n not in seen)
    return seen


def _longest_chain(lanelets: Mapping[int, LaneletInfo], among: set[int]) -> tuple[int, ...]:
    """The longest path along successors within ``among`` (by centre-line length)."""
    best: dict[int, tuple[float, tuple[int, ...]]] = {}

    def walk(k: int, stack: frozenset[int]) -> tuple[float, tuple[int, ...]]:
        if k in best:
            return best[k]
        nxt = [n for n in lanelets[k].successors if n in among and n not in stack]
        tails = [walk(n, stack | {n}) for n in nxt]
        length, tail = max(tails, key=lambda x: x[0]) if tails else (0.0, ())
        best[k] = (lanelets[k].length_m + length, (k, *tail))
        return best[k]

    heads = [k for k in sorted(among) if not any(p in among for p in lanelets[k].predecessors)] or sorted(
        among
    )
    chains = [walk(k, frozenset({k})) for k in heads]
    return max(chains, key=lambda x: x[0])[1] if chains else ()


def infer_layout(lanelets: Mapping[int, LaneletInfo]) -> LaneletLayout:
    """Roles of every lanelet and the reference chain (module docstring).

    Parameters
    ----------
    lanelets
        Every lanelet of the network by id.

    Returns
    -------
    LaneletLayout
        Roles, reference chain and how each role was decided.
    """
    roles: dict[int, LaneRole] = {}
    why: dict[int, str] = {}
    typed_ramps = {k for k, ln in lanelets.items() if ln.types & _RAMP_TYPES}
    for k in typed_ramps:
        roles[k], why[k] = LaneRole.RAMP, "laneletType"
    untyped = set(lanelets) - typed_ramps

    def neighbour(k: int | None) -> int | None:
        return k if k is not None and k in untyped else None

    road = {
        k
        for k in untyped
        if neighbour(lanelets[k].left) is not None or neighbour(lanelets[k].right) is not None
    }
    if not road:  # one lane: the longest chain is the mainline and the reference
        for k in untyped:
            roles[k], why[k] = LaneRole.MAINLINE, "one-lane map"
        return LaneletLayout(roles=roles, reference=_longest_chain(lanelets, untyped), why=why)
    # the road's mean direction, and where along it each road lanelet starts and ends
    heading = np.zeros(2)
    for k in road:
        step = np.subtract(lanelets[k].end_xy, lanelets[k].start_xy)
        norm = float(np.hypot(*step))
        if norm > 0:
            heading += step / norm
    heading /= max(float(np.hypot(*heading)), 1e-12)
    start = {k: float(np.dot(lanelets[k].start_xy, heading)) for k in road}
    end = {k: float(np.dot(lanelets[k].end_xy, heading)) for k in road}
    first, last = min(start.values()), max(end.values())
    entry = [k for k in road if not lanelets[k].predecessors and start[k] <= first + END_TOLERANCE_M]
    exit_ = [k for k in road if not lanelets[k].successors and end[k] >= last - END_TOLERANCE_M]
    successors = {k: lanelets[k].successors for k in road}
    predecessors = {k: lanelets[k].predecessors for k in road}
    through = _reach(entry, successors, road) & _reach(exit_, predecessors, road)
    rightmost = {k for k in through if neighbour(lanelets[k].right) not in through}
    for k in road:
        if k in through:
            roles[k], why[k] = LaneRole.MAINLINE, "through lane"
        elif lanelets[k].left in rightmost:
            roles[k], why[k] = LaneRole.ACCELERATION, "beside the rightmost through lane, not through"
        else:
            roles[k], why[k] = LaneRole.MAINLINE, "road lane, not through"
    # ramps: isolated lanelets connected to the road (through other isolated ones, possibly)
    isolated = untyped - road
    links = {k: tuple(lanelets[k].successors) + tuple(lanelets[k].predecessors) for k in lanelets}
    touching = {k for k in isolated if any(n in road or n in typed_ramps for n in links[k])}
    ramps = _reach(touching, links, isolated)
    for k in isolated:
        if k in ramps:
            roles[k], why[k] = LaneRole.RAMP, "no neighbour, feeds or leaves the road"
        else:
            roles[k], why[k] = LaneRole.MAINLINE, "no neighbour, not connected to the road"
    return LaneletLayout(roles=roles, reference=_reference_chain(lanelets, entry, rightmost), why=why)


def _reference_chain(
    lanelets: Mapping[int, LaneletInfo], entry: list[int], rightmost: set[int]
) -> tuple[int, ...]:
    """The rightmost through lanelets from the entry on, along successors."""
    heads = sorted(k for k in entry if k in rightmost)
    if not heads:
        return ()
    chain = [heads[0]]
    seen = {heads[0]}
    while True:
        nxt = [n for n in lanelets[chain[-1]].successors if n in rightmost and n not in seen]
        if not nxt:
            return tuple(chain)
        chain.append(min(nxt))
        seen.add(chain[-1])
