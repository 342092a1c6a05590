"""The ``plan`` command group: ``mpcmerge plan simulate`` and ``mpcmerge plan evaluate``.

Wire it into the CLI with ``add_commands(groups)`` (``groups`` from ``parser.add_subparsers``).
Handlers import the heavy modules when they run, print a short report on stdout and show progress
on stderr.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

__all__ = ["add_commands", "add_model_arguments", "cmd_evaluate", "cmd_simulate"]


def _progress(desc: str) -> tuple[Callable[[int, int], None], Callable[[], None]]:
    from tqdm import tqdm

    bar: list[Any] = []

    def update(done: int, total: int) -> None:
        if not bar:
            bar.append(tqdm(total=total, desc=desc, unit="episode", file=sys.stderr, dynamic_ncols=True))
        bar[0].update(done - bar[0].n)

    def close() -> None:
        if bar:
            bar[0].close()

    return update, close


def _jsonable(value: Any) -> Any:
    """``inf`` / ``nan`` → ``None``, numpy scalars → Python."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if hasattr(value, "item") and not isinstance(value, str):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _rows_records(rows: Any) -> list[dict[str, Any]]:
    return [_jsonable(r) for r in rows.to_dict(orient="records")]


def cmd_simulate(args: argparse.Namespace) -> int:
    """``plan simulate``: one planner × predictor over the events; series parquet + metrics json."""
    import pandas as pd

    from mpcmerge.data.dataset import load_dataset
    from mpcmerge.data.io import write_json, write_parquet
    from mpcmerge.sim.evaluate import build_tasks, run_tasks, summarise

    t0 = time.perf_counter()
    ds = load_dataset(args.data)
    tasks = build_tasks(
        ds,
        [args.planner],
        [args.predictor],
        [args.horizon],
        n_events=args.events,
        model_path=args.model,
        keep_series=True,
        style_model_path=args.style_model,
        prediction_interval_s=args.prediction_interval,
        traffic=args.traffic,
        traffic_config=_traffic_config(args),
        rear_guard=not args.no_rear_guard,
    )
    update, close = _progress(f"{args.traffic}: {args.planner}+{args.predictor}")
    try:
        rows, episodes = run_tasks(tasks, workers=args.workers, progress=update)
    finally:
        close()
    out = Path(args.out)
    series = pd.concat(
        [e.series.assign(event_id=e.event_id, population=e.population) for e in episodes], ignore_index=True
    )
    write_parquet(series, out / "series.parquet")
    summary = summarise(rows, n_boot=args.n_boot, seed=args.seed)
    write_json(
        _jsonable(
            {
                "traffic": args.traffic,
                "planner": args.planner,
                "predictor": args.predictor,
                "prediction_horizon_s": args.horizon,
                "data": str(args.data),
                "runs": summary["runs"],
                "episodes": _rows_records(rows),
            }
        ),
        out / "metrics.json",
    )
    for run in summary["runs"]:
        print(_run_line(run))
    print(f"wrote {out / 'series.parquet'}, {out / 'metrics.json'} in {time.perf_counter() - t0:.1f} s")
    return 0


def _fmt_s(x: float | None) -> str:
    return "inf" if x is None else f"{x:.2f}"


def _run_line(run: dict[str, Any]) -> str:
    """One line of a ``runs`` entry for the terminal."""
    return (
        f"{run['traffic']:>8} {run['planner']:>4}+{run['predictor']:<11} n={run['n_episodes']:<4} "
        f"collisions={run['collisions']:<3} (at fault {run['collisions_at_fault']}, "
        f"not {run['collisions_not_at_fault']}: rear-end {run['collisions_rear_end']}, "
        f"{run['collisions_rear_end_braking']} while braking) fallbacks={run['fallbacks']:<3} "
        f"minTTC p10/median={_fmt_s(run['min_ttc_s']['p10'])}/{_fmt_s(run['min_ttc_s']['median'])} s  "
        f"rear TTC p10={_fmt_s(run['rear_ttc_s']['p10'])} s  TET mean={run['tet_s']['mean']:.2f} s  "
        f"max decel p95={run['max_decel_mps2']['p95']:.2f} m/s²"
    )


