"""flightgnn.distill: the bounded buffer, DAgger labelling the learner's own states, a falling BC loss, and
`flightgnn train` with a [distill] table (steps counted, distilled.pt, final.pt)."""

from __future__ import annotations

import csv
import dataclasses

import numpy as np
import pytest
import torch

from flightgnn.config import PRESET_DIR, ConfigError
from flightgnn.distill import MEMORY_FEATURES, Buffer, DistillConfig, distill, fit_actor, fit_choice, fly_round, near_weights
from flightgnn.env import BatchedEnv
from flightgnn.nets import ModelConfig, build_actor
from flightgnn.reactive import ReactiveController
import flightgnn.train as train_mod
from flightgnn.checkpoint import load_checkpoint
from flightgnn.train import Stage, Trainer, load_train_config


class Hover(torch.nn.Module):
    """A 'student' whose mean is always 0: under it, a UAV never leaves its start."""

    def mean(self, ego, nodes, edges, mask):
        return torch.zeros(ego.shape[:-1] + (3,))

    forward = mean  # its action (a student flies forward(); fit_actor fits mean())


def test_buffer_keeps_the_newest_within_its_capacity():
    buf = Buffer(capacity=5)
    for start in (0, 3, 6):
        x = np.arange(start, start + 3, dtype=np.float32)
        buf.add({"ego": x[:, None]}, np.repeat(x[:, None], 3, 1), x)
    assert buf.size == 5
    assert sorted(buf.weights.tolist()) == [4, 5, 6, 7, 8]
    buf.add({"ego": np.arange(10, 18, dtype=np.float32)[:, None]}, np.zeros((8, 3), np.float32), np.arange(10, 18))
    assert sorted(buf.weights.tolist()) == [13, 14, 15, 16, 17]


def test_dagger_labels_the_learners_states_not_the_experts():
    """beta = 0: the student (hovering) flies, so every stored state is at rest at its start, while the
    teacher's labels on those states command flight to the target; beta = 1: the teacher flies."""
    cfg = DistillConfig(rounds=1)
    rng = np.random.default_rng(0)
    with BatchedEnv("easy", num_envs=2, nthread=1) as env:
        obs = env.reset(seed=0)
        (data, labels, weights), stats, returns, _, obs = fly_round(env, obs, Hover(), ReactiveController(), 0.0,
                                                                    cfg, rng, 0.99)
        assert np.abs(data["ego"][:, 3:]).max() == 0.0  # the learner's states: no velocity, ever
        assert np.abs(labels).max(axis=-1).mean() > 0.5  # the expert says: go
        assert stats is not None and stats.arrived.sum() == 0 and len(stats.returns) == 2
        assert labels.shape == (250 * 2 * 5, 3) and weights.shape == (250 * 2 * 5,) and returns.shape == (250, 2, 5)
        (data, labels, _), stats, _, _, _ = fly_round(env, obs, Hover(), ReactiveController(), 1.0, cfg, rng, 0.99)
        assert stats is None and np.abs(data["ego"][:, 3:]).max() > 1.0  # the teacher flew


def test_behaviour_cloning_loss_falls_on_a_fixed_batch():
    cfg = DistillConfig(rounds=1, epochs=1, minibatch=512, lr=2e-3)
    with BatchedEnv("hard", num_envs=2, nthread=1) as env:
        data, *_ = fly_round(env, env.reset(seed=0), Hover(), ReactiveController(), 1.0, cfg,
                             np.random.default_rng(0), 0.99)
    buf = Buffer(capacity=10_000)
    buf.add(*data)
    torch.manual_seed(0)
    actor = build_actor(ModelConfig(hidden=32, entity_mlp=32, head_ego=True))
    opt = torch.optim.Adam(actor.parameters(), lr=cfg.lr)
    gen = torch.Generator().manual_seed(0)
    losses = [fit_actor(actor, buf, cfg, opt, gen)[0] for _ in range(6)]
    assert losses[-1] < 0.7 * losses[0], losses


def test_distill_config_errors_name_the_field():
    with pytest.raises(ValueError, match="teacher"):
        DistillConfig(teacher="greedy")
    with pytest.raises(ValueError, match="beta"):
        DistillConfig(beta=(1.5,))


def test_the_teacher_takes_reactive_config_changes_and_bad_ones_are_named(tmp_path):
    """[distill] teacher_params: fields of the reactive teacher's ReactiveConfig, checked when the config
    is made (a preset with a typo fails before any flight), applied to the teacher that labels."""
    from flightgnn.controllers import get_controller

    assert get_controller("reactive", velocity_gain_1_s=4.0).cfg.velocity_gain_1_s == 4.0
    assert get_controller("reactive-arducopter", margin_m=0.2).cfg.velocity_gain_1_s == 0.6  # its own base
    with pytest.raises(ValueError, match="velocity_gain"):
        DistillConfig(teacher_params={"velocity_gain": 4.0})
    with pytest.raises(ValueError, match="takes no parameters"):
        DistillConfig(teacher="planner", teacher_params={"margin_m": 0.2})
    preset = tmp_path / "typo.toml"
    preset.write_text((PRESET_DIR / "train_distill.toml").read_text() + "\n[distill.teacher_params]\nvelocity_gain = 1\n")
    with pytest.raises(ConfigError, match=r"\[distill\].*velocity_gain"):
        load_train_config("ec-informappo", (Stage("easy"),), preset)
    preset.write_text((PRESET_DIR / "train_distill.toml").read_text() + "\n[distill.teacher_params]\nvelocity_gain_1_s = 4.0\n")
    assert load_train_config("ec-informappo", (Stage("easy"),), preset).distill.teacher_params == {"velocity_gain_1_s": 4.0}


