"""The learning ladder: PPO from scratch on rungs of rising difficulty, per learner variant, to find where
learning breaks and what each change does (issue: "a learner that works").

    python tools/ladder.py --rungs tiny one-uav-easy --variants paper entropy encoder --steps 200k
    python tools/ladder.py --summary                 # the table of everything under results/ladder/
    python tools/ladder.py --references --rungs one-box one-uav-easy   # greedy and reactive on the rungs

Rungs (the world is never changed, only how many UAVs and boxes a scene has):
    tiny          1 UAV, no boxes      (fly across the arena and stop on the target)
    one-box       1 UAV, 1 box centred on its straight line (the one avoidance flying straight cannot skip)
    one-uav-easy  1 UAV, 15 boxes
    easy          5 UAVs, 15 boxes     (the paper's easy)
    medium        5 UAVs, 30 boxes
    hard          5 UAVs, 45 boxes
Variants change only what the paper leaves open (the network around the EC layer, exploration, epochs);
lr 3e-4, batch 4000, GAE 0.95, clip 0.2 and the reward stay as they are:
    paper    presets/train.toml as shipped
    entropy  + entropy bonus 0.01 (MAPPO/InforMARL's default)
    encoder  + InforMARL-style encoder: entity MLP with LayerNorm on node || ego, the ego beside the aggregate
    both     entropy + encoder
    mappo    both + MAPPO's/InforMARL's optimisation defaults: 15 epochs, 1 minibatch, Huber value loss (10)
    kl       both + target_kl 0.02 (an update stops its epochs once the policy has moved that far)
    lowstd   encoder, exploration noise std 0.2 instead of 0.6 (log_std_init -1.6); highstd: std 1.0 (0.0)
    lowstd-ent  lowstd + entropy bonus 0.01
    linear   encoder with an unbounded mean (no tanh; the env clips the action), CleanRL's continuous PPO
    linear-vfree  linear without the value clip (the critic may follow the sharp dips before a collision)
    nonorm   encoder without the entity MLP's LayerNorm: over node || ego it divides an obstacle's features
             by a spread that the target's distance (up to ~4 in scaled units) dominates
    ar09, ar095  encoder with temporally correlated exploration noise: AR(1) with rho 0.9 / 0.95 per
             UAV and axis (a deviation lasts ~10 / 20 steps, 0.5 / 1 s, instead of one)
    ar095-low  ar095 with the noise std of lowstd (0.2)
    ctg      encoder, and the critic also reads each UAV's cost-to-go through the scene (privileged, training
             only, flightgnn.cost_to_go): V can rank the states beside a box that the local graph cannot;
             ctg-both: with the entropy bonus too
    batch4x  encoder with 4x the paper's batch (320 scenes per update): a diagnostic, not a candidate (the batch
             is the paper's) — does the plateau lift when each update's gradient averages four times the flights?
    sde, sde10  encoder with generalised state-dependent exploration (gSDE): noise z(s) @ E, z the head's
             features, E ~ N(0, sigma^2) drawn once an episode / every 10 steps: a deviation that follows the
             state, consistent over a box's approach, and a sigma per feature that can shrink on the target
    repeat5  encoder, the policy deciding every 5 control steps and holding its action (frame skip: 4 decisions
             a second; a decision's noise moves a flight ~0.3 m over a second, and its effect is credited to it
             alone); rollouts of 50 decisions, so an update sees 80 x 250 control steps (repeat5-16: 16 scenes,
             the paper's 4000 control steps an update); evaluated holding its actions the same way
    mix25, mix50  encoder with a quarter / half of the noise's variance AR(1) (rho 0.95), the rest white:
             a slow drift (std 0.3 / 0.42) that can carry a flight past a box, beside the white noise
    gamma095 encoder with discount 0.95 instead of 0.99 (a 1 s horizon: the wait bonus's value falls from
             250 to 50, so a collision's -100 weighs more against arriving sooner, and returns vary less)
    stdhead  encoder with a state-dependent exploration std (a linear head on the encoding, zero at the
             start): noise can grow where a detour pays and shrink on the target
    dagger   not from scratch: 10 DAgger rounds from the reactive controller (their flights count in
             --steps), then PPO (5 critic-only updates first) with std 0.2 — does PPO keep avoidance once it
             has it? The result holds the distilled policy's figures beside the final ones
    from-distilled  the same question from a policy that does avoid: the shipped feed-forward student
             (models/policies/ec_informappo_distilled_ff.pt, 900k steps, counted), 2 DAgger rounds on the
             rung, then PPO; --steps must exceed 940k; from-distilled-lr3e-5 with a tenth of the paper's lr
    split-c  encoder, and the critic has a head of its own for the collision term (ppo.value_split: one value
             head and ValueNorm statistic per reward group, the groups' GAE summed for the policy)
    velocity encoder whose head commands a velocity v_c (over the terminal speed), tracked by the law
             a = clip(v_c / v_term + g (v_c - v)) with g = 1 (a 0.22 s time constant): PPO's Gaussian is over
             the command (std 0.2, 0.4 m/s), so the policy is a velocity field and its exploration is
             low-pass filtered by the law; velocity-g8: the reactive controller's gain 8/3, std 0.1
    shape10, shape30, shape100  encoder, and the learner's reward gains the potential-based shaping
             F = w (c(s) - gamma c(s')), c the cost-to-go through the scene (the ctg critic's input; w = 10, the
             movement term's weight, 30 or 100): a sideways step that shortens the way round pays in its own
             step's reward instead of only through a critic that has to learn it. Policy-invariant (Ng et al.
             1999); the flights' reward and the evaluation metrics stay the world's
    crash-end  encoder, and a UAV's collision event ends its return in the learner (GAE and bootstrap stop
             there; the flight goes on): a crash then costs -100 and everything the flight would still have
             earned, as in navigation tasks that end an episode on a crash; from-distilled(-lr3e-5)-crash-end likewise
    qgrad-lambda  encoder, and ppo.q_gradient = 1: a graph Q(s, a_i) fitted to the lambda-returns of the sampled
             actions (q_steps = 0), and the actor's mean also climbs dQ/da (an interpolated policy gradient): the
             action gradient that makes RMATD3's graph actor learn, beside PPO's clipped likelihood ratio
    qgrad, qgrad1  the same with Q fitted to 5-step / 1-step returns bootstrapped on the critic's V (less noise
             than the lambda-returns, so dQ/da can show an action's own effect) and eta = 10; qgrad-eta1: 5-step, eta = 1
    vine     encoder, and each update also flies antithetic branch pairs a = mu +- sigma xi from 200 of the
             rollout's states where the UAV is within 0.5 m of something, 20 steps each with the same later noise
             in both (flightgnn.vine; TRPO's vine with common random numbers): their return difference is the
             action's own effect, added to the surrogate, each branch sample weighing 10 rollout samples; the
             branch steps (up to 8,000 an update) count in --steps
    vine-hold10  vine within 0.6 m, the pair's deviation held for 10 steps (a 0.5 s manoeuvre, not one step's
             nudge); vine-closing-w10: within 0.8 m and closing on the nearest thing at over 0.5 m/s (where a
             collision is decided); encoder-then-vine: that, --extend-ed from the encoder's 300k run;
             encoder-then-vine-credit: that with every held step of a pair's manoeuvre a sample with its advantage
    vine-closing-tangent, encoder-then-vine-tangent  vine-closing-w10 / encoder-then-vine with the pair's
             deviation only across the direction to the nearest thing: a pair compares passing it on one side
             with the other, never braking with speeding up (does the caution come from braking?)
    repeat5-vine, repeat5-vine-closing  repeat5's decisions (every 5 control steps) with vine-hold10's /
             vine-closing-w10's branch pairs at them: the policy's own action is the 0.25 s manoeuvre
    wide     encoder at the shipped feed-forward student's widths (128): is it the network's capacity?
    frame    encoder reading the observation turned about z so that the target lies ahead, its action turned
             back (model.target_frame): a box ahead looks the same on every flight direction, so what one
             flight teaches about it holds on all of them
    shared   encoder with one graph encoder for actor and critic (ppo.shared_encoder): the value loss, which
             fits returns that hold every collision, trains the features the policy reads
    danger   encoder, and its encoder also feeds a head that predicts each UAV's danger over the next 10
             steps (the Table 1 safety ramp's largest value, 1 at a collision; ppo.aux_danger = 1): features for
             what is about to come near, learnt from the flights' own reward terms
    transplant, transplant-frozen  diagnostics (expert-taught weights: not pure RL): wide's network with the
             distilled feed-forward student's encoder, which reads the boxes, and a fresh head, trained on
             (or frozen): given box features, does PPO learn to use them? transplant-rmatd3(-frozen): the
             encoder of RMATD3's graph actor trained 4M steps on easy (learnt by RL alone) instead
    from-run encoder's network started from the final actor, critic and value normaliser of the PPO run folder
             --start-from RUN (e.g. one trained on an easier rung: a curriculum step); its steps are this part's
`--algo informappo` / `rmappo` runs the same variants for the baselines that share the code (the encoder
options apply to the graph networks only; for RMAPPO the "encoder" variants change nothing but the rest).
`--algo rmaddpg` / `rmatd3` runs the off-policy baselines from presets/offpolicy.toml, variants "paper" (the
preset) and "graph" (the encoder's EC graph actor, feed-forward, in place of their flat MLP + GRU): learners
whose actor follows a learned Q's action gradient instead of sampled returns' likelihood ratios;
"graph-noise03" is "graph" with exploration noise 0.3, "graph-split" "graph" with critics that have a head
of their own for the collision and for the safety term (offpolicy's reward_split), "graph-b128" "graph" with
128 sequences an update instead of 32 (four times the replay ratio: each stored step is trained ~40 times),
"graph-events" "graph" with a quarter of each batch drawn from windows that hold a collision event, and
"graph-events-is" that with the critics' loss importance-weighted back to the uniform replay;
"graph-after-events" is "graph" under its own name, to --extend a "graph-events" run on the uniform replay;
"graph-frame" is "graph" with its actor reading the target frame (model.target_frame; the critics read the world frame).
`--extend RUN_FOLDER` trains on from a shorter run of the same rung and variant (e.g. 1M -> 3M). A run
checkpoints every `--checkpoint-every` steps (250k; the off-policy learners without their replay, which is
refilled on resuming); one that was stopped (a session's end) goes on with the same command and `--resume`.
Each (rung, variant) trains `--steps` environment steps with one seed, then flies the deterministic policy
over `--episodes` evaluation seeds of its rung; the result (and the run's last training row) goes to
results/ladder/<rung>__<variant>__<steps>.json. Runs are cached: an existing JSON is not rerun (--force reruns).
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import time
from pathlib import Path

import numpy as np

from flightgnn import transfer
from flightgnn.checkpoint import load_checkpoint
from flightgnn.controllers import get_controller
from flightgnn.distill import DistillConfig
from flightgnn.evaluate import EVAL_SEED_BASE, evaluate, run_episodes
from flightgnn.metrics import summarize, write_json
from flightgnn.observation import BOX
from flightgnn.policy import load_policy
from flightgnn.train import Stage, Trainer, load_train_config, parse_steps

RUNGS = {
    "tiny": ("easy", {"num_uavs": 1, "num_obstacles": 0}),
    "one-box": ("easy", {"num_uavs": 1, "num_obstacles": 1, "boxes_on_path": 1}),
    "one-uav-easy": ("easy", {"num_uavs": 1}),
    "easy": ("easy", {}),
    "medium": ("medium", {}),
    "hard": ("hard", {}),
}
ENCODER = {"hidden": 64, "heads": 4, "log_std_init": -0.5, "entity_mlp": 64, "head_ego": True}
WIDE = {**ENCODER, "hidden": 128, "entity_mlp": 128}  # the shipped feed-forward student's widths
# branch pairs from states closing at > 0.5 m/s within 0.8 m, the deviation held 10 steps, each sample 10 rollout ones
VINE_CLOSING = {"model": ENCODER, "ppo_vine_states": 200, "ppo_vine_near_m": 0.8, "ppo_vine_coef": 10.0,
                "ppo_vine_hold": 10, "ppo_vine_closing_m_s": 0.5}
FROM_DISTILLED = {  # the shipped feed-forward student's network, 2 DAgger rounds on the rung, then PPO
    "model": {"hidden": 128, "heads": 4, "entity_mlp": 128, "head_ego": True, "log_std_init": -0.5},
    "distill": {"rounds": 2, "beta": [0.0], "init_from": "models/policies/ec_informappo_distilled_ff.pt"},
    "ppo_critic_warmup_updates": 5,
}
VARIANTS = {
    "paper": {},
    "entropy": {"ppo_ent_coef": 0.01},
    "encoder": {"model": ENCODER},
    "both": {"ppo_ent_coef": 0.01, "model": ENCODER},
    "mappo": {"ppo_ent_coef": 0.01, "model": ENCODER, "ppo_epochs": 15, "ppo_minibatches": 1, "ppo_huber_delta": 10.0},
    "kl": {"ppo_ent_coef": 0.01, "model": ENCODER, "ppo_target_kl": 0.02},
    "lowstd": {"model": {**ENCODER, "log_std_init": -1.6}},
    "lowstd-ent": {"ppo_ent_coef": 0.01, "model": {**ENCODER, "log_std_init": -1.6}},
    "linear": {"model": {**ENCODER, "squash": False}},
    "linear-vfree": {"model": {**ENCODER, "squash": False}, "ppo_value_clip": None},
    "nonorm": {"model": {**ENCODER, "entity_norm": False}},
    "ar09": {"model": ENCODER, "ppo_noise_correlation": 0.9},
    "ar095": {"model": ENCODER, "ppo_noise_correlation": 0.95},
    "ar095-low": {"model": {**ENCODER, "log_std_init": -1.6}, "ppo_noise_correlation": 0.95},
    "gamma095": {"model": ENCODER, "ppo_gamma": 0.95},
    "stdhead": {"model": {**ENCODER, "std_head": True}},
    "dagger": {"model": ENCODER, "distill": {"rounds": 10}, "ppo_critic_warmup_updates": 5},
    "from-distilled": FROM_DISTILLED,
    "from-distilled-lr3e-5": {**FROM_DISTILLED, "ppo_lr": 3e-5},
    "crash-end": {"model": ENCODER, "ppo_collision_terminal": True},
    "highstd": {"model": {**ENCODER, "log_std_init": 0.0}},
    "from-distilled-crash-end": {**FROM_DISTILLED, "ppo_collision_terminal": True},
    "from-distilled-lr3e-5-crash-end": {**FROM_DISTILLED, "ppo_lr": 3e-5, "ppo_collision_terminal": True},
    "mix25": {"model": ENCODER, "ppo_noise_correlation": 0.95, "ppo_noise_correlated_share": 0.25},
    "mix50": {"model": ENCODER, "ppo_noise_correlation": 0.95, "ppo_noise_correlated_share": 0.5},
    "ctg": {"model": {**ENCODER, "critic_cost_to_go": True}},
    "ctg-both": {"ppo_ent_coef": 0.01, "model": {**ENCODER, "critic_cost_to_go": True}},
    "batch4x": {"model": ENCODER, "num_envs": 320},
    "sde": {"model": {**ENCODER, "sde": True}},
    "sde10": {"model": {**ENCODER, "sde": True}, "ppo_sde_sample_every": 10},
    "repeat5": {"model": ENCODER, "action_repeat": 5},
    "repeat5-16": {"model": ENCODER, "action_repeat": 5, "num_envs": 16},
    "split-c": {"model": ENCODER, "ppo_value_split": ("collision",)},
    "shape10": {"model": ENCODER, "ppo_cost_to_go_shaping": 10.0},
    "shape30": {"model": ENCODER, "ppo_cost_to_go_shaping": 30.0},
    "shape100": {"model": ENCODER, "ppo_cost_to_go_shaping": 100.0},
    "velocity": {"model": {**ENCODER, "velocity_gain": 1.0, "log_std_init": -1.6}},
    "velocity-g8": {"model": {**ENCODER, "velocity_gain": 8 / 3, "log_std_init": -2.3}},
    "qgrad-lambda": {"model": ENCODER, "ppo_q_gradient": 1.0, "ppo_q_steps": 0},
    "qgrad": {"model": ENCODER, "ppo_q_gradient": 10.0, "ppo_q_steps": 5},
    "qgrad1": {"model": ENCODER, "ppo_q_gradient": 10.0, "ppo_q_steps": 1},
    "qgrad-eta1": {"model": ENCODER, "ppo_q_gradient": 1.0, "ppo_q_steps": 5},
    "vine": {"model": ENCODER, "ppo_vine_states": 200, "ppo_vine_coef": 10.0},
    "vine-hold10": {"model": ENCODER, "ppo_vine_states": 200, "ppo_vine_near_m": 0.6, "ppo_vine_coef": 10.0,
                    "ppo_vine_hold": 10},
    "wide": {"model": WIDE},
    "frame": {"model": {**ENCODER, "target_frame": True}},  # the encoder read in the target frame (yaw-equivariant)
    "shared": {"model": ENCODER, "ppo_shared_encoder": True},  # the critic's encoder is the actor's
    "danger": {"model": ENCODER, "ppo_aux_danger": 1.0},  # the actor's encoder also predicts the danger to come
    # diagnostics, not candidates: the distilled feed-forward student's encoder (expert-taught), a fresh head, then PPO
    "transplant": {"model": WIDE, "encoder_from": "models/policies/ec_informappo_distilled_ff.pt"},
    "transplant-frozen": {"model": WIDE, "encoder_from": "models/policies/ec_informappo_distilled_ff.pt",
                          "encoder_frozen": True},
    # encoder's network started from another PPO run's final networks and value normaliser (--start-from RUN)
    "from-run": {"model": ENCODER},
    # ... and the encoder of RMATD3's graph actor after 4M steps on easy (pure RL: Table 1's reward, no expert)
    "transplant-rmatd3": {"model": ENCODER, "encoder_from": "results/experiments/rmatd3_easy_graph_4000k/policy_4000k.pt"},
    "transplant-rmatd3-frozen": {"model": ENCODER, "encoder_frozen": True,
                                 "encoder_from": "results/experiments/rmatd3_easy_graph_4000k/policy_4000k.pt"},
    "vine-closing-w10": VINE_CLOSING,
    "encoder-then-vine": VINE_CLOSING,  # vine-closing-w10 on from the encoder's 300k run: --extend that run
    "encoder-then-vine-credit": {**VINE_CLOSING, "ppo_vine_credit_hold": True},  # every held step a sample
    "vine-closing-tangent": {**VINE_CLOSING, "ppo_vine_tangential": True},
    "encoder-then-vine-tangent": {**VINE_CLOSING, "ppo_vine_tangential": True},  # --extend the encoder's 300k run
    # decisions every 5 control steps (repeat5), branch pairs at them: a decision is the manoeuvre, held 2
    # decisions (10 control steps), 4 decisions (20 control steps) a branch
    "repeat5-vine": {"model": ENCODER, "action_repeat": 5, "ppo_vine_states": 200, "ppo_vine_near_m": 0.6,
                     "ppo_vine_coef": 10.0, "ppo_vine_hold": 2, "ppo_vine_horizon": 4},
    "repeat5-vine-closing": {**VINE_CLOSING, "action_repeat": 5, "ppo_vine_hold": 2, "ppo_vine_horizon": 4},
}
ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "results" / "ladder"
OFFPOLICY = ("rmaddpg", "rmatd3")
# the encoder variant's network as a deterministic actor (the off-policy learners' exploration noise is theirs)
GRAPH_ACTOR = {k: v for k, v in ENCODER.items() if k != "log_std_init"} | {"graph_actor": True}
OFFPOLICY_VARIANTS = {  # the off-policy learners' variants: the preset, or the EC graph actor in place of theirs
    "paper": {},
    "graph": {"model": GRAPH_ACTOR},
    # exploration noise 0.3 instead of 0.1: more action variety near the boxes for the critic's dQ/da to learn from
    "graph-noise03": {"model": GRAPH_ACTOR, "explore_noise": 0.3},
    # critics with a head of their own for the collision and for the safety term (offpolicy's reward_split)
    "graph-split": {"model": GRAPH_ACTOR, "reward_split": ("collision", "safety")},
    # 128 sequences an update instead of 32: each stored step trained ~40 times instead of ~10 (the replay ratio)
    "graph-b128": {"model": GRAPH_ACTOR, "batch_size": 128},
    # a quarter of each batch from windows whose trained steps hold a collision event (rare otherwise),
    # the critics fitting that mixture ("graph-events") or, importance-weighted, the uniform replay ("-is")
    "graph-events": {"model": GRAPH_ACTOR, "event_share": 0.25, "event_weights": False},
    "graph-events-is": {"model": GRAPH_ACTOR, "event_share": 0.25},
    # "graph" itself, named apart to --extend a graph-events run: does its caution survive the uniform replay?
    "graph-after-events": {"model": GRAPH_ACTOR},
    # the graph actor in the target frame (model.target_frame); the flat critics read the world's
    "graph-frame": {"model": {**GRAPH_ACTOR, "target_frame": True}},
}


def result_name(rung: str, variant: str, steps: int, algo: str = "ec-informappo", seed: int = 0,
                tag: str = "") -> str:
    prefix = "" if algo == "ec-informappo" else f"{algo}__"
    suffix = (f"__seed{seed}" if seed else "") + (f"__{tag}" if tag else "")
    return f"{prefix}{rung}__{variant}__{steps // 1000}k{suffix}"


def _start(out: Path, extend: Path | None, resume: bool = False) -> bool:
    """Copy the run folder `extend` (a shorter run of the same rung and variant) to `out`, or with `resume` go on
    in `out` itself from its last checkpoint (a run that was stopped); True: resume."""
    if resume:
        if extend is not None:
            raise SystemExit("--resume goes on in the run's own folder: give --extend or --resume, not both")
        if not (out / "last.pt").exists():
            raise SystemExit(f"--resume: {out} has no last.pt to go on from")
        return True
    if extend is None:
        return False
    if not (extend / "last.pt").exists():
        raise SystemExit(f"--extend {extend}: no last.pt there")
    shutil.rmtree(out, ignore_errors=True)
    shutil.copytree(extend, out)
    return True


def run_rung(rung: str, variant: str, steps: int, episodes: int, runs_dir: Path, seed: int = 0,
             threads: int = 2, algo: str = "ec-informappo", extend: Path | None = None, resume: bool = False,
             checkpoint_every: int = 250_000, start_from: Path | None = None, tag: str = "") -> dict:
    """Train one (rung, variant) from scratch (or on from the shorter run `extend`, or with `resume` on from its
    own last checkpoint, or for "from-run" from the networks of the run `start_from`) and evaluate it;
    checkpoints every `checkpoint_every` steps."""
    if (variant == "from-run") != (start_from is not None):
        raise SystemExit("--start-from RUN goes with the variant from-run, and from-run needs --start-from")
    scenario, overrides = RUNGS[rung]
    out = runs_dir / result_name(rung, variant, steps, algo, seed, tag)
    if algo in OFFPOLICY:
        return _run_offpolicy(rung, variant, steps, episodes, out, seed, threads, algo, extend, resume,
                              checkpoint_every)
    if variant not in VARIANTS:
        raise SystemExit(f"variant {variant!r} is one of the off-policy learners' (--algo rmaddpg / rmatd3)")
    over = dict(VARIANTS[variant])
    encoder_from, frozen = over.pop("encoder_from", None), over.pop("encoder_frozen", False)
    if "distill" in over:
        over["distill"] = DistillConfig(**over["distill"])
    if algo == "rmappo":
        over.pop("model", None)  # the encoder options are the graph networks'
    cfg = load_train_config(algo, (Stage(scenario),), total_steps=steps, seed=seed, threads=threads,
                            scenario_overrides=overrides, checkpoint_every_steps=checkpoint_every, **over)
    resume = _start(out, extend, resume)
    trainer = Trainer(cfg, out, progress=False, tensorboard=False, log=lambda s: None)
    if encoder_from is not None:
        transplant_encoder(trainer.actor, trainer.model_cfg, ROOT / encoder_from, frozen)
    started = start_networks(trainer, start_from / "final.pt", load=not resume) if start_from is not None else {}
    result = _train_and_score(trainer, resume, out, rung, episodes, cfg.action_repeat,
                              ("step", "success_rate", "collision_rate", "entropy", "action_std"))
    extra = {}
    if (out / "distilled.pt").exists():  # the policy PPO started from
        d = evaluate(load_policy(out / "distilled.pt"), scenario, episodes, seed=EVAL_SEED_BASE,
                     num_envs=min(100, episodes), **overrides)
        extra["distilled"] = {k: d[k] for k in ("success_rate", "collision_rate", "arrival_rate", "avg_reward")}
    return {**extra, **started, "algo": algo, "rung": rung, "variant": variant, "seed": seed,
            **({"tag": tag} if tag else {}), **result,
            "variant_overrides": VARIANTS[variant]}


def transplant_encoder(actor, model_cfg, path: Path, frozen: bool) -> None:
    """A diagnostic start: the graph encoder's weights from another checkpoint's actor (a distilled student's,
    which reads the boxes; RMATD3's), the head as initialised (so the first flights hover, as from scratch);
    with `frozen` the encoder is not trained. Does PPO learn to use box features it is given? A resumed run
    restores its own trained weights over these. (`flightgnn train --encoder-from` is the same start.)"""
    transfer.load_encoder(actor, model_cfg, path)
    actor.encoder.requires_grad_(not frozen)


def start_networks(trainer, path: Path, load: bool = True) -> dict:
    """The actor, critic and value normaliser of a finished PPO run's checkpoint, loaded into a fresh trainer
    (its optimiser, step count and scenes are its own; not `load`: a resumed run has its own): what the JSON
    records of where it started. The result's name does not say where from: name runs apart with --tag.
    (`flightgnn train --start-from` is the same start, its step counter going on from the source's.)"""
    if not path.is_file():
        raise SystemExit(f"--start-from: no {path}")
    steps = trainer.load_networks(path) if load else int(load_checkpoint(path)["step"])
    return {"start_from": str(path), "start_from_steps": steps}


def _run_offpolicy(rung: str, variant: str, steps: int, episodes: int, out: Path, seed: int, threads: int,
                   algo: str, extend: Path | None = None, resume: bool = False,
                   checkpoint_every: int = 250_000) -> dict:
    """RMADDPG / RMATD3 from presets/offpolicy.toml on a rung: variant "paper" (the preset) or "graph" (the
    encoder variant's EC graph actor, feed-forward, in place of the flat MLP + GRU; critics unchanged)."""
    from flightgnn.offpolicy import OffPolicyTrainer, load_offpolicy_config

    if variant not in OFFPOLICY_VARIANTS:
        raise SystemExit(f"--algo {algo} runs the variants {list(OFFPOLICY_VARIANTS)}, not {variant!r}")
    scenario, overrides = RUNGS[rung]
    cfg = load_offpolicy_config(algo, (Stage(scenario),), total_steps=steps, seed=seed, threads=threads,
                                scenario_overrides=overrides, checkpoint_every_steps=checkpoint_every,
                                save_replay=False, **OFFPOLICY_VARIANTS[variant])
    resume = _start(out, extend, resume)  # without its replay buffer (not saved here): refilled before updates resume
    result = _train_and_score(OffPolicyTrainer(cfg, out, progress=False, tensorboard=False, log=lambda s: None),
                              resume, out, rung, episodes, 1, ("step", "success_rate", "collision_rate"))
    return {"algo": algo, "rung": rung, "variant": variant, "seed": seed, **result,
            "variant_overrides": OFFPOLICY_VARIANTS[variant]}


def _train_and_score(trainer, resume: bool, out: Path, rung: str, episodes: int, hold: int,
                     curve: tuple[str, ...]) -> dict:
    """Run a trainer to its end, then fly its final policy (holding each action `hold` steps) on the rung's
    evaluation seeds: steps, train time, metrics and the training curve's `curve` columns."""
    scenario, overrides = RUNGS[rung]
    t0 = time.perf_counter()
    try:
        trainer.run(resume=resume)
    finally:
        trainer.close()
    train_s = time.perf_counter() - t0
    with (out / "progress.csv").open() as f:
        rows = list(csv.DictReader(f))
    policy = load_policy(out / "final.pt")
    if hold > 1:
        policy = Hold(policy, hold)
    m = evaluate(policy, scenario, episodes, seed=EVAL_SEED_BASE, num_envs=min(100, episodes), **overrides)
    return {"steps": trainer.step, "train_s": round(train_s, 1),
            "success_rate": m["success_rate"], "success_rate_ci95": m["success_rate_ci95"],
            "collision_rate": m["collision_rate"], "collision_rate_ci95": m["collision_rate_ci95"],
            "arrival_rate": m["arrival_rate"], "avg_reward": m["avg_reward"], "episodes": m["episodes"],
            "training_curve": {k: [float(r[k]) for r in rows] for k in curve}}


class Hold:
    """A policy that decides every k steps and holds its action in between (what action_repeat trains)."""

    def __init__(self, policy, k: int):
        self.policy, self.k, self.t, self.u = policy, k, 0, None

    def reset(self, num_envs: int) -> None:
        self.t = 0
        if hasattr(self.policy, "reset"):
            self.policy.reset(num_envs)

    def __call__(self, obs: dict) -> np.ndarray:
        if self.t % self.k == 0:
            self.u = self.policy(obs)
        self.t += 1
        return self.u


class Noisy:
    """A controller with PPO's exploration noise on its actions: N(0, std) per axis, then the env's clip."""

    def __init__(self, controller, std: float, seed: int = 0):
        self.controller, self.std = controller, std
        self.rng = np.random.default_rng(seed)

    def reset(self, num_envs: int) -> None:
        if hasattr(self.controller, "reset"):
            self.controller.reset(num_envs)

    def __call__(self, obs: dict) -> np.ndarray:
        u = self.controller(obs)
        return np.clip(u + self.std * self.rng.standard_normal(u.shape), -1.0, 1.0)


def references(rungs: list[str], episodes: int, noise_std: float = 0.6) -> list[dict]:
    """The greedy and reactive controllers on each rung's evaluation seeds, as they are and with the
    exploration noise of a fresh PPO policy (std 0.6): what the reward pays for avoidance, and how often
    that noise alone changes whether a flight collides."""
    rows = []
    for rung in rungs:
        scenario, overrides = RUNGS[rung]
        for name in ("greedy", "reactive"):
            for std in (0.0, noise_std):
                policy = get_controller(name) if std == 0 else Noisy(get_controller(name), std)
                m = evaluate(policy, scenario, episodes, seed=EVAL_SEED_BASE, num_envs=min(100, episodes), **overrides)
                rows.append({"rung": rung, "controller": name, "noise_std": std, **{k: m[k] for k in (
                    "success_rate", "collision_rate", "arrival_rate", "avg_reward", "avg_collision_count", "episodes")}})
                print(f"{rung} {name} noise {std}: success {m['success_rate']:.3f}, collisions {m['collision_rate']:.3f},"
                      f" reward {m['avg_reward']:.1f}", flush=True)
    return rows


def lateral_stray_m(tracks: np.ndarray) -> np.ndarray:
    """Each UAV-flight's largest distance from the straight line between its start and where it ended (its
    target, for a flight that arrived), (E, N), from positions (E, T+1, N, 3): how bent the path is."""
    start, end = tracks[:, 0], tracks[:, -1]  # (E, N, 3)
    axis = (end - start) / np.maximum(np.linalg.norm(end - start, axis=-1, keepdims=True), 1e-9)
    rel = tracks - start[:, None]
    along = (rel * axis[:, None]).sum(-1, keepdims=True)
    return np.linalg.norm(rel - along * axis[:, None], axis=-1).max(axis=1)


class BoxesHidden:
    """A policy flown with every box slot masked off its observation (walls, UAVs and the target still in
    view): a policy that avoids boxes by seeing them collides more; one that flies a path that happens to
    miss them does not."""

    def __init__(self, policy):
        self.policy = policy

    def reset(self, num_envs: int) -> None:
        if hasattr(self.policy, "reset"):
            self.policy.reset(num_envs)

    def __call__(self, obs: dict) -> np.ndarray:
        seen = obs["mask"] & (obs["nodes"][..., BOX] < 0.5)
        return self.policy({**obs, "mask": seen, "nodes": obs["nodes"] * seen[..., None],
                            "edges": obs["edges"] * seen[..., None]})  # zeroed too, for the flat networks


def fly_checkpoints(paths: list[Path], rungs: list[str], episodes: int, hide_boxes: bool = False) -> list[dict]:
    """Each checkpoint's deterministic policy flown on each rung's evaluation seeds (a policy trained on one
    rung, flown on another: does what it learnt carry over?); with hide_boxes, also flown blind to the boxes
    (BoxesHidden) on the same seeds."""
    rows = []
    for path in paths:
        seen = load_policy(path)
        for policy in (seen, BoxesHidden(seen)) if hide_boxes else (seen,):
            hidden = isinstance(policy, BoxesHidden)
            for rung in rungs:
                scenario, overrides = RUNGS[rung]
                stats, tracks = run_episodes(policy, scenario, episodes, seed=EVAL_SEED_BASE,
                                             num_envs=min(100, episodes), record_positions=True, **overrides)
                m, stray = summarize(stats), float(np.median(lateral_stray_m(tracks)))
                rows.append({"checkpoint": str(path), "rung": rung, "boxes_hidden": hidden, **{k: m[k] for k in (
                    "success_rate", "success_rate_ci95", "collision_rate", "collision_rate_ci95", "arrival_rate",
                    "avg_reward", "episodes")}, "median_lateral_stray_m": round(stray, 3)})
                print(f"{path} on {rung}{' (boxes hidden)' if hidden else ''}: success {m['success_rate']:.3f}, "
                      f"collisions {m['collision_rate']:.3f}, arrival {m['arrival_rate']:.3f}, "
                      f"reward {m['avg_reward']:.1f}, lateral stray {stray:.2f} m", flush=True)
    return rows


def references_table(rows: list[dict]) -> str:
    lines = ["| rung | controller | action noise std | success | collisions | arrival | avg reward |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['rung']} | {r['controller']} | {r['noise_std']:.1f} | {100 * r['success_rate']:.1f} % | "
                     f"{100 * r['collision_rate']:.1f} % | {100 * r['arrival_rate']:.1f} % | {r['avg_reward']:.1f} |")
    return "\n".join(lines)


def summary(folder: Path = OUT) -> str:
    """A Markdown table of every result under `folder`, rungs in ladder order."""
    results = [json.loads(p.read_text()) for p in sorted(folder.glob("*__*.json"))]
    order = {r: i for i, r in enumerate(RUNGS)}
    results.sort(key=lambda r: (r.get("algo", "ec-informappo"), order.get(r["rung"], 99), r["variant"], r["steps"],
                                r["seed"]))
    lines = ["| algorithm | rung | variant | steps | seed | success | collisions | arrival | final action std | train time |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        std_curve = r["training_curve"].get("action_std") or [float("nan")]  # off-policy: fixed noise, not logged
        std = std_curve[-1]
        variant = r["variant"] + (f" ({r['tag']})" if r.get("tag") else "")
        lines.append(f"| {r.get('algo', 'ec-informappo')} | {r['rung']} | {variant} | {r['steps']:,} | {r['seed']} | "
                     f"{100 * r['success_rate']:.1f} % | "
                     f"{100 * r['collision_rate']:.1f} % | {100 * r['arrival_rate']:.1f} % | {std:.2f} | "
                     f"{r['train_s'] / 60:.1f} min |")
    ref = folder / "references.json"
    if ref.exists():
        lines += ["", references_table(json.loads(ref.read_text()))]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--algo", default="ec-informappo", choices=["ec-informappo", "informappo", "rmappo", *OFFPOLICY])
    ap.add_argument("--rungs", nargs="+", default=list(RUNGS), choices=list(RUNGS))
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS),
                    choices=[*VARIANTS, *(v for v in OFFPOLICY_VARIANTS if v not in VARIANTS)],
                    help=f"MAPPO variants; for --algo rmaddpg / rmatd3: {', '.join(OFFPOLICY_VARIANTS)}")
    ap.add_argument("--steps", default="200k", help="environment steps per run (default: %(default)s)")
    ap.add_argument("--episodes", type=int, default=200, help="evaluation episodes per run (default: %(default)s)")
    ap.add_argument("--seed", type=int, default=0, help="training seed (default: %(default)s)")
    ap.add_argument("--threads", type=int, default=2, help="torch threads (default: %(default)s)")
    ap.add_argument("--runs", type=Path, default=Path("runs/ladder"), help="run folders (default: %(default)s)")
    ap.add_argument("--force", action="store_true", help="rerun results that exist")
    ap.add_argument("--extend", type=Path, help="train on from this shorter run's folder (one rung and variant); "
                    "train_s is then the extension's time")
    ap.add_argument("--resume", action="store_true", help="go on with a stopped run in its own folder from its last "
                    "checkpoint (train_s is then this part's time)")
    ap.add_argument("--checkpoint-every", default="250k",
                    help="environment steps between checkpoints, so a stopped run can --resume (default: %(default)s)")
    ap.add_argument("--start-from", type=Path, metavar="RUN",
                    help="variant from-run: start from this PPO run folder's final networks (e.g. an easier rung's)")
    ap.add_argument("--tag", default="", help="appended to the result's name, to tell runs of one rung, variant and "
                    "budget apart (e.g. successive from-run stages)")
    ap.add_argument("--summary", action="store_true", help="only print the table of the existing results")
    ap.add_argument("--references", action="store_true",
                    help="fly the greedy and reactive controllers (also with noise std 0.6) on --rungs instead of training")
    ap.add_argument("--fly", type=Path, nargs="+", metavar="CHECKPOINT",
                    help="fly these checkpoints on --rungs instead of training (with --json FILE: write the rows)")
    ap.add_argument("--hide-boxes", action="store_true",
                    help="with --fly: fly each checkpoint also with the box slots masked off its observation")
    ap.add_argument("--json", type=Path, help="with --fly: the rows' JSON file")
    args = ap.parse_args()
    if args.fly:
        missing = [str(p) for p in args.fly if not p.is_file()]
        if missing:
            raise SystemExit(f"--fly: no such checkpoint: {', '.join(missing)}")
        rows = fly_checkpoints(args.fly, args.rungs, args.episodes, args.hide_boxes)
        if args.json:
            write_json(args.json, rows)
        return
    if args.references:
        rows = references(args.rungs, args.episodes)
        ref = OUT / "references.json"
        old = [r for r in json.loads(ref.read_text()) if r["rung"] not in args.rungs] if ref.exists() else []
        order = {r: i for i, r in enumerate(RUNGS)}
        rows = sorted(old + rows, key=lambda r: order[r["rung"]])
        ref.write_text(json.dumps(rows, indent=1) + "\n")
    elif not args.summary:
        steps, checkpoint_every = parse_steps(args.steps), parse_steps(args.checkpoint_every)
        for rung in args.rungs:
            for variant in args.variants:
                path = OUT / f"{result_name(rung, variant, steps, args.algo, args.seed, args.tag)}.json"
                if path.exists() and not args.force:
                    print(f"{path.name}: exists (--force reruns)")
                    continue
                result = run_rung(rung, variant, steps, args.episodes, args.runs, args.seed, args.threads, args.algo,
                                  args.extend, args.resume, checkpoint_every, args.start_from, args.tag)
                write_json(path, result)
                print(f"{args.algo} {rung} / {variant}: {steps:,} steps in {result['train_s'] / 60:.1f} min -> success "
                      f"{result['success_rate']:.3f}, collisions {result['collision_rate']:.3f}", flush=True)
    table = summary()
    (OUT / "ladder.md").parent.mkdir(parents=True, exist_ok=True)
    (OUT / "ladder.md").write_text(table + "\n")
    print(table)


if __name__ == "__main__":
    main()
