import numpy as np
import pytest

from mpcmerge.exceptions import ConfigError, DataFormatError
from mpcmerge.prediction import ConstantVelocityPredictor, OraclePredictor, RefreshingPredictor
from mpcmerge.prediction.models.refresh import rebase
from mpcmerge.prediction.windows import STATE_COLUMNS
from tests.prediction.test_baselines import history


def arrays(h, upto=None):
    t = h["t_s"].to_numpy()
    x = np.column_stack([h[c].to_numpy(dtype=float) for c in STATE_COLUMNS])
    n = len(t) if upto is None else int(np.searchsorted(t, upto + 1e-9))
    return t[:n], x[:n]


def steps(t0, t1, dt=0.1):
    return t0 + dt * np.arange(round((t1 - t0) / dt) + 1)


def test_interval_zero_is_the_wrapped_predictor():
    h = history(vd=0.1)
    cv = ConstantVelocityPredictor()
    wrapped = RefreshingPredictor(cv, interval_s=0.0)
    for t in steps(5.0, 6.0):
        a = wrapped.predict_arrays(*arrays(h, t), 5.0, vehicle_id=7)
        b = cv.predict_arrays(*arrays(h, t), 5.0)
        assert (
            a.t_s == pytest.approx(b.t_s) and a.s_m == pytest.approx(b.s_m) and a.d_m == pytest.approx(b.d_m)
        )
    assert wrapped.stats.model_share == 1.0 and wrapped.stats.calls == 11
    assert wrapped.name == "cv" and wrapped.max_horizon_s == cv.max_horizon_s


def test_reuse_on_the_period_equals_a_fresh_forecast_of_exact_motion():
    # constant velocity along the lane: a forecast made 0.4 s ago, re-based (and extended past its
    # end at the last speed), is the forecast made now (past its end d is held, not extrapolated)
    h = history(v0=12.0)
    cv = ConstantVelocityPredictor()
    wrapped = RefreshingPredictor(cv, interval_s=0.5)
    ran = []
    for t in steps(5.0, 7.0):
        before = wrapped.stats.model_calls
        a = wrapped.predict_arrays(*arrays(h, t), 10.0, vehicle_id=7)
        ran.append(wrapped.stats.model_calls > before)
        b = cv.predict_arrays(*arrays(h, t), 10.0)
        assert a.t_s == pytest.approx(b.t_s)
        assert a.s_m == pytest.approx(b.s_m, abs=1e-6) and a.d_m == pytest.approx(b.d_m, abs=1e-6)
        assert a.v_mps == pytest.approx(b.v_mps)
    # the model ran at 5.0, 5.5, 6.0, 6.5, 7.0 s only: every fifth call
    assert ran == [i % 5 == 0 for i in range(21)]
    assert wrapped.stats.period == 4 and wrapped.stats.first == 1 and wrapped.stats.error == 0
    assert wrapped.stats.model_share == pytest.approx(5 / 21)


def test_a_vehicle_that_leaves_its_forecast_is_predicted_again_at_once():
    # straight until 6 s, then a lateral manoeuvre at 1.5 m/s: the old forecast's d is off by more
    # than its margin (0 for CV without a table) plus 0.3 m after 0.2 s
    t = np.arange(0.0, 8.0 + 1e-9, 1 / 30)
    d = np.where(t < 6.0, -1.75, -1.75 + 1.5 * (t - 6.0))
    x = np.column_stack([100 + 12 * t, d, np.full_like(t, 12.0), np.full_like(t, 12.0)])
    wrapped = RefreshingPredictor(ConstantVelocityPredictor(), interval_s=1.0)
    reasons = []
    for now in steps(5.9, 6.6):
        n = int(np.searchsorted(t, now + 1e-9))
        before = (wrapped.stats.first, wrapped.stats.error, wrapped.stats.period)
        wrapped.predict_arrays(t[:n], x[:n], 5.0, vehicle_id=1)
        after = (wrapped.stats.first, wrapped.stats.error, wrapped.stats.period)
        reasons.append(
            [k for k, b, a in zip(("first", "error", "period"), before, after, strict=True) if a > b]
        )
    assert reasons[0] == ["first"]
    assert ["error"] in reasons  # re-predicted before the 1 s period ran out
    first_error = reasons.index(["error"])
    assert 1 <= first_error <= 4 and wrapped.stats.period == 0


