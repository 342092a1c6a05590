"""A planning step with a scene of 20 vehicles against the same step with one vehicle.

The QP does not grow with the number of vehicles (only ``q, l, u`` change), so a scene should cost
little more than one vehicle. Measured on recorded scenes:

1. MPC + oracle episodes in recorded traffic (``--traffic recorded``) over ``--events`` default
   events; every step with at least ``--vehicles`` perceived vehicles is kept, as the scene of the
   ``--vehicles`` nearest ones, each with its recorded future as forecast (10 s at 0.1 s).
2. The kept steps of each episode are replayed in order through two fresh MPC planners side by
   side, step by step: one gets the whole scene, the other the scene's critical vehicle alone (the
   one that decided the whole scene's state; the HDV when it cruises) with its forecast. Reported:
   ``PlanResult.step_time_s`` (the whole planning step: forecast checks, the scene's decision, QP
   data, the OSQP solve) and ``solve_time_s``, median and p99, and their ratios.
3. The same with the other vehicles placed where they cannot matter (two lanes away): the QPs are
   then identical, so the difference is the scene's own cost (roles, states, the minimum).
4. Steps 2 and 3 with the default ``MPCConfig()`` (its shifted warm start: each step starts from
   the previous step's solution shifted by one step) and again with
   a planner that does not shift (:class:`UnshiftedMPC`, the unshifted warm start of before: OSQP
   continues from the previous step's solution), with the OSQP iterations.

    python -m benchmarks.bench_scene --data DATA [--events 12] [--vehicles 20] [--out benchmarks/results]

Writes ``bench_scene.json`` and ``bench_scene.md``. Target: the 20-vehicle step takes at most 1.3×
the one-vehicle step, median and p99.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks._machine import machine_info
from mpcmerge.data.dataset import load_dataset
from mpcmerge.data.io import atomic_open, write_json
from mpcmerge.planning.base import Observation, PlanResult
from mpcmerge.planning.mpc import MPCPlanner, SolverFallbackWarning
from mpcmerge.prediction.base import Prediction
from mpcmerge.prediction.models.kinematic import OraclePredictor
from mpcmerge.sim.closed_loop import make_scenario, run_episode
from mpcmerge.sim.evaluate import _cached_traffic_index, select_events
from mpcmerge.sim.traffic import recorded_traffic

TARGET = 1.3


class _Recorder:
    """Delegates to an MPC and keeps each step's observation."""

    def __init__(self) -> None:
        self.inner = MPCPlanner()
        self.name, self.config = self.inner.name, self.inner.config
        self.steps: list[Observation] = []

    def reset(self) -> None:
        self.inner.reset()
        self.steps = []

    def plan(self, observation: Observation, prediction: Any) -> PlanResult:
        self.steps.append(observation)
        return self.inner.plan(observation, prediction)


def record_scenes(data: str, n_events: int, n_vehicles: int) -> list[list[tuple[Observation, dict]]]:
    """Per episode, the consecutive steps with at least ``n_vehicles`` perceived vehicles."""
    ds = load_dataset(data)
    index = _cached_traffic_index(str(ds.folder))
    tracks = {int(v): g.reset_index(drop=True) for v, g in ds.tracks.groupby("vehicle_id")}
    oracle = OraclePredictor.from_series(index.series)
    episodes = []
    for event in select_events(ds.merge_events(), n_events):
        scenario = make_scenario(event, tracks[int(event.features["vehicle_id"])])
        n = int(np.floor((scenario.t1_s - scenario.t0_s) / 0.1 + 1e-9)) + 1
        times = scenario.t0_s + 0.1 * np.arange(n)
        traffic = recorded_traffic(index, event, times, ego_s0_m=scenario.ego0.s_m, ego_length_m=4.6)
        rec = _Recorder()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", SolverFallbackWarning)
            run_episode(scenario, rec, oracle, traffic=traffic)
        steps = []
        for obs in rec.steps:
            if len(obs.others) < n_vehicles:
                continue
            near = sorted(obs.others, key=lambda o: abs(o.state.s_m - obs.ego.s_m))[:n_vehicles]
            hdv = [o for o in obs.others if o.vehicle_id == obs.others[0].vehicle_id]
            others = tuple(hdv + [o for o in near if o.vehicle_id != hdv[0].vehicle_id])[:n_vehicles]
            scene = dataclasses.replace(obs, others=others)
            preds = {o.vehicle_id: _future(oracle, o.vehicle_id, obs.t_s) for o in others}
            steps.append((scene, preds))
        if steps:
            episodes.append(steps)
    return episodes


