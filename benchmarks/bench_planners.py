"""Planners compared: rule vs MPC × predictors on the same closed-loop episodes, with 95 % CIs.

Every planner × predictor runs on the same merge events at t_p = 10 s (`mpcmerge.sim.evaluate.run_grid`:
the ADS starts 2 m behind the HDV's LCP at 13.72 m/s), in the two-body replay (the HDV alone) and/or
in recorded traffic (every recorded vehicle within 150 m; `--traffic`). Reported per traffic ×
planner × predictor (× the MPC's rear guard, where it was switched off), each with a percentile
bootstrap over episodes (1000 resamples, seed 0):

* collisions: episodes with one, at fault (the ADS ran into a vehicle ahead in its lane), not at
  fault, of those the rear-ends (a follower ran into the ADS), and of those the ones within a
  second of the ADS braking harder than 1 m/s²;
* safety: collisions (rate), min TTC (median over episodes), rear TTC (the follower's, p10 over
  episodes), TET and TIT at TTC* = 3 s (mean),
  maximum DRAC (median over episodes: it is unbounded as the gap closes, so its mean and high
  quantiles only count collisions);
* comfort: maximum deceleration (mean, p95), RMS jerk (mean), steps escalated to maximum braking;
* efficiency: mean speed and distance travelled in the (fixed-length) episode — with the episode's
  duration fixed by the recorded merge, the distance is the travel-time measure (more distance in
  the same time = less time for the same distance);
* solver: fallbacks, median of the episodes' median solve times.

    python -m benchmarks.bench_planners --data /tmp/dfinal --models /tmp/pred_models \\
        --style /tmp/style_out/dfinal/classifier_clusters.json [--events N] [--workers 2] \\
        [--traffic hdv recorded]
    python -m benchmarks.bench_planners --rows DIR/episodes.parquet ...   # rows of earlier grids

Writes ``bench_planners.json`` and ``bench_planners.md`` into ``--out`` (default benchmarks/results).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from benchmarks._machine import machine_info
from mpcmerge.data.io import atomic_open, jsonable, write_json
from mpcmerge.sim.summary import bootstrap_ci


def _quantile(q: float) -> Any:
    """The statistic "quantile ``q``" (an observed value: inverted CDF, so ``inf`` stays ``inf``)."""
    return lambda x: float(np.quantile(x, q, method="inverted_cdf"))


METRICS: dict[str, tuple[str, str, Any]] = {
    # key: (column, label, statistic)
    "collision_rate": ("collision", "collision rate", np.mean),
    "min_ttc_median_s": ("min_ttc_s", "min TTC median [s]", _quantile(0.5)),
    "rear_ttc_p10_s": ("min_rear_ttc_s", "rear TTC p10 [s]", _quantile(0.1)),
    "tet_mean_s": ("tet_s", "TET mean [s]", np.mean),
    "tit_mean_s2": ("tit_s2", "TIT mean [s²]", np.mean),
    "max_drac_median_mps2": ("max_drac_mps2", "max DRAC median [m/s²]", _quantile(0.5)),
    "max_decel_mean_mps2": ("max_decel_mps2", "max decel mean [m/s²]", np.mean),
    "max_decel_p95_mps2": ("max_decel_mps2", "max decel p95 [m/s²]", _quantile(0.95)),
    "rms_jerk_mean_mps3": ("rms_jerk_mps3", "RMS jerk mean [m/s³]", np.mean),
    "mean_speed_mps": ("mean_speed_mps", "mean speed [m/s]", np.mean),
    "distance_mean_m": ("distance_m", "distance [m]", np.mean),
}


def summarise_planners(rows: pd.DataFrame, n_boot: int = 1000, seed: int = 0) -> list[dict[str, Any]]:
    """One entry per planner × predictor (t_p = 10 s): every metric with its 95 % CI."""
    out = []
    at_10 = rows[(rows["predictor"] == "none") | np.isclose(rows["horizon_s"], 10.0)].copy()
    if "traffic" not in at_10:
        at_10["traffic"] = "hdv"  # rows of a grid from before scenes
    if "rear_guard" not in at_10:
        at_10["rear_guard"] = True
    at_10["rear_guard"] = [True if pd.isna(x) else bool(x) for x in at_10["rear_guard"]]
    for c in (
        "collision_at_fault",
        "collision_not_at_fault",
        "collision_rear_end",
        "collision_rear_end_braking",
    ):
        if c not in at_10:
            at_10[c] = np.nan  # rows of a grid from before scenes
    if "min_rear_ttc_s" not in at_10:
        at_10["min_rear_ttc_s"] = np.inf
    keys = ["traffic", "planner", "predictor", "rear_guard"]
    for (traffic, planner, predictor, rear_guard), g in at_10.groupby(keys, sort=True):
        entry: dict[str, Any] = {
            "traffic": traffic,
            "planner": planner,
            "predictor": predictor,
            "rear_guard": bool(rear_guard),
            "n_episodes": len(g),
            "collisions": int(g["collision"].sum()),
            "collisions_at_fault": int(g["collision_at_fault"].fillna(0).sum()),
            "collisions_not_at_fault": int(g["collision_not_at_fault"].fillna(0).sum()),
            "collisions_rear_end": int(g["collision_rear_end"].fillna(0).sum()),
            "collisions_rear_end_braking": int(g["collision_rear_end_braking"].fillna(0).sum()),
            "fallbacks": int(g["fallbacks"].sum()),
            "escalated_steps": int(g["escalated_steps"].sum()) if "escalated_steps" in g else 0,
            "solve_ms_median": float(np.median(g["solve_ms_median"])),
        }
        for i, (key, (col, _, stat)) in enumerate(METRICS.items()):
            values = g[col].to_numpy(dtype=float)
            est, lo, hi = bootstrap_ci(values, stat, n_boot=n_boot, seed=seed + i)
            entry[key] = [est, lo, hi]
        out.append(entry)
    return out


def _fmt(v: list[float]) -> str:
    def one(x: float) -> str:
        return "∞" if not math.isfinite(x) else f"{x:.2f}"

    return f"{one(v[0])} [{one(v[1])}, {one(v[2])}]"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default="/tmp/dfinal")
    parser.add_argument("--models", default=None, help="model folder of `predict train` (transformer)")
    parser.add_argument("--style", default=None, help="style classifier for the transformer's P(aggressive)")
    parser.add_argument("--events", type=int, default=None, help="events evenly spaced by id (default all)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--rows", nargs="*", default=None, help="parquet rows of an earlier grid instead")
    parser.add_argument(
        "--traffic", nargs="+", choices=("hdv", "recorded"), default=["hdv"], help="closed loops to run"
    )
    parser.add_argument("--out", default="benchmarks/results")
    args = parser.parse_args()
    t0 = time.perf_counter()
    if args.rows:
        rows = pd.concat([pd.read_parquet(p) for p in args.rows], ignore_index=True)
        source = {"rows": [str(p) for p in args.rows]}
    else:
        from mpcmerge.data.dataset import load_dataset
        from mpcmerge.sim.evaluate import run_grid

        predictors = ["none", "oracle", "cv"] + (["transformer"] if args.models else [])
        ds = load_dataset(args.data)
        rows = pd.concat(
            [
                run_grid(
                    ds,
                    predictors=predictors,
                    horizons_s=(10.0,),
                    n_events=args.events,
                    workers=args.workers,
                    model_path=args.models,
                    style_model_path=args.style,
                    traffic=traffic,
                )
                for traffic in args.traffic
            ],
            ignore_index=True,
        )
        source = {
            "data": args.data,
            "models": args.models,
            "style": args.style,
            "events": args.events,
            "traffic": args.traffic,
        }
    entries = summarise_planners(rows)
    result = {
        "benchmark": "planners",
        "machine": machine_info(),
        "source": source,
        "wall_s": round(time.perf_counter() - t0, 1),
        "planners": entries,
    }
    out = Path(args.out)
    write_json(jsonable(result), out / "bench_planners.json")
    keys = list(METRICS)
    lines = [
        "# Planners compared (t_p = 10 s, 95 % bootstrap CIs over episodes)",
        "",
        f"Machine: {result['machine']['cpu']}, {result['machine']['cores']} cores; "
        f"{result['machine']['utc']}; source: {json.dumps(source)}.",
        "",
        "| traffic | planner + predictor | n | collisions | at fault "
        "| not at fault (rear-end / while braking) | fallbacks | escalated steps | "
        + " | ".join(METRICS[k][1] for k in keys)
        + " |",
        "|---" * (8 + len(keys)) + "|",
    ]
    for e in entries:
        name = f"{e['planner']} + {e['predictor']}" + ("" if e["rear_guard"] else " (no rear guard)")
        lines.append(
            f"| {e['traffic']} | {name} | {e['n_episodes']} | {e['collisions']} | {e['collisions_at_fault']} "
            f"| {e['collisions_not_at_fault']} ({e['collisions_rear_end']} / "
            f"{e['collisions_rear_end_braking']}) | {e['fallbacks']} "
            f"| {e['escalated_steps']} | " + " | ".join(_fmt(e[k]) for k in keys) + " |"
        )
    lines += [
        "",
        "hdv: the two-body replay (the HDV alone); recorded: every recorded vehicle within 150 m. "
        "min TTC `∞`: the ADS never closed on a vehicle ahead in its lane; rear TTC `∞`: no follower "
        "closed on it. Distance: metres travelled by the ADS in the episode (fixed duration per event, "
        "so more distance is less travel time).",
    ]
    with atomic_open(out / "bench_planners.md", "w") as fh:
        fh.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
