"""Reactive followers of recorded traffic: replayed vehicles that react where their record cannot be kept.

A vehicle that its record would bring closer to the vehicle ahead than it came in the recording
reacts instead of replaying.

A non-reactive replay (nuPlan's "non-reactive agents") keeps every recorded vehicle on its record,
whatever the ADS does: an ADS that drives the human's route but brakes a little earlier for a
merger is run into by the human's follower, who kept a tight gap to a human who did not brake
then. With ``TrafficConfig.followers = "reactive"`` (the default of ``--traffic recorded``) every
vehicle in the ADS's lane follows its record **as long as its record keeps at least the gap it kept
in the recording** to the vehicle directly ahead of it there (the seat's own record standing where
the ADS is). From the first step at which it would come closer, it is driven instead, for the rest
of the episode, by the Intelligent Driver Model (Treiber, Hennecke and Helbing, 2000) with the
recorded gap as its desired gap::

    a = min(a_rec + (v_rec − v) / τ,  a_max [1 − (s*/s)^2]),
    s* = g_rec + max(0, v Δv / (2 √(a_max b))),

bounded below by ``−b_max`` (its speed stays ≥ 0): ``g_rec`` is the gap it kept at that time in the
recording to its recorded leader (the standard ``s_0 + v T`` where it had none), ``s`` and ``Δv``
its gap and approach speed to the vehicle now ahead of it (the ADS, or a follower that reacted
before it), ``a_rec`` and ``v_rec`` its recorded acceleration and speed (away from any leader it
drives its recorded speed profile). IDM's own free-road term is left out: the record is the desired
speed. The vehicles behind a reacting one are checked against it in turn, so a chain of followers
reacts. A reacting vehicle follows its recorded lateral motion while its body is in the ADS's lane;
once its record has taken it out of that lane it keeps the offset it had then and never enters
again: the lane changes of its record were made into gaps around its recorded position, which it
has left (replaying them, a follower tens of metres behind its record changed back into the
ADS's lane in front of it, into a queue it was not in; frozen half-way through its lane change,
one straddled the lane line and passed the braking ADS beside it, a phantom leader for the
vehicles ahead). It leaves the road when its record ends.

**Exactness for the human row.** In the ``human`` row the ADS stands exactly where the seat's record
does, so every vehicle's gap equals its recorded gap and nothing reacts: the row is the recording,
bit for bit, in both modes. A reacting vehicle's forecast is its recorded-history forecast shifted
by how far (and how much slower) it is than its record, at its kept offset
(:meth:`ReactiveFollowers.shift`).

The follower's limits default to SUMO's default passenger car (``accel`` 2.6, ``decel`` 4.5,
``emergencyDecel`` 9 m/s^2), the simulator that made the default data. IDM reacts at once (no
reaction time), so a reacting follower is an attentive driver.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np

from mpcmerge.exceptions import ConfigError
from mpcmerge.prediction.base import Prediction

__all__ = ["FOLLOWER_MODES", "FollowerParams", "ReactiveFollowers"]

FOLLOWER_MODES = ("reactive", "replay")
"""How recorded traffic's vehicles respond to the ADS: ``reactive`` (this module) or ``replay``
(every vehicle keeps its record: nuPlan's non-reactive agents)."""

GAP_TOLERANCE_M = 1e-6
"""A record that keeps its recorded gap to within this is kept [m]."""


@dataclass(frozen=True, kw_only=True)
class FollowerParams:
    """The reacting followers' IDM (module docstring)."""

    accel_mps2: float = 2.6
    """a_max: IDM's acceleration scale [m/s^2]."""
    decel_mps2: float = 4.5
    """b: IDM's comfortable deceleration (in its approach term) [m/s^2]."""
    max_decel_mps2: float = 9.0
    """b_max: the hardest braking a follower can do [m/s^2]."""
    recover_s: float = 2.0
    """τ: time to return to its recorded speed away from a leader [s]."""
    time_gap_s: float = 1.5
    """T of the desired gap of a vehicle that had no leader in the recording [s]."""
    min_gap_m: float = 2.0
    """s_0 of that desired gap [m]."""

    def __post_init__(self) -> None:
        for name in ("accel_mps2", "decel_mps2", "max_decel_mps2", "recover_s", "time_gap_s", "min_gap_m"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ConfigError(f"FollowerParams.{name} must be positive and finite, got {value!r}")


class Traffic(Protocol):
    """What the followers read of :class:`~mpcmerge.sim.traffic.Traffic` (which imports this module)."""

    @property
    def s_m(self) -> np.ndarray: ...
    @property
    def v_mps(self) -> np.ndarray: ...
    @property
    def d_m(self) -> np.ndarray: ...
    @property
    def length_m(self) -> np.ndarray: ...

    def widths(self, default_width_m: float) -> np.ndarray: ...

    def occupancy(self, s_m: np.ndarray, d_m: np.ndarray, default_width_m: float) -> np.ndarray: ...


Ego = tuple[float, float, float, float, float]
"""The ADS (or the seat's record) as ``(s, length, v, d, width)``; always in the lane (``s``
``NaN``: absent)."""


def _leader(
    i: int,
    s: np.ndarray,
    lane: np.ndarray,
    lengths: np.ndarray,
    v: np.ndarray,
    ego: Ego,
    d: np.ndarray,
    widths: np.ndarray,
) -> tuple[float, float]:
    """Gap from vehicle ``i``'s front to the rear of the nearest vehicle ahead in its path, and its speed.

    Its path: the ADS and the vehicles in the lane whose centre is ahead of its own and whose bodies
    overlap its body across the road (a vehicle beside it, its body reaching into the lane, is not
    its leader). ``(inf, nan)`` without one.
    """
    best, v_lead = math.inf, math.nan
    si, half = float(s[i]), 0.5 * float(lengths[i])
    di, wi = float(d[i]), 0.5 * float(widths[i])
    es, el, ev, ed, ew = ego
    if es > si and abs(ed - di) < wi + 0.5 * ew:
        best, v_lead = es - si - half - 0.5 * el, ev
    for j in np.flatnonzero(lane).tolist():
        sj = float(s[j])
        if j != i and sj > si and abs(float(d[j]) - di) < wi + 0.5 * float(widths[j]):
            g = sj - si - half - 0.5 * float(lengths[j])
            if g < best:
                best, v_lead = g, float(v[j])
    return best, v_lead


class ReactiveFollowers:
    """The reacting vehicles of one recorded-traffic episode (module docstring).

    ``traffic``'s ``s_m``, ``v_mps`` and ``d_m`` are the realised states: :meth:`step` overwrites
    column ``k`` of a vehicle that reacts, before the ADS perceives step ``k``. Give it a traffic
    whose arrays are its own (:func:`~mpcmerge.sim.closed_loop.run_episode` copies them).
    """

    def __init__(
        self,
        traffic: Traffic,
        *,
        seat_s_m: np.ndarray | None,
        seat_d_m: np.ndarray | None,
        ego_length_m: float,
        ego_width_m: float,
        dt_s: float,
        default_width_m: float,
        params: FollowerParams | None = None,
    ) -> None:
        self.traffic = traffic
        self.params = params or FollowerParams()
        self.dt = float(dt_s)
        self.s_rec = traffic.s_m.copy()
        self.v_rec = traffic.v_mps.copy()
        self.d_rec = traffic.d_m.copy()
        n, steps = self.s_rec.shape
        self.a_rec = np.zeros((n, steps))
        if steps > 1:
            with np.errstate(invalid="ignore"):
                self.a_rec[:, :-1] = np.nan_to_num(np.diff(self.v_rec, axis=1) / self.dt)
        self.seat_s = np.full(steps, np.nan) if seat_s_m is None else np.asarray(seat_s_m, dtype=float)
        if self.seat_s.shape != (steps,):
            raise ConfigError(f"ReactiveFollowers: the seat's record needs {steps} stations")
        self.seat_d = np.full(steps, np.nan) if seat_d_m is None else np.asarray(seat_d_m, dtype=float)
        if self.seat_d.shape != (steps,):
            raise ConfigError(f"ReactiveFollowers: the seat's record needs {steps} offsets")
        self.ego_length = float(ego_length_m)
        self.ego_width = float(ego_width_m)
        self.default_width = float(default_width_m)
        self.widths = traffic.widths(default_width_m)
        self.reacting = np.zeros(n, dtype=bool)
        self.first_step = np.full(n, -1)
        self.d_kept = np.full(n, np.nan)
        """The lateral offset a reacting vehicle keeps once out of the ADS's lane (``NaN``: in it) [m]."""
        self._ego_prev = (math.nan, math.nan, math.nan)
        self._recorded_lane: dict[int, np.ndarray] = {}

    def _lane(self, s: np.ndarray, k: int, recorded: bool = False) -> np.ndarray:
        d = (self.d_rec if recorded else self.traffic.d_m)[:, k]
        with np.errstate(invalid="ignore"):
            lane = self.traffic.occupancy(s, d, self.default_width)
            return np.asarray(lane, dtype=bool) & np.isfinite(s)

    def _lead(
        self, i: int, k: int, s: np.ndarray, lane: np.ndarray, v: np.ndarray, ego: Ego, recorded: bool = False
    ) -> tuple[float, float]:
        d = (self.d_rec if recorded else self.traffic.d_m)[:, k]
        return _leader(i, s, lane, self.traffic.length_m, v, ego, d, self.widths)

    def _accel(self, i: int, k: int, s: np.ndarray, v: np.ndarray, lane: np.ndarray, ego: Ego) -> float:
        """A reacting vehicle's acceleration at step ``k`` in the realised scene."""
        p = self.params
        a = float(self.a_rec[i, k]) + (float(self.v_rec[i, k]) - float(v[i])) / p.recover_s
        if lane[i]:
            gap, v_lead = self._lead(i, k, s, lane, v, ego)
            if math.isfinite(gap):
                g_rec = self._recorded_gap(i, k)
                vi = max(float(v[i]), 0.0)
                if not math.isfinite(g_rec):
                    g_rec = p.min_gap_m + vi * p.time_gap_s
                s_star = g_rec + max(0.0, vi * (vi - v_lead) / (2.0 * math.sqrt(p.accel_mps2 * p.decel_mps2)))
                a = min(a, p.accel_mps2 * (1.0 - (s_star / max(gap, 0.1)) ** 2))
        return max(a, -p.max_decel_mps2)

    def _recorded_gap(self, i: int, k: int) -> float:
        s = self.s_rec[:, k]
        lane = self._recorded_lane.get(k)
        if lane is None:
            lane = self._recorded_lane[k] = self._lane(s, k, recorded=True)
            self._recorded_lane.pop(k - 2, None)
        seat = (float(self.seat_s[k]), self.ego_length, math.nan, float(self.seat_d[k]), self.ego_width)
        return self._lead(i, k, s, lane, self.v_rec[:, k], seat, recorded=True)[0]

    def step(self, k: int, ego_s_m: float, ego_v_mps: float, ego_d_m: float) -> None:
        """Move the vehicles to step ``k``, the ADS being at ``(s, v, d)`` then (once per step, in order)."""
        ego_prev = self._ego_prev
        self._ego_prev = (float(ego_s_m), float(ego_v_mps), float(ego_d_m))
        if k == 0:
            return
        s_all, v_all = self.traffic.s_m, self.traffic.v_mps
        prev = k - 1
        s_p, v_p = s_all[:, prev], v_all[:, prev]
        lane_p = self._lane(s_p, prev)
        ego_p = (ego_prev[0], self.ego_length, ego_prev[1], ego_prev[2], self.ego_width)
        dt = self.dt

        def advance(i: int) -> None:
            if not (math.isfinite(self.s_rec[i, k]) and math.isfinite(s_p[i])):
                s_all[i, k] = v_all[i, k] = math.nan  # its record ends (or it has not arrived)
                return
            a = self._accel(i, prev, s_p, v_p, lane_p, ego_p)
            v_new = max(float(v_p[i]) + a * dt, 0.0)
            s_all[i, k] = float(s_p[i]) + 0.5 * (float(v_p[i]) + v_new) * dt
            v_all[i, k] = v_new
            if math.isfinite(self.d_kept[i]):
                self.traffic.d_m[i, k] = self.d_kept[i]

        for r in np.flatnonzero(self.reacting).tolist():
            advance(r)
        # the others keep their record unless it comes closer than the recorded gap: front to back
        lane_k = self._lane(s_all[:, k], k)
        self._keep_out(lane_k, k)
        ego_k = (float(ego_s_m), self.ego_length, float(ego_v_mps), float(ego_d_m), self.ego_width)
        candidates = np.flatnonzero(lane_k & ~self.reacting)
        for i in candidates[np.argsort(-s_all[candidates, k], kind="stable")].tolist():
            gap, _ = self._lead(i, k, s_all[:, k], lane_k, v_all[:, k], ego_k)
            if gap < self._recorded_gap(i, k) - GAP_TOLERANCE_M:
                self.reacting[i] = True
                self.first_step[i] = k
                advance(i)
                lane_k[i] = bool(self._lane(s_all[:, k], k)[i])
                self._keep_out(lane_k, k)

    def _keep_out(self, lane: np.ndarray, k: int) -> None:
        """A reacting vehicle that its record has taken out of the ADS's lane stays out (its offset now)."""
        newly = self.reacting & ~np.isfinite(self.d_kept) & ~lane & np.isfinite(self.traffic.s_m[:, k])
        self.d_kept[newly] = self.traffic.d_m[newly, k]

    def shift(self, i: int, k: int, prediction: Prediction, t_s: float) -> Prediction:
        """A reacting vehicle's forecast from its recorded history, moved to where it is at step ``k``."""
        if not self.reacting[i]:
            return prediction
        ds = float(self.traffic.s_m[i, k] - self.s_rec[i, k])
        dv = float(self.traffic.v_mps[i, k] - self.v_rec[i, k])
        if not (math.isfinite(ds) and math.isfinite(dv)):
            return prediction
        lead = ds + dv * (prediction.t_s - t_s)
        d = float(self.d_kept[i])
        out = math.isfinite(d)
        modes = None
        if prediction.modes is not None:
            modes = prediction.modes.copy()
            modes[:, :, 0] += lead[None, :]
            modes[:, :, 2] += dv
            if out:
                modes[:, :, 1] = d
        return replace(
            prediction,
            s_m=prediction.s_m + lead,
            d_m=np.full_like(prediction.d_m, d) if out else prediction.d_m,
            v_mps=prediction.v_mps + dv,
            modes=modes,
        )
