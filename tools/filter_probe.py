"""Would the reactive controller's safety filter on a velocity-commanding student's commands close its
collision gap? (issue 11, diagnostics)

Flies the student on hard scenes of the training range as it is (`--modes off`) and with every velocity
command v_c projected by `reactive.safety_filter` (`on`: the braking limits to every observed box, wall and
UAV that keep the reactive controller's collisions at 1 UAV in 5,000, or with `--filter-param` a filter of
other margins or braking) before the tracking law turns it into the action.
The command is read back from the action by inverting the law, v_c = (a + g v) / (1 / v_scale + g) (for a
clipped action, the command it tracks), and an action the filter does not change stays as it was, bit for
bit. Also lists each flight's collision events: the step, whether the nearest observed point was a UAV, its
clearance and the UAV's speed before the step, and whether the reactive teacher (its memory running along
the flight flown) was on a stall escape there.

    python tools/filter_probe.py models/policies/ec_informappo_distilled.pt --episodes 600 \
        --json results/experiments/filter_probe/filter_probe_shipped.json
    python tools/filter_probe.py models/policies/ec_informappo_distilled.pt --episodes 1000 \
        --filter-param margin_m=0.08 --filter-param uav_margin_m=0.15 --json ...   # a lighter filter

Scenes of the training range by default (seeds 5000 + k), so that the evaluation seeds stay untouched.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np
import torch

from flightgnn.env import BatchedEnv
from flightgnn.metrics import EpisodeStats, concat_stats, outcome_counts, write_json
from flightgnn.policy import load_policy
from flightgnn.reactive import ReactiveConfig, ReactiveController, obstacle_points, safety_filter


def filtered(obs: dict[str, np.ndarray], action: np.ndarray, gain: float, v_scale: float,
             shield: ReactiveController, points: tuple | None = None) -> np.ndarray:
    """The action (B, N, 3) with its velocity command projected by `shield`'s safety filter
    (`points`: `obstacle_points(obs, r)` when the caller has it)."""
    v = obs["ego"][..., 3:6].astype(np.float64)
    v_c = (action + gain * v) / (1.0 / v_scale + gain)
    v_f = safety_filter(obs, v_c, shield.cfg, shield.world, points)
    changed = np.linalg.norm(v_f - v_c, axis=-1, keepdims=True) > 1e-6
    law = np.clip(v_f / v_scale + gain * (v_f - v), -1.0, 1.0)
    return np.where(changed, law, action).astype(np.float32)


def parse_filter_params(items: list[str]) -> dict:
    """`NAME=VALUE` strings -> {ReactiveConfig field: value of the field's type}; a clear error for a bad one."""
    fields, params = {f.name for f in dataclasses.fields(ReactiveConfig)}, {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or name not in fields:
            raise SystemExit(f"--filter-param {item!r}: expected NAME=VALUE with NAME a ReactiveConfig field")
        if name in params:
            raise SystemExit(f"--filter-param {name} given twice")
        kind = type(getattr(ReactiveConfig(), name))
        try:
            if kind is bool:
                params[name] = {"true": True, "1": True, "false": False, "0": False}[value.lower()]
            else:
                params[name] = kind(value)
        except (KeyError, ValueError):
            raise SystemExit(f"--filter-param {item!r}: {value!r} is not a {kind.__name__}") from None
    return params


def fly(checkpoint: Path, use_filter: bool, episodes: int, seed: int, num_envs: int = 50,
        filter_params: dict | None = None) -> dict:
    """The student's metrics on `episodes` hard scenes from `seed`, and its collision events; the filter is
    the reactive controller's with `filter_params` (ReactiveConfig fields) changed."""
    if episodes % num_envs:
        raise SystemExit(f"--episodes {episodes} must be a multiple of the {num_envs} scenes flown at once")
    policy, teacher = load_policy(checkpoint), ReactiveController()
    shield = ReactiveController(dataclasses.replace(teacher.cfg, **(filter_params or {})))
    gain = float(getattr(policy.actor, "velocity_gain", 0.0))
    if not gain:
        raise SystemExit(f"{checkpoint}: its actor does not command a velocity ([model] velocity_gain)")
    world, v_scale = teacher.world, float(policy.actor.vel_scale)
    stats, events = [], []
    with BatchedEnv("hard", num_envs=num_envs) as env:
        for start in range(seed, seed + episodes, num_envs):
            obs = env.reset(seed=start)
            policy.reset(num_envs)
            teacher.reset(num_envs)
            for t in range(world.time.episode_steps):
                action = policy(obs)
                teacher(obs)  # advances its memory (stall clock, escapes) along the flight flown
                points = obstacle_points(obs, world.uav.radius_m)
                if use_filter:
                    action = filtered(obs, action, gain, v_scale, shield, points)
                _, clearance, is_uav, _ = points
                nearest = clearance.argmin(-1)[..., None]
                speed = np.linalg.norm(obs["ego"][..., 3:6], axis=-1)
                escaping = teacher.escaping
                obs, _, _, info = env.step(action)
                for b, i in zip(*np.nonzero(info.collision_events)):
                    c = float(np.take_along_axis(clearance, nearest, -1)[b, i, 0])
                    events.append({"scene_seed": start + int(b), "uav": int(i), "step": t,
                                   "nearest_is_uav": bool(np.take_along_axis(is_uav, nearest, -1)[b, i, 0]),
                                   "clearance_before_m": c if np.isfinite(c) else None,
                                   "speed_m_s": float(speed[b, i]), "teacher_escaping": bool(escaping[b, i])})
            ep = info.episodes
            stats.append(EpisodeStats(ep.returns, ep.collisions, ep.arrived, ep.scene_seeds))
    return {"filter": use_filter, **outcome_counts(concat_stats(stats)), "collision_events": events}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint", type=Path)
    ap.add_argument("--episodes", type=int, default=600)
    ap.add_argument("--seed", type=int, default=5000, help="first scene seed (default: the training range)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--filter-param", action="append", default=[], metavar="NAME=VALUE",
                    help="a ReactiveConfig field of the filter, e.g. margin_m=0.04 (repeatable)")
    ap.add_argument("--modes", nargs="+", choices=("off", "on"), default=["off", "on"])
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    params = parse_filter_params(args.filter_param)
    torch.set_num_threads(args.threads)
    out = {"checkpoint": str(args.checkpoint), "scenario": "hard", "seed": args.seed, "episodes": args.episodes,
           "filter_params": params if "on" in args.modes else {}, "runs": []}
    for use_filter in (mode == "on" for mode in args.modes):
        row = fly(args.checkpoint, use_filter, args.episodes, args.seed, filter_params=params)
        print(f"filter {'on ' if use_filter else 'off'} success {row['success_rate']:.4f}, collisions "
              f"{row['collision_rate']:.4f} ({row['not_arrived']} not arrived, {row['collided']} collided of "
              f"{row['uav_flights']})", flush=True)
        out["runs"].append(row)
    for row in out["runs"]:
        for e in row["collision_events"]:
            print(f"collision (filter {'on' if row['filter'] else 'off'})", e)
    if args.json:
        write_json(args.json, out)


if __name__ == "__main__":
    main()
