"""The bridge daemon against the simulated endpoint, over real UDP sockets on 127.0.0.1 (DESIGN §8).

Flights run 4x faster than real time on one PacedClock shared by endpoint, relay and bridge (on a busy
machine they slow down instead of failing), bounded by max_steps and join timeouts in vehicle seconds; the
one flight with the bridge in another process runs both sides on wall-scaled clocks and asserts only what
does not depend on their timing. A greedy policy (written as an ONNX graph, no torch) flies an easy scene
on which greedy reaches every target in the environment.
"""

from __future__ import annotations

import os
import signal
import subprocess
import socket
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from fb_helpers import (TIME_SCALE, BridgeThread, Client, bridge_config, easy_scene, greedy_onnx, start_endpoint,
                        wait_for)
from firmware_bridge.bridge import Bridge
from firmware_bridge.setpoints import TYPE_MASK_ACCEL, TYPE_MASK_REFERENCE, TYPE_MASK_VEL_ACCEL, TYPE_MASK_VELOCITY
from firmware_bridge.config import BridgeConfigError, load_bridge_config, write_bridge_config
from firmware_bridge.flightlog import flight_metrics, read_flight_log
from firmware_bridge.frames import enu_to_ned
from firmware_bridge.link import mavlink_dialect
from firmware_bridge.relay import TO_CLIENT, TO_SERVER, LossyRelay
from firmware_bridge.timebase import PacedClock
from flightgnn.dynamics import control_step, velocity_after
from flightgnn.metrics import METRIC_KEYS

REPO = Path(__file__).resolve().parents[1]


class ConstantPolicy:
    """The same acceleration ratio for every vehicle; `fail` makes chosen calls raise or return NaN."""

    metadata: dict = {}
    algorithm = "constant"

    def __init__(self, u, fail=None):
        self.u, self.fail, self.calls = np.asarray(u, float), fail or {}, 0

    def __call__(self, obs):
        self.calls += 1
        mode = self.fail.get(self.calls)
        if mode == "raise":
            raise RuntimeError("onnxruntime died")
        u = np.broadcast_to(self.u, (obs["ego"].shape[0], 3)).copy()
        if mode == "nan":
            u[0] = np.nan
        return u


@pytest.fixture
def flight(tmp_path):
    """scene, its path, and the greedy ONNX policy."""
    scene, scene_path = easy_scene(tmp_path)
    return scene, scene_path, greedy_onnx(tmp_path)


@pytest.fixture
def clock():
    """The flight's clock: endpoint, relay and bridge in this process share it."""
    return PacedClock(TIME_SCALE)


def relayed(ep, clock=None, **relay):
    """A LossyRelay in front of every vehicle of `ep`, and the vehicle specs that talk through it."""
    relay = LossyRelay([("127.0.0.1", p) for p in ep.ports], clock=clock, **relay).start()
    specs = ep.vehicle_specs()
    for spec, port in zip(specs, relay.ports):
        spec["connection"] = f"udpout:127.0.0.1:{port}"
    return relay, specs


def records(path, kind):
    return [r for r in read_flight_log(path) if r["type"] == kind]


def decode(datagrams):
    parser = mavlink_dialect().MAVLink(None)
    parser.robust_parsing = True
    out = []
    for data in datagrams:
        out += [m for m in (parser.parse_buffer(bytearray(data)) or []) if m.get_type() != "BAD_DATA"]
    return out


# ----------------------------------------------------------------------------------------------- config


def _write(tmp_path, text):
    path = tmp_path / "bridge.toml"
    path.write_text(text)
    return path


GOOD = """
[bridge]
scene = "scene.xml"
policy = "greedy.onnx"
{bridge_extra}
[[vehicle]]
connection = "udpout:127.0.0.1:14550"
sysid = 1
{vehicle_extra}
"""


