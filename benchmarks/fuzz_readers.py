"""Fuzz the trajectory readers with mutated copies of their own test fixtures.

Each reader gets the small files its tests write (the fixture writers of ``tests/data/readers`` and
a SUMO-style FCD file), and reads ``--n`` mutated copies of them: one file of the set is replaced by
a mutation of one kind (:data:`CSV_KINDS`, :data:`XML_KINDS`), the others are left as written. Every
read must end in a table that passes :func:`~mpcmerge.data.schema.validate_tracks` or in a
:class:`~mpcmerge.exceptions.DataFormatError` whose message names a file of the set; anything else
(another exception, an escaped warning, a DataFormatError that names no file, a returned table that
fails validation) is counted as ``other`` and its first examples are kept, with the mutated file, in
``fuzz_readers_examples/`` beside the results. DataFormatErrors of the readers' last-resort guard (an
exception no specific check caught, "unexpected error while reading") are counted apart as
``guarded`` (among the DataFormatErrors), with their examples.

    python -m benchmarks.fuzz_readers [--n 300] [--seed 0] [--readers ngsim,highd,...] [--out DIR]
                                      [--timeout 20]

Readers: ``ngsim`` (the portal CSV and the original text layout, alternately), ``highd`` and ``exid``
(one of the three files of the recording, in turn), ``sumo_fcd``, ``commonroad`` (needs the
``commonroad`` extra; skipped without it). Warnings are errors during the reads, as in the test
suite, and a read that takes longer than ``--timeout`` seconds is stopped and counted as ``other``
(``ReadTimeout``, a hang). The track readers build their site's road as they read (NGSIM, highD,
CommonRoad), and ``sumo_net`` fuzzes the SUMO network's road builder (``road_from_net``) on the
taper network; its reads end in a road or a DataFormatError. Progress goes to stderr;
``fuzz_readers.json`` and ``fuzz_readers.md``
are written into ``--out`` (default ``benchmarks/results``). (``exid``: ``read_exid`` does not read
``tracksMeta.csv``, so that file is not mutated.)
"""

from __future__ import annotations

import argparse
import contextlib
import gzip
import importlib.util
import re
import shutil
import signal
import sys
import tempfile
import threading
import time
import traceback
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from benchmarks._machine import machine_info
from mpcmerge.data.io import atomic_open, write_json
from mpcmerge.data.readers._common import UNEXPECTED
from mpcmerge.data.schema import validate_tracks
from mpcmerge.exceptions import DataFormatError
from mpcmerge.road import Road

CSV_KINDS: tuple[str, ...] = (
    "byte_flip",
    "truncate",
    "bom",
    "text_in_number",
    "duplicate_rows",
    "shuffle_rows",
    "drop_lines",
    "ragged_row",
    "header_mangle",
    "line_endings",
    "other_encoding",
    "random_bytes",
    "empty",
    "binary_garbage",
)
"""Mutation kinds of the CSV and text files."""

XML_KINDS: tuple[str, ...] = (
    "byte_flip",
    "truncate",
    "bom",
    "text_in_number",
    "duplicate_rows",
    "shuffle_rows",
    "drop_lines",
    "xml_break",
    "line_endings",
    "other_encoding",
    "random_bytes",
    "empty",
    "binary_garbage",
)
"""Mutation kinds of the XML files (FCD, CommonRoad)."""

BOM = b"\xef\xbb\xbf"
_NUMBER = re.compile(rb"-?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?")
_NOT_NUMBERS: tuple[bytes, ...] = (
    b"abc",
    b"",
    b" ",
    b"nan",
    b"NaN",
    b"inf",
    b"-inf",
    b"1e999",
    b"-1e309",
    b"1e-400",
    b"9" * 25,
    b"-" + b"9" * 20,
    b"1,5",
    b"1.2.3",
    b"--1",
    b"0x1F",
    b"1_000",
    b"True",
    b"NULL",
    b"N/A",
    b"#",
    b'"',
    b'"12"',
    b"'12'",
    b"\xd9\xa1\xd9\xa2",  # Arabic-Indic digits one, two
    b"\xef\xbc\x91\xef\xbc\x92",  # full-width digits one, two
    b"\xc2\xa012",  # no-break space before 12
    b"12\x00",
    b"1e5",
    b"-0",
    b"+7",
    b"1e18",
    b"4e300",
    b"2147483648",
    b"9223372036854775808",
)
"""What ``text_in_number`` puts into a number field (texts, special floats, huge or odd numbers)."""


