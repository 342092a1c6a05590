import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from mpcmerge.sim.metrics import drac_mps2, overlapping, rms_jerk_mps3, scene_safety, tet_s, tit_s2, ttc_s


def test_ttc_hand_computed():
    gap = np.array([20.0, 20.0, 10.0, 5.0, -1.0, 8.0])
    v_ego = np.array([15.0, 10.0, 14.0, 15.0, 15.0, 20.0])
    v_hdv = np.array([10.0, 12.0, 12.0, 10.0, 10.0, 10.0])
    lane = np.array([True, True, True, True, True, False])
    ttc = ttc_s(gap, v_ego, v_hdv, lane)
    np.testing.assert_allclose(ttc, [4.0, np.inf, 5.0, 1.0, 0.0, np.inf])


def test_tet_tit_hand_computed():
    ttc = np.array([np.inf, 4.0, 2.5, 1.0, 2.0, np.inf])
    assert tet_s(ttc, 0.1, 3.0) == pytest.approx(0.3)
    assert tit_s2(ttc, 0.1, 3.0) == pytest.approx(0.1 * ((3 - 2.5) + (3 - 1.0) + (3 - 2.0)))


def test_drac_and_jerk():
    np.testing.assert_allclose(
        drac_mps2(np.array([10.0]), np.array([15.0]), np.array([10.0]), np.array([True])), [25 / 20]
    )
    assert rms_jerk_mps3(np.array([0.0, 1.0, 0.0, 1.0]), 0.5) == pytest.approx(2.0)


@given(
    st.lists(
        st.tuples(st.floats(-5, 200), st.floats(0, 40), st.floats(0, 40), st.booleans()),
        min_size=1,
        max_size=50,
    )
)
def test_metric_invariants(rows):
    gap, ve, vh, lane = (np.array(c) for c in zip(*rows, strict=True))
    ttc = ttc_s(gap, ve, vh, lane)
    assert np.all(ttc >= 0)
    assert np.all(np.isinf(ttc[~lane]))
    assert 0.0 <= tet_s(ttc, 0.1) <= 0.1 * len(ttc) + 1e-12
    assert tit_s2(ttc, 0.1) <= 3.0 * tet_s(ttc, 0.1) + 1e-9
    assert np.all(drac_mps2(gap, ve, vh, lane) >= 0)


def test_hdv_wholly_behind_is_no_conflict():
    # lengths 4.6 + 4.5: a gap of -10 m means the HDV's front is behind the ADS's rear
    gap = np.array([-10.0, -5.0, 0.0])
    lane = np.array([True, True, True])
    ttc = ttc_s(gap, np.array([15.0] * 3), np.array([10.0] * 3), lane, overlap_m=9.1)
    np.testing.assert_allclose(ttc, [np.inf, 0.0, 0.0])
    np.testing.assert_array_equal(overlapping(gap, lane, 9.1), [False, True, True])
    assert drac_mps2(gap, np.array([15.0] * 3), np.array([10.0] * 3), lane, overlap_m=9.1)[0] == 0.0


def test_hard_braking_is_warranted_by_a_close_leader_or_a_collision_without_it():
    from mpcmerge.sim.metrics import hard_braking

    dt = 0.1
    t = dt * np.arange(150)
    v = np.full(150, 20.0)
    s = 20.0 * t
    a = np.zeros(150)
    a[10:15] = -4.0  # 0.5 s at 4 m/s^2: an episode
    a[50:52] = -5.0  # 0.2 s: too short to be one
    a[70:80] = -3.5
    ids = np.full(150, -1)
    ids[10], ids[70] = 7, 9
    nothing = np.full(150, np.inf)
    eps = hard_braking(t, a, v, s, nothing, ids, dt)
    assert [(round(x, 2), vid, ok) for x, vid, ok in eps] == [(1.0, 7, False), (7.0, 9, False)]
    # a leader 25 m ahead at 20 m/s in the window: within 1.5 s (30 m): warranted
    close = nothing.copy()
    close[12:20] = 25.0
    assert [ok for *_, ok in hard_braking(t, a, v, s, close, ids, dt)] == [True, False]
    # a leader 31 m ahead (just beyond 1.5 s) all along, because the ADS brakes at 5 m/s^2: had it
    # kept its speed it would have reached the leader within 4 s (31 - 2.5 tau^2 <= 0 at 3.5 s)
    tau = np.clip(t - t[70], 0.0, None)
    s_braking = s - 2.5 * tau**2
    far = nothing.copy()
    far[70:] = 31.0
    assert [ok for *_, ok in hard_braking(t, a, v, s_braking, far, ids, dt)] == [False, True]
    assert [ok for *_, ok in hard_braking(t, a, v, s, far, ids, dt)] == [False, False]  # no braking gain


def test_with_the_bodies_known_a_vehicle_beside_is_no_contact_and_not_ahead():
    """Recorded traffic gives scene_safety the lateral overlap of the bodies: a vehicle whose body is
    in the ADS's lane beside it (overlapping along the road, not across) neither touches the ADS nor
    is a vehicle ahead; the same vehicle touching it is a contact (TTC 0)."""
    gap = np.array([[5.0, 1.0, -2.0, -2.0, 3.0]])
    in_lane = np.ones((1, 5), dtype=bool)
    v_ego, v_other = np.full(5, 20.0), np.full((1, 5), 15.0)
    over = np.array([9.0])
    beside = np.array([[False, False, False, False, False]])
    out = scene_safety(gap, in_lane, v_ego, v_other, over, beside)
    assert not out["contact_at_fault"].any() and not out["contact_not_at_fault"].any()
    assert np.isinf(out["ttc_s"][2:4]).all() and np.isinf(out["lead_gap_m"][2:4]).all()
    assert out["ttc_s"][1] == pytest.approx(1.0 / 5.0)
    touching = np.array([[False, False, True, True, False]])
    out = scene_safety(gap, in_lane, v_ego, v_other, over, touching)
    assert out["contact_at_fault"][2:4].all() and (out["ttc_s"][2:4] == 0.0).all()
    legacy = scene_safety(gap, in_lane, v_ego, v_other, over)  # the two-body rule: in the lane is enough
    assert legacy["contact_at_fault"][2:4].all()
