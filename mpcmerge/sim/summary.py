"""The summary of a grid's rows: the ``runs`` list and the paper's Table 3, with bootstrap intervals.

Quantiles use the ``inverted_cdf`` method (an observed value, never an interpolation between
``inf`` and a number), and every ``inf`` becomes ``null`` in JSON ("never closing").
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import pandas as pd

from mpcmerge.exceptions import ConfigError
from mpcmerge.planning.registry import DEFAULT_HORIZON_S, PLANNERS

__all__ = ["PAPER_TABLE3", "TABLE3_HORIZONS_S", "bootstrap_ci", "summarise", "table3_markdown"]

TABLE3_HORIZONS_S = (10 / 3, 20 / 3, 10.0, 40 / 3, 50 / 3, 20.0, 70 / 3, 80 / 3, 30.0)
"""The prediction horizons of the paper's Table 3 [s]."""
PAPER_TABLE3: dict[str, dict[str, float]] = {
    "without": {"normal": 101.6988, "aggressive": 90.4932},
    "3.33": {"normal": 209.0554, "aggressive": 151.3918},
    "6.67": {"normal": 373.1847, "aggressive": 278.9912},
    "10": {"normal": 383.8816, "aggressive": 300.4004},
    "13.33": {"normal": 342.8960, "aggressive": 298.7944},
    "16.67": {"normal": 340.0593, "aggressive": 300.0429},
    "20": {"normal": 338.4308, "aggressive": 289.9127},
    "23.33": {"normal": 337.2220, "aggressive": 267.4048},
    "26.67": {"normal": 336.4743, "aggressive": 272.5936},
    "30": {"normal": 334.6756, "aggressive": 280.0317},
}
"""The paper's Table 3 ("TTC of ADS" [s]) by prediction horizon and population."""


def _finite_or_none(x: float) -> float | None:
    x = float(x)
    return round(x, 4) if math.isfinite(x) else None


def _quantile(x: np.ndarray, q: float) -> float:
    if len(x) == 0:
        return float("nan")
    return float(np.quantile(x, q, method="inverted_cdf"))


def bootstrap_ci(
    values: np.ndarray,
    stat: Callable[[np.ndarray], float],
    *,
    n_boot: int = 1000,
    level: float = 0.95,
    seed: int = 0,
) -> tuple[float, float, float]:
    """``(estimate, low, high)``: a statistic and its percentile-bootstrap interval over the values.

    Resamples with a fresh ``numpy.random.default_rng(seed)`` (the same numbers every call); the
    interval's bounds are observed bootstrap statistics (``inverted_cdf``), so they may be ``inf``.
    """
    values = np.asarray(values, dtype=float)
    if len(values) == 0:
        nan = float("nan")
        return nan, nan, nan
    est = float(stat(values))
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(values), size=(n_boot, len(values)))
    boots = np.array([stat(values[i]) for i in idx])
    alpha = (1 - level) / 2
    lo = float(np.quantile(boots, alpha, method="inverted_cdf"))
    hi = float(np.quantile(boots, 1 - alpha, method="inverted_cdf"))
    return est, min(lo, est), max(hi, est)


def _ci_dict(
    values: np.ndarray, stat: Callable[[np.ndarray], float], n_boot: int, seed: int
) -> dict[str, Any]:
    est, lo, hi = bootstrap_ci(values, stat, n_boot=n_boot, seed=seed)
    return {
        "estimate": _finite_or_none(est),
        "ci95": [_finite_or_none(lo), _finite_or_none(hi)],
        "n": len(values),
    }


def _median(x: np.ndarray) -> float:
    return _quantile(x, 0.5)


def _mean(x: np.ndarray) -> float:
    return float(np.mean(x))


def _count(g: pd.DataFrame, column: str) -> int:
    return int(g[column].sum()) if column in g else 0


def unwarranted_braking(g: pd.DataFrame) -> dict[str, Any]:
    """The unwarranted hard-braking episodes of a run's encounters.

    (:func:`~mpcmerge.sim.metrics.hard_braking`): their count, per 100 encounters, and each one's
    encounter (``event_id``), start time and triggering vehicle (−1: none).
    """
    if "unwarranted_hard_braking" not in g:
        return {"count": 0, "per_100_encounters": 0.0, "hard_braking": 0, "episodes": []}
    count = int(g["unwarranted_hard_braking"].sum())
    episodes = []
    ids = g["event_id"] if "event_id" in g else pd.Series(range(len(g)), index=g.index)
    for enc, text in zip(ids.tolist(), g["unwarranted_hard_braking_at"].fillna("").astype(str), strict=True):
        for item in filter(None, text.split(";")):
            t, _, vid = item.partition("@")
            episodes.append({"encounter": int(enc), "t_s": float(t), "vehicle_id": int(vid)})
    return {
        "count": count,
        "per_100_encounters": round(100.0 * count / max(len(g), 1), 3),
        "hard_braking": int(g["hard_braking"].sum()) if "hard_braking" in g else count,
        "episodes": episodes,
    }


