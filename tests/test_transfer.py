"""Starting MAPPO from earlier training (flightgnn.transfer): an RMATD3 graph actor's encoder, a finished run's
networks, the step budget across the chain, and the errors that name what does not fit."""

import dataclasses
import json
from pathlib import Path

import pytest
import torch

from flightgnn import transfer
from flightgnn.checkpoint import CheckpointError, load_checkpoint, save_policy_only
from flightgnn.cli import main
from flightgnn.config import ConfigError
from flightgnn.offpolicy import load_offpolicy_config
from flightgnn.train import PPOConfig, Stage, Trainer, load_train_config

REPO = Path(__file__).resolve().parents[1]
PRESET = REPO / "flightgnn" / "presets" / "train_encoder.toml"
RMATD3 = REPO / "results" / "experiments" / "rmatd3_easy_graph_4000k" / "policy_4000k.pt"  # 4M steps on easy
TINY = {"num_uavs": 2, "num_obstacles": 3}


def _cfg(scenario: str = "easy", **kw):
    base = dict(total_steps=1_000, num_envs=4, scene_pool=4, threads=1, checkpoint_every_steps=10**9,
                scenario_overrides=TINY)
    return load_train_config("ec-informappo", (Stage(scenario),), PRESET, **{**base, **kw})


def _trainer(cfg, out):
    return Trainer(cfg, out, progress=False, tensorboard=False, log=lambda s: None)


def _same(a: torch.nn.Module, b: torch.nn.Module) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


def test_the_rmatd3_encoder_goes_under_a_fresh_head_and_its_steps_count(tmp_path):
    from flightgnn.checkpoint import load_actor

    source, meta = load_actor(RMATD3)
    trainer = _trainer(_cfg(), tmp_path / "a")
    fresh_head = {k: v.clone() for k, v in trainer.actor.state_dict().items() if not k.startswith("encoder.")}
    assert transfer.load_encoder(trainer.actor, trainer.model_cfg, RMATD3) == meta["step"] == 4_000_000
    assert _same(trainer.actor.encoder, source.encoder)
    mine = trainer.actor.state_dict()
    assert fresh_head and all(torch.equal(mine[k], v) for k, v in fresh_head.items())  # the head stays fresh

    log = []
    run = Trainer(_cfg(encoder_from=str(RMATD3), total_steps=4_001_000), tmp_path / "b", progress=False,
                  tensorboard=False, log=log.append)
    run.run()
    run.close()
    assert load_checkpoint(tmp_path / "b" / "final.pt")["step"] == 4_001_000  # 1000 PPO steps after its 4M
    assert any("4,000,000 environment steps count" in line for line in log), log
    assert json.loads((tmp_path / "b" / "config.json").read_text())["encoder_from"] == str(RMATD3)


def test_a_finished_runs_networks_start_the_next_stage(tmp_path):
    first = _trainer(_cfg(), tmp_path / "easy")
    first.run()
    first.close()
    nxt = _cfg("medium", networks_from=str(tmp_path / "easy" / "final.pt"), total_steps=2_000)
    second = _trainer(nxt, tmp_path / "medium")
    assert not _same(second.actor, first.actor)  # a fresh trainer's own initialisation until it starts
    nets = {"actor": second.actor, "critic": second.critic, "value_norm": second.value_norm}
    flags = {"shared_encoder": False, "aux_danger": 0.0}
    assert transfer.load_networks(nets, "ec-informappo", second.model_cfg, flags, tmp_path / "easy" / "final.pt") == 1_000
    for name in nets:
        assert _same(nets[name], getattr(first, name)), name
    second = _trainer(nxt, tmp_path / "medium")
    second.run()
    second.close()
    ck = load_checkpoint(tmp_path / "medium" / "final.pt")
    assert (ck["step"], ck["stage"]["scenario"], ck["stage"]["start_step"]) == (2_000, "medium", 1_000)


