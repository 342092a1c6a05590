"""Reader for SUMO floating-car-data (FCD) XML output (``sumo --fcd-output file.xml``)."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pandas as pd

from mpcmerge.data.readers._common import MAX_ID, _check_text, _guard, _numeric
from mpcmerge.data.sumo.runner import lane_table, sumo_to_tracks
from mpcmerge.data.sumo.scenario import ScenarioConfig
from mpcmerge.exceptions import DataFormatError
from mpcmerge.types import LaneRole, Population

__all__ = ["read_route_types", "read_sumo_fcd"]

_REQUIRED = ("id", "x", "y", "angle", "speed", "lane")
_OPTIONAL = ("acceleration", "speedLat", "length", "width")
_POPULATIONS = frozenset(p.value for p in Population)


def read_route_types(path: str | Path) -> dict[str, tuple[float, float, Population | None]]:
    """Vehicle id -> (length [m], width [m], population) from a SUMO route file.

    Reads each ``<vehicle type=…>``'s ``<vType length width>`` and its ``<param key="population">``
    (written by :func:`mpcmerge.data.sumo.scenario.write_routes`). Missing dimensions are SUMO's
    passenger-car defaults (5.0 m x 1.8 m).

    Raises
    ------
    DataFormatError
        If the file is not UTF-8 text or not valid XML, a vehicle names an undefined type, a vType's
        length or width is not a positive number, or a population is unknown.
    """
    path = Path(path)
    source = str(path)
    _check_text(path, source, xml=True)
    with _guard(source):
        try:
            root = ET.parse(path).getroot()
        except ET.ParseError as exc:
            raise DataFormatError(f"{path}: not valid XML ({exc})") from exc
        types: dict[str, tuple[float, float, Population | None]] = {}
        for vt in root.iter("vType"):
            pop = None
            tid = vt.get("id", "")
            for par in vt.iter("param"):
                if par.get("key") == "population":
                    value = par.get("value", "")
                    if value not in _POPULATIONS:
                        raise DataFormatError(
                            f"{path}: <vType id={tid!r}>: population {value!r} is not one of "
                            f"{sorted(_POPULATIONS)}"
                        )
                    pop = Population(value)
            size = tuple(
                _attribute_number(vt.get(k), default, f"<vType id={tid!r}> attribute {k!r}", source)
                for k, default in (("length", 5.0), ("width", 1.8))
            )
            types[tid] = (size[0], size[1], pop)
        out: dict[str, tuple[float, float, Population | None]] = {}
        for veh in root.iter("vehicle"):
            tid = veh.get("type", "DEFAULT_VEHTYPE")
            if tid not in types:
                raise DataFormatError(f"{path}: vehicle {veh.get('id')!r} uses undefined vType {tid!r}")
            out[veh.get("id", "")] = types[tid]
        return out


def _attribute_number(text: str | None, default: float, what: str, source: str) -> float:
    """A positive finite number from an XML attribute (``default`` where it is absent)."""
    if text is None:
        return default
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        raise DataFormatError(f"{source}: {what}: {text!r} is not a positive finite number")
    return value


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
        If the file is not UTF-8 text (unless its XML declaration names another encoding), is not
        FCD XML, is empty, lacks a required attribute, holds a time or an attribute that is not a
        finite number, two states of one vehicle at one time, or a vehicle id that is not an integer
        (of at most 2**53 in magnitude); or the table fails
        :func:`~mpcmerge.data.schema.validate_tracks`. Every message names the file. Any other
        exception while reading the content becomes a DataFormatError naming the file (the original
        chained).
    """
    path = Path(path)
    source = str(path)
    cfg = cfg or ScenarioConfig()
    lanes = dict(lanes) if lanes is not None else lane_table(cfg)
    _check_text(path, source, xml=True)
    with _guard(source):
        raw = _parse_fcd(path, source)
        pops = {str(k): v for k, v in (populations or {}).items()}
        dims: dict[str, tuple[float, float]] = {}
        if routes is not None:
            for vid, (length, width, pop) in read_route_types(routes).items():
                dims[vid] = (length, width)
                if pop is not None:
                    pops[vid] = pop
        for j, (k, default) in enumerate((("length", default_length_m), ("width", default_width_m))):
            from_routes = raw["id"].map(lambda v, j=j: dims[v][j] if v in dims else np.nan)
            raw[k] = raw[k].fillna(from_routes).fillna(default).to_numpy()
        grp = raw.groupby("id", sort=False)
        with np.errstate(all="ignore"):  # overflow of absurd values: inf, refused by validation
            acc = raw["acceleration"]
            if acc.isna().any():
                acc = acc.fillna(grp["speed"].transform(lambda v: _derivative(v, raw.loc[v.index, "t"])))
            lat = raw["speedLat"]
            if lat.isna().any():
                lat = lat.fillna(grp["y"].transform(lambda v: _derivative(v, raw.loc[v.index, "t"])))
            raw["accel"] = acc.to_numpy()
            raw["speed_lat"] = lat.to_numpy()
            raw = raw.drop(columns=["acceleration", "speedLat"]).reset_index(drop=True)
            tracks, _ = sumo_to_tracks(raw, cfg, pops, source=source, lanes=lanes)
        return tracks


