"""Benchmark of the prediction stage: inference latency per predictor, and the recorded train/eval times.

Latency is measured as the planner will call the predictors: 8 merging vehicles, 10 s horizon at
0.1 s, from recorded histories of test vehicles (35 s of 30 Hz rows each), once as one
``predict_batch`` call and once as 8 sequential ``predict`` calls; ``reps`` repetitions after a
warm-up, torch restricted to ``--threads`` threads.

    python -m benchmarks.bench_prediction --data /tmp/dfinal --models MODELS [--eval EVAL] [--out DIR]

Writes ``bench_prediction.json`` and ``bench_prediction.md`` into ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

from benchmarks._machine import machine_info
from mpcmerge.data.dataset import load_dataset
from mpcmerge.data.io import atomic_open, write_json
from mpcmerge.prediction.training.pipeline import load_models


def _histories(ds, test_ids, n: int, before_a_s: float) -> tuple[list, list]:
    """Histories of ``n`` test vehicles up to ``before_a_s`` before their A, and their scenes then."""
    from mpcmerge.prediction.context import SceneContext

    ev = ds.events[ds.events["vehicle_id"].isin(test_ids)].sort_values("event_id").head(n)
    out, scenes = [], []
    t_all = ds.tracks["t_s"].to_numpy()
    for row in ev.itertuples(index=False):
        g = ds.tracks[ds.tracks["vehicle_id"] == row.vehicle_id]
        t_now = float(row.t_A_s) - before_a_s
        h = g[(g["t_s"] >= t_now - 35.0) & (g["t_s"] <= t_now)].reset_index(drop=True)
        out.append(h)
        t_last = float(h["t_s"].iloc[-1])
        others = ds.tracks["vehicle_id"].to_numpy() != row.vehicle_id
        at = ds.tracks[(np.abs(t_all - t_last) < 1e-6) & others]
        scenes.append(
            SceneContext(
                at["s_m"].to_numpy(),
                at["d_m"].to_numpy(),
                at["vs_mps"].to_numpy(),
                at["length_m"].to_numpy(),
                float(h["length_m"].iloc[-1]),
            )
        )
    return out, scenes


def _time(fn, reps: int) -> dict:
    fn()  # warm-up
    fn()
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    a = np.array(ts) * 1e3
    return {"median_ms": round(float(np.median(a)), 3), "p99_ms": round(float(np.percentile(a, 99)), 3)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default="/tmp/dfinal")
    parser.add_argument("--models", required=True, help="model folder of `mpcmerge predict train`")
    parser.add_argument(
        "--eval", default=None, help="folder of `mpcmerge predict evaluate` (for its wall time)"
    )
    parser.add_argument("--out", default="benchmarks/results")
    parser.add_argument("--reps", type=int, default=200)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--n-vehicles", type=int, default=8)
    args = parser.parse_args()

    import torch

    torch.set_num_threads(args.threads)
    bundle = load_models(args.models)
    ds = load_dataset(args.data)
    hist, scenes = _histories(ds, bundle.split["test"], args.n_vehicles, before_a_s=2.0)
    ps = [0.5] * len(hist)
    rows = {}
    preds = dict(bundle.predictors)
    default = bundle.default
    if hasattr(default, "with_window"):  # the same model reading shorter windows: cheaper encoder
        for w in (1.67, 3.33, 5.0):
            if w in default.window_config.window_choices_s and w != default.input_window_s:
                preds[f"{default.name}@{w:g}s"] = default.with_window(w)
    from mpcmerge.prediction.models.core import history_states
    from mpcmerge.prediction.windows import resample_states

    arrays = [history_states(h) for h in hist]  # what the closed loop holds: (t, states) arrays
    for name, pred in preds.items():
        batch = _time(lambda p=pred: p.predict_batch(hist, 10.0, dt_s=0.1, p_aggressive=ps), args.reps)
        arr = _time(lambda p=pred: p.predict_arrays_batch(arrays, 10.0, dt_s=0.1, p_aggressive=ps), args.reps)
        seq_reps = max(10, args.reps // 4)
        seq = _time(lambda p=pred: [p.predict(h, 10.0, dt_s=0.1, p_aggressive=0.5) for h in hist], seq_reps)
        # the model alone: windows already resampled, no pandas, no Prediction objects
        offs = pred.input_step_s * np.arange(-(pred.window_steps - 1), 1)
        wins = []
        for h in hist:
            t, x = history_states(h)
            wins.append(resample_states(t, x, t[-1] + offs))
        states = np.stack(wins)
        p_arr = np.full(len(hist), 0.5) if pred.uses_style else None
        core = _time(lambda p=pred, s=states, q=p_arr: p.predict_states(s, q, 100), args.reps)
        rows[name] = {"arrays_batch": arr, "batch": batch, "sequential": seq, "model_only": core}
        if getattr(pred, "uses_context", False):  # what the closed loops call: with each vehicle's scene

            def with_scenes(p=pred):
                return p.predict_arrays_batch(arrays, 10.0, dt_s=0.1, p_aggressive=ps, context=scenes)

            rows[name]["arrays_batch_scene"] = _time(with_scenes, args.reps)
    index = bundle.index
    result = {
        "benchmark": "prediction",
        "machine": machine_info(),
        "config": {
            "n_vehicles": len(hist),
            "horizon_s": 10.0,
            "dt_s": 0.1,
            "history_s": 35.0,
            "reps": args.reps,
            "torch_threads": args.threads,
            "default": index["default"],
            "default_input_window_s": getattr(default, "input_window_s", None),
        },
        "latency": rows,
        "load_average_1min": os.getloadavg()[0],
        "train_wall_s": index["wall_s"],
        "train_models": {
            n: {k: m[k] for k in ("n_parameters", "best_epoch", "epochs_run", "train_wall_s", "val_score_m")}
            for n, m in index["models"].items()
        },
    }
    if args.eval:
        metrics = json.loads((Path(args.eval) / "metrics.json").read_text())
        result["evaluate_wall_s"] = metrics["wall_s"]
    out = Path(args.out)
    write_json(result, out / "bench_prediction.json")
    lines = [
        "# Prediction benchmark",
        "",
        f"Machine: {result['machine']['cpu']}, {result['machine']['cores']} cores; torch threads "
        f"{args.threads}; {len(hist)} vehicles, 10 s horizon at 0.1 s, 35 s histories.",
        "",
        "| predictor | arrays batch median [ms] | p99 [ms] | table batch median [ms] | p99 [ms] "
        "| 8 × predict median [ms] | p99 [ms] | model only median [ms] | p99 [ms] |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in rows.items():
        lines.append(
            f"| {name} | {r['arrays_batch']['median_ms']:.2f} | {r['arrays_batch']['p99_ms']:.2f} | "
            f"{r['batch']['median_ms']:.2f} | {r['batch']['p99_ms']:.2f} | "
            f"{r['sequential']['median_ms']:.2f} | {r['sequential']['p99_ms']:.2f} | "
            f"{r['model_only']['median_ms']:.2f} | {r['model_only']['p99_ms']:.2f} |"
        )
    scene_rows = {n: r["arrays_batch_scene"] for n, r in rows.items() if "arrays_batch_scene" in r}
    if scene_rows:
        lines += [
            "",
            "With each vehicle's scene (`predict_arrays_batch(..., context=scenes)`, what the closed loops "
            "call for an interaction-aware predictor; target ≤ 3 ms median for 8 vehicles):",
            "",
            "| predictor | arrays batch with scenes median [ms] | p99 [ms] |",
            "|---|---|---|",
        ]
        lines += [f"| {n} | {r['median_ms']:.2f} | {r['p99_ms']:.2f} |" for n, r in scene_rows.items()]
    lines += [
        "",
        "arrays batch: one `predict_arrays_batch` of the 8 histories held as arrays (what the closed "
        "loop calls: checks, resampling, model, `Prediction` objects); table batch: one `predict_batch` "
        "of 8 pandas histories; 8 × predict: sequential `predict` calls; model only: `predict_states` "
        "on the resampled windows.",
        f"Load average during the run: {os.getloadavg()[0]:.2f} (other jobs share the 2 cores).",
        "",
        "Training (`mpcmerge predict train`, wall s): ",
    ]
    lines += [f"- {k}: {v}" for k, v in index["wall_s"].items()]
    if "evaluate_wall_s" in result:
        lines += ["", f"Evaluation (`mpcmerge predict evaluate`): {result['evaluate_wall_s']} s wall"]
    with atomic_open(out / "bench_prediction.md", "w") as fh:
        fh.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
