"""A data folder: the tracks, the merge events and their summary, built once and cached.

Layout of a data folder::

    DIR/tracks.parquet    canonical track table (mpcmerge.data.schema)
    DIR/events.parquet    tidy events table, one row per merge (mpcmerge.data.events.EVENT_COLUMNS)
    DIR/summary.json      counts, wall time, distributions per population, the configuration
    DIR/road.json         the site's road (mpcmerge.road.Road.to_dict), where the source has a map
    DIR/manifest.json     cache keys and file hashes; written last, removed first
    DIR/sumo/             network, routes, SUMO log and statistics (simulated data only)

The tracks are keyed by a hash of the scenario configuration (or of the source file), the events
by the tracks' key and the event configuration: rerunning with the same inputs reuses the folder,
changing only an event threshold re-extracts the events from the cached tracks.
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pandas as pd

from mpcmerge import __version__
from mpcmerge.data.events import EventConfig, MergeEvent, events_table, iter_events
from mpcmerge.data.io import (
    MANIFEST_NAME,
    cache_key,
    invalidate,
    manifest_problem,
    read_manifest,
    write_json,
    write_manifest,
    write_parquet,
)
from mpcmerge.data.schema import sampling_interval_s, validate_tracks
from mpcmerge.exceptions import CacheError, ConfigError, DataFormatError
from mpcmerge.road import Road
from mpcmerge.types import LaneRole, Population

__all__ = [
    "DATA_FORMAT_VERSION",
    "READ_FORMATS",
    "ROAD_FILE",
    "Dataset",
    "build_from_tracks",
    "load_dataset",
    "load_road",
    "read_to_folder",
    "simulate_dataset",
]

logger = logging.getLogger(__name__)

DATA_FORMAT_VERSION = 1
ROAD_FILE = "road.json"
"""The road of a data folder (where its source has a map)."""
"""Bumped whenever the tracks or events layout changes; part of every cache key."""

_DISTRIBUTION_COLUMNS = (
    "LCD_s",
    "peak_lat_speed_mps",
    "G_l_m",
    "RR_l_mps",
    "G_f_m",
    "RR_f_mps",
    "v_A_mps",
    "history_before_A_s",
)


@dataclass(frozen=True)
class Dataset:
    """A loaded data folder."""

    folder: Path
    """Where it lives."""
    tracks: pd.DataFrame
    """Canonical track table."""
    events: pd.DataFrame
    """Tidy events table."""
    summary: dict[str, Any]
    """Contents of ``summary.json``."""
    road: Road | None = None
    """The site's road (``road.json``), ``None`` where the source has no map (the planners then
    see the ADS's lane as a lateral band)."""

    def merge_events(self) -> list[MergeEvent]:
        """The events with their time series, rebuilt from the tracks with the stored thresholds."""
        cfg = EventConfig(**self.summary["event_config"])
        return list(iter_events(self.tracks, cfg))


def _distributions(events: pd.DataFrame) -> dict[str, dict[str, dict[str, float]]]:
    out: dict[str, dict[str, dict[str, float]]] = {}
    groups = {"all": events}
    if "population" in events and (events["population"] != "").any():
        groups.update({str(k): g for k, g in events.groupby("population") if k})
    for name, g in groups.items():
        out[name] = {}
        for c in _DISTRIBUTION_COLUMNS:
            x = g[c].to_numpy(dtype=float)
            if len(x) == 0:
                continue
            q = np.percentile(x, [5, 25, 50, 75, 95])
            out[name][c] = {
                "mean": round(float(np.mean(x)), 4),
                "p5": round(float(q[0]), 4),
                "p25": round(float(q[1]), 4),
                "median": round(float(q[2]), 4),
                "p75": round(float(q[3]), 4),
                "p95": round(float(q[4]), 4),
            }
    return out