def test_what_does_not_fit_is_named(tmp_path):
    first = _trainer(_cfg(), tmp_path / "run")
    first.run()
    first.close()
    final = tmp_path / "run" / "final.pt"
    save_policy_only(final, tmp_path / "policy.pt")
    with pytest.raises(CheckpointError, match="policy-only"):
        _trainer(_cfg(networks_from=str(tmp_path / "policy.pt"), total_steps=2_000), tmp_path / "x").run()
    narrow = load_train_config("ec-informappo", (Stage("easy"),), PRESET, total_steps=2_000, num_envs=4, scene_pool=4,
                               threads=1, scenario_overrides=TINY, networks_from=str(final))
    narrow = type(narrow).from_dict({**narrow.to_dict(), "model": {**narrow.model, "hidden": 32}})
    with pytest.raises(CheckpointError, match="differ from this run's"):
        _trainer(narrow, tmp_path / "y").run()
    with pytest.raises(CheckpointError, match=r"encoder is not this run's: hidden 64 \(this run: 32\)"):
        _trainer(type(narrow).from_dict({**narrow.to_dict(), "networks_from": None, "encoder_from": str(RMATD3),
                                         "total_steps": 5_000_000}), tmp_path / "z").run()
    framed = _cfg(encoder_from=str(RMATD3), total_steps=5_000_000)
    framed = type(framed).from_dict({**framed.to_dict(), "model": {**framed.model, "target_frame": True}})
    with pytest.raises(CheckpointError, match="target_frame False"):  # same shapes, other inputs: refused
        _trainer(framed, tmp_path / "f").run()
    with pytest.raises(ConfigError, match="already reach total_steps"):
        _trainer(_cfg(networks_from=str(final), total_steps=1_000), tmp_path / "w").run()
    staged = load_train_config("ec-informappo", (Stage("easy", steps=1_000), Stage("medium")), PRESET, total_steps=2_000,
                               num_envs=4, scene_pool=4, threads=1, scenario_overrides=TINY, networks_from=str(final))
    with pytest.raises(ConfigError, match=r"stages' budgets \(1,000\)"):  # nothing left for medium
        _trainer(staged, tmp_path / "s").run()
    with pytest.raises(ConfigError, match="choose one"):
        _cfg(networks_from=str(final), encoder_from=str(RMATD3))
    with pytest.raises(ConfigError, match="encoder_from loads a graph encoder"):
        load_train_config("rmappo", (Stage("easy"),), encoder_from=str(RMATD3))
    assert not any((tmp_path / d / "config.json").exists() for d in "zfws")  # refused before anything was written


def test_the_cli_refuses_a_missing_source_and_a_resume_that_would_ignore_it(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["train", "--start-from", str(tmp_path / "nope.pt"), "--out", str(out)]) == 2
    assert "nope.pt" in capsys.readouterr().err
    assert main(["train", "--encoder-from", str(RMATD3), "--resume", "--out", str(out)]) == 2
    assert "--resume" in capsys.readouterr().err
    assert not out.exists()


def _as_saved(saved: dict, built: dict, key: str):
    """built[key] as a config saved before later [ppo] options existed: those options, which must be at
    their defaults (off), left out."""
    if key != "ppo":
        return built[key]
    defaults = json.loads(json.dumps({f.name: f.default for f in dataclasses.fields(PPOConfig)
                                      if f.default is not dataclasses.MISSING}))
    later = set(built["ppo"]) - set(saved["ppo"])
    assert all(built["ppo"][k] == defaults[k] for k in later), later
    return {k: v for k, v in built["ppo"].items() if k not in later}


def test_the_presets_are_the_networks_the_committed_pure_rl_runs_trained():
    """What `flightgnn train` builds from the presets is what trained the committed runs (tools/ladder.py)."""
    run = json.loads((RMATD3.parent / "config.json").read_text())
    cfg = load_offpolicy_config("rmatd3", (Stage("easy"),), REPO / "flightgnn" / "presets" / "offpolicy_graph.toml")
    hp = cfg.to_dict()["hp"]  # options added since (reward_split, event_share, ...) at their defaults, off
    assert (cfg.model, cfg.num_envs, {k: hp[k] for k in run["hp"]}) == (run["model"], run["num_envs"], run["hp"])
    ppo = json.loads(json.dumps(load_train_config("ec-informappo", (Stage("hard"),), PRESET).to_dict()))
    keys = ("algo", "model", "ppo", "num_envs", "rollout_steps", "seed", "scene_pool", "pool_refresh")
    for stage in ("easy__transplant-rmatd3__1000k", "medium__from-run__1000k", "hard__from-run__1000k"):
        saved = json.loads((REPO / "results" / "experiments" / "rmatd3_encoder_ppo" / stage / "config.json").read_text())
        for key in keys:
            assert saved[key] == _as_saved(saved, ppo, key), (stage, key)
    crash_end = json.loads(json.dumps(load_train_config("ec-informappo", (Stage("hard"),),
                                                        PRESET.with_name("train_encoder_crash_end.toml")).to_dict()))
    assert crash_end["ppo"] == {**ppo["ppo"], "collision_terminal": True}
    for run in ("crash_end_hard/hard__crash-end__1000k", "crash_end_chain/easy", "crash_end_chain/medium",
                "crash_end_chain/hard"):
        saved = json.loads((REPO / "results" / "experiments" / run / "config.json").read_text())
        for key in keys:
            assert saved[key] == _as_saved(saved, crash_end, key), (run, key)
    anneal = json.loads(json.dumps(load_train_config("ec-informappo", (Stage("hard"),),
                                                     PRESET.with_name("train_encoder_crash_end_anneal.toml")).to_dict()))
    assert anneal["ppo"] == {**crash_end["ppo"], "lr_anneal_from": 6_000_000}  # the one change
    saved = json.loads((REPO / "results" / "experiments" / "lr_anneal" / "hard_1M" / "config.json").read_text())
    for key in keys:  # the shipped policy's hard stage
        assert saved[key] == anneal[key], ("lr_anneal/hard_1M", key)