def _future(oracle: OraclePredictor, vid: int, t_now: float) -> Prediction:
    t, x = oracle._tracks[vid]
    upto = max(1, int(np.searchsorted(t, t_now + 1e-9)))
    return oracle.predict_arrays(t[:upto], x[:upto], 10.0, dt_s=0.1, vehicle_id=vid)


def _far(obs: Observation, preds: dict[int, Prediction], keep: int) -> tuple[Observation, dict]:
    """The scene with every vehicle but ``keep`` moved two lanes to the left, forecasts too."""
    moved = tuple(
        o if o.vehicle_id == keep else dataclasses.replace(o, d_m=o.d_m + 7.0, in_ego_lane=False)
        for o in obs.others
    )
    shifted = {vid: p if vid == keep else dataclasses.replace(p, d_m=p.d_m + 7.0) for vid, p in preds.items()}
    return dataclasses.replace(obs, others=moved), shifted


class UnshiftedMPC(MPCPlanner):
    """The MPC with the unshifted warm start (OSQP continues from the previous step's solution)."""

    def _shift_iterate(self, obs: Observation) -> bool:
        return False


def replay(
    episodes: list[list[tuple[Observation, dict]]], mode: str, shifted: bool = True
) -> dict[str, np.ndarray]:
    """Step and solve times of the whole scenes against one vehicle, interleaved step by step."""
    keys = ("scene_step", "one_step", "scene_solve", "one_solve", "scene_iter", "one_iter")
    times: dict[str, list[float]] = {k: [] for k in keys}
    same_state = []
    for steps in episodes:
        cls = MPCPlanner if shifted else UnshiftedMPC
        scene_planner, one_planner = cls(), cls()
        for obs, preds in steps:
            probe = scene_planner.qp_data(obs, preds).scene
            assert probe is not None
            keep = probe.critical_id if probe.critical_id is not None else obs.others[0].vehicle_id
            one_obs = dataclasses.replace(obs, others=tuple(o for o in obs.others if o.vehicle_id == keep))
            scene_obs, scene_preds = _far(obs, preds, keep) if mode == "irrelevant" else (obs, preds)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", SolverFallbackWarning)
                a = scene_planner.plan(scene_obs, scene_preds)
                b = one_planner.plan(one_obs, {keep: preds[keep]})
            times["scene_step"].append(a.step_time_s)
            times["one_step"].append(b.step_time_s)
            times["scene_solve"].append(a.solve_time_s)
            times["one_solve"].append(b.solve_time_s)
            times["scene_iter"].append(a.iterations)
            times["one_iter"].append(b.iterations)
            same_state.append(a.state == b.state)
    out = {k: np.asarray(v) for k, v in times.items()}
    out["same_state"] = np.asarray(same_state)
    return out


