"""How an ArduCopter in GUIDED flies the setpoints it is sent, and the reference the bridge sends (issue 13).

Two numpy-only pieces, shared by the simulated endpoint (`firmware_bridge.fleet_sim`), the environment's
`vehicle_model="arducopter"` option (`flightgnn.env`) and the bridge (`firmware_bridge.setpoints`):

**`ArduCopterResponse`** — the autopilot and its vehicle, after ArduCopter's GUIDED mode and its position
controller (AC_PosControl with the shaping of AP_Math/control), every array (..., 3) in ENU (z up):

    setpoint    SET_POSITION_TARGET_LOCAL_NED picks a sub-mode (POS, VELACCEL, ACCEL, POSVELACCEL);
                entering another sub-mode re-initialises the controller from the measured state
                (target position = position, desired velocity = velocity, desired acceleration = 0),
                which is why a velocity present at the switch is never corrected under ACCEL.
    shaping     the controller's own targets (pos_t, vel_d, acc_d) integrate as a double integrator
                (drag-free) and acc_d moves towards the command at most `jerk` m/s³:
                  ACCEL       acc_d -> a_cmd
                  VELACCEL    acc_d -> clip(sqrt_ctrl(v_cmd - vel_d; jerk/accel, jerk), accel) + a_cmd
                  POS*        vel_t = v_cmd + sqrt_ctrl(p_cmd - pos_t; jerk/accel, accel) (+ closing bias)
                              acc_d -> clip(jerk/accel·(vel_t - vel_d), accel) + a_cmd
                GUIDED integrates its command targets too (v_cmd += a_cmd·dt, p_cmd += v_cmd·dt + ...).
    loops       vel_target = vel_d + sqrt_ctrl(pos_t - pos; kp_pos, accel)
                accel_demand = acc_d + kp_vel·(vel_target - vel)
    vehicle     the demand after a dead time `delay` and a first-order lag `lag` (attitude and thrust),
                horizontally at most `accel_limit` less `accel_limit_slope`·speed (the lean limit net of
                the airframe's drag, which grows with speed): the vehicle's net acceleration. There is no drag term: the velocity loop cancels it (best-fit drag 0).

Horizontal quantities are 2-vectors limited by length (as ArduPilot's _xy functions), vertical ones
scalars with their own gains. `ARDUCOPTER_FIT` holds the parameters fitted to the SITL traces in
`../shared/sitl/` by `tools/fit_arducopter.py` (all segments together); the README gives the per-trace error.
Parameters may be arrays broadcastable to the state's leading shape (the fit evaluates many sets at once).

**`ReferenceIntegrator`** — the trajectory the policy was trained on: the point mass of DESIGN §3
(`dynamics.control_step`, drag k) integrated one control step ahead at a time under the policy's
commanded acceleration, re-anchored to the measured state when the two drift apart by more than a bound.
Each step's setpoint is the reference at the step's start (position, velocity) with its net acceleration
a − k·v, which GUIDED carries on over the step: a perfect autopilot then flies the trained model (to
O(k·a·Δt²) ~ 1 mm per step). This is what the bridge's `reference` mode streams.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from flightgnn.dynamics import control_step

VEHICLE_MODELS = ("ideal", "arducopter")


def vehicle_options_problem(vehicle_model: str, vehicle_spread: float, backend: str = "mujoco") -> str | None:
    """What is wrong with an environment's vehicle options (None: nothing); shared by the env and the trainer."""
    if vehicle_model not in VEHICLE_MODELS:
        return f"unknown vehicle_model {vehicle_model!r}: expected one of {list(VEHICLE_MODELS)}"
    if vehicle_model != "ideal" and backend != "mujoco":
        return f"vehicle_model={vehicle_model!r} needs the mujoco backend, got {backend!r}"
    if vehicle_spread < 0 or (vehicle_spread > 0 and vehicle_model == "ideal"):
        return (f"vehicle_spread must be >= 0 and needs a vehicle_model other than 'ideal', got "
                f"{vehicle_spread!r} with {vehicle_model!r}")
    return None

# GUIDED sub-modes (ArduCopter ModeGuided::SubMode, the ones a SET_POSITION_TARGET_LOCAL_NED selects)
NONE, POS, VELACCEL, ACCEL, POSVELACCEL = range(5)
SUBMODE_NAMES = ("none", "pos", "velaccel", "accel", "posvelaccel")