def _events_summary(tracks: pd.DataFrame, events: pd.DataFrame) -> dict[str, Any]:
    pops = events["population"].value_counts().to_dict() if len(events) else {}
    return {
        "n_vehicles": int(tracks["vehicle_id"].nunique()),
        "n_rows": len(tracks),
        "n_events": len(events),
        "events_by_population": {p.value: int(pops.get(p.value, 0)) for p in Population},
        "dt_s": round(sampling_interval_s(tracks), 6),
        "distributions": _distributions(events),
    }


def _write_events(
    folder: Path,
    tracks: pd.DataFrame,
    tracks_key: str,
    event_cfg: EventConfig,
    info: dict[str, Any],
    t_start: float,
    road: Road | None = None,
) -> dict[str, Any]:
    events = events_table(list(iter_events(tracks, event_cfg)))
    write_parquet(events, folder / "events.parquet")
    files = {"tracks": folder / "tracks.parquet", "events": folder / "events.parquet"}
    if road is not None:
        write_json(road.to_dict(), folder / ROAD_FILE)
        files["road"] = folder / ROAD_FILE
        info = {**info, "road": {"source": road.source, "lanes": road.lane_ids}}
    summary = {
        **info,
        **_events_summary(tracks, events),
        "event_config": event_cfg.to_dict(),
        "mpcmerge_version": __version__,
        "wall_s": round(time.perf_counter() - t_start, 2),
    }
    write_json(summary, folder / "summary.json")
    write_manifest(
        folder,
        cache_key(tracks_key, event_cfg.to_dict()),
        files,
        {"tracks_key": tracks_key, "data_format_version": DATA_FORMAT_VERSION},
    )
    return summary


def _read_summary(folder: Path) -> dict[str, Any]:
    """``summary.json`` of a data folder.

    Raises
    ------
    CacheError
        If it is missing, unreadable or not a JSON object with the event thresholds.
    """
    path = folder / "summary.json"
    fix = "rebuild the folder (`mpcmerge data simulate|read --out DIR --force`)"
    try:
        summary = json.loads(path.read_bytes())
    except FileNotFoundError as exc:
        raise CacheError(f"{path}: missing from a data folder with a manifest; {fix}") from exc
    except OSError as exc:
        raise CacheError(f"{path}: unreadable ({exc.strerror or exc}); {fix}") from exc
    except ValueError as exc:  # JSONDecodeError, UnicodeDecodeError: truncated or overwritten
        raise CacheError(f"{path}: not valid JSON ({exc}); {fix}") from exc
    if not isinstance(summary, dict) or not isinstance(summary.get("event_config"), dict):
        raise CacheError(f"{path}: not a data folder summary (no 'event_config' object); {fix}")
    return summary


def _check_kind(
    folder: Path, manifest: Mapping[str, Any], error: type[ConfigError] | type[DataFormatError]
) -> None:
    """Refuse a folder whose manifest is of another kind (a model folder given as a data folder)."""
    if "kind" in manifest or "data_format_version" not in manifest:
        what = f"a {manifest['kind']!r} folder" if "kind" in manifest else "another kind of folder"
        raise error(
            f"{folder}: not a data folder (its {MANIFEST_NAME} is of {what}); give a data folder made "
            "by `mpcmerge data simulate|read`" + (", or another --out" if error is ConfigError else "")
        )


def _reuse(folder: Path, tracks_key: str, event_cfg: EventConfig) -> tuple[str, dict[str, Any] | None]:
    """("full", summary) if everything is cached, ("tracks", None) if only the tracks are, else ("", None).

    A folder whose files do not match its manifest, or whose ``summary.json`` is unreadable, is
    rebuilt (with a warning for the summary).
    """
    manifest = read_manifest(folder)
    if manifest is not None:
        _check_kind(folder, manifest, ConfigError)
    if manifest is None or manifest.get("tracks_key") != tracks_key:
        return "", None
    try:
        summary = _read_summary(folder)
    except CacheError as exc:
        logger.warning("%s; rebuilding the folder", exc)
        return "", None
    if manifest["key"] == cache_key(tracks_key, event_cfg.to_dict()):
        return "full", summary
    return "tracks", None