def test_train_with_distill_counts_the_flights_and_ends_on_final(tmp_path):
    preset = PRESET_DIR / "train_distill.toml"
    cfg = load_train_config("ec-informappo", (Stage("easy"),), preset, total_steps=1_100, num_envs=4, scene_pool=8,
                            checkpoint_every_steps=10**9, threads=1)
    cfg = dataclasses.replace(cfg, distill=DistillConfig(rounds=2, buffer_size=3_000, epochs=1),
                              model={"hidden": 32, "heads": 4, "entity_mlp": 32, "head_ego": True})
    logs = []
    trainer = Trainer(cfg, tmp_path / "run", progress=False, tensorboard=False, log=logs.append)
    try:
        trainer.run()
    finally:
        trainer.close()
    # 2 rounds x 4 scenes x 250 steps = 2000 environment steps of distillation, already past 1,100: no PPO
    assert trainer.step == 2_000
    rows = list(csv.DictReader((tmp_path / "run" / "distill.csv").open()))
    assert [int(r["step"]) for r in rows] == [1_000, 2_000]
    assert int(rows[-1]["buffer"]) == 3_000  # bounded
    for name in ("distilled.pt", "last.pt", "final.pt"):
        assert (tmp_path / "run" / name).exists(), name
    assert any("the flights count in the budget" in line for line in logs)
    with pytest.raises(ConfigError, match="distill"):
        load_train_config("rmappo", (Stage("easy"),), preset)


def test_distillation_interrupted_after_a_round_resumes_at_the_next(tmp_path, monkeypatch):
    cfg = load_train_config("ec-informappo", (Stage("easy"),), PRESET_DIR / "train_distill.toml", total_steps=1_000,
                            num_envs=4, scene_pool=8, checkpoint_every_steps=10**9, threads=1)
    cfg = dataclasses.replace(cfg, distill=DistillConfig(rounds=2, buffer_size=3_000, epochs=1),
                              model={"hidden": 32, "heads": 4, "entity_mlp": 32, "head_ego": True})
    real = train_mod.distill

    def interrupted(*args, on_round, **kwargs):
        def once(*a):
            on_round(*a)
            raise KeyboardInterrupt  # the session ends right after round 0's checkpoint

        return real(*args, on_round=once, **kwargs)

    monkeypatch.setattr(train_mod, "distill", interrupted)
    first = Trainer(cfg, tmp_path, progress=False, tensorboard=False, log=lambda s: None)
    with pytest.raises(KeyboardInterrupt):
        first.run()
    first.close()
    ck = load_checkpoint(tmp_path / "last.pt")
    assert (ck["distill_round"], ck["step"]) == (1, 1_000)
    monkeypatch.setattr(train_mod, "distill", real)
    logs = []
    second = Trainer(cfg, tmp_path, progress=False, tensorboard=False, log=logs.append)
    try:
        second.run(resume=True)
    finally:
        second.close()
    assert any("rounds 1..1" in line for line in logs), logs
    assert second.step == 2_000 and (tmp_path / "final.pt").exists()
    rows = list(csv.DictReader((tmp_path / "distill.csv").open()))
    assert [int(r["round"]) for r in rows] == [0, 1]


def test_average_from_makes_the_policy_the_mean_of_the_students_weights_across_a_resume(tmp_path, monkeypatch):
    """[distill] average_from = 1 over rounds 0..2, the run interrupted after round 1: the final actor is the
    mean of the student's weights after rounds 1 and 2 (the average survives the resume in last.pt)."""
    import flightgnn.distill as distill_mod

    cfg = load_train_config("ec-informappo", (Stage("easy"),), PRESET_DIR / "train_distill.toml", total_steps=1_000,
                            num_envs=2, scene_pool=4, checkpoint_every_steps=10**9, threads=1)
    cfg = dataclasses.replace(cfg, distill=DistillConfig(rounds=3, buffer_size=2_000, epochs=1, average_from=1),
                              model={"hidden": 32, "heads": 4, "entity_mlp": 32, "head_ego": True})
    fitted, real_fit, real = [], distill_mod.fit_actor, train_mod.distill

    def recording_fit(actor, *a, **kw):
        out = real_fit(actor, *a, **kw)
        fitted.append({k: v.clone() for k, v in actor.state_dict().items()})
        return out

    def interrupted(*args, on_round, **kwargs):
        def after(r, *a):
            on_round(r, *a)
            if r == 1:
                raise KeyboardInterrupt  # the session ends right after round 1's checkpoint

        return real(*args, on_round=after, **kwargs)

    monkeypatch.setattr(distill_mod, "fit_actor", recording_fit)
    monkeypatch.setattr(train_mod, "distill", interrupted)
    first = Trainer(cfg, tmp_path, progress=False, tensorboard=False, log=lambda s: None)
    with pytest.raises(KeyboardInterrupt):
        first.run()
    first.close()
    assert load_checkpoint(tmp_path / "last.pt")["distill_average"]["count"] == 1
    monkeypatch.setattr(train_mod, "distill", real)
    second = Trainer(cfg, tmp_path, progress=False, tensorboard=False, log=lambda s: None)
    try:
        second.run(resume=True)
    finally:
        second.close()
    assert len(fitted) == 3
    final = second.actor.state_dict()
    for k in final:
        if k != "log_std":  # set for PPO after the last round
            torch.testing.assert_close(final[k], (fitted[1][k] + fitted[2][k]) / 2)
    assert not torch.equal(fitted[1]["head.2.weight"], fitted[2]["head.2.weight"])
    with pytest.raises(ValueError, match="average_from"):
        DistillConfig(rounds=3, average_from=3)
    # a resume that asks for a mean from a round the checkpoint's mean does not start at is refused
    more = dataclasses.replace(cfg, distill=dataclasses.replace(cfg.distill, rounds=5, average_from=0))
    third = Trainer(more, tmp_path, progress=False, tensorboard=False, log=lambda s: None)
    try:
        with pytest.raises(ConfigError, match="average_from"):
            third.run(resume=True)
    finally:
        third.close()


