"""How does a policy collide? Every collision event on the evaluation scenes, seen from the UAV's own
observation at the step that led to it (issue 11, diagnostics).

A learner whose collision rate holds at ~20 % while its success rises (RMATD3 on `one-uav-easy` and `easy`)
could be crashing head-on into boxes it saw late, grazing boxes it flies along, bumping into walls, or
touching the same box again and again; each asks for a different fix. For each event the probe reads the
observation before the step that touched: the nearest observed box or wall point (which kind, how far),
the UAV's speed towards it, whether the action flown already pointed away from it, how far the target was,
whether it was the flight's first event, and whether that UAV-flight still arrived. That observation is one
control step (0.05 s) before the contact, when turning can hardly help any more, so the probe also reads the
observation 5 and 10 steps before it (0.25 s, 0.5 s): how close the nearest thing was then, how fast the UAV
closed on it, and whether the action flown then pointed away. Closing over speed says how squarely it hit
(1: straight on).

    python tools/collision_probe.py runs/ladder/rmatd3__one-uav-easy__graph-split__3000k/final.pt \
        --rung one-uav-easy --episodes 200 --json results/experiments/collision_probe/graph_split_3000k.json
    python tools/collision_probe.py greedy --scenario easy --episodes 200
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from flightgnn.env import BatchedEnv
from flightgnn.evaluate import EVAL_SEED_BASE
from flightgnn.metrics import write_json
from flightgnn.reactive import obstacle_points

KINDS = ("uav", "box", "wall")  # the observation's node types that can be hit
HEAD_ON_M_S = 0.5  # closing faster than this on the nearest point: braking or turning was what it needed
LAGS = (5, 10)  # control steps before the contact (0.25 s, 0.5 s) at which the probe looks again


def nearest_contact(nodes: np.ndarray, mask: np.ndarray, radius_m: float) -> tuple[np.ndarray, ...]:
    """The observed UAV, box or wall of least clearance for each UAV: (kind (B, N) index into KINDS, -1 where
    none is in view; clearance (B, N), inf there; unit vector away from it (B, N, 3); closing rate
    -d|p_j - p_i|/dt (B, N)). nodes[..., :3] one-hot uav/box/wall, 4:7 p_j - p_i, 7:10 v_j - v_i, 13 the
    offset: to a box's or wall's nearest point (contact at one radius), to another UAV's centre (at two)."""
    clearance = obstacle_points({"nodes": nodes, "mask": mask}, radius_m)[1]  # (B, N, K), inf off the solids
    j = clearance.argmin(-1)[..., None]
    at = np.take_along_axis(nodes, j[..., None], axis=-2)[..., 0, :]  # (B, N, F_NODE)
    unit = at[..., 4:7] / (np.linalg.norm(at[..., 4:7], axis=-1, keepdims=True) + 1e-9)
    nearest = np.take_along_axis(clearance, j, -1)[..., 0]
    kind = np.where(np.isfinite(nearest), at[..., :3].argmax(-1), -1)
    return kind, nearest, -unit, -(unit * at[..., 7:10]).sum(-1)


