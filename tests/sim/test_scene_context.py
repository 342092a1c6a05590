"""Every closed loop gives an interaction-aware predictor the scene around each vehicle it forecasts."""

import numpy as np
import pandas as pd
import pytest

from mpcmerge.data.dataset import build_from_tracks, load_dataset
from mpcmerge.data.events import EventConfig
from mpcmerge.exceptions import ConfigError
from mpcmerge.planning.model import actuator_lag_model
from mpcmerge.planning.rule import RuleBasedPlanner
from mpcmerge.prediction.context import SceneContext
from mpcmerge.prediction.models.kinematic import ConstantVelocityPredictor
from mpcmerge.prediction.models.refresh import RefreshingPredictor
from mpcmerge.sim import evaluate
from mpcmerge.sim.closed_loop import make_scenario, run_episode
from mpcmerge.sim.cosim import CosimConfig, Encounter, _encounter_step, _StepScene
from mpcmerge.sim.evaluate import build_tasks, run_task
from mpcmerge.sim.traffic import (
    TrafficConfig,
    TrafficIndex,
    context_traffic,
    hdv_traffic,
    recorded_traffic,
)
from tests.data.synthetic import LANE_W, merge_scene, vehicle

EGO_LEN = 4.6
ADS_D = 0.5 * LANE_W  # the centre of the target lane (right boundary 0)


def _scene_tracks():
    # the HDV (1) merges ahead of the ADS; its leader (2) and the target-lane follower (3, whose place
    # the ADS takes) in lane 1; a car in lane 2 beside the merge (4); a car 2 km ahead in lane 1 (5)
    base = merge_scene(
        dt=0.1, t_start_lc=8.0, lcd=3.0, duration=16.0, v_hdv=10.0, gap_leader=40.0, v_leader=12.0
    )
    t = np.sort(base["t_s"].unique())
    n = len(t)
    lane2 = vehicle(4, t, 60.0, 12.0, np.full(n, 1.5 * LANE_W), np.full(n, 2), np.full(n, "mainline"))
    far = vehicle(5, t, 2000.0, 12.0, np.full(n, ADS_D), np.ones(n, int), np.full(n, "mainline"))
    return pd.concat([base, lane2, far], ignore_index=True)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    out = tmp_path_factory.mktemp("scene") / "data"
    build_from_tracks(
        _scene_tracks(), out, source="synthetic", source_key="scene", event_cfg=EventConfig(boundary_d_m=0.0)
    )
    ds = load_dataset(out)
    (event,) = ds.merge_events()
    track = ds.tracks[ds.tracks["vehicle_id"] == 1].reset_index(drop=True)
    scenario = make_scenario(event, track)
    n = int(np.floor((scenario.t1_s - scenario.t0_s) / 0.1 + 1e-9)) + 1
    times = scenario.t0_s + 0.1 * np.arange(n)
    index = TrafficIndex.from_tracks(ds.tracks, ds.events)
    return ds, event, scenario, times, index


def _state(ds, vid, t):
    """A recorded vehicle's (s, d, vs) at time ``t``."""
    g = ds.tracks[ds.tracks["vehicle_id"] == vid]
    return tuple(float(np.interp(t, g["t_s"], g[c])) for c in ("s_m", "d_m", "vs_mps"))


def _has(ctx, s, d, v, length, atol=1e-6):
    """Whether the scene holds a vehicle at ``(s, d, v)`` of that length."""
    hit = (
        np.isclose(ctx.s_m, s, atol=atol)
        & np.isclose(ctx.d_m, d, atol=atol)
        & np.isclose(ctx.v_mps, v, atol=atol)
        & np.isclose(ctx.length_m, length)
    )
    return bool(hit.any())


class SceneRecorder(ConstantVelocityPredictor):
    """Constant velocity that reads a scene and records every one it is given."""

    uses_context = True

    def __init__(self):
        super().__init__()
        self.calls = []

    def predict_arrays_batch(
        self, histories, horizon_s, *, dt_s=0.1, p_aggressive=None, vehicle_ids=None, context=None
    ):
        assert context is not None and len(context) == len(histories)
        assert all(isinstance(c, SceneContext) for c in context)
        self.calls.append(dict(zip(vehicle_ids, context, strict=True)))
        return super().predict_arrays_batch(histories, horizon_s, dt_s=dt_s, p_aggressive=p_aggressive)


