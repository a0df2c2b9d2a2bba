"""flightgnn.vine and BatchedEnv.snapshot / restore: a restored flight goes on exactly as the original, the
branch pairs are antithetic with common random numbers and their advantages are the pairs' return
differences, they carry the avoiding direction near a box, and PPO with ppo.vine_states trains and counts
its branch steps."""

from __future__ import annotations

import csv

import numpy as np
import pytest
import torch

from flightgnn import mappo, vine
from flightgnn.config import ConfigError
from flightgnn.env import BatchedEnv
from flightgnn.train import VINE_FIELDS, Stage, Trainer, load_train_config, to_torch

ONE_BOX = {"num_uavs": 1, "num_obstacles": 1, "boxes_on_path": 1}
ENCODER = {"hidden": 32, "heads": 2, "log_std_init": -0.5, "entity_mlp": 32, "head_ego": True}


def _flown(env: BatchedEnv, steps: int, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        env.step(rng.uniform(-1, 1, (env.num_envs, env.num_uavs, 3)))


def _greedy(o: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """A policy of the observation alone: towards the target, std 0.6."""
    mean = torch.tanh(5.0 * o["ego"][..., :3])
    return mean, torch.full_like(mean, np.log(0.6))


def _zero_value(o: dict) -> torch.Tensor:
    return torch.zeros(o["ego"].shape[:-1])


def test_a_restored_flight_goes_on_exactly_as_the_original_in_another_used_env():
    """The snapshot is a copy: the original flies on for 40 steps (with contacts) and a used env, restored
    from it afterwards, flies the same 40 steps again."""
    with BatchedEnv("easy", num_envs=4) as a, BatchedEnv("easy", num_envs=3) as b:
        a.reset(seed=3)
        _flown(a, 30)
        snap, scenes, before = a.snapshot(), list(a.slot_scenes), a.observe()
        rows = np.array([2, 0, 2])
        rng = np.random.default_rng(1)
        acts = rng.uniform(-1, 1, (40, 4, 5, 3))
        recorded = [a.step(act) for act in acts]
        assert sum(int(info.collision_events.sum()) for _, _, _, info in recorded) > 0  # contacts happen
        b.reset(seed=99)
        _flown(b, 10, seed=5)  # b's slots hold other scenes and states first
        ob = b.restore(snap, rows, [scenes[i] for i in rows])
        for k in before:
            np.testing.assert_array_equal(ob[k], before[k][rows])
        for act, (oa, ra, _, ia) in zip(acts, recorded):
            ob, rb, _, ib = b.step(act[rows])
            np.testing.assert_array_equal(rb, ra[rows])
            np.testing.assert_array_equal(ib.collision_events, ia.collision_events[rows])
            np.testing.assert_array_equal(ob["nodes"], oa["nodes"][rows])
        np.testing.assert_array_equal(b.t, a.t[rows])
        np.testing.assert_array_equal(b.ep_return, a.ep_return[rows])


def test_restore_refuses_a_wrong_row_count_and_snapshots_what_it_cannot_capture():
    with BatchedEnv("easy", num_envs=2) as env:
        env.reset(seed=0)
        with pytest.raises(ValueError, match="one snapshot row per slot"):
            env.restore(env.snapshot(), np.array([0]), [env.slot_scenes[0]])
    with BatchedEnv("easy", num_envs=1, vehicle_model="arducopter") as env:
        env.reset(seed=0)
        with pytest.raises(ConfigError, match="arducopter"):
            env.snapshot()


def test_branch_pairs_are_antithetic_and_their_advantage_is_half_the_return_difference():
    """Recomputed by hand: two envs restored from the same state, fed the pair's first actions and then the
    same later actions (a policy that ignores the state, so common noise means common actions)."""
    horizon, gamma = 6, 0.9
    with BatchedEnv("easy", num_envs=3, **ONE_BOX) as env, BatchedEnv("easy", num_envs=6, **ONE_BOX) as br:
        env.reset(seed=2)
        _flown(env, 15)
        snap, scenes, obs = env.snapshot(), list(env.slot_scenes), to_torch(env.observe())
        mean = torch.tensor([[[0.2, -0.1, 0.0]], [[0.5, 0.5, -0.3]], [[0.0, 0.0, 0.0]]])
        log_std = torch.full_like(mean, np.log(0.5))
        drift = lambda o: (torch.full(o["ego"].shape[:-1] + (3,), 0.3), torch.full(o["ego"].shape[:-1] + (3,), np.log(0.5)))  # noqa: E731
        vb = vine.branch(br, snap, scenes, obs, mean, log_std, torch.ones(3, 1, dtype=torch.bool), drift,
                         _zero_value, horizon, gamma, torch.Generator().manual_seed(7), to_torch)
        gen = torch.Generator().manual_seed(7)  # the same draws, in the same order
        xi = torch.randn(mean.shape, generator=gen)
        later = [torch.randn(mean.shape, generator=gen) for _ in range(1, horizon)]
        np.testing.assert_allclose(vb.actions[0::2], mean + 0.5 * xi, atol=1e-6)
        np.testing.assert_allclose(vb.actions[1::2], mean - 0.5 * xi, atol=1e-6)
        np.testing.assert_allclose(vb.advantages[0::2], -vb.advantages[1::2])
        pair = lambda x: x.repeat_interleave(2, 0)  # noqa: E731
        np.testing.assert_allclose(vb.log_probs, mappo.gaussian_log_prob(vb.actions, pair(mean), pair(log_std)))
        assert vb.mask.all() and vb.mask.shape == (6, 1)
        returns = []
        for sign in (1.0, -1.0):
            with BatchedEnv("easy", num_envs=3, **ONE_BOX) as one:
                one.restore(snap, np.arange(3), scenes)
                _, r, _, _ = one.step((mean + sign * 0.5 * xi).clamp(-1, 1).numpy())
                g = r.copy()
                for h, z in enumerate(later, start=1):
                    _, r, _, _ = one.step((0.3 + 0.5 * z).clamp(-1, 1).numpy())
                    g += gamma ** h * r
                returns.append(g)
        np.testing.assert_allclose(vb.advantages[0::2].numpy(), 0.5 * (returns[0] - returns[1]), rtol=1e-5, atol=1e-4)
        assert vb.env_steps == 6 * horizon and vb.states == 3
        kept = vine.branch(br, snap, scenes, obs, mean, log_std, torch.ones(3, 1, dtype=torch.bool), drift,
                           _zero_value, horizon, gamma, torch.Generator().manual_seed(7), to_torch, keep=2)
        assert kept.states == 2 and kept.env_steps == vb.env_steps  # every flown branch counts
        assert torch.equal(kept.actions, vb.actions[:4]) and torch.equal(kept.advantages, vb.advantages[:4])
        held = vine.branch(br, snap, scenes, obs, mean, log_std, torch.ones(3, 1, dtype=torch.bool), drift,
                           _zero_value, horizon, gamma, torch.Generator().manual_seed(7), to_torch, hold=3,
                           credit_hold=True)
        assert len(held) == 3 * 6  # the 3 held steps of each of the 6 branches
        np.testing.assert_allclose(held.actions[6:12], 0.3 + (held.actions[:6] - pair(mean)),
                                   atol=1e-6)  # the drift policy's mean 0.3, the same deviation +- sigma xi
        assert torch.equal(held.advantages[6:12], held.advantages[:6])


def test_a_tangential_pair_deviates_only_across_the_direction_to_the_nearest_thing():
    """tangential: the pair's deviation is sigma xi less its component along the unit vector away from each
    UAV's nearest box, wall or UAV at the branch state (measured on the restored env by hand), held alike."""
    with BatchedEnv("easy", num_envs=3, num_uavs=2) as env, BatchedEnv("easy", num_envs=6, num_uavs=2) as br:
        env.reset(seed=3)
        _flown(env, 20)
        snap, scenes, obs = env.snapshot(), list(env.slot_scenes), to_torch(env.observe())
        away = torch.from_numpy(vine.nearest(env)[2]).float()  # (3, 2, 3)
        mean = torch.tensor([[[0.2, -0.1, 0.0], [0.1, 0.1, 0.1]]] * 3)
        log_std = torch.tensor([np.log(0.5), np.log(0.3), np.log(0.4)]).float().expand_as(mean)
        drift = lambda o: (torch.full(o["ego"].shape[:-1] + (3,), 0.3), log_std[:1].expand(o["ego"].shape[:-1] + (3,)))  # noqa: E731
        vb = vine.branch(br, snap, scenes, obs, mean, log_std, torch.ones(3, 2, dtype=torch.bool), drift,
                         _zero_value, 5, 0.9, torch.Generator().manual_seed(11), to_torch, hold=2, credit_hold=True,
                         tangential=True)
        dev = log_std.exp() * torch.randn(mean.shape, generator=torch.Generator().manual_seed(11))
        tangent = dev - (dev * away).sum(-1, keepdim=True) * away
        np.testing.assert_allclose(vb.actions[0:6:2], mean + tangent, atol=1e-6)
        np.testing.assert_allclose(vb.actions[1:6:2], mean - tangent, atol=1e-6)
        assert (vb.actions[:6] - mean.repeat_interleave(2, 0)).mul(away.repeat_interleave(2, 0)).sum(-1).abs().max() < 1e-6
        assert tangent.norm(dim=-1).min() > 0.01  # a deviation is left
        np.testing.assert_allclose(vb.actions[6:], 0.3 + (vb.actions[:6] - mean.repeat_interleave(2, 0)), atol=1e-6)


def test_with_decisions_held_several_steps_a_branch_step_is_a_decision():
    """repeat = 2: every branch action flies two control steps and its reward is r_0 + gamma r_1; the horizon,
    the hold and the discount count decisions (recomputed by hand as above)."""
    horizon, gamma, repeat = 3, 0.9, 2
    with BatchedEnv("easy", num_envs=2, **ONE_BOX) as env, BatchedEnv("easy", num_envs=4, **ONE_BOX) as br:
        env.reset(seed=4)
        _flown(env, 15)
        snap, scenes, obs = env.snapshot(), list(env.slot_scenes), to_torch(env.observe())
        mean = torch.tensor([[[0.4, 0.1, 0.0]], [[-0.2, 0.3, 0.1]]])
        log_std = torch.full_like(mean, np.log(0.5))
        still = lambda o: (torch.zeros(o["ego"].shape[:-1] + (3,)), torch.full(o["ego"].shape[:-1] + (3,), np.log(0.5)))  # noqa: E731
        vb = vine.branch(br, snap, scenes, obs, mean, log_std, torch.ones(2, 1, dtype=torch.bool), still,
                         _zero_value, horizon, gamma, torch.Generator().manual_seed(3), to_torch, repeat=repeat)
        assert vb.env_steps == 4 * horizon * repeat
        gen = torch.Generator().manual_seed(3)
        xi = torch.randn(mean.shape, generator=gen)
        later = [torch.randn(mean.shape, generator=gen) for _ in range(1, horizon)]
        returns = []
        for sign in (1.0, -1.0):
            with BatchedEnv("easy", num_envs=2, **ONE_BOX) as one:
                one.restore(snap, np.arange(2), scenes)
                actions = [mean + sign * 0.5 * xi] + [0.5 * z for z in later]
                g, k = 0.0, 0
                for a in actions:
                    for _ in range(repeat):
                        _, r, _, _ = one.step(a.clamp(-1, 1).numpy())
                        g, k = g + gamma ** k * r, k + 1
                returns.append(g)
        np.testing.assert_allclose(vb.advantages[0::2].numpy(), 0.5 * (returns[0] - returns[1]), rtol=1e-5, atol=1e-4)


def test_near_a_box_the_vine_advantage_follows_the_noise_that_turns_away_from_it():
    """Greedy flights at a box on the straight line: the + branch's advantage is positively correlated with
    its first noise's component away from the nearest box point (measured +0.16 on 532 branch states; GAE's
    advantage on PPO's plateau flights: +0.002, README)."""
    b = 64
    adv, away_noise = [], []
    with BatchedEnv("easy", num_envs=b, **ONE_BOX) as env, BatchedEnv("easy", num_envs=2 * b, **ONE_BOX) as br:
        obs = env.reset(seed=5)
        noise = torch.Generator().manual_seed(0)
        for step in range(120):
            o = to_torch(obs)
            mean, log_std = _greedy(o)
            near = vine.nearest(env)[0] <= 0.5
            if step % 5 == 0 and near.any():
                idx = np.arange(b)
                away = -env.obstacle_offset[idx, 0, env.obstacle_dist[:, 0].argmin(-1)]
                away /= np.linalg.norm(away, axis=-1, keepdims=True)
                xi = torch.randn(mean.shape, generator=torch.Generator().manual_seed(step))
                vb = vine.branch(br, env.snapshot(), list(env.slot_scenes), o, mean, log_std,
                                 torch.from_numpy(near), _greedy, _zero_value, 20, 0.99,
                                 torch.Generator().manual_seed(step), to_torch)
                adv.append(vb.advantages[0::2, 0].numpy()[near[:, 0]])
                away_noise.append((xi[:, 0].numpy() * away).sum(-1)[near[:, 0]])
            obs, _, _, _ = env.step((mean + log_std.exp() * torch.randn(mean.shape, generator=noise)).clamp(-1, 1).numpy())
    adv, away_noise = np.concatenate(adv), np.concatenate(away_noise)
    assert len(adv) > 300
    assert np.corrcoef(adv, away_noise)[0, 1] > 0.08


def test_nearest_gives_the_clearance_and_the_closing_speed_on_the_nearest_box_wall_or_uav():
    from flightgnn.geometry import min_clearance
    with BatchedEnv("easy", num_envs=3) as env:
        env.reset(seed=1)
        _flown(env, 20)
        clear, closing, away = vine.nearest(env)
        radius = env.world.uav.radius_m
        np.testing.assert_allclose(clear, min_clearance(env.pos, env.obstacle_center, env.obstacle_half, radius))
        # the closing speed is the rate at which that clearance falls: check it against a short free flight
        dt = 1e-4
        moved = env.pos + dt * env.vel
        later = min_clearance(moved, env.obstacle_center, env.obstacle_half, radius)
        rate = (clear - later) / dt
        np.testing.assert_allclose(closing, rate, atol=1e-2)
        # where the nearest thing is a box or wall, a step away from it raises the clearance by that step
        solid = np.isclose(clear, env.obstacle_dist.min(-1) - radius)
        farther = min_clearance(env.pos + dt * away, env.obstacle_center, env.obstacle_half, radius)
        assert solid.sum() >= 5
        np.testing.assert_allclose(((farther - clear) / dt)[solid], 1.0, atol=1e-2)


def test_choose_takes_near_states_whose_branches_end_inside_the_episode():
    near = np.zeros((4, 3, 2), bool)
    near[0, 0, 1] = near[1, 2, 0] = near[3, 1, 1] = True
    t_env = np.array([[0, 0, 0], [1, 1, 1], [2, 2, 2], [246, 246, 246]])
    picks = vine.choose(near, t_env, horizon=4, episode_steps=250, count=10, gen=torch.Generator().manual_seed(0))
    assert sorted(map(tuple, picks)) == [(0, 0), (1, 2)]  # (3, 1) would run into the episode's end
    picks = vine.choose(near, t_env, horizon=4, episode_steps=250, count=1, gen=torch.Generator().manual_seed(0))
    assert len(picks) == 1


@pytest.mark.parametrize("repeat", [1, 5])
def test_ppo_with_vine_states_trains_counts_the_branch_steps_and_logs_them(tmp_path, repeat):
    cfg = load_train_config("ec-informappo", (Stage("easy"),), total_steps=10_000 * repeat, seed=0, threads=1,
                            num_envs=8, rollout_steps=50, scenario_overrides=ONE_BOX, model=ENCODER, ppo_vine_states=16,
                            ppo_vine_horizon=10, checkpoint_every_steps=10_000 * repeat, action_repeat=repeat)
    trainer = Trainer(cfg, tmp_path, progress=False, tensorboard=False, log=lambda s: None)
    before = [p.detach().clone() for p in trainer.actor.parameters()]
    row = trainer.run(max_updates=5)
    branched = trainer.step - 5 * 8 * 50 * repeat  # beyond the updates' own steps: the branches'
    assert row["step"] == trainer.step and branched > 0 and branched % (2 * 10 * repeat) == 0  # 2 x slots x horizon
    assert row["vine_states"] > 0 and row["vine_adv"] > 0
    assert any(not torch.equal(a, b) for a, b in zip(before, trainer.actor.parameters()))
    with open(tmp_path / "progress.csv") as f:
        header = next(csv.reader(f))
    assert header[-len(VINE_FIELDS):] == list(VINE_FIELDS)


def test_without_vine_states_ppo_takes_no_snapshot(tmp_path, monkeypatch):
    def refuse(self):
        raise AssertionError("snapshot taken with ppo.vine_states = 0")

    monkeypatch.setattr(BatchedEnv, "snapshot", refuse)
    cfg = load_train_config("ec-informappo", (Stage("easy"),), total_steps=800, seed=0, threads=1, num_envs=16,
                            rollout_steps=50, scenario_overrides=ONE_BOX, model=ENCODER)
    trainer = Trainer(cfg, tmp_path, progress=False, tensorboard=False, log=lambda s: None)
    trainer.run(max_updates=1)
    assert trainer.step == 800 and trainer.vine_batch is None


@pytest.mark.parametrize("over, what", [
    ({"ppo_vine_states": -1}, "vine_states"),
    ({"ppo_vine_states": True}, "vine_states"),
    ({"ppo_vine_states": 8, "ppo_vine_hold": 30}, "must not exceed"),
    ({"ppo_vine_states": 8, "ppo_vine_coef": -1.0}, "vine_coef"),
    ({"ppo_vine_states": 8, "ppo_vine_closing_m_s": float("nan")}, "vine_closing_m_s"),
    ({"ppo_vine_states": 8, "ppo_vine_horizon": 0}, "vine_horizon"),
    ({"ppo_vine_states": 8, "ppo_vine_near_m": 0.0}, "vine_near_m"),
    ({"ppo_vine_states": 8, "model": {**ENCODER, "memory": 16}}, "feed-forward"),
    ({"ppo_vine_states": 8, "ppo_value_split": ("collision",)}, "feed-forward"),
    ({"ppo_vine_states": 8, "backend": "pybullet"}, "mujoco"),
])
def test_vine_options_that_cannot_work_are_refused(over, what):
    with pytest.raises(ConfigError, match=what):
        load_train_config("ec-informappo", (Stage("easy"),), total_steps=10_000, **over)
