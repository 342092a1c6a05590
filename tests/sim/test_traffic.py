"""Recorded traffic: every recorded vehicle around the ADS replays its record."""

import argparse
import json

import numpy as np
import pandas as pd
import pytest

from mpcmerge.data.dataset import build_from_tracks, load_dataset
from mpcmerge.data.events import EventConfig
from mpcmerge.exceptions import ConfigError
from mpcmerge.planning.config import RealTimeConfig
from mpcmerge.prediction.models.kinematic import ConstantVelocityPredictor
from mpcmerge.sim.closed_loop import episode_metrics, make_scenario, run_episode
from mpcmerge.sim.commands import add_commands
from mpcmerge.sim.evaluate import EpisodeTask, build_tasks, run_grid, run_task, summarise
from mpcmerge.sim.metrics import scene_safety
from mpcmerge.sim.traffic import TrafficConfig, TrafficIndex, recorded_traffic
from tests.data.synthetic import LANE_W, merge_scene, vehicle

L = 4.5


def _scene_tracks():
    # the HDV (1) merges ahead of the ADS; a leader (2, which the ADS follows at 12 m/s) and the target-lane
    # follower (3) in lane 1; a car in lane 2 beside the merge (4); a car 2 km ahead in lane 1 (5)
    base = merge_scene(
        dt=0.1, t_start_lc=8.0, lcd=3.0, duration=22.0, v_hdv=10.0, gap_leader=40.0, v_leader=12.0
    )
    t = np.sort(base["t_s"].unique())
    n = len(t)
    lane2 = vehicle(
        4, t, 60.0, 12.0, np.full(n, 1.5 * LANE_W), np.full(n, 2), np.full(n, "mainline"), length=L
    )
    far = vehicle(5, t, 2000.0, 12.0, np.full(n, 0.5 * LANE_W), np.ones(n, int), np.full(n, "mainline"))
    return pd.concat([base, lane2, far], ignore_index=True)


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("traffic") / "data"
    build_from_tracks(
        _scene_tracks(),
        out,
        source="synthetic",
        source_key="traffic",
        event_cfg=EventConfig(boundary_d_m=0.0),
    )
    return out


def _traffic(data_dir):
    ds = load_dataset(data_dir)
    (event,) = ds.merge_events()
    track = ds.tracks[ds.tracks["vehicle_id"] == 1].reset_index(drop=True)
    scenario = make_scenario(event, track)
    n = int(np.floor((scenario.t1_s - scenario.t0_s) / 0.1 + 1e-9)) + 1
    index = TrafficIndex.from_tracks(ds.tracks, ds.events)
    times = scenario.t0_s + 0.1 * np.arange(n)
    traffic = recorded_traffic(index, event, times, ego_s0_m=scenario.ego0.s_m, ego_length_m=4.6)
    return scenario, traffic, event


def test_the_vehicle_the_ads_replaces_is_removed_and_the_lane_is_found(data_dir):
    _, traffic, event = _traffic(data_dir)
    assert int(event.features["follower_id"]) == 3
    assert traffic.removed_ids == (3,)
    assert traffic.ids[0] == 1  # the HDV first
    assert set(traffic.ids.tolist()) == {1, 2, 4}  # the car 2 km ahead can never come within range
    assert traffic.left_d_m == pytest.approx(LANE_W)  # right boundary 0 + 2 x the lane-1 centre 1.75
    assert traffic.recorded and traffic.sensor_range_m == 150.0
    assert 1 in traffic.merge_points  # the HDV's point A, for the online style estimate
    widths = dict(zip(traffic.ids.tolist(), traffic.width_m.tolist(), strict=True))
    tracks = load_dataset(data_dir).tracks.groupby("vehicle_id")["width_m"].first()
    assert widths == {v: pytest.approx(tracks[v]) for v in widths}  # the planner sees each body
    with pytest.raises(ConfigError, match="sensor_range_m"):
        TrafficConfig(sensor_range_m=0.0)


