"""End-to-end flight through MAVLink: scene -> simulated autopilots -> bridge daemon + ONNX policy (DESIGN §8, §9).

What `flightgnn demo --bridge` runs, as a checklist:

    scene      generate the scenario's scene for `seed` and save it (the bridge reads the MJCF file)
    policy     the given ONNX policy (the shipped models/policies/ec_informappo_cl.onnx) when the file
               exists, else the scripted greedy law written as ONNX (`scripted_policy`), said so loudly
    endpoint   `SimulatedEndpoint`: one fake ArduCopter per vehicle on its own loopback UDP port
    bridge     `Bridge` with that policy: position, GUIDED, arm, takeoff to the start altitude, then one
               episode (250 control steps at 20 Hz), hold at exit
    score      the endpoint's own scoring of the flight (exact contacts, the environment's reward), as
               the metrics dict of DESIGN §9, plus the bridge's latency and hold counters

Endpoint and bridge share one `timebase.PacedClock`: on a busy machine the flight slows down instead of
being flown late, so its score does not depend on the machine's load. Bounded in wall time (`timeout_s`:
the bridge is stopped and holds every vehicle), every socket and thread closed on return or error.
Imports numpy, onnxruntime, pymavlink, matplotlib — never torch.
"""

from __future__ import annotations

import dataclasses
import tempfile
import threading
import time
from pathlib import Path
from typing import Callable

import numpy as np

from firmware_bridge.bridge import Bridge, BridgeReport
from firmware_bridge.config import bridge_config_from_dict
from firmware_bridge.endpoint import EndpointConfig, SimulatedEndpoint
from firmware_bridge.flightlog import flight_tracks
from firmware_bridge.policy_runtime import OnnxPolicy
from firmware_bridge.scripted_policy import write_greedy_policy
from firmware_bridge.timebase import PacedClock
from flightgnn.config import load_world
from flightgnn.metrics import title_metrics
from flightgnn.scene import Scene, generate_scene

SHIPPED_ONNX = Path(__file__).resolve().parents[1] / "models" / "policies" / "ec_informappo_cl.onnx"
BOOT_DELAY_S = 0.5  # vehicle seconds until each fake autopilot has a position (SITL: ~42 s)


def choose_policy(onnx_path: Path | None, work_dir: Path) -> tuple[Path, str, str | None]:
    """(policy file, label, note): `onnx_path` when it exists, else the scripted greedy ONNX with a note."""
    if onnx_path is not None and Path(onnx_path).is_file():
        algorithm = OnnxPolicy(onnx_path).algorithm  # a bad file fails here, before any socket opens
        return Path(onnx_path), f"{algorithm} ({Path(onnx_path).name})", None
    note = (f"no ONNX policy at {onnx_path}: flying the scripted greedy ONNX instead (straight at the "
            f"target, blind to obstacles; export a trained one with `flightgnn export-onnx`)")
    return write_greedy_policy(work_dir / "greedy.onnx"), "scripted greedy (ONNX)", note


