"""Planner fuzzing: random scenes over the whole observation space, stepped by every planner.

Each **case** is a planner stepping through 1–5 consecutive scenes (a sequence: warm starts,
hysteresis and the previous plan carry over), from a fresh ``reset()``. A step after the first
either evolves the last scene by one control interval (the ADS moved by its command, its measured
acceleration that command with noise, sometimes beyond the actuator limits; the others at
constant speed; new forecasts) or jumps to a fresh random scene (a warm start that no longer
fits). A scene (:func:`random_scene`) has 0–30 perceived vehicles, speeds 0–60 m/s (some
perceived vehicles slightly negative), gaps of zero, overlapping vehicles, vehicles in and out of
the lane (and the sensor's ``in_ego_lane`` sometimes contradicting the offset), positions up to
1e5 m away, ego accelerations at and beyond the actuator limits, lengths and widths of zero; no
forecast, a single one, or a mapping of random valid forecasts (1–150 steps of 0.1–0.5 s, first
step up to 1 s after the observation, margins, merge probabilities, modes).

A share of the steps (``--bad``, default 3 %) is made **out of contract** on purpose (a stale,
misaligned or unknown vehicle's forecast, a negative or too large speed, an absurd acceleration):
those must raise :class:`~mpcmerge.exceptions.ConfigError` naming the field.

Counted per planner (``rule``: ``RuleBasedPlanner()``; ``mpc``: ``MPCPlanner()``, its 10 ms
deadline with the wall-clock guard; ``cmpc``: ``ContingencyMPCPlanner()``, the registry's
``"cmpc"`` with ``MPCConfig()``'s wall-clock guard): ok steps, ConfigErrors by field, and
**out-of-contract outcomes**: a non-finite command, a command outside ``[−a_d, a_max]``, a jerk
beyond the limits the planner claims, a ConfigError for an in-contract input or none for an
out-of-contract one, any other exception, a step over ``MPCConfig.deadline_ms`` (MPC planners)
by its process CPU time, also at the least of 5 replays of its case (the case again, from its
seed, on a fresh planner). The step's wall time and CPU time (median, p99, p99.9, max). On a
shared machine the wall time is the CPU time plus the wait for a core: steps over the deadline
by wall time only are counted, and some of their cases replayed, as information.

    python -m benchmarks.fuzz_planner [--n 2000] [--seed 0] [--bad 0.03] [--blas-threads 1] [--out DIR]

``--n`` is the number of scenes (each planned by every planner). Writes ``fuzz_planner.json`` and
``.md`` into ``--out`` (default ``benchmarks/results``); progress on stderr.
"""

from __future__ import annotations

import argparse
import math
import os
import re
import sys
import time
import warnings
from collections import Counter
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from benchmarks._machine import machine_info
from mpcmerge.data.io import atomic_open, write_json
from mpcmerge.exceptions import ConfigError
from mpcmerge.planning.base import (
    ClampedInputWarning,
    Observation,
    Planner,
    PlanResult,
    PlanStatus,
    SurroundingVehicle,
    VehicleState,
)
from mpcmerge.planning.contingency import ContingencyMPCPlanner
from mpcmerge.planning.mpc import MPCPlanner, SolverFallbackWarning
from mpcmerge.planning.params import StrategyParams
from mpcmerge.planning.rule import RuleBasedPlanner
from mpcmerge.prediction.base import Prediction

DT_S = 0.1
"""Control interval of the sequences [s]."""
MAX_CASE_STEPS = 5
"""Longest sequence of one case."""
N_EXAMPLES = 5
"""Examples kept of each kind of failure."""
N_REPLAY = 30
"""Cases with a step over the deadline by wall time only replayed at most."""
REPLAYS = 3
"""Replays of each such case."""
N_REPLAY_CPU = 500
"""Cases with a step over the deadline by CPU time replayed at most."""
REPLAYS_CPU = 5
"""Replays of each such case (the least wall time of a step counts)."""
JERK_TOLERANCE_MPS2 = 0.1
"""Tolerance of the jerk check of the command [m/s^2 over one interval]: the MPC's solution passes
its own check (:func:`~mpcmerge.planning.mpc.constraints_hold`, 0.05 + 1 % on each row: the initial
acceleration and the jerk), not the exact bounds; the largest excess seen is about 0.02."""
BAD_KINDS = (
    "stale",
    "misaligned",
    "unknown_id",
    "negative_ego_speed",
    "too_fast",
    "absurd_accel",
)
"""Out-of-contract inputs (module notes)."""
EXPECTED_FIELD = {
    "stale": r"stale.*Prediction\.t_s\[0\]",
    "misaligned": r"misaligned.*Prediction\.t_s\[0\]",
    "unknown_id": r"not in Observation\.others",
    "negative_ego_speed": r"Observation\.ego\.v_mps",
    "too_fast": r"Observation\.(ego|others\[\d+\]\.state)\.v_mps",
    "absurd_accel": r"Observation\.ego\.a_mps2",
}
"""What the ConfigError of each out-of-contract input must name."""
_FIELD = re.compile(
    r"(Observation\.others\[\d+\]\.state\.v_mps|Observation\.[A-Za-z0-9_.]+|Prediction\.[a-z_]+(\[0\])?"
    r"|SurroundingVehicle\.[a-z_]+|not in Observation\.others|QP data)"
)