def test_a_recurrent_student_learns_from_whole_flights():
    """A GRU student: fly_round keeps one item per UAV-episode, in time order, the buffer is bounded in
    those, and the BPTT loss over whole episodes falls on a fixed batch (the teacher's flights)."""
    cfg = DistillConfig(rounds=1, epochs=1, minibatch=2 * 250, lr=2e-3, max_grad_norm=1.0)
    torch.manual_seed(0)
    actor = build_actor(ModelConfig(hidden=32, entity_mlp=32, head_ego=True, memory=16))
    with BatchedEnv("hard", num_envs=2, nthread=1) as env:
        (data, labels, weights), stats, *_ = fly_round(env, env.reset(seed=0), actor, ReactiveController(), 1.0,
                                                      cfg, np.random.default_rng(1), 0.99)
    assert data["nodes"].shape == (2 * 5, 250, 13, 14) and labels.shape == (10, 250, 3) and weights.shape == (10, 250)
    assert np.abs(data["ego"][:, 0, 3:]).max() == 0.0 and np.abs(data["ego"][:, :, 3:]).max() > 0.5  # t = 0 at rest
    buf = Buffer(capacity=8)
    buf.add(data, labels, weights)
    assert buf.size == 8 and buf.labels.shape == (8, 250, 3)
    gen = torch.Generator().manual_seed(0)
    opt = torch.optim.Adam(actor.parameters(), lr=cfg.lr)
    losses = [fit_actor(actor, buf, cfg, opt, gen)[0] for _ in range(8)]
    assert losses[-1] < 0.7 * losses[0], losses


def _gru_run(tmp_path, warmup: int) -> tuple[dict, dict, dict]:
    """One DAgger round into a small GRU student on 2 scenes, then 5 PPO updates (one episode): the
    actor and critic after distillation and at the end."""
    cfg = load_train_config("ec-informappo", (Stage("hard"),), PRESET_DIR / "train_distill_gru.toml",
                            num_envs=2, total_steps=2 * 2 * 250, scene_pool=4, threads=1)
    cfg = dataclasses.replace(cfg, distill=dataclasses.replace(cfg.distill, rounds=1, init_from=None, buffer_size=500),
                              ppo=dataclasses.replace(cfg.ppo, critic_warmup_updates=warmup),
                              model={"hidden": 32, "heads": 4, "entity_mlp": 32, "head_ego": True, "memory": 16})
    trainer = Trainer(cfg, tmp_path, progress=False, tensorboard=False, log=lambda s: None)
    seen = {}
    real = trainer._distill

    def distill_then_copy(*a, **k):
        real(*a, **k)
        seen["actor"] = {k: v.clone() for k, v in trainer.actor.state_dict().items()}
        seen["critic"] = {k: v.clone() for k, v in trainer.critic.state_dict().items()}

    trainer._distill = distill_then_copy
    try:
        trainer.run()
    finally:
        trainer.close()
    assert (tmp_path / "final.pt").exists() and trainer.update == 5
    return seen, trainer.actor.state_dict(), trainer.critic.state_dict()


def _changed(before: dict, after: dict) -> bool:
    return any(not torch.equal(before[k], after[k]) for k in before)


def test_a_student_with_memory_fine_tunes_with_ppo_after_a_critic_warm_up(tmp_path):
    """A GRU graph actor is rolled out with its state carried (reset at episode starts) and updated by PPO
    through its rollout sequences; critic_warmup_updates holds the actor still while the critic learns."""
    seen, actor, critic = _gru_run(tmp_path / "a", warmup=0)
    assert _changed(seen["actor"], actor) and _changed(seen["critic"], critic)
    seen, actor, critic = _gru_run(tmp_path / "b", warmup=100)
    assert not _changed(seen["actor"], actor) and _changed(seen["critic"], critic)
    rows = list(csv.DictReader((tmp_path / "b" / "progress.csv").open()))
    assert rows and all(np.isfinite(float(r["value_loss"])) for r in rows)


def test_a_student_with_memory_starts_as_the_feed_forward_actor_it_is_initialised_from(tmp_path):
    """init_from: the GRU student acts exactly as the loaded feed-forward actor, whatever its state (the head's
    weights on the GRU output start at zero), and returns that checkpoint's steps; another encoder is refused."""
    from flightgnn.checkpoint import CheckpointError, save_checkpoint
    from flightgnn.distill import init_student

    torch.manual_seed(0)
    ff_cfg = ModelConfig(hidden=32, entity_mlp=32, head_ego=True)
    ff = build_actor(ff_cfg)
    torch.nn.init.normal_(ff.head[2].weight, std=1.0)
    path = save_checkpoint(tmp_path / "ff.pt", {"algo": "ec-informappo", "model": ff_cfg.to_dict(),
                                                "actor": ff.state_dict(), "step": 777})
    student_cfg = ModelConfig(hidden=32, entity_mlp=32, head_ego=True, memory=16, log_std_init=-1.0)
    student = build_actor(student_cfg)
    assert init_student(student, student_cfg, path) == 777
    b, n, k = 3, 5, 13
    obs = (torch.randn(b, n, 6), torch.randn(b, n, k, 14), torch.randn(b, n, k, 7), torch.rand(b, n, k) < 0.6)
    with torch.no_grad():
        want = ff.mean(*obs)
        assert want.abs().max() > 0.3
        for h in (student.initial_state(b, n), torch.randn(b, n, 16)):
            torch.testing.assert_close(student.step(*obs, h)[0], want, atol=1e-6, rtol=0)
    # another encoder, or one whose head input has the same width for another reason (no ego beside the
    # aggregate, but a GRU as wide as the ego embedding): refused, not copied into the wrong places
    for other in (ModelConfig(hidden=32, entity_mlp=16, head_ego=True, memory=16),
                  ModelConfig(hidden=32, entity_mlp=32, head_ego=False, memory=32),
                  ModelConfig(algo="informappo", hidden=32, entity_mlp=32, head_ego=True, memory=16)):
        with pytest.raises(CheckpointError, match="is not this student's"):
            init_student(build_actor(other), other, path)


