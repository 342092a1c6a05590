"""Running a sweep: :func:`run_sweep` resumes, runs the missing cells, consolidates rows and summary."""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from mpcmerge.data.io import jsonable, output_error
from mpcmerge.exceptions import ConfigError, WorkerError
from mpcmerge.sweep.backends import Backend, _chunks, _import_ray, _run_process, _run_ray
from mpcmerge.sweep.spec import Cell, Sweep, scenario_params
from mpcmerge.sweep.store import (
    PARQUET_FILE,
    ROWS_FILE,
    SUMMARY_FILE,
    _check_context,
    _locked,
    _remove_stale_temps,
    _RowLog,
    read_rows,
)

if TYPE_CHECKING:
    import pandas as pd


log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SweepResult:
    """What :func:`run_sweep` did and made."""

    rows: pd.DataFrame = field(repr=False)
    """The rows of every cell of the spec, sorted by cell key (as in ``rows.parquet``)."""
    summary: dict[str, Any] = field(repr=False)
    """The contents of ``summary.json``."""
    n_cells: int
    """Cells of the spec."""
    n_skipped: int
    """Cells already finished in the output folder (not run again)."""
    n_run: int
    """Cells run now."""
    run_s: float
    """Wall time of running them [s] (without loading the data and writing the outputs)."""
    out_dir: Path
    """The output folder."""


def _consolidate(cells: Sequence[Cell], records: Mapping[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """The spec's rows in cell-key order, with its parameter columns after ``population``."""
    drop = set(scenario_params())
    rows = []
    for cell in sorted(cells, key=lambda c: c.key):
        row: dict[str, Any] = {}
        for k, v in records[cell.key].items():
            if k in drop:
                continue  # parameter columns come from this spec (an older one may have had others)
            row[k] = v
            if k == "population":
                row.update(cell.params)
        rows.append(row)
    return rows


def _summary(spec: Sweep, rows: pd.DataFrame) -> dict[str, Any]:
    from mpcmerge.sim.summary import summarise

    names = list(spec.param_names)
    groups: list[dict[str, Any]] = []
    parts = [((), rows)] if not names else rows.groupby(names, sort=True)
    for values, g in parts:
        vals = values if isinstance(values, tuple) else (values,)
        s = summarise(g.reset_index(drop=True), n_boot=spec.n_boot, seed=spec.seed)
        groups.append(
            {
                "params": dict(zip(names, vals, strict=True)),
                "n_episodes": len(g),
                "runs": s["runs"],
                "table3": s["table3"],
            }
        )
    return jsonable(
        {
            "n_cells": len(rows),
            "spec": spec.to_json(),
            "params": {n: list(v) for n, v in spec.params.items()},
            "groups": groups,
        }
    )


def run_sweep(
    spec: Sweep,
    out_dir: str | Path,
    *,
    backend: Backend = "process",
    workers: int | None = None,
    address: str | None = None,
    batch_size: int = 1,
    progress: Callable[[int, int], None] | None = None,
) -> SweepResult:
    """Run the cells of ``spec`` not yet finished in ``out_dir``; write the consolidated outputs.

    Parameters
    ----------
    spec
        The grid.
    out_dir
        Output folder (created): ``rows.jsonl``, ``rows.parquet``, ``summary.json``, ``sweep.json``.
    backend
        ``"process"``: a local process pool (``workers`` = 1 runs in this process); ``"ray"``: a
        local Ray instance with ``num_cpus=workers``, or the cluster at ``address``.
    workers
        Parallel episodes (default: every core; with ``address``: the cluster's CPUs).
    address
        Ray only: an existing cluster (``"auto"``, or the ``HOST:PORT`` of its head node).
    batch_size
        Cells of one event run per task (1: finest load balancing; larger cuts the per-task
        overhead; rows are appended when their task finishes).
    progress
        Called with ``(finished cells, cells of the spec)``, first with the cells already finished.

    Returns
    -------
    SweepResult
        The consolidated rows (all cells of the spec, sorted by cell key), the summary and counts.

    Raises
    ------
    ConfigError
        On a bad backend, worker count or batch size, a missing data folder, Ray missing, an
        output folder holding another sweep's rows or in use by another sweep.
    DataFormatError
        If ``rows.jsonl`` has an unreadable line other than the last (a torn last line, from a
        kill in the middle of a write, is dropped and its cell runs again).
    OutputError
        If the output folder cannot be written (read-only, full disk); no partial row or file is
        left behind.
    WorkerError
        If a worker process died (killed, out of memory); the finished rows are kept and a rerun
        resumes.
    """
    import pandas as pd

    from mpcmerge.data.dataset import load_dataset
    from mpcmerge.data.io import read_manifest, write_json, write_parquet

    if backend not in ("process", "ray"):
        raise ConfigError(f"unknown backend {backend!r}; expected 'process' or 'ray'")
    if workers is not None and workers < 1:
        raise ConfigError(f"workers must be at least 1, got {workers}")
    if batch_size < 1:
        raise ConfigError(f"batch_size must be at least 1, got {batch_size}")
    if address is not None and backend != "ray":
        raise ConfigError("--address is for the Ray backend (--backend ray)")
    data = Path(spec.data)
    if not data.is_dir():
        raise ConfigError(
            f"{data}: data folder does not exist (make one with `mpcmerge data simulate --out DIR`)"
        )
    if backend == "ray":
        _import_ray()  # fail before the data are loaded
    ds = load_dataset(data)  # bad data stop before the output folder is touched
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise output_error(out, exc) from exc
    with _locked(out):
        _remove_stale_temps(out)
        manifest = read_manifest(data, verify=False) or {}
        context = {
            "data_key": manifest.get("key"),
            "model_path": spec.model_path,
            "style_model_path": spec.style_model_path,
            "prediction_interval_s": spec.prediction_interval_s,
        }
        _check_context(out, spec, context)
        cells = spec.cells(ds)
        rows_log = _RowLog(out / ROWS_FILE)
        try:
            todo = [c for c in cells if c.key not in rows_log.done]
            n_cells, n_skipped = len(cells), len(cells) - len(todo)
            finished = n_skipped
            if progress is not None:
                progress(finished, n_cells)
            if n_skipped:
                log.info("%s: %d of %d cells already finished", out, n_skipped, n_cells)

            def on_done(records: list[dict[str, Any]]) -> None:
                nonlocal finished
                for rec in records:
                    rows_log.append(rec)
                finished += len(records)
                if progress is not None:
                    progress(finished, n_cells)

            t0 = time.perf_counter()
            chunks = _chunks(todo, batch_size)
            try:
                if chunks and backend == "process":
                    _run_process(chunks, workers or os.cpu_count() or 1, on_done)
                elif chunks:
                    _run_ray(chunks, workers, address, on_done)
            except WorkerError as exc:
                raise WorkerError(
                    f"{exc}: {finished} of {n_cells} cells are finished in {out / ROWS_FILE}; run the "
                    "sweep again to resume"
                ) from exc
            run_s = time.perf_counter() - t0
        finally:
            rows_log.close()
        rows = pd.DataFrame(_consolidate(cells, read_rows(out / ROWS_FILE)))
        summary = _summary(spec, rows)
        write_parquet(rows, out / PARQUET_FILE)
        write_json(summary, out / SUMMARY_FILE)
    return SweepResult(rows, summary, n_cells, n_skipped, len(todo), run_s, out)
