"""Vehicle motion, contacts and scoring of the simulated autopilot endpoint (DESIGN §3, §4, §8). Numpy.

Every vehicle is the sphere point mass of DESIGN §3 (h = 0.01 s). How its autopilot flies the targets it is
sent is `MotionConfig.vehicle_model`:

- **ideal**: the DESIGN §3 body with drag k, and an autopilot that knows it: setpoint accelerations are the
  vehicle's kinematic acceleration, as in ArduPilot and PX4 (the autopilot adds k·v to cancel the drag);
  GUIDED moves the commanded velocity and position on with the commanded acceleration between setpoints.
  The desired (kinematic) acceleration, then + k·v, clipped to a_max per axis, through an optional
  first-order lag (`tracking_lag_s`):

      accel target (afx..)   a_des = a_sp  (+ an optional constant downward sag: no vertical hold)
      velocity (+accel)      a_des = a_sp + K_V·(v_sp - v)
      position (+vel, accel) a_des = K_P·(p_sp - p) + K_D·(v_sp - v) + a_sp   (also hold, takeoff, brake)

  So the policy's net acceleration a − k·v, sent as an acceleration setpoint, flies exactly the model of
  DESIGN §3 (before issue 13 the endpoint applied setpoint accelerations as thrust against the drag, which
  made raw policy accelerations look right here and hid what ArduCopter does with them).
- **arducopter**: `flightgnn.vehicle_model.ArduCopterResponse` (GUIDED's sub-modes, shaping, loops, delay,
  lag and acceleration limit fitted to SITL traces) gives the net acceleration of a drag-free body.

Contacts are physical, like MuJoCo's: after each physics step a UAV that touches a box, a wall or another
UAV (clearance <= 0) is pushed back to the surface and loses its inward velocity. Scoring follows the
environment exactly (`flightgnn.env`): a control step is `substeps` physics steps; a collision event is
the onset of contact at any sub-step after a control step without contact; the reward terms and the
arrival flag come from `flightgnn.reward`. A vehicle is scored from its first accepted setpoint for
`episode_steps` control steps, so `flight_stats()` gives the paper's metrics of the flight.
All arrays are in the simulation's ENU frame, SI units.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flightgnn import reward as reward_fn
from flightgnn.config import WorldConfig
from flightgnn.dynamics import physics_step
from flightgnn.geometry import closest_point_on_boxes, min_clearance, norm3
from flightgnn.metrics import EpisodeStats
from flightgnn.scene import Scene
from flightgnn.vehicle_model import (ARDUCOPTER_FIT, POS, POSVELACCEL, VEHICLE_MODELS, ArduCopterParams,
                                     ArduCopterResponse)
from flightgnn.vehicle_model import ACCEL as _SUB_ACCEL
from flightgnn.vehicle_model import VELACCEL as _SUB_VELACCEL

# control laws of the simulated autopilot (gains: position 1/s², damping and velocity 1/s)
K_P_1_S2 = 2.0
K_D_1_S = 2.5
K_V_1_S = 4.0
LAND_SPEED_M_S = 0.5
TAKEOFF_DONE_M = 0.1  # takeoff is complete this close below its altitude (then position hold there)

IDLE, HOLD, TAKEOFF, ACCEL, VELACCEL, POSITION, LAND = range(7)
CONTROL_NAMES = ("idle", "hold", "takeoff", "accel", "velaccel", "position", "land")
_USES_POSITION_LAW = np.array([c in (HOLD, TAKEOFF, POSITION) for c in range(7)])
_USES_VELOCITY_LAW = np.array([c in (VELACCEL, LAND) for c in range(7)])


@dataclass(frozen=True)
class MotionConfig:
    tracking_lag_s: float = 0.0  # first-order lag of the applied acceleration (0: ideal tracking)
    accel_only_sag_m_s2: float = 0.0  # downward error under acceleration-only targets (0: none)
    episode_steps: int | None = None  # control steps scored per vehicle (None: the world's episode length)
    vehicle_model: str = "ideal"  # ideal | arducopter (module docstring)
    vehicle_params: ArduCopterParams = ARDUCOPTER_FIT  # the arducopter model's parameters

    def __post_init__(self) -> None:
        if self.vehicle_model not in VEHICLE_MODELS:
            raise ValueError(f"vehicle_model must be one of {list(VEHICLE_MODELS)}, got {self.vehicle_model!r}")
        if self.tracking_lag_s < 0:
            raise ValueError(f"tracking_lag_s must be >= 0, got {self.tracking_lag_s}")
        if self.episode_steps is not None and self.episode_steps < 1:
            raise ValueError(f"episode_steps must be >= 1 or None, got {self.episode_steps}")


class FleetSim:
    """N vehicles of one scene. Vehicle i boots landed under scene start i; its target is scene target i."""

    def __init__(self, scene: Scene, world: WorldConfig, num_vehicles: int | None = None,
                 motion: MotionConfig | None = None):
        n = scene.num_uavs if num_vehicles is None else int(num_vehicles)
        if not 1 <= n <= scene.num_uavs:
            raise ValueError(f"num_vehicles must be in 1..{scene.num_uavs} (the scene's UAVs), got {num_vehicles}")
        self.world, self.motion = world, motion or MotionConfig()
        self.scene = scene
        self.n = n
        self.h_s = world.time.physics_step_s
        self.radius_m = world.uav.radius_m
        self.a_max = world.uav.accel_max_m_s2
        self.obstacle_center, self.obstacle_half = scene.obstacles(world)
        self.targets = scene.targets_m[:n].astype(np.float64)
        floor_z = scene.arena_low_m[2]
        # local NED origin of each vehicle (its EKF origin / home): on the floor below its start
        self.origin_enu = np.c_[scene.starts_m[:n, :2], np.full(n, floor_z)]
        self.ground_z = floor_z + self.radius_m + 1e-3  # a landed sphere rests just above the floor
        self.pos = self.origin_enu.copy()
        self.pos[:, 2] = self.ground_z
        self.vel = np.zeros((n, 3))
        self.accel_applied = np.zeros((n, 3))
        self.control = np.full(n, IDLE)
        self.p_sp = self.pos.copy()
        self.v_sp = np.zeros((n, 3))
        self.a_sp = np.zeros((n, 3))
        self.armed = np.zeros(n, bool)
        self.landed = np.ones(n, bool)
        self.t_s = 0.0
        self.substep_count = 0
        # scoring (DESIGN §4 and flightgnn.env)
        self.episode_steps = self.motion.episode_steps or world.time.episode_steps
        self.scoring = np.zeros(n, bool)
        self.scored_steps = np.zeros(n, np.int64)
        self.returns = np.zeros(n)
        self.collisions = np.zeros(n, np.int64)
        self.arrived = np.zeros(n, bool)
        self.prev_dist = norm3(self.targets - self.pos)
        self.touching_prev = np.zeros(n, bool)
        self.touching_now = np.zeros(n, bool)
        self.contact_substeps = np.zeros(n, np.int64)
        self.response = ArduCopterResponse((n,), self.h_s, self.motion.vehicle_params) \
            if self.motion.vehicle_model == "arducopter" else None
        self.outside_fence_s = np.zeros(n)  # how long each scored vehicle has been outside `fence` (if set)
        self.max_outside_fence_s = np.zeros(n)
        self.fence: tuple[np.ndarray, np.ndarray] | None = None
        self.ignore_setpoints = np.zeros(n, bool)  # fault injection: GUIDED targets do not reach the controller

    # ------------------------------------------------------------------ targets
    @property
    def airborne(self) -> np.ndarray:
        return self.armed & ~self.landed

    def hold_here(self, i: int) -> None:
        """Stop and hold (ArduPilot's guided stop / brake: ideal holds here, arducopter brakes to a stop)."""
        self.control[i] = HOLD if not self.landed[i] else IDLE
        self.p_sp[i], self.v_sp[i], self.a_sp[i] = self.pos[i], 0.0, 0.0
        if self.response is not None and not self.landed[i]:
            self._command(i, _SUB_VELACCEL)

    def set_target(self, i: int, control: int, p=None, v=None, a=None) -> None:
        """A target for vehicle i (ENU); for POSITION, p alone is a position-only setpoint."""
        self.control[i] = control
        self.p_sp[i] = self.pos[i] if p is None else p
        self.v_sp[i] = 0.0 if v is None else v
        self.a_sp[i] = 0.0 if a is None else a
        if self.response is not None and control != IDLE:
            if control in (VELACCEL, LAND):
                sub = _SUB_VELACCEL
            elif control == ACCEL:
                sub = _SUB_ACCEL
            else:
                sub = POS if v is None and a is None else POSVELACCEL
            self._command(i, sub)

    def _command(self, i: int, submode: int) -> None:
        where = np.zeros(self.n, bool)
        where[i] = True
        self.response.command(where, submode, self.pos, self.vel, self.p_sp, self.v_sp, self.a_sp)

    def start_takeoff(self, i: int, altitude_m: float) -> None:
        self.landed[i] = False
        self.set_target(i, TAKEOFF, p=np.r_[self.pos[i, :2], self.origin_enu[i, 2] + altitude_m])

    def start_scoring(self, i: int) -> None:
        if not self.scoring[i] and self.scored_steps[i] == 0:
            self.scoring[i] = True
            self.prev_dist[i] = norm3(self.targets[i] - self.pos[i])

    # ------------------------------------------------------------------ physics
    def _desired_accel(self) -> np.ndarray:
        """Ideal model: the thrust acceleration (the kinematic law + k·v), clipped to a_max."""
        c = self.control[:, None]
        uses_position, uses_velocity = _USES_POSITION_LAW[c], _USES_VELOCITY_LAW[c]
        position_law = K_P_1_S2 * (self.p_sp - self.pos) + K_D_1_S * (self.v_sp - self.vel) + self.a_sp
        velocity_law = self.a_sp + K_V_1_S * (self.v_sp - self.vel)
        accel_law = self.a_sp - np.array([0.0, 0.0, self.motion.accel_only_sag_m_s2])
        a = np.where(uses_position, position_law, 0.0)
        a = np.where(uses_velocity, velocity_law, a)
        a = np.where(c == ACCEL, accel_law, a)
        a = np.where(c == IDLE, 0.0, a + self.world.uav.drag_1_s * self.vel)
        return np.clip(a, -self.a_max, self.a_max)

    def _advance_targets(self) -> None:
        """GUIDED moves commanded velocity (and position) on with the commanded acceleration."""
        h, c = self.h_s, self.control[:, None]
        moving = (c == POSITION) | (c == VELACCEL)
        self.p_sp = np.where(c == POSITION, self.p_sp + h * self.v_sp + 0.5 * h * h * self.a_sp, self.p_sp)
        self.v_sp = np.where(moving, self.v_sp + h * self.a_sp, self.v_sp)

    def substep(self) -> None:
        """One physics step of every airborne vehicle, then contacts, landing, takeoff and scoring."""
        fly = self.airborne
        if self.response is not None:  # drag-free body, net acceleration from the response model
            a = self.response.step(self.pos, self.vel)
            self.accel_applied = np.where(fly[:, None], a, 0.0)
            pos, vel = physics_step(self.pos, self.vel, self.accel_applied, self.h_s, 0.0)
        else:
            a_des = self._desired_accel()
            self._advance_targets()
            lag = self.motion.tracking_lag_s
            alpha = 1.0 if lag <= 0 else 1.0 - np.exp(-self.h_s / lag)
            self.accel_applied = np.where(fly[:, None], self.accel_applied + alpha * (a_des - self.accel_applied),
                                          0.0)
            pos, vel = physics_step(self.pos, self.vel, self.accel_applied, self.h_s, self.world.uav.drag_1_s)
        self.pos = np.where(fly[:, None], pos, self.pos)
        self.vel = np.where(fly[:, None], vel, 0.0)
        touching = self._resolve_contacts(fly)
        self._update_phases()
        self.touching_now |= touching
        self.contact_substeps += touching
        self._track_fence(fly)
        self.t_s += self.h_s
        self.substep_count += 1
        if self.substep_count % self.world.time.substeps == 0:
            self._score_control_step()

    def _update_phases(self) -> None:
        if not ((self.control == TAKEOFF) | (self.control == LAND)).any():
            return
        done = (self.control == TAKEOFF) & (self.pos[:, 2] >= self.p_sp[:, 2] - TAKEOFF_DONE_M)
        for i in np.flatnonzero(done):
            self.set_target(i, HOLD, p=self.p_sp[i].copy())
        down = (self.control == LAND) & (self.pos[:, 2] <= self.ground_z + 0.02)
        for i in np.flatnonzero(down):
            self.landed[i], self.armed[i] = True, False
            self.control[i] = IDLE
            self.vel[i] = 0.0

    def _track_fence(self, fly: np.ndarray) -> None:
        if self.fence is None:
            return
        lo, hi = self.fence
        out = fly & self.scoring & ((self.pos < lo) | (self.pos > hi)).any(axis=1)  # in the scored flight
        self.outside_fence_s = np.where(out, self.outside_fence_s + self.h_s, 0.0)
        self.max_outside_fence_s = np.maximum(self.max_outside_fence_s, self.outside_fence_s)

    def _resolve_contacts(self, fly: np.ndarray) -> np.ndarray:
        """(N,) contact at this sub-step; penetrating UAVs are pushed out and lose their inward velocity."""
        r = self.radius_m
        touching = np.zeros(self.n, bool)
        if not fly.any():
            return touching
        closest = closest_point_on_boxes(self.pos, self.obstacle_center, self.obstacle_half)  # (N, M, 3)
        diff = self.pos[:, None, :] - closest
        dist = norm3(diff)
        hit = (dist - r <= 0.0) & fly[:, None]
        for i, j in (np.argwhere(hit) if hit.any() else ()):
            normal, depth = _box_normal(self.pos[i], diff[i, j], dist[i, j], self.obstacle_center[j],
                                        self.obstacle_half[j])
            self.pos[i] += normal * (r - depth)
            self._remove_inward(i, normal)
            touching[i] = True
        idx = np.flatnonzero(fly)
        if len(idx) > 1:
            p = self.pos[idx]
            d = norm3(p[:, None] - p[None])
            np.fill_diagonal(d, np.inf)
            close = d - 2 * r <= 0.0
            for a, b in (np.argwhere(np.triu(close, 1)) if close.any() else ()):
                i, j = idx[a], idx[b]
                delta = self.pos[i] - self.pos[j]
                gap = float(np.linalg.norm(delta))
                normal = delta / gap if gap > 1e-12 else np.array([0.0, 0.0, 1.0])
                push = 0.5 * (2 * r - gap) * normal
                self.pos[i] += push
                self.pos[j] -= push
                v_rel = float(np.dot(self.vel[i] - self.vel[j], normal))
                if v_rel < 0:  # approaching: equal masses, perfectly inelastic along the normal
                    self.vel[i] -= 0.5 * v_rel * normal
                    self.vel[j] += 0.5 * v_rel * normal
                touching[i] = touching[j] = True
        return touching

    def _remove_inward(self, i: int, normal: np.ndarray) -> None:
        v_n = float(np.dot(self.vel[i], normal))
        if v_n < 0:
            self.vel[i] -= v_n * normal

    # ------------------------------------------------------------------ scoring
    def _score_control_step(self) -> None:
        touching = self.touching_now & self.airborne
        events = (touching & ~self.touching_prev).astype(np.int64)
        self.touching_prev = touching
        self.touching_now = np.zeros(self.n, bool)
        live = self.scoring.copy()
        if not live.any():
            return
        c_min = min_clearance(self.pos, self.obstacle_center, self.obstacle_half, self.radius_m)
        terms = reward_fn.reward_terms(pos_m=self.pos, vel_m_s=self.vel, target_m=self.targets,
                                       prev_dist_m=self.prev_dist, arrived_before=self.arrived,
                                       collision_events=events, min_clearance_m=c_min, cfg=self.world.reward)
        rewards = reward_fn.weighted_sum(terms, self.world.reward)
        dist = norm3(self.targets - self.pos)
        self.returns += np.where(live, rewards, 0.0)
        self.collisions += np.where(live, events, 0)
        self.arrived |= live & (dist < self.world.reward.d_min_m)
        self.prev_dist = np.where(live, dist, self.prev_dist)
        self.scored_steps += live
        self.scoring &= self.scored_steps < self.episode_steps

    def flight_stats(self) -> EpisodeStats:
        """The flight as one episode of N UAVs (vehicles never scored count as not arrived)."""
        seed = -1 if self.scene.seed is None else self.scene.seed
        return EpisodeStats(returns=self.returns[None].copy(), collisions=self.collisions[None].copy(),
                            arrived=self.arrived[None].copy(), scene_seeds=np.array([seed]))


def _box_normal(pos, diff, dist, center, half) -> tuple[np.ndarray, float]:
    """Outward contact normal of a box at a sphere centre and the centre's distance to the surface.

    Outside the box the normal points from the closest point to the centre (distance >= 0); with the centre
    inside the box it is the axis of least penetration and the distance is negative.
    """
    if dist > 1e-9:
        return diff / dist, float(dist)
    to_low, to_high = pos - (center - half), (center + half) - pos
    depth = np.r_[to_low, to_high]
    k = int(np.argmin(depth))
    normal = np.zeros(3)
    normal[k % 3] = -1.0 if k < 3 else 1.0
    return normal, -float(depth[k])
