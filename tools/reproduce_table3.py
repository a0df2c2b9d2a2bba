"""Reproduce the paper's Table 3: train every algorithm on every scenario, evaluate, write Markdown + JSON.

    python tools/reproduce_table3.py --out results/table3 [--budget 0.1] [--seeds 0 1 2] [--episodes 1000]

Algorithms (paper Table 3) and how each is trained, with the project's own trainers and presets:

    RMADDPG, RMATD3           flightgnn.offpolicy (presets/offpolicy.toml), one run per scenario
    RMAPPO, InforMAPPO,       flightgnn.train (presets/train.toml), one run per scenario
    EC-InforMAPPO
    EC-InforMAPPO-CL          easy -> medium -> hard on the convergence criterion (curriculum_plateau.toml)
    EC-InforMAPPO-CL-3M-2M    easy 3M, medium 2M, the rest on hard (curriculum_cl.toml, the paper's fixed budgets)

A curriculum run is one run (it ends on hard); its final policy is scored on every scenario. Every run
gets the paper's 10M environment steps times `--budget` (stage budgets and plateau caps scale alike),
rounded up to whole episode rounds so that it ends on an episode end and writes final.pt.

Resumable per run: OUT/runs/<algo>/<scenario>/seed<k>/ is a normal `flightgnn train` folder; a run with
final.pt is skipped, one with last.pt is resumed (`--resume` semantics), and finished evaluations are
cached as OUT/eval/<algo>__<scenario>__seed<k>__<episodes>.npz. Evaluation flies the same seeded scenes
(EVAL_SEED_BASE + k) for every policy; metrics pool the episodes of all training seeds, with Wilson /
normal 95 % intervals (flightgnn.metrics) and the per-seed success rates beside them.

Runs trained elsewhere: `--use NAME/SCENARIO=CHECKPOINT` (a curriculum algorithm: `--use NAME=CHECKPOINT`)
scores a finished checkpoint instead of training that run, e.g. a long run trained with `flightgnn train`
and the same presets. Its algorithm must match; the table reports the checkpoint's own step count and the
JSON names the file. Only with a single training seed. With `--given-only` nothing is trained: the table
holds the given checkpoints' cells (and runs already finished under OUT), and lists the other cells as not run.

Scripted controllers (`--controllers greedy reactive planner`) are flown on every scenario as rows of
their own, marked as controllers: they train nothing (the planner reads the scene, the others only the
observation), so they are references, not Table 3 algorithms. Their evaluations are cached like the rest.

The paper's numbers: DESIGN.md does not list Table 3, so no paper column is printed unless `--paper
FILE.json` supplies them as {"<algo>/<scenario>": {"success_rate": ..., ...}}.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import math
import sys
from pathlib import Path

import numpy as np

from flightgnn import offpolicy
from flightgnn.checkpoint import load_checkpoint
from flightgnn.config import SCENARIOS
from flightgnn.controllers import CONTROLLERS, get_controller
from flightgnn.evaluate import EVAL_SEED_BASE, run_episodes
from flightgnn.metrics import EpisodeStats, concat_stats, summarize, write_json
from flightgnn.policy import load_policy
from flightgnn.train import Stage, load_curriculum, load_train_config, parse_steps, stages_from_budgets
from flightgnn.train import train as train_mappo

PAPER_STEPS = 10_000_000
EPISODE_STEPS = 250
# name -> (trainer algo, curriculum: None | "plateau" | "3M-2M")
ALGORITHMS = {
    "RMADDPG": ("rmaddpg", None),
    "RMATD3": ("rmatd3", None),
    "RMAPPO": ("rmappo", None),
    "InforMAPPO": ("informappo", None),
    "EC-InforMAPPO": ("ec-informappo", None),
    "EC-InforMAPPO-CL": ("ec-informappo", "plateau"),
    "EC-InforMAPPO-CL-3M-2M": ("ec-informappo", "3M-2M"),
}
CURRICULUM_RUN = "curriculum"  # the scenario folder name of a curriculum run


# ---------------------------------------------------------------------------------------------- configs
def _round_up(steps: float, quantum: int) -> int:
    return max(quantum, int(math.ceil(steps / quantum)) * quantum)


def _scaled_stages(curriculum: str, budget: float, quantum: int) -> tuple[Stage, ...]:
    if curriculum == "3M-2M":
        return stages_from_budgets([_round_up(parse_steps(b) * budget, quantum) for b in ("3M", "2M")])
    scale = lambda s: None if s is None else _round_up(s * budget, quantum)  # noqa: E731
    return tuple(dataclasses.replace(s, steps=scale(s.steps), min_steps=scale(s.min_steps) if s.min_steps else 0)
                 for s in load_curriculum(curriculum))


def run_config(name: str, scenario: str, seed: int, budget: float, num_envs: int | None = None,
               scene_pool: int | None = None, threads: int | None = None):
    """The training config of one Table 3 run (scenario is ignored for a curriculum); num_envs, scene_pool
    and threads override the presets' when given."""
    algo, curriculum = ALGORITHMS[name]
    common = dict(seed=seed, num_envs=num_envs, scene_pool=scene_pool, threads=threads)
    if algo in offpolicy.OFFPOLICY_ALGOS:
        probe = offpolicy.load_offpolicy_config(algo, (Stage(scenario),), **common)
        total = _round_up(PAPER_STEPS * budget, probe.num_envs * EPISODE_STEPS)
        return offpolicy.load_offpolicy_config(algo, (Stage(scenario),), total_steps=total,
                                               checkpoint_every_steps=min(total, probe.checkpoint_every_steps),
                                               **common)
    probe = load_train_config(algo, (Stage(scenario),), **common)
    quantum = probe.num_envs * EPISODE_STEPS  # whole episode rounds (rollouts tile the episodes)
    total = _round_up(PAPER_STEPS * budget, quantum)
    stages = (Stage(scenario),) if curriculum is None else _scaled_stages(curriculum, budget, quantum)
    return load_train_config(algo, stages, total_steps=total,
                             checkpoint_every_steps=min(total, probe.checkpoint_every_steps), **common)


