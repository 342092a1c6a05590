"""The MPC's sparse QP: its size, its constant matrices, and what one driving state changes.

``MPCPlanner`` builds ``P`` and ``A`` once; a step only changes the vectors ``q``, ``l``, ``u``
(``MPCPlanner.qp_data``). This prints the layout and, for an HDV 15 m ahead in the ADS's lane
(FOLLOW), the headway row's upper bound over the first steps against the same row in CRUISE.

    python examples/inspect_qp.py
"""

from __future__ import annotations

import numpy as np

from mpcmerge.planning import MPCConfig, MPCPlanner, Observation, SurroundingVehicle, VehicleState
from mpcmerge.planning.qp import BIG


def main() -> None:
    planner = MPCPlanner(MPCConfig(horizon_steps=50))
    lay = planner.layout
    print(f"N = {lay.n_steps} steps of {planner.config.dt_s} s: {lay.n_var} variables, {lay.n_con} rows")
    print(f"P: {planner.P.shape}, {planner.P.nnz} non-zeros (upper triangle)")
    print(f"A: {planner.A.shape}, {planner.A.nnz} non-zeros")
    print(f"jerk integrator A_d =\n{np.round(planner.a_d, 4)}")
    print(f"B_d = {np.round(planner.b_d[:, 0], 6)}")

    ego = VehicleState(s_m=0.0, v_mps=13.72)
    ahead = SurroundingVehicle(
        vehicle_id=1, state=VehicleState(s_m=19.55, v_mps=12.0), d_m=1.75, length_m=4.5, in_ego_lane=True
    )
    for label, others in (("FOLLOW", (ahead,)), ("CRUISE", ())):
        data = planner.qp_data(Observation(t_s=0.0, ego=ego, others=others), None)
        ub = data.upper[lay.rows_headway][:5]
        shown = ["BIG" if u >= BIG else f"{u:.2f}" for u in ub]
        print(f"{label} (state {data.situation.state.value}): headway row s_k + ∂ v_k - ε_k <= {shown} ...")
        planner.reset()


if __name__ == "__main__":
    main()
