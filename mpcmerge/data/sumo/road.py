"""The road of a SUMO network: its lanes in the main road's frame, read from the ``.net.xml`` with sumolib.

Each SUMO lane (internal junction lanes left out) belongs to one road lane by the site's lane table
(SUMO lane id → lane number and role, :func:`~mpcmerge.data.sumo.runner.lane_table`): the SUMO lanes
of one number, edge after edge, make one :class:`~mpcmerge.road.Lane`. Its boundaries are each SUMO
lane's shape offset by half its width to either side (perpendicular to the shape, so a ramp that
joins at an angle converges exactly), expressed in the main road's frame (``s = x``,
``d = y − origin_y_m``, the frame of the site's tracks) and sampled at the union of their points.
A road lane's role is its last SUMO lane's (the ramp and acceleration lane of the default site are
one lane, an acceleration lane); a road lane whose last SUMO lane has no outgoing connection ends
there and merges into the road lane of the SUMO lane on its left, if that one goes on.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from mpcmerge.exceptions import ConfigError, DataFormatError
from mpcmerge.road import Lane, Road
from mpcmerge.types import LaneRole

__all__ = ["road_from_net"]


MAX_COORDINATE_M = 1e7
"""Lane shape coordinates and widths beyond this magnitude are refused: no road is that large (and
their squares overflow)."""


def _boundaries(shape: list[tuple[float, float]], width: float) -> tuple[np.ndarray, np.ndarray]:
    """The right and left boundary points (x, y) of a lane's centre-line shape."""
    pts = np.asarray(shape, dtype=float)
    seg = np.diff(pts, axis=0)
    norm = np.linalg.norm(seg, axis=1, keepdims=True)
    unit = seg / np.where(norm > 0, norm, 1.0)
    # each point's direction: the mean of its segments' (the ends: their one segment)
    direc = np.vstack([unit[:1], unit[:-1] + unit[1:], unit[-1:]])
    direc /= np.maximum(np.linalg.norm(direc, axis=1, keepdims=True), 1e-12)
    left_normal = np.stack([-direc[:, 1], direc[:, 0]], axis=1)
    half = 0.5 * width
    return pts - half * left_normal, pts + half * left_normal


def _check_xml(path: Path) -> None:
    """Refuse a file that is not well-formed XML with a ``<net>`` root, naming where it breaks.

    (sumolib would leave the file open on such a file.)
    """
    import xml.etree.ElementTree as ET

    try:
        for _, elem in ET.iterparse(path, events=("start",)):
            if elem.tag != "net":
                raise DataFormatError(
                    f"{path}: not a SUMO network (its root element is <{elem.tag}>, not <net>)"
                )
            break
        for _ in ET.iterparse(path):
            pass
    except ET.ParseError as exc:
        line, col = exc.position
        raise DataFormatError(
            f"{path}: not a readable SUMO network (XML breaks at line {line}, column {col}: {exc})"
        ) from exc
    except (LookupError, ValueError) as exc:  # an encoding the XML declaration names that is not one
        raise DataFormatError(f"{path}: not a readable SUMO network ({exc})") from exc
    except OSError as exc:
        raise DataFormatError(f"{path}: cannot read the SUMO network ({exc.strerror or exc})") from exc


def road_from_net(
    net_path: str | Path,
    lanes: Mapping[str, tuple[int, LaneRole]],
    *,
    origin_y_m: float,
) -> Road:
    """The :class:`~mpcmerge.road.Road` of a SUMO network (module docstring).

    Parameters
    ----------
    net_path
        The ``.net.xml`` file.
    lanes
        SUMO lane id → (lane number, role); every non-internal lane of the network must be in it.
    origin_y_m
        Global y of ``d = 0`` (the main road runs along global x).

    Raises
    ------
    DataFormatError
        Naming the file: not a readable SUMO network, a lane that the lane table does not define,
        or lanes that make no valid road (the lane and the field named).
    """
    path = Path(net_path)
    try:
        import sumolib
    except ImportError as exc:  # a core dependency; a broken install says so
        raise DataFormatError(f"{path}: reading a SUMO network needs sumolib (pip install sumolib)") from exc
    if not path.is_file():
        raise DataFormatError(f"{path}: no such SUMO network file")
    _check_xml(path)
    try:
        with warnings.catch_warnings():
            # readNet probes for gzip with gzip.open(path) and drops the probe unclosed when the file
            # is plain XML; CPython closes it at once (a ResourceWarning, not a leak)
            warnings.simplefilter("ignore", ResourceWarning)
            net = sumolib.net.readNet(str(path), withInternal=False)
    except Exception as exc:
        raise DataFormatError(f"{path}: not a readable SUMO network ({type(exc).__name__}: {exc})") from exc
    groups: dict[int, list[Any]] = {}
    for edge in net.getEdges(withInternal=False):
        for lane in edge.getLanes():
            lid = lane.getID()
            if lid not in lanes:
                raise DataFormatError(
                    f"{path}: <lane id={lid!r}> is not in the site's lane table "
                    f"(lanes {sorted(lanes)[:6]} ...)"
                )
            shape = lane.getShape()
            arr = np.asarray(shape, dtype=float)
            if len(shape) < 2 or not np.all(np.isfinite(arr)) or np.abs(arr).max() > MAX_COORDINATE_M:
                raise DataFormatError(f"{path}: <lane id={lid!r}> has no usable shape ({shape!r})")
            groups.setdefault(int(lanes[lid][0]), []).append(lane)
    if not groups:
        raise DataFormatError(f"{path}: the network has no lane")
    built = []
    for number, members in sorted(groups.items()):
        members.sort(key=lambda ln: float(np.mean([p[0] for p in ln.getShape()])))
        rights, lefts = [], []
        for ln in members:
            shape = ln.getShape()  # checked above
            width = float(ln.getWidth())
            if not (math.isfinite(width) and 0 < width <= MAX_COORDINATE_M):
                raise DataFormatError(
                    f"{path}: <lane id={ln.getID()!r}> has width {width!r}; not a lane width"
                )
            r, left = _boundaries(shape, width)
            rights.append(r)
            lefts.append(left)
        right_pts, left_pts = np.vstack(rights), np.vstack(lefts)
        knots = np.unique(np.concatenate([right_pts[:, 0], left_pts[:, 0]]))
        order_r, order_l = (
            np.argsort(right_pts[:, 0], kind="stable"),
            np.argsort(left_pts[:, 0], kind="stable"),
        )
        right_d = np.interp(knots, right_pts[order_r, 0], right_pts[order_r, 1]) - origin_y_m
        left_d = np.interp(knots, left_pts[order_l, 0], left_pts[order_l, 1]) - origin_y_m
        last = members[-1]
        merges_into = None
        if not last.getOutgoing():
            edge_lanes = last.getEdge().getLanes()
            k = last.getIndex()
            # the lane on its left goes on (at the network's end none does: no merge there)
            if k + 1 < len(edge_lanes) and edge_lanes[k + 1].getOutgoing():
                merges_into = int(lanes[edge_lanes[k + 1].getID()][0])
        try:
            built.append(
                Lane(
                    lane_id=number,
                    role=lanes[last.getID()][1],
                    s_knots=knots,
                    right_d=right_d,
                    left_d=left_d,
                    speed_limit_mps=float(last.getSpeed()),
                    merges_into=merges_into,
                )
            )
        except ConfigError as exc:
            raise DataFormatError(f"{path}: {exc}") from exc
    try:
        return Road(tuple(built), source=str(path.name))
    except ConfigError as exc:
        raise DataFormatError(f"{path}: {exc}") from exc