def _train(cfg, out: Path) -> None:
    fn = offpolicy.train if cfg.algo in offpolicy.OFFPOLICY_ALGOS else train_mappo
    fn(cfg, out, resume=True, progress=False, tensorboard=False, log=lambda s: print(f"  {s}", flush=True))


# ---------------------------------------------------------------------------------------------- evaluation
def _evaluate_cached(path: Path, checkpoint: Path | None, scenario: str, episodes: int,
                     controller: str | None = None) -> EpisodeStats:
    """Fly a checkpoint (or the named controller) over the evaluation seeds, cached in `path`."""
    if path.exists():
        d = np.load(path)
        return EpisodeStats(d["returns"], d["collisions"], d["arrived"], d["scene_seeds"])
    policy = get_controller(controller) if controller else load_policy(checkpoint)
    stats, _ = run_episodes(policy, scenario, episodes, seed=EVAL_SEED_BASE, num_envs=min(100, episodes))
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.npz")
    np.savez(tmp, returns=stats.returns, collisions=stats.collisions, arrived=stats.arrived,
             scene_seeds=stats.scene_seeds)
    tmp.replace(path)
    return stats


def parse_use(items: list[str], seeds: list[int]) -> dict[str, Path]:
    """--use NAME/SCENARIO=PATH (or NAME=PATH for a curriculum algorithm) -> {"NAME/SCENARIO" | "NAME": path},
    each checked: a known algorithm and scenario, an existing checkpoint of the matching trainer algo."""
    if items and len(seeds) != 1:
        raise ValueError("--use replaces a run, so it needs a single training seed (--seeds K)")
    use = {}
    for item in items:
        key, sep, path = item.partition("=")
        name, _, scenario = key.partition("/")
        if not sep or name not in ALGORITHMS:
            raise ValueError(f"--use {item!r}: expected NAME/SCENARIO=CHECKPOINT with NAME one of {list(ALGORITHMS)}")
        curriculum = ALGORITHMS[name][1] is not None
        if curriculum == bool(scenario) or (scenario and scenario not in SCENARIOS):
            form = "NAME=CHECKPOINT (one curriculum run)" if curriculum else f"NAME/SCENARIO with SCENARIO in {list(SCENARIOS)}"
            raise ValueError(f"--use {item!r}: {name} takes {form}")
        ck = load_checkpoint(path)  # CheckpointError names a missing or broken file
        if ck.get("algo") != ALGORITHMS[name][0]:
            raise ValueError(f"--use {item!r}: the checkpoint is {ck.get('algo')!r}, {name} is {ALGORITHMS[name][0]!r}")
        use[key] = Path(path)
    return use


