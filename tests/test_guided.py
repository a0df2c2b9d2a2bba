"""flightgnn.guided: the reactive controller whose stall escapes follow the scene's cost-to-go — its choice
at a wall with one gap, the refusal to fly unbound, hard scenes flown without collisions, and DAgger
labelling a student's escape choice with it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from flightgnn import controllers
from flightgnn.cost_to_go import cost_to_go
from flightgnn.distill import DistillConfig, fly_round
from flightgnn.env import BatchedEnv
from flightgnn.evaluate import EVAL_SEED_BASE, run_episodes
from flightgnn.guided import GuidedEscapeController
from flightgnn.nets import ModelConfig, build_actor
from flightgnn.reactive import DIRECTIONS, ReactiveController


def test_at_a_wall_with_one_gap_the_escape_goes_for_the_gap(make_scene, hand_env):
    """A floor-to-ceiling wall across the way, open only beyond y < -1: the reactive choice leans into the
    wall (towards the goal), the guided one goes along it to the gap."""
    scene = make_scene([[-0.8, 0.0, 2.0]], [[2.5, 0.0, 2.0]], [[0.0, 1.0, 2.0]], [[0.2, 2.0, 2.0]])
    env = hand_env(scene)
    obs = env.reset()  # the same scene again
    guided = GuidedEscapeController()
    guided.bind(env)
    mine, theirs = DIRECTIONS[guided.escape_choice(obs)][0, 0], DIRECTIONS[ReactiveController().escape_choice(obs)][0, 0]
    assert mine[1] < -0.7 and mine[0] <= 0.0, mine
    assert theirs[0] > 0.5, theirs  # the observation-only guess: towards the goal, into the wall
    field = cost_to_go(env.obstacle_center[0], env.obstacle_half[0], env.targets[0], env.world)
    reach = guided.reach_m
    assert field.at(env.pos[0] + reach * mine)[0] < field.at(env.pos[0] + reach * theirs)[0] - 0.5


def test_at_each_interpolates_each_uavs_field_at_every_point(world):
    """Against scipy's trilinear interpolation of UAV i's own lattice, written out here."""
    from scipy import ndimage

    field = cost_to_go(np.array([[0.0, 0.3, 2.0]]), np.array([[0.4, 0.6, 0.4]]),
                       np.array([[2.5, 0.0, 2.0], [-2.5, 1.0, 1.0]]), world)
    points = np.random.default_rng(0).uniform([-3, -3, 0.5], [3, 3, 3.5], size=(2, 7, 3))
    got = field.at_each(points)
    for i in range(2):
        lattice = (points[i] - field.low) / field.spacing - 0.5 * field.voxel / field.spacing  # (7, 3)
        want = ndimage.map_coordinates(field.fields[i], lattice.T, order=1, mode="nearest")
        np.testing.assert_allclose(got[i], want, rtol=1e-5)
    np.testing.assert_allclose(field.at(points[:, 3]), got[:, 3], rtol=1e-6)


def test_it_refuses_to_fly_unbound_or_on_another_state_and_is_a_registered_privileged_controller():
    guided = controllers.get_controller("reactive-guided", escape_steps=15, reach_m=0.5)
    assert isinstance(guided, GuidedEscapeController) and guided.cfg.escape_steps == 15 and guided.reach_m == 0.5
    assert "reactive-guided" in controllers.PRIVILEGED
    with BatchedEnv("hard", num_envs=1, nthread=1) as env:
        obs = env.reset(seed=0)
        with pytest.raises(RuntimeError, match="bind"):
            guided(obs)
        guided.bind(env)
        guided(obs)
        stale = obs
        env.step(np.ones((1, env.num_uavs, 3)))
        with pytest.raises(ValueError, match="not the bound env's state"):
            guided.escape_choice(stale)
    with pytest.raises(ValueError, match="reach_m"):
        GuidedEscapeController(reach_m=0.0)
    with pytest.raises(ValueError, match="nor reach_m"):
        controllers.get_controller("reactive-guided", reach=0.5)


def test_hard_evaluation_scenes_without_collisions():
    """Four hard evaluation scenes (measured on 600 training scenes: 99.7 % success, no collision)."""
    stats, _ = run_episodes(GuidedEscapeController(), "hard", 4, num_envs=4, seed=EVAL_SEED_BASE)
    assert stats.collisions.sum() == 0
    assert stats.arrived.mean() >= 0.8, stats.arrived


def test_dagger_labels_a_students_escape_choice_with_the_guided_teacher():
    """fly_round binds the privileged teacher to the env, and the last label column of every state is the
    argmax of its cost-to-go scores in that state — which is not the observation-only choice."""
    cfg = DistillConfig(teacher="reactive-guided", rounds=1, choice_steps=1)
    actor = build_actor(ModelConfig(hidden=32, entity_mlp=32, head_ego=True, memory=16, stall_clock=True,
                                    escape_head=True, velocity_gain=8 / 3))

    class Recording(GuidedEscapeController):
        def escape_choice(self, obs):
            self.best.append(np.argmax(self.escape_scores(obs), axis=-1))
            return super().escape_choice(obs)

    teacher = Recording()
    teacher.best = []
    with BatchedEnv("hard", num_envs=2, nthread=1) as env:
        (data, labels, _), *_ = fly_round(env, env.reset(seed=5000), actor, teacher, 1.0, cfg,
                                          np.random.default_rng(0), 0.99)
    best = np.stack(teacher.best)  # (T, B, N) -> per flight (B N, T), as the buffer keeps them
    best = best.reshape(best.shape[0], -1).T
    guided = labels[..., -1].astype(int)
    np.testing.assert_array_equal(guided, best)
    reactive = ReactiveController().escape_choice(data)  # the observation-only choice in the same states
    assert (guided != reactive).mean() > 0.05, (guided != reactive).mean()


def test_regret_labels_and_the_expected_regret_fit():
    """choice_loss "regret": fly_round puts the regret of every direction under the guided teacher's scores
    before the escape columns (0 at its choice, in [0, REGRET_CAP_M]); fit_choice lowers the head's expected
    regret on those states; a teacher without escape_scores, or an unknown loss, is a clear error."""
    from flightgnn.distill import REGRET_CAP_M, Buffer, escape_regret, fit_choice
    from flightgnn.reactive import DIRECTIONS

    cfg = DistillConfig(teacher="reactive-guided", rounds=1, choice_loss="regret", choice_steps=25,
                        choice_batch=256, choice_lr=3e-3)
    torch.manual_seed(0)
    actor = build_actor(ModelConfig(hidden=32, entity_mlp=32, head_ego=True, memory=16, stall_clock=True,
                                    escape_head=True, velocity_gain=8 / 3))
    with BatchedEnv("hard", num_envs=2, nthread=1) as env:
        (data, labels, weights), *_ = fly_round(env, env.reset(seed=5000), actor, GuidedEscapeController(), 1.0,
                                                cfg, np.random.default_rng(0), 0.99)
        with pytest.raises(ValueError, match="regret"):
            fly_round(env, env.reset(seed=5000), actor, ReactiveController(), 1.0, cfg, np.random.default_rng(0), 0.99)
    d = len(DIRECTIONS)
    assert labels.shape == (10, 250, 3 + d + 4)
    regret, choice = labels[..., 3:3 + d], labels[..., -1].astype(int)
    assert regret.min() >= 0 and regret.max() <= REGRET_CAP_M and regret.max() > 0.5
    np.testing.assert_array_equal(np.take_along_axis(regret, choice[..., None], -1), 0.0)
    np.testing.assert_array_equal(escape_regret(np.array([[-1.0, -3.0, -np.inf], [-np.inf] * 3])),
                                  [[0.0, 2.0, REGRET_CAP_M], [0.0, 0.0, 0.0]])
    buf = Buffer(capacity=10)
    buf.add(data, labels, weights)
    opt = torch.optim.Adam(actor.escape_head.parameters(), lr=cfg.choice_lr)
    gen = torch.Generator().manual_seed(0)
    losses = [fit_choice(actor.escape_head, buf, cfg, opt, gen) for _ in range(4)]  # 100 steps in all
    assert losses[-1] < 0.7 * losses[0], losses
    with pytest.raises(ValueError, match="choice_loss"):
        DistillConfig(choice_loss="hinge")
    with pytest.raises(ValueError, match="reactive-guided"):
        DistillConfig(choice_loss="regret")  # the reactive teacher scores no directions
