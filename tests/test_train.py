"""Training (flightgnn.train): a short real learning run, exact resume, and checkpoint errors."""

import dataclasses

import numpy as np
import pytest
import torch

from flightgnn.checkpoint import CheckpointError, load_actor, load_checkpoint, save_checkpoint
from flightgnn.policy import TorchPolicy, load_policy
from flightgnn.train import Stage, Trainer, load_train_config, parse_steps, stages_from_budgets

TINY = {"num_uavs": 1, "num_obstacles": 0}  # one UAV, no boxes: start slab -> target slab across the arena


def _cfg(**kw):
    base = dict(total_steps=80_000, num_envs=32, rollout_steps=50, scene_pool=64, pool_refresh=0.1,
                checkpoint_every_steps=10**9, scenario_overrides=TINY, seed=0)
    base.update(kw)
    return load_train_config("ec-informappo", (Stage("easy"),), **base)


@pytest.mark.slow
def test_ec_informappo_learns_the_tiny_scenario(tmp_path):
    """From ~0 success to a clear threshold in 80k environment steps (10 logged rounds), ~40 s on 2 cores: in
    `-m slow` with the other learning checks. It needs all 80k (seed 0: 0 % to 32k, 56 % at 72k, 100 % at 80k)."""
    trainer = Trainer(_cfg(), tmp_path, progress=False, tensorboard=False, log=lambda s: None)
    rows = []
    trainer.run.__func__  # noqa: B018  (the plain loop below records every logged row)
    import flightgnn.train as train_mod

    write = train_mod._Logs.write

    def record(self, row):
        rows.append(row)
        write(self, row)

    train_mod._Logs.write = record
    try:
        trainer.run()
    finally:
        train_mod._Logs.write = write
        trainer.close()
    first, last = rows[0]["success_rate"], max(r["success_rate"] for r in rows[-3:])
    assert first <= 0.1, f"the untrained policy should almost never arrive, got {first}"
    assert last >= 0.5, f"success rate only reached {last} after {rows[-1]['step']} steps: {[r['success_rate'] for r in rows]}"
    # the shipped artefacts: a checkpoint whose deterministic actor flies the task too
    policy = load_policy(tmp_path / "final.pt")
    from flightgnn.evaluate import evaluate

    m = evaluate(policy, "easy", 20, num_envs=20, scene_pool=None, **TINY)
    assert m["success_rate"] >= 0.5
    assert (tmp_path / "progress.csv").read_text().count("\n") == len(rows) + 1


def _params(trainer):
    return torch.cat([p.detach().flatten() for p in [*trainer.actor.parameters(), *trainer.critic.parameters()]])


def test_resume_continues_step_counter_and_reproduces_the_next_update(tmp_path):
    # 5 updates of 4 scenes x 50 steps tile one 250-step episode; the checkpoint falls at its end
    cfg = _cfg(total_steps=2_000, num_envs=4, scene_pool=8, checkpoint_every_steps=1_000)
    a = Trainer(cfg, tmp_path / "a", progress=False, tensorboard=False, log=lambda s: None)
    a.run(max_updates=6)  # checkpoint after update 5 (step 1000), then one more update mid-episode
    assert a.step == 1_200
    ck = load_checkpoint(tmp_path / "a" / "last.pt")
    assert ck["step"] == 1_000 and ck["update"] == 5
    expected = _params(a)
    a.close()

    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "last.pt").write_bytes((tmp_path / "a" / "last.pt").read_bytes())
    logs = []
    b = Trainer(cfg, tmp_path / "b", progress=False, tensorboard=False, log=logs.append)
    b.run(resume=True, max_updates=1)
    assert any("resumed from" in line and "step 1,000" in line for line in logs), logs
    assert b.step == 1_200 and b.update == 6
    torch.testing.assert_close(_params(b), expected, rtol=0, atol=0)
    b.close()


def test_resume_with_failure_priority_draws_the_same_scenes(tmp_path):
    """[run] pool_priority's weights travel in the checkpoint: a run resumed at an episode's end draws the
    next episode's scenes, and trains on them, as the run that went on."""
    cfg = _cfg(total_steps=4_000, num_envs=4, scene_pool=8, pool_refresh=0.0, checkpoint_every_steps=2_000,
               pool_priority=1.0)
    cfg = dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, epochs=1))  # exactness needs no more
    a = Trainer(cfg, tmp_path / "a", progress=False, tensorboard=False, log=lambda s: None)
    a.run(max_updates=16)  # a checkpoint at 2000 (episode 2's end), then on past the draw at 3000
    assert a.env.scenes.failure, "the flights should have reported failures"
    expected, seeds = _params(a), a.env.scene_seeds.copy()
    a.close()
    (tmp_path / "b").mkdir()
    ck = load_checkpoint(tmp_path / "a" / "last.pt")
    assert ck["step"] == 2_000
    (tmp_path / "b" / "last.pt").write_bytes((tmp_path / "a" / "last.pt").read_bytes())
    b = Trainer(cfg, tmp_path / "b", progress=False, tensorboard=False, log=lambda s: None)
    b.run(resume=True, max_updates=6)
    np.testing.assert_array_equal(b.env.scene_seeds, seeds)
    torch.testing.assert_close(_params(b), expected, rtol=0, atol=0)
    b.close()


