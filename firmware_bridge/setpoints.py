"""What the bridge sends each vehicle: SET_POSITION_TARGET_LOCAL_NED per setpoint mode (DESIGN §8, issue 13).

The policy commands a = a_max·u of DESIGN §3's point mass, dv/dt = a − k·v. An autopilot flies a setpoint
acceleration as the vehicle's *kinematic* acceleration of a drag-free body (ArduCopter GUIDED feeds it to its
position controller as the target's acceleration; PX4 likewise), so a raw `a` makes the vehicle speed up
far past the model's terminal speed. Each mode therefore sends what the model itself does:

| mode | type_mask | fields used (MAV_FRAME_LOCAL_NED) | ArduCopter GUIDED sub-mode |
| --- | --- | --- | --- |
| reference (ArduPilot default) | 0x0C00 | position, velocity, acceleration | PosVelAccel |
| accel (PX4 default) | 0x0C3F | acceleration | Accel |
| velaccel | 0x0C07 | velocity, acceleration | VelAccel |
| hold: velocity | 0x0DC7 | velocity (zero) | VelAccel |
| hold: position, geofence recovery | 0x0DF8 | position | Pos |
| fence brake | 0x0C07 | velocity, acceleration (zero on the braked axes; see `fence_stop`) | VelAccel |

(type_mask bits set = field ignored: 0x007 position, 0x038 velocity, 0x1C0 acceleration, 0x200 force,
0x400 yaw, 0x800 yaw rate; yaw and yaw rate are always ignored, the force bit never set.)

- **reference**: `flightgnn.vehicle_model.ReferenceIntegrator` integrates the model one control step ahead
  under the policy's acceleration from the reference's own state (re-anchored to the measured state when
  they drift apart by more than `reference_max_position_error_m` / `..._velocity_error_m_s`, and when the
  vehicle resumes after a hold); it streams the reference's position and velocity at the step's start
  (velocity clamped per axis to the speed limit) and its net acceleration a − k·v. GUIDED moves position
  and velocity on with that acceleration until the next setpoint, so its position loop tracks the trained
  model's trajectory.
- **accel**: the net acceleration that takes the measured velocity to the model's velocity one control
  step later, (v(Δt) − v)/Δt = a − k·v to first order in k·Δt.
- **velaccel**: the model's velocity one control step ahead of the measured one, and the net acceleration
  there (a − k·v(Δt)).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flightgnn.config import WorldConfig
from flightgnn.dynamics import velocity_after
from flightgnn.vehicle_model import ReferenceConfig, ReferenceIntegrator

TYPE_MASK_REFERENCE = 0x0C00  # ignore yaw, yaw rate: position + velocity + acceleration
TYPE_MASK_ACCEL = 0x0C3F  # ignore position, velocity, yaw, yaw rate: acceleration only
TYPE_MASK_VEL_ACCEL = 0x0C07  # ignore position, yaw, yaw rate
TYPE_MASK_VELOCITY = 0x0DC7  # ignore position, acceleration, yaw, yaw rate (the velocity hold)
TYPE_MASK_POSITION = 0x0DF8  # ignore velocity, acceleration, yaw, yaw rate (the position hold, recovery)
LATERAL_ACCEL_WHILE_BRAKING = 1.0  # m/s²: what the fence brake leaves the other horizontal axis
MODE_TYPE_MASKS = {"reference": TYPE_MASK_REFERENCE, "accel": TYPE_MASK_ACCEL, "velaccel": TYPE_MASK_VEL_ACCEL}


@dataclass(frozen=True)
class Setpoint:
    """One SET_POSITION_TARGET_LOCAL_NED in the simulation frame (ENU); None fields are ignored (zeros)."""

    type_mask: int
    pos_enu_m: np.ndarray | None = None
    vel_enu_m_s: np.ndarray | None = None
    accel_enu_m_s2: np.ndarray | None = None


def velocity_hold() -> Setpoint:
    return Setpoint(TYPE_MASK_VELOCITY, vel_enu_m_s=np.zeros(3))


def position_hold(pos_enu_m: np.ndarray) -> Setpoint:
    return Setpoint(TYPE_MASK_POSITION, pos_enu_m=np.asarray(pos_enu_m, np.float64))


def fence_stop(control: Setpoint, vel_enu_m_s: np.ndarray, axes: np.ndarray, dt_s: float) -> Setpoint:
    """The fence brake's setpoint: VelAccel (0x0C07) with zero velocity and acceleration on the braked
    `axes` — per axis the zero-velocity hold whose stopping distances the brake uses — and on the others
    the control setpoint's velocity and acceleration (where it has no velocity, as in accel mode, the
    measured one carried on by its acceleration over the control period `dt_s`). Where a
    horizontal axis brakes, the other horizontal axis's acceleration is clipped to
    LATERAL_ACCEL_WHILE_BRAKING: ArduCopter limits the horizontal acceleration as a vector, so a full
    command there would take most of the brake's share (a greedy policy at ±3 m/s² sideways reached the
    wall through the brake), while none at all stops the sliding along a wall that the policy flies
    (3 points of success over 20 hard scenes, README)."""
    acc = np.zeros(3) if control.accel_enu_m_s2 is None else np.array(control.accel_enu_m_s2, np.float64)
    vel = np.array(np.asarray(vel_enu_m_s, np.float64) + acc * dt_s if control.vel_enu_m_s is None
                   else control.vel_enu_m_s, np.float64)
    axes = np.asarray(axes, bool)
    if axes[:2].any():
        acc[:2] = np.clip(acc[:2], -LATERAL_ACCEL_WHILE_BRAKING, LATERAL_ACCEL_WHILE_BRAKING)
    vel[axes], acc[axes] = 0.0, 0.0
    return Setpoint(TYPE_MASK_VEL_ACCEL, vel_enu_m_s=vel, accel_enu_m_s2=acc)


class SetpointBuilder:
    """The control setpoints of N vehicles in one mode (module docstring), one call per control step."""

    def __init__(self, mode: str, world: WorldConfig, num_vehicles: int, reference: ReferenceConfig,
                 speed_limit_m_s: float):
        if mode not in MODE_TYPE_MASKS:
            raise ValueError(f"setpoint mode must be one of {list(MODE_TYPE_MASKS)}, got {mode!r}")
        self.mode, self.world = mode, world
        t = world.time
        self.reference = ReferenceIntegrator((num_vehicles,), t.physics_step_s, world.uav.drag_1_s, t.substeps,
                                             reference)
        self.speed_limit_m_s = speed_limit_m_s

    def anchor(self, i: int, pos_enu_m: np.ndarray, vel_enu_m_s: np.ndarray) -> None:
        """Restart vehicle i's reference at its measured state (a resume, a new flight)."""
        where = np.zeros(len(self.reference.valid), bool)
        where[i] = True
        self.reference.anchor(where, np.broadcast_to(pos_enu_m, self.reference.pos_m.shape),
                              np.broadcast_to(vel_enu_m_s, self.reference.vel_m_s.shape))

    def invalidate(self, i: int) -> None:
        """Vehicle i is not under the policy this step: its reference restarts when it is again."""
        self.reference.valid[i] = False

    def build(self, accel_enu_m_s2: np.ndarray, pos_enu_m: np.ndarray, vel_enu_m_s: np.ndarray,
              active: np.ndarray) -> tuple[list[Setpoint | None], np.ndarray]:
        """(N, 3) policy accelerations, measured positions and velocities; `active` (N,) the vehicles flown
        by the policy this step. Returns a Setpoint per vehicle (None where not active) and which
        vehicles' references were re-anchored this step."""
        w = self.world
        h, k, s = w.time.physics_step_s, w.uav.drag_1_s, w.time.substeps
        dt = h * s
        active = np.asarray(active, bool)
        accel = np.where(active[:, None], np.nan_to_num(accel_enu_m_s2), 0.0)
        out: list[Setpoint | None] = [None] * len(active)
        anchored = np.zeros(len(active), bool)
        if self.mode == "reference":
            ref = self.reference
            ref.valid &= active
            p_sp, v_sp, a_sp, anchored = ref.update(accel, pos_enu_m, vel_enu_m_s)
            anchored &= active
            vel = np.clip(v_sp, -self.speed_limit_m_s, self.speed_limit_m_s)
            for i in np.flatnonzero(active):
                out[i] = Setpoint(TYPE_MASK_REFERENCE, p_sp[i], vel[i], a_sp[i])
            return out, anchored
        vel_next = velocity_after(vel_enu_m_s, accel, h, k, s)
        for i in np.flatnonzero(active):
            if self.mode == "accel":
                out[i] = Setpoint(TYPE_MASK_ACCEL, accel_enu_m_s2=(vel_next[i] - vel_enu_m_s[i]) / dt)
            else:
                v = np.clip(vel_next[i], -self.speed_limit_m_s, self.speed_limit_m_s)
                out[i] = Setpoint(TYPE_MASK_VEL_ACCEL, vel_enu_m_s=v, accel_enu_m_s2=accel[i] - k * vel_next[i])
        return out, anchored
