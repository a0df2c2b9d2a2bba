"""SHAC: short-horizon actor-critic through a differentiable model of the world (Xu et al. 2022, "Accelerated
Policy Learning with Parallel Differentiable Simulation") — an experiment of the learning issue.

PPO's gradient is a likelihood ratio of sampled flights, and before a collision those flights' advantages
hardly depend on the action's noise (README, "Where PPO's signal goes"). Here the actor's gradient is the
reward's own: the world is a torch model, the actor flies it for H control steps, and the loss is

    L(theta) = -(1/H) mean_i [ sum_{t<H} gamma^t r_t + gamma^H V(o_H) ],

back-propagated through the dynamics, the observation and the reward into every action of the window;
the critic V, fitted by TD(lambda) to the model's rewards, carries what lies beyond the window and the terms
that have no gradient. Then the state is detached and the next window starts there.

The model is DESIGN's world: the dynamics of `flightgnn.dynamics` (MuJoCo's Euler step, implicit in the
drag), the observation of `flightgnn.observation` and Table 1's reward of `flightgnn.reward`, in float64.
Where no UAV touches anything it equals `BatchedEnv` (tested); a contact is inelastic by default (`resolve_contacts`:
the UAV slides along the face where MuJoCo's soft contact bounces it a little), and the collision event is
paid at the onset of contact, as in the environment. The indicator terms (arrival, wait, time, collision) enter as constants:
only movement, orientation and safety have a gradient. Scenes come from `BatchedEnv`'s generator; the
trained actor is an ordinary checkpoint, evaluated in MuJoCo.

Two options change the learner's signal, never the world or its reward. `cost_to_go_shaping` adds the
potential-based shaping of the scene's cost-to-go (privileged, training only), whose window sum telescopes to
w (c(s_0) - gamma^H c(s_H)). A critic fitted to the shaped returns learns V + w c-hat(o), so the actor's
gradient keeps only -w gamma^H grad (c - c-hat)(s_H), the part of the way round the critic cannot tell from
the observation; with `shaping_in_critic = False` the critic fits Table 1's returns and the actor gets all
of -w gamma^H grad c(s_H) (a guide at each window's end, no longer policy-invariant).
`collision_surrogate_m` gives the collision event the gradient of its penetration (straight-through).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from flightgnn.checkpoint import load_checkpoint, save_checkpoint
from flightgnn.config import SensingConfig, WorldConfig
from flightgnn.cost_to_go import CostToGo, CostToGoCache
from flightgnn.env import BatchedEnv
from flightgnn.evaluate import EVAL_SEED_BASE
from flightgnn.nets import ModelConfig, build_actor, build_critic
from flightgnn.observation import EDGE_COLUMNS, F_NODE

def _norm(v: torch.Tensor) -> torch.Tensor:
    """Euclidean norm over the last axis with a finite gradient at 0."""
    return torch.sqrt((v * v).sum(-1) + 1e-18)


def _to_boxes(pos: torch.Tensor, center: torch.Tensor, half: torch.Tensor) -> torch.Tensor:
    """Offsets from each UAV to each box's closest point: pos (..., B, N, 3), center / half (B, M, 3) ->
    (..., B, N, M, 3) (geometry.closest_point_on_boxes minus the position, in torch)."""
    p = pos[..., :, :, None, :]
    return torch.maximum((center - half)[:, None], torch.minimum(p, (center + half)[:, None])) - p


def _pick(x: torch.Tensor, j: torch.Tensor) -> torch.Tensor:
    """x (B, N, M, 3) at the slots j (B, N, k) along M -> (B, N, k, 3)."""
    return torch.gather(x, 2, j[..., None].expand(-1, -1, -1, 3))


def observe(pos: torch.Tensor, vel: torch.Tensor, target: torch.Tensor, center: torch.Tensor, half: torch.Tensor,
            is_wall: torch.Tensor, sensing: SensingConfig) -> dict[str, torch.Tensor]:
    """`flightgnn.observation.build_observation` in torch, differentiable in pos and vel.

    pos, vel, target (B, N, 3); center, half (B, M, 3); is_wall (M,) bool. Returns float32 ego (B, N, 6),
    nodes (B, N, K, F_NODE), edges (B, N, K, 7) and a bool mask (B, N, K)."""
    b, n = pos.shape[:2]
    ku, ko, radius, k = sensing.max_uavs, sensing.max_obstacles, sensing.radius_m, sensing.num_slots
    goal = target - pos
    parts, masks = [], []

    ku_eff = min(ku, n - 1)
    if ku_eff > 0:
        rel = pos[:, None, :, :] - pos[:, :, None, :]  # [b, i, j] = p_j - p_i
        dist = _norm(rel) + torch.diag(torch.full((n,), math.inf, dtype=pos.dtype))
        d, j = torch.topk(dist, ku_eff, dim=-1, largest=False, sorted=True)  # (B, N, ku)
        other = lambda x: _pick(x[:, None].expand(b, n, n, 3), j)  # noqa: E731  (UAV j's own vector)
        block = torch.cat([torch.ones_like(d)[..., None], torch.zeros(b, n, ku_eff, 3, dtype=pos.dtype),
                           _pick(rel, j), other(vel) - vel[:, :, None, :], other(goal), d[..., None]], dim=-1)
        parts.append(block)
        masks.append(d <= radius)
        if ku_eff < ku:
            parts.append(torch.zeros(b, n, ku - ku_eff, F_NODE, dtype=pos.dtype))
            masks.append(torch.zeros(b, n, ku - ku_eff, dtype=torch.bool))
    else:
        parts.append(torch.zeros(b, n, ku, F_NODE, dtype=pos.dtype))
        masks.append(torch.zeros(b, n, ku, dtype=torch.bool))

    offset = _to_boxes(pos, center, half)
    dist_o = _norm(offset)  # (B, N, M)
    ko_eff = min(ko, center.shape[1])
    d, j = torch.topk(dist_o, ko_eff, dim=-1, largest=False, sorted=True)  # (B, N, ko)
    wall = is_wall[j].to(pos.dtype)  # (B, N, ko)
    halves = _pick(half[:, None].expand(b, n, -1, 3), j)
    block = torch.cat([torch.zeros_like(d)[..., None], (1 - wall)[..., None], wall[..., None],
                       torch.zeros_like(d)[..., None], _pick(offset, j),
                       (-vel)[:, :, None, :].expand(-1, -1, ko_eff, -1), halves * (1 - wall)[..., None], d[..., None]],
                      dim=-1)
    parts.append(block)
    masks.append(d <= radius)
    if ko_eff < ko:
        parts.append(torch.zeros(b, n, ko - ko_eff, F_NODE, dtype=pos.dtype))
        masks.append(torch.zeros(b, n, ko - ko_eff, dtype=torch.bool))

    tgt = torch.cat([torch.zeros(b, n, 3, dtype=pos.dtype), torch.ones(b, n, 1, dtype=pos.dtype), goal, -vel,
                     torch.zeros(b, n, 3, dtype=pos.dtype), _norm(goal)[..., None]], dim=-1)
    parts.append(tgt[:, :, None])
    masks.append(torch.ones(b, n, 1, dtype=torch.bool))
    mask = torch.cat(masks, dim=2)
    nodes = (torch.cat(parts, dim=2) * mask[..., None]).float()
    return {"ego": torch.cat([goal, vel], dim=-1).float(), "nodes": nodes, "edges": nodes[..., list(EDGE_COLUMNS)],
            "mask": mask}


@dataclass
class ModelState:
    """The model's state of B scenes of N UAVs (torch, float64), and the scenes' fixed geometry."""

    pos: torch.Tensor  # (B, N, 3)
    vel: torch.Tensor
    dist: torch.Tensor  # (B, N) distance to the target after the last step
    arrived: torch.Tensor  # (B, N) bool
    touching: torch.Tensor  # (B, N) bool: in contact during the last step
    target: torch.Tensor  # (B, N, 3)
    center: torch.Tensor  # (B, M, 3) boxes and walls
    half: torch.Tensor
    is_wall: torch.Tensor  # (M,) bool

    @classmethod
    def of(cls, env: BatchedEnv) -> "ModelState":
        """The state of `env`'s scenes as they are now (after a reset)."""
        t = lambda x: torch.tensor(np.asarray(x, np.float64))  # noqa: E731  (a copy: the env overwrites its arrays)
        return cls(t(env.pos), t(env.vel), t(env.dist), torch.as_tensor(env.arrived.copy()),
                   torch.as_tensor(env.touching.copy()), t(env.targets), t(env.obstacle_center),
                   t(env.obstacle_half), torch.as_tensor(np.asarray(env._is_wall, bool)))

    def detached(self) -> "ModelState":
        return ModelState(self.pos.detach(), self.vel.detach(), self.dist.detach(), self.arrived, self.touching,
                          self.target, self.center, self.half, self.is_wall)

    def observe(self, sensing: SensingConfig) -> dict[str, torch.Tensor]:
        return observe(self.pos, self.vel, self.target, self.center, self.half, self.is_wall, sensing)