# ----------------------------------------------------------------------------------- mutations


def _lines(data: bytes) -> list[bytes]:
    return data.splitlines(keepends=True)


def _ensure_nl(line: bytes) -> bytes:
    return line if line.endswith((b"\n", b"\r")) else line + b"\n"


def mutate(data: bytes, kind: str, rng: np.random.Generator, *, xml: bool) -> bytes:
    """One mutated copy of ``data`` (the bytes of a fixture file) of the given kind.

    Parameters
    ----------
    data
        The file's bytes.
    kind
        One of :data:`CSV_KINDS` (``xml`` false) or :data:`XML_KINDS` (``xml`` true).
    rng
        The source of randomness (the mutation is a function of its state).
    xml
        Whether the file is XML (XML-specific breakage, numbers found in attribute values).
    """
    n = len(data)
    if kind == "byte_flip":
        buf = bytearray(data)
        for _ in range(int(rng.integers(1, 9))):
            i = int(rng.integers(0, max(n, 1)))
            if i < n:
                if rng.random() < 0.5:
                    buf[i] ^= 1 << int(rng.integers(0, 8))
                else:
                    buf[i] = int(rng.integers(0, 256))
        return bytes(buf)
    if kind == "truncate":
        return data[: int(rng.integers(0, max(n, 1)))]
    if kind == "bom":
        return BOM + data
    if kind == "text_in_number":
        return _text_in_number(data, rng, xml=xml)
    if kind == "duplicate_rows":
        lines = _lines(data)
        for _ in range(int(rng.integers(1, 6))):
            src = int(rng.integers(1 if len(lines) > 1 and not xml else 0, len(lines)))
            dst = int(rng.integers(0, len(lines) + 1))
            lines.insert(dst, _ensure_nl(lines[src]))
        return b"".join(lines)
    if kind == "shuffle_rows":
        lines = [_ensure_nl(x) for x in _lines(data)]
        head, body = (lines[:1], lines[1:]) if not xml or rng.random() < 0.5 else ([], lines)
        if xml and head == []:  # shuffle a window of an XML file (keeps most of it well-formed-ish)
            lo = int(rng.integers(0, max(len(body) - 1, 1)))
            hi = min(len(body), lo + int(rng.integers(2, 12)))
            window = body[lo:hi]
            rng.shuffle(window)
            return b"".join(body[:lo] + window + body[hi:])
        order = rng.permutation(len(body))
        return b"".join(head + [body[i] for i in order])
    if kind == "drop_lines":
        lines = _lines(data)
        if not lines:
            return data
        lo = int(rng.integers(0, len(lines)))
        hi = min(len(lines), lo + int(rng.integers(1, 6)))
        return b"".join(lines[:lo] + lines[hi:])
    if kind == "ragged_row":
        lines = _lines(data)
        if len(lines) < 2:
            return data
        i = int(rng.integers(1, len(lines)))
        line = lines[i].rstrip(b"\r\n")
        sep = b"," if b"," in line else b"  "
        fields = line.split(sep)
        if rng.random() < 0.5 and len(fields) > 1:
            del fields[int(rng.integers(0, len(fields)))]
        else:
            fields.insert(int(rng.integers(0, len(fields) + 1)), b"1")
        lines[i] = sep.join(fields) + b"\n"
        return b"".join(lines)
    if kind == "header_mangle":
        lines = _lines(data)
        if not lines:
            return data
        line = lines[0].rstrip(b"\r\n")
        fields = line.split(b",")
        j = int(rng.integers(0, len(fields)))
        choice = int(rng.integers(0, 5))
        if choice == 0:
            fields[j] = fields[j].upper()
        elif choice == 1:
            fields[j] = b""
        elif choice == 2:
            fields[j] = fields[int(rng.integers(0, len(fields)))]  # a duplicated name
        elif choice == 3:
            fields[j] = b'"' + fields[j] + b'"'
        else:
            del fields[j]
        lines[0] = b",".join(fields) + b"\n"
        return b"".join(lines)
    if kind == "xml_break":
        return _xml_break(data, rng)
    if kind == "line_endings":
        text = data.replace(b"\r\n", b"\n")
        choice = int(rng.integers(0, 3))
        if choice == 0:
            return text.replace(b"\n", b"\r\n")
        if choice == 1:
            return text.replace(b"\n", b"\r")
        return b"".join(x.rstrip(b"\n") + (b"\r\n" if rng.random() < 0.5 else b"\n") for x in _lines(text))
    if kind == "other_encoding":
        return _other_encoding(data, rng)
    if kind == "random_bytes":
        return rng.integers(0, 256, int(rng.integers(1, 4096)), dtype=np.uint8).tobytes()
    if kind == "empty":
        return [b"", b"\n", b"   \n\n", b"\r\n", BOM][int(rng.integers(0, 5))]
    if kind == "binary_garbage":
        choice = int(rng.integers(0, 5))
        if choice == 0:
            return gzip.compress(data, mtime=0)  # a compressed file under the plain name
        if choice == 1:
            return b"\x00" * int(rng.integers(1, 4096))
        if choice == 2:  # NUL bytes inside the text
            buf = bytearray(data)
            for _ in range(int(rng.integers(1, 6))):
                buf.insert(int(rng.integers(0, len(buf) + 1)), 0)
            return bytes(buf)
        if choice == 3:  # a PNG signature and random bytes
            return b"\x89PNG\r\n\x1a\n" + rng.integers(0, 256, 512, dtype=np.uint8).tobytes()
        cut = int(rng.integers(0, max(n, 1)))  # random bytes spliced into the file
        junk = rng.integers(0, 256, int(rng.integers(1, 64)), dtype=np.uint8).tobytes()
        return data[:cut] + junk + data[cut:]
    raise ValueError(f"unknown mutation kind {kind!r}")