def test_resume_takes_the_learning_rate_from_the_runs_config_not_the_saved_optimiser(tmp_path):
    """A run resumed with another [ppo] lr (e.g. to fine-tune what a run distilled) trains at that rate:
    the optimiser's saved state keeps its moments, not its rate (it once silently kept 3e-4)."""
    cfg = _cfg(total_steps=1_000, num_envs=4, scene_pool=8)
    a = Trainer(cfg, tmp_path, progress=False, tensorboard=False, log=lambda s: None)
    a.run()
    a.close()
    slow = dataclasses.replace(cfg, total_steps=2_000, ppo=dataclasses.replace(cfg.ppo, lr=5e-6))
    logs = []
    b = Trainer(slow, tmp_path, progress=False, tensorboard=False, log=logs.append)
    b.run(resume=True, max_updates=1)
    assert [g["lr"] for g in b.optimizer.param_groups] == [5e-6]
    assert any("lr 5e-06 from the run's config" in line for line in logs), logs
    b.close()


def test_lr_anneal_falls_linearly_to_zero_from_its_step_and_a_resume_continues_it(tmp_path):
    """ppo.lr_anneal_from = 400 in a 2,000-step run of 200-step updates: lr until step 400, then
    lr * (2000 - step) / 1600 at each update's start. The rate is a function of the step, so a run stopped at
    step 1,000 and resumed trains at the same rates; each logged round (5 updates) carries their mean."""
    cfg = _cfg(total_steps=2_000, num_envs=4, scene_pool=8, checkpoint_every_steps=1_000)
    cfg = dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, lr=1e-3, lr_anneal_from=400, epochs=1))
    seen = []
    logs = []
    for resume, updates in ((False, 5), (True, None)):
        t = Trainer(cfg, tmp_path, progress=False, tensorboard=False, log=logs.append)
        learn = t.learn
        t.learn = lambda ro, t=t, learn=learn: (seen.append(t.optimizer.param_groups[0]["lr"]), learn(ro))[1]
        t.run(resume=resume, max_updates=updates)
        t.close()
    expected = [1e-3 if s <= 400 else 1e-3 * (2000 - s) / 1600 for s in range(0, 2000, 200)]
    assert seen == pytest.approx(expected)
    assert any("lr 0.000625 at step 1,000, on the run's schedule" in line for line in logs), logs
    rows = [r.split(",") for r in (tmp_path / "progress.csv").read_text().splitlines()]
    lr = rows[0].index("lr")
    assert [float(r[lr]) for r in rows[1:]] == pytest.approx([np.mean(expected[:5]), np.mean(expected[5:])])


@pytest.mark.parametrize("start", [2_000, -1, 1.5, True])
def test_lr_anneal_from_outside_the_run_is_a_config_error(start):
    from flightgnn.config import ConfigError

    with pytest.raises(ConfigError, match="lr_anneal_from"):
        _cfg(total_steps=2_000, ppo_lr_anneal_from=start)


def test_curriculum_advances_on_budget_and_transfers_parameters(tmp_path):
    stages = stages_from_budgets([parse_steps("1k")])  # easy 1000 steps, medium 0 -> the rest on hard
    assert [s.scenario for s in stages] == ["easy", "medium", "hard"]
    cfg = dataclasses.replace(_cfg(total_steps=2_000, num_envs=4, scene_pool=4), stages=stages[:2],
                              scenario_overrides={"num_uavs": 2, "num_obstacles": 3})
    logs = []
    t = Trainer(cfg, tmp_path, progress=False, tensorboard=False, log=logs.append)
    t.run(max_updates=5)
    stage0 = load_checkpoint(tmp_path / "stage0_easy.pt")
    assert stage0["step"] == 1_000 and t.stage_idx == 1 and t.cfg.stages[t.stage_idx].scenario == "medium"
    torch.testing.assert_close(stage0["actor"]["log_std"], t.actor.log_std.detach())  # same network goes on
    assert any("stage 0 (easy) done" in line for line in logs)
    t.close()


