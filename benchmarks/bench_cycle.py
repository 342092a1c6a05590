"""The whole planning cycle: style update + prediction for up to 8 HDVs + MPC, and closed-loop throughput.

Planning cycle (one control step of 0.1 s), over the recorded states of real merges: ``--events``
events' HDVs are taken from the data folder and slid through their merges in step, aligned on their
LCP (HDV 0 is the one the ADS reacts to; it is placed behind it as in the closed loop, and moves by
its own commands). Every step, for each of the first ``n`` HDVs (``n`` in ``--hdvs``):

* style: its :class:`OnlineStyleEstimator` receives the recorded samples since the last step
  (``push``) and is asked for P(aggressive) (``estimate``); only after the HDV's point A;
* prediction: one ``predict_arrays_batch`` call for the ``n`` HDVs (10 s at 0.1 s, with their
  style probabilities), for the transformer (the model folder's default) and CV;
* plan: ``MPCPlanner.plan`` (``qp_data`` + warm-started OSQP solve) on HDV 0's prediction.

Each part is timed, and the whole step; median and p99 over all steps of ``--primaries`` passes
(pass ``r`` puts event ``r`` in front of the ADS and the next ``n − 1`` events beside it).

Two settings (:data:`SETTINGS`):

* ``every-step``: a new forecast of every HDV every step; ``MPCConfig()`` (its 10 ms deadline:
  warm OSQP within an iteration budget, PIQP for cold steps and failed solves);
* ``real-time``: :class:`~mpcmerge.prediction.models.refresh.RefreshingPredictor` (a vehicle's forecast
  is made again after 0.5 s, at once when it leaves its forecast; at most 2 period or style
  refreshes per step) and the same ``MPCConfig()``.

Closed-loop throughput: simulated seconds per wall second of ``run_episode`` over the first
``--throughput-events`` events, single process, for MPC + transformer (with the online style
estimate) in both settings and MPC + oracle, with the episodes' collision and fallback counts.
torch uses ``--threads`` threads (default 1). Models are loaded before timing.

    python -m benchmarks.bench_cycle --data /tmp/dfinal --models /tmp/pred_models \\
        --style /tmp/style_out/dfinal/classifier_clusters.json [--out benchmarks/results]

Writes ``bench_cycle.json`` and ``bench_cycle.md`` into ``--out``.
"""

from __future__ import annotations

import argparse
import json
import time
import warnings
from pathlib import Path

import numpy as np

from benchmarks._machine import machine_info
from mpcmerge.data.dataset import load_dataset
from mpcmerge.data.io import atomic_open, write_json
from mpcmerge.planning.base import Observation, SurroundingVehicle, VehicleState
from mpcmerge.planning.model import actuator_lag_model
from mpcmerge.planning.mpc import MPCConfig, MPCPlanner, SolverFallbackWarning
from mpcmerge.prediction.models.refresh import RefreshingPredictor
from mpcmerge.prediction.windows import STATE_COLUMNS
from mpcmerge.sim.closed_loop import make_scenario, run_episode
from mpcmerge.sim.evaluate import select_events
from mpcmerge.style.online import OnlineStyleEstimator

TARGET_CYCLE_P99_MS = 10.0
"""The issue's target: planning cycle p99 ≤ 10 ms."""
TARGET_REALTIME_FACTOR = 200.0
"""The issue's target: closed loop with MPC and transformer at least 200× real time on one core."""
TARGET_ORACLE_FACTOR = 500.0
"""The issue's target: closed loop with MPC and the oracle at least 500× real time on one core."""
TARGET_HDVS = 8
"""The cycle target is for 8 HDVs (both settings)."""
HORIZON_S = 10.0
DT_S = 0.1
SETTINGS: dict[str, dict] = {
    "every-step": {"refresh": None, "mpc": {}},
    "real-time": {"refresh": {"interval_s": 0.5, "max_refresh": 2}, "mpc": {}},
}
"""The two settings compared: forecast refresh (``RefreshingPredictor`` arguments, ``None``: every
step) and ``MPCConfig`` overrides."""


def _predictor(base, setting: str):
    refresh = SETTINGS[setting]["refresh"]
    return base if refresh is None else RefreshingPredictor(base, **refresh)


