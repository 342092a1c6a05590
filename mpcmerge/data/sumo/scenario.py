"""The embedded default scenario: a three-lane highway with an on-ramp and a parallel acceleration lane.

Geometry (all along global x, the mainline is straight)::

    y = 0      ────────────────────────────────────────────────────────────────  left edge of lane 3
               main_in (3 lanes)       │ accel (4 lanes)      │ main_out (3 lanes)
    y = -3w    ────────────────────────┼──────────────────────┼──────────────────  boundary d = 0
               ramp (1 lane) ───────── │ acceleration lane    │ (no connection: must merge)
               x = merge_x_m ─────────►│◄─ accel_lane_length_m

SUMO places lanes to the right of an edge's line (``spreadType="right"``), so the three through
lanes have the same y on every edge and the acceleration lane lies right of the rightmost one. The
acceleration lane has no outgoing connection, so every ramp vehicle must change lane before its end.

The two driver populations are per-vehicle parameter distributions (truncated normals that
overlap); each vehicle gets its own ``vType`` so that parameters vary continuously.
"""

from __future__ import annotations

import dataclasses
import itertools
import subprocess
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from xml.sax.saxutils import quoteattr

import numpy as np

from mpcmerge.exceptions import ConfigError, SimulationError
from mpcmerge.types import Population

__all__ = [
    "DEFAULT_POPULATIONS",
    "NETWORKS",
    "ParamDist",
    "PopulationSpec",
    "ScenarioConfig",
    "build_network",
    "sample_vehicle_params",
    "sumo_binary",
    "write_routes",
]


@dataclass(frozen=True, kw_only=True)
class ParamDist:
    """A truncated normal distribution of one vType parameter."""

    mean: float
    """Mean of the untruncated normal."""
    std: float
    """Standard deviation of the untruncated normal (0 gives a constant)."""
    low: float
    """Lower truncation bound (inclusive)."""
    high: float
    """Upper truncation bound (inclusive)."""

    def __post_init__(self) -> None:
        if not (self.low <= self.mean <= self.high) or self.std < 0:
            raise ConfigError(
                f"ParamDist: need low <= mean <= high and std >= 0, got mean={self.mean}, std={self.std}, "
                f"low={self.low}, high={self.high}"
            )

    def sample(self, rng: np.random.Generator) -> float:
        """Draw one value by rejection (at most 1000 tries, then the clipped mean)."""
        if self.std == 0:
            return float(self.mean)
        for _ in range(1000):
            x = rng.normal(self.mean, self.std)
            if self.low <= x <= self.high:
                return float(x)
        return float(np.clip(self.mean, self.low, self.high))  # pragma: no cover


@dataclass(frozen=True, kw_only=True)
class PopulationSpec:
    """Parameter distributions of one driver population (SUMO vType attributes)."""

    params: dict[str, ParamDist]
    """vType attribute name -> distribution. Krauss car following, SL2015 lane changing."""


def _d(mean: float, std: float, low: float, high: float) -> ParamDist:
    return ParamDist(mean=mean, std=std, low=low, high=high)


# The two populations. Ranges follow typical calibrated Krauss/SL2015 values; they are set once,
# from plausibility, and overlap in every parameter. They differ most in lateral kinematics
# (maxSpeedLat, lcAccelLat): an aggressive driver cuts across the boundary faster.
DEFAULT_POPULATIONS: dict[Population, PopulationSpec] = {
    Population.NORMAL: PopulationSpec(
        params={
            "tau": _d(1.3, 0.2, 0.9, 2.0),
            "accel": _d(2.2, 0.4, 1.2, 3.5),
            "decel": _d(4.0, 0.5, 3.0, 5.5),
            "sigma": _d(0.22, 0.06, 0.05, 0.4),
            "minGap": _d(2.5, 0.4, 1.5, 3.5),
            "speedFactor": _d(1.0, 0.07, 0.85, 1.2),
            "lcAssertive": _d(1.0, 0.3, 0.5, 2.0),
            "lcCooperative": _d(0.9, 0.08, 0.6, 1.0),
            "lcSpeedGain": _d(1.0, 0.3, 0.3, 2.0),
            "lcImpatience": _d(0.1, 0.1, 0.0, 0.5),
            "maxSpeedLat": _d(0.7, 0.12, 0.4, 1.1),
            "lcAccelLat": _d(1.0, 0.3, 0.5, 2.0),
        }
    ),
    Population.AGGRESSIVE: PopulationSpec(
        params={
            "tau": _d(1.05, 0.15, 0.85, 1.6),
            "accel": _d(2.8, 0.5, 1.5, 4.0),
            "decel": _d(4.5, 0.5, 3.5, 6.0),
            "sigma": _d(0.18, 0.06, 0.05, 0.4),
            "minGap": _d(2.0, 0.4, 1.0, 3.0),
            "speedFactor": _d(1.1, 0.07, 0.9, 1.3),
            "lcAssertive": _d(1.6, 0.35, 0.8, 2.4),
            "lcCooperative": _d(0.6, 0.15, 0.2, 1.0),
            "lcSpeedGain": _d(1.5, 0.4, 0.5, 3.0),
            "lcImpatience": _d(0.5, 0.2, 0.0, 1.0),
            "maxSpeedLat": _d(1.6, 0.3, 0.9, 2.5),
            "lcAccelLat": _d(1.2, 0.3, 0.6, 2.2),
        }
    ),
}