def test_a_student_with_progress_memory_starts_as_the_gru_actor_it_is_initialised_from(tmp_path):
    """init_from a GRU actor into the same actor with progress_steps, the stall clock and/or the escape head
    (or an escape head into one that also reads the extents or the GRU): the weights on their inputs start at
    zero, so over a flight the student acts exactly as the loaded actor."""
    from flightgnn.checkpoint import CheckpointError, save_checkpoint
    from flightgnn.distill import init_student

    t, b, n, k = 12, 3, 5, 13
    torch.manual_seed(1)
    obs = (torch.randn(t, b, n, 6), torch.randn(t, b, n, k, 14), torch.randn(t, b, n, k, 7), torch.rand(t, b, n, k) < 0.6)
    gru_cfg = ModelConfig(hidden=32, entity_mlp=32, head_ego=True, memory=16)
    for source_cfg, extra in ((gru_cfg, {"progress_steps": 10}), (gru_cfg, {"stall_clock": True}),
                              (gru_cfg, {"progress_steps": 10, "stall_clock": True}),
                              (dataclasses.replace(gru_cfg, velocity_gain=8 / 3), {"stall_clock": True, "escape_head": True}),
                              (dataclasses.replace(gru_cfg, velocity_gain=8 / 3, stall_clock=True, escape_head=True),
                               {"escape_extents": True}),
                              (dataclasses.replace(gru_cfg, velocity_gain=8 / 3, stall_clock=True, escape_head=True),
                               {"escape_memory": True}),
                              (dataclasses.replace(gru_cfg, velocity_gain=8 / 3, stall_clock=True, escape_head=True,
                                                   escape_extents=True), {"escape_memory": True})):
        torch.manual_seed(0)
        gru = build_actor(source_cfg)
        torch.nn.init.normal_(gru.head[2].weight, std=1.0)
        path = save_checkpoint(tmp_path / "gru.pt", {"algo": "ec-informappo", "model": source_cfg.to_dict(),
                                                     "actor": gru.state_dict(), "step": 555})
        student_cfg = dataclasses.replace(source_cfg, **extra)
        student = build_actor(student_cfg)
        assert init_student(student, student_cfg, path) == 555
        with torch.no_grad():
            want = gru.unroll(*obs)
            assert want.abs().max() > 0.3
            torch.testing.assert_close(student.unroll(*obs), want, atol=1e-5, rtol=0)  # step by step: 1e-5
            if source_cfg.escape_head:  # the head itself: the same scores whatever the new inputs are
                ego, nodes, _, mask = (x[0] for x in obs)
                recall = torch.randn(b, n, 16) if student_cfg.escape_memory else None
                torch.testing.assert_close(student.escape_head(ego, nodes, mask, recall),
                                           gru.escape_head(ego, nodes, mask), atol=1e-6, rtol=0)
    clock_cfg = dataclasses.replace(gru_cfg, stall_clock=True)  # its clock columns would land on the progress input
    clock_path = save_checkpoint(tmp_path / "clock.pt", {"algo": "ec-informappo", "model": clock_cfg.to_dict(),
                                                         "actor": build_actor(clock_cfg).state_dict(), "step": 1})
    both = dataclasses.replace(clock_cfg, progress_steps=10)
    with pytest.raises(CheckpointError, match="is not this student's"):
        init_student(build_actor(both), both, clock_path)
    recall_cfg = dataclasses.replace(gru_cfg, velocity_gain=8 / 3, stall_clock=True, escape_head=True,
                                     escape_memory=True)
    recall_path = save_checkpoint(tmp_path / "recall.pt", {"algo": "ec-informappo", "model": recall_cfg.to_dict(),
                                                           "actor": build_actor(recall_cfg).state_dict(), "step": 1})
    wider = dataclasses.replace(recall_cfg, escape_extents=True)  # the GRU's columns would land on the extents'
    with pytest.raises(CheckpointError, match="is not this student's"):
        init_student(build_actor(wider), wider, recall_path)


def test_the_contact_weight_grows_as_the_clearance_falls_inside_its_margin():
    """near_weights: 1 far away, + near_weight within near_m, + contact_weight x (1 - c / contact_m) inside
    contact_m, measured on the nearest of a box and a UAV placed at known clearances."""
    r = 0.1
    box_c = np.array([1.0, 0.3, 0.12, 0.06, 0.0])  # one scene, five UAVs: a box this far from each
    nodes = np.zeros((1, 5, 13, 14), np.float32)
    mask = np.zeros((1, 5, 13), bool)
    nodes[0, :, 0, 1], nodes[0, :, 0, 4], mask[0, :, 0] = 1.0, box_c + r, True  # a box's closest point along x
    nodes[0, :, 1, 0], nodes[0, :, 1, 5], mask[0, :, 1] = 1.0, 0.9 + 2 * r, True  # a UAV 0.9 m away along y
    obs = {"nodes": nodes, "mask": mask}
    cfg = DistillConfig(near_weight=4.0, near_m=0.5, contact_weight=20.0, contact_m=0.12)
    w = near_weights(obs, cfg, r)[0]
    np.testing.assert_allclose(w, [1.0, 5.0, 5.0, 15.0, 25.0], atol=1e-5)
    np.testing.assert_allclose(near_weights(obs, DistillConfig(), r)[0], [1.0, 5.0, 5.0, 5.0, 5.0])
    wider = dataclasses.replace(cfg, contact_m=0.24)  # 0.12 m is half-way in
    np.testing.assert_allclose(near_weights(obs, wider, r)[0], [1.0, 5.0, 15.0, 20.0, 25.0], atol=1e-5)
    for bad in ({"contact_weight": -1.0}, {"contact_weight": float("nan")}, {"contact_m": 0.0}):
        with pytest.raises(ValueError, match="contact_weight"):
            DistillConfig(**bad)