def _planner(setting: str) -> MPCPlanner:
    return MPCPlanner(MPCConfig(**SETTINGS[setting]["mpc"]))


class _Hdv:
    """One HDV's recorded arrays and its merge (what the cycle reads)."""

    def __init__(self, ev, track) -> None:
        f = ev.features
        self.event_id = int(f["event_id"])
        self.t = track["t_s"].to_numpy(dtype=float)
        self.states = np.column_stack([track[c].to_numpy(dtype=float) for c in STATE_COLUMNS])
        self.s, self.v, self.d = (track[c].to_numpy(dtype=float) for c in ("s_m", "vs_mps", "d_m"))
        self.t_lcp = float(f["t_LCP_s"])
        self.t_a = float(f["t_A_s"])
        self.boundary = float(f["boundary_d_m"])
        self.length = float(f["length_m"])
        self.vehicle_id = int(f["vehicle_id"])

    def upto(self, t: float) -> int:
        """Rows observed at ``t`` (at least one)."""
        return max(1, int(np.searchsorted(self.t, t + 1e-9)))


def _load(data: str, n_events: int):
    ds = load_dataset(data)
    events = select_events(ds.merge_events(), n_events)
    tracks = [
        ds.tracks[ds.tracks["vehicle_id"] == ev.features["vehicle_id"]].reset_index(drop=True)
        for ev in events
    ]
    return events, tracks


def run_pass(
    primary: int,
    n_hdv: int,
    hdvs: list[_Hdv],
    scenarios: list,
    predictor,
    style,
    max_steps: int | None,
    setting: str = "every-step",
) -> dict[str, list[float]]:
    """One pass of the cycle: HDV ``primary`` in front of the ADS, the next ``n_hdv − 1`` beside it."""
    group = [hdvs[(primary + j) % len(hdvs)] for j in range(n_hdv)]
    sc = scenarios[primary]
    lead = group[0]
    n = int(np.floor((sc.t1_s - sc.t0_s) / DT_S + 1e-9)) + 1
    if max_steps is not None:
        n = min(n, max_steps)
    planner = _planner(setting)
    if hasattr(predictor, "reset"):
        predictor.reset()
    ad, bd = actuator_lag_model(DT_S, sc.config.actuator_lag_s)
    x = np.array([sc.ego0.s_m, sc.ego0.v_mps, sc.ego0.a_mps2])
    estimators: list[OnlineStyleEstimator | None] = [None] * n_hdv
    next_sample = [0] * n_hdv
    p_aggr: list[float | None] = [None] * n_hdv
    out: dict[str, list[float]] = {"style": [], "prediction": [], "plan": [], "cycle": [], "style_active": []}
    for i in range(n):
        t0 = sc.t0_s + i * DT_S
        # every HDV at the same phase of its merge as HDV 0 (aligned on LCP), within its record
        times = [float(np.clip(h.t_lcp + (t0 - lead.t_lcp), h.t[0], h.t[-1])) for h in group]
        uptos = [h.upto(t) for h, t in zip(group, times, strict=True)]
        t_h = times[0]
        s_h, v_h, d_h = (float(np.interp(t_h, lead.t, a)) for a in (lead.s, lead.v, lead.d))
        other = SurroundingVehicle(
            vehicle_id=lead.vehicle_id,
            state=VehicleState(s_m=s_h, v_mps=v_h),
            d_m=d_h,
            length_m=lead.length,
            in_ego_lane=bool(d_h >= lead.boundary),
        )
        obs = Observation(
            t_s=t_h,
            ego=VehicleState(s_m=float(x[0]), v_mps=float(x[1]), a_mps2=float(x[2])),
            others=(other,),
            ego_length_m=sc.config.ego_length_m,
            lane_boundary_d_m=lead.boundary,
        )
        histories = [(h.t[:u], h.states[:u]) for h, u in zip(group, uptos, strict=True)]
        start = time.perf_counter()
        active = 0
        if style is not None:
            for j, (h, t, u) in enumerate(zip(group, times, uptos, strict=True)):
                if t < h.t_a:
                    continue
                if estimators[j] is None:
                    estimators[j] = OnlineStyleEstimator(
                        style, t_a_s=h.t_a, d_a_m=float(np.interp(h.t_a, h.t, h.d)), boundary_d_m=h.boundary
                    )
                    next_sample[j] = int(np.searchsorted(h.t, h.t_a, side="right"))
                est = estimators[j]
                assert est is not None
                for k in range(next_sample[j], u):
                    est.push(float(h.t[k]), float(h.d[k]))
                next_sample[j] = max(next_sample[j], u)
                p_aggr[j] = est.estimate().p_aggressive
                active += 1
        t_style = time.perf_counter()
        if isinstance(predictor, RefreshingPredictor):
            ids = [h.vehicle_id for h in group]
            preds = predictor.predict_arrays_batch(
                histories, HORIZON_S, dt_s=DT_S, p_aggressive=p_aggr, vehicle_ids=ids
            )
        else:
            preds = predictor.predict_arrays_batch(histories, HORIZON_S, dt_s=DT_S, p_aggressive=p_aggr)
        t_pred = time.perf_counter()
        res = planner.plan(obs, preds[0])
        end = time.perf_counter()
        out["style"].append(t_style - start)
        out["prediction"].append(t_pred - t_style)
        out["plan"].append(end - t_pred)
        out["cycle"].append(end - start)
        out["style_active"].append(active)
        x = ad @ x + bd[:, 0] * res.accel_mps2
        if x[1] < 0.0:
            x[1], x[2] = 0.0, max(x[2], 0.0)
    return out