NETWORKS = ("default", "taper")
"""The scenario's road networks (:attr:`ScenarioConfig.network`; ``ScenarioConfig.preset``)."""


@dataclass(frozen=True, kw_only=True)
class ScenarioConfig:
    """Everything that defines one simulated data set; its hash keys the cache."""

    network: str = "default"
    """``"default"``: the three-lane road with a long ramp whose last 100 m run parallel, a 250 m
    acceleration lane, 22 m/s. ``"taper"`` (:meth:`preset`): a highway (33 m/s) whose ramp joins at
    an angle through a short parallel acceleration lane and a taper in which the acceleration lane
    narrows before it ends (docs/road.md)."""
    taper_length_m: float = 120.0
    """Length of the taper after the parallel acceleration lane [m] (``"taper"`` only)."""
    seed: int = 42
    """Seed of the demand generator and of SUMO (``--seed``)."""
    minutes: float = 22.0
    """Simulated time [min], including the warm-up."""
    step_length_s: float = 0.033
    """SUMO step [s]. SUMO time is integer milliseconds: 1/30 s is stored as 0.033 s (30.3 Hz)."""
    lane_width_m: float = 3.5
    """Width of every lane [m]."""
    upstream_length_m: float = 500.0
    """Mainline length before the acceleration lane begins [m] (enough for the mainline traffic to
    settle; the ramp may start further upstream, at negative x)."""
    accel_lane_length_m: float = 250.0
    """Length of the parallel acceleration lane [m]."""
    downstream_length_m: float = 400.0
    """Mainline length after the acceleration lane ends [m]."""
    ramp_length_m: float = 1000.0
    """Length of the one-lane on-ramp before the acceleration lane [m] (>= 900 m keeps at least
    30 s of history before most merges)."""
    ramp_offset_m: float = 50.0
    """Lateral distance of the ramp's start from the acceleration lane [m]."""
    mainline_speed_mps: float = 22.22
    """Mainline speed limit [m/s] (80 km/h, an urban expressway)."""
    ramp_speed_mps: float = 16.67
    """Ramp speed limit [m/s] (60 km/h)."""
    mainline_vph: float = 3000.0
    """Mainline demand [veh/h] over the three lanes (3500 with 800 on the ramp congests the
    target lane to stop-and-go at this speed limit)."""
    ramp_vph: float = 800.0
    """Ramp demand [veh/h]."""
    aggressive_share: float = 0.5
    """Share of aggressive drivers among generated vehicles (ramp and mainline)."""
    lateral_resolution_m: float = 0.7
    """Sublane resolution of SL2015 [m] (continuous lateral motion)."""
    sigma_step_s: float = 0.99
    """Krauss ``sigmaStep`` [s]: how often the dawdling perturbation is redrawn (a multiple of the
    step, else SUMO rounds it with a warning per vehicle type)."""
    time_to_teleport_s: float = 120.0
    """SUMO ``--time-to-teleport`` [s]; teleported vehicles are dropped from the tracks."""
    vehicle_length_m: ParamDist = field(default_factory=lambda: _d(4.6, 0.4, 3.8, 5.5))
    """Passenger-car length distribution [m]."""
    vehicle_width_m: float = 1.8
    """Vehicle width [m]."""
    populations: dict[Population, PopulationSpec] = field(default_factory=lambda: dict(DEFAULT_POPULATIONS))
    """Parameter distributions per population."""

    def __post_init__(self) -> None:
        positive = (
            "minutes",
            "step_length_s",
            "lane_width_m",
            "upstream_length_m",
            "accel_lane_length_m",
            "downstream_length_m",
            "ramp_length_m",
            "mainline_speed_mps",
            "ramp_speed_mps",
            "lateral_resolution_m",
            "sigma_step_s",
        )
        for name in positive:
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise ConfigError(f"ScenarioConfig.{name} must be a positive finite number, got {value!r}")
        for name in ("mainline_vph", "ramp_vph"):
            value = getattr(self, name)
            if not np.isfinite(value) or value < 0:
                raise ConfigError(f"ScenarioConfig.{name} must be >= 0 veh/h, got {value!r}")
        if not 0.0 <= self.aggressive_share <= 1.0:
            raise ConfigError(
                f"ScenarioConfig.aggressive_share must lie in [0, 1], got {self.aggressive_share!r}"
            )
        if self.ramp_length_m <= 150.0:
            raise ConfigError(
                f"ScenarioConfig.ramp_length_m must exceed 150 m (its last 100 m run parallel to the "
                f"mainline), got {self.ramp_length_m!r}"
            )
        if round(self.step_length_s * 1000) != self.step_length_s * 1000:
            raise ConfigError(
                f"ScenarioConfig.step_length_s={self.step_length_s!r}: SUMO time is integer milliseconds; "
                "use a multiple of 0.001 s (0.033 for the paper's 30 Hz)"
            )
        if self.network not in NETWORKS:
            raise ConfigError(f"ScenarioConfig.network must be one of {NETWORKS}, got {self.network!r}")
        if not (np.isfinite(self.taper_length_m) and self.taper_length_m > 0):
            raise ConfigError(
                f"ScenarioConfig.taper_length_m must be a positive finite number, got {self.taper_length_m!r}"
            )
        if set(self.populations) != set(Population):
            raise ConfigError(
                f"ScenarioConfig.populations must define {[p.value for p in Population]}, "
                f"got {[p.value for p in self.populations]}"
            )

    # -- derived geometry ------------------------------------------------------------------------
    @property
    def merge_x_m(self) -> float:
        """Global x where the acceleration lane begins [m]."""
        return self.upstream_length_m

    @property
    def accel_end_x_m(self) -> float:
        """Global x where the acceleration lane ends [m]."""
        return self.upstream_length_m + self.accel_lane_length_m

    @property
    def boundary_y_m(self) -> float:
        """Global y of the boundary between the acceleration lane and mainline lane 1 [m] (d = 0)."""
        return -3.0 * self.lane_width_m

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form (used for the cache key and ``summary.json``)."""

        def conv(obj: Any) -> Any:
            if isinstance(obj, Population):
                return obj.value
            if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
                return {f.name: conv(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
            if isinstance(obj, dict):
                return {str(conv(k)): conv(v) for k, v in obj.items()}
            return obj

        out: dict[str, Any] = conv(self)
        if self.network == "default":  # the default network's key as before its field existed
            del out["network"], out["taper_length_m"]
        return out

    @classmethod
    def preset(cls, network: str, **overrides: Any) -> ScenarioConfig:
        """The scenario of a network by name (:data:`NETWORKS`) with its own geometry and speeds.

        ``"taper"``: main-road limit 33 m/s (speed factors put the traffic at 25–33 m/s), ramp
        limit 25 m/s, a 600 m ramp that joins at an angle (40 m offset, straight), a 100 m parallel
        acceleration lane and a 120 m taper; 3000 + 700 veh/h.
        """
        if network not in NETWORKS:
            raise ConfigError(f"unknown network {network!r}; expected one of {NETWORKS}")
        if network == "default":
            return cls(**overrides)
        base: dict[str, Any] = {
            "network": "taper",
            "mainline_speed_mps": 33.0,
            "ramp_speed_mps": 25.0,
            "ramp_length_m": 600.0,
            "ramp_offset_m": 40.0,
            "accel_lane_length_m": 100.0,
            "taper_length_m": 120.0,
            "upstream_length_m": 800.0,
            "downstream_length_m": 500.0,
            "mainline_vph": 3000.0,
            "ramp_vph": 700.0,
        }
        return cls(**{**base, **overrides})

    @property
    def route_edges(self) -> tuple[str, str]:
        """The edges of a main-road route and of a ramp route."""
        if self.network == "taper":
            taper = " ".join(f"taper{j}" for j in range(TAPER_SEGMENTS))
            return f"main_in accel {taper} main_out", f"ramp accel {taper} main_out"
        return "main_in accel main_out", "ramp accel main_out"

    @property
    def merge_end_x_m(self) -> float:
        """Global x where the acceleration lane (with its taper) ends [m]."""
        return self.accel_end_x_m + (self.taper_length_m if self.network == "taper" else 0.0)


def sumo_binary(name: str) -> str:
    """Path of a SUMO executable (``sumo``, ``netconvert``) from the ``eclipse-sumo`` wheel.

    Raises
    ------
    SimulationError
        If the ``eclipse-sumo`` package is not installed.
    """
    try:
        import sumo  # the eclipse-sumo wheel
    except ImportError as exc:  # pragma: no cover - dependency of the package
        raise SimulationError(
            "SUMO is not installed: `pip install eclipse-sumo libsumo` (a dependency of mpcmerge)"
        ) from exc
    path = Path(sumo.SUMO_HOME) / "bin" / name
    if not path.exists():  # pragma: no cover
        raise SimulationError(f"SUMO executable {name!r} not found at {path}; reinstall eclipse-sumo")
    return str(path)


def build_network(cfg: ScenarioConfig, workdir: Path) -> Path:
    """Write the plain-XML network of ``cfg`` into ``workdir`` and compile it with netconvert.

    Returns
    -------
    pathlib.Path
        The ``merge.net.xml`` file.

    Raises
    ------
    SimulationError
        If netconvert fails (its stderr is quoted).
    """
    workdir.mkdir(parents=True, exist_ok=True)
    if cfg.network == "taper":
        return _build_taper_network(cfg, workdir)
    w = cfg.lane_width_m
    x0, x1, x2 = 0.0, cfg.merge_x_m, cfg.accel_end_x_m
    x3 = x2 + cfg.downstream_length_m
    yb = cfg.boundary_y_m  # left border of the acceleration lane and the ramp lane
    rx0 = x1 - cfg.ramp_length_m
    nodes = f"""<nodes>
    <node id="main_start" x="{x0}" y="0" type="priority"/>
    <node id="merge_start" x="{x1}" y="0" type="priority"/>
    <node id="merge_end" x="{x2}" y="0" type="priority"/>
    <node id="main_end" x="{x3}" y="0" type="priority"/>
    <node id="ramp_start" x="{rx0}" y="{yb - cfg.ramp_offset_m}" type="priority"/>
