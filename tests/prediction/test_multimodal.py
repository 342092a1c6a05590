"""The default transformer: scene context, modes, conformal margins, merge probability, checkpoints."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from mpcmerge.exceptions import ConfigError, ModelFormatError  # noqa: E402
from mpcmerge.prediction import Prediction, TrainConfig, WindowConfig, build_windows, split_vehicles  # noqa: E402
from mpcmerge.prediction.config import InteractionConfig  # noqa: E402
from mpcmerge.prediction.conformal import ConformalMargins, MergeCalibration, merge_labels  # noqa: E402
from mpcmerge.prediction.context import (  # noqa: E402
    CONTEXT_FEATURES,
    SEARCH_RANGE_M,
    SceneContext,
    SiteGeometry,
    context_features,
    context_features_batch,
    window_contexts,
)
from mpcmerge.prediction.models.multimodal import CONTEXT_KEY, InteractionPredictor  # noqa: E402
from mpcmerge.prediction.models.neural import load_predictor  # noqa: E402
from mpcmerge.prediction.windows import resample_states  # noqa: E402
from tests.prediction import TINY_WINDOWS, synthetic_tracks  # noqa: E402

SITE = SiteGeometry(right_d_m=0.0, lane_width_m=3.5, accel_end_s_m=700.0)
TINY = {"d_model": 16, "n_heads": 2, "n_encoder_layers": 1, "n_decoder_layers": 1, "d_ff": 32, "n_modes": 3}
FEATS = ("ds", "dd", "vs", "v", "d", "p")


def _feat(name: str, values: np.ndarray) -> float:
    return float(values[CONTEXT_FEATURES.index(name)])


def test_context_finds_the_target_lane_leader_and_follower_and_the_queue_ahead():
    # target at s=500 in the acceleration lane (d=-1.75); target lane (0..3.5): one ahead, two behind
    scene = SceneContext(
        s_m=np.array([530.0, 480.0, 460.0, 510.0, 900.0, np.nan]),
        d_m=np.array([1.75, 1.8, 1.7, -1.7, 1.75, 1.75]),
        v_mps=np.array([15.0, 12.0, 20.0, 3.0, 30.0, 10.0]),
        length_m=np.full(6, 5.0),
        target_length_m=5.0,
    )
    f = context_features(500.0, -1.75, 10.0, scene, SITE)
    assert _feat("accel_left_m", f) == pytest.approx(200.0)
    assert _feat("tl_present", f) == 1 and _feat("tl_gap_m", f) == pytest.approx(25.0)
    assert _feat("tl_dv_mps", f) == pytest.approx(5.0)
    assert _feat("tf_present", f) == 1 and _feat("tf_gap_m", f) == pytest.approx(15.0)  # the nearer one
    assert _feat("tf_dv_mps", f) == pytest.approx(2.0)
    assert _feat("ol_present", f) == 1 and _feat("ol_gap_m", f) == pytest.approx(5.0)
    assert _feat("ol_dv_mps", f) == pytest.approx(-7.0)


def _one_vehicle_reference(s0, d0, v0, scene, site):
    """context_features written out for one vehicle, one neighbour role at a time."""
    out = np.zeros(len(CONTEXT_FEATURES))
    out[0] = np.clip(site.accel_end_s_m - s0, -100.0, 500.0)
    ds = scene.s_m - s0
    ok = np.isfinite(ds) & np.isfinite(scene.d_m) & np.isfinite(scene.v_mps) & (np.abs(ds) <= SEARCH_RANGE_M)
    half = 0.5 * (scene.length_m + scene.target_length_m)
    lane = ok & (scene.d_m >= site.right_d_m) & (scene.d_m < site.right_d_m + site.lane_width_m)
    own = ok & (np.abs(scene.d_m - d0) < 0.5 * site.lane_width_m) & (ds > 0)
    for col, sel, gaps in (
        (1, lane & (ds > 0), ds - half),
        (4, lane & (ds <= 0), -ds - half),
        (7, own, ds - half),
    ):
        if not sel.any():
            out[col : col + 3] = (0.0, SEARCH_RANGE_M, 0.0)
        else:
            j = int(np.argmin(np.where(sel, gaps, np.inf)))
            out[col : col + 3] = (1.0, min(max(gaps[j], -10.0), SEARCH_RANGE_M), scene.v_mps[j] - v0)
    return out


def test_the_batched_context_is_the_one_vehicle_context_of_each():
    rng = np.random.default_rng(3)
    states, scenes = [], []
    for i in range(40):
        n = int(rng.integers(0, 30))
        s = rng.uniform(300.0, 800.0, n)
        s[rng.random(n) < 0.1] = np.nan  # not on the road
        scenes.append(
            None
            if i % 7 == 3
            else SceneContext(
                s,
                rng.uniform(-3.0, 6.0, n),
                rng.uniform(0.0, 25.0, n),
                rng.uniform(4.0, 12.0, n),
                float(rng.uniform(4.0, 6.0)),
            )
        )
        states.append((rng.uniform(400.0, 700.0), rng.uniform(-2.5, 2.0), rng.uniform(0.0, 20.0)))
    x = np.array(states)
    got = context_features_batch(x, scenes, SITE)
    for i, sc in enumerate(scenes):
        ref = _one_vehicle_reference(*x[i], sc if sc is not None else SceneContext.empty(), SITE)
        np.testing.assert_array_equal(got[i], ref)
        np.testing.assert_array_equal(context_features(*x[i], sc or SceneContext.empty(), SITE), ref)
    with pytest.raises(ConfigError, match="shape"):
        context_features_batch(x[:3], scenes, SITE)


def test_an_empty_road_has_no_neighbours_and_far_gaps():
    f = context_features(500.0, -1.75, 10.0, SceneContext.empty(), SITE)
    for role in ("tl", "tf", "ol"):
        assert _feat(f"{role}_present", f) == 0
        assert _feat(f"{role}_gap_m", f) == SEARCH_RANGE_M
    with pytest.raises(ConfigError, match="one shape"):
        SceneContext(np.zeros(2), np.zeros(3), np.zeros(2), np.zeros(2))


def test_window_contexts_read_the_track_table_at_the_anchor():
    from mpcmerge.data.events import EventConfig, extract_events

    tracks = synthetic_tracks(2)
    events = extract_events(tracks, EventConfig(boundary_d_m=0.0))
    w = build_windows(events, tracks, WindowConfig(**TINY_WINDOWS))
    site = SiteGeometry.from_data(tracks, events)
    ctx = window_contexts(w.vehicle_id, w.t_anchor_s, w.inputs[:, -1], tracks, site)
    assert ctx.shape == (len(w), len(CONTEXT_FEATURES))
    i = len(w) // 2
    t = w.t_anchor_s[i]
    at = tracks[(tracks["t_s"] - t).abs() < 1e-6 + 0.5 * 0.1]
    at = at.loc[(at["t_s"] - t).abs().groupby(at["vehicle_id"]).idxmin()]
    others = at[at["vehicle_id"] != w.vehicle_id[i]]
    scene = SceneContext(
        others["s_m"].to_numpy(),
        others["d_m"].to_numpy(),
        others["vs_mps"].to_numpy(),
        others["length_m"].to_numpy(),
        float(tracks.loc[tracks["vehicle_id"] == w.vehicle_id[i], "length_m"].iloc[0]),
    )
    s0, d0, vs0, _ = w.inputs[i, -1]
    np.testing.assert_allclose(ctx[i], context_features(s0, d0, vs0, scene, site), atol=0.5)
    assert ctx[:, CONTEXT_FEATURES.index("tl_present")].max() == 1  # the scenes have a leader


def test_four_way_split_keeps_the_test_vehicles_and_is_disjoint():
    ids = np.arange(200)
    styles = ids % 2
    three = split_vehicles(ids, styles, fractions=(0.7, 0.15, 0.15), seed=3)
    four = split_vehicles(ids, styles, fractions=(0.7, 0.05, 0.1, 0.15), seed=3)
    np.testing.assert_array_equal(three["test"], four["test"])
    parts = [set(four[k].tolist()) for k in ("train", "val", "cal", "test")]
    assert sum(len(p) for p in parts) == 200 and len(set().union(*parts)) == 200
    assert len(four["cal"]) == 20 and len(four["val"]) == 10
    with pytest.raises(ConfigError, match="three or four"):
        split_vehicles(ids, styles, fractions=(0.5, 0.5))


def test_conformal_margins_cover_new_draws_at_their_level():
    rng = np.random.default_rng(0)
    n, k = 2000, 5
    horizon = np.arange(1, k + 1, dtype=float)
    scale = horizon.copy()

    def draw(m):
        return rng.normal(0, 1, (m, k)) * scale, rng.normal(0, 0.2, (m, k)) * scale

    es, ed = draw(n)
    style = np.zeros(n, int)
    mask = np.ones((n, k), bool)
    cm = ConformalMargins.fit(es, ed, mask, style, horizon, scale, 0.2 * scale, levels=(0.9, 0.95))
    ts, td = draw(20000)
    for level in (0.9, 0.95):
        tab = cm.table(level)
        cov = ((np.abs(ts) <= tab.s_m["normal"]) & (np.abs(td) <= tab.d_m["normal"])).mean(axis=0)
        assert np.all(np.abs(cov - level) < 0.02), (level, cov)
    again = ConformalMargins.from_dict(cm.to_dict())
    np.testing.assert_allclose(again.table(0.95).s_m["all"], cm.table(0.95).s_m["all"])
    with pytest.raises(ConfigError, match="no conformal quantile"):
        cm.table(0.8)
    with pytest.raises(ModelFormatError):
        ConformalMargins.from_dict({"horizon_s": [1.0]})


def test_merge_labels_and_isotonic_calibration():
    d = np.array([[-1.0, -0.5, 0.2, 0.5], [-1.0, -1.0, -1.0, -1.0], [-1.0, 0.1, -0.2, -0.2]])
    mask = np.array([[1, 1, 1, 1], [1, 1, 0, 0], [1, 1, 1, 1]], bool)
    lab, known = merge_labels(d, mask, 0.0, np.array([1, 3]))
    np.testing.assert_array_equal(lab, [[0, 1], [0, 0], [1, 1]])  # once in, it has entered
    np.testing.assert_array_equal(known, [[1, 1], [1, 0], [1, 1]])
    rng = np.random.default_rng(1)
    u = rng.uniform(0, 1, 4000)
    raw = np.stack([u, np.minimum(1.0, u + 0.2)], axis=1)  # non-decreasing in τ, as the network's
    truth = (rng.uniform(0, 1, 4000)[:, None] < raw**2).astype(float)  # overconfident raw probabilities
    cal = MergeCalibration.fit(np.array([1.0, 2.0]), raw, truth, np.ones_like(truth, bool))
    out = cal.apply(raw)
    assert out.min() >= 0 and out.max() <= 1 and np.all(np.diff(out, axis=1) >= 0)
    brier_raw = np.mean((raw - truth) ** 2)
    assert np.mean((cal.apply(raw) - truth) ** 2) < brier_raw
    assert MergeCalibration.from_dict(cal.to_dict()).apply(raw[:5]).shape == (5, 2)


@pytest.fixture(scope="module")
def fitted():
    from mpcmerge.data.events import EventConfig, extract_events

    tracks = synthetic_tracks(8)
    events = extract_events(tracks, EventConfig(boundary_d_m=0.0))
    w = build_windows(events, tracks, WindowConfig(**TINY_WINDOWS))
    site = SiteGeometry.from_data(tracks, events)
    w.extra[CONTEXT_KEY] = window_contexts(w.vehicle_id, w.t_anchor_s, w.inputs[:, -1], tracks, site)
    ids = np.unique(w.vehicle_id)
    pred = InteractionPredictor.fit(
        w.of_vehicles(ids[:4]),
        w.of_vehicles(ids[4:6]),
        w.of_vehicles(ids[6:]),
        site=site,
        model_config=InteractionConfig(**TINY),
        features=FEATS,
        train_config=TrainConfig(max_epochs=2, batch_size=32, max_train_windows=None),
        selection_horizons_s=(1.0, 3.0),
    )
    return pred, tracks


def _history(tracks, vid, t_now):
    g = tracks[(tracks["vehicle_id"] == vid) & (tracks["t_s"] <= t_now)]
    return g["t_s"].to_numpy(), g[["s_m", "d_m", "vs_mps", "v_mps"]].to_numpy()


def test_forecast_carries_mean_modes_margins_and_merge_probability(fitted):
    pred, tracks = fitted
    t, x = _history(tracks, 1, 38.0)
    scene = SceneContext(np.array([x[-1, 0] + 20.0]), np.array([1.75]), np.array([14.0]), np.array([4.5]))
    with_scene, empty = pred.predict_arrays_batch(
        [(t, x), (t, x)], 3.0, dt_s=0.1, p_aggressive=[0.2, 0.2], context=[scene, None]
    )
    for p in (with_scene, empty):
        assert isinstance(p, Prediction) and len(p.t_s) == 30
        assert p.modes is not None and p.modes.shape == (3, 30, 3)
        assert p.mode_probs is not None and p.mode_probs.sum() == pytest.approx(1.0)
        assert p.p_merge is not None and np.all(np.diff(p.p_merge) >= 0)
        assert p.quantile == 0.95 and np.all(p.s_margin_m > 0)
        assert np.all(np.diff(p.s_m) >= -1e-9)  # never reverses
    # the scene is read: a leader 20 m ahead changes the forecast
    assert not np.allclose(with_scene.s_m, empty.s_m)
    # the protocol's one-vehicle form (no scene) is the empty road
    single = pred.predict_arrays(t, x, 3.0, dt_s=0.1, p_aggressive=0.2)
    np.testing.assert_allclose(single.s_m, empty.s_m)


def test_a_vehicle_left_of_the_lane_gets_the_modes_share_not_the_merge_head(fitted):
    """The merge head learnt vehicles right of the lane; one in the next lane left has crossed the
    right boundary already (the head says ~1). Its p_merge is the modes' share in the lane."""
    pred, tracks = fitted
    site = pred.site
    t, x = _history(tracks, 1, 38.0)
    left = x.copy()
    left[:, 1] = site.right_d_m + 1.5 * site.lane_width_m  # the centre of the lane to the left
    in_lane = left - [0.0, site.lane_width_m, 0.0, 0.0]
    ramp, lane, other = pred.predict_arrays_batch([(t, x), (t, in_lane), (t, left)], 3.0)
    assert ramp.p_merge is not None and lane.p_merge is not None and other.p_merge is not None
    assert np.all(lane.p_merge == 1.0)  # in the lane now
    d = other.modes[:, :, 1]
    inside = (d >= site.right_d_m) & (d < site.right_d_m + site.lane_width_m)
    share = (other.mode_probs[:, None] * np.maximum.accumulate(inside, axis=1)).sum(axis=0)
    np.testing.assert_allclose(other.p_merge, share, atol=1e-12)
    offsets = pred.input_step_s * np.arange(-(pred.window_steps - 1), 1)
    window = resample_states(t, left, t[-1] + offsets)[None]
    head = pred.forecast_windows(window, np.array([0.5]), None, 30)["p_merge"]
    assert head.shape[1] == len(pred.merge_tau_s)  # what the head says instead (not used)