def _stats_ms(values: list[float]) -> dict:
    ms = np.asarray(values) * 1e3
    return {
        "n": len(ms),
        "median_ms": round(float(np.median(ms)), 4),
        "p99_ms": round(float(np.percentile(ms, 99)), 4),
        "max_ms": round(float(ms.max()), 3),
    }


def bench_cycle(args, events, tracks) -> dict:
    from mpcmerge.prediction.training.pipeline import load_models

    bundle = load_models(args.models)
    predictors = {"transformer": bundle.default, "cv": bundle.predictors["cv"]}
    sizes = [int(n) for n in args.hdvs.split(",")]
    for p in predictors.values():
        if hasattr(p, "warm_up"):  # compile the network's batch buckets before timing
            p.warm_up(max(sizes))
    style = None
    if args.style:
        from mpcmerge.style.classifier import StyleClassifier
        from mpcmerge.style.persistence import load_model

        style = load_model(args.style, StyleClassifier)
    hdvs = [_Hdv(ev, tr) for ev, tr in zip(events, tracks, strict=True)]
    scenarios = [make_scenario(ev, tr) for ev, tr in zip(events, tracks, strict=True)]
    if max(sizes) > len(hdvs):
        raise SystemExit(f"--hdvs asks for {max(sizes)} HDVs but --events gives {len(hdvs)}")
    results: dict[str, dict] = {}
    for setting, name in ((s, n) for s in args.settings.split(",") for n in args.predictors.split(",")):
        predictor = _predictor(predictors[name], setting)
        # warm-up: the first calls of a torch model allocate
        run_pass(0, max(sizes), hdvs, scenarios, predictor, style, max_steps=5, setting=setting)
        for n_hdv in sizes:
            acc: dict[str, list[float]] = {
                "style": [],
                "prediction": [],
                "plan": [],
                "cycle": [],
                "style_active": [],
            }
            for r in range(min(args.primaries, len(hdvs))):
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", SolverFallbackWarning)
                    part = run_pass(r, n_hdv, hdvs, scenarios, predictor, style, args.max_steps, setting)
                for k, v in part.items():
                    acc[k].extend(v)
            entry = {k: _stats_ms(acc[k]) for k in ("style", "prediction", "plan", "cycle")}
            entry["steps_with_style_updates"] = int(np.sum(np.asarray(acc["style_active"]) > 0))
            entry["mean_estimators_per_step"] = round(float(np.mean(acc["style_active"])), 2)
            if isinstance(predictor, RefreshingPredictor):
                entry["model_share"] = round(predictor.stats.model_share, 4)
            results[f"{setting}/{name}:{n_hdv}"] = entry
    return results