def _text_in_number(data: bytes, rng: np.random.Generator, *, xml: bool) -> bytes:
    """Replace one or a few numbers of the file by a value of :data:`_NOT_NUMBERS`."""
    out = data
    for _ in range(int(rng.integers(1, 3))):
        if xml:
            spans = [m.span() for m in _NUMBER.finditer(out)]
        else:  # whole fields of data rows (not the header)
            spans = []
            first_nl = out.find(b"\n")
            for m in re.finditer(rb"[^,\s]+", out[first_nl + 1 :] if first_nl >= 0 else b""):
                spans.append((m.start() + first_nl + 1, m.end() + first_nl + 1))
        if not spans:
            return out
        lo, hi = spans[int(rng.integers(0, len(spans)))]
        out = out[:lo] + _NOT_NUMBERS[int(rng.integers(0, len(_NOT_NUMBERS)))] + out[hi:]
    return out


def _xml_break(data: bytes, rng: np.random.Generator) -> bytes:
    """XML-specific breakage: tags, attributes, entities, structure."""
    choice = int(rng.integers(0, 13))
    if choice == 12:  # the XML declaration's encoding garbled
        junk = bytes(rng.choice(list(b"UTF-8 _x1'\"\xc3\xa9"), int(rng.integers(0, 8))).tolist())
        return re.sub(
            rb"encoding=([\"'])[^\"']*\1", lambda m: b"encoding=" + m.group(1) + junk + m.group(1), data
        )
    tags = [m.span() for m in re.finditer(rb"<[^>]*>", data)]
    if not tags:
        return data + b"<"
    lo, hi = tags[int(rng.integers(0, len(tags)))]
    tag = data[lo:hi]
    if choice == 0:  # a tag removed (unbalanced)
        return data[:lo] + data[hi:]
    if choice == 1:  # a tag renamed
        return data[:lo] + re.sub(rb"^(</?)([\w:-]+)", rb"\1\2x", tag) + data[hi:]
    if choice == 2:  # an attribute removed
        return data[:lo] + re.sub(rb'\s[\w:-]+="[^"]*"', b"", tag, count=1) + data[hi:]
    if choice == 3:  # an unclosed attribute quote
        return data[:lo] + tag.replace(b'"', b"", 1) + data[hi:]
    if choice == 4:  # an undefined entity
        return data[:lo] + b"&bogus;" + data[lo:]
    if choice == 5:  # an unknown element
        return data[:hi] + b"<unexpected a='1'>text</unexpected>" + data[hi:]
    if choice == 6:  # a second root element
        return data + b"<fcd-export><timestep time='0'/></fcd-export>\n"
    if choice == 7:  # a DOCTYPE with an internal entity used in an attribute
        body = data.split(b"?>", 1)[-1] if data.startswith(b"<?xml") else data
        return b'<?xml version="1.0"?><!DOCTYPE r [<!ENTITY e "12">]>' + body.replace(b'"0', b'"&e;', 1)
    if choice == 8:  # an attribute duplicated
        m = re.search(rb'\s[\w:-]+="[^"]*"', tag)
        return data[:lo] + (tag.replace(m.group(0), m.group(0) * 2, 1) if m else tag) + data[hi:]
    if choice == 9:  # CDATA and a comment in odd places
        return data[:hi] + b"<![CDATA[1,2,3]]><!-- x -->" + data[hi:]
    if choice == 10:  # the element's content emptied up to its end tag
        end = data.find(b"</", hi)
        return data[:hi] + data[end:] if end > 0 else data[:hi]
    return data[:lo] + b"<" + data[lo:]  # a stray '<'


