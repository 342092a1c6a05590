"""Corrupted files give a clear error, killed runs lose nothing, failed writes leave nothing behind.

* Corruption (truncated at several points, flipped bits, empty, a file of another kind, another
  format version) of checkpoints, model folders, style models, data folder manifests and
  summaries, and sweep rows: a ModelFormatError / CacheError / DataFormatError naming the file, or
  the documented recovery (a torn last row is dropped and run again; a stale cache is rebuilt).
* Sweeps killed with SIGKILL (the driver with its pool, or one pool worker) resume to the rows of
  an uninterrupted run: the same keys, each once, the same values. ``slow``: 20 random kill points.
* A full disk (ENOSPC simulated at write, fsync and rename; a real full tmpfs when running as root)
  and a read-only folder: an OutputError naming the path, no temporary file, no partial final file.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import random
import re
import shutil
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from mpcmerge.cli import main
from mpcmerge.data.dataset import build_from_tracks, load_dataset
from mpcmerge.data.events import EventConfig
from mpcmerge.data.io import MANIFEST_NAME, atomic_open, write_json, write_parquet
from mpcmerge.exceptions import (
    CacheError,
    ConfigError,
    DataFormatError,
    ModelFormatError,
    MpcMergeError,
    OutputError,
    WorkerError,
)
from mpcmerge.sweep import PARQUET_FILE, ROWS_FILE, Sweep, read_rows, run_sweep
from tests.data.synthetic import merge_scene

ROOT = Path(__file__).resolve().parents[1]
ENOSPC = os.strerror(errno.ENOSPC)  # "No space left on device"


# -- shared fixtures ------------------------------------------------------------------------------


def _tracks() -> pd.DataFrame:
    # two merges 2 m ahead of the ADS (as in tests/test_sweep.py), short episodes
    a = merge_scene(dt=0.1, t_start_lc=8.0, lcd=3.0, duration=20.0, v_hdv=10.0, population="aggressive")
    b = merge_scene(dt=0.1, t_start_lc=8.0, lcd=5.0, duration=20.0, v_hdv=12.5, population="normal")
    return pd.concat([a, b.assign(vehicle_id=b["vehicle_id"] + 10)], ignore_index=True)


def _build(out: Path) -> dict:
    return build_from_tracks(
        _tracks(), out, source="synthetic", source_key="k", event_cfg=EventConfig(boundary_d_m=0.0)
    )


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("files") / "data"
    _build(out)
    return out


GAPS = (2, 4)


def _spec(data_dir, gaps=GAPS) -> Sweep:
    # 2 events × 2 planners × oracle × len(gaps) gaps
    return Sweep(
        data=str(data_dir),
        planners=("rule", "mpc"),
        predictors=("oracle",),
        params={"merge_gap_m": list(gaps)},
        n_boot=50,
    )


def _sweep_argv(data_dir, out, workers: int, gaps=GAPS) -> list[str]:
    return [
        *("sweep", "--data", str(data_dir), "--out", str(out), "--planners", "rule", "mpc"),
        *("--predictors", "oracle", "--param", "merge_gap_m=" + ",".join(map(str, gaps))),
        *("--workers", str(workers), "--n-boot", "50"),
    ]


@pytest.fixture(scope="module")
def reference(data_dir, tmp_path_factory):
    """An uninterrupted sweep, in this process."""
    return run_sweep(_spec(data_dir), tmp_path_factory.mktemp("reference"), workers=1)


def _same_rows(a: pd.DataFrame, b: pd.DataFrame) -> None:
    """Rows equal but for the wall-clock columns (solve times)."""
    cols = [c for c in a.columns if not c.startswith("solve_ms")]
    assert list(a.columns) == list(b.columns)
    pd.testing.assert_frame_equal(a[cols].reset_index(drop=True), b[cols].reset_index(drop=True))


def _temps(folder: Path) -> list[Path]:
    return [p for p in Path(folder).rglob("*") if p.name.endswith(".tmp")]


def _assert_resumed_to_reference(out: Path, reference) -> None:
    """rows.jsonl holds every key of the reference once; rows.parquet equals the reference's."""
    data = (out / ROWS_FILE).read_bytes()
    assert data.endswith(b"\n")
    keys = [json.loads(line)["cell"] for line in data.splitlines()]
    assert sorted(keys) == sorted(reference.rows["cell"])  # the same keys, each once
    _same_rows(pd.read_parquet(out / PARQUET_FILE), reference.rows)
    assert not _temps(out)


def _outcome(fn, *args):
    """``(result, None)``, or ``(None, the exception)`` if ``fn(*args)`` raised one."""
    try:
        return fn(*args), None
    except Exception as exc:  # the caller checks its type
        return None, exc


def _one_line_error(err: str) -> str:
    """The error line of the CLI's stderr (a progress bar or usage may precede it); no traceback."""
    assert "Traceback" not in err
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert lines and re.match(r"mpcmerge( [a-z]+)*: error: ", lines[-1]), err
    return lines[-1]


def _cli(argv: list[str]) -> int:
    """``mpcmerge ARGV`` in this process: its exit status (argparse's usage errors exit 2 too)."""
    try:
        return main(argv)
    except SystemExit as exc:
        return int(exc.code or 0)


# -- simulated full disk ---------------------------------------------------------------------------


def _enospc() -> OSError:
    return OSError(errno.ENOSPC, ENOSPC)


def _fail_nth_fsync(monkeypatch, n: int) -> None:
    """The n-th fsync of a regular file raises ENOSPC (as delayed allocation reports it)."""
    real, count = os.fsync, [0]

    def fsync(fd):
        if stat.S_ISREG(os.fstat(fd).st_mode):
            count[0] += 1
            if count[0] == n:
                raise _enospc()
        return real(fd)

    monkeypatch.setattr(os, "fsync", fsync)


