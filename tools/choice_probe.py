"""How well does a student with an escape head choose its escapes? (issue 11, diagnostics)

Flies the student (nets.ModelConfig `escape_head`) on hard scenes with the reactive teacher beside it, the
teacher's memory running along the flight actually flown. On every step where the student's stall clock
starts an escape (the teacher's clock starts one on the same step: the same rule on the same flight), it
compares the direction the student latched with the one the teacher would choose in that state
(`ReactiveController.escape_choice`): the share that agree, and the cosine between them. `--teacher
reactive-guided` compares with the privileged teacher's choice (flightgnn.guided) instead, and reports
the regret of the student's choice: the teacher's best score minus the score of the student's direction
(metres of cost-to-go, +5 for a direction without room).

    python tools/choice_probe.py runs/rays/last.pt --episodes 100 --json results/experiments/distill_escape_rays/choice_probe.json

Scenes of the training range by default (seeds 5000 + k), so that the evaluation seeds stay untouched.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from flightgnn import controllers
from flightgnn.checkpoint import actor_from_payload, load_checkpoint
from flightgnn.env import BatchedEnv
from flightgnn.metrics import write_json
from flightgnn.observation import OBSERVATION_KEYS
from flightgnn.reactive import DIRECTIONS


@torch.no_grad()
def probe(checkpoint: Path, episodes: int, seed: int, num_envs: int = 50, teacher_name: str = "reactive") -> dict:
    actor, _ = actor_from_payload(load_checkpoint(checkpoint), str(checkpoint))
    if getattr(actor, "escape_head", None) is None:
        raise SystemExit(f"{checkpoint}: its actor has no escape head ([model] escape_head)")
    teacher, clock = controllers.get_controller(teacher_name), actor.clock
    if not hasattr(teacher, "escape_choice"):
        raise SystemExit(f"--teacher {teacher_name}: it makes no stall escapes (use a reactive controller)")
    cosines, regrets, flown = [], [], 0
    scores = getattr(teacher, "escape_scores", None)  # the guided teacher's: how much worse the student's choice is
    with BatchedEnv("hard", num_envs=num_envs) as env:
        if hasattr(teacher, "bind"):
            teacher.bind(env)
        for start in range(seed, seed + episodes, num_envs):
            obs = env.reset(seed=start)
            flown += num_envs
            teacher.reset(num_envs)
            h = actor.initial_state(num_envs, env.num_uavs)
            for _ in range(env.world.time.episode_steps):
                teacher(obs)
                action, h = actor.step(*[torch.from_numpy(obs[k]) for k in OBSERVATION_KEYS], h)
                left = h[..., -4]  # the clock's escape steps left (state: [GRU | ... | clock (4) | direction (3)])
                started = (left == clock.escape_steps - 1).numpy() & teacher.escaping
                if started.any():
                    mine = h[..., -3:].numpy()[started]
                    if scores is None:
                        theirs = DIRECTIONS[teacher.escape_choice(obs)[started]]
                    else:  # the guided teacher's choice is the argmax of its scores: computed once
                        s = scores(obs)[started]  # (S, D)
                        theirs = DIRECTIONS[s.argmax(-1)]
                        picked = np.argmax(mine @ DIRECTIONS.T, axis=-1)
                        regrets.extend(s.max(-1) - s[np.arange(len(s)), picked])
                    cosines.extend((mine * theirs).sum(-1))
                obs = env.step(action.numpy())[0]
    cos = np.asarray(cosines)
    return {"checkpoint": str(checkpoint), "teacher": teacher_name, "scenario": "hard", "seed": seed, "episodes": flown,
            "escape_starts": int(len(cos)), "agree": float(np.mean(cos > 1 - 1e-4)) if len(cos) else None,
            "cosine_mean": float(cos.mean()) if len(cos) else None,
            "cosine_below_0_5": float(np.mean(cos < 0.5)) if len(cos) else None,
            **({"regret_mean": float(np.mean(regrets)), "regret_median": float(np.median(regrets))}
               if regrets else {})}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--seed", type=int, default=5000, help="first scene seed (default: the training range)")
    parser.add_argument("--teacher", default="reactive", choices=("reactive", "reactive-guided"),
                        help="whose choice to compare with (default: reactive)")
    parser.add_argument("--json", type=Path, help="write the figures here")
    args = parser.parse_args(argv)
    out = probe(args.checkpoint, args.episodes, args.seed, teacher_name=args.teacher)
    print(out)
    if args.json:
        write_json(args.json, out)


if __name__ == "__main__":
    main()
