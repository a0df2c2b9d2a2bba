"""A simulated ArduCopter-like autopilot per vehicle, speaking MAVLink 2 over UDP (DESIGN §8).

The fake autopilot the bridge is tested against. Vehicle i of a scene has its own sysid
(`sysid_base + i`, component 1) and its own UDP server socket (`base_port + i`, like a SITL instance);
it boots landed, disarmed, in STABILIZE, under scene start i, with its local NED origin (EKF origin) on
the floor below that start, and gets a position estimate `boot_delay_s` after boot (real ArduCopter SITL:
about 42 s). Until then LOCAL_POSITION_NED is not sent, GUIDED is refused and arming fails its pre-arm
check. What it speaks, after ArduCopter (GCS_MAVLink_Copter.cpp and mode_guided.cpp):

- HEARTBEAT at 1 Hz: MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_ARDUPILOTMEGA, custom_mode = the Copter mode
  number (GUIDED = 4), the armed flag in base_mode; STATUSTEXT for mode changes, arming, pre-arm failures,
  takeoff and stops;
- COMMAND_LONG -> COMMAND_ACK: MAV_CMD_DO_SET_MODE, MAV_CMD_COMPONENT_ARM_DISARM, MAV_CMD_NAV_TAKEOFF
  (GUIDED, armed, landed), MAV_CMD_SET_MESSAGE_INTERVAL (LOCAL_POSITION_NED, EXTENDED_SYS_STATE,
  HEARTBEAT), anything else MAV_RESULT_UNSUPPORTED; the SET_MODE message (acked with command 11);
- SET_POSITION_TARGET_LOCAL_NED, only in GUIDED: frames LOCAL_NED (1), LOCAL_OFFSET_NED (7), BODY_NED (8),
  BODY_OFFSET_NED (9) (the simulated copter always faces north, so body axes are the local ones); the
  type_mask groups position[+velocity[+acceleration]], velocity[+acceleration], acceleration, position —
  any other mask, another frame, the force bit with acceleration, or a non-finite used field stops the
  vehicle and holds position (ArduPilot's `mode_guided.init(true)`); 3 s without a velocity or
  acceleration setpoint (GUID_TIMEOUT) stops it as well;
- LOCAL_POSITION_NED at the interval requested with MAV_CMD_SET_MESSAGE_INTERVAL (none by default).

Messages addressed to another system or component are ignored, as are unsigned or wrongly signed ones
when a signing key is set. Motion, contacts and the flight's score are `fleet_sim.FleetSim`.
`silence(i, seconds)` makes vehicle i stop transmitting for a while (a link or companion-port outage);
`ignore_setpoints(i)` makes its GUIDED targets ineffective (a hold that does not hold); BRAKE, LOITER and
LAND still stop it. `EndpointConfig.motion.vehicle_model` picks the ideal or the ArduCopter response.
"""

from __future__ import annotations

import logging
import math
import threading
from dataclasses import dataclass, field

import numpy as np

from firmware_bridge import fleet_sim
from firmware_bridge.fleet_sim import FleetSim, MotionConfig
from firmware_bridge.frames import enu_to_ned, ned_to_enu
from firmware_bridge.link import MavLink, mavlink_dialect
from firmware_bridge.timebase import ScaledClock, clock_for
from flightgnn.config import WorldConfig, load_world
from flightgnn.metrics import summarize
from flightgnn.scene import Scene

log = logging.getLogger("firmware_bridge.endpoint")

# ArduCopter flight mode numbers (custom_mode)
COPTER_MODES = {"STABILIZE": 0, "ACRO": 1, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "LOITER": 5, "RTL": 6,
                "LAND": 9, "POSHOLD": 16, "BRAKE": 17}
MODE_NAMES = {v: k for k, v in COPTER_MODES.items()}
# PX4 custom_mode: main mode in bits 16-23, sub mode in bits 24-31
PX4_MODES = {"POSCTL": 3 << 16, "HOLD": (4 << 16) | (3 << 24), "LAND": (4 << 16) | (6 << 24), "OFFBOARD": 6 << 16}
AUTOPILOT_COMPONENT = 1
GUIDED_TIMEOUT_S = 3.0  # ArduCopter GUID_TIMEOUT default
OFFBOARD_LOSS_S = 1.0  # PX4 COM_OF_LOSS_T default
OFFBOARD_STREAM_S = 0.5  # PX4 wants setpoints at > 2 Hz before it enters OFFBOARD


