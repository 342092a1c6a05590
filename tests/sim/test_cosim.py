"""The co-simulation: the ADS inside SUMO (short runs; the full one is measured in docs/cosim.md)."""

from __future__ import annotations

import dataclasses
import json
from typing import ClassVar

import numpy as np
import pandas as pd
import pytest

pytest.importorskip("libsumo")

from mpcmerge.exceptions import ConfigError
from mpcmerge.planning.registry import make_planner
from mpcmerge.sim.cosim import CosimConfig, choose_ads, run_cosim
from mpcmerge.sim.cosim_outputs import cosim_cells, encounter_row

TINY = {"minutes": 2.5, "warmup_s": 60.0, "ads_every_s": 4.0}


def test_the_ads_are_chosen_from_the_demand_and_depart_in_the_target_lane(tmp_path):
    from mpcmerge.data.sumo.scenario import write_routes

    cfg = CosimConfig(**TINY)
    routes = tmp_path / "r.xml"
    write_routes(cfg.scenario(), routes)
    ids = choose_ads(routes, cfg)
    again = tmp_path / "r2.xml"
    write_routes(cfg.scenario(), again)
    assert choose_ads(again, cfg) == ids and len(ids) >= 5  # the demand alone decides
    text = routes.read_text()
    for vid in ids:
        line = next(ln for ln in text.splitlines() if f'<vehicle id="{vid}" ' in ln)
        assert 'departLane="0"' in line and "main_in" in line
        assert 60.0 <= float(line.split('depart="')[1].split('"')[0]) < 90.0


class _Reckless:
    """A planner that always accelerates: with SUMO's checks off it must run into someone."""

    name = "reckless"

    def __init__(self) -> None:
        self.inner = make_planner("rule")

    def reset(self) -> None:
        self.inner.reset()

    def plan(self, observation, predictions=None):
        res = self.inner.plan(observation, predictions)
        return dataclasses.replace(res, accel_mps2=2.0)


def test_a_bad_plan_really_collides_and_is_at_fault(tmp_path):
    cfg = CosimConfig(**TINY)
    encounters, _ = run_cosim(cfg, "mpc", _Reckless, None, tmp_path)
    hit = [e for e in encounters if e.collisions]
    assert hit, "an ADS that never brakes met no vehicle ahead"
    e = hit[0]
    assert e.end_reason == "collision" and e.collisions[0]["ads_collider"]
    row = encounter_row(e, cfg, "mpc", "none")
    assert row["collision"] and row["collision_at_fault"] and row["min_ttc_s"] == 0.0


class _Watcher:
    """The rule planner, keeping every observation it gets."""

    name = "watcher"

    def __init__(self) -> None:
        self.inner = make_planner("rule")
        self.seen: list = []

    def reset(self) -> None:
        self.inner.reset()

    def plan(self, observation, predictions=None):
        self.seen.append(observation)
        return self.inner.plan(observation, predictions)


def test_the_planner_perceives_each_vehicles_acceleration(tmp_path):
    """``a_mps2`` of every perceived vehicle: its speed change over the last step (MPC's braking leaders)."""
    watchers: list[_Watcher] = []

    def factory():
        watchers.append(_Watcher())
        return watchers[-1]

    run_cosim(CosimConfig(**TINY), "rule", factory, None, tmp_path)
    checked = braking = 0
    for w in watchers:
        for before, now in zip(w.seen, w.seen[1:], strict=False):
            if abs(now.t_s - before.t_s - 0.1) > 1e-6:
                continue  # another encounter of the same planner
            prev = {o.vehicle_id: o.state.v_mps for o in before.others}
            for o in now.others:
                if o.vehicle_id in prev:
                    expected = (o.state.v_mps - prev[o.vehicle_id]) / 0.1
                    assert o.state.a_mps2 == pytest.approx(expected, abs=1e-6)
                    checked += 1
                    braking += o.state.a_mps2 < -0.5
    assert checked > 1000 and braking > 10


