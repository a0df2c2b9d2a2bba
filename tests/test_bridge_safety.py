"""Setpoint modes, the safety layer and the policy-reset hook of the bridge (issue 13): units against
ArduPilot's documented type_mask semantics and the measured stopping distances, then flights against the
simulated endpoint over real UDP sockets on 127.0.0.1 (a vehicle pushed outside the fence comes back, a
vehicle that ignores its hold is escalated, a vehicle that leaves and re-enters GUIDED begins a new flight).
Bounded in vehicle seconds on a shared PacedClock, every socket closed.
"""

from __future__ import annotations

import numpy as np
import pytest

from fb_helpers import TIME_SCALE, BridgeThread, bridge_config, easy_scene, greedy_onnx, start_endpoint, wait_for
from firmware_bridge import safety
from firmware_bridge.endpoint import COPTER_MODES, EndpointConfig
from firmware_bridge.fleet_sim import MotionConfig
from firmware_bridge.flightlog import read_flight_log
from firmware_bridge.link import mavlink_dialect
from firmware_bridge.setpoints import (MODE_TYPE_MASKS, TYPE_MASK_POSITION, TYPE_MASK_VELOCITY, SetpointBuilder,
                                       position_hold, velocity_hold)
from firmware_bridge.timebase import PacedClock
from flightgnn.config import load_world
from flightgnn.vehicle_model import ReferenceConfig


class ConstantPolicy:
    """The same acceleration ratio for every vehicle; records its reset_vehicles() calls."""

    metadata: dict = {}
    algorithm = "constant"

    def __init__(self, u):
        self.u, self.calls, self.resets = np.asarray(u, float), 0, []

    def __call__(self, obs):
        self.calls += 1
        return np.broadcast_to(self.u, (obs["ego"].shape[0], 3)).copy()

    def reset_vehicles(self, vehicles=None):
        self.resets.append(None if vehicles is None else list(vehicles))


def events(path, name=None):
    return [r for r in read_flight_log(path) if r["type"] == "event" and (name is None or r["event"] == name)]


# ----------------------------------------------------------------------------------------------- units


def _used(mask: int) -> dict[str, bool]:
    """Which fields a SET_POSITION_TARGET type_mask uses, from MAVLink's POSITION_TARGET_TYPEMASK bits."""
    m = mavlink_dialect()
    groups = {"position": (m.POSITION_TARGET_TYPEMASK_X_IGNORE, m.POSITION_TARGET_TYPEMASK_Y_IGNORE,
                           m.POSITION_TARGET_TYPEMASK_Z_IGNORE),
              "velocity": (m.POSITION_TARGET_TYPEMASK_VX_IGNORE, m.POSITION_TARGET_TYPEMASK_VY_IGNORE,
                           m.POSITION_TARGET_TYPEMASK_VZ_IGNORE),
              "accel": (m.POSITION_TARGET_TYPEMASK_AX_IGNORE, m.POSITION_TARGET_TYPEMASK_AY_IGNORE,
                        m.POSITION_TARGET_TYPEMASK_AZ_IGNORE)}
    out = {}
    for name, bits in groups.items():
        ignored = [bool(mask & b) for b in bits]
        assert len(set(ignored)) == 1, f"0x{mask:04X}: {name} axes partly ignored"
        out[name] = not ignored[0]
    assert not mask & m.POSITION_TARGET_TYPEMASK_FORCE_SET  # accelerations, never forces
    assert mask & m.POSITION_TARGET_TYPEMASK_YAW_IGNORE and mask & m.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
    return out


# ArduCopter GUIDED (mode_guided.cpp, handle_set_position_target_local_ned): the groups it flies
ARDUCOPTER_GROUPS = {(True, True, True): "PosVelAccel", (False, True, True): "VelAccel", (False, False, True): "Accel",
                     (True, False, False): "Pos", (False, True, False): "VelAccel (accel 0)"}


