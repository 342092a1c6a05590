"""Reader for CommonRoad scenarios (XML, format version 2020a) via ``commonroad-io``.

``commonroad-io`` is an optional dependency (the ``commonroad`` extra); it is imported only when
:func:`read_commonroad` is called.
"""

from __future__ import annotations

import math
import os
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from mpcmerge.data.readers._common import (
    MAX_ID,
    _check_text,
    _guard,
    _map_roles,
    _run_starts,
    _time_derivative,
)
from mpcmerge.data.readers.lanelet_road import (
    OFF_NETWORK_LANE,
    commonroad_road,
    off_network_lane,
    project,
    reference_polyline,
)
from mpcmerge.data.readers.lanelets import LaneletInfo, LaneletLayout, infer_layout
from mpcmerge.data.readers.recordings import Scene, join_recording, lanes_key, recordings
from mpcmerge.data.schema import validate_tracks
from mpcmerge.exceptions import ConfigError, DataFormatError
from mpcmerge.road import Road
from mpcmerge.types import LaneRole

__all__ = [
    "FOLDER_GAP_S",
    "FOLDER_ID_STRIDE",
    "MAX_ORIENTATION_RAD",
    "OFF_NETWORK_LANE",
    "CommonRoadRead",
    "commonroad_road",
    "off_network_lane",
    "read_commonroad",
    "read_commonroad_with_layout",
    "read_commonroad_with_road",
]

_INSTALL_HINT = "pip install 'mpcmerge[commonroad]'"
_CHUNK = 1024
FOLDER_ID_STRIDE = 1_000_000
"""Scenarios of a folder: the obstacle ids of the i-th file (sorted by name) get ``i`` times this."""
FOLDER_GAP_S = 60.0
"""Scenarios of a folder are laid end to end in time, this far apart [s] (no vehicle of one is a
neighbour of a vehicle of another)."""
MAX_ORIENTATION_RAD = 1000.0
"""Orientations (exact values and interval bounds) beyond this magnitude are refused before
``commonroad-io`` reads the file: it brings angles into range by adding 2π in a loop, which never ends
for an infinite or a very large value (``_precheck``)."""


def _import_reader() -> Any:
    try:
        from commonroad.common.file_reader import CommonRoadFileReader
    except ImportError as exc:
        raise ImportError(
            f"read_commonroad needs the optional dependency commonroad-io: {_INSTALL_HINT}"
        ) from exc
    return CommonRoadFileReader


def _precheck(path: Path, source: str) -> None:
    """Refuse what ``commonroad-io`` would never finish reading (before it reads the file).

    It brings an angle into range by adding 2π in a loop (endless for an infinite or a huge
    ``<orientation>``), and places a traffic sign or light without a position by walking to the
    outermost neighbour in the same direction (endless where neighbours form a circle).
    """
    count = 0
    neighbour: dict[str, dict[str, str]] = {"adjacentLeft": {}, "adjacentRight": {}}
    try:
        for _, elem in ET.iterparse(path, events=("end",)):
            if elem.tag == "lanelet":
                for side, table in neighbour.items():
                    node = elem.find(side)
                    if node is not None and node.get("drivingDir") == "same":
                        table[str(elem.get("id"))] = str(node.get("ref"))
            if elem.tag != "orientation":
                continue
            count += 1
            for node in elem.iter():
                text = (node.text or "").strip()
                try:
                    value = float(text)  # as commonroad-io reads it
                except ValueError:
                    continue  # not a number: commonroad-io reports it
                if not abs(value) <= MAX_ORIENTATION_RAD:
                    raise DataFormatError(
                        f"{source}: <orientation> number {count} (in file order): {text!r} is not an angle "
                        f"within ±{MAX_ORIENTATION_RAD:g} rad"
                    )
    except ET.ParseError as exc:
        raise DataFormatError(f"{source}: not a readable CommonRoad XML scenario ({exc})") from exc
    for side, table in neighbour.items():
        circle = _circle(table)
        if circle:
            raise DataFormatError(
                f"{source}: lanelets {circle} are each other's {side} neighbours in a circle "
                "(drivingDir 'same'); a lanelet's neighbours lead to the edge of the road"
            )


