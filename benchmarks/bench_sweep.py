"""Throughput of ``mpcmerge sweep``: the process pool and Ray, with 1 and 2 workers.

Runs one grid (``--events`` events × rule + mpc × oracle at t_p = 10 s) afresh for every backend
and worker count, each into an empty folder, and reports episodes per second of the run phase:

* ``process``: workers = 1 runs in the sweep's own process; 2 is a process pool (forked workers,
  created inside the timed run);
* ``ray``: a local Ray instance started with ``num_cpus = workers`` before the timing (its start
  is reported as ``init_s``); a warm-up of ``2 × workers`` rule episodes imports the planners in
  its worker processes first (``warmup_s``), so the timed run is the steady state. Ray at 2
  workers is measured with every ``--batch-sizes`` value (cells of one event per Ray task).

The rows of every configuration are compared (all columns but the wall-clock ``solve_ms_*``).

    python -m benchmarks.bench_sweep [--events 40] [--data runs/demo/data] [--out benchmarks/results]

Writes ``bench_sweep.json`` and ``bench_sweep.md`` into ``--out``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import pandas as pd

from benchmarks._machine import machine_info
from mpcmerge.data.io import atomic_open, write_json
from mpcmerge.sweep import Backend, Sweep, run_sweep

TARGET_RAY_SPEEDUP = 1.6
"""Ray with 2 workers against 1 worker (the issue's target)."""


def _timed(
    spec: Sweep, backend: Backend, workers: int, batch_size: int
) -> tuple[dict[str, Any], pd.DataFrame]:
    with tempfile.TemporaryDirectory(prefix="bench_sweep_") as tmp:
        res = run_sweep(spec, tmp, backend=backend, workers=workers, batch_size=batch_size)
    entry = {
        "backend": backend,
        "workers": workers,
        "batch_size": batch_size,
        "episodes": res.n_run,
        "run_s": round(res.run_s, 3),
        "episodes_per_s": round(res.n_run / res.run_s, 4),
    }
    return entry, res.rows


def _ray_runs(spec: Sweep, workers: int, batch_sizes: list[int]) -> list[tuple[dict[str, Any], pd.DataFrame]]:
    import ray

    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    t0 = time.perf_counter()
    ray.init(num_cpus=workers, include_dashboard=False, logging_level=logging.WARNING)
    init_s = time.perf_counter() - t0
    try:
        warm = Sweep(
            data=spec.data, planners=("rule",), predictors=("oracle",), n_events=2 * workers, n_boot=1
        )
        t0 = time.perf_counter()
        with tempfile.TemporaryDirectory(prefix="bench_sweep_warm_") as tmp:
            run_sweep(warm, tmp, backend="ray", workers=workers)
        warmup_s = time.perf_counter() - t0
        out = []
        for b in batch_sizes:
            entry, rows = _timed(spec, "ray", workers, b)
            entry.update(init_s=round(init_s, 3), warmup_s=round(warmup_s, 3))
            out.append((entry, rows))
            print(json.dumps(entry))
        return out
    finally:
        ray.shutdown()


def _comparable(rows: pd.DataFrame) -> pd.DataFrame:
    return rows[[c for c in rows.columns if not c.startswith("solve_ms")]]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default="runs/demo/data")
    parser.add_argument("--events", type=int, default=40)
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 4], help="Ray tasks at 2 workers")
    parser.add_argument("--out", default="benchmarks/results")
    args = parser.parse_args()
    spec = Sweep(
        data=args.data, planners=("rule", "mpc"), predictors=("oracle",), n_events=args.events, n_boot=1
    )

    runs: list[tuple[dict[str, Any], pd.DataFrame]] = []
    for workers in (1, 2):
        entry, rows = _timed(spec, "process", workers, 1)
        runs.append((entry, rows))
        print(json.dumps(entry))
    runs += _ray_runs(spec, 1, [1])
    runs += _ray_runs(spec, 2, args.batch_sizes)

    reference = _comparable(runs[0][1])
    identical = all(_comparable(rows).equals(reference) for _, rows in runs[1:])
    results = [entry for entry, _ in runs]

    def rate(backend: str, workers: int, batch: int = 1) -> float:
        return next(
            r["episodes_per_s"]
            for r in results
            if (r["backend"], r["workers"], r["batch_size"]) == (backend, workers, batch)
        )

    ray_speedup = round(rate("ray", 2) / rate("ray", 1), 3)
    best_batch = max(
        (r for r in results if r["backend"] == "ray" and r["workers"] == 2), key=lambda r: r["episodes_per_s"]
    )
    out = {
        "benchmark": "sweep",
        "machine": machine_info(),
        "load_average_at_end": list(os.getloadavg()),
        "config": {
            "data": args.data,
            "events": args.events,
            "planners": list(spec.planners),
            "predictors": list(spec.predictors),
            "horizons_s": list(spec.horizons_s),
            "episodes": results[0]["episodes"],
            "ray_batch_sizes": args.batch_sizes,
        },
        "results": results,
        "process_speedup_2_over_1": round(rate("process", 2) / rate("process", 1), 3),
        "ray_speedup_2_over_1": ray_speedup,
        "ray_best_batch_speedup_2_over_1": round(best_batch["episodes_per_s"] / rate("ray", 1), 3),
        "ray_best_batch_size": best_batch["batch_size"],
        "ray_over_process_2_workers": round(rate("ray", 2) / rate("process", 2), 3),
        "target_ray_speedup": TARGET_RAY_SPEEDUP,
        "meets_target": ray_speedup >= TARGET_RAY_SPEEDUP,
        "rows_identical_across_runs": identical,
    }
    write_json(out, Path(args.out) / "bench_sweep.json")
    m = out["machine"]
    lines = [
        "# Sweep throughput: process pool and Ray",
        "",
        f"Machine: {m['cpu']}, {m['cores']} cores; commit {m['git_commit']}; {m['utc']}; "
        f"load average at the end {', '.join(f'{x:.2f}' for x in out['load_average_at_end'])}. "
        f"{args.events} events of `{args.data}` × rule + mpc × oracle (t_p 10 s) = "
        f"{results[0]['episodes']} episodes per run, each run into an empty folder.",
        "",
        "| backend | workers | batch | run [s] | episodes/s | Ray init [s] | Ray warm-up [s] |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in results:
        lines.append(
            f"| {r['backend']} | {r['workers']} | {r['batch_size']} | {r['run_s']:.2f} | "
            f"{r['episodes_per_s']:.3f} | {r.get('init_s', '')} | {r.get('warmup_s', '')} |"
        )
    verdict = "meets" if out["meets_target"] else "misses"
    lines += [
        "",
        f"Ray, 2 workers over 1 (batch 1): **{ray_speedup}×** ({verdict} the target "
        f"{TARGET_RAY_SPEEDUP}×); best batch size at 2 workers: {out['ray_best_batch_size']} "
        f"({out['ray_best_batch_speedup_2_over_1']}×). Process pool, 2 over 1: "
        f"{out['process_speedup_2_over_1']}×. Ray over the process pool at 2 workers: "
        f"{out['ray_over_process_2_workers']}×.",
        "",
        "Run phase only: loading the data, building the cells and writing the outputs are left out; "
        "Ray's start and the import of the planners in its fresh worker processes are reported apart "
        "(the process pool forks workers that already hold them). Rows identical across all runs "
        f"(but the wall-clock solve times): {identical}.",
    ]
    with atomic_open(Path(args.out) / "bench_sweep.md", "w") as fh:
        fh.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
