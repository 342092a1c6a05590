"""Readers for the drone data sets highD and exiD (ika, RWTH Aachen / levelXdata).

Both publish one recording as three CSV files with a two-digit recording prefix:
``XX_tracks.csv`` (one row per vehicle and frame), ``XX_tracksMeta.csv`` (one row per vehicle) and
``XX_recordingMeta.csv`` (one row, with the ``frameRate`` the video was recorded at). Units are SI.
"""

from __future__ import annotations

import os
from collections.abc import Collection, Mapping
from pathlib import Path

import numpy as np
import pandas as pd

from mpcmerge.data.readers._common import (
    _bad_value,
    _check_id_range,
    _guard,
    _map_roles,
    _numeric,
    _read_csv,
    _require_columns,
    _run_starts,
    _time_derivative,
    infer_merge_lanes,
)
from mpcmerge.data.readers.roads import lane_extents, lane_medians, lane_roles, merge_targets, strip_road
from mpcmerge.data.schema import validate_tracks
from mpcmerge.exceptions import ConfigError, DataFormatError
from mpcmerge.road import Lane, Road
from mpcmerge.types import LaneRole

__all__ = [
    "EXID_RECORDING_META_COLUMNS",
    "EXID_TRACKS_COLUMNS",
    "EXID_TRACKS_META_COLUMNS",
    "HIGHD_RECORDING_META_COLUMNS",
    "HIGHD_TRACKS_COLUMNS",
    "HIGHD_TRACKS_META_COLUMNS",
    "read_exid",
    "read_highd",
    "read_highd_with_road",
]

HIGHD_TRACKS_COLUMNS: tuple[str, ...] = (
    "frame",
    "id",
    "x",
    "y",
    "width",
    "height",
    "xVelocity",
    "yVelocity",
    "xAcceleration",
    "yAcceleration",
    "frontSightDistance",
    "backSightDistance",
    "dhw",
    "thw",
    "ttc",
    "precedingXVelocity",
    "precedingId",
    "followingId",
    "leftPrecedingId",
    "leftAlongsideId",
    "leftFollowingId",
    "rightPrecedingId",
    "rightAlongsideId",
    "rightFollowingId",
    "laneId",
)
"""Columns of highD ``XX_tracks.csv``, in their published order."""

HIGHD_TRACKS_META_COLUMNS: tuple[str, ...] = (
    "id",
    "width",
    "height",
    "initialFrame",
    "finalFrame",
    "numFrames",
    "class",
    "drivingDirection",
    "traveledDistance",
    "minXVelocity",
    "maxXVelocity",
    "meanXVelocity",
    "minDHW",
    "minTHW",
    "minTTC",
    "numLaneChanges",
)
"""Columns of highD ``XX_tracksMeta.csv``, in their published order."""

HIGHD_RECORDING_META_COLUMNS: tuple[str, ...] = (
    "id",
    "frameRate",
    "locationId",
    "speedLimit",
    "month",
    "weekDay",
    "startTime",
    "duration",
    "totalDrivenDistance",
    "totalDrivenTime",
    "numVehicles",
    "numCars",
    "numTrucks",
    "upperLaneMarkings",
    "lowerLaneMarkings",
)
"""Columns of highD ``XX_recordingMeta.csv``, in their published order."""

EXID_TRACKS_COLUMNS: tuple[str, ...] = (
    "recordingId",
    "trackId",
    "frame",
    "trackLifetime",
    "xCenter",
    "yCenter",
    "heading",
    "width",
    "length",
    "xVelocity",
    "yVelocity",
    "xAcceleration",
    "yAcceleration",
    "lonVelocity",
    "latVelocity",
    "lonAcceleration",
    "latAcceleration",
    "traveledDistance",
    "latLaneCenterOffset",
    "laneWidth",
    "laneletId",
    "laneChange",
    "lonLaneletPos",
    "laneletLength",
    "leadDHW",
    "leadDV",
    "leadTHW",
    "leadTTC",
    "leadId",
    "rearId",
    "leftLeadId",
    "leftRearId",
    "leftAlongsideId",
    "rightLeadId",
    "rightRearId",
    "rightAlongsideId",
    "odrRoadId",
    "odrSectionNo",
    "odrLaneId",
)
"""Columns of exiD ``XX_tracks.csv``, in their published order.

``latLaneCenterOffset``, ``laneWidth``, ``laneletId``, ``lonLaneletPos``, ``laneletLength``,
``leftAlongsideId`` and ``rightAlongsideId`` may hold several ``;``-separated values where lanelets
overlap; the reader uses the first.
"""

