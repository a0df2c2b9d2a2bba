"""The simulated autopilot: its motion and scoring (fleet_sim) against the environment, and its MAVLink
protocol (ArduCopter GUIDED rules, PX4 OFFBOARD entry and loss) over real UDP sockets on 127.0.0.1.

In the protocol tests the test itself is the ground station: it shares a PacedClock with the endpoint, so
vehicle time moves on (by more than the clock's 10 ms slack) only while the test waits, and every bound
is in vehicle seconds, however busy the machine.
"""

import math

import numpy as np
import pytest

from fb_helpers import Client, start_endpoint
from firmware_bridge import fleet_sim
from firmware_bridge.endpoint import COPTER_MODES, PX4_MODES
from firmware_bridge.fleet_sim import FleetSim, MotionConfig
from firmware_bridge.timebase import PacedClock
from flightgnn.controllers import greedy
from flightgnn.scene import generate_scene

GUIDED = COPTER_MODES["GUIDED"]
MASK_ACCEL, MASK_VELOCITY = 0x0C3F, 0x0DC7


def airborne_fleet(scene, world, **motion) -> FleetSim:
    """A fleet already in the air at the scene's starts (skips boot and takeoff)."""
    sim = FleetSim(scene, world, motion=MotionConfig(**motion))
    sim.armed[:], sim.landed[:] = True, False
    sim.pos = scene.starts_m.astype(float).copy()
    for i in range(sim.n):
        sim.hold_here(i)
    return sim


def fly_control_step(sim: FleetSim, accel_enu: np.ndarray) -> None:
    """One control step of the env's commanded (thrust) acceleration, sent as what an autopilot flies: the
    kinematic acceleration a − k·v, at every physics step (the ideal autopilot adds k·v back)."""
    for _ in range(sim.world.time.substeps):
        for i in range(sim.n):
            sim.set_target(i, fleet_sim.ACCEL, a=accel_enu[i] - sim.world.uav.drag_1_s * sim.vel[i])
        sim.substep()


# ----------------------------------------------------------------------------------------------- fleet_sim


def test_scored_flight_equals_the_environment_episode(world, make_scene, hand_env):
    """Same actions, no contacts: the endpoint's returns, arrivals and collisions are the env's, to 1e-9."""
    scene = make_scene([[-1.0, 0.0, 2.0], [1.0, 1.0, 1.5]], [[-0.2, 0.6, 2.3], [1.5, 0.2, 1.8]])
    env = hand_env(scene)
    sim = airborne_fleet(scene, world)
    for i in range(2):
        sim.start_scoring(i)
    obs, ret = env.observe(), np.zeros(2)
    for _ in range(60):
        u = greedy(obs)
        obs, rewards, _, info = env.step(u)
        ret += rewards[0]
        fly_control_step(sim, world.uav.accel_max_m_s2 * u[0])
        np.testing.assert_allclose(sim.pos, info.positions_m[0], atol=1e-9)
    np.testing.assert_allclose(sim.returns, ret, atol=1e-9)
    assert sim.arrived.all() and info.arrived[0].all()
    assert sim.collisions.sum() == 0


def test_contact_is_physical_and_counted_once_per_onset(world, make_scene):
    scene = make_scene([[0.0, 0.0, 2.0]], [[3.0, 3.0, 2.0]], box_centers=[[1.0, 0.0, 2.0]], box_halves=[[0.3] * 3])
    sim = airborne_fleet(scene, world)
    sim.start_scoring(0)
    for _ in range(40):  # full throttle east into the box (its face at x = 0.7)
        fly_control_step(sim, np.array([[3.0, 0.0, 0.0]]))
        assert sim.pos[0, 0] <= 0.7 - world.uav.radius_m + 1e-9  # pushed out, never inside
    assert sim.collisions[0] == 1  # pressed against it for many steps: one event
    assert abs(sim.vel[0, 0]) < 1e-9
    for _ in range(20):  # back off west, then hit it again
        fly_control_step(sim, np.array([[-3.0, 0.0, 0.0]]))
    assert sim.collisions[0] == 1 and sim.pos[0, 0] < 0.0
    for _ in range(60):
        fly_control_step(sim, np.array([[3.0, 0.0, 0.0]]))
    assert sim.collisions[0] == 2