class CountingCV(ConstantVelocityPredictor):
    def __init__(self):
        super().__init__()
        self.calls = []
        self.styles = []

    def predict_arrays_batch(self, histories, horizon_s, *, dt_s=0.1, p_aggressive=None, vehicle_ids=None):
        self.calls.append(list(vehicle_ids))
        self.styles.append(dict(zip(vehicle_ids, p_aggressive, strict=True)))
        return super().predict_arrays_batch(histories, horizon_s, dt_s=dt_s, p_aggressive=p_aggressive)


def test_every_step_perceives_the_scene_and_forecasts_it_in_one_call(data_dir):
    from mpcmerge.planning.mpc import MPCConfig, MPCPlanner

    scenario, traffic, _ = _traffic(data_dir)
    predictor = CountingCV()
    # iteration budgets only: a loaded machine must not make a step fall back
    ep = run_episode(
        scenario,
        MPCPlanner(MPCConfig(realtime=RealTimeConfig(wall_clock_guard=False))),
        predictor,
        traffic=traffic,
    )
    steps = len(ep.series)
    assert len(predictor.calls) == steps  # one batched call per step
    assert max(len(c) for c in predictor.calls) == 3  # HDV, leader and the lane-2 car
    assert all(1 in c for c in predictor.calls[:50])  # the HDV is forecast while it is ahead
    assert ep.metrics["n_vehicles_seen"] == 3
    assert (ep.series["n_seen"] == 3).all()
    assert not ep.metrics["collision"]
    lead = ep.series["lead_gap_m"].to_numpy()
    assert np.isfinite(lead).all()  # the leader is always ahead in the lane


def test_recorded_grid_rows_and_summary(data_dir):
    ds = load_dataset(data_dir)
    rows = run_grid(ds, planners=("rule", "mpc"), predictors=("none", "oracle"), traffic="recorded")
    assert set(rows["traffic"]) == {"recorded"}
    mpc = rows[(rows["planner"] == "mpc") & (rows["predictor"] == "oracle")]
    assert not mpc["collision_at_fault"].any()
    assert (rows["n_vehicles_seen"] == 3).all()
    s = summarise(rows, n_boot=50)
    run = next(r for r in s["runs"] if r["planner"] == "mpc" and r["predictor"] == "oracle")
    assert run["traffic"] == "recorded" and run["collisions_at_fault"] == 0
    assert run["n_vehicles_seen"] == 3.0
    assert set(run["rear_ttc_s"]) == {"p10", "median"}
    task = build_tasks(ds, ["mpc"], ["none"])[0]
    with pytest.raises(ConfigError, match="data_folder"):
        EpisodeTask(task.event, task.hdv_track, "mpc", "none", 10.0, traffic="recorded")
    with pytest.raises(ConfigError, match="traffic must be one of"):
        EpisodeTask(task.event, task.hdv_track, "mpc", "none", 10.0, traffic="reactive")


def test_two_body_rows_are_those_of_the_hdv_alone(data_dir):
    ds = load_dataset(data_dir)
    (task,) = build_tasks(ds, ["mpc"], ["oracle"], keep_series=True)
    row, ep = run_task(task)
    assert row["traffic"] == "hdv" and row["n_vehicles_seen"] == 1
    # the series alone, without the scene columns, scores the same against the HDV
    hdv_only = ep.series.drop(columns=["ttc_s", "drac_mps2", "lead_gap_m", "contact_at_fault"])
    again = episode_metrics(hdv_only, 0.1, 4.5 + 4.6)
    for key in ("collision", "min_ttc_s", "mean_finite_ttc_s", "tet_s", "max_drac_mps2", "min_gap_in_lane_m"):
        assert again[key] == ep.metrics[key]


# -- who is at fault -------------------------------------------------------------------------------


def _one(gap, in_lane, v_ego, v_other, overlap=9.1):
    return scene_safety(
        np.atleast_2d(np.asarray(gap, float)),
        np.atleast_2d(np.asarray(in_lane, bool)),
        np.asarray(v_ego, float),
        np.atleast_2d(np.asarray(v_other, float)),
        np.array([overlap]),
    )