def _circle(successor: dict[str, str]) -> list[str]:
    """A circle of the map ``successor`` (each key has at most one successor), or ``[]``."""
    done: set[str] = set()
    for start in successor:
        path: list[str] = []
        on_path: set[str] = set()
        k: str | None = start
        while k is not None and k not in done:
            if k in on_path:
                return path[path.index(k) :]
            path.append(k)
            on_path.add(k)
            k = successor.get(k)
        done.update(path)
    return []


@np.errstate(all="ignore")  # coordinates too large overflow to inf: refused below
def _lanelet_infos(network: Any, source: str) -> dict[int, LaneletInfo]:
    """The lanelet graph of a CommonRoad lanelet network (:class:`LaneletInfo` per lanelet)."""
    out: dict[int, LaneletInfo] = {}
    for ln in network.lanelets:
        if abs(int(ln.lanelet_id)) > MAX_ID:
            raise DataFormatError(
                f"{source}: lanelet id {ln.lanelet_id} is too large (at most 2**53 in magnitude)"
            )
        for side in ("left", "center", "right"):
            vertices = np.asarray(getattr(ln, f"{side}_vertices"), dtype="float64")
            if vertices.ndim != 2 or vertices.shape[0] < 2 or vertices.shape[1] != 2:
                raise DataFormatError(
                    f"{source}: lanelet {ln.lanelet_id}: its {side} bound has {vertices.shape[0]} point(s); "
                    "a lanelet bound needs at least two (x, y) points"
                )
            if not np.isfinite(vertices).all():
                k = int(np.flatnonzero(~np.isfinite(vertices).all(axis=1))[0])
                raise DataFormatError(
                    f"{source}: lanelet {ln.lanelet_id}: point {k} of its {side} bound "
                    f"{vertices[k].tolist()} is not a finite (x, y)"
                )
        centre = np.asarray(ln.center_vertices, dtype="float64")
        length = float(np.linalg.norm(np.diff(centre, axis=0), axis=1).sum())
        if not math.isfinite(length):
            raise DataFormatError(
                f"{source}: lanelet {ln.lanelet_id}: the length of its centre line overflows (coordinates "
                f"up to {np.abs(centre).max():.3g} m)"
            )
        types = frozenset(getattr(x, "value", str(x)) for x in (getattr(ln, "lanelet_type", None) or ()))
        out[int(ln.lanelet_id)] = LaneletInfo(
            lanelet_id=int(ln.lanelet_id),
            predecessors=tuple(int(k) for k in (ln.predecessor or ())),
            successors=tuple(int(k) for k in (ln.successor or ())),
            left=int(ln.adj_left) if ln.adj_left is not None and ln.adj_left_same_direction else None,
            right=int(ln.adj_right) if ln.adj_right is not None and ln.adj_right_same_direction else None,
            types=types,
            start_xy=(float(centre[0, 0]), float(centre[0, 1])),
            end_xy=(float(centre[-1, 0]), float(centre[-1, 1])),
            length_m=length,
        )
    return out


def _shape_size(shape: Any, oid: int, source: str) -> tuple[float, float, float]:
    """(length, width, origin shift along the heading) of an obstacle shape."""
    if hasattr(shape, "length") and hasattr(shape, "width"):
        return float(shape.length), float(shape.width), float(getattr(shape, "origin_x_shift", 0.0) or 0.0)
    if hasattr(shape, "radius"):
        return 2.0 * float(shape.radius), 2.0 * float(shape.radius), 0.0
    raise DataFormatError(
        f"{source}: dynamic obstacle {oid} has a {type(shape).__name__} shape; only rectangles and "
        "circles have a length and width"
    )


def _exact(value: Any, what: str, oid: int, source: str) -> float:
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise DataFormatError(
            f"{source}: dynamic obstacle {oid}: {what} {value!r} is not an exact number (uncertain "
            "states, given as intervals or shapes, are not supported)"
        ) from None
    if not math.isfinite(out):
        raise DataFormatError(f"{source}: dynamic obstacle {oid}: {what} {value!r} is not a finite number")
    return out


