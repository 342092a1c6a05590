"""Helpers shared by the reader modules (private)."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np
import pandas as pd

from mpcmerge.exceptions import DataFormatError
from mpcmerge.types import LaneRole


def _read_csv(path: Any, source: str, **kwargs: Any) -> pd.DataFrame:
    """Read a CSV file; an empty file (no header, or a header and no rows) is a DataFormatError."""
    try:
        df = pd.read_csv(path, **kwargs)
    except pd.errors.EmptyDataError:
        raise DataFormatError(f"{source}: the file is empty (no header and no rows)") from None
    except pd.errors.ParserError as exc:
        raise DataFormatError(f"{source}: not a readable CSV file ({exc})") from None
    if len(df) == 0:
        raise DataFormatError(f"{source}: the file has a header but no data rows")
    return df


def _require_columns(df: pd.DataFrame, columns: tuple[str, ...], source: str, layout: str) -> None:
    """Raise a DataFormatError naming every missing column and the layout that was expected."""
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise DataFormatError(
            f"{source}: missing column(s) {missing} of the {layout} layout; found columns {list(df.columns)}"
        )


def _numeric(df: pd.DataFrame, column: str, source: str) -> np.ndarray:
    """Return ``df[column]`` as float64, or raise naming the file, the column and the first bad row."""
    raw = df[column]
    values = pd.to_numeric(raw, errors="coerce").to_numpy(dtype="float64", na_value=np.nan)
    bad = ~np.isfinite(values)
    if bad.any():
        pos = int(np.flatnonzero(bad)[0])
        raise DataFormatError(
            f"{source}: column '{column}', first bad row {pos} (0-based data row): value "
            f"{raw.iloc[pos]!r} is not a finite number"
        )
    return values


def _map_roles(lane: np.ndarray, roles: Mapping[int, str], default: str) -> np.ndarray:
    """Lane role string of every row: ``roles[lane]``, or ``default`` for lanes not in ``roles``."""
    mapped = pd.Series(np.asarray(lane, dtype="int64")).map(dict(roles)).to_numpy(dtype=object)
    return np.where(pd.isna(mapped), default, mapped)


def _run_starts(vehicle: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Mark the first row of every contiguous run of samples of one vehicle.

    Rows must be sorted by (vehicle, time). A new run starts where the vehicle changes or where the
    time step exceeds 1.5 times the data's own nominal step (the median positive step within
    vehicles): a gap means the identifier was reused for a different, later vehicle, and no
    derivative may be taken across it.
    """
    n = len(t)
    starts = np.ones(n, dtype=bool)
    if n < 2:
        return starts
    same = vehicle[1:] == vehicle[:-1]
    dt = np.diff(t)
    positive = dt[same & (dt > 0)]
    if positive.size:
        nominal = float(np.median(positive))
        starts[1:] = ~same | (dt > 1.5 * nominal)
    else:
        starts[1:] = ~same
    return starts


def _time_derivative(x: np.ndarray, t: np.ndarray, run_start: np.ndarray) -> np.ndarray:
    """Centred differences of ``x`` over ``t`` within each run; one-sided at run ends.

    Returns NaN for runs of a single sample (no derivative can be taken); callers fill those.
    For uniform sampling this equals :func:`numpy.gradient` applied per run.
    """
    n = len(x)
    idx = np.arange(n)
    has_prev = ~run_start
    has_next = np.zeros(n, dtype=bool)
    has_next[:-1] = ~run_start[1:]
    lo = np.where(has_prev, idx - 1, idx)
    hi = np.where(has_next, idx + 1, idx)
    dt = t[hi] - t[lo]
    out = np.full(n, np.nan)
    ok = dt > 0
    out[ok] = (x[hi][ok] - x[lo][ok]) / dt[ok]
    return out


MIN_SHARE = 0.5
"""Share of a lane's vehicles that must leave it by a change to the left (and at most that may
enter it by a lane change) for the lane to be an acceleration lane (:func:`infer_merge_lanes`)."""


