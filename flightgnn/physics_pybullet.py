"""PyBullet stepping for B scenes: the twin of `physics_mujoco` (DESIGN §3 dynamics, issue 5).

The paper's results come from PyBullet; this backend flies the same `Scene` objects (one source of truth:
no second scene format) with the same discrete dynamics, so that the two simulators can be held against
each other (`flightgnn.twin`). Only stepping differs: collision events, clearances, rewards and
observations are computed by `BatchedEnv` from the positions returned here, exactly as for MuJoCo.

Layout. One `p.DIRECT` client per environment slot. Slots never interact, so an episode's outcome is a
function of its scene and actions alone, never of which other scenes share the batch (tested), and
coordinates are the scene's own (no spatial offsets). Per slot:
  - walls and obstacles: static compounds of boxes (the walls are `geometry.wall_boxes`), collision margin
    0 (Bullet's default 0.001 m rounds box edges and corners), at most 16 boxes per compound because
    pybullet's createCollisionShapeArray silently drops every shape after the 16th;
  - UAVs: one multibody with a fixed base at the origin and, per UAV, a chain of three prismatic joints
    (x, y, z) whose last link is the sphere (mass m, radius r) — MuJoCo's three slide joints, so the joint
    coordinates *are* the ENU position and the UAV cannot rotate. One `getJointStates` and one
    `setJointMotorControlArray` per slot and physics step serve all N UAVs; a new scene of the same size
    is a joint reset plus new obstacle compounds. Intermediate links are massless: the mass matrix is m·I.

Dynamics. Bullet integrates semi-implicit (symplectic) Euler, v' = v + h·F/m, p' = p + h·v' (tested).
MuJoCo's Euler step with implicit joint damping is v' = (v + h·a)/(1 + h·k), p' = p + h·v'; both agree
when, at every physics step, the force is F = m·(a − k·v)/(1 + h·k) with v the velocity after the previous
step. Gravity, Bullet's linear/angular/joint damping, the default joint motors and sleeping are off; the
time step is h, one Bullet step per `stepSimulation`.

Contacts. MuJoCo (geom margin 0) starts a contact at overlap and applies it on the next physics step.
Bullet does the same for these shapes provided `contactBreakingThreshold` is tiny but not zero: with the
default 0.02 m a plain box gets speculative contacts that, with any restitution, turn a UAV around before
it touches (no collision event would register: measured), and with exactly 0 Bullet drops a fresh contact
point whose tangential drift is round-off (measured with the default box margin: the contact then acts one
step late). The bounce is Bullet's restitution (no velocity threshold: MuJoCo's soft contact has none)
plus its ERP push-out; `CONTACT` holds the values chosen by measuring both simulators' rebound
(`flightgnn.twin.contact_response`). Bullet combines restitution as a product, so the UAVs' and the
obstacles' own coefficients are chosen such that UAV-obstacle (e_u·e_o) and UAV-UAV (e_u²) bounces each
match MuJoCo's. Contacts are frictionless, as MuJoCo's condim=1.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import sys
from dataclasses import dataclass, field
from typing import Iterator

import numpy as np

from flightgnn.config import ConfigError, WorldConfig
from flightgnn.geometry import wall_boxes
from flightgnn.scene import Scene


@contextlib.contextmanager
def _c_stderr_silenced() -> Iterator[None]:
    """Point file descriptor 2 at /dev/null for the block: pybullet's C code prints a "pybullet build
    time" banner there when it is imported, which would land in the middle of a command's output."""
    sys.stderr.flush()
    try:
        saved = os.dup(2)
    except OSError:  # no stderr at all: nothing to protect
        yield
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 2)
        yield
    finally:
        ctypes.CDLL(None).fflush(None)  # anything C buffered goes to /dev/null too
        os.dup2(saved, 2)
        os.close(saved)
        os.close(devnull)


with _c_stderr_silenced():
    import pybullet as p


