"""One planning step of the MPC and of the rule planner, on a hand-made observation.

The ADS cruises at 13.72 m/s in the target lane. A merging HDV is 12 m ahead in the acceleration
lane (its centre 1.2 m right of the lane boundary, d = 0) at 11 m/s; its forecast says it crosses
the boundary in about 2 s. With the forecast both planners avoid in advance (AIA); without it they
cruise until the HDV is in the lane, and then it is close enough for real-time avoidance (RTA).

    python examples/plan_one_step.py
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


def hdv(s_m: float, d_m: float) -> SurroundingVehicle:
    return SurroundingVehicle(
        vehicle_id=1,
        state=VehicleState(s_m=s_m, v_mps=11.0),
        d_m=d_m,
        length_m=4.5,
        in_ego_lane=d_m >= 0.0,
    )


def forecast(t_now: float, s_now: float, d_now: float, horizon_s: float = 10.0) -> Prediction:
    """Constant 11 m/s; the lateral position rises at 0.6 m/s until the target-lane centre."""
    t = t_now + 0.1 * np.arange(1, round(horizon_s / 0.1) + 1)
    tau = t - t_now
    zero = np.zeros_like(t)
    return Prediction(
        t_s=t,
        s_m=s_now + 11.0 * tau,
        d_m=np.minimum(d_now + 0.6 * tau, 1.75),
        v_mps=np.full_like(t, 11.0),
        s_margin_m=zero,
        d_margin_m=zero,
        predictor="hand-made",
    )


def main() -> None:
    ego = VehicleState(s_m=0.0, v_mps=13.72, a_mps2=0.0)
    before = Observation(t_s=0.0, ego=ego, others=(hdv(s_m=16.6, d_m=-1.2),))
    prediction = forecast(0.0, 16.6, -1.2)
    # the HDV has merged 2 s later, with the ADS having kept its speed
    after = Observation(t_s=2.0, ego=VehicleState(s_m=27.44, v_mps=13.72), others=(hdv(s_m=38.6, d_m=0.1),))

    # wall_clock_guard=False: the deadline by iteration budgets alone, the same output on any machine
    # (the default also stops a step on the wall clock, as on a vehicle)
    for planner in (
        MPCPlanner(MPCConfig(horizon_steps=100, realtime=RealTimeConfig(wall_clock_guard=False))),
        RuleBasedPlanner(),
    ):
        for label, obs, pred in (
            ("before the merge, with prediction", before, prediction),
            ("before the merge, no prediction  ", before, None),
            ("after the merge, no prediction   ", after, None),
        ):
            planner.reset()
            result = planner.plan(obs, pred)
            print(
                f"{planner.name:4s} {label}: state={result.state.value:6s} "
                f"a_cmd={result.accel_mps2:+.2f} m/s^2 status={result.status.value} "
                f"solve={result.solve_time_s * 1e3:.2f} ms"
            )
    print(
        "(the rule planner's RTA reference starts at the entry speed (eq. 18): it brakes from the next step)"
    )


if __name__ == "__main__":
    main()
