"""The road every reader builds from what its format carries (fixtures in each published layout)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from mpcmerge.data.dataset import load_dataset, read_to_folder
from mpcmerge.data.readers.highd import read_highd_with_road
from mpcmerge.data.readers.ngsim import FT_TO_M, NGSIM_CSV_COLUMNS, ngsim_road, read_ngsim
from mpcmerge.exceptions import DataFormatError
from mpcmerge.types import LaneRole
from tests.data.readers.test_commonroad import LANE_W, SEG, _write_us101_like
from tests.data.readers.test_highd import _write_highd
from tests.data.readers.test_ngsim import _row

# ------------------------------------------------------------------------------------------ NGSIM

LANE_FT = 12.0


def _us101_site(path: Path) -> Path:
    """Every US-101 lane driven: vehicles 1-5 keep the centres of lanes 1-5 over the section (0-600 ft
    of Local_Y); vehicle 7 comes down the on-ramp (lane 7), drives the auxiliary lane 6 from 250 ft
    and changes into lane 5; vehicle 8 leaves lane 6 for the off-ramp (lane 8) at 500 ft."""
    rows = []
    n = 60
    for k in range(n):
        for lane in range(1, 6):
            x = (lane - 0.5) * LANE_FT
            rows.append(_row(lane, k, x=x, y=10.0 * k, vel=100.0, lane=lane, prec=0, foll=0, frame0=1000))
        y7 = 150.0 + 6.0 * k  # 150 -> 504 ft
        lane7 = 7 if y7 < 250.0 else (6 if y7 < 400.0 else 5)
        x7 = {7: 6.5, 6: 5.5, 5: 4.5}[lane7] * LANE_FT
        rows.append(_row(7, k, x=x7, y=y7, vel=60.0, lane=lane7, prec=0, foll=0, frame0=1000))
        y8 = 260.0 + 6.0 * k  # 260 -> 614 ft
        lane8 = 6 if y8 < 500.0 else 8
        x8 = {6: 5.5, 8: 6.5}[lane8] * LANE_FT
        rows.append(_row(8, k, x=x8, y=y8, vel=60.0, lane=lane8, prec=0, foll=0, frame0=1000))
    pd.DataFrame(rows, columns=list(NGSIM_CSV_COLUMNS)).to_csv(path, index=False)
    return path


def test_ngsim_road_has_the_documented_lanes_and_the_auxiliary_lanes_extent(tmp_path: Path) -> None:
    tracks = read_ngsim(_us101_site(tmp_path / "us101.csv"))
    road = ngsim_road(tracks, source="us101.csv")
    assert road.lane_ids == [1, 2, 3, 4, 5, 6, 7, 8]
    roles = {ln.lane_id: ln.role for ln in road.lanes}
    assert {roles[k] for k in range(1, 6)} == {LaneRole.MAINLINE}
    assert roles[6] is LaneRole.ACCELERATION and roles[7] is roles[8] is LaneRole.RAMP
    w = LANE_FT * FT_TO_M
    for k in range(1, 7):  # 12-ft strips from the section's left edge
        lane = road.lane(k)
        assert lane.left_d[0] == pytest.approx(-(k - 1) * w, abs=1e-6)
        assert lane.right_d[0] == pytest.approx(-k * w, abs=1e-6)
    assert road.lane(7).left_d[0] == pytest.approx(-6 * w, abs=1e-6)  # right of the auxiliary lane
    # the auxiliary lane spans where vehicles drive in it: 250 ft to 500 ft (front), centres 7.5 ft back
    s6 = tracks.loc[tracks["lane"] == 6, "s_m"]
    # (its 0.5th to 99.5th percentile: within a sample's 1.8 m of the first and last)
    assert road.lane(6).start_s == pytest.approx(s6.min(), abs=1.0)
    assert road.lane(6).end_s == pytest.approx(s6.max(), abs=1.0)
    assert road.lane(1).start_s == pytest.approx(tracks["s_m"].min())
    assert road.lane(1).end_s == pytest.approx(tracks["s_m"].max())
    # the on-ramp feeds the auxiliary lane, which merges into lane 5; the off-ramp merges into none
    assert road.merge_point(7) == (road.lane(7).end_s, 6)
    assert road.merge_point(6) == (road.lane(6).end_s, 5)
    assert road.merge_point(8) is None
    assert road.lane_at(100.0, -2.5 * w) == 3


def test_ngsim_road_refuses_lanes_that_do_not_step_to_the_right(tmp_path: Path) -> None:
    tracks = read_ngsim(_us101_site(tmp_path / "us101.csv"))
    tracks = tracks.assign(d_m=-tracks["d_m"])  # lanes numbered from the right: not NGSIM's layout
    with pytest.raises(DataFormatError, match=r"flipped\.csv: the lanes' median centres do not step"):
        ngsim_road(tracks, source="flipped.csv")


# ------------------------------------------------------------------------------------------ highD


def test_highd_road_is_the_strips_between_the_lane_markings(tmp_path: Path) -> None:
    tracks, road = read_highd_with_road(_write_highd(tmp_path))
    # lower markings 21.0, 24.5, 28.0, 31.5 (image y, down): d = 21.0 - y; lanes 6 and 7 are driven
    assert road.lane_ids == [6, 7]
    assert (road.lane(6).right_d[0], road.lane(6).left_d[0]) == pytest.approx((-7.0, -3.5))
    assert (road.lane(7).right_d[0], road.lane(7).left_d[0]) == pytest.approx((-10.5, -7.0))
    assert road.lane(6).role is LaneRole.MAINLINE and road.lane(7).role is LaneRole.ACCELERATION
    assert road.merge_point(7) == (road.lane(7).end_s, 6)
    s7 = tracks.loc[tracks["lane"] == 7, "s_m"]
    assert road.lane(7).end_s == pytest.approx(s7.max(), abs=1.0)
    assert road.lane(6).start_s == pytest.approx(tracks["s_m"].min())


def test_highd_road_needs_lanes_between_the_markings(tmp_path: Path) -> None:
    folder = _write_highd(tmp_path)
    meta = pd.read_csv(folder / "01_recordingMeta.csv")
    meta["lowerLaneMarkings"] = "40.0;43.5"  # no vehicle drives between these
    meta.to_csv(folder / "01_recordingMeta.csv", index=False)
    with pytest.raises(DataFormatError, match=r"01_recordingMeta\.csv: no lane's vehicles drive between"):
        read_highd_with_road(folder)


# ------------------------------------------------------------------------------------------ CommonRoad


def test_commonroad_road_joins_lanelets_into_lanes(tmp_path: Path) -> None:
    pytest.importorskip("commonroad")
    from mpcmerge.data.readers.commonroad import read_commonroad_with_road

    read = read_commonroad_with_road(_write_us101_like(tmp_path / "USA_US101-1_1_T-1.xml"))
    road = read.road
    assert road is not None
    # 11 -> 21 -> 31 and the other main lanes: one lane each; the on-ramp 41 with the auxiliary lane 26
    assert road.lane_ids == [11, 12, 13, 14, 15, 41, 42]
    assert {road.lane(k).role for k in range(11, 16)} == {LaneRole.MAINLINE}
    assert road.lane(41).role is LaneRole.ACCELERATION and road.lane(42).role is LaneRole.RAMP
    assert road.merge_point(41) == (pytest.approx(2 * SEG), 11)  # the auxiliary lane ends at x = 400
    assert road.merge_point(42) is None
    assert all(road.merge_point(k) is None for k in range(11, 16))  # the network's end is no lane drop
    main = road.lane(11)
    assert (main.start_s, main.end_s) == pytest.approx((0.0, 3 * SEG))
    assert main.right(300.0) == pytest.approx(-LANE_W / 2) and main.left(300.0) == pytest.approx(LANE_W / 2)
    ramp = road.lane(41)  # converges at an angle: from 3 lanes to the right to the road's edge
    assert ramp.right(0.0) == pytest.approx(-4.5 * LANE_W) and ramp.left(0.0) == pytest.approx(-3.5 * LANE_W)
    assert ramp.left(SEG) == pytest.approx(-0.5 * LANE_W) and ramp.left(1.5 * SEG) == pytest.approx(
        -0.5 * LANE_W
    )
    # the tracks' lane column is the road's lane: the merging obstacle ends in lane 11
    v110 = read.tracks.query("vehicle_id == 110")
    assert list(v110["lane"].iloc[[0, -1]]) == [41, 11]


REVERSED = {10 * (sec + 1) + k: 10 * (sec + 1) + 6 - k for sec in range(3) for k in range(1, 6)}
"""The main lanelets numbered the other way: ids grow to the right (15, 25, 35 rightmost). CommonRoad
lanelet ids are natural numbers (commonroad-io refuses -1), so a lane cannot be numbered -1 in a file."""


@pytest.fixture
def variants(tmp_path: Path) -> Path:
    """Two planning-problem variant files of one recording (the second a window from step 30), lanes
    numbered the other way on a road that runs to -x (the target lane is 15), and a follower 100 m
    behind the merging vehicle, in the section before the merge's (another lanelet of its lane)."""
    pytest.importorskip("commonroad")
    folder = tmp_path / "USA_US101-9"
    folder.mkdir()
    common = {"ids": REVERSED, "follower_x0": -50.0, "planning_problem": True, "rotate": True}
    _write_us101_like(folder / "USA_US101-9_1_T-1.xml", **common)
    _write_us101_like(folder / "USA_US101-9_2_T-1.xml", first_step=30, **common)
    return folder