@pytest.mark.parametrize("mode, mask, used", [
    ("reference", 0x0C00, (True, True, True)), ("accel", 0x0C3F, (False, False, True)),
    ("velaccel", 0x0C07, (False, True, True))])
def test_each_mode_sends_what_its_type_mask_says(world, mode, mask, used):
    assert MODE_TYPE_MASKS[mode] == mask
    flags = _used(mask)
    assert (flags["position"], flags["velocity"], flags["accel"]) == used and used in ARDUCOPTER_GROUPS
    builder = SetpointBuilder(mode, world, 2, ReferenceConfig(), 2.5)
    sps, _ = builder.build(np.ones((2, 3)), np.zeros((2, 3)), np.zeros((2, 3)), np.array([True, False]))
    sp = sps[0]
    assert sp.type_mask == mask and sps[1] is None  # an inactive vehicle gets no control setpoint
    assert ((sp.pos_enu_m is not None), (sp.vel_enu_m_s is not None), (sp.accel_enu_m_s2 is not None)) == used


def test_hold_setpoints_are_velocity_or_position_only():
    for sp, used in ((velocity_hold(), (False, True, False)), (position_hold(np.ones(3)), (True, False, False))):
        flags = _used(sp.type_mask)
        assert (flags["position"], flags["velocity"], flags["accel"]) == used and used in ARDUCOPTER_GROUPS
    assert (velocity_hold().type_mask, position_hold(np.zeros(3)).type_mask) == (TYPE_MASK_VELOCITY, TYPE_MASK_POSITION)


def test_reference_velocity_is_clamped_to_the_speed_limit(world):
    builder = SetpointBuilder("reference", world, 1, ReferenceConfig(10.0, 10.0), 2.5)
    pos, vel = np.zeros((1, 3)), np.array([[3.0, -3.0, 0.5]])
    sps, anchored = builder.build(np.zeros((1, 3)), pos, vel, np.array([True]))
    assert anchored[0]
    np.testing.assert_allclose(sps[0].vel_enu_m_s, [2.5, -2.5, 0.5])
    assert safety.overspeed(vel[0], 2.5) and not safety.overspeed(np.array([2.4, -2.4, 2.4]), 2.5)


def test_fence_brakes_at_the_measured_stopping_distance():
    """At 2 m/s towards the fence the brake starts 1.63 m (+ the 0.1 m margin) out (SITL: 1.60 m to stop),
    not one step ahead; further out where the vehicle is still accelerating outward."""
    cfg = safety.SafetyConfig()
    lo, hi = np.full(3, -3.85), np.full(3, 3.85)
    d2 = float(safety.stopping_distance_m(2.0, cfg))
    assert d2 == pytest.approx(1.60, abs=0.05)
    vel, accel = np.array([2.0, -0.5, 0.0]), np.array([3.0, 1.0, 0.0])
    edge = hi[0] - d2 - cfg.brake_margin_m
    far, near = np.array([edge - 0.02, 0.0, 2.0]), np.array([edge + 0.02, 0.0, 2.0])
    a_far, axes_far = safety.fence_brake(far, vel, accel, lo, hi, 3.0, cfg)
    a_near, axes_near = safety.fence_brake(near, vel, accel, lo, hi, 3.0, cfg)
    np.testing.assert_array_equal(a_far, accel)
    assert not axes_far.any()
    np.testing.assert_array_equal(a_near, [-3.0, 1.0, 0.0])  # full braking on x only
    assert axes_near.tolist() == [True, False, False]
    speeding_up = safety.fence_brake(far, vel, accel, lo, hi, 3.0, cfg, measured_accel=np.array([2.0, 0.0, 0.0]))
    assert speeding_up[1].tolist() == [True, False, False]  # 2 m/s² outward: ~0.25 m more to stop
    slowing = safety.fence_brake(far, vel, accel, lo, hi, 3.0, cfg, measured_accel=np.array([-2.0, 0.0, 0.0]))
    assert not slowing[1].any()  # a deceleration is not counted on
    low = np.array([0.0, lo[1] + 0.05, 2.0])  # moving towards the low fence at 0.5 m/s: 0.28 m to stop
    assert safety.fence_brake(low, vel, accel, lo, hi, 3.0, cfg)[0][1] == 3.0
    np.testing.assert_allclose(safety.recovery_point(np.array([4.2, 0.0, -3.9]), lo, hi, 0.3), [3.55, 0.0, -3.55])
    assert safety.outside_m(np.array([4.2, 0.0, 1.0]), lo, hi) == pytest.approx(0.35)