</nodes>
"""
    v_main, v_ramp = cfg.mainline_speed_mps, cfg.ramp_speed_mps
    # the ramp approaches at a shallow angle, then runs parallel for its last 100 m
    ramp_shape = f"{rx0},{yb - cfg.ramp_offset_m} {x1 - 100.0},{yb} {x1},{yb}"
    edges = f"""<edges>
    <edge id="main_in" from="main_start" to="merge_start" numLanes="3" speed="{v_main}" width="{w}"
          spreadType="right" shape="{x0},0 {x1},0"/>
    <edge id="accel" from="merge_start" to="merge_end" numLanes="4" speed="{v_main}" width="{w}"
          spreadType="right" shape="{x1},0 {x2},0"/>
    <edge id="main_out" from="merge_end" to="main_end" numLanes="3" speed="{v_main}" width="{w}"
          spreadType="right" shape="{x2},0 {x3},0"/>
    <edge id="ramp" from="ramp_start" to="merge_start" numLanes="1" speed="{v_ramp}" width="{w}"
          spreadType="right" shape="{ramp_shape}"/>
</edges>
"""
    connections = """<connections>
    <connection from="main_in" to="accel" fromLane="0" toLane="1"/>
    <connection from="main_in" to="accel" fromLane="1" toLane="2"/>
    <connection from="main_in" to="accel" fromLane="2" toLane="3"/>
    <connection from="ramp" to="accel" fromLane="0" toLane="0"/>
    <connection from="accel" to="main_out" fromLane="1" toLane="0"/>
    <connection from="accel" to="main_out" fromLane="2" toLane="1"/>
    <connection from="accel" to="main_out" fromLane="3" toLane="2"/>