class _FullFile:
    """A file that takes ``budget`` bytes, then writes part of the next chunk and raises ENOSPC."""

    def __init__(self, fh, budget: int) -> None:
        self._fh, self._left = fh, budget

    def write(self, data):
        if len(data) > self._left:
            self._fh.write(data[: self._left])
            self._left = 0
            raise _enospc()
        self._left -= len(data)
        return self._fh.write(data)

    def __getattr__(self, name):
        return getattr(self._fh, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return self._fh.__exit__(*exc)


def _write_text(p: Path) -> None:
    with atomic_open(p, "w") as fh:
        fh.write("| table |\n" * 2000)


def _checkpoint(path: Path) -> None:
    import torch

    from mpcmerge.prediction.models.neural import save_checkpoint

    save_checkpoint({"format": "x", "state_dict": {"w": torch.arange(5000.0)}}, path)


WRITERS = {
    "json": lambda p: write_json({"a": list(range(3000))}, p),
    "parquet": lambda p: write_parquet(pd.DataFrame({"a": np.arange(3000.0)}), p),
    "text": _write_text,
    "checkpoint": _checkpoint,
}


@pytest.mark.parametrize("where", ["write", "fsync", "replace"])
@pytest.mark.parametrize("writer", sorted(WRITERS))
def test_a_full_disk_leaves_the_old_file_and_no_temporary_file(tmp_path, monkeypatch, writer, where):
    target = tmp_path / "out.bin"
    target.write_bytes(b"old")
    if where == "write":
        real = os.fdopen
        monkeypatch.setattr(os, "fdopen", lambda fd, mode="r", *a, **k: _FullFile(real(fd, mode), 100))
    elif where == "fsync":
        _fail_nth_fsync(monkeypatch, 1)
    else:
        monkeypatch.setattr(os, "replace", lambda *a, **k: (_ for _ in ()).throw(_enospc()))
    with pytest.raises(OutputError) as info:
        WRITERS[writer](target)
    monkeypatch.undo()
    err = info.value
    assert isinstance(err, OSError) and isinstance(err, MpcMergeError) and err.errno == errno.ENOSPC
    assert str(target) in str(err) and ENOSPC in str(err) and "\n" not in str(err)
    assert target.read_bytes() == b"old"  # the previous version stays
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.bin"]  # no temporary file


@pytest.mark.parametrize("n", [1, 2, 3, 4])  # tracks.parquet, events.parquet, summary.json, manifest.json
def test_a_data_folder_on_a_full_disk_stays_incomplete(tmp_path, monkeypatch, n):
    out = tmp_path / "data"
    _fail_nth_fsync(monkeypatch, n)
    with pytest.raises(OutputError, match=ENOSPC) as info:
        _build(out)
    monkeypatch.undo()
    name = ["tracks.parquet", "events.parquet", "summary.json", MANIFEST_NAME][n - 1]
    assert str(out / name) in str(info.value)
    assert not (out / MANIFEST_NAME).exists() and not _temps(out)
    with pytest.raises(DataFormatError, match="not a complete mpcmerge data folder"):
        load_dataset(out)
    assert _build(out)["cached"] is False and len(load_dataset(out).events) == 2  # a rerun completes it


def test_models_on_a_full_disk_leave_no_file(tmp_path, monkeypatch, neural, style_model):
    from mpcmerge.style.persistence import save_model

    _fail_nth_fsync(monkeypatch, 1)
    with pytest.raises(OutputError, match=ENOSPC):
        neural["transformer"].save(tmp_path / "m.pt")
    _fail_nth_fsync(monkeypatch, 1)
    with pytest.raises(OutputError, match=ENOSPC):
        save_model(style_model, tmp_path / "style.json")
    assert list(tmp_path.iterdir()) == []


def _fail_rows_write(monkeypatch, n: int) -> None:
    """The n-th write to a rows.jsonl writes half its bytes, then raises ENOSPC."""
    real, count = os.write, [0]

    def write(fd, data):
        name = ""
        with contextlib.suppress(OSError):
            name = os.readlink(f"/proc/self/fd/{fd}")
        if name.endswith(ROWS_FILE):
            count[0] += 1
            if count[0] == n:
                real(fd, bytes(data)[: len(data) // 2])
                raise _enospc()
        return real(fd, data)

    monkeypatch.setattr(os, "write", write)


def test_sweep_rows_on_a_full_disk_keep_whole_lines_and_resume(data_dir, reference, tmp_path, monkeypatch):
    _fail_rows_write(monkeypatch, 3)
    with pytest.raises(OutputError, match=ENOSPC) as info:
        run_sweep(_spec(data_dir), tmp_path, workers=1)
    monkeypatch.undo()
    assert str(tmp_path / ROWS_FILE) in str(info.value)
    data = (tmp_path / ROWS_FILE).read_bytes()
    assert data.count(b"\n") == 2 and data.endswith(b"\n")  # the half line was cut off again
    assert not (tmp_path / PARQUET_FILE).exists() and not _temps(tmp_path)
    resumed = run_sweep(_spec(data_dir), tmp_path, workers=1)
    assert (resumed.n_skipped, resumed.n_run) == (2, 6)
    _assert_resumed_to_reference(tmp_path, reference)


def test_plan_evaluate_on_a_full_disk_is_not_marked_complete(data_dir, tmp_path, monkeypatch, capsys):
    from mpcmerge.sim.outputs import GridSpec, evaluate_to_folder

    spec = GridSpec(planners=("rule",), predictors=("none",), workers=1, n_boot=20, figures=False)
    out = tmp_path / "ev"
    evaluate_to_folder(data_dir, out, spec)
    assert (out / "metrics.json").exists()
    _fail_nth_fsync(monkeypatch, 2)  # episodes.parquet, then table3.json fails
    with pytest.raises(OutputError, match=r"table3\.json"):
        evaluate_to_folder(data_dir, out, spec)
    assert not (out / "metrics.json").exists() and not _temps(out)  # the old marker went first
    _fail_nth_fsync(monkeypatch, 1)
    argv = ["plan", "evaluate", "--data", str(data_dir), "--out", str(out), "--planners", "rule"]
    argv += ["--predictors", "none", "--workers", "1", "--n-boot", "20", "--no-figures"]
    assert _cli(argv) == 2
    line = _one_line_error(capsys.readouterr().err)
    assert str(out / "episodes.parquet") in line and ENOSPC in line
    monkeypatch.undo()
    assert main(argv) == 0 and (out / "metrics.json").exists()


# -- a real full disk and a read-only folder ------------------------------------------------------


@pytest.fixture
def small_disk(tmp_path):
    """A 1 MiB tmpfs, filled up but for a few bytes (root only: mount)."""
    mnt = tmp_path / "small"
    mnt.mkdir()
    if os.geteuid() != 0 or not shutil.which("mount"):
        pytest.skip("mounting a tmpfs needs root")
    res = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mnt)], capture_output=True, check=False
    )
    if res.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs: {res.stderr.decode().strip()}")
    try:
        fd = os.open(mnt / "filler", os.O_WRONLY | os.O_CREAT)
        with contextlib.suppress(OSError):
            while True:
                os.write(fd, b"\0" * 512)
        os.close(fd)
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def test_a_really_full_disk(small_disk, data_dir, capsys):
    with pytest.raises(OutputError, match=ENOSPC):
        write_parquet(pd.DataFrame({"a": np.arange(10000.0)}), small_disk / "t.parquet")
    assert sorted(p.name for p in small_disk.iterdir()) == ["filler"]
    out = small_disk / "sweep"
    assert _cli(_sweep_argv(data_dir, out, 1)) == 2
    assert ENOSPC in _one_line_error(capsys.readouterr().err)
    assert not _temps(small_disk) and not (out / "sweep.json").exists()
    (small_disk / "filler").unlink()
    write_parquet(pd.DataFrame({"a": np.arange(10000.0)}), small_disk / "t.parquet")  # space again


