import numpy as np
import pandas as pd
import pytest

from mpcmerge.exceptions import ConfigError, DataFormatError
from mpcmerge.prediction import (
    ConstantAccelerationPredictor,
    ConstantVelocityPredictor,
    MarginTable,
    NoMotionPredictor,
    OraclePredictor,
    Prediction,
    Predictor,
)


def history(t_end=10.0, v0=12.0, a=0.0, vd=0.0, dt=1 / 30, t_start=0.0):
    t = np.arange(t_start, t_end + 1e-9, dt)
    tt = t - t_start
    vs = v0 + a * tt
    return pd.DataFrame(
        {
            "vehicle_id": 7,
            "t_s": t,
            "s_m": 100.0 + v0 * tt + 0.5 * a * tt**2,
            "d_m": -1.75 + vd * tt,
            "v_mps": vs,
            "vs_mps": vs,
            "vd_mps": vd,
        }
    )


def test_cv_is_exact_on_constant_velocity():
    h = history(vd=0.1)
    pred = ConstantVelocityPredictor().predict(h, 5.0, dt_s=0.1)
    assert isinstance(pred, Prediction) and pred.predictor == "cv"
    tau = 0.1 * np.arange(1, 51)
    assert pred.t_s == pytest.approx(h["t_s"].iloc[-1] + tau)
    assert pred.s_m == pytest.approx(h["s_m"].iloc[-1] + 12.0 * tau)
    assert pred.d_m == pytest.approx(h["d_m"].iloc[-1] + 0.1 * tau)
    assert pred.v_mps == pytest.approx(12.0)
    hold = ConstantVelocityPredictor(lateral="hold").predict(h, 5.0)
    assert hold.d_m == pytest.approx(h["d_m"].iloc[-1])
    assert np.all(pred.s_margin_m == 0) and pred.quantile is None


def test_ca_is_exact_on_constant_acceleration_and_stops_at_rest():
    h = history(v0=10.0, a=0.5)
    pred = ConstantAccelerationPredictor().predict(h, 4.0, dt_s=0.5)
    tau = 0.5 * np.arange(1, 9)
    v_end = 10.0 + 0.5 * 10.0
    assert pred.v_mps == pytest.approx(v_end + 0.5 * tau, abs=1e-6)
    assert pred.s_m == pytest.approx(h["s_m"].iloc[-1] + v_end * tau + 0.25 * tau**2, abs=1e-6)
    brake = history(v0=10.0, a=-2.0, t_end=3.0)  # 4 m/s at the end: standstill after 2 s, 4 m further
    p2 = ConstantAccelerationPredictor().predict(brake, 6.0)
    assert p2.v_mps.min() == 0.0 and p2.v_mps[-1] == 0.0
    assert p2.s_m[-1] == pytest.approx(brake["s_m"].iloc[-1] + 4.0**2 / (2 * 2.0), abs=1e-6)


def test_no_motion_and_protocol():
    h = history()
    for p in (NoMotionPredictor(), ConstantVelocityPredictor(), ConstantAccelerationPredictor()):
        assert isinstance(p, Predictor)
    out = NoMotionPredictor().predict(h, 2.0, dt_s=0.25)
    assert len(out.t_s) == 8 and np.all(out.s_m == h["s_m"].iloc[-1])


def test_short_history_is_extended_backwards():
    h = history().iloc[-1:]  # one row: the current state only
    pred = ConstantVelocityPredictor().predict(h, 3.0)
    assert pred.s_m[-1] == pytest.approx(h["s_m"].iloc[0] + 36.0)
    assert pred.d_m == pytest.approx(h["d_m"].iloc[0])


def test_margins_by_horizon_and_style():
    tau = np.array([1.0, 2.0, 3.0])
    err_s = np.array([[1.0, 2.0, 3.0], [2.0, 4.0, 2.0], [10.0, 20.0, 30.0], [10.0, 20.0, 30.0]])
    mask = np.ones_like(err_s, bool)
    style = np.array([0, 0, 1, 1])
    table = MarginTable.fit(err_s, -err_s, mask, style, tau, quantile=0.5)
    assert table.s_m["normal"] == pytest.approx([1.5, 3.0, 3.0])  # running maximum keeps it non-decreasing
    assert table.s_m["aggressive"] == pytest.approx([10.0, 20.0, 30.0])
    s, d = table.margins(np.array([0.5, 2.0]), 1.0)
    assert s == pytest.approx([5.0, 20.0]) and d == pytest.approx([5.0, 20.0])
    s_mix, _ = table.margins(np.array([2.0]), 0.5)
    assert s_mix == pytest.approx([11.5])
    with pytest.raises(ConfigError, match=r"fitted up to a horizon of 3\.0 s"):
        table.margins(np.array([4.0]), None)
    again = MarginTable.from_dict(table.to_dict())
    assert again.s_m["all"] == pytest.approx(table.s_m["all"])
    cv = ConstantVelocityPredictor(margins=table)
    pred = cv.predict(history(), 3.0, dt_s=1.0, p_aggressive=1.0)
    assert pred.s_margin_m == pytest.approx([10.0, 20.0, 30.0]) and pred.quantile == 0.5


