"""Outputs of the co-simulation: per-encounter metrics, the run summary, cells and the output folder.

:mod:`mpcmerge.sim.cosim` runs one cell (one planner × predictor) in SUMO; this module turns its
encounters into rows (``encounters.parquet``) and ``runs[]`` entries (``metrics.json``) and runs
the cells of ``mpcmerge cosim`` in parallel processes.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from mpcmerge.exceptions import ConfigError
from mpcmerge.planning.base import Planner
from mpcmerge.prediction.base import Predictor
from mpcmerge.sim.cosim import (
    COSIM_DEFAULT_PLANNERS,
    COSIM_PLANNERS,
    CosimConfig,
    Encounter,
    network_road,
    run_cosim,
)
from mpcmerge.sim.metrics import hard_braking, rms_jerk_mps3, scene_safety, tet_s, tit_s2
from mpcmerge.sim.summary import unwarranted_braking
from mpcmerge.style.classifier import StyleClassifier

__all__ = [
    "CosimCell",
    "cosim_cells",
    "cosim_to_folder",
    "encounter_row",
    "pair_with_sumo",
    "plot_min_ttc",
    "plot_speed_profiles",
    "run_cell",
    "run_entry",
]


def encounter_row(enc: Encounter, cfg: CosimConfig, planner: str, predictor: str) -> dict[str, Any]:
    """The metrics of one encounter (a row of ``encounters.parquet``).

    TTC, TET and TIT (3 s) are over every perceived vehicle ahead in the ADS's lane
    (:func:`~mpcmerge.sim.metrics.scene_safety`); acceleration, deceleration and jerk are the ADS's
    as SUMO moved it (speed differences). A collision is at fault when the ADS was SUMO's
    *collider* (it ran into the other vehicle; SUMO names the follower of the pair so).
    """
    dt = cfg.step_s
    n_t = len(enc.rows)
    s_ego = np.array([r["s_m"] for r in enc.rows], dtype=float)
    v_ego = np.array([r["v_mps"] for r in enc.rows], dtype=float)
    ego_len = float(enc.rows[0]["length_m"]) if n_t else 0.0
    ids = sorted(enc.seen)
    gap = np.full((len(ids), n_t), np.nan)
    v_o = np.full((len(ids), n_t), np.nan)
    lane = np.zeros((len(ids), n_t), dtype=bool)
    lengths = np.zeros(len(ids))
    for j, i in enumerate(ids):
        for k, s, _, v, length, _, in_lane in enc.seen[i]:
            if k < n_t:
                gap[j, k] = s - s_ego[k] - 0.5 * (length + ego_len)
                v_o[j, k] = v
                lane[j, k] = in_lane  # as the planner saw it (with the road: the body in the lane)
        lengths[j] = enc.seen[i][-1][4]
    safety = scene_safety(gap, lane, v_ego, v_o, lengths + ego_len) if n_t else {"ttc_s": np.zeros(0)}
    ttc = safety["ttc_s"]
    accel = np.diff(v_ego) / dt if n_t > 1 else np.zeros(0)
    states = [r["state"] for r in enc.rows if r["state"]]
    state_s = {st: dt * states.count(st) for st in sorted(set(states))}
    at_fault = [c for c in enc.collisions if c["ads_collider"]]
    merges = list(enc.merges.values())
    braking = []
    if n_t > 1:
        t_rows = np.array([r["t_s"] for r in enc.rows], dtype=float)
        trigger = np.array([r.get("critical_id", -1) for r in enc.rows])
        braking = hard_braking(
            t_rows[1:], accel, v_ego[1:], s_ego[1:], safety["lead_gap_m"][1:], trigger[1:], dt
        )
    unwarranted = [(t, vid) for t, vid, ok in braking if not ok]
    return {
        "planner": planner,
        "predictor": predictor,
        "ads_id": int(enc.ads_id),
        "t_start_s": enc.t_start_s,
        "duration_s": n_t * dt,
        "end_reason": enc.end_reason,
        "collision": bool(enc.collisions),
        "collision_at_fault": bool(at_fault),
        "collision_with": ",".join(str(c["other_id"]) for c in enc.collisions),
        # SUMO removes the pair in the step it overlaps: a collision ahead is TTC 0, as in the replays
        "min_ttc_s": 0.0 if at_fault else (float(ttc.min()) if len(ttc) else float("inf")),
        "tet_s": tet_s(ttc, dt),
        "tit_s2": tit_s2(ttc, dt),
        "max_decel_mps2": float(max(0.0, -accel.min())) if len(accel) else 0.0,
        "rms_jerk_mps3": rms_jerk_mps3(accel, dt),
        "hard_braking": len(braking),
        "unwarranted_hard_braking": len(unwarranted),
        "unwarranted_hard_braking_at": ";".join(f"{t:.2f}@{vid}" for t, vid in unwarranted),
        "mean_speed_mps": float(v_ego.mean()) if n_t else float("nan"),
        "distance_m": float(s_ego[-1] - s_ego[0]) if n_t else 0.0,
        "n_merges": len(merges),
        "merges_ahead": merges.count("ahead"),
        "n_vehicles_seen": len(ids),
        "branched_steps": sum(1 for r in enc.rows if r.get("branches", 1) > 1),
        "fallbacks": sum(1 for r in enc.rows if r.get("fallback", False)),
        **{f"time_{st.lower()}_s": v for st, v in state_s.items()},
    }


def _q(x: np.ndarray, q: float) -> float | None:
    x = x[np.isfinite(x)]
    return round(float(np.quantile(x, q)), 4) if len(x) else None


def _paired_progress(rows: pd.DataFrame) -> dict[str, Any]:
    """Pace against SUMO's driver in the same seats (the paired baseline).

    The median and 10th percentile of the per-encounter ratios of mean pace (distance over
    duration), and their number.
    """
    if "progress_ratio" not in rows:
        return {"median": None, "p10": None, "n": 0}
    ratio = rows["progress_ratio"].to_numpy(dtype=float)
    ratio = ratio[np.isfinite(ratio)]
    if not len(ratio):
        return {"median": None, "p10": None, "n": 0}
    return {
        "median": round(float(np.median(ratio)), 4),
        "p10": round(float(np.percentile(ratio, 10)), 4),
        "n": len(ratio),
    }


def run_entry(rows: pd.DataFrame, step_ms: list[float]) -> dict[str, Any]:
    """The ``runs[]`` entry of ``metrics.json`` for one planner cell."""
    ttc = rows["min_ttc_s"].to_numpy(dtype=float)
    steps = np.asarray(step_ms, dtype=float)
    n_merge = rows["n_merges"].to_numpy()
    return {
        "planner": str(rows["planner"].iloc[0]),
        "predictor": str(rows["predictor"].iloc[0]),
        "n_encounters": len(rows),
        "n_encounters_with_merge": int(np.count_nonzero(n_merge > 0)),
        "collisions": int(rows["collision"].sum()),
        "collisions_at_fault": int(rows["collision_at_fault"].sum()),
        "fallbacks": int(rows["fallbacks"].sum()) if "fallbacks" in rows else 0,
        "min_ttc_s": {"p10": _q(ttc, 0.1), "median": _q(ttc, 0.5)},
        "tet_s": {"mean": round(float(rows["tet_s"].mean()), 4)},
        "max_decel_mps2": {"p95": round(float(np.percentile(rows["max_decel_mps2"], 95)), 4)},
        "rms_jerk_mps3": {"mean": round(float(rows["rms_jerk_mps3"].mean()), 4)},
        "unwarranted_hard_braking": unwarranted_braking(rows.rename(columns={"ads_id": "event_id"})),
        "mean_speed_mps": round(float(rows["mean_speed_mps"].mean()), 4),
        "progress_ratio": _paired_progress(rows),
        "merges_ahead_share": (
            round(float(rows["merges_ahead"].sum() / n_merge.sum()), 4) if n_merge.sum() else None
        ),
        "end_reasons": {str(k): int(v) for k, v in rows["end_reason"].value_counts().sort_index().items()},
        "step_ms": {
            "median": round(float(np.median(steps)), 4) if len(steps) else None,
            "p99": round(float(np.percentile(steps, 99)), 4) if len(steps) else None,
        },
    }


@dataclass(frozen=True)
class CosimCell:
    """One planner × predictor of a co-simulation run (picklable: it crosses process borders)."""

    planner: str
    predictor: str
    config: CosimConfig
    workdir: str
    model: str | None = None
    style_model: str | None = None


def run_cell(
    cell: CosimCell, progress: Any = None, index: int = 0
) -> tuple[list[dict[str, Any]], list[float], float, pd.DataFrame]:
    """Run one cell in this process; its encounter rows, step times [ms], wall time [s] and series.

    ``progress``: a callable or a queue (it crosses process borders) that gets ``(index,
    simulated_s)`` about once per simulated second.
    """
    from mpcmerge.planning.registry import make_planner
    from mpcmerge.prediction.registry import cached_model, make_predictor
    from mpcmerge.style.persistence import load_model

    predictor: Predictor | None = None
    if cell.predictor == "transformer":
        import torch

        torch.set_num_threads(1)
        assert cell.model is not None
        predictor = cached_model(cell.model)
    elif cell.predictor == "lane_cv":
        predictor = make_predictor("lane_cv", road=network_road(cell.config, Path(cell.workdir) / "road"))
    elif cell.predictor != "none":
        predictor = make_predictor(cell.predictor)
    style = (
        load_model(cell.style_model, StyleClassifier) if cell.style_model and predictor is not None else None
    )
    factory = None
    if cell.planner != "sumo":

        def factory() -> Planner:
            return make_planner(cell.planner, dt_s=cell.config.step_s, v_cruise_mps=cell.config.cruise_mps)

    report = None
    if progress is not None:
        put = progress if callable(progress) else progress.put

        def report(done_s: float, _total_s: float) -> None:
            put((index, done_s))

    encounters, facts = run_cosim(
        cell.config, cell.planner, factory, predictor, Path(cell.workdir), style=style, progress=report
    )
    rows = [encounter_row(e, cell.config, cell.planner, cell.predictor) for e in encounters if e.rows]
    series = pd.DataFrame(
        [{"ads_id": int(e.ads_id), **r} for e in encounters for r in e.rows],
        columns=["ads_id", "t_s", "s_m", "v_mps", "a_cmd_mps2", "state", "branches", "length_m"],
    ).drop(columns="length_m")
    series.insert(0, "predictor", cell.predictor)
    series.insert(0, "planner", cell.planner)
    return rows, facts["step_ms"], float(facts["wall_s"]), series


_COST = {
    ("rule", "none"): 1.0,
    ("rule", "cv"): 3.5,
    ("sumo", "none"): 3.5,
    ("mpc", "none"): 6.0,
    ("mpc", "cv"): 10.0,
    ("rule", "transformer"): 12.0,
    ("mpc", "transformer"): 16.0,
    ("cmpc", "cv"): 10.0,
    ("cmpc", "transformer"): 18.0,
}
"""Relative wall time of the cells (the default run's, 2026-12-17; the transformer's a guess)."""


def _expected_cost(cell: CosimCell) -> float:
    """A rank of a cell's wall time: the pool starts the longest first, so the last to end is short."""
    return _COST.get((cell.planner, cell.predictor), 10.0)


