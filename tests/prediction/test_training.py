import numpy as np
import pytest

torch = pytest.importorskip("torch")

from mpcmerge.exceptions import ModelFormatError  # noqa: E402
from mpcmerge.prediction import LSTMConfig, TrainConfig, TransformerConfig, WindowConfig, build_windows  # noqa: E402
from mpcmerge.prediction.features import Normalizer, encode_targets, input_features  # noqa: E402
from mpcmerge.prediction.models.fit import fit_model  # noqa: E402
from mpcmerge.prediction.models.neural import (  # noqa: E402
    LSTMPredictor,
    TransformerPredictor,
    load_predictor,
    position_rmse,
    window_p,
)
from mpcmerge.prediction.models.transformer import TrajectoryTransformer  # noqa: E402
from tests.prediction import TINY_TRANSFORMER, TINY_WINDOWS, synthetic_tracks  # noqa: E402

FEATS = ("ds", "dd", "vs", "v", "d", "p")


@pytest.fixture(scope="module")
def windows():
    from mpcmerge.data.events import EventConfig, extract_events

    tracks = synthetic_tracks(6)
    events = extract_events(tracks, EventConfig(boundary_d_m=0.0))
    w = build_windows(events, tracks, WindowConfig(**TINY_WINDOWS))
    ids = np.unique(w.vehicle_id)
    return w.of_vehicles(ids[:4]), w.of_vehicles(ids[4:])


def tiny_fit(train, val, *, seed=0, epochs=3, decoding="direct"):
    return TransformerPredictor.fit(
        train,
        val,
        model_config=TransformerConfig(**TINY_TRANSFORMER, decoding=decoding),
        features=FEATS,
        train_config=TrainConfig(max_epochs=epochs, batch_size=32, max_train_windows=None),
        seed=seed,
        selection_horizons_s=(1.0, 3.0),
    )


def test_tiny_model_overfits_a_tiny_data_set(windows):
    train, _ = windows
    tiny = train.subset(np.arange(0, len(train), 6))  # ~20 windows
    tau = tiny.future_times_s()
    x = input_features(tiny.inputs, FEATS, window_p(tiny))
    y = encode_targets(tiny.inputs[:, -1], tiny.targets, tau)
    norm = Normalizer.fit(FEATS, x, y, tiny.mask)
    arrays = (norm.norm_inputs(x).astype(np.float32), norm.norm_targets(y).astype(np.float32), tiny.mask)
    torch.manual_seed(0)
    m = TrajectoryTransformer(
        TransformerConfig(**TINY_TRANSFORMER),
        n_features=len(FEATS),
        horizon_steps=30,
        max_input_steps=11,
        input_ratio=2,
    )
    res = fit_model(
        m,
        arrays,
        arrays,
        window_steps=[11],
        cfg=TrainConfig(
            max_epochs=300, patience=300, batch_size=32, learning_rate=1e-2, max_train_windows=None
        ),
        seed=0,
    )
    first, best = res.history[0]["train_loss"], res.best_val_loss
    assert best < 0.05 * first  # the normalised MSE falls by more than 20 times


def test_same_seed_same_model_and_metrics(windows):
    train, val = windows
    a, b = tiny_fit(train, val, seed=5), tiny_fit(train, val, seed=5)
    for (ka, va), (kb, vb) in zip(a.model.state_dict().items(), b.model.state_dict().items(), strict=True):
        assert ka == kb and torch.equal(va, vb)
    pa = a.predict_states(val.inputs, window_p(val), 30)
    pb = b.predict_states(val.inputs, window_p(val), 30)
    assert np.array_equal(pa, pb)
    assert a.train_summary["val_selection_score_m"] == b.train_summary["val_selection_score_m"]
    c = tiny_fit(train, val, seed=6)
    assert not np.array_equal(c.predict_states(val.inputs, window_p(val), 30), pa)


def test_normalisation_is_fitted_on_training_windows_only(windows):
    train, val = windows
    a = tiny_fit(train, val, epochs=1)
    shifted = val.subset(np.arange(len(val)))
    object.__setattr__(shifted, "inputs", val.inputs + 100.0)
    object.__setattr__(shifted, "targets", val.targets + 100.0)
    b = tiny_fit(train, shifted, epochs=1)
    for key in ("in_mean", "in_std", "out_mean", "out_std"):
        assert np.array_equal(getattr(a.normalizer, key), getattr(b.normalizer, key))
    tau = train.future_times_s()
    ref = Normalizer.fit(
        FEATS,
        input_features(train.inputs, FEATS, window_p(train)),
        encode_targets(train.inputs[:, -1], train.targets, tau),
        train.mask,
    )
    assert np.allclose(a.normalizer.in_mean, ref.in_mean) and np.allclose(a.normalizer.out_std, ref.out_std)