def _traffic_config(args: argparse.Namespace) -> Any:
    from mpcmerge.sim.traffic import TrafficConfig

    return TrafficConfig(sensor_range_m=args.sensor_range)


def cmd_evaluate(args: argparse.Namespace) -> int:
    """``plan evaluate``: the grid, ``metrics.json``, Table 3 (JSON + Markdown) and scenario figures."""
    from mpcmerge.data.dataset import load_dataset
    from mpcmerge.data.io import atomic_open, write_json, write_parquet
    from mpcmerge.sim.evaluate import (
        TABLE3_HORIZONS_S,
        EpisodeTask,
        build_tasks,
        run_task,
        run_tasks,
        summarise,
        table3_markdown,
    )
    from mpcmerge.sim.figures import choose_scenario_event, plot_scenario

    t0 = time.perf_counter()
    ds = load_dataset(args.data)
    horizons = [round(h, 2) for h in TABLE3_HORIZONS_S] if args.paper_horizons else args.horizons
    tasks = build_tasks(
        ds,
        args.planners,
        args.predictors,
        horizons,
        n_events=args.events,
        model_path=args.model,
        style_model_path=args.style_model,
        prediction_interval_s=args.prediction_interval,
        traffic=args.traffic,
        traffic_config=_traffic_config(args),
        rear_guard=not args.no_rear_guard,
    )
    update, close = _progress(f"closed loop ({args.traffic} traffic)")
    try:
        rows, _ = run_tasks(tasks, workers=args.workers, progress=update)
    finally:
        close()
    out = Path(args.out)
    write_parquet(rows, out / "episodes.parquet")
    summary = _jsonable(summarise(rows, n_boot=args.n_boot, seed=args.seed))
    summary["config"] = {
        "data": str(args.data),
        "traffic": args.traffic,
        "sensor_range_m": args.sensor_range if args.traffic == "recorded" else None,
        "rear_guard": not args.no_rear_guard,
        "events": args.events,
        "n_events_run": int(rows["event_id"].nunique()),
        "planners": list(args.planners),
        "predictors": list(args.predictors),
        "horizons_s": [float(h) for h in horizons],
    }
    two_body = args.traffic == "hdv"  # Table 3 and the Scenario figures are the paper's protocol
    written = ["metrics.json", "episodes.parquet"]
    markdown = ""
    if two_body:
        write_json(summary["table3"], out / "table3.json")
        with_prediction = [q for q in args.predictors if q != "none"] or ["oracle"]
        markdown = "\n".join(table3_markdown(summary, predictor=q) for q in with_prediction)
        with atomic_open(out / "table3.md", "w") as fh:
            fh.write(markdown)
        written += ["table3.json", "table3.md"]
    else:
        summary.pop("table3")
    write_json(summary, out / "metrics.json")
    figures = []
    if two_body and not args.no_figures and "rule" in args.planners and "none" in args.predictors:
        by_id = {int(t.event.features["event_id"]): t for t in tasks}
        for pop in ("aggressive", "normal"):
            eid = choose_scenario_event(rows, pop)
            if eid is None:
                continue
            base = by_id[eid]
            _, rta = run_task(EpisodeTask(base.event, base.hdv_track, "rule", "none", 10.0, keep_series=True))
            _, aia = run_task(
                EpisodeTask(base.event, base.hdv_track, "mpc", "oracle", 10.0, keep_series=True)
            )
            assert rta is not None
            assert aia is not None
            path = out / f"planning_scenario_{pop}.png"
            plot_scenario(
                rta,
                aia,
                path,
                title=f"{pop} HDV, event {eid}: RTA (rule, no prediction) vs AIA (MPC + oracle, t_p 10 s)",
            )
            figures.append(path)
    for run in summary["runs"]:
        print(_run_line(run))
    if markdown:
        print(markdown)
    written += [p.name for p in figures]
    print(f"wrote {', '.join(written)} to {out} in {time.perf_counter() - t0:.1f} s")
    return 0


