"""The learning diagnostics under tools/ (plateau_probe.py, sb3_reference.py, the escape-choice probes): their
helpers by hand, the SB3 reference's VecEnv wrapper against the environment it wraps, and the choice probes
on an untrained escape head."""

import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))  # the tools import tools/ladder.py


def test_ahead_marks_a_collision_within_the_window_and_never_across_an_episode_end(load_tool):
    probe = load_tool("plateau_probe")
    crashed = torch.zeros(8, 1, 1, dtype=torch.bool)
    crashed[5] = True
    ends = torch.zeros(8, 1, dtype=torch.bool)
    got = probe._ahead(crashed, ends, 2, 3)[:, 0, 0].tolist()
    assert got == [False, False, True, True, False, False, False, False]  # t = 2, 3: the crash 3 and 2 steps on
    ends[3] = True  # an episode ends after step 3: the crash at 5 belongs to the next one
    got = probe._ahead(crashed, ends, 2, 3)[:, 0, 0].tolist()
    assert got == [False] * 8


def test_auc_and_average_precision_by_hand(load_tool):
    probe = load_tool("plateau_probe")
    y = np.array([0, 1, 0, 1])
    assert probe._auc(y, np.array([0.1, 0.9, 0.2, 0.8])) == (1.0, 1.0)
    auc, ap = probe._auc(y, np.array([0.9, 0.1, 0.8, 0.2]))
    assert auc == 0.0 and ap == pytest.approx((1 / 3 + 2 / 4) / 2)


def test_sb3_wrapper_steps_the_rung_and_marks_truncation_for_bootstrapping(load_tool):
    sb3 = load_tool("sb3_reference")
    from flightgnn.observation import flat_observation_size
    from flightgnn.config import load_world

    env = sb3.FlatRung("one-uav-easy", num_envs=2, seed=0)
    try:
        obs = env.reset()
        assert obs.shape == (2, flat_observation_size(load_world().sensing)) and obs.dtype == np.float32
        for t in range(250):
            obs, reward, done, infos = env.step(np.zeros((2, 3), np.float32))
            assert reward.shape == (2,) and done.shape == (2,)
            if t < 249:
                assert not done.any() and infos == [{}, {}]
        assert done.all() and all(i["TimeLimit.truncated"] for i in infos)  # episodes end by truncation only
        assert not np.array_equal(infos[0]["terminal_observation"], obs[0])  # the final one, not the reset one
        assert len(env.episodes) == 2
    finally:
        env.close()
    with pytest.raises(ValueError, match="UAVs"):
        sb3.FlatRung("easy", num_envs=1, seed=0)


def test_choice_probe_compares_a_students_escape_starts_with_either_teacher(load_tool, tmp_path):
    """An untrained escape head against the reactive and the guided teacher on two hard scenes: the probe
    finds escape starts, and each teacher's agreement is a share in [0, 1] (with an untrained head, not 1)."""
    from flightgnn.checkpoint import save_checkpoint
    from flightgnn.nets import ModelConfig, build_actor

    cfg = ModelConfig(hidden=32, entity_mlp=32, head_ego=True, memory=16, stall_clock=True, escape_head=True,
                      velocity_gain=8 / 3)
    torch.manual_seed(0)
    path = save_checkpoint(tmp_path / "head.pt", {"algo": "ec-informappo", "model": cfg.to_dict(),
                                                  "actor": build_actor(cfg).state_dict(), "step": 0})
    probe = load_tool("choice_probe")
    for teacher in ("reactive", "reactive-guided"):
        out = probe.probe(path, 2, 5000, num_envs=2, teacher_name=teacher)
        assert out["teacher"] == teacher and out["escape_starts"] > 0, out
        assert 0.0 <= out["agree"] < 1.0 and -1.0 <= out["cosine_mean"] <= 1.0, out
        assert ("regret_mean" in out) == (teacher == "reactive-guided")
    assert out["regret_mean"] > 0.0 and out["regret_median"] >= 0.0, out


def _untrained_escape_head(tmp_path):
    from flightgnn.checkpoint import save_checkpoint
    from flightgnn.nets import ModelConfig, build_actor

    cfg = ModelConfig(hidden=32, entity_mlp=32, head_ego=True, memory=16, stall_clock=True, escape_head=True,
                      velocity_gain=8 / 3)
    torch.manual_seed(0)
    return save_checkpoint(tmp_path / "head.pt", {"algo": "ec-informappo", "model": cfg.to_dict(),
                                                  "actor": build_actor(cfg).state_dict(), "step": 0})