def _stats(t: dict[str, np.ndarray]) -> dict[str, Any]:
    def q(x: np.ndarray, p: float) -> float:
        return float(np.percentile(x, p) * 1e3)

    res: dict[str, Any] = {
        "n_steps": len(t["scene_step"]),
        "same_state_share": float(np.mean(t["same_state"])),
        "iterations": {
            who: {"median": float(np.median(t[f"{who}_iter"])), "mean": float(np.mean(t[f"{who}_iter"]))}
            for who in ("scene", "one")
        },
    }
    for kind in ("step", "solve"):
        for who in ("scene", "one"):
            res[f"{who}_{kind}_ms"] = {"median": q(t[f"{who}_{kind}"], 50), "p99": q(t[f"{who}_{kind}"], 99)}
        res[f"{kind}_ratio"] = {
            p: res[f"scene_{kind}_ms"][p] / res[f"one_{kind}_ms"][p] for p in ("median", "p99")
        }
    res["assembly_ms"] = {
        who: {
            "median": q(t[f"{who}_step"] - t[f"{who}_solve"], 50),
            "p99": q(t[f"{who}_step"] - t[f"{who}_solve"], 99),
        }
        for who in ("scene", "one")
    }
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, help="data folder (mpcmerge data simulate)")
    ap.add_argument("--events", type=int, default=12, help="events, evenly spaced by id (default 12)")
    ap.add_argument("--vehicles", type=int, default=20, help="vehicles per scene (default 20)")
    ap.add_argument("--out", default="benchmarks/results")
    args = ap.parse_args()
    t0 = time.perf_counter()
    episodes = record_scenes(args.data, args.events, args.vehicles)
    recorded_s = time.perf_counter() - t0
    results = {}
    for name, mode, shifted in (
        ("recorded", "recorded", True),
        ("irrelevant", "irrelevant", True),
        ("recorded_unshifted", "recorded", False),
        ("irrelevant_unshifted", "irrelevant", False),
    ):
        print(f"replaying: {name}", flush=True)
        results[name] = _stats(replay(episodes, mode, shifted))
    doc = {
        "benchmark": "bench_scene",
        "machine": machine_info(),
        "data": args.data,
        "events": args.events,
        "vehicles": args.vehicles,
        "episodes_with_scenes": len(episodes),
        "target_ratio": TARGET,
        "recording_s": round(recorded_s, 1),
        "load_average_at_end": list(os.getloadavg()),
        "results": results,
    }
    out = Path(args.out)
    write_json(doc, out / "bench_scene.json")
    lines = [
        "# Planning step: a 20-vehicle scene against one vehicle (`bench_scene`)",
        "",
        f"`python -m benchmarks.bench_scene --data {args.data} --events {args.events} "
        f"--vehicles {args.vehicles}`; commit {doc['machine'].get('git_commit', '?')}, "
        f"{doc['machine'].get('cpu', '?')}. MPC (N = 100) with the recorded future of every vehicle as "
        f"its forecast; the two planners run side by side on the same steps. Target: ≤ {TARGET}×. "
        f"Load average at the end: {os.getloadavg()[0]:.2f}.",
        "",
        "| scenes | warm start | steps | step median [ms] scene / one | ratio | step p99 [ms] scene / one "
        "| ratio | QP solve median / p99 ratio | OSQP iterations mean scene / one "
        "| assembly median [ms] scene / one | same state |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    names = {
        "recorded": f"recorded ({args.vehicles} nearest vehicles)",
        "irrelevant": f"{args.vehicles} vehicles, all but one two lanes away",
    }
    for key, r in results.items():
        mode, _, shift = key.partition("_")
        it = r["iterations"]
        lines.append(
            f"| {names[mode]} | {'unshifted' if shift else 'shifted (default)'} | {r['n_steps']} | "
            f"{r['scene_step_ms']['median']:.3f} / "
            f"{r['one_step_ms']['median']:.3f} | {r['step_ratio']['median']:.2f} | "
            f"{r['scene_step_ms']['p99']:.2f} / {r['one_step_ms']['p99']:.2f} | "
            f"{r['step_ratio']['p99']:.2f} | "
            f"{r['solve_ratio']['median']:.2f} / {r['solve_ratio']['p99']:.2f} | "
            f"{it['scene']['mean']:.0f} / {it['one']['mean']:.0f} | "
            f"{r['assembly_ms']['scene']['median']:.3f} / {r['assembly_ms']['one']['median']:.3f} | "
            f"{r['same_state_share']:.0%} |"
        )
    with atomic_open(out / "bench_scene.md", "w") as fh:
        fh.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