def _model_hold_distance(axis: int, speed: float, accel: float) -> tuple[float, float, float]:
    """Fly the fitted ArduCopter response along `axis` at `speed` (still accelerating at `accel`, or
    cruising when 0), then a zero-velocity VelAccel target: (speed, its acceleration, distance to stop)."""
    from flightgnn.vehicle_model import ACCEL, VELACCEL, ArduCopterResponse

    dt, e = 0.0025, np.eye(3)[axis][None]
    r, w = ArduCopterResponse((1,), dt), np.array([True])
    pos, vel = np.zeros((1, 3)), np.zeros((1, 3))

    def fly(seconds, until=None):
        nonlocal pos, vel
        for _ in range(int(seconds / dt)):
            acc = r.step(pos, vel)
            pos, vel = pos + vel * dt + 0.5 * acc * dt * dt, vel + acc * dt
            if until is not None and until(vel[0, axis]):
                return

    r.reset(w, pos, vel)
    r.command(w, ACCEL, pos, vel, a_cmd=e * (accel or 1.0))
    fly(10.0, until=lambda v: v >= speed)
    if accel == 0.0:
        r.command(w, VELACCEL, pos, vel, v_cmd=e * speed)
        fly(3.0)
    v0, a0, x0 = float(vel[0, axis]), float(r.accel[0, axis]), float(pos[0, axis])
    r.command(w, VELACCEL, pos, vel, v_cmd=np.zeros((1, 3)))
    fly(6.0, until=lambda v: v <= 0.0)
    return v0, a0, float(pos[0, axis]) - x0


@pytest.mark.parametrize("axis", [0, 2])
def test_stopping_distance_matches_the_fitted_response_model(axis):
    """The brake's stopping law against the ArduCopter response fitted to the SITL traces: a zero-velocity
    hold from cruise and from still accelerating outward, horizontally and vertically — never short by
    more than 5 cm (the 0.1 m brake margin covers that; the SITL holds themselves are 0.68 / 1.60 m from
    1 / 2 m/s against the law's 0.65 / 1.63), never more than 0.2 m long."""
    cfg = safety.SafetyConfig()
    for speed, accel in [(0.5, 0.0), (1.0, 0.0), (2.0, 0.0), (0.3, 0.6), (0.8, 1.5), (1.5, 2.5)]:
        v, a, d = _model_hold_distance(axis, speed, accel)
        law = float(safety.stopping_distance_m(v, cfg, a, vertical=axis == 2))
        assert d - 0.05 <= law <= d + 0.2, (axis, v, a, d, law)


