import numpy as np
import pytest

from mpcmerge.data.events import EventConfig, iter_events
from mpcmerge.data.schema import validate_tracks
from mpcmerge.exceptions import ConfigError, DataFormatError
from mpcmerge.style import StyleClassifier, k_matrix, truth_labels
from mpcmerge.style.online import OnlineStyleEstimator
from tests.data.synthetic import merge_scene, min_jerk
from tests.style.test_synthetic_events import LANE_W, style_events

N_STEPS = 20
DT = 0.1


def fitted():
    events = style_events()
    K = k_matrix(events, N_STEPS)
    y = truth_labels([e.features["population"] for e in events])
    return events, K, StyleClassifier(dt_s=DT).fit(K, y)


def after_a(ev):
    h = ev.hdv
    t = h["t_s"].to_numpy()
    i_a = int(np.searchsorted(t, ev.t_a_s - 1e-9))
    return t[i_a], h["d_m"].to_numpy()[i_a], t[i_a + 1 :], h["d_m"].to_numpy()[i_a + 1 :]


@pytest.mark.parametrize("index", [0, 17])
def test_streaming_equals_batch_on_the_same_samples(index):
    events, K, clf = fitted()
    ev = events[index]
    t_a, d_a, t, d = after_a(ev)
    est = OnlineStyleEstimator(clf, t_a_s=t_a, d_a_m=d_a, boundary_d_m=float(ev.features["boundary_d_m"]))
    for j in range(N_STEPS + 5):
        out = est.update(t[j], d[j])
        step = min(j + 1, N_STEPS)
        assert out.step == step
        assert out.time_since_a_s == pytest.approx(t[j] - t_a, abs=1e-12)
        np.testing.assert_array_equal(est.k_sequence, K[index, :step])
        # the online path folds the pipelines into one linear map: equal to rounding
        assert out.p_aggressive == pytest.approx(
            clf.p_aggressive(K[index : index + 1], step=step)[0], abs=1e-12
        )
        assert out.final == (step == N_STEPS)
    assert out.style == ("aggressive" if out.p_aggressive >= 0.5 else "normal")


def test_faster_planner_sampling_uses_the_on_grid_samples():
    """At twice the data rate every other sample lies on the training grid: same K exactly."""
    events, K, clf = fitted()
    ev = events[2]
    t_a, d_a, t, d = after_a(ev)
    est = OnlineStyleEstimator(clf, t_a_s=t_a, d_a_m=d_a)
    for j in range(10):
        mid = 0.5 * ((t[j - 1] if j else t_a) + t[j])
        est.update(mid, float(np.interp(mid, t, d)))
        out = est.update(t[j], d[j])
    assert out.step == 10
    np.testing.assert_allclose(est.k_sequence, K[2, :10], rtol=1e-12)


def test_off_grid_sampling_interpolates_within_the_analytic_bound():
    _, _, clf = fitted()
    t0, lcd = 20.0, 4.0
    tracks = validate_tracks(merge_scene(dt=DT, t_start_lc=t0, lcd=lcd, duration=32.0))
    (ev,) = iter_events(tracks, EventConfig(boundary_d_m=0.0))
    K = ev.k_series(N_STEPS)[1]
    t_a, d_a, _, _ = after_a(ev)

    def d_exact(t):  # the analytic lane change of merge_scene
        return -LANE_W / 2 + LANE_W * min_jerk(np.array([(t - t0) / lcd]))[0]

    est = OnlineStyleEstimator(clf, t_a_s=t_a, d_a_m=d_a)
    ts = t_a + 0.07 + 0.15 * np.arange(12)  # a 0.15 s control step, never on the 0.1 s grid
    for tk in ts:
        out = est.update(tk, d_exact(tk))
    assert out.step == int((ts[-1] - t_a) / DT)
    # linear interpolation over h = 0.15 s errs by at most h^2/8 * max|D''|; the min-jerk lane change
    # of width W over T has max |D''| = 10 / sqrt(3) * W / T^2; K_j divides the error by j * dt
    bound = 0.15**2 / 8 * 10 / np.sqrt(3) * LANE_W / lcd**2
    steps = np.arange(1, out.step + 1)
    err = np.abs(est.k_sequence - K[: out.step])
    assert np.all(err <= bound / (steps * DT) + 1e-9)
    assert err.max() > 0  # it did interpolate


def test_before_the_first_step_the_estimate_is_the_training_share():
    _, _, clf = fitted()
    est = OnlineStyleEstimator(clf, t_a_s=10.0, d_a_m=-1.75)
    out = est.update(10.05, -1.74)
    assert out.step == 0 and not out.final
    assert out.p_aggressive == 0.5  # 12 of 24 training events are aggressive


def test_bad_use_is_a_clear_error():
    _, _, clf = fitted()
    est = OnlineStyleEstimator(clf, t_a_s=10.0, d_a_m=-1.75)
    est.update(10.1, -1.7)
    with pytest.raises(DataFormatError, match="not after the previous sample"):
        est.update(10.1, -1.6)
    with pytest.raises(DataFormatError, match="must be finite"):
        est.update(10.2, float("nan"))
    with pytest.raises(ConfigError, match="not fitted"):
        OnlineStyleEstimator(StyleClassifier(dt_s=DT), t_a_s=0.0, d_a_m=0.0)
    no_dt = StyleClassifier().fit(*fitted()[1:2], truth_labels(["normal", "aggressive"] * 12))
    with pytest.raises(ConfigError, match="dt_s is None"):
        OnlineStyleEstimator(no_dt, t_a_s=0.0, d_a_m=0.0)


def test_push_then_estimate_equals_update():
    events, _, clf = fitted()
    ev = events[3]
    t_a, d_a, t, d = after_a(ev)
    kw = {"t_a_s": t_a, "d_a_m": d_a, "boundary_d_m": float(ev.features["boundary_d_m"])}
    one, two = OnlineStyleEstimator(clf, **kw), OnlineStyleEstimator(clf, **kw)
    for j in range(0, N_STEPS + 3, 3):  # a planner at a third of the sensor rate
        for i in range(j, j + 3):
            last = one.update(t[i], d[i])
            two.push(t[i], d[i])
        assert two.estimate() == last
    assert two.estimate() == two.estimate()  # asking twice changes nothing