def test_choice_oracle_flies_the_student_with_another_chooser(load_tool, tmp_path):
    """`own` is the student's plain evaluation on the same scenes; handing the choice to the guided teacher
    changes the flights (an untrained head does not choose as it does)."""
    from flightgnn.evaluate import run_episodes
    from flightgnn.metrics import summarize
    from flightgnn.policy import load_policy

    path = _untrained_escape_head(tmp_path)
    oracle = load_tool("choice_oracle")
    own = oracle.fly(path, "own", 2, 5000, num_envs=2)
    plain = summarize(run_episodes(load_policy(path), "hard", 2, seed=5000, num_envs=2)[0])
    assert own["avg_reward"] == pytest.approx(plain["avg_reward"]) and own["uav_flights"] == 10
    guided = oracle.fly(path, "reactive-guided", 2, 5000, num_envs=2)
    assert guided["avg_reward"] != pytest.approx(own["avg_reward"]), (own, guided)
    assert guided["not_arrived"] + guided["collided"] <= guided["uav_flights"]


def test_choice_fit_compares_both_losses_on_held_out_states(load_tool, tmp_path):
    """Two batches of one scene, one held out: each loss gets its rows, regrets are metres >= 0."""
    fit = load_tool("choice_fit")
    out = fit.compare(_untrained_escape_head(tmp_path), batches=2, num_envs=1, seed=9000, steps=5, fits=1,
                      batch=64, lr=1e-3)
    for key in ("before", "cross_entropy", "regret"):
        row = out[key] if key == "before" else out[key][-1]
        assert row["regret_weighted"] >= 0.0 and 0.0 <= row["agree"] <= 1.0 and row["states"] == 5 * 250, row


def test_filter_probe_projects_commands_and_leaves_free_space_alone(load_tool, tmp_path):
    """The filter leaves an action alone where nothing is observed and slows a command straight at the nearest
    observed point (with the UAV already moving); the probe's unfiltered flight is the student's plain
    evaluation, with one event per collision."""
    from flightgnn.env import BatchedEnv
    from flightgnn.evaluate import run_episodes
    from flightgnn.metrics import summarize
    from flightgnn.policy import load_policy
    from flightgnn.reactive import _REL_POS, ReactiveController, obstacle_points

    probe, teacher = load_tool("filter_probe"), ReactiveController()
    path = _untrained_escape_head(tmp_path)
    actor = load_policy(path).actor
    gain, v_scale = float(actor.velocity_gain), float(actor.vel_scale)
    with BatchedEnv("hard", num_envs=2) as env:
        obs = env.reset(seed=5000)
    offset, clearance, _, _ = obstacle_points(obs, 0.1)
    nearest = np.take_along_axis(offset, clearance.argmin(-1)[..., None, None], -2)[..., 0, :]
    dist = np.linalg.norm(nearest, axis=-1, keepdims=True)
    nodes = obs["nodes"].copy()  # every observed point pulled in: the nearest 0.13 m away (the margin is 0.12 m)
    nodes[..., _REL_POS] *= ((0.1 + 0.13) / dist)[..., None, :].astype(np.float32)
    ego = obs["ego"].copy()
    ego[..., 3:6] = 0.25 * nearest / dist  # already flying at it, 0.25 m/s
    close = dict(obs, nodes=nodes, ego=ego)
    v_c = 0.3 * nearest / dist  # 0.3 m/s at it: an action inside [-1, 1], so the law's inverse is exact
    action = actor.action_of(torch.from_numpy(v_c / v_scale).float(), torch.from_numpy(ego)).numpy()
    assert np.abs(action).max() < 1.0
    out = probe.filtered(close, action, gain, v_scale, teacher)
    implied = (out + gain * ego[..., 3:6]) / (1.0 / v_scale + gain)
    assert np.all((implied * nearest / dist).sum(-1) < 0.25)  # the braking limit there is ~0.17 m/s
    free = dict(close, mask=np.zeros_like(obs["mask"]))
    assert np.array_equal(probe.filtered(free, action, gain, v_scale, teacher), action)
    light = ReactiveController(dataclasses.replace(teacher.cfg, margin_m=0.04, uav_margin_m=0.04))
    assert np.array_equal(probe.filtered(close, action, gain, v_scale, light), action)  # its limit: ~0.5 m/s
    assert probe.parse_filter_params(["margin_m=0.04", "alternate_sides=false", "filter_passes=2"]) == {
        "margin_m": 0.04, "alternate_sides": False, "filter_passes": 2}
    for bad in (["margin=0.04"], ["margin_m"], ["filter_passes=2.5"], ["alternate_sides=yes"],
                ["margin_m=0.04", "margin_m=0.05"]):
        with pytest.raises(SystemExit, match="filter-param"):
            probe.parse_filter_params(bad)
    with pytest.raises(TypeError, match="no_such_field"):  # fly builds its filter from filter_params
        probe.fly(path, True, 1, 5000, num_envs=1, filter_params={"no_such_field": 1.0})

    plain = summarize(run_episodes(load_policy(path), "hard", 1, seed=5000, num_envs=1)[0])
    off = probe.fly(path, False, 1, 5000, num_envs=1)
    assert off["avg_reward"] == pytest.approx(plain["avg_reward"]) and off["uav_flights"] == 5
    assert len(off["collision_events"]) == round(plain["avg_collision_count"])  # one episode: its events
    on = probe.fly(path, True, 1, 5000, num_envs=1)  # an untrained head hardly moves: only the plumbing
    assert on["uav_flights"] == 5 and on["not_arrived"] + on["collided"] <= 5


