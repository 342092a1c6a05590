"""Reactive followers: a replayed vehicle that its record would bring closer than it came reacts."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pandas as pd
import pytest

from mpcmerge.data.dataset import load_dataset
from mpcmerge.exceptions import ConfigError
from mpcmerge.prediction.base import Prediction
from mpcmerge.sim.evaluate import build_tasks, run_task
from mpcmerge.sim.followers import FollowerParams, ReactiveFollowers, _leader
from mpcmerge.sim.traffic import Traffic, TrafficConfig
from tests.sim.test_traffic import data_dir  # noqa: F401  (the fixture)

DT = 0.1
L = 4.5
W = 1.8


def _queue(steps: int = 80, gap: float = 3.0, v: float = 10.0) -> tuple[Traffic, np.ndarray]:
    """The seat drives at ``v``; its follower (0) ``gap`` m behind at ``v``; one more (1) behind that."""
    t = DT * np.arange(steps)
    seat = 100.0 + v * t
    s = np.stack([seat - L - gap, seat - 2 * (L + gap)])
    traffic = Traffic(
        ids=np.array([7, 8]),
        length_m=np.full(2, L),
        s_m=s,
        v_mps=np.full((2, steps), v),
        d_m=np.full((2, steps), 1.75),
        series={},
        right_d_m=0.0,
        left_d_m=3.5,
        recorded=True,
        width_m=np.full(2, W),
        followers="reactive",
        seat_s_m=seat,
        seat_d_m=np.full(steps, 1.75),
    )
    return traffic, seat


def _drive(traffic: Traffic, ego_s: np.ndarray, ego_v: np.ndarray) -> ReactiveFollowers:
    own = replace(traffic, s_m=traffic.s_m.copy(), v_mps=traffic.v_mps.copy(), d_m=traffic.d_m.copy())
    f = ReactiveFollowers(
        own,
        seat_s_m=traffic.seat_s_m,
        seat_d_m=traffic.seat_d_m,
        ego_length_m=L,
        ego_width_m=W,
        dt_s=DT,
        default_width_m=W,
    )
    for k in range(len(ego_s)):
        f.step(k, float(ego_s[k]), float(ego_v[k]), 1.75)
    return f


def _braking_ads(seat: np.ndarray, v: float, decel: float, from_k: int) -> tuple[np.ndarray, np.ndarray]:
    ego_s, ego_v = seat.copy(), np.full(len(seat), v)
    for k in range(from_k + 1, len(seat)):
        ego_v[k] = max(ego_v[k - 1] - decel * DT, 0.0)
        ego_s[k] = ego_s[k - 1] + 0.5 * (ego_v[k - 1] + ego_v[k]) * DT
    return ego_s, ego_v


def test_an_ads_where_the_seat_was_moves_nobody():
    traffic, seat = _queue()
    f = _drive(traffic, seat, np.full(len(seat), 10.0))
    assert not f.reacting.any()
    np.testing.assert_array_equal(f.traffic.s_m, traffic.s_m)  # bit for bit: the record
    # an ADS ahead of the seat's record (faster) leaves the followers their records too
    f = _drive(traffic, seat + np.linspace(0.0, 5.0, len(seat)), np.full(len(seat), 10.0))
    assert not f.reacting.any()


def test_a_braking_ads_makes_the_queue_react_and_nobody_runs_into_it():
    traffic, seat = _queue(steps=100)
    ego_s, ego_v = _braking_ads(seat, 10.0, 4.0, from_k=10)
    f = _drive(traffic, ego_s, ego_v)
    assert f.reacting.all()  # the follower, then the one behind it (a chain)
    assert f.first_step[0] == 11 and f.first_step[1] > f.first_step[0]
    s, v = f.traffic.s_m, f.traffic.v_mps
    gap_ads = ego_s - s[0] - L
    gap_next = s[0] - s[1] - L
    assert gap_ads.min() > 0.0 and gap_next.min() > 0.0
    accel = np.diff(v, axis=1) / DT
    assert accel.min() >= -FollowerParams().max_decel_mps2 - 1e-9
    assert v.min() >= 0.0
    # the replay: the recorded follower drives on into the stopped ADS
    assert (ego_s - traffic.s_m[0] - L).min() < 0.0


def test_a_reacting_follower_returns_to_its_recorded_speed_when_the_ads_pulls_away():
    traffic, seat = _queue(steps=200, gap=3.0)
    ego_s, ego_v = _braking_ads(seat, 10.0, 3.0, from_k=5)
    ego_v[25:] = ego_v[24]  # it brakes for 2 s, then holds 4 m/s ...
    for k in range(25, 200):
        ego_v[k] = min(ego_v[k - 1] + 2.0 * DT, 14.0)  # ... and speeds off
        ego_s[k] = ego_s[k - 1] + 0.5 * (ego_v[k - 1] + ego_v[k]) * DT
    f = _drive(traffic, ego_s, ego_v)
    assert f.reacting[0]
    assert f.traffic.v_mps[0, -1] == pytest.approx(10.0, abs=0.05)
    assert f.traffic.s_m[0, -1] < traffic.s_m[0, -1]  # it stays behind its record (lost ground)


def test_a_vehicle_beside_is_no_leader():
    s = np.array([0.0, 3.0])
    lane = np.array([True, True])
    lengths, widths, v = np.full(2, L), np.full(2, W), np.full(2, 10.0)
    no_ego = (math.nan, L, math.nan, 0.0, W)
    # straight ahead, overlapping along the road: a (negative) gap
    gap, _ = _leader(0, s, lane, lengths, v, no_ego, np.array([1.7, 1.7]), widths)
    assert gap == pytest.approx(3.0 - L)
    # beside, its body reaching into the lane: not in the path
    gap, _ = _leader(0, s, lane, lengths, v, no_ego, np.array([1.7, 1.7 + 1.9]), widths)
    assert gap == math.inf


def test_errors_and_the_forecast_shift():
    with pytest.raises(ConfigError, match=r"TrafficConfig\.followers must be one of"):
        TrafficConfig(followers="polite")
    with pytest.raises(ConfigError, match=r"FollowerParams\.max_decel_mps2 must be positive"):
        FollowerParams(max_decel_mps2=0.0)
    traffic, seat = _queue(steps=10)
    with pytest.raises(ConfigError, match="needs 10 stations"):
        ReactiveFollowers(
            traffic,
            seat_s_m=seat[:5],
            seat_d_m=None,
            ego_length_m=L,
            ego_width_m=W,
            dt_s=DT,
            default_width_m=W,
        )
    ego_s, ego_v = _braking_ads(seat, 10.0, 6.0, from_k=2)
    f = _drive(traffic, ego_s, ego_v)
    assert f.reacting[0]
    k = 9
    t = np.array([1.0, 2.0]) + k * DT
    pred = Prediction(
        t_s=t,
        s_m=np.array([50.0, 60.0]),
        d_m=np.zeros(2),
        v_mps=np.full(2, 10.0),
        s_margin_m=np.zeros(2),
        d_margin_m=np.zeros(2),
        predictor="cv",
    )
    moved = f.shift(0, k, pred, k * DT)
    ds = f.traffic.s_m[0, k] - traffic.s_m[0, k]
    dv = f.traffic.v_mps[0, k] - traffic.v_mps[0, k]
    assert ds < 0 and dv < 0
    np.testing.assert_allclose(moved.s_m, pred.s_m + ds + dv * np.array([1.0, 2.0]))
    np.testing.assert_allclose(moved.v_mps, pred.v_mps + dv)
    assert _drive(traffic, seat, np.full(len(seat), 10.0)).shift(0, k, pred, k * DT) is pred


def _series(data_dir, planner: str, followers: str) -> tuple[dict, pd.DataFrame]:  # noqa: F811
    ds = load_dataset(data_dir)
    (task,) = build_tasks(
        ds,
        [planner],
        ["cv" if planner != "human" else "none"],
        traffic="recorded",
        keep_series=True,
        traffic_config=TrafficConfig(followers=followers),
    )
    row, episode = run_task(task)
    assert episode is not None
    return row, episode.series


def test_the_human_row_is_the_same_with_reactive_followers(data_dir):  # noqa: F811
    row_r, reactive = _series(data_dir, "human", "reactive")
    row_p, replay = _series(data_dir, "human", "replay")
    pd.testing.assert_frame_equal(reactive, replay)
    assert row_r["followers_reacted"] == 0
    assert {k: v for k, v in row_r.items() if "ms" not in k} == {
        k: v for k, v in row_p.items() if "ms" not in k
    }


def test_a_reacting_vehicle_leaves_the_lane_as_recorded_and_never_enters_it_again():
    """Its record's lane changes were made into gaps around its recorded position, which it left:
    once out of the ADS's lane it keeps its offset (no re-entry in front of the ADS)."""
    traffic, seat = _queue(steps=100)
    d = traffic.d_m.copy()
    d[0, 30:60] = np.linspace(1.75, 5.25, 30)  # the record changes to the next lane ...
    d[0, 60:80] = 5.25
    d[0, 80:] = np.linspace(5.25, 1.75, 20)  # ... and back
    traffic = replace(traffic, d_m=d)
    ego_s, ego_v = _braking_ads(seat, 10.0, 4.0, from_k=10)
    f = _drive(traffic, ego_s, ego_v)
    assert f.reacting[0] and f.first_step[0] < 30
    out = f.traffic.d_m[0]
    np.testing.assert_array_equal(out[:30], d[0, :30])  # in the lane: its recorded offsets
    k_out = int(np.argmax(out >= 3.5))  # (no road: in the lane is the centre in [0, 3.5))
    assert 30 < k_out < 60 and np.all(out[k_out:] == out[k_out])  # out of the lane, it stays out
    np.testing.assert_array_equal(out[:k_out], d[0, :k_out])
    assert f.d_rec[0, -1] == pytest.approx(1.75)  # the recorded scene keeps the record