def test_resume_across_a_stage_change_reproduces_the_run(tmp_path):
    """The stage changes before the round's checkpoint, so a run stopped there resumes in the new stage;
    a checkpoint from a stage's last round saved before the change (e.g. a run that ended there) changes
    it at once on resume; and a checkpoint from a stage this curriculum lacks is refused."""
    cfg = _cfg(total_steps=2_000, num_envs=4, scene_pool=4, checkpoint_every_steps=1_000)
    cfg = dataclasses.replace(cfg, stages=(Stage("easy", steps=1_000), Stage("medium")),
                              scenario_overrides={"num_uavs": 2, "num_obstacles": 3},
                              ppo=dataclasses.replace(cfg.ppo, epochs=1))  # exactness needs no more
    a = Trainer(cfg, tmp_path / "a", progress=False, tensorboard=False, log=lambda s: None)
    a.run()
    assert a.step == 2_000 and a.stage_idx == 1
    expected = _params(a)
    a.close()

    b = Trainer(cfg, tmp_path / "b", progress=False, tensorboard=False, log=lambda s: None)
    b.run(max_updates=5)  # stopped at step 1000, right after the stage changed
    assert load_checkpoint(tmp_path / "b" / "last.pt")["stage"]["index"] == 1
    b.close()
    logs = []
    c = Trainer(cfg, tmp_path / "b", progress=False, tensorboard=False, log=logs.append)
    c.run(resume=True)
    assert any("resumed from" in s and "stage 1 (medium)" in s for s in logs), logs
    torch.testing.assert_close(_params(c), expected, rtol=0, atol=0)
    c.close()

    one = dataclasses.replace(cfg, total_steps=1_000)  # a run that ended with its stage: final.pt still in stage 0
    d = Trainer(one, tmp_path / "d", progress=False, tensorboard=False, log=lambda s: None)
    d.run()
    assert load_checkpoint(tmp_path / "d" / "last.pt")["stage"]["index"] == 0 and not (tmp_path / "d" / "stage0_easy.pt").exists()
    d.close()
    logs = []
    e = Trainer(cfg, tmp_path / "d", progress=False, tensorboard=False, log=logs.append)
    e.run(resume=True)  # extended: the stage changes before anything is trained
    assert [s.split(":")[0] for s in logs if "done -> stage 1" in s] == ["step 1,000"], logs
    torch.testing.assert_close(_params(e), expected, rtol=0, atol=0)
    e.close()

    hard = dataclasses.replace(cfg, stages=(Stage("hard"),))
    with pytest.raises(CheckpointError, match=r"saved in stage 1 \(medium\)"):
        Trainer(hard, tmp_path / "x", progress=False, tensorboard=False, log=lambda s: None).restore(tmp_path / "a" / "last.pt")


def test_corrupt_truncated_and_foreign_checkpoints_give_checkpoint_error(tmp_path):
    good = tmp_path / "good.pt"
    from flightgnn.nets import ModelConfig, build_actor

    cfg = ModelConfig()
    save_checkpoint(good, {"algo": cfg.algo, "model": cfg.to_dict(), "actor": build_actor(cfg).state_dict(), "step": 7})
    actor, meta = load_actor(good)
    assert meta["step"] == 7 and meta["algo"] == "ec-informappo"
    data = good.read_bytes()

    cases = {
        "truncated.pt": data[: len(data) // 2],
        "corrupt.pt": data[:100] + bytes(200) + data[300:],
        "empty.pt": b"",
        "text.pt": b"not a checkpoint at all\n",
    }
    for name, blob in cases.items():
        (tmp_path / name).write_bytes(blob)
        with pytest.raises(CheckpointError):
            load_actor(tmp_path / name)
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "missing.pt")
    torch.save({"weights": torch.zeros(3)}, tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match="not a flightgnn checkpoint"):
        load_checkpoint(tmp_path / "foreign.pt")
    assert issubclass(CheckpointError, ValueError)
    # a model-only checkpoint cannot be resumed from
    with pytest.raises(CheckpointError, match="not a training checkpoint"):
        (tmp_path / "run").mkdir()
        (tmp_path / "run" / "last.pt").write_bytes(data)
        Trainer(_cfg(), tmp_path / "run", progress=False, tensorboard=False).restore(tmp_path / "run" / "last.pt")


def test_resume_from_a_checkpoint_with_an_unknown_model_field_says_so(tmp_path):
    cfg = _cfg(total_steps=1_000, num_envs=4, scene_pool=8)
    t = Trainer(cfg, tmp_path, progress=False, tensorboard=False, log=lambda s: None)
    try:
        t.run(max_updates=0)
    finally:
        t.close()
    ck = load_checkpoint(tmp_path / "last.pt")
    ck["model"]["future_knob"] = 3
    save_checkpoint(tmp_path / "last.pt", ck)
    t = Trainer(cfg, tmp_path, progress=False, tensorboard=False, log=lambda s: None)
    with pytest.raises(CheckpointError, match="future_knob.*not one this version builds"):
        t.restore(tmp_path / "last.pt")


