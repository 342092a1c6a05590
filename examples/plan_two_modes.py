"""The contingency MPC on a forecast with two modes: brace a little now for the likely dangerous one.

The ADS drives at 14 m/s in its lane. A ramp vehicle 8 m ahead (bumper to bumper) at 10 m/s has
two futures:

* mode 0 (70 %): it keeps to the acceleration lane for the next 10 s;
* mode 1 (30 %): it changes lane at 1 m/s and is in the ADS's lane within a second, about 4 m
  ahead: inside the ADS's safety distance D_S.

The mean of the two (its lateral offset moves at 0.3 m/s) enters the lane 3.3 s from now, 12 m
ahead of an ADS that kept its speed: for the single-forecast MPC no conflict, it cruises. The
contingency MPC plans a nominal branch (the mean, as the MPC) and a contingency branch (mode 1,
whose own state is AIA) that share the first input: the command brakes now, so that braking on
stays possible if the driver does go; the cost weighs the branches 0.7 / 0.3.

    python examples/plan_two_modes.py
"""

from __future__ import annotations

import numpy as np

from mpcmerge.planning import (
    ContingencyConfig,
    ContingencyMPCPlanner,
    MPCConfig,
    MPCPlanner,
    Observation,
    SurroundingVehicle,
    VehicleState,
)
from mpcmerge.planning.config import RealTimeConfig
from mpcmerge.prediction import Prediction

L = 4.6  # both vehicles' length [m]
T = 0.1 * np.arange(1, 101)  # the forecast's times: 10 s at 0.1 s


def main() -> None:
    ramp = SurroundingVehicle(
        7, VehicleState(s_m=8.0 + L, v_mps=10.0), d_m=-1.0, length_m=L, in_ego_lane=False
    )
    obs = Observation(t_s=0.0, ego=VehicleState(s_m=0.0, v_mps=14.0), others=(ramp,), ego_length_m=L)
    s = ramp.state.s_m + 10.0 * T
    stay = np.stack([s, np.full_like(T, -1.0), np.full_like(T, 10.0)], axis=1)  # (H, 3): s, d, v
    merge = np.stack([s, np.minimum(-1.0 + 1.0 * T, 1.75), np.full_like(T, 10.0)], axis=1)
    probs = np.array([0.7, 0.3])
    mean = probs[0] * stay + probs[1] * merge
    prediction = Prediction(
        t_s=T,
        s_m=mean[:, 0],
        d_m=mean[:, 1],
        v_mps=mean[:, 2],
        s_margin_m=np.zeros_like(T),
        d_margin_m=np.zeros_like(T),
        predictor="hand-made",
        modes=np.stack([stay, merge]),  # (K, H, 3)
        mode_probs=probs,
    )
    # wall_clock_guard=False: the 10 ms deadline by iteration budgets alone, so this prints the same
    # on a busy machine; the default MPCConfig() also stops a step on the wall clock (real time)
    unclocked = MPCConfig(realtime=RealTimeConfig(wall_clock_guard=False))
    single = MPCPlanner(unclocked).plan(obs, prediction)
    planner = ContingencyMPCPlanner(unclocked, ContingencyConfig(n_branches=2, p_min=0.1))
    branched = planner.plan(obs, prediction)
    print(f"single-forecast MPC: a = {single.accel_mps2:+.3f} m/s², state {single.state.value}")
    print(
        f"contingency MPC:     a = {branched.accel_mps2:+.3f} m/s², nominal state {branched.state.value}, "
        f"{branched.branches} branches, contingency states "
        f"{[s.value for s in branched.branch_states]}, binding branch {branched.binding_branch}"
    )
    lay = planner.branch_layout
    print(
        f"one QP: {lay.n_var} variables ({lay.n_branches} x {planner.layout.n_var}), {lay.n_con} rows "
        f"({lay.n_coupling} coupling the first jerk); solve {1e3 * branched.solve_time_s:.2f} ms"
    )


if __name__ == "__main__":
    main()