def test_the_fence_stop_zeroes_the_braked_axes_of_the_control_setpoint():
    """Braked axes: zero velocity and acceleration (VelAccel). The other horizontal axis keeps the control
    setpoint's velocity, its acceleration clipped (ArduCopter limits horizontal acceleration as a vector);
    the vertical axis keeps both unless it brakes itself."""
    from firmware_bridge.setpoints import (LATERAL_ACCEL_WHILE_BRAKING, TYPE_MASK_REFERENCE, TYPE_MASK_VEL_ACCEL,
                                           Setpoint, fence_stop)

    ref = Setpoint(TYPE_MASK_REFERENCE, np.ones(3), np.array([0.5, -1.2, 0.3]), np.array([1.0, 2.0, -0.5]))
    measured = np.array([0.4, -1.1, 0.2])
    sp = fence_stop(ref, measured, np.array([False, True, False]), 0.05)
    assert sp.type_mask == TYPE_MASK_VEL_ACCEL and sp.pos_enu_m is None
    assert _used(sp.type_mask) == {"position": False, "velocity": True, "accel": True}
    np.testing.assert_array_equal(sp.vel_enu_m_s, [0.5, 0.0, 0.3])
    np.testing.assert_array_equal(sp.accel_enu_m_s2, [min(1.0, LATERAL_ACCEL_WHILE_BRAKING), 0.0, -0.5])
    hard_sideways = Setpoint(TYPE_MASK_REFERENCE, np.ones(3), np.zeros(3), np.array([-3.0, 0.0, 0.0]))
    assert fence_stop(hard_sideways, measured, np.array([False, True, False]), 0.05).accel_enu_m_s2[0] == \
        -LATERAL_ACCEL_WHILE_BRAKING < 3.0
    up = fence_stop(ref, measured, np.array([False, False, True]), 0.05)  # only the vertical axis brakes
    np.testing.assert_array_equal(up.vel_enu_m_s, [0.5, -1.2, 0.0])
    np.testing.assert_array_equal(up.accel_enu_m_s2, [1.0, 2.0, 0.0])
    accel_only = fence_stop(Setpoint(0x0C3F, accel_enu_m_s2=np.array([1.0, 1.0, 1.0])), np.array([0.2, 0.9, 0.1]),
                            np.array([True, False, False]), 0.05)  # accel mode: measured velocity + a·dt
    np.testing.assert_allclose(accel_only.vel_enu_m_s, [0.0, 0.95, 0.15])
    np.testing.assert_array_equal(accel_only.accel_enu_m_s2, [0.0, min(1.0, LATERAL_ACCEL_WHILE_BRAKING), 1.0])


def test_measured_acceleration_uses_a_baseline_of_at_least_100_ms():
    from collections import deque

    from firmware_bridge.bridge import _measured_accel

    history = deque()
    rng = np.random.default_rng(0)
    for k in range(40):  # 20 Hz telemetry at 1.5 m/s² along x, with EKF-sized noise
        t_ms = 50 * k
        a = _measured_accel(history, t_ms, np.array([1.5 * t_ms / 1000, 0.0, 0.0]) + rng.normal(0, 0.005, 3))
        if k == 0:
            np.testing.assert_array_equal(a, 0.0)  # no baseline yet
    assert abs(a[0] - 1.5) < 0.2 and np.all(np.abs(a[1:]) < 0.2) and len(history) <= 4
    for k in range(10):  # the autopilot rebooted (no gap first): its clock starts again, and so does the history
        t_ms = 50 * k
        a = _measured_accel(history, t_ms, np.array([1.5 * t_ms / 1000, 0.0, 0.0]))
    assert len(history) <= 4 and a[0] == pytest.approx(1.5)
    np.testing.assert_array_equal(_measured_accel(history, 50 * 10 + 2000, np.zeros(3)), 0.0)  # a gap: stale


def test_a_braked_axis_stays_braked_until_the_vehicle_no_longer_moves_outward():
    """safety.hold_brake: braked at the last step and still moving towards that axis's nearer fence faster
    than brake_release_m_s -> full braking inward (-a_max near the high fence, +a_max near the low one)."""
    cfg = safety.SafetyConfig()
    lo, hi = np.full(3, -3.85), np.full(3, 3.85)
    policy = np.array([0.5, -0.5, 1.0])
    pos = np.array([3.0, -3.0, 2.0])  # near +x and -y
    before = np.array([True, True, False])
    a, axes = safety.hold_brake(policy, np.zeros(3, bool), before, pos, np.array([0.3, -0.3, 0.5]), lo, hi, 3.0, cfg)
    np.testing.assert_array_equal(a, [-3.0, 3.0, 1.0])
    assert axes.tolist() == [True, True, False]
    a, axes = safety.hold_brake(policy, np.zeros(3, bool), before, pos, np.array([0.05, 0.3, 0.5]), lo, hi, 3.0, cfg)
    np.testing.assert_array_equal(a, policy)  # slower than the release speed, or already going back in
    assert not axes.any()
    a, axes = safety.hold_brake(policy, np.zeros(3, bool), np.zeros(3, bool), pos, np.array([0.3, -0.3, 0.5]), lo,
                                hi, 3.0, cfg)
    np.testing.assert_array_equal(a, policy)  # nothing was braked: nothing to hold


