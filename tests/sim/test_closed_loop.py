import numpy as np
import pytest

from mpcmerge.data.events import EventConfig, iter_events
from mpcmerge.data.schema import validate_tracks
from mpcmerge.planning.mpc import MPCConfig, MPCPlanner
from mpcmerge.planning.rule import RuleBasedPlanner
from mpcmerge.prediction.base import Prediction
from mpcmerge.sim.closed_loop import ScenarioConfig, make_scenario, run_episode
from tests.data.synthetic import merge_scene


class RecordedFuture:
    """The recorded future of one vehicle (an oracle), enough for these tests."""

    name = "oracle"

    def __init__(self, tracks, vehicle_id=1):
        g = tracks[tracks["vehicle_id"] == vehicle_id]
        self.t, self.s, self.d, self.v = (g[c].to_numpy() for c in ("t_s", "s_m", "d_m", "vs_mps"))

    def predict(self, history, horizon_s, *, dt_s=0.1, p_aggressive=None):
        t = history["t_s"].iloc[-1] + dt_s * np.arange(1, round(horizon_s / dt_s) + 1)
        zero = np.zeros_like(t)
        s, d, v = (np.interp(t, self.t, x) for x in (self.s, self.d, self.v))
        return Prediction(t_s=t, s_m=s, d_m=d, v_mps=v, s_margin_m=zero, d_margin_m=zero, predictor="oracle")


@pytest.fixture(scope="module")
def slow_merge():
    # an HDV at 11 m/s merges 2 m ahead of an ADS cruising at 13.72 m/s
    tracks = validate_tracks(merge_scene(dt=0.1, t_start_lc=40.0, lcd=4.0, duration=70.0, v_hdv=11.0))
    (event,) = list(iter_events(tracks, EventConfig(boundary_d_m=0.0)))
    hdv = tracks[tracks["vehicle_id"] == 1].reset_index(drop=True)
    return make_scenario(event, hdv, ScenarioConfig(merge_gap_m=2.0, lead_time_s=20.0)), tracks


def test_rta_without_prediction_aia_with_it(slow_merge):
    scenario, tracks = slow_merge
    oracle = RecordedFuture(tracks)
    rule = run_episode(scenario, RuleBasedPlanner(), None)
    mpc = run_episode(scenario, MPCPlanner(MPCConfig(horizon_steps=60)), oracle)
    rule_states = rule.series["state"]
    mpc_states = mpc.series["state"]
    t_lcp = scenario.t_lcp_s
    # without prediction nothing happens before LCP, then real-time avoidance
    assert set(rule_states[rule.series["t_s"] < t_lcp]) == {"cruise"}
    assert "rta" in set(rule_states)
    # with the oracle the MPC avoids in advance and never needs RTA
    assert "aia" in set(mpc_states[mpc.series["t_s"] < t_lcp])
    assert "rta" not in set(mpc_states)
    assert not mpc.metrics["collision"] and mpc.metrics["fallbacks"] == 0
    assert mpc.metrics["max_decel_mps2"] < rule.metrics["max_decel_mps2"]
    assert mpc.metrics["tet_s"] <= rule.metrics["tet_s"]
    assert mpc.metrics["min_gap_in_lane_m"] > rule.metrics["min_gap_in_lane_m"]


def test_series_and_metrics_are_consistent(slow_merge):
    scenario, _ = slow_merge
    ep = run_episode(scenario, RuleBasedPlanner(), None)
    s = ep.series
    dt = scenario.config.dt_s
    np.testing.assert_allclose(np.diff(s["t_s"]), dt)
    assert np.all(np.isfinite(s["a_cmd_mps2"]))
    assert (s["v_ego_mps"] >= 0).all()
    # the ADS integrates its commands (no actuator lag): v_{k+1} = v_k + a_cmd_k dt
    v = s["v_ego_mps"].to_numpy()
    a = s["a_cmd_mps2"].to_numpy()
    moving = v[1:] > 0
    np.testing.assert_allclose(v[1:][moving], (v[:-1] + a[:-1] * dt)[moving], atol=1e-9)
    assert sum(ep.metrics["time_in_state_s"].values()) == pytest.approx(len(s) * dt)


class StyleRecorder(RecordedFuture):
    """An oracle that records the style probability it is given (the table path: no predict_arrays)."""

    def __init__(self, tracks):
        super().__init__(tracks)
        self.calls = []

    def predict(self, history, horizon_s, *, dt_s=0.1, p_aggressive=None):
        self.calls.append((float(history["t_s"].iloc[-1]), p_aggressive))
        return super().predict(history, horizon_s, dt_s=dt_s, p_aggressive=p_aggressive)


def test_online_style_estimate_reaches_the_predictor(slow_merge):
    from mpcmerge.style import StyleClassifier

    scenario, tracks = slow_merge
    y = np.repeat([0, 1], 10)
    K = -np.outer(0.3 + y + np.linspace(0, 0.1, 20), np.ones(5))
    clf = StyleClassifier(dt_s=0.1).fit(K, y)
    rec = StyleRecorder(tracks)
    ep = run_episode(scenario, RuleBasedPlanner(), rec, style=clf)
    t_a = scenario.t_a_s
    assert np.isfinite(t_a)
    before = [p for t, p in rec.calls if t <= t_a + 1e-9]
    after = [p for t, p in rec.calls if t > t_a + 0.1]
    assert before and all(p is None for p in before)
    assert after and all(p is not None and 0.0 <= p <= 1.0 for p in after)
    p_series = ep.series["p_aggressive"].to_numpy()
    assert np.isnan(p_series[ep.series["t_s"] <= t_a]).all()
    assert p_series[-1] == pytest.approx(after[-1])
    # without a classifier the predictor gets no probability
    rec2 = StyleRecorder(tracks)
    run_episode(scenario, RuleBasedPlanner(), rec2)
    assert all(p is None for _, p in rec2.calls)
