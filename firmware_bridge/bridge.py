"""The MAVLink bridge daemon: ONNX policy -> SET_POSITION_TARGET_LOCAL_NED for a fleet (DESIGN §8).

A flight, per vehicle, as a checklist (`Phase`):

    connect        wait for the autopilot's HEARTBEAT (its component id is where commands go)
    telemetry      MAV_CMD_SET_MESSAGE_INTERVAL: LOCAL_POSITION_NED at the control rate
    position       wait for the first LOCAL_POSITION_NED (ArduCopter SITL: ~42 s after boot; GUIDED and
                   arming are refused before the EKF has an origin)
    prestream      PX4 only: stream setpoints before asking for OFFBOARD
    mode           GUIDED (ArduPilot, custom mode 4) or OFFBOARD (PX4) by MAV_CMD_DO_SET_MODE
    arm, takeoff   when configured: MAV_CMD_COMPONENT_ARM_DISARM, MAV_CMD_NAV_TAKEOFF (PX4: a position
                   setpoint), then wait until the takeoff altitude is reached
    ready          the fleet starts together once every vehicle is ready

then the control loop. Each step converts every vehicle's latest LOCAL_POSITION_NED to the simulation ENU
frame (`frames`), builds the graph observation of the whole fleet against the scene with the one
observation builder (`flightgnn.observation.build_observation`), runs the ONNX policy once for all
vehicles, and sends each vehicle SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_LOCAL_NED in its setpoint mode
(`setpoints`: the model's reference trajectory as position + velocity + acceleration, 0x0C00, the ArduPilot
default; or its net acceleration, 0x0C3F; or velocity + acceleration, 0x0C07). The policy's recurrent state
(if it has one: `policy.reset_vehicles(vehicles)`) is zeroed for all vehicles when control starts and for a vehicle
whenever it begins a new flight (it is back in the control mode, armed, after having been out of it).
The loop runs at the control rate, phase-locked to the telemetry: a step fires as soon
as every streaming vehicle has a new sample (at most one control period after the last step, never much
earlier), so a setpoint leaves within milliseconds of the telemetry it answers.

Safety, per vehicle and per step (`safety`): accelerations are clamped to a_max per axis; a non-finite
policy output, a policy that raises, telemetry older than `stale_telemetry_s`, a heartbeat older than
`heartbeat_timeout_s` or a speed past the clamp (terminal speed + margin, `overspeed`) give a hold setpoint
(zero velocity, or the last position) and a logged reason; outside the geofence the vehicle is steered
back to the nearest point inside (a position target) and the policy resumes once it is inside with margin.
Where the stopping distance measured on ArduCopter would carry a vehicle through the fence, its outward
acceleration becomes braking. A hold that makes no progress (the vehicle does not slow down, a recovery
does not come closer) for `hold_escalate_s` escalates to BRAKE, then to `escalate_mode` (LAND or LOITER).
Every hold, resume, brake, clamp, escalation and policy reset is a flight-log event with its reason.
SIGTERM/SIGINT send a hold to every vehicle and exit cleanly.
With signing configured every link signs and drops unsigned or wrongly signed traffic (counted).
Vehicles are served by one thread, one reader per link.
"""

from __future__ import annotations

import enum
import logging
import math
import signal
import threading
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from firmware_bridge import safety
from firmware_bridge.config import BridgeConfig, VehicleConfig
from firmware_bridge.flightlog import LOG_VERSION, FlightLogWriter
from firmware_bridge.frames import VehicleFrame
from firmware_bridge.link import LinkError, MavLink, mavlink_dialect, read_signing_key
from firmware_bridge.setpoints import (TYPE_MASK_ACCEL, TYPE_MASK_POSITION, TYPE_MASK_REFERENCE,  # noqa: F401
                                       TYPE_MASK_VEL_ACCEL, TYPE_MASK_VELOCITY, Setpoint, SetpointBuilder,
                                       fence_stop, position_hold, velocity_hold)
from firmware_bridge.timebase import ScaledClock, clock_for
from flightgnn.config import WorldConfig, load_world
from flightgnn.geometry import NUM_WALLS
from flightgnn.observation import build_observation
from flightgnn.scene import Scene, load_scene
from flightgnn.vehicle_model import ReferenceConfig

log = logging.getLogger("firmware_bridge.bridge")

ARDUPILOT_GUIDED = 4
ARDUPILOT_MODES = {"BRAKE": 17, "LOITER": 5, "LAND": 9}  # escalation targets (Copter custom_mode)
PX4_MODES = {"BRAKE": (4, 3), "LOITER": (4, 3), "LAND": (4, 6)}  # (main, sub): AUTO.LOITER, AUTO.LAND
PX4_OFFBOARD_MAIN = 6
_MSG_LOCAL_POSITION_NED = 32
_OUT_OF_ORDER_MS = 10_000  # a sample this much older than the last one means the autopilot rebooted
_ACCEL_WINDOW_MS = 100  # the vehicle's acceleration: its velocity change over at least this long ...
_ACCEL_STALE_MS = 500  # ... from a sample no older than this (else it is taken as 0)


class BridgeError(RuntimeError):
    """The bridge cannot start or had to give up (setup timeout, link error); the message says why."""


class Phase(enum.Enum):
    CONNECT = "connect"
    TELEMETRY = "telemetry"
    POSITION = "position"
    PRESTREAM = "prestream"
    MODE = "mode"
    ARM = "arm"
    TAKEOFF = "takeoff"
    CLIMB = "climb"
    READY = "ready"
    ACTIVE = "active"


@dataclass
class _Pending:
    command: int
    params: tuple[float, ...]
    sent_s: float
    attempts: int = 1
    timeouts: int = 0  # attempts that got no COMMAND_ACK
    retry_at_s: float | None = None  # after a rejection: try again at this time


