"""The EC attention layer and the networks (flightgnn.nets) against torch_geometric and a plain loop."""

import copy
import math

import pytest
import torch

from flightgnn.nets import ALGOS, ECLayer, ModelConfig, build_actor, build_critic, ec_attention

D, F_NODE, F_EDGE, HEADS, K = 16, 14, 7, 4, 13


def _inputs(seed=0, lead=(3, 5), edge_dim=F_EDGE):
    g = torch.Generator().manual_seed(seed)
    x_i = torch.randn(lead + (D,), generator=g)
    x_j = torch.randn(lead + (K, F_NODE), generator=g)
    e = torch.randn(lead + (K, edge_dim), generator=g)
    mask = torch.rand(lead + (K,), generator=g) > 0.4
    mask[..., -1] = True  # the own target is always present
    return x_i, x_j, e, mask


def _layer(coupled=True, seed=0):
    torch.manual_seed(seed)
    layer = ECLayer(D, F_NODE, F_EDGE if coupled else 1, HEADS, coupled=coupled)
    with torch.no_grad():  # non-zero biases so that they are tested too
        for p in layer.parameters():
            p.add_(0.1 * torch.randn_like(p))
    return layer


def _loop_reference(layer: ECLayer, x_i, x_j, e, mask):
    """The paper's formulas one UAV, one head, one neighbour at a time (plain Python loops)."""
    w_k, w_v = layer.key_value_weights()
    dk = D // HEADS
    out = torch.zeros_like(x_i)
    for idx in torch.cartesian_prod(*[torch.arange(s) for s in x_i.shape[:-1]]):
        idx = tuple(idx.tolist())
        q = layer.lin_query(x_i[idx])
        slots = [j for j in range(K) if mask[idx + (j,)]]
        agg = torch.zeros(D)
        for h in range(HEADS):
            hs = slice(h * dk, (h + 1) * dk)
            keys, values = [], []
            for j in slots:
                s = torch.cat([x_j[idx + (j,)], e[idx + (j,)]])
                keys.append(w_k[hs] @ s + layer.lin_key.bias[hs])
                values.append(w_v[hs] @ s + layer.lin_value.bias[hs])
            scores = torch.stack([q[hs] @ k / math.sqrt(dk) for k in keys])
            alpha = torch.softmax(scores, 0)
            agg[hs] = sum(a * v for a, v in zip(alpha, values))
        out[idx] = torch.relu(agg) + x_i[idx]
    return out