_G = 9.80665
_XY, _Z = slice(0, 2), slice(2, 3)


@dataclass(frozen=True)
class ArduCopterParams:
    """The response model's parameters (SI units). Defaults: ArduCopter's defaults, before any fit."""

    jerk_xy_m_s3: float = 5.0  # PSC_JERK_XY
    accel_xy_m_s2: float = 2.5  # WPNAV_ACCEL: the shaping's acceleration limit in GUIDED
    kp_pos_xy_1_s: float = 1.0  # PSC_POSXY_P
    kp_vel_xy_1_s: float = 2.0  # PSC_VELXY_P
    lag_xy_s: float = 0.15  # attitude + thrust response (ATC_INPUT_TC)
    delay_xy_s: float = 0.05
    accel_limit_xy_m_s2: float = 4.0  # largest net horizontal acceleration at rest (lean limit net of drag) ...
    accel_limit_slope_1_s: float = 0.2  # ... less this much per m/s of horizontal speed (airframe drag)
    jerk_z_m_s3: float = 5.0  # PSC_JERK_Z
    accel_z_m_s2: float = 2.5  # WPNAV_ACCEL_Z
    kp_pos_z_1_s: float = 1.0  # PSC_POSZ_P
    kp_vel_z_1_s: float = 5.0  # PSC_VELZ_P
    lag_z_s: float = 0.1
    delay_z_s: float = 0.05
    speed_xy_m_s: float = 10.0  # WPNAV_SPEED (position corrections only)
    speed_up_m_s: float = 2.5  # WPNAV_SPEED_UP
    speed_down_m_s: float = 1.5  # WPNAV_SPEED_DN

    FIELDS_FITTED = ("jerk_xy_m_s3", "accel_xy_m_s2", "kp_pos_xy_1_s", "kp_vel_xy_1_s", "lag_xy_s", "delay_xy_s",
                     "accel_limit_xy_m_s2", "accel_limit_slope_1_s", "jerk_z_m_s3", "accel_z_m_s2", "kp_pos_z_1_s", "kp_vel_z_1_s", "lag_z_s",
                     "delay_z_s")

    def replace(self, **changes) -> "ArduCopterParams":
        return dataclasses.replace(self, **changes)

    def as_dict(self) -> dict[str, float]:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}


# Fitted by `python tools/fit_arducopter.py` to every segment of the SITL system-identification traces
# (velocity and position of its 23 segments together, weakly pulled towards the defaults; per-trace errors
# in the README and results/arducopter_fit.json).
ARDUCOPTER_FIT = ArduCopterParams(
    jerk_xy_m_s3=4.6497, accel_xy_m_s2=2.4336, kp_pos_xy_1_s=0.5464, kp_vel_xy_1_s=2.6798, lag_xy_s=0.2623,
    delay_xy_s=0.0001, accel_limit_xy_m_s2=4.2421, accel_limit_slope_1_s=0.157, jerk_z_m_s3=3.7122,
    accel_z_m_s2=2.1341, kp_pos_z_1_s=0.2082, kp_vel_z_1_s=1.4918, lag_z_s=0.2432, delay_z_s=0.0001)


# ----------------------------------------------------------------------------------------------- shaping


def _norm(x: np.ndarray) -> np.ndarray:
    """(..., d) -> (..., 1) Euclidean length over the last axis (|x| for d = 1)."""
    return np.sqrt(np.sum(x * x, axis=-1, keepdims=True))


def limit_length(x: np.ndarray, limit) -> np.ndarray:
    """(..., d) vectors scaled down to length <= limit (broadcast (..., 1))."""
    n = _norm(x)
    return np.where(n > limit, x * (limit / np.maximum(n, 1e-12)), x)


def sqrt_controller(error: np.ndarray, p, second_ord_lim, dt: float) -> np.ndarray:
    """ArduPilot's square-root controller on (..., d) error vectors, along the error's direction.

    rate = p·e for |e| <= lim/p², else sqrt(2·lim·(|e| - lim/(2p²))) (the rate that can be stopped at
    acceleration `lim`), never more than |e|/dt. p and lim > 0, broadcast against (..., 1).
    """
    e = _norm(error)
    linear = second_ord_lim / (p * p)
    rate = np.where(e > linear, np.sqrt(2.0 * second_ord_lim * np.maximum(e - 0.5 * linear, 0.0)), p * e)
    rate = np.minimum(rate, e / dt)
    return error * (rate / np.maximum(e, 1e-12))


