"""Helpers shared by the reader modules (private)."""

from __future__ import annotations

import codecs
import contextlib
import functools
import re
from collections.abc import Iterable, Iterator, Mapping
from typing import Any
from xml.parsers import expat

import numpy as np
import pandas as pd

from mpcmerge.exceptions import DataFormatError, MpcMergeError
from mpcmerge.types import LaneRole

UNEXPECTED = "unexpected error while reading"
"""Phrase of the message of the last-resort guard (:func:`_guard`): an error no check foresaw."""

_UTF8_BOM = b"\xef\xbb\xbf"
_CHUNK_BYTES = 1 << 20
_SIGNATURES: tuple[tuple[bytes, str], ...] = (
    (b"\xff\xfe\x00\x00", "it starts with a UTF-32 byte-order mark"),
    (b"\x00\x00\xfe\xff", "it starts with a UTF-32 byte-order mark"),
    (b"\xff\xfe", "it starts with a UTF-16 byte-order mark"),
    (b"\xfe\xff", "it starts with a UTF-16 byte-order mark"),
    (b"\x1f\x8b", "it looks gzip-compressed; decompress it first"),
    (b"PK\x03\x04", "it looks like a zip archive; extract it first"),
    (b"\x89PNG", "it is a PNG image"),
)
_XML_ENCODING = re.compile(rb"""^<\?xml[^>]*?\sencoding\s*=\s*(["'])(.*?)\1""", re.DOTALL)
_UTF8_NAMES = frozenset({"utf-8", "utf8", "us-ascii", "ascii"})


def _check_text(path: Any, source: str, *, xml: bool = False) -> None:
    """Raise a DataFormatError unless the file is UTF-8 text (with or without a byte-order mark).

    The file is read once in chunks (it is not held in memory). The message gives the offset and
    line of the first byte that is not UTF-8, or of the first NUL byte (binary data), and what the
    file looks like where its first bytes tell (UTF-16, gzip, …). An XML file that declares another
    encoding (``<?xml … encoding="ISO-8859-1"?>``) or starts with a UTF-16 or UTF-32 byte-order
    mark is left to the XML parser, which decodes it as declared.
    """
    decoder = codecs.getincrementaldecoder("utf-8")("strict")
    fed = 0  # bytes given to the decoder before this chunk
    lines = 0  # newlines before this chunk
    with open(path, "rb") as fh:
        head = fh.read(_CHUNK_BYTES)
        if xml:
            if head.startswith((b"\xff\xfe", b"\xfe\xff", b"\x00\x00\xfe\xff")):
                return
            m = _XML_ENCODING.match(head.removeprefix(_UTF8_BOM))
            if m and m.group(2).decode("latin-1").lower() not in _UTF8_NAMES:
                declared = m.group(2).decode("latin-1")
                if not _xml_parser_reads(declared):
                    raise DataFormatError(
                        f"{source}: the XML declaration names the encoding {declared!r}, which the XML "
                        "parser does not read (unknown, or multi-byte); re-save the file as UTF-8"
                    )
                return
        chunk = head
        while True:
            final = not chunk
            nul = chunk.find(b"\x00")
            pending = decoder.getstate()[0]
            try:
                decoder.decode(chunk, final=final)
            except UnicodeDecodeError as exc:
                bad = fed - len(pending) + exc.start
                within = exc.start - len(pending)
                if nul < 0 or bad < fed + nul:
                    line = lines + chunk.count(b"\n", 0, max(within, 0)) + 1
                    raise DataFormatError(
                        f"{source}: not UTF-8 text: first bad byte at offset {bad} (line {line}, byte "
                        f"0x{exc.object[exc.start]:02x}){_hint(head)}; re-save the file as UTF-8"
                    ) from None
            if nul >= 0:
                line = lines + chunk.count(b"\n", 0, nul) + 1
                raise DataFormatError(
                    f"{source}: binary data, not a text file: a NUL byte at offset {fed + nul} (line "
                    f"{line}){_hint(head)}"
                )
            if final:
                return
            fed += len(chunk)
            lines += chunk.count(b"\n")
            chunk = fh.read(_CHUNK_BYTES)


@functools.lru_cache(maxsize=64)
def _xml_parser_reads(encoding: str) -> bool:
    """Whether expat (the parser of ``xml.etree``) decodes an XML file declared in ``encoding``."""
    parser = expat.ParserCreate()
    try:
        parser.Parse(f'<?xml version="1.0" encoding="{encoding}"?><a/>'.encode("latin-1"), True)
    except expat.ExpatError:  # a known encoding that these ASCII bytes do not match (UTF-16)
        return True
    except (LookupError, ValueError):  # unknown, or multi-byte (not supported)
        return False
    return True


def _hint(head: bytes) -> str:
    for signature, what in _SIGNATURES:
        if head.startswith(signature):
            return f" ({what})"
    return ""