def add_model_arguments(p: argparse.ArgumentParser) -> None:
    """``--model`` and ``--style-model``: the trained models a closed loop may use."""
    p.add_argument(
        "--model",
        default=None,
        help="transformer model: a folder of `predict train` (index.json), a checkpoint, "
        "or a folder with one *.pt",
    )
    p.add_argument(
        "--style-model",
        default=None,
        help="style classifier (classifier_clusters.json of `style evaluate`): its online "
        "P(aggressive) goes to the predictor",
    )
    p.add_argument(
        "--prediction-interval",
        type=float,
        default=None,
        metavar="S",
        help="run the predictor again for the HDV only every S seconds, or at once when it leaves "
        "its forecast or its style estimate moves (default: every control step)",
    )


def add_commands(groups: Any) -> None:
    """Add the ``plan`` group to the CLI's sub-parsers ``groups``."""
    from mpcmerge.sim.evaluate import DEFAULT_HORIZON_S, PLANNERS, PREDICTORS
    from mpcmerge.sim.traffic import TRAFFIC_MODES

    plan = groups.add_parser("plan", help="closed-loop planning: simulate and evaluate the planners")
    cmds = plan.add_subparsers(dest="command", required=True)

    def common(p: argparse.ArgumentParser) -> None:
        p.add_argument("--data", required=True, help="data folder (from `mpcmerge data ...`)")
        p.add_argument("--out", required=True, help="output folder")
        p.add_argument(
            "--events", type=int, default=None, help="run N events, evenly spaced by id (default all)"
        )
        p.add_argument(
            "--traffic",
            choices=TRAFFIC_MODES,
            default="hdv",
            help="who else is on the road: 'hdv' = the merging HDV alone (the paper's two-body replay, "
            "default; Table 3), 'recorded' = every recorded vehicle within --sensor-range replays its record",
        )
        p.add_argument(
            "--sensor-range",
            type=float,
            default=150.0,
            metavar="M",
            help="recorded traffic: vehicles within M metres ahead and behind are perceived (default 150)",
        )
        p.add_argument(
            "--no-rear-guard",
            action="store_true",
            help="MPC: brake as hard as RTA allows even with a follower close behind (default: comfort "
            "braking when it keeps clear of the vehicles ahead)",
        )
        add_model_arguments(p)
        p.add_argument("--workers", type=int, default=2, help="processes (default 2; 1 = sequential)")
        p.add_argument("--n-boot", type=int, default=1000, help="bootstrap resamples (default 1000)")
        p.add_argument("--seed", type=int, default=0, help="bootstrap seed (default 0)")

    sim = cmds.add_parser("simulate", help="run one planner with one predictor over the events")
    common(sim)
    sim.add_argument("--planner", choices=PLANNERS, required=True)
    sim.add_argument("--predictor", choices=PREDICTORS, default="none")
    sim.add_argument("--horizon", type=float, default=10.0, help="t_p, when AIA can trigger [s] (default 10)")
    sim.set_defaults(func=cmd_simulate)

    ev = cmds.add_parser(
        "evaluate", help="the planner × predictor × horizon grid, Table 3 and scenario figures"
    )
    common(ev)
    ev.add_argument("--planners", nargs="+", choices=PLANNERS, default=list(PLANNERS))
    ev.add_argument("--predictors", nargs="+", choices=PREDICTORS, default=["none", "oracle", "cv"])
    ev.add_argument(
        "--horizons",
        nargs="+",
        type=float,
        default=[DEFAULT_HORIZON_S],
        help="prediction horizons t_p [s] (default 10)",
    )
    ev.add_argument(
        "--paper-horizons",
        action="store_true",
        help="all nine horizons of the paper's Table 3 (3.33 … 30 s; hours on all events)",
    )
    ev.add_argument("--no-figures", action="store_true", help="skip the scenario figures")
    ev.set_defaults(func=cmd_evaluate)
