import argparse
import json
import math

import numpy as np
import pandas as pd
import pytest

from mpcmerge.data.dataset import build_from_tracks, load_dataset
from mpcmerge.data.events import EventConfig
from mpcmerge.exceptions import ConfigError
from mpcmerge.sim.commands import add_commands
from mpcmerge.sim.evaluate import bootstrap_ci, run_grid, select_events, summarise, table3_markdown
from tests.data.synthetic import merge_scene

RUN_KEYS = {
    "traffic",
    "planner",
    "predictor",
    "n_episodes",
    "collisions",
    "collisions_at_fault",
    "collisions_not_at_fault",
    "collisions_rear_end",
    "collisions_rear_end_braking",
    "fallbacks",
    "escalated_steps",
    "rear_limited_steps",
    "branched_steps",
    "binding_steps",
    "n_vehicles_seen",
    "min_ttc_s",
    "rear_ttc_s",
    "tet_s",
    "max_decel_mps2",
    "rms_jerk_mps3",
    "unwarranted_hard_braking",
    "progress_ratio",
    "seat",
    "solve_ms",
}


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    # two merges 2 m ahead of the ADS: a slow aggressive HDV and a faster normal one
    a = merge_scene(dt=0.1, t_start_lc=8.0, lcd=3.0, duration=22.0, v_hdv=10.0, population="aggressive")
    b = merge_scene(dt=0.1, t_start_lc=8.0, lcd=5.0, duration=22.0, v_hdv=12.5, population="normal")
    b = b.assign(vehicle_id=b["vehicle_id"] + 10)
    tracks = pd.concat([a, b], ignore_index=True)
    out = tmp_path_factory.mktemp("plan") / "data"
    build_from_tracks(
        tracks, out, source="synthetic", source_key="k", event_cfg=EventConfig(boundary_d_m=0.0)
    )
    return out


@pytest.fixture(scope="module")
def rows(data_dir):
    ds = load_dataset(data_dir)
    return run_grid(ds, planners=("rule", "mpc"), predictors=("none", "oracle"), horizons_s=(10.0,))


def _parser():
    parser = argparse.ArgumentParser(prog="mpcmerge")
    add_commands(parser.add_subparsers(dest="group", required=True))
    return parser


def test_grid_rows(rows):
    assert len(rows) == 8
    assert set(rows["population"]) == {"aggressive", "normal"}
    assert set(zip(rows["planner"], rows["predictor"], strict=True)) == {
        ("rule", "none"),
        ("rule", "oracle"),
        ("mpc", "none"),
        ("mpc", "oracle"),
    }
    mpc = rows[(rows["planner"] == "mpc") & (rows["predictor"] == "oracle")]
    assert not mpc["collision"].any()


def test_summary_shape_cis_and_determinism(rows):
    s = summarise(rows, n_boot=200, seed=3)
    assert len(s["runs"]) == 4
    for run in s["runs"]:
        assert set(run) == RUN_KEYS
        assert run["n_episodes"] == 2
        assert set(run["min_ttc_s"]) == {"p10", "median"}
        assert set(run["solve_ms"]) == {"median", "p99"}
        assert isinstance(run["collisions"], int) and isinstance(run["fallbacks"], int)
    json.dumps(s, allow_nan=False)  # no inf / nan anywhere
    table = s["table3"]["rows"]
    assert {r["population"] for r in table} == {"aggressive", "normal", "all"}
    for r in table:
        for key in ("agg_ttc_s", "min_ttc_median_s", "tet_mean_s"):
            est, (lo, hi) = r[key]["estimate"], r[key]["ci95"]
            if est is not None and lo is not None and hi is not None:
                assert lo <= est <= hi
        assert r["horizon_s"] is None if r["predictor"] == "none" else r["horizon_s"] == 10.0
    assert "| without |" in table3_markdown(s)
    assert summarise(rows, n_boot=200, seed=3) == s


def test_grid_is_deterministic(data_dir, rows):
    again = run_grid(load_dataset(data_dir), planners=("mpc",), predictors=("oracle",), event_ids=[1])
    first = rows[(rows["planner"] == "mpc") & (rows["predictor"] == "oracle") & (rows["event_id"] == 1)]
    cols = [c for c in rows.columns if not c.startswith("solve_ms")]
    pd.testing.assert_frame_equal(first[cols].reset_index(drop=True), again[cols])


def test_bootstrap_brackets_and_handles_inf():
    x = np.array([1.0, 2.0, 3.0, 10.0, np.inf])
    est, lo, hi = bootstrap_ci(x, lambda v: float(np.quantile(v, 0.5, method="inverted_cdf")), n_boot=300)
    assert est == 3.0 and lo <= est <= hi
    assert bootstrap_ci(x[:4], np.mean, n_boot=100, seed=1) == bootstrap_ci(
        x[:4], np.mean, n_boot=100, seed=1
    )
    assert all(math.isnan(v) for v in bootstrap_ci(np.array([]), np.mean))


def test_select_events_and_errors(data_dir):
    events = load_dataset(data_dir).merge_events()
    assert len(select_events(events, 1)) == 1
    assert len(select_events(events, None)) == 2
    with pytest.raises(ConfigError):
        select_events(events, 0)
    with pytest.raises(ConfigError, match="unknown planner"):
        run_grid(load_dataset(data_dir), planners=("pid",))