def test_states_on_the_teachers_stall_escape_weigh_more():
    """escape_weight is added where the teacher reports `escaping` (the reactive controller's committed
    detours), on top of the near-obstacle weight."""

    class Teacher:
        escaping = None

        def __call__(self, obs):
            self.escaping = np.zeros(obs["ego"].shape[:2], bool)
            self.escaping[:, 0] = True  # UAV 0 of every scene is always "escaping"
            return np.zeros(obs["ego"].shape[:2] + (3,))

    cfg = DistillConfig(rounds=1, escape_weight=7.0)
    with BatchedEnv("easy", num_envs=2, nthread=1) as env:
        (_, _, w), *_ = fly_round(env, env.reset(seed=0), Hover(), Teacher(), 1.0, cfg, np.random.default_rng(0), 0.99)
    w = w.reshape(250, 2, 5)
    assert np.all(w[:, :, 0] >= 8.0) and np.all(w[:, :, 1:] <= 1.0 + cfg.near_weight)
    assert ReactiveController().escaping is None


def test_the_reactive_controllers_escaping_marks_exactly_its_escape_actions():
    """`escaping` is True on exactly the steps whose velocity command was the committed detour (all of
    each, the last included), measured on a hard scene where UAVs stall."""
    ctl = ReactiveController()
    with BatchedEnv("hard", num_envs=4, nthread=1) as env:
        obs = env.reset(seed=1_000_003)
        ctl.reset(4)
        lengths = []
        run = np.zeros((4, 5), int)
        for _ in range(250):
            before = ctl.escape_left.copy() if ctl.escaping is not None else np.zeros((4, 5), int)
            obs, *_ = env.step(ctl(obs))
            started = (before == 0) & ctl.escaping
            assert np.all(ctl.escaping == ((before > 0) | started))
            ended = (run > 0) & ~ctl.escaping
            lengths += run[ended].tolist()
            run = np.where(ctl.escaping, run + 1, 0)
    assert lengths and set(lengths) == {ctl.cfg.escape_steps}


def test_a_recurrent_students_memory_is_fitted_to_the_teachers():
    """memory_weight: fly_round appends the reactive teacher's memory features to the labels (escaping,
    escape direction, stall counter), and the probe's loss falls on a fixed batch; a feed-forward student
    is refused."""
    cfg = DistillConfig(rounds=1, epochs=1, minibatch=2 * 250, lr=2e-3, max_grad_norm=1.0, memory_weight=1.0)
    torch.manual_seed(0)
    actor = build_actor(ModelConfig(hidden=32, entity_mlp=32, head_ego=True, memory=16))
    teacher = ReactiveController()
    with BatchedEnv("hard", num_envs=2, nthread=1) as env:
        (data, labels, weights), *_ = fly_round(env, env.reset(seed=1_000_003), actor, teacher, 1.0, cfg,
                                                np.random.default_rng(1), 0.99)
    assert labels.shape == (10, 250, 3 + MEMORY_FEATURES)
    escaping = labels[..., 3]
    assert set(np.unique(escaping)) <= {0.0, 1.0} and escaping.any()  # UAVs of this scene stall and escape
    np.testing.assert_allclose(np.linalg.norm(labels[..., 4:7], axis=-1), escaping, atol=1e-6)  # unit while escaping
    assert labels[..., 7].min() >= 0.0 and labels[..., 7].max() <= 1.0
    buf = Buffer(capacity=10)
    buf.add(data, labels, weights)
    probe = torch.nn.Linear(16, MEMORY_FEATURES)
    opt = torch.optim.Adam(list(actor.parameters()) + list(probe.parameters()), lr=cfg.lr)
    gen = torch.Generator().manual_seed(0)
    memory_losses = [fit_actor(actor, buf, cfg, opt, gen, probe)[1] for _ in range(8)]
    assert memory_losses[-1] < 0.7 * memory_losses[0], memory_losses
    with BatchedEnv("easy", num_envs=2, nthread=1) as env, pytest.raises(ValueError, match="memory_weight needs a recurrent"):
        distill(env, env.reset(seed=0), build_actor(ModelConfig(hidden=32, entity_mlp=32)), None, None, cfg, 0.99, 0)


