"""flightgnn.env: dynamics against the discrete equation of DESIGN §3, collision events and bounces, the
reward bookkeeping, truncation and auto-reset, determinism, bad input, PettingZoo conformance, and the
metrics computed from finished episodes (flightgnn.metrics).
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

from flightgnn.config import ConfigError, load_scenario, load_world
from flightgnn.controllers import greedy
from flightgnn.env import BatchedEnv, MultiUAVEnv
from flightgnn.geometry import min_clearance
from flightgnn.metrics import EpisodeStats, format_table, summarize, title_metrics, wilson_interval
from flightgnn.reward import TERMS
from flightgnn.scene import generate_scene

H_S, DRAG_1_S, A_MAX, SUBSTEPS, RADIUS_M, EPISODE = 0.01, 1.5, 3.0, 5, 0.1, 250  # DESIGN §3
TABLE_1 = {"arrival": 1.0, "movement": 10.0, "orientation": 0.5, "time": 1.0, "wait": 1.0, "collision": 1.0, "safety": 2.5}
LOW, HIGH = np.array([-4.0, -4.0, 0.0]), np.array([4.0, 4.0, 4.0])


# ------------------------------------------------------------------------------------------------ dynamics


def test_dynamics_match_the_discrete_equation():
    """240 control steps of 2 scenes x 2 UAVs without contacts against a plain-python integration loop."""
    b, n, seed = 2, 2, 10
    scenes = [generate_scene("easy", seed=seed + k, num_obstacles=0, num_uavs=n) for k in range(b)]
    rng = np.random.default_rng(0)
    with BatchedEnv("easy", num_envs=b, num_obstacles=0, num_uavs=n) as env:
        env.reset(seed=seed)
        p = np.array([s.starts_m for s in scenes])  # reference state, (B, N, 3)
        v = np.zeros((b, n, 3))
        np.testing.assert_array_equal(env.pos, p)
        np.testing.assert_array_equal(env.vel, 0.0)
        worst, closest_call = 0.0, np.inf
        for t in range(240):
            phase = 0.05 * t + np.array([0.0, np.pi])  # UAVs chase opposite points of a circle
            waypoint = np.stack([2 * np.cos(phase), 2 * np.sin(phase), 2 + 0.8 * np.sin(2 * phase)], axis=-1)
            raw = 1.4 * (0.8 * (waypoint - p) - 0.4 * v + 0.5 * rng.standard_normal((b, n, 3)))  # some |u| > 1
            u = np.clip(raw, -1.0, 1.0)
            for _ in range(SUBSTEPS):
                v = (v + H_S * A_MAX * u) / (1 + H_S * DRAG_1_S)
                p = p + H_S * v
                walls = np.minimum(p - LOW, HIGH - p).min() - RADIUS_M
                pair = np.linalg.norm(p[:, 0] - p[:, 1], axis=-1).min() - 2 * RADIUS_M
                closest_call = min(closest_call, walls, pair)
            _, _, dones, info = env.step(raw)
            assert not dones.any()
            assert info.collision_events.sum() == 0
            worst = max(worst, np.abs(env.pos - p).max(), np.abs(env.vel - v).max())
        assert closest_call > 0.0, "the reference flight touched something: not a contact-free test"
        assert np.abs(p - np.array([s.starts_m for s in scenes])).max() > 3.0  # it did fly
        assert worst < 1e-9


# ---------------------------------------------------------------------------------------------- collisions


def _fly(env, actions):
    """Step a 1-scene env through actions (T, N, 3): positions, velocities (T, N, 3), events (T, N), terms."""
    pos, vel, events, terms = [], [], [], []
    for u in actions:
        _, _, _, info = env.step(np.asarray(u, float)[None])
        pos.append(info.positions_m[0])
        vel.append(env.vel[0].copy())
        events.append(info.collision_events[0])
        terms.append({k: v[0] for k, v in info.reward_terms.items()})
    return np.array(pos), np.array(vel), np.array(events), terms


@pytest.mark.parametrize("loaded", ["first scene of the slot", "after a reset (scene written in place)"])
def test_uav_driven_into_a_box_collides_once_and_bounces(hand_env, make_scene, loaded):
    box = make_scene([[-2.0, 0.0, 2.0]], [[3.0, 0.0, 2.0]], [[0.0, 0.0, 2.0]], [[0.3, 0.3, 0.3]])
    if loaded.startswith("first"):
        env = hand_env(box)
    else:
        decoy = make_scene([[-2.0, 0.0, 2.0]], [[3.0, 0.0, 2.0]], [[2.0, 3.0, 1.0]], [[0.2, 0.2, 0.2]])
        env = hand_env(decoy, box)
        env.reset()  # now flying `box`
        np.testing.assert_array_equal(env.obstacle_center[0, 0], [0.0, 0.0, 2.0])
    actions = [[[1.0, 0.0, 0.0]]] * 20 + [[[0.0, 0.0, 0.0]]] * 60  # push for 1 s, then coast into the box
    pos, vel, events, terms = _fly(env, actions)
    assert events.sum() == 1
    hit = int(np.flatnonzero(events[:, 0])[0])
    collision = np.array([t["collision"][0] for t in terms])
    assert collision[hit] == -100.0 and collision.sum() == -100.0
    assert (vel[hit - 5 : hit, 0, 0] > 0.5).all()  # flying in
    assert vel[hit:, 0, 0].min() < 0.0  # velocity reversed: it bounced
    face = -0.3 - RADIUS_M  # centre x at contact
    assert pos[:, 0, 0].max() < face + 0.05  # never deep inside the box
    assert pos[-1, 0, 0] < face and vel[-1, 0, 0] < 0.0  # and it left the box, flying away
    assert terms[hit]["safety"][0] < -0.9  # clearance ~0 at the end of the contact step


def test_two_uavs_flown_into_each_other_collide_once_each(hand_env, make_scene):
    env = hand_env(make_scene([[-1.0, 0.0, 2.0], [1.0, 0.0, 2.0]], [[-3.0, 3.0, 2.0], [3.0, -3.0, 2.0]]))
    actions = [[[1.0, 0, 0], [-1.0, 0, 0]]] * 12 + [[[0.0, 0, 0], [0.0, 0, 0]]] * 40
    pos, vel, events, _ = _fly(env, actions)
    np.testing.assert_array_equal(events.sum(axis=0), [1, 1])
    assert np.array_equal(np.flatnonzero(events[:, 0]), np.flatnonzero(events[:, 1]))  # same step
    hit = int(np.flatnonzero(events[:, 0])[0])
    assert vel[hit - 1, 0, 0] > 0 > vel[hit - 1, 1, 0]
    assert vel[-1, 0, 0] < 0 < vel[-1, 1, 0]  # both bounced
    assert pos[-1, 1, 0] - pos[-1, 0, 0] > 2 * RADIUS_M  # and separated


def test_uav_driven_into_a_wall_collides_once_and_bounces(hand_env, make_scene):
    env = hand_env(make_scene([[3.0, 0.0, 2.0]], [[-3.0, 0.0, 2.0]]))
    actions = [[[1.0, 0.0, 0.0]]] * 15 + [[[0.0, 0.0, 0.0]]] * 40
    pos, vel, events, _ = _fly(env, actions)
    assert events.sum() == 1
    assert vel[-1, 0, 0] < 0.0 and pos[-1, 0, 0] < 4.0 - RADIUS_M
    assert pos[:, 0, 0].max() < 4.0 - RADIUS_M + 0.05


def test_rewards_are_the_weighted_sum_and_clearance_is_independent_of_the_env():
    with BatchedEnv("hard", num_envs=3, nthread=1) as env:
        obs = env.reset(seed=3)
        rng = np.random.default_rng(5)
        events_seen = 0
        for _ in range(60):
            prev_dist = np.linalg.norm(env.targets - env.pos, axis=-1)
            u = np.clip(greedy(obs) + 0.5 * rng.standard_normal((3, 5, 3)), -1, 1)
            obs, rewards, _, info = env.step(u)
            assert set(info.reward_terms) == set(TERMS)
            weighted = sum(TABLE_1[k] * info.reward_terms[k] for k in TERMS)
            np.testing.assert_allclose(rewards, weighted, atol=1e-12)
            dist = np.linalg.norm(env.targets - info.positions_m, axis=-1)
            np.testing.assert_allclose(info.reward_terms["movement"], prev_dist - dist, atol=1e-12)
            for b in range(3):
                c, h = env.obstacle_center[b], env.obstacle_half[b]
                c_min = min_clearance(info.positions_m[b], c, h, RADIUS_M)
                np.testing.assert_allclose(info.min_clearance_m[b], c_min, atol=1e-12)
            np.testing.assert_allclose(info.reward_terms["safety"], -np.maximum(0, (0.4 - info.min_clearance_m) / 0.4))
            np.testing.assert_array_equal(info.reward_terms["collision"], -100.0 * info.collision_events)
            events_seen += info.collision_events.sum()
        assert events_seen > 0  # the check covered collision steps too


# ----------------------------------------------------------------------------------- episodes and resets


def test_truncation_auto_reset_and_episode_stats():
    with BatchedEnv("easy", num_envs=2, nthread=1) as env:
        obs = env.reset(seed=20)
        np.testing.assert_array_equal(env.scene_seeds, [20, 21])
        returns, collisions = np.zeros((2, 5)), np.zeros((2, 5), int)
        for t in range(1, EPISODE + 1):
            targets = env.targets.copy()
            obs, rewards, dones, info = env.step(greedy(obs))
            returns += rewards
            collisions += info.collision_events
            if t < EPISODE:
                assert not dones.any() and info.final_observation is None and info.episodes is None
        assert dones.all() and info.truncated.all()
        # the final observation belongs to the finished episode ...
        final = info.final_observation
        np.testing.assert_allclose(final["ego"][..., :3], targets - info.positions_m, atol=1e-5)
        # ... and the returned one is the first of the next scenes (seeds 22, 23), at rest at their starts
        np.testing.assert_array_equal(env.scene_seeds, [22, 23])
        assert not np.allclose(final["ego"], obs["ego"])
        np.testing.assert_array_equal(obs["ego"][..., 3:], 0.0)
        with BatchedEnv("easy", num_envs=2, nthread=1) as fresh:
            expected = fresh.reset(seed=22)
        for k in expected:
            np.testing.assert_array_equal(obs[k], expected[k], err_msg=k)
        stats = info.episodes
        np.testing.assert_allclose(stats.returns, returns, atol=1e-9)
        np.testing.assert_array_equal(stats.collisions, collisions)
        np.testing.assert_array_equal(stats.arrived, info.arrived)
        np.testing.assert_array_equal(stats.scene_seeds, [20, 21])
        assert env.t.tolist() == [0, 0]
        # the next episode's bookkeeping starts from zero
        _, _, _, info = env.step(np.zeros((2, 5, 3)))
        assert not info.arrived.any()


def test_failure_priority_replays_the_scenes_that_failed():
    """pool_priority: that share of the draws follows the failed share each scene's last flight reported;
    reports of scenes no longer pooled are dropped, and a refreshed scene loses its weight."""
    from flightgnn.env import SceneSource

    kw = dict(scenario=load_scenario("easy", num_obstacles=0, num_uavs=1), world=load_world(), pool_size=16)
    src = SceneSource(**kw, pool_priority=1.0)
    seeds = [s.seed for s in src._pool]
    assert [s.seed for s in src.draw(32)] != [seeds[3]] * 32  # nothing reported yet: uniform
    src.report(np.array([seeds[3], seeds[5], 10**6]), np.array([0.6, 0.0, 1.0]))
    assert src.failure == {seeds[3]: 0.6, seeds[5]: 0.0}
    assert [s.seed for s in src.draw(32)] == [seeds[3]] * 32
    half = SceneSource(**kw, pool_priority=0.5)
    half.report(np.array([seeds[3]]), np.array([1.0]))
    share = np.mean([s.seed == seeds[3] for s in half.draw(2000)])
    assert 0.45 < share < 0.6, share  # half the draws, plus the uniform half's 1/16
    refreshed = SceneSource(**kw, pool_refresh=1.0, pool_priority=1.0)
    refreshed.report(np.array([seeds[3]]), np.array([1.0]))
    assert [s.seed for s in refreshed.draw(1)] == [seeds[3]] and refreshed.failure == {}
    plain = SceneSource(**kw)
    plain.report(np.array([seeds[3]]), np.array([1.0]))
    assert plain.failure == {}


def test_the_env_reports_each_finished_scenes_failed_share():
    with BatchedEnv("easy", num_envs=2, nthread=1, scene_pool=4, pool_priority=0.5) as env:
        obs = env.reset(seed=3)
        for _ in range(EPISODE):
            obs, _, _, info = env.step(np.zeros((2, 5, 3)))  # hovering at the start: every UAV fails
        ep = info.episodes
        assert not ep.arrived.any()
        pooled = {s.seed for s in env.scenes._pool}
        assert env.scenes.failure == {s: 1.0 for s in ep.scene_seeds.tolist() if s in pooled}
    with pytest.raises(ConfigError, match="pool_priority"):
        BatchedEnv("easy", num_envs=1, pool_priority=0.5)
    with pytest.raises(ConfigError, match="pool_priority"):
        BatchedEnv("easy", num_envs=1, scene_pool=4, pool_priority=1.5)


def test_same_seed_same_flight_and_threads_do_not_change_it():
    runs = []
    for nthread in (1, 2):
        with BatchedEnv("easy", num_envs=64, nthread=nthread) as env:
            obs = env.reset(seed=7)
            rng = np.random.default_rng(0)
            record = []
            for _ in range(25):
                obs, rewards, _, info = env.step(np.clip(greedy(obs) + rng.normal(0, 0.5, (64, 5, 3)), -1, 1))
                record.append((obs, rewards, info.collision_events))
            runs.append(record)
    for (o1, r1, e1), (o2, r2, e2) in zip(*runs):
        np.testing.assert_array_equal(r1, r2)
        np.testing.assert_array_equal(e1, e2)
        for k in o1:
            np.testing.assert_array_equal(o1[k], o2[k])


def test_nan_actions_do_not_poison_the_state():
    with BatchedEnv("easy", num_envs=1, nthread=1) as env:
        env.reset(seed=0)
        obs, rewards, _, _ = env.step(np.full((1, 5, 3), np.nan))
        assert all(np.isfinite(v).all() for v in obs.values()) and np.isfinite(rewards).all()
        assert np.isfinite(env.pos).all()


# -------------------------------------------------------------------------------------------- bad input


def test_bad_constructor_arguments_name_the_parameter():
    with pytest.raises(ConfigError, match="no_such_scenario"):
        BatchedEnv("no_such_scenario", num_envs=1)
    with pytest.raises(ConfigError, match="num_envs"):
        BatchedEnv("easy", num_envs=0)
    with pytest.raises(ConfigError, match="num_uavs"):
        BatchedEnv("easy", num_envs=1, num_uavs=-1)
    with pytest.raises(ConfigError, match="num_obstacles"):
        BatchedEnv("easy", num_envs=1, num_obstacles=-5)
    with pytest.raises(ConfigError, match="backend"):
        BatchedEnv("easy", num_envs=1, backend="ode")
    with pytest.raises(ConfigError, match="num_uavs"):
        MultiUAVEnv("easy", num_uavs=0)


@pytest.mark.parametrize("shape", [(2, 5), (1, 5, 3), (2, 4, 3), (2, 5, 2), (30,)])
def test_wrong_action_shape_is_a_clear_error(shape):
    with BatchedEnv("easy", num_envs=2, nthread=1) as env:
        env.reset(seed=0)
        with pytest.raises(ValueError, match=r"shape \(2, 5, 3\)"):
            env.step(np.zeros(shape))


def test_step_before_reset_is_an_error():
    with BatchedEnv("easy", num_envs=1, nthread=1) as env:
        with pytest.raises(RuntimeError, match="reset"):
            env.step(np.zeros((1, 5, 3)))


# ------------------------------------------------------------------------------------------- PettingZoo


def test_parallel_api_conformance():
    env = MultiUAVEnv("easy")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # pettingzoo reports API problems as warnings
        parallel_api_test(env, num_cycles=300)
    env.close()


def test_multi_uav_env_spaces_infos_rewards_and_truncation():
    env = MultiUAVEnv("easy")
    obs, infos = env.reset(seed=4)
    assert env.agents == env.possible_agents == [f"uav_{i}" for i in range(5)]
    assert all(infos[a]["scene_seed"] == 4 for a in env.agents)
    space = env.observation_space("uav_0")
    assert space is env.observation_space("uav_3") and env.action_space("uav_0") is env.action_space("uav_0")
    assert env.state().shape == env.state_space.shape and env.state_space.contains(env.state())
    twin = BatchedEnv("easy", num_envs=1, nthread=1)  # the same flight through the batched core
    twin_obs = twin.reset(seed=4)
    for t in range(1, EPISODE + 1):
        for a in env.agents:
            assert space.contains(obs[a]), (t, a)
        u = greedy({"ego": np.stack([obs[a]["ego"] for a in env.possible_agents])})
        obs, rewards, terms, truncs, infos = env.step({a: u[i] for i, a in enumerate(env.possible_agents)})
        twin_obs, twin_rewards, twin_dones, twin_info = twin.step(u[None])
        for i, a in enumerate(env.possible_agents):
            rt = infos[a]["reward_terms"]
            assert set(rt) == set(TERMS)
            assert rewards[a] == pytest.approx(sum(TABLE_1[k] * rt[k] for k in TERMS), abs=1e-9)
            assert rewards[a] == pytest.approx(float(twin_rewards[0, i]), abs=1e-12)
            assert terms[a] is False
            assert truncs[a] is (t == EPISODE)
        if t < EPISODE:
            assert env.agents == env.possible_agents
    # the last observation is the end of this episode, not the auto-reset start of the next one
    assert env.agents == []
    final, restart = twin_info.final_observation, twin_obs
    for i, a in enumerate(env.possible_agents):
        np.testing.assert_array_equal(obs[a]["ego"], final["ego"][0, i])
        np.testing.assert_array_equal(obs[a]["nodes"], final["nodes"][0, i])
        np.testing.assert_array_equal(obs[a]["mask"], final["mask"][0, i].astype(np.int8))
        assert not np.array_equal(obs[a]["ego"], restart["ego"][0, i])
    with pytest.raises(RuntimeError, match="reset"):
        env.step({a: np.zeros(3) for a in env.possible_agents})
    with pytest.raises(ValueError, match="uav_2"):
        env.reset(seed=4)
        env.step({a: np.zeros(3) for a in env.possible_agents if a != "uav_2"})
    twin.close()
    env.close()


def test_multi_uav_env_reset_seed_reproduces():
    env = MultiUAVEnv("medium")
    a, _ = env.reset(seed=9)
    env.step({agent: np.ones(3) for agent in env.agents})
    b, _ = env.reset(seed=9)
    for agent in env.possible_agents:
        for k in a[agent]:
            np.testing.assert_array_equal(a[agent][k], b[agent][k])
    c, _ = env.reset(seed=10)
    assert not np.array_equal(a["uav_0"]["ego"], c["uav_0"]["ego"])
    env.close()


# ---------------------------------------------------------------------------------------------- metrics


def test_summarize_hand_built_episodes():
    stats = EpisodeStats(
        returns=np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]),
        collisions=np.array([[0, 1, 0], [0, 0, 2]]),
        arrived=np.array([[True, True, False], [True, False, True]]),
        scene_seeds=np.array([0, 1]),
    )
    m = summarize(stats)
    # success needs arrival AND no collision: (0,0) and (1,0) only; (0,1) and (1,2) arrived but collided
    assert m["success_rate"] == pytest.approx(2 / 6)
    assert m["collision_rate"] == pytest.approx(2 / 6)
    assert m["arrival_rate"] == pytest.approx(4 / 6)
    assert m["avg_reward"] == pytest.approx(3.5)
    assert m["avg_collision_count"] == pytest.approx(1.5)  # events per episode: 1 and 2
    assert m["episode_success_rate"] == 0.0
    assert (m["episodes"], m["uavs_per_episode"]) == (2, 3)
    lo, hi = m["success_rate_ci95"]
    assert (lo, hi) == pytest.approx((0.0968, 0.7000), abs=1e-4)  # Wilson, 2 of 6
    lo, hi = m["avg_reward_ci95"]  # episode means 2 and 5: 3.5 +- 1.96 * 1.5
    assert (lo, hi) == pytest.approx((3.5 - 2.94, 3.5 + 2.94))
    for key in ("success_rate", "collision_rate", "avg_reward", "avg_collision_count", "episodes"):
        assert key in m


def test_summarize_all_succeed():
    stats = EpisodeStats(returns=np.ones((4, 5)), collisions=np.zeros((4, 5), int), arrived=np.ones((4, 5), bool),
                         scene_seeds=np.arange(4))
    m = summarize(stats)
    assert m["success_rate"] == 1.0 and m["episode_success_rate"] == 1.0 and m["collision_rate"] == 0.0


@pytest.mark.parametrize("k, n, lo, hi", [(5, 10, 0.2366, 0.7634), (0, 10, 0.0, 0.2775), (10, 10, 0.7225, 1.0),
                                          (50, 100, 0.4038, 0.5962)])
def test_wilson_interval_values(k, n, lo, hi):
    got = wilson_interval(k, n)
    assert got == pytest.approx((lo, hi), abs=1e-4)
    assert got[0] <= k / n <= got[1]
    mirror = wilson_interval(n - k, n)
    assert got == pytest.approx((1 - mirror[1], 1 - mirror[0]))


def test_wilson_interval_narrows_with_more_trials():
    widths = [np.subtract(*wilson_interval(n // 4, n)[::-1]) for n in (8, 80, 800, 8000)]
    assert all(a > b for a, b in zip(widths, widths[1:]))
    assert wilson_interval(0, 0) == (0.0, 1.0)


def test_table_prints_the_intervals_the_json_holds_and_counts_for_few_episodes():
    """One episode of 5 UAVs, all arrive, one collides once: 4/5 succeed, Wilson [37.6, 96.4] as the JSON
    holds it (not a symmetric ±), with the counts; the means of one episode have no interval."""
    one = summarize(EpisodeStats(returns=np.full((1, 5), 189.2), collisions=np.array([[0, 0, 0, 0, 1]]),
                                 arrived=np.ones((1, 5), bool), scene_seeds=np.array([7])))
    many = summarize(EpisodeStats(returns=np.ones((40, 5)), collisions=np.zeros((40, 5), int),
                                  arrived=np.ones((40, 5), bool), scene_seeds=np.arange(40)))
    header, rule, row_one, row_many = format_table({"one": one, "many": many}).splitlines()
    lo, hi = one["success_rate_ci95"]
    assert f"4/5 = 80.0% [{100 * lo:.1f}, {100 * hi:.1f}]" in row_one and "±" not in row_one
    assert "1/5 = 20.0% [3.6, 62.4]" in row_one and "189.2 [n/a]" in row_one and "1.000 [n/a]" in row_one
    assert "100.0% [98.1, 100.0]" in row_many and "/200" not in row_many  # 40 episodes: no counts
    assert "1.0 [1.0, 1.0]" in row_many and "0.000 [0.000, 0.000]" in row_many
    assert len({len(header), len(rule), len(row_one), len(row_many)}) == 1  # columns line up
    assert title_metrics(one) == "success 4/5, collision rate 1/5, avg coll. count 1.0"
