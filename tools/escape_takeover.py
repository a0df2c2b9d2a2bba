"""How much of a distilled student's gap to its teacher is the stall escape? (issue 11, diagnostics)

Flies, on the same scenes: the reactive teacher; the student; and the student with the teacher taking
over only while the teacher's own stall escape is active (the teacher runs beside the student on every
step, its memory advancing along the flight actually flown, exactly as in DAgger's labelling). The share
of the student's extra failures that the takeover removes is the share due to escapes.

    python tools/escape_takeover.py models/policies/ec_informappo_distilled.pt --episodes 600 \
        --json results/experiments/escape_takeover.json

Scenes of the training range by default (seeds 5000 + k, hard), so that evaluation seeds stay untouched
by diagnostics that could steer the next experiment.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from flightgnn.evaluate import run_episodes
from flightgnn.metrics import summarize, write_json
from flightgnn.policy import load_policy
from flightgnn.reactive import ReactiveController


class EscapeTakeover:
    """The student's action, except where the teacher is on a committed stall escape: the teacher's (with
    `first_steps` = k, only in the escape's first k steps: does the student fail to start an escape, or to
    keep it going?)."""

    def __init__(self, student, teacher: ReactiveController | None = None, first_steps: int | None = None):
        self.student, self.teacher = student, teacher or ReactiveController()
        self.first_steps = first_steps

    def reset(self, num_envs: int) -> None:
        self.student.reset(num_envs)
        self.teacher.reset(num_envs)

    def __call__(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        student, teacher = self.student(obs), self.teacher(obs)
        take = self.teacher.escaping
        if self.first_steps is not None:  # escape_left counts down from escape_steps, already past this step
            step_in = self.teacher.cfg.escape_steps - 1 - self.teacher.escape_left
            take = take & (step_in < self.first_steps)
        return np.where(take[..., None], teacher, student)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint", type=Path)
    ap.add_argument("--scenario", default="hard")
    ap.add_argument("--episodes", type=int, default=600)
    ap.add_argument("--seed", type=int, default=5000, help="first scene seed (default: the training range)")
    ap.add_argument("--first-steps", type=int, nargs="*", default=[],
                    help="also fly takeovers of only the first K steps of each escape, for each K")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    flyers = {"teacher": ReactiveController(), "student": load_policy(args.checkpoint),
              "student + teacher's escapes": EscapeTakeover(load_policy(args.checkpoint))}
    for k in args.first_steps:
        flyers[f"student + first {k} escape steps"] = EscapeTakeover(load_policy(args.checkpoint), first_steps=k)
    out = {}
    for name, policy in flyers.items():
        stats, _ = run_episodes(policy, args.scenario, args.episodes, seed=args.seed, num_envs=50)
        m = summarize(stats)
        m["failed_uav_flights"] = int((~stats.arrived | (stats.collisions > 0)).sum())
        out[name] = m
        print(f"{name:30s} success {100 * m['success_rate']:.1f} %  collisions {100 * m['collision_rate']:.2f} %  "
              f"failed UAV flights {m['failed_uav_flights']}")
    extra = out["student"]["failed_uav_flights"] - out["teacher"]["failed_uav_flights"]
    removed = out["student"]["failed_uav_flights"] - out["student + teacher's escapes"]["failed_uav_flights"]
    if extra > 0:
        print(f"the takeover removes {removed} of the student's {extra} extra failures ({100 * removed / extra:.0f} %)")
    if args.json:
        write_json(args.json, {"checkpoint": str(args.checkpoint), "scenario": args.scenario, "seed": args.seed,
                               **out})


if __name__ == "__main__":
    main()
