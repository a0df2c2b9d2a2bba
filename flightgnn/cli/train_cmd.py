"""`flightgnn train`: MAPPO training of EC-InforMAPPO / InforMAPPO / RMAPPO, optionally with curriculum,
and the off-policy baselines RMADDPG / RMATD3 (`flightgnn.offpolicy`, presets/offpolicy.toml).

    flightgnn train --algo ec-informappo --scenario hard --out runs/ec_hard
    flightgnn train --curriculum --stage-steps 3M,2M --total-steps 10M --out runs/ec_cl
    flightgnn train --curriculum plateau --out runs/ec_cl_plateau      # convergence-criterion stages
    flightgnn train --out runs/ec_cl --resume                          # continue from runs/ec_cl/last.pt
    flightgnn train --algo rmatd3 --scenario hard --out runs/rmatd3_hard  # off-policy (replay kept on resume)
    flightgnn train --algo rmatd3 --curriculum --out runs/rmatd3_cl     # off-policy through the curriculum
    flightgnn train --config flightgnn/presets/train_encoder.toml --scenario easy \
        --encoder-from runs/rmatd3_graph/final.pt --total-steps 5M --out runs/ec_easy  # RMATD3's encoder, then PPO
    flightgnn train --config flightgnn/presets/train_encoder.toml --scenario medium \
        --start-from runs/ec_easy/final.pt --total-steps 6M --out runs/ec_medium     # a curriculum stage as a run

Hyper-parameters come from `flightgnn/presets/train.toml` (or --config); curricula from
`presets/curriculum_<name>.toml`. With --resume the run's saved config is used (CLI overrides of the
step budget are allowed, so a finished run can be extended; --curriculum / --stage-steps replace its stages,
so a run on easy goes on into medium and hard).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

from flightgnn.cli import check_paths
from flightgnn.config import SCENARIOS


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--algo", default="ec-informappo",
                   choices=("ec-informappo", "informappo", "rmappo", "rmaddpg", "rmatd3"), help="algorithm to train")
    p.add_argument("--scenario", default=None,
                   help="scenario without curriculum: easy | medium | hard | a .toml (default: hard)")
    p.add_argument("--curriculum", nargs="?", const="cl", default=None, metavar="NAME",
                   help="easy -> medium -> hard; NAME picks presets/curriculum_NAME.toml (default: cl, 3M/2M budgets)")
    p.add_argument("--stage-steps", default=None, metavar="B1,B2",
                   help="fixed budgets of the first stages, e.g. 3M,2M (the last stage runs to --total-steps)")
    p.add_argument("--total-steps", default=None, help="environment steps in all (e.g. 10M); preset default 10M")
    p.add_argument("--out", required=True, type=Path, help="run folder: checkpoints, progress.csv, tb/, config.json")
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.pt (same config)")
    p.add_argument("--config", default=None,
                   help="hyper-parameter TOML (default: presets/train.toml; rmaddpg/rmatd3: presets/offpolicy.toml)")
    p.add_argument("--seed", type=int, default=None, help="training seed (default: the preset's, 0)")
    p.add_argument("--num-envs", type=int, default=None, help="scenes stepped together (default: the preset's, 80)")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default from the preset: 2)")
    p.add_argument("--checkpoint-every", default=None, help="environment steps between checkpoints (e.g. 100k)")
    p.add_argument("--distill-rounds", type=int, default=None,
                   help="DAgger rounds of the preset's [distill] table (default: the preset's); with --resume, more "
                        "rounds continue a run whose distillation has ended")
    p.add_argument("--encoder-from", default=None, metavar="CKPT",
                   help="start the actor's graph encoder from this checkpoint's graph actor (e.g. an RMATD3 run's with "
                        "[model] graph_actor), head and critic fresh (with ppo.shared_encoder the critic reads that "
                        "encoder too); its steps count in --total-steps")
    p.add_argument("--start-from", default=None, metavar="CKPT",
                   help="start actor, critic and value normaliser from this MAPPO run's last.pt / final.pt (same "
                        "network; e.g. an easier scenario's run), fresh optimiser; its steps count in --total-steps")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (log lines only)")
    p.add_argument("--no-tensorboard", action="store_true", help="no TensorBoard logs (progress.csv is always written)")


def _stages(args):
    from flightgnn.train import Stage, load_curriculum, parse_steps, stages_from_budgets

    if args.stage_steps:
        return stages_from_budgets([parse_steps(s) for s in args.stage_steps.split(",") if s])
    if args.curriculum:
        return load_curriculum(args.curriculum)
    scenario = args.scenario or "hard"
    if scenario not in SCENARIOS and not scenario.endswith(".toml"):
        raise ValueError(f"unknown scenario {scenario!r}")
    return (Stage(scenario),)


def _new_curriculum(args: argparse.Namespace, cfg):
    """A resumed run's config with the stages that --curriculum / --stage-steps give, if given: e.g. a run on
    easy continued into medium and hard. The checkpoint's stage must be the new curriculum's stage of the same
    index (checked on restore), and the run's total must leave the last stage some steps."""
    if args.scenario is not None and [s.scenario for s in cfg.stages] != [args.scenario]:
        raise ValueError(f"--resume goes on with the run's own stages {[s.scenario for s in cfg.stages]}: --scenario "
                         f"{args.scenario} cannot change them (--curriculum or --stage-steps replace them)")
    if not (args.curriculum or args.stage_steps):
        return cfg
    stages = _stages(args)
    fixed = sum(s.steps or 0 for s in stages[:-1])
    if all(s.steps is not None for s in stages[:-1]) and cfg.total_steps <= fixed:
        raise ValueError(f"the new stages' budgets take {fixed:,} steps, the run's total is {cfg.total_steps:,}: "
                         f"nothing would be left for {stages[-1].scenario} (give a larger --total-steps)")
    print("--resume with new stages: " + ", ".join(f"{s.scenario} {s.steps:,}" if s.steps is not None else s.scenario
                                                   for s in stages[:-1])
          + f", {stages[-1].scenario} to step {cfg.total_steps:,}")
    return dataclasses.replace(cfg, stages=stages)


