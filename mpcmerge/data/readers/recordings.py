"""Scenario files of one CommonRoad recording, found and joined on one clock (private).

CommonRoad publishes several files cut from one recording (planning-problem variants,
configurations): the same lanelet network and the same obstacles under the same ids, possibly over
other time windows. :func:`recordings` groups the files of a folder by recording and
:func:`join_recording` joins one group's tables, each state once
(:func:`~mpcmerge.data.readers.commonroad.read_commonroad_with_road`).
"""

from __future__ import annotations

import json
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
    if a.dt != b.dt or (a.road is None) != (b.road is None):
        return None
    if lanes_key(a.road) != lanes_key(b.road):
        return None
    ta, tb = a.table, b.table
    common = np.intersect1d(ta["vehicle_id"].unique(), tb["vehicle_id"].unique())
    if not len(common):
        return None
    ga, gb = ta.groupby("vehicle_id"), tb.groupby("vehicle_id")
    shift = None
    for vid in common:
        ra, first = ga.get_group(vid), gb.get_group(vid).iloc[0]
        hit = np.flatnonzero(
            (np.abs(ra["s_m"].to_numpy() - first["s_m"]) <= _SAME_POSITION_M)
            & (np.abs(ra["d_m"].to_numpy() - first["d_m"]) <= _SAME_POSITION_M)
        )
        if len(hit):
            shift = round((float(ra["t_s"].iloc[hit[0]]) - float(first["t_s"])) / a.dt)
            break
    if shift is None:
        return None
    # every obstacle of both files must agree at the aligned times
    steps_a = np.round(ta["t_s"].to_numpy() / a.dt).astype("int64")
    steps_b = np.round(tb["t_s"].to_numpy() / b.dt).astype("int64") + shift
    ka = pd.DataFrame({"vehicle_id": ta["vehicle_id"], "k": steps_a, "s": ta["s_m"], "d": ta["d_m"]})
    kb = pd.DataFrame({"vehicle_id": tb["vehicle_id"], "k": steps_b, "s": tb["s_m"], "d": tb["d_m"]})
    both = ka.merge(kb, on=["vehicle_id", "k"])
    if both.empty:
        return None
    far = np.maximum(np.abs(both["s_x"] - both["s_y"]), np.abs(both["d_x"] - both["d_y"]))
    return shift if float(far.max()) <= _SAME_POSITION_M else None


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
