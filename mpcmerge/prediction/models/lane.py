"""Lane-aware constant velocity (``lane_cv``): constant speed along the vehicle's own lane.

Plain constant velocity (``cv``) extrapolates the lateral speed in the main road's frame. A vehicle
on a ramp that converges onto the main road moves laterally in that frame because its lane does,
and ``cv`` carries that drift into the next lane; lanes that are not exactly parallel give a
lane-keeping neighbour a few centimetres per second of drift that reach the next lane within a
10 s horizon. ``lane_cv`` moves a vehicle at its current longitudinal speed and keeps its offset
from its lane's centre, wherever the lane goes. A vehicle in a lane that ends and merges into
another (:attr:`~mpcmerge.road.Lane.merges_into`) must leave it by the lane's end: its forecast
changes lane over the last :attr:`LaneConstantVelocityPredictor.lane_change_s` before it reaches
the end (a minimum-jerk blend onto the target lane's centre), so the forecast enters the target
lane by the latest time the road allows; ``Prediction.extra["latest_entry_t_s"]`` holds that time
(``inf`` for a lane that does not end, or a vehicle that does not reach the end).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from mpcmerge.exceptions import ConfigError
from mpcmerge.prediction.base import Prediction
from mpcmerge.prediction.margins import MarginTable
from mpcmerge.prediction.models.kinematic import ConstantVelocityPredictor
from mpcmerge.road import Lane, Road

__all__ = ["LaneConstantVelocityPredictor"]


def _blend(w: np.ndarray) -> np.ndarray:
    """The minimum-jerk profile 10w³ − 15w⁴ + 6w⁵ of ``w`` clipped to [0, 1]."""
    w = np.clip(w, 0.0, 1.0)
    return w**3 * (10.0 - 15.0 * w + 6.0 * w**2)


class LaneConstantVelocityPredictor(ConstantVelocityPredictor):
    """Constant speed along the vehicle's lane, its offset from the lane centre held (module docstring).

    Parameters
    ----------
    road
        The site's road (:class:`~mpcmerge.road.Road`).
    lane_change_s
        How long the forecast's lane change out of an ending lane takes [s] (it ends at the
        lane's end).
    margins, step_s, input_step_s
        As :class:`~mpcmerge.prediction.models.kinematic.ConstantVelocityPredictor`.
    name
        Report name.

    A vehicle whose centre is on no lane of the road keeps its lateral offset (``cv_hold_d``).
    """

    def __init__(
        self,
        road: Road,
        *,
        lane_change_s: float = 4.0,
        margins: MarginTable | None = None,
        step_s: float = 0.1,
        input_step_s: float = 0.2,
        name: str = "lane_cv",
    ) -> None:
        if not isinstance(road, Road):
            raise ConfigError(
                f"LaneConstantVelocityPredictor: road must be a Road, got {type(road).__name__}"
            )
        if not (np.isfinite(lane_change_s) and lane_change_s > 0):
            raise ConfigError(
                "LaneConstantVelocityPredictor: lane_change_s must be positive and finite, got "
                f"{lane_change_s!r}"
            )
        super().__init__(
            lateral="hold",
            fit_s=input_step_s,
            margins=margins,
            step_s=step_s,
            input_step_s=input_step_s,
            name=name,
        )
        self.road = road
        self.lane_change_s = float(lane_change_s)

    def _lane(self, s0: float, d0: float) -> Lane | None:
        """The lane a vehicle's centre is in (``None``: off the road)."""
        lane_id = self.road.lane_at(s0, d0)
        return None if lane_id is None else self.road.lane(lane_id)

    @staticmethod
    def _latest_entry_s(lane: Lane | None, s0: float, v0: float) -> float:
        """Time until a vehicle at ``s0`` moving at ``v0`` reaches the end of its lane [s].

        ``inf`` off the road, in a lane that does not merge into another, or standing.
        """
        if lane is None or lane.merges_into is None or v0 <= 0.0:
            return float("inf")
        return max(lane.end_s - s0, 0.0) / v0

    def _lane_path(self, s0: float, d0: float, v0: float, s: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """Offsets at the stations ``s`` (times ``tau`` after now)."""
        lane = self._lane(s0, d0)
        if lane is None:
            return np.full_like(s, d0)
        own = lane.centre(s) + (d0 - float(lane.centre(s0)))
        t_end = self._latest_entry_s(lane, s0, v0)
        if not np.isfinite(t_end):
            return own
        assert lane.merges_into is not None
        t_start = max(t_end - self.lane_change_s, 0.0)
        w = _blend((tau - t_start) / max(t_end - t_start, 1e-6))
        target = self.road.lane(lane.merges_into).centre(s)
        return (1.0 - w) * own + w * target

    def predict_states(self, states: np.ndarray, p_aggressive: np.ndarray | None, n_steps: int) -> np.ndarray:
        """Constant speed along each vehicle's lane, shape ``(N, n_steps, 4)``."""
        out = super().predict_states(states, p_aggressive, n_steps)  # s at constant speed, d held
        tau = self.step_s * np.arange(1, n_steps + 1)
        last = states[:, -1, :]
        for i in range(len(last)):
            out[i, :, 1] = self._lane_path(
                float(last[i, 0]), float(last[i, 1]), float(last[i, 2]), out[i, :, 0], tau
            )
        return out

    def _predict_arrays(
        self,
        arrays: Sequence[tuple[np.ndarray, np.ndarray]],
        horizon_s: float,
        dt_s: float,
        p_aggressive: Sequence[float | None] | None,
    ) -> list[Prediction]:
        preds = super()._predict_arrays(arrays, horizon_s, dt_s, p_aggressive)
        for (t, x), pred in zip(arrays, preds, strict=True):
            s0, v0 = float(x[-1, 0]), float(x[-1, 2])
            t_end = self._latest_entry_s(self._lane(s0, float(x[-1, 1])), s0, v0)
            pred.extra["latest_entry_t_s"] = np.array([float(t[-1]) + t_end])
        return preds
