"""Readers give a validated table or a DataFormatError naming the file, whatever bytes the file holds.

The mutated files are copies of the fixtures the reader tests write (``benchmarks/fuzz_readers.py``
builds them with the same writers); ``python -m benchmarks.fuzz_readers --n 10000`` is the long run.
"""

from __future__ import annotations

import gzip
import json
import os
import re
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from benchmarks import fuzz_readers as fz
from mpcmerge.data.readers import _common
from mpcmerge.data.readers._common import UNEXPECTED, _check_text
from mpcmerge.data.readers.highd import read_exid, read_highd
from mpcmerge.data.readers.ngsim import read_ngsim
from mpcmerge.data.schema import validate_tracks
from mpcmerge.data.sumo.fcd import read_sumo_fcd
from mpcmerge.exceptions import DataFormatError
from mpcmerge.types import LaneRole

READERS = [name for name in fz.READERS if fz.available(name)]
TRACK_READERS = [name for name in fz.TRACK_READERS if fz.available(name)]
CASES_PER_KIND = 12
"""Fast suite: 12 mutated files of every kind per reader (156 to 168 reads per reader)."""


@pytest.fixture(scope="module")
def targets(tmp_path_factory: pytest.TempPathFactory) -> dict[str, fz.Target]:
    out = {}
    for name in READERS:
        folder = tmp_path_factory.mktemp(f"fixture_{name}")
        out[name] = fz.READERS[name](folder)
    return out


def _pristine(target: fz.Target, folder: Path) -> Iterator[tuple[str, pd.DataFrame]]:
    """Each mutated file of the target and the table of the unmutated fixture set."""
    for file in target.mutated or target.files:
        res = fz.read_mutated(target, folder, file, target.files[file], "none")
        assert res.outcome == "table", res.message
        assert res.table is not None
        yield file, res.table


# ------------------------------------------------------------------------------------ fuzzing


@pytest.mark.parametrize("name", READERS)
def test_mutated_fixtures_give_a_table_or_a_data_format_error_naming_the_file(
    name: str, targets: dict[str, fz.Target], tmp_path: Path
) -> None:
    target = targets[name]
    index = list(fz.READERS).index(name)
    n = CASES_PER_KIND * len(target.kinds())
    outcomes: dict[str, int] = {"table": 0, "data_format_error": 0, "guarded": 0}
    for kind, file, i in fz.cases(target, n, seed=0, reader_index=index):
        data = fz.mutate(target.files[file], kind, fz.case_rng(0, index, i), xml=target.xml)
        res = fz.read_mutated(target, tmp_path / "case", file, data, kind)
        assert res.outcome != "other", (
            f"case {i} ({kind}, {file}): {res.error_type}: {res.message}\n{res.traceback}"
        )
        outcomes[res.outcome] += 1
        outcomes["guarded"] += res.guarded
        # the common mutation kinds get specific messages, not the last-resort guard's
        assert not res.guarded, f"case {i} ({kind}, {file}): {res.message}\n{res.traceback}"
    assert outcomes["table"] > 0
    assert outcomes["data_format_error"] > 0


