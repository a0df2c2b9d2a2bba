"""How far one PPO step moves a policy: the mean KL over one rollout after 1-2 Adam steps of the clipped
surrogate, updating every actor parameter or only the head.

Why: PPO fine-tuning of the distilled GRU student collapsed it within a few updates even at lr 5e-5
(results/experiments/distill_gru_ppo_pilot). With the fine-tuning std of 0.1 a mean shift of 0.03 is
already a KL of ~0.15, and this measures what one step does:

    python tools/ppo_step_kl.py --run runs/ppo_pilot --checkpoint runs/ppo_pilot/distilled.pt --lr 5e-5
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
from pathlib import Path

import torch

from flightgnn import mappo
from flightgnn.train import Trainer, TrainConfig


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", required=True, help="a run folder (its config.json sets the networks and PPO)")
    p.add_argument("--checkpoint", required=True, help="a training checkpoint with actor, critic and value_norm")
    p.add_argument("--lr", type=float, default=5e-5)
    p.add_argument("--num-envs", type=int, default=16)
    p.add_argument("--steps", type=int, default=2, help="Adam steps (KL printed before each and after the last)")
    args = p.parse_args(argv)
    cfg = TrainConfig.from_dict(json.loads((Path(args.run) / "config.json").read_text()))
    cfg = dataclasses.replace(cfg, num_envs=args.num_envs)
    with tempfile.TemporaryDirectory() as tmp:
        trainer = Trainer(cfg, tmp, progress=False, tensorboard=False, log=lambda s: None)
        ck = torch.load(args.checkpoint, weights_only=False)
        for name in ("actor", "critic", "value_norm"):
            getattr(trainer, name).load_state_dict(ck[name])
        trainer._open_env(0)
        ro = trainer.collect()
        adv, _ = mappo.gae(ro.rewards, ro.values, ro.next_values, ro.ends, cfg.ppo.gamma, cfg.ppo.gae_lambda)
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        scenes = torch.arange(args.num_envs)
        start = {k: v.clone() for k, v in trainer.actor.state_dict().items()}
        for which in ("every actor parameter", "the head only"):
            params = trainer.actor.parameters() if which.startswith("every") else trainer.actor.head.parameters()
            opt = torch.optim.Adam(params, lr=args.lr, eps=1e-5)
            kls = []
            for step in range(args.steps + 1):
                logp, ent, v = trainer._evaluate_actions(ro, None, None, scenes)[:3]
                parts = mappo.ppo_loss(logp, ro.log_probs, adv, v, v.detach(), v.detach(), ent, clip=cfg.ppo.clip)
                kls.append(parts.approx_kl.item())
                if step == args.steps:
                    break
                opt.zero_grad(set_to_none=True)
                parts.policy.backward()
                torch.nn.utils.clip_grad_norm_(trainer.actor.parameters(), cfg.ppo.max_grad_norm)
                opt.step()
            print(f"{which}, lr {args.lr:g}: KL after 0..{args.steps} steps " + " ".join(f"{k:.4f}" for k in kls))
            trainer.actor.load_state_dict(start)
        trainer.close()


if __name__ == "__main__":
    main()
