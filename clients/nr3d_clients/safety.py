"""The bridge's safety arithmetic as pure functions (numpy only): the watchdog and the command limiter.

:class:`nr3d_clients.bridge.Bridge` owns the state (last command, hold point, target and its stamp) and calls
these once per tick; keeping them pure makes the rules easy to read and to reason about:

- watchdog: the newest accepted target older than ``watchdog_hold_s`` -> hold; nothing fed the watchdog
  (target or start) for ``watchdog_disable_s`` -> disable;
- limiter: clamp the target into the joint range, then move the command toward it by at most
  ``min(max_step, max_velocity * dt)`` per joint, with the matching velocity feed-forward ``step / dt``;
- torque bound: move the command so the torque the motor will apply at the measured position and speed,
  ``kp (p_des - p) + kd (v_des - v)``, never exceeds ``max_torque``, however far a blocked arm lags; a fast
  joint braking toward an end of its range is the exception: its command stops at the end, braking harder.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from nr3d_clients.arm_config import SafetyConfig

WatchdogAction = Literal["track", "hold", "disable"]


def watchdog_action(
    now: float, fed_s: float, target_stamp_s: float | None, cfg: SafetyConfig
) -> WatchdogAction:
    """What the arm may do now. ``fed_s``: when the watchdog was last fed; ``target_stamp_s``: None if no target."""
    if now - fed_s > cfg.watchdog_disable_s:
        return "disable"
    if target_stamp_s is None or now - target_stamp_s > cfg.watchdog_hold_s:
        return "hold"
    return "track"


@dataclass(frozen=True)
class LimitedCommand:
    """One tick's command after the limits: positions and velocity feed-forward, both (n_joints,)."""

    p_des: np.ndarray
    v_des: np.ndarray
    range_clamped: bool  # the target lay outside the joint range
    rate_limit: Literal["step", "velocity"] | None  # which rate limit bound this tick, if any


def limit_command(
    target: np.ndarray,
    last_cmd: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    dt: float,
    cfg: SafetyConfig,
) -> LimitedCommand:
    """Clamp ``target`` into [lower, upper] and rate-limit the move from ``last_cmd`` (all (n_joints,), rad)."""
    goal = np.clip(target, lower, upper)  # (n_joints,)
    dt = max(float(dt), 0.0)  # a clock that went backwards moves nothing
    v_lim = cfg.max_velocity * dt
    lim = min(cfg.max_step, v_lim)
    delta = goal - last_cmd
    bound = None
    if np.any(np.abs(delta) > lim):
        bound = "step" if cfg.max_step <= v_lim else "velocity"
    step = np.clip(delta, -lim, lim)
    v_des = step / dt if dt > 0 else np.zeros_like(step)
    return LimitedCommand(
        p_des=last_cmd + step,
        v_des=np.clip(v_des, -cfg.max_velocity, cfg.max_velocity),
        range_clamped=bool(np.any(goal != target)),
        rate_limit=bound,
    )


@dataclass(frozen=True)
class BoundedCommand:
    """A command after the torque bound: positions (velocity feed-forward unchanged), and which joints it moved."""

    p_des: np.ndarray
    bound: np.ndarray  # (n_joints,) bool


def bound_torque(
    p_des: np.ndarray,
    v_des: np.ndarray,
    measured_p: np.ndarray,
    measured_v: np.ndarray,
    kp: np.ndarray,
    kd: np.ndarray,
    max_torque: np.ndarray,
    lower: np.ndarray | None = None,
    upper: np.ndarray | None = None,
) -> BoundedCommand:
    """Move ``p_des`` so that the torque the motor will apply, ``kp (p_des - p) + kd (v_des - v)`` at the
    measured ``p`` and ``v``, stays within ``±max_torque`` (all (n_joints,)).

    A joint within the bound keeps its command; one beyond it gets exactly ``±max_torque``, in the direction it
    was pushed, with its velocity feed-forward kept (a moving joint is driven as hard as a saturated motor
    would drive it, no harder). Joints never measured (NaN) keep their command.

    With the joint range ``[lower, upper]``, the bound never carries a command past it ahead of a moving joint.
    A fast joint braking toward an end of its range has a damping term that alone asks for more than
    ``max_torque``: meeting the bound then moves ``p_des`` ahead of the joint, in the direction it moves, and
    can put it beyond that end, where the motor pushes the joint once it has slowed. There the command stops
    at the range's end instead (if it was inside the range): the motor brakes harder than ``max_torque``,
    against the joint's motion, and never harder than the unbounded command did. A joint that is slow, still,
    or pushed back toward its range keeps the plain bound.
    """
    known = np.isfinite(measured_p) & np.isfinite(measured_v)
    damping = kd * (v_des - np.where(known, measured_v, 0.0))
    tau = kp * (p_des - np.where(known, measured_p, 0.0)) + damping
    over = known & (np.abs(tau) > max_torque)
    limited = measured_p + (np.sign(tau) * max_torque - damping) / kp
    if lower is not None and upper is not None:
        with np.errstate(invalid="ignore"):  # NaN measurements compare False: those joints are not `over`
            ahead = ((limited - measured_p) * measured_v > 0) & (p_des >= lower) & (p_des <= upper)
        limited = np.where(ahead, np.clip(limited, lower, upper), limited)
    return BoundedCommand(p_des=np.where(over, limited, p_des), bound=over)