def bench_throughput(args, events, tracks) -> dict:
    from mpcmerge.prediction.models.kinematic import OraclePredictor
    from mpcmerge.prediction.registry import cached_model
    from mpcmerge.sim.evaluate import _cached_style

    transformer = cached_model(str(args.models))  # loaded (and compiled) before timing
    if hasattr(transformer, "warm_up"):
        transformer.warm_up(1)
    style = _cached_style(str(args.style)) if args.style else None
    out = {}
    n = min(args.throughput_events, len(events))
    settings = {
        "mpc+transformer every-step": ("transformer", "every-step"),
        "mpc+transformer real-time": ("transformer", "real-time"),
        "mpc+oracle every-step": ("oracle", "every-step"),
    }
    for label, (kind, setting) in settings.items():
        sim_s = wall_s = 0.0
        per_episode = []
        collisions = fallbacks = 0
        for ev, tr in zip(events[:n], tracks[:n], strict=True):
            sc = make_scenario(ev, tr)
            base = transformer if kind == "transformer" else OraclePredictor(tr)
            predictor = _predictor(base, setting)
            planner = _planner(setting)
            t0 = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", SolverFallbackWarning)
                ep = run_episode(sc, planner, predictor, style if kind == "transformer" else None)
            wall = time.perf_counter() - t0
            sim = len(ep.series) * DT_S
            sim_s += sim
            wall_s += wall
            per_episode.append(round(sim / wall, 1))
            collisions += int(ep.metrics["collision"])
            fallbacks += int(ep.metrics["fallbacks"])
        out[label] = {
            "episodes": n,
            "simulated_s": round(sim_s, 1),
            "wall_s": round(wall_s, 3),
            "realtime_factor": round(sim_s / wall_s, 1),
            "realtime_factor_per_episode": per_episode,
            "style_estimate": kind == "transformer" and style is not None,
            "collisions": collisions,
            "fallback_steps": fallbacks,
        }
    return out