def run_bridge_demo(scenario: str, seed: int, onnx_path: Path | None = SHIPPED_ONNX, *, num_vehicles: int = 5,
                    time_scale: float = 1.0, picture: Path | None = None, work_dir: Path | None = None,
                    timeout_s: float = 120.0, log: Callable[[str], None] = print) -> dict:
    """Fly one episode of `scenario`/`seed` through endpoint + bridge; the metrics dict of the flight.

    time_scale: vehicle seconds per wall second (both sides). picture: PNG of the logged tracks.
    work_dir: keep scene, policy and flight log there (default: a temporary folder, removed).
    Returns DESIGN §9's metrics (from the endpoint's scoring) plus policy, policy_note, scenario, seed,
    control_steps, exit_reason, latency_ms, missed_deadlines, hold_steps, path_length_m, picture.
    """
    with tempfile.TemporaryDirectory(prefix="flightgnn-demo-") as tmp:
        folder = Path(work_dir) if work_dir is not None else Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        scene = generate_scene(scenario, seed=seed)
        scene_path = scene.save(folder / "scene.xml")
        policy_path, label, note = choose_policy(onnx_path, folder)
        if note:
            log(f"demo: {note}")
        log(f"demo: {scenario} scene seed {seed}, {num_vehicles} simulated autopilots on loopback, policy {label}")
        report, metrics = _fly(scene, scene_path, policy_path, folder, num_vehicles, time_scale, timeout_s)
        _, tracks, _ = flight_tracks(folder / "flight.jsonl")
        result = {
            **metrics, "policy": label, "policy_note": note,
            "policy_path": str(policy_path) if note is None or work_dir is not None else None,
            "scenario": scenario, "seed": seed, "vehicles": num_vehicles, "time_scale": time_scale,
            "control_steps": report.steps, "exit_reason": report.exit_reason, "latency_ms": report.latency_ms,
            "missed_deadlines": report.missed_deadlines, "hold_steps": report.hold_steps,
            "path_length_m": np.linalg.norm(np.diff(tracks, axis=0), axis=-1).sum(axis=0).round(3).tolist(),
            "picture": None, "flight_log": str(folder / "flight.jsonl") if work_dir is not None else None,
        }
        if picture is not None and len(tracks):
            result["picture"] = str(_draw(scene, picture, tracks, label, metrics, num_vehicles))
            log(f"wrote {picture}")
        return result


def _fly(scene: Scene, scene_path: Path, policy_path: Path, folder: Path, num_vehicles: int, time_scale: float,
         timeout_s: float) -> tuple[BridgeReport, dict]:
    """Endpoint + bridge for one episode; (bridge report, endpoint metrics). Everything closed on return."""
    world = load_world()
    clock = PacedClock(time_scale)
    endpoint = SimulatedEndpoint(scene, num_vehicles, EndpointConfig(base_port=0, time_scale=time_scale,
                                                                 boot_delay_s=BOOT_DELAY_S), world, clock)
    try:
        config = bridge_config_from_dict(
            {"bridge": {"scene": str(scene_path), "policy": str(policy_path), "time_scale": time_scale,
                        "max_steps": world.time.episode_steps, "setup_timeout_s": 60.0,
                        "flight_log": str(folder / "flight.jsonl")},
             "vehicle": endpoint.vehicle_specs()},
            base_dir=folder, source="demo bridge config")
        bridge = Bridge(config, world=world, clock=clock)
        endpoint.start()
        watchdog = threading.Timer(timeout_s, bridge.stop, args=(f"demo time limit ({timeout_s:g} s)",))
        watchdog.daemon = True
        watchdog.start()
        try:
            report = bridge.run(install_signal_handlers=threading.current_thread() is threading.main_thread())
        finally:
            watchdog.cancel()
        _wait_scored(endpoint, world.time.episode_steps, within_s=4 * config.control_period_s)
        return report, endpoint.metrics()
    finally:
        endpoint.stop()


def _wait_scored(endpoint: SimulatedEndpoint, episode_steps: int, within_s: float) -> None:
    """Let the endpoint score the last control step(s) the bridge commanded (within_s vehicle seconds)."""
    deadline = endpoint.clock.now() + within_s
    while endpoint.clock.now() < deadline and endpoint.snapshot()["scored_steps"].min() < episode_steps:
        time.sleep(0.01)


def _draw(scene: Scene, picture: Path, tracks: np.ndarray, label: str, metrics: dict, n: int) -> Path:
    from flightgnn.render import plot_flight_png

    flown = dataclasses.replace(scene, starts_m=scene.starts_m[:n], targets_m=scene.targets_m[:n])
    title = f"bridge + endpoint, {label}: {scene.scenario} seed {scene.seed} — {title_metrics(metrics)}"
    return plot_flight_png(flown, picture, {"MAVLink flight (telemetry)": tracks}, title=title)