def test_a_hold_without_progress_escalates_brake_then_the_final_mode():
    watch = safety.HoldWatch(safety.SafetyConfig(escalate_after_s=2.0, slow_m_s=0.3, final_mode="LOITER"))
    watch.start(0.0)
    assert [watch.update(t, 3.0, 0.0, False) for t in (0.5, 1.9)] == [None, None]
    assert watch.update(2.01, 3.0, 0.0, False) == "BRAKE"
    assert watch.update(3.0, 3.0, 0.0, False) is None
    assert watch.update(4.02, 3.0, 0.0, False) == "LOITER"
    assert watch.update(9.0, 3.0, 0.0, False) is None  # nothing after the final mode
    ok = safety.HoldWatch(safety.SafetyConfig())
    ok.start(0.0)
    assert all(ok.update(t, 3.0 - t, 0.0, False) is None for t in np.arange(0.0, 5.0, 0.05))  # it slows down
    recovering = safety.HoldWatch(safety.SafetyConfig())
    recovering.start(0.0)  # outside the fence and coming back: progress although it moves fast
    assert all(recovering.update(t, 2.0, 1.0 - 0.2 * t, True) is None for t in np.arange(0.0, 4.0, 0.05))
    away = safety.HoldWatch(safety.SafetyConfig())
    away.start(0.0)
    assert [away.update(t, 2.0, 0.5 + 0.2 * t, True) for t in (1.0, 2.1)] == [None, "BRAKE"]


# ----------------------------------------------------------------------------------------------- flights


@pytest.fixture
def clock():
    return PacedClock(TIME_SCALE)


@pytest.fixture
def flight(tmp_path):
    scene, scene_path = easy_scene(tmp_path)
    return scene, scene_path, greedy_onnx(tmp_path)


def _fence(bridge):
    return bridge.fence_lo.copy(), bridge.fence_hi.copy()


def test_a_vehicle_pushed_outside_the_fence_comes_back(tmp_path, flight, clock):
    scene, scene_path, policy_path = flight
    ep = start_endpoint(scene, 1, clock=clock, boot_delay_s=0.5)
    cfg = bridge_config(scene_path, policy_path, ep.vehicle_specs(), tmp_path, max_steps=140, geofence_margin_m=0.35)
    run = BridgeThread(cfg, policy=ConstantPolicy([0.0, 0.0, 0.0]), clock=clock).start()
    try:
        wait_for(lambda: run.bridge.steps > 10, 30.0, clock, what="control")
        lo, hi = _fence(run.bridge)
        ep.track_fence(lo, hi)
        with ep._lock:  # a gust: 0.2 m outside the fence on +x, still inside the arena
            ep.sim.pos[0, 0] = hi[0] + 0.2
        report = run.join(30.0)
        snap = ep.snapshot()
    finally:
        ep.stop()
    log = tmp_path / "flight.jsonl"
    holds = [e for e in events(log, "hold") if e["reason"] == "geofence"]
    margin = cfg.fence_recover_margin_m
    assert len(holds) == 1 and holds[0]["recover_to_enu_m"][0] == pytest.approx(hi[0] - margin, abs=1e-3)
    resumes = [e for e in events(log, "resume") if e["was"] == "geofence"]
    assert resumes and resumes[0]["t_s"] > holds[0]["t_s"]
    assert snap["max_outside_fence_s"][0] < 1.0 and report.exit_reason.startswith("max_steps")
    assert lo[0] <= snap["pos_enu_m"][0, 0] <= hi[0] - 0.1
    assert not events(log, "escalate")


