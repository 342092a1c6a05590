"""The ``plan`` command group: ``mpcmerge plan simulate`` and ``mpcmerge plan evaluate``.

Wire it into the CLI with ``add_commands(groups)`` (``groups`` from ``parser.add_subparsers``). The
handlers only parse: they build a :class:`~mpcmerge.sim.outputs.GridSpec`, call
:func:`~mpcmerge.sim.outputs.simulate_to_folder` or :func:`~mpcmerge.sim.outputs.evaluate_to_folder`,
print a short report on stdout and show progress on stderr.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from typing import Any

from mpcmerge.exceptions import ConfigError
from mpcmerge.options import (
    existing_file,
    nonnegative_float,
    output_folder,
    positive_float,
    positive_int,
    random_seed,
    require_events,
)

__all__ = [
    "add_commands",
    "add_cosim_command",
    "add_model_arguments",
    "check_style_model",
    "cmd_cosim",
    "cmd_evaluate",
    "cmd_simulate",
]


def _progress(desc: str, unit: str = "episode") -> tuple[Callable[[int, int], None], Callable[[], None]]:
    from tqdm import tqdm

    bar: list[Any] = []

    def update(done: int, total: int) -> None:
        if not bar:
            bar.append(tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, dynamic_ncols=True))
        bar[0].update(done - bar[0].n)

    def close() -> None:
        if bar:
            bar[0].close()

    return update, close


def _spec(args: argparse.Namespace, **kw: Any) -> Any:
    """The :class:`~mpcmerge.sim.outputs.GridSpec` of the parsed options."""
    from mpcmerge.sim.outputs import GridSpec

    if args.no_rear_guard:
        raise ConfigError(
            "--no-rear-guard was removed: the MPC's close-follower rule (brake harder than comfort "
            "only when comfort braking would run into a vehicle ahead) is part of its model"
        )
    return GridSpec(
        events=args.events,
        model=args.model,
        style_model=args.style_model,
        prediction_interval_s=args.prediction_interval,
        traffic=args.traffic,
        sensor_range_m=args.sensor_range,
        bounded_lane=not args.unbounded_lane,
        seat=args.seat,
        followers=args.followers,
        workers=args.workers,
        n_boot=args.n_boot,
        seed=args.seed,
        **kw,
    )


def cmd_simulate(args: argparse.Namespace) -> int:
    """``plan simulate``: one planner × predictor over the events; series parquet + metrics json."""
    from mpcmerge.sim.outputs import simulate_to_folder

    spec = _spec(args, planners=(args.planner,), predictors=(args.predictor,), horizons_s=(args.horizon,))
    require_events(args.data, 1, "plan simulate", "to replay")
    update, close = _progress(f"{args.traffic}: {args.planner}+{args.predictor}")
    try:
        result = simulate_to_folder(args.data, args.out, spec, progress=update)
    finally:
        close()
    for run in result["runs"]:
        print(_run_line(run))
    print(f"wrote {', '.join(result['written'])} to {args.out} in {result['wall_s']:.1f} s")
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    """``plan evaluate``: the grid, ``metrics.json``, Table 3 (JSON + Markdown) and scenario figures."""
    from mpcmerge.sim.outputs import evaluate_to_folder

    spec = _spec(
        args,
        planners=tuple(args.planners),
        predictors=tuple(args.predictors),
        horizons_s=tuple(args.horizons),
        paper_horizons=args.paper_horizons,
        figures=not args.no_figures,
    )
    require_events(args.data, 1, "plan evaluate", "to replay")
    update, close = _progress(f"closed loop ({args.traffic} traffic)")
    try:
        result = evaluate_to_folder(args.data, args.out, spec, progress=update)
    finally:
        close()
    for run in result["runs"]:
        print(_run_line(run))
    if result["table3_markdown"]:
        print(result["table3_markdown"])
    print(f"wrote {', '.join(result['written'])} to {args.out} in {result['wall_s']:.1f} s")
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
        + (
            f"  progress vs human={run['progress_ratio']['total']:.3f}"
            if run.get("progress_ratio", {}).get("total") is not None
            else ""
        )
    )


def check_style_model(path: str | None) -> None:
    """Read the ``--style-model`` file once, so that a wrong file stops a command before its runs start.

    Raises
    ------
    ModelFormatError
        If the file is not a style classifier saved by :func:`mpcmerge.style.save_model`.
    """
    if path is not None:
        from mpcmerge.style.classifier import StyleClassifier
        from mpcmerge.style.persistence import load_model

        load_model(path, StyleClassifier)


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
        type=existing_file,
        default=None,
        help="style classifier (classifier_clusters.json of `style evaluate`): its online "
        "P(aggressive) goes to the predictor",
    )
    p.add_argument(
        "--prediction-interval",
        type=nonnegative_float,
        default=None,
        metavar="S",
        help="run the predictor again for the HDV only every S seconds, or at once when it leaves "
        "its forecast or its style estimate moves (default: every control step)",
    )


def add_commands(groups: Any) -> None:
    """Add the ``plan`` group to the CLI's sub-parsers ``groups``."""
    from mpcmerge.planning.registry import DEFAULT_HORIZON_S, DEFAULT_PLANNERS, PLANNERS
    from mpcmerge.prediction.registry import PREDICTORS
    from mpcmerge.sim.followers import FOLLOWER_MODES
    from mpcmerge.sim.seat import HUMAN, SEATS
    from mpcmerge.sim.traffic import TRAFFIC_MODES

    plan = groups.add_parser("plan", help="closed-loop planning: simulate and evaluate the planners")
    cmds = plan.add_subparsers(dest="command", required=True)

    def common(p: argparse.ArgumentParser) -> None:
        p.add_argument("--data", required=True, help="data folder (from `mpcmerge data ...`)")
        p.add_argument("--out", required=True, type=output_folder, help="output folder")
        p.add_argument(
            "--events",
            type=positive_int,
            default=None,
            help="run N events, evenly spaced by id (default all)",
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
            type=positive_float,
            default=150.0,
            metavar="M",
            help="recorded traffic: vehicles within M metres ahead and behind are perceived (default 150)",
        )
        p.add_argument(
            "--seat",
            choices=SEATS,
            default="follower",
            help="recorded traffic: whose seat the ADS takes, from that vehicle's recorded state: "
            "'follower' = the target-lane vehicle the merger cut in front of (default), 'leader' = the "
            "one it merged behind, 'paper' = the paper's two-body placement among the replayed traffic; "
            "the planner 'human' replays the seat's own drive",
        )
        p.add_argument(
            "--followers",
            choices=FOLLOWER_MODES,
            default="reactive",
            help="recorded traffic: 'reactive' = a vehicle in the ADS's lane that its record would bring "
            "closer to the vehicle ahead than it came in the recording brakes for it (IDM with its "
            "recorded gap; default), 'replay' = every vehicle keeps its record (non-reactive)",
        )
        p.add_argument(
            "--no-rear-guard",
            action="store_true",
            help=argparse.SUPPRESS,  # removed: the close-follower rule is part of the MPC's model
        )
        p.add_argument(
            "--unbounded-lane",
            action="store_true",
            help="two-body replay: everything left of the merge boundary is the ADS's lane, as before "
            "2026-12-18 (default: the target lane, so an HDV that goes on into the next lane leaves it)",
        )
        add_model_arguments(p)
        p.add_argument(
            "--workers", type=positive_int, default=2, help="processes (default 2; 1 = sequential)"
        )
        p.add_argument("--n-boot", type=positive_int, default=1000, help="bootstrap resamples (default 1000)")
        p.add_argument("--seed", type=random_seed, default=0, help="bootstrap seed (default 0)")

    sim = cmds.add_parser("simulate", help="run one planner with one predictor over the events")
    common(sim)
    sim.add_argument("--planner", choices=(*PLANNERS, HUMAN), required=True)
    sim.add_argument("--predictor", choices=PREDICTORS, default="none")
    sim.add_argument(
        "--horizon",
        type=nonnegative_float,
        default=10.0,
        help="t_p, when AIA can trigger [s] (default 10)",
    )
    sim.set_defaults(func=cmd_simulate)

    ev = cmds.add_parser(
        "evaluate", help="the planner × predictor × horizon grid, Table 3 and scenario figures"
    )
    common(ev)
    ev.add_argument(
        "--planners",
        nargs="+",
        choices=(*PLANNERS, HUMAN),
        default=list(DEFAULT_PLANNERS),
        help=f"default: {' '.join(DEFAULT_PLANNERS)} (cmpc: the contingency MPC; human: the seat's "
        "recorded drive, recorded traffic)",
    )
    ev.add_argument("--predictors", nargs="+", choices=PREDICTORS, default=["none", "oracle", "cv"])
    ev.add_argument(
        "--horizons",
        nargs="+",
        type=nonnegative_float,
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


def cmd_cosim(args: argparse.Namespace) -> int:
    """``cosim``: the ADS inside SUMO among reactive drivers; metrics.json + encounters.parquet."""
    from pathlib import Path

    from mpcmerge.sim.cosim import CosimConfig
    from mpcmerge.sim.cosim_outputs import cosim_to_folder

    cfg = CosimConfig(seed=args.seed, minutes=args.minutes, ads_every_s=args.ads_every, network=args.network)
    check_style_model(args.style_model)
    update, close = _progress("co-simulation (simulated seconds, all cells)", unit="s")
    try:
        metrics, notes = cosim_to_folder(
            Path(args.out),
            cfg,
            args.planners,
            args.predictors,
            model=args.model,
            style_model=args.style_model,
            workers=args.workers,
            progress=update,
        )
    finally:
        close()
    for note in notes:
        print(f"note: {note}")
    print(
        "| planner | predictor | encounters (with merge) | collisions (at fault) | min TTC p10 / median [s] "
        "| TET mean [s] | max decel p95 [m/s²] | RMS jerk [m/s³] | progress vs sumo (median) "
        "| merges ahead | step median / p99 [ms] |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in metrics["runs"]:
        ttc, step = r["min_ttc_s"], r["step_ms"]
        print(
            f"| {r['planner']} | {r['predictor']} | {r['n_encounters']} ({r['n_encounters_with_merge']}) "
            f"| {r['collisions']} ({r['collisions_at_fault']}) | {ttc['p10']} / {ttc['median']} "
            f"| {r['tet_s']['mean']} | {r['max_decel_mps2']['p95']} | {r['rms_jerk_mps3']['mean']} "
            f"| {r['progress_ratio']['median']} | {r['merges_ahead_share']} "
            f"| {step['median']} / {step['p99']} |"
        )
    print(f"wrote {args.out}/metrics.json and encounters.parquet ({metrics['wall_s']} s)")
    return 0


def add_cosim_command(groups: Any) -> None:
    """Add ``cosim`` to the CLI's sub-parsers ``groups``."""
    from mpcmerge.data.sumo.scenario import NETWORKS
    from mpcmerge.sim.cosim import COSIM_DEFAULT_PLANNERS, COSIM_PLANNERS, CosimConfig

    p = groups.add_parser("cosim", help="the ADS drives inside SUMO among reactive drivers")
    p.add_argument("--out", required=True, type=output_folder, help="output folder")
    p.add_argument("--seed", type=random_seed, default=42, help="scenario seed (default 42, the data's)")
    p.add_argument(
        "--network",
        choices=NETWORKS,
        default="default",
        help="the SUMO network: default (22 m/s, a long parallel ramp) or taper (33 m/s, a ramp at an "
        "angle, a short acceleration lane and a taper)",
    )
    p.add_argument(
        "--minutes",
        type=positive_float,
        default=CosimConfig.minutes,
        help=f"simulated minutes per cell, warm-up included (default {CosimConfig.minutes:g})",
    )
    p.add_argument(
        "--ads-every",
        type=positive_float,
        default=4.0,
        help="one ADS departure every this many s (default 4)",
    )
    p.add_argument(
        "--planners",
        nargs="+",
        default=list(COSIM_DEFAULT_PLANNERS),
        choices=COSIM_PLANNERS,
        help=f"default: {' '.join(COSIM_DEFAULT_PLANNERS)} (cmpc: the contingency MPC)",
    )
    p.add_argument(
        "--predictors",
        nargs="+",
        default=["none", "cv", "transformer"],
        choices=["none", "cv", "lane_cv", "transformer"],
        help="predictors of rule, mpc, cmpc and idm (default none cv transformer; the transformer "
        "needs --model; lane_cv: constant speed along each vehicle's lane of the network's road)",
    )
    p.add_argument("--model", default=None, help="model folder of `mpcmerge predict train`")
    p.add_argument(
        "--style-model",
        type=existing_file,
        default=None,
        help="classifier_clusters.json of `mpcmerge style evaluate`",
    )
    p.add_argument(
        "--workers", type=positive_int, default=2, help="cells run in parallel processes (default 2)"
    )
    p.set_defaults(func=cmd_cosim)