@contextlib.contextmanager
def _guard(source: str) -> Iterator[None]:
    """Turn an exception that no check of the reader foresaw into a DataFormatError naming ``source``.

    The library's own errors, OSError (a missing or unreadable file, not its content), ImportError
    (a missing optional dependency), MemoryError and KeyboardInterrupt pass through unchanged; the
    original exception is chained.
    """
    try:
        yield
    except (MpcMergeError, OSError, ImportError, MemoryError):
        raise
    except Exception as exc:
        raise DataFormatError(
            f"{source}: {UNEXPECTED} ({type(exc).__name__}: {exc}); the file does not follow the "
            "format the reader expects"
        ) from exc


def _read_csv(path: Any, source: str, *, checked: bool = False, **kwargs: Any) -> pd.DataFrame:
    """Read a CSV file; an empty file (no header, or a header and no rows) is a DataFormatError.

    The file must be UTF-8 text (:func:`_check_text`, skipped if the caller has ``checked`` it); a
    byte-order mark is dropped, so it does not become part of the first column's name.
    """
    if not checked:
        _check_text(path, source)
    try:
        df = pd.read_csv(path, encoding="utf-8-sig", **kwargs)
    except pd.errors.EmptyDataError:
        raise DataFormatError(f"{source}: the file is empty (no header and no rows)") from None
    except pd.errors.ParserError as exc:
        raise DataFormatError(f"{source}: not a readable CSV file ({str(exc).strip()})") from None
    if len(df) == 0:
        raise DataFormatError(f"{source}: the file has a header but no data rows")
    return df


def _require_columns(df: pd.DataFrame, columns: tuple[str, ...], source: str, layout: str) -> None:
    """Raise a DataFormatError naming every missing column and the layout that was expected."""
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise DataFormatError(
            f"{source}: missing column(s) {missing} of the {layout} layout; found columns {list(df.columns)}"
        )


MAX_ID = 2**53
"""Identifiers and lane numbers must lie within ``±MAX_ID``: the integers that float64 holds exactly
(the track table is validated in float64, and larger values would not cast to int64 exactly)."""


def _numeric(df: pd.DataFrame, column: str, source: str, *, integer: bool = False) -> np.ndarray:
    """Return ``df[column]`` as float64, or raise naming the file, the column and the first bad row.

    With ``integer`` (an identifier or a lane number) the values must also lie within ``±MAX_ID``
    (whether they are whole numbers is checked by the track table's validation).
    """
    raw = df[column]
    values = pd.to_numeric(raw, errors="coerce").to_numpy(dtype="float64", na_value=np.nan)
    bad = ~np.isfinite(values)
    if bad.any():
        pos = int(np.flatnonzero(bad)[0])
        what = _bad_value(raw.iloc[pos])
        raise DataFormatError(f"{source}: column '{column}', first bad row {pos} (0-based data row): {what}")
    if integer:
        _check_id_range(values, raw, column, source)
    return values


def _check_id_range(values: np.ndarray, raw: Any, column: str, source: str) -> None:
    """Raise unless every value lies within ``±MAX_ID`` (identifiers and lane numbers)."""
    huge = np.abs(values) > MAX_ID
    if huge.any():
        pos = int(np.flatnonzero(huge)[0])
        raise DataFormatError(
            f"{source}: column '{column}', first bad row {pos} (0-based data row): value "
            f"{str(raw.iloc[pos])!r} is too large for an identifier or a lane number (at most 2**53 in "
            "magnitude)"
        )


def _bad_value(value: Any, expected: str = "a finite number") -> str:
    """How a bad cell is quoted: missing, or its text (a float without numpy's ``np.float64(...)``)."""
    if value is None or value is pd.NA or (isinstance(value, float) and np.isnan(value)):
        return f"the value is missing (an empty field); expected {expected}"
    if isinstance(value, float | np.floating):
        return f"value {float(value)!r} is not {expected}"
    return f"value {str(value)!r} is not {expected}"


def _map_roles(lane: np.ndarray, roles: Mapping[int, str], default: str) -> np.ndarray:
    """Lane role string of every row: ``roles[lane]``, or ``default`` for lanes not in ``roles``."""
    mapped = pd.Series(np.asarray(lane, dtype="int64")).map(dict(roles)).to_numpy(dtype=object)
    return np.where(pd.isna(mapped), default, mapped)