def test_mpc_in_sumo_is_deterministic_and_complete(tmp_path):
    from mpcmerge.sim.cosim_outputs import cosim_to_folder

    cfg = CosimConfig(**TINY)
    m1, notes = cosim_to_folder(tmp_path / "a", cfg, ["sumo", "mpc"], ["cv", "transformer"])
    assert notes == ["no --model: the transformer rows are left out"]
    m2, _ = cosim_to_folder(tmp_path / "b", cfg, ["mpc"], ["cv"])
    a = pd.read_parquet(tmp_path / "a" / "encounters.parquet")
    b = pd.read_parquet(tmp_path / "b" / "encounters.parquet")
    mpc = a[a["planner"] == "mpc"].reset_index(drop=True)
    # same seed, same rows (the other cell changes nothing but the pairing with SUMO's driver)
    pd.testing.assert_frame_equal(mpc.drop(columns="progress_ratio"), b.drop(columns="progress_ratio"))
    assert b["progress_ratio"].isna().all()  # no SUMO cell in the run: no paired baseline
    sumo = a[a["planner"] == "sumo"]
    assert np.allclose(sumo["progress_ratio"], 1.0) and np.isfinite(mpc["progress_ratio"]).all()
    by_seat = sumo.set_index("ads_id")
    pace = (
        by_seat.loc[mpc["ads_id"], "distance_m"].to_numpy()
        / by_seat.loc[mpc["ads_id"], "duration_s"].to_numpy()
    )
    assert mpc["progress_ratio"].to_numpy() == pytest.approx(mpc["distance_m"] / mpc["duration_s"] / pace)
    runs = {(r["planner"], r["predictor"]): r for r in m1["runs"]}
    assert set(runs) == {("sumo", "none"), ("mpc", "cv")}
    r = runs[("mpc", "cv")]
    assert r["n_encounters"] == runs[("sumo", "none")]["n_encounters"] >= 5  # the same seats
    assert r["collisions_at_fault"] == 0 and r["step_ms"]["median"] > 0
    for key in ("n_encounters_with_merge", "min_ttc_s", "tet_s", "max_decel_mps2", "rms_jerk_mps3",
                "mean_speed_mps", "merges_ahead_share", "progress_ratio"):  # fmt: skip
        assert key in r
    assert runs[("sumo", "none")]["step_ms"]["median"] is None  # SUMO's driver plans nothing of ours
    assert np.all(np.isfinite(a["mean_speed_mps"])) and set(a["end_reason"]) <= {"handed back", "run ended"}
    assert json.loads((tmp_path / "a" / "metrics.json").read_text())["seed"] == 42
    assert not (tmp_path / "a" / ".work").exists()
    for name in ("series.parquet", "figures/min_ttc.png", "figures/speed_profiles.png"):
        assert (tmp_path / "a" / name).stat().st_size > 0
    series = pd.read_parquet(tmp_path / "a" / "series.parquet")
    assert len(series) == round(a["duration_s"].sum() / cfg.step_s)
    other = cosim_to_folder(tmp_path / "c", dataclasses.replace(cfg, seed=7), ["mpc"], ["cv"])[0]
    assert other["runs"][0] != m2["runs"][0]  # another seed, other traffic


def test_bad_options_are_clear_errors_before_sumo_starts(tmp_path):
    cfg = CosimConfig(**TINY)
    with pytest.raises(ConfigError, match="unknown co-simulation planner"):
        cosim_cells(cfg, ["sumo", "pid"], ["cv"], tmp_path)
    with pytest.raises(ConfigError, match="predictor"):
        cosim_cells(cfg, ["mpc"], ["oracle"], tmp_path)
    with pytest.raises(ConfigError, match="style-model"):
        cosim_cells(cfg, ["mpc"], ["cv"], tmp_path, style_model=str(tmp_path / "missing.json"))
    with pytest.raises(ConfigError, match="model"):
        cosim_cells(cfg, ["mpc"], ["transformer"], tmp_path, model=str(tmp_path / "nothing"))
    with pytest.raises(ConfigError, match="warm-up"):
        CosimConfig(minutes=1.0, warmup_s=120.0)
    with pytest.raises(ConfigError, match="step_s"):
        CosimConfig(step_s=0.1234)