def test_a_student_with_an_escape_head_is_taught_the_teachers_choice_and_how_to_fly_its_own():
    """escape_head: fly_round appends the student's latched escape direction (times escaping) and the
    teacher's choice in every state to the labels, beside the memory features when both are asked for; on
    the step an escape starts the choice is the direction the teacher commits to; the teacher's
    escape_command for its own direction is its command; in a scene the student flies, the command taught
    during its escapes is the teacher's escape_command for the direction it chose; the choice's
    cross-entropy falls over fit_choice's steps."""
    from flightgnn.reactive import DIRECTIONS

    cfg = DistillConfig(rounds=1, epochs=1, minibatch=2 * 250, lr=2e-3, max_grad_norm=1.0, memory_weight=1.0,
                        choice_steps=25, choice_batch=256, choice_lr=3e-3)
    torch.manual_seed(0)
    actor = build_actor(ModelConfig(hidden=32, entity_mlp=32, head_ego=True, memory=16, stall_clock=True,
                                    escape_head=True, velocity_gain=8 / 3))
    teacher = ReactiveController()
    with BatchedEnv("hard", num_envs=2, nthread=1) as env:
        (data, labels, weights), *_ = fly_round(env, env.reset(seed=1_000_003), actor, teacher, 1.0,
                                                cfg, np.random.default_rng(1), 0.99)
        obs, gaps, starts = env.reset(seed=1_000_003), [], 0  # the teacher's own escapes, flown again
        teacher.reset(2)
        was = np.zeros((2, 5), bool)
        for _ in range(250):
            action = teacher(obs)
            if teacher.escaping.any():
                own = teacher.escape_command(obs, teacher.escape_dir)
                gaps.append(np.abs(own - teacher.velocity_command)[teacher.escaping].max())
            start = teacher.escaping & ~was  # its choice in this state is the direction it commits to
            np.testing.assert_allclose(DIRECTIONS[teacher.escape_choice(obs)][start], teacher.escape_dir[start])
            starts, was = starts + start.sum(), teacher.escaping.copy()
            obs = env.step(action)[0]
    assert len(gaps) > 10 and max(gaps) < 1e-9 and starts >= 3
    with BatchedEnv("hard", num_envs=2, nthread=1) as env:  # the student flies: how to fly its own escapes
        (mine, mine_labels, _), *_ = fly_round(env, env.reset(seed=1_000_003), actor, ReactiveController(), 0.0,
                                               cfg, np.random.default_rng(1), 0.99)
    chosen = mine_labels[..., -4:-1]
    item, step = np.nonzero(np.linalg.norm(chosen, axis=-1) > 0.5)
    assert len(item) >= 20
    obs = {k: mine[k][item, step][:, None] for k in mine}  # each escaping UAV-step as a scene of one UAV
    want = ReactiveController().escape_command(obs, chosen[item, step][:, None].astype(np.float64))[:, 0] / actor.vel_scale
    np.testing.assert_allclose(mine_labels[item, step, :3], want, atol=1e-6)
    n = 3 + MEMORY_FEATURES
    assert labels.shape == (10, 250, n + 4)
    escaping = labels[..., 3] > 0  # the teacher's, which is the student's clock along the same flight
    assert escaping.sum() >= 20
    np.testing.assert_allclose(np.linalg.norm(labels[..., n:n + 3], axis=-1), escaping, atol=1e-6)
    np.testing.assert_array_equal(labels[..., 4:7], labels[..., n:n + 3])  # the memory held: the direction flown
    choice = labels[..., n + 3]
    assert np.array_equal(choice, np.round(choice)) and choice.min() >= 0 and choice.max() < len(DIRECTIONS)
    buf = Buffer(capacity=10)
    buf.add(data, labels, weights)
    opt = torch.optim.Adam(actor.escape_head.parameters(), lr=cfg.choice_lr)
    gen = torch.Generator().manual_seed(0)
    choice_losses = [fit_choice(actor.escape_head, buf, cfg, opt, gen) for _ in range(4)]  # 100 steps in all
    assert choice_losses[0] > 2.0 and choice_losses[-1] < 0.7 * choice_losses[0], choice_losses  # from ~ln 26
    assert all(q.grad is None for q in actor.parameters())  # nothing left for fit_actor's gradient clipping
    with pytest.raises(ValueError, match="choice_steps"):
        DistillConfig(choice_batch=0)


def test_distillation_through_the_arducopter_response_flies_its_scenes_there(tmp_path, monkeypatch):
    """[run] vehicle_model / vehicle_spread reach the training env, and the tuned teacher labels there."""
    preset = PRESET_DIR / "train_distill.toml"
    cfg = load_train_config("ec-informappo", (Stage("easy"),), preset, total_steps=500, num_envs=2, scene_pool=4,
                            checkpoint_every_steps=10**9, threads=1, vehicle_model="arducopter", vehicle_spread=0.2)
    cfg = dataclasses.replace(cfg, distill=DistillConfig(teacher="reactive-arducopter", rounds=1, buffer_size=1_000,
                                                         epochs=1),
                              model={"hidden": 16, "heads": 2, "entity_mlp": 16, "head_ego": True})
    assert train_mod.TrainConfig.from_dict(cfg.to_dict()) == cfg  # what config.json keeps for --resume
    opened = []

    def env(*args, **kwargs):
        opened.append(BatchedEnv(*args, **kwargs))
        return opened[-1]

    monkeypatch.setattr(train_mod, "BatchedEnv", env)
    trainer = Trainer(cfg, tmp_path / "run", progress=False, tensorboard=False, log=lambda line: None)
    try:
        trainer.run()
    finally:
        trainer.close()
    assert [(e.vehicle_model, e.vehicle_spread) for e in opened] == [("arducopter", 0.2)]
    assert trainer.step == 500 and (tmp_path / "run" / "final.pt").exists()
    for bad in ({"vehicle_model": "px4"}, {"vehicle_spread": 0.2}, {"vehicle_model": "arducopter", "vehicle_spread": -1}):
        with pytest.raises(ConfigError, match="vehicle_"):
            load_train_config("ec-informappo", (Stage("easy"),), preset, **bad)


def test_the_flights_a_student_lost_weigh_fail_weight_more():
    """fail_weight multiplies every weight of a UAV's flight that failed in a scene the student flew (the
    hovering student never arrives: all of its flights); the teacher's scenes are not reweighted."""
    weights = {}
    for fail_weight, beta in ((0.0, 0.0), (3.0, 0.0), (3.0, 1.0)):
        cfg = DistillConfig(rounds=1, fail_weight=fail_weight)
        with BatchedEnv("easy", num_envs=2, nthread=1) as env:
            (_, _, w), stats, *_ = fly_round(env, env.reset(seed=0), Hover(), ReactiveController(), beta, cfg,
                                             np.random.default_rng(0), 0.99)
        weights[fail_weight, beta] = w
    np.testing.assert_allclose(weights[3.0, 0.0], 4.0 * weights[0.0, 0.0])
    teacher_flown = weights[3.0, 1.0].reshape(250, 2, 5)
    assert teacher_flown.max() <= 1.0 + DistillConfig.near_weight  # it arrived: nothing failed, no x4
    with pytest.raises(ValueError, match="fail_weight"):
        DistillConfig(fail_weight=-1.0)