EXID_TRACKS_META_COLUMNS: tuple[str, ...] = (
    "recordingId",
    "trackId",
    "initialFrame",
    "finalFrame",
    "numFrames",
    "width",
    "length",
    "class",
)
"""Columns of exiD ``XX_tracksMeta.csv`` (not needed by :func:`read_exid`)."""

EXID_RECORDING_META_COLUMNS: tuple[str, ...] = (
    "recordingId",
    "locationId",
    "frameRate",
    "speedLimit",
    "weekday",
    "startTime",
    "duration",
    "numTracks",
    "numVehicles",
    "numVRUs",
    "latLocation",
    "lonLocation",
    "xUtmOrigin",
    "yUtmOrigin",
    "orthoPxToMeter",
)
"""Columns of exiD ``XX_recordingMeta.csv``; :func:`read_exid` needs only ``frameRate``."""

_HIGHD_TRACKS_REQUIRED = (
    "frame",
    "id",
    "x",
    "y",
    "width",
    "height",
    "xVelocity",
    "yVelocity",
    "xAcceleration",
    "laneId",
)
_EXID_TRACKS_REQUIRED = (
    "trackId",
    "frame",
    "width",
    "length",
    "lonVelocity",
    "latVelocity",
    "lonAcceleration",
    "traveledDistance",
    "latLaneCenterOffset",
    "laneWidth",
    "laneletId",
)
_EXID_LIST_COLUMNS = (
    "latLaneCenterOffset",
    "laneWidth",
    "laneletId",
    "lonLaneletPos",
    "laneletLength",
    "leftAlongsideId",
    "rightAlongsideId",
)


def _recording_files(
    recording_dir_or_prefix: str | os.PathLike[str], recording_id: int | None
) -> tuple[Path, Path, Path]:
    """Resolve the three files of one recording from a directory, a prefix or a tracks file."""
    p = Path(recording_dir_or_prefix)
    if p.is_dir():
        if recording_id is not None:
            prefix = p / f"{int(recording_id):02d}_"
        else:
            found = sorted(p.glob("*_tracks.csv"))
            if not found:
                raise FileNotFoundError(f"{p}: no '*_tracks.csv' file in this directory")
            if len(found) > 1:
                ids = [f.name[: -len("_tracks.csv")] for f in found]
                raise ConfigError(f"{p}: holds several recordings {ids}; pass recording_id= to choose one")
            prefix = p / found[0].name[: -len("tracks.csv")]
    else:
        if recording_id is not None:
            raise ConfigError(
                f"recording_id={recording_id!r} is only used with a directory; {p} is not a directory"
            )
        name = p.name
        if name.endswith("_tracks.csv"):
            name = name[: -len("tracks.csv")]
        elif not name.endswith("_"):
            name = name + "_"
        prefix = p.with_name(name)
    files = (
        Path(f"{prefix}tracks.csv"),
        Path(f"{prefix}tracksMeta.csv"),
        Path(f"{prefix}recordingMeta.csv"),
    )
    for f in files:
        if not f.is_file():
            raise FileNotFoundError(f"{f}: file of the recording is missing")
    return files


def _frame_rate(meta: pd.DataFrame, source: str) -> float:
    _require_columns(meta, ("frameRate",), source, "recordingMeta")
    rate = float(_numeric(meta, "frameRate", source)[0])
    if rate <= 0:
        raise DataFormatError(
            f"{source}: column 'frameRate', row 0: {rate!r} Hz is not a positive frame rate"
        )
    return rate