def _pick(rng: np.random.Generator, *options: Any) -> Any:
    return options[int(rng.integers(len(options)))]


def random_prediction(
    rng: np.random.Generator, t_s: float, vehicle: SurroundingVehicle, right: float, left: float
) -> Prediction:
    """A random valid forecast of ``vehicle`` made at ``t_s`` (module notes)."""
    h = int(_pick(rng, 1, 2, 10, 50, 100, 100, 150))
    dt = float(_pick(rng, 0.1, 0.1, 0.2, 0.5))
    lead = float(_pick(rng, dt, dt, 0.0, rng.uniform(0.0, 1.0)))
    tau = lead + dt * np.arange(h)
    st = vehicle.state
    accel = float(_pick(rng, 0.0, rng.uniform(-6.0, 3.0), -9.0))
    v = st.v_mps + accel * tau
    if rng.random() < 0.9:
        v = np.maximum(v, 0.0)
    s = st.s_m + np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(tau))])
    s = s + st.v_mps * tau[0] + rng.normal(0.0, 0.5) * tau
    rate = float(_pick(rng, 0.0, rng.uniform(-1.5, 1.5), np.sign(right - vehicle.d_m) * rng.uniform(0, 2)))
    d = vehicle.d_m + rate * tau
    margin = float(_pick(rng, 0.0, rng.uniform(0.0, 1.5))) * tau
    kw: dict[str, Any] = {}
    if rng.random() < 0.3:
        kw["p_merge"] = np.maximum.accumulate(np.clip(rng.uniform(-0.5, 1.2, h), 0.0, 1.0))
    if rng.random() < 0.3:
        k = int(rng.integers(2, 4))
        modes = np.empty((k, h, 3))
        for m in range(k):
            a_m = rng.uniform(-6.0, 2.0)
            v_m = np.maximum(st.v_mps + a_m * tau, 0.0)
            modes[m, :, 0] = st.s_m + np.cumsum(v_m) * dt
            modes[m, :, 1] = vehicle.d_m + rng.uniform(-2.0, 2.0) * tau
            modes[m, :, 2] = v_m
        kw["modes"] = modes
        kw["mode_probs"] = rng.dirichlet(np.ones(k))
    return Prediction(
        t_s=t_s + tau,
        s_m=s,
        d_m=d,
        v_mps=v,
        s_margin_m=margin,
        d_margin_m=0.3 * margin,
        predictor="fuzz",
        **kw,
    )


def random_vehicle(
    rng: np.random.Generator, vid: int, ego: VehicleState, right: float, left: float
) -> SurroundingVehicle:
    """A random perceived vehicle around the ADS (module notes)."""
    gap = float(_pick(rng, 0.0, rng.uniform(-30.0, 30.0), rng.uniform(-200.0, 300.0), rng.uniform(-1e5, 1e5)))
    v = float(_pick(rng, 0.0, 60.0, rng.uniform(0.0, 60.0), rng.uniform(0.0, 60.0), rng.uniform(-3.0, 0.0)))
    a = float(_pick(rng, 0.0, 0.0, rng.uniform(-15.0, 5.0), -6.0))
    top = min(left, right + 3.5)
    d = float(
        _pick(
            rng,
            rng.uniform(right, top),  # in the lane
            rng.uniform(right - 7.0, right),  # on the ramp / next lane right
            rng.uniform(top, top + 5.0),  # left of the lane (on the lane line, next lane)
            rng.uniform(-1000.0, 1000.0),  # far away
        )
    )
    in_lane = right <= d < left
    if rng.random() < 0.1:
        in_lane = not in_lane  # the sensor's call contradicts the offset
    return SurroundingVehicle(
        vehicle_id=vid,
        state=VehicleState(s_m=ego.s_m + gap, v_mps=v, a_mps2=a),
        d_m=d,
        length_m=float(_pick(rng, 0.0, rng.uniform(2.0, 25.0), 4.5)),
        in_ego_lane=bool(in_lane),
        width_m=float(_pick(rng, 0.0, 1.8, rng.uniform(1.0, 3.0))),
    )