def test_checkpoint_round_trip_and_corruption(fitted, tmp_path):
    pred, tracks = fitted
    path = pred.save(tmp_path / "transformer.pt")
    back = load_predictor(path)
    assert isinstance(back, InteractionPredictor)
    t, x = _history(tracks, 11, 138.0)
    a = pred.predict_arrays(t, x, 3.0, p_aggressive=0.7)
    b = back.predict_arrays(t, x, 3.0, p_aggressive=0.7)
    np.testing.assert_allclose(a.s_m, b.s_m)
    np.testing.assert_allclose(a.p_merge, b.p_merge)
    np.testing.assert_allclose(a.s_margin_m, b.s_margin_m)
    ckpt = torch.load(path, weights_only=True)
    assert ckpt.pop("sha256")  # an edited checkpoint with its digest is refused as corrupted
    ckpt["conformal"] = {"horizon_s": [1.0]}
    torch.save(ckpt, tmp_path / "bad.pt")
    with pytest.raises(ModelFormatError, match="conformal"):
        load_predictor(tmp_path / "bad.pt")
    (tmp_path / "cut.pt").write_bytes(path.read_bytes()[:1000])
    with pytest.raises(ModelFormatError, match="corrupt or truncated"):
        load_predictor(tmp_path / "cut.pt")