def _position_correction(error: np.ndarray, closing_vel: np.ndarray, k_v, accel, speed, dt: float) -> np.ndarray:
    """The velocity that closes position `error` (shape_pos_vel_accel): the square-root law plus the bias
    of its rate of change at the present closing velocity, limited to `speed`."""
    e = _norm(error)
    unit = error / np.maximum(e, 1e-12)
    rate = _norm(sqrt_controller(error, k_v, accel, dt))
    closing = np.sum(closing_vel * unit, axis=-1, keepdims=True)  # > 0: the shaped velocity already closes
    linear = accel / (k_v * k_v)
    slope = np.where(e <= linear, k_v, accel / np.maximum(rate, 1e-9))
    bias = np.where(rate * closing > 0.0, -slope * closing, 0.0)
    rate = np.clip(rate + bias / k_v, -speed, speed)
    return np.where(e > 1e-9, unit * rate, 0.0)


def _shape_accel(target: np.ndarray, accel: np.ndarray, jerk, dt: float) -> np.ndarray:
    """accel moved towards target by at most jerk·dt (as a vector)."""
    return accel + limit_length(target - accel, jerk * dt)


# ----------------------------------------------------------------------------------------------- the model


class ArduCopterResponse:
    """GUIDED + AC_PosControl + the vehicle's response, for vehicles of leading shape `shape` (module doc).

    `command(...)` delivers a setpoint, `step(pos, vel)` advances the autopilot by `dt` and returns the
    vehicle's net acceleration (..., 3) for the next `dt`, which the caller integrates drag-free.
    """

    def __init__(self, shape: tuple[int, ...], dt: float, params: ArduCopterParams = ARDUCOPTER_FIT,
                 max_delay_s: float = 0.5):
        self.shape, self.dt = tuple(shape), float(dt)
        self.params = params
        self._p = {k: np.asarray(v, np.float64)[..., None] if np.ndim(v) else float(v)
                   for k, v in params.as_dict().items()}
        full = self.shape + (3,)
        self.submode = np.zeros(self.shape, np.int64)
        self.cmd_p, self.cmd_v, self.cmd_a = np.zeros(full), np.zeros(full), np.zeros(full)
        self.pos_t, self.vel_d, self.acc_d = np.zeros(full), np.zeros(full), np.zeros(full)
        self.accel = np.zeros(full)  # the vehicle's net acceleration now
        self._lagged = np.zeros(full)
        self._buf_len = int(np.ceil(max_delay_s / self.dt)) + 2
        self._buf = np.zeros((self._buf_len,) + full)
        self._head = 0
        self._delay_steps = self._per_axis("delay_xy_s", "delay_z_s") / self.dt
        if np.any(self._delay_steps > self._buf_len - 2):
            raise ValueError(f"delay exceeds max_delay_s = {max_delay_s}")

    def scale_params(self, where: np.ndarray, factors: dict[str, np.ndarray]) -> None:
        """Vehicles `where` (bool, `shape`) get parameter k = `params`.k * factors[k] (arrays of `shape`)."""
        w = np.asarray(where, bool)
        for k, f in factors.items():
            if np.ndim(self._p[k]) == 0:
                self._p[k] = np.full(self.shape + (1,), float(self._p[k]))
            self._p[k][w, 0] = np.asarray(getattr(self.params, k), np.float64) * np.asarray(f)[w]
        self._delay_steps = self._per_axis("delay_xy_s", "delay_z_s") / self.dt

    # ------------------------------------------------------------------ inputs
    def _per_axis(self, xy: str, z: str) -> np.ndarray:
        """A (..., 3) array of a horizontal and a vertical parameter."""
        a, b = np.asarray(self._p[xy], np.float64), np.asarray(self._p[z], np.float64)
        return np.concatenate(np.broadcast_arrays(a, a, b), axis=-1) if a.ndim or b.ndim else np.array([a, a, b])

    def reset(self, where: np.ndarray, pos: np.ndarray, vel: np.ndarray) -> None:
        """Vehicles `where` (bool, `shape`) hover-hold at `pos` with velocity `vel`, no history."""
        w = np.asarray(where, bool)
        self.submode[w] = POS
        for arr in (self.cmd_v, self.cmd_a, self.acc_d, self.accel, self._lagged):
            arr[w] = 0.0
        self._buf[:, w] = 0.0
        self.cmd_p[w] = pos[w]
        self.pos_t[w] = pos[w]
        self.vel_d[w] = vel[w]

    def command(self, where: np.ndarray, submode: int, pos: np.ndarray, vel: np.ndarray,
                p_cmd: np.ndarray | None = None, v_cmd: np.ndarray | None = None,
                a_cmd: np.ndarray | None = None) -> None:
        """A setpoint for vehicles `where` (bool, `shape`): `submode` with the given targets (ENU; None: 0).

        pos, vel: the measured state (`shape` + (3,)), used where the sub-mode changes (re-initialisation).
        """
        w = np.asarray(where, bool) & np.ones(self.shape, bool)
        if not w.any():
            return
        init = w & (self.submode != submode)
        if init.any():  # ArduPilot zeroes the desired acceleration (a measured one is too noisy)
            self.pos_t[init], self.vel_d[init] = pos[init], vel[init]
            self.acc_d[init] = 0.0
        self.submode[w] = submode
        zero = np.zeros(self.shape + (3,))
        self.cmd_p[w] = (zero if p_cmd is None else np.broadcast_to(p_cmd, zero.shape))[w]
        self.cmd_v[w] = (zero if v_cmd is None else np.broadcast_to(v_cmd, zero.shape))[w]
        self.cmd_a[w] = (zero if a_cmd is None else np.broadcast_to(a_cmd, zero.shape))[w]

    # ------------------------------------------------------------------ dynamics
    def step(self, pos: np.ndarray, vel: np.ndarray) -> np.ndarray:
        """Advance by dt from the measured pos, vel (`shape` + (3,)); the net acceleration for the next dt."""
        dt, p = self.dt, self._p
        self._speed_xy = _norm(vel[..., _XY])
        # the shaped targets move as a double integrator
        self.pos_t += self.vel_d * dt + 0.5 * self.acc_d * dt * dt
        self.vel_d += self.acc_d * dt
        for sl, jerk, accel, speed in ((_XY, p["jerk_xy_m_s3"], p["accel_xy_m_s2"], p["speed_xy_m_s"]),
                                       (_Z, p["jerk_z_m_s3"], p["accel_z_m_s2"], None)):
            self.acc_d[..., sl] = self._shaped_accel(sl, jerk, accel, speed)
        self._advance_commands()
        demand = self._loops(pos, vel)
        return self._vehicle(demand)

    def _shaped_accel(self, sl: slice, jerk, accel, speed) -> np.ndarray:
        dt, mode = self.dt, self.submode[..., None]
        k_v = jerk / accel
        vel_d, acc_d = self.vel_d[..., sl], self.acc_d[..., sl]
        cmd_v, cmd_a = self.cmd_v[..., sl], self.cmd_a[..., sl]
        # VELACCEL: velocity error closed by the square-root law (acceleration-limited)
        target_v = limit_length(sqrt_controller(cmd_v - vel_d, k_v, jerk, dt), accel) + cmd_a
        # POS, POSVELACCEL: position error -> velocity -> acceleration
        if speed is None:  # vertical: climb and descent limits of the correction
            speed_lim = np.where(self.cmd_p[..., sl] > self.pos_t[..., sl], self._p["speed_up_m_s"],
                                 self._p["speed_down_m_s"])
        else:
            speed_lim = speed
        corr = _position_correction(self.cmd_p[..., sl] - self.pos_t[..., sl], vel_d - cmd_v, k_v, accel,
                                    speed_lim, dt)
        target_p = limit_length(k_v * (cmd_v + corr - vel_d), accel) + cmd_a
        target = np.where(mode == ACCEL, cmd_a, np.where(mode == VELACCEL, target_v, target_p))
        target = np.where(mode == NONE, 0.0, target)
        return _shape_accel(target, acc_d, jerk, dt)

    def _advance_commands(self) -> None:
        """GUIDED moves its velocity and position targets on with the commanded acceleration."""
        dt, mode = self.dt, self.submode[..., None]
        moving = (mode == VELACCEL) | (mode == POSVELACCEL)
        self.cmd_p = np.where(mode == POSVELACCEL, self.cmd_p + self.cmd_v * dt + 0.5 * self.cmd_a * dt * dt,
                              self.cmd_p)
        self.cmd_v = np.where(moving, self.cmd_v + self.cmd_a * dt, self.cmd_v)

    def _loops(self, pos: np.ndarray, vel: np.ndarray) -> np.ndarray:
        """Position P (square-root, acceleration-limited) and velocity P loops: the acceleration demand."""
        p, dt = self._p, self.dt
        demand = np.empty(self.shape + (3,))
        for sl, kp, kv, accel in ((_XY, p["kp_pos_xy_1_s"], p["kp_vel_xy_1_s"], p["accel_xy_m_s2"]),
                                  (_Z, p["kp_pos_z_1_s"], p["kp_vel_z_1_s"], p["accel_z_m_s2"])):
            vel_target = self.vel_d[..., sl] + sqrt_controller(self.pos_t[..., sl] - pos[..., sl], kp, accel, dt)
            demand[..., sl] = self.acc_d[..., sl] + kv * (vel_target - vel[..., sl])
        return np.where((self.submode == NONE)[..., None], 0.0, demand)

    def _vehicle(self, demand: np.ndarray) -> np.ndarray:
        """Dead time, first-order lag and the horizontal acceleration limit: the net acceleration."""
        self._head = (self._head + 1) % self._buf_len
        self._buf[self._head] = demand
        n = np.floor(self._delay_steps).astype(np.int64)
        f = self._delay_steps - n
        n = np.broadcast_to(n, demand.shape)
        f = np.broadcast_to(f, demand.shape)
        idx0 = (self._head - n) % self._buf_len
        idx1 = (self._head - n - 1) % self._buf_len
        delayed = (1.0 - f) * np.take_along_axis(self._buf, idx0[None], 0)[0] + \
            f * np.take_along_axis(self._buf, idx1[None], 0)[0]
        lag = self._per_axis("lag_xy_s", "lag_z_s")
        self._lagged = self._lagged + (1.0 - np.exp(-self.dt / np.maximum(lag, 1e-6))) * (delayed - self._lagged)
        out = self._lagged.copy()
        limit = np.maximum(self._p["accel_limit_xy_m_s2"] - self._p["accel_limit_slope_1_s"] * self._speed_xy, 0.5)
        out[..., _XY] = limit_length(out[..., _XY], limit)
        self.accel = out
        return out