@dataclass
class Scene:
    """One step's inputs."""

    observation: Observation
    predictions: Any
    bad: str = ""
    """The out-of-contract change made to it (``""``: none)."""


def _ego_accel(rng: np.random.Generator, p: StrategyParams) -> float:
    return float(
        _pick(
            rng, -p.a_d_mps2, p.a_max_mps2, rng.uniform(-p.a_d_mps2, p.a_max_mps2), 0.0, rng.uniform(-15, 15)
        )
    )


def _forecasts(rng: np.random.Generator, obs: Observation) -> Any:
    kind = rng.random()
    if kind < 0.2 or not obs.others:
        return None
    right, left = obs.lane_boundary_d_m, obs.lane_left_boundary_d_m
    if kind < 0.3:
        return random_prediction(rng, obs.t_s, obs.others[0], right, left)
    share = rng.uniform(0.2, 1.0)
    return {
        o.vehicle_id: random_prediction(rng, obs.t_s, o, right, left)
        for o in obs.others
        if rng.random() < share
    }


def random_scene(rng: np.random.Generator, t_s: float, params: StrategyParams) -> Scene:
    """A random in-contract scene at ``t_s`` (module notes)."""
    right = float(_pick(rng, 0.0, rng.uniform(-10.0, 10.0)))
    left = float(_pick(rng, math.inf, right + rng.uniform(0.5, 8.0)))
    v = float(_pick(rng, 0.0, 60.0, rng.uniform(0.0, 60.0), rng.uniform(0.0, 33.0), rng.uniform(0.0, 1e-3)))
    ego = VehicleState(
        s_m=float(_pick(rng, 0.0, rng.uniform(-1e5, 1e5))), v_mps=v, a_mps2=_ego_accel(rng, params)
    )
    n = int(_pick(rng, 0, 1, 2, rng.integers(0, 31), rng.integers(20, 31)))
    others = tuple(random_vehicle(rng, int(i), ego, right, left) for i in rng.permutation(1000)[:n])
    obs = Observation(
        t_s=t_s,
        ego=ego,
        others=others,
        ego_length_m=float(_pick(rng, 4.6, 0.0, rng.uniform(2.0, 20.0))),
        lane_boundary_d_m=right,
        lane_left_boundary_d_m=left,
    )
    return Scene(obs, _forecasts(rng, obs))


def evolve(rng: np.random.Generator, scene: Scene, result: PlanResult | None) -> Scene:
    """The scene one control interval later (module notes)."""
    obs = scene.observation
    ego = obs.ego
    a_cmd = result.accel_mps2 if result is not None else ego.a_mps2
    v = max(ego.v_mps + a_cmd * DT_S, 0.0)
    a = a_cmd + (rng.normal(0.0, 0.3) if rng.random() < 0.5 else 0.0)
    if rng.random() < 0.05:
        a += float(_pick(rng, -6.0, 6.0))  # a bump: beyond the limits for a moment
    new_ego = VehicleState(s_m=ego.s_m + 0.5 * (ego.v_mps + v) * DT_S, v_mps=min(v, 60.0), a_mps2=a)
    others = tuple(
        replace(
            o,
            state=VehicleState(
                s_m=o.state.s_m + o.state.v_mps * DT_S, v_mps=o.state.v_mps, a_mps2=o.state.a_mps2
            ),
        )
        for o in obs.others
    )
    new = replace(obs, t_s=obs.t_s + DT_S, ego=new_ego, others=others)
    return Scene(new, _forecasts(rng, new))