def test_oracle_returns_the_recorded_future():
    full = history(t_end=20.0, v0=11.0, a=0.2, vd=0.05)
    oracle = OraclePredictor(full)
    past = full[full["t_s"] <= 8.0]
    pred = oracle.predict(past, 5.0, dt_s=0.1)
    t = pred.t_s
    assert pred.s_m == pytest.approx(np.interp(t, full["t_s"], full["s_m"]))
    assert pred.v_mps == pytest.approx(np.interp(t, full["t_s"], full["vs_mps"]))
    assert np.all(pred.s_margin_m == 0) and pred.extra["truth"].all()
    late = oracle.predict(full, 2.0)
    assert not late.extra["truth"].any()
    with pytest.raises(ConfigError, match="vehicle 99 is not in the tracks"):
        oracle.predict(past.assign(vehicle_id=99), 1.0)


def test_bad_calls_are_clear_errors():
    cv = ConstantVelocityPredictor()
    h = history()
    with pytest.raises(DataFormatError, match="lacks columns"):
        cv.predict(h.drop(columns=["vs_mps"]), 1.0)
    with pytest.raises(DataFormatError, match="must increase strictly"):
        cv.predict(pd.concat([h, h.iloc[-1:]]), 1.0)
    with pytest.raises(DataFormatError, match="empty"):
        cv.predict(h.iloc[:0], 1.0)
    with pytest.raises(ConfigError, match="p_aggressive must be in"):
        cv.predict(h, 1.0, p_aggressive=1.5)
    with pytest.raises(ConfigError, match="horizon_s must be a positive"):
        cv.predict(h, -1.0)
    with pytest.raises(ConfigError, match="must not exceed horizon_s"):
        cv.predict(h, 0.05, dt_s=0.1)


def test_array_path_equals_the_table_path():
    full = history(t_end=20.0, v0=11.0, a=0.3, vd=0.05)
    past = full[full["t_s"] <= 8.0]
    t = past["t_s"].to_numpy()
    x = past[["s_m", "d_m", "vs_mps", "v_mps"]].to_numpy()
    err = np.abs(np.random.default_rng(0).normal(size=(6, 5))) * np.arange(1, 6)
    tau = np.arange(1.0, 6.0)
    margins = MarginTable.fit(err, err / 4, np.ones_like(err, bool), np.repeat([0, 1], 3), tau)
    for pred in (ConstantVelocityPredictor(margins=margins), ConstantAccelerationPredictor()):
        a = pred.predict(past, 5.0, dt_s=0.1)
        b = pred.predict_arrays(t, x, 5.0, dt_s=0.1)
        for name in ("t_s", "s_m", "d_m", "v_mps", "s_margin_m", "d_margin_m"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
        (c,) = pred.predict_arrays_batch([(t, x)], 5.0, dt_s=0.1)
        np.testing.assert_array_equal(a.s_m, c.s_m)
    oracle = OraclePredictor(full)
    a = oracle.predict(past, 5.0)
    b = oracle.predict_arrays(t, x, 5.0, vehicle_id=7)
    np.testing.assert_array_equal(a.s_m, b.s_m)
    np.testing.assert_array_equal(a.extra["truth"], b.extra["truth"])
    bad = x.copy()
    bad[-1, 2] = np.nan
    with pytest.raises(DataFormatError, match=f"history row {len(t) - 1} holds a non-finite value"):
        ConstantVelocityPredictor().predict_arrays(t, bad, 1.0)
    with pytest.raises(DataFormatError, match="shapes"):
        ConstantVelocityPredictor().predict_arrays(t, x[:, :3], 1.0)
    with pytest.raises(ConfigError, match="has no vehicle_id"):
        oracle.predict_arrays(t, x, 1.0)
