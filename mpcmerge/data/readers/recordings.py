"""Scenario files of one CommonRoad recording, found and joined on one clock (private).

CommonRoad publishes several files cut from one recording (planning-problem variants,
configurations): the same lanelet network and the same obstacles under the same ids, possibly over
other time windows. :func:`recordings` groups the files of a folder by recording and
:func:`join_recording` joins one group's tables, each state once
(:func:`~mpcmerge.data.readers.commonroad.read_commonroad_with_road`).
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from mpcmerge.data.readers.lanelets import LaneletLayout
from mpcmerge.road import Road

__all__ = ["Scene", "join_recording", "lanes_key", "recordings"]


@dataclass(frozen=True)
class Scene:
    """One scenario file read: its table, layout, road, time step and notes."""

    path: Path
    table: pd.DataFrame
    layout: LaneletLayout
    road: Road | None
    dt: float
    notes: list[str]


_SAME_POSITION_M = 1e-6


def lanes_key(road: Road | None) -> str:
    """The lanes of a road as text ("" for none): equal for the roads of one lanelet network."""
    return "" if road is None else json.dumps(road.to_dict()["lanes"], sort_keys=True)


def _shift(a: Scene, b: Scene) -> int | None:
    """The time shift (in steps) that makes ``b`` part of ``a``'s recording, or ``None``."""
    if a.dt != b.dt or lanes_key(a.road) != lanes_key(b.road):
        return None
    shift = _candidate_shift(a.table, b.table, a.dt)
    return shift if shift is not None and _agree(a.table, b.table, a.dt, shift) else None


def _candidate_shift(ta: pd.DataFrame, tb: pd.DataFrame, dt: float) -> int | None:
    """The time shift [steps] that puts an obstacle's first state in ``tb`` on a state of ``ta``.

    The first obstacle of both tables (by id) whose first state in ``tb`` lies at a position of the
    same id in ``ta`` gives it; ``None`` without one.
    """
    common = np.intersect1d(ta["vehicle_id"].unique(), tb["vehicle_id"].unique())
    ga, gb = ta.groupby("vehicle_id"), tb.groupby("vehicle_id")
    for vid in common:
        ra, first = ga.get_group(vid), gb.get_group(vid).iloc[0]
        hit = np.flatnonzero(
            (np.abs(ra["s_m"].to_numpy() - first["s_m"]) <= _SAME_POSITION_M)
            & (np.abs(ra["d_m"].to_numpy() - first["d_m"]) <= _SAME_POSITION_M)
        )
        if len(hit):
            offset = (float(ra["t_s"].iloc[hit[0]]) - float(first["t_s"])) / dt
            return round(offset) if math.isfinite(offset) and abs(offset) < 2.0**53 else None
    return None


def _agree(ta: pd.DataFrame, tb: pd.DataFrame, dt: float, shift: int) -> bool:
    """Whether every obstacle of both tables is at one position at the aligned times (and some are)."""
    with np.errstate(all="ignore"):
        ka_f, kb_f = np.round(ta["t_s"].to_numpy() / dt), np.round(tb["t_s"].to_numpy() / dt)
    if not (np.all(np.abs(ka_f) < 2.0**53) and np.all(np.abs(kb_f) < 2.0**53)):
        return False  # time steps beyond 2**53 are no recording's
    ka = pd.DataFrame(
        {"vehicle_id": ta["vehicle_id"], "k": ka_f.astype("int64"), "s": ta["s_m"], "d": ta["d_m"]}
    )
    kb = pd.DataFrame(
        {"vehicle_id": tb["vehicle_id"], "k": kb_f.astype("int64") + shift, "s": tb["s_m"], "d": tb["d_m"]}
    )
    both = ka.merge(kb, on=["vehicle_id", "k"])
    if both.empty:
        return False
    far = np.maximum(np.abs(both["s_x"] - both["s_y"]), np.abs(both["d_x"] - both["d_y"]))
    return float(far.max()) <= _SAME_POSITION_M


def recordings(scenes: Sequence[Scene]) -> list[list[int]]:
    """Indices of the files of each recording, in file order (a file joins the first group it fits)."""
    groups: list[list[int]] = []
    for i, scene in enumerate(scenes):
        for members in groups:
            if _shift(scenes[members[0]], scene) is not None:
                members.append(i)
                break
        else:
            groups.append([i])
    return groups


def join_recording(scenes: Sequence[Scene]) -> pd.DataFrame:
    """The files of one recording as one table, on the first file's time steps, each state once."""
    first = scenes[0]
    if len(scenes) == 1:  # one file: its table as it was read
        return first.table
    dt = first.dt
    parts = []
    for sc in scenes:
        shift = 0 if sc is first else _shift(first, sc)
        steps = np.round(sc.table["t_s"].to_numpy() / dt).astype("int64") + int(shift or 0)
        parts.append(sc.table.assign(t_s=steps * dt, _k=steps))
    joined = pd.concat(parts, ignore_index=True) if len(parts) > 1 else parts[0]
    joined = joined.drop_duplicates(["vehicle_id", "_k"], keep="first")
    k0 = int(joined["_k"].min())
    if k0 < 0:  # a later file began before the first one
        joined = joined.assign(t_s=(joined["_k"] - k0) * dt)
    return joined.drop(columns="_k").sort_values(["vehicle_id", "t_s"], kind="stable", ignore_index=True)