def make_bad(rng: np.random.Generator, scene: Scene) -> Scene:
    """The scene made out of contract in one of :data:`BAD_KINDS` (module notes)."""
    obs = scene.observation
    kinds = list(BAD_KINDS)
    if not obs.others:
        kinds = [k for k in kinds if k not in ("stale", "misaligned", "unknown_id")]
    kind = str(_pick(rng, *kinds))
    ego = obs.ego
    preds = dict(scene.predictions) if isinstance(scene.predictions, dict) else {}
    if kind in ("stale", "misaligned", "unknown_id"):
        o = obs.others[0]
        pred = random_prediction(rng, obs.t_s, o, obs.lane_boundary_d_m, obs.lane_left_boundary_d_m)
        first = float(pred.t_s[0])
        if kind == "unknown_id":
            preds[max(x.vehicle_id for x in obs.others) + 1] = pred
            return Scene(obs, preds, kind)
        if kind == "stale":  # starting before the observation, or wholly before it
            target = obs.t_s - rng.uniform(0.01, 5.0)
            if rng.random() < 0.5:
                target -= float(pred.t_s[-1]) - first
        else:  # starting more than FORECAST_MAX_LEAD_S after it
            target = obs.t_s + rng.uniform(1.01, 5.0)
        preds[o.vehicle_id] = replace(pred, t_s=pred.t_s + (target - first))
        return Scene(obs, preds, kind)
    if kind == "too_fast" and obs.others and rng.random() < 0.5:
        i = int(rng.integers(len(obs.others)))
        o = obs.others[i]
        fast = replace(
            o, state=replace(o.state, v_mps=float(_pick(rng, 1.0, -1.0)) * rng.uniform(90.01, 1e4))
        )
        others = (*obs.others[:i], fast, *obs.others[i + 1 :])
        return Scene(replace(obs, others=others), scene.predictions, kind)
    if kind == "negative_ego_speed":
        new = replace(ego, v_mps=-float(_pick(rng, 1e-6, rng.uniform(1e-3, 30.0))))
    elif kind == "too_fast":
        new = replace(ego, v_mps=rng.uniform(90.01, 1e4))
    else:
        new = replace(ego, a_mps2=float(_pick(rng, 1.0, -1.0)) * rng.uniform(50.01, 1e4))
    return Scene(replace(obs, ego=new), scene.predictions, kind)


# -- running ---------------------------------------------------------------------------------------


def make_planners() -> dict[str, Planner]:
    """The planners fuzzed (module notes)."""
    return {"rule": RuleBasedPlanner(), "mpc": MPCPlanner(), "cmpc": ContingencyMPCPlanner()}


@dataclass
class Tally:
    """What one planner's steps gave."""

    steps: int = 0
    ok: int = 0
    clamped: int = 0
    fallbacks: int = 0
    emergencies: int = 0
    config_errors: Counter = field(default_factory=Counter)
    """ConfigErrors of out-of-contract inputs, by the field the message names."""
    failures: Counter = field(default_factory=Counter)
    """Out-of-contract outcomes by kind."""
    examples: dict[str, list[dict[str, Any]]] = field(default_factory=dict)
    times_ms: list[float] = field(default_factory=list)
    """Wall time of each step that returned [ms]."""
    cpu_ms: list[float] = field(default_factory=list)
    """Process CPU time of each step that returned [ms] (what a loaded machine does not inflate)."""
    step_ms: dict[tuple[int, int], float] = field(default_factory=dict)
    """Wall time by (case, step) [ms]."""
    step_cpu_ms: dict[tuple[int, int], float] = field(default_factory=dict)
    """CPU time by (case, step) [ms]."""
    cpu_over: list[tuple[int, int, dict[str, Any]]] = field(default_factory=list)
    """(case, step, example) of the steps over the deadline by CPU time (replayed)."""
    jerk_exempt: Counter = field(default_factory=Counter)
    """Steps whose command leaves the jerk limits where the planner does not claim them, by cause."""
    over_deadline: list[tuple[int, int, float]] = field(default_factory=list)
    """(case, step, ms) of the steps over the deadline by wall time but not by CPU time (replayed)."""

    def fail(self, kind: str, example: dict[str, Any]) -> None:
        self.failures[kind] += 1
        kept = self.examples.setdefault(kind, [])
        if len(kept) < N_EXAMPLES:
            kept.append(example)