class NoScene(ConstantVelocityPredictor):
    """Constant velocity whose batch call has no ``context`` keyword (as CV, the oracle, …)."""

    def __init__(self):
        super().__init__()
        self.calls = 0

    def predict_arrays_batch(self, histories, horizon_s, *, dt_s=0.1, p_aggressive=None, vehicle_ids=None):
        self.calls += 1
        return super().predict_arrays_batch(histories, horizon_s, dt_s=dt_s, p_aggressive=p_aggressive)


def test_recorded_traffic_scenes_hold_every_other_vehicle_and_the_ads(data):
    ds, event, scenario, times, index = data
    # the scenes are checked against the recorded states: nobody reacts
    replay = TrafficConfig(followers="replay")
    traffic = recorded_traffic(
        index, event, times, ego_s0_m=scenario.ego0.s_m, ego_length_m=EGO_LEN, config=replay
    )
    assert traffic.removed_ids == (3,)
    rec = SceneRecorder()
    ep = run_episode(scenario, RuleBasedPlanner(), rec, traffic=traffic)
    s_ego, v_ego = ep.series["s_ego_m"].to_numpy(), ep.series["v_ego_mps"].to_numpy()
    assert len(rec.calls) == len(ep.series)
    rows = {int(v): i for i, v in enumerate(traffic.ids)}
    for k, call in enumerate(rec.calls):
        assert 1 in call or k >= 50  # the HDV is forecast while it is ahead
        for vid, ctx in call.items():
            assert ctx.target_length_m == pytest.approx(traffic.length_m[rows[vid]])
            assert _has(ctx, s_ego[k], ADS_D, v_ego[k], EGO_LEN)  # the ADS, in the follower's place
            on_road = [o for o in rows if o != vid and np.isfinite(traffic.s_m[rows[o], k])]
            assert len(ctx.s_m) == len(on_road) + 1  # every other vehicle on the road, the target not
            for o in on_road:
                i = rows[o]
                assert _has(
                    ctx, traffic.s_m[i, k], traffic.d_m[i, k], traffic.v_mps[i, k], traffic.length_m[i]
                )
            s, d, v = traffic.s_m[rows[vid], k], traffic.d_m[rows[vid], k], traffic.v_mps[rows[vid], k]
            assert not _has(ctx, s, d, v, traffic.length_m[rows[vid]])
            # the removed follower is in no scene
            assert not _has(ctx, *_state(ds, 3, times[k]), 4.5)
    # the planner saw the same as without a scene
    plain = run_episode(scenario, RuleBasedPlanner(), NoScene(), traffic=traffic)
    pd.testing.assert_frame_equal(
        ep.series.drop(columns=["solve_time_s", "step_time_s"]),
        plain.series.drop(columns=["solve_time_s", "step_time_s"]),
    )


def test_the_two_body_replay_gives_the_hdv_its_recorded_neighbours(data):
    ds, event, scenario, times, index = data
    ctx_traffic = context_traffic(index, event, times, ego_s0_m=scenario.ego0.s_m, ego_length_m=EGO_LEN)
    # the leader and the lane-2 car; not the HDV, its replaced follower, nor the car 2 km ahead
    assert sorted(ctx_traffic.ids.tolist()) == [2, 4]
    assert ctx_traffic.lane_width_m == pytest.approx(LANE_W)
    traffic = hdv_traffic(
        scenario.hdv, scenario.hdv_length_m, scenario.boundary_d_m, times, scenario.t_a_s, context=ctx_traffic
    )
    rec = SceneRecorder()
    ep = run_episode(scenario, RuleBasedPlanner(), rec, traffic=traffic)
    s_ego, v_ego = ep.series["s_ego_m"].to_numpy(), ep.series["v_ego_mps"].to_numpy()
    assert len(rec.calls) == len(ep.series)
    for k, call in enumerate(rec.calls):
        assert list(call) == [1]
        ctx = call[1]
        assert ctx.target_length_m == pytest.approx(scenario.hdv_length_m)
        assert len(ctx.s_m) == 3
        assert _has(ctx, s_ego[k], ADS_D, v_ego[k], EGO_LEN)
        assert _has(ctx, *_state(ds, 2, times[k]), 4.5)
        assert _has(ctx, *_state(ds, 4, times[k]), 4.5)
        assert not _has(ctx, *_state(ds, 3, times[k]), 4.5)
        assert not _has(ctx, *_state(ds, 1, times[k]), 4.5)
    # the context vehicles are the predictor's only: the planner and the safety see the HDV alone
    assert ep.metrics["n_vehicles_seen"] == 1
    plain = run_episode(scenario, RuleBasedPlanner(), NoScene())
    pd.testing.assert_frame_equal(
        ep.series.drop(columns=["solve_time_s", "step_time_s"]),
        plain.series.drop(columns=["solve_time_s", "step_time_s"]),
    )
    # without a context traffic (the default two-body Traffic) the scene is the ADS alone
    rec2 = SceneRecorder()
    run_episode(scenario, RuleBasedPlanner(), rec2)
    ctx = rec2.calls[0][1]
    assert len(ctx.s_m) == 1 and _has(ctx, scenario.ego0.s_m, ADS_D, scenario.ego0.v_mps, EGO_LEN)