@dataclass
class VehicleState:
    """What the bridge knows of one vehicle (simulation ENU frame)."""

    cfg: VehicleConfig
    link: MavLink
    frame: VehicleFrame
    phase: Phase = Phase.CONNECT
    phase_since_s: float = 0.0
    compid: int | None = None
    custom_mode: int | None = None
    armed: bool = False
    last_heartbeat_s: float = -math.inf
    pos_enu_m: np.ndarray | None = None
    vel_enu_m_s: np.ndarray = field(default_factory=lambda: np.zeros(3))
    pos_ned_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    time_boot_ms: int = -1
    sample_rx_s: float = -math.inf  # vehicle clock
    sample_rx_wall: float = 0.0  # time.perf_counter() at reception
    fresh: bool = False  # a sample arrived since the last control step
    pending: _Pending | None = None
    hold_reason: str | None = None
    hold_since_s: float = 0.0
    prestream_since_s: float | None = None
    takeoff_sent: bool = False
    settle_since_s: float | None = None  # first reached the takeoff altitude band
    last_statustext: str = ""
    in_control: bool = False  # in the control mode (and armed, when arming is ours) at the last step
    brake_axes: np.ndarray = field(default_factory=lambda: np.zeros(3, bool))  # the fence brake's at the last step
    accel_enu_m_s2: np.ndarray = field(default_factory=lambda: np.zeros(3))  # from the telemetry's velocities
    velocity_history: deque = field(default_factory=deque)  # (time_boot_ms, ENU velocity) of the last samples
    watch: safety.HoldWatch | None = None
    escalated_to: str | None = None
    escalation_sent_s: float = -math.inf
    counters: dict[str, int] = field(default_factory=lambda: {
        "foreign": 0, "out_of_order": 0, "invalid_sample": 0, "skipped_samples": 0, "setpoints": 0, "holds": 0,
        "fence_brakes": 0, "escalations": 0, "flights": 0})

    @property
    def braking(self) -> bool:
        return bool(self.brake_axes.any())


@dataclass
class BridgeReport:
    """What a run did, returned by `Bridge.run` and written as the flight log's summary."""

    exit_reason: str
    steps: int
    hold_steps: dict[str, int]
    latency_ms: dict[str, float]
    missed_deadlines: int
    overruns: int
    policy_errors: int
    link_stats: dict[str, dict]
    vehicles: dict[str, dict]
    flight_log: str | None


