"""Determinism: the same inputs and seed give byte-identical outputs, whatever runs them.

Every stage is run twice into two folders and the folders are compared file by file. One of the
two runs is the command line in a fresh interpreter with another ``PYTHONHASHSEED`` wherever that
is cheap (the data, the style models, the training): nothing may depend on the order of a set of
strings. The closed loops run on one process and on process pools (whose workers take the tasks
in whatever order they finish), the sweeps on the process pool and on Ray.

A file is compared byte for byte unless it records how long something took. Such files are parsed
and compared with those fields masked (and nothing else); the fields are wall-clock or CPU times,
which no seed fixes:

* data folder ``summary.json``: ``wall_s`` and ``sim_wall_s`` (the build's and SUMO's wall time);
  SUMO's own files in ``sumo/``: its ``generated on`` timestamp, the folder's absolute path, the
  clock attributes of ``<performance>`` in ``statistics.xml`` and the log's load time in ms;
* prediction checkpoints (``*.pt``): ``train_summary.wall_s``, ``train_summary.cpu_s``, each
  epoch's ``train_summary.history[].wall_s`` and the checkpoint's ``sha256`` of its own content
  (which covers those times). A checkpoint is compared by loading it, masking those fields and
  saving it again: ``torch.save`` writes the same bytes for the same content, so the rest of the
  checkpoint (every tensor of the state dict, the normaliser, the margins, the losses of every
  epoch) is byte-identical. ``index.json``: ``wall_s`` (per stage), ``models.*.train_wall_s`` and
  ``models.*.fit_cpu_s``; ``manifest.json``: the SHA-256 of the files that hold those times;
  ``metrics.json`` of ``predict evaluate``: ``wall_s``;
* closed-loop rows (``episodes.parquet``, sweep rows): ``solve_ms_median`` and ``solve_ms_p99``,
  the measured solve times (the planners decide by iteration budgets, not by the clock:
  ``make_planner`` turns the wall-clock guard off); the summaries' ``runs[].solve_ms`` of them;
* co-simulation ``metrics.json``: ``wall_s``, ``runs[].wall_s`` and ``runs[].step_ms`` (the
  planner's measured step times);
* sweep ``rows.jsonl``: the order of its lines, which is the order the cells finished in (the
  file is an append-only log that a crash leaves resumable), so its lines are compared sorted,
  and each line's ``_crc32``, a checksum of the line with its solve times.

Besides those, ``metrics.json`` of ``plan evaluate`` records the ``--workers`` option it was run
with (``config.workers``): masked when a run on one process is compared with a pool's. Absolute
paths of the run's own folder (``config.data``, ``config.model``, ...) are replaced by a token when
two folders are compared.

The fast tests use tiny inputs; ``test_pipeline_on_sumo_data_is_identical`` (slow) runs the whole
chain on a simulated data folder twice, a fresh interpreter per command (hash seed 1 in the first
chain, 2 in the second), and the Ray backend's sweeps are in
``test_sweep_on_ray_and_the_process_pool_is_identical`` (slow).
"""

from __future__ import annotations

import importlib.util
import io
import json
import os
import re
import subprocess
import sys
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import pandas as pd
import pytest

from mpcmerge.cli import main
from mpcmerge.data.dataset import build_from_tracks, load_dataset, simulate_dataset
from mpcmerge.data.events import EventConfig
from mpcmerge.data.sumo.scenario import ScenarioConfig
from tests.data.synthetic import merge_scene
from tests.prediction import synthetic_folder
from tests.style.test_synthetic_events import style_tracks

REPO = Path(__file__).resolve().parents[1]
HAVE_RAY = importlib.util.find_spec("ray") is not None
MASK = "<masked>"
ROOT = "<root>"