def _other_encoding(data: bytes, rng: np.random.Generator) -> bytes:
    """The file in another encoding: UTF-16/32 (with a BOM), or Latin-1 / cp1252 with accented text."""
    text = data.decode("utf-8", errors="replace")
    choice = int(rng.integers(0, 4))
    if choice == 0:
        return text.encode("utf-16")
    if choice == 1:
        return text.encode("utf-32")
    words = ["Straße", "Café", "Zürich", "naïve", "€5"]
    pos = [m.start() for m in re.finditer(r"[,\n\"]", text)] or [0]
    for _ in range(int(rng.integers(1, 4))):
        p = pos[int(rng.integers(0, len(pos)))] + 1
        text = text[:p] + words[int(rng.integers(0, len(words)))] + text[p:]
    return text.encode("latin-1" if choice == 2 else "cp1252", errors="replace")


# -------------------------------------------------------------------------------------- targets


@dataclass
class Target:
    """One reader and the fixture files it is fuzzed with."""

    name: str
    files: dict[str, bytes]
    """File name -> pristine bytes (all written into one folder)."""
    read: Callable[[Path, str], Any]
    """Read the folder, given the name of the mutated file (a track table, or a road)."""
    xml: bool
    mutated: tuple[str, ...] = ()
    """Files that are mutated, in turn (default: every file)."""
    returns: str = "tracks"
    """What a read gives: ``"tracks"`` (a validated track table) or ``"road"`` (a :class:`Road`)."""

    def kinds(self) -> tuple[str, ...]:
        """Mutation kinds that apply to this reader's files."""
        return XML_KINDS if self.xml else CSV_KINDS


def _ngsim_target(tmp: Path) -> Target:
    from mpcmerge.data.readers.ngsim import NGSIM_TEXT_COLUMNS, ngsim_road, read_ngsim
    from tests.data.readers.test_ngsim import _us101_rows, _write_csv

    rows = _us101_rows()
    csv = _write_csv(tmp / "ngsim.csv", rows).read_bytes()
    text = pd.DataFrame(rows)[list(NGSIM_TEXT_COLUMNS)]
    lines = ["  ".join(f"{v:.3f}" if isinstance(v, float) else str(v) for v in r) for r in text.to_numpy()]
    txt = ("\n".join(lines) + "\n").encode()

    def read(folder: Path, name: str) -> pd.DataFrame:
        tracks = (
            read_ngsim(folder / name, site="us101") if name.endswith(".txt") else read_ngsim(folder / name)
        )
        ngsim_road(tracks, source=str(folder / name))  # the road builder is fuzzed with the reader
        return tracks

    return Target("ngsim", {"ngsim.csv": csv, "trajectories-0750am-0805am.txt": txt}, read, xml=False)


def _recording_target(tmp: Path, name: str) -> Target:
    from mpcmerge.data.readers.highd import read_exid, read_highd_with_road
    from tests.data.readers.test_highd import _write_exid, _write_highd

    folder = tmp / name
    folder.mkdir()
    (_write_highd if name == "highd" else _write_exid)(folder)
    files = {p.name: p.read_bytes() for p in sorted(folder.iterdir())}

    def read(folder: Path, _name: str) -> pd.DataFrame:
        if name == "highd":  # the tracks and the road of the lane markings
            return read_highd_with_road(folder)[0]
        return read_exid(folder)  # exiD: no road (per-vehicle frames, no map read)

    # read_exid needs only the tracks and the recording meta (tracksMeta must exist, unread)
    mutated = tuple(f for f in files if name == "highd" or not f.endswith("tracksMeta.csv"))
    return Target(name, files, read, xml=False, mutated=mutated)


