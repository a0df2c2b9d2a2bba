"""Issue 13, item 5: the bridge's flights through the simulated endpoint against the policy's own MuJoCo score.

    python tools/fly_bridge_suite.py --vehicle-model arducopter --scenes 20 \
        --json results/arducopter/bridge_suite_arducopter.json
    python tools/fly_bridge_suite.py --vehicle-model ideal --scenes 20     # the same with the ideal endpoint

Scene k is the hard scene of seed `--seed` + k (the evaluation seeds: `flightgnn evaluate --seed 1000000
--episodes 20` flies the same scenes). Each is flown once through `SimulatedEndpoint` (5 fake autopilots
with `--vehicle-model`'s response, loopback UDP) by the `Bridge` with the ONNX policy in its default
setpoint mode (reference, ArduPilot), one 250-step episode from the first setpoint, on a PacedClock at
`--time-scale` (a busy machine slows the flight instead of changing it); the endpoint scores it with the
environment's rules. The same 20 scenes are flown in the MuJoCo environment with the same vehicle model
(`BatchedEnv(vehicle_model=...)`, the same ONNX policy, no torch). Reported: success (arrived without a
collision, per UAV) both ways, the longest time any vehicle spent outside the geofence (the endpoint's
ground truth), vehicles lost (not in GUIDED, disarmed or landed at the end), escalations and hold steps.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from firmware_bridge.bridge import Bridge  # noqa: E402
from firmware_bridge.config import bridge_config_from_dict  # noqa: E402
from firmware_bridge.endpoint import EndpointConfig, SimulatedEndpoint  # noqa: E402
from firmware_bridge.fleet_sim import MotionConfig  # noqa: E402
from firmware_bridge.policy_runtime import OnnxPolicy  # noqa: E402
from firmware_bridge.timebase import PacedClock  # noqa: E402
from flightgnn.config import load_world  # noqa: E402
from flightgnn.evaluate import EVAL_SEED_BASE, run_episodes  # noqa: E402
from flightgnn.metrics import summarize  # noqa: E402
from flightgnn.scene import generate_scene  # noqa: E402

POLICIES = REPO / "models" / "policies"
DEFAULT_POLICY = {"ideal": POLICIES / "ec_informappo_distilled.onnx",  # the best policy of the trained model
                  "arducopter": POLICIES / "ec_informappo_arducopter.onnx"}  # the one trained through the response


def fly_scene(seed: int, policy_path: Path, vehicle_model: str, time_scale: float, folder: Path,
              overrides: dict | None = None) -> dict:
    world = load_world()
    scene = generate_scene("hard", seed=seed)
    scene_path = scene.save(folder / f"hard_{seed}.xml")
    clock = PacedClock(time_scale)
    ep = SimulatedEndpoint(scene, None, EndpointConfig(base_port=0, time_scale=time_scale, boot_delay_s=0.5,
                                                       motion=MotionConfig(vehicle_model=vehicle_model)),
                           world, clock)
    try:
        cfg = bridge_config_from_dict(
            {"bridge": {"scene": str(scene_path), "policy": str(policy_path), "time_scale": time_scale,
                        "max_steps": world.time.episode_steps, "setup_timeout_s": 90.0,
                        "flight_log": str(folder / f"flight_{seed}.jsonl"), **(overrides or {})},
             "vehicle": ep.vehicle_specs()}, base_dir=folder, source="suite")
        bridge = Bridge(cfg, world=world, clock=clock)
        ep.track_fence(bridge.fence_lo, bridge.fence_hi)
        ep.start()
        report = bridge.run()
        deadline = clock.now() + 0.2
        while clock.now() < deadline and ep.snapshot()["scored_steps"].min() < world.time.episode_steps:
            time.sleep(0.01)
        snap, stats = ep.snapshot(), ep.flight_stats()
    finally:
        ep.stop()
    success = (stats.arrived & (stats.collisions == 0))[0]
    lost = [i for i in range(len(success)) if snap["mode"][i] != "GUIDED" or not snap["armed"][i] or snap["landed"][i]]
    return {"seed": seed, "success": success.tolist(), "collisions": stats.collisions[0].tolist(),
            "arrived": stats.arrived[0].tolist(), "max_outside_fence_s": snap["max_outside_fence_s"].round(3).tolist(),
            "lost": lost, "escalations": sum(v["escalations"] for v in report.vehicles.values()),
            "hold_steps": report.hold_steps, "exit_reason": report.exit_reason,
            "missed_deadlines": report.missed_deadlines}


def env_success(policy_path: Path, vehicle_model: str, seed: int, scenes: int) -> tuple[dict, np.ndarray]:
    onnx = OnnxPolicy(policy_path)  # its reset(num_envs) restarts a recurrent policy's state per batch
    stats, _ = run_episodes(onnx, "hard", scenes, seed=seed, num_envs=scenes,
                            vehicle_model=vehicle_model)
    return summarize(stats), stats.arrived & (stats.collisions == 0)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--vehicle-model", choices=("ideal", "arducopter"), default="arducopter")
    ap.add_argument("--scenes", type=int, default=20)
    ap.add_argument("--seed", type=int, default=EVAL_SEED_BASE, help="first scene seed")
    ap.add_argument("--policy", type=Path, help="ONNX policy (default: the shipped one for --vehicle-model: "
                    + ", ".join(f"{k}: {v.name}" for k, v in DEFAULT_POLICY.items()) + ")")
    ap.add_argument("--time-scale", type=float, default=4.0, help="vehicle seconds per wall second")
    ap.add_argument("--bridge", nargs="*", default=[], metavar="KEY=VALUE",
                    help="bridge.toml [bridge] overrides, e.g. fence_recover_margin_m=1.0 (values parsed as TOML)")
    ap.add_argument("--json", type=Path, help="write the per-scene results and the summary as JSON")
    args = ap.parse_args(argv)
    import tomllib

    overrides = tomllib.loads("\n".join(args.bridge))
    args.policy = args.policy or DEFAULT_POLICY[args.vehicle_model]
    if not args.policy.is_file():
        ap.error(f"policy not found: {args.policy}")
    t0 = time.time()
    env_metrics, env_ok = env_success(args.policy, args.vehicle_model, args.seed, args.scenes)
    rows = []
    with tempfile.TemporaryDirectory(prefix="bridge-suite-") as tmp:
        for k in range(args.scenes):
            row = fly_scene(args.seed + k, args.policy, args.vehicle_model, args.time_scale, Path(tmp), overrides)
            row["env_success"] = env_ok[k].tolist()
            rows.append(row)
            print(f"seed {row['seed']}: bridge {sum(row['success'])}/5, env {int(env_ok[k].sum())}/5, "
                  f"collisions {sum(row['collisions'])}, max outside fence {max(row['max_outside_fence_s']):.2f} s, "
                  f"lost {row['lost']}, escalations {row['escalations']}, holds {row['hold_steps']}", flush=True)
    bridge_success = float(np.mean([s for r in rows for s in r["success"]]))
    summary = {
        "vehicle_model": args.vehicle_model, "bridge_overrides": overrides, "scenes": args.scenes, "first_seed": args.seed, "policy": str(args.policy),
        "bridge_success_rate": round(bridge_success, 4), "env_success_rate": round(env_metrics["success_rate"], 4),
        "difference_points": round(100 * (bridge_success - env_metrics["success_rate"]), 1),
        "bridge_collision_rate": round(float(np.mean([c > 0 for r in rows for c in r["collisions"]])), 4),
        "env_collision_rate": round(env_metrics["collision_rate"], 4),
        "max_outside_fence_s": max(max(r["max_outside_fence_s"]) for r in rows),
        "vehicles_outside_over_1s": sum(x > 1.0 for r in rows for x in r["max_outside_fence_s"]),
        "vehicles_lost": sum(len(r["lost"]) for r in rows), "escalations": sum(r["escalations"] for r in rows),
        "wall_s": round(time.time() - t0, 1),
    }
    print(json.dumps(summary, indent=1))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"summary": summary, "scenes": rows}, indent=1) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
