"""Safety, comfort and solver metrics of an episode (pure functions on arrays).

TTC follows the paper's eq. 24, with the gap measured bumper to bumper::

    TTC(t) = (X_HDV − X_ADS − L) / (V_ADS − V_HDV)   while V_ADS > V_HDV and the HDV is in the lane

and is ``inf`` otherwise (not closing, or no conflict). With several vehicles
(:func:`scene_safety`) the TTC of a step is the smallest over the vehicles ahead in the lane.
TET and TIT follow Minderhoud & Bovy (2001) with threshold TTC* (3 s): ``TET = Σ dt·1[0 ≤ TTC < TTC*]``,
``TIT = Σ dt·(TTC* − TTC)·1[0 ≤ TTC < TTC*]``. DRAC is the deceleration that would avoid the
collision, ``(V_ADS − V_HDV)² / (2 gap)`` while closing.
"""

from __future__ import annotations

from collections import Counter
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import ArrayLike

from mpcmerge.planning.base import PlanStatus

__all__ = [
    "HARD_BRAKING_MIN_S",
    "HARD_BRAKING_MPS2",
    "REAR_END_BRAKING_MPS2",
    "WARRANT_LOOKAHEAD_S",
    "WARRANT_TIME_GAP_S",
    "drac_mps2",
    "episode_metrics",
    "hard_braking",
    "overlapping",
    "rms_jerk_mps3",
    "scene_safety",
    "tet_s",
    "tit_s2",
    "ttc_s",
]

HARD_BRAKING_MPS2 = 3.0
"""A hard-braking episode: the ADS decelerates at least this much [m/s^2] ..."""
HARD_BRAKING_MIN_S = 0.3
"""... for at least this long [s] (:func:`hard_braking`)."""
WARRANT_LOOKAHEAD_S = 4.0
"""How far the ground truth is read after an episode starts for its warrant [s]."""
WARRANT_TIME_GAP_S = 1.5
"""A vehicle in the ADS's lane ahead within this time gap warrants the braking [s]."""


def overlapping(gap_m: ArrayLike, in_lane: ArrayLike, overlap_m: ArrayLike) -> np.ndarray:
    """Steps where the two vehicles overlap in one lane: ``−overlap_m < gap ≤ 0`` (a collision).

    ``overlap_m`` is the sum of the two lengths: a gap below ``−overlap_m`` means the HDV is
    wholly behind the ADS.
    """
    gap = np.asarray(gap_m, dtype=float)
    return np.asarray(in_lane, dtype=bool) & (gap <= 0) & (gap > -np.asarray(overlap_m, dtype=float))


def ttc_s(
    gap_m: ArrayLike,
    v_ego_mps: ArrayLike,
    v_lead_mps: ArrayLike,
    in_lane: ArrayLike,
    overlap_m: ArrayLike = np.inf,
) -> np.ndarray:
    """Time to collision per step [s] (eq. 24); ``inf`` where not closing or the HDV is not in the lane.

    An overlap in the lane (a collision, see :func:`overlapping`) gives TTC 0; an HDV wholly
    behind the ADS (gap ≤ −``overlap_m``) is not its leader and gives ``inf``.
    """
    gap = np.asarray(gap_m, dtype=float)
    closing = np.asarray(v_ego_mps, dtype=float) - np.asarray(v_lead_mps, dtype=float)
    lane = np.asarray(in_lane, dtype=bool) & (gap > -np.asarray(overlap_m, dtype=float))
    out = np.full(gap.shape, np.inf)
    conflict = lane & (closing > 0)
    with np.errstate(over="ignore"):  # a vanishing closing speed gives an infinite TTC
        out[conflict] = np.maximum(gap[conflict], 0.0) / closing[conflict]
    out[lane & (gap <= 0)] = 0.0
    return out


def tet_s(ttc: ArrayLike, dt_s: float, ttc_star_s: float = 3.0) -> float:
    """Time exposed to TTC below ``ttc_star_s`` [s]."""
    t = np.asarray(ttc, dtype=float)
    return float(dt_s * np.count_nonzero(t < ttc_star_s))


def tit_s2(ttc: ArrayLike, dt_s: float, ttc_star_s: float = 3.0) -> float:
    """Time-integrated TTC below ``ttc_star_s`` [s²]."""
    t = np.asarray(ttc, dtype=float)
    low = t < ttc_star_s
    return float(dt_s * np.sum(ttc_star_s - t[low]))


