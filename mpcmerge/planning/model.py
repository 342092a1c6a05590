"""Longitudinal vehicle models, discretised exactly with python-control."""

from __future__ import annotations

import numpy as np

from mpcmerge.exceptions import ConfigError

__all__ = ["actuator_lag_model", "jerk_integrator", "jerk_limited_path"]


def _c2d(a: np.ndarray, b: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    import control

    if not np.isfinite(dt_s) or dt_s <= 0:
        raise ConfigError(f"dt_s must be a positive finite number, got {dt_s!r}")
    sys = control.ss(a, b, np.eye(a.shape[0]), np.zeros((a.shape[0], b.shape[1])))
    d = control.c2d(sys, dt_s, method="zoh")
    return np.asarray(d.A, dtype=float), np.asarray(d.B, dtype=float)


def jerk_integrator(dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold discretisation of the triple integrator ``(s, v, a)`` driven by jerk.

    Returns
    -------
    A, B
        ``x_{k+1} = A x_k + B j_k`` with ``x = (s, v, a)``; shapes (3, 3) and (3, 1). Exactly
        ``A = [[1, dt, dt²/2], [0, 1, dt], [0, 0, 1]]``, ``B = [dt³/6, dt²/2, dt]ᵀ``.
    """
    a = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 0.0]])
    b = np.array([[0.0], [0.0], [1.0]])
    return _c2d(a, b, dt_s)


def actuator_lag_model(dt_s: float, lag_s: float) -> tuple[np.ndarray, np.ndarray]:
    """ZOH discretisation of ``(s, v, a)`` with a first-order actuator: ``ȧ = (a_cmd − a)/lag``.

    Parameters
    ----------
    dt_s
        Step [s].
    lag_s
        Actuator time constant [s]; ``0`` means the acceleration follows the command at once.

    Returns
    -------
    A, B
        ``x_{k+1} = A x_k + B a_cmd``; shapes (3, 3) and (3, 1).
    """
    if lag_s < 0 or not np.isfinite(lag_s):
        raise ConfigError(f"lag_s must be >= 0, got {lag_s!r}")
    if lag_s == 0:
        # acceleration jumps to the command; position and speed integrate it over the step
        a_mat = np.array([[1.0, dt_s, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 0.0]])
        b_mat = np.array([[0.5 * dt_s**2], [dt_s], [1.0]])
        return a_mat, b_mat
    a = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0 / lag_s]])
    b = np.array([[0.0], [0.0], [1.0 / lag_s]])
    return _c2d(a, b, dt_s)


def jerk_limited_path(
    t_s: np.ndarray,
    v0: float,
    a0: float,
    a_target: float,
    j_lo: float,
    j_hi: float,
    v_cap: float = float("inf"),
) -> tuple[np.ndarray, np.ndarray]:
    """Stations (from now) and speeds at the times ``t_s`` of the jerk-limited triple integrator.

    The one kinematic model of the decisions taken outside the QP (braking as needed, escalation,
    the fallback, whether the ADS can yield or go first), the QP's own: the acceleration moves from
    ``a0`` to ``a_target`` at the jerk limits (falling at ``j_lo < 0``, rising at ``j_hi > 0``), the
    speed stays within ``[0, v_cap]`` (a braking vehicle that stops stays stopped); positions by the
    trapezoid rule on ``t_s``.

    Parameters
    ----------
    t_s
        Times after now, ascending and positive [s] (the horizon's steps).
    v0, a0
        Speed [m/s] and acceleration [m/s²] now.
    a_target
        The acceleration held once reached [m/s²].
    j_lo, j_hi
        The jerk limits [m/s³], ``j_lo < 0 < j_hi``.
    v_cap
        The speed the path does not exceed [m/s].
    """
    t = np.concatenate([[0.0], np.asarray(t_s, dtype=float)])
    a = np.maximum(np.minimum(a_target, a0 + j_hi * t), a0 + j_lo * t)
    dt = np.diff(t)
    v = np.maximum(v0 + np.concatenate([[0.0], np.cumsum(0.5 * (a[1:] + a[:-1]) * dt)]), 0.0)
    if a0 <= 0.0 and a_target <= 0.0:
        v = np.minimum.accumulate(v)  # once stopped, it stays
    if np.isfinite(v_cap):
        v = np.minimum(v, max(v_cap, v0))
    s = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * dt)])
    return s[1:], v[1:]
