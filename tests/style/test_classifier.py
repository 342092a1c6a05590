import numpy as np
import pytest
from sklearn.linear_model import LogisticRegression
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler

from mpcmerge.data.events import MergeEvent
from mpcmerge.exceptions import ConfigError, DataFormatError
from mpcmerge.style import StyleClassifier, k_matrix, truth_labels
from mpcmerge.style.features import step_times_s
from tests.style.test_synthetic_events import style_events


def data(n_steps=20, **kw):
    events = style_events(**kw)
    K = k_matrix(events, n_steps)
    y = truth_labels([e.features["population"] for e in events])
    return events, K, y


def test_k_matrix_rows_are_the_events_k_series():
    events, K, _ = data(15)
    assert K.shape == (24, 15)
    np.testing.assert_array_equal(K[3], events[3].k_series(15)[1])
    np.testing.assert_allclose(step_times_s(events, 15), 0.1 * np.arange(1, 16), atol=1e-9)


def test_each_step_is_scaler_plus_logistic_regression_on_the_first_i_ks():
    _, K, y = data()
    clf = StyleClassifier(C=0.5).fit(K, y)
    assert clf.n_steps_ == 20 and len(clf.pipelines_) == 20
    for i in (1, 7, 20):
        ref = make_pipeline(StandardScaler(), LogisticRegression(C=0.5, max_iter=1000)).fit(K[:, :i], y)
        np.testing.assert_allclose(clf.predict_proba_at(K, step=i), ref.predict_proba(K[:, :i]), rtol=1e-12)
        # extra columns beyond step i are ignored
        np.testing.assert_array_equal(clf.p_aggressive(K, step=i), clf.p_aggressive(K[:, :i], step=i))
    np.testing.assert_array_equal(clf.predict_proba(K), clf.predict_proba_at(K, 20))
    np.testing.assert_array_equal(clf.predict(K), clf.predict_at(K, 20))


def test_online_path_is_the_pipelines_folded():
    _, K, y = data()
    clf = StyleClassifier(C=0.5).fit(K, y)
    rng = np.random.default_rng(1)
    for k in (*K[:5], *(K[0] + rng.normal(0, 0.05, K.shape[1]) for _ in range(3))):
        for step in (1, 2, 9, 20):
            assert clf.p_aggressive_online(k, step) == pytest.approx(
                clf.p_aggressive(k, step=step)[0], abs=1e-12
            )
    # with the aggressive label first among the classes the log-odds flip sign
    names = np.where(y == y[0], "a", "b")
    flipped = StyleClassifier(aggressive_label="a").fit(K, names)
    assert flipped.p_aggressive_online(K[3], 5) == pytest.approx(
        flipped.p_aggressive(K[3], step=5)[0], abs=1e-12
    )
    refit = clf.fit(K[:, :10], y)  # a refit replaces the folded table
    assert refit.p_aggressive_online(K[2], 10) == pytest.approx(
        refit.p_aggressive(K[2], step=10)[0], abs=1e-12
    )


def test_separable_styles_are_classified_perfectly_once_k_separates_them():
    _, K, y = data()
    # by construction (lane changes of 3-4.5 s vs 5-7.5 s) K at 2 s after A separates the styles
    assert K[y == 1, 19].max() < K[y == 0, 19].min()
    clf = StyleClassifier().fit(K, y)
    np.testing.assert_array_equal(clf.predict_at(K, 20), y)
    _, K_new, y_new = data(seed=1)  # unseen events of the same styles
    assert np.mean(clf.predict_at(K_new, 20) == y_new) == 1.0


def test_string_labels_and_aggressive_label():
    _, K, y = data()
    names = np.where(y == 1, "aggressive", "normal")
    clf = StyleClassifier(aggressive_label="aggressive").fit(K, names)
    p = clf.p_aggressive(K, step=20)
    assert list(clf.classes_) == ["aggressive", "normal"]
    np.testing.assert_array_equal(p, clf.predict_proba_at(K, 20)[:, 0])
    with pytest.raises(ConfigError, match="aggressive_label=1 is not one of the training labels"):
        StyleClassifier().fit(K, names).p_aggressive(K)


def test_single_class_is_a_clear_error():
    _, K, y = data()
    with pytest.raises(DataFormatError, match=r"y has only one class \(\[1\]\)"):
        StyleClassifier().fit(K[y == 1], y[y == 1])


def test_nan_in_k_is_named():
    _, K, y = data()
    K = K.copy()
    K[4, 2] = np.nan
    with pytest.raises(DataFormatError, match=r"K contains NaN or inf .*event row 4, step 3"):
        StyleClassifier().fit(K, y)


def test_k_sequence_shorter_than_the_requested_step():
    _, K, y = data()
    clf = StyleClassifier().fit(K, y)
    with pytest.raises(DataFormatError, match=r"has 5 step\(s\), shorter than the requested step 6"):
        clf.p_aggressive(K[:, :5], step=6)
    with pytest.raises(ConfigError, match=r"step must be an integer in 1\.\.20"):
        clf.p_aggressive(K, step=21)
    with pytest.raises(DataFormatError, match=r"K-sequences have 20 step\(s\), shorter than max_steps=30"):
        StyleClassifier(max_steps=30).fit(K, y)


def test_k_matrix_rejects_events_that_end_too_soon():
    events = style_events()
    ev = events[0]
    i_a = int(np.searchsorted(ev.hdv["t_s"].to_numpy(), ev.t_a_s - 1e-9))
    short = MergeEvent(features=ev.features, hdv=ev.hdv.iloc[: i_a + 6], follower=None)
    n_left = len(short.k_series()[1])
    assert n_left == 5
    with pytest.raises(DataFormatError, match=rf"K-sequence of {n_left} step\(s\) after A, shorter than"):
        k_matrix([events[1], short], n_left + 1)


def test_bad_parameters():
    _, K, y = data()
    with pytest.raises(ConfigError, match="C must be a positive"):
        StyleClassifier(C=0.0).fit(K, y)
    with pytest.raises(ConfigError, match="dt_s must be a positive"):
        StyleClassifier(dt_s=-1.0).fit(K, y)