def reproduce(out: Path, algos: list[str], scenarios: list[str], seeds: list[int], budget: float,
              episodes: int, num_envs: int | None = None, scene_pool: int | None = None,
              threads: int | None = None, paper: dict | None = None, use: dict[str, Path] | None = None,
              given_only: bool = False, controllers: tuple[str, ...] = ()) -> dict:
    """Train (or resume / skip) every run, evaluate, write OUT/table3.md and OUT/table3.json; returns the JSON.
    `use` ({"NAME/SCENARIO" or "NAME": checkpoint}, see `parse_use`) scores given checkpoints instead;
    `given_only` trains nothing and leaves out every cell without a given checkpoint or a finished run."""
    use = use or {}
    results: dict[str, dict] = {}
    not_run: list[str] = []
    for name in algos:
        curriculum = ALGORITHMS[name][1] is not None
        for scenario in scenarios:
            given = use.get(name if curriculum else f"{name}/{scenario}")
            if given is not None:
                cache = out / "eval" / f"{name}__{scenario}__given-{given.stem}__{episodes}.npz"
                per_seed = [_evaluate_cached(cache, given, scenario, episodes)]
                trained, extra = int(load_checkpoint(given)["step"]), {"checkpoint": str(given)}
                print(f"{name} {scenario}: scored the given checkpoint {given}", flush=True)
            else:
                per_seed = []
                run_dirs = [out / "runs" / name / (CURRICULUM_RUN if curriculum else scenario) / f"seed{seed}"
                            for seed in seeds]
                if given_only and not all((d / "final.pt").exists() for d in run_dirs):
                    not_run.append(f"{name}/{scenario}")
                    continue
                for seed, run_dir in zip(seeds, run_dirs):
                    if (run_dir / "final.pt").exists():
                        print(f"{name} {run_dir.parent.name} seed {seed}: finished, skipped", flush=True)
                    else:
                        cfg = run_config(name, scenario, seed, budget, num_envs, scene_pool, threads)
                        print(f"{name} {run_dir.parent.name} seed {seed}: training to {cfg.total_steps:,} steps "
                              f"in {run_dir}", flush=True)
                        _train(cfg, run_dir)
                    cache = out / "eval" / f"{name}__{scenario}__seed{seed}__{episodes}.npz"
                    per_seed.append(_evaluate_cached(cache, run_dir / "final.pt", scenario, episodes))
                trained = run_config(name, scenario, seeds[0], budget, num_envs, scene_pool).total_steps
                extra = {}
            m = summarize(concat_stats(per_seed))
            m.update(algorithm=name, scenario=scenario, seeds=list(seeds), budget=budget, trained_steps=trained,
                     per_seed_success_rate=[summarize(s)["success_rate"] for s in per_seed],
                     episodes_per_seed=episodes, first_eval_seed=EVAL_SEED_BASE, **extra)
            if paper and f"{name}/{scenario}" in paper:
                m["paper"] = paper[f"{name}/{scenario}"]
            results[f"{name}/{scenario}"] = m
    for name in controllers:
        for scenario in scenarios:
            cache = out / "eval" / f"controller-{name}__{scenario}__{episodes}.npz"
            m = summarize(_evaluate_cached(cache, None, scenario, episodes, controller=name))
            m.update(algorithm=f"{name} controller", scenario=scenario, controller=name, trained_steps=0,
                     per_seed_success_rate=[m["success_rate"]], episodes_per_seed=episodes,
                     first_eval_seed=EVAL_SEED_BASE)
            results[f"controller:{name}/{scenario}"] = m
            print(f"{name} controller {scenario}: flown", flush=True)
    write_json(out / "table3.json", results)
    (out / "table3.md").write_text(markdown(results, scenarios, budget, seeds, episodes, paper is not None, not_run))
    return results


# ---------------------------------------------------------------------------------------------- table
def _pct(m: dict, key: str) -> str:
    lo, hi = m[f"{key}_ci95"]
    return f"{100 * m[key]:.1f} ({100 * lo:.1f}–{100 * hi:.1f})"


def _num(m: dict, key: str, fmt: str) -> str:
    lo, hi = m[f"{key}_ci95"]
    return f"{m[key]:{fmt}} ± {(hi - lo) / 2:{fmt}}"