def test_run_task_builds_the_two_body_scene_only_for_a_scene_reading_predictor(data, monkeypatch):
    ds, *_ = data
    (task,) = build_tasks(ds, ["rule"], ["cv"], keep_series=True)
    assert task.traffic == "hdv" and task.data_folder is not None
    built = []
    real = evaluate.context_traffic
    monkeypatch.setattr(evaluate, "context_traffic", lambda *a, **k: built.append(1) or real(*a, **k))
    rec = SceneRecorder()
    monkeypatch.setattr(evaluate, "make_predictor", lambda *a, **k: rec)
    row, _ = run_task(task)
    assert built and row["n_vehicles_seen"] == 1
    assert all(len(c[1].s_m) == 3 for c in rec.calls)  # the ADS, the leader and the lane-2 car
    built.clear()
    monkeypatch.setattr(evaluate, "make_predictor", lambda *a, **k: NoScene())
    run_task(task)
    assert not built  # no scene for a predictor that does not read one


def test_a_predictor_without_a_scene_gets_no_context_keyword(data):
    _, event, scenario, times, index = data
    recorded = recorded_traffic(index, event, times, ego_s0_m=scenario.ego0.s_m, ego_length_m=EGO_LEN)
    ctx_traffic = context_traffic(index, event, times, ego_s0_m=scenario.ego0.s_m, ego_length_m=EGO_LEN)
    two_body = hdv_traffic(
        scenario.hdv, scenario.hdv_length_m, scenario.boundary_d_m, times, scenario.t_a_s, context=ctx_traffic
    )
    for traffic in (recorded, two_body):
        for predictor in (NoScene(), RefreshingPredictor(NoScene(), interval_s=0.5)):
            # NoScene.predict_arrays_batch would raise a TypeError on a context keyword
            ep = run_episode(scenario, RuleBasedPlanner(), predictor, traffic=traffic)
            inner = getattr(predictor, "predictor", predictor)
            assert inner.calls > 0 and len(ep.series) > 0
    assert RefreshingPredictor(NoScene()).uses_context is False
    assert RefreshingPredictor(SceneRecorder()).uses_context is True


def _line(t_now, v=10.0, s0=0.0):
    """A history at constant speed up to ``t_now`` (samples every 0.1 s)."""
    t = np.round(np.arange(0.0, t_now + 1e-9, 0.1), 6)
    x = np.column_stack([s0 + v * t, np.zeros_like(t), np.full_like(t, v), np.full_like(t, v)])
    return t, x


def _scene(s):
    return SceneContext(np.array([s]), np.array([ADS_D]), np.array([10.0]), np.array([4.5]))


def test_refreshing_predictor_passes_the_current_scene_to_a_refresh_and_keeps_kept_forecasts():
    inner = SceneRecorder()
    wrapped = RefreshingPredictor(inner, interval_s=0.5)
    assert wrapped.uses_context
    a, b, c = _scene(10.0), _scene(20.0), _scene(30.0)
    first = wrapped.predict_arrays_batch([_line(2.0)], 3.0, vehicle_ids=[7], context=[a])
    assert inner.calls == [{7: a}]
    kept = wrapped.predict_arrays_batch([_line(2.2)], 3.0, vehicle_ids=[7], context=[b])
    assert len(inner.calls) == 1  # a kept forecast is kept, whatever the scene
    np.testing.assert_allclose(kept[0].at(3.0)[0], first[0].at(3.0)[0])
    wrapped.predict_arrays_batch([_line(2.6), _line(2.6, s0=50.0)], 3.0, vehicle_ids=[7, 8], context=[c, a])
    assert inner.calls[-1] == {7: c, 8: a}  # the period ran out for 7, 8 is new: both with their scene now
    # the single-vehicle path passes its scene too
    wrapped.predict_arrays(*_line(2.6, s0=90.0), 3.0, vehicle_id=9, context=b)
    assert inner.calls[-1] == {9: b}
    with pytest.raises(ConfigError, match="scenes"):
        wrapped.predict_arrays_batch([_line(3.5)], 3.0, vehicle_ids=[7], context=[a, b])
    # a wrapped predictor that reads no scene never gets one
    plain = RefreshingPredictor(NoScene(), interval_s=0.5)
    plain.predict_arrays_batch([_line(2.0)], 3.0, vehicle_ids=[7], context=[a])
    assert plain.predictor.calls == 1