def test_failure_overlap_counts_by_hand(load_tool):
    tool = load_tool("failure_overlap")
    a = np.array([[True, False, False], [False, True, False]])
    b = np.array([[True, True, False], [False, False, False]])
    c = np.array([[True, False, False], [False, False, True]])
    got = tool.overlap({"a": a, "b": b, "c": c})
    assert got["pairs"][0] == {"a": "a", "b": "b", "both_fail": 1, "either_fails": 3}
    assert got["pairs"][2] == {"a": "b", "b": "c", "both_fail": 1, "either_fails": 3}
    assert got["uav_flights_failed_by_k"] == [2, 3, 0, 1]  # 6 UAV-flights: 2 by none, 3 by one, 1 by all three


def test_failure_overlap_mean_action_averages_members_and_resets_each(load_tool):
    tool = load_tool("failure_overlap")

    class Fixed:
        def __init__(self, value):
            self.value, self.resets = value, 0

        def reset(self, num_envs=None):
            self.resets += 1

        def __call__(self, obs):
            return np.full(obs["ego"].shape[:-1] + (3,), self.value)

    members = [Fixed(1.0), Fixed(-0.5), Fixed(0.0)]
    mean = tool.MeanAction(members)
    mean.reset(4)
    assert [m.resets for m in members] == [1, 1, 1]
    np.testing.assert_allclose(mean({"ego": np.zeros((4, 5, 6))}), np.full((4, 5, 3), 1 / 6))


def test_failure_overlap_refuses_bad_input_before_flying(load_tool, tmp_path, monkeypatch):
    tool = load_tool("failure_overlap")

    def no_flight(*args, **kwargs):
        raise AssertionError("flew before checking its input")

    monkeypatch.setattr(tool, "run_episodes", no_flight)
    bad = tmp_path / "corrupt.pt"
    bad.write_bytes(b"not a checkpoint")
    for argv, message in ((["reactive", str(tmp_path / "missing.pt")], "neither a controller"),
                          (["reactive", "planner"], "privileged"),
                          (["reactive", "reactive"], "given twice"),
                          (["reactive", "greedy", "--mean"], "at least two checkpoints"),
                          (["reactive", str(bad)], "corrupt"),
                          (["reactive", "--episodes", "0"], "must be >= 1"),
                          (["reactive", "--scenario", "hardest"], "unknown scenario"),
                          (["reactive", "--json", str(bad / "out.json")], "out.json")):
        with pytest.raises(SystemExit, match=message):
            tool.main(argv)


def test_ladder_resume_goes_on_in_the_runs_own_folder_and_extend_copies(load_tool, tmp_path):
    ladder = load_tool("ladder")
    out = tmp_path / "rmatd3__easy__graph__3000k"
    with pytest.raises(SystemExit, match="no last.pt"):
        ladder._start(out, None, resume=True)
    out.mkdir()
    (out / "last.pt").write_bytes(b"stopped at 2.6M")
    with pytest.raises(SystemExit, match="not both"):
        ladder._start(out, tmp_path / "shorter", resume=True)
    assert ladder._start(out, None, resume=True) and (out / "last.pt").read_bytes() == b"stopped at 2.6M"
    shorter = tmp_path / "rmatd3__easy__graph__2000k"
    shorter.mkdir()
    (shorter / "last.pt").write_bytes(b"2M")
    assert ladder._start(out, shorter) and (out / "last.pt").read_bytes() == b"2M"  # --extend replaces the folder
    assert not ladder._start(tmp_path / "fresh", None)


def test_q_probe_cosine_is_taken_against_the_nearest_box_or_wall_point(load_tool):
    probe = load_tool("q_probe")
    from flightgnn.observation import F_NODE, NODE_TYPES

    nodes = np.zeros((1, 1, 3, F_NODE))
    mask = np.array([[[True, True, True]]])
    nodes[0, 0, 0, NODE_TYPES.index("box")], nodes[0, 0, 0, 4:7], nodes[0, 0, 0, 13] = 1, [0.3, 0, 0], 0.3
    nodes[0, 0, 1, NODE_TYPES.index("wall")], nodes[0, 0, 1, 4:7], nodes[0, 0, 1, 13] = 1, [0, 0, -0.8], 0.8
    nodes[0, 0, 2, NODE_TYPES.index("uav")], nodes[0, 0, 2, 4:7], nodes[0, 0, 2, 13] = 1, [0, 0.1, 0], 0.1  # not solid
    cos, dist = probe.away_cosines(np.array([[[-2.0, 0.0, 0.0]]]), nodes, mask)
    assert cos[0, 0] == pytest.approx(1.0) and dist[0, 0] == pytest.approx(0.3)  # away from the box at +x
    mask[0, 0, 0] = False  # the box slot empty: the wall below is the nearest
    cos, dist = probe.away_cosines(np.array([[[-2.0, 0.0, 0.0]]]), nodes, mask)
    assert cos[0, 0] == pytest.approx(0.0) and dist[0, 0] == pytest.approx(0.8)