</connections>
"""
    return _netconvert(workdir, nodes, edges, connections)


TAPER_SEGMENTS = 5
"""Edges of the taper: lane 0 narrows from edge to edge (SUMO keeps a lane's width along an edge)."""
TAPER_END_WIDTH_M = 2.0
"""Width of lane 0 on the taper's last edge [m] (it narrows from the lane width in equal steps)."""


def taper_widths(cfg: ScenarioConfig) -> list[float]:
    """Lane 0's width on each taper edge [m]: equal steps from the lane width down to TAPER_END_WIDTH_M.

    Its left boundary stays on the main road's edge line, so its centre moves left by half of each
    step (0.15 m at the defaults: less than the tracks' glitch filter, 0.3 m per frame).
    """
    w = cfg.lane_width_m
    step = (w - TAPER_END_WIDTH_M) / TAPER_SEGMENTS
    return [w - step * (j + 1) for j in range(TAPER_SEGMENTS)]


def _build_taper_network(cfg: ScenarioConfig, workdir: Path) -> Path:
    """The ``"taper"`` network: a ramp at an angle, a short parallel acceleration lane, a taper.

    The taper is :data:`TAPER_SEGMENTS` short four-lane edges on which lane 0 narrows
    (:func:`taper_widths`); its right boundary moves left while its left one stays on the main
    road's edge, so a vehicle that keeps to its centre moves left with it. Lane 0 of the last one
    has no outgoing connection.
    """
    w = cfg.lane_width_m
    x0, x1, x2 = 0.0, cfg.merge_x_m, cfg.accel_end_x_m
    seg = cfg.taper_length_m / TAPER_SEGMENTS
    xs = [x2 + seg * j for j in range(TAPER_SEGMENTS + 1)]
    x4 = xs[-1] + cfg.downstream_length_m
    yb = cfg.boundary_y_m
    rx0 = x1 - cfg.ramp_length_m
    taper_nodes = "".join(
        f'    <node id="taper_{j}" x="{xs[j]}" y="0" type="priority"/>\n'
        for j in range(1, TAPER_SEGMENTS + 1)
    )
    nodes = f"""<nodes>
    <node id="main_start" x="{x0}" y="0" type="priority"/>
    <node id="merge_start" x="{x1}" y="0" type="priority"/>
    <node id="taper_0" x="{x2}" y="0" type="priority"/>
{taper_nodes}    <node id="main_end" x="{x4}" y="0" type="priority"/>
    <node id="ramp_start" x="{rx0}" y="{yb - cfg.ramp_offset_m}" type="priority"/>
</nodes>
"""
    v_main, v_ramp = cfg.mainline_speed_mps, cfg.ramp_speed_mps
    ramp_shape = f"{rx0},{yb - cfg.ramp_offset_m} {x1},{yb}"  # straight: it joins at an angle
    taper_edges = "".join(
        f'    <edge id="taper{j}" from="taper_{j}" to="taper_{j + 1}" numLanes="4" speed="{v_main}" '
        f'width="{w}" spreadType="right" shape="{xs[j]},0 {xs[j + 1]},0">\n'
        f'        <lane index="0" width="{width:.3f}"/>\n    </edge>\n'
        for j, width in enumerate(taper_widths(cfg))
    )
    last = TAPER_SEGMENTS - 1
    edges = f"""<edges>
    <edge id="main_in" from="main_start" to="merge_start" numLanes="3" speed="{v_main}" width="{w}"
          spreadType="right" shape="{x0},0 {x1},0"/>
    <edge id="accel" from="merge_start" to="taper_0" numLanes="4" speed="{v_main}" width="{w}"
          spreadType="right" shape="{x1},0 {x2},0"/>
{taper_edges}    <edge id="main_out" from="taper_{TAPER_SEGMENTS}" to="main_end" numLanes="3" speed="{v_main}"
          width="{w}" spreadType="right" shape="{xs[-1]},0 {x4},0"/>
    <edge id="ramp" from="ramp_start" to="merge_start" numLanes="1" speed="{v_ramp}" width="{w}"
          spreadType="right" shape="{ramp_shape}"/>
</edges>
"""
    chain = ["accel", *(f"taper{j}" for j in range(TAPER_SEGMENTS))]
    links = [
        '    <connection from="main_in" to="accel" fromLane="0" toLane="1"/>',
        '    <connection from="main_in" to="accel" fromLane="1" toLane="2"/>',
        '    <connection from="main_in" to="accel" fromLane="2" toLane="3"/>',
        '    <connection from="ramp" to="accel" fromLane="0" toLane="0"/>',
    ]
    for a, b in itertools.pairwise(chain):
        links += [f'    <connection from="{a}" to="{b}" fromLane="{k}" toLane="{k}"/>' for k in range(4)]
    links += [
        f'    <connection from="taper{last}" to="main_out" fromLane="{k + 1}" toLane="{k}"/>'
        for k in range(3)
    ]
    connections = "<connections>\n" + "\n".join(links) + "\n</connections>\n"
    return _netconvert(workdir, nodes, edges, connections)


def _netconvert(workdir: Path, nodes: str, edges: str, connections: str) -> Path:
    """Write the plain-XML files and compile them into ``merge.net.xml``."""
    (workdir / "merge.nod.xml").write_text(nodes)
    (workdir / "merge.edg.xml").write_text(edges)
    (workdir / "merge.con.xml").write_text(connections)
    net = workdir / "merge.net.xml"
    cmd = [
        sumo_binary("netconvert"),
        "--node-files", str(workdir / "merge.nod.xml"),
        "--edge-files", str(workdir / "merge.edg.xml"),
        "--connection-files", str(workdir / "merge.con.xml"),
        "--output-file", str(net),
        "--no-turnarounds", "true",
        "--junctions.join", "false",
        "--no-internal-links", "false",
        "--offset.disable-normalization", "true",
        "--geometry.remove", "false",
    ]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if proc.returncode != 0 or not net.exists():
        raise SimulationError(f"netconvert failed (exit {proc.returncode}): {proc.stderr.strip()[:2000]}")
    return net


def sample_vehicle_params(spec: PopulationSpec, rng: np.random.Generator) -> dict[str, float]:
    """Draw one vehicle's vType parameters from a population (keys in sorted order)."""
    return {name: spec.params[name].sample(rng) for name in sorted(spec.params)}


def _arrivals(rate_vph: float, horizon_s: float, rng: np.random.Generator) -> np.ndarray:
    """Poisson arrival times [s] on [0, horizon_s) at ``rate_vph``."""
    if rate_vph <= 0:
        return np.zeros(0)
    mean_gap = 3600.0 / rate_vph
    n_max = int(horizon_s / mean_gap * 1.5 + 50)
    t = np.cumsum(rng.exponential(mean_gap, size=n_max))
    while t[-1] < horizon_s:  # pragma: no cover - n_max is generous
        t = np.concatenate([t, t[-1] + np.cumsum(rng.exponential(mean_gap, size=n_max))])
    return t[t < horizon_s]


def write_routes(cfg: ScenarioConfig, path: Path) -> dict[str, Population]:
    """Write the demand (one vType per vehicle) to ``path``; return vehicle id -> population.

    Vehicle ids are integers as strings, in departure order, so that they are stable for a seed.
    """
    rng = np.random.default_rng(cfg.seed)
    horizon = cfg.minutes * 60.0
    main_route, ramp_route = cfg.route_edges
    streams = [("main", t, main_route, "random") for t in _arrivals(cfg.mainline_vph, horizon, rng)] + [
        ("ramp", t, ramp_route, "0") for t in _arrivals(cfg.ramp_vph, horizon, rng)
    ]
    streams.sort(key=lambda x: (x[1], x[0]))
    lines = ["<routes>"]
    populations: dict[str, Population] = {}
    for i, (_, t_dep, route, depart_lane) in enumerate(streams):
        vid = str(i)
        pop = Population.AGGRESSIVE if rng.random() < cfg.aggressive_share else Population.NORMAL
        params = sample_vehicle_params(cfg.populations[pop], rng)
        length = cfg.vehicle_length_m.sample(rng)
        attrs = " ".join(f'{k}="{v:.4f}"' for k, v in params.items())
        lines.append(
            f'  <vType id="t{vid}" vClass="passenger" carFollowModel="Krauss" laneChangeModel="SL2015" '
            f'length="{length:.3f}" width="{cfg.vehicle_width_m:.3f}" sigmaStep="{cfg.sigma_step_s:.3f}" '
            f'speedDev="0" latAlignment="center" {attrs}>'
            f'<param key="population" value={quoteattr(pop.value)}/></vType>'
        )
        lines.append(
            f'  <vehicle id="{vid}" type="t{vid}" depart="{t_dep:.3f}" departLane="{depart_lane}" '
            f'departSpeed="max" departPos="base"><route edges="{route}"/></vehicle>'
        )
        populations[vid] = pop
    lines.append("</routes>")
    path.write_text("\n".join(lines) + "\n")
    return populations