@pytest.fixture
def readonly(tmp_path):
    """A folder with one file that cannot be written: chmod 555, or ``chattr +i`` as root."""
    ro = tmp_path / "ro"
    ro.mkdir()
    (ro / "old.json").write_text("{}")
    if os.geteuid() != 0:
        ro.chmod(0o555)
        try:
            yield ro
        finally:
            ro.chmod(0o755)
        return
    chattr = shutil.which("chattr")
    if chattr is None or subprocess.run([chattr, "+i", str(ro)], capture_output=True, check=False).returncode:
        pytest.skip("root ignores permissions and chattr +i is not available here")
    try:
        yield ro
    finally:
        subprocess.run([chattr, "-i", str(ro)], check=False)


def test_a_read_only_folder(readonly, data_dir, neural, tmp_path, capsys):
    from mpcmerge.sim.outputs import GridSpec, evaluate_to_folder

    before = sorted(readonly.iterdir())
    attempts = {
        readonly / "s.json": lambda: write_json({"a": 1}, readonly / "s.json"),
        readonly / "old.json": lambda: write_json({"a": 1}, readonly / "old.json"),
        readonly / "m.pt": lambda: neural["transformer"].save(readonly / "m.pt"),
        readonly / "d": lambda: _build(readonly / "d" / "data"),
        readonly / ".sweep.lock": lambda: run_sweep(_spec(data_dir), readonly, workers=1),
        readonly / "sub": lambda: run_sweep(_spec(data_dir), readonly / "sub", workers=1),
        readonly / "episodes.parquet": lambda: evaluate_to_folder(
            data_dir, readonly, GridSpec(planners=("rule",), predictors=("none",), workers=1, figures=False)
        ),
    }
    for path, attempt in attempts.items():
        with pytest.raises(OutputError) as info:
            attempt()
        assert info.value.errno in (errno.EACCES, errno.EPERM, errno.EROFS)
        assert str(path) in str(info.value) and "\n" not in str(info.value)
    assert sorted(readonly.iterdir()) == before and (readonly / "old.json").read_text() == "{}"
    assert _cli(_sweep_argv(data_dir, readonly, 1)) == 2
    assert str(readonly) in _one_line_error(capsys.readouterr().err)


# -- corrupted sweep rows ----------------------------------------------------------------------------


def test_rows_cut_anywhere_keep_exactly_the_whole_lines(reference, tmp_path):
    data = (reference.out_dir / ROWS_FILE).read_bytes()
    lines = data.splitlines(keepends=True)
    full = [json.loads(line) for line in lines]
    path = tmp_path / ROWS_FILE
    ends = [i + 1 for i, b in enumerate(data) if b == ord("\n")]
    near_ends = {c for e in [0, *ends] for c in range(e - 25, e + 26) if 0 <= c <= len(data)}
    for cut in sorted(near_ends | set(range(0, len(data), 29))):  # every byte near a line end
        path.write_bytes(data[:cut])
        n = data[:cut].count(b"\n")
        got = read_rows(path)
        assert list(got) == [r["cell"] for r in full[:n]]
        assert all(json.dumps(got[r["cell"]]) == json.dumps(_no_crc(r)) for r in full[:n])


def _no_crc(rec: dict) -> dict:
    return {k: v for k, v in rec.items() if k != "_crc32"}


