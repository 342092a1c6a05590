"""The rows file of a sweep: one JSON line per finished cell (append, fsync, resume), lock, context."""

from __future__ import annotations

import contextlib
import json
import logging
import os
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any, Protocol

from mpcmerge.exceptions import ConfigError, DataFormatError

log = logging.getLogger(__name__)

ROWS_FILE = "rows.jsonl"
"""One JSON line per finished cell, appended as cells finish."""
PARQUET_FILE = "rows.parquet"
"""The consolidated rows (sorted by cell key)."""
SUMMARY_FILE = "summary.json"
""":func:`~mpcmerge.sim.evaluate.summarise` per parameter combination."""
CONTEXT_FILE = "sweep.json"
"""What the rows were made from (data key, models) and the last run's spec."""
_LOCK_FILE = ".sweep.lock"
_FORMAT = "mpcmerge-sweep/1"


def _plain(value: Any) -> Any:
    """Python scalars for numpy ones (non-finite floats are kept)."""
    if hasattr(value, "item") and not isinstance(value, str | bytes):
        value = value.item()
    return value


def _scan(path: Path) -> tuple[dict[str, dict[str, Any]], int, int]:
    """``(records by key, end of the last complete line, file size)``; the first record of a key wins."""
    records: dict[str, dict[str, Any]] = {}
    data = path.read_bytes()
    end = 0
    lines = data.split(b"\n")
    for i, line in enumerate(lines):
        last = i == len(lines) - 1  # after the last "\n": empty, or a line cut by a crash
        if not line.strip():
            if not last:
                end += len(line) + 1
            continue
        try:
            rec = json.loads(line)
            if not isinstance(rec, dict) or not isinstance(rec.get("cell"), str):
                raise ValueError("not a row with a 'cell' key")
        except ValueError as exc:
            if last:
                break  # a partially written last line: ignored (and cut before appending)
            raise DataFormatError(
                f"{path}: line {i + 1} is not a sweep row ({exc}); only a crash's partial last line "
                "is repaired: remove the line or the file"
            ) from exc
        if last:
            break  # complete JSON but no newline: the write may have been cut; run it again
        records.setdefault(rec["cell"], rec)
        end += len(line) + 1
    return records, end, len(data)


def read_rows(path: str | Path) -> dict[str, dict[str, Any]]:
    """The finished rows of a ``rows.jsonl`` by cell key (empty if there is no such file).

    A partially written last line (a crash mid-write) is ignored; it is cut off when the sweep
    appends again.

    Raises
    ------
    DataFormatError
        If a line other than the last is not a JSON row with a ``cell`` key.
    """
    path = Path(path)
    if not path.exists():
        return {}
    return _scan(path)[0]


class _RowLog:
    """Appends rows to ``rows.jsonl``: one ``write`` per line, flushed and fsynced."""

    def __init__(self, path: Path) -> None:
        self.path = path
        records, end, size = _scan(path) if path.exists() else ({}, 0, 0)
        if end < size:
            log.warning("%s: dropping a partially written last line (%d bytes)", path, size - end)
            with open(path, "r+b") as fh:
                fh.truncate(end)
                fh.flush()
                os.fsync(fh.fileno())
        self.done = set(records)
        self._fh = open(path, "ab")  # noqa: SIM115 - closed in close()

    def append(self, record: Mapping[str, Any]) -> None:
        line = json.dumps(record, allow_nan=True, separators=(",", ":")).encode() + b"\n"
        self._fh.write(line)
        self._fh.flush()
        os.fsync(self._fh.fileno())
        self.done.add(str(record["cell"]))

    def close(self) -> None:
        self._fh.close()


@contextlib.contextmanager
def _locked(folder: Path) -> Iterator[None]:
    """Hold an exclusive lock on the output folder (one sweep writes to a folder at a time)."""
    import fcntl

    with open(folder / _LOCK_FILE, "a") as fh:
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise ConfigError(f"{folder}: another sweep is writing to this folder") from None
        try:
            yield
        finally:
            fcntl.flock(fh.fileno(), fcntl.LOCK_UN)


def _code_key() -> str:
    """A hash (16 hex digits) of the mpcmerge package's Python sources."""
    import hashlib

    root = Path(__file__).resolve().parents[1]  # the mpcmerge package
    h = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        h.update(path.relative_to(root).as_posix().encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()[:16]


class _Spec(Protocol):
    """A sweep's specification: what ``sweep.json`` records of it."""

    def to_json(self) -> dict[str, Any]: ...


def _check_context(out: Path, spec: _Spec, context: dict[str, Any]) -> None:
    """Refuse a folder of another sweep's rows; record this run (``sweep.json``).

    The data folder's key and the model paths must match. A change of the code only warns (a
    sweep may be resumed after an unrelated edit): ``code_keys`` lists every version that wrote.
    """
    path = out / CONTEXT_FILE
    code = _code_key()
    codes = [code]
    if path.exists():
        try:
            stored_file = json.loads(path.read_text())
            stored = stored_file["context"]
            codes = [str(c) for c in stored_file.get("code_keys", [])]
        except (ValueError, KeyError, TypeError, AttributeError) as exc:
            raise DataFormatError(f"{path}: not a sweep description ({exc}); remove it") from exc
        diff = sorted(k for k in set(stored) | set(context) if stored.get(k) != context.get(k))
        if diff:
            detail = ", ".join(f"{k}: {stored.get(k)!r} there, {context.get(k)!r} now" for k in diff)
            raise ConfigError(
                f"{out} holds the rows of another sweep ({detail}); use another --out or remove the folder"
            )
        if code not in codes:
            log.warning(
                "%s: its finished rows were made by another version of the mpcmerge code (%s, now %s); "
                "they are kept: remove %s to run every cell again",
                out,
                ", ".join(codes),
                code,
                ROWS_FILE,
            )
            codes.append(code)
    from mpcmerge.data.io import write_json

    write_json({"format": _FORMAT, "context": context, "code_keys": codes, "spec": spec.to_json()}, path)
