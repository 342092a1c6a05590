"""Forecasts at a lower rate than planning: ``RefreshingPredictor`` around the constant-velocity model.

A 10 Hz planner asks for a forecast every 0.1 s. The wrapper runs the model again for a vehicle
only every ``interval_s``, or at once when the vehicle leaves its forecast (here: it starts to
change lanes at t = 6 s); in between it re-bases the last forecast onto the new time grid.

    python examples/refresh_predictions.py
"""

from __future__ import annotations

import numpy as np

from mpcmerge.prediction import ConstantVelocityPredictor, RefreshingPredictor


def track(dt_s: float = 1 / 30) -> tuple[np.ndarray, np.ndarray]:
    """30 Hz states (s, d, vs, v) of a vehicle at 12 m/s that moves left at 1 m/s from t = 6 s."""
    t = np.arange(0.0, 9.0 + 1e-9, dt_s)
    d = np.where(t < 6.0, -1.75, -1.75 + 1.0 * (t - 6.0))
    return t, np.column_stack([100.0 + 12.0 * t, d, np.full_like(t, 12.0), np.full_like(t, 12.0)])


def main() -> None:
    t, x = track()
    wrapped = RefreshingPredictor(ConstantVelocityPredictor(), interval_s=1.0)
    for now in np.round(np.arange(4.0, 8.0 + 1e-9, 0.1), 1):
        n = int(np.searchsorted(t, now + 1e-9))  # what has been observed by now
        before = wrapped.stats.model_calls
        pred = wrapped.predict_arrays(t[:n], x[:n], 5.0, dt_s=0.1, vehicle_id=1)
        if wrapped.stats.model_calls > before:
            print(f"t={now:.1f} s: model ran; d in 2 s: {pred.at(now + 2.0)[1]:+.2f} m")
    s = wrapped.stats
    print(
        f"{s.calls} forecasts, the model ran {s.model_calls} times ({s.model_share:.0%}): "
        f"{s.first} first, {s.period} on the period, {s.error} because the vehicle left its forecast"
    )


if __name__ == "__main__":
    main()