def read_commonroad(
    path: str | os.PathLike[str],
    *,
    lanelet_roles: Mapping[int, LaneRole] | None = None,
    reference_lanelets: Sequence[int] | None = None,
) -> pd.DataFrame:
    """Read the dynamic obstacles of CommonRoad XML scenarios into the canonical track table.

    The lanelet roles and the reference line are found in the lanelet network
    (:func:`~mpcmerge.data.readers.lanelets.infer_layout`); the arguments override them.
    :func:`read_commonroad_with_layout` also returns what was found.

    Parameters
    ----------
    path
        A CommonRoad scenario file in the XML format, version 2020a, or a folder of them (every
        ``*.xml``, in name order: the obstacle ids of the i-th file get ``i`` ×
        :data:`FOLDER_ID_STRIDE`, and the scenarios are laid end to end in time,
        :data:`FOLDER_GAP_S` apart).
    lanelet_roles
        Role of lanelet ids, over the inferred ones (``ramp`` where the ``laneletType`` is
        ``accessRamp`` or ``exitRamp``; otherwise from the topology: through lanes are mainline, the
        lane beside the rightmost through lane that begins or ends within the section is the
        acceleration lane, lanelets without neighbours that feed or leave the road are ramps).
    reference_lanelets
        Ids of lanelets, in driving order, whose centre lines joined form the reference line of
        ``s_m`` and ``d_m``. ``None``: the inferred chain of the rightmost through lanelets. An empty
        sequence: the scenario's x-axis (``s_m = x``, ``d_m = y``, right for straight scenarios laid
        along x, such as those converted from highD).

    Returns
    -------
    pandas.DataFrame
        The canonical track table, validated, sorted by ``(vehicle_id, t_s)``.

    Raises
    ------
    ImportError
        If ``commonroad-io`` is not installed (``pip install 'mpcmerge[commonroad]'``).
    FileNotFoundError
        If ``path`` does not exist.
    DataFormatError
        If the file is not UTF-8 text (unless its XML declaration names another encoding) or not a
        readable CommonRoad XML scenario; if it has no dynamic obstacle, a state that is not exact
        (intervals) or not finite, an orientation beyond :data:`MAX_ORIENTATION_RAD`, a lanelet bound
        that is not finite, a shape without a length and width, or a missing reference lanelet; or if
        the table fails :func:`~mpcmerge.data.schema.validate_tracks`.

    Notes
    -----
    * **Time.** ``t_s = time_step * dt`` with the scenario's ``timeStepSize``. Each obstacle
      contributes its initial state and the states of its trajectory prediction (set-based
      predictions and the 2024 protobuf format are not read).
    * **Position.** The state position is the reference point of the obstacle shape; the reader moves
      it to the shape centre (they differ only for a rectangle with ``origin_x_shift``). ``s_m`` is
      the arc length of the centre's projection on the reference line (the line is extended straight
      beyond both ends) and ``d_m`` the signed distance from it, positive to the left of the line's
      direction.
    * **Speeds.** The velocity vector is ``velocity`` along ``orientation`` (or ``velocity``,
      ``velocity_y`` for point-mass states), projected on the reference tangent at the foot point:
      ``vs_mps`` along it, ``vd_mps`` across it; ``v_mps`` is its magnitude. States without a velocity
      get centred differences of the position; ``a_mps2`` is the state's ``acceleration`` or, where
      absent, the centred difference of ``v_mps``.
    * **Lanes.** ``lane`` is the id of the lanelet that contains the centre (where lanelets overlap,
      the one of the previous sample if it is among them, else the smallest id); ``-1`` off the
      network (role ``mainline`` unless ``lanelet_roles`` maps ``-1``).
    * **Not handled:** static obstacles, leader and follower ids (CommonRoad has none; ``-1``),
      obstacles of polygon shape.
    """
    tracks, _ = read_commonroad_with_layout(
        path, lanelet_roles=lanelet_roles, reference_lanelets=reference_lanelets
    )
    return tracks


