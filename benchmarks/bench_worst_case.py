"""Worst-case planning steps: cold starts from adversarial states, and the steps of recorded merges.

**Adversarial cold-start set** (:func:`cold_start_states`, seeded): ``--states`` random but valid
states, each planned from a fresh ``reset()`` (what happens when a vehicle appears or the state
jumps): ego speed 0–33 m/s, acceleration −3…2 m/s², one HDV from 10 m behind to 120 m ahead at
0–33 m/s, half of them in the ADS's lane, half beside it drifting towards it at 0–1.5 m/s, with a
constant-velocity forecast. Infeasible states are included on purpose (a stopped leader a few
metres ahead at 30 m/s, an HDV overlapping the ADS, 33 m/s with positive acceleration).

**Recorded sequences**: every planning step of MPC + constant velocity over ``--events`` merges
of the data folder (``run_episode``, the two-body replay).

For each configuration (:data:`CONFIGS`; ``default`` is ``MPCConfig()``, ``closed-loop`` the
closed loops' planner (iteration budgets alone, no wall-clock guard: ``make_planner``), ``before``
the planner without a deadline or bounded solver) it reports the step's wall time (median,
p99, p99.9, max), the fallbacks, the emergencies (no plan keeps the headway; the braking path,
no solve), the fallbacks in states where a tight Clarabel solve finds a plan that keeps the
headway (``unsafe_fallbacks``: the target is none), and the command's error against that tight
solve (median, p99, max).

    python -m benchmarks.bench_worst_case [--data runs/demo/data] [--states 3000] [--out DIR]

Writes ``bench_worst_case.json`` and ``.md`` into ``--out`` (default ``benchmarks/results``).
Without a data folder (``--data``, default ``runs/demo/data`` when it exists) only the cold-start
set is measured.
"""

from __future__ import annotations

import argparse
import json
import time
import warnings
from pathlib import Path

import numpy as np
from tqdm import tqdm

from benchmarks._machine import machine_info
from mpcmerge.data.io import atomic_open, write_json
from mpcmerge.planning.base import Observation, PlanStatus, SurroundingVehicle, VehicleState
from mpcmerge.planning.config import RealTimeConfig, SolverConfig
from mpcmerge.planning.mpc import MPCConfig, MPCPlanner, SolverFallbackWarning
from mpcmerge.prediction.base import Prediction

TARGET_P999_MS = 10.0
"""The target: p99.9 of the cold-start step ≤ 10 ms."""
HORIZON_STEPS = 100
CONFIGS: dict[str, dict] = {
    "default": {},
    "closed-loop": {"wall_clock_guard": False},
    "before": {"deadline_ms": None, "bounded_solver": None},
    "osqp-deadline": {"bounded_solver": None},
    "shortcut": {"emergency_shortcut": True},
    "osqp-shortcut": {"deadline_ms": None, "bounded_solver": None, "emergency_shortcut": True},
}
"""``RealTimeConfig`` overrides of each configuration measured."""


def cold_start_states(n: int, seed: int = 0) -> list[tuple[Observation, Prediction]]:
    """``n`` adversarial one-HDV states with their constant-velocity forecasts (module notes)."""
    rng = np.random.default_rng(seed)
    out = []
    t0 = 10.0
    t = t0 + 0.1 * np.arange(1, HORIZON_STEPS + 1)
    for i in range(n):
        v, a = rng.uniform(0.0, 33.0), rng.uniform(-3.0, 2.0)
        gap, v_h = rng.uniform(-10.0, 120.0), rng.uniform(0.0, 33.0)
        in_lane = bool(rng.random() < 0.5)
        d = 1.75 if in_lane else rng.uniform(-3.5, -0.3)
        v_d = 0.0 if in_lane else rng.uniform(0.0, 1.5)
        hdv = SurroundingVehicle(
            vehicle_id=i + 1,
            state=VehicleState(s_m=100.0 + gap, v_mps=v_h),
            d_m=d,
            length_m=4.5,
            in_ego_lane=in_lane,
        )
        obs = Observation(
            t_s=t0, ego=VehicleState(s_m=100.0, v_mps=v, a_mps2=a), others=(hdv,), ego_length_m=4.5
        )
        zero = np.zeros(HORIZON_STEPS)
        pred = Prediction(
            t_s=t,
            s_m=100.0 + gap + v_h * (t - t0),
            d_m=d + v_d * (t - t0),
            v_mps=np.full(HORIZON_STEPS, v_h),
            s_margin_m=zero,
            d_margin_m=zero,
            predictor="cv",
        )
        out.append((obs, pred))
    return out