def test_running_into_a_leader_is_at_fault():
    out = _one([4.0, 2.0, 0.5, -0.5, -1.0], [True] * 5, [14.0] * 5, [10.0] * 5)
    assert out["contact_at_fault"].tolist() == [False, False, False, True, True]
    assert not out["contact_not_at_fault"].any() and int(out["contacts_at_fault"]) == 1
    assert out["ttc_s"][0] == pytest.approx(1.0) and out["ttc_s"][3] == 0.0


def test_a_follower_running_into_the_ads_is_not_at_fault_and_not_a_conflict_ahead():
    # rear gap 2, 1, 0, then overlap: the follower's front passes the ADS's rear
    gaps = [-11.1, -10.1, -9.1, -8.6]
    out = _one(gaps, [True] * 4, [10.0] * 4, [15.0] * 4)
    assert out["contact_not_at_fault"].tolist() == [False, False, False, True]
    assert out["contact_rear_end"].tolist() == [False, False, False, True]
    assert not out["contact_at_fault"].any()
    assert np.isinf(out["ttc_s"]).all()  # a rear-end collision is not a vehicle ahead
    np.testing.assert_allclose(out["rear_gap_m"][:3], [2.0, 1.0, 0.0])
    np.testing.assert_allclose(out["rear_ttc_s"][:2], [0.4, 0.2])


def test_a_vehicle_cutting_in_beside_is_not_at_fault_one_merging_ahead_is():
    # its centre crosses into the lane while it overlaps the ADS: it cut in
    beside = _one([-3.0, -3.0, -3.0], [False, True, True], [12.0] * 3, [12.0] * 3)
    assert beside["contact_not_at_fault"].tolist() == [False, True, True]
    assert not beside["contact_rear_end"].any() and not beside["contact_at_fault"].any()
    # it crossed 3 m ahead; then the ADS closed on it
    ahead = _one([3.0, 1.0, -0.5], [False, True, True], [14.0] * 3, [10.0] * 3)
    assert ahead["contact_at_fault"].tolist() == [False, False, True]


def test_no_vehicle_no_conflict():
    out = scene_safety(np.zeros((0, 4)), np.zeros((0, 4), bool), np.ones(4), np.zeros((0, 4)), np.zeros(0))
    assert np.isinf(out["ttc_s"]).all() and not out["contact_at_fault"].any()


# -- the command line -------------------------------------------------------------------------------


def _parser():
    parser = argparse.ArgumentParser(prog="mpcmerge")
    add_commands(parser.add_subparsers(dest="group", required=True))
    return parser


def test_plan_evaluate_in_recorded_traffic(data_dir, tmp_path, capsys):
    out = tmp_path / "rec"
    args = _parser().parse_args(
        [
            *("plan", "evaluate", "--data", str(data_dir), "--out", str(out), "--traffic", "recorded"),
            *("--planners", "rule", "mpc", "--predictors", "none", "cv", "--workers", "1", "--n-boot", "50"),
        ]
    )
    assert args.func(args) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["config"]["traffic"] == "recorded" and metrics["config"]["horizons_s"] == [10.0]
    assert metrics["config"]["followers"] == "reactive"  # the default
    assert "table3" not in metrics and not (out / "table3.md").exists()  # Table 3 is two-body
    for run in metrics["runs"]:
        assert run["traffic"] == "recorded"
        for key in (
            "collisions_at_fault",
            "collisions_not_at_fault",
            "n_vehicles_seen",
            "rear_ttc_s",
            "min_ttc_s",
        ):
            assert key in run
    assert "at fault" in capsys.readouterr().out
    # the demo's report section renders from it
    from mpcmerge.demo import traffic_table

    table = "\n".join(traffic_table(metrics))
    assert "## Closed loop in recorded traffic" in table and "| mpc + cv |" in table