DATA_TIMES = ("wall_s", "sim_wall_s")
"""``summary.json`` of a data folder: the build's and SUMO's wall time."""
CHECKPOINT_TIMES = ("wall_s", "cpu_s")
"""``train_summary`` of a checkpoint (and ``wall_s`` of each of its ``history`` entries)."""
INDEX_TIMES = ("wall_s", "train_wall_s", "fit_cpu_s")
"""``index.json`` of a model folder."""
SOLVE_TIMES = ("solve_ms_median", "solve_ms_p99", "solve_ms")
"""Closed-loop rows and their summaries: measured solve times."""
COSIM_TIMES = ("wall_s", "step_ms")
"""Co-simulation ``metrics.json``: wall times and measured step times."""
EVALUATION_TIMES = ("wall_s",)
"""``metrics.json`` of ``predict evaluate``: its wall time."""

TRAIN_CONFIG = {
    "split": [0.4, 0.2, 0.2, 0.2],
    # 10 s ahead: the MPC's horizon, so that the closed loops below can use the model
    "windows": {"window_choices_s": [1.0, 2.0], "horizon_s": 10.0, "anchor_step_s": 1.0},
    "interaction": {"d_model": 16, "n_heads": 2, "n_encoder_layers": 1, "d_ff": 32, "n_modes": 3},
    "per_style": False,
    "train_lstm": False,
    "train": {"max_epochs": 2, "batch_size": 64, "max_train_windows": None},
    "selection_horizons_s": [1.0, 3.0],
}
"""The default interaction transformer, tiny, two epochs."""


# -- running -----------------------------------------------------------------------------------


def _other_hash_seed() -> str:
    """A ``PYTHONHASHSEED`` other than this interpreter's (when it has a fixed one)."""
    try:
        mine = int(os.environ.get("PYTHONHASHSEED", ""))
    except ValueError:
        mine = -1  # random (unset or "random"): any fixed value differs almost surely
    return str(mine + 1 if mine >= 0 else 1)


def _cli(argv: Iterable[str], timeout_s: float = 900.0, hash_seed: str | None = None) -> None:
    """``python -m mpcmerge ARGV`` in a fresh interpreter with another hash seed; it must succeed."""
    env = {**os.environ, "PYTHONHASHSEED": hash_seed or _other_hash_seed()}
    proc = subprocess.run(
        [sys.executable, "-m", "mpcmerge", *map(str, argv)],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout_s,
        check=False,
    )
    assert proc.returncode == 0, f"mpcmerge {' '.join(map(str, argv))} failed:\n{proc.stderr[-3000:]}"


def _run(argv: Iterable[str]) -> None:
    """``mpcmerge ARGV`` in this process; it must succeed."""
    assert main([str(a) for a in argv]) == 0


# -- comparing ---------------------------------------------------------------------------------