class TightReference:
    """The MPC's step solved tightly by Clarabel (qpsolvers): its command and whether it is safe.

    The comfort data first, the maximum-braking data when that plan needs more headway slack
    than ``escalate_slack_m`` (the MPC's escalation). Safe: the plan keeps the headway row within
    ``escalate_slack_m`` (a plan exists that no fallback should replace).
    """

    def __init__(self) -> None:
        self.planner = MPCPlanner(
            MPCConfig(
                solver=SolverConfig(backend="clarabel"),
                realtime=RealTimeConfig(emergency_shortcut=False, deadline_ms=None),
            )
        )

    def __call__(self, obs: Observation, pred: Prediction | None) -> tuple[float | None, bool]:
        pl = self.planner
        pl.reset()
        lay, thr = pl.layout, pl.config.safety.escalate_slack_m
        data = pl.qp_data(obs, pred)
        z, _, _ = pl._solve(data)
        if not data.max_braking and (z is None or float(np.max(z[lay.slacks])) > thr):
            hard = pl.qp_data(obs, pred, emergency=True)
            z2, _, _ = pl._solve(hard)
            if z2 is not None:
                z = z2
        if z is None:
            return None, False
        return float(z[lay.a(1)]), bool(float(np.max(z[lay.slacks])) <= thr)


def _summary(times_s: list[float], results: list, errors: list[float], unsafe: int) -> dict:
    ms = np.asarray(times_s) * 1e3
    err = np.asarray(errors) if errors else np.zeros(0)

    def q(p: float) -> float:
        return round(float(np.percentile(ms, p)), 3)

    return {
        "n": len(ms),
        "p50_ms": q(50),
        "p99_ms": q(99),
        "p999_ms": q(99.9),
        "max_ms": round(float(ms.max()), 3),
        "over_10ms": int(np.sum(ms > 10.0)),
        "fallbacks": sum(r.status is PlanStatus.FALLBACK for r in results),
        "unsafe_fallbacks": unsafe,
        "emergencies": sum(r.emergency for r in results),
        "bounded_solves": sum(r.solver == "piqp" for r in results),
        "cmd_err_p50": round(float(np.median(err)), 4) if err.size else None,
        "cmd_err_p99": round(float(np.percentile(err, 99)), 4) if err.size else None,
        "cmd_err_max": round(float(err.max()), 4) if err.size else None,
    }


def bench_cold(states: list, references: list[tuple[float | None, bool]]) -> dict[str, dict]:
    """Each configuration on the cold-start set."""
    out = {}
    for name, overrides in CONFIGS.items():
        planner = MPCPlanner(MPCConfig(realtime=RealTimeConfig(**overrides)))
        times, results, errors, unsafe = [], [], [], 0
        for (obs, pred), (a_ref, safe) in tqdm(
            list(zip(states, references, strict=True)), desc=f"cold {name}", unit="state", leave=False
        ):
            planner.reset()
            t0 = time.perf_counter()
            res = planner.plan(obs, pred)
            times.append(time.perf_counter() - t0)
            results.append(res)
            if a_ref is not None and res.solver:  # a solver's command (no fallback, no shortcut)
                errors.append(abs(res.accel_mps2 - a_ref))
            if res.status is PlanStatus.FALLBACK and safe:
                unsafe += 1
        out[name] = _summary(times, results, errors, unsafe)
    return out


def bench_recorded(data_dir: str, n_events: int) -> dict[str, dict]:
    """Each configuration on every step of MPC + constant velocity over ``n_events`` merges."""
    from mpcmerge.data.dataset import load_dataset
    from mpcmerge.prediction.registry import make_predictor
    from mpcmerge.sim.closed_loop import make_scenario, run_episode
    from mpcmerge.sim.evaluate import select_events

    ds = load_dataset(data_dir)
    events = select_events(ds.merge_events(), n_events)
    tracks = [
        ds.tracks[ds.tracks["vehicle_id"] == ev.features["vehicle_id"]].reset_index(drop=True)
        for ev in events
    ]
    reference = TightReference()
    out = {}
    for name, overrides in CONFIGS.items():
        planner = MPCPlanner(MPCConfig(realtime=RealTimeConfig(**overrides)))
        times, results, errors, unsafe = [], [], [], 0
        original = planner.plan

        def timed(obs, pred, original=original, times=times, results=results):
            t0 = time.perf_counter()
            res = original(obs, pred)
            times.append(time.perf_counter() - t0)
            results.append((obs, pred, res))
            return res

        planner.plan = timed  # type: ignore[method-assign]
        used: list = []  # the QP data each step's command came from
        finish = planner._finish

        def keep(obs, data, *args, finish=finish, used=used, **kw):
            used.append(data)
            return finish(obs, data, *args, **kw)

        planner._finish = keep  # type: ignore[method-assign]
        for ev, track in tqdm(list(zip(events, tracks, strict=True)), desc=f"recorded {name}", leave=False):
            run_episode(make_scenario(ev, track), planner, make_predictor("cv"))
        plain = []
        lay = reference.planner.layout
        for (obs, pred, res), data in zip(results, used, strict=True):
            plain.append(res)
            if res.status is PlanStatus.FALLBACK:
                unsafe += int(reference(obs, pred)[1])
            elif res.solver:
                # the same QP (the same decision, the planner's hysteresis included), solved tightly
                z, _, _ = reference.planner._solve(data)
                if z is not None:
                    errors.append(abs(res.accel_mps2 - float(z[lay.a(1)])))
        out[name] = _summary(times, plain, errors, unsafe)
    return out