def test_predict_from_a_history_equals_the_window_path(windows):
    train, val = windows
    pred = tiny_fit(train, val, epochs=1)
    tracks = synthetic_tracks(6)
    i = 3
    vid, t0 = val.vehicle_id[i], val.t_anchor_s[i]
    hist = tracks[(tracks["vehicle_id"] == vid) & (tracks["t_s"] <= t0 + 1e-9)]
    p = float(window_p(val)[i])
    out = pred.predict(hist, 3.0, dt_s=0.1, p_aggressive=p)
    # the history ends at the last 30 Hz sample, which is within 1/30 s of the anchor
    t_last = float(hist["t_s"].iloc[-1])
    win = val.subset(np.array([i]))
    direct = pred.predict_states(win.inputs, np.array([p]), 30)[0]
    assert out.t_s[0] == pytest.approx(t_last + 0.1)
    assert np.max(np.abs(out.s_m - direct[:, 0])) < 1.0  # same model, anchors differ by < 1/30 s
    assert out.s_margin_m.shape == out.s_m.shape and np.all(np.diff(out.s_margin_m) >= -1e-12)
    assert out.quantile == 0.95 and out.p_aggressive == p
    unknown = pred.predict(hist, 3.0)
    assert unknown.p_aggressive == pred.default_p_aggressive
    from mpcmerge.exceptions import ConfigError

    with pytest.raises(ConfigError, match=r"exceeds the 3\.0 s it was trained"):
        pred.predict(hist, 4.0)


def test_checkpoint_round_trip(windows, tmp_path):
    train, val = windows
    for pred in (
        tiny_fit(train, val, epochs=1, decoding="rollout"),
        LSTMPredictor.fit(
            train,
            val,
            model_config=LSTMConfig(hidden_size=8, n_layers=1, step_embedding=4),
            features=FEATS,
            train_config=TrainConfig(max_epochs=1, batch_size=32),
            selection_horizons_s=(1.0,),
        ),
    ):
        path = pred.save(tmp_path / f"{pred.name}.pt")
        back = load_predictor(path)
        assert type(back) is type(pred) and back.name == pred.name
        assert back.input_window_s == pred.input_window_s and back.model_config == pred.model_config
        p = window_p(val)
        fut = back.predict_states(val.inputs, p, 30)
        assert np.array_equal(fut, pred.predict_states(val.inputs, p, 30))
        # physical outputs: no negative speed, no reversing
        assert np.all(fut[..., 2:] >= 0) and np.all(np.diff(fut[..., 0], axis=1) >= 0)
        assert np.all(fut[:, 0, 0] >= val.inputs[:, -1, 0])
        assert back.margins is not None and np.array_equal(back.margins.s_m["all"], pred.margins.s_m["all"])
        assert back.train_summary["best_epoch"] == pred.train_summary["best_epoch"]
        ck = torch.load(path, weights_only=True)
        assert ck["mpcmerge_version"] and ck["format_version"] == 1
        assert np.isfinite(position_rmse(back.predict_states(val.inputs, p, 30), val.targets, val.mask)).all()


def test_corrupt_or_mismatched_checkpoint_is_a_clear_error(windows, tmp_path):
    train, val = windows
    pred = tiny_fit(train, val, epochs=1)
    path = pred.save(tmp_path / "m.pt")
    data = path.read_bytes()
    (tmp_path / "trunc.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(ModelFormatError, match="corrupt or truncated"):
        load_predictor(tmp_path / "trunc.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint at all")
    with pytest.raises(ModelFormatError, match="corrupt or truncated"):
        load_predictor(tmp_path / "junk.pt")
    with pytest.raises(ModelFormatError, match="does not exist"):
        load_predictor(tmp_path / "none.pt")
    ck = pred.to_checkpoint()
    torch.save({**ck, "format_version": 99}, tmp_path / "v99.pt")
    with pytest.raises(ModelFormatError, match="format version 99"):
        load_predictor(tmp_path / "v99.pt")
    torch.save({**ck, "format": "other"}, tmp_path / "other.pt")
    with pytest.raises(ModelFormatError, match="not an mpcmerge prediction checkpoint"):
        load_predictor(tmp_path / "other.pt")
    torch.save({**ck, "model_config": {**ck["model_config"], "d_model": 32}}, tmp_path / "mismatch.pt")
    with pytest.raises(ModelFormatError, match="does not match"):
        load_predictor(tmp_path / "mismatch.pt")
    torch.save({**ck, "extra_code": object()}, tmp_path / "pickled.pt")  # not loadable with weights_only
    with pytest.raises(ModelFormatError, match="not a readable"):
        load_predictor(tmp_path / "pickled.pt")