@dataclass(frozen=True)
class Flavor:
    """What differs between the simulated ArduCopter and the simulated PX4 multicopter."""

    name: str
    autopilot: str  # MAV_AUTOPILOT_* enum name
    boot_mode: str
    control_mode: str  # the mode that follows SET_POSITION_TARGET_LOCAL_NED
    modes: dict[str, int]  # mode name -> custom_mode as in HEARTBEAT
    needs_position: frozenset[str]
    armable: frozenset[str]
    setpoint_timeout_s: float

    def mode_value(self, param2: float, param3: float) -> int:
        """custom_mode from MAV_CMD_DO_SET_MODE's param2 (custom mode / PX4 main) and param3 (PX4 sub)."""
        if self.name == "px4":
            return (int(param2) << 16) | (int(param3) << 24)
        return int(param2)

    def mode_name(self, value: int) -> str | None:
        return {v: k for k, v in self.modes.items()}.get(value)


ARDUPILOT = Flavor("ardupilot", "MAV_AUTOPILOT_ARDUPILOTMEGA", "STABILIZE", "GUIDED", COPTER_MODES,
                   frozenset({"AUTO", "GUIDED", "LOITER", "RTL", "POSHOLD", "BRAKE"}),
                   frozenset({"STABILIZE", "ALT_HOLD", "GUIDED", "LOITER", "POSHOLD"}), GUIDED_TIMEOUT_S)
PX4 = Flavor("px4", "MAV_AUTOPILOT_PX4", "HOLD", "OFFBOARD", PX4_MODES,
             frozenset({"POSCTL", "HOLD", "OFFBOARD"}), frozenset({"POSCTL", "HOLD", "OFFBOARD"}), OFFBOARD_LOSS_S)
FLAVORS = {"ardupilot": ARDUPILOT, "px4": PX4}
_SIMULATED_MODES = {"STABILIZE", "ALT_HOLD", "GUIDED", "LOITER", "BRAKE", "LAND", "POSHOLD", "POSCTL", "HOLD",
                    "OFFBOARD"}
FORCE_DISARM_MAGIC = 21196

# SET_POSITION_TARGET_*.type_mask bits (POSITION_TARGET_TYPEMASK)
POS_IGNORE, VEL_IGNORE, ACC_IGNORE = 0x007, 0x038, 0x1C0
FORCE_SET = 0x200
_FRAMES = {1: "LOCAL_NED", 7: "LOCAL_OFFSET_NED", 8: "BODY_NED", 9: "BODY_OFFSET_NED"}
_MSG_LOCAL_POSITION_NED, _MSG_EXTENDED_SYS_STATE, _MSG_HEARTBEAT = 32, 245, 0


@dataclass(frozen=True)
class EndpointConfig:
    host: str = "127.0.0.1"
    base_port: int = 14550  # vehicle i listens on base_port + i; 0: any free port per vehicle
    sysid_base: int = 1  # vehicle i has sysid sysid_base + i
    time_scale: float = 1.0  # vehicle seconds per wall second (the bridge must use the same)
    boot_delay_s: float = 0.0  # vehicle seconds until the position estimate exists (ArduCopter SITL: ~42)
    heartbeat_hz: float = 1.0
    motion: MotionConfig = field(default_factory=MotionConfig)
    signing_key: bytes | None = None
    autopilot: str = "ardupilot"  # ardupilot (ArduCopter GUIDED) | px4 (PX4 OFFBOARD)
    component_id: int = AUTOPILOT_COMPONENT

    def __post_init__(self) -> None:
        if self.autopilot not in FLAVORS:
            raise ValueError(f"autopilot must be one of {list(FLAVORS)}, got {self.autopilot!r}")
        if not 0 <= self.base_port <= 65535:
            raise ValueError(f"base_port must be in 0..65535, got {self.base_port}")
        if not 1 <= self.sysid_base <= 255:
            raise ValueError(f"sysid_base must be in 1..255, got {self.sysid_base}")
        if self.boot_delay_s < 0:
            raise ValueError(f"boot_delay_s must be >= 0, got {self.boot_delay_s}")


