"""RMADDPG / RMATD3 (flightgnn.offpolicy): the math by hand, network equivalences, checkpoints that the
evaluator reads, exact resume with the replay kept (or a logged message that it was not), the CLI path,
and a short learning run per algorithm on the tiny scenario."""

import csv
import json

import numpy as np
import pytest
import torch

from flightgnn import offpolicy as op
from flightgnn.checkpoint import load_checkpoint
from flightgnn.nets import ModelConfig, build_actor
from flightgnn.observation import F_EGO, F_NODE
from flightgnn.policy import load_policy
from flightgnn.train import Stage

K = 13
F = F_EGO + K * (F_NODE + 1)


def _cfg(algo="rmatd3", **kw):
    base = dict(total_steps=1_000, num_envs=4, scene_pool=8, pool_refresh=0.1, checkpoint_every_steps=1_000,
                scenario_overrides={"num_uavs": 2, "num_obstacles": 2}, warmup_steps=200, threads=1,
                env_steps_per_update=8, batch_size=8, seq_len=4, burn_in=2, buffer_episodes=8)
    base.update(kw)
    return op.load_offpolicy_config(algo, (Stage("easy"),), **base)


# ---------------------------------------------------------------------------------------------- math
def test_polyak_update_by_hand():
    src, tgt = torch.nn.Linear(2, 1), torch.nn.Linear(2, 1)
    with torch.no_grad():
        src.weight.fill_(3.0), src.bias.fill_(-1.0), tgt.weight.fill_(1.0), tgt.bias.fill_(1.0)
    op.polyak_update(tgt, src, tau=0.25)
    # 0.75 * 1 + 0.25 * 3 = 1.5;  0.75 * 1 + 0.25 * (-1) = 0.5
    torch.testing.assert_close(tgt.weight, torch.full((1, 2), 1.5))
    torch.testing.assert_close(tgt.bias, torch.full((1,), 0.5))
    torch.testing.assert_close(src.weight, torch.full((1, 2), 3.0))  # the source is untouched


def test_target_policy_smoothing_noise_is_clipped():
    gen = torch.Generator().manual_seed(0)
    mu = torch.zeros(10_000, 3)
    a = op.smoothed_target_action(mu, noise_std=10.0, noise_clip=0.5, generator=gen)
    assert a.abs().max() <= 0.5 and (a.abs() == 0.5).float().mean() > 0.9  # huge noise: almost all clipped
    near_edge = op.smoothed_target_action(torch.full((10_000, 3), 0.9), 10.0, 0.5, gen)
    assert near_edge.max() <= 1.0 and near_edge.min() >= 0.4 - 1e-6  # clipped noise, then the action range
    small = op.smoothed_target_action(mu, noise_std=0.2, noise_clip=0.5, generator=gen)
    assert 0.18 < small.std() < 0.2  # N(0, 0.2^2) truncated at 2.5 sigma


def test_td_target_always_bootstraps():
    y = op.td_target(torch.tensor([2.0, -100.0]), torch.tensor([1.0, 3.0]), gamma=0.9, reward_scale=0.1)
    torch.testing.assert_close(y, torch.tensor([0.2 + 0.9, -10.0 + 2.7]))


def test_n_step_targets_by_hand_and_shorter_at_the_window_end():
    r, q = torch.tensor([1.0, 2.0, 3.0, 4.0]), torch.tensor([10.0, 20.0, 30.0, 40.0])  # q[t] = Q'(o_{t+1})
    y = op.n_step_targets(r, q, gamma=0.5, reward_scale=1.0, n=3)
    expected = [1 + 0.5 * 2 + 0.25 * 3 + 0.125 * 30,  # r0 + g r1 + g^2 r2 + g^3 Q'(o_3)
                2 + 0.5 * 3 + 0.25 * 4 + 0.125 * 40,
                3 + 0.5 * 4 + 0.25 * 40,  # two rewards left in the window
                4 + 0.5 * 40]
    torch.testing.assert_close(y, torch.tensor(expected))
    batch_r, batch_q = torch.randn(6, 2, 5), torch.randn(6, 2, 5)
    torch.testing.assert_close(op.n_step_targets(batch_r, batch_q, 0.99, 0.1, n=1),
                               op.td_target(batch_r, batch_q, 0.99, 0.1))