def clearance(pos: torch.Tensor, state: ModelState, radius: float) -> torch.Tensor:
    """c_min of DESIGN §4: (..., B, N, 3) positions -> (..., B, N) smallest clearance to a box, wall or UAV."""
    c = (_norm(_to_boxes(pos, state.center, state.half)) - radius).amin(-1)
    n = pos.shape[-2]
    if n > 1:
        pair = _norm(pos[..., None, :, :] - pos[..., :, None, :]) - 2 * radius
        pair = pair + torch.diag(torch.full((n,), math.inf, dtype=pos.dtype))
        c = torch.minimum(c, pair.amin(-1))
    return c


def resolve_contacts(pos: torch.Tensor, vel: torch.Tensor, state: ModelState, radius: float,
                     restitution: float = 0.0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Inelastic contact: a UAV that penetrates a box, wall or another UAV is moved back onto its surface
    along the normal and loses its velocity into it (it slides; with restitution e > 0 it bounces back
    with e times that velocity). (pos, vel, touching (B, N) bool: clearance
    <= 0 at this physics step.) MuJoCo's soft contact bounces a little instead; flights that touch nothing
    are unchanged. Between two UAVs each moves back half the overlap and loses its own velocity towards the
    other (not the relative velocity: a simplification for contacts the policy is meant to avoid anyway).
    Also returns the deepest penetration (B, N) before the push, in metres, with its gradient."""
    away = -_to_boxes(pos, state.center, state.half)  # (B, N, M, 3) from each box's closest point
    dist = _norm(away)
    normal, depth = away / dist[..., None].clamp(min=1e-9), radius - dist  # outward; > 0: penetration
    n_uav = pos.shape[1]
    if n_uav > 1:
        rel = pos[:, :, None, :] - pos[:, None, :, :]  # [b, i, j] = p_i - p_j, away from j
        d = _norm(rel) + torch.diag(torch.full((n_uav,), math.inf, dtype=pos.dtype))
        normal = torch.cat([normal, rel / d[..., None]], dim=2)
        depth = torch.cat([depth, 0.5 * (2 * radius - d)], dim=2)  # each UAV moves half the overlap
    touching = (depth >= 0.0).any(-1)
    push = depth.clamp(min=0.0)[..., None]
    deepest = push[..., 0].amax(-1)
    if not bool((push > 0).any()):
        return pos, vel, touching, deepest
    inward = ((vel[:, :, None, :] * normal).sum(-1, keepdim=True)).clamp(max=0.0) * (push > 0)
    return pos + (push * normal).sum(2), vel - (1.0 + restitution) * (inward * normal).sum(2), touching, deepest


def step(state: ModelState, u: torch.Tensor, world: WorldConfig, contacts: bool = True,
         collision_surrogate_m: float = 0.0, restitution: float = 0.0) -> tuple[ModelState, torch.Tensor, dict]:
    """One control step of the model under acceleration ratios u (B, N, 3): (next state, reward (B, N),
    unweighted terms). The reward is Table 1's, as `BatchedEnv.step` computes it for a flight without contact.
    contacts=False: boxes, walls and UAVs do not block (a UAV passes through; contact still counts);
    restitution: see `resolve_contacts`.

    The collision event is an indicator, without a gradient. collision_surrogate_m = delta > 0 gives it one
    (contacts only): its value stays exact, its gradient is that of penalty x (the deepest overshoot of one
    physics sub-step into a box, a wall or the half-overlap with a UAV, before the push) / delta at the event's
    step: a straight-through estimate that prices how deep the hit goes; a near miss gets nothing."""
    if collision_surrogate_m and not contacts:
        raise ValueError("collision_surrogate_m needs contacts (it prices the penetration the contact resolves)")
    h, k, a_max = world.time.physics_step_s, world.uav.drag_1_s, world.uav.accel_max_m_s2
    radius, cfg = world.uav.radius_m, world.reward
    accel = a_max * u.clamp(-1.0, 1.0).to(state.pos.dtype)
    pos, vel, touching = state.pos, state.vel, torch.zeros_like(state.arrived)
    penetration = torch.zeros_like(state.dist)
    for _ in range(world.time.substeps):
        vel = (vel + h * accel) / (1.0 + h * k)
        pos = pos + h * vel
        if contacts:
            pos, vel, touched, deepest = resolve_contacts(pos, vel, state, radius, restitution)
            penetration = torch.maximum(penetration, deepest)
        else:
            with torch.no_grad():
                touched = clearance(pos, state, radius) <= 0.0
        touching = touching | touched
    c_end = clearance(pos, state, radius)
    to_target = state.target - pos
    dist = _norm(to_target)
    speed = _norm(vel)
    at = dist < cfg.d_min_m
    cos = (vel * to_target).sum(-1) / torch.clamp(speed * dist, min=1e-12)
    events = (touching & ~state.touching).to(pos.dtype)
    if collision_surrogate_m > 0.0:
        events = events + events * (penetration - penetration.detach()) / collision_surrogate_m
    terms = {
        "arrival": cfg.arrival_bonus * (at & ~state.arrived).to(pos.dtype),
        "movement": state.dist - dist,
        "orientation": torch.where((speed > 1e-6) & ~at, cos, torch.zeros_like(cos)),
        "time": -cfg.time_penalty * (~at).to(pos.dtype),
        "wait": cfg.wait_bonus * at.to(pos.dtype),
        "collision": -cfg.collision_penalty * events,
        "safety": -torch.clamp((cfg.d_safe_m - c_end) / cfg.d_safe_m, min=0.0),
    }
    reward = sum(getattr(cfg.weights, name) * value for name, value in terms.items())
    nxt = ModelState(pos, vel, dist, state.arrived | at, touching, state.target, state.center, state.half,
                     state.is_wall)
    return nxt, reward, terms


class CostToGoField:
    """The scenes' cost-to-go fields (`flightgnn.cost_to_go`) in torch: c (B, N) of each UAV in its own field,
    interpolated trilinearly as `CostToGo.at` does, with the gradient in the positions."""

    def __init__(self, fields: list[CostToGo]):
        first = fields[0]
        self.values = torch.tensor(np.stack([f.fields for f in fields]), dtype=torch.float64)  # (B, N, X, Y, Z)
        self.low, self.scale = torch.tensor(first.low), first.voxel / first.spacing
        self.voxel, self.size = first.voxel, torch.tensor(self.values.shape[2:], dtype=torch.float64)

    def at(self, pos: torch.Tensor) -> torch.Tensor:
        """pos (B, N, 3) -> (B, N)."""
        b, n = pos.shape[:2]
        lattice = ((pos - self.low) / self.voxel - 0.5) * self.scale  # (B, N, 3) in lattice index units
        grid = (2 * lattice / (self.size - 1) - 1).flip(-1)  # grid_sample's (z, y, x) order, in [-1, 1]
        sampled = torch.nn.functional.grid_sample(self.values.reshape(b * n, 1, *self.values.shape[2:]),
                                                  grid.reshape(b * n, 1, 1, 1, 3), mode="bilinear",
                                                  padding_mode="border", align_corners=True)
        return sampled.reshape(b, n)


@dataclass
class ShacConfig:
    """What a SHAC run trains on and how (the world is the scenario's, unchanged)."""

    scenario: str = "easy"
    scenario_overrides: dict = field(default_factory=dict)  # e.g. {"num_uavs": 1}: a ladder rung
    model: dict = field(default_factory=dict)  # ModelConfig fields of the EC actor and critic
    total_steps: int = 1_000_000  # environment steps (scene-steps) flown in the model
    num_envs: int = 64
    horizon: int = 25  # H, control steps per window (a divisor of the episode's 250)
    gamma: float = 0.99
    lam: float = 0.95  # the critic's TD(lambda)
    actor_lr: float = 3e-4
    critic_lr: float = 1e-3
    critic_iters: int = 8  # full-batch critic steps per window
    grad_clip: float = 1.0
    value_scale: float = 100.0  # the critic predicts returns / value_scale
    contacts: bool = True  # False: the model's boxes do not block (a UAV flies through them)
    restitution: float = 0.0  # e > 0: a contact bounces the UAV back with e times its velocity into the face
    collision_surrogate_m: float = 0.0  # delta > 0: the collision event's gradient is that of its penetration / delta
    cost_to_go_shaping: float = 0.0  # w > 0: the learner's reward gains F = w (c(s) - gamma c(s')), c each UAV's
    # cost-to-go through its scene (privileged, training only; potential-based, Ng et al. 1999)
    shaping_in_critic: bool = True  # the critic fits the shaped returns (False: Table 1's; the shaping is the actor's)
    init_from: str | None = None  # a SHAC run's final.pt whose actor and critic this run starts from (a curriculum)
    seed: int = 0
    threads: int = 2


def _td_lambda(rewards: torch.Tensor, values: torch.Tensor, gamma: float, lam: float) -> torch.Tensor:
    """TD(lambda) targets (H, B, N) of a window's rewards (H, B, N) and values (H + 1, B, N), bootstrapped."""
    out, ret = torch.empty_like(rewards), values[-1]
    for t in reversed(range(rewards.shape[0])):
        ret = rewards[t] + gamma * ((1 - lam) * values[t + 1] + lam * ret)
        out[t] = ret
    return out


OBS_KEYS = ("ego", "nodes", "edges", "mask")


@dataclass
class Window:
    """One window of H control steps flown in the model: the actor's loss (with its graph) and what the critic
    fits and the log reports."""

    loss: torch.Tensor  # -(1/H) mean [sum_t gamma^t r_t + gamma^H V(o_H)] / value_scale
    state: ModelState  # after the window (still attached to the graph)
    obs: dict[str, torch.Tensor]  # (H + 1, B, N, ...) detached observations o_0 .. o_H
    rewards: torch.Tensor  # (H, B, N) detached: the learner's (shaped, with cost_to_go_shaping)
    world_rewards: torch.Tensor  # (H, B, N) detached: Table 1's
    events: torch.Tensor  # (B, N) bool: a collision event in the window


def fly_window(actor: torch.nn.Module, critic: torch.nn.Module, state: ModelState, world: WorldConfig,
               cfg: ShacConfig, gen: torch.Generator, ctg: CostToGoField | None = None) -> Window:
    """Fly H steps from `state` with the actor's reparameterised samples u = mu + sigma eps; the loss's
    gradient reaches every action through the dynamics, the observation and the reward, and through V at the
    end (whose own weights are frozen here). With `ctg`, the learner's reward is shaped by it
    (cfg.cost_to_go_shaping)."""
    obs, rewards, world_rewards, total = [], [], [], 0.0
    events = torch.zeros_like(state.arrived)
    c_before = ctg.at(state.pos) if ctg is not None else None
    for t in range(cfg.horizon):
        o = state.observe(world.sensing)
        obs.append({key: o[key].detach() for key in OBS_KEYS})
        mean, log_std = actor.dist(*[o[key] for key in OBS_KEYS])
        u = mean + log_std.exp() * torch.randn(mean.shape, generator=gen)
        before = state.touching
        state, r, _ = step(state, u, world, cfg.contacts, cfg.collision_surrogate_m, cfg.restitution)
        world_rewards.append(r.detach())
        if ctg is not None:
            c_after = ctg.at(state.pos)
            r = r + cfg.cost_to_go_shaping * (c_before - cfg.gamma * c_after)
            c_before = c_after
        total = total + cfg.gamma ** t * r
        rewards.append(r.detach())
        events |= state.touching & ~before
    o_end = state.observe(world.sensing)
    obs.append({key: o_end[key].detach() for key in OBS_KEYS})
    critic.requires_grad_(False)
    v_end = critic(*[o_end[key] for key in OBS_KEYS]) * cfg.value_scale
    critic.requires_grad_(True)
    loss = -(total + cfg.gamma ** cfg.horizon * v_end).mean() / (cfg.horizon * cfg.value_scale)
    return Window(loss, state, {key: torch.stack([x[key] for x in obs]) for key in OBS_KEYS},
                  torch.stack(rewards), torch.stack(world_rewards), events)


def fit_critic(critic: torch.nn.Module, opt: torch.optim.Optimizer, w: Window, cfg: ShacConfig) -> float:
    """`critic_iters` full-batch steps of V(o_t) towards the window's TD(lambda) targets (in value_scale units)
    of the learner's rewards, or of Table 1's where the shaping stays out of the critic."""
    inputs = [w.obs[key][:-1] for key in OBS_KEYS]
    rewards = w.rewards if cfg.shaping_in_critic else w.world_rewards
    with torch.no_grad():
        values = critic(*[w.obs[key] for key in OBS_KEYS]).double() * cfg.value_scale
        targets = _td_lambda(rewards, values, cfg.gamma, cfg.lam) / cfg.value_scale
    for _ in range(cfg.critic_iters):
        loss = (critic(*inputs).double() - targets).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(critic.parameters(), cfg.grad_clip)
        opt.step()
    return float(loss.detach())


def train(cfg: ShacConfig, out: Path, log: Callable[[str], None] = print) -> dict:
    """Train an EC actor by SHAC in the model; writes OUT/final.pt (a checkpoint `flightgnn evaluate` reads)
    and OUT/progress.csv (one row per batch of episodes). Returns the last row."""
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    out.mkdir(parents=True, exist_ok=True)
    model_cfg = ModelConfig(algo="ec-informappo", **cfg.model)
    if model_cfg.memory or model_cfg.velocity_gain or model_cfg.sde or model_cfg.std_head:
        raise ValueError("shac trains the feed-forward EC actor whose action is its Gaussian's sample (no memory, "
                         "velocity_gain, sde or std_head)")
    actor, critic = build_actor(model_cfg), build_critic(model_cfg)
    if cfg.init_from is not None:
        start_from = load_checkpoint(cfg.init_from)
        if "critic" not in start_from or start_from["model"] != model_cfg.to_dict():
            raise ValueError(f"init_from {cfg.init_from}: not a SHAC checkpoint of this network ({model_cfg.to_dict()})")
        actor.load_state_dict(start_from["actor"])
        critic.load_state_dict(start_from["critic"])
    a_opt = torch.optim.Adam(actor.parameters(), lr=cfg.actor_lr)
    c_opt = torch.optim.Adam(critic.parameters(), lr=cfg.critic_lr)
    gen = torch.Generator().manual_seed(cfg.seed)
    if not cfg.cost_to_go_shaping >= 0.0:
        raise ValueError(f"cost_to_go_shaping must be >= 0, got {cfg.cost_to_go_shaping!r}")
    if not 0.0 <= cfg.restitution <= 1.0:
        raise ValueError(f"restitution must be in [0, 1], got {cfg.restitution!r}")
    if not cfg.collision_surrogate_m >= 0.0 or (cfg.collision_surrogate_m and not cfg.contacts):
        raise ValueError(f"collision_surrogate_m must be >= 0 and needs contacts, got {cfg.collision_surrogate_m!r}")
    steps, batch, row = 0, 0, {}
    start = time.perf_counter()
    with BatchedEnv(cfg.scenario, num_envs=cfg.num_envs, nthread=1, **cfg.scenario_overrides) as env:
        world, episode = env.world, env.world.time.episode_steps
        if episode % cfg.horizon:
            raise ValueError(f"horizon ({cfg.horizon}) must divide the episode's {episode} steps")
        first = cfg.seed * 1000  # training scenes as train.py's, one per slot and episode, below the evaluation seeds
        if first + cfg.num_envs * math.ceil(cfg.total_steps / (cfg.num_envs * episode)) > EVAL_SEED_BASE:
            raise ValueError(f"seed {cfg.seed} with {cfg.total_steps:,} steps would train on evaluation scenes")
        fields = ("step", "batch", "wall_s", "ep_reward", "success_rate", "collision_rate", "arrival_rate",
                  "actor_loss", "critic_loss", "action_std", "grad_norm")
        with open(out / "progress.csv", "w") as f:
            f.write(",".join(fields) + "\n")
        env.reset(seed=first)
        fields_of = CostToGoCache(world, capacity=cfg.num_envs) if cfg.cost_to_go_shaping else None
        while steps < cfg.total_steps:
            state = ModelState.of(env)
            ctg = CostToGoField(fields_of.fields(env)) if fields_of is not None else None
            ep_return = torch.zeros(state.dist.shape, dtype=torch.float64)
            collided = torch.zeros_like(state.arrived)
            a_losses, c_losses, norms = [], [], []
            for _ in range(episode // cfg.horizon):
                w = fly_window(actor, critic, state, world, cfg, gen, ctg)
                a_opt.zero_grad()
                w.loss.backward()
                norms.append(float(torch.nn.utils.clip_grad_norm_(actor.parameters(), cfg.grad_clip)))
                a_opt.step()
                a_losses.append(float(w.loss.detach()))
                c_losses.append(fit_critic(critic, c_opt, w, cfg))
                ep_return += w.world_rewards.sum(0)
                collided |= w.events
                state = w.state.detached()
            steps += cfg.num_envs * episode
            batch += 1
            row = {"step": steps, "batch": batch, "wall_s": round(time.perf_counter() - start, 1),
                   "ep_reward": float(ep_return.mean()),
                   "success_rate": float((state.arrived & ~collided).double().mean()),
                   "collision_rate": float(collided.double().mean()), "arrival_rate": float(state.arrived.double().mean()),
                   "actor_loss": float(np.mean(a_losses)), "critic_loss": float(np.mean(c_losses)),
                   "action_std": float(actor.log_std.detach().exp().mean()), "grad_norm": float(np.median(norms))}
            with open(out / "progress.csv", "a") as f:
                f.write(",".join(f"{row[k]:.6g}" if isinstance(row[k], float) else str(row[k]) for k in fields) + "\n")
            log(f"step {steps:,} reward {row['ep_reward']:.1f} success {row['success_rate']:.2f} "
                f"collisions {row['collision_rate']:.2f} arrival {row['arrival_rate']:.2f} std {row['action_std']:.2f}")
            env.reset()  # the next batch of scenes
            save_checkpoint(out / "final.pt", {"algo": "ec-informappo", "model": model_cfg.to_dict(),
                                               "actor": actor.state_dict(), "critic": critic.state_dict(), "step": steps,
                                               "train_config": {"shac": asdict(cfg)}})
    return row