def test_reward_terms_add_up_to_the_evaluators_reward_on_the_same_scenes(load_tool):
    from flightgnn.controllers import get_controller
    from flightgnn.evaluate import evaluate

    tool = load_tool("reward_terms")
    r = tool.reward_breakdown(get_controller("greedy"), "easy", episodes=3, gamma=1.0, num_envs=2)  # 2 batches, 3 kept
    m = evaluate(get_controller("greedy"), "easy", 3, num_envs=2)
    assert sum(r["terms"].values()) == pytest.approx(r["reward"]) == pytest.approx(m["avg_reward"])
    assert r["discounted_return"] == pytest.approx(r["reward"])  # gamma = 1
    assert (r["success_rate"], r["collision_rate"]) == pytest.approx((m["success_rate"], m["collision_rate"]))
    assert r["terms"]["collision"] < 0  # greedy hits boxes on these seeds


def test_reward_terms_discounts_each_flight_from_its_first_step(load_tool):
    from flightgnn.controllers import greedy
    from flightgnn.env import BatchedEnv
    from flightgnn.evaluate import EVAL_SEED_BASE

    tool = load_tool("reward_terms")
    by_hand = []  # one scene at a time: sum_t 0.9^t r_t per UAV
    for k in range(3):
        with BatchedEnv("easy", num_envs=1) as env:
            obs, done, t, disc = env.reset(seed=EVAL_SEED_BASE + k), np.zeros(1, bool), 0, 0.0
            while not done.all():
                obs, reward, done, _ = env.step(greedy(obs))
                disc, t = disc + 0.9 ** t * reward[0], t + 1
        by_hand.append(disc)
    r = tool.reward_breakdown(greedy, "easy", episodes=3, gamma=0.9, num_envs=2)  # the 3rd in a second batch
    assert r["discounted_return"] == pytest.approx(np.mean(by_hand))


def test_reward_terms_caps_each_uavs_action_into_a_ball_and_flies_the_uav_count_asked(load_tool):
    import copy

    from flightgnn.controllers import greedy
    from flightgnn.env import BatchedEnv

    tool = load_tool("reward_terms")

    class Wrapped:
        calls: list[int] = []

        def __call__(self, obs):
            return np.array([[[1.0, 1.0, 1.0], [0.3, 0.0, 0.0]]])

        def reset(self, k):
            self.calls.append(k)

    capped = tool.Capped(Wrapped(), 0.8)
    a = capped({})
    assert np.linalg.norm(a[0, 0]) == pytest.approx(0.8) and a[0, 0] == pytest.approx(np.full(3, 0.8 / 3 ** 0.5))
    assert a[0, 1] == pytest.approx([0.3, 0.0, 0.0])  # inside the ball: unchanged
    capped.reset(4)  # the wrapped policy's own
    assert Wrapped.calls == [4] and not hasattr(capped, "bind")
    assert copy.copy(capped).cap == 0.8  # no recursion through __getattr__ on a bare instance
    with BatchedEnv("easy", num_envs=1) as env:  # greedy's own actions leave the ball on an open scene's diagonal
        assert (np.linalg.norm(greedy(env.reset(seed=0)), axis=-1) > 1.0).any()
    slow = tool.reward_breakdown(tool.Capped(greedy, 0.5), "easy", episodes=2, num_envs=2, num_uavs=1)
    full = tool.reward_breakdown(greedy, "easy", episodes=2, num_envs=2, num_uavs=1)
    assert slow["uav_flights"] == full["uav_flights"] == 2 and slow["env_overrides"] == {"num_uavs": 1}
    assert slow["terms"]["wait"] < full["terms"]["wait"]  # slower: it waits at the target for fewer steps


def test_reward_terms_near_cap_slows_only_the_uavs_close_to_something(load_tool):
    from flightgnn.observation import F_NODE, NODE_TYPES

    tool = load_tool("reward_terms")
    nodes, mask = np.zeros((1, 3, 2, F_NODE)), np.zeros((1, 3, 2), bool)
    for b, k, kind, d, seen in ((0, 0, "box", 0.35, True), (1, 1, "uav", 0.45, True), (2, 0, "box", 0.15, False)):
        nodes[0, b, k, NODE_TYPES.index(kind)], nodes[0, b, k, 4:7], nodes[0, b, k, 13] = 1, (d, 0, 0), d
        mask[0, b, k] = seen  # 0.25 m clear of the box and of the UAV (two radii); the third masked off
    capped = tool.Capped(lambda obs: np.ones((1, 3, 3)), 0.5, near_m=0.3)
    norms = np.linalg.norm(capped({"nodes": nodes, "mask": mask}), axis=-1)[0]
    assert norms == pytest.approx([0.5, 0.5, 3 ** 0.5])
    capped.near_m = 0.2  # both clear by 0.25 m: neither is slowed
    assert np.linalg.norm(capped({"nodes": nodes, "mask": mask}), axis=-1)[0] == pytest.approx([3 ** 0.5] * 3)