def _lane_markings(meta: pd.DataFrame, column: str, source: str) -> np.ndarray:
    _require_columns(meta, (column,), source, "highD recordingMeta")
    cell = meta[column].iloc[0]
    if pd.isna(cell):
        raise DataFormatError(
            f"{source}: column '{column}', row 0: the value is missing; expected a ';'-separated list of "
            "at least two lane-marking y positions"
        )
    text = str(cell)
    try:
        values = np.array([float(v) for v in text.split(";") if v.strip()], dtype="float64")
    except ValueError:
        values = np.array([], dtype="float64")
    if values.size < 2 or not np.isfinite(values).all():
        raise DataFormatError(
            f"{source}: column '{column}', row 0: {text!r} is not a ';'-separated list of at least two "
            "lane-marking y positions"
        )
    return np.sort(values)


def _roles_from_ids(
    lane: np.ndarray, accel_lane_ids: Collection[int], ramp_lane_ids: Collection[int]
) -> np.ndarray:
    accel = {int(i) for i in accel_lane_ids}
    ramp = {int(i) for i in ramp_lane_ids}
    both = accel & ramp
    if both:
        raise ConfigError(
            f"lane ids {sorted(both)} are in both accel_lane_ids and ramp_lane_ids; a lane has one role"
        )
    roles = {**dict.fromkeys(accel, LaneRole.ACCELERATION.value), **dict.fromkeys(ramp, LaneRole.RAMP.value)}
    return _map_roles(lane, roles, LaneRole.MAINLINE.value)


def _infer_highd_accel_lanes(
    vid: np.ndarray, frame: np.ndarray, lane: np.ndarray, yc: np.ndarray, markings: np.ndarray, direction: int
) -> set[int]:
    """The acceleration lane of one carriageway (read_highd's Notes, "Lanes"), or none."""
    order = np.lexsort((frame, vid))
    v, ln, y = vid[order], lane[order].astype("int64"), yc[order]
    # the outermost lane: right of travel is +y (image, down) for direction 2, -y for direction 1
    lo, hi = (markings[-2], markings[-1]) if direction == 2 else (markings[0], markings[1])
    median_y = pd.Series(y).groupby(ln).median()
    outer = [
        int(k) for k, m in zip(median_y.index.to_numpy(), median_y.to_numpy(), strict=True) if lo <= m <= hi
    ]
    # a move to the left: to the next smaller laneId for direction 2, the next larger for direction 1
    step = np.r_[0, np.diff(ln)]
    left = -1 if direction == 2 else 1
    change = np.where(step == left, 1, np.where(step == -left, -1, 0))
    roles, _ = infer_merge_lanes(v, ln, change, candidates=outer)
    return {k for k, r in roles.items() if r == LaneRole.ACCELERATION.value}


