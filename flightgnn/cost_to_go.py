"""Each UAV's cost-to-go through its scene: a privileged input for the centralised critic.

MAPPO's critic is used only in training, so it may read the global state (centralised training,
decentralised execution); the actor still reads only its local graph. What the local critic cannot see is
how far a UAV really is from its target once boxes stand in the way: for a box dead ahead, flying a little
to the left or right changes nothing it sees until a detour is already made, so the advantage of a sideways
step is zero however many flights it averages. Given the scene's cost-to-go, V can rank those states, and
a sideways step that shortens the way round earns a positive TD error at once.

The field is the planner's (`flightgnn.planner`): the clearance field on a 0.1 m grid, the 26-connected
0.2 m lattice of nodes with clearance >= 0.08 m, edges costing length x (1 + 4 x clearance shortfall below
0.35 m), and Dijkstra from every target over the whole lattice at once. Lattice nodes that are blocked or
unreached take the value of the nearest reached node plus their distance to it, times the largest edge
factor, so the field rises steeply into obstacles instead of jumping to infinity. Values are metres of
weighted path; `CostToGo.at` interpolates them trilinearly.
"""

from __future__ import annotations

from collections import OrderedDict

import numpy as np
from scipy import ndimage, sparse
from scipy.sparse.csgraph import dijkstra

from flightgnn.config import WorldConfig
from flightgnn.geometry import norm3
from flightgnn.planner import ClearanceField, PlannerConfig, lattice_graph


class CostToGo:
    """Per-UAV cost-to-go fields of one scene, (N, X, Y, Z) on the lattice, with interpolation."""

    def __init__(self, fields: np.ndarray, low_m: np.ndarray, spacing_m: float, voxel_m: float):
        self.fields, self.low = fields, np.asarray(low_m, float)
        self.spacing, self.voxel = spacing_m, voxel_m

    def at(self, pos_m: np.ndarray) -> np.ndarray:
        """Cost-to-go (N,) of UAV i at pos_m[i] (N, 3) in its own field."""
        return self.at_each(np.asarray(pos_m, float)[:, None])[:, 0]

    def at_each(self, pos_m: np.ndarray) -> np.ndarray:
        """Cost-to-go (N, M) of UAV i at each of pos_m[i] (N, M, 3), in its own field."""
        pos_m = np.asarray(pos_m, float)
        n, m = pos_m.shape[:2]
        lattice = ((pos_m.reshape(-1, 3) - self.low) / self.voxel - 0.5) * (self.voxel / self.spacing)
        uav = np.repeat(np.arange(n, dtype=float), m)[:, None]
        coords = np.concatenate([uav, lattice], axis=1).T  # (4, N M): UAV index exact, position interpolated
        return ndimage.map_coordinates(self.fields, coords, order=1, mode="nearest").reshape(n, m)


def cost_to_go(obstacle_center_m: np.ndarray, obstacle_half_m: np.ndarray, targets_m: np.ndarray,
               world: WorldConfig, cfg: PlannerConfig | None = None) -> CostToGo:
    """The cost-to-go fields of one scene (boxes and walls as boxes) towards each of `targets_m` (N, 3)."""
    cfg = cfg or PlannerConfig()
    field = ClearanceField(obstacle_center_m, obstacle_half_m, world.arena.low_m, world.arena.high_m,
                           world.uav.radius_m, cfg.grid_m)
    stride = cfg.coarse_stride
    nodes, rows, cols, cost = lattice_graph(field, stride, cfg.node_clearance_m, cfg)
    shape = tuple(-(-n // stride) for n in field.values.shape)
    targets = np.asarray(targets_m, float)
    spacing = cfg.grid_m * stride
    values = np.full((len(targets),) + shape, np.inf)
    if len(nodes):
        xyz = field.point_of(nodes)
        graph = sparse.csr_matrix((np.concatenate([cost, cost]), (np.concatenate([rows, cols]),
                                                                  np.concatenate([cols, rows]))),
                                  shape=(len(nodes),) * 2)
        d_target = norm3(xyz[None] - targets[:, None])  # (N, V)
        sources = np.argmin(d_target, axis=1)
        dist = dijkstra(graph, indices=sources) + d_target[np.arange(len(targets)), sources][:, None]
        values[(slice(None),) + tuple((nodes // stride).T)] = dist
    steepest = spacing * (1.0 + cfg.clearance_weight)
    for v in values:  # blocked or unreached: the nearest reached node's value plus the way to it
        reached = np.isfinite(v)
        if not reached.any():
            v[...] = 0.0
            continue
        gap, nearest = ndimage.distance_transform_edt(~reached, return_indices=True)
        v[...] = v[tuple(nearest)] + steepest * gap
    return CostToGo(values.astype(np.float32), field.low, spacing, cfg.grid_m)


class CostToGoCache:
    """Cost-to-go of every UAV of a `BatchedEnv`, fields kept per scene (least recently used out). A scene is
    known by its content — boxes, walls and targets — so scenes without a seed (hand-made ones) are kept too,
    and scenes of another scenario that share a seed are not confused with each other."""

    def __init__(self, world: WorldConfig, capacity: int = 512, cfg: PlannerConfig | None = None):
        self.world, self.capacity, self.cfg = world, capacity, cfg or PlannerConfig()
        self._fields: OrderedDict[tuple, CostToGo] = OrderedDict()

    def field(self, env, b: int) -> CostToGo:
        key = (int(env.scene_seeds[b]), env.obstacle_center[b].tobytes(), env.obstacle_half[b].tobytes(),
               env.targets[b].tobytes())
        hit = self._fields.get(key)
        if hit is not None:
            self._fields.move_to_end(key)
            return hit
        made = cost_to_go(env.obstacle_center[b], env.obstacle_half[b], env.targets[b], self.world, self.cfg)
        self._fields[key] = made
        while len(self._fields) > self.capacity:
            self._fields.popitem(last=False)
        return made

    def fields(self, env) -> list[CostToGo]:
        """The fields of the scenes the env flies now, one per slot."""
        return [self.field(env, b) for b in range(env.num_envs)]


def lookup(fields: list[CostToGo], pos_m: np.ndarray) -> np.ndarray:
    """(B, N) cost-to-go of the UAVs at pos_m (B, N, 3), slot b in fields[b]."""
    return np.stack([f.at(p) for f, p in zip(fields, pos_m)]).astype(np.float32)
