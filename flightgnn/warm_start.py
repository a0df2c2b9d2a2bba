"""Warm start: behaviour-clone a scripted controller into a fresh actor (and critic) before PPO.

Why. Trained from scratch on the paper's reward, PPO finds one of two local optima depending on what the
network can see: an actor that reads obstacles poorly flies straight at the target and collides like the
greedy controller; one that reads them well (`ModelConfig.node_embed`) learns to fear them first and stops
metres short of its target, never experiencing the arrival bonus (+50, then +2.5 per step) that would pull
it on. Starting PPO from a clone of the greedy controller puts arrivals in the very first rollouts, so the
critic learns what arriving is worth and PPO's job becomes "bend the straight line around obstacles".

What. Fly `controller` for `rounds` whole episodes on every training scene of the first stage, then fit
the actor's mean to the controller's actions (MSE; targets clipped to +-0.95 so that tanh is not driven
into saturation, where PPO's gradients would vanish) and the critic to the discounted returns of those
flights (in value-normalised units), minibatch Adam. Episodes end by truncation only, and PPO bootstraps
there, so the returns do too: the last step's reward is taken to continue forever, R_T = r_T / (1 - gamma)
(a UAV hovering at its target earns 2.5 per step, worth 250 at gamma 0.99 — what PPO's critic will learn).
The log-std is left as initialised, so PPO still explores. The flights are environment steps: the trainer
adds them to its step counter (and to the first stage's budget).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from flightgnn import controllers
from flightgnn.env import BatchedEnv
from flightgnn.mappo import ValueNorm
from flightgnn.observation import OBSERVATION_KEYS


@dataclass(frozen=True)
class WarmStartConfig:
    controller: str = "greedy"  # flightgnn.controllers name
    rounds: int = 1  # whole episodes flown on every training scene
    epochs: int = 10
    minibatch: int = 1024  # scene-steps (each with all its UAVs) per Adam step
    lr: float = 1e-3
    target_clip: float = 0.95  # |cloned action| target bound (tanh outputs)

    def __post_init__(self) -> None:
        controllers.get_controller(self.controller)
        if self.rounds < 1 or self.epochs < 1 or self.minibatch < 1 or self.lr <= 0:
            raise ValueError(f"warm_start: rounds, epochs, minibatch must be >= 1 and lr > 0, got {self}")
        if not 0 < self.target_clip < 1:
            raise ValueError(f"warm_start: target_clip must be in (0, 1), got {self.target_clip}")


@dataclass
class Demonstrations:
    obs: dict[str, torch.Tensor]  # [M, N, ...], M = rounds * episode_steps * num_envs scene-steps
    actions: torch.Tensor  # [M, N, 3] the controller's actions
    returns: torch.Tensor  # [M, N] discounted return-to-go within the episode

    @property
    def env_steps(self) -> int:
        return int(self.actions.shape[0])


def fly_controller(env: BatchedEnv, controller: str, rounds: int, gamma: float,
                   obs: dict[str, np.ndarray]) -> tuple[Demonstrations, dict[str, np.ndarray]]:
    """`rounds` episodes of every slot of `env` (just reset, `obs` its observation) under `controller`.

    Returns the demonstrations and the observation after the last auto-reset.
    """
    if np.any(env.t != 0):
        raise ValueError("fly_controller needs freshly reset scenes (so that its flights are whole episodes)")
    act_fn = controllers.get_controller(controller)
    if hasattr(act_fn, "bind"):  # a privileged controller reads the scenes of this env
        act_fn.bind(env)
    t_len = rounds * env.world.time.episode_steps
    store = {k: np.empty((t_len,) + obs[k].shape, obs[k].dtype) for k in OBSERVATION_KEYS}
    actions = np.empty((t_len, env.num_envs, env.num_uavs, 3), np.float32)
    rewards = np.empty((t_len, env.num_envs, env.num_uavs), np.float32)
    ends = np.empty((t_len, env.num_envs), bool)
    for t in range(t_len):
        for k in OBSERVATION_KEYS:
            store[k][t] = obs[k]
        actions[t] = act_fn(obs)
        obs, rewards[t], ends[t], _ = env.step(actions[t])
    returns = bootstrapped_returns(rewards, ends, gamma)
    demos = Demonstrations({k: _flat(v) for k, v in store.items()}, _flat(actions), _flat(returns))
    return demos, obs


def bootstrapped_returns(rewards: np.ndarray, ends: np.ndarray, gamma: float) -> np.ndarray:
    """Discounted returns-to-go (T, B, N) of rewards (T, B, N) whose episodes end (by truncation) after the
    steps where ends (T, B) is True; there the last reward is taken to continue, R_T = r_T / (1 - gamma)."""
    returns = np.zeros_like(rewards)
    running = np.zeros_like(rewards[0])
    for t in reversed(range(len(rewards))):
        steady = rewards[t] / (1.0 - gamma)
        running = np.where(ends[t][:, None], steady, rewards[t] + gamma * running)
        returns[t] = running
    return returns


def _flat(x: np.ndarray) -> torch.Tensor:
    """[T, B, ...] -> [T * B, ...]."""
    return torch.from_numpy(np.ascontiguousarray(x.reshape((-1,) + x.shape[2:])))


def behaviour_clone(actor: nn.Module, critic: nn.Module, value_norm: ValueNorm, demos: Demonstrations,
                    cfg: WarmStartConfig, gen: torch.Generator) -> dict[str, float]:
    """Fit actor.mean to the demonstrated actions (clipped to +-target_clip) and critic to their returns;
    returns the first and last epochs' mean losses."""
    value_norm.update(demos.returns)
    target_v = value_norm.normalize(demos.returns)
    target_a = demos.actions.clamp(-cfg.target_clip, cfg.target_clip)
    params = list(actor.parameters()) + list(critic.parameters())
    opt = torch.optim.Adam(params, lr=cfg.lr)
    m = demos.env_steps
    size = max(1, min(cfg.minibatch, m))
    history = []
    for _ in range(cfg.epochs):
        perm = torch.randperm(m, generator=gen)
        sums, count = np.zeros(2), 0
        for start in range(0, m, size):
            idx = perm[start:start + size]
            o = [demos.obs[k][idx] for k in OBSERVATION_KEYS]
            o = [x.float() for x in o[:3]] + [o[3].bool()]
            actor_loss = (actor.mean(*o) - target_a[idx]).pow(2).mean()
            critic_loss = (critic(*o) - target_v[idx]).pow(2).mean()
            opt.zero_grad(set_to_none=True)
            (actor_loss + critic_loss).backward()
            opt.step()
            sums += (actor_loss.item(), critic_loss.item())
            count += 1
        history.append(sums / count)
    return {"actor_mse_first": float(history[0][0]), "actor_mse_last": float(history[-1][0]),
            "value_mse_first": float(history[0][1]), "value_mse_last": float(history[-1][1])}
