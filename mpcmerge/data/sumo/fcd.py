"""Reader for SUMO floating-car-data (FCD) XML output (``sumo --fcd-output file.xml``)."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pandas as pd

from mpcmerge.data.sumo.runner import lane_table, sumo_to_tracks
from mpcmerge.data.sumo.scenario import ScenarioConfig
from mpcmerge.exceptions import DataFormatError
from mpcmerge.types import LaneRole, Population

__all__ = ["read_route_types", "read_sumo_fcd"]

_REQUIRED = ("id", "x", "y", "angle", "speed", "lane")


def read_route_types(path: str | Path) -> dict[str, tuple[float, float, Population | None]]:
    """Vehicle id -> (length [m], width [m], population) from a SUMO route file.

    Reads each ``<vehicle type=…>``'s ``<vType length width>`` and its ``<param key="population">``
    (written by :func:`mpcmerge.data.sumo.scenario.write_routes`). Missing dimensions are SUMO's
    passenger-car defaults (5.0 m x 1.8 m).

    Raises
    ------
    DataFormatError
        If the file is not valid XML or a vehicle names an undefined type.
    """
    path = Path(path)
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise DataFormatError(f"{path}: not valid XML ({exc})") from exc
    types: dict[str, tuple[float, float, Population | None]] = {}
    for vt in root.iter("vType"):
        pop = None
        for par in vt.iter("param"):
            if par.get("key") == "population":
                pop = Population(par.get("value", ""))
        types[vt.get("id", "")] = (float(vt.get("length", 5.0)), float(vt.get("width", 1.8)), pop)
    out: dict[str, tuple[float, float, Population | None]] = {}
    for veh in root.iter("vehicle"):
        tid = veh.get("type", "DEFAULT_VEHTYPE")
        if tid not in types:
            raise DataFormatError(f"{path}: vehicle {veh.get('id')!r} uses undefined vType {tid!r}")
        out[veh.get("id", "")] = types[tid]
    return out


def read_sumo_fcd(
    path: str | Path,
    cfg: ScenarioConfig | None = None,
    *,
    routes: str | Path | None = None,
    lanes: Mapping[str, tuple[int, LaneRole]] | None = None,
    populations: Mapping[str, Population] | None = None,
    default_length_m: float = 4.6,
    default_width_m: float = 1.8,
) -> pd.DataFrame:
    """Read an FCD XML file into the canonical track table.

    Parameters
    ----------
    path
        FCD XML file. Each ``<timestep time=…>`` holds ``<vehicle id x y angle speed lane …/>``
        elements. Optional attributes used where present: ``acceleration``, ``speedLat``
        (``--fcd-output.acceleration``, ``--fcd-output.attributes speedLat``), ``length``,
        ``width``; otherwise acceleration and lateral speed are differentiated from the data and
        the default dimensions are used. Use ``--precision 6`` for exact positions.
    cfg
        The scenario the file was simulated with (default :class:`ScenarioConfig`): it gives the
        reference line of ``d`` (``y = cfg.boundary_y_m``) and, unless ``lanes`` is given, the
        lane numbering.
    routes
        The route file of the run: vehicle lengths, widths and populations are read from it
        (:func:`read_route_types`); they override ``populations`` and the defaults.
    lanes
        SUMO lane id -> (lane number, lane role), for FCD files of other networks.
    populations
        SUMO vehicle id -> ground-truth population, if known.
    default_length_m
        Vehicle length when the file does not record it [m].
    default_width_m
        Vehicle width when the file does not record it [m].

    Returns
    -------
    pandas.DataFrame
        The validated canonical track table. Vehicle ids must be integers (as in the files this
        library simulates).

    Raises
    ------
    DataFormatError
        If the file is not FCD XML, is empty, lacks a required attribute, or holds a vehicle id
        that is not an integer.
    """
    path = Path(path)
    cfg = cfg or ScenarioConfig()
    lanes = dict(lanes) if lanes is not None else lane_table(cfg)
    rows: dict[str, list[str]] = {k: [] for k in (*_REQUIRED, "acceleration", "speedLat", "length", "width")}
    times: list[float] = []
    try:
        root_seen = False
        for _, elem in ET.iterparse(path, events=("end",)):
            if elem.tag == "timestep":
                root_seen = True
                t = float(elem.get("time", "nan"))
                for veh in elem.iter("vehicle"):
                    for k in _REQUIRED:
                        val = veh.get(k)
                        if val is None:
                            raise DataFormatError(
                                f"{path}: <vehicle> at time {t} lacks the attribute {k!r}; FCD files "
                                f"need {list(_REQUIRED)}"
                            )
                        rows[k].append(val)
                    for k in ("acceleration", "speedLat", "length", "width"):
                        rows[k].append(veh.get(k, ""))
                    times.append(t)
                elem.clear()
            elif elem.tag == "fcd-export":
                root_seen = True
    except ET.ParseError as exc:
        raise DataFormatError(f"{path}: not valid XML ({exc})") from exc
    if not root_seen:
        raise DataFormatError(f"{path}: not an FCD file (no <fcd-export>/<timestep> elements)")
    if not times:
        raise DataFormatError(f"{path}: the FCD file holds no vehicle states (empty)")
    raw = pd.DataFrame({"id": rows["id"], "t": np.asarray(times)})
    for k in ("x", "y", "angle", "speed"):
        raw[k] = pd.to_numeric(pd.Series(rows[k]), errors="coerce")
    raw["lane_id"] = rows["lane"]
    bad_id = ~raw["id"].str.fullmatch(r"-?\d+")
    if bad_id.any():
        pos = int(np.flatnonzero(bad_id.to_numpy())[0])
        raise DataFormatError(
            f"{path}: column 'id', first bad row {pos}: vehicle id {raw['id'].iloc[pos]!r} is not an integer"
        )
    raw = raw.sort_values(
        ["id", "t"], kind="stable", key=lambda c: c.astype(float) if c.name == "t" else c.astype(int)
    )
    pops = {str(k): v for k, v in (populations or {}).items()}
    dims: dict[str, tuple[float, float]] = {}
    if routes is not None:
        for vid, (length, width, pop) in read_route_types(routes).items():
            dims[vid] = (length, width)
            if pop is not None:
                pops[vid] = pop
    for j, (k, default) in enumerate((("length", default_length_m), ("width", default_width_m))):
        col = pd.to_numeric(pd.Series(rows[k]), errors="coerce").reindex(raw.index)
        from_routes = raw["id"].map(lambda v, j=j: dims[v][j] if v in dims else np.nan)
        raw[k] = col.fillna(from_routes).fillna(default).to_numpy()
    acc = pd.to_numeric(pd.Series(rows["acceleration"]), errors="coerce").reindex(raw.index)
    lat = pd.to_numeric(pd.Series(rows["speedLat"]), errors="coerce").reindex(raw.index)
    grp = raw.groupby("id", sort=False)
    if acc.isna().any():
        acc = acc.fillna(grp["speed"].transform(lambda v: _derivative(v, raw.loc[v.index, "t"])))
    if lat.isna().any():
        lat = lat.fillna(grp["y"].transform(lambda v: _derivative(v, raw.loc[v.index, "t"])))
    raw["accel"] = acc.to_numpy()
    raw["speed_lat"] = lat.to_numpy()
    raw = raw.reset_index(drop=True)
    tracks, _ = sumo_to_tracks(raw, cfg, pops, source=str(path), lanes=lanes)
    return tracks


def _derivative(values: pd.Series, t: pd.Series) -> pd.Series:
    if len(values) < 2:
        return pd.Series(np.zeros(len(values)), index=values.index)
    return pd.Series(np.gradient(values.to_numpy(float), t.to_numpy(float)), index=values.index)
