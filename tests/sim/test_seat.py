"""The ADS in a human's seat in recorded traffic, and that human's own drive as the paired row."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from mpcmerge.data.dataset import load_dataset, read_to_folder
from mpcmerge.exceptions import ConfigError
from mpcmerge.sim.closed_loop import make_scenario
from mpcmerge.sim.evaluate import build_tasks, events_without_seat, run_grid, run_task
from mpcmerge.sim.seat import RecordedDriver, seat_of
from tests.sim.test_traffic import data_dir  # noqa: F401  (the fixture)

FT = 0.3048


def _tracks_by_id(ds):
    return {int(v): g.reset_index(drop=True) for v, g in ds.tracks.groupby("vehicle_id")}


def test_the_ads_takes_the_followers_seat_from_its_recorded_state(data_dir):  # noqa: F811
    ds = load_dataset(data_dir)
    (event,) = ds.merge_events()
    tracks = _tracks_by_id(ds)
    seat = seat_of(event, "follower", tracks)
    assert seat is not None and seat.vehicle_id == int(event.features["follower_id"]) == 3
    scenario = make_scenario(event, tracks[1], seat=seat)
    s0, v0, a0 = seat.states(np.array([scenario.t0_s]))[0]
    assert (scenario.ego0.s_m, scenario.ego0.v_mps, scenario.ego0.a_mps2) == pytest.approx((s0, v0, a0))
    assert scenario.seat_id == 3 and scenario.config.ego_length_m == pytest.approx(seat.length_m)
    # the paper's placement is unchanged without a seat (the two-body replay's Table 3)
    paper = make_scenario(event, tracks[1])
    assert paper.ego0.v_mps == pytest.approx(13.72) and paper.seat_id == -1
    (task,) = build_tasks(ds, ["mpc"], ["none"], traffic="recorded")
    assert task.seat is not None and task.seat.vehicle_id == 3
    (hdv_task,) = build_tasks(ds, ["mpc"], ["none"], traffic="hdv")
    assert hdv_task.seat is None


def test_the_human_row_is_the_seats_recorded_drive(data_dir):  # noqa: F811
    """(The synthetic scene's follower drives through the merging HDV, so its replay collides: the
    human row is the record, whatever it holds. The readers' fixtures below are consistent drives,
    and there the human row touches nobody.)"""
    ds = load_dataset(data_dir)
    rows = run_grid(ds, ["human", "mpc"], ["cv"], traffic="recorded")
    human = rows[rows["planner"] == "human"].iloc[0]
    assert human["predictor"] == "none" and human["seat"] == "follower" and human["seat_id"] == 3
    assert human["progress_ratio"] == pytest.approx(1.0, abs=1e-12)
    (task,) = build_tasks(ds, ["human"], ["none"], traffic="recorded", keep_series=True)
    _, episode = run_task(task)
    assert episode is not None
    track = _tracks_by_id(ds)[3]
    t = episode.series["t_s"].to_numpy()
    assert episode.series["s_ego_m"].to_numpy() == pytest.approx(np.interp(t, track["t_s"], track["s_m"]))
    v = np.interp(t, track["t_s"], track["vs_mps"])
    assert episode.series["v_ego_mps"].to_numpy() == pytest.approx(v)
    (event,) = ds.merge_events()
    tracks = _tracks_by_id(ds)
    track = tracks[3]
    scenario = make_scenario(event, tracks[1], seat=seat_of(event, "follower", tracks))
    recorded = np.interp([scenario.t0_s, scenario.t1_s], track["t_s"], track["s_m"])
    assert human["distance_m"] == pytest.approx(recorded[1] - recorded[0], abs=1e-9)
    mpc = rows[rows["planner"] == "mpc"].iloc[0]
    assert mpc["human_distance_m"] == pytest.approx(human["distance_m"])
    assert mpc["progress_ratio"] == pytest.approx(mpc["distance_m"] / human["distance_m"])


def test_a_reset_recorded_driver_replays_the_same_drive(data_dir):  # noqa: F811
    ds = load_dataset(data_dir)
    (task,) = build_tasks(ds, ["human"], ["none"], traffic="recorded", keep_series=True)
    first, ep1 = run_task(task)
    again, ep2 = run_task(task)
    assert ep1 is not None and ep2 is not None
    pd.testing.assert_frame_equal(ep1.series, ep2.series)
    assert first == again
    driver = RecordedDriver(np.zeros((3, 3)))
    driver.plan(None, None)  # type: ignore[arg-type]
    driver.reset()
    assert driver._k == 0


def test_seats_and_their_errors(data_dir):  # noqa: F811
    ds = load_dataset(data_dir)
    (event,) = ds.merge_events()
    tracks = _tracks_by_id(ds)
    leader = seat_of(event, "leader", tracks)
    assert leader is not None and leader.vehicle_id == int(event.features["leader_id"])
    assert seat_of(event, "paper", tracks) is None
    with pytest.raises(ConfigError, match="unknown seat 'driver'"):
        seat_of(event, "driver", tracks)
    with pytest.raises(ConfigError, match="the human row replays the drive of the seat"):
        build_tasks(ds, ["human"], ["none"], traffic="hdv")
    with pytest.raises(ConfigError, match="the human row replays the drive of the seat"):
        build_tasks(ds, ["human"], ["none"], traffic="recorded", seat="paper")
    # the paper's placement in recorded traffic removes the follower, as before seats
    (task,) = build_tasks(ds, ["rule"], ["none"], traffic="recorded", seat="paper")
    assert task.seat is None
    # an event without a follower (vehicle 3 left out of the tracks) has no follower seat
    tracks2 = ds.tracks[ds.tracks["vehicle_id"] != 3].reset_index(drop=True)
    ds2 = type(ds)(folder=ds.folder, tracks=tracks2, events=ds.events, summary=ds.summary, road=ds.road)
    (event2,) = ds2.merge_events()
    assert int(event2.features["follower_id"]) == -1
    unseated: list[int] = []
    assert build_tasks(ds2, ["mpc"], ["none"], traffic="recorded", unseated=unseated) == []
    assert unseated == events_without_seat(ds2) == [int(event.features["event_id"])]
    assert events_without_seat(ds) == []


def test_evaluate_takes_the_seat_option(data_dir, tmp_path, capsys):  # noqa: F811
    from mpcmerge.cli import main

    out = tmp_path / "eval"
    args = ["plan", "evaluate", "--data", str(data_dir), "--out", str(out), "--traffic", "recorded"]
    args += ["--planners", "human", "rule", "--predictors", "none", "--workers", "1", "--no-figures"]
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "human+none" in printed and "progress vs human=1.000" in printed
    import json

    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["config"]["seat"] == "follower" and metrics["config"]["events_without_seat"] == []
    runs = {r["planner"]: r for r in metrics["runs"]}
    assert runs["human"]["seat"] == "follower" and runs["human"]["progress_ratio"]["total"] == 1.0


# -- readers of real data give the seat too ------------------------------------------------------------


def _ngsim_merge_site(path: Path) -> Path:
    """NGSIM US-101 portal CSV: vehicle 7 merges smoothly from the auxiliary lane 6 into lane 5 over
    3 s, 15 m ahead of vehicle 9 in lane 5 (its follower); vehicle 2 leads far ahead in lane 5."""
    from mpcmerge.data.readers.ngsim import NGSIM_CSV_COLUMNS
    from tests.data.readers.test_ngsim import _row

    rows = []
    n = 120  # 12 s
    for k in range(n):
        t = 0.1 * k
        u = np.clip((t - 4.0) / 3.0, 0.0, 1.0)
        x7 = (5.5 - (10 * u**3 - 15 * u**4 + 6 * u**5)) * 12.0
        lane7 = 6 if x7 > 60.0 else 5
        rows.append(_row(7, k, x=x7, y=200.0 + 50.0 * t, vel=50.0, lane=lane7, prec=0, foll=0))
        rows.append(_row(9, k, x=4.5 * 12.0, y=150.0 + 50.0 * t, vel=50.0, lane=5, prec=0, foll=0))
        rows.append(_row(2, k, x=4.5 * 12.0, y=600.0 + 50.0 * t, vel=50.0, lane=5, prec=0, foll=0))
    frame = pd.DataFrame(rows, columns=list(NGSIM_CSV_COLUMNS))
    frame["Total_Frames"] = n
    frame.to_csv(path, index=False)
    return path


def _highd_merge_recording(folder: Path) -> Path:
    """highD, lower carriageway: vehicle 3 merges smoothly from the acceleration lane 7 into lane 6
    over 3 s, 15 m ahead of vehicle 5 in lane 6 (its follower); 10 s at 25 Hz."""
    from tests.data.readers.test_highd import _highd_track, _write_highd

    rate, n = 25.0, 250
    rows = []
    for k in range(n):
        t = k / rate
        u = np.clip((t - 3.0) / 3.0, 0.0, 1.0)
        yc = 29.75 - 3.5 * (10 * u**3 - 15 * u**4 + 6 * u**5)
        rows.append(_highd_track(3, k, xc=100 + 25 * t, yc=yc, xv=25.0, yv=0.0, lane=7 if yc > 28.0 else 6))
        rows.append(_highd_track(5, k, xc=80 + 25 * t, yc=26.25, xv=25.0, yv=0.0, lane=6))
    return _write_highd(folder, rate=rate, rows=rows, meta_dir={3: 2, 5: 2})


@pytest.mark.parametrize("fmt", ["ngsim", "highd", "commonroad"])
def test_readers_data_give_a_seat_and_a_human_row(fmt: str, tmp_path: Path) -> None:
    if fmt == "ngsim":
        source, follower = _ngsim_merge_site(tmp_path / "us101.csv"), 9
    elif fmt == "highd":
        (tmp_path / "rec").mkdir()
        source, follower = _highd_merge_recording(tmp_path / "rec"), 5
    else:
        pytest.importorskip("commonroad")
        from tests.data.readers.test_commonroad import _write_us101_like

        (tmp_path / "cr").mkdir()
        source = _write_us101_like(tmp_path / "cr" / "USA_US101-9_1_T-1.xml", follower_x0=-50.0)
        follower = 112
    read_to_folder(fmt, source, tmp_path / "data")
    ds = load_dataset(tmp_path / "data")
    assert ds.road is not None
    (event,) = ds.merge_events()
    assert int(event.features["follower_id"]) == follower
    rows = run_grid(ds, ["human", "mpc"], ["cv"], traffic="recorded")
    human = rows[rows["planner"] == "human"].iloc[0]
    assert human["seat_id"] == follower and not human["collision"]
    assert human["progress_ratio"] == pytest.approx(1.0, abs=1e-12)
    mpc = rows[rows["planner"] == "mpc"].iloc[0]
    assert np.isfinite(mpc["progress_ratio"]) and mpc["seat_id"] == follower
