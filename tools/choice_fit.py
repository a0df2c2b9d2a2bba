"""Which loss fits an escape head's choice best? (issue 11, diagnostics, offline)

Flies a student with an escape head on hard scenes of the training range, labelled by the privileged
teacher `reactive-guided` as DAgger labels them (`distill.fly_round`, `choice_loss = "regret"`: the regret of
every escape direction under the teacher's cost-to-go scores), keeps the last batch of scenes apart, and fits
copies of the student's head on the others with each of `distill.CHOICE_LOSSES` (`distill.fit_choice`, the
same steps, batch and learning rate). On the held-out states it reports the regret of each head's argmax (in
metres of cost-to-go: what the choice costs against the teacher's best), weighted as the loss weighs the
states, unweighted, and on the states where the student was on an escape, and how often it agrees with the
teacher's best direction.

    python tools/choice_fit.py models/policies/ec_informappo_distilled.pt \
        --json results/experiments/distill_guided_regret/choice_fit.json

Scene seeds 9000 + k by default, away from the validation scenes (5000 + k) and the evaluation seeds.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
from pathlib import Path

import numpy as np
import torch

from flightgnn.checkpoint import actor_from_payload, load_checkpoint
from flightgnn.distill import CHOICE_LOSSES, Buffer, DistillConfig, fit_choice, fly_round
from flightgnn.env import BatchedEnv
from flightgnn.guided import GuidedEscapeController
from flightgnn.metrics import write_json
from flightgnn.reactive import DIRECTIONS


@torch.no_grad()
def held_out_regret(head: torch.nn.Module, data: tuple) -> dict:
    """The regret of the head's argmax on held-out items (obs, labels, weights) of fly_round."""
    obs, labels, weights = data
    o = [torch.from_numpy(obs[k].reshape((-1,) + obs[k].shape[2:])) for k in ("ego", "nodes", "mask")]
    labels, w = labels.reshape(-1, labels.shape[-1]), weights.reshape(-1)
    pick = head(*o).argmax(-1).numpy()
    d = len(DIRECTIONS)
    regret = labels[:, -4 - d:-4][np.arange(len(pick)), pick]
    escaping = np.linalg.norm(labels[:, -4:-1], axis=-1) > 0.5  # the student's latched direction, times escaping
    return {"regret_weighted": float((w * regret).sum() / w.sum()), "regret": float(regret.mean()),
            "regret_escaping": float(regret[escaping].mean()) if escaping.any() else None,
            "agree": float((pick == labels[:, -1]).mean()),
            "states": int(len(pick)), "escaping_states": int(escaping.sum())}


def compare(checkpoint: Path, batches: int, num_envs: int, seed: int, steps: int, fits: int,
            batch: int, lr: float) -> dict:
    """Fly and label `batches` x `num_envs` scenes, fit a copy of the head with each loss on all but the last
    batch, and measure every `steps` steps on the last (see the module docstring)."""
    actor, _ = actor_from_payload(load_checkpoint(checkpoint), str(checkpoint))
    if getattr(actor, "escape_head", None) is None:
        raise SystemExit(f"{checkpoint}: its actor has no escape head ([model] escape_head)")
    if actor.escape_head.memory:
        raise SystemExit(f"{checkpoint}: its escape head reads the GRU (escape_memory), which this comparison does not")
    if batches < 2:
        raise SystemExit("--batches must be >= 2: the last one is held out")
    cfg = DistillConfig(teacher="reactive-guided", choice_loss="regret", choice_steps=steps, choice_batch=batch,
                        choice_lr=lr, near_weight=4.0, escape_weight=5.0)
    sets = []
    with BatchedEnv("hard", num_envs=num_envs) as env:
        for k in range(batches):
            data, *_ = fly_round(env, env.reset(seed=seed + k * num_envs), actor, GuidedEscapeController(), 0.0,
                                 cfg, np.random.default_rng(k), 0.99)
            sets.append(data)
    train = Buffer(capacity=(batches - 1) * num_envs * env.num_uavs)
    for data in sets[:-1]:
        train.add(*data)
    out = {"checkpoint": str(checkpoint), "scenario": "hard", "seed": seed, "scenes": batches * num_envs,
           "held_out_scenes": num_envs, "steps_per_fit": steps, "batch": batch, "lr": lr,
           "before": held_out_regret(actor.escape_head, sets[-1])}
    for loss in CHOICE_LOSSES:
        head = copy.deepcopy(actor.escape_head)
        opt, gen = torch.optim.Adam(head.parameters(), lr=lr), torch.Generator().manual_seed(0)
        fit_cfg = dataclasses.replace(cfg, choice_loss=loss)
        out[loss] = []
        for k in range(fits):
            row = {"steps": (k + 1) * steps, "loss": fit_choice(head, train, fit_cfg, opt, gen),
                   **held_out_regret(head, sets[-1])}
            print(loss, row, flush=True)
            out[loss].append(row)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint", type=Path)
    ap.add_argument("--batches", type=int, default=5, help="batches of scenes flown; the last is held out")
    ap.add_argument("--num-envs", type=int, default=40)
    ap.add_argument("--seed", type=int, default=9000)
    ap.add_argument("--steps", type=int, default=150, help="fit_choice steps between two measurements")
    ap.add_argument("--fits", type=int, default=4, help="measurements per loss")
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    out = compare(args.checkpoint, args.batches, args.num_envs, args.seed, args.steps, args.fits, args.batch, args.lr)
    print("before", out["before"])
    if args.json:
        write_json(args.json, out)


if __name__ == "__main__":
    main()
