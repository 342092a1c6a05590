"""One planning step in a scene: a leader, two merging vehicles and a follower, one QP.

The ADS drives at 14 m/s in its lane (d from 0 to 3.5 m). Around it:

* vehicle 3, a leader 36 m ahead (bumper to bumper) at 12 m/s in the ADS's lane;
* vehicle 7 in the acceleration lane 8 m ahead at 11 m/s, merging in about 2 s;
* vehicle 9 in the acceleration lane 25 m ahead at 10 m/s, merging in about 4 s;
* vehicle 5, 20 m behind in the ADS's lane at 15 m/s (the follower: no headway row);
* vehicle 4 in the lane to the left, keeping its lane (perceived, not planned against).

Each has its forecast; ``plan(observation, {id: prediction, ...})`` decides each vehicle's state,
takes the most severe for the scene, and bounds the one headway row by the lowest of the vehicles'
bounds at each step: the QP is the same whatever the number of vehicles.

    python examples/plan_scene.py
"""

from __future__ import annotations

import numpy as np

from mpcmerge.planning import (
    MPCConfig,
    MPCPlanner,
    Observation,
    RuleBasedPlanner,
    SurroundingVehicle,
    VehicleState,
)
from mpcmerge.planning.config import RealTimeConfig
from mpcmerge.prediction import Prediction

L = 4.6  # every vehicle's length [m]
T = 0.1 * np.arange(1, 101)  # the forecasts' times: 10 s at 0.1 s


def car(vid: int, gap_m: float, v_mps: float, d_m: float) -> SurroundingVehicle:
    """A vehicle ``gap_m`` bumper to bumper ahead of the ADS (negative: behind)."""
    s = gap_m + L if gap_m >= 0 else gap_m - L
    return SurroundingVehicle(
        vid, VehicleState(s_m=s, v_mps=v_mps), d_m=d_m, length_m=L, in_ego_lane=0.0 <= d_m < 3.5
    )


def forecast(vehicle: SurroundingVehicle, d_rate_mps: float) -> Prediction:
    """Constant speed; the lateral offset moves at ``d_rate_mps`` until the ADS's lane centre."""
    s, v, d = vehicle.state.s_m, vehicle.state.v_mps, vehicle.d_m
    d_hat = np.minimum(d + d_rate_mps * T, 1.75) if d_rate_mps > 0 else np.full_like(T, d)
    return Prediction(
        t_s=T,
        s_m=s + v * T,
        d_m=d_hat,
        v_mps=np.full_like(T, v),
        s_margin_m=0.05 * T,  # e.g. the predictor's error quantile per step
        d_margin_m=0.02 * T,
        predictor="hand-made",
    )


def main() -> None:
    leader, m7, m9 = car(3, 36.0, 12.0, 1.75), car(7, 8.0, 11.0, -1.75), car(9, 25.0, 10.0, -1.75)
    follower, left = car(5, -20.0, 15.0, 1.75), car(4, 5.0, 14.0, 5.25)
    scene = Observation(
        t_s=0.0,
        ego=VehicleState(s_m=0.0, v_mps=14.0),
        others=(leader, m7, m9, follower, left),
        ego_length_m=L,
        lane_left_boundary_d_m=3.5,
    )
    predictions = {
        3: forecast(leader, 0.0),
        7: forecast(m7, 0.9),
        9: forecast(m9, 0.45),
        4: forecast(left, 0.0),
    }  # the follower has none: it moves at constant speed
    # iteration budgets alone (the same output on a busy machine); MPCPlanner() also watches the
    # wall clock for its 10 ms deadline (real time)
    mpc = MPCPlanner(MPCConfig(realtime=RealTimeConfig(wall_clock_guard=False)))
    data = mpc.qp_data(scene, predictions)
    assert data.scene is not None
    print("roles:", {vid: role.value for vid, role in data.scene.roles.items()})
    result = mpc.plan(scene, predictions)
    states = {vid: s.value for vid, s in result.vehicle_states.items()}
    print(
        f"MPC: state {result.state.value} (decided by vehicle {result.critical_vehicle_id}), "
        f"each vehicle's {states}, command {result.accel_mps2:+.2f} m/s², status {result.status.value}"
    )
    ub = data.upper[mpc.layout.rows_headway]
    print("headway bound [m] at 1, 2.5, 4, 6 s:", ", ".join(f"{ub[k]:.1f}" for k in (9, 24, 39, 59)))
    rule = RuleBasedPlanner().plan(scene, predictions)
    print(
        f"rule: state {rule.state.value} (vehicle {rule.critical_vehicle_id}), v_ref {rule.v_ref_mps:.2f} m/s"
    )
    assert result.state == "aia"
    assert result.critical_vehicle_id == 7


if __name__ == "__main__":
    main()