def test_total_steps_that_is_not_a_whole_round_still_ends_on_final(tmp_path):
    """4 scenes x 50 steps per update, 250-step episodes: a round is 5 updates (1,000 steps). 1,100 steps
    run on to the end of the second round and write final.pt there, saying so."""
    cfg = _cfg(total_steps=1_100, num_envs=4, scene_pool=8, checkpoint_every_steps=10**9)
    logs = []
    trainer = Trainer(cfg, tmp_path, progress=False, tensorboard=False, log=logs.append)
    try:
        trainer.run()
    finally:
        trainer.close()
    assert trainer.step == 2_000
    assert load_checkpoint(tmp_path / "final.pt")["step"] == 2_000
    assert any("ran on past --total-steps 1,100 to step 2,000" in line for line in logs), logs


@pytest.mark.parametrize("target_kl, adam_steps", [(None, 5 * 4), (1e-12, 4)])
def test_target_kl_stops_the_epochs_of_an_update(tmp_path, target_kl, adam_steps):
    """ppo.target_kl: once an epoch's mean approx KL exceeds it, the update's remaining epochs are skipped
    (5 epochs x 4 minibatches = 20 Adam steps without it; a KL bound of ~0 stops after the first epoch)."""
    cfg = _cfg(total_steps=200, num_envs=4, scene_pool=8)
    cfg = dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, epochs=5, minibatches=4, target_kl=target_kl))
    t = Trainer(cfg, tmp_path, progress=False, tensorboard=False, log=lambda s: None)
    t._open_env(0)
    t.learn(t.collect())
    assert {int(s["step"]) for s in t.optimizer.state.values()} == {adam_steps}
    t.close()


def test_correlated_exploration_noise_is_unit_normal_with_the_asked_autocorrelation(tmp_path):
    """noise_correlation rho: per UAV and axis an AR(1) process with N(0, 1) marginals (so the action's
    log-prob under the policy's Gaussian stays valid), lag-1 autocorrelation rho, fresh at an episode start."""
    cfg = _cfg(total_steps=200, num_envs=4, scene_pool=4, ppo_noise_correlation=0.9)
    trainer = Trainer(cfg, tmp_path, progress=False, tensorboard=False, log=lambda s: None)
    shape, keep = torch.Size((200, 1, 3)), torch.ones(200, 1, 1)
    z = torch.stack([trainer._exploration_noise(shape, keep) for _ in range(400)])  # [t, 200, 1, 3]
    z = z[50:]  # past the first draw
    assert abs(float(z.mean())) < 0.05 and abs(float(z.std()) - 1.0) < 0.05
    lag1 = float((z[1:] * z[:-1]).mean() / (z * z).mean())
    assert abs(lag1 - 0.9) < 0.03
    prev = trainer.noise.clone()
    fresh = trainer._exploration_noise(shape, torch.zeros(200, 1, 1))
    assert abs(float((fresh * prev).mean())) < 0.1  # an episode start forgets the last episode's noise
    white = Trainer(_cfg(total_steps=200, num_envs=4, scene_pool=4), tmp_path / "w", progress=False,
                    tensorboard=False, log=lambda s: None)
    w = torch.stack([white._exploration_noise(shape, keep) for _ in range(100)])
    assert abs(float((w[1:] * w[:-1]).mean())) < 0.03 and white.noise is None
    trainer.close(), white.close()


def test_a_correlated_share_mixes_white_and_ar1_noise_and_keeps_unit_variance(tmp_path):
    """noise_correlated_share s: sqrt(s) AR(1) + sqrt(1 - s) white, so N(0, 1) marginals and lag-1
    autocorrelation s * rho (the white part forgets at once)."""
    cfg = _cfg(total_steps=200, num_envs=4, scene_pool=4, ppo_noise_correlation=0.95, ppo_noise_correlated_share=0.3)
    trainer = Trainer(cfg, tmp_path, progress=False, tensorboard=False, log=lambda s: None)
    shape, keep = torch.Size((400, 1, 3)), torch.ones(400, 1, 1)
    z = torch.stack([trainer._exploration_noise(shape, keep) for _ in range(300)])[50:]
    assert abs(float(z.mean())) < 0.05 and abs(float(z.std()) - 1.0) < 0.05
    lag1 = float((z[1:] * z[:-1]).mean() / (z * z).mean())
    assert abs(lag1 - 0.3 * 0.95) < 0.03
    trainer.close()
    from flightgnn.config import ConfigError

    with pytest.raises(ConfigError, match="noise_correlated_share"):
        _cfg(ppo_noise_correlated_share=1.5)