def read_highd(
    recording_dir_or_prefix: str | os.PathLike[str],
    *,
    recording_id: int | None = None,
    accel_lane_ids: Collection[int] | None = None,
    ramp_lane_ids: Collection[int] = (),
    driving_direction: int = 2,
) -> pd.DataFrame:
    """Read one highD recording (one driving direction) into the canonical track table.

    Parameters
    ----------
    recording_dir_or_prefix
        A directory holding the recording's files (with ``recording_id`` if it holds several), the
        common prefix (``data/01`` or ``data/01_``), or the path of ``XX_tracks.csv``.
    recording_id
        Recording number, used with a directory: reads ``{recording_id:02d}_tracks.csv`` and its two
        meta files.
    accel_lane_ids
        highD ``laneId`` values of acceleration lanes (role ``acceleration``). ``None`` (the
        default) finds them (Notes, "Lanes"); an empty collection: none.
    ramp_lane_ids
        highD ``laneId`` values of ramp lanes (role ``ramp``). All other lanes are ``mainline``.
    driving_direction
        ``2`` (the lower lanes, driving to increasing image x) or ``1`` (the upper lanes, driving to
        decreasing x). Only vehicles of this direction (``drivingDirection`` in ``tracksMeta``) are read.

    Returns
    -------
    pandas.DataFrame
        The canonical track table, validated, sorted by ``(vehicle_id, t_s)``.

    Raises
    ------
    FileNotFoundError
        If one of the three files of the recording does not exist.
    DataFormatError
        If a file is not UTF-8 text (a byte-order mark is allowed), is empty, lacks a column, holds a
        missing or non-numeric value (or an id beyond 2**53 in magnitude), a vehicle of the
        tracks file is not in the meta file, no vehicle drives in ``driving_direction``, or the table
        fails :func:`~mpcmerge.data.schema.validate_tracks`. Messages name the file and the column.
    ConfigError
        If ``driving_direction`` is not 1 or 2, a lane id is in both lane-id arguments, or the
        directory holds several recordings and ``recording_id`` is not given.

    Notes
    -----
    * **Time.** ``t_s = frame / frameRate`` with ``frameRate`` from ``XX_recordingMeta.csv``.
    * **Position.** highD ``x, y`` is the upper-left corner of the bounding box in image axes (x to the
      right, y **down**); ``width`` in ``tracks.csv`` is the box extent along x (the vehicle length)
      and ``height`` its extent along y (the vehicle width). The centre is ``(x + width / 2,
      y + height / 2)``. For direction 2, ``s_m = x_centre``; for direction 1, ``s_m = -x_centre``
      (negative, increasing in the driving direction).
    * **Reference line of d_m** is the lane marking on the median side of the chosen carriageway, i.e.
      its left edge in the driving direction: the smallest ``lowerLaneMarkings`` value for direction 2
      (``d_m = marking - y_centre``) and the largest ``upperLaneMarkings`` value for direction 1
      (``d_m = y_centre - marking``). ``d_m`` is negative on the road and increases to the left.
    * **Speeds.** ``vs_mps`` and ``vd_mps`` are ``xVelocity`` and ``yVelocity`` turned into the
      (s, d) axes; ``v_mps = hypot(xVelocity, yVelocity)``; ``a_mps2`` is ``xAcceleration`` along s.
    * **Lanes.** ``lane = laneId`` as highD numbers it: ids increase from the top of the image, and the
      first and last ids lie outside the road. Without ``accel_lane_ids`` the acceleration lane is
      found from the lane markings and from where vehicles come from: the outermost lane of the
      carriageway (the lane whose vehicles' median centre lies between its two outermost markings)
      is an acceleration lane when at least half of its vehicles leave it by a change into the lane
      to its left and fewer than half came into it by a lane change
      (:func:`~mpcmerge.data.readers._common.infer_merge_lanes`). highD has no on-ramp at most
      locations: there the outermost lane is driven through, and every lane is ``mainline``.
    * **Neighbours.** ``leader_id = precedingId``, ``follower_id = followingId`` (highD ``0`` means
      none and becomes ``-1``).
    * **Not handled:** both directions in one table (call twice), the image and lane geometry beyond
      the lane markings.
    """
    tracks, _ = read_highd_with_road(
        recording_dir_or_prefix,
        recording_id=recording_id,
        accel_lane_ids=accel_lane_ids,
        ramp_lane_ids=ramp_lane_ids,
        driving_direction=driving_direction,
    )
    return tracks


def read_highd_with_road(
    recording_dir_or_prefix: str | os.PathLike[str],
    *,
    recording_id: int | None = None,
    accel_lane_ids: Collection[int] | None = None,
    ramp_lane_ids: Collection[int] = (),
    driving_direction: int = 2,
) -> tuple[pd.DataFrame, Road]:
    """:func:`read_highd`, and the recording's road from its lane markings.

    The road (:mod:`mpcmerge.data.readers.roads`): each lane is the strip between two neighbouring
    markings of the chosen carriageway (``d`` of a marking as of a vehicle centre, so the first
    marking is ``d = 0``); a ``laneId`` is the strip that holds the median ``d_m`` of its samples
    (strips nobody drove in are left out). Mainline lanes span the recording's stations; an
    acceleration or ramp lane spans the stations of its own samples (highD records no lane ends);
    such a lane merges into the lane its vehicles change into most. Speed limit: the recording's
    ``speedLimit`` where it is positive (highD writes −1 for none), else the road's default.

    Raises
    ------
    FileNotFoundError, DataFormatError, ConfigError
        As :func:`read_highd`; a ``DataFormatError`` naming the recording meta file when no lane's
        vehicles drive between two of its markings.
    """
    if driving_direction not in (1, 2):
        raise ConfigError(f"read_highd: driving_direction={driving_direction!r}; expected 1 or 2")
    files = _recording_files(recording_dir_or_prefix, recording_id)
    # bad arguments raise here, not as errors of the files
    accel_lane_ids = None if accel_lane_ids is None else {int(i) for i in accel_lane_ids}
    ramp_lane_ids = {int(i) for i in ramp_lane_ids}
    with _guard(", ".join(map(str, files))):
        return _read_highd(files, accel_lane_ids, ramp_lane_ids, driving_direction)