def test_a_chain_of_runs_ships_as_one_policy(tmp_path, load_tool):
    """Two runs of a chain (the second started from the first) -> one policy-only checkpoint whose step is the
    chain's, one progress CSV counted across it (a run restarting its count at 0, as the ladder's do, goes
    on from the run before), the configs, the curves and a verified ONNX export."""
    assemble = load_tool("assemble_policy")
    first = _trainer(_cfg(), tmp_path / "easy")
    first.run()
    first.close()
    second = _trainer(_cfg("medium", networks_from=str(tmp_path / "easy" / "final.pt"), total_steps=2_000),
                      tmp_path / "medium")
    second.run()
    second.close()
    (tmp_path / "ship").mkdir()
    written = assemble.assemble([tmp_path / "easy", tmp_path / "medium"], tmp_path / "medium" / "final.pt",
                                tmp_path / "ship" / "policy")
    assert [p.name for p in written] == ["policy.pt", "policy_config.json", "policy_progress.csv",
                                         "policy_training.png", "policy.onnx"]
    assert load_checkpoint(written[0])["step"] == 2_000 and "critic" not in load_checkpoint(written[0])
    rows, _ = assemble.chain_rows([tmp_path / "easy", tmp_path / "medium"])
    assert [(r["step"], r["phase"], r["scenario"]) for r in rows] == [(1_000, "easy", "easy"), (2_000, "medium", "medium")]
    assert [c["run"] for c in json.loads(written[1].read_text())] == ["easy", "medium"]
    ladder_like = tmp_path / "again"  # a run that counts its own steps from 0, as tools/ladder.py's do
    ladder_like.mkdir()
    for name in ("progress.csv", "config.json"):
        (ladder_like / name).write_text((tmp_path / "easy" / name).read_text())
    rows, offset = assemble.chain_rows([tmp_path / "easy", tmp_path / "medium", ladder_like])
    assert ([r["step"] for r in rows], offset) == ([1_000, 2_000, 3_000], 2_000)
    # a run started from a ladder run counts on from that run's own count, and moves with it
    rows, offset = assemble.chain_rows([tmp_path / "easy", tmp_path / "medium", ladder_like, tmp_path / "medium"])
    assert ([r["step"] for r in rows], offset) == ([1_000, 2_000, 3_000, 4_000], 2_000)
    with pytest.raises(SystemExit, match="does not come after"):  # a continuing run out of its place
        assemble.chain_rows([tmp_path / "easy", tmp_path / "medium", tmp_path / "medium"])
    with pytest.raises(SystemExit, match="not in the last run's folder"):
        assemble.assemble([tmp_path / "easy", tmp_path / "medium"], tmp_path / "easy" / "final.pt", tmp_path / "x")


def test_a_transferred_run_resumes_from_its_own_checkpoint(tmp_path):
    first = _trainer(_cfg(), tmp_path / "easy")
    first.run()
    first.close()
    cfg = _cfg("medium", networks_from=str(tmp_path / "easy" / "final.pt"), total_steps=3_000,
               checkpoint_every_steps=1_000)
    stopped = _trainer(cfg, tmp_path / "medium")
    stopped.run(max_updates=5)  # one episode: step 2,000, its checkpoint written
    stopped.close()
    # new stages on resume: medium began at the source's step 1,000, so 2,000 more on it leave hard nothing
    crowded = dataclasses.replace(cfg, stages=(Stage("medium", steps=2_000), Stage("hard")))
    with pytest.raises(ConfigError, match="began at step 1,000.*would begin at step 3,000"):
        _trainer(crowded, tmp_path / "medium").run(resume=True)
    log = []
    resumed = Trainer(cfg, tmp_path / "medium", progress=False, tensorboard=False, log=log.append)
    resumed.run(resume=True)
    resumed.close()
    assert any("resumed from" in line for line in log) and not any("started from" in line for line in log), log
    assert load_checkpoint(tmp_path / "medium" / "final.pt")["step"] == 3_000
    steps = [line.split(",")[0] for line in (tmp_path / "medium" / "progress.csv").read_text().splitlines()[1:]]
    assert steps == ["2000", "3000"]
