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

A lane change in progress is carried on: a vehicle whose offset from its lane's centre changes at
:attr:`LaneConstantVelocityPredictor.lane_change_mps` or more (over the last
:attr:`~LaneConstantVelocityPredictor.lateral_fit_s`) keeps that rate, relative to its lane, until
it reaches the centre of the next lane on that side, and stays there. Holding the offset of a
vehicle half-way into the ADS's lane from the next one hid its entry until its body was in the
lane, within D_S (recorded traffic, seed 42: four of the thirteen MPC + ``lane_cv`` episodes
above the human's maximum deceleration + 0.5 m/s², where CV braked at 2.5–4.6 m/s²). Drift of a
lane-keeping vehicle (a few cm/s in the main road's frame where lanes are not parallel) is far
below the rate, and a lane that converges moves its vehicles with it.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from mpcmerge.exceptions import ConfigError
from mpcmerge.prediction.base import Prediction
from mpcmerge.prediction.margins import MarginTable
from mpcmerge.prediction.models.kinematic import ConstantVelocityPredictor, slope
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
    lane_change_mps
        A rate of change of the offset from the lane's centre from which a lane change is in
        progress and carried on [m/s] (module docstring).
    lateral_fit_s
        History over which that rate is fitted (least squares) [s].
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
        lane_change_mps: float = 0.3,
        lateral_fit_s: float = 0.6,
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
        for label, value in (("lane_change_mps", lane_change_mps), ("lateral_fit_s", lateral_fit_s)):
            if not (np.isfinite(value) and value > 0):
                raise ConfigError(
                    f"LaneConstantVelocityPredictor: {label} must be positive and finite, got {value!r}"
                )
        super().__init__(
            lateral="hold",
            fit_s=max(lateral_fit_s, input_step_s),  # the window: the offset rate's history
            margins=margins,
            step_s=step_s,
            input_step_s=input_step_s,
            name=name,
        )
        self.road = road
        self.lane_change_s = float(lane_change_s)
        self.lane_change_mps = float(lane_change_mps)
        self.lateral_fit_s = float(lateral_fit_s)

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

    def _offset_rate(self, history: np.ndarray) -> float:
        """The rate of change of the offset from the lane's centre over :attr:`lateral_fit_s` [m/s].

        ``history``: a vehicle's window rows ``(s, d, …)``, oldest first; 0 with fewer than two
        rows on one lane.
        """
        rows = history[-(round(self.lateral_fit_s / self.input_step_s) + 1) :]
        lane = self._lane(float(rows[-1, 0]), float(rows[-1, 1]))
        if lane is None or len(rows) < 2:
            return 0.0
        offset = rows[:, 1] - lane.centre(rows[:, 0])
        return float(slope(offset[None, :], self.input_step_s)[0])

    def _next_lane(self, lane: Lane, s0: float, side: float) -> Lane | None:
        """The lane beside ``lane`` at ``s0`` on the side of ``side`` (> 0: left), if any."""
        width = float(lane.left(s0) - lane.right(s0))
        lane_id = self.road.lane_at(s0, float(lane.centre(s0)) + np.sign(side) * width)
        return None if lane_id is None or lane_id == lane.lane_id else self.road.lane(lane_id)

    def _lane_path(
        self, s0: float, d0: float, v0: float, s: np.ndarray, tau: np.ndarray, rate: float = 0.0
    ) -> np.ndarray:
        """Offsets at the stations ``s`` (times ``tau`` after now); ``rate``: :meth:`_offset_rate`."""
        lane = self._lane(s0, d0)
        if lane is None:
            return np.full_like(s, d0)
        own = lane.centre(s) + (d0 - float(lane.centre(s0)))
        if abs(rate) >= self.lane_change_mps:
            target = self._next_lane(lane, s0, rate)
            if target is not None:
                # carried on at its rate relative to its lane, then held on the next lane's centre
                goal = target.centre(s)
                path = own + rate * tau
                reached = np.maximum.accumulate(np.sign(rate) * (path - goal) >= 0.0)
                return np.where(reached, goal, path)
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
                float(last[i, 0]),
                float(last[i, 1]),
                float(last[i, 2]),
                out[i, :, 0],
                tau,
                self._offset_rate(states[i]),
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