def _highd_road(
    tracks: pd.DataFrame, markings: np.ndarray, driving_direction: int, speed_limit: float, source: str
) -> Road:
    """The strips between the markings of one carriageway, named by the lane ids driven in them."""
    bounds = np.sort(markings[0] - markings if driving_direction == 2 else markings - markings[-1])[::-1]
    roles = lane_roles(tracks)
    strips: dict[int, tuple[float, float]] = {}
    for lane, d in lane_medians(tracks).items():
        inside = np.flatnonzero((bounds[1:] <= d) & (d < bounds[:-1]))
        if len(inside):
            i = int(inside[0])
            strips[lane] = (float(bounds[i + 1]), float(bounds[i]))
    if not strips:
        raise DataFormatError(
            f"{source}: no lane's vehicles drive between two of the carriageway's lane markings "
            f"({markings.tolist()}); cannot build a road"
        )
    others = [k for k in strips if roles.get(k) is not LaneRole.MAINLINE]
    return strip_road(
        strips,
        lane_extents(tracks, {k: roles.get(k, LaneRole.MAINLINE) for k in strips}),
        roles,
        merge_targets(tracks, others, {k: list(strips) for k in others}),
        speed_limit_mps=speed_limit if speed_limit > 0 else Lane.speed_limit_mps,
        source=source,
    )


