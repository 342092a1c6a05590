"""The ADS drives inside SUMO: a closed loop with reactive traffic (DESIGN.md, "Three closed loops").

The default scenario of ``mpcmerge data simulate`` (network, demand, driver populations, seed) runs
through libsumo at the planner's step (0.1 s; the data set's 30 Hz step is for the recorded
tracks). Every ``ads_every_s`` after the warm-up, the first mainline vehicle of the demand to depart
becomes an ADS: it departs in the target lane (the rightmost through lane) and never changes lanes
(its lane-change mode is 0 in every cell, SUMO's own driver included, so that every planner sits in
the same seat). When its centre passes ``takeover_x_m`` it is taken over: each step the planner
gets an :class:`~mpcmerge.planning.base.Observation` of every vehicle within ``sensor_range_m``
(a context subscription), in the ``s_m``/``d_m`` frame of the data (``s`` = global x of the centre,
``d`` = global y minus the boundary between the acceleration lane and the target lane), the
predictor forecasts the vehicles in the ADS's lane or a lane next to it that are not wholly
behind it (one batched call; an interaction-aware predictor also gets each one's scene: every
vehicle within 150 m of it, ADSs included), and the command moves the vehicle through the
replays' actuator-lag model; SUMO gets the resulting speed with its safety checks for that
vehicle off (speed mode 32), so a bad plan really collides. SUMO's collision check is on
(``--collision.mingap-factor 0``: an overlap, not a gap below ``minGap``) and collisions are read
back with ``simulation.getCollisions``; the vehicles involved are removed, which ends the encounter. The ADS
hands back control (speed mode 31) when its centre passes the end of the acceleration lane plus
``handback_margin_m``: one encounter.

Point A of a merging vehicle, which the online style estimate starts from, is detected online: the
first step on the acceleration lane with a lateral speed above 0.1 m/s (``EventConfig``'s
threshold). A fault of SUMO's (the ADS teleports, vanishes, or a libsumo call for it fails) ends
that encounter with the reason recorded; the run goes on.
"""

from __future__ import annotations

import contextlib
import math
import re
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mpcmerge.data.sumo.road import road_from_net
from mpcmerge.data.sumo.runner import lane_table, sumo_command
from mpcmerge.data.sumo.scenario import NETWORKS, ScenarioConfig, build_network, write_routes
from mpcmerge.exceptions import ConfigError, MpcMergeError, SimulationError
from mpcmerge.planning.base import Observation, Planner, PlanStatus, SurroundingVehicle, VehicleState
from mpcmerge.planning.model import actuator_lag_model
from mpcmerge.planning.mpc import SolverFallbackWarning
from mpcmerge.prediction.base import Prediction, Predictor
from mpcmerge.prediction.context import SEARCH_RANGE_M, SceneContext
from mpcmerge.road import Road
from mpcmerge.sim.closed_loop import _prediction_horizon_s, uses_context
from mpcmerge.style.classifier import StyleClassifier
from mpcmerge.style.online import OnlineStyleEstimator
from mpcmerge.types import LaneRole

__all__ = [
    "COSIM_DEFAULT_PLANNERS",
    "COSIM_PLANNERS",
    "CosimConfig",
    "Encounter",
    "choose_ads",
    "network_road",
    "run_cosim",
]

COSIM_PLANNERS = ("sumo", "rule", "mpc", "cmpc", "idm")
COSIM_DEFAULT_PLANNERS = ("sumo", "rule", "mpc")
"""The co-simulation's planners when none are named (``cmpc`` is asked for by name)."""
"""``sumo``: SUMO's own driver in the ADS's seat (the paired baseline); ``rule``, ``mpc``: ours."""