def _check_model_horizon(model: str, planners: Sequence[str], step_s: float) -> None:
    """A clear error before SUMO starts if the model cannot forecast as far as a planner looks."""
    from mpcmerge.planning.registry import make_planner
    from mpcmerge.prediction.registry import cached_model
    from mpcmerge.sim.closed_loop import _prediction_horizon_s

    reach = getattr(cached_model(model), "max_horizon_s", math.inf)
    for name in dict.fromkeys(planners):
        need = _prediction_horizon_s(make_planner(name, dt_s=step_s), step_s)
        if need > reach + 1e-9:
            raise ConfigError(
                f"--model {model}: it forecasts {reach:g} s ahead, the {name} planner looks {need:g} s "
                "ahead; train it with `mpcmerge predict train --horizon-s` of at least that"
            )


def cosim_cells(
    cfg: CosimConfig,
    planners: Sequence[str],
    predictors: Sequence[str],
    workdir: Path,
    *,
    model: str | None = None,
    style_model: str | None = None,
) -> tuple[list[CosimCell], list[str]]:
    """The cells of a run and notes on what was left out (``sumo`` has no predictor)."""
    from mpcmerge.prediction.registry import PREDICTORS

    notes: list[str] = []
    bad = [p for p in planners if p not in COSIM_PLANNERS]
    if bad:
        raise ConfigError(f"unknown co-simulation planner(s) {bad}; expected some of {list(COSIM_PLANNERS)}")
    valid = [p for p in PREDICTORS if p != "oracle"]  # nothing to replay: the future is SUMO's
    badp = [p for p in predictors if p not in valid]
    if badp:
        raise ConfigError(f"unknown co-simulation predictor(s) {badp}; expected some of {valid}")
    preds = list(dict.fromkeys(predictors))
    if "transformer" in preds and model is None:
        preds.remove("transformer")
        notes.append("no --model: the transformer rows are left out")
    if model is not None:
        from mpcmerge.prediction.registry import find_checkpoint

        if not (Path(model) / "index.json").is_file():
            find_checkpoint(model)  # a clear error before SUMO starts
    if style_model is not None and not Path(style_model).is_file():
        raise ConfigError(f"--style-model {style_model}: file does not exist")
    if "transformer" in preds and model is not None:
        _check_model_horizon(model, [p for p in planners if p != "sumo"], cfg.step_s)
    cells: list[CosimCell] = []
    for planner in dict.fromkeys(planners):
        for pred in ["none"] if planner == "sumo" else preds:
            name = f"{planner}_{pred}"
            cells.append(CosimCell(planner, pred, cfg, str(workdir / name), model, style_model))
    if not cells:
        raise ConfigError("nothing to run: no planner, or only the transformer without --model")
    return cells, notes


