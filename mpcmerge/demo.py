"""The main job (``mpcmerge demo`` / ``make demo``): every stage on the embedded SUMO default, one report.

Stages, each into its own folder under ``--out`` (default ``runs/demo``):

1. ``data``: simulate the SUMO on-ramp scenario, extract the merge events (cached by the data
   stage itself);
2. ``style``: K-means clusters and the early style classifier (``mpcmerge style evaluate``);
3. ``models``: the default transformer (interaction-aware, multimodal, with conformal margins
   and the calibrated merge probability; at most :attr:`DemoConfig.max_epochs` epochs on at most
   :attr:`DemoConfig.max_train_windows` windows per epoch) and the kinematic baselines
   (``mpcmerge predict train``);
4. ``prediction``: the predictors on held-out vehicles (``mpcmerge predict evaluate``);
5. ``planning``: the closed loop, rule, MPC and IDM planners × no prediction, the oracle and the
   transformer (fed the online style estimate), on :attr:`DemoConfig.plan_events` events evenly
   spaced by id, with the Scenario figures (``mpcmerge plan evaluate``; the two-body replay);
6. ``traffic``: the same planners and predictors (and constant velocity) in recorded traffic, the
   ADS in the recorded follower's seat and every other recorded vehicle within 150 m replayed, with
   the ``human`` row (that seat's own drive), on :attr:`DemoConfig.traffic_events` events
   (``mpcmerge plan evaluate --traffic recorded --planners rule mpc idm human``);
7. ``cosim``: the ADS inside SUMO among reactive drivers, :attr:`DemoConfig.cosim_minutes`
   simulated minutes per cell, SUMO's own driver and the rule and MPC planners with no
   prediction, constant velocity and the demo transformer (``mpcmerge cosim``);
8. ``report.md`` and ``report.html``: the tables and figures of all stages.

A stage is skipped when its folder holds a ``demo_stage.json`` for the same key: the hash of its
configuration and of the keys of the stages it reads. The file is written last, after every output
of the stage, and removed before a stage runs again, so an interrupted stage is redone, never
taken for complete. The full grids (all events, every horizon of Table 3, the LSTM baseline) are
the stage commands themselves; see ``docs/planning.md`` and ``docs/prediction.md``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mpcmerge import __version__
from mpcmerge.data.io import atomic_open, cache_key, file_sha256, write_json
from mpcmerge.exceptions import ConfigError

__all__ = ["STAGES", "DemoConfig", "cosim_table", "run_demo", "traffic_table"]

STAGES = ("data", "style", "models", "prediction", "planning", "traffic", "cosim")
"""The demo's stages, in order (the report is always rebuilt)."""
STAGE_FILE = "demo_stage.json"