@np.errstate(all="ignore")  # values so large that they overflow give inf, refused by validate_tracks
def _read_highd(
    files: tuple[Path, Path, Path],
    accel_lane_ids: Collection[int] | None,
    ramp_lane_ids: Collection[int],
    driving_direction: int,
) -> tuple[pd.DataFrame, Road]:
    """:func:`read_highd_with_road` of the resolved files, without its last-resort guard."""
    tracks_path, tmeta_path, rmeta_path = files
    src_t, src_tm, src_rm = str(tracks_path), str(tmeta_path), str(rmeta_path)

    rmeta = _read_csv(rmeta_path, src_rm)
    rate = _frame_rate(rmeta, src_rm)
    if driving_direction == 2:
        ref = float(_lane_markings(rmeta, "lowerLaneMarkings", src_rm)[0])
    else:
        ref = float(_lane_markings(rmeta, "upperLaneMarkings", src_rm)[-1])

    tmeta = _read_csv(tmeta_path, src_tm)
    _require_columns(tmeta, ("id", "drivingDirection"), src_tm, "highD tracksMeta")
    meta_dir = dict(
        zip(
            _numeric(tmeta, "id", src_tm, integer=True).astype("int64"),
            _numeric(tmeta, "drivingDirection", src_tm, integer=True).astype("int64"),
            strict=True,
        )
    )

    tracks = _read_csv(tracks_path, src_t)
    _require_columns(tracks, _HIGHD_TRACKS_REQUIRED, src_t, "highD tracks")
    vid_raw = _numeric(tracks, "id", src_t, integer=True)
    vid = vid_raw.astype("int64")
    unknown = ~np.isin(vid, np.fromiter(meta_dir, dtype="int64", count=len(meta_dir)))
    if unknown.any():
        pos = int(np.flatnonzero(unknown)[0])
        raise DataFormatError(
            f"{src_t}: column 'id', first bad row {pos}: vehicle {vid[pos]} is not listed in {src_tm}"
        )
    # read every column of the whole file first, so that error messages quote rows in file order
    n = len(tracks)
    c = {
        "vid": vid_raw,  # validate_tracks checks that ids are integers
        "frame": _numeric(tracks, "frame", src_t),
        "x": _numeric(tracks, "x", src_t),
        "y": _numeric(tracks, "y", src_t),
        "box_w": _numeric(tracks, "width", src_t),  # extent along x = vehicle length
        "box_h": _numeric(tracks, "height", src_t),  # extent along y = vehicle width
        "xv": _numeric(tracks, "xVelocity", src_t),
        "yv": _numeric(tracks, "yVelocity", src_t),
        "xa": _numeric(tracks, "xAcceleration", src_t),
        "lane": _numeric(tracks, "laneId", src_t, integer=True),
        "prec": _numeric(tracks, "precedingId", src_t, integer=True)
        if "precedingId" in tracks.columns
        else np.zeros(n),
        "foll": _numeric(tracks, "followingId", src_t, integer=True)
        if "followingId" in tracks.columns
        else np.zeros(n),
    }
    keep = pd.Series(vid).map(meta_dir).to_numpy() == driving_direction
    if not keep.any():
        raise DataFormatError(
            f"{src_tm}: column 'drivingDirection': no vehicle drives in direction {driving_direction}"
        )
    c = {k: v[keep] for k, v in c.items()}

    xc = c["x"] + 0.5 * c["box_w"]
    yc = c["y"] + 0.5 * c["box_h"]
    sign = 1.0 if driving_direction == 2 else -1.0  # +1: driving to +x; left of travel is -y (image)
    if accel_lane_ids is None:
        column = "lowerLaneMarkings" if driving_direction == 2 else "upperLaneMarkings"
        accel_lane_ids = _infer_highd_accel_lanes(
            c["vid"], c["frame"], c["lane"], yc, _lane_markings(rmeta, column, src_rm), driving_direction
        ) - {int(k) for k in ramp_lane_ids}
    out = pd.DataFrame(
        {
            "vehicle_id": c["vid"],
            "t_s": c["frame"] / rate,
            "s_m": sign * xc,
            "d_m": sign * (ref - yc),
            "v_mps": np.hypot(c["xv"], c["yv"]),
            "vs_mps": sign * c["xv"],
            "vd_mps": -sign * c["yv"],
            "a_mps2": sign * c["xa"],
            "lane": c["lane"],
            "lane_role": _roles_from_ids(c["lane"], accel_lane_ids, ramp_lane_ids),
            "length_m": c["box_w"],
            "width_m": c["box_h"],
            "leader_id": np.where(c["prec"] > 0, c["prec"], -1),
            "follower_id": np.where(c["foll"] > 0, c["foll"], -1),
        }
    )
    # highD files are ordered by (id, frame); sort anyway, so that a reordered copy still reads
    out = out.sort_values(["vehicle_id", "t_s"], kind="stable", ignore_index=True)
    tracks = validate_tracks(out, source=src_t)
    column = "lowerLaneMarkings" if driving_direction == 2 else "upperLaneMarkings"
    limit = float(_numeric(rmeta, "speedLimit", src_rm)[0]) if "speedLimit" in rmeta.columns else -1.0
    road = _highd_road(
        tracks,
        _lane_markings(rmeta, column, src_rm),
        driving_direction,
        limit if np.isfinite(limit) else -1.0,
        src_rm,
    )
    return tracks, road


def _first_of_list(df: pd.DataFrame, column: str, source: str, *, integer: bool = False) -> np.ndarray:
    """First value of a ``;``-separated exiD list column, as float64 (``integer``: an id, within ±2**53)."""
    text = df[column].astype("string").str.split(";").str[0].str.strip()
    values = pd.to_numeric(text, errors="coerce").to_numpy(dtype="float64", na_value=np.nan)
    bad = ~np.isfinite(values)
    if bad.any():
        pos = int(np.flatnonzero(bad)[0])
        what = _bad_value(df[column].iloc[pos], "a number or a ';'-separated list of numbers")
        raise DataFormatError(f"{source}: column '{column}', first bad row {pos} (0-based data row): {what}")
    if integer:
        _check_id_range(values, df[column], column, source)
    return values


def _unwrap_lane_offset(offset: np.ndarray, lane_width: np.ndarray, run_start: np.ndarray) -> np.ndarray:
    """Turn the per-lane centre offset into a continuous lateral coordinate per vehicle.

    At a lane change the offset to the current lane's centre jumps by about one lane width (from
    near ``+w/2`` to near ``-w/2`` or back). Each jump larger than half the mean width of the two
    lanes is undone by adding the sum of the two half widths with the opposite sign, so the
    coordinate keeps moving smoothly across the lane boundary. Its zero is the centre line of the lane
    the vehicle occupies in its first frame.
    """
    n = len(offset)
    step = np.zeros(n)
    if n > 1:
        jump = np.diff(offset)
        half_sum = 0.5 * (lane_width[1:] + lane_width[:-1])
        is_jump = (np.abs(jump) > 0.5 * half_sum) & ~run_start[1:]
        step[1:] = np.where(is_jump, -np.sign(jump) * half_sum, 0.0)
    # cumulative correction, restarted at every run start
    run_id = np.cumsum(run_start)
    correction = pd.Series(step).groupby(run_id).cumsum().to_numpy()
    return offset + correction