def test_reward_terms_refuses_bad_input_before_flying(load_tool, tmp_path, monkeypatch, capsys):
    tool = load_tool("reward_terms")
    monkeypatch.setattr(tool, "reward_breakdown", lambda *a, **k: pytest.fail("flew before checking its input"))
    for argv, msg in ((["greedy", "--episodes", "0"], "--episodes must be >= 1"),
                      (["greedy", "--gamma", "1.5"], "--gamma must be in"),
                      (["greedy", "--scenario", "nowhere"], "--scenario"),
                      (["greedy", "--num-uavs", "0"], "--num-uavs must be >= 1"),
                      (["greedy", "--action-cap", "2"], "--action-cap must be in"),
                      (["greedy", "--near", "0.5"], "--near needs an --action-cap"),
                      (["greedy", str(tmp_path / "missing.pt")], "neither a controller")):
        with pytest.raises(SystemExit) as exit_:
            tool.main(argv)
        assert msg in capsys.readouterr().err + str(exit_.value.code), argv


@pytest.mark.parametrize("split", [(), ("collision", "safety")])
def test_q_probe_steps_an_off_policy_critic_along_the_flight_and_takes_each_uavs_own_gradient(load_tool, split):
    """The probe's GRU stepping equals CentralQ.unroll over the same observations, and its gradient for UAV i
    is dQ_i/da_i (finite differences), the other UAVs' actions held; for a critic with a head per reward
    group (reward_split), of the heads' sum, which is what the actor climbs."""
    from flightgnn.controllers import greedy
    from flightgnn.env import BatchedEnv
    from flightgnn.nets import ModelConfig
    from flightgnn.observation import flatten_observation
    from flightgnn.offpolicy import CentralQ, joint_of, own_action_substituted, total_q

    probe = load_tool("q_probe")
    torch.manual_seed(0)
    cfg = ModelConfig(algo="rmatd3")
    with BatchedEnv("easy", num_envs=2) as env:
        n = env.num_uavs
        obs = [env.reset(seed=3)]
        for _ in range(2):
            obs.append(env.step(greedy(obs[-1]))[0])
    critics = torch.nn.ModuleList(CentralQ(cfg, n, 32, heads=len(split) + 1 if split else 1) for _ in range(2))
    payload = {"critics": critics.state_dict(), "model": cfg.to_dict(), "num_uavs": n,
               "train_config": {"hp": {"critic_hidden": 32, "reward_split": list(split)}}}
    grad_of = probe.critic_gradient(payload, "test")
    actions = [np.random.default_rng(k).uniform(-1, 1, (2, n, 3)) for k in range(3)]
    grads = [grad_of(o, a) for o, a in zip(obs, actions)]
    flat = torch.from_numpy(np.stack([flatten_observation(o) for o in obs])).float()  # (T, B, N, F)
    q = critics[0]
    with torch.no_grad():
        h = q.unroll(flat, torch.zeros(3, 2, dtype=torch.bool))[-1]  # after o_0 .. o_2
        torch.testing.assert_close(grad_of.h.reshape(2, n, -1), h)
        a, eps = torch.from_numpy(actions[-1]).float(), 1e-2
        for i, k in ((0, 0), (3, 2)):
            up, down = a.clone(), a.clone()
            up[:, i, k] += eps
            down[:, i, k] -= eps
            fd = (total_q(q.value(flat[-1], h, joint_of(up)), bool(split))
                  - total_q(q.value(flat[-1], h, joint_of(down)), bool(split)))[:, i] / (2 * eps)
            np.testing.assert_allclose(grads[-1][:, i, k], fd.numpy(), rtol=0.05, atol=1e-3)
    grad_of.reset()
    assert grad_of.h is None
    if split:  # one head's gradient: the collision head's alone
        head = probe.critic_gradient(payload, "test", heads=[0])
        for o, a in zip(obs, actions):
            g = head(o, a)
        a = torch.from_numpy(actions[-1]).float().requires_grad_(True)
        q.value(flat[-1], h, own_action_substituted(a.detach(), a))[..., 0].sum().backward()
        np.testing.assert_allclose(g, a.grad.numpy(), rtol=1e-4, atol=1e-6)
        with pytest.raises(SystemExit, match="heads 0..2"):
            probe.critic_gradient(payload, "test", heads=[3])
    else:
        with pytest.raises(SystemExit, match="one head"):
            probe.critic_gradient(payload, "test", heads=[0])


