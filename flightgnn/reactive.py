"""The reactive controller: collision-free flight from the observation alone (no scene access).

It reads only the observation dict of `flightgnn.observation` — the same input as the policy, so the
bridge could fly it — plus a little per-UAV memory (the stall escape). Per control
step, vectorised over (B, N):

1. Nominal velocity towards the target: v_nom = v_max · ĝ, slowed for arrival by the braking profile
   |v_nom| ≤ sqrt(2 · a_arrive · d) (and ∝ d near the target, so it settles instead of orbiting).
2. Sliding: where an observed obstacle point is closer than `slide_range_m` and lies ahead (towards the
   goal), a sideways component along the blocking face is added, towards the side that the goal's
   lateral offset prefers or, if the goal is dead ahead, the UAV's fixed side preference, plus a small
   upward bias. Without it a UAV that meets a face head-on stops against it.
3. Stall escape: if the distance to the target has not improved by `stall_progress_m` over
   `stall_steps` control steps, the UAV commits for `escape_steps` to the freest of a fixed set of
   directions (free distance along the direction from the observed obstacle points, favouring the goal
   side and the direction already flown, `escape_momentum`, and penalising going back; a direction that
   leaves less than 0.3 m of flyable room past the margin is a last resort, so a UAV wedged in a pocket
   backs out of it), then returns to step 1. Short stalls and escapes (10 and 20 steps) beat long ones
   (25 and 30): 99.1 % against 98.0 % on 600 hard training scenes (results/controllers/reactive_grid.txt,
   `tools/tune_reactive.py`).
4. Safety filter in velocity space. For every observed obstacle point (box or wall) and every observed
   UAV, with unit vector n towards it and clearance c (surface to surface), the approach speed is
   limited by the distance that can still be braked:  v·n ≤ sqrt(2 · a_brake · (c − margin)), or with a
   response time τ = `reaction_s` before braking starts, v·τ + v²/(2 · a_brake) ≤ c − margin,
   and inside the margin the limit turns negative (an outward push, `push_gain` per metre of
   intrusion). For a UAV, the limit applies to the closing speed (v − v_j)·n with the larger margin
   `uav_margin_m`, and a right-hand rule adds a sideways component for UAVs closing head-on. The
   limits are applied as sequential half-space projections, `filter_passes` times over all points.
5. Acceleration out: drag compensation plus a velocity gain, u = (k·v_cmd + gain·(v_cmd − v)) / a_max,
   clipped to [−1, 1].

Everything is numpy; the memory lives in the controller object and is cleared by `reset(num_envs)`
(the evaluator calls it at the start of each batch of episodes) or per slot by `reset_slots(done)`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flightgnn.config import WorldConfig, load_world

# node feature layout of flightgnn.observation: type one-hot (4: uav, box, wall, target) | p_j - p_i (3)
# | v_j - v_i (3) | attribute (3) | distance (1)
_UAV, _BOX, _WALL = 0, 1, 2
_REL_POS = slice(4, 7)
_REL_VEL = slice(7, 10)


@dataclass(frozen=True)
class ReactiveConfig:
    v_max_m_s: float = 1.75  # cruise speed (terminal speed at full thrust is 2 m/s)
    a_arrive_m_s2: float = 1.2  # braking profile towards the target
    arrive_gain_1_s: float = 2.0  # |v_nom| <= gain * d near the target
    a_brake_m_s2: float = 1.5  # assumed braking for the safety limit (actual: 3 m/s² + drag)
    reaction_s: float = 0.0  # time before braking starts (an autopilot's response lag): shrinks the limit
    margin_m: float = 0.12  # clearance kept from boxes and walls
    uav_margin_m: float = 0.2  # clearance kept from other UAVs
    push_gain_1_s: float = 4.0  # outward speed per metre inside the margin
    filter_passes: int = 3
    slide_range_m: float = 0.8  # obstacles nearer than this (clearance) make the UAV slide
    slide_speed_m_s: float = 0.8
    up_bias: float = 0.3  # share of the slide direction given to climbing
    head_on_cos: float = 0.7  # a UAV closing within this cosine of dead ahead gets the right-hand rule
    right_hand_m_s: float = 0.5
    stall_steps: int = 10
    stall_progress_m: float = 0.15
    escape_steps: int = 20
    escape_speed_m_s: float = 1.2
    escape_momentum: float = 0.3  # preference of the escape for the direction already flown
    escape_min_dist_m: float = 0.3  # no stall escape this near the target
    velocity_gain_1_s: float = 8.0
    alternate_sides: bool = False  # side preference +1/-1 by UAV index; False: +1 for all (a function of the observation)


# Under ArduCopter's response (`flightgnn.vehicle_model`, env vehicle_model="arducopter") the vehicle follows
# a command ~0.3-0.5 s late and jerk-limited, so the default gain of 8 on the measured velocity oscillates
# and the braking limit arrives too late: a low gain, a response time in the safety filter, gentler braking
# and a lower cruise speed. Chosen on training seeds (5000 + k, hard, 100 episodes) from a grid over those
# five (results/arducopter/reactive_grid.txt).
# Its stall rule stays longer than the default's: 72.8 % with 25/20 steps against 66.6 % with 10/20 on 200
# such scenes (results/arducopter/reactive_grid_escape.txt): a lagging vehicle needs longer to show progress.
# `flightgnn fly --controller reactive-arducopter`.
ARDUCOPTER = ReactiveConfig(velocity_gain_1_s=0.6, reaction_s=0.75, v_max_m_s=1.25, a_brake_m_s2=1.0, margin_m=0.12,
                            stall_steps=25, escape_steps=20)


def _unit(v: np.ndarray, eps: float = 1e-9) -> tuple[np.ndarray, np.ndarray]:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(n, eps), n[..., 0]


def _directions() -> np.ndarray:
    """26 unit directions: the faces, edges and corners of a cube. (26, 3)"""
    d = np.array([[x, y, z] for x in (-1, 0, 1) for y in (-1, 0, 1) for z in (-1, 0, 1) if (x, y, z) != (0, 0, 0)],
                 np.float64)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


DIRECTIONS = _directions()  # the stall escape's choices
CRAMPED_M = 0.3  # an escape direction with less flyable room than this past the margin is a last resort ...
CRAMPED_PENALTY = 5.0  # ... by this much of its score


def obstacle_points(obs: dict[str, np.ndarray], radius_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Observed points to keep clear of: offsets (B, N, K, 3), clearances (B, N, K), is-UAV (B, N, K),
    their velocities relative to the ego (B, N, K, 3). Masked-out slots and the target get +inf clearance."""
    nodes, mask = obs["nodes"].astype(np.float64), obs["mask"]
    is_uav = nodes[..., _UAV] > 0.5
    is_obst = is_uav | (nodes[..., _BOX] > 0.5) | (nodes[..., _WALL] > 0.5)
    offset = nodes[..., _REL_POS]
    dist = np.linalg.norm(offset, axis=-1)
    clearance = dist - np.where(is_uav, 2 * radius_m, radius_m)
    clearance = np.where(mask & is_obst, clearance, np.inf)
    return offset, clearance, is_uav, nodes[..., _REL_VEL]