def _mask(obj: Any, keys: Iterable[str]) -> Any:
    """``obj`` with the value of every key in ``keys`` (at any depth) replaced by :data:`MASK`."""
    keys = frozenset(keys)
    if isinstance(obj, Mapping):
        return {k: MASK if k in keys else _mask(v, keys) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return type(obj)(_mask(v, keys) for v in obj)
    return obj


def _json_text(path: Path, root: Path, keys: Iterable[str] = ()) -> str:
    """A JSON file's content, ``root`` replaced by :data:`ROOT` and ``keys`` masked, as canonical text."""
    doc = json.loads(path.read_text().replace(str(root), ROOT))
    return json.dumps(_mask(doc, keys), indent=1, sort_keys=True, allow_nan=True)


def _table_bytes(table: Any) -> bytes:
    import pyarrow.parquet as pq

    buf = io.BytesIO()
    pq.write_table(table, buf, compression="zstd", write_statistics=True)
    return buf.getvalue()


def _same_parquet(a: Path, b: Path, masked: Iterable[str]) -> None:
    """The same schema, and the same bytes of every column but ``masked``."""
    import pyarrow.parquet as pq

    ta, tb = pq.read_table(a), pq.read_table(b)
    assert ta.schema.equals(tb.schema, check_metadata=True), f"{a.name}: schemas differ"
    keep = [c for c in ta.column_names if c not in set(masked)]
    assert len(keep) < len(ta.column_names) or not list(masked), f"{a.name}: nothing masked"
    assert _table_bytes(ta.select(keep)) == _table_bytes(tb.select(keep)), f"{a.name}: content differs"


def _checkpoint_bytes(path: Path) -> bytes:
    """A checkpoint saved again with its time fields masked (see the module docstring)."""
    import torch

    ck = torch.load(path, map_location="cpu", weights_only=True)
    summary = dict(ck["train_summary"])
    for key in CHECKPOINT_TIMES:
        summary[key] = MASK
    summary["history"] = [{**h, "wall_s": MASK} for h in summary["history"]]
    ck = {**ck, "train_summary": summary}
    if "sha256" in ck:
        ck["sha256"] = MASK
    buf = io.BytesIO()
    torch.save(ck, buf)
    return buf.getvalue()


def _same_checkpoint(a: Path, b: Path) -> None:
    import torch

    sa = torch.load(a, map_location="cpu", weights_only=True)["state_dict"]
    sb = torch.load(b, map_location="cpu", weights_only=True)["state_dict"]
    assert list(sa) == list(sb)
    for name in sa:
        assert sa[name].dtype == sb[name].dtype and torch.equal(sa[name], sb[name]), f"{a.name}: {name}"
    assert _checkpoint_bytes(a) == _checkpoint_bytes(b), f"{a.name}: checkpoints differ"


_SUMO_CLOCK = re.compile(
    r"\b(clockBegin|clockEnd|clockDuration|traciDuration|realTimeFactor|vehicleUpdatesPerSecond|"
    r'personUpdatesPerSecond)="[^"]*"'
)


def _sumo_text(path: Path, root: Path) -> str:
    """A file SUMO wrote, without its timestamp, the folder's path and its clock readings."""
    text = path.read_text().replace(str(root), ROOT)
    text = re.sub(r"generated on \S+", "generated on <time>", text)
    text = re.sub(r"\(\d+ms\)", "(<ms>)", text)
    return _SUMO_CLOCK.sub(r'\1="<clock>"', text)


Comparer = Callable[[Path, Path], None]


def _same_folder(
    a: Path,
    b: Path,
    *,
    json_masks: Mapping[str, Iterable[str]] | None = None,
    parquet_masks: Mapping[str, Iterable[str]] | None = None,
    special: Mapping[str, Comparer] | None = None,
    roots: tuple[Path, Path] | None = None,
) -> list[str]:
    """Compare every file of two output folders; return the files compared (relative paths).

    A file is compared byte for byte unless it is in ``json_masks`` (parsed, those keys masked at
    any depth, the folder's path replaced), in ``parquet_masks`` (those columns left out) or in
    ``special`` (a comparer of its own; a key ending in ``/*`` applies to every file under it, or
    ``*.ext`` to every file with that suffix). ``roots``: the runs' folders whose paths JSON
    files may record (default ``a`` and ``b``).
    """
    json_masks, parquet_masks, special = json_masks or {}, parquet_masks or {}, special or {}
    root_a, root_b = roots or (a, b)
    files_a = sorted(p.relative_to(a).as_posix() for p in a.rglob("*") if p.is_file())
    files_b = sorted(p.relative_to(b).as_posix() for p in b.rglob("*") if p.is_file())
    assert files_a == files_b, f"different files: {sorted(set(files_a) ^ set(files_b))}"

    def comparer(rel: str) -> Comparer | None:
        for pattern, fn in special.items():
            if (
                rel == pattern
                or (pattern.endswith("/*") and rel.startswith(pattern[:-1]))
                or (pattern.startswith("*.") and rel.endswith(pattern[1:]))
            ):
                return fn
        return None

    for rel in files_a:
        fa, fb = a / rel, b / rel
        fn = comparer(rel)
        if fn is not None:
            fn(fa, fb)
        elif rel in json_masks:
            assert _json_text(fa, root_a, json_masks[rel]) == _json_text(fb, root_b, json_masks[rel]), rel
        elif rel in parquet_masks:
            _same_parquet(fa, fb, parquet_masks[rel])
        else:
            assert fa.read_bytes() == fb.read_bytes(), f"{rel} differs"
    return files_a


def _same_manifest(timed: Iterable[str]) -> Comparer:
    """``manifest.json`` equal but for the hashes of the files ``timed`` (which record times)."""
    timed = set(timed)

    def compare(a: Path, b: Path) -> None:
        docs = []
        for p in (a, b):
            doc = json.loads(p.read_text())
            for info in doc["files"].values():
                if info["path"] in timed:
                    info["sha256"] = MASK
            docs.append(json.dumps(doc, sort_keys=True))
        assert docs[0] == docs[1], "manifest.json differs"

    return compare


def test_the_comparison_sees_every_difference_outside_the_masked_fields(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    for root, speed, wall in ((a, 1.0, 3.0), (b, 1.0, 4.0)):
        root.mkdir()
        (root / "m.json").write_text(
            json.dumps({"data": str(root / "d"), "runs": [{"v": speed, "wall_s": wall}]})
        )
        pd.DataFrame({"v": [speed, 2.0], "solve_ms_p99": [wall, 1.0]}).to_parquet(root / "r.parquet")
    masks = {"json_masks": {"m.json": ["wall_s"]}, "parquet_masks": {"r.parquet": ["solve_ms_p99"]}}
    assert _same_folder(a, b, **masks) == ["m.json", "r.parquet"]  # paths and times masked
    with pytest.raises(AssertionError, match=r"m\.json"):
        _same_folder(a, b, parquet_masks=masks["parquet_masks"])  # the time is not masked
    (b / "m.json").write_text((b / "m.json").read_text().replace('"v": 1.0', '"v": 1.0000001'))
    with pytest.raises(AssertionError, match=r"m\.json"):
        _same_folder(a, b, **masks)
    (b / "m.json").write_text((a / "m.json").read_text().replace(str(a), str(b)))
    pd.DataFrame({"v": [1.0, 2.0 + 1e-15], "solve_ms_p99": [4.0, 1.0]}).to_parquet(b / "r.parquet")
    with pytest.raises(AssertionError, match="content differs"):
        _same_folder(a, b, **masks)
    (b / "extra.txt").write_text("")
    with pytest.raises(AssertionError, match="different files"):
        _same_folder(a, b, **masks)


# -- 1. data -----------------------------------------------------------------------------------

DATA_SEED, DATA_MINUTES = 7, 1.5  # about 100 vehicles, 5 merge events, a few seconds of SUMO


def _same_data_folder(a: Path, b: Path) -> list[str]:
    def sumo(fa: Path, fb: Path) -> None:
        assert _sumo_text(fa, a) == _sumo_text(fb, b), f"{fa.name} differs"

    return _same_folder(a, b, json_masks={"summary.json": DATA_TIMES}, special={"sumo/*": sumo})


def test_data_simulate_gives_byte_identical_tracks_and_events(tmp_path):
    a, b = tmp_path / "run_a", tmp_path / "run_b"
    simulate_dataset(a, ScenarioConfig(minutes=DATA_MINUTES, seed=DATA_SEED))
    _cli(["data", "simulate", "--out", b, "--seed", DATA_SEED, "--minutes", DATA_MINUTES])
    assert len(load_dataset(a).events) >= 3
    files = _same_data_folder(a, b)
    # tracks, events and the manifest (their hashes) byte for byte; the routes, network and
    # SUMO's statistics (teleports, collisions, trip statistics) but for SUMO's clock
    assert {"tracks.parquet", "events.parquet", "manifest.json", "sumo/merge.rou.xml"} <= set(files)
    assert {"sumo/merge.net.xml", "sumo/statistics.xml", "sumo/sumo.log"} <= set(files)


# -- 2. style ----------------------------------------------------------------------------------

STYLE_MODELS = (
    "clusterer_paper.json",
    "clusterer_better.json",
    "classifier_clusters.json",
    "classifier_truth.json",
)


def test_style_fit_gives_byte_identical_model_files(tmp_path):
    data = tmp_path / "data"
    build_from_tracks(
        style_tracks(8, 8), data, source="synthetic", source_key="k", event_cfg=EventConfig(boundary_d_m=0.0)
    )
    argv = ["style", "evaluate", "--data", data, "--max-time-s", "0.5", "--repeats", "20"]
    _run([*argv, "--out", tmp_path / "run_a"])
    _cli([*argv, "--out", tmp_path / "run_b"])
    files = _same_folder(tmp_path / "run_a", tmp_path / "run_b")  # every file byte for byte
    assert set(STYLE_MODELS) | {"metrics.json", "accuracy_vs_time.png", "clusters.png"} == set(files)


# -- 3. training -------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tiny model folder trained in this process (also the closed loops' transformer)."""
    root = tmp_path_factory.mktemp("determinism_train")
    data = synthetic_folder(root / "data", n_events=10)
    cfg = root / "train.json"
    cfg.write_text(json.dumps(TRAIN_CONFIG))
    argv = ["predict", "train", "--data", data, "--config", cfg, "--quiet"]
    _run([*argv, "--out", root / "run_a"])
    return root, argv


def test_training_on_cpu_gives_identical_checkpoints(trained):
    root, argv = trained
    a, b = root / "run_a", root / "run_b"
    _cli([*argv, "--out", b])
    timed = ["transformer.pt", "index.json"]
    files = _same_folder(
        a,
        b,
        json_masks={"index.json": INDEX_TIMES},
        special={"*.pt": _same_checkpoint, "manifest.json": _same_manifest(timed)},
    )
    assert set(files) == {*timed, "baselines.json", "manifest.json"}


def test_a_forecast_does_not_depend_on_what_the_process_forecast_before(trained):
    # each batch shape's first batch runs the eager network (and compiles it), later ones the
    # trace: a closed loop's numbers must not depend on which task a worker happened to run first
    import numpy as np

    from mpcmerge.prediction.models.fit import thread_limit
    from mpcmerge.prediction.models.neural import load_predictor

    root, _ = trained
    rng = np.random.default_rng(0)

    fresh = load_predictor(root / "run_a" / "transformer.pt")

    def windows(n: int) -> np.ndarray:
        t = fresh.input_step_s * np.arange(fresh.window_config.max_window_steps)
        v = 15.0 + rng.uniform(-2.0, 2.0, (n, 1))
        d = np.repeat(rng.uniform(-3.0, 1.0, (n, 1)), len(t), axis=1)
        return np.stack([100.0 + v * t, d, np.repeat(v, len(t), axis=1), np.repeat(v, len(t), axis=1)], -1)

    batches = [windows(n) for n in (1, 3)]
    with thread_limit(1):  # as in the closed loops
        first, again, later = ([fresh.forecast_windows(w, None, None, 50) for w in batches] for _ in range(3))
        other = load_predictor(root / "run_a" / "transformer.pt")
        other.forecast_windows(windows(2), None, None, 50)  # another process's history
        reverse = [other.forecast_windows(w, None, None, 50) for w in reversed(batches)][::-1]
    for runs in zip(first, again, later, reverse, strict=True):
        for key in runs[0]:
            for r in runs[1:]:
                assert np.array_equal(runs[0][key], r[key]), key


# -- 4. plan evaluate --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def replay_data(tmp_path_factory):
    """Two recorded merges 2 m ahead of the ADS (as in tests/sim/test_evaluate.py)."""
    a = merge_scene(dt=0.1, t_start_lc=8.0, lcd=3.0, duration=20.0, v_hdv=10.0, population="aggressive")
    b = merge_scene(dt=0.1, t_start_lc=8.0, lcd=5.0, duration=20.0, v_hdv=12.5, population="normal")
    b = b.assign(vehicle_id=b["vehicle_id"] + 10)
    out = tmp_path_factory.mktemp("determinism_replay") / "data"
    build_from_tracks(
        pd.concat([a, b], ignore_index=True),
        out,
        source="synthetic",
        source_key="k",
        event_cfg=EventConfig(boundary_d_m=0.0),
    )
    return out


def _same_plan_folder(
    a: Path, b: Path, *, workers_differ: bool = False, roots: tuple[Path, Path] | None = None
) -> list[str]:
    metrics = [*SOLVE_TIMES, "workers"] if workers_differ else SOLVE_TIMES
    return _same_folder(
        a,
        b,
        json_masks={"metrics.json": metrics},
        parquet_masks={"episodes.parquet": SOLVE_TIMES},
        roots=roots,
    )


def test_plan_evaluate_is_identical_on_one_process_and_on_the_pool(replay_data, trained, tmp_path):
    root, _ = trained
    argv = [
        "plan", "evaluate", "--data", replay_data, "--planners", "rule", "mpc", "--predictors", "none",
        "transformer", "--model", root / "run_a", "--n-boot", "50", "--no-figures",
    ]  # fmt: skip
    one, pool, pool_again = tmp_path / "one", tmp_path / "pool", tmp_path / "pool_again"
    _run([*argv, "--workers", "1", "--out", one])
    _run([*argv, "--workers", "2", "--out", pool])
    _run([*argv, "--workers", "2", "--out", pool_again])
    files = _same_plan_folder(pool, pool_again)
    assert set(files) == {"episodes.parquet", "metrics.json", "table3.json", "table3.md"}
    _same_plan_folder(one, pool, workers_differ=True)
    rows = pd.read_parquet(one / "episodes.parquet")
    assert set(rows["predictor"]) == {"none", "transformer"} and len(rows) == 8


# -- 5. co-simulation --------------------------------------------------------------------------

COSIM_FAST = {"minutes": 1.75, "warmup_s": 25.0}  # 5 encounters, one with a merge (seed 42)


def _same_cosim_folder(a: Path, b: Path, roots: tuple[Path, Path] | None = None) -> list[str]:
    return _same_folder(a, b, json_masks={"metrics.json": COSIM_TIMES}, roots=roots)


def test_cosim_is_identical(tmp_path):
    from mpcmerge.sim.cosim import CosimConfig
    from mpcmerge.sim.cosim_outputs import cosim_to_folder

    cfg = CosimConfig(**COSIM_FAST)
    for name in ("run_a", "run_b"):
        metrics, _ = cosim_to_folder(tmp_path / name, cfg, ["mpc"], ["none"])
    assert metrics["runs"][0]["n_encounters"] >= 3 and metrics["runs"][0]["n_encounters_with_merge"] >= 1
    files = _same_cosim_folder(tmp_path / "run_a", tmp_path / "run_b")
    assert {"encounters.parquet", "series.parquet", "metrics.json"} <= set(files)
    assert {"figures/min_ttc.png", "figures/speed_profiles.png"} <= set(files)


# -- 6. sweeps ---------------------------------------------------------------------------------

ROW_MASKS = (*SOLVE_TIMES, "_crc32")


def _row_lines(path: Path, root: Path) -> list[str]:
    """The lines of ``rows.jsonl`` with their times masked, sorted (see the module docstring)."""
    lines = path.read_text().replace(str(root), ROOT).splitlines()
    rows = [_mask(json.loads(line), ROW_MASKS) for line in lines if line.strip()]
    return sorted(json.dumps(r, allow_nan=True) for r in rows)


def _same_sweep_folder(a: Path, b: Path, roots: tuple[Path, Path] | None = None) -> list[str]:
    root_a, root_b = roots or (a, b)

    def rows_log(fa: Path, fb: Path) -> None:
        assert _row_lines(fa, root_a) == _row_lines(fb, root_b), "rows.jsonl differs"

    return _same_folder(
        a,
        b,
        json_masks={"summary.json": SOLVE_TIMES, "sweep.json": ()},
        parquet_masks={"rows.parquet": SOLVE_TIMES},
        special={"rows.jsonl": rows_log},
        roots=roots,
    )


def _sweep_argv(data: Path, model: Path) -> list[Any]:
    # 2 events x mpc x (oracle, transformer) x 2 gaps = 8 cells; one cell per task, so that a
    # worker's first task may or may not use the transformer
    return [
        "sweep", "--data", data, "--planners", "mpc", "--predictors", "oracle", "transformer",
        "--model", model, "--param", "merge_gap_m=2,4", "--n-boot", "50",
    ]  # fmt: skip


def test_sweep_on_one_process_and_on_the_pool_is_identical(replay_data, trained, tmp_path):
    root, _ = trained
    argv = _sweep_argv(replay_data, root / "run_a")
    _run([*argv, "--backend", "process", "--workers", "1", "--out", tmp_path / "one"])
    _run([*argv, "--backend", "process", "--workers", "2", "--out", tmp_path / "pool"])
    files = _same_sweep_folder(tmp_path / "one", tmp_path / "pool")
    assert {"rows.jsonl", "rows.parquet", "summary.json", "sweep.json"} <= set(files)
    assert len(pd.read_parquet(tmp_path / "one" / "rows.parquet")) == 8


# -- slow: the Ray backend, the co-simulation's pool, the whole chain on SUMO data -------------


@pytest.mark.slow
@pytest.mark.skipif(not HAVE_RAY, reason='ray is not installed (pip install "mpcmerge[distributed]")')
# Ray's node start-up leaves /dev/null handles and its monitor subprocesses to the garbage collector
@pytest.mark.filterwarnings("ignore:unclosed file:ResourceWarning")
@pytest.mark.filterwarnings(r"ignore:subprocess \d+ is still running:ResourceWarning")
def test_sweep_on_ray_and_the_process_pool_is_identical(replay_data, trained, tmp_path):
    root, _ = trained
    argv = _sweep_argv(replay_data, root / "run_a")
    _run([*argv, "--backend", "process", "--workers", "2", "--out", tmp_path / "pool"])
    _run([*argv, "--backend", "process", "--workers", "2", "--out", tmp_path / "pool_again"])
    _same_sweep_folder(tmp_path / "pool", tmp_path / "pool_again")
    for name, batch in (("ray", "1"), ("ray_again", "1"), ("ray_batched", "2")):
        _run([*argv, "--backend", "ray", "--workers", "2", "--batch-size", batch, "--out", tmp_path / name])
        _same_sweep_folder(tmp_path / "pool", tmp_path / name)


@pytest.mark.slow
def test_cosim_command_is_identical_on_one_process_and_on_the_pool(tmp_path):
    argv = ["cosim", "--minutes", "3.1", "--planners", "sumo", "rule", "mpc", "--predictors", "none", "cv"]
    _run([*argv, "--workers", "1", "--out", tmp_path / "one"])
    _cli([*argv, "--workers", "2", "--out", tmp_path / "pool"])
    files = _same_cosim_folder(tmp_path / "one", tmp_path / "pool")
    assert {"encounters.parquet", "series.parquet", "metrics.json"} <= set(files)


def _pipeline(root: Path, train_config: Path, hash_seed: str) -> dict[str, Path]:
    """The chain of commands on a simulated data folder, each in a fresh interpreter."""
    data, style, models = root / "data", root / "style", root / "models"
    classifier = style / "classifier_clusters.json"
    plan = ["plan", "evaluate", "--data", data, "--events", "4", "--model", models, "--n-boot", "50"]
    grid = ["--planners", "rule", "mpc", "cmpc", "--predictors", "none", "cv", "transformer"]
    sweep = [
        "sweep", "--data", data, "--events", "3", "--planners", "rule", "mpc",
        "--predictors", "oracle", "transformer", "--model", models, "--param", "merge_gap_m=2,4",
        "--n-boot", "50",
    ]  # fmt: skip
    train = ["predict", "train", "--data", data, "--out", models, "--config", train_config, "--quiet"]
    peval = ["predict", "evaluate", "--data", data, "--model", models, "--bootstrap", "50", "--quiet"]
    recorded = ["--traffic", "recorded", "--planners", "mpc", "--predictors", "cv", "transformer"]
    cosim = [
        "cosim", "--minutes", "3.1", "--planners", "sumo", "mpc", "cmpc", "--predictors", "cv",
        "transformer", "--model", models, "--style-model", classifier, "--workers", "2",
    ]  # fmt: skip
    steps: list[tuple[str, list[Any]]] = [
        ("data", ["data", "simulate", "--out", data, "--seed", "7", "--minutes", "2.5"]),
        ("style", ["style", "evaluate", "--data", data, "--out", style, "--repeats", "20"]),
        ("models", train),
        ("peval", [*peval, "--out", root / "peval"]),
        ("plan1", [*plan, *grid, "--style-model", classifier, "--workers", "1", "--out", root / "plan1"]),
        ("plan2", [*plan, *grid, "--style-model", classifier, "--workers", "2", "--out", root / "plan2"]),
        ("planrec", [*plan, *recorded, "--prediction-interval", "0.5", "--no-figures", "--workers", "2",
                     "--out", root / "planrec"]),
        ("cosim", [*cosim, "--out", root / "cosim"]),
        ("sweep", [*sweep, "--backend", "process", "--workers", "2", "--out", root / "sweep"]),
        ("sweep_ray", [*sweep, "--backend", "ray", "--workers", "2", "--batch-size", "2",
                       "--out", root / "sweep_ray"]),
    ]  # fmt: skip
    for name, argv in steps:
        if name != "sweep_ray" or HAVE_RAY:
            _cli(argv, timeout_s=1800, hash_seed=hash_seed)
    return {name: root / name for name, _ in steps if (root / name).exists()}


@pytest.mark.slow
def test_pipeline_on_sumo_data_is_identical(tmp_path):
    cfg = tmp_path / "train.json"
    cfg.write_text(json.dumps({**TRAIN_CONFIG, "decoding_modes": ["direct"]}))  # and the previous model
    a, b = _pipeline(tmp_path / "run_a", cfg, "1"), _pipeline(tmp_path / "run_b", cfg, "2")
    assert a.keys() == b.keys()
    roots = (tmp_path / "run_a", tmp_path / "run_b")
    timed = ["transformer.pt", "transformer_direct.pt", "index.json"]
    _same_data_folder(a["data"], b["data"])
    _same_folder(a["style"], b["style"])
    _same_folder(
        a["models"],
        b["models"],
        json_masks={"index.json": INDEX_TIMES},
        special={"*.pt": _same_checkpoint, "manifest.json": _same_manifest(timed)},
        roots=roots,
    )
    _same_folder(a["peval"], b["peval"], json_masks={"metrics.json": EVALUATION_TIMES}, roots=roots)
    for name in ("plan1", "plan2", "planrec"):
        _same_plan_folder(a[name], b[name], roots=roots)
    _same_plan_folder(a["plan1"], a["plan2"], workers_differ=True)
    _same_cosim_folder(a["cosim"], b["cosim"], roots=roots)
    for name in ("sweep", "sweep_ray"):
        if name in a:
            _same_sweep_folder(a[name], b[name], roots=roots)
            _same_sweep_folder(a["sweep"], a[name], roots=(roots[0], roots[0]))
