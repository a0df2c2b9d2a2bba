"""Probes of PPO's greedy plateau on a ladder rung (issue 11): does exploration noise change whether a flight
collides, and is there a way up from the plateau policy towards an avoiding one?

    python tools/plateau_probe.py contrast --rung one-box --json OUT.json
    python tools/plateau_probe.py blend --rung one-uav-easy --checkpoint runs/ladder/X/final.pt --json OUT.json
    python tools/plateau_probe.py advantages --run runs/ladder/one-uav-easy__encoder__1000k --json OUT.json
    python tools/plateau_probe.py predictability --run runs/ladder/one-uav-easy__encoder__1000k --json OUT.json
    python tools/plateau_probe.py one-scene --rung one-box --json OUT.json

`contrast` flies the greedy controller on the rung's 200 evaluation scenes, six times per scene with one kind
of noise on its actions (white; held for k steps; AR(1)), and reports the share of scenes whose flights
disagree about colliding: the contrast a policy gradient at greedy could learn from.
`blend` flies (1 - a) * policy + a * reactive controller, as it is and with the exploration noise of PPO
(std 0.6), for a in 0 ... 1: how the return changes on the line from the plateau policy to the teacher.
`advantages` collects PPO rollouts with a ladder run's last checkpoint (actor, critic, value norm) and asks
whether the advantages of the UAV-steps 3-20 steps before a collision carry the direction of the noise that
would have avoided it: the correlation of A with the noise away from the nearest box (sideways to the
velocity) and with braking, beside |A| there (the GAE return minus the critic's value: how far the critic
missed what followed).
`predictability` fits fresh networks offline (the run's graph critic, and a flat MLP) on whole episodes of
that policy: can anything read from the observation that a collision is coming (AUC / average precision of
"a collision event within 20 steps")?
`one-scene` trains the encoder variant on a single fixed scene where flying straight collides, then flies it
with the boxes hidden from the actor: does PPO learn avoidance there, and through which inputs?
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from flightgnn.controllers import get_controller, greedy
from flightgnn.evaluate import EVAL_SEED_BASE, evaluate, run_episodes
from flightgnn.policy import load_policy

import ladder  # tools/ladder.py: the rungs

NOISES = (("white", 0.6, 0), ("hold", 0.3, 10), ("hold", 0.5, 10), ("hold", 0.3, 20), ("ar", 0.3, 0.95),
          ("ar", 0.5, 0.95))
ALPHAS = (0.0, 0.05, 0.1, 0.2, 0.4, 1.0)


class NoisyGreedy:
    """Greedy plus noise of std `std`: white, held for `param` steps ("hold"), or AR(1) with rho `param`."""

    def __init__(self, kind: str, std: float, param: float, seed: int):
        self.kind, self.std, self.param = kind, std, param
        self.rng = np.random.default_rng(seed)

    def reset(self, num_envs: int) -> None:
        self.z, self.t = None, 0

    def __call__(self, obs: dict) -> np.ndarray:
        u = greedy(obs)
        xi = self.rng.standard_normal(u.shape)
        if self.kind == "white" or self.z is None:
            self.z = xi
        elif self.kind == "hold" and self.t % self.param == 0:
            self.z = xi
        elif self.kind == "ar":
            self.z = self.param * self.z + np.sqrt(1.0 - self.param ** 2) * xi
        self.t += 1
        return np.clip(u + self.std * self.z, -1.0, 1.0)


class Blend:
    """(1 - a) * policy + a * reactive, plus white noise of std `std`, clipped."""

    def __init__(self, policy, a: float, std: float, seed: int = 0):
        self.policy, self.a, self.std = policy, a, std
        self.reactive = get_controller("reactive")
        self.rng = np.random.default_rng(seed)

    def reset(self, num_envs: int) -> None:
        self.reactive.reset(num_envs)
        if hasattr(self.policy, "reset"):
            self.policy.reset(num_envs)

    def __call__(self, obs: dict) -> np.ndarray:
        u = (1.0 - self.a) * self.policy(obs) + self.a * self.reactive(obs)
        return np.clip(u + self.std * self.rng.standard_normal(u.shape), -1.0, 1.0)


def contrast(rung: str, episodes: int = 200, draws: int = 6) -> list[dict]:
    scenario, overrides = ladder.RUNGS[rung]
    rows = []
    for kind, std, param in NOISES:
        collided, arrived = [], []
        for k in range(draws):
            stats, _ = run_episodes(NoisyGreedy(kind, std, param, k), scenario, episodes, seed=EVAL_SEED_BASE,
                                    num_envs=min(100, episodes), **overrides)
            collided.append(stats.collisions.reshape(episodes, -1) > 0)
            arrived.append(stats.arrived.reshape(episodes, -1))
        c, a = np.stack(collided), np.stack(arrived)  # (draws, episodes, UAVs)
        p = c.mean(axis=0)
        rows.append({"noise": kind, "std": std, "param": param, "collision_rate": float(c.mean()),
                     "arrival_rate": float(a.mean()), "success_rate": float((a & ~c).mean()),
                     "mixed_scene_share": float(((p > 0) & (p < 1)).mean())})
        print(rows[-1], flush=True)
    return rows


def blend(rung: str, checkpoint: str, episodes: int = 200) -> list[dict]:
    scenario, overrides = ladder.RUNGS[rung]
    policy = load_policy(checkpoint)
    rows = []
    for std in (0.0, 0.6):
        for a in ALPHAS:
            m = evaluate(Blend(policy, a, std), scenario, episodes, seed=EVAL_SEED_BASE,
                         num_envs=min(100, episodes), **overrides)
            rows.append({"alpha": a, "noise_std": std, **{k: m[k] for k in (
                "success_rate", "collision_rate", "arrival_rate", "avg_reward")}})
            print(rows[-1], flush=True)
    return rows


def _trainer_at(run: Path):
    """A Trainer holding a ladder run's last checkpoint (not trained further), and a list that collects each
    control step's collision events (B, N) as its rollouts fly."""
    from flightgnn.train import Trainer, TrainConfig

    cfg = TrainConfig.from_dict(json.loads((run / "config.json").read_text()))
    trainer = Trainer(cfg, run / "probe", progress=False, tensorboard=False, log=lambda m: None)
    trainer.restore(run / "last.pt")
    events: list[np.ndarray] = []
    step = trainer._env_step

    def recording(action):
        out = step(action)
        events.append(out[3].collision_events > 0)
        return out

    trainer._env_step = recording
    return trainer, events