def _progress(g: pd.DataFrame) -> dict[str, Any]:
    """Distance covered relative to the seat's human in the same episodes (nuPlan's ego progress).

    The ratio of the summed distances, and the median and 10th percentile of the per-episode
    ratios (``None`` without a human: the paper's placement, the two-body replay).
    """
    if "progress_ratio" not in g:
        return {"total": None, "median": None, "p10": None, "n": 0}
    ratio = g["progress_ratio"].to_numpy(dtype=float)
    ok = np.isfinite(ratio)
    if not ok.any():
        return {"total": None, "median": None, "p10": None, "n": 0}
    dist = g["distance_m"].to_numpy(dtype=float)[ok]
    human = g["human_distance_m"].to_numpy(dtype=float)[ok]
    return {
        "total": round(float(dist.sum() / human.sum()), 4),
        "median": round(float(np.median(ratio[ok])), 4),
        "p10": round(float(np.percentile(ratio[ok], 10)), 4),
        "n": int(ok.sum()),
    }


def _run_entry(g: pd.DataFrame) -> dict[str, Any]:
    ttc = g["min_ttc_s"].to_numpy(dtype=float)
    rear = g["min_rear_ttc_s"].to_numpy(dtype=float) if "min_rear_ttc_s" in g else np.full(len(g), np.inf)
    return {
        "traffic": str(g["traffic"].iloc[0]) if "traffic" in g else "hdv",
        "seat": str(g["seat"].iloc[0]) if "seat" in g else "paper",
        "planner": str(g["planner"].iloc[0]),
        "predictor": str(g["predictor"].iloc[0]),
        "n_episodes": len(g),
        "collisions": int(g["collision"].sum()),
        "collisions_at_fault": _count(g, "collision_at_fault"),
        "collisions_not_at_fault": _count(g, "collision_not_at_fault"),
        "collisions_rear_end": _count(g, "collision_rear_end"),
        "collisions_rear_end_braking": _count(g, "collision_rear_end_braking"),
        "fallbacks": int(g["fallbacks"].sum()),
        "escalated_steps": _count(g, "escalated_steps"),
        "rear_limited_steps": _count(g, "rear_limited_steps"),
        "branched_steps": _count(g, "branched_steps"),
        "binding_steps": _count(g, "binding_steps"),
        "n_vehicles_seen": round(float(g["n_vehicles_seen"].mean()), 2) if "n_vehicles_seen" in g else 1.0,
        "min_ttc_s": {"p10": _finite_or_none(_quantile(ttc, 0.1)), "median": _finite_or_none(_median(ttc))},
        "rear_ttc_s": {
            "p10": _finite_or_none(_quantile(rear, 0.1)),
            "median": _finite_or_none(_median(rear)),
        },
        "tet_s": {"mean": round(float(g["tet_s"].mean()), 4)},
        "max_decel_mps2": {"p95": round(float(np.percentile(g["max_decel_mps2"], 95)), 4)},
        "rms_jerk_mps3": {"mean": round(float(g["rms_jerk_mps3"].mean()), 4)},
        "unwarranted_hard_braking": unwarranted_braking(g),
        "progress_ratio": _progress(g),
        "solve_ms": {
            "median": round(float(g["solve_ms_median"].median()), 4),
            "p99": round(float(np.percentile(g["solve_ms_p99"], 99)), 4),
        },
    }


def _horizon_key(h: float | None) -> str:
    if h is None:
        return "without"
    return f"{h:.2f}".rstrip("0").rstrip(".")


