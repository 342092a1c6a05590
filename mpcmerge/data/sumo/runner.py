"""Run the on-ramp scenario in SUMO through libsumo and turn its vehicles into the canonical tracks."""

from __future__ import annotations

import logging
import time
from array import array
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from mpcmerge.data.schema import validate_tracks
from mpcmerge.data.sumo.scenario import ScenarioConfig, build_network, write_routes
from mpcmerge.exceptions import DataFormatError, SimulationError
from mpcmerge.types import LaneRole, Population

__all__ = ["SimulationResult", "lane_table", "simulate", "sumo_command", "sumo_to_tracks"]

logger = logging.getLogger(__name__)

MAX_LATERAL_JUMP_M = 0.3
"""A lateral step larger than this within one frame is a glitch or a teleport: the vehicle is dropped."""


@dataclass(frozen=True)
class SimulationResult:
    """What :func:`simulate` returns."""

    tracks: pd.DataFrame
    """Canonical track table (validated)."""
    n_vehicles_departed: int
    """Vehicles that entered the network."""
    dropped_vehicles: dict[str, int]
    """Vehicles removed from the tracks, by reason (teleport, collision, lateral glitch)."""
    wall_s: float
    """Wall-clock time of the SUMO run and conversion [s]."""
    dt_s: float
    """Step length SUMO actually used [s]."""


def lane_table(cfg: ScenarioConfig) -> dict[str, tuple[int, LaneRole]]:
    """Map SUMO lane ids of the scenario network to the site's (lane number, lane role).

    Lane numbers of the SUMO site: 0 = the ramp and the acceleration lane (and the taper of the
    ``"taper"`` network), 1 = rightmost mainline lane (the merge target lane), 2 = middle,
    3 = leftmost. Internal junction lanes as netconvert names them for each network.
    """
    table: dict[str, tuple[int, LaneRole]] = {
        "ramp_0": (0, LaneRole.RAMP),
        "accel_0": (0, LaneRole.ACCELERATION),
    }
    if cfg.network == "taper":
        from mpcmerge.data.sumo.scenario import TAPER_SEGMENTS

        acc = (0, LaneRole.ACCELERATION)
        table[":merge_start_0_0"] = acc  # the ramp's link comes first at this junction
        for j in range(TAPER_SEGMENTS):
            table[f"taper{j}_0"] = acc
            table[f":taper_{j}_0_0"] = acc
        for k in range(3):
            main = (k + 1, LaneRole.MAINLINE)
            for lane in (f"main_in_{k}", f"main_out_{k}", f"accel_{k + 1}", f":merge_start_1_{k}"):
                table[lane] = main
            for j in range(TAPER_SEGMENTS):
                table[f"taper{j}_{k + 1}"] = main
                table[f":taper_{j}_0_{k + 1}"] = main
            table[f":taper_{TAPER_SEGMENTS}_0_{k}"] = main
        return table
    for k in range(3):
        table[f"main_in_{k}"] = (k + 1, LaneRole.MAINLINE)
        table[f"main_out_{k}"] = (k + 1, LaneRole.MAINLINE)
        table[f"accel_{k + 1}"] = (k + 1, LaneRole.MAINLINE)
        table[f":merge_start_0_{k}"] = (k + 1, LaneRole.MAINLINE)
        table[f":merge_end_0_{k}"] = (k + 1, LaneRole.MAINLINE)
    table[":merge_start_3_0"] = (0, LaneRole.ACCELERATION)
    return table


