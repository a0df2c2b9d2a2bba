"""Vine advantages: branch short rollouts from states the rollout visited, with common random numbers.

Schulman et al. 2015 (TRPO, §5.2 "vine"): from a state s_t of the rollout, fly several actions and compare
what follows, with the same random numbers after the branch, so that the difference of the returns is the
difference the action made and not the noise of the flights that followed. Here two actions per state,
antithetic around the policy's mean, a = mu(s) +- sigma xi, each followed for H control steps by the policy
with the same noise draws in both branches, and bootstrapped by the critic:

    G_+- = sum_{h<H} gamma^h r_h + gamma^H V(s_H),    A_+ = (G_+ - G_-) / 2 = -A_-.

Why: before a collision PPO's GAE advantage of a sampled action is dominated by whether the flight that
followed happened to hit (README, "Where PPO's signal goes": correlation +0.002 with the noise that would have
avoided it), and no baseline of the observation removes that. The pair's difference does: same state, same
later noise, only the action differs. Branch states are drawn where a UAV is within `near_m` of a box, wall
or UAV (where avoidance is decided); every branch step is an environment step and counts in the budget.
With several UAVs in a scene all of them deviate together, so a UAV's A also carries its neighbours'
deviations (zero-mean, extra variance): "only the action differs" holds per scene; measured on one UAV only.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

from flightgnn import mappo
from flightgnn.env import BatchedEnv
from flightgnn.geometry import uav_clearance
from flightgnn.observation import OBSERVATION_KEYS
from flightgnn.scene import Scene


@dataclass
class VineBatch:
    """Branch samples, pairs interleaved (+, -), [2M, N, ...] (times the held steps with credit_hold); `mask`
    marks the UAVs that were near."""

    obs: dict[str, torch.Tensor]
    actions: torch.Tensor  # [2M, N, 3] unclipped samples
    log_probs: torch.Tensor  # [2M, N] under the policy that flew the rollout
    advantages: torch.Tensor  # [2M, N] raw reward units
    mask: torch.Tensor  # [2M, N] bool
    states: int  # M, the branch states
    env_steps: int  # environment steps (slot-steps) the branches flew, the unused repeats included

    def __len__(self) -> int:
        return int(self.actions.shape[0])


def nearest(env: BatchedEnv) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(clearance (B, N), closing speed (B, N), away (B, N, 3)): every UAV's smallest surface-to-surface
    clearance to a box, wall or other UAV now, the rate [m/s] at which the distance to that nearest thing
    falls, and the unit vector pointing away from it."""
    radius = env.world.uav.radius_m
    j = env.obstacle_dist.argmin(axis=-1)  # (B, N)
    toward = np.take_along_axis(env.obstacle_offset, j[..., None, None], axis=2)[:, :, 0]  # to the closest point
    dist = np.take_along_axis(env.obstacle_dist, j[..., None], axis=2)[..., 0]
    c = dist - radius
    if env.num_uavs > 1:
        pair = uav_clearance(env.pos, radius)  # (B, N, N)
        k = pair.argmin(axis=-1)
        cu = np.take_along_axis(pair, k[..., None], axis=-1)[..., 0]
        rel_p = np.take_along_axis(env.pos, k[..., None], axis=1) - env.pos  # (B, N, 3) to the nearest UAV
        closer = cu < c
        c = np.where(closer, cu, c)
        toward = np.where(closer[..., None], rel_p, toward)
        dist = np.where(closer, np.linalg.norm(rel_p, axis=-1), dist)
        vel = env.vel - np.where(closer[..., None], np.take_along_axis(env.vel, k[..., None], axis=1), 0.0)
    else:
        vel = env.vel
    unit = toward / np.maximum(dist, 1e-9)[..., None]
    return c, (vel * unit).sum(-1), -unit


def choose(near: np.ndarray, t_env: np.ndarray, horizon: int, episode_steps: int, count: int,
           gen: torch.Generator) -> np.ndarray:
    """Up to `count` distinct (t, b) scene-steps of a rollout, uniformly among those where a UAV is near
    (near [T, B, N]) and whose branches, `horizon` control steps long, end inside the episode (t_env [T, B] +
    horizon < episode_steps). Returns an int array [M, 2]."""
    ok = near.any(axis=-1) & (t_env + horizon < episode_steps)
    cand = np.argwhere(ok)
    if len(cand) > count:
        cand = cand[torch.randperm(len(cand), generator=gen)[:count].numpy()]
    return cand