def test_twin_min_takes_every_group_from_the_critic_with_the_smaller_total():
    q = torch.tensor([[[1.0, 5.0], [0.0, -2.0]],   # critic 0: totals 6, -2
                      [[2.0, 2.0], [3.0, -4.0]]])  # critic 1: totals 4, -1
    torch.testing.assert_close(op.twin_min(q, grouped=True), torch.tensor([[2.0, 2.0], [0.0, -2.0]]))
    torch.testing.assert_close(op.twin_min(q, grouped=False), torch.tensor([[1.0, 2.0], [0.0, -4.0]]))
    torch.testing.assert_close(op.twin_min(q[:1], grouped=True), q[0])  # RMADDPG: one critic
    big = torch.randn(2, 4, 3, 2, 3, generator=torch.Generator().manual_seed(0))  # (K, L, B, N, G)
    picked = op.twin_min(big, grouped=True)
    first = big[0].sum(-1, keepdim=True) <= big[1].sum(-1, keepdim=True)
    assert 0 < first.float().mean() < 1  # both critics are picked somewhere
    torch.testing.assert_close(picked, torch.where(first, big[0], big[1]))
    # the groups' targets sum to TD3's target of the summed reward and the smaller summed Q
    rew = torch.randn(4, 3, 2, 3, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(op.n_step_targets(rew, picked, 0.99, 0.1, 3).sum(-1),
                               op.n_step_targets(rew.sum(-1), big.sum(-1).min(0).values, 0.99, 0.1, 3))


def test_own_action_substitution_changes_only_the_diagonal():
    buffer = torch.arange(15.0).reshape(5, 3)
    own = -torch.ones(5, 3)
    joint = op.own_action_substituted(buffer, own)  # (N_i, N_j, 3)
    for i in range(5):
        for j in range(5):
            torch.testing.assert_close(joint[i, j], own[i] if i == j else buffer[j])
    torch.testing.assert_close(op.joint_of(buffer)[2], buffer)


# ---------------------------------------------------------------------------------------------- networks
def test_blockwise_critic_embedding_equals_linear_on_the_concatenation():
    critic = op.CentralQ(ModelConfig(algo="rmatd3"), num_uavs=5, head_hidden=32)
    obs = torch.randn(3, 4, 5, F)
    torch.testing.assert_close(critic.embed(obs), critic.embed_reference(obs), atol=1e-5, rtol=1e-5)


def test_unroll_actor_matches_stepping_the_actor_with_resets():
    actor = build_actor(ModelConfig(algo="rmaddpg"))
    torch.nn.init.normal_(actor.core.head.weight, std=0.5)  # make outputs depend on the state
    t_len, b, n = 6, 3, 2
    flat = torch.randn(t_len, b, n, F)
    flat[..., F_EGO + K * F_NODE:] = (torch.rand(t_len, b, n, K) > 0.5).float()  # masks
    starts = torch.zeros(t_len, b, dtype=torch.bool)
    starts[0], starts[3, 1] = True, True
    got = op.unroll_actor(actor, flat, starts, burn_in=2)
    h = actor.initial_state(b, n)
    for t in range(t_len):
        h = h * (~starts[t]).float()[:, None, None]
        ego, nodes, mask = op.split_flat(flat[t], K)
        want, h = actor.step(ego, nodes, None, mask, h)
        torch.testing.assert_close(got[t], want, atol=1e-6, rtol=1e-5)


# ---------------------------------------------------------------------------------------------- runs
def _trainer(cfg, out, logs=None):
    return op.OffPolicyTrainer(cfg, out, progress=False, tensorboard=False,
                               log=(logs.append if logs is not None else lambda s: None))


@pytest.mark.parametrize("algo", ["rmaddpg", "rmatd3"])
def test_checkpoint_is_read_by_load_policy_and_evaluate(tmp_path, algo):
    t = _trainer(_cfg(algo), tmp_path)
    row = t.run()
    t.close()
    assert row["step"] == 1_000 and row["update"] > 0 and np.isfinite(row["critic_loss"])
    assert (tmp_path / "final.pt").exists() and (tmp_path / op.REPLAY_FILE).exists()
    header = (tmp_path / "progress.csv").read_text().splitlines()[0].split(",")
    assert header == list(op.OFFPOLICY_CSV_FIELDS)
    policy = load_policy(tmp_path / "final.pt")
    assert policy.meta["algo"] == algo and policy.recurrent
    from flightgnn.evaluate import evaluate

    m = evaluate(policy, "easy", 2, num_envs=2, scene_pool=None, num_uavs=2, num_obstacles=2)
    assert m["episodes"] == 2
    assert np.isclose(policy.actor.log_std.exp().mean().item(), t.cfg.hp.explore_noise)  # --stochastic noise

    # the shipped form: actor only, a fraction of the size, the same actions, and not resumable
    from flightgnn.checkpoint import CheckpointError, save_policy_only

    small = save_policy_only(tmp_path / "final.pt", tmp_path / "policy.pt")
    assert small.stat().st_size < 0.5 * (tmp_path / "final.pt").stat().st_size
    assert m == evaluate(load_policy(small), "easy", 2, num_envs=2, scene_pool=None, num_uavs=2, num_obstacles=2)
    with pytest.raises(CheckpointError, match="not an off-policy training checkpoint"):
        _trainer(t.cfg, tmp_path / "x").restore(small)
    full = load_checkpoint(tmp_path / "final.pt")  # a critic of another shape (an older CentralQ, say)
    full["critics"] = {k: v[..., :1] for k, v in full["critics"].items()}
    torch.save(full, tmp_path / "old.pt")
    with pytest.raises(CheckpointError, match="networks do not fit this run's"):
        _trainer(t.cfg, tmp_path / "x").restore(tmp_path / "old.pt")


def _params(t):
    return torch.cat([p.detach().flatten() for m in (t.actor, t.critics, t.actor_target, t.critics_target)
                      for p in m.parameters()])


def test_resume_keeps_the_replay_and_reproduces_the_run(tmp_path):
    first = _trainer(_cfg(total_steps=1_000), tmp_path / "b")  # the first half: last.pt + replay at 1000
    first.run()
    first.close()
    cfg = _cfg(total_steps=1_500)  # not a whole round: runs on to the round's end at 2000 and writes final.pt
    a = _trainer(cfg, tmp_path / "a")
    a.run()
    assert a.step == 2_000 and load_checkpoint(tmp_path / "a" / "final.pt")["step"] == 2_000
    expected, updates = _params(a), a.updates
    a.close()
    with open(tmp_path / "b" / "progress.csv", "a") as f:  # a row the interrupted run logged after its checkpoint
        f.write("1500" + "," * (len(op.OFFPOLICY_CSV_FIELDS) - 1) + "\n")
    logs = []
    b = _trainer(cfg, tmp_path / "b", logs)
    b.run(resume=True)
    with open(tmp_path / "b" / "progress.csv") as f:
        assert [int(r["step"]) for r in csv.DictReader(f)] == [1_000, 2_000]  # each step once
    assert any("resumed from" in s and "step 1,000" in s for s in logs), logs
    assert any("replay buffer restored" in s for s in logs), logs
    assert b.step == 2_000 and b.updates == updates
    torch.testing.assert_close(_params(b), expected, rtol=0, atol=0)
    b.close()


def test_resume_without_the_replay_says_so(tmp_path):
    cfg = _cfg()
    a = _trainer(cfg, tmp_path)
    a.run()
    a.close()
    (tmp_path / op.REPLAY_FILE).unlink()
    logs = []
    b = _trainer(op.OffPolicyConfig.from_dict({**cfg.to_dict(), "total_steps": 2_000}), tmp_path, logs)
    b.run(resume=True)
    assert any("replay buffer NOT restored" in s and "no replay file" in s for s in logs), logs
    assert b.step == 2_000
    b.close()


def test_cli_trains_resumes_and_runs_a_curriculum(tmp_path, capsys):
    from flightgnn.cli import main

    scenario = tmp_path / "tiny.toml"
    scenario.write_text((op.PRESET_DIR / "scenario_easy.toml").read_text()
                        .replace("num_obstacles = 15", "num_obstacles = 0").replace("num_uavs = 5", "num_uavs = 1"))
    preset = tmp_path / "op.toml"
    preset.write_text((op.PRESET_DIR / "offpolicy.toml").read_text()
                      .replace('warmup_steps = "10k"', "warmup_steps = 100").replace("batch_size = 32", "batch_size = 4")
                      .replace("buffer_episodes = 800", "buffer_episodes = 8"))
    out = tmp_path / "run"
    args = ["train", "--algo", "rmaddpg", "--scenario", str(scenario), "--config", str(preset), "--out", str(out),
            "--total-steps", "500", "--num-envs", "2", "--threads", "1", "--no-progress", "--no-tensorboard"]
    assert main(args) == 0
    assert json.loads((out / "config.json").read_text())["algo"] == "rmaddpg"
    assert main(args[:-8] + ["--total-steps", "1000", "--resume", "--no-progress", "--no-tensorboard"]) == 0
    text = capsys.readouterr().out
    assert "resuming" in text and "replay buffer restored" in text and "done at step 1,000" in text
    boxes = tmp_path / "tiny_box.toml"
    boxes.write_text(scenario.read_text().replace("num_obstacles = 0", "num_obstacles = 1"))
    curriculum = tmp_path / "cl.toml"
    curriculum.write_text(f'[[stage]]\nscenario = "{scenario}"\nsteps = 500\n\n[[stage]]\nscenario = "{boxes}"\n')
    cl = tmp_path / "cl"
    assert main(["train", "--algo", "rmatd3", "--curriculum", str(curriculum), "--config", str(preset), "--out",
                 str(cl), "--total-steps", "1000", "--num-envs", "2", "--threads", "1", "--no-progress",
                 "--no-tensorboard"]) == 0  # one round (2 scenes x 250 steps) per stage
    text = capsys.readouterr().out
    assert f"train rmatd3: {scenario} -> {boxes};" in text and "step 500: stage 0" in text
    assert (cl / "stage0_tiny.pt").exists()  # named after the scenario file's stem
    assert load_checkpoint(cl / "final.pt")["stage"]["scenario"] == str(boxes)

    # the one-stage rmaddpg run (1000 steps on tiny) goes on into a curriculum that begins with its stage
    more = tmp_path / "more.toml"
    more.write_text(f'[[stage]]\nscenario = "{scenario}"\nsteps = 1000\n\n[[stage]]\nscenario = "{boxes}"\n')
    resume = ["train", "--out", str(out), "--resume", "--total-steps", "1500", "--no-progress", "--no-tensorboard"]
    assert main(resume + ["--scenario", str(boxes)]) == 2  # --scenario cannot change a resumed run's stages
    assert "cannot change them" in capsys.readouterr().err
    assert main(resume[:-4] + ["--total-steps", "1000", "--curriculum", str(more)]) == 2  # nothing left for boxes
    assert "nothing would be left for" in capsys.readouterr().err
    assert main(resume + ["--curriculum", str(more)]) == 0
    text = capsys.readouterr().out
    assert f"--resume with new stages: {scenario} 1,000, {boxes}" in text and "step 1,000: stage 0" in text
    assert load_checkpoint(out / "final.pt")["stage"]["scenario"] == str(boxes)
    swapped = tmp_path / "swapped.toml"
    swapped.write_text(f'[[stage]]\nscenario = "{boxes}"\nsteps = 1000\n\n[[stage]]\nscenario = "{scenario}"\n')
    assert main(resume[:-4] + ["--total-steps", "2000", "--curriculum", str(swapped)]) == 2  # its stage 1 is not boxes
    assert "cannot resume" in capsys.readouterr().err


def _curriculum_cfg(**kw):
    """easy (15 boxes) for 1000 steps, then medium (30 boxes) to the end; two UAVs, a replay of 12 episodes."""
    cfg = _cfg(buffer_episodes=12, **kw)
    return op.OffPolicyConfig.from_dict({**cfg.to_dict(), "scenario_overrides": {"num_uavs": 2},
                                         "stages": [Stage("easy", steps=1_000).__dict__, Stage("medium").__dict__]})


def test_curriculum_changes_stage_on_the_same_networks_and_resumes_across_the_change(tmp_path):
    cfg = _curriculum_cfg(total_steps=2_000)
    logs = []
    a = _trainer(cfg, tmp_path / "a", logs)
    a.run()
    assert any("step 1,000: stage 0 (easy) done -> stage 1 (medium)" in s for s in logs), logs
    stage0 = load_checkpoint(tmp_path / "a" / "stage0_easy.pt")
    assert stage0["step"] == 1_000 and stage0["stage"]["index"] == 0
    stage = load_checkpoint(tmp_path / "a" / "final.pt")["stage"]
    assert (stage["index"], stage["scenario"], stage["start_step"], len(stage["success_history"])) == (1, "medium", 1_000, 1)
    assert any((p != stage0["actor"][k]).any() for k, p in a.actor.state_dict().items())  # trained on in medium
    with open(tmp_path / "a" / "progress.csv") as f:
        rows = list(csv.DictReader(f))
    assert [(r["stage"], r["scenario"]) for r in rows] == [("0", "easy"), ("1", "medium")]
    assert int(rows[1]["replay_steps"]) == 2_000  # the easy episodes are kept beside the medium ones
    assert 0 < stage0["update"] < a.updates and a.critic_opt.state_dict()["state"][0]["step"] == a.updates  # one optimiser
    expected = _params(a)
    a.close()

    b = _trainer(op.OffPolicyConfig.from_dict({**cfg.to_dict(), "total_steps": 1_000}), tmp_path / "b")
    b.run()  # a run that ended with its first stage: its last.pt (and replay) are still in stage 0
    assert load_checkpoint(tmp_path / "b" / "final.pt")["stage"]["index"] == 0
    b.close()
    logs = []
    c = _trainer(cfg, tmp_path / "b", logs)
    c.run(resume=True)  # extended: the stage changes before anything is trained, the restored replay kept
    assert [s.split(":")[0] for s in logs if "done -> stage 1" in s] == ["step 1,000"], logs
    assert any("replay buffer restored" in s for s in logs), logs
    torch.testing.assert_close(_params(c), expected, rtol=0, atol=0)  # the run it would have been without the stop
    c.close()

    other = op.OffPolicyConfig.from_dict({**cfg.to_dict(), "stages": [Stage("hard").__dict__]})
    with pytest.raises(op.CheckpointError, match=r"saved in stage 1 \(medium\)"):
        _trainer(other, tmp_path / "x").restore(tmp_path / "a" / "last.pt")


def test_a_curriculum_of_different_uav_counts_is_refused(tmp_path):
    one = tmp_path / "one.toml"
    one.write_text((op.PRESET_DIR / "scenario_easy.toml").read_text().replace("num_uavs = 5", "num_uavs = 1"))
    with pytest.raises(op.ConfigError, match=r"same number of UAVs, got \[1, 5\]"):
        op.load_offpolicy_config("rmatd3", (Stage(str(one), steps=1_000), Stage("medium")))


# ---------------------------------------------------------------------------------------------- learning
@pytest.mark.slow
@pytest.mark.parametrize("algo", ["rmaddpg", "rmatd3"])
def test_learns_to_fly_to_the_target_on_the_tiny_scenario(tmp_path, load_tool, algo):
    """32k steps from scratch (~3 min each, so `-m slow`, outside the default suite): the deterministic policy closes most of the ~7 m to the target and
    rarely collides (measured: RMADDPG 0.61 m closest, 25 % collisions; RMATD3 1.10 m, 6 %, over 32 episodes;
    the untrained actor: 7.22 m, it barely moves). Success (d < 0.1 m) takes longer: README, "The off-policy baselines learn"."""
    tiny = load_tool("offpolicy_tiny")
    cfg = op.load_offpolicy_config(algo, (Stage("easy"),), **tiny.TEST_SETTINGS)
    t = _trainer(cfg, tmp_path)
    try:
        t.run()
    finally:
        t.close()
    flights = tiny.closest_approach(tmp_path / "final.pt", episodes=32)
    assert flights["start_m"] > 5.0, flights
    assert flights["closest_m"] < 0.25 * flights["start_m"], flights
    assert flights["collision_rate"] <= 0.4, flights


@pytest.mark.parametrize("target_frame", [False, True])
def test_graph_actor_reads_the_replays_flat_rows_as_the_env_graph_and_trains(tmp_path, target_frame):
    """[model] graph_actor: the off-policy learner flies the feed-forward EC actor. Its actions from the
    replay's flat rows (edges rebuilt from the nodes) equal those from the environment's observation dict
    (in the world frame, also for an actor that reads the target frame); a short run trains it (the actor's
    parameters move), and load_policy flies the checkpoint."""
    from flightgnn.env import BatchedEnv
    from flightgnn.nets import GraphActor
    from flightgnn.observation import flatten_observation

    model = {"hidden": 32, "heads": 4, "entity_mlp": 32, "head_ego": True, "graph_actor": True,
             "target_frame": target_frame}
    cfg = _cfg(model=model)
    t = _trainer(cfg, tmp_path)
    with torch.no_grad():  # a head whose actions are far from zero, so that a frame mix-up shows
        torch.nn.init.normal_(t.actor.head[2].weight, std=1.0)
    assert isinstance(t.actor, GraphActor) and not t.actor.recurrent
    with BatchedEnv("easy", num_envs=3, scene_pool=None, num_uavs=2, num_obstacles=6) as env:
        obs = env.reset(seed=5)
    graph = [torch.as_tensor(obs[k]) for k in ("ego", "nodes", "edges", "mask")]
    flat = torch.as_tensor(flatten_observation(obs))
    with torch.no_grad():
        torch.testing.assert_close(op.unroll_actor(t.actor, flat[None], torch.zeros(1, 3, dtype=torch.bool))[0],
                                   t.actor.mean(*graph))
    before = torch.cat([p.detach().flatten() for p in t.actor_params])
    row = t.run()
    t.close()
    assert row["update"] > 0 and np.isfinite(t.last_actor_loss) and np.isfinite(row["critic_loss"])
    assert not torch.equal(before, torch.cat([p.detach().flatten() for p in t.actor_params]))
    policy = load_policy(tmp_path / "final.pt")
    assert isinstance(policy.actor, GraphActor) and policy.meta["algo"] == "rmatd3"
    with pytest.raises(ValueError, match="graph_actor"):
        ModelConfig(algo="ec-informappo", graph_actor=True)


def test_reward_split_critics_learn_each_group_and_their_sum_is_the_reward(tmp_path):
    """reward_split: the replay holds one reward per group, weighted terms then the rest, summing to the
    world's reward (the same warm-up flights as an unsplit run of the seed); the critics have a head per
    group, train, checkpoint and resume; a name that is not a reward term is refused."""
    from flightgnn import reward as reward_fn
    from flightgnn.config import ConfigError, load_world

    with pytest.raises(ConfigError, match="reward_split must name distinct reward terms"):
        _cfg(reward_split=("collisions",))
    split_cfg = _cfg(reward_split=["collision", "safety"])  # a list, as TOML gives it
    assert split_cfg.hp.reward_split == ("collision", "safety")
    assert op.OffPolicyConfig.from_dict(json.loads(json.dumps(split_cfg.to_dict()))) == split_cfg
    runs = {}
    for name, cfg in (("plain", _cfg()), ("split", split_cfg)):
        t = _trainer(cfg, tmp_path / name)
        t._open_env()
        t.replay.begin(t.obs)
        for _ in range(40):  # warm-up: uniform random actions from the seeded generator
            t.env_step()
        runs[name] = t
    plain, split = runs["plain"], runs["split"]
    rows = np.flatnonzero(split.replay.used)
    r_split, r_plain = split.replay.rewards[rows, :40], plain.replay.rewards[rows, :40]
    assert r_split.shape[-1] == 3 and split.critics[0].heads == 3
    np.testing.assert_allclose(r_split.sum(-1), r_plain, rtol=1e-5, atol=1e-4)
    w = load_world().reward.weights
    assert set(np.unique(r_split[..., 0] / w.collision)) <= {0.0, -100.0, -200.0}  # -100 per collision event
    assert (r_split[..., 1] <= 0).all() and (r_split[..., 1] >= -w.safety).all()
    assert (r_split[..., 1] < 0).any()  # the random flights pass within 0.4 m of something
    for t in runs.values():
        t.close()

    logs = []
    t = _trainer(split_cfg, tmp_path / "run", logs)
    row = t.run()
    t.close()
    assert row["update"] > 0 and np.isfinite(row["critic_loss"]) and np.isfinite(row["q_mean"])
    resumed = _trainer(op.OffPolicyConfig.from_dict({**split_cfg.to_dict(), "total_steps": 2_000}), tmp_path / "run", logs)
    resumed.run(resume=True)
    resumed.close()
    assert any("replay buffer restored" in s for s in logs), logs
    for other in ((), ("safety", "collision")):  # heads and replay groups that would be misread
        with pytest.raises(op.CheckpointError, match="reward_split"):
            _trainer(_cfg(reward_split=other), tmp_path / "x").restore(tmp_path / "run" / "final.pt")
    with pytest.raises(ConfigError, match="leave one out"):
        _cfg(reward_split=reward_fn.TERMS)
    t = _trainer(_cfg("rmaddpg", reward_split=("collision",)), tmp_path / "rmaddpg")  # one critic, two heads
    row = t.run()
    t.close()
    assert row["update"] > 0 and np.isfinite(row["critic_loss"]) and t.critics[0].heads == 2


def test_event_replay_records_the_collision_steps_and_trains(tmp_path):
    """The trainer marks each replay step where a UAV of the scene had a collision event (exactly the steps
    whose collision reward is -100 per event); event_share draws batches over them, with the critics' loss
    importance-weighted or not, and a bad share is refused."""
    from flightgnn.config import ConfigError, load_world

    with pytest.raises(ConfigError, match="event_share"):
        _cfg(event_share=1.0)
    cfg = _cfg(event_share=0.25, reward_split=["collision"])
    t = _trainer(cfg, tmp_path)
    t._open_env()
    t.replay.begin(t.obs)
    for _ in range(120):  # warm-up flights: uniform random actions, which hit the walls and boxes
        t.env_step()
    rows = np.flatnonzero(t.replay.used)
    collided = (t.replay.rewards[rows, :120, :, 0] / load_world().reward.weights.collision < 0).any(-1)
    assert collided.any()
    np.testing.assert_array_equal(t.replay.events[rows, :120], collided)
    t.close()
    losses = []
    for weights in (True, False):
        t = _trainer(_cfg(event_share=0.25, event_weights=weights), tmp_path / f"run{weights}")
        row = t.run()
        t.close()
        assert row["update"] > 0 and np.isfinite(row["critic_loss"])
        losses.append(row["critic_loss"])
    assert losses[0] != losses[1]  # the same seed and draws: only the weights differ
