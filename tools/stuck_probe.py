"""Where a distilled student gets stuck for good, what does its teacher say? (issue 11, diagnostics)

Flies the student on hard scenes with the reactive teacher beside it, the teacher's memory running along
the flight actually flown (as in DAgger's labelling). A UAV is *stuck* if it neither arrived nor collided
and closed less than 0.1 m on its target over its last 50 steps. On the stuck UAVs' last 50 steps it
reports how often the teacher labels a stall escape, how far the student's action is from the teacher's
there, and — for a velocity-commanding student — its velocity command (the tracking law inverted; exact
where the action is not clipped) against the teacher's: magnitudes and the cosine between them.

    python tools/stuck_probe.py models/policies/ec_informappo_distilled.pt --episodes 300 \
        --json results/experiments/distill_stall_clock/stuck_probe_shipped.json

Scenes of the training range by default (seeds 5000 + k), so that the evaluation seeds stay untouched.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from flightgnn.config import load_world
from flightgnn.env import BatchedEnv
from flightgnn.metrics import write_json
from flightgnn.policy import load_policy
from flightgnn.reactive import ReactiveController

WINDOW = 50  # the last steps of a flight that the probe looks at
STUCK_M = 0.1  # less progress than this over WINDOW steps: stuck


def probe(checkpoint: Path, episodes: int, seed: int, num_envs: int = 50) -> dict:
    student, teacher, world = load_policy(checkpoint), ReactiveController(), load_world()
    gain = float(getattr(student.actor, "velocity_gain", 0.0))
    v_term = world.uav.accel_max_m_s2 / world.uav.drag_1_s
    non_arrivals, escaping, error, s_cmd, t_cmd = 0, [], [], [], []
    stuck_count = 0
    with BatchedEnv("hard", num_envs=num_envs) as env:
        for start in range(seed, seed + episodes, num_envs):
            obs = env.reset(seed=start)
            student.reset(num_envs)
            teacher.reset(num_envs)
            t_len = world.time.episode_steps
            dist = np.zeros((t_len,) + obs["ego"].shape[:2])
            esc, err = np.zeros_like(dist, bool), np.zeros_like(dist)
            cmd_s, cmd_t = np.zeros(dist.shape + (3,)), np.zeros(dist.shape + (3,))
            for t in range(t_len):
                action, label = student(obs), teacher(obs)
                ego = obs["ego"].astype(np.float64)
                dist[t] = np.linalg.norm(ego[..., :3], axis=-1)
                esc[t], err[t] = teacher.escaping, np.linalg.norm(action - label, axis=-1)
                if gain:  # a = v_c / v_term + gain (v_c - v)  =>  v_c = (a + gain v) / (1 / v_term + gain)
                    cmd_s[t] = (action + gain * ego[..., 3:6]) / (1.0 / v_term + gain)
                cmd_t[t] = teacher.velocity_command
                obs, _, _, info = env.step(action)
            ep = info.episodes
            failed = ~ep.arrived & (ep.collisions == 0)
            stuck = failed & (np.abs(dist[-WINDOW] - dist[-1]) < STUCK_M)
            non_arrivals += int(failed.sum())
            stuck_count += int(stuck.sum())
            for b, i in zip(*np.nonzero(stuck)):
                m = esc[-WINDOW:, b, i]
                escaping.append(m.mean())
                error.extend(err[-WINDOW:, b, i][m])
                s_cmd.append(cmd_s[-WINDOW:, b, i][m])
                t_cmd.append(cmd_t[-WINDOW:, b, i][m])
    out = {"checkpoint": str(checkpoint), "scenario": "hard", "seed": seed, "episodes": episodes,
           "non_arrivals": non_arrivals, "stuck": stuck_count,
           "teacher_escaping_share_on_stuck": float(np.mean(escaping)) if escaping else None,
           "action_error_on_teacher_escapes": float(np.mean(error)) if error else None}
    if gain and s_cmd:
        s, t = np.concatenate(s_cmd), np.concatenate(t_cmd)
        ns, nt = np.linalg.norm(s, axis=-1), np.linalg.norm(t, axis=-1)
        cos = (s * t).sum(-1) / np.maximum(ns * nt, 1e-9)
        out.update(uav_steps=int(len(s)), student_command_median_m_s=float(np.median(ns)),
                   teacher_command_median_m_s=float(np.median(nt)), cosine_median=float(np.median(cos)),
                   cosine_negative_share=float(np.mean(cos < 0)))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint", type=Path)
    ap.add_argument("--episodes", type=int, default=300)
    ap.add_argument("--seed", type=int, default=5000, help="first scene seed (default: the training range)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    out = probe(args.checkpoint, args.episodes, args.seed)
    for k, v in out.items():
        print(f"{k}: {v:.3f}" if isinstance(v, float) else f"{k}: {v}")
    if args.json:
        write_json(args.json, out)


if __name__ == "__main__":
    main()