def write_fcd(path: Path) -> Path:
    """A small FCD file in the layout ``sumo --fcd-output`` writes: a ramp vehicle merging beside
    two mainline vehicles, one of them with ``acceleration`` and ``speedLat``."""
    lines = [
        '<?xml version="1.0" encoding="UTF-8"?>',
        "",
        '<fcd-export xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" '
        'xsi:noNamespaceSchemaLocation="http://sumo.dlr.de/xsd/fcd_file.xsd">',
    ]
    for k in range(20):
        t = 0.1 * k
        lines.append(f'    <timestep time="{t:.2f}">')
        lines.append(
            f'        <vehicle id="5" x="{100 + 20 * t + 2.3:.6f}" y="-1.750000" angle="90.000000" '
            f'type="DEFAULT_VEHTYPE" speed="{20 + t:.6f}" pos="{20 * t:.6f}" lane="main_in_2" '
            'slope="0.000000" acceleration="1.000000" speedLat="0.000000"/>'
        )
        lines.append(
            f'        <vehicle id="6" x="{140 + 22 * t:.6f}" y="-5.250000" angle="90.000000" '
            f'type="DEFAULT_VEHTYPE" speed="22.000000" pos="{22 * t:.6f}" lane="main_in_1" '
            'slope="0.000000"/>'
        )
        lane = "accel_0" if k < 12 else "accel_1"
        lines.append(
            f'        <vehicle id="7" x="{90 + 18 * t:.6f}" y="{-8.75 + 0.15 * k:.6f}" angle="88.000000" '
            f'type="DEFAULT_VEHTYPE" speed="18.000000" pos="{18 * t:.6f}" lane="{lane}" '
            'slope="0.000000" length="4.800000" width="1.900000"/>'
        )
        lines.append("    </timestep>")
    lines.append("</fcd-export>")
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def _fcd_target(tmp: Path) -> Target:
    from mpcmerge.data.sumo.fcd import read_sumo_fcd

    data = write_fcd(tmp / "fcd.xml").read_bytes()

    def read(folder: Path, name: str) -> pd.DataFrame:
        return read_sumo_fcd(folder / name)

    return Target("sumo_fcd", {"fcd.xml": data}, read, xml=True)


def _commonroad_target(tmp: Path) -> Target:
    from mpcmerge.data.readers.commonroad import read_commonroad_with_road
    from tests.data.readers.test_commonroad import _write_scenario

    data = _write_scenario(tmp / "ZAM_Merge-1_1_T-1.xml").read_bytes()

    def read(folder: Path, name: str) -> pd.DataFrame:
        return read_commonroad_with_road(folder / name).tracks  # the road of the lanelets built too

    return Target("commonroad", {"ZAM_Merge-1_1_T-1.xml": data}, read, xml=True)


def _sumo_net_target(tmp: Path) -> Target:
    from mpcmerge.data.sumo.road import road_from_net
    from mpcmerge.data.sumo.runner import lane_table
    from mpcmerge.data.sumo.scenario import ScenarioConfig, build_network

    cfg = ScenarioConfig.preset("taper")
    data = build_network(cfg, tmp).read_bytes()
    lanes = lane_table(cfg)

    def read(folder: Path, name: str) -> Road:
        return road_from_net(folder / name, lanes, origin_y_m=cfg.boundary_y_m)

    return Target("sumo_net", {"merge.net.xml": data}, read, xml=True, returns="road")


READERS: dict[str, Callable[[Path], Target]] = {
    "ngsim": _ngsim_target,
    "highd": lambda tmp: _recording_target(tmp, "highd"),
    "exid": lambda tmp: _recording_target(tmp, "exid"),
    "sumo_fcd": _fcd_target,
    "commonroad": _commonroad_target,
    "sumo_net": _sumo_net_target,
}
"""Reader name -> builder of its :class:`Target` (fixture files written into a folder). The track
readers (``returns="tracks"``) build their roads as they read; ``sumo_net`` is the SUMO network's road
builder alone (``returns="road"``)."""
TRACK_READERS = tuple(name for name in READERS if name != "sumo_net")
"""The targets that return a track table."""


def available(name: str) -> bool:
    """Whether the reader can run here (CommonRoad needs ``commonroad-io``)."""
    return name != "commonroad" or importlib.util.find_spec("commonroad") is not None


