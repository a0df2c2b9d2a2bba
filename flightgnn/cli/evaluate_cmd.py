"""`flightgnn evaluate`: the paper's four metrics of checkpoints over seeded episodes (DESIGN §9, Table 3).

    flightgnn evaluate --checkpoint models/policies/ec_informappo_cl.pt --scenario hard --episodes 1000
    flightgnn evaluate --checkpoint a.pt b.pt --controller greedy --scenario easy medium hard \
        --json results.json --csv results.csv --plot figures/

Every (policy, scenario) pair is one entry, named "<policy>/<scenario>"; a single entry's JSON is the
metrics object itself, several entries' JSON is one object per entry keyed by name; the table prints each
row as its entry finishes. Episodes fly the scenes of seeds EVAL_SEED_BASE + k (disjoint from training
seeds), the same seeds for every policy.
--plot writes, per checkpoint, training curves from its run's CSV (reward, collision count and success
rate against environment steps, as the paper's Fig. 2) and a 3-D trajectory picture of one episode.
"""

from __future__ import annotations

import argparse
import csv
import io
from pathlib import Path

from flightgnn.cli import check_paths
from flightgnn.metrics import METRIC_KEYS
from flightgnn.paths import write_atomic


def add_arguments(p: argparse.ArgumentParser) -> None:
    from flightgnn.evaluate import EVAL_SEED_BASE

    p.add_argument("--checkpoint", nargs="*", type=Path, default=[], help="checkpoint file(s) (.pt)")
    p.add_argument("--controller", nargs="*", default=[], choices=("greedy", "hover"),
                   help="scripted controller(s) to score alongside")
    p.add_argument("--scenario", nargs="+", default=["hard"], help="easy | medium | hard (several allowed)")
    p.add_argument("--episodes", type=int, default=1000, help="seeded episodes per (policy, scenario)")
    p.add_argument("--seed", type=int, default=EVAL_SEED_BASE,
                   help="first scene seed (default: %(default)s, the evaluation seeds, disjoint from training's)")
    p.add_argument("--num-envs", type=int, default=100, help="episodes flown side by side")
    p.add_argument("--backend", default="mujoco", choices=("mujoco", "pybullet"), help="physics simulator")
    p.add_argument("--stochastic", action="store_true", help="sample actions instead of the Gaussian mean")
    p.add_argument("--vehicle-model", default="ideal", choices=("ideal", "arducopter"),
                   help="ideal: the trained point mass; arducopter: the actions fly through the bridge's reference "
                        "setpoints and the ArduCopter GUIDED response fitted to SITL (mujoco backend)")
    p.add_argument("--json", type=Path, help="write the metrics as JSON (its folder must exist)")
    p.add_argument("--csv", type=Path, help="write the metrics as CSV, one row per entry (its folder must exist)")
    p.add_argument("--plot", type=Path, metavar="DIR",
                   help="write training curves and a 3-D trajectory PNG into DIR (created if missing)")
    p.add_argument("--train-csv", type=Path, help="training log for --plot (default: next to the checkpoint)")
    p.add_argument("--threads", type=int, default=2, help="torch threads")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _policies(args):
    from flightgnn.controllers import get_controller
    from flightgnn.policy import load_policy

    out = [(ck.stem, load_policy(ck, deterministic=not args.stochastic), ck) for ck in args.checkpoint]
    out += [(name, get_controller(name), None) for name in args.controller]
    if not out:
        raise ValueError("give at least one --checkpoint or --controller")
    return out


def run(args: argparse.Namespace) -> int:
    check_paths(args, read=["checkpoint", "train_csv"], write=["json", "csv"], write_dirs=["plot"])
    import torch

    from flightgnn.evaluate import evaluate
    from flightgnn.metrics import NAME_WIDTH, table_header, table_row, write_json

    torch.set_num_threads(args.threads)
    results: dict[str, dict] = {}
    policies = _policies(args)
    width = max(NAME_WIDTH, *(len(f"{name}/{scenario}") for name, _, _ in policies for scenario in args.scenario))
    print(table_header(width), flush=True)
    for name, policy, ck in policies:
        for scenario in args.scenario:
            m = evaluate(policy, scenario, args.episodes, seed=args.seed, num_envs=args.num_envs,
                         backend=args.backend, progress=not args.no_progress, vehicle_model=args.vehicle_model)
            m.update(policy=name, scenario=str(scenario), first_seed=args.seed, backend=args.backend,
                     vehicle_model=args.vehicle_model,
                     checkpoint=str(ck) if ck else None,
                     trained_steps=policy.meta["step"] if ck else None)
            results[f"{name}/{scenario}"] = m
            print(table_row(f"{name}/{scenario}", m, width), flush=True)
    if args.json:
        write_json(args.json, next(iter(results.values())) if len(results) == 1 else results)
        print(f"wrote {args.json}")
    if args.csv:
        _write_csv(args.csv, results)
        print(f"wrote {args.csv}")
    if args.plot:
        for name, policy, ck in policies:
            for path in _plots(args, name, policy, ck, args.seed):
                print(f"wrote {path}")
    return 0