@pytest.mark.parametrize("coupled", [True, False])
def test_layer_matches_per_neighbour_loop(coupled):
    layer = _layer(coupled)
    x_i, x_j, e, mask = _inputs(edge_dim=F_EDGE if coupled else 1, lead=(2, 3))
    with torch.no_grad():
        fast = layer(x_i, x_j, e, mask)
        torch.testing.assert_close(fast, _loop_reference(layer, x_i, x_j, e, mask), atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(fast, layer.forward_reference(x_i, x_j, e, mask), atol=1e-5, rtol=1e-5)


def _pyg_graph(x_i, x_j, e, mask, coupled):
    """One destination node per UAV; one source node per unmasked slot, carrying x_j || e_ij (coupled) or
    x_j with edge attribute e_ij (InforMARL form)."""
    dst = x_i.reshape(-1, D)
    m = mask.reshape(-1, K)
    ego_index, slot_index = torch.nonzero(m, as_tuple=True)
    xj, ee = x_j.reshape(-1, K, F_NODE)[ego_index, slot_index], e.reshape(-1, K, e.shape[-1])[ego_index, slot_index]
    src = torch.cat([xj, ee], dim=-1) if coupled else xj
    edge_index = torch.stack([torch.arange(len(ego_index)), ego_index])
    return src, dst, edge_index, (None if coupled else ee)


@pytest.mark.parametrize("coupled", [True, False])
def test_layer_matches_torch_geometric_transformerconv(coupled):
    pyg = pytest.importorskip("torch_geometric.nn")
    layer = _layer(coupled, seed=3)
    x_i, x_j, e, mask = _inputs(seed=4, edge_dim=F_EDGE if coupled else 1)
    src_dim = F_NODE + F_EDGE if coupled else F_NODE
    conv = pyg.TransformerConv((src_dim, D), D // HEADS, heads=HEADS, concat=True, root_weight=False,
                               edge_dim=None if coupled else 1)
    with torch.no_grad():
        for name in ("lin_query", "lin_key", "lin_value"):
            getattr(conv, name).weight.copy_(getattr(layer, name).weight)
            getattr(conv, name).bias.copy_(getattr(layer, name).bias)
        if not coupled:
            conv.lin_edge.weight.copy_(layer.lin_edge.weight)
        src, dst, edge_index, edge_attr = _pyg_graph(x_i, x_j, e, mask, coupled)
        ref = torch.relu(conv((src, dst), edge_index, edge_attr=edge_attr)).reshape(x_i.shape) + x_i
        torch.testing.assert_close(layer(x_i, x_j, e, mask), ref, atol=1e-5, rtol=1e-5)


def test_masked_slots_are_ignored_and_empty_rows_give_the_residual():
    layer = _layer()
    x_i, x_j, e, mask = _inputs(seed=5)
    with torch.no_grad():
        base = layer(x_i, x_j, e, mask)
        noisy_j, noisy_e = x_j.clone(), e.clone()
        noisy_j[~mask] = 1e3 * torch.randn_like(noisy_j[~mask])
        noisy_e[~mask] = -1e3
        torch.testing.assert_close(layer(x_i, noisy_j, noisy_e, mask), base)
        empty = torch.zeros_like(mask)
        torch.testing.assert_close(layer(x_i, x_j, e, empty), x_i)  # sigma(0) + x_i


def test_ec_attention_reference_shapes_and_weights_sum_to_one():
    q, keys, values = torch.randn(2, 8), torch.randn(2, K, 8), torch.ones(2, K, 8)
    mask = torch.rand(2, K) > 0.3
    mask[:, 0] = True
    # values all ones: every head's output is sum_j alpha_j = 1
    torch.testing.assert_close(ec_attention(q, keys, values, mask, heads=2), torch.ones(2, 8))


@pytest.mark.parametrize("node_embed", [False, True])
@pytest.mark.parametrize("algo", ALGOS)
def test_networks_shapes_and_action_range(algo, node_embed):
    torch.manual_seed(0)
    cfg = ModelConfig(algo=algo, hidden=32, heads=4, node_embed=16 * node_embed)
    actor, critic = build_actor(cfg), build_critic(cfg)
    b, n = 4, 5
    ego, nodes = 10 * torch.randn(b, n, 6), 10 * torch.randn(b, n, K, 14)
    edges, mask = 10 * torch.randn(b, n, K, 7), torch.rand(b, n, K) > 0.5
    with torch.no_grad():
        a = actor(ego, nodes, edges, mask)
        assert a.shape == (b, n, 3) and a.dtype == torch.float32
        assert a.abs().max() <= 1.0
        if actor.recurrent:
            h = critic.initial_state(b, n)
            v, h2 = critic.step(ego, nodes, edges, mask, h)
            assert h2.shape == (b, n, cfg.hidden)
        else:
            v = critic(ego, nodes, edges, mask)
    assert v.shape == (b, n)


def test_graph_critic_pools_over_uavs_and_is_permutation_equivariant():
    torch.manual_seed(1)
    critic = build_critic(ModelConfig(hidden=32))
    ego, nodes = torch.randn(2, 5, 6), torch.randn(2, 5, K, 14)
    edges, mask = torch.randn(2, 5, K, 7), torch.rand(2, 5, K) > 0.5
    perm = torch.tensor([3, 0, 4, 1, 2])
    with torch.no_grad():
        v = critic(ego, nodes, edges, mask)
        vp = critic(ego[:, perm], nodes[:, perm], edges[:, perm], mask[:, perm])
        torch.testing.assert_close(vp, v[:, perm])
        # UAV 0's value depends on the other UAVs (the mean pool)
        ego2 = ego.clone()
        ego2[:, 1:] += 1.0
        assert not torch.allclose(critic(ego2, nodes, edges, mask)[:, 0], v[:, 0])


@pytest.mark.parametrize("algo", ["ec-informappo", "informappo"])
def test_embedded_nodes_ignore_what_masked_slots_hold(algo):
    """With node_embed the padding embeds to non-zero vectors; the mask, not the zeros, must hide it."""
    torch.manual_seed(2)
    actor = build_actor(ModelConfig(algo=algo, hidden=32, node_embed=16))
    ego, nodes = torch.randn(3, 5, 6), torch.randn(3, 5, K, 14)
    edges, mask = torch.randn(3, 5, K, 7), torch.rand(3, 5, K) > 0.5
    junk_nodes, junk_edges = nodes.clone(), edges.clone()
    junk_nodes[~mask] = 100.0
    junk_edges[~mask] = -100.0
    with torch.no_grad():
        torch.testing.assert_close(actor(ego, junk_nodes, junk_edges, mask),
                                   actor(ego, nodes, edges, mask))
        changed = nodes.clone()
        changed[mask] += 1.0
        assert not torch.allclose(actor(ego, changed, edges, mask), actor(ego, nodes, edges, mask))


@pytest.mark.parametrize("bad", [-1, True, 2.5])
def test_node_embed_must_be_a_width(bad):
    with pytest.raises(ValueError, match="node_embed"):
        ModelConfig(node_embed=bad)


@pytest.mark.parametrize("bad", [{"entity_mlp": -1}, {"layers": 0}, {"entity_mlp": 16, "node_embed": 16}])
def test_encoder_options_are_checked(bad):
    with pytest.raises(ValueError, match="entity_mlp|layers|node_embed"):
        ModelConfig(**bad)


def test_entity_encoder_reads_every_slot_in_the_egos_frame():
    """entity_mlp embeds node_j || ego_i: the same node seen by two egos with other velocities embeds
    differently, and stacked layers and the ego beside the aggregate change the head's input width."""
    cfg = ModelConfig(hidden=32, heads=4, entity_mlp=16, layers=2, head_ego=True)
    actor = build_actor(cfg)
    assert actor.encoder.out_dim == 64 and len(actor.encoder.more_layers) == 1
    ego = torch.zeros(1, 2, 6)
    ego[0, 1, 3] = 1.5  # UAV 1 moves
    nodes = torch.zeros(1, 2, 13, 14)
    nodes[..., 0, 0], nodes[..., 0, 4] = 1.0, 0.7  # the same neighbour node for both
    mask = torch.zeros(1, 2, 13, dtype=torch.bool)
    mask[..., 0] = mask[..., 12] = True
    edges = torch.zeros(1, 2, 13, 7)
    out = actor.encoder(ego, nodes, edges, mask)
    assert out.shape == (1, 2, 64)
    assert not torch.allclose(out[0, 0], out[0, 1])


def _random_sequence(t: int, b: int, n: int):
    """(ego, nodes, edges, mask) of a random (T, B, N, ...) observation sequence."""
    return (torch.randn(t, b, n, 6), torch.randn(t, b, n, K, 14), torch.randn(t, b, n, K, 7),
            torch.rand(t, b, n, K) < 0.6)


def _step_through(actor, ego, nodes, edges, mask):
    """A recurrent actor's means (T, B, N, 3) stepped from a zero state, and its last state."""
    h, means = actor.initial_state(*ego.shape[1:3]), []
    for i in range(ego.shape[0]):
        m, h = actor.step(ego[i], nodes[i], edges[i], mask[i], h)
        means.append(m)
    return torch.stack(means), h


def test_the_gru_actor_steps_as_it_unrolls_and_validates_memory():
    """GraphActor with memory: step-by-step from a zero state equals unroll over the sequence; mean() is
    refused (it would fly the zero-state step); memory is a width >= 0 for the graph actors only."""
    torch.manual_seed(0)
    actor = build_actor(ModelConfig(hidden=32, entity_mlp=32, head_ego=True, memory=16))
    b, n = 2, 5
    ego, nodes, edges, mask = _random_sequence(6, b, n)
    means, _ = _step_through(actor, ego, nodes, edges, mask)
    torch.testing.assert_close(means, actor.unroll(ego, nodes, edges, mask), atol=1e-6, rtol=0)
    assert (means[-1] - actor.step(ego[-1], nodes[-1], edges[-1], mask[-1], actor.initial_state(b, n))[0]).abs().max() > 1e-4
    with pytest.raises(RuntimeError, match="recurrent"):
        actor.mean(ego[0], nodes[0], edges[0], mask[0])
    with pytest.raises(ValueError, match="memory"):
        ModelConfig(memory=-1)
    with pytest.raises(ValueError, match="memory"):
        ModelConfig(algo="rmappo", memory=8)


def test_unsquashed_mean_is_the_head_and_the_deterministic_action_is_clipped():
    """squash=False: the Gaussian's mean is the head's output itself (CleanRL's continuous PPO), so it
    can leave [-1, 1]; forward(), the policy the evaluator flies, clips it like the environment does."""
    torch.manual_seed(0)
    actor = build_actor(ModelConfig(hidden=32, heads=4, entity_mlp=16, head_ego=True, squash=False))
    with torch.no_grad():
        actor.head[2].weight.mul_(500.0)
    ego, nodes = 3 * torch.randn(4, 5, 6), torch.randn(4, 5, K, 14)
    edges, mask = torch.randn(4, 5, K, 7), torch.rand(4, 5, K) > 0.5
    with torch.no_grad():
        mean = actor.mean(ego, nodes, edges, mask)
        raw = actor.head(actor.encoder(ego, nodes, edges, mask))
        torch.testing.assert_close(mean, raw)
        assert mean.abs().max() > 1.0
        torch.testing.assert_close(actor(ego, nodes, edges, mask), mean.clamp(-1, 1))


def test_entity_norm_off_feeds_the_scaled_features_to_the_entity_mlp():
    with_norm = build_actor(ModelConfig(hidden=32, heads=4, entity_mlp=16))
    without = build_actor(ModelConfig(hidden=32, heads=4, entity_mlp=16, entity_norm=False))
    assert isinstance(with_norm.encoder.entity[0], torch.nn.LayerNorm)
    assert isinstance(without.encoder.entity[0], torch.nn.Identity)
    assert sum(p.numel() for p in without.parameters()) == sum(p.numel() for p in with_norm.parameters()) - 2 * 20


def test_std_head_starts_state_independent_then_varies_with_the_state():
    """std_head: log-std = the parameter + a zero-initialised linear map of the encoding, so a fresh actor
    samples exactly as one without it; once trained, its noise depends on the state (clamped to [-5, 1])."""
    torch.manual_seed(0)
    actor = build_actor(ModelConfig(hidden=32, heads=4, entity_mlp=16, head_ego=True, std_head=True))
    ego, nodes = torch.randn(4, 5, 6), torch.randn(4, 5, K, 14)
    edges, mask = torch.randn(4, 5, K, 7), torch.rand(4, 5, K) > 0.5
    mean, log_std = actor.dist(ego, nodes, edges, mask)
    assert log_std.shape == mean.shape == (4, 5, 3)
    torch.testing.assert_close(log_std, actor.log_std.expand(4, 5, 3))
    with torch.no_grad():
        actor.std_head.weight.normal_(0.0, 10.0)
    _, log_std = actor.dist(ego, nodes, edges, mask)
    assert log_std.std() > 0.5 and log_std.min() >= -5.0 and log_std.max() <= 1.0
    plain = build_actor(ModelConfig(hidden=32, heads=4))
    torch.testing.assert_close(plain.dist(ego, nodes, edges, mask)[1], plain.log_std.expand(4, 5, 3))
    with pytest.raises(ValueError, match="std_head"):
        ModelConfig(memory=8, std_head=True)


def test_progress_memory_steps_as_it_unrolls_and_feeds_the_stall_test():
    """progress_steps k: the state carries the last k target distances after the GRU's, so step() and
    unroll() agree over a sequence longer than k, and the input is d(t-k) - d(t): zero while the UAV
    stays put, positive when it closes in."""
    torch.manual_seed(0)
    cfg = ModelConfig(hidden=32, entity_mlp=32, head_ego=True, memory=16, progress_steps=3)
    actor = build_actor(cfg)
    assert actor.hidden == 19 and actor.initial_state(2, 5).shape == (2, 5, 19)
    with torch.no_grad():  # make the progress input matter
        actor.head[0].weight[:, -1].fill_(3.0)
    t, b, n = 8, 2, 5
    ego, nodes, edges, mask = _random_sequence(t, b, n)
    means, h = _step_through(actor, ego, nodes, edges, mask)
    torch.testing.assert_close(means, actor.unroll(ego, nodes, edges, mask), atol=1e-6, rtol=0)
    d = ego[..., :3].norm(dim=-1)
    torch.testing.assert_close(h[..., 16:], d[-3:].permute(1, 2, 0))  # the last three distances, oldest first
    blind = copy.deepcopy(actor)  # the same actor with its progress weights at zero
    with torch.no_grad():
        blind.head[0].weight[:, -1] = 0.0
        blind.gru.weight_ih_l0[:, -1] = 0.0
    still = ego[:1].expand(t, b, n, 6).contiguous()  # the same distance every step: progress 0
    torch.testing.assert_close(actor.unroll(still, nodes, edges, mask), blind.unroll(still, nodes, edges, mask))
    closing = still.clone()
    closing[..., :3] *= torch.linspace(1.0, 0.5, t)[:, None, None, None]
    assert (actor.unroll(closing, nodes, edges, mask) - blind.unroll(closing, nodes, edges, mask)).abs().max() > 1e-3
    with pytest.raises(ValueError, match="progress_steps"):
        ModelConfig(progress_steps=3)


def test_the_stall_clock_keeps_the_reactive_teachers_time_and_steps_as_it_unrolls():
    """stall_clock: run on the distances of a flight, the clock's features are the reactive controller's own
    memory (escaping, the stall test's share) at every step; step() and unroll() agree; and the features
    reach the action."""
    import numpy as np

    from flightgnn.env import BatchedEnv
    from flightgnn.nets import StallClock
    from flightgnn.reactive import ReactiveController

    teacher, clock = ReactiveController(), StallClock()
    got, want = [], []
    with BatchedEnv("hard", num_envs=2, nthread=1) as env:
        obs = env.reset(seed=11)
        state = torch.zeros(2, 5, StallClock.WIDTH)
        for _ in range(250):
            action = teacher(obs)
            d = torch.from_numpy(np.linalg.norm(obs["ego"][..., :3].astype(np.float64), axis=-1))[..., None]
            f, state = clock(d, state)
            got.append(f.numpy())
            want.append(np.concatenate([teacher.memory_features[..., [0]], teacher.escape_left[..., None] / 20,
                                        teacher.memory_features[..., [4]]], axis=-1))
            obs = env.step(action)[0]
    got, want = np.stack(got), np.stack(want)
    assert want[..., 0].sum() >= 20, "the teacher should escape somewhere in two hard scenes"
    np.testing.assert_allclose(got, want, atol=1e-6)  # escaping, the share of the escape left, the stall test's

    torch.manual_seed(0)
    cfg = ModelConfig(hidden=32, entity_mlp=32, head_ego=True, memory=16, stall_clock=True)
    actor = build_actor(cfg)
    assert actor.hidden == 20 and actor.initial_state(2, 5).shape == (2, 5, 20)
    with torch.no_grad():  # make the clock's inputs matter
        actor.head[0].weight[:, -3:].fill_(3.0)
    t, b, n = 25, 2, 5
    ego, nodes, edges, mask = _random_sequence(t, b, n)
    means, _ = _step_through(actor, ego, nodes, edges, mask)
    torch.testing.assert_close(means, actor.unroll(ego, nodes, edges, mask), atol=1e-6, rtol=0)
    still = ego[:1].expand(t, b, n, 6).contiguous()  # no progress: the stall test runs out after 10 steps
    means, h = _step_through(actor, still, nodes, edges, mask)
    torch.testing.assert_close(means, actor.unroll(still, nodes, edges, mask), atol=1e-6, rtol=0)
    assert torch.all(h[..., 16] == 1) and torch.all(h[..., 19] > 0)  # started, and on an escape from step 11 to 30
    blind = copy.deepcopy(actor)
    with torch.no_grad():
        blind.head[0].weight[:, -3:] = 0.0
        blind.gru.weight_ih_l0[:, -3:] = 0.0
    assert (means[12:] - blind.unroll(still, nodes, edges, mask)[12:]).abs().max() > 1e-3
    with pytest.raises(ValueError, match="stall_clock"):
        ModelConfig(stall_clock=True)


def test_the_escape_head_latches_its_choice_when_the_clock_starts_an_escape():
    """escape_head: on the step the stall clock starts an escape the state latches the best-scored of the
    teacher's 26 directions, holds it to the escape's end, and the GRU and head read it; step() and unroll()
    agree; unroll given directions (those flown) reads them instead."""
    from flightgnn.reactive import DIRECTIONS

    torch.manual_seed(0)
    cfg = ModelConfig(hidden=32, entity_mlp=32, head_ego=True, memory=16, stall_clock=True, escape_head=True,
                      velocity_gain=8 / 3)
    actor = build_actor(cfg)
    assert actor.hidden == 23 and actor.initial_state(2, 5).shape == (2, 5, 23)
    with torch.no_grad():  # make the direction inputs matter
        actor.head[0].weight[:, -3:].fill_(3.0)
    t, b, n = 45, 2, 5
    ego, nodes, edges, mask = _random_sequence(t, b, n)
    still = ego[:1].expand(t, b, n, 6).contiguous()  # no progress: escapes on steps 10-29, then from 39
    h, means, held = actor.initial_state(b, n), [], []
    with torch.no_grad():
        for i in range(t):
            m, h = actor.step(still[i], nodes[i], edges[i], mask[i], h)
            means.append(m)
            held.append(h[..., -3:])
        means, held = torch.stack(means), torch.stack(held)
        unrolled, scores = actor.unroll(still, nodes, edges, mask), actor.escape_head(still, nodes, mask)
    torch.testing.assert_close(means, unrolled, atol=1e-6, rtol=0)
    directions = torch.tensor(DIRECTIONS, dtype=torch.float32)
    assert torch.all(held[:10] == 0)
    torch.testing.assert_close(held[10:39], directions[scores[10].argmax(-1)].expand(29, b, n, 3))  # held after
    torch.testing.assert_close(held[39:], directions[scores[39].argmax(-1)].expand(6, b, n, 3))  # a new choice
    forced = torch.zeros(t, b, n, 3)
    forced[10:30] = directions[0]  # a teacher's escape direction x escaping
    forced[39:] = directions[1]
    with torch.no_grad():
        own = actor.unroll(still, nodes, edges, mask)
        taught = actor.unroll(still, nodes, edges, mask, escape_dirs=forced)
    torch.testing.assert_close(taught[:10], own[:10])  # the same until an escape starts
    assert (taught[10:30] - own[10:30]).abs().max() > 1e-3
    with pytest.raises(ValueError, match="escape_head"):
        ModelConfig(memory=16, escape_head=True)
    with pytest.raises(ValueError, match="escape_extents"):
        ModelConfig(memory=16, stall_clock=True, velocity_gain=8 / 3, escape_extents=True)


def test_an_escape_head_that_reads_the_gru_chooses_from_its_output_of_the_step_before():
    """escape_memory: step() hands the head the GRU's output of the step before, and the choice it latches
    is the argmax of the head's scores on it (one made with the recall zeroed differs); unroll() given the
    directions flown (as distill.recalled unrolls the buffer) gives step()'s GRU outputs and actions;
    unroll(command=True) without the directions flown is refused."""
    torch.manual_seed(0)
    cfg = ModelConfig(hidden=32, entity_mlp=32, head_ego=True, memory=16, stall_clock=True, escape_head=True,
                      escape_memory=True, velocity_gain=8 / 3)
    actor = build_actor(cfg)
    head = actor.escape_head
    assert head.memory == 16 and head.score[0].in_features == 32 + 3 + head.RECALL
    t, b, n = 45, 2, 5
    ego, nodes, edges, mask = _random_sequence(t, b, n)
    still = ego[:1].expand(t, b, n, 6).contiguous()  # no progress: escapes start on steps 10 and 39
    with torch.no_grad():
        torch.nn.init.normal_(head.recall.weight, std=3.0)
        h, clock = actor.initial_state(b, n), torch.zeros(b, n, 4)
        means, outputs, flown = [], [], []
        for i in range(t):
            before = h[..., :16]
            m, h = actor.step(still[i], nodes[i], edges[i], mask[i], h)
            features, clock = actor.clock(still[i, ..., :3].norm(dim=-1, keepdim=True), clock)
            means.append(m)
            outputs.append(h[..., :16])
            flown.append(h[..., -3:] * features[..., :1])  # the latched direction x escaping, as DAgger labels it
            if i == 39:  # an escape starts: the choice is the argmax of the scores on the GRU's output of step 38
                scores = head(still[i], nodes[i], mask[i], before)
                torch.testing.assert_close(h[..., -3:], head.directions[scores.argmax(-1)])
                blind = head(still[i], nodes[i], mask[i], torch.zeros_like(before))
                assert (blind.argmax(-1) != scores.argmax(-1)).any()
        flown = torch.stack(flown)
        assert flown[10:30].abs().sum() > 0 and torch.all(flown[:10] == 0)
        unrolled, y = actor.unroll(still, nodes, edges, mask, with_memory=True, escape_dirs=flown)
    torch.testing.assert_close(y, torch.stack(outputs), atol=1e-6, rtol=0)
    torch.testing.assert_close(unrolled, torch.stack(means), atol=1e-6, rtol=0)
    with pytest.raises(ValueError, match="escape_dirs"):
        actor.unroll(still, nodes, edges, mask, command=True)
    with pytest.raises(ValueError, match="recall"):
        head(still[0], nodes[0], mask[0])
    with pytest.raises(ValueError, match="escape_memory"):
        ModelConfig(memory=16, stall_clock=True, velocity_gain=8 / 3, escape_memory=True)


def _quarter(v):
    """Vectors (..., 3) turned a quarter about z: (x, y, z) -> (-y, x, z)."""
    return v[..., [1, 0, 2]] * torch.tensor([-1.0, 1.0, 1.0], dtype=v.dtype) if torch.is_tensor(v) \
        else v[..., [1, 0, 2]] * [-1.0, 1.0, 1.0]


def test_the_target_frame_turns_the_action_with_the_world():
    """A world turned a quarter about z (boxes too, their x and y extents swapped) is observed turned; the
    target-frame actor's action turns with it and the critic's value does not change."""
    import numpy as np

    from flightgnn.config import load_world
    from flightgnn.observation import build_observation

    rng = np.random.default_rng(0)
    n, m = 3, 6
    pos, vel = rng.uniform(-1.5, 1.5, (n, 3)), rng.normal(0.0, 1.0, (n, 3))
    target, center = rng.uniform(-3.0, 3.0, (n, 3)), rng.uniform(-2.0, 2.0, (m, 3))
    half, wall = rng.uniform(0.2, 0.5, (m, 3)), np.zeros(m, bool)
    sensing = load_world().sensing
    seen = build_observation(pos, vel, target, center, half, wall, sensing)
    turned = build_observation(_quarter(pos), _quarter(vel), _quarter(target), _quarter(center),
                               half[:, [1, 0, 2]], wall, sensing)
    assert seen["mask"][..., :-1].sum() > n  # boxes and UAVs are in view, not only the targets

    def tensors(obs):
        return [torch.as_tensor(obs[k], dtype=torch.float32 if k != "mask" else torch.bool)
                for k in ("ego", "nodes", "edges", "mask")]

    for target_frame in (True, False):
        torch.manual_seed(3)
        cfg = ModelConfig(hidden=32, heads=4, entity_mlp=32, head_ego=True, target_frame=target_frame)
        actor, critic = build_actor(cfg), build_critic(cfg)
        with torch.no_grad():
            for p in actor.parameters():
                p.add_(0.3 * torch.randn_like(p))
            a, a_turned = actor.mean(*tensors(seen)), actor.mean(*tensors(turned))
            v, v_turned = critic(*tensors(seen)), critic(*tensors(turned))
        assert a.abs().max() > 0.05
        if target_frame:
            torch.testing.assert_close(a_turned, _quarter(a), atol=1e-5, rtol=1e-4)
            torch.testing.assert_close(v_turned, v, atol=1e-5, rtol=1e-4)
        else:  # the world-frame network has no such symmetry: the check above can fail
            assert not torch.allclose(a_turned, _quarter(a), atol=1e-3)


def test_the_target_frame_puts_the_target_ahead_and_keeps_distances():
    from flightgnn.nets import target_heading, to_target_frame, turn

    g = torch.Generator().manual_seed(4)
    ego, nodes, edges = torch.randn(2, 5, 6, generator=g), torch.randn(2, 5, K, 14, generator=g), None
    edges = torch.randn(2, 5, K, 7, generator=g)
    ego[0, 0, :2] = 0.0  # right above the target: the frame is the world's
    ego_t, nodes_t, edges_t = to_target_frame(ego, nodes, edges)
    torch.testing.assert_close(ego_t[..., 0], ego[..., :2].norm(dim=-1))
    torch.testing.assert_close(ego_t[..., 1], torch.zeros(2, 5))
    torch.testing.assert_close(ego_t[0, 0], ego[0, 0])
    for a, b in ((ego_t[..., 3:6], ego[..., 3:6]), (nodes_t[..., 4:7], nodes[..., 4:7]),
                 (edges_t[..., 3:6], edges[..., 3:6])):
        torch.testing.assert_close(a.norm(dim=-1), b.norm(dim=-1))
    torch.testing.assert_close(nodes_t[..., 13], nodes[..., 13])
    v, h = torch.randn(2, 5, 3, generator=g), target_heading(ego)
    torch.testing.assert_close(turn(turn(v, h), h, back=True), v)


def test_the_target_frame_turns_a_box_into_its_bounding_box():
    """At a 30 degree bearing a box's extents (hx, hy) become (c hx + s hy, s hx + c hy) with c, s = cos, sin 30."""
    from flightgnn.nets import to_target_frame

    ego = torch.tensor([[[math.cos(math.pi / 6), math.sin(math.pi / 6), 0.0, 0.0, 0.0, 0.0]]])  # (1, 1, 6)
    nodes = torch.zeros(1, 1, 2, 14)
    nodes[..., 0, 1] = 1.0  # slot 0 a box, slot 1 another UAV: its attribute is a vector and turns as one
    nodes[..., 10:13] = torch.tensor([0.5, 0.2, 0.3])
    _, turned, _ = to_target_frame(ego, nodes, torch.zeros(1, 1, 2, 7))
    c, s = math.cos(math.pi / 6), math.sin(math.pi / 6)
    torch.testing.assert_close(turned[0, 0, 0, 10:13], torch.tensor([c * 0.5 + s * 0.2, s * 0.5 + c * 0.2, 0.3]))
    torch.testing.assert_close(turned[0, 0, 1, 10:13], torch.tensor([c * 0.5 + s * 0.2, c * 0.2 - s * 0.5, 0.3]))


@pytest.mark.parametrize("bad", [{"algo": "rmappo"}, {"algo": "rmatd3"}, {"std_head": True}, {"sde": True}])
def test_the_target_frame_is_for_the_graph_networks(bad):
    with pytest.raises(ValueError, match="target_frame"):
        ModelConfig(**bad, target_frame=True)
    ModelConfig(algo="rmatd3", graph_actor=True, target_frame=True)  # the off-policy learners' graph actor
