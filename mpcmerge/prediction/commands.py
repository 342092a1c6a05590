"""The ``mpcmerge predict`` command group (``train``, ``evaluate``); added to the CLI by :func:`add_commands`.

Importing this module imports neither torch nor matplotlib: the handlers import what they need.
Handlers print results to stdout and progress bars (tqdm) to stderr; the library never prints.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path
from typing import Any

from mpcmerge.options import (
    existing_file,
    output_folder,
    positive_float,
    positive_int,
    random_seed,
    require_events,
)

__all__ = ["add_commands", "cmd_evaluate", "cmd_train", "main"]


def _train_config(args: argparse.Namespace) -> Any:
    from mpcmerge.config import load_json_config
    from mpcmerge.prediction.config import PipelineConfig, TransformerConfig

    cfg = load_json_config(args.config, PipelineConfig) if args.config else PipelineConfig()
    if args.seed is not None:
        cfg = dataclasses.replace(cfg, seed=args.seed)
    if args.horizon_s is not None:
        cfg = dataclasses.replace(cfg, windows=dataclasses.replace(cfg.windows, horizon_s=args.horizon_s))
    if args.size == "paper":
        cfg = dataclasses.replace(cfg, transformer=TransformerConfig.paper(decoding=cfg.transformer.decoding))
    if args.threads is not None:
        cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, num_threads=args.threads))
    if args.max_epochs is not None:
        cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, max_epochs=args.max_epochs))
    modes = tuple(args.modes) if args.modes else cfg.decoding_modes
    if (args.compare or args.per_style) and not modes:
        modes = ("direct",)
    cfg = dataclasses.replace(
        cfg,
        decoding_modes=modes,
        per_style=(cfg.per_style or args.per_style) and not args.no_per_style,
        train_lstm=(cfg.train_lstm or args.compare or args.lstm) and not args.no_lstm,
        train_interaction=cfg.train_interaction and not args.no_interaction,
    )
    return cfg


def cmd_train(args: argparse.Namespace) -> int:
    """Handler of ``mpcmerge predict train``."""
    from tqdm import tqdm

    from mpcmerge.prediction.training.pipeline import train_models

    cfg = _train_config(args)
    require_events(
        args.data, 1, "predict train", "to split the vehicles into training, validation and test sets"
    )
    bars: dict[str, Any] = {}

    def progress(stage: str, done: int, total: int, info: dict[str, float]) -> None:
        if stage not in bars:
            for b in bars.values():
                b.close()
            bars.clear()
            bars[stage] = tqdm(total=total, desc=stage, unit="epoch", file=sys.stderr, dynamic_ncols=True)
        bar = bars[stage]
        bar.set_postfix({k: f"{v:.4f}" for k, v in info.items()}, refresh=False)
        bar.update(done - bar.n)

    t0 = time.perf_counter()
    try:
        index = train_models(args.data, args.out, cfg, progress=progress if not args.quiet else None)
    finally:
        for b in bars.values():
            b.close()
    wall = time.perf_counter() - t0
    lines = [f"trained prediction models into {args.out} in {wall:.1f} s:"]
    for name, info in index["models"].items():
        lines.append(
            f"  {name:<32} val {info['val_score_m']:.3f} m  window {info['input_window_s']:g} s  "
            f"epochs {info['best_epoch']}/{info['epochs_run']}  {info['n_parameters']} params  "
            f"{info['train_wall_s']:.1f} s"
        )
    sel = index["selection"]
    if "best_decoding" in sel:
        lines.append(f"  previous transformer's decoding chosen on validation: {sel['best_decoding']}")
    lines.append(f"  default: {index['default']}")
    print("\n".join(lines))
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    """Handler of ``mpcmerge predict evaluate``."""
    from tqdm import tqdm

    from mpcmerge.prediction.evaluation.evaluate import REPORT_ORDER, evaluate_models

    bar: list[Any] = []

    def progress(stage: str, done: int, total: int) -> None:
        if not bar or bar[0].desc != stage:
            if bar:
                bar[0].close()
                bar.clear()
            bar.append(tqdm(total=total, desc=stage, file=sys.stderr, dynamic_ncols=True))
        bar[0].update(done - bar[0].n)

    try:
        metrics = evaluate_models(
            args.data,
            args.model,
            args.out,
            n_bootstrap=args.bootstrap,
            seed=args.seed,
            figures=not args.no_figures,
            progress=progress if not args.quiet else None,
        )
    finally:
        if bar:
            bar[0].close()
    out = Path(args.out)
    keys = [h for h in ("1.0", "3.0", "5.0", "10.0") if h in metrics["rmse_m"]["cv"]]
    lines = [
        f"{metrics['n_test_vehicles']} test vehicles; position RMSE [m] (95 % CI) at "
        + ", ".join(f"{k} s" for k in keys)
    ]
    for name in REPORT_ORDER:
        if name in ("transformer_p_unknown", "oracle") or name not in metrics["rmse_m"]:
            continue
        row, ci = metrics["rmse_m"][name], metrics["ci95_m"][name]
        cells = [
            f"{row[k]:.2f} [{ci[k][0]:.2f}, {ci[k][1]:.2f}]" if k in row and row[k] is not None else "–"
            for k in keys
        ]
        lines.append(f"  {name:<24} " + "  ".join(cells))
    for r in metrics.get("targets_5s", {}).values():
        if isinstance(r, dict):
            what = r.get("metric", "RMSE")
            lines.append(
                f"  5 s target transformer/{r['reference']} ({what}): {r['ratio']} {r['ratio_ci95']} "
                f"(≤ {r['limit']}: {r['met']})"
            )
    lines.append(
        f"wrote {out / 'metrics.json'}, {out / 'metrics.md'}" + ("" if args.no_figures else " and figures")
    )
    print("\n".join(lines))
    return 0


def add_commands(groups: argparse._SubParsersAction) -> None:
    """Add the ``predict`` group (``train``, ``evaluate``) to the CLI's sub-parsers."""
    predict = groups.add_parser("predict", help="train and evaluate the trajectory predictors")
    cmds = predict.add_subparsers(dest="command", required=True)

    train = cmds.add_parser(
        "train",
        help="train the default transformer (interaction-aware, multimodal, calibrated); --compare adds "
        "the previous transformer and the LSTM",
    )
    train.add_argument(
        "--data", required=True, help="data folder (from `mpcmerge data simulate` or `data read`)"
    )
    train.add_argument("--out", required=True, type=output_folder, help="model folder to write")
    train.add_argument(
        "--config", type=existing_file, default=None, help="JSON file of PipelineConfig fields"
    )
    train.add_argument(
        "--seed", type=random_seed, default=None, help="seed of the split and the training (default 0)"
    )
    train.add_argument(
        "--horizon-s", type=positive_float, default=None, help="prediction horizon [s] (default 10)"
    )
    train.add_argument(
        "--size", choices=["small", "paper"], default="small", help="transformer size (default small)"
    )
    train.add_argument(
        "--threads", type=positive_int, default=None, help="torch threads during training (default 1)"
    )
    train.add_argument(
        "--max-epochs", type=positive_int, default=None, help="upper bound on epochs (default 24)"
    )
    train.add_argument(
        "--compare",
        action="store_true",
        help="also train the previous single-trajectory transformer (direct) and the LSTM, for the "
        "comparison of `predict evaluate`",
    )
    train.add_argument(
        "--modes",
        nargs="+",
        choices=["direct", "rollout"],
        default=None,
        help="decoding modes of the previous transformer to train (default none)",
    )
    train.add_argument("--per-style", action="store_true", help="also train per-style previous transformers")
    train.add_argument("--lstm", action="store_true", help="also train the LSTM baseline")
    train.add_argument("--no-per-style", action="store_true", help="skip the per-style transformers")
    train.add_argument("--no-lstm", action="store_true", help="skip the LSTM baseline")
    train.add_argument(
        "--no-interaction",
        action="store_true",
        help="skip the default transformer (then the previous one of --modes becomes the default)",
    )
    train.add_argument("--quiet", action="store_true", help="no progress bars")
    train.set_defaults(func=cmd_train)

    ev = cmds.add_parser("evaluate", help="evaluate every predictor on the held-out test vehicles")
    ev.add_argument("--data", required=True, help="the data folder the models were trained on")
    ev.add_argument("--model", required=True, help="model folder (from `mpcmerge predict train`)")
    ev.add_argument(
        "--out",
        required=True,
        type=output_folder,
        help="folder for metrics.json, metrics.md and the figures",
    )
    ev.add_argument(
        "--bootstrap",
        type=positive_int,
        default=1000,
        help="bootstrap resamples of vehicles (default 1000)",
    )
    ev.add_argument("--seed", type=random_seed, default=0, help="seed of the bootstrap (default 0)")
    ev.add_argument("--no-figures", action="store_true", help="skip the figures")
    ev.add_argument("--quiet", action="store_true", help="no progress bars")
    ev.set_defaults(func=cmd_evaluate)


def main(argv: list[str] | None = None) -> int:
    """Run the ``predict`` group on its own: ``python -m mpcmerge.prediction.commands predict train …``.

    Behaves as ``mpcmerge predict …`` (errors of the library exit with status 2).
    """
    from mpcmerge.exceptions import MpcMergeError

    parser = argparse.ArgumentParser(prog="mpcmerge")
    add_commands(parser.add_subparsers(dest="group", required=True))
    args = parser.parse_args(argv)
    try:
        status: int = args.func(args)
    except (MpcMergeError, OSError) as exc:  # `mpcmerge` (mpcmerge.cli.main) says the same, one line
        print(f"mpcmerge: error: {exc}", file=sys.stderr)
        return 2
    return status


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
