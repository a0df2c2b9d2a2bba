"""Policy and value networks (paper §1.4, DESIGN §6): EC-InforMAPPO, InforMAPPO and RMAPPO.

All three take the observation tensors of `flightgnn.observation` in raw SI units and scale them
themselves (positions by the sensing radius, velocities by the terminal speed), so a checkpoint is
self-contained and its actor exports to ONNX unchanged:

    ego   (..., N, 6)       float32
    nodes (..., N, K, 14)   float32
    edges (..., N, K, 7)    float32
    mask  (..., N, K)       bool

The EC layer (`ec_attention`) is the paper's edge-coupled attention, written as one dense, masked
computation over the K padded neighbour slots of each UAV (no scatter, no dynamic shapes):

    q_i   = W_Q x_i                           (H heads of d_k)
    K_ij  = W_K (x_j || e_ij)                 its own projection of node and edge
    V_ij  = W_V (x_j || e_ij)                 its own projection of node and edge
    a_ij  = softmax_j(q_i . K_ij / sqrt(d_k)) over unmasked slots j
    x'_i  = sigma(concat_h sum_j a_ij V_ij) + x_i

`InforMAPPO` (InforMARL's graph layer) has no edge coupling: K_ij = W_K x_j + W_E d_ij and
V_ij = W_V x_j + W_E d_ij with one shared edge matrix on the distance alone — torch_geometric's
`TransformerConv(edge_dim=1)`. `RMAPPO` is an MLP + GRU on the flat padded observation.

Actors are Gaussian over the 3 acceleration ratios: mean = tanh(head(.)) (or head(.) itself with
`squash = False`), a state-independent log standard deviation (or a state-dependent one with `std_head`);
samples are clipped to [-1, 1] by the environment, the deterministic action is the mean, clipped likewise.
Critics are centralised: V_i(S) = MLP(mean_n x'_n || x'_i) — the mean-pooled team embedding of DESIGN §6,
plus the UAV's own embedding because rewards (and so values) are per UAV.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import torch
from torch import nn

from flightgnn.observation import ATTR, BOX, DIST, EDGE_COLUMNS, F_EDGE, F_EGO, F_NODE, REL_POS, REL_VEL
from flightgnn.reactive import DIRECTIONS, ReactiveConfig

ALGOS = ("ec-informappo", "informappo", "rmappo")
OFFPOLICY_ALGOS = ("rmaddpg", "rmatd3")  # flightgnn.offpolicy; their actor is RecurrentActor (deterministic)
ACTION_DIM = 3

# node feature layout (flightgnn.observation): type one-hot (4) | p_j - p_i (3) | v_j - v_i (3) | attr (3) | dist (1)
_NODE_KIND = ("one", "one", "one", "one", "pos", "pos", "pos", "vel", "vel", "vel", "pos", "pos", "pos", "pos")
_EGO_KIND = ("pos", "pos", "pos", "vel", "vel", "vel")  # p_target - p (3) | v (3)
_EDGE_KIND = ("pos", "pos", "pos", "vel", "vel", "vel", "pos")  # p_ij (3) | v_ij (3) | ||p_ij|| (1)


@dataclass(frozen=True)
class ModelConfig:
    """Everything needed to rebuild a network; stored in every checkpoint as a dict."""

    algo: str = "ec-informappo"
    hidden: int = 64  # embedding width d (= heads * d_k)
    heads: int = 4
    num_slots: int = 13  # K
    pos_scale_m: float = 2.0  # sensing radius R
    vel_scale_m_s: float = 2.0  # terminal speed a_max / k
    log_std_init: float = -0.5
    node_embed: int = 0  # > 0: x_j = tanh(W node_j + b) of this width instead of the raw scaled features
    # InforMARL-style encoder (all off by default, which is the shipped paper network):
    entity_mlp: int = 0  # > 0: x_j = MLP(LayerNorm(node_j || ego_i)), two ReLU layers of this width
    entity_norm: bool = True  # the entity MLP's input LayerNorm (False: the scaled features as they are)
    layers: int = 1  # EC layers stacked on the ego (each a fresh query from the updated x_i)
    head_ego: bool = False  # the actor and critic heads read the ego embedding beside the aggregate
    memory: int = 0  # > 0: the graph actor gets a GRU of this width after the encoder (a recurrent actor)
    squash: bool = True  # the graph actor's mean is tanh(head); False: head itself (the env clips, CleanRL-style)
    std_head: bool = False  # feed-forward graph actor: log-std = the parameter + a linear map of the encoding
    progress_steps: int = 0  # > 0 (with memory): the state also keeps the last k target distances, and the GRU
    # and head read the progress d(t-k) - d(t) (the reactive teacher's stall test, made an input)
    stall_clock: bool = False  # (with memory) the state also keeps the reactive teacher's stall clock — its
    # rule, run on the actor's own target distance — and the GRU and head read where it stands (StallClock)
    escape_head: bool = False  # (with stall_clock) a head (RayScorer) chooses the escape's direction among the
    # teacher's 26 (reactive.DIRECTIONS) when the clock starts an escape; the state holds it, the GRU and head read it
    escape_extents: bool = False  # (with escape_head) the head also reads each slot's attribute (a box's
    # half-extents: how far a face reaches) and the target's distance, which a privileged teacher's choice depends on
    escape_memory: bool = False  # (with escape_head) the head also reads the GRU's output of the step before: what
    # the UAV has seen and done on its way, where the observation now shows only the nearest slots
    velocity_gain: float = 0.0  # > 0 (graph actors): the head gives a velocity command v_c = vel_scale * tanh(.)
    # and the action is the tracking law clip(v_c / vel_scale + velocity_gain * (v_c - v)) — drag compensation
    # plus a proportional term, velocity_gain = g / a_max (the reactive controller's: 8 / 3); see GraphActor
    sde: bool = False  # feed-forward graph actor: generalised state-dependent exploration (gSDE, Raffin et al.
    # 2022): noise = z(s) @ E, z the head's hidden features, E ~ N(0, sigma^2) held for a while (train.py)
    graph_actor: bool = False  # rmaddpg / rmatd3: the deterministic actor is the feed-forward EC graph actor (the
    # encoder options apply) instead of the flat MLP + GRU; the centralised recurrent critics stay as they are
    value_heads: int = 1  # the graph critic's outputs: > 1, one value per reward group (train.py's ppo.value_split)
    critic_cost_to_go: bool = False  # the graph critic also reads each UAV's cost-to-go through the scene
    # (privileged, training only: flightgnn.cost_to_go); the actor is unchanged
    target_frame: bool = False  # graph networks read the observation turned about z so that the target lies
    # straight ahead (to_target_frame), and the actor's output is turned back: a yaw-equivariant mean action
    # (the exploration noise's axes stay the world's)

    def __post_init__(self) -> None:
        if self.algo not in ALGOS + OFFPOLICY_ALGOS:
            raise ValueError(f"algo must be one of {list(ALGOS + OFFPOLICY_ALGOS)}, got {self.algo!r}")
        for name in ("node_embed", "entity_mlp"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"{name} must be a width >= 0 (0: none), got {value!r}")
        if self.node_embed and self.entity_mlp:
            raise ValueError("node_embed and entity_mlp are two ways to embed the nodes: set one of them")
        if isinstance(self.memory, bool) or not isinstance(self.memory, int) or self.memory < 0:
            raise ValueError(f"memory must be a GRU width >= 0 (0: a feed-forward actor), got {self.memory!r}")
        if self.memory and self.algo not in ("ec-informappo", "informappo"):
            raise ValueError(f"memory adds a GRU to the graph actors; {self.algo}'s actor has its own recurrence")
        if isinstance(self.layers, bool) or not isinstance(self.layers, int) or self.layers < 1:
            raise ValueError(f"layers must be an integer >= 1, got {self.layers!r}")
        if isinstance(self.progress_steps, bool) or not isinstance(self.progress_steps, int) or self.progress_steps < 0:
            raise ValueError(f"progress_steps must be an integer >= 0, got {self.progress_steps!r}")
        if self.progress_steps and not self.memory:
            raise ValueError("progress_steps extends the GRU actor's state: it needs memory > 0")
        if self.stall_clock and not self.memory:
            raise ValueError("stall_clock extends the GRU actor's state: it needs memory > 0")
        if self.escape_head and (not self.stall_clock or not self.velocity_gain):
            raise ValueError("escape_head chooses a direction when the stall clock starts an escape and is taught "
                             "a velocity command to fly it: it needs stall_clock = true and velocity_gain > 0")
        if self.escape_extents and not self.escape_head:
            raise ValueError("escape_extents widens the escape head's inputs: it needs escape_head = true")
        if self.escape_memory and not self.escape_head:
            raise ValueError("escape_memory widens the escape head's inputs: it needs escape_head = true")
        if self.velocity_gain < 0 or (self.velocity_gain and self.algo not in ("ec-informappo", "informappo")):
            raise ValueError(f"velocity_gain must be >= 0 and is for the MAPPO graph actors (ec-informappo, "
                             f"informappo), got {self.velocity_gain!r} for {self.algo}")
        if self.std_head and (self.memory or self.algo not in ("ec-informappo", "informappo")):
            raise ValueError("std_head is for the feed-forward graph actors (no memory)")
        if self.sde and (self.memory or self.std_head or self.algo not in ("ec-informappo", "informappo")):
            raise ValueError("sde is for the feed-forward graph actors (no memory, no std_head)")
        if self.critic_cost_to_go and self.algo not in ("ec-informappo", "informappo"):
            raise ValueError("critic_cost_to_go is an input of the graph critics (ec-informappo, informappo)")
        if self.graph_actor and self.algo not in OFFPOLICY_ALGOS:
            raise ValueError(f"graph_actor is an option of the off-policy learners {list(OFFPOLICY_ALGOS)}; "
                             f"{self.algo}'s actor is set by its algo")
        if self.target_frame and (self.algo == "rmappo" or (self.algo in OFFPOLICY_ALGOS and not self.graph_actor)
                                  or self.escape_head or self.std_head or self.sde):
            raise ValueError("target_frame turns the graph networks' inputs: not for the flat networks (rmappo, "
                             "the off-policy actors without graph_actor), nor with escape_head (its 26 directions "
                             "are the world's), std_head or sde (their noise would be read in the target frame)")
        if self.hidden % self.heads:
            raise ValueError(f"hidden ({self.hidden}) must be divisible by heads ({self.heads})")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "ModelConfig":
        return cls(**data)


def _scale(kinds: tuple[str, ...], cfg: ModelConfig) -> torch.Tensor:
    table = {"one": 1.0, "pos": 1.0 / cfg.pos_scale_m, "vel": 1.0 / cfg.vel_scale_m_s}
    return torch.tensor([table[k] for k in kinds], dtype=torch.float32)


def _mlp(n_in: int, hidden: int, n_out: int, out_gain: float = 1.0) -> nn.Sequential:
    net = nn.Sequential(nn.Linear(n_in, hidden), nn.Tanh(), nn.Linear(hidden, n_out))
    nn.init.orthogonal_(net[0].weight, math.sqrt(2))
    nn.init.zeros_(net[0].bias)
    nn.init.orthogonal_(net[2].weight, out_gain)
    nn.init.zeros_(net[2].bias)
    return net


# ------------------------------------------------------------------------------------------ target frame
def target_heading(ego: torch.Tensor) -> torch.Tensor:
    """(cos, sin) of the target's bearing in the horizontal plane, (..., N, 2); (1, 0) right on top of it."""
    g = ego[..., 0:2]
    n = g.norm(dim=-1, keepdim=True)
    return torch.where(n > 1e-6, g / n.clamp_min(1e-6), torch.tensor([1.0, 0.0], dtype=g.dtype))