def test_gsde_noise_has_the_std_its_log_prob_uses_and_holds_its_matrices_between_draws(tmp_path):
    """[model] sde: action - mean = z(s) @ (sigma * W); standardised by the state's std it is unit normal (so
    PPO's ratio is the policy's); W stays for sde_sample_every steps and is redrawn where an episode starts."""
    from flightgnn import mappo

    model = {"hidden": 32, "heads": 4, "entity_mlp": 32, "head_ego": True, "sde": True}
    cfg = _cfg(total_steps=200, num_envs=8, scene_pool=8, ppo_sde_sample_every=10,
               scenario_overrides={"num_uavs": 2}, model=model)
    trainer = Trainer(cfg, tmp_path, progress=False, tensorboard=False, log=lambda s: None)
    trainer._open_env(0)
    ro = trainer.collect()
    o = [ro.obs[k] for k in ("ego", "nodes", "edges", "mask")]
    with torch.no_grad():
        mean, log_std = trainer.actor.dist(*o)
    torch.testing.assert_close(mappo.gaussian_log_prob(ro.actions, mean, log_std), ro.log_probs, atol=1e-4, rtol=1e-4)
    unit = (ro.actions - mean) * torch.exp(-log_std)
    assert abs(float(unit.std()) - 1.0) < 0.1
    z = trainer.actor.sde_dist(*o)[2]
    draw = trainer.sde_draw.clone()  # drawn at step 40 of the 50, kept since
    sigma = trainer.actor.log_std.exp()
    for t in range(40, 50):
        noise = torch.einsum("bnj,bnjk->bnk", z[t], sigma * draw)
        torch.testing.assert_close(ro.actions[t] - mean[t], noise, atol=1e-5, rtol=1e-5)
    with torch.no_grad():
        trainer.sde_steps = 1  # not a redraw step: only the slots whose episode starts get fresh matrices
        trainer._sde_noise(z[0], torch.tensor([0.0] + [1.0] * 7)[:, None, None])
    assert not torch.equal(trainer.sde_draw[0], draw[0]) and torch.equal(trainer.sde_draw[1:], draw[1:])
    trainer.close()
    with pytest.raises(ValueError, match="sde"):
        from flightgnn.nets import ModelConfig

        ModelConfig(sde=True, memory=16)


