"""The predictor protocol with the constant-velocity baseline, and a predictor of your own.

A history is the canonical rows of one vehicle up to now (``HISTORY_COLUMNS``); a predictor returns a
``Prediction`` on a fixed grid of future times. Anything with ``name`` and ``predict`` satisfies the
``Predictor`` protocol and can be handed to the planner or the closed loop.

    python examples/predict_constant_velocity.py
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from mpcmerge.prediction import (
    HISTORY_COLUMNS,
    ConstantAccelerationPredictor,
    ConstantVelocityPredictor,
    Prediction,
    Predictor,
)


def history(t_now: float = 5.0, dt_s: float = 1 / 30) -> pd.DataFrame:
    """5 s of a vehicle braking at 0.5 m/s^2 (12 m/s now), drifting left at 0.1 m/s (30 Hz rows)."""
    t = np.arange(0.0, t_now + 1e-9, dt_s)
    v = 14.5 - 0.5 * t
    return pd.DataFrame(
        {
            "vehicle_id": 7,
            "t_s": t,
            "s_m": 14.5 * t - 0.25 * t**2,
            "d_m": -1.75 + 0.1 * t,
            "v_mps": v,
            "vs_mps": v,
            "vd_mps": np.full_like(t, 0.1),
        }
    )


class HoldLane:
    """A predictor of our own: constant longitudinal speed, lateral position held."""

    name = "hold_lane"

    def predict(
        self, history: pd.DataFrame, horizon_s: float, *, dt_s: float = 0.1, p_aggressive: float | None = None
    ) -> Prediction:
        last = history.iloc[-1]
        tau = dt_s * np.arange(1, round(horizon_s / dt_s) + 1)
        zero = np.zeros_like(tau)
        return Prediction(
            t_s=last["t_s"] + tau,
            s_m=last["s_m"] + last["vs_mps"] * tau,
            d_m=np.full_like(tau, last["d_m"]),
            v_mps=np.full_like(tau, last["v_mps"]),
            s_margin_m=zero,
            d_margin_m=zero,
            predictor=self.name,
        )


def main() -> None:
    hist = history()
    print(f"history: {len(hist)} rows, columns needed {list(HISTORY_COLUMNS)}")
    now = hist.iloc[-1]
    for predictor in (ConstantVelocityPredictor(), ConstantAccelerationPredictor(), HoldLane()):
        assert isinstance(predictor, Predictor)  # the runtime-checkable protocol
        pred = predictor.predict(hist, 5.0, dt_s=0.1)
        s, d, v = pred.at(now["t_s"] + np.array([1.0, 3.0, 5.0]))
        print(
            f"{pred.predictor:9s} {len(pred.t_s)} steps to t={pred.t_s[-1]:.1f} s; at +1/+3/+5 s: "
            f"s={np.round(s - now['s_m'], 1)} m ahead, d={np.round(d, 2)} m, v={np.round(v, 2)} m/s"
        )


if __name__ == "__main__":
    main()
