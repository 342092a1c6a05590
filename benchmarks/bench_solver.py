"""Solve time of the MPC's QP: warm-started OSQP (set up once) against building the problem anew.

Replays the closed-loop sequence of QPs of MPC + oracle episodes on the default data (the QP data of
every control step are recorded first, then each solver strategy solves the same sequence):

* ``osqp_warm``: the planner's way: one ``setup``, then per step ``update(q, l, u)`` + warm start + solve;
* ``osqp_cold``: a new ``OSQP().setup(...)`` + solve every step (no factorisation reuse, no warm start);
* ``qpsolvers:<name>``: every installed qpsolvers backend among clarabel, piqp, on the same data;
* ``ipopt_same_qp``: :class:`~mpcmerge.planning.nmpc.NMPCReference` without its TTC constraint (the
  very QP, solved by CasADi/IPOPT to 1e-8, warm-started from the previous step);
* ``nmpc_ipopt_ttc``: the reference itself, the same problem plus the exact TTC constraint
  ``gap ≥ T*·max(0, v − v̂)`` (eq. 24), warm-started.

The contingency MPC (``--contingency-events``, 0: skip): ``cmpc`` + the learned multimodal predictor
(``--model``, ``--style-model``) runs the two-body replay of those events; at every step an MPC
beside it plans the same observation and forecasts with its own single-branch QP (its own warm
start), so that the steps the contingency MPC solves with B branches are timed against the
single-branch QP on the very same data (``contingency``: medians and their ratio).

The two IPOPT rows replay the first ``--nmpc-events`` sequences only. Then the closed-loop cost gap
to the reference: MPC + oracle and NMPC + oracle (and the MPC with its linear TTC row) run the first
``--nmpc-events`` events; for each, :func:`closed_loop_cost` sums the QP's stage cost over the
executed trajectory, next to min TTC and TET.

    python -m benchmarks.bench_solver [--events 10] [--nmpc-events 10] [--horizon-steps 100] \\
        [--data runs/demo/data] [--contingency-events 20] [--model runs/demo/models] \\
        [--style-model runs/demo/style/classifier_clusters.json] [--branches 2]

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
from mpcmerge.data.io import atomic_open, jsonable, write_json
from mpcmerge.planning.config import SafetyConfig, SolverConfig
from mpcmerge.planning.mpc import MPCConfig, MPCPlanner, QPData, SolverFallbackWarning
from mpcmerge.planning.nmpc import NMPCConfig, NMPCReference, NMPCSolution
from mpcmerge.planning.params import StrategyParams
from mpcmerge.planning.qp import QPWeights
from mpcmerge.prediction.base import Prediction
from mpcmerge.sim.closed_loop import make_scenario, run_episode

FOLLOW_STATES = ("follow", "rta", "aia")
"""Driving states whose references follow the HDV (the others cruise)."""


class _Recorded:
    name = "oracle"

    def __init__(self, track):
        self.t, self.s, self.d, self.v = (track[c].to_numpy() for c in ("t_s", "s_m", "d_m", "vs_mps"))

    def predict(self, history, horizon_s, *, dt_s=0.1, p_aggressive=None):
        t = history["t_s"].iloc[-1] + dt_s * np.arange(1, round(horizon_s / dt_s) + 1)
        z = np.zeros_like(t)
        s, d, v = (np.interp(t, self.t, x) for x in (self.s, self.d, self.v))
        return Prediction(t_s=t, s_m=s, d_m=d, v_mps=v, s_margin_m=z, d_margin_m=z, predictor="oracle")


def choose_events(ds, n_events: int) -> list:
    """``n_events`` merge events evenly spaced over the data folder's events."""
    events = ds.merge_events()
    step = max(1, len(events) // n_events)
    return events[::step][:n_events]


def hdv_track(ds, ev):
    return ds.tracks[ds.tracks["vehicle_id"] == ev.features["vehicle_id"]].reset_index(drop=True)


def record_sequence(
    data_dir: str,
    n_events: int,
    horizon_steps: int,
    *,
    dataset=None,
    inputs: list[list[tuple]] | None = None,
) -> tuple[MPCPlanner, list[list[QPData]]]:
    """The QP data of every solve of MPC + oracle episodes (the escalated re-solves included).

    With ``inputs``, the ``(observation, prediction)`` of every recorded QP is appended to it (one
    list per event), for the NMPC's TTC data.
    """
    ds = dataset if dataset is not None else load_dataset(data_dir)
    chosen = choose_events(ds, n_events)
    planner = MPCPlanner(MPCConfig(horizon_steps=horizon_steps))
    sequences: list[list[QPData]] = []
    original = planner.qp_data
    for ev in chosen:
        seq: list[QPData] = []
        seq_inputs: list[tuple] = []

        def recording(obs, pred, seq=seq, seq_inputs=seq_inputs, **kw):
            d = original(obs, pred, **kw)
            seq.append(d)
            seq_inputs.append((obs, pred))
            return d

        planner.qp_data = recording  # type: ignore[method-assign]
        track = hdv_track(ds, ev)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", SolverFallbackWarning)
            run_episode(make_scenario(ev, track), planner, _Recorded(track))
        sequences.append(seq)
        if inputs is not None:
            inputs.append(seq_inputs)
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

    cfg = planner.config.solver
    settings = {
        "verbose": False,
        "eps_abs": cfg.eps_abs,
        "eps_rel": cfg.eps_rel,
        "max_iter": cfg.max_iter,
        "polishing": False,
        "check_termination": cfg.check_termination,
        "adaptive_rho_interval": cfg.adaptive_rho_interval,
        "check_dualgap": cfg.check_dualgap,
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
        k: settings[k]
        for k in ("eps_abs", "eps_rel", "check_termination", "adaptive_rho_interval", "check_dualgap")
    }
    if errors:
        err = np.asarray(errors)
        stats["command_error_mps2"] = {"median": float(np.median(err)), "max": float(err.max())}
    return stats


def time_qpsolvers(planner: MPCPlanner, sequences: list[list[QPData]], name: str) -> dict:
    solver = MPCPlanner(
        MPCConfig(horizon_steps=planner.config.horizon_steps, solver=SolverConfig(backend=name))
    )
    times, failed = [], 0
    for seq in sequences:
        for d in seq:
            t0 = time.perf_counter()
            z, _, _ = solver._solve(d)
            times.append(time.perf_counter() - t0)
            failed += z is None
    return _stats(times, [0] * len(times), failed)


def time_nmpc(
    planner: MPCPlanner,
    sequences: list[list[QPData]],
    inputs: list[list[tuple]],
    *,
    ttc_constraint: bool,
    reference: list[np.ndarray] | None = None,
) -> dict:
    """Replay the recorded QPs with the IPOPT reference (warm-started along each sequence)."""
    nmpc = NMPCReference(NMPCConfig(mpc=planner.config, ttc_constraint=ttc_constraint))
    lay = nmpc.layout
    times, iters, failed, diffs, active, binding = [], [], 0, [], 0, 0
    for i, (seq, seq_inputs) in enumerate(zip(sequences, inputs, strict=True)):
        prev: NMPCSolution | None = None
        for j, (d, (obs, pred)) in enumerate(zip(seq, seq_inputs, strict=True)):
            t0 = time.perf_counter()
            ttc = nmpc.ttc_data(obs, pred, d)
            sol = nmpc.solve(d, ttc, warm=prev)
            times.append(time.perf_counter() - t0)
            iters.append(sol.iterations)
            prev = sol if sol.z is not None else None
            if sol.z is None:
                failed += 1
                continue
            if ttc.active.any():
                active += 1
                binding += bool(np.min(nmpc.ttc_residual(sol.z, ttc)[ttc.active]) < 1e-3)
            if reference is not None:
                diffs.append(abs(sol.z[lay.a(1)] - reference[i][j]))
    stats = _stats(times, iters, failed)
    stats["settings"] = {
        "tol": nmpc.config.tol,
        "ttc_constraint": ttc_constraint,
        "ttc_time_s": planner.config.safety.ttc_time_s,
        "warm_start": nmpc.config.warm_start,
        "linear_solver": nmpc.config.linear_solver,
    }
    stats["sequences"] = len(sequences)
    if ttc_constraint:
        stats["qps_with_active_ttc_rows"] = active
        stats["qps_with_binding_ttc"] = binding
    if diffs:
        err = np.asarray(diffs)
        # without the TTC constraint this is an error (same QP); with it, the constraint's effect
        key = "command_error_mps2" if not ttc_constraint else "command_difference_mps2"
        stats[key] = {"median": float(np.median(err)), "max": float(err.max())}
    return stats


def closed_loop_cost(
    series,
    weights: QPWeights | None = None,
    strategy: StrategyParams | None = None,
    dt_s: float = 0.1,
) -> dict[str, float]:
    """The QP's stage cost summed over an executed trajectory (an :class:`Episode`'s ``series``).

    Every control step ``t`` contributes, with the QP's weights (:class:`QPWeights`)::

        w_v (v_t − v_ref,t)² + w_a a_t² + w_y e_t²        and, between steps,   w_j j_t²

    where ``j_t = (a_{t+1} − a_t)/dt`` is the realised jerk. In the follow states (FOLLOW, RTA,
    AIA: the driving state the planner chose at ``t``) ``v_ref = clip(v_HDV, 0, v_max)`` and
    ``e = D_f0 + τ v − gap`` (the distance term ``s + τ v − (s_HDV − L − D_f0)`` of the QP, on the
    recorded HDV, not its prediction); in CRUISE ``v_ref = v_C`` and no distance term (the QP's
    cruise reference is a first-order approach to v_C, which at the current step is the current
    speed itself). The slack terms are not included: the constraints are reported by min TTC, TET.

    Returns
    -------
    dict
        ``total`` and its parts ``speed``, ``accel``, ``jerk``, ``distance``.
    """
    w = weights or QPWeights()
    p = strategy or StrategyParams()
    v = series["v_ego_mps"].to_numpy(dtype=float)
    a = series["a_ego_mps2"].to_numpy(dtype=float)
    gap = series["gap_m"].to_numpy(dtype=float)
    follow = series["state"].isin(FOLLOW_STATES).to_numpy()
    v_ref = np.where(
        follow, np.clip(series["v_hdv_mps"].to_numpy(dtype=float), 0.0, p.v_max_mps), p.v_cruise_mps
    )
    e = np.where(follow, p.d_f0_m + w.tau_s * v - gap, 0.0)
    jerk = np.diff(a) / dt_s
    parts = {
        "speed": float(w.w_v * np.sum((v - v_ref) ** 2)),
        "accel": float(w.w_a * np.sum(a**2)),
        "jerk": float(w.w_j * np.sum(jerk**2)),
        "distance": float(w.w_y * np.sum(e**2)),
    }
    return {"total": sum(parts.values()), **parts}


def closed_loop_gap(ds, events: list, horizon_steps: int) -> dict:
    """MPC, MPC with the linear TTC row, and the NMPC reference in closed loop with the oracle."""
    mpc_cfg = MPCConfig(horizon_steps=horizon_steps)
    planners = {
        "mpc": lambda: MPCPlanner(mpc_cfg),
        "mpc_ttc_row": lambda: MPCPlanner(
            MPCConfig(horizon_steps=horizon_steps, safety=SafetyConfig(ttc_row=True))
        ),
        "nmpc": lambda: NMPCReference(NMPCConfig(mpc=mpc_cfg)),
    }
    episodes: dict[str, list[dict]] = {name: [] for name in planners}
    for ev in events:
        track = hdv_track(ds, ev)
        scenario = make_scenario(ev, track)
        for name, make in planners.items():
            planner = make()
            t0 = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", SolverFallbackWarning)  # counted in the metrics
                ep = run_episode(scenario, planner, _Recorded(track))
            wall = time.perf_counter() - t0
            m = ep.metrics
            episodes[name].append(
                {
                    "event_id": ep.event_id,
                    "population": ep.population,
                    "cost": closed_loop_cost(ep.series, mpc_cfg.weights, mpc_cfg.strategy, mpc_cfg.dt_s),
                    "min_ttc_s": m["min_ttc_s"],
                    "tet_s": m["tet_s"],
                    "min_gap_in_lane_m": m["min_gap_in_lane_m"],
                    "collision": m["collision"],
                    "fallbacks": m["fallbacks"],
                    "escalated_steps": m.get("escalated_steps", 0),
                    "solve_ms_median": m["solve_ms_median"],
                    "solve_ms_p99": m["solve_ms_p99"],
                    "wall_s": wall,
                }
            )
    ref = np.array([e["cost"]["total"] for e in episodes["nmpc"]])
    summary = {}
    for name, eps in episodes.items():
        cost = np.array([e["cost"]["total"] for e in eps])
        rel = (cost - ref) / ref
        ttc = np.array([e["min_ttc_s"] for e in eps])
        summary[name] = {
            "episodes": len(eps),
            "cost_total": float(cost.sum()),
            "cost_parts": {
                k: float(sum(e["cost"][k] for e in eps)) for k in ("speed", "accel", "jerk", "distance")
            },
            "gap_to_reference_total": float((cost.sum() - ref.sum()) / ref.sum()),
            "gap_to_reference_median": float(np.median(rel)),
            "gap_to_reference_max": float(np.max(rel)),
            "min_ttc_s": float(ttc.min()),
            "median_min_ttc_s": float(np.median(ttc)),
            "tet_s_total": float(sum(e["tet_s"] for e in eps)),
            "collisions": int(sum(e["collision"] for e in eps)),
            "fallbacks": int(sum(e["fallbacks"] for e in eps)),
            "escalated_steps": int(sum(e["escalated_steps"] for e in eps)),
            "solve_ms_median": float(np.median([e["solve_ms_median"] for e in eps])),
            "solve_ms_p99_max": float(np.max([e["solve_ms_p99"] for e in eps])),
            "wall_s": float(sum(e["wall_s"] for e in eps)),
        }
    return {"summary": summary, "episodes": episodes}


def time_contingency(ds, n_events: int, model: str, style_model: str | None, n_branches: int) -> dict:
    """Solve times of the contingency MPC's B-branch QP against the single-branch QP, same steps.

    ``cmpc`` + the transformer drives the two-body replay of ``n_events`` events; a shadow
    :class:`MPCPlanner` plans every step's observation and forecasts too (its QP warm-started the
    planner's way from its own last solve). On the steps ``cmpc`` solves with branches, both solve
    times (``PlanResult.solve_time_s``: the QP update, the warm start, the solve, a refinement or
    an escalation when there is one; for B branches also the update of ``P`` when the weights
    moved) are collected.
    """
    import torch

    from mpcmerge.planning.branches import ContingencyConfig
    from mpcmerge.planning.contingency import ContingencyMPCPlanner
    from mpcmerge.sim.evaluate import build_tasks, run_task

    torch.set_num_threads(1)
    events = choose_events(ds, n_events)
    ids = [int(e.features["event_id"]) for e in events]
    tasks = build_tasks(
        ds,
        event_ids=ids,
        planners=["cmpc"],
        predictors=["transformer"],
        horizons_s=[10.0],
        model_path=model,
        style_model_path=style_model,
    )
    branched_ms, single_ms, cmpc_all_ms, mpc_all_ms = [], [], [], []
    n_steps = n_binding = p_updates = 0
    import mpcmerge.sim.evaluate as ev

    original = ev.make_planner

    def make(name, horizon_s=10.0, dt_s=0.1, **_options):
        params = StrategyParams(prediction_horizon_s=float(horizon_s))
        cfg = MPCConfig(strategy=params, dt_s=dt_s)
        planner = ContingencyMPCPlanner(cfg, ContingencyConfig(n_branches=n_branches))
        shadow = MPCPlanner(cfg)
        plan, reset, update = planner.plan, planner.reset, planner._bqp.solver.update

        def counting_update(**kw):
            nonlocal p_updates
            p_updates += "Px" in kw
            return update(**kw)

        planner._bqp.solver.update = counting_update  # type: ignore[method-assign]

        def both(obs, pred=None):
            nonlocal n_steps, n_binding
            res = plan(obs, pred)
            ref = shadow.plan(obs, pred)
            n_steps += 1
            cmpc_all_ms.append(1e3 * res.solve_time_s)
            mpc_all_ms.append(1e3 * ref.solve_time_s)
            if res.branches > 1:
                branched_ms.append(1e3 * res.solve_time_s)
                single_ms.append(1e3 * ref.solve_time_s)
                n_binding += res.binding_branch > 0
            return res

        def reset_both():
            reset()
            shadow.reset()

        planner.plan = both  # type: ignore[method-assign]
        planner.reset = reset_both  # type: ignore[method-assign]
        return planner

    ev.make_planner = make
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", SolverFallbackWarning)
            for task in tasks:
                run_task(task)
    finally:
        ev.make_planner = original
    b, s1 = np.asarray(branched_ms), np.asarray(single_ms)

    def q(x: np.ndarray, p: float) -> float | None:
        return round(float(np.quantile(x, p)), 4) if len(x) else None

    return {
        "events": len(tasks),
        "branches": n_branches,
        "steps": n_steps,
        "branched_steps": len(b),
        "binding_steps": n_binding,
        "p_updates": p_updates,
        "branched_median_ms": q(b, 0.5),
        "branched_p99_ms": q(b, 0.99),
        "single_same_steps_median_ms": q(s1, 0.5),
        "single_same_steps_p99_ms": q(s1, 0.99),
        "median_ratio": round(float(np.median(b) / np.median(s1)), 3) if len(b) else None,
        "cmpc_all_steps_median_ms": q(np.asarray(cmpc_all_ms), 0.5),
        "mpc_all_steps_median_ms": q(np.asarray(mpc_all_ms), 0.5),
    }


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


def _fmt(x: float | None, nd: int = 2) -> str:
    return "∞" if x is None or not np.isfinite(x) else f"{x:.{nd}f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default="runs/demo/data")
    parser.add_argument("--events", type=int, default=10)
    parser.add_argument(
        "--nmpc-events",
        type=int,
        default=10,
        help="events (of --events) for the IPOPT replay and the closed-loop cost gap; 0: skip them",
    )
    parser.add_argument("--horizon-steps", type=int, default=100)
    parser.add_argument(
        "--contingency-events",
        type=int,
        default=20,
        help="events of the contingency MPC's timing; 0: skip it",
    )
    parser.add_argument("--model", default="runs/demo/models", help="the transformer (contingency timing)")
    parser.add_argument("--style-model", default="runs/demo/style/classifier_clusters.json")
    parser.add_argument("--branches", type=int, default=2, help="B of the contingency timing")
    parser.add_argument("--out", default="benchmarks/results")
    args = parser.parse_args()
    if args.contingency_events > 0 and not Path(args.model).exists():
        parser.error(
            f"--model {args.model}: no such model (the contingency timing needs the trained transformer; "
            "`make demo` trains one into runs/demo/models), or pass --contingency-events 0"
        )
    n_nmpc = max(0, min(args.nmpc_events, args.events))
    ds = load_dataset(args.data)
    inputs: list[list[tuple]] = []
    planner, sequences = record_sequence(
        args.data, args.events, args.horizon_steps, dataset=ds, inputs=inputs
    )
    reference = reference_commands(planner, sequences)
    results = {
        "osqp_warm": time_osqp(planner, sequences, warm=True, reference=reference),
        "osqp_warm_previous_settings": time_osqp(
            planner, sequences, warm=True, reference=reference, **OSQP_PREVIOUS
        ),
        "osqp_warm_dualgap_flipped": time_osqp(
            planner,
            sequences,
            warm=True,
            reference=reference,
            check_dualgap=not planner.config.solver.check_dualgap,
        ),
        "osqp_cold": time_osqp(planner, sequences, warm=False, reference=reference),
    }
    import qpsolvers

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for name in ("clarabel", "piqp", "daqp", "proxqp"):
            if name in qpsolvers.available_solvers:
                results[f"qpsolvers:{name}"] = time_qpsolvers(planner, sequences, name)
    closed_loop = None
    if n_nmpc:
        sub, sub_inputs, sub_ref = sequences[:n_nmpc], inputs[:n_nmpc], reference[:n_nmpc]
        results["ipopt_same_qp"] = time_nmpc(
            planner, sub, sub_inputs, ttc_constraint=False, reference=sub_ref
        )
        results["nmpc_ipopt_ttc"] = time_nmpc(
            planner, sub, sub_inputs, ttc_constraint=True, reference=sub_ref
        )
        closed_loop = closed_loop_gap(ds, choose_events(ds, args.events)[:n_nmpc], args.horizon_steps)
    from importlib.metadata import version

    out = {
        "benchmark": "solver",
        "machine": machine_info(),
        "config": {
            "events": args.events,
            "nmpc_events": n_nmpc,
            "horizon_steps": args.horizon_steps,
            "dt_s": planner.config.dt_s,
            "n_var": planner.layout.n_var,
            "n_con": planner.layout.n_con,
            "casadi": version("casadi"),
        },
        "results": results,
        "warm_over_cold_median_speedup": round(
            results["osqp_cold"]["median_ms"] / results["osqp_warm"]["median_ms"], 2
        ),
    }
    if closed_loop is not None:
        out["closed_loop_vs_nmpc"] = closed_loop
    contingency = None
    if args.contingency_events > 0:
        style = args.style_model if Path(args.style_model).is_file() else None
        contingency = time_contingency(ds, args.contingency_events, args.model, style, args.branches)
        out["contingency"] = contingency
    write_json(jsonable(out), Path(args.out) / "bench_solver.json")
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
        "(every 25 iterations) and rho updates; `osqp_warm_dualgap_flipped` the planner's settings with "
        f"OSQP's duality-gap stopping test {'off' if planner.config.solver.check_dualgap else 'on'} "
        f"(the planner: {'on' if planner.config.solver.check_dualgap else 'off'}).",
        "",
        f"Warm-started OSQP is {out['warm_over_cold_median_speedup']}x faster than building anew (median).",
    ]
    if n_nmpc:
        ttc_row = results["nmpc_ipopt_ttc"]
        diff = ttc_row.get("command_difference_mps2", {})
        lines += [
            "",
            f"IPOPT rows (CasADi {out['config']['casadi']}, tol 1e-8, MUMPS, warm-started along each "
            f"sequence; time = TTC data + bounds + IPOPT) replay the first {n_nmpc} sequences. "
            "`ipopt_same_qp` is the QP itself "
            "(`NMPCReference` without the TTC constraint); `nmpc_ipopt_ttc` the reference problem: the "
            "QP plus the exact TTC constraint gap ≥ T*·max(0, v − v̂) (T* = "
            f"{planner.config.safety.ttc_time_s:g} s, soft with the QP's slack). Its TTC rows are active in "
            f"{ttc_row.get('qps_with_active_ttc_rows', 0)} QPs and binding in "
            f"{ttc_row.get('qps_with_binding_ttc', 0)}; its a_1 differs from the tight QP's by "
            f"{diff.get('median', float('nan')):.2e} (median), "
            f"{diff.get('max', float('nan')):.2e} (max) m/s².",
        ]
    if closed_loop is not None:
        summ = closed_loop["summary"]
        lines += [
            "",
            f"## Closed-loop cost against the NMPC reference ({n_nmpc} events, oracle prediction)",
            "",
            "| planner | episodes | cost | gap to reference (total) | median gap | max gap | min TTC [s] "
            "| median min TTC [s] | TET [s] | collisions | fallbacks | escalated steps | solve median [ms] "
            "| solve p99 (worst episode) [ms] |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for name, r in summ.items():
            lines.append(
                f"| {name} | {r['episodes']} | {r['cost_total']:.1f} "
                f"| {100 * r['gap_to_reference_total']:+.3f} % "
                f"| {100 * r['gap_to_reference_median']:+.3f} % | {100 * r['gap_to_reference_max']:+.3f} % "
                f"| {_fmt(r['min_ttc_s'])} | {_fmt(r['median_min_ttc_s'])} | {r['tet_s_total']:.2f} "
                f"| {r['collisions']} | {r['fallbacks']} | {r['escalated_steps']} "
                f"| {r['solve_ms_median']:.2f} | {r['solve_ms_p99_max']:.2f} |"
            )
        lines += [
            "",
            "Cost: the QP's stage cost summed over the executed trajectory (`closed_loop_cost`: "
            "w_v (v − v_ref)² + w_a a² + w_j j² + w_y e², v_ref the recorded HDV's speed in the follow "
            "states and v_C in CRUISE, e = D_f0 + τ v − gap in the follow states; no slack terms). Gap: "
            "(J − J_nmpc) / J_nmpc, per episode (median, max) and of the sums (total). `mpc` is the "
            "default QP (no TTC constraint), `mpc_ttc_row` the QP with its linear TTC row (the same "
            "feasible set as the reference while the D_S row holds), `nmpc` the CasADi/IPOPT reference. "
            "min TTC and TET (time with TTC < 3 s) from the executed trajectories (∞: never closing in).",
        ]
    if contingency is not None:
        c = contingency
        lines += [
            "",
            f"## Contingency MPC: B = {c['branches']} branches against the single-branch QP "
            f"({c['events']} events, cmpc + transformer)",
            "",
            "| QP | steps | median [ms] | p99 [ms] |",
            "|---|---|---|---|",
            f"| B = {c['branches']} (cmpc, its branched steps) | {c['branched_steps']} "
            f"| {c['branched_median_ms']} | {c['branched_p99_ms']} |",
            f"| single branch (MPC beside it, the same steps) | {c['branched_steps']} "
            f"| {c['single_same_steps_median_ms']} | {c['single_same_steps_p99_ms']} |",
            "",
            f"Median ratio {c['median_ratio']}. Of {c['steps']} steps {c['branched_steps']} had a "
            f"contingency branch ({c['binding_steps']} with a branch binding the first input); the "
            f"branch weights moved (an update of P's values, a refactorisation) {c['p_updates']} times. "
            f"Over all steps: cmpc {c['cmpc_all_steps_median_ms']} ms, MPC {c['mpc_all_steps_median_ms']} "
            "ms (median). Solve time: `PlanResult.solve_time_s` (QP update, warm start, solve, a "
            "refinement or an escalation when there is one).",
        ]
    with atomic_open(Path(args.out) / "bench_solver.md", "w") as fh:
        fh.write("\n".join(lines) + "\n")
    print(json.dumps(jsonable(results), indent=2))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
