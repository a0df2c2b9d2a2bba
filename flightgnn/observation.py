"""Per-UAV observation and padded local graph (paper §1.2, DESIGN §5). Numpy only.

This is the one code path that turns world state into policy input: the environment, the PyBullet twin
and the MAVLink bridge all call `build_observation`. Everything is in the ENU simulation frame, SI units,
vectorised over any leading batch shape `...`:

    ego   (..., N, F_EGO)      target offset p_target,i - p_i (3) | own velocity v_i (3)
    nodes (..., N, K, F_NODE)  type one-hot (4: uav, box, wall, target) | p_j - p_i (3) | v_j - v_i (3)
                               | attribute (3: another UAV's p_target,j - p_j, a box's half-extents, else 0)
                               | distance ||p_j - p_i|| (1)
    edges (..., N, K, F_EDGE)  e_ij = (p_ij (3), v_ij (3), ||p_ij|| (1)), neighbour j -> ego i
    mask  (..., N, K)          True where the slot holds a node

Slots: K_u nearest other UAVs within R (centre distance), then K_o nearest obstacles within R (distance to
the box's closest point; walls are obstacles), then the own target, always present. Within a group,
nearest first; empty slots are zero with mask False. For an obstacle, p_j is its closest point to the UAV
and v_j = 0.
"""

from __future__ import annotations

import numpy as np

from flightgnn.config import SensingConfig
from flightgnn.geometry import closest_point_on_boxes, norm3

OBSERVATION_LAYOUT_VERSION = 1
NODE_TYPES = ("uav", "box", "wall", "target")
F_EGO = 6
F_NODE = len(NODE_TYPES) + 3 + 3 + 3 + 1
F_EDGE = 7
OBSERVATION_KEYS = ("ego", "nodes", "edges", "mask")

# node columns (module docstring): the type one-hot's "box" column, then the slices of the layout
BOX = NODE_TYPES.index("box")
REL_POS = slice(4, 7)
REL_VEL = slice(7, 10)
ATTR = slice(10, 13)
DIST = 13
EDGE_COLUMNS = (4, 5, 6, 7, 8, 9, DIST)  # e_ij = (p_ij, v_ij, |p_ij|): the node features these come from


def _nearest(dist: np.ndarray, k: int) -> np.ndarray:
    """Indices of the k smallest entries along the last axis, nearest first: (..., M) -> (..., k)."""
    if k < dist.shape[-1]:
        idx = np.argpartition(dist, k - 1, axis=-1)[..., :k]
    else:
        idx = np.broadcast_to(np.arange(dist.shape[-1]), dist.shape).copy()
    order = np.argsort(np.take_along_axis(dist, idx, axis=-1), axis=-1, kind="stable")
    return np.take_along_axis(idx, order, axis=-1)