def test_cli_simulate_and_evaluate(data_dir, tmp_path, capsys):
    parser = _parser()
    sim_out = tmp_path / "sim"
    args = parser.parse_args(
        [
            *("plan", "simulate", "--data", str(data_dir), "--planner", "rule", "--predictor", "oracle"),
            *("--out", str(sim_out), "--workers", "1", "--n-boot", "50"),
        ]
    )
    assert args.func(args) == 0
    series = pd.read_parquet(sim_out / "series.parquet")
    assert set(series["event_id"]) == {0, 1} and "state" in series
    metrics = json.loads((sim_out / "metrics.json").read_text())
    assert len(metrics["episodes"]) == 2 and metrics["runs"][0]["predictor"] == "oracle"

    ev_out = tmp_path / "eval"
    args = parser.parse_args(
        [
            *("plan", "evaluate", "--data", str(data_dir), "--out", str(ev_out), "--horizons", "10"),
            *("--predictors", "none", "oracle", "--workers", "1", "--n-boot", "50"),
        ]
    )
    assert args.func(args) == 0
    summary = json.loads((ev_out / "metrics.json").read_text())
    assert {(r["planner"], r["predictor"]) for r in summary["runs"]} == {
        ("rule", "none"),
        ("rule", "oracle"),
        ("mpc", "none"),
        ("mpc", "oracle"),
    }
    assert all(set(r) == RUN_KEYS for r in summary["runs"])
    assert json.loads((ev_out / "table3.json").read_text())["rows"]
    assert (ev_out / "table3.md").read_text().startswith("Aggregate TTC")
    for pop in ("aggressive", "normal"):
        png = ev_out / f"planning_scenario_{pop}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "wrote" in capsys.readouterr().out


def test_transformer_needs_a_model(data_dir, tmp_path):
    parser = _parser()
    args = parser.parse_args(
        [
            *("plan", "simulate", "--data", str(data_dir), "--planner", "mpc", "--predictor", "transformer"),
            *("--out", str(tmp_path / "x"), "--workers", "1"),
        ]
    )
    with pytest.raises(ConfigError, match="--model"):
        args.func(args)


def test_prediction_interval_runs_the_predictor_less_often(data_dir, rows):
    ds = load_dataset(data_dir)
    slow = run_grid(
        ds, planners=("mpc",), predictors=("cv", "oracle"), horizons_s=(10.0,), prediction_interval_s=0.5
    )
    assert (slow["prediction_interval_s"] == 0.5).all()
    # the forecast is made every 0.5 s (and again when the HDV leaves it): well under every step
    assert ((slow["prediction_model_share"] > 0.15) & (slow["prediction_model_share"] < 0.6)).all()
    oracle = slow[slow["predictor"] == "oracle"].set_index("event_id")
    every = rows[(rows["planner"] == "mpc") & (rows["predictor"] == "oracle")].set_index("event_id")
    assert not oracle["collision"].any()
    # the recorded future re-based is the recorded future: the same episodes
    assert oracle["min_gap_in_lane_m"].to_numpy() == pytest.approx(
        every["min_gap_in_lane_m"].to_numpy(), abs=0.05
    )
    assert "prediction_model_share" not in rows
    with pytest.raises(ConfigError, match="prediction_interval_s"):
        run_grid(ds, planners=("mpc",), predictors=("cv",), prediction_interval_s=-1.0)
    args = _parser().parse_args(
        ["plan", "simulate", "--data", "d", "--planner", "mpc", "--prediction-interval", "0.5", "--out", "x"]
    )
    assert args.prediction_interval == 0.5


def test_the_two_body_lane_ends_at_the_target_lanes_left_boundary(data_dir):
    """build_tasks: the ADS's lane is the event's target lane (centre 1.75 m, boundary 0: left
    boundary 3.5 m), so an HDV that goes on into the next lane leaves it; ``bounded_lane=False``
    keeps everything left of the boundary, as before."""
    from mpcmerge.sim.evaluate import build_tasks, run_task
    from mpcmerge.sim.traffic import lane_left_boundary_d_m, mainline_lane_centres

    ds = load_dataset(data_dir)
    centres = mainline_lane_centres(ds.tracks)
    assert centres[1] == pytest.approx(1.75)
    assert lane_left_boundary_d_m(centres, 1, 0.0) == pytest.approx(3.5)
    assert lane_left_boundary_d_m(centres, 7, 0.0) == math.inf  # unknown lane: unbounded
    assert lane_left_boundary_d_m(centres, 1, 2.0) == math.inf  # centre not left of the boundary
    bounded = build_tasks(ds, ["rule"], ["none"], event_ids=[0])
    unbounded = build_tasks(ds, ["rule"], ["none"], event_ids=[0], bounded_lane=False)
    assert bounded[0].lane_left_d_m == pytest.approx(3.5) and unbounded[0].lane_left_d_m == math.inf
    # the HDV's record moved on into the next lane 2 s after its merge: out of the ADS's lane there
    from dataclasses import replace

    track = bounded[0].hdv_track.copy()
    later = track["t_s"] > float(bounded[0].event.features["t_B_s"]) + 2.0
    track.loc[later, "d_m"] = 5.25
    in_lane = {}
    for name, task in (("bounded", bounded[0]), ("unbounded", unbounded[0])):
        _, episode = run_task(replace(task, hdv_track=track, keep_series=True))
        s = episode.series
        in_lane[name] = s.loc[s["d_hdv_m"] > 5.0, "in_lane"]
    assert len(in_lane["bounded"]) and not in_lane["bounded"].any()
    assert in_lane["unbounded"].all()
