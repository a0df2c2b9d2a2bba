"""Sequence replay (flightgnn.replay): windows stay inside one episode, ring reuse, persistence."""

import numpy as np
import pytest
import torch

from flightgnn.replay import SequenceReplay, load_replay, save_replay

N, F = 2, 3


def _obs(episode: int, step: int, slots: int) -> np.ndarray:
    """Observation tagged with (episode id, step) so that a sample says where it came from."""
    o = np.zeros((slots, N, F), np.float32)
    o[..., 0], o[..., 1] = episode, step
    o[:, :, 2] = np.arange(slots)[:, None]
    return o


def _fill(replay: SequenceReplay, episodes: int, length: int, partial: int = 0,
          event_steps: dict[tuple[int, int], list[int]] | None = None) -> None:
    """`episodes` full episodes of `length` steps on every slot, then `partial` steps of one more;
    event_steps[(episode, slot)] lists the steps with a collision event (default none)."""
    slots, event_steps = replay.num_slots, event_steps or {}
    replay.begin(_obs(0, 0, slots))
    for ep in range(episodes + 1):
        steps = length if ep < episodes else partial
        for t in range(steps):
            done = np.full(slots, t == length - 1)
            actions = np.full((slots, N, 3), ep * 1000 + t, np.float32)
            events = np.array([t in event_steps.get((ep, k), []) for k in range(slots)])
            replay.add(actions, np.full((slots, N), t, np.float32), _obs(ep, t + 1, slots), done,
                       _obs(ep + 1, 0, slots) if done.any() else None, events=events)


def test_windows_never_cross_episode_boundaries_and_pad_before_the_start():
    replay = SequenceReplay(capacity=8, max_len=10, num_slots=2, num_uavs=N, obs_dim=F, seed=0)
    _fill(replay, episodes=3, length=10, partial=6)
    batch = replay.sample(512, seq_len=4, burn_in=3)
    w = 7
    assert batch.obs.shape == (w + 1, 512, N, F) and batch.actions.shape == (w, 512, N, 3)
    for b in range(512):
        valid = batch.valid[:, b]
        ep = batch.obs[valid, b, :, 0]
        assert (ep == ep[0]).all(), "a window mixes episodes"
        steps = batch.obs[valid, b, 0, 1]
        np.testing.assert_array_equal(steps, np.arange(len(steps)) + max(batch.first_t[b], 0))  # consecutive
        assert (batch.obs[~valid, b] == 0).all(), "padding before the episode start is zero"
        assert valid[3:].all(), "the trained steps must all be real"
        assert batch.starts[:, b].sum() == (batch.first_t[b] <= 0)  # the episode start, if inside the window
        if batch.first_t[b] <= 0:
            assert batch.starts[-batch.first_t[b], b]
        # actions and rewards line up with the observation they were taken in
        act_valid = valid[:-1]
        np.testing.assert_array_equal(batch.rewards[act_valid, b, 0], batch.obs[:-1][act_valid, b, 0, 1])
        np.testing.assert_array_equal(batch.actions[act_valid, b, 0, 0] % 1000, batch.obs[:-1][act_valid, b, 0, 1])
    # every window start is drawn: training starts 0..6 in full episodes, 0..2 in the partial ones
    assert set(batch.first_t + 3) == set(range(7))
    assert replay.steps == 2 * (3 * 10 + 6) and replay.num_windows(4) == 2 * (3 * 7 + 3)


def test_ring_reuses_the_oldest_rows_but_never_one_being_written():
    replay = SequenceReplay(capacity=4, max_len=5, num_slots=2, num_uavs=N, obs_dim=F, seed=1)
    _fill(replay, episodes=3, length=5, partial=2)  # 8 episodes in a 4-row ring; the 2 in progress survive
    held = {int(replay.obs[r, 0, 0, 0]) for r in np.flatnonzero(replay.used)}
    assert held == {2, 3}  # episode 2 (finished) and 3 (in progress) on both slots
    assert sorted(replay.length[replay.active].tolist()) == [2, 2]
    with pytest.raises(ValueError, match="no episode in the replay has 9"):
        replay.sample(4, seq_len=9)


def test_begin_on_a_row_with_no_step_yet_restarts_it_in_place():
    """A curriculum stage change replaces the scenes right after their reset: the new first observations
    overwrite the old ones in the same rows, and no empty row is left behind."""
    replay = SequenceReplay(capacity=6, max_len=5, num_slots=2, num_uavs=N, obs_dim=F)
    _fill(replay, episodes=1, length=5)  # one episode per slot, and the next ones begun (0 steps each)
    rows = replay.active.copy()
    replay.begin(_obs(7, 0, 2))
    np.testing.assert_array_equal(replay.active, rows)
    assert (replay.obs[rows, 0, :, 0] == 7).all() and replay.used.sum() == 4
    replay.add(np.zeros((2, N, 3)), np.zeros((2, N)), _obs(7, 1, 2), np.zeros(2, bool))
    replay.begin(_obs(8, 0, 2))  # a row with a step in it is kept, and a new one started
    assert replay.used.sum() == 6 and not np.isin(replay.active, rows).any()


