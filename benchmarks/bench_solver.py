"""Solve time of the MPC's QP: warm-started OSQP (set up once) against building the problem anew.

Replays the closed-loop sequence of QPs of MPC + oracle episodes on the default data (the QP data of
every control step are recorded first, then each solver strategy solves the same sequence):

* ``osqp_warm``: the planner's way: one ``setup``, then per step ``update(q, l, u)`` + warm start + solve;
* ``osqp_cold``: a new ``OSQP().setup(...)`` + solve every step (no factorisation reuse, no warm start);
* ``qpsolvers:<name>``: every installed qpsolvers backend among clarabel, piqp, on the same data.

    python -m benchmarks.bench_solver [--events 10] [--horizon-steps 100] [--data runs/demo/data]

Writes ``bench_solver.json`` and ``bench_solver.md`` into ``--out`` (default benchmarks/results).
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
from mpcmerge.planning.mpc import MPCConfig, MPCPlanner, QPData
from mpcmerge.prediction.base import Prediction
from mpcmerge.sim.closed_loop import make_scenario, run_episode


class _Recorded:
    name = "oracle"

    def __init__(self, track):
        self.t, self.s, self.d, self.v = (track[c].to_numpy() for c in ("t_s", "s_m", "d_m", "vs_mps"))

    def predict(self, history, horizon_s, *, dt_s=0.1, p_aggressive=None):
        t = history["t_s"].iloc[-1] + dt_s * np.arange(1, round(horizon_s / dt_s) + 1)
        z = np.zeros_like(t)
        s, d, v = (np.interp(t, self.t, x) for x in (self.s, self.d, self.v))
        return Prediction(t_s=t, s_m=s, d_m=d, v_mps=v, s_margin_m=z, d_margin_m=z, predictor="oracle")


def record_sequence(
    data_dir: str, n_events: int, horizon_steps: int
) -> tuple[MPCPlanner, list[list[QPData]]]:
    ds = load_dataset(data_dir)
    events = ds.merge_events()
    step = max(1, len(events) // n_events)
    chosen = events[::step][:n_events]
    planner = MPCPlanner(MPCConfig(horizon_steps=horizon_steps))
    sequences: list[list[QPData]] = []
    original = planner.qp_data
    for ev in chosen:
        seq: list[QPData] = []

        def recording(obs, pred, seq=seq):
            d = original(obs, pred)
            seq.append(d)
            return d

        planner.qp_data = recording  # type: ignore[method-assign]
        track = ds.tracks[ds.tracks["vehicle_id"] == ev.features["vehicle_id"]].reset_index(drop=True)
        run_episode(make_scenario(ev, track), planner, _Recorded(track))
        sequences.append(seq)
    planner.qp_data = original  # type: ignore[method-assign]
    return planner, sequences


OSQP_PREVIOUS = {"eps_abs": 1e-4, "eps_rel": 1e-4, "check_termination": 25, "adaptive_rho_interval": 0}
"""The settings before the tuning (OSQP's defaults for termination checks and rho updates)."""


def reference_commands(planner: MPCPlanner, sequences: list[list[QPData]]) -> list[np.ndarray]:
    """First-step accelerations of every QP solved tightly (cold OSQP, eps 1e-7, polished)."""
    import osqp

    lay = planner.layout
    out = []
    for seq in sequences:
        a1 = []
        for d in seq:
            solver = osqp.OSQP()
            solver.setup(
                planner.P,
                d.q,
                planner.A,
                d.lower,
                d.upper,
                verbose=False,
                eps_abs=1e-7,
                eps_rel=1e-7,
                max_iter=200000,
                polishing=True,
            )
            a1.append(solver.solve(raise_error=False).x[lay.a(1)])
        out.append(np.asarray(a1))
    return out


def time_osqp(
    planner: MPCPlanner,
    sequences: list[list[QPData]],
    warm: bool,
    reference: list[np.ndarray] | None = None,
    **override: float,
) -> dict:
    import osqp

    cfg = planner.config
    settings = {
        "verbose": False,
        "eps_abs": cfg.eps_abs,
        "eps_rel": cfg.eps_rel,
        "max_iter": cfg.max_iter,
        "polishing": False,
        "check_termination": cfg.check_termination,
        "adaptive_rho_interval": cfg.adaptive_rho_interval,
    }
    settings.update(override)
    times, iters, failed, errors = [], [], 0, []
    for i, seq in enumerate(sequences):
        solver = None
        for j, d in enumerate(seq):
            t0 = time.perf_counter()
            if warm and solver is not None:
                solver.update(q=d.q, l=d.lower, u=d.upper)
            else:
                solver = osqp.OSQP()
                solver.setup(planner.P, d.q, planner.A, d.lower, d.upper, warm_starting=warm, **settings)
            res = solver.solve(raise_error=False)
            times.append(time.perf_counter() - t0)
            iters.append(res.info.iter)
            failed += res.info.status_val not in (
                osqp.SolverStatus.OSQP_SOLVED,
                osqp.SolverStatus.OSQP_SOLVED_INACCURATE,
            )
            if reference is not None:
                errors.append(abs(res.x[planner.layout.a(1)] - reference[i][j]))
    stats = _stats(times, iters, failed)
    stats["settings"] = {
        k: settings[k] for k in ("eps_abs", "eps_rel", "check_termination", "adaptive_rho_interval")
    }
    if errors:
        err = np.asarray(errors)
        stats["command_error_mps2"] = {"median": float(np.median(err)), "max": float(err.max())}
    return stats


def time_qpsolvers(planner: MPCPlanner, sequences: list[list[QPData]], name: str) -> dict:
    solver = MPCPlanner(MPCConfig(horizon_steps=planner.config.horizon_steps, backend=name))
    times, failed = [], 0
    for seq in sequences:
        for d in seq:
            t0 = time.perf_counter()
            z, _, _ = solver._solve(d)
            times.append(time.perf_counter() - t0)
            failed += z is None
    return _stats(times, [0] * len(times), failed)


def _stats(times: list[float], iters: list[int], failed: int) -> dict:
    ms = np.asarray(times) * 1e3
    return {
        "n_solves": len(ms),
        "median_ms": round(float(np.median(ms)), 4),
        "p99_ms": round(float(np.percentile(ms, 99)), 4),
        "max_ms": round(float(ms.max()), 3),
        "mean_iterations": round(float(np.mean(iters)), 1),
        "failed": int(failed),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default="runs/demo/data")
    parser.add_argument("--events", type=int, default=10)
    parser.add_argument("--horizon-steps", type=int, default=100)
    parser.add_argument("--out", default="benchmarks/results")
    args = parser.parse_args()
    planner, sequences = record_sequence(args.data, args.events, args.horizon_steps)
    reference = reference_commands(planner, sequences)
    results = {
        "osqp_warm": time_osqp(planner, sequences, warm=True, reference=reference),
        "osqp_warm_previous_settings": time_osqp(
            planner, sequences, warm=True, reference=reference, **OSQP_PREVIOUS
        ),
        "osqp_cold": time_osqp(planner, sequences, warm=False, reference=reference),
    }
    import qpsolvers

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for name in ("clarabel", "piqp", "daqp", "proxqp"):
            if name in qpsolvers.available_solvers:
                results[f"qpsolvers:{name}"] = time_qpsolvers(planner, sequences, name)
    out = {
        "benchmark": "solver",
        "machine": machine_info(),
        "config": {
            "events": args.events,
            "horizon_steps": args.horizon_steps,
            "dt_s": planner.config.dt_s,
            "n_var": planner.layout.n_var,
            "n_con": planner.layout.n_con,
        },
        "results": results,
        "warm_over_cold_median_speedup": round(
            results["osqp_cold"]["median_ms"] / results["osqp_warm"]["median_ms"], 2
        ),
    }
    write_json(out, Path(args.out) / "bench_solver.json")
    lines = [
        "# QP solve time on the closed-loop sequence",
        "",
        f"Machine: {out['machine']['cpu']}, {out['machine']['cores']} cores; "
        f"commit {out['machine']['git_commit']}; {out['machine']['utc']}. "
        f"N = {args.horizon_steps} ({args.horizon_steps * planner.config.dt_s:g} s), "
        f"{planner.layout.n_var} variables, {planner.layout.n_con} constraints; "
        f"MPC + oracle on {args.events} default events.",
        "",
        "| strategy | solves | median [ms] | p99 [ms] | max [ms] | mean iterations | failed "
        "| max error of a_1 [m/s²] |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, r in results.items():
        err = r.get("command_error_mps2", {}).get("max")
        lines.append(
            f"| {name} | {r['n_solves']} | {r['median_ms']} | {r['p99_ms']} | {r['max_ms']} "
            f"| {r['mean_iterations']} | {r['failed']} | {'' if err is None else f'{err:.2e}'} |"
        )
    lines += [
        "",
        "Error of a_1: the first-step acceleration (the command) against the same QP solved tightly "
        "(OSQP from scratch, eps 1e-7, polished). Settings of each OSQP row are in the JSON; "
        "`osqp_warm_previous_settings` is eps 1e-4 with OSQP's default termination checks "
        "(every 25 iterations) and rho updates.",
        "",
        f"Warm-started OSQP is {out['warm_over_cold_median_speedup']}x faster than building anew (median).",
    ]
    with atomic_open(Path(args.out) / "bench_solver.md", "w") as fh:
        fh.write("\n".join(lines) + "\n")
    print(json.dumps(results, indent=2))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