def test_a_vehicle_that_ignores_its_hold_is_escalated(tmp_path, flight, clock):
    """The MAVProxy case of issue 13: GUIDED setpoints stop reaching the controller while it flies on;
    overspeed and geofence holds do not slow it, so the bridge switches it to BRAKE, which stops it."""
    scene, scene_path, policy_path = flight
    ep = start_endpoint(scene, 2, clock=clock, boot_delay_s=0.5)
    cfg = bridge_config(scene_path, policy_path, ep.vehicle_specs(), tmp_path, max_steps=200, hold_escalate_s=1.5)
    toward = np.sign(scene.targets_m[0] - scene.starts_m[0])
    run = BridgeThread(cfg, policy=ConstantPolicy(0.6 * toward), clock=clock).start()
    try:
        wait_for(lambda: run.bridge.steps > 8, 30.0, clock, what="control")
        ep.ignore_setpoints(0)  # from now on vehicle 0 flies its last target, accelerating
        wait_for(lambda: any(e["vehicle"] == "uav0" for e in events(tmp_path / "flight.jsonl", "escalate")), 15.0,
                 clock, what="escalation")
        wait_for(lambda: ep.snapshot()["mode"][0] == "BRAKE", 5.0, clock, what="BRAKE")
        wait_for(lambda: np.linalg.norm(ep.snapshot()["vel_enu_m_s"][0]) < 0.3, 10.0, clock, what="stopped")
        report = run.join(30.0)
        snap = ep.snapshot()
    finally:
        ep.stop()
    log = tmp_path / "flight.jsonl"
    esc = [e for e in events(log, "escalate") if e["vehicle"] == "uav0"]
    assert esc[0]["mode"] == "BRAKE" and esc[0]["reason"] in ("overspeed", "geofence")
    assert esc[0]["after_s"] >= 1.5 and esc[0]["speed_m_s"] > 0.3
    assert [e["reason"] for e in events(log, "hold") if e["vehicle"] == "uav0"][0] in ("overspeed", "geofence")
    assert snap["mode"] == ["BRAKE", "GUIDED"] and report.vehicles["uav0"]["escalations"] == 1
    assert not [e for e in events(log, "escalate") if e["vehicle"] == "uav1"]


def test_policy_state_resets_at_control_start_and_for_a_new_flight(tmp_path, flight, clock):
    scene, scene_path, policy_path = flight
    ep = start_endpoint(scene, 2, clock=clock, boot_delay_s=0.5)
    cfg = bridge_config(scene_path, policy_path, ep.vehicle_specs(), tmp_path, max_steps=120)
    policy = ConstantPolicy([0.0, 0.0, 0.0])
    run = BridgeThread(cfg, policy=policy, clock=clock).start()
    m = mavlink_dialect()
    try:
        wait_for(lambda: run.bridge.steps > 10, 30.0, clock, what="control")
        with ep._lock:  # the pilot takes vehicle 1 to LOITER ...
            ep._set_mode(ep.vehicles[1], m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, COPTER_MODES["LOITER"])
        wait_for(lambda: run.bridge.vehicles[1].hold_reason == "not_in_control_mode", 5.0, clock, what="LOITER seen")
        assert policy.resets == [None]
        with ep._lock:  # ... and gives it back
            ep._set_mode(ep.vehicles[1], m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, COPTER_MODES["GUIDED"])
        report = run.join(30.0)
    finally:
        ep.stop()
    assert policy.resets == [None, [1]]
    assert policy.calls == report.steps  # still one call per control step, for all vehicles
    resets = events(tmp_path / "flight.jsonl", "policy_reset")
    assert [(e["vehicles"], e["reason"]) for e in resets] == [(["uav0", "uav1"], "control_start"),
                                                             (["uav1"], "new_flight")]
    assert report.vehicles["uav1"]["flights"] == 2 and report.vehicles["uav0"]["flights"] == 1


