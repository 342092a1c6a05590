"""The co-simulation comparison of the road-decision issue: MPC + lane_cv against IDM and SUMO's driver.

Reads the ``metrics.json`` of ``mpcmerge cosim`` runs, keeps their cells in
``benchmarks/results/cosim/<network>_s<seed>_<minutes>min.json`` (each cell with the commit that made it; the
cells of several runs of one network, seed and length are merged, a later run's cell replacing an
earlier one's), and
writes ``benchmarks/results/cosim_acceptance.md``: per network and seed, the cells of SUMO's
driver, IDM, the MPC and the contingency MPC (each with its predictor), and the acceptance check
of each MPC cell against IDM and against SUMO's driver on the same seed:

* 0 at-fault collisions; at most 1 unwarranted hard-braking episode per 100 encounters and no more
  than the baseline's;
* minimum-TTC p10 ≥ the baseline's, TET ≤, max-decel p95 ≤, RMS jerk ≤, mean speed ≥ 0.97 × the
  baseline's.

The table in docs/cosim.md ("Against IDM and SUMO's driver") is this file's table, checked by
``tests/test_result_tables.py``: it is made from the committed result files only.

    python -m benchmarks.cosim_acceptance RUN [RUN ...] --commit SHA    # copy runs in, then render
    python -m benchmarks.cosim_acceptance                                # render the committed files
"""

from __future__ import annotations

import argparse
import json
import subprocess
from pathlib import Path
from typing import Any

from mpcmerge.data.io import atomic_open

RESULTS = Path(__file__).resolve().parent / "results"
COSIM = RESULTS / "cosim"
BASELINES = ("idm", "sumo")
"""What each MPC cell is compared with."""
CANDIDATES = (("mpc", "lane_cv"), ("cmpc", "lane_cv"))
"""The cells checked (planner, predictor)."""
MAX_UNWARRANTED_PER_100 = 1.0
SPEED_SHARE = 0.97


def _metric(run: dict[str, Any], name: str) -> float | None:
    value = {
        "collisions_at_fault": run["collisions_at_fault"],
        "unwarranted_per_100": run["unwarranted_hard_braking"]["per_100_encounters"],
        "min_ttc_p10_s": run["min_ttc_s"]["p10"],
        "tet_mean_s": run["tet_s"]["mean"],
        "max_decel_p95_mps2": run["max_decel_mps2"]["p95"],
        "rms_jerk_mps3": run["rms_jerk_mps3"]["mean"],
        "mean_speed_mps": run["mean_speed_mps"],
    }[name]
    return None if value is None else float(value)


CHECKS: tuple[tuple[str, str, Any], ...] = (
    ("at fault", "collisions_at_fault", lambda a, b: a == 0),
    ("unwarranted / 100", "unwarranted_per_100", lambda a, b: a <= MAX_UNWARRANTED_PER_100 and a <= b),
    ("min TTC p10", "min_ttc_p10_s", lambda a, b: a >= b),
    ("TET", "tet_mean_s", lambda a, b: a <= b),
    ("max decel p95", "max_decel_p95_mps2", lambda a, b: a <= b),
    ("RMS jerk", "rms_jerk_mps3", lambda a, b: a <= b),
    ("mean speed", "mean_speed_mps", lambda a, b: a >= SPEED_SHARE * b),
)
"""(column, metric, holds(candidate, baseline))."""


def load_results(folder: Path = COSIM) -> list[dict[str, Any]]:
    """The committed result files, ordered by network and seed (42 first)."""
    docs = [json.loads(p.read_text(encoding="utf-8")) for p in sorted(folder.glob("*.json"))]
    return sorted(docs, key=lambda d: (-d["minutes"], d["config"]["network"], d["seed"] != 42, d["seed"]))


def _file_name(doc: dict[str, Any]) -> str:
    return f"{doc['config']['network']}_s{doc['seed']}_{doc['minutes']:g}min.json"


def _cell(doc: dict[str, Any], planner: str, predictor: str | None = None) -> dict[str, Any] | None:
    """The run of ``planner`` (with ``predictor``; ``None``: its first, e.g. IDM's, which reads none)."""
    runs = [r for r in doc["runs"] if r["planner"] == planner and predictor in (None, r["predictor"])]
    return runs[0] if runs else None


def _fmt(x: float | None, digits: int = 2) -> str:
    return "–" if x is None else f"{x:.{digits}f}"