def test_prediction_checks_modes_and_merge_probability():
    base = {
        "t_s": np.array([1.0, 2.0]),
        "s_m": np.zeros(2),
        "d_m": np.zeros(2),
        "v_mps": np.zeros(2),
        "s_margin_m": np.zeros(2),
        "d_margin_m": np.zeros(2),
        "predictor": "x",
    }
    Prediction(
        **base, modes=np.zeros((2, 2, 3)), mode_probs=np.array([0.5, 0.5]), p_merge=np.array([0.1, 0.4])
    )
    with pytest.raises(ConfigError, match="modes must have shape"):
        Prediction(**base, modes=np.zeros((2, 3, 3)), mode_probs=np.array([0.5, 0.5]))
    with pytest.raises(ConfigError, match="summing to 1"):
        Prediction(**base, modes=np.zeros((2, 2, 3)), mode_probs=np.array([0.5, 0.6]))
    with pytest.raises(ConfigError, match="p_merge"):
        Prediction(**base, p_merge=np.array([0.1, 1.2]))


def test_a_batch_of_predictions_is_checked_as_each_one():
    rng = np.random.default_rng(0)
    n, h, k = 4, 5, 3
    t = 10.0 + 0.1 * np.arange(1, h + 1) + np.arange(n)[:, None]
    paths = rng.normal(size=(n, h, 3))
    margins = rng.uniform(0, 2, size=(n, h))
    modes = rng.normal(size=(n, k, h, 3))
    probs = rng.dirichlet(np.ones(k), size=n)
    pm = np.sort(rng.uniform(size=(n, h)), axis=1)
    kw = {"predictor": "x", "p_aggressive": [0.1, None, 0.5, 0.9], "quantile": 0.95}
    got = Prediction.batch(t, paths, margins, 2 * margins, modes=modes, mode_probs=probs, p_merge=pm, **kw)
    for i, p in enumerate(got):
        one = Prediction(
            t[i],
            *paths[i].T,
            margins[i],
            2 * margins[i],
            "x",
            kw["p_aggressive"][i],
            0.95,
            modes=modes[i],
            mode_probs=probs[i],
            p_merge=pm[i],
        )
        for name in (
            "t_s",
            "s_m",
            "d_m",
            "v_mps",
            "s_margin_m",
            "d_margin_m",
            "modes",
            "mode_probs",
            "p_merge",
        ):
            np.testing.assert_array_equal(getattr(p, name), getattr(one, name))
        assert (p.predictor, p.p_aggressive, p.quantile, p.extra) == ("x", kw["p_aggressive"][i], 0.95, {})
    plain = Prediction.batch(t, paths, margins, margins, predictor="x", p_aggressive=[None] * n)
    assert plain[0].modes is None and plain[0].p_merge is None
    bad = paths.copy()
    bad[2, 1, 1] = np.nan
    with pytest.raises(ConfigError, match="d_m holds non-finite"):
        Prediction.batch(t, bad, margins, margins, predictor="x", p_aggressive=[None] * n)
    with pytest.raises(ConfigError, match="summing to 1"):
        Prediction.batch(t, paths, margins, margins, modes=modes, mode_probs=2 * probs, **kw)
    with pytest.raises(ConfigError, match=r"p_merge"):
        Prediction.batch(t, paths, margins, margins, modes=modes, mode_probs=probs, p_merge=pm + 1, **kw)
    with pytest.raises(ConfigError, match="expected"):
        Prediction.batch(t, paths[:, :, :2], margins, margins, predictor="x", p_aggressive=[None] * n)