def test_takeover_lets_the_teacher_fly_its_escapes_in_some_student_scenes():
    """With takeover = 1 every student-flown scene has the teacher's action exactly where it is escaping
    (UAV 0 here) and the student's elsewhere; those scenes are left out of the student's statistics."""

    class Teacher:
        escaping = None

        def __call__(self, obs):
            self.escaping = np.zeros(obs["ego"].shape[:2], bool)
            self.escaping[:, 0] = True
            return np.tile([0.0, 0.0, 1.0], obs["ego"].shape[:2] + (1,))  # climb at full thrust

    heights = {}
    for takeover in (0.0, 1.0):
        cfg = DistillConfig(rounds=1, takeover=takeover)
        with BatchedEnv("easy", num_envs=2, nthread=1) as env:
            obs0 = env.reset(seed=0)
            data, stats, _, store, _ = fly_round(env, obs0, Hover(), Teacher(), 0.0, cfg,
                                                 np.random.default_rng(0), 0.99)
        # the target offset's z falls as a UAV climbs: compare the first and last steps
        dz = store["ego"][0, ..., 2] - store["ego"][-1, ..., 2]  # (B, N) metres climbed
        heights[takeover] = dz
        assert (stats is None) == (takeover == 1.0)
    assert np.all(heights[1.0][:, 0] > 0.5) and np.all(np.abs(heights[0.0]) < 0.2)
    np.testing.assert_allclose(heights[1.0][:, 1:], heights[0.0][:, 1:], atol=1e-6)
    with pytest.raises(ValueError, match="takeover"):
        DistillConfig(takeover=1.5)
    with pytest.raises(ValueError, match="takeover"):
        DistillConfig(teacher="planner", takeover=0.5)


def test_a_velocity_commanding_student_is_taught_the_teachers_command_and_its_law_is_the_teachers():
    """With velocity_gain = 8/3 the GRU actor's action is the reactive controller's step 5 applied to its
    head's velocity command: the labels DAgger stores for it are the teacher's commands (over the terminal
    speed), and that law applied to them gives back exactly the teacher's actions."""
    from flightgnn.config import load_world

    world = load_world()
    gain = ReactiveController().cfg.velocity_gain_1_s / world.uav.accel_max_m_s2
    cfg = ModelConfig(hidden=32, entity_mlp=32, head_ego=True, memory=16, velocity_gain=gain)
    assert cfg.vel_scale_m_s == world.uav.accel_max_m_s2 / world.uav.drag_1_s  # drag compensation = v_c / vel_scale
    torch.manual_seed(0)
    actor = build_actor(cfg)
    torch.nn.init.normal_(actor.head[2].weight, std=1.0)
    t, b, n, k = 6, 2, 5, 13
    obs = (torch.randn(t, b, n, 6), torch.randn(t, b, n, k, 14), torch.randn(t, b, n, k, 7), torch.rand(t, b, n, k) < 0.6)
    with torch.no_grad():
        command, action = actor.unroll(*obs, command=True), actor.unroll(*obs)
        v_c = command * cfg.vel_scale_m_s
        torch.testing.assert_close(action, (command + gain * (v_c - obs[0][..., 3:6])).clamp(-1, 1))
        h = actor.initial_state(b, n)
        for i in range(t):  # stepping equals the unroll
            a, h = actor.step(*(x[i] for x in obs), h)
            torch.testing.assert_close(a, action[i], atol=1e-5, rtol=0)

    with BatchedEnv("hard", num_envs=2, nthread=1) as env:
        (o, labels, _), *_ = fly_round(env, env.reset(seed=1_000_003), actor, ReactiveController(), 1.0,
                                       DistillConfig(rounds=1), np.random.default_rng(0), 0.99)
    # replay the teacher on the stored flight (its memory runs along it, as in the round)
    teacher, ego = ReactiveController(), o["ego"].reshape(2, 5, 250, 6)  # items are (B * N, T, ...)
    nodes, mask = o["nodes"].reshape(2, 5, 250, k, 14), o["mask"].reshape(2, 5, 250, k)
    taught = labels.reshape(2, 5, 250, 3)
    for step in range(0, 250):
        step_obs = {"ego": ego[:, :, step], "nodes": nodes[:, :, step], "mask": mask[:, :, step],
                    "edges": np.zeros((2, 5, k, 7), np.float32)}
        want = teacher(step_obs)
        np.testing.assert_allclose(taught[:, :, step], teacher.velocity_command / cfg.vel_scale_m_s, atol=1e-6)
        law = np.clip(taught[:, :, step] + gain * (taught[:, :, step] * cfg.vel_scale_m_s - ego[:, :, step, 3:6]), -1, 1)
        np.testing.assert_allclose(law, want, atol=1e-5)
    with pytest.raises(ValueError, match="velocity_gain"):
        ModelConfig(velocity_gain=-1.0)