def test_a_feed_forward_velocity_actor_explores_in_command_space_and_the_law_flies_the_sample(tmp_path):
    """[model] velocity_gain on the feed-forward EC actor: PPO's Gaussian is over the velocity command (the
    stored sample's log-prob is under dist()), the environment gets the tracking law of that sample, and the
    deterministic policy (evaluation, export) flies the law of the mean."""
    from flightgnn import mappo

    model = {"hidden": 32, "heads": 4, "entity_mlp": 32, "head_ego": True, "velocity_gain": 8 / 3,
             "log_std_init": -1.6}
    cfg = _cfg(total_steps=100, num_envs=4, scene_pool=4, scenario_overrides={"num_uavs": 2}, model=model)
    trainer = Trainer(cfg, tmp_path, progress=False, tensorboard=False, log=lambda s: None)
    trainer._open_env(0)
    sent, step = [], trainer._env_step
    trainer._env_step = lambda a: (sent.append(a.copy()), step(a))[1]
    ro = trainer.collect()
    actor = trainer.actor
    o = [ro.obs[k] for k in ("ego", "nodes", "edges", "mask")]
    with torch.no_grad():
        mean, log_std = actor.dist(*o)
        law = (ro.actions + actor.velocity_gain * (ro.actions * actor.vel_scale - o[0][..., 3:6])).clamp(-1, 1)
    torch.testing.assert_close(mappo.gaussian_log_prob(ro.actions, mean, log_std), ro.log_probs, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(torch.from_numpy(np.stack(sent)), law, atol=1e-6, rtol=0)
    assert not torch.allclose(law, ro.actions.clamp(-1, 1), atol=1e-2)  # the law, not the raw command
    policy = TorchPolicy(actor, {})
    with torch.no_grad():
        flown = policy({k: v[0].numpy() for k, v in ro.obs.items()})
        want = actor.action_of(mean[0], o[0][0]).clamp(-1, 1)
    np.testing.assert_allclose(flown, want.numpy(), atol=1e-6)
    trainer.close()
    from flightgnn.nets import ModelConfig

    with pytest.raises(ValueError, match="velocity_gain"):
        ModelConfig(algo="rmappo", velocity_gain=1.0)  # RMAPPO's flat actor has no tracking law
    from flightgnn.config import ConfigError
    from flightgnn.warm_start import WarmStartConfig

    with pytest.raises(ConfigError, match="velocity_gain"):  # the law must see every step's velocity
        _cfg(model=model, action_repeat=5, rollout_steps=50)
    with pytest.raises(ConfigError, match="velocity_gain"):  # warm start clones accelerations, not commands
        _cfg(model=model, warm_start=WarmStartConfig())


def test_action_repeat_holds_a_decision_for_k_steps_with_the_discounted_reward_and_counts_every_step(tmp_path):
    import numpy as np

    from flightgnn.config import ConfigError
    from flightgnn.env import BatchedEnv

    cfg = _cfg(total_steps=500, num_envs=2, scene_pool=4, rollout_steps=10, action_repeat=5,
               scenario_overrides={"num_uavs": 2, "num_obstacles": 5})
    trainer = Trainer(cfg, tmp_path, progress=False, tensorboard=False, log=lambda s: None)
    trainer._open_env(0)
    twin = BatchedEnv("easy", num_envs=2, nthread=1, scene_pool=4, pool_refresh=cfg.pool_refresh, num_uavs=2,
                      num_obstacles=5)
    twin.reset(seed=trainer._stage_seed(0))
    action = np.tile(np.array([0.8, -0.3, 0.2]), (2, 2, 1))
    _, reward, done, info = trainer._env_step(action)
    expected, events = 0.0, 0
    for i in range(5):
        _, r, _, tinfo = twin.step(action)
        expected, events = expected + 0.99 ** i * r, events + tinfo.collision_events
    np.testing.assert_allclose(reward, expected, rtol=1e-6)
    np.testing.assert_array_equal(info.collision_events, events)
    np.testing.assert_allclose(trainer.env.pos, twin.pos)
    assert trainer.env.t[0] == 5 and not done.any()
    twin.close(), trainer.close()
    assert cfg.steps_per_update == 2 * 10 * 5
    with pytest.raises(ConfigError, match="must divide"):
        Trainer(_cfg(rollout_steps=50, action_repeat=3), tmp_path / "x", progress=False, tensorboard=False)
    with pytest.raises(ConfigError, match="action_repeat"):
        _cfg(action_repeat=0)


@pytest.mark.parametrize("rho", [-0.1, 1.0])
def test_noise_correlation_outside_0_1_is_a_config_error(rho):
    from flightgnn.config import ConfigError

    with pytest.raises(ConfigError, match="noise_correlation"):
        _cfg(ppo_noise_correlation=rho)


def test_collision_terminal_cuts_a_uavs_return_at_its_crash_and_nothing_else(tmp_path):
    """[ppo] collision_terminal: the same rollout, but a UAV's collision event ends its return there (the
    step's next value is 0 and no advantage flows back across it); other UAVs and steps are untouched."""
    kw = dict(total_steps=1000, num_envs=4, scene_pool=4, scenario_overrides={})
    rollouts = []
    for flag in (False, True):
        cfg = load_train_config("ec-informappo", (Stage("hard"),), rollout_steps=250, checkpoint_every_steps=10**9,
                                seed=3, pool_refresh=0.0, ppo_collision_terminal=flag, **kw)
        t = Trainer(cfg, tmp_path / str(flag), progress=False, tensorboard=False, log=lambda s: None)
        t._open_env(0)
        rollouts.append(t.collect())
        t.close()
    plain, cut = rollouts
    assert torch.equal(plain.actions, cut.actions) and torch.equal(plain.rewards, cut.rewards)
    assert plain.ends.shape == (250, 4) and cut.ends.shape == (250, 4, 5)
    crashed = cut.ends & ~plain.ends[..., None]
    assert crashed.sum() >= 3, "the hard scenes under exploration noise should see some crashes"
    assert (plain.rewards[crashed] <= -100 + 20).all()  # each cut step carries a collision's -100
    assert torch.all(cut.next_values[crashed] == 0)
    assert torch.equal(cut.next_values[~crashed], plain.next_values[~crashed])


def test_value_split_gives_each_reward_group_its_own_value_head_and_normaliser(tmp_path):
    """[ppo] value_split = ["collision"]: the same flights, their reward split into the weighted collision
    term and the rest (summing to the reward), a critic head and a ValueNorm statistic per group, and one
    PPO update on the groups' summed advantages."""
    import math

    from flightgnn.config import ConfigError

    kw = dict(total_steps=1000, num_envs=4, scene_pool=4, scenario_overrides={})
    rollouts, trainers = [], []
    for split in ((), ("collision",)):
        cfg = load_train_config("ec-informappo", (Stage("hard"),), rollout_steps=250, checkpoint_every_steps=10**9,
                                seed=3, pool_refresh=0.0, ppo_value_split=split, **kw)
        t = Trainer(cfg, tmp_path / str(len(split)), progress=False, tensorboard=False, log=lambda s: None)
        t._open_env(0)
        rollouts.append(t.collect())
        trainers.append(t)
    plain, split = rollouts
    assert torch.equal(plain.actions, split.actions)  # same actor, same noise: the same flights
    assert split.rewards.shape == plain.rewards.shape + (2,) and split.values.shape == plain.values.shape + (2,)
    torch.testing.assert_close(split.rewards.sum(-1), plain.rewards)
    collision = split.rewards[..., 0]
    assert (collision <= -100).sum() >= 3, "the hard scenes under exploration noise should see some crashes"
    assert torch.all((collision == 0) | (collision % 100 == 0))  # -100 per collision event, nothing else
    from flightgnn import mappo

    diag = trainers[1].learn(split)
    assert all(math.isfinite(v) for v in diag.values())
    stats = trainers[1].value_norm.mean / trainers[1].value_norm.debias  # after one update: each group's mean return
    means = [mappo.gae(split.rewards[..., g], split.values[..., g], split.next_values[..., g], split.ends, 0.99,
                       0.95)[1].mean() for g in range(2)]
    torch.testing.assert_close(stats, torch.stack(means), rtol=1e-4, atol=1e-4)
    assert stats[0] < 0  # the collision group's returns
    for t in trainers:
        t.close()
    with pytest.raises(ConfigError, match="value_split"):
        _cfg(ppo_value_split=("crash",))
    with pytest.raises(ConfigError, match="value_split"):
        load_train_config("rmappo", (Stage("easy"),), ppo_value_split=("collision",))


def test_step_counts_read_decimal_multiples_exactly_and_refuse_what_is_not_a_count():
    """'4.1M' is 4,100,000 (as a float it is 4,099,999.999..., which used to be refused)."""
    from flightgnn.config import ConfigError

    assert [parse_steps(t) for t in ("4.1M", "3.5M", "500k", "12_000", 7)] == [4_100_000, 3_500_000, 500_000, 12_000, 7]
    for bad in ("1.5", "-1k", "nan", "inf", "x", "3Q"):
        with pytest.raises(ConfigError):
            parse_steps(bad)


def _trainer_from_last(cfg, run, folder):
    """A trainer in a fresh folder holding a copy of `run`'s last checkpoint, to resume from it."""
    folder.mkdir()
    (folder / "last.pt").write_bytes((run / "last.pt").read_bytes())
    return Trainer(cfg, folder, progress=False, tensorboard=False, log=lambda s: None)


def test_q_gradient_fits_q_and_moves_the_actor_through_dq_da_only(tmp_path):
    """ppo.q_gradient: Q's fit loss reaches Q's weights only, the climb term the actor's only; Q resumes exactly."""
    cfg = _cfg(total_steps=2_000, num_envs=4, scene_pool=8, checkpoint_every_steps=1_000, ppo_q_gradient=0.5,
               model={"entity_mlp": 32, "head_ego": True})
    t = Trainer(cfg, tmp_path / "a", progress=False, tensorboard=False, log=lambda s: None)
    try:
        t._open_env(0)
        obs = {k: v[None] for k, v in t.obs.items()}  # one step of the 4 scenes as a batch
        mean, _ = t.actor.dist(*[obs[k] for k in ("ego", "nodes", "edges", "mask")])
        actions = mean.detach() + 0.3
        fit, climb = t._q_terms(obs, actions, mean, torch.ones(mean.shape[:-1]), warming=False)
        fit.backward(retain_graph=True)
        assert all(p.grad is None for p in t.actor.parameters())
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in t.q.parameters())
        t.q.zero_grad(set_to_none=True)
        climb.backward()
        assert all(p.grad is None for p in t.q.parameters())
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in t.actor.parameters())
        assert t._q_terms(obs, actions, mean, torch.ones(mean.shape[:-1]), warming=True)[1] == 0
        t.actor.zero_grad(set_to_none=True)
        initial = torch.cat([p.detach().flatten() for p in t.q.parameters()])
        t.run(max_updates=6)
        expected = torch.cat([p.detach().flatten() for p in t.q.parameters()])
        assert not torch.equal(initial, expected)  # Q's optimiser stepped
    finally:
        t.close()
    b = _trainer_from_last(cfg, tmp_path / "a", tmp_path / "b")
    try:
        b.run(resume=True, max_updates=1)
        torch.testing.assert_close(torch.cat([p.detach().flatten() for p in b.q.parameters()]), expected,
                                   rtol=0, atol=0)
    finally:
        b.close()


