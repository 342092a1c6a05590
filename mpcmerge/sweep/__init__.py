"""Large closed-loop grids through one interface: ``mpcmerge sweep`` on a process pool or on Ray.

A :class:`Sweep` is the cartesian product events × planners × predictors × horizons × parameters,
where "parameters" are :class:`~mpcmerge.sim.closed_loop.ScenarioConfig` fields given as lists
(``{"merge_gap_m": [1, 2, 4], "v0_mps": [12, 14]}`` → six ADS placements per episode). Every
cell is one :class:`~mpcmerge.sim.evaluate.EpisodeTask` with a stable key (:func:`cell_key`), e.g.
``mpc/oracle/h=10.0/e=17/merge_gap_m=4.0``.

:func:`run_sweep` writes into one output folder:

* ``rows.jsonl``: one line per finished cell, appended (flushed and fsynced) as each cell finishes.
  A rerun reads the finished keys and runs only the rest, so an interrupted sweep resumes without
  redoing finished cells; a partially written last line (a crash mid-write) is dropped. Lines are
  Python's JSON (``Infinity`` for a never-closing TTC, ``NaN`` where a metric is undefined).
* ``rows.parquet`` and ``summary.json``: written atomically at the end, from ``rows.jsonl``, rows
  sorted by cell key: the same rows on either backend, with any number of workers, resumed or not
  (only the wall-clock columns ``solve_ms_*`` vary between runs).
* ``sweep.json``: the data folder's key and the model paths the rows were made with (a rerun with
  another data folder or model into the same folder is refused), the hashes of the code versions
  that wrote rows (a change only warns) and the last run's spec.

The package: :mod:`~mpcmerge.sweep.spec` (the specification and its cells),
:mod:`~mpcmerge.sweep.store` (the rows file), :mod:`~mpcmerge.sweep.backends` (process pool and
Ray), :mod:`~mpcmerge.sweep.run` (:func:`run_sweep`) and :mod:`~mpcmerge.sweep.commands` (the
command line). Importing it is cheap: pandas, the planners and Ray are imported when a sweep runs.
"""

from __future__ import annotations

from mpcmerge.sweep.backends import Backend
from mpcmerge.sweep.commands import add_commands, cmd_sweep
from mpcmerge.sweep.run import SweepResult, run_sweep
from mpcmerge.sweep.spec import Cell, Sweep, cell_key, parse_param, scenario_params
from mpcmerge.sweep.store import CONTEXT_FILE, PARQUET_FILE, ROWS_FILE, SUMMARY_FILE, read_rows

__all__ = [
    "CONTEXT_FILE",
    "PARQUET_FILE",
    "ROWS_FILE",
    "SUMMARY_FILE",
    "Backend",
    "Cell",
    "Sweep",
    "SweepResult",
    "add_commands",
    "cell_key",
    "cmd_sweep",
    "parse_param",
    "read_rows",
    "run_sweep",
    "scenario_params",
]
