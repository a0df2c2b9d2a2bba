"""A privileged planner controller: plan a path through the scene for every UAV, then track it.

It reads the scene straight from the bound `BatchedEnv` (boxes, walls, targets, every UAV's position and
velocity), so it is an upper reference for the learned policies, not one of them.

Planning (once per episode and UAV, when the slot's episode starts):
1. Clearance field: the exact surface clearance of a UAV centred on each cell of a `grid_m` voxel grid to
   the nearest box or wall (per box the distance is separable per axis, so the field is a running minimum
   over M broadcast sums).
2. Graph search: Dijkstra (scipy.sparse.csgraph) on a 26-connected lattice that takes every
   `coarse_stride`-th cell; a node needs clearance >= `node_clearance_m`, an edge also at its midpoint.
   An edge costs its length times 1 + `clearance_weight` * max(0, c_pref - c) / c_pref, where c is the
   edge's smallest clearance and c_pref = `preferred_clearance_m`, so paths keep to the middle of gaps;
   and times 1 + `target_weight` within `target_radius_m` of another UAV's target, where that UAV will
   rest. When the coarse lattice does not connect a start to its target, the full grid
   (stride 1, `fine_node_clearance_m`) is searched instead, and as a last resort the path is the
   straight line.
3. Line-of-sight shortcuts: from each kept vertex, jump to the farthest later vertex whose straight
   segment keeps clearance >= min(`shortcut_clearance_m`, the smallest node clearance of the path it
   replaces), sampled every `sample_m` on the trilinear interpolation of the field.

Tracking (every step, vectorised over scenes and UAVs):
- Pure pursuit: the progress s along the path is the arc length of the closest path point, searched no
  further back than `progress_back_m` and no further ahead than `progress_ahead_m`, never decreasing. The
  UAV heads for the path point `lookahead_m` + `lookahead_s` * |v| further on (the target once that passes
  the end).
- Speed: at most `max_speed_m_s`; at each vertex at most `turn_speed_min_m_s` + (`max_speed_m_s` -
  `turn_speed_min_m_s`) * max(0, cos(turn angle)), approached with deceleration `path_decel_m_s2`; and at
  most sqrt(2 * `path_decel_m_s2` * d) and `hold_gain_1_s` * d, d the distance to the target, which makes
  the UAV settle on its target and hold there after arrival (also when pushed off it).
- UAV-UAV safety (velocity space, per neighbour within `uav_range_m`): the closing speed
  (v_des,i - v_j) . n_ij is limited to sqrt(2 * `brake_m_s2` * (c - `uav_margin_m`)) (negative, i.e. a
  repulsion, inside the margin), where n_ij points to j and c is the surface clearance; the excess is
  removed along n_ij (each UAV does its own share, reciprocally). While closing in within
  `side_range_m`, a UAV also veers right of n_ij (right-hand rule) at up to `side_speed_m_s`, which
  resolves head-on and crossing stand-offs.
- Obstacle safety: the same speed rule towards the closest point of every box and wall with margin
  `obstacle_margin_m`, applied last so that it wins.
- Velocity to action: a = k * v_des + `velocity_gain_1_s` * (v_des - v) (drag compensation plus a
  proportional term), u = a / a_max scaled down as a vector when a component exceeds 1 (keeps the
  direction, unlike the env's per-axis clip).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy import ndimage, sparse
from scipy.sparse.csgraph import dijkstra

from flightgnn.config import WorldConfig, load_world
from flightgnn.geometry import norm3

if TYPE_CHECKING:
    from flightgnn.env import BatchedEnv

_EPS = 1e-9


@dataclass(frozen=True)
class PlannerConfig:
    # planning
    grid_m: float = 0.1  # voxel size of the clearance field
    coarse_stride: int = 2  # lattice of every 2nd voxel (0.2 m) for the graph search
    node_clearance_m: float = 0.08  # smallest clearance of a coarse node / edge midpoint
    fine_node_clearance_m: float = 0.05  # the same on the full grid (fallback search)
    preferred_clearance_m: float = 0.35  # edges with less clearance cost more ...
    clearance_weight: float = 4.0  # ... up to 1 + this times their length at zero clearance
    target_radius_m: float = 0.4  # around another UAV's target ...
    target_weight: float = 3.0  # ... edges cost 1 + this times more
    shortcut_clearance_m: float = 0.2  # clearance a line-of-sight shortcut must keep
    sample_m: float = 0.05  # sample spacing of a shortcut check
    # tracking
    max_speed_m_s: float = 1.6  # cruise speed (terminal speed is 2.0)
    turn_speed_min_m_s: float = 0.5  # speed at a vertex with a right-angle or sharper turn
    path_decel_m_s2: float = 1.5  # planned deceleration before turns and the end
    hold_gain_1_s: float = 3.0  # speed <= this * distance to the target (settle and hold)
    lookahead_m: float = 0.25  # pure-pursuit lookahead at rest ...
    lookahead_s: float = 0.2  # ... plus this times the speed
    progress_back_m: float = 0.2  # progress search window behind ...
    progress_ahead_m: float = 1.0  # ... and ahead of the current progress
    velocity_gain_1_s: float = 8.0  # velocity tracking gain
    # safety layer
    brake_m_s2: float = 2.0  # deceleration assumed by the closing-speed limits
    uav_range_m: float = 1.5  # neighbours considered (centre distance)
    uav_margin_m: float = 0.1  # surface clearance kept to other UAVs
    uav_share: float = 1.0  # share of an excess closing speed each UAV removes
    side_range_m: float = 0.8  # right-hand deflection within this surface clearance ...
    side_speed_m_s: float = 0.5  # ... of up to this speed
    obstacle_margin_m: float = 0.05  # surface clearance kept to boxes and walls


# ----------------------------------------------------------------------------------------------- planning


class ClearanceField:
    """Surface clearance of a UAV to the nearest box or wall on a voxel grid, with interpolation."""

    def __init__(self, center_m: np.ndarray, half_m: np.ndarray, low_m: np.ndarray, high_m: np.ndarray,
                 radius_m: float, grid_m: float):
        self.low = np.asarray(low_m, float)
        self.grid_m = grid_m
        shape = np.round((np.asarray(high_m, float) - self.low) / grid_m).astype(int)
        axes = [self.low[a] + (np.arange(shape[a]) + 0.5) * grid_m for a in range(3)]
        d2 = np.full(shape, np.inf)
        for c, h in zip(center_m, half_m):  # squared distance to each box is a sum of per-axis terms
            dx, dy, dz = (np.maximum(np.abs(axes[a] - c[a]) - h[a], 0.0) ** 2 for a in range(3))
            np.minimum(d2, dx[:, None, None] + dy[None, :, None] + dz[None, None, :], out=d2)
        self.values = np.sqrt(d2) - radius_m  # (X, Y, Z)

    def index_of(self, p_m: np.ndarray) -> np.ndarray:
        """Fractional voxel index of points (..., 3)."""
        return (np.asarray(p_m) - self.low) / self.grid_m - 0.5

    def point_of(self, index: np.ndarray) -> np.ndarray:
        return self.low + (np.asarray(index, float) + 0.5) * self.grid_m

    def at(self, p_m: np.ndarray) -> np.ndarray:
        """Trilinear interpolation at points (..., 3) -> (...)."""
        p = np.asarray(p_m, float)
        idx = self.index_of(p.reshape(-1, 3)).T
        return ndimage.map_coordinates(self.values, idx, order=1, mode="nearest").reshape(p.shape[:-1])


_OFFSETS = np.array([o for o in np.ndindex(3, 3, 3) if o > (1, 1, 1)]) - 1  # 13 half-neighbourhood offsets


def lattice_graph(field: ClearanceField, stride: int, min_clearance: float, cfg: PlannerConfig):
    """Free nodes of the stride-`stride` lattice and their 26-connected edges.

    Returns node voxel indices (V, 3), edge endpoints (E,), (E,) as node numbers, and edge costs (E,)
    (length times the clearance factor).
    """
    c = field.values
    node_c = c[::stride, ::stride, ::stride]
    free = node_c >= min_clearance
    ids = np.full(node_c.shape, -1)
    ids[free] = np.arange(free.sum())
    rows, cols, lengths, clear = [], [], [], []
    for o in _OFFSETS:
        a = tuple(slice(max(0, -d), n - max(0, d)) for d, n in zip(o, node_c.shape))
        b = tuple(slice(max(0, d), n - max(0, -d)) for d, n in zip(o, node_c.shape))
        ia, ib = ids[a], ids[b]
        edge_c = np.minimum(node_c[a], node_c[b])
        if stride > 1:  # the voxel between the two nodes (the midpoint for an even stride)
            shift = o * (stride // 2)
            mid = tuple(slice(s.start * stride + d, None, stride) for s, d in zip(a, shift))
            mid_c = c[mid][tuple(slice(0, n) for n in edge_c.shape)]
            edge_c = np.minimum(edge_c, mid_c)
        keep = (ia >= 0) & (ib >= 0) & (edge_c >= min_clearance)
        rows.append(ia[keep])
        cols.append(ib[keep])
        clear.append(edge_c[keep])
        lengths.append(np.full(int(keep.sum()), field.grid_m * stride * np.sqrt(float(o @ o))))
    rows, cols, lengths, clear = map(np.concatenate, (rows, cols, lengths, clear))
    shortfall = np.maximum(0.0, cfg.preferred_clearance_m - clear) / cfg.preferred_clearance_m
    return np.argwhere(free) * stride, rows, cols, lengths * (1 + cfg.clearance_weight * shortfall)


def _search(field: ClearanceField, starts: np.ndarray, targets: np.ndarray, stride: int, min_clearance: float,
            cfg: PlannerConfig) -> list[np.ndarray | None]:
    """Node paths (start, lattice nodes..., target) per UAV on one lattice; None where not connected."""
    nodes, rows, cols, cost = lattice_graph(field, stride, min_clearance, cfg)
    if len(nodes) == 0:
        return [None] * len(starts)
    xyz = field.point_of(nodes)
    v = len(nodes)
    attach = field.grid_m * stride  # a start or target joins the lattice nodes within this distance
    near_target = norm3(xyz[None] - targets[:, None]) < cfg.target_radius_m  # (N, V)
    # one symmetric CSR structure; its data holds edge numbers + 1, replaced by each UAV's costs
    e = len(rows)
    both_ways = (np.concatenate([rows, cols]), np.concatenate([cols, rows]))
    graph = sparse.csr_matrix((np.arange(1.0, 2 * e + 1), both_ways), shape=(v, v))
    edge_of = (graph.data.astype(np.int64) - 1) % e
    paths: list[np.ndarray | None] = []
    for i, (start, target) in enumerate(zip(starts, targets)):
        others = np.delete(near_target, i, axis=0).any(axis=0)
        graph.data = (cost * (1 + cfg.target_weight * (others[rows] | others[cols])))[edge_of]
        d_target = norm3(xyz - target)
        source = int(np.argmin(d_target))
        if d_target[source] > attach:
            paths.append(None)
            continue
        dist, pred = dijkstra(graph, indices=source, return_predecessors=True)
        d_start = norm3(xyz - start)
        entry_cost = np.where(d_start <= attach, d_start + dist, np.inf)
        node = int(np.argmin(entry_cost))
        if not np.isfinite(entry_cost[node]):
            paths.append(None)
            continue
        chain = [node]
        while chain[-1] != source:
            chain.append(int(pred[chain[-1]]))
        paths.append(np.vstack([start, xyz[chain], target]))
    return paths


def _shortcut(path: np.ndarray, field: ClearanceField, cfg: PlannerConfig) -> np.ndarray:
    """Drop the vertices that a straight segment with enough clearance can skip (greedy, farthest first)."""
    node_c = field.at(path)
    keep, i, last = [0], 0, len(path) - 1
    while i < last:
        js = np.arange(i + 1, last + 1)
        seg = path[js] - path[i]
        n = int(np.ceil(norm3(seg).max() / cfg.sample_m)) + 1
        t = np.linspace(0.0, 1.0, n)
        seg_c = field.at(path[i] + t[None, :, None] * seg[:, None, :]).min(axis=1)  # (J,)
        need = np.minimum(cfg.shortcut_clearance_m, np.minimum.accumulate(node_c[i + 1:]))
        ok = np.flatnonzero(seg_c >= np.minimum(need, node_c[i]) - _EPS)
        i = int(js[ok[-1]]) if len(ok) else i + 1
        keep.append(i)
    return path[keep]


def plan_paths(obstacle_center_m: np.ndarray, obstacle_half_m: np.ndarray, starts_m: np.ndarray,
               targets_m: np.ndarray, world: WorldConfig | None = None,
               cfg: PlannerConfig | None = None) -> list[np.ndarray]:
    """A path (K_i, 3) from each start to its target through one scene (boxes and walls as boxes).

    Each path begins at its start and ends at its target; see the module docstring for the rules.
    """
    world = world or load_world()
    cfg = cfg or PlannerConfig()
    starts, targets = np.asarray(starts_m, float), np.asarray(targets_m, float)
    field = ClearanceField(obstacle_center_m, obstacle_half_m, world.arena.low_m, world.arena.high_m,
                           world.uav.radius_m, cfg.grid_m)
    paths = _search(field, starts, targets, cfg.coarse_stride, cfg.node_clearance_m, cfg)
    missing = [i for i, p in enumerate(paths) if p is None]
    if missing:
        fine = _search(field, starts[missing], targets[missing], 1, cfg.fine_node_clearance_m, cfg)
        for i, p in zip(missing, fine):
            paths[i] = p if p is not None else np.vstack([starts[i], targets[i]])
    return [_shortcut(p, field, cfg) for p in paths]


# ----------------------------------------------------------------------------------------------- tracking


class PlannerController:
    """Privileged controller: plans every UAV's path at the start of each episode and tracks it.

    `bind(env)` once with the `BatchedEnv` it flies; then call it with each observation (only its shape is
    used: the state comes from the env). Slots are re-planned when their episode starts (env.t == 0 after
    a step, or a new scene seed), so it also works in a plain step loop without `reset`.
    """

    def __init__(self, cfg: PlannerConfig | None = None):
        self.cfg = cfg or PlannerConfig()
        self.env: "BatchedEnv | None" = None

    def bind(self, env: "BatchedEnv") -> None:
        """Fly `env`: its scene and state are read on every call."""
        self.env = env
        self.world: WorldConfig = env.world
        self.reset(env.num_envs)

    def reset(self, num_envs: int) -> None:
        """Forget all plans: every slot is planned again on the next call."""
        n = self.env.num_uavs if self.env is not None else 1
        self._planned_seed = np.full(num_envs, np.iinfo(np.int64).min)
        self._planned_at_start = np.zeros(num_envs, bool)  # planned at t == 0 of the current episode
        self._wp = np.zeros((num_envs, n, 2, 3))  # path vertices, padded with the last one
        self._arc = np.zeros((num_envs, n, 2))  # arc length at each vertex
        self._vertex_speed = np.full((num_envs, n, 2), np.inf)  # speed limit at each vertex
        self._progress = np.zeros((num_envs, n))

    def __call__(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """Actions (B, N, 3) in [-1, 1] for the env's current state (`obs` only marks the step)."""
        env = self.env
        if env is None:
            raise RuntimeError("PlannerController.bind(env) must be called before it flies")
        if len(self._progress) != env.num_envs:
            self.reset(env.num_envs)
        self._replan_new_episodes()
        v_des = self._pursuit()
        v_des = self._avoid_uavs(v_des)
        v_des = self._avoid_obstacles(v_des)
        accel = self.world.uav.drag_1_s * v_des + self.cfg.velocity_gain_1_s * (v_des - env.vel)
        u = accel / self.world.uav.accel_max_m_s2
        return u / np.maximum(1.0, np.abs(u).max(axis=-1, keepdims=True))

    # ------------------------------------------------------------------ planning bookkeeping
    def _replan_new_episodes(self) -> None:
        env = self.env
        at_start = env.t == 0
        stale = (at_start & ~self._planned_at_start) | (env.scene_seeds != self._planned_seed)
        self._planned_at_start &= at_start
        slots = np.flatnonzero(stale)
        if len(slots) == 0:
            return
        plans = {int(b): plan_paths(env.obstacle_center[b], env.obstacle_half[b], env.pos[b], env.targets[b],
                                    self.world, self.cfg) for b in slots}
        k = max(self._wp.shape[2], max(len(p) for ps in plans.values() for p in ps))
        if k > self._wp.shape[2]:  # pad every stored path with copies of its last vertex
            grow = k - self._wp.shape[2]
            self._wp = np.concatenate([self._wp, np.repeat(self._wp[:, :, -1:], grow, axis=2)], axis=2)
            self._arc = np.concatenate([self._arc, np.repeat(self._arc[:, :, -1:], grow, axis=2)], axis=2)
            self._vertex_speed = np.pad(self._vertex_speed, ((0, 0), (0, 0), (0, grow)), constant_values=np.inf)
        for b, paths in plans.items():
            for i, p in enumerate(paths):
                self._wp[b, i] = np.vstack([p, np.repeat(p[-1:], k - len(p), axis=0)])
                self._arc[b, i], self._vertex_speed[b, i] = self._profile(self._wp[b, i])
        self._progress[slots] = 0.0
        self._planned_seed[slots] = env.scene_seeds[slots]
        self._planned_at_start[slots] = at_start[slots]

    def _profile(self, wp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Arc length and speed limit at each vertex of one padded path (K, 3)."""
        cfg = self.cfg
        seg = np.diff(wp, axis=0)
        length = norm3(seg)
        arc = np.r_[0.0, np.cumsum(length)]
        unit = seg / np.maximum(length, _EPS)[:, None]
        cos_turn = np.einsum("ij,ij->i", unit[:-1], unit[1:])
        speed = np.full(len(wp), np.inf)  # the start, and the end: limited by the distance to the target
        speed[1:-1] = cfg.turn_speed_min_m_s + (cfg.max_speed_m_s - cfg.turn_speed_min_m_s) * np.maximum(0, cos_turn)
        speed[:-1][length == 0] = np.inf  # the end and its padding copies
        return arc, speed

    # ------------------------------------------------------------------ per-step control, (B, N) at once
    def _pursuit(self) -> np.ndarray:
        """Desired velocity (B, N, 3) towards the lookahead point, with the path's speed limits."""
        cfg, env = self.cfg, self.env
        pos, wp, arc = env.pos, self._wp, self._arc
        a, seg = wp[..., :-1, :], np.diff(wp, axis=-2)  # (B, N, K-1, 3)
        length2 = np.einsum("...k,...k->...", seg, seg)
        t = np.clip(np.einsum("...k,...k->...", pos[..., None, :] - a, seg) / np.maximum(length2, _EPS), 0.0, 1.0)
        closest = a + t[..., None] * seg
        d = norm3(pos[..., None, :] - closest)
        s = arc[..., :-1] + t * np.sqrt(length2)
        s_now = self._progress[..., None]
        in_window = (arc[..., 1:] >= s_now - cfg.progress_back_m) & (arc[..., :-1] <= s_now + cfg.progress_ahead_m)
        best = np.argmin(np.where(in_window, d, np.inf), axis=-1)[..., None]
        s_best = np.take_along_axis(s, best, axis=-1)[..., 0]
        self._progress = np.clip(s_best, self._progress, self._progress + cfg.progress_ahead_m)

        speed = norm3(env.vel)
        s_look = np.minimum(self._progress + cfg.lookahead_m + cfg.lookahead_s * speed, arc[..., -1])
        k = np.clip((arc <= s_look[..., None]).sum(axis=-1) - 1, 0, wp.shape[-2] - 2)[..., None]
        seg_len = np.take_along_axis(arc, k + 1, axis=-1) - np.take_along_axis(arc, k, axis=-1)
        frac = np.clip((s_look[..., None] - np.take_along_axis(arc, k, axis=-1)) / np.maximum(seg_len, _EPS), 0, 1)
        k3 = k[..., None]
        look = (np.take_along_axis(wp, k3, axis=-2)[..., 0, :] * (1 - frac)
                + np.take_along_axis(wp, k3 + 1, axis=-2)[..., 0, :] * frac)
        to_look = look - pos
        direction = to_look / np.maximum(norm3(to_look), _EPS)[..., None]

        to_vertex = arc - self._progress[..., None]  # arc length to each vertex, (B, N, K)
        brake = np.sqrt(self._vertex_speed**2 + 2 * cfg.path_decel_m_s2 * np.maximum(to_vertex, 0.0))
        limit = np.where(to_vertex >= 0, brake, np.inf).min(axis=-1)
        to_target = norm3(env.targets - pos)
        limit = np.minimum.reduce([limit, np.full_like(limit, cfg.max_speed_m_s), cfg.hold_gain_1_s * to_target,
                                   np.sqrt(2 * cfg.path_decel_m_s2 * to_target)])
        return direction * limit[..., None]

    def _avoid_uavs(self, v_des: np.ndarray) -> np.ndarray:
        """Limit closing speeds to the other UAVs; veer right while closing in (module docstring)."""
        cfg, env = self.cfg, self.env
        r = self.world.uav.radius_m
        diff = env.pos[..., None, :, :] - env.pos[..., :, None, :]  # (B, N, N, 3): i -> j
        dist = norm3(diff)
        n_ij = diff / np.maximum(dist, _EPS)[..., None]
        clear = dist - 2 * r
        near = (dist < cfg.uav_range_m) & ~np.eye(env.num_uavs, dtype=bool)
        rel_des = v_des[..., :, None, :] - env.vel[..., None, :, :]
        closing = np.einsum("...k,...k->...", rel_des, n_ij)
        gap = clear - cfg.uav_margin_m
        allowed = np.sign(gap) * np.sqrt(2 * cfg.brake_m_s2 * np.abs(gap))
        excess = np.where(near, np.maximum(0.0, closing - allowed), 0.0)
        v_des = v_des - cfg.uav_share * np.einsum("...j,...jk->...k", excess, n_ij)

        rel_now = np.einsum("...k,...k->...", env.vel[..., :, None, :] - env.vel[..., None, :, :], n_ij)
        right = np.stack([n_ij[..., 1], -n_ij[..., 0], np.zeros_like(dist)], axis=-1)  # n x z_up
        right /= np.maximum(norm3(right), _EPS)[..., None]
        weight = np.clip((cfg.side_range_m - clear) / (cfg.side_range_m - cfg.uav_margin_m), 0.0, 1.0)
        weight = np.where(near & (rel_now > 0), weight, 0.0)
        return v_des + cfg.side_speed_m_s * np.einsum("...j,...jk->...k", weight, right)

    def _avoid_obstacles(self, v_des: np.ndarray) -> np.ndarray:
        """Limit the speed towards every box and wall's closest point (module docstring)."""
        cfg, env = self.cfg, self.env
        dist = env.obstacle_dist  # (B, N, M), from the env's closest points of this step
        n = env.obstacle_offset / np.maximum(dist, _EPS)[..., None]
        gap = dist - self.world.uav.radius_m - cfg.obstacle_margin_m
        allowed = np.sign(gap) * np.sqrt(2 * cfg.brake_m_s2 * np.abs(gap))
        toward = np.einsum("...k,...mk->...m", v_des, n)
        excess = np.maximum(0.0, toward - allowed)
        return v_des - np.einsum("...m,...mk->...k", excess, n)