def test_a_torn_rows_file_resumes_to_the_reference(reference, data_dir, tmp_path):
    data = (reference.out_dir / ROWS_FILE).read_bytes()
    cut = [i + 1 for i, b in enumerate(data) if b == ord("\n")][1] + 40  # inside line 3
    (tmp_path / ROWS_FILE).write_bytes(data[:cut])
    (tmp_path / "sweep.json").write_bytes((reference.out_dir / "sweep.json").read_bytes())
    resumed = run_sweep(_spec(data_dir), tmp_path, workers=1)
    assert resumed.n_skipped == 2
    _assert_resumed_to_reference(tmp_path, reference)


BAD_LINES = {
    "garbage": b"not json at all",
    "binary": b"\x80\x81\xfe\x00\x00",
    "a JSON list": b'["mpc/oracle/h=10.0/e=0", 1]',
    "no cell key": b'{"planner": "mpc", "min_ttc_s": 1.0}',
    "a number as cell": b'{"cell": 5}',
    "the sweep description": json.dumps({"format": "mpcmerge-sweep/1", "context": {}}).encode(),
}


@pytest.mark.parametrize("kind", sorted(BAD_LINES))
def test_a_bad_line_in_the_rows_is_named(reference, tmp_path, kind):
    lines = (reference.out_dir / ROWS_FILE).read_bytes().splitlines(keepends=True)
    path = tmp_path / ROWS_FILE
    path.write_bytes(b"".join([*lines[:3], BAD_LINES[kind] + b"\n", *lines[3:]]))
    with pytest.raises(DataFormatError, match=rf"{ROWS_FILE}: line 4 is not a sweep row") as info:
        read_rows(path)
    assert "\n" not in str(info.value)
    # the same as the last line, without its newline: a torn write, dropped
    path.write_bytes(b"".join(lines) + BAD_LINES[kind])
    assert len(read_rows(path)) == len(lines)


def test_a_row_without_its_check_field_is_refused(reference, tmp_path):
    # a flipped bit in the name "_crc32" once made a line pass as one without a check
    data = (reference.out_dir / ROWS_FILE).read_bytes()
    (tmp_path / ROWS_FILE).write_bytes(data.replace(b'"_crc32":', b'"_crc22":', 1))
    _, exc = _outcome(read_rows, tmp_path / ROWS_FILE)
    assert isinstance(exc, DataFormatError) and "no '_crc32' check field" in str(exc)


def test_flipped_bits_in_the_rows_never_change_a_value(reference, tmp_path):
    data = (reference.out_dir / ROWS_FILE).read_bytes()
    good = read_rows(reference.out_dir / ROWS_FILE)
    path, rnd, errors = tmp_path / ROWS_FILE, random.Random(7), 0
    for _ in range(400):
        flipped = bytearray(data)
        pos = rnd.randrange(len(flipped))
        flipped[pos] ^= 1 << rnd.randrange(8)
        path.write_bytes(bytes(flipped))
        got, exc = _outcome(read_rows, path)
        if exc is not None:
            errors += 1
            assert isinstance(exc, DataFormatError) and "is not a sweep row" in str(exc)
            continue
        # a flip that loads changes no value: the last newline (the last row is then a torn line,
        # run again), an exponent's case (1e-05 and 1E-05 are one number), or a digit beyond a
        # double's precision (two 17-digit decimals can be one double). The rows hold timings, so
        # which of these a drawn position is depends on the machine: only the values are checked.
        if pos == len(data) - 1:
            assert list(got) == list(good)[:-1]
        else:
            assert list(got) == list(good)
        assert all(json.dumps(got[k]) == json.dumps(good[k]) for k in got)
    assert errors >= 390


def test_a_flip_that_changes_no_value_loads_and_one_that_does_is_refused(tmp_path):
    """The CRC-32 is of the row's canonical JSON: a flip that parses to the same values (an
    exponent's e and E differ by one bit) loads those values; any flip that changes one is refused."""
    from mpcmerge.sweep.store import _encode

    line = _encode({"cell": "a", "solve_ms": 1.25e-05, "n": 3})
    path = tmp_path / ROWS_FILE
    exp = line.index(b"e-")
    for pos, harmless in ((exp, True), (exp + 3, False), (line.index(b"3"), False)):
        flipped = bytearray(line)
        flipped[pos] ^= 0x20 if harmless else 0x01
        path.write_bytes(bytes(flipped))
        got, exc = _outcome(read_rows, path)
        if harmless:
            assert exc is None and got == {"a": {"cell": "a", "solve_ms": 1.25e-05, "n": 3}}
        else:
            assert isinstance(exc, DataFormatError) and "CRC-32 does not match" in str(exc)


def test_a_repeated_key_keeps_its_first_row_with_a_warning(reference, data_dir, tmp_path, caplog):
    lines = (reference.out_dir / ROWS_FILE).read_bytes().splitlines(keepends=True)
    (tmp_path / ROWS_FILE).write_bytes(b"".join([*lines, lines[2]]))
    (tmp_path / "sweep.json").write_bytes((reference.out_dir / "sweep.json").read_bytes())
    with caplog.at_level("WARNING", logger="mpcmerge.sweep"):
        again = run_sweep(_spec(data_dir), tmp_path, workers=1)
    assert again.n_run == 0 and "repeated cell key" in caplog.text and "first on line 3" in caplog.text
    _same_rows(again.rows, reference.rows)  # each key once in the consolidated rows


@pytest.mark.parametrize("content", [b"", b'{"format": "mpcmerge-sweep/1", "cont', b"\xff\x00", b"[]"])
def test_a_bad_sweep_description_is_named(reference, data_dir, tmp_path, content):
    (tmp_path / "sweep.json").write_bytes(content)
    with pytest.raises(DataFormatError, match=r"sweep\.json: not a sweep description") as info:
        run_sweep(_spec(data_dir), tmp_path, workers=1)
    assert "\n" not in str(info.value) and not (tmp_path / ROWS_FILE).exists()