@torch.no_grad()
def branch(env: BatchedEnv, snaps: dict[str, np.ndarray], scenes: list[Scene], obs: dict[str, torch.Tensor],
           mean: torch.Tensor, log_std: torch.Tensor, near: torch.Tensor,
           policy: Callable[[dict[str, torch.Tensor]], tuple[torch.Tensor, torch.Tensor]],
           value: Callable[[dict[str, torch.Tensor]], torch.Tensor], horizon: int, gamma: float,
           gen: torch.Generator, to_torch: Callable[[dict], dict], hold: int = 1, credit_hold: bool = False,
           keep: int | None = None, repeat: int = 1, tangential: bool = False) -> VineBatch:
    """Fly the antithetic pair of every branch state in `env` (2M slots) and return its samples.

    snaps: env snapshots whose rows are the M branch states (`BatchedEnv.snapshot`, rows 0..M-1), scenes
    their M scenes; obs [M, N, ...] / mean, log_std [M, N, 3] / near [M, N] the rollout's observation, policy
    and near mask there; policy: the actor's (mean, log_std) of an observation; value: the critic's raw-unit
    value of one. With credit_hold every held step of a pair's deviation is a sample too (its state, its
    action, the pair's advantage: the manoeuvre's), each at full weight, so the pairs weigh `hold` times as
    much in the loss; `keep` returns the samples of the first `keep` states only (the rest repeated them to
    fill the env's slots; flown and counted in env_steps, not used). With `repeat` = k (a policy deciding every
    k control steps, train.py's action_repeat) every branch step is a decision held k control steps, its reward
    the discounted sum of theirs, and `horizon`, `hold` and the discount count decisions. With `tangential`
    the deviation sigma xi loses its component along the direction to each UAV's nearest box, wall or UAV
    (`nearest`), so a pair compares passing it on one side with the other, never braking with speeding up.
    """
    m = mean.shape[0]
    if env.num_envs != 2 * m:
        raise ValueError(f"branch: the env needs 2 slots per branch state ({2 * m}), has {env.num_envs}")
    pair = lambda x: x.repeat_interleave(2, dim=0)  # noqa: E731  (M, ...) -> (2M, ...): +, - of each state
    sign = torch.tensor([1.0, -1.0]).repeat(m)[:, None, None]  # (2M, 1, 1)
    log_std = log_std.expand_as(mean)
    rows = np.repeat(np.arange(m), 2)
    env.restore(snaps, rows, [scenes[i] for i in rows])
    dev = log_std.exp() * torch.randn(mean.shape, generator=gen)  # (M, N, 3) sigma xi
    if tangential:
        n = torch.from_numpy(nearest(env)[2][0::2]).to(dev.dtype)  # (M, N, 3) unit, away from the nearest thing
        dev = dev - (dev * n).sum(-1, keepdim=True) * n
    first = pair(mean) + sign * pair(dev)  # a_+- = mu +- sigma xi
    steps = [({k: pair(obs[k]) for k in OBSERVATION_KEYS}, first,
              mappo.gaussian_log_prob(first, pair(mean), pair(log_std)))]  # (obs, action, log-prob) per held step
    o, g = decide(env, first, repeat, gamma)
    for h in range(1, horizon):
        o = to_torch(o)
        z = pair(torch.randn(mean.shape, generator=gen))  # the same later noise in both branches
        mu, ls = policy(o)
        a = mu + (sign * pair(dev) if h < hold else ls.exp() * z)  # the pair's deviation held for `hold` steps
        if credit_hold and h < hold:
            steps.append(({k: o[k] for k in OBSERVATION_KEYS}, a, mappo.gaussian_log_prob(a, mu, ls.expand_as(mu))))
        o, r = decide(env, a, repeat, gamma)
        g += gamma ** (repeat * h) * r
    g += gamma ** (repeat * horizon) * value(to_torch(o))
    half = 0.5 * (g[0::2] - g[1::2])  # (M, N)
    adv = torch.stack([half, -half], dim=1).reshape(2 * m, -1)
    n = 2 * (m if keep is None else keep)
    cat = lambda xs: torch.cat([x[:n] for x in xs])  # noqa: E731
    return VineBatch(obs={k: cat([s[0][k] for s in steps]) for k in OBSERVATION_KEYS},
                     actions=cat([s[1] for s in steps]), log_probs=cat([s[2] for s in steps]),
                     advantages=cat([adv] * len(steps)), mask=cat([pair(near)] * len(steps)), states=n // 2,
                     env_steps=2 * m * horizon * repeat)


def decide(env: BatchedEnv, action: torch.Tensor, repeat: int, gamma: float) -> tuple[dict, torch.Tensor]:
    """One decision: `action` (clipped) for `repeat` control steps; (the last observation, sum_i gamma^i r_i)."""
    a = action.clamp(-1.0, 1.0).numpy()
    total = 0.0
    for i in range(repeat):
        o, r, _, _ = env.step(a)
        total = total + gamma ** i * r
    return o, torch.from_numpy(np.asarray(total)).float()