def markdown(results: dict, scenarios: list[str], budget: float, seeds: list[int], episodes: int,
             with_paper: bool, not_run: list[str] = ()) -> str:
    """Table 3 as Markdown: one table per scenario, one row per algorithm."""
    lines = [
        "# Table 3 (reproduction)",
        "",
        (f"Budget {budget:g} x the paper's 10M environment steps per trained run; " if any(
            "checkpoint" not in m and "controller" not in m for m in results.values())
         else "Given checkpoints only (trained steps per row); ")
        + f"training seeds {seeds}; "
        f"{episodes} evaluation episodes per seed (scene seeds {EVAL_SEED_BASE}+k, the same for every "
        f"algorithm), deterministic policies. Rates in % with 95 % Wilson intervals; means ± 95 % half-width. "
        f"Written {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC by `{' '.join(sys.argv)}`.",
        "",
    ]
    if not with_paper:
        lines += ["The paper's numbers are not listed in DESIGN.md, so no paper column is shown "
                  "(pass `--paper FILE.json` to add them).", ""]
    for scenario in scenarios:
        head = "| algorithm | success % | collision rate % | avg reward | avg collision count | trained steps | per-seed success % |"
        if with_paper:
            head += " paper success % | paper collision rate % |"
        lines += [f"## {scenario}", "", head, "|" + "---|" * (head.count("|") - 1)]
        for key, m in results.items():
            if m["scenario"] != scenario:
                continue
            row = (f"| {m['algorithm']} | {_pct(m, 'success_rate')} | {_pct(m, 'collision_rate')} | "
                   f"{_num(m, 'avg_reward', '.1f')} | {_num(m, 'avg_collision_count', '.2f')} | "
                   f"{'controller' if 'controller' in m else format(m['trained_steps'], ',')} | {', '.join(f'{100 * s:.1f}' for s in m['per_seed_success_rate'])} |")
            if with_paper:
                p = m.get("paper", {})
                row += "".join(f" {100 * p[k]:.1f} |" if k in p else " – |" for k in ("success_rate", "collision_rate"))
            lines.append(row)
        lines.append("")
    given = {k: m["checkpoint"] for k, m in results.items() if "checkpoint" in m}
    if given:
        lines += ["Scored from given checkpoints (`--use`; trained with `flightgnn train` and the same presets, "
                  "not by this run of the tool):", ""]
        lines += [f"- {k}: `{path}`" for k, path in given.items()] + [""]
    if any("controller" in m for m in results.values()):
        lines += ["Controller rows train nothing: `reactive` reads only the observation (with per-UAV memory), "
                  "`planner` reads the scene (privileged), `greedy` flies straight at the target "
                  "(flightgnn/controllers.py). References, not the paper's algorithms.", ""]
    if not_run:
        lines += [f"Not run (`--given-only`, no checkpoint given): {', '.join(not_run)}.", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=Path("results/table3"))
    p.add_argument("--budget", type=float, default=1.0, help="fraction of the paper's 10M steps per run")
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--episodes", type=int, default=1000, help="evaluation episodes per run and scenario")
    p.add_argument("--algos", nargs="+", default=list(ALGORITHMS), choices=list(ALGORITHMS))
    p.add_argument("--scenarios", nargs="+", default=list(SCENARIOS), choices=list(SCENARIOS))
    p.add_argument("--num-envs", type=int, default=None, help="scenes per run (default: each preset's)")
    p.add_argument("--scene-pool", type=int, default=None, help="pre-generated scenes per run (default: preset's 256)")
    p.add_argument("--threads", type=int, default=None,
                   help="torch threads per run (default: preset's 2; use 1 when the cores are shared)")
    p.add_argument("--paper", type=Path, help='the paper\'s numbers, {"<algo>/<scenario>": {"success_rate": ...}}')
    p.add_argument("--use", action="append", default=[], metavar="NAME[/SCENARIO]=CHECKPOINT",
                   help="score this finished checkpoint instead of training the run (repeatable)")
    p.add_argument("--given-only", action="store_true",
                   help="train nothing: score the --use checkpoints (and finished runs), list the other cells as not run")
    p.add_argument("--controllers", nargs="*", default=[], choices=[c for c in CONTROLLERS if c != "hover"],
                   help="scripted controllers flown as reference rows, e.g. greedy reactive planner (default: none)")
    args = p.parse_args(argv)
    if args.budget <= 0:
        p.error("--budget must be > 0")
    try:
        use = parse_use(args.use, args.seeds)
    except ValueError as exc:  # CheckpointError is a ValueError
        p.error(str(exc))
    paper = json.loads(args.paper.read_text()) if args.paper else None
    reproduce(args.out, args.algos, args.scenarios, args.seeds, args.budget, args.episodes, args.num_envs,
              args.scene_pool, args.threads, paper, use, args.given_only, tuple(args.controllers))
    print((args.out / "table3.md").read_text())
    print(f"wrote {args.out / 'table3.md'} and {args.out / 'table3.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
