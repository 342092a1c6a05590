"""The ADS in a human driver's seat: which recorded vehicle it replaces, and that human's own drive.

In recorded traffic (``--traffic recorded``) the ADS takes the place of a real vehicle of the
recording, from that vehicle's recorded state, and the vehicle is removed from the replay; every
other vehicle replays its record. The seat's own recorded drive, scored by the same code, is the
paired baseline (the planner row ``human``), as nuPlan scores its ego against the logged expert.

Seats (:data:`SEATS`):

* ``follower`` (the default): the target-lane vehicle the merger cut in front of, the recorded
  follower at the merger's lane-change point (the event's ``follower_id``);
* ``leader``: the target-lane vehicle the merger merged behind (the event's ``leader_id``);
* ``paper``: no seat; the ADS is placed by the paper's two-body rule
  (:class:`~mpcmerge.sim.closed_loop.ScenarioConfig`: 13.72 m/s, 2 m behind the merger at its
  lane-change point had it kept that speed) among the replayed traffic, and the recorded follower is
  removed. No ``human`` row: nobody drove there.

An event whose seat vehicle does not exist (no recorded follower or leader), or whose record
overlaps the merge episode by less than :data:`MIN_SEAT_S`, has no episode in that seat
(:func:`seat_of` returns ``None``; the grids leave it out and count it).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from mpcmerge.data.events import MergeEvent
from mpcmerge.exceptions import ConfigError
from mpcmerge.planning.base import (
    DEFAULT_WIDTH_M,
    DrivingState,
    Observation,
    PlanResult,
    PlanStatus,
    Predictions,
)

__all__ = ["HUMAN", "MIN_SEAT_S", "SEATS", "RecordedDriver", "Seat", "seat_of"]

SEATS = ("follower", "leader", "paper")
"""Where the ADS sits in recorded traffic (module docstring)."""

HUMAN = "human"
"""The planner row of the seat's own recorded drive."""

MIN_SEAT_S = 3.0
"""A seat's record must overlap the merge episode by at least this long, and cover the merger's
lane-change point, for the seat to be taken [s]."""


@dataclass(frozen=True)
class Seat:
    """The vehicle the ADS replaces, over the times its record covers."""

    vehicle_id: int
    """The recorded vehicle."""
    kind: str
    """``follower`` or ``leader``."""
    track: pd.DataFrame = field(repr=False)
    """Its canonical rows (all of them), increasing time."""
    length_m: float
    """Its length (the ADS gets the same body) [m]."""
    width_m: float = DEFAULT_WIDTH_M
    """Its width [m] (:data:`~mpcmerge.planning.base.DEFAULT_WIDTH_M` where the data have none)."""

    def states(self, times: np.ndarray) -> np.ndarray:
        """Its recorded ``(s, v, a)`` at ``times``, ``(T, 3)`` (``v`` is the speed along the road)."""
        t = self.track["t_s"].to_numpy(dtype=float)
        return np.column_stack(
            [np.interp(times, t, self.track[c].to_numpy(dtype=float)) for c in ("s_m", "vs_mps", "a_mps2")]
        )

    def d_at(self, times: np.ndarray) -> np.ndarray:
        """Its recorded lateral offset ``d`` at ``times`` [m]."""
        t = self.track["t_s"].to_numpy(dtype=float)
        return np.interp(times, t, self.track["d_m"].to_numpy(dtype=float))

    @property
    def t_first_s(self) -> float:
        """Its first recorded time [s]."""
        return float(self.track["t_s"].iloc[0])

    @property
    def t_last_s(self) -> float:
        """Its last recorded time [s]."""
        return float(self.track["t_s"].iloc[-1])


def seat_of(event: MergeEvent, seat: str, tracks: dict[int, pd.DataFrame]) -> Seat | None:
    """The seat of an event's episode (``None``: no such vehicle, or ``seat="paper"``).

    Raises
    ------
    ConfigError
        For a seat that is not one of :data:`SEATS`.
    """
    if seat not in SEATS:
        raise ConfigError(f"unknown seat {seat!r}; expected one of {SEATS}")
    if seat == "paper":
        return None
    f = event.features
    vid = int(f["follower_id"] if seat == "follower" else f["leader_id"])
    track = tracks.get(vid)
    if vid < 0 or track is None or track.empty:
        return None
    t = track["t_s"].to_numpy(dtype=float)
    t_lcp = float(f["t_LCP_s"])
    if not (t[0] <= t_lcp <= t[-1]):
        return None
    width = float(track["width_m"].iloc[0]) if "width_m" in track else float("nan")
    return Seat(
        vehicle_id=vid,
        kind=seat,
        track=track,
        length_m=float(track["length_m"].iloc[0]),
        width_m=width if np.isfinite(width) and width > 0 else DEFAULT_WIDTH_M,
    )


class RecordedDriver:
    """The ``human`` row: the seat's recorded drive, replayed (no planning).

    :func:`~mpcmerge.sim.closed_loop.run_episode` sets the ADS's state from
    :attr:`recorded_states` at every step instead of integrating a command, so every metric of the
    row is the recorded human's, computed by the loop's own code; :meth:`plan` reports the recorded
    acceleration as its command.
    """

    name = HUMAN

    def __init__(self, states: np.ndarray, d_m: np.ndarray | None = None) -> None:
        states = np.asarray(states, dtype=float)
        if states.ndim != 2 or states.shape[1] != 3 or not np.isfinite(states).all():
            raise ConfigError("RecordedDriver: states must be a finite (T, 3) array of s, v, a")
        self.recorded_states = states
        """The recorded ``(s, v, a)`` at each control step of the episode, ``(T, 3)``."""
        self.recorded_d_m = None if d_m is None else np.asarray(d_m, dtype=float)
        """The recorded lateral offset at each step (``None``: the centre of the ADS's lane), where
        the loop puts the body for its contacts."""
        if self.recorded_d_m is not None and self.recorded_d_m.shape != (len(states),):
            raise ConfigError("RecordedDriver: d_m needs one offset per state")
        self._k = 0

    def reset(self) -> None:
        """Back to the episode's first step."""
        self._k = 0

    def plan(self, observation: Observation, prediction: Predictions) -> PlanResult:
        """The recorded acceleration of this step."""
        k = min(self._k, len(self.recorded_states) - 1)
        self._k += 1
        return PlanResult(
            accel_mps2=float(self.recorded_states[k, 2]),
            state=DrivingState.CRUISE,
            status=PlanStatus.OK,
            solve_time_s=0.0,
        )