@pytest.mark.parametrize("bridge_extra, vehicle_extra, message", [
    ("rate_hz = 'fast'", "", r"bridge\.rate_hz must be a number > 0, got 'fast'"),
    ("setpoint_mode = 'jerk'", "", r"bridge\.setpoint_mode must be one of \['reference', 'accel', 'velaccel'\]"),
    ("autopilot = 'inav'", "", r"bridge\.autopilot must be one of"),
    ("stale_telemetry_s = -1", "", r"bridge\.stale_telemetry_s must be a number > 0"),
    ("arm = 1", "", r"bridge\.arm must be true or false"),
    ("bogus = 3", "", r"bridge: unknown field\(s\) \['bogus'\]"),
    ("", "sysid = 300", r"vehicle\[0\]\.sysid must be an integer in 1\.\.255, got 300"),
    ("", "origin_enu_m = [1, 2]", r"vehicle\[0\]\.origin_enu_m must be 3 numbers"),
    ("", "target_enu_m = [9, 0, 1]", r"vehicle\[0\]\.target_enu_m \[9\.0, 0\.0, 1\.0\] is outside the scene's arena"),
    ("", "takeoff_alt_m = 0", r"vehicle\[0\]\.takeoff_alt_m must be a number > 0"),
    ("", "colour = 'red'", r"vehicle\[0\]: unknown field\(s\) \['colour'\]"),
])
def test_bad_values_name_their_field(tmp_path, flight, bridge_extra, vehicle_extra, message):
    text = GOOD.format(bridge_extra=bridge_extra, vehicle_extra=vehicle_extra).replace("sysid = 1\nsysid", "sysid")
    if "sysid = 300" in vehicle_extra:
        text = text.replace("sysid = 1\n", "")
    with pytest.raises(BridgeConfigError, match=message):
        load_bridge_config(_write(tmp_path, text))


def test_structural_errors_name_what_is_missing(tmp_path, flight):
    with pytest.raises(BridgeConfigError, match="malformed TOML"):
        load_bridge_config(_write(tmp_path, "[bridge\nscene = 1"))
    with pytest.raises(BridgeConfigError, match=r"bridge\.policy is required"):
        load_bridge_config(_write(tmp_path, '[bridge]\nscene = "scene.xml"\n[[vehicle]]\nconnection="udp:x:1"\nsysid=1'))
    with pytest.raises(BridgeConfigError, match=r"vehicle\[0\]\.connection is required"):
        load_bridge_config(_write(tmp_path, GOOD.format(bridge_extra="", vehicle_extra="").replace(
            'connection = "udpout:127.0.0.1:14550"\n', "")))
    with pytest.raises(BridgeConfigError, match=r"at least one \[\[vehicle\]\]"):
        load_bridge_config(_write(tmp_path, '[bridge]\nscene = "scene.xml"\npolicy = "greedy.onnx"\n'))
    two = GOOD.format(bridge_extra="", vehicle_extra="") + '[[vehicle]]\nconnection = "udpout:127.0.0.1:1"\nsysid = 1\n'
    with pytest.raises(BridgeConfigError, match=r"vehicle\[1\]\.sysid = 1 repeats vehicle\[0\]\.sysid"):
        load_bridge_config(_write(tmp_path, two))
    with pytest.raises(BridgeConfigError, match="scene file not found"):
        load_bridge_config(_write(tmp_path, GOOD.format(bridge_extra="", vehicle_extra="").replace("scene.xml", "no.xml")))


def test_defaults_and_scene_targets(tmp_path, flight):
    scene = flight[0]
    cfg = load_bridge_config(_write(tmp_path, GOOD.format(bridge_extra="", vehicle_extra="")))
    assert (cfg.rate_hz, cfg.setpoint_mode, cfg.source_component, cfg.autopilot) == (20.0, "reference", 191,
                                                                                      "ardupilot")
    np.testing.assert_array_equal(cfg.vehicles[0].target_enu_m, scene.targets_m[0])  # vehicle i -> target i
    assert cfg.scene == (tmp_path / "scene.xml").resolve() and cfg.vehicles[0].source_system == 1


def test_cli_reports_the_bad_field(tmp_path, flight, capsys):
    from flightgnn.cli import main

    path = _write(tmp_path, GOOD.format(bridge_extra="rate_hz = 0", vehicle_extra=""))
    assert main(["bridge", "--config", str(path)]) == 2
    assert "bridge.rate_hz must be a number > 0, got 0" in capsys.readouterr().err


