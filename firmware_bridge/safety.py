"""The bridge's safety layer: geofence braking and recovery, the speed clamp, hold escalation (issue 13).

All in the simulation ENU frame, per vehicle, pure functions and one small state object per vehicle:

- **Fence braking** from the stopping distance: a vehicle moving outward at v (per axis) needs
  d(v) = v·t_stop + v²/(2·a_stop) to stop (t_stop, a_stop fitted to the zero-velocity holds measured on
  ArduCopter SITL: 0.68 m from 1 m/s, 1.60 m from 2, 2.95 m from 3 → t_stop 0.485 s, a_stop 3.03 m/s²);
  those holds began at a steady speed; a vehicle still accelerating outward at a > 0 goes on doing so
  through its response lag τ (0.26 s, the response model's fit), which adds a·τ·t_stop: within 0.1 m of
  what the fitted ArduCopter model does from 0.3–1.5 m/s and 0.5–3 m/s² (tests/test_bridge_safety.py). A
  measured deceleration is not trusted to last. The brake starts where p + d comes within `brake_margin`
  (0.1 m) of the fence: a hold's last centimetres are slow (the square-root law), and the brake is
  decided at 20 Hz. Vertically (no SITL holds) the same law with the fitted
  model's own zero-velocity holds: t_stop 0.62 s, a_stop 3.2 m/s², τ 0.24 s. Where p + d would cross the fence the policy's outward
  acceleration on that axis becomes full braking (a_max inward), and the bridge sends that axis a
  zero-velocity target (`setpoints.fence_stop`) — the hold those distances were measured with, which
  re-initialises ArduCopter's controller from the measured state; braking through an acceleration
  setpoint instead turns the controller's outward acceleration at its jerk limit, ~0.5 s more outward.
- **Geofence recovery**: outside the fence the vehicle is sent a position target at the nearest point
  inside by `recover_margin`; the policy takes over again once the vehicle is inside by `resume_margin`.
- **Speed clamp**: the model's terminal speed a_max/k per axis plus a margin. Setpoint velocities are
  clipped to it (`setpoints`); a vehicle measured faster than it on any axis is held (`overspeed`).
- **Escalation**: a hold that makes no progress for `escalate_after_s` (progress: a held vehicle slows
  down by 0.2 m/s or is slower than `slow_m_s`; a recovering vehicle comes 0.05 m closer to the fence or
  is stopped)
  escalates: BRAKE, then after as long again `final_mode` (LOITER or LAND), each a flight-log event.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SafetyConfig:
    stop_delay_s: float = 0.485  # stopping distance d(v) = v·stop_delay + v²/(2·stop_decel)
    stop_decel_m_s2: float = 3.03
    stop_lag_s: float = 0.26  # how long the vehicle's own acceleration lasts on (response model's lag_xy)
    brake_margin_m: float = 0.1  # brake where the stopping point comes this close to the fence
    brake_release_m_s: float = 0.1  # a braked axis is let go once it moves outward slower than this
    stop_delay_z_s: float = 0.62  # vertically (no SITL holds): the fitted response model's zero-velocity holds
    stop_decel_z_m_s2: float = 3.2
    stop_lag_z_s: float = 0.24
    recover_margin_m: float = 1.0  # recovery target this far inside the fence
    resume_margin_m: float = 0.1  # the policy resumes once this far inside
    speed_margin_m_s: float = 0.5  # speed clamp = terminal speed a_max/k + this, per axis
    escalate_after_s: float = 2.0  # a hold without progress for this long escalates
    slow_m_s: float = 0.3  # a held vehicle slower than this has stopped
    final_mode: str = "LAND"  # after BRAKE: LAND or LOITER


ESCALATION_MODES = ("LAND", "LOITER")
_VERTICAL = np.array([False, False, True])  # ENU: z is up


def stopping_distance_m(speed_m_s: np.ndarray, cfg: SafetyConfig, accel_m_s2: np.ndarray | float = 0.0,
                        vertical: np.ndarray | bool = False) -> np.ndarray:
    """Distance to stop from `speed_m_s` (>= 0) under a hold, as measured on ArduCopter SITL, for a vehicle
    accelerating at `accel_m_s2` along its motion (only > 0 counts) until the hold takes effect;
    `vertical` (per element) uses the vertical parameters."""
    v = np.maximum(np.asarray(speed_m_s, np.float64), 0.0)
    a = np.maximum(np.asarray(accel_m_s2, np.float64), 0.0)
    t = np.where(vertical, cfg.stop_delay_z_s, cfg.stop_delay_s)
    decel = np.where(vertical, cfg.stop_decel_z_m_s2, cfg.stop_decel_m_s2)
    lag = np.where(vertical, cfg.stop_lag_z_s, cfg.stop_lag_s)
    return v * t + v * v / (2.0 * decel) + a * lag * t


def outside_m(pos: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
    """How far (m, per-axis worst) a position is outside the box [lo, hi]; 0 inside."""
    return float(np.max(np.r_[lo - pos, pos - hi, 0.0]))


def inside_by(pos: np.ndarray, lo: np.ndarray, hi: np.ndarray, margin: float) -> bool:
    return bool(np.all(pos >= lo + margin) and np.all(pos <= hi - margin))


def recovery_point(pos: np.ndarray, lo: np.ndarray, hi: np.ndarray, margin: float) -> np.ndarray:
    """The nearest point inside the fence by `margin` (ENU m)."""
    return np.clip(pos, lo + margin, hi - margin)


def fence_brake(pos: np.ndarray, vel: np.ndarray, accel: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                accel_max: float, cfg: SafetyConfig, measured_accel: np.ndarray | None = None
                ) -> tuple[np.ndarray, np.ndarray]:
    """(3,) accel with full braking on the axes whose stopping point lies beyond the fence; and those axes.

    `measured_accel` (3,): the vehicle's own acceleration, which carries it further where it points along
    the motion (None: a steady speed)."""
    along = np.zeros(3) if measured_accel is None else measured_accel * np.sign(vel)
    stop = stopping_distance_m(np.abs(vel), cfg, along, vertical=_VERTICAL)
    out_high = (vel > 0) & (pos + stop + cfg.brake_margin_m > hi)
    out_low = (vel < 0) & (pos - stop - cfg.brake_margin_m < lo)
    accel = np.where(out_high, -accel_max, accel)
    accel = np.where(out_low, accel_max, accel)
    return accel, out_high | out_low


def hold_brake(accel: np.ndarray, axes: np.ndarray, braked_before: np.ndarray, pos: np.ndarray, vel: np.ndarray,
               lo: np.ndarray, hi: np.ndarray, accel_max: float, cfg: SafetyConfig) -> tuple[np.ndarray, np.ndarray]:
    """Keep braking the axes braked at the last step while the vehicle still moves towards that axis's
    nearer fence faster than `brake_release_m_s` (no chatter between brake and policy): (accel, axes)."""
    upper = pos > 0.5 * (lo + hi)
    outward = np.where(upper, vel, -vel)
    held = np.asarray(braked_before, bool) & ~axes & (outward > cfg.brake_release_m_s)
    return np.where(held, np.where(upper, -accel_max, accel_max), accel), axes | held


def overspeed(vel: np.ndarray, speed_limit_m_s: float) -> bool:
    return bool(np.any(np.abs(vel) > speed_limit_m_s))


@dataclass
class Escalation:
    """One vehicle's escalation state during a hold (`HoldWatch.update`)."""

    level: int = 0  # 0: none, 1: BRAKE sent, 2: final mode sent, 3: stopped after BRAKE (done)
    last_progress_s: float = 0.0
    best_outside_m: float = np.inf
    best_speed_m_s: float = np.inf


