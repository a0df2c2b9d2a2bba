"""flightgnn.guided: the reactive controller whose stall escapes follow the scene's cost-to-go — its choice
at a wall with one gap, the refusal to fly unbound, hard scenes flown without collisions, and DAgger
labelling a student's escape choice with it."""

from __future__ import annotations

import numpy as np
import pytest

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


def test_at_each_is_at_for_every_column(world):
    field = cost_to_go(np.array([[0.0, 0.3, 2.0]]), np.array([[0.4, 0.6, 0.4]]),
                       np.array([[2.5, 0.0, 2.0], [-2.5, 1.0, 1.0]]), world)
    points = np.random.default_rng(0).uniform([-3, -3, 0.5], [3, 3, 3.5], size=(2, 7, 3))
    got = field.at_each(points)
    for m in range(7):
        np.testing.assert_allclose(got[:, m], field.at(points[:, m]), rtol=1e-6)


def test_it_refuses_to_choose_before_it_is_bound_and_is_a_registered_privileged_controller():
    guided = controllers.get_controller("reactive-guided", escape_steps=15)
    assert isinstance(guided, GuidedEscapeController) and guided.cfg.escape_steps == 15
    assert "reactive-guided" in controllers.PRIVILEGED
    with BatchedEnv("hard", num_envs=1, nthread=1) as env, pytest.raises(RuntimeError, match="bind"):
        guided.escape_choice(env.reset(seed=0))
    with pytest.raises(ValueError, match="reach_m"):
        GuidedEscapeController(reach_m=0.0)


def test_hard_evaluation_scenes_without_collisions():
    """Four hard evaluation scenes (measured on 600 training scenes: 99.7 % success, no collision)."""
    stats, _ = run_episodes(GuidedEscapeController(), "hard", 4, num_envs=4, seed=EVAL_SEED_BASE)
    assert stats.collisions.sum() == 0
    assert stats.arrived.mean() >= 0.8, stats.arrived


def test_dagger_labels_a_students_escape_choice_with_the_guided_teacher():
    """fly_round binds the privileged teacher to the env; the last label column is its choice, which is the
    cost-to-go's where the two teachers disagree."""
    cfg = DistillConfig(teacher="reactive-guided", rounds=1, choice_steps=1)
    actor = build_actor(ModelConfig(hidden=32, entity_mlp=32, head_ego=True, memory=16, stall_clock=True,
                                    escape_head=True, velocity_gain=8 / 3))
    teacher = controllers.get_controller(cfg.teacher)
    with BatchedEnv("hard", num_envs=2, nthread=1) as env:
        obs = env.reset(seed=5000)
        (data, labels, _), *_ = fly_round(env, obs, actor, teacher, 1.0, cfg, np.random.default_rng(0), 0.99)
    assert teacher.env is env
    guided = labels[..., -1].astype(int)  # (items, T)
    reactive = ReactiveController().escape_choice(data)  # the observation-only choice in the same states
    assert (guided != reactive).mean() > 0.05, (guided != reactive).mean()