def _write_csv(path: Path, results: dict[str, dict]) -> None:
    fields = ["name", "policy", "scenario", *METRIC_KEYS, "episode_success_rate", "arrival_rate",
              "success_rate_ci95", "collision_rate_ci95", "avg_reward_ci95", "avg_collision_count_ci95"]
    text = io.StringIO(newline="")
    w = csv.DictWriter(text, fieldnames=fields, extrasaction="ignore")
    w.writeheader()
    for name, m in results.items():
        w.writerow({"name": name, **{k: (f"{v[0]:.6g}..{v[1]:.6g}" if isinstance(v, (tuple, list)) else v)
                                     for k, v in m.items()}})
    write_atomic(path, text.getvalue())


def _plots(args, name: str, policy, ck: Path | None, seed: int) -> list[Path]:
    from flightgnn.evaluate import run_episodes
    from flightgnn.metrics import summarize, title_metrics
    from flightgnn.render import plot_flight_png
    from flightgnn.scene import generate_scene

    out = []
    if ck is not None:
        log = args.train_csv or _find_training_csv(ck)
        if log is not None:
            out.append(plot_training_curves(log, args.plot / f"{name}_training.png", title=name))
        else:
            print(f"{name}: no training CSV found next to {ck} (use --train-csv); skipping curves")
    scenario = args.scenario[-1]
    if hasattr(policy, "reset"):
        policy.reset(1)
    stats, tracks = run_episodes(policy, scenario, 1, seed=seed, num_envs=1, record_positions=True,
                                 backend=args.backend, vehicle_model=args.vehicle_model)
    scene = generate_scene(scenario, seed=int(stats.scene_seeds[0]))
    title = f"{name} on {scenario} seed {int(stats.scene_seeds[0])}: {title_metrics(summarize(stats))}"
    out.append(plot_flight_png(scene, args.plot / f"{name}_{scenario}_trajectory.png", {name: tracks[0]}, title))
    return out


def _find_training_csv(ck: Path) -> Path | None:
    """A training log beside checkpoint `ck`: a CSV with a `step` column (not, e.g., an evaluation's CSV)."""
    for cand in (ck.with_suffix(".csv"), ck.parent / "progress.csv", ck.with_name(ck.stem + "_progress.csv")):
        if cand.exists():
            with cand.open() as f:
                if "step" in next(csv.reader(f), []):
                    return cand
    return None


def plot_training_curves(csv_path: Path, png_path: Path, title: str = "") -> Path:
    """Reward, collision count and success rate of the training episodes against environment steps
    (the paper's Fig. 2), with curriculum stage changes marked (and the runs of a chain: a `phase` column,
    tools/assemble_policy.py); from a run's progress.csv."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from flightgnn.render import save_figure

    with Path(csv_path).open() as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise ValueError(f"{csv_path}: no rows to plot")
    steps = [int(r["step"]) / 1e6 for r in rows]
    panels = (("ep_reward", "average episode reward per UAV"), ("avg_collision_count", "collisions per episode"),
              ("success_rate", "success rate"))
    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    stage = [(r["scenario"], r.get("phase")) for r in rows]
    changes = [steps[i] for i in range(1, len(rows)) if stage[i] != stage[i - 1]]
    for ax, (key, label) in zip(axes, panels):
        ax.plot(steps, [float(r[key]) for r in rows], lw=1.2)
        for x in changes:
            ax.axvline(x, color="grey", ls="--", lw=0.8)
        ax.set_xlabel("environment steps [M]")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    fig.suptitle(f"{title} training ({' -> '.join(dict.fromkeys(r['scenario'] for r in rows))})")
    return save_figure(fig, png_path)