def test_collision_probe_sees_greedy_fly_head_on_into_boxes_and_reactive_never_collide(load_tool, monkeypatch):
    """One UAV among 15 boxes: the greedy controller flies straight at full speed, so a flight's first event is
    head-on into a box, mostly with its action still pointing at it; the reactive controller has no event."""
    from pathlib import Path

    from flightgnn.controllers import get_controller

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "tools"))
    probe = load_tool("collision_probe")
    ev, flights, colliding = probe.collision_events(get_controller("greedy"), "easy", 12, num_envs=6, num_uavs=1)
    s = probe.summarise(ev, flights, colliding)
    assert flights == 12 and colliding >= 3 and s["events"] >= colliding
    first = s["first_events"]
    assert first["n"] == colliding and first["box_share"] == 1.0 and first["arrived_share"] > 0.5
    assert first["head_on_share"] == 1.0 and first["action_away_share"] < 0.5
    assert first["median_speed_m_s"] > 1.0 and first["median_clearance_m"] < 0.2
    assert first["median_closing_over_speed"] > 0.7  # straight at the box on its line
    before = first["5_steps_before"]  # 0.25 s earlier at ~2 m/s: ~0.4 m farther, closing as fast
    assert before["median_clearance_m"] > first["median_clearance_m"] + 0.2 and before["median_closing_m_s"] > 1.0
    assert first["10_steps_before"]["median_clearance_m"] > before["median_clearance_m"]
    ev, flights, colliding = probe.collision_events(get_controller("reactive"), "easy", 12, num_envs=12, num_uavs=1)
    assert colliding == 0 and probe.summarise(ev, flights, colliding)["events"] == 0


def test_collision_probe_takes_the_nearest_uav_box_or_wall_and_its_closing_rate(load_tool):
    from flightgnn.observation import F_NODE

    probe = load_tool("collision_probe")
    nodes, mask = np.zeros((1, 1, 4, F_NODE), np.float32), np.ones((1, 1, 4), bool)
    rows = [(0, (0.5, 0, 0), (-1.0, 0, 0)),   # a UAV 0.5 m ahead, closing at 1 m/s
            (1, (0, 0.3, 0), (0, 0, -2.0)),   # a box 0.3 m to the side; the ego climbs at 2 m/s
            (2, (0, 0, 0.2), (0, 0, -2.0)),   # a wall 0.2 m above: the nearest, closed on at 2 m/s
            (3, (0, 0, 0.1), (0, 0, 0))]      # the target (never a contact)
    for k, (kind, rel, vrel) in enumerate(rows):
        nodes[0, 0, k, kind], nodes[0, 0, k, 4:7], nodes[0, 0, k, 7:10] = 1.0, rel, vrel
        nodes[0, 0, k, 13] = np.linalg.norm(rel)
    kind, clearance, away, closing = probe.nearest_contact(nodes, mask, radius_m=0.1)
    assert probe.KINDS[kind[0, 0]] == "wall" and np.isclose(clearance[0, 0], 0.1)
    np.testing.assert_allclose(away[0, 0], [0, 0, -1], atol=1e-6)
    assert np.isclose(closing[0, 0], 2.0)
    mask[0, 0, 2] = False  # the wall out of view: the box, which the climb does not close on
    kind, clearance, _, closing = probe.nearest_contact(nodes, mask, radius_m=0.1)
    assert probe.KINDS[kind[0, 0]] == "box" and np.isclose(closing[0, 0], 0.0) and np.isclose(clearance[0, 0], 0.2)
    nodes[0, 0, 0, 4:7], nodes[0, 0, 0, 13] = (0.35, 0, 0), 0.35  # the UAV's centre 0.35 m away, farther than the
    kind, clearance, _, closing = probe.nearest_contact(nodes, mask, radius_m=0.1)  # box's point, but two radii
    assert probe.KINDS[kind[0, 0]] == "uav" and np.isclose(closing[0, 0], 1.0) and np.isclose(clearance[0, 0], 0.15)
    mask[0, 0, :3] = False  # only the target in view
    kind, clearance, _, _ = probe.nearest_contact(nodes, mask, radius_m=0.1)
    assert kind[0, 0] == -1 and np.isinf(clearance[0, 0])