def _ahead(crashed: torch.Tensor, ends: torch.Tensor, first: int, last: int) -> torch.Tensor:
    """[T, B, N] bool: a collision event first..last steps after t, within t's episode."""
    ends = ends[..., None].expand_as(crashed) if ends.dim() == 2 else ends
    out = torch.zeros_like(crashed)
    for t in range(crashed.shape[0]):
        alive = torch.ones_like(crashed[0])
        for k in range(1, last + 1):
            if t + k >= crashed.shape[0]:
                break
            alive = alive & ~ends[t + k - 1]
            if k >= first:
                out[t] |= alive & crashed[t + k]
    return out


def advantages(run: Path, rollouts: int = 20) -> dict:
    trainer, events = _trainer_at(run)
    cols = {k: [] for k in ("adv", "away", "brake", "ahead")}
    for _ in range(rollouts):
        events.clear()
        ro = trainer.collect()
        crashed = torch.from_numpy(np.stack(events))
        adv, _ = trainer.advantages(ro)
        obs = [ro.obs[k] for k in ("ego", "nodes", "edges", "mask")]
        with torch.no_grad():
            mean, log_std = trainer.actor.dist(*obs)
        eps = (ro.actions - mean) / log_std.exp()  # the standard-normal noise each action was drawn with
        nodes, mask = ro.obs["nodes"], ro.obs["mask"]
        dist = nodes[..., 4:7].norm(dim=-1).masked_fill(~((nodes[..., 1] > 0.5) & mask), float("inf"))
        j = dist.argmin(-1)
        to_box = torch.gather(nodes[..., 4:7], -2, j[..., None, None].expand(j.shape + (1, 3))).squeeze(-2)
        seen = torch.isfinite(dist.min(-1).values)
        v = ro.obs["ego"][..., 3:6]
        v_hat = v / (v.norm(dim=-1, keepdim=True) + 1e-9)
        away = -to_box - (-to_box * v_hat).sum(-1, keepdim=True) * v_hat
        away = away / (away.norm(dim=-1, keepdim=True) + 1e-9)
        cols["adv"].append(adv[seen])
        cols["away"].append((eps * away).sum(-1)[seen])
        cols["brake"].append(-(eps * v_hat).sum(-1)[seen])
        cols["ahead"].append(_ahead(crashed, ro.ends, 3, 20)[seen])
    c = {k: torch.cat(v).detach().numpy() for k, v in cols.items()}
    out = {"run": str(run), "rollouts": rollouts}
    for name, m in (("collision_3_to_20_steps_ahead", c["ahead"]), ("box_seen_no_collision_ahead", ~c["ahead"])):
        a = c["adv"][m]
        out[name] = {"uav_steps": int(m.sum()), "mean_abs_advantage": float(np.abs(a).mean()),
                     "corr_advantage_noise_away_from_box": float(np.corrcoef(a, c["away"][m])[0, 1]),
                     "corr_advantage_noise_braking": float(np.corrcoef(a, c["brake"][m])[0, 1])}
    print(json.dumps(out, indent=1), flush=True)
    return out