@dataclass(frozen=True)
class ContactModel:
    """Bullet's contact parameters (see the module docstring for how they are chosen)."""

    uav_restitution: float  # e_u: UAV-UAV bounce is e_u**2
    obstacle_restitution: float  # e_o: UAV-box/wall bounce is e_u * e_o
    contact_erp: float  # fraction of the penetration removed per step (Bullet's contactERP)
    breaking_threshold_m: float = 1e-9  # contacts at overlap only, as MuJoCo's margin 0 (module docstring)
    restitution_velocity_threshold_m_s: float = 0.0
    solver_iterations: int = 50

    def __post_init__(self) -> None:
        for name in ("uav_restitution", "obstacle_restitution", "contact_erp"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"ContactModel.{name} must be in [0, 1], got {value}")


# Measured with `flightgnn.twin.contact_response` (100 head-on trials each, phases of the overlap at first
# contact spread over one physics step). MuJoCo's soft contact rebounds from a box with e = 0.20 on
# average (0.02-0.41, nearly uniform in the overlap phase, independent of speed 0.5-1.7 m/s) and from
# another UAV with e = 0.45 (0.02-0.95). Bullet's rebound is e_pair + erp·φ (φ the overlap as a fraction
# of one step's travel), so erp = 0.4 with e_u·e_o = 0 gives UAV-box 0.20 (0.00-0.39), and e_u² = 0.25
# gives UAV-UAV 0.43 (0.25-0.64): the same means, and for boxes the same spread.
CONTACT = ContactModel(uav_restitution=0.5, obstacle_restitution=0.0, contact_erp=0.4)


# pybullet never frees a collision shape once a body has used it (removeCollisionShape refuses, removeBody
# keeps it): each scene's obstacles leak ~100 kB (measured). A slot is therefore rebuilt from scratch
# (resetSimulation, walls and UAVs again: ~3 ms) after this many obstacle sets, which bounds the leak to
# ~2 MB per slot and costs ~0.15 ms per scene.
_REBUILD_EVERY = 20
_MAX_COMPOUND = 16  # shapes per createCollisionShapeArray that pybullet keeps


@dataclass
class _Slot:
    client: int
    uav_body: int = -1
    num_uavs: int = 0
    joints: list[int] = field(default_factory=list)
    box_bodies: list[int] = field(default_factory=list)
    box_key: bytes | None = None  # the obstacle set now loaded (centres and half-extents, raw bytes)
    box_loads: int = 0  # obstacle sets loaded since the slot was (re)built


