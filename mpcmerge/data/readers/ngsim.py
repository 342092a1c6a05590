"""Reader for the NGSIM US-101 and I-80 vehicle trajectories.

Two published layouts are accepted:

* the CSV of the data portal ("Next Generation Simulation (NGSIM) Vehicle Trajectories and Supporting
  Data"), with a header and the 25 columns :data:`NGSIM_CSV_COLUMNS`, all four sites in one file and
  told apart by the ``Location`` column (``us-101``, ``i-80``, ``lankershim``, ``peachtree``);
* the original whitespace-separated text files of one site and period (``trajectories-0750am-0805am.txt``
  and so on), without a header, in the 18-column order :data:`NGSIM_TEXT_COLUMNS`.

Everything NGSIM records is in feet, feet per second and feet per second squared; the reader converts
with :data:`FT_TO_M`.
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping
from typing import Literal

import numpy as np
import pandas as pd

from mpcmerge.data.readers._common import (
    _check_text,
    _guard,
    _map_roles,
    _numeric,
    _read_csv,
    _require_columns,
    _run_starts,
    _time_derivative,
)
from mpcmerge.data.readers.roads import lane_extents, lane_medians, lane_roles, merge_targets, strip_road
from mpcmerge.data.schema import validate_tracks
from mpcmerge.exceptions import ConfigError, DataFormatError
from mpcmerge.road import Road
from mpcmerge.types import LaneRole

__all__ = [
    "FT_TO_M",
    "I80_LANE_ROLES",
    "NGSIM_CSV_COLUMNS",
    "NGSIM_FRAME_INTERVAL_S",
    "NGSIM_LANE_WIDTH_M",
    "NGSIM_SPEED_LIMIT_MPS",
    "NGSIM_TEXT_COLUMNS",
    "US101_LANE_ROLES",
    "ngsim_road",
    "read_ngsim",
]

FT_TO_M = 0.3048
"""Metres per international foot."""

NGSIM_FRAME_INTERVAL_S = 0.1
"""Frame interval documented by NGSIM ("every one-tenth of a second"); used only without Global_Time."""

NGSIM_CSV_COLUMNS: tuple[str, ...] = (
    "Vehicle_ID",
    "Frame_ID",
    "Total_Frames",
    "Global_Time",
    "Local_X",
    "Local_Y",
    "Global_X",
    "Global_Y",
    "v_length",
    "v_Width",
    "v_Class",
    "v_Vel",
    "v_Acc",
    "Lane_ID",
    "O_Zone",
    "D_Zone",
    "Int_ID",
    "Section_ID",
    "Direction",
    "Movement",
    "Preceding",
    "Following",
    "Space_Headway",
    "Time_Headway",
    "Location",
)
"""Columns of the data-portal CSV, in their published order."""

NGSIM_TEXT_COLUMNS: tuple[str, ...] = (
    "Vehicle_ID",
    "Frame_ID",
    "Total_Frames",
    "Global_Time",
    "Local_X",
    "Local_Y",
    "Global_X",
    "Global_Y",
    "v_length",
    "v_Width",
    "v_Class",
    "v_Vel",
    "v_Acc",
    "Lane_ID",
    "Preceding",
    "Following",
    "Space_Headway",
    "Time_Headway",
)
"""Columns of the original header-less text files (US-101 and I-80), in their published order."""

US101_LANE_ROLES: Mapping[int, LaneRole] = {
    1: LaneRole.MAINLINE,
    2: LaneRole.MAINLINE,
    3: LaneRole.MAINLINE,
    4: LaneRole.MAINLINE,
    5: LaneRole.MAINLINE,
    6: LaneRole.ACCELERATION,  # auxiliary lane, Ventura Blvd on-ramp to Cahuenga Blvd off-ramp
    7: LaneRole.RAMP,  # on-ramp at Ventura Boulevard
    8: LaneRole.RAMP,  # off-ramp at Cahuenga Boulevard
}
"""US-101 ``Lane_ID`` roles as documented: 1 (leftmost) to 5 mainline, 6 auxiliary, 7 on-ramp, 8 off-ramp."""

I80_LANE_ROLES: Mapping[int, LaneRole] = {
    1: LaneRole.MAINLINE,  # leftmost (HOV) lane
    2: LaneRole.MAINLINE,
    3: LaneRole.MAINLINE,
    4: LaneRole.MAINLINE,
    5: LaneRole.MAINLINE,
    6: LaneRole.MAINLINE,
    7: LaneRole.RAMP,  # on-ramp at Powell Street
}
"""I-80 ``Lane_ID`` roles as documented: 1 (leftmost) to 6 mainline, 7 the Powell Street on-ramp.