def test_example_config_loads():
    cfg = load_bridge_config(REPO / "firmware_bridge" / "examples" / "bridge.toml")
    assert len(cfg.vehicles) == 5 and cfg.vehicles[4].connection.endswith(":14554")


# ----------------------------------------------------------------------------------------------- wire format


def _exit_holds_relayed(relay, vehicle: int = 0, count: int = 3) -> bool:
    up = decode(d for i, direction, d in list(relay.recorded) if i == vehicle and direction == TO_SERVER)
    sp = [x for x in up if x.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
    return len(sp) >= count and all(x.type_mask == TYPE_MASK_VELOCITY for x in sp[-count:])


@pytest.mark.parametrize("mode", ["reference", "accel", "velaccel"])
def test_setpoints_on_the_wire(tmp_path, flight, clock, mode):
    """Commands go to the autopilot's component from its heartbeat (7 here); setpoints carry frame 1, the
    mode's type_mask, the target ids and, in NED, what the model of DESIGN §3 does: its net acceleration
    (accel), its velocity one step ahead and the net acceleration there (velaccel), or the reference
    trajectory's position, velocity and net acceleration (reference); mode and arming wait for the first
    position."""
    scene, scene_path, policy_path = flight
    ep = start_endpoint(scene, 2, clock=clock, component_id=7, boot_delay_s=1.0)
    relay, specs = relayed(ep, clock, record=True)
    cfg = bridge_config(scene_path, policy_path, specs, tmp_path, max_steps=20, setpoint_mode=mode)
    u = np.array([0.5, -0.25, 0.1])
    try:
        report = BridgeThread(cfg, policy=ConstantPolicy(u), clock=clock).start().join(30.0)
        # the exit holds are the bridge's last datagrams: let the relay forward them before it stops
        wait_for(lambda: _exit_holds_relayed(relay), 3.0, clock, what="exit holds through the relay")
    finally:
        relay.stop()
        ep.stop()
    assert report.steps == 20
    up = decode(d for i, direction, d in relay.recorded if i == 0 and direction == TO_SERVER)
    m = mavlink_dialect()
    heartbeats = [x for x in up if x.get_type() == "HEARTBEAT"]
    assert heartbeats and all((h.type, h.get_srcComponent()) == (m.MAV_TYPE_ONBOARD_CONTROLLER, 191) for h in heartbeats)
    commands = [x for x in up if x.get_type() == "COMMAND_LONG"]
    assert {c.command for c in commands} >= {m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAV_CMD_DO_SET_MODE,
                                             m.MAV_CMD_COMPONENT_ARM_DISARM, m.MAV_CMD_NAV_TAKEOFF}
    assert all((c.target_system, c.target_component) == (1, 7) for c in commands)
    interval = next(c for c in commands if c.command == m.MAV_CMD_SET_MESSAGE_INTERVAL)
    assert (interval.param1, interval.param2) == (32, 50_000)
    # GUIDED is asked for only after the first LOCAL_POSITION_NED came back (boot_delay_s = 1)
    first_mode = next(k for k, (i, d, data) in enumerate(relay.recorded) if i == 0 and d == TO_SERVER and
                      any(getattr(x, "command", None) == m.MAV_CMD_DO_SET_MODE for x in decode([data])))
    first_pos = next(k for k, (i, d, data) in enumerate(relay.recorded) if i == 0 and d == TO_CLIENT and
                     any(x.get_type() == "LOCAL_POSITION_NED" for x in decode([data])))
    assert first_pos < first_mode
    mode_cmd = next(c for c in commands if c.command == m.MAV_CMD_DO_SET_MODE)
    assert (mode_cmd.param1, mode_cmd.param2) == (m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4)  # GUIDED
    setpoints = [x for x in up if x.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
    control = [s for s in setpoints if s.type_mask != TYPE_MASK_VELOCITY]  # not the exit holds
    assert len(control) >= 15
    want_mask = {"reference": TYPE_MASK_REFERENCE, "accel": TYPE_MASK_ACCEL, "velaccel": TYPE_MASK_VEL_ACCEL}[mode]
    for s in control:
        assert (s.coordinate_frame, s.type_mask, s.target_system, s.target_component) == (1, want_mask, 1, 7)
    assert [s.type_mask for s in setpoints[-3:]] == [TYPE_MASK_VELOCITY] * 3  # the hold at exit
    steps = records(tmp_path / "flight.jsonl", "step")
    a = 3.0 * u  # a_max = 3: (1.5, -0.75, 0.3) ENU
    origin = np.array(cfg.vehicles[0].origin_enu_m)
    ref_p = ref_v = None
    for s, step in zip(control, steps):
        v0, p0 = np.array(step["vel_enu_m_s"][0]), np.array(step["pos_enu_m"][0])
        if mode == "accel":  # the net acceleration that brings v to the model's velocity one step later
            want_a = (velocity_after(v0, a, 0.01, 1.5, 5) - v0) / 0.05
            np.testing.assert_allclose([s.afx, s.afy, s.afz], enu_to_ned(want_a), atol=2e-4)
            # = a − k·v to first order in k·Δt: within k·Δt·|a − k·v| of it (Δt = 0.05 s)
            np.testing.assert_allclose(want_a, a - 1.5 * v0, atol=1.5 * 0.05 * (np.abs(a) + 1.5 * np.abs(v0)).max())
        elif mode == "velaccel":
            v_next = velocity_after(v0, a, 0.01, 1.5, 5)
            np.testing.assert_allclose([s.vx, s.vy, s.vz], enu_to_ned(v_next), atol=2e-4)
            np.testing.assert_allclose([s.afx, s.afy, s.afz], enu_to_ned(a - 1.5 * v_next), atol=2e-4)
        else:  # reference: the model integrated from its own state (anchored at the first step)
            if ref_p is None:
                ref_p, ref_v = p0, v0
            np.testing.assert_allclose([s.x, s.y, s.z], enu_to_ned(ref_p - origin), atol=2e-4)
            np.testing.assert_allclose([s.vx, s.vy, s.vz], enu_to_ned(ref_v), atol=2e-4)
            np.testing.assert_allclose([s.afx, s.afy, s.afz], enu_to_ned(a - 1.5 * ref_v), atol=2e-4)
            assert not any(step["reanchored"]) or step is steps[0]
            ref_p, ref_v = control_step(ref_p, ref_v, a, 0.01, 1.5, 5)


# ----------------------------------------------------------------------------------------------- flights


def test_five_vehicles_fly_to_their_targets(tmp_path, flight, clock):
    scene, scene_path, policy_path = flight
    ep = start_endpoint(scene, clock=clock, boot_delay_s=0.5)
    cfg = bridge_config(scene_path, policy_path, ep.vehicle_specs(), tmp_path, max_steps=250)
    try:
        report = BridgeThread(cfg, clock=clock).start().join(40.0)
        metrics = ep.metrics()
    finally:
        ep.stop()
    assert report.exit_reason == "max_steps (250) reached" and report.policy_errors == 0
    assert metrics["arrival_rate"] == 1.0, metrics  # every UAV reached its target
    assert set(METRIC_KEYS) <= set(metrics) and metrics["episodes"] == 1
    assert report.latency_ms["count"] >= 5 * 240
    from_log = flight_metrics(tmp_path / "flight.jsonl")
    assert from_log["arrival_rate"] == 1.0
    assert from_log["avg_reward"] == pytest.approx(metrics["avg_reward"], rel=0.05)
    summary = records(tmp_path / "flight.jsonl", "summary")[-1]
    assert summary["steps"] == 250


def test_faults_hold_the_affected_vehicle_and_recover(tmp_path, flight, clock):
    """10 % loss both ways, 200 ms delay bursts, garbage into every port, and one vehicle that stops
    transmitting for 3 s: the bridge keeps flying, holds that vehicle (telemetry stale, then heartbeat lost),
    and resumes it when it is back. The heartbeat timeout (2.5 s at 1 Hz) takes two lost heartbeats in a
    row, as a real link's would: one is 10 % loss, not an outage."""
    scene, scene_path, policy_path = flight
    lost = int(np.argmin(np.linalg.norm(scene.targets_m - scene.starts_m, axis=1)))  # the shortest flight
    ep = start_endpoint(scene, clock=clock, boot_delay_s=0.5)
    relay, specs = relayed(ep, clock, loss=0.10, seed=1)
    cfg = bridge_config(scene_path, policy_path, specs, tmp_path, max_steps=250, heartbeat_timeout_s=2.5,
                        command_retries=12)
    rng = np.random.default_rng(0)
    junk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    run = BridgeThread(cfg, clock=clock).start()
    try:
        wait_for(lambda: run.bridge._active_since_s is not None, 20.0, clock, what="control start")
        t0 = ep.snapshot()["t_s"]

        def at(t_s):  # wait until vehicle time t0 + t_s, throwing garbage at every port meanwhile
            while ep.snapshot()["t_s"] < t0 + t_s:
                i = int(rng.integers(len(specs)))
                relay.inject_garbage(i, TO_SERVER if rng.random() < 0.5 else TO_CLIENT, int(rng.integers(1, 300)))
                junk.sendto(rng.bytes(int(rng.integers(1, 300))), ("127.0.0.1", ep.ports[i]))
                junk.sendto(rng.bytes(40), run.bridge.vehicles[i].link.local_address)
                time.sleep(0.01)
                assert run.alive

        at(0.5)
        relay.delay_burst(0.2, 1.0)  # 200 ms for 1 s
        at(1.5)
        ep.silence(lost, 3.0)
        at(4.4)
        silenced = ep.snapshot()
        relay.delay_burst(0.2, 1.0)
        report = run.join(40.0)
        metrics = ep.metrics()
    finally:
        junk.close()
        relay.stop()
        ep.stop()
    name = specs[lost]["name"]
    assert report.exit_reason == "max_steps (250) reached"
    assert np.linalg.norm(silenced["vel_enu_m_s"][lost]) < 0.3  # held: the hold setpoints still reach it
    assert silenced["control"][lost] == "velaccel"
    holds = [r for r in records(tmp_path / "flight.jsonl", "event") if r["event"] in ("hold", "resume")]
    mine = [(r["event"], r.get("reason")) for r in holds if r["vehicle"] == name]
    # the link loss holds it; which detector fires first is a race under load (both usually do)
    assert {("hold", "stale_telemetry"), ("hold", "heartbeat_lost")} & set(mine), mine
    assert mine[-2:] == [("resume", None), ("hold", "shutdown")]  # it came back and flew on
    # loss and delay alone do not ground the fleet: the others hold for a few steps at most (~1 % idle)
    others_held = [h for s in records(tmp_path / "flight.jsonl", "step") for i, h in enumerate(s["hold"]) if i != lost]
    assert sum(h is not None for h in others_held) < 0.1 * len(others_held), [h for h in others_held if h]
    assert metrics["arrival_rate"] >= 0.8 and ep.flight_stats().arrived[0, lost]
    assert sum(s["bad_data"] for s in report.link_stats.values()) > 0
    assert relay.counts["dropped"] > 50 and relay.counts["delayed"] > 0


def test_a_dead_or_nan_policy_holds_and_recovers(tmp_path, flight, clock):
    scene, scene_path, policy_path = flight
    ep = start_endpoint(scene, 2, clock=clock, boot_delay_s=0.5)
    cfg = bridge_config(scene_path, policy_path, ep.vehicle_specs(), tmp_path, max_steps=40)
    fail = {**{k: "raise" for k in range(10, 16)}, 25: "nan"}
    try:
        report = BridgeThread(cfg, policy=ConstantPolicy([0.1, 0.0, 0.0], fail), clock=clock).start().join(30.0)
    finally:
        ep.stop()
    assert report.policy_errors == 6 and report.steps == 40
    steps = records(tmp_path / "flight.jsonl", "step")
    held = [s["hold"] for s in steps]
    assert all(h == ["policy_error", "policy_error"] for h in held[9:15])
    assert held[24] == ["policy_nan", None] and held[25] == [None, None] and held[16] == [None, None]
    assert steps[9]["accel_enu_m_s2"] == [None, None] and steps[16]["accel_enu_m_s2"][0] is not None


def test_signed_links_ignore_spoofed_traffic(tmp_path, flight, clock):
    scene, scene_path, policy_path = flight
    key = os.urandom(32)
    (tmp_path / "key.bin").write_bytes(key)
    ep = start_endpoint(scene, clock=clock, boot_delay_s=0.5, signing_key=key)
    cfg = bridge_config(scene_path, policy_path, ep.vehicle_specs(), tmp_path, max_steps=250,
                        signing={"key_file": "key.bin", "link_id": 3})
    run = BridgeThread(cfg, clock=clock).start()
    m = mavlink_dialect()
    attackers = [Client(ep.ports[0], sysid=255, compid=190),  # unsigned
                 Client(ep.ports[0], sysid=255, compid=190, signing_key=os.urandom(32))]  # wrong key
    spoof_ned = np.array([3.5, 3.5, -3.9])
    try:
        wait_for(lambda: run.bridge._active_since_s is not None, 20.0, clock, what="control start")
        bridge_addr = run.bridge.vehicles[0].link.local_address
        for k in range(40):
            for a in attackers:
                # to the bridge: LOCAL_POSITION_NED "from" vehicle 1's autopilot, far away and newer
                a.spoof(m.MAVLink_local_position_ned_message(4_000_000_000 + k, *spoof_ned, 0, 0, 0), bridge_addr)
                # to the autopilot: land, disarm, and a full-throttle setpoint
                a.link.mav.set_mode_send(1, m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 9)
                a.link.mav.command_long_send(1, 1, m.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0)
                a.link.mav.command_long_send(1, 1, m.MAV_CMD_DO_SET_MODE, 0, 1, 9, 0, 0, 0, 0, 0)
                a.link.mav.set_position_target_local_ned_send(0, 1, 1, 1, TYPE_MASK_ACCEL, 0, 0, 0, 0, 0, 0,
                                                              3.0, 3.0, 3.0, 0, 0)
            time.sleep(0.02)
        snap = ep.snapshot()
        report = run.join(40.0)
        metrics = ep.metrics()
    finally:
        for a in attackers:
            a.close()
        ep.stop()
    assert snap["mode"][0] == "GUIDED" and snap["armed"][0]
    assert metrics["arrival_rate"] == 1.0  # nobody moved vehicle 0
    spoof_enu = np.array(cfg.vehicles[0].origin_enu_m) + np.array([spoof_ned[1], spoof_ned[0], -spoof_ned[2]])
    seen = np.array([s["pos_enu_m"][0] for s in records(tmp_path / "flight.jsonl", "step")])
    assert np.linalg.norm(seen - spoof_enu, axis=1).min() > 1.0  # the bridge's picture never jumped
    bridge_link, ep_link = report.link_stats["uav0"], snap["link_stats"][0]
    assert bridge_link["unsigned_rejected"] >= 40 and bridge_link["bad_signature"] >= 40
    assert ep_link["unsigned_rejected"] >= 100 and ep_link["bad_signature"] >= 100
    assert snap["setpoints_accepted"][0] > 0


def test_without_signing_the_same_spoofs_would_work(tmp_path, flight, clock):
    """The control case of the test above: the spoofs are effective when nothing is signed."""
    scene, scene_path, policy_path = flight
    ep = start_endpoint(scene, 1, clock=clock, boot_delay_s=0.0)
    cfg = bridge_config(scene_path, policy_path, ep.vehicle_specs(), tmp_path)
    bridge = Bridge(cfg, policy=ConstantPolicy([0, 0, 0]))
    attacker = Client(ep.ports[0])
    m = mavlink_dialect()
    try:
        # a udpout socket is bound on its first send: say hello so the bridge has an address to spoof
        bridge.vehicles[0].link.mav.heartbeat_send(m.MAV_TYPE_ONBOARD_CONTROLLER, m.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        spoof = m.MAVLink_local_position_ned_message(4_000_000_000, 3.5, 3.5, -3.9, 0, 0, 0)
        attacker.spoof(spoof, bridge.vehicles[0].link.local_address)
        wait_for(lambda: bridge.poll_links() or bridge.vehicles[0].pos_enu_m is not None, 2.0, clock)
        np.testing.assert_allclose(bridge.vehicles[0].pos_ned_m, [3.5, 3.5, -3.9], atol=1e-5)
        attacker.link.mav.set_mode_send(1, m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 9)
        wait_for(lambda: ep.snapshot()["mode"][0] == "LAND", 2.0, clock, what="spoofed LAND")
    finally:
        bridge._close_links()
        attacker.close()
        ep.stop()


SIGTERM_SCALE = 2.0  # that bridge runs in another process: both sides on wall-scaled clocks, with margin


def test_sigterm_holds_every_vehicle_and_exits_cleanly(tmp_path, flight):
    """`flightgnn bridge` in its own process: on SIGTERM it sends every vehicle the velocity hold (seen on the
    wire, through a relay), logs the exit and exits 0; the vehicles stop."""
    scene, scene_path, policy_path = flight
    ep = start_endpoint(scene, 3, time_scale=SIGTERM_SCALE, boot_delay_s=0.5)
    relay, specs = relayed(ep, record=True)
    log_path = tmp_path / "flight.jsonl"
    config = write_bridge_config(tmp_path / "bridge.toml", scene_path, policy_path, specs,
                                 time_scale=SIGTERM_SCALE, flight_log=str(log_path))
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-m", "flightgnn.cli", "bridge", "--config", str(config)],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_for(lambda: log_path.exists() and any(r.get("event") == "control_start" for r in read_flight_log(log_path)),
                 120.0, ep.clock, what="control start in the subprocess (its imports included)")
        wait_for(lambda: len(records(log_path, "step")) > 20, 10.0, ep.clock, what="20 control steps")
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=60)
        assert proc.returncode == 0, err[-2000:]
        assert "SIGTERM" in out
        exit_event = [r for r in records(log_path, "event") if r["event"] == "exit"][-1]
        assert exit_event["reason"] == "SIGTERM" and len(exit_event["held"]) == 3
        assert records(log_path, "summary")[-1]["exit_reason"] == "SIGTERM"
        wait_for(lambda: all(_exit_holds_relayed(relay, i) for i in range(3)), 5.0, ep.clock, what="exit holds")
        wait_for(lambda: np.linalg.norm(ep.snapshot()["vel_enu_m_s"], axis=1).max() < 0.2, 10.0, ep.clock,
                 what="stopped")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        relay.stop()
        ep.stop()


def test_px4_offboard_flight_streams_before_switching(tmp_path, flight, clock):
    scene, scene_path, policy_path = flight
    ep = start_endpoint(scene, 2, clock=clock, boot_delay_s=0.5, autopilot="px4")
    relay, specs = relayed(ep, clock, record=True)
    cfg = bridge_config(scene_path, policy_path, specs, tmp_path, max_steps=120, autopilot="px4")
    try:
        report = BridgeThread(cfg, clock=clock).start().join(40.0)
        snap = ep.snapshot()
    finally:
        relay.stop()
        ep.stop()
    assert report.steps == 120 and snap["mode"] == ["OFFBOARD", "OFFBOARD"]
    m = mavlink_dialect()
    up = decode(d for i, direction, d in relay.recorded if i == 0 and direction == TO_SERVER)
    kinds = [(x.get_type(), getattr(x, "command", None)) for x in up]
    switch = kinds.index(("COMMAND_LONG", m.MAV_CMD_DO_SET_MODE))
    assert sum(k == ("SET_POSITION_TARGET_LOCAL_NED", None) for k in kinds[:switch]) >= 10  # >= 0.5 s at 20 Hz
    assert ("COMMAND_LONG", m.MAV_CMD_NAV_TAKEOFF) not in kinds  # PX4: takeoff by setpoint
    assert all(z > 0.5 for z in snap["pos_enu_m"][:, 2])


def test_runtime_path_never_imports_torch(tmp_path):
    code = ("import sys\n"
            "import firmware_bridge.bridge, firmware_bridge.endpoint, firmware_bridge.policy_runtime\n"
            "import firmware_bridge.relay, firmware_bridge.flightlog, firmware_bridge.scripted_policy\n"
            "import flightgnn.cli.bridge_cmd, flightgnn.cli.endpoint_cmd\n"
            f"p = firmware_bridge.scripted_policy.write_greedy_policy({str(tmp_path / 'g.onnx')!r})\n"
            "firmware_bridge.policy_runtime.OnnxPolicy(p)\n"
            "assert 'torch' not in sys.modules, 'torch was imported'\n"
            "print('ok')\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         env={**os.environ, "PYTHONPATH": str(REPO)})
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-2000:]