# -- the co-simulation's forecasts (no SUMO: its step function with a stand-in for libsumo) -------


class _FakeVehicleAPI:
    def __init__(self, perceived):
        self.perceived = perceived  # ADS id -> the ids its context subscription returns
        self.speeds = {}

    def getContextSubscriptionResults(self, vid):
        return {o: {} for o in self.perceived[vid]}

    def setSpeed(self, vid, v):
        self.speeds[vid] = v


class _FakeLibsumo:
    def __init__(self, perceived):
        self.vehicle = _FakeVehicleAPI(perceived)


def test_cosim_scenes_hold_every_vehicle_near_the_target_and_are_shared_between_ads():
    t = 10.0
    # (s, d, vs): two ADSs (100 and 101 behind it) in the target lane, a merging car (1), a car in
    # lane 2 (2), a car 200 m ahead of the merging one (3, out of its range) and one that left the
    # road (4, no sample at t)
    now = {100: (50.0, ADS_D, 12.0), 101: (30.0, ADS_D, 13.0), 1: (90.0, -ADS_D, 11.0), 2: (95.0, 5.25, 14.0)}
    now[3] = (290.0, ADS_D, 15.0)
    hist = {i: [(t - 0.1, s - 0.1 * v, d, v, v), (t, s, d, v, v)] for i, (s, d, v) in now.items()}
    hist[4] = [(t - 0.2, 100.0, ADS_D, 10.0, 10.0), (t - 0.1, 101.0, ADS_D, 10.0, 10.0)]
    lengths = {100: 4.6, 101: 4.7, 1: 4.5, 2: 5.0, 3: 4.4, 4: 4.3}
    widths = dict.fromkeys(lengths, 1.8)
    scene = _StepScene(hist, lengths, t)
    ctx = scene.context(1)
    assert ctx.target_length_m == pytest.approx(4.5)
    assert sorted(ctx.s_m.tolist()) == [30.0, 50.0, 95.0]  # both ADSs and the lane-2 car
    assert _has(ctx, 50.0, ADS_D, 12.0, 4.6) and _has(ctx, 95.0, 5.25, 14.0, 5.0)
    # the step function hands the scenes to the predictor; the second ADS reuses the forecasts of
    # the vehicles the first one asked for, and gets its own for the first ADS
    rec = SceneRecorder()
    perceived = {"100": ["100", "1", "2", "101"], "101": ["101", "1", "2", "100"]}
    api = _FakeLibsumo(perceived)
    results = {str(i): {} for i in now}
    cfg = CosimConfig()
    ad, bd = actuator_lag_model(cfg.step_s, 0.0)
    forecasts = {}
    for vid in ("100", "101"):
        st = {
            "enc": Encounter(ads_id=vid, t_start_s=t),
            "planner": RuleBasedPlanner(),
            "x": np.zeros(3),
            "k": 0,
        }
        reason = _encounter_step(
            api, vid, st, results, hist, lengths, widths, {}, set(), {}, rec,
            t, 0, cfg, LANE_W, 1e9, ad, bd, [], forecasts, scene,
        )  # fmt: skip
        assert reason == ""
    assert [sorted(c) for c in rec.calls] == [[1, 2], [100]]
    for call in rec.calls:
        for vid, c in call.items():
            np.testing.assert_array_equal(c.s_m, scene.context(vid).s_m)
            assert not np.isin(now[vid][0], c.s_m)  # the target itself is not in its scene
            assert np.isin(now[101][0], c.s_m) == (vid != 101)  # the asking ADS is in it like any other
    # without a scene-reading predictor the step function passes no context keyword
    plain = NoScene()
    st = {
        "enc": Encounter(ads_id="100", t_start_s=t),
        "planner": RuleBasedPlanner(),
        "x": np.zeros(3),
        "k": 0,
    }
    _encounter_step(
        api, "100", st, results, hist, lengths, widths, {}, set(), {}, plain,
        t, 0, cfg, LANE_W, 1e9, ad, bd, [], {}, None,
    )  # fmt: skip
    assert plain.calls == 1