def build_observation(
    pos_m: np.ndarray,
    vel_m_s: np.ndarray,
    target_m: np.ndarray,
    obstacle_center_m: np.ndarray,
    obstacle_half_m: np.ndarray,
    obstacle_is_wall: np.ndarray,
    sensing: SensingConfig,
    obstacle_offset_m: np.ndarray | None = None,
    obstacle_dist_m: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Observation dict (see module docstring) from world state.

    pos_m, vel_m_s, target_m (..., N, 3); obstacle_center_m, obstacle_half_m (..., M, 3) with walls among
    them, flagged by obstacle_is_wall (M,) or (..., M). A caller that has them already may pass the
    offsets from each UAV to each obstacle's closest point, obstacle_offset_m (..., N, M, 3), and their
    norms, obstacle_dist_m (..., N, M).
    """
    pos_m = np.asarray(pos_m, dtype=np.float64)
    batch, n = pos_m.shape[:-2], pos_m.shape[-2]
    rows = int(np.prod(batch, dtype=np.int64))
    m = np.shape(obstacle_center_m)[-2]
    pos = pos_m.reshape(rows, n, 3)
    vel = np.asarray(vel_m_s, dtype=np.float64).reshape(rows, n, 3)
    goal = np.asarray(target_m, dtype=np.float64).reshape(rows, n, 3) - pos  # p_target - p, (L, N, 3)
    half = np.broadcast_to(obstacle_half_m, batch + (m, 3)).reshape(rows, m, 3)
    is_wall = np.broadcast_to(np.asarray(obstacle_is_wall, bool), batch + (m,)).reshape(rows, m)
    if obstacle_offset_m is None:
        center = np.broadcast_to(obstacle_center_m, batch + (m, 3)).reshape(rows, m, 3)
        obstacle_offset_m = closest_point_on_boxes(pos, center, half) - pos[:, :, None, :]
    offset = np.asarray(obstacle_offset_m).reshape(rows, n, m, 3)
    dist_o = norm3(offset) if obstacle_dist_m is None else np.asarray(obstacle_dist_m).reshape(rows, n, m)

    ku, ko, radius, k = sensing.max_uavs, sensing.max_obstacles, sensing.radius_m, sensing.num_slots
    nodes = np.zeros((rows, n, k, F_NODE), np.float32)
    mask = np.zeros((rows, n, k), bool)
    r_ix = np.arange(rows)[:, None, None]  # (L, 1, 1)
    i_ix = np.arange(n)[None, :, None]  # (1, N, 1)

    # other UAVs, nearest first by centre distance, self excluded
    rel = pos[:, None, :, :] - pos[:, :, None, :]  # [l, i, j] = p_j - p_i
    dist = norm3(rel)
    dist[:, np.arange(n), np.arange(n)] = np.inf
    ku_eff = min(ku, n - 1)
    if ku_eff > 0:
        j = _nearest(dist, ku_eff)  # (L, N, ku)
        d = dist[r_ix, i_ix, j]
        block = nodes[:, :, :ku_eff]
        block[..., 0] = 1.0
        block[..., REL_POS] = rel[r_ix, i_ix, j]
        block[..., REL_VEL] = vel[r_ix, j] - vel[:, :, None, :]
        block[..., ATTR] = goal[r_ix, j]  # the neighbour's own target offset
        block[..., DIST] = d
        mask[:, :, :ku_eff] = d <= radius

    # obstacles (walls included), nearest first by distance to the closest point
    ko_eff = min(ko, m)
    if ko_eff > 0:
        j = _nearest(dist_o, ko_eff)  # (L, N, ko)
        d = dist_o[r_ix, i_ix, j]
        wall = is_wall[r_ix, j]
        block = nodes[:, :, ku : ku + ko_eff]
        block[..., 1] = ~wall
        block[..., 2] = wall
        block[..., REL_POS] = offset[r_ix, i_ix, j]
        block[..., REL_VEL] = -vel[:, :, None, :]
        block[..., ATTR] = half[r_ix, j] * ~wall[..., None]
        block[..., DIST] = d
        mask[:, :, ku : ku + ko_eff] = d <= radius

    # own target, always present
    nodes[:, :, k - 1, 3] = 1.0
    nodes[:, :, k - 1, REL_POS] = goal
    nodes[:, :, k - 1, REL_VEL] = -vel
    nodes[:, :, k - 1, DIST] = norm3(goal)
    mask[:, :, k - 1] = True

    nodes *= mask[..., None]
    edges = nodes[..., list(EDGE_COLUMNS)]
    ego = np.concatenate([goal, vel], axis=-1).astype(np.float32)
    shape = batch + (n,)
    return {
        "ego": ego.reshape(shape + (F_EGO,)),
        "nodes": nodes.reshape(shape + (k, F_NODE)),
        "edges": edges.reshape(shape + (k, F_EDGE)),
        "mask": mask.reshape(shape + (k,)),
    }


def flat_observation_size(sensing: SensingConfig) -> int:
    return F_EGO + sensing.num_slots * (F_NODE + 1)


def flatten_observation(obs: dict[str, np.ndarray]) -> np.ndarray:
    """Flat padded observation for the MLP baselines: ego | nodes | mask -> (..., N, F_EGO + K (F_NODE + 1))."""
    nodes = obs["nodes"]
    lead = nodes.shape[:-2]
    return np.concatenate(
        [obs["ego"], nodes.reshape(lead + (-1,)), obs["mask"].astype(np.float32)], axis=-1
    ).astype(np.float32)