def simulate_dataset(
    out: str | Path,
    cfg: Any = None,
    event_cfg: EventConfig | None = None,
    *,
    force: bool = False,
    progress: Callable[[float, float], None] | None = None,
) -> dict[str, Any]:
    """Simulate the SUMO on-ramp scenario into a data folder (or reuse it) and return its summary.

    Parameters
    ----------
    out
        The data folder (created if missing).
    cfg
        :class:`mpcmerge.data.sumo.scenario.ScenarioConfig` (default: the embedded default).
    event_cfg
        Event thresholds (default: :class:`EventConfig` with the SUMO site's boundary ``d = 0``).
    force
        Rebuild even when the folder is complete for these inputs.
    progress
        ``progress(simulated_s, total_s)`` during the simulation.

    Returns
    -------
    dict
        The summary (also in ``summary.json``), with ``"cached"`` telling whether it was reused.
    """
    from mpcmerge.data.sumo.road import road_from_net
    from mpcmerge.data.sumo.runner import lane_table, simulate
    from mpcmerge.data.sumo.scenario import ScenarioConfig, build_network

    t_start = time.perf_counter()
    folder = Path(out)
    cfg = cfg or ScenarioConfig()
    event_cfg = event_cfg or EventConfig(boundary_d_m=0.0)
    tracks_key = cache_key("sumo", cfg.to_dict(), str(DATA_FORMAT_VERSION))
    state, summary = ("", None) if force else _reuse(folder, tracks_key, event_cfg)
    if state == "full" and summary is not None and (folder / ROAD_FILE).is_file():
        return {**summary, "cached": True}
    if state == "full":  # a folder from before the road: its tracks are kept, the rest made anew
        state = "tracks"
    invalidate(folder)
    if state == "tracks":
        tracks = pd.read_parquet(folder / "tracks.parquet")

        info = {k: v for k, v in _read_summary(folder).items() if k.startswith("sim")}
    else:
        result = simulate(cfg, folder / "sumo", progress=progress)
        tracks = result.tracks
        write_parquet(tracks, folder / "tracks.parquet")
        info = {
            "sim_source": "sumo",
            "sim_config": cfg.to_dict(),
            "sim_dt_s": result.dt_s,
            "sim_n_departed": result.n_vehicles_departed,
            "sim_dropped_vehicles": result.dropped_vehicles,
            "sim_wall_s": round(result.wall_s, 2),
        }
    net = folder / "sumo" / "merge.net.xml"
    if not net.is_file():
        net = build_network(cfg, folder / "sumo")
    road = road_from_net(net, lane_table(cfg), origin_y_m=cfg.boundary_y_m)
    summary = _write_events(folder, tracks, tracks_key, event_cfg, info, t_start, road)
    return {**summary, "cached": False}


def build_from_tracks(
    tracks: pd.DataFrame,
    out: str | Path,
    *,
    source: str,
    source_key: str,
    event_cfg: EventConfig | None = None,
    force: bool = False,
    road: Road | None = None,
) -> dict[str, Any]:
    """Write a data folder from a track table read by one of the readers (or reuse it).

    Parameters
    ----------
    tracks
        Canonical track table (validated again here).
    out
        The data folder.
    source
        Description of the input (file name and reader), recorded in the summary.
    source_key
        A key of the input (e.g. the file's hash and the reader's options).
    event_cfg
        Event thresholds (default :class:`EventConfig`, boundary estimated per event).
    force
        Rebuild even when the folder is complete for these inputs.
    road
        The site's road, stored as ``road.json`` (``None``: the source has no map).
    """
    t_start = time.perf_counter()
    folder = Path(out)
    event_cfg = event_cfg or EventConfig()
    road_part = [] if road is None else [json.dumps(road.to_dict(), sort_keys=True)]
    tracks_key = cache_key("reader", source_key, *road_part, str(DATA_FORMAT_VERSION))
    state, summary = ("", None) if force else _reuse(folder, tracks_key, event_cfg)
    if state == "full" and summary is not None:
        return {**summary, "cached": True}
    invalidate(folder)
    tracks = validate_tracks(tracks, source=source)
    write_parquet(tracks, folder / "tracks.parquet")
    summary = _write_events(folder, tracks, tracks_key, event_cfg, {"sim_source": source}, t_start, road)
    return {**summary, "cached": False}