# -- corrupted checkpoints, model folders and style models --------------------------------------------


@pytest.fixture(scope="module")
def neural():
    """A tiny transformer and a tiny LSTM (one epoch each)."""
    from mpcmerge.data.events import extract_events
    from mpcmerge.prediction import LSTMConfig, TrainConfig, TransformerConfig, WindowConfig, build_windows
    from mpcmerge.prediction.models.neural import LSTMPredictor, TransformerPredictor
    from tests.prediction import TINY_TRANSFORMER, TINY_WINDOWS, synthetic_tracks

    tracks = synthetic_tracks(6)
    w = build_windows(
        extract_events(tracks, EventConfig(boundary_d_m=0.0)), tracks, WindowConfig(**TINY_WINDOWS)
    )
    ids = np.unique(w.vehicle_id)
    train, val = w.of_vehicles(ids[:4]), w.of_vehicles(ids[4:])
    common = {
        "features": ("ds", "dd", "vs", "v", "d", "p"),
        "train_config": TrainConfig(max_epochs=1, batch_size=64, max_train_windows=None),
        "selection_horizons_s": (1.0,),
    }
    return {
        "transformer": TransformerPredictor.fit(
            train, val, model_config=TransformerConfig(**TINY_TRANSFORMER), **common
        ),
        "lstm": LSTMPredictor.fit(
            train, val, model_config=LSTMConfig(hidden_size=8, n_layers=1, step_embedding=4), **common
        ),
        "val": val,
    }


@pytest.fixture(scope="module")
def style_model():
    from mpcmerge.style import StyleClassifier, k_matrix, truth_labels
    from tests.style.test_synthetic_events import style_events, style_table

    return StyleClassifier(C=0.3, dt_s=0.1).fit(
        k_matrix(style_events(), 12), truth_labels(style_table()["population"])
    )


def _same_predictions(a, b, val) -> bool:
    from mpcmerge.prediction.models.neural import window_p

    p = window_p(val)
    return bool(np.array_equal(a.predict_states(val.inputs, p, 10), b.predict_states(val.inputs, p, 10)))


