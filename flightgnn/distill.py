"""Expert distillation: behaviour cloning plus DAgger from a scripted teacher, before PPO fine-tuning.

Why. The observation carries what collision-free flight needs — the reactive controller flies hard scenes
from it alone — but PPO from scratch does not find that behaviour. Plain behaviour cloning of the teacher's
flights fails too (measured: ~11 % success on hard): the states where avoidance matters are a small share of
the data, and the student leaves the teacher's state distribution at once. DAgger (Ross et al. 2011) fixes the
second: the student flies, the teacher labels every state the student visits, and the student is refitted on
everything gathered so far. A loss weight on states near obstacles fixes the first.

Loop, for round r = 0 .. rounds-1, on the trainer's training scenes (one whole episode per round):
1. every scene is flown by the teacher with probability beta[r] (0 once the schedule has ended), else by the
   student's deterministic action (for a velocity-commanding student, the law of its mean); the teacher is
   called on every state either way, its memory advancing along the flight actually flown, and its action
   is the label (for a student that commands a velocity, nets.ModelConfig `velocity_gain`, the teacher's
   velocity command is);
2. the round's (observation, label, weight) UAV-steps go into a FIFO buffer of at most `buffer_size`
   UAV-steps (this bounds memory: ~1.2 kB a UAV-step); a recurrent student (a GRU actor, nets.ModelConfig
   `memory`) keeps whole UAV-episodes, its memory running along the flight it flew;
3. the student's mean is fitted to the labels (clipped to +-target_clip, so tanh is not driven into
   saturation) by weighted MSE, `epochs` passes over the buffer; weight 1 + near_weight where the nearest
   observed obstacle or UAV is closer than near_m (surface clearance), + up to contact_weight as that
   clearance falls inside contact_m (where the student grazes boxes it should keep clear of), + escape_weight
   where the teacher is on a committed stall escape (~6 % of the states, where a feed-forward student's error is ~10x the rest's:
   every UAV it lost on hard had stalled). With `fail_weight`, every step of a flight the student lost (the UAV
   did not arrive, or collided) counts 1 + fail_weight times: the few flights that fail are where it has
   the most to learn, and at ~97 % success they are ~1 % of the data. A recurrent student is unrolled over
   whole episodes from a zero state, as it flies, and trained through them (BPTT over 250 steps); with
   `memory_weight` its GRU is also fitted, through a linear probe, to what the teacher remembers (its
   `memory_features`: a stall under way, an escape and its direction). A student with an escape head
   (nets.ModelConfig `escape_head`) learns two things apart: the head (its own weights) is fitted by
   cross-entropy to the direction the teacher's escape would take in every state (fit_choice,
   reactive.ReactiveController.escape_choice) — or, with `choice_loss = "regret"` and a teacher that scores
   every direction (reactive-guided), by the expected regret of its choice — and during an escape the
   student is unrolled with the direction it chose in flight and taught the teacher's command for an escape
   that way (escape_command): how to fly the escape it chose, which stays safe where the choice is poor.
Why memory: the reactive teacher escapes stalls with per-UAV memory (no progress for ~30 steps -> a
committed detour); a feed-forward student cannot represent that and plateaus at ~88 % on hard, in stalls.
Every flight is environment steps: the trainer adds them to its budget. After the last round the critic is
fitted to the discounted returns of the student's own flights (as warm_start does), and the log-std is set
to `log_std_after`, so that PPO fine-tuning starts from the distilled policy with little exploration noise.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from flightgnn import controllers
from flightgnn.env import BatchedEnv
from flightgnn.mappo import ValueNorm
from flightgnn.nets import ModelConfig
from flightgnn.metrics import EpisodeStats, summarize
from flightgnn.observation import OBSERVATION_KEYS
from flightgnn.reactive import CRAMPED_PENALTY, DIRECTIONS, obstacle_points
from flightgnn.warm_start import bootstrapped_returns

REPO_ROOT = Path(__file__).resolve().parents[1]
TEACHERS = tuple(c for c in controllers.CONTROLLERS if c not in ("greedy", "hover"))  # those that avoid obstacles
MEMORY_FEATURES = 5  # the width of a teacher's `memory_features` (reactive.ReactiveController.memory_features)
CHOICE_LOSSES = ("cross_entropy", "regret")  # how fit_choice fits the escape head
REGRET_CAP_M = 2 * CRAMPED_PENALTY  # regret labels are capped at this (also a direction into a box, off the field)


@dataclass(frozen=True)
class DistillConfig:
    teacher: str = "reactive"  # flightgnn.controllers name: reactive (same observation) or planner (privileged)
    teacher_params: dict = field(default_factory=dict)  # ReactiveConfig fields the teacher changes (reactive ones)
    rounds: int = 20  # DAgger rounds, one episode on every training scene each
    beta: tuple[float, ...] = (1.0, 0.5, 0.25)  # P(the teacher flies a scene) in round r; 0 after the list
    buffer_size: int = 1_000_000  # UAV-steps kept (FIFO)
    epochs: int = 2  # passes over the buffer after each round
    minibatch: int = 4096  # UAV-steps per Adam step
    lr: float = 1e-3
    lr_final: float | None = None  # the learning rate falls linearly to this over the rounds (None: constant)
    near_weight: float = 4.0
    near_m: float = 0.5
    contact_weight: float = 0.0  # + up to this as the clearance falls from contact_m to 0 (linear)
    contact_m: float = 0.12  # the reactive teacher's margin to boxes and walls (to UAVs as well here)
    escape_weight: float = 0.0  # + this where the teacher is on a committed stall escape (reactive teacher)
    fail_weight: float = 0.0  # every weight x (1 + this) on the flight of a UAV that failed in a student-flown scene
    memory_weight: float = 0.0  # > 0: a GRU student's memory is also fitted to the teacher's (see fit_actor)
    action_weight: float = 0.0  # velocity-commanding student: + this x the MSE of the actions (see fit_actor)
    choice_steps: int = 300  # student with an escape head: Adam steps on its choice after every round (fit_choice)
    choice_batch: int = 2048  # UAV-steps drawn from the buffer for each
    choice_lr: float = 1e-3
    choice_loss: str = "cross_entropy"  # or "regret": the head's expected regret under the teacher's escape_scores
    takeover: float = 0.0  # P(a student-flown scene has the teacher fly its committed stall escapes), see fly_round
    target_clip: float = 0.95
    max_grad_norm: float | None = None  # clip the student's gradient norm (useful through 250-step BPTT)
    init_from: str | None = None  # start the student from this checkpoint's actor (its env steps count too)
    average_from: int | None = None  # the policy is the mean of the student's weights after rounds >= this (SWA)
    log_std_after: float | None = -1.6  # None: keep the actor's log-std
    critic_epochs: int = 5

    def __post_init__(self) -> None:
        if self.teacher not in TEACHERS:
            raise ValueError(f"distill: teacher must be one of {list(TEACHERS)}, got {self.teacher!r}")
        if self.teacher_params:  # names a bad entry before any flight
            controllers.get_controller(self.teacher, **self.teacher_params)
        if self.rounds < 1 or self.epochs < 1 or self.minibatch < 1 or self.buffer_size < 1 or self.lr <= 0:
            raise ValueError(f"distill: rounds, epochs, minibatch, buffer_size must be >= 1 and lr > 0, got {self}")
        if any(not 0.0 <= b <= 1.0 for b in self.beta):
            raise ValueError(f"distill: every beta must be in [0, 1], got {self.beta}")
        if not self.contact_weight >= 0 or not self.contact_m > 0:
            raise ValueError(f"distill: contact_weight must be >= 0 and contact_m > 0, got "
                             f"{self.contact_weight}, {self.contact_m}")
        if self.fail_weight < 0:
            raise ValueError(f"distill: fail_weight must be >= 0, got {self.fail_weight}")
        if self.memory_weight < 0:
            raise ValueError(f"distill: memory_weight must be >= 0, got {self.memory_weight}")
        if self.action_weight < 0:
            raise ValueError(f"distill: action_weight must be >= 0, got {self.action_weight}")
        if self.choice_steps < 0 or self.choice_batch < 1 or not self.choice_lr > 0:
            raise ValueError(f"distill: choice_steps must be >= 0, choice_batch >= 1 and choice_lr > 0, got "
                             f"{self.choice_steps}, {self.choice_batch}, {self.choice_lr}")
        if self.choice_loss not in CHOICE_LOSSES:
            raise ValueError(f"distill: choice_loss must be one of {list(CHOICE_LOSSES)}, got {self.choice_loss!r}")
        if not 0.0 <= self.takeover <= 1.0:
            raise ValueError(f"distill: takeover must be in [0, 1], got {self.takeover}")
        if self.choice_loss == "regret" and self.teacher != "reactive-guided":
            raise ValueError(f"distill: choice_loss 'regret' needs a teacher that scores every escape direction "
                             f"(reactive-guided), got {self.teacher!r}")
        if self.takeover > 0 and not self.teacher.startswith("reactive"):
            raise ValueError(f"distill: takeover needs a teacher with stall escapes (reactive), got {self.teacher!r}")
        if not 0 < self.target_clip < 1:
            raise ValueError(f"distill: target_clip must be in (0, 1), got {self.target_clip}")
        if self.average_from is not None and not 0 <= self.average_from < self.rounds:
            raise ValueError(f"distill: average_from must be a round in [0, rounds = {self.rounds}), "
                             f"got {self.average_from}")

    def beta_at(self, round_idx: int) -> float:
        return self.beta[round_idx] if round_idx < len(self.beta) else 0.0


class WeightAverage:
    """The equal-weight mean of a network's parameters over the rounds it is updated after (stochastic weight
    averaging, Izmailov et al. 2018): each round's refit moves the student along the noise of its newest
    flights, and the mean over rounds keeps what they agree on. The student flies and trains on its own
    weights; the mean becomes the policy after the last round (the critic is fitted to the last round's
    flights, flown on the student's own weights). A run resumed with more rounds after that goes on from the
    mean."""

    def __init__(self) -> None:
        self.mean: dict[str, torch.Tensor] | None = None
        self.count = 0

    @torch.no_grad()
    def update(self, net: nn.Module) -> None:
        self.count += 1
        if self.mean is None:
            self.mean = {k: v.detach().clone() for k, v in net.state_dict().items()}
            return
        for k, v in net.state_dict().items():
            self.mean[k] += (v - self.mean[k]) / self.count

    def copy_to(self, net: nn.Module) -> None:
        net.load_state_dict(self.mean)

    def state_dict(self) -> dict:
        return {"mean": self.mean, "count": self.count}

    def load_state_dict(self, state: dict) -> None:
        self.mean, self.count = state["mean"], int(state["count"])


@dataclass
class Buffer:
    """FIFO of items, in numpy: observation slots, teacher labels (M, [T,] 3) and loss weights (M, [T]).

    An item is a UAV-step for a feed-forward student, a UAV's whole episode (T steps) for a recurrent one.
    """

    capacity: int  # items
    obs: dict[str, np.ndarray] = field(default_factory=dict)
    labels: np.ndarray | None = None
    weights: np.ndarray | None = None
    size: int = 0
    head: int = 0  # next slot to overwrite

    def add(self, obs: dict[str, np.ndarray], labels: np.ndarray, weights: np.ndarray) -> None:
        """obs values (M, ...) per item; beyond capacity the oldest are overwritten."""
        m = len(labels)
        if self.labels is None:
            self.obs = {k: np.empty((self.capacity,) + v.shape[1:], v.dtype) for k, v in obs.items()}
            self.labels = np.empty((self.capacity,) + labels.shape[1:], np.float32)
            self.weights = np.empty((self.capacity,) + weights.shape[1:], np.float32)
        keep = slice(max(0, m - self.capacity), m)
        idx = (self.head + np.arange(keep.stop - keep.start)) % self.capacity
        for k, v in obs.items():
            self.obs[k][idx] = v[keep]
        self.labels[idx], self.weights[idx] = labels[keep], weights[keep]
        self.head = int((self.head + len(idx)) % self.capacity)
        self.size = min(self.capacity, self.size + len(idx))


def resolve_init(path: str | Path) -> Path:
    """`init_from` as given if it exists (relative to the working folder), else relative to the repository."""
    p = Path(path)
    return p if p.is_absolute() or p.exists() else REPO_ROOT / p


def init_student(actor: nn.Module, model_cfg: ModelConfig, path: str | Path) -> int:
    """Load the actor of checkpoint `path` into `actor` (built from `model_cfg`); returns the checkpoint's
    environment steps.

    The source's network must be the student's (algorithm, encoder, widths; the log-std's start may differ),
    except that a student with memory may start from the same network without it: its GRU keeps its fresh
    initialisation and the head's weights on the GRU output start at zero, so the student first acts exactly
    as the loaded actor and learns what memory adds from there. Likewise a student with `progress_steps` or
    `stall_clock` (and `escape_head`) may start from the same GRU actor without them (the weights on their inputs
    start at zero, a new escape head at its initialisation), one with `escape_extents` or `escape_memory` from
    the same escape head without them (zero weights on the new inputs), and one with `velocity_gain` from one
    without it (the same weights; its head's output is read as a velocity command from then on, which DAgger's
    first rounds, flown mostly by the teacher, retrain).
    """
    from flightgnn.checkpoint import CheckpointError, actor_from_payload, load_checkpoint, saved_model_config

    payload = load_checkpoint(path)
    source_cfg = saved_model_config(payload, str(path))
    want = dataclasses.replace(model_cfg, log_std_init=source_cfg.log_std_init)
    extents, recall = want.escape_extents, want.escape_memory
    want = dataclasses.replace(want, escape_extents=False, escape_memory=False)  # the variants below without them
    allowed = [want, dataclasses.replace(want, memory=0, progress_steps=0, stall_clock=False, escape_head=False,
                                         velocity_gain=0.0)]
    for velocity_gain in {want.velocity_gain, 0.0}:
        for progress_steps in {want.progress_steps, 0}:
            for stall_clock, escape_head in {(want.stall_clock, want.escape_head), (want.stall_clock, False),
                                             (False, False)}:
                if stall_clock and progress_steps < want.progress_steps:
                    continue  # the clock's input columns would sit where the student's progress input is
                if escape_head and not velocity_gain:
                    continue  # no such network
                allowed.append(dataclasses.replace(want, velocity_gain=velocity_gain, progress_steps=progress_steps,
                                                   stall_clock=stall_clock, escape_head=escape_head))
    # a head with the extents' inputs, or the GRU's, may start from one without them (the new inputs come last:
    # a head with both from one with the extents only, not from one with the GRU's only)
    for with_extents, with_recall in {(extents, False), (extents, recall)} - {(False, False)}:
        allowed.append(dataclasses.replace(want, escape_extents=with_extents, escape_memory=with_recall))
    if source_cfg not in allowed:
        raise CheckpointError(f"[distill] init_from {path}: its network {source_cfg} is not this student's {model_cfg} "
                              f"(apart from the GRU: memory, progress_steps, stall_clock, escape_head, "
                              f"escape_extents, escape_memory, velocity_gain)")
    source, meta = actor_from_payload(payload, str(path))
    mine = actor.state_dict()  # tensors sharing the student's parameters: copied into in place
    with torch.no_grad():
        for k, v in source.state_dict().items():
            if mine[k].shape == v.shape:
                mine[k].copy_(v)
            else:  # only input widths differ (head.0, gru.weight_ih, the escape head's first layers): new
                # columns start at 0
                mine[k].zero_()
                mine[k][:, :v.shape[1]].copy_(v)
    return int(meta["step"])


def near_weights(obs: dict[str, np.ndarray], cfg: DistillConfig, radius_m: float) -> np.ndarray:
    """1 + near_weight where the nearest observed obstacle or UAV is within near_m, + contact_weight x
    (1 - c / contact_m) where its clearance c is under contact_m: (..., N)."""
    _, clearance, _, _ = obstacle_points(obs, radius_m)
    c = clearance.min(axis=-1)
    return 1.0 + cfg.near_weight * (c < cfg.near_m) + cfg.contact_weight * np.clip(1.0 - c / cfg.contact_m, 0.0, 1.0)


def _per_uav(x: np.ndarray) -> np.ndarray:
    """(T, B, N, ...) -> (T * B * N, ...): UAV-steps."""
    return x.reshape((-1,) + x.shape[3:])


def _per_flight(x: np.ndarray) -> np.ndarray:
    """(T, B, N, ...) -> (B * N, T, ...): one UAV's episode per item."""
    x = np.moveaxis(x, 0, 2)  # (B, N, T, ...)
    return np.ascontiguousarray(x.reshape((-1,) + x.shape[2:]))


_UAV_AXIS = {"ego": -2, "nodes": -3, "edges": -3, "mask": -2}  # where a UAV axis goes in each tensor


def _tensors(obs: dict[str, np.ndarray]) -> list[torch.Tensor]:
    return [torch.from_numpy(obs[k]) for k in OBSERVATION_KEYS]


@torch.no_grad()
def fly_round(env: BatchedEnv, obs: dict[str, np.ndarray], actor: nn.Module, teacher, beta: float,
              cfg: DistillConfig, rng: np.random.Generator, gamma: float):
    """One episode on every slot of `env` (just reset), teacher-labelled (see the module docstring, step 1).

    With `takeover`, a student-flown scene is, with that probability, one where the teacher flies its own
    committed stall escapes (an intervention, as in HG-DAgger): the student's memory then runs through whole
    escapes as the teacher flies them, where on its own it turns back before the end of one. Those scenes
    are labelled as any other, and left out of the student's statistics.

    Returns (obs, labels, weights) per buffer item (UAV-steps, or UAV-episodes for a recurrent actor), the
    unassisted student-flown scenes' EpisodeStats (None if there were none), the discounted returns
    (T, B, N), the round's observations (T, B, N, ...) and the observation after the auto-reset.
    """
    if np.any(env.t != 0):
        raise ValueError("fly_round needs freshly reset scenes (rounds are whole episodes)")
    t_len, b = env.world.time.episode_steps, env.num_envs
    recurrent = getattr(actor, "recurrent", False)
    by_teacher = rng.random(b) < beta  # (B,)
    assisted = ~by_teacher & (rng.random(b) < cfg.takeover) if cfg.takeover > 0 else np.zeros(b, bool)
    if hasattr(teacher, "bind"):
        teacher.bind(env)
    if hasattr(teacher, "reset"):
        teacher.reset(b)
    h = actor.initial_state(b, env.num_uavs) if recurrent else None  # the student's memory
    store = {k: np.empty((t_len,) + obs[k].shape, obs[k].dtype) for k in OBSERVATION_KEYS}
    n_memory = MEMORY_FEATURES if recurrent and cfg.memory_weight > 0 else 0
    choosing = getattr(actor, "escape_head", None) is not None
    if choosing and not hasattr(teacher, "escape_command"):
        raise ValueError(f"a student with an escape head needs a teacher with stall escapes (the reactive "
                         f"controllers), got {type(teacher).__name__}")
    n_regret = len(DIRECTIONS) if choosing and cfg.choice_loss == "regret" else 0
    if n_regret and not hasattr(teacher, "escape_scores"):
        raise ValueError(f"distill: choice_loss 'regret' needs a teacher that scores every escape direction "
                         f"(reactive-guided), got {type(teacher).__name__}")
    # action | teacher's memory (memory_weight) | the regret of each escape direction (choice_loss "regret") |
    # the student's escape direction x its escaping, the teacher's choice now (escape head: the last 4 columns)
    labels = np.empty((t_len, b, env.num_uavs, 3 + n_memory + n_regret + 4 * choosing), np.float32)
    rewards = np.empty((t_len, b, env.num_uavs), np.float32)
    escaping = np.zeros((t_len, b, env.num_uavs), bool)
    commands = bool(getattr(actor, "velocity_gain", 0.0))  # the student is taught velocity commands
    for t in range(t_len):
        for k in OBSERVATION_KEYS:
            store[k][t] = obs[k]
        taught = teacher_act = teacher(obs)
        if commands:
            if getattr(teacher, "velocity_command", None) is None:
                raise ValueError(f"a velocity-commanding student (model velocity_gain) needs a teacher that gives "
                                 f"its velocity command (the reactive controllers), got {type(teacher).__name__}")
            taught = teacher.velocity_command / actor.vel_scale
        if n_memory:
            labels[t, ..., 3:3 + n_memory] = teacher.memory_features
        if getattr(teacher, "escaping", None) is not None:
            escaping[t] = teacher.escaping
        if choosing:  # the student's own clock: its state ends [clock (4) | direction (3)]
            d = torch.from_numpy(obs["ego"][..., :3]).norm(dim=-1, keepdim=True)
            mine_escaping = (actor.clock(d, h[..., -7:-3])[0][..., 0] > 0).numpy()  # (B, N)
        if recurrent:
            student, h = actor.step(*_tensors(obs), h)
        else:
            student = actor(*_tensors(obs))
        if choosing:
            chosen = h[..., -3:].numpy().astype(np.float64) * mine_escaping[..., None]  # its latched direction
            labels[t, ..., -4:-1] = chosen
            if n_regret:  # the teacher's choice is the argmax of its scores: computed once
                scores = teacher.escape_scores(obs)
                labels[t, ..., -1] = np.argmax(scores, axis=-1)
                labels[t, ..., -4 - n_regret:-4] = escape_regret(scores)
            else:
                labels[t, ..., -1] = teacher.escape_choice(obs)
            if n_memory:  # the memory it is asked to hold is the direction it flies
                labels[t, ..., 4:7] = chosen
            if mine_escaping.any():  # the teacher's way to fly the escape the student chose
                taught = np.where(mine_escaping[..., None], teacher.escape_command(obs, chosen) / actor.vel_scale, taught)
        labels[t, ..., :3] = taught
        act = np.where(by_teacher[:, None, None], teacher_act, student.numpy())
        if assisted.any():
            act = np.where(assisted[:, None, None] & escaping[t][..., None], teacher_act, act)
        obs, rewards[t], done, info = env.step(act)
    ep = info.episodes
    mine = ~by_teacher & ~assisted
    failed = mine[:, None] & (~ep.arrived | (ep.collisions > 0))  # (B, N): the student lost this UAV
    weights = near_weights(store, cfg, env.world.uav.radius_m) + cfg.escape_weight * escaping
    weights = (weights * (1.0 + cfg.fail_weight * failed)).astype(np.float32)
    items = _per_flight if recurrent else _per_uav
    data = ({k: items(v) for k, v in store.items()}, items(labels), items(weights))
    student_stats = None if not mine.any() else EpisodeStats(ep.returns[mine], ep.collisions[mine],
                                                               ep.arrived[mine], ep.scene_seeds[mine])
    ends = np.zeros((t_len, b), bool)
    ends[-1] = True  # one whole episode: it ends (by truncation) after the last step
    returns = bootstrapped_returns(rewards, ends, gamma)
    return data, student_stats, returns, store, obs


def fit_actor(actor: nn.Module, buffer: Buffer, cfg: DistillConfig, opt: torch.optim.Optimizer,
              gen: torch.Generator, probe: nn.Module | None = None) -> tuple[float, float]:
    """`epochs` passes of weighted MSE between the student's means and the clipped labels; returns the
    last pass's mean loss and mean memory loss (nan without a probe). A minibatch is `minibatch` UAV-steps:
    single steps for a feed-forward actor, whole episodes unrolled from a zero state (BPTT through the
    episode) for a recurrent one.

    With a `probe` (a linear map from the GRU's output to the teacher's memory features, labels[..., 3:8])
    the loss adds memory_weight x the MSE of the probe's prediction: the student's memory is asked to hold
    what the teacher's holds (a stall under way, an escape and its direction), which the action loss alone
    teaches only through the few steps where that memory changes the action. The probe is trained beside
    the actor and not kept: the policy does not use it.

    For a velocity-commanding student (model velocity_gain) the labels are the teacher's commands, and
    `action_weight` adds the MSE between the actions the tracking law makes of the student's command and
    of the teacher's (which is the teacher's action): the command loss is smooth and holds through a
    detour, the action loss weighs a command error by the law's gain where the UAV flies at its command
    (near a face, where the safety filter has slowed it).

    A student with an escape head is unrolled with the escape directions it chose in flight (labels, so the
    latch does not depend on weights that have moved since); the head itself is fitted by fit_choice."""
    recurrent = getattr(actor, "recurrent", False)
    choosing = getattr(actor, "escape_head", None) is not None
    n_memory = MEMORY_FEATURES if probe is not None else 0  # label columns: action | memory | [regret] | escape (4)
    per_item = buffer.labels.shape[1] if recurrent else 1  # UAV-steps in one item
    batch = max(1, cfg.minibatch // per_item)
    for _ in range(cfg.epochs):
        perm = torch.randperm(buffer.size, generator=gen).numpy()
        loss_sum, memory_sum, count = 0.0, 0.0, 0
        for start in range(0, buffer.size, batch):
            idx = np.sort(perm[start:start + batch])
            labels = torch.from_numpy(buffer.labels[idx])
            target = labels[..., :3].clamp(-cfg.target_clip, cfg.target_clip)
            w = torch.from_numpy(buffer.weights[idx])
            if recurrent:
                pred, memory = unroll_flights(actor, buffer, idx, choosing)
            else:  # every item becomes one "scene" of a single UAV: a UAV axis of 1 for the networks' shapes
                pred = actor.mean(*[torch.from_numpy(buffer.obs[k][idx]).unsqueeze(_UAV_AXIS[k])
                                    for k in OBSERVATION_KEYS])[:, 0]
            err = (pred - target).pow(2).sum(-1)
            if cfg.action_weight and getattr(actor, "velocity_gain", 0.0):  # the law on both commands
                ego = torch.from_numpy(buffer.obs["ego"][idx])  # (S, T, 6) or (S, 6)
                err = err + cfg.action_weight * (actor.action_of(pred, ego) - actor.action_of(target, ego)).pow(2).sum(-1)
            loss = (w * err).sum() / w.sum()
            loss_sum += loss.item()
            if probe is not None:
                memory_loss = (probe(memory) - labels[..., 3:3 + n_memory]).pow(2).sum(-1).mean()
                memory_sum += memory_loss.item()
                loss = loss + cfg.memory_weight * memory_loss
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.max_grad_norm is not None:
                nn.utils.clip_grad_norm_(actor.parameters(), cfg.max_grad_norm)
            opt.step()
            count += 1
    return loss_sum / max(count, 1), (memory_sum / max(count, 1) if probe is not None else float("nan"))


def escape_regret(scores: np.ndarray) -> np.ndarray:
    """(..., D) the teacher's best score minus each direction's, in [0, REGRET_CAP_M] (0 everywhere where no
    direction has a finite score): what choosing that direction costs, in metres of cost-to-go."""
    best = scores.max(axis=-1, keepdims=True)
    with np.errstate(invalid="ignore"):
        regret = np.nan_to_num(best - scores, nan=REGRET_CAP_M, posinf=REGRET_CAP_M)
    return np.where(np.isfinite(best), np.clip(regret, 0.0, REGRET_CAP_M), 0.0)


def unroll_flights(actor: nn.Module, buffer: Buffer, idx: np.ndarray, choosing: bool = True
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """A recurrent student along the buffer's flights idx, from a zero state, each as a scene of one UAV:
    (its commands, its GRU's outputs), (S, T, .) each. With `choosing` (an escape head) it flies the escape
    directions it chose in flight (labels, so the latch does not depend on weights that have moved since)."""
    o = [torch.from_numpy(buffer.obs[k][idx]).unsqueeze(_UAV_AXIS[k]).transpose(0, 1)  # time-major (T, S, 1, ...)
         for k in OBSERVATION_KEYS]
    flown = torch.from_numpy(buffer.labels[idx][..., -4:-1]).transpose(0, 1).unsqueeze(-2) if choosing else None
    pred, memory = actor.unroll(*o, with_memory=True, command=True, escape_dirs=flown)
    return pred[..., 0, :].transpose(0, 1), memory[..., 0, :].transpose(0, 1)


@torch.no_grad()
def recalled(actor: nn.Module, buffer: Buffer, chunk: int = 64) -> np.ndarray:
    """(items, T, memory) float16: the GRU's output of the step before each of a recurrent student's buffer
    steps (zero at the first), its flights unrolled with the escape directions it chose in them — what an
    escape head with `escape_memory` reads when it chooses (GraphActor.step)."""
    out = np.zeros(buffer.weights.shape + (actor.gru.hidden_size,), np.float16)
    for start in range(0, buffer.size, chunk):
        idx = np.arange(start, min(start + chunk, buffer.size))
        out[idx, 1:] = unroll_flights(actor, buffer, idx)[1][:, :-1].numpy()
    return out


def fit_choice(head: nn.Module, buffer: Buffer, cfg: DistillConfig, opt: torch.optim.Optimizer,
               gen: torch.Generator, recall: np.ndarray | None = None) -> float:
    """`choice_steps` Adam steps of the escape head (nets.RayScorer) on the teacher's choice in the buffer's states,
    over `choice_batch` random UAV-steps each, weighted by their loss weights. The choice is a function of the state
    now (and of the recall), so single steps serve; the head has its own weights (the student's command does not
    depend on them through a gradient). Returns the mean of the last 50 steps.

    `choice_loss` "cross_entropy": to the teacher's best direction. "regret": the expected regret sum_u
    softmax(scores)_u regret_u, with the regrets the teacher's scores give (escape_regret). Where the observation
    cannot tell which of several directions the teacher prefers, cross-entropy spreads the head over them as often
    as each is best; the expected regret is least at the direction that costs least on average over those states.
    (Measured on hard: it lowers the regret, and not the UAVs lost: README.)

    A head with `escape_memory` also reads `recall` (recalled: the GRU's outputs along the buffer's flights)."""
    if head.memory and recall is None:
        raise ValueError("fit_choice: this escape head reads the GRU's output (escape_memory): pass recall")
    n_steps = buffer.size * buffer.weights.shape[1]  # a recurrent student's items are (flight, T)
    n_dir = len(DIRECTIONS)
    losses = []
    for _ in range(cfg.choice_steps):
        flat = torch.randint(0, n_steps, (cfg.choice_batch,), generator=gen).numpy()
        item, t = np.divmod(flat, buffer.weights.shape[1])
        ego, nodes, mask = (torch.from_numpy(buffer.obs[k][item, t]) for k in ("ego", "nodes", "mask"))
        w = torch.from_numpy(buffer.weights[item, t])
        memory = torch.from_numpy(recall[item, t]).float() if head.memory else None
        logits = head(ego, nodes, mask, memory)  # (S, D)
        if cfg.choice_loss == "regret":
            regret = torch.from_numpy(buffer.labels[item, t, -4 - n_dir:-4])  # (S, D)
            per_step = (logits.softmax(-1) * regret).sum(-1)
        else:
            choice = torch.from_numpy(buffer.labels[item, t, -1]).long()  # the last label column
            per_step = nn.functional.cross_entropy(logits, choice, reduction="none")
        loss = (w * per_step).sum() / w.sum()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(loss.item())
    opt.zero_grad(set_to_none=True)  # so that no stale gradient reaches fit_actor's clipping of the actor's norm
    return float(np.mean(losses[-50:])) if losses else float("nan")


def fit_critic(critic: nn.Module, value_norm: ValueNorm, store: dict[str, np.ndarray], returns: np.ndarray,
               epochs: int, minibatch_scenes: int, lr: float, gen: torch.Generator) -> float:
    """Fit the centralised critic to the returns (T, B, N) of one round's flights (store: (T, B, N, ...))."""
    flat = {k: torch.from_numpy(np.ascontiguousarray(v.reshape((-1,) + v.shape[2:]))) for k, v in store.items()}
    ret = torch.from_numpy(returns.reshape((-1,) + returns.shape[2:]))
    value_norm.update(ret)
    target = value_norm.normalize(ret)
    opt = torch.optim.Adam(critic.parameters(), lr=lr)
    m = len(ret)
    loss = torch.zeros(())
    for _ in range(epochs):
        perm = torch.randperm(m, generator=gen)
        for start in range(0, m, minibatch_scenes):
            idx = perm[start:start + minibatch_scenes]
            loss = (critic(*[flat[k][idx] for k in OBSERVATION_KEYS]) - target[idx]).pow(2).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
    return float(loss.item())


def distill(env: BatchedEnv, obs: dict[str, np.ndarray], actor: nn.Module, critic: nn.Module,
            value_norm: ValueNorm, cfg: DistillConfig, gamma: float, seed: int, log=print,
            start_round: int = 0, on_round=None, average: WeightAverage | None = None
            ) -> tuple[dict[str, np.ndarray], list[dict]]:
    """Run DAgger rounds start_round .. rounds-1 on `env` (just reset; `obs` its observation).

    After every round, `on_round(round_idx, env_steps, obs, row)` is called (the trainer counts the steps
    and checkpoints there: the scenes have just been reset). A run resumed at `start_round` starts with
    an empty buffer and a fresh optimiser. With cfg.average_from, `average` (kept by the caller, so that it
    survives a resume) takes the student's weights after every round from then on, and the actor holds
    that mean after the last round. Returns the observation after the last auto-reset and the per-round
    log rows."""
    teacher = controllers.get_controller(cfg.teacher, **cfg.teacher_params)
    average = average if average is not None else WeightAverage()
    rng = np.random.default_rng([seed, start_round])
    gen = torch.Generator().manual_seed(seed * 1000 + start_round)
    steps_per_item = env.world.time.episode_steps if getattr(actor, "recurrent", False) else 1
    buffer = Buffer(max(1, cfg.buffer_size // steps_per_item))
    probe = None
    if cfg.memory_weight > 0:
        if not getattr(actor, "recurrent", False) or not hasattr(type(teacher), "memory_features"):
            raise ValueError(f"distill: memory_weight needs a recurrent student (model memory > 0) and a teacher "
                             f"with memory_features (the reactive controllers); got teacher {cfg.teacher!r}, "
                             f"recurrent student {getattr(actor, 'recurrent', False)}")
        probe = nn.Linear(actor.gru.hidden_size, MEMORY_FEATURES)  # trained beside the actor, not kept
    params = list(actor.parameters()) + (list(probe.parameters()) if probe is not None else [])
    head = getattr(actor, "escape_head", None)
    if head is not None:  # its own weights, its own optimiser (fit_choice)
        mine = {id(q) for q in head.parameters()}
        params = [q for q in params if id(q) not in mine]
        choice_opt = torch.optim.Adam(head.parameters(), lr=cfg.choice_lr)
    opt = torch.optim.Adam(params, lr=cfg.lr)
    history = []
    store = returns = None
    round_steps = env.num_envs * env.world.time.episode_steps
    for r in range(start_round, cfg.rounds):
        beta = cfg.beta_at(r)
        if cfg.lr_final is not None:
            frac = r / max(cfg.rounds - 1, 1)
            for group in opt.param_groups:
                group["lr"] = cfg.lr + frac * (cfg.lr_final - cfg.lr)
        data, stats, returns, store, obs = fly_round(env, obs, actor, teacher, beta, cfg, rng, gamma)
        buffer.add(*data)
        loss, memory_loss = fit_actor(actor, buffer, cfg, opt, gen, probe)
        choice_loss = float("nan")
        if head is not None and cfg.choice_steps:
            recall = recalled(actor, buffer) if head.memory else None
            choice_loss = fit_choice(head, buffer, cfg, choice_opt, gen, recall)
        if cfg.average_from is not None and r >= cfg.average_from:
            average.update(actor)
        row = {"round": r, "beta": beta, "env_steps": round_steps, "buffer": buffer.size * steps_per_item,
               "loss": loss}
        if probe is not None:
            row["memory_loss"] = memory_loss
        if not np.isnan(choice_loss):
            row["choice_loss"] = choice_loss
        if stats is not None:
            m = summarize(stats)
            row.update(student_success=m["success_rate"], student_collision=m["collision_rate"],
                       student_episodes=m["episodes"])
        history.append(row)
        flown = (f"student (before refit) success {row['student_success']:.3f}, collisions "
                 f"{row['student_collision']:.3f} on {row['student_episodes']} scenes" if stats is not None
                 else "teacher only")
        memory = f", memory MSE {memory_loss:.4f}" if probe is not None else ""
        memory += f", choice {cfg.choice_loss.replace('_', ' ')} {choice_loss:.4f}" if "choice_loss" in row else ""
        log(f"distill round {r}: beta {beta:.2f}, {flown}; buffer {row['buffer']:,} UAV-steps, weighted MSE {loss:.4f}"
            f"{memory}")
        if r == cfg.rounds - 1:
            if cfg.average_from is not None:
                average.copy_to(actor)
                log(f"distill: the policy is the mean of the student's weights over its last {average.count} rounds")
                if head is not None and head.memory and cfg.choice_steps:  # its inputs are the mean GRU's now
                    choice_loss = fit_choice(head, buffer, cfg, choice_opt, gen, recalled(actor, buffer))
                    log(f"distill: the escape head refitted on the mean GRU's outputs, choice {choice_loss:.4f}")
            finish(actor, critic, value_norm, cfg, store, returns, gen, log)
        if on_round is not None:
            on_round(r, round_steps, obs, row)
    return obs, history


def finish(actor: nn.Module, critic: nn.Module, value_norm: ValueNorm, cfg: DistillConfig,
           store: dict[str, np.ndarray], returns: np.ndarray, gen: torch.Generator, log=print) -> None:
    """After the last round: fit the critic to that round's returns (the flights of the student, mostly)
    so PPO's critic does not start from nothing, and set the exploration noise for fine-tuning."""
    if cfg.critic_epochs:
        v_loss = fit_critic(critic, value_norm, store, returns, cfg.critic_epochs, 256, cfg.lr, gen)
        log(f"distill: critic fitted to the last round's returns, normalised MSE {v_loss:.3f}")
    if cfg.log_std_after is not None:
        with torch.no_grad():
            actor.log_std.fill_(cfg.log_std_after)
