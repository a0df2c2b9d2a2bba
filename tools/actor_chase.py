"""Can an off-policy actor follow its own critic? The actor trained on alone against the run's frozen critic
(issue 11, diagnostics).

RMATD3's graph actor holds ~20 % collisions on `one-uav-easy` while its critic's dQ/da near the boxes points
away from them (`q_probe.py`, the split critic). Either the actor does not follow that gradient far enough
(too few or too small actor steps among the replay's other states), or the critic's ranking of actions near
contact is what holds it. This probe restores a run's checkpoint, fills a replay with the run's own exploring
flights (its policy and noise), then trains only the actor, `--updates` times, on that replay against the
frozen critic 1 (the run's own actor loss: -Q_1 plus the action penalty, the run's learning rate and batch),
and flies the deterministic policy on the evaluation seeds before and after every `--every` updates, with
critic 1's mean Q over replay samples. Fewer collisions after: the actor lagged its critic. As many or more:
following this critic does not lower them.

    python tools/actor_chase.py runs/ladder/rmatd3__one-uav-easy__graph-split__3000k \\
        --json results/experiments/actor_chase/graph_split_3000k.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
import time
from pathlib import Path

import torch

from flightgnn.config import load_world
from flightgnn.evaluate import evaluate
from flightgnn.metrics import write_json
from flightgnn.offpolicy import (OffPolicyConfig, OffPolicyTrainer, actor_output, own_action_substituted,
                                 total_q)
from flightgnn.policy import load_policy

KEYS = ("success_rate", "collision_rate", "arrival_rate", "avg_reward")


def critic_batch(trainer: OffPolicyTrainer, batch_size: int) -> tuple[torch.Tensor, ...]:
    """(obs[:W], executed actions, starts[:W], critic 1's detached GRU states at the trained steps) of
    `batch_size` replay windows, as the run's own update forms them."""
    hp = trainer.cfg.hp
    b = trainer.replay.sample(batch_size, hp.seq_len, hp.burn_in).to_torch()
    b0, w = hp.burn_in, hp.burn_in + hp.seq_len
    with torch.no_grad():
        h = trainer.critics[0].unroll(b["obs"][:w], b["starts"][:w], burn_in=b0)[b0:]
    return b["obs"][:w], b["actions"][b0:], b["starts"][:w], h


@torch.no_grad()
def mean_q(trainer: OffPolicyTrainer, batch_size: int, batches: int = 20) -> float:
    """Critic 1's Q at the actor's own actions, averaged over `batches` replay samples (reward units)."""
    hp, total = trainer.cfg.hp, 0.0
    for _ in range(batches):
        obs, act, starts, h = critic_batch(trainer, batch_size)
        mu = actor_output(trainer.actor, obs, starts, burn_in=hp.burn_in)[0][hp.burn_in:]
        q = trainer.critics[0].value(obs[hp.burn_in:], h, own_action_substituted(act, mu))
        total += total_q(q, bool(trainer.groups)).mean().item() / hp.reward_scale
    return total / batches


def chase(run_dir: Path, checkpoint: str = "final.pt", updates: int = 20_000, every: int = 5_000,
          fill_steps: int = 100_000, episodes: int = 200, batch_size: int | None = None) -> dict:
    """Restore, fill the replay, train the actor alone; the evaluations (and mean Q) at 0, every, ..., updates."""
    cfg = OffPolicyConfig.from_dict(json.loads((run_dir / "config.json").read_text()))
    cfg = dataclasses.replace(cfg, save_replay=False)  # the replay is refilled here; nothing is written beside the run
    batch_size = batch_size or cfg.hp.batch_size
    with tempfile.TemporaryDirectory() as tmp:
        trainer = OffPolicyTrainer(cfg, tmp, progress=False, tensorboard=False, log=lambda s: None)
        try:
            trainer.restore(run_dir / checkpoint)
            step, scenario = trainer.step, cfg.stages[trainer.stage_idx].scenario
            for p in trainer.critics.parameters():
                p.requires_grad_(False)
            t0 = time.perf_counter()
            while trainer.replay.steps < fill_steps:
                trainer.env_step()
            fill_s = time.perf_counter() - t0

            def score(k: int) -> dict:  # the actor as it is now, saved and flown as a checkpoint
                m = evaluate(load_policy(trainer.save(f"chase_{k}.pt")), scenario, episodes, **cfg.scenario_overrides)
                return {"updates": k, **{key: float(m[key]) for key in KEYS}, "mean_q": mean_q(trainer, batch_size)}

            rows, t0 = [score(0)], time.perf_counter()
            for k in range(1, updates + 1):
                trainer._actor_update(*critic_batch(trainer, batch_size))
                if k % every == 0 or k == updates:
                    rows.append(score(k))
                    print(rows[-1], flush=True)
        finally:
            trainer.close()
    return {"run": str(run_dir), "checkpoint": checkpoint, "step": step, "scenario": scenario,
            "overrides": cfg.scenario_overrides, "episodes": episodes, "fill_steps": fill_steps,
            "batch_size": batch_size, "lr_actor": cfg.hp.lr_actor, "fill_s": fill_s,
            "chase_s": time.perf_counter() - t0, "rows": rows}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path, help="an off-policy run folder (config.json and the checkpoint)")
    ap.add_argument("--checkpoint", default="final.pt")
    ap.add_argument("--updates", type=int, default=20_000)
    ap.add_argument("--every", type=int, default=5_000)
    ap.add_argument("--fill-steps", type=int, default=100_000, help="environment steps of the run's flights first")
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--batch-size", type=int, default=None, help="windows per actor update (default: the run's)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    for name in ("updates", "every", "fill_steps", "episodes"):
        if getattr(args, name) < 1:
            ap.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if not (args.run / "config.json").is_file() or not (args.run / args.checkpoint).is_file():
        ap.error(f"{args.run}: needs config.json and {args.checkpoint} (an off-policy run folder)")
    run = json.loads((args.run / "config.json").read_text())
    room = (run["hp"]["buffer_episodes"] - run["num_envs"]) * load_world().time.episode_steps  # whole episodes held
    if args.fill_steps > room:
        ap.error(f"--fill-steps {args.fill_steps} is more than this run's replay keeps ({room} steps)")
    report = chase(args.run, args.checkpoint, args.updates, args.every, args.fill_steps, args.episodes,
                   args.batch_size)
    print(json.dumps(report["rows"], indent=1))
    if args.json:
        write_json(args.json, report)


if __name__ == "__main__":
    main()