# -------------------------------------------------------------------------------------- reading


@dataclass
class Outcome:
    """What one read of a mutated file ended in."""

    kind: str
    file: str
    outcome: str
    """``"table"``, ``"data_format_error"`` or ``"other"``."""
    message: str = ""
    error_type: str = ""
    traceback: str = ""
    guarded: bool = False
    """A DataFormatError of the readers' last-resort guard (an error no check foresaw)."""
    table: pd.DataFrame | None = field(default=None, repr=False)
    seconds: float = 0.0


TIMEOUT_S = 20.0
"""A read that takes longer is stopped and counted as ``other`` (``ReadTimeout``): a hang."""


class ReadTimeout(BaseException):
    """Raised into a read that exceeds its time (a BaseException: no reader's handler catches it)."""


def _on_alarm(signum: int, frame: object) -> None:
    raise ReadTimeout(f"the read took longer than its timeout ({signum})")


@contextlib.contextmanager
def _time_limit(seconds: float | None) -> Iterator[None]:
    """Raise :class:`ReadTimeout` into the block after ``seconds`` (POSIX main thread; else no limit)."""
    usable = (
        seconds and hasattr(signal, "setitimer") and threading.current_thread() is threading.main_thread()
    )
    if not usable:
        yield
        return
    previous = signal.signal(signal.SIGALRM, _on_alarm)
    signal.setitimer(signal.ITIMER_REAL, float(seconds or 0.0))
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0.0)
        signal.signal(signal.SIGALRM, previous)


def read_mutated(
    target: Target, folder: Path, file: str, data: bytes, kind: str, *, timeout_s: float | None = TIMEOUT_S
) -> Outcome:
    """Write the fixture set with ``file`` replaced by ``data`` into ``folder``, read it, classify.

    Warnings are errors during the read (as under the test suite's ``filterwarnings = error``); a
    read longer than ``timeout_s`` is stopped and counted as ``other`` (a hang).
    """
    folder.mkdir(parents=True, exist_ok=True)
    for name, pristine in target.files.items():
        (folder / name).write_bytes(data if name == file else pristine)
    paths = [str(folder / name) for name in target.files]
    t0 = time.perf_counter()
    try:
        with warnings.catch_warnings(), _time_limit(timeout_s):
            warnings.simplefilter("error")
            table = target.read(folder, file)
    except DataFormatError as exc:
        seconds = time.perf_counter() - t0
        msg = str(exc)
        if any(p in msg for p in paths):
            return Outcome(
                kind,
                file,
                "data_format_error",
                msg,
                type(exc).__name__,
                traceback.format_exc(limit=-8) if UNEXPECTED in msg else "",
                guarded=UNEXPECTED in msg,
                seconds=seconds,
            )
        return Outcome(
            kind, file, "other", f"the message names no file: {msg}", type(exc).__name__, seconds=seconds
        )
    except (KeyboardInterrupt, MemoryError):
        raise
    except BaseException as exc:
        seconds = time.perf_counter() - t0
        return Outcome(
            kind, file, "other", str(exc), type(exc).__name__, traceback.format_exc(limit=-8), seconds=seconds
        )
    seconds = time.perf_counter() - t0
    if target.returns == "road":
        if not isinstance(table, Road):
            return Outcome(
                kind, file, "other", f"returned {type(table).__name__}", "NotARoad", seconds=seconds
            )
        return Outcome(kind, file, "table", seconds=seconds)
    if not isinstance(table, pd.DataFrame):
        return Outcome(kind, file, "other", f"returned {type(table).__name__}", "NotATable", seconds=seconds)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            again = validate_tracks(table, source="returned table")
        pd.testing.assert_frame_equal(again, table)
    except Exception as exc:  # the reader returned a table that is not a validated one
        return Outcome(kind, file, "other", f"returned table fails validation: {exc}", "InvalidTable")
    return Outcome(kind, file, "table", table=table, seconds=seconds)