def test_a_moved_style_probability_or_a_longer_horizon_refreshes():
    h = history()
    wrapped = RefreshingPredictor(ConstantVelocityPredictor(), interval_s=1.0, p_tolerance=0.05)
    wrapped.predict_arrays(*arrays(h, 5.0), 5.0, p_aggressive=0.5, vehicle_id=7)
    wrapped.predict_arrays(*arrays(h, 5.1), 5.0, p_aggressive=0.53, vehicle_id=7)  # within tolerance
    assert wrapped.stats.model_calls == 1
    wrapped.predict_arrays(*arrays(h, 5.2), 5.0, p_aggressive=0.7, vehicle_id=7)
    assert wrapped.stats.style == 1 and wrapped.stats.model_calls == 2
    wrapped.predict_arrays(*arrays(h, 5.3), 8.0, p_aggressive=0.7, vehicle_id=7)  # further than made for
    wrapped.predict_arrays(*arrays(h, 5.0), 5.0, p_aggressive=0.7, vehicle_id=7)  # back in time
    assert wrapped.stats.first == 3 and wrapped.stats.model_calls == 4
    wrapped.reset()
    assert wrapped.stats.calls == 0
    wrapped.predict_arrays(*arrays(h, 5.4), 5.0, p_aggressive=0.7, vehicle_id=7)
    assert wrapped.stats.first == 1


def test_max_refresh_spreads_the_model_calls_of_many_vehicles():
    hs = [arrays(history(v0=10.0 + i)) for i in range(8)]
    wrapped = RefreshingPredictor(ConstantVelocityPredictor(), interval_s=0.5, max_refresh=2)
    per_call = []
    for now in steps(5.0, 8.0):
        batch = [
            (t[: int(np.searchsorted(t, now + 1e-9))], x[: int(np.searchsorted(t, now + 1e-9))])
            for t, x in hs
        ]
        before = wrapped.stats.model_calls
        out = wrapped.predict_arrays_batch(batch, 5.0, vehicle_ids=list(range(8)))
        per_call.append(wrapped.stats.model_calls - before)
        assert len(out) == 8 and all(p.t_s[0] == pytest.approx(now + 0.1) for p in out)
    assert per_call[0] == 8  # no forecast yet: all at once
    assert max(per_call[1:]) == 2  # then at most two per call, the stalest first
    assert sum(per_call) == wrapped.stats.model_calls and wrapped.stats.first == 8


def test_rebase_extends_at_the_last_speed_and_holds_margins():
    h = history(v0=10.0)
    pred = ConstantVelocityPredictor().predict_arrays(*arrays(h, 5.0), 2.0)
    out = rebase(pred, 5.5, 2.0, 0.1)
    assert out.t_s == pytest.approx(5.5 + 0.1 * np.arange(1, 21))
    assert out.s_m == pytest.approx(np.interp(5.0, *arrays(h)[:1], h["s_m"]) + 10.0 * (out.t_s - 5.0))
    assert out.s_margin_m[-1] == pred.s_margin_m[-1]


def test_oracle_is_wrapped_through_its_single_vehicle_path():
    h = history()
    wrapped = RefreshingPredictor(OraclePredictor(h), interval_s=0.5)
    out = wrapped.predict_arrays(*arrays(h, 5.0), 2.0, vehicle_id=7)
    assert out.predictor == "oracle" and out.s_m == pytest.approx(np.interp(out.t_s, h["t_s"], h["s_m"]))
    df = wrapped.predict(h[h["t_s"] <= 5.1], 2.0)  # the table path keys on vehicle_id 7 as well
    assert df.t_s[0] == pytest.approx(h["t_s"][h["t_s"] <= 5.1].iloc[-1] + 0.1)
    assert wrapped.stats.model_calls == 1


def test_bad_arguments_raise():
    cv = ConstantVelocityPredictor()
    for kw in ({"interval_s": -1.0}, {"interval_s": float("nan")}, {"p_tolerance": -0.1}, {"max_refresh": 0}):
        with pytest.raises(ConfigError):
            RefreshingPredictor(cv, **kw)
    wrapped = RefreshingPredictor(cv)
    t, x = arrays(history(), 5.0)
    with pytest.raises(ConfigError, match="histories"):
        wrapped.predict_arrays_batch([(t, x)], 5.0, vehicle_ids=[1, 2])
    with pytest.raises(ConfigError, match="p_aggressive"):
        wrapped.predict_arrays(t, x, 5.0, p_aggressive=1.5)
    bad = x.copy()
    bad[-1, 0] = np.nan
    with pytest.raises(DataFormatError, match="non-finite"):
        wrapped.predict_arrays(t, bad, 5.0)
    with pytest.raises(ConfigError, match="array path"):
        RefreshingPredictor(object())  # type: ignore[arg-type]