def free_distance(offset: np.ndarray, clearance: np.ndarray, radius_m: float, margin_m: float
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Along each of DIRECTIONS, the distance to the first observed point that the UAV's body would pass
    within 0.25 m of (its centreline within r + 0.25; at most 2 m, the sensing radius), and what of it the
    safety filter lets the UAV fly (less its radius and the margin): both (B, N, D), from `obstacle_points`'
    offsets and clearances."""
    along = np.einsum("...kc,dc->...dk", offset, DIRECTIONS)  # (B, N, D, K) distance along each direction
    across = np.sqrt(np.maximum(np.einsum("...kc,...kc->...k", offset, offset)[..., None, :] - along**2, 0.0))
    blocks = np.isfinite(clearance)[..., None, :] & (along > 0) & (across < radius_m + 0.25)
    free = np.where(blocks, along, 2.0).min(axis=-1)
    return free, free - radius_m - margin_m


def safety_filter(obs: dict[str, np.ndarray], v_des: np.ndarray, cfg: ReactiveConfig = ReactiveConfig(),
                  world: WorldConfig | None = None, points: tuple | None = None) -> np.ndarray:
    """Project desired velocities (B, N, 3) onto the braking limits of every observed point (step 4).
    `points`: `obstacle_points(obs, r)` when the caller has it already."""
    world = world or load_world()
    offset, clearance, is_uav, rel_vel = points or obstacle_points(obs, world.uav.radius_m)
    n, _ = _unit(offset)  # (B, N, K, 3) towards the point
    margin = np.where(is_uav, cfg.uav_margin_m, cfg.margin_m)
    room = clearance - margin
    # the largest v with v·τ + v²/(2a) <= room: the distance covered before braking starts, then braked away
    a_tau = cfg.a_brake_m_s2 * cfg.reaction_s
    limit = np.where(room > 0, np.sqrt(a_tau**2 + 2 * cfg.a_brake_m_s2 * np.maximum(room, 0.0)) - a_tau,
                     cfg.push_gain_1_s * room)
    # a UAV's limit is on the closing speed (v - v_j)·n: v·n <= limit + v_j·n, with v_j = v_i + rel_vel
    v_own = obs["ego"][..., 3:6].astype(np.float64)
    limit = limit + np.where(is_uav, np.einsum("...kc,...kc->...k", v_own[..., None, :] + rel_vel, n), 0.0)
    active = np.isfinite(clearance)
    v = np.array(v_des, np.float64)
    for _ in range(cfg.filter_passes):
        for k in range(n.shape[-2]):
            nk = n[..., k, :]
            excess = np.einsum("...c,...c->...", v, nk) - limit[..., k]
            excess = np.where(active[..., k] & (excess > 0), excess, 0.0)
            v = v - excess[..., None] * nk
    return v


class ReactiveController:
    """Observation-only controller with per-UAV memory (see the module docstring)."""

    def __init__(self, cfg: ReactiveConfig | None = None, world: WorldConfig | None = None):
        self.cfg = cfg or ReactiveConfig()
        self.world = world or load_world()
        self._shape: tuple[int, int] | None = None
        self._escaping: np.ndarray | None = None
        self.velocity_command: np.ndarray | None = None  # the last call's v_cmd (B, N, 3), m/s

    def reset(self, num_envs: int | None = None) -> None:
        self._shape = None
        self._escaping = None

    def _init_memory(self, b: int, n: int) -> None:
        self._shape = (b, n)
        self.best_dist = np.full((b, n), np.inf)
        self.since_progress = np.zeros((b, n), np.int64)
        self.escape_left = np.zeros((b, n), np.int64)
        self.escape_dir = np.zeros((b, n, 3))
        self.reset_slots(np.ones(b, bool))

    @property
    def escaping(self) -> np.ndarray | None:
        """(B, N) True where the last call's action was a committed stall-escape detour (None before any call)."""
        return self._escaping

    @property
    def memory_features(self) -> np.ndarray | None:
        """(B, N, 5) what the controller remembers after the last call, as numbers a student's memory can be
        trained to hold: escaping (0/1), the escape's direction (3, zero when not escaping) and the stall
        counter's share of `stall_steps` (0..1). None before any call."""
        if self._escaping is None:
            return None
        esc = self._escaping.astype(np.float64)
        stall = np.minimum(self.since_progress / self.cfg.stall_steps, 1.0)
        return np.concatenate([esc[..., None], self.escape_dir * esc[..., None], stall[..., None]], axis=-1)

    def reset_slots(self, done: np.ndarray) -> None:
        """Clear the memory of the scenes that start a new episode: done (B,) bool."""
        if self._shape is None:
            return
        self.best_dist[done] = np.inf
        self.since_progress[done] = 0
        self.escape_left[done] = 0

    def __call__(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        cfg, world = self.cfg, self.world
        ego = obs["ego"].astype(np.float64)
        b, n = ego.shape[:2]
        if self._shape != (b, n):
            self._init_memory(b, n)
        goal, v = ego[..., :3], ego[..., 3:6]
        g_hat, dist = _unit(goal)
        speed = np.minimum.reduce([np.full_like(dist, cfg.v_max_m_s), np.sqrt(2 * cfg.a_arrive_m_s2 * dist),
                                   cfg.arrive_gain_1_s * dist])
        v_nom = g_hat * speed[..., None]

        points = obstacle_points(obs, world.uav.radius_m)
        offset, clearance, is_uav, _ = points
        v_nom = v_nom + self._slide(offset, clearance, is_uav, g_hat, dist)
        v_nom = self._stall_escape(v_nom, offset, clearance, g_hat, dist, v)
        v_nom = v_nom + self._right_hand(obs, offset, is_uav, v)

        v_cmd = safety_filter(obs, v_nom, cfg, world, points)
        self.velocity_command = v_cmd  # (B, N, 3) m/s: what a velocity-commanding student is taught
        accel = world.uav.drag_1_s * v_cmd + cfg.velocity_gain_1_s * (v_cmd - v)
        return np.clip(accel / world.uav.accel_max_m_s2, -1.0, 1.0)

    def _slide(self, offset, clearance, is_uav, g_hat, dist) -> np.ndarray:
        """Sideways velocity along the nearest blocking face ahead (step 2). (B, N, 3)"""
        cfg = self.cfg
        near = np.where(is_uav, np.inf, clearance)
        k = np.argmin(near, axis=-1)  # (B, N) the nearest box or wall point
        c = np.take_along_axis(near, k[..., None], -1)[..., 0]
        n_hat, _ = _unit(np.take_along_axis(offset, k[..., None, None], -2)[..., 0, :])  # towards the face
        ahead = np.einsum("...c,...c->...", g_hat, n_hat)  # > 0: the face is between UAV and goal
        lateral = g_hat - ahead[..., None] * n_hat  # the goal's component along the face
        lat_hat, lat_norm = _unit(lateral)
        # dead ahead: the fixed side preference picks a horizontal direction along the face
        n_uav = g_hat.shape[-2]
        side = np.where(np.arange(n_uav) % 2 == 0, 1.0, -1.0) if cfg.alternate_sides else np.ones(n_uav)
        side_dir, _ = _unit(np.cross(n_hat, np.array([0.0, 0.0, 1.0])) * side[:, None])
        pick = np.where((lat_norm < 0.2)[..., None], side_dir, lat_hat)
        up = np.array([0.0, 0.0, 1.0]) - n_hat[..., 2:3] * n_hat  # climbing, along the face
        direction, _ = _unit(pick + cfg.up_bias * up)
        blocked = (c < cfg.slide_range_m) & (ahead > 0.3) & (dist > c + 0.1)
        weight = np.clip(1.0 - c / cfg.slide_range_m, 0.0, 1.0) * ahead
        return direction * (cfg.slide_speed_m_s * weight * blocked)[..., None]

    def _stall_escape(self, v_nom, offset, clearance, g_hat, dist, v) -> np.ndarray:
        """Commit to the freest direction after a stall (step 3). (B, N, 3)"""
        cfg = self.cfg
        improved = dist < self.best_dist - cfg.stall_progress_m
        self.best_dist = np.where(improved, dist, self.best_dist)
        self.since_progress = np.where(improved, 0, self.since_progress + 1)
        stalled = (self.since_progress >= cfg.stall_steps) & (self.escape_left == 0) & (dist > cfg.escape_min_dist_m)
        if stalled.any():
            self.escape_dir[stalled] = self._freest(offset, clearance, g_hat, v)[stalled]
            self.escape_left[stalled] = cfg.escape_steps
            self.since_progress[stalled] = 0
            self.best_dist[stalled] = dist[stalled]
        escaping = self.escape_left > 0
        self._escaping = escaping
        self.escape_left = np.maximum(self.escape_left - 1, 0)
        ended = escaping & (self.escape_left == 0)  # progress is measured again from where the detour ends
        self.best_dist[ended] = dist[ended]
        self.since_progress[ended] = 0
        return np.where(escaping[..., None], self.escape_dir * cfg.escape_speed_m_s, v_nom)

    def escape_choice(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """(B, N) the index into DIRECTIONS of the direction a stall escape starting now would commit to: the
        label of a student that learns to choose it (nets.ModelConfig `escape_head`)."""
        ego = obs["ego"].astype(np.float64)
        g_hat, _ = _unit(ego[..., :3])
        offset, clearance, _, _ = obstacle_points(obs, self.world.uav.radius_m)
        return self._freest_index(offset, clearance, g_hat, ego[..., 3:6])

    def escape_command(self, obs: dict[str, np.ndarray], direction: np.ndarray) -> np.ndarray:
        """(B, N, 3) m/s: the velocity command of an escape along `direction` (B, N, 3) in this state, as
        __call__ makes it during its own escapes (steps 3-4: the escape speed along it, the right-hand rule,
        the safety filter): how to fly an escape that someone else chose."""
        ego = obs["ego"].astype(np.float64)
        points = obstacle_points(obs, self.world.uav.radius_m)
        v_nom = direction * self.cfg.escape_speed_m_s + self._right_hand(obs, points[0], points[2], ego[..., 3:6])
        return safety_filter(obs, v_nom, self.cfg, self.world, points)

    def _freest(self, offset, clearance, g_hat, v) -> np.ndarray:
        """For each UAV, the direction of DIRECTIONS with the most free distance, scored with the goal. (B, N, 3)"""
        return DIRECTIONS[self._freest_index(offset, clearance, g_hat, v)]

    def _freest_index(self, offset, clearance, g_hat, v) -> np.ndarray:
        """(B, N) the index of _freest's direction into DIRECTIONS."""
        free, usable = free_distance(offset, clearance, self.world.uav.radius_m, self.cfg.margin_m)
        goal_cos = np.einsum("...c,dc->...d", g_hat, DIRECTIONS)
        v_hat, _ = _unit(v)
        along_v = np.einsum("...c,dc->...d", v_hat, DIRECTIONS)
        score = (np.minimum(free, 2.0) + 0.6 * goal_cos + self.cfg.escape_momentum * along_v - 1.5 * (goal_cos < -0.2)
                 - CRAMPED_PENALTY * (usable < CRAMPED_M))
        return np.argmax(score, axis=-1)

    def _right_hand(self, obs, offset, is_uav, v) -> np.ndarray:
        """Sideways velocity to the right of UAVs that close head-on. (B, N, 3)"""
        cfg = self.cfg
        rel_vel = obs["nodes"][..., _REL_VEL].astype(np.float64)
        n_hat, dist = _unit(offset)
        closing = -np.einsum("...kc,...kc->...k", rel_vel, n_hat)  # > 0: approaching
        c_hat, _ = _unit(-rel_vel)
        head_on = np.einsum("...kc,...kc->...k", c_hat, n_hat) > cfg.head_on_cos
        active = is_uav & obs["mask"] & (closing > 0.2) & head_on & (dist < 1.5)
        right, _ = _unit(np.cross(n_hat, np.array([0.0, 0.0, 1.0])))  # right of the line of sight (ENU)
        return (right * active[..., None]).sum(axis=-2) * cfg.right_hand_m_s