def _describe(scene: Scene) -> dict[str, Any]:
    obs = scene.observation
    preds = scene.predictions
    n_pred = 0 if preds is None else 1 if isinstance(preds, Prediction) else len(preds)
    return {
        "t_s": obs.t_s,
        "ego": [obs.ego.s_m, obs.ego.v_mps, obs.ego.a_mps2],
        "vehicles": len(obs.others),
        "forecasts": n_pred,
        "bad": scene.bad,
    }


def _field(message: str) -> str:
    m = _FIELD.search(message)
    return re.sub(r"\[\d+\]\.state", "[i].state", m.group(1)) if m else message[:60]


def _jerk_exempt(planner: Planner, scene: Scene, res: PlanResult, params: StrategyParams, a0: float) -> str:
    """Why the planner does not claim the jerk limits on this step (``""``: it claims them).

    The MPC planners: not at standstill (a negative command becomes 0) nor for the previous-plan
    fallback. The rule planner: not at standstill nor when ``a_0`` lies outside the state's
    acceleration band (the band wins). Their docstrings say so.
    """
    if scene.observation.ego.v_mps <= 0.0:
        return "standstill"
    if isinstance(planner, RuleBasedPlanner):
        rta = res.state.value == "rta"
        lo = -(params.a_d_mps2 if rta else params.a_comfort_mps2)
        if not lo <= a0 <= params.a_max_mps2:
            return f"a0 outside the {res.state.value} band"
        return ""
    return res.fallback if res.fallback == "previous plan" else ""


def plan_step(
    name: str,
    planner: Planner,
    scene: Scene,
    tally: Tally,
    where: dict[str, Any],
    params: StrategyParams,
    deadline_ms: float | None,
) -> PlanResult | None:
    """Plan one step and count its outcome; the result (``None`` when it raised)."""
    tally.steps += 1
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        res = planner.plan(scene.observation, scene.predictions)
    except ConfigError as exc:
        msg = str(exc)
        example = {**where, **_describe(scene), "error": msg}
        if not scene.bad:
            tally.fail("ConfigError for an in-contract input", example)
        elif not re.search(EXPECTED_FIELD[scene.bad], msg):
            tally.fail(f"ConfigError not naming the field ({scene.bad})", example)
        else:
            tally.config_errors[_field(msg)] += 1
        return None
    except Exception as exc:  # every other exception is a failure to count
        tally.fail(f"{type(exc).__name__}", {**where, **_describe(scene), "error": repr(exc)[:300]})
        return None
    ms = (time.perf_counter() - t0) * 1e3
    cpu_ms = (time.process_time() - c0) * 1e3
    tally.times_ms.append(ms)
    tally.cpu_ms.append(cpu_ms)
    tally.step_ms[(where["case"], where["step"])] = ms
    tally.step_cpu_ms[(where["case"], where["step"])] = cpu_ms
    example = {**where, **_describe(scene), "accel_mps2": res.accel_mps2, "ms": round(ms, 3)}
    if scene.bad:
        tally.fail(f"accepted an out-of-contract input ({scene.bad})", example)
        return res
    a = res.accel_mps2
    failed = False
    if not math.isfinite(a):
        tally.fail("non-finite command", example)
        return res
    if not -params.a_d_mps2 - 1e-9 <= a <= params.a_max_mps2 + 1e-9:
        tally.fail("command outside [-a_d, a_max]", example)
        failed = True
    a0 = min(max(scene.observation.ego.a_mps2, -params.a_d_mps2), params.a_max_mps2)
    rule_rta = isinstance(planner, RuleBasedPlanner) and res.state.value == "rta"
    j_lo = (
        params.jerk_emergency_mps3
        if (not isinstance(planner, RuleBasedPlanner) or rule_rta)
        else params.jerk_max_mps3
    )
    lo = a0 - j_lo * DT_S - JERK_TOLERANCE_MPS2
    hi = a0 + params.jerk_max_mps3 * DT_S + JERK_TOLERANCE_MPS2
    if not lo <= a <= hi:
        why = _jerk_exempt(planner, scene, res, params, a0)
        if why:
            tally.jerk_exempt[why] += 1
        else:
            tally.fail("jerk beyond the claimed limits", {**example, "a0_clamped": a0})
            failed = True
    if deadline_ms is not None and cpu_ms > deadline_ms:  # replayed later (module notes)
        tally.cpu_over.append((where["case"], where["step"], {**example, "cpu_ms": round(cpu_ms, 3)}))
    elif deadline_ms is not None and ms > deadline_ms:
        tally.over_deadline.append((where["case"], where["step"], ms))  # replayed later
    if not failed:
        tally.ok += 1
    tally.clamped += res.ego_accel_clamped
    tally.fallbacks += res.status is PlanStatus.FALLBACK
    tally.emergencies += res.emergency
    return res