def cases(target: Target, n: int, seed: int, reader_index: int) -> list[tuple[str, str, int]]:
    """The ``n`` cases of a reader: (mutation kind, mutated file, case seed), kinds and files in turn."""
    kinds = target.kinds()
    files = list(target.mutated or target.files)
    out = []
    for i in range(n):
        kind = kinds[i % len(kinds)]
        file = files[(i // len(kinds)) % len(files)]
        out.append((kind, file, i))
    return out


def case_rng(seed: int, reader_index: int, i: int) -> np.random.Generator:
    """The generator of case ``i`` of a reader (independent of the other cases)."""
    return np.random.default_rng([seed, reader_index, i])


# ----------------------------------------------------------------------------------------- main

EXAMPLES_PER_KEY = 3
OUTCOMES = ("table", "data_format_error", "guarded", "other")
"""Counted outcomes; the ``guarded`` DataFormatErrors (the last-resort guard's) are among the others."""


def _save_example(
    examples: list[dict[str, Any]], res: Outcome, case: int, data: bytes, name: str, folder: Path | None
) -> None:
    """Keep the first few examples of each error type, and their mutated input files."""
    if len([e for e in examples if e["error_type"] == res.error_type]) >= EXAMPLES_PER_KEY:
        return
    saved = None
    if folder is not None:
        folder.mkdir(parents=True, exist_ok=True)
        saved_path = folder / f"{name}_case{case}_{res.kind}_{res.file}"
        saved_path.write_bytes(data)
        saved = str(saved_path)
    examples.append(
        {
            "case": case,
            "kind": res.kind,
            "file": res.file,
            "error_type": res.error_type,
            "message": res.message[:2000],
            "traceback": res.traceback[-4000:],
            "input": saved,
        }
    )


def run(
    names: list[str], n: int, seed: int, examples_dir: Path | None, timeout_s: float | None = TIMEOUT_S
) -> dict[str, Any]:
    """Fuzz each reader with ``n`` mutated files; counts per mutation kind and first examples."""
    results: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="fuzz_readers_") as tmp_name:
        tmp = Path(tmp_name)
        for name in names:
            if not available(name):
                results[name] = {"skipped": "commonroad-io is not installed"}
                print(f"[{name}] skipped: commonroad-io is not installed", file=sys.stderr)
                continue
            build = tmp / f"{name}_fixture"
            build.mkdir()
            target = READERS[name](build)
            reader_index = list(READERS).index(name)
            counts: dict[str, dict[str, int]] = {}
            dfe_examples: dict[str, list[str]] = {}
            other_examples: list[dict[str, Any]] = []
            guarded_examples: list[dict[str, Any]] = []
            other_types: dict[str, int] = {}
            slowest = (0.0, "")
            t_start = time.perf_counter()
            last_report = t_start
            all_cases = cases(target, n, seed, reader_index)
            for j, (kind, file, i) in enumerate(all_cases):
                data = mutate(target.files[file], kind, case_rng(seed, reader_index, i), xml=target.xml)
                res = read_mutated(target, tmp / name / "case", file, data, kind, timeout_s=timeout_s)
                c = counts.setdefault(kind, dict.fromkeys(OUTCOMES, 0))
                c[res.outcome] += 1
                c["guarded"] += res.guarded
                if res.seconds > slowest[0]:
                    slowest = (res.seconds, f"case {i} ({kind}, {file})")
                if res.outcome == "data_format_error":
                    ex = dfe_examples.setdefault(kind, [])
                    if len(ex) < EXAMPLES_PER_KEY and res.message not in ex:
                        ex.append(res.message)
                    if res.guarded:
                        _save_example(guarded_examples, res, i, data, name, examples_dir)
                elif res.outcome == "other":
                    other_types[res.error_type] = other_types.get(res.error_type, 0) + 1
                    _save_example(other_examples, res, i, data, name, examples_dir)
                now = time.perf_counter()
                if now - last_report > 10.0 or j == len(all_cases) - 1:
                    last_report = now
                    tot = {k: sum(v[k] for v in counts.values()) for k in OUTCOMES}
                    print(
                        f"[{name}] {j + 1}/{n}  tables {tot['table']}  DataFormatErrors "
                        f"{tot['data_format_error']} (guard {tot['guarded']})  other {tot['other']}  "
                        f"({(j + 1) / (now - t_start):.0f} reads/s)",
                        file=sys.stderr,
                        flush=True,
                    )
            wall = time.perf_counter() - t_start
            totals = {k: sum(v[k] for v in counts.values()) for k in OUTCOMES}
            results[name] = {
                "files": {f: len(b) for f, b in target.files.items()},
                "mutated_files": list(target.mutated or target.files),
                "n": n,
                "wall_s": round(wall, 2),
                "reads_per_s": round(n / wall, 1) if wall > 0 else None,
                "slowest_read_s": round(slowest[0], 4),
                "slowest_case": slowest[1],
                "totals": totals,
                "by_kind": counts,
                "other_types": other_types,
                "other_examples": other_examples,
                "guarded_examples": guarded_examples,
                "data_format_error_examples": dfe_examples,
            }
            shutil.rmtree(tmp / name, ignore_errors=True)
    return results


def _markdown(result: dict[str, Any]) -> list[str]:
    m = result["machine"]
    cfg = result["config"]
    lines = [
        "# Reader fuzzing",
        "",
        f"Machine: {m['cpu']}, {m['cores']} cores, {m['memory_gib']} GiB; Python {m['python']}; "
        f"commit {m['git_commit']}; {m['utc']}.",
        f"`python -m benchmarks.fuzz_readers --n {cfg['n']} --seed {cfg['seed']}`: {cfg['n']} mutated "
        "files per reader (one file of the fixture set mutated, kinds in turn); warnings are errors.",
        "Each read must give a validated table or a DataFormatError naming the file; *other* counts "
        "everything else (target: 0). *guard*: DataFormatErrors of the readers' last-resort guard "
        "(an error no specific check caught), among the DataFormatErrors.",
        "",
        "| reader | mutated files | reads | tables | DataFormatErrors | guard | other | reads/s "
        "| slowest read [s] |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in result["readers"].items():
        if "skipped" in r:
            lines.append(f"| {name} | skipped: {r['skipped']} | | | | | | | |")
            continue
        t = r["totals"]
        lines.append(
            f"| {name} | {', '.join(r['mutated_files'])} | {r['n']} | {t['table']} "
            f"| {t['data_format_error']} | {t['guarded']} | {t['other']} | {r['reads_per_s']} "
            f"| {r['slowest_read_s']} |"
        )
    kinds = list(dict.fromkeys(CSV_KINDS + XML_KINDS))
    names = [k for k, r in result["readers"].items() if "skipped" not in r]
    lines += [
        "",
        "Per mutation kind: tables / DataFormatErrors (guard) / other.",
        "",
        "| kind | " + " | ".join(names) + " |",
        "|---|" + "---|" * len(names),
    ]
    for kind in kinds:
        cells = []
        for name in names:
            c = result["readers"][name]["by_kind"].get(kind)
            cells.append(
                f"{c['table']} / {c['data_format_error']} ({c['guarded']}) / {c['other']}" if c else ""
            )
        lines.append(f"| {kind} | " + " | ".join(cells) + " |")
    others = [(k, r["other_types"]) for k, r in result["readers"].items() if r.get("other_types")]
    text = "; ".join(f"{k}: {v}" for k, v in others) if others else "none"
    return [*lines, "", f"Other outcomes: {text}."]


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=300, help="mutated files per reader (default 300)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--readers", default=",".join(READERS), help=f"comma-separated subset of {','.join(READERS)}"
    )
    parser.add_argument("--out", default="benchmarks/results")
    parser.add_argument(
        "--timeout", type=float, default=TIMEOUT_S, help=f"seconds per read (default {TIMEOUT_S:g}; 0: none)"
    )
    args = parser.parse_args(argv)
    names = [x.strip() for x in args.readers.split(",") if x.strip()]
    unknown = [x for x in names if x not in READERS]
    if unknown:
        parser.error(f"unknown reader(s) {unknown}; expected a subset of {list(READERS)}")
    out = Path(args.out)
    examples_dir = out / "fuzz_readers_examples"
    shutil.rmtree(examples_dir, ignore_errors=True)
    readers = run(names, args.n, args.seed, examples_dir, args.timeout or None)
    result = {
        "benchmark": "fuzz_readers",
        "machine": machine_info(),
        "config": {"n": args.n, "seed": args.seed, "readers": names, "timeout_s": args.timeout},
        "readers": readers,
        "other_total": sum(r.get("totals", {}).get("other", 0) for r in readers.values()),
        "guarded_total": sum(r.get("totals", {}).get("guarded", 0) for r in readers.values()),
    }
    write_json(result, out / "fuzz_readers.json")
    lines = _markdown(result)
    with atomic_open(out / "fuzz_readers.md", "w") as fh:
        fh.write("\n".join(lines) + "\n")
    print("\n".join(lines))
    return result


if __name__ == "__main__":
    main()