class HoldWatch:
    """Decides when a hold escalates. `update` returns None, "BRAKE" or the final mode to switch to."""

    def __init__(self, cfg: SafetyConfig):
        self.cfg = cfg
        self.state = Escalation()
        self.holding = False

    def start(self, now: float) -> None:
        self.state = Escalation(last_progress_s=now)
        self.holding = True

    def clear(self) -> None:
        """The hold ended (the vehicle is back under the policy): nothing to escalate."""
        self.holding = False
        if self.state.level == 0:
            self.state = Escalation()

    def update(self, now: float, speed_m_s: float, outside_fence_m: float, recovering: bool) -> str | None:
        if not self.holding:
            return None
        s, cfg = self.state, self.cfg
        if recovering and s.level == 0:
            if s.best_outside_m == np.inf:
                s.best_outside_m = outside_fence_m
            # coming closer, back inside, or stopped (blocked by an obstacle on the way in: it holds)
            progress = outside_fence_m < s.best_outside_m - 0.05 or outside_fence_m <= 0.0 or \
                speed_m_s < cfg.slow_m_s
            if progress:
                s.best_outside_m = outside_fence_m
        else:  # slowing down (by 0.2 m/s since the slowest seen) or stopped
            if s.best_speed_m_s == np.inf:
                s.best_speed_m_s = speed_m_s
            progress = speed_m_s < cfg.slow_m_s or speed_m_s < s.best_speed_m_s - 0.2
            if progress:
                s.best_speed_m_s = speed_m_s
        if progress:
            s.last_progress_s = now
            if s.level >= 1 and speed_m_s < cfg.slow_m_s:
                s.level = 3  # the escalation stopped it: done
            return None
        if now - s.last_progress_s < cfg.escalate_after_s or s.level >= 2:
            return None
        s.level += 1
        s.last_progress_s = now
        return "BRAKE" if s.level == 1 else cfg.final_mode
