"""Command-line interface: ``mpcmerge <group> <command>``.

Only this module prints. Long steps show a progress bar on stderr; results go to stdout.
"""

from __future__ import annotations

import argparse
import errno
import logging
import sys
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from mpcmerge.exceptions import ConfigError, DataFormatError, MpcMergeError
from mpcmerge.options import (
    existing_file,
    nonnegative_float,
    nonnegative_int,
    output_file,
    output_folder,
    positive_float,
    positive_int,
    probability,
    random_seed,
    require_events,
)

__all__ = [
    "build_parser",
    "main",
    "nonnegative_float",
    "nonnegative_int",
    "positive_float",
    "positive_int",
    "probability",
    "random_seed",
]


def _progress_bar(desc: str) -> tuple[Callable[[float, float], None], Callable[[], None]]:
    from tqdm import tqdm

    bar: list[Any] = []

    def update(done: float, total: float) -> None:
        if not bar:
            bar.append(tqdm(total=round(total), desc=desc, unit="sim-s", file=sys.stderr, dynamic_ncols=True))
        bar[0].update(round(done) - bar[0].n)

    def close() -> None:
        if bar:
            bar[0].close()

    return update, close


def _print_summary(summary: dict[str, Any]) -> None:
    pops = summary.get("events_by_population", {})
    lines = [
        f"data folder summary ({'reused from cache' if summary.get('cached') else 'built'}):",
        f"  vehicles           {summary['n_vehicles']}",
        f"  merge events       {summary['n_events']}  "
        + "  ".join(f"{k}={v}" for k, v in sorted(pops.items())),
        f"  sampling interval  {summary['dt_s']} s",
        f"  wall time          {summary['wall_s']} s",
    ]
    dist = summary.get("distributions", {})
    if dist:
        lines.append("  medians [p5, p95] by population:")
        for pop, cols in sorted(dist.items()):
            parts = [
                f"{c}={v['median']:.2f} [{v['p5']:.2f}, {v['p95']:.2f}]"
                for c, v in cols.items()
                if c in ("LCD_s", "peak_lat_speed_mps", "G_l_m", "RR_l_mps", "G_f_m", "RR_f_mps")
            ]
            lines.append(f"    {pop:<10} " + "  ".join(parts))
    print("\n".join(lines))


def _cmd_data_simulate(args: argparse.Namespace) -> int:
    import dataclasses

    from mpcmerge.config import load_json_config
    from mpcmerge.data.dataset import simulate_dataset
    from mpcmerge.data.sumo.scenario import ScenarioConfig

    if args.config:
        cfg = load_json_config(args.config, ScenarioConfig)
        if args.network is not None and args.network != cfg.network:
            raise ConfigError(
                f"data simulate: --network {args.network} and the --config file's network "
                f"{cfg.network!r} disagree; give one of them"
            )
    else:
        cfg = ScenarioConfig.preset(args.network or "default")
    overrides = {k: v for k, v in (("seed", args.seed), ("minutes", args.minutes)) if v is not None}
    if overrides:
        cfg = dataclasses.replace(cfg, **overrides)
    update, close = _progress_bar("SUMO")
    try:
        summary = simulate_dataset(args.out, cfg, force=args.force, progress=update)
    finally:
        close()
    _print_summary(summary)
    print(f"wrote {Path(args.out) / 'tracks.parquet'}, events.parquet, summary.json")
    return 0


def _lanelet_roles(items: Sequence[str]) -> dict[int, Any]:
    """``ID=ROLE`` items of ``--lanelet-roles`` as a mapping (a clear error for a malformed item)."""
    from mpcmerge.exceptions import ConfigError
    from mpcmerge.types import LaneRole

    out: dict[int, Any] = {}
    valid = [r.value for r in LaneRole]
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip().lstrip("-").isdigit() or value not in valid:
            raise ConfigError(
                f"--lanelet-roles {item!r}: expected ID=ROLE with an integer id and ROLE one of {valid}"
            )
        out[int(key)] = LaneRole(value)
    return out


_READ_INPUTS = {
    "ngsim": "one NGSIM trajectory file (the portal's CSV or the original text file)",
    "highd": "a highD recording: a folder with one XX_tracks.csv, or the prefix XX of its CSV files",
    "commonroad": "a CommonRoad scenario (*.xml) or a folder of them",
    "sumo-fcd": "one SUMO FCD output file (XML)",
}
"""What ``data read --format F PATH`` expects as PATH."""


