"""flightgnn.cost_to_go: the critic's privileged input, and the trainer that feeds it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from flightgnn.config import ConfigError
from flightgnn.cost_to_go import CostToGoCache, cost_to_go, lookup
from flightgnn.env import BatchedEnv
from flightgnn.geometry import wall_boxes
from flightgnn.train import Stage, Trainer, load_train_config

ONE_BOX = (np.array([[0.0, 0.3, 2.0]]), np.array([[0.4, 0.6, 0.4]]))  # across the line y = 0, more of it at +y


def _field(world, boxes, targets):
    center, half = boxes
    walls_c, walls_h = _walls(world)
    return cost_to_go(np.vstack([center, walls_c]), np.vstack([half, walls_h]), targets, world)


def _walls(world):
    return wall_boxes(world.arena)


def test_open_arena_cost_is_the_distance_up_to_the_lattice(world):
    target = np.array([[2.5, 0.0, 2.0]])
    f = _field(world, (np.zeros((0, 3)), np.zeros((0, 3))), target)
    rng = np.random.default_rng(0)
    points = rng.uniform([-2.5, -2.5, 1.0], [2.5, 2.5, 3.0], size=(200, 3))
    cost = np.array([f.at(p[None])[0] for p in points])
    dist = np.linalg.norm(points - target, axis=1)
    # 26-connected moves overestimate a straight line by at most ~8 %, plus the target's 0.2 m lattice
    assert np.all(cost >= dist - 0.15) and np.all(cost <= 1.09 * dist + 0.3), np.max(cost - dist)
    assert f.at(target)[0] < 0.3


def test_a_box_on_the_line_costs_the_way_round_and_the_short_side_is_cheaper(world):
    target = np.array([[2.5, 0.0, 2.0]])
    f = _field(world, ONE_BOX, target)
    before = np.array([[-1.0, 0.0, 2.0]])
    assert f.at(before)[0] > np.linalg.norm(before - target) + 0.3  # the detour
    minus_y, plus_y = np.array([[-1.0, -0.3, 2.0]]), np.array([[-1.0, 0.3, 2.0]])
    assert f.at(minus_y)[0] < f.at(before)[0] < f.at(plus_y)[0]  # the box reaches further to +y
    inside, face = np.array([[0.0, 0.3, 2.0]]), np.array([[-0.55, 0.3, 2.0]])
    assert np.isfinite(f.at(inside)[0]) and f.at(inside)[0] > f.at(face)[0]  # it rises into the box


def test_cache_keeps_fields_per_scene_and_lookup_matches_each_slot(world):
    with BatchedEnv("easy", num_envs=3, nthread=1, num_uavs=2) as env:
        env.reset(seed=5)
        cache = CostToGoCache(world, capacity=4)
        fields = cache.fields(env)
        assert cache.fields(env)[1] is fields[1]
        got = lookup(fields, env.pos)
        for b in range(3):
            fresh = cost_to_go(env.obstacle_center[b], env.obstacle_half[b], env.targets[b], world)
            np.testing.assert_allclose(got[b], fresh.at(env.pos[b]), rtol=1e-6)
        for seed in range(10, 16):  # capacity 4: the oldest seeds go
            env.scene_seeds[0] = seed
            cache.field(env, 0)
        assert len(cache._fields) == 4 and all(key[0] >= 10 for key in cache._fields)  # slots 1, 2's seed 6, 7 went
        env.scene_seeds[0] = -1  # a scene without a seed is kept too, by its content
        kept = cache.field(env, 0)
        assert cache.field(env, 0) is kept
        env.obstacle_half[0, 0] += 0.1  # other boxes under the same seed: another scene
        assert cache.field(env, 0) is not kept


def test_trainer_feeds_the_critic_each_uavs_cost_to_go(tmp_path, world):
    cfg = load_train_config("ec-informappo", (Stage("easy"),), total_steps=1000, num_envs=2, rollout_steps=50,
                            scene_pool=2, threads=1, scenario_overrides={"num_uavs": 2}, checkpoint_every_steps=10**9,
                            model={"hidden": 16, "heads": 2, "critic_cost_to_go": True})
    trainer = Trainer(cfg, tmp_path, progress=False, tensorboard=False, log=lambda s: None)
    trainer._open_env(0)
    ro = trainer.collect()  # 50 steps: inside the first episode, so every slot keeps its scene
    env = trainer.env
    for b in range(2):
        field = cost_to_go(env.obstacle_center[b], env.obstacle_half[b], env.targets[b], world)
        for t in (0, 17, 49):
            pos = env.targets[b] - ro.obs["ego"][t, b, :, :3].double().numpy()
            np.testing.assert_allclose(ro.obs["cost_to_go"][t, b].numpy(), field.at(pos), rtol=1e-4, atol=1e-4)
    before = [p.detach().clone() for p in trainer.critic.head.parameters()]
    trainer.learn(ro)
    assert any(not torch.equal(a, p) for a, p in zip(before, trainer.critic.head.parameters()))
    with pytest.raises(ValueError, match="cost_to_go"):
        trainer.critic(*[ro.obs[k][0] for k in ("ego", "nodes", "edges", "mask")])
    trainer.close()


def test_cost_to_go_is_a_graph_critics_input_for_ppo_from_scratch():
    with pytest.raises(ValueError, match="graph critics"):
        from flightgnn.nets import ModelConfig

        ModelConfig(algo="rmappo", critic_cost_to_go=True)
    from flightgnn.distill import DistillConfig

    with pytest.raises(ConfigError, match="critic_cost_to_go"):
        load_train_config("ec-informappo", (Stage("easy"),), model={"critic_cost_to_go": True},
                          distill=DistillConfig(rounds=1))


def test_cost_to_go_shaping_adds_w_c_minus_gamma_c_next_to_the_learners_reward_only(tmp_path, world):
    """[ppo] cost_to_go_shaping = w: the learner's reward is the world's plus w (c(s) - gamma c(s')), the
    critic does not read c, and the flights (actions, episode returns, metrics) are the unshaped run's."""
    rollouts, last = [], {}
    for w in (0.0, 10.0):
        cfg = load_train_config("ec-informappo", (Stage("easy"),), total_steps=1000, num_envs=2, rollout_steps=250,
                                scene_pool=2, threads=1, scenario_overrides={"num_uavs": 2},
                                checkpoint_every_steps=10**9, ppo_cost_to_go_shaping=w, model={"hidden": 16, "heads": 2})
        trainer = Trainer(cfg, tmp_path / str(w), progress=False, tensorboard=False, log=lambda s: None)
        trainer._open_env(0)
        if w:  # the episode's own fields and where its last step ended (the env resets the slots after it)
            last["fields"] = trainer.cost_to_go.fields(trainer.env)
            env_step = trainer._env_step

            def recording(action):
                out = env_step(action)
                last["pos"] = out[3].positions_m.copy()
                return out

            trainer._env_step = recording
        rollouts.append(trainer.collect())  # one whole episode: its last step ends it
        gamma = cfg.ppo.gamma
        trainer.close()
    plain, shaped = rollouts
    assert "cost_to_go" not in plain.obs and torch.equal(plain.actions, shaped.actions)
    torch.testing.assert_close(shaped.values, plain.values)  # the critic does not read c
    c = shaped.obs["cost_to_go"]  # (T, B, N) at each step's start
    c_next = torch.cat([c[1:], torch.from_numpy(lookup(last["fields"], last["pos"]))[None]])  # the last: the end's
    want = 10.0 * (c - gamma * c_next)
    torch.testing.assert_close(shaped.rewards - plain.rewards, want, rtol=1e-4, atol=1e-3)
    assert (want.abs() > 0.05).any()  # flying moves the potential
    assert not torch.allclose(c[0], c_next[-1], atol=0.05)  # the end is not the next episode's start
    np.testing.assert_allclose(shaped.episodes[0].returns, plain.episodes[0].returns)  # the world's reward
    with pytest.raises(ConfigError, match="cost_to_go_shaping"):
        load_train_config("ec-informappo", (Stage("easy"),), ppo_cost_to_go_shaping=-1.0)
    from flightgnn.distill import DistillConfig

    with pytest.raises(ConfigError, match="cost_to_go_shaping"):
        load_train_config("ec-informappo", (Stage("easy"),), ppo_cost_to_go_shaping=1.0, distill=DistillConfig(rounds=1))
    with pytest.raises(ConfigError, match="cost_to_go_shaping"):
        load_train_config("ec-informappo", (Stage("easy"),), ppo_cost_to_go_shaping=1.0, ppo_collision_terminal=True)