The I-80 documentation also names lane 9, the right shoulder; it has no role here (pass
``lane_roles`` to :func:`read_ngsim` to give it one).
"""

NGSIM_LANE_WIDTH_M = 12.0 * FT_TO_M
"""Lane width of a road with a single lane that is not a ramp (12 ft; with two or more, the median
spacing of their centres in the data is used)."""

NGSIM_SPEED_LIMIT_MPS = 65.0 * 0.44704
"""Speed limit stored with an NGSIM road: 65 mph, California's freeway maximum (the data set does not
record the posted limit)."""

_SITES: dict[str, Mapping[int, LaneRole]] = {"us101": US101_LANE_ROLES, "i80": I80_LANE_ROLES}
_ARTERIALS = frozenset({"lankershim", "peachtree"})
_REQUIRED = (
    "Vehicle_ID",
    "Frame_ID",
    "Local_X",
    "Local_Y",
    "v_length",
    "v_Width",
    "v_Vel",
    "v_Acc",
    "Lane_ID",
)
_CANONICAL_NAME = {c.lower(): c for c in NGSIM_CSV_COLUMNS}


def _normalise_location(value: object) -> str:
    return re.sub(r"[\s_\-]", "", str(value)).lower()


def _read_raw(path: str | os.PathLike[str], source: str) -> pd.DataFrame:
    """Read either published layout into a frame with the published column names."""
    _check_text(path, source)
    first = ""
    with open(path, encoding="utf-8-sig") as fh:
        for line in fh:
            if line.strip():
                first = line.strip()
                break
    if not first:
        raise DataFormatError(f"{source}: the file is empty (no header and no rows)")
    first_token = re.split(r"[,\s]+", first)[0].strip().strip('"')
    has_header = not re.fullmatch(r"[-+]?\d+(\.\d*)?([eE][-+]?\d+)?", first_token)
    if "," in first:
        df = _read_csv(path, source, checked=True, header=0 if has_header else None, low_memory=False)
        if not has_header:
            if df.shape[1] not in (len(NGSIM_TEXT_COLUMNS), len(NGSIM_CSV_COLUMNS)):
                raise DataFormatError(
                    f"{source}: a header-less NGSIM file has {len(NGSIM_TEXT_COLUMNS)} or "
                    f"{len(NGSIM_CSV_COLUMNS)} columns; found {df.shape[1]}"
                )
            df.columns = list(
                NGSIM_TEXT_COLUMNS if df.shape[1] == len(NGSIM_TEXT_COLUMNS) else NGSIM_CSV_COLUMNS
            )
    elif has_header:
        df = _read_csv(path, source, checked=True, sep=r"\s+", header=0)
    else:
        df = _read_csv(path, source, checked=True, sep=r"\s+", header=None)
        if df.shape[1] != len(NGSIM_TEXT_COLUMNS):
            raise DataFormatError(
                f"{source}: the original NGSIM text layout has {len(NGSIM_TEXT_COLUMNS)} "
                f"whitespace-separated columns {list(NGSIM_TEXT_COLUMNS)}; found {df.shape[1]}"
            )
        df.columns = list(NGSIM_TEXT_COLUMNS)
    # accept case variants of the published names (e.g. ``v_Length`` in some copies)
    df = df.rename(
        columns={c: _CANONICAL_NAME.get(str(c).strip().lower(), str(c).strip()) for c in df.columns}
    )
    return df


def _select_site(df: pd.DataFrame, site: str | None, source: str) -> tuple[pd.DataFrame, str]:
    if site is not None:
        key = _normalise_location(site)
        if key not in _SITES:
            raise ConfigError(f"read_ngsim: site={site!r} is not supported; expected 'us101', 'i80' or None")
    else:
        key = ""
    if "Location" not in df.columns:
        if not key:
            raise DataFormatError(
                f"{source}: the file has no 'Location' column (original text layout), so the site cannot "
                "be detected; pass site='us101' or site='i80'"
            )
        return df, key
    missing = df["Location"].isna().to_numpy()
    if missing.any():
        pos = int(np.flatnonzero(missing)[0])
        raise DataFormatError(
            f"{source}: column 'Location', first bad row {pos} (0-based data row): the value is missing; "
            "every row must name its site ('us-101', 'i-80', …)"
        )
    loc = df["Location"].astype(str).str.replace(r"[\s_\-]", "", regex=True).str.lower()
    present = sorted(set(loc.unique()))
    if key:
        keep = (loc == key).to_numpy()
        if not keep.any():
            raise DataFormatError(
                f"{source}: column 'Location' has no rows of site {site!r}; locations present: {present}"
            )
        return df.loc[keep].reset_index(drop=True), key
    if len(present) != 1:
        raise DataFormatError(
            f"{source}: column 'Location' holds several sites {present}; pass site='us101' or site='i80'"
        )
    only = present[0]
    if only in _ARTERIALS:
        raise DataFormatError(
            f"{source}: column 'Location' is {only!r}, an arterial site; read_ngsim reads the freeway "
            "sites US-101 and I-80 only"
        )
    if only not in _SITES:
        raise DataFormatError(
            f"{source}: column 'Location' is {only!r}, not a known NGSIM freeway site ('us-101', 'i-80')"
        )
    return df, only


def read_ngsim(
    path: str | os.PathLike[str],
    *,
    site: Literal["us101", "i80"] | None = None,
    lane_roles: Mapping[int, LaneRole] | None = None,
    drop_identical_duplicates: bool = False,
) -> pd.DataFrame:
    """Read an NGSIM US-101 or I-80 trajectory file into the canonical track table.

    Parameters
    ----------
    path
        The data-portal CSV (header, 25 columns, ``Location`` column) or an original header-less,
        whitespace-separated 18-column text file such as ``trajectories-0750am-0805am.txt``.
    site
        ``"us101"`` or ``"i80"``. With ``None`` the site is read from the ``Location`` column, which
        must then hold exactly one freeway site. A file holding several sites (the full portal CSV)
        needs ``site``; its rows of that site are kept. The text layout has no ``Location`` column
        and always needs ``site``.
    lane_roles
        Roles for ``Lane_ID`` values, overriding and extending the documented table of the site
        (:data:`US101_LANE_ROLES`, :data:`I80_LANE_ROLES`), e.g. ``{9: LaneRole.MAINLINE}`` for the
        I-80 shoulder.
    drop_identical_duplicates
        If true, rows identical in every column are dropped before validation (copies of the portal
        CSV contain such rows). Off by default: duplicates then raise. Rows of one vehicle and time
        that differ in any column always raise.

    Returns
    -------
    pandas.DataFrame
        The canonical track table (see :mod:`mpcmerge.data.schema`), validated, sorted by
        ``(vehicle_id, t_s)``.

    Raises
    ------
    FileNotFoundError
        If ``path`` does not exist.
    DataFormatError
        If the file is not UTF-8 text (a byte-order mark is allowed), is empty, lacks a required
        column (``Vehicle_ID``, ``Frame_ID``, ``Local_X``, ``Local_Y``, ``v_length``, ``v_Width``,
        ``v_Vel``, ``v_Acc``, ``Lane_ID``), holds a non-numeric or missing value in one (or an id
        beyond 2**53 in magnitude), has a ``Lane_ID`` without a role, does not say its site (in
        every row), or fails :func:`~mpcmerge.data.schema.validate_tracks` (duplicate vehicle and
        time, speeds above 90 m/s, i.e. values that were already in metres or km/h). Every message
        names the file.
    ConfigError
        If ``site`` is not one of the supported values.

    Notes
    -----
    * **Time.** ``t_s = (Global_Time - min(Global_Time)) / 1000``: the data set's own clock
      (``Global_Time`` is milliseconds since 1970-01-01), counted from the first sample of the file (of
      the selected site) so that the 0.1 s steps stay exact in float64. Only a file without
      ``Global_Time`` falls back to ``Frame_ID`` times the documented 0.1 s frame interval.
    * **Position.** ``Local_Y`` is the front centre of the vehicle, measured along the section from its
      entry edge; ``s_m = (Local_Y - v_length / 2) * 0.3048`` is the vehicle centre, like the other
      readers. ``Local_X`` is measured to the right from the left-most edge of the section in the
      direction of travel, so the **reference line of ``d_m`` is the left edge of the section** and
      ``d_m = -Local_X * 0.3048`` is negative on the road and grows by a left lane change.
    * **Speeds.** ``v_mps = v_Vel * 0.3048`` and ``a_mps2 = v_Acc * 0.3048`` as recorded.
      ``vs_mps`` and ``vd_mps`` are centred differences of ``s_m`` and ``d_m`` over ``t_s`` per vehicle
      (one-sided at both ends of a track); a track of a single sample gets ``vs_mps = v_mps`` and
      ``vd_mps = 0``. No smoothing is applied: NGSIM positions are noisy and their derivatives more so.
    * **Lanes.** ``lane = Lane_ID`` (1 is the leftmost lane), roles as in :data:`US101_LANE_ROLES`
      and :data:`I80_LANE_ROLES`.
    * **Neighbours.** ``leader_id = Preceding`` and ``follower_id = Following``; NGSIM's ``0`` (none)
      becomes ``-1``.
    * **Identifiers.** NGSIM reuses ``Vehicle_ID`` values ("repeats are not associated"). A reused id
      whose samples overlap in time raises the duplicate (vehicle, time) error of
      :func:`~mpcmerge.data.schema.validate_tracks`; reuses at disjoint times stay under one
      ``vehicle_id`` (derivatives are not taken across a time gap). Split such files, or read one
      period at a time, when identity matters.
    """
    source = str(path)
    if lane_roles is not None:  # a bad argument raises here, not as an error of the file
        lane_roles = {int(k): LaneRole(v) for k, v in lane_roles.items()}
    with _guard(source):
        return _read_ngsim(path, source, site, lane_roles, drop_identical_duplicates)


@np.errstate(all="ignore")  # values so large that they overflow give inf, refused by validate_tracks
def _read_ngsim(
    path: str | os.PathLike[str],
    source: str,
    site: str | None,
    lane_roles: Mapping[int, LaneRole] | None,
    drop_identical_duplicates: bool,
) -> pd.DataFrame:
    """:func:`read_ngsim` without its last-resort guard."""
    df = _read_raw(path, source)
    df, key = _select_site(df, site, source)
    _require_columns(df, _REQUIRED, source, "NGSIM trajectory")
    if drop_identical_duplicates:
        df = df.drop_duplicates(ignore_index=True)

    vid = _numeric(df, "Vehicle_ID", source, integer=True)
    if "Global_Time" in df.columns:
        global_ms = _numeric(df, "Global_Time", source)
        # relative to the file's first sample: epoch seconds (~1.1e9) would lose ~1e-7 s per sample
        t = (global_ms - global_ms.min()) / 1000.0
    else:
        t = _numeric(df, "Frame_ID", source) * NGSIM_FRAME_INTERVAL_S
    _numeric(df, "Frame_ID", source)
    local_x = _numeric(df, "Local_X", source)
    local_y = _numeric(df, "Local_Y", source)
    length_ft = _numeric(df, "v_length", source)
    width_ft = _numeric(df, "v_Width", source)
    vel = _numeric(df, "v_Vel", source)
    acc = _numeric(df, "v_Acc", source)
    lane = _numeric(df, "Lane_ID", source, integer=True)
    preceding = (
        _numeric(df, "Preceding", source, integer=True) if "Preceding" in df.columns else np.zeros(len(df))
    )
    following = (
        _numeric(df, "Following", source, integer=True) if "Following" in df.columns else np.zeros(len(df))
    )

    roles: dict[int, LaneRole] = dict(_SITES[key])
    if lane_roles is not None:
        roles.update({int(k): LaneRole(v) for k, v in lane_roles.items()})
    lane_int = np.round(lane).astype("int64")
    unknown = ~np.isin(lane_int, np.fromiter(roles, dtype="int64", count=len(roles)))
    if unknown.any():
        pos = int(np.flatnonzero(unknown)[0])
        raise DataFormatError(
            f"{source}: column 'Lane_ID', first bad row {pos}: lane {lane_int[pos]} has no role at site "
            f"{key!r} (documented lanes: {sorted(_SITES[key])}); pass lane_roles={{{lane_int[pos]}: ...}}"
        )

    out = pd.DataFrame(
        {
            "vehicle_id": vid,
            "t_s": t,
            "s_m": (local_y - 0.5 * length_ft) * FT_TO_M,
            "d_m": -local_x * FT_TO_M,
            "v_mps": vel * FT_TO_M,
            "a_mps2": acc * FT_TO_M,
            "lane": lane_int,
            "lane_role": _map_roles(lane_int, {k: r.value for k, r in roles.items()}, ""),
            "length_m": length_ft * FT_TO_M,
            "width_m": width_ft * FT_TO_M,
            "leader_id": np.where(preceding > 0, preceding, -1),
            "follower_id": np.where(following > 0, following, -1),
        }
    )
    # NGSIM rows are not guaranteed to be in order (the portal CSV is not sorted); order the rows so
    # that derivatives are taken along time. Duplicates survive the sort and are caught below.
    out = out.sort_values(["vehicle_id", "t_s"], kind="stable").reset_index(drop=True)
    v_id = out["vehicle_id"].to_numpy()
    t_s = out["t_s"].to_numpy()
    starts = _run_starts(v_id, t_s)
    vs = _time_derivative(out["s_m"].to_numpy(), t_s, starts)
    vd = _time_derivative(out["d_m"].to_numpy(), t_s, starts)
    single = np.isnan(vs)
    vs[single] = out["v_mps"].to_numpy()[single]
    vd[np.isnan(vd)] = 0.0
    out["vs_mps"] = vs
    out["vd_mps"] = vd
    return validate_tracks(out, source=source)


def ngsim_road(tracks: pd.DataFrame, *, source: str = "ngsim") -> Road:
    """The road of an NGSIM site, from the lane ids and positions of its tracks (:func:`read_ngsim`).

    NGSIM records lane ids but no lane markings, so the lanes are straight strips found from the data
    (:mod:`mpcmerge.data.readers.roads`). NGSIM numbers the lanes that are not ramps 1, 2, … from
    the left, side by side, so lane ``k`` spans ``[e - k w, e - (k - 1) w]``: the lane width ``w`` is
    the median, over pairs of such lanes in the data, of the step of their median ``d_m`` per lane
    number, and the left edge ``e`` the median of ``c_k + (k - 1/2) w`` over their median centres
    ``c_k``. Every lane number up to the largest is a lane (a lane nobody drove in the file is still
    one, mainline unless the tracks say otherwise). Ramp lanes (US-101 lanes 7 and 8, I-80 lane 7)
    lie right of the rightmost lane, one lane width wide. Mainline lanes span the section; the
    auxiliary lane (US-101 lane 6) and the ramps span the stations of their own samples, so the
    auxiliary lane's extent is where vehicles drive in it. A lane that is not mainline merges into
    the lane its vehicles change into most (the on-ramp into the auxiliary lane; the auxiliary lane
    into the road lane its vehicles change into most, lane 5, however many take the off-ramp); the
    off-ramp, which its vehicles leave the section in, merges into none. A single lane that is not a
    ramp is :data:`NGSIM_LANE_WIDTH_M` wide. Speed limit: :data:`NGSIM_SPEED_LIMIT_MPS`.

    Raises
    ------
    DataFormatError
        Naming ``source``: no lane that is not a ramp, lane numbers below 1, or lanes whose centres
        do not step to the right with their numbers.
    """
    roles = lane_roles(tracks)
    centre = lane_medians(tracks)
    seen = sorted(k for k in roles if roles[k] is not LaneRole.RAMP)
    if not seen:
        raise DataFormatError(f"{source}: every lane is a ramp; cannot build a road")
    if seen[0] < 1:
        raise DataFormatError(f"{source}: lane {seen[0]} is not an NGSIM lane number (1 is the leftmost)")
    c = np.array([centre[k] for k in seen])
    k_arr = np.array(seen, dtype=float)
    steps = [(c[i] - c[j]) / (k_arr[j] - k_arr[i]) for i in range(len(c)) for j in range(i + 1, len(c))]
    width = float(np.median(steps)) if steps else NGSIM_LANE_WIDTH_M
    if not width > 0:
        raise DataFormatError(
            f"{source}: the lanes' median centres do not step to the right with their numbers; cannot "
            "build a road"
        )
    edge = float(np.median(c + (k_arr - 0.5) * width))
    road_lanes = list(range(1, seen[-1] + 1))
    strips = {k: (edge - k * width, edge - (k - 1) * width) for k in road_lanes}
    for k, role in roles.items():
        if role is LaneRole.RAMP:
            strips[k] = (edge - (seen[-1] + 1) * width, edge - seen[-1] * width)
    all_roles = {**dict.fromkeys(road_lanes, LaneRole.MAINLINE), **roles}
    # the auxiliary lane merges into a lane of the road (its vehicles may also leave by the off-ramp)
    into = {k: road_lanes for k in roles if roles[k] is LaneRole.ACCELERATION}
    targets = merge_targets(tracks, [k for k in roles if roles[k] is not LaneRole.MAINLINE], into)
    return strip_road(
        strips,
        lane_extents(tracks, all_roles),
        all_roles,
        targets,
        speed_limit_mps=NGSIM_SPEED_LIMIT_MPS,
        source=source,
    )