def test_another_output_grid_interpolates_the_mean_and_every_mode(fitted):
    pred, tracks = fitted
    t, x = _history(tracks, 1, 38.0)
    fine = pred.predict_arrays(t, x, 3.0, dt_s=0.1, p_aggressive=0.3)
    coarse = pred.predict_arrays(t, x, 3.0, dt_s=0.25, p_aggressive=0.3)
    assert len(coarse.t_s) == 12 and coarse.modes is not None and fine.modes is not None
    np.testing.assert_allclose(coarse.s_m, np.interp(coarse.t_s, fine.t_s, fine.s_m), atol=1e-9)
    for k in range(fine.modes.shape[0]):
        np.testing.assert_allclose(
            coarse.modes[k, :, 1], np.interp(coarse.t_s, fine.t_s, fine.modes[k, :, 1]), atol=1e-9
        )
    assert coarse.p_merge is not None and np.all(np.diff(coarse.p_merge) >= 0)


def test_margins_of_a_batch_equal_each_vehicles_margins(fitted):
    pred, _ = fitted
    tab = pred.margins
    assert tab is not None
    tau = np.linspace(0.05, 3.0, 17)
    ps = [None, 0.0, 0.3, 1.0]
    s_b, d_b = tab.margins_batch(tau, ps)
    for i, p in enumerate(ps):
        s_1, d_1 = tab.margins(tau, p)
        np.testing.assert_allclose(s_b[i], s_1)
        np.testing.assert_allclose(d_b[i], d_1)
    with pytest.raises(ConfigError, match="fitted up to"):
        tab.margins_batch(np.array([99.0]), [None])


def test_the_compiled_network_gives_the_eager_numbers(fitted, monkeypatch):
    """TorchScript per batch bucket (padded to a power of two): the same forecasts as eager."""
    pred, tracks = fitted
    arrays = [_history(tracks, vid, 38.0) for vid in (1, 2, 3)] + [
        _history(tracks, vid, 138.0) for vid in (11, 12)
    ]
    pred.warm_up(4)
    assert {k[0] for k in pred._compiled} >= {1, 2, 4}
    for n in (1, 3, len(arrays)):
        compiled = pred.predict_arrays_batch(arrays[:n], 3.0, dt_s=0.1)
        monkeypatch.setattr(InteractionPredictor, "compiled_inference", False)
        eager = pred.predict_arrays_batch(arrays[:n], 3.0, dt_s=0.1)
        monkeypatch.setattr(InteractionPredictor, "compiled_inference", True)
        for a, b in zip(compiled, eager, strict=True):
            np.testing.assert_allclose(a.s_m, b.s_m, rtol=0, atol=1e-6)
            np.testing.assert_allclose(a.p_merge, b.p_merge, rtol=0, atol=1e-6)
            np.testing.assert_allclose(a.modes, b.modes, rtol=0, atol=1e-6)
