"""flightgnn.planner: the clearance field, planned paths that keep their clearance and bend around boxes,
and the privileged controller flying evaluation scenes (via the evaluator and in a plain step loop across
an auto-reset) without collisions.
"""

from __future__ import annotations

import numpy as np

from flightgnn.env import BatchedEnv
from flightgnn.evaluate import EVAL_SEED_BASE, run_episodes
from flightgnn.geometry import box_clearance
from flightgnn.planner import ClearanceField, PlannerConfig, PlannerController, plan_paths
from flightgnn.scene import generate_scene


def _densify(path: np.ndarray, step_m: float = 0.01) -> np.ndarray:
    """Points every `step_m` (or closer) along a polyline (K, 3)."""
    parts = [a + np.linspace(0.0, 1.0, int(np.linalg.norm(b - a) / step_m) + 2)[:, None] * (b - a)
             for a, b in zip(path[:-1], path[1:])]
    return np.concatenate(parts)


def test_clearance_field_is_exact_at_voxel_centres(world):
    scene = generate_scene("hard", seed=EVAL_SEED_BASE)
    center, half = scene.obstacles(world)
    field = ClearanceField(center, half, world.arena.low_m, world.arena.high_m, world.uav.radius_m, 0.1)
    assert field.values.shape == (80, 80, 40)
    idx = np.random.default_rng(0).integers(0, field.values.shape, size=(500, 3))
    points = field.point_of(idx)
    expected = box_clearance(points, center, half, world.uav.radius_m).min(axis=-1)
    np.testing.assert_allclose(field.values[tuple(idx.T)], expected, atol=1e-12)
    np.testing.assert_allclose(field.at(points), expected, atol=1e-12)


def test_planned_paths_keep_clearance_from_every_box_and_wall(world):
    cfg = PlannerConfig()
    for k in range(3):
        scene = generate_scene("hard", seed=EVAL_SEED_BASE + k)
        center, half = scene.obstacles(world)
        paths = plan_paths(center, half, scene.starts_m, scene.targets_m, world, cfg)
        assert len(paths) == scene.num_uavs
        for path, start, target in zip(paths, scene.starts_m, scene.targets_m):
            np.testing.assert_array_equal(path[0], start)
            np.testing.assert_array_equal(path[-1], target)
            clearance = box_clearance(_densify(path), center, half, world.uav.radius_m)  # (P, M)
            assert clearance.min() >= cfg.node_clearance_m, (k, clearance.min())


def test_path_bends_around_a_box_across_the_straight_line(world, make_scene, hand_env):
    """One box on the start-target line: an obstacle-blind planner would fly straight through it."""
    start, target = np.array([-3.0, 0.0, 2.0]), np.array([3.0, 0.0, 2.0])
    box_c, box_h = np.array([[0.0, 0.0, 2.0]]), np.array([[0.5, 0.5, 0.5]])
    scene = make_scene([start], [target], box_c, box_h)
    center, half = scene.obstacles(world)
    (path,) = plan_paths(center, half, scene.starts_m, scene.targets_m, world)
    offset = np.linalg.norm(_densify(path)[:, 1:], axis=1)  # distance from the straight line (y, z)
    assert offset.max() > 0.5 + world.uav.radius_m + 0.1
    clearance = box_clearance(_densify(path), box_c, box_h, world.uav.radius_m)
    assert clearance.min() >= PlannerConfig().shortcut_clearance_m - 0.02  # interpolation error of the field

    env = hand_env(scene)  # and it flies it: no contact, arrives, holds
    planner = PlannerController()
    planner.bind(env)
    obs = env.observe()
    clearance = []
    for _ in range(env.world.time.episode_steps - 1):
        obs, _, _, info = env.step(planner(obs))
        assert info.collision_events.sum() == 0
        clearance.append(box_clearance(env.pos[0], box_c, box_h, world.uav.radius_m).min())
    assert info.arrived.all()
    assert np.linalg.norm(env.pos[0, 0] - target) < 0.1
    assert min(clearance) > 0.1


def test_hard_evaluation_episodes_arrive_without_collision():
    stats, _ = run_episodes(PlannerController(), "hard", 5, num_envs=5)
    np.testing.assert_array_equal(stats.scene_seeds, EVAL_SEED_BASE + np.arange(5))
    assert stats.collisions.sum() == 0
    assert stats.arrived.all()


def test_plain_step_loop_replans_after_the_auto_reset():
    """No reset(): the controller notices the new episode (t == 0, new scene) and plans it from its starts."""
    planner = PlannerController()
    with BatchedEnv("hard", num_envs=2, nthread=1) as env:
        planner.bind(env)
        obs = env.reset(seed=EVAL_SEED_BASE + 10)
        finished = []
        for _ in range(2 * env.world.time.episode_steps):
            starts = env.pos.copy() if (env.t == 0).all() else None
            actions = planner(obs)
            assert actions.shape == (2, env.num_uavs, 3) and np.abs(actions).max() <= 1.0
            if starts is not None:
                np.testing.assert_array_equal(planner._wp[:, :, 0], starts)
                np.testing.assert_array_equal(planner._planned_seed, env.scene_seeds)
            obs, _, dones, info = env.step(actions)
            if dones.any():
                finished.append(info.episodes)
    assert len(finished) == 2
    np.testing.assert_array_equal(np.concatenate([f.scene_seeds for f in finished]), EVAL_SEED_BASE + 10 + np.arange(4))
    assert all(f.collisions.sum() == 0 and f.arrived.all() for f in finished)