def test_tracking_lag_slows_the_response(world, make_scene):
    scene = make_scene([[0.0, 0.0, 2.0]], [[3.0, 3.0, 2.0]])
    ideal, lagged = airborne_fleet(scene, world), airborne_fleet(scene, world, tracking_lag_s=0.2)
    for _ in range(4):
        fly_control_step(ideal, np.array([[1.5, 0.0, 0.0]]))
        fly_control_step(lagged, np.array([[1.5, 0.0, 0.0]]))
    assert 0.0 < lagged.vel[0, 0] < 0.8 * ideal.vel[0, 0]


# ----------------------------------------------------------------------------------------------- protocol


def endpoint_and_client(**config):
    """An endpoint of two vehicles at 5x real time and a ground station on vehicle 0's port, on one clock."""
    clock = PacedClock(5.0)
    ep = start_endpoint(generate_scene("easy", seed=3), config.pop("n", 2), clock=clock, **config)
    return ep, Client(ep.ports[0], clock=clock)


@pytest.fixture
def endpoint():
    ep, client = endpoint_and_client(boot_delay_s=3.0)
    yield ep, client
    client.close()  # first: the endpoint's time must not wait for a test that has ended
    ep.stop()


def guided_airborne(ep, client):
    m = client.m
    assert client.command(1, m.MAV_CMD_SET_MESSAGE_INTERVAL, 32, 50_000) == m.MAV_RESULT_ACCEPTED
    client.wait("LOCAL_POSITION_NED", 5.0)  # the position estimate exists from 3 s
    assert client.command(1, m.MAV_CMD_DO_SET_MODE, 1, GUIDED) == m.MAV_RESULT_ACCEPTED
    assert client.command(1, m.MAV_CMD_COMPONENT_ARM_DISARM, 1) == m.MAV_RESULT_ACCEPTED
    alt = ep.vehicle_specs()[0]["takeoff_alt_m"]
    assert client.command(1, m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, alt) == m.MAV_RESULT_ACCEPTED
    client.wait_for(lambda: ep.snapshot()["control"][0] == "hold", 15.0, what="takeoff complete")
    return alt


def setpoint(client, mask, frame=1, accel=(0.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0), target=(1, 1)):
    client.link.mav.set_position_target_local_ned_send(0, *target, frame, mask, 0, 0, 0, *vel, *accel, 0, 0)


def test_heartbeat_and_refusals_before_the_position_estimate(endpoint):
    ep, client = endpoint
    m = client.m
    hb = client.wait("HEARTBEAT", 2.0)
    assert (hb.type, hb.autopilot, hb.get_srcSystem(), hb.get_srcComponent()) == \
        (m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_ARDUPILOTMEGA, 1, 1)
    assert hb.custom_mode == COPTER_MODES["STABILIZE"] and not hb.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED
    # boot_delay_s = 3 vehicle seconds: no position yet, so GUIDED and arming are refused, with a reason
    assert ep.snapshot()["t_s"] < 2.5
    assert client.command(1, m.MAV_CMD_DO_SET_MODE, 1, GUIDED) == m.MAV_RESULT_FAILED
    assert "requires position" in client.wait("STATUSTEXT").text
    assert client.command(1, m.MAV_CMD_COMPONENT_ARM_DISARM, 1) == m.MAV_RESULT_FAILED
    assert client.command(1, m.MAV_CMD_SET_MESSAGE_INTERVAL, 32, 100_000) == m.MAV_RESULT_ACCEPTED
    assert not [x for x in client.pump() if x.get_type() == "LOCAL_POSITION_NED"]
    assert client.command(1, 31337) == m.MAV_RESULT_UNSUPPORTED  # unknown command
    client.wait_for(lambda: ep.snapshot()["t_s"] > 3.1, 5.0)
    assert client.command(1, m.MAV_CMD_DO_SET_MODE, 1, GUIDED) == m.MAV_RESULT_ACCEPTED
    hb = client.wait("HEARTBEAT", 2.0, lambda h: h.custom_mode == GUIDED)
    assert hb.base_mode & m.MAV_MODE_FLAG_GUIDED_ENABLED