READ_FORMATS = ("ngsim", "highd", "commonroad", "sumo-fcd")
"""The formats :func:`read_to_folder` reads."""


def read_to_folder(
    fmt: str,
    path: str | Path,
    out: str | Path,
    *,
    site: Literal["us101", "i80"] | None = None,
    accel_lane_ids: Sequence[int] | None = None,
    ramp_lane_ids: Sequence[int] = (),
    lanelet_roles: Mapping[int, LaneRole] | None = None,
    reference_lanelets: Sequence[int] | None = None,
    force: bool = False,
) -> dict[str, Any]:
    """Read a real data set with its reader and write a data folder (what ``mpcmerge data read`` runs).

    Parameters
    ----------
    fmt
        One of :data:`READ_FORMATS`.
    path
        The file or folder the reader takes.
    out
        The data folder.
    site
        NGSIM site (``None``: from the file).
    accel_lane_ids, ramp_lane_ids
        highD lane ids (``accel_lane_ids=None``: found; see :func:`~mpcmerge.data.readers.read_highd`).
    lanelet_roles, reference_lanelets
        CommonRoad overrides (see :func:`~mpcmerge.data.readers.read_commonroad`).
    force
        Rebuild even when the folder is complete for these inputs.

    Returns
    -------
    dict
        The data folder's summary, with ``"found"``: lines saying what the reader found (each lane's
        role; for CommonRoad the lanelet roles and the reference chain of every file).
    """
    path = Path(path)
    found: list[str] = []
    road: Road | None = None
    if fmt == "ngsim":
        from mpcmerge.data.readers.ngsim import ngsim_road, read_ngsim

        tracks = read_ngsim(path, site=site)
        road = ngsim_road(tracks, source=str(path))
    elif fmt == "highd":
        from mpcmerge.data.readers.highd import read_highd_with_road

        accel = None if accel_lane_ids is None else tuple(accel_lane_ids)
        tracks, road = read_highd_with_road(path, accel_lane_ids=accel, ramp_lane_ids=tuple(ramp_lane_ids))
    elif fmt == "commonroad":
        from mpcmerge.data.readers.commonroad import read_commonroad_with_road

        read = read_commonroad_with_road(
            path, lanelet_roles=lanelet_roles, reference_lanelets=reference_lanelets
        )
        tracks, road = read.tracks, read.road
        for file, layout in read.layouts.items():
            found.append(f"{file}: lanelet roles and reference line\n{layout.describe()}")
        found.extend(read.found)
    elif fmt == "sumo-fcd":
        from mpcmerge.data.sumo.fcd import read_sumo_fcd

        tracks = read_sumo_fcd(path)
        found.append("no road: floating-car data carries no network (the planners use the lane band)")
    else:
        raise ConfigError(f"unknown data format {fmt!r}; expected one of {READ_FORMATS}")
    if road is not None:
        found.append(
            "road: "
            + "; ".join(
                f"lane {ln.lane_id} {ln.role.value} {ln.start_s:.0f}-{ln.end_s:.0f} m"
                + (f" -> {ln.merges_into}" if ln.merges_into is not None else "")
                for ln in road.lanes
            )
        )
    roles = tracks.groupby("lane")["lane_role"].agg(lambda r: ", ".join(sorted(set(r))))
    found.append("lanes of the tracks and their roles: " + "; ".join(f"{k}: {v}" for k, v in roles.items()))
    digest = hashlib.sha256()
    for p in sorted(path.rglob("*")) if path.is_dir() else [path]:
        if p.is_file():
            digest.update(p.read_bytes())
    roles_key = None if lanelet_roles is None else sorted((int(k), str(v)) for k, v in lanelet_roles.items())
    options = (site, accel_lane_ids, list(ramp_lane_ids), roles_key, reference_lanelets)
    key = f"{fmt}:{digest.hexdigest()}:" + ":".join(map(str, options))
    event_cfg = EventConfig(boundary_d_m=0.0) if fmt == "sumo-fcd" else EventConfig()
    summary = build_from_tracks(
        tracks, out, source=f"{fmt}:{path}", source_key=key, event_cfg=event_cfg, force=force, road=road
    )
    return {**summary, "found": found}