def case_length(seed: int, case: int) -> int:
    """How many scenes case ``case`` has (1–:data:`MAX_CASE_STEPS`, a third of the cases one)."""
    rng = np.random.default_rng([seed, case, 0])
    return 1 if rng.random() < 1 / 3 else int(rng.integers(2, MAX_CASE_STEPS + 1))


def run_case(
    seed: int,
    case: int,
    name: str,
    planner: Planner,
    tally: Tally,
    bad_share: float,
    params: StrategyParams,
    deadline_ms: float | None,
) -> int:
    """``planner`` steps through case ``case`` from a fresh ``reset()``; the number of scenes.

    The case's scenes come from ``default_rng([seed, case])``: the first is the same for every
    planner, an evolved one follows the planner's own command (module notes).
    """
    rng = np.random.default_rng([seed, case])
    steps = case_length(seed, case)
    scene = random_scene(rng, float(_pick(rng, 0.0, rng.uniform(-100.0, 1e5))), params)
    planner.reset()
    last: PlanResult | None = None
    for k in range(steps):
        if k:
            fresh = rng.random() >= 0.7
            nxt = evolve(rng, scene, last)  # drawn either way: the case's draws do not depend on it
            scene = random_scene(rng, scene.observation.t_s + DT_S, params) if fresh else nxt
        planned = make_bad(rng, scene) if rng.random() < bad_share else scene
        last = plan_step(name, planner, planned, tally, {"case": case, "step": k}, params, deadline_ms)
    return steps


def _percentiles(ms: list[float]) -> dict[str, float]:
    if not ms:
        return {"p50_ms": 0.0, "p99_ms": 0.0, "p999_ms": 0.0, "max_ms": 0.0}
    a = np.asarray(ms)
    p50, p99, p999 = np.percentile(a, [50, 99, 99.9])
    return {
        "p50_ms": round(float(p50), 3),
        "p99_ms": round(float(p99), 3),
        "p999_ms": round(float(p999), 3),
        "max_ms": round(float(a.max()), 3),
    }


def _least_times(
    seed: int,
    cases: list[int],
    name: str,
    bad_share: float,
    params: StrategyParams,
    deadline_ms: float,
    reps: int,
) -> tuple[dict[tuple[int, int], float], dict[tuple[int, int], float]]:
    """Least wall and CPU time of each step of ``cases`` over ``reps`` replays on fresh planners."""
    wall: dict[tuple[int, int], float] = {}
    cpu: dict[tuple[int, int], float] = {}
    for case in cases:
        for _ in range(reps):
            again = Tally()
            run_case(seed, case, name, make_planners()[name], again, bad_share, params, deadline_ms)
            for key, ms in again.step_ms.items():
                wall[key] = min(wall.get(key, math.inf), ms)
                cpu[key] = min(cpu.get(key, math.inf), again.step_cpu_ms[key])
    return wall, cpu


def replay_over_deadline(
    seed: int, tally: Tally, name: str, bad_share: float, params: StrategyParams, deadline_ms: float
) -> dict[str, Any]:
    """Replay the cases of the steps over the deadline; which stay over (module notes).

    Steps over it by CPU time: every case (at most :data:`N_REPLAY_CPU`) :data:`REPLAYS_CPU` times
    on a fresh planner; a step whose least CPU time stays over the deadline is an out-of-contract
    outcome. Steps over it by wall time only: the first :data:`N_REPLAY` cases :data:`REPLAYS`
    times, as information (on a loaded machine the wall time stays over on a replay too). With the
    wall-clock guard a replayed command may differ slightly: the case is the same.
    """
    cpu_cases = sorted({c for c, _, _ in tally.cpu_over})[:N_REPLAY_CPU]
    _, least_cpu = _least_times(seed, cpu_cases, name, bad_share, params, deadline_ms, REPLAYS_CPU)
    cpu_still = 0
    for case, step, example in tally.cpu_over:
        best = least_cpu.get((case, step), math.inf)  # not replayed (or not reached): counted over
        if best > deadline_ms:
            cpu_still += 1
            tally.ok -= 1
            tally.fail(
                f"step over the deadline (CPU time, least of {REPLAYS_CPU} replays)",
                {**example, "least_cpu_ms": round(best, 3)},
            )
    wall_cases = sorted({c for c, _, _ in tally.over_deadline})
    done = wall_cases[:N_REPLAY]
    least_wall, _ = _least_times(seed, done, name, bad_share, params, deadline_ms, REPLAYS)
    wall_still = sum(least_wall.get((c, k), -math.inf) > deadline_ms for c, k, _ in tally.over_deadline)
    return {
        "steps_over_by_cpu_time": len(tally.cpu_over),
        "cpu_replayed_cases": len(cpu_cases),
        "cpu_still_over": cpu_still,
        "cpu_least_max_ms": round(
            max([least_cpu.get((c, k), 0.0) for c, k, _ in tally.cpu_over] or [0.0]), 3
        ),
        "steps_over_by_wall_time": len(tally.over_deadline),
        "wall_cases": len(wall_cases),
        "wall_replayed_cases": len(done),
        "wall_still_over": int(wall_still),
    }