def test_actor_chase_trains_only_the_actor_against_the_frozen_critic(load_tool, tmp_path, monkeypatch):
    from flightgnn import offpolicy as op
    from flightgnn.checkpoint import load_checkpoint
    from flightgnn.train import Stage

    tool = load_tool("actor_chase")
    cfg = op.load_offpolicy_config(
        "rmatd3", (Stage("easy"),), total_steps=400, num_envs=4, scene_pool=4, pool_refresh=0.1,
        checkpoint_every_steps=400, scenario_overrides={"num_uavs": 1, "num_obstacles": 2}, warmup_steps=100,
        threads=1, env_steps_per_update=4, batch_size=4, seq_len=4, burn_in=2, buffer_episodes=8,
        model={"hidden": 16, "entity_mlp": 16, "graph_actor": True})
    op.OffPolicyTrainer(cfg, tmp_path, progress=False, tensorboard=False, log=lambda s: None).run()
    before = load_checkpoint(tmp_path / "final.pt")
    seen = {}
    real_save = op.OffPolicyTrainer.save

    def save(trainer, name="last.pt"):  # what each scored policy was
        seen[name] = {k: v.clone() for k, v in trainer.actor.state_dict().items()}
        seen["critics"] = {k: v.clone() for k, v in trainer.critics.state_dict().items()}
        return real_save(trainer, name)

    flown = []  # which checkpoint each row's flights were flown with

    def load_policy(path):
        flown.append(Path(path).name)
        return real_load(path)

    real_load = tool.load_policy
    monkeypatch.setattr(op.OffPolicyTrainer, "save", save)
    monkeypatch.setattr(tool, "load_policy", load_policy)
    report = tool.chase(tmp_path, updates=4, every=2, fill_steps=120, episodes=1)
    assert [r["updates"] for r in report["rows"]] == [0, 2, 4] and flown == ["chase_0.pt", "chase_2.pt", "chase_4.pt"]
    assert report["step"] == before["step"]  # the run's own step, not counting the refill
    assert all(0.0 <= r["collision_rate"] <= 1.0 and np.isfinite(r["mean_q"]) for r in report["rows"])
    assert all(torch.equal(seen["chase_0.pt"][k], v) for k, v in before["actor"].items())  # scored as saved
    assert any(not torch.equal(seen["chase_4.pt"][k], v) for k, v in before["actor"].items())  # the actor moved
    assert all(torch.equal(seen["critics"][k], v) for k, v in before["critics"].items())  # the critic did not
    assert not any(p.name.startswith("chase") for p in tmp_path.iterdir())  # nothing written beside the run


def test_actor_chase_refuses_bad_input_before_flying(load_tool, tmp_path, capsys):
    tool = load_tool("actor_chase")
    (tmp_path / "config.json").write_text(json.dumps({"num_envs": 32, "hp": {"buffer_episodes": 800}}))
    (tmp_path / "final.pt").write_bytes(b"")
    for argv, msg in (([str(tmp_path), "--updates", "0"], "--updates must be >= 1"),
                      ([str(tmp_path / "nowhere")], "needs config.json and final.pt"),
                      ([str(tmp_path), "--fill-steps", "500000"], "more than this run's replay keeps (192000")):
        with pytest.raises(SystemExit):
            tool.main(argv)
        assert msg in capsys.readouterr().err, argv


def test_vine_probe_reads_a_ppo_run_and_accounts_for_every_closing_pair(load_tool, tmp_path):
    probe = load_tool("vine_probe")
    from flightgnn.train import Stage, Trainer, load_train_config

    cfg = load_train_config("ec-informappo", (Stage("easy"),), total_steps=4000, seed=0, threads=1, num_envs=16,
                            rollout_steps=50, scenario_overrides={"num_uavs": 1, "num_obstacles": 15},
                            model={"hidden": 16, "heads": 2, "entity_mlp": 16, "head_ego": True},
                            checkpoint_every_steps=4000)
    Trainer(cfg, tmp_path, progress=False, tensorboard=False, log=lambda s: None).run()  # one episode: last.pt
    trainer = probe.load_trainer(tmp_path)
    got = probe.probe(trainer, "one-uav-easy", hold=3, envs=16, horizon=5, every=4)
    assert got["states"] > 0 and got["hold"] == 3 and -1.0 <= got["corr_adv_away"] <= 1.0
    pairs = got["closing_pairs"]
    assert pairs["n"] > 0  # an untrained policy among 15 boxes flies at some of them
    shares = pairs["both_collide"] + pairs["neither"] + pairs["away_avoids_other_hits"] + pairs["away_hits_other_avoids"]
    assert shares == pytest.approx(1.0)


def test_tune_reactive_flies_every_setting_on_the_uav_count_asked_and_writes_them(load_tool, tmp_path, capsys):
    tool = load_tool("tune_reactive")
    out = tmp_path / "fast.json"
    tool.main(["--vehicle-model", "ideal", "--scenario", "easy", "--num-uavs", "1", "--episodes", "3",
               "--grid", "v_max_m_s=1.0,2.5", "--set", "a_brake_m_s2=2.0", "--json", str(out)])
    lines = [line for line in capsys.readouterr().out.splitlines() if line.startswith("success")]
    assert len(lines) == 2 and all(" reward " in line for line in lines)
    saved = json.loads(out.read_text())
    assert saved["num_uavs"] == 1 and saved["episodes"] == 3
    settings = sorted(saved["settings"].values(), key=lambda m: m["setting"]["v_max_m_s"])
    assert [m["setting"] for m in settings] == [{"a_brake_m_s2": 2.0, "v_max_m_s": 1.0},
                                                {"a_brake_m_s2": 2.0, "v_max_m_s": 2.5}]
    assert all(m["uavs_per_episode"] == 1 and m["episodes"] == 3 for m in settings)
    assert settings[0]["avg_reward"] != settings[1]["avg_reward"]  # the setting reached the controller


def test_tune_reactive_refuses_a_name_that_is_not_a_reactive_field(load_tool):
    with pytest.raises(SystemExit, match="v_maxx"):
        load_tool("tune_reactive").main(["--grid", "v_maxx=1,2"])