class _Vanishing(_Reckless):
    """Removes its own vehicle from SUMO in the middle of the first encounter (a SUMO fault)."""

    removed: ClassVar[list[str]] = []

    def plan(self, observation, predictions=None):
        import libsumo

        res = self.inner.plan(observation, predictions)
        if not _Vanishing.removed:
            ego = min(
                libsumo.vehicle.getIDList(),
                key=lambda v: (
                    abs(libsumo.vehicle.getPosition(v)[0] - observation.ego.s_m - 2.3)
                    + 100 * abs(libsumo.vehicle.getSpeed(v) - observation.ego.v_mps)
                ),
            )
            libsumo.vehicle.remove(ego)
            _Vanishing.removed.append(ego)
        return res


def test_a_vehicle_that_vanishes_ends_its_encounter_and_the_run_goes_on(tmp_path):
    cfg = CosimConfig(**TINY)
    _Vanishing.removed.clear()
    encounters, _ = run_cosim(cfg, "rule", _Vanishing, None, tmp_path)
    gone = [e for e in encounters if e.end_reason not in ("handed back", "run ended")]
    assert [e.ads_id for e in gone] == _Vanishing.removed
    assert "not known" in gone[0].end_reason  # the command for it failed: that encounter ends
    assert sum(e.end_reason == "handed back" for e in encounters) >= 3  # the others went on


def test_the_transformer_drives_in_sumo_and_the_demo_reports_it(tmp_path):
    # the demo's cosim stage: a trained model and the style classifier's path, then its report table
    from mpcmerge.cli import main
    from mpcmerge.demo import cosim_table
    from mpcmerge.sim.cosim_outputs import cosim_to_folder
    from tests.prediction import TINY_TRANSFORMER, TINY_WINDOWS, synthetic_folder

    data = synthetic_folder(tmp_path / "data", n_events=10)
    cfg_file = tmp_path / "cfg.json"
    cfg_file.write_text(
        json.dumps(
            {
                "windows": {**TINY_WINDOWS, "window_choices_s": [1.0, 2.0]},
                "transformer": TINY_TRANSFORMER,
                "train": {"max_epochs": 1, "batch_size": 64, "max_train_windows": None},
                "decoding_modes": ["direct"],
                "per_style": False,
                "train_lstm": False,
                "selection_horizons_s": [1.0, 3.0],
            }
        )
    )
    short, models = tmp_path / "short", tmp_path / "models"
    argv = ["predict", "train", "--data", str(data), "--config", str(cfg_file), "--quiet", "--out"]
    assert main([*argv, str(short)]) == 0  # forecasts 3 s ahead
    with pytest.raises(ConfigError, match="forecasts 3 s ahead, the mpc planner looks 10 s ahead"):
        cosim_cells(CosimConfig(**TINY), ["mpc"], ["transformer"], tmp_path, model=str(short))
    assert main([*argv, str(models), "--horizon-s", "10"]) == 0
    from mpcmerge.data.dataset import build_from_tracks
    from mpcmerge.data.events import EventConfig
    from tests.style.test_synthetic_events import style_tracks

    build_from_tracks(
        style_tracks(8, 8), tmp_path / "sdata", source="synthetic", source_key="k", event_cfg=EventConfig()
    )
    style_args = ["--data", str(tmp_path / "sdata"), "--out", str(tmp_path / "style"), "--max-time-s", "0.5"]
    assert main(["style", "evaluate", *style_args, "--repeats", "20"]) == 0
    style = tmp_path / "style" / "classifier_clusters.json"
    metrics, notes = cosim_to_folder(
        tmp_path / "cosim",
        CosimConfig(**TINY),
        ["sumo", "mpc"],
        ["transformer"],
        model=str(models),
        style_model=str(style),
    )  # the demo's stage: a trained model and the online style estimate
    assert notes == []
    runs = {(r["planner"], r["predictor"]): r for r in metrics["runs"]}
    assert set(runs) == {("sumo", "none"), ("mpc", "transformer")}
    r = runs[("mpc", "transformer")]
    assert r["n_encounters"] >= 5 and r["step_ms"]["median"] > 0
    table = cosim_table(metrics)
    assert table[0] == "## Closed loop inside SUMO (reactive traffic)"
    rows = [ln for ln in table if ln.startswith("| mpc + transformer") or ln.startswith("| sumo + none")]
    assert len(rows) == 2 and rows[0].endswith("| – |")  # SUMO's driver has no step time of ours