@dataclass(frozen=True, kw_only=True)
class DemoConfig:
    """What the demo runs (the defaults take about 20–25 minutes on two free cores)."""

    out: str = "runs/demo"
    """Output folder."""
    style_repeats: int = 30
    """Grouped train/test splits of the style classifier's evaluation."""
    max_epochs: int = 10
    """Epochs of the demo transformer (the full default trains up to 24)."""
    max_train_windows: int | None = 6000
    """Training windows per epoch of the demo transformer (a fresh seeded sample each epoch)."""
    plan_events: int | None = 60
    """Events of the closed loop (evenly spaced by id; ``None``: all)."""
    plan_horizon_s: float = 10.0
    """t_p of the closed loop [s]."""
    traffic_events: int | None = 20
    """Events of the recorded-traffic closed loop (evenly spaced by id; ``None``: all)."""
    workers: int = 2
    """Processes of the closed loop."""
    seed: int = 0
    """Seed of the split, the training and the bootstraps."""
    force: bool = False
    """Redo every stage."""
    sim_minutes: float | None = None
    """Simulated minutes of the SUMO scenario (``None``: the embedded default's 22)."""
    cosim_minutes: float | None = 5.0
    """Simulated minutes of each co-simulation cell, warm-up of 2 minutes included (``None``:
    no co-simulation stage)."""

    def __post_init__(self) -> None:
        """Check every value before a stage starts (a bad one would fail minutes into the run)."""
        if not isinstance(self.out, str | Path) or not str(self.out):
            raise ConfigError(f"DemoConfig.out must be a folder path, got {self.out!r}")
        for name, least in (("style_repeats", 20), ("max_epochs", 1), ("workers", 1), ("seed", 0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < least:
                raise ConfigError(f"DemoConfig.{name} must be an integer >= {least}, got {v!r}")
        for name in ("max_train_windows", "plan_events", "traffic_events"):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
                raise ConfigError(f"DemoConfig.{name} must be None (all) or an integer >= 1, got {v!r}")
        h = self.plan_horizon_s
        if isinstance(h, bool) or not isinstance(h, int | float) or not math.isfinite(h) or h < 0:
            raise ConfigError(f"DemoConfig.plan_horizon_s must be a finite number >= 0, got {h!r}")
        if self.sim_minutes is not None:
            from mpcmerge.data.sumo.scenario import ScenarioConfig

            ScenarioConfig(minutes=self.sim_minutes)  # its own check names the field and the range
        if self.cosim_minutes is not None:
            from mpcmerge.sim.cosim import CosimConfig

            try:
                CosimConfig(minutes=self.cosim_minutes)
            except ConfigError as exc:
                raise ConfigError(
                    f"DemoConfig.cosim_minutes={self.cosim_minutes!r} (--cosim-minutes; 0 skips the "
                    f"co-simulation): {exc}"
                ) from exc


def _stage_key(folder: Path) -> str | None:
    """The key a completed stage recorded (``None``: not complete, or its files changed)."""
    path = folder / STAGE_FILE
    if not path.exists():
        return None
    try:
        info = json.loads(path.read_text())
        files = info["files"]
        key = str(info["key"])
    except (json.JSONDecodeError, KeyError, TypeError):
        return None  # a damaged record: redo the stage
    for name, digest in files.items():
        p = folder / name
        if not p.is_file() or file_sha256(p) != digest:
            return None
    return key


def _mark_done(folder: Path, key: str, wall_s: float) -> None:
    outputs = sorted(
        p for p in folder.rglob("*") if p.is_file() and p.name != STAGE_FILE and not p.name.startswith(".")
    )
    record = {
        "key": key,
        "mpcmerge_version": __version__,
        "wall_s": round(wall_s, 1),
        "files": {str(p.relative_to(folder)): file_sha256(p) for p in outputs},
    }
    write_json(record, folder / STAGE_FILE)


def _run_stage(
    name: str, folder: Path, key: str, force: bool, work: Callable[[], None], walls: dict[str, Any]
) -> None:
    if not force and _stage_key(folder) == key:
        built = json.loads((folder / STAGE_FILE).read_text()).get("wall_s")
        print(f"[{name}] reused from {folder} (inputs unchanged; built in {built} s)", flush=True)
        walls[name] = f"cached (built in {built} s)"
        return
    (folder / STAGE_FILE).unlink(missing_ok=True)
    print(f"[{name}] running into {folder}", flush=True)
    t0 = time.perf_counter()
    work()
    wall = time.perf_counter() - t0
    _mark_done(folder, key, wall)
    walls[name] = round(wall, 1)
    print(f"[{name}] done in {wall:.1f} s", flush=True)


def _progress(desc: str, unit: str) -> tuple[Callable[..., None], Callable[[], None]]:
    from tqdm import tqdm

    bar: list[Any] = []

    def update(done: float, total: float, *_: Any) -> None:
        if not bar:
            bar.append(tqdm(total=round(total), desc=desc, unit=unit, file=sys.stderr, dynamic_ncols=True))
        bar[0].update(round(done) - bar[0].n)

    def close() -> None:
        if bar:
            bar[0].close()

    return update, close


def run_demo(cfg: DemoConfig) -> dict[str, Any]:
    """Run (or reuse) every stage and write ``report.md`` and ``report.html``; return the summary."""
    from mpcmerge.data.dataset import simulate_dataset
    from mpcmerge.data.io import read_manifest
    from mpcmerge.prediction.config import PipelineConfig

    t_start = time.perf_counter()
    out = Path(cfg.out)
    folders = {name: out / name for name in STAGES}
    walls: dict[str, Any] = {}

    # 1. data (its own cache: the same scenario and thresholds reuse the folder)
    print(f"[data] the embedded SUMO on-ramp scenario into {folders['data']}", flush=True)
    t0 = time.perf_counter()
    from mpcmerge.data.sumo.scenario import ScenarioConfig

    scenario = ScenarioConfig() if cfg.sim_minutes is None else ScenarioConfig(minutes=cfg.sim_minutes)
    update, close = _progress("SUMO", "sim-s")
    try:
        data_summary = simulate_dataset(folders["data"], scenario, force=cfg.force, progress=update)
    finally:
        close()
    walls["data"] = (
        f"cached (built in {data_summary.get('wall_s')} s)"
        if data_summary.get("cached")
        else round(time.perf_counter() - t0, 1)
    )
    manifest = read_manifest(folders["data"], verify=False)
    data_key = str(manifest["key"]) if manifest else cache_key(data_summary)

    # 2. style
    style_key = cache_key("style", data_key, {"repeats": cfg.style_repeats, "seed": cfg.seed})

    def style() -> None:
        from mpcmerge.style.evaluate import StyleEvalConfig, evaluate_style_folder

        config = StyleEvalConfig(n_repeats=cfg.style_repeats, max_time_s=2.0, random_state=cfg.seed)
        update, close = _progress("style splits", "split")
        try:
            evaluate_style_folder(folders["data"], folders["style"], config, progress=update)
        finally:
            close()

    _run_stage("style", folders["style"], style_key, cfg.force, style, walls)

    # 3. a small transformer
    base = PipelineConfig()
    pipeline = dataclasses.replace(
        base,
        seed=cfg.seed,
        decoding_modes=(),
        per_style=False,
        train_lstm=False,
        train=dataclasses.replace(
            base.train, max_epochs=cfg.max_epochs, max_train_windows=cfg.max_train_windows
        ),
    )
    models_key = cache_key("models", data_key, pipeline.to_dict())

    def models() -> None:
        from mpcmerge.prediction.training.pipeline import train_models

        update, close = _progress("transformer", "epoch")
        try:
            train_models(
                folders["data"], folders["models"], pipeline, progress=lambda s, d, t, i: update(d, t)
            )
        finally:
            close()

    _run_stage("models", folders["models"], models_key, cfg.force, models, walls)

    # 4. prediction evaluation
    pred_key = cache_key("prediction", models_key, {"seed": cfg.seed})

    def prediction() -> None:
        from mpcmerge.prediction.evaluation.evaluate import evaluate_models

        evaluate_models(folders["data"], folders["models"], folders["prediction"], seed=cfg.seed)

    _run_stage("prediction", folders["prediction"], pred_key, cfg.force, prediction, walls)

    # 5. closed loop (the two-body replay), 6. the closed loop in recorded traffic
    from mpcmerge.sim.outputs import GridSpec, evaluate_to_folder

    common = GridSpec(
        model=str(folders["models"]),
        style_model=str(folders["style"] / "classifier_clusters.json"),
        workers=cfg.workers,
        seed=cfg.seed,
        planners=("rule", "mpc", "idm"),
        horizons_s=(float(cfg.plan_horizon_s),),
    )
    grids = {
        "planning": dataclasses.replace(
            common, events=cfg.plan_events, predictors=("none", "oracle", "transformer")
        ),
        "traffic": dataclasses.replace(
            common,
            events=cfg.traffic_events,
            traffic="recorded",
            planners=(*common.planners, "human"),
            predictors=("none", "cv", "oracle", "transformer"),
        ),
    }
    for name, spec in grids.items():
        settings = {k: v for k, v in spec.settings().items() if k not in ("model", "style_model")}
        key = cache_key(name, data_key, models_key, style_key, settings)

        def grid(name: str = name, spec: GridSpec = spec) -> None:
            update, close = _progress(f"closed loop ({spec.traffic} traffic)", "episode")
            try:
                evaluate_to_folder(folders["data"], folders[name], spec, progress=update)
            finally:
                close()

        _run_stage(name, folders[name], key, cfg.force, grid, walls)

    # 7. the ADS inside SUMO
    if cfg.cosim_minutes is not None:
        from mpcmerge.sim.cosim import CosimConfig
        from mpcmerge.sim.cosim_outputs import cosim_to_folder

        cosim_cfg = CosimConfig(minutes=cfg.cosim_minutes)
        cosim_key = cache_key("cosim", models_key, style_key, dataclasses.asdict(cosim_cfg))

        def cosim() -> None:
            update, close = _progress("co-simulation (simulated seconds, all cells)", "s")
            try:
                cosim_to_folder(
                    folders["cosim"],
                    cosim_cfg,
                    model=str(folders["models"]),
                    style_model=str(folders["style"] / "classifier_clusters.json"),
                    workers=cfg.workers,
                    progress=update,
                )
            finally:
                close()

        _run_stage("cosim", folders["cosim"], cosim_key, cfg.force, cosim, walls)

    # 8. the report
    walls["total"] = round(time.perf_counter() - t_start, 1)
    text = report_markdown(out, data_summary, walls)
    with atomic_open(out / "report.md", "w") as fh:
        fh.write(text)
    write_html(text, out / "report.html", title="mpcmerge demo report")
    summary = _summary_lines(out, data_summary)
    print(
        "\n".join(["", "mpcmerge demo summary:", *summary, f"report: {out / 'report.md'} (and report.html)"])
    )
    print(f"stage wall times [s]: {walls}")
    return {"walls": walls, "summary": summary}


# ------------------------------------------------------------------------------------------- report


def _load(path: Path) -> dict[str, Any]:
    result: dict[str, Any] = json.loads(path.read_text())
    return result


def _ratio(x: float | None) -> str:
    """A progress ratio, or "–" where there is no human to compare with."""
    return "–" if x is None or not math.isfinite(x) else f"{x:.3f}"


def _f(x: Any, digits: int = 2) -> str:
    if x is None:
        return "∞"
    if isinstance(x, float) and not math.isfinite(x):
        return "∞" if x > 0 else "–"
    return f"{x:.{digits}f}" if isinstance(x, int | float) else str(x)


def _summary_lines(out: Path, data_summary: dict[str, Any]) -> list[str]:
    lines = []
    pops = data_summary.get("events_by_population", {})
    lines.append(
        f"  data: {data_summary['n_events']} merge events ("
        + ", ".join(f"{k} {v}" for k, v in sorted(pops.items()))
        + f") from {data_summary['n_vehicles']} vehicles"
    )
    style = _load(out / "style" / "metrics.json")
    better = style.get("clustering", {}).get("better", {})
    if "ari_vs_truth" in better:
        lines.append(f"  style: K-means ARI vs the driver populations {better['ari_vs_truth']:.3f}")
    at1 = style.get("at_times", {}).get("1.00", {}).get("truth", {})
    if "balanced_accuracy" in at1:
        lines.append(
            f"  style: early prediction balanced accuracy 1 s after A {at1['balanced_accuracy']:.3f}"
        )
    pred = _load(out / "prediction" / "metrics.json")
    rmse = pred["rmse_m"]
    if "5.0" in rmse.get("transformer", {}):
        lines.append(
            f"  prediction: position RMSE at 5 s transformer {rmse['transformer']['5.0']:.2f} m, "
            f"constant velocity {rmse['cv']['5.0']:.2f} m ({pred['n_test_vehicles']} held-out vehicles)"
        )
    plan = _load(out / "planning" / "metrics.json")
    for run in plan["runs"]:
        lines.append(
            f"  planning {run['planner']}+{run['predictor']}: {run['n_episodes']} episodes, "
            f"{run['collisions']} collisions, {run['fallbacks']} fallbacks, "
            f"TET {run['tet_s']['mean']:.2f} s, max decel p95 {run['max_decel_mps2']['p95']:.2f} m/s²"
        )
    traffic = out / "traffic" / "metrics.json"
    if traffic.exists():
        for run in _load(traffic)["runs"]:
            lines.append(
                f"  recorded traffic {run['planner']}+{run['predictor']}: {run['n_episodes']} episodes, "
                f"{run['collisions_at_fault']} at fault, {run['collisions_not_at_fault']} not at fault, "
                f"{run['n_vehicles_seen']:.1f} vehicles seen per episode"
            )
    cosim = out / "cosim" / "metrics.json"
    if cosim.exists():
        for run in _load(cosim)["runs"]:
            lines.append(
                f"  inside SUMO {run['planner']}+{run['predictor']}: {run['n_encounters']} encounters "
                f"({run['n_encounters_with_merge']} with a merge), {run['collisions_at_fault']} at fault, "
                f"{run['collisions'] - run['collisions_at_fault']} not at fault"
            )
    return lines


def report_markdown(out: Path, data_summary: dict[str, Any], walls: dict[str, Any]) -> str:
    """The demo report (Markdown; figures linked relative to ``out``)."""
    style = _load(out / "style" / "metrics.json")
    pred = _load(out / "prediction" / "metrics.json")
    plan = _load(out / "planning" / "metrics.json")
    lines = [
        "# mpcmerge demo report",
        "",
        f"mpcmerge {__version__}; stage wall times [s]: "
        + ", ".join(f"{k} {v}" for k, v in walls.items())
        + ". Everything below was computed by this run.",
        "",
        "## Data: the embedded SUMO on-ramp scenario",
        "",
        "| vehicles | merge events | by population | sampling interval [s] |",
        "|---|---|---|---|",
        f"| {data_summary['n_vehicles']} | {data_summary['n_events']} | "
        + ", ".join(f"{k} {v}" for k, v in sorted(data_summary.get("events_by_population", {}).items()))
        + f" | {data_summary['dt_s']} |",
        "",
        "## Driving style",
        "",
    ]
    clustering = style.get("clustering", {})
    lines += ["| K-means features | ARI vs populations | purity | cluster sizes |", "|---|---|---|---|"]
    for name in ("paper", "better"):
        block = clustering.get(name)
        if isinstance(block, dict):
            sizes = ", ".join(f"{k} {v}" for k, v in sorted(block.get("cluster_sizes", {}).items()))
            lines.append(
                f"| {name}: {', '.join(block.get('features', []))} | {_f(block.get('ari_vs_truth'), 3)} "
                f"| {_f(block.get('purity_vs_truth'), 3)} | {sizes} |"
            )
    lines += [
        "",
        "Early style prediction (logistic regression on the change rate of lateral deviation), "
        "balanced accuracy against the populations (95 % interval over splits):",
        "",
        "| time after A [s] | balanced accuracy |",
        "|---|---|",
    ]
    for t, block in sorted(style.get("at_times", {}).items(), key=lambda kv: float(kv[0])):
        truth = block.get("truth")
        if isinstance(truth, dict):
            ci = truth.get("balanced_accuracy_ci95", [None, None])
            lines.append(f"| {t} | {_f(truth['balanced_accuracy'], 3)} [{_f(ci[0], 3)}, {_f(ci[1], 3)}] |")
    lines += ["", "![clusters](style/clusters.png)", "", "![accuracy](style/accuracy_vs_time.png)", ""]
    lines += [
        "## Trajectory prediction (held-out vehicles)",
        "",
        f"{pred['n_test_vehicles']} test vehicles; position RMSE [m] by horizon (95 % CI).",
        "",
    ]
    hs = [h for h in ("1.0", "3.0", "5.0", "10.0") if h in pred["rmse_m"].get("cv", {})]
    lines += ["| predictor | " + " | ".join(f"{h} s" for h in hs) + " |", "|---" * (len(hs) + 1) + "|"]
    for name in ("transformer", "cv", "ca", "no_motion"):
        if name not in pred["rmse_m"]:
            continue
        row, ci = pred["rmse_m"][name], pred["ci95_m"][name]
        cells = [f"{_f(row.get(h))} [{_f(ci[h][0])}, {_f(ci[h][1])}]" if h in row else "–" for h in hs]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += [""]
    for fig in pred.get("figures", []):
        lines += [f"![{Path(fig).stem}](prediction/{Path(fig).name})", ""]
    lines += [
        "## Closed loop (rule, MPC and IDM planners)",
        "",
        f"{plan['config']['n_events_run']} events, t_p = {plan['config']['horizons_s']} s. "
        "min TTC: `∞` means the ADS never closed on the HDV in its lane.",
        "",
        "| planner + predictor | episodes | collisions | fallbacks | min TTC p10 / median [s] | TET mean [s] "
        "| max decel p95 [m/s²] | RMS jerk mean [m/s³] | solve median / p99 [ms] |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in plan["runs"]:
        lines.append(
            f"| {r['planner']} + {r['predictor']} | {r['n_episodes']} | {r['collisions']} | {r['fallbacks']} "
            f"| {_f(r['min_ttc_s']['p10'])} / {_f(r['min_ttc_s']['median'])} | {_f(r['tet_s']['mean'], 3)} "
            f"| {_f(r['max_decel_mps2']['p95'])} | {_f(r['rms_jerk_mps3']['mean'])} "
            f"| {_f(r['solve_ms']['median'], 3)} / {_f(r['solve_ms']['p99'], 1)} |"
        )
    table3 = out / "planning" / "table3.md"
    if table3.exists():
        lines += ["", "### Table 3 cells of this run", "", table3.read_text().strip()]
    for pop in ("aggressive", "normal"):
        fig = out / "planning" / f"planning_scenario_{pop}.png"
        if fig.exists():
            lines += ["", f"![{pop} HDV: RTA vs AIA](planning/{fig.name})"]
    traffic = out / "traffic" / "metrics.json"
    if traffic.exists():
        lines += ["", *traffic_table(_load(traffic))]
    cosim = out / "cosim" / "metrics.json"
    if cosim.exists():
        lines += ["", *cosim_table(_load(cosim))]
        for fig in ("min_ttc", "speed_profiles"):
            if (out / "cosim" / "figures" / f"{fig}.png").exists():
                lines += ["", f"![{fig}](cosim/figures/{fig}.png)"]
    lines += ["", "Full grids and the paper's tables beside ours: docs/planning.md, docs/prediction.md.", ""]
    return "\n".join(lines)


def traffic_table(metrics: dict[str, Any]) -> list[str]:
    """The recorded-traffic section of the report: one row per planner + predictor."""
    cfg = metrics["config"]
    lines = [
        "## Closed loop in recorded traffic",
        "",
        f"{cfg['n_events_run']} events, t_p = {cfg['horizons_s']} s; the ADS takes the seat of the "
        f"recorded {cfg.get('seat', 'follower')} of each merge, from its recorded state, and every other "
        f"recorded vehicle within {cfg['sensor_range_m']:.0f} m replays its record"
        + (
            " (a vehicle in the ADS's lane that its record would bring closer to the vehicle ahead than "
            "it came in the recording brakes instead: reactive followers); "
            if cfg.get("followers", "replay") == "reactive"
            else " (non-reactive); "
        )
        + "`human` is that seat's own recorded drive, scored by the same code, and *progress* the "
        "distance covered relative to it. At fault: the ADS ran into a vehicle ahead in its lane; not "
        "at fault: a vehicle ran into it (a follower; *while braking*: within a second of the ADS "
        "braking harder than 1 m/s²) or cut in beside it (replayed mergers do not wait for the ADS).",
        "",
        "| planner + predictor | episodes | at fault | not at fault (rear-end / while braking) "
        "| vehicles seen | min TTC p10 / median [s] | rear TTC p10 [s] | TET mean [s] "
        "| max decel p95 [m/s²] | RMS jerk [m/s³] | progress vs human | fallbacks |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in metrics["runs"]:
        progress = (r.get("progress_ratio") or {}).get("total")
        lines.append(
            f"| {r['planner']} + {r['predictor']} | {r['n_episodes']} | {r['collisions_at_fault']} "
            f"| {r['collisions_not_at_fault']} ({r['collisions_rear_end']} / "
            f"{r['collisions_rear_end_braking']}) | {_f(r['n_vehicles_seen'], 1)} "
            f"| {_f(r['min_ttc_s']['p10'])} / {_f(r['min_ttc_s']['median'])} | {_f(r['rear_ttc_s']['p10'])} "
            f"| {_f(r['tet_s']['mean'], 3)} | {_f(r['max_decel_mps2']['p95'])} "
            f"| {_f(r['rms_jerk_mps3']['mean'])} | {_ratio(progress)} | {r['fallbacks']} |"
        )
    return lines


def cosim_table(metrics: dict[str, Any]) -> list[str]:
    """The co-simulation section of the report: one row per planner + predictor."""
    cfg = metrics["config"]
    lines = [
        "## Closed loop inside SUMO (reactive traffic)",
        "",
        f"Seed {metrics['seed']}, {metrics['minutes']:g} simulated minutes per cell, an ADS every "
        f"{cfg['ads_every_s']:g} s after a {cfg['warmup_s']:g} s warm-up; SUMO's drivers react to the "
        "ADS. `sumo` is SUMO's own driver in the same seats, the paired baseline (as `human` in "
        "recorded traffic); *progress*: the median over encounters of the ADS's pace (distance over "
        "time) relative to SUMO's driver in the same seat. An encounter is one ADS's passage of "
        "the merge; *with a merge*: a ramp vehicle entered the target lane within "
        f"{cfg['merge_radius_m']:g} m of it. At fault: the ADS ran into the vehicle ahead.",
        "",
        "| planner + predictor | encounters (with a merge) | collisions (at fault) "
        "| min TTC p10 / median [s] | TET mean [s] | max decel p95 [m/s²] | RMS jerk mean [m/s³] "
        "| progress vs sumo | merges ahead | step median / p99 [ms] |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in metrics["runs"]:
        ttc, step = r["min_ttc_s"], r["step_ms"]
        steps = "–" if step["median"] is None else f"{_f(step['median'], 2)} / {_f(step['p99'], 1)}"
        enc = f"{r['n_encounters']} ({r['n_encounters_with_merge']})"
        lines.append(
            f"| {r['planner']} + {r['predictor']} | {enc} | {r['collisions']} ({r['collisions_at_fault']}) "
            f"| {_f(ttc['p10'])} / {_f(ttc['median'])} | {_f(r['tet_s']['mean'])} "
            f"| {_f(r['max_decel_mps2']['p95'])} | {_f(r['rms_jerk_mps3']['mean'])} "
            f"| {_ratio((r.get('progress_ratio') or {}).get('median'))} | {_f(r['merges_ahead_share'])} "
            f"| {steps} |"
        )
    for note in metrics.get("notes", []):
        lines += ["", f"Note: {note}."]
    return lines


def write_html(markdown_text: str, path: Path, *, title: str) -> None:
    """Render Markdown (with tables) to a standalone HTML file, atomically."""
    import markdown  # type: ignore[import-untyped]  # Python-Markdown ships no type information

    body = markdown.markdown(markdown_text, extensions=["tables"])
    html = (
        "<!DOCTYPE html>\n<html><head><meta charset='utf-8'>"
        f"<title>{title}</title>"
        "<style>body{font-family:sans-serif;max-width:70em;margin:2em auto;padding:0 1em}"
        "table{border-collapse:collapse}td,th{border:1px solid #ccc;padding:.2em .5em}"
        "img{max-width:100%}</style></head><body>\n"
        f"{body}\n</body></html>\n"
    )
    with atomic_open(path, "w") as fh:
        fh.write(html)