def turn(v: torch.Tensor, heading: torch.Tensor, back: bool = False) -> torch.Tensor:
    """Vectors v (..., 3) turned about z by minus the heading (world -> target frame) or, back, by it."""
    c, s = heading[..., :1], heading[..., 1:]
    if back:
        s = -s
    x, y = v[..., :1], v[..., 1:2]
    return torch.cat([c * x + s * y, c * y - s * x, v[..., 2:]], dim=-1)


def to_target_frame(ego, nodes, edges) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The observation in each UAV's target frame: x towards the target's bearing, z up, the origin at the UAV.

    Every relative position and velocity turns as a vector; a box's half-extents become those of its bounding
    box in the new frame (|cos| h_x + |sin| h_y, ...), exact for the quarter turns the scenes' start faces
    mostly ask for; distances are unchanged. The world has no preferred bearing (DESIGN: walls are observed
    obstacles, no gravity in the dynamics), so a policy read in this frame sees a box ahead the same on every
    flight direction.
    """
    h = target_heading(ego)  # (..., N, 2)
    hk = h.unsqueeze(-2)  # (..., N, 1, 2), broadcast over the slots
    attr = nodes[..., ATTR]
    box_attr = torch.cat([(hk[..., :1] * attr[..., :1]).abs() + (hk[..., 1:] * attr[..., 1:2]).abs(),
                          (hk[..., 1:] * attr[..., :1]).abs() + (hk[..., :1] * attr[..., 1:2]).abs(),
                          attr[..., 2:]], dim=-1)
    is_box = nodes[..., BOX:BOX + 1] > 0.5
    nodes = torch.cat([nodes[..., :REL_POS.start], turn(nodes[..., REL_POS], hk), turn(nodes[..., REL_VEL], hk),
                       torch.where(is_box, box_attr, turn(attr, hk)), nodes[..., DIST:]], dim=-1)
    edges = torch.cat([turn(edges[..., 0:3], hk), turn(edges[..., 3:6], hk), edges[..., 6:]], dim=-1)
    ego = torch.cat([turn(ego[..., 0:3], h), turn(ego[..., 3:6], h)], dim=-1)
    return ego, nodes, edges


# ---------------------------------------------------------------------------------------------- EC layer
def ec_attention(queries: torch.Tensor, keys: torch.Tensor, values: torch.Tensor, mask: torch.Tensor,
                 heads: int) -> torch.Tensor:
    """Masked multi-head attention of one ego over its K slots, before sigma and the residual (reference).

    queries (..., H*dk) = W_Q x_i; keys, values (..., K, H*dk); mask (..., K) bool.
    Returns (..., H*dk): concat_h sum_j a_ij V_ij, with a_ij = softmax over unmasked j of
    q_i . K_ij / sqrt(dk); a row with no unmasked slot gives 0. `ECLayer` adds sigma and the residual.
    """
    lead, k = keys.shape[:-2], keys.shape[-2]
    dk = keys.shape[-1] // heads
    q = queries.reshape(lead + (1, heads, dk))
    kh = keys.reshape(lead + (k, heads, dk))
    vh = values.reshape(lead + (k, heads, dk))
    scores = (q * kh).sum(-1) / math.sqrt(dk)  # (..., K, H)
    alpha = _masked_softmax(scores, mask)
    out = (alpha.unsqueeze(-1) * vh).sum(-3)  # (..., H, dk)
    return out.reshape(lead + (heads * dk,))


def _masked_softmax(scores: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """softmax over the slot axis -2 of scores (..., K, H), masked slots excluded; all-masked rows -> 0."""
    m = mask.unsqueeze(-1)
    alpha = torch.softmax(scores.masked_fill(~m, -1e9), dim=-2)
    return alpha * m.to(scores.dtype)


def ec_attention_fused(queries: torch.Tensor, src: torch.Tensor, w_key: torch.Tensor, w_value: torch.Tensor,
                       b_value: torch.Tensor, mask: torch.Tensor, heads: int) -> torch.Tensor:
    """`ec_attention` with K_ij = W_K s_ij + b_K and V_ij = W_V s_ij + b_V, reassociated (the fast path).

    queries (..., H*dk); src (..., K, F) the slots' inputs s_ij = x_j || e_ij; w_key, w_value (H*dk, F);
    b_value (H*dk,); mask (..., K). Same result as `ec_attention(queries, K, V, mask, heads)`, because
      q_h . K_ij,h = (W_K,h^T q_h) . s_ij + q_h . b_K,h   (the last term is the same for every j and
                                                          cancels in the softmax), and
      sum_j a_ij,h V_ij,h = W_V,h (sum_j a_ij,h s_ij) + (sum_j a_ij,h) b_V,h,
    so no (..., K, H*dk) key or value tensor is ever formed: ~10x fewer flops for K = 13, d = 64.
    """
    lead, (k, f) = src.shape[:-2], src.shape[-2:]
    hdk = w_key.shape[0]
    dk = hdk // heads
    q = queries.reshape(-1, heads, dk)  # (M, H, dk)
    q_src = torch.einsum("mhd,hdf->mhf", q, w_key.reshape(heads, dk, f))  # (M, H, F)
    s = src.reshape(-1, k, f)  # (M, K, F)
    scores = torch.bmm(s, q_src.transpose(1, 2)) / math.sqrt(dk)  # (M, K, H)
    alpha = _masked_softmax(scores, mask.reshape(-1, k))  # (M, K, H)
    pooled = torch.bmm(alpha.transpose(1, 2), s)  # (M, H, F)
    out = torch.einsum("mhf,hdf->mhd", pooled, w_value.reshape(heads, dk, f))
    out = out + alpha.sum(1).unsqueeze(-1) * b_value.reshape(heads, dk)  # (M, H, dk)
    return out.reshape(lead + (hdk,))


class ECLayer(nn.Module):
    """x'_i = sigma(attention) + x_i, sigma = ReLU, keys/values from s_ij = x_j || e_ij.

    coupled=True (EC): K_ij = W_K s_ij, V_ij = W_V s_ij, separate matrices over node and edge.
    coupled=False (InforMARL / TransformerConv(edge_dim)): K_ij = W_K x_j + W_E e_ij,
    V_ij = W_V x_j + W_E e_ij, one edge matrix shared by keys and values.
    x_i (..., d), x_j (..., K, node_dim), e_ij (..., K, edge_dim), mask (..., K) -> (..., d).
    """

    def __init__(self, dim: int, node_dim: int, edge_dim: int, heads: int, coupled: bool = True):
        super().__init__()
        self.heads, self.coupled = heads, coupled
        self.lin_query = nn.Linear(dim, dim)
        kv_in = node_dim + edge_dim if coupled else node_dim
        self.lin_key = nn.Linear(kv_in, dim)
        self.lin_value = nn.Linear(kv_in, dim)
        self.lin_edge = None if coupled else nn.Linear(edge_dim, dim, bias=False)

    def key_value_weights(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(W_K, W_V) acting on s_ij = x_j || e_ij, each (d, node_dim + edge_dim)."""
        if self.coupled:
            return self.lin_key.weight, self.lin_value.weight
        w_e = self.lin_edge.weight
        return torch.cat([self.lin_key.weight, w_e], dim=1), torch.cat([self.lin_value.weight, w_e], dim=1)

    def forward(self, x_i: torch.Tensor, x_j: torch.Tensor, e_ij: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        src = torch.cat([x_j, e_ij], dim=-1)
        w_key, w_value = self.key_value_weights()
        agg = ec_attention_fused(self.lin_query(x_i), src, w_key, w_value, self.lin_value.bias, mask, self.heads)
        return torch.relu(agg) + x_i

    def forward_reference(self, x_i, x_j, e_ij, mask) -> torch.Tensor:
        """The same layer with keys and values formed explicitly (`ec_attention`); for tests."""
        src = torch.cat([x_j, e_ij], dim=-1)
        w_key, w_value = self.key_value_weights()
        keys = src @ w_key.T + self.lin_key.bias
        values = src @ w_value.T + self.lin_value.bias
        return torch.relu(ec_attention(self.lin_query(x_i), keys, values, mask, self.heads)) + x_i


class GraphEncoder(nn.Module):
    """Per-UAV embedding x'_i from its local graph: (ego, nodes, edges, mask) -> (..., N, d).

    x_i is an MLP embedding of the ego features. The slots' x_j are, by the config:
    - the node features themselves (scaled): the paper network;
    - `node_embed = W`: tanh(W_n node_j + b_n) of width W;
    - `entity_mlp = W`: InforMARL's entity embedding, MLP(LayerNorm(node_j || ego_i)) with two ReLU layers
      of width W, so that every slot is read in the ego's frame of mind (where it is going, how fast);
    keys and values are then projections of x_j || e_ij in the fused form. `layers` EC layers run in
    sequence on the ego, each querying the same slots with the x_i the previous one produced.
    `out_dim` is d, or 2d with `head_ego` (x'_i || x_i, the aggregate beside the ego embedding).
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        coupled = cfg.algo == "ec-informappo"
        self.register_buffer("ego_scale", _scale(_EGO_KIND, cfg), persistent=False)
        self.register_buffer("node_scale", _scale(_NODE_KIND, cfg), persistent=False)
        self.register_buffer("edge_scale", _scale(_EDGE_KIND, cfg), persistent=False)
        self.coupled, self.head_ego, self.target_frame = coupled, cfg.head_ego, cfg.target_frame
        d = cfg.hidden
        self.ego_embed = _mlp(F_EGO, d, d)
        self.node_embed = nn.Linear(F_NODE, cfg.node_embed) if cfg.node_embed else None
        if self.node_embed is not None:
            nn.init.orthogonal_(self.node_embed.weight, math.sqrt(2))
            nn.init.zeros_(self.node_embed.bias)
        self.entity = None
        if cfg.entity_mlp:
            w = cfg.entity_mlp
            norm = nn.LayerNorm(F_NODE + F_EGO) if cfg.entity_norm else nn.Identity()
            self.entity = nn.Sequential(norm, nn.Linear(F_NODE + F_EGO, w), nn.ReLU(), nn.Linear(w, w), nn.ReLU())
            for lin in (self.entity[1], self.entity[3]):
                nn.init.orthogonal_(lin.weight, math.sqrt(2))
                nn.init.zeros_(lin.bias)
        node_dim = cfg.node_embed or cfg.entity_mlp or F_NODE
        edge_dim = F_EDGE if coupled else 1
        first = ECLayer(d, node_dim, edge_dim, cfg.heads, coupled=coupled)
        self.layer = first  # the name older checkpoints use for the (only) layer
        self.more_layers = nn.ModuleList(ECLayer(d, node_dim, edge_dim, cfg.heads, coupled=coupled)
                                         for _ in range(cfg.layers - 1))
        self.out_dim = 2 * d if cfg.head_ego else d

    def forward(self, ego, nodes, edges, mask) -> torch.Tensor:
        if self.target_frame:
            ego, nodes, edges = to_target_frame(ego, nodes, edges)
        ego_s = ego * self.ego_scale
        x_i = torch.tanh(self.ego_embed(ego_s))
        x_j = nodes * self.node_scale
        if self.node_embed is not None:
            x_j = torch.tanh(self.node_embed(x_j))
        if self.entity is not None:
            x_j = self.entity(torch.cat([x_j, ego_s.unsqueeze(-2).expand(x_j.shape[:-1] + (F_EGO,))], dim=-1))
        e = edges * self.edge_scale
        if not self.coupled:
            e = e[..., F_EDGE - 1:]  # distance only
        x = self.layer(x_i, x_j, e, mask)
        for layer in self.more_layers:
            x = layer(x, x_j, e, mask)
        return torch.cat([x, x_i], dim=-1) if self.head_ego else x


class StallClock:
    """The reactive teacher's stall clock (`flightgnn.reactive`, step 3) as a part of a recurrent state: no
    progress of `stall_progress_m` on the best target distance for `stall_steps` steps starts an escape
    phase of `escape_steps` steps, after which progress is measured afresh. The state (..., 4) is
    [started, best distance, steps since progress, escape steps left], all zero before the first step; the
    features (..., 3) are [escaping, share of the escape left, share of the stall test elapsed] — the
    numbers of the teacher's `memory_features` without the direction, which stays the network's to choose
    and hold. Torch, elementwise, so ONNX exports it."""

    WIDTH, FEATURES = 4, 3

    def __init__(self, cfg: ReactiveConfig = ReactiveConfig()):  # the default teacher's clock
        self.stall_steps, self.progress, self.escape_steps = cfg.stall_steps, cfg.stall_progress_m, cfg.escape_steps
        self.min_dist = cfg.escape_min_dist_m

    def __call__(self, d: torch.Tensor, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """d (..., 1) the target distance now; state (..., 4) -> (features (..., 3), next state (..., 4))."""
        started, best, since, left = state.split(1, dim=-1)
        best = torch.where(started > 0, best, torch.full_like(d, float("inf")))
        improved = d < best - self.progress
        best = torch.where(improved, d, best)
        since = torch.where(improved, torch.zeros_like(since), since + 1)
        stalled = (since >= self.stall_steps) & (left <= 0) & (d > self.min_dist)
        left = torch.where(stalled, torch.full_like(left, self.escape_steps), left)
        since = torch.where(stalled, torch.zeros_like(since), since)
        best = torch.where(stalled, d, best)
        escaping = left > 0
        left = (left - 1).clamp(min=0)
        ended = escaping & (left <= 0)  # progress is measured again from where the escape ends
        best = torch.where(ended, d, best)
        since = torch.where(ended, torch.zeros_like(since), since)
        features = torch.cat([escaping.float(), left / self.escape_steps,
                              (since / self.stall_steps).clamp(max=1.0)], dim=-1)
        return features, torch.cat([torch.ones_like(d), best, since, left], dim=-1)

    def started(self, features: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """(..., 1) bool: the step that returned (features, state) is the first of an escape."""
        return (features[..., :1] > 0) & (state[..., 3:4] == self.escape_steps - 1)


class RayScorer(nn.Module):
    """Scores the 26 escape directions u (reactive.DIRECTIONS) from what is seen along each: every observed slot j
    as (p_j·u, |p_j × u|) over the sensing radius with its type, through a shared MLP and a max over the slots; then
    with the goal's and the own velocity's cosines with u and v·u over the terminal speed, a shared MLP gives u's
    score. (ego, nodes, mask) -> (..., N, 26): a function of the observation now, as the teacher's choice is (with
    `memory`, also of the recall). The same weights score every direction, so what is learned about one applies to
    all. (An MLP on the encoder's output and the clock, tried first, agreed with the teacher's choice on 35 % of its
    escapes: README.) With `extents`, each slot also brings its attribute (a box's half-extents) and each direction
    the target's distance; those inputs come last, so a head without them loads into this one with zero weights on
    them. With `memory` (the GRU's width) every direction's score also reads RECALL features of the GRU's output,
    forward(..., recall (..., N, memory)); they come last too."""

    RECALL = 8  # features of the GRU's output beside each direction's own

    def __init__(self, width: int, pos_scale_m: float, vel_scale_m_s: float, extents: bool = False,
                 memory: int = 0):
        super().__init__()
        self.pos_scale, self.vel_scale, self.extents, self.memory = pos_scale_m, vel_scale_m_s, extents, memory
        self.register_buffer("directions", torch.tensor(DIRECTIONS, dtype=torch.float32), persistent=False)
        # per slot: along, across, type (4) [, attribute (3)]; per direction: seen, the cosines, v·u [, distance]
        # [, recall]
        self.pair = nn.Sequential(nn.Linear(2 + 4 + 3 * extents, width), nn.ReLU(), nn.Linear(width, width), nn.ReLU())
        self.recall = nn.Linear(memory, self.RECALL) if memory else None
        self.score = nn.Sequential(nn.Linear(width + 3 + extents + (self.RECALL if memory else 0), width), nn.ReLU(),
                                   nn.Linear(width, 1))

    def forward(self, ego, nodes, mask, recall: torch.Tensor | None = None) -> torch.Tensor:
        p = nodes[..., 4:7] / self.pos_scale  # (..., N, K, 3) the slots' offsets
        along = torch.einsum("...kc,dc->...dk", p, self.directions)  # (..., N, D, K)
        across = (p.pow(2).sum(-1).unsqueeze(-2) - along.pow(2)).clamp(min=1e-12).sqrt()
        kind = nodes[..., :4].unsqueeze(-3).expand(along.shape + (4,))  # uav, box, wall, target
        per_slot = [along.unsqueeze(-1), across.unsqueeze(-1), kind]
        if self.extents:  # the slot's attribute (a box's half-extents, another UAV's target offset), scaled
            per_slot.append((nodes[..., 10:13] / self.pos_scale).unsqueeze(-3).expand(along.shape + (3,)))
        f = self.pair(torch.cat(per_slot, dim=-1))  # (..., N, D, K, w)
        f = f * mask.unsqueeze(-2).unsqueeze(-1)  # ReLU features are >= 0: an empty slot adds nothing to the max
        seen = f.amax(dim=-2)  # (..., N, D, w)
        goal, v = ego[..., :3], ego[..., 3:6]
        goal_cos = (goal / goal.norm(dim=-1, keepdim=True).clamp(min=1e-9)) @ self.directions.T  # (..., N, D)
        v_cos = (v / v.norm(dim=-1, keepdim=True).clamp(min=1e-9)) @ self.directions.T
        v_along = (v / self.vel_scale) @ self.directions.T
        per_direction = [seen, goal_cos.unsqueeze(-1), v_cos.unsqueeze(-1), v_along.unsqueeze(-1)]
        if self.extents:
            distance = (goal.norm(dim=-1, keepdim=True) / self.pos_scale).unsqueeze(-2).expand(goal_cos.shape + (1,))
            per_direction.append(distance)
        if self.memory:
            if recall is None:
                raise ValueError("this escape head reads the GRU's output (escape_memory): pass recall")
            per_direction.append(self.recall(recall).unsqueeze(-2).expand(goal_cos.shape + (self.RECALL,)))
        return self.score(torch.cat(per_direction, dim=-1)).squeeze(-1)


class GraphActor(nn.Module):
    """EC-InforMAPPO / InforMAPPO actor. forward(ego, nodes, edges, mask) -> accel_ratio (..., N, 3).

    With `memory = M` it is recurrent: x'_i -> GRU (width M) -> h_i, and the head reads x'_i || h_i, so
    what the graph says now reaches the action directly and the GRU adds what happened before (a stall,
    a detour under way). Then step(ego, nodes, edges, mask, h (..., N, M)) -> (mean, h') is one control
    step, and unroll(...) runs whole sequences (T, ...) from a zero state (training).

    With `velocity_gain` the head's output is a velocity command v_c (over the terminal speed vel_scale) and
    the action tracks it, a = clip(v_c / vel_scale + velocity_gain * (v_c - v)): drag compensation plus a
    proportional term on the observed own velocity v, the reactive controller's step 5. A student can then
    be taught the teacher's velocity command (unroll(..., command=True)), which is smooth and held through a
    committed detour, instead of the accelerations, which switch between the bounds with every small error
    of v (at the teacher's gain a 0.1 m/s error moves the action by 0.27). A feed-forward actor's Gaussian
    (dist, mean) is then over the command, and PPO explores in velocity space: the sample goes through the
    law (action_of) to the environment. A recurrent actor's step/unroll give the law's action.

    With `escape_head` (and the stall clock) a second head scores the teacher's 26 escape directions
    (reactive.DIRECTIONS) from the observation (RayScorer); on the step the clock starts an escape the
    best-scored direction is latched in the state, and the GRU and the head read it (times "escaping")
    for the escape's 20 steps. The teacher's escape direction is an argmax over these directions, so a
    squared-error fit of the command averages the ways out where their scores are close; a choice does
    not. Training (unroll with escape_dirs) feeds the directions chosen in flight (distill.fit_actor). With
    `escape_memory` the head also reads the GRU's output of the step before (RayScorer's recall).

    With `target_frame` the encoder reads the observation in the target frame (to_target_frame) and the
    head's output is turned back into the world's: the action of a flight seen turned about z is turned alike.
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.encoder = GraphEncoder(cfg)
        self.progress_steps, self.inv_pos_scale = cfg.progress_steps, 1.0 / cfg.pos_scale_m
        self.clock = StallClock() if cfg.stall_clock else None
        clock_width = StallClock.WIDTH if cfg.stall_clock else 0
        latch_width = 3 if cfg.escape_head else 0
        # the recurrent state's width, as RecurrentActor.hidden: [GRU | last k distances | stall clock | direction]
        self.hidden = cfg.memory + cfg.progress_steps + clock_width + latch_width
        self.recurrent = cfg.memory > 0
        # inputs beside x: progress | clock features | latched direction x escaping
        extra = (1 if cfg.progress_steps else 0) + (StallClock.FEATURES if cfg.stall_clock else 0) + latch_width
        self.escape_head = (RayScorer(32, cfg.pos_scale_m, cfg.vel_scale_m_s, extents=cfg.escape_extents,
                                      memory=cfg.memory if cfg.escape_memory else 0)
                            if cfg.escape_head else None)
        self.gru = nn.GRU(self.encoder.out_dim + extra, cfg.memory) if self.recurrent else None
        self.head = _mlp(self.encoder.out_dim + cfg.memory + extra, cfg.hidden, ACTION_DIM, out_gain=0.01)
        self.sde = cfg.sde
        # gSDE: one log-sigma per (feature, axis), set so that the action std starts near exp(log_std_init)
        # for features of mean square ~1/4 (tanh units)
        shape = (cfg.hidden, ACTION_DIM) if cfg.sde else (ACTION_DIM,)
        start = cfg.log_std_init - 0.5 * math.log(cfg.hidden / 4.0) if cfg.sde else cfg.log_std_init
        self.log_std = nn.Parameter(torch.full(shape, start))
        self.std_head = nn.Linear(self.encoder.out_dim, ACTION_DIM) if cfg.std_head else None
        if self.std_head is not None:  # starts state-independent, at log_std_init
            nn.init.zeros_(self.std_head.weight)
            nn.init.zeros_(self.std_head.bias)
        self._out = torch.tanh if cfg.squash else nn.Identity()
        self.velocity_gain, self.vel_scale = cfg.velocity_gain, cfg.vel_scale_m_s
        self.target_frame = cfg.target_frame

    def to_world(self, out: torch.Tensor, ego: torch.Tensor) -> torch.Tensor:
        """The head's output (..., N, 3) in the world frame: turned back from the target frame (target_frame)."""
        return turn(out, target_heading(ego), back=True) if self.target_frame else out

    def action_of(self, command: torch.Tensor, ego: torch.Tensor) -> torch.Tensor:
        """The action of the head's output (..., N, 3): itself, or the velocity tracking law (velocity_gain)."""
        if not self.velocity_gain:
            return command
        v_c = command * self.vel_scale
        return (command + self.velocity_gain * (v_c - ego[..., 3:6])).clamp(-1.0, 1.0)

    def mean(self, ego, nodes, edges, mask) -> torch.Tensor:
        return self.dist(ego, nodes, edges, mask)[0]

    def dist(self, ego, nodes, edges, mask) -> tuple[torch.Tensor, torch.Tensor]:
        """(mean, log-std) of the Gaussian, (..., N, 3) each (the log-std broadcast from (3,) without std_head;
        with it, clamped to [-5, 1])."""
        if self.recurrent:
            raise RuntimeError("a recurrent actor acts through step(..., h) or unroll(...), not mean()")
        return self.dist_of(self.encoder(ego, nodes, edges, mask), ego)

    def dist_of(self, x: torch.Tensor, ego: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """dist() from the encoder's output x (..., N, out_dim), for a caller that reads x too."""
        if self.sde:
            mean, log_std, _ = self._sde_of(x, ego)
            return mean, log_std
        mean = self.to_world(self._out(self.head(x)), ego)
        if self.std_head is None:
            return mean, self.log_std.expand_as(mean)
        return mean, (self.log_std + self.std_head(x)).clamp(-5.0, 1.0)

    def sde_dist(self, ego, nodes, edges, mask) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """gSDE: (mean, log-std, features z (..., N, hidden)). The noise z @ E with E_jk ~ N(0, sigma_jk^2)
        has, given the state, the std sqrt(sum_j z_j^2 sigma_jk^2) per axis; z is detached (the noise does
        not train the features)."""
        return self._sde_of(self.encoder(ego, nodes, edges, mask), ego)

    def _sde_of(self, x: torch.Tensor, ego: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        z = torch.tanh(self.head[0](x))
        mean = self.to_world(self._out(self.head[2](z)), ego)
        z = z.detach()
        var = z.pow(2) @ torch.exp(2.0 * self.log_std)  # (..., N, 3)
        return mean, 0.5 * torch.log(var + 1e-8), z

    def initial_state(self, *lead: int) -> torch.Tensor:
        return torch.zeros(lead + (self.hidden,))

    def step(self, ego, nodes, edges, mask, h) -> tuple[torch.Tensor, torch.Tensor]:
        """h (..., N, hidden): the GRU's state, then the last k target distances (progress_steps; oldest first,
        all zero in a fresh state, which fills them with the present distance), then the stall clock's, then
        the latched escape direction (escape_head)."""
        x = self.encoder(ego, nodes, edges, mask)  # (..., N, d)
        lead, m, k, c = x.shape[:-1], self.gru.hidden_size, self.progress_steps, StallClock.WIDTH
        h_gru, history = h[..., :m], h[..., m:m + k]
        clock, latched = h[..., m + k:m + k + c], h[..., m + k + c:]
        d = ego[..., :3].norm(dim=-1, keepdim=True)
        extra, rest = [], []
        if k:
            history = torch.where(history == 0, d, history)
            extra.append((history[..., :1] - d) * self.inv_pos_scale)  # d(t-k) - d(t), scaled
            rest.append(torch.cat([history[..., 1:], d], dim=-1))
        if self.clock is not None:
            features, clock = self.clock(d, clock)
            extra.append(features)
            rest.append(clock)
            if self.escape_head is not None:
                recall = h_gru if self.escape_head.memory else None  # the GRU's output of the step before
                scores = self.escape_head(ego, nodes, mask, recall)  # (..., N, 26)
                chosen = self.escape_head.directions[scores.argmax(dim=-1)]  # (..., N, 3)
                latched = torch.where(self.clock.started(features, clock), chosen, latched)
                extra.append(latched * features[..., :1])
                rest.append(latched)
        x_in = torch.cat([x] + extra, dim=-1)
        y, _ = self.gru(x_in.reshape(1, -1, x_in.shape[-1]), h_gru.reshape(1, -1, m).contiguous())
        y = y.reshape(lead + (m,))
        mean = self.action_of(self.to_world(self._out(self.head(torch.cat([x, y] + extra, dim=-1))), ego), ego)
        return mean, torch.cat([y] + rest, dim=-1)

    def unroll(self, ego, nodes, edges, mask, with_memory: bool = False, command: bool = False,
               escape_dirs: torch.Tensor | None = None):
        """Means (T, ..., N, 3) of whole sequences (T, ..., N, ...) flown from a zero state; with_memory:
        (means, the GRU's outputs (T, ..., N, memory)); command: the head's outputs instead of the actions
        (with velocity_gain, the velocity commands over vel_scale). With escape_head, the direction read
        during an escape is the actor's own latched choice, as in step(), or, given escape_dirs (T, ..., N, 3),
        those (the directions flown, times escaping). A head that reads the GRU (escape_memory) chooses step by
        step, so without escape_dirs its actor is unrolled through step()."""
        if escape_dirs is None and self.escape_head is not None and self.escape_head.memory:
            if command:
                raise ValueError("unroll(command=True) of an escape head that reads the GRU needs escape_dirs")
            return self._unroll_by_steps(ego, nodes, edges, mask, with_memory)
        x = self.encoder(ego, nodes, edges, mask)  # (T, ..., N, d)
        lead, m = x.shape[:-1], self.gru.hidden_size
        extra = []
        if self.progress_steps:  # as step(): d(max(t - k, 0)) - d(t)
            d = ego[..., :3].norm(dim=-1, keepdim=True)  # (T, ..., N, 1)
            before = torch.clamp(torch.arange(d.shape[0]) - self.progress_steps, min=0)
            extra = [(d[before] - d) * self.inv_pos_scale]
        if self.clock is not None:  # as step(), one step after another from a zero state
            d = ego[..., :3].norm(dim=-1, keepdim=True)
            state, features, starts = d.new_zeros(d.shape[1:-1] + (StallClock.WIDTH,)), [], []
            for t in range(d.shape[0]):
                f, state = self.clock(d[t], state)
                features.append(f)
                if self.escape_head is not None:
                    starts.append(self.clock.started(f, state))
            features = torch.stack(features)  # (T, ..., N, 3)
            extra.append(features)
            if self.escape_head is not None:
                if escape_dirs is None:  # the actor's own choices, latched as step() does
                    chosen = self.escape_head.directions[self.escape_head(ego, nodes, mask).argmax(dim=-1)]
                    latched, own = d.new_zeros(d.shape[1:-1] + (3,)), []
                    for t in range(d.shape[0]):
                        latched = torch.where(starts[t], chosen[t], latched)
                        own.append(latched)
                    escape_dirs = torch.stack(own) * features[..., :1]
                extra.append(escape_dirs)
        x_in = torch.cat([x] + extra, dim=-1)
        y, _ = self.gru(x_in.reshape(lead[0], -1, x_in.shape[-1]))  # (T, M', memory)
        y = y.reshape(lead + (m,))
        means = self.to_world(self._out(self.head(torch.cat([x, y] + extra, dim=-1))), ego)
        if not command:
            means = self.action_of(means, ego)
        return (means, y) if with_memory else means

    def _unroll_by_steps(self, ego, nodes, edges, mask, with_memory: bool):
        h = self.initial_state(*ego.shape[1:-1])
        means, outputs = [], []
        for t in range(ego.shape[0]):
            mean, h = self.step(ego[t], nodes[t], edges[t], mask[t], h)
            means.append(mean)
            outputs.append(h[..., :self.gru.hidden_size])
        means = torch.stack(means)
        return (means, torch.stack(outputs)) if with_memory else means

    def forward(self, ego, nodes, edges, mask) -> torch.Tensor:
        """The deterministic action in [-1, 1] (feed-forward actors)."""
        return self.action_of(self.mean(ego, nodes, edges, mask), ego).clamp(-1.0, 1.0)


class GraphCritic(nn.Module):
    """V_i(S) = MLP(mean_n x'_n || x'_i): (ego, nodes, edges, mask) with (..., N, ...) -> (..., N).

    With `critic_cost_to_go` the head also reads c_i / R, UAV i's cost-to-go through the scene (metres,
    `flightgnn.cost_to_go`) over the sensing radius: forward(..., cost_to_go (..., N))."""

    recurrent = False

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.encoder = GraphEncoder(cfg)
        self.uses_cost_to_go, self.inv_pos_scale = cfg.critic_cost_to_go, 1.0 / cfg.pos_scale_m
        self.heads = cfg.value_heads
        self.head = _mlp(2 * self.encoder.out_dim + int(cfg.critic_cost_to_go), cfg.hidden, cfg.value_heads)

    def forward(self, ego, nodes, edges, mask, cost_to_go: torch.Tensor | None = None) -> torch.Tensor:
        """(..., N), or (..., N, value_heads) with more than one head."""
        x = self.encoder(ego, nodes, edges, mask)  # (..., N, d)
        pooled = x.mean(dim=-2, keepdim=True).expand_as(x)
        parts = [pooled, x]
        if self.uses_cost_to_go:
            if cost_to_go is None:
                raise ValueError("this critic reads the cost-to-go (critic_cost_to_go): pass cost_to_go (..., N)")
            parts.append(cost_to_go.unsqueeze(-1) * self.inv_pos_scale)
        v = self.head(torch.cat(parts, dim=-1))
        return v.squeeze(-1) if self.heads == 1 else v


class ActionCritic(nn.Module):
    """Q_i(S, a_i) = MLP(mean_n x'_n || x'_i || a_i): the graph critic's inputs with UAV i's own action beside
    them, (ego, nodes, edges, mask, action (..., N, 3)) -> (..., N), two tanh layers of twice the width.
    train.py's ppo.q_gradient fits it to returns of the sampled actions and moves the actor's mean up its
    action gradient."""

    recurrent = False

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.encoder = GraphEncoder(cfg)
        width = 2 * cfg.hidden
        self.head = nn.Sequential(nn.Linear(2 * self.encoder.out_dim + ACTION_DIM, width), nn.Tanh(),
                                  nn.Linear(width, width), nn.Tanh(), nn.Linear(width, 1))
        for lin in (self.head[0], self.head[2]):
            nn.init.orthogonal_(lin.weight, math.sqrt(2))
            nn.init.zeros_(lin.bias)
        nn.init.orthogonal_(self.head[4].weight, 1.0)
        nn.init.zeros_(self.head[4].bias)

    def forward(self, ego, nodes, edges, mask, action) -> torch.Tensor:
        x = self.encoder(ego, nodes, edges, mask)  # (..., N, d)
        pooled = x.mean(dim=-2, keepdim=True).expand_as(x)
        return self.head(torch.cat([pooled, x, action], dim=-1)).squeeze(-1)


# ---------------------------------------------------------------------------------------------- RMAPPO
class FlatEncoder(nn.Module):
    """flatten_observation in torch, scaled: ego | nodes | mask -> (..., N, 6 + K * 15)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.register_buffer("ego_scale", _scale(_EGO_KIND, cfg), persistent=False)
        self.register_buffer("node_scale", _scale(_NODE_KIND, cfg), persistent=False)
        self.size = F_EGO + cfg.num_slots * (F_NODE + 1)

    def forward(self, ego, nodes, mask) -> torch.Tensor:
        lead = nodes.shape[:-2]
        flat_nodes = (nodes * self.node_scale).reshape(lead + (-1,))
        return torch.cat([ego * self.ego_scale, flat_nodes, mask.to(ego.dtype)], dim=-1)


class RecurrentNet(nn.Module):
    """MLP + GRU cell with `out` outputs. step(x (M, F), h (M, d)) -> (y (M, out), h'); reset masks h."""

    def __init__(self, n_in: int, hidden: int, n_out: int, out_gain: float):
        super().__init__()
        self.hidden = hidden
        self.mlp = _mlp(n_in, hidden, hidden)
        self.gru = nn.GRUCell(hidden, hidden)
        self.head = nn.Linear(hidden, n_out)
        nn.init.orthogonal_(self.head.weight, out_gain)
        nn.init.zeros_(self.head.bias)

    def step(self, x: torch.Tensor, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.gru(torch.tanh(self.mlp(x)), h)
        return self.head(h), h


class RecurrentActor(nn.Module):
    """RMAPPO actor on the flat padded observation.

    step(ego, nodes, edges, mask, h (..., N, d)) -> (mean (..., N, 3), h'); forward(ego, nodes, edges,
    mask) is one step from a zero hidden state (a first step; flying it every step would drop the memory).
    """

    recurrent = True

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.flat = FlatEncoder(cfg)
        self.core = RecurrentNet(self.flat.size, cfg.hidden, ACTION_DIM, out_gain=0.01)
        self.log_std = nn.Parameter(torch.full((ACTION_DIM,), cfg.log_std_init))
        self.hidden = cfg.hidden

    def initial_state(self, *lead: int) -> torch.Tensor:
        return torch.zeros(lead + (self.hidden,))

    def step(self, ego, nodes, edges, mask, h):
        del edges
        x = self.flat(ego, nodes, mask)
        lead = x.shape[:-1]
        y, h = self.core.step(x.reshape(-1, x.shape[-1]), h.reshape(-1, self.hidden))
        return torch.tanh(y).reshape(lead + (ACTION_DIM,)), h.reshape(lead + (self.hidden,))

    def forward(self, ego, nodes, edges, mask) -> torch.Tensor:
        h = torch.zeros(ego.shape[:-1] + (self.hidden,), dtype=ego.dtype)
        return self.step(ego, nodes, edges, mask, h)[0]


class RecurrentCritic(nn.Module):
    """RMAPPO critic: GRU on (own flat obs || mean over UAVs of flat obs). step(..., h) -> (V (..., N), h')."""

    recurrent = True

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.flat = FlatEncoder(cfg)
        self.core = RecurrentNet(2 * self.flat.size, cfg.hidden, 1, out_gain=1.0)
        self.hidden = cfg.hidden

    def initial_state(self, *lead: int) -> torch.Tensor:
        return torch.zeros(lead + (self.hidden,))

    def step(self, ego, nodes, edges, mask, h):
        del edges
        x = self.flat(ego, nodes, mask)
        x = torch.cat([x, x.mean(dim=-2, keepdim=True).expand_as(x)], dim=-1)
        lead = x.shape[:-1]
        y, h = self.core.step(x.reshape(-1, x.shape[-1]), h.reshape(-1, self.hidden))
        return y.reshape(lead), h.reshape(lead + (self.hidden,))


def build_actor(cfg: ModelConfig) -> nn.Module:
    if cfg.graph_actor:  # an off-policy learner flying the EC actor
        return GraphActor(replace(cfg, algo="ec-informappo", graph_actor=False))
    return RecurrentActor(cfg) if cfg.algo in ("rmappo",) + OFFPOLICY_ALGOS else GraphActor(cfg)


def edges_from_nodes(nodes: torch.Tensor) -> torch.Tensor:
    """The edge features e_ij = (p_ij, v_ij, |p_ij|) (..., K, 7) that flightgnn.observation derives from the
    node features (..., K, F_NODE): for observations stored without them (the off-policy replay's flat rows)."""
    return nodes[..., list(EDGE_COLUMNS)]


def build_critic(cfg: ModelConfig) -> nn.Module:
    return RecurrentCritic(cfg) if cfg.algo == "rmappo" else GraphCritic(cfg)