class PybulletBackend:
    """Physics for `num_envs` scenes in PyBullet, with MujocoBackend's interface."""

    name = "pybullet"

    def __init__(self, world: WorldConfig, num_envs: int, *, contact: ContactModel = CONTACT):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.world = world
        self.num_envs = num_envs
        self.substeps = world.time.substeps
        self.contact = contact
        u = world.uav
        h = world.time.physics_step_s
        self._force_per_accel = u.mass_kg / (1.0 + h * u.drag_1_s)  # F = this * (a - k v)   [kg]
        self._slots: list[_Slot] = []
        for _ in range(num_envs):
            c = p.connect(p.DIRECT)
            if c < 0:
                self.close()
                raise RuntimeError("pybullet could not open a DIRECT client")
            self._slots.append(_Slot(client=c))
            self._build(self._slots[-1])
        self._loaded = np.zeros(num_envs, bool)
        self._vel: np.ndarray | None = None  # (B, N, 3) after the last physics step [m/s]
        self._pos: np.ndarray | None = None  # (B, N, 3) [m]

    # ------------------------------------------------------------------ clients
    def _build(self, slot: _Slot) -> None:
        """An empty world in the slot's client: parameters, gravity off, the six walls."""
        c, cm = slot.client, self.contact
        p.resetSimulation(physicsClientId=c)
        p.setGravity(0.0, 0.0, 0.0, physicsClientId=c)
        p.setPhysicsEngineParameter(
            fixedTimeStep=self.world.time.physics_step_s, numSubSteps=1,
            numSolverIterations=cm.solver_iterations, contactBreakingThreshold=cm.breaking_threshold_m,
            restitutionVelocityThreshold=cm.restitution_velocity_threshold_m_s, contactERP=cm.contact_erp,
            deterministicOverlappingPairs=1, physicsClientId=c)
        self._static_boxes(c, *wall_boxes(self.world.arena))
        slot.uav_body, slot.num_uavs, slot.joints = -1, 0, []
        slot.box_bodies, slot.box_key, slot.box_loads = [], None, 0

    def _static_boxes(self, client: int, centers_m: np.ndarray, halves_m: np.ndarray) -> list[int]:
        """Static bodies holding the given axis-aligned boxes, as compounds of at most 16 boxes each.

        pybullet's createCollisionShapeArray keeps only the first 16 shapes and silently drops the rest
        (tests/test_twin.py checks that every box of a hard scene stops a UAV). Collision margin 0, as
        Bullet would otherwise round box edges and corners by its default margin (0.001 m, measured).
        """
        bodies = []
        for k in range(0, len(halves_m), _MAX_COMPOUND):
            half, center = halves_m[k : k + _MAX_COMPOUND].tolist(), centers_m[k : k + _MAX_COMPOUND].tolist()
            shape = p.createCollisionShapeArray([p.GEOM_BOX] * len(half), halfExtents=half,
                                                collisionFramePositions=center, physicsClientId=client)
            body = p.createMultiBody(0.0, shape, -1, [0.0, 0.0, 0.0], physicsClientId=client)
            p.changeDynamics(body, -1, restitution=self.contact.obstacle_restitution, lateralFriction=0.0,
                             rollingFriction=0.0, spinningFriction=0.0, collisionMargin=0.0,
                             physicsClientId=client)
            bodies.append(body)
        return bodies

    def _make_uavs(self, slot: _Slot, num_uavs: int) -> None:
        """The UAV multibody: per UAV, prismatic x -> y -> z links from a fixed base; z carries the sphere."""
        c, u = slot.client, self.world.uav
        if slot.uav_body >= 0:
            p.removeBody(slot.uav_body, physicsClientId=c)  # its shapes leak too (rare: N changes)
        sphere = p.createCollisionShape(p.GEOM_SPHERE, radius=u.radius_m, physicsClientId=c)
        masses, shapes, parents, axes = [], [], [], []
        for i in range(num_uavs):
            for a in range(3):
                masses.append(u.mass_kg if a == 2 else 0.0)
                shapes.append(sphere if a == 2 else -1)
                parents.append(0 if a == 0 else 3 * i + a)  # 0: the base; j + 1: link j
                axes.append([1.0 if b == a else 0.0 for b in range(3)])
        n = len(masses)
        zeros, identity = [[0.0, 0.0, 0.0]] * n, [[0.0, 0.0, 0.0, 1.0]] * n
        body = p.createMultiBody(
            0.0, -1, -1, [0.0, 0.0, 0.0], linkMasses=masses, linkCollisionShapeIndices=shapes,
            linkVisualShapeIndices=[-1] * n, linkPositions=zeros, linkOrientations=identity,
            linkInertialFramePositions=zeros, linkInertialFrameOrientations=identity,
            linkParentIndices=parents, linkJointTypes=[p.JOINT_PRISMATIC] * n, linkJointAxis=axes,
            flags=p.URDF_USE_SELF_COLLISION, physicsClientId=c)
        joints = list(range(n))
        p.setJointMotorControlArray(body, joints, p.VELOCITY_CONTROL, forces=[0.0] * n, physicsClientId=c)
        # whole-body settings go with the base: an activationState given with a link index makes
        # pybullet drop the entire changeDynamics command, silently
        p.changeDynamics(body, -1, linearDamping=0.0, angularDamping=0.0,
                         activationState=p.ACTIVATION_STATE_DISABLE_SLEEPING, physicsClientId=c)
        for j in joints:
            p.changeDynamics(body, j, jointDamping=0.0, lateralFriction=0.0, rollingFriction=0.0,
                             spinningFriction=0.0, restitution=self.contact.uav_restitution, physicsClientId=c)
        slot.uav_body, slot.num_uavs, slot.joints = body, num_uavs, joints

    def _load_boxes(self, slot: _Slot, scene: Scene) -> None:
        key = scene.box_center_m.tobytes() + scene.box_half_m.tobytes()
        if key == slot.box_key:
            return
        if slot.box_loads >= _REBUILD_EVERY:
            self._build(slot)
        for body in slot.box_bodies:
            p.removeBody(body, physicsClientId=slot.client)
        slot.box_bodies = self._static_boxes(slot.client, scene.box_center_m, scene.box_half_m)
        slot.box_key = key
        slot.box_loads += 1

    # ------------------------------------------------------------------ scenes
    def set_scenes(self, env_ids: np.ndarray, scenes: list[Scene]) -> None:
        """Load `scenes[k]` into slot `env_ids[k]`, UAVs at rest at their starts."""
        env_ids = np.asarray(env_ids).tolist()
        if len(env_ids) != len(scenes):
            raise ValueError(f"env_ids ({len(env_ids)}) and scenes ({len(scenes)}) differ in length")
        for b, scene in zip(env_ids, scenes):
            slot = self._slots[b]
            if self._pos is not None and scene.num_uavs != self._pos.shape[1]:
                raise ValueError(f"scene has {scene.num_uavs} UAVs, the other slots {self._pos.shape[1]}")
            self._load_boxes(slot, scene)  # first: it may rebuild the slot
            if slot.num_uavs != scene.num_uavs:
                self._make_uavs(slot, scene.num_uavs)
            p.resetJointStatesMultiDof(slot.uav_body, slot.joints, [[q] for q in scene.starts_m.ravel().tolist()],
                                       [[0.0]] * len(slot.joints), physicsClientId=slot.client)
            if self._pos is None:
                self._pos = np.zeros((self.num_envs, scene.num_uavs, 3))
                self._vel = np.zeros((self.num_envs, scene.num_uavs, 3))
            self._pos[b] = scene.starts_m
            self._vel[b] = 0.0
            self._loaded[b] = True

    # ------------------------------------------------------------------ stepping
    def step(self, accel_ratio: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Advance every slot one control step.

        accel_ratio (B, N, 3) in [-1, 1] -> positions (B, S, N, 3) [m] and velocities (B, S, N, 3) [m/s]
        after each of the S physics sub-steps.
        """
        if not self._loaded.all():
            raise RuntimeError("set_scenes must load every slot before step")
        b, n = self._pos.shape[:2]
        accel = self.world.uav.accel_max_m_s2 * np.asarray(accel_ratio, np.float64).reshape(b, n, 3)
        positions = np.empty((b, self.substeps, n, 3))
        velocities = np.empty((b, self.substeps, n, 3))
        get_states, set_forces, step = p.getJointStates, p.setJointMotorControlArray, p.stepSimulation
        torque = p.TORQUE_CONTROL
        for s in range(self.substeps):
            forces = (self._force_per_accel * (accel - self.world.uav.drag_1_s * self._vel)).reshape(b, 3 * n).tolist()
            qs, qds = [], []
            for slot, f in zip(self._slots, forces):
                c = slot.client
                set_forces(slot.uav_body, slot.joints, torque, forces=f, physicsClientId=c)
                step(physicsClientId=c)
                states = get_states(slot.uav_body, slot.joints, physicsClientId=c)
                qs.append([st[0] for st in states])
                qds.append([st[1] for st in states])
            positions[:, s] = np.reshape(qs, (b, n, 3))
            velocities[:, s] = np.reshape(qds, (b, n, 3))
            self._vel = velocities[:, s]
        self._pos = positions[:, -1].copy()
        self._vel = velocities[:, -1].copy()
        return positions, velocities

    def get_state(self) -> np.ndarray:
        raise ConfigError("state snapshots (BatchedEnv.snapshot, vine rollouts) need the mujoco backend")

    def set_state(self, state: np.ndarray) -> None:
        raise ConfigError("state snapshots (BatchedEnv.snapshot, vine rollouts) need the mujoco backend")

    def close(self) -> None:
        for slot in self._slots:
            if p.isConnected(physicsClientId=slot.client):
                p.disconnect(physicsClientId=slot.client)
        self._slots = []

    def __enter__(self) -> "PybulletBackend":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
