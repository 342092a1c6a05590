"""The ``mpcmerge sweep`` command.

It parses its options into a :class:`~mpcmerge.sweep.spec.Sweep` and calls
:func:`~mpcmerge.sweep.run.run_sweep`.
"""

from __future__ import annotations

import argparse
import signal
import sys
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, TypeVar

from mpcmerge.exceptions import ConfigError
from mpcmerge.options import (
    output_folder,
    positive_float,
    positive_int,
    random_seed,
    require_events,
)
from mpcmerge.sweep.run import run_sweep
from mpcmerge.sweep.spec import Sweep, parse_param
from mpcmerge.sweep.store import PARQUET_FILE, ROWS_FILE, SUMMARY_FILE

if TYPE_CHECKING:
    pass

R = TypeVar("R")


def _with_progress(run: Callable[[Callable[[int, int], None]], R]) -> R:
    """``run(progress)`` with a progress bar of cells on stderr; SIGTERM stops it like Ctrl-C."""
    from tqdm import tqdm

    bar: list[Any] = []

    def update(done: int, total: int) -> None:
        if not bar:
            bar.append(
                tqdm(  # shown after 0.5 s: an error at the start stays one line
                    total=total,
                    initial=done,
                    desc="sweep",
                    unit="cell",
                    file=sys.stderr,
                    dynamic_ncols=True,
                    delay=0.5,
                )
            )
        bar[0].update(done - bar[0].n)

    def terminate(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt  # a job scheduler's SIGTERM stops the sweep like Ctrl-C

    previous = signal.signal(signal.SIGTERM, terminate)
    try:
        return run(update)
    finally:
        signal.signal(signal.SIGTERM, previous)
        if bar:
            bar[0].close()


def _cmd_cosim_sweep(args: argparse.Namespace) -> int:
    from mpcmerge.sweep.cosim import CosimSweep, run_cosim_sweep

    for name in ("data", "param", "horizons", "events", "prediction_interval"):
        value = getattr(args, name, None)
        if value not in (None, [], False):
            raise ConfigError(f"--{name.replace('_', '-')} is for closed-loop sweeps, not --cosim")
    spec = CosimSweep(
        seeds=tuple(args.seeds or [42]),
        planners=tuple(args.planners or ["sumo", "rule", "mpc"]),
        predictors=tuple(args.predictors or ["none", "cv"]),
        minutes=CosimSweep.minutes if args.minutes is None else args.minutes,
        ads_every_s=CosimSweep.ads_every_s if args.ads_every is None else args.ads_every,
        model_path=args.model,
        style_model_path=args.style_model,
    )
    from mpcmerge.sim.commands import check_style_model

    check_style_model(args.style_model)
    result = _with_progress(
        lambda update: run_cosim_sweep(
            spec, args.out, backend=args.backend, workers=args.workers, address=args.address, progress=update
        )
    )
    for note in result.notes:
        print(f"note: {note}")
    print(
        f"co-simulation sweep of {result.n_cells} cells on {args.backend}: {result.n_run} run in "
        f"{result.run_s:.1f} s, {result.n_skipped} already finished"
    )
    for group in result.summary["groups"]:
        for run in group["runs"]:
            print(
                f"  [seed {group['seed']}] {run['planner']:>4}+{run['predictor']:<11} "
                f"encounters={run['n_encounters']:<4} with merge={run['n_encounters_with_merge']:<4} "
                f"collisions={run['collisions']} at fault={run['collisions_at_fault']}"
            )
    print(f"wrote {ROWS_FILE}, {PARQUET_FILE}, {SUMMARY_FILE} to {result.out_dir}")
    return 0


def cmd_sweep(args: argparse.Namespace) -> int:
    """``mpcmerge sweep``: run (or resume) a grid; print what ran and where the outputs are."""
    if args.cosim:
        return _cmd_cosim_sweep(args)
    if args.data is None:
        raise ConfigError("mpcmerge sweep needs --data DIR (or --cosim for co-simulation cells)")
    for name in ("seeds", "minutes", "ads_every"):
        if getattr(args, name) is not None:
            raise ConfigError(f"--{name.replace('_', '-')} is for --cosim sweeps")
    if args.planners and "sumo" in args.planners:
        raise ConfigError("the planner 'sumo' (SUMO's own driver) is for --cosim sweeps")
    from mpcmerge.planning.registry import DEFAULT_PLANNERS

    args.planners = args.planners or list(DEFAULT_PLANNERS)
    args.predictors = args.predictors or ["none", "oracle", "cv"]
    args.horizons = args.horizons or [10.0]
    params = dict(parse_param(p) for p in args.param)
    if len(params) != len(args.param):
        raise ConfigError(f"a --param name is given twice: {[p.partition('=')[0] for p in args.param]}")
    spec = Sweep(
        data=args.data,
        planners=tuple(args.planners),
        predictors=tuple(args.predictors),
        horizons_s=tuple(args.horizons),
        n_events=args.events,
        params=params,
        model_path=args.model,
        style_model_path=args.style_model,
        prediction_interval_s=args.prediction_interval,
        n_boot=args.n_boot,
        seed=args.seed,
    )
    require_events(args.data, 1, "sweep", "to replay")
    from mpcmerge.sim.commands import check_style_model

    check_style_model(args.style_model)
    result = _with_progress(
        lambda update: run_sweep(
            spec,
            args.out,
            backend=args.backend,
            workers=args.workers,
            address=args.address,
            batch_size=args.batch_size,
            progress=update,
        )
    )
    rate = f", {result.n_run / result.run_s:.2f} cells/s" if result.n_run and result.run_s > 0 else ""
    print(
        f"sweep of {result.n_cells} cells on {args.backend}: {result.n_run} run in "
        f"{result.run_s:.1f} s{rate}, {result.n_skipped} already finished"
    )
    for group in result.summary["groups"]:
        label = ", ".join(f"{k}={v:g}" for k, v in group["params"].items()) or "default placement"
        for run in group["runs"]:
            print(
                f"  [{label}] {run['planner']:>4}+{run['predictor']:<11} n={run['n_episodes']:<4} "
                f"collisions={run['collisions']:<3} TET mean={run['tet_s']['mean']:.2f} s"
            )
    print(f"wrote {ROWS_FILE}, {PARQUET_FILE}, {SUMMARY_FILE} to {result.out_dir}")
    return 0


def add_commands(groups: Any) -> None:
    """Add the ``sweep`` command to the CLI's sub-parsers ``groups``."""
    from mpcmerge.sim.evaluate import PLANNERS, PREDICTORS

    p = groups.add_parser(
        "sweep",
        help="large closed-loop grids (events × planners × predictors × horizons × parameters), resumable",
        description="Run a closed-loop grid on a local process pool or on Ray. Finished cells are appended "
        "to OUT/rows.jsonl as they finish; rerunning the same command resumes. See docs/sweep.md.",
    )
    p.add_argument("--data", default=None, help="data folder (from `mpcmerge data ...`; not with --cosim)")
    p.add_argument(
        "--out",
        required=True,
        type=output_folder,
        help="output folder (rows.jsonl, rows.parquet, summary.json)",
    )
    p.add_argument(
        "--planners",
        nargs="+",
        choices=(*PLANNERS, "sumo"),
        default=None,
        help="default: rule mpc (with --cosim: sumo rule mpc; sumo is SUMO's own driver)",
    )
    p.add_argument(
        "--predictors",
        nargs="+",
        choices=PREDICTORS,
        default=None,
        help="default: none oracle cv (with --cosim: none cv; no oracle)",
    )
    p.add_argument(
        "--cosim",
        action="store_true",
        help="co-simulation cells (the ADS inside SUMO, `mpcmerge cosim`): seeds x planners x predictors",
    )
    p.add_argument(
        "--seeds", nargs="+", type=random_seed, default=None, help="--cosim: scenario seeds (default 42)"
    )
    p.add_argument(
        "--minutes",
        type=positive_float,
        default=None,
        help="--cosim: simulated minutes per cell (default 30)",
    )
    p.add_argument(
        "--ads-every",
        type=positive_float,
        default=None,
        help="--cosim: one ADS departure every this many s (default 4)",
    )
    p.add_argument(
        "--horizons",
        nargs="+",
        type=float,  # run_sweep checks them (positive, finite) before any cell runs
        default=None,
        help="t_p values [s] (default 10)",
    )
    p.add_argument(
        "--events", type=positive_int, default=None, help="run N events, evenly spaced by id (default all)"
    )
    p.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="NAME=V1,V2,...",
        help="a ScenarioConfig field and its values, e.g. merge_gap_m=1,2,4 (repeat for more axes: "
        "their cartesian product)",
    )
    p.add_argument("--backend", choices=["process", "ray"], default="process", help="default: process")
    p.add_argument(
        "--workers",
        type=positive_int,
        default=None,
        help="parallel episodes (default: all cores; with --address: the cluster's)",
    )
    p.add_argument(
        "--address", default=None, help="Ray: an existing cluster ('auto' or HOST:PORT of its head)"
    )
    p.add_argument(
        "--batch-size", type=positive_int, default=1, help="cells of one event per task (default 1)"
    )
    from mpcmerge.sim.commands import add_model_arguments

    add_model_arguments(p)
    p.add_argument(
        "--n-boot", type=positive_int, default=1000, help="bootstrap resamples of the summary (default 1000)"
    )
    p.add_argument("--seed", type=random_seed, default=0, help="bootstrap seed (default 0)")
    p.set_defaults(func=cmd_sweep)
