"""Sequence replay for the recurrent off-policy baselines (RMADDPG, RMATD3; DESIGN §6), keeping episodes.

One row of the buffer is one episode of one scene slot, all its UAVs together (the critic is centralised,
so a sample must carry every UAV's observation and action of the same instant):

    obs      (C, T + 1, N, F)  float16  flat padded observations (`flatten_observation`); obs[:, t + 1] is
                                         the observation the step t led to — at the last step of an episode
                                         the final observation, never the auto-reset one
    actions  (C, T, N, 3)      float32  the executed (clipped) acceleration ratios
    rewards  (C, T, N)         float32  (C, T, N, G) with reward_groups = G: one reward per critic head
    events   (C, T)            bool     a collision event of any UAV of the scene in step t
    length   (C,)              int      steps recorded so far in the row (in-progress rows are sampled too)

Rows are reused oldest first (a ring over episodes); a row still being written is never overwritten.
Observations are stored as float16 (positions of a few metres to ~4 mm, one-hots and masks exactly),
which halves the largest array; actions and rewards stay float32.

`sample` draws windows that never cross an episode boundary: a window is `burn_in + seq_len` steps of
one row, its training part [s, s + seq_len) uniform over all such positions in the buffer (so every
recorded step is equally likely to be trained on), and its burn-in part the `burn_in` steps before s.
With `event_share` f > 0, round(f * batch) windows (at most batch - 1) are drawn instead uniform over the
positions whose training part holds a collision event (prioritised replay for the rare steps where
avoidance is decided; uniform when the buffer holds none), and each window carries its importance weight:
uniform's probability of drawing it over the mixture's, divided by the largest, so 1 for a window without
an event and less for one with (all ones when f = 0). Where s < burn_in the burn-in reaches back before the
episode's start: those steps are padding (`valid` False) and `starts` marks the episode's first step, where
the recurrent state is reset to zero.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from flightgnn.checkpoint import atomic_torch_save


@dataclass
class SequenceBatch:
    """Time-major windows, W = burn_in + seq_len steps; index t < burn_in is burn-in.

    obs (W + 1, B, N, F) float32 — obs[t + 1] is the observation after step t; actions (W, B, N, 3);
    rewards (W, B, N) or (W, B, N, G); valid (W + 1, B) bool (False on padding before an episode's start);
    starts (W + 1, B) bool (the episode's first step: reset the recurrent state before it);
    rows (B,), first_t (B,) the row and the episode step of window index 0 (negative inside padding);
    weights (B,) float32 the importance weights of an event-share draw (ones for a uniform one).
    """

    obs: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    valid: np.ndarray
    starts: np.ndarray
    rows: np.ndarray
    first_t: np.ndarray
    burn_in: int
    weights: np.ndarray

    def to_torch(self) -> dict[str, torch.Tensor]:
        return {"obs": torch.from_numpy(self.obs), "actions": torch.from_numpy(self.actions),
                "rewards": torch.from_numpy(self.rewards), "valid": torch.from_numpy(self.valid),
                "starts": torch.from_numpy(self.starts), "weights": torch.from_numpy(self.weights)}


class SequenceReplay:
    """Episodes of `num_slots` parallel scene slots, `capacity` rows of up to `max_len` steps each."""

    def __init__(self, capacity: int, max_len: int, num_slots: int, num_uavs: int, obs_dim: int,
                 action_dim: int = 3, seed: int = 0, reward_groups: int = 0):
        if capacity < 2 * num_slots:
            raise ValueError(f"replay capacity ({capacity} episodes) must be at least twice num_slots "
                             f"({num_slots}) so that finished episodes remain while new ones are written")
        if max_len < 1:
            raise ValueError(f"max_len must be >= 1, got {max_len}")
        self.capacity, self.max_len, self.num_slots = capacity, max_len, num_slots
        self.num_uavs, self.obs_dim, self.action_dim = num_uavs, obs_dim, action_dim
        # np.zeros maps pages lazily: memory is committed only as rows are written
        self.obs = np.zeros((capacity, max_len + 1, num_uavs, obs_dim), np.float16)
        self.actions = np.zeros((capacity, max_len, num_uavs, action_dim), np.float32)
        self.reward_shape = (num_uavs, reward_groups) if reward_groups else (num_uavs,)  # (N, G): per reward group
        self.rewards = np.zeros((capacity, max_len) + self.reward_shape, np.float32)
        self.events = np.zeros((capacity, max_len), bool)
        self.length = np.zeros(capacity, np.int64)
        self.used = np.zeros(capacity, bool)  # the row holds (part of) an episode
        self.active = np.full(num_slots, -1, np.int64)  # row being written by each slot, -1 none
        self._next_row = 0
        self.rng = np.random.default_rng(seed)

    # ------------------------------------------------------------------ writing
    def _allocate(self) -> int:
        busy = set(self.active.tolist())
        for _ in range(self.capacity):
            row = self._next_row
            self._next_row = (self._next_row + 1) % self.capacity
            if row not in busy:
                self.length[row] = 0
                self.used[row] = True
                return row
        raise RuntimeError("no free replay row")  # unreachable: capacity >= 2 * num_slots

    def begin(self, obs: np.ndarray, slots: np.ndarray | None = None) -> None:
        """Start new episodes in `slots` (default all) with first observations obs (len(slots), N, F); a slot
        whose row has no step yet (e.g. the scenes were replaced at a curriculum stage change) restarts in it."""
        slots = np.arange(self.num_slots) if slots is None else np.asarray(slots)
        obs = np.asarray(obs)
        self._check(obs, (len(slots), self.num_uavs, self.obs_dim), "obs")
        for k, slot in enumerate(slots.tolist()):
            row = self.active[slot]
            if row < 0 or self.length[row] > 0:
                self.active[slot] = -1
                row = self._allocate()
                self.active[slot] = row
            self.obs[row, 0] = obs[k]

    def add(self, actions: np.ndarray, rewards: np.ndarray, next_obs: np.ndarray, dones: np.ndarray,
            reset_obs: np.ndarray | None = None, events: np.ndarray | None = None) -> None:
        """Record one step of every slot: actions (S, N, 3), rewards (S, N) (or (S, N, G)), next_obs (S, N, F) —
        the final observation for slots whose episode ended (dones (S,)) — and, for those, reset_obs (S, N, F) (the
        first observation of the next episode; rows of the other slots are ignored); events (S,) whether a UAV of
        the slot had a collision event in the step (default none)."""
        s, n = self.num_slots, self.num_uavs
        self._check(actions, (s, n, self.action_dim), "actions")
        self._check(rewards, (s,) + self.reward_shape, "rewards")
        self._check(next_obs, (s, n, self.obs_dim), "next_obs")
        if events is not None:
            self._check(events, (s,), "events")
        rows = self.active
        if (rows < 0).any():
            raise RuntimeError("call begin() before add()")
        t = self.length[rows]
        if (t >= self.max_len).any():
            raise RuntimeError(f"an episode ran past max_len={self.max_len} steps without done")
        self.actions[rows, t] = actions
        self.rewards[rows, t] = rewards
        self.obs[rows, t + 1] = next_obs
        self.events[rows, t] = False if events is None else np.asarray(events, bool)
        self.length[rows] = t + 1
        done_slots = np.flatnonzero(np.asarray(dones, bool))
        if len(done_slots):
            if reset_obs is None:
                raise ValueError("reset_obs is needed when an episode ends (dones has a True entry)")
            self._check(reset_obs, (s, n, self.obs_dim), "reset_obs")
            self.begin(np.asarray(reset_obs)[done_slots], done_slots)

    @staticmethod
    def _check(x, shape, name) -> None:
        if np.shape(x) != shape:
            raise ValueError(f"{name} must have shape {shape}, got {np.shape(x)}")

    # ------------------------------------------------------------------ sampling
    @property
    def steps(self) -> int:
        """Recorded steps (of all UAVs together) currently held."""
        return int(self.length[self.used].sum())

    def num_windows(self, seq_len: int) -> int:
        return int(np.maximum(self.length[self.used] - seq_len + 1, 0).sum())

    def event_positions(self, seq_len: int) -> tuple[np.ndarray, np.ndarray]:
        """(rows, starts) of every window position whose `seq_len` training steps hold a collision event."""
        c = np.zeros((self.capacity, self.max_len + 1), np.int64)
        np.cumsum(self.events, axis=1, out=c[:, 1:])
        s = np.arange(self.max_len - seq_len + 1)
        hit = c[:, s + seq_len] > c[:, s]  # (C, T - L + 1): events in [s, s + L)
        hit &= self.used[:, None] & (s[None, :] <= self.length[:, None] - seq_len)
        return np.nonzero(hit)

    def holds_event(self, rows: np.ndarray, starts: np.ndarray, seq_len: int) -> np.ndarray:
        """Whether each window's `seq_len` training steps hold a collision event: (B,) bool."""
        return self.events[rows[:, None], starts[:, None] + np.arange(seq_len)].any(axis=1)

    def sample(self, batch: int, seq_len: int, burn_in: int = 0, event_share: float = 0.0) -> SequenceBatch:
        """`batch` windows (see the module docstring); training starts uniform over all valid positions, or
        for `event_share` of them over the positions whose training steps hold a collision event."""
        if seq_len < 1 or burn_in < 0:
            raise ValueError(f"seq_len must be >= 1 and burn_in >= 0, got {seq_len}, {burn_in}")
        if not 0.0 <= event_share < 1.0:
            raise ValueError(f"event_share must be in [0, 1), got {event_share}")
        starts_per_row = np.where(self.used, np.maximum(self.length - seq_len + 1, 0), 0)
        total = int(starts_per_row.sum())
        if total == 0:
            raise ValueError(f"no episode in the replay has {seq_len} recorded steps yet")
        n_event = min(int(round(event_share * batch)), batch - 1)  # at least one uniform window: weights > 0
        ev_rows, ev_starts = self.event_positions(seq_len) if n_event else (np.empty(0, np.int64),) * 2
        if len(ev_rows) == 0:
            n_event = 0
        flat = self.rng.integers(total, size=batch - n_event)  # uniform over (row, start) pairs
        cum = np.cumsum(starts_per_row)
        rows = np.searchsorted(cum, flat, side="right")
        s = flat - (cum[rows] - starts_per_row[rows])  # training start within the row
        weights = np.ones(batch, np.float32)
        if n_event:
            pick = self.rng.integers(len(ev_rows), size=n_event)
            rows, s = np.r_[rows, ev_rows[pick]], np.r_[s, ev_starts[pick]]
            # p_uniform / p_mix with p_mix = (1 - f) / total + f [event] / n_events, over its largest 1 / (1 - f)
            f, event = n_event / batch, self.holds_event(rows, s, seq_len)
            weights = ((1.0 - f) / ((1.0 - f) + f * total / len(ev_rows) * event)).astype(np.float32)
        first_t = s - burn_in
        w = burn_in + seq_len
        t_obs = first_t[None, :] + np.arange(w + 1)[:, None]  # (W + 1, B) episode step of each index
        t_act = t_obs[:-1]
        valid = t_obs >= 0
        obs = self.obs[rows[None, :], np.maximum(t_obs, 0)].astype(np.float32)
        actions = self.actions[rows[None, :], np.maximum(t_act, 0)]
        rewards = self.rewards[rows[None, :], np.maximum(t_act, 0)]
        obs[~valid] = 0.0
        actions[~valid[:-1]] = 0.0
        rewards[~valid[:-1]] = 0.0
        return SequenceBatch(obs=obs, actions=actions, rewards=rewards, valid=valid, starts=t_obs == 0,
                             rows=rows, first_t=first_t, burn_in=burn_in, weights=weights)

    # ------------------------------------------------------------------ persistence
    def _shape(self) -> list[int]:
        return [self.capacity, self.max_len, self.num_slots, self.num_uavs, self.obs_dim, self.action_dim,
                *self.reward_shape[1:]]

    def state_dict(self) -> dict:
        """The filled rows only (tensors, ints and the RNG state): what `load_state_dict` restores."""
        rows = np.flatnonzero(self.used)
        top = int(self.length[rows].max()) if len(rows) else 0
        return {
            "shape": self._shape(),
            "rows": torch.from_numpy(rows.copy()),
            "length": torch.from_numpy(self.length[rows].copy()),
            "obs": torch.from_numpy(self.obs[rows, : top + 1]),  # fancy indexing copies already
            "actions": torch.from_numpy(self.actions[rows, :top]),
            "rewards": torch.from_numpy(self.rewards[rows, :top]),
            "events": torch.from_numpy(self.events[rows, :top]),
            "active": self.active.tolist(),
            "next_row": int(self._next_row),
            "rng": self.rng.bit_generator.state,
        }

    def load_state_dict(self, state: dict) -> None:
        shape = self._shape()
        if list(state["shape"]) != shape:
            raise ValueError(f"replay state has shape {list(state['shape'])}, this buffer {shape}")
        rows = state["rows"].numpy()
        top = state["actions"].shape[1]
        self.length[:] = 0
        self.used[:] = False
        self.used[rows] = True
        self.length[rows] = state["length"].numpy()
        self.obs[rows, : top + 1] = state["obs"].numpy()
        self.actions[rows, :top] = state["actions"].numpy()
        self.rewards[rows, :top] = state["rewards"].numpy()
        self.events[:] = False
        if "events" in state:  # replays saved before events were recorded hold none
            self.events[rows, :top] = state["events"].numpy()
        self.active[:] = state["active"]
        self._next_row = int(state["next_row"])
        self.rng.bit_generator.state = state["rng"]


def save_replay(path: str | Path, replay: SequenceReplay, step: int) -> Path:
    """Write the replay atomically (temp file + fsync + rename), tagged with the training step."""
    return atomic_torch_save({"format": "flightgnn-replay", "step": int(step), "replay": replay.state_dict()}, path)


def load_replay(path: str | Path, replay: SequenceReplay, step: int) -> str | None:
    """Fill `replay` from `path` if it holds the buffer of training step `step`; else say why not.

    Returns None on success, or the reason the buffer was not restored (missing file, other step, bad file).
    """
    path = Path(path)
    if not path.is_file():
        return f"no replay file at {path}"
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # truncated or corrupt file
        return f"replay file {path} is unreadable ({type(e).__name__})"
    if not isinstance(data, dict) or data.get("format") != "flightgnn-replay":
        return f"{path} is not a flightgnn replay file"
    if int(data["step"]) != int(step):
        return f"replay file {path} is from step {data['step']:,}, the checkpoint from step {step:,}"
    try:
        replay.load_state_dict(data["replay"])
    except (KeyError, ValueError) as e:
        return f"replay file {path} does not fit this run: {e}"
    return None
