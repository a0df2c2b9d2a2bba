"""The multi-UAV environment (DESIGN §3-§5, §9): a batched core for training and a PettingZoo ParallelEnv.

`BatchedEnv` steps B scenes at once: the physics backend (MuJoCo or PyBullet) advances every scene one
control step and returns the positions and velocities after each physics sub-step; everything else —
collision events, clearances, the reward terms and the observation graph — is numpy, vectorised across
scenes and UAVs, and shared by both backends. Episodes last `episode_steps` control steps (truncation
only, so every slot resets on the same step); a finished slot is reset with a fresh scene and its final
observation and episode statistics are returned in `StepInfo`.

Scenes come from a `SceneSource`: freshly generated from a seed sequence (episode k after
`reset(seed=s)` flies the scene of seed s + k), or drawn from a pre-generated pool that is refreshed at a
given rate, so that generation does not dominate training time.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from flightgnn import reward as reward_fn
from flightgnn.config import ConfigError, ScenarioConfig, WorldConfig, load_scenario, load_world
from flightgnn.metrics import EpisodeStats
from flightgnn.geometry import NUM_WALLS, closest_point_on_boxes, norm3, uav_clearance
from flightgnn.observation import F_EDGE, F_EGO, F_NODE, OBSERVATION_KEYS, build_observation
from flightgnn.scene import Scene, generate_scene
from flightgnn.vehicle_model import ArduCopterActuation, ArduCopterParams, vehicle_options_problem

BACKENDS = ("mujoco", "pybullet")
_DYNAMIC = ("pos", "vel", "dist", "arrived", "touching", "t", "ep_return", "ep_collisions")  # BatchedEnv.snapshot
_ACTUATOR_RATIO_LIMIT = 4.0  # |thrust| / a_max allowed under vehicle_model="arducopter" (it cancels drag)


def make_backend(name: str, world: WorldConfig, num_envs: int, nthread: int | None = None):
    """The physics backend called `name` (mujoco | pybullet)."""
    if name == "mujoco":
        from flightgnn.physics_mujoco import MujocoBackend

        return MujocoBackend(world, num_envs, nthread=nthread)
    if name == "pybullet":
        from flightgnn.physics_pybullet import PybulletBackend

        return PybulletBackend(world, num_envs)
    raise ConfigError(f"unknown backend {name!r}: expected one of {list(BACKENDS)}")


class SceneSource:
    """Scenes for resets: fresh from seeds (pool_size=None) or drawn from a refreshed pool.

    pool_priority > 0 is a failure-prioritised replay of the pool (in the spirit of Jiang et al. 2021,
    "Prioritized Level Replay"): that share of the draws picks a pool scene with probability proportional to
    the share of its UAVs that failed (collided or did not arrive) the last time it was flown (`report`); the
    rest are uniform, as are all draws before any scene has failed. The scene generator is unchanged: only
    how often the learner meets each pooled scene.
    """

    def __init__(self, scenario: ScenarioConfig, world: WorldConfig, pool_size: int | None = None,
                 pool_refresh: float = 0.0, pool_priority: float = 0.0):
        if pool_size is not None and pool_size < 1:
            raise ConfigError(f"scene_pool must be >= 1 or None, got {pool_size}")
        if not 0.0 <= pool_refresh <= 1.0:
            raise ConfigError(f"pool_refresh must be in [0, 1], got {pool_refresh}")
        if not 0.0 <= pool_priority <= 1.0:
            raise ConfigError(f"pool_priority must be in [0, 1], got {pool_priority}")
        if pool_priority and not pool_size:
            raise ConfigError("pool_priority replays pooled scenes: it needs a scene_pool")
        self.scenario, self.world = scenario, world
        self.pool_size, self.pool_refresh, self.pool_priority = pool_size, pool_refresh, pool_priority
        self.reseed(0)

    def reseed(self, seed: int) -> None:
        self._next_seed = int(seed)
        self._rng = np.random.default_rng(seed)
        self._pool = [self._fresh() for _ in range(self.pool_size)] if self.pool_size else None
        self.failure: dict[int, float] = {}  # pooled scene's seed -> failed share of its last flight

    def _fresh(self) -> Scene:
        scene = generate_scene(self.scenario, seed=self._next_seed, world=self.world)
        self._next_seed += 1
        return scene

    def draw(self, n: int) -> list[Scene]:
        if self._pool is None:
            return [self._fresh() for _ in range(n)]
        picks = self._rng.integers(len(self._pool), size=n)
        if self.pool_priority:
            weight = np.array([self.failure.get(s.seed, 0.0) for s in self._pool])
            prioritised = self._rng.random(n) < self.pool_priority
            if weight.sum() > 0 and prioritised.any():
                picks[prioritised] = self._rng.choice(len(self._pool), size=int(prioritised.sum()),
                                                      p=weight / weight.sum())
        scenes = [self._pool[i] for i in picks]
        for i in picks[self._rng.random(n) < self.pool_refresh]:
            self.failure.pop(self._pool[i].seed, None)
            self._pool[i] = self._fresh()
        return scenes

    def report(self, seeds: np.ndarray, failed_share: np.ndarray) -> None:
        """Record how the flights of the scenes with these seeds ended (pool_priority's weights)."""
        if not self.pool_priority:
            return
        pooled = {s.seed for s in self._pool}
        for seed, share in zip(seeds.tolist(), failed_share.tolist()):
            if seed in pooled:
                self.failure[seed] = float(share)


@dataclass
class StepInfo:
    reward_terms: dict[str, np.ndarray]  # unweighted terms, (B, N) each
    collision_events: np.ndarray  # (B, N) events in this step
    min_clearance_m: np.ndarray  # (B, N) at the end of the step
    arrived: np.ndarray  # (B, N) arrived at least once this episode
    truncated: np.ndarray  # (B,)
    final_observation: dict[str, np.ndarray] | None  # observation before the auto-reset of done slots
    episodes: EpisodeStats | None  # statistics of the episodes that ended in this step (done slots)
    positions_m: np.ndarray  # (B, N, 3) at the end of the step (before any reset)


class BatchedEnv:
    """B scenes of one scenario stepped together. Observations are dicts of (B, N, ...) arrays.

    vehicle_model: "ideal" (the default: the action is the commanded acceleration of DESIGN §3, as trained)
    or "arducopter": the action flies through `flightgnn.vehicle_model.ArduCopterActuation` — the bridge's
    reference setpoints and ArduCopter GUIDED's response to them (fitted to SITL; `vehicle_params` to use
    other parameters; `vehicle_spread` > 0 redraws each vehicle's response around them at every episode
    start, from the scene's seed, for training that must not fit one autopilot tune) — so that a policy is
    scored as it would fly on ArduCopter (MuJoCo backend only:
    the motors' control range is widened there, since the autopilot's thrust also cancels the drag).
    """

    def __init__(self, scenario: str | ScenarioConfig = "hard", num_envs: int = 64, backend: str = "mujoco",
                 *, world: WorldConfig | None = None, scene_pool: int | None = None, pool_refresh: float = 0.0,
                 pool_priority: float = 0.0, nthread: int | None = None, vehicle_model: str = "ideal",
                 vehicle_params: ArduCopterParams | None = None, vehicle_spread: float = 0.0,
                 **scenario_overrides):
        if num_envs < 1:
            raise ConfigError(f"num_envs must be >= 1, got {num_envs}")
        problem = vehicle_options_problem(vehicle_model, vehicle_spread, backend)
        if problem:
            raise ConfigError(problem)
        self.world = world or load_world()
        self.scenario = load_scenario(scenario, **scenario_overrides)
        self.num_envs = num_envs
        self.num_uavs = self.scenario.num_uavs
        self.backend_name = backend
        self.physics = make_backend(backend, self.world, num_envs, nthread=nthread)
        self.scenes = SceneSource(self.scenario, self.world, scene_pool, pool_refresh, pool_priority)
        self._is_wall = np.r_[np.zeros(self.scenario.num_obstacles, bool), np.ones(NUM_WALLS, bool)]
        b, n, m = num_envs, self.num_uavs, self.scenario.num_obstacles + NUM_WALLS
        self.obstacle_center = np.zeros((b, m, 3))
        self.obstacle_half = np.zeros((b, m, 3))
        self.targets = np.zeros((b, n, 3))
        self.scene_seeds = np.zeros(b, dtype=np.int64)
        self.pos = np.zeros((b, n, 3))
        self.vel = np.zeros((b, n, 3))
        self.dist = np.zeros((b, n))
        self.arrived = np.zeros((b, n), bool)
        self.touching = np.zeros((b, n), bool)
        self.obstacle_offset = np.zeros((b, n, m, 3))  # from each UAV to each obstacle's closest point, now
        self.obstacle_dist = np.zeros((b, n, m))  # their norms
        self.t = np.zeros(b, dtype=np.int64)
        self.ep_return = np.zeros((b, n))
        self.ep_collisions = np.zeros((b, n), dtype=np.int64)
        self.slot_scenes: list[Scene | None] = [None] * b  # the scene each slot flies
        self._loaded = False
        workers = nthread if nthread is not None else min(2, os.cpu_count() or 1)
        self._pool = ThreadPoolExecutor(workers) if workers > 1 and num_envs >= 32 * workers else None
        bounds = np.linspace(0, num_envs, workers + 1).astype(int)
        self._chunks = [slice(int(a), int(c)) for a, c in zip(bounds[:-1], bounds[1:])]
        self.vehicle_model = vehicle_model
        self.vehicle_spread = float(vehicle_spread)
        self._actuation = None
        if vehicle_model == "arducopter":
            t = self.world.time
            kwargs = {} if vehicle_params is None else {"params": vehicle_params}
            self._actuation = ArduCopterActuation((b, n), t.physics_step_s, self.world.uav.drag_1_s, t.substeps,
                                                  **kwargs)

    # ------------------------------------------------------------------ reset
    def reset(self, seed: int | None = None, scenes: list[Scene] | None = None) -> dict[str, np.ndarray]:
        """Start every slot on a new scene; `seed` fixes the whole scene sequence from here on.

        `scenes` (one per slot) flies given scenes instead, e.g. hand-built ones; later auto-resets draw
        from the scene source as usual.
        """
        if seed is not None:
            self.scenes.reseed(seed)
        if scenes is not None:
            self._check_scenes(scenes)
        self._reset_slots(np.arange(self.num_envs), scenes)
        self._loaded = True
        return self.observe()

    def _check_scenes(self, scenes: list[Scene]) -> None:
        if len(scenes) != self.num_envs:
            raise ValueError(f"scenes: need one per slot ({self.num_envs}), got {len(scenes)}")
        for k, s in enumerate(scenes):
            if (s.num_uavs, s.num_boxes) != (self.num_uavs, self.scenario.num_obstacles):
                raise ValueError(f"scenes[{k}] has {s.num_uavs} UAVs and {s.num_boxes} boxes; this env needs "
                                 f"{self.num_uavs} and {self.scenario.num_obstacles}")

    def _load_scenes(self, ids: np.ndarray, scenes: list[Scene]) -> None:
        """Put scenes[k] into slot ids[k]: physics, obstacles, targets, seeds (the UAVs' state is the caller's)."""
        self.physics.set_scenes(ids, scenes)
        if self._actuation is not None:
            for b in ids.tolist():
                self.physics.model(b).actuator_ctrlrange[:] = (-_ACTUATOR_RATIO_LIMIT, _ACTUATOR_RATIO_LIMIT)
        for b, scene in zip(ids.tolist(), scenes):
            self.obstacle_center[b], self.obstacle_half[b] = scene.obstacles(self.world)
            self.targets[b] = scene.targets_m
            self.scene_seeds[b] = -1 if scene.seed is None else scene.seed
            self.slot_scenes[b] = scene

    def _reset_slots(self, ids: np.ndarray, scenes: list[Scene] | None = None) -> None:
        scenes = self.scenes.draw(len(ids)) if scenes is None else scenes
        self._load_scenes(ids, scenes)
        for b, scene in zip(ids.tolist(), scenes):
            self.pos[b] = scene.starts_m
        self.vel[ids] = 0.0
        if self._actuation is not None:
            where = np.zeros(self.pos.shape[:2], bool)
            where[ids] = True
            self._actuation.reset(where, self.pos, self.vel)
            for b in ids.tolist() if self.vehicle_spread > 0 else ():  # each scene's draw follows its seed
                one = np.zeros_like(where)
                one[b] = True
                self._actuation.randomise(one, np.random.default_rng([int(self.scene_seeds[b]) + 1, 13]),
                                          self.vehicle_spread)
        self._update_obstacle_geometry(ids)
        self.dist[ids] = norm3(self.targets[ids] - self.pos[ids])
        self.arrived[ids] = False
        self.touching[ids] = False
        self.t[ids] = 0
        self.ep_return[ids] = 0.0
        self.ep_collisions[ids] = 0

    # ------------------------------------------------------------------ snapshots
    def snapshot(self) -> dict[str, np.ndarray]:
        """Copies of every slot's dynamic state, (B, ...) each: `restore` puts any of its rows back, in this
        env or in another of the same scenario (with the scenes those slots flew), and the flight goes on
        exactly as it would have from here to its episode's end (the next scene comes from the restoring
        env's own source) — for branching rollouts from states a rollout visited."""
        if self._actuation is not None:
            raise ConfigError("snapshot: the arducopter vehicle model's autopilot state is not captured")
        return {"physics": self.physics.get_state(), **{k: getattr(self, k).copy() for k in _DYNAMIC}}

    def restore(self, snap: dict[str, np.ndarray], rows: np.ndarray, scenes: list[Scene]) -> dict[str, np.ndarray]:
        """Slot k flies scenes[k] from the state snap[...][rows[k]] (one row per slot). Returns the observation."""
        if self._actuation is not None:
            raise ConfigError("restore: the arducopter vehicle model's autopilot state is not captured")
        rows = np.asarray(rows)
        if rows.shape != (self.num_envs,):
            raise ValueError(f"restore: need one snapshot row per slot ({self.num_envs}), got shape {rows.shape}")
        self._check_scenes(scenes)
        ids = np.arange(self.num_envs)
        self._load_scenes(ids, scenes)
        self.physics.set_state(snap["physics"][rows])
        for k in _DYNAMIC:
            getattr(self, k)[:] = snap[k][rows]
        self._update_obstacle_geometry()
        self._loaded = True
        return self.observe()

    def _update_obstacle_geometry(self, ids: np.ndarray | slice = slice(None)) -> None:
        pos = self.pos[ids]
        self.obstacle_offset[ids] = closest_point_on_boxes(pos, self.obstacle_center[ids], self.obstacle_half[ids]) - pos[..., None, :]
        self.obstacle_dist[ids] = norm3(self.obstacle_offset[ids])

    def observe(self) -> dict[str, np.ndarray]:
        return build_observation(self.pos, self.vel, self.targets, self.obstacle_center, self.obstacle_half,
                                 self._is_wall, self.world.sensing, self.obstacle_offset, self.obstacle_dist)

    def _touching_obstacles(self, sl: slice, sub_pos: np.ndarray) -> np.ndarray:
        """(b, N): contact with an obstacle or wall at any sub-step of the step just taken, scenes `sl`.

        Only obstacles within reach are tested: the distance to a box is 1-Lipschitz in position, so a
        box whose distance at the step's start exceeds r + (largest sub-step displacement) cannot be touched.
        This is exact, not a heuristic, and skips ~all of the (B, S, N, M) work.
        """
        radius = self.world.uav.radius_m
        reach = norm3(sub_pos - self.pos[sl][:, None]).max(axis=1) + radius  # (b, N)
        bi, ii, jj = np.nonzero(self.obstacle_dist[sl] <= reach[..., None])
        touching = np.zeros(reach.shape, bool)
        if len(bi):
            p = sub_pos[bi, :, ii]  # (T, S, 3)
            c, h = self.obstacle_center[sl][bi, jj][:, None], self.obstacle_half[sl][bi, jj][:, None]
            closest = np.maximum(c - h, np.minimum(p, c + h))
            hit = (norm3(closest - p) - radius <= 0.0).any(axis=1)
            touching[bi[hit], ii[hit]] = True
        return touching

    # ------------------------------------------------------------------ step
    def step(self, actions: np.ndarray) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, StepInfo]:
        """actions (B, N, 3) acceleration ratios (clipped to [-1, 1]) -> obs, rewards (B, N), dones (B,), info."""
        if not self._loaded:
            raise RuntimeError("call reset() before step()")
        actions = np.asarray(actions, dtype=np.float64)
        if actions.shape != (self.num_envs, self.num_uavs, 3):
            raise ValueError(f"actions must have shape {(self.num_envs, self.num_uavs, 3)}, got {actions.shape}")
        actions = np.clip(np.nan_to_num(actions, nan=0.0), -1.0, 1.0)
        if self._actuation is not None:  # the autopilot between the policy and the physics
            a_max = self.world.uav.accel_max_m_s2
            thrust = self._actuation.thrust(a_max * actions, self.pos, self.vel)
            actions = np.clip(thrust / a_max, -_ACTUATOR_RATIO_LIMIT, _ACTUATOR_RATIO_LIMIT)
        sub_pos, sub_vel = self.physics.step(actions)  # (B, S, N, 3)
        if self._pool is None:
            parts = [self._advance(slice(None), sub_pos, sub_vel)]
        else:  # numpy releases the GIL: the scenes' post-physics work splits across threads
            parts = list(self._pool.map(lambda sl: self._advance(sl, sub_pos[sl], sub_vel[sl]), self._chunks))
        terms = {k: np.concatenate([p[0][k] for p in parts]) for k in reward_fn.TERMS}
        rewards, events, min_clear = (np.concatenate([p[i] for p in parts]) for i in (1, 2, 3))
        obs = {k: np.concatenate([p[4][k] for p in parts]) for k in OBSERVATION_KEYS}
        self.t += 1
        truncated = self.t >= self.world.time.episode_steps

        info = StepInfo(reward_terms=terms, collision_events=events, min_clearance_m=min_clear,
                        arrived=self.arrived.copy(), truncated=truncated, final_observation=None,
                        episodes=None, positions_m=self.pos.copy())
        done_ids = np.flatnonzero(truncated)
        if len(done_ids):
            info.final_observation = obs
            info.episodes = EpisodeStats(returns=self.ep_return[done_ids].copy(),
                                         collisions=self.ep_collisions[done_ids].copy(),
                                         arrived=self.arrived[done_ids].copy(),
                                         scene_seeds=self.scene_seeds[done_ids].copy())
            ep = info.episodes
            self.scenes.report(ep.scene_seeds, 1.0 - (ep.arrived & (ep.collisions == 0)).mean(axis=1))
            self._reset_slots(done_ids)
            obs = self.observe()
        return obs, rewards, truncated.copy(), info

    def _advance(self, sl: slice, sub_pos: np.ndarray, sub_vel: np.ndarray):
        """Collision events, reward terms and observation of scenes `sl` after their physics step.

        Updates the state of those scenes in place; returns (terms, rewards, events, min clearance, obs).
        """
        radius = self.world.uav.radius_m
        # contact at any sub-step; an event is the onset of contact after a step without contact
        touching = self._touching_obstacles(sl, sub_pos)
        self.pos[sl], self.vel[sl] = sub_pos[:, -1], sub_vel[:, -1]
        self._update_obstacle_geometry(sl)
        min_clear = self.obstacle_dist[sl].min(axis=-1) - radius  # (b, N), end of step
        if self.num_uavs > 1:
            clear_uav = uav_clearance(sub_pos, radius).min(axis=-1)  # (b, S, N)
            touching |= (clear_uav <= 0.0).any(axis=1)
            min_clear = np.minimum(min_clear, clear_uav[:, -1])
        events = (touching & ~self.touching[sl]).astype(np.int64)
        self.touching[sl] = touching

        pos, vel, targets = self.pos[sl], self.vel[sl], self.targets[sl]
        terms = reward_fn.reward_terms(pos_m=pos, vel_m_s=vel, target_m=targets, prev_dist_m=self.dist[sl],
                                       arrived_before=self.arrived[sl], collision_events=events,
                                       min_clearance_m=min_clear, cfg=self.world.reward)
        rewards = reward_fn.weighted_sum(terms, self.world.reward)
        self.dist[sl] = norm3(targets - pos)
        self.arrived[sl] |= self.dist[sl] < self.world.reward.d_min_m
        self.ep_return[sl] += rewards
        self.ep_collisions[sl] += events
        obs = build_observation(pos, vel, targets, self.obstacle_center[sl], self.obstacle_half[sl], self._is_wall,
                                self.world.sensing, self.obstacle_offset[sl], self.obstacle_dist[sl])
        return terms, rewards, events, min_clear, obs

    def close(self) -> None:
        self.physics.close()
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None

    def __enter__(self) -> "BatchedEnv":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class MultiUAVEnv(ParallelEnv):
    """PettingZoo ParallelEnv over one scene: agents "uav_0" … "uav_{N-1}".

    Each agent observes a Dict space {ego, nodes, edges, mask} (DESIGN §5) and acts with a Box(-1, 1, (3,))
    of acceleration ratios. `infos[agent]["reward_terms"]` holds the seven unweighted reward terms.
    Each `reset(seed=s)` flies the scene of seed s (no seed: the next scene of the current sequence).
    """

    metadata = {"name": "flightgnn_multi_uav_v0", "render_modes": []}

    def __init__(self, scenario: str | ScenarioConfig = "hard", backend: str = "mujoco", *,
                 world: WorldConfig | None = None, **scenario_overrides):
        self._core = BatchedEnv(scenario, num_envs=1, backend=backend, world=world, nthread=1, **scenario_overrides)
        n = self._core.num_uavs
        self.possible_agents = [f"uav_{i}" for i in range(n)]
        self.agents: list[str] = []
        k = self._core.world.sensing.num_slots
        inf = np.float32(np.inf)
        self._observation_space = spaces.Dict({
            "ego": spaces.Box(-inf, inf, (F_EGO,), np.float32),
            "nodes": spaces.Box(-inf, inf, (k, F_NODE), np.float32),
            "edges": spaces.Box(-inf, inf, (k, F_EDGE), np.float32),
            "mask": spaces.MultiBinary(k),
        })
        self._action_space = spaces.Box(-1.0, 1.0, (3,), np.float32)
        self.observation_spaces = {a: self._observation_space for a in self.possible_agents}
        self.action_spaces = {a: self._action_space for a in self.possible_agents}

    @property
    def core(self) -> BatchedEnv:
        return self._core

    def observation_space(self, agent: str) -> spaces.Space:
        return self._observation_space

    def action_space(self, agent: str) -> spaces.Space:
        return self._action_space

    def _per_agent(self, obs: dict[str, np.ndarray]) -> dict[str, dict[str, np.ndarray]]:
        return {a: {"ego": obs["ego"][0, i], "nodes": obs["nodes"][0, i], "edges": obs["edges"][0, i],
                    "mask": obs["mask"][0, i].astype(np.int8)} for i, a in enumerate(self.possible_agents)}

    def reset(self, seed: int | None = None, options: dict | None = None):
        obs = self._core.reset(seed=seed)
        self.agents = list(self.possible_agents)
        infos = {a: {"scene_seed": int(self._core.scene_seeds[0])} for a in self.agents}
        return self._per_agent(obs), infos

    def step(self, actions: dict[str, np.ndarray]):
        if not self.agents:
            raise RuntimeError("episode is over: call reset()")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"missing actions for agents {missing}")
        u = np.stack([np.asarray(actions[a], np.float64).reshape(3) for a in self.possible_agents])[None]
        obs_next, rewards, dones, info = self._core.step(u)
        truncated = bool(dones[0])
        obs = self._per_agent(info.final_observation if truncated else obs_next)  # not the auto-reset one
        rew = {a: float(rewards[0, i]) for i, a in enumerate(self.possible_agents)}
        infos = {
            a: {
                "reward_terms": {k: float(v[0, i]) for k, v in info.reward_terms.items()},
                "collision_events": int(info.collision_events[0, i]),
                "min_clearance_m": float(info.min_clearance_m[0, i]),
                "arrived": bool(info.arrived[0, i]),
            }
            for i, a in enumerate(self.possible_agents)
        }
        terminations = {a: False for a in self.possible_agents}
        truncations = {a: truncated for a in self.possible_agents}
        if truncated:
            self.agents = []
        return obs, rew, terminations, truncations, infos

    def state(self) -> np.ndarray:
        """Global state for a centralised critic: positions, velocities and targets of all UAVs (flat)."""
        c = self._core
        return np.concatenate([c.pos[0].ravel(), c.vel[0].ravel(), c.targets[0].ravel()]).astype(np.float32)

    @property
    def state_space(self) -> spaces.Box:
        n = self._core.num_uavs
        return spaces.Box(-np.inf, np.inf, (9 * n,), np.float32)

    def close(self) -> None:
        self._core.close()