def _offpolicy_run(args: argparse.Namespace, overrides: dict) -> dict:
    from flightgnn import offpolicy

    saved = args.out / "config.json"
    if args.resume and saved.exists():
        cfg = offpolicy.OffPolicyConfig.from_dict(json.loads(saved.read_text()))
        cfg = _new_curriculum(args, dataclasses.replace(cfg, **{k: v for k, v in overrides.items() if v is not None}))
        print(f"resuming {args.out} with its saved config ({cfg.algo}, total {cfg.total_steps:,} steps)")
    else:
        cfg = offpolicy.load_offpolicy_config(args.algo, _stages(args), args.config, **overrides)
    print(f"train {cfg.algo}: {' -> '.join(s.scenario for s in cfg.stages)}; {cfg.total_steps:,} steps, "
          f"{cfg.num_envs} envs, one update "
          f"per {cfg.hp.env_steps_per_update} steps; out {args.out}", flush=True)
    return offpolicy.train(cfg, args.out, resume=args.resume, progress=not args.no_progress,
                           tensorboard=not args.no_tensorboard)


def _saved_algo(args: argparse.Namespace) -> str:
    saved = args.out / "config.json"
    return json.loads(saved.read_text()).get("algo", args.algo) if args.resume and saved.exists() else args.algo


def run(args: argparse.Namespace) -> int:
    check_paths(args, read=["config", "encoder_from", "start_from"], write_dirs=["out"])
    if args.resume and (args.encoder_from or args.start_from):
        raise ValueError("--resume goes on from the run's own last.pt: --encoder-from / --start-from start a new run")
    from flightgnn.nets import OFFPOLICY_ALGOS
    from flightgnn.train import TrainConfig, load_train_config, parse_steps, train

    overrides = {
        "total_steps": parse_steps(args.total_steps) if args.total_steps else None,
        "seed": args.seed, "num_envs": args.num_envs, "threads": args.threads,
        "checkpoint_every_steps": parse_steps(args.checkpoint_every) if args.checkpoint_every else None,
    }
    if _saved_algo(args) in OFFPOLICY_ALGOS:
        if args.encoder_from or args.start_from:
            raise ValueError("--encoder-from / --start-from start a MAPPO run (ec-informappo, informappo, rmappo)")
        row = _offpolicy_run(args, overrides)
        _report(row)
        return 0
    saved = args.out / "config.json"
    if args.resume and saved.exists():
        d = json.loads(saved.read_text())
        if args.distill_rounds is not None and d.get("distill"):  # before its checks (e.g. average_from < rounds)
            d["distill"]["rounds"] = args.distill_rounds
        cfg = TrainConfig.from_dict(d)
        cfg = _new_curriculum(args, dataclasses.replace(cfg, **{k: v for k, v in overrides.items() if v is not None}))
        print(f"resuming {args.out} with its saved config ({cfg.algo}, {len(cfg.stages)} stage(s), "
              f"total {cfg.total_steps:,} steps)")
    else:
        sources = {"encoder_from": args.encoder_from, "networks_from": args.start_from}
        sources = {k: str(Path(v).resolve()) if v else None for k, v in sources.items()}  # config.json's, for --resume
        cfg = load_train_config(args.algo, _stages(args), args.config, **sources, **overrides)
    if args.distill_rounds is not None:
        if cfg.distill is None:
            raise ValueError("--distill-rounds needs a config with a [distill] table (e.g. presets/train_distill.toml)")
        cfg = dataclasses.replace(cfg, distill=dataclasses.replace(cfg.distill, rounds=args.distill_rounds))
    stages = " -> ".join(f"{s.scenario}" + (f" {s.steps:,}" if s.steps else "") for s in cfg.stages)
    print(f"train {cfg.algo}: {stages}; {cfg.total_steps:,} steps, {cfg.num_envs} envs x {cfg.rollout_steps} "
          f"steps per update; out {args.out}", flush=True)
    row = train(cfg, args.out, resume=args.resume, progress=not args.no_progress,
                tensorboard=not args.no_tensorboard)
    _report(row)
    return 0


def _report(row: dict) -> None:
    if row:
        print(f"done at step {row['step']:,}: success {row['success_rate']:.3f}, collision rate "
              f"{row['collision_rate']:.3f}, reward {row['ep_reward']:.1f} ({row['scenario']}, training episodes)")