# ----------------------------------------------------------------------------------------------- reference


@dataclass(frozen=True)
class ReferenceConfig:
    """Re-anchoring bounds of the reference: beyond either, the reference restarts at the measured state."""

    max_position_error_m: float = 0.5
    max_velocity_error_m_s: float = 1.0


class ReferenceIntegrator:
    """The policy's point-mass model (DESIGN §3) run as a reference trajectory, per vehicle (module doc).

    state: pos_m, vel_m_s of leading shape `shape` (+ (3,)), the reference at the next step's start.
    """

    def __init__(self, shape: tuple[int, ...], h_s: float, drag_1_s: float, substeps: int,
                 config: ReferenceConfig = ReferenceConfig()):
        self.h_s, self.drag_1_s, self.substeps, self.config = h_s, drag_1_s, substeps, config
        self.pos_m = np.zeros(tuple(shape) + (3,))
        self.vel_m_s = np.zeros(tuple(shape) + (3,))
        self.valid = np.zeros(tuple(shape), bool)

    def anchor(self, where: np.ndarray, pos: np.ndarray, vel: np.ndarray) -> None:
        """Restart the reference of vehicles `where` at the measured state."""
        w = np.asarray(where, bool)
        self.pos_m[w], self.vel_m_s[w] = pos[w], vel[w]
        self.valid[w] = True

    def drifted(self, pos: np.ndarray, vel: np.ndarray) -> np.ndarray:
        c = self.config
        return ~self.valid | (_norm(self.pos_m - pos)[..., 0] > c.max_position_error_m) | \
            (_norm(self.vel_m_s - vel)[..., 0] > c.max_velocity_error_m_s)

    def update(self, accel_m_s2: np.ndarray, pos: np.ndarray, vel: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """One control step under `accel_m_s2` [m/s²]: re-anchor where (pos, vel) drifted, take the
        setpoint — the reference now (position, velocity) and its net acceleration a − k·v, which the
        autopilot carries on over the step — then integrate the reference to the step's end.
        Returns (p_sp, v_sp, a_sp, re-anchored mask)."""
        drifted = self.drifted(pos, vel)
        self.anchor(drifted, pos, vel)
        p_sp, v_sp = self.pos_m.copy(), self.vel_m_s.copy()
        a_sp = accel_m_s2 - self.drag_1_s * v_sp
        self.pos_m, self.vel_m_s = control_step(self.pos_m, self.vel_m_s, accel_m_s2, self.h_s, self.drag_1_s,
                                                self.substeps)
        return p_sp, v_sp, a_sp, drifted


# ----------------------------------------------------------------------------------------------- in the env


class ArduCopterActuation:
    """The policy's accelerations as ArduCopter would fly them, for a physics engine with DESIGN §3's drag.

    Per control step: the reference (`ReferenceIntegrator`, re-anchored like the bridge's) takes the
    policy's acceleration, its setpoint goes to `ArduCopterResponse` as POSVELACCEL (the bridge's
    `reference` mode), the response runs `substeps` physics steps from the measured state (drag-free, as
    the vehicle it models), and the result becomes the one constant thrust acceleration per control step
    that brings a body with drag k to the response's velocity at the step's end (within the step the
    positions differ by O(h²·jerk), ~1e-4 m). Shapes (B, N, 3), ENU.
    """

    def __init__(self, shape: tuple[int, int], h_s: float, drag_1_s: float, substeps: int,
                 params: ArduCopterParams = ARDUCOPTER_FIT, reference: ReferenceConfig = ReferenceConfig()):
        self.h_s, self.drag_1_s, self.substeps = h_s, drag_1_s, substeps
        self.response = ArduCopterResponse(shape, h_s, params)
        self.reference = ReferenceIntegrator(shape, h_s, drag_1_s, substeps, reference)
        c = 1.0 / (1.0 + h_s * drag_1_s)
        self._decay = c ** substeps
        self._gain = h_s * c * (1.0 - self._decay) / (1.0 - c) if drag_1_s > 0 else h_s * substeps

    def reset(self, where: np.ndarray, pos_m: np.ndarray, vel_m_s: np.ndarray) -> None:
        """Vehicles `where` (B, N) start hovering at pos_m: position hold, reference anchored there."""
        self.response.reset(where, pos_m, vel_m_s)
        self.reference.anchor(where, pos_m, vel_m_s)

    def randomise(self, where: np.ndarray, rng: np.random.Generator, spread: float) -> None:
        """Redraw the response of vehicles `where` (B, N) around the fit: every fitted gain, limit and lag
        (not the delays, fitted at ~0) times its own factor, log-uniform in [1 / (1 + spread), 1 + spread]."""
        names = [k for k in ArduCopterParams.FIELDS_FITTED if not k.startswith("delay")]
        span = np.log1p(spread)
        factors = {k: np.exp(rng.uniform(-span, span, self.response.shape)) for k in names}
        self.response.scale_params(where, factors)

    def thrust(self, accel_m_s2: np.ndarray, pos_m: np.ndarray, vel_m_s: np.ndarray) -> np.ndarray:
        """(B, N, 3) policy accelerations -> the thrust accelerations [m/s²] to apply for one control step."""
        ref = self.reference
        p_sp, v_sp, a_sp, _ = ref.update(accel_m_s2, pos_m, vel_m_s)
        self.response.command(np.ones(ref.valid.shape, bool), POSVELACCEL, pos_m, vel_m_s, p_sp, v_sp, a_sp)
        pos, vel = np.array(pos_m, np.float64), np.array(vel_m_s, np.float64)
        for _ in range(self.substeps):
            a = self.response.step(pos, vel)
            vel = vel + self.h_s * a
            pos = pos + self.h_s * vel
        return (vel - self._decay * vel_m_s) / self._gain