def collision_events(policy, scenario: str, episodes: int, seed: int = EVAL_SEED_BASE, num_envs: int = 50,
                     **overrides) -> tuple[dict[str, np.ndarray], int, int]:
    """Fly `episodes` seeded episodes; returns (one array per feature over all collision events, UAV-flights
    flown, UAV-flights with at least one event). Features: `kind` (of the observed UAV, box or wall of least
    clearance: an index into KINDS, -1 for none in view), `clearance_m` (observed), `closing_m_s` (the rate
    its distance falls), `speed_m_s`, `action_away` (cosine of the action flown with the direction away from it),
    `target_m`, `first` (the flight's first event), `arrived` (that UAV-flight arrived by the episode's end),
    and for each lag k of LAGS `clearance_m_k`, `closing_m_s_k`, `action_away_k`: the same k steps earlier
    (of whatever was nearest then; nan before the episode's step k)."""
    num_envs = max(d for d in range(1, min(num_envs, episodes) + 1) if episodes % d == 0)  # whole batches
    lagged = [f"{name}_{k}" for k in LAGS for name in ("clearance_m", "closing_m_s", "action_away")]
    rows: dict[str, list] = {k: [] for k in ("kind", "clearance_m", "closing_m_s", "speed_m_s", "action_away",
                                              "target_m", "first", *lagged, "arrived")}
    flights = colliding = flown = 0
    with BatchedEnv(scenario, num_envs=num_envs, **overrides) as env:
        if hasattr(policy, "bind"):
            policy.bind(env)
        obs = env.reset(seed=seed)
        while flown < episodes:
            if hasattr(policy, "reset"):
                policy.reset(num_envs)
            events_so_far = np.zeros((num_envs, env.num_uavs), int)
            episode_rows: list[tuple] = []  # (b, i, features) until the episode's end says whether it arrived
            done = np.zeros(num_envs, bool)
            history: list[tuple[np.ndarray, ...]] = []  # (clearance, closing, cos_away) of each step so far
            while not done.all():
                action = np.asarray(policy(obs))
                kind, clearance, away, closing = nearest_contact(obs["nodes"], obs["mask"], env.world.uav.radius_m)
                vel = obs["ego"][..., 3:6]
                cos_away = (action * away).sum(-1) / (np.linalg.norm(action, axis=-1) + 1e-9)
                target = np.linalg.norm(obs["ego"][..., 0:3], axis=-1)
                history.append((clearance, closing, cos_away))
                obs, _, done_step, info = env.step(action)
                for b, i in zip(*np.nonzero(info.collision_events > 0)):
                    before = [float(history[-1 - k][f][b, i]) if len(history) > k else float("nan")
                              for k in LAGS for f in range(3)]
                    episode_rows.append((b, i, (int(kind[b, i]), float(clearance[b, i]), float(closing[b, i]),
                                                float(np.linalg.norm(vel[b, i])), float(cos_away[b, i]),
                                                float(target[b, i]), bool(events_so_far[b, i] == 0), *before)))
                events_so_far += info.collision_events
                arrived = info.arrived
                done = done | done_step
            for b, i, feats in episode_rows:
                for k, v in zip(list(rows)[:-1], feats):
                    rows[k].append(v)
                rows["arrived"].append(bool(arrived[b, i]))
            flights += num_envs * env.num_uavs
            colliding += int((events_so_far > 0).sum())
            flown += num_envs
    return {k: np.array(v) for k, v in rows.items()}, flights, colliding


def summarise(ev: dict[str, np.ndarray], flights: int, colliding: int) -> dict:
    """Shares and medians over the events and over each flight's first event."""
    first = ev["first"]
    out = {"uav_flights": flights, "colliding_flights": colliding, "events": int(first.size),
           "events_per_colliding_flight": float(first.size / colliding) if colliding else None}
    if not colliding:
        return out

    def describe(m: np.ndarray) -> dict:
        return {"n": int(m.sum()), **{f"{k}_share": float((ev["kind"][m] == i).mean()) for i, k in enumerate(KINDS)},
                "median_clearance_m": float(np.median(ev["clearance_m"][m])),
                "median_closing_m_s": float(np.median(ev["closing_m_s"][m])),
                "median_closing_over_speed": float(np.median(ev["closing_m_s"][m]
                                                             / np.maximum(ev["speed_m_s"][m], 1e-6))),
                "head_on_share": float((ev["closing_m_s"][m] > HEAD_ON_M_S).mean()),
                "median_speed_m_s": float(np.median(ev["speed_m_s"][m])),
                "action_away_share": float((ev["action_away"][m] > 0).mean()),
                "near_target_share": float((ev["target_m"][m] < 0.5).mean()),
                "arrived_share": float(ev["arrived"][m].mean()),
                **{f"{k}_steps_before": {"median_clearance_m": float(np.nanmedian(ev[f"clearance_m_{k}"][m])),
                                         "median_closing_m_s": float(np.nanmedian(ev[f"closing_m_s_{k}"][m])),
                                         "action_away_share": float(np.nanmean(ev[f"action_away_{k}"][m] > 0))}
                   for k in LAGS}}

    out["first_events"] = describe(first)
    out["repeat_events"] = describe(~first) if (~first).any() else None
    return out


def main() -> None:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from ladder import RUNGS
    from reward_terms import make_policy

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("policy", help="a controller name or a checkpoint")
    ap.add_argument("--scenario", default="easy")
    ap.add_argument("--rung", choices=list(RUNGS), help="fly this ladder rung (its scenario and UAV count)")
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    scenario, overrides = RUNGS[args.rung] if args.rung else (args.scenario, {})
    ev, flights, colliding = collision_events(make_policy(args.policy), scenario, args.episodes, **overrides)
    report = {"policy": args.policy, "scenario": scenario, "overrides": overrides, "episodes": args.episodes,
              **summarise(ev, flights, colliding)}
    print(report)
    if args.json:
        write_json(args.json, report)


if __name__ == "__main__":
    main()