def _parse_fcd(path: Path, source: str) -> pd.DataFrame:
    """The vehicle states of an FCD file, checked, sorted by (vehicle, time).

    Columns ``id`` (str), ``t``, ``x``, ``y``, ``angle``, ``speed`` (finite floats), ``lane_id``
    (str), and ``acceleration``, ``speedLat``, ``length``, ``width`` (NaN where the file does not
    record them).
    """
    rows: dict[str, list[str]] = {k: [] for k in (*_REQUIRED, *_OPTIONAL)}
    times: list[float] = []
    try:
        root_seen = False
        n_steps = 0
        for _, elem in ET.iterparse(path, events=("end",)):
            if elem.tag == "timestep":
                root_seen = True
                text = elem.get("time")
                t = _time_value(text, n_steps, source)
                n_steps += 1
                for veh in elem.iter("vehicle"):
                    for k in _REQUIRED:
                        val = veh.get(k)
                        if val is None:
                            raise DataFormatError(
                                f"{path}: <vehicle> at time {t} lacks the attribute {k!r}; FCD files "
                                f"need {list(_REQUIRED)}"
                            )
                        rows[k].append(val)
                    for k in _OPTIONAL:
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
    raw = pd.DataFrame({"id": pd.Series(rows["id"], dtype=object), "t": np.asarray(times)})
    bad_id = ~raw["id"].str.fullmatch(r"-?\d+").to_numpy(dtype=bool)
    long_id = ~bad_id & (raw["id"].str.len().to_numpy() > 15)  # may exceed MAX_ID
    if long_id.any():
        bad_id[long_id] = [abs(int(v)) > MAX_ID for v in raw["id"][long_id]]
    if bad_id.any():
        pos = int(np.flatnonzero(bad_id)[0])
        raise DataFormatError(
            f"{path}: column 'id', first bad row {pos}: vehicle id {raw['id'].iloc[pos]!r} is not an "
            "integer of at most 2**53 in magnitude"
        )
    attrs = pd.DataFrame({k: rows[k] for k in ("x", "y", "angle", "speed")})
    for k in ("x", "y", "angle", "speed"):
        raw[k] = _numeric(attrs, k, source)
    raw["lane_id"] = rows["lane"]
    for k in _OPTIONAL:
        text = pd.Series(rows[k], dtype=object)
        values = pd.to_numeric(text.where(text != ""), errors="coerce").to_numpy(dtype="float64")
        bad = (text != "").to_numpy() & ~np.isfinite(values)
        if bad.any():
            pos = int(np.flatnonzero(bad)[0])
            raise DataFormatError(
                f"{path}: column {k!r}, first bad row {pos}: value {text.iloc[pos]!r} of vehicle "
                f"{raw['id'].iloc[pos]!r} at time {raw['t'].iloc[pos]} is not a finite number"
            )
        raw[k] = values
    ids = raw["id"].map(int)
    dup = pd.DataFrame({"id": ids, "t": raw["t"]}).duplicated().to_numpy()
    if dup.any():
        pos = int(np.flatnonzero(dup)[0])
        raise DataFormatError(
            f"{path}: column 'time', first bad row {pos}: vehicle {raw['id'].iloc[pos]!r} has a second "
            f"state at time {raw['t'].iloc[pos]}; each vehicle may have one state per time step"
        )
    order = np.lexsort((raw["t"].to_numpy(), ids.to_numpy()))
    return raw.iloc[order]


def _time_value(text: str | None, index: int, source: str) -> float:
    """The ``time`` attribute of the ``index``-th ``<timestep>`` as a finite float."""
    try:
        t = float(text) if text is not None else math.nan
    except ValueError:
        t = math.nan
    if not math.isfinite(t):
        raise DataFormatError(
            f"{source}: <timestep> {index} (0-based): time {text!r} is not a finite number of seconds"
        )
    return t


def _derivative(values: pd.Series, t: pd.Series) -> pd.Series:
    if len(values) < 2:
        return pd.Series(np.zeros(len(values)), index=values.index)
    return pd.Series(np.gradient(values.to_numpy(float), t.to_numpy(float)), index=values.index)
