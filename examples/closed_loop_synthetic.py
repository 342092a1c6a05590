"""A closed loop behind a synthetic merge: rule planner and MPC, without and with prediction.

A self-contained synthetic on-ramp: one HDV drives at a constant 11 m/s in the acceleration lane
(centre d = -1.75 m) and changes into the target lane (centre d = +1.75 m; the boundary is d = 0)
along a minimum-jerk lateral profile that starts at t = 40 s and lasts 4 s. The canonical track
table is validated, the merge event (points A, LCP, B) is extracted, and an ADS cruising at
13.72 m/s is placed so that it would be 2 m behind the HDV at its LCP: the HDV cuts into the
ADS's safety zone. Four closed loops follow (rule / MPC x no prediction / oracle).

    python examples/closed_loop_synthetic.py
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from mpcmerge.data.events import EventConfig, iter_events
from mpcmerge.data.schema import validate_tracks
from mpcmerge.planning import MPCConfig, MPCPlanner, RuleBasedPlanner
from mpcmerge.planning.config import RealTimeConfig
from mpcmerge.prediction import OraclePredictor
from mpcmerge.sim import ScenarioConfig, make_scenario, run_episode

LANE_W_M = 3.5


def merging_hdv(dt_s: float = 0.1, duration_s: float = 70.0, t_lc_s: float = 40.0, lcd_s: float = 4.0):
    """Canonical rows of one HDV merging at constant speed along a minimum-jerk lateral move."""
    t = dt_s * np.arange(round(duration_s / dt_s) + 1)
    x = np.clip((t - t_lc_s) / lcd_s, 0.0, 1.0)
    d = -LANE_W_M / 2 + LANE_W_M * (10 * x**3 - 15 * x**4 + 6 * x**5)
    v = 11.0
    in_target = d >= 0.0
    return pd.DataFrame(
        {
            "vehicle_id": 1,
            "t_s": t,
            "s_m": 100.0 + v * t,
            "d_m": d,
            "v_mps": v,
            "vs_mps": v,
            "vd_mps": np.gradient(d, t),
            "a_mps2": 0.0,
            "lane": np.where(in_target, 1, 0),
            "lane_role": np.where(in_target, "mainline", "acceleration"),
            "length_m": 4.5,
            "width_m": 1.8,
            "population": "normal",
        }
    )


def main() -> None:
    tracks = validate_tracks(merging_hdv())
    (event,) = list(iter_events(tracks, EventConfig(boundary_d_m=0.0)))
    f = event.features
    times = ", ".join(f"{k}={f[f't_{k}_s']:.2f} s" for k in ("A", "LCP", "B"))
    print(f"event: {times}, LCD={f['LCD_s']:.2f} s")
    hdv = tracks[tracks["vehicle_id"] == 1].reset_index(drop=True)
    scenario = make_scenario(event, hdv, ScenarioConfig(merge_gap_m=2.0, lead_time_s=20.0))
    oracle = OraclePredictor(tracks)  # the recorded future: the upper bound of prediction
    print(f"episode {scenario.t0_s:.1f}-{scenario.t1_s:.1f} s, ADS starts at {scenario.ego0.v_mps} m/s")
    for planner, predictor in (
        (RuleBasedPlanner(), None),
        (RuleBasedPlanner(), oracle),
        # iteration budgets alone, as the closed loops' planners (mpcmerge.planning.make_planner):
        # the same episode on a busy machine; MPCConfig's default also watches the wall clock
        (MPCPlanner(MPCConfig(horizon_steps=100, realtime=RealTimeConfig(wall_clock_guard=False))), None),
        (MPCPlanner(MPCConfig(horizon_steps=100, realtime=RealTimeConfig(wall_clock_guard=False))), oracle),
    ):
        ep = run_episode(scenario, planner, predictor)
        m = ep.metrics
        states = ", ".join(f"{k} {v:.1f} s" for k, v in m["time_in_state_s"].items())
        print(
            f"{ep.planner:4s} + {ep.predictor:6s}: collision={m['collision']!s:5s} "
            f"min gap {m['min_gap_in_lane_m']:5.2f} m, TET {m['tet_s']:.2f} s, "
            f"max decel {m['max_decel_mps2']:.2f} m/s^2, fallbacks {m['fallbacks']}; {states}"
        )


if __name__ == "__main__":
    main()