def summarise(rows: pd.DataFrame, *, n_boot: int = 1000, seed: int = 0) -> dict[str, Any]:
    """The ``runs`` list and Table 3 of a grid's rows (see :func:`run_grid`).

    ``runs``: one entry per traffic × planner × predictor at t_p = :data:`DEFAULT_HORIZON_S`
    (predictor ``"none"`` has no t_p), with ``min_ttc_s`` quantiles over episodes of the
    per-episode minimum TTC to any vehicle ahead in the lane (``null``: infinite, the ADS never
    closes on one), ``rear_ttc_s`` likewise of the follower's TTC to the ADS, ``collisions``
    (episodes with any overlap) split into ``collisions_at_fault`` (the ADS ran into a vehicle
    ahead in its lane) and ``collisions_not_at_fault`` (episodes may have both), of those
    ``collisions_rear_end`` (a follower ran into the ADS) and ``collisions_rear_end_braking`` (one
    began within a second of the ADS braking harder than 1 m/s²),
    ``n_vehicles_seen`` (mean over episodes of the distinct vehicles perceived),
    ``solve_ms.median`` the median of the per-episode medians and ``solve_ms.p99`` the 99th
    percentile of the per-episode 99th percentiles.

    ``table3``: per planner, predictor, horizon (``null`` = without prediction) and population
    (``normal``, ``aggressive``, and ``all``), with 95 % percentile-bootstrap intervals over
    episodes (``n_boot`` resamples, ``numpy.random.default_rng(seed)``):

    * ``agg_ttc_s``: mean over episodes of the per-episode mean of the finite TTC values while
      the HDV is in the ADS's lane (episodes without any finite value are left out; ``n`` counts
      the rest) — our operational reading of the paper's "TTC of ADS";
    * ``min_ttc_median_s``: median over episodes of the per-episode minimum TTC;
    * ``tet_mean_s``: mean TET (TTC* = 3 s);
    * ``collisions``: count, and rate with its interval.
    """
    if rows.empty:
        raise ConfigError("no episodes to summarise")
    runs = []
    keys = ["traffic", "planner", "predictor"] if "traffic" in rows else ["planner", "predictor"]
    for _, group in rows.groupby(keys, sort=False):
        g = group[(group["predictor"] == "none") | np.isclose(group["horizon_s"], DEFAULT_HORIZON_S)]
        if len(g):
            runs.append(_run_entry(g))
    table_rows = []
    cell = 0
    for (planner, predictor, horizon), g in rows.groupby(["planner", "predictor", "horizon_s"], sort=False):
        pops = [p for p in ("normal", "aggressive") if (g["population"] == p).any()]
        for pop in [*pops, "all"]:
            h = g if pop == "all" else g[g["population"] == pop]
            agg = h["mean_finite_ttc_s"].to_numpy(dtype=float)
            agg = agg[np.isfinite(agg)]
            coll = h["collision"].to_numpy(dtype=float)
            cell += 1
            table_rows.append(
                {
                    "planner": planner,
                    "predictor": predictor,
                    "horizon_s": None if predictor == "none" else float(str(horizon)),
                    "population": pop,
                    "n_episodes": len(h),
                    "agg_ttc_s": _ci_dict(agg, _mean, n_boot, seed + cell),
                    "min_ttc_median_s": _ci_dict(
                        h["min_ttc_s"].to_numpy(dtype=float), _median, n_boot, seed + cell
                    ),
                    "tet_mean_s": _ci_dict(h["tet_s"].to_numpy(dtype=float), _mean, n_boot, seed + cell),
                    "collisions": {
                        "count": int(coll.sum()),
                        "rate": _ci_dict(coll, _mean, n_boot, seed + cell),
                    },
                }
            )
    return {
        "runs": runs,
        "table3": {
            "definition": (
                "agg_ttc_s = mean over episodes of the per-episode mean of finite TTC values (eq. 24) "
                "while the HDV is in the ADS's lane; min_ttc_median_s = median of per-episode minimum "
                "TTC (null: infinite); tet_mean_s = mean TET at TTC* = 3 s; 95% percentile bootstrap "
                "over episodes"
            ),
            "n_boot": n_boot,
            "seed": seed,
            "rows": table_rows,
            "paper": PAPER_TABLE3,
        },
    }


def _fmt(x: float | None, nd: int = 2) -> str:
    return "∞" if x is None else f"{x:.{nd}f}"


def _fmt_ci(d: dict[str, Any], nd: int = 2) -> str:
    lo, hi = d["ci95"]
    return f"{_fmt(d['estimate'], nd)} [{_fmt(lo, nd)}, {_fmt(hi, nd)}]"


def table3_markdown(summary: dict[str, Any], predictor: str = "oracle") -> str:
    """Table 3 as Markdown: the paper's value beside ours, per horizon, planner and population."""
    rows = summary["table3"]["rows"]
    lines = [
        f"Aggregate TTC [s] (mean of in-lane finite TTC per episode, mean over episodes, 95 % CI); "
        f"predictor `{predictor}` for the horizons.",
        "",
        "| t_p [s] | population | paper | planner | n | agg. TTC | min TTC median | TET mean [s] "
        "| collisions |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    keyed = {}
    for r in rows:
        if r["predictor"] in ("none", predictor):
            keyed[(_horizon_key(r["horizon_s"]), r["population"], r["planner"])] = r
    horizon_keys = ["without", *sorted({k[0] for k in keyed if k[0] != "without"}, key=float)]
    for hk in horizon_keys:
        for pop in ("normal", "aggressive", "all"):
            for planner in PLANNERS:
                r = keyed.get((hk, pop, planner))
                if r is None:
                    continue
                paper = PAPER_TABLE3.get(hk, {}).get(pop)
                coll = r["collisions"]
                paper_s = "—" if paper is None else f"{paper:.2f}"
                lines.append(
                    f"| {hk} | {pop} | {paper_s} | {planner} | {r['n_episodes']} | "
                    f"{_fmt_ci(r['agg_ttc_s'])} | {_fmt_ci(r['min_ttc_median_s'])} | "
                    f"{_fmt_ci(r['tet_mean_s'])} | {coll['count']} ({_fmt_ci(coll['rate'])}) |"
                )
    return "\n".join(lines) + "\n"