def test_q_gradient_is_refused_where_it_does_not_apply():
    from flightgnn.config import ConfigError

    for bad in (-1.0, float("inf"), float("nan")):
        with pytest.raises(ConfigError, match="q_gradient must be a finite number >= 0"):
            _cfg(ppo_q_gradient=bad)
    for bad in (-1, True, 2.0):
        with pytest.raises(ConfigError, match="q_steps must be an integer >= 0"):
            _cfg(ppo_q_gradient=0.5, ppo_q_steps=bad)
    with pytest.raises(ConfigError, match="feed-forward graph actors"):
        _cfg(ppo_q_gradient=0.5, model={"memory": 16})
    with pytest.raises(ConfigError, match="feed-forward graph actors"):
        load_train_config("rmappo", (Stage("easy"),), ppo_q_gradient=0.5)


@pytest.mark.parametrize("shared", [False, True])
def test_a_shared_encoder_is_trained_by_the_value_loss_and_resumes_shared(tmp_path, shared):
    """ppo.shared_encoder: the critic's encoder is the actor's, once in the optimiser; updates that train the
    critic alone (critic_warmup_updates) move the actor's encoder only when it is shared; a resumed run
    shares it again."""
    cfg = _cfg(total_steps=2_000, num_envs=4, scene_pool=8, checkpoint_every_steps=1_000,
               ppo_shared_encoder=shared, ppo_critic_warmup_updates=10, model={"entity_mlp": 32, "head_ego": True})
    t = Trainer(cfg, tmp_path / "a", progress=False, tensorboard=False, log=lambda s: None)
    try:
        assert (t.critic.encoder is t.actor.encoder) == shared
        params = t.optimizer.param_groups[0]["params"]
        assert len({id(p) for p in params}) == len(params)
        before = [p.detach().clone() for p in t.actor.encoder.parameters()]
        head = [p.detach().clone() for p in t.actor.head.parameters()]
        t.run(max_updates=6)
        moved = any(not torch.equal(a, p) for a, p in zip(before, t.actor.encoder.parameters()))
        assert moved == shared
        assert all(torch.equal(a, p) for a, p in zip(head, t.actor.head.parameters()))  # the policy loss waits
    finally:
        t.close()
    b = _trainer_from_last(cfg, tmp_path / "a", tmp_path / "b")
    try:
        b.run(resume=True, max_updates=1)
        assert (b.critic.encoder is b.actor.encoder) == shared
    finally:
        b.close()
    other = _trainer_from_last(dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, shared_encoder=not shared)),
                               tmp_path / "a", tmp_path / "c")
    with pytest.raises(CheckpointError, match="shared_encoder"):
        other.restore(tmp_path / "c" / "last.pt")
    with pytest.raises(Exception, match="shared_encoder"):
        load_train_config("rmappo", (Stage("easy"),), ppo_shared_encoder=True)