def load_dataset(folder: str | Path) -> Dataset:
    """Load a complete data folder.

    Raises
    ------
    DataFormatError
        If the folder is incomplete (no manifest: a build failed or is running), of another data
        format version, or a file changed since it was written (the message names the file).
    CacheError
        If ``manifest.json`` or ``summary.json`` is unreadable or malformed (truncated, empty,
        overwritten), or the manifest's key does not follow from its tracks key and the summary's
        event thresholds (a changed byte in either).
    ConfigError
        If the folder is of another kind (a model folder).
    """
    folder = Path(folder)
    manifest = read_manifest(folder, verify=False)
    if manifest is None:
        raise DataFormatError(
            f"{folder}: not a complete mpcmerge data folder (manifest.json missing or files changed); "
            "build it with `mpcmerge data simulate --out DIR` or `mpcmerge data read`"
        )
    _check_kind(folder, manifest, DataFormatError)
    fix = "rebuild it (`mpcmerge data simulate|read --out DIR --force`)"
    version = manifest.get("data_format_version")
    if version != DATA_FORMAT_VERSION:
        raise DataFormatError(
            f"{folder}: data format version {version!r}; this mpcmerge ({__version__}) reads version "
            f"{DATA_FORMAT_VERSION}: {fix}"
        )
    problem = manifest_problem(folder, manifest)
    if problem is not None:
        raise DataFormatError(
            f"{folder}: not a complete mpcmerge data folder (files changed: {problem}); {fix}"
        )
    summary = _read_summary(folder)
    if manifest["key"] != cache_key(str(manifest.get("tracks_key")), summary["event_config"]):
        raise CacheError(
            f"{folder / MANIFEST_NAME}: its key does not match its tracks_key and the event thresholds "
            f"of summary.json (one of the two was corrupted or edited); {fix}"
        )
    tracks = validate_tracks(
        pd.read_parquet(folder / "tracks.parquet"), source=str(folder / "tracks.parquet")
    )
    events = pd.read_parquet(folder / "events.parquet")
    return Dataset(folder=folder, tracks=tracks, events=events, summary=summary, road=load_road(folder))


def load_road(folder: str | Path) -> Road | None:
    """A data folder's road (``None`` without ``road.json``).

    Raises
    ------
    DataFormatError
        Naming the file: unreadable, not JSON, or a road that :meth:`Road.from_dict` refuses (the
        lane and the field named).
    """
    path = Path(folder) / ROAD_FILE
    if not path.is_file():
        return None
    try:
        return Road.from_dict(json.loads(path.read_bytes()))
    except OSError as exc:
        raise DataFormatError(f"{path}: cannot read the road ({exc.strerror or exc})") from exc
    except (ValueError, ConfigError) as exc:  # JSONDecodeError, UnicodeDecodeError, a bad field
        raise DataFormatError(f"{path}: not a valid road ({exc})") from exc