def _verdict(met: bool | None) -> str:
    return "not measured" if met is None else "met" if met else "not met"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default="/tmp/dfinal")
    parser.add_argument("--models", required=True, help="model folder of `mpcmerge predict train`")
    parser.add_argument("--style", default=None, help="style classifier (classifier_*.json)")
    parser.add_argument("--out", default="benchmarks/results")
    parser.add_argument("--events", type=int, default=16, help="HDVs (events) of the cycle")
    parser.add_argument("--hdvs", default="1,4,8,16", help="numbers of HDVs per cycle")
    parser.add_argument("--predictors", default="transformer,cv")
    parser.add_argument("--settings", default=",".join(SETTINGS), help=f"of {list(SETTINGS)}")
    parser.add_argument("--primaries", type=int, default=8, help="passes (each event in front once)")
    parser.add_argument("--max-steps", type=int, default=None, help="steps per pass (default: whole merge)")
    parser.add_argument("--throughput-events", type=int, default=8, help="episodes (of --events)")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    events, tracks = _load(args.data, args.events)
    cycle = bench_cycle(args, events, tracks)
    throughput = bench_throughput(args, events, tracks) if args.throughput_events > 0 else {}
    n_max = max(int(n) for n in args.hdvs.split(","))
    n_target = TARGET_HDVS if TARGET_HDVS in {int(n) for n in args.hdvs.split(",")} else n_max
    keys8 = [f"{setting}/transformer:{n_target}" for setting in args.settings.split(",")]
    keys8 = [k for k in keys8 if k in cycle]
    worst8 = max(keys8, key=lambda k: cycle[k]["cycle"]["p99_ms"], default=None)
    tput = [v["realtime_factor"] for k, v in throughput.items() if k.startswith("mpc+transformer")]
    oracle = [v["realtime_factor"] for k, v in throughput.items() if k.startswith("mpc+oracle")]
    out = {
        "benchmark": "cycle",
        "machine": machine_info(),
        "config": {
            "events": [int(ev.features["event_id"]) for ev in events],
            "hdvs": args.hdvs,
            "predictors": args.predictors,
            "settings": {k: SETTINGS[k] for k in args.settings.split(",")},
            "primaries": args.primaries,
            "max_steps": args.max_steps,
            "throughput_events": args.throughput_events,
            "torch_threads": args.threads,
            "style": args.style,
            "models": str(args.models),
            "horizon_s": HORIZON_S,
            "dt_s": DT_S,
        },
        "cycle": cycle,
        "throughput": throughput,
        "targets": {
            "cycle_p99_ms": TARGET_CYCLE_P99_MS,
            "cycle_p99_worst": worst8,
            "cycle_p99_met": bool(cycle[worst8]["cycle"]["p99_ms"] <= TARGET_CYCLE_P99_MS)
            if worst8 is not None
            else None,
            "realtime_factor": TARGET_REALTIME_FACTOR,
            "realtime_factor_met": bool(min(tput) >= TARGET_REALTIME_FACTOR) if tput else None,
            "oracle_factor": TARGET_ORACLE_FACTOR,
            "oracle_factor_met": bool(min(oracle) >= TARGET_ORACLE_FACTOR) if oracle else None,
        },
    }
    write_json(out, Path(args.out) / "bench_cycle.json")
    m = out["machine"]
    lines = [
        "# Planning cycle and closed-loop throughput",
        "",
        f"Machine: {m['cpu']}, {m['cores']} cores; commit {m['git_commit']}; {m['utc']}. torch threads: "
        f"{args.threads}; events {out['config']['events']}; {args.primaries} passes"
        f"{'' if args.max_steps is None else f' of at most {args.max_steps} steps'}; "
        f"style classifier: {args.style or 'none'}.",
        "",
        "| predictor:HDVs | steps | style median/p99 [ms] | prediction median/p99 [ms] "
        "| MPC plan median/p99 [ms] | cycle median [ms] | cycle p99 [ms] | cycle max [ms] |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, r in cycle.items():
        lines.append(
            f"| {name} | {r['cycle']['n']} | {r['style']['median_ms']:.3f} / {r['style']['p99_ms']:.3f} "
            f"| {r['prediction']['median_ms']:.3f} / {r['prediction']['p99_ms']:.3f} "
            f"| {r['plan']['median_ms']:.3f} / {r['plan']['p99_ms']:.3f} "
            f"| {r['cycle']['median_ms']:.3f} | {r['cycle']['p99_ms']:.3f} | {r['cycle']['max_ms']:.2f} |"
        )
    t = out["targets"]
    lines += [
        "",
        "Cycle: style push + estimate for every HDV past its point A, one `predict_arrays_batch` for all "
        "HDVs (10 s at 0.1 s), `MPCPlanner.plan` (qp_data + warm OSQP) on HDV 0. Settings: "
        "`every-step` (a forecast of every HDV every step), `real-time` "
        "(`RefreshingPredictor(interval_s=0.5, max_refresh=2)`); both `MPCConfig()` (10 ms deadline). "
        f"Target p99 ≤ {TARGET_CYCLE_P99_MS:g} ms ({n_target} HDVs, transformer, both settings; worst "
        f"{worst8}): {_verdict(t['cycle_p99_met'])}.",
    ]
    if throughput:
        lines += [
            "",
            "| closed loop | episodes | simulated [s] | wall [s] | × real time | collisions "
            "| fallback steps |",
            "|---|---|---|---|---|---|---|",
        ]
        for name, r in throughput.items():
            label = f"{name} (+style)" if r["style_estimate"] else name
            lines.append(
                f"| {label} | {r['episodes']} | {r['simulated_s']} | {r['wall_s']} | {r['realtime_factor']} "
                f"| {r['collisions']} | {r['fallback_steps']} |"
            )
        lines += [
            "",
            f"`run_episode` episodes, one process, torch threads = {args.threads}. Target ≥ "
            f"{TARGET_REALTIME_FACTOR:g}× real time (MPC + transformer, both settings): "
            f"{_verdict(t['realtime_factor_met'])}; ≥ {TARGET_ORACLE_FACTOR:g}× (MPC + oracle): "
            f"{_verdict(t['oracle_factor_met'])}.",
        ]
    with atomic_open(Path(args.out) / "bench_cycle.md", "w") as fh:
        fh.write("\n".join(lines) + "\n")
    print(json.dumps({"cycle": cycle, "throughput": throughput}, indent=2))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