def sumo_to_tracks(
    raw: pd.DataFrame,
    cfg: ScenarioConfig,
    populations: Mapping[str, Population],
    *,
    source: str,
    lanes: Mapping[str, tuple[int, LaneRole]] | None = None,
) -> tuple[pd.DataFrame, int]:
    """Convert raw SUMO vehicle states to the canonical schema.

    Parameters
    ----------
    raw
        Columns ``id`` (str), ``t`` [s], ``x``, ``y`` (front-bumper centre, global [m]), ``angle``
        (SUMO navigation degrees: 0 = north, clockwise), ``speed`` [m/s], ``accel`` [m/s^2],
        ``speed_lat`` [m/s, positive to the left], ``lane_id`` (SUMO lane id), ``length`` [m],
        ``width`` [m].
    cfg
        The scenario, for the reference line ``y = cfg.boundary_y_m`` (``d = 0``).
    populations
        SUMO vehicle id -> ground-truth population (``""`` is written where unknown).
    source
        Quoted in errors.
    lanes
        SUMO lane id -> (lane number, role); default :func:`lane_table` of ``cfg``.

    Returns
    -------
    tracks, n_glitch
        The validated track table and the number of vehicles dropped for a lateral jump larger
        than :data:`MAX_LATERAL_JUMP_M` within one frame.

    Notes
    -----
    SUMO reports the front bumper; the centre is ``front - L/2 (cos h, sin h)`` with the
    mathematical heading ``h = 90° - angle``. On the straight mainline, ``s = x`` and
    ``d = y - y_boundary`` (global y, not SUMO's lane-relative ``posLat``, which jumps by a lane
    width at the lane switch).
    """
    lanes = lane_table(cfg) if lanes is None else lanes
    unknown = sorted(set(raw["lane_id"].unique()) - set(lanes))
    if unknown:
        raise DataFormatError(
            f"{source}: column 'lane', vehicles on SUMO lanes {unknown[:5]} that the lane table does not "
            "define; pass `lanes={sumo_lane_id: (lane_number, LaneRole)}` for another network"
        )
    heading = np.deg2rad(90.0 - raw["angle"].to_numpy(dtype=float))
    half = 0.5 * raw["length"].to_numpy(dtype=float)
    x = raw["x"].to_numpy(dtype=float) - half * np.cos(heading)
    y = raw["y"].to_numpy(dtype=float) - half * np.sin(heading)
    speed = raw["speed"].to_numpy(dtype=float)
    lane_info = raw["lane_id"].map(lanes)
    ids = raw["id"].astype(str)
    df = pd.DataFrame(
        {
            "vehicle_id": ids.astype("int64"),
            "t_s": raw["t"].to_numpy(dtype=float),
            "s_m": x,
            "d_m": y - cfg.boundary_y_m,
            "v_mps": speed,
            "vs_mps": speed * np.cos(heading),
            "vd_mps": raw["speed_lat"].to_numpy(dtype=float),
            "a_mps2": raw["accel"].to_numpy(dtype=float),
            "lane": lane_info.map(lambda li: li[0]).astype("int64"),
            "lane_role": lane_info.map(lambda li: li[1].value),
            "length_m": raw["length"].to_numpy(dtype=float),
            "width_m": raw["width"].to_numpy(dtype=float),
            "population": ids.map(lambda v: populations[v].value if v in populations else ""),
        }
    )
    df = df.sort_values(["vehicle_id", "t_s"], kind="stable").reset_index(drop=True)
    jump = df.groupby("vehicle_id", sort=False)["d_m"].diff().abs() > MAX_LATERAL_JUMP_M
    glitchy = df.loc[jump, "vehicle_id"].unique()
    if len(glitchy):
        df = df[~df["vehicle_id"].isin(glitchy)]
    return validate_tracks(df, source=source), len(glitchy)


def sumo_command(cfg: ScenarioConfig, net: Path, routes: Path, workdir: Path, *extra: str) -> list[str]:
    """The libsumo command line of the scenario, ``extra`` options appended.

    Its step, seed, length, teleport time and collision handling (colliding vehicles are removed),
    the log and the statistics in ``workdir``.
    """
    return [
        "sumo",
        "--net-file", str(net),
        "--route-files", str(routes),
        "--step-length", f"{cfg.step_length_s:.3f}",
        "--lateral-resolution", f"{cfg.lateral_resolution_m}",
        "--seed", str(int(cfg.seed) % 2**31),
        "--begin", "0",
        "--end", f"{cfg.minutes * 60.0:.3f}",
        "--time-to-teleport", f"{cfg.time_to_teleport_s}",
        "--collision.action", "remove",
        "--collision.check-junctions", "true",
        "--no-step-log", "true",
        "--log", str(workdir / "sumo.log"),
        "--no-warnings", "true",
        "--statistic-output", str(workdir / "statistics.xml"),
        "--duration-log.disable", "true",
        *extra,
    ]  # fmt: skip


