"""How much is a better escape choice worth to a student with an escape head? (issue 11, diagnostics)

Flies the student on hard scenes of the training range with its escape head replaced by another chooser:
`own` (the head itself, for the same scenes flown the same way), `reactive` (the observation-only
teacher's `escape_choice` in the state where the student's clock starts the escape) or `reactive-guided`
(the privileged teacher's best direction under the scene's cost-to-go, `GuidedEscapeController.escape_scores`).
Everything else — when an escape starts, how it is flown, the rest of the flight — stays the student's. The
gap between `own` and `reactive-guided` is what the head's choices still cost.

    python tools/choice_oracle.py models/policies/ec_informappo_distilled.pt --episodes 300 \
        --json results/experiments/distill_guided_regret/choice_oracle_shipped.json

Scenes of the training range by default (seeds 5000 + k), so that the evaluation seeds stay untouched.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from torch import nn

from flightgnn.env import BatchedEnv
from flightgnn.guided import GuidedEscapeController
from flightgnn.metrics import EpisodeStats, concat_stats, outcome_counts, write_json
from flightgnn.policy import load_policy
from flightgnn.reactive import DIRECTIONS, ReactiveController

CHOOSERS = ("own", "reactive", "reactive-guided")


class GivenScores(nn.Module):
    """Stands in for the escape head (nets.RayScorer): returns the scores set before the step, so that the
    actor's argmax latches the chooser's direction."""

    def __init__(self, directions: torch.Tensor):
        super().__init__()
        self.directions, self.memory = directions, 0  # reads no GRU output
        self.scores: np.ndarray | None = None  # (B, N, D)

    def forward(self, ego, nodes, mask, recall=None) -> torch.Tensor:
        return torch.from_numpy(self.scores).float().reshape(ego.shape[:-1] + (len(DIRECTIONS),))


def fly(checkpoint: Path, chooser: str, episodes: int, seed: int, num_envs: int = 50) -> dict:
    """The student's metrics on `episodes` hard scenes from `seed` with `chooser` choosing its escapes."""
    if episodes % num_envs:
        raise SystemExit(f"--episodes {episodes} must be a multiple of the {num_envs} scenes flown at once")
    stats = []
    with BatchedEnv("hard", num_envs=num_envs) as env:
        for start in range(seed, seed + episodes, num_envs):
            obs = env.reset(seed=start)
            policy = load_policy(checkpoint)  # afresh each batch: its escape head may be replaced below
            if getattr(policy.actor, "escape_head", None) is None:
                raise SystemExit(f"{checkpoint}: its actor has no escape head ([model] escape_head)")
            policy.reset(num_envs)
            given = None
            if chooser != "own":
                given = GivenScores(policy.actor.escape_head.directions)
                policy.actor.escape_head = given
                teacher = GuidedEscapeController() if chooser == "reactive-guided" else ReactiveController()
                if chooser == "reactive-guided":
                    teacher.bind(env)
            for _ in range(env.world.time.episode_steps):
                if chooser == "reactive-guided":
                    given.scores = np.nan_to_num(teacher.escape_scores(obs), nan=-1e9, neginf=-1e9)
                elif chooser == "reactive":
                    given.scores = np.eye(len(DIRECTIONS))[teacher.escape_choice(obs)]
                obs, _, _, info = env.step(policy(obs))
            ep = info.episodes
            stats.append(EpisodeStats(ep.returns, ep.collisions, ep.arrived, ep.scene_seeds))
    return {"chooser": chooser, **outcome_counts(concat_stats(stats))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint", type=Path)
    ap.add_argument("--choosers", nargs="+", default=list(CHOOSERS), choices=CHOOSERS)
    ap.add_argument("--episodes", type=int, default=300)
    ap.add_argument("--seed", type=int, default=5000, help="first scene seed (default: the training range)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    out = {"checkpoint": str(args.checkpoint), "scenario": "hard", "seed": args.seed, "episodes": args.episodes,
           "choosers": []}
    for chooser in args.choosers:
        row = fly(args.checkpoint, chooser, args.episodes, args.seed)
        print(f"{chooser:16s} success {row['success_rate']:.4f}, collisions {row['collision_rate']:.4f} "
              f"({row['not_arrived']} not arrived, {row['collided']} collided of {row['uav_flights']})", flush=True)
        out["choosers"].append(row)
    if args.json:
        write_json(args.json, out)


if __name__ == "__main__":
    main()