def test_local_position_stream_and_takeoff(endpoint):
    ep, client = endpoint
    alt = guided_airborne(ep, client)
    client.pump()
    client.inbox.clear()
    t0 = ep.snapshot()["t_s"]
    client.wait_for(lambda: ep.snapshot()["t_s"] > t0 + 2.0, 3.0)
    samples = [x for x in client.pump() if x.get_type() == "LOCAL_POSITION_NED"]
    assert len(samples) >= 10
    span_s = (samples[-1].time_boot_ms - samples[0].time_boot_ms) / 1000.0
    assert (len(samples) - 1) / span_s == pytest.approx(20.0, rel=0.15)  # the requested 20 Hz, in vehicle time
    last = samples[-1]
    assert -last.z == pytest.approx(alt, abs=0.15)  # NED: up is -z, relative to the origin below the start
    assert abs(last.x) < 1e-3 and abs(last.y) < 1e-3
    assert all(b.time_boot_ms > a.time_boot_ms for a, b in zip(samples, samples[1:]))


def test_guided_setpoint_rules(endpoint):
    ep, client = endpoint
    guided_airborne(ep, client)
    snap = lambda: ep.snapshot()  # noqa: E731
    # acceleration only, LOCAL_NED: 1 m/s² north -> the vehicle accelerates along ENU +y
    for _ in range(10):
        setpoint(client, MASK_ACCEL, accel=(1.0, 0.0, 0.0))
    client.wait_for(lambda: snap()["vel_enu_m_s"][0][1] > 0.1, 2.0, what="northward motion")
    assert snap()["control"][0] == "accel" and abs(snap()["vel_enu_m_s"][0][0]) < 1e-6
    accepted = snap()["setpoints_accepted"][0]
    # the force bit with acceleration: not supported -> stop and hold
    setpoint(client, MASK_ACCEL | 0x200, accel=(1.0, 0.0, 0.0))
    client.wait_for(lambda: snap()["control"][0] == "hold", 1.0, what="hold after force bit")
    assert "force" in client.wait("STATUSTEXT", cond=lambda t: "stop" in t.text).text
    # an unsupported mask (position + acceleration without velocity) and an unsupported frame: hold
    for mask, frame in ((0x0C38, 1), (MASK_ACCEL, 6)):
        setpoint(client, MASK_ACCEL, accel=(0.0, 1.0, 0.0))
        client.wait_for(lambda: snap()["control"][0] == "accel", 1.0)
        setpoint(client, mask, frame=frame, accel=(0.0, 1.0, 0.0))
        client.wait_for(lambda: snap()["control"][0] == "hold", 1.0, what=f"hold after mask {mask:#x} frame {frame}")
    # body frame (the copter faces north) and velocity-only are accepted
    setpoint(client, MASK_VELOCITY, frame=8, vel=(0.0, 0.5, 0.0))
    client.wait_for(lambda: snap()["control"][0] == "velaccel", 1.0)
    client.wait_for(lambda: abs(snap()["vel_enu_m_s"][0][0] - 0.5) < 0.05, 2.0, what="eastward 0.5 m/s")
    # addressed to another system or component: ignored
    before = snap()["setpoints_accepted"][0]
    setpoint(client, MASK_ACCEL, accel=(1.0, 0.0, 0.0), target=(2, 1))
    setpoint(client, MASK_ACCEL, accel=(1.0, 0.0, 0.0), target=(1, 5))
    client.wait("HEARTBEAT", 2.0)
    assert snap()["setpoints_accepted"][0] == before and snap()["control"][0] == "velaccel"
    assert before > accepted
    # non-finite values: stop
    setpoint(client, MASK_ACCEL, accel=(math.nan, 0.0, 0.0))
    client.wait_for(lambda: snap()["control"][0] == "hold", 1.0, what="hold after NaN")


