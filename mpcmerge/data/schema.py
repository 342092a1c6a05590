"""The canonical track table every reader produces, and its validation.

One row per (vehicle, time), SI units:

| column | dtype | meaning |
|---|---|---|
| vehicle_id | int64 | vehicle identifier, unique within one data set |
| t_s | float64 | time [s] (the data set's own clock; sampling rate is read from the data) |
| s_m | float64 | longitudinal station of the vehicle's centre along the mainline [m], increasing downstream |
| d_m | float64 | lateral offset of the centre [m], positive to the left, from a per-site line (1) |
| v_mps | float64 | speed [m/s] (magnitude of the velocity) |
| vs_mps | float64 | longitudinal velocity [m/s] (along s) |
| vd_mps | float64 | lateral velocity [m/s] (along d, positive to the left) |
| a_mps2 | float64 | longitudinal acceleration [m/s^2] |
| lane | int64 | lane number; its meaning is documented per site (see the readers) |
| lane_role | str | one of :class:`mpcmerge.types.LaneRole` values |
| length_m | float64 | vehicle length [m] |
| width_m | float64 | vehicle width [m] |

(1) documented by each reader; for SUMO the boundary between the acceleration lane and the rightmost
mainline lane.

Optional columns: ``leader_id`` and ``follower_id`` (int64, ``-1`` where there is none) and
``population`` (str, ground-truth driver population where a simulator knows it, else ``""``).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd

from mpcmerge.exceptions import DataFormatError
from mpcmerge.types import LaneRole, Population

__all__ = [
    "FLOAT_COLUMNS",
    "INT_COLUMNS",
    "MAX_PLAUSIBLE_SPEED_MPS",
    "OPTIONAL_COLUMNS",
    "REQUIRED_COLUMNS",
    "empty_tracks",
    "sampling_interval_s",
    "validate_tracks",
]

REQUIRED_COLUMNS: tuple[str, ...] = (
    "vehicle_id",
    "t_s",
    "s_m",
    "d_m",
    "v_mps",
    "vs_mps",
    "vd_mps",
    "a_mps2",
    "lane",
    "lane_role",
    "length_m",
    "width_m",
)
OPTIONAL_COLUMNS: tuple[str, ...] = ("leader_id", "follower_id", "population")
FLOAT_COLUMNS: tuple[str, ...] = (
    "t_s",
    "s_m",
    "d_m",
    "v_mps",
    "vs_mps",
    "vd_mps",
    "a_mps2",
    "length_m",
    "width_m",
)
INT_COLUMNS: tuple[str, ...] = ("vehicle_id", "lane", "leader_id", "follower_id")

MAX_PLAUSIBLE_SPEED_MPS = 90.0
"""Speeds above this (324 km/h) mean the units are wrong, typically feet or km/h read as metres."""
MAX_PLAUSIBLE_LENGTH_M = 40.0
"""Vehicle lengths above this mean the units are wrong (a 25 m truck in feet is 82)."""

_VALID_ROLES = frozenset(r.value for r in LaneRole)
_VALID_POPULATIONS = frozenset([p.value for p in Population] + [""])


def empty_tracks() -> pd.DataFrame:
    """Return an empty table with the canonical columns and dtypes (useful for concatenation)."""
    cols: dict[str, pd.Series] = {}
    for c in REQUIRED_COLUMNS + OPTIONAL_COLUMNS:
        if c in FLOAT_COLUMNS:
            cols[c] = pd.Series([], dtype="float64")
        elif c in INT_COLUMNS:
            cols[c] = pd.Series([], dtype="int64")
        else:
            cols[c] = pd.Series([], dtype="object")
    return pd.DataFrame(cols)


def _where(source: str, column: str, pos: int, df: pd.DataFrame) -> str:
    row = df.iloc[pos]
    extra = ""
    if "vehicle_id" in df.columns and "t_s" in df.columns:
        extra = f" (vehicle_id={row['vehicle_id']}, t_s={row['t_s']})"
    return f"{source}: column '{column}', first bad row {pos}{extra}"


def validate_tracks(
    df: pd.DataFrame,
    source: str = "<table>",
    *,
    require: Sequence[str] = REQUIRED_COLUMNS,
) -> pd.DataFrame:
    """Check a track table against the canonical schema and return it with canonical dtypes.

    Parameters
    ----------
    df
        Candidate track table, one row per (vehicle, time).
    source
        Name of the file or reader the table came from; it is quoted in every error message.
    require
        Columns that must be present (default: all of :data:`REQUIRED_COLUMNS`).

    Returns
    -------
    pandas.DataFrame
        A copy with canonical dtypes, optional columns filled (``-1`` ids, ``""`` population),
        sorted by ``(vehicle_id, t_s)`` with a fresh ``RangeIndex``.

    Raises
    ------
    DataFormatError
        On an empty table, a missing column, a non-finite or non-numeric value, an unknown
        ``lane_role`` or ``population``, a duplicate (vehicle, time) row, time that does not
        increase within a vehicle, or impossible units (speed above 90 m/s, length above 40 m).
        The message names ``source``, the column and the first bad row (0-based position in the
        table as given).
    """
    if df is None or len(df) == 0:
        raise DataFormatError(f"{source}: the track table is empty (no rows); expected at least one row")
    missing = [c for c in require if c not in df.columns]
    if missing:
        raise DataFormatError(
            f"{source}: missing column(s) {missing}; expected the canonical columns "
            f"{list(REQUIRED_COLUMNS)} (see mpcmerge.data.schema)"
        )
    out = df.reset_index(drop=True).copy()
    for c in FLOAT_COLUMNS + INT_COLUMNS:
        if c not in out.columns:
            continue
        values = pd.to_numeric(out[c], errors="coerce")
        bad = ~np.isfinite(values.to_numpy(dtype="float64", na_value=np.nan))
        if bad.any():
            pos = int(np.flatnonzero(bad)[0])
            raise DataFormatError(
                f"{_where(source, c, pos, out)}: value {out[c].iloc[pos]!r} is not a finite number"
            )
        if c in INT_COLUMNS:
            as_float = values.to_numpy(dtype="float64")
            frac = as_float != np.round(as_float)
            if frac.any():
                pos = int(np.flatnonzero(frac)[0])
                raise DataFormatError(
                    f"{_where(source, c, pos, out)}: value {out[c].iloc[pos]!r} is not an integer"
                )
            out[c] = as_float.astype("int64")
        else:
            out[c] = values.astype("float64")
    roles = out["lane_role"].astype(str) if "lane_role" in out.columns else None
    if roles is not None:
        bad_role = ~roles.isin(_VALID_ROLES).to_numpy()
        if bad_role.any():
            pos = int(np.flatnonzero(bad_role)[0])
            raise DataFormatError(
                f"{_where(source, 'lane_role', pos, out)}: {roles.iloc[pos]!r} is not a lane role; "
                f"expected one of {sorted(_VALID_ROLES)}"
            )
        out["lane_role"] = roles
    for c in ("v_mps", "vs_mps", "vd_mps"):
        if c in out.columns:
            too_fast = (out[c].abs() > MAX_PLAUSIBLE_SPEED_MPS).to_numpy()
            if too_fast.any():
                pos = int(np.flatnonzero(too_fast)[0])
                raise DataFormatError(
                    f"{_where(source, c, pos, out)}: speed {out[c].iloc[pos]:.1f} m/s exceeds "
                    f"{MAX_PLAUSIBLE_SPEED_MPS:.0f} m/s; the units look wrong (feet or km/h read as "
                    "metres?). Convert to SI before validation"
                )
    if "length_m" in out.columns:
        too_long = (out["length_m"] > MAX_PLAUSIBLE_LENGTH_M).to_numpy() | (out["length_m"] <= 0).to_numpy()
        if too_long.any():
            pos = int(np.flatnonzero(too_long)[0])
            raise DataFormatError(
                f"{_where(source, 'length_m', pos, out)}: vehicle length {out['length_m'].iloc[pos]:.2f} m "
                f"is outside (0, {MAX_PLAUSIBLE_LENGTH_M:.0f}] m; the units look wrong (feet read as metres?)"
            )
    if "vehicle_id" in out.columns and "t_s" in out.columns:
        vid = out["vehicle_id"].to_numpy()
        t = out["t_s"].to_numpy()
        dup = pd.DataFrame({"v": vid, "t": t}).duplicated().to_numpy()
        if dup.any():
            pos = int(np.flatnonzero(dup)[0])
            raise DataFormatError(
                f"{_where(source, 't_s', pos, out)}: duplicate (vehicle_id, t_s) row; each vehicle may "
                "have one row per time"
            )
        # time must increase within each vehicle in the order given (rows of one vehicle need not
        # be contiguous: a stable sort by vehicle keeps their order)
        order = np.argsort(vid, kind="stable")
        vs, ts = vid[order], t[order]
        non_increasing = (vs[1:] == vs[:-1]) & (np.diff(ts) <= 0)
        if non_increasing.any():
            pos = int(order[np.flatnonzero(non_increasing)[0] + 1])
            raise DataFormatError(
                f"{_where(source, 't_s', pos, out)}: time does not increase within vehicle "
                f"{vid[pos]}; rows of one vehicle must be in increasing time order"
            )
    for c in ("leader_id", "follower_id"):
        if c not in out.columns:
            out[c] = np.int64(-1)
    if "population" not in out.columns:
        out["population"] = ""
    pop = out["population"].fillna("").astype(str)
    bad_pop = ~pop.isin(_VALID_POPULATIONS).to_numpy()
    if bad_pop.any():
        pos = int(np.flatnonzero(bad_pop)[0])
        raise DataFormatError(
            f"{_where(source, 'population', pos, out)}: {pop.iloc[pos]!r} is not a population; "
            f"expected one of {sorted(_VALID_POPULATIONS)}"
        )
    out["population"] = pop
    cols = list(REQUIRED_COLUMNS) + list(OPTIONAL_COLUMNS)
    extra = [c for c in out.columns if c not in cols]
    out = out[cols + extra].sort_values(["vehicle_id", "t_s"], kind="stable").reset_index(drop=True)
    return out


def sampling_interval_s(df: pd.DataFrame) -> float:
    """Median time step of a track table [s], read from the data (never assumed).

    Raises
    ------
    DataFormatError
        If no vehicle has two or more samples.
    """
    dts = df.groupby("vehicle_id", sort=False)["t_s"].diff().dropna()
    if dts.empty:
        raise DataFormatError("cannot infer the sampling interval: no vehicle has two or more samples")
    return float(np.median(dts.to_numpy()))
