"""Helpers of the MAVLink tests (test_endpoint, test_bridge): real UDP sockets on 127.0.0.1, bounded waits.

Flights in one process run on a `PacedClock` shared by endpoint, relay and bridge, so a busy machine slows
a flight down instead of failing it, and every wait here is bounded in that clock's vehicle seconds (with
a wall limit only against a clock that stopped). `EASY_SEED` is an easy scene on which the greedy law
brings all five UAVs to their targets in the environment (seed 16: all arrive, one collision), so the
bridge tests have a policy that can succeed.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

from firmware_bridge.bridge import Bridge
from firmware_bridge.config import bridge_config_from_dict
from firmware_bridge.endpoint import EndpointConfig, SimulatedEndpoint
from firmware_bridge.link import MavLink, mavlink_dialect
from firmware_bridge.scripted_policy import write_greedy_policy
from firmware_bridge.timebase import ScaledClock
from flightgnn.scene import generate_scene

EASY_SEED = 16
TIME_SCALE = 4.0  # vehicle seconds per wall second in the flight tests (idle; slower when the machine is busy)
POLL_S = 0.02  # vehicle seconds between two looks at a condition
WALL_LIMIT_S = 300.0  # no wait outlasts this, even on a clock that stopped (a loop that never came back)


def easy_scene(tmp_path: Path, seed: int = EASY_SEED):
    scene = generate_scene("easy", seed=seed)
    path = scene.save(tmp_path / "scene.xml")
    return scene, path


def greedy_onnx(tmp_path: Path) -> Path:
    return write_greedy_policy(tmp_path / "greedy.onnx")


def start_endpoint(scene, n=None, clock=None, **config) -> SimulatedEndpoint:
    config.setdefault("base_port", 0)
    config.setdefault("time_scale", clock.time_scale if clock is not None else TIME_SCALE)
    return SimulatedEndpoint(scene, n, EndpointConfig(**config), clock=clock).start()


def bridge_config(scene_path: Path, policy_path: Path, specs: list[dict], tmp_path: Path, signing: dict | None = None,
                  **bridge):
    bridge.setdefault("time_scale", TIME_SCALE)
    bridge.setdefault("setup_timeout_s", 60.0)
    bridge.setdefault("flight_log", str(tmp_path / "flight.jsonl"))
    data = {"bridge": {"scene": str(scene_path), "policy": str(policy_path), **bridge},
            "vehicle": [{k: v for k, v in s.items() if v is not None} for s in specs]}
    if signing:
        data["signing"] = signing
    return bridge_config_from_dict(data, base_dir=tmp_path, source="test-bridge.toml")


class BridgeThread:
    """Bridge.run() in a thread; `join()` returns its report or re-raises its error."""

    def __init__(self, config, policy=None, clock=None):
        self.bridge = Bridge(config, policy=policy, clock=clock)
        self.report = None
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        try:
            self.report = self.bridge.run()
        except BaseException as e:  # surfaced by join()
            self.error = e

    def start(self) -> "BridgeThread":
        self._thread.start()
        return self

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def join(self, timeout_s: float):
        """run()'s report (or its error re-raised) within `timeout_s` vehicle seconds."""
        try:
            wait_for(lambda: not self.alive, timeout_s, self.bridge.clock, what="the bridge to finish")
        except AssertionError:
            self.bridge.stop("test timeout")
            self._thread.join(5.0)
            raise
        if self.error is not None:
            raise self.error
        return self.report


def wait_for(predicate, timeout_s: float, clock, what: str = "condition", loop=None):
    """predicate()'s first true value, within `timeout_s` vehicle seconds of `clock`.

    loop: the caller's own loop on that clock (a Client that takes part in it); without one the caller
    only watches, sleeping in wall time between looks."""
    deadline, wall_deadline = clock.now() + timeout_s, time.monotonic() + WALL_LIMIT_S
    while True:
        value = predicate()
        if value:
            return value
        now = clock.now()
        if now >= deadline:
            raise AssertionError(f"timed out after {timeout_s} s (vehicle time) waiting for {what}")
        if time.monotonic() > wall_deadline:
            raise AssertionError(f"{WALL_LIMIT_S} s of wall time waiting for {what}: the clock stopped at {now:.2f} s")
        if loop is not None:
            loop.wait(min(deadline, now + POLL_S))
        else:
            time.sleep(clock.wall(POLL_S))


class Client:
    """A raw MAVLink client (a GCS or an attacker) on one endpoint port, for protocol tests.

    clock: the endpoint's PacedClock for a client that is one side of the protocol: from here to close()
    the calling thread takes part in that clock (vehicle time waits for it, as for the endpoint), so it must
    wait only through `wait` / `wait_for` and be closed before the endpoint stops. None: wall time, and
    the client never holds the clock back (an attacker beside a flight)."""

    def __init__(self, port: int, sysid: int = 255, compid: int = 190, signing_key: bytes | None = None,
                 clock=None):
        self.link = MavLink(f"udpout:127.0.0.1:{port}", source_system=sysid, source_component=compid,
                            signing_key=signing_key, link_id=7)
        self.clock = clock if clock is not None else ScaledClock()
        self.loop = self.clock.loop([self.link])
        self.m = mavlink_dialect()
        self.inbox: list = []
        # a UDP server learns its peers from what they send: say hello (as a GCS) first
        self.link.mav.heartbeat_send(self.m.MAV_TYPE_GCS, self.m.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    def pump(self):
        self.inbox += self.link.receive()
        return self.inbox

    def wait_for(self, predicate, timeout_s: float, what: str = "condition"):
        """`wait_for` on this client's clock, as one of its loops (timeout in vehicle seconds); what arrives
        meanwhile goes to the inbox (an unread link would wake the loop at once, again and again)."""
        def look():
            self.pump()
            return predicate()

        return wait_for(look, timeout_s, self.clock, what, loop=self.loop)

    def wait(self, kind: str, timeout_s: float = 2.0, cond=lambda m: True):
        """The first message of `kind` (that meets `cond`) within `timeout_s` vehicle seconds."""
        def find():
            for i, msg in enumerate(self.inbox):
                if msg.get_type() == kind and cond(msg):
                    return self.inbox.pop(i)
            return None

        return self.wait_for(find, timeout_s, what=kind)

    def command(self, target_sysid: int, command: int, *params: float, target_compid: int = 1, timeout_s=2.0):
        params = list(params) + [0.0] * (7 - len(params))
        self.inbox = [m for m in self.inbox if m.get_type() != "COMMAND_ACK"]
        self.link.mav.command_long_send(target_sysid, target_compid, command, 0, *params)
        return self.wait("COMMAND_ACK", timeout_s, lambda a: a.command == command).result

    def spoof(self, message, address, src=(1, 1)):
        """Send `message` to `address` pretending to be system/component `src` (signed with our key, if any)."""
        mav = self.link.mav
        own = mav.srcSystem, mav.srcComponent
        mav.srcSystem, mav.srcComponent = src
        try:
            buf = message.pack(mav)
        finally:
            mav.srcSystem, mav.srcComponent = own
        self.link._conn.port.sendto(buf, address)  # a raw datagram, outside the link's peer

    def close(self):
        self.loop.close()
        self.link.close()
