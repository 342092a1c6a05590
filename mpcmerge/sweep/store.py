"""The rows file of a sweep: one JSON line per finished cell (append, fsync, resume), lock, context.

``rows.jsonl`` is appended one line per finished cell, unbuffered and fsynced; every line ends
with its CRC-32. On reading, a torn last line (a kill or crash during a write) is dropped and cut
off before the next append, so its cell runs again; any other bad line (garbage, another kind of
line, a changed byte) is a :class:`~mpcmerge.exceptions.DataFormatError` naming it; a repeated
key keeps its first row with a warning. A failed append (a full disk) cuts the partial line off
before raising :class:`~mpcmerge.exceptions.OutputError`.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import zlib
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


_CHECK = "_crc32"
"""Last field of every row line: CRC-32 of the line's JSON without it. Every line must have it: a
line without it (a flipped bit in its name, or a line of an mpcmerge from before the check) is
refused, since a missing check cannot tell an old line from a damaged one."""


def _encode(record: Mapping[str, Any]) -> bytes:
    """One row line: compact JSON with its CRC-32 as the last field, and a newline."""
    body = json.dumps(dict(record), allow_nan=True, separators=(",", ":"))
    crc = zlib.crc32(body.encode())
    return (body[:-1] + ("," if len(body) > 2 else "") + f'"{_CHECK}":{crc}}}\n').encode()


def _decode(line: bytes) -> dict[str, Any]:
    """The row of a line.

    Raises
    ------
    ValueError
        If it is not JSON, not an object with a ``cell`` string, or its CRC-32 does not match.
    """
    rec = json.loads(line)
    if not isinstance(rec, dict) or not isinstance(rec.get("cell"), str):
        raise ValueError("not a row with a 'cell' key")
    crc = rec.pop(_CHECK, None)
    if crc is None:
        raise ValueError(
            f"it has no {_CHECK!r} check field (damaged, or written by an mpcmerge from before the "
            "check: remove rows.jsonl and its cells run again)"
        )
    if crc != zlib.crc32(json.dumps(rec, allow_nan=True, separators=(",", ":")).encode()):
        raise ValueError("its CRC-32 does not match: the line changed after it was written")
    return rec


def _plain(value: Any) -> Any:
    """Python scalars for numpy ones (non-finite floats are kept)."""
    if hasattr(value, "item") and not isinstance(value, str | bytes):
        value = value.item()
    return value


def _scan(path: Path) -> tuple[dict[str, dict[str, Any]], int, int]:
    """``(records by key, end of the last complete line, file size)``; the first record of a key wins.

    A later line with a key already seen is ignored with a warning naming both lines (the rows of
    a cell are the same whenever it runs, but for wall-clock columns).
    """
    records: dict[str, dict[str, Any]] = {}
    first_line: dict[str, int] = {}
    duplicates: list[str] = []
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise DataFormatError(f"{path}: cannot read the sweep rows ({exc.strerror or exc})") from exc
    end = 0
    lines = data.split(b"\n")
    for i, line in enumerate(lines):
        last = i == len(lines) - 1  # after the last "\n": empty, or a line cut by a crash
        if not line.strip():
            if not last:
                end += len(line) + 1
            continue
        try:
            rec = _decode(line)
        except ValueError as exc:  # JSONDecodeError, UnicodeDecodeError, another kind of line, CRC
            if last:
                break  # a partially written last line: ignored (and cut before appending)
            raise DataFormatError(
                f"{path}: line {i + 1} is not a sweep row ({exc}); only a crash's partial last line "
                "is repaired: remove the line or the file"
            ) from exc
        if last:
            break  # complete JSON but no newline: the write may have been cut; run it again
        key = rec["cell"]
        if key in records:
            duplicates.append(f"{key!r} (line {i + 1}, first on line {first_line[key]})")
        else:
            records[key] = rec
            first_line[key] = i + 1
        end += len(line) + 1
    if duplicates:
        log.warning(
            "%s: %d repeated cell key(s), the first row of each is kept: %s",
            path,
            len(duplicates),
            "; ".join(duplicates[:5]) + (" ..." if len(duplicates) > 5 else ""),
        )
    return records, end, len(data)


def read_rows(path: str | Path) -> dict[str, dict[str, Any]]:
    """The finished rows of a ``rows.jsonl`` by cell key (empty if there is no such file).

    A partially written last line (a crash mid-write, with or without its JSON complete) is
    ignored; it is cut off when the sweep appends again, and its cell runs again. A key that
    appears on more than one line keeps its first row (with a warning). Each line ends with its
    CRC-32 (field ``_crc32``, not part of the returned rows), so a changed byte is detected.

    Raises
    ------
    DataFormatError
        If a line other than the last is not a JSON object with a ``cell`` key (garbage, another
        kind of line), fails its CRC-32, or the file cannot be read.
    """
    path = Path(path)
    if not path.exists():
        return {}
    return _scan(path)[0]


class _RowLog:
    """Appends rows to ``rows.jsonl``: one line per row, written unbuffered and fsynced.

    A failed append (a full disk) cuts the file back to its last complete line before raising, so
    the file never holds a partial line that a later append would follow.
    """

    def __init__(self, path: Path) -> None:
        from mpcmerge.data.io import output_error

        self.path = path
        records, end, size = _scan(path) if path.exists() else ({}, 0, 0)
        try:
            if end < size:
                log.warning("%s: dropping a partially written last line (%d bytes)", path, size - end)
                with open(path, "r+b") as fh:
                    fh.truncate(end)
                    fh.flush()
                    os.fsync(fh.fileno())
            self._fh = open(path, "ab", buffering=0)  # noqa: SIM115 - closed in close()
        except OSError as exc:
            raise output_error(path, exc) from exc
        self._size = end
        self.done = set(records)

    def append(self, record: Mapping[str, Any]) -> None:
        from mpcmerge.data.io import output_error

        line = _encode(record)
        fd = self._fh.fileno()
        try:
            view = memoryview(line)
            while view:
                n = os.write(fd, view)
                view = view[n:]
            os.fsync(fd)
        except OSError as exc:
            with contextlib.suppress(OSError):
                os.ftruncate(fd, self._size)  # no partial line stays behind
                os.fsync(fd)
            raise output_error(self.path, exc) from exc
        self._size += len(line)
        self.done.add(str(record["cell"]))

    def close(self) -> None:
        self._fh.close()


@contextlib.contextmanager
def _locked(folder: Path) -> Iterator[None]:
    """Hold an exclusive lock on the output folder (one sweep writes to a folder at a time)."""
    import fcntl

    from mpcmerge.data.io import output_error

    try:
        fh = open(folder / _LOCK_FILE, "a")  # noqa: SIM115 - closed below
    except OSError as exc:
        raise output_error(folder / _LOCK_FILE, exc) from exc
    with fh:
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise ConfigError(f"{folder}: another sweep is writing to this folder") from None
        try:
            yield
        finally:
            fcntl.flock(fh.fileno(), fcntl.LOCK_UN)


def _remove_stale_temps(folder: Path) -> None:
    """Remove the temporary files of writes cut by a kill (only under :func:`_locked`: no writer runs)."""
    for name in (PARQUET_FILE, SUMMARY_FILE, CONTEXT_FILE):
        for tmp in folder.glob(f".{name}.*.tmp"):
            with contextlib.suppress(OSError):
                tmp.unlink()
                log.info("%s: removed %s, left by an interrupted write", folder, tmp.name)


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