def test_add_checks_shapes_and_needs_reset_obs_at_episode_ends():
    replay = SequenceReplay(capacity=4, max_len=5, num_slots=2, num_uavs=N, obs_dim=F)
    with pytest.raises(RuntimeError, match="begin"):
        replay.add(np.zeros((2, N, 3)), np.zeros((2, N)), np.zeros((2, N, F)), np.zeros(2, bool))
    replay.begin(np.zeros((2, N, F)))
    with pytest.raises(ValueError, match="actions must have shape"):
        replay.add(np.zeros((2, N, 2)), np.zeros((2, N)), np.zeros((2, N, F)), np.zeros(2, bool))
    with pytest.raises(ValueError, match="reset_obs"):
        replay.add(np.zeros((2, N, 3)), np.zeros((2, N)), np.zeros((2, N, F)), np.ones(2, bool))
    with pytest.raises(ValueError, match="twice num_slots"):
        SequenceReplay(capacity=3, max_len=5, num_slots=2, num_uavs=N, obs_dim=F)


def test_save_and_load_round_trip_and_refusals(tmp_path):
    a = SequenceReplay(capacity=6, max_len=5, num_slots=2, num_uavs=N, obs_dim=F, seed=3)
    _fill(a, episodes=2, length=5, partial=3)
    path = save_replay(tmp_path / "r.pt", a, step=123)
    b = SequenceReplay(capacity=6, max_len=5, num_slots=2, num_uavs=N, obs_dim=F, seed=99)
    assert load_replay(path, b, step=123) is None
    for name in ("obs", "actions", "rewards", "length", "used", "active"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    sa, sb = a.sample(16, 2, 1), b.sample(16, 2, 1)  # the RNG state travels too
    np.testing.assert_array_equal(sa.obs, sb.obs)
    assert "from step 123" in load_replay(path, b, step=124)
    assert "no replay file" in load_replay(tmp_path / "missing.pt", b, step=123)
    (tmp_path / "bad.pt").write_bytes(path.read_bytes()[:100])
    assert "unreadable" in load_replay(tmp_path / "bad.pt", b, step=123)
    torch.save({"x": 1}, tmp_path / "foreign.pt")
    assert "not a flightgnn replay" in load_replay(tmp_path / "foreign.pt", b, step=123)
    other = SequenceReplay(capacity=6, max_len=5, num_slots=2, num_uavs=N + 1, obs_dim=F)
    assert "does not fit" in load_replay(path, other, step=123)


def test_reward_groups_are_stored_sampled_saved_and_checked(tmp_path):
    """reward_groups = G: rewards (S, N, G) per step, windows carry them, and a buffer of another G refuses
    the saved state."""
    a = SequenceReplay(capacity=6, max_len=5, num_slots=2, num_uavs=N, obs_dim=F, seed=3, reward_groups=3)
    a.begin(_obs(0, 0, 2))
    with pytest.raises(ValueError, match="rewards"):
        a.add(np.zeros((2, N, 3), np.float32), np.zeros((2, N), np.float32), _obs(0, 1, 2), np.zeros(2, bool))
    for t in range(4):
        r = np.stack([np.full((2, N), t), np.full((2, N), -t), np.full((2, N), 10 * t)], -1).astype(np.float32)
        a.add(np.zeros((2, N, 3), np.float32), r, _obs(0, t + 1, 2), np.zeros(2, bool))
    batch = a.sample(8, 2)
    assert batch.rewards.shape == (2, 8, N, 3)
    step = batch.obs[:-1, :, 0, 1]  # the step each reward was earned at, from the tagged observations
    np.testing.assert_array_equal(batch.rewards[..., 0, :], np.stack([step, -step, 10 * step], -1))
    path = save_replay(tmp_path / "r.pt", a, step=7)
    b = SequenceReplay(capacity=6, max_len=5, num_slots=2, num_uavs=N, obs_dim=F, reward_groups=3)
    assert load_replay(path, b, step=7) is None
    np.testing.assert_array_equal(a.rewards, b.rewards)
    ungrouped = SequenceReplay(capacity=6, max_len=5, num_slots=2, num_uavs=N, obs_dim=F)
    assert "does not fit" in load_replay(path, ungrouped, step=7)


def test_event_share_draws_that_share_of_windows_over_the_collision_steps(tmp_path):
    """With event_share 0.5 half the windows hold an event in their trained steps, drawn over every position
    that does; the rest stay uniform. The events are saved and restored with the buffer."""
    replay = SequenceReplay(capacity=8, max_len=20, num_slots=2, num_uavs=N, obs_dim=F, seed=0)
    _fill(replay, episodes=2, length=20, event_steps={(0, 1): [12], (1, 0): [3]})
    rows, starts = replay.event_positions(seq_len=4)
    held = {(int(replay.obs[r, 0, 0, 0]), int(replay.obs[r, 0, 0, 2]), int(s)) for r, s in zip(rows, starts)}
    assert held == {(0, 1, s) for s in range(9, 13)} | {(1, 0, s) for s in range(0, 4)}

    def event_windows(batch):
        trained = batch.obs[batch.burn_in:-1, :, 0, 1]  # the episode step each trained action was taken at
        ep, slot = batch.obs[-1, :, 0, 0], batch.obs[-1, :, 0, 2]
        return np.array([any(t in {(0, 1): [12], (1, 0): [3]}.get((int(e), int(k)), []) for t in trained[:, b])
                         for b, (e, k) in enumerate(zip(ep, slot))])

    uniform = replay.sample(4000, seq_len=4, burn_in=2)
    shared = replay.sample(4000, seq_len=4, burn_in=2, event_share=0.5)
    base = event_windows(uniform).mean()  # 8 event windows of 2 x 2 x 17 positions: ~0.12
    assert abs(base - 8 / 68) < 0.03
    assert abs(event_windows(shared).mean() - (0.5 + 0.5 * 8 / 68)) < 0.03
    assert set(shared.first_t[-2000:] + 2) == set(range(0, 4)) | set(range(9, 13))  # every event position drawn
    # importance weights: 1 without an event, (1 - f) / ((1 - f) + f * 68 / 8) with one; weighted, the mix
    # has the uniform replay's share of event windows
    assert (uniform.weights == 1).all()
    hit = event_windows(shared)
    np.testing.assert_allclose(shared.weights[~hit], 1.0)
    np.testing.assert_allclose(shared.weights[hit], 0.5 / (0.5 + 0.5 * 68 / 8), rtol=1e-6)
    assert abs((shared.weights * hit).sum() / shared.weights.sum() - 8 / 68) < 0.03
    path = save_replay(tmp_path / "r.pt", replay, step=1)
    other = SequenceReplay(capacity=8, max_len=20, num_slots=2, num_uavs=N, obs_dim=F)
    assert load_replay(path, other, step=1) is None
    np.testing.assert_array_equal(other.events, replay.events)
    with pytest.raises(ValueError, match="event_share"):
        replay.sample(4, seq_len=4, event_share=1.0)
    with pytest.raises(ValueError, match="events must have shape"):
        replay.add(np.zeros((2, N, 3)), np.zeros((2, N)), np.zeros((2, N, F)), np.zeros(2, bool), events=np.zeros(3))


def test_event_share_without_any_event_is_the_uniform_draw():
    a, b = (SequenceReplay(capacity=8, max_len=10, num_slots=2, num_uavs=N, obs_dim=F, seed=0) for _ in range(2))
    for replay in (a, b):
        _fill(replay, episodes=2, length=10, event_steps={})
    shared, uniform = a.sample(64, seq_len=4, event_share=0.5), b.sample(64, seq_len=4)
    assert len(a.event_positions(4)[0]) == 0 and (shared.weights == 1).all()
    np.testing.assert_array_equal(shared.obs, uniform.obs)


def test_events_of_a_reused_row_and_of_an_old_file_are_not_read(tmp_path):
    """A ring row reused by a new episode keeps its old event flags past the new length: never drawn; a row
    in progress is drawn up to its newest step; a buffer saved before events were recorded loads with none."""
    replay = SequenceReplay(capacity=4, max_len=10, num_slots=2, num_uavs=N, obs_dim=F, seed=0)
    _fill(replay, episodes=1, length=10, event_steps={(0, 0): [8], (0, 1): [8]})
    assert len(replay.event_positions(4)[0]) == 2 * 2  # windows starting at 5 and 6 of episode 0, both slots
    for t in range(10):  # episode 1, no event; then episode 2 begins in episode 0's rows
        done = np.full(2, t == 9)
        replay.add(np.zeros((2, N, 3)), np.zeros((2, N)), _obs(1, t + 1, 2), done, _obs(2, 0, 2) if t == 9 else None)
    assert len(replay.event_positions(1)[0]) == 0  # episode 0's flags are still in those rows, past length 0
    replay.add(np.zeros((2, N, 3)), np.zeros((2, N)), _obs(2, 1, 2), np.zeros(2, bool), events=np.array([False, True]))
    rows, starts = replay.event_positions(1)
    assert rows.tolist() == [replay.active[1]] and starts.tolist() == [0]
    path = save_replay(tmp_path / "r.pt", replay, step=1)
    data = torch.load(path, weights_only=True)
    del data["replay"]["events"]
    torch.save(data, path)
    assert load_replay(path, replay, step=1) is None and not replay.events.any()


def test_an_event_share_near_one_keeps_a_uniform_window():
    replay = SequenceReplay(capacity=8, max_len=20, num_slots=2, num_uavs=N, obs_dim=F, seed=0)
    _fill(replay, episodes=1, length=20, event_steps={(0, 1): [12]})
    batch = replay.sample(32, seq_len=4, event_share=0.99)
    assert (batch.weights > 0).all()  # round(0.99 * 32) = 32 event windows would weigh 0 each
