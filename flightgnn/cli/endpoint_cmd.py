"""`flightgnn endpoint`: run simulated ArduCopter (or PX4) autopilots on a scene, one UDP port per vehicle.

    flightgnn endpoint --scene scene.xml --vehicles 5 --base-port 14550 \
        --write-bridge-config bridge.toml --policy policy.onnx

serves until SIGINT/SIGTERM (or --duration-s), then prints the flight's metrics (DESIGN §9; --json PATH).
"""

from __future__ import annotations

import argparse
import signal
import threading
from pathlib import Path

from flightgnn.cli import check_paths

FLIGHT_LOG = "flight.jsonl"  # relative to the bridge.toml written, so `flightgnn bridge --json` can score the flight


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scene", type=Path, required=True, help="scene MJCF written by `flightgnn scene`")
    p.add_argument("--vehicles", type=int, help="number of vehicles (default: every UAV of the scene)")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on")
    p.add_argument("--base-port", type=int, default=14550, help="vehicle i listens on UDP base-port + i")
    p.add_argument("--sysid-base", type=int, default=1, help="vehicle i has MAVLink sysid sysid-base + i")
    p.add_argument("--autopilot", choices=("ardupilot", "px4"), default="ardupilot", help="firmware to imitate")
    p.add_argument("--time-scale", type=float, default=1.0, help="vehicle seconds per wall second")
    p.add_argument("--boot-delay-s", type=float, default=0.0,
                   help="seconds until the EKF has a position (ArduCopter SITL: about 42)")
    p.add_argument("--vehicle-model", choices=("ideal", "arducopter"), default="ideal",
                   help="ideal: DESIGN §3's point mass tracked perfectly; arducopter: ArduCopter GUIDED's response "
                        "fitted to SITL traces (flightgnn/vehicle_model.py)")
    p.add_argument("--tracking-lag-s", type=float, default=0.0, help="first-order lag of the acceleration (ideal)")
    p.add_argument("--sag-m-s2", type=float, default=0.0, help="downward error under acceleration-only targets")
    p.add_argument("--signing-key-file", type=Path, help="MAVLink 2 signing key (32 bytes or 64 hex digits)")
    p.add_argument("--duration-s", type=float, help="stop after this many wall seconds (default: at SIGINT/SIGTERM)")
    p.add_argument("--write-bridge-config", type=Path, metavar="TOML",
                   help=f"write a matching bridge.toml that logs flights to {FLIGHT_LOG} beside it (its folder must exist)")
    p.add_argument("--policy", type=Path, default=Path("policy.onnx"), help="policy path for --write-bridge-config")
    p.add_argument("--json", type=Path, help="write the flight's metrics as JSON at exit (its folder must exist)")


def run(args: argparse.Namespace) -> int:
    check_paths(args, read=["scene", "signing_key_file"], write=["write_bridge_config", "json"])
    from firmware_bridge.config import write_bridge_config
    from firmware_bridge.endpoint import EndpointConfig, SimulatedEndpoint
    from firmware_bridge.fleet_sim import MotionConfig
    from firmware_bridge.link import read_signing_key
    from flightgnn.metrics import format_table, write_json
    from flightgnn.scene import load_scene

    scene = load_scene(args.scene)
    key = read_signing_key(args.signing_key_file) if args.signing_key_file else None
    config = EndpointConfig(host=args.host, base_port=args.base_port, sysid_base=args.sysid_base,
                            time_scale=args.time_scale, boot_delay_s=args.boot_delay_s, signing_key=key,
                            autopilot=args.autopilot,
                            motion=MotionConfig(tracking_lag_s=args.tracking_lag_s, accel_only_sag_m_s2=args.sag_m_s2,
                                                vehicle_model=args.vehicle_model))
    endpoint = SimulatedEndpoint(scene, args.vehicles, config)
    if args.write_bridge_config:
        write_bridge_config(args.write_bridge_config, args.scene.resolve(), args.policy.resolve(),
                            endpoint.vehicle_specs(), autopilot=args.autopilot, time_scale=args.time_scale,
                            flight_log=FLIGHT_LOG,
                            signing_key_file=args.signing_key_file.resolve() if args.signing_key_file else None)
        print(f"wrote {args.write_bridge_config}")
    done = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: done.set())
    endpoint.start()
    for spec in endpoint.vehicle_specs():
        print(f"{spec['name']}: sysid {spec['sysid']} on {spec['connection'].split(':', 1)[1]} "
              f"origin {[round(x, 3) for x in spec['origin_enu_m']]} ENU m", flush=True)
    done.wait(args.duration_s)
    endpoint.stop()
    metrics = endpoint.metrics()
    print(format_table({f"endpoint flight ({endpoint.sim.n} vehicles)": metrics}))
    if args.json:
        write_json(args.json, metrics)
    return 0