def infer_merge_lanes(
    vehicle: np.ndarray,
    lane: np.ndarray,
    change: np.ndarray,
    *,
    candidates: Iterable[int] | None = None,
) -> tuple[dict[int, str], dict[int, str]]:
    """Acceleration and ramp lanes found from where vehicles come from and where they go.

    Parameters
    ----------
    vehicle, lane
        Per row, sorted by (vehicle, time): the vehicle and its lane.
    change
        Per row: how the vehicle came into this row's lane from the previous row's: ``1`` a lane
        change to the left, ``-1`` to the right, ``0`` along the road (a successor lanelet) or no
        change of lane. Ignored where the vehicle or the lane does not change.
    candidates
        Only these lanes may be acceleration lanes (``None``: any).

    Returns
    -------
    (roles, why)
        Lane → role value (``"acceleration"`` or ``"ramp"``) for the lanes found, and lane → reason.

    Notes
    -----
    A lane is an **acceleration lane** when at least :data:`MIN_SHARE` of the vehicles seen in it leave
    it by a change to the left, and fewer than that share came into it by a lane change (vehicles
    come into it along the road, from a ramp or from outside the recording). A lane is a **ramp** when
    it is not one and at least that share of its vehicles go from it along the road, without a lane
    change, into an acceleration lane or another ramp (repeated until nothing changes).
    """
    vid = np.asarray(vehicle)
    ln = np.asarray(lane, dtype="int64")
    kind = np.asarray(change, dtype="int64")
    same_vehicle = np.r_[False, vid[1:] == vid[:-1]]
    moved = same_vehicle & np.r_[False, ln[1:] != ln[:-1]]
    idx = np.flatnonzero(moved)
    frm, to, how = ln[idx - 1], ln[idx], kind[idx]
    seen: dict[int, set[int]] = {}
    for v, lane_id in set(zip(vid.tolist(), ln.tolist(), strict=True)):
        seen.setdefault(lane_id, set()).add(v)
    exits_left: dict[int, set[int]] = {}
    entries_changed: dict[int, set[int]] = {}
    along: dict[int, dict[int, set[int]]] = {}  # from lane -> to lane -> vehicles
    for v, a, b, h in zip(vid[idx].tolist(), frm.tolist(), to.tolist(), how.tolist(), strict=True):
        if h == 1:
            exits_left.setdefault(a, set()).add(v)
        if h != 0:
            entries_changed.setdefault(b, set()).add(v)
        else:
            along.setdefault(a, {}).setdefault(b, set()).add(v)
    allowed = set(seen) if candidates is None else {int(c) for c in candidates} & set(seen)
    roles: dict[int, str] = {}
    why: dict[int, str] = {}
    for lane_id in sorted(allowed):
        n = len(seen[lane_id])
        left = len(exits_left.get(lane_id, ())) / n
        changed_in = len(entries_changed.get(lane_id, ())) / n
        if left >= MIN_SHARE and changed_in < MIN_SHARE:
            roles[lane_id] = LaneRole.ACCELERATION.value
            why[lane_id] = (
                f"{left:.0%} of its {n} vehicles leave it to the left, "
                f"{changed_in:.0%} came in by a lane change"
            )
    grown = True
    while grown:  # ramps: they lead along the road into an acceleration lane or a ramp
        grown = False
        for lane_id in sorted(set(seen) - set(roles)):
            n = len(seen[lane_id])
            into = set().union(*(vs for b, vs in along.get(lane_id, {}).items() if b in roles))
            changed_in = len(entries_changed.get(lane_id, ())) / n
            if len(into) / n >= MIN_SHARE and changed_in < MIN_SHARE:
                roles[lane_id] = LaneRole.RAMP.value
                why[lane_id] = (
                    f"{len(into) / n:.0%} of its {n} vehicles go on into an acceleration lane or a ramp"
                )
                grown = True
    return roles, why
