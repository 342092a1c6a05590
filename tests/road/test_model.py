"""The road model: lanes in the main road's frame, their queries and their checks."""

import math

import numpy as np
import pytest

from mpcmerge.exceptions import ConfigError
from mpcmerge.road import Lane, Road
from mpcmerge.types import LaneRole

W = 3.5


def straight(lane_id, right, role=LaneRole.MAINLINE, s0=0.0, s1=1000.0, merges_into=None):
    return Lane(lane_id, role, [s0, s1], [right, right], [right + W, right + W], 33.0, merges_into)


def merge_road():
    """Three main lanes (1 right … 3 left), a converging ramp lane 0 that ends at s = 500 into lane 1."""
    ramp = Lane(
        0,
        LaneRole.ACCELERATION,
        s_knots=[0.0, 300.0, 500.0],
        right_d=[-12.0, -W, -W],  # converges from 9 m right of its final place
        left_d=[-12.0 + W, 0.0, 0.0],
        speed_limit_mps=25.0,
        merges_into=1,
    )
    return Road((ramp, straight(1, 0.0), straight(2, W), straight(3, 2 * W)), source="test")


def test_lane_at_centre_and_ends():
    road = merge_road()
    assert road.lane_ids == [0, 1, 2, 3]
    assert road.lane_at(100.0, 1.0) == 1 and road.lane_at(100.0, 4.0) == 2
    assert road.lane_at(100.0, 0.0) == 1  # a boundary belongs to the lane on its left
    assert road.lane_at(400.0, -1.0) == 0 and road.lane_at(600.0, -1.0) is None  # the ramp ended
    assert road.lane_at(100.0, -30.0) is None
    assert road.centre_d(2, 10.0) == pytest.approx(1.5 * W)
    # the converging lane: its centre moves 7.25 m left over its first 300 m
    assert road.centre_d(0, 0.0) == pytest.approx(-12.0 + W / 2)
    assert road.centre_d(0, 300.0) == pytest.approx(-W / 2)
    assert road.end_s(0) == 500.0 and road.merge_point(0) == (500.0, 1) and road.merge_point(1) is None
    assert road.mergers_into(1) == [0] and road.mergers_into(2) == []


def test_a_body_in_the_lane_from_either_side():
    road = merge_road()
    # centre right of lane 1 (d = -0.4), body 1.8 m wide: reaches 0.5 m into it from the right
    assert road.overlap_m(1, 100.0, -0.4, 4.6, 1.8) == pytest.approx(0.5)
    assert road.overlaps(1, 100.0, -0.4, 4.6, 1.8)
    # centre left of lane 1 (d = 3.9), reaching 0.5 m in from the left
    assert road.overlaps(1, 100.0, W + 0.4, 4.6, 1.8)
    # a body on the line (0.05 m in) and one clear of it do not
    assert not road.overlaps(1, 100.0, -0.85, 4.6, 1.8)
    assert not road.overlaps(1, 100.0, -2.0, 4.6, 1.8)
    # a body before the lane's start or after its end: no overlap
    assert road.overlap_m(0, 700.0, -1.0, 4.6, 1.8) == -math.inf
    # the rear reaches back into the lane while the centre is past its end
    assert road.overlaps(0, 501.0, -1.0, 4.6, 1.8)


def test_the_road_round_trips_through_plain_values():
    road = merge_road()
    again = Road.from_dict(road.to_dict())
    assert again.to_dict() == road.to_dict() and again.source == "test"
    assert again.lane(0).role is LaneRole.ACCELERATION and again.lane(0).merges_into == 1
    np.testing.assert_array_equal(again.lane(0).right_d, road.lane(0).right_d)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"right_d": [0.0, 2.0], "left_d": [3.5, 1.5]}, r"lane 5: its boundaries cross: left_d\[1\]"),
        ({"s_knots": [100.0, 50.0]}, r"lane 5: s_knots must increase \(the lane ends before it starts\)"),
        ({"s_knots": [0.0, float("nan")]}, r"lane 5: s_knots\[1\] is not finite"),
        ({"left_d": [3.5, float("inf")]}, r"lane 5: left_d\[1\] is not finite"),
        ({"s_knots": [0.0]}, r"lane 5: s_knots needs at least two stations"),
        ({"right_d": [0.0, 0.0, 0.0]}, r"lane 5: right_d \(3\) and left_d \(2\)"),
        ({"role": "taxiway"}, r"lane 5: role 'taxiway' is not one of"),
        ({"speed_limit_mps": 0.0}, r"lane 5: speed_limit_mps must be positive"),
    ],
)
def test_a_bad_lane_is_named(kwargs, message):
    fields = {
        "lane_id": 5,
        "role": LaneRole.MAINLINE,
        "s_knots": [0.0, 100.0],
        "right_d": [0.0, 0.0],
        "left_d": [3.5, 3.5],
    } | kwargs
    with pytest.raises(ConfigError, match=message):
        Lane(**fields)


def test_a_bad_road_is_named():
    with pytest.raises(ConfigError, match=r"lane 0: merges_into=7 is not another lane"):
        Road((straight(0, -W, merges_into=7), straight(1, 0.0)))
    with pytest.raises(ConfigError, match=r"lane 1: merges_into=1 is not another lane"):
        Road((straight(1, 0.0, merges_into=1),))
    with pytest.raises(ConfigError, match=r"lane id 1 appears twice"):
        Road((straight(1, 0.0), straight(1, W)))
    with pytest.raises(ConfigError, match=r"at least one lane"):
        Road(())
    with pytest.raises(ConfigError, match=r"no lane 9"):
        merge_road().lane(9)
    with pytest.raises(ConfigError, match=r"not a stored road"):
        Road.from_dict({"lanes": []})
    with pytest.raises(ConfigError, match=r"lanes\[0\] has no 'left_d'"):
        Road.from_dict(
            {
                "format": "mpcmerge-road/1",
                "lanes": [{"lane_id": 1, "role": "mainline", "s_knots": [0, 1], "right_d": [0, 0]}],
            }
        )


def test_scalar_queries_give_numpys_bits():
    """Lane.bounds_at (the planners' scalar path) equals numpy.interp bit for bit, ends included."""
    rng = np.random.default_rng(0)
    for _ in range(50):
        knots = np.cumsum(rng.uniform(0.1, 50.0, 6))
        right = rng.uniform(-10.0, -3.0, 6)
        left = right + rng.uniform(1.0, 4.0, 6)
        lane = Lane(1, LaneRole.MAINLINE, knots, right, left)
        for s in np.r_[rng.uniform(knots[0] - 5.0, knots[-1] + 5.0, 40), knots]:
            expected = (float(np.interp(s, knots, right)), float(np.interp(s, knots, left)))
            assert lane.bounds_at(float(s)) == expected