def drac_mps2(
    gap_m: ArrayLike,
    v_ego_mps: ArrayLike,
    v_lead_mps: ArrayLike,
    in_lane: ArrayLike,
    overlap_m: ArrayLike = np.inf,
) -> np.ndarray:
    """Deceleration rate to avoid a crash per step [m/s²].

    0 where not closing, not in the lane, or the HDV is wholly behind (gap ≤ −``overlap_m``).
    """
    gap = np.asarray(gap_m, dtype=float)
    closing = np.asarray(v_ego_mps, dtype=float) - np.asarray(v_lead_mps, dtype=float)
    lane = np.asarray(in_lane, dtype=bool) & (gap > -np.asarray(overlap_m, dtype=float))
    out = np.zeros(gap.shape)
    m = lane & (closing > 0)
    with np.errstate(over="ignore", under="ignore"):
        out[m] = closing[m] ** 2 / (2.0 * np.maximum(gap[m], 1e-3))
    return out


def rms_jerk_mps3(accel_mps2: ArrayLike, dt_s: float) -> float:
    """Root-mean-square jerk of an acceleration series [m/s³] (0 for fewer than two samples)."""
    a = np.asarray(accel_mps2, dtype=float)
    if len(a) < 2:
        return 0.0
    return float(np.sqrt(np.mean((np.diff(a) / dt_s) ** 2)))


