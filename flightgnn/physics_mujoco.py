"""MuJoCo stepping for B scenes at once (DESIGN §3 dynamics; the environment's default backend).

One MjModel per environment slot, compiled once from a scene's MJCF; a new scene of the same size is
written into the model in place (box poses and sizes with their bounding volumes, UAV start bodies,
target sites), which is bit-for-bit the same as compiling it afresh (tested) and ~100x cheaper.
All slots advance together through `mujoco.rollout` on a persistent thread pool.

A UAV body sits at its start; its three slide joints carry the displacement, so p = start + qpos.
"""

from __future__ import annotations

import mujoco
import numpy as np
from mujoco import rollout

from flightgnn.config import WorldConfig
from flightgnn.scene import Scene

_STATE_SPEC = mujoco.mjtState.mjSTATE_FULLPHYSICS  # time | qpos | qvel | act | ...


class MujocoBackend:
    """Physics for `num_envs` scenes of `num_uavs` UAVs and `num_boxes` boxes each."""

    name = "mujoco"

    def __init__(self, world: WorldConfig, num_envs: int, nthread: int | None = None):
        self.world = world
        self.num_envs = num_envs
        self.substeps = world.time.substeps
        self._models: list[mujoco.MjModel | None] = [None] * num_envs
        self._starts: np.ndarray | None = None  # (B, N, 3)
        self._state: np.ndarray | None = None  # (B, nstate)
        self._nthread = nthread if nthread is not None else min(2, num_envs)
        self._rollout = rollout.Rollout(nthread=self._nthread) if self._nthread > 1 else None
        self._datas: list[mujoco.MjData] = []

    # ------------------------------------------------------------------ scenes
    def set_scenes(self, env_ids: np.ndarray, scenes: list[Scene]) -> None:
        """Load `scenes[k]` into slot `env_ids[k]`, UAVs at rest at their starts."""
        for b, scene in zip(np.asarray(env_ids).tolist(), scenes):
            model = self._models[b]
            if model is None or not _same_size(model, scene):
                model = mujoco.MjModel.from_xml_string(scene.to_mjcf(self.world))
                self._models[b] = model
            else:
                write_scene(model, scene)
            self._ensure_buffers(model, scene.num_uavs)
            self._starts[b] = scene.starts_m
            self._state[b] = 0.0

    def _ensure_buffers(self, model: mujoco.MjModel, num_uavs: int) -> None:
        if self._state is None:
            nstate = mujoco.mj_stateSize(model, _STATE_SPEC)
            self._state = np.zeros((self.num_envs, nstate))
            self._starts = np.zeros((self.num_envs, num_uavs, 3))
            self._out = np.zeros((self.num_envs, self.substeps, nstate))
            self._nq, self._nv = model.nq, model.nv
            self._datas = [mujoco.MjData(model) for _ in range(max(1, self._nthread))]

    def get_state(self) -> np.ndarray:
        """(B, nstate) copy of every slot's MuJoCo state (time, qpos, qvel, ...)."""
        return self._state.copy()

    def set_state(self, state: np.ndarray) -> None:
        """Every slot's state from `state` (B, nstate), as get_state gave it (the slots' scenes already set)."""
        self._state[:] = state

    def model(self, env_id: int) -> mujoco.MjModel:
        return self._models[env_id]

    # ------------------------------------------------------------------ stepping
    def step(self, accel_ratio: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Advance every slot one control step.

        accel_ratio (B, N, 3) in [-1, 1] -> positions (B, S, N, 3) [m] and velocities (B, S, N, 3) [m/s]
        after each of the S physics sub-steps.
        """
        if any(m is None for m in self._models):
            raise RuntimeError("set_scenes must load every slot before step")
        b, n = self._starts.shape[:2]
        ctrl = np.broadcast_to(np.asarray(accel_ratio, np.float64).reshape(b, 1, n * 3), (b, self.substeps, n * 3))
        ctrl = np.ascontiguousarray(ctrl)
        if self._rollout is not None:
            self._rollout.rollout(self._models, self._datas, self._state, ctrl, nstep=self.substeps,
                                  state=self._out, skip_checks=True)
        else:
            rollout.rollout(self._models, self._datas, self._state, ctrl, nstep=self.substeps, state=self._out)
        self._state[:] = self._out[:, -1]
        qpos = self._out[:, :, 1 : 1 + self._nq].reshape(b, self.substeps, n, 3)
        qvel = self._out[:, :, 1 + self._nq : 1 + self._nq + self._nv].reshape(b, self.substeps, n, 3)
        return self._starts[:, None] + qpos, qvel.copy()

    def close(self) -> None:
        if self._rollout is not None:
            self._rollout.close()
            self._rollout = None

    def __enter__(self) -> "MujocoBackend":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _same_size(model: mujoco.MjModel, scene: Scene) -> bool:
    return model.nbody - 1 == scene.num_uavs and model.ngeom == 6 + scene.num_boxes + scene.num_uavs


def write_scene(model: mujoco.MjModel, scene: Scene) -> None:
    """Overwrite a compiled scene model of the same size with another scene, in place.

    The compiler's bounding-volume tree of the static geoms is not rebuilt, so the midphase that would use
    it is switched off (scene MJCF does so already; this covers models compiled from older files).
    """
    model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_MIDPHASE
    boxes = np.array([model.geom(f"box{j}").id for j in range(scene.num_boxes)], dtype=int)
    if len(boxes):
        model.geom_pos[boxes] = scene.box_center_m
        model.geom_size[boxes] = scene.box_half_m
        model.geom_aabb[boxes, :3] = 0.0
        model.geom_aabb[boxes, 3:] = scene.box_half_m
        model.geom_rbound[boxes] = np.linalg.norm(scene.box_half_m, axis=1)
    for i in range(scene.num_uavs):
        model.body(f"uav{i}").pos[:] = scene.starts_m[i]
        model.site(f"target{i}").pos[:] = scene.targets_m[i]