def cosim_to_folder(
    out: Path,
    cfg: CosimConfig,
    planners: Sequence[str] = COSIM_DEFAULT_PLANNERS,
    predictors: Sequence[str] = ("none", "cv", "transformer"),
    *,
    model: str | None = None,
    style_model: str | None = None,
    workers: int = 1,
    figures: bool = True,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[dict[str, Any], list[str]]:
    """Run every cell and write its outputs into ``out``.

    ``metrics.json``, ``encounters.parquet``, ``series.parquet`` (every step of every encounter)
    and the figures (``figures/min_ttc.png``, ``figures/speed_profiles.png``).

    Cells run in ``workers`` processes (libsumo holds one simulation per process); ``progress`` gets
    the simulated seconds done over all cells and their total. Outputs are
    written to temporary files and renamed: a killed run leaves no file that looks complete.
    Returns the metrics and the notes.
    """
    import concurrent.futures as cf
    import multiprocessing as mp
    import shutil

    from mpcmerge.data.io import output_error, write_json, write_parquet

    if workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {workers}")
    try:
        out.mkdir(parents=True, exist_ok=True)
        (out / "metrics.json").unlink(missing_ok=True)  # a previous run's: written last again
    except OSError as exc:
        raise output_error(out / "metrics.json", exc) from exc
    work = out / ".work"
    cells, notes = cosim_cells(cfg, planners, predictors, work, model=model, style_model=style_model)
    t0 = time.perf_counter()
    results: dict[int, tuple[list[dict[str, Any]], list[float], float, pd.DataFrame]] = {}
    total = round(len(cells) * cfg.minutes * 60.0)
    done_s = [0.0] * len(cells)

    def tick(item: tuple[int, float]) -> None:
        done_s[item[0]] = item[1]
        if progress is not None:
            progress(int(sum(done_s)), total)

    if workers == 1:
        for j, cell in enumerate(cells):
            results[j] = run_cell(cell, tick, j)
    else:
        ctx = mp.get_context("spawn")  # libsumo and torch are not fork-safe
        with (
            ctx.Manager() as manager,
            cf.ProcessPoolExecutor(max_workers=min(workers, len(cells)), mp_context=ctx) as pool,
        ):
            queue = manager.Queue()
            order = sorted(range(len(cells)), key=lambda j: -_expected_cost(cells[j]))  # longest first
            futures = {pool.submit(run_cell, cells[j], queue, j): j for j in order}
            pending = set(futures)
            while pending:
                finished, pending = cf.wait(pending, timeout=1.0)
                while not queue.empty():
                    tick(queue.get())
                for fut in finished:
                    results[futures[fut]] = fut.result()
    all_rows: list[dict[str, Any]] = []
    runs = []
    series = pd.concat([results[j][3] for j in range(len(cells))], ignore_index=True)
    pair_with_sumo([r for j in range(len(cells)) for r in results[j][0]])
    for j, cell in enumerate(cells):
        rows, step_ms, wall, _ = results[j]
        if not rows:
            notes.append(f"{cell.planner}+{cell.predictor}: no encounter (raise --minutes)")
            continue
        all_rows.extend(rows)
        entry = run_entry(pd.DataFrame(rows), step_ms)
        entry["wall_s"] = round(wall, 1)
        runs.append(entry)
    metrics = {
        "seed": cfg.seed,
        "minutes": cfg.minutes,
        "wall_s": round(time.perf_counter() - t0, 1),
        "config": dataclasses.asdict(cfg),
        "runs": runs,
        "notes": notes,
    }
    table = pd.DataFrame(all_rows)
    write_parquet(series, out / "series.parquet")
    write_parquet(table, out / "encounters.parquet")
    if figures and len(table):
        plot_min_ttc(table, out / "figures" / "min_ttc.png")
        plot_speed_profiles(table, series, out / "figures" / "speed_profiles.png")
    write_json(metrics, out / "metrics.json")  # last: its presence means the run is complete
    shutil.rmtree(work, ignore_errors=True)
    return metrics, notes


def pair_with_sumo(rows: Sequence[dict[str, Any]]) -> None:
    """Set each encounter row's ``progress_ratio``: its pace over SUMO's own driver's in the same seat.

    ``rows`` are the encounter rows of one run (one seed, every cell); pace is distance over
    duration. A row without SUMO's driver's encounter of the same ADS id gets NaN (SUMO's rows get 1).
    """
    pace = {
        int(r["ads_id"]): r["distance_m"] / r["duration_s"]
        for r in rows
        if r["planner"] == "sumo" and r["duration_s"] > 0 and r["distance_m"] > 0
    }
    for row in rows:
        human = pace.get(int(row["ads_id"]))
        own = row["distance_m"] / row["duration_s"] if row["duration_s"] > 0 else float("nan")
        row["progress_ratio"] = own / human if human else float("nan")


def _cell_label(planner: object, predictor: object) -> str:
    return str(planner) if planner == "sumo" else f"{planner} + {predictor}"


def _save(fig: Any, path: Path) -> Path:
    """Write a figure atomically as PNG and close it."""
    import matplotlib.pyplot as plt

    from mpcmerge.data.io import atomic_open

    try:
        fig.tight_layout()
        with atomic_open(path, "wb") as fh:
            fig.savefig(fh, format="png", dpi=110)
    finally:
        plt.close(fig)
    return path


def plot_min_ttc(table: pd.DataFrame, path: Path, cap_s: float = 10.0) -> Path:
    """Empirical distribution of the encounters' min TTC per cell (capped at ``cap_s``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for (planner, predictor), g in table.groupby(["planner", "predictor"], sort=False):
        x = np.sort(np.minimum(g["min_ttc_s"].to_numpy(dtype=float), cap_s))
        ax.step(x, np.arange(1, len(x) + 1) / len(x), where="post", label=_cell_label(planner, predictor))
    ax.axvline(3.0, color="grey", lw=0.8, ls="--")
    ax.set_xlabel(f"min TTC to vehicles ahead in the lane [s] (capped at {cap_s:g})")
    ax.set_ylabel("share of encounters")
    ax.set_title("Co-simulation: min TTC per encounter")
    ax.legend(fontsize=8)
    return _save(fig, path)


def plot_speed_profiles(table: pd.DataFrame, series: pd.DataFrame, path: Path, n: int = 4) -> Path:
    """The ADS's speed over its station in ``n`` encounters with a merge, one line per cell.

    The encounters are those of SUMO's driver (else the first cell) with a merge, evenly spaced.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    base = table[table["planner"] == "sumo"] if (table["planner"] == "sumo").any() else table
    base = base[base["n_merges"] > 0] if (base["n_merges"] > 0).any() else base
    ids = base["ads_id"].to_numpy()
    pick = ids[np.linspace(0, len(ids) - 1, min(n, len(ids))).round().astype(int)] if len(ids) else []
    fig, axes = plt.subplots(1, max(len(pick), 1), figsize=(3.2 * max(len(pick), 1), 3.2), sharey=True)
    axes = np.atleast_1d(axes)
    for ax, ads in zip(axes, pick, strict=False):
        for (planner, predictor), g in series[series["ads_id"] == ads].groupby(
            ["planner", "predictor"], sort=False
        ):
            ax.plot(g["s_m"], g["v_mps"], lw=1.0, label=_cell_label(planner, predictor))
        ax.set_title(f"ADS {ads}", fontsize=9)
        ax.set_xlabel("s [m]")
    axes[0].set_ylabel("speed [m/s]")
    axes[0].legend(fontsize=7)
    return _save(fig, path)
