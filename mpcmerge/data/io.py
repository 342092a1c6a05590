"""Atomic file output and the hash-keyed cache of derived files.

Every file the library writes goes to a temporary file in the target folder first and is then
renamed over the target (``os.replace``, atomic on POSIX), so a failed or interrupted step never
leaves a half-written file under the final name. A folder of derived files is complete only when
its ``manifest.json`` exists: it is written last and removed first when the folder is rebuilt.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import tempfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import IO, Any

import pandas as pd

from mpcmerge.exceptions import CacheError

__all__ = [
    "MANIFEST_NAME",
    "atomic_open",
    "cache_key",
    "file_sha256",
    "invalidate",
    "jsonable",
    "read_manifest",
    "write_json",
    "write_manifest",
    "write_parquet",
]

MANIFEST_NAME = "manifest.json"


@contextlib.contextmanager
def atomic_open(path: Path, mode: str = "wb") -> Iterator[IO[Any]]:
    """Open a temporary file beside ``path``; rename it to ``path`` only if the block succeeds.

    Parameters
    ----------
    path
        Final file name. Its folder is created if missing.
    mode
        ``"wb"`` or ``"w"``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the file the usual permissions
    try:
        with os.fdopen(fd, mode) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def write_parquet(df: pd.DataFrame, path: Path) -> None:
    """Write a table to Parquet atomically, deterministically (no pandas index, fixed metadata)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.Table.from_pandas(df.reset_index(drop=True), preserve_index=False)
    table = table.replace_schema_metadata({})  # no pandas metadata: byte-identical across runs
    with atomic_open(Path(path), "wb") as fh:
        pq.write_table(table, fh, compression="zstd", write_statistics=True)


def jsonable(value: Any) -> Any:
    """Strict JSON values: ``inf`` / ``nan`` → ``None``, numpy scalars → Python, tuples → lists."""
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [jsonable(v) for v in value]
    if hasattr(value, "item") and not isinstance(value, str | bytes):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def write_json(obj: Any, path: Path) -> None:
    """Write JSON atomically (sorted keys, 2-space indent, trailing newline)."""
    with atomic_open(Path(path), "w") as fh:
        json.dump(obj, fh, indent=2, sort_keys=True, allow_nan=False)
        fh.write("\n")


def file_sha256(path: Path) -> str:
    """SHA-256 of a file's bytes (hex)."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def cache_key(*parts: Mapping[str, Any] | str) -> str:
    """Stable hash (16 hex digits) of JSON-able configuration parts and upstream keys."""
    blob = json.dumps(parts, sort_keys=True, default=str, allow_nan=False)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def write_manifest(folder: Path, key: str, files: Mapping[str, Path], extra: Mapping[str, Any]) -> None:
    """Record that ``folder`` is complete for ``key``: the files' hashes and any extra facts."""
    entry = {
        "key": key,
        "files": {name: {"path": p.name, "sha256": file_sha256(p)} for name, p in files.items()},
        **extra,
    }
    write_json(entry, Path(folder) / MANIFEST_NAME)


def read_manifest(folder: Path, key: str | None = None, *, verify: bool = True) -> dict[str, Any] | None:
    """Return the manifest of ``folder`` if it is complete (and matches ``key`` when given).

    Returns ``None`` when there is no manifest, or it was made for another key, or (``verify``) a
    listed file is missing or its hash differs (the folder is then stale, not an error).

    Raises
    ------
    CacheError
        If the manifest exists but is not valid JSON of the expected shape.
    """
    mpath = Path(folder) / MANIFEST_NAME
    if not mpath.exists():
        return None
    try:
        manifest = json.loads(mpath.read_text())
        files = manifest["files"]
        stored_key = manifest["key"]
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise CacheError(
            f"{mpath}: not a valid mpcmerge manifest ({exc}); delete the folder or rerun with --force"
        ) from exc
    if key is not None and stored_key != key:
        return None
    if verify:
        for info in files.values():
            p = Path(folder) / info["path"]
            if not p.exists() or file_sha256(p) != info["sha256"]:
                return None
    result: dict[str, Any] = manifest
    return result


def invalidate(folder: Path) -> None:
    """Remove the manifest of ``folder`` (the first step of rebuilding it)."""
    with contextlib.suppress(FileNotFoundError):
        (Path(folder) / MANIFEST_NAME).unlink()
