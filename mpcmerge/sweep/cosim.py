"""Co-simulation cells in a sweep: seeds × planners × predictors of ``mpcmerge cosim``.

A :class:`CosimSweep` cell is one SUMO run of one planner and predictor on one seed
(:class:`~mpcmerge.sim.cosim_outputs.CosimCell`), with the key ``cosim/<planner>/<predictor>/seed=<n>``.
:func:`run_cosim_sweep` runs the cells not yet finished in the output folder on the process pool
(fresh interpreters: libsumo is not fork-safe) or on Ray, and writes, like a closed-loop sweep:

* ``rows.jsonl``: one line per finished cell (``cell``, ``seed``, its encounter rows, its step
  times and wall time), appended and fsynced as each cell finishes; a rerun resumes;
* ``rows.parquet``: every encounter row of the spec's cells, sorted by cell key then encounter
  start (the same rows on either backend and with any number of workers);
* ``summary.json``: per seed, the ``runs`` of ``mpcmerge cosim``'s ``metrics.json``;
* ``sweep.json``: what the rows were made from (the run's length, cadence and models).
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from mpcmerge.data.io import jsonable, output_error
from mpcmerge.exceptions import ConfigError
from mpcmerge.sweep.backends import Backend, _import_ray, _pool_map, _ray_map
from mpcmerge.sweep.store import (
    PARQUET_FILE,
    ROWS_FILE,
    SUMMARY_FILE,
    _check_context,
    _locked,
    _plain,
    _remove_stale_temps,
    _RowLog,
    read_rows,
)

if TYPE_CHECKING:
    import pandas as pd

    from mpcmerge.sim.cosim import CosimConfig
    from mpcmerge.sim.cosim_outputs import CosimCell

__all__ = ["CosimSweep", "CosimSweepResult", "run_cosim_sweep"]


@dataclass(frozen=True)
class CosimSweep:
    """Seeds × planners × predictors of the co-simulation (``mpcmerge sweep --cosim``).

    Raises
    ------
    ConfigError
        On no or a repeated seed, and (from :meth:`cells`) everything ``mpcmerge cosim`` refuses.
    """

    seeds: Sequence[int] = (42,)
    """Scenario seeds; stored as a tuple."""
    planners: Sequence[str] = ("sumo", "rule", "mpc")
    """``sumo`` (SUMO's own driver), ``rule``, ``mpc``; stored as a tuple."""
    predictors: Sequence[str] = ("none", "cv")
    """Predictors of ``rule`` and ``mpc`` (``sumo`` has none); stored as a tuple."""
    minutes: float = 30.0
    """Simulated minutes per cell."""
    ads_every_s: float = 4.0
    """Cadence of ADS departures [s]."""
    warmup_s: float = 120.0
    """No ADS departs before this time [s]."""
    model_path: str | None = None
    """Transformer model (the transformer cells need it)."""
    style_model_path: str | None = None
    """Style classifier whose online P(aggressive) goes to the predictor."""

    def __post_init__(self) -> None:
        put = object.__setattr__
        seeds = tuple(int(s) for s in self.seeds)
        if not seeds or len(set(seeds)) != len(seeds):
            raise ConfigError(f"a co-simulation sweep needs distinct seeds, got {list(self.seeds)}")
        put(self, "seeds", seeds)
        put(self, "planners", tuple(dict.fromkeys(str(p) for p in self.planners)))
        put(self, "predictors", tuple(dict.fromkeys(str(p) for p in self.predictors)))
        self.config(seeds[0])  # a bad length or cadence fails here

    def config(self, seed: int) -> CosimConfig:
        """The run of one seed."""
        from mpcmerge.sim.cosim import CosimConfig

        return CosimConfig(
            seed=int(seed),
            minutes=float(self.minutes),
            ads_every_s=float(self.ads_every_s),
            warmup_s=float(self.warmup_s),
        )

    def cells(self, workdir: Path) -> tuple[list[tuple[str, CosimCell]], list[str]]:
        """``(key, cell)`` of every cell in grid order, and the notes of what was left out."""
        from mpcmerge.sim.cosim_outputs import cosim_cells

        out: list[tuple[str, CosimCell]] = []
        notes: list[str] = []
        for seed in self.seeds:
            cells, notes = cosim_cells(
                self.config(seed),
                self.planners,
                self.predictors,
                workdir / f"seed{seed}",
                model=self.model_path,
                style_model=self.style_model_path,
            )
            out += [(f"cosim/{c.planner}/{c.predictor}/seed={seed}", c) for c in cells]
        return out, notes

    def to_json(self) -> dict[str, Any]:
        """The spec as JSON-able data."""
        return {
            "kind": "cosim",
            "seeds": list(self.seeds),
            "planners": list(self.planners),
            "predictors": list(self.predictors),
            "minutes": self.minutes,
            "ads_every_s": self.ads_every_s,
            "warmup_s": self.warmup_s,
            "model_path": self.model_path,
            "style_model_path": self.style_model_path,
        }


@dataclass(frozen=True)
class CosimSweepResult:
    """What :func:`run_cosim_sweep` did and made."""

    rows: pd.DataFrame
    """Every encounter row of the spec's cells (``rows.parquet``)."""
    summary: dict[str, Any]
    """The contents of ``summary.json``."""
    n_cells: int
    """Cells of the spec."""
    n_skipped: int
    """Cells already finished in the output folder."""
    n_run: int
    """Cells run now."""
    run_s: float
    """Wall time of running them [s]."""
    out_dir: Path
    """The output folder."""
    notes: tuple[str, ...] = ()
    """What was left out (the transformer without a model)."""


def _run_cosim_cell(key: str, cell: CosimCell) -> dict[str, Any]:
    """One cell in this process, as a ``rows.jsonl`` record (its SUMO folder is temporary)."""
    import dataclasses

    from mpcmerge.sim.cosim_outputs import run_cell

    with tempfile.TemporaryDirectory(prefix="mpcmerge-cosim-") as tmp:
        rows, step_ms, wall, _ = run_cell(dataclasses.replace(cell, workdir=tmp))
    return {
        "cell": key,
        "seed": cell.config.seed,
        "rows": [{k: _plain(v) for k, v in r.items()} for r in rows],
        "step_ms": [float(x) for x in step_ms],
        "wall_s": float(wall),
    }


def _paired(keys: Sequence[str], records: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """The records with each encounter's progress against SUMO's driver of its seed's run."""
    from mpcmerge.sim.cosim_outputs import pair_with_sumo

    out = {k: {**records[k], "rows": [dict(r) for r in records[k]["rows"]]} for k in keys}
    for seed in sorted({rec["seed"] for rec in out.values()}):
        pair_with_sumo([r for rec in out.values() if rec["seed"] == seed for r in rec["rows"]])
    return out


def _table(keys: Sequence[str], records: dict[str, dict[str, Any]]) -> pd.DataFrame:
    import pandas as pd

    records = _paired(keys, records)
    rows = []
    for key in sorted(keys):
        rec = records[key]
        for r in sorted(rec["rows"], key=lambda r: (r["t_start_s"], str(r["ads_id"]))):
            rows.append({"cell": key, "seed": rec["seed"], **r})
    return pd.DataFrame(rows)


def _summary(spec: CosimSweep, keys: Sequence[str], records: dict[str, dict[str, Any]]) -> dict[str, Any]:
    import pandas as pd

    from mpcmerge.sim.cosim_outputs import run_entry

    records = _paired(keys, records)
    groups = []
    for seed in spec.seeds:
        runs = []
        for key in keys:
            rec = records[key]
            if rec["seed"] != seed or not rec["rows"]:
                continue
            entry = run_entry(pd.DataFrame(rec["rows"]), rec["step_ms"])
            entry["wall_s"] = round(rec["wall_s"], 1)
            runs.append(entry)
        groups.append({"seed": seed, "runs": runs})
    return jsonable({"n_cells": len(keys), "spec": spec.to_json(), "groups": groups})


def run_cosim_sweep(
    spec: CosimSweep,
    out_dir: str | Path,
    *,
    backend: Backend = "process",
    workers: int | None = None,
    address: str | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> CosimSweepResult:
    """Run the co-simulation cells of ``spec`` not yet finished in ``out_dir``; write the outputs.

    ``backend``, ``workers`` and ``address`` as :func:`~mpcmerge.sweep.run.run_sweep` (one cell, one
    SUMO, per worker); ``progress`` gets ``(finished cells, cells)``.

    Raises
    ------
    ConfigError
        On a bad backend or worker count, Ray missing, an option ``mpcmerge cosim`` refuses (before
        any SUMO starts), or an output folder of another sweep.
    """
    import os

    from mpcmerge.data.io import write_json, write_parquet

    if backend not in ("process", "ray"):
        raise ConfigError(f"unknown backend {backend!r}; expected 'process' or 'ray'")
    if workers is not None and workers < 1:
        raise ConfigError(f"workers must be at least 1, got {workers}")
    if address is not None and backend != "ray":
        raise ConfigError("--address is for the Ray backend (--backend ray)")
    if backend == "ray":
        _import_ray()
    out = Path(out_dir)
    cells, notes = spec.cells(out / ".work")  # every check before SUMO starts
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise output_error(out, exc) from exc
    with _locked(out):
        _remove_stale_temps(out)
        context = {
            "kind": "cosim",
            "minutes": spec.minutes,
            "ads_every_s": spec.ads_every_s,
            "warmup_s": spec.warmup_s,
            "model_path": spec.model_path,
            "style_model_path": spec.style_model_path,
        }
        _check_context(out, spec, context)
        rows_log = _RowLog(out / ROWS_FILE)
        try:
            todo = [(k, c) for k, c in cells if k not in rows_log.done]
            n_cells, n_skipped = len(cells), len(cells) - len(todo)
            finished = n_skipped
            if progress is not None:
                progress(finished, n_cells)

            def on_done(record: dict[str, Any]) -> None:
                nonlocal finished
                rows_log.append(record)
                finished += 1
                if progress is not None:
                    progress(finished, n_cells)

            t0 = time.perf_counter()
            n_workers = workers or os.cpu_count() or 1
            if todo and backend == "process" and (n_workers <= 1 or len(todo) <= 1):
                for key, cell in todo:
                    on_done(_run_cosim_cell(key, cell))
            elif todo and backend == "process":
                _pool_map(_run_cosim_cell, todo, n_workers, on_done, spawn=True)
            elif todo:
                _ray_map(_run_cosim_cell, todo, workers, address, on_done)
            run_s = time.perf_counter() - t0
        finally:
            rows_log.close()
        records = read_rows(out / ROWS_FILE)
        keys = [k for k, _ in cells]
        table = _table(keys, records)
        summary = _summary(spec, keys, records)
        summary["notes"] = notes
        write_parquet(table, out / PARQUET_FILE)
        write_json(summary, out / SUMMARY_FILE)
    return CosimSweepResult(table, summary, n_cells, n_skipped, len(todo), run_s, out, tuple(notes))