@dataclass
class _Vehicle:
    """The autopilot side of vehicle i: identity, link, mode, streams."""

    index: int
    sysid: int
    link: MavLink
    mode: str = "STABILIZE"
    last_stream_s: float = -math.inf  # last setpoint received in any mode (PX4 OFFBOARD entry check)
    intervals_s: dict[int, float] = field(default_factory=dict)  # message id -> vehicle seconds
    next_send_s: dict[int, float] = field(default_factory=dict)
    last_setpoint_s: float = -math.inf
    timeout_reported: bool = True
    silenced_until_s: float = -math.inf
    setpoints_accepted: int = 0
    setpoints_rejected: int = 0
    commands: int = 0
    ignored_foreign: int = 0


class SimulatedEndpoint:
    """N simulated autopilots on one scene, run by one thread (`start`/`stop`, or a `with` block).

    clock: the vehicle time to run on (default: a ScaledClock at config.time_scale); a bridge in the same
    process may share a `timebase.PacedClock` with it.
    """

    def __init__(self, scene: Scene, num_vehicles: int | None = None, config: EndpointConfig | None = None,
                 world: WorldConfig | None = None, clock: ScaledClock | None = None):
        self.config = config or EndpointConfig()
        self.world = world or load_world()
        self.scene = scene
        self.sim = FleetSim(scene, self.world, num_vehicles, self.config.motion)
        self._dialect = mavlink_dialect()
        self.clock = clock_for(self.config.time_scale, clock)
        self.flavor = FLAVORS[self.config.autopilot]
        self.component_id = self.config.component_id
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.overruns = 0
        self.vehicles: list[_Vehicle] = []
        try:
            for i in range(self.sim.n):
                link = self._open_link(i, taken={v.link.local_address[1] for v in self.vehicles})
                self.vehicles.append(_Vehicle(i, self.config.sysid_base + i, link, mode=self.flavor.boot_mode))
        except BaseException:
            self.close()
            raise
        self._next_heartbeat_s = 0.0

    def _open_link(self, i: int, taken: set[int], attempts: int = 20) -> MavLink:
        """Vehicle i's UDP server link. With base_port 0 each vehicle binds port 0; pymavlink's udpin sets
        SO_REUSEADDR, with which Linux may hand out an ephemeral port that another vehicle already holds
        (seen about once per 100 vehicles), so such a link is closed and bound again."""
        port = 0 if self.config.base_port == 0 else self.config.base_port + i
        for _ in range(attempts):
            link = MavLink(f"udpin:{self.config.host}:{port}", source_system=self.config.sysid_base + i,
                           source_component=self.component_id, signing_key=self.config.signing_key,
                           link_id=i, name=f"endpoint-vehicle{i}")
            if port != 0 or link.local_address[1] not in taken:
                return link
            link.close()
        raise RuntimeError(f"could not bind a free UDP port for simulated vehicle {i} in {attempts} tries")

    # ------------------------------------------------------------------ public
    @property
    def ports(self) -> list[int]:
        return [v.link.local_address[1] for v in self.vehicles]

    def vehicle_specs(self) -> list[dict]:
        """What a bridge needs per vehicle: connection, sysid, origin offset, target, takeoff altitude."""
        specs = []
        for v, port in zip(self.vehicles, self.ports):
            i = v.index
            specs.append({
                "name": f"uav{i}",
                "connection": f"udpout:{self.config.host}:{port}",
                "sysid": v.sysid,
                "origin_enu_m": [float(x) for x in self.sim.origin_enu[i]],
                "target_enu_m": [float(x) for x in self.sim.targets[i]],
                "takeoff_alt_m": float(self.scene.starts_m[i, 2] - self.sim.origin_enu[i, 2]),
            })
        return specs

    def start(self) -> "SimulatedEndpoint":
        self._thread = threading.Thread(target=self.run, name="mavlink-endpoint", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        self.close()

    def close(self) -> None:
        for v in self.vehicles:
            v.link.close()

    def __enter__(self) -> "SimulatedEndpoint":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def silence(self, index: int, duration_s: float) -> None:
        """Vehicle `index` sends nothing (no heartbeat, telemetry or acks) for `duration_s` vehicle seconds."""
        with self._lock:
            self.vehicles[index].silenced_until_s = self.sim.t_s + duration_s

    def ignore_setpoints(self, index: int, ignore: bool = True) -> None:
        """Fault injection: vehicle `index` accepts GUIDED setpoints but keeps flying its last target
        (a hold that does not hold); mode changes still work."""
        with self._lock:
            self.sim.ignore_setpoints[index] = ignore

    def track_fence(self, low_enu_m, high_enu_m) -> None:
        """Count how long each vehicle stays outside the box [low, high] (ENU m) during its scored flight (from
        the first policy setpoint): `snapshot()["max_outside_fence_s"]`."""
        with self._lock:
            self.sim.fence = (np.asarray(low_enu_m, np.float64), np.asarray(high_enu_m, np.float64))

    def snapshot(self) -> dict:
        """A consistent copy of the fleet state (ENU) and the counters, for tests and status output."""
        with self._lock:
            s = self.sim
            return {
                "t_s": s.t_s, "pos_enu_m": s.pos.copy(), "vel_enu_m_s": s.vel.copy(),
                "armed": s.armed.copy(), "landed": s.landed.copy(),
                "control": [fleet_sim.CONTROL_NAMES[c] for c in s.control],
                "mode": [v.mode for v in self.vehicles],
                "collisions": s.collisions.copy(), "arrived": s.arrived.copy(),
                "scored_steps": s.scored_steps.copy(),
                "max_outside_fence_s": s.max_outside_fence_s.copy(),
                "setpoints_accepted": [v.setpoints_accepted for v in self.vehicles],
                "setpoints_rejected": [v.setpoints_rejected for v in self.vehicles],
                "link_stats": [v.link.stats.as_dict() for v in self.vehicles],
            }

    def flight_stats(self):
        with self._lock:
            return self.sim.flight_stats()

    def metrics(self) -> dict:
        """The DESIGN §9 metrics of the flight so far (one episode of N UAVs)."""
        return summarize(self.flight_stats())

    # ------------------------------------------------------------------ loop
    def run(self) -> None:
        """Serve until `stop()`: physics at h in vehicle time, messages in and out in between."""
        h = self.sim.h_s
        links = [v.link for v in self.vehicles]
        by_link = {id(v.link): v for v in self.vehicles}
        readable: list = links
        with self.clock.loop(links) as loop:
            while not self._stop.is_set():
                now = self.clock.now()
                with self._lock:
                    for link in readable:
                        v = by_link[id(link)]
                        for message in link.receive():
                            self._handle(v, message)
                    steps = 0
                    while self.sim.t_s + h <= now and steps < 100:
                        self.sim.substep()
                        steps += 1
                    if self.sim.t_s + h <= now:  # more than 100 steps behind: drop the time, count it
                        self.overruns += 1
                        self.sim.t_s = now
                    if steps:
                        self._check_setpoint_timeouts()
                        self._send_due()
                try:
                    readable = loop.wait(self.sim.t_s + h)
                except (OSError, ValueError):
                    if self._stop.is_set():
                        break
                    raise

    def _check_setpoint_timeouts(self) -> None:
        """ArduCopter: GUIDED velocity/acceleration targets expire after GUID_TIMEOUT (stop and hold).
        PX4: OFFBOARD without setpoints for COM_OF_LOSS_T fails safe to HOLD."""
        t, flavor = self.sim.t_s, self.flavor
        for v in self.vehicles:
            if v.timeout_reported or t - v.last_setpoint_s <= flavor.setpoint_timeout_s:
                continue
            v.timeout_reported = True
            if v.mode != flavor.control_mode or not self.sim.airborne[v.index]:
                continue
            if flavor is PX4:
                v.mode = "HOLD"
                self.sim.hold_here(v.index)
                self._statustext(v, "Failsafe: offboard lost, holding", severity=4)
            elif self.sim.control[v.index] in (fleet_sim.ACCEL, fleet_sim.VELACCEL):
                self.sim.hold_here(v.index)
                self._statustext(v, "Guided: setpoint timeout, stopping", severity=4)

    # ------------------------------------------------------------------ output
    def _transmitting(self, v: _Vehicle) -> bool:
        return self.sim.t_s >= v.silenced_until_s

    def _send_due(self) -> None:
        t = self.sim.t_s
        if t >= self._next_heartbeat_s:
            self._next_heartbeat_s = t + 1.0 / self.config.heartbeat_hz
            for v in self.vehicles:
                if self._transmitting(v):
                    self._heartbeat(v)
        for v in self.vehicles:
            for msg_id, interval in v.intervals_s.items():
                if interval <= 0 or t < v.next_send_s.get(msg_id, 0.0):
                    continue
                # keep the phase, but never send a burst after a stall
                v.next_send_s[msg_id] = max(v.next_send_s.get(msg_id, t) + interval, t + 0.5 * interval)
                if self._transmitting(v):
                    self._send_stream(v, msg_id)

    def _ekf_ready(self) -> bool:
        return self.sim.t_s >= self.config.boot_delay_s

    def _heartbeat(self, v: _Vehicle) -> None:
        m = self._dialect
        i = v.index
        base = m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | m.MAV_MODE_FLAG_STABILIZE_ENABLED | \
            m.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        if v.mode in self.flavor.needs_position:
            base |= m.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.sim.armed[i]:
            base |= m.MAV_MODE_FLAG_SAFETY_ARMED
        status = m.MAV_STATE_ACTIVE if self.sim.armed[i] else m.MAV_STATE_STANDBY
        v.link.mav.heartbeat_send(m.MAV_TYPE_QUADROTOR, getattr(m, self.flavor.autopilot), base,
                                  self.flavor.modes[v.mode], status)

    def _send_stream(self, v: _Vehicle, msg_id: int) -> None:
        m, i, s = self._dialect, v.index, self.sim
        time_boot_ms = int(round(s.t_s * 1000.0)) & 0xFFFFFFFF
        if msg_id == _MSG_LOCAL_POSITION_NED:
            if not self._ekf_ready():
                return  # no EKF origin yet: no local position
            p = enu_to_ned(s.pos[i] - s.origin_enu[i])
            vel = enu_to_ned(s.vel[i])
            v.link.mav.local_position_ned_send(time_boot_ms, *p.astype(np.float32), *vel.astype(np.float32))
        elif msg_id == _MSG_EXTENDED_SYS_STATE:
            if s.landed[i]:
                landed = m.MAV_LANDED_STATE_ON_GROUND
            elif s.control[i] == fleet_sim.TAKEOFF:
                landed = m.MAV_LANDED_STATE_TAKEOFF
            elif s.control[i] == fleet_sim.LAND:
                landed = m.MAV_LANDED_STATE_LANDING
            else:
                landed = m.MAV_LANDED_STATE_IN_AIR
            v.link.mav.extended_sys_state_send(m.MAV_VTOL_STATE_UNDEFINED, landed)
        elif msg_id == _MSG_HEARTBEAT:
            self._heartbeat(v)

    def _statustext(self, v: _Vehicle, text: str, severity: int = 6) -> None:
        log.info("vehicle %d (sysid %d): %s", v.index, v.sysid, text)
        if self._transmitting(v):
            v.link.mav.statustext_send(severity, text.encode()[:50])

    def _ack(self, v: _Vehicle, message, command: int, result: int) -> None:
        if self._transmitting(v):
            v.link.mav.command_ack_send(command, result, 0, 0, message.get_srcSystem(), message.get_srcComponent())

    # ------------------------------------------------------------------ input
    def _addressed_to(self, v: _Vehicle, message) -> bool:
        target_system = getattr(message, "target_system", 0)
        target_component = getattr(message, "target_component", 0)
        ok = target_system in (0, v.sysid) and target_component in (0, self.component_id)
        if not ok:
            v.ignored_foreign += 1
        return ok

    def _handle(self, v: _Vehicle, message) -> None:
        kind = message.get_type()
        if kind == "COMMAND_LONG":
            if self._addressed_to(v, message):
                v.commands += 1
                self._ack(v, message, message.command, self._command(v, message))
        elif kind == "SET_MODE":
            if message.target_system == v.sysid:
                result = self._set_mode(v, message.base_mode, message.custom_mode)
                self._ack(v, message, 11, result)
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            if self._addressed_to(v, message):
                self._setpoint(v, message)
        elif kind == "COMMAND_INT":
            if self._addressed_to(v, message):
                self._ack(v, message, message.command, self._dialect.MAV_RESULT_UNSUPPORTED)

    def _command(self, v: _Vehicle, c) -> int:
        m = self._dialect
        if c.command == m.MAV_CMD_DO_SET_MODE:
            return self._set_mode(v, int(c.param1), self.flavor.mode_value(c.param2, c.param3))
        if c.command == m.MAV_CMD_COMPONENT_ARM_DISARM:
            return self._arm(v, c.param1 > 0.5, int(round(c.param2)) == FORCE_DISARM_MAGIC)
        if c.command == m.MAV_CMD_NAV_TAKEOFF and self.flavor is ARDUPILOT:
            return self._takeoff(v, float(c.param7))
        if c.command == m.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._set_interval(v, int(c.param1), float(c.param2))
        return m.MAV_RESULT_UNSUPPORTED

    def _set_mode(self, v: _Vehicle, base_mode: int, custom_mode: int) -> int:
        m, flavor = self._dialect, self.flavor
        name = flavor.mode_name(custom_mode)
        if not base_mode & m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED or name is None or name not in _SIMULATED_MODES:
            return m.MAV_RESULT_UNSUPPORTED
        if name in flavor.needs_position and not self._ekf_ready():
            self._statustext(v, f"Mode change to {name} failed: requires position", severity=3)
            return m.MAV_RESULT_FAILED
        if name == "OFFBOARD" and self.sim.t_s - v.last_stream_s > OFFBOARD_STREAM_S:
            self._statustext(v, "Offboard: no setpoint stream, refused", severity=3)
            return m.MAV_RESULT_TEMPORARILY_REJECTED
        if name != v.mode:
            v.mode = name
            i = v.index
            if name == "LAND" and self.sim.airborne[i]:
                down = np.array([0.0, 0.0, -fleet_sim.LAND_SPEED_M_S])
                self.sim.set_target(i, fleet_sim.LAND, v=down)
            elif self.sim.airborne[i]:
                self.sim.hold_here(i)  # entering any mode brakes and holds (GUIDED starts in position hold)
            v.last_setpoint_s = self.sim.t_s
            v.timeout_reported = False
            self._statustext(v, name)
        return m.MAV_RESULT_ACCEPTED

    def _arm(self, v: _Vehicle, arm: bool, force: bool) -> int:
        m, i = self._dialect, v.index
        if arm:
            if self.sim.armed[i]:
                return m.MAV_RESULT_ACCEPTED
            if not self._ekf_ready():
                self._statustext(v, "PreArm: Need Position Estimate", severity=3)
                return m.MAV_RESULT_FAILED
            if v.mode not in self.flavor.armable:
                self._statustext(v, f"Arm: Mode not armable", severity=3)
                return m.MAV_RESULT_FAILED
            self.sim.armed[i] = True
            self._statustext(v, "Arming motors")
            return m.MAV_RESULT_ACCEPTED
        if not self.sim.armed[i]:
            return m.MAV_RESULT_ACCEPTED
        if not self.sim.landed[i] and not force:
            self._statustext(v, "Disarm: vehicle is flying", severity=3)
            return m.MAV_RESULT_FAILED
        self.sim.armed[i] = False
        if not self.sim.landed[i]:  # forced disarm in flight: it drops; modelled as an immediate landing
            self.sim.landed[i] = True
            self.sim.pos[i, 2] = self.sim.ground_z
        self.sim.control[i] = fleet_sim.IDLE
        self.sim.vel[i] = 0.0
        self._statustext(v, "Disarming motors")
        return m.MAV_RESULT_ACCEPTED

    def _takeoff(self, v: _Vehicle, altitude_m: float) -> int:
        m, i = self._dialect, v.index
        if v.mode != "GUIDED" or not self.sim.armed[i] or not self.sim.landed[i] or not math.isfinite(altitude_m) \
                or altitude_m <= 0:
            return m.MAV_RESULT_FAILED
        ceiling = self.scene.arena_high_m[2] - self.sim.origin_enu[i, 2] - self.sim.radius_m
        self.sim.start_takeoff(i, min(altitude_m, ceiling))
        self._statustext(v, f"Takeoff to {altitude_m:.2f} m")
        return m.MAV_RESULT_ACCEPTED

    def _set_interval(self, v: _Vehicle, msg_id: int, interval_us: float) -> int:
        m = self._dialect
        if msg_id not in (_MSG_LOCAL_POSITION_NED, _MSG_EXTENDED_SYS_STATE, _MSG_HEARTBEAT):
            return m.MAV_RESULT_FAILED
        if interval_us < 0:
            v.intervals_s.pop(msg_id, None)
        else:
            interval_s = interval_us * 1e-6 if interval_us > 0 else 0.25  # 0: the default rate (4 Hz)
            v.intervals_s[msg_id] = max(interval_s, self.sim.h_s)
            v.next_send_s[msg_id] = self.sim.t_s
        return m.MAV_RESULT_ACCEPTED

    # ------------------------------------------------------------------ guided setpoints
    def _setpoint(self, v: _Vehicle, sp) -> None:
        """SET_POSITION_TARGET_LOCAL_NED with ArduCopter's GUIDED rules (PX4: OFFBOARD, takes off when armed)."""
        i, flavor = v.index, self.flavor
        v.last_stream_s = self.sim.t_s
        if v.mode != flavor.control_mode or not self.sim.armed[i]:
            v.setpoints_rejected += 1
            return
        if self.sim.landed[i]:
            if flavor is not PX4:
                v.setpoints_rejected += 1
                return
            self.sim.landed[i] = False  # PX4 offboard: an armed vehicle follows the setpoint off the ground
        mask, frame = int(sp.type_mask), int(sp.coordinate_frame)
        pos_ignore, vel_ignore = bool(mask & POS_IGNORE), bool(mask & VEL_IGNORE)
        acc_ignore, force = bool(mask & ACC_IGNORE), bool(mask & FORCE_SET)
        fields = []
        if not pos_ignore:
            fields += [sp.x, sp.y, sp.z]
        if not vel_ignore:
            fields += [sp.vx, sp.vy, sp.vz]
        if not acc_ignore:
            fields += [sp.afx, sp.afy, sp.afz]
        reason = None
        if frame not in _FRAMES:
            reason = f"frame {frame} not supported"
        elif force and not acc_ignore:
            reason = "force setpoints not supported"
        elif not all(math.isfinite(x) for x in fields):
            reason = "non-finite setpoint"
        if reason is None and self.sim.ignore_setpoints[i]:  # fault injection: accepted, never flown
            v.setpoints_accepted += 1
            v.last_setpoint_s = self.sim.t_s
            return
        if reason is None:
            control = self._guided_target(i, frame, mask, pos_ignore, vel_ignore, acc_ignore, sp)
            if control is None:
                reason = f"type_mask 0x{mask:04X} not supported"
        if reason is not None:
            v.setpoints_rejected += 1
            self.sim.hold_here(i)
            self._statustext(v, f"Guided: stop ({reason})", severity=4)
            return
        v.setpoints_accepted += 1
        v.last_setpoint_s = self.sim.t_s
        v.timeout_reported = False
        if not acc_ignore:  # the flight is scored from the first acceleration setpoint (the policy's)
            self.sim.start_scoring(i)

    def _guided_target(self, i, frame, mask, pos_ignore, vel_ignore, acc_ignore, sp) -> int | None:
        s = self.sim
        local_pos = enu_to_ned(s.pos[i] - s.origin_enu[i])
        p_ned = np.array([sp.x, sp.y, sp.z], np.float64)
        if frame != 1:  # offset and body frames: relative to the current position
            p_ned = p_ned + local_pos
        p = ned_to_enu(p_ned) + s.origin_enu[i]
        v = ned_to_enu(np.array([sp.vx, sp.vy, sp.vz], np.float64))
        a = None if acc_ignore else ned_to_enu(np.array([sp.afx, sp.afy, sp.afz], np.float64))
        if not pos_ignore and not vel_ignore:
            s.set_target(i, fleet_sim.POSITION, p=p, v=v, a=a)
        elif pos_ignore and not vel_ignore:
            s.set_target(i, fleet_sim.VELACCEL, v=v, a=a)
        elif pos_ignore and vel_ignore and not acc_ignore:
            s.set_target(i, fleet_sim.ACCEL, a=a)
        elif not pos_ignore and vel_ignore and acc_ignore:
            s.set_target(i, fleet_sim.POSITION, p=p)
        else:
            return None
        return int(s.control[i])