def test_the_danger_head_learns_on_the_actors_encoder_and_resumes_exactly(tmp_path):
    """ppo.aux_danger: a head on the actor's encoder is fitted to the danger to come, its loss is logged and
    falls, it moves the actor's encoder during the critic-only warm-up, and it resumes with the run."""
    scene = {"num_uavs": 1, "num_obstacles": 15}
    cfg = _cfg(total_steps=3_000, num_envs=4, scene_pool=8, checkpoint_every_steps=1_000, scenario_overrides=scene,
               ppo_aux_danger=1.0, ppo_critic_warmup_updates=100, model={"entity_mlp": 32, "head_ego": True})
    t = Trainer(cfg, tmp_path / "a", progress=False, tensorboard=False, log=lambda s: None)
    try:
        before = [p.detach().clone() for p in t.actor.encoder.parameters()]
        t.run(max_updates=10)
        assert any(not torch.equal(a, p) for a, p in zip(before, t.actor.encoder.parameters()))
        expected = {k: v.clone() for k, v in t.aux.state_dict().items()}
    finally:
        t.close()
    rows = (tmp_path / "a" / "progress.csv").read_text().splitlines()
    losses = [float(r.split(",")[-1]) for r in rows[1:]]
    assert rows[0].endswith("aux_danger") and losses[-1] < losses[0]
    b = _trainer_from_last(cfg, tmp_path / "a", tmp_path / "b")
    try:
        b.restore(tmp_path / "b" / "last.pt")
        assert b.step == 2_000  # the last checkpoint of the 10 updates (every 1,000 steps, on episode ends)
        for k, v in b.aux.state_dict().items():  # the checkpoint is the run's end: the head as it was trained
            torch.testing.assert_close(v, expected[k], rtol=0, atol=0)
    finally:
        b.close()
    with pytest.raises(Exception, match="aux_danger"):
        load_train_config("ec-informappo", (Stage("easy"),), ppo_aux_danger=1.0, ppo_collision_terminal=True)