def _auc(y: np.ndarray, score: np.ndarray) -> tuple[float, float]:
    """(ROC AUC, average precision) of scores for binary labels."""
    rank = np.empty(len(score))
    rank[np.argsort(score)] = np.arange(1, len(score) + 1)
    pos = y.astype(bool)
    n1, n0 = pos.sum(), (~pos).sum()
    auc = (rank[pos].sum() - n1 * (n1 + 1) / 2) / (n1 * n0)
    hits = y[np.argsort(-score)].astype(float)
    precision = np.cumsum(hits) / np.arange(1, len(hits) + 1)
    return float(auc), float((precision * hits).sum() / hits.sum())


class _FlatMLP(torch.nn.Module):
    """A plain MLP on the padded observation (ego | nodes | edges | mask, positions over 2 m)."""

    def __init__(self, slots: int):
        super().__init__()
        from flightgnn.observation import F_EDGE, F_EGO, F_NODE

        width = F_EGO + slots * (F_NODE + F_EDGE + 1)
        self.net = torch.nn.Sequential(torch.nn.Linear(width, 256), torch.nn.ReLU(), torch.nn.Linear(256, 256),
                                       torch.nn.ReLU(), torch.nn.Linear(256, 1))

    def forward(self, ego, nodes, edges, mask):
        lead = ego.shape[:-1]
        x = torch.cat([ego / 2.0, (nodes / 2.0).reshape(lead + (-1,)), (edges / 2.0).reshape(lead + (-1,)),
                       mask.float()], dim=-1)
        return self.net(x).squeeze(-1)


def predictability(run: Path, batches: int = 6, epochs: int = 8) -> dict:
    import dataclasses

    from flightgnn.nets import build_critic

    trainer, events = _trainer_at(run)
    episode_rollouts = trainer.world.time.episode_steps // trainer.cfg.rollout_steps
    sets, per_flight = [], []
    for _ in range(batches):  # each batch: whole episodes of every slot
        obs, crashed, ends = [], [], []
        for _ in range(episode_rollouts):
            events.clear()
            ro = trainer.collect()
            obs.append(ro.obs)
            crashed.append(torch.from_numpy(np.stack(events)))
            ends.append(ro.ends)
        o = {k: torch.cat([x[k] for x in obs]) for k in ("ego", "nodes", "edges", "mask")}
        y = _ahead(torch.cat(crashed), torch.cat(ends), 1, 20)
        per_flight.append(torch.cat(crashed).sum(0).flatten())  # collision events of each flight (B * N)
        t_len, b = y.shape[:2]
        sets.append(({k: v.reshape((t_len * b,) + v.shape[2:]) for k, v in o.items()}, y.reshape(t_len * b, -1)))
    test, train = sets[-1], sets[:-1]
    x = {k: torch.cat([s[0][k] for s in train]) for k in test[0]}
    y = torch.cat([s[1] for s in train]).float()
    torch.manual_seed(0)
    nets = {"graph critic (the run's network)": build_critic(dataclasses.replace(trainer.model_cfg, value_heads=1,
                                                                              critic_cost_to_go=False)),
            "flat MLP 2x256": _FlatMLP(trainer.model_cfg.num_slots)}
    out = {"run": str(run), "label": "a collision event within 20 steps", "train_uav_steps": int(y.numel()),
           "test_base_rate": float(test[1].float().mean())}
    events = torch.cat(per_flight).float()
    out["collision_events_per_colliding_flight"] = float(events[events > 0].mean())
    out["colliding_flights"] = float((events > 0).float().mean())
    keys = ("ego", "nodes", "edges", "mask")
    for name, net in nets.items():
        opt = torch.optim.Adam(net.parameters(), lr=1e-3)
        for _ in range(epochs):
            perm = torch.randperm(len(y))
            for i in range(0, len(y), 1024):
                idx = perm[i:i + 1024]
                logit = net(*(x[k][idx] for k in keys))
                loss = torch.nn.functional.binary_cross_entropy_with_logits(logit, y[idx])
                opt.zero_grad()
                loss.backward()
                opt.step()
        with torch.no_grad():
            score = net(*(test[0][k] for k in keys)).reshape(-1).numpy()
        auc, ap = _auc(test[1].reshape(-1).numpy(), score)
        out[name] = {"auc": auc, "average_precision": ap}
        print(name, out[name], flush=True)
    return out