class _Stopping(_Reckless):
    """Stops its vehicle in the lane and keeps it there: SUMO teleports a vehicle stuck that long."""

    def plan(self, observation, predictions=None):
        res = self.inner.plan(observation, predictions)
        return dataclasses.replace(res, accel_mps2=-6.0)


def test_an_ads_that_teleports_ends_its_encounter_and_the_run_goes_on(tmp_path):
    cfg = CosimConfig(**TINY, time_to_teleport_s=5.0)
    encounters, _ = run_cosim(cfg, "rule", _Stopping, None, tmp_path)
    reasons = [e.end_reason for e in encounters]
    assert "teleport" in reasons, reasons
    first = next(e for e in encounters if e.end_reason == "teleport")
    assert first.rows and first.rows[-1]["v_mps"] == pytest.approx(0.0, abs=0.05)  # it stood still
    assert len(encounters) >= 5  # every other ADS still got its encounter
    with pytest.raises(ConfigError, match="time_to_teleport_s"):
        CosimConfig(time_to_teleport_s=-1.0)


def test_the_command_line_has_the_library_defaults():
    from mpcmerge.cli import build_parser

    args = build_parser().parse_args(["cosim", "--out", "o"])
    default = CosimConfig()
    assert (args.seed, args.minutes, args.ads_every) == (default.seed, default.minutes, default.ads_every_s)
    assert args.workers == 2 and args.planners == ["sumo", "rule", "mpc"]


def test_idm_and_lane_cv_drive_on_the_taper_network_with_the_road(tmp_path):
    """The taper network in the co-simulation: IDM and the MPC with lane_cv, the network's road in
    every observation, the unwarranted-braking metric in the runs, the cruise speed of the network."""
    from mpcmerge.sim.cosim import NETWORK_CRUISE_MPS
    from mpcmerge.sim.cosim_outputs import cosim_to_folder

    cfg = CosimConfig(**TINY, network="taper")
    assert cfg.cruise_mps == NETWORK_CRUISE_MPS["taper"] == 30.0 and CosimConfig().cruise_mps is None
    assert cfg.scenario().mainline_speed_mps == 33.0
    metrics, _ = cosim_to_folder(tmp_path / "t", cfg, ["idm", "mpc"], ["none", "lane_cv"])
    runs = {(r["planner"], r["predictor"]): r for r in metrics["runs"]}
    assert set(runs) == {("idm", "none"), ("idm", "lane_cv"), ("mpc", "none"), ("mpc", "lane_cv")}
    for r in runs.values():
        assert r["n_encounters"] >= 5 and r["collisions_at_fault"] == 0
        entry = r["unwarranted_hard_braking"]
        assert set(entry) == {"count", "per_100_encounters", "hard_braking", "episodes"}
        assert entry["per_100_encounters"] == pytest.approx(100.0 * entry["count"] / r["n_encounters"])
    rows = pd.read_parquet(tmp_path / "t" / "encounters.parquet")
    assert {"hard_braking", "unwarranted_hard_braking", "fallbacks"} <= set(rows.columns)
    # a step without a plan is counted (its fallback), not raised: as in the closed loops
    for (planner, predictor), r in runs.items():
        mine = rows[(rows.planner == planner) & (rows.predictor == predictor)]
        assert r["fallbacks"] == int(mine["fallbacks"].sum())
    with pytest.raises(ConfigError, match="v_cruise_mps"):
        CosimConfig(v_cruise_mps=-1.0)
    with pytest.raises(ConfigError, match="network must be one of"):
        CosimConfig(network="ring")