def test_plan_simulate_in_recorded_traffic(data_dir, tmp_path):
    out = tmp_path / "sim"
    args = _parser().parse_args(
        [
            *("plan", "simulate", "--data", str(data_dir), "--out", str(out), "--traffic", "recorded"),
            *("--planner", "mpc", "--predictor", "oracle", "--workers", "1", "--n-boot", "20"),
        ]
    )
    assert args.func(args) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["traffic"] == "recorded"
    replay = tmp_path / "replay"
    args = _parser().parse_args(
        [
            *("plan", "simulate", "--data", str(data_dir), "--out", str(replay), "--traffic", "recorded"),
            *("--planner", "mpc", "--predictor", "oracle", "--workers", "1", "--n-boot", "20"),
            *("--followers", "replay"),
        ]
    )
    assert args.func(args) == 0
    (replayed,) = json.loads((replay / "metrics.json").read_text())["episodes"]
    assert replayed["followers_reacted"] == 0
    (episode,) = metrics["episodes"]
    assert episode["traffic"] == "recorded" and episode["n_vehicles_seen"] == 3
    series = pd.read_parquet(out / "series.parquet")
    assert {"n_seen", "critical_id", "rear_ttc_s", "contact_at_fault"} <= set(series.columns)


def test_plan_evaluate_defaults_to_t_p_10_and_the_paper_grid_is_an_option():
    args = _parser().parse_args(["plan", "evaluate", "--data", "d", "--out", "o"])
    assert args.horizons == [10.0] and not args.paper_horizons and args.traffic == "hdv"
    args = _parser().parse_args(["plan", "evaluate", "--data", "d", "--out", "o", "--paper-horizons"])
    assert args.paper_horizons


def test_recorded_traffic_with_style_estimates_and_a_refreshed_forecast(data_dir):
    """The demo's path: online style per merging vehicle, forecasts refreshed every 0.5 s."""
    from mpcmerge.planning.mpc import MPCConfig, MPCPlanner
    from mpcmerge.prediction.models.refresh import RefreshingPredictor
    from tests.style.test_online import fitted

    _, _, classifier = fitted()
    scenario, traffic, _ = _traffic(data_dir)
    inner = CountingCV()
    predictor = RefreshingPredictor(inner, interval_s=0.5)
    # iteration budgets only: a loaded machine must not make a step fall back
    ep = run_episode(
        scenario,
        MPCPlanner(MPCConfig(realtime=RealTimeConfig(wall_clock_guard=False))),
        predictor,
        classifier,
        traffic,
    )
    p = ep.series["p_aggressive"].to_numpy()
    after_a = ep.series["t_s"].to_numpy() > scenario.t_a_s + 0.05  # a sample after A
    assert np.isnan(p[~after_a]).all()
    assert np.isfinite(p[after_a]).all()  # the HDV's estimate from its point A on
    given = [s[1] for s in inner.styles if 1 in s]
    assert given[0] is None and given[-1] is not None and 0.0 <= given[-1] <= 1.0  # the model got it
    assert 0.0 < predictor.stats.model_share < 0.5  # the model ran for some vehicles at some steps
    assert {1, 2, 4} <= {v for call in inner.calls for v in call}
    assert not ep.metrics["collision_at_fault"]


def test_rear_ends_while_braking_are_counted_apart():
    # a follower closes at 5 m/s; the ADS brakes at -3 m/s² from step 10 on: the contact follows
    steps = 30
    t = 0.1 * np.arange(steps)
    a = np.where(np.arange(steps) >= 10, -3.0, 0.0)
    rear_gap = 3.0 - 0.5 * t * 10  # reaches 0 at step 6 in time, contact from step 7
    gap = -(rear_gap + 9.1)
    safety = scene_safety(
        gap[None], np.ones((1, steps), bool), np.full(steps, 10.0), np.full((1, steps), 15.0), np.array([9.1])
    )
    base = pd.DataFrame(
        {
            "t_s": t,
            "s_ego_m": 10.0 * t,
            "v_ego_mps": 10.0,
            "state": "cruise",
            "status": "ok",
            "solve_time_s": 0.0,
            **{k: v for k, v in safety.items() if v.ndim == 1},
        }
    )
    cruising = episode_metrics(base.assign(a_ego_mps2=0.0), 0.1, 9.1)
    assert cruising["collision_rear_end"] and not cruising["collision_rear_end_braking"]
    braking = episode_metrics(base.assign(a_ego_mps2=np.roll(a, -8)), 0.1, 9.1)  # braking from step 2
    assert braking["collision_rear_end_braking"] and braking["rear_ends_while_braking"] == 1
