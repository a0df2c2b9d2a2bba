"""Warm start (flightgnn.warm_start): the cloned actor flies like its controller before any PPO update."""

import dataclasses
import json

import numpy as np
import pytest

from flightgnn.config import ConfigError
from flightgnn.controllers import greedy
from flightgnn.env import BatchedEnv
from flightgnn.evaluate import evaluate
from flightgnn.policy import load_policy
from flightgnn.train import Stage, Trainer, TrainConfig, load_train_config
from flightgnn.warm_start import WarmStartConfig, fly_controller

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
    env.close()
    steps = len(rewards)
    assert demos.env_steps == 2 * steps and demos.actions.shape == (2 * steps, 2, 3)
    np.testing.assert_allclose(demos.actions[:2].numpy(), greedy({k: v[:2].numpy() for k, v in demos.obs.items()}),
                               atol=1e-6)
    expected = sum(0.9**t * rewards[t] for t in range(steps))  # return of step 0, (B, N)
    np.testing.assert_allclose(demos.returns[:2].numpy(), expected, rtol=1e-4)
    np.testing.assert_allclose(demos.returns[-2:].numpy(), rewards[-1], rtol=1e-5)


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
    preset = tmp_path / "train.toml"
    from flightgnn.config import PRESET_DIR

    text = (PRESET_DIR / "train.toml").read_text() + '\n[warm_start.ec-informappo]\nrounds = 0\n'
    preset.write_text(text)
    with pytest.raises(ConfigError, match=r"\[warm_start.ec-informappo\]"):
        load_train_config("ec-informappo", (Stage("easy"),), preset=preset)