def test_ladder_flies_a_checkpoint_on_another_rung(load_tool, tmp_path, monkeypatch):
    ladder = load_tool("ladder")
    ckpt = Path(__file__).resolve().parents[1] / "models" / "policies" / "ec_informappo_distilled_ff.pt"
    rows = ladder.fly_checkpoints([ckpt], ["tiny", "one-box"], episodes=4)
    assert [r["rung"] for r in rows] == ["tiny", "one-box"] and all(r["episodes"] == 4 for r in rows)
    assert rows[0]["success_rate"] == 1.0 and rows[0]["collision_rate"] == 0.0  # an open arena: it arrives
    assert 0.0 <= rows[0]["median_lateral_stray_m"] < 0.3  # the student flies straight where nothing is in the way
    seen = []
    hidden = ladder.BoxesHidden(lambda obs: seen.append(obs) or np.zeros(obs["ego"].shape[:-1] + (3,)))
    from flightgnn.env import BatchedEnv

    with BatchedEnv("easy", num_envs=2, scene_pool=None, num_uavs=2) as env:
        obs = env.reset(seed=3)
    hidden(obs)
    boxes = obs["mask"] & (obs["nodes"][..., 1] > 0.5)
    assert boxes.any() and not (seen[0]["mask"] & boxes).any()  # every box slot off, the rest as it was
    assert (seen[0]["mask"] == (obs["mask"] & ~boxes)).all() and not seen[0]["nodes"][boxes].any()
    blind = ladder.fly_checkpoints([ckpt], ["one-box"], episodes=4, hide_boxes=True)
    assert [r["boxes_hidden"] for r in blind] == [False, True] and blind[0]["success_rate"] == rows[1]["success_rate"]
    track = np.zeros((1, 5, 1, 3))
    track[0, :, 0, 0] = np.arange(5.0)
    track[0, 2, 0, 1:] = [0.3, 0.4]
    np.testing.assert_allclose(ladder.lateral_stray_m(track), [[0.5]])
    monkeypatch.setattr(sys, "argv", ["ladder.py", "--fly", str(tmp_path / "none.pt"), "--rungs", "tiny"])
    with pytest.raises(SystemExit, match="no such checkpoint"):
        ladder.main()


def test_ladder_transplants_an_encoder_and_can_freeze_it(load_tool):
    ladder = load_tool("ladder")
    from flightgnn.checkpoint import load_actor
    from flightgnn.nets import ModelConfig, build_actor

    path = ladder.ROOT / ladder.VARIANTS["transplant"]["encoder_from"]
    source, _ = load_actor(path)
    for frozen in (False, True):
        torch.manual_seed(0)
        cfg = ModelConfig(**ladder.VARIANTS["transplant"]["model"])
        actor = build_actor(cfg)
        copy_of = {k: v.clone() for k, v in actor.head.state_dict().items()}
        ladder.transplant_encoder(actor, cfg, path, frozen)
        for k, v in source.encoder.state_dict().items():
            torch.testing.assert_close(actor.encoder.state_dict()[k], v)
        for k, v in actor.head.state_dict().items():  # the head stays as initialised
            torch.testing.assert_close(v, copy_of[k])
        assert all(p.requires_grad != frozen for p in actor.encoder.parameters())
        assert all(p.requires_grad for p in actor.head.parameters())


def test_ladder_starts_a_run_from_another_runs_networks(load_tool, tmp_path):
    ladder = load_tool("ladder")
    from flightgnn.train import Stage, Trainer, load_train_config

    def trainer(folder, seed):
        cfg = load_train_config("ec-informappo", (Stage("easy"),), total_steps=1_000, num_envs=4, rollout_steps=50,
                                scene_pool=8, checkpoint_every_steps=10**9, seed=seed,
                                scenario_overrides={"num_uavs": 1, "num_obstacles": 0}, model=ladder.ENCODER)
        return Trainer(cfg, folder, progress=False, tensorboard=False, log=lambda s: None)

    a = trainer(tmp_path / "a", 0)
    try:
        a.run()
    finally:
        a.close()
    b = trainer(tmp_path / "b", 1)
    started = ladder.start_networks(b, tmp_path / "a" / "final.pt")
    assert started == {"start_from": str(tmp_path / "a" / "final.pt"), "start_from_steps": a.step}
    for mine, theirs in ((b.actor, a.actor), (b.critic, a.critic)):
        for k, v in theirs.state_dict().items():
            torch.testing.assert_close(mine.state_dict()[k], v, rtol=0, atol=0)
    torch.testing.assert_close(b.value_norm.state_dict()["mean"], a.value_norm.state_dict()["mean"])
    assert b.step == 0  # its own steps count from here
    with pytest.raises(SystemExit, match="no "):
        ladder.start_networks(b, tmp_path / "none" / "final.pt")
    with pytest.raises(SystemExit, match="from-run"):
        ladder.run_rung("tiny", "encoder", 1_000, 2, tmp_path, start_from=tmp_path / "a")