def _check_read_input(fmt: str, path: Path) -> None:
    """A clear error when PATH cannot be what the reader of ``fmt`` takes (before reading)."""
    expected = _READ_INPUTS.get(fmt, "")
    if fmt in ("ngsim", "sumo-fcd", "commonroad") and not path.exists():
        raise ConfigError(f"data read --format {fmt}: {path} does not exist; expected {expected}")
    if fmt in ("ngsim", "sumo-fcd") and path.is_dir():
        raise ConfigError(f"data read --format {fmt}: {path} is a folder; expected {expected}")


def _cmd_data_read(args: argparse.Namespace) -> int:
    from mpcmerge.data.dataset import read_to_folder

    path = Path(args.path)
    _check_read_input(args.format, path)
    try:
        summary = read_to_folder(
            args.format,
            path,
            args.out,
            site=args.site,
            accel_lane_ids=args.accel_lanes,
            ramp_lane_ids=args.ramp_lanes,
            lanelet_roles=_lanelet_roles(args.lanelet_roles) if args.lanelet_roles else None,
            reference_lanelets=args.reference_lanelets,
            force=args.force,
        )
    except FileNotFoundError as exc:  # a reader's "no such file" / "no recording here"
        what = str(exc) if exc.filename is None else f"{exc.filename}: {exc.strerror or 'not found'}"
        raise DataFormatError(
            f"data read --format {args.format}: {what}; expected {_READ_INPUTS[args.format]}"
        ) from exc
    print("\n".join(summary["found"]))
    _print_summary(summary)
    return 0


def _cmd_data_figure(args: argparse.Namespace) -> int:
    from mpcmerge.data.dataset import load_dataset
    from mpcmerge.data.figures import plot_event

    require_events(args.data, 1, "data figure", "to plot one")
    ds = load_dataset(args.data)
    events = ds.merge_events()
    out = plot_event(events, args.out, event_id=args.event_id)
    print(f"wrote {out}")
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from mpcmerge.demo import DemoConfig, run_demo

    cfg = DemoConfig(
        out=args.out,
        plan_events=None if args.events == 0 else args.events,
        workers=args.workers,
        force=args.force,
        cosim_minutes=None if args.cosim_minutes == 0 else args.cosim_minutes,
    )
    run_demo(cfg)
    return 0


