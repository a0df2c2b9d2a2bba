"""MAPPO's pure functions (flightgnn.mappo) against numbers derived by hand."""

import math

import pytest
import torch

from flightgnn import mappo


def test_gae_hand_computed_with_truncation_bootstrap():
    # T = 3 steps of one scene with one UAV; the episode ends (by truncation) after step 1, so step 1
    # bootstraps from V(final observation) = next_values[1] and no advantage flows from step 2 into 1.
    # gamma = 0.9, lam = 0.5, gamma * lam = 0.45.
    rewards = torch.tensor([1.0, 2.0, 3.0]).reshape(3, 1, 1)
    values = torch.tensor([0.5, 1.0, 1.5]).reshape(3, 1, 1)
    next_values = torch.tensor([1.0, 1.5, 2.0]).reshape(3, 1, 1)
    ends = torch.tensor([False, True, False]).reshape(3, 1)
    # deltas: d0 = 1 + 0.9 * 1.0 - 0.5 = 1.4;  d1 = 2 + 0.9 * 1.5 - 1.0 = 2.35;  d2 = 3 + 0.9 * 2.0 - 1.5 = 3.3
    # A2 = d2 = 3.3;  A1 = d1 + 0.45 * (1 - 1) * A2 = 2.35;  A0 = d0 + 0.45 * A1 = 1.4 + 1.0575 = 2.4575
    # returns = A + V = 2.9575, 3.35, 4.8
    adv, ret = mappo.gae(rewards, values, next_values, ends, gamma=0.9, lam=0.5)
    assert adv.shape == (3, 1, 1)
    assert adv.flatten().tolist() == pytest.approx([2.4575, 2.35, 3.3])
    assert ret.flatten().tolist() == pytest.approx([2.9575, 3.35, 4.8])


def test_gae_lambda_one_is_discounted_return_minus_value():
    # lam = 1, no episode end: A_0 = sum_t gamma^t r_t + gamma^T V(s_T) - V(s_0)
    torch.manual_seed(0)
    r, v, vn = torch.rand(5, 2, 3), torch.rand(5, 2, 3), torch.rand(5, 2, 3)
    vn[:-1] = v[1:]  # consistent next values within the rollout
    adv, _ = mappo.gae(r, v, vn, torch.zeros(5, 2, dtype=torch.bool), gamma=0.8, lam=1.0)
    expected = sum(0.8**t * r[t] for t in range(5)) + 0.8**5 * vn[-1] - v[0]
    torch.testing.assert_close(adv[0], expected)


def test_gae_per_uav_ends_and_batch_independence():
    r, v, vn = torch.rand(4, 3, 2), torch.rand(4, 3, 2), torch.rand(4, 3, 2)
    ends = torch.rand(4, 3) > 0.5
    adv, _ = mappo.gae(r, v, vn, ends, 0.99, 0.95)
    for b in range(3):  # each scene on its own gives the same numbers
        adv_b, _ = mappo.gae(r[:, b:b + 1], v[:, b:b + 1], vn[:, b:b + 1], ends[:, b:b + 1], 0.99, 0.95)
        torch.testing.assert_close(adv[:, b:b + 1], adv_b)


def test_ppo_loss_arithmetic():
    # ratios r = 1.5, 0.5, 1.5, 0.5 with advantages +2, +2, -1, -1 and clip 0.2:
    #   min(r A, clip(r) A) = min(3.0, 2.4) = 2.4;  min(1.0, 1.6) = 1.0;  min(-1.5, -1.2) = -1.5;  min(-0.5, -0.8) = -0.8
    #   policy loss = -(2.4 + 1.0 - 1.5 - 0.8) / 4 = -0.275; every ratio is outside [0.8, 1.2]: clip fraction 1
    old = torch.zeros(4)
    new = torch.log(torch.tensor([1.5, 0.5, 1.5, 0.5]))
    adv = torch.tensor([2.0, 2.0, -1.0, -1.0])
    # values (value_clip 0.2): new 1.0 / old 0.5 / R 2.0: max((1-2)^2, (0.7-2)^2) = 1.69
    #                          new 0.0 / old 0.0 / R 1.0: max(1, 1) = 1
    #                          new 0.5 / old 0.5 / R 0.5: 0
    #                          new 2.0 / old 1.0 / R 0.0: max(4, 1.2^2) = 4
    #   value loss = 0.5 * (1.69 + 1 + 0 + 4) / 4 = 0.83625
    new_v = torch.tensor([1.0, 0.0, 0.5, 2.0])
    old_v = torch.tensor([0.5, 0.0, 0.5, 1.0])
    ret = torch.tensor([2.0, 1.0, 0.5, 0.0])
    ent = torch.ones(4)
    parts = mappo.ppo_loss(new, old, adv, new_v, old_v, ret, ent, clip=0.2, value_clip=0.2, vf_coef=0.5, ent_coef=0.01)
    assert parts.policy.item() == pytest.approx(-0.275)
    assert parts.value.item() == pytest.approx(0.83625)
    assert parts.entropy.item() == pytest.approx(1.0)
    # total = -0.275 + 0.5 * 0.83625 - 0.01 * 1 = 0.133125
    assert parts.total.item() == pytest.approx(0.133125)
    assert parts.clip_fraction.item() == pytest.approx(1.0)
    # approx KL = mean((r - 1) - log r) = ((0.5 - ln 1.5) + (-0.5 + ln 2)) / 2
    assert parts.approx_kl.item() == pytest.approx(((0.5 - math.log(1.5)) + (-0.5 + math.log(2))) / 2)
    # without value clipping: 0.5 * (1 + 1 + 0 + 4) / 4 = 0.75
    plain = mappo.ppo_loss(new, old, adv, new_v, old_v, ret, ent, value_clip=None)
    assert plain.value.item() == pytest.approx(0.75)
    # Huber with delta 1 (errors -1, -1, 0, 2): 0.5, 0.5, 0, 1 * (2 - 0.5) = 1.5 -> mean 0.625; delta 10 = MSE
    huber = mappo.ppo_loss(new, old, adv, new_v, old_v, ret, ent, value_clip=None, huber_delta=1.0)
    assert huber.value.item() == pytest.approx(0.625)
    wide = mappo.ppo_loss(new, old, adv, new_v, old_v, ret, ent, value_clip=None, huber_delta=10.0)
    assert wide.value.item() == pytest.approx(0.75)


