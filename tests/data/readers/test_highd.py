"""Tests of the highD and exiD readers on tiny recordings written in the published layouts."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest

from mpcmerge.data.readers.highd import (
    EXID_RECORDING_META_COLUMNS,
    EXID_TRACKS_COLUMNS,
    EXID_TRACKS_META_COLUMNS,
    HIGHD_RECORDING_META_COLUMNS,
    HIGHD_TRACKS_COLUMNS,
    HIGHD_TRACKS_META_COLUMNS,
    read_exid,
    read_highd,
)
from mpcmerge.exceptions import ConfigError, DataFormatError
from mpcmerge.types import LaneRole

N = 20
LENGTH, WIDTH = 4.5, 2.0
# lower carriageway (direction 2): lanes 5, 6, 7 between these markings; lane 7 is the acceleration lane
UPPER, LOWER = "8.50;12.00;15.50", "21.00;24.50;28.00;31.50"


# ------------------------------------------------------------------------------------------ highD


def _highd_track(
    vid: int, k: int, *, xc: float, yc: float, xv: float, yv: float, lane: int, prec: int = 0, foll: int = 0
) -> dict[str, float]:
    row = dict.fromkeys(HIGHD_TRACKS_COLUMNS, 0.0)
    row.update(
        frame=k + 1,
        id=vid,
        x=xc - LENGTH / 2,
        y=yc - WIDTH / 2,
        width=LENGTH,
        height=WIDTH,
        xVelocity=xv,
        yVelocity=yv,
        xAcceleration=0.5 if xv > 0 else -0.5,
        precedingId=prec,
        followingId=foll,
        laneId=lane,
    )
    return row


def _write_highd(
    tmp: Path,
    *,
    rate: float = 25.0,
    rows: list[dict[str, float]] | None = None,
    meta_dir: dict[int, int] | None = None,
) -> Path:
    dt = 1.0 / rate
    if rows is None:
        rows = []
        for k in range(N):
            # 1 follows 2 in lane 6; 3 merges left from the acceleration lane 7 into lane 6
            rows.append(_highd_track(1, k, xc=100 + 30 * dt * k, yc=26.25, xv=30.0, yv=0.0, lane=6, prec=2))
            rows.append(_highd_track(2, k, xc=150 + 30 * dt * k, yc=26.25, xv=30.0, yv=0.0, lane=6, foll=1))
            yc = 29.75 - 3.5 * k / (N - 1)
            rows.append(
                _highd_track(
                    3,
                    k,
                    xc=60 + 25 * dt * k,
                    yc=yc,
                    xv=25.0,
                    yv=-3.5 / ((N - 1) * dt),
                    lane=7 if yc > 28.0 else 6,
                )
            )
            # 4 drives on the upper carriageway, to decreasing x
            rows.append(_highd_track(4, k, xc=300 - 28 * dt * k, yc=13.75, xv=-28.0, yv=0.0, lane=3))
    meta_dir = meta_dir or {1: 2, 2: 2, 3: 2, 4: 1}
    pd.DataFrame(rows, columns=list(HIGHD_TRACKS_COLUMNS)).to_csv(tmp / "01_tracks.csv", index=False)
    meta = []
    for vid, direction in meta_dir.items():
        m: dict[str, Any] = dict.fromkeys(HIGHD_TRACKS_META_COLUMNS, 0.0)
        m.update(
            id=vid,
            width=LENGTH,
            height=WIDTH,
            initialFrame=1,
            finalFrame=N,
            numFrames=N,
            **{"class": "Car", "drivingDirection": direction},
        )
        meta.append(m)
    pd.DataFrame(meta, columns=list(HIGHD_TRACKS_META_COLUMNS)).to_csv(tmp / "01_tracksMeta.csv", index=False)
    rec: dict[str, Any] = dict.fromkeys(HIGHD_RECORDING_META_COLUMNS, 0)
    rec.update(
        id=1,
        frameRate=rate,
        locationId=2,
        speedLimit=-1,
        month="09.2017",
        weekDay="Tue",
        startTime="08:38",
        duration=N / rate,
        numVehicles=len(meta_dir),
        numCars=len(meta_dir),
        upperLaneMarkings=UPPER,
        lowerLaneMarkings=LOWER,
    )
    pd.DataFrame([rec], columns=list(HIGHD_RECORDING_META_COLUMNS)).to_csv(
        tmp / "01_recordingMeta.csv", index=False
    )
    return tmp


def test_highd_lower_carriageway(tmp_path: Path) -> None:
    df = read_highd(_write_highd(tmp_path), accel_lane_ids=(7,))
    assert sorted(df["vehicle_id"].unique()) == [1, 2, 3]  # vehicle 4 drives the other way
    v1 = df.query("vehicle_id == 1")
    assert v1["t_s"].to_numpy() == pytest.approx(np.arange(1, N + 1) / 25.0)
    assert (np.diff(v1["s_m"].to_numpy()) > 0).all()
    assert v1["s_m"].iloc[0] == pytest.approx(100.0)  # centre, not the upper-left corner
    # d from the median-side marking (21.0, image y down): lane 6 centre is 5.25 m to its right
    assert v1["d_m"].to_numpy() == pytest.approx(np.full(N, -5.25))
    assert v1["vs_mps"].to_numpy() == pytest.approx(np.full(N, 30.0))
    assert v1["length_m"].iloc[0] == pytest.approx(LENGTH)  # the tracks "width" column
    assert v1["width_m"].iloc[0] == pytest.approx(WIDTH)  # the tracks "height" column
    assert v1["leader_id"].iloc[0] == 2
    assert v1["follower_id"].iloc[0] == -1  # highD 0 means none
    assert df.query("vehicle_id == 2")["follower_id"].iloc[0] == 1


def test_highd_left_merge_from_acceleration_lane(tmp_path: Path) -> None:
    v3 = read_highd(_write_highd(tmp_path), accel_lane_ids=(7,)).query("vehicle_id == 3")
    assert (np.diff(v3["d_m"].to_numpy()) > 0).all()
    assert v3["d_m"].iloc[-1] - v3["d_m"].iloc[0] == pytest.approx(3.5)
    assert (v3["vd_mps"] > 0).all()
    assert v3["v_mps"].iloc[0] == pytest.approx(np.hypot(25.0, 3.5 * 25 / (N - 1)))
    assert list(v3["lane"].iloc[[0, -1]]) == [7, 6]
    assert list(v3["lane_role"].iloc[[0, -1]]) == ["acceleration", "mainline"]


def test_highd_upper_carriageway(tmp_path: Path) -> None:
    _write_highd(tmp_path)
    df = read_highd(tmp_path / "01", driving_direction=1)
    assert set(df["vehicle_id"]) == {4}
    assert (np.diff(df["s_m"].to_numpy()) > 0).all(), "s increases in the driving direction"
    assert df["vs_mps"].to_numpy() == pytest.approx(np.full(N, 28.0))
    assert df["a_mps2"].to_numpy() == pytest.approx(np.full(N, 0.5))
    # reference: the largest upper marking (15.5); the vehicle centre at 13.75 is 1.75 m to its right
    assert df["d_m"].to_numpy() == pytest.approx(np.full(N, -1.75))
    assert set(df["lane_role"]) == {"mainline"}


def test_highd_frame_rate_from_recording_meta(tmp_path: Path) -> None:
    df = read_highd(_write_highd(tmp_path, rate=30.0) / "01_tracks.csv", ramp_lane_ids=[7])
    v1 = df.query("vehicle_id == 1")
    assert np.diff(v1["t_s"].to_numpy()) == pytest.approx(np.full(N - 1, 1 / 30.0))
    assert set(df.query("lane == 7")["lane_role"]) == {"ramp"}


def test_highd_rows_in_any_order(tmp_path: Path) -> None:
    _write_highd(tmp_path)
    expected = read_highd(tmp_path)
    tracks = pd.read_csv(tmp_path / "01_tracks.csv")
    tracks.iloc[::-1].to_csv(tmp_path / "01_tracks.csv", index=False)
    pd.testing.assert_frame_equal(read_highd(tmp_path), expected)


def test_highd_path_forms(tmp_path: Path) -> None:
    _write_highd(tmp_path)
    a = read_highd(tmp_path)
    b = read_highd(tmp_path, recording_id=1)
    c = read_highd(f"{tmp_path}/01_")
    pd.testing.assert_frame_equal(a, b)
    pd.testing.assert_frame_equal(a, c)
    with pytest.raises(FileNotFoundError, match=r"02_tracks\.csv"):
        read_highd(tmp_path, recording_id=2)
    with pytest.raises(ConfigError, match="driving_direction"):
        read_highd(tmp_path, driving_direction=3)
    with pytest.raises(ConfigError, match="both"):
        read_highd(tmp_path, accel_lane_ids=[7], ramp_lane_ids=[7])


def test_highd_missing_column(tmp_path: Path) -> None:
    _write_highd(tmp_path)
    tracks = pd.read_csv(tmp_path / "01_tracks.csv").drop(columns=["xVelocity"])
    tracks.to_csv(tmp_path / "01_tracks.csv", index=False)
    with pytest.raises(DataFormatError, match=r"01_tracks\.csv: missing column\(s\) \['xVelocity'\]"):
        read_highd(tmp_path)


def test_highd_missing_frame_rate(tmp_path: Path) -> None:
    _write_highd(tmp_path)
    meta = pd.read_csv(tmp_path / "01_recordingMeta.csv").drop(columns=["frameRate"])
    meta.to_csv(tmp_path / "01_recordingMeta.csv", index=False)
    with pytest.raises(DataFormatError, match=r"01_recordingMeta\.csv: missing column\(s\) \['frameRate'\]"):
        read_highd(tmp_path)


def test_highd_nan(tmp_path: Path) -> None:
    _write_highd(tmp_path)
    tracks = pd.read_csv(tmp_path / "01_tracks.csv")
    tracks.loc[5, "y"] = np.nan
    tracks.to_csv(tmp_path / "01_tracks.csv", index=False)
    with pytest.raises(DataFormatError, match=r"01_tracks\.csv: column 'y', first bad row"):
        read_highd(tmp_path)


def test_highd_speed_in_kmh_fails_loudly(tmp_path: Path) -> None:
    _write_highd(tmp_path)
    tracks = pd.read_csv(tmp_path / "01_tracks.csv")
    tracks["xVelocity"] *= 3.6
    tracks.to_csv(tmp_path / "01_tracks.csv", index=False)
    with pytest.raises(DataFormatError, match=r"01_tracks\.csv: column 'v_mps'.*units look wrong"):
        read_highd(tmp_path)


def test_highd_empty_and_duplicate(tmp_path: Path) -> None:
    _write_highd(tmp_path)
    tracks = pd.read_csv(tmp_path / "01_tracks.csv")
    pd.concat([tracks, tracks.iloc[[0]]]).to_csv(tmp_path / "01_tracks.csv", index=False)
    with pytest.raises(DataFormatError, match=r"01_tracks\.csv: column 't_s'.*duplicate"):
        read_highd(tmp_path)
    (tmp_path / "01_tracks.csv").write_text("")
    with pytest.raises(DataFormatError, match=r"01_tracks\.csv: the file is empty"):
        read_highd(tmp_path)


def test_highd_vehicle_missing_from_meta(tmp_path: Path) -> None:
    _write_highd(tmp_path, meta_dir={1: 2, 2: 2, 4: 1})
    with pytest.raises(DataFormatError, match=r"01_tracks\.csv: column 'id'.*vehicle 3 is not listed"):
        read_highd(tmp_path)


# ------------------------------------------------------------------------------------------- exiD


def _exid_row(vid: int, k: int, **values: object) -> dict[str, object]:
    row: dict[str, object] = dict.fromkeys(EXID_TRACKS_COLUMNS, 0.0)
    row.update(
        recordingId=0,
        trackId=vid,
        frame=k,
        trackLifetime=k,
        width=WIDTH,
        length=LENGTH,
        laneWidth=3.5,
        leadId=-1,
        rearId=-1,
        leftLeadId=-1,
        leftRearId=-1,
        leftAlongsideId="",
        rightLeadId=-1,
        rightRearId=-1,
        rightAlongsideId="",
        odrRoadId=1,
        odrSectionNo=0,
        odrLaneId=-1,
    )
    row.update(values)
    return row


def _write_exid(tmp: Path, rows: list[dict[str, object]] | None = None) -> Path:
    rate = 25.0
    if rows is None:
        rows = []
        for k in range(N):
            # track 0 merges left from the acceleration lanelet 1001 into the mainline lanelet 1002
            lat = 1.75 * 2 * k / (N - 1)  # 0 -> 3.5 m to the left of the start lane centre
            on_ramp = lat <= 1.75
            rows.append(
                _exid_row(
                    0,
                    k,
                    traveledDistance=25 * k / rate,
                    lonVelocity=25.0,
                    latVelocity=0.1,
                    lonAcceleration=0.3,
                    latLaneCenterOffset=lat if on_ramp else lat - 3.5,
                    laneletId="1001;1003" if k == 0 else (1001 if on_ramp else 1002),
                    laneChange=int(k == N // 2),
                    odrLaneId=-3 if on_ramp else -2,
                )
            )
            rows.append(
                _exid_row(
                    1,
                    k,
                    traveledDistance=30 * k / rate,
                    lonVelocity=30.0,
                    latVelocity=0.0,
                    lonAcceleration=0.0,
                    latLaneCenterOffset=0.2,
                    laneletId=1002,
                    rearId=2,
                )
            )
            rows.append(
                _exid_row(
                    2,
                    k,
                    traveledDistance=30 * k / rate,
                    lonVelocity=30.0,
                    latVelocity=0.0,
                    lonAcceleration=0.0,
                    latLaneCenterOffset="-0.1;3.4",
                    laneletId="1002;1004",
                    leadId=1,
                )
            )
    pd.DataFrame(rows, columns=list(EXID_TRACKS_COLUMNS)).to_csv(tmp / "00_tracks.csv", index=False)
    meta = [
        {
            "recordingId": 0,
            "trackId": v,
            "initialFrame": 0,
            "finalFrame": N - 1,
            "numFrames": N,
            "width": WIDTH,
            "length": LENGTH,
            "class": "car",
        }
        for v in range(3)
    ]
    pd.DataFrame(meta, columns=list(EXID_TRACKS_META_COLUMNS)).to_csv(tmp / "00_tracksMeta.csv", index=False)
    rec: dict[str, Any] = dict.fromkeys(EXID_RECORDING_META_COLUMNS, 0)
    rec.update(
        recordingId=0,
        locationId=1,
        frameRate=rate,
        speedLimit=33.33,
        weekday="monday",
        startTime=8,
        duration=N / rate,
        numTracks=3,
        numVehicles=3,
    )
    pd.DataFrame([rec], columns=list(EXID_RECORDING_META_COLUMNS)).to_csv(
        tmp / "00_recordingMeta.csv", index=False
    )
    return tmp


def test_exid_merge(tmp_path: Path) -> None:
    df = read_exid(_write_exid(tmp_path), lanelet_roles={1001: LaneRole.ACCELERATION})
    v0 = df.query("vehicle_id == 0")
    assert v0["t_s"].to_numpy() == pytest.approx(np.arange(N) / 25.0)
    assert (np.diff(v0["s_m"].to_numpy()) > 0).all()
    d = v0["d_m"].to_numpy()
    assert (np.diff(d) > 0).all(), "the left lane change is continuous and increases d"
    assert d[-1] - d[0] == pytest.approx(3.5)
    assert v0["vd_mps"].to_numpy() == pytest.approx(np.full(N, 3.5 / ((N - 1) / 25.0)))
    assert list(v0["lane"].iloc[[0, -1]]) == [1001, 1002]
    assert list(v0["lane_role"].iloc[[0, -1]]) == ["acceleration", "mainline"]
    assert v0["vs_mps"].to_numpy() == pytest.approx(np.full(N, 25.0))
    assert v0["a_mps2"].iloc[0] == pytest.approx(0.3)
    v1, v2 = df.query("vehicle_id == 1"), df.query("vehicle_id == 2")
    assert v1["follower_id"].iloc[0] == 2
    assert v1["leader_id"].iloc[0] == -1
    assert v2["leader_id"].iloc[0] == 1
    assert v2["d_m"].to_numpy() == pytest.approx(np.full(N, -0.1))  # first of the ';' list
    assert v2["lane"].iloc[0] == 1002


def test_exid_track_id_zero_is_a_vehicle(tmp_path: Path) -> None:
    rows = [
        _exid_row(
            v,
            k,
            traveledDistance=k,
            lonVelocity=25.0,
            latLaneCenterOffset=0.0,
            laneletId=7,
            leadId=0 if v == 1 else -1,
        )
        for v in (0, 1)
        for k in range(N)
    ]
    df = read_exid(_write_exid(tmp_path, rows))
    assert df.query("vehicle_id == 1")["leader_id"].iloc[0] == 0


def test_exid_missing_column_and_bad_list(tmp_path: Path) -> None:
    _write_exid(tmp_path)
    tracks = pd.read_csv(tmp_path / "00_tracks.csv", dtype=str)
    tracks.drop(columns=["laneletId"]).to_csv(tmp_path / "00_tracks.csv", index=False)
    with pytest.raises(DataFormatError, match=r"00_tracks\.csv: missing column\(s\) \['laneletId'\]"):
        read_exid(tmp_path)
    tracks.loc[4, "laneletId"] = np.nan
    tracks.to_csv(tmp_path / "00_tracks.csv", index=False)
    with pytest.raises(DataFormatError, match=r"00_tracks\.csv: column 'laneletId', first bad row 4"):
        read_exid(tmp_path)


def test_exid_several_recordings_need_an_id(tmp_path: Path) -> None:
    _write_exid(tmp_path)
    for name in ("tracks", "tracksMeta", "recordingMeta"):
        (tmp_path / f"01_{name}.csv").write_bytes((tmp_path / f"00_{name}.csv").read_bytes())
    with pytest.raises(ConfigError, match="recording_id"):
        read_exid(tmp_path)
    assert len(read_exid(tmp_path, recording_id=1)) == 3 * N


# -- roles found without options --------------------------------------------------------------------


def test_highd_acceleration_lane_found_from_the_markings_and_the_moves(tmp_path: Path) -> None:
    df = read_highd(_write_highd(tmp_path))  # no lane-id option
    roles = dict(zip(df["lane"], df["lane_role"], strict=True))
    assert roles == {7: "acceleration", 6: "mainline"}  # 3 came in lane 7 and left it to the left
    assert set(read_highd(tmp_path, accel_lane_ids=())["lane_role"]) == {"mainline"}  # the override
    assert set(read_highd(tmp_path, ramp_lane_ids=[7]).query("lane == 7")["lane_role"]) == {"ramp"}


def test_highd_outer_lane_driven_through_is_mainline(tmp_path: Path) -> None:
    dt = 1 / 25.0
    rows = []
    for k in range(N):
        yc = 29.75 - 3.5 * k / (N - 1)  # 3 leaves the outer lane 7 for lane 6 ...
        rows.append(
            _highd_track(3, k, xc=60 + 25 * dt * k, yc=yc, xv=25.0, yv=-4.6, lane=7 if yc > 28.0 else 6)
        )
        for vid in (5, 6):  # ... but 5 and 6 drive through in it: the outer lane is a through lane
            rows.append(_highd_track(vid, k, xc=40 * vid + 25 * dt * k, yc=29.75, xv=25.0, yv=0.0, lane=7))
    df = read_highd(_write_highd(tmp_path, rows=rows, meta_dir={3: 2, 5: 2, 6: 2}))
    assert set(df["lane_role"]) == {"mainline"}


def test_exid_acceleration_lanelet_found_from_the_moves(tmp_path: Path) -> None:
    df = read_exid(_write_exid(tmp_path))  # no lanelet roles
    roles = dict(zip(df["lane"], df["lane_role"], strict=True))
    assert roles == {1001: "acceleration", 1002: "mainline"}
    over = read_exid(tmp_path, lanelet_roles={1001: LaneRole.MAINLINE})
    assert set(over["lane_role"]) == {"mainline"}


def test_ramps_lead_along_the_road_into_the_acceleration_lane() -> None:
    from mpcmerge.data.readers._common import infer_merge_lanes

    # vehicles 1-3: ramp 900 -> 901 -> acceleration 1001 (along), then left into 1002; 4 stays in 1002
    vehicle = np.array([1, 1, 1, 1, 2, 2, 2, 2, 3, 3, 3, 4, 4])
    lane = np.array([900, 901, 1001, 1002, 900, 901, 1001, 1002, 901, 1001, 1002, 1002, 1003])
    change = np.array([0, 0, 0, 1, 0, 0, 0, 1, 0, 0, 1, 0, 0])
    roles, why = infer_merge_lanes(vehicle, lane, change)
    assert roles == {1001: "acceleration", 901: "ramp", 900: "ramp"}
    assert "leave it to the left" in why[1001]
    only_outer, _ = infer_merge_lanes(vehicle, lane, change, candidates=[1003])
    assert only_outer == {}