def test_guided_timeout_stops_acceleration_targets(endpoint):
    ep, client = endpoint
    guided_airborne(ep, client)
    setpoint(client, MASK_ACCEL, accel=(0.5, 0.0, 0.0))
    client.wait_for(lambda: ep.snapshot()["control"][0] == "accel", 1.0)
    t0 = ep.snapshot()["t_s"]
    client.wait_for(lambda: ep.snapshot()["control"][0] == "hold", 5.0, what="GUID_TIMEOUT stop")
    assert ep.snapshot()["t_s"] - t0 == pytest.approx(3.0, abs=0.3)
    assert "timeout" in client.wait("STATUSTEXT", cond=lambda t: "timeout" in t.text).text


def test_set_mode_message_is_acked_and_other_systems_ignored(endpoint):
    ep, client = endpoint
    m = client.m
    client.wait_for(lambda: ep.snapshot()["t_s"] > 3.1, 5.0)
    client.link.mav.set_mode_send(1, m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, COPTER_MODES["LOITER"])
    ack = client.wait("COMMAND_ACK", cond=lambda a: a.command == 11)
    assert ack.result == m.MAV_RESULT_ACCEPTED and ep.snapshot()["mode"][0] == "LOITER"
    assert (ack.target_system, ack.target_component) == (255, 190)
    client.link.mav.command_long_send(2, 1, m.MAV_CMD_DO_SET_MODE, 0, 1, GUIDED, 0, 0, 0, 0, 0)
    client.wait("HEARTBEAT", 2.0)
    assert ep.snapshot()["mode"] == ["LOITER", "STABILIZE"]


def test_px4_offboard_needs_a_stream_and_fails_safe_without_one():
    ep, client = endpoint_and_client(n=1, autopilot="px4")
    m = client.m
    try:
        hb = client.wait("HEARTBEAT", 2.0)
        assert hb.autopilot == m.MAV_AUTOPILOT_PX4 and hb.custom_mode == PX4_MODES["HOLD"]
        assert client.command(1, m.MAV_CMD_DO_SET_MODE, 1, 6, 0) == m.MAV_RESULT_TEMPORARILY_REJECTED
        for _ in range(5):  # stream position setpoints, then OFFBOARD is accepted
            client.link.mav.set_position_target_local_ned_send(0, 1, 1, 1, 0x0DF8, 0, 0, -1.0, 0, 0, 0, 0, 0, 0, 0, 0)
        assert client.command(1, m.MAV_CMD_DO_SET_MODE, 1, 6, 0) == m.MAV_RESULT_ACCEPTED
        assert client.command(1, m.MAV_CMD_COMPONENT_ARM_DISARM, 1) == m.MAV_RESULT_ACCEPTED
        def climbed():  # armed in OFFBOARD: the streamed setpoint lifts it off
            client.link.mav.set_position_target_local_ned_send(0, 1, 1, 1, 0x0DF8, 0, 0, -1.0, 0, 0, 0, 0, 0, 0, 0, 0)
            return ep.snapshot()["pos_enu_m"][0][2] > 0.8

        client.wait_for(climbed, 6.0, what="offboard climb")
        assert ep.snapshot()["mode"][0] == "OFFBOARD"
        # the stream stops: after COM_OF_LOSS_T (1 s) PX4 fails safe to HOLD
        client.wait_for(lambda: ep.snapshot()["mode"][0] == "HOLD", 3.0, what="offboard loss failsafe")
        assert not ep.snapshot()["landed"][0]
    finally:
        client.close()
        ep.stop()