def test_ppo_loss_gradient_is_zero_where_clipped():
    new = torch.log(torch.tensor([1.5, 1.1])).requires_grad_()
    adv = torch.tensor([1.0, 1.0])
    parts = mappo.ppo_loss(new, torch.zeros(2), adv, torch.zeros(2), torch.zeros(2), torch.zeros(2), torch.zeros(2))
    parts.policy.backward()
    # d/dlogp of -mean(r A): clipped entry 0, the other -r A / 2 = -0.55
    assert new.grad.tolist() == pytest.approx([0.0, -0.55])


def test_gaussian_log_prob_and_entropy_match_torch_distributions():
    torch.manual_seed(1)
    mean, log_std, a = torch.randn(7, 3), torch.randn(3) * 0.3, torch.randn(7, 3)
    ref = torch.distributions.Normal(mean, log_std.exp())
    torch.testing.assert_close(mappo.gaussian_log_prob(a, mean, log_std), ref.log_prob(a).sum(-1))
    torch.testing.assert_close(mappo.gaussian_entropy(log_std, torch.Size([7])), ref.entropy().sum(-1))


def test_value_norm_tracks_mean_and_std_and_inverts():
    vn = mappo.ValueNorm(beta=0.9)
    x = torch.tensor([10.0, 14.0])  # mean 12, std 2
    for _ in range(3):
        vn.update(x)
    # debiased EMAs of a constant batch are exact: mean 12, E[x^2] = 148, std = sqrt(148 - 144) = 2
    torch.testing.assert_close(vn.normalize(x), torch.tensor([-1.0, 1.0]))
    torch.testing.assert_close(vn.denormalize(vn.normalize(torch.tensor([3.0]))), torch.tensor([3.0]))


def test_value_norm_with_heads_keeps_one_statistic_per_last_axis_entry():
    norm = mappo.ValueNorm(beta=0.9, heads=2)
    x = torch.stack([torch.full((50, 3), -100.0), torch.randn(50, 3) * 5 + 200], dim=-1)  # [..., 2]
    for _ in range(200):
        norm.update(x)
    z = norm.normalize(x)
    assert z.shape == x.shape
    assert abs(float(z[..., 0].mean())) < 1e-3 and abs(float(z[..., 1].mean())) < 0.05
    assert 0.8 < float(z[..., 1].std()) < 1.2  # each head on its own scale
    torch.testing.assert_close(norm.denormalize(z), x, rtol=1e-4, atol=1e-3)


def test_n_step_returns_by_hand_stop_at_episode_and_rollout_ends():
    from flightgnn.mappo import n_step_returns

    r = torch.tensor([1.0, 2.0, 3.0]).reshape(3, 1, 1)
    v_next = torch.tensor([10.0, 20.0, 30.0]).reshape(3, 1, 1)
    open_ends = torch.zeros(3, 1, dtype=torch.bool)
    got = lambda ends, n: n_step_returns(r, v_next, ends, 0.5, n).flatten().tolist()  # noqa: E731
    assert got(open_ends, 1) == [6.0, 12.0, 18.0]
    assert got(open_ends, 2) == [7.0, 11.0, 18.0]
    assert got(open_ends, 3) == [6.5, 11.0, 18.0]  # 1 + .5*2 + .25*3 + .125*30: the rollout's last V
    ended = torch.tensor([[False], [True], [False]])
    assert got(ended, 3) == [7.0, 12.0, 18.0]  # the episode ends after step 1: its final V bootstraps


def test_n_step_returns_without_episode_ends_equal_the_off_policy_n_step_targets():
    from flightgnn.mappo import n_step_returns
    from flightgnn.offpolicy import n_step_targets

    g = torch.Generator().manual_seed(0)
    r, v_next = torch.randn(7, 2, 3, generator=g), torch.randn(7, 2, 3, generator=g)
    for n in (1, 3, 10):
        torch.testing.assert_close(n_step_returns(r, v_next, torch.zeros(7, 2, dtype=torch.bool), 0.9, n),
                                   n_step_targets(r, v_next, 0.9, 1.0, n))
    with pytest.raises(ValueError, match="n must be >= 1"):
        n_step_returns(r, v_next, torch.zeros(7, 2, dtype=torch.bool), 0.9, 0)


def test_future_max_looks_k_steps_ahead_within_the_episode_and_flags_cut_windows():
    from flightgnn.mappo import future_max

    x = torch.tensor([0.0, 0.2, 0.0, 0.9, 0.0, 0.0, 0.5, 0.0]).reshape(8, 1, 1)
    ends = torch.zeros(8, 1, dtype=torch.bool)
    ends[3] = True  # an episode ends after step 3: step 4's danger is another episode's
    y, whole = future_max(x, ends, 3)
    torch.testing.assert_close(y.flatten(), torch.tensor([0.2, 0.9, 0.9, 0.9, 0.5, 0.5, 0.5, 0.0]))
    assert whole.flatten().tolist() == [True] * 6 + [False, False]  # the last two windows run past the rollout
    y1, whole1 = future_max(x, ends, 1)
    torch.testing.assert_close(y1, x)
    assert bool(whole1.all())
