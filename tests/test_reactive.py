"""flightgnn.reactive: the observation-only controller — its safety filter by hand, a head-on box it must
fly around, and evaluation scenes flown without collisions; `flightgnn fly --controller reactive|planner`."""

from __future__ import annotations

import json

import numpy as np

from flightgnn.cli import main
from flightgnn.config import load_world
from flightgnn.evaluate import EVAL_SEED_BASE, run_episodes
from flightgnn.observation import build_observation
from flightgnn.reactive import ReactiveConfig, ReactiveController, safety_filter


def _one_uav_obs(pos, vel, target, centers, halves):
    world = load_world()
    centers, halves = np.array(centers, float).reshape(-1, 3), np.array(halves, float).reshape(-1, 3)
    return build_observation(np.array([[pos]], float), np.array([[vel]], float), np.array([[target]], float),
                             centers, halves, np.zeros(len(centers), bool), world.sensing)


def test_safety_filter_limits_the_approach_speed_to_the_braking_distance():
    cfg = ReactiveConfig()
    # a box face 0.5 m ahead along +x (clearance 0.5 - r = 0.4 m); wanting 2 m/s straight at it
    obs = _one_uav_obs([0, 0, 2], [0, 0, 0], [3, 0, 2], [[1.0, 0, 2]], [[0.5, 0.5, 0.5]])
    v = safety_filter(obs, np.array([[[2.0, 0.3, 0.0]]]), cfg)[0, 0]
    limit = np.sqrt(2 * cfg.a_brake_m_s2 * (0.4 - cfg.margin_m))
    assert abs(v[0] - limit) < 1e-9, v  # the normal component is cut to the braking limit ...
    assert abs(v[1] - 0.3) < 1e-9 and v[2] == 0.0  # ... and the tangential part is kept
    # inside the margin the limit is an outward push
    obs = _one_uav_obs([0.42, 0, 2], [0, 0, 0], [3, 0, 2], [[1.0, 0, 2]], [[0.5, 0.5, 0.5]])
    assert safety_filter(obs, np.zeros((1, 1, 3)), cfg)[0, 0, 0] < 0
    # nothing observed: unchanged
    free = _one_uav_obs([0, 0, 2], [0, 0, 0], [3, 0, 2], [[-3.5, -3.5, 0.6]], [[0.2, 0.2, 0.2]])
    np.testing.assert_array_equal(safety_filter(free, np.array([[[1.0, 0, 0]]]), cfg), [[[1.0, 0, 0]]])


def test_a_response_time_shrinks_the_braking_limit_by_the_distance_flown_before_braking():
    cfg = ReactiveConfig(reaction_s=0.5)
    obs = _one_uav_obs([0, 0, 2], [0, 0, 0], [3, 0, 2], [[1.0, 0, 2]], [[0.5, 0.5, 0.5]])
    v = safety_filter(obs, np.array([[[2.0, 0.0, 0.0]]]), cfg)[0, 0, 0]
    room = 0.4 - cfg.margin_m
    assert abs(v * cfg.reaction_s + v * v / (2 * cfg.a_brake_m_s2) - room) < 1e-9  # stops exactly at the margin
    assert v < np.sqrt(2 * cfg.a_brake_m_s2 * room) - 0.3  # well below the limit without a response time


def test_the_arducopter_tuning_flies_through_the_response_where_the_default_crashes():
    """Four hard training scenes through the fitted ArduCopter response (measured on 100: the tuned
    controller ~71 % success / ~5 % collisions, the default ~0 % / ~97 %)."""
    from flightgnn.reactive import ARDUCOPTER

    kwargs = dict(num_envs=4, seed=5000, vehicle_model="arducopter")
    tuned, _ = run_episodes(ReactiveController(ARDUCOPTER), "hard", 4, **kwargs)
    default, _ = run_episodes(ReactiveController(), "hard", 4, **kwargs)
    assert (default.collisions > 0).mean() >= 0.6, default.collisions
    assert (tuned.collisions > 0).mean() <= 0.25 and tuned.arrived.mean() >= 0.4, (tuned.collisions, tuned.arrived)


def test_flies_around_a_box_on_the_straight_line(make_scene, hand_env):
    """A box across the start -> target line: the reactive controller gets round it without touching it."""
    scene = make_scene([[-3.2, 0.0, 2.0]], [[3.2, 0.0, 2.0]], [[0.0, 0.0, 2.0]], [[0.5, 0.8, 0.8]])
    env = hand_env(scene)
    ctrl, obs = ReactiveController(), env.observe()
    events, arrived, off_line = 0, False, 0.0
    for _ in range(env.world.time.episode_steps - 1):
        obs, _, _, info = env.step(ctrl(obs))
        events += int(info.collision_events.sum())
        arrived |= bool(info.arrived.all())
        off_line = max(off_line, float(np.hypot(*env.pos[0, 0, 1:] - [0.0, 2.0])))
    assert events == 0 and arrived
    assert off_line > 0.8  # it went round the box (half-extents 0.8 across the line)


def _fly(env, ctrl) -> tuple[int, bool]:
    obs, events, arrived = env.observe(), 0, False
    for _ in range(env.world.time.episode_steps - 1):
        obs, _, _, info = env.step(ctrl(obs))
        events += int(info.collision_events.sum())
        arrived |= bool(info.arrived.all())
    return events, arrived


def test_backs_out_of_a_corner_that_blocks_every_direction_towards_the_goal(make_scene, hand_env):
    """Faces 0.22 m away on +x, +y and +z (inside the margin's reach) with the goal up and beyond them:
    the stall escape must pick a direction it can fly, away from the faces (it once picked one of them
    and hovered in the corner for the rest of the episode)."""
    scene = make_scene([[0.03, 0.03, 2.03]], [[3.0, 2.0, 3.2]], [[0.45, 0, 2], [0, 0.45, 2], [0, 0, 2.45]],
                       [[0.1, 0.6, 0.6], [0.6, 0.1, 0.6], [0.6, 0.6, 0.1]])
    events, arrived = _fly(hand_env(scene), ReactiveController())
    assert events == 0 and arrived


def test_evaluation_scenes_without_collisions():
    """Five hard evaluation scenes (measured on 1000: ~99 % success, ~0.1 % collisions)."""
    stats, _ = run_episodes(ReactiveController(), "hard", 5, num_envs=5, seed=EVAL_SEED_BASE)
    assert stats.collisions.sum() == 0
    assert stats.arrived.mean() >= 0.8, stats.arrived


def test_fly_cli_flies_the_controllers(tmp_path, capsys):
    for name in ("reactive", "reactive-guided", "planner"):
        out = tmp_path / f"{name}.json"
        assert main(["fly", "--controller", name, "--scenario", "easy", "--episodes", "2", "--json", str(out)]) == 0
        m = json.loads(out.read_text())
        assert m["policy"] == name and m["episodes"] == 2 and m["collision_rate"] == 0.0
    assert "reactive / easy" in capsys.readouterr().out