@pytest.mark.parametrize("kind", ["transformer", "lstm"])
def test_corrupted_checkpoints(neural, style_model, tmp_path, kind):
    import torch

    from mpcmerge.prediction.models.neural import load_predictor
    from mpcmerge.style.persistence import save_model

    pred = neural[kind]
    good = pred.save(tmp_path / "good.pt")
    data = good.read_bytes()
    bad = tmp_path / "bad.pt"

    def refused(content: bytes, match: str = "") -> str:
        bad.write_bytes(content)
        with pytest.raises(ModelFormatError, match=match) as info:
            load_predictor(bad)
        assert str(bad) in str(info.value) and "\n" not in str(info.value)
        return str(info.value)

    for cut in sorted({0, 1, 10, 100, len(data) // 4, len(data) // 2, len(data) - 22, len(data) - 1}):
        refused(data[:cut], "corrupt or truncated")
    refused(b"", "corrupt or truncated")
    rnd, loaded = random.Random(3), 0
    for _ in range(16):  # a flipped bit: refused, or (zip padding, unused header fields) the same model
        flipped = bytearray(data)
        flipped[rnd.randrange(len(data))] ^= 1 << rnd.randrange(8)
        bad.write_bytes(bytes(flipped))
        back, exc = _outcome(load_predictor, bad)
        if exc is not None:
            assert isinstance(exc, ModelFormatError) and str(bad) in str(exc)
            continue
        loaded += 1
        assert _same_predictions(back, pred, neural["val"])
    assert loaded < 8
    ckpt = torch.load(good, weights_only=True)
    ckpt["state_dict"][next(iter(ckpt["state_dict"]))].view(-1)[0] += 1e-3  # an edited weight
    buf = tmp_path / "edited.pt"
    torch.save(ckpt, buf)
    refused(buf.read_bytes(), "checksum mismatch")
    torch.save({**ckpt, "format_version": 2}, buf)
    refused(buf.read_bytes(), "checkpoint format version 2")
    save_model(style_model, tmp_path / "style.json")  # a style model given as a checkpoint
    refused((tmp_path / "style.json").read_bytes(), "not a readable mpcmerge prediction checkpoint")
    with pytest.raises(ModelFormatError, match="a folder, not a checkpoint file"):
        load_predictor(tmp_path)
    with pytest.raises(ModelFormatError, match="does not exist"):
        load_predictor(tmp_path / "none.pt")
    old = {k: v for k, v in torch.load(good, weights_only=True).items() if k != "sha256"}
    torch.save(old, buf)  # written before checkpoints had a digest: still loads
    assert _same_predictions(load_predictor(buf), pred, neural["val"])


@pytest.fixture
def model_folder(neural, tmp_path):
    """The tiny transformer in a folder laid out as by ``predict train`` (index, baselines, manifest)."""
    from mpcmerge.data.io import write_manifest
    from mpcmerge.prediction.config import PipelineConfig
    from mpcmerge.prediction.training.pipeline import INDEX_FORMAT, INDEX_FORMAT_VERSION

    pred = neural["transformer"]
    folder = tmp_path / "models"
    pred.save(folder / "transformer_direct.pt")
    write_json({"cv": {"margins": pred.margins.to_dict()}}, folder / "baselines.json")
    index = {
        "format": INDEX_FORMAT,
        "format_version": INDEX_FORMAT_VERSION,
        "config": PipelineConfig(windows=pred.window_config).to_dict(),
        "models": {"transformer_direct": {"file": "transformer_direct.pt", "conditioned": True}},
        "selection": {},
        "default": "transformer_direct",
    }
    write_json(index, folder / "index.json")
    files = {n: folder / n for n in ("transformer_direct.pt", "baselines.json", "index.json")}
    write_manifest(folder, "k", files, {"kind": INDEX_FORMAT})
    return folder


def _edit_digit(path: Path) -> None:
    """Change one digit of a JSON file: still valid JSON, another value."""
    text = path.read_text()
    i = next(i for i in range(len(text) // 2, len(text)) if text[i] in "123456789")
    path.write_text(text[:i] + str(int(text[i]) - 1) + text[i + 1 :])


CORRUPTIONS = {
    "a truncated checkpoint": (
        "transformer_direct.pt",
        lambda p: p.write_bytes(p.read_bytes()[:999]),
        "corrupt or truncated",
    ),
    "an empty index": ("index.json", lambda p: p.write_bytes(b""), "index.json: not valid JSON"),
    "a truncated index": (
        "index.json",
        lambda p: p.write_bytes(p.read_bytes()[:50]),
        "index.json: not valid JSON",
    ),
    "binary in the index": (
        "index.json",
        lambda p: p.write_bytes(b"\xff\xfe\x00"),
        "index.json: not valid JSON",
    ),
    "an edited index": ("index.json", _edit_digit, "index.json changed after manifest.json"),
    "a truncated baselines file": (
        "baselines.json",
        lambda p: p.write_bytes(p.read_bytes()[:99]),
        "baselines.json: unreadable",
    ),
    "an edited baselines file": ("baselines.json", _edit_digit, "baselines.json changed after manifest.json"),
    "a truncated manifest": (
        MANIFEST_NAME,
        lambda p: p.write_bytes(p.read_bytes()[:30]),
        "manifest.json: not a valid",
    ),
    "a missing checkpoint": ("transformer_direct.pt", lambda p: p.unlink(), "does not exist"),
    "another index version": (
        "index.json",
        lambda p: p.write_text(json.dumps({**json.loads(p.read_text()), "format_version": 2})),
        "version 2",
    ),
}


@pytest.mark.parametrize("case", sorted(CORRUPTIONS))
def test_corrupted_model_folders(model_folder, case):
    from mpcmerge.prediction.training.pipeline import load_default_predictor, load_models

    assert load_models(model_folder).default.name
    name, corrupt, match = CORRUPTIONS[case]
    corrupt(model_folder / name)
    with pytest.raises(ModelFormatError, match=match) as info:
        load_default_predictor(model_folder)
    assert str(model_folder) in str(info.value) and "\n" not in str(info.value)


def test_folders_of_the_wrong_kind(model_folder, data_dir):
    from mpcmerge.prediction.training.pipeline import load_models

    with pytest.raises(ModelFormatError, match=r"index\.json missing"):
        load_models(data_dir)  # a data folder given as the model folder
    with pytest.raises(DataFormatError, match="not a data folder"):
        load_dataset(model_folder)  # and the other way round
    with pytest.raises(ConfigError, match="not a data folder"):
        build_from_tracks(_tracks(), model_folder, source="synthetic", source_key="k")


def test_corrupted_style_models(style_model, neural, tmp_path):
    from mpcmerge.style.persistence import load_model, save_model

    good = save_model(style_model, tmp_path / "good.json")
    data = good.read_bytes()
    bad = tmp_path / "bad.json"
    doc = json.loads(data)
    cuts = (0, 1, 2, 50, len(data) // 2, len(data) - 3, len(data) - 2)  # -1 would cut the final newline only
    cases = [data[:cut] for cut in cuts]
    rnd = random.Random(5)
    for _ in range(40):
        flipped = bytearray(data)
        flipped[rnd.randrange(len(data))] ^= 1 << rnd.randrange(8)
        cases.append(bytes(flipped))
    cases.append(json.dumps({**doc, "format_version": 2}).encode())  # another format version
    cases.append(data.replace(b'"C": 0.3', b'"C": NaN'))  # NaN: never written by save_model
    cases.append(neural["transformer"].save(tmp_path / "m.pt").read_bytes())  # a checkpoint
    for content in cases:
        bad.write_bytes(content)
        with pytest.raises(ModelFormatError) as info:
            load_model(bad)
        assert str(bad) in str(info.value) and "\n" not in str(info.value)
    with pytest.raises(ModelFormatError, match="cannot read"):
        load_model(tmp_path)  # a folder


# -- corrupted data folder caches --------------------------------------------------------------------


@pytest.fixture
def fresh_data(data_dir, tmp_path):
    out = tmp_path / "data"
    shutil.copytree(data_dir, out)
    return out


@pytest.mark.parametrize("cut", [0, 1, 20, 100, -2])  # -1 is the final newline
def test_a_cut_manifest_is_a_cache_error_and_force_rebuilds(fresh_data, cut):
    m = fresh_data / MANIFEST_NAME
    m.write_bytes(m.read_bytes()[:cut])
    with pytest.raises(CacheError, match=rf"{MANIFEST_NAME}: not a valid mpcmerge manifest") as info:
        load_dataset(fresh_data)
    assert "--force" in str(info.value) and "\n" not in str(info.value)
    with pytest.raises(CacheError):
        _build(fresh_data)  # reusing needs the manifest: the error says --force
    build_from_tracks(
        _tracks(), fresh_data, source="s", source_key="k", event_cfg=EventConfig(boundary_d_m=0.0), force=True
    )
    assert len(load_dataset(fresh_data).events) == 2


def test_flipped_bits_in_a_manifest(fresh_data):
    m = fresh_data / MANIFEST_NAME
    data, rnd, original = m.read_bytes(), random.Random(11), load_dataset(fresh_data)
    for _ in range(40):
        flipped = bytearray(data)
        flipped[rnd.randrange(len(data))] ^= 1 << rnd.randrange(8)
        m.write_bytes(bytes(flipped))
        _, exc = _outcome(load_dataset, fresh_data)
        if exc is not None:
            assert isinstance(exc, CacheError | DataFormatError), exc
            assert str(fresh_data) in str(exc) and "\n" not in str(exc)
            continue
        # loaded: the flip hit nothing the folder's meaning depends on (a name of a files entry)
        pd.testing.assert_frame_equal(load_dataset(fresh_data).events, original.events)


def test_another_data_format_version(fresh_data):
    m = fresh_data / MANIFEST_NAME
    m.write_text(json.dumps({**json.loads(m.read_text()), "data_format_version": 2}))
    with pytest.raises(DataFormatError, match=r"data format version 2; .* reads version 1"):
        load_dataset(fresh_data)


@pytest.mark.parametrize("content", [b"", b'{"n_events": 2', b"\x00\x00\x00", b"[1, 2]"])
def test_a_bad_summary_is_named_and_a_rerun_rebuilds(fresh_data, content, caplog):
    (fresh_data / "summary.json").write_bytes(content)
    with pytest.raises(CacheError, match=r"summary\.json: ") as info:
        load_dataset(fresh_data)
    assert "\n" not in str(info.value)
    with caplog.at_level("WARNING", logger="mpcmerge.data"):
        assert _build(fresh_data)["cached"] is False  # rebuilt, not reused
    assert "rebuilding the folder" in caplog.text
    assert load_dataset(fresh_data).summary["n_events"] == 2


@pytest.mark.parametrize("name", ["tracks.parquet", "events.parquet"])
def test_a_changed_table_is_named_and_a_rerun_rebuilds(fresh_data, name):
    p = fresh_data / name
    data = bytearray(p.read_bytes())
    data[len(data) // 2] ^= 0x10
    p.write_bytes(bytes(data))
    with pytest.raises(DataFormatError, match=rf"files changed: {name} changed after manifest.json"):
        load_dataset(fresh_data)
    with pytest.raises(DataFormatError, match=name):
        run_sweep(_spec(fresh_data), fresh_data.parent / "sweep", workers=1)
    assert _build(fresh_data)["cached"] is False and len(load_dataset(fresh_data).events) == 2


# -- killed sweeps ------------------------------------------------------------------------------------


_STARTED: list[subprocess.Popen] = []


@pytest.fixture(autouse=True)
def _reap():
    """Kill and wait for every process a test started and left running (a failed test)."""
    yield
    while _STARTED:
        proc = _STARTED.pop()
        if proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate(timeout=60)


def _start(argv: list[str]) -> subprocess.Popen:
    """``python -m mpcmerge ARGV`` in a session of its own (its pool workers are in its group)."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "mpcmerge", *argv],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        start_new_session=True,
    )
    _STARTED.append(proc)
    return proc


def _rows_done(out: Path) -> int:
    try:
        return (out / ROWS_FILE).read_bytes().count(b"\n")
    except FileNotFoundError:
        return 0


def _wait_for(proc: subprocess.Popen, ready, timeout: float = 120.0) -> bool:
    """Poll ``ready()`` until it holds (True) or the process ends (False)."""
    t0 = time.monotonic()
    while not ready():
        if proc.poll() is not None:
            return False
        if time.monotonic() - t0 > timeout:
            os.killpg(proc.pid, signal.SIGKILL)
            raise AssertionError("the sweep did not get there in time")
        time.sleep(0.005)
    return True


def _kill_group(proc: subprocess.Popen) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGKILL)
    proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGKILL


def _pool_workers(pid: int) -> list[int]:
    """The pool's worker processes of ``pid``: its forked children (the same command line)."""
    try:
        children = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return []
    out = []
    for c in children:
        with contextlib.suppress(OSError):
            if Path(f"/proc/{c}/cmdline").read_bytes() == cmdline:
                out.append(int(c))
    return out


def test_a_killed_sweep_resumes_with_no_lost_and_no_repeated_row(data_dir, reference, tmp_path):
    """Two kill points on one folder, then a resume: the driver with its pool, then one pool worker."""
    out = tmp_path / "sweep"
    # kill 1: `mpcmerge sweep` and its pool (the whole process group) after two rows
    proc = _start(_sweep_argv(data_dir, out, 2))
    assert _wait_for(proc, lambda: _rows_done(out) >= 2)
    _kill_group(proc)
    n1 = _rows_done(out)
    assert 2 <= n1 < 8
    # kill 2: one worker of the resumed run's pool after one more row: the driver stops, exit 2
    proc = _start(_sweep_argv(data_dir, out, 2))
    assert _wait_for(proc, lambda: _rows_done(out) > n1 and len(_pool_workers(proc.pid)) == 2)
    os.kill(_pool_workers(proc.pid)[0], signal.SIGKILL)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 2
    line = _one_line_error(err.decode())
    assert "a worker process died" in line and "run the sweep again to resume" in line
    assert not _pool_workers(proc.pid)
    n2 = _rows_done(out)
    assert n1 < n2 <= 8
    # the resume runs exactly the cells without a row
    resumed = run_sweep(_spec(data_dir), out, workers=2)
    assert (resumed.n_skipped, resumed.n_run) == (n2, 8 - n2)
    _assert_resumed_to_reference(out, reference)


def test_a_worker_error_keeps_the_results_that_finished(monkeypatch):
    from mpcmerge.sweep.backends import _pool_map

    done: list[int] = []
    with pytest.raises(WorkerError, match="a worker process died"):
        _pool_map(_square_or_die, [(i,) for i in range(6)], 2, done.append)
    assert set(done) <= {0, 1, 4, 16, 25}  # whatever finished was handed on; 3 never returned


def _square_or_die(i: int) -> int:
    if i == 3:
        os.kill(os.getpid(), signal.SIGKILL)
    return i * i


def _ray_workers(root: int) -> list[int]:
    """Ray worker processes running a task, descended from ``root``."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        with contextlib.suppress(OSError):
            if not (d / "cmdline").read_bytes().startswith(b"ray::_run_chunk"):
                continue
            pid = int(d.name)
            while pid > 1:
                pid = int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
                if pid == root:
                    out.append(int(d.name))
                    break
    return out


@pytest.mark.slow
@pytest.mark.skipif(
    not __import__("importlib").util.find_spec("ray"),
    reason='ray is not installed (pip install "mpcmerge[distributed]")',
)
@pytest.mark.filterwarnings("ignore:unclosed file:ResourceWarning")
@pytest.mark.filterwarnings(r"ignore:subprocess \d+ is still running:ResourceWarning")
def test_a_killed_ray_worker_is_retried_and_no_row_is_repeated(data_dir, reference, tmp_path):
    killed: list[int] = []

    def kill_one(done: int, total: int) -> None:
        if done >= 2 and not killed:
            for _ in range(400):  # a worker busy with a task (the next one starts at once)
                busy = _ray_workers(os.getpid())
                if busy:
                    os.kill(busy[0], signal.SIGKILL)
                    killed.append(busy[0])
                    return
                time.sleep(0.01)

    result = run_sweep(_spec(data_dir), tmp_path, backend="ray", workers=2, progress=kill_one)
    assert killed and result.n_run == 8
    _assert_resumed_to_reference(tmp_path, reference)


def _in_session(sid: int) -> list[int]:
    """Processes of the session ``sid`` (what a killed ``start_new_session`` process left running)."""
    out = []
    for d in Path("/proc").iterdir():
        with contextlib.suppress(OSError, ValueError, IndexError):
            if d.name.isdigit() and int((d / "stat").read_text().rsplit(")", 1)[1].split()[3]) == sid:
                out.append(int(d.name))
    return out


@pytest.mark.slow
@pytest.mark.skipif(
    not __import__("importlib").util.find_spec("ray"),
    reason='ray is not installed (pip install "mpcmerge[distributed]")',
)
@pytest.mark.filterwarnings("ignore:unclosed file:ResourceWarning")
@pytest.mark.filterwarnings(r"ignore:subprocess \d+ is still running:ResourceWarning")
def test_a_killed_ray_sweep_resumes_on_ray(data_dir, reference, tmp_path):
    out = tmp_path / "sweep"
    proc = _start([*_sweep_argv(data_dir, out, 2), "--backend", "ray"])
    assert _wait_for(proc, lambda: _rows_done(out) >= 2, timeout=300)
    _kill_group(proc)  # the driver and the local Ray instance it started (gcs, raylet, workers)
    n = _rows_done(out)
    deadline = time.monotonic() + 30
    while _in_session(proc.pid) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not _in_session(proc.pid)  # nothing of Ray is left running
    resumed = run_sweep(_spec(data_dir), out, backend="ray", workers=2)
    assert (resumed.n_skipped, resumed.n_run) == (n, 8 - n)
    _assert_resumed_to_reference(out, reference)


@pytest.mark.slow
def test_sweeps_killed_at_20_random_points_resume_to_the_rows_of_an_uninterrupted_run(
    data_dir, tmp_path, capsys
):
    """20 kills at random times (uniform over an uninterrupted run's duration): half kill the driver
    with its pool, half one pool worker; each is resumed and compared with the uninterrupted run."""
    gaps = (1, 2, 3, 4)  # 16 cells
    ref = run_sweep(_spec(data_dir, gaps), tmp_path / "ref", workers=2)
    t0 = time.monotonic()
    proc = _start(_sweep_argv(data_dir, tmp_path / "timed", 2, gaps))
    proc.communicate(timeout=300)
    assert proc.returncode == 0
    duration = time.monotonic() - t0
    rnd = random.Random(2024)
    report = []
    trial = 0
    while len(report) < 20:
        trial += 1
        out = tmp_path / f"kill{trial}"
        target = "driver" if len(report) % 2 == 0 else "worker"
        delay = rnd.uniform(0.0, duration)
        proc = _start(_sweep_argv(data_dir, out, 2, gaps))
        until = time.monotonic() + delay
        _wait_for(proc, lambda until=until: time.monotonic() >= until)
        if target == "worker":  # the first worker alive at the drawn time
            _wait_for(proc, lambda pid=proc.pid: bool(_pool_workers(pid)))
        if proc.poll() is not None:
            proc.communicate()
            continue  # finished before the kill: draw again
        rows_before = _rows_done(out)
        if target == "driver":
            _kill_group(proc)
        else:
            workers = _pool_workers(proc.pid)
            if not workers:
                _kill_group(proc)
                continue
            os.kill(workers[0], signal.SIGKILL)
            _, err = proc.communicate(timeout=60)
            if proc.returncode == 0:
                continue  # the pool had finished its last task
            assert proc.returncode == 2 and "a worker process died" in _one_line_error(err.decode())
        resumed = run_sweep(_spec(data_dir, gaps), out, workers=2)
        _assert_resumed_to_reference(out, ref)
        report.append((target, round(delay, 2), rows_before, resumed.n_skipped))
    with capsys.disabled():
        print(
            f"\nuninterrupted run: {duration:.1f} s; 20 kills "
            "(target, delay s, rows before, skipped on resume):"
        )
        for r in report:
            print("  ", r)