def main(argv: list[str] | None = None) -> None:
    """Command-line entry point (module notes)."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--n", type=int, default=2000, help="scenes (each planned by every planner)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--bad", type=float, default=0.03, help="share of out-of-contract steps")
    parser.add_argument(
        "--blas-threads",
        type=int,
        default=1,
        help="BLAS threads (1: as a planner process on a vehicle; OpenBLAS's spinning threads "
        "inflate the step's CPU time on a loaded machine); 0: the library default",
    )
    parser.add_argument("--out", default="benchmarks/results")
    args = parser.parse_args(argv)
    if args.blas_threads > 0:
        from threadpoolctl import threadpool_limits  # type: ignore[import-untyped]

        threadpool_limits(limits=args.blas_threads, user_api="blas")
    warnings.simplefilter("ignore", SolverFallbackWarning)
    warnings.simplefilter("ignore", ClampedInputWarning)
    params = StrategyParams()
    planners = make_planners()
    deadlines = {
        n: (p.config.realtime.deadline_ms if isinstance(p, MPCPlanner) else None) for n, p in planners.items()
    }
    tallies = {n: Tally() for n in planners}
    started = time.perf_counter()
    load_start = round(os.getloadavg()[0], 2)
    scenes = cases = 0
    with tqdm(total=args.n, desc="scenes", file=sys.stderr, mininterval=5.0) as bar:
        while scenes < args.n:
            steps = 0
            for name, planner in planners.items():
                steps = run_case(
                    args.seed, cases, name, planner, tallies[name], args.bad, params, deadlines[name]
                )
            cases += 1
            scenes += steps
            bar.update(steps)
    wall_s = time.perf_counter() - started
    load_end = round(os.getloadavg()[0], 2)
    out_planners = []
    for name, tally in tallies.items():
        d = deadlines[name]
        replay = None
        if d is not None and (tally.over_deadline or tally.cpu_over):
            replay = replay_over_deadline(args.seed, tally, name, args.bad, params, d)
        cpu = _percentiles(tally.cpu_ms)
        entry: dict[str, Any] = {
            "name": name,
            "planner": type(planners[name]).__name__,
            "deadline_ms": d,
            "steps": tally.steps,
            "ok": tally.ok,
            "clamped": tally.clamped,
            "fallbacks": tally.fallbacks,
            "emergencies": tally.emergencies,
            "config_errors": dict(sorted(tally.config_errors.items())),
            "out_of_contract": dict(sorted(tally.failures.items())),
            "out_of_contract_total": int(sum(tally.failures.values())),
            "jerk_exempt": dict(sorted(tally.jerk_exempt.items())),
            "examples": tally.examples,
            **_percentiles(tally.times_ms),
            "cpu": cpu,
            "replay": replay,
        }
        out_planners.append(entry)
    total = sum(e["out_of_contract_total"] for e in out_planners)
    result = {
        "machine": machine_info(),
        "n": args.n,
        "seed": args.seed,
        "bad_share": args.bad,
        "blas_threads": args.blas_threads,
        "scenes": scenes,
        "cases": cases,
        "wall_s": round(wall_s, 1),
        "load_average": [load_start, load_end],
        "planners": out_planners,
        "out_of_contract_total": total,
        "target": "0 out-of-contract outcomes",
        "target_met": total == 0,
    }
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_json(result, out / "fuzz_planner.json")
    lines = _report(result)
    with atomic_open(out / "fuzz_planner.md", "w") as fh:
        fh.write("\n".join(lines) + "\n")
    print("\n".join(lines))


def _report(result: dict[str, Any]) -> list[str]:
    m = result["machine"]
    lines = [
        "# Planner fuzzing",
        "",
        f"Machine: {m.get('cpu')}, {m.get('cores')} cores; commit {m.get('git_commit')}; {m.get('utc')}.",
        "",
        f"{result['scenes']} random scenes in {result['cases']} cases (sequences of 1–{MAX_CASE_STEPS} "
        f"steps), seed {result['seed']}, {100 * result['bad_share']:g} % of the steps out of contract "
        f"on purpose; {result['wall_s']} s; BLAS threads {result['blas_threads'] or 'default'}.",
        "",
        "| planner | steps | ok | ConfigErrors (bad inputs) | out of contract | clamped a₀ | fallbacks "
        "| emergencies | p50 [ms] | p99 [ms] | p99.9 [ms] | max [ms] |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for e in result["planners"]:
        lines.append(
            f"| {e['name']} | {e['steps']} | {e['ok']} | {sum(e['config_errors'].values())} | "
            f"{e['out_of_contract_total']} | {e['clamped']} | {e['fallbacks']} | {e['emergencies']} | "
            f"{e['p50_ms']} | {e['p99_ms']} | {e['p999_ms']} | {e['max_ms']} |"
        )
    lines += ["", f"Target: {result['target']}: {'met' if result['target_met'] else 'not met'}.", ""]
    for e in result["planners"]:
        lines.append(
            f"**{e['name']}** ConfigErrors by field: "
            + (", ".join(f"`{k}` {v}" for k, v in e["config_errors"].items()) or "none")
            + "."
        )
        lines.append(
            "Out of contract: "
            + (", ".join(f"{k} {v}" for k, v in e["out_of_contract"].items()) or "none")
            + "."
        )
        r = e["replay"]
        if r is not None:
            lines.append(
                f"Steps over the deadline by CPU time: {r['steps_over_by_cpu_time']}; their cases replayed "
                f"alone {REPLAYS_CPU} times (the first {r['cpu_replayed_cases']}, at most {N_REPLAY_CPU}; "
                f"a step of a case not replayed counts as over): {r['cpu_still_over']} stay over (largest "
                f"least CPU time of a replayed step {r['cpu_least_max_ms']} ms). By wall time only: "
                f"{r['steps_over_by_wall_time']} in {r['wall_cases']} cases; the first "
                f"{r['wall_replayed_cases']} cases replayed {REPLAYS} times: {r['wall_still_over']} stay "
                "over (information)."
            )
        c = e["cpu"]
        lines.append(
            f"CPU time per step: p50 {c['p50_ms']}, p99 {c['p99_ms']}, p99.9 {c['p999_ms']}, "
            f"max {c['max_ms']} ms."
        )
        lines.append(
            "Jerk beyond a₀ + [−j, j_max]·dt where the planner does not claim it: "
            + (", ".join(f"{k} {v}" for k, v in e["jerk_exempt"].items()) or "none")
            + "."
        )
        lines.append("")
    lines += [
        "Step: wall time of one `plan` call (the table), its process CPU time (below). Out of "
        "contract: a non-finite command, one outside [−a_d, a_max], a jerk beyond the limits the "
        "planner claims (relative to the clamped a₀: the MPCs a₀ + [−j_emergency, j_max]·dt except at "
        "standstill and for the previous-plan fallback, the rule planner its state's jerk limits "
        "unless a₀ lies outside the state's band), a ConfigError for an in-contract input (or one not "
        "naming the field, or none for an out-of-contract input), any other exception, a step over "
        f"`MPCConfig.deadline_ms` (MPC planners) by CPU time also at the least of {REPLAYS_CPU} "
        "replays of its case alone: on this shared machine (2 cores, other jobs running; load "
        f"average at the start and the end of the run: {result['load_average'][0]} / "
        f"{result['load_average'][1]}) the wall time is the CPU time plus the time the step waited "
        "for a core, and the CPU time itself varies with the load. Examples of each: "
        "`fuzz_planner.json` (case and step; `run_case(seed, case, ...)` regenerates a case).",
    ]
    return lines


if __name__ == "__main__":
    main()
