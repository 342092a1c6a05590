"""Planners compared: rule vs MPC × predictors on the same closed-loop episodes, with 95 % CIs.

Every planner × predictor runs on the same merge events at t_p = 10 s (`mpcmerge.sim.evaluate.run_grid`:
the HDV replays its recorded merge, the ADS starts 2 m behind its LCP at 13.72 m/s). Reported per
cell, each with a percentile bootstrap over episodes (1000 resamples, seed 0):

* safety: collisions (rate), min TTC (median over episodes), TET and TIT at TTC* = 3 s (mean),
  maximum DRAC (median over episodes: it is unbounded as the gap closes, so its mean and high
  quantiles only count collisions);
* comfort: maximum deceleration (mean, p95), RMS jerk (mean), steps escalated to maximum braking;
* efficiency: mean speed and distance travelled in the (fixed-length) episode — with the episode's
  duration fixed by the recorded merge, the distance is the travel-time measure (more distance in
  the same time = less time for the same distance);
* solver: fallbacks, median of the episodes' median solve times.

    python -m benchmarks.bench_planners --data /tmp/dfinal --models /tmp/pred_models \\
        --style /tmp/style_out/dfinal/classifier_clusters.json [--events N] [--workers 2]
    python -m benchmarks.bench_planners --rows DIR/rows_*.parquet   # summarise rows of an earlier grid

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
from mpcmerge.data.io import atomic_open, write_json
from mpcmerge.sim.evaluate import bootstrap_ci


def _quantile(q: float) -> Any:
    """The statistic "quantile ``q``" (an observed value: inverted CDF, so ``inf`` stays ``inf``)."""
    return lambda x: float(np.quantile(x, q, method="inverted_cdf"))


METRICS: dict[str, tuple[str, str, Any]] = {
    # key: (column, label, statistic)
    "collision_rate": ("collision", "collision rate", np.mean),
    "min_ttc_median_s": ("min_ttc_s", "min TTC median [s]", _quantile(0.5)),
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
    at_10 = rows[(rows["predictor"] == "none") | np.isclose(rows["horizon_s"], 10.0)]
    for (planner, predictor), g in at_10.groupby(["planner", "predictor"], sort=True):
        entry: dict[str, Any] = {
            "planner": planner,
            "predictor": predictor,
            "n_episodes": len(g),
            "collisions": int(g["collision"].sum()),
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


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_jsonable(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default="/tmp/dfinal")
    parser.add_argument("--models", default=None, help="model folder of `predict train` (transformer)")
    parser.add_argument("--style", default=None, help="style classifier for the transformer's P(aggressive)")
    parser.add_argument("--events", type=int, default=None, help="events evenly spaced by id (default all)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--rows", nargs="*", default=None, help="parquet rows of an earlier grid instead")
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
        rows = run_grid(
            load_dataset(args.data),
            predictors=predictors,
            horizons_s=(10.0,),
            n_events=args.events,
            workers=args.workers,
            model_path=args.models,
            style_model_path=args.style,
        )
        source = {"data": args.data, "models": args.models, "style": args.style, "events": args.events}
    entries = summarise_planners(rows)
    result = {
        "benchmark": "planners",
        "machine": machine_info(),
        "source": source,
        "wall_s": round(time.perf_counter() - t0, 1),
        "planners": entries,
    }
    out = Path(args.out)
    write_json(_jsonable(result), out / "bench_planners.json")
    keys = list(METRICS)
    lines = [
        "# Planners compared (t_p = 10 s, 95 % bootstrap CIs over episodes)",
        "",
        f"Machine: {result['machine']['cpu']}, {result['machine']['cores']} cores; "
        f"{result['machine']['utc']}; source: {json.dumps(source)}.",
        "",
        "| planner + predictor | n | collisions | fallbacks | escalated steps | "
        + " | ".join(METRICS[k][1] for k in keys)
        + " |",
        "|---" * (5 + len(keys)) + "|",
    ]
    for e in entries:
        lines.append(
            f"| {e['planner']} + {e['predictor']} | {e['n_episodes']} | {e['collisions']} | {e['fallbacks']} "
            f"| {e['escalated_steps']} | " + " | ".join(_fmt(e[k]) for k in keys) + " |"
        )
    lines += [
        "",
        "min TTC `∞`: the ADS never closed on the HDV in its lane. Distance: metres travelled by the ADS "
        "in the episode (fixed duration per event, so more distance is less travel time).",
    ]
    with atomic_open(out / "bench_planners.md", "w") as fh:
        fh.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