def one_scene(rung: str, steps: int = 300_000, search: int = 200) -> dict:
    """PPO (encoder variant) on the first scene of the rung where greedy collides and the reactive controller
    does not; then that policy with and without the boxes in its observation."""
    import csv
    import shutil

    from flightgnn.config import load_scenario, load_world
    from flightgnn.env import BatchedEnv
    from flightgnn.scene import generate_scene
    from flightgnn.train import Stage, Trainer, load_train_config

    scenario, overrides = ladder.RUNGS[rung]
    cfg_s, world = load_scenario(scenario, **overrides), load_world()

    def fly(policy, scene) -> dict:
        with BatchedEnv(scenario, num_envs=1, **overrides) as env:
            obs = env.reset(scenes=[scene])
            if hasattr(policy, "reset"):
                policy.reset(1)
            done = np.zeros(1, bool)
            while not done.all():
                obs, _, done, info = env.step(policy(obs))
        e = info.episodes
        return {"return": float(e.returns.mean()), "collisions": int(e.collisions.sum()),
                "arrived": bool(e.arrived.all())}

    reactive = get_controller("reactive")
    for seed in range(search):
        scene = generate_scene(cfg_s, seed=seed, world=world)
        if fly(greedy, scene)["collisions"] and not fly(reactive, scene)["collisions"]:
            break
    else:
        raise SystemExit(f"no scene of seeds 0..{search - 1} where greedy collides and reactive does not")
    out_dir = Path("runs/probe_one_scene") / rung
    shutil.rmtree(out_dir, ignore_errors=True)
    cfg = load_train_config("ec-informappo", (Stage(scenario),), total_steps=steps, seed=seed, threads=2,
                            scenario_overrides=overrides, checkpoint_every_steps=10**12, scene_pool=1,
                            pool_refresh=0.0, **ladder.VARIANTS["encoder"])
    trainer = Trainer(cfg, out_dir, progress=False, tensorboard=False, log=lambda m: None)
    try:
        trainer.run()
    finally:
        trainer.close()
    policy = load_policy(out_dir / "final.pt")

    with (out_dir / "progress.csv").open() as f:
        rows = list(csv.DictReader(f))
    out = {"rung": rung, "scene_seed": seed, "steps": steps, "greedy": fly(greedy, scene),
           "reactive": fly(reactive, scene), "trained": fly(policy, scene),
           "trained_boxes_hidden": fly(ladder.BoxesHidden(policy), scene),
           "training_curve": {k: [float(r[k]) for r in rows] for k in ("step", "success_rate", "collision_rate")}}
    print(json.dumps({k: v for k, v in out.items() if k != "training_curve"}, indent=1), flush=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("probe", choices=["contrast", "blend", "advantages", "predictability", "one-scene"])
    ap.add_argument("--rung", default="one-box", choices=list(ladder.RUNGS))
    ap.add_argument("--checkpoint", help="the plateau policy (blend)")
    ap.add_argument("--run", type=Path,
                    help="a ladder run folder with last.pt and config.json (advantages, predictability)")
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--json", type=Path, required=True)
    args = ap.parse_args()
    if args.probe == "blend" and not args.checkpoint:
        ap.error("blend needs --checkpoint")
    if args.probe in ("advantages", "predictability") and not (args.run and (args.run / "last.pt").exists()):
        ap.error(f"{args.probe} needs --run, a ladder run folder with last.pt")
    if args.probe == "contrast":
        rows = contrast(args.rung, args.episodes)
    elif args.probe == "blend":
        rows = blend(args.rung, args.checkpoint, args.episodes)
    elif args.probe == "advantages":
        rows = advantages(args.run)
    elif args.probe == "predictability":
        rows = predictability(args.run)
    else:
        rows = one_scene(args.rung)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(rows, indent=1) + "\n")


if __name__ == "__main__":
    main()
