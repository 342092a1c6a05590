"""The one kinematic model of the decisions outside the QP (planning.model.jerk_limited_path)."""

import numpy as np
import pytest

from mpcmerge.planning.model import jerk_limited_path
from mpcmerge.planning.params import StrategyParams
from mpcmerge.planning.situation import can_yield
from tests.planning.test_mpc import obs_with_hdv

T = 0.1 * np.arange(1, 101)


def test_braking_ramps_at_the_jerk_limit_then_holds_and_stops():
    s, v = jerk_limited_path(T, 15.0, 0.0, -6.0, -15.0, 2.5)
    # the deceleration reaches 6 m/s² after 0.4 s; the speed lost by then is 6·0.4/2 = 1.2 m/s
    # (the trapezoid rule on 0.1 s steps is exact for a piecewise linear acceleration)
    assert v[3] == pytest.approx(15.0 - 1.2, abs=1e-9)
    # then constant deceleration down to a stop, where it stays
    t_stop = 0.4 + (15.0 - 1.2) / 6.0
    assert np.all(v[t_stop + 0.1 < T] == 0.0) and np.all(np.diff(v) <= 1e-12)
    # its stopping distance exceeds the constant-deceleration one by about v·(ramp)/2
    assert s[-1] == pytest.approx(15.0**2 / 12.0 + 15.0 * 0.2, abs=0.1)


def test_accelerating_keeps_below_the_cap():
    _, v = jerk_limited_path(T, 10.0, -1.0, 2.0, -15.0, 2.5, v_cap=13.0)
    assert v.max() == pytest.approx(13.0) and v[0] < 10.0  # it first sheds its braking
    assert np.all(np.diff(v) >= -0.11)


def test_can_yield_counts_the_onset_of_braking():
    # 15 m/s, a merger predicted 18.0 m ahead (its rear) in 2 s: constant 6 m/s² from now would
    # stop in 18.75 m, but the 0.4 s onset adds ~3 m: the ADS cannot get behind it; going first
    # (2 m/s² up to v_C = 13.72 m/s: no acceleration at 15 m/s) puts it behind only if it is slow
    p = StrategyParams()
    obs = obs_with_hdv(gap=10.0, v_ego=15.0, v_hdv=2.0, in_lane=False)
    hdv = obs.hdv
    # its centre where its rear is 12 m ahead of the ADS's front at t = 2 s
    s_hdv = obs.ego.s_m + 0.5 * (hdv.length_m + obs.ego_length_m) + 12.0
    braked = 15.0 * 0.4 - 0.5 * 6.0 * 0.4**2 / 3  # the onset, then constant deceleration
    v1 = 15.0 - 1.2
    braked += v1 * 1.6 - 0.5 * 6.0 * 1.6**2
    assert braked > 12.0  # even at a_d the ADS is not behind it by then
    assert not can_yield(obs, hdv, s_hdv, 2.0, p)  # and going first puts it behind (15 m/s · 2 s)
    # 40 m ahead then: the ADS can stop behind it
    assert can_yield(obs, hdv, s_hdv + 28.0, 2.0, p)