def simulate(
    cfg: ScenarioConfig,
    workdir: Path,
    *,
    progress: Callable[[float, float], None] | None = None,
) -> SimulationResult:
    """Simulate the scenario with libsumo and return the canonical tracks of every vehicle.

    Parameters
    ----------
    cfg
        Scenario configuration (geometry, demand, populations, seed).
    workdir
        Folder for the network, routes and SUMO log (created if missing).
    progress
        Called as ``progress(simulated_s, total_s)`` about once per simulated second.

    Returns
    -------
    SimulationResult

    Raises
    ------
    SimulationError
        If netconvert or SUMO fail, or libsumo is not installed.

    Notes
    -----
    Vehicles that teleport (stuck longer than ``cfg.time_to_teleport_s``) or collide are removed
    from the tracks whole and counted in ``dropped_vehicles``. The same configuration (seed
    included) gives byte-identical tracks.
    """
    try:
        import libsumo
        import traci.constants as tc
    except ImportError as exc:  # pragma: no cover - dependency of the package
        raise SimulationError("libsumo is not installed: `pip install libsumo`") from exc
    t_wall = time.perf_counter()
    workdir.mkdir(parents=True, exist_ok=True)
    net = build_network(cfg, workdir)
    routes = workdir / "merge.rou.xml"
    populations = write_routes(cfg, routes)
    horizon = cfg.minutes * 60.0
    cmd = sumo_command(cfg, net, routes, workdir)
    var_ids = (
        tc.VAR_POSITION,
        tc.VAR_ANGLE,
        tc.VAR_SPEED,
        tc.VAR_ACCELERATION,
        tc.VAR_SPEED_LAT,
        tc.VAR_LANE_ID,
    )
    cols: dict[str, array] = {k: array("d") for k in ("t", "x", "y", "angle", "speed", "accel", "speed_lat")}
    id_col: list[str] = []
    lane_col: list[str] = []
    static: dict[str, tuple[float, float]] = {}
    teleported: set[str] = set()
    collided: set[str] = set()
    n_departed = 0
    try:
        libsumo.start(cmd)
    except Exception as exc:  # libsumo raises its own TraCIException
        raise SimulationError(f"SUMO failed to start: {exc}; see {workdir / 'sumo.log'}") from exc
    try:
        dt = libsumo.simulation.getDeltaT()
        next_report = 0.0
        while True:
            libsumo.simulationStep()
            # states after a step belong to the step's start time, as SUMO's own outputs label them
            t = round(libsumo.simulation.getTime() - dt, 6)
            for vid in libsumo.simulation.getDepartedIDList():
                libsumo.vehicle.subscribe(vid, var_ids)
                static[vid] = (libsumo.vehicle.getLength(vid), libsumo.vehicle.getWidth(vid))
                n_departed += 1
            teleported.update(libsumo.simulation.getStartingTeleportIDList())
            collided.update(libsumo.simulation.getCollidingVehiclesIDList())
            for vid, res in libsumo.vehicle.getAllSubscriptionResults().items():
                pos = res[tc.VAR_POSITION]
                cols["t"].append(t)
                cols["x"].append(pos[0])
                cols["y"].append(pos[1])
                cols["angle"].append(res[tc.VAR_ANGLE])
                cols["speed"].append(res[tc.VAR_SPEED])
                cols["accel"].append(res[tc.VAR_ACCELERATION])
                cols["speed_lat"].append(res[tc.VAR_SPEED_LAT])
                id_col.append(vid)
                lane_col.append(res[tc.VAR_LANE_ID])
            if progress is not None and t >= next_report:
                progress(min(t, horizon), horizon)
                next_report = t + 1.0
            if t + dt >= horizon - 1e-9:  # the next step would start at or after the end
                if progress is not None:
                    progress(horizon, horizon)
                break
    except SimulationError:
        raise
    except Exception as exc:
        raise SimulationError(f"SUMO failed during the run: {exc}; see {workdir / 'sumo.log'}") from exc
    finally:
        libsumo.close()
    raw = pd.DataFrame({k: np.frombuffer(v, dtype="float64") for k, v in cols.items()})
    raw["id"] = id_col
    raw["lane_id"] = lane_col
    raw["length"] = raw["id"].map(lambda v: static[v][0])
    raw["width"] = raw["id"].map(lambda v: static[v][1])
    # vehicles on internal lanes of the junction sometimes report "" right after insertion
    raw = raw[raw["lane_id"] != ""]
    drop = teleported | collided
    raw = raw[~raw["id"].isin(drop)]
    if raw.empty:
        raise SimulationError(f"SUMO produced no vehicle states; see {workdir / 'sumo.log'}")
    tracks, n_glitch = sumo_to_tracks(raw, cfg, populations, source=f"SUMO run in {workdir}")
    dropped = {
        "teleport": len(teleported),
        "collision": len(collided - teleported),
        "lateral_glitch": n_glitch,
    }
    logger.info("SUMO: %d vehicles departed, dropped %s", n_departed, dropped)
    return SimulationResult(
        tracks=tracks,
        n_vehicles_departed=n_departed,
        dropped_vehicles=dropped,
        wall_s=time.perf_counter() - t_wall,
        dt_s=float(dt),
    )
