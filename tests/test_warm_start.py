"""Warm start (flightgnn.warm_start): the cloned actor flies like its controller before any PPO update."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from flightgnn.config import PRESET_DIR, ConfigError
from flightgnn.controllers import greedy
from flightgnn.env import BatchedEnv
from flightgnn.evaluate import evaluate
from flightgnn.policy import load_policy
from flightgnn.train import Stage, Trainer, TrainConfig, load_train_config
from flightgnn.warm_start import WarmStartConfig, behaviour_clone, fly_controller

TINY = {"num_uavs": 2, "num_obstacles": 0}


def _cfg(**kw):
    base = dict(total_steps=100_000, num_envs=8, rollout_steps=50, scene_pool=16, pool_refresh=0.0,
                checkpoint_every_steps=10**9, scenario_overrides=TINY, seed=0,
                warm_start=WarmStartConfig(rounds=1, epochs=15, minibatch=128))
    base.update(kw)
    return load_train_config("ec-informappo", (Stage("easy"),), **base)


def test_fly_controller_records_the_controller_and_its_discounted_returns():
    env = BatchedEnv("easy", num_envs=2, **TINY)
    demos, _ = fly_controller(env, "greedy", 1, 0.9, env.reset(seed=3))
    obs, rewards = env.reset(seed=3), []  # the same flights again, rewards by hand
    for _ in range(env.world.time.episode_steps):
        obs, r, _, _ = env.step(greedy(obs))
        rewards.append(r)
    steps = len(rewards)
    assert demos.env_steps == 2 * steps and demos.actions.shape == (2 * steps, 2, 3)
    np.testing.assert_allclose(demos.actions[:2].numpy(), greedy({k: v[:2].numpy() for k, v in demos.obs.items()}),
                               atol=1e-6)
    # truncation bootstraps with the last reward continued forever: R_{T-1} = r_{T-1} / (1 - gamma)
    tail = rewards[-1] / (1 - 0.9)
    expected = sum(0.9**t * rewards[t] for t in range(steps - 1)) + 0.9 ** (steps - 1) * tail  # step 0, (B, N)
    np.testing.assert_allclose(demos.returns[:2].numpy(), expected, rtol=1e-4)
    np.testing.assert_allclose(demos.returns[-2:].numpy(), tail, rtol=1e-5)
    with pytest.raises(ValueError, match="freshly reset"):
        fly_controller(env, "greedy", 1, 0.9, env.step(greedy(obs))[0])
    env.close()


def test_warm_started_actor_flies_like_greedy_before_any_update(tmp_path):
    cfg = _cfg()
    trainer = Trainer(cfg, tmp_path, progress=False, tensorboard=False, log=lambda s: None)
    try:
        trainer.run(max_updates=0)
    finally:
        trainer.close()
    assert trainer.step == cfg.num_envs * 250  # the demonstration flights count as environment steps
    cloned = evaluate(load_policy(tmp_path / "last.pt"), "easy", 16, num_envs=16, scene_pool=None, **TINY)
    reference = evaluate(greedy, "easy", 16, num_envs=16, scene_pool=None, **TINY)
    assert reference["arrival_rate"] >= 0.9
    assert cloned["arrival_rate"] >= reference["arrival_rate"] - 0.1, (cloned, reference)
    saved = json.loads((tmp_path / "config.json").read_text())
    assert TrainConfig.from_dict(saved) == cfg


def test_warm_start_config_errors_name_the_problem(tmp_path):
    with pytest.raises(ValueError, match="unknown controller 'autopilot'"):
        WarmStartConfig(controller="autopilot")
    with pytest.raises(ConfigError, match="rmappo"):
        dataclasses.replace(_cfg(), algo="rmappo")
    with pytest.raises(ValueError, match="target_clip"):
        WarmStartConfig(target_clip=1.0)
    base = (PRESET_DIR / "train.toml").read_text()

    def load(extra: str):
        preset = tmp_path / "train.toml"
        preset.write_text(base + extra)
        return load_train_config("ec-informappo", (Stage("easy"),), preset=preset)

    with pytest.raises(ConfigError, match=r"\[warm_start.ec-informappo\]"):
        load("\n[warm_start.ec-informappo]\nrounds = 0\n")
    with pytest.raises(ConfigError, match=r"\[warm_start.ec-infomappo\]: not an algorithm"):
        load("\n[warm_start.ec-infomappo]\n")
    assert load("\n[warm_start.ec-informappo]\n").warm_start == WarmStartConfig()  # empty table: defaults
    assert load("").warm_start is None


def test_clone_targets_are_clipped_inside_tanh_range():
    """greedy saturates at +-1; the clone is fitted to +-target_clip so that its tanh stays trainable."""
    env = BatchedEnv("easy", num_envs=4, **TINY)
    demos, _ = fly_controller(env, "greedy", 1, 0.99, env.reset(seed=5))
    env.close()
    assert (demos.actions.abs() == 1.0).any()
    cfg = _cfg()
    trainer = Trainer(cfg, "/nonexistent", progress=False, tensorboard=False, log=lambda s: None)
    behaviour_clone(trainer.actor, trainer.critic, trainer.value_norm, demos,
                    WarmStartConfig(epochs=30, minibatch=128), torch.Generator().manual_seed(0))
    o = [demos.obs[k] for k in ("ego", "nodes", "edges")] + [demos.obs["mask"]]
    with torch.no_grad():
        mean = trainer.actor.mean(*o)
    assert mean.abs().max() < 0.99
    assert (mean - demos.actions.clamp(-0.95, 0.95)).abs().mean() < 0.05