@pytest.mark.parametrize("name", READERS)
def test_arbitrary_bytes_in_place_of_a_file(
    name: str, targets: dict[str, fz.Target], tmp_path_factory: pytest.TempPathFactory
) -> None:
    target = targets[name]
    folder = tmp_path_factory.mktemp(f"bytes_{name}")
    files = list(target.mutated or target.files)

    @settings(max_examples=40, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
    @given(which=st.integers(0, len(files) - 1), data=st.binary(max_size=3000))
    def check(which: int, data: bytes) -> None:
        res = fz.read_mutated(target, folder, files[which], data, "hypothesis")
        assert res.outcome != "other", f"{res.error_type}: {res.message}\n{res.traceback}"

    check()


@pytest.mark.parametrize("name", READERS)
def test_bytes_spliced_into_a_fixture(
    name: str, targets: dict[str, fz.Target], tmp_path_factory: pytest.TempPathFactory
) -> None:
    target = targets[name]
    folder = tmp_path_factory.mktemp(f"splice_{name}")
    files = list(target.mutated or target.files)

    @settings(max_examples=40, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
    @given(which=st.integers(0, len(files) - 1), at=st.floats(0, 1), junk=st.binary(min_size=1, max_size=40))
    def check(which: int, at: float, junk: bytes) -> None:
        pristine = target.files[files[which]]
        cut = int(at * len(pristine))
        res = fz.read_mutated(target, folder, files[which], pristine[:cut] + junk + pristine[cut:], "splice")
        assert res.outcome != "other", f"{res.error_type}: {res.message}\n{res.traceback}"

    check()


# ----------------------------------------------------------------- what valid variants produce


@pytest.mark.parametrize("name", TRACK_READERS)
@pytest.mark.parametrize(
    "variant",
    [
        pytest.param(lambda b: fz.BOM + b, id="utf8-bom"),
        pytest.param(lambda b: b.replace(b"\n", b"\r\n"), id="crlf"),
    ],
)
def test_a_bom_or_crlf_line_ends_read_the_same_table(
    name: str, variant: Callable[[bytes], bytes], targets: dict[str, fz.Target], tmp_path: Path
) -> None:
    target = targets[name]
    for file, expected in _pristine(target, tmp_path / "pristine"):
        res = fz.read_mutated(target, tmp_path / "variant", file, variant(target.files[file]), "variant")
        assert res.outcome == "table", res.message
        assert res.table is not None
        pd.testing.assert_frame_equal(res.table, expected)


@pytest.mark.parametrize("name", ["ngsim", "highd", "exid"])
def test_shuffled_data_rows_read_the_same_table(
    name: str, targets: dict[str, fz.Target], tmp_path: Path
) -> None:
    target = targets[name]
    for file, expected in _pristine(target, tmp_path / "pristine"):
        lines = target.files[file].splitlines(keepends=True)
        head, body = ([], lines) if file.endswith(".txt") else (lines[:1], lines[1:])
        order = np.random.default_rng(3).permutation(len(body))
        data = b"".join(head + [body[i] for i in order])
        res = fz.read_mutated(target, tmp_path / "shuffled", file, data, "shuffle_rows")
        assert res.outcome == "table", res.message
        assert res.table is not None
        pd.testing.assert_frame_equal(res.table, expected)


def test_non_ascii_utf8_text_is_read(targets: dict[str, fz.Target], tmp_path: Path) -> None:
    target = targets["ngsim"]
    (file, expected), *_ = _pristine(target, tmp_path / "pristine")
    data = target.files[file].decode().replace(",,,,,,", ",Zürich,,,,,", 1)  # O_Zone of row 0
    res = fz.read_mutated(target, tmp_path / "utf8", file, data.encode("utf-8"), "utf8")
    assert res.outcome == "table", res.message
    assert res.table is not None
    pd.testing.assert_frame_equal(res.table, expected)


# ------------------------------------------------------------------------------- encodings


def test_latin1_is_refused_with_the_offset_of_the_first_bad_byte(tmp_path: Path) -> None:
    path = tmp_path / "latin1.csv"
    text = "Vehicle_ID,Location\n1,us-101\n2,Zürich\n"
    path.write_bytes(text.encode("latin-1"))
    offset = text.encode("latin-1").index("ü".encode("latin-1"))
    with pytest.raises(
        DataFormatError,
        match=rf"latin1\.csv: not UTF-8 text: first bad byte at offset {offset} \(line 3, byte 0xfc\); "
        r"re-save the file as UTF-8",
    ):
        read_ngsim(path)


@pytest.mark.parametrize(
    ("data", "hint"),
    [
        ("Vehicle_ID,Frame_ID\n1,2\n".encode("utf-16"), "UTF-16 byte-order mark"),
        ("Vehicle_ID,Frame_ID\n1,2\n".encode("utf-32"), "UTF-32 byte-order mark"),
        (gzip.compress(b"Vehicle_ID,Frame_ID\n1,2\n", mtime=0), "gzip-compressed; decompress it first"),
    ],
)
def test_other_encodings_and_compressed_files_are_named(data: bytes, hint: str, tmp_path: Path) -> None:
    path = tmp_path / "01_tracks.csv"
    path.write_bytes(data)
    with pytest.raises(
        DataFormatError, match=rf"01_tracks\.csv: not UTF-8 text: first bad byte at offset \d+ .*{hint}"
    ):
        _check_text(path, str(path))


def test_nul_bytes_are_binary_data(tmp_path: Path) -> None:
    path = tmp_path / "fcd.xml"
    path.write_bytes(b'<fcd-export>\n<timestep time="0"\x00/>\n</fcd-export>\n')
    with pytest.raises(
        DataFormatError, match=r"fcd\.xml: binary data, not a text file: a NUL byte at offset 31 \(line 2\)"
    ):
        read_sumo_fcd(path)


def test_the_utf8_check_streams_across_chunks(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setattr(_common, "_CHUNK_BYTES", 5)
    path = tmp_path / "f.csv"
    good = "ab\ncdé€\n".encode() * 7  # multi-byte characters split across chunk ends
    path.write_bytes(good)
    _check_text(path, str(path))
    path.write_bytes(good + b"x\xffy")
    with pytest.raises(
        DataFormatError, match=rf"first bad byte at offset {len(good) + 1} \(line 15, byte 0xff\)"
    ):
        _check_text(path, str(path))
    path.write_bytes(good + "é".encode()[:1])  # a truncated character at the end of the file
    with pytest.raises(DataFormatError, match=rf"first bad byte at offset {len(good)} "):
        _check_text(path, str(path))


def test_xml_declaring_another_encoding_is_left_to_the_parser(tmp_path: Path) -> None:
    text = '<?xml version="1.0" encoding="ISO-8859-1"?>\n<fcd-export><!-- Zürich --></fcd-export>\n'
    path = tmp_path / "fcd.xml"
    path.write_bytes(text.encode("latin-1"))
    _check_text(path, str(path), xml=True)
    with pytest.raises(DataFormatError, match=r"fcd\.xml: the FCD file holds no vehicle states"):
        read_sumo_fcd(path)
    path.write_bytes(text.replace("ISO-8859-1", "UTF-8").encode("latin-1"))
    with pytest.raises(DataFormatError, match=r"fcd\.xml: not UTF-8 text"):
        read_sumo_fcd(path)


@pytest.mark.parametrize("name", ["sumo_fcd", "commonroad"])
@pytest.mark.parametrize(
    ("encoding", "message"),
    [
        ("UTD-8", "the XML declaration names the encoding 'UTD-8', which the XML parser does not read"),
        ("UTF--1", "the XML declaration names the encoding 'UTF--1'"),
        ("shift_jis", "the XML declaration names the encoding 'shift_jis'"),
        ("", ""),
        ("UT F-8", "XML declaration not well-formed"),  # not an encoding name: the parser says so
        ("é", "XML declaration not well-formed"),
    ],
)
def test_xml_declaring_an_encoding_the_parser_cannot_read(
    name: str, encoding: str, message: str, targets: dict[str, fz.Target], tmp_path: Path
) -> None:
    if name not in targets:
        pytest.skip("needs commonroad-io")
    target = targets[name]
    (file, data), *_ = target.files.items()
    declared = data.replace(b"encoding='UTF-8'", b'encoding="UTF-8"').replace(
        b'encoding="UTF-8"', f'encoding="{encoding}"'.encode(), 1
    )
    assert declared != data
    res = fz.read_mutated(target, tmp_path, file, declared, "xml_break")
    assert res.outcome == "data_format_error", res.message
    assert not res.guarded, res.traceback
    assert message in res.message


# ------------------------------------------------------------------- specific messages by kind


def _ngsim_csv(targets: dict[str, fz.Target], tmp_path: Path, edit: Callable[[list[str]], None]) -> Path:
    lines = targets["ngsim"].files["ngsim.csv"].decode().splitlines()
    edit(lines)
    path = tmp_path / "ngsim.csv"
    path.write_text("\n".join(lines) + "\n")
    return path


def _set_field(lines: list[str], row: int, column: str, value: str) -> None:
    header = lines[0].split(",")
    fields = lines[row + 1].split(",")
    fields[header.index(column)] = value
    lines[row + 1] = ",".join(fields)


def test_text_in_a_number_field_names_column_row_and_value(
    targets: dict[str, fz.Target], tmp_path: Path
) -> None:
    path = _ngsim_csv(targets, tmp_path, lambda lines: _set_field(lines, 7, "Local_Y", "abc"))
    with pytest.raises(
        DataFormatError,
        match=r"ngsim\.csv: column 'Local_Y', first bad row 7 \(0-based data row\): value 'abc'",
    ):
        read_ngsim(path)
    path = _ngsim_csv(targets, tmp_path, lambda lines: _set_field(lines, 4, "v_Vel", ""))
    with pytest.raises(DataFormatError, match=r"column 'v_Vel', first bad row 4 .*the value is missing"):
        read_ngsim(path)


def test_a_missing_location_names_its_row(targets: dict[str, fz.Target], tmp_path: Path) -> None:
    path = _ngsim_csv(targets, tmp_path, lambda lines: _set_field(lines, 11, "Location", ""))
    with pytest.raises(DataFormatError, match=r"ngsim\.csv: column 'Location', first bad row 11 .*missing"):
        read_ngsim(path)


def test_ids_beyond_2_53_are_refused(targets: dict[str, fz.Target], tmp_path: Path) -> None:
    path = _ngsim_csv(targets, tmp_path, lambda lines: _set_field(lines, 2, "Vehicle_ID", "1e25"))
    with pytest.raises(
        DataFormatError, match=r"column 'Vehicle_ID', first bad row 2 .*'1e\+25' is too large"
    ):
        read_ngsim(path)
    path = _ngsim_csv(targets, tmp_path, lambda lines: _set_field(lines, 3, "Preceding", "9" * 20))
    with pytest.raises(DataFormatError, match=r"column 'Preceding', first bad row 3 .*too large"):
        read_ngsim(path)


def test_a_truncated_file_names_the_file(targets: dict[str, fz.Target], tmp_path: Path) -> None:
    data = targets["highd"].files["01_tracks.csv"]
    folder = tmp_path / "rec"
    folder.mkdir()
    for name, content in targets["highd"].files.items():
        (folder / name).write_bytes(content)
    (folder / "01_tracks.csv").write_bytes(data[: len(data) // 2 + 7])
    with pytest.raises(DataFormatError, match=r"01_tracks\.csv: column '\w+', first bad row \d+"):
        read_highd(folder)


def test_exid_recording_meta_with_a_bad_frame_rate(targets: dict[str, fz.Target], tmp_path: Path) -> None:
    folder = tmp_path / "rec"
    folder.mkdir()
    for name, content in targets["exid"].files.items():
        (folder / name).write_bytes(content)
    meta = folder / "00_recordingMeta.csv"
    meta.write_text(meta.read_text().replace(",25.0,", ",fast,"))
    with pytest.raises(
        DataFormatError, match=r"00_recordingMeta\.csv: column 'frameRate', first bad row 0 .*'fast'"
    ):
        read_exid(folder)


def _fcd(tmp_path: Path, edit: Callable[[str], str]) -> Path:
    path = fz.write_fcd(tmp_path / "fcd.xml")
    path.write_text(edit(path.read_text()))
    return path


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (
            lambda s: s.replace('time="0.30"', 'time="abc"'),
            r"<timestep> 3 \(0-based\): time 'abc' is not a finite",
        ),
        (
            lambda s: s.replace('time="0.30"', 'time="0.20"'),
            r"column 'time', .*vehicle '5' has a second state at time 0.2",
        ),
        (
            lambda s: s.replace('y="-5.250000"', 'y="inf"', 1),
            r"column 'y', first bad row 1 .*'inf' is not a finite",
        ),
        (
            lambda s: s.replace('acceleration="1.000000"', 'acceleration="fast"', 1),
            r"column 'acceleration', first bad row 0: value 'fast' of vehicle '5'",
        ),
        (
            lambda s: s.replace('id="6"', 'id="99999999999999999999"', 1),
            r"column 'id', first bad row 1: .* not an integer",
        ),
        (lambda s: s.replace('id="6"', 'id="car6"', 1), r"column 'id', first bad row 1: vehicle id 'car6'"),
    ],
)
def test_fcd_errors_name_attribute_and_row(edit: Callable[[str], str], match: str, tmp_path: Path) -> None:
    with pytest.raises(DataFormatError, match=r"fcd\.xml: " + match):
        read_sumo_fcd(_fcd(tmp_path, edit))


def test_fcd_route_file_errors(tmp_path: Path) -> None:
    fcd = fz.write_fcd(tmp_path / "fcd.xml")
    routes = tmp_path / "r.rou.xml"
    routes.write_text('<routes><vType id="t" length="long"/><vehicle id="5" type="t"/></routes>')
    with pytest.raises(DataFormatError, match=r"r\.rou\.xml: <vType id='t'> attribute 'length': 'long'"):
        read_sumo_fcd(fcd, routes=routes)
    routes.write_text(
        '<routes><vType id="t"><param key="population" value="sleepy"/></vType>'
        '<vehicle id="5" type="t"/></routes>'
    )
    with pytest.raises(DataFormatError, match=r"r\.rou\.xml: <vType id='t'>: population 'sleepy'"):
        read_sumo_fcd(fcd, routes=routes)


@pytest.mark.skipif(not fz.available("commonroad"), reason="needs commonroad-io")
@pytest.mark.parametrize(
    ("old", "new", "match"),
    [
        ("<x>20.0</x>", "<x>inf</x>", r"dynamic obstacle 10: position .* is not an exact, finite point"),
        (
            "<x>500.0</x>",
            "<x>nan</x>",
            r"lanelet \d+: point 2 of its \w+ bound \[nan, [-\d.]+\] is not a finite",
        ),
        ("<x>0.0</x>", "<x>1e308</x>", r"lanelet \d+: the length of its centre line overflows"),
        (
            'timeStepSize="0.1"',
            'timeStepSize="-0.1"',
            r"the scenario's timeStepSize -0.1 is not a positive number",
        ),
        # commonroad-io's angle normalisation would loop for ever on these
        ("<exact>0.0918</exact>", "<exact>1e25</exact>", r"<orientation> number 1 .*'1e25' is not an angle"),
        ("<exact>0.0918</exact>", "<exact>-inf</exact>", r"<orientation> number 1 .*'-inf' is not an angle"),
    ],
)
def test_commonroad_non_finite_numbers(
    old: str, new: str, match: str, targets: dict[str, fz.Target], tmp_path: Path
) -> None:
    ((file, text),) = ((f, b.decode()) for f, b in targets["commonroad"].files.items())
    assert old in text
    path = tmp_path / file
    path.write_text(text.replace(old, new, 1))
    from mpcmerge.data.readers.commonroad import read_commonroad

    with pytest.raises(DataFormatError, match=rf"{file}: {match}"):
        read_commonroad(path)


@pytest.mark.skipif(not fz.available("commonroad"), reason="needs commonroad-io")
def test_commonroad_neighbours_in_a_circle_are_refused(targets: dict[str, fz.Target], tmp_path: Path) -> None:
    # with a traffic sign without a position, commonroad-io walks the right neighbours for ever
    target = targets["commonroad"]
    (file, data), *_ = target.files.items()
    text = data.decode()
    text = text.replace(
        '<adjacentLeft ref="1" drivingDir="same"/>',
        '<adjacentLeft ref="1" drivingDir="same"/>\n    <adjacentRight ref="1" drivingDir="same"/>',
    )
    text = text.replace(
        "<laneletType>mainCarriageWay</laneletType>",
        '<laneletType>mainCarriageWay</laneletType>\n    <trafficSignRef ref="100"/>',
        1,
    )
    text = text.replace(
        '<dynamicObstacle id="10">',
        '<trafficSign id="100"><trafficSignElement><trafficSignID>274</trafficSignID>'
        "<additionalValue>120</additionalValue></trafficSignElement></trafficSign>\n"
        '<dynamicObstacle id="10">',
        1,
    )
    res = fz.read_mutated(target, tmp_path, file, text.encode(), "xml_break", timeout_s=10)
    assert res.outcome == "data_format_error", f"{res.error_type}: {res.message}"
    assert "lanelets ['1', '2'] are each other's adjacentRight neighbours in a circle" in res.message


# ------------------------------------------------------------------------------- the guard


def test_an_unforeseen_error_becomes_a_data_format_error_naming_the_file(
    monkeypatch: pytest.MonkeyPatch, targets: dict[str, fz.Target], tmp_path: Path
) -> None:
    from mpcmerge.data.readers import ngsim

    path = tmp_path / "ngsim.csv"
    path.write_bytes(targets["ngsim"].files["ngsim.csv"])

    def boom(*args: object) -> None:
        raise TypeError("'<' not supported between instances of 'str' and 'float'")

    monkeypatch.setattr(ngsim, "_select_site", boom)
    with pytest.raises(
        DataFormatError, match=rf"ngsim\.csv: {UNEXPECTED} \(TypeError: '<' not supported"
    ) as info:
        read_ngsim(path)
    assert isinstance(info.value.__cause__, TypeError)


@pytest.mark.parametrize("error", [MemoryError, KeyboardInterrupt, PermissionError])
def test_memory_errors_interrupts_and_os_errors_pass_through(
    error: type[BaseException], monkeypatch: pytest.MonkeyPatch, targets: dict[str, fz.Target], tmp_path: Path
) -> None:
    from mpcmerge.data.readers import highd
    from mpcmerge.data.sumo import fcd

    def boom(*args: object, **kwargs: object) -> None:
        raise error()

    for name, content in targets["highd"].files.items():
        (tmp_path / name).write_bytes(content)
    monkeypatch.setattr(highd, "_infer_highd_accel_lanes", boom)
    with pytest.raises(error):
        read_highd(tmp_path)
    monkeypatch.setattr(fcd, "sumo_to_tracks", boom)
    with pytest.raises(error):
        read_sumo_fcd(fz.write_fcd(tmp_path / "fcd.xml"))


def test_bad_arguments_are_not_blamed_on_the_file(targets: dict[str, fz.Target], tmp_path: Path) -> None:
    path = tmp_path / "ngsim.csv"
    path.write_bytes(targets["ngsim"].files["ngsim.csv"])
    with pytest.raises(ValueError, match="'shoulder' is not a valid LaneRole") as info:
        read_ngsim(path, lane_roles={9: "shoulder"})  # type: ignore[dict-item]
    assert not isinstance(info.value, DataFormatError)
    assert read_ngsim(path, lane_roles={9: LaneRole.MAINLINE}).shape[0] == 60


# --------------------------------------------------------------------------------- benchmark


def test_fuzz_benchmark_writes_counts_and_finds_nothing_else(tmp_path: Path) -> None:
    result = fz.main(["--n", "28", "--readers", "ngsim,sumo_fcd", "--seed", "5", "--out", str(tmp_path)])
    assert result["other_total"] == 0
    saved = json.loads((tmp_path / "fuzz_readers.json").read_text())
    assert (
        saved["readers"]["ngsim"]["totals"]["table"]
        + saved["readers"]["ngsim"]["totals"]["data_format_error"]
        == 28
    )
    assert set(saved["readers"]["sumo_fcd"]["by_kind"]) == set(fz.XML_KINDS)
    assert "| ngsim |" in (tmp_path / "fuzz_readers.md").read_text()
    assert not os.path.exists(tmp_path / "fuzz_readers_examples")


def test_a_hanging_read_is_stopped_and_counted(tmp_path: Path) -> None:
    import time

    def hang(folder: Path, name: str) -> pd.DataFrame:
        time.sleep(30)
        raise AssertionError("not stopped")

    target = fz.Target("slow", {"f.csv": b"a\n1\n"}, hang, xml=False)
    # stopped: not stopped, the read would end after 30 s with an AssertionError (outcome "other",
    # error type AssertionError), however long stopping it takes on a busy machine
    res = fz.read_mutated(target, tmp_path, "f.csv", b"a\n1\n", "none", timeout_s=0.2)
    assert (res.outcome, res.error_type) == ("other", "ReadTimeout")


def test_pristine_fixtures_read_to_validated_tables(targets: dict[str, fz.Target], tmp_path: Path) -> None:
    # every pristine fixture reads to a table that passes validation unchanged (the road target: a road)
    for name, target in targets.items():
        if target.returns == "road":
            for file in target.files:
                res = fz.read_mutated(target, tmp_path / name, file, target.files[file], "none")
                assert res.outcome == "table", res.message
            continue
        for _, table in _pristine(target, tmp_path / name):
            pd.testing.assert_frame_equal(validate_tracks(table), table)


def test_the_sumo_network_road_names_an_unknown_encoding_and_huge_shapes(
    targets: dict[str, fz.Target], tmp_path: Path
) -> None:
    # two findings of `python -m benchmarks.fuzz_readers --readers sumo_net`: a LookupError from an
    # XML declaration's unknown encoding, and overflow warnings from a lane shape of 1e300 m
    target = targets["sumo_net"]
    data = target.files["merge.net.xml"]
    huge = re.sub(rb'(<lane id="main[^"]*"[^>]*? shape=")[-0-9.]+', rb"\g<1>1e300", data, count=1)
    for mutated, match in (
        (data.replace(b'encoding="UTF-8"', b'encoding="UTN-8"', 1), "unknown encoding"),
        (huge, "no usable shape"),
    ):
        assert mutated != data
        res = fz.read_mutated(target, tmp_path / "case", "merge.net.xml", mutated, "regression")
        assert res.outcome == "data_format_error" and match in res.message, res.message