def test_a_feed_forward_velocity_student_flies_the_law_of_its_command():
    """The feed-forward EC actor with velocity_gain in a DAgger round: the environment gets the law of its
    command at every step (not the command read as an action), and fit_actor's action_weight term works on
    single UAV-steps."""
    cfg = ModelConfig(hidden=32, entity_mlp=32, head_ego=True, velocity_gain=8 / 3)
    torch.manual_seed(0)
    actor = build_actor(cfg)
    torch.nn.init.normal_(actor.head[2].weight, std=1.0)
    dc = DistillConfig(rounds=1, epochs=1, minibatch=256, action_weight=1.0)
    with BatchedEnv("easy", num_envs=2, nthread=1) as env:
        seen, sent, step = [], [], env.step
        env.step = lambda a: (sent.append(a.copy()), step(a))[1]
        obs = env.reset(seed=1_000_003)
        real_actor_call = actor.forward

        def recording(*x):
            seen.append([t.clone() for t in x])
            return real_actor_call(*x)

        actor.forward = recording
        (o, labels, w), *_ = fly_round(env, obs, actor, ReactiveController(), 0.0, dc, np.random.default_rng(0), 0.99)
        del actor.forward
    with torch.no_grad():
        for x, a in zip(seen, sent):
            command = actor.mean(*x)
            np.testing.assert_allclose(a, actor.action_of(command, x[0]).numpy(), atol=1e-6)
    assert len(sent) == 250 and np.abs(np.stack(sent) - np.clip(np.stack([actor.mean(*x).detach().numpy() for x in seen]),
                                                               -1, 1)).max() > 0.1  # the law, not the command
    buf = Buffer(capacity=len(labels))
    buf.add(o, labels, w)
    loss, _ = fit_actor(actor, buf, dc, torch.optim.Adam(actor.parameters(), lr=1e-3), torch.Generator().manual_seed(0))
    assert np.isfinite(loss)


def test_action_weight_adds_the_mse_of_the_actions_the_law_makes_of_both_commands():
    """fit_actor's loss for a velocity-commanding student: the command MSE, plus action_weight x the MSE
    between law(student's command) and law(taught command), both weighted per step."""
    from flightgnn.distill import fit_actor

    torch.manual_seed(0)
    cfg = ModelConfig(hidden=32, entity_mlp=32, head_ego=True, memory=16, velocity_gain=8 / 3)
    actor = build_actor(cfg)
    torch.nn.init.normal_(actor.head[2].weight, std=1.0)
    s, t, k = 3, 8, 13
    rng = np.random.default_rng(0)
    buf = Buffer(capacity=s)
    obs = {"ego": rng.normal(size=(s, t, 6)).astype(np.float32), "nodes": rng.normal(size=(s, t, k, 14)).astype(np.float32),
           "edges": rng.normal(size=(s, t, k, 7)).astype(np.float32), "mask": rng.random((s, t, k)) < 0.6}
    labels = rng.uniform(-0.9, 0.9, (s, t, 3)).astype(np.float32)
    weights = rng.uniform(1, 5, (s, t)).astype(np.float32)
    buf.add(obs, labels, weights)
    losses = {}
    for aw in (0.0, 2.0):
        opt = torch.optim.SGD(actor.parameters(), lr=0.0)
        losses[aw], _ = fit_actor(actor, buf, DistillConfig(rounds=1, epochs=1, minibatch=s * t, action_weight=aw),
                                  opt, torch.Generator().manual_seed(0))
    o = [torch.from_numpy(obs[key]).unsqueeze(_k).transpose(0, 1) for key, _k in
         (("ego", -2), ("nodes", -3), ("edges", -3), ("mask", -2))]
    with torch.no_grad():
        cmd = actor.unroll(*o, command=True)[..., 0, :].transpose(0, 1)
        ego, w = torch.from_numpy(obs["ego"]), torch.from_numpy(weights)
        act_err = (actor.action_of(cmd, ego) - actor.action_of(torch.from_numpy(labels), ego)).pow(2).sum(-1)
        cmd_err = (cmd - torch.from_numpy(labels)).pow(2).sum(-1)
    assert losses[0.0] == pytest.approx(float((w * cmd_err).sum() / w.sum()), rel=1e-5)
    assert losses[2.0] == pytest.approx(float((w * (cmd_err + 2.0 * act_err)).sum() / w.sum()), rel=1e-5)
    with pytest.raises(ValueError, match="action_weight"):
        DistillConfig(action_weight=-1.0)


def test_an_escape_head_that_reads_the_gru_is_fitted_on_the_outputs_of_the_flights_flown():
    """escape_memory: recalled() gives every buffer step the GRU's output of the step before, as the flight
    was flown (zero at the first step); fit_choice refuses to fit such a head without it, and with it the
    cross-entropy falls."""
    from flightgnn.distill import _UAV_AXIS, recalled
    from flightgnn.observation import OBSERVATION_KEYS

    cfg = DistillConfig(rounds=1, choice_steps=25, choice_batch=256, choice_lr=3e-3)
    torch.manual_seed(0)
    actor = build_actor(ModelConfig(hidden=32, entity_mlp=32, head_ego=True, memory=16, stall_clock=True,
                                    escape_head=True, escape_memory=True, velocity_gain=8 / 3))
    with BatchedEnv("hard", num_envs=2, nthread=1) as env:
        (data, labels, weights), *_ = fly_round(env, env.reset(seed=1_000_003), actor, ReactiveController(), 0.0,
                                                cfg, np.random.default_rng(1), 0.99)
    buf = Buffer(capacity=10)
    buf.add(data, labels, weights)
    recall = recalled(actor, buf, chunk=4)
    assert recall.shape == (10, 250, 16) and np.all(recall[:, 0] == 0) and np.abs(recall).max() > 0.05
    o = [torch.from_numpy(data[k][:1]).unsqueeze(_UAV_AXIS[k]).transpose(0, 1) for k in OBSERVATION_KEYS]
    with torch.no_grad():
        _, y = actor.unroll(*o, with_memory=True)  # the student's own choices: the directions it flew
    np.testing.assert_allclose(recall[0, 1:], y[:-1, 0, 0].numpy(), atol=2e-3)  # float16
    opt = torch.optim.Adam(actor.escape_head.parameters(), lr=cfg.choice_lr)
    gen = torch.Generator().manual_seed(0)
    with pytest.raises(ValueError, match="recall"):
        fit_choice(actor.escape_head, buf, cfg, opt, gen)
    losses = [fit_choice(actor.escape_head, buf, cfg, opt, gen, recall) for _ in range(4)]
    assert losses[-1] < 0.7 * losses[0], losses
