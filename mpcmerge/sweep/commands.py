"""The ``mpcmerge sweep`` command.

It parses its options into a :class:`~mpcmerge.sweep.spec.Sweep` and calls
:func:`~mpcmerge.sweep.run.run_sweep`.
"""

from __future__ import annotations

import argparse
import signal
import sys
from typing import TYPE_CHECKING, Any

from mpcmerge.exceptions import ConfigError
from mpcmerge.sweep.run import run_sweep
from mpcmerge.sweep.spec import Sweep, parse_param
from mpcmerge.sweep.store import PARQUET_FILE, ROWS_FILE, SUMMARY_FILE

if TYPE_CHECKING:
    pass


def cmd_sweep(args: argparse.Namespace) -> int:
    """``mpcmerge sweep``: run (or resume) a grid; print what ran and where the outputs are."""
    from tqdm import tqdm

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
    bar: list[Any] = []

    def update(done: int, total: int) -> None:
        if not bar:
            bar.append(
                tqdm(
                    total=total, initial=done, desc="sweep", unit="cell", file=sys.stderr, dynamic_ncols=True
                )
            )
        bar[0].update(done - bar[0].n)

    def terminate(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt  # a job scheduler's SIGTERM stops the sweep like Ctrl-C

    previous = signal.signal(signal.SIGTERM, terminate)
    try:
        result = run_sweep(
            spec,
            args.out,
            backend=args.backend,
            workers=args.workers,
            address=args.address,
            batch_size=args.batch_size,
            progress=update,
        )
    finally:
        signal.signal(signal.SIGTERM, previous)
        if bar:
            bar[0].close()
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
    p.add_argument("--data", required=True, help="data folder (from `mpcmerge data ...`)")
    p.add_argument("--out", required=True, help="output folder (rows.jsonl, rows.parquet, summary.json)")
    p.add_argument("--planners", nargs="+", choices=PLANNERS, default=list(PLANNERS))
    p.add_argument("--predictors", nargs="+", choices=PREDICTORS, default=["none", "oracle", "cv"])
    p.add_argument("--horizons", nargs="+", type=float, default=[10.0], help="t_p values [s] (default 10)")
    p.add_argument("--events", type=int, default=None, help="run N events, evenly spaced by id (default all)")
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
        type=int,
        default=None,
        help="parallel episodes (default: all cores; with --address: the cluster's)",
    )
    p.add_argument(
        "--address", default=None, help="Ray: an existing cluster ('auto' or HOST:PORT of its head)"
    )
    p.add_argument("--batch-size", type=int, default=1, help="cells of one event per task (default 1)")
    from mpcmerge.sim.commands import add_model_arguments

    add_model_arguments(p)
    p.add_argument(
        "--n-boot", type=int, default=1000, help="bootstrap resamples of the summary (default 1000)"
    )
    p.add_argument("--seed", type=int, default=0, help="bootstrap seed (default 0)")
    p.set_defaults(func=cmd_sweep)