def read_exid(
    recording_dir_or_prefix: str | os.PathLike[str],
    *,
    recording_id: int | None = None,
    lanelet_roles: Mapping[int, LaneRole] | None = None,
) -> pd.DataFrame:
    """Read one exiD recording into the canonical track table.

    Parameters
    ----------
    recording_dir_or_prefix
        A directory holding the recording's files (with ``recording_id`` if it holds several), the
        common prefix (``data/00`` or ``data/00_``), or the path of ``XX_tracks.csv``.
    recording_id
        Recording number, used with a directory: reads ``{recording_id:02d}_tracks.csv`` and its two
        meta files.
    lanelet_roles
        Role of Lanelet2 ids (``laneletId``) of the location's map, over the roles found from where
        vehicles come from and go to (Notes, "Lanes"); lanelets neither found nor listed are
        ``mainline``.

    Returns
    -------
    pandas.DataFrame
        The canonical track table, validated, sorted by ``(vehicle_id, t_s)``.

    Raises
    ------
    FileNotFoundError
        If one of the three files of the recording does not exist.
    DataFormatError
        If a file is not UTF-8 text (a byte-order mark is allowed), is empty, lacks a column, holds a
        missing or non-numeric value (or an id beyond 2**53 in magnitude), or the table fails
        :func:`~mpcmerge.data.schema.validate_tracks`. Messages name the file and the column.
    ConfigError
        If the directory holds several recordings and ``recording_id`` is not given.

    Notes
    -----
    exiD locations are interchanges with curved ramps; there is no straight mainline to project on,
    and the reader does not read the map. Its coordinates are therefore **per vehicle**, along the
    vehicle's own path:

    * **Time.** ``t_s = frame / frameRate`` (``frameRate`` from ``XX_recordingMeta.csv``).
    * ``s_m = traveledDistance``: the distance the vehicle has covered since its first frame (it starts
      at 0 for every vehicle, so ``s_m`` of two vehicles cannot be compared; use ``leadDHW`` of the
      data set for gaps).
    * ``d_m`` is the **cumulative lane-centre offset**: the first value of ``latLaneCenterOffset``,
      taken as positive to the left (the ISO 8855 convention of exiD's ``lat*`` columns), made
      continuous across lane changes by adding the half widths (``laneWidth``) of the two lanes at each
      jump of the offset. Its reference line is the centre line of the lane the vehicle occupies in
      its first frame; a left lane change increases it by about one lane width. The sign convention of
      ``latLaneCenterOffset`` is taken from the convention of the data set's lateral columns, not
      checked against the map.
    * ``vs_mps = lonVelocity``, ``a_mps2 = lonAcceleration``, ``v_mps = hypot(lonVelocity,
      latVelocity)``; ``vd_mps`` is the centred difference of ``d_m`` over ``t_s``.
    * ``lane = laneletId`` (first value where lanelets overlap), a Lanelet2 id of the location map;
      ``odrLaneId`` is not used. **Roles** are found from the vehicles' moves between lanelets (a
      change of lanelet with a jump of ``latLaneCenterOffset`` by about a lane width is a lane change;
      a drop of the offset is a change to the left; without a jump the vehicle drove on along the
      road): a lanelet that at least half of its vehicles leave by a change to the left, and fewer
      than half entered by a lane change, is an acceleration lane; a lanelet from which at least half
      go on along the road into an acceleration lane or a ramp is a ramp
      (:func:`~mpcmerge.data.readers._common.infer_merge_lanes`); ``lanelet_roles`` overrides.
    * ``leader_id = leadId``, ``follower_id = rearId`` (exiD track ids start at 0 and ``-1`` means none).
    * **Not handled:** a site-wide (s, d) frame (it needs the map), vulnerable road users without a
      length (they fail validation), the ``;``-lists beyond their first value.
    """
    files = _recording_files(recording_dir_or_prefix, recording_id)
    if lanelet_roles is not None:  # a bad argument raises here, not as an error of the files
        lanelet_roles = {int(k): LaneRole(v) for k, v in lanelet_roles.items()}
    with _guard(", ".join(map(str, files))):
        return _read_exid(files, lanelet_roles)