def test_flights_through_the_arducopter_endpoint_stay_inside(tmp_path, flight, clock):
    """The fitted ArduCopter response in the endpoint (takeoff, GUIDED reference setpoints, holds): a
    greedy flight of 3 vehicles starts from rest at its start altitude (the takeoff settles first), loses
    nobody and no vehicle is outside the fence for 1 s (issue 13's bound). Usually nothing escalates; on a
    starved machine a hold can, and then the vehicle is in BRAKE with the event logged."""
    scene, scene_path, policy_path = flight
    ep = start_endpoint(scene, 3, clock=clock, boot_delay_s=0.5, motion=MotionConfig(vehicle_model="arducopter"))
    cfg = bridge_config(scene_path, policy_path, ep.vehicle_specs(), tmp_path, max_steps=160)
    try:
        run = BridgeThread(cfg, clock=clock).start()
        wait_for(lambda: run.bridge._active_since_s is not None, 40.0, clock, what="control start")
        ep.track_fence(*_fence(run.bridge))
        report = run.join(40.0)
        snap = ep.snapshot()
    finally:
        ep.stop()
    assert report.exit_reason == "max_steps (160) reached" and report.policy_errors == 0
    assert snap["max_outside_fence_s"].max() < 1.0
    first = next(r for r in read_flight_log(tmp_path / "flight.jsonl") if r["type"] == "step")
    assert np.linalg.norm(first["vel_enu_m_s"], axis=1).max() <= 0.15, first["vel_enu_m_s"]
    np.testing.assert_allclose(np.array(first["pos_enu_m"])[:, 2], scene.starts_m[:3, 2], atol=cfg.takeoff_tolerance_m + 0.02)
    escalated = {e["vehicle"] for e in events(tmp_path / "flight.jsonl", "escalate")}
    assert snap["armed"].all() and not snap["landed"].any()
    for name, mode in zip(["uav0", "uav1", "uav2"], snap["mode"]):
        assert mode == "GUIDED" or (mode == "BRAKE" and name in escalated), (name, mode, escalated)
    moved = np.linalg.norm(snap["pos_enu_m"] - scene.starts_m[:3], axis=1)
    assert moved.min() > 0.5  # they flew


def test_endpoint_config_refuses_an_unknown_vehicle_model():
    with pytest.raises(ValueError, match="vehicle_model"):
        EndpointConfig(motion=MotionConfig(vehicle_model="sitl"))
    assert load_world().uav.accel_max_m_s2 / load_world().uav.drag_1_s == 2.0  # the clamp's terminal speed


def test_a_vehicle_that_never_settles_after_takeoff_starts_after_the_settle_timeout(tmp_path, flight, clock):
    """The fleet waits for every vehicle to settle at its takeoff altitude; one that never gets slow enough
    (wind, a real airframe: here an unreachable settle speed) starts after takeoff_settle_timeout_s, with a
    settle_timeout warning in the flight log."""
    scene, scene_path, policy_path = flight
    ep = start_endpoint(scene, 2, clock=clock, boot_delay_s=0.5)
    cfg = bridge_config(scene_path, policy_path, ep.vehicle_specs(), tmp_path, max_steps=5,
                        takeoff_settle_speed_m_s=1e-9, takeoff_settle_timeout_s=0.5)
    try:
        report = BridgeThread(cfg, clock=clock).start().join(40.0)
    finally:
        ep.stop()
    assert report.exit_reason == "max_steps (5) reached"
    timeouts = events(tmp_path / "flight.jsonl", "settle_timeout")
    assert sorted(e["vehicle"] for e in timeouts) == ["uav0", "uav1"]
    assert all(e["after_s"] >= 0.5 for e in timeouts)