def _run_starts(vehicle: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Mark the first row of every contiguous run of samples of one vehicle.

    Rows must be sorted by (vehicle, time). A new run starts where the vehicle changes or where the
    time step exceeds 1.5 times the data's own nominal step (the median positive step within
    vehicles): a gap means the identifier was reused for a different, later vehicle, and no
    derivative may be taken across it.
    """
    n = len(t)
    starts = np.ones(n, dtype=bool)
    if n < 2:
        return starts
    same = vehicle[1:] == vehicle[:-1]
    dt = np.diff(t)
    positive = dt[same & (dt > 0)]
    if positive.size:
        nominal = float(np.median(positive))
        starts[1:] = ~same | (dt > 1.5 * nominal)
    else:
        starts[1:] = ~same
    return starts


def _time_derivative(x: np.ndarray, t: np.ndarray, run_start: np.ndarray) -> np.ndarray:
    """Centred differences of ``x`` over ``t`` within each run; one-sided at run ends.

    Returns NaN for runs of a single sample (no derivative can be taken); callers fill those.
    For uniform sampling this equals :func:`numpy.gradient` applied per run.
    """
    n = len(x)
    idx = np.arange(n)
    has_prev = ~run_start
    has_next = np.zeros(n, dtype=bool)
    has_next[:-1] = ~run_start[1:]
    lo = np.where(has_prev, idx - 1, idx)
    hi = np.where(has_next, idx + 1, idx)
    dt = t[hi] - t[lo]
    out = np.full(n, np.nan)
    ok = dt > 0
    out[ok] = (x[hi][ok] - x[lo][ok]) / dt[ok]
    return out


MIN_SHARE = 0.5
"""Share of a lane's vehicles that must leave it by a change to the left (and at most that may
enter it by a lane change) for the lane to be an acceleration lane (:func:`infer_merge_lanes`)."""


def infer_merge_lanes(
    vehicle: np.ndarray,
    lane: np.ndarray,
    change: np.ndarray,
    *,
    candidates: Iterable[int] | None = None,
) -> tuple[dict[int, str], dict[int, str]]:
    """Acceleration and ramp lanes found from where vehicles come from and where they go.

    Parameters
    ----------
    vehicle, lane
        Per row, sorted by (vehicle, time): the vehicle and its lane.
    change
        Per row: how the vehicle came into this row's lane from the previous row's: ``1`` a lane
        change to the left, ``-1`` to the right, ``0`` along the road (a successor lanelet) or no
        change of lane. Ignored where the vehicle or the lane does not change.
    candidates
        Only these lanes may be acceleration lanes (``None``: any).

    Returns
    -------
    (roles, why)
        Lane → role value (``"acceleration"`` or ``"ramp"``) for the lanes found, and lane → reason.

    Notes
    -----
    A lane is an **acceleration lane** when at least :data:`MIN_SHARE` of the vehicles seen in it leave
    it by a change to the left, and fewer than that share came into it by a lane change (vehicles
    come into it along the road, from a ramp or from outside the recording). A lane is a **ramp** when
    it is not one and at least that share of its vehicles go from it along the road, without a lane
    change, into an acceleration lane or another ramp (repeated until nothing changes).
    """
    vid = np.asarray(vehicle)
    ln = np.asarray(lane, dtype="int64")
    kind = np.asarray(change, dtype="int64")
    same_vehicle = np.r_[False, vid[1:] == vid[:-1]]
    moved = same_vehicle & np.r_[False, ln[1:] != ln[:-1]]
    idx = np.flatnonzero(moved)
    frm, to, how = ln[idx - 1], ln[idx], kind[idx]
    seen: dict[int, set[int]] = {}
    for v, lane_id in set(zip(vid.tolist(), ln.tolist(), strict=True)):
        seen.setdefault(lane_id, set()).add(v)
    exits_left: dict[int, set[int]] = {}
    entries_changed: dict[int, set[int]] = {}
    along: dict[int, dict[int, set[int]]] = {}  # from lane -> to lane -> vehicles
    for v, a, b, h in zip(vid[idx].tolist(), frm.tolist(), to.tolist(), how.tolist(), strict=True):
        if h == 1:
            exits_left.setdefault(a, set()).add(v)
        if h != 0:
            entries_changed.setdefault(b, set()).add(v)
        else:
            along.setdefault(a, {}).setdefault(b, set()).add(v)
    allowed = set(seen) if candidates is None else {int(c) for c in candidates} & set(seen)
    roles: dict[int, str] = {}
    why: dict[int, str] = {}
    for lane_id in sorted(allowed):
        n = len(seen[lane_id])
        left = len(exits_left.get(lane_id, ())) / n
        changed_in = len(entries_changed.get(lane_id, ())) / n
        if left >= MIN_SHARE and changed_in < MIN_SHARE:
            roles[lane_id] = LaneRole.ACCELERATION.value
            why[lane_id] = (
                f"{left:.0%} of its {n} vehicles leave it to the left, "
                f"{changed_in:.0%} came in by a lane change"
            )
    grown = True
    while grown:  # ramps: they lead along the road into an acceleration lane or a ramp
        grown = False
        for lane_id in sorted(set(seen) - set(roles)):
            n = len(seen[lane_id])
            into = set().union(*(vs for b, vs in along.get(lane_id, {}).items() if b in roles))
            changed_in = len(entries_changed.get(lane_id, ())) / n
            if len(into) / n >= MIN_SHARE and changed_in < MIN_SHARE:
                roles[lane_id] = LaneRole.RAMP.value
                why[lane_id] = (
                    f"{len(into) / n:.0%} of its {n} vehicles go on into an acceleration lane or a ramp"
                )
                grown = True
    return roles, why