def render(docs: list[dict[str, Any]]) -> str:
    """The Markdown of the comparison (the metrics, then the checks)."""
    lines = [
        "| network | seed | minutes | planner | encounters (with merge) | at fault "
        "| unwarranted hard braking / 100 | min TTC p10 [s] | TET mean [s] | max decel p95 [m/s²] "
        "| RMS jerk [m/s³] | mean speed [m/s] |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for doc in docs:
        net, seed = doc["config"]["network"], doc["seed"]
        for run in doc["runs"]:
            name = run["planner"] if run["planner"] == "sumo" else f"{run['planner']} + {run['predictor']}"
            lines.append(
                f"| {net} | {seed} | {doc['minutes']:g} | {name} "
                f"| {run['n_encounters']} ({run['n_encounters_with_merge']}) | {run['collisions_at_fault']} "
                f"| {_fmt(_metric(run, 'unwarranted_per_100'), 1)} "
                f"| {_fmt(_metric(run, 'min_ttc_p10_s'))} | {_fmt(_metric(run, 'tet_mean_s'))} "
                f"| {_fmt(_metric(run, 'max_decel_p95_mps2'))} | {_fmt(_metric(run, 'rms_jerk_mps3'))} "
                f"| {_fmt(_metric(run, 'mean_speed_mps'))} |"
            )
    lines += [
        "",
        "| network | seed | minutes | cell | against | " + " | ".join(c for c, _, _ in CHECKS) + " |",
        "|---|---|---|---|---|" + "---|" * len(CHECKS),
    ]
    for doc in docs:
        net, seed = doc["config"]["network"], doc["seed"]
        for cand, predictor in CANDIDATES:
            run = _cell(doc, cand, predictor)
            if run is None:
                continue
            for base_name in BASELINES:
                base = _cell(doc, base_name)
                if base is None:
                    continue
                marks = []
                for _, metric, holds in CHECKS:
                    a, b = _metric(run, metric), _metric(base, metric)
                    marks.append("–" if a is None or b is None else ("yes" if holds(a, b) else "**no**"))
                label = f"{cand} + {run['predictor']}"
                lines.append(
                    f"| {net} | {seed} | {doc['minutes']:g} | {label} | {base_name} | "
                    + " | ".join(marks)
                    + " |"
                )
    sources = ", ".join(f"`{_file_name(d)}` ({d.get('commit', '?')})" for d in docs)
    lines += ["", f"From `benchmarks/results/cosim/`: {sources}."]
    return "\n".join(lines) + "\n"


def _commit() -> str:
    out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=False)
    return out.stdout.strip() or "?"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("runs", nargs="*", help="folders of `mpcmerge cosim` runs to copy in")
    ap.add_argument("--commit", default=None, help="the commit the runs were made at (default: HEAD)")
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args(argv)
    cosim = args.out / "cosim"
    cosim.mkdir(parents=True, exist_ok=True)
    commit = args.commit or _commit()
    for run in args.runs:
        doc = json.loads((Path(run) / "metrics.json").read_text(encoding="utf-8"))
        for entry in doc["runs"]:
            entry["commit"] = commit
        name = _file_name(doc)
        target = cosim / name
        if target.exists():  # cells of another run of the same network, seed and length: merged
            old = json.loads(target.read_text(encoding="utf-8"))
            if old["config"] != doc["config"]:
                raise SystemExit(f"{run}: its configuration differs from {target}'s; not merged")
            cells = {(r["planner"], r["predictor"]) for r in doc["runs"]}
            doc["runs"] = [r for r in old["runs"] if (r["planner"], r["predictor"]) not in cells] + doc[
                "runs"
            ]
            doc["wall_s"] = round(float(old.get("wall_s", 0.0)) + float(doc.get("wall_s", 0.0)), 1)
        order = {"sumo": 0, "idm": 1, "rule": 2, "mpc": 3, "cmpc": 4}
        doc["runs"].sort(key=lambda r: (order.get(r["planner"], 9), r["predictor"]))
        doc["commit"] = ", ".join(sorted({r["commit"] for r in doc["runs"]}))
        with atomic_open(target, "w") as fh:
            json.dump(doc, fh, indent=1, sort_keys=True)
            fh.write("\n")
        print(f"wrote {target}")
    text = render(load_results(cosim))
    with atomic_open(args.out / "cosim_acceptance.md", "w") as fh:
        fh.write(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
