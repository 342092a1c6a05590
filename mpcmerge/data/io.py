"""Atomic file output and the hash-keyed cache of derived files.

Every file the library writes goes to a temporary file in the target folder first and is then
renamed over the target (``os.replace``, atomic on POSIX), so a failed or interrupted step never
leaves a half-written file under the final name. A folder of derived files is complete only when
its ``manifest.json`` exists: it is written last and removed first when the folder is rebuilt.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import math
import os
import tempfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import IO, Any

import pandas as pd

from mpcmerge.exceptions import CacheError, OutputError

__all__ = [
    "MANIFEST_NAME",
    "atomic_open",
    "cache_key",
    "file_sha256",
    "invalidate",
    "jsonable",
    "manifest_problem",
    "output_error",
    "read_manifest",
    "write_json",
    "write_manifest",
    "write_parquet",
]

MANIFEST_NAME = "manifest.json"


def output_error(path: Path, exc: OSError) -> OutputError:
    """An :class:`~mpcmerge.exceptions.OutputError` naming ``path`` for a failed write (keeps ``errno``)."""
    reason = exc.strerror or next(iter(str(exc).strip().splitlines()), "") or type(exc).__name__
    hint = {
        errno.ENOSPC: "free some space",
        errno.EDQUOT: "free some space",
        errno.EROFS: "choose a writable output folder",
        errno.EACCES: "choose a writable output folder or fix its permissions",
        errno.EPERM: "choose a writable output folder or fix its permissions",
    }.get(exc.errno or 0, "check the output folder")
    err = OutputError(f"{path}: cannot write ({reason}); nothing was written under this name: {hint}")
    err.errno = exc.errno
    return err


@contextlib.contextmanager
def atomic_open(path: Path, mode: str = "wb") -> Iterator[IO[Any]]:
    """Open a temporary file beside ``path``; rename it to ``path`` only if the block succeeds.

    The file is flushed and fsynced before the rename, and the folder after it. On any failure
    the temporary file is removed and ``path`` is left as it was (absent or the previous version).

    Parameters
    ----------
    path
        Final file name. Its folder is created if missing.
    mode
        ``"wb"`` or ``"w"``.

    Raises
    ------
    OutputError
        If the folder cannot be created or written, or the write fails (a full disk, a read-only
        folder): the message names ``path``. ``OutputError`` is an ``OSError`` (same ``errno``).
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise output_error(path, exc) from exc
    try:
        with os.fdopen(fd, mode) as fh:
            umask = os.umask(0)
            os.umask(umask)
            os.fchmod(fh.fileno(), 0o666 & ~umask)  # mkstemp makes 0600; give the usual permissions
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(exc, OSError) and not isinstance(exc, OutputError):
            raise output_error(path, exc) from exc
        raise
    _fsync_folder(path.parent)


def _fsync_folder(folder: Path) -> None:
    """Make a rename in ``folder`` durable (best effort: not every file system opens folders)."""
    with contextlib.suppress(OSError):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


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
    listed file is missing or its hash differs (the folder is then stale, not an error; see
    :func:`manifest_problem` for which file).

    Raises
    ------
    CacheError
        If the manifest exists but is unreadable, not JSON (empty, truncated, binary) or not of
        the expected shape (an object with ``key`` and ``files`` of ``{path, sha256}`` entries).
    """
    mpath = Path(folder) / MANIFEST_NAME
    if not mpath.exists():
        return None
    manifest = _load_manifest(mpath)
    if key is not None and manifest["key"] != key:
        return None
    if verify and manifest_problem(folder, manifest) is not None:
        return None
    return manifest


def _load_manifest(mpath: Path) -> dict[str, Any]:
    fix = "delete the folder or rerun with --force"
    try:
        manifest = json.loads(mpath.read_bytes())
    except OSError as exc:
        raise CacheError(f"{mpath}: unreadable ({exc.strerror or exc}); {fix}") from exc
    except ValueError as exc:  # JSONDecodeError, UnicodeDecodeError
        reason = "empty file" if not mpath.stat().st_size else f"not JSON: {exc}"
        raise CacheError(f"{mpath}: not a valid mpcmerge manifest ({reason}); {fix}") from exc
    problem = None
    if not isinstance(manifest, dict):
        problem = f"a JSON {type(manifest).__name__}, expected an object"
    elif "key" not in manifest or "files" not in manifest:
        problem = "no 'key' or 'files' field"
    elif not isinstance(manifest["files"], dict) or not all(
        isinstance(info, dict) and isinstance(info.get("path"), str) and isinstance(info.get("sha256"), str)
        for info in manifest["files"].values()
    ):
        problem = "'files' is not a mapping of name -> {path, sha256}"
    if problem is not None:
        raise CacheError(f"{mpath}: not a valid mpcmerge manifest ({problem}); {fix}")
    result: dict[str, Any] = manifest
    return result


def manifest_problem(folder: Path, manifest: Mapping[str, Any]) -> str | None:
    """Why the files of ``folder`` do not match ``manifest`` (the first such file), or ``None``."""
    for info in manifest["files"].values():
        p = Path(folder) / info["path"]
        if not p.is_file():
            return f"{info['path']} is missing (listed in {MANIFEST_NAME})"
        if file_sha256(p) != info["sha256"]:
            return f"{info['path']} changed after {MANIFEST_NAME} was written (its SHA-256 differs)"
    return None


def invalidate(folder: Path) -> None:
    """Remove the manifest of ``folder`` (the first step of rebuilding it)."""
    with contextlib.suppress(FileNotFoundError):
        (Path(folder) / MANIFEST_NAME).unlink()