class Bridge:
    """The daemon. `run()` blocks until max_steps, `stop()`, or SIGTERM/SIGINT (with signal handlers).

    clock: the vehicle time to run on (default: a ScaledClock at config.time_scale); an endpoint in the same
    process may share a `timebase.PacedClock` with it.
    """

    def __init__(self, config: BridgeConfig, *, policy=None, world: WorldConfig | None = None,
                 clock: ScaledClock | None = None):
        self.config = config
        self.world = world or load_world(config.world)
        self._m = mavlink_dialect()
        self.clock = clock_for(config.time_scale, clock)
        self.scene: Scene = load_scene(config.scene)
        if policy is None:
            from firmware_bridge.policy_runtime import OnnxPolicy

            policy = OnnxPolicy(config.policy, self.world)
        self.policy = policy
        self._check_rate()
        self.obstacle_center, self.obstacle_half = self.scene.obstacles(self.world)
        self.obstacle_is_wall = np.r_[np.zeros(self.scene.num_boxes, bool), np.ones(NUM_WALLS, bool)]
        self.targets = np.array([v.target_enu_m for v in config.vehicles], np.float64)
        r = self.world.uav.radius_m
        self.fence_lo = self.scene.arena_low_m + r + config.geofence_margin_m
        self.fence_hi = self.scene.arena_high_m - r - config.geofence_margin_m
        c = config
        self.safety = safety.SafetyConfig(
            stop_delay_s=c.fence_stop_delay_s, stop_decel_m_s2=c.fence_stop_decel_m_s2,
            stop_lag_s=c.fence_stop_lag_s, brake_margin_m=c.fence_brake_margin_m,
            brake_release_m_s=c.fence_brake_release_m_s, stop_delay_z_s=c.fence_stop_delay_z_s,
            stop_decel_z_m_s2=c.fence_stop_decel_z_m_s2, stop_lag_z_s=c.fence_stop_lag_z_s,
            recover_margin_m=c.fence_recover_margin_m, resume_margin_m=c.fence_resume_margin_m,
            speed_margin_m_s=c.speed_margin_m_s, escalate_after_s=c.hold_escalate_s, slow_m_s=c.hold_slow_m_s,
            final_mode=c.escalate_mode)
        self.speed_limit_m_s = self.world.uav.accel_max_m_s2 / self.world.uav.drag_1_s + c.speed_margin_m_s
        self.setpoints = SetpointBuilder(c.setpoint_mode, self.world, len(c.vehicles),
                                         ReferenceConfig(c.reference_max_position_error_m,
                                                         c.reference_max_velocity_error_m_s),
                                         self.speed_limit_m_s)
        key = read_signing_key(config.signing.key_file) if config.signing else None
        self.vehicles: list[VehicleState] = []
        try:
            for vc in config.vehicles:
                link = MavLink(vc.connection, source_system=vc.source_system, source_component=config.source_component,
                               signing_key=key, link_id=config.signing.link_id if config.signing else 0, name=vc.name)
                self.vehicles.append(VehicleState(vc, link, VehicleFrame(vc.origin_enu_m),
                                                  watch=safety.HoldWatch(self.safety)))
        except LinkError:
            self._close_links()
            raise
        self._stop_event = threading.Event()
        self._stop_reason: str | None = None
        self._flight_log = FlightLogWriter(config.flight_log) if config.flight_log else None
        self._latencies_ms: list[float] = []
        self._hold_steps: dict[str, int] = {}
        self.steps = 0
        self.missed_deadlines = 0
        self.overruns = 0
        self.policy_errors = 0
        self._last_step_s: float | None = None
        self._next_heartbeat_s = 0.0
        self._next_status_s = 0.0
        self._active_since_s: float | None = None

    def _check_rate(self) -> None:
        period = self.world.time.control_period_s
        meta = getattr(self.policy, "metadata", {}) or {}
        policy_period = float(meta.get("flightgnn.control_period_s", period))
        if abs(self.config.control_period_s - policy_period) > 1e-6:
            raise BridgeError(f"{self.config.source}: bridge.rate_hz = {self.config.rate_hz} does not match the "
                              f"policy's control period {policy_period} s ({1 / policy_period:g} Hz)")

    # ------------------------------------------------------------------ public
    def stop(self, reason: str = "stop requested") -> None:
        """Ask `run()` to hold every vehicle and return (thread-safe)."""
        if self._stop_reason is None:
            self._stop_reason = reason
        self._stop_event.set()

    def run(self, install_signal_handlers: bool = False) -> BridgeReport:
        """Fly until max_steps, stop() or a signal; always ends with a hold to every vehicle.

        Raises BridgeError when setup fails (after holding, logging and closing everything).
        """
        previous = self._install_signals() if install_signal_handlers else {}
        error: BridgeError | None = None
        try:
            self._write_header()
            self._emit("start", vehicles=len(self.vehicles), policy=str(self.config.policy),
                       algorithm=getattr(self.policy, "algorithm", "?"))
            exit_reason = self._loop()
        except BridgeError as e:
            error, exit_reason = e, f"error: {e}"
            self._emit("error", error=str(e), level=logging.ERROR)
        finally:
            self._shutdown()
            for sig, handler in previous.items():
                signal.signal(sig, handler)
        report = self._report(exit_reason)
        if self._flight_log is not None:
            self._flight_log.write("summary", **report.__dict__)
            self._flight_log.close()
        self._close_links()
        if error is not None:
            raise error
        return report

    def _install_signals(self) -> dict:
        def handler(signum, _frame):
            self.stop(signal.Signals(signum).name)

        previous = {}
        for sig in (signal.SIGTERM, signal.SIGINT):
            previous[sig] = signal.signal(sig, handler)
        return previous

    # ------------------------------------------------------------------ main loop
    def _loop(self) -> str:
        setup_deadline = self.clock.now() + self.config.setup_timeout_s
        with self.clock.loop([v.link for v in self.vehicles]) as loop:
            while not self._stop_event.is_set():
                now = self.clock.now()
                self.poll_links(now)
                self._housekeeping(now)
                if self._active_since_s is None:
                    self._setup(now)
                    if all(v.phase is Phase.READY for v in self.vehicles):
                        self._activate(now)
                    elif now > setup_deadline:
                        raise BridgeError("setup timed out after {:.0f} s: {}".format(
                            self.config.setup_timeout_s, ", ".join(
                                f"{v.cfg.name} in {v.phase.value}"
                                f"{' (' + v.last_statustext + ')' if v.last_statustext else ''}"
                                for v in self.vehicles if v.phase is not Phase.READY)))
                elif self._step_due(now):
                    self._control_step(now)
                    if self.config.max_steps and self.steps >= self.config.max_steps:
                        return f"max_steps ({self.config.max_steps}) reached"
                loop.wait(self._next_wakeup(now))
        return self._stop_reason or "stopped"

    def _next_wakeup(self, now: float) -> float:
        """The next time the loop must run even without traffic (vehicle seconds)."""
        t = min(self._next_heartbeat_s, self._next_status_s)
        if self._active_since_s is None:
            return min(t, now + 0.05)  # setup: poll commands and phases
        period = self.config.control_period_s
        if all(v.fresh for v in self._streaming(now)):
            return min(t, self._last_step_s + 0.8 * period)  # samples in early: step at the earliest slot
        return min(t, self._last_step_s + 1.25 * period)

    def _housekeeping(self, now: float) -> None:
        if now >= self._next_heartbeat_s:
            self._next_heartbeat_s = now + 1.0
            m = self._m
            for v in self.vehicles:
                v.link.mav.heartbeat_send(m.MAV_TYPE_ONBOARD_CONTROLLER, m.MAV_AUTOPILOT_INVALID, 0, 0,
                                          m.MAV_STATE_ACTIVE)
        if now >= self._next_status_s:
            self._next_status_s = now + self.config.status_period_s
            log.info(self.status_line(now))

    def status_line(self, now: float | None = None) -> str:
        """One line: step, rate, and per vehicle phase/mode, armed, telemetry age, distance to target."""
        now = self.clock.now() if now is None else now
        parts = [f"t={now:.1f}s step={self.steps}"]
        for v, target in zip(self.vehicles, self.targets):
            age = now - v.sample_rx_s
            dist = float(np.linalg.norm(target - v.pos_enu_m)) if v.pos_enu_m is not None else math.nan
            state = v.phase.value if v.phase is not Phase.ACTIVE else self._mode_name(v)
            if v.hold_reason:
                state += f" HOLD({v.hold_reason})"
            parts.append(f"{v.cfg.name}[{state} {'armed' if v.armed else 'disarmed'} age={age:.2f}s d={dist:.2f}m]")
        return " ".join(parts)

    def _mode_name(self, v: VehicleState) -> str:
        if v.custom_mode is None:
            return "?"
        if self.config.autopilot == "px4":
            return "OFFBOARD" if self._in_control_mode(v) else f"px4:{v.custom_mode:#x}"
        from firmware_bridge.endpoint import MODE_NAMES

        return MODE_NAMES.get(v.custom_mode, str(v.custom_mode))

    # ------------------------------------------------------------------ incoming
    def poll_links(self, now: float | None = None) -> None:
        """Read every link (never blocks) and update what the bridge knows of each vehicle."""
        now = self.clock.now() if now is None else now
        for v in self.vehicles:
            for message in v.link.receive():
                self._handle(v, message, now)

    def _handle(self, v: VehicleState, message, now: float) -> None:
        if message.get_srcSystem() != v.cfg.sysid:
            v.counters["foreign"] += 1
            return
        kind = message.get_type()
        if kind == "HEARTBEAT":
            if message.autopilot == self._m.MAV_AUTOPILOT_INVALID:
                return  # another onboard component, not the autopilot
            if v.compid is None:
                v.compid = message.get_srcComponent()
                self._emit("autopilot", vehicle=v.cfg.name, compid=v.compid, autopilot=message.autopilot,
                           type=message.type)
            if message.get_srcComponent() != v.compid:
                return
            v.last_heartbeat_s = now
            v.custom_mode = message.custom_mode
            v.armed = bool(message.base_mode & self._m.MAV_MODE_FLAG_SAFETY_ARMED)
            return
        if v.compid is not None and message.get_srcComponent() != v.compid:
            v.counters["foreign"] += 1
            return
        if kind == "LOCAL_POSITION_NED":
            self._position(v, message, now)
        elif kind == "COMMAND_ACK":
            self._ack(v, message, now)
        elif kind == "STATUSTEXT":
            v.last_statustext = message.text
            self._emit("statustext", vehicle=v.cfg.name, severity=message.severity, text=message.text)

    def _position(self, v: VehicleState, msg, now: float) -> None:
        values = (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)
        if not all(math.isfinite(x) for x in values):
            v.counters["invalid_sample"] += 1
            return
        t = int(msg.time_boot_ms)
        if t <= v.time_boot_ms and v.time_boot_ms - t < _OUT_OF_ORDER_MS:
            v.counters["out_of_order"] += 1  # a duplicate or a late packet of a delay burst
            return
        if v.fresh and self._active_since_s is not None:
            v.counters["skipped_samples"] += 1  # the previous sample was never used by a step
        v.time_boot_ms = t
        v.pos_ned_m = np.array(values[:3])
        v.pos_enu_m = v.frame.position_to_sim(v.pos_ned_m)
        v.vel_enu_m_s = v.frame.vector_to_sim(np.array(values[3:]))
        v.sample_rx_s, v.sample_rx_wall, v.fresh = now, time.perf_counter(), True
        v.accel_enu_m_s2 = _measured_accel(v.velocity_history, t, v.vel_enu_m_s)

    def _ack(self, v: VehicleState, ack, now: float) -> None:
        if ack.target_system not in (0, v.cfg.source_system) or \
                ack.target_component not in (0, self.config.source_component):
            return
        p = v.pending
        if p is None or ack.command != p.command:
            return
        m = self._m
        if ack.result == m.MAV_RESULT_ACCEPTED:
            v.pending = None
            self._command_done(v, p.command, now)
        elif p.command == m.MAV_CMD_SET_MESSAGE_INTERVAL:
            v.pending = None  # go on: the autopilot may stream LOCAL_POSITION_NED at its own rate
            self._emit("interval_rejected", vehicle=v.cfg.name, result=ack.result, level=logging.WARNING)
        elif ack.result == m.MAV_RESULT_IN_PROGRESS:
            p.sent_s = now
        else:
            names = {m.MAV_RESULT_TEMPORARILY_REJECTED: "temporarily rejected", m.MAV_RESULT_DENIED: "denied",
                     m.MAV_RESULT_UNSUPPORTED: "unsupported", m.MAV_RESULT_FAILED: "failed"}
            self._emit("command_rejected", vehicle=v.cfg.name, command=p.command,
                       result=names.get(ack.result, ack.result), statustext=v.last_statustext)
            p.retry_at_s = now + 1.0

    # ------------------------------------------------------------------ setup
    def _set_phase(self, v: VehicleState, phase: Phase, now: float) -> None:
        v.phase, v.phase_since_s = phase, now
        self._emit("phase", vehicle=v.cfg.name, phase=phase.value)

    def _send_command(self, v: VehicleState, command: int, *params: float, now: float) -> None:
        params = tuple(params) + (0.0,) * (7 - len(params))
        v.pending = _Pending(command, params, now)
        v.link.mav.command_long_send(v.cfg.sysid, v.compid or 0, command, 0, *params)

    def _retry_commands(self, v: VehicleState, now: float) -> None:
        """Resend an unanswered or rejected command; a command whose effect is visible (its ACK was lost)
        is done. Only unanswered attempts count towards command_retries; rejections retry every second
        until the setup timeout (ArduPilot refuses to arm until its pre-arm checks pass, for example)."""
        p = v.pending
        if p is None:
            return
        if self._effect_visible(v, p.command):
            v.pending = None
            self._command_done(v, p.command, now)
            return
        rejected = p.retry_at_s is not None
        due = now >= p.retry_at_s if rejected else now - p.sent_s > self.config.command_timeout_s
        if not due:
            return
        if not rejected:
            p.timeouts += 1
            if p.timeouts >= self.config.command_retries:
                raise BridgeError(f"{v.cfg.name}: no COMMAND_ACK for command {p.command} after {p.timeouts} "
                                  f"attempts (is {v.cfg.connection} the autopilot, sysid {v.cfg.sysid}?)")
        confirmation = min(p.attempts, 255)
        p.attempts, p.sent_s, p.retry_at_s = p.attempts + 1, now, None
        v.link.mav.command_long_send(v.cfg.sysid, v.compid or 0, p.command, confirmation, *p.params)

    def _effect_visible(self, v: VehicleState, command: int) -> bool:
        """Whether telemetry already shows what `command` asked for (so a lost ACK needs no resend;
        a resent takeoff would be refused by ArduCopter once the vehicle has left the ground)."""
        m = self._m
        if command == m.MAV_CMD_DO_SET_MODE:
            return self._in_control_mode(v)
        if command == m.MAV_CMD_COMPONENT_ARM_DISARM:
            return v.armed
        if command == m.MAV_CMD_NAV_TAKEOFF:
            return v.pos_enu_m is not None and -v.pos_ned_m[2] > 0.3
        if command == m.MAV_CMD_SET_MESSAGE_INTERVAL:
            return v.pos_enu_m is not None
        return False

    def _setup(self, now: float) -> None:
        for v in self.vehicles:
            self._retry_commands(v, now)
            if v.pending is not None:
                continue
            self._advance(v, now)
            if self.config.autopilot == "px4" and v.phase in (Phase.PRESTREAM, Phase.MODE, Phase.ARM, Phase.TAKEOFF,
                                                               Phase.CLIMB, Phase.READY):
                self._px4_setup_setpoint(v, now)

    def _advance(self, v: VehicleState, now: float) -> None:
        m, cfg = self._m, self.config
        if v.phase is Phase.CONNECT:
            if v.compid is not None:
                self._set_phase(v, Phase.TELEMETRY, now)
                self._send_command(v, m.MAV_CMD_SET_MESSAGE_INTERVAL, _MSG_LOCAL_POSITION_NED,
                                   1e6 / cfg.rate_hz, now=now)
        elif v.phase is Phase.TELEMETRY:
            self._set_phase(v, Phase.POSITION, now)
        elif v.phase is Phase.POSITION:
            if v.pos_enu_m is not None:
                self._set_phase(v, Phase.PRESTREAM if cfg.autopilot == "px4" else Phase.MODE, now)
                if cfg.autopilot != "px4":
                    self._request_mode(v, now)
            elif now - v.phase_since_s > cfg.position_wait_s:
                raise BridgeError(f"{v.cfg.name}: no LOCAL_POSITION_NED within position_wait_s = "
                                  f"{cfg.position_wait_s} s (EKF origin not set? {v.last_statustext})")
        elif v.phase is Phase.PRESTREAM:
            if now - v.phase_since_s >= cfg.px4_prestream_s:
                self._set_phase(v, Phase.MODE, now)
                self._request_mode(v, now)
        elif v.phase is Phase.MODE:
            if self._in_control_mode(v):
                self._after_mode(v, now)
        elif v.phase is Phase.ARM:
            if v.armed:
                self._after_arm(v, now)
        elif v.phase is Phase.TAKEOFF:
            self._set_phase(v, Phase.CLIMB, now)
        elif v.phase is Phase.CLIMB:
            if v.cfg.takeoff_alt_m is None:
                self._set_phase(v, Phase.READY, now)
                return
            at_altitude = abs(-v.pos_ned_m[2] - v.cfg.takeoff_alt_m) <= cfg.takeoff_tolerance_m
            if not at_altitude:
                v.settle_since_s = None
                return
            if v.settle_since_s is None:
                v.settle_since_s = now
            speed = float(np.linalg.norm(v.vel_enu_m_s))
            if speed <= cfg.takeoff_settle_speed_m_s:  # at the altitude and at rest: where the policy starts in training
                self._set_phase(v, Phase.READY, now)
            elif now - v.settle_since_s > cfg.takeoff_settle_timeout_s:  # wind, a real airframe: go on, say so
                self._emit("settle_timeout", logging.WARNING, vehicle=v.cfg.name, speed_m_s=round(speed, 3),
                           after_s=round(now - v.settle_since_s, 3))
                self._set_phase(v, Phase.READY, now)

    def _request_mode(self, v: VehicleState, now: float) -> None:
        m = self._m
        if self.config.autopilot == "px4":
            self._send_command(v, m.MAV_CMD_DO_SET_MODE, m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, PX4_OFFBOARD_MAIN, 0,
                               now=now)
        else:
            self._send_command(v, m.MAV_CMD_DO_SET_MODE, m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, ARDUPILOT_GUIDED,
                               now=now)

    def _in_control_mode(self, v: VehicleState) -> bool:
        if v.custom_mode is None:
            return False
        if self.config.autopilot == "px4":
            return (v.custom_mode >> 16) & 0xFF == PX4_OFFBOARD_MAIN
        return v.custom_mode == ARDUPILOT_GUIDED

    def _command_done(self, v: VehicleState, command: int, now: float) -> None:
        m = self._m
        if command == m.MAV_CMD_DO_SET_MODE and v.phase is Phase.MODE:
            # ACCEPTED means the mode changed; the next heartbeat confirms (or corrects) it
            v.custom_mode = PX4_OFFBOARD_MAIN << 16 if self.config.autopilot == "px4" else ARDUPILOT_GUIDED
            self._after_mode(v, now)
        elif command == m.MAV_CMD_COMPONENT_ARM_DISARM and v.phase is Phase.ARM:
            v.armed = True
            self._after_arm(v, now)

    def _after_mode(self, v: VehicleState, now: float) -> None:
        if self.config.arm and not v.armed:
            self._set_phase(v, Phase.ARM, now)
            self._send_command(v, self._m.MAV_CMD_COMPONENT_ARM_DISARM, 1, now=now)
        else:
            self._after_arm(v, now)

    def _after_arm(self, v: VehicleState, now: float) -> None:
        if self.config.takeoff and v.cfg.takeoff_alt_m is not None:
            self._set_phase(v, Phase.TAKEOFF, now)
            if self.config.autopilot != "px4":
                self._send_command(v, self._m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, v.cfg.takeoff_alt_m, now=now)
        else:
            self._set_phase(v, Phase.READY, now)

    def _px4_setup_setpoint(self, v: VehicleState, now: float) -> None:
        """PX4 leaves OFFBOARD without a stream (> 2 Hz): hold position, or climb to the takeoff altitude."""
        if v.prestream_since_s is not None and now - v.prestream_since_s < self.config.control_period_s:
            return
        v.prestream_since_s = now
        p = v.pos_ned_m.copy()
        if self.config.takeoff and v.cfg.takeoff_alt_m is not None and v.phase in (Phase.TAKEOFF, Phase.CLIMB, Phase.READY):
            p[2] = -v.cfg.takeoff_alt_m
        v.link.mav.set_position_target_local_ned_send(self._boot_ms(), v.cfg.sysid, v.compid or 0,
                                                      self._m.MAV_FRAME_LOCAL_NED, TYPE_MASK_POSITION,
                                                      *p.astype(np.float32), 0, 0, 0, 0, 0, 0, 0, 0)

    def _activate(self, now: float) -> None:
        for v in self.vehicles:
            self._set_phase(v, Phase.ACTIVE, now)
            v.fresh = False  # the first step waits for new samples
        self._active_since_s = now
        self._last_step_s = now - self.config.control_period_s
        self._emit("control_start", vehicles=len(self.vehicles))
        for v in self.vehicles:
            v.in_control = True
            v.counters["flights"] += 1
        self._reset_policy(None, "control_start")

    def _reset_policy(self, vehicles: list[int] | None, reason: str) -> None:
        """Zero the policy's recurrent state of `vehicles` (None: all), if it has one, and log it."""
        if not hasattr(self.policy, "reset_vehicles"):
            return
        self.policy.reset_vehicles(vehicles)
        names = [v.cfg.name for v in self.vehicles] if vehicles is None else [self.vehicles[i].cfg.name
                                                                            for i in vehicles]
        self._emit("policy_reset", vehicles=names, reason=reason)

    def _new_flights(self, now: float) -> None:
        """A vehicle back in the control mode (armed) after having left it begins a new flight."""
        for i, v in enumerate(self.vehicles):
            now_in = self._in_control_mode(v) and (v.armed or not self.config.arm)  # as last heard
            if now_in and not v.in_control:
                v.counters["flights"] += 1
                v.escalated_to = None
                v.watch.clear()
                self._reset_policy([i], "new_flight")
            v.in_control = now_in

    # ------------------------------------------------------------------ control
    def _streaming(self, now: float) -> list[VehicleState]:
        """Vehicles whose telemetry is flowing (a sample within 1.5 control periods): the step waits for them."""
        period = self.config.control_period_s
        return [v for v in self.vehicles if now - v.sample_rx_s < 1.5 * period]

    def _step_due(self, now: float) -> bool:
        """Phase-locked to telemetry: step once every streaming vehicle has a new sample (not earlier than
        0.8 control periods after the last step), or at the deadline of 1.25 periods with what there is."""
        period = self.config.control_period_s
        since = now - self._last_step_s
        if since >= period * 1.25:
            return True
        if since < period * 0.8:
            return False
        return all(v.fresh for v in self._streaming(now))

    def _hold_reason(self, v: VehicleState, now: float) -> str | None:
        if now - v.last_heartbeat_s > self.config.heartbeat_timeout_s:
            return "heartbeat_lost"
        if now - v.sample_rx_s > self.config.stale_telemetry_s:
            return "stale_telemetry"
        if not self._in_control_mode(v):
            return "not_in_control_mode"
        if self.config.arm and not v.armed:
            return "disarmed"
        if v.hold_reason == "geofence" and not safety.inside_by(v.pos_enu_m, self.fence_lo, self.fence_hi,
                                                                 self.safety.resume_margin_m):
            return "geofence"  # recovering: back inside with margin first
        if np.any(v.pos_enu_m < self.fence_lo) or np.any(v.pos_enu_m > self.fence_hi):
            return "geofence"
        if safety.overspeed(v.vel_enu_m_s, self.speed_limit_m_s):
            return "overspeed"
        return None

    def _control_step(self, now: float) -> None:
        period = self.config.control_period_s
        if now - self._last_step_s > 1.5 * period and self.steps > 0:
            self.missed_deadlines += 1
        self._last_step_s = now
        t_start = time.perf_counter()
        self._new_flights(now)
        pos = np.array([v.pos_enu_m for v in self.vehicles])
        vel = np.array([v.vel_enu_m_s for v in self.vehicles])
        reasons = [self._hold_reason(v, now) for v in self.vehicles]
        accel, policy_error = self._policy_accel(pos, vel)
        for i, v in enumerate(self.vehicles):
            reasons[i] = reasons[i] or policy_error or (None if np.all(np.isfinite(accel[i])) else "policy_nan")
            if reasons[i] is None:
                accel[i] = self._fence_brake(v, pos[i], vel[i], accel[i])
            else:
                v.brake_axes = np.zeros(3, bool)
        active = np.array([r is None for r in reasons])
        for i, v in enumerate(self.vehicles):
            was_held = v.hold_reason is not None
            self._set_hold(v, reasons[i], now)
            if active[i] and was_held:
                self.setpoints.invalidate(i)  # resume from where the vehicle is
        control, anchored = self.setpoints.build(accel, pos, vel, active)
        sent_accel: list = []
        latencies: list = []
        for i, v in enumerate(self.vehicles):
            reason = reasons[i]
            if reason is None and v.braking:
                stop = fence_stop(control[i], vel[i], v.brake_axes, self.config.control_period_s)
                self._send(v, stop)
                accel[i] = stop.accel_enu_m_s2  # the flight log shows what was sent
                self.setpoints.invalidate(i)  # the reference restarts from the vehicle once it is free
            elif reason is None:
                self._send(v, control[i])
            elif reason != "not_in_control_mode":
                self._send(v, self._hold_setpoint(v, reason))
            self._watch_hold(v, reason, now)
            sent_accel.append(None if reason is not None else accel[i].round(4).tolist())
            latency = (time.perf_counter() - v.sample_rx_wall) * 1e3 if v.fresh else None
            if latency is not None:
                self._latencies_ms.append(latency)
            latencies.append(None if latency is None else round(latency, 3))
            v.fresh = False
        elapsed = time.perf_counter() - t_start
        if elapsed > self.clock.wall(period):
            self.overruns += 1
        self.steps += 1
        if self._flight_log is not None:
            self._flight_log.write(
                "step", k=self.steps - 1, t_s=round(now, 4), pos_enu_m=pos.round(4), vel_enu_m_s=vel.round(4),
                accel_enu_m_s2=sent_accel, hold=[v.hold_reason for v in self.vehicles],
                reanchored=[bool(x) for x in anchored],
                age_s=[round(now - v.sample_rx_s, 4) for v in self.vehicles],
                time_boot_ms=[v.time_boot_ms for v in self.vehicles], latency_ms=latencies,
                compute_ms=round(elapsed * 1e3, 3))

    def _fence_brake(self, v: VehicleState, pos: np.ndarray, vel: np.ndarray, accel: np.ndarray) -> np.ndarray:
        """Brake where the measured stopping distance would carry the vehicle, or the reference it is
        tracking (reference mode: the vehicle lags it and will get there), through the fence."""
        a_max = self.world.uav.accel_max_m_s2
        braked, axes = safety.fence_brake(pos, vel, accel, self.fence_lo, self.fence_hi, a_max, self.safety,
                                          measured_accel=v.accel_enu_m_s2)
        i = self.vehicles.index(v)
        ref = self.setpoints.reference
        if self.config.setpoint_mode == "reference" and ref.valid[i]:
            braked_ref, axes_ref = safety.fence_brake(ref.pos_m[i], ref.vel_m_s[i], accel, self.fence_lo,
                                                      self.fence_hi, a_max, self.safety)
            braked = np.where(axes_ref & ~axes, braked_ref, braked)
            axes = axes | axes_ref
        braked, axes = safety.hold_brake(braked, axes, v.brake_axes, pos, vel, self.fence_lo, self.fence_hi, a_max,
                                         self.safety)
        if axes.any() and not v.braking:
            v.counters["fence_brakes"] += 1
            self._emit("fence_brake", vehicle=v.cfg.name, axes="".join(a for a, on in zip("xyz", axes) if on),
                       pos_enu_m=pos.round(3).tolist(), vel_enu_m_s=vel.round(3).tolist())
        v.brake_axes = axes
        return braked

    def _hold_setpoint(self, v: VehicleState, reason: str) -> Setpoint:
        if reason == "geofence" and v.pos_enu_m is not None:
            return position_hold(safety.recovery_point(v.pos_enu_m, self.fence_lo, self.fence_hi,
                                                       self.safety.recover_margin_m))
        if self.config.hold == "position" and v.pos_enu_m is not None:
            return position_hold(v.pos_enu_m)
        return velocity_hold()

    def _watch_hold(self, v: VehicleState, reason: str | None, now: float) -> None:
        """Escalate a hold that does not hold (BRAKE, then escalate_mode); needs fresh telemetry."""
        watching = reason is not None and reason not in ("stale_telemetry", "heartbeat_lost", "shutdown") and \
            (reason != "not_in_control_mode" or v.escalated_to is not None)
        if not watching:
            if reason is None:
                v.watch.clear()
            return
        if not v.watch.holding:
            v.watch.start(now)
        outside = safety.outside_m(v.pos_enu_m, self.fence_lo, self.fence_hi)
        speed = float(np.linalg.norm(v.vel_enu_m_s))
        mode = v.watch.update(now, speed, outside, recovering=reason == "geofence")
        if mode is not None:
            v.escalated_to = mode
            v.counters["escalations"] += 1
            self._emit("escalate", vehicle=v.cfg.name, mode=mode, reason=reason, speed_m_s=round(speed, 3),
                       outside_fence_m=round(outside, 3), after_s=round(now - v.hold_since_s, 3),
                       level=logging.ERROR)
            v.escalation_sent_s = -math.inf
        if v.escalated_to is not None and now - v.escalation_sent_s > 1.0 and not self._in_mode(v, v.escalated_to):
            self._send_mode(v, v.escalated_to)
            v.escalation_sent_s = now

    def _in_mode(self, v: VehicleState, name: str) -> bool:
        if v.custom_mode is None:
            return False
        if self.config.autopilot == "px4":
            main, sub = PX4_MODES[name]
            return v.custom_mode == (main << 16) | (sub << 24)
        return v.custom_mode == ARDUPILOT_MODES[name]

    def _send_mode(self, v: VehicleState, name: str) -> None:
        m = self._m
        if self.config.autopilot == "px4":
            main, sub = PX4_MODES[name]
            v.link.mav.command_long_send(v.cfg.sysid, v.compid or 0, m.MAV_CMD_DO_SET_MODE, 0,
                                         m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub, 0, 0, 0, 0)
        else:
            v.link.mav.command_long_send(v.cfg.sysid, v.compid or 0, m.MAV_CMD_DO_SET_MODE, 0,
                                         m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, ARDUPILOT_MODES[name], 0, 0, 0, 0, 0)

    def _policy_accel(self, pos: np.ndarray, vel: np.ndarray) -> tuple[np.ndarray, str | None]:
        """(N, 3) commanded accelerations [m/s², ENU] = a_max·clip(u), or a reason when the policy failed."""
        obs = build_observation(pos, vel, self.targets, self.obstacle_center, self.obstacle_half,
                                self.obstacle_is_wall, self.world.sensing)
        try:
            u = np.asarray(self.policy(obs), np.float64)
            if u.shape != (len(self.vehicles), 3):
                raise ValueError(f"policy returned shape {u.shape}, expected {(len(self.vehicles), 3)}")
        except Exception as e:  # a dead policy must not take the daemon down: hold and try again next step
            self.policy_errors += 1
            if self.policy_errors == 1 or self.policy_errors % 100 == 0:
                self._emit("policy_error", error=f"{type(e).__name__}: {e}", count=self.policy_errors)
            return np.zeros((len(self.vehicles), 3)), "policy_error"
        return self.world.uav.accel_max_m_s2 * np.clip(u, -1.0, 1.0), None

    def _set_hold(self, v: VehicleState, reason: str | None, now: float) -> None:
        if reason != v.hold_reason:
            if reason is None:
                self._emit("resume", vehicle=v.cfg.name, after_s=round(now - v.hold_since_s, 3),
                           was=v.hold_reason, level=logging.WARNING)
            else:
                age = now - v.sample_rx_s
                extra = {}
                if reason == "geofence" and v.pos_enu_m is not None:
                    extra["recover_to_enu_m"] = safety.recovery_point(
                        v.pos_enu_m, self.fence_lo, self.fence_hi, self.safety.recover_margin_m).round(3).tolist()
                if v.pos_enu_m is not None:
                    extra["speed_m_s"] = round(float(np.linalg.norm(v.vel_enu_m_s)), 3)
                self._emit("hold", vehicle=v.cfg.name, reason=reason, telemetry_age_s=round(age, 3),
                           heartbeat_age_s=round(now - v.last_heartbeat_s, 3), level=logging.WARNING, **extra)
                v.hold_since_s = now
                v.counters["holds"] += 1
            v.hold_reason = reason
        if reason is not None:
            self._hold_steps[reason] = self._hold_steps.get(reason, 0) + 1

    def _boot_ms(self) -> int:
        return int(self.clock.now() * 1000) & 0xFFFFFFFF

    def _send(self, v: VehicleState, sp: Setpoint) -> None:
        """One SET_POSITION_TARGET_LOCAL_NED (MAV_FRAME_LOCAL_NED; ENU -> the vehicle's NED frame)."""
        zero = np.zeros(3, np.float32)
        p = zero if sp.pos_enu_m is None else v.frame.position_to_local(sp.pos_enu_m).astype(np.float32)
        vel = zero if sp.vel_enu_m_s is None else v.frame.vector_to_local(sp.vel_enu_m_s).astype(np.float32)
        acc = zero if sp.accel_enu_m_s2 is None else v.frame.vector_to_local(sp.accel_enu_m_s2).astype(np.float32)
        v.link.mav.set_position_target_local_ned_send(self._boot_ms(), v.cfg.sysid, v.compid or 0,
                                                      self._m.MAV_FRAME_LOCAL_NED, sp.type_mask, *p, *vel, *acc, 0, 0)
        v.counters["setpoints"] += 1

    def _send_hold(self, v: VehicleState) -> None:
        self._send(v, position_hold(v.pos_enu_m) if self.config.hold == "position" and v.pos_enu_m is not None
                   else velocity_hold())

    # ------------------------------------------------------------------ exit
    def _shutdown(self) -> None:
        """Hold every vehicle that is flying under us (three times: one may be lost)."""
        flying = [v for v in self.vehicles if v.phase in (Phase.ACTIVE, Phase.READY, Phase.CLIMB, Phase.TAKEOFF)]
        for _ in range(3):
            for v in flying:
                try:
                    self._send_hold(v)
                except OSError:
                    pass
        for v in flying:
            self._set_hold(v, "shutdown", self.clock.now())
        self._emit("exit", reason=self._stop_reason or "run ended", held=[v.cfg.name for v in flying])

    def _report(self, exit_reason: str) -> BridgeReport:
        lat = np.array(self._latencies_ms) if self._latencies_ms else np.zeros(0)
        pct = {f"p{q}": round(float(np.percentile(lat, q)), 3) for q in (50, 90, 99)} if len(lat) else {}
        if len(lat):
            pct["max"] = round(float(lat.max()), 3)
            pct["count"] = int(len(lat))
        return BridgeReport(
            exit_reason=exit_reason, steps=self.steps, hold_steps=dict(self._hold_steps), latency_ms=pct,
            missed_deadlines=self.missed_deadlines, overruns=self.overruns, policy_errors=self.policy_errors,
            link_stats={v.cfg.name: v.link.stats.as_dict() for v in self.vehicles},
            vehicles={v.cfg.name: {"phase": v.phase.value, **v.counters} for v in self.vehicles},
            flight_log=str(self.config.flight_log) if self.config.flight_log else None)

    def _close_links(self) -> None:
        for v in self.vehicles:
            v.link.close()

    # ------------------------------------------------------------------ logging
    def _write_header(self) -> None:
        if self._flight_log is None:
            return
        w = self.world
        self._flight_log.write(
            "header", version=LOG_VERSION, started_unix_s=time.time(), scene=str(self.config.scene),
            policy=str(self.config.policy), policy_metadata=getattr(self.policy, "metadata", {}),
            autopilot=self.config.autopilot, setpoint_mode=self.config.setpoint_mode, rate_hz=self.config.rate_hz,
            time_scale=self.config.time_scale,
            world={"radius_m": w.uav.radius_m, "accel_max_m_s2": w.uav.accel_max_m_s2, "drag_1_s": w.uav.drag_1_s,
                   "control_period_s": w.time.control_period_s},
            vehicles=[{"name": v.cfg.name, "sysid": v.cfg.sysid, "connection": v.cfg.connection,
                       "origin_enu_m": list(v.cfg.origin_enu_m), "target_enu_m": list(v.cfg.target_enu_m)}
                      for v in self.vehicles])

    def _emit(self, event: str, level: int = logging.INFO, **fields) -> None:
        """A structured event: one `event key=value ...` log line and one flight-log record."""
        log.log(level, "%s %s", event, " ".join(f"{k}={v}" for k, v in fields.items()))
        if self._flight_log is not None:
            self._flight_log.write("event", event=event, t_s=round(self.clock.now(), 4), **fields)


def _measured_accel(history: deque, t_ms: int, vel: np.ndarray) -> np.ndarray:
    """ENU acceleration from the velocity change since the newest sample at least _ACCEL_WINDOW_MS older
    (a longer baseline than one telemetry period, so the EKF's small steps do not dominate); `history`
    keeps the samples it still needs."""
    history.append((t_ms, vel))
    while len(history) > 2 and t_ms - history[1][0] >= _ACCEL_WINDOW_MS:
        history.popleft()
    t0, v0 = history[0]
    if not _ACCEL_WINDOW_MS <= t_ms - t0 <= _ACCEL_STALE_MS:
        if not 0 <= t_ms - t0 <= _ACCEL_STALE_MS:  # a gap, or the clock went back (a reboot): start again
            history.clear()
            history.append((t_ms, vel))
        return np.zeros(3)
    return (vel - v0) / ((t_ms - t0) * 1e-3)


def run_bridge(config: BridgeConfig, install_signal_handlers: bool = True) -> BridgeReport:
    """Fly a loaded bridge.toml and return the report (what `flightgnn bridge --config` does)."""
    return Bridge(config).run(install_signal_handlers=install_signal_handlers)