def _table(rows: dict[str, dict]) -> list[str]:
    lines = [
        "| config | n | p50 [ms] | p99 [ms] | p99.9 [ms] | max [ms] | > 10 ms | fallbacks "
        "| fallbacks with a safe plan | emergencies | bounded solves "
        "| command error p50 / p99 / max [m/s²] |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in rows.items():
        lines.append(
            f"| {name} | {r['n']} | {r['p50_ms']} | {r['p99_ms']} | {r['p999_ms']} | {r['max_ms']} | "
            f"{r['over_10ms']} | {r['fallbacks']} | {r['unsafe_fallbacks']} | {r['emergencies']} | "
            f"{r['bounded_solves']} | {r['cmd_err_p50']} / {r['cmd_err_p99']} / {r['cmd_err_max']} |"
        )
    return lines


def main(argv: list[str] | None = None) -> None:
    """Command-line entry point (module notes)."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--states", type=int, default=3000, help="cold-start states")
    parser.add_argument("--seed", type=int, default=0, help="seed of the cold-start set")
    parser.add_argument("--data", default=None, help="data folder (default runs/demo/data if it exists)")
    parser.add_argument("--events", type=int, default=20, help="recorded merges (0: none)")
    parser.add_argument("--out", default="benchmarks/results")
    args = parser.parse_args(argv)
    data = args.data
    if data is None and Path("runs/demo/data/manifest.json").exists():
        data = "runs/demo/data"
    if args.events <= 0:
        data = None
    elif data is not None and not Path(data).is_dir():
        raise SystemExit(f"--data {data}: no such folder (a data folder of `mpcmerge data`)")
    warnings.simplefilter("ignore", SolverFallbackWarning)
    states = cold_start_states(args.states, args.seed)
    reference = TightReference()
    references = [reference(obs, pred) for obs, pred in tqdm(states, desc="tight Clarabel", leave=False)]
    cold = bench_cold(states, references)
    recorded = bench_recorded(data, args.events) if data is not None else None
    configs = []
    for name, overrides in CONFIGS.items():
        entry = {"name": name, "overrides": overrides, **cold[name]}
        if recorded is not None:
            entry["recorded"] = recorded[name]
        configs.append(entry)
    met = cold["default"]["p999_ms"] <= TARGET_P999_MS and cold["default"]["unsafe_fallbacks"] == 0
    result = {
        "machine": machine_info(),
        "states": args.states,
        "seed": args.seed,
        "safe_states": int(sum(s for _, s in references)),
        "data": data,
        "events": args.events if data is not None else 0,
        "configs": configs,
        "default": "default",
        "target_p999_ms": TARGET_P999_MS,
        "target_met": bool(met),
    }
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_json(result, out / "bench_worst_case.json")
    m = result["machine"]
    lines = [
        "# Worst-case planning steps",
        "",
        f"Machine: {m.get('cpu')}, {m.get('cores')} cores; commit {m.get('git_commit')}; {m.get('utc')}.",
        "",
        f"## Adversarial cold-start set ({args.states} states, seed {args.seed}; "
        f"{result['safe_states']} with a plan that keeps the headway)",
        "",
        *_table(cold),
        "",
        f"Target (default): p99.9 ≤ {TARGET_P999_MS} ms and no fallback where a safe plan exists: "
        f"{'met' if met else 'not met'}.",
    ]
    if recorded is not None:
        lines += [
            "",
            f"## Recorded sequences (MPC + constant velocity, {args.events} merges of {data})",
            "",
            *_table(recorded),
        ]
    lines += [
        "",
        "Step: wall time of `MPCPlanner.plan` from a fresh `reset()` (cold set) or in the closed loop "
        "(recorded). Configurations: "
        + "; ".join(f"`{k}` {v or 'MPCConfig()'}" for k, v in CONFIGS.items())
        + ".",
        "Emergencies: steps recognised before solving to have no plan that keeps the headway. "
        "Command error: |a₁ − a₁ of the tight Clarabel solve| (solved steps only): of the state's "
        "QP from a fresh `reset()` (cold set), of the step's own QP (recorded).",
    ]
    with atomic_open(out / "bench_worst_case.md", "w") as fh:
        fh.write("\n".join(lines) + "\n")
    print("\n".join(lines))
    print(json.dumps({"default": cold["default"]}, indent=1))


if __name__ == "__main__":
    main()