def scene_safety(
    gap_m: np.ndarray,
    in_lane: np.ndarray,
    v_ego_mps: np.ndarray,
    v_other_mps: np.ndarray,
    overlap_m: np.ndarray,
    touching: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Per-step safety of the ADS among ``n`` vehicles over ``T`` steps.

    Parameters
    ----------
    gap_m
        ``(n, T)`` bumper-to-bumper gaps from the ADS's front to each vehicle's rear [m] (``NaN``
        where the vehicle is not on the road).
    in_lane
        ``(n, T)``: the vehicle's centre is in the ADS's lane.
    v_ego_mps
        ``(T,)`` the ADS's speed [m/s].
    v_other_mps
        ``(n, T)`` the vehicles' speeds [m/s].
    overlap_m
        ``(n,)`` each vehicle's length plus the ADS's [m].
    touching
        ``(n, T)``: the vehicle's body overlaps the ADS's laterally (their centres closer than half
        the sum of their widths). With it a contact is an overlap of the two bodies, whatever the
        lanes, and a vehicle in the lane beside the ADS (overlapping it along the road, not across)
        is not a vehicle ahead (no TTC 0 for it); without it (``None``), an overlap along the road
        of a vehicle in the ADS's lane is a contact (TTC 0).

    Returns
    -------
    dict
        Arrays of shape ``(T,)``: ``ttc_s`` (smallest TTC over the vehicles ahead in the lane,
        eq. 24), ``drac_mps2`` (largest DRAC), ``lead_gap_m`` (smallest gap to a vehicle ahead in
        the lane, ``inf`` if none), ``contact_at_fault`` / ``contact_not_at_fault`` (an overlap in
        the lane is going on, by who caused it; ``contact_rear_end``: the not-at-fault ones of a
        vehicle that came from behind), ``rear_gap_m`` and ``rear_ttc_s`` (the nearest
        vehicle wholly behind in the lane: gap from its front to the ADS's rear, and its TTC with
        the ADS), and the counts ``contacts_at_fault``, ``contacts_not_at_fault`` (shape ``()``).

    Notes
    -----
    A contact is a run of steps in which a vehicle overlaps the ADS in its lane
    (:func:`overlapping`). It is **at fault** (the ADS ran into it) when, at the step before it
    began, the vehicle was in the ADS's lane ahead of it with a positive gap: a leader, or a
    merging vehicle already ahead. Otherwise the other vehicle caused it: a follower running into
    the ADS, or a vehicle cutting in beside it (nuPlan counts the same way). A contact at the first
    step is at fault when the vehicle's centre is ahead of the ADS's.

    The vehicles *ahead* (TTC, DRAC, lead gap) are those in the lane not wholly behind the ADS
    (as for the merging HDV of the two-body replay, which may be beside it), except a follower
    while it touches the ADS's rear: a rear-end collision is not a conflict ahead.
    """
    present = np.isfinite(gap_m)
    gap = np.where(present, gap_m, -1e9)
    lane = np.asarray(in_lane, dtype=bool) & present
    v_other = np.where(present, v_other_mps, 0.0)
    v_ego = np.asarray(v_ego_mps, dtype=float)[None, :]
    over = np.asarray(overlap_m, dtype=float)[:, None]
    n, steps = gap.shape
    if n == 0:
        inf, no = np.full(steps, np.inf), np.zeros(steps, dtype=bool)
        zero = np.array(0)
        return {
            "ttc_s": inf,
            "drac_mps2": np.zeros(steps),
            "lead_gap_m": inf.copy(),
            "contact_at_fault": no,
            "contact_not_at_fault": no.copy(),
            "contact_rear_end": no.copy(),
            "rear_gap_m": inf.copy(),
            "rear_ttc_s": inf.copy(),
            "contacts_at_fault": zero,
            "contacts_not_at_fault": zero.copy(),
        }
    contact = overlapping(gap, lane if touching is None else np.asarray(touching, dtype=bool) & present, over)
    before = np.zeros_like(contact)
    before[:, 1:] = contact[:, :-1]
    starts = contact & ~before
    was_ahead = np.zeros_like(contact)
    was_ahead[:, 1:] = (lane & (gap > 0))[:, :-1]
    was_ahead[:, 0] = gap[:, 0] > -0.5 * over[:, 0]  # the centre ahead of the ADS's
    was_behind = np.zeros_like(contact)
    was_behind[:, 1:] = (lane & (gap <= -over))[:, :-1]
    at_fault = _runs(contact, starts, starts & was_ahead)
    rear_end = _runs(contact, starts, starts & was_behind)  # a follower ran into the ADS
    not_at_fault = contact & ~at_fault
    # vehicles ahead in the lane: not wholly behind the ADS, and not a follower touching its rear;
    # with the bodies known, one beside the ADS (overlapping along the road, not across it) is not ahead
    ahead = lane & (gap > -over) & ~rear_end
    if touching is not None:
        ahead &= (gap > 0) | np.asarray(touching, dtype=bool)
    ttc = np.where(ahead, ttc_s(gap, v_ego, v_other, lane, over), np.inf).min(axis=0)
    drac = np.where(ahead, drac_mps2(gap, v_ego, v_other, lane, over), 0.0).max(axis=0)
    lead_gap = np.where(ahead, gap, np.inf).min(axis=0)
    behind = lane & (gap <= -over)
    g_behind = np.where(behind, gap, -np.inf)
    j = np.argmax(g_behind, axis=0)
    cols = np.arange(steps)
    has = behind.any(axis=0)
    rear_gap = np.where(has, -g_behind[j, cols] - over[j, 0], np.inf)
    closing = v_other[j, cols] - v_ego[0]
    rear_ttc = np.full(steps, np.inf)
    m = has & (closing > 0)
    rear_ttc[m] = np.maximum(rear_gap[m], 0.0) / closing[m]
    return {
        "ttc_s": ttc,
        "drac_mps2": drac,
        "lead_gap_m": lead_gap,
        "contact_at_fault": at_fault.any(axis=0),
        "contact_not_at_fault": not_at_fault.any(axis=0),
        "rear_gap_m": rear_gap,
        "rear_ttc_s": rear_ttc,
        "contact_rear_end": rear_end.any(axis=0),
        "contacts_at_fault": np.array(int((starts & was_ahead).sum())),
        "contacts_not_at_fault": np.array(int((starts & ~was_ahead).sum())),
    }


def _runs(contact: np.ndarray, starts: np.ndarray, kind_start: np.ndarray) -> np.ndarray:
    """The steps of the contacts (runs of ``contact`` along axis 1) whose first step is in ``kind_start``."""
    out = np.zeros_like(contact)
    out[:, 0] = kind_start[:, 0]
    for k in range(1, contact.shape[1]):  # a contact keeps the kind of its first step
        out[:, k] = contact[:, k] & (kind_start[:, k] | (out[:, k - 1] & ~starts[:, k]))
    return out


def hard_braking(
    t_s: ArrayLike,
    accel_mps2: ArrayLike,
    v_ego_mps: ArrayLike,
    s_ego_m: ArrayLike,
    lead_gap_m: ArrayLike,
    trigger_id: ArrayLike,
    dt_s: float,
) -> list[tuple[float, int, bool]]:
    """The ADS's hard-braking episodes and whether each was warranted: ``(start, vehicle, warranted)``.

    An episode: the acceleration at or below ``−HARD_BRAKING_MPS2`` for at least
    :data:`HARD_BRAKING_MIN_S` without a break. It is **warranted** when, in the ground truth of
    the :data:`WARRANT_LOOKAHEAD_S` from its start, a vehicle's body is in the ADS's lane ahead of
    it within a :data:`WARRANT_TIME_GAP_S` time gap (``lead_gap ≤ 1.5 s · v``, the series'
    nearest vehicle ahead in the lane), or a collision would have followed without the braking:
    the ADS kept at its speed from the episode's start (``s_start + v_start (t − t_start)``) reaches
    that vehicle (``lead_gap − (s_kept − s) ≤ 0``). Every other episode is unwarranted. The
    vehicle is ``trigger_id`` at the start (the planner's critical vehicle; −1: none).
    """
    t = np.asarray(t_s, dtype=float)
    a = np.asarray(accel_mps2, dtype=float)
    v = np.asarray(v_ego_mps, dtype=float)
    s = np.asarray(s_ego_m, dtype=float)
    gap = np.asarray(lead_gap_m, dtype=float)
    ids = np.asarray(trigger_id)
    hard = a <= -HARD_BRAKING_MPS2
    edges = np.diff(np.r_[0, hard.astype(np.int8), 0])
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    out = []
    for k0, k1 in zip(starts.tolist(), ends.tolist(), strict=True):
        if (k1 - k0) * dt_s < HARD_BRAKING_MIN_S - 1e-9:
            continue
        window = (t >= t[k0]) & (t <= t[k0] + WARRANT_LOOKAHEAD_S + 1e-9)
        g = gap[window]
        ahead = np.isfinite(g)
        close = bool(np.any(g[ahead] <= WARRANT_TIME_GAP_S * v[window][ahead]))
        kept = s[k0] + v[k0] * (t[window] - t[k0])
        collides = bool(np.any(g[ahead] - (kept - s[window])[ahead] <= 0.0))
        out.append((float(t[k0]), int(ids[k0]) if len(ids) else -1, close or collides))
    return out


def episode_metrics(
    series: pd.DataFrame, dt_s: float, overlap_m: float, ttc_star_s: float = 3.0
) -> dict[str, Any]:
    """Safety, comfort, efficiency and solver metrics of one episode's series.

    The safety columns of :func:`run_episode` (``ttc_s``, ``drac_mps2``, ``lead_gap_m``, the
    contacts, the rear gap and TTC, ``n_seen``) are read where the series has them; a series
    without them (the HDV's columns only) is scored against the HDV alone, ``overlap_m`` being the
    sum of the two lengths (a collision is an overlap in the lane).
    """
    if "contact_at_fault" not in series:  # HDV columns only: score against the HDV alone
        series = series.assign(
            **_safety_columns(
                series["gap_m"].to_numpy(dtype=float)[None, :],
                series["in_lane"].to_numpy(dtype=bool)[None, :],
                series["v_ego_mps"].to_numpy(dtype=float),
                series["v_hdv_mps"].to_numpy(dtype=float)[None, :],
                np.array([overlap_m]),
            )
        )
    ttc = series["ttc_s"].to_numpy()
    lead_gap = series["lead_gap_m"].to_numpy(dtype=float)
    ahead = np.isfinite(lead_gap)  # a vehicle ahead in the lane (not wholly behind the ADS)
    finite = ttc[np.isfinite(ttc) & ahead]
    drac = series["drac_mps2"].to_numpy(dtype=float)
    at_fault = series["contact_at_fault"].to_numpy(dtype=bool)
    not_at_fault = series["contact_not_at_fault"].to_numpy(dtype=bool)
    rear_ttc = series["rear_ttc_s"].to_numpy(dtype=float)
    rear_gap = series["rear_gap_m"].to_numpy(dtype=float)
    a = series["a_ego_mps2"].to_numpy()
    rear_braking = _rear_ends_while_braking(series, dt_s)
    solve = series["solve_time_s"].to_numpy()
    counts = Counter(series["state"])
    seen = series["n_seen"].to_numpy() if "n_seen" in series else np.ones(len(series))
    trigger = series["critical_id"].to_numpy() if "critical_id" in series else np.full(len(series), -1)
    braking = hard_braking(
        series["t_s"].to_numpy(),
        a,
        series["v_ego_mps"].to_numpy(dtype=float),
        series["s_ego_m"].to_numpy(dtype=float),
        lead_gap,
        trigger,
        dt_s,
    )
    unwarranted = [(t, vid) for t, vid, ok in braking if not ok]
    return {
        "collision": bool(np.any(at_fault | not_at_fault)),
        "collision_at_fault": bool(np.any(at_fault)),
        "collision_not_at_fault": bool(np.any(not_at_fault)),
        "collision_rear_end": bool(series["contact_rear_end"].any())
        if "contact_rear_end" in series
        else False,
        "collision_rear_end_braking": rear_braking > 0,
        "rear_ends_while_braking": rear_braking,
        "contacts_at_fault": int(series.attrs.get("contacts_at_fault", int(np.any(at_fault)))),
        "contacts_not_at_fault": int(series.attrs.get("contacts_not_at_fault", int(np.any(not_at_fault)))),
        "fallbacks": int(np.sum(series["status"].to_numpy() == PlanStatus.FALLBACK.value)),
        "escalated_steps": int(series["escalated"].sum()) if "escalated" in series else 0,
        "rear_limited_steps": int(series["rear_limited"].sum()) if "rear_limited" in series else 0,
        "branched_steps": int((series["branches"] > 1).sum()) if "branches" in series else 0,
        "binding_steps": int((series["binding_branch"] > 0).sum()) if "binding_branch" in series else 0,
        "min_ttc_s": float(ttc.min()) if len(ttc) else float("inf"),
        "mean_finite_ttc_s": float(finite.mean()) if len(finite) else float("inf"),
        "tet_s": tet_s(ttc, dt_s, ttc_star_s),
        "tit_s2": tit_s2(ttc, dt_s, ttc_star_s),
        "max_drac_mps2": float(drac.max()) if len(drac) else 0.0,
        "min_gap_in_lane_m": float(lead_gap[ahead].min()) if ahead.any() else float("inf"),
        "min_rear_ttc_s": float(rear_ttc.min()) if len(rear_ttc) else float("inf"),
        "min_rear_gap_m": float(rear_gap.min()) if len(rear_gap) else float("inf"),
        "n_vehicles_seen": int(series.attrs.get("n_vehicles_seen", int(seen.max(initial=0)))),
        "followers_reacted": int(series.attrs.get("n_followers_reacted", 0)),
        "mean_vehicles_perceived": float(np.mean(seen)) if len(seen) else 0.0,
        "max_decel_mps2": float(max(0.0, -a.min())),
        "rms_jerk_mps3": rms_jerk_mps3(a, dt_s),
        "hard_braking": len(braking),
        "unwarranted_hard_braking": len(unwarranted),
        "unwarranted_hard_braking_at": ";".join(f"{t:.2f}@{vid}" for t, vid in unwarranted),
        "mean_speed_mps": float(series["v_ego_mps"].mean()),
        "distance_m": float(series["s_ego_m"].iloc[-1] - series["s_ego_m"].iloc[0]),
        "time_in_state_s": {k: round(v * dt_s, 3) for k, v in sorted(counts.items())},
        "solve_ms_median": float(np.median(solve) * 1e3),
        "solve_ms_p99": float(np.percentile(solve, 99) * 1e3),
    }


REAR_END_BRAKING_MPS2 = 1.0
"""A rear-end collision counts as *while braking* when the ADS decelerated harder than this within
the second before it [m/s²]: the ones its braking may have provoked (the others hit an ADS that
kept or gained speed: a replayed follower that does not see it)."""


def _rear_ends_while_braking(series: pd.DataFrame, dt_s: float) -> int:
    """Rear-end contacts that began within a second of the ADS braking harder than 1 m/s²."""
    if "contact_rear_end" not in series:
        return 0
    rear = series["contact_rear_end"].to_numpy(dtype=bool)
    starts = np.flatnonzero(rear & ~np.r_[False, rear[:-1]])
    a = series["a_ego_mps2"].to_numpy(dtype=float)
    back = max(1, round(1.0 / dt_s))
    return int(sum(a[max(0, k - back) : k + 1].min() < -REAR_END_BRAKING_MPS2 for k in starts))


def _safety_columns(
    gap: np.ndarray, in_lane: np.ndarray, v_ego: np.ndarray, v_other: np.ndarray, overlap: np.ndarray
) -> dict[str, np.ndarray]:
    """The per-step safety columns of the series (:func:`~mpcmerge.sim.metrics.scene_safety`)."""
    out = scene_safety(gap, in_lane, v_ego, v_other, overlap)
    return {k: v for k, v in out.items() if v.ndim == 1}