def read_commonroad_with_layout(
    path: str | os.PathLike[str],
    *,
    lanelet_roles: Mapping[int, LaneRole] | None = None,
    reference_lanelets: Sequence[int] | None = None,
) -> tuple[pd.DataFrame, dict[str, LaneletLayout]]:
    """:func:`read_commonroad`, and the layout used for each file (roles and reference chain).

    Raises
    ------
    ImportError, FileNotFoundError, DataFormatError
        As :func:`read_commonroad`; a folder without ``*.xml`` files is a ``FileNotFoundError``.
    """
    read = read_commonroad_with_road(path, lanelet_roles=lanelet_roles, reference_lanelets=reference_lanelets)
    return read.tracks, read.layouts


@dataclass(frozen=True)
class CommonRoadRead:
    """What :func:`read_commonroad_with_road` read: tracks, layouts, the road and what it found."""

    tracks: pd.DataFrame
    """The canonical track table (as :func:`read_commonroad`)."""
    layouts: dict[str, LaneletLayout]
    """The lanelet roles and reference chain of every file."""
    road: Road | None
    """The road of the lanelet network (``None``: the files' networks differ, or none gives a lane
    along its reference line)."""
    found: list[str]
    """Lines for the user: recordings read from several files, lanelets left out of the road."""


def read_commonroad_with_road(
    path: str | os.PathLike[str],
    *,
    lanelet_roles: Mapping[int, LaneRole] | None = None,
    reference_lanelets: Sequence[int] | None = None,
) -> CommonRoadRead:
    """:func:`read_commonroad`, with each file's layout, the road of the lanelet network and notes.

    **Files of one recording.** CommonRoad publishes several scenario files (planning-problem
    variants, configurations) cut from one recording: the same lanelet network and the same
    obstacles, under the same ids, possibly over other time windows. Two files are of one recording
    when their roads are equal, their time steps are equal, and an obstacle id of both has a state of
    the later file at a position of the earlier file's obstacle of that id (to 1 µm) at one time
    shift that every obstacle of both files agrees with. Such files are read as one recording: their
    time steps are aligned by that shift, their obstacles keep their ids, and a vehicle's state read
    from both is kept once. Recordings (not files) get :data:`FOLDER_ID_STRIDE` apart ids and are laid
    end to end in time, :data:`FOLDER_GAP_S` apart.

    **The road** (:func:`commonroad_road`): built from every file's lanelet network; a folder whose
    files' roads differ (several maps) has none, and ``found`` says so. **Lanes.** The ``lane``
    column is the road's lane id (the id of the lane's first lanelet), so a vehicle keeps its lane
    across lanelet sections; :data:`OFF_NETWORK_LANE` off the network (one less than the smallest
    lane id when that is not negative... see its docstring).

    Raises
    ------
    ImportError, FileNotFoundError, DataFormatError
        As :func:`read_commonroad`.
    """
    reader_cls = _import_reader()
    root = Path(path)
    if root.is_dir():
        files = sorted(root.glob("*.xml"))
        if not files:
            raise FileNotFoundError(f"{root}: no CommonRoad scenario (*.xml) in this folder")
    elif root.is_file():
        files = [root]
    else:
        raise FileNotFoundError(f"{root}: no such file or folder")
    # bad arguments raise here, not as errors of the files
    if lanelet_roles is not None:
        lanelet_roles = {int(k): LaneRole(v) for k, v in lanelet_roles.items()}
    if reference_lanelets is not None:
        reference_lanelets = [int(k) for k in reference_lanelets]
    scenes: list[Scene] = []
    layouts: dict[str, LaneletLayout] = {}
    found: list[str] = []
    for file in files:
        with _guard(str(file)):
            scene = _read_scenario(reader_cls, file, lanelet_roles, reference_lanelets)
        scenes.append(scene)
        layouts[str(file)] = scene.layout
        found.extend(f"{file}: {note}" for note in scene.notes)
    with _guard(str(root)):
        roads = {lanes_key(sc.road) for sc in scenes}
        first = scenes[0].road
        road = Road(first.lanes, source=str(root)) if len(roads) == 1 and first is not None else None
        if len(roads) > 1:
            found.append(
                f"{root}: the files' lanelet networks give {len(roads)} different roads (several maps): "
                "no road is stored; read the files of one map into a folder of their own for its road"
            )
        groups = recordings(scenes)
        tables = []
        t_offset = 0.0
        for g, members in enumerate(groups):
            table = join_recording([scenes[i] for i in members])
            if len(members) > 1:
                names = ", ".join(scenes[i].path.name for i in members)
                found.append(f"{root}: {names} are one recording (the same obstacles): read once")
            if len(groups) > 1:
                table = table.assign(
                    vehicle_id=table["vehicle_id"] + g * FOLDER_ID_STRIDE, t_s=table["t_s"] + t_offset
                )
                t_offset = float(table["t_s"].max()) + FOLDER_GAP_S
            tables.append(table)
        tracks = tables[0] if len(tables) == 1 else pd.concat(tables, ignore_index=True)
        tracks = validate_tracks(tracks, source=str(root))
    return CommonRoadRead(tracks=tracks, layouts=layouts, road=road, found=found)