def _cmd_style_evaluate(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from mpcmerge.style.evaluate import StyleEvalConfig, evaluate_style_folder

    cfg = StyleEvalConfig(
        n_repeats=args.repeats, max_time_s=args.max_time_s, random_state=args.seed, C=args.C
    )
    bars: list[Any] = []  # made at the first split, so that an early error stays one line

    def update(done: int, total: int) -> None:
        if not bars:
            bars.append(
                tqdm(total=total, desc="style splits", unit="split", file=sys.stderr, dynamic_ncols=True)
            )
        bars[0].total = total
        bars[0].update(done - bars[0].n)

    try:
        evaluation, written = evaluate_style_folder(args.data, args.out, cfg, progress=update)
    finally:
        if bars:
            bars[0].close()
    m = evaluation.metrics
    cl = m["clustering"]

    def fmt(x: float | None) -> str:
        return "n/a" if x is None else f"{x:.3f}"

    lines = [
        f"style evaluation of {m['n_events']} events from {args.data} (dt = {m['dt_s']} s):",
        "  clusters        sizes (aggr/normal)   ARI vs truth  purity",
    ]
    for name in ("paper", "better"):
        c = cl[name]
        sizes = f"{c['cluster_sizes']['aggressive']}/{c['cluster_sizes']['normal']}"
        lines.append(
            f"    {name:<6} {sizes:>10}  {fmt(c['ari_vs_truth']):>12}  {fmt(c['purity_vs_truth']):>6}"
            f"   {'+'.join(c['features'])}"
        )
    lines.append("  early prediction   t [s]  accuracy [95% CI]      balanced  AUC    labels")
    for key, per_target in m["at_times"].items():
        for target, e in per_target.items():
            ci = e["ci95"] or [float("nan")] * 2
            lines.append(
                f"    at {key:>5} s step {e['step']:>3} {e['t_s']:.3f}  {fmt(e['accuracy'])} "
                f"[{ci[0]:.3f}, {ci[1]:.3f}]  {fmt(e['balanced_accuracy'])}    {fmt(e['auc'])}  {target}"
            )
    for target, cur in m["classifier"].items():
        b = cur["best_step"]
        lines.append(
            f"  best step vs {target}: {b['step']} ({b['t_s']:.3f} s) accuracy {fmt(b['accuracy'])}, "
            f"majority baseline {fmt(cur['majority_baseline'])}"
        )
    print("\n".join(lines))
    print(f"wrote {written['metrics']} and {', '.join(p.name for k, p in written.items() if k != 'metrics')}")
    return 0


def _add_style_commands(groups: Any) -> None:
    """The ``style`` group: driving-style clustering and early prediction."""
    style = groups.add_parser("style", help="driving-style clusters and early style prediction")
    style_cmds = style.add_subparsers(dest="command", required=True)
    ev = style_cmds.add_parser(
        "evaluate", help="cluster the merge events, evaluate early prediction, write metrics and figures"
    )
    ev.add_argument("--data", required=True, help="data folder (mpcmerge data simulate / read)")
    ev.add_argument(
        "--out", required=True, type=output_folder, help="folder for metrics.json, figures and fitted models"
    )
    ev.add_argument("--repeats", type=int, default=30, help="grouped 80/20 splits (default 30, at least 20)")
    ev.add_argument(
        "--max-time-s", type=positive_float, default=2.0, help="last time after A evaluated (default 2.0)"
    )
    ev.add_argument(
        "--seed", type=random_seed, default=0, help="seed of K-means and of the splits (default 0)"
    )
    ev.add_argument(
        "--C", type=positive_float, default=1.0, help="inverse L2 strength of the logistic regressions"
    )
    ev.set_defaults(func=_cmd_style_evaluate)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``mpcmerge`` command."""
    parser = argparse.ArgumentParser(prog="mpcmerge", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress details to stderr")
    groups = parser.add_subparsers(dest="group", required=True)

    data = groups.add_parser("data", help="simulate or read trajectories and extract merge events")
    data_cmds = data.add_subparsers(dest="command", required=True)
    sim = data_cmds.add_parser("simulate", help="simulate the SUMO on-ramp scenario into a data folder")
    sim.add_argument(
        "--out", required=True, type=output_folder, help="data folder to write (tracks, events, summary)"
    )
    sim.add_argument("--seed", type=random_seed, default=None, help="random seed (default 42)")
    sim.add_argument("--minutes", type=positive_float, default=None, help="simulated minutes (default 22)")
    sim.add_argument(
        "--network",
        choices=("default", "taper"),
        default=None,
        help="the SUMO network: default (22 m/s, a long parallel ramp) or taper (33 m/s, a ramp at an "
        "angle, a short acceleration lane and a taper); default: default",
    )
    sim.add_argument("--config", type=existing_file, default=None, help="JSON file of ScenarioConfig fields")
    sim.add_argument("--force", action="store_true", help="rebuild even if the folder is up to date")
    sim.set_defaults(func=_cmd_data_simulate)

    read = data_cmds.add_parser("read", help="read a real data set (NGSIM, highD, CommonRoad, SUMO FCD)")
    from mpcmerge.data.dataset import READ_FORMATS

    read.add_argument("--format", required=True, choices=list(READ_FORMATS))
    read.add_argument("--out", required=True, type=output_folder, help="data folder to write")
    read.add_argument(
        "--site", default=None, choices=["us101", "i80"], help="NGSIM site (default: from the file)"
    )
    read.add_argument(
        "--accel-lanes",
        type=int,
        nargs="*",
        default=None,
        metavar="ID",
        help="highD lane ids of acceleration lanes (default: found from the lane markings and the "
        "vehicles' moves; give the option without ids for none)",
    )
    read.add_argument(
        "--ramp-lanes", type=int, nargs="*", default=[], metavar="ID", help="highD lane ids of ramp lanes"
    )
    read.add_argument(
        "--lanelet-roles",
        nargs="*",
        default=[],
        metavar="ID=ROLE",
        help="CommonRoad: lanelet roles over the ones found in the lanelet network "
        "(ROLE: mainline, acceleration or ramp), e.g. 26=acceleration 41=ramp",
    )
    read.add_argument(
        "--reference-lanelets",
        type=int,
        nargs="*",
        default=None,
        metavar="ID",
        help="CommonRoad: lanelets, in driving order, whose centre lines form the reference of s and d "
        "(default: the rightmost through lanelets found; the option without ids: the x-axis)",
    )
    read.add_argument("--force", action="store_true", help="rebuild even if the folder is up to date")
    read.add_argument(
        "path",
        help="input file, recording folder, or (CommonRoad) a folder of scenarios; after a list option "
        "(--accel-lanes, --lanelet-roles, ...) write -- before it",
    )
    read.set_defaults(func=_cmd_data_read)

    fig = data_cmds.add_parser("figure", help="plot one merge event (lateral position with A, LCP, B)")
    fig.add_argument("--data", required=True, help="data folder")
    fig.add_argument("--out", required=True, type=output_file, help="PNG file to write")
    fig.add_argument("--event-id", type=int, default=None, help="event to plot (default: a typical one)")
    fig.set_defaults(func=_cmd_data_figure)

    _add_style_commands(groups)
    from mpcmerge.prediction.commands import add_commands as add_predict_commands
    from mpcmerge.sim.commands import add_commands as add_plan_commands
    from mpcmerge.sim.commands import add_cosim_command
    from mpcmerge.sweep import add_commands as add_sweep_commands

    add_predict_commands(groups)
    add_plan_commands(groups)
    add_cosim_command(groups)
    add_sweep_commands(groups)

    demo = groups.add_parser("demo", help="the main job on the embedded SUMO default")
    demo.add_argument(
        "--out", type=output_folder, default="runs/demo", help="output folder (default runs/demo)"
    )
    demo.add_argument(
        "--events",
        type=nonnegative_int,
        default=60,
        help="closed-loop events, evenly spaced by id (default 60; 0: all)",
    )
    demo.add_argument("--workers", type=positive_int, default=2, help="closed-loop processes (default 2)")
    demo.add_argument(
        "--cosim-minutes",
        type=nonnegative_float,
        default=5.0,
        help="simulated minutes of each co-simulation cell (default 5, warm-up included; 0: skip)",
    )
    demo.add_argument("--force", action="store_true", help="redo every stage, ignoring the cache")
    demo.set_defaults(func=_cmd_demo)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``mpcmerge`` command; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s"
    )
    try:
        status: int = args.func(args)
    except MpcMergeError as exc:
        _error(str(exc), args)
        return 2
    except KeyboardInterrupt:
        print(
            "mpcmerge: interrupted; outputs of the interrupted step were not marked complete", file=sys.stderr
        )
        return 130
    except BrokenPipeError:  # stdout closed early (`mpcmerge ... | head`): nothing left to say
        import contextlib
        import os

        with contextlib.suppress(OSError, ValueError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error at exit
        return 1
    except OSError as exc:  # a file the command could not read or write (permissions, disk full, ...)
        _error(_os_error_message(exc, getattr(args, "out", None)), args)
        return 2
    except Exception as exc:  # a bug: still one line (the traceback with -v)
        _error(
            f"unexpected {type(exc).__name__}: {exc} (a bug of mpcmerge; rerun with -v for the traceback)",
            args,
        )
        return 1
    return status


def _error(message: str, args: argparse.Namespace) -> None:
    """Print ``mpcmerge: error: MESSAGE`` on one line of stderr (with -v, the traceback first)."""
    if args.verbose:
        traceback.print_exc(file=sys.stderr)
    one_line = "; ".join(part.strip() for part in message.splitlines() if part.strip())
    print(f"mpcmerge: error: {one_line}", file=sys.stderr)


_OS_HINTS = {
    errno.ENOSPC: "free some space or write to another --out",
    errno.EDQUOT: "free some space or write to another --out",
    errno.EACCES: "check its permissions or write to another --out",
    errno.EPERM: "check its permissions or write to another --out",
    errno.EROFS: "the file system is read-only; write to another --out",
}


def _os_error_message(exc: OSError, out: Any) -> str:
    """An OSError as one line that names the path: its own, else the command's ``--out``."""
    reason = exc.strerror or str(exc)
    if exc.filename is not None:
        where = str(exc.filename) + (f" -> {exc.filename2}" if exc.filename2 is not None else "")
        text = f"{where}: {reason}"
    elif exc.errno in _OS_HINTS and out is not None:
        text = f"writing {out}: {reason}"
    else:
        text = str(exc) or type(exc).__name__
    hint = _OS_HINTS.get(exc.errno) if exc.errno is not None else None
    return f"{text} ({hint})" if hint else text


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