@np.errstate(all="ignore")  # values so large that they overflow give inf, refused by validate_tracks
def _read_exid(files: tuple[Path, Path, Path], lanelet_roles: Mapping[int, LaneRole] | None) -> pd.DataFrame:
    """:func:`read_exid` of the resolved files, without its last-resort guard."""
    tracks_path, _tmeta_path, rmeta_path = files
    src_t, src_rm = str(tracks_path), str(rmeta_path)
    rate = _frame_rate(_read_csv(rmeta_path, src_rm), src_rm)

    list_dtypes = dict.fromkeys(_EXID_LIST_COLUMNS, "string")
    tracks = _read_csv(tracks_path, src_t, dtype=list_dtypes)
    _require_columns(tracks, _EXID_TRACKS_REQUIRED, src_t, "exiD tracks")
    n = len(tracks)
    cols = {
        "vid": _numeric(tracks, "trackId", src_t, integer=True),
        "t": _numeric(tracks, "frame", src_t) / rate,
        "s": _numeric(tracks, "traveledDistance", src_t),
        "lon_v": _numeric(tracks, "lonVelocity", src_t),
        "lat_v": _numeric(tracks, "latVelocity", src_t),
        "lon_a": _numeric(tracks, "lonAcceleration", src_t),
        "length": _numeric(tracks, "length", src_t),
        "width": _numeric(tracks, "width", src_t),
        "offset": _first_of_list(tracks, "latLaneCenterOffset", src_t),
        "lane_width": _first_of_list(tracks, "laneWidth", src_t),
        "lanelet": _first_of_list(tracks, "laneletId", src_t, integer=True),
        "lead": _numeric(tracks, "leadId", src_t, integer=True)
        if "leadId" in tracks.columns
        else np.full(n, -1.0),
        "rear": _numeric(tracks, "rearId", src_t, integer=True)
        if "rearId" in tracks.columns
        else np.full(n, -1.0),
    }
    # order by (vehicle, time) so the lane-change unwrapping and the derivative run along time; every
    # value was checked above, so error messages quote rows in file order
    order = np.lexsort((cols["t"], cols["vid"]))
    c = {k: v[order] for k, v in cols.items()}
    vid, t, lanelet = c["vid"], c["t"], c["lanelet"]

    starts = _run_starts(vid, t)
    d = _unwrap_lane_offset(c["offset"], c["lane_width"], starts)
    vd = _time_derivative(d, t, starts)
    vd[np.isnan(vd)] = 0.0
    jump = np.r_[0.0, np.diff(c["offset"])]
    half_sum = 0.5 * (c["lane_width"] + np.r_[c["lane_width"][:1], c["lane_width"][:-1]])
    lane_change = (np.abs(jump) > 0.5 * half_sum) & ~starts
    change = np.where(lane_change, np.where(jump < 0, 1, -1), 0)  # a drop of the offset: to the left
    found, _ = infer_merge_lanes(vid, lanelet.astype("int64"), change)
    roles = {**found, **{int(k): LaneRole(v).value for k, v in (lanelet_roles or {}).items()}}
    out = pd.DataFrame(
        {
            "vehicle_id": vid,
            "t_s": t,
            "s_m": c["s"],
            "d_m": d,
            "v_mps": np.hypot(c["lon_v"], c["lat_v"]),
            "vs_mps": c["lon_v"],
            "vd_mps": vd,
            "a_mps2": c["lon_a"],
            "lane": lanelet,
            "lane_role": _map_roles(lanelet, roles, LaneRole.MAINLINE.value),
            "length_m": c["length"],
            "width_m": c["width"],
            "leader_id": np.where(c["lead"] >= 0, c["lead"], -1),
            "follower_id": np.where(c["rear"] >= 0, c["rear"], -1),
        }
    )
    return validate_tracks(out, source=src_t)