NETWORK_CRUISE_MPS: dict[str, float | None] = {"default": None, "taper": 30.0}
"""The planners' cruise speed per network [m/s]: the paper's 13.72 m/s (``StrategyParams``) on the
default network (22 m/s limit), 30 m/s on the taper network (33 m/s limit; its main-road traffic's
median speed is 30.9 m/s). At 13.72 m/s in 30 m/s traffic every planner braked at its limit on
take-over (IDM's free-road term alone asks for −43 m/s²)."""
ADS_LANE = 1
"""The ADS's lane in the network's road: the rightmost main lane, the merge target."""
_SPEED_MODE_OFF = 32  # every check off (SUMO's TraCI docs: speed mode 32)
_SPEED_MODE_DEFAULT = 31
_LANE_CHANGE_OFF = 0
_LANE_CHANGE_DEFAULT = 1621
_LAT_SPEED_A_MPS = 0.1  # EventConfig.lat_speed_threshold_mps
_HISTORY_S = 15.0  # kept per vehicle: more than the longest input window (11.67 s)


@dataclass(frozen=True, kw_only=True)
class CosimConfig:
    """One co-simulation run."""

    seed: int = 42
    """Seed of the scenario (demand, populations, SUMO's own ``--seed``)."""
    network: str = "default"
    """The scenario's network (:data:`~mpcmerge.data.sumo.scenario.NETWORKS`,
    :meth:`~mpcmerge.data.sumo.scenario.ScenarioConfig.preset`)."""
    v_cruise_mps: float | None = None
    """The planners' cruise speed ``v_C`` (``None``: the network's, :data:`NETWORK_CRUISE_MPS`)."""
    minutes: float = 30.0
    """Simulated time [min], warm-up included."""
    warmup_s: float = 120.0
    """No ADS departs before this time [s] (the road fills first)."""
    ads_every_s: float = 4.0
    """Cadence of ADS departures [s]: the first mainline departure of each interval."""
    step_s: float = 0.1
    """SUMO step and control interval [s]."""
    sensor_range_m: float = 150.0
    """Radius of the ADS's perception (context subscription) [m]."""
    takeover_before_m: float = 200.0
    """The planner takes over this far before the acceleration lane begins [m]."""
    handback_margin_m: float = 50.0
    """It hands back this far after the acceleration lane ends [m]."""
    merge_radius_m: float = 50.0
    """An encounter has a merge when a ramp vehicle enters the target lane this close to the ADS [m]."""
    actuator_lag_s: float = 0.0
    """First-order lag of the ADS's acceleration [s] (the replays' default: none)."""
    time_to_teleport_s: float = 120.0
    """SUMO ``--time-to-teleport`` [s] (the data set's): a vehicle stuck this long jumps ahead; an
    ADS that does ends its encounter (``"teleport"``)."""

    def __post_init__(self) -> None:
        for name in ("minutes", "ads_every_s", "step_s", "sensor_range_m", "merge_radius_m"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ConfigError(f"CosimConfig.{name} must be a positive finite number, got {v!r}")
        for name in (
            "warmup_s",
            "takeover_before_m",
            "handback_margin_m",
            "actuator_lag_s",
            "time_to_teleport_s",
        ):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise ConfigError(f"CosimConfig.{name} must be a finite number >= 0, got {v!r}")
        if self.warmup_s + 60.0 >= self.minutes * 60.0:  # the last ADS departs a minute before the end
            raise ConfigError(
                f"CosimConfig: the warm-up ({self.warmup_s} s) and the last minute leave no time of the "
                f"{self.minutes} min run for an ADS to depart; raise --minutes"
            )
        if round(self.step_s * 1000) != self.step_s * 1000:
            raise ConfigError(f"CosimConfig.step_s={self.step_s!r}: SUMO time is integer milliseconds")
        if self.network not in NETWORKS:
            raise ConfigError(f"CosimConfig.network must be one of {NETWORKS}, got {self.network!r}")
        v = self.v_cruise_mps
        if v is not None and not (isinstance(v, int | float) and math.isfinite(v) and 0 < v <= 90):
            raise ConfigError(f"CosimConfig.v_cruise_mps must be in (0, 90] m/s or None, got {v!r}")

    @property
    def cruise_mps(self) -> float | None:
        """The planners' cruise speed (``None``: ``StrategyParams``' default)."""
        return self.v_cruise_mps if self.v_cruise_mps is not None else NETWORK_CRUISE_MPS[self.network]

    def scenario(self) -> ScenarioConfig:
        """The data set's scenario of this network, with this seed, length, step and teleport time."""
        return ScenarioConfig.preset(
            self.network,
            seed=self.seed,
            minutes=self.minutes,
            step_length_s=self.step_s,
            time_to_teleport_s=self.time_to_teleport_s,
        )


@dataclass
class Encounter:
    """One ADS's passage, from take-over to hand-back (or the fault that ended it)."""

    ads_id: str
    t_start_s: float
    rows: list[dict[str, Any]] = field(default_factory=list)
    seen: dict[int, list[tuple[int, float, float, float, float, float, bool]]] = field(default_factory=dict)
    """vehicle id -> (step, s, d, v, length, width, in the ADS's lane) while perceived."""
    collisions: list[dict[str, Any]] = field(default_factory=list)
    end_reason: str = ""
    merges: dict[int, str] = field(default_factory=dict)
    """ramp vehicle id -> ``"ahead"`` / ``"behind"``: where it entered the target lane."""


_VEH_LINE = re.compile(r'<vehicle id="(\d+)" [^>]*depart="([0-9.]+)" departLane="([^"]+)"')


def choose_ads(routes: Path, cfg: CosimConfig) -> list[str]:
    """Pick the ADS vehicles in the demand file and make them depart in the target lane.

    The first mainline vehicle (route from ``main_in``) to depart in each interval of
    ``ads_every_s`` after ``warmup_s`` (up to one interval before the end); the file is rewritten
    with ``departLane="0"`` for them. The choice depends on the demand only, so every cell of one
    seed drives the same vehicles.
    """
    text = routes.read_text()
    chosen: list[str] = []
    next_t = cfg.warmup_s
    last_t = cfg.minutes * 60.0 - 60.0  # leave a minute for the last one to pass
    for line in text.splitlines():
        m = _VEH_LINE.search(line)
        if m is None or "main_in" not in line:
            continue
        t_dep = float(m.group(2))
        if t_dep >= next_t and t_dep < last_t:
            chosen.append(m.group(1))
            next_t = cfg.warmup_s + cfg.ads_every_s * (
                math.floor((t_dep - cfg.warmup_s) / cfg.ads_every_s) + 1
            )
    keep = set(chosen)

    def fix(m: re.Match[str]) -> str:
        return (
            m.group(0).replace(f'departLane="{m.group(3)}"', 'departLane="0"')
            if m.group(1) in keep
            else m.group(0)
        )

    routes.write_text(_VEH_LINE.sub(fix, text))
    return chosen


def _centre(pos: tuple[float, float], angle_deg: float, length: float) -> tuple[float, float]:
    h = math.radians(90.0 - angle_deg)
    return pos[0] - 0.5 * length * math.cos(h), pos[1] - 0.5 * length * math.sin(h)


def network_road(cfg: CosimConfig, workdir: Path) -> Road:
    """The road of the co-simulation's network (built into ``workdir``), in the tracks' frame."""
    scen = cfg.scenario()
    return road_from_net(build_network(scen, workdir), lane_table(scen), origin_y_m=scen.boundary_y_m)


def run_cosim(
    cfg: CosimConfig,
    planner_name: str,
    make_planner: Callable[[], Planner] | None,
    predictor: Predictor | None,
    workdir: Path,
    *,
    style: StyleClassifier | None = None,
    progress: Callable[[float, float], None] | None = None,
) -> tuple[list[Encounter], dict[str, Any]]:
    """Run one planner cell of the co-simulation; returns its encounters and run facts.

    ``make_planner`` builds a planner for an encounter when no planner of an ended one is free to
    reuse (reset first; ``None`` for ``planner_name="sumo"``: SUMO's
    driver keeps the seat). Raises :class:`SimulationError` if SUMO cannot start.
    """
    try:
        import libsumo
        import traci.constants as tc
    except ImportError as exc:  # pragma: no cover - dependency of the package
        raise SimulationError("libsumo is not installed: `pip install libsumo`") from exc
    if planner_name not in COSIM_PLANNERS:
        raise ConfigError(f"unknown co-simulation planner {planner_name!r}; expected one of {COSIM_PLANNERS}")
    if (planner_name == "sumo") != (make_planner is None):
        raise ConfigError("run_cosim: make_planner is None exactly for the 'sumo' planner")
    scen = cfg.scenario()
    workdir.mkdir(parents=True, exist_ok=True)
    net = build_network(scen, workdir)
    routes = workdir / "merge.rou.xml"
    write_routes(scen, routes)
    ads_ids = set(choose_ads(routes, cfg))
    lanes = lane_table(scen)
    boundary_y = scen.boundary_y_m
    road = road_from_net(net, lanes, origin_y_m=boundary_y)  # the planners' Observation.road
    width = scen.lane_width_m
    takeover_x = scen.merge_x_m - cfg.takeover_before_m
    handback_x = scen.merge_end_x_m + cfg.handback_margin_m
    horizon = cfg.minutes * 60.0
    dt = cfg.step_s
    ad, bd = actuator_lag_model(dt, cfg.actuator_lag_s)
    # an overlap is a collision, not a gap below minGap: the ADS's commands bypass SUMO's checks
    cmd = sumo_command(scen, net, routes, workdir, "--collision.mingap-factor", "0")
    own_vars = (tc.VAR_POSITION, tc.VAR_ANGLE, tc.VAR_SPEED, tc.VAR_SPEED_LAT, tc.VAR_LANE_ID)
    hist: dict[int, list[tuple[float, float, float, float, float]]] = {}
    lengths: dict[int, float] = {}
    widths: dict[int, float] = {}
    a_points: dict[int, tuple[float, float]] = {}  # vehicle -> (t_A, d_A)
    from_ramp: set[int] = set()
    estimators: dict[int, list[Any]] = {}
    active: dict[str, dict[str, Any]] = {}  # ADS id -> its loop state
    spare: list[Planner] = []  # planners of ended encounters (reset before reuse, as in the replays)
    done: list[Encounter] = []
    step_ms: list[float] = []
    t_wall = time.perf_counter()
    try:
        libsumo.start(cmd)
    except Exception as exc:  # libsumo raises its own TraCIException
        raise SimulationError(f"SUMO failed to start: {exc}; see {workdir / 'sumo.log'}") from exc
    try:
        k = 0
        while True:
            gone = _step(libsumo, tc, cfg.sensor_range_m)
            t = round(libsumo.simulation.getTime(), 6)
            for vid in libsumo.simulation.getDepartedIDList():
                libsumo.vehicle.subscribe(vid, own_vars)
                lengths[int(vid)] = libsumo.vehicle.getLength(vid)
                widths[int(vid)] = libsumo.vehicle.getWidth(vid)
                if vid in ads_ids:
                    libsumo.vehicle.setLaneChangeMode(vid, _LANE_CHANGE_OFF)
            if gone is not None:  # this step's subscription results are lost: only end its encounter
                hist.pop(int(gone), None)
                if gone in active:
                    active[gone]["enc"].end_reason = "vanished"
                    done.append(active.pop(gone)["enc"])
                k += 1
                if t + dt >= horizon - 1e-9:
                    break
                continue
            results = libsumo.vehicle.getAllSubscriptionResults()
            lane_role: dict[int, LaneRole] = {}
            for vid, res in results.items():
                i = int(vid)
                x, y = _centre(res[tc.VAR_POSITION], res[tc.VAR_ANGLE], lengths[i])
                v = res[tc.VAR_SPEED]
                vs = v * math.cos(math.radians(90.0 - res[tc.VAR_ANGLE]))
                h = hist.setdefault(i, [])
                h.append((t, x, y - boundary_y, vs, v))
                if h[0][0] < t - _HISTORY_S:
                    del h[: max(1, len(h) // 4)]
                role = lanes.get(res[tc.VAR_LANE_ID], (0, LaneRole.MAINLINE))[1]
                lane_role[i] = role
                if role is not LaneRole.MAINLINE:
                    from_ramp.add(i)
                if (
                    role is LaneRole.ACCELERATION
                    and i not in a_points
                    and res[tc.VAR_SPEED_LAT] > _LAT_SPEED_A_MPS
                ):
                    a_points[i] = (t, y - boundary_y)
                    if style is not None and predictor is not None:
                        est = OnlineStyleEstimator(style, t_a_s=t, d_a_m=y - boundary_y, boundary_d_m=0.0)
                        estimators[i] = [est, None]
            for i, entry in estimators.items():  # samples after A, as a sensor at the step rate sees them
                seen = hist.get(i)
                # this step's sample only: a vehicle that left the road keeps its last one until the
                # end of the step, and pushing that again would repeat a time
                if seen and seen[-1][0] == t and t > entry[0].t_a_s:
                    entry[0].push(seen[-1][0], seen[-1][2])
                    entry[1] = None  # estimate on demand
            collisions = libsumo.simulation.getCollisions()
            teleports = set(libsumo.simulation.getStartingTeleportIDList())
            # encounters: start, step, end
            for vid in list(ads_ids):
                if vid in active or vid not in results:
                    continue
                _, x, _, _, v0 = hist[int(vid)][-1]  # this step's centre and speed
                if x >= takeover_x:
                    ads_ids.discard(vid)
                    planner = None
                    if make_planner is not None:  # a planner of an ended encounter, or a new one
                        planner = spare.pop() if spare else make_planner()
                        planner.reset()
                        libsumo.vehicle.setSpeedMode(vid, _SPEED_MODE_OFF)
                    active[vid] = {
                        "enc": Encounter(ads_id=vid, t_start_s=t),
                        "planner": planner,
                        "x": np.array([x, v0, 0.0]),
                        "k": 0,
                    }
                    libsumo.vehicle.subscribeContext(
                        vid, tc.CMD_GET_VEHICLE_VARIABLE, cfg.sensor_range_m, [tc.VAR_POSITION]
                    )
            for c in collisions:
                for vid in (c.collider, c.victim):
                    if vid in active:
                        st = active[vid]
                        ads_first = c.collider == vid
                        other = c.victim if ads_first else c.collider
                        st["enc"].collisions.append(
                            {"t_s": t, "other_id": int(other), "ads_collider": ads_first, "type": c.type}
                        )
            forecasts: dict[tuple[int, float], tuple[Prediction, float]] = {}
            scene = _StepScene(hist, lengths, t) if uses_context(predictor) else None
            for vid in list(active):
                st = active[vid]
                enc: Encounter = st["enc"]
                reason = ""
                if enc.collisions:
                    reason = "collision"
                elif vid in teleports:
                    reason = "teleport"
                elif vid not in results:
                    reason = "vanished"
                if not reason:
                    try:
                        reason = _encounter_step(
                            libsumo, vid, st, results, hist, lengths, widths, lane_role, from_ramp,
                            estimators, predictor, t, k, cfg, width, handback_x, ad, bd, step_ms,
                            forecasts, scene, road,
                        )  # fmt: skip
                    except libsumo.TraCIException as exc:
                        reason = f"libsumo: {exc}"
                if reason:
                    enc.end_reason = reason
                    done.append(enc)
                    if st["planner"] is not None:
                        spare.append(st["planner"])
                    del active[vid]
                    _release(libsumo, tc, vid, cfg.sensor_range_m)
            for i in [i for i in hist if str(i) not in results]:
                del hist[i]  # arrived or removed
                estimators.pop(i, None)
            if progress is not None and k % 10 == 0:
                progress(min(t, horizon), horizon)
            k += 1
            if t + dt >= horizon - 1e-9:
                break
    except MpcMergeError:
        raise  # ours (a bad forecast input, a planner error): its own message, not SUMO's
    except Exception as exc:
        raise SimulationError(
            f"SUMO failed during the co-simulation: {exc}; see {workdir / 'sumo.log'}"
        ) from exc
    finally:
        libsumo.close()
    for st in active.values():  # still driving when the run ended
        st["enc"].end_reason = "run ended"
        done.append(st["enc"])
    done.sort(key=lambda e: (e.t_start_s, e.ads_id))
    facts = {"wall_s": time.perf_counter() - t_wall, "step_ms": step_ms, "a_points": len(a_points)}
    return done, facts


_NOT_KNOWN = re.compile(r"Vehicle '([^']+)' is not known")


def _step(libsumo: Any, tc: Any, sensor_range_m: float) -> str | None:
    """One SUMO step; the id of a subscribed vehicle that vanished in it (else ``None``).

    A vehicle removed from outside the simulation (not by arrival, teleport or collision, which
    SUMO handles) keeps its subscriptions, and the next step fails on them after it has been
    made; its subscriptions are then dropped and the run goes on.
    """
    try:
        libsumo.simulationStep()
    except libsumo.TraCIException as exc:
        m = _NOT_KNOWN.search(str(exc))
        if m is None:
            raise
        vid = m.group(1)
        with contextlib.suppress(libsumo.TraCIException):
            libsumo.vehicle.unsubscribe(vid)
        with contextlib.suppress(libsumo.TraCIException):
            libsumo.vehicle.unsubscribeContext(vid, tc.CMD_GET_VEHICLE_VARIABLE, sensor_range_m)
        return vid
    return None


def _release(libsumo: Any, tc: Any, vid: str, sensor_range_m: float) -> None:
    """Give the vehicle back to SUMO's driver; each call on its own (the vehicle may be gone)."""
    calls = (
        lambda: libsumo.vehicle.unsubscribeContext(vid, tc.CMD_GET_VEHICLE_VARIABLE, sensor_range_m),
        lambda: libsumo.vehicle.setSpeedMode(vid, _SPEED_MODE_DEFAULT),
        lambda: libsumo.vehicle.setLaneChangeMode(vid, _LANE_CHANGE_DEFAULT),
    )
    for call in calls:
        with contextlib.suppress(libsumo.TraCIException):  # removed, arrived or collided in this step
            call()


class _StepScene:
    """The vehicles on the road at one step (ADSs included), for the scenes of its forecasts.

    A forecast's scene is every other vehicle within :data:`SEARCH_RANGE_M` of the target along
    the road: it does not depend on which ADS asks, so the step's forecasts stay shareable.
    """

    def __init__(
        self,
        hist: dict[int, list[tuple[float, float, float, float, float]]],
        lengths: dict[int, float],
        t: float,
    ) -> None:
        self._hist, self._lengths, self._t = hist, lengths, t
        self._arrays: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def context(self, target: int) -> SceneContext:
        """The scene of vehicle ``target`` (on the road this step) now."""
        if self._arrays is None:  # built once, at the step's first forecast: (ids, (s, d, vs), length)
            now = [(i, h[-1]) for i, h in self._hist.items() if h and h[-1][0] == self._t]
            self._arrays = (
                np.array([i for i, _ in now], dtype=np.int64),
                np.array([r[1:4] for _, r in now], dtype=float).reshape(-1, 3),
                np.array([self._lengths[i] for i, _ in now], dtype=float),
            )
        ids, x, length = self._arrays
        s_t = self._hist[target][-1][1]
        sel = (ids != target) & (np.abs(x[:, 0] - s_t) <= SEARCH_RANGE_M)
        return SceneContext(x[sel, 0], x[sel, 1], x[sel, 2], length[sel], float(self._lengths[target]))


def _perceived_accel(history: list[tuple[float, float, float, float, float]], step_s: float) -> float:
    """A perceived vehicle's acceleration: its speed's change over the last step (0 without one).

    What a radar's range-rate track gives; SUMO's speeds are exact, so over one step this is the
    acceleration SUMO applied (its drivers change speed once per step).
    """
    if len(history) < 2:
        return 0.0
    (t0, *_, v0), (t1, *_, v1) = history[-2], history[-1]
    if not 0.0 < t1 - t0 <= 1.5 * step_s:
        return 0.0
    return (v1 - v0) / (t1 - t0)


def _encounter_step(
    libsumo: Any,
    vid: str,
    st: dict[str, Any],
    results: dict[str, Any],
    hist: dict[int, list[tuple[float, float, float, float, float]]],
    lengths: dict[int, float],
    widths: dict[int, float],
    lane_role: dict[int, LaneRole],
    from_ramp: set[int],
    estimators: dict[int, list[Any]],
    predictor: Predictor | None,
    t: float,
    k: int,
    cfg: CosimConfig,
    width: float,
    handback_x: float,
    ad: np.ndarray,
    bd: np.ndarray,
    step_ms: list[float],
    forecasts: dict[tuple[int, float], tuple[Prediction, float]],
    scene: _StepScene | None = None,
    road: Road | None = None,
) -> str:
    """One control step of one ADS; returns the reason it ends ("" while it goes on).

    ``forecasts`` holds this step's forecasts by (vehicle, horizon) with their share of the batch's
    time [ms]: a vehicle several ADSs perceive is forecast once (the same history, style estimate,
    scene and horizon give the same forecast), and each ADS's step time counts it at that cost.
    ``scene`` gives an interaction-aware predictor each target's scene (``None``: no scene).
    ``road``: the network's road; the ADS's lane is its lane 1 (the merge target lane), and a
    vehicle is in it when its body reaches into it from either side (``None``: its centre in
    ``[0, width)``).
    """
    enc: Encounter = st["enc"]
    me = int(vid)
    h_me = hist[me][-1]
    s_me, v_me = h_me[1], h_me[4]
    if s_me >= handback_x:
        return "handed back"
    planner: Planner | None = st["planner"]
    ego_len = lengths[me]
    ctx = libsumo.vehicle.getContextSubscriptionResults(vid)
    others: list[SurroundingVehicle] = []
    for oid in ctx:
        if oid == vid or oid not in results:
            continue
        i = int(oid)
        h = hist[i][-1]
        s, d, v = h[1], h[2], h[4]
        lane_id = None if road is None else road.lane_at(s, d)
        in_lane = 0.0 <= d < width if road is None else road.overlaps(ADS_LANE, s, d, lengths[i], widths[i])
        others.append(
            SurroundingVehicle(
                vehicle_id=i,
                state=VehicleState(s_m=s, v_mps=v, a_mps2=_perceived_accel(hist[i], cfg.step_s)),
                d_m=d,
                length_m=lengths[i],
                in_ego_lane=in_lane,
                width_m=widths[i],
                lane_id=lane_id,
                lane_offset_m=None if lane_id is None or road is None else d - road.centre_d(lane_id, s),
            )
        )
        enc.seen.setdefault(i, []).append((st["k"], s, d, v, lengths[i], widths[i], in_lane))
        # a ramp vehicle entering the target lane near the ADS: a merge, ahead of or behind it
        if i not in enc.merges and lane_role.get(i) is LaneRole.MAINLINE and len(hist[i]) > 1:
            prev_d = hist[i][-2][2]
            if prev_d < 0.0 <= d and i in from_ramp and abs(s - s_me) <= cfg.merge_radius_m:
                enc.merges[i] = "ahead" if s > s_me else "behind"
    x = st["x"]
    x[0], x[1] = s_me, v_me  # SUMO moved it; the lag state a is the model's own
    a_cmd = float("nan")
    state = ""
    critical = -1
    branches = 1
    fallback = False
    reused_ms = 0.0  # forecasts another ADS computed this step: counted at their cost
    t0 = time.perf_counter()
    if planner is not None:
        obs = Observation(
            t_s=t,
            ego=VehicleState(s_m=s_me, v_mps=v_me, a_mps2=float(x[2])),
            others=tuple(others),
            ego_length_m=ego_len,
            lane_boundary_d_m=0.0,
            lane_left_boundary_d_m=width,
            road=road,
            ego_lane_id=None if road is None else ADS_LANE,
        )
        predictions: dict[int, Prediction] | None = None
        if predictor is not None:
            want = [
                o.vehicle_id
                for o in others
                if -width <= o.d_m < 2 * width
                and o.state.s_m - s_me > -(0.5 * o.length_m + 0.5 * ego_len) - o.length_m
            ]
            horizon_s = _prediction_horizon_s(planner, cfg.step_s)
            todo = [i for i in want if (i, horizon_s) not in forecasts]
            if todo:
                histories = []
                ps: list[float | None] = []
                for i in todo:
                    arr = np.asarray(hist[i])
                    histories.append((arr[:, 0], arr[:, 1:5]))
                    entry = estimators.get(i)
                    if entry is not None and entry[1] is None:
                        entry[1] = entry[0].estimate().p_aggressive
                    ps.append(None if entry is None else entry[1])
                batch = getattr(predictor, "predict_arrays_batch", None)
                if batch is None:
                    raise ConfigError(
                        f"the co-simulation needs a predictor with predict_arrays_batch, not {predictor!r}"
                    )
                t_batch = time.perf_counter()
                extra = {} if scene is None else {"context": [scene.context(i) for i in todo]}
                preds = batch(
                    histories, horizon_s, dt_s=cfg.step_s, p_aggressive=ps, vehicle_ids=todo, **extra
                )
                share_ms = 1e3 * (time.perf_counter() - t_batch) / len(todo)
                for i, pred in zip(todo, preds, strict=True):
                    forecasts[(i, horizon_s)] = (pred, share_ms)
            predictions = {}
            for i in want:
                pred, cost_ms = forecasts[(i, horizon_s)]
                predictions[i] = pred
                reused_ms += cost_ms if i not in todo else 0.0
        with warnings.catch_warnings():
            # a failed QP solve is counted (the encounter's fallbacks), not raised: as in the closed loops
            warnings.simplefilter("ignore", SolverFallbackWarning)
            res = planner.plan(obs, predictions)
        fallback = res.status is not PlanStatus.OK
        a_cmd = res.accel_mps2
        state = res.state.value
        critical = -1 if res.critical_vehicle_id is None else int(res.critical_vehicle_id)
        branches = res.branches
        x_next = ad @ x + bd[:, 0] * a_cmd
        x_next[1] = max(x_next[1], 0.0)
        libsumo.vehicle.setSpeed(vid, float(x_next[1]))
        x[2] = x_next[2]
        step_ms.append(1e3 * (time.perf_counter() - t0) + reused_ms)
    enc.rows.append(
        {
            "t_s": t,
            "s_m": s_me,
            "v_mps": v_me,
            "a_cmd_mps2": a_cmd,
            "state": state,
            "branches": branches,
            "length_m": ego_len,
            "critical_id": critical,
            "fallback": fallback,
        }
    )
    st["k"] += 1
    return ""