@np.errstate(all="ignore")  # numbers too large overflow to inf: refused before the table is built
def _read_scenario(
    reader_cls: Any,
    path: Path,
    lanelet_roles: Mapping[int, LaneRole] | None,
    reference_lanelets: Sequence[int] | None,
) -> Scene:
    """One scenario file: its table, layout and road."""
    source = str(path)
    _check_text(path, source, xml=True)
    _precheck(path, source)
    try:
        scenario, _ = reader_cls(str(path)).open()
    except MemoryError:
        raise
    except Exception as exc:  # lxml and commonroad-io raise a variety of errors on bad files
        raise DataFormatError(f"{source}: not a readable CommonRoad XML scenario ({exc})") from exc
    try:
        dt = float(scenario.dt)
    except (TypeError, ValueError):
        dt = math.nan
    if not (math.isfinite(dt) and dt > 0):
        raise DataFormatError(
            f"{source}: the scenario's timeStepSize {scenario.dt!r} is not a positive number of seconds"
        )
    network = scenario.lanelet_network
    infos = _lanelet_infos(network, source) if network.lanelets else {}
    layout = infer_layout(infos) if infos else LaneletLayout({}, ())
    reference = layout.reference if reference_lanelets is None else tuple(int(k) for k in reference_lanelets)
    overrides = {int(k): LaneRole(v) for k, v in (lanelet_roles or {}).items()}
    layout = LaneletLayout(
        roles={**layout.roles, **overrides},
        reference=reference,
        why={**layout.why, **dict.fromkeys(overrides, "given")},
    )

    vids: list[int] = []
    steps: list[float] = []
    pos: list[tuple[float, float]] = []
    vel: list[tuple[float, float]] = []
    acc: list[float] = []
    sizes: list[tuple[float, float]] = []
    for obstacle in scenario.dynamic_obstacles:
        oid = int(obstacle.obstacle_id)
        if abs(oid) > MAX_ID:
            raise DataFormatError(f"{source}: obstacle id {oid} is too large (at most 2**53 in magnitude)")
        length, width, shift = _shape_size(obstacle.obstacle_shape, oid, source)
        states = [obstacle.initial_state]
        trajectory = getattr(obstacle.prediction, "trajectory", None)
        if trajectory is not None:
            states.extend(trajectory.state_list)
        for st in states:
            xy = np.asarray(st.position, dtype="float64") if np.ndim(st.position) == 1 else None
            if xy is None or xy.shape != (2,) or not np.isfinite(xy).all():
                raise DataFormatError(
                    f"{source}: dynamic obstacle {oid}: position {st.position!r} at time step "
                    f"{st.time_step!r} is not an exact, finite point"
                )
            theta = getattr(st, "orientation", None)
            theta_f = _exact(theta, "orientation", oid, source) if theta is not None else 0.0
            speed = getattr(st, "velocity", None)
            speed_y = getattr(st, "velocity_y", None)
            if speed is not None and speed_y is not None:
                v = (_exact(speed, "velocity", oid, source), _exact(speed_y, "velocity_y", oid, source))
            elif speed is not None and theta is not None:
                sp = _exact(speed, "velocity", oid, source)
                v = (sp * np.cos(theta_f), sp * np.sin(theta_f))
            else:
                v = (np.nan, np.nan)
            a = getattr(st, "acceleration", None)
            vids.append(oid)
            steps.append(_exact(st.time_step, "time_step", oid, source))
            pos.append((xy[0] - shift * np.cos(theta_f), xy[1] - shift * np.sin(theta_f)))
            vel.append(v)
            acc.append(_exact(a, "acceleration", oid, source) if a is not None else np.nan)
            sizes.append((length, width))
    if not vids:
        raise DataFormatError(f"{source}: the scenario has no dynamic obstacle")

    vid = np.asarray(vids, dtype="int64")
    t = np.asarray(steps) * dt
    order = np.lexsort((t, vid))
    vid, t = vid[order], t[order]
    xy_all = np.asarray(pos)[order]
    v_xy = np.asarray(vel)[order]
    a_all = np.asarray(acc)[order]
    size = np.asarray(sizes)[order]
    starts = _run_starts(vid, t)

    missing_v = np.isnan(v_xy[:, 0])
    if missing_v.any():
        v_xy[missing_v, 0] = _time_derivative(xy_all[:, 0], t, starts)[missing_v]
        v_xy[missing_v, 1] = _time_derivative(xy_all[:, 1], t, starts)[missing_v]
        v_xy[np.isnan(v_xy)] = 0.0

    if not layout.reference:
        s, d, phi = xy_all[:, 0].copy(), xy_all[:, 1].copy(), np.zeros(len(t))
    else:
        s, d, phi = project(xy_all, reference_polyline(network, layout.reference, source))
    cos_p, sin_p = np.cos(phi), np.sin(phi)
    vs = v_xy[:, 0] * cos_p + v_xy[:, 1] * sin_p
    vd = -v_xy[:, 0] * sin_p + v_xy[:, 1] * cos_p
    speed_all = np.hypot(v_xy[:, 0], v_xy[:, 1])
    missing_a = np.isnan(a_all)
    if missing_a.any():
        a_all[missing_a] = _time_derivative(speed_all, t, starts)[missing_a]
        a_all[np.isnan(a_all)] = 0.0
    derived = {"t_s": t, "s_m": s, "d_m": d, "vs_mps": vs, "vd_mps": vd, "v_mps": speed_all, "a_mps2": a_all}
    for column, values in derived.items():
        bad = ~np.isfinite(values)
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            raise DataFormatError(
                f"{source}: dynamic obstacle {vid[k]}, state {k} (t = {t[k]!r} s): its {column} overflows "
                f"({values[k]!r}; position {xy_all[k].tolist()}, velocity {v_xy[k].tolist()}): the numbers "
                "are too large for a road scenario"
            )

    road: Road | None = None
    lane_of: dict[int, int] = {}
    notes: list[str] = []
    if infos:
        try:
            road, lane_of, notes = commonroad_road(network, layout, infos, source)
        except ConfigError as exc:
            raise DataFormatError(f"{source}: the lanelet network does not form a road: {exc}") from exc
    off = off_network_lane(lane_of.values())
    candidates = network.find_lanelet_by_position([np.asarray(p) for p in xy_all])
    lanelets = np.full(len(t), -1, dtype="int64")
    previous = -1
    for i, ids in enumerate(candidates):
        if starts[i]:
            previous = -1
        if ids:
            lanelets[i] = previous if previous in ids else min(int(k) for k in ids)
        previous = int(lanelets[i])
    on = lanelets != -1
    lanes = np.full(len(t), off, dtype="int64")
    lanes[on] = [lane_of.get(int(k), int(k)) for k in lanelets[on]]
    roles = {k: r.value for k, r in layout.roles.items()}
    role_values = _map_roles(lanelets, roles, LaneRole.MAINLINE.value)
    out = pd.DataFrame(
        {
            "vehicle_id": vid,
            "t_s": t,
            "s_m": s,
            "d_m": d,
            "v_mps": speed_all,
            "vs_mps": vs,
            "vd_mps": vd,
            "a_mps2": a_all,
            "lane": lanes,
            "lane_role": role_values,
            "length_m": size[:, 0],
            "width_m": size[:, 1],
        }
    )
    return Scene(path, validate_tracks(out, source=source), layout, road, dt, notes)