def test_variants_of_one_recording_give_one_event_with_its_follower(variants: Path, tmp_path: Path) -> None:
    summary = read_to_folder("commonroad", variants, tmp_path / "data")
    assert any("are one recording" in line for line in summary["found"])
    ds = load_dataset(tmp_path / "data")
    assert sorted(ds.tracks["vehicle_id"].unique()) == [110, 111, 112]
    events = ds.events
    assert len(events) == 1
    (ev,) = events.to_dict(orient="records")
    assert ev["vehicle_id"] == 110 and ev["target_lane"] == 15
    assert ev["has_follower"] and ev["follower_id"] == 112
    assert ev["follower_G_LCP_m"] == pytest.approx(100.0 - 4.5, abs=0.5)
    assert ds.road is not None and ds.road.lane_ids == [11, 12, 13, 14, 15, 41, 42]
    assert ds.road.merge_point(41) == (pytest.approx(2 * SEG), 15)
    # off the network (the follower before the road's start): lane -1
    off = ds.tracks.loc[(ds.tracks["vehicle_id"] == 112) & (ds.tracks["s_m"] < -5.0), "lane"]
    assert len(off) and set(off) == {-1}


def test_in_the_recorded_loop_the_merged_vehicle_leads_from_its_first_overlap(
    variants: Path, tmp_path: Path
) -> None:
    from mpcmerge.planning.registry import make_planner
    from mpcmerge.sim.closed_loop import make_scenario, run_episode
    from mpcmerge.sim.traffic import TrafficIndex, recorded_traffic

    read_to_folder("commonroad", variants, tmp_path / "data")
    ds = load_dataset(tmp_path / "data")
    (event,) = ds.merge_events()
    hdv = ds.tracks[ds.tracks["vehicle_id"] == 110].reset_index(drop=True)
    scenario = make_scenario(event, hdv)
    n = int(np.floor((scenario.t1_s - scenario.t0_s) / 0.1 + 1e-9)) + 1
    index = TrafficIndex.from_tracks(ds.tracks, ds.events, ds.road)
    times = scenario.t0_s + 0.1 * np.arange(n)
    traffic = recorded_traffic(index, event, times, ego_s0_m=scenario.ego0.s_m, ego_length_m=4.6)
    assert traffic.ego_lane_id == 15
    for planner in ("rule", "mpc"):
        ep = run_episode(scenario, make_planner(planner), None, None, traffic)
        series = ep.series
        s, d = series["s_hdv_m"].to_numpy(), series["d_hdv_m"].to_numpy()
        body = ds.road.overlap_array(15, s, d, 4.5, 1.8) > 0.1
        ahead = s > series["s_ego_m"].to_numpy()
        in_lane = series["in_lane"].to_numpy()
        assert body.any() and not body[0]
        first = int(np.argmax(body))
        assert not in_lane[:first].any()  # never before its body reaches in
        assert in_lane[first:][ahead[first:]].all()  # and from then on, while ahead, its leader
        # the safety metrics take it as the vehicle ahead once it is wholly ahead (beside, not touching,
        # it is no conflict ahead)
        clear = series["gap_m"].to_numpy() > 0
        assert clear[first:].any()
        assert np.isfinite(series["lead_gap_m"].to_numpy()[first:][clear[first:]]).all()
