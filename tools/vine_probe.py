"""What the vine's branch pairs say at a PPO checkpoint (flightgnn.vine).

    python tools/vine_probe.py RUN_FOLDER_OR_CHECKPOINT --rung one-uav-easy --hold 1 10 --json out.json

The checkpoint's policy flies `--envs` training-like scenes of the rung with its exploration noise; every
`--every` steps, from every UAV within `--near` m of a box, wall or UAV, an antithetic pair is branched
(`--horizon` steps, the deviation held for `--hold` steps, common random numbers after it, bootstrapped by
the checkpoint's critic). Per clearance band and closing speed on the nearest thing it reports the correlation
of the + branch's advantage with its deviation's component away from that thing; on the states closing at
over 0.5 m/s within 0.5 m, how often both branches of a pair collide, neither, or one, and the advantage of
the branch that turned away.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from ladder import RUNGS  # noqa: E402

from flightgnn import vine  # noqa: E402
from flightgnn.env import BatchedEnv  # noqa: E402
from flightgnn.observation import OBSERVATION_KEYS  # noqa: E402
from flightgnn.train import Trainer, TrainConfig, to_torch  # noqa: E402

BANDS = ((0.0, 0.2), (0.2, 0.4), (0.4, 0.6), (0.6, 1.0))


def load_trainer(run: Path) -> Trainer:
    folder = run if run.is_dir() else run.parent
    ckpt = run / "last.pt" if run.is_dir() else run
    cfg = TrainConfig.from_dict(json.loads((folder / "config.json").read_text()))
    trainer = Trainer(cfg, Path(tempfile.mkdtemp(prefix="vine_probe_")), progress=False, tensorboard=False,
                      log=lambda s: None)
    trainer.restore(ckpt)
    return trainer


@torch.no_grad()
def probe(trainer: Trainer, rung: str, hold: int, envs: int = 80, horizon: int = 20, near_m: float = 1.0,
          every: int = 3, seed: int = 11) -> dict:
    scenario, overrides = RUNGS[rung]
    actor = trainer.actor
    policy = lambda o: actor.dist(*[o[k] for k in OBSERVATION_KEYS])  # noqa: E731
    value = lambda o: trainer._value(o, None)[0]  # noqa: E731
    episode = trainer.world.time.episode_steps
    noise = torch.Generator().manual_seed(seed)
    rows = []
    with BatchedEnv(scenario, num_envs=envs, **overrides) as env, \
            BatchedEnv(scenario, num_envs=2 * envs, **overrides) as branches:
        obs = env.reset(seed=seed)
        for t in range(episode - horizon - 1):
            o = to_torch(obs)
            mean, log_std = policy(o)
            log_std = log_std.expand_as(mean)
            clear, closing, away = vine.nearest(env)
            near = clear <= near_m
            if t % every == 0 and near.any():
                xi = torch.randn(mean.shape, generator=torch.Generator().manual_seed(t))
                before = env.ep_collisions.copy()
                vb = vine.branch(branches, env.snapshot(), list(env.slot_scenes), o, mean, log_std,
                                 torch.from_numpy(near), policy, value, horizon, trainer.cfg.ppo.gamma,
                                 torch.Generator().manual_seed(t), to_torch, hold=hold)
                hit = branches.ep_collisions - np.repeat(before, 2, axis=0) > 0
                along = (xi.numpy() * away).sum(-1)  # (B, N) the + deviation's component away from the thing
                for b, i in np.argwhere(near):
                    rows.append((float(vb.advantages[2 * b, i]), along[b, i], clear[b, i], closing[b, i],
                                 hit[2 * b, i], hit[2 * b + 1, i]))
            obs, _, _, _ = env.step((mean + log_std.exp() * torch.randn(mean.shape, generator=noise)).clamp(-1, 1).numpy())
    r = np.array(rows, dtype=float)
    adv, along, clear, closing, hit_plus, hit_minus = r.T
    bands = []
    for lo, hi in BANDS:
        for fast in (False, True):
            m = (clear >= lo) & (clear < hi) & ((closing > 0.5) == fast)
            if m.sum() > 20:
                bands.append({"clearance_m": [lo, hi], "closing_over_0.5_m_s": fast, "n": int(m.sum()),
                              "corr_adv_away": float(np.corrcoef(adv[m], along[m])[0, 1]),
                              "mean_abs_adv": float(np.abs(adv[m]).mean())})
    m = (clear < 0.5) & (closing > 0.5)
    out = {"rung": rung, "hold": hold, "horizon": horizon, "near_m": near_m, "states": len(r),
           "corr_adv_away": float(np.corrcoef(adv, along)[0, 1]), "bands": bands, "closing_pairs": {"n": 0}}
    if not m.any():
        return out
    away_hit = np.where(along > 0, hit_plus, hit_minus)[m]
    other_hit = np.where(along > 0, hit_minus, hit_plus)[m]
    away_adv = np.where(along > 0, adv, -adv)[m]
    out["closing_pairs"] = {
        "n": int(m.sum()),
        "both_collide": float((away_hit * other_hit).mean()),
        "neither": float(((1 - away_hit) * (1 - other_hit)).mean()),
        "away_avoids_other_hits": float(((away_hit == 0) & (other_hit == 1)).mean()),
        "away_hits_other_avoids": float(((away_hit == 1) & (other_hit == 0)).mean()),
        "mean_adv_away_branch": float(away_adv.mean()),
    }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run", type=Path, help="a PPO run folder (its last.pt) or a training checkpoint beside config.json")
    ap.add_argument("--rung", default="one-uav-easy", choices=list(RUNGS))
    ap.add_argument("--hold", type=int, nargs="+", default=[1, 10])
    ap.add_argument("--envs", type=int, default=80)
    ap.add_argument("--horizon", type=int, default=20)
    ap.add_argument("--near", type=float, default=1.0, help="branch from UAVs within this clearance [m]")
    ap.add_argument("--every", type=int, default=3, help="branch every k control steps")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    trainer = load_trainer(args.run)
    out = {"run": str(args.run), "probes": [probe(trainer, args.rung, h, envs=args.envs, horizon=args.horizon,
                                                  near_m=args.near, every=args.every) for h in args.hold]}
    for p in out["probes"]:
        c = p["closing_pairs"]
        if not c["n"]:
            print(f"hold {p['hold']}: {p['states']} near UAV-states, no closing state within 0.5 m")
            continue
        print(f"hold {p['hold']}: {p['states']} near UAV-states, corr(A, away) {p['corr_adv_away']:+.3f}; closing within "
              f"0.5 m ({c['n']}): both collide {c['both_collide']:.2f}, neither {c['neither']:.2f}, the away branch "
              f"alone avoids {c['away_avoids_other_hits']:.2f} (the reverse {c['away_hits_other_avoids']:.2f}), "
              f"mean A(away) {c['mean_adv_away_branch']:+.2f}")
        for b in p["bands"]:
            print(f"  clearance {b['clearance_m']}, closing > 0.5 m/s {b['closing_over_0.5_m_s']}: n {b['n']}, "
                  f"corr {b['corr_adv_away']:+.3f}, mean |A| {b['mean_abs_adv']:.2f}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
